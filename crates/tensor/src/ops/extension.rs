//! [`FusedOps`]: the fused operations as a burn backend extension.
//!
//! Each operation has a default body built from the backend's own operations, which every
//! backend but flex keeps; flex runs the loops of [`super::simd`] on contiguous `f32` tensors
//! (and the default otherwise). On an autodiff device each operation is one node whose backward
//! pass calls the fused backward of the inner backend, instead of one node per elementary
//! operation (burn records its softmax as five and its LayerNorm as a dozen, and recomputes
//! `exp` in the backward pass of its `exp`). The linear layer is the exception: burn's
//! arithmetic exactly, recorded as burn records it on every backend but flex, and on flex as
//! one node whose products are `super::linear`'s (the same values).

// ndarray is kept on purpose (see `BackendKind::Ndarray`), and the extension names it.
#![allow(deprecated)]

use std::any::TypeId;

use burn::backend::NdArray;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::{ActivationOps, FloatTensorOps, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, Flex, TensorMetadata, backend_extension};
use burn::tensor::{DType, Shape, Slice, TensorData};

use super::linear::{Layout, Matrix};
use super::{attention, linear, simd};
use simd::AdamCoefficients;

/// The fused operations (see the module's documentation).
#[backend_extension(Flex, NdArray, Cube: cfg(feature = "wgpu"), Autodiff)]
pub trait FusedOps: Backend {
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
    /// `grad` at the output (the formulas are `simd::layer_norm_backward`'s).
    fn fused_layer_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        composed_layer_norm_backward::<Self>(x, gamma, grad, epsilon)
    }

    /// Causal multi-head self-attention read from `c_attn`'s projections: token `i` attends
    /// to tokens `0..=i` (the formulas are those of `super::attention`).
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
    /// outputs (`super::linear`), the same values.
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
    /// the new parameter and moments (the formula is `simd::adam_step`'s, in the same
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

#[cfg(feature = "wgpu")]
impl FusedOps for burn::backend::Cube {}

/// burn's `linear` from `B`'s own operations, as burn 0.22 runs it on every backend (its
/// default `ModuleOps::linear`, which the dispatch backend records as these operations): one
/// product over every row where burn's `MatmulTransformPolicy` folds the batches into the
/// rows, else the weight broadcast over the batch; the bias added after.
fn composed_linear<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
) -> FloatTensor<B> {
    let shape = x.shape();
    let dims = shape.num_dims();
    let d_out = weight.shape()[1];
    // A reshape where the shape changes (burn's own reshapes are skipped where it would not).
    let reshape = |tensor: FloatTensor<B>, to: Shape| {
        if tensor.shape() == to {
            tensor
        } else {
            B::float_reshape(tensor, to)
        }
    };
    // `[1.., n]` of `dims` dimensions.
    let leading = |tensor: FloatTensor<B>| {
        let inner = tensor.shape();
        let ones = dims.saturating_sub(inner.num_dims());
        let new: Vec<usize> = std::iter::repeat_n(1, ones)
            .chain(inner.iter().copied())
            .collect();
        reshape(tensor, Shape::from(new))
    };
    match Layout::of(&shape, d_out) {
        Layout::Folded { rows } => {
            let x = reshape(x, Shape::new([rows, shape[dims - 1]]));
            let mut output = B::float_matmul(x, weight);
            if let Some(bias) = bias {
                output = B::float_add(output, B::float_reshape(bias, Shape::new([1, d_out])));
            }
            reshape(output, with_last(&shape, d_out))
        }
        Layout::Batched { .. } => {
            let output = B::float_matmul(x, leading(weight));
            match bias {
                Some(bias) => B::float_add(output, leading(bias)),
                None => output,
            }
        }
    }
}

/// One Adam step from `B`'s own operations, those of burn's `Adam` in its order.
fn composed_adam_step<B: Backend>(
    param: FloatTensor<B>,
    grad: FloatTensor<B>,
    moment_1: FloatTensor<B>,
    moment_2: FloatTensor<B>,
    c: AdamCoefficients,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let moment_1 = B::float_add(
        B::float_mul_scalar(moment_1, c.beta_1.into()),
        B::float_mul_scalar(grad.clone(), (1.0 - c.beta_1).into()),
    );
    let moment_2 = B::float_add(
        B::float_mul_scalar(moment_2, c.beta_2.into()),
        B::float_mul_scalar(
            B::float_powi_scalar(grad, 2.into()),
            (1.0 - c.beta_2).into(),
        ),
    );
    let update = B::float_div(
        B::float_mul_scalar(moment_1.clone(), c.correction.into()),
        B::float_add_scalar(B::float_sqrt(moment_2.clone()), c.epsilon.into()),
    );
    let param = B::float_sub(param, B::float_mul_scalar(update, c.learning_rate.into()));
    (param, moment_1, moment_2)
}

/// The softmax's backward pass from `B`'s own operations.
fn composed_softmax_backward<B: Backend>(
    output: FloatTensor<B>,
    grad: FloatTensor<B>,
    dim: usize,
) -> FloatTensor<B> {
    let weighted = B::float_sum_dim(B::float_mul(grad.clone(), output.clone()), dim);
    B::float_mul(output, B::float_sub(grad, weighted))
}

/// LayerNorm's backward pass from `B`'s own operations.
fn composed_layer_norm_backward<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    grad: FloatTensor<B>,
    epsilon: f64,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let shape = x.shape();
    let n = shape[shape.num_dims() - 1];
    let rows = shape.num_elements() / n;
    let flat = |t: FloatTensor<B>| B::float_reshape(t, Shape::new([rows, n]));
    let (x, grad) = (flat(x), flat(grad)); // [rows, n]
    let mean = B::float_mean_dim(x.clone(), 1); // [rows, 1]
    let centered = B::float_sub(x, mean);
    let var = B::float_mean_dim(B::float_mul(centered.clone(), centered.clone()), 1);
    let rstd = B::float_recip(B::float_sqrt(B::float_add_scalar(var, epsilon.into())));
    let xhat = B::float_mul(centered, rstd.clone()); // [rows, n]
    let dgamma = B::float_sum_dim(B::float_mul(grad.clone(), xhat.clone()), 0); // [1, n]
    let dbeta = B::float_sum_dim(grad.clone(), 0); // [1, n]
    let dxhat = B::float_mul(grad, B::float_reshape(gamma, Shape::new([1, n])));
    let mean_dxhat = B::float_mean_dim(dxhat.clone(), 1);
    let mean_dxhat_xhat = B::float_mean_dim(B::float_mul(dxhat.clone(), xhat.clone()), 1);
    let centered_dxhat = B::float_sub(dxhat, mean_dxhat);
    let dx = B::float_mul(
        rstd,
        B::float_sub(centered_dxhat, B::float_mul(xhat, mean_dxhat_xhat)),
    );
    (
        B::float_reshape(dx, shape),
        B::float_reshape(dgamma, Shape::new([n])),
        B::float_reshape(dbeta, Shape::new([n])),
    )
}

/// The prefixes of causal self-attention over `tokens` tokens: token `i` sees the `i` before it.
fn causal_prefixes(tokens: usize) -> Vec<usize> {
    (0..tokens).collect()
}

/// The fused attention from `B`'s own operations: the scores of the visible context keys
/// (masked with `-inf`) and of the query's own key, one softmax, the weighted values.
/// `context_qkv` `None`: the context is the queries' own tokens (causal with
/// [`causal_prefixes`]).
fn composed_attention<B: Backend>(
    query_qkv: FloatTensor<B>,
    context_qkv: Option<FloatTensor<B>>,
    prefixes: &[usize],
    n_head: usize,
) -> FloatTensor<B> {
    let shape = query_qkv.shape();
    let (batch, queries, d) = (shape[0], shape[1], shape[2] / 3);
    let head_dim = d / n_head;
    let device = query_qkv.device();
    // Part 0 (queries), 1 (keys) or 2 (values) as `[batch, n_head, tokens, head_dim]`.
    let heads = |qkv: &FloatTensor<B>, part: usize| {
        let tokens = qkv.shape()[1];
        let columns = Slice::new((part * d) as isize, Some(((part + 1) * d) as isize), 1);
        let part = B::float_slice(qkv.clone(), &[Slice::full(), Slice::full(), columns]);
        let part = B::float_reshape(part, Shape::new([batch, tokens, n_head, head_dim]));
        B::float_swap_dims(part, 1, 2)
    };
    let scale = (head_dim as f64).sqrt().recip();
    let query = B::float_mul_scalar(heads(&query_qkv, 0), scale.into());
    let (self_key, self_value) = (heads(&query_qkv, 1), heads(&query_qkv, 2));
    let context = context_qkv.unwrap_or_else(|| query_qkv.clone());
    // Keys past the longest prefix are visible to no query: the products stop before them
    // (certification's queries at a short prefix of a long cached context, on wgpu).
    let context_tokens = attention::visible_keys(prefixes).min(context.shape()[1]);
    let context = if context_tokens < context.shape()[1] {
        let visible = Slice::new(0, Some(context_tokens as isize), 1);
        B::float_slice(context, &[Slice::full(), visible, Slice::full()])
    } else {
        context
    };
    let attended = if context_tokens == 0 {
        // The softmax of the query's own score alone is 1.
        self_value
    } else {
        let key = heads(&context, 1);
        let value = heads(&context, 2);
        let scores = B::float_matmul(query.clone(), B::float_swap_dims(key, 2, 3)); // [b, h, q, c]
        let mask: Vec<f32> = prefixes
            .iter()
            .flat_map(|&p| {
                (0..context_tokens).map(move |k| if k < p { 0.0 } else { f32::NEG_INFINITY })
            })
            .collect();
        let mask = B::float_from_data(
            TensorData::new(mask, [1, 1, queries, context_tokens]),
            &device,
        );
        let scores = B::float_add(scores, mask);
        let self_score = B::float_sum_dim(B::float_mul(query, self_key), 3); // [b, h, q, 1]
        let weights = B::softmax(B::float_cat(vec![scores, self_score], 3), 3); // [b, h, q, c + 1]
        let last = |range: std::ops::Range<usize>| {
            let dims = Slice::new(range.start as isize, Some(range.end as isize), 1);
            B::float_slice(
                weights.clone(),
                &[Slice::full(), Slice::full(), Slice::full(), dims],
            )
        };
        let context_weights = last(0..context_tokens);
        let self_weight = last(context_tokens..context_tokens + 1);
        B::float_add(
            B::float_matmul(context_weights, value),
            B::float_mul(self_weight, self_value),
        ) // [b, h, q, hd]
    };
    B::float_reshape(
        B::float_swap_dims(attended, 1, 2),
        Shape::new([batch, queries, d]),
    )
}

/// [`composed_attention`]'s gradients at its inputs, from `grad` at its output: the composed
/// forward pass run on `Autodiff<B>` and differentiated.
fn composed_attention_backward<B: Backend>(
    query_qkv: FloatTensor<B>,
    context_qkv: Option<FloatTensor<B>>,
    prefixes: Vec<usize>,
    n_head: usize,
    grad: FloatTensor<B>,
) -> (FloatTensor<B>, Option<FloatTensor<B>>) {
    type A<B> = Autodiff<B>;
    let leaf = |t: FloatTensor<B>| A::<B>::float_set_require_grad(A::<B>::from_inner(t), true);
    let query = leaf(query_qkv.clone());
    let context = context_qkv.clone().map(leaf);
    let out = composed_attention::<A<B>>(query.clone(), context.clone(), &prefixes, n_head);
    let objective = A::<B>::float_sum(A::<B>::float_mul(out, A::<B>::from_inner(grad)));
    let grads = A::<B>::backward(objective);
    let or_zeros = |tensor: &FloatTensor<A<B>>, like: FloatTensor<B>| {
        A::<B>::grad(tensor, &grads).unwrap_or_else(|| B::float_mul_scalar(like, 0.0.into()))
    };
    let d_query = or_zeros(&query, query_qkv);
    let d_context = context.map(|c| or_zeros(&c, context_qkv.expect("given with context")));
    (d_query, d_context)
}

/// The sizes of an attention over `[batch, tokens, 3 d]` projections, where they fit one
/// (`3 d` divisible by 3 and `d` by `n_head`, one batch for query and context, a prefix per
/// query and none past the context).
fn attention_shape(
    query_qkv: &FlexTensor,
    context_qkv: Option<&FlexTensor>,
    prefixes: &[usize],
    n_head: usize,
) -> Option<attention::AttentionShape> {
    let query = query_qkv.shape();
    let context = context_qkv.map_or_else(|| query.clone(), |c| c.shape());
    if query.num_dims() != 3 || context.num_dims() != 3 || n_head == 0 {
        return None;
    }
    let width = query[2];
    let fits = width.is_multiple_of(3)
        && (width / 3).is_multiple_of(n_head)
        && context[2] == width
        && context[0] == query[0]
        && prefixes.len() == query[1]
        && prefixes.iter().all(|&p| p <= context[1]);
    fits.then(|| attention::AttentionShape {
        batch: query[0],
        queries: query[1],
        context: context[1],
        n_head,
        head_dim: width / 3 / n_head,
    })
}

/// The contiguous `f32` values of a flex tensor (copied into place when it is a strided view),
/// or the tensor back when it holds another type.
fn contiguous_f32(tensor: FlexTensor) -> Result<FlexTensor, FlexTensor> {
    if tensor.dtype() != DType::F32 {
        return Err(tensor);
    }
    Ok(if tensor.as_slice::<f32>().is_some() {
        tensor
    } else {
        tensor.to_contiguous()
    })
}

/// The values of a tensor [`contiguous_f32`] returned.
fn values(tensor: &FlexTensor) -> &[f32] {
    tensor
        .as_slice::<f32>()
        .expect("contiguous_f32 returns contiguous f32 tensors")
}

/// The contiguous values of an `f32` tensor (checked by the caller).
fn f32_contiguous(tensor: FlexTensor) -> FlexTensor {
    contiguous_f32(tensor).unwrap_or_else(|_| unreachable!("the caller checked the dtype"))
}

/// `shape` with its last dimension `last`.
fn with_last(shape: &Shape, last: usize) -> Shape {
    let mut shape = shape.clone();
    *shape.last_mut().expect("a shape with dimensions") = last;
    shape
}

/// A flex tensor of `shape` holding `values`.
fn flex_tensor(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// `kernel(a, b, out)` over two `f32` tensors of one shape, or both back where they are not.
fn zip_f32(
    a: FlexTensor,
    b: FlexTensor,
    kernel: impl FnOnce(&[f32], &[f32], &mut [f32]),
) -> Result<FlexTensor, Box<(FlexTensor, FlexTensor)>> {
    if a.shape() != b.shape() {
        return Err(Box::new((a, b)));
    }
    let (a, b) = match (contiguous_f32(a), contiguous_f32(b)) {
        (Ok(a), Ok(b)) => (a, b),
        (a, b) => return Err(Box::new((a.unwrap_or_else(|t| t), b.unwrap_or_else(|t| t)))),
    };
    let mut out = vec![0.0; values(&a).len()];
    kernel(values(&a), values(&b), &mut out);
    Ok(flex_tensor(out, a.shape()))
}

/// A flex tensor's contiguous `f32` values that can be written in place: its own storage
/// when it holds exactly them and no other tensor shares it, else a copy (`contiguous_f32`'s
/// error when it holds another type).
fn writable_f32(tensor: FlexTensor) -> Result<FlexTensor, FlexTensor> {
    let tensor = contiguous_f32(tensor)?;
    let whole = tensor.layout().contiguous_offsets() == Some((0, tensor.shape().num_elements()))
        && tensor.is_unique();
    Ok(if whole {
        tensor
    } else {
        flex_tensor(values(&tensor).to_vec(), tensor.shape())
    })
}

/// The values of a tensor [`writable_f32`] returned, to write.
fn values_mut(tensor: &mut FlexTensor) -> &mut [f32] {
    let n = tensor.shape().num_elements();
    &mut tensor.storage_mut::<f32>()[..n]
}

/// A 2-D `f32` flex tensor as a [`Matrix`] of its storage, strides as they are (burn hands
/// `gemm` a strided view as it is), or `None` where its strides are negative.
fn matrix(tensor: &FlexTensor) -> Option<Matrix<'_>> {
    let shape = tensor.shape();
    let strides = tensor.layout().strides();
    let (row_stride, col_stride) = (
        usize::try_from(strides[0]).ok()?,
        usize::try_from(strides[1]).ok()?,
    );
    let values = &tensor.storage::<f32>()[tensor.layout().start_offset()..];
    Some(Matrix {
        values,
        rows: shape[0],
        cols: shape[1],
        row_stride,
        col_stride,
    })
}

/// Whether the fused linear layer takes these operands: `f32`, an input of rows, a
/// `[d_in, d_out]` weight, a `[d_out]` bias.
fn linear_operands_fit<T: TensorMetadata>(x: &T, weight: &T, bias: Option<&T>) -> bool {
    let (shape, weight_shape) = (x.shape(), weight.shape());
    let dims = shape.num_dims();
    dims >= 2
        && weight_shape.num_dims() == 2
        && weight_shape[0] == shape[dims - 1]
        && bias.is_none_or(|b| b.shape() == Shape::new([weight_shape[1]]))
        && [Some(x), Some(weight), bias]
            .into_iter()
            .flatten()
            .all(|t| t.dtype() == DType::F32)
}

/// Whether flex runs the fused linear layer on these operands: they fit, and the weight's
/// strides are non-negative.
fn linear_fits(x: &FlexTensor, weight: &FlexTensor, bias: Option<&FlexTensor>) -> bool {
    linear_operands_fit(x, weight, bias) && weight.layout().strides().iter().all(|&s| s >= 0)
}

/// [`FusedOps::fused_linear_bias`] on flex, or without the bias [`FusedOps::fused_linear`].
fn flex_linear(x: FlexTensor, weight: FlexTensor, bias: Option<FlexTensor>) -> FlexTensor {
    if !linear_fits(&x, &weight, bias.as_ref()) {
        return composed_linear::<Flex>(x, weight, bias);
    }
    let shape = x.shape();
    let d_out = weight.shape()[1];
    let x = f32_contiguous(x);
    let weight = matrix(&weight).expect("linear_fits checked the strides");
    let mut out = linear::forward(values(&x), Layout::of(&shape, d_out), weight);
    if let Some(bias) = bias {
        linear::add_bias(&mut out, values(&f32_contiguous(bias)));
    }
    flex_tensor(out, with_last(&shape, d_out))
}

/// The sum of `tensor` over its dimensions `0..dims - keep` of size other than 1, as burn
/// sums the gradient of an operand broadcast over them (one `sum_dim`, or one `sum_dims`),
/// then reshaped to `shape`.
fn sum_broadcast(tensor: FlexTensor, keep: usize, shape: Shape) -> FlexTensor {
    let tensor_shape = tensor.shape();
    let summed: Vec<usize> = (0..tensor_shape.num_dims() - keep)
        .filter(|&i| tensor_shape[i] != 1)
        .collect();
    let tensor = match summed.as_slice() {
        [] => tensor,
        [dim] => Flex::float_sum_dim(tensor, *dim),
        dims => Flex::float_sum_dims(tensor, dims),
    };
    Flex::float_reshape(tensor, shape)
}

impl FusedOps for Flex {
    fn fused_adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        coefficients: AdamCoefficients,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let shape = param.shape();
        let same = grad.shape() == shape && moment_1.shape() == shape && moment_2.shape() == shape;
        match (
            writable_f32(param),
            contiguous_f32(grad),
            writable_f32(moment_1),
            writable_f32(moment_2),
        ) {
            (Ok(mut param), Ok(grad), Ok(mut moment_1), Ok(mut moment_2)) if same => {
                simd::adam_step(
                    values_mut(&mut param),
                    values(&grad),
                    values_mut(&mut moment_1),
                    values_mut(&mut moment_2),
                    coefficients,
                );
                (param, moment_1, moment_2)
            }
            (param, grad, moment_1, moment_2) => {
                let back = |t: Result<FlexTensor, FlexTensor>| t.unwrap_or_else(|t| t);
                composed_adam_step::<Self>(
                    back(param),
                    back(grad),
                    back(moment_1),
                    back(moment_2),
                    coefficients,
                )
            }
        }
    }

    fn fused_linear_bias(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        flex_linear(x, weight, Some(bias))
    }

    fn fused_linear(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        flex_linear(x, weight, None)
    }

    fn fused_linear_x_backward(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let shape = grad.shape();
        let [d_in, d_out] = [weight.shape()[0], weight.shape()[1]];
        let x_shape = with_last(&shape, d_in);
        let Some(matrix) = matrix(&weight) else {
            return <Self as ModuleOps<Self>>::linear_x_backward(weight, grad);
        };
        let grad = f32_contiguous(grad);
        let out = linear::input_gradient(values(&grad), Layout::of(&x_shape, d_out), matrix);
        flex_tensor(out, x_shape)
    }

    fn fused_linear_weight_backward(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (x_shape, grad_shape) = (x.shape(), grad.shape());
        let dims = x_shape.num_dims();
        let [d_in, d_out] = [x_shape[dims - 1], grad_shape[dims - 1]];
        let layout = Layout::of(&x_shape, d_out);
        let (x, grad) = (f32_contiguous(x), f32_contiguous(grad));
        let out = linear::weight_gradients(values(&x), values(&grad), layout, [d_in, d_out]);
        match layout {
            Layout::Folded { .. } => flex_tensor(out, Shape::new([d_in, d_out])),
            Layout::Batched { .. } => {
                // `[batch dims.., d_in, d_out]`, summed over the batch as burn sums the gradient
                // of the weight it broadcast.
                let mut per_batch = with_last(&x_shape, d_out);
                per_batch[dims - 2] = d_in;
                sum_broadcast(flex_tensor(out, per_batch), 2, Shape::new([d_in, d_out]))
            }
        }
    }

    fn fused_linear_bias_backward(grad: FloatTensor<Self>) -> FloatTensor<Self> {
        let shape = grad.shape();
        let dims = shape.num_dims();
        let d_out = shape[dims - 1];
        // The layout needs the input's batch and rows only, which the gradient shares; burn
        // sums the gradient of a folded product's bias as `[rows, d_out]`.
        let grad = match Layout::of(&shape, d_out) {
            Layout::Folded { rows } => Flex::float_reshape(grad, Shape::new([rows, d_out])),
            Layout::Batched { .. } => grad,
        };
        sum_broadcast(grad, 1, Shape::new([d_out]))
    }

    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match contiguous_f32(x) {
            Ok(x) => {
                let mut out = vec![0.0; values(&x).len()];
                simd::gelu(values(&x), &mut out);
                flex_tensor(out, x.shape())
            }
            Err(x) => Self::gelu(x),
        }
    }

    fn fused_gelu_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        zip_f32(x, grad, simd::gelu_backward).unwrap_or_else(|inputs| {
            let (x, grad) = *inputs;
            Self::gelu_backward(x, grad)
        })
    }

    fn fused_softmax_backward(
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        dim: usize,
    ) -> FloatTensor<Self> {
        let shape = output.shape();
        if dim + 1 != shape.num_dims() {
            return composed_softmax_backward::<Self>(output, grad, dim);
        }
        let row_len = shape[dim];
        zip_f32(output, grad, |y, g, out| {
            simd::softmax_backward(y, g, out, row_len)
        })
        .unwrap_or_else(|inputs| {
            let (output, grad) = *inputs;
            composed_softmax_backward::<Self>(output, grad, dim)
        })
    }

    fn fused_layer_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let shape = x.shape();
        let n = shape[shape.num_dims() - 1];
        let same = grad.shape() == shape && gamma.shape() == Shape::new([n]);
        match (
            contiguous_f32(x),
            contiguous_f32(gamma),
            contiguous_f32(grad),
        ) {
            (Ok(x), Ok(gamma), Ok(grad)) if same => {
                let mut dx = vec![0.0; shape.num_elements()];
                let (mut dgamma, mut dbeta) = (vec![0.0; n], vec![0.0; n]);
                simd::layer_norm_backward(
                    values(&x),
                    values(&gamma),
                    values(&grad),
                    epsilon as f32,
                    &mut dx,
                    &mut dgamma,
                    &mut dbeta,
                );
                (
                    flex_tensor(dx, shape),
                    flex_tensor(dgamma, Shape::new([n])),
                    flex_tensor(dbeta, Shape::new([n])),
                )
            }
            (x, gamma, grad) => {
                let back = |t: Result<FlexTensor, FlexTensor>| t.unwrap_or_else(|t| t);
                composed_layer_norm_backward::<Self>(back(x), back(gamma), back(grad), epsilon)
            }
        }
    }

    fn fused_causal_attention(qkv: FloatTensor<Self>, n_head: usize) -> FloatTensor<Self> {
        let prefixes = causal_prefixes(qkv.shape()[1]);
        let Some(shape) = attention_shape(&qkv, None, &prefixes, n_head) else {
            return composed_attention::<Self>(qkv, None, &prefixes, n_head);
        };
        match contiguous_f32(qkv) {
            Ok(qkv) => {
                let out = attention::forward(values(&qkv), None, &prefixes, shape);
                flex_tensor(
                    out,
                    Shape::new([shape.batch, shape.queries, shape.n_head * shape.head_dim]),
                )
            }
            Err(qkv) => composed_attention::<Self>(qkv, None, &prefixes, n_head),
        }
    }

    fn fused_causal_attention_backward(
        qkv: FloatTensor<Self>,
        n_head: usize,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let tokens = qkv.shape()[1];
        let prefixes = causal_prefixes(tokens);
        let shape = attention_shape(&qkv, None, &prefixes, n_head);
        match (shape, contiguous_f32(qkv), contiguous_f32(grad)) {
            (Some(shape), Ok(qkv), Ok(grad))
                if grad.shape()
                    == Shape::new([shape.batch, shape.queries, shape.n_head * shape.head_dim]) =>
            {
                let (d_qkv, _) =
                    attention::backward(values(&qkv), None, &prefixes, shape, values(&grad));
                flex_tensor(d_qkv, qkv.shape())
            }
            (_, qkv, grad) => {
                let back = |t: Result<FlexTensor, FlexTensor>| t.unwrap_or_else(|t| t);
                composed_attention_backward::<Self>(back(qkv), None, prefixes, n_head, back(grad)).0
            }
        }
    }

    fn fused_prefix_attention(
        query_qkv: FloatTensor<Self>,
        context_qkv: FloatTensor<Self>,
        prefixes: Vec<usize>,
        n_head: usize,
    ) -> FloatTensor<Self> {
        let shape = attention_shape(&query_qkv, Some(&context_qkv), &prefixes, n_head);
        match (
            shape,
            contiguous_f32(query_qkv),
            contiguous_f32(context_qkv),
        ) {
            (Some(shape), Ok(query), Ok(context)) => {
                let out =
                    attention::forward(values(&query), Some(values(&context)), &prefixes, shape);
                flex_tensor(
                    out,
                    Shape::new([shape.batch, shape.queries, shape.n_head * shape.head_dim]),
                )
            }
            (_, query, context) => {
                let back = |t: Result<FlexTensor, FlexTensor>| t.unwrap_or_else(|t| t);
                composed_attention::<Self>(back(query), Some(back(context)), &prefixes, n_head)
            }
        }
    }

    fn fused_prefix_attention_backward(
        query_qkv: FloatTensor<Self>,
        context_qkv: FloatTensor<Self>,
        prefixes: Vec<usize>,
        n_head: usize,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let shape = attention_shape(&query_qkv, Some(&context_qkv), &prefixes, n_head)
            .filter(|s| grad.shape() == Shape::new([s.batch, s.queries, s.n_head * s.head_dim]));
        match (
            shape,
            contiguous_f32(query_qkv),
            contiguous_f32(context_qkv),
            contiguous_f32(grad),
        ) {
            (Some(shape), Ok(query), Ok(context), Ok(grad)) => {
                let (d_query, d_context) = attention::backward(
                    values(&query),
                    Some(values(&context)),
                    &prefixes,
                    shape,
                    values(&grad),
                );
                (
                    flex_tensor(d_query, query.shape()),
                    flex_tensor(d_context, context.shape()),
                )
            }
            (_, query, context, grad) => {
                let back = |t: Result<FlexTensor, FlexTensor>| t.unwrap_or_else(|t| t);
                let (d_query, d_context) = composed_attention_backward::<Self>(
                    back(query),
                    Some(back(context)),
                    prefixes,
                    n_head,
                    back(grad),
                );
                (
                    d_query,
                    d_context.expect("a context was given, so it has a gradient"),
                )
            }
        }
    }
}

impl<B: Backend + FusedOps, C: CheckpointStrategy> FusedOps for Autodiff<B, C> {
    fn fused_linear_bias(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        autodiff_linear::<B, C>(x, weight, Some(bias))
    }

    fn fused_linear(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        autodiff_linear::<B, C>(x, weight, None)
    }

    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct FusedGelu;

        impl<B: Backend + FusedOps> Backward<B, 1> for FusedGelu {
            type State = NodeId;

            fn backward(
                self,
                ops: Ops<Self::State, 1>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let input = checkpointer.retrieve_node_output(ops.state);
                unary::<B, _>(ops.parents, ops.node, grads, |grad| {
                    B::fused_gelu_backward(input, grad)
                });
            }
        }

        match FusedGelu
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = prep.checkpoint(&x);
                prep.finish(state, B::fused_gelu(x.primitive().clone()))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_gelu(x.into_primitive())),
        }
    }

    fn fused_softmax(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct FusedSoftmax;

        impl<B: Backend + FusedOps> Backward<B, 1> for FusedSoftmax {
            /// The softmax's output and its dimension: the backward pass needs no `exp`.
            type State = (FloatTensor<B>, usize);

            fn backward(
                self,
                ops: Ops<Self::State, 1>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let (output, dim) = ops.state;
                unary::<B, _>(ops.parents, ops.node, grads, |grad| {
                    B::fused_softmax_backward(output, grad, dim)
                });
            }
        }

        match FusedSoftmax
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let output = B::fused_softmax(x.into_primitive(), dim);
                prep.finish((output.clone(), dim), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_softmax(x.into_primitive(), dim)),
        }
    }

    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct FusedLayerNorm;

        impl<B: Backend + FusedOps> Backward<B, 3> for FusedLayerNorm {
            /// The input, the scale and epsilon.
            type State = (NodeId, NodeId, f64);

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_gamma, node_beta] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x_state, gamma_state, epsilon) = ops.state;
                let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
                let gamma = checkpointer.retrieve_node_output::<FloatTensor<B>>(gamma_state);
                let (dx, dgamma, dbeta) = B::fused_layer_norm_backward(x, gamma, grad, epsilon);
                for (node, grad) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, grad);
                    }
                }
            }
        }

        match FusedLayerNorm
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let gamma_state = prep.checkpoint(&gamma);
                let output = B::fused_layer_norm(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                prep.finish((x_state, gamma_state, epsilon), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_layer_norm(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                epsilon,
            )),
        }
    }

    fn fused_causal_attention(qkv: FloatTensor<Self>, n_head: usize) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct FusedCausalAttention;

        impl<B: Backend + FusedOps> Backward<B, 1> for FusedCausalAttention {
            /// The projections and the number of heads.
            type State = (NodeId, usize);

            fn backward(
                self,
                ops: Ops<Self::State, 1>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let (qkv_state, n_head) = ops.state;
                let qkv = checkpointer.retrieve_node_output(qkv_state);
                unary::<B, _>(ops.parents, ops.node, grads, |grad| {
                    B::fused_causal_attention_backward(qkv, n_head, grad)
                });
            }
        }

        match FusedCausalAttention
            .prepare::<C>([qkv.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = prep.checkpoint(&qkv);
                prep.finish(
                    (state, n_head),
                    B::fused_causal_attention(qkv.into_primitive(), n_head),
                )
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::fused_causal_attention(qkv.into_primitive(), n_head))
            }
        }
    }

    fn fused_prefix_attention(
        query_qkv: FloatTensor<Self>,
        context_qkv: FloatTensor<Self>,
        prefixes: Vec<usize>,
        n_head: usize,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct FusedPrefixAttention;

        impl<B: Backend + FusedOps> Backward<B, 2> for FusedPrefixAttention {
            /// Both projections, the prefixes and the number of heads.
            type State = (NodeId, NodeId, Vec<usize>, usize);

            fn backward(
                self,
                ops: Ops<Self::State, 2>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let [node_query, node_context] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (query_state, context_state, prefixes, n_head) = ops.state;
                let query = checkpointer.retrieve_node_output::<FloatTensor<B>>(query_state);
                let context = checkpointer.retrieve_node_output::<FloatTensor<B>>(context_state);
                let (d_query, d_context) =
                    B::fused_prefix_attention_backward(query, context, prefixes, n_head, grad);
                for (node, grad) in [(node_query, d_query), (node_context, d_context)] {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, grad);
                    }
                }
            }
        }

        match FusedPrefixAttention
            .prepare::<C>([query_qkv.node(), context_qkv.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let query_state = prep.checkpoint(&query_qkv);
                let context_state = prep.checkpoint(&context_qkv);
                let output = B::fused_prefix_attention(
                    query_qkv.into_primitive(),
                    context_qkv.into_primitive(),
                    prefixes.clone(),
                    n_head,
                );
                prep.finish((query_state, context_state, prefixes, n_head), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_prefix_attention(
                query_qkv.into_primitive(),
                context_qkv.into_primitive(),
                prefixes,
                n_head,
            )),
        }
    }
}

/// The linear layer as one node of the autodiff graph (burn's `linear` nodes), its backward
/// pass through the fused products; without a bias the node has two parents.
fn autodiff_linear<B: Backend + FusedOps, C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<B, C>>,
    weight: FloatTensor<Autodiff<B, C>>,
    bias: Option<FloatTensor<Autodiff<B, C>>>,
) -> FloatTensor<Autodiff<B, C>> {
    // Elsewhere than on flex the products gain nothing: burn's operations, as burn records them.
    let on_flex = TypeId::of::<B>() == TypeId::of::<Flex>();
    if !(on_flex && linear_operands_fit(&x, &weight, bias.as_ref())) {
        return composed_linear::<Autodiff<B, C>>(x, weight, bias);
    }
    #[derive(Debug)]
    struct FusedLinear;
    #[derive(Debug)]
    struct FusedLinearNoBias;

    /// The input (kept where the weight is tracked) and the weight (where the input is).
    type State = (Option<NodeId>, Option<NodeId>);

    impl<B: Backend + FusedOps> Backward<B, 3> for FusedLinear {
        type State = State;

        fn backward(
            self,
            ops: Ops<Self::State, 3>,
            grads: &mut Gradients,
            checkpointer: &mut Checkpointer,
        ) {
            let [node_x, node_weight, node_bias] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            if let Some(node) = node_bias {
                grads.register::<B>(node.id, B::fused_linear_bias_backward(grad.clone()));
            }
            let parents = [node_x, node_weight].map(|node| node.map(|node| node.id));
            linear_backward::<B>(ops.state, parents, grad, grads, checkpointer);
        }
    }

    impl<B: Backend + FusedOps> Backward<B, 2> for FusedLinearNoBias {
        type State = State;

        fn backward(
            self,
            ops: Ops<Self::State, 2>,
            grads: &mut Gradients,
            checkpointer: &mut Checkpointer,
        ) {
            let grad = grads.consume::<B>(&ops.node);
            let parents = ops.parents.map(|node| node.map(|node| node.id));
            linear_backward::<B>(ops.state, parents, grad, grads, checkpointer);
        }
    }

    /// The gradients at the input and the weight.
    fn linear_backward<B: Backend + FusedOps>(
        (x_state, weight_state): State,
        [node_x, node_weight]: [Option<NodeId>; 2],
        grad: FloatTensor<B>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let mut retrieve = |id: NodeId| checkpointer.retrieve_node_output::<FloatTensor<B>>(id);
        let x = x_state.map(&mut retrieve);
        let weight = weight_state.map(&mut retrieve);
        if let (Some(node), Some(x)) = (node_weight, x) {
            let d_weight = B::fused_linear_weight_backward(x, grad.clone());
            grads.register::<B>(node, d_weight);
        }
        if let (Some(node), Some(weight)) = (node_x, weight) {
            grads.register::<B>(node, B::fused_linear_x_backward(weight, grad));
        }
    }

    let (x_tracked, weight_tracked) = (x.is_tracked(), weight.is_tracked());
    // x is needed for the weight's gradient only, and the weight for x's.
    macro_rules! states {
        ($prep:ident) => {
            (
                weight_tracked.then(|| $prep.checkpoint(&x)),
                x_tracked.then(|| $prep.checkpoint(&weight)),
            )
        };
    }
    match bias {
        Some(bias) => match FusedLinear
            .prepare::<C>([x.node(), weight.node(), bias.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = states!(prep);
                let output = B::fused_linear_bias(
                    x.into_primitive(),
                    weight.into_primitive(),
                    bias.into_primitive(),
                );
                prep.finish(state, output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_linear_bias(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
            )),
        },
        None => match FusedLinearNoBias
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = states!(prep);
                let output = B::fused_linear(x.into_primitive(), weight.into_primitive());
                prep.finish(state, output)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::fused_linear(x.into_primitive(), weight.into_primitive()))
            }
        },
    }
}
