//! [`FusedOps`] on flex: the `kernels` loops on contiguous `f32` tensors, the composed
//! operations (`composed`) on anything else.

use burn::backend::flex::FlexTensor;
use burn::backend::ops::{ActivationOps, FloatTensorOps, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::{DType, Shape, TensorData};

use super::FusedOps;
use super::composed::{
    causal_prefixes, composed_adam_step, composed_attention, composed_attention_backward,
    composed_layer_norm_backward, composed_linear, composed_softmax_backward, with_last,
};
use super::fused_ops::LinearNode;
use super::kernels::adam::AdamCoefficients;
use super::kernels::linear::{Layout, Matrix};
use super::kernels::{adam, attention, gelu, layer_norm, linear, softmax};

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

/// The tensor [`contiguous_f32`] returned, either way: for the composed fallback.
fn back(tensor: Result<FlexTensor, FlexTensor>) -> FlexTensor {
    tensor.unwrap_or_else(|tensor| tensor)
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
/// `gemm` a strided view as it is), or `None` where it holds another type, its strides are
/// negative, or it is expanded.
fn matrix(tensor: &FlexTensor) -> Option<Matrix<'_>> {
    if tensor.dtype() != DType::F32 {
        return None;
    }
    let shape = tensor.shape();
    let strides = tensor.layout().strides();
    // An expanded view (a stride of 0 along a dimension longer than 1) repeats values that
    // its storage holds once: burn's own operations take it, not the products.
    if (0..2).any(|i| strides[i] == 0 && shape[i] > 1) {
        return None;
    }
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
fn linear_operands_fit(x: &FlexTensor, weight: &FlexTensor, bias: Option<&FlexTensor>) -> bool {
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

/// Whether flex runs the fused linear layer on these operands: they fit, and the weight is a
/// [`matrix`] of its storage.
fn linear_fits(x: &FlexTensor, weight: &FlexTensor, bias: Option<&FlexTensor>) -> bool {
    linear_operands_fit(x, weight, bias) && matrix(weight).is_some()
}

/// [`FusedOps::fused_linear_bias`] on flex, or without the bias [`FusedOps::fused_linear`].
fn flex_linear(x: FlexTensor, weight: FlexTensor, bias: Option<FlexTensor>) -> FlexTensor {
    if !linear_fits(&x, &weight, bias.as_ref()) {
        return composed_linear::<Flex>(x, weight, bias);
    }
    let shape = x.shape();
    let d_out = weight.shape()[1];
    let (x, bias) = match (contiguous_f32(x), bias.map(contiguous_f32).transpose()) {
        (Ok(x), Ok(bias)) => (x, bias),
        (x, bias) => {
            let bias = bias.unwrap_or_else(Some);
            return composed_linear::<Flex>(back(x), weight, bias);
        }
    };
    let weight = matrix(&weight).expect("linear_fits checked the dtype and the strides");
    let mut out = linear::forward(values(&x), Layout::of(&shape, d_out), weight);
    if let Some(bias) = bias {
        linear::add_bias(&mut out, values(&bias));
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

impl LinearNode for Flex {
    fn linear_as_one_node(x: &FlexTensor, weight: &FlexTensor, bias: Option<&FlexTensor>) -> bool {
        linear_fits(x, weight, bias)
    }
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
                adam::step(
                    values_mut(&mut param),
                    values(&grad),
                    values_mut(&mut moment_1),
                    values_mut(&mut moment_2),
                    coefficients,
                );
                (param, moment_1, moment_2)
            }
            (param, grad, moment_1, moment_2) => composed_adam_step::<Self>(
                back(param),
                back(grad),
                back(moment_1),
                back(moment_2),
                coefficients,
            ),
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
        let grad = match contiguous_f32(grad) {
            Ok(grad) if matrix(&weight).is_some() => grad,
            grad => return <Self as ModuleOps<Self>>::linear_x_backward(weight, back(grad)),
        };
        let matrix = matrix(&weight).expect("checked above");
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
        let (x, grad) = match (contiguous_f32(x), contiguous_f32(grad)) {
            (Ok(x), Ok(grad)) => (x, grad),
            (x, grad) => {
                return <Self as ModuleOps<Self>>::linear_weight_backward(back(x), back(grad));
            }
        };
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
        // In place where no other tensor holds the input (inference: the product before it),
        // into a copy where one does (training keeps it for the backward pass).
        match writable_f32(x) {
            Ok(mut x) => {
                gelu::forward(values_mut(&mut x));
                x
            }
            Err(x) => Self::gelu(x),
        }
    }

    fn fused_gelu_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        zip_f32(x, grad, gelu::backward).unwrap_or_else(|inputs| {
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
            softmax::backward(y, g, out, row_len)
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
                layer_norm::backward(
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
