//! A whole ReLU MLP, `x → max(x·w₀ + b₀, 0) → … → h·w_L + b_L`, as one differentiable op on burn's CUDA
//! device, so that its backward can fold each hidden layer's ReLU gradient and bias gradient into the
//! product that computes the gradient reaching it.
//!
//! Layer by layer ([`super::linear_relu`]) a hidden layer's backward is a kernel for `∂L/∂z = [h > 0] ⊙ ∂L/∂h`
//! (reading `h` and `∂L/∂h`, writing `∂L/∂z`: three passes over a `[2R, 1024, 1024]` activation), a row sum
//! for its bias and the two products. Here each hidden layer's forward also writes a bitmask of where its
//! ReLU passed (cuBLASLt's `RELU_AUX_BIAS` epilogue, one bit an element), and the product that brings the
//! gradient down from the layer above, `∂L/∂h · w'ᵀ`, applies that mask and sums the rows for the bias in
//! its epilogue (`DRELU_BGRAD`): `∂L/∂h` is never written. cuBLASLt needs the product's inner dimension above
//! one there, so a hidden layer under a one-output layer (a critic's last hidden layer) keeps the kernel.
//!
//! One op over all layers keeps autodiff's meaning exact: its parents are the input and every weight and
//! bias, and its backward registers the true gradient of each. It is written for two and three hidden layers
//! (SAC's networks on DMC and MetaWorld); [`relu_mlp`] says `None` for other depths and the caller goes layer
//! by layer. The one difference from the layer-by-layer gradient is at a pre-activation of exactly 0, where
//! the mask passes the gradient and `relu_backward` gives 0 (`kernels/CUBLASLT_RELU_MASK.md`).
//!
//! It is not the default way (`QPA_FUSED_RELU=mlp` turns it on): an H200's cuBLASLt runs both mask epilogues
//! as separate passes after the GEMM, which cost more than the ReLU-gradient kernel and row sums they
//! replace (the paper-size SAC update at R = 15: 5.96 ms of device time against 4.96 ms layer by layer,
//! `bench/results/2026-12-25-h200-act-graph-and-relu-mask-probe.md`). Its output and gradients match burn's
//! ops on the card (`bash bench/gpu_call.sh mlp`).

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::fusion::custom::TensorSpec;
use burn::backend::ops::FloatTensorOps;
use burn::backend::{Backend, Dispatch, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::tensor::{DType, FloatDType, Shape, Tensor};
use burn_cubecl::CubeBackend;
use burn_cubecl::ops::numeric::empty_device_contiguous_dtype;
use burn_cubecl::tensor::CubeTensor;

use super::lt::{self, Epilogue, Extras};
use super::{CublasOps, CudaServer, cast_like, dims, gemm_call, grad_a, grad_b, operand};
use crate::relu::ReluGradOps;

/// The MLP `x` `[S, M, K]` through `layers` (`(w [S, in, out], b [S, 1, out])`, f32), ReLU after every
/// layer but the last, as one op where the depth is two or three hidden layers (`None` otherwise). The
/// products' operands are rounded to `half` (bf16 or f16) where given, else f32 (at TF32 where `tf32`); the
/// result and every gradient are f32.
///
/// # Panics
/// Where the shapes do not chain, or a bias is not `[S, 1, out]`.
pub fn relu_mlp(x: Tensor<3>, layers: &[(Tensor<3>, Tensor<3>)], half: Option<FloatDType>, tf32: bool) -> Option<Tensor<3>> {
    let mut width = x.dims();
    for (w, b) in layers {
        let ([s, i, o], [sb, one, ob]) = (w.dims(), b.dims());
        assert!(
            s == width[0] && i == width[2] && sb == s && one == 1 && ob == o,
            "relu_mlp: a layer {:?} + {:?} after {width:?}",
            w.dims(),
            b.dims()
        );
        width = [s, width[1], o];
    }
    let code = match half {
        None => 0,
        Some(FloatDType::BF16) => 1,
        Some(FloatDType::F16) => 2,
        Some(other) => panic!("relu_mlp: operands of {other:?} (bf16, f16 or f32)"),
    };
    let p = |i: usize| {
        let (w, b) = &layers[i];
        (w.clone().into_dispatch(), b.clone().into_dispatch())
    };
    let x = x.into_dispatch();
    let out = match layers.len() {
        3 => {
            let ((w0, b0), (w1, b1), (w2, b2)) = (p(0), p(1), p(2));
            <Dispatch as MlpOps>::relu_mlp3(x, w0, b0, w1, b1, w2, b2, code, tf32)
        }
        4 => {
            let ((w0, b0), (w1, b1), (w2, b2), (w3, b3)) = (p(0), p(1), p(2), p(3));
            <Dispatch as MlpOps>::relu_mlp4(x, w0, b0, w1, b1, w2, b2, w3, b3, code, tf32)
        }
        _ => return None,
    };
    Some(Tensor::from_dispatch(out))
}

/// `[S, M, out]` of an MLP on `x` `[S, M, in]` whose last weight is `last` `[S, in', out]`.
fn mlp_shape(x: &Shape, last: &Shape) -> Shape {
    let ([s, m, _], [_, _, o]) = (x.dims::<3>(), last.dims::<3>());
    Shape::new([s, m, o])
}

/// The mask a hidden layer of `out` outputs writes for `x` `[S, M, in]`: `[S, M, ld / 32]` f32 words of bits
/// (cuBLAS's `D` is `out × M` a slot, `ld` its leading dimension in bits).
fn mask_shape(x: &Shape, out: usize) -> Shape {
    let [s, m, _] = x.dims::<3>();
    Shape::new([s, m, lt::mask_ld(out) / 32])
}

#[backend_extension(Cube, Fusion, Autodiff)]
pub trait MlpOps: Backend {
    /// Two hidden layers, as [`relu_mlp`] says (`half`: 0 f32, 1 bf16, 2 f16).
    #[fusion(dtype = DType::F32, shape = mlp_shape(x, w2))]
    #[allow(clippy::too_many_arguments)]
    fn relu_mlp3(
        x: FloatTensor<Self>,
        w0: FloatTensor<Self>,
        b0: FloatTensor<Self>,
        w1: FloatTensor<Self>,
        b1: FloatTensor<Self>,
        w2: FloatTensor<Self>,
        b2: FloatTensor<Self>,
        half: u8,
        tf32: bool,
    ) -> FloatTensor<Self>;

    /// Three hidden layers, as [`relu_mlp`] says.
    #[fusion(dtype = DType::F32, shape = mlp_shape(x, w3))]
    #[allow(clippy::too_many_arguments)]
    fn relu_mlp4(
        x: FloatTensor<Self>,
        w0: FloatTensor<Self>,
        b0: FloatTensor<Self>,
        w1: FloatTensor<Self>,
        b1: FloatTensor<Self>,
        w2: FloatTensor<Self>,
        b2: FloatTensor<Self>,
        w3: FloatTensor<Self>,
        b3: FloatTensor<Self>,
        half: u8,
        tf32: bool,
    ) -> FloatTensor<Self>;
}

/// The single products [`MlpOps`]' backward is made of (not differentiable themselves).
#[backend_extension(Cube, Fusion)]
pub trait MaskOps: Backend {
    /// `(max(x · w + b, 0), mask)`: `x` `[S, M, K]` and `w` `[S, K, N]` of one dtype, `b` `[S, 1, N]` f32; the
    /// f32 result and the mask of where `x · w + b >= 0` (see [`lt`]).
    #[fusion(meta = |x, w, b, tf32| {
        let _ = (b, tf32);
        let n = w.shape.dims::<3>()[2];
        (TensorSpec::new(super::gemm_shape(&x.shape, &w.shape, false, false), DType::F32), TensorSpec::new(mask_shape(&x.shape, n), DType::F32))
    })]
    fn cublas_linear_relu_mask(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        tf32: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// `x · w + b`, the bias in the product's epilogue; shapes and dtypes as
    /// [`MaskOps::cublas_linear_relu_mask`].
    #[fusion(dtype = DType::F32, shape = super::gemm_shape(x, w, false, false))]
    fn cublas_linear_bias(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>, tf32: bool) -> FloatTensor<Self>;

    /// `(mask ⊙ (g · wᵀ), its sum over the rows)`: `g` `[S, M, N]` and `w` `[S, K, N]` of one dtype, `mask`
    /// the one [`MaskOps::cublas_linear_relu_mask`] wrote for a `[S, M, K]` result; f32 `[S, M, K]` and
    /// `[S, 1, K]`.
    #[fusion(meta = |g, w, mask, tf32| {
        let _ = (mask, tf32);
        let ([s, m, _], k) = (g.shape.dims::<3>(), w.shape.dims::<3>()[1]);
        (TensorSpec::new(Shape::new([s, m, k]), DType::F32), TensorSpec::new(Shape::new([s, 1, k]), DType::F32))
    })]
    fn cublas_drelu_bgrad(
        g: FloatTensor<Self>,
        w: FloatTensor<Self>,
        mask: FloatTensor<Self>,
        tf32: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// `t` as a product's operand: rounded to the half type `half` names (1 bf16, 2 f16), else as it is.
fn to_operand<B: Backend>(t: FloatTensor<B>, half: u8) -> FloatTensor<B> {
    let dt = match half {
        1 => FloatDType::BF16,
        2 => FloatDType::F16,
        _ => return t,
    };
    if t.dtype() == DType::from(dt) { t } else { B::float_cast(t, dt) }
}

/// The forward alone (no gradient taken): `params` the weights and biases in order.
fn forward<B: MaskOps + CublasOps>(x: FloatTensor<B>, params: Vec<FloatTensor<B>>, half: u8, tf32: bool) -> FloatTensor<B> {
    let layers = params.len() / 2;
    let mut params = params.into_iter();
    let mut h = to_operand::<B>(x, half);
    for i in 0..layers {
        let (w, b) = (to_operand::<B>(params.next().expect("a weight"), half), params.next().expect("a bias"));
        if i + 1 == layers {
            return B::cublas_linear_bias(h, w, b, tf32);
        }
        h = to_operand::<B>(B::cublas_linear_relu(h, w, b, tf32), half);
    }
    unreachable!("an MLP has a layer")
}

/// What the backward reads, kept by the forward.
#[derive(Debug, Clone)]
struct Saved<B: Backend> {
    /// The input as the first product read it, where the first weight takes a gradient.
    x: Option<FloatTensor<B>>,
    /// Each layer's weight as its product read it.
    weights: Vec<FloatTensor<B>>,
    /// Each hidden layer's output as the next product read it (that layer's weight gradient reads it).
    hidden: Vec<FloatTensor<B>>,
    /// Each hidden layer's ReLU mask, where the layer above has more than one output; else its f32 output,
    /// for the ReLU gradient's kernel.
    relu: Vec<Relu<B>>,
    tf32: bool,
}

#[derive(Debug, Clone)]
enum Relu<B: Backend> {
    Mask(FloatTensor<B>),
    Output(FloatTensor<B>),
}

/// The forward keeping what the backward of the parents that take a gradient (`tracked`, one flag for the
/// input and each weight and bias) reads.
fn forward_saving<B: MaskOps + CublasOps>(
    x: FloatTensor<B>,
    params: Vec<FloatTensor<B>>,
    tracked: &[bool],
    half: u8,
    tf32: bool,
) -> (FloatTensor<B>, Saved<B>) {
    let layers = params.len() / 2;
    let outs: Vec<usize> = (0..layers).map(|i| dims::<B>(&params[2 * i])[2]).collect();
    let mut params = params.into_iter();
    let mut h = to_operand::<B>(x, half);
    let mut saved = Saved { x: tracked[1].then(|| h.clone()), weights: Vec::new(), hidden: Vec::new(), relu: Vec::new(), tf32 };
    for i in 0..layers {
        let (w, b) = (to_operand::<B>(params.next().expect("a weight"), half), params.next().expect("a bias"));
        saved.weights.push(w.clone());
        if i + 1 == layers {
            return (B::cublas_linear_bias(h, w, b, tf32), saved);
        }
        let y = if outs[i + 1] > 1 {
            let (y, mask) = B::cublas_linear_relu_mask(h, w, b, tf32);
            saved.relu.push(Relu::Mask(mask));
            y
        } else {
            let y = B::cublas_linear_relu(h, w, b, tf32);
            saved.relu.push(Relu::Output(y.clone()));
            y
        };
        h = to_operand::<B>(y, half);
        saved.hidden.push(h.clone());
    }
    unreachable!("an MLP has a layer")
}

#[derive(Debug)]
struct MlpBackward;

impl<B: MaskOps + CublasOps + ReluGradOps, const N: usize> Backward<B, N> for MlpBackward {
    type State = Saved<B>;

    /// From the output down: each layer's bias and weight gradients from `g`, the gradient at its
    /// pre-activation, then the gradient at the pre-activation below (the masked product, with that layer's
    /// bias gradient) while anything below takes a gradient.
    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let parents = ops.parents;
        let saved = ops.state;
        let tf32 = saved.tf32;
        let layers = (N - 1) / 2;
        let slots = dims::<B>(&saved.weights[0])[0];
        let mut g = grads.consume::<B>(&ops.node);
        // (the bias gradient of layer i where the product that computed `g` gave it)
        let mut bias_grad: Option<FloatTensor<B>> = None;
        for i in (0..layers).rev() {
            let (w_node, b_node) = (parents[1 + 2 * i].clone(), parents[2 + 2 * i].clone());
            let db = bias_grad.take();
            if let Some(node) = b_node {
                grads.register::<B>(node.id, db.unwrap_or_else(|| B::float_sum_dim(g.clone(), 1)));
            }
            let w = saved.weights[i].clone();
            if i == 0 {
                if let Some(node) = parents[0].clone() {
                    grads.register::<B>(node.id, grad_a::<B>(g.clone(), w, [false, false], slots, tf32));
                }
                // (the first weight's gradient last: a stable update's fence is this gradient, which must come
                // after every other read of the layer)
                if let Some(node) = w_node {
                    let x = saved.x.clone().expect("x is kept where the first weight takes a gradient");
                    grads.register::<B>(node.id, grad_b::<B>(g, x, [false, false], slots, tf32));
                }
                break;
            }
            // the gradient at layer i - 1's pre-activation, where anything at or below that layer takes one
            let below = parents[..1 + 2 * i].iter().any(Option::is_some);
            let next = below.then(|| match &saved.relu[i - 1] {
                Relu::Mask(mask) => {
                    let (dz, db) = B::cublas_drelu_bgrad(cast_like::<B>(g.clone(), &w), w.clone(), mask.clone(), tf32);
                    (dz, Some(db))
                }
                Relu::Output(h) => {
                    let dh = grad_a::<B>(g.clone(), w.clone(), [false, false], slots, tf32);
                    (B::relu_grad(h.clone(), dh), None)
                }
            });
            if let Some(node) = w_node {
                grads.register::<B>(node.id, grad_b::<B>(g.clone(), saved.hidden[i - 1].clone(), [false, false], slots, tf32));
            }
            match next {
                Some((dz, db)) => (g, bias_grad) = (dz, db),
                None => break,
            }
        }
    }
}

/// The op on autodiff tensors: `inputs` the input and each weight and bias; `untracked` the inner backend's
/// op of this depth, for when nothing takes a gradient.
fn autodiff_mlp<B: MaskOps + CublasOps + ReluGradOps, C: CheckpointStrategy, const N: usize>(
    inputs: [FloatTensor<Autodiff<B, C>>; N],
    half: u8,
    tf32: bool,
    untracked: impl FnOnce([FloatTensor<B>; N]) -> FloatTensor<B>,
) -> FloatTensor<Autodiff<B, C>> {
    let tracked: Vec<bool> = inputs.iter().map(|t| t.is_tracked()).collect();
    let nodes = inputs.each_ref().map(|t| t.node());
    match MlpBackward.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let mut prims: Vec<FloatTensor<B>> = inputs.into_iter().map(|t| t.into_primitive()).collect();
            let x = prims.remove(0);
            let (out, saved) = forward_saving::<B>(x, prims, &tracked, half, tf32);
            prep.finish(saved, out)
        }
        OpsKind::UnTracked(prep) => prep.finish(untracked(inputs.map(|t| t.into_primitive()))),
    }
}

impl<B: MlpOps + MaskOps + CublasOps + ReluGradOps, C: CheckpointStrategy> MlpOps for Autodiff<B, C> {
    fn relu_mlp3(
        x: FloatTensor<Self>,
        w0: FloatTensor<Self>,
        b0: FloatTensor<Self>,
        w1: FloatTensor<Self>,
        b1: FloatTensor<Self>,
        w2: FloatTensor<Self>,
        b2: FloatTensor<Self>,
        half: u8,
        tf32: bool,
    ) -> FloatTensor<Self> {
        autodiff_mlp::<B, C, 7>([x, w0, b0, w1, b1, w2, b2], half, tf32, |[x, w0, b0, w1, b1, w2, b2]| {
            B::relu_mlp3(x, w0, b0, w1, b1, w2, b2, half, tf32)
        })
    }

    fn relu_mlp4(
        x: FloatTensor<Self>,
        w0: FloatTensor<Self>,
        b0: FloatTensor<Self>,
        w1: FloatTensor<Self>,
        b1: FloatTensor<Self>,
        w2: FloatTensor<Self>,
        b2: FloatTensor<Self>,
        w3: FloatTensor<Self>,
        b3: FloatTensor<Self>,
        half: u8,
        tf32: bool,
    ) -> FloatTensor<Self> {
        autodiff_mlp::<B, C, 9>([x, w0, b0, w1, b1, w2, b2, w3, b3], half, tf32, |[x, w0, b0, w1, b1, w2, b2, w3, b3]| {
            B::relu_mlp4(x, w0, b0, w1, b1, w2, b2, w3, b3, half, tf32)
        })
    }
}

impl MlpOps for CubeBackend {
    fn relu_mlp3(
        x: CubeTensor,
        w0: CubeTensor,
        b0: CubeTensor,
        w1: CubeTensor,
        b1: CubeTensor,
        w2: CubeTensor,
        b2: CubeTensor,
        half: u8,
        tf32: bool,
    ) -> CubeTensor {
        forward::<CubeBackend>(x, vec![w0, b0, w1, b1, w2, b2], half, tf32)
    }

    fn relu_mlp4(
        x: CubeTensor,
        w0: CubeTensor,
        b0: CubeTensor,
        w1: CubeTensor,
        b1: CubeTensor,
        w2: CubeTensor,
        b2: CubeTensor,
        w3: CubeTensor,
        b3: CubeTensor,
        half: u8,
        tf32: bool,
    ) -> CubeTensor {
        forward::<CubeBackend>(x, vec![w0, b0, w1, b1, w2, b2, w3, b3], half, tf32)
    }
}

impl MaskOps for CubeBackend {
    fn cublas_linear_relu_mask(x: CubeTensor, w: CubeTensor, b: CubeTensor, tf32: bool) -> (CubeTensor, CubeTensor) {
        let (h, mask) = super::linear_epilogue(x, w, b, Epilogue::ReluAuxBias, tf32);
        (h, mask.expect("the mask's epilogue writes a mask"))
    }

    fn cublas_linear_bias(x: CubeTensor, w: CubeTensor, b: CubeTensor, tf32: bool) -> CubeTensor {
        super::linear_epilogue(x, w, b, Epilogue::Bias, tf32).0
    }

    fn cublas_drelu_bgrad(g: CubeTensor, w: CubeTensor, mask: CubeTensor, tf32: bool) -> (CubeTensor, CubeTensor) {
        assert_eq!(g.dtype, w.dtype, "drelu_bgrad: g and w of one dtype");
        assert!(matches!(g.device, cubecl::Device::Cuda(_)), "drelu_bgrad on a tensor off CUDA ({:?})", g.device);
        let dtype = g.dtype;
        let (g, lg) = operand(g);
        let (w, lw) = operand(w);
        let [s, m, k] = super::plan::output_dims([lg.slots, lg.rows, lg.cols], [lw.slots, lw.rows, lw.cols], false, true);
        let want = mask_shape(&Shape::new([s, m, 0]), k);
        assert!(
            mask.meta.shape() == &want && mask.is_contiguous(),
            "drelu_bgrad: a mask {:?} (contiguous: {}) for a [{s}, {m}, {k}] result, where its forward wrote {want:?}",
            mask.meta.shape(),
            mask.is_contiguous()
        );
        let client = g.client.clone();
        if s * m * k == 0 {
            let zeros = |d: [usize; 3]| CubeBackend::float_zeros(Shape::new(d), &g.device, FloatDType::F32);
            return (zeros([s, m, k]), zeros([s, 1, k]));
        }
        let dz = empty_device_contiguous_dtype(client.clone(), g.device.clone(), Shape::new([s, m, k]), DType::F32);
        let db = empty_device_contiguous_dtype(client.clone(), g.device.clone(), Shape::new([s, 1, k]), DType::F32);
        let call = gemm_call(&lg, &lw, &dz, false, true);
        let resource = |t: &CubeTensor| {
            client.get_resource::<CudaServer>(t.handle.clone()).unwrap_or_else(|e| panic!("drelu_bgrad: a buffer's address: {e}"))
        };
        let (rg, rw, rm, rz, rb) = (resource(&g), resource(&w), resource(&mask), resource(&dz), resource(&db));
        let stream = rz.resource().stream;
        let extras = Extras { bias: rb.resource().ptr, bias_stride: k, mask: rm.resource().ptr, mask_ld: lt::mask_ld(k) };
        // (the call's first operand is the product's right-hand side: see `plan`)
        lt::matmul(&call, rw.resource().ptr, rg.resource().ptr, rz.resource().ptr, Epilogue::DreluBgrad, &extras, dtype, tf32, stream)
            .unwrap_or_else(|e| panic!("drelu_bgrad {:?} x {:?}ᵀ: {e}", [lg.slots, lg.rows, lg.cols], [lw.slots, lw.rows, lw.cols]));
        drop((rg, rw, rm, rz, rb));
        (dz, db)
    }
}
