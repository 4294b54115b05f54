//! Ops that write into the buffer of a tensor they are given, for a captured update (`graph`): a graph
//! replays its kernels against the buffers they were recorded with, so the state it steps (parameters, Adam
//! moments, target networks) and the inputs it reads (a minibatch, the step's coefficients) must stay in
//! the same buffers from one replay to the next. Each op here hands back its target as a new tensor over
//! the same buffer; the tensor passed in must not be read afterwards by anyone expecting the old values
//! (burn's tensors are values, and these ops break that on purpose).
//!
//! - [`masked_adam_in_place`]: [`crate::masked_adam`]'s step with `p`, `m` and `v` written where they are.
//! - [`polyak_in_place`]: `t ← c₀ t + c₁ s` with the two coefficients read from the device, so that one
//!   recorded kernel serves the updates that average (`c = (1 − τ, τ)`) and those that do not (`c = (1, 0)`,
//!   which leaves `t` bit for bit).
//! - [`copy_into`]: `dst ← src`, the refresh of a graph's input from a freshly uploaded tensor.

use burn::backend::{Backend, Dispatch, backend_extension, tensor::FloatTensor};
use burn::tensor::{DType, Tensor};
use burn_cubecl::CubeBackend;
use burn_cubecl::tensor::CubeTensor;
use cubecl::{CubeDim, calculate_cube_count_elemwise};

use crate::adam::{AdamScalars, AdamSlots};

/// [`crate::masked_adam`] writing the new `p`, `m` and `v` into the buffers of the ones given (returned as
/// tensors over those buffers).
///
/// `fence` is read by nothing: it is a tensor computed after every other reader of `p` (the gradient of the
/// module's first layer, which the backward reaches last), so that burn-fusion, which orders operations by
/// the tensors they read and write, runs those readers before this write (the caller still holds `p`
/// elsewhere, so fusion does not see the write as the end of `p`).
///
/// # Panics
/// Off a cubecl device, when a tensor is not contiguous f32, or when the shapes or slot count disagree.
pub fn masked_adam_in_place(
    p: Tensor<3>,
    grad: Tensor<3>,
    m: Tensor<3>,
    v: Tensor<3>,
    slots: &AdamSlots,
    scalars: AdamScalars,
    fence: &Tensor<3>,
) -> (Tensor<3>, Tensor<3>, Tensor<3>) {
    let dims = p.dims();
    assert!(grad.dims() == dims && m.dims() == dims && v.dims() == dims, "p, grad, m and v share one shape");
    assert_eq!(dims[0], slots.slots(), "one coefficient row per slot");
    let (p, m, v) = <Dispatch as InPlaceOps>::masked_adam_in_place(
        p.inner().into_dispatch(),
        grad.inner().into_dispatch(),
        m.inner().into_dispatch(),
        v.inner().into_dispatch(),
        slots.tensor().clone().into_dispatch(),
        fence.clone().inner().into_dispatch(),
        scalars.one_minus_beta1,
        scalars.one_minus_beta2,
        scalars.grad_scale,
    );
    (Tensor::from_dispatch(p), Tensor::from_dispatch(m), Tensor::from_dispatch(v))
}

/// `target ← c[0] · target + c[1] · online` in `target`'s buffer; `coef` is a 2-element f32 tensor.
///
/// # Panics
/// As [`masked_adam_in_place`]; `target` and `online` share one shape.
pub fn polyak_in_place(target: Tensor<3>, online: Tensor<3>, coef: &Tensor<1>) -> Tensor<3> {
    assert_eq!(target.dims(), online.dims(), "target and online share one shape");
    assert_eq!(coef.dims(), [2], "two Polyak coefficients");
    Tensor::from_dispatch(<Dispatch as InPlaceOps>::polyak_in_place(
        target.inner().into_dispatch(),
        online.inner().into_dispatch(),
        coef.clone().inner().into_dispatch(),
    ))
}

/// `dst ← src` in `dst`'s buffer (the same shape, f32), returned as a tensor over that buffer.
pub fn copy_into<const D: usize>(dst: Tensor<D>, src: Tensor<D>) -> Tensor<D> {
    assert_eq!(dst.dims(), src.dims(), "copy_into: one shape");
    Tensor::from_dispatch(<Dispatch as InPlaceOps>::copy_into(dst.inner().into_dispatch(), src.inner().into_dispatch()))
}

#[backend_extension(Cube, Fusion)]
pub trait InPlaceOps: Backend {
    #[fusion(meta = |p, _grad, m, v, _coef, _fence, _b1, _b2, _scale| (p.clone(), m.clone(), v.clone()))]
    #[allow(clippy::too_many_arguments)]
    fn masked_adam_in_place(
        p: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        m: FloatTensor<Self>,
        v: FloatTensor<Self>,
        coef: FloatTensor<Self>,
        fence: FloatTensor<Self>,
        one_minus_beta1: f32,
        one_minus_beta2: f32,
        grad_scale: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    #[fusion(meta = |target, _online, _coef| target.clone())]
    fn polyak_in_place(target: FloatTensor<Self>, online: FloatTensor<Self>, coef: FloatTensor<Self>) -> FloatTensor<Self>;

    #[fusion(meta = |dst, _src| dst.clone())]
    fn copy_into(dst: FloatTensor<Self>, src: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// A buffer written in place: f32, no two elements at one address, the innermost stride 1. Its layout may
/// be pitched (CUDA pads a row of 12 or 1 floats to 16) or one tensor's share of a batched allocation:
/// the kernels address every tensor through its own strides.
fn writable(t: &CubeTensor, what: &str) {
    assert_eq!(t.dtype, DType::F32, "{what}: an f32 tensor");
    assert!(
        unit_inner_stride(t) && t.is_nonoverlapping() && !t.meta.is_tiled(),
        "{what}: written in place, so its elements need addresses of their own and a unit innermost stride \
         (shape {:?}, strides {:?})",
        t.meta.shape(),
        t.meta.strides()
    );
}

fn unit_inner_stride(t: &CubeTensor) -> bool {
    let (shape, strides) = (t.meta.shape(), t.meta.strides());
    shape.is_empty() || shape[shape.len() - 1] == 1 || strides[strides.len() - 1] == 1
}

/// A tensor the kernels read: as it is when its innermost stride is 1 (any other layout is addressed through
/// its strides), else a contiguous copy.
pub(crate) fn readable(t: CubeTensor) -> CubeTensor {
    assert_eq!(t.dtype, DType::F32, "the in-place kernels read f32 tensors");
    if unit_inner_stride(&t) && !t.meta.is_tiled() { t } else { burn_cubecl::kernel::into_contiguous(t) }
}

/// The launch geometry of an element-wise kernel over `tensors` (one shape) in vectors of the widest size
/// that divides `divides` (elements per slot, so that no vector straddles two slots), the innermost
/// dimension (no vector straddles two rows) and every outer stride of every tensor (each vector's first
/// element is at a multiple of its size).
pub(crate) fn geometry(tensors: &[&CubeTensor], divides: usize) -> (usize, usize, CubeDim, cubecl::CubeCount) {
    let first = tensors[0];
    let shape = first.meta.shape();
    let total = shape.num_elements();
    let inner = shape.last().copied().unwrap_or(1);
    let fits = |n: usize| {
        divides % n == 0
            && inner % n == 0
            && tensors.iter().all(|t| {
                let strides = t.meta.strides();
                strides[..strides.len().saturating_sub(1)].iter().all(|&s| s % n == 0)
            })
    };
    let client = &first.client;
    let vector_size = client.io_optimized_vector_sizes(4).filter(|&n| fits(n)).max().unwrap_or(1);
    let units = total / vector_size;
    let cube_dim = CubeDim::new(client, units);
    let cube_count = calculate_cube_count_elemwise(client, units, cube_dim);
    (vector_size, units, cube_dim, cube_count)
}

impl InPlaceOps for CubeBackend {
    fn masked_adam_in_place(
        p: CubeTensor,
        grad: CubeTensor,
        m: CubeTensor,
        v: CubeTensor,
        coef: CubeTensor,
        fence: CubeTensor,
        one_minus_beta1: f32,
        one_minus_beta2: f32,
        grad_scale: f32,
    ) -> (CubeTensor, CubeTensor, CubeTensor) {
        // (`fence` orders this op after its producer: nothing here reads it)
        drop(fence);
        for (t, what) in [(&p, "adam p"), (&m, "adam m"), (&v, "adam v")] {
            writable(t, what);
        }
        let (grad, coef) = (readable(grad), burn_cubecl::kernel::into_contiguous(readable(coef)));
        let shape = p.meta.shape().clone();
        let total = shape.num_elements();
        let per_slot = total / shape[0];
        let client = p.client.clone();
        let (vector_size, units, cube_dim, cube_count) = geometry(&[&p, &grad, &m, &v], per_slot);
        kernel::masked_adam_in_place_kernel::launch(
            &client,
            cube_count,
            cube_dim,
            vector_size,
            p.clone().into_tensor_arg(),
            grad.into_tensor_arg(),
            m.clone().into_tensor_arg(),
            v.clone().into_tensor_arg(),
            coef.into_tensor_arg(),
            units,
            per_slot / vector_size,
            one_minus_beta1,
            one_minus_beta2,
            grad_scale,
        );
        (p, m, v)
    }

    fn polyak_in_place(target: CubeTensor, online: CubeTensor, coef: CubeTensor) -> CubeTensor {
        writable(&target, "polyak target");
        let (online, coef) = (readable(online), burn_cubecl::kernel::into_contiguous(readable(coef)));
        let total = target.meta.shape().num_elements();
        let client = target.client.clone();
        let (vector_size, units, cube_dim, cube_count) = geometry(&[&target, &online], total);
        kernel::polyak_in_place_kernel::launch(
            &client,
            cube_count,
            cube_dim,
            vector_size,
            target.clone().into_tensor_arg(),
            online.into_tensor_arg(),
            coef.into_tensor_arg(),
            units,
        );
        target
    }

    fn copy_into(dst: CubeTensor, src: CubeTensor) -> CubeTensor {
        writable(&dst, "copy_into destination");
        let src = readable(src);
        let total = dst.meta.shape().num_elements();
        let client = dst.client.clone();
        let (vector_size, units, cube_dim, cube_count) = geometry(&[&dst, &src], total);
        kernel::copy_kernel::launch(
            &client,
            cube_count,
            cube_dim,
            vector_size,
            src.into_tensor_arg(),
            dst.clone().into_tensor_arg(),
            units,
        );
        dst
    }
}

mod kernel {
    use cubecl::prelude::*;

    offset_of!(at, &);
    offset_of!(at_mut, &mut);

    /// [`crate::adam`]'s arithmetic, in place.
    #[cube(launch)]
    pub fn masked_adam_in_place_kernel<N: Size>(
        p: &mut Tensor<Vector<f32, N>>,
        grad: &Tensor<Vector<f32, N>>,
        m: &mut Tensor<Vector<f32, N>>,
        v: &mut Tensor<Vector<f32, N>>,
        coef: &Tensor<f32>,
        units: usize,
        vectors_per_slot: usize,
        one_minus_beta1: f32,
        one_minus_beta2: f32,
        grad_scale: f32,
    ) {
        let i = ABSOLUTE_POS;
        if i >= units {
            terminate!();
        }
        let s = i / vectors_per_slot;
        let lr = Vector::new(coef[s * 3]);
        let eps = Vector::new(coef[s * 3 + 1]);
        let keep = Vector::new(coef[s * 3 + 2]);
        let (ip, im, iv) = (at_mut(p, i), at_mut(m, i), at_mut(v, i));
        let g = grad[at(grad, i)] / Vector::new(grad_scale);
        let m0 = m[im];
        let v0 = v[iv];
        let m1 = m0 + (g - m0) * keep * Vector::new(one_minus_beta1);
        let v1 = v0 + (g * g - v0) * keep * Vector::new(one_minus_beta2);
        m[im] = m1;
        v[iv] = v1;
        p[ip] = p[ip] - m1 / (Vector::sqrt(v1) + eps) * lr;
    }

    #[cube(launch)]
    pub fn polyak_in_place_kernel<N: Size>(
        target: &mut Tensor<Vector<f32, N>>,
        online: &Tensor<Vector<f32, N>>,
        coef: &Tensor<f32>,
        units: usize,
    ) {
        let i = ABSOLUTE_POS;
        if i >= units {
            terminate!();
        }
        let it = at_mut(target, i);
        target[it] = target[it] * Vector::new(coef[0]) + online[at(online, i)] * Vector::new(coef[1]);
    }

    #[cube(launch)]
    pub fn copy_kernel<N: Size>(src: &Tensor<Vector<f32, N>>, dst: &mut Tensor<Vector<f32, N>>, units: usize) {
        let i = ABSOLUTE_POS;
        if i >= units {
            terminate!();
        }
        let id = at_mut(dst, i);
        dst[id] = src[at(src, i)];
    }
}
