//! The figures of a reproduction run, drawn from the trained models and the test protocol.
//!
//! - Figure 1 (pendulum): phase portraits of ICL, LILAD and the ground truth for test task 0,
//!   each with its one-step vector field and the rollouts from the protocol's first two initial
//!   states, all in one bounding box.
//! - Figure 2 (PDE): heatmaps of the ground truth, LILAD and ICL at a few times of the rollout
//!   of test task 0 from the first initial state.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use indicatif::MultiProgress;
use lilad_certify::{AdaptedInContext, CertifyConfig, InContextMethod};
use lilad_dataset::{ContextPairs, TestProtocol};
use lilad_systems::SystemSpec;
use lilad_trainer::TrainedModel;

use crate::figures::{
    HeatmapRow, PhasePanel, common_bounds, heatmap_sequence, phase_portraits, vector_field_grid,
};

/// Arrows per side of the vector-field grid.
const FIELD_GRID: usize = 15;

/// Draws the figures `spec` has (Figure 1 for `sp`, Figure 2 for `pde`) when both ICL and LILAD
/// were trained.
pub fn draw(
    spec: &SystemSpec,
    protocol: &TestProtocol,
    trained: &BTreeMap<&str, TrainedModel>,
    root: &Path,
    progress: &MultiProgress,
) -> Result<()> {
    let (Some(icl), Some(lilad)) = (trained.get("icl"), trained.get("lilad")) else {
        return Ok(());
    };
    let figures = root.join("figures");
    match spec.name.as_str() {
        "sp" => {
            std::fs::create_dir_all(&figures)?;
            let paths = figure1(spec, protocol, icl, lilad, &figures.join("figure1"))?;
            let _ = progress.println(format!("figure 1: {}", paths.join(", ")));
        }
        "pde" => {
            std::fs::create_dir_all(&figures)?;
            let paths = figure2(protocol, icl, lilad, &figures.join("figure2"))?;
            let _ = progress.println(format!("figure 2: {}", paths.join(", ")));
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
    icl: &TrainedModel,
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
    let (icl_method, lilad_method) = (method_of(icl, "icl"), method_of(lilad, "lilad"));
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
            title: "ICL".into(),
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
    let written = phase_portraits(stem, &panels, bounds, labels).context("drawing figure 1")?;
    Ok(written.iter().map(|p| p.display().to_string()).collect())
}

fn figure2(
    protocol: &TestProtocol,
    icl: &TrainedModel,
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
    let times: Vec<usize> = [0, steps / 10, steps / 4, steps / 2, steps]
        .into_iter()
        .collect();
    let frames = |states: &[f64]| -> Vec<Vec<f64>> {
        times
            .iter()
            .map(|&t| states[t * d..(t + 1) * d].to_vec())
            .collect()
    };
    let truth = protocol.ground_truth(task, 0);
    let lilad_states = model_rollouts(lilad, "lilad", protocol, task, start, steps)?.remove(0);
    let icl_states = model_rollouts(icl, "icl", protocol, task, start, steps)?.remove(0);
    let rows = vec![
        HeatmapRow {
            label: "Ground truth".into(),
            frames: frames(truth),
        },
        HeatmapRow {
            label: "LILAD".into(),
            frames: frames(&lilad_states),
        },
        HeatmapRow {
            label: "ICL".into(),
            frames: frames(&icl_states),
        },
    ];
    let written = heatmap_sequence(stem, &rows, &times, grid).context("drawing figure 2")?;
    Ok(written.iter().map(|p| p.display().to_string()).collect())
}
