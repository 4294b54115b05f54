//! The bridge to `jax_env/` (Python): MJX or dm_control environments behind [`BatchEnv`]. One Python call
//! per control step steps all `R × E` environments; arrays cross as numpy (copied once each way).
//!
//! Python exceptions become [`EnvError::Python`] in exactly one place ([`py_err`]).

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::{BatchEnv, EnvError, EnvOptions, EnvSpec, Result, StepResult, Stepping};

fn py_err(e: PyErr) -> EnvError {
    Python::attach(|py| {
        let tb = e.traceback(py).and_then(|t| t.format().ok()).unwrap_or_default();
        let last = tb.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("").trim().to_string();
        EnvError::Python(if last.is_empty() { e.to_string() } else { format!("{e} (at {last})") })
    })
}

/// Physics state of the last step's successors: `qpos` `[envs, nq]`, `qvel` `[envs, nv]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PhysicsState {
    pub qpos: Vec<f32>,
    pub qvel: Vec<f32>,
}

/// `jax_env.batch.BatchEnv` seen from Rust.
pub struct PyBatchEnv {
    obj: Py<PyAny>,
    spec: EnvSpec,
    n: usize,
    /// qpos/qvel of the last step, kept for the query buffer.
    pub physics: PhysicsState,
    /// The same as `[envs, nq + nv]` rows (qpos then qvel): [`BatchEnv::states`].
    state_rows: Vec<f32>,
    nq: usize,
    nv: usize,
    /// Environments reset because their state went non-finite, so far (`env/nan_resets`).
    pub nan_resets: u64,
}

impl PyBatchEnv {
    /// `opts.task` on `opts.backend` (`mjx`, `warp` or `cpu`), one environment per seed. `opts.python_path`
    /// is prepended to `sys.path` (the repository root, where `jax_env/` lives).
    pub fn new(opts: &EnvOptions, seeds: &[u64]) -> Result<Self> {
        let (task, episode_len) = (opts.task, opts.episode_len);
        Python::attach(|py| -> PyResult<Self> {
            let sys = py.import("sys")?;
            sys.getattr("path")?.call_method1("insert", (0, opts.python_path))?;
            let module = py.import("jax_env.batch")?;
            let seeds: Vec<u32> = seeds.iter().map(|&s| (s & 0xffff_ffff) as u32).collect();
            let args = (task, seeds.clone(), opts.backend, opts.solver, episode_len, opts.threads);
            let obj = module.getattr("BatchEnv")?.call1(args)?;
            let get = |k: &str| -> PyResult<usize> { obj.getattr(k)?.extract() };
            let spec =
                EnvSpec { name: task.to_string(), obs_dim: get("obs_dim")?, act_dim: get("act_dim")?, episode_len, info_names: vec![] };
            let (nq, nv) = (get("nq")?, get("nv")?);
            Ok(PyBatchEnv {
                n: seeds.len(),
                spec,
                obj: obj.unbind(),
                physics: PhysicsState::default(),
                state_rows: vec![],
                nq,
                nv,
                nan_resets: 0,
            })
        })
        .map_err(py_err)
    }
}

/// `jax.default_backend() == "gpu"`, `false` where JAX does not import.
pub fn jax_has_gpu() -> Result<bool> {
    Python::attach(|py| -> PyResult<bool> {
        let Ok(jax) = py.import("jax") else { return Ok(false) };
        Ok(jax.call_method0("default_backend")?.extract::<String>()? == "gpu")
    })
    .map_err(py_err)
}

fn f32s(item: Bound<'_, PyAny>) -> PyResult<Vec<f32>> {
    if let Ok(a) = item.extract::<PyReadonlyArray2<f32>>() {
        return Ok(a.as_array().iter().copied().collect());
    }
    let a = item.extract::<PyReadonlyArray1<f32>>()?;
    Ok(a.as_array().iter().copied().collect())
}

fn bools(item: Bound<'_, PyAny>) -> PyResult<Vec<bool>> {
    let a = item.extract::<PyReadonlyArray1<bool>>()?;
    Ok(a.as_array().iter().copied().collect())
}

impl BatchEnv for PyBatchEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn num_envs(&self) -> usize {
        self.n
    }

    fn reset(&mut self) -> Vec<f32> {
        Python::attach(|py| -> PyResult<Vec<f32>> { f32s(self.obj.bind(py).call_method0("reset")?) })
            .map_err(py_err)
            .expect("jax_env reset failed; the environment was created, so this is a bug in jax_env")
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepResult> {
        let stepping = self.step_begin(actions)?;
        self.step_end(stepping)
    }

    /// `jax_env`'s `step_begin`: MJX's step dispatched to its device, or the cpu backend's worker processes
    /// sent their slices; the call returns while they step.
    fn step_begin(&mut self, actions: &[f32]) -> Result<Stepping> {
        let expected = self.n * self.spec.act_dim;
        if actions.len() != expected {
            return Err(EnvError::ActionShape { got: actions.len(), expected, envs: self.n, act_dim: self.spec.act_dim });
        }
        Python::attach(|py| -> PyResult<()> {
            self.obj.bind(py).call_method1("step_begin", (PyArray1::from_slice(py, actions),))?;
            Ok(())
        })
        .map_err(py_err)?;
        Ok(Stepping::Running)
    }

    fn step_end(&mut self, _stepping: Stepping) -> Result<StepResult> {
        let (out, nan, physics) = Python::attach(|py| -> PyResult<(StepResult, Vec<bool>, PhysicsState)> {
            let t = self.obj.bind(py).call_method0("step_end")?;
            let t = t.cast::<PyTuple>()?;
            let out = StepResult {
                next_obs: f32s(t.get_item(0)?)?,
                obs: f32s(t.get_item(1)?)?,
                reward: f32s(t.get_item(2)?)?,
                terminated: bools(t.get_item(3)?)?,
                truncated: bools(t.get_item(4)?)?,
                info: vec![],
                nan_reset: vec![],
            };
            let nan = bools(t.get_item(5)?)?;
            let physics = PhysicsState { qpos: f32s(t.get_item(6)?)?, qvel: f32s(t.get_item(7)?)? };
            Ok((out, nan, physics))
        })
        .map_err(py_err)?;
        self.nan_resets += nan.iter().filter(|x| **x).count() as u64;
        self.state_rows.clear();
        for i in 0..self.n {
            self.state_rows.extend_from_slice(&physics.qpos[i * self.nq..(i + 1) * self.nq]);
            self.state_rows.extend_from_slice(&physics.qvel[i * self.nv..(i + 1) * self.nv]);
        }
        self.physics = physics;
        Ok(StepResult { nan_reset: nan, ..out })
    }

    fn save_state(&mut self) -> Result<Vec<u8>> {
        Python::attach(|py| -> PyResult<Vec<u8>> { self.obj.bind(py).call_method0("get_state")?.extract() }).map_err(py_err)
    }

    fn save_state_of(&mut self, envs: std::ops::Range<usize>) -> Result<Vec<u8>> {
        Python::attach(|py| -> PyResult<Vec<u8>> { self.obj.bind(py).call_method1("get_state_of", (envs.start, envs.end))?.extract() })
            .map_err(py_err)
    }

    fn load_state(&mut self, state: &[u8]) -> Result<()> {
        Python::attach(|py| -> PyResult<()> {
            self.obj.bind(py).call_method1("set_state", (pyo3::types::PyBytes::new(py, state),))?;
            Ok(())
        })
        .map_err(py_err)
    }
    fn states(&self) -> Option<(&[f32], usize)> {
        Some((&self.state_rows, self.nq + self.nv))
    }
}

/// Frames of `n` segments of `len` physics states (`states` `[n, len, state_dim]`, qpos then qvel) of `task`
/// with MuJoCo (`jax_env.render.render_frames`, GL backend from `MUJOCO_GL`): 8-bit RGB
/// `[n, len, height, width, 3]`.
pub fn render_frames(
    python_path: &str,
    task: &str,
    states: &[f32],
    len: usize,
    state_dim: usize,
    width: u32,
    height: u32,
) -> Result<Vec<u8>> {
    Python::attach(|py| -> PyResult<Vec<u8>> {
        let path = py.import("sys")?.getattr("path")?;
        if !path.contains(python_path)? {
            path.call_method1("insert", (0, python_path))?;
        }
        let n = states.len() / (len * state_dim).max(1);
        let arr = PyArray1::from_slice(py, states).reshape([n, len, state_dim])?;
        let frames = py.import("jax_env.render")?.getattr("render_frames")?.call1((task, arr, width, height))?;
        frames.call_method0("tobytes")?.extract()
    })
    .map_err(py_err)
}

/// Render `n` segments of `len` physics states (`states` `[n, len, state_dim]`, qpos then qvel) of `task`
/// with MuJoCo (`jax_env.render`, GL backend from `MUJOCO_GL`), writing segment i's frames side by side
/// as a PNG at `paths[i]`.
pub fn render_strips(
    python_path: &str,
    task: &str,
    states: &[f32],
    len: usize,
    state_dim: usize,
    paths: &[String],
    width: u32,
    height: u32,
) -> Result<()> {
    Python::attach(|py| -> PyResult<()> {
        let sys = py.import("sys")?;
        let path = sys.getattr("path")?;
        if !path.contains(python_path)? {
            path.call_method1("insert", (0, python_path))?;
        }
        let module = py.import("jax_env.render")?;
        let arr = PyArray1::from_slice(py, states).reshape([paths.len(), len, state_dim])?;
        module.getattr("render_strips")?.call1((task, arr, paths.to_vec(), width, height))?;
        Ok(())
    })
    .map_err(py_err)
}
