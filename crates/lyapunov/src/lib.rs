//! The in-context Lyapunov model `V(x | C)` of LILAD: the in-context
//! transformer with a scalar output `Vraw`, warped so that `V` is positive
//! definite for every context,
//!
//! ```text
//! V(x | C) = sigma(c tanh(Vraw(x | C)) - c tanh(Vraw(0 | C))) + |L(C) x|^2 + eps |x|^2
//! ```
//!
//! with `sigma` the smoothed ReLU of width `delta` (see [`warp`]) and `L(C)` an optional
//! `r x n` matrix read from the transformer's output at the origin query under the same
//! context prefix (`quadratic_rank = r`, 0 in the paper).
//!
//! - [`LyapunovModel::encode_context`] encodes contexts once, computing
//!   `Vraw(0 | C_p)` for every prefix `p` in the same step; [`LyapunovModel::values`]
//!   then evaluates `V` at any batch of states under any prefix, and
//!   `V(0 | C_p)` is exactly `0`.
//! - [`LyapunovModel::training_values`] evaluates, from one encoded context,
//!   `V(x_j | C_j)`, `V(G(x_j) | C_j)` (differentiable through the given
//!   `G(x_j)`) and `V(0 | C_j)` for every prefix `j` of a prompt.
//! - [`TrainedModel`]: a trained `G`, with `V` for LILAD, and its state scale, saved as a
//!   directory: what certification and prediction load, written by the trainer.
//!
//! `cargo run -p lilad-lyapunov --example lyapunov_values` builds a small `V`, checks
//! `V(0 | C) = 0` and `V >= eps |x|^2` on a few states, and saves and loads a [`TrainedModel`].

mod config;
mod model;
mod trained;
pub mod warp;

pub use config::LyapunovConfig;
pub use model::{LyapunovContext, LyapunovModel, LyapunovValues};
pub use trained::{
    BUNDLE_FORMAT, DYNAMICS_DIR, LYAPUNOV_DIR, Method, TRAINED_FILE, TrainedInfo, TrainedModel,
};
pub use warp::{Warp, quadratic, smoothed_relu, smoothed_relu_scalar};

/// Errors are those of the underlying transformer.
pub use lilad_icl_transformer::ModelError;
