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
//!   of a prompt, causally (token `i` attends to tokens `0..=i`); it also
//!   returns the tokens' projections, the layer's part of the context cache.
//! - [`forward_query`](SelfAttention::forward_query): query tokens against
//!   cached context projections. Every query attends to the context tokens
//!   its prefix allows and to itself, never to the other queries, so
//!   thousands of queries cost one pass over the context per query and give
//!   the same numbers as the same tokens in a full forward pass.
//!
//! Both run as one fused operation from `c_attn`'s output to the heads
//! concatenated ([`lilad_tensor::ops::causal_attention`] and
//! [`prefix_attention`](lilad_tensor::ops::prefix_attention)): no split into
//! heads, no score matrix, no mask in the autodiff graph.
//!
//! # Shapes
//!
//! - tokens: `[batch, tokens, d_model]`
//! - cached projections: `[batch, context_tokens, 3 * d_model]`
//! - prefixes: one per query, each at most `context_tokens`

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};
use lilad_tensor::ParamInit;
// One fused operation each: burn would record the head split, two products, the mask and the
// softmax as a dozen nodes and keep the `[batch, heads, tokens, tokens]` scores for the backward
// pass.
use lilad_tensor::ops::{causal_attention, linear_layer, prefix_attention};

use crate::init;

/// `c_attn`'s projections (queries, keys and values) of a prompt's context tokens for one
/// layer; queries read the keys and values.
#[derive(Debug, Clone)]
pub struct KeyValue {
    /// `[batch, context_tokens, 3 * d_model]`.
    pub qkv: Tensor<3>,
}

impl KeyValue {
    /// Number of context tokens held.
    pub fn tokens(&self) -> usize {
        self.qkv.dims()[1]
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

    /// Causal self-attention over a prompt's context tokens: token `i`
    /// attends to tokens `0..=i`.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, tokens, d_model]`
    /// - output: `[batch, tokens, d_model]` and the tokens' projections
    pub fn forward_context(&self, input: Tensor<3>) -> (Tensor<3>, KeyValue) {
        let qkv = linear_layer(&self.c_attn, input); // [b, t, 3 d]
        let attended = causal_attention(qkv.clone(), self.n_head); // [b, t, d]
        (linear_layer(&self.c_proj, attended), KeyValue { qkv })
    }

    /// Query tokens against cached context projections.
    ///
    /// Query `i` attends to the first `prefixes[i]` cached context tokens and
    /// to itself (with no visible context, to itself alone).
    ///
    /// # Shapes
    ///
    /// - input: `[batch, queries, d_model]`
    /// - context: `[batch, >= max(prefixes), 3 * d_model]`
    /// - prefixes: `queries` entries
    /// - output: `[batch, queries, d_model]`
    pub fn forward_query(
        &self,
        input: Tensor<3>,
        context: &KeyValue,
        prefixes: &[usize],
    ) -> Tensor<3> {
        let qkv = linear_layer(&self.c_attn, input); // [b, q, 3 d]
        let attended = prefix_attention(qkv, context.qkv.clone(), prefixes, self.n_head); // [b, q, d]
        linear_layer(&self.c_proj, attended)
    }
}
