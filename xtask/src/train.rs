//! `cargo xtask train`: one training run of one method on one system.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use lilad_dataset::{PoolConfig, TaskPool};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{Event, Method, Profile, RunOptions, RunOutcome, TrainConfig};

use crate::util::{load_system, workspace_root};

/// Arguments of `cargo xtask train`.
#[derive(clap::Args)]
pub struct Args {
    /// System: sp, dp, mg, seir, pde, or a path to a system .toml file.
    #[arg(long)]
    system: String,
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
    let spec = load_system(&args.system)?;
    let method = match args.method {
        TrainMethod::Icl => Method::Icl,
        TrainMethod::Lilad => Method::Lilad,
        TrainMethod::Maml | TrainMethod::Cvar => return run_baseline(&args, &spec),
    };
    let config = match &args.config {
        Some(path) => TrainConfig::from_toml_file(path)?,
        None => TrainConfig::profile(args.profile, method, &spec.name, spec.dim()),
    };
    anyhow::ensure!(
        config.method == method,
        "--method {} but the config trains {}; make them agree",
        method.name(),
        config.method.name()
    );
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let out = args.out.unwrap_or_else(|| {
        workspace_root()
            .join("results")
            .join(args.profile.name())
            .join("train")
            .join(format!("{}-{}", spec.name, method.name()))
    });
    let progress = MultiProgress::new();
    let pool = pool_for(
        &spec,
        &config,
        &args.pools.clone().unwrap_or_else(pools_dir),
        &progress,
    )?;
    let start = Instant::now();
    train_in_context(
        &spec,
        &config,
        &pool,
        args.backend,
        &out,
        args.resume,
        &progress,
    )?;
    eprintln!(
        "trained {} on {} in {:.1} s: {}",
        config.method.name(),
        spec.name,
        start.elapsed().as_secs_f64(),
        out.join(lilad_trainer::MODEL_DIR).display()
    );
    Ok(())
}

/// Where generated pools are cached.
pub fn pools_dir() -> PathBuf {
    workspace_root().join("results").join("pools")
}

/// The pool a configuration trains on: loaded from the cache when it is there and fits,
/// generated (and cached, atomically) otherwise.
pub fn pool_for(
    spec: &SystemSpec,
    config: &TrainConfig,
    cache: &Path,
    progress: &MultiProgress,
) -> Result<TaskPool> {
    pool_of_size(
        spec,
        config.pool_tasks,
        config.pairs_per_task,
        cache,
        progress,
    )
}

/// A pool of `tasks x pairs` with the system's pool seed, cached under `cache`.
pub fn pool_of_size(
    spec: &SystemSpec,
    tasks: usize,
    pairs: usize,
    cache: &Path,
    progress: &MultiProgress,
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
    if path.is_file()
        && let Ok(pool) = TaskPool::load_for(&path, spec)
        && pool.tasks() == tasks
        && pool.pairs_per_task() == pairs
    {
        return Ok(pool);
    }
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    let bar = progress.add(
        ProgressBar::new(tasks as u64).with_style(
            ProgressStyle::with_template(
                "{prefix:>12} pool {pos}/{len} tasks {wide_bar} {elapsed}",
            )
            .expect("valid template"),
        ),
    );
    bar.set_prefix(spec.name.clone());
    TaskPool::generate_to_file(spec, &pool_config, &path, || bar.inc(1))?;
    bar.finish_and_clear();
    Ok(TaskPool::load_for(&path, spec)?)
}

/// Trains (or resumes, or loads when finished) an ICL or LILAD run into `dir`, with a progress
/// bar showing step, losses, violation rate, steps/s and ETA.
pub fn train_in_context(
    spec: &SystemSpec,
    config: &TrainConfig,
    pool: &TaskPool,
    backend: BackendKind,
    dir: &Path,
    resume: bool,
    progress: &MultiProgress,
) -> Result<RunOutcome> {
    let device = backend.autodiff_device();
    let bar = progress.add(
        ProgressBar::new(config.steps).with_style(
            ProgressStyle::with_template(
                "{prefix:>12} [{bar:30}] {pos}/{len} {msg} ({per_sec}, eta {eta})",
            )
            .expect("valid template")
            .progress_chars("=> "),
        ),
    );
    bar.set_prefix(format!("{}-{}", spec.name, config.method.name()));
    let mut last_validation = String::new();
    let options = RunOptions {
        dir: dir.to_owned(),
        resume,
        stop_after: None,
    };
    let outcome =
        lilad_trainer::run(
            config,
            pool,
            spec.beta,
            device,
            &options,
            &mut |event| match event {
                Event::Started { first_step, .. } => bar.set_position(first_step),
                Event::Step(record) => {
                    if let Some(v) = &record.validation {
                        last_validation = match v.violation_rate {
                            Some(rate) => {
                                format!(" | val {:.4} viol {:.1}%", v.data_loss, 100.0 * rate)
                            }
                            None => format!(" | val {:.4}", v.data_loss),
                        };
                    }
                    let violation = record
                        .step
                        .violation
                        .map_or(String::new(), |v| format!(" V-viol {v:.2e}"));
                    bar.set_message(format!(
                        "{} loss {:.4} data {:.4}{violation}{last_validation}",
                        record.step.phase.name(),
                        record.step.loss,
                        record.step.data_loss,
                    ));
                    bar.set_position(record.step.step + 1);
                }
                Event::Checkpoint(_) => {}
            },
        )
        .with_context(|| {
            format!(
                "training {} on {} in {}",
                config.method.name(),
                spec.name,
                dir.display()
            )
        })?;
    bar.finish_and_clear();
    Ok(outcome)
}

/// `train --method maml|cvar`: the pool and split of the profile's in-context runs, the
/// baseline's own configuration (`--config` as JSON is not offered; the profile decides).
fn run_baseline(args: &Args, spec: &SystemSpec) -> Result<()> {
    anyhow::ensure!(
        args.config.is_none() && !args.resume,
        "--config and --resume apply to icl and lilad; MAML and CVaR runs take seconds and restart"
    );
    let in_context = TrainConfig::profile(args.profile, Method::Lilad, &spec.name, spec.dim());
    let train_tasks: Vec<usize> =
        (0..in_context.pool_tasks - in_context.validation_tasks).collect();
    let name = if args.method == TrainMethod::Maml {
        "maml"
    } else {
        "cvar"
    };
    let baseline =
        crate::baselines::BaselineConfig::of(name, args.profile, None, train_tasks.len())
            .expect("maml and cvar are trained baselines");
    if args.print_config {
        println!("{}", serde_json::to_string_pretty(&baseline)?);
        return Ok(());
    }
    let out = args.out.clone().unwrap_or_else(|| {
        workspace_root()
            .join("results")
            .join(args.profile.name())
            .join("train")
            .join(format!("{}-{name}", spec.name))
    });
    let progress = MultiProgress::new();
    let pool = pool_for(
        spec,
        &in_context,
        &args.pools.clone().unwrap_or_else(pools_dir),
        &progress,
    )?;
    let run = crate::baselines::BaselineRun {
        spec,
        pool: &pool,
        train_tasks: &train_tasks,
        dir: out.clone(),
        backend: args.backend,
        progress: &progress,
    };
    let start = Instant::now();
    baseline.train(&run)?;
    eprintln!(
        "trained {name} on {} in {:.1} s: {}",
        spec.name,
        start.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}
