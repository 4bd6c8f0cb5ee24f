//! `lilad pool` and `lilad beta`: a pool from a user's recorded trajectories, and
//! the decrease rate `beta` its data allow.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use lilad_dataset::{BetaSuggestion, TaskPool, TrajectorySet, suggest_beta};

use crate::util::parse_vector;

/// Arguments of `lilad pool`.
#[derive(clap::Args)]
pub struct Args {
    /// Directory of recorded trajectories: DIR/<task>/<trajectory>.csv or .npy, one directory
    /// per task (operating condition), one file per trajectory, one row per sample.
    #[arg(long)]
    from: PathBuf,
    /// Output pool file; written atomically.
    #[arg(long)]
    out: PathBuf,
    /// The equilibrium x*, comma separated, subtracted from every state so that the origin is
    /// the equilibrium (the method requires it).
    #[arg(long, allow_hyphen_values = true)]
    shift: Option<String>,
    /// Tasks held out (kept whole) for `lilad evaluate` [default: a fifth of the tasks, at
    /// least one, leaving two to train on].
    #[arg(long)]
    holdout: Option<usize>,
    /// Seed of the hold-out choice and of the pairs' shuffle.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Pairs per training task (default: as many as the task with the fewest has).
    #[arg(long)]
    pairs_per_task: Option<usize>,
    /// Sampling interval of the rows, recorded in the pool (informational).
    #[arg(long)]
    dt: Option<f64>,
    /// Name of the system in the pool and its models (default: the directory's name).
    #[arg(long)]
    name: Option<String>,
    /// Build the pool even when the trajectories do not settle near the origin.
    #[arg(long)]
    allow_offset: bool,
}

/// `lilad pool`: reads the trajectories, shifts them, checks that they settle at the origin,
/// then builds and saves the pool.
pub fn run(args: Args) -> Result<()> {
    let mut set = TrajectorySet::read_dir(&args.from)?;
    let name = match &args.name {
        Some(name) => name.clone(),
        None => directory_name(&args.from),
    };
    if let Some(text) = &args.shift {
        let shift = parse_vector("--shift", text)?;
        anyhow::ensure!(
            shift.len() == set.dim,
            "--shift has {} values, the states in {} have {}",
            shift.len(),
            args.from.display(),
            set.dim
        );
        set.shift(&shift);
    }
    if let Some(dt) = args.dt {
        anyhow::ensure!(
            dt.is_finite() && dt > 0.0,
            "--dt must be a positive number of time units, got {dt}"
        );
    }
    eprintln!("{}", read_summary(&args, &set));
    check_equilibrium(&args, &set)?;
    let holdout = args.holdout.unwrap_or_else(|| set.default_holdout());
    let pool = set
        .to_pool(&name, holdout, args.seed, args.pairs_per_task, args.dt)
        .with_context(|| {
            let pairs = args
                .pairs_per_task
                .map_or(String::new(), |n| format!(", --pairs-per-task {n}"));
            format!("--holdout {holdout}{pairs}")
        })?;
    if let Some(dir) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    pool.save(&args.out)?;
    eprintln!("{}", written_summary(&args, &name, &pool, &set));
    Ok(())
}

/// `read DIR: <tasks> tasks, ...`: what was read.
fn read_summary(args: &Args, set: &TrajectorySet) -> String {
    format!(
        "read {}: {} tasks, {} trajectories, {} rows, {} pairs, d = {}{}{}",
        args.from.display(),
        set.tasks.len(),
        set.trajectories(),
        set.rows(),
        set.pairs(),
        set.dim,
        if set.state_names.is_empty() {
            String::new()
        } else {
            format!(" ({})", set.state_names.join(", "))
        },
        args.dt
            .map_or(String::new(), |dt| format!(", sampled every {dt}"))
    )
}

/// The method needs the equilibrium at the origin: an error (a warning with
/// `--allow-offset`) when the trajectories settle elsewhere, with the `--shift` that would
/// move them.
fn check_equilibrium(args: &Args, set: &TrajectorySet) -> Result<()> {
    let check = set.equilibrium_check();
    if check.settles_near_origin() {
        return Ok(());
    }
    let message = format!(
        "{}: {}: pass it with --shift (the last rows' mean, in the files' coordinates, is \
         --shift {}), or --allow-offset to build the pool anyway",
        args.from.display(),
        check.finding(),
        check.settling_point(&set.shift, ",")
    );
    if args.allow_offset {
        eprintln!("warning: {message}");
        Ok(())
    } else {
        anyhow::bail!(message)
    }
}

/// `wrote FILE: ...`: the pool's sizes and its held-out tasks.
fn written_summary(args: &Args, name: &str, pool: &TaskPool, set: &TrajectorySet) -> String {
    let held_out: Vec<&str> = pool.held_out().iter().map(|t| t.name.as_str()).collect();
    format!(
        "wrote {}: `{name}`, {} training tasks x {} pairs (of {} pairs read){}",
        args.out.display(),
        pool.tasks(),
        pool.pairs_per_task(),
        set.pairs(),
        if held_out.is_empty() {
            String::new()
        } else {
            format!(
                "; held out for evaluation: {} ({} trajectories)",
                held_out.join(", "),
                pool.held_out()
                    .iter()
                    .map(|t| t.trajectories.len())
                    .sum::<usize>()
            )
        }
    )
}

/// The last component of `path` (`.` and `..` resolved), the pool's default name.
fn directory_name(path: &Path) -> String {
    let resolved = path.canonicalize().unwrap_or_else(|_| path.to_owned());
    resolved
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .filter(|n| !n.is_empty())
        .unwrap_or_else(|| "recorded".into())
}

/// Arguments of `lilad beta`.
#[derive(clap::Args)]
pub struct BetaArgs {
    /// A pool file (from `lilad pool` or `lilad generate`).
    #[arg(long)]
    pool: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run_beta(args: BetaArgs) -> Result<()> {
    let pool = TaskPool::load(&args.pool)?;
    let suggestion = suggest_beta(&pool);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&suggestion)?);
    } else {
        print!("{}", beta_table(&suggestion));
    }
    match suggestion.beta {
        Some(beta) => {
            eprintln!("suggested beta = {beta}: {}", suggestion.reason);
            Ok(())
        }
        None => anyhow::bail!(
            "{}: no beta suggested: {}",
            args.pool.display(),
            suggestion.reason
        ),
    }
}

/// The suggestion for a pool `train` was given without `--beta`, with the sentence it records.
pub fn suggested_beta(pool: &TaskPool, path: &Path) -> Result<(f64, String)> {
    let suggestion = suggest_beta(pool);
    match suggestion.beta {
        Some(beta) => Ok((
            beta,
            format!(
                "suggested by `lilad beta --pool {}`: {}",
                path.display(),
                suggestion.reason
            ),
        )),
        None => anyhow::bail!(
            "{}: no beta can be suggested for LILAD ({}); pass --beta if you know one",
            path.display(),
            suggestion.reason
        ),
    }
}

/// The per-task figures as a Markdown table.
fn beta_table(suggestion: &BetaSuggestion) -> String {
    let mut out = String::from(
        "| task | pairs fitted | fit radius | rho(A)^2 | shrinking share |\n|---|---|---|---|---|\n",
    );
    for task in &suggestion.tasks {
        out.push_str(&format!(
            "| {} | {} | {:.3} | {:.4} | {:.1}% |\n",
            task.task,
            task.pairs_fitted,
            task.fit_radius,
            task.rho_squared,
            100.0 * task.shrinking_share
        ));
    }
    out
}
