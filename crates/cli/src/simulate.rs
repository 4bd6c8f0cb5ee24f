//! `lilad simulate`: one ground-truth trajectory on stdout.

use std::io::Write;

use anyhow::{Context, Result};

use crate::util::{load_system, parse_assignments, parse_vector};

/// Output format.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Format {
    /// A header row of state names, then one row per state.
    Csv,
    /// `{"system", "dt", "params", "states"}`.
    Json,
}

/// Arguments of `lilad simulate`.
#[derive(clap::Args)]
pub struct Args {
    /// System: sp, dp, mg, seir, pde, or a path to a system .toml file.
    #[arg(long)]
    system: String,
    /// Parameter overrides `name=value,...`; the others stay at their means.
    #[arg(long, default_value = "")]
    params: String,
    /// Initial state `v1,v2,...` (one value per state coordinate).
    #[arg(long, allow_hyphen_values = true)]
    x0: String,
    /// Number of steps (the output has steps + 1 states).
    #[arg(long)]
    steps: usize,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Csv)]
    format: Format,
}

#[derive(serde::Serialize)]
struct Trajectory<'a> {
    system: &'a str,
    dt: f64,
    params: serde_json::Map<String, serde_json::Value>,
    states: Vec<&'a [f64]>,
}

pub fn run(args: Args) -> Result<()> {
    let spec = load_system(&args.system)?;
    let overrides = parse_assignments("--params", &args.params)?;
    let params = spec.parameters_with(&overrides)?;
    let task = spec.task(&params)?;
    let x0 = parse_vector("--x0", &args.x0)?;
    spec.check_state("--x0", &x0)?;
    let d = spec.dim();
    let states = task.rollout(&x0, args.steps);
    if let Some(k) = states.iter().position(|v| !v.is_finite()) {
        anyhow::bail!(
            "the trajectory left the finite numbers at step {} (state {:?}); reduce the initial state or dt",
            k / d,
            &states[(k / d - 1) * d..(k / d) * d]
        );
    }
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    match args.format {
        Format::Csv => {
            writeln!(out, "{}", spec.state_names.join(","))?;
            for x in states.chunks(d) {
                let row: Vec<String> = x.iter().map(|v| v.to_string()).collect();
                writeln!(out, "{}", row.join(","))?;
            }
        }
        Format::Json => {
            let trajectory = Trajectory {
                system: &spec.name,
                dt: spec.discretisation.dt,
                params: spec
                    .parameters
                    .names
                    .iter()
                    .cloned()
                    .zip(params.iter().map(|&p| p.into()))
                    .collect(),
                states: states.chunks(d).collect(),
            };
            serde_json::to_writer(&mut out, &trajectory)?;
            writeln!(out)?;
        }
    }
    out.flush().context("writing to stdout")?;
    Ok(())
}
