//! The figures of a reproduction run, drawn from the trained models and the test protocol.
//!
//! - Figure 1 (pendulum): phase portraits of ICL, LILAD and the ground truth for test task 0,
//!   each with its one-step vector field and the rollouts from the protocol's first two initial
//!   states, all in one bounding box; beside them each method's error against the truth over
//!   the steps (the mean over the two rollouts), a legend and a caption below.
//! - Figure 2 (PDE): heatmaps of the ground truth, LILAD and ICL at the steps where the ground
//!   truth still moves (see `FIGURE2_LAST_SHARE`) of the rollout of test task 0 from the
//!   first initial state, and below them the errors |LILAD - truth| and |ICL - truth| on a
//!   scale of their own.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use lilad_certify::{AdaptedInContext, CertifyConfig, InContextMethod};
use lilad_dataset::{ContextPairs, TestProtocol};
use lilad_lyapunov::TrainedModel;
use lilad_systems::SystemSpec;

use crate::figures::{
    ErrorPanel, HeatmapGroup, HeatmapRow, HeatmapScale, PhaseAnnotations, PhasePanel,
    common_bounds, heatmap_sequence, phase_portraits, vector_field_grid,
};
use crate::method::MethodId;
use crate::observer::Observer;

/// Arrows per side of the vector-field grid.
const FIELD_GRID: usize = 15;

/// Draws the figures `spec` has (Figure 1 for `sp`, Figure 2 for `pde`) when an ICL and LILAD
/// were trained: LILAD beside the matched ICL, or the short ICL when it is the only one.
pub fn draw(
    spec: &SystemSpec,
    protocol: &TestProtocol,
    trained: &BTreeMap<MethodId, TrainedModel>,
    root: &Path,
    progress: &dyn Observer,
) -> Result<()> {
    // LILAD beside the ICL whose G trained as long as its own where there is one.
    let icl = [MethodId::IclMatched, MethodId::Icl]
        .into_iter()
        .find_map(|m| Some((m, trained.get(&m)?)));
    let (Some(icl), Some(lilad)) = (icl, trained.get(&MethodId::Lilad)) else {
        return Ok(());
    };
    let figures = root.join("figures");
    match spec.name.as_str() {
        "sp" => {
            std::fs::create_dir_all(&figures)?;
            let paths = figure1(spec, protocol, icl, lilad, &figures.join("figure1"))?;
            progress.note(&format!("figure 1: {}", paths.join(", ")));
        }
        "pde" => {
            std::fs::create_dir_all(&figures)?;
            let paths = figure2(spec, protocol, icl, lilad, &figures.join("figure2"))?;
            progress.note(&format!("figure 2: {}", paths.join(", ")));
        }
        _ => {}
    }
    Ok(())
}

fn context(protocol: &TestProtocol, task: usize) -> ContextPairs<'_> {
    ContextPairs {
        x: &protocol.tasks[task].context_x,
        y: &protocol.tasks[task].context_y,
        dim: protocol.dim,
    }
}

/// A trained model's method, under the name the table gives it.
fn method_of<'m>(model: &'m TrainedModel, name: &str) -> InContextMethod<'m> {
    InContextMethod::new(model, name, CertifyConfig::default())
}

/// Rollouts of an adapted model from `initial_states`, in the system's coordinates.
fn rollouts(
    adapted: &AdaptedInContext<'_>,
    initial_states: &[f64],
    steps: usize,
) -> Result<Vec<Vec<f64>>> {
    Ok(adapted
        .rollouts(initial_states, steps)?
        .into_iter()
        .map(|r| r.states)
        .collect())
}

/// Rollouts of a trained model on test task `task` from `initial_states`, its context encoded
/// for this one use.
fn model_rollouts(
    model: &TrainedModel,
    name: &str,
    protocol: &TestProtocol,
    task: usize,
    initial_states: &[f64],
    steps: usize,
) -> Result<Vec<Vec<f64>>> {
    let method = method_of(model, name);
    rollouts(
        &method.adapt_in_context(context(protocol, task))?,
        initial_states,
        steps,
    )
}

fn as_points(states: &[f64]) -> Vec<[f64; 2]> {
    states
        .chunks(2)
        .filter(|s| s[0].is_finite() && s[1].is_finite())
        .map(|s| [s[0], s[1]])
        .collect()
}

fn figure1(
    spec: &SystemSpec,
    protocol: &TestProtocol,
    (icl_method_id, icl): (MethodId, &TrainedModel),
    lilad: &TrainedModel,
    stem: &Path,
) -> Result<Vec<String>> {
    let task = 0;
    let starts = &protocol.initial_states[..2 * protocol.dim];
    let steps = protocol.horizon;
    let truth: Vec<Vec<[f64; 2]>> = (0..2)
        .map(|s| as_points(protocol.ground_truth(task, s)))
        .collect();
    // Each model's context is encoded once, for its rollouts and its vector field.
    let (icl_method, lilad_method) = (
        method_of(icl, icl_method_id.name()),
        method_of(lilad, MethodId::Lilad.name()),
    );
    let icl_adapted = icl_method.adapt_in_context(context(protocol, task))?;
    let lilad_adapted = lilad_method.adapt_in_context(context(protocol, task))?;
    let icl_rollouts = rollouts(&icl_adapted, starts, steps)?;
    let lilad_rollouts = rollouts(&lilad_adapted, starts, steps)?;

    // One box for every panel: the ground truth's extent with a margin, so a diverging rollout
    // leaves the frame instead of shrinking the others to a dot.
    let truth_only = [PhasePanel {
        title: String::new(),
        field: Vec::new(),
        rollouts: truth.clone(),
    }];
    let bounds = common_bounds(&truth_only, 0.25)?;

    let true_task = spec.task(&protocol.tasks[task].params)?;
    let truth_field = vector_field_grid(bounds, FIELD_GRID, |x| {
        let next = true_task.step(&x);
        [next[0], next[1]]
    });
    let grid_points: Vec<f64> = vector_field_grid(bounds, FIELD_GRID, |x| x)
        .iter()
        .flat_map(|a| [a[0], a[1]])
        .collect();
    let model_field = |adapted: &AdaptedInContext<'_>| -> Result<Vec<[f64; 4]>> {
        let next = rollouts(adapted, &grid_points, 1)?;
        Ok(next
            .iter()
            .map(|r| [r[0], r[1], r[2] - r[0], r[3] - r[1]])
            .collect())
    };
    let panels = vec![
        PhasePanel {
            title: icl_method_id.title().into(),
            field: model_field(&icl_adapted)?,
            rollouts: icl_rollouts.iter().map(|r| as_points(r)).collect(),
        },
        PhasePanel {
            title: "LILAD".into(),
            field: model_field(&lilad_adapted)?,
            rollouts: lilad_rollouts.iter().map(|r| as_points(r)).collect(),
        },
        PhasePanel {
            title: "Ground truth".into(),
            field: truth_field,
            rollouts: truth,
        },
    ];
    let labels = [spec.state_names[0].as_str(), spec.state_names[1].as_str()];
    let truth_states: Vec<&[f64]> = (0..2).map(|s| protocol.ground_truth(task, s)).collect();
    let annotations = PhaseAnnotations {
        rollout_labels: starts
            .chunks(2)
            .map(|x| {
                format!(
                    "x0 = ({}, {}) = ({:.2}, {:.2})",
                    labels[0], labels[1], x[0], x[1]
                )
            })
            .collect(),
        field_label: "one step of each map, x_t+1 - x_t (lengths scaled)".into(),
        errors: Some(ErrorPanel {
            title: "Error against the truth".into(),
            y_label: "mean |x_t - x_t true| over the rollouts".into(),
            series: vec![
                (
                    icl_method_id.title().into(),
                    mean_error(&icl_rollouts, &truth_states),
                ),
                ("LILAD".into(), mean_error(&lilad_rollouts, &truth_states)),
            ],
        }),
        caption: vec![format!(
            "Figure 1. {}, test task 0: ICL and LILAD adapted in context from {} pairs, and the \
             ground truth; rollouts of {steps} steps from the protocol's first two initial \
             states. A rollout that leaves the box is cut at its edge.",
            spec.title,
            protocol.tasks[task].context_x.len() / protocol.dim,
        )],
    };
    let written =
        phase_portraits(stem, &panels, bounds, labels, &annotations).context("drawing figure 1")?;
    Ok(written.iter().map(|p| p.display().to_string()).collect())
}

/// The Euclidean distance of each step's state to the truth's, averaged over the rollouts (two
/// coordinates a state); not finite from the first step a rollout diverges at.
fn mean_error(rollouts: &[Vec<f64>], truth: &[&[f64]]) -> Vec<f64> {
    let steps = rollouts.iter().map(|r| r.len() / 2).min().unwrap_or(0);
    (0..steps)
        .map(|t| {
            let total: f64 = rollouts
                .iter()
                .zip(truth)
                .map(|(r, x)| {
                    let (dx, dy) = (r[2 * t] - x[2 * t], r[2 * t + 1] - x[2 * t + 1]);
                    dx.hypot(dy)
                })
                .sum();
            total / rollouts.len() as f64
        })
        .collect()
}

/// Frames of Figure 2: step 0 and the first steps at which the ground truth's root-mean-square
/// value is down by equal factors to this share of its start (`8^(-k/4)`: 59%, 35%, 21%,
/// 12.5%). The field of a dissipative PDE decays fast, so evenly spaced steps would show a
/// flat field in most columns; these show it while it still moves, whatever `dt` is.
const FIGURE2_LAST_SHARE: f64 = 0.125;
/// Columns of Figure 2.
const FIGURE2_FRAMES: usize = 5;

/// The steps Figure 2 shows for a ground-truth rollout `states` of `d` values per step (see
/// [`FIGURE2_LAST_SHARE`]): strictly increasing, at most `FIGURE2_FRAMES` of them, the last at
/// most the horizon. A level the rollout never falls to takes the horizon.
fn figure2_steps(states: &[f64], d: usize) -> Vec<usize> {
    let horizon = states.len() / d - 1;
    let rms = |t: usize| {
        let frame = &states[t * d..(t + 1) * d];
        (frame.iter().map(|v| v * v).sum::<f64>() / d as f64).sqrt()
    };
    let start = rms(0);
    let mut steps = vec![0];
    for k in 1..FIGURE2_FRAMES {
        let share = FIGURE2_LAST_SHARE.powf(k as f64 / (FIGURE2_FRAMES - 1) as f64);
        let reached = (1..=horizon)
            .find(|&t| rms(t) <= share * start)
            .unwrap_or(horizon);
        // Two levels reached at one step: the later frame moves on by one.
        let previous = *steps.last().expect("step 0 is there");
        let step = reached.max(previous + 1);
        if step > horizon {
            break;
        }
        steps.push(step);
    }
    steps
}

/// A column title of Figure 2: the step, and the time it stands for.
fn figure2_title(step: usize, dt: f64) -> String {
    format!("step {step}\nt = {:.2}", step as f64 * dt)
}

fn figure2(
    spec: &SystemSpec,
    protocol: &TestProtocol,
    (icl_method_id, icl): (MethodId, &TrainedModel),
    lilad: &TrainedModel,
    stem: &Path,
) -> Result<Vec<String>> {
    let task = 0;
    let d = protocol.dim;
    let grid = (d as f64).sqrt().round() as usize;
    anyhow::ensure!(
        grid * grid == d,
        "figure 2 needs a square grid, the state has {d} values"
    );
    let start = &protocol.initial_states[..d];
    let steps = protocol.horizon;
    let truth = protocol.ground_truth(task, 0);
    let times = figure2_steps(truth, d);
    let frames = |states: &[f64]| -> Vec<Vec<f64>> {
        times
            .iter()
            .map(|&t| states[t * d..(t + 1) * d].to_vec())
            .collect()
    };
    let errors = |states: &[f64]| -> Vec<Vec<f64>> {
        times
            .iter()
            .map(|&t| {
                let range = t * d..(t + 1) * d;
                states[range.clone()]
                    .iter()
                    .zip(&truth[range])
                    .map(|(model, truth)| (model - truth).abs())
                    .collect()
            })
            .collect()
    };
    let lilad_states =
        model_rollouts(lilad, MethodId::Lilad.name(), protocol, task, start, steps)?.remove(0);
    let icl_states =
        model_rollouts(icl, icl_method_id.name(), protocol, task, start, steps)?.remove(0);
    let row = |label: &str, frames: Vec<Vec<f64>>| HeatmapRow {
        label: label.into(),
        frames,
    };
    let groups = [
        HeatmapGroup {
            rows: vec![
                row("Ground truth", frames(truth)),
                row("LILAD", frames(&lilad_states)),
                row(icl_method_id.title(), frames(&icl_states)),
            ],
            scale: HeatmapScale::Diverging,
            bar_label: "state".into(),
        },
        HeatmapGroup {
            rows: vec![
                row("|LILAD - truth|", errors(&lilad_states)),
                row("|ICL - truth|", errors(&icl_states)),
            ],
            scale: HeatmapScale::Sequential,
            bar_label: "|error|".into(),
        },
    ];
    let columns: Vec<String> = times
        .iter()
        .map(|&t| figure2_title(t, spec.discretisation.dt))
        .collect();
    let written = heatmap_sequence(stem, &groups, &columns, grid).context("drawing figure 2")?;
    Ok(written.iter().map(|p| p.display().to_string()).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rollout of `d` equal values per step, `value(t)` at step `t`.
    fn rollout(d: usize, horizon: usize, value: impl Fn(usize) -> f64) -> Vec<f64> {
        (0..=horizon)
            .flat_map(|t| std::iter::repeat_n(value(t), d))
            .collect()
    }

    #[test]
    fn figure2_shows_the_field_while_it_decays() {
        // Halving every step: 59% at step 1, 35% at 2, 21% and 12.5% both at 3, so the last
        // frame moves on to 4.
        let steps = figure2_steps(&rollout(4, 100, |t| 0.5f64.powi(t as i32)), 4);
        assert_eq!(steps, [0, 1, 2, 3, 4]);
        // Decaying by 5% a step, as the PDE's slow mode does.
        let steps = figure2_steps(&rollout(4, 100, |t| 0.95f64.powi(t as i32)), 4);
        assert_eq!(steps, [0, 11, 21, 31, 41]);
        // A field that does not decay: the horizon, once.
        let steps = figure2_steps(&rollout(4, 100, |_| 1.0), 4);
        assert_eq!(steps, [0, 100]);
        // A short rollout holds at most horizon + 1 frames.
        let steps = figure2_steps(&rollout(4, 2, |t| 0.5f64.powi(t as i32)), 4);
        assert_eq!(steps, [0, 1, 2]);
    }

    #[test]
    fn figure2_titles_give_step_and_time() {
        assert_eq!(figure2_title(10, 0.05), "step 10\nt = 0.50");
    }
}
