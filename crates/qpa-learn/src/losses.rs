//! SAC's losses as pure functions of tensors, batched over runs. Each returns the per-run loss `[R]`;
//! the caller sums over runs before `backward`, which keeps every run's gradient its own.
//!
//! Equations from Haarnoja et al., "Soft Actor-Critic Algorithms and Applications" (arXiv:1812.05905),
//! in the form pytorch_sac (the reference's SAC) implements them.

use burn::tensor::Tensor;
use burn::tensor::activation::softplus;

const LN_2: f64 = std::f64::consts::LN_2;
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// A reparameterised sample of the tanh-squashed Gaussian and its log-density.
pub struct SquashedSample {
    /// `tanh(μ + σ ε)`, `[R, B, A]`.
    pub action: Tensor<3>,
    /// `log π(a | s)`, summed over action dims: `[R, B, 1]`.
    pub log_prob: Tensor<3>,
}

/// [`squashed_sample`]'s action alone, `tanh(μ + σ ε)`, by the same ops (the same values, bit for bit).
pub fn squashed_action(mean: Tensor<3>, log_std: Tensor<3>, eps: Tensor<3>) -> Tensor<3> {
    (mean + log_std.exp() * eps).tanh()
}

/// Sample `a = tanh(μ + σ ε)` with `ε ~ N(0, I)` given, and its log-density with the tanh correction
/// (Eq. 26 of arXiv:1812.05905): `log N(u; μ, σ) − Σ log(1 − tanh²(u))`, where the correction is written
/// `2 (log 2 − u − softplus(−2u))` for stability, as in pytorch_sac's `TanhTransform`.
pub fn squashed_sample(mean: Tensor<3>, log_std: Tensor<3>, eps: Tensor<3>) -> SquashedSample {
    let u = mean + log_std.clone().exp() * eps.clone(); // [R, B, A]
    // log N(u; μ, σ) = −ε²/2 − log σ − ½ log 2π
    let gauss = eps.square() * (-0.5) - log_std - HALF_LN_2PI;
    let correction = (u.clone().neg() + LN_2 - softplus(u.clone() * (-2.0), 1.0)) * 2.0;
    let log_prob = (gauss - correction).sum_dim(2); // [R, B, 1]
    SquashedSample { action: u.tanh(), log_prob }
}

/// The soft target `y = r + γ (1 − d) (min(Q1', Q2')(s', a') − α log π(a' | s'))` (Eq. 3, with the clipped
/// double-Q of TD3), detached. Inputs `[R, B, 1]`, `alpha` `[R, 1, 1]`.
pub fn soft_td_target(
    reward: Tensor<3>,
    not_done: Tensor<3>,
    discount: f64,
    target_q1: Tensor<3>,
    target_q2: Tensor<3>,
    alpha: Tensor<3>,
    next_log_prob: Tensor<3>,
) -> Tensor<3> {
    let soft_v = target_q1.min_pair(target_q2) - alpha * next_log_prob;
    (reward + not_done * soft_v * discount).detach()
}

/// Critic loss `J_Q = E[(Q1 − y)²] + E[(Q2 − y)²]` (Eq. 5), per run: `[R]`.
pub fn critic_loss(q1: Tensor<3>, q2: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    let l1 = (q1 - target.clone()).square().mean_dims(&[1, 2]);
    let l2 = (q2 - target).square().mean_dims(&[1, 2]);
    (l1 + l2).flatten(0, 2)
}

/// Actor loss `J_π = E[α log π(a|s) − min(Q1, Q2)(s, a)]` (Eq. 7), per run: `[R]`. `alpha` is taken as a
/// constant here; its gradient comes from [`alpha_loss`].
pub fn actor_loss(alpha: Tensor<3>, log_prob: Tensor<3>, q1: Tensor<3>, q2: Tensor<3>) -> Tensor<1> {
    (alpha.detach() * log_prob - q1.min_pair(q2)).mean_dims(&[1, 2]).flatten(0, 2)
}

/// Temperature loss `J(α) = E[α (−log π(a|s) − H̄)]` (Eq. 18), per run: `[R]`. The log-probabilities are
/// constants here. pytorch_sac differentiates α itself (not log α) in this product; so do we.
pub fn alpha_loss(log_alpha: Tensor<3>, log_prob: Tensor<3>, target_entropy: f64) -> Tensor<1> {
    let gap = (log_prob.detach().neg() - target_entropy).mean_dims(&[1, 2]); // [R, 1, 1]
    (log_alpha.exp() * gap).flatten(0, 2)
}

/// Per-row Bradley–Terry cross-entropy `[S, B]` (see [`bradley_terry_loss`]).
pub fn bradley_terry_ce(s0: Tensor<2>, s1: Tensor<2>, y: Tensor<2>) -> Tensor<2> {
    let z = s1 - s0;
    softplus(z.clone().neg(), 1.0) * y.clone() + softplus(z, 1.0) * (y.neg() + 1.0)
}

/// Bradley–Terry cross-entropy of the seed paper (Eq. 2–3), with soft targets: `s0`, `s1` `[S, B]` are
/// the summed predicted rewards Σ r̂ of σ0 and σ1, `y` `[S, B]` the target P[σ1 ≻ σ0] ∈ {0, ½, 1} and
/// `w` `[S, B]` row weights (0 for padding). With z = s1 − s0,
/// `−y log σ(z) − (1 − y) log σ(−z) = y softplus(−z) + (1 − y) softplus(z)`; returns the weighted mean per
/// slot `[S]` (a slot is one ensemble member of one run).
pub fn bradley_terry_loss(s0: Tensor<2>, s1: Tensor<2>, y: Tensor<2>, w: Tensor<2>) -> Tensor<1> {
    let ce = bradley_terry_ce(s0, s1, y);
    let num = (ce * w.clone()).sum_dim(1); // [S, 1]
    let den = w.sum_dim(1).clamp_min(1e-12);
    (num / den).flatten(0, 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::{tensor3, to_vec};
    use burn::tensor::Device;

    fn dev() -> Device {
        Device::flex()
    }

    fn close(a: &[f32], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((*x as f64 - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
        }
    }

    // Reference values: float64 in Python (numpy), the formulas written out independently:
    //   mu, ls, eps = 0.3, -0.5, 1.2 ; u = mu + exp(ls) * eps ; a = tanh(u)
    //   logp = -eps**2/2 - ls - 0.5*log(2*pi) - log(1 - tanh(u)**2)
    #[test]
    fn squashed_log_prob_matches_float64_reference() {
        let cases = [(0.3, -0.5, 1.2), (-1.1, 0.4, -0.7), (2.5, -2.0, 0.1), (0.0, 1.5, 2.0)];
        let mean: Vec<f32> = cases.iter().map(|c| c.0 as f32).collect();
        let ls: Vec<f32> = cases.iter().map(|c| c.1 as f32).collect();
        let eps: Vec<f32> = cases.iter().map(|c| c.2 as f32).collect();
        let s = squashed_sample(tensor3(mean, [1, 4, 1], &dev()), tensor3(ls, [1, 4, 1], &dev()), tensor3(eps, [1, 4, 1], &dev()));
        let mut want_a = vec![];
        let mut want_lp = vec![];
        for &(m, l, e) in &cases {
            let u: f64 = m + f64::exp(l) * e;
            want_a.push(u.tanh());
            want_lp.push(-e * e / 2.0 - l - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - u.tanh().powi(2)).ln());
        }
        close(&to_vec(s.action), &want_a, 1e-6);
        close(&to_vec(s.log_prob), &want_lp, 1e-4);
    }

    #[test]
    fn log_prob_sums_over_action_dims() {
        // Two action dims with the same numbers: log-prob is twice the one-dim value.
        let one = squashed_sample(
            tensor3(vec![0.2], [1, 1, 1], &dev()),
            tensor3(vec![-1.0], [1, 1, 1], &dev()),
            tensor3(vec![0.5], [1, 1, 1], &dev()),
        );
        let two = squashed_sample(
            tensor3(vec![0.2; 2], [1, 1, 2], &dev()),
            tensor3(vec![-1.0; 2], [1, 1, 2], &dev()),
            tensor3(vec![0.5; 2], [1, 1, 2], &dev()),
        );
        let (a, b) = (to_vec(one.log_prob)[0], to_vec(two.log_prob)[0]);
        assert!((2.0 * a - b).abs() < 1e-5);
    }

    // Hand-worked: run 0 has r = [1, 0], not_done = [1, 0], Q1' = [2, 5], Q2' = [3, 4], α = 0.5,
    // log π' = [-1, 2], γ = 0.9:
    //   soft V = [min(2,3) + 0.5, min(5,4) - 1] = [2.5, 3]
    //   y = [1 + 0.9 * 2.5, 0 + 0] = [3.25, 0]
    // With Q1 = [3, 1], Q2 = [4, -1]: J_Q = mean([0.0625, 1]) + mean([0.5625, 1]) = 0.53125 + 0.78125 = 1.3125
    #[test]
    fn td_target_and_critic_loss_match_hand_worked_values() {
        let d = dev();
        let y = soft_td_target(
            tensor3(vec![1.0, 0.0], [1, 2, 1], &d),
            tensor3(vec![1.0, 0.0], [1, 2, 1], &d),
            0.9,
            tensor3(vec![2.0, 5.0], [1, 2, 1], &d),
            tensor3(vec![3.0, 4.0], [1, 2, 1], &d),
            tensor3(vec![0.5], [1, 1, 1], &d),
            tensor3(vec![-1.0, 2.0], [1, 2, 1], &d),
        );
        close(&to_vec(y.clone()), &[3.25, 0.0], 1e-6);
        let l = critic_loss(tensor3(vec![3.0, 1.0], [1, 2, 1], &d), tensor3(vec![4.0, -1.0], [1, 2, 1], &d), y);
        close(&to_vec(l), &[1.3125], 1e-6);
    }

    // Hand-worked: α = 0.2, log π = [-1, 3], Q1 = [1, 2], Q2 = [0, 5]:
    //   J_π = mean([0.2 * -1 - 0, 0.2 * 3 - 2]) = mean([-0.2, -1.4]) = -0.8
    //   J(α) with H̄ = -2: mean(0.2 * [1 + 2, -3 + 2]) = 0.2 * mean([3, -1]) = 0.2
    #[test]
    fn actor_and_alpha_losses_match_hand_worked_values() {
        let d = dev();
        let lp = tensor3(vec![-1.0, 3.0], [1, 2, 1], &d);
        let alpha = tensor3(vec![0.2], [1, 1, 1], &d);
        let a = actor_loss(alpha, lp.clone(), tensor3(vec![1.0, 2.0], [1, 2, 1], &d), tensor3(vec![0.0, 5.0], [1, 2, 1], &d));
        close(&to_vec(a), &[-0.8], 1e-6);
        let t = alpha_loss(tensor3(vec![0.2f32.ln()], [1, 1, 1], &d), lp, -2.0);
        close(&to_vec(t), &[0.2], 1e-6);
    }

    #[test]
    fn temperature_gradient_points_towards_the_target_entropy() {
        // Entropy −log π = 1 above the target −2: the loss is α·3, so ∂/∂log α = 3α > 0 and Adam lowers α.
        let d = Device::flex().autodiff();
        let log_alpha = tensor3(vec![0.1f32.ln()], [1, 1, 1], &d).require_grad();
        let loss = alpha_loss(log_alpha.clone(), tensor3(vec![-1.0], [1, 1, 1], &d), -2.0).sum();
        let g = to_vec(log_alpha.grad(&loss.backward()).unwrap());
        assert!((g[0] - 0.3).abs() < 1e-6, "{g:?}");
    }

    // Reference: float64, written out independently (the script that produced the numbers):
    //   import math
    //   sig = lambda x: 1 / (1 + math.exp(-x))
    //   rows = [(0.3, 1.1, 1.0), (2.0, -0.5, 0.0), (0.7, 0.7, 0.5), (5.0, -20.0, 1.0)]
    //   ce = [-(y * math.log(sig(b - a)) + (1 - y) * math.log(sig(a - b))) for a, b, y in rows]
    //   print(sum(ce[:3]) / 3, ce[3])   # slot 0 averages rows 0-2, slot 1 is row 3 alone
    // -> 0.38104586026675746 25.000000000013888
    #[test]
    fn bradley_terry_loss_matches_float64_reference() {
        let d = dev();
        let t2 = |v: Vec<f32>| Tensor::<2>::from_data(burn::tensor::TensorData::new(v, [2, 3]), &d);
        let l = bradley_terry_loss(
            t2(vec![0.3, 2.0, 0.7, 5.0, 0.0, 0.0]),
            t2(vec![1.1, -0.5, 0.7, -20.0, 0.0, 0.0]),
            t2(vec![1.0, 0.0, 0.5, 1.0, 0.0, 0.0]),
            t2(vec![1.0, 1.0, 1.0, 1.0, 0.0, 0.0]),
        );
        close(&to_vec(l), &[0.38104586026675746, 25.000000000013888], 1e-5);
    }
}
