//! GPT-2 initialisation: weights `N(0, 0.02)`, biases zero, LayerNorm scale
//! one and shift zero; the projections that write into the residual stream
//! (`attn.c_proj`, `mlp.c_proj`) use `N(0, 0.02 / sqrt(2 * n_layer))` so the
//! residual stream's variance does not grow with depth.
//!
//! Weights are drawn on the host from the caller's seed, one stream per GPT-2 parameter name
//! (`h.0.attn.c_attn.weight`, ...), see [`ParamInit`]: never from the backend's generator.

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Tensor};
use lilad_tensor::ParamInit;

/// Standard deviation of GPT-2's weight initialisation.
pub(crate) const INIT_STD: f64 = 0.02;

/// A `Linear` named `name` with weight `[d_input, d_output]` drawn from `N(0, std)` (stream
/// `name.weight`) and a zero bias.
pub(crate) fn linear(
    init: &ParamInit,
    name: &str,
    [d_input, d_output]: [usize; 2],
    std: f64,
    device: &Device,
) -> Linear {
    Linear {
        weight: init.normal(&format!("{name}.weight"), [d_input, d_output], std, device),
        bias: Some(init.constant([d_output], 0.0, device)),
    }
}

/// A GPT-2 LayerNorm over `d_model` features.
pub(crate) fn layer_norm(d_model: usize, epsilon: f64, device: &Device) -> LayerNorm {
    LayerNormConfig::new(d_model)
        .with_epsilon(epsilon)
        .init(device)
}

/// A `[rows, cols]` table named `name` drawn from `N(0, std)`.
pub(crate) fn table(
    init: &ParamInit,
    name: &str,
    [rows, cols]: [usize; 2],
    std: f64,
    device: &Device,
) -> Param<Tensor<2>> {
    init.normal(name, [rows, cols], std, device)
}
