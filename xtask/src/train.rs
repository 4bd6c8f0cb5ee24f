//! `cargo xtask train`: one training run of one method on one system.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::Instant;

use anyhow::{Context, Result};
use lilad_dataset::{PoolConfig, TaskPool};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{
    Event, Method, MetricsRecord, Profile, RunOptions, RunOutcome, TrainConfig, TrainError,
    ValidationMetrics,
};

use crate::report::{ReportArgs, Reporter};
use crate::util::{load_system, workspace_root};

/// Arguments of `cargo xtask train`.
#[derive(clap::Args)]
pub struct Args {
    /// System: sp, dp, mg, seir, pde, or a path to a system .toml file.
    #[arg(long, required_unless_present = "pool", conflicts_with = "pool")]
    system: Option<String>,
    /// A pool file to train on instead of a system's generated pool: your own data, from
    /// `cargo xtask pool` (or any pool `cargo xtask generate` wrote).
    #[arg(long)]
    pool: Option<PathBuf>,
    /// The decrease rate LILAD's V is trained for (default: the system's; for a --pool, the
    /// suggestion of `cargo xtask beta`, recorded in the model's trained.json).
    #[arg(long)]
    beta: Option<f64>,
    /// Method: icl, lilad, maml or cvar.
    #[arg(long, value_enum)]
    method: TrainMethod,
    /// Settings: smoke (seconds), quick (a 2-core CPU), paper (Table 2, for a GPU).
    #[arg(long, default_value = "quick")]
    profile: Profile,
    /// A training config TOML replacing the profile's (see `--print-config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the configuration that would run, as TOML, and exit.
    #[arg(long)]
    print_config: bool,
    /// Backend: ndarray, flex or wgpu (when built with it).
    #[arg(long, default_value_t = BackendKind::default())]
    backend: BackendKind,
    /// Run directory (default: results/<profile>/train/<system>-<method>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in --out from its latest checkpoint.
    #[arg(long)]
    resume: bool,
    /// Where generated pools are cached (default: results/pools).
    #[arg(long)]
    pools: Option<PathBuf>,
    /// LILAD with a `[warm_start]` table: the trained model directory (an ICL run's
    /// `DIR/model`, of the same pool and sizes) whose G it starts from.
    #[arg(long, value_name = "DIR")]
    dynamics_from: Option<PathBuf>,
    /// LILAD as the paper's Algorithm 1, `G` and `V` from their seeded initialisation (the
    /// profile's LILAD starts from a trained ICL `G`).
    #[arg(long, conflicts_with_all = ["config", "dynamics_from"])]
    from_scratch: bool,
    #[command(flatten)]
    report: ReportArgs,
}

/// The methods `train` runs.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TrainMethod {
    /// G alone on the data term.
    Icl,
    /// Algorithm 1: G and V in alternation.
    Lilad,
    /// One-step MAML on an MLP.
    Maml,
    /// Nested-CVaR regression on an MLP.
    Cvar,
}

pub fn run(args: Args) -> Result<()> {
    if let Some(path) = args.pool.clone() {
        return run_on_pool(&args, &path);
    }
    let spec = load_system(
        args.system
            .as_deref()
            .expect("clap requires --system or --pool"),
    )?;
    let method = match args.method {
        TrainMethod::Icl => Method::Icl,
        TrainMethod::Lilad => Method::Lilad,
        TrainMethod::Maml | TrainMethod::Cvar => {
            let in_context =
                TrainConfig::profile(args.profile, Method::Lilad, &spec.name, spec.dim());
            if args.print_config {
                return print_baseline_config(&args, &in_context);
            }
            let progress = Reporter::new(&args.report);
            let pool = pool_for(
                &spec,
                &in_context,
                &args.pools.clone().unwrap_or_else(pools_dir),
                &progress,
            )?;
            return run_baseline(&args, &spec.name, &pool, &in_context, &progress);
        }
    };
    let config = match &args.config {
        Some(path) => TrainConfig::from_toml_file(path)?,
        None => profile_config(&args, method, &spec.name, spec.dim()),
    };
    check_method(&config, method)?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let (beta, beta_source) = match args.beta {
        Some(beta) => (beta, Some("--beta".to_string())),
        None => (spec.beta, None),
    };
    let progress = Reporter::new(&args.report);
    let pool = pool_for(
        &spec,
        &config,
        &args.pools.clone().unwrap_or_else(pools_dir),
        &progress,
    )?;
    train_and_report(&args, &config, &pool, (beta, beta_source), &progress)
}

/// A warm-started LILAD without `--dynamics-from`: the profile's ICL of the same seed trained
/// on the same pool into its own run directory (or found finished there), whose model
/// directory is returned.
fn train_icl_to_start_from(
    args: &Args,
    config: &TrainConfig,
    pool: &TaskPool,
    progress: &Reporter,
) -> Result<PathBuf> {
    let mut icl = TrainConfig::profile(args.profile, Method::Icl, pool.system(), pool.dim());
    if args.pool.is_some() {
        icl = fit_to_pool(icl, pool)?;
    }
    icl.seed = config.seed;
    anyhow::ensure!(
        icl.model == config.model && icl.validation_tasks == config.validation_tasks,
        "this LILAD configuration starts from a trained G ([warm_start]) whose sizes or \
         validation split differ from the {} profile's ICL; train that ICL yourself and pass \
         its model directory with --dynamics-from DIR",
        args.profile.name()
    );
    let system = pool.system().to_string();
    // Beside LILAD's by default; with --out, inside it (the two runs need directories of their
    // own).
    let dir = match &args.out {
        Some(out) => out.join("icl"),
        None => run_dir(args, &system, "icl"),
    };
    progress.line(format!(
        "{system}-lilad starts from the G of an ICL model: training it first in {}",
        dir.display()
    ));
    train_run(
        format!("{system}-icl"),
        &icl,
        pool,
        Start {
            beta: 0.99,
            beta_source: Some("unused by ICL".into()),
            initial_dynamics: None,
        },
        args.backend,
        &dir,
        true,
        progress,
    )
    .map_err(|err| {
        training_error(err, &system, &icl, &dir).context(
            "the ICL model a warm-started LILAD starts from (or pass one with --dynamics-from)",
        )
    })?;
    Ok(dir.join(lilad_trainer::MODEL_DIR))
}

/// The profile's configuration of `method`, LILAD from scratch with `--from-scratch`.
fn profile_config(args: &Args, method: Method, system: &str, dim: usize) -> TrainConfig {
    if args.from_scratch {
        TrainConfig::from_scratch(args.profile, method, system, dim)
    } else {
        TrainConfig::profile(args.profile, method, system, dim)
    }
}

/// `--method` and the configuration's method agree.
fn check_method(config: &TrainConfig, method: Method) -> Result<()> {
    anyhow::ensure!(
        config.method == method,
        "--method {} but the config trains {}; make them agree",
        method.name(),
        config.method.name()
    );
    Ok(())
}

/// The run directory: `--out`, or `results/<profile>/train/<system>-<method>`.
fn run_dir(args: &Args, system: &str, method: &str) -> PathBuf {
    args.out.clone().unwrap_or_else(|| {
        workspace_root()
            .join("results")
            .join(args.profile.name())
            .join("train")
            .join(format!("{system}-{method}"))
    })
}

/// Trains ICL or LILAD on `pool` into the run directory and says where the model is.
fn train_and_report(
    args: &Args,
    config: &TrainConfig,
    pool: &TaskPool,
    beta: (f64, Option<String>),
    progress: &Reporter,
) -> Result<()> {
    let system = pool.system().to_string();
    let initial_dynamics = match (&config.warm_start, &args.dynamics_from) {
        (Some(_), None) => Some(train_icl_to_start_from(args, config, pool, progress)?),
        (_, given) => given.clone(),
    };
    let out = run_dir(args, &system, config.method.name());
    let start = Instant::now();
    // The user's own run directory: whatever it holds is theirs, so an unreadable model or
    // checkpoint is an error here, never a reason to start over.
    train_run(
        format!("{system}-{}", config.method.name()),
        config,
        pool,
        Start {
            beta: beta.0,
            beta_source: beta.1,
            initial_dynamics,
        },
        args.backend,
        &out,
        args.resume,
        progress,
    )
    .map_err(|err| training_error(err, &system, config, &out))?;
    eprintln!(
        "trained {} on {system} in {:.1} s: {}",
        config.method.name(),
        start.elapsed().as_secs_f64(),
        out.join(lilad_trainer::MODEL_DIR).display()
    );
    Ok(())
}

/// `train --pool FILE`: the profile's settings fitted to the pool's size, `beta` from
/// `--beta` or the pool's own suggestion.
fn run_on_pool(args: &Args, path: &Path) -> Result<()> {
    let pool = TaskPool::load(path)?;
    let method = match args.method {
        TrainMethod::Icl => Method::Icl,
        TrainMethod::Lilad => Method::Lilad,
        TrainMethod::Maml | TrainMethod::Cvar => {
            let in_context = fit_to_pool(
                TrainConfig::profile(args.profile, Method::Lilad, pool.system(), pool.dim()),
                &pool,
            )?;
            if args.print_config {
                return print_baseline_config(args, &in_context);
            }
            let progress = Reporter::new(&args.report);
            return run_baseline(args, pool.system(), &pool, &in_context, &progress);
        }
    };
    let config = match &args.config {
        Some(file) => TrainConfig::from_toml_file(file)?,
        None => fit_to_pool(
            profile_config(args, method, pool.system(), pool.dim()),
            &pool,
        )?,
    };
    check_method(&config, method)?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let beta = match (args.beta, method) {
        (Some(beta), _) => (beta, Some("--beta".to_string())),
        (None, Method::Lilad) => {
            let (beta, why) = crate::pool::suggested_beta(&pool, path)?;
            eprintln!("beta = {beta}, {why}");
            (beta, Some(why))
        }
        // ICL never uses beta; the suggestion, where there is one, documents the data.
        (None, Method::Icl) => match crate::pool::suggested_beta(&pool, path) {
            Ok((beta, why)) => (beta, Some(why)),
            Err(_) => (
                0.99,
                Some("unused by ICL; no beta could be suggested for this pool".into()),
            ),
        },
    };
    train_and_report(args, &config, &pool, beta, &Reporter::new(&args.report))
}

/// A profile's configuration with the pool's sizes: every task but the validation ones
/// trains, and the context fits the pairs a task has.
fn fit_to_pool(mut config: TrainConfig, pool: &TaskPool) -> Result<TrainConfig> {
    anyhow::ensure!(
        pool.tasks() >= 2,
        "the pool holds {} task(s); training needs two or more (one is held out for validation)",
        pool.tasks()
    );
    anyhow::ensure!(
        pool.pairs_per_task() >= 2,
        "the pool's tasks hold {} pair(s) each; a prompt needs at least 2 (record longer \
         trajectories)",
        pool.pairs_per_task()
    );
    config.pool_tasks = pool.tasks();
    config.pairs_per_task = pool.pairs_per_task();
    // A fifth of the tasks validate, as many as the profile's at most, and at least one.
    config.validation_tasks = (pool.tasks() / 5).clamp(1, config.validation_tasks);
    if config.model.context + 1 > pool.pairs_per_task() {
        let context = pool.pairs_per_task() - 1;
        eprintln!(
            "note: the profile's context of {} pairs needs {} pairs per task, the pool has {}; \
             training with a context of {context}",
            config.model.context,
            config.model.context + 1,
            pool.pairs_per_task()
        );
        config.model.context = context;
    }
    config.validate()?;
    Ok(config)
}

/// Where generated pools are cached.
pub fn pools_dir() -> PathBuf {
    workspace_root().join("results").join("pools")
}

/// The pool a configuration trains on, as a stage of its own (`<system>: pool started` and
/// `done` off a terminal): loaded from the cache when it is there and passes its checks,
/// generated (and cached, atomically) otherwise.
pub fn pool_for(
    spec: &SystemSpec,
    config: &TrainConfig,
    cache: &Path,
    progress: &Reporter,
) -> Result<TaskPool> {
    progress.stage_started(&spec.name, "pool");
    let start = Instant::now();
    let pool = pool_of_size(
        spec,
        config.pool_tasks,
        config.pairs_per_task,
        cache,
        progress,
    )?;
    progress.stage_done(&spec.name, "pool", start.elapsed().as_secs_f64());
    Ok(pool)
}

/// A pool of `tasks x pairs` with the system's pool seed, cached under `cache`.
///
/// A cached file that fails its checks (unreadable, truncated, corrupted, of another
/// definition of the system, or of another size) is named on stderr with the reason, and
/// generated again in its place.
pub fn pool_of_size(
    spec: &SystemSpec,
    tasks: usize,
    pairs: usize,
    cache: &Path,
    progress: &Reporter,
) -> Result<TaskPool> {
    let pool_config = PoolConfig {
        tasks,
        pairs_per_task: pairs,
        ..PoolConfig::from_spec(spec)
    };
    let path = cache.join(format!(
        "{}-{}x{}-seed{}.pool",
        spec.name, tasks, pairs, pool_config.seed
    ));
    match cached_pool(&path, spec, tasks, pairs) {
        Some(Ok(pool)) => {
            progress.line(format!("{}: pool {} loaded", spec.name, path.display()));
            return Ok(pool);
        }
        Some(Err(why)) => {
            progress.warn(format!(
                "rejected the cached pool {why}; generating it again"
            ));
        }
        None => {}
    }
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    progress.line(format!(
        "{}: generating pool {} ({tasks} tasks x {pairs} pairs)",
        spec.name,
        path.display()
    ));
    // Tasks finish on the generator's threads, hence the lock and the shared count.
    let bar = Mutex::new(progress.pool(&spec.name, tasks as u64));
    let generated = AtomicU64::new(0);
    TaskPool::generate_to_file(spec, &pool_config, &path, || {
        let done = generated.fetch_add(1, Ordering::Relaxed) + 1;
        bar.lock()
            .unwrap_or_else(PoisonError::into_inner)
            .update(done, String::new(), false);
    })?;
    bar.into_inner()
        .unwrap_or_else(PoisonError::into_inner)
        .finish();
    Ok(TaskPool::load_for(&path, spec)?)
}

/// The pool cached at `path`: `None` when there is no file, the reason it cannot be used
/// (starting with the file's name) when it fails its checks.
fn cached_pool(
    path: &Path,
    spec: &SystemSpec,
    tasks: usize,
    pairs: usize,
) -> Option<Result<TaskPool, String>> {
    if !path.exists() {
        return None;
    }
    Some(match TaskPool::load_for(path, spec) {
        Ok(pool) if pool.tasks() == tasks && pool.pairs_per_task() == pairs => Ok(pool),
        Ok(pool) => Err(format!(
            "{}: holds {} tasks x {} pairs, its name says {tasks} x {pairs}",
            path.display(),
            pool.tasks(),
            pool.pairs_per_task()
        )),
        // The pool's errors name the file first.
        Err(err) => Err(err.to_string()),
    })
}

/// `<system>-<method>`, the label of a run's bar and lines.
fn spec_label(spec: &SystemSpec, method: Method) -> String {
    format!("{}-{}", spec.name, method.name())
}

/// Trains (or resumes, or loads when finished) an ICL or LILAD run into the cache entry `dir`,
/// with a progress bar (or lines) showing step, losses, validation, steps/s and ETA.
///
/// With `resume`, `dir` is treated as a cache entry: one whose `config.toml` is not this
/// configuration, or whose model or checkpoint cannot be read (a torn or corrupted
/// directory), is named on stderr with the reason, removed and trained again from scratch.
#[allow(clippy::too_many_arguments)]
pub fn train_in_context(
    spec: &SystemSpec,
    config: &TrainConfig,
    pool: &TaskPool,
    backend: BackendKind,
    dir: &Path,
    initial_dynamics: Option<&Path>,
    resume: bool,
    progress: &Reporter,
) -> Result<RunOutcome> {
    let label = spec_label(spec, config.method);
    let train = || {
        train_run(
            label.clone(),
            config,
            pool,
            Start {
                beta: spec.beta,
                beta_source: None,
                initial_dynamics: initial_dynamics.map(Path::to_path_buf),
            },
            backend,
            dir,
            resume,
            progress,
        )
    };
    if resume {
        // A first try settles whether the entry is sound; only a rejected one runs again.
        let why = match foreign_config(dir, config) {
            Some(why) => why,
            None => {
                let had_entry = dir.join(lilad_trainer::CONFIG_FILE).is_file();
                match train() {
                    Err(err) if had_entry && is_unreadable_entry(&err, dir) => err.to_string(),
                    other => {
                        return other.map_err(|err| training_error(err, &spec.name, config, dir));
                    }
                }
            }
        };
        progress.warn(format!(
            "rejected the cached model {}: {why}; training it again",
            dir.display()
        ));
        std::fs::remove_dir_all(dir)
            .with_context(|| format!("removing the rejected {}", dir.display()))?;
    }
    train().map_err(|err| training_error(err, &spec.name, config, dir))
}

/// Why `dir` holds a run of another configuration than `config`, when it does: a cache
/// entry's name is the hash of its configuration, so a `config.toml` that differs was torn
/// or edited.
fn foreign_config(dir: &Path, config: &TrainConfig) -> Option<String> {
    let path = dir.join(lilad_trainer::CONFIG_FILE);
    let written = std::fs::read(&path).ok()?;
    (written != config.to_toml().as_bytes()).then(|| {
        format!(
            "{} is not the configuration this entry was made for (torn or edited)",
            path.display()
        )
    })
}

/// Whether `err` says that something already in `dir` cannot be read: its finished model,
/// a checkpoint, or a file of either.
fn is_unreadable_entry(err: &TrainError, dir: &Path) -> bool {
    match err {
        TrainError::ConfigFile { path, .. } | TrainError::Checkpoint { path, .. } => {
            path.starts_with(dir)
        }
        TrainError::Io { action, path, .. } => {
            action.starts_with("reading") && path.starts_with(dir)
        }
        // Model errors of a run are those of loading the saved model or checkpoint weights
        // (a configuration that builds no model is refused before anything is read).
        TrainError::Model(_) => true,
        _ => false,
    }
}

/// A training error with what was being trained where.
fn training_error(
    err: TrainError,
    system: &str,
    config: &TrainConfig,
    dir: &Path,
) -> anyhow::Error {
    anyhow::Error::new(err).context(format!(
        "training {} on {system} in {}",
        config.method.name(),
        dir.display()
    ))
}

/// What a run starts from beside its configuration and pool: the decrease rate (and where it
/// came from, when not the system's), and a warm start's trained model.
struct Start {
    beta: f64,
    beta_source: Option<String>,
    initial_dynamics: Option<PathBuf>,
}

/// One call of [`lilad_trainer::run`], reporting its events to `progress`.
#[allow(clippy::too_many_arguments)]
fn train_run(
    label: String,
    config: &TrainConfig,
    pool: &TaskPool,
    start: Start,
    backend: BackendKind,
    dir: &Path,
    resume: bool,
    progress: &Reporter,
) -> Result<RunOutcome, TrainError> {
    let device = backend.autodiff_device();
    let mut bar = progress.training(&label, config.max_steps());
    let mut last_validation = String::new();
    let beta = start.beta;
    let options = RunOptions {
        dir: dir.to_owned(),
        resume,
        stop_after: None,
        beta_source: start.beta_source,
        initial_dynamics: start.initial_dynamics,
    };
    let outcome = lilad_trainer::run(
        config,
        pool,
        beta,
        device,
        &options,
        &mut |event| match event {
            Event::Started { first_step, .. } => bar.start(first_step),
            Event::Step(record) => {
                if let Some(v) = &record.validation {
                    last_validation = validation_summary(v);
                }
                bar.update(
                    record.step.step + 1,
                    step_summary(record, &last_validation),
                    record.validation.is_some(),
                );
            }
            Event::Checkpoint(_) => {}
            Event::FitStopped { steps } => {
                bar.end_at(steps, format!("V fit met its target{last_validation}"))
            }
        },
    )?;
    bar.finish();
    if outcome.already_done {
        progress.line(format!(
            "{label}: finished model in {} reused",
            dir.display()
        ));
    }
    Ok(outcome)
}

/// ` | val <data loss> viol <rate>%`: the last validation, as the bar and the lines show it.
fn validation_summary(v: &ValidationMetrics) -> String {
    match v.violation_rate {
        Some(rate) => format!(" | val {:.4} viol {:.1}%", v.data_loss, 100.0 * rate),
        None => format!(" | val {:.4}", v.data_loss),
    }
}

/// `<phase> loss <loss> data <data loss>[ V-viol <violation>]` and the last validation.
fn step_summary(record: &MetricsRecord, last_validation: &str) -> String {
    let violation = record
        .step
        .violation
        .map_or(String::new(), |v| format!(" V-viol {v:.2e}"));
    format!(
        "{} loss {:.4} data {:.4}{violation}{last_validation}",
        record.step.phase.name(),
        record.step.loss,
        record.step.data_loss,
    )
}

/// The baseline configuration `train --method maml|cvar --print-config` prints.
fn print_baseline_config(args: &Args, in_context: &TrainConfig) -> Result<()> {
    let baseline = baseline_config(args, in_context);
    println!("{}", serde_json::to_string_pretty(&baseline)?);
    Ok(())
}

fn baseline_name(args: &Args) -> &'static str {
    if args.method == TrainMethod::Maml {
        "maml"
    } else {
        "cvar"
    }
}

/// The profile's MAML or CVaR configuration for the in-context runs' split. MAML's support
/// and query sets shrink to fit a pool with fewer pairs per task than they take (a recorded
/// pool of short trajectories); the built-in pools are far larger.
fn baseline_config(args: &Args, in_context: &TrainConfig) -> crate::baselines::BaselineConfig {
    let train_tasks = in_context.pool_tasks - in_context.validation_tasks;
    let mut config =
        crate::baselines::BaselineConfig::of(baseline_name(args), args.profile, None, train_tasks)
            .expect("maml and cvar are trained baselines");
    let pairs = in_context.pairs_per_task;
    if let crate::baselines::BaselineConfig::Maml(maml) = &mut config
        && maml.support_pairs + maml.query_pairs > pairs
    {
        let support = maml.support_pairs.min((pairs / 3).max(1));
        let query = maml.query_pairs.min(pairs - support);
        eprintln!(
            "note: MAML's {} support and {} query pairs exceed the pool's {pairs} pairs per \
             task; using {support} and {query}",
            maml.support_pairs, maml.query_pairs
        );
        (maml.support_pairs, maml.query_pairs) = (support, query);
    }
    config
}

/// `train --method maml|cvar`: the pool and split of the profile's in-context runs, the
/// baseline's own configuration (`--config` as JSON is not offered; the profile decides).
fn run_baseline(
    args: &Args,
    system: &str,
    pool: &TaskPool,
    in_context: &TrainConfig,
    progress: &Reporter,
) -> Result<()> {
    anyhow::ensure!(
        args.config.is_none() && !args.resume,
        "--config and --resume apply to icl and lilad; MAML and CVaR runs take seconds and restart"
    );
    let train_tasks: Vec<usize> =
        (0..in_context.pool_tasks - in_context.validation_tasks).collect();
    let name = baseline_name(args);
    let baseline = baseline_config(args, in_context);
    let out = run_dir(args, system, name);
    let run = crate::baselines::BaselineRun {
        system,
        pool,
        train_tasks: &train_tasks,
        dir: out.clone(),
        backend: args.backend,
        progress,
    };
    let start = Instant::now();
    baseline.train(&run)?;
    eprintln!(
        "trained {name} on {system} in {:.1} s: {}",
        start.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}
