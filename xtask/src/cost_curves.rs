//! `cargo xtask compare-pytorch --curves`: how the training step and the certified rollout cost
//! grow with the context and the state dimension, ours and PyTorch's in the same run.
//!
//! At the paper's model size `(128, 6, 4)`, one axis at a time:
//! - context length 16, 32, 64, 128 and 256 pairs, 2-dimensional states;
//! - state dimension 2, 8, 32 and 100, context 128.
//!
//! At each point: the training step of `G` (`TrainStepBench`, batch 32, the median of
//! `--curve-steps` steps after 2 warm-up ones; ours the best of 1, 2 and 4 shards) against
//! `train_step.py` from the same initial weights; and the certified rollout of 1024 of the
//! `gamma` benchmark's states for `--curve-steps` steps against `rollout.py`'s cached form,
//! checked step by step as `--rollouts` checks it. `--plot DIR` draws a PNG (and SVG) per
//! curve.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use lilad_benches::{GammaBench, SHARDS, StepSize, TrainStepBench, named_parameters};
use lilad_experiments::figures::{LineFigure, LinePanel, line_panels};
use lilad_experiments::manifest::Machine;
use lilad_tensor::BackendKind;
use serde::{Deserialize, Serialize};

use crate::compare_pytorch::{Args, median, script_succeeded, write_tensors};
use crate::compare_rollouts::{check_agreement, run_python, start, time_ours, write_setup};
use crate::workspace_root;
use lilad_cli::write_json_atomically;

/// The training-step reference, relative to the workspace root.
const TRAIN_SCRIPT: &str = "benches/pytorch/train_step.py";
/// The contexts of the first axis.
const CONTEXTS: [usize; 5] = [16, 32, 64, 128, 256];
/// The state dimensions of the second axis.
const DIMS: [usize; 4] = [2, 8, 32, 100];
/// Initial states of each rollout point.
const ROLLOUT_STATES: usize = 1024;

/// One point of the curves: the model at the paper's size with this context and state
/// dimension.
#[derive(Debug, Clone, Copy, Serialize)]
struct Point {
    axis: &'static str,
    context: usize,
    state_dim: usize,
}

impl Point {
    fn key(&self) -> String {
        format!("ctx{}-dim{}", self.context, self.state_dim)
    }

    fn size(&self) -> StepSize {
        StepSize::by_key("paper")
            .expect("the paper's size is one of ours")
            .with_context(self.context)
    }
}

/// Every point, the context axis first.
fn points() -> Vec<Point> {
    let contexts = CONTEXTS.map(|context| Point {
        axis: "context",
        context,
        state_dim: 2,
    });
    let dims = DIMS.map(|state_dim| Point {
        axis: "state_dim",
        context: 128,
        state_dim,
    });
    contexts.into_iter().chain(dims).collect()
}

#[derive(Debug, Serialize)]
struct PointReport {
    #[serde(flatten)]
    point: Point,
    /// Milliseconds a training step: PyTorch's, ours (best shard count) and that count.
    pytorch_step_ms: f64,
    ours_step_ms: f64,
    ours_shards: usize,
    /// Certified state-steps per second: ours and PyTorch's cached form.
    ours_rollout_rate: f64,
    cached_rollout_rate: f64,
    rollout_steps: usize,
}

#[derive(Debug, Serialize)]
struct Report {
    machine: Machine,
    threads: usize,
    torch_version: String,
    points: Vec<PointReport>,
}

#[derive(Serialize)]
struct CustomSize {
    d_model: usize,
    n_layer: usize,
    n_head: usize,
    context: usize,
    state_dim: usize,
}

#[derive(Deserialize)]
struct TrainReport {
    sizes: Vec<TrainSize>,
}

#[derive(Deserialize)]
struct TrainSize {
    size: String,
    ms_per_step_median: f64,
}

/// `compare-pytorch --curves`.
pub fn run(args: &Args, threads: usize) -> Result<()> {
    ensure!(args.curve_steps >= 1, "--curve-steps must be at least 1");
    let (pool, dir) = start(args, threads)?;
    let points = points();
    let mut ours = Vec::new();
    for point in &points {
        let key = point.key();
        let (ms, shards) = pool.install(|| time_training(point, args.curve_steps));
        eprintln!("ours {key}: {ms:.1} ms a training step ({shards} shards)");
        let bench = GammaBench::with_state_dim(point.size(), point.state_dim, BackendKind::Flex);
        let cases = pool.install(|| {
            time_ours(
                &bench,
                &key,
                &[ROLLOUT_STATES],
                f64::INFINITY,
                args.curve_steps,
            )
        })?;
        write_setup(dir.path(), &key, &bench, &cases)?;
        write_training_weights(dir.path(), point)?;
        ours.push((ms, shards, bench, cases));
    }
    let keys: Vec<String> = points.iter().map(Point::key).collect();
    let keys: Vec<&str> = keys.iter().map(String::as_str).collect();
    let training = run_training(args, dir.path(), &points, threads)?;
    let rollouts = run_python(args, dir.path(), &keys, threads, "cached")?;
    let mut reports = Vec::new();
    for (((point, (ms, shards, bench, cases)), theirs), rollout) in points
        .iter()
        .zip(ours)
        .zip(&training.sizes)
        .zip(&rollouts.sizes)
    {
        ensure!(
            theirs.size == point.key() && rollout.size == point.key(),
            "points out of order"
        );
        let (case, mine) = &cases[0];
        let cached = &rollout.cases[0].forms["cached"];
        let model = bench.certified()?;
        let context = bench.encode(&model)?;
        pool.install(|| check_agreement(&model, &context, &cached.trajectories, cached.steps))
            .with_context(|| {
                format!("{}: the cached PyTorch rollouts are not ours", point.key())
            })?;
        reports.push(PointReport {
            point: *point,
            pytorch_step_ms: theirs.ms_per_step_median,
            ours_step_ms: ms,
            ours_shards: shards,
            ours_rollout_rate: (case.states * mine.steps) as f64 / mine.seconds,
            cached_rollout_rate: (cached.states_run * cached.steps) as f64 / cached.seconds,
            rollout_steps: mine.steps,
        });
    }
    let report = Report {
        machine: Machine::this(),
        threads,
        torch_version: rollouts.torch_version,
        points: reports,
    };
    print!("{}", render(&report));
    if let Some(path) = &args.json {
        write_json_atomically("--json", path, &report)?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(dir) = &args.plot {
        for path in plot(dir, &report)? {
            eprintln!("wrote {}", path.display());
        }
    }
    Ok(())
}

/// Our training step at `point`: the median milliseconds of the best shard count, and it.
fn time_training(point: &Point, steps: usize) -> (f64, usize) {
    SHARDS
        .iter()
        .map(|&shards| {
            let mut bench = TrainStepBench::with_state_dim(
                point.size(),
                point.state_dim,
                BackendKind::Flex,
                shards,
            );
            for _ in 0..2 {
                bench.step();
            }
            let times = (0..steps)
                .map(|_| {
                    let start = Instant::now();
                    bench.step();
                    start.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            (median(times), shards)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .expect("at least one shard count")
}

/// Our initial weights of the training step at `point`, `<key>.json`.
fn write_training_weights(dir: &Path, point: &Point) -> Result<()> {
    let bench = TrainStepBench::with_state_dim(point.size(), point.state_dim, BackendKind::Flex, 1);
    let key = point.key();
    write_tensors(
        &dir.join(format!("{key}.json")),
        &key,
        named_parameters(bench.model()),
    )
}

/// `train_step.py` at every point, from our weights.
fn run_training(args: &Args, dir: &Path, points: &[Point], threads: usize) -> Result<TrainReport> {
    let sizes: std::collections::BTreeMap<String, CustomSize> = points
        .iter()
        .map(|p| {
            let size = p.size();
            let custom = CustomSize {
                d_model: size.d_model,
                n_layer: size.n_layer,
                n_head: size.n_head,
                context: p.context,
                state_dim: p.state_dim,
            };
            (p.key(), custom)
        })
        .collect();
    let custom = dir.join("sizes.json");
    std::fs::write(&custom, serde_json::to_vec(&sizes)?)
        .with_context(|| format!("cannot write {}", custom.display()))?;
    let keys: Vec<String> = points.iter().map(Point::key).collect();
    let output = Command::new(&args.python)
        .arg(workspace_root().join(TRAIN_SCRIPT))
        .args(["--threads", &threads.to_string()])
        .args(["--steps", &args.curve_steps.to_string()])
        .args(["--warmup", "2"])
        .args(["--sizes", &keys.join(",")])
        .arg("--custom-sizes")
        .arg(&custom)
        .arg("--weights-dir")
        .arg(dir)
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("cannot run `{}`", args.python.display()))?;
    script_succeeded(&args.python, TRAIN_SCRIPT, output.status)?;
    serde_json::from_slice(&output.stdout)
        .with_context(|| format!("{TRAIN_SCRIPT} printed JSON this version does not read"))
}

/// The two tables, one row per point.
fn render(report: &Report) -> String {
    let mut out = format!(
        "Cost against context and state dimension, (128, 6, 4), {} threads, torch {}; {}\n\n\
         | axis | context | state dim | PyTorch step | ours step (shards) | ours / PyTorch | \
         ours rollout | cached rollout | ours / cached |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        report.threads,
        report.torch_version,
        report.machine.summary()
    );
    for p in &report.points {
        out += &format!(
            "| {} | {} | {} | {:.1} ms | {:.1} ms ({}) | {:.2} | {:.0} /s | {:.0} /s | {:.2}x |\n",
            p.point.axis,
            p.point.context,
            p.point.state_dim,
            p.pytorch_step_ms,
            p.ours_step_ms,
            p.ours_shards,
            p.ours_step_ms / p.pytorch_step_ms,
            p.ours_rollout_rate,
            p.cached_rollout_rate,
            p.ours_rollout_rate / p.cached_rollout_rate,
        );
    }
    out
}

/// A PNG and an SVG per curve in `dir`: the training step and the rollout, against the
/// context and against the state dimension.
fn plot(dir: &Path, report: &Report) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("--plot: cannot create {}", dir.display()))?;
    let mut written = Vec::new();
    for (axis, label) in [
        ("context", "context pairs"),
        ("state_dim", "state dimension"),
    ] {
        let points: Vec<&PointReport> = report
            .points
            .iter()
            .filter(|p| p.point.axis == axis)
            .collect();
        let ticks: Vec<String> = points
            .iter()
            .map(|p| {
                if axis == "context" {
                    p.point.context
                } else {
                    p.point.state_dim
                }
                .to_string()
            })
            .collect();
        let curves = [
            (
                "training-step",
                "ms a training step (batch 32)",
                ["ours (best shards)", "PyTorch"],
                [
                    points.iter().map(|p| p.ours_step_ms).collect::<Vec<_>>(),
                    points.iter().map(|p| p.pytorch_step_ms).collect(),
                ],
            ),
            (
                "rollout",
                "certified state-steps / s",
                ["ours", "PyTorch, cached"],
                [
                    points.iter().map(|p| p.ours_rollout_rate).collect(),
                    points.iter().map(|p| p.cached_rollout_rate).collect(),
                ],
            ),
        ];
        for (name, y_label, series, lines) in curves {
            let figure = LineFigure {
                series: series.map(String::from).to_vec(),
                panels: vec![LinePanel {
                    title: format!("{} against the {label}", name.replace('-', " ")),
                    x_label: label.into(),
                    y_label: y_label.into(),
                    x_ticks: ticks.clone(),
                    // The step's time spans decades along the context; the rates do not.
                    log_y: name == "training-step",
                    lines: lines.to_vec(),
                }],
                columns: 1,
                caption: vec![format!(
                    "(128, 6, 4); {}; {} threads",
                    if axis == "context" {
                        "2-d states"
                    } else {
                        "context 128"
                    },
                    report.threads
                )],
                front: Some(0),
            };
            written.extend(line_panels(&dir.join(format!("{name}-{axis}")), &figure)?);
        }
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_points_walk_one_axis_at_a_time_with_keys_of_their_own() {
        let points = points();
        assert_eq!(points.len(), CONTEXTS.len() + DIMS.len());
        let keys: std::collections::BTreeSet<String> = points.iter().map(Point::key).collect();
        // The paper's point (context 128, dimension 2) is on both axes.
        assert_eq!(keys.len(), points.len() - 1);
        assert!(
            points
                .iter()
                .all(|p| p.axis == "context" || p.context == 128)
        );
        assert!(
            points
                .iter()
                .all(|p| p.axis == "state_dim" || p.state_dim == 2)
        );
        assert_eq!(points[0].size().context, 16);
        assert_eq!(points[0].size().d_model, 128);
    }

    #[test]
    fn a_step_of_two_dimensional_states_is_the_benchmarks_step() {
        let size = StepSize::by_key("small").unwrap().with_context(4);
        let mut ours = TrainStepBench::with_state_dim(size, 2, BackendKind::Flex, 1);
        let mut bench = TrainStepBench::new(size, BackendKind::Flex, 1);
        for _ in 0..2 {
            assert_eq!(ours.step().to_bits(), bench.step().to_bits());
        }
        // More dimensions: other inputs and weights, the same shapes of work.
        let mut wide = TrainStepBench::with_state_dim(size, 5, BackendKind::Flex, 2);
        assert!(wide.step().is_finite());
        assert_eq!(wide.model().config().state_dim, 5);
    }

    #[test]
    fn plot_writes_a_png_and_an_svg_per_curve() {
        let points = points()
            .into_iter()
            .enumerate()
            .map(|(i, point)| PointReport {
                point,
                pytorch_step_ms: 10.0 + i as f64,
                ours_step_ms: 9.0 + i as f64,
                ours_shards: 2,
                ours_rollout_rate: 2000.0,
                cached_rollout_rate: 1500.0 + i as f64,
                rollout_steps: 5,
            })
            .collect();
        let report = Report {
            machine: Machine::this(),
            threads: 2,
            torch_version: "test".into(),
            points,
        };
        let dir = tempfile::tempdir().unwrap();
        let written = plot(dir.path(), &report).unwrap();
        assert_eq!(written.len(), 8);
        for name in ["training-step-context", "rollout-state_dim"] {
            let png = std::fs::read(dir.path().join(format!("{name}.png"))).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
        assert!(render(&report).lines().count() == 4 + 9);
    }
}
