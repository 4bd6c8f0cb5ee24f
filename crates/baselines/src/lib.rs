//! Baseline methods the paper compares LILAD with.
//!
//! - [`stable_linear`]: the best linear map `x -> A x` with spectral norm `|A|_2 <= 1 - eta`,
//!   fitted to one task's state/next-state pairs, solved to certified optimality.
//! - [`maml`]: one-step MAML on an [`Mlp`] meta-model, full (finite-difference
//!   Hessian-vector products) or first order; adapts by gradient steps on the test context.
//! - [`cvar`]: an [`Mlp`] trained on the pooled tasks under the paper's nested CVaR objective
//!   (sample-level and task-level value at risk learned as `tau_1`, `tau_2`); no adaptation.
//! - [`mlp`]: the shared MLP, with a functional forward at explicit parameters.
//!
//! All three implement [`lilad_dataset::DynamicsMethod`] (names `stable-linear`, `maml`,
//! `cvar`), so they are scored through the same [`lilad_dataset::evaluate`] as LILAD.
//!
//! `cargo run -p lilad-baselines --example stable_linear` fits the stable-linear map to pairs
//! of linear systems and prints its spectral norm.

pub mod cvar;
pub mod error;
mod io;
pub mod maml;
pub mod mlp;
pub mod stable_linear;
mod stable_linear_method;
pub mod tasks;

pub use cvar::{
    CvarConfig, CvarModel, CvarProgress, SampleVar, nested_cvar, train_cvar, train_cvar_on,
};
pub use error::BaselineError;
pub use io::{CONFIG_FILE, WEIGHTS_FILE};
pub use maml::{
    MamlConfig, MamlModel, MamlOrder, MamlProgress, hessian_vector_product, train_maml,
    train_maml_on,
};
pub use mlp::{Activation, Mlp, MlpConfig, MlpParams};
pub use stable_linear::{StableLinear, StableLinearConfig, StableLinearError, fit_stable_linear};
pub use stable_linear_method::StableLinearMethod;
pub use tasks::{TaskPairs, TaskSet};
