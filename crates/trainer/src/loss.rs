//! The terms of the paper's training loss.
//!
//! Over a batch of prompts and every prefix `j`:
//!
//! ```text
//! data      = mean_{b, j} l(G(x_j | C_j) - f(x_j))       l = |.| (norm) or |.|^2 (squared)
//! violation = mean_{b, j} max(V(G(x_j | C_j) | C_j) - beta V(x_j | C_j), 0)
//! ```
//!
//! `G` is trained on `data + lambda * violation` (ICL: `data` alone) and `V` on `violation`.
//!
//! # Shapes
//! - predictions, targets: `[batch, pairs, dim]`
//! - losses: `[1]`

use lilad_tensor::Tensor;

use crate::config::DataLoss;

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
