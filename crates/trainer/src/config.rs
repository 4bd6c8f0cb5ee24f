//! [`TrainConfig`]: everything a training run depends on, as TOML.
//!
//! A run is a pure function of its configuration and its pool: the prompts of step `k` come from
//! the stream `(seed, k)`, the learning rate of step `k` from the schedule, the phase of step `k`
//! from `switch_every`. Three [`Profile`]s give complete configurations per system; a user's TOML
//! file overrides any of them.

use std::path::Path;

use lilad_icl_transformer::{InContextTransformerConfig, MatrixLayout};
use lilad_lyapunov::LyapunovConfig;
pub use lilad_systems::TrainDefaults;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;

/// What is trained: ICL or LILAD (the trained bundle's own tag).
pub use lilad_lyapunov::Method;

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
    /// `G(x | C) = M(x | C) x`, zero at the origin for every context (docs/models.md); `V`
    /// is unaffected. A file without the field gets `false`, the paper's output layer.
    #[serde(default)]
    pub fixed_origin: bool,
    /// How `G`'s head fills `M` with `fixed_origin` (docs/models.md): `rows` or `columns`, the
    /// same family of models computed with or without a copy of the head's weight. A file
    /// without the field gets `rows`: a configuration that names no layout describes a model
    /// in the rows layout.
    #[serde(default)]
    pub matrix_layout: MatrixLayout,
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
    /// Rows of `V`'s context-conditioned quadratic part `|L(C) x|^2` (0: the paper's warping
    /// alone; a file without the field gets 0).
    #[serde(default)]
    pub quadratic_rank: usize,
    /// Read `L` at each query, `|L(x | C) x|^2`, instead of at the origin (a file without the
    /// field gets `false`).
    #[serde(default)]
    pub quadratic_per_state: bool,
}

/// How a decrease violation `max(V(x') - beta V(x), 0)` enters a loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViolationForm {
    /// The paper's: the violation itself, in units of `V`. Shrinking `V` shrinks it, so the
    /// learned part of `V` is pushed toward zero and the `eps |x|^2` floor left to certify.
    #[default]
    Absolute,
    /// Divided by `V(x)`: `max(V(x') / V(x) - beta, 0)`. Unchanged when `V` is scaled, so
    /// nothing rewards a small `V`, and states near the origin weigh as much as far ones.
    Relative,
}

/// The terms of `V`'s training that the paper leaves at their simplest: all default to the
/// paper's loss.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LyapunovLossConfig {
    /// How violations enter both phases' losses.
    pub violation: ViolationForm,
    /// Training margin `m`: both phases aim at `V(x') <= beta (1 - m) V(x)`, so the test-time
    /// check at plain `beta` has slack. In `[0, 1)`.
    pub margin: f64,
    /// Weight of the violation on the pool's true transitions `(x_j, y_j)` in `V`'s phase
    /// (0: `V` sees only `G`'s predictions, as in the paper).
    pub true_transitions: f64,
}

/// `V` trained alone after the alternation, `G` frozen at its last weights (LILAD).
///
/// In the alternation every `V` step that certifies more of `G`'s predictions also pulls `G`
/// (through `lambda`) away from the data; here `V` is fitted to the `G` that will be certified
/// and `G` does not move. The fit stops at the first validation whose violation rate is at most
/// `stop_at_violation` (the one at the end of the alternation included, so a `V` that already
/// certifies `G` gets no extra step), or after `max_steps`. Stopping on held-out validation
/// tasks keeps the test tasks out of the choice.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LyapunovFit {
    /// At most this many steps of `V` after the alternation's `steps`.
    pub max_steps: u64,
    /// `V`'s learning rate at the fit's first step (its optimiser state carries over).
    pub learning_rate: f64,
    /// The last learning rate as a fraction of the first: cosine decay over `max_steps`.
    pub final_fraction: f64,
    /// Validate every this many steps of the fit.
    pub validate_every: u64,
    /// Stop at a validation violation rate at most this (in `[0, 1]`); without it the fit runs
    /// all `max_steps`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_at_violation: Option<f64>,
}

impl LyapunovFit {
    /// The fit's learning-rate schedule over its `max_steps`: no warm-up, then cosine decay.
    pub fn schedule(&self) -> Schedule {
        Schedule {
            learning_rate: self.learning_rate,
            warmup_steps: 0,
            final_fraction: self.final_fraction,
        }
    }

    /// The learning rate of the fit's step `j` (0-based).
    pub fn learning_rate_at(&self, j: u64) -> f64 {
        self.schedule().at(j, self.max_steps)
    }
}

/// LILAD started from a trained `G` instead of the seeded initialisation (a deviation from the
/// paper, which trains both from scratch): the run's first `lyapunov_steps` steps train `V`
/// alone on that `G`, frozen, and the alternation's `G` phases then go on from it with `G`'s
/// schedule over the remaining steps. The `G` comes from outside the configuration (the ICL
/// model of the same pool, sizes and seed; [`RunOptions::initial_dynamics`](crate::RunOptions)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WarmStart {
    /// Steps of `V` alone before the alternation, counted in `steps`.
    pub lyapunov_steps: u64,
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
    /// Steps of each `V` phase, when they differ from `G`'s `switch_every` (LILAD): a cycle is
    /// `switch_every` steps of `G`, then this many of `V`. A file without it gets
    /// `switch_every`, the paper's alternation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lyapunov_switch_every: Option<u64>,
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
    /// `V`'s loss terms beyond the paper's (a file without the table gets the paper's loss).
    #[serde(default)]
    pub lyapunov_loss: LyapunovLossConfig,
    /// `V` alone after the alternation (LILAD; a file without the table has none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lyapunov_fit: Option<LyapunovFit>,
    /// `G` from a trained model, `V` first trained alone on it (LILAD; a file without the
    /// table trains both from their seeded initialisation, as the paper does).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_start: Option<WarmStart>,
    /// ICL on LILAD's schedule, the *matched* ICL ([`matched_icl`](Self::matched_icl)): the
    /// steps this schedule gives `V` (a warm start's, the alternation's `V` phases, a fit's)
    /// are skipped, so `G` takes exactly the steps LILAD's `G` takes, with their prompts and
    /// learning rates. With `lambda = 0`, LILAD's `G` is this `G`, bit for bit. A file without
    /// it trains every step.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub lilad_schedule: bool,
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
    /// The configuration of `profile` for `state_dim`-dimensional states of a system whose
    /// own training settings are `system` (a system file's `[train]` table; for a pool
    /// without one, [`TrainDefaults::default`]).
    ///
    /// LILAD starts from the ICL model of the same profile, pool and seed
    /// ([`with_warm_start`](Self::with_warm_start)); [`from_scratch`](Self::from_scratch) is
    /// the paper's Algorithm 1 alone.
    pub fn profile(
        profile: Profile,
        method: Method,
        state_dim: usize,
        system: &TrainDefaults,
    ) -> Self {
        let config = Self::from_scratch(profile, method, state_dim, system);
        match method {
            Method::Lilad => config.with_warm_start(profile, system),
            Method::Icl => config,
        }
    }

    /// LILAD of [`from_scratch`](Self::from_scratch) started from a trained ICL `G`
    /// ([`WarmStart`]): `V` alone for a quarter of ICL's steps, then an alternation of
    /// three eighths of them (two thirds of its steps `G`'s) at a tenth of `G`'s learning
    /// rate, then the `V` fit. At the quick profile: 1000 steps of `V`, 1500 of the
    /// alternation (1000 of `G`), at most 1000 of the fit.
    pub fn with_warm_start(mut self, profile: Profile, system: &TrainDefaults) -> Self {
        let icl = Self::from_scratch(profile, Method::Icl, 1, system).steps;
        let (warm, alternation) = (icl / 4, icl * 3 / 8);
        self.warm_start = Some(WarmStart {
            lyapunov_steps: warm,
        });
        self.steps = warm + alternation;
        if profile != Profile::Paper {
            // A fine-tune of a trained G: a short warm-up, then cosine decay to a tenth.
            self.dynamics = Schedule {
                learning_rate: self.dynamics.learning_rate / 10.0,
                warmup_steps: self.dynamics.warmup_steps / 2,
                final_fraction: 0.1,
            };
        }
        self
    }

    /// The matched ICL of a LILAD configuration: the same `G`, trained on the data term
    /// alone for exactly the steps LILAD's `G` takes ([`lilad_schedule`](Self::lilad_schedule)),
    /// from the same start (a warm start's trained `G`, or the seeded one). What LILAD's
    /// Lyapunov term changes is then LILAD against this ICL: both `G`s have had the same
    /// prompts, learning rates and number of data-loss steps.
    pub fn matched_icl(lilad: &TrainConfig) -> Self {
        Self {
            method: Method::Icl,
            lambda: 0.0,
            lyapunov_fit: None,
            lilad_schedule: true,
            ..lilad.clone()
        }
    }

    /// The configuration of `profile` with LILAD's `G` and `V` both trained from their seeded
    /// initialisation, as the paper's Algorithm 1 does.
    pub fn from_scratch(
        profile: Profile,
        method: Method,
        state_dim: usize,
        system: &TrainDefaults,
    ) -> Self {
        let paper = &system.paper;
        let large = state_dim >= 50;
        let base = TrainConfig {
            method,
            seed: 7,
            // G trains in 10 of every 15 LILAD steps: 6000 give LILAD's G the 4000 steps ICL's
            // G gets, and V 2000 of its own (docs/REPRODUCTION.md, "What moved LILAD").
            steps: match method {
                Method::Icl => 4000,
                Method::Lilad => 6000,
            },
            batch_tasks: 16,
            // One shard per core of a 2-core machine; the numbers do not depend on it.
            batch_shards: 2,
            data_loss: DataLoss::Norm,
            lambda: 1.0,
            switch_every: 10,
            // G 10 steps, V 5: G gets two thirds of the steps.
            lyapunov_switch_every: Some(5),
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
                // G(0 | C) = 0: without it every rollout ends on G's offset near the origin,
                // where the certificate attenuates every step (docs/REPRODUCTION.md, "What
                // moved LILAD").
                fixed_origin: true,
                // Set below, once the profile has chosen d_model.
                matrix_layout: MatrixLayout::Rows,
            },
            warp: WarpConfig {
                c: 1.0,
                delta: 0.1,
                eps: 1e-3,
                // At least the state dimension up to 8 rows: every quadratic Lyapunov function
                // of the small systems is representable; the 100-D PDE contracts in the
                // Euclidean norm, which the floor certifies.
                quadratic_rank: state_dim.clamp(4, 8),
                quadratic_per_state: false,
            },
            lyapunov_loss: LyapunovLossConfig {
                violation: ViolationForm::Relative,
                margin: 0.002,
                true_transitions: 1.0,
            },
            // V fitted alone to the final G until it faults at most 3% of G's validation
            // predictions (docs/REPRODUCTION.md, "What moved LILAD"): G is the alternation's,
            // bit for bit, and the certificate attenuates less of it.
            lyapunov_fit: (method == Method::Lilad).then_some(LyapunovFit {
                max_steps: 1000,
                learning_rate: 3e-4,
                final_fraction: 0.05,
                validate_every: 100,
                stop_at_violation: Some(0.03),
            }),
            warm_start: None,
            lilad_schedule: false,
            pool_tasks: 100,
            pairs_per_task: 2000,
            validation_tasks: 10,
            validation_batches: 4,
            validate_every: 500,
            checkpoint_every: 1000,
            scale_states: true,
        };
        let mut config = match profile {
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
                    ..base.model
                },
                pool_tasks: 12,
                pairs_per_task: 200,
                validation_tasks: 2,
                validation_batches: 1,
                validate_every: 10,
                checkpoint_every: 10,
                lyapunov_fit: base.lyapunov_fit.clone().map(|fit| LyapunovFit {
                    max_steps: 10,
                    validate_every: 5,
                    ..fit
                }),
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
                    steps: paper.steps,
                    batch_tasks: 32,
                    // A GPU's kernels take the whole batch at once; shards pay on CPUs, whose
                    // element-wise kernels run on one thread per graph.
                    batch_shards: 1,
                    // Table 2, as the system file gives it.
                    dynamics: lr(paper.dynamics_learning_rate),
                    lyapunov: lr(1e-8),
                    grad_clip: 0.0,
                    model: ModelSizes {
                        d_model: gpt2.0,
                        n_layer: gpt2.1,
                        n_head: gpt2.2,
                        context,
                        ..base.model
                    },
                    pool_tasks: tasks,
                    pairs_per_task: pairs,
                    validate_every: 5000,
                    checkpoint_every: 10_000,
                    // Algorithm 1 ends on the alternation; at the paper's V rate of 1e-8 a fit
                    // would not move V.
                    lyapunov_fit: None,
                    ..base
                }
            }
        };
        // The PDE's 100 x 100 M on the quick profile's 32-wide stream is applied without
        // forming it; in the columns layout that product reads the head's weight as stored
        // (docs/notes/2026-12-18-performance-history.md). The smaller systems form M and keep the rows layout.
        config.model.matrix_layout = MatrixLayout::without_copies(state_dim, config.model.d_model);
        config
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
        if self.lyapunov_switch_every == Some(0) {
            return bad(
                "lyapunov_switch_every",
                "must be at least 1 step per phase (leave it out for switch_every)".into(),
            );
        }
        for (name, s) in [("dynamics", &self.dynamics), ("lyapunov", &self.lyapunov)] {
            if let Some((field, message)) = schedule_error(name, s) {
                return bad(&field, message);
            }
        }
        let loss = &self.lyapunov_loss;
        if !(0.0..1.0).contains(&loss.margin) {
            return bad(
                "lyapunov_loss.margin",
                format!(
                    "must lie in [0, 1) (training aims at beta (1 - margin)), got {}",
                    loss.margin
                ),
            );
        }
        if !(loss.true_transitions.is_finite() && loss.true_transitions >= 0.0) {
            return bad(
                "lyapunov_loss.true_transitions",
                format!(
                    "must be finite and >= 0 (0 = off), got {}",
                    loss.true_transitions
                ),
            );
        }
        if let Some(fit) = &self.lyapunov_fit {
            if self.method != Method::Lilad {
                return bad(
                    "lyapunov_fit",
                    "only LILAD has a V to fit; remove the table for ICL".into(),
                );
            }
            if let Some((field, message)) = schedule_error("lyapunov_fit", &fit.schedule()) {
                return bad(&field, message);
            }
            if fit.validate_every == 0 {
                return bad("lyapunov_fit.validate_every", "must be at least 1".into());
            }
            if let Some(target) = fit.stop_at_violation
                && !(0.0..=1.0).contains(&target)
            {
                return bad(
                    "lyapunov_fit.stop_at_violation",
                    format!("must lie in [0, 1] (leave it out to run all max_steps), got {target}"),
                );
            }
        }
        if self.lilad_schedule && self.method != Method::Icl {
            return bad(
                "lilad_schedule",
                "only ICL runs on LILAD's schedule (LILAD trains V in the steps it skips); \
                 remove it for LILAD"
                    .into(),
            );
        }
        if let Some(warm) = &self.warm_start {
            if self.method != Method::Lilad && !self.lilad_schedule {
                return bad(
                    "warm_start",
                    "only LILAD, or ICL on LILAD's schedule (lilad_schedule = true), starts from \
                     a trained G; remove the table for ICL"
                        .into(),
                );
            }
            if warm.lyapunov_steps >= self.steps {
                return bad(
                    "warm_start.lyapunov_steps",
                    format!(
                        "must be below steps ({}), which count it: the alternation needs a step",
                        self.steps
                    ),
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
            .with_fixed_origin(m.fixed_origin)
            .with_matrix_layout(Some(m.matrix_layout))
    }

    /// The configuration of `V` for `state_dim`-dimensional states.
    pub fn lyapunov_config(&self, state_dim: usize) -> LyapunovConfig {
        // V reads its raw outputs: G's fixed origin is G's alone.
        let transformer = self
            .dynamics_config(state_dim)
            .with_fixed_origin(false)
            .with_matrix_layout(None);
        LyapunovConfig::with_quadratic(transformer, self.warp.quadratic_rank)
            .with_quadratic_per_state(self.warp.quadratic_per_state)
            .with_c(self.warp.c)
            .with_delta(self.warp.delta)
            .with_eps(self.warp.eps)
    }

    /// Whether step `k` (0-based) trains `V` rather than `G`: cycles of `switch_every` steps of
    /// `G`, then `lyapunov_switch_every` (default `switch_every`) steps of `V`. Always false for
    /// ICL.
    /// Steps past `steps` belong to the [`LyapunovFit`] and train `V`.
    /// With a [`WarmStart`], its first `lyapunov_steps` steps train `V` and the cycles count
    /// from the step after them.
    pub fn is_lyapunov_step(&self, step: u64) -> bool {
        self.method == Method::Lilad && self.is_lyapunov_slot(step)
    }

    /// Whether ICL on LILAD's schedule ([`lilad_schedule`](Self::lilad_schedule)) skips step
    /// `k`: the steps LILAD's schedule gives `V`. Always false otherwise.
    pub fn skips_step(&self, step: u64) -> bool {
        self.method == Method::Icl && self.lilad_schedule && self.is_lyapunov_slot(step)
    }

    /// Whether LILAD's schedule gives step `k` to `V`, whatever the method.
    fn is_lyapunov_slot(&self, step: u64) -> bool {
        let lyapunov_steps = self.lyapunov_switch_every.unwrap_or(self.switch_every);
        let warm = self.warm_start_steps();
        step < warm
            || step >= self.steps
            || (step - warm) % (self.switch_every + lyapunov_steps) >= self.switch_every
    }

    /// Steps of `V` alone at the start ([`WarmStart::lyapunov_steps`], 0 without one).
    pub fn warm_start_steps(&self) -> u64 {
        self.warm_start.as_ref().map_or(0, |w| w.lyapunov_steps)
    }

    /// `G`'s learning rate at step `k`: its schedule over the alternation (the steps after a
    /// warm start's `V` steps), held at its last value once the alternation is over.
    pub fn dynamics_learning_rate(&self, k: u64) -> f64 {
        let warm = self.warm_start_steps();
        let span = self.steps - warm;
        self.dynamics.at(k.clamp(warm, self.steps - 1) - warm, span)
    }

    /// The steps that train `G` with the data term: every step of an ICL run, the `G` phases
    /// of LILAD's alternation (and of the matched ICL's, which skips the rest).
    pub fn dynamics_steps(&self) -> u64 {
        if self.method == Method::Icl && !self.lilad_schedule {
            return self.steps;
        }
        (0..self.steps)
            .filter(|&k| !self.is_lyapunov_slot(k))
            .count() as u64
    }

    /// The most steps a run takes: the alternation's `steps` and the [`LyapunovFit`]'s.
    pub fn max_steps(&self) -> u64 {
        self.steps + self.lyapunov_fit.as_ref().map_or(0, |fit| fit.max_steps)
    }
}

/// The first wrong field of schedule `s` (its table named `table`) and what is wrong with it.
fn schedule_error(table: &str, s: &Schedule) -> Option<(String, String)> {
    if !(s.learning_rate.is_finite() && s.learning_rate > 0.0) {
        return Some((
            format!("{table}.learning_rate"),
            format!("must be positive, got {}", s.learning_rate),
        ));
    }
    if !(0.0..=1.0).contains(&s.final_fraction) {
        return Some((
            format!("{table}.final_fraction"),
            format!("must lie in [0, 1], got {}", s.final_fraction),
        ));
    }
    None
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The pendulum's training settings, as its system file gives them.
    fn sp() -> TrainDefaults {
        lilad_systems::SystemSpec::builtin("sp").unwrap().train
    }

    #[test]
    fn the_profiles_start_lilad_from_icl_and_from_scratch_is_algorithm_1() {
        for profile in [Profile::Smoke, Profile::Quick, Profile::Paper] {
            let icl = TrainConfig::profile(profile, Method::Icl, 2, &sp());
            let lilad = TrainConfig::profile(profile, Method::Lilad, 2, &sp());
            let warm = lilad
                .warm_start
                .as_ref()
                .expect("the profile's LILAD starts warm");
            // A quarter of ICL's steps of V, then three eighths of alternation.
            assert_eq!(warm.lyapunov_steps, icl.steps / 4, "{profile:?}");
            assert_eq!(
                lilad.steps,
                icl.steps / 4 + icl.steps * 3 / 8,
                "{profile:?}"
            );
            assert_eq!(
                lilad.model, icl.model,
                "{profile:?}: the G it starts from fits"
            );
            let scratch = TrainConfig::from_scratch(profile, Method::Lilad, 2, &sp());
            assert!(scratch.warm_start.is_none());
            assert_eq!(
                icl,
                TrainConfig::from_scratch(profile, Method::Icl, 2, &sp())
            );
            lilad.validate().unwrap();
        }
        // The paper profile reads the system file's [train.paper].
        let paper = TrainConfig::profile(Profile::Paper, Method::Icl, 2, &sp());
        assert_eq!((paper.steps, paper.dynamics.learning_rate), (300_000, 5e-7));
        let other = TrainConfig::profile(Profile::Paper, Method::Icl, 2, &TrainDefaults::default());
        assert_eq!(
            (other.steps, other.dynamics.learning_rate),
            (2_000_000, 1e-8)
        );
        let quick = TrainConfig::profile(Profile::Quick, Method::Lilad, 2, &sp());
        assert_eq!(
            (
                quick.steps,
                quick.dynamics.learning_rate,
                quick.dynamics.warmup_steps
            ),
            (2500, 1e-4, 50)
        );
        // G's schedule starts after the V steps and spans the alternation.
        assert_eq!(quick.dynamics_learning_rate(0), quick.dynamics.at(0, 1500));
        assert_eq!(
            quick.dynamics_learning_rate(1000),
            quick.dynamics.at(0, 1500)
        );
        assert_eq!(quick.dynamics_learning_rate(1049), 1e-4);
        assert_eq!(
            quick.dynamics_learning_rate(2499),
            quick.dynamics.at(1499, 1500)
        );
        assert_eq!(
            quick.dynamics_learning_rate(3000),
            quick.dynamics.at(1499, 1500)
        );
    }

    #[test]
    fn phases_alternate_g_first_with_their_own_lengths() {
        let mut config = TrainConfig::from_scratch(Profile::Smoke, Method::Lilad, 2, &sp());
        config.switch_every = 3;
        config.lyapunov_switch_every = None;
        let phases = |config: &TrainConfig| -> String {
            (0..12)
                .map(|k| if config.is_lyapunov_step(k) { 'V' } else { 'G' })
                .collect()
        };
        assert_eq!(phases(&config), "GGGVVVGGGVVV");
        config.lyapunov_switch_every = Some(1);
        assert_eq!(phases(&config), "GGGVGGGVGGGV");
        // A warm start's V steps first, the cycles counted from their end.
        config.lyapunov_switch_every = None;
        config.warm_start = Some(WarmStart { lyapunov_steps: 2 });
        assert_eq!(phases(&config), "VVGGGVVVGGGV");
        config.warm_start = None;
        config.method = Method::Icl;
        assert_eq!(phases(&config), "GGGGGGGGGGGG");
        config.method = Method::Lilad;
        config.lyapunov_switch_every = Some(0);
        let err = config.validate().unwrap_err().to_string();
        assert!(err.contains("lyapunov_switch_every"), "{err}");
    }
}
