//! The networks' batched matmuls through cuBLAS (`cublasGemmStridedBatchedEx`) on burn's CUDA device, with
//! their backward, as a burn backend extension: `[S, M, K] · [S, K, N]` (either side may be one slot,
//! broadcast over the other's), f32, bf16 or f16 operands, f32 accumulation and an f32 result. Off a CUDA
//! device this module is never called (`qpa_learn::nets` falls back to burn's matmul); it does not fuse
//! with its neighbours, and it does not pick algorithms beyond cuBLAS's own heuristic.
//!
//! # How it reaches cuBLAS (burn 0.22.1, cubecl 0.11.3; file references are to the crates' sources)
//!
//! **The buffers and the stream.** A dispatch `Tensor` becomes a `DispatchTensor` (`Tensor::into_dispatch`,
//! burn-tensor `src/tensor/api/extension.rs`), which `#[backend_extension]` (burn-backend-extension
//! `src/lib.rs`, `src/extension.rs`) routes to an implementation on `CubeBackend` with `CubeTensor`s
//! (burn-cubecl `src/tensor/base.rs`: `client`, `handle`, `meta` with shape, strides and tiling, `dtype`).
//! `Client::get_resource::<S>(handle)` (cubecl-runtime `src/client.rs`) runs `S::get_resource` on the
//! device's server thread, blocking, with the caller's stream id; for CUDA `S` is
//! `<CudaRuntime as Runtime>::Server` (`CudaServer`, named through the `Runtime` trait: cubecl-cuda's
//! `compute` module is private) and the answer a `ManagedResource<GpuResource>` whose `ptr` is the raw
//! `CUdeviceptr`, the handle's offset included (cubecl-cuda `src/compute/storage/gpu.rs`, `get`), kept in
//! place while it is held (cubecl-runtime `src/storage/base.rs`). Strides are the tensor's (`meta`); a
//! tiled or irregular tensor is made contiguous first (`plan::Layout::of`). What published cubecl-cuda does
//! not give is the `CUstream` its kernels run on: `GpuResource` had no stream, and `CudaServer`'s streams
//! are private (`MultiStream`, `src/compute/server.rs`). The vendored copy adds it
//! (`crates/vendor/cubecl-cuda/PATCH.md`): `get_resource` fills `GpuResource::stream` with the stream of the
//! command it resolved, which `MultiStream::resolve` has already made wait for the buffer's writers on
//! other streams (cubecl-server `src/stream/event.rs`, `align_streams`). The GEMM is enqueued on that
//! stream right after the blocking call returns, so it runs after every kernel submitted before it (the
//! device thread's queue is first in, first out: cubecl-common `src/device/handle/channel.rs`) and before
//! every one submitted after.
//!
//! **Fusion.** With burn's `fusion` feature the dispatch backend `Cube` is `Fusion<CubeBackend>`
//! (burn-cubecl `src/lib.rs`); `Fusion` in `#[backend_extension(Cube, Fusion, Autodiff)]` generates the
//! lazy implementation: the op is registered in the fusion stream with its output's shape and dtype
//! (`#[fusion(dtype = .., shape = ..)]`) and runs when the stream executes, with its inputs materialised
//! (burn-fusion `src/custom.rs`); it is opaque, so the blocks before it run first. Fusion executes on its
//! own device thread (burn-fusion `src/client.rs`, `ServerHandle` over a `DeviceHandle`) under the
//! caller's stream id, so that is the thread the cuBLAS call is made from: it sets the stream's context
//! current there (`cuStreamGetCtx`, `cuCtxSetCurrent`) and keeps one cuBLAS handle per thread and context.
//!
//! **Autodiff.** `Autodiff` in the same attribute routes an autodiff tensor to a hand-written
//! `impl CublasOps for Autodiff<B, C>` (burn's book, "custom-cubecl-kernel", `backward.rs`; burn-autodiff
//! `src/ops/backward.rs`: `Backward`, `prepare` over the inputs' `NodeGuard`s, `OpsKind`), whose backward
//! is the same GEMM: `dA = dC · op(B)ᵀ`, `dB = op(A)ᵀ · dC` with the transpositions as flags rather than
//! copies, a broadcast operand's gradient summed over the slots (folded into one product where the
//! layout allows: `Σ_s A_sᵀ dC_s` is `[S·M, K]ᵀ · [S·M, N]`). The operands are kept in their own dtype
//! for the backward (bf16: half the memory of the f32 inputs) and `dC` is rounded to it.
//!
//! **cuBLAS.** cudarc 0.19.10's `cublas` feature, loaded at run time like the driver and NVRTC: it tries
//! `libcublas.so`, then `libcublas.so.13` and other names through the loader's path (cudarc `src/lib.rs`,
//! `get_lib_name_candidates`; `libcublas.so.13` needs `libcublasLt.so.13`). qpa's `cuda_install::locate_cublas`
//! finds both in one directory (the `nvidia/cu13/lib` pip wheel PyTorch installs, or a toolkit's), and
//! qpa-cli loads them by full path first. Each call sets the handle's stream (`cublasSetStream`, which
//! also puts the handle back on its default workspace) and then the handle's own workspace, allocated with
//! it (so that no GEMM recorded into a CUDA graph allocates); one workspace a handle is safe because a
//! handle belongs to one thread, which only ever works on one stream at a time. Compute type
//! `CUBLAS_COMPUTE_32F`: bf16/f16 operands run on tensor cores with f32 accumulation, f32
//! operands as IEEE f32 (no TF32), what `--matmul-precision f32` means and what the CPU check compares;
//! `CUBLAS_COMPUTE_32F_FAST_TF32` for f32 operands under `--matmul-precision tf32` (PyTorch's TF32).

pub mod lt;
pub mod mlp;
pub mod plan;

use std::cell::RefCell;
use std::ffi::c_void;

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, binary};
use burn::backend::ops::FloatTensorOps;
use burn::backend::{Backend, Dispatch, DispatchDevice, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::tensor::{DType, FloatDType, Shape, Tensor};
use burn_cubecl::CubeBackend;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::empty_device_contiguous_dtype;
use burn_cubecl::tensor::CubeTensor;
use cubecl_runtime::runtime::Runtime;
use cudarc::cublas::sys as cublas;
use cudarc::driver::sys as cu;

use plan::Layout;

/// Whether `device` is burn's CUDA device, where [`matmul`] runs.
pub fn runs_on(device: &burn::tensor::Device) -> bool {
    matches!(device.clone().inner().as_dispatch(), DispatchDevice::Cube(cubecl::Device::Cuda(_)))
}

/// Whether cuBLAS loads (cudarc's lookup by name; load the located files by full path first). `Err` says
/// what was looked for.
pub fn library_loads() -> Result<(), String> {
    // SAFETY: loading a shared library runs its initialisers; libcublas's are the vendor's.
    if unsafe { cublas::is_culib_present() } {
        Ok(())
    } else {
        Err(format!(
            "cuBLAS did not load: none of {:?} is on the loader's path or loaded already",
            cudarc::get_lib_name_candidates("cublas").iter().filter(|n| n.contains(".so")).take(3).collect::<Vec<_>>()
        ))
    }
}

/// `a · b` through cuBLAS: `a` `[S, M, K]`, `b` `[S, K, N]` (or either with one slot, broadcast), the same
/// dtype (f32, bf16, f16); the result is f32 `[S, M, N]`, differentiable when the inputs are. `tf32`: f32
/// operands may be rounded to TF32 on the tensor cores (`CUBLAS_COMPUTE_32F_FAST_TF32`, forward and
/// backward); otherwise f32 operands are multiplied as IEEE f32. Half-precision operands ignore it.
pub fn matmul(a: Tensor<3>, b: Tensor<3>, tf32: bool) -> Tensor<3> {
    gemm(a, b, false, false, tf32)
}

/// `op(a) · op(b)`, `op` the transpose of the last two dims where the flag says, computed by cuBLAS
/// without materialising the transpose; `tf32` as [`matmul`] says.
pub fn gemm(a: Tensor<3>, b: Tensor<3>, trans_a: bool, trans_b: bool, tf32: bool) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as CublasOps>::cublas_gemm(a.into_dispatch(), b.into_dispatch(), trans_a, trans_b, tf32))
}

/// The output shape of [`CublasOps::cublas_gemm`] (fusion registers it before the op runs).
fn gemm_shape(a: &Shape, b: &Shape, trans_a: bool, trans_b: bool) -> Shape {
    Shape::new(plan::output_dims(a.dims::<3>(), b.dims::<3>(), trans_a, trans_b))
}

#[backend_extension(Cube, Fusion, Autodiff)]
pub trait CublasOps: Backend {
    /// `op(a) · op(b)` as [`gemm`] says: rank-3 operands of one dtype, an f32 result.
    #[fusion(dtype = DType::F32, shape = gemm_shape(a, b, *trans_a, *trans_b))]
    fn cublas_gemm(a: FloatTensor<Self>, b: FloatTensor<Self>, trans_a: bool, trans_b: bool, tf32: bool) -> FloatTensor<Self>;

    /// `max(x · w + b, 0)` as [`linear_relu`] says: `x` `[S, M, K]` and `w` `[S, K, N]` of one dtype, `b`
    /// `[S, 1, N]` f32, an f32 result.
    #[fusion(dtype = DType::F32, shape = gemm_shape(x, w, false, false))]
    fn cublas_linear_relu(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>, tf32: bool) -> FloatTensor<Self>;
}

/// A hidden layer, `max(x · w + b, 0)`, in one cuBLASLt call (the bias and ReLU in the GEMM's epilogue:
/// [`lt`]), differentiable in all three: `x` `[S, M, K]` and `w` `[S, K, N]` of one dtype (f32, bf16, f16;
/// one slot count), `b` `[S, 1, N]` f32; the result is f32 `[S, M, N]`. `tf32` as [`matmul`] says. The
/// backward is `∂L/∂z` (0 where the output is 0: [`crate::relu`]'s kernel), its sum over the rows for `b`,
/// and the two products of [`matmul`]'s backward.
pub fn linear_relu(x: Tensor<3>, w: Tensor<3>, b: Tensor<3>, tf32: bool) -> Tensor<3> {
    let ([s, _, k], [sw, kw, n], [sb, one, nb]) = (x.dims(), w.dims(), b.dims());
    assert!(
        s == sw && k == kw && sb == s && one == 1 && nb == n,
        "linear_relu: x {:?}, w {:?} and a bias [S, 1, N] {:?}",
        x.dims(),
        w.dims(),
        b.dims()
    );
    Tensor::from_dispatch(<Dispatch as CublasOps>::cublas_linear_relu(x.into_dispatch(), w.into_dispatch(), b.into_dispatch(), tf32))
}

#[derive(Debug)]
struct LinearReluBackward;

impl<B: CublasOps + crate::relu::ReluGradOps> Backward<B, 3> for LinearReluBackward {
    /// `x` where `w` takes a gradient, `w` where `x` does (each in its operand dtype), the output, the slot
    /// count, and whether f32 operands run at TF32.
    type State = (Option<FloatTensor<B>>, Option<FloatTensor<B>>, FloatTensor<B>, usize, bool);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [x_node, w_node, b_node] = ops.parents;
        let (x, w, h, slots, tf32) = ops.state;
        let dz = B::relu_grad(h, grads.consume::<B>(&ops.node));
        if let Some(node) = b_node {
            grads.register::<B>(node.id, B::float_sum_dim(dz.clone(), 1));
        }
        if let Some(node) = x_node {
            let w = w.expect("w is kept where x takes a gradient");
            grads.register::<B>(node.id, grad_a::<B>(dz.clone(), w, [false, false], slots, tf32));
        }
        // (the weight's gradient last: a stable update's fence is the first layer's weight gradient, which
        // must come after every other read of the layer)
        if let Some(node) = w_node {
            let x = x.expect("x is kept where w takes a gradient");
            grads.register::<B>(node.id, grad_b::<B>(dz, x, [false, false], slots, tf32));
        }
    }
}

#[derive(Debug)]
struct GemmBackward;

impl<B: CublasOps> Backward<B, 2> for GemmBackward {
    /// `a` where `b` takes a gradient, `b` where `a` does (each in its operand dtype), the two flags, the
    /// slots of `a` and `b`, and whether f32 operands run at TF32.
    type State = (Option<FloatTensor<B>>, Option<FloatTensor<B>>, bool, bool, [usize; 2], bool);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (a, b, trans_a, trans_b, [slots_a, slots_b], tf32) = ops.state;
        binary::<B, _, _>(
            ops.parents,
            ops.node,
            grads,
            |g| grad_a::<B>(g, b.expect("b is kept where a takes a gradient"), [trans_a, trans_b], slots_a, tf32),
            |g| grad_b::<B>(g, a.expect("a is kept where b takes a gradient"), [trans_a, trans_b], slots_b, tf32),
        );
    }
}

/// `[slots, rows, cols]` of a rank-3 tensor.
fn dims<B: Backend>(t: &FloatTensor<B>) -> [usize; 3] {
    t.shape().dims::<3>()
}

/// `g` rounded to `like`'s dtype (the GEMM reads operands of one dtype).
fn cast_like<B: Backend>(g: FloatTensor<B>, like: &FloatTensor<B>) -> FloatTensor<B> {
    let dt = like.dtype();
    if g.dtype() == dt { g } else { B::float_cast(g, FloatDType::from(dt)) }
}

/// `∂L/∂a` of `c = op(a) · op(b)` from `g = ∂L/∂c` (`[S, M, N]`): `g · op(b)ᵀ`, or its transpose
/// `op(b) · gᵀ` where `a` is stored transposed; summed over the slots where `a` was one slot broadcast.
fn grad_a<B: CublasOps>(g: FloatTensor<B>, b: FloatTensor<B>, [trans_a, trans_b]: [bool; 2], slots_a: usize, tf32: bool) -> FloatTensor<B> {
    let g = cast_like::<B>(g, &b);
    let d = if trans_a { B::cublas_gemm(b, g, trans_b, true, tf32) } else { B::cublas_gemm(g, b, false, !trans_b, tf32) };
    if slots_a == 1 && dims::<B>(&d)[0] > 1 { B::float_sum_dim(d, 0) } else { d }
}

/// `∂L/∂b` from `g`: `op(a)ᵀ · g`, or its transpose `gᵀ · op(a)` where `b` is stored transposed; summed over
/// the slots where `b` was one slot broadcast, as one product over all `S·M` rows where `a` lies row by row
/// (`Σ_s a_sᵀ g_s = [S·M, K]ᵀ · [S·M, N]`).
fn grad_b<B: CublasOps>(g: FloatTensor<B>, a: FloatTensor<B>, [trans_a, trans_b]: [bool; 2], slots_b: usize, tf32: bool) -> FloatTensor<B> {
    let g = cast_like::<B>(g, &a);
    let [s, m, n] = dims::<B>(&g);
    let broadcast = slots_b == 1 && s > 1;
    if broadcast && !trans_a {
        let k = dims::<B>(&a)[2];
        let (a, g) = (B::float_reshape(a, Shape::new([1, s * m, k])), B::float_reshape(g, Shape::new([1, s * m, n])));
        return if trans_b { B::cublas_gemm(g, a, true, false, tf32) } else { B::cublas_gemm(a, g, true, false, tf32) };
    }
    let d = if trans_b { B::cublas_gemm(g, a, true, trans_a, tf32) } else { B::cublas_gemm(a, g, !trans_a, false, tf32) };
    if broadcast { B::float_sum_dim(d, 0) } else { d }
}

impl<B: CublasOps + crate::relu::ReluGradOps, C: CheckpointStrategy> CublasOps for Autodiff<B, C> {
    fn cublas_gemm(a: FloatTensor<Self>, b: FloatTensor<Self>, trans_a: bool, trans_b: bool, tf32: bool) -> FloatTensor<Self> {
        let (a_tracked, b_tracked) = (a.is_tracked(), b.is_tracked());
        // (the operands themselves are kept for the backward, not checkpointed: a product is compute bound,
        // and they are what the backward multiplies, in their operand dtype)
        match GemmBackward.prepare::<C>([a.node(), b.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (a, b) = (a.into_primitive(), b.into_primitive());
                let slots = [dims::<B>(&a)[0], dims::<B>(&b)[0]];
                let state = (b_tracked.then(|| a.clone()), a_tracked.then(|| b.clone()), trans_a, trans_b, slots, tf32);
                prep.finish(state, B::cublas_gemm(a, b, trans_a, trans_b, tf32))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::cublas_gemm(a.into_primitive(), b.into_primitive(), trans_a, trans_b, tf32)),
        }
    }

    fn cublas_linear_relu(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>, tf32: bool) -> FloatTensor<Self> {
        let (x_tracked, w_tracked) = (x.is_tracked(), w.is_tracked());
        match LinearReluBackward.prepare::<C>([x.node(), w.node(), b.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, w, b) = (x.into_primitive(), w.into_primitive(), b.into_primitive());
                let slots = dims::<B>(&x)[0];
                let h = B::cublas_linear_relu(x.clone(), w.clone(), b, tf32);
                let state = (w_tracked.then(|| x.clone()), x_tracked.then(|| w.clone()), h.clone(), slots, tf32);
                prep.finish(state, h)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::cublas_linear_relu(x.into_primitive(), w.into_primitive(), b.into_primitive(), tf32))
            }
        }
    }
}

/// cubecl's CUDA server, as `Client::get_resource` names it (its module is private to cubecl-cuda).
type CudaServer = <cubecl::cuda::CudaRuntime as Runtime>::Server;

impl CublasOps for CubeBackend {
    fn cublas_linear_relu(x: CubeTensor, w: CubeTensor, b: CubeTensor, tf32: bool) -> CubeTensor {
        linear_epilogue(x, w, b, lt::Epilogue::ReluBias, tf32).0
    }

    fn cublas_gemm(a: CubeTensor, b: CubeTensor, trans_a: bool, trans_b: bool, tf32: bool) -> CubeTensor {
        assert_eq!(a.dtype, b.dtype, "cublas gemm: operands of one dtype");
        assert!(matches!(a.device, cubecl::Device::Cuda(_)), "cublas gemm on a tensor off CUDA ({:?})", a.device);
        let dtype = a.dtype;
        let (a, la) = operand(a);
        let (b, lb) = operand(b);
        let out_dims = plan::output_dims([la.slots, la.rows, la.cols], [lb.slots, lb.rows, lb.cols], trans_a, trans_b);
        let [s, m, n] = out_dims;
        let k = if trans_a { la.rows } else { la.cols };
        if s * m * n == 0 || k == 0 {
            return CubeBackend::float_zeros(Shape::new(out_dims), &a.device, FloatDType::F32);
        }
        let out = empty_device_contiguous_dtype(a.client.clone(), a.device.clone(), Shape::new(out_dims), DType::F32);
        let call = gemm_call(&la, &lb, &out, trans_a, trans_b);
        // Each blocks until the device thread has run everything submitted before it; the output's answer
        // carries the stream those ran on (see the module docs).
        let client = out.client.clone();
        let resource = |t: &CubeTensor| {
            client.get_resource::<CudaServer>(t.handle.clone()).unwrap_or_else(|e| panic!("cublas gemm: a buffer's address: {e}"))
        };
        let (ra, rb, rc) = (resource(&a), resource(&b), resource(&out));
        let stream = rc.resource().stream;
        launch(&call, rb.resource().ptr, ra.resource().ptr, rc.resource().ptr, dtype, tf32, stream).unwrap_or_else(|e| {
            panic!(
                "cublas gemm {:?} x {:?} (transposed: {trans_a}, {trans_b}): {e}",
                [la.slots, la.rows, la.cols],
                [lb.slots, lb.rows, lb.cols]
            )
        });
        // (the buffers may move or be reused once these drop: anything doing so is ordered after the GEMM on
        // its stream)
        drop((ra, rb, rc));
        out
    }
}

/// `epi(x · w + b)` in one cuBLASLt call: `x` `[S, M, K]` and `w` `[S, K, N]` of one dtype, `b` `[S, 1, N]`
/// f32; the f32 result and, where the epilogue writes one, the ReLU mask (`[S, M, mask_ld(N) / 32]` f32 words
/// of bits: see [`lt`]).
fn linear_epilogue(x: CubeTensor, w: CubeTensor, b: CubeTensor, epi: lt::Epilogue, tf32: bool) -> (CubeTensor, Option<CubeTensor>) {
    assert_eq!(x.dtype, w.dtype, "linear layer: x and w of one dtype");
    assert_eq!(b.dtype, DType::F32, "linear layer: an f32 bias");
    assert!(matches!(x.device, cubecl::Device::Cuda(_)), "linear layer on a tensor off CUDA ({:?})", x.device);
    let dtype = x.dtype;
    let (x, lx) = operand(x);
    let (w, lw) = operand(w);
    let b = if b.meta.strides()[2] == 1 && !b.meta.is_tiled() { b } else { into_contiguous(b) };
    let bias_stride = b.meta.strides()[0];
    let out_dims = plan::output_dims([lx.slots, lx.rows, lx.cols], [lw.slots, lw.rows, lw.cols], false, false);
    let [s, m, n] = out_dims;
    let mask_dims = [s, m, lt::mask_ld(n) / 32];
    let mask = epi.has_mask().then(|| empty_device_contiguous_dtype(x.client.clone(), x.device.clone(), Shape::new(mask_dims), DType::F32));
    if s * m * n == 0 || lx.cols == 0 {
        let zeros = |d: [usize; 3]| CubeBackend::float_zeros(Shape::new(d), &x.device, FloatDType::F32);
        return (zeros(out_dims), mask.map(|_| zeros(mask_dims)));
    }
    let out = empty_device_contiguous_dtype(x.client.clone(), x.device.clone(), Shape::new(out_dims), DType::F32);
    let call = gemm_call(&lx, &lw, &out, false, false);
    let client = out.client.clone();
    let resource = |t: &CubeTensor| {
        client.get_resource::<CudaServer>(t.handle.clone()).unwrap_or_else(|e| panic!("linear layer: a buffer's address: {e}"))
    };
    let (rx, rw, rb, rc) = (resource(&x), resource(&w), resource(&b), resource(&out));
    let rm = mask.as_ref().map(resource);
    let stream = rc.resource().stream;
    let extras =
        lt::Extras { bias: rb.resource().ptr, bias_stride, mask: rm.as_ref().map_or(0, |r| r.resource().ptr), mask_ld: lt::mask_ld(n) };
    // (the call's first operand is the product's right-hand side: see `plan`)
    lt::matmul(&call, rw.resource().ptr, rx.resource().ptr, rc.resource().ptr, epi, &extras, dtype, tf32, stream)
        .unwrap_or_else(|e| panic!("linear layer {:?} x {:?} ({epi:?}): {e}", [lx.slots, lx.rows, lx.cols], [lw.slots, lw.rows, lw.cols]));
    drop((rx, rw, rb, rc, rm));
    (out, mask)
}

/// The call that writes `op(a) · op(b)` into `out`, an f32 `[S, M, N]` tensor made contiguous.
fn gemm_call(la: &Layout, lb: &Layout, out: &CubeTensor, trans_a: bool, trans_b: bool) -> plan::Gemm {
    let [s, m, n] = plan::output_dims([la.slots, la.rows, la.cols], [lb.slots, lb.rows, lb.cols], trans_a, trans_b);
    let st = out.meta.strides();
    assert!(n == 1 || st[2] == 1, "a contiguous output has unit column stride: {st:?}");
    let ld_c = if m == 1 { n } else { st[1] };
    let stride_c = if s == 1 { m * n } else { st[0] };
    plan::gemm(la, lb, trans_a, trans_b, ld_c, stride_c)
}

/// `t` as cuBLAS reads it, made contiguous first where it is tiled or neither row- nor column-major.
fn operand(t: CubeTensor) -> (CubeTensor, Layout) {
    let t = if t.meta.is_tiled() { into_contiguous(t) } else { t };
    assert_eq!(t.meta.rank(), 3, "cublas gemm reads rank-3 operands");
    let layout = |t: &CubeTensor| {
        let (sh, st) = (t.meta.shape(), t.meta.strides());
        Layout::of([sh[0], sh[1], sh[2]], [st[0], st[1], st[2]])
    };
    if let Some(l) = layout(&t) {
        return (t, l);
    }
    let t = into_contiguous(t);
    let l = layout(&t).expect("a contiguous tensor is row-major");
    (t, l)
}

/// Enqueue `call` on `stream`: the product's `B` at address `x`, its `A` at `y` (both `dtype`), the f32 result
/// at `c`; f32 operands at TF32 where `tf32`.
#[allow(clippy::too_many_arguments)]
fn launch(call: &plan::Gemm, x: u64, y: u64, c: u64, dtype: DType, tf32: bool, stream: cu::CUstream) -> Result<(), String> {
    use cublas::cudaDataType::{CUDA_R_16BF, CUDA_R_16F, CUDA_R_32F};
    let ty = match dtype {
        DType::F32 => CUDA_R_32F,
        DType::BF16 => CUDA_R_16BF,
        DType::F16 => CUDA_R_16F,
        other => return Err(format!("no cuBLAS operand type for {other:?} (f32, bf16 or f16)")),
    };
    let int = |v: usize| i32::try_from(v).map_err(|_| format!("{v} is past cuBLAS's 32-bit sizes ({call:?})"));
    let long = |v: usize| i64::try_from(v).map_err(|_| format!("{v} is past cuBLAS's 64-bit strides ({call:?})"));
    let op = |t: bool| if t { cublas::cublasOperation_t::CUBLAS_OP_T } else { cublas::cublasOperation_t::CUBLAS_OP_N };
    let (m, n, k, batch) = (int(call.m)?, int(call.n)?, int(call.k)?, int(call.batch)?);
    let (ld_x, ld_y, ld_c) = (int(call.ld_x)?, int(call.ld_y)?, int(call.ld_c)?);
    let (stride_x, stride_y, stride_c) = (long(call.stride_x)?, long(call.stride_y)?, long(call.stride_c)?);
    let (alpha, beta) = (1f32, 0f32);
    let compute = if tf32 && dtype == DType::F32 {
        cublas::cublasComputeType_t::CUBLAS_COMPUTE_32F_FAST_TF32
    } else {
        cublas::cublasComputeType_t::CUBLAS_COMPUTE_32F
    };
    with_handle(stream, |handle| {
        // SAFETY: `x`, `y` and `c` are live device buffers of this context held by the caller's resources,
        // sized for `call` (its dims come from the same tensors' shapes and strides); `alpha` and `beta` are
        // host f32s, as CUBLAS_COMPUTE_32F and the handle's default pointer mode read them.
        unsafe {
            cublas::cublasGemmStridedBatchedEx(
                handle,
                op(call.trans_x),
                op(call.trans_y),
                m,
                n,
                k,
                (&alpha as *const f32).cast::<c_void>(),
                x as *const c_void,
                ty,
                ld_x,
                stride_x,
                y as *const c_void,
                ty,
                ld_y,
                stride_y,
                (&beta as *const f32).cast::<c_void>(),
                c as *mut c_void,
                CUDA_R_32F,
                ld_c,
                stride_c,
                batch,
                compute,
                cublas::cublasGemmAlgo_t::CUBLAS_GEMM_DEFAULT,
            )
        }
        .result()
        .map_err(|e| format!("cublasGemmStridedBatchedEx: {e}"))
    })
}

/// The context of `stream` (one of cubecl's live streams), made current on this thread (a cuBLAS or cuBLASLt
/// call runs in the current context; making it current changes no other thread's).
pub(super) fn make_current(stream: cu::CUstream) -> Result<cu::CUcontext, String> {
    let mut ctx: cu::CUcontext = std::ptr::null_mut();
    // SAFETY: `stream` is live, and `ctx` a place for the answer.
    unsafe { cu::cuStreamGetCtx(stream, &mut ctx) }.result().map_err(|e| format!("cuStreamGetCtx: {e}"))?;
    // SAFETY: `ctx` is the stream's live context.
    unsafe { cu::cuCtxSetCurrent(ctx) }.result().map_err(|e| format!("cuCtxSetCurrent: {e}"))?;
    Ok(ctx)
}

/// The workspace each handle is given, in bytes: cuBLAS's recommendation for Hopper (32 MiB; the
/// `CUBLAS_WORKSPACE_CONFIG=:4096:8` PyTorch documents for reproducible graphs); `lt`'s handles get the same.
const WORKSPACE_BYTES: usize = 32 << 20;

thread_local! {
    /// This thread's cuBLAS handles, one per CUDA context it called cuBLAS in, with their workspaces (as
    /// addresses). Never destroyed: a handle lives as long as the process's device, and destroying it in a
    /// thread-local destructor at exit could run after the driver is gone.
    static HANDLES: RefCell<Vec<(usize, usize, u64)>> = const { RefCell::new(Vec::new()) };
}

/// `f` with this thread's cuBLAS handle for `stream`'s context, made current, set to `stream` and to the
/// handle's own workspace.
///
/// The workspace is allocated with the handle, outside any graph capture: left on its default workspace
/// (which `cublasSetStream` restores at every call), cuBLAS may allocate one on the stream while a CUDA
/// graph records, and a recording holding a memory node cannot be replayed (cubecl refuses it).
fn with_handle<R>(stream: cu::CUstream, f: impl FnOnce(cublas::cublasHandle_t) -> Result<R, String>) -> Result<R, String> {
    let ctx = make_current(stream)?;
    let (handle, workspace) = HANDLES.with_borrow_mut(|handles| -> Result<(cublas::cublasHandle_t, u64), String> {
        if let Some(&(_, h, w)) = handles.iter().find(|(c, _, _)| *c == ctx as usize) {
            return Ok((h as cublas::cublasHandle_t, w));
        }
        let h = cudarc::cublas::result::create_handle().map_err(|e| format!("cublasCreate: {e}"))?;
        let mut w: cu::CUdeviceptr = 0;
        // SAFETY: the context is current (above); `w` receives the allocation's address.
        unsafe { cu::cuMemAlloc_v2(&mut w, WORKSPACE_BYTES) }.result().map_err(|e| format!("cuMemAlloc (cuBLAS workspace): {e}"))?;
        handles.push((ctx as usize, h as usize, w));
        Ok((h, w))
    })?;
    // SAFETY: `handle` is this thread's, live, of `stream`'s context.
    unsafe { cudarc::cublas::result::set_stream(handle, stream as cublas::cudaStream_t) }.map_err(|e| format!("cublasSetStream: {e}"))?;
    // SAFETY: `workspace` is this handle's own allocation of WORKSPACE_BYTES in the same context, never
    // freed; the handle is used by this thread only, on one stream at a time, so stream order keeps two
    // GEMMs from using it at once.
    unsafe { cublas::cublasSetWorkspace_v2(handle, workspace as *mut c_void, WORKSPACE_BYTES) }
        .result()
        .map_err(|e| format!("cublasSetWorkspace: {e}"))?;
    f(handle)
}
