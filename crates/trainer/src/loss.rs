//! The terms of the paper's training loss.
//!
//! Over a batch of prompts and every prefix `j`:
//!
//! ```text
//! data      = mean_{b, j} l(G(x_j | C_j) - f(x_j))       l = |.| (norm) or |.|^2 (squared)
//! violation = mean_{b, j} max(V(G(x_j | C_j) | C_j) - beta' V(x_j | C_j), 0)   [/ V(x_j | C_j)]
//! truth     = mean_{b, j} max(V(y_j | C_j) - beta' V(x_j | C_j), 0)           [/ V(x_j | C_j)]
//! ```
//!
//! with `beta' = beta (1 - margin)` and the division for the relative form. `G` is trained on
//! `data + lambda * violation` (ICL: `data` alone) and `V` on `violation + w * truth`.
//!
//! # Shapes
//! - predictions, targets: `[batch, pairs, dim]`
//! - losses: `[1]`

use lilad_tensor::Tensor;

use crate::config::{DataLoss, ViolationForm};

/// Added under the square root of the norm: `d|e|/de` is undefined at `e = 0`, and an exact
/// prediction must not turn the gradient into NaN. `1e-12` is below f32 resolution of any
/// error that matters (`sqrt(1e-12) = 1e-6`).
const NORM_EPS: f64 = 1e-12;

/// The data term, `[1]`.
pub fn data_loss(predictions: Tensor<3>, targets: Tensor<3>, kind: DataLoss) -> Tensor<1> {
    let squared = (predictions - targets).powi_scalar(2).sum_dim(2); // [b, p, 1]
    match kind {
        DataLoss::Norm => squared.add_scalar(NORM_EPS).sqrt().mean(),
        DataLoss::Squared => squared.mean(),
    }
}

/// Keeps the relative form's division finite where `V(x)` is zero (`x = 0` exactly).
const RELATIVE_FLOOR: f64 = 1e-12;

/// A decrease violation term, `[1]`: the mean over its entries of
/// `max(at_next - beta at_state, 0)`, divided by `at_state` in the relative form.
///
/// # Shapes
/// - at_next, at_state: `[batch, pairs]`
pub fn violation_loss(
    at_next: Tensor<2>,
    at_state: Tensor<2>,
    beta: f64,
    form: ViolationForm,
) -> Tensor<1> {
    let excess = (at_next - at_state.clone().mul_scalar(beta)).clamp_min(0.0); // [b, p]
    match form {
        ViolationForm::Absolute => excess.mean(),
        ViolationForm::Relative => (excess / at_state.add_scalar(RELATIVE_FLOOR)).mean(),
    }
}
