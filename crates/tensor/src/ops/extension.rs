//! [`FusedOps`]: the fused operations as a burn backend extension.
//!
//! Each operation has a default body built from the backend's own operations, which every
//! backend but flex keeps; flex runs the loops of [`super::simd`] on contiguous `f32` tensors
//! (and the default otherwise). On an autodiff device each operation is one node whose backward
//! pass calls the fused backward of the inner backend, instead of one node per elementary
//! operation (burn records its softmax as five and its LayerNorm as a dozen, and recomputes
//! `exp` in the backward pass of its `exp`).

// ndarray is kept on purpose (see `BackendKind::Ndarray`), and the extension names it.
#![allow(deprecated)]

use burn::backend::NdArray;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::{ActivationOps, FloatTensorOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, Flex, TensorMetadata, backend_extension};
use burn::tensor::{DType, Shape, Slice, TensorData};

use super::{attention, simd};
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
