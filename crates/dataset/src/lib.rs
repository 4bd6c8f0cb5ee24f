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
//!   [`evaluate`], [`evaluate_protocols`]): adapt to each test context, roll out, MAE and RMSE
//!   against the truth.
//! - [`comparison`]: paired comparisons of two methods' MAE on the same tasks and seeds, with
//!   bootstrap intervals and a verdict.
//! - [`stress`]: the stress sweep, the test tasks again with the initial states scaled, the
//!   contexts shortened or noisy, over a longer horizon.
//! - [`beta`]: which decrease rate `beta` a pool's data allow (a linear fit near the origin
//!   per task).
//! - [`recorded`]: pools from a user's own recorded trajectories (one directory per task,
//!   CSV or `.npy` files), with held-out tasks kept whole for evaluation.
//! - [`npy`]: blocks of rows of a `.npy` matrix read on demand, for files too large to hold.
//! - [`atomic`]: files written under a temporary name and renamed into place when complete.
//! - [`StateScale`]: optional per-coordinate scaling for learning. Scale only, never shift: the
//!   origin must stay the equilibrium.
//!
//! Every random choice draws from a stream keyed by `(seed, purpose, index)`
//! ([`lilad_systems::rng`]), so results are bit-identical whatever the number of threads.
//!
//! ```
//! use lilad_dataset::{PoolConfig, PrefixLength, PromptSampler, TaskPool, TestProtocol};
//! use lilad_systems::SystemSpec;
//!
//! let spec = SystemSpec::builtin("sp").unwrap();
//! let config = PoolConfig { tasks: 4, pairs_per_task: 64, rollout_steps: 16, seed: 1 };
//! let pool = TaskPool::generate(&spec, &config, || {});
//! assert_eq!((pool.tasks(), pool.pairs_per_task(), pool.dim()), (4, 64, 2));
//! // Batch k of 2 prompts of 9 pairs: a pure function of (seed, k).
//! let sampler = PromptSampler::new(&pool, 2, PrefixLength::Fixed(9), 7);
//! let batch = sampler.batch(0);
//! assert_eq!(batch.x.len(), 2 * 9 * 2);
//! assert_eq!(batch, sampler.batch(0));
//! let protocol = TestProtocol::with_context_pairs(&spec, 16);
//! assert_eq!(protocol.tasks[0].context_x.len(), 16 * 2);
//! ```
//!
//! `cargo run -p lilad-dataset --example pool_round_trip` generates a small pool, saves and
//! loads it, draws a prompt batch and builds the test protocol;
//! `cargo run --release -p lilad-dataset --example duffing_trajectories -- OUT_DIR` records
//! trajectories of a damped Duffing oscillator in the layout [`TrajectorySet::read_dir`] reads.

pub mod atomic;
pub mod beta;
pub mod comparison;
mod error;
pub mod evaluation;
mod format;
pub mod npy;
mod pairs;
mod pool;
mod prompts;
mod protocol;
pub mod recorded;
mod scale;
pub mod stress;

pub use beta::{BetaSuggestion, TaskBeta, suggest_beta};
pub use comparison::{
    BootstrapConfig, Comparison, ComparisonError, PairedSample, Verdict, compare,
};
pub use error::{PoolError, QUOTE_LIMIT, RecordedError, quoted};
pub use evaluation::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, Evaluation, EvaluationError, MethodRollout,
    RolloutScore, Summary, evaluate, evaluate_protocols,
};
pub use format::{HeldOutHeader, RecordedHeader};
pub use pairs::task_pairs;
pub use pool::{PoolConfig, RECORDED_FINGERPRINT, TaskPool};
pub use prompts::{PrefixLength, PromptBatch, PromptSampler};
pub use protocol::{TestProtocol, TestTask};
pub use recorded::{EquilibriumCheck, RecordedTask, Trajectory, TrajectorySet};
pub use scale::StateScale;
pub use stress::{StressAxis, StressCell, StressSweep};
