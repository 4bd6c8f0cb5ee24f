//! Token embedding: one token per context prefix.
//!
//! Token `j` of a prompt reads the pair before it and the query after it,
//!
//! ```text
//! t_j = [x_{j-1}, y_{j-1}, x_j] W + b + wpe[j]      (the pair is zeros for j = 0)
//! ```
//!
//! so with causal attention over tokens `0..=j` it sees exactly the pairs
//! `0..j` and the query `x_j`. A query `x` against context prefix `p` is the
//! token `[x_{p-1}, y_{p-1}, x] W + b + wpe[p]`.
//!
//! # Shapes
//!
//! - previous pairs: `[batch, tokens or 1, 2 * state_dim]`
//! - queries: `[batch, tokens, state_dim]`
//! - positions: `[tokens or 1, d_model]`
//! - output: `[batch, tokens, d_model]`

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::{Device, Int, Tensor};
use lilad_tensor::ParamInit;
// burn's `linear`, the products written straight into their outputs on flex.
use lilad_tensor::ops::linear;

use crate::init;

/// The linear input layer (`wte`) and the learned position table (`wpe`).
#[derive(Module, Debug)]
pub struct TokenEmbedding {
    /// Input layer, weight `[3 * state_dim, d_model]`: rows `0..2n` read the
    /// previous pair, rows `2n..3n` the query.
    pub wte: Linear,
    /// Position table `[max_context + 1, d_model]`; row `p` marks a token
    /// conditioned on `p` pairs.
    pub wpe: Param<Tensor<2>>,
    state_dim: usize,
}

impl TokenEmbedding {
    /// GPT-2 initialised embedding, its parameters named `embedding.wte.*`, `embedding.wpe`.
    pub fn new(
        state_dim: usize,
        d_model: usize,
        max_context: usize,
        params: &ParamInit,
        device: &Device,
    ) -> Self {
        Self {
            wte: init::linear(
                params,
                "embedding.wte",
                [3 * state_dim, d_model],
                init::INIT_STD,
                device,
            ),
            wpe: init::table(
                params,
                "embedding.wpe",
                [max_context + 1, d_model],
                init::INIT_STD,
                device,
            ),
            state_dim,
        }
    }

    /// Embeds queries given the pair before each and each one's position.
    ///
    /// `previous_pair` and `position` broadcast over the token axis when it
    /// has size 1 (every query against the same prefix).
    ///
    /// # Shapes
    ///
    /// - previous_pair: `[batch, tokens or 1, 2 * state_dim]`
    /// - query: `[batch, tokens, state_dim]`
    /// - position: `[tokens or 1, d_model]`
    /// - output: `[batch, tokens, d_model]`
    pub fn forward(
        &self,
        previous_pair: Tensor<3>,
        query: Tensor<3>,
        position: Tensor<2>,
    ) -> Tensor<3> {
        let n = self.state_dim;
        let weight = self.wte.weight.val(); // [3n, d]
        let bias = self.wte.bias.as_ref().map(|bias| bias.val());
        let pair_weight = weight.clone().slice(0..2 * n); // [2n, d]
        let query_weight = weight.slice(2 * n..3 * n); // [n, d]
        let pair = linear(previous_pair, pair_weight, None); // [batch, tokens or 1, d]
        let query = linear(query, query_weight, bias); // [batch, tokens, d]
        query + pair + position.unsqueeze_dim(0)
    }

    /// Rows `0..tokens` of the position table.
    ///
    /// # Shapes
    ///
    /// - output: `[tokens, d_model]`
    pub fn positions(&self, tokens: usize) -> Tensor<2> {
        self.wpe.val().slice(0..tokens)
    }

    /// The rows of the position table for the given prefixes.
    ///
    /// # Shapes
    ///
    /// - prefixes: `[tokens]`
    /// - output: `[tokens, d_model]`
    pub fn positions_at(&self, prefixes: Tensor<1, Int>) -> Tensor<2> {
        self.wpe.val().select(0, prefixes)
    }
}
