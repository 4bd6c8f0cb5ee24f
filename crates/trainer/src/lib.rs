//! Training of LILAD's in-context models (paper, "LILAD Training", Algorithm 1; ICL in the
//! appendix "Baselines").
//!
//! - [`TrainConfig`]: every setting of a run (TOML, validated), with the [`Profile`]s `smoke`,
//!   `quick` and `paper`.
//! - [`Trainer`]: one step of ICL (`G` on the data term) or of Algorithm 1 (`G` on the data term
//!   plus `lambda` times the Lyapunov violation with `V` frozen, then `V` on the violation with
//!   `G` frozen, switching every `K_sw` steps), optionally [`LyapunovFit`] (`V` alone at the
//!   end, `G` frozen), and validation on held-out tasks.
//! - [`run`]: a whole run into a directory, with metrics, atomic checkpoints, exact resume and
//!   the trained model ([`lilad_lyapunov::TrainedModel`], which lives beside the models so
//!   that inference depends on no trainer item).
//! - [`shard`]: a step's gradient as the sum of its batch shards' gradients, computed in
//!   parallel.
//!
//! ```
//! use lilad_dataset::{PoolConfig, TaskPool};
//! use lilad_systems::SystemSpec;
//! use lilad_tensor::BackendKind;
//! use lilad_trainer::{Method, Profile, TrainConfig, Trainer};
//!
//! let spec = SystemSpec::builtin("sp").unwrap();
//! // Algorithm 1 from scratch: the profiles' LILAD starts from a trained ICL `G` instead
//! // (`TrainConfig::profile`, [`Trainer::start_from`]).
//! let mut config = TrainConfig::from_scratch(Profile::Smoke, Method::Lilad, spec.dim(), &spec.train);
//! config.validate().unwrap();
//! config.model.context = 8;
//! let pool_config = PoolConfig { tasks: 4, pairs_per_task: 16, rollout_steps: 8, seed: 1 };
//! let pool = TaskPool::generate(&spec, &pool_config, || {});
//! let device = BackendKind::default().autodiff_device();
//! let mut trainer = Trainer::new(config, &pool, spec.beta, device).unwrap();
//! let step = trainer.train_step().unwrap();
//! assert!(step.loss.is_finite());
//! assert_eq!(trainer.step_index(), 1);
//! ```
//!
//! `cargo run -p lilad-trainer --example train_smoke [-- icl|lilad [OUT_DIR]]` trains a few
//! dozen steps in the smoke profile on a tiny pool and writes the run (and its model).

mod checkpoint;
mod config;
mod error;
mod loss;
mod run;
pub mod shard;
mod trainer;

pub use checkpoint::{CHECKPOINTS_DIR, replace_dir};
pub use config::{
    DataLoss, LyapunovFit, LyapunovLossConfig, Method, ModelSizes, Profile, Schedule, TrainConfig,
    TrainDefaults, ViolationForm, WarmStart, WarpConfig,
};
pub use error::TrainError;
/// The layout of `G`'s matrix, a field of [`ModelSizes`].
pub use lilad_icl_transformer::MatrixLayout;
pub use loss::{data_loss, violation_loss};
pub use run::{
    CONFIG_FILE, Event, LOCK_FILE, METRICS_FILE, MODEL_DIR, MetricsRecord, RunOptions, RunOutcome,
    read_metrics, run,
};
pub use trainer::{LyapunovDiagnostics, Phase, StepMetrics, Trainer, ValidationMetrics};
