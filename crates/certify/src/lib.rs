//! Certified dynamics: LILAD's state-dependent attenuator `gamma(x)`.
//!
//! Given a trained dynamics model `G(x | C)`, a Lyapunov model `V(x | C)` and a test-time
//! context `C`, the certified map is `x -> gamma(x) G(x | C)` with `gamma(x)` chosen so that
//! ```text
//! V(gamma(x) G(x | C) | C) <= max(beta V(x | C), B)
//! ```
//! (the search aims below it, see [`gamma`]) for every state `x`, in or out of the training distribution, whatever the weights. Since
//! `V(0 | C) = 0` exactly and `V >= eps |x|^2`, rollouts of the certified map satisfy
//! `V(x_k | C) <= max(beta^k V(x_0 | C), B)` and `|x_k|^2 <= max(beta^k V(x_0 | C), B) / eps`:
//! exponential convergence to the band `B` (`4 r`, `r` the `f32` resolution of `V`, about
//! `4e-6 c`) by construction; every rollout's [`Certificate`] checks it.
//!
//! - [`gamma`]: the attenuator for a batch of states under one encoded context, bisected
//!   together (plain bisection, or the largest-root mode).
//! - [`rollout`]: certified and plain rollouts, and the [`Certificate`] of a rollout, which
//!   re-checks every step independently.
//! - [`method`]: trained ICL and LILAD models as methods of the shared evaluation path.
//! - [`initial`]: initial states checked against a trained model's `f32` range before any work.
//! - [`summary`]: a batch of rollouts summed up: the certificates, and those that diverged.
//!
//! ```
//! use lilad_certify::{CertifiedModel, CertifyConfig};
//! use lilad_icl_transformer::InContextTransformerConfig;
//! use lilad_lyapunov::LyapunovConfig;
//! use lilad_tensor::BackendKind;
//!
//! let device = BackendKind::default().device();
//! let sizes = |output_dim| {
//!     InContextTransformerConfig::new(2, output_dim)
//!         .with_d_model(16)
//!         .with_n_layer(1)
//!         .with_n_head(2)
//!         .with_max_context(8)
//! };
//! // Untrained models: the certificate holds whatever the weights.
//! let g = sizes(2).init_seeded(1, &device);
//! let v = LyapunovConfig::new(sizes(1)).init_seeded(1, &device);
//! let certified = CertifiedModel::new(&g, &v, 0.9, CertifyConfig::default()).unwrap();
//! let context = certified
//!     .encode(&[1.0, 0.0, 0.0, 1.0], &[0.9, 0.0, 0.0, 0.9])
//!     .unwrap();
//! let gamma = certified.gamma(&context, &[0.5, -0.5]).unwrap();
//! assert!((0.0..=1.0).contains(&gamma.gamma[0]));
//! let rollouts = certified.rollout(&context, &[0.5, -0.5, 2.0, 1.0], 10).unwrap();
//! assert!(rollouts.iter().all(|r| r.certificate.holds()));
//! ```
//!
//! `cargo run -p lilad-certify --example certify_rollout [-- MODEL_DIR]` certifies rollouts of
//! a saved model (a small untrained one without the argument) and prints `gamma` at every step
//! and the certificate.

mod error;
pub mod gamma;
pub mod initial;
pub mod method;
pub mod rollout;
pub mod summary;

pub use error::CertifyError;
pub use gamma::{
    CertifiedModel, CertifyConfig, EncodedContext, GAMMA_CHUNK, GammaBatch, GammaMode, Precision,
};
pub use initial::ModelRange;
pub use method::{AdaptedInContext, InContextMethod, InContextRollout};
pub use rollout::{Certificate, CertifiedRollout, Violation, ViolationKind};
pub use summary::{CertificateSummary, DivergenceSummary};
