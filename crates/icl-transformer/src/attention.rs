//! Multi-head self-attention with a context cache, GPT-2 style.
//!
//! `c_attn` maps each token to its query, key and value, `c_proj` merges the
//! heads back into the residual stream:
//!
//! ```text
//! q, k, v = split(x W_attn + b_attn)                 // per head, width d / H
//! out     = concat_h(softmax(q k^T / sqrt(d / H) + mask) v) W_proj + b_proj
//! ```
//!
//! Two entry points share those weights:
//!
//! - [`forward_context`](SelfAttention::forward_context): the context tokens
//!   of a prompt, with a causal mask; it also returns each token's keys and
//!   values, the layer's part of the context cache.
//! - [`forward_query`](SelfAttention::forward_query): query tokens against
//!   cached context keys and values. Every query attends to the context
//!   tokens its prefix allows and to itself, never to the other queries, so
//!   thousands of queries cost one `[queries, context]` score matrix per head
//!   and give the same numbers as the same tokens in a full forward pass.
//!
//! # Shapes
//!
//! - tokens: `[batch, tokens, d_model]`
//! - cached keys and values: `[batch, n_head, context_tokens, head_dim]`
//! - mask (additive, `0` or `-inf`): `[1, 1, tokens, context_tokens]`

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};
// One fused operation: burn records the softmax as five, and its backward pass recomputes exp.
use lilad_tensor::ParamInit;
use lilad_tensor::ops::softmax_last;

use crate::init;

/// Keys and values of a prompt's context tokens for one layer.
#[derive(Debug, Clone)]
pub struct KeyValue {
    /// `[batch, n_head, context_tokens, head_dim]`.
    pub key: Tensor<4>,
    /// `[batch, n_head, context_tokens, head_dim]`.
    pub value: Tensor<4>,
}

impl KeyValue {
    /// The keys and values of the first `tokens` context tokens.
    pub fn prefix(&self, tokens: usize) -> KeyValue {
        KeyValue {
            key: self.key.clone().narrow(2, 0, tokens),
            value: self.value.clone().narrow(2, 0, tokens),
        }
    }

    /// Number of context tokens held.
    pub fn tokens(&self) -> usize {
        self.key.dims()[2]
    }
}

/// Multi-head self-attention (`c_attn`, `c_proj`), without dropout.
#[derive(Module, Debug)]
pub struct SelfAttention {
    /// `d_model -> 3 * d_model`: queries, keys and values of all heads.
    pub c_attn: Linear,
    /// `d_model -> d_model`, a residual projection.
    pub c_proj: Linear,
    n_head: usize,
}

impl SelfAttention {
    /// GPT-2 initialised attention; `residual_std` is the scaled standard
    /// deviation of `c_proj`.
    /// Its parameters are named `{name}.c_attn.*`, `{name}.c_proj.*`.
    pub fn new(
        d_model: usize,
        n_head: usize,
        residual_std: f64,
        params: &ParamInit,
        name: &str,
        device: &Device,
    ) -> Self {
        let linear = |part: &str, shape, std| {
            init::linear(params, &format!("{name}.{part}"), shape, std, device)
        };
        Self {
            c_attn: linear("c_attn", [d_model, 3 * d_model], init::INIT_STD),
            c_proj: linear("c_proj", [d_model, d_model], residual_std),
            n_head,
        }
    }

    /// Queries (already scaled by `1 / sqrt(head_dim)`), keys and values.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, tokens, d_model]`
    /// - output: three `[batch, n_head, tokens, head_dim]`
    fn project(&self, input: Tensor<3>) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [batch, tokens, d_model] = input.dims();
        let head_dim = d_model / self.n_head;
        let qkv = self.c_attn.forward(input); // [batch, tokens, 3 d]
        let heads = |part: usize| {
            qkv.clone()
                .narrow(2, part * d_model, d_model)
                .reshape([batch, tokens, self.n_head, head_dim])
                .swap_dims(1, 2) // [batch, heads, tokens, head_dim]
        };
        let scale = (head_dim as f64).sqrt().recip();
        (heads(0) * scale, heads(1), heads(2))
    }

    /// Merges the heads and applies `c_proj`.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, n_head, tokens, head_dim]`
    /// - output: `[batch, tokens, d_model]`
    fn merge(&self, heads: Tensor<4>) -> Tensor<3> {
        let [batch, n_head, tokens, head_dim] = heads.dims();
        let merged = heads
            .swap_dims(1, 2) // [batch, tokens, heads, head_dim]
            .reshape([batch, tokens, n_head * head_dim]);
        self.c_proj.forward(merged)
    }

    /// Causal self-attention over a prompt's context tokens.
    ///
    /// `causal_mask` is `0` where token `i` may attend to token `k` (`k <= i`)
    /// and `-inf` elsewhere.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, tokens, d_model]`
    /// - causal_mask: `[1, 1, tokens, tokens]`
    /// - output: `[batch, tokens, d_model]` and the tokens' keys and values
    pub fn forward_context(
        &self,
        input: Tensor<3>,
        causal_mask: &Tensor<4>,
    ) -> (Tensor<3>, KeyValue) {
        let (query, key, value) = self.project(input);
        let scores = query.matmul(key.clone().swap_dims(2, 3)) + causal_mask.clone(); // [b, h, t, t]
        let attended = softmax_last(scores).matmul(value.clone()); // [b, h, t, hd]
        (self.merge(attended), KeyValue { key, value })
    }

    /// Query tokens against cached context keys and values.
    ///
    /// Each query attends to the first `visible` cached context tokens (all
    /// of them, or those `mask` leaves at `0`) and to itself. With no visible
    /// context the query attends to itself alone.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, queries, d_model]`
    /// - context: `[batch, n_head, >= visible, head_dim]`
    /// - mask: `[1, 1, queries, visible]`
    /// - output: `[batch, queries, d_model]`
    pub fn forward_query(
        &self,
        input: Tensor<3>,
        context: &KeyValue,
        visible: usize,
        mask: Option<&Tensor<4>>,
    ) -> Tensor<3> {
        let (query, key, value) = self.project(input); // [b, h, q, hd]
        if visible == 0 {
            // Softmax over the query's own score alone is 1: it reads its own value.
            return self.merge(value);
        }
        let context = context.prefix(visible);
        let context_tokens = visible;
        // Score of each query against its own key.
        let self_score = (query.clone() * key).sum_dim(3); // [b, h, q, 1]
        let mut context_scores = query.matmul(context.key.swap_dims(2, 3)); // [b, h, q, c]
        if let Some(mask) = mask {
            context_scores = context_scores + mask.clone();
        }
        let weights = softmax_last(Tensor::cat(vec![context_scores, self_score], 3)); // [b, h, q, c + 1]
        let context_weights = weights.clone().narrow(3, 0, context_tokens); // [b, h, q, c]
        let self_weight = weights.narrow(3, context_tokens, 1); // [b, h, q, 1]
        let attended = context_weights.matmul(context.value) + self_weight * value; // [b, h, q, hd]
        self.merge(attended)
    }
}
