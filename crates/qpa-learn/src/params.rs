//! Parameter-wide operations that must respect the run dimension: Polyak averaging of target networks and
//! gradient-norm clipping per run (burn's own norm clipping works per parameter tensor, which on `[R, ...]`
//! tensors would let one run's gradient scale another's).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

/// Collects every float parameter of a module, flattened, in visiting order.
struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().detach().flatten(0, D - 1));
    }
}

/// Replaces each parameter `t` by `(1 − τ) t + τ s`, with `s` the online value at the same position.
struct Polyak {
    online: std::vec::IntoIter<Tensor<1>>,
    tau: f64,
}

impl ModuleMapper for Polyak {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let s = self.online.next().expect("target and online networks have the same parameters");
        let tau = self.tau;
        param.map(|t| {
            let shape = t.shape();
            (t * (1.0 - tau) + s.reshape(shape) * tau).detach()
        })
    }
}

/// `target ← (1 − τ) target + τ online`, parameter by parameter. Every run uses the same τ.
pub fn polyak_update<M: Module>(target: M, online: &M, tau: f64) -> M {
    let mut collect = Collect(Vec::new());
    online.visit(&mut collect);
    let mut mapper = Polyak { online: collect.0.into_iter(), tau };
    target.map(&mut mapper)
}

/// Parameter ids of a module with their ranks, in visiting order.
struct Ids(Vec<(ParamId, usize)>);

impl ModuleVisitor for Ids {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push((param.id, D));
    }
}

/// Per-run squared gradient norm summed over all of `module`'s rank-3 parameters: `[R]`.
pub fn grad_sq_norm_per_run<M: Module>(module: &M, grads: &GradientsParams, runs: usize) -> Option<Tensor<1>> {
    let mut ids = Ids(Vec::new());
    module.visit(&mut ids);
    let mut total: Option<Tensor<1>> = None;
    for (id, rank) in ids.0 {
        assert_eq!(rank, 3, "batched parameters are rank 3 ([R, ..])");
        if let Some(g) = grads.get::<3>(id) {
            let sq = g.reshape([runs as i64, -1]).square().sum_dim(1).flatten(0, 1); // [R]
            total = Some(match total {
                Some(t) => t + sq,
                None => sq,
            });
        }
    }
    total
}

/// Scale each run's gradients so that its global norm is at most `max_norm` (torch's
/// `clip_grad_norm_`, applied to each run on its own).
pub fn clip_grad_norm_per_run<M: Module>(module: &M, mut grads: GradientsParams, runs: usize, max_norm: f64) -> GradientsParams {
    let Some(sq) = grad_sq_norm_per_run(module, &grads, runs) else {
        return grads;
    };
    // torch: coef = max_norm / (norm + 1e-6), clamped to at most 1.
    let coef = ((sq.sqrt() + 1e-6).recip() * max_norm).clamp_max(1.0).reshape([runs, 1, 1]); // [R, 1, 1]
    let mut ids = Ids(Vec::new());
    module.visit(&mut ids);
    for (id, _) in ids.0 {
        if let Some(g) = grads.remove::<3>(id) {
            grads.register::<3>(id, g * coef.clone());
        }
    }
    grads
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::{BatchedLinear, Init, tensor3, to_vec};
    use burn::tensor::Device;
    use qpa_core::rng::{Stream, stream};

    #[test]
    fn polyak_moves_target_by_tau_towards_online() {
        let d = Device::flex();
        let mut rngs = vec![stream(0, Stream::Init, 0), stream(1, Stream::Init, 0)];
        let online = BatchedLinear::new(3, 2, Init::TorchDefault, &mut rngs, &d);
        let target = BatchedLinear::new(3, 2, Init::TorchDefault, &mut rngs, &d);
        let (w_on, w_t) = (to_vec(online.weight.val()), to_vec(target.weight.val()));
        let updated = polyak_update(target, &online, 0.005);
        let w_new = to_vec(updated.weight.val());
        for i in 0..w_new.len() {
            let want = 0.995 * w_t[i] + 0.005 * w_on[i];
            assert!((w_new[i] - want).abs() < 1e-7);
        }
    }

    #[test]
    fn gradient_clipping_scales_each_run_by_its_own_norm() {
        let d = Device::flex().autodiff();
        let mut rngs = vec![stream(0, Stream::Init, 0), stream(1, Stream::Init, 0)];
        let layer = BatchedLinear::new(2, 1, Init::TorchDefault, &mut rngs, &d);
        // Run 0's input is 100x run 1's: its gradient norm is far larger.
        let x = tensor3(vec![100.0, 100.0, 1.0, 1.0], [2, 1, 2], &d);
        let loss = layer.forward(x).sum();
        let grads = GradientsParams::from_grads(loss.backward(), &layer);
        let before = to_vec(grad_sq_norm_per_run(&layer, &grads, 2).unwrap());
        let grads = clip_grad_norm_per_run(&layer, grads, 2, 2.0);
        let after = to_vec(grad_sq_norm_per_run(&layer, &grads, 2).unwrap());
        // run 0: |g|² = 100² + 100² + 1 -> clipped to norm 2; run 1: |g|² = 1 + 1 + 1 = 3 (norm 1.73) untouched
        assert!((before[0] - 20001.0).abs() < 1e-2 && (before[1] - 3.0).abs() < 1e-5);
        assert!((after[0].sqrt() - 2.0).abs() < 1e-4, "{after:?}");
        assert!((after[1] - 3.0).abs() < 1e-5, "{after:?}");
    }
}
