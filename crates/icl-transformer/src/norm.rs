//! GPT-2's LayerNorm, `gamma (x - mean) / sqrt(var + eps) + beta` over `d_model`, through the
//! fused operation of [`lilad_tensor::ops::layer_norm`]: one node of the autodiff graph with a
//! fused backward pass, where burn's `LayerNorm::forward` records a dozen.
//!
//! The parameters stay a [`LayerNorm`] module's (`ln_1.gamma`, `ln_1.beta`, ...), so saved
//! models keep their names.
//!
//! # Shapes
//!
//! - input: `[batch, tokens, d_model]`
//! - output: `[batch, tokens, d_model]`

use burn::nn::LayerNorm;
use burn::tensor::Tensor;

/// `ln(input)` with `epsilon`, the epsilon `ln` was built with.
pub(crate) fn layer_norm(ln: &LayerNorm, input: Tensor<3>, epsilon: f64) -> Tensor<3> {
    match &ln.beta {
        Some(beta) => lilad_tensor::ops::layer_norm(input, ln.gamma.val(), beta.val(), epsilon),
        None => ln.forward(input),
    }
}
