//! Certified dynamics: LILAD's state-dependent attenuator `gamma(x)`.
//!
//! Given a trained dynamics model `G(x | C)`, a Lyapunov model `V(x | C)` and a test-time
//! context `C`, the certified map is `x -> gamma(x) G(x | C)` with `gamma(x)` chosen so that
//! ```text
//! V(gamma(x) G(x | C) | C) < beta' V(x | C),   beta' = beta (1 - margin)
//! ```
//! for every state `x`, in or out of the training distribution, whatever the weights. Since
//! `V(0 | C) = 0` exactly and `V >= eps |x|^2`, rollouts of the certified map satisfy
//! `|x_k|^2 <= beta^k V(x_0 | C) / eps`: exponential stability by construction.
//!
//! - [`gamma`]: the attenuator for a batch of states under one encoded context, bisected
//!   together (plain bisection, or the largest-root mode).
//! - [`rollout`]: certified and plain rollouts, and the [`Certificate`] of a rollout, which
//!   re-checks every step independently.
//! - [`method`]: trained ICL and LILAD models as methods of the shared evaluation path.

mod error;
pub mod gamma;
pub mod method;
pub mod rollout;

pub use error::CertifyError;
pub use gamma::{CertifiedModel, CertifyConfig, EncodedContext, GammaBatch, GammaMode};
pub use method::{AdaptedInContext, InContextMethod, InContextRollout};
pub use rollout::{Certificate, CertifiedRollout};
