//! Checkpoint and resume: a sweep killed with SIGKILL at random moments and resumed each time ends with
//! the same logs as one that was never interrupted, and runs that had finished are never touched again.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng as _, SeedableRng};

use crate::util::{qpa, write};

/// QPA (preferences, sessions, hybrid replay, the reward diagnostic) and SAC on nav2d, small networks, two
/// seeds each.
fn configs(dir: &Path) -> Vec<String> {
    let common = "--set run.total_steps=4500 --set run.seed_steps=300 --set run.eval_every=900 --set run.seeds=[0,1] \
                  --set sac.hidden_dim=32 --set sac.batch_size=32 --set sac.replay_capacity=5000 --set pebble.unsup_steps=300 \
                  --set query.every=900 --set reward.diagnostic_pairs=20";
    let sac = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_sac.toml")).unwrap();
    let qpa_cfg = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_qpa.toml")).unwrap();
    let a = write(dir, "a_sac.toml", &sac);
    let b = write(dir, "b_qpa.toml", &qpa_cfg);
    let mut args = vec!["--config".into(), a.display().to_string(), "--config".into(), b.display().to_string()];
    args.extend(common.split_whitespace().map(String::from));
    args
}

/// `qpa sweep` of `cfg` into `out`, checkpointing every `every` steps per run.
fn sweep_args(cfg: &[String], every: u64, out: &Path) -> Vec<String> {
    let mut a = vec![
        "sweep".to_string(),
        "--quiet".into(),
        "--checkpoint-every".into(),
        every.to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    a.extend(cfg.iter().cloned());
    a
}

/// `qpa sweep --quiet --resume DIR`: what a researcher types after a kill or a stop.
fn resume_args(dir: &Path) -> Vec<String> {
    vec!["sweep".to_string(), "--quiet".into(), "--resume".into(), dir.display().to_string()]
}

fn spawn(args: &[String]) -> Child {
    Command::new(qpa()).args(args).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
}

/// Every CSV of every run, without the wall-clock `duration` column.
pub fn logs(dir: &Path) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut runs: Vec<_> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir() && !p.ends_with(".checkpoints")).collect();
    runs.sort();
    for r in runs {
        for f in ["train.csv", "eval.csv", "sessions.csv", "reward_diag.csv"] {
            let p = r.join(f);
            if p.exists() {
                out.push((
                    p.strip_prefix(dir).unwrap().display().to_string(),
                    crate::preferences::without_duration(&std::fs::read_to_string(&p).unwrap()),
                ));
            }
        }
    }
    out
}

/// Assert that `other` holds the same run logs as `clean` (names, then contents without `duration`); `what`
/// prefixes the messages. Returns how many logs there are.
fn assert_same_logs_as(clean: &Path, other: &Path, what: &str) -> usize {
    let (want, got) = (logs(clean), logs(other));
    assert_eq!(want.iter().map(|(n, _)| n).collect::<Vec<_>>(), got.iter().map(|(n, _)| n).collect::<Vec<_>>(), "{what}");
    for ((name, a), (_, b)) in want.iter().zip(&got) {
        assert_eq!(a, b, "{what}{name} differs from the uninterrupted sweep's");
    }
    want.len()
}

#[test]
fn a_sweep_killed_at_twenty_random_points_and_resumed_matches_an_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (clean, killed) = (tmp.path().join("clean"), tmp.path().join("killed"));
    let cfg = configs(tmp.path());
    let sweep = |out: &Path| sweep_args(&cfg, 150, out);
    let t0 = Instant::now();
    let status = spawn(&sweep(&clean)).wait_with_output().unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let clean_secs = t0.elapsed().as_secs_f64();

    let resume = resume_args(&killed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20);
    // 20 kill points at random, their waits adding up to a quarter of the uninterrupted sweep's time: every
    // restart also redoes the work since its checkpoint, so the sweep cannot finish before the 20th kill
    // (which waits for the first group to finish, then for its share).
    let raw: Vec<f64> = (0..20).map(|_| rng.random_range(0.2..1.8)).collect();
    let waits: Vec<f64> = raw.iter().map(|x| x / raw.iter().sum::<f64>() * 0.25 * clean_secs).collect();
    let (mut kills, mut finished_early) = (0, false);
    // Runs found finished after a kill, with their logs then: later resumes must leave them as they were.
    let mut finished_seen: Vec<(String, String)> = Vec::new();
    while kills < 20 {
        let first = sweep(&killed);
        let mut child = spawn(if kills == 0 { &first } else { &resume });
        // kill somewhere in a window that scales with how long the whole sweep takes here
        if kills == 19 {
            // the last kill comes after the first group finished, so a resume must skip finished runs
            let any_finished = || std::fs::read_dir(&killed).unwrap().any(|e| e.unwrap().path().join("finished").exists());
            while !any_finished() && child.try_wait().unwrap().is_none() {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        let wait = Duration::from_secs_f64(waits[kills]);
        let deadline = Instant::now() + wait;
        while Instant::now() < deadline && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(5));
        }
        if let Some(st) = child.try_wait().unwrap() {
            assert!(st.success(), "a resumed sweep failed: {}", String::from_utf8_lossy(&child.wait_with_output().unwrap().stderr));
            finished_early = true;
            break;
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        kills += 1;
        for (name, text) in logs(&killed) {
            let run = killed.join(name.split('/').next().unwrap());
            if run.join("finished").exists() {
                match finished_seen.iter().find(|(n, _)| *n == name) {
                    Some((_, before)) => assert_eq!(before, &text, "{name} changed after its run had finished"),
                    None => finished_seen.push((name, text)),
                }
            }
        }
    }
    assert!(!finished_early && kills == 20, "the sweep finished after {kills} kills: make it longer");
    let last = spawn(&resume).wait_with_output().unwrap();
    assert!(last.status.success(), "{}", String::from_utf8_lossy(&last.stderr));

    assert_eq!(assert_same_logs_as(&clean, &killed, ""), 12, "2 SAC runs x 2 logs + 2 QPA runs x 4 logs");
    // and every run keeps the same networks as it would have, byte for byte
    for run in std::fs::read_dir(&clean).unwrap().map(|e| e.unwrap().path()).filter(|p| p.join("config.toml").exists()) {
        let name = run.file_name().unwrap();
        let agent = |root: &Path| std::fs::read(root.join(name).join("agent.safetensors")).unwrap();
        assert!(agent(&clean) == agent(&killed), "{name:?}: agent.safetensors differs from the uninterrupted sweep's");
    }
    assert!(!finished_seen.is_empty(), "some run had finished before the last kill");
    eprintln!("20 kills, {} run logs found finished along the way, all unchanged; clean sweep {clean_secs:.1} s", finished_seen.len());
}

#[test]
fn a_sweep_sent_sigterm_checkpoints_where_it_is_and_its_resume_matches_an_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (clean, stopped) = (tmp.path().join("clean"), tmp.path().join("stopped"));
    let cfg = configs(tmp.path());
    // no periodic checkpoint within the 4500 steps: the only one is the one the signal asks for
    let sweep = |out: &Path| sweep_args(&cfg, 1000000, out);
    let t0 = Instant::now();
    let out = spawn(&sweep(&clean)).wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let clean_secs = t0.elapsed().as_secs_f64();

    let mut child = spawn(&sweep(&stopped));
    // into the second group (QPA: preferences, sessions, hybrid replay), then a while further
    let any_finished = || std::fs::read_dir(&stopped).is_ok_and(|mut d| d.any(|e| e.unwrap().path().join("finished").exists()));
    while !any_finished() && child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_secs_f64(0.15 * clean_secs));
    assert!(child.try_wait().unwrap().is_none(), "the sweep finished before the signal: make it longer");
    let kill = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(128 + 15), "exit code of a SIGTERM stop; stderr:\n{stderr}");
    assert!(stderr.contains("stopped by SIGTERM at step"), "{stderr}");
    let until = stderr.lines().find(|l| l.starts_with("until the stop: ")).unwrap_or_else(|| panic!("no timing at the stop: {stderr}"));
    assert!(until.contains(" steps per run in ") && until.contains("sessions "), "{until}");
    let ckpts: Vec<_> = std::fs::read_dir(stopped.join(".checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "ckpt"))
        .collect();
    assert_eq!(ckpts.len(), 1, "one checkpoint, of the group that was training: {ckpts:?}");
    assert!(!stopped.read_dir().unwrap().any(|e| e.unwrap().path().join("error.txt").exists()), "a stop is not an error");

    let resume = resume_args(&stopped);
    let out = spawn(&resume).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resumed 2 runs at step"), "the QPA group went on from the signal's checkpoint: {stderr}");
    // its timing counts the steps this process trained, from the checkpoint's step to the end (4500)
    let from: u64 = stderr.split("resumed 2 runs at step ").nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap();
    let timing = stderr.lines().find(|l| l.contains(" timing: ")).unwrap_or_else(|| panic!("no timing line: {stderr}"));
    assert!(timing.contains(&format!(" timing: {} steps per run in ", 4500 - from)), "{timing} (resumed at {from})");
    assert_same_logs_as(&clean, &stopped, "");
}

#[test]
fn a_damaged_checkpoint_or_one_of_another_layout_is_refused_by_name_and_the_logs_are_kept() {
    // (every layout begins with its version number, one byte while it is below 128)
    // (what was done to the file, how, and the refusal's words)
    type Damage = (&'static str, fn(&mut Vec<u8>), &'static str);
    let damages: [Damage; 2] =
        [("cut in half", |b| b.truncate(b.len() / 2), "is damaged"), ("of layout 1", |b| b[0] = 1, "has layout version 1, this qpa reads")];
    for (what, damage, refusal) in damages {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("s");
        let cfg = write(tmp.path(), "c.toml", crate::util::TINY_NAV2D);
        let mut child = Command::new(qpa())
            .args(["sweep", "--quiet", "--checkpoint-every", "60", "--out", out.to_str().unwrap(), "--config", cfg.to_str().unwrap()])
            .args(["--set", "run.total_steps=3000"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // let it write a checkpoint, then stop it and damage the checkpoint
        let ck_dir = out.join(".checkpoints");
        let t0 = Instant::now();
        // (the group's lock file is there from the start: wait for the checkpoint itself)
        let has_ckpt =
            || std::fs::read_dir(&ck_dir).map(|d| d.flatten().any(|e| e.path().extension().is_some_and(|x| x == "ckpt"))).unwrap_or(false);
        while t0.elapsed() < Duration::from_secs(60) && !has_ckpt() {
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(100));
        child.kill().unwrap();
        child.wait().unwrap();
        let ck =
            std::fs::read_dir(&ck_dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.extension().is_some_and(|e| e == "ckpt")).unwrap();
        let mut bytes = std::fs::read(&ck).unwrap();
        damage(&mut bytes);
        std::fs::write(&ck, &bytes).unwrap();
        let run = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().path()).find(|p| p.join("train.csv").exists()).unwrap();
        let before = std::fs::read(run.join("train.csv")).unwrap();
        let res = Command::new(qpa()).args(resume_args(&out)).output().unwrap();
        assert!(!res.status.success(), "a checkpoint {what} was resumed");
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(err.contains(refusal) && err.contains(&ck.display().to_string()), "a checkpoint {what}: {err}");
        assert_eq!(std::fs::read(run.join("train.csv")).unwrap(), before, "a refused resume changes no log ({what})");
    }
}

#[test]
fn a_prefppo_sweep_killed_after_its_checkpoints_resumes_to_the_uninterrupted_logs() {
    let tmp = tempfile::tempdir().unwrap();
    let (clean, killed) = (tmp.path().join("clean"), tmp.path().join("killed"));
    let cfg = vec![
        "--config".to_string(),
        concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_prefppo.toml").into(),
        "--set".into(),
        "run.seeds=[0,1]".into(),
    ];
    // 16 envs x 30 steps = 480 steps per rollout: a checkpoint every second rollout, 12 rollouts in all
    let sweep = |out: &Path| sweep_args(&cfg, 960, out);
    let out = spawn(&sweep(&clean)).wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // killed (SIGKILL) twice: once in pretraining or just after its first session, once later
    let has_checkpoint = |dir: &Path| {
        std::fs::read_dir(dir.join(".checkpoints"))
            .is_ok_and(|d| d.filter_map(|e| e.ok()).any(|e| e.path().extension().is_some_and(|x| x == "ckpt")))
    };
    let mut args = sweep(&killed);
    for kills in 0..2 {
        let mut child = spawn(&args);
        let start = Instant::now();
        while !has_checkpoint(&killed) && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(2));
        }
        // a while past the (first) checkpoint: the kill lands mid-rollout
        std::thread::sleep(Duration::from_millis(150 + 200 * kills) + start.elapsed() / 4);
        assert!(child.try_wait().unwrap().is_none(), "the sweep finished before kill {kills}: make it longer");
        child.kill().unwrap();
        child.wait().unwrap();
        args = resume_args(&killed);
    }
    let out = spawn(&args).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resumed 2 runs at step"), "the PrefPPO group went on from its checkpoint: {stderr}");
    assert_eq!(assert_same_logs_as(&clean, &killed, ""), 6, "2 PrefPPO runs x train, eval, sessions");
}

#[test]
fn a_prefppo_sweep_sent_sigterm_inside_a_rollout_or_its_update_stops_there_and_resumes_to_the_uninterrupted_logs() {
    // (on the GPU box B-Pref's walker preset did not stop within 90 s of a SIGTERM: it looked for a stop
    // only between rollouts, and one rollout with its 50 pretraining passes took longer.) Two shapes of the nav2d preset:
    // one where nearly all the time is the update's (80 passes of 30 minibatches a rollout), one where nearly
    // all of it is the rollout's (one pass of one minibatch); each is stopped at random moments until the stop
    // lands in the phase it is made for, and every stop's resume must give the uninterrupted logs.
    let preset = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/nav2d_prefppo.toml");
    // (evaluations mid-rollout, at 1008 and 2000: one on a rollout's last step would take a stop during it
    // at the update's first minibatch)
    let common =
        "--set run.seeds=[0,1] --set run.total_steps=2400 --set run.eval_every=1000 --set query.max_feedback=2 --set reward.update=20";
    let shapes = [
        ("inside a rollout's update", "--set ppo.n_epochs=80 --set ppo.unsup_epochs=80 --set ppo.batch_size=16"),
        ("inside a rollout (after", "--set ppo.n_epochs=1 --set ppo.unsup_epochs=1 --set ppo.batch_size=480"),
    ];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
    for (phase, sets) in shapes {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = vec!["--config".to_string(), preset.into()];
        cfg.extend(common.split_whitespace().chain(sets.split_whitespace()).map(String::from));
        let clean = tmp.path().join("clean");
        let t0 = Instant::now();
        // no periodic checkpoint: the only one is the one the signal asks for
        let out = spawn(&sweep_args(&cfg, 1_000_000, &clean)).wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let clean_secs = t0.elapsed().as_secs_f64();
        let mut landed = false;
        // (up to 8 tries: under the whole suite's load on 2 cores, one CI run saw 4 miss the rollout phase)
        for attempt in 0..8 {
            let stopped = tmp.path().join(format!("stopped{attempt}"));
            let child = spawn(&sweep_args(&cfg, 1_000_000, &stopped));
            std::thread::sleep(Duration::from_secs_f64(rng.random_range(0.3..0.7) * clean_secs));
            // (a sweep that finished before the signal, on a less loaded machine than the clean one saw, is
            // an attempt that landed nowhere)
            let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
            let out = child.wait_with_output().unwrap();
            let stderr = String::from_utf8_lossy(&out.stderr);
            if out.status.success() {
                continue;
            }
            assert_eq!(out.status.code(), Some(128 + 15), "exit code of a SIGTERM stop; stderr:\n{stderr}");
            assert!(stderr.contains("stopped by SIGTERM at step"), "{stderr}");
            let here = stderr.contains(phase);
            let resume = resume_args(&stopped);
            let out = spawn(&resume).wait_with_output().unwrap();
            let resumed = String::from_utf8_lossy(&out.stderr);
            assert!(out.status.success(), "{resumed}");
            if here {
                assert!(resumed.contains("resumed 2 runs at step") && resumed.contains(phase), "went on from inside: {resumed}");
            }
            assert_eq!(
                assert_same_logs_as(&clean, &stopped, &format!("{phase}, attempt {attempt}: ")),
                6,
                "2 runs x train, eval, sessions"
            );
            if here {
                let line = stderr.lines().find(|l| l.contains(phase)).unwrap_or_default();
                eprintln!("{phase}: attempt {attempt} stopped {line}; its resume gave the uninterrupted logs");
                landed = true;
                break;
            }
        }
        assert!(landed, "eight SIGTERMs at random moments never landed {phase}");
    }
}

#[test]
fn surf_and_mrn_sweeps_killed_one_step_after_a_session_resume_to_the_uninterrupted_logs() {
    // (in the GPU sweep of results/walker_walk-100-h100-2026-12-13-short-schedule/ SURF and MRN stalled after a
    // resume at a session; on the CPU their resumes from one step after a session must at least give the
    // uninterrupted logs)
    for method in ["surf", "mrn"] {
        let tmp = tempfile::tempdir().unwrap();
        let (clean, killed) = (tmp.path().join("clean"), tmp.path().join("killed"));
        let preset = format!("{}/../../configs/nav2d_{method}.toml", env!("CARGO_MANIFEST_DIR"));
        let mut cfg = vec!["--config".to_string(), preset];
        let common = "--set run.total_steps=2000 --set run.seeds=[0,1] --set sac.hidden_dim=32 --set sac.batch_size=32 \
                      --set run.eval_every=1000 --set query.every=5000";
        cfg.extend(common.split_whitespace().map(String::from));
        // one session, at step 1001: the group checkpoints before it (step 1001) and, every 1002 steps, one
        // step after it; no checkpoint comes later in the run's 2000 steps
        let out = spawn(&sweep_args(&cfg, 1_000_000, &clean)).wait_with_output().unwrap();
        assert!(out.status.success(), "{method}: {}", String::from_utf8_lossy(&out.stderr));
        let mut child = spawn(&sweep_args(&cfg, 1002, &killed));
        let sessions = killed.join(format!("nav2d__{method}__8__0/sessions.csv"));
        let ckpt = || {
            std::fs::read_dir(killed.join(".checkpoints"))
                .ok()?
                .flatten()
                .find(|e| e.path().extension().is_some_and(|x| x == "ckpt"))
                .and_then(|e| e.metadata().ok()?.modified().ok())
        };
        // the checkpoint after the session: written after the session's row
        let after_session = || {
            let logged = std::fs::read_to_string(&sessions).is_ok_and(|t| t.lines().count() > 1);
            logged && ckpt().zip(std::fs::metadata(&sessions).and_then(|m| m.modified()).ok()).is_some_and(|(c, s)| c > s)
        };
        while !after_session() && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(2));
        }
        assert!(child.try_wait().unwrap().is_none(), "{method}: the sweep finished before its checkpoint was seen");
        child.kill().unwrap(); // SIGKILL, some way past the checkpoint
        child.wait().unwrap();
        let out = spawn(&resume_args(&killed)).wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{method}: {stderr}");
        assert!(stderr.contains("resumed 2 runs at step 1002"), "{method}: went on from the checkpoint after the session: {stderr}");
        assert_eq!(assert_same_logs_as(&clean, &killed, &format!("{method}: ")), 6, "{method}: 2 runs x train, eval, sessions");
    }
}

/// A SURF session whose reward training takes seconds: a SIGTERM inside it ends the group at once, not after
/// the training, and the resume, from the checkpoint the group made just before the session, runs the
/// session again to the uninterrupted logs (on the GPU box SURF's training outlasted the stop's grace).
#[test]
fn a_sweep_sent_sigterm_inside_a_sessions_reward_training_stops_there_and_resumes_to_the_uninterrupted_logs() {
    let tmp = tempfile::tempdir().unwrap();
    let (clean, stopped) = (tmp.path().join("clean"), tmp.path().join("stopped"));
    let preset = format!("{}/../../configs/nav2d_surf.toml", env!("CARGO_MANIFEST_DIR"));
    let mut cfg = vec!["--config".to_string(), preset];
    // one session, at step 1001, of ceil(60000 x 1 label / 16) = 3750 minibatches
    let common = "--set run.total_steps=1100 --set run.seeds=[0,1] --set sac.hidden_dim=16 --set sac.batch_size=16 \
                  --set run.eval_every=1100 --set query.every=5000 --set reward.update=60000 --set reward.batch_size=16";
    cfg.extend(common.split_whitespace().map(String::from));
    let out = spawn(&sweep_args(&cfg, 1_000_000, &clean)).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let trained = |log: &str| -> Option<f64> {
        let l = log.lines().find(|l| l.starts_with("session at step 1001: labelled"))?;
        l.split(") in ").nth(1)?.split(" s").next()?.parse().ok()
    };
    let session_s = trained(&stderr).unwrap_or_else(|| panic!("no session line with its training time: {stderr}"));
    assert!(session_s > 1.0, "the session's training took {session_s} s: too short to land a signal in; raise reward.update");

    let mut child = spawn(&sweep_args(&cfg, 1_000_000, &stopped));
    let has_ckpt = || {
        std::fs::read_dir(stopped.join(".checkpoints"))
            .is_ok_and(|d| d.flatten().any(|e| e.path().extension().is_some_and(|x| x == "ckpt")))
    };
    // with no periodic checkpoint in the run, the first is the one before the session
    while !has_ckpt() && child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_secs_f64((0.25 * session_s).min(2.0)));
    assert!(child.try_wait().unwrap().is_none(), "the sweep finished before the signal");
    let t0 = Instant::now();
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    let out = child.wait_with_output().unwrap();
    let took = t0.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(128 + 15), "exit code of a SIGTERM stop; stderr:\n{stderr}");
    assert!(stderr.contains("stopped by SIGTERM at step 1001"), "{stderr}");
    assert!(trained(&stderr).is_none(), "the session did not finish its training: {stderr}");
    assert!(took < 0.5 * session_s, "stopped {took:.2} s after the signal, inside a {session_s:.2} s training");

    let out = spawn(&resume_args(&stopped)).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resumed 2 runs at step 1001"), "went on from the checkpoint before the session: {stderr}");
    assert_eq!(assert_same_logs_as(&clean, &stopped, ""), 6, "2 runs x train, eval, sessions");
}

/// The same on dm_control's walker (the cpu backend, through the Python bridge): a checkpoint in the middle of
/// an episode holds the physics' whole integration state, solver warm start included, so the episode it cut
/// goes on as if it had not been cut, to the last digit of its return.
#[test]
fn a_walker_sweep_on_dm_control_killed_after_a_checkpoint_mid_episode_resumes_to_the_uninterrupted_logs() {
    assert_a_kill_mid_episode_resumes_exactly(
        "walker_walk_sac.toml",
        "--set env.backend=\"cpu\" --set sac.hidden_dim=16 --set sac.batch_size=16",
        "walker, cpu backend: ",
    );
}

/// The host backend the same way: each MetaWorld worker pickles its environments, with MuJoCo's model changes
/// (the door and lock MetaWorld moved at the reset) and integration state saved apart.
#[test]
fn a_metaworld_sweep_on_the_host_backend_killed_after_a_checkpoint_mid_episode_resumes_to_the_uninterrupted_logs() {
    assert_a_kill_mid_episode_resumes_exactly(
        "metaworld_door-unlock_sac.toml",
        "--set env.workers=2 --set sac.hidden_dim=16 --set sac.batch_size=16",
        "MetaWorld door-unlock, host backend: ",
    );
}

/// One seed of `config` (under configs/) with `sets`, in 400-step episodes, swept to step 1,200 twice: once
/// whole, once SIGKILLed after its checkpoint at step 500 (100 steps into the second episode) and resumed.
/// The two must write the same logs.
fn assert_a_kill_mid_episode_resumes_exactly(config: &str, sets: &str, what: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let (clean, killed) = (tmp.path().join("clean"), tmp.path().join("killed"));
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(config)).unwrap();
    let path = write(tmp.path(), config, &text);
    let cfg: Vec<String> = ["--config", &path.display().to_string()]
        .into_iter()
        .chain(
            "--set run.seeds=[0] --set run.total_steps=1200 --set run.seed_steps=200 --set run.eval_every=1200 \
             --set run.eval_episodes=1 --set env.episode_len=400 --set sac.replay_capacity=2000"
                .split_whitespace(),
        )
        .chain(sets.split_whitespace())
        .map(String::from)
        .collect();
    let out = spawn(&sweep_args(&cfg, 500, &clean)).wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let mut child = spawn(&sweep_args(&cfg, 500, &killed));
    let ckpt = || {
        std::fs::read_dir(killed.join(".checkpoints"))
            .is_ok_and(|mut d| d.any(|e| e.unwrap().path().extension().is_some_and(|x| x == "ckpt")))
    };
    while !ckpt() && child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(child.try_wait().unwrap().is_none(), "the sweep finished before its checkpoint at step 500 was seen");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let out = spawn(&resume_args(&killed)).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resumed 1 runs at step 500"), "the run went on from the mid-episode checkpoint: {stderr}");
    assert_eq!(assert_same_logs_as(&clean, &killed, what), 2, "train.csv and eval.csv");
}
