//! [`Trainer`]: one training step of ICL or of Algorithm 1, and validation.
//!
//! A LILAD step `k` is one of two phases, switching every `K_sw = switch_every` steps (`G`
//! first):
//!
//! - `G` phase: `loss = data(G) + lambda * violation(V, G)`. The gradient flows through `V` into
//!   `G`, but only `G`'s optimiser steps: `V`'s parameters and its optimiser state do not change.
//! - `V` phase: `loss = violation(V, G.detach())`. `G`'s output is detached, so no gradient
//!   reaches `G`, and only `V`'s optimiser steps.
//!
//! In each phase the frozen model runs with its parameters untracked (`no_grad` on the shard's
//! fork), so autodiff builds no graph for what does not depend on the trained model and the
//! backward pass computes no gradient that the step would throw away.
//!
//! After the alternation's `steps`, an optional [`LyapunovFit`](crate::LyapunovFit) trains `V`
//! alone (every step a `V` step, `G` frozen and run on the inner backend) until a validation
//! finds `V` faulting few enough of `G`'s predictions ([`Trainer::observe_validation`]).
//!
//! `V` at the states, at `G`'s predictions and at the origin comes from one encoded context per
//! step ([`LyapunovModel::training_values`]).
//!
//! Each step's gradient is the sum over `batch_shards` shards of the batch, computed in
//! parallel on forks of the models ([`crate::shard`]).
//!
//! States are divided by the pool's [`StateScale`] (when enabled) before they reach the models;
//! a Lyapunov function in scaled coordinates is one in the original coordinates too (`V(S^-1 x)`).

use burn::module::Module;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{GradientsParams, ModuleOptimizer};
use lilad_dataset::{PrefixLength, PromptBatch, PromptSampler, StateScale, TaskPool};
use lilad_icl_transformer::InContextTransformer;
use lilad_lyapunov::{LyapunovModel, LyapunovValues};
use lilad_tensor::{Device, FusedAdam, Tensor, tensor_from_f32, tensor_to_vec};
use serde::{Deserialize, Serialize};

use crate::config::{DataLoss, LyapunovLossConfig, Method, TrainConfig};
use crate::error::TrainError;
use crate::loss::{data_loss, violation_loss};
use crate::shard::{BatchShard, batch_shards, sum_gradients};

/// Which model a step trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// `G` (every ICL step).
    Dynamics,
    /// `V`.
    Lyapunov,
}

/// What one step measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    /// The step (0-based).
    pub step: u64,
    /// The model trained.
    pub phase: Phase,
    /// The data term.
    pub data_loss: f32,
    /// The mean decrease violation (LILAD).
    pub violation: Option<f32>,
    /// The loss that was minimised.
    pub loss: f32,
    /// Learning rate of `G` at this step.
    pub lr_dynamics: f64,
    /// Learning rate of `V` at this step (LILAD).
    pub lr_lyapunov: Option<f64>,
}

/// Held-out validation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValidationMetrics {
    /// The data term (the configured loss) over the validation prompts, every prefix.
    pub data_loss: f32,
    /// Share of validation queries whose prediction violates `V(G(x)) < beta V(x)` (LILAD).
    pub violation_rate: Option<f32>,
    /// What `V` looks like on the validation queries (LILAD).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lyapunov: Option<LyapunovDiagnostics>,
}

/// How `V` certifies on held-out prompts, at plain `beta` (the test-time condition).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LyapunovDiagnostics {
    /// Share of queries whose true transition violates `V(y) < beta V(x)`.
    pub true_violation_rate: f32,
    /// Share of queries where the smoothed ReLU is flat (`c tanh(Vraw(x)) <= c tanh(Vraw(0))`):
    /// there the network part is zero and passes no gradient.
    pub flat_share: f32,
    /// Mean share of `V(x)` that is the network part.
    pub network_share: f32,
    /// Mean share of `V(x)` that is the quadratic part `|L(C) x|^2`.
    pub quadratic_share: f32,
}

/// The models and optimisers of a run, and where it stands.
pub struct Trainer<'p> {
    pub(crate) config: TrainConfig,
    pub(crate) beta: f64,
    pub(crate) scale: StateScale,
    pub(crate) device: Device,
    pub(crate) dynamics: InContextTransformer,
    pub(crate) lyapunov: Option<LyapunovModel>,
    pub(crate) dynamics_optim: ModuleOptimizer,
    pub(crate) lyapunov_optim: Option<ModuleOptimizer>,
    /// The next step to run. Never a step the schedule skips ([`TrainConfig::skips_step`]).
    pub(crate) step: u64,
    /// The step run last by this trainer (`None` before its first): with skipped steps after
    /// it, `step` may lie further on.
    pub(crate) ran: Option<u64>,
    /// Whether the [`crate::config::LyapunovFit`] met its target and ended the run early.
    pub(crate) fit_done: bool,
    /// A warm-started run whose `G` has not been given yet ([`Trainer::start_from`]).
    pub(crate) needs_dynamics: bool,
    train_prompts: PromptSampler<'p>,
    validation_prompts: PromptSampler<'p>,
}

/// Whether a multiple of `every` lies in `(from, to]`: going from step index `from` to `to`
/// passed one.
pub(crate) fn crosses_multiple(from: u64, to: u64, every: u64) -> bool {
    to / every > from / every
}

/// The first step a run of `config` runs (past the steps its schedule skips).
fn first_step(config: &TrainConfig) -> u64 {
    (0..config.max_steps())
        .find(|&k| !config.skips_step(k))
        .unwrap_or(config.max_steps())
}

/// Validation prompts come from their own stream, so they never coincide with training batches.
const VALIDATION_SEED_OFFSET: u64 = 0x005e_ed0f_7a11;

impl<'p> Trainer<'p> {
    /// A fresh run: models initialised from `config.seed` on `device` (an autodiff device).
    ///
    /// `beta` is the system's decrease rate.
    pub fn new(
        config: TrainConfig,
        pool: &'p TaskPool,
        beta: f64,
        device: Device,
    ) -> Result<Self, TrainError> {
        config.validate()?;
        if !(beta > 0.0 && beta < 1.0) {
            return Err(TrainError::Config {
                field: "beta".into(),
                message: format!("the system's beta must lie in (0, 1), got {beta}"),
            });
        }
        if pool.tasks() <= config.validation_tasks {
            return Err(TrainError::Pool(format!(
                "{} tasks cannot hold {} validation tasks and leave any for training",
                pool.tasks(),
                config.validation_tasks
            )));
        }
        let prompt_pairs = config.model.context + 1;
        if pool.pairs_per_task() < prompt_pairs {
            return Err(TrainError::Pool(format!(
                "prompts of {prompt_pairs} pairs need that many pairs per task; the pool has {}",
                pool.pairs_per_task()
            )));
        }
        let dim = pool.dim();
        // Weights come from the configuration's seed on the host, not from the backend's
        // generator: the same run gives the same models whatever else runs in the process.
        let dynamics = config
            .dynamics_config(dim)
            .try_init_seeded(config.seed, &device)?;
        let lyapunov = match config.method {
            Method::Lilad => Some(
                config
                    .lyapunov_config(dim)
                    .try_init_seeded(config.seed, &device)?,
            ),
            Method::Icl => None,
        };
        // burn's Adam, its steps fused into one pass per parameter (the same numbers).
        let optimiser = |clip: f64| {
            let optimiser = ModuleOptimizer::from(FusedAdam::default());
            if clip > 0.0 {
                optimiser.with_grad_clipping(GradientClippingConfig::Norm(clip as f32).init())
            } else {
                optimiser
            }
        };
        let scale = if config.scale_states {
            StateScale::from_pool(pool)
        } else {
            StateScale::identity(dim)
        };
        let (train_ids, validation_ids) = pool.train_validation_split(config.validation_tasks);
        let length = PrefixLength::Fixed(prompt_pairs);
        let mut trainer = Self {
            train_prompts: PromptSampler::new(pool, config.batch_tasks, length, config.seed)
                .with_tasks(train_ids),
            validation_prompts: PromptSampler::new(
                pool,
                config.batch_tasks,
                length,
                config.seed ^ VALIDATION_SEED_OFFSET,
            )
            .with_tasks(validation_ids),
            dynamics_optim: optimiser(config.grad_clip),
            lyapunov_optim: lyapunov.as_ref().map(|_| optimiser(config.grad_clip)),
            dynamics,
            lyapunov,
            scale,
            beta,
            device,
            step: 0,
            ran: None,
            fit_done: false,
            needs_dynamics: config.warm_start.is_some(),
            config,
        };
        trainer.skip_unscheduled();
        Ok(trainer)
    }

    /// Moves `step` past the steps the schedule skips ([`TrainConfig::skips_step`]), so the
    /// next step is one that runs and a run whose remaining steps are all skipped is done.
    fn skip_unscheduled(&mut self) {
        while self.step < self.config.max_steps() && self.config.skips_step(self.step) {
            self.step += 1;
        }
    }

    /// Starts a warm-started run ([`WarmStart`](crate::WarmStart)) from `dynamics`, a trained
    /// `G` of this run's sizes whose states were scaled by `scale` (a trained ICL model's): it
    /// replaces the seeded `G` before the first step. `G`'s optimiser starts fresh.
    ///
    /// An error when the run has no warm start, has already stepped, or when the sizes or the
    /// scale differ from the run's.
    pub fn start_from(
        &mut self,
        dynamics: InContextTransformer,
        scale: &StateScale,
    ) -> Result<(), TrainError> {
        let bad = |message: String| TrainError::Config {
            field: "warm_start".into(),
            message,
        };
        if self.config.warm_start.is_none() {
            return Err(bad(
                "this run trains G from its seeded initialisation; add a [warm_start] table to \
                 start from a trained G"
                    .into(),
            ));
        }
        if self.ran.is_some() || self.step > first_step(&self.config) {
            return Err(bad(format!(
                "a trained G replaces the initial one only before the first step (this run is at \
                 step {})",
                self.step
            )));
        }
        if dynamics.config() != self.dynamics.config() {
            return Err(bad(format!(
                "the G to start from is {}, this run's is {}",
                dynamics.config().summary(),
                self.dynamics.config().summary()
            )));
        }
        if scale != &self.scale {
            return Err(bad(
                "the G to start from saw states under another scale (trained on another pool, \
                 or without scale_states)"
                    .into(),
            ));
        }
        self.dynamics = dynamics;
        self.needs_dynamics = false;
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The next step to run (the number of steps done).
    pub fn step_index(&self) -> u64 {
        self.step
    }

    /// Whether the run is over: every configured step has run, or the
    /// [`LyapunovFit`](crate::config::LyapunovFit) met its target.
    pub fn is_done(&self) -> bool {
        self.fit_done || self.step >= self.config.max_steps()
    }

    /// Whether the run validates after the step just done ([`step_index`](Self::step_index)
    /// steps): every `validate_every` steps, at the end of the alternation, every
    /// `lyapunov_fit.validate_every` steps of the fit, and at the end.
    ///
    /// Where the schedule skipped steps after the one just run, a multiple of
    /// `validate_every` among them counts as reached.
    pub fn validation_due(&self) -> bool {
        let done = self.step;
        let ran = self.ran.unwrap_or(done.saturating_sub(1));
        let steps = self.config.steps;
        let in_fit =
            self.config.lyapunov_fit.as_ref().is_some_and(|fit| {
                done >= steps && (done - steps).is_multiple_of(fit.validate_every)
            });
        (ran < steps && crosses_multiple(ran, done.min(steps), self.config.validate_every))
            || in_fit
            || self.is_done()
    }

    /// Takes the validation run after the step just done: in the
    /// [`LyapunovFit`](crate::config::LyapunovFit) (from the end of the alternation on), a
    /// violation rate at or below its target ends the run.
    pub fn observe_validation(&mut self, validation: &ValidationMetrics) {
        let target = self
            .config
            .lyapunov_fit
            .as_ref()
            .and_then(|fit| fit.stop_at_violation);
        if let (Some(target), Some(rate)) = (target, validation.violation_rate)
            && self.step >= self.config.steps
            && f64::from(rate) <= target
        {
            self.fit_done = true;
        }
    }

    /// The dynamics model `G`.
    pub fn dynamics(&self) -> &InContextTransformer {
        &self.dynamics
    }

    /// The Lyapunov model `V` (LILAD).
    pub fn lyapunov(&self) -> Option<&LyapunovModel> {
        self.lyapunov.as_ref()
    }

    /// The state scale the models see states through.
    pub fn scale(&self) -> &StateScale {
        &self.scale
    }

    /// The system's decrease rate.
    pub fn beta(&self) -> f64 {
        self.beta
    }

    /// A prompt batch as scaled `[batch, pairs, dim]` tensors on `device`.
    fn tensors(&self, mut batch: PromptBatch, device: &Device) -> (Tensor<3>, Tensor<3>) {
        self.scale.apply(&mut batch.x);
        self.scale.apply(&mut batch.y);
        let shape = [batch.tasks, batch.pairs, batch.dim];
        (
            tensor_from_f32(&batch.x, shape, device),
            tensor_from_f32(&batch.y, shape, device),
        )
    }

    /// Runs step [`step_index`](Self::step_index) and advances.
    pub fn train_step(&mut self) -> Result<StepMetrics, TrainError> {
        let (grads, metrics) = self.next_step_gradients()?;
        match metrics.phase {
            Phase::Lyapunov => {
                let lyapunov = self.lyapunov.take().expect("LILAD has a Lyapunov model");
                let optim = self
                    .lyapunov_optim
                    .as_mut()
                    .expect("LILAD has two optimisers");
                let lr = metrics.lr_lyapunov.expect("LILAD has V's schedule");
                self.lyapunov = Some(optim.step(lr, lyapunov, grads));
            }
            Phase::Dynamics => {
                self.dynamics =
                    self.dynamics_optim
                        .step(metrics.lr_dynamics, self.dynamics.clone(), grads);
            }
        }
        self.ran = Some(self.step);
        self.step += 1;
        self.skip_unscheduled();
        Ok(metrics)
    }

    /// The gradient step [`step_index`](Self::step_index) applies to the model of its phase
    /// (`metrics.phase`), and what it measures, without stepping.
    ///
    /// The batch is cut into `batch_shards` shards whose gradients are computed in parallel
    /// and summed ([`crate::shard`]). A non-finite loss is an error.
    pub fn next_step_gradients(&self) -> Result<(GradientsParams, StepMetrics), TrainError> {
        let k = self.step;
        let steps = self.config.steps;
        if self.needs_dynamics {
            return Err(TrainError::Config {
                field: "warm_start".into(),
                message: "the run starts from a trained G, and none was given (pass the ICL \
                          model whose G LILAD starts from)"
                    .into(),
            });
        }
        // Before a warm start's alternation and in the fit G does not step: its rate stays at
        // its schedule's first, then its last.
        let lr_dynamics = self.config.dynamics_learning_rate(k);
        let lr_lyapunov = self.lyapunov.as_ref().map(|_| {
            match (&self.config.lyapunov_fit, k.checked_sub(steps)) {
                (Some(fit), Some(j)) => fit.learning_rate_at(j),
                _ => self.config.lyapunov.at(k, steps),
            }
        });
        let (x, y) = self.tensors(self.train_prompts.batch(k), &self.device);
        let shards = batch_shards(x.dims()[0], self.config.batch_shards);
        let phase = if self.config.is_lyapunov_step(k) {
            Phase::Lyapunov
        } else {
            Phase::Dynamics
        };
        // G frozen for many V steps in a row (a warm start's, the fit's): on the inner backend.
        let frozen_dynamics =
            (k < self.config.warm_start_steps() || k >= steps).then(|| self.dynamics.valid());
        let step = StepModels {
            dynamics: &self.dynamics,
            frozen_dynamics: frozen_dynamics.as_ref(),
            lyapunov: self.lyapunov.as_ref(),
            device: &self.device,
            data_loss: self.config.data_loss,
            beta: self.beta,
            lambda: self.config.lambda,
            lyapunov_loss: &self.config.lyapunov_loss,
            phase,
        };
        let (grads, shard_values) = match (phase, &self.lyapunov) {
            (Phase::Lyapunov, Some(lyapunov)) => sum_gradients(lyapunov, &shards, |shard| {
                let pass = step.shard_pass(&x, &y, shard)?;
                let trained = pass.lyapunov.expect("LILAD has a Lyapunov model");
                let grads = GradientsParams::from_grads(pass.loss.backward(), &trained);
                Ok::<_, TrainError>((grads, pass.values))
            })?,
            _ => sum_gradients(&self.dynamics, &shards, |shard| {
                let pass = step.shard_pass(&x, &y, shard)?;
                // Only G's parameters are read out of the gradients: V is frozen in this phase
                // even though the gradient flowed through it.
                let dynamics = pass.dynamics.expect("G's phase forks G");
                let grads = GradientsParams::from_grads(pass.loss.backward(), &dynamics);
                Ok::<_, TrainError>((grads, pass.values))
            })?,
        };
        let values = ShardValues::sum(&shard_values);
        let what = match phase {
            Phase::Lyapunov => "Lyapunov violation",
            Phase::Dynamics => "loss",
        };
        self.check_finite(k, what, values.loss)?;
        Ok((grads, values.metrics(k, phase, lr_dynamics, lr_lyapunov)))
    }

    fn check_finite(&self, step: u64, what: &'static str, value: f32) -> Result<(), TrainError> {
        if value.is_finite() {
            Ok(())
        } else {
            Err(TrainError::NonFinite {
                step,
                what,
                value,
                checkpoint: None,
            })
        }
    }

    /// The data loss and violation rate on the held-out validation tasks (fixed prompts, the
    /// same at every call).
    pub fn validate(&self) -> Result<ValidationMetrics, TrainError> {
        let dynamics = self.dynamics.valid();
        let lyapunov = self.lyapunov.as_ref().map(|v| v.valid());
        let device = dynamics.device();
        let (mut data_sum, mut tally) = (0f64, DiagnosticTally::default());
        let batches = self.config.validation_batches;
        for k in 0..batches {
            let (x, y) = self.tensors(self.validation_prompts.batch(k), &device);
            let predictions = dynamics.forward(x.clone(), y.clone())?;
            data_sum += scalar(&data_loss(
                predictions.clone(),
                y.clone(),
                self.config.data_loss,
            )) as f64;
            if let Some(lyapunov) = &lyapunov {
                let values = lyapunov.training_values_with_truth(x, y, predictions)?;
                tally.add(&values, self.beta);
            }
        }
        Ok(ValidationMetrics {
            data_loss: (data_sum / batches as f64) as f32,
            violation_rate: lyapunov.is_some().then(|| tally.violation_rate()),
            lyapunov: lyapunov.is_some().then(|| tally.diagnostics()),
        })
    }
}

/// Counts over validation queries, for [`ValidationMetrics`].
#[derive(Default)]
struct DiagnosticTally {
    queries: usize,
    violations: usize,
    true_violations: usize,
    flat: usize,
    network_share: f64,
    quadratic_share: f64,
}

impl DiagnosticTally {
    fn add(&mut self, values: &LyapunovValues, beta: f64) {
        let state = tensor_to_vec(values.at_state.clone());
        let next = tensor_to_vec(values.at_next.clone());
        let truth = values
            .at_truth
            .clone()
            .map(tensor_to_vec)
            .unwrap_or_default();
        let network = tensor_to_vec(values.network_at_state.clone());
        let quadratic = tensor_to_vec(values.quadratic_at_state.clone());
        // A NaN counts as a violation.
        let violates = |at_next: f32, at_state: f32| {
            let target = (beta * at_state as f64) as f32;
            at_next.partial_cmp(&target) != Some(std::cmp::Ordering::Less)
        };
        for (q, &v) in state.iter().enumerate() {
            self.queries += 1;
            self.violations += violates(next[q], v) as usize;
            self.true_violations += truth.get(q).is_some_and(|&t| violates(t, v)) as usize;
            self.flat += (network[q] == 0.0) as usize;
            if v > 0.0 {
                self.network_share += (network[q] / v) as f64;
                self.quadratic_share += (quadratic[q] / v) as f64;
            }
        }
    }

    fn share(&self, count: usize) -> f32 {
        count as f32 / self.queries.max(1) as f32
    }

    fn violation_rate(&self) -> f32 {
        self.share(self.violations)
    }

    fn diagnostics(&self) -> LyapunovDiagnostics {
        let queries = self.queries.max(1) as f64;
        LyapunovDiagnostics {
            true_violation_rate: self.share(self.true_violations),
            flat_share: self.share(self.flat),
            network_share: (self.network_share / queries) as f32,
            quadratic_share: (self.quadratic_share / queries) as f32,
        }
    }
}

/// What a step's shards share: the models, the loss settings and the phase.
struct StepModels<'a> {
    dynamics: &'a InContextTransformer,
    /// In the V fit, `G` on the inner backend (`valid()`), shared by the shards.
    frozen_dynamics: Option<&'a InContextTransformer>,
    lyapunov: Option<&'a LyapunovModel>,
    device: &'a Device,
    data_loss: DataLoss,
    beta: f64,
    lambda: f64,
    lyapunov_loss: &'a LyapunovLossConfig,
    phase: Phase,
}

/// One shard's forward pass, on its own forks of the models.
struct ShardPass {
    /// `G`'s fork, in `G`'s phase (the only one whose gradient is read out of it).
    dynamics: Option<InContextTransformer>,
    lyapunov: Option<LyapunovModel>,
    /// What the phase minimises, times the shard's weight: `data + lambda * violation` in
    /// `G`'s phase (`data` for ICL), `violation` in `V`'s.
    loss: Tensor<1>,
    values: ShardValues,
}

impl StepModels<'_> {
    /// The shard's loss terms on fresh forks of the models.
    fn shard_pass(
        &self,
        x: &Tensor<3>,
        y: &Tensor<3>,
        shard: &BatchShard,
    ) -> Result<ShardPass, TrainError> {
        // The frozen partner's parameters are not tracked: autodiff then records none of its
        // own operations (in G's phase V's encoding of the prompt and its values at the states
        // and the origin are constants) and the backward pass computes no gradient for them.
        // The gradient still flows through V's queries at G's predictions into G.
        let lyapunov = self.lyapunov.map(|v| v.clone().fork(self.device));
        let (x, y) = (shard.of(x), shard.of(y));
        let (dynamics, predictions, lyapunov) = match (self.phase, self.frozen_dynamics) {
            (Phase::Lyapunov, Some(frozen)) => {
                // The V fit: G runs on the inner backend, off the autodiff graph altogether. A
                // fork of G's tracked parameters leaves a node in the graph that only a
                // backward pass through G frees; in the alternation the next G phase frees
                // them, but over the fit's many V steps they pile up and slow every step.
                // The alternation keeps the tracked fork: the inner backend rounds some
                // operations differently, and the alternation's numbers are fixed by its tests.
                let predictions = frozen.forward(x.clone().inner(), y.clone().inner())?;
                (None, Tensor::from_inner(predictions), lyapunov)
            }
            (Phase::Lyapunov, None) => {
                let dynamics = self.dynamics.clone().fork(self.device).no_grad();
                // G's output as a constant: no gradient reaches G in V's phase.
                let predictions = dynamics.forward(x.clone(), y.clone())?.detach();
                (None, predictions, lyapunov)
            }
            (Phase::Dynamics, _) => {
                let dynamics = self.dynamics.clone().fork(self.device);
                let predictions = dynamics.forward(x.clone(), y.clone())?;
                (Some(dynamics), predictions, lyapunov.map(Module::no_grad))
            }
        };
        let data = data_loss(predictions.clone(), y.clone(), self.data_loss);
        let settings = self.lyapunov_loss;
        let target = self.beta * (1.0 - settings.margin);
        let mut truth = None;
        let violation = match &lyapunov {
            Some(lyapunov) => {
                // The true transitions do not depend on G: only V's phase needs them.
                let with_truth = self.phase == Phase::Lyapunov && settings.true_transitions > 0.0;
                let values = if with_truth {
                    lyapunov.training_values_with_truth(x, y, predictions)?
                } else {
                    lyapunov.training_values(x, y, predictions)?
                };
                let term = |at_next: Tensor<2>| {
                    violation_loss(at_next, values.at_state.clone(), target, settings.violation)
                };
                truth = values.at_truth.clone().map(term);
                Some(term(values.at_next.clone()))
            }
            None => None,
        };
        let loss = match (self.phase, &violation) {
            (Phase::Lyapunov, Some(violation)) => match truth {
                Some(truth) => violation.clone() + truth.mul_scalar(settings.true_transitions),
                None => violation.clone(),
            },
            (Phase::Dynamics, Some(violation)) => {
                data.clone() + violation.clone().mul_scalar(self.lambda)
            }
            (_, None) => data.clone(),
        };
        let values = ShardValues::of(shard, &data, violation.as_ref(), &loss);
        Ok(ShardPass {
            dynamics,
            lyapunov,
            loss: loss.mul_scalar(shard.weight),
            values,
        })
    }
}

/// A step's loss terms: one shard's, weighted by its share of the batch, or their sum.
#[derive(Clone, Copy, Debug)]
struct ShardValues {
    data: f32,
    violation: Option<f32>,
    loss: f32,
}

impl ShardValues {
    /// The shard's terms times its weight.
    fn of(
        shard: &BatchShard,
        data: &Tensor<1>,
        violation: Option<&Tensor<1>>,
        loss: &Tensor<1>,
    ) -> Self {
        let weighted = |tensor: &Tensor<1>| (shard.weight * scalar(tensor) as f64) as f32;
        Self {
            data: weighted(data),
            violation: violation.map(weighted),
            loss: weighted(loss),
        }
    }

    /// The batch's terms: the sum of the weighted shard terms, in shard order.
    fn sum(shards: &[ShardValues]) -> Self {
        let total = |term: fn(&ShardValues) -> f32| {
            shards.iter().map(|s| term(s) as f64).sum::<f64>() as f32
        };
        Self {
            data: total(|s| s.data),
            // Some only when every shard measured it (LILAD).
            violation: shards
                .iter()
                .map(|s| s.violation.map(f64::from))
                .sum::<Option<f64>>()
                .map(|sum| sum as f32),
            loss: total(|s| s.loss),
        }
    }

    fn metrics(
        self,
        step: u64,
        phase: Phase,
        lr_dynamics: f64,
        lr_lyapunov: Option<f64>,
    ) -> StepMetrics {
        StepMetrics {
            step,
            phase,
            data_loss: self.data,
            violation: self.violation,
            loss: self.loss,
            lr_dynamics,
            lr_lyapunov,
        }
    }
}

/// The value of a one-element tensor.
fn scalar(tensor: &Tensor<1>) -> f32 {
    tensor_to_vec(tensor.clone())[0]
}
