//! GPT-2 initialisation: weights `N(0, 0.02)`, biases zero, LayerNorm scale
//! one and shift zero; the projections that write into the residual stream
//! (`attn.c_proj`, `mlp.c_proj`) use `N(0, 0.02 / sqrt(2 * n_layer))` so the
//! residual stream's variance does not grow with depth.

use burn::module::Param;
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Tensor};

/// Standard deviation of GPT-2's weight initialisation.
pub(crate) const INIT_STD: f64 = 0.02;

/// A `Linear` with weight `[d_input, d_output]` drawn from `N(0, std)` and a zero bias.
pub(crate) fn linear(d_input: usize, d_output: usize, std: f64, device: &Device) -> Linear {
    Linear {
        weight: Initializer::Normal { mean: 0.0, std }.init([d_input, d_output], device),
        bias: Some(Initializer::Zeros.init([d_output], device)),
    }
}

/// A GPT-2 LayerNorm over `d_model` features.
pub(crate) fn layer_norm(d_model: usize, epsilon: f64, device: &Device) -> LayerNorm {
    LayerNormConfig::new(d_model)
        .with_epsilon(epsilon)
        .init(device)
}

/// A `[rows, cols]` table drawn from `N(0, std)`.
pub(crate) fn table(rows: usize, cols: usize, std: f64, device: &Device) -> Param<Tensor<2>> {
    Initializer::Normal { mean: 0.0, std }.init([rows, cols], device)
}
