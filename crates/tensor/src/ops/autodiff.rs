//! [`FusedOps`] on an autodiff device: each operation one node of the graph, its backward
//! pass the inner backend's fused backward.

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend};

use super::FusedOps;
use super::composed::composed_linear;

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
    // Where the backend's products gain nothing: burn's operations, as burn records them.
    let bias_primitive = bias.as_ref().map(|b| b.primitive());
    if !B::linear_as_one_node(x.primitive(), weight.primitive(), bias_primitive) {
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
