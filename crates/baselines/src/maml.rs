//! One-step MAML (Finn et al. 2017) on the [`Mlp`] meta-model, as the paper's appendix
//! "Baselines" sets it up.
//!
//! Each task's pairs are split into a support set `S_i` (`p` pairs) and a query set `Q_i`
//! (`q` pairs, the paper's `n - p`). With `L(D) = 1/|D| sum_{(x, y) in D} |M_theta(x) - y|`:
//!
//! ```text
//! inner:  theta_0 = theta,   theta_{k+1} = theta_k - alpha grad L_S(theta_k)   (k < K)
//! meta:   J(theta) = 1/B sum_i L_{Q_i}(theta_K)
//! ```
//!
//! The meta-gradient of one task, by the chain rule through the inner steps,
//!
//! ```text
//! g = (I - alpha H_{K-1}) ... (I - alpha H_0) grad L_Q(theta_K),   H_k = hess L_S(theta_k)
//! ```
//!
//! is computed backwards, `v <- v - alpha H_k v`, from `v = grad L_Q(theta_K)`. burn has no
//! second-order autodiff, so [`MamlOrder::Full`] takes each Hessian-vector product by a central
//! difference of two first-order gradients ([`hessian_vector_product`]):
//!
//! ```text
//! H v ~ (grad L_S(theta + e v) - grad L_S(theta - e v)) / (2 e),   e = h (1 + |theta|) / |v|
//! ```
//!
//! exact for a quadratic and `O(e^2)` otherwise; the perturbation `e |v| = h (1 + |theta|)` is
//! relative to the parameters' size, with `h` ([`MamlConfig::hvp_step`]) near the cube root of
//! the `f32` epsilon, which balances the `O(e^2)` truncation against rounding in the gradient
//! difference. [`MamlOrder::FirstOrder`] drops the Hessian terms (`g = grad L_Q(theta_K)`).
//! The meta-parameters are updated by Adam on the batch mean of `g`.
//!
//! At test time the model takes [`MamlConfig::test_inner_steps`] inner steps on the whole
//! test-time context, then rolls out by iterating the adapted MLP.
//!
//! # Shapes
//!
//! - support, query: `[p, d]`, `[q, d]` per task; context: `[n, d]`.

use std::path::Path;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout, StateScale,
    TaskPool,
};
use lilad_systems::rng::{Purpose, stream};
use lilad_tensor::{Device, ParamInit, Tensor, tensor_from_f32};
use rand::seq::index;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::BaselineError;
use crate::io;
use crate::mlp::{Mlp, MlpConfig, MlpParams};
use crate::tasks::{TaskSet, context_tensors, mlp_rollout};

/// Name of the method in tables.
pub const MAML_NAME: &str = "maml";

/// How the meta-gradient treats the inner step's dependence on `theta`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MamlOrder {
    /// The exact meta-gradient, Hessian-vector products by finite differences (two extra
    /// gradient evaluations per task and inner step). The default, as in Finn et al.
    #[default]
    Full,
    /// First-order MAML: the Hessian terms dropped.
    FirstOrder,
}

/// Hyperparameters of MAML training and adaptation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MamlConfig {
    /// The meta-model.
    pub mlp: MlpConfig,
    /// Meta-gradient order.
    pub order: MamlOrder,
    /// Inner-loop learning rate `alpha` (the paper's `alpha~`).
    pub alpha: f64,
    /// Inner steps `K` during meta-training (1 in the paper).
    pub inner_steps: usize,
    /// Inner steps on the test-time context.
    pub test_inner_steps: usize,
    /// Adam learning rate of the meta-parameters.
    pub meta_learning_rate: f64,
    /// Tasks per meta-batch `B` (drawn without replacement).
    pub tasks_per_batch: usize,
    /// Support pairs per task `p`.
    pub support_pairs: usize,
    /// Query pairs per task `q` (the paper uses the other `n - p`; a random `q` of them
    /// keeps a meta-step's cost independent of `n`).
    pub query_pairs: usize,
    /// Meta-steps.
    pub steps: usize,
    /// Relative finite-difference step `h` of the Hessian-vector products
    /// ([`MamlOrder::Full`] only).
    pub hvp_step: f64,
    /// Learn in coordinates divided by the training states' per-coordinate RMS.
    pub scale_states: bool,
    /// Seed of the initialisation and of the batch sampling.
    pub seed: u64,
}

impl Default for MamlConfig {
    fn default() -> Self {
        Self {
            mlp: MlpConfig::default(),
            order: MamlOrder::Full,
            alpha: 0.05,
            inner_steps: 1,
            test_inner_steps: 1,
            meta_learning_rate: 1e-3,
            tasks_per_batch: 8,
            support_pairs: 32,
            query_pairs: 64,
            steps: 2000,
            hvp_step: 5e-3,
            scale_states: true,
            seed: 0,
        }
    }
}

fn positive_finite(field: &'static str, value: f64) -> Result<(), BaselineError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(BaselineError::config(
            field,
            format!("must be positive and finite, got {value}"),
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

impl MamlConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), BaselineError> {
        self.mlp.validate()?;
        positive_finite("alpha", self.alpha)?;
        at_least_one("inner_steps", self.inner_steps)?;
        at_least_one("test_inner_steps", self.test_inner_steps)?;
        positive_finite("meta_learning_rate", self.meta_learning_rate)?;
        at_least_one("tasks_per_batch", self.tasks_per_batch)?;
        at_least_one("support_pairs", self.support_pairs)?;
        at_least_one("query_pairs", self.query_pairs)?;
        at_least_one("steps", self.steps)?;
        positive_finite("hvp_step", self.hvp_step)?;
        Ok(())
    }

    /// Checks the configuration against the training tasks.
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
        let need = self.support_pairs + self.query_pairs;
        if need > tasks.min_pairs() {
            return Err(BaselineError::config(
                "support_pairs",
                format!(
                    "+ query_pairs ({} + {} = {need}) exceeds the {} pairs of the smallest task",
                    self.support_pairs,
                    self.query_pairs,
                    tasks.min_pairs()
                ),
            ));
        }
        Ok(())
    }
}

/// One meta-step's report.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MamlProgress {
    /// Meta-step, `1..=steps`.
    pub step: usize,
    /// Total meta-steps.
    pub steps: usize,
    /// Batch mean of `L_S(theta)`, before adaptation.
    pub support_loss: f32,
    /// Batch mean of `L_Q(theta_K)`, after adaptation: the meta-loss.
    pub query_loss: f32,
}

/// `H v` by the central difference of `grad` around `at`:
/// `(grad(at + e v) - grad(at - e v)) / (2 e)` with `e = relative_step (1 + |at|) / |v|`
/// (zero for `v = 0`).
pub fn hessian_vector_product(
    mut grad: impl FnMut(&MlpParams) -> MlpParams,
    at: &MlpParams,
    v: &MlpParams,
    relative_step: f64,
) -> MlpParams {
    let v_norm = v.norm();
    if v_norm == 0.0 || !v_norm.is_finite() {
        return v.zeros_like();
    }
    let e = relative_step * (1.0 + at.norm()) / v_norm;
    let plus = grad(&at.add_scaled(e as f32, v));
    let minus = grad(&at.add_scaled(-e as f32, v));
    plus.add_scaled(-1.0, &minus).scaled((0.5 / e) as f32)
}

/// Support and query sets of one task, `[p, d]` and `[q, d]`.
#[derive(Clone, Debug)]
pub struct TaskSplit {
    /// Support states.
    pub support_x: Tensor<2>,
    /// Support next states.
    pub support_y: Tensor<2>,
    /// Query states.
    pub query_x: Tensor<2>,
    /// Query next states.
    pub query_y: Tensor<2>,
}

/// One task's meta-gradient at `theta` and its losses: `(L_S(theta), L_Q(theta_K), g)`.
pub fn task_meta_gradient(
    mlp: &Mlp,
    theta: &MlpParams,
    split: &TaskSplit,
    config: &MamlConfig,
) -> (f32, f32, MlpParams) {
    let alpha = config.alpha as f32;
    let mut path = vec![theta.clone()];
    let mut support_loss = 0.0;
    for k in 0..config.inner_steps {
        let (loss, grad) = mlp.loss_and_grad(&path[k], &split.support_x, &split.support_y);
        if k == 0 {
            support_loss = loss;
        }
        let next = path[k].add_scaled(-alpha, &grad);
        path.push(next);
    }
    let adapted = path.pop().expect("at least one inner step");
    let (query_loss, mut v) = mlp.loss_and_grad(&adapted, &split.query_x, &split.query_y);
    if config.order == MamlOrder::Full {
        for theta_k in path.iter().rev() {
            let hv = hessian_vector_product(
                |p| mlp.loss_and_grad(p, &split.support_x, &split.support_y).1,
                theta_k,
                &v,
                config.hvp_step,
            );
            v = v.add_scaled(-alpha, &hv);
        }
    }
    (support_loss, query_loss, v)
}

/// `steps` inner steps `theta <- theta - alpha grad L(theta)` on pairs `x -> y`.
pub fn inner_adapt(
    mlp: &Mlp,
    theta: &MlpParams,
    x: &Tensor<2>,
    y: &Tensor<2>,
    alpha: f64,
    steps: usize,
) -> MlpParams {
    let mut params = theta.clone();
    for _ in 0..steps {
        let (_, grad) = mlp.loss_and_grad(&params, x, y);
        params = params.add_scaled(-(alpha as f32), &grad);
    }
    params.inner()
}

/// A meta-trained MAML model.
#[derive(Debug)]
pub struct MamlModel {
    config: MamlConfig,
    scale: StateScale,
    mlp: Mlp,
    device: Device,
}

/// What `config.json` of a saved MAML model holds.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MamlMeta {
    method: String,
    dim: usize,
    scale: StateScale,
    config: MamlConfig,
}

/// Meta-trains MAML on tasks `task_ids` of `pool`; `progress` hears every meta-step.
pub fn train_maml(
    pool: &TaskPool,
    task_ids: &[usize],
    config: &MamlConfig,
    device: &Device,
    progress: impl FnMut(MamlProgress),
) -> Result<MamlModel, BaselineError> {
    train_maml_on(
        &TaskSet::from_pool(pool, task_ids)?,
        config,
        device,
        progress,
    )
}

/// Meta-trains MAML on `tasks`. Deterministic given `config.seed` (and the backend).
pub fn train_maml_on(
    tasks: &TaskSet<'_>,
    config: &MamlConfig,
    device: &Device,
    mut progress: impl FnMut(MamlProgress),
) -> Result<MamlModel, BaselineError> {
    config.validate_for(tasks)?;
    let d = tasks.dim();
    let scale = if config.scale_states {
        tasks.state_scale()
    } else {
        StateScale::identity(d)
    };
    let train_device = device.clone().autodiff();
    let mut mlp = config
        .mlp
        .init(d, &ParamInit::new(config.seed), &train_device);
    let mut optimizer = AdamConfig::new().init();
    let plain = device.clone().inner();
    let (p, q) = (config.support_pairs, config.query_pairs);
    let b = config.tasks_per_batch;
    for step in 1..=config.steps {
        let mut rng = stream(config.seed, Purpose::Other, step as u64);
        let theta = mlp.params();
        let mut sum = theta.zeros_like();
        let (mut support_loss, mut query_loss) = (0.0, 0.0);
        // The tasks are drawn in order, then their meta-gradients computed in parallel and
        // summed in task order: the numbers of a run on one thread, on any number of threads.
        let splits: Vec<TaskSplit> = index::sample(&mut rng, tasks.len(), b)
            .iter()
            .map(|i| {
                let (x, y) = tasks.sample_pairs(i, p + q, &scale, &mut rng);
                TaskSplit {
                    support_x: tensor_from_f32(&x[..p * d], [p, d], &plain),
                    support_y: tensor_from_f32(&y[..p * d], [p, d], &plain),
                    query_x: tensor_from_f32(&x[p * d..], [q, d], &plain),
                    query_y: tensor_from_f32(&y[p * d..], [q, d], &plain),
                }
            })
            .collect();
        let per_task: Vec<_> = splits
            .par_iter()
            .map(|split| task_meta_gradient(&mlp, &theta, split, config))
            .collect();
        for (ls, lq, g) in per_task {
            support_loss += ls / b as f32;
            query_loss += lq / b as f32;
            sum = sum.add_scaled(1.0, &g);
        }
        if !query_loss.is_finite() {
            return Err(BaselineError::Diverged {
                step,
                loss: query_loss,
            });
        }
        let mean = sum.scaled(1.0 / b as f32);
        let mut grads = GradientsParams::new();
        for (layer, (w, bias)) in mlp
            .layers
            .iter()
            .zip(mean.weights.into_iter().zip(mean.biases))
        {
            grads.register(layer.weight.id, w);
            if let Some(param) = &layer.bias {
                grads.register(param.id, bias);
            }
        }
        mlp = optimizer.step(config.meta_learning_rate, mlp, grads);
        progress(MamlProgress {
            step,
            steps: config.steps,
            support_loss,
            query_loss,
        });
    }
    Ok(MamlModel {
        config: config.clone(),
        scale,
        mlp: mlp.valid(),
        device: plain,
    })
}

impl MamlModel {
    /// The configuration it was trained with.
    pub fn config(&self) -> &MamlConfig {
        &self.config
    }

    /// Sets the number of inner steps taken on a test-time context.
    pub fn set_test_inner_steps(&mut self, steps: usize) -> Result<(), BaselineError> {
        at_least_one("test_inner_steps", steps)?;
        self.config.test_inner_steps = steps;
        Ok(())
    }

    /// The meta-model (in scaled coordinates).
    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// The state scale the model learns in.
    pub fn scale(&self) -> &StateScale {
        &self.scale
    }

    /// State dimension `d`.
    pub fn dim(&self) -> usize {
        self.scale.scale.len()
    }

    /// The meta-parameters `theta`.
    pub fn meta_params(&self) -> MlpParams {
        self.mlp.params()
    }

    /// The adapted parameters: [`MamlConfig::test_inner_steps`] inner steps from `theta` on
    /// the context.
    pub fn adapt_params(&self, context: ContextPairs<'_>) -> Result<MlpParams, EvaluationError> {
        let (x, y) = context_tensors(
            MAML_NAME,
            context.x,
            context.y,
            context.dim,
            &self.scale,
            &self.device,
        )?;
        Ok(inner_adapt(
            &self.mlp,
            &self.mlp.params(),
            &x,
            &y,
            self.config.alpha,
            self.config.test_inner_steps,
        ))
    }

    /// `L(D)` of the pairs (in the model's scaled coordinates) at `params`.
    pub fn pairs_loss(
        &self,
        params: &MlpParams,
        pairs: ContextPairs<'_>,
    ) -> Result<f32, EvaluationError> {
        let (x, y) = context_tensors(
            MAML_NAME,
            pairs.x,
            pairs.y,
            pairs.dim,
            &self.scale,
            &self.device,
        )?;
        Ok(self.mlp.loss(params, &x, &y))
    }

    /// Saves the model into `dir` as `config.json` and `model.bpk`.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<(), BaselineError> {
        let meta = MamlMeta {
            method: MAML_NAME.into(),
            dim: self.dim(),
            scale: self.scale.clone(),
            config: self.config.clone(),
        };
        io::save(dir.as_ref(), &meta, &self.mlp)
    }

    /// Loads a model saved by [`save`](Self::save) onto `device`.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self, BaselineError> {
        let dir = dir.as_ref();
        let meta: MamlMeta = io::load_meta(dir)?;
        io::check_meta(
            dir,
            &meta.method,
            MAML_NAME,
            meta.scale.scale.len(),
            meta.dim,
        )?;
        meta.config.validate()?;
        let plain = device.clone().inner();
        let mlp = io::load_weights(
            dir,
            meta.config
                .mlp
                .init(meta.dim, &ParamInit::new(meta.config.seed), &plain),
        )?;
        Ok(Self {
            config: meta.config,
            scale: meta.scale,
            mlp,
            device: plain,
        })
    }
}

/// A MAML model adapted to one context.
struct MamlAdapted<'a> {
    model: &'a MamlModel,
    params: MlpParams,
}

impl AdaptedDynamics for MamlAdapted<'_> {
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError> {
        mlp_rollout(
            MAML_NAME,
            &self.model.mlp,
            &self.params,
            &self.model.scale,
            initial_states,
            steps,
            &self.model.device,
        )
    }
}

impl DynamicsMethod for MamlModel {
    fn name(&self) -> &str {
        MAML_NAME
    }

    fn adapt<'a>(
        &'a self,
        context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError> {
        let params = self.adapt_params(context)?;
        Ok(Box::new(MamlAdapted {
            model: self,
            params,
        }))
    }
}
