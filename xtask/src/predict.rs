//! `cargo xtask predict`: adapt a trained model to a user's own pairs and roll it out.
//!
//! A LILAD model rolls out certified, `x_{k+1} = gamma(x_k) G(x_k | C)`, and reports `gamma`
//! and `V` at every step with the rollout's certificate; an ICL model rolls out plainly.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lilad_certify::{CertifyConfig, InContextMethod};
use lilad_dataset::ContextPairs;
use lilad_tensor::BackendKind;
use lilad_trainer::TrainedModel;
use serde::Serialize;

use crate::util::{parse_vector, read_pairs_csv};

/// Output formats.
#[derive(Clone, Copy, clap::ValueEnum)]
enum Format {
    Csv,
    Json,
}

/// Arguments of `cargo xtask predict`.
#[derive(clap::Args)]
pub struct Args {
    /// A trained model directory (the `model/` of a training run).
    #[arg(long)]
    model: PathBuf,
    /// CSV of the test-time context: one pair a row, x then f(x).
    #[arg(long)]
    context: PathBuf,
    /// Initial state, comma separated.
    #[arg(long, allow_hyphen_values = true)]
    x0: String,
    /// Steps to roll out.
    #[arg(long)]
    steps: usize,
    /// Output format on stdout.
    #[arg(long, value_enum, default_value = "csv")]
    format: Format,
    /// Backend: ndarray, flex or wgpu (when built with it).
    #[arg(long, default_value_t = BackendKind::default())]
    backend: BackendKind,
}

#[derive(Serialize)]
struct Prediction {
    method: &'static str,
    context_pairs: usize,
    states: Vec<Vec<f64>>,
    /// `gamma` of each step (LILAD; 1 for ICL).
    gamma: Vec<f64>,
    /// `V` at each state, in the model's (scaled) coordinates (LILAD).
    lyapunov: Option<Vec<f32>>,
    certificate: Option<lilad_certify::Certificate>,
}

pub fn run(args: Args) -> Result<()> {
    let device = args.backend.device();
    let model = TrainedModel::load(&args.model, &device)
        .with_context(|| format!("--model {}", args.model.display()))?;
    let d = model.dim();
    let pairs = read_pairs_csv(&args.context)?;
    anyhow::ensure!(
        pairs.dim == d,
        "{}: pairs of {}-dimensional states, but the model at {} takes {d}-dimensional states ({} columns a row)",
        args.context.display(),
        pairs.dim,
        args.model.display(),
        2 * d
    );
    let x0 = parse_vector("--x0", &args.x0)?;
    anyhow::ensure!(
        x0.len() == d,
        "--x0 has {} values, the model's states have {d}",
        x0.len()
    );
    let max_context = model.dynamics.config().max_context;
    let n = pairs.states.len() / d;
    if n > max_context {
        eprintln!(
            "note: the model conditions on at most {max_context} pairs; using the first {max_context} of {n}"
        );
    }
    let name = model.info.method.name();
    let cx: Vec<f32> = pairs.states.iter().map(|&v| v as f32).collect();
    let cy: Vec<f32> = pairs.next_states.iter().map(|&v| v as f32).collect();
    let method = InContextMethod::new(&model, name, CertifyConfig::default());
    let adapted = method.adapt_in_context(ContextPairs {
        x: &cx,
        y: &cy,
        dim: d,
    })?;
    let rollout = adapted.rollouts(&x0, args.steps)?.remove(0);
    let prediction = Prediction {
        method: name,
        context_pairs: adapted.context_pairs(),
        states: rollout.states.chunks(d).map(<[f64]>::to_vec).collect(),
        gamma: rollout
            .certified
            .as_ref()
            .map_or_else(|| vec![1.0; args.steps], |c| c.gamma.clone()),
        lyapunov: rollout.certified.as_ref().map(|c| c.lyapunov.clone()),
        certificate: rollout.certified.map(|c| c.certificate),
    };
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&prediction)?),
        Format::Csv => {
            let mut writer = csv::Writer::from_writer(std::io::stdout());
            let mut header = vec!["step".to_string()];
            header.extend((0..d).map(|k| format!("x{k}")));
            header.push("gamma".into());
            header.push("lyapunov".into());
            writer.write_record(&header)?;
            for (k, state) in prediction.states.iter().enumerate() {
                let mut row = vec![k.to_string()];
                row.extend(state.iter().map(f64::to_string));
                // gamma of step k maps state k to state k + 1; the last state has none.
                row.push(
                    prediction
                        .gamma
                        .get(k)
                        .map_or(String::new(), f64::to_string),
                );
                row.push(
                    prediction
                        .lyapunov
                        .as_ref()
                        .and_then(|v| v.get(k))
                        .map_or(String::new(), f32::to_string),
                );
                writer.write_record(&row)?;
            }
            writer.flush()?;
        }
    }
    if let Some(certificate) = &prediction.certificate {
        eprintln!(
            "certificate: decrease {} at every step, exponential bound {}; {:.1}% of steps attenuated",
            if certificate.decrease_holds {
                "holds"
            } else {
                "FAILS"
            },
            if certificate.exponential_bound_holds {
                "holds"
            } else {
                "FAILS"
            },
            100.0 * certificate.attenuated_fraction
        );
    }
    Ok(())
}
