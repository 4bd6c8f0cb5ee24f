//! `lilad predict`: adapt a trained model to a user's own pairs and roll it out.
//!
//! A LILAD model rolls out certified, `x_{k+1} = gamma(x_k) G(x_k | C)`, and reports `gamma`
//! and `V` at every step with the rollout's certificate; an ICL model rolls out plainly.
//!
//! A model trained on a recorded pool made with `--shift x*` works in `x - x*`: the context,
//! `--x0` and the states written are in the recorded coordinates `x`, and `V` and the
//! certificate are about `x - x*`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lilad_certify::{CertifyConfig, GammaMode, InContextMethod};
use lilad_dataset::ContextPairs;
use lilad_lyapunov::TrainedModel;
use lilad_tensor::BackendKind;
use serde::Serialize;

use crate::util::{parse_vector, read_pairs};

/// Output formats.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Format {
    /// One row a state: step, the state, gamma, V.
    Csv,
    /// States, gamma, V and the certificate.
    Json,
    /// A float64 `[steps + 1, d + 2]` array: the state, gamma, V (NaN where there is none);
    /// needs --out.
    Npy,
}

/// Arguments of `lilad predict`.
#[derive(clap::Args)]
pub struct Args {
    /// A trained model directory (the `model/` of a training run).
    #[arg(long)]
    model: PathBuf,
    /// The test-time context: one pair a row, x then f(x), as CSV or as a `.npy` array
    /// `[n, 2 d]` (float32 or float64).
    #[arg(long)]
    context: PathBuf,
    /// Initial state, comma separated.
    #[arg(long, allow_hyphen_values = true, required_unless_present = "x0_file")]
    x0: Option<String>,
    /// Initial states, one a row, as CSV or a `.npy` array `[states, d]`: every one checked
    /// before any work, then read a chunk at a time and rolled out under the context, written
    /// to --out as a float64 `.npy` `[states, steps + 1, d]` (renamed into place last, after
    /// --gamma-out and --lyapunov-out), the certificates and divergences summarised in JSON on
    /// stdout.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["x0", "format"])]
    x0_file: Option<PathBuf>,
    /// With --x0-file: also write `gamma` of each step, float64 `[states, steps]` (LILAD).
    #[arg(long, value_name = "FILE.npy", requires = "x0_file")]
    gamma_out: Option<PathBuf>,
    /// With --x0-file: also write `V` at each state, float64 `[states, steps + 1]`, in the
    /// model's coordinates (LILAD).
    #[arg(long, value_name = "FILE.npy", requires = "x0_file")]
    lyapunov_out: Option<PathBuf>,
    /// With --x0-file: states rolled out and written at a time (memory holds one chunk); fewer
    /// for a horizon too long for --chunk-memory.
    #[arg(long, default_value_t = 8192, requires = "x0_file", value_parser = clap::value_parser!(u64).range(1..))]
    chunk: u64,
    /// With --x0-file: MiB a chunk's rollouts may hold (about 40 bytes a value of the states,
    /// per step): --chunk is cut to fit, down to one state. The arrays do not depend on it.
    #[arg(long, value_name = "MIB", default_value_t = crate::batch::CHUNK_MEMORY, requires = "x0_file", value_parser = clap::value_parser!(u64).range(1..))]
    chunk_memory: u64,
    /// Steps to roll out.
    #[arg(long)]
    steps: usize,
    /// Output format (default: npy for an --out ending in .npy, csv otherwise).
    #[arg(long, value_enum)]
    format: Option<Format>,
    /// Write the prediction to this file (atomically) instead of stdout.
    #[arg(long)]
    out: Option<PathBuf>,
    /// LILAD's gamma search: bisection, or largest-root[:K] (a K-point grid, then bisection).
    #[arg(long, default_value = "bisection", value_parser = crate::util::parse_gamma_mode)]
    gamma_mode: GammaMode,
    /// The precision the certificates rest on: f32 (`V` as the model runs), or f64 (`V`
    /// re-evaluated in double precision on the CPU at every state; the f32 verdict is kept
    /// beside it).
    #[arg(long, default_value = "f32", value_parser = crate::util::parse_precision)]
    recheck: lilad_certify::Precision,
    /// Re-evaluate `V` at every state for the f32 certificate instead of checking the values
    /// the steps computed there (the same bits: this checks the bookkeeping, at the cost of
    /// one more query of `V` a state).
    #[arg(long)]
    reevaluate: bool,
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
    /// `V` at each state in `f64`, with `--recheck f64` (the certificate rests on it).
    #[serde(skip_serializing_if = "Option::is_none")]
    lyapunov_f64: Option<Vec<f64>>,
    /// The certificate on the `f32` values, beside one on `f64` values.
    #[serde(skip_serializing_if = "Option::is_none")]
    f32_certificate: Option<lilad_certify::Certificate>,
    /// The equilibrium `x*` the model's pool subtracted: `states` are in the recorded
    /// coordinates, `lyapunov` and the certificate about `x - x*`.
    #[serde(skip_serializing_if = "Option::is_none")]
    shift: Option<Vec<f64>>,
}

/// `lilad predict`: loads the model, adapts it to the context pairs, rolls it out from
/// `--x0` (or every state of `--x0-file`) and writes the prediction.
pub fn run(args: Args) -> Result<()> {
    let device = args.backend.device();
    let model = TrainedModel::load(&args.model, &device)
        .with_context(|| format!("--model {}", args.model.display()))?;
    if let Some(unchecked) = model.unchecked() {
        eprintln!("warning: {}: {unchecked}", args.model.display());
    }
    let d = model.dim();
    let pairs = read_pairs(&args.context)?;
    anyhow::ensure!(
        pairs.dim == d,
        "{}: pairs of {}-dimensional states, but the model at {} takes {d}-dimensional states ({} columns a row)",
        args.context.display(),
        pairs.dim,
        args.model.display(),
        2 * d
    );
    // Everything a user can get wrong is checked before the context is encoded.
    let input = read_input(&args, &model)?;
    let max_context = model.dynamics.config().max_context;
    let n = pairs.states.len() / d;
    if n > max_context {
        eprintln!(
            "note: the model conditions on at most {max_context} pairs; using the first {max_context} of {n}"
        );
    }
    let name = model.info.method.name();
    note_shift(&model);
    let to_f32 = |values: &[f64]| -> Vec<f32> { values.iter().map(|&v| v as f32).collect() };
    let (cx, cy) = (to_f32(&pairs.states), to_f32(&pairs.next_states));
    let certify = CertifyConfig {
        mode: args.gamma_mode,
        recheck: args.recheck,
        reevaluate: args.reevaluate,
        ..CertifyConfig::default()
    };
    let method = InContextMethod::new(&model, name, certify).in_recorded_coordinates();
    let adapted = method.adapt_in_context(ContextPairs {
        x: &cx,
        y: &cy,
        dim: d,
    })?;
    match input {
        Input::Batch(batch) => run_batch(&args, &model, &adapted, *batch),
        Input::Single(x0) => run_single(&args, &model, &adapted, &x0),
    }
}

/// The initial states `predict` rolls out.
enum Input<'a> {
    /// `--x0`.
    Single(Vec<f64>),
    /// `--x0-file`, checked.
    Batch(Box<crate::batch::Batch<'a>>),
}

/// `--x0` or `--x0-file`, checked against the model (its dimension, its `f32` range) with
/// `--steps` and, for a batch, the outputs.
fn read_input<'a>(args: &'a Args, model: &'a TrainedModel) -> Result<Input<'a>> {
    let d = model.dim();
    let range = crate::batch::ModelRange::of(model);
    match (&args.x0, &args.x0_file) {
        (_, Some(path)) => Ok(Input::Batch(Box::new(prepare_batch(
            args, model, path, range,
        )?))),
        (Some(text), None) => {
            let x0 = parse_vector("--x0", text)?;
            anyhow::ensure!(
                x0.len() == d,
                "--x0 has {} values, the model's states have {d}",
                x0.len()
            );
            crate::batch::check_x0(&range, &x0)?;
            crate::batch::check_steps(args.steps, d)?;
            Ok(Input::Single(x0))
        }
        (None, None) => anyhow::bail!("give the initial state with --x0 or --x0-file"),
    }
}

/// `--x0-file`'s batch, every input and output checked.
fn prepare_batch<'a>(
    args: &'a Args,
    model: &TrainedModel,
    path: &std::path::Path,
    range: crate::batch::ModelRange<'a>,
) -> Result<crate::batch::Batch<'a>> {
    let out = args.out.as_deref().context(
        "--x0-file writes a float64 .npy array [states, steps + 1, d]: give it with --out FILE.npy",
    )?;
    let output = crate::batch::BatchOutput {
        out,
        gamma: args.gamma_out.as_deref(),
        lyapunov: args.lyapunov_out.as_deref(),
        chunk: usize::try_from(args.chunk).unwrap_or(usize::MAX),
        chunk_memory: args.chunk_memory,
    };
    let certified = model.lyapunov.is_some();
    crate::batch::Batch::prepare(path, model.dim(), args.steps, range, output, certified)
}

/// `predict --x0`: one rollout, written in `--format`, its certificate's line on stderr.
fn run_single(
    args: &Args,
    model: &TrainedModel,
    adapted: &lilad_certify::AdaptedInContext<'_>,
    x0: &[f64],
) -> Result<()> {
    let d = model.dim();
    let rollout = adapted.rollouts(x0, args.steps)?.remove(0);
    let prediction = Prediction {
        method: model.info.method.name(),
        context_pairs: adapted.context_pairs(),
        states: rollout.states.chunks(d).map(<[f64]>::to_vec).collect(),
        gamma: rollout
            .certified
            .as_ref()
            .map_or_else(|| vec![1.0; args.steps], |c| c.gamma.clone()),
        lyapunov: rollout.certified.as_ref().map(|c| c.lyapunov.clone()),
        lyapunov_f64: rollout
            .certified
            .as_ref()
            .and_then(|c| c.lyapunov_f64.clone()),
        f32_certificate: rollout
            .certified
            .as_ref()
            .and_then(|c| c.f32_certificate.clone()),
        certificate: rollout.certified.map(|c| c.certificate),
        shift: model.info.shift.clone(),
    };
    write_prediction(args, &prediction, d)?;
    if let Some(certificate) = &prediction.certificate {
        eprintln!("{}", certificate_line(certificate));
    }
    if let Some(f32_certificate) = &prediction.f32_certificate {
        eprintln!("re-checked from {}", certificate_line(f32_certificate));
    }
    Ok(())
}

/// The JSON of `predict --x0-file`.
#[derive(Serialize)]
struct BatchPrediction<'a> {
    method: &'static str,
    context_pairs: usize,
    states: usize,
    steps: usize,
    dim: usize,
    out: &'a std::path::Path,
    #[serde(skip_serializing_if = "Option::is_none")]
    gamma_out: Option<&'a std::path::Path>,
    #[serde(skip_serializing_if = "Option::is_none")]
    lyapunov_out: Option<&'a std::path::Path>,
    /// The certificates of the rollouts (LILAD).
    certificates: Option<crate::batch::CertificateSummary>,
    /// The rollouts that diverged, as the evaluation counts them.
    divergence: crate::batch::DivergenceSummary,
    #[serde(skip_serializing_if = "Option::is_none")]
    shift: Option<Vec<f64>>,
}

/// `predict --x0-file`: every initial state rolled out, the arrays written, the JSON summary
/// on stdout, the certificates' and the divergences' lines on stderr.
fn run_batch(
    args: &Args,
    model: &TrainedModel,
    adapted: &lilad_certify::AdaptedInContext<'_>,
    batch: crate::batch::Batch<'_>,
) -> Result<()> {
    let states = batch.states();
    let summaries = batch.roll_out(adapted)?;
    if let Some(summary) = &summaries.certificates {
        eprintln!(
            "certificates: {} of {} rollouts hold; {:.1}% of steps attenuated on average",
            summary.held,
            summary.held + summary.failed,
            100.0 * summary.mean_attenuated_fraction
        );
    }
    eprintln!("{}", summaries.divergence.line());
    let prediction = BatchPrediction {
        method: model.info.method.name(),
        context_pairs: adapted.context_pairs(),
        states,
        steps: args.steps,
        dim: model.dim(),
        out: args.out.as_deref().expect("a batch has --out"),
        gamma_out: args.gamma_out.as_deref(),
        lyapunov_out: args.lyapunov_out.as_deref(),
        certificates: summaries.certificates,
        divergence: summaries.divergence,
        shift: model.info.shift.clone(),
    };
    println!("{}", serde_json::to_string_pretty(&prediction)?);
    Ok(())
}

/// A note on stderr of what a model trained on a shifted pool means for the inputs and outputs:
/// the library moves them between the recorded coordinates and the model's `x - x*`.
fn note_shift(model: &TrainedModel) {
    if let Some(shift) = &model.info.shift {
        eprintln!(
            "note: the model works in x - x*, x* = ({}) (its pool's --shift): the context, --x0 \
             and the states written are in the recorded coordinates, V and the certificate about \
             x - x*",
            crate::util::join_values(shift)
        );
    }
}

/// Writes the prediction in `--format` (by default from `--out`'s extension: `.npy`, else
/// CSV) to `--out` or stdout.
fn write_prediction(args: &Args, prediction: &Prediction, d: usize) -> Result<()> {
    let format = args.format.unwrap_or_else(|| match &args.out {
        Some(path)
            if path
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("npy")) =>
        {
            Format::Npy
        }
        _ => Format::Csv,
    });
    match (format, &args.out) {
        (Format::Npy, Some(path)) => {
            lilad_dataset::recorded::write_npy_matrix(path, d + 2, &npy_rows(prediction))?;
        }
        (Format::Npy, None) => {
            anyhow::bail!("--format npy writes a binary file: give it with --out FILE.npy")
        }
        (Format::Json, out) => {
            emit(
                out.as_deref(),
                serde_json::to_string_pretty(prediction)?.as_bytes(),
            )?;
        }
        (Format::Csv, out) => emit(out.as_deref(), &csv_rows(prediction, d)?)?,
    }
    Ok(())
}

/// `certificate (V in f32, band 3.8e-6): decrease holds at every step, ...`: the rollout's
/// certificate in one line, with the first violation where there is one.
fn certificate_line(certificate: &lilad_certify::Certificate) -> String {
    let verdict = |holds: bool| if holds { "holds" } else { "FAILS" };
    let mut line = format!(
        "certificate (V in {}, band {:.2e}): decrease {} at every step, exponential bound {}; \
         {:.1}% of steps attenuated",
        certificate.precision.name(),
        certificate.band,
        verdict(certificate.decrease_holds),
        verdict(certificate.exponential_bound_holds),
        100.0 * certificate.attenuated_fraction
    );
    if let Some(violation) = &certificate.violation {
        line.push_str(&format!("; {violation}"));
    }
    line
}

/// The prediction on stdout, or atomically into `out`.
fn emit(out: Option<&std::path::Path>, bytes: &[u8]) -> Result<()> {
    match out {
        Some(path) => lilad_dataset::atomic::write_atomic(path, bytes)
            .with_context(|| format!("writing {}", path.display())),
        None => {
            use std::io::Write;
            let mut stdout = std::io::stdout().lock();
            stdout.write_all(bytes)?;
            if !bytes.ends_with(b"\n") {
                stdout.write_all(b"\n")?;
            }
            Ok(())
        }
    }
}

/// `gamma` of step `k` maps state `k` to state `k + 1`: the last state has none.
fn gamma_at(prediction: &Prediction, k: usize) -> Option<f64> {
    prediction.gamma.get(k).copied()
}

fn lyapunov_at(prediction: &Prediction, k: usize) -> Option<f32> {
    prediction.lyapunov.as_ref().and_then(|v| v.get(k)).copied()
}

/// CSV: `step, x0..x{d-1}, gamma, lyapunov`, one row a state.
fn csv_rows(prediction: &Prediction, d: usize) -> Result<Vec<u8>> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    let mut header = vec!["step".to_string()];
    header.extend((0..d).map(|k| format!("x{k}")));
    header.push("gamma".into());
    header.push("lyapunov".into());
    writer.write_record(&header)?;
    for (k, state) in prediction.states.iter().enumerate() {
        let mut row = vec![k.to_string()];
        row.extend(state.iter().map(f64::to_string));
        row.push(gamma_at(prediction, k).map_or(String::new(), |g| g.to_string()));
        row.push(lyapunov_at(prediction, k).map_or(String::new(), |v| v.to_string()));
        writer.write_record(&row)?;
    }
    writer.into_inner().context("writing the CSV rows")
}

/// `[steps + 1, d + 2]` row-major: the state, gamma, V, NaN where there is none.
fn npy_rows(prediction: &Prediction) -> Vec<f64> {
    let mut values = Vec::new();
    for (k, state) in prediction.states.iter().enumerate() {
        values.extend_from_slice(state);
        values.push(gamma_at(prediction, k).unwrap_or(f64::NAN));
        values.push(lyapunov_at(prediction, k).map_or(f64::NAN, f64::from));
    }
    values
}
