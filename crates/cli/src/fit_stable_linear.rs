//! `lilad fit-stable-linear`: the stable-linear baseline on a user's own pairs.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lilad_baselines::{StableLinearConfig, fit_stable_linear};

use crate::util::read_pairs;

/// Arguments of `lilad fit-stable-linear`.
#[derive(clap::Args)]
pub struct Args {
    /// CSV of state/next-state pairs: one pair a row, x then f(x) (2 d columns); an optional
    /// header row and `#` comments are skipped.
    #[arg(long)]
    pairs: PathBuf,
    /// Stability margin: the fit has spectral norm at most 1 - eta.
    #[arg(long, default_value_t = StableLinearConfig::default().eta)]
    eta: f64,
}

#[derive(serde::Serialize)]
struct Output {
    /// Rows of A.
    matrix: Vec<Vec<f64>>,
    spectral_norm: f64,
    norm_bound: f64,
    objective: f64,
    duality_gap: f64,
    constrained: bool,
    rank: usize,
    iterations: usize,
    converged: bool,
    pairs: usize,
}

pub fn run(args: Args) -> Result<()> {
    let pairs = read_pairs(&args.pairs)?;
    let config = StableLinearConfig {
        eta: args.eta,
        ..Default::default()
    };
    let fit = fit_stable_linear(&pairs.states, &pairs.next_states, pairs.dim, &config)
        .with_context(|| format!("fitting the pairs of {}", args.pairs.display()))?;
    let output = Output {
        matrix: fit.matrix.chunks(fit.dim).map(<[f64]>::to_vec).collect(),
        spectral_norm: fit.spectral_norm,
        norm_bound: fit.norm_bound,
        objective: fit.objective,
        duality_gap: fit.duality_gap,
        constrained: fit.constrained,
        rank: fit.rank,
        iterations: fit.iterations,
        converged: fit.converged,
        pairs: pairs.states.len() / pairs.dim,
    };
    println!("{}", serde_json::to_string_pretty(&output)?);
    anyhow::ensure!(
        fit.converged,
        "the solver stopped at its iteration cap with duality gap {:e}; the matrix above is feasible but not certified optimal",
        fit.duality_gap
    );
    Ok(())
}
