//! A pre-LayerNorm GPT-2 block:
//!
//! ```text
//! x = x + attn(ln_1(x))
//! x = x + mlp(ln_2(x))
//! ```
//!
//! # Shapes
//!
//! - input: `[batch, tokens, d_model]`
//! - output: `[batch, tokens, d_model]`

use burn::module::Module;
use burn::nn::LayerNorm;
use burn::tensor::{Device, Tensor};
use lilad_tensor::ParamInit;

use crate::attention::{KeyValue, SelfAttention};
use crate::config::InContextTransformerConfig;
use crate::init;
use crate::mlp::Mlp;
use crate::norm::layer_norm;

/// One transformer block.
#[derive(Module, Debug)]
pub struct Block {
    /// LayerNorm before attention.
    pub ln_1: LayerNorm,
    /// Multi-head self-attention.
    pub attn: SelfAttention,
    /// LayerNorm before the MLP.
    pub ln_2: LayerNorm,
    /// Feed-forward layer.
    pub mlp: Mlp,
    /// Epsilon of both LayerNorms.
    #[module(skip)]
    layer_norm_eps: f64,
}

impl Block {
    /// GPT-2 initialised block, its parameters named `{name}.attn.*`, `{name}.mlp.*`.
    pub fn new(
        config: &InContextTransformerConfig,
        params: &ParamInit,
        name: &str,
        device: &Device,
    ) -> Self {
        let d_model = config.d_model;
        let residual_std = init::INIT_STD / ((2 * config.n_layer) as f64).sqrt();
        Self {
            ln_1: init::layer_norm(d_model, config.layer_norm_eps, device),
            attn: SelfAttention::new(
                d_model,
                config.n_head,
                residual_std,
                params,
                &format!("{name}.attn"),
                device,
            ),
            ln_2: init::layer_norm(d_model, config.layer_norm_eps, device),
            mlp: Mlp::new(
                d_model,
                residual_std,
                params,
                &format!("{name}.mlp"),
                device,
            ),
            layer_norm_eps: config.layer_norm_eps,
        }
    }

    /// The block over a prompt's context tokens, returning their keys and values.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, tokens, d_model]`
    /// - output: `[batch, tokens, d_model]`
    pub fn forward_context(&self, input: Tensor<3>) -> (Tensor<3>, KeyValue) {
        let eps = self.layer_norm_eps;
        let (attended, cache) =
            self.attn
                .forward_context(layer_norm(&self.ln_1, input.clone(), eps));
        let hidden = input + attended;
        let output = hidden.clone() + self.mlp.forward(layer_norm(&self.ln_2, hidden, eps));
        (output, cache)
    }

    /// The block over query tokens against this layer's cached context.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, queries, d_model]`
    /// - prefixes: `queries` entries, query `i` sees context tokens `0..prefixes[i]`
    /// - output: `[batch, queries, d_model]`
    pub fn forward_query(
        &self,
        input: Tensor<3>,
        context: &KeyValue,
        prefixes: &[usize],
    ) -> Tensor<3> {
        let eps = self.layer_norm_eps;
        let normed = layer_norm(&self.ln_1, input.clone(), eps);
        let attended = self.attn.forward_query(normed, context, prefixes);
        let hidden = input + attended;
        hidden.clone() + self.mlp.forward(layer_norm(&self.ln_2, hidden, eps))
    }
}
