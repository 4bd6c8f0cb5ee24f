//! The GPT-2 feed-forward layer: `c_proj(gelu(c_fc(x)))`, widening to
//! `4 * d_model` in between.
//!
//! # Shapes
//!
//! - input: `[batch, tokens, d_model]`
//! - output: `[batch, tokens, d_model]`

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};
use lilad_tensor::ParamInit;
// The exact GELU, one fused operation forward and backward (burn's calls a scalar erf per
// element).
use lilad_tensor::ops::gelu;
// burn's `linear`, the products written straight into their outputs on flex.
use lilad_tensor::ops::linear_layer;

use crate::init;

/// Two linear layers with a GELU between them.
#[derive(Module, Debug)]
pub struct Mlp {
    /// `d_model -> 4 * d_model`.
    pub c_fc: Linear,
    /// `4 * d_model -> d_model`, a residual projection.
    pub c_proj: Linear,
}

impl Mlp {
    /// GPT-2 initialised MLP; `residual_std` is the scaled standard deviation
    /// of the residual projection.
    /// Its parameters are named `{name}.c_fc.*`, `{name}.c_proj.*`.
    pub fn new(
        d_model: usize,
        residual_std: f64,
        params: &ParamInit,
        name: &str,
        device: &Device,
    ) -> Self {
        let linear = |part: &str, shape, std| {
            init::linear(params, &format!("{name}.{part}"), shape, std, device)
        };
        Self {
            c_fc: linear("c_fc", [d_model, 4 * d_model], init::INIT_STD),
            c_proj: linear("c_proj", [4 * d_model, d_model], residual_std),
        }
    }

    /// Applies the layer to every token.
    ///
    /// # Shapes
    ///
    /// - input: `[batch, tokens, d_model]`
    /// - output: `[batch, tokens, d_model]`
    pub fn forward(&self, input: Tensor<3>) -> Tensor<3> {
        let hidden = gelu(linear_layer(&self.c_fc, input)); // [batch, tokens, 4 d]
        linear_layer(&self.c_proj, hidden) // [batch, tokens, d]
    }
}
