//! A sweep spread over processes: its groups listed for a driver (`qpa sweep --list-groups DIR`), a pool
//! of local processes with one device each (`--gpus 0,1` or `--workers N`), and a Ray cluster through the
//! driver in `python/qpa_ray.py` (`--ray ADDRESS`). Every process trains one group with
//! `qpa sweep --resume DIR --group K`; groups share nothing they write (each has its own run directories,
//! checkpoint and log), and a per-group lock keeps two processes off the same group.

use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, bail};
use serde::Serialize;

use qpa_core::config::RunPlan;

use crate::sweep;

/// The Ray driver, run with `python -c` so that the `qpa` binary needs no files beside it.
const RAY_DRIVER: &str = include_str!("../../../python/qpa_ray.py");

/// The lock file of `group` in the sweep `dir`: `.checkpoints/<first-run>+<n>.lock`.
pub fn lock_path(dir: &Path, group: &[RunPlan]) -> PathBuf {
    sweep::checkpoint_path(dir, group).with_extension("lock")
}

/// Take the lock of `group` in the sweep `dir` ([`lock_path`]), waiting while another process holds it. The
/// lock goes with the returned file (and with the process, however it ends). A finished group's lock file is
/// removed by its holder once the runs' `finished` markers are written: a process that still finds (or
/// makes) one then finds the group finished and skips it.
pub fn lock_group(dir: &Path, group: &[RunPlan]) -> Result<File> {
    let path = lock_path(dir, group);
    std::fs::create_dir_all(path.parent().expect("checkpoints live in a folder"))?;
    let file =
        File::options().create(true).truncate(false).write(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            eprintln!("{} is held by another process training this group: waiting for it", path.display());
            file.lock().with_context(|| format!("cannot lock {}", path.display()))?;
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(e).with_context(|| format!("cannot lock {}", path.display())),
    }
    Ok(file)
}

/// One group of a sweep, as `--list-groups` prints it (one JSON object a line).
#[derive(Debug, Clone, Serialize)]
pub struct GroupInfo {
    /// The index `--group` takes.
    pub group: usize,
    /// Its run directories, relative to the sweep directory.
    pub runs: Vec<String>,
    pub task: String,
    pub method: String,
    /// Every run of the group has its `finished` marker.
    pub finished: bool,
}

/// The groups of the sweep in `dir`, in the order `qpa sweep --resume` trains them.
pub fn groups(dir: &Path) -> Result<Vec<GroupInfo>> {
    let manifest = sweep::Manifest::load(dir)?;
    let labelled = sweep::plans(&manifest.configs, &manifest.sets)?;
    let groups = qpa_train::group_plans(labelled.into_iter().map(|(_, p)| p).collect());
    Ok(groups
        .iter()
        .enumerate()
        .map(|(g, runs)| GroupInfo {
            group: g,
            runs: runs.iter().map(|p| p.dir_name()).collect(),
            task: runs[0].config.run.task.clone(),
            method: runs[0].config.run.method.name().to_string(),
            finished: runs.iter().all(|p| dir.join(p.dir_name()).join(sweep::FINISHED).exists()),
        })
        .collect())
}

/// `qpa sweep --list-groups DIR`: the groups as JSON lines.
pub fn list_groups(dir: &Path) -> Result<()> {
    for g in groups(dir)? {
        println!("{}", serde_json::to_string(&g).expect("a group always serialises"));
    }
    Ok(())
}

/// Where a group's process writes its stderr, in pool and Ray runs.
pub fn group_log(dir: &Path, group: usize) -> PathBuf {
    dir.join(".checkpoints").join(format!("group-{group}.log"))
}

/// Which device each pool process gets.
#[derive(Debug, Clone, PartialEq)]
pub enum Slots {
    /// One process per GPU index, pinned to it (`QPA_GPU` and `CUDA_VISIBLE_DEVICES`).
    Gpus(Vec<usize>),
    /// This many processes sharing the `--device` (the CPU, or the default GPU).
    Workers(usize),
}

impl Slots {
    fn pins(&self) -> Vec<Option<usize>> {
        match self {
            Slots::Gpus(ids) => ids.iter().map(|&i| Some(i)).collect(),
            Slots::Workers(n) => vec![None; *n],
        }
    }
}

/// The interpreter of the Python package (`python -m qpa`), as Python names it (`sys.executable`), set by
/// the extension before it runs the command line. The process's own executable is no substitute: it is
/// the venv's symlink resolved, the base interpreter, which does not see the venv's packages (jax).
static PYTHON: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();

/// Under the Python package: start groups with `python` (its `sys.executable`) `-m qpa`.
pub fn set_python_interpreter(python: PathBuf) {
    let _ = PYTHON.set(python);
}

/// How to start this qpa again: under the Python package the interpreter it runs in with `-m qpa`, else
/// its executable `exe`, the binary itself (or an interpreter, if the package did not name one).
fn relaunch(python: Option<&Path>, exe: &Path) -> (PathBuf, Vec<&'static str>) {
    if let Some(python) = python {
        return (python.to_path_buf(), vec!["-m", "qpa"]);
    }
    let python = exe.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("python"));
    (exe.to_path_buf(), if python { vec!["-m", "qpa"] } else { vec![] })
}

/// [`relaunch`] for this process.
fn this_qpa() -> Result<(PathBuf, Vec<&'static str>)> {
    let exe = std::env::current_exe().context("cannot find the qpa binary")?;
    Ok(relaunch(PYTHON.get().map(PathBuf::as_path), &exe))
}

/// The command line of the process that trains `group` of the sweep in `dir`.
fn group_command(dir: &Path, group: usize, device: &str, precision: &str) -> Result<Command> {
    let (exe, prefix) = this_qpa()?;
    let mut cmd = Command::new(exe);
    cmd.args(prefix).args(["sweep", "--quiet", "--resume"]).arg(dir).args([
        "--group",
        &group.to_string(),
        "--device",
        device,
        "--matmul-precision",
        precision,
    ]);
    Ok(cmd)
}

/// `qpa sweep --gpus 0,1 | --workers N`: train the unfinished groups of the sweep in `dir`, as many at a
/// time as there are slots, each in its own process. A group that fails leaves its runs' `error.txt` and
/// its log; the others go on, and the error names every failed group.
pub fn run_pool(dir: &Path, slots: &Slots, device: &str, precision: &str) -> Result<()> {
    let pins = slots.pins();
    if pins.is_empty() {
        bail!("a pool needs at least one slot (--gpus 0,1,... or --workers N >= 1)");
    }
    let all = groups(dir)?;
    let mut todo: Vec<usize> = all.iter().filter(|g| !g.finished).map(|g| g.group).collect();
    todo.reverse(); // popped from the back: the sweep's order
    eprintln!("{} of {} groups to train on {} slots", todo.len(), all.len(), pins.len());
    let mut running: Vec<Option<(usize, Child)>> = (0..pins.len()).map(|_| None).collect();
    let mut failed: Vec<String> = Vec::new();
    let mut stopping: Option<qpa_train::stop::Signal> = None;
    loop {
        if stopping.is_none()
            && let Some(sig) = qpa_train::stop::requested()
        {
            // start nothing more; each running group checkpoints and exits on the signal passed on once
            // (group processes have process groups of their own, so only this one reaches them)
            eprintln!("{}: no more groups start; the running ones checkpoint and stop", sig.name());
            for (_, child) in running.iter().flatten() {
                let _ = Command::new("kill").arg(format!("-{}", sig.0)).arg(child.id().to_string()).status();
            }
            stopping = Some(sig);
            todo.clear();
        }
        for (slot, pin) in pins.iter().enumerate() {
            if running[slot].is_none()
                && let Some(g) = todo.pop()
            {
                let log = group_log(dir, g);
                std::fs::create_dir_all(log.parent().expect("logs live in a folder"))?;
                let mut cmd = group_command(dir, g, device, precision)?;
                if let Some(i) = pin {
                    cmd.env("QPA_GPU", i.to_string()).env("CUDA_VISIBLE_DEVICES", i.to_string());
                }
                let err = File::create(&log).with_context(|| format!("cannot write {}", log.display()))?;
                let child = cmd
                    .stdin(Stdio::null())
                    .stdout(Stdio::inherit())
                    .stderr(err)
                    .process_group(0)
                    .spawn()
                    .context("cannot start a group process")?;
                let on = pin.map(|i| format!("GPU {i}")).unwrap_or_else(|| format!("slot {slot}"));
                eprintln!("group {g} ({} runs): started on {on}, log {}", all[g].runs.len(), log.display());
                running[slot] = Some((g, child));
            }
        }
        if running.iter().all(Option::is_none) {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
        for r in running.iter_mut() {
            let Some((g, child)) = r else { continue };
            if let Some(status) = child.try_wait()? {
                if status.success() {
                    eprintln!("group {g}: finished");
                } else if stopping.is_some_and(|sig| status.code() == Some(sig.exit_code())) {
                    eprintln!("group {g}: stopped, its checkpoint written");
                } else {
                    eprintln!("group {g}: failed ({status}), see {}", group_log(dir, *g).display());
                    failed.push(format!("group {g} ({status}, log {})", group_log(dir, *g).display()));
                }
                *r = None;
            }
        }
    }
    if !failed.is_empty() {
        bail!("{} of the groups failed: {}; `qpa sweep --resume {}` continues them", failed.len(), failed.join("; "), dir.display());
    }
    if let Some(signal) = stopping {
        return Err(qpa_train::stop::Stopped { signal, step: None, checkpoint: Some(dir.join(".checkpoints")), labelling: false }.into());
    }
    Ok(())
}

/// How `qpa sweep --ray` runs its groups.
#[derive(Debug, Clone)]
pub struct RaySpec {
    /// The cluster: `HOST:PORT` of the head's GCS, or `auto`.
    pub address: String,
    /// GPUs each group's task asks for (0: CPU only).
    pub gpus_per_group: f64,
    /// Retries of a group whose worker was lost.
    pub max_retries: u32,
    /// The Python with `ray` installed.
    pub python: PathBuf,
}

/// `qpa sweep --ray ADDRESS`: hand the sweep in `dir` to the Ray driver, which submits one task per
/// unfinished group. `dir` and this binary must be at the same paths on every node (shared storage).
pub fn run_ray(dir: &Path, spec: &RaySpec, device: &str, precision: &str) -> Result<()> {
    let (exe, prefix) = this_qpa()?;
    if !prefix.is_empty() {
        bail!("--ray starts the qpa binary on every node, and this is `python -m qpa` ({}): run the sweep with the binary", exe.display());
    }
    let dir = std::path::absolute(dir).with_context(|| format!("cannot resolve {}", dir.display()))?;
    let status = Command::new(&spec.python)
        .arg("-c")
        .arg(RAY_DRIVER)
        .args(["--address", &spec.address, "--dir"])
        .arg(&dir)
        .arg("--qpa")
        .arg(&exe)
        .args(["--num-gpus", &spec.gpus_per_group.to_string(), "--max-retries", &spec.max_retries.to_string()])
        .args(["--device", device, "--matmul-precision", precision])
        .status()
        .with_context(|| {
            format!("cannot start the Ray driver with {} (set --python to the Python that has `ray`)", spec.python.display())
        })?;
    if !status.success() {
        bail!("the Ray driver failed ({status}); `qpa sweep --resume {} --ray {}` continues the sweep", dir.display(), spec.address);
    }
    Ok(())
}

/// Parse `--gpus 0,1,3`.
pub fn parse_gpus(s: &str) -> Result<Vec<usize>, String> {
    let ids: Result<Vec<usize>, _> = s.split(',').map(|t| t.trim().parse::<usize>()).collect();
    let ids = ids.map_err(|_| format!("--gpus takes device indices separated by commas (`0,1,2`), not `{s}`"))?;
    let mut seen = ids.clone();
    seen.sort();
    seen.dedup();
    if seen.len() != ids.len() {
        return Err(format!("--gpus names a device twice: `{s}`"));
    }
    Ok(ids)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gpu_lists_take_distinct_indices() {
        assert_eq!(parse_gpus("0,1, 3"), Ok(vec![0, 1, 3]));
        assert!(parse_gpus("0,0").unwrap_err().contains("twice"));
        assert!(parse_gpus("0,gpu1").unwrap_err().contains("`0,gpu1`"));
    }

    #[test]
    fn a_pool_under_the_python_package_starts_its_groups_with_python_m_qpa() {
        // a venv's interpreter as Python names it, though the process's executable is the base one
        let venv = Path::new("/opt/venv/bin/python");
        let (exe, prefix) = relaunch(Some(venv), Path::new("/usr/bin/python3.12"));
        assert_eq!((exe.as_path(), prefix), (venv, vec!["-m", "qpa"]));
        let (exe, prefix) = relaunch(None, Path::new("/usr/bin/python3.12"));
        assert_eq!((exe.as_path(), prefix), (Path::new("/usr/bin/python3.12"), vec!["-m", "qpa"]));
        let (exe, prefix) = relaunch(None, Path::new("/opt/qpa/bin/qpa"));
        assert_eq!((exe.as_path(), prefix), (Path::new("/opt/qpa/bin/qpa"), Vec::<&str>::new()));
    }
}
