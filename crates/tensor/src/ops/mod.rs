//! Fused operations the models use in place of burn's compositions: the exact GELU, the
//! softmax, LayerNorm and multi-head attention, forward and backward, each one node of the
//! autodiff graph; and the linear layer, burn's own arithmetic with its products written
//! straight into their outputs on flex (`kernels::linear`).
//!
//! ```text
//! gelu(x)       = x Phi(x)                 d/dx = Phi(x) + x phi(x)
//! softmax(x)_i  = exp(x_i) / sum_k exp(x_k)   backward: y (g - sum(g y))
//! layer_norm(x) = gamma (x - mean) / sqrt(var + eps) + beta      over the last dimension
//! attention     = concat_h softmax(q_i k_j / sqrt(hd) over the keys query i sees) v
//! ```
//!
//! They run on every backend through [`FusedOps`], a burn backend extension: flex computes them
//! with the vectorised loops of `kernels` (`erf` within `4e-7`, so the GELU within `2e-7 |x|` of
//! its `f64` value), the other backends with their own operations. Same values on every thread
//! count: each output element depends on its own inputs (the softmax and LayerNorm on their own
//! row) only, and LayerNorm's parameter gradients are summed over the rows in order on one
//! thread. The attention (`kernels::attention`) reads the heads straight from `c_attn`'s projections,
//! multiplies with faer's products per batch element and head, and computes each batch
//! element on one task in a fixed order.
//!
//! The files, from the interface down:
//! - `fused_ops`: the [`FusedOps`] trait, each operation's default body from `composed`
//! - `composed`: each operation from a backend's own operations, the reference
//! - `flex`: flex's implementation, the `kernels` on contiguous `f32` tensors
//! - `autodiff`: the autodiff implementation, each operation one node of the graph
//! - `kernels`: the `f32` loops, one file per operation
//!
//! # Shapes
//! The GELU, softmax and LayerNorm: any shape, the output has the input's; the softmax and
//! LayerNorm run along the last dimension, LayerNorm's `gamma` and `beta` are
//! `[last dimension]`. The attention: see [`causal_attention`] and [`prefix_attention`].

/// A fused kernel's loop as the body of a [`pulp::WithSimd`] implementation on a struct of its
/// inputs, so that `Arch::new().dispatch(Name { .. })` runs it compiled for the widest vector
/// extensions the CPU has (AVX2 and FMA on x86-64): `dispatch` inlines `with_simd` into a
/// function compiled with them. A closure handed to `dispatch` would reach it through its
/// `FnOnce::call_once` shim, which LLVM may compile out of line for the baseline x86-64,
/// without the wider extensions; hence a struct per kernel.
macro_rules! simd_kernel {
    (
        $(#[$meta:meta])*
        struct $name:ident<'a> { $($(#[$field_meta:meta])* $field:ident: $ty:ty),* $(,)? }
        $body:block
    ) => {
        $(#[$meta])*
        struct $name<'a> {
            $($(#[$field_meta])* $field: $ty),*
        }

        impl pulp::WithSimd for $name<'_> {
            type Output = ();

            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) {
                let Self { $($field),* } = self;
                $body
            }
        }
    };
}

mod autodiff;
mod composed;
mod flex;
mod fused_ops;
mod kernels;

use burn::backend::Dispatch;
use burn::tensor::Tensor;

pub use fused_ops::{FusedOps, LinearNode};
pub use kernels::adam::AdamCoefficients;

/// The linear layer `x W + b`: burn's [`linear`](burn::tensor::module::linear), its values to
/// the last bit, with the products written straight into their outputs on flex (see
/// `kernels::linear`).
///
/// # Shapes
/// - x: `[.., d_in]`
/// - weight: `[d_in, d_out]`
/// - bias: `[d_out]`
/// - output: `[.., d_out]`
pub fn linear<const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Tensor<D> {
    if D < 2 {
        return burn::tensor::module::linear(x, weight, bias);
    }
    let (x, weight) = (x.into_dispatch(), weight.into_dispatch());
    Tensor::from_dispatch(match bias {
        Some(bias) => <Dispatch as FusedOps>::fused_linear_bias(x, weight, bias.into_dispatch()),
        None => <Dispatch as FusedOps>::fused_linear(x, weight),
    })
}

/// A [`Linear`](burn::nn::Linear) layer applied through [`linear`]: what its `forward` computes.
///
/// # Shapes
/// - x: `[.., d_in]`
/// - output: `[.., d_out]`
#[track_caller]
pub fn linear_layer<const D: usize>(layer: &burn::nn::Linear, x: Tensor<D>) -> Tensor<D> {
    let weight = layer.weight.val();
    let [d_in, _] = weight.dims();
    assert_eq!(
        x.dims()[D - 1],
        d_in,
        "a linear layer of {d_in} inputs applied to {:?}",
        x.dims()
    );
    linear(x, weight, layer.bias.as_ref().map(|b| b.val()))
}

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

/// Causal multi-head self-attention (GPT-2's) read from `c_attn`'s projections: token `i`
/// attends to tokens `0..=i`, `softmax(q k^T / sqrt(head_dim)) v` per head.
///
/// # Shapes
/// - qkv: `[batch, tokens, 3 d]` (queries, keys, values; head `h` at columns `h head_dim..`
///   of each)
/// - output: `[batch, tokens, d]`, the heads concatenated
pub fn causal_attention(qkv: Tensor<3>, n_head: usize) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_causal_attention(
        qkv.into_dispatch(),
        n_head,
    ))
}

/// Multi-head attention of each query over the first `prefixes[i]` context tokens and
/// itself (never over the other queries): the same numbers as query `i` placed after those
/// tokens in a causal pass.
///
/// # Shapes
/// - query_qkv: `[batch, queries, 3 d]`, `c_attn`'s projections of the queries
/// - context_qkv: `[batch, context, 3 d]`, those of the context tokens
/// - prefixes: one per query, each at most `context`
/// - output: `[batch, queries, d]`
pub fn prefix_attention(
    query_qkv: Tensor<3>,
    context_qkv: Tensor<3>,
    prefixes: &[usize],
    n_head: usize,
) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_prefix_attention(
        query_qkv.into_dispatch(),
        context_qkv.into_dispatch(),
        prefixes.to_vec(),
        n_head,
    ))
}

/// One Adam step after the first: the new parameter and moments from the parameter, its
/// gradient and the moments, the arithmetic of burn's `Adam` in one pass (see
/// [`crate::FusedAdam`]).
///
/// # Shapes
/// - param, grad, moment_1, moment_2: one shape; the outputs have it
pub fn adam_step<const D: usize>(
    param: Tensor<D>,
    grad: Tensor<D>,
    moment_1: Tensor<D>,
    moment_2: Tensor<D>,
    coefficients: AdamCoefficients,
) -> (Tensor<D>, Tensor<D>, Tensor<D>) {
    let (param, moment_1, moment_2) = <Dispatch as FusedOps>::fused_adam_step(
        param.into_dispatch(),
        grad.into_dispatch(),
        moment_1.into_dispatch(),
        moment_2.into_dispatch(),
        coefficients,
    );
    (
        Tensor::from_dispatch(param),
        Tensor::from_dispatch(moment_1),
        Tensor::from_dispatch(moment_2),
    )
}
