//! Fused operations the models use in place of burn's compositions: the exact GELU, the
//! softmax and LayerNorm, forward and backward, each one node of the autodiff graph.
//!
//! ```text
//! gelu(x)       = x Phi(x)                 d/dx = Phi(x) + x phi(x)
//! softmax(x)_i  = exp(x_i) / sum_k exp(x_k)   backward: y (g - sum(g y))
//! layer_norm(x) = gamma (x - mean) / sqrt(var + eps) + beta      over the last dimension
//! ```
//!
//! They run on every backend through [`FusedOps`], a burn backend extension: flex computes them
//! with the vectorised loops of `simd` (`erf` within `4e-7`, so the GELU within `2e-7 |x|` of
//! its `f64` value), the other backends with their own operations. Same values on every thread
//! count: each output element depends on its own inputs (the softmax and LayerNorm on their own
//! row) only, and LayerNorm's parameter gradients are summed over the rows in order on one
//! thread.
//!
//! # Shapes
//! Any shape; the output has the input's. The softmax and LayerNorm run along the last
//! dimension, LayerNorm's `gamma` and `beta` are `[last dimension]`.

mod extension;
mod simd;

use burn::backend::Dispatch;
use burn::tensor::Tensor;

pub use extension::FusedOps;

/// The exact GELU, `x Phi(x)` with `Phi` the standard normal distribution function.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_gelu(x.into_dispatch()))
}

/// The softmax along the last dimension.
pub fn softmax_last<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_softmax(
        x.into_dispatch(),
        D - 1,
    ))
}

/// LayerNorm over the last dimension: `gamma (x - mean) / sqrt(var + epsilon) + beta`, with the
/// biased variance.
///
/// # Shapes
/// - x: `[..., n]`
/// - gamma, beta: `[n]`
pub fn layer_norm<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_layer_norm(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        epsilon,
    ))
}
