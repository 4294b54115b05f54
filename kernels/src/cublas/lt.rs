//! A layer's product with its bias, ReLU or ReLU gradient in the GEMM's epilogue, as one cuBLASLt call
//! ([`Epilogue`]): a hidden layer's forward, `max(x · w + b, 0)` (`CUBLASLT_EPILOGUE_RELU_BIAS`), so the
//! `[S, M, N]` product is written once, already activated, instead of written, read back, biased, rectified
//! and written again; the same with a bitmask of where the ReLU passed (`RELU_AUX_BIAS`); and the backward's
//! product into a hidden layer, `∂L/∂z = mask ⊙ (∂L/∂z' · w'ᵀ)` with its row sums, the bias gradient, in the
//! same pass (`DRELU_BGRAD`). What the mask's epilogues require, and what a probe on an H200 showed of them,
//! is in `kernels/CUBLASLT_RELU_MASK.md`.
//!
//! The call's operands are [`super::plan::gemm`]'s (the row-major product as cuBLAS's column-major one,
//! operands swapped): the bias is a vector of cuBLAS's `m` = the product's `N`, added to every column of the
//! column-major result, i.e. to every row of the row-major one, with one bias per slot
//! (`CUBLASLT_MATMUL_DESC_BIAS_BATCH_STRIDE`). The epilogue computes `max(acc + b, 0)` in f32 (acc the f32
//! accumulator), the same as `relu(x·w + b)` with the product rounded to f32 first, up to that one rounding.
//! Descriptors and the heuristic's algorithm are made once per shape and kept for the thread (a captured
//! graph keeps the call's arguments; the bias and mask addresses are set on the descriptor at each call).
//!
//! **The mask** is one bit per element of the column-major result `D` (`m × n` a slot): bit
//! `slot · aux_ld · n + col · aux_ld + row`, lowest bit of each byte first, set where `acc + b >= 0` (a zero
//! pre-activation sets it, so `DRELU` passes a gradient there where burn's `relu_backward` gives 0; the bits
//! of rows `m..aux_ld` are left as they were). `aux_ld` is in bits and must be a multiple of 128: cuBLASLt
//! refuses a leading dimension that is not, but takes a batch stride that is not and writes the wrong bits
//! (the probe's 9,500-bit stride), so [`matmul`] checks both.

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::c_void;

use burn::tensor::DType;
use cudarc::cublaslt::sys as lt;
use cudarc::driver::sys as cu;

use super::WORKSPACE_BYTES;
use super::plan::Gemm;

/// What one shape's call is made of, kept between calls.
struct Plan {
    desc: lt::cublasLtMatmulDesc_t,
    a: lt::cublasLtMatrixLayout_t,
    b: lt::cublasLtMatrixLayout_t,
    c: lt::cublasLtMatrixLayout_t,
    algo: lt::cublasLtMatmulAlgo_t,
}

/// What the GEMM's epilogue does with the product `acc` of one call (cuBLAS's column-major terms: `bias` has
/// one entry per row of `D`, a slot's bias `bias_stride` elements after the previous slot's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Epilogue {
    /// `D = acc + bias` (`CUBLASLT_EPILOGUE_BIAS`).
    Bias,
    /// `D = max(acc + bias, 0)` (`CUBLASLT_EPILOGUE_RELU_BIAS`).
    ReluBias,
    /// `D = max(acc + bias, 0)`, and the mask of `acc + bias >= 0` written at `aux` (`RELU_AUX_BIAS`).
    ReluAuxBias,
    /// `D = mask ⊙ acc` with the mask read at `aux`, and each row's sum of `D` written at `bias` (the bias
    /// gradient, `DRELU_BGRAD`). The product's `k` must be above 1.
    DreluBgrad,
}

impl Epilogue {
    fn lt(self) -> lt::cublasLtEpilogue_t {
        use lt::cublasLtEpilogue_t as E;
        match self {
            Epilogue::Bias => E::CUBLASLT_EPILOGUE_BIAS,
            Epilogue::ReluBias => E::CUBLASLT_EPILOGUE_RELU_BIAS,
            Epilogue::ReluAuxBias => E::CUBLASLT_EPILOGUE_RELU_AUX_BIAS,
            Epilogue::DreluBgrad => E::CUBLASLT_EPILOGUE_DRELU_BGRAD,
        }
    }

    /// Whether it writes or reads a ReLU mask.
    pub fn has_mask(self) -> bool {
        matches!(self, Epilogue::ReluAuxBias | Epilogue::DreluBgrad)
    }
}

/// The bias (or bias gradient) and the mask of one call: device addresses, the bias's slot stride in
/// elements and the mask's leading dimension in bits (both unused where the epilogue has no mask).
#[derive(Debug, Clone, Copy)]
pub struct Extras {
    pub bias: u64,
    pub bias_stride: usize,
    pub mask: u64,
    pub mask_ld: usize,
}

/// The mask's leading dimension in bits for a result of `rows` (cuBLAS's `m`): the next multiple of 128.
pub fn mask_ld(rows: usize) -> usize {
    rows.div_ceil(128) * 128
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Key {
    ctx: usize,
    call: Gemm,
    dtype: u8,
    tf32: bool,
    epilogue: Epilogue,
    bias_stride: usize,
    mask_ld: usize,
    /// The alignments in bytes of `X`, `Y`, the result and the mask the algorithm may assume ([`alignment`]).
    align: [u32; 4],
}

/// The largest alignment in bytes, up to 256, of address `p`: what an algorithm may assume of that operand.
/// cuBLASLt's preference assumes 256 unless told otherwise, and a minibatch's inputs are views into one packed
/// buffer whose offsets are multiples of 256 bytes for some batch sizes only (PyTorch's cuBLASLt path sets
/// the same four preferences from its pointers).
fn alignment(p: u64) -> u32 {
    if p == 0 { 256 } else { (1u64 << p.trailing_zeros().min(8)) as u32 }
}

thread_local! {
    /// This thread's cuBLASLt handles and workspaces, one per CUDA context (never destroyed, as cuBLAS's).
    static HANDLES: RefCell<Vec<(usize, usize, u64)>> = const { RefCell::new(Vec::new()) };
    static PLANS: RefCell<HashMap<Key, Plan>> = RefCell::new(HashMap::new());
}

fn check(status: lt::cublasStatus_t, what: &str) -> Result<(), String> {
    if status == lt::cublasStatus_t::CUBLAS_STATUS_SUCCESS { Ok(()) } else { Err(format!("{what}: {status:?}")) }
}

/// Set attribute `attr` of a descriptor to `value` (any plain value: its bytes are what cuBLASLt reads).
///
/// # Safety
/// `desc` is a live matmul descriptor and `T` the attribute's documented type.
unsafe fn set_desc<T>(desc: lt::cublasLtMatmulDesc_t, attr: lt::cublasLtMatmulDescAttributes_t, value: &T) -> Result<(), String> {
    // SAFETY: as the function's contract says; `value` lives for the call.
    check(
        unsafe { lt::cublasLtMatmulDescSetAttribute(desc, attr, (value as *const T).cast(), size_of::<T>()) },
        "cublasLtMatmulDescSetAttribute",
    )
}

/// A column-major `rows × cols` layout of `ty`, leading dimension `ld`, `batch` matrices `stride` apart.
fn layout(
    ty: lt::cudaDataType,
    rows: usize,
    cols: usize,
    ld: usize,
    batch: usize,
    stride: usize,
) -> Result<lt::cublasLtMatrixLayout_t, String> {
    let mut l: lt::cublasLtMatrixLayout_t = std::ptr::null_mut();
    // SAFETY: `l` receives the new layout.
    check(unsafe { lt::cublasLtMatrixLayoutCreate(&mut l, ty, rows as u64, cols as u64, ld as i64) }, "cublasLtMatrixLayoutCreate")?;
    let count = i32::try_from(batch).map_err(|_| format!("{batch} slots are past cuBLASLt's 32-bit batch count"))?;
    let offset = stride as i64;
    // SAFETY: `l` is live; the batch count is an int32 and the offset an int64, as documented.
    unsafe {
        check(
            lt::cublasLtMatrixLayoutSetAttribute(
                l,
                lt::cublasLtMatrixLayoutAttribute_t::CUBLASLT_MATRIX_LAYOUT_BATCH_COUNT,
                (&count as *const i32).cast(),
                4,
            ),
            "cublasLtMatrixLayoutSetAttribute (batch count)",
        )?;
        check(
            lt::cublasLtMatrixLayoutSetAttribute(
                l,
                lt::cublasLtMatrixLayoutAttribute_t::CUBLASLT_MATRIX_LAYOUT_STRIDED_BATCH_OFFSET,
                (&offset as *const i64).cast(),
                8,
            ),
            "cublasLtMatrixLayoutSetAttribute (batch offset)",
        )?;
    }
    Ok(l)
}

/// The descriptors and algorithm of `call` with epilogue `epi` (`extras`' addresses those of the first call:
/// the heuristic reads their alignment).
fn plan(
    handle: lt::cublasLtHandle_t,
    call: &Gemm,
    dtype: DType,
    tf32: bool,
    epi: Epilogue,
    extras: &Extras,
    align: [u32; 4],
) -> Result<Plan, String> {
    use lt::cudaDataType::{CUDA_R_16BF, CUDA_R_16F, CUDA_R_32F};
    let ty = match dtype {
        DType::F32 => CUDA_R_32F,
        DType::BF16 => CUDA_R_16BF,
        DType::F16 => CUDA_R_16F,
        other => return Err(format!("no cuBLASLt operand type for {other:?} (f32, bf16 or f16)")),
    };
    let compute = if tf32 && dtype == DType::F32 {
        lt::cublasComputeType_t::CUBLAS_COMPUTE_32F_FAST_TF32
    } else {
        lt::cublasComputeType_t::CUBLAS_COMPUTE_32F
    };
    let mut desc: lt::cublasLtMatmulDesc_t = std::ptr::null_mut();
    // SAFETY: `desc` receives the new descriptor.
    check(unsafe { lt::cublasLtMatmulDescCreate(&mut desc, compute, CUDA_R_32F) }, "cublasLtMatmulDescCreate")?;
    use lt::cublasLtMatmulDescAttributes_t as A;
    let op = |t: bool| -> i32 { i32::from(t) }; // CUBLAS_OP_N = 0, CUBLAS_OP_T = 1
    let bias_stride = extras.bias_stride as i64;
    // (both in bits: one slot's mask is the leading dimension times the result's columns)
    let (mask_ld, mask_stride) = (extras.mask_ld as i64, (extras.mask_ld * call.n) as i64);
    // SAFETY: `desc` is live; each value has its attribute's type (cublasOperation_t and cudaDataType_t are
    // 32-bit enums, the epilogue a 32-bit enum, the bias batch stride and the mask's ld and stride int64s,
    // the pointers device addresses).
    unsafe {
        set_desc(desc, A::CUBLASLT_MATMUL_DESC_TRANSA, &op(call.trans_x))?;
        set_desc(desc, A::CUBLASLT_MATMUL_DESC_TRANSB, &op(call.trans_y))?;
        set_desc(desc, A::CUBLASLT_MATMUL_DESC_EPILOGUE, &epi.lt())?;
        set_desc(desc, A::CUBLASLT_MATMUL_DESC_BIAS_DATA_TYPE, &(CUDA_R_32F as i32))?;
        set_desc(desc, A::CUBLASLT_MATMUL_DESC_BIAS_BATCH_STRIDE, &bias_stride)?;
        set_desc(desc, A::CUBLASLT_MATMUL_DESC_BIAS_POINTER, &extras.bias)?;
        if epi.has_mask() {
            set_desc(desc, A::CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_POINTER, &extras.mask)?;
            set_desc(desc, A::CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_LD, &mask_ld)?;
            set_desc(desc, A::CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_BATCH_STRIDE, &mask_stride)?;
        }
    }
    let (ra, ca) = if call.trans_x { (call.k, call.m) } else { (call.m, call.k) };
    let (rb, cb) = if call.trans_y { (call.n, call.k) } else { (call.k, call.n) };
    let a = layout(ty, ra, ca, call.ld_x, call.batch, call.stride_x)?;
    let b = layout(ty, rb, cb, call.ld_y, call.batch, call.stride_y)?;
    let c = layout(CUDA_R_32F, call.m, call.n, call.ld_c, call.batch, call.stride_c)?;
    let mut pref: lt::cublasLtMatmulPreference_t = std::ptr::null_mut();
    let ws = WORKSPACE_BYTES as u64;
    let mut found: lt::cublasLtMatmulHeuristicResult_t = unsafe { std::mem::zeroed() };
    let mut count = 0i32;
    // SAFETY: `pref` receives the preference; every descriptor is live; `found` has room for one result.
    unsafe {
        check(lt::cublasLtMatmulPreferenceCreate(&mut pref), "cublasLtMatmulPreferenceCreate")?;
        check(
            lt::cublasLtMatmulPreferenceSetAttribute(
                pref,
                lt::cublasLtMatmulPreferenceAttributes_t::CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES,
                (&ws as *const u64).cast(),
                8,
            ),
            "cublasLtMatmulPreferenceSetAttribute",
        )?;
        use lt::cublasLtMatmulPreferenceAttributes_t as P;
        for (attr, bytes) in [
            (P::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_A_BYTES, align[0]),
            (P::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_B_BYTES, align[1]),
            (P::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_C_BYTES, align[2]),
            (P::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_D_BYTES, align[2]),
        ] {
            check(
                lt::cublasLtMatmulPreferenceSetAttribute(pref, attr, (&bytes as *const u32).cast(), 4),
                "cublasLtMatmulPreferenceSetAttribute (alignment)",
            )?;
        }
        let status = lt::cublasLtMatmulAlgoGetHeuristic(handle, desc, a, b, c, c, pref, 1, &mut found, &mut count);
        lt::cublasLtMatmulPreferenceDestroy(pref);
        check(status, "cublasLtMatmulAlgoGetHeuristic")?;
    }
    if count == 0 {
        return Err(format!("cuBLASLt has no algorithm for {call:?} ({dtype:?}, epilogue {epi:?})"));
    }
    Ok(Plan { desc, a, b, c, algo: found.algo })
}

/// Enqueue `c = epi(op_x(X) · op_y(Y))` on `stream` (cuBLAS's column-major terms, see [`Gemm`]): `X` at `x`,
/// `Y` at `y` (both `dtype`), the f32 result at `c`, the f32 bias (or bias gradient) and the mask as
/// `extras` says.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    call: &Gemm,
    x: u64,
    y: u64,
    c: u64,
    epi: Epilogue,
    extras: &Extras,
    dtype: DType,
    tf32: bool,
    stream: cu::CUstream,
) -> Result<(), String> {
    if epi.has_mask() && (extras.mask_ld % 128 != 0 || extras.mask_ld < call.m) {
        return Err(format!(
            "a ReLU mask's leading dimension of {} bits for {} rows: a multiple of 128 bits, at least the rows",
            extras.mask_ld, call.m
        ));
    }
    if epi == Epilogue::DreluBgrad && call.k < 2 {
        return Err(format!("DRELU_BGRAD needs a product's k above 1 ({call:?})"));
    }
    let ctx = super::make_current(stream)?;
    let (handle, workspace) = HANDLES.with_borrow_mut(|handles| -> Result<(lt::cublasLtHandle_t, u64), String> {
        if let Some(&(_, h, w)) = handles.iter().find(|(c, _, _)| *c == ctx as usize) {
            return Ok((h as lt::cublasLtHandle_t, w));
        }
        let mut h: lt::cublasLtHandle_t = std::ptr::null_mut();
        // SAFETY: `h` receives the new handle.
        check(unsafe { lt::cublasLtCreate(&mut h) }, "cublasLtCreate")?;
        let mut w: cu::CUdeviceptr = 0;
        // SAFETY: the context is current (above); `w` receives the allocation's address.
        unsafe { cu::cuMemAlloc_v2(&mut w, WORKSPACE_BYTES) }.result().map_err(|e| format!("cuMemAlloc (cuBLASLt workspace): {e}"))?;
        handles.push((ctx as usize, h as usize, w));
        Ok((h, w))
    })?;
    let mask_align = if epi.has_mask() { alignment(extras.mask) } else { 256 };
    let align = [alignment(x), alignment(y), alignment(c), mask_align];
    let (bias_stride, mask_ld) = (extras.bias_stride, if epi.has_mask() { extras.mask_ld } else { 0 });
    let key = Key { ctx: ctx as usize, call: *call, dtype: dtype_code(dtype), tf32, epilogue: epi, bias_stride, mask_ld, align };
    PLANS.with_borrow_mut(|plans| -> Result<(), String> {
        if !plans.contains_key(&key) {
            plans.insert(key, plan(handle, call, dtype, tf32, epi, extras, align)?);
        }
        let p = &plans[&key];
        let (alpha, beta) = (1f32, 0f32);
        // SAFETY: the descriptor is live and the pointer attributes device addresses; `x`, `y`, `c`, the
        // bias and the mask are live buffers of this context held by the caller, sized for `call` (its dims
        // come from the same tensors' shapes and strides, the mask's from `mask_ld` checked above); the
        // workspace is this handle's own, used on one stream at a time.
        unsafe {
            set_desc(p.desc, lt::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_BIAS_POINTER, &extras.bias)?;
            if epi.has_mask() {
                set_desc(p.desc, lt::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_POINTER, &extras.mask)?;
            }
            check(
                lt::cublasLtMatmul(
                    handle,
                    p.desc,
                    (&alpha as *const f32).cast::<c_void>(),
                    x as *const c_void,
                    p.a,
                    y as *const c_void,
                    p.b,
                    (&beta as *const f32).cast::<c_void>(),
                    c as *const c_void,
                    p.c,
                    c as *mut c_void,
                    p.c,
                    &p.algo,
                    workspace as *mut c_void,
                    WORKSPACE_BYTES,
                    stream as lt::cudaStream_t,
                ),
                "cublasLtMatmul",
            )
        }
    })
}

fn dtype_code(d: DType) -> u8 {
    match d {
        DType::F32 => 0,
        DType::BF16 => 1,
        DType::F16 => 2,
        _ => 255,
    }
}
