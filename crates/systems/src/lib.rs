//! Parametric continuous-time benchmark systems of the LILAD paper.
//!
//! A system is described once, in `data/systems/<name>.toml` (see [`SystemSpec`]): its model
//! and constants, the Gaussian distribution of its random parameters, its discretisation
//! (sampling interval `dt`, integrator, sub-steps) and the Lyapunov coefficient `beta` that fits
//! that discretisation, its initial-state sampler and its rollout horizon. Drawing parameters
//! gives [`Task`]s, deterministic discrete maps `x_{k+1} = f_theta(x_k)` with `f_theta(0) = 0`.
//!
//! ```
//! use lilad_systems::SystemSpec;
//!
//! let spec = SystemSpec::builtin("sp").unwrap();
//! let task = spec.task(&spec.nominal_parameters()).unwrap();
//! let trajectory = task.rollout(&[0.5, 0.0], 100); // [101, 2]
//! assert_eq!(trajectory.len(), 101 * 2);
//! assert_eq!(task.step(&[0.0, 0.0]), vec![0.0, 0.0]);
//! ```
//!
//! Everything is `f64`; the dataset crate converts to `f32` for learning.
//!
//! `cargo run -p lilad-systems --example simulate [-- SYSTEM [STEPS]]` loads a system (a
//! built-in name or a file such as `data/systems/dp.toml`) and prints one trajectory.

mod builtin;
mod error;
mod integrate;
mod linearise;
pub mod models;
pub mod rng;
mod spec;
mod task;

pub use builtin::BUILTIN_SYSTEMS;
pub use error::{SpecError, UsageError};
pub use integrate::Stepper;
pub use linearise::{
    discrete_jacobian_at_origin, fit_linear_map, spectral_radius, spectral_radius_at_origin,
};
pub use models::{ModelSpec, VectorField};
pub use spec::{
    Discretisation, InitialStateSampler, PaperTraining, ParameterDistribution, PoolDefaults,
    Scheme, StressAxes, SystemSpec, TestDefaults, TrainDefaults,
};
pub use task::{Task, rollout_tasks};
