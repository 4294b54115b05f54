//! Meta-Reward-Net's bilevel reward gradient (Liu et al., NeurIPS 2022, `train_MRN.py::bilevel_update`),
//! batched over runs, without second-order autodiff.
//!
//! The reference copies the critic ψ, takes one SGD step of the copy on the TD loss with r̂_θ in the
//! target, ψ' = ψ − α ∇ψ L_c(ψ; θ), and scores ψ' by a cross-entropy over the last labelled pairs with
//! Q_ψ'(first step of σ0) and Q_ψ'(first step of σ1) as logits (both critics, times `outer_weight`).
//! The outer loss depends on θ only through the rewards r_j = r̂_θ(s_j, a_j) of the TD targets, and ψ' is
//! affine in them: with L_c = 1/B Σ_j Σ_q (Q_q(x_j) − r_j − γ V_j)²,
//!
//!   ∂ψ'/∂r_j = (2α/B) Σ_q ∇ψ Q_q(x_j),   so   ∂L_out/∂r_j = c_j = (2α/B) Σ_q ∇ψ'L_out · ∇ψ Q_q(x_j),
//!
//! the directional derivative of each critic at ψ along g = ∇ψ'L_out, which [`mlp_jvp`] propagates
//! forward exactly. ∇θ L_out = Σ_j c_j ∇θ r̂_θ(x_j) is then an ordinary backward with c held fixed
//! (`RewardModel::step_weighted`). This module does no I/O and owns no state.

use burn::module::{Module, ModuleMapper, Param};
use burn::optim::GradientsParams;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use qpa_core::replay::Batch;

use crate::losses::{bradley_terry_loss, critic_loss, soft_td_target, squashed_sample};
use crate::nets::{BatchedMlp, Critic, tensor3, to_vec, twice};
use crate::sac::Sac;

/// `p ← p − lr · g` for every parameter with a gradient; the result is a fresh leaf for autodiff.
struct SgdStep<'a> {
    grads: &'a mut GradientsParams,
    lr: f64,
}

impl ModuleMapper for SgdStep<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(g) = self.grads.remove::<D>(param.id) else { return param };
        let lr = self.lr;
        param.map(|p| (p - g * lr).detach().require_grad())
    }
}

/// The inner step of the copy: ψ' = ψ − α ∇ψ L_c with target `target` `[R, B, 1]` (detached) on `x`
/// `[R, B, o + a]`. The loss is summed over runs, so each run's step uses its own gradient only.
pub fn inner_step(critic: &Critic, x: Tensor<3>, target: Tensor<3>, lr: f64) -> Critic {
    let copy = critic.clone();
    let (q1, q2) = copy.forward_x(x);
    let loss = critic_loss(q1, q2, target.detach()).sum();
    let mut grads = crate::params::loss_grads(loss, &copy);
    copy.map(&mut SgdStep { grads: &mut grads, lr })
}

/// The outer loss per run `[R]`: `outer_weight · (CE(Q1) + CE(Q2))`, each the weighted mean over the
/// pairs of the Bradley–Terry cross-entropy with logits Q(x0), Q(x1) and target y = P[σ1 ≻ σ0]
/// (`x0`, `x1` `[R, P, o + a]`, `y`, `w` `[R, P]`, w = 0 for padding).
pub fn outer_loss(critic: &Critic, x0: Tensor<3>, x1: Tensor<3>, y: Tensor<2>, w: Tensor<2>, outer_weight: f64) -> Tensor<1> {
    let (r, p) = (y.dims()[0], y.dims()[1]);
    let ((a0, b0), (a1, b1)) = (critic.forward_x(x0), critic.forward_x(x1));
    let ce = |s0: Tensor<3>, s1: Tensor<3>| bradley_terry_loss(s0.reshape([r, p]), s1.reshape([r, p]), y.clone(), w.clone());
    (ce(a0, a1) + ce(b0, b1)) * outer_weight
}

/// f32 `a · b` (in pieces over many rows, as [`crate::nets::matmul_at`]).
fn f32_matmul(a: Tensor<3>, b: Tensor<3>) -> Tensor<3> {
    crate::nets::matmul_at(a, b, crate::nets::MatmulPrecision::F32)
}

/// Forward-mode derivative of `mlp` at `x` `[R, B, in]` along parameter directions `tangents`
/// (`(dW, db)` per layer, shaped like the layer): `d/dε mlp_{θ + ε d}(x)` at ε = 0, `[R, B, out]`.
pub fn mlp_jvp(mlp: &BatchedMlp, tangents: &[(Tensor<3>, Tensor<3>)], x: Tensor<3>) -> Tensor<3> {
    assert_eq!(tangents.len(), mlp.layers.len(), "one tangent per layer");
    assert!(!mlp.tanh, "critics are ReLU networks");
    let last = mlp.layers.len() - 1;
    let mut h = x.detach();
    let mut dh: Option<Tensor<3>> = None;
    for (i, (layer, (dw, db))) in mlp.layers.iter().zip(tangents).enumerate() {
        let w = layer.weight.val().detach();
        let z = f32_matmul(h.clone(), w.clone()) + layer.bias.val().detach(); // [R, B, out]
        // d(hW + b) = dh W + h dW + db
        let mut dz = f32_matmul(h, dw.clone().detach()) + db.clone().detach();
        if let Some(dh) = dh.take() {
            dz = dz + f32_matmul(dh, w);
        }
        if i == last {
            return dz;
        }
        let pos = z.clone().greater_elem(0.0).float();
        if mlp.leaky {
            let slope = pos.clone() * 0.99 + 0.01;
            h = burn::tensor::activation::leaky_relu(z, 0.01);
            dh = Some(dz * slope);
        } else {
            h = relu(z);
            dh = Some(dz * pos);
        }
    }
    unreachable!("an MLP has at least one layer")
}

/// The layers' `(dW, db)` of `grads` (zeros where a parameter has none).
fn layer_grads(mlp: &BatchedMlp, grads: &GradientsParams) -> Vec<(Tensor<3>, Tensor<3>)> {
    mlp.layers
        .iter()
        .map(|l| {
            let w = grads.get::<3>(l.weight.id).unwrap_or_else(|| l.weight.val().zeros_like());
            let b = grads.get::<3>(l.bias.id).unwrap_or_else(|| l.bias.val().zeros_like());
            (w, b)
        })
        .collect()
}

/// `c_j = ∂L_out(ψ')/∂r_j` for the TD rows `x` `[R, B, o + a]` (see the module header), with the outer
/// loss per run. `target` is r + γ (1 − d) V' `[R, B, 1]` at the current rewards.
pub fn reward_weights(
    critic: &Critic,
    x: Tensor<3>,
    target: Tensor<3>,
    x0: Tensor<3>,
    x1: Tensor<3>,
    y: Tensor<2>,
    w: Tensor<2>,
    lr: f64,
    outer_weight: f64,
) -> (Tensor<3>, Tensor<1>) {
    let [r, b, _] = x.dims();
    let stepped = inner_step(critic, x.clone(), target, lr);
    let outer = outer_loss(&stepped, x0, x1, y, w, outer_weight);
    let grads = crate::params::loss_grads(outer.clone().sum(), &stepped);
    let g = layer_grads(&stepped.twin, &grads);
    // the directional derivatives at ψ (the copy before its step), along g, summed over each run's twins
    let jvp = mlp_jvp(&critic.twin, &g, twice(x)).reshape([r, 2, b, 1]).sum_dim(1).reshape([r, b, 1]);
    (jvp * (2.0 * lr / b as f64), outer.detach())
}

/// Host-side inputs of one bilevel reward step, all `[R, ...]` run-major.
pub struct BilevelBatch<'a> {
    /// The SAC minibatch of this step.
    pub batch: &'a Batch,
    /// r̂ of the batch's (obs, act) at the current reward model, `[R, B]`.
    pub reward: &'a [f32],
    /// Standard-normal noise for the target's next actions `[R, B, A]`.
    pub noise_next: Vec<f32>,
    /// First step (obs, act) of σ0 and σ1 of each run's last labelled pairs, `[R, P, o + a]`.
    pub first0: Vec<f32>,
    pub first1: Vec<f32>,
    /// Labels and weights (0 for padding) `[R, P]`.
    pub y: Vec<f32>,
    pub w: Vec<f32>,
    pub pairs: usize,
}

/// The weights `c` `[R, B]` of one bilevel reward step of every run and its outer loss `[R]`: the inner
/// step is SGD at `critic_lr` (the reference's `MetaOptim.meta_step`), the TD target SAC's soft target
/// with the current actor, target critics and α.
pub fn bilevel_weights(sac: &Sac, discount: f64, critic_lr: f64, outer_weight: f64, b: BilevelBatch) -> (Vec<f32>, Vec<f32>) {
    let batch = b.batch;
    let (r, n) = (batch.runs, batch.batch);
    let device: Device = sac.device().clone();
    let o = batch.obs.len() / (r * n);
    let a = batch.act.len() / (r * n);
    let obs = tensor3(batch.obs.clone(), [r, n, o], &device);
    let act = tensor3(batch.act.clone(), [r, n, a], &device);
    let next_obs = tensor3(batch.next_obs.clone(), [r, n, o], &device);
    let not_done = tensor3(batch.not_done.clone(), [r, n, 1], &device);
    let reward = tensor3(b.reward.to_vec(), [r, n, 1], &device);
    let alpha = sac.temperature.alpha().detach();
    let (mean, log_std) = sac.actor.forward(next_obs.clone());
    let next = squashed_sample(mean, log_std, tensor3(b.noise_next, [r, n, a], &device));
    let (tq1, tq2) = sac.critic_target.forward(next_obs, next.action);
    let target = soft_td_target(reward, not_done, discount, tq1, tq2, alpha, next.log_prob);
    let x = Tensor::cat(vec![obs, act], 2);
    let d = o + a;
    let x0 = tensor3(b.first0, [r, b.pairs, d], &device);
    let x1 = tensor3(b.first1, [r, b.pairs, d], &device);
    let t2 = |v: Vec<f32>| Tensor::<2>::from_data(burn::tensor::TensorData::new(v, [r, b.pairs]), &device);
    let (c, outer) = reward_weights(&sac.critic, x, target, x0, x1, t2(b.y), t2(b.w), critic_lr, outer_weight);
    (to_vec(c), to_vec(outer))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::{Activation, Init};
    use qpa_core::rng::{Stream, stream};
    use rand::Rng as _;

    fn tiny_critic(runs: usize, d: &Device) -> Critic {
        let mut rngs: Vec<_> = (0..runs as u64).map(|s| stream(s, Stream::Init, 0)).collect();
        let q = |rngs: &mut [qpa_core::rng::Rng]| BatchedMlp::new(3, 6, 2, 1, Activation::Relu, Init::TorchDefault, rngs, d);
        let q1 = q(&mut rngs);
        let q2 = q(&mut rngs);
        Critic::from_pair(q1, q2)
    }

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = stream(seed, Stream::Feedback, 3);
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    /// The whole bilevel objective F(r) = L_out(ψ − α ∇ψ L_c(ψ; r)) of each run, at rewards `r` `[R, B]`.
    fn objective(
        critic: &Critic,
        x: &[f32],
        rest: &[f32],
        r: &[f32],
        pairs: &(Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>),
        d: &Device,
    ) -> Vec<f64> {
        let (runs, b, p) = (2, 5, 4);
        let target = tensor3(r.to_vec(), [runs, b, 1], d) + tensor3(rest.to_vec(), [runs, b, 1], d);
        let stepped = inner_step(critic, tensor3(x.to_vec(), [runs, b, 3], d), target, 0.5);
        let t2 = |v: &Vec<f32>| Tensor::<2>::from_data(burn::tensor::TensorData::new(v.clone(), [runs, p]), d);
        let out = outer_loss(
            &stepped,
            tensor3(pairs.0.clone(), [runs, p, 3], d),
            tensor3(pairs.1.clone(), [runs, p, 3], d),
            t2(&pairs.2),
            t2(&pairs.3),
            0.1,
        );
        to_vec(out).iter().map(|&v| v as f64).collect()
    }

    #[test]
    fn reward_weights_equal_finite_differences_of_the_bilevel_objective() {
        let d = Device::flex().autodiff();
        let critic = tiny_critic(2, &d);
        let (runs, b, p) = (2, 5, 4);
        let x = random(runs * b * 3, 0);
        let rest: Vec<f32> = random(runs * b, 1).iter().map(|v| v * 0.5).collect();
        let r = random(runs * b, 2);
        // run 1's last pair is padding (weight 0)
        let pairs = (
            random(runs * p * 3, 3),
            random(runs * p * 3, 4),
            vec![1.0, 0.0, 1.0, 0.5, 0.0, 1.0, 1.0, 0.0],
            vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
        );
        let target = tensor3(r.clone(), [runs, b, 1], &d) + tensor3(rest.clone(), [runs, b, 1], &d);
        let t2 = |v: &Vec<f32>| Tensor::<2>::from_data(burn::tensor::TensorData::new(v.clone(), [runs, p]), &d);
        let (c, outer) = reward_weights(
            &critic,
            tensor3(x.clone(), [runs, b, 3], &d),
            target,
            tensor3(pairs.0.clone(), [runs, p, 3], &d),
            tensor3(pairs.1.clone(), [runs, p, 3], &d),
            t2(&pairs.2),
            t2(&pairs.3),
            0.5,
            0.1,
        );
        let (c, outer) = (to_vec(c), to_vec(outer));
        let f0 = objective(&critic, &x, &rest, &r, &pairs, &d);
        for k in 0..runs {
            assert!((outer[k] as f64 - f0[k]).abs() < 1e-6, "outer loss is the objective");
        }
        // small steps: F is piecewise smooth (ReLU kinks of Q_ψ' move with r); f32 noise ≈ 3e-6 here
        let h = 2e-3f32;
        let mut largest = 0f64;
        for j in 0..runs * b {
            let (mut up, mut down) = (r.clone(), r.clone());
            up[j] += h;
            down[j] -= h;
            let (fu, fd) = (objective(&critic, &x, &rest, &up, &pairs, &d), objective(&critic, &x, &rest, &down, &pairs, &d));
            let run = j / b;
            let fd_grad = (fu[run] - fd[run]) / (2.0 * h as f64);
            largest = largest.max(fd_grad.abs());
            assert!((c[j] as f64 - fd_grad).abs() < 1e-2 * fd_grad.abs() + 6e-6, "c[{j}] = {} vs finite difference {fd_grad}", c[j]);
            // a run's rewards never move another run's objective
            let other = 1 - run;
            assert_eq!(fu[other], f0[other]);
        }
        assert!(largest > 1e-4, "the check is not vacuous (largest |dF/dr| = {largest})");
    }

    #[test]
    fn jvp_of_a_leaky_mlp_matches_a_central_difference() {
        let d = Device::flex();
        let mut rngs = vec![stream(5, Stream::Init, 0)];
        let mlp = BatchedMlp::new(3, 7, 2, 2, Activation::LeakyRelu, Init::TorchDefault, &mut rngs, &d);
        let x = tensor3(random(4 * 3, 6), [1, 4, 3], &d);
        let dirs: Vec<(Tensor<3>, Tensor<3>)> = mlp
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let (w, b) = (l.weight.val(), l.bias.val());
                let (nw, nb) = (w.shape().num_elements(), b.shape().num_elements());
                let dw = Tensor::<1>::from_floats(random(nw, 10 + i as u64).as_slice(), &d).reshape(w.shape());
                let db = Tensor::<1>::from_floats(random(nb, 20 + i as u64).as_slice(), &d).reshape(b.shape());
                (dw, db)
            })
            .collect();
        let shifted = |eps: f64| {
            let mut m = mlp.clone();
            for (l, (dw, db)) in m.layers.iter_mut().zip(&dirs) {
                l.weight = Param::from_tensor(l.weight.val() + dw.clone() * eps);
                l.bias = Param::from_tensor(l.bias.val() + db.clone() * eps);
            }
            to_vec(m.forward(x.clone()))
        };
        let jvp = to_vec(mlp_jvp(&mlp, &dirs, x.clone()));
        let (up, down) = (shifted(1e-3), shifted(-1e-3));
        for i in 0..jvp.len() {
            let fd = (up[i] - down[i]) as f64 / 2e-3;
            assert!((jvp[i] as f64 - fd).abs() < 1e-2 * fd.abs().max(0.1), "{i}: {} vs {fd}", jvp[i]);
        }
    }
}
