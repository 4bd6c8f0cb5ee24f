//! `cargo xtask compare-pytorch`: our training step of `G` against a PyTorch reference of the
//! same step, timed one after the other on this machine.
//!
//! The PyTorch side is `benches/pytorch/train_step.py`: the same model, inputs, loss and Adam
//! settings. It starts from our model's initial weights, written here to a temporary folder, so
//! the step-0 losses of the two implementations should agree to rounding, and so should the
//! losses after the last update (the same gradients and Adam steps). Then our step
//! ([`lilad_benches::TrainStepBench`], the one the `train_step` benchmark times) runs on the
//! flex backend with the batch's gradient from one graph and from 2 and 4 shards. Both use the
//! same number of threads, time each step alone and report the median.
//!
//! Never part of CI: it needs torch and takes minutes.

use std::collections::BTreeMap;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use lilad_benches::{BATCH, SHARDS, STATE_DIM, StepSize, TrainStepBench, named_parameters};
use lilad_tensor::BackendKind;
use serde::{Deserialize, Serialize};

use lilad_cli::write_json_atomically;
use lilad_experiments::manifest::Machine;

use crate::workspace_root;

/// The PyTorch reference, relative to the workspace root.
const SCRIPT: &str = "benches/pytorch/train_step.py";
/// Its requirements, relative to the workspace root.
const REQUIREMENTS: &str = "benches/pytorch/requirements.txt";
/// The script's exit code when it cannot import torch.
const EXIT_NO_TORCH: i32 = 3;
/// Our backend in the comparison.
const BACKEND: BackendKind = BackendKind::Flex;
/// Step-0 losses further apart than this (relative) mean the two models are not the same.
const LOSS_TOLERANCE: f64 = 1e-4;

/// Arguments of `cargo xtask compare-pytorch`.
#[derive(clap::Args)]
pub struct Args {
    /// Timed steps per size and implementation; each is timed alone and the median reported.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Untimed steps before the timed ones (step 0, whose loss is reported, among them).
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Threads of both: torch.set_num_threads and our rayon pool (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Sizes, comma-separated: small (64, 2, 4), context 64; paper (128, 6, 4), context 128.
    #[arg(long, default_value = "small,paper")]
    sizes: String,
    /// Also write the results as JSON to FILE (atomically).
    #[arg(long, value_name = "FILE")]
    pub(crate) json: Option<PathBuf>,
    /// The Python interpreter that has torch.
    #[arg(long, value_name = "PATH", default_value = "python3")]
    pub(crate) python: PathBuf,
    /// PyTorch's attention: math (the same operations as ours) or sdpa (torch's fused
    /// scaled_dot_product_attention).
    #[arg(long, default_value = "math", value_parser = ["math", "sdpa"])]
    attention: String,
    /// Time certified rollouts instead of the training step: ours, PyTorch's plain form and
    /// its form with cached keys and values, at 1, 64, 1024 and 8192 initial states.
    #[arg(long)]
    pub(crate) rollouts: bool,
    /// With --rollouts: steps of each rollout (fewer where a case would pass --budget).
    #[arg(long, default_value_t = 100, requires = "rollouts")]
    pub(crate) rollout_steps: usize,
    /// With --rollouts: about the seconds one case of one implementation may take.
    #[arg(long, default_value_t = 20.0, requires = "rollouts")]
    pub(crate) budget: f64,
    /// Time the training step and the certified rollout against the context length and the
    /// state dimension at the paper's model size, beside PyTorch.
    #[arg(long, conflicts_with = "rollouts")]
    pub(crate) curves: bool,
    /// With --curves: timed training steps, and rollout steps, at each point.
    #[arg(long, default_value_t = 5, requires = "curves")]
    pub(crate) curve_steps: usize,
    /// With --curves: draw a PNG (and SVG) per curve into DIR.
    #[arg(long, value_name = "DIR", requires = "curves")]
    pub(crate) plot: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let sizes = parse_sizes(&args.sizes)?;
    ensure!(args.steps >= 1, "--steps must be at least 1");
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let threads = args.threads.unwrap_or(cores);
    ensure!(threads >= 1, "--threads must be at least 1");
    if args.rollouts {
        return crate::compare_rollouts::run(&args, &sizes, threads);
    }
    if args.curves {
        return crate::cost_curves::run(&args, threads);
    }
    let torch_version = check_torch(&args.python)?;
    eprintln!(
        "PyTorch {torch_version} ({}), then ours",
        args.python.display()
    );

    let python = run_python(&args, &sizes, threads)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot start the thread pool of our step")?;
    let ours: Vec<Vec<OursTiming>> = pool.install(|| {
        sizes
            .iter()
            .map(|&size| time_ours(size, args.steps, args.warmup))
            .collect()
    });

    let report = Report {
        machine: Machine::this(),
        threads,
        steps: args.steps,
        warmup: args.warmup.max(1),
        backend: BACKEND.name().to_owned(),
        torch_version: python.torch_version.clone(),
        attention: python.attention.clone(),
        sizes: compare(&sizes, &python, ours)?,
    };
    print!("{}", render(&report));
    warn_on_loss_mismatch(&report);
    if let Some(path) = &args.json {
        write_json_atomically("--json", path, &report)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// The sizes named in `--sizes`, in the order given.
fn parse_sizes(text: &str) -> Result<Vec<StepSize>> {
    let sizes = text
        .split(',')
        .map(str::trim)
        .filter(|key| !key.is_empty())
        .map(|key| {
            StepSize::by_key(key)
                .with_context(|| format!("--sizes: unknown size `{key}`; choose from small, paper"))
        })
        .collect::<Result<Vec<_>>>()?;
    ensure!(
        !sizes.is_empty(),
        "--sizes: name at least one of small, paper"
    );
    Ok(sizes)
}

/// torch's version, or how to install it when `python` cannot import it.
pub(crate) fn check_torch(python: &Path) -> Result<String> {
    let output = Command::new(python)
        .args([
            "-c",
            "import torch, sys; sys.stdout.write(torch.__version__)",
        ])
        .stdin(Stdio::null())
        .output();
    let output = match output {
        Ok(output) => output,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => bail!(
            "no Python interpreter `{}`: install Python 3, or name one with --python PATH",
            python.display()
        ),
        Err(err) => {
            return Err(err).with_context(|| format!("cannot run `{}`", python.display()));
        }
    };
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let why = stderr.lines().last().unwrap_or("no message").trim();
        bail!("{}", torch_missing(python, why));
    }
    Ok(String::from_utf8_lossy(&output.stdout).trim().to_owned())
}

/// An error unless the PyTorch script `script` exited with 0 (its messages went to stderr).
pub(crate) fn script_succeeded(
    python: &Path,
    script: &str,
    status: std::process::ExitStatus,
) -> Result<()> {
    match status.code() {
        Some(0) => Ok(()),
        Some(EXIT_NO_TORCH) => bail!("{}", torch_missing(python, "see above")),
        _ => bail!("{script} failed ({status}); its messages are above"),
    }
}

/// Why torch is unusable, and the command that installs it.
pub(crate) fn torch_missing(python: &Path, why: &str) -> String {
    format!(
        "`{python}` cannot import torch ({why}); install it with\n  \
         {python} -m pip install -r {REQUIREMENTS}\n(see benches/pytorch/README.md), or name \
         another interpreter with --python PATH",
        python = python.display()
    )
}

/// Runs the PyTorch reference from our initial weights and parses what it prints.
fn run_python(args: &Args, sizes: &[StepSize], threads: usize) -> Result<PythonReport> {
    let weights = temp_dir()?;
    for &size in sizes {
        write_weights(&weights.path().join(format!("{}.json", size.key)), size)?;
    }
    let keys: Vec<&str> = sizes.iter().map(|size| size.key).collect();
    let script = workspace_root().join(SCRIPT);
    let output = Command::new(&args.python)
        .arg(&script)
        .args(["--threads", &threads.to_string()])
        .args(["--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--sizes", &keys.join(",")])
        .args(["--attention", &args.attention])
        .arg("--weights-dir")
        .arg(weights.path())
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("cannot run `{}`", args.python.display()))?;
    script_succeeded(&args.python, SCRIPT, output.status)?;
    let text = String::from_utf8(output.stdout)
        .with_context(|| format!("{SCRIPT} printed output that is not UTF-8"))?;
    parse_python_report(&text)
}

/// Writes the initial weights of our model at `size` for the script's `--weights-dir`.
fn write_weights(path: &Path, size: StepSize) -> Result<()> {
    let bench = TrainStepBench::new(size, BACKEND, 1);
    write_tensors(path, size.key, named_parameters(bench.model()))
}

/// Writes named parameters as the scripts' `load_weights` reads them.
pub(crate) fn write_tensors(
    path: &Path,
    size: &str,
    parameters: Vec<lilad_benches::NamedParameter>,
) -> Result<()> {
    let tensors = parameters
        .into_iter()
        .map(|p| {
            let stored = StoredTensor {
                shape: p.shape,
                values: p.values,
            };
            (p.name, stored)
        })
        .collect();
    let file = WeightsFile {
        layout: "x W + b with W [d_in, d_out]; LayerNorm gamma, beta",
        size,
        tensors,
    };
    let mut out = BufWriter::new(
        fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    serde_json::to_writer(&mut out, &file)?;
    out.flush()
        .with_context(|| format!("cannot write {}", path.display()))
}

/// A folder of its own under the system's temporary directory for the scripts' inputs, removed
/// when dropped.
pub(crate) fn temp_dir() -> Result<tempfile::TempDir> {
    tempfile::Builder::new()
        .prefix("lilad-compare-pytorch-")
        .tempdir()
        .context("cannot create a temporary folder")
}

/// Initial weights for the PyTorch reference.
#[derive(Serialize)]
struct WeightsFile<'a> {
    layout: &'a str,
    size: &'a str,
    tensors: BTreeMap<String, StoredTensor>,
}

/// One tensor of [`WeightsFile`].
#[derive(Serialize)]
struct StoredTensor {
    shape: Vec<usize>,
    values: Vec<f32>,
}

/// What `benches/pytorch/train_step.py` prints.
#[derive(Debug, Deserialize)]
struct PythonReport {
    torch_version: String,
    attention: String,
    sizes: Vec<PythonSize>,
}

/// One size of [`PythonReport`].
#[derive(Debug, Deserialize)]
struct PythonSize {
    size: String,
    d_model: usize,
    n_layer: usize,
    n_head: usize,
    context: usize,
    batch: usize,
    state_dim: usize,
    ms_per_step_median: f64,
    loss_step0: f64,
    loss_last: f64,
}

/// Parses the script's JSON; errors name the missing or malformed field.
fn parse_python_report(text: &str) -> Result<PythonReport> {
    serde_json::from_str(text).with_context(|| {
        format!("the JSON that {SCRIPT} printed does not parse as its report (see its main())")
    })
}

/// The script's entry for `size`, checked to describe the same step as ours.
fn python_size(python: &PythonReport, size: StepSize) -> Result<&PythonSize> {
    let entry = python
        .sizes
        .iter()
        .find(|entry| entry.size == size.key)
        .with_context(|| format!("{SCRIPT}: its report has no size `{}`", size.key))?;
    let fields = [
        ("d_model", entry.d_model, size.d_model),
        ("n_layer", entry.n_layer, size.n_layer),
        ("n_head", entry.n_head, size.n_head),
        ("context", entry.context, size.context),
        ("batch", entry.batch, BATCH),
        ("state_dim", entry.state_dim, STATE_DIM),
    ];
    for (field, theirs, ours) in fields {
        ensure!(
            theirs == ours,
            "{SCRIPT}: size `{}` has {field} = {theirs}, ours {ours}: make its SIZES and \
             constants match benches/src/lib.rs",
            size.key
        );
    }
    for (field, value) in [
        ("ms_per_step_median", entry.ms_per_step_median),
        ("loss_step0", entry.loss_step0),
        ("loss_last", entry.loss_last),
    ] {
        ensure!(
            value.is_finite() && value >= 0.0,
            "{SCRIPT}: size `{}` has {field} = {value}, not a finite non-negative number",
            size.key
        );
    }
    Ok(entry)
}

/// Our step at `size` for every shard count of [`SHARDS`], on the current rayon pool.
fn time_ours(size: StepSize, steps: usize, warmup: usize) -> Vec<OursTiming> {
    SHARDS
        .iter()
        .map(|&shards| {
            let mut bench = TrainStepBench::new(size, BACKEND, shards);
            let loss_step0 = bench.step();
            for _ in 1..warmup {
                bench.step();
            }
            let mut loss_last = loss_step0;
            let times: Vec<f64> = (0..steps)
                .map(|_| {
                    let start = Instant::now();
                    loss_last = bench.step();
                    start.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            let ms = median(times);
            eprintln!("ours {}, {shards} shard(s): {ms:.2} ms/step", size.key);
            OursTiming {
                shards,
                ms_per_step_median: ms,
                loss_step0,
                loss_last,
            }
        })
        .collect()
}

/// The median of `values` (the mean of the middle two for an even count).
pub(crate) fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => values[n / 2],
        _ => (values[n / 2 - 1] + values[n / 2]) / 2.0,
    }
}

/// Our step at one shard count.
#[derive(Debug, Clone, PartialEq, Serialize)]
struct OursTiming {
    shards: usize,
    ms_per_step_median: f64,
    loss_step0: f64,
    /// The loss of the last timed step (before its update).
    loss_last: f64,
}

/// The results of one run, as `--json` writes them.
#[derive(Debug, Serialize)]
struct Report {
    machine: Machine,
    threads: usize,
    steps: usize,
    warmup: usize,
    backend: String,
    torch_version: String,
    attention: String,
    sizes: Vec<SizeComparison>,
}

/// One size: PyTorch's step and ours at each shard count.
#[derive(Debug, Serialize)]
struct SizeComparison {
    size: String,
    d_model: usize,
    n_layer: usize,
    n_head: usize,
    context: usize,
    batch: usize,
    pytorch_ms: f64,
    pytorch_loss_step0: f64,
    pytorch_loss_last: f64,
    ours: Vec<OursRow>,
}

/// Our step at one shard count against PyTorch's.
#[derive(Debug, Serialize)]
struct OursRow {
    shards: usize,
    ms: f64,
    /// Ours / PyTorch: above 1, ours is slower.
    ratio: f64,
    loss_step0: f64,
    loss_last: f64,
}

/// Pairs each size's PyTorch figures with ours.
fn compare(
    sizes: &[StepSize],
    python: &PythonReport,
    ours: Vec<Vec<OursTiming>>,
) -> Result<Vec<SizeComparison>> {
    sizes
        .iter()
        .zip(ours)
        .map(|(&size, timings)| {
            let theirs = python_size(python, size)?;
            Ok(SizeComparison {
                size: size.key.to_owned(),
                d_model: size.d_model,
                n_layer: size.n_layer,
                n_head: size.n_head,
                context: size.context,
                batch: BATCH,
                pytorch_ms: theirs.ms_per_step_median,
                pytorch_loss_step0: theirs.loss_step0,
                pytorch_loss_last: theirs.loss_last,
                ours: timings
                    .into_iter()
                    .map(|t| OursRow {
                        shards: t.shards,
                        ms: t.ms_per_step_median,
                        ratio: t.ms_per_step_median / theirs.ms_per_step_median,
                        loss_step0: t.loss_step0,
                        loss_last: t.loss_last,
                    })
                    .collect(),
            })
        })
        .collect()
}

/// The report as text: the machine, then a Markdown table and the step-0 losses per size.
fn render(report: &Report) -> String {
    let mut out = format!(
        "machine: {}, {} cores; {} threads each; {} timed steps after {} warm-up, PyTorch \
         first, then ours, in one run\n",
        report.machine.summary(),
        report.machine.threads,
        report.threads,
        report.steps,
        report.warmup
    );
    for size in &report.sizes {
        out.push_str(&render_size(report, size));
    }
    out
}

fn render_size(report: &Report, size: &SizeComparison) -> String {
    let mut out = format!(
        "\n{}: (d_model, n_layer, n_head) = ({}, {}, {}), context {} ({} tokens), batch {}\n\n\
         | implementation | ms/step (median) | ours / PyTorch |\n| --- | --- | --- |\n\
         | PyTorch {} ({} attention) | {:.1} | |\n",
        size.size,
        size.d_model,
        size.n_layer,
        size.n_head,
        size.context,
        size.context + 1,
        size.batch,
        report.torch_version,
        report.attention,
        size.pytorch_ms,
    );
    for row in &size.ours {
        let how = match row.shards {
            1 => "one graph".to_owned(),
            n => format!("{n} shards"),
        };
        out.push_str(&format!(
            "| ours, {}, {how} | {:.1} | {:.2} |\n",
            report.backend, row.ms, row.ratio
        ));
    }
    if let Some(one) = size.ours.first() {
        out.push_str(&render_losses(report, size, one));
    }
    out
}

/// Both step-0 losses (the same weights and inputs), and both losses after the last update
/// with the drop since step 0 (the same gradients and Adam steps).
fn render_losses(report: &Report, size: &SizeComparison, ours: &OursRow) -> String {
    let updates = report.warmup + report.steps - 1;
    let (theirs_drop, ours_drop) = (
        size.pytorch_loss_step0 - size.pytorch_loss_last,
        ours.loss_step0 - ours.loss_last,
    );
    format!(
        "\nstep-0 loss (same weights and inputs): PyTorch {:.7}, ours {:.7} (relative \
         difference {:.1e})\nloss after {updates} updates: PyTorch {:.7}, ours {:.7}; its drop \
         since step 0: PyTorch {:.3e}, ours {:.3e} (relative difference {:.1e})\n",
        size.pytorch_loss_step0,
        ours.loss_step0,
        relative_difference(ours.loss_step0, size.pytorch_loss_step0),
        size.pytorch_loss_last,
        ours.loss_last,
        theirs_drop,
        ours_drop,
        relative_difference(ours_drop, theirs_drop),
    )
}

fn relative_difference(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
}

/// Warns when a size's step-0 losses say the two models are not the same.
fn warn_on_loss_mismatch(report: &Report) {
    for size in &report.sizes {
        for row in &size.ours {
            let diff = relative_difference(row.loss_step0, size.pytorch_loss_step0);
            if diff > LOSS_TOLERANCE {
                eprintln!(
                    "warning: {} with {} shard(s): step-0 loss {} against PyTorch's {} \
                     (relative difference {diff:.1e}): the two models differ",
                    size.size, row.shards, row.loss_step0, size.pytorch_loss_step0
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lilad_benches::STEP_SIZES;

    /// A report as the script prints it, for the small size.
    fn python_json(d_model: usize) -> String {
        format!(
            r#"{{"torch_version": "2.15.0", "threads": 2, "steps": 5, "warmup": 3,
                "attention": "math", "weights": "rust",
                "sizes": [{{"size": "small", "d_model": {d_model}, "n_layer": 2, "n_head": 4,
                           "context": 64, "batch": 32, "state_dim": 2,
                           "ms_per_step_median": 40.0, "ms_per_step": [40.0, 41.0, 39.0],
                           "loss_step0": 0.5, "loss_last": 0.4}}]}}"#
        )
    }

    fn small() -> StepSize {
        StepSize::by_key("small").expect("small is a size")
    }

    #[test]
    fn python_report_parses_and_ratios_are_ours_over_pytorch() {
        let python = parse_python_report(&python_json(64)).unwrap();
        assert_eq!(python.torch_version, "2.15.0");
        let ours = vec![vec![
            OursTiming {
                shards: 1,
                ms_per_step_median: 60.0,
                loss_step0: 0.5,
                loss_last: 0.4,
            },
            OursTiming {
                shards: 2,
                ms_per_step_median: 30.0,
                loss_step0: 0.5,
                loss_last: 0.45,
            },
        ]];
        let sizes = compare(&[small()], &python, ours).unwrap();
        assert_eq!(sizes[0].pytorch_ms, 40.0);
        let ratios: Vec<f64> = sizes[0].ours.iter().map(|row| row.ratio).collect();
        assert_eq!(ratios, [1.5, 0.75]);

        let report = Report {
            machine: Machine {
                cpu: "Test CPU".into(),
                threads: 2,
                memory_gib: 24.0,
                os: "linux".into(),
                vector: "AVX2+FMA".into(),
            },
            threads: 2,
            steps: 5,
            warmup: 3,
            backend: "flex".into(),
            torch_version: python.torch_version.clone(),
            attention: python.attention.clone(),
            sizes,
        };
        let text = render(&report);
        assert!(
            text.contains("machine: Test CPU (AVX2+FMA), 2 cores"),
            "{text}"
        );
        assert!(
            text.contains("| ours, flex, one graph | 60.0 | 1.50 |"),
            "{text}"
        );
        assert!(
            text.contains("| ours, flex, 2 shards | 30.0 | 0.75 |"),
            "{text}"
        );
        assert!(text.contains("relative difference 0.0e0"), "{text}");
        assert!(
            text.contains("loss after 7 updates: PyTorch 0.4000000"),
            "{text}"
        );
    }

    #[test]
    fn a_missing_field_is_named() {
        let text = python_json(64).replace(r#""loss_step0": 0.5"#, r#""other": 0.5"#);
        let err = format!("{:#}", parse_python_report(&text).unwrap_err());
        assert!(err.contains("missing field `loss_step0`"), "{err}");
        assert!(err.contains(SCRIPT), "{err}");
    }

    #[test]
    fn a_size_that_is_not_ours_is_refused_with_the_field() {
        let python = parse_python_report(&python_json(32)).unwrap();
        let err = python_size(&python, small()).unwrap_err().to_string();
        assert!(err.contains("d_model = 32, ours 64"), "{err}");
        let paper = STEP_SIZES[1];
        let err = python_size(&python, paper).unwrap_err().to_string();
        assert!(err.contains("no size `paper`"), "{err}");
    }

    #[test]
    fn sizes_parse_and_unknown_ones_are_named() {
        let sizes = parse_sizes("paper, small").unwrap();
        assert_eq!(
            sizes.iter().map(|s| s.key).collect::<Vec<_>>(),
            ["paper", "small"]
        );
        let err = parse_sizes("small,huge").unwrap_err().to_string();
        assert!(err.contains("unknown size `huge`"), "{err}");
        assert!(parse_sizes(" , ").is_err());
    }

    #[test]
    fn a_missing_interpreter_says_how_to_name_one() {
        let err = check_torch(Path::new("/nonexistent/python3")).unwrap_err();
        let err = err.to_string();
        assert!(
            err.contains("no Python interpreter `/nonexistent/python3`"),
            "{err}"
        );
        assert!(err.contains("--python PATH"), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn an_interpreter_without_torch_says_how_to_install_it() {
        // `sh -c "import torch ..."` fails as Python without torch does: not with a panic.
        let err = check_torch(Path::new("sh")).unwrap_err().to_string();
        assert!(err.contains("`sh` cannot import torch"), "{err}");
        assert!(
            err.contains(&format!("sh -m pip install -r {REQUIREMENTS}")),
            "{err}"
        );
    }

    #[test]
    fn cpu_model_and_median() {
        let cpuinfo = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) \
                       Processor\nprocessor\t: 1\nmodel name\t: other\n";
        assert_eq!(
            lilad_experiments::manifest::cpu_model(cpuinfo).as_deref(),
            Some("Intel(R) Xeon(R) Processor")
        );
        assert_eq!(lilad_experiments::manifest::cpu_model("flags: avx"), None);
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
    }

    #[test]
    fn json_is_written_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("compare.json");
        let report = Report {
            machine: Machine {
                cpu: "Test CPU".into(),
                threads: 2,
                memory_gib: 24.0,
                os: "linux".into(),
                vector: "AVX2+FMA".into(),
            },
            threads: 2,
            steps: 1,
            warmup: 1,
            backend: "flex".into(),
            torch_version: "2.15.0".into(),
            attention: "math".into(),
            sizes: Vec::new(),
        };
        write_json_atomically("--json", &path, &report).unwrap();
        let written: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(written["machine"]["threads"], 2);
        let names: Vec<_> = fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "no temporary file is left behind");
        let err = write_json_atomically("--json", &dir.path().join("missing/x.json"), &report)
            .unwrap_err();
        let err = err.to_string();
        assert!(err.contains("--json: cannot write"), "{err}");
        assert!(err.contains("does its folder exist"), "{err}");
    }
}
