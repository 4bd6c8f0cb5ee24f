//! Multi-task data for LILAD: pools, prompt batches, the test protocol.
//!
//! - [`TaskPool`]: `M` parameter draws of a system, each with `N` shuffled state/next-state pairs
//!   cut from rollouts from random initial states, stored as `f32` (`[M, N, d]` row-major), with
//!   a versioned, checksummed file format ([`TaskPool::save`], [`TaskPool::load`]).
//! - [`PromptSampler`]: batches of `B` tasks x `P` pairs for in-context training, with the prefix
//!   length drawn per batch as in the paper's Algorithm 1.
//! - [`TestProtocol`]: the paper's evaluation, the single source of truth for every method: test
//!   tasks drawn with their own seed, fixed initial states, ground-truth rollouts and a test-time
//!   context from each task's own data.
//! - [`evaluation`]: the one path every method is scored through ([`DynamicsMethod`],
//!   [`evaluate`]): adapt to each test context, roll out, MAE and RMSE against the truth.
//! - [`StateScale`]: optional per-coordinate scaling for learning. Scale only, never shift: the
//!   origin must stay the equilibrium.
//!
//! Every random choice draws from a stream keyed by `(seed, purpose, index)`
//! ([`lilad_systems::rng`]), so results are bit-identical whatever the number of threads.

mod error;
pub mod evaluation;
mod format;
mod pairs;
mod pool;
mod prompts;
mod protocol;
mod scale;

pub use error::PoolError;
pub use evaluation::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, Evaluation, EvaluationError, MethodRollout,
    RolloutScore, Summary, evaluate,
};
pub use pairs::task_pairs;
pub use pool::{PoolConfig, RECORDED_FINGERPRINT, TaskPool};
pub use prompts::{PrefixLength, PromptBatch, PromptSampler};
pub use protocol::{TestProtocol, TestTask};
pub use scale::StateScale;
