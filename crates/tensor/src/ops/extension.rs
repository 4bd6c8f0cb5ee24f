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
use burn::backend::ops::ActivationOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, TensorMetadata, backend_extension};
use burn::tensor::{DType, Shape, TensorData};

use super::simd;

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
}

impl FusedOps for NdArray {}

#[cfg(feature = "wgpu")]
impl FusedOps for burn::backend::Cube {}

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

impl FusedOps for Flex {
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
}
