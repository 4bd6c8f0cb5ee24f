//! `lilad systems`: what each system is, and whether its `beta` fits its tasks.

use anyhow::Result;
use lilad_systems::{BUILTIN_SYSTEMS, InitialStateSampler, SystemSpec, spectral_radius_at_origin};
use rayon::prelude::*;

use crate::util::load_system;

/// Arguments of `lilad systems`.
#[derive(clap::Args)]
pub struct Args {
    /// Systems to show (names or .toml paths); all built-in systems if omitted.
    #[arg(long, value_delimiter = ',')]
    system: Vec<String>,
    /// Parameter draws used for the rho^2 and convergence statistics.
    #[arg(long, default_value_t = 200)]
    draws: usize,
    /// Seed of those draws.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

/// What the command reports for one system.
#[derive(serde::Serialize)]
struct Report {
    name: String,
    title: String,
    dim: usize,
    model: String,
    parameters: Vec<(String, f64, f64, bool)>,
    dt: f64,
    scheme: String,
    substeps: usize,
    beta: f64,
    horizon: usize,
    converged_radius: f64,
    initial_states: String,
    rho2_median: f64,
    rho2_p99: f64,
    rho2_max: f64,
    share_rho2_below_beta: f64,
    share_converged: f64,
}

pub fn run(args: Args) -> Result<()> {
    let names: Vec<String> = if args.system.is_empty() {
        BUILTIN_SYSTEMS.iter().map(|s| s.to_string()).collect()
    } else {
        args.system.clone()
    };
    let mut reports = Vec::new();
    for name in &names {
        let spec = load_system(name)?;
        reports.push(report(&spec, args.draws.max(1), args.seed));
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
        return Ok(());
    }
    for r in &reports {
        println!(
            "{} — {} (dimension {}, model `{}`)",
            r.name, r.title, r.dim, r.model
        );
        println!("  parameters ~ N(mean, variance):");
        for (n, m, v, pos) in &r.parameters {
            println!(
                "    {n:<8} mean {m:<8} variance {v:<8}{}",
                if *pos { " (positive)" } else { "" }
            );
        }
        println!(
            "  discretisation: {} with {} sub-steps, dt = {}",
            r.scheme, r.substeps, r.dt
        );
        println!(
            "  beta = {}, horizon = {} steps, converged radius = {}",
            r.beta, r.horizon, r.converged_radius
        );
        println!("  initial states: {}", r.initial_states);
        println!(
            "  rho^2 of D f(0) over {} draws: median {:.4}, p99 {:.4}, max {:.4}; {:.1}% below beta",
            args.draws,
            r.rho2_median,
            r.rho2_p99,
            r.rho2_max,
            100.0 * r.share_rho2_below_beta
        );
        println!(
            "  rollouts from the initial-state box ending within the converged radius: {:.1}%",
            100.0 * r.share_converged
        );
        println!();
    }
    Ok(())
}

/// Initial states per draw used for the convergence statistic.
const STATES_PER_DRAW: usize = 8;

fn report(spec: &SystemSpec, draws: usize, seed: u64) -> Report {
    let tasks = spec.draw_tasks(seed, draws);
    let stats: Vec<(f64, usize)> = tasks
        .par_iter()
        .enumerate()
        .map(|(i, task)| {
            let rho = spectral_radius_at_origin(task);
            let x0s = spec.sample_initial_states(seed, i as u64, STATES_PER_DRAW);
            let d = spec.dim();
            let trajectories = task.rollouts(&x0s, spec.horizon);
            let len = (spec.horizon + 1) * d;
            let converged = trajectories
                .chunks(len)
                .filter(|t| norm(&t[len - d..]) <= spec.converged_radius)
                .count();
            (rho * rho, converged)
        })
        .collect();
    let mut rho2: Vec<f64> = stats.iter().map(|s| s.0).collect();
    rho2.sort_by(f64::total_cmp);
    let quantile =
        |q: f64| rho2[((q * (rho2.len() - 1) as f64).round() as usize).min(rho2.len() - 1)];
    let p = &spec.parameters;
    Report {
        name: spec.name.clone(),
        title: spec.title.clone(),
        dim: spec.dim(),
        model: spec.model.kind_name().to_string(),
        parameters: (0..p.names.len())
            .map(|i| (p.names[i].clone(), p.mean[i], p.variance[i], p.positive[i]))
            .collect(),
        dt: spec.discretisation.dt,
        scheme: format!("{:?}", spec.discretisation.scheme).to_lowercase(),
        substeps: spec.discretisation.substeps,
        beta: spec.beta,
        horizon: spec.horizon,
        converged_radius: spec.converged_radius,
        initial_states: match &spec.initial_states {
            InitialStateSampler::Box { low, high } => {
                format!("uniform in the box {low:?} .. {high:?}")
            }
            InitialStateSampler::Cube { low, high } => {
                format!("uniform in [{low}, {high}]^{}", spec.dim())
            }
            InitialStateSampler::SeirSimplex { max_total } => {
                format!(
                    "S, E, I uniform on the simplex S + E + I <= {max_total}, R~ = -(S + E + I)"
                )
            }
        },
        rho2_median: quantile(0.5),
        rho2_p99: quantile(0.99),
        rho2_max: *rho2.last().unwrap(),
        share_rho2_below_beta: rho2.iter().filter(|&&r| r < spec.beta).count() as f64
            / rho2.len() as f64,
        share_converged: stats.iter().map(|s| s.1).sum::<usize>() as f64
            / (draws * STATES_PER_DRAW) as f64,
    }
}

fn norm(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}
