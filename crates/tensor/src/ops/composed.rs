//! The fused operations from a backend's own operations: [`super::FusedOps`]' default
//! bodies, which every backend but flex runs, and flex's fallback where its kernels do not
//! apply (another dtype, a shape they do not take). They are also the reference the fused
//! kernels are tested against.

use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, TensorMetadata};
use burn::tensor::{Shape, Slice, TensorData};

use super::kernels::adam::AdamCoefficients;
use super::kernels::attention;
use super::kernels::linear::Layout;

/// `shape` with its last dimension `last`.
pub(super) fn with_last(shape: &Shape, last: usize) -> Shape {
    let mut shape = shape.clone();
    *shape.last_mut().expect("a shape with dimensions") = last;
    shape
}

/// burn's `linear` from `B`'s own operations, as burn 0.22 runs it on every backend (its
/// default `ModuleOps::linear`, which the dispatch backend records as these operations): one
/// product over every row where burn's `MatmulTransformPolicy` folds the batches into the
/// rows, else the weight broadcast over the batch; the bias added after.
pub(super) fn composed_linear<B: Backend>(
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
pub(super) fn composed_adam_step<B: Backend>(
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
pub(super) fn composed_softmax_backward<B: Backend>(
    output: FloatTensor<B>,
    grad: FloatTensor<B>,
    dim: usize,
) -> FloatTensor<B> {
    let weighted = B::float_sum_dim(B::float_mul(grad.clone(), output.clone()), dim);
    B::float_mul(output, B::float_sub(grad, weighted))
}

/// LayerNorm's backward pass from `B`'s own operations.
pub(super) fn composed_layer_norm_backward<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    grad: FloatTensor<B>,
    epsilon: f64,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let shape = x.shape();
    let n = shape[shape.num_dims() - 1];
    if n == 0 {
        // Rows of no features (burn's LayerNorm takes them): every gradient is empty.
        return (x, gamma.clone(), gamma);
    }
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
pub(super) fn causal_prefixes(tokens: usize) -> Vec<usize> {
    (0..tokens).collect()
}

/// The fused attention from `B`'s own operations: the scores of the visible context keys
/// (masked with `-inf`) and of the query's own key, one softmax, the weighted values.
/// `context_qkv` `None`: the context is the queries' own tokens (causal with
/// [`causal_prefixes`]).
pub(super) fn composed_attention<B: Backend>(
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
    check_prefixes(prefixes, queries, context.shape()[1]);
    let context_tokens = attention::visible_keys(prefixes);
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
        // In the scores' precision: a model cast to f64 attends in f64.
        let mask = B::float_cast(
            B::float_from_data(
                TensorData::new(mask, [1, 1, queries, context_tokens]),
                &device,
            ),
            scores.dtype().into(),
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
pub(super) fn composed_attention_backward<B: Backend>(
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

/// Panics unless `prefixes` holds one prefix per query, none longer than the context: on
/// every path, whether or not a context key is visible.
#[track_caller]
pub(super) fn check_prefixes(prefixes: &[usize], queries: usize, context: usize) {
    assert_eq!(
        prefixes.len(),
        queries,
        "attention: {} prefixes for {queries} queries",
        prefixes.len()
    );
    if let Some(&longest) = prefixes.iter().max() {
        assert!(
            longest <= context,
            "attention: a prefix of {longest} tokens in a context of {context}"
        );
    }
}
