//! Trained models scored on a recorded pool's held-out trajectories ([`evaluate_pool`]).
//!
//! For each held-out trajectory `x_0, ..., x_{T-1}` and each method:
//! - the first `n` pairs `(x_j, x_{j+1})`, `j < n`, are the context the method adapts to
//!   (`n` as many as the in-context models take, at most `T - 2`);
//! - **one step**: from every remaining state `x_t`, `t = n..T-2`, one predicted step against
//!   `x_{t+1}`;
//! - **open loop**: from `x_n`, `T - 1 - n` predicted steps against `x_{n+1}, ..., x_{T-1}`;
//!   diverged when it leaves the floating-point range or ends farther from the origin than
//!   `x_n`; LILAD's rollout carries its certificate.
//!
//! MAE and RMSE are those of the table ([`lilad_dataset::evaluation`]), step 0 left out.
//!
//! ```no_run
//! use lilad_experiments::Silent;
//! use lilad_experiments::evaluate::{EvaluateOptions, evaluate_pool, markdown};
//!
//! let options = EvaluateOptions {
//!     pool: "my-system.pool".into(),
//!     models: vec!["runs/my-lilad/model".into()],
//!     stable_linear: true,
//!     context_pairs: None,
//!     certify: lilad_certify::CertifyConfig::default(),
//!     backend: lilad_tensor::BackendKind::default(),
//! };
//! let report = evaluate_pool(&options, &Silent)?;
//! print!("{}", markdown(&report));
//! # Ok::<(), anyhow::Error>(())
//! ```

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use lilad_baselines::{CvarModel, MamlModel};
use lilad_certify::{CertifyConfig, InContextMethod};
use lilad_dataset::evaluation::{diverged, rollout_errors};
use lilad_dataset::{ContextPairs, DynamicsMethod, Summary, TaskPool, Trajectory};
use lilad_lyapunov::TrainedModel;
use rayon::prelude::*;
use serde::Serialize;

use crate::observer::Observer;

/// What [`evaluate_pool`] scores: models on a pool's held-out trajectories.
#[derive(Clone, Debug)]
pub struct EvaluateOptions {
    /// A pool with held-out tasks.
    pub pool: PathBuf,
    /// Trained models: ICL or LILAD `model/` directories (or their run directories), MAML or
    /// CVaR run directories.
    pub models: Vec<PathBuf>,
    /// Also score the stable-linear baseline (fitted on each context).
    pub stable_linear: bool,
    /// Context pairs per trajectory (`None`: as many as the in-context models take, 32
    /// without one).
    pub context_pairs: Option<usize>,
    /// LILAD's certification settings.
    pub certify: CertifyConfig,
    /// The backend the models run on.
    pub backend: lilad_tensor::BackendKind,
}

/// One trajectory's scores under one method.
#[derive(Clone, Debug, Serialize)]
pub struct TrajectoryScore {
    /// Method name.
    pub method: String,
    /// Held-out task.
    pub task: String,
    /// Trajectory file.
    pub trajectory: String,
    /// Context pairs the method adapted to.
    pub context_pairs: usize,
    /// Open-loop steps predicted.
    pub steps: usize,
    /// One-step MAE over the remaining pairs.
    pub one_step_mae: f64,
    /// One-step RMSE over the remaining pairs.
    pub one_step_rmse: f64,
    /// Open-loop MAE.
    pub open_loop_mae: f64,
    /// Open-loop RMSE.
    pub open_loop_rmse: f64,
    /// The open-loop rollout left the floating-point range or ended farther out than it began.
    pub diverged: bool,
    /// LILAD: whether the open-loop rollout's certificate holds.
    pub certified: Option<bool>,
    /// LILAD: open-loop steps the certificate attenuated.
    pub attenuated_steps: Option<usize>,
}

/// One method over every held-out trajectory.
#[derive(Clone, Debug, Serialize)]
pub struct MethodSummary {
    /// Method name.
    pub method: String,
    /// The model directory (none for stable-linear).
    pub model: Option<String>,
    /// Trajectories scored.
    pub trajectories: usize,
    /// One-step MAE over trajectories.
    pub one_step_mae: Summary,
    /// One-step RMSE over trajectories.
    pub one_step_rmse: Summary,
    /// Open-loop MAE over trajectories.
    pub open_loop_mae: Summary,
    /// Open-loop RMSE over trajectories.
    pub open_loop_rmse: Summary,
    /// Open-loop rollouts that diverged.
    pub diverged: usize,
    /// LILAD: rollouts whose certificate holds.
    pub certified: Option<usize>,
    /// LILAD: share of the open-loop steps attenuated.
    pub attenuated_share: Option<f64>,
}

/// What `evaluate` writes.
#[derive(Clone, Debug, Serialize)]
pub struct EvaluationReport {
    /// The pool file.
    pub pool: String,
    /// The pool's system name.
    pub system: String,
    /// Held-out tasks.
    pub held_out_tasks: usize,
    /// Context pairs asked for (each trajectory gets at most `T - 2`).
    pub context_pairs: usize,
    /// Per method.
    pub methods: Vec<MethodSummary>,
    /// Per method and trajectory.
    pub trajectories: Vec<TrajectoryScore>,
}

/// A model loaded from a directory.
pub enum LoadedModel {
    /// ICL or LILAD.
    InContext(Box<TrainedModel>),
    /// MAML or CVaR.
    Baseline(Box<dyn DynamicsMethod>),
}

/// Scores `options.models` (and stable-linear when asked) on the held-out trajectories of
/// `options.pool`: the report [`markdown`] and [`write_report`] render.
pub fn evaluate_pool(
    options: &EvaluateOptions,
    observer: &dyn Observer,
) -> Result<EvaluationReport> {
    let pool = TaskPool::load(&options.pool)?;
    evaluate_loaded(
        &pool,
        &options.pool.display().to_string(),
        options,
        observer,
    )
}

/// [`evaluate_pool`] on a pool already in memory (`options.pool` is not read): `name` stands
/// for its file in the report and the errors.
pub fn evaluate_loaded(
    pool: &TaskPool,
    name: &str,
    options: &EvaluateOptions,
    observer: &dyn Observer,
) -> Result<EvaluationReport> {
    anyhow::ensure!(
        !pool.held_out().is_empty(),
        "{name}: the pool holds no held-out task (build it with held-out tasks, kept whole for \
         evaluation)",
    );
    let loaded = load_models(&options.models, pool, name, options, observer)?;
    let context_pairs = options.context_pairs.unwrap_or_else(|| {
        loaded
            .iter()
            .filter_map(|(_, m)| match m {
                LoadedModel::InContext(model) => Some(model.dynamics.config().max_context),
                LoadedModel::Baseline(_) => None,
            })
            .min()
            .unwrap_or(32)
    });
    anyhow::ensure!(context_pairs >= 1, "context pairs: at least 1");
    let mut methods: Vec<(Option<String>, Box<dyn DynamicsMethod + '_>)> = Vec::new();
    for (dir, model) in &loaded {
        let method: Box<dyn DynamicsMethod + '_> = match model {
            LoadedModel::InContext(model) => Box::new(InContextMethod::new(
                model,
                model.info.method.name(),
                options.certify,
            )),
            LoadedModel::Baseline(method) => Box::new(ByReference(method.as_ref())),
        };
        methods.push((Some(dir.clone()), method));
    }
    if options.stable_linear {
        methods.push((None, crate::baselines::stable_linear()));
    }
    let mut report = EvaluationReport {
        pool: name.to_string(),
        system: pool.system().to_string(),
        held_out_tasks: pool.held_out().len(),
        context_pairs,
        methods: Vec::new(),
        trajectories: Vec::new(),
    };
    for (model, method) in &methods {
        let scores = score_method(method.as_ref(), pool, context_pairs, observer)?;
        report
            .methods
            .push(summarise(method.name(), model.clone(), &scores));
        report.trajectories.extend(scores);
    }
    Ok(report)
}

/// Loads every model directory and checks it against the pool (its state dimension; a note
/// when it was trained on another system).
fn load_models(
    dirs: &[PathBuf],
    pool: &TaskPool,
    pool_name: &str,
    options: &EvaluateOptions,
    observer: &dyn Observer,
) -> Result<Vec<(String, LoadedModel)>> {
    let device = options.backend.device();
    let mut loaded = Vec::new();
    for dir in dirs {
        let model = load_model(dir, &device)?;
        if let LoadedModel::InContext(model) = &model {
            anyhow::ensure!(
                model.dim() == pool.dim(),
                "{}: takes {}-dimensional states, the pool {} has {}",
                dir.display(),
                model.dim(),
                pool_name,
                pool.dim()
            );
            if let Some(unchecked) = model.unchecked() {
                observer.warn(&format!("{}: {unchecked}", dir.display()));
            }
            if model.info.system != pool.system() {
                observer.note(&format!(
                    "note: {} was trained on `{}`, the pool is `{}`",
                    dir.display(),
                    model.info.system,
                    pool.system()
                ));
            }
        }
        loaded.push((dir.display().to_string(), model));
    }
    Ok(loaded)
}

/// A borrowed method, so that loaded baselines and in-context methods share one list.
struct ByReference<'m>(&'m dyn DynamicsMethod);

impl DynamicsMethod for ByReference<'_> {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn adapt<'a>(
        &'a self,
        context: ContextPairs<'_>,
    ) -> Result<Box<dyn lilad_dataset::AdaptedDynamics + 'a>, lilad_dataset::EvaluationError> {
        self.0.adapt(context)
    }
}

/// Loads a model directory: an in-context model (its `model/` directory or the run directory
/// above it), or a MAML or CVaR run.
pub fn load_model(dir: &Path, device: &lilad_tensor::Device) -> Result<LoadedModel> {
    for candidate in [dir.to_owned(), dir.join(lilad_trainer::MODEL_DIR)] {
        if candidate.join(lilad_lyapunov::TRAINED_FILE).is_file() {
            let model = TrainedModel::load(&candidate, device)
                .with_context(|| format!("{}", dir.display()))?;
            return Ok(LoadedModel::InContext(Box::new(model)));
        }
    }
    if dir.join(lilad_baselines::CONFIG_FILE).is_file() {
        if let Ok(model) = MamlModel::load(dir, device) {
            return Ok(LoadedModel::Baseline(Box::new(model)));
        }
        let model = CvarModel::load(dir, device).with_context(|| {
            format!(
                "{}: neither a MAML nor a CVaR model loads from it",
                dir.display()
            )
        })?;
        return Ok(LoadedModel::Baseline(Box::new(model)));
    }
    anyhow::bail!(
        "{}: not a trained model: expected {} (ICL or LILAD, a training's output), \
         {}/{} in it, or a MAML/CVaR run with {}",
        dir.display(),
        lilad_lyapunov::TRAINED_FILE,
        lilad_trainer::MODEL_DIR,
        lilad_lyapunov::TRAINED_FILE,
        lilad_baselines::CONFIG_FILE
    )
}

/// Every held-out trajectory of `pool` under `method`, in the pool's order.
///
/// The trajectories are scored in parallel: each adapts to its own first pairs and rolls out
/// on its own, so the scores are those of one after the other (the first failing
/// trajectory's error, if any).
pub fn score_method(
    method: &dyn DynamicsMethod,
    pool: &TaskPool,
    context_pairs: usize,
    observer: &dyn Observer,
) -> Result<Vec<TrajectoryScore>> {
    let mut scored = Vec::new();
    for task in pool.held_out() {
        for trajectory in &task.trajectories {
            if trajectory.rows() < 3 {
                observer.note(&format!(
                    "note: {}/{} has {} rows; scoring needs a context pair and a step after it, \
                     so it is left out",
                    task.name,
                    trajectory.name,
                    trajectory.rows()
                ));
                continue;
            }
            scored.push((task.name.as_str(), trajectory));
        }
    }
    anyhow::ensure!(
        !scored.is_empty(),
        "no held-out trajectory has the 3 rows scoring needs"
    );
    scored
        .par_iter()
        .map(|&(task, trajectory)| {
            score_trajectory(method, task, trajectory, context_pairs)
                .with_context(|| format!("{} on {}/{}", method.name(), task, trajectory.name))
        })
        // In full before the errors are looked at, so the first trajectory's error is the one.
        .collect::<Vec<_>>()
        .into_iter()
        .collect()
}

/// One trajectory: adapt to its first pairs, then one step from each remaining state and an
/// open-loop rollout from the first of them.
fn score_trajectory(
    method: &dyn DynamicsMethod,
    task: &str,
    trajectory: &Trajectory,
    context_pairs: usize,
) -> Result<TrajectoryScore> {
    let d = trajectory.dim;
    let rows = trajectory.rows();
    let n = context_pairs.min(rows - 2);
    let x: Vec<f32> = trajectory.states[..n * d]
        .iter()
        .map(|&v| v as f32)
        .collect();
    let y: Vec<f32> = trajectory.states[d..(n + 1) * d]
        .iter()
        .map(|&v| v as f32)
        .collect();
    let adapted = method.adapt(ContextPairs {
        x: &x,
        y: &y,
        dim: d,
    })?;
    let truth = &trajectory.states[n * d..];
    let steps = rows - 1 - n;

    // One step from every remaining state that has a successor, all at once.
    let starts = &truth[..steps * d];
    let one_step = adapted.rollout(starts, 1)?;
    let (mut abs, mut sq) = (0.0, 0.0);
    for (k, rollout) in one_step.iter().enumerate() {
        let (mae, rmse) = rollout_errors(&rollout.states, &truth[k * d..(k + 2) * d], d);
        abs += mae;
        sq += rmse * rmse;
    }
    let one_step_mae = abs / steps as f64;
    let one_step_rmse = (sq / steps as f64).sqrt();

    let open_loop = adapted.rollout(&truth[..d], steps)?.remove(0);
    anyhow::ensure!(
        open_loop.states.len() == truth.len(),
        "the rollout has {} values, expected {}",
        open_loop.states.len(),
        truth.len()
    );
    let (open_loop_mae, open_loop_rmse) = rollout_errors(&open_loop.states, truth, d);
    let details = open_loop.details.as_ref();
    Ok(TrajectoryScore {
        method: method.name().to_string(),
        task: task.to_string(),
        trajectory: trajectory.name.clone(),
        context_pairs: n,
        steps,
        one_step_mae,
        one_step_rmse,
        open_loop_mae,
        open_loop_rmse,
        diverged: diverged(&open_loop.states, d),
        certified: details.and_then(|d| d["certified"].as_bool()),
        attenuated_steps: details
            .and_then(|d| d["attenuated_steps"].as_u64())
            .map(|n| n as usize),
    })
}

/// The summary of one method's trajectory scores.
pub fn summarise(method: &str, model: Option<String>, scores: &[TrajectoryScore]) -> MethodSummary {
    let of =
        |f: fn(&TrajectoryScore) -> f64| Summary::of(&scores.iter().map(f).collect::<Vec<_>>());
    let certified: Vec<bool> = scores.iter().filter_map(|s| s.certified).collect();
    let attenuated: usize = scores.iter().filter_map(|s| s.attenuated_steps).sum();
    let steps: usize = scores.iter().map(|s| s.steps).sum();
    MethodSummary {
        method: method.to_string(),
        model,
        trajectories: scores.len(),
        one_step_mae: of(|s| s.one_step_mae),
        one_step_rmse: of(|s| s.one_step_rmse),
        open_loop_mae: of(|s| s.open_loop_mae),
        open_loop_rmse: of(|s| s.open_loop_rmse),
        diverged: scores.iter().filter(|s| s.diverged).count(),
        certified: (!certified.is_empty()).then(|| certified.iter().filter(|&&c| c).count()),
        attenuated_share: (!certified.is_empty()).then(|| attenuated as f64 / steps.max(1) as f64),
    }
}

/// The report as a Markdown table.
pub fn markdown(report: &EvaluationReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Held-out evaluation of `{}` ({}): {} held-out task(s), context of up to {} pairs per trajectory; \
         mean ± std over trajectories.\n",
        report.system, report.pool, report.held_out_tasks, report.context_pairs
    );
    out.push_str(
        "| method | trajectories | one-step MAE | one-step RMSE | open-loop MAE | open-loop RMSE | diverged | certified | attenuated |\n\
         |---|---|---|---|---|---|---|---|---|\n",
    );
    for m in &report.methods {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {}/{} | {} | {} |",
            m.method,
            m.trajectories,
            crate::table::format_summary(m.one_step_mae),
            crate::table::format_summary(m.one_step_rmse),
            crate::table::format_summary(m.open_loop_mae),
            crate::table::format_summary(m.open_loop_rmse),
            m.diverged,
            m.trajectories,
            m.certified
                .map_or("-".into(), |c| format!("{c}/{}", m.trajectories)),
            m.attenuated_share
                .map_or("-".into(), |a| format!("{:.1}%", 100.0 * a)),
        );
    }
    out
}

/// evaluation.md, evaluation.csv and evaluation.json in `dir`, each written atomically.
pub fn write_report(dir: &Path, report: &EvaluationReport, markdown: &str) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut csv = csv::Writer::from_writer(Vec::new());
    for score in &report.trajectories {
        csv.serialize(score)?;
    }
    let csv = csv.into_inner().context("writing the CSV rows")?;
    let json = serde_json::to_string_pretty(report)?;
    for (name, bytes) in [
        ("evaluation.md", markdown.as_bytes()),
        ("evaluation.csv", &csv),
        ("evaluation.json", json.as_bytes()),
    ] {
        crate::files::write_atomic(&dir.join(name), bytes)?;
    }
    Ok(())
}
