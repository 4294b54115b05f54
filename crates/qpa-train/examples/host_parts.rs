//! The host's parts of a training step's SAC update at the walker sweep's size (15 runs, batch 1,024, obs 24,
//! act 6), timed alone: drawing the minibatch from a replay buffer of 200k transitions a run, both policy
//! noise draws, and packing them for the upload. This program leaves glibc's malloc as it is; with
//! `MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=1073741824` it runs as `qpa` tunes it
//! (`crates/qpa-cli/src/memory.rs`). `RAYON_NUM_THREADS` sets the threads.
//!
//!     cargo run --release -p qpa-train --example host_parts

use std::time::Instant;

use qpa_core::replay::ReplayBuffer;
use qpa_core::rng::{Stream, stream};
use qpa_learn::stable::Packing;
use qpa_train::noise::normals;

fn main() {
    let (runs, capacity, obs_dim, act_dim, batch) = (15, 200_000, 24, 6, 1024);
    let mut replay = ReplayBuffer::new(runs, capacity, obs_dim, act_dim);
    let (obs, act) = (vec![0.5f32; obs_dim], vec![0.1f32; act_dim]);
    for r in 0..runs {
        for t in 0..capacity {
            replay.push(r, &obs, &act, 1.0, 1.0, &obs, false, (t / 1000) as u64);
        }
    }
    let mut rngs: Vec<_> = (0..runs).map(|s| stream(s as u64, Stream::Replay, 0)).collect();
    let packing = Packing { runs, batch, obs: obs_dim, act: act_dim };
    let steps = 200;
    let (mut sample, mut noise, mut pack) = (0.0, 0.0, 0.0);
    for _ in 0..steps {
        let t0 = Instant::now();
        let b = replay.sample(batch, &mut rngs);
        let t1 = Instant::now();
        let (next, pi) = (normals(&mut rngs, batch * act_dim), normals(&mut rngs, batch * act_dim));
        let t2 = Instant::now();
        std::hint::black_box(packing.pack_inputs(&b, &next, &pi));
        sample += (t1 - t0).as_secs_f64();
        noise += (t2 - t1).as_secs_f64();
        pack += t2.elapsed().as_secs_f64();
    }
    let ms = |s: f64| s / steps as f64 * 1e3;
    println!(
        "{} threads: sample {:.3} ms, noise {:.3} ms, pack {:.3} ms a step",
        rayon::current_num_threads(),
        ms(sample),
        ms(noise),
        ms(pack)
    );
}
