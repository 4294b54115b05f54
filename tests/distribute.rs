//! A sweep's groups spread over processes: a local pool (`--workers`) and a Ray cluster of two worker
//! nodes on this machine (`--ray`, one of whose nodes is killed mid-group), each ending with the same logs
//! as a single-process sweep of the same configs.

use std::io::{BufRead as _, BufReader, Write as _};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use crate::resume::logs;
use crate::util::qpa;

/// nav2d SAC and QPA, two seeds, `sac.actor_lr` swept over two values: four groups of two runs.
fn sweep_args(out: &Path) -> Vec<String> {
    let cfg = |n: &str| format!("{}/../../configs/{n}", env!("CARGO_MANIFEST_DIR"));
    let mut a: Vec<String> =
        vec!["sweep".into(), "--quiet".into(), "--checkpoint-every".into(), "150".into(), "--out".into(), out.display().to_string()];
    a.extend(["--config".into(), cfg("nav2d_sac.toml"), "--config".into(), cfg("nav2d_qpa.toml")]);
    for s in [
        "run.total_steps=1800",
        "run.seed_steps=300",
        "run.eval_every=600",
        "run.seeds=[0,1]",
        "sac.hidden_dim=32",
        "sac.batch_size=32",
        "sac.replay_capacity=5000",
        "pebble.unsup_steps=300",
        "query.every=600",
        "sweep.\"sac.actor_lr\"=[1e-3,5e-4]",
    ] {
        a.extend(["--set".into(), s.into()]);
    }
    a
}

/// The logs of the sweep trained in one process, made once for all tests here.
fn single_process_logs() -> &'static Vec<(String, String)> {
    static LOGS: OnceLock<Vec<(String, String)>> = OnceLock::new();
    LOGS.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("single");
        let res = Command::new(qpa()).args(sweep_args(&out)).output().unwrap();
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        let l = logs(&out);
        assert_eq!(l.len(), 20, "4 SAC runs x 2 logs + 4 QPA runs x 3 logs");
        l
    })
}

fn assert_same_logs(dir: &Path) {
    let (want, got) = (single_process_logs(), logs(dir));
    assert_eq!(want.iter().map(|(n, _)| n).collect::<Vec<_>>(), got.iter().map(|(n, _)| n).collect::<Vec<_>>());
    for ((name, a), (_, b)) in want.iter().zip(&got) {
        assert_eq!(a, b, "{name} differs from the single-process sweep's");
    }
}

/// The groups of a sweep, as `--list-groups` prints them.
fn groups(dir: &Path) -> Vec<serde_json::Value> {
    let res = Command::new(qpa()).args(["sweep", "--list-groups"]).arg(dir).output().unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    String::from_utf8(res.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn a_sweep_trained_by_two_worker_processes_matches_a_single_process_one() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pool");
    let t0 = Instant::now();
    let res = Command::new(qpa()).args(sweep_args(&out)).args(["--workers", "2"]).output().unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    eprintln!("pool of 2: {:.1} s", t0.elapsed().as_secs_f64());
    let g = groups(&out);
    assert_eq!(g.len(), 4);
    assert!(g.iter().all(|g| g["finished"] == true), "{g:?}");
    let left: Vec<_> = std::fs::read_dir(out.join(".checkpoints")).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(left.iter().all(|n| !n.to_string_lossy().ends_with(".lock")), "a finished sweep keeps no lock files: {left:?}");
    assert_same_logs(&out);
}

/// `qpa sweep --workers 1` into `out`, returned once its first group's process is training (its run
/// directories have a train.csv with rows).
fn pool_of_one_training(out: &Path) -> Child {
    let mut child =
        Command::new(qpa()).args(sweep_args(out)).args(["--workers", "1"]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let training = || {
        std::fs::read_dir(out)
            .is_ok_and(|d| d.flatten().any(|e| std::fs::read_to_string(e.path().join("train.csv")).is_ok_and(|t| t.lines().count() > 20)))
    };
    let t0 = Instant::now();
    while !training() {
        assert!(child.try_wait().unwrap().is_none() && t0.elapsed() < Duration::from_secs(120), "the pool ended before training");
        std::thread::sleep(Duration::from_millis(5));
    }
    child
}

#[test]
fn a_sigterm_sent_twice_within_a_second_as_timeout_sends_it_is_one_stop_request() {
    // coreutils' `timeout` signals its child, then its own process group (the child again). Where the
    // child's handler ran in between (a loaded machine), the second signal used to end the pool at once:
    // its group process trained on, orphaned, and no checkpoint was written.
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pool");
    let mut child = pool_of_one_training(&out);
    let pid = child.id().to_string();
    let term = || assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    term();
    // (long enough for the first handler to have run, too short for the group to checkpoint and exit)
    std::thread::sleep(Duration::from_millis(10));
    assert!(child.try_wait().unwrap().is_none(), "the pool stopped before the second signal: nothing was checked");
    term();
    let res = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(128 + 15), "{stderr}");
    assert!(stderr.contains("group 0: stopped, its checkpoint written"), "{stderr}");
}

#[test]
fn a_sigterm_to_a_pool_stops_its_groups_at_checkpoints_starts_no_more_and_the_resume_matches() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pool");
    let child = pool_of_one_training(&out);
    // to the pool's process alone: it passes the signal on to its group process, which has its own group
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    let res = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(128 + 15), "{stderr}");
    assert!(stderr.contains("group 0: stopped, its checkpoint written") && !stderr.contains("group 1 ("), "{stderr}");
    let g = groups(&out);
    assert!(g.iter().all(|g| g["finished"] == false), "nothing finished, nothing more started: {g:?}");
    let resumed = Command::new(qpa()).args(["sweep", "--quiet", "--resume"]).arg(&out).args(["--workers", "2"]).output().unwrap();
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    assert_same_logs(&out);
}

#[test]
fn a_group_out_of_range_or_a_gpu_named_twice_is_refused_by_its_value() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s");
    let res = Command::new(qpa()).args(sweep_args(&out)).arg("--prepare").output().unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    assert!(groups(&out).iter().all(|g| g["finished"] == false));
    let res = Command::new(qpa()).args(["sweep", "--quiet", "--resume"]).arg(&out).args(["--group", "4"]).output().unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("--group 4") && err.contains("has 4 groups"), "{err}");
    let res = Command::new(qpa()).args(["sweep", "--quiet", "--resume"]).arg(&out).args(["--gpus", "0,1,0"]).output().unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("names a device twice: `0,1,0`"), "{err}");
    assert!(!out.join(".checkpoints").exists(), "nothing trained");
}

fn group_log(dir: &Path, group: u64) -> PathBuf {
    dir.join(".checkpoints").join(format!("group-{group}.log"))
}

#[test]
fn a_group_started_twice_trains_once_while_the_second_waits_for_its_lock() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s");
    let res = Command::new(qpa()).args(sweep_args(&out)).arg("--prepare").output().unwrap();
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let group0 = || {
        Command::new(qpa())
            .args(["sweep", "--quiet", "--resume"])
            .arg(&out)
            .args(["--group", "0"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let first = group0();
    let t0 = Instant::now();
    while !std::fs::read_dir(out.join(".checkpoints"))
        .into_iter()
        .flatten()
        .any(|e| e.unwrap().path().extension().is_some_and(|x| x == "ckpt"))
    {
        assert!(t0.elapsed() < Duration::from_secs(60), "group 0 never checkpointed");
        std::thread::sleep(Duration::from_millis(10));
    }
    let second = group0().wait_with_output().unwrap();
    let first = first.wait_with_output().unwrap();
    assert!(
        first.status.success() && second.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&first.stderr),
        String::from_utf8_lossy(&second.stderr)
    );
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(err.contains("held by another process") && err.contains("finished before, skipped"), "{err}");
    let runs: Vec<String> = groups(&out)[0]["runs"].as_array().unwrap().iter().map(|r| r.as_str().unwrap().to_string()).collect();
    let want: Vec<_> = single_process_logs().iter().filter(|(n, _)| runs.iter().any(|r| n.starts_with(&format!("{r}/")))).collect();
    let got = logs(&out);
    assert_eq!(want.len(), 4, "2 SAC runs x 2 logs");
    for (name, text) in want {
        assert_eq!(got.iter().find(|(n, _)| n == name).map(|(_, t)| t), Some(text), "{name}");
    }
}

/// The first group attempt a log names, as (group, node, pid of its qpa process), that process stopped
/// (SIGSTOP) as soon as it is seen; `None` before any attempt's qpa process exists.
fn first_attempt(dir: &Path) -> Option<(u64, String, u32)> {
    let logs = std::fs::read_dir(dir.join(".checkpoints")).ok()?;
    for entry in logs.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(group) = name.strip_prefix("group-").and_then(|n| n.strip_suffix(".log")).and_then(|n| n.parse::<u64>().ok()) else {
            continue;
        };
        let text = std::fs::read_to_string(entry.path()).ok()?;
        // `qpa_ray: group G attempt on node NODE (IP, pid WORKER)`: the qpa process is the Ray worker's child
        let Some(line) = text.lines().find(|l| l.contains(" attempt on node ")) else { continue };
        let node = line.split(" attempt on node ").nth(1)?.split(' ').next()?.to_string();
        let worker: u32 = line.rsplit_once("pid ")?.1.trim_end_matches(')').parse().ok()?;
        if let Some(pid) = child_named(worker, "qpa") {
            signal(pid, "STOP");
            return Some((group, node, pid));
        }
    }
    None
}

/// A child process of `parent` whose command name is `comm` (from /proc).
fn child_named(parent: u32, comm: &str) -> Option<u32> {
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_string_lossy().parse().ok()?;
        let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
        // `PID (COMM) STATE PPID ...`; COMM may hold spaces and parentheses
        let (head, tail) = stat.rsplit_once(") ")?;
        let ppid: u32 = tail.split(' ').nth(1)?.parse().ok()?;
        (ppid == parent && head.split_once(" (")?.1 == comm).then_some(pid)
    })
}

/// `kill -SIG pid` (a process that has exited already is no error).
fn signal(pid: u32, sig: &str) {
    let _ = Command::new("kill").arg(format!("-{sig}")).arg(pid.to_string()).stderr(Stdio::null()).status();
}

/// The Python with `ray` (tests/run.sh installs it into the venv it names as PYO3_PYTHON).
fn python() -> PathBuf {
    std::env::var_os("QPA_PYTHON").or_else(|| std::env::var_os("PYO3_PYTHON")).unwrap_or("python3".into()).into()
}

/// `python/local_cluster.py`: a head and two worker nodes of one CPU each, shut down on drop.
struct Cluster {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: std::io::Lines<BufReader<std::process::ChildStdout>>,
    address: String,
    nodes: Vec<String>,
}

impl Cluster {
    fn start(log: &Path) -> Cluster {
        let script = format!("{}/../../python/local_cluster.py", env!("CARGO_MANIFEST_DIR"));
        let mut child = Command::new(python())
            .args([script.as_str(), "--workers", "2", "--cpus-per-worker", "1"])
            .env("RAY_USAGE_STATS_ENABLED", "0")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap();
        let stdin = child.stdin.take();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let (mut address, mut nodes) = (String::new(), Vec::new());
        while nodes.len() < 2 {
            let Some(Ok(line)) = lines.next() else {
                panic!(
                    "the local Ray cluster did not start (is `ray` installed in {}?):\n{}",
                    python().display(),
                    std::fs::read_to_string(log).unwrap()
                )
            };
            match line.split_once(' ') {
                Some(("address", a)) => address = a.to_string(),
                Some(("node", n)) => nodes.push(n.to_string()),
                _ => {}
            }
        }
        Cluster { child, stdin, lines, address, nodes }
    }

    /// Kill a worker node as if its machine were lost.
    fn remove_node(&mut self, id: &str) {
        let stdin = self.stdin.as_mut().unwrap();
        writeln!(stdin, "remove-node {id}").unwrap();
        stdin.flush().unwrap();
        let answer = self.lines.next().unwrap().unwrap();
        assert_eq!(answer, format!("removed {id}"));
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        drop(self.stdin.take()); // stdin closed: the script shuts the cluster down and exits
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(60) {
            if self.child.try_wait().unwrap().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn a_sweep_on_a_two_node_ray_cluster_that_loses_a_node_mid_group_matches_a_single_process_one() {
    let tmp = tempfile::tempdir().unwrap();
    let t0 = Instant::now();
    let mut cluster = Cluster::start(&tmp.path().join("cluster.log"));
    let up = t0.elapsed().as_secs_f64();
    let out = tmp.path().join("ray");
    let driver_log = tmp.path().join("driver.log");
    let t1 = Instant::now();
    let mut sweep = Command::new(qpa())
        .args(sweep_args(&out))
        .args(["--ray", &cluster.address, "--ray-gpus-per-group", "0", "--ray-max-retries", "2", "--python"])
        .arg(python())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&driver_log).unwrap())
        .spawn()
        .unwrap();
    // The first group to start: its qpa process is held stopped, and let run only in slices of a few
    // milliseconds, until it has checkpointed; then the node that trains it is killed. The loss lands
    // mid-group however fast this machine trains (unpaced, a group finished its 1,800 steps in 0.8 s, before
    // a node could be removed).
    let (victim, node, pid) = loop {
        assert!(t1.elapsed() < Duration::from_secs(120), "no group started: {}", std::fs::read_to_string(&driver_log).unwrap_or_default());
        assert!(
            sweep.try_wait().unwrap().is_none(),
            "the sweep ended before a group started: {}",
            std::fs::read_to_string(&driver_log).unwrap()
        );
        if let Some(started) = first_attempt(&out) {
            break started;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let first_run = groups(&out).into_iter().find(|g| g["group"] == victim).unwrap()["runs"][0].as_str().unwrap().to_string();
    let checkpointed = || {
        std::fs::read_dir(out.join(".checkpoints")).into_iter().flatten().map(|e| e.unwrap().path()).any(|p| {
            p.extension().is_some_and(|e| e == "ckpt") && p.file_stem().unwrap().to_string_lossy().rsplit_once('+').unwrap().0 == first_run
        })
    };
    while !checkpointed() {
        assert!(
            t1.elapsed() < Duration::from_secs(120),
            "group {victim} never checkpointed: {}",
            std::fs::read_to_string(group_log(&out, victim)).unwrap()
        );
        signal(pid, "CONT");
        std::thread::sleep(Duration::from_millis(3));
        signal(pid, "STOP");
    }
    assert!(!out.join(&first_run).join("finished").exists(), "group {victim} is held mid-group");
    assert!(cluster.nodes.contains(&node), "{node} is one of {:?}", cluster.nodes);
    cluster.remove_node(&node);
    // (the lost machine's processes go with it: the held qpa process too, should its worker's death miss it)
    signal(pid, "KILL");
    let status = loop {
        assert!(t1.elapsed() < Duration::from_secs(180), "the sweep did not finish: {}", std::fs::read_to_string(&driver_log).unwrap());
        if let Some(s) = sweep.try_wait().unwrap() {
            break s;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{}", std::fs::read_to_string(&driver_log).unwrap());
    let swept = t1.elapsed().as_secs_f64();
    let log = std::fs::read_to_string(group_log(&out, victim)).unwrap();
    let attempts: Vec<&str> = log.lines().filter(|l| l.contains(" attempt on node ")).collect();
    assert_eq!(attempts.len(), 2, "group {victim} ran once more after its node was lost:\n{log}");
    assert!(!attempts[1].contains(&node), "the retry ran on the surviving node:\n{log}");
    assert!(
        log.lines().any(|l| l.starts_with("resumed 2 runs at step ") && !l.ends_with("step 0")),
        "the retry went on from the checkpoint:\n{log}"
    );
    assert_same_logs(&out);
    let t2 = Instant::now();
    drop(cluster);
    eprintln!("ray: cluster up {up:.1} s, sweep with a lost node {swept:.1} s, shutdown {:.1} s", t2.elapsed().as_secs_f64());
}
