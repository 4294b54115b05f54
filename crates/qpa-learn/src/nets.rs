//! Networks batched over independent runs: every parameter has a leading run dimension `R`, so one call
//! evaluates (and one backward differentiates) all runs, while no arithmetic mixes two runs.
//!
//! Every parameter is rank 3 (`[R, in, out]` weights, `[R, 1, out]` biases, `[R, 1, 1]` log α), which
//! keeps the parameter-wide helpers in `params.rs` simple. Initial values come from the host (see
//! `init.rs`) with each run's own generator.

use std::cell::Cell;
use std::sync::atomic::{AtomicU8, Ordering};

use burn::module::{Module, Param};
use burn::tensor::activation::{leaky_relu, relu};
use burn::tensor::{Device, FloatDType, Tensor, TensorData};

use qpa_core::rng::Rng;

use crate::init;

/// `R` independent affine maps: `[R, B, in] -> [R, B, out]`.
#[derive(Module, Debug)]
pub struct BatchedLinear {
    /// `[R, in, out]`
    pub weight: Param<Tensor<3>>,
    /// `[R, 1, out]`
    pub bias: Param<Tensor<3>>,
}

/// How a layer's initial values are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Init {
    /// Orthogonal weight, zero bias (pytorch_sac).
    Orthogonal,
    /// PyTorch's `nn.Linear` default.
    TorchDefault,
}

impl BatchedLinear {
    /// One layer for `rngs.len()` runs, each run's values from its own generator.
    pub fn new(fan_in: usize, fan_out: usize, init: Init, rngs: &mut [Rng], device: &Device) -> Self {
        let runs = rngs.len();
        let mut w = Vec::with_capacity(runs * fan_in * fan_out);
        let mut b = Vec::with_capacity(runs * fan_out);
        match init {
            Init::Orthogonal => {
                // (each run's matrix from its own generator on as many threads as there are cores: the same
                // values as one after the other; a 1024² Gram–Schmidt takes ~0.5 s, so 240 runs' actors and
                // twin critics took ~6 min of host time on one thread before the first update)
                for m in init::per_run(rngs, |rng| init::orthogonal(fan_in, fan_out, rng)) {
                    w.extend(m);
                }
                b.resize(runs * fan_out, 0.0);
            }
            Init::TorchDefault => {
                for rng in rngs.iter_mut() {
                    let (wr, br) = init::torch_default(fan_in, fan_out, rng);
                    w.extend(wr);
                    b.extend(br);
                }
            }
        }
        BatchedLinear {
            weight: Param::from_tensor(Tensor::from_data(TensorData::new(w, [runs, fan_in, fan_out]), device)),
            bias: Param::from_tensor(Tensor::from_data(TensorData::new(b, [runs, 1, fan_out]), device)),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        // [R, B, in] x [R, in, out] + [R, 1, out] -> [R, B, out]
        matmul(x, self.weight.val()) + self.bias.val()
    }
}

/// Operand precision of the networks' matrix products (PyTorch's `set_float32_matmul_precision`, as a
/// process-wide switch). Parameters, activations, losses and optimizer states stay `f32`; only the two
/// operands of each matmul are rounded, and the product is cast back to `f32`. Half-precision operands
/// let the GPU use its cooperative-matrix (tensor-core) units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulPrecision {
    F32,
    Bf16,
    F16,
}

impl MatmulPrecision {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "f32" => Some(Self::F32),
            "bf16" => Some(Self::Bf16),
            "f16" => Some(Self::F16),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::F16 => "f16",
        }
    }

    /// The operand dtype, `None` for plain f32.
    pub fn dtype(self) -> Option<FloatDType> {
        match self {
            Self::F32 => None,
            Self::Bf16 => Some(FloatDType::BF16),
            Self::F16 => Some(FloatDType::F16),
        }
    }
}

static PRECISION: AtomicU8 = AtomicU8::new(0);

/// Set the operand precision of every later network matmul in this process.
pub fn set_matmul_precision(p: MatmulPrecision) {
    PRECISION.store(p as u8, Ordering::Relaxed);
}

thread_local! {
    /// A [`PrecisionScope`]'s precision, over the process's while the scope lives.
    static SCOPED: Cell<Option<MatmulPrecision>> = const { Cell::new(None) };
}

/// The matmul precision of this thread: a live [`PrecisionScope`]'s, else the process's.
pub fn matmul_precision() -> MatmulPrecision {
    SCOPED.with(Cell::get).unwrap_or(match PRECISION.load(Ordering::Relaxed) {
        1 => MatmulPrecision::Bf16,
        2 => MatmulPrecision::F16,
        _ => MatmulPrecision::F32,
    })
}

/// While it lives, the networks built or run on this thread use `p` (and its [`loss_scale`]), whatever the
/// process's precision; the one before comes back when it drops. A network's backward follows the
/// precision of its forward (the casts are recorded there).
#[must_use = "the precision holds only while the scope lives"]
pub struct PrecisionScope(Option<MatmulPrecision>);

impl PrecisionScope {
    pub fn enter(p: MatmulPrecision) -> Self {
        PrecisionScope(SCOPED.with(|s| s.replace(Some(p))))
    }
}

impl Drop for PrecisionScope {
    fn drop(&mut self) {
        SCOPED.with(|s| s.set(self.0));
    }
}

/// The static loss scale of the process's precision: losses are multiplied by it before `backward` and
/// gradients divided by it after (see [`crate::params::unscale`]). With f16 operands the backward matmuls
/// read the output gradients rounded to f16, whose normal range ends at 6.1e-5; per-element gradients of
/// a batch-mean loss sit around 1e-5..1e-3 and would lose bits or flush to zero. 2^10 is a power of two,
/// so scaling and unscaling are exact in f32. bf16 shares f32's exponent range and needs no scale.
pub fn loss_scale() -> f64 {
    match matmul_precision() {
        MatmulPrecision::F16 => 1024.0,
        _ => 1.0,
    }
}

/// `a · b` at the process's matmul precision; the result is `f32`.
pub fn matmul<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    matmul_at(a, b, matmul_precision())
}

/// `a · b` with operands rounded to `p`; the result is `f32`. A product with one output column (a network's
/// last layer to a scalar, and its weight gradient) goes the way [`matvec`] says.
pub fn matmul_at<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: MatmulPrecision) -> Tensor<D> {
    if b.dims()[D - 1] == 1 {
        return matvec_as(a, b, p, matvec());
    }
    plain_matmul(a, b, p)
}

fn plain_matmul<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: MatmulPrecision) -> Tensor<D> {
    match p.dtype() {
        None => a.matmul(b),
        Some(dt) => a.cast(dt).matmul(b.cast(dt)).cast(FloatDType::F32),
    }
}

/// How a product `[.., M, K] · [.., K, 1]` is computed.
///
/// burn's matmul picks other kernels for a few output columns than for many. On the H200's Vulkan driver
/// (session 20, `bench/results/2026-12-21-h200-session20.md`) `[9, 8192, 256] · [9, 256, 1]` came out wrong
/// for every batch slot but the first (8 of 9 slots off by O(1)), and the same with two columns, where
/// `[3, 20000, 256]` and 256 columns at `[9, 8192, 256]` were right: the reward model's last layer on 8,192
/// rows and more, so its relabelling and ensemble queries. The CPU backend is right.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatVec {
    /// burn's matmul as it is.
    Burn,
    /// The operands rounded to the precision, multiplied elementwise in f32 and summed over K.
    MulSum,
}

impl std::str::FromStr for MatVec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "burn" => Ok(MatVec::Burn),
            "mul-sum" => Ok(MatVec::MulSum),
            other => Err(format!("QPA_MATVEC={other:?}: expected burn or mul-sum")),
        }
    }
}

/// The process's [`MatVec`]: `QPA_MATVEC` (burn, mul-sum) if set, else [`MatVec::MulSum`]. An unknown value
/// panics at the first one-column product, naming it.
pub fn matvec() -> MatVec {
    static CHOICE: std::sync::OnceLock<MatVec> = std::sync::OnceLock::new();
    *CHOICE.get_or_init(|| match std::env::var("QPA_MATVEC") {
        Ok(v) => v.parse().unwrap_or_else(|e: String| panic!("{e}")),
        Err(_) => MatVec::MulSum,
    })
}

/// `a · b` (`[.., M, K] · [.., K, N]`, meant for few columns N) computed as `how` says, operands rounded to
/// `p`, the result f32. [`MatVec::MulSum`] holds an `[.., M, N, K]` product: N times `a`'s size.
pub fn matvec_as<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: MatmulPrecision, how: MatVec) -> Tensor<D> {
    let round = |t: Tensor<D>| match p.dtype() {
        None => t,
        Some(dt) => t.cast(dt).cast(FloatDType::F32),
    };
    match how {
        MatVec::Burn => plain_matmul(a, b, p),
        MatVec::MulSum if b.dims()[D - 1] == 1 => (round(a) * round(b).swap_dims(D - 1, D - 2)).sum_dim(D - 1),
        MatVec::MulSum => {
            let (ad, n) = (a.dims(), b.dims()[D - 1]);
            let (m, k) = (ad[D - 2], ad[D - 1]);
            let s: usize = ad[..D - 2].iter().product();
            let mut out = ad;
            out[D - 1] = n;
            // [S, M, 1, K] ⊙ [S, 1, N, K] summed over K
            let a: Tensor<4> = round(a).reshape([s, m, 1, k]);
            let bt: Tensor<4> = round(b).swap_dims(D - 1, D - 2).reshape([s, 1, n, k]);
            (a * bt).sum_dim(3).reshape(out)
        }
    }
}

/// Hidden-layer activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Relu,
    /// LeakyReLU with PyTorch's slope 0.01 (B-Pref's reward model).
    LeakyRelu,
    /// tanh (stable-baselines3's default for PPO's policy and value networks).
    Tanh,
}

/// An MLP `in -> hidden x layers -> out` batched over runs.
#[derive(Module, Debug)]
pub struct BatchedMlp {
    pub layers: Vec<BatchedLinear>,
    /// LeakyReLU (slope 0.01) between layers instead of ReLU.
    pub leaky: bool,
    /// tanh between layers instead of ReLU.
    pub tanh: bool,
}

impl BatchedMlp {
    pub fn new(
        fan_in: usize,
        hidden: usize,
        hidden_layers: usize,
        fan_out: usize,
        activation: Activation,
        init: Init,
        rngs: &mut [Rng],
        device: &Device,
    ) -> Self {
        let mut dims = vec![fan_in];
        dims.extend(std::iter::repeat_n(hidden, hidden_layers));
        dims.push(fan_out);
        let layers = dims.windows(2).map(|d| BatchedLinear::new(d[0], d[1], init, rngs, device)).collect();
        BatchedMlp { layers, leaky: activation == Activation::LeakyRelu, tanh: activation == Activation::Tanh }
    }

    /// `[R, B, in] -> [R, B, out]`, no activation after the last layer.
    pub fn forward(&self, mut x: Tensor<3>) -> Tensor<3> {
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = self.activation(x);
            }
        }
        x
    }

    /// The hidden layers' activation.
    pub fn activation(&self, x: Tensor<3>) -> Tensor<3> {
        if self.tanh {
            x.tanh()
        } else if self.leaky {
            leaky_relu(x, 0.01)
        } else {
            relu(x)
        }
    }

    pub fn runs(&self) -> usize {
        self.layers[0].weight.val().dims()[0]
    }
}

/// Diagonal-Gaussian actor head: the trunk outputs `[mean, raw log std]`; the log std is squashed into
/// `[log_std_min, log_std_max]` with tanh, as pytorch_sac's `DiagGaussianActor`.
#[derive(Module, Debug)]
pub struct Actor {
    pub trunk: BatchedMlp,
    pub act_dim: usize,
    pub log_std_min: f64,
    pub log_std_max: f64,
}

impl Actor {
    /// `[R, B, obs] -> (mean [R, B, A], log_std [R, B, A])`.
    pub fn forward(&self, obs: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let out = self.trunk.forward(obs);
        let a = self.act_dim;
        let mean = out.clone().narrow(2, 0, a);
        let log_std = out.narrow(2, a, a).tanh();
        let (lo, hi) = (self.log_std_min, self.log_std_max);
        let log_std = (log_std + 1.0) * (0.5 * (hi - lo)) + lo;
        (mean, log_std)
    }
}

/// Twin Q-networks on `[obs, action]`, held as one network of `2R` slots: slot `2r + q` is run `r`'s
/// `Q_{q+1}`. One product per layer serves both critics of every run (half the kernel launches of two
/// networks, and twice the batch per product), and each run's two slots sit next to each other, so the
/// per-run helpers of `params.rs` (which reshape a gradient to `[R, -1]`) see a run's twins together.
#[derive(Module, Debug)]
pub struct Critic {
    pub twin: BatchedMlp,
}

impl Critic {
    /// Interleave two networks of `R` slots (`q1`, `q2`, same shapes) into the `2R`-slot twin.
    pub fn from_pair(q1: BatchedMlp, q2: BatchedMlp) -> Self {
        let interleave = |a: Tensor<3>, b: Tensor<3>| {
            let [r, i, o] = a.dims();
            Tensor::stack::<4>(vec![a, b], 1).reshape([2 * r, i, o]).detach()
        };
        let layers = q1
            .layers
            .into_iter()
            .zip(q2.layers)
            .map(|(a, b)| BatchedLinear {
                weight: Param::from_tensor(interleave(a.weight.val(), b.weight.val())),
                bias: Param::from_tensor(interleave(a.bias.val(), b.bias.val())),
            })
            .collect();
        Critic { twin: BatchedMlp { layers, leaky: q1.leaky, tanh: q1.tanh } }
    }

    /// Number of runs `R` (half the twin's slots).
    pub fn runs(&self) -> usize {
        self.twin.runs() / 2
    }

    /// `[R, B, obs], [R, B, A] -> (Q1, Q2)`, each `[R, B, 1]`.
    pub fn forward(&self, obs: Tensor<3>, act: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        self.forward_x(Tensor::cat(vec![obs, act], 2))
    }

    /// Both critics on `x = [obs, action]` `[R, B, obs + A]`: `(Q1, Q2)`, each `[R, B, 1]`.
    pub fn forward_x(&self, x: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let [r, b, _] = x.dims();
        let q = self.twin.forward(twice(x)).reshape([r, 2, b, 1]);
        (q.clone().narrow(1, 0, 1).reshape([r, b, 1]), q.narrow(1, 1, 1).reshape([r, b, 1]))
    }
}

/// `[R, B, D] -> [2R, B, D]`, each run's rows twice in a row (the input of both of its twin slots).
pub fn twice(x: Tensor<3>) -> Tensor<3> {
    let [r, b, d] = x.dims();
    x.unsqueeze_dim::<4>(1).expand([r, 2, b, d]).reshape([2 * r, b, d])
}

/// The learnable temperature, `log α` per run: `[R, 1, 1]`.
#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<3>>,
}

impl Temperature {
    pub fn new(runs: usize, init_alpha: f64, device: &Device) -> Self {
        let v = vec![init_alpha.ln() as f32; runs];
        Temperature { log_alpha: Param::from_tensor(Tensor::from_data(TensorData::new(v, [runs, 1, 1]), device)) }
    }

    /// α = exp(log α), `[R, 1, 1]`.
    pub fn alpha(&self) -> Tensor<3> {
        self.log_alpha.val().exp()
    }
}

/// Host data to a `[R, B, D]` tensor.
pub fn tensor3(data: Vec<f32>, shape: [usize; 3], device: &Device) -> Tensor<3> {
    debug_assert_eq!(data.len(), shape.iter().product::<usize>());
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// A tensor back to the host as `f32`s.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 tensor data")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_twin_critic_gives_each_run_the_outputs_of_its_two_separate_networks() {
        use qpa_core::rng::{Stream, stream};
        let d = Device::flex();
        let mut rngs: Vec<Rng> = (0..3).map(|s| stream(s, Stream::Init, 0)).collect();
        let mlp = |rngs: &mut [Rng]| BatchedMlp::new(5, 7, 2, 1, Activation::Relu, Init::TorchDefault, rngs, &d);
        let (q1, q2) = (mlp(&mut rngs), mlp(&mut rngs));
        let x = tensor3((0..3 * 4 * 5).map(|i| (i as f32 * 0.61).sin()).collect(), [3, 4, 5], &d);
        let (want1, want2) = (to_vec(q1.forward(x.clone())), to_vec(q2.forward(x.clone())));
        let critic = Critic::from_pair(q1, q2);
        assert_eq!((critic.runs(), critic.twin.runs()), (3, 6));
        let (got1, got2) = critic.forward_x(x);
        assert_eq!(got1.dims(), [3, 4, 1]);
        assert_eq!(to_vec(got1), want1);
        assert_eq!(to_vec(got2), want2);
        assert_ne!(want1, want2);
    }

    #[test]
    fn every_way_of_a_one_column_product_gives_the_product_and_its_gradients() {
        let d = Device::flex().autodiff();
        let (sl, m, k) = (3, 5, 4);
        let ha: Vec<f32> = (0..sl * m * k).map(|i| (i as f32 * 0.53).cos()).collect();
        let hb: Vec<f32> = (0..sl * k).map(|i| (i as f32 * 0.29).sin()).collect();
        let hc: Vec<f32> = (0..sl * m).map(|i| 1.0 + (i as f32 * 0.71).sin()).collect();
        // float64 by hand: y[s,i] = Σ_q a[s,i,q] b[s,q]; ∂/∂a[s,i,q] = c[s,i] b[s,q]; ∂/∂b[s,q] = Σ_i a[s,i,q] c[s,i]
        let y64: Vec<f64> = (0..sl * m).map(|r| (0..k).map(|q| ha[r * k + q] as f64 * hb[(r / m) * k + q] as f64).sum()).collect();
        let ga64: Vec<f64> = (0..sl * m * k).map(|e| hc[e / k] as f64 * hb[(e / (m * k)) * k + e % k] as f64).collect();
        let gb64: Vec<f64> = (0..sl * k).map(|e| (0..m).map(|i| ha[((e / k) * m + i) * k + e % k] as f64 * hc[(e / k) * m + i] as f64).sum()).collect();
        let close = |got: Vec<f32>, want: &[f64], what: &str| {
            assert_eq!(got.len(), want.len(), "{what}");
            for (g, w) in got.iter().zip(want) {
                assert!((*g as f64 - w).abs() < 1e-5, "{what}: {g} against {w}");
            }
        };
        for how in [MatVec::Burn, MatVec::MulSum] {
            let a: Tensor<3> = tensor3(ha.clone(), [sl, m, k], &d).require_grad();
            let b: Tensor<3> = tensor3(hb.clone(), [sl, k, 1], &d).require_grad();
            let y = matvec_as(a.clone(), b.clone(), MatmulPrecision::F32, how);
            assert_eq!(y.dims(), [sl, m, 1], "{how:?}");
            let g = (y.clone() * tensor3(hc.clone(), [sl, m, 1], &d)).sum().backward();
            close(to_vec(y), &y64, &format!("{how:?} y"));
            close(to_vec(a.grad(&g).expect("∂a")), &ga64, &format!("{how:?} ∂a"));
            close(to_vec(b.grad(&g).expect("∂b")), &gb64, &format!("{how:?} ∂b"));
        }
        // and on several columns, against burn's matmul
        let a: Tensor<3> = tensor3(ha.clone(), [sl, m, k], &d);
        let b3: Tensor<3> = tensor3((0..sl * k * 3).map(|i| (i as f32 * 0.43).cos()).collect(), [sl, k, 3], &d);
        let (want, got) = (to_vec(a.clone().matmul(b3.clone())), to_vec(matvec_as(a, b3, MatmulPrecision::F32, MatVec::MulSum)));
        assert_eq!(got.len(), want.len());
        assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-5), "{got:?} against {want:?}");
        assert_eq!("mul-sum".parse::<MatVec>(), Ok(MatVec::MulSum));
        let bad = "mulsum".parse::<MatVec>().unwrap_err();
        assert!(bad.contains("QPA_MATVEC=\"mulsum\"") && bad.contains("mul-sum"), "{bad}");
    }

    #[test]
    fn half_precision_matmul_rounds_operands_and_still_differentiates() {
        let d = Device::flex().autodiff();
        let a: Tensor<3> = tensor3((0..24).map(|i| 1.0 + i as f32 / 7.0).collect(), [2, 3, 4], &d).require_grad();
        let b: Tensor<3> = tensor3((0..16).map(|i| (i as f32 * 0.37).sin()).collect(), [2, 4, 2], &d);
        let exact = to_vec(matmul_at(a.clone(), b.clone(), MatmulPrecision::F32));
        for p in [MatmulPrecision::Bf16, MatmulPrecision::F16] {
            let c = matmul_at(a.clone(), b.clone(), p);
            let got = to_vec(c.clone());
            let scale = exact.iter().fold(0f32, |m, x| m.max(x.abs()));
            let err = got.iter().zip(&exact).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale;
            // bf16 keeps 8 significant bits (relative rounding 2^-8 per operand), f16 11
            let bound = if p == MatmulPrecision::Bf16 { 2e-2 } else { 3e-3 };
            assert!(err > 0.0 && err < bound, "{}: relative error {err}", p.name());
            let g = c.sum().backward();
            let ga = to_vec(a.grad(&g).expect("gradient through the casts"));
            // d sum(a·b)/da_ik = sum_j b_kj, up to operand rounding
            let want: Vec<f32> = (0..2)
                .flat_map(|r| (0..3).flat_map(move |_| (0..4).map(move |k| (0..2).map(|j| ((r * 8 + k * 2 + j) as f32 * 0.37).sin()).sum::<f32>())))
                .collect();
            for (x, y) in ga.iter().zip(&want) {
                assert!((x - y).abs() < 2e-2, "{}: grad {x} vs {y}", p.name());
            }
        }
    }
}
