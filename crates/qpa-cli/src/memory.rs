//! The C allocator told to keep the memory a training loop frees, so that the buffers each step makes and
//! drops are not fresh pages from the kernel every time.
//!
//! glibc's malloc maps every block above its threshold (128 KiB at the start) from the kernel and unmaps it
//! when freed; the threshold rises only after such a free, and in a training loop it did not. Each step's
//! minibatch (3.4 MB for 15 runs), its packed update inputs (4.2 MB) and its policy noise then came back
//! as new pages, and touching them faulted every page (~2,000 a step): on a 2-core machine packing the
//! inputs took 0.81–1.11 ms a step instead of 0.14–0.26, and drawing the minibatch 1.42–2.71 ms instead of
//! 0.88–1.77 (`crates/qpa-train/examples/host_parts.rs`, with and without these thresholds).

/// The environment variable that leaves the allocator as it is (`QPA_KEEP_FREED_MEMORY=0`).
pub const VAR: &str = "QPA_KEEP_FREED_MEMORY";

/// Blocks up to glibc's largest threshold (32 MiB on 64-bit) come from its heap, and freed memory stays
/// there (up to 1 GiB above the heap's top is not handed back). Nothing where `QPA_KEEP_FREED_MEMORY=0`,
/// where the user tunes glibc's malloc through its own `MALLOC_*_` variables, or off glibc. Whether the
/// tuning is in effect.
pub fn keep_freed_memory() -> bool {
    if std::env::var(VAR).is_ok_and(|v| v == "0") {
        return false;
    }
    if ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES"].iter().any(|v| std::env::var_os(v).is_some()) {
        return false;
    }
    tune()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn tune() -> bool {
    // SAFETY: mallopt only sets the allocator's parameters; glibc takes these two at any time.
    unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20) == 1 && libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30) == 1 }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn tune() -> bool {
    false
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    /// Minor page faults of this thread so far (`/proc/thread-self/stat`'s tenth field).
    fn faults() -> u64 {
        let stat = std::fs::read_to_string("/proc/thread-self/stat").expect("/proc/thread-self/stat");
        let fields = &stat[stat.rfind(')').expect("a stat line") + 2..];
        fields.split(' ').nth(7).and_then(|f| f.parse().ok()).expect("minflt")
    }

    /// What a training step of 15 runs allocates and frees on the host: its minibatch's parts (obs, next
    /// obs, actions, rewards, not-done), both noise draws, and the buffer they are packed into for the
    /// upload; the page faults of `n` such steps.
    fn faults_of_steps(n: usize) -> u64 {
        let rows = 15 * 1024;
        let sizes = [24 * rows, 24 * rows, 6 * rows, rows, rows, 6 * rows, 6 * rows];
        let before = faults();
        for k in 0..n {
            let parts: Vec<Vec<f32>> = sizes.iter().map(|&len| vec![k as f32; len]).collect();
            let mut packed = vec![0f32; sizes.iter().sum()];
            let mut at = 0;
            for p in &parts {
                packed[at..at + p.len()].copy_from_slice(p);
                at += p.len();
            }
            std::hint::black_box(&packed);
        }
        faults() - before
    }

    #[test]
    fn a_steps_freed_buffers_come_back_without_faulting_their_pages_again() {
        // (glibc's own thresholds: ~2,000 page faults a step, every buffer fresh from the kernel)
        assert!(keep_freed_memory(), "the allocator was left as it is ({VAR}=0, a MALLOC_*_ variable, or mallopt refused)");
        faults_of_steps(3);
        let n = faults_of_steps(20);
        assert!(n < 500, "{n} page faults in 20 steps");
    }
}
