//! [`TrainConfig`]: everything a training run depends on, as TOML.
//!
//! A run is a pure function of its configuration and its pool: the prompts of step `k` come from
//! the stream `(seed, k)`, the learning rate of step `k` from the schedule, the phase of step `k`
//! from `switch_every`. Three [`Profile`]s give complete configurations per system; a user's TOML
//! file overrides any of them.

use std::path::Path;

use lilad_icl_transformer::InContextTransformerConfig;
use lilad_lyapunov::LyapunovConfig;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;

/// What is trained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// `G` alone on the data term: the paper's ICL baseline.
    Icl,
    /// Algorithm 1: `G` and `V` in alternation.
    Lilad,
}

impl Method {
    /// The name used on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Method::Icl => "icl",
            Method::Lilad => "lilad",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "icl" => Ok(Method::Icl),
            "lilad" => Ok(Method::Lilad),
            other => Err(format!(
                "unknown method `{other}` for this trainer: expected icl or lilad"
            )),
        }
    }
}

/// The data term `l(G(x | C_j), f(x))` averaged over tasks and prefixes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DataLoss {
    /// The Euclidean norm `|G - f|`, as in the paper's loss.
    Norm,
    /// The squared norm `|G - f|^2`.
    Squared,
}

/// The run profiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// Seconds per system: checks the whole pipeline, not the numbers.
    Smoke,
    /// A model small enough for a 2-core CPU, trained long enough to be good.
    Quick,
    /// The paper's Table 2: sizes, context, pool, iterations, learning rates.
    Paper,
}

impl Profile {
    /// The profile's name.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Smoke => "smoke",
            Profile::Quick => "quick",
            Profile::Paper => "paper",
        }
    }
}

impl std::str::FromStr for Profile {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "smoke" => Ok(Profile::Smoke),
            "quick" => Ok(Profile::Quick),
            "paper" => Ok(Profile::Paper),
            other => Err(format!(
                "unknown profile `{other}`: expected smoke, quick or paper"
            )),
        }
    }
}

/// Sizes of the GPT-2 behind `G` and `V` (the paper uses one size for both).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSizes {
    /// Width of the residual stream.
    pub d_model: usize,
    /// Transformer blocks.
    pub n_layer: usize,
    /// Attention heads.
    pub n_head: usize,
    /// Context pairs `n`: prompts have `n + 1` pairs, so prefixes `0..=n` are trained.
    pub context: usize,
}

/// The output warping of `V`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WarpConfig {
    /// Scale `c` of the tanh squashing.
    pub c: f64,
    /// Width `delta` of the smoothed ReLU.
    pub delta: f64,
    /// Weight `eps` of `|x|^2`.
    pub eps: f64,
}

/// Learning-rate schedule of one optimiser: linear warm-up, then cosine decay.
///
/// `lr(k) = peak * (k + 1) / warmup` for `k < warmup`, then
/// `peak * (final + (1 - final) * (1 + cos(pi * t)) / 2)` with `t` going from 0 to 1 over the
/// remaining steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    /// Peak learning rate.
    pub learning_rate: f64,
    /// Warm-up steps.
    pub warmup_steps: u64,
    /// The last learning rate as a fraction of the peak (1 keeps it constant).
    pub final_fraction: f64,
}

/// A complete training configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// ICL or LILAD.
    pub method: Method,
    /// Seed of the model initialisation and of the prompt streams.
    pub seed: u64,
    /// Optimisation steps, counted over both phases.
    pub steps: u64,
    /// Prompts (tasks) per batch.
    pub batch_tasks: usize,
    /// Shards each batch is cut into for the step's gradient, computed in parallel and summed
    /// (the same gradient up to rounding, see [`crate::shard`]). It is part of the
    /// configuration, not taken from the machine, so a run gives the same numbers everywhere;
    /// the number of CPU cores is a good value on a CPU, 1 on a GPU. A configuration file
    /// without it gets 1: one graph per step.
    #[serde(default = "one_shard")]
    pub batch_shards: usize,
    /// Data term.
    pub data_loss: DataLoss,
    /// Weight `lambda` of the Lyapunov term in `G`'s loss (LILAD).
    pub lambda: f64,
    /// `K_sw`: steps per phase before switching between `G` and `V` (LILAD).
    pub switch_every: u64,
    /// Schedule of `G`'s optimiser.
    pub dynamics: Schedule,
    /// Schedule of `V`'s optimiser (LILAD).
    pub lyapunov: Schedule,
    /// Per-parameter gradient norm clipping (0 switches it off).
    pub grad_clip: f64,
    /// Model sizes.
    pub model: ModelSizes,
    /// Warping of `V`.
    pub warp: WarpConfig,
    /// Tasks in the training pool (the last `validation_tasks` of them are held out).
    pub pool_tasks: usize,
    /// Pairs per pool task.
    pub pairs_per_task: usize,
    /// Held-out validation tasks.
    pub validation_tasks: usize,
    /// Validation batches, each of `batch_tasks` prompts.
    pub validation_batches: u64,
    /// Validate every this many steps (and at the end).
    pub validate_every: u64,
    /// Checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Scale each state coordinate by its root mean square over the pool (scale only, the origin
    /// stays the equilibrium).
    pub scale_states: bool,
}

impl TrainConfig {
    /// The configuration of `profile` for system `system` (one of the builtin names; other
    /// systems get the defaults of the profile).
    pub fn profile(profile: Profile, method: Method, system: &str, state_dim: usize) -> Self {
        let paper_steps = match system {
            "sp" => 300_000,
            "dp" => 500_000,
            "mg" => 400_000,
            "seir" => 800_000,
            _ => 2_000_000,
        };
        let large = state_dim >= 50;
        let base = TrainConfig {
            method,
            seed: 7,
            steps: 4000,
            batch_tasks: 16,
            // The reference machine's two cores (docs/performance.md).
            batch_shards: 2,
            data_loss: DataLoss::Norm,
            lambda: 1.0,
            switch_every: 10,
            dynamics: Schedule {
                learning_rate: 1e-3,
                warmup_steps: 100,
                final_fraction: 0.05,
            },
            lyapunov: Schedule {
                learning_rate: 1e-3,
                warmup_steps: 100,
                final_fraction: 0.05,
            },
            grad_clip: 1.0,
            model: ModelSizes {
                d_model: 32,
                n_layer: 2,
                n_head: 4,
                context: 32,
            },
            warp: WarpConfig {
                c: 1.0,
                delta: 0.1,
                eps: 1e-3,
            },
            pool_tasks: 100,
            pairs_per_task: 2000,
            validation_tasks: 10,
            validation_batches: 4,
            validate_every: 500,
            checkpoint_every: 1000,
            scale_states: true,
        };
        match profile {
            Profile::Smoke => TrainConfig {
                steps: 20,
                batch_tasks: 4,
                switch_every: 5,
                dynamics: Schedule {
                    warmup_steps: 2,
                    ..base.dynamics.clone()
                },
                lyapunov: Schedule {
                    warmup_steps: 2,
                    ..base.lyapunov.clone()
                },
                model: ModelSizes {
                    d_model: 16,
                    n_layer: 1,
                    n_head: 2,
                    context: 16,
                },
                pool_tasks: 12,
                pairs_per_task: 200,
                validation_tasks: 2,
                validation_batches: 1,
                validate_every: 10,
                checkpoint_every: 10,
                ..base
            },
            Profile::Quick => base,
            Profile::Paper => {
                let (gpt2, context, tasks, pairs) = if large {
                    ((512, 12, 8), 256, 60, 200_000)
                } else {
                    ((128, 6, 4), 128, 100, 100_000)
                };
                let lr = |learning_rate| Schedule {
                    learning_rate,
                    warmup_steps: 0,
                    final_fraction: 1.0,
                };
                TrainConfig {
                    steps: paper_steps,
                    batch_tasks: 32,
                    // A GPU's kernels take the whole batch at once; shards pay on CPUs, whose
                    // element-wise kernels run on one thread per graph.
                    batch_shards: 1,
                    // Table 2: 5e-7 for the pendulum's G, 1e-8 otherwise.
                    dynamics: lr(if system == "sp" { 5e-7 } else { 1e-8 }),
                    lyapunov: lr(1e-8),
                    grad_clip: 0.0,
                    model: ModelSizes {
                        d_model: gpt2.0,
                        n_layer: gpt2.1,
                        n_head: gpt2.2,
                        context,
                    },
                    pool_tasks: tasks,
                    pairs_per_task: pairs,
                    validate_every: 5000,
                    checkpoint_every: 10_000,
                    ..base
                }
            }
        }
    }

    /// Reads a configuration from a TOML file and validates it.
    pub fn from_toml_file(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrainError::Io {
            action: "reading",
            path: path.to_owned(),
            source,
        })?;
        let config: Self = toml::from_str(&text).map_err(|err| TrainError::ConfigFile {
            path: path.to_owned(),
            message: err.to_string(),
        })?;
        config.validate().map_err(|err| match err {
            TrainError::Config { field, message } => TrainError::ConfigFile {
                path: path.to_owned(),
                message: format!("field `{field}`: {message}"),
            },
            other => other,
        })?;
        Ok(config)
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a training config always serialises")
    }

    /// Checks every field, naming the first one that is wrong and how to fix it.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |field: &str, message: String| {
            Err(TrainError::Config {
                field: field.to_string(),
                message,
            })
        };
        if self.steps == 0 {
            return bad("steps", "must be at least 1".into());
        }
        if self.batch_tasks == 0 {
            return bad("batch_tasks", "must be at least 1".into());
        }
        if self.batch_shards == 0 || self.batch_shards > self.batch_tasks {
            return bad(
                "batch_shards",
                format!(
                    "must lie in 1..=batch_tasks ({}), got {}; 1 computes each step's gradient \
                     in one graph",
                    self.batch_tasks, self.batch_shards
                ),
            );
        }
        if !(self.lambda.is_finite() && self.lambda >= 0.0) {
            return bad(
                "lambda",
                format!("must be finite and >= 0, got {}", self.lambda),
            );
        }
        if self.switch_every == 0 {
            return bad("switch_every", "must be at least 1 step per phase".into());
        }
        for (name, s) in [("dynamics", &self.dynamics), ("lyapunov", &self.lyapunov)] {
            if !(s.learning_rate.is_finite() && s.learning_rate > 0.0) {
                return bad(
                    &format!("{name}.learning_rate"),
                    format!("must be positive, got {}", s.learning_rate),
                );
            }
            if !(0.0..=1.0).contains(&s.final_fraction) {
                return bad(
                    &format!("{name}.final_fraction"),
                    format!("must lie in [0, 1], got {}", s.final_fraction),
                );
            }
        }
        if !(self.grad_clip.is_finite() && self.grad_clip >= 0.0) {
            return bad(
                "grad_clip",
                format!("must be >= 0 (0 = off), got {}", self.grad_clip),
            );
        }
        let m = &self.model;
        if m.context == 0 {
            return bad("model.context", "must be at least 1 pair".into());
        }
        if m.context + 1 > self.pairs_per_task {
            return bad(
                "model.context",
                format!(
                    "prompts of context + 1 = {} pairs need pairs_per_task >= {}, got {}",
                    m.context + 1,
                    m.context + 1,
                    self.pairs_per_task
                ),
            );
        }
        if self.validation_tasks == 0 || self.validation_tasks >= self.pool_tasks {
            return bad(
                "validation_tasks",
                format!(
                    "must lie in 1..pool_tasks ({}), got {}",
                    self.pool_tasks, self.validation_tasks
                ),
            );
        }
        for (name, v) in [
            ("validation_batches", self.validation_batches),
            ("validate_every", self.validate_every),
            ("checkpoint_every", self.checkpoint_every),
        ] {
            if v == 0 {
                return bad(name, "must be at least 1".into());
            }
        }
        self.dynamics_config(1)
            .validate()
            .or_else(|err| bad("model", err.to_string()))?;
        if self.method == Method::Lilad {
            self.lyapunov_config(1)
                .validate()
                .or_else(|err| bad("warp", err.to_string()))?;
        }
        Ok(())
    }

    /// The configuration of `G` for `state_dim`-dimensional states.
    pub fn dynamics_config(&self, state_dim: usize) -> InContextTransformerConfig {
        let m = &self.model;
        InContextTransformerConfig::new(state_dim, state_dim)
            .with_d_model(m.d_model)
            .with_n_layer(m.n_layer)
            .with_n_head(m.n_head)
            .with_max_context(m.context)
    }

    /// The configuration of `V` for `state_dim`-dimensional states.
    pub fn lyapunov_config(&self, state_dim: usize) -> LyapunovConfig {
        let mut transformer = self.dynamics_config(state_dim);
        transformer.output_dim = 1;
        LyapunovConfig::new(transformer)
            .with_c(self.warp.c)
            .with_delta(self.warp.delta)
            .with_eps(self.warp.eps)
    }

    /// Whether step `k` (0-based) trains `V` rather than `G`: phases of `switch_every` steps,
    /// `G` first. Always false for ICL.
    pub fn is_lyapunov_step(&self, step: u64) -> bool {
        self.method == Method::Lilad && (step / self.switch_every) % 2 == 1
    }
}

/// A configuration file without `batch_shards` computes each step in one graph.
fn one_shard() -> usize {
    1
}

impl Schedule {
    /// The learning rate of step `k` of a run of `steps` steps.
    pub fn at(&self, k: u64, steps: u64) -> f64 {
        if k < self.warmup_steps {
            return self.learning_rate * (k + 1) as f64 / self.warmup_steps as f64;
        }
        let span = steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let t = ((k - self.warmup_steps) as f64 / span).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
        self.learning_rate * (self.final_fraction + (1.0 - self.final_fraction) * cosine)
    }
}
