//! `lilad train`: one training run of one method on one system.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use lilad_dataset::TaskPool;
use lilad_experiments::MethodId;
use lilad_experiments::baselines::BaselineConfig;
use lilad_experiments::training::{fit_to_pool, pool_for};
use lilad_experiments::user_runs::{HintWords, UserRun, train_baseline};
use lilad_tensor::BackendKind;
use lilad_trainer::{Method, Profile, TrainConfig, TrainDefaults};

use crate::report::{ReportArgs, Reporter};
use crate::util::load_system;

/// Arguments of `lilad train`.
#[derive(clap::Args)]
pub struct Args {
    /// System: sp, dp, mg, seir, pde, or a path to a system .toml file.
    #[arg(long, required_unless_present = "pool", conflicts_with = "pool")]
    system: Option<String>,
    /// A pool file to train on instead of a system's generated pool: your own data, from
    /// `lilad pool` (or any pool `lilad generate` wrote).
    #[arg(long)]
    pool: Option<PathBuf>,
    /// The decrease rate LILAD's V is trained for (default: the system's; for a --pool, the
    /// suggestion of `lilad beta`, recorded in the model's trained.json).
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

/// The methods `train` runs (stable-linear has nothing to train).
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

impl From<TrainMethod> for MethodId {
    fn from(method: TrainMethod) -> Self {
        match method {
            TrainMethod::Icl => MethodId::Icl,
            TrainMethod::Lilad => MethodId::Lilad,
            TrainMethod::Maml => MethodId::Maml,
            TrainMethod::Cvar => MethodId::Cvar,
        }
    }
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
    let progress = Reporter::new(&args.report);
    let Some(method) = MethodId::from(args.method).in_context() else {
        let in_context = TrainConfig::profile(args.profile, Method::Lilad, spec.dim(), &spec.train);
        if args.print_config {
            return print_baseline_config(&args, &in_context, &progress);
        }
        let pool = pool_for(&spec, &in_context, &pools_dir(&args), &progress)?;
        return run_baseline(&args, &spec.name, &pool, &in_context, &progress);
    };
    let config = match &args.config {
        Some(path) => TrainConfig::from_toml_file(path)?,
        None => profile_config(&args, method, spec.dim(), &spec.train),
    };
    check_method(&config, method)?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let beta = match args.beta {
        Some(beta) => (beta, Some("--beta".to_string())),
        None => (spec.beta, None),
    };
    let pool = pool_for(&spec, &config, &pools_dir(&args), &progress)?;
    train_and_report(&args, &config, &pool, beta, &spec.train, &progress)
}

/// `--pools`, or `results/pools` under the working directory.
fn pools_dir(args: &Args) -> PathBuf {
    args.pools
        .clone()
        .unwrap_or_else(|| Path::new("results").join("pools"))
}

/// The profile's configuration of `method`, LILAD from scratch with `--from-scratch`.
fn profile_config(args: &Args, method: Method, dim: usize, system: &TrainDefaults) -> TrainConfig {
    if args.from_scratch {
        TrainConfig::from_scratch(args.profile, method, dim, system)
    } else {
        TrainConfig::profile(args.profile, method, dim, system)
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

/// The run directory: `--out`, or `results/<profile>/train/<system>-<method>` under the
/// working directory.
fn run_dir(args: &Args, system: &str, method: &str) -> PathBuf {
    args.out.clone().unwrap_or_else(|| {
        Path::new("results")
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
    defaults: &TrainDefaults,
    progress: &Reporter,
) -> Result<()> {
    let system = pool.system().to_string();
    let out = run_dir(args, &system, config.method.name());
    // A warm start's ICL goes beside LILAD's run by default; with --out, inside it (the two
    // runs need directories of their own).
    let icl_out = match &args.out {
        Some(out) => out.join("icl"),
        None => run_dir(args, &system, "icl"),
    };
    let run = UserRun {
        config,
        pool,
        profile: args.profile,
        defaults,
        recorded: args.pool.is_some(),
        beta,
        dynamics_from: args.dynamics_from.clone(),
        backend: args.backend,
        out,
        icl_out,
        resume: args.resume,
        stop: None,
    };
    let start = Instant::now();
    let (_, model) = run.train(progress).map_err(|err| err.explained(&HINTS))?;
    eprintln!(
        "trained {} on {system} in {:.1} s: {}",
        config.method.name(),
        start.elapsed().as_secs_f64(),
        model.display()
    );
    Ok(())
}

/// A failed run's hint in `lilad train`'s words.
const HINTS: HintWords = HintWords {
    dynamics_from: "--dynamics-from",
    out: "--out",
    resume: "--resume",
};

/// `train --pool FILE`: the profile's settings fitted to the pool's size, `beta` from
/// `--beta` or the pool's own suggestion.
fn run_on_pool(args: &Args, path: &Path) -> Result<()> {
    let pool = TaskPool::load(path)?;
    let progress = Reporter::new(&args.report);
    let defaults = TrainDefaults::default();
    let Some(method) = MethodId::from(args.method).in_context() else {
        let in_context = fit_to_pool(
            TrainConfig::profile(args.profile, Method::Lilad, pool.dim(), &defaults),
            &pool,
            &progress,
        )?;
        if args.print_config {
            return print_baseline_config(args, &in_context, &progress);
        }
        return run_baseline(args, pool.system(), &pool, &in_context, &progress);
    };
    let config = match &args.config {
        Some(file) => TrainConfig::from_toml_file(file)?,
        None => fit_to_pool(
            profile_config(args, method, pool.dim(), &defaults),
            &pool,
            &progress,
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
    train_and_report(args, &config, &pool, beta, &defaults, &progress)
}

/// The profile's MAML or CVaR configuration for the in-context runs' split.
fn baseline_config(args: &Args, in_context: &TrainConfig, progress: &Reporter) -> BaselineConfig {
    BaselineConfig::for_split(args.method.into(), args.profile, in_context, progress)
        .expect("maml and cvar are trained baselines")
}

/// The baseline configuration `train --method maml|cvar --print-config` prints.
fn print_baseline_config(args: &Args, in_context: &TrainConfig, progress: &Reporter) -> Result<()> {
    let baseline = baseline_config(args, in_context, progress);
    println!("{}", serde_json::to_string_pretty(&baseline)?);
    Ok(())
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
    let method = MethodId::from(args.method);
    let out = run_dir(args, system, method.name());
    let start = Instant::now();
    train_baseline(
        method,
        args.profile,
        pool,
        in_context,
        &out,
        args.backend,
        progress,
    )?;
    eprintln!(
        "trained {} on {system} in {:.1} s: {}",
        method.name(),
        start.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}
