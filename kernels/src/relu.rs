//! A hidden layer's bias and ReLU in one kernel, and its backward in one more: `h = max(z + b, 0)` for a
//! product `z` `[S, M, N]` and a bias `b` `[S, 1, N]`, differentiable in both.
//!
//! burn writes the same as a broadcast add, then ReLU as a comparison into a byte mask and a masked fill;
//! its backward is another comparison and masked fill. On CUDA those ran as separate launches between the
//! cuBLAS products (a custom op ends a fusion block): in the paper-size SAC update at R = 15 on an H100 the
//! comparisons and fills alone were 0.77 ms of 7.0 ms of device time, each reading and writing a full
//! `[2R, 1024, 1024]` activation (`bench/results/2026-12-24-h100-update-kernels.md`). Here the forward reads
//! `z` and `b` and writes `h`; the backward reads `h` and `∂L/∂h` and writes `∂L/∂z`, whose sum over the
//! rows is `∂L/∂b` (burn's reduction).
//!
//! Both kernels zero where burn's ops zero (`<= 0`, so a NaN passes as it does there), and `z + b` is the
//! same single f32 addition: values and gradients are bit for bit those of the generic ops.

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{Backend, Dispatch, backend_extension, tensor::FloatTensor};
use burn::tensor::{DType, Tensor};
use burn_cubecl::CubeBackend;
use burn_cubecl::ops::numeric::empty_device_contiguous_dtype;
use burn_cubecl::tensor::CubeTensor;

use crate::inplace::{geometry, readable};

/// `max(z + b, 0)`: `z` `[S, M, N]` f32, `b` `[S, 1, N]` f32; differentiable in both where they are.
///
/// # Panics
/// When the shapes disagree, or (on the device) a tensor is not f32.
pub fn bias_relu(z: Tensor<3>, b: Tensor<3>) -> Tensor<3> {
    let ([s, _, n], [sb, one, nb]) = (z.dims(), b.dims());
    assert!(sb == s && one == 1 && nb == n, "bias_relu: z {:?} and a bias [S, 1, N] {:?}", z.dims(), b.dims());
    Tensor::from_dispatch(<Dispatch as BiasReluOps>::bias_relu(z.into_dispatch(), b.into_dispatch()))
}

/// LeakyReLU of `z + b` with slope `slope` below 0 (`slope` positive): `z` `[S, M, N]` f32, `b` `[S, 1, N]`
/// f32; differentiable in both where they are. Values are burn's `leaky_relu` of the sum bit for bit
/// (`z + b < 0` scaled by the f32 slope); the gradient too, except where `slope · (z + b)` rounds to -0
/// (`|z + b|` below ~1e-43), where it passes `∂L/∂h` unscaled.
///
/// # Panics
/// When the shapes disagree, or (on the device) a tensor is not f32.
pub fn bias_leaky_relu(z: Tensor<3>, b: Tensor<3>, slope: f32) -> Tensor<3> {
    let ([s, _, n], [sb, one, nb]) = (z.dims(), b.dims());
    assert!(sb == s && one == 1 && nb == n, "bias_leaky_relu: z {:?} and a bias [S, 1, N] {:?}", z.dims(), b.dims());
    assert!(slope > 0.0, "bias_leaky_relu: a positive slope, not {slope}");
    Tensor::from_dispatch(<Dispatch as BiasReluOps>::bias_leaky_relu(z.into_dispatch(), b.into_dispatch(), slope))
}

#[backend_extension(Cube, Fusion, Autodiff)]
pub trait BiasReluOps: Backend {
    /// `max(z + b, 0)`, as [`bias_relu`] says.
    #[fusion(dtype = DType::F32, shape = z.clone())]
    fn bias_relu(z: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;

    /// LeakyReLU of `z + b`, as [`bias_leaky_relu`] says.
    #[fusion(dtype = DType::F32, shape = z.clone())]
    fn bias_leaky_relu(z: FloatTensor<Self>, b: FloatTensor<Self>, slope: f32) -> FloatTensor<Self>;
}

#[backend_extension(Cube, Fusion)]
pub trait ReluGradOps: Backend {
    /// `∂L/∂z = 0` where `h <= 0`, else `∂L/∂h` (`h` the forward's output, one shape with `dh`).
    #[fusion(dtype = DType::F32, shape = h.clone())]
    fn relu_grad(h: FloatTensor<Self>, dh: FloatTensor<Self>) -> FloatTensor<Self>;

    /// `∂L/∂z = slope · ∂L/∂h` where `h < 0`, else `∂L/∂h` (`h` a LeakyReLU's output).
    #[fusion(dtype = DType::F32, shape = h.clone())]
    fn leaky_relu_grad(h: FloatTensor<Self>, dh: FloatTensor<Self>, slope: f32) -> FloatTensor<Self>;
}

#[derive(Debug)]
struct BiasReluBackward;

impl<B: BiasReluOps + ReluGradOps> Backward<B, 2> for BiasReluBackward {
    /// The forward's output `h`, and the slope below 0 where the activation is LeakyReLU (else ReLU).
    type State = (FloatTensor<B>, Option<f32>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [z_node, b_node] = ops.parents;
        let (h, slope) = ops.state;
        let dh = grads.consume::<B>(&ops.node);
        let dz = match slope {
            None => B::relu_grad(h, dh),
            Some(slope) => B::leaky_relu_grad(h, dh, slope),
        };
        if let Some(node) = b_node {
            grads.register::<B>(node.id, B::float_sum_dim(dz.clone(), 1));
        }
        if let Some(node) = z_node {
            grads.register::<B>(node.id, dz);
        }
    }
}

impl<B: BiasReluOps + ReluGradOps, C: CheckpointStrategy> BiasReluOps for Autodiff<B, C> {
    fn bias_relu(z: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        // (the output is kept for the backward's mask, not recomputed: it is what the next product reads anyway)
        match BiasReluBackward.prepare::<C>([z.node(), b.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let h = B::bias_relu(z.into_primitive(), b.into_primitive());
                prep.finish((h.clone(), None), h)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::bias_relu(z.into_primitive(), b.into_primitive())),
        }
    }

    fn bias_leaky_relu(z: FloatTensor<Self>, b: FloatTensor<Self>, slope: f32) -> FloatTensor<Self> {
        match BiasReluBackward.prepare::<C>([z.node(), b.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let h = B::bias_leaky_relu(z.into_primitive(), b.into_primitive(), slope);
                prep.finish((h.clone(), Some(slope)), h)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::bias_leaky_relu(z.into_primitive(), b.into_primitive(), slope)),
        }
    }
}

impl BiasReluOps for CubeBackend {
    fn bias_leaky_relu(z: CubeTensor, b: CubeTensor, slope: f32) -> CubeTensor {
        leaky_forward(z, b, slope)
    }

    fn bias_relu(z: CubeTensor, b: CubeTensor) -> CubeTensor {
        let (z, b) = (readable(z), readable(b));
        let shape = z.meta.shape().clone();
        let n = shape[2];
        let h = empty_device_contiguous_dtype(z.client.clone(), z.device.clone(), shape.clone(), DType::F32);
        if shape.num_elements() == 0 {
            return h;
        }
        let (vector_size, units, cube_dim, cube_count) = geometry(&[&z, &b, &h], n);
        kernel::bias_relu_kernel::launch(
            &h.client.clone(),
            cube_count,
            cube_dim,
            vector_size,
            z.into_tensor_arg(),
            b.into_tensor_arg(),
            h.clone().into_tensor_arg(),
            units,
        );
        h
    }
}

/// The LeakyReLU forward's launch: `h` from `z` and `b`.
fn leaky_forward(z: CubeTensor, b: CubeTensor, slope: f32) -> CubeTensor {
    let (z, b) = (readable(z), readable(b));
    let shape = z.meta.shape().clone();
    let n = shape[2];
    let h = empty_device_contiguous_dtype(z.client.clone(), z.device.clone(), shape.clone(), DType::F32);
    if shape.num_elements() == 0 {
        return h;
    }
    let (vector_size, units, cube_dim, cube_count) = geometry(&[&z, &b, &h], n);
    kernel::bias_leaky_relu_kernel::launch(
        &h.client.clone(),
        cube_count,
        cube_dim,
        vector_size,
        z.into_tensor_arg(),
        b.into_tensor_arg(),
        h.clone().into_tensor_arg(),
        slope,
        units,
    );
    h
}

/// The LeakyReLU backward's launch: `dz` from `h` and `dh`.
fn leaky_backward(h: CubeTensor, dh: CubeTensor, slope: f32) -> CubeTensor {
    let (h, dh) = (readable(h), readable(dh));
    let shape = h.meta.shape().clone();
    assert_eq!(&shape, dh.meta.shape(), "leaky_relu_grad: h and dh share one shape");
    let n = shape[shape.len() - 1];
    let dz = empty_device_contiguous_dtype(h.client.clone(), h.device.clone(), shape.clone(), DType::F32);
    if shape.num_elements() == 0 {
        return dz;
    }
    let (vector_size, units, cube_dim, cube_count) = geometry(&[&h, &dh, &dz], n);
    kernel::leaky_relu_grad_kernel::launch(
        &dz.client.clone(),
        cube_count,
        cube_dim,
        vector_size,
        h.into_tensor_arg(),
        dh.into_tensor_arg(),
        dz.clone().into_tensor_arg(),
        slope,
        units,
    );
    dz
}

impl ReluGradOps for CubeBackend {
    fn leaky_relu_grad(h: CubeTensor, dh: CubeTensor, slope: f32) -> CubeTensor {
        leaky_backward(h, dh, slope)
    }

    fn relu_grad(h: CubeTensor, dh: CubeTensor) -> CubeTensor {
        let (h, dh) = (readable(h), readable(dh));
        let shape = h.meta.shape().clone();
        assert_eq!(&shape, dh.meta.shape(), "relu_grad: h and dh share one shape");
        let n = shape[shape.len() - 1];
        let dz = empty_device_contiguous_dtype(h.client.clone(), h.device.clone(), shape.clone(), DType::F32);
        if shape.num_elements() == 0 {
            return dz;
        }
        let (vector_size, units, cube_dim, cube_count) = geometry(&[&h, &dh, &dz], n);
        kernel::relu_grad_kernel::launch(
            &dz.client.clone(),
            cube_count,
            cube_dim,
            vector_size,
            h.into_tensor_arg(),
            dh.into_tensor_arg(),
            dz.clone().into_tensor_arg(),
            units,
        );
        dz
    }
}

mod kernel {
    use cubecl::prelude::*;

    offset_of!(at, &);
    offset_of!(at_mut, &mut);

    /// `h = max(z + b, 0)`, `b` broadcast over the rows of each slot (0 where `z + b <= 0`, as burn's `relu`:
    /// a NaN stays NaN).
    #[cube(launch)]
    pub fn bias_relu_kernel<N: Size>(z: &Tensor<Vector<f32, N>>, b: &Tensor<Vector<f32, N>>, h: &mut Tensor<Vector<f32, N>>, units: usize) {
        let i = ABSOLUTE_POS;
        if i >= units {
            terminate!();
        }
        let e = i * z.vector_size();
        let (m, n) = (z.shape(1), z.shape(2));
        let slot = e / (m * n);
        let col = e % n;
        let x = z[at(z, i)] + b[(slot * b.stride(0) + col * b.stride(2)) / b.vector_size()];
        let zero = Vector::new(0.0f32);
        let ih = at_mut(h, i);
        h[ih] = select_many(x.less_equal(&zero), zero, x);
    }

    /// `h = z + b`, times `slope` where it is below 0 (burn's `leaky_relu`: a NaN stays NaN).
    #[cube(launch)]
    pub fn bias_leaky_relu_kernel<N: Size>(
        z: &Tensor<Vector<f32, N>>,
        b: &Tensor<Vector<f32, N>>,
        h: &mut Tensor<Vector<f32, N>>,
        slope: f32,
        units: usize,
    ) {
        let i = ABSOLUTE_POS;
        if i >= units {
            terminate!();
        }
        let e = i * z.vector_size();
        let (m, n) = (z.shape(1), z.shape(2));
        let slot = e / (m * n);
        let col = e % n;
        let x = z[at(z, i)] + b[(slot * b.stride(0) + col * b.stride(2)) / b.vector_size()];
        let zero = Vector::new(0.0f32);
        let ih = at_mut(h, i);
        h[ih] = select_many(x.less_than(&zero), x * Vector::new(slope), x);
    }

    /// `dz = slope · dh` where `h < 0`, else `dh` (burn's gradient of `leaky_relu`).
    #[cube(launch)]
    pub fn leaky_relu_grad_kernel<N: Size>(
        h: &Tensor<Vector<f32, N>>,
        dh: &Tensor<Vector<f32, N>>,
        dz: &mut Tensor<Vector<f32, N>>,
        slope: f32,
        units: usize,
    ) {
        let i = ABSOLUTE_POS;
        if i >= units {
            terminate!();
        }
        let zero = Vector::new(0.0f32);
        let y = h[at(h, i)];
        let g = dh[at(dh, i)];
        let iz = at_mut(dz, i);
        dz[iz] = select_many(y.less_than(&zero), g * Vector::new(slope), g);
    }

    /// `dz = 0` where `h <= 0`, else `dh` (burn's `relu_backward`).
    #[cube(launch)]
    pub fn relu_grad_kernel<N: Size>(
        h: &Tensor<Vector<f32, N>>,
        dh: &Tensor<Vector<f32, N>>,
        dz: &mut Tensor<Vector<f32, N>>,
        units: usize,
    ) {
        let i = ABSOLUTE_POS;
        if i >= units {
            terminate!();
        }
        let zero = Vector::new(0.0f32);
        let y = h[at(h, i)];
        let iz = at_mut(dz, i);
        dz[iz] = select_many(y.less_equal(&zero), zero, dh[at(dh, i)]);
    }
}
