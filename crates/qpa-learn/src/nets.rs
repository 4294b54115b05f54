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
    /// f32 operands that the product may round to TF32 (10 mantissa bits) on the tensor cores, f32
    /// accumulation: PyTorch's `set_float32_matmul_precision("high")`. Through cuBLAS
    /// ([`MatmulWay::Cublas`]) that is `CUBLAS_COMPUTE_32F_FAST_TF32` where [`MatmulPrecision::F32`] is IEEE
    /// f32; every other way computes it as f32 (cubecl's CUDA matmul already rounds f32 tiles to TF32, the
    /// CPU backend does not round).
    Tf32,
}

impl MatmulPrecision {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "f32" => Some(Self::F32),
            "bf16" => Some(Self::Bf16),
            "f16" => Some(Self::F16),
            "tf32" => Some(Self::Tf32),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::F16 => "f16",
            Self::Tf32 => "tf32",
        }
    }

    /// The operand dtype, `None` for f32 operands (f32 and tf32).
    pub fn dtype(self) -> Option<FloatDType> {
        match self {
            Self::F32 | Self::Tf32 => None,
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
        3 => MatmulPrecision::Tf32,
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

/// `a · b` with operands rounded to `p`; the result is `f32`. A product over more than [`MAX_MATMUL_ROWS`]
/// rows (batch slots × M) runs in pieces of at most that many, as [`MatmulWay`] says.
pub fn matmul_at<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: MatmulPrecision) -> Tensor<D> {
    matmul_as(a, b, p, matmul_way())
}

fn plain_matmul<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: MatmulPrecision) -> Tensor<D> {
    match p.dtype() {
        None => a.matmul(b),
        Some(dt) => a.cast(dt).matmul(b.cast(dt)).cast(FloatDType::F32),
    }
}

/// The most rows (batch slots × M) one matmul is given under [`MatmulWay::Pieces`].
pub const MAX_MATMUL_ROWS: usize = 32_768;

/// How a product `[S, M, K] · [S, K, N]` over many rows is computed.
///
/// On the H200's Vulkan driver (`bench/results/2026-12-21-h200-matmul-past-65535-rows.md`) burn's f32 matmul
/// went wrong past 65,535 rows (slots × M): `[9, 7282, 256] · [9, 256, 1]` (65,538 rows) was off by O(1) in
/// every slot but the first, where `[9, 7281, ..]` (65,529) was right; at `[45, 12800, 256]` the product's
/// gradient with respect to `a` too, and at `[45, 12800, 30] · [45, 30, 256]` the one with respect to `b`.
/// The CPU backend was right. f16 operands were right at those shapes in that call, but on an H100 (call 8)
/// `[45, 12800, 256] · [45, 256, 1]` came out 0.87 off with f16 operands as well: which kernel autotune picks
/// decides it, and its key has no batch size. This hit the reward model (f32 operands always) on 8,192 rows
/// and more at 3 members: its predictions, relabelling and ensemble queries, and its training at the paper's
/// minibatch; and it may hit the twin critics' last layer at f16 from R = 32 runs (2R × 1,024 rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulWay {
    /// burn's matmul as it is.
    Burn,
    /// Pieces of at most [`MAX_MATMUL_ROWS`] rows (groups of whole slots, or rows of one slot), each burn's
    /// matmul at the precision, concatenated; the backward runs on the same pieces.
    Pieces,
    /// On burn's CUDA device, cuBLAS (`qpa_kernels::cublas`, builds with the `cuda` feature): the product
    /// and its gradients as strided batched GEMMs, operands at the precision, f32 accumulation and result,
    /// whatever the row count. On any other device (the CPU side of `qpa bench --check-cpu`), or in a build
    /// without `cuda`, [`MatmulWay::Pieces`]; the CLI refuses it for a run whose device is not CUDA.
    Cublas,
}

impl std::str::FromStr for MatmulWay {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "burn" => Ok(MatmulWay::Burn),
            "pieces" => Ok(MatmulWay::Pieces),
            "cublas" => Ok(MatmulWay::Cublas),
            other => Err(format!("QPA_MATMUL={other:?}: expected burn, pieces or cublas")),
        }
    }
}

/// `QPA_MATMUL` (burn, pieces, cublas) if set, else [`MatmulWay::Pieces`]; an unknown value is an error naming
/// it (the CLI checks it before any work, and `cublas` against the run's device).
pub fn matmul_way_from_env() -> std::result::Result<MatmulWay, String> {
    Ok(matmul_way_named()?.unwrap_or(MatmulWay::Pieces))
}

/// The way `QPA_MATMUL` names, `None` where it is unset.
pub fn matmul_way_named() -> std::result::Result<Option<MatmulWay>, String> {
    match std::env::var("QPA_MATMUL") {
        Ok(v) => v.parse().map(Some),
        Err(_) => Ok(None),
    }
}

static WAY: std::sync::OnceLock<MatmulWay> = std::sync::OnceLock::new();

/// The process's [`MatmulWay`]: the one [`set_default_matmul_way`] gave, else [`matmul_way_from_env`], read
/// once. An unknown value panics at the first matmul, naming it.
pub fn matmul_way() -> MatmulWay {
    *WAY.get_or_init(|| fixed_way(MatmulWay::Pieces))
}

/// Make `way` the process's [`MatmulWay`] where `QPA_MATMUL` names none (the CLI's default for a device:
/// cuBLAS on CUDA). A way already fixed by an earlier call or matmul stays.
pub fn set_default_matmul_way(way: MatmulWay) {
    WAY.get_or_init(|| fixed_way(way));
}

/// `QPA_MATMUL`'s way, else `default`; an unknown value panics, naming it.
fn fixed_way(default: MatmulWay) -> MatmulWay {
    matmul_way_named().unwrap_or_else(|e| panic!("{e}")).unwrap_or(default)
}

/// `a · b` (`[.., M, K] · [.., K, N]`, `b`'s batch dims equal to `a`'s or all 1) computed as `how` says,
/// operands rounded to `p`, the result f32.
pub fn matmul_as<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: MatmulPrecision, how: MatmulWay) -> Tensor<D> {
    let (ad, bd) = (a.dims(), b.dims());
    let (m, k, n) = (ad[D - 2], ad[D - 1], bd[D - 1]);
    let s: usize = ad[..D - 2].iter().product();
    let sb: usize = bd[..D - 2].iter().product();
    let mut out = ad;
    out[D - 1] = n;
    let how = match how {
        MatmulWay::Cublas if sb != s && sb != 1 => MatmulWay::Burn,
        MatmulWay::Cublas if cublas_runs_on(&a.device()) => {
            // [S, M, K] · [S or 1, K, N] (for D = 3 the reshapes change nothing: a transposed view stays one,
            // and cuBLAS reads it as it lies)
            let (a3, b3): (Tensor<3>, Tensor<3>) = (a.reshape([s, m, k]), b.reshape([sb, k, n]));
            return cublas_matmul(a3, b3, p).reshape(out);
        }
        MatmulWay::Cublas => MatmulWay::Pieces,
        other => other,
    };
    if how == MatmulWay::Burn || s * m <= MAX_MATMUL_ROWS || (sb != s && sb != 1) {
        return plain_matmul(a, b, p);
    }
    let (a3, b3): (Tensor<3>, Tensor<3>) = (a.reshape([s, m, k]), b.reshape([sb, k, n]));
    // b's slots s0.. s0 + c (all of them where b is one slot for every slot of a)
    let b_slots = |s0: usize, c: usize| if sb == 1 { b3.clone() } else { b3.clone().narrow(0, s0, c) };
    let pieces: Vec<Tensor<3>> = if m >= MAX_MATMUL_ROWS {
        // rows of one slot at a time
        (0..s)
            .map(|i| {
                let (ai, bi) = (a3.clone().narrow(0, i, 1), b_slots(i, 1));
                let rows: Vec<Tensor<3>> = (0..m)
                    .step_by(MAX_MATMUL_ROWS)
                    .map(|r0| plain_matmul(ai.clone().narrow(1, r0, MAX_MATMUL_ROWS.min(m - r0)), bi.clone(), p))
                    .collect();
                Tensor::cat(rows, 1)
            })
            .collect()
    } else {
        let per = MAX_MATMUL_ROWS / m;
        (0..s)
            .step_by(per)
            .map(|s0| {
                let c = per.min(s - s0);
                plain_matmul(a3.clone().narrow(0, s0, c), b_slots(s0, c), p)
            })
            .collect()
    };
    Tensor::cat(pieces, 0).reshape(out)
}

/// Whether [`MatmulWay::Cublas`] runs on `device` (burn's CUDA device, in a build with `cuda`).
pub fn cublas_runs_on(device: &Device) -> bool {
    #[cfg(feature = "cuda")]
    {
        qpa_kernels::cublas::runs_on(device)
    }
    #[cfg(not(feature = "cuda"))]
    {
        let _ = device;
        false
    }
}

/// Whether cuBLAS loads in this process (after its libraries were loaded by full path: see
/// [`crate::cuda_install::locate_cublas`]); `Err` says what is missing.
pub fn cublas_loads() -> std::result::Result<(), String> {
    #[cfg(feature = "cuda")]
    {
        qpa_kernels::cublas::library_loads()
    }
    #[cfg(not(feature = "cuda"))]
    Err("this build has no cuda backend: rebuild with `--features cuda`".into())
}

/// `a · b` through cuBLAS on a CUDA device: `[S, M, K] · [S or 1, K, N]`, operands rounded to `p`, the
/// result f32.
#[cfg(feature = "cuda")]
fn cublas_matmul(a: Tensor<3>, b: Tensor<3>, p: MatmulPrecision) -> Tensor<3> {
    match p.dtype() {
        None => qpa_kernels::cublas::matmul(a, b, p == MatmulPrecision::Tf32),
        Some(dt) => qpa_kernels::cublas::matmul(a.cast(dt), b.cast(dt), false),
    }
}

#[cfg(not(feature = "cuda"))]
fn cublas_matmul(_: Tensor<3>, _: Tensor<3>, _: MatmulPrecision) -> Tensor<3> {
    unreachable!("cublas_runs_on is false in a build without cuda")
}

/// How a hidden ReLU layer's bias and activation run (`QPA_FUSED_RELU`, read once): on burn's CUDA device in
/// a build with `cuda`, each layer in the product's epilogue (`lt`, the default: one cuBLASLt call for the
/// layer) or as one kernel after the product (`kernel`), both with one kernel for the backward
/// (`qpa_kernels::relu`); the whole MLP as one op whose backward folds each hidden layer's ReLU and bias
/// gradients into the product above it (`mlp`, for two or three hidden layers: `qpa_kernels::cublas::mlp`;
/// other depths go as `lt`); `0`, and every other device, burn's ops. All give the same values and gradients
/// up to the products' own rounding (and `mlp` passes the gradient at a pre-activation of exactly 0).
///
/// `mlp` is not the default because it is slower on Hopper: an H200's cuBLASLt runs the mask-writing and
/// mask-reading epilogues as separate passes after the GEMM (`cublasLt::epilogue::impl::globalKernel`, 1.54 ms
/// of an update's 5.96 ms of device time against 4.96 ms with `lt`:
/// `bench/results/2026-12-25-h200-act-graph-and-relu-mask-probe.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FusedRelu {
    Off,
    Kernel,
    Epilogue,
    Mlp,
}

/// The process's [`FusedRelu`] from `QPA_FUSED_RELU` (`lt`, `mlp`, `kernel`, `0`; unset: `lt`); another value
/// panics, naming it.
pub fn fused_relu() -> FusedRelu {
    static WAY: std::sync::OnceLock<FusedRelu> = std::sync::OnceLock::new();
    *WAY.get_or_init(|| match std::env::var("QPA_FUSED_RELU").as_deref() {
        Err(_) | Ok("lt") => FusedRelu::Epilogue,
        Ok("mlp") => FusedRelu::Mlp,
        Ok("kernel") => FusedRelu::Kernel,
        Ok("0") => FusedRelu::Off,
        Ok(other) => panic!("QPA_FUSED_RELU={other:?}: expected lt, mlp, kernel or 0"),
    })
}

/// The [`FusedRelu`] a hidden ReLU layer on `device` takes: [`fused_relu`] where cuBLAS runs the products
/// ([`MatmulWay::Cublas`] on burn's CUDA device), else [`FusedRelu::Off`].
pub fn fused_relu_on(device: &Device) -> FusedRelu {
    if cublas_products_on(device) { fused_relu() } else { FusedRelu::Off }
}

/// Whether the process's products run through cuBLAS on `device` ([`MatmulWay::Cublas`] where it runs).
pub fn cublas_products_on(device: &Device) -> bool {
    matmul_way() == MatmulWay::Cublas && cublas_runs_on(device)
}

/// `max(x · w + b, 0)` at the process's matmul precision as `how` says (not [`FusedRelu::Off`]).
#[cfg(feature = "cuda")]
fn fused_layer(x: Tensor<3>, w: Tensor<3>, b: Tensor<3>, how: FusedRelu) -> Tensor<3> {
    match how {
        FusedRelu::Kernel => qpa_kernels::relu::bias_relu(matmul(x, w), b),
        _ => {
            let p = matmul_precision();
            match p.dtype() {
                None => qpa_kernels::cublas::linear_relu(x, w, b, p == MatmulPrecision::Tf32),
                Some(dt) => qpa_kernels::cublas::linear_relu(x.cast(dt), w.cast(dt), b, false),
            }
        }
    }
}

#[cfg(not(feature = "cuda"))]
fn fused_layer(_: Tensor<3>, _: Tensor<3>, _: Tensor<3>, _: FusedRelu) -> Tensor<3> {
    unreachable!("fused_relu_on is Off in a build without cuda")
}

/// The whole ReLU MLP `x` through `layers` as one op at the process's matmul precision
/// ([`FusedRelu::Mlp`]), or `None` for a depth it is not written for.
#[cfg(feature = "cuda")]
fn fused_mlp(x: Tensor<3>, layers: &[BatchedLinear]) -> Option<Tensor<3>> {
    let params: Vec<_> = layers.iter().map(|l| (l.weight.val(), l.bias.val())).collect();
    let p = matmul_precision();
    qpa_kernels::cublas::mlp::relu_mlp(x, &params, p.dtype(), p == MatmulPrecision::Tf32)
}

#[cfg(not(feature = "cuda"))]
fn fused_mlp(_: Tensor<3>, _: &[BatchedLinear]) -> Option<Tensor<3>> {
    unreachable!("fused_relu_on is Off in a build without cuda")
}

/// Whether a LeakyReLU MLP's hidden layers (the reward model's) add their bias and apply the activation in one
/// kernel after the product (`qpa_kernels::relu::bias_leaky_relu`, its backward one more kernel) instead of
/// burn's broadcast add, comparison and masked select: with `QPA_FUSED_LEAKY=1` (read once) on burn's CUDA
/// device where cuBLAS runs the products ([`fused_relu_on`] is not [`FusedRelu::Off`]).
pub fn fused_leaky_on(device: &Device) -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| match std::env::var("QPA_FUSED_LEAKY").as_deref() {
        Err(_) | Ok("0") => false,
        Ok("1") => true,
        Ok(other) => panic!("QPA_FUSED_LEAKY={other:?}: expected 1 or 0"),
    }) && fused_relu_on(device) != FusedRelu::Off
}

/// `leaky_relu(x · w + b, 0.01)` with the bias and activation in one kernel ([`fused_leaky_on`]).
#[cfg(feature = "cuda")]
fn leaky_layer(x: Tensor<3>, w: Tensor<3>, b: Tensor<3>) -> Tensor<3> {
    qpa_kernels::relu::bias_leaky_relu(matmul(x, w), b, LEAKY_SLOPE as f32)
}

#[cfg(not(feature = "cuda"))]
fn leaky_layer(_: Tensor<3>, _: Tensor<3>, _: Tensor<3>) -> Tensor<3> {
    unreachable!("fused_relu_on is Off in a build without cuda")
}

/// LeakyReLU's slope below 0 (PyTorch's default, B-Pref's reward model).
const LEAKY_SLOPE: f64 = 0.01;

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
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let fused = fused_relu_on(&x.device());
        self.forward_as(x, fused)
    }

    /// [`BatchedMlp::forward`] with its hidden ReLU layers as `fused` says where the device runs that way
    /// ([`fused_relu_on`] is not [`FusedRelu::Off`]), else burn's ops.
    pub fn forward_as(&self, mut x: Tensor<3>, fused: FusedRelu) -> Tensor<3> {
        let last = self.layers.len() - 1;
        let leaky_kernel = self.leaky && fused_leaky_on(&x.device());
        let on = fused_relu_on(&x.device()) != FusedRelu::Off;
        let mut fused = if self.tanh || self.leaky || !on { FusedRelu::Off } else { fused };
        if fused == FusedRelu::Mlp {
            if let Some(y) = fused_mlp(x.clone(), &self.layers) {
                return y;
            }
            fused = FusedRelu::Epilogue;
        }
        for (i, layer) in self.layers.iter().enumerate() {
            x = if i < last && leaky_kernel {
                leaky_layer(x, layer.weight.val(), layer.bias.val())
            } else if i < last && fused != FusedRelu::Off {
                fused_layer(x, layer.weight.val(), layer.bias.val(), fused)
            } else if i < last {
                self.activation(layer.forward(x))
            } else {
                layer.forward(x)
            };
        }
        x
    }

    /// The hidden layers' activation.
    pub fn activation(&self, x: Tensor<3>) -> Tensor<3> {
        if self.tanh {
            x.tanh()
        } else if self.leaky {
            leaky_relu(x, LEAKY_SLOPE)
        } else {
            relu(x)
        }
    }

    pub fn runs(&self) -> usize {
        self.layers[0].weight.val().dims()[0]
    }
}
/// A [`BatchedMlp`]'s parameters copied to the host, for forward passes too small to be worth the device:
/// the reward model's r̂ of one step's transitions is a few rows a slot, where the device spends its time
/// on launches and the read-back (~2 ms a step for 15 runs on an H100) and the host needs ~0.1 ms.
#[derive(Debug, Clone)]
pub struct HostMlp {
    /// Per layer: `(in, out, weight [R, in, out], bias [R, out])`.
    layers: Vec<(usize, usize, Vec<f32>, Vec<f32>)>,
    slots: usize,
    leaky: bool,
    tanh: bool,
}

impl HostMlp {
    /// The parameters of `mlp` read back from its device.
    pub fn of(mlp: &BatchedMlp) -> Self {
        let layers = mlp
            .layers
            .iter()
            .map(|l| {
                let [_, i, o] = l.weight.val().dims();
                (i, o, to_vec(l.weight.val()), to_vec(l.bias.val()))
            })
            .collect();
        HostMlp { layers, slots: mlp.runs(), leaky: mlp.leaky, tanh: mlp.tanh }
    }

    /// `rows` `[n, in]` through slot `s`, as [`BatchedMlp::forward`] computes it (no activation after the
    /// last layer): `[n, out]`.
    pub fn forward_slot(&self, s: usize, rows: &[f32]) -> Vec<f32> {
        assert!(s < self.slots, "slot {s} of a network of {} slots", self.slots);
        let fan_in = self.layers[0].0;
        assert_eq!(rows.len() % fan_in, 0, "rows of {} values where each has {fan_in}", rows.len());
        let last = self.layers.len() - 1;
        let mut out = Vec::new();
        for row in rows.chunks(fan_in) {
            let mut x = row.to_vec();
            for (k, (i, o, w, b)) in self.layers.iter().enumerate() {
                let (w, mut y) = (&w[s * i * o..(s + 1) * i * o], b[s * o..(s + 1) * o].to_vec());
                for (xi, w_row) in x.iter().zip(w.chunks(*o)) {
                    for (yj, wij) in y.iter_mut().zip(w_row) {
                        *yj += xi * wij;
                    }
                }
                if k < last {
                    for v in &mut y {
                        *v = if self.tanh {
                            v.tanh()
                        } else if self.leaky {
                            if *v >= 0.0 { *v } else { 0.01 * *v }
                        } else if *v < 0.0 {
                            0.0
                        } else {
                            *v // (a NaN stays one, as on the device)
                        };
                    }
                }
                x = y;
            }
            out.extend(x);
        }
        out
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
        // (the pitch is for cuBLAS's kernels; elsewhere it would only add a copy)
        let x = if cublas_products_on(&x.device()) { twice_pitched(x) } else { twice(x) };
        let q = self.twin.forward(x).reshape([r, 2, b, 1]);
        (q.clone().narrow(1, 0, 1).reshape([r, b, 1]), q.narrow(1, 1, 1).reshape([r, b, 1]))
    }
}

/// `[R, B, D] -> [2R, B, D]`, each run's rows twice in a row (the input of both of its twin slots).
pub fn twice(x: Tensor<3>) -> Tensor<3> {
    let [r, b, d] = x.dims();
    x.unsqueeze_dim::<4>(1).expand([r, 2, b, d]).reshape([2 * r, b, d])
}

/// [`twice`], its rows laid out `D` rounded up to a multiple of 4 floats apart (16 bytes) and the view of
/// their first `D` columns given: the same values, but a product reads rows of an aligned pitch. The twin
/// critics' input is obs + action, 30 floats for the walker, and on an H100 cuBLAS ran the first layer's
/// products on rows 120 bytes apart with `cutlass_80 … align1` kernels, 0.36 ms of the update's 4.6
/// (`bench/results/2026-12-25-h100-iteration-env-overlap-and-reward-rows.md`).
pub fn twice_pitched(x: Tensor<3>) -> Tensor<3> {
    let [r, b, d] = x.dims();
    let pad = d.next_multiple_of(4) - d;
    if pad == 0 {
        return twice(x);
    }
    let zeros = Tensor::zeros([r, b, pad], &x.device());
    twice(Tensor::cat(vec![x, zeros], 2)).narrow(2, 0, d)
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
    fn the_twin_input_on_an_aligned_pitch_gives_the_same_values_and_gradients() {
        // 5 columns laid out 8 apart: the view's values, and the gradient back through it, are those of the
        // rows as they are
        let d = Device::flex().autodiff();
        let hx: Vec<f32> = (0..3 * 4 * 5).map(|i| (i as f32 * 0.37).cos()).collect();
        let hw: Vec<f32> = (0..6 * 5 * 2).map(|i| (i as f32 * 0.23).sin()).collect();
        let run = |f: fn(Tensor<3>) -> Tensor<3>| {
            let x: Tensor<3> = tensor3(hx.clone(), [3, 4, 5], &d).require_grad();
            let y = f(x.clone());
            let out = matmul(y.clone(), tensor3(hw.clone(), [6, 5, 2], &d));
            let grads = (out.clone() * out.clone()).sum().backward();
            (to_vec(y), to_vec(out), to_vec(x.grad(&grads).expect("x's gradient")))
        };
        let (pitched, plain) = (run(twice_pitched), run(twice));
        assert_eq!(pitched, plain);
        assert!(pitched.2.iter().any(|g| *g != 0.0));
    }

    #[test]
    fn a_product_in_pieces_gives_burns_product_and_gradients() {
        let d = Device::flex().autodiff();
        // many slots of few rows (groups of slots), and one slot of many rows (pieces of rows), one column
        // and several, and a weight broadcast over the slots
        for (sl, m, k, n, sb) in [(9, 7_282, 3, 1, 9), (2, 40_000, 2, 3, 2), (5, 20_000, 2, 2, 1)] {
            let ha: Vec<f32> = (0..sl * m * k).map(|i| (i as f32 * 0.53).cos()).collect();
            let hb: Vec<f32> = (0..sb * k * n).map(|i| (i as f32 * 0.29).sin()).collect();
            let hc: Vec<f32> = (0..sl * m * n).map(|i| 1.0 + (i as f32 * 0.71).sin()).collect();
            let run = |how: MatmulWay| {
                let a: Tensor<3> = tensor3(ha.clone(), [sl, m, k], &d).require_grad();
                let b: Tensor<3> = tensor3(hb.clone(), [sb, k, n], &d).require_grad();
                let y = matmul_as(a.clone(), b.clone(), MatmulPrecision::F32, how);
                assert_eq!(y.dims(), [sl, m, n]);
                let g = (y.clone() * tensor3(hc.clone(), [sl, m, n], &d)).sum().backward();
                (to_vec(y), to_vec(a.grad(&g).expect("∂a")), to_vec(b.grad(&g).expect("∂b")))
            };
            let (want, got) = (run(MatmulWay::Burn), run(MatmulWay::Pieces));
            let close = |x: &[f32], y: &[f32], what: &str| {
                let scale = y.iter().fold(0f32, |a, v| a.max(v.abs()));
                let err = x.iter().zip(y).fold(0f32, |a, (p, q)| a.max((p - q).abs()));
                assert!(x.len() == y.len() && err <= 1e-5 * scale, "{sl}x{m}x{k}x{n} {what}: {err} of {scale}");
            };
            close(&got.0, &want.0, "y");
            close(&got.1, &want.1, "∂a");
            close(&got.2, &want.2, "∂b");
        }
        assert_eq!("pieces".parse::<MatmulWay>(), Ok(MatmulWay::Pieces));
        assert_eq!("cublas".parse::<MatmulWay>(), Ok(MatmulWay::Cublas));
        let bad = "piece".parse::<MatmulWay>().unwrap_err();
        assert!(bad.contains("QPA_MATMUL=\"piece\"") && bad.contains("pieces or cublas"), "{bad}");
    }

    #[test]
    fn cublas_off_a_cuda_device_is_the_product_in_pieces() {
        // (a product over more than MAX_MATMUL_ROWS rows, so the pieces are there to be taken)
        let d = Device::flex().autodiff();
        assert!(!cublas_runs_on(&d));
        let (sl, m, k, n) = (2, 20_000, 3, 2);
        let a: Tensor<3> = tensor3((0..sl * m * k).map(|i| (i as f32 * 0.53).cos()).collect(), [sl, m, k], &d).require_grad();
        let b: Tensor<3> = tensor3((0..sl * k * n).map(|i| (i as f32 * 0.29).sin()).collect(), [sl, k, n], &d).require_grad();
        let run = |how: MatmulWay| {
            let y = matmul_as(a.clone(), b.clone(), MatmulPrecision::F32, how);
            let g = y.clone().sum().backward();
            (to_vec(y), to_vec(a.grad(&g).expect("∂a")), to_vec(b.grad(&g).expect("∂b")))
        };
        assert_eq!(run(MatmulWay::Cublas), run(MatmulWay::Pieces));
    }

    #[test]
    fn tf32_is_f32_off_cublas_and_every_precision_parses_back_from_its_name() {
        for p in [MatmulPrecision::F32, MatmulPrecision::Tf32, MatmulPrecision::Bf16, MatmulPrecision::F16] {
            assert_eq!(MatmulPrecision::parse(p.name()), Some(p));
            let _scope = PrecisionScope::enter(p);
            assert_eq!(matmul_precision(), p, "a scope keeps {}", p.name());
        }
        assert_eq!(MatmulPrecision::parse("fp32"), None);
        let d = Device::flex().autodiff();
        let a: Tensor<3> = tensor3((0..24).map(|i| 1.0 + i as f32 / 7.0).collect(), [2, 3, 4], &d);
        let b: Tensor<3> = tensor3((0..16).map(|i| (i as f32 * 0.37).sin()).collect(), [2, 4, 2], &d);
        let f32_product = to_vec(matmul_at(a.clone(), b.clone(), MatmulPrecision::F32));
        assert_eq!(to_vec(matmul_at(a, b, MatmulPrecision::Tf32)), f32_product);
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
                .flat_map(|r| {
                    (0..3).flat_map(move |_| (0..4).map(move |k| (0..2).map(|j| ((r * 8 + k * 2 + j) as f32 * 0.37).sin()).sum::<f32>()))
                })
                .collect();
            for (x, y) in ga.iter().zip(&want) {
                assert!((x - y).abs() < 2e-2, "{}: grad {x} vs {y}", p.name());
            }
        }
    }
}
