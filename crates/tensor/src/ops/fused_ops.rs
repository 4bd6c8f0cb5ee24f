//! [`FusedOps`]: the fused operations as a burn backend extension.
//!
//! Each operation has a default body built from the backend's own operations (`composed`),
//! which every backend but flex keeps; flex runs the loops of `kernels` on contiguous `f32`
//! tensors and the default otherwise (`flex`). On an autodiff device each operation is one
//! node whose backward pass calls the fused backward of the inner backend (`autodiff`),
//! instead of one node per elementary operation (burn records its softmax as five and its
//! LayerNorm as a dozen, and recomputes `exp` in the backward pass of its `exp`). The linear
//! layer is the exception: burn's arithmetic exactly, recorded as burn records it unless the
//! backend's [`LinearNode::linear_as_one_node`] takes the operands, as flex's does for weights
//! its products read in place (the same values).

// ndarray is kept on purpose (see `BackendKind::Ndarray`), and the extension names it.
#![allow(deprecated)]

use burn::backend::NdArray;
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, TensorMetadata, backend_extension};

use super::composed::{
    causal_prefixes, composed_adam_step, composed_attention, composed_attention_backward,
    composed_layer_norm_backward, composed_linear, composed_softmax_backward,
};
use super::kernels::adam::AdamCoefficients;

/// The fused operations (see the module's documentation).
#[backend_extension(Flex, NdArray, Cube: cfg(any(feature = "wgpu", feature = "cuda")), Autodiff)]
pub trait FusedOps: Backend + LinearNode {
    /// The exact GELU, `x Phi(x)`.
    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::gelu(x)
    }

    /// `grad gelu'(x)`.
    fn fused_gelu_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::gelu_backward(x, grad)
    }

    /// The softmax along `dim`.
    fn fused_softmax(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        Self::softmax(x, dim)
    }

    /// The softmax's backward pass along `dim`, `y (g - sum_dim(g y))`, from its output `y`.
    fn fused_softmax_backward(
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        dim: usize,
    ) -> FloatTensor<Self> {
        composed_softmax_backward::<Self>(output, grad, dim)
    }

    /// LayerNorm over the last dimension, `gamma x^ + beta`.
    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        Self::layer_norm(x, gamma, Some(beta), epsilon)
    }

    /// LayerNorm's backward pass: the gradients at `x`, `gamma` and `beta` from the gradient
    /// `grad` at the output (the formulas are `kernels::layer_norm::backward`'s).
    fn fused_layer_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        composed_layer_norm_backward::<Self>(x, gamma, grad, epsilon)
    }

    /// Causal multi-head self-attention read from `c_attn`'s projections: token `i` attends
    /// to tokens `0..=i` (the formulas are those of `kernels::attention`).
    ///
    /// # Shapes
    /// - qkv: `[batch, tokens, 3 d]`
    /// - output: `[batch, tokens, d]`, the heads concatenated
    fn fused_causal_attention(qkv: FloatTensor<Self>, n_head: usize) -> FloatTensor<Self> {
        let tokens = qkv.shape()[1];
        composed_attention::<Self>(qkv, None, &causal_prefixes(tokens), n_head)
    }

    /// The causal attention's backward pass: the gradient at `qkv` from `grad` at the output.
    fn fused_causal_attention_backward(
        qkv: FloatTensor<Self>,
        n_head: usize,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let tokens = qkv.shape()[1];
        composed_attention_backward::<Self>(qkv, None, causal_prefixes(tokens), n_head, grad).0
    }

    /// Multi-head attention of query tokens over the first `prefixes[i]` context tokens and
    /// themselves, never over the other queries, read from `c_attn`'s projections of both.
    ///
    /// # Shapes
    /// - query_qkv: `[batch, queries, 3 d]`
    /// - context_qkv: `[batch, context, 3 d]`, `prefixes[i] <= context`
    /// - output: `[batch, queries, d]`
    fn fused_prefix_attention(
        query_qkv: FloatTensor<Self>,
        context_qkv: FloatTensor<Self>,
        prefixes: Vec<usize>,
        n_head: usize,
    ) -> FloatTensor<Self> {
        composed_attention::<Self>(query_qkv, Some(context_qkv), &prefixes, n_head)
    }

    /// The prefix attention's backward pass: the gradients at `query_qkv` and `context_qkv`.
    fn fused_prefix_attention_backward(
        query_qkv: FloatTensor<Self>,
        context_qkv: FloatTensor<Self>,
        prefixes: Vec<usize>,
        n_head: usize,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (d_query, d_context) = composed_attention_backward::<Self>(
            query_qkv,
            Some(context_qkv),
            prefixes,
            n_head,
            grad,
        );
        (
            d_query,
            d_context.expect("a context was given, so it has a gradient"),
        )
    }

    /// The linear layer `x W + b`: burn's `linear`, as it records it (`composed_linear`); on
    /// an autodiff device over flex one node whose products write straight into their
    /// outputs (`kernels::linear`), the same values.
    ///
    /// # Shapes
    /// - x: `[.., d_in]`, weight: `[d_in, d_out]`, bias: `[d_out]`
    /// - output: `[.., d_out]`
    fn fused_linear_bias(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        composed_linear::<Self>(x, weight, Some(bias))
    }

    /// The linear layer without a bias, `x W`.
    fn fused_linear(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        composed_linear::<Self>(x, weight, None)
    }

    /// The linear layer's gradient at its input, `g W^T` (the fused node's, which runs on
    /// flex only; elsewhere burn's formula).
    fn fused_linear_x_backward(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        <Self as ModuleOps<Self>>::linear_x_backward(weight, grad)
    }

    /// The linear layer's gradient at its weight, `x^T g` summed over every row.
    fn fused_linear_weight_backward(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        <Self as ModuleOps<Self>>::linear_weight_backward(x, grad)
    }

    /// The linear layer's gradient at its bias, `g` summed over every row.
    fn fused_linear_bias_backward(grad: FloatTensor<Self>) -> FloatTensor<Self> {
        <Self as ModuleOps<Self>>::linear_bias_backward(grad)
    }

    /// One Adam step after the first, from the parameter, its gradient and the two moments:
    /// the new parameter and moments (the formula is `kernels::adam::step`'s, in the same
    /// operations as burn's `Adam`).
    fn fused_adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        coefficients: AdamCoefficients,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        composed_adam_step::<Self>(param, grad, moment_1, moment_2, coefficients)
    }
}

impl FusedOps for NdArray {}

#[cfg(any(feature = "wgpu", feature = "cuda"))]
impl FusedOps for burn::backend::Cube {}

/// How a backend records the linear layer on an autodiff device: as burn records it, or as one
/// node whose backward pass calls [`FusedOps::fused_linear_x_backward`] and its siblings. The
/// values are the same either way; the node pays where the backend's products write straight
/// into their outputs (flex's `kernels::linear`).
pub trait LinearNode: Backend {
    /// Whether the layer on these operands is one node; burn's recording by default.
    fn linear_as_one_node(
        _x: &FloatTensor<Self>,
        _weight: &FloatTensor<Self>,
        _bias: Option<&FloatTensor<Self>>,
    ) -> bool {
        false
    }
}

impl LinearNode for NdArray {}

#[cfg(any(feature = "wgpu", feature = "cuda"))]
impl LinearNode for burn::backend::Cube {}

impl LinearNode for burn::backend::Dispatch {}

impl<B: Backend, C: burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy> LinearNode
    for burn::backend::Autodiff<B, C>
{
}
