//! Training of LILAD's in-context models (paper, "LILAD Training", Algorithm 1; ICL in the
//! appendix "Baselines").
//!
//! - [`TrainConfig`]: every setting of a run (TOML, validated), with the [`Profile`]s `smoke`,
//!   `quick` and `paper`.
//! - [`Trainer`]: one step of ICL (`G` on the data term) or of Algorithm 1 (`G` on the data term
//!   plus `lambda` times the Lyapunov violation with `V` frozen, then `V` on the violation with
//!   `G` frozen, switching every `K_sw` steps), and validation on held-out tasks.
//! - [`run`]: a whole run into a directory, with metrics, atomic checkpoints, exact resume and
//!   the trained model ([`TrainedModel`]).
//! - [`shard`]: a step's gradient as the sum of its batch shards' gradients, computed in
//!   parallel.

mod checkpoint;
mod config;
mod error;
mod loss;
mod model;
mod run;
pub mod shard;
mod trainer;

pub use checkpoint::{CHECKPOINTS_DIR, replace_dir, write_atomic};
pub use config::{
    DataLoss, LyapunovLossConfig, Method, ModelSizes, Profile, Schedule, TrainConfig,
    ViolationForm, WarpConfig,
};
pub use error::TrainError;
pub use loss::{data_loss, violation_loss};
pub use model::{DYNAMICS_DIR, LYAPUNOV_DIR, TRAINED_FILE, TrainedInfo, TrainedModel};
pub use run::{
    CONFIG_FILE, Event, METRICS_FILE, MODEL_DIR, MetricsRecord, RunOptions, RunOutcome,
    read_metrics, run,
};
pub use trainer::{LyapunovDiagnostics, Phase, StepMetrics, Trainer, ValidationMetrics};
