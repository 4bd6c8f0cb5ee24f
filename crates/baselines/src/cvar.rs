//! Nested-CVaR regression: an [`Mlp`] trained on the pooled tasks to minimise the paper's
//! risk-averse objective, with no test-time adaptation.
//!
//! Rockafellar and Uryasev: for a loss `L` and confidence level `a` in `(0, 1)`,
//! `CVaR_a(L) = min_tau tau + E[(L - tau)_+] / (1 - a)`, the mean of the worst `1 - a` share
//! of the losses, the minimiser `tau` being the value at risk, the `a`-quantile. With
//! `l_ij = |C_theta(x_ij) - y_ij|` the error of pair `j` of task `i` (`B` tasks, `n` pairs each):
//!
//! ```text
//! R_i(tau_1)     = tau_1 + 1/((1 - a_1) n) sum_j (l_ij - tau_1)_+          (sample level)
//! J(theta, tau)  = tau_2 + 1/((1 - a_2) B) sum_i (R_i(tau_1) - tau_2)_+    (task level)
//! ```
//!
//! minimised jointly over `theta`, `tau_1` and `tau_2`. For fixed losses the optimal `tau_2` is
//! the `a_2`-quantile of the task risks `R_i` and, for each task's own `tau_1`, the optimal
//! `tau_1` the `a_1`-quantile of its losses. The paper's `beta` is the tail share `1 - a`.
//! `tau_1` is one number shared by all tasks, as in the paper ([`SampleVar::Shared`]), or one
//! per training task ([`SampleVar::PerTask`]), which makes `R_i` exactly task `i`'s CVaR.
//! Both `tau`s are unconstrained trainable scalars, initialised at zero, updated by the same
//! Adam as `theta`.
//!
//! # Shapes
//!
//! - losses: `[B, n]`; `tau_1`: `[1]` (shared) or `[B]`; `tau_2`: `[1]`.

use std::path::Path;

use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::activation::relu;
use burn::tensor::{Int, TensorData};
use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout, StateScale,
    TaskPool,
};
use lilad_systems::rng::{Purpose, stream};
use lilad_tensor::{Device, ParamInit, Tensor, tensor_from_f32, tensor_to_vec};
use rand::seq::index;
use serde::{Deserialize, Serialize};

use crate::error::BaselineError;
use crate::io;
use crate::mlp::{Mlp, MlpConfig, pair_norms};
use crate::tasks::{TaskSet, mlp_rollout};

/// Name of the method in tables.
pub const CVAR_NAME: &str = "cvar";

/// How many sample-level values at risk `tau_1` there are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SampleVar {
    /// One `tau_1` for all tasks (the paper's formula).
    #[default]
    Shared,
    /// One `tau_1` per training task.
    PerTask,
}

/// Hyperparameters of CVaR training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CvarConfig {
    /// The model.
    pub mlp: MlpConfig,
    /// Sample-level confidence `a_1` in `(0, 1)`: each task's risk is the mean of its worst
    /// `1 - a_1` share of pair errors.
    pub sample_level: f64,
    /// Task-level confidence `a_2` in `(0, 1)`: the objective is the mean of the worst
    /// `1 - a_2` share of task risks.
    pub task_level: f64,
    /// Shared or per-task `tau_1`.
    pub sample_var: SampleVar,
    /// Adam learning rate (model and `tau`s).
    pub learning_rate: f64,
    /// Tasks per batch `B` (drawn without replacement).
    pub tasks_per_batch: usize,
    /// Pairs per task and batch `n` (drawn without replacement).
    pub pairs_per_task: usize,
    /// Training steps.
    pub steps: usize,
    /// Learn in coordinates divided by the training states' per-coordinate RMS.
    pub scale_states: bool,
    /// Seed of the initialisation and of the batch sampling.
    pub seed: u64,
}

impl Default for CvarConfig {
    fn default() -> Self {
        Self {
            mlp: MlpConfig::default(),
            sample_level: 0.9,
            task_level: 0.9,
            sample_var: SampleVar::Shared,
            learning_rate: 1e-3,
            tasks_per_batch: 16,
            pairs_per_task: 64,
            steps: 2000,
            scale_states: true,
            seed: 0,
        }
    }
}

fn level(field: &'static str, value: f64) -> Result<(), BaselineError> {
    if value > 0.0 && value < 1.0 {
        Ok(())
    } else {
        Err(BaselineError::config(
            field,
            format!("must lie strictly between 0 and 1, got {value}"),
        ))
    }
}

fn at_least_one(field: &'static str, value: usize) -> Result<(), BaselineError> {
    if value >= 1 {
        Ok(())
    } else {
        Err(BaselineError::config(field, "must be at least 1, got 0"))
    }
}

impl CvarConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), BaselineError> {
        self.mlp.validate()?;
        level("sample_level", self.sample_level)?;
        level("task_level", self.task_level)?;
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(BaselineError::config(
                "learning_rate",
                format!("must be positive and finite, got {}", self.learning_rate),
            ));
        }
        at_least_one("tasks_per_batch", self.tasks_per_batch)?;
        at_least_one("pairs_per_task", self.pairs_per_task)?;
        at_least_one("steps", self.steps)?;
        Ok(())
    }

    fn validate_for(&self, tasks: &TaskSet<'_>) -> Result<(), BaselineError> {
        self.validate()?;
        if self.tasks_per_batch > tasks.len() {
            return Err(BaselineError::config(
                "tasks_per_batch",
                format!(
                    "({}) exceeds the {} training tasks",
                    self.tasks_per_batch,
                    tasks.len()
                ),
            ));
        }
        if self.pairs_per_task > tasks.min_pairs() {
            return Err(BaselineError::config(
                "pairs_per_task",
                format!(
                    "({}) exceeds the {} pairs of the smallest task",
                    self.pairs_per_task,
                    tasks.min_pairs()
                ),
            ));
        }
        Ok(())
    }
}

/// The nested CVaR objective `J` of a batch of losses (see the module docs).
///
/// # Shapes
///
/// - `losses`: `[B, n]`
/// - `tau_sample`: `[1]` (shared) or `[B]` (one per task of the batch)
/// - `tau_task`: `[1]`
/// - output: `[1]`
pub fn nested_cvar(
    losses: Tensor<2>,
    tau_sample: Tensor<1>,
    tau_task: Tensor<1>,
    sample_level: f64,
    task_level: f64,
) -> Tensor<1> {
    let excess = relu(losses - tau_sample.clone().unsqueeze_dim::<2>(1)); // [B, n]
    let risks = tau_sample + excess.mean_dim(1).squeeze_dim::<1>(1) / (1.0 - sample_level); // [B]
    let tail = relu(risks - tau_task.clone()).mean(); // [1]
    tau_task + tail / (1.0 - task_level)
}

/// The trained module: the MLP and the two value-at-risk variables.
#[derive(Module, Debug)]
pub struct CvarNet {
    /// The dynamics model `C_theta`.
    pub mlp: Mlp,
    /// `tau_1`: `[1]` or `[training tasks]`.
    pub tau_sample: Param<Tensor<1>>,
    /// `tau_2`: `[1]`.
    pub tau_task: Param<Tensor<1>>,
}

impl CvarNet {
    fn init(config: &CvarConfig, dim: usize, tasks: usize, device: &Device) -> Self {
        let params = ParamInit::new(config.seed);
        let count = match config.sample_var {
            SampleVar::Shared => 1,
            SampleVar::PerTask => tasks,
        };
        Self {
            mlp: config.mlp.init(dim, &params, device),
            tau_sample: params.constant([count], 0.0, device),
            tau_task: params.constant([1], 0.0, device),
        }
    }
}

/// One training step's report.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CvarProgress {
    /// Step, `1..=steps`.
    pub step: usize,
    /// Total steps.
    pub steps: usize,
    /// The nested CVaR objective of the batch.
    pub objective: f32,
    /// Mean pair error of the batch.
    pub mean_loss: f32,
    /// Mean of the `tau_1` used in the batch.
    pub tau_sample: f32,
    /// `tau_2`.
    pub tau_task: f32,
}

/// A trained CVaR model.
#[derive(Debug)]
pub struct CvarModel {
    config: CvarConfig,
    scale: StateScale,
    net: CvarNet,
    device: Device,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CvarMeta {
    method: String,
    dim: usize,
    training_tasks: usize,
    scale: StateScale,
    config: CvarConfig,
}

/// Trains the CVaR model on tasks `task_ids` of `pool`; `progress` hears every step.
pub fn train_cvar(
    pool: &TaskPool,
    task_ids: &[usize],
    config: &CvarConfig,
    device: &Device,
    progress: impl FnMut(CvarProgress),
) -> Result<CvarModel, BaselineError> {
    train_cvar_on(
        &TaskSet::from_pool(pool, task_ids)?,
        config,
        device,
        progress,
    )
}

/// Trains the CVaR model on `tasks`. Deterministic given `config.seed` (and the backend).
pub fn train_cvar_on(
    tasks: &TaskSet<'_>,
    config: &CvarConfig,
    device: &Device,
    mut progress: impl FnMut(CvarProgress),
) -> Result<CvarModel, BaselineError> {
    config.validate_for(tasks)?;
    let d = tasks.dim();
    let scale = if config.scale_states {
        tasks.state_scale()
    } else {
        StateScale::identity(d)
    };
    let train_device = device.clone().autodiff();
    let mut net = CvarNet::init(config, d, tasks.len(), &train_device);
    let mut optimizer = AdamConfig::new().init();
    let (b, n) = (config.tasks_per_batch, config.pairs_per_task);
    for step in 1..=config.steps {
        let mut rng = stream(config.seed, Purpose::Other, step as u64);
        let picked: Vec<usize> = index::sample(&mut rng, tasks.len(), b).into_vec();
        let (mut xs, mut ys) = (Vec::with_capacity(b * n * d), Vec::with_capacity(b * n * d));
        for &i in &picked {
            let (x, y) = tasks.sample_pairs(i, n, &scale, &mut rng);
            xs.extend(x);
            ys.extend(y);
        }
        let x = tensor_from_f32(&xs, [b * n, d], &train_device);
        let y = tensor_from_f32(&ys, [b * n, d], &train_device);
        let losses = pair_norms(net.mlp.forward(x), y).reshape([b, n]);
        let tau_sample = match config.sample_var {
            SampleVar::Shared => net.tau_sample.val(),
            SampleVar::PerTask => {
                let ids: Vec<i64> = picked.iter().map(|&i| i as i64).collect();
                let ids = Tensor::<1, Int>::from_data(TensorData::new(ids, [b]), &train_device);
                net.tau_sample.val().select(0, ids)
            }
        };
        let mean_loss = tensor_to_vec(losses.clone().mean().inner())[0];
        let tau_1 = tensor_to_vec(tau_sample.clone().mean().inner())[0];
        let objective = nested_cvar(
            losses,
            tau_sample,
            net.tau_task.val(),
            config.sample_level,
            config.task_level,
        );
        let value = tensor_to_vec(objective.clone().inner())[0];
        if !value.is_finite() {
            return Err(BaselineError::Diverged { step, loss: value });
        }
        let grads = GradientsParams::from_grads(objective.backward(), &net);
        net = optimizer.step(config.learning_rate, net, grads);
        progress(CvarProgress {
            step,
            steps: config.steps,
            objective: value,
            mean_loss,
            tau_sample: tau_1,
            tau_task: tensor_to_vec(net.tau_task.val().inner())[0],
        });
    }
    Ok(CvarModel {
        config: config.clone(),
        scale,
        net: net.valid(),
        device: device.clone().inner(),
    })
}

impl CvarModel {
    /// The configuration it was trained with.
    pub fn config(&self) -> &CvarConfig {
        &self.config
    }

    /// The trained module (in scaled coordinates).
    pub fn net(&self) -> &CvarNet {
        &self.net
    }

    /// The state scale the model learns in.
    pub fn scale(&self) -> &StateScale {
        &self.scale
    }

    /// State dimension `d`.
    pub fn dim(&self) -> usize {
        self.scale.scale.len()
    }

    /// The learned `tau_1` (one or one per training task) and `tau_2`.
    pub fn taus(&self) -> (Vec<f32>, f32) {
        (
            tensor_to_vec(self.net.tau_sample.val()),
            tensor_to_vec(self.net.tau_task.val())[0],
        )
    }

    /// Saves the model into `dir` as `config.json` and `model.bpk`.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<(), BaselineError> {
        let meta = CvarMeta {
            method: CVAR_NAME.into(),
            dim: self.dim(),
            training_tasks: self.net.tau_sample.dims()[0],
            scale: self.scale.clone(),
            config: self.config.clone(),
        };
        io::save(dir.as_ref(), &meta, &self.net)
    }

    /// Loads a model saved by [`save`](Self::save) onto `device`.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self, BaselineError> {
        let dir = dir.as_ref();
        let meta: CvarMeta = io::load_meta(dir)?;
        io::check_meta(
            dir,
            &meta.method,
            CVAR_NAME,
            meta.scale.scale.len(),
            meta.dim,
        )?;
        meta.config.validate()?;
        let plain = device.clone().inner();
        let net = CvarNet::init(&meta.config, meta.dim, meta.training_tasks, &plain);
        let net = io::load_weights(dir, net)?;
        Ok(Self {
            config: meta.config,
            scale: meta.scale,
            net,
            device: plain,
        })
    }
}

struct CvarAdapted<'a> {
    model: &'a CvarModel,
}

impl AdaptedDynamics for CvarAdapted<'_> {
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError> {
        let mlp = &self.model.net.mlp;
        mlp_rollout(
            CVAR_NAME,
            mlp,
            &mlp.params(),
            &self.model.scale,
            initial_states,
            steps,
            &self.model.device,
        )
    }
}

impl DynamicsMethod for CvarModel {
    fn name(&self) -> &str {
        CVAR_NAME
    }

    /// No test-time adaptation: the context is ignored (beyond checking its dimension).
    fn adapt<'a>(
        &'a self,
        context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError> {
        if context.dim != self.dim() {
            return Err(EvaluationError::method(
                CVAR_NAME,
                format!(
                    "the context has dimension {}, the model {}",
                    context.dim,
                    self.dim()
                ),
            ));
        }
        Ok(Box::new(CvarAdapted { model: self }))
    }
}
