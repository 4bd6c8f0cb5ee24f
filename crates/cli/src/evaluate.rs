//! `lilad evaluate`: trained models scored on a recorded pool's held-out trajectories.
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

use std::path::PathBuf;

use anyhow::{Context, Result};
use lilad_certify::{CertifyConfig, GammaMode};
use lilad_experiments::evaluate::{EvaluateOptions, evaluate_pool, markdown, write_report};
use lilad_tensor::BackendKind;

use crate::report::{ReportArgs, Reporter};

/// Arguments of `lilad evaluate`.
#[derive(clap::Args)]
pub struct Args {
    /// A pool with held-out tasks (`lilad pool --holdout K`).
    #[arg(long)]
    pool: PathBuf,
    /// A trained model: an ICL or LILAD `model/` directory (or its run directory), or a MAML
    /// or CVaR run directory. Repeat to compare several.
    #[arg(long, required_unless_present = "stable_linear")]
    model: Vec<PathBuf>,
    /// Also score the stable-linear baseline (fitted on each context, nothing to train).
    #[arg(long)]
    stable_linear: bool,
    /// Context pairs per trajectory (default: as many as the in-context models take, 32
    /// without one).
    #[arg(long)]
    context_pairs: Option<usize>,
    /// LILAD's gamma search: bisection, or largest-root[:K] (a K-point grid, then bisection).
    #[arg(long, default_value = "bisection", value_parser = crate::util::parse_gamma_mode)]
    gamma_mode: GammaMode,
    /// Directory for evaluation.md, evaluation.csv and evaluation.json (written atomically).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Backend: ndarray, flex or wgpu (when built with it).
    #[arg(long, default_value_t = BackendKind::default())]
    backend: BackendKind,
}

pub fn run(args: Args) -> Result<()> {
    let reporter = Reporter::new(&ReportArgs::default());
    let options = EvaluateOptions {
        pool: args.pool.clone(),
        models: args.model,
        stable_linear: args.stable_linear,
        context_pairs: args.context_pairs,
        certify: CertifyConfig {
            mode: args.gamma_mode,
            ..CertifyConfig::default()
        },
        backend: args.backend,
    };
    let report = evaluate_pool(&options, &reporter).map_err(|err| {
        if err.to_string().contains("no held-out task") {
            err.context("--pool: build it with `lilad pool --holdout K`")
        } else {
            err
        }
    })?;
    let markdown = markdown(&report);
    print!("{markdown}");
    if let Some(out) = &args.out {
        write_report(out, &report, &markdown)
            .with_context(|| format!("--out {}", out.display()))?;
        eprintln!(
            "wrote {0}/evaluation.md, evaluation.csv, evaluation.json",
            out.display()
        );
    }
    Ok(())
}
