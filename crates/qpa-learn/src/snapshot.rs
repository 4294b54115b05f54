//! Learner state on the host, for checkpoints: every parameter of a module in visiting order, and the
//! moments and step counts of a [`MaskedAdam`]. Restoring writes the values back into an existing module
//! of the same shapes, keeping its parameter ids (the optimizer state is keyed by them) and whether each
//! parameter takes gradients. Saved networks (a run's final agent) take one run's slots out of the
//! batched parameters, named, and put them back into any slot of a network of the same shapes.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::{LearnError, Result};
use crate::nets::to_vec;

/// One tensor on the host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    pub fn of<const D: usize>(t: Tensor<D>) -> Self {
        HostTensor { shape: t.dims().to_vec(), data: to_vec(t) }
    }

    pub fn to_device<const D: usize>(&self, device: &burn::tensor::Device) -> Tensor<D> {
        Tensor::from_data(TensorData::new(self.data.clone(), self.shape.clone()), device)
    }
}

struct Collect(Vec<HostTensor>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(HostTensor::of(param.val()));
    }
}

/// Every float parameter of `m`, in visiting order.
pub fn module_to_host<M: Module>(m: &M) -> Vec<HostTensor> {
    let mut c = Collect(Vec::new());
    m.visit(&mut c);
    c.0
}

struct Restore {
    values: std::vec::IntoIter<HostTensor>,
    error: Option<String>,
    index: usize,
}

impl ModuleMapper for Restore {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let i = self.index;
        self.index += 1;
        let Some(v) = self.values.next() else {
            self.error.get_or_insert(format!("the checkpoint has fewer parameters than the network (parameter {i} missing)"));
            return param;
        };
        param.map(|t| {
            let dims = t.dims().to_vec();
            if dims != v.shape {
                // keep the first mismatch: it names the parameter
                let _ = self.error.get_or_insert(format!("parameter {i}: checkpoint shape {:?}, network shape {dims:?}", v.shape));
                return t;
            }
            let grad = t.is_require_grad();
            let fresh: Tensor<D> = v.to_device(&t.device());
            if grad { fresh.require_grad() } else { fresh }
        })
    }
}

/// `m` with its parameters replaced by `values` (from [`module_to_host`] of a module of the same shapes).
pub fn module_from_host<M: Module>(m: M, values: Vec<HostTensor>) -> Result<M> {
    let n = values.len();
    let mut r = Restore { values: values.into_iter(), error: None, index: 0 };
    let m = m.map(&mut r);
    if r.error.is_none() && r.index != n {
        r.error = Some(format!("the checkpoint has {n} parameters, the network {}", r.index));
    }
    match r.error {
        Some(e) => Err(LearnError::Checkpoint(e)),
        None => Ok(m),
    }
}

/// Parameter ids of a module in visiting order.
pub(crate) fn param_ids<M: Module>(m: &M) -> Vec<ParamId> {
    struct Ids(Vec<ParamId>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.id);
        }
    }
    let mut ids = Ids(Vec::new());
    m.visit(&mut ids);
    ids.0
}

/// A [`crate::params::MaskedAdam`]'s state: slot step counts and, per parameter in the module's visiting
/// order, its first and second moments (none before the parameter's first step).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    pub steps: Vec<u64>,
    pub moments: Vec<Option<(HostTensor, HostTensor)>>,
}

/// Slots `start..start + len` of a batched parameter (its leading dimension), on the host: `[len, ..]`.
pub fn param_slots(p: &Param<Tensor<3>>, start: usize, len: usize) -> HostTensor {
    HostTensor::of(p.val().narrow(0, start, len))
}

/// `p` with its slots `start..start + v.shape[0]` replaced by `v` (`[len, ..]`, the parameter's other
/// dimensions); keeps the parameter's id and whether it takes gradients. `name` names it in the error.
pub fn set_param_slots(p: Param<Tensor<3>>, start: usize, v: &HostTensor, name: &str) -> Result<Param<Tensor<3>>> {
    let dims = p.val().dims();
    let len = v.shape.first().copied().unwrap_or(0);
    let want = [len, dims[1], dims[2]];
    if v.shape != want || start + len > dims[0] || len == 0 {
        let why = format!("saved shape {:?}, the network's slots {start}.. have shape [{len}, {}, {}]", v.shape, dims[1], dims[2]);
        return Err(LearnError::Saved { name: name.to_string(), why });
    }
    let per = dims[1] * dims[2];
    Ok(p.map(|t| {
        let grad = t.is_require_grad();
        let device = t.device();
        let mut data = crate::nets::to_vec(t);
        data[start * per..(start + len) * per].copy_from_slice(&v.data);
        let fresh: Tensor<3> = Tensor::from_data(TensorData::new(data, dims), &device);
        if grad { fresh.require_grad() } else { fresh }
    }))
}

/// Slots `start..start + len` of every layer of `mlp`, named `{prefix}.layers.{i}.weight` (`[len, in, out]`)
/// and `{prefix}.layers.{i}.bias` (`[len, 1, out]`).
pub fn mlp_slots(mlp: &crate::nets::BatchedMlp, prefix: &str, start: usize, len: usize) -> Vec<(String, HostTensor)> {
    let mut out = Vec::with_capacity(2 * mlp.layers.len());
    for (i, l) in mlp.layers.iter().enumerate() {
        out.push((format!("{prefix}.layers.{i}.weight"), param_slots(&l.weight, start, len)));
        out.push((format!("{prefix}.layers.{i}.bias"), param_slots(&l.bias, start, len)));
    }
    out
}

/// `mlp` with slots from `start` on of every layer replaced by the tensors `get` finds under the names of
/// [`mlp_slots`]; a missing tensor, or one of other shapes than the layer's, is an error naming it.
pub fn set_mlp_slots(
    mut mlp: crate::nets::BatchedMlp,
    prefix: &str,
    start: usize,
    get: &dyn Fn(&str) -> Option<HostTensor>,
) -> Result<crate::nets::BatchedMlp> {
    let slot = |p: Param<Tensor<3>>, name: String| match get(&name) {
        Some(v) => set_param_slots(p, start, &v, &name),
        None => Err(LearnError::Saved { name, why: "not among the saved tensors".into() }),
    };
    let layers = std::mem::take(&mut mlp.layers);
    for (i, l) in layers.into_iter().enumerate() {
        let weight = slot(l.weight, format!("{prefix}.layers.{i}.weight"))?;
        let bias = slot(l.bias, format!("{prefix}.layers.{i}.bias"))?;
        mlp.layers.push(crate::nets::BatchedLinear { weight, bias });
    }
    Ok(mlp)
}
