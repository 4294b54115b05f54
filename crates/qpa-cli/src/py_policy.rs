//! A saved policy called from Python: `qpa.Policy(RUN_DIR)` loads a run's saved agent (`agent.safetensors`,
//! or an agent file) on the CPU, and `policy(obs)` maps a numpy batch `[n, obs_dim]` (or one observation
//! `[obs_dim]`) to float32 actions `[n, act_dim]` in [-1, 1]: `tanh(μ)`, or with `deterministic=False`
//! samples drawn from the policy with the generator `seed` started. Arrays cross as bytes through numpy's
//! own functions, so the abi3 extension (`qpa-py`) needs no numpy C API.

use std::path::PathBuf;

use burn::tensor::Device;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::rng::{Rng, Stream, stream};
use qpa_learn::sac::Sac;
use qpa_train::saved::SavedAgent;

/// A run's saved policy (`qpa.Policy(path, seed=0)`).
#[pyclass(unsendable, module = "qpa")]
pub struct Policy {
    /// (boxed: a Python object is 16-byte aligned, the generator's buffer wants 64)
    inner: Box<(Sac, Rng)>,
    /// Observation and action dimensions.
    #[pyo3(get)]
    obs_dim: usize,
    #[pyo3(get)]
    act_dim: usize,
    /// The task and the environment step the agent was saved at.
    #[pyo3(get)]
    task: String,
    #[pyo3(get)]
    step: u64,
    /// The agent file read.
    #[pyo3(get)]
    path: PathBuf,
}

#[pymethods]
impl Policy {
    #[new]
    #[pyo3(signature = (path, seed = 0))]
    fn new(path: PathBuf, seed: u64) -> PyResult<Self> {
        let load = || -> anyhow::Result<Self> {
            let (agent, file) = SavedAgent::load_from(&path)?;
            let sac = agent.sac(&file, &Device::flex().autodiff())?;
            Ok(Policy {
                inner: Box::new((sac, stream(seed, Stream::Act, 0))),
                obs_dim: agent.obs_dim,
                act_dim: agent.act_dim,
                task: agent.config.run.task.clone(),
                step: agent.step,
                path: file,
            })
        };
        load().map_err(|e| PyValueError::new_err(format!("{e:#}")))
    }

    /// Actions for `obs` (`[n, obs_dim]` or `[obs_dim]`, anything `numpy.asarray` takes), float32, of the
    /// same leading shape with `act_dim` last.
    #[pyo3(signature = (obs, deterministic = true))]
    fn __call__<'py>(&mut self, py: Python<'py>, obs: &Bound<'py, PyAny>, deterministic: bool) -> PyResult<Bound<'py, PyAny>> {
        let np = py.import("numpy")?;
        let arr = np.call_method1("ascontiguousarray", (obs, "<f4"))?;
        let shape: Vec<usize> = arr.getattr("shape")?.extract()?;
        let n = match shape[..] {
            [d] if d == self.obs_dim => 1,
            [n, d] if d == self.obs_dim => n,
            _ => {
                return Err(PyValueError::new_err(format!(
                    "observations of shape {shape:?}: this policy ({}) takes [n, {}] or [{}]",
                    self.task, self.obs_dim, self.obs_dim
                )));
            }
        };
        let bytes: Vec<u8> = arr.call_method0("tobytes")?.extract()?;
        let obs: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
        let (sac, rng) = &mut *self.inner;
        let noise = (!deterministic).then(|| (0..n * self.act_dim).map(|_| StandardNormal.sample(rng)).collect::<Vec<f32>>());
        let actions = sac.act(obs, n, noise); // [1, n, act_dim]
        let out: Vec<u8> = actions.iter().flat_map(|x| x.to_le_bytes()).collect();
        let flat = np.call_method1("frombuffer", (PyBytes::new(py, &out), "<f4"))?;
        let mut shape = shape;
        *shape.last_mut().expect("one or two dimensions") = self.act_dim;
        flat.call_method1("reshape", (shape,))?.call_method0("copy")
    }

    fn __repr__(&self) -> String {
        format!("qpa.Policy({:?}: {} at step {}, obs_dim {}, act_dim {})", self.path, self.task, self.step, self.obs_dim, self.act_dim)
    }
}
