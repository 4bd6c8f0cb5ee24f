//! Baseline methods the paper compares LILAD with.
//!
//! - [`stable_linear`]: the best linear map `x -> A x` with spectral norm `|A|_2 <= 1 - eta`,
//!   fitted to one task's state/next-state pairs, solved to certified optimality.

pub mod stable_linear;

pub use stable_linear::{StableLinear, StableLinearConfig, StableLinearError, fit_stable_linear};
