//! qpa's GPU-only ops: hand-written CubeCL kernels, and cuBLAS for the networks' matmuls on CUDA.
//!
//! Each kernel does in one launch what a chain of burn's generic ops does in several, and each has a
//! `qpa bench --micro` row that runs it beside that chain on the same device, with the largest difference
//! between the two (the generic chain is the reference).
//!
//! - [`masked_adam`]: one Adam step of one batched parameter tensor `[slots, ..]` where every slot (a run,
//!   or a run's ensemble member) has its own bias-corrected step size and may sit the step out. qpa-learn's
//!   `MaskedAdam` writes the same step as seven element-wise ops (unscale, two moment updates, square root,
//!   division, product, subtraction), which burn's fusion merges as far as it can.
//! - [`inplace`]: the Adam step, Polyak averaging and a copy, each writing into the buffer of the tensor it
//!   is given, for a captured update whose state must stay where the graph recorded it.
//! - [`graph`] (feature `cuda`): CUDA graphs of burn's CUDA device (record once, replay as one dispatch).
//! - [`cublas`] (feature `cuda`): batched matmuls and their gradients through cuBLAS on burn's CUDA device,
//!   in place of cubecl's matmul; `qpa bench --matmul-scan` checks them against float64 on the host.
//! - [`relu`] (feature `cuda`): a hidden layer's bias and ReLU in one kernel, its backward in one more
//!   (with [`cublas::linear_relu`], the bias and ReLU in the product's epilogue); `qpa bench --check-cpu`
//!   compares the update they run in against the CPU backend's.

/// `$name(t, i)`: where vector `i` of the row-major order lies in `t`'s own layout (its strides, in
/// vectors); the tensors of one launch share a shape, not a layout. Made for `&` and `&mut` tensors.
macro_rules! offset_of {
    ($name:ident, $($reference:tt)+) => {
        #[cube]
        fn $name<N: Size>(t: $($reference)+ Tensor<Vector<f32, N>>, i: usize) -> usize {
            let rank = t.rank();
            let mut rest = i * t.vector_size();
            let mut offset = 0;
            for k in 0..rank {
                let d = rank - k - 1;
                let n = t.shape(d);
                offset += (rest % n) * t.stride(d);
                rest /= n;
            }
            offset / t.vector_size()
        }
    };
}

mod adam;
#[cfg(feature = "cuda")]
pub mod cublas;
#[cfg(feature = "cuda")]
pub mod graph;
pub mod inplace;
#[cfg(feature = "cuda")]
pub mod relu;

pub use adam::{AdamScalars, AdamSlots, masked_adam, runs_on};
