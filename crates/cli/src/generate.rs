//! `lilad generate`: a multi-task pool file.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use lilad_dataset::{PoolConfig, TaskPool};

use crate::util::load_system;

/// Arguments of `lilad generate`.
#[derive(clap::Args)]
pub struct Args {
    /// System: sp, dp, mg, seir, pde, or a path to a system .toml file.
    #[arg(long)]
    system: String,
    /// Number of tasks M (default: the system file's pool.tasks).
    #[arg(long)]
    tasks: Option<usize>,
    /// Pairs per task N (default: the system file's pool.pairs_per_task).
    #[arg(long)]
    pairs: Option<usize>,
    /// Seed (default: the system file's pool.seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Output file; written atomically.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let spec = load_system(&args.system)?;
    let mut config = PoolConfig::from_spec(&spec);
    config.tasks = args.tasks.unwrap_or(config.tasks);
    config.pairs_per_task = args.pairs.unwrap_or(config.pairs_per_task);
    config.seed = args.seed.unwrap_or(config.seed);
    anyhow::ensure!(config.tasks > 0, "--tasks must be at least 1");
    anyhow::ensure!(config.pairs_per_task > 0, "--pairs must be at least 1");
    if let Some(dir) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let bytes = config.data_bytes(spec.dim());
    eprintln!(
        "generating {} tasks x {} pairs of `{}` (d = {}, {:.1} MiB) with seed {}",
        config.tasks,
        config.pairs_per_task,
        spec.name,
        spec.dim(),
        bytes as f64 / (1 << 20) as f64,
        config.seed
    );
    let bar = ProgressBar::new(config.tasks as u64).with_style(
        ProgressStyle::with_template(
            "{spinner} tasks {pos}/{len} {wide_bar} {elapsed_precise} (eta {eta})",
        )
        .expect("valid progress template"),
    );
    let start = Instant::now();
    TaskPool::generate_to_file(&spec, &config, &args.out, || bar.inc(1))?;
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    let pairs = (config.tasks * config.pairs_per_task) as f64;
    eprintln!(
        "wrote {} in {seconds:.2} s ({:.3e} pairs/s)",
        args.out.display(),
        pairs / seconds
    );
    Ok(())
}
