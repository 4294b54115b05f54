//! The host backend: Python environments (MetaWorld v3, any Gymnasium id) stepped in worker processes,
//! each under its own interpreter (`env.python`), so MetaWorld's mujoco 3.3 lives in a venv apart from
//! MJX's mujoco 4.
//!
//! Each worker (`host_env/worker.py`) owns a contiguous slice of the `R × E` environments. Actions,
//! observations, rewards, flags and infos cross through one file in `/dev/shm` that the workers map
//! (numpy memmap) and this side reads and writes with positioned I/O, one write and one read per batched
//! step; a one-line command and a one-line JSON answer on each worker's stdin/stdout are the handshake.
//! The file is unlinked as soon as every worker has mapped it, so nothing is left behind even if this
//! process is killed. No `unsafe`: the page cache makes `pread`/`pwrite` and the workers' mappings see the
//! same pages.
//!
//! A worker that raises, dies or does not answer within `env.worker_timeout` ends the pool: the error names
//! the worker, its environments and the task, and carries the Python traceback (for a hung worker, the
//! stack `faulthandler` dumps on SIGUSR1 before it is killed). Every worker is killed and reaped on drop.
//! Checkpoints: each worker pickles its environments (a MuJoCo environment's model changes and integration
//! state apart from the rest, `host_env/worker.py`), and a restored pool steps exactly as the saved one.
//! What this does not do: restart workers, or step some workers while others are slow.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::FileExt;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use qpa_core::config::EnvConfig;
use serde_json::{Value, json};

use crate::{BatchEnv, EnvError, EnvSpec, Result, StepResult, Stepping};

/// The MetaWorld v3 tasks: our name and MetaWorld's environment name.
pub const METAWORLD_TASKS: &[(&str, &str)] =
    &[("metaworld_door-unlock", "door-unlock-v3"), ("metaworld_drawer-open", "drawer-open-v3"), ("metaworld_door-open", "door-open-v3")];

/// Where the MetaWorld venv is when neither `env.python` nor `$QPA_METAWORLD_PYTHON` says otherwise.
pub const METAWORLD_VENV: &str = ".cache/qpa-metaworld-venv";

/// The start of a worker (imports, making its environments) may take at least this long, plus
/// [`START_PER_ENV`] for each of its environments (a MetaWorld env takes ~0.3 s to make).
const MIN_START_TIMEOUT: Duration = Duration::from_secs(30);
const START_PER_ENV: Duration = Duration::from_secs(2);
/// How much of a worker's stderr an error quotes.
const STDERR_TAIL: usize = 6000;

/// The `[env]` keys the host backend reads.
#[derive(Debug, Clone, PartialEq)]
pub struct HostOptions {
    pub python: String,
    pub gym_id: String,
    /// `gymnasium.make` keyword arguments, as JSON.
    pub gym_kwargs: Value,
    pub workers: usize,
    pub timeout: Duration,
}

impl Default for HostOptions {
    fn default() -> Self {
        HostOptions::from(&EnvConfig::default())
    }
}

impl From<&EnvConfig> for HostOptions {
    fn from(c: &EnvConfig) -> Self {
        HostOptions {
            python: c.python.clone(),
            gym_id: c.gym_id.clone(),
            gym_kwargs: serde_json::to_value(&c.gym_kwargs).unwrap_or(Value::Null),
            workers: c.workers,
            timeout: Duration::from_secs_f64(c.worker_timeout.max(1e-3)),
        }
    }
}

/// What a worker makes: `kind` (`metaworld` or `gym`), the id, and the keyword arguments.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTask {
    pub kind: &'static str,
    pub id: String,
    pub kwargs: Value,
}

impl HostTask {
    /// The worker's task for our task name; `None` if the host backend does not run it.
    pub fn resolve(task: &str, opts: &HostOptions) -> Option<Self> {
        if task == "gym" {
            let kwargs = if opts.gym_kwargs.is_null() { json!({}) } else { opts.gym_kwargs.clone() };
            return Some(HostTask { kind: "gym", id: opts.gym_id.clone(), kwargs });
        }
        METAWORLD_TASKS.iter().find(|(ours, _)| *ours == task).map(|(_, mw)| HostTask {
            kind: "metaworld",
            id: mw.to_string(),
            kwargs: json!({}),
        })
    }

    /// The interpreter: `env.python`, else the MetaWorld venv's or `python3`.
    pub fn python(&self, opts: &HostOptions) -> String {
        if !opts.python.is_empty() {
            return opts.python.clone();
        }
        if self.kind == "metaworld" {
            if let Ok(p) = std::env::var("QPA_METAWORLD_PYTHON")
                && !p.is_empty()
            {
                return p;
            }
            let home = std::env::var("HOME").unwrap_or_default();
            return format!("{home}/{METAWORLD_VENV}/bin/python");
        }
        "python3".into()
    }

    fn label(&self) -> String {
        match self.kind {
            "gym" => format!("gymnasium `{}`", self.id),
            _ => format!("MetaWorld `{}`", self.id),
        }
    }
}

/// Split `n` environments over `w` workers as evenly as possible, in order: `[lo, hi)` per worker.
pub fn slices(n: usize, w: usize) -> Vec<(usize, usize)> {
    let w = w.clamp(1, n.max(1));
    (0..w).map(|k| (k * n / w, (k + 1) * n / w)).collect()
}

/// Offsets (in f32s) of the shared file's regions for `n` environments. The workers compute the same
/// layout (`host_env/worker.py`, `Layout`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub n: usize,
    pub obs: usize,
    pub act: usize,
    pub info: usize,
}

impl Layout {
    /// actions `[n, act]`, then the outputs: next_obs `[n, obs]`, obs `[n, obs]`, reward, terminated,
    /// truncated, nan_reset `[n]` each (flags as 0/1), info `[n, info]`.
    pub fn output_start(&self) -> usize {
        self.n * self.act
    }
    pub fn total(&self) -> usize {
        self.n * (self.act + 2 * self.obs + 4 + self.info)
    }
}

/// Turn the output region (as f32s) into a step result.
pub fn unpack(l: &Layout, out: &[f32]) -> StepResult {
    let (n, o) = (l.n, l.obs);
    let mut at = 0;
    let mut take = |len: usize| {
        let s = &out[at..at + len];
        at += len;
        s
    };
    let next_obs = take(n * o).to_vec();
    let obs = take(n * o).to_vec();
    let reward = take(n).to_vec();
    let flag = |s: &[f32]| s.iter().map(|x| *x != 0.0).collect::<Vec<bool>>();
    let terminated = flag(take(n));
    let truncated = flag(take(n));
    let nan_reset = flag(take(n));
    let info = take(n * l.info).to_vec();
    StepResult { next_obs, obs, reward, terminated, truncated, info, nan_reset }
}

/// How a process ended, in words.
pub fn describe_exit(status: Option<ExitStatus>) -> String {
    match status {
        None => "was still running (killed now)".into(),
        Some(s) => match (s.code(), s.signal()) {
            (Some(c), _) => format!("exited with status {c}"),
            (None, Some(9)) => "was killed by signal 9 (SIGKILL)".into(),
            (None, Some(11)) => "crashed with signal 11 (SIGSEGV)".into(),
            (None, Some(sig)) => format!("was killed by signal {sig}"),
            (None, None) => format!("ended ({s})"),
        },
    }
}

enum Msg {
    Line(usize, String),
    Eof(usize),
}

/// The last bytes a worker wrote to stderr, and whether it has closed it.
#[derive(Default)]
struct Tail {
    text: Mutex<String>,
    closed: AtomicBool,
}

struct Worker {
    child: Child,
    stdin: Option<ChildStdin>,
    stderr: Arc<Tail>,
    lo: usize,
    hi: usize,
}

/// `n` environments of one task in worker processes.
pub struct HostPool {
    spec: EnvSpec,
    task: HostTask,
    workers: Vec<Worker>,
    rx: Receiver<Msg>,
    shm: File,
    layout: Layout,
    timeout: Duration,
    /// The error that ended the pool: every later call returns it again.
    failed: Option<String>,
    /// Environments reset because their state went non-finite, so far (`env/nan_resets`).
    pub nan_resets: u64,
}

static POOL_COUNTER: AtomicU64 = AtomicU64::new(0);

fn shm_path() -> PathBuf {
    let dir = if Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
    let k = POOL_COUNTER.fetch_add(1, Ordering::Relaxed);
    dir.join(format!("qpa-host-{}-{k}", std::process::id()))
}

impl HostPool {
    /// Start the workers of `task` (our task name) with one seed per environment and time limit
    /// `episode_len`. `root` is where `host_env/` lives.
    pub fn new(task: &str, opts: &HostOptions, seeds: &[u64], episode_len: usize, root: &str) -> Result<Self> {
        let host = HostTask::resolve(task, opts).ok_or_else(|| EnvError::UnknownTask(task.to_string()))?;
        if seeds.is_empty() {
            return Err(EnvError::Host(format!("no environments of {task} to make (one seed per environment)")));
        }
        let python = host.python(opts);
        let script = Path::new(root).join("host_env").join("worker.py");
        if !script.is_file() {
            return Err(EnvError::Host(format!("{} not found (QPA_PYTHON_PATH or the source tree must hold host_env/)", script.display())));
        }
        let n = seeds.len();
        let workers = if opts.workers == 0 { std::thread::available_parallelism().map(|p| p.get()).unwrap_or(1) } else { opts.workers };
        let path = shm_path();
        let shm = File::options()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| EnvError::Host(format!("cannot create the shared buffer {}: {e}", path.display())))?;
        let (tx, rx) = mpsc::channel();
        let mut pool = HostPool {
            spec: EnvSpec { name: task.to_string(), obs_dim: 0, act_dim: 0, episode_len, info_names: vec![] },
            task: host,
            workers: vec![],
            rx,
            shm,
            layout: Layout { n, obs: 0, act: 0, info: 0 },
            timeout: opts.timeout,
            failed: None,
            nan_resets: 0,
        };
        let started = pool.start(&python, &script, &path, seeds, episode_len, workers, tx);
        // Mapped by every worker, or failed: either way the name is no longer needed.
        let _ = std::fs::remove_file(&path);
        started?;
        Ok(pool)
    }

    fn start(
        &mut self,
        python: &str,
        script: &Path,
        path: &Path,
        seeds: &[u64],
        episode_len: usize,
        workers: usize,
        tx: Sender<Msg>,
    ) -> Result<()> {
        let n = seeds.len();
        let parts = slices(n, workers);
        let most = parts.iter().map(|(lo, hi)| hi - lo).max().unwrap_or(0) as u32;
        for (w, (lo, hi)) in parts.into_iter().enumerate() {
            // PYTHONPATH is the embedded interpreter's (the main venv's site-packages): a worker's interpreter
            // brings its own, and the main venv's mujoco 4 must not shadow MetaWorld's mujoco 3.3.
            let mut child = Command::new(python)
                .arg("-u")
                .arg(script)
                .env_remove("PYTHONPATH")
                .env_remove("PYTHONHOME")
                .stdin(Stdio::piped())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                // its own process group: a terminal's Ctrl-C or `timeout`'s signal reaches the trainer only,
                // which checkpoints (worker states included) before it ends the workers
                .process_group(0)
                .spawn()
                .map_err(|e| {
                    let hint =
                        if self.task.kind == "metaworld" { "; `bash host_env/setup_metaworld.sh` makes the MetaWorld venv" } else { "" };
                    EnvError::Host(format!("cannot start host worker `{python} {}`: {e} (env.python{hint})", script.display()))
                })?;
            let stdout = child.stdout.take().expect("stdout is piped");
            let stderr = child.stderr.take().expect("stderr is piped");
            let tail = Arc::new(Tail::default());
            spawn_stdout_reader(w, stdout, tx.clone());
            spawn_stderr_reader(stderr, tail.clone());
            let stdin = child.stdin.take();
            self.workers.push(Worker { child, stdin, stderr: tail, lo, hi });
            let init = json!({
                "kind": self.task.kind,
                "id": self.task.id,
                "kwargs": self.task.kwargs,
                "seeds": &seeds[lo..hi],
                "lo": lo,
                "n": n,
                "episode_len": episode_len,
                "shm": path.to_string_lossy(),
                "worker": w,
            });
            self.send(w, &init.to_string())?;
        }
        let start_timeout = self.timeout.max(MIN_START_TIMEOUT) + START_PER_ENV * most;
        let answers = self.gather("start", start_timeout)?;
        let mut dims = None;
        for (w, a) in answers.iter().enumerate() {
            let get = |k: &str| a.get(k).and_then(Value::as_u64).map(|v| v as usize);
            let names: Vec<String> = a
                .get("info_names")
                .and_then(Value::as_array)
                .map(|v| v.iter().filter_map(|s| s.as_str().map(String::from)).collect())
                .unwrap_or_default();
            let d = (get("obs_dim"), get("act_dim"), names);
            let (Some(_), Some(_), _) = &d else {
                return Err(self.fail(w, "start", format!("answered without obs_dim/act_dim: {a}")));
            };
            match &dims {
                None => dims = Some(d),
                Some(first) if *first != d => {
                    return Err(self.fail(w, "start", format!("made environments of other shapes than worker 0: {d:?} vs {first:?}")));
                }
                _ => {}
            }
        }
        let (obs, act, info_names) = dims.expect("at least one worker");
        let (obs, act) = (obs.expect("checked"), act.expect("checked"));
        self.layout = Layout { n, obs, act, info: info_names.len() };
        self.spec = EnvSpec { obs_dim: obs, act_dim: act, info_names, ..self.spec.clone() };
        self.shm
            .set_len((self.layout.total() * 4) as u64)
            .map_err(|e| EnvError::Host(format!("cannot size the shared buffer {}: {e}", path.display())))?;
        self.command("map")?;
        Ok(())
    }

    /// Process ids of the workers (tests kill them).
    pub fn worker_pids(&self) -> Vec<u32> {
        self.workers.iter().map(|w| w.child.id()).collect()
    }

    fn send(&mut self, w: usize, line: &str) -> Result<()> {
        let ok = match self.workers[w].stdin.as_mut() {
            Some(s) => writeln!(s, "{line}").and_then(|_| s.flush()).is_ok(),
            None => false,
        };
        if ok {
            return Ok(());
        }
        let status = self.reap(w, Duration::from_secs(2));
        Err(self.fail(w, "a command", describe_exit(status)))
    }

    /// Send `cmd` to every worker and wait for every answer.
    fn command(&mut self, cmd: &str) -> Result<()> {
        let lines = vec![cmd.to_string(); self.workers.len()];
        self.command_each(cmd, &lines, self.timeout).map(|_| ())
    }

    /// Send worker `w` the line `lines[w]` and wait, up to `timeout`, for every answer.
    fn command_each(&mut self, what: &str, lines: &[String], timeout: Duration) -> Result<Vec<Value>> {
        if let Some(e) = &self.failed {
            return Err(EnvError::Host(e.clone()));
        }
        for (w, line) in lines.iter().enumerate() {
            self.send(w, line)?;
        }
        self.gather(what, timeout)
    }

    /// Saving or restoring a worker's environments (a pickle each) may take as long as making them.
    fn state_timeout(&self) -> Duration {
        let most = self.workers.iter().map(|w| w.hi - w.lo).max().unwrap_or(0) as u32;
        self.timeout.max(MIN_START_TIMEOUT) + START_PER_ENV * most
    }

    /// What a saved state must match: the task as the workers make it, and the number of environments.
    fn identity(&self) -> Value {
        json!({ "kind": self.task.kind, "id": self.task.id, "kwargs": self.task.kwargs, "envs": self.layout.n })
    }

    /// One JSON answer per worker, within `timeout` of now.
    fn gather(&mut self, what: &str, timeout: Duration) -> Result<Vec<Value>> {
        let deadline = Instant::now() + timeout;
        let mut answers = vec![Value::Null; self.workers.len()];
        let mut pending: BTreeSet<usize> = (0..self.workers.len()).collect();
        while let Some(&first) = pending.iter().next() {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left) {
                Ok(Msg::Line(w, line)) => {
                    let v: Value = match serde_json::from_str(&line) {
                        Ok(v) => v,
                        Err(_) => return Err(self.fail(w, what, format!("wrote a line that is not the protocol's: {line:?}"))),
                    };
                    if let Some(tb) = v.get("error").and_then(Value::as_str) {
                        return Err(self.fail(w, what, format!("raised:\n{}", tb.trim_end())));
                    }
                    answers[w] = v;
                    pending.remove(&w);
                }
                Ok(Msg::Eof(w)) => {
                    let status = self.reap(w, Duration::from_secs(2));
                    return Err(self.fail(w, what, describe_exit(status)));
                }
                // Every reader sends its worker's end of output before it goes, so a closed channel means
                // the pending workers' output has ended too.
                Err(RecvTimeoutError::Disconnected) => {
                    let status = self.reap(first, Duration::from_secs(2));
                    return Err(self.fail(first, what, describe_exit(status)));
                }
                Err(RecvTimeoutError::Timeout) => {
                    self.dump_stack(first);
                    return Err(self.fail(
                        first,
                        what,
                        format!("did not answer within {:.3} s (env.worker_timeout) and was killed", timeout.as_secs_f64()),
                    ));
                }
            }
        }
        Ok(answers)
    }

    /// Ask a hung worker for its Python stack (`faulthandler` on SIGUSR1 prints it to stderr).
    fn dump_stack(&mut self, w: usize) {
        let pid = self.workers[w].child.id().to_string();
        let sent = Command::new("kill").args(["-USR1", &pid]).stdout(Stdio::null()).stderr(Stdio::null()).status();
        if sent.is_ok_and(|s| s.success()) {
            let tail = self.workers[w].stderr.clone();
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_millis(1000) {
                if tail.text.lock().map(|t| t.contains("most recent call first")).unwrap_or(true) {
                    std::thread::sleep(Duration::from_millis(50));
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    }

    /// Wait up to `grace` for worker `w` to exit, then kill it; always reaps it.
    fn reap(&mut self, w: usize, grace: Duration) -> Option<ExitStatus> {
        let child = &mut self.workers[w].child;
        let t0 = Instant::now();
        loop {
            match child.try_wait() {
                Ok(Some(s)) => return Some(s),
                Ok(None) if t0.elapsed() < grace => std::thread::sleep(Duration::from_millis(10)),
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return None;
                }
            }
        }
    }

    /// End the pool because of worker `w`: stop every worker and build the error.
    fn fail(&mut self, w: usize, what: &str, why: String) -> EnvError {
        self.shutdown(Duration::ZERO);
        let tail = &self.workers[w].stderr;
        let t0 = Instant::now();
        while !tail.closed.load(Ordering::Acquire) && t0.elapsed() < Duration::from_millis(500) {
            std::thread::sleep(Duration::from_millis(10));
        }
        let stderr = tail.text.lock().map(|t| t.trim_end().to_string()).unwrap_or_default();
        let (lo, hi) = (self.workers[w].lo, self.workers[w].hi);
        let mut msg = format!("host worker {w} (envs {lo}..{hi} of {}, task {}) {why} during `{what}`", self.task.label(), self.spec.name);
        if !stderr.is_empty() && !why.contains(&stderr) {
            msg.push_str(&format!("\n--- its stderr (last lines) ---\n{stderr}"));
        }
        self.failed = Some(msg.clone());
        EnvError::Host(msg)
    }

    /// Close every worker's input (a worker exits on end of input), give them `grace`, kill the rest, reap.
    fn shutdown(&mut self, grace: Duration) {
        for w in &mut self.workers {
            w.stdin = None;
        }
        let t0 = Instant::now();
        for k in 0..self.workers.len() {
            let left = grace.saturating_sub(t0.elapsed());
            self.reap(k, left);
        }
    }

    fn read_outputs(&mut self) -> Result<StepResult> {
        let l = self.layout;
        let start = l.output_start();
        let mut bytes = vec![0u8; (l.total() - start) * 4];
        self.shm
            .read_exact_at(&mut bytes, (start * 4) as u64)
            .map_err(|e| EnvError::Host(format!("cannot read the shared buffer: {e}")))?;
        let out: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok(unpack(&l, &out))
    }
}

fn spawn_stdout_reader(w: usize, stdout: impl Read + Send + 'static, tx: Sender<Msg>) {
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            match line {
                Ok(l) => {
                    if tx.send(Msg::Line(w, l)).is_err() {
                        return;
                    }
                }
                Err(_) => break,
            }
        }
        let _ = tx.send(Msg::Eof(w));
    });
}

fn spawn_stderr_reader(stderr: impl Read + Send + 'static, tail: Arc<Tail>) {
    std::thread::spawn(move || {
        let mut r = BufReader::new(stderr);
        let mut buf = [0u8; 4096];
        while let Ok(k) = r.read(&mut buf) {
            if k == 0 {
                break;
            }
            if let Ok(mut t) = tail.text.lock() {
                t.push_str(&String::from_utf8_lossy(&buf[..k]));
                if t.len() > 2 * STDERR_TAIL {
                    let mut cut = t.len() - STDERR_TAIL;
                    while !t.is_char_boundary(cut) {
                        cut += 1;
                    }
                    t.replace_range(..cut, "");
                }
            }
        }
        tail.closed.store(true, Ordering::Release);
    });
}

impl BatchEnv for HostPool {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn num_envs(&self) -> usize {
        self.layout.n
    }

    /// The trait's reset cannot fail; a worker failure here is kept and returned by the next `step`
    /// (every caller steps right after a reset), and the observations are zeros.
    fn reset(&mut self) -> Vec<f32> {
        let l = self.layout;
        let ok = self.command("reset").and_then(|_| self.read_outputs());
        match ok {
            Ok(r) => r.obs,
            Err(_) => vec![0.0; l.n * l.obs],
        }
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepResult> {
        let stepping = self.step_begin(actions)?;
        self.step_end(stepping)
    }

    /// The actions into the shared buffer and every worker told to step; the call returns while they step.
    fn step_begin(&mut self, actions: &[f32]) -> Result<Stepping> {
        let l = self.layout;
        if actions.len() != l.n * l.act {
            return Err(EnvError::ActionShape { got: actions.len(), expected: l.n * l.act, envs: l.n, act_dim: l.act });
        }
        if let Some(e) = &self.failed {
            return Err(EnvError::Host(e.clone()));
        }
        let bytes: Vec<u8> = actions.iter().flat_map(|a| a.to_ne_bytes()).collect();
        self.shm.write_all_at(&bytes, 0).map_err(|e| EnvError::Host(format!("cannot write the shared buffer: {e}")))?;
        for w in 0..self.workers.len() {
            self.send(w, "step")?;
        }
        Ok(Stepping::Running)
    }

    /// Every worker's answer, then the outputs from the shared buffer.
    fn step_end(&mut self, _stepping: Stepping) -> Result<StepResult> {
        self.gather("step", self.timeout)?;
        let r = self.read_outputs()?;
        self.nan_resets += r.nan_reset.iter().filter(|x| **x).count() as u64;
        Ok(r)
    }

    /// Every environment pickled by its worker (`host_env/worker.py`, `save_env`), in environment order, so
    /// a pool of another worker count can load it. An environment pickle cannot save is refused with the
    /// reason, and the pool goes on stepping.
    fn save_state(&mut self) -> Result<Vec<u8>> {
        let lines = vec!["get_state".to_string(); self.workers.len()];
        let answers = self.command_each("get_state", &lines, self.state_timeout())?;
        let mut envs = Vec::with_capacity(self.layout.n);
        for (w, a) in answers.iter().enumerate() {
            if let Some(why) = a.get("unsaveable").and_then(Value::as_str) {
                return Err(EnvError::Host(format!("{} (task {}) cannot be checkpointed: {why}", self.task.label(), self.spec.name)));
            }
            let want = self.workers[w].hi - self.workers[w].lo;
            match a.get("envs").and_then(Value::as_array) {
                Some(part) if part.len() == want => envs.extend(part.iter().cloned()),
                _ => return Err(self.fail(w, "get_state", format!("answered without its {want} environment states"))),
            }
        }
        let state = json!({ "host_pool": self.identity(), "envs": envs });
        serde_json::to_vec(&state).map_err(|e| EnvError::Host(format!("cannot encode the host pool's state: {e}")))
    }

    fn load_state(&mut self, state: &[u8]) -> Result<()> {
        let s: Value = serde_json::from_slice(state).map_err(|e| EnvError::BadState(format!("not a host pool's state: {e}")))?;
        let mine = self.identity();
        if s.get("host_pool") != Some(&mine) {
            let theirs = s.get("host_pool").cloned().unwrap_or(Value::Null);
            return Err(EnvError::BadState(format!("saved for the host environments {theirs}, these are {mine}")));
        }
        let envs = match s.get("envs").and_then(Value::as_array) {
            Some(e) if e.len() == self.layout.n => e,
            _ => return Err(EnvError::BadState(format!("a host pool's state without its {} environments", self.layout.n))),
        };
        let lines: Vec<String> = self.workers.iter().map(|w| format!("set_state {}", json!({ "envs": &envs[w.lo..w.hi] }))).collect();
        self.command_each("set_state", &lines, self.state_timeout()).map(|_| ())
    }
}

impl Drop for HostPool {
    fn drop(&mut self) {
        self.shutdown(Duration::from_secs(2));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slices_cover_every_env_once_and_differ_by_at_most_one() {
        for (n, w) in [(1, 1), (5, 2), (7, 3), (3, 8), (100, 16)] {
            let s = slices(n, w);
            assert_eq!(s.len(), w.min(n));
            assert_eq!((s[0].0, s[s.len() - 1].1), (0, n));
            assert!(s.windows(2).all(|p| p[0].1 == p[1].0));
            let sizes: Vec<usize> = s.iter().map(|(a, b)| b - a).collect();
            assert!(sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1, "{sizes:?}");
        }
    }

    #[test]
    fn unpack_reads_the_regions_in_layout_order() {
        // n = 2 envs, obs 2, act 1, info 1: outputs are next_obs(4) obs(4) reward(2) term(2) trunc(2) nan(2) info(2)
        let l = Layout { n: 2, obs: 2, act: 1, info: 1 };
        assert_eq!((l.output_start(), l.total()), (2, 2 + 18));
        let out: Vec<f32> = vec![1., 2., 3., 4., 5., 6., 7., 8., 0.5, -0.5, 0., 1., 1., 0., 0., 0., 9., 10.];
        let r = unpack(&l, &out);
        assert_eq!(r.next_obs, vec![1., 2., 3., 4.]);
        assert_eq!(r.obs, vec![5., 6., 7., 8.]);
        assert_eq!(r.reward, vec![0.5, -0.5]);
        assert_eq!((r.terminated, r.truncated, r.nan_reset), (vec![false, true], vec![true, false], vec![false, false]));
        assert_eq!(r.info, vec![9., 10.]);
    }

    #[test]
    fn metaworld_tasks_default_to_the_setup_venv_and_gym_to_python3() {
        let opts = HostOptions::default();
        let mw = HostTask::resolve("metaworld_door-unlock", &opts).unwrap();
        assert_eq!((mw.kind, mw.id.as_str()), ("metaworld", "door-unlock-v3"));
        if std::env::var("QPA_METAWORLD_PYTHON").is_err() {
            assert!(mw.python(&opts).ends_with(".cache/qpa-metaworld-venv/bin/python"));
        }
        let gym = HostTask::resolve("gym", &HostOptions { gym_id: "Pendulum-v1".into(), ..opts.clone() }).unwrap();
        assert_eq!((gym.kind, gym.python(&opts).as_str(), gym.kwargs.clone()), ("gym", "python3", json!({})));
        let own = HostOptions { python: "/opt/py".into(), ..opts.clone() };
        assert_eq!(mw.python(&own), "/opt/py");
        assert!(HostTask::resolve("walker_walk", &opts).is_none());
    }

    #[test]
    fn exit_statuses_read_as_words() {
        assert_eq!(describe_exit(Some(ExitStatus::from_raw(9))), "was killed by signal 9 (SIGKILL)");
        assert_eq!(describe_exit(Some(ExitStatus::from_raw(3 << 8))), "exited with status 3");
        assert_eq!(describe_exit(None), "was still running (killed now)");
    }
}
