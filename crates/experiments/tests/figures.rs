//! The figures' checks that need only the public API: invalid input is an error and writes
//! nothing, and a failed write leaves no file behind.
#![cfg(feature = "figures")]

use std::fs;
use std::path::Path;

use lilad_experiments::figures::{
    Bounds, HeatmapGroup, HeatmapRow, HeatmapScale, PhaseAnnotations, PhasePanel, heatmap_sequence,
    phase_portraits,
};

/// Names of the files in `dir`, sorted.
fn listing(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn invalid_input_is_an_error_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("figure");
    let bounds = Bounds {
        x: (-1.0, 1.0),
        y: (-1.0, 1.0),
    };
    let err =
        phase_portraits(&stem, &[], bounds, ["x", "y"], &PhaseAnnotations::default()).unwrap_err();
    assert!(err.to_string().contains("no panels"), "{err}");
    let flat = Bounds {
        x: (1.0, 1.0),
        y: (-1.0, 1.0),
    };
    let err = phase_portraits(
        &stem,
        &[PhasePanel::default()],
        flat,
        ["x", "y"],
        &PhaseAnnotations::default(),
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("x range"), "{err:#}");

    let row = |label: &str, frames: Vec<Vec<f64>>| HeatmapRow {
        label: label.into(),
        frames,
    };
    let group = |rows: Vec<HeatmapRow>| HeatmapGroup {
        rows,
        scale: HeatmapScale::Diverging,
        bar_label: "u".into(),
    };
    let columns =
        |titles: &[&str]| -> Vec<String> { titles.iter().map(|t| t.to_string()).collect() };
    let err = heatmap_sequence(&stem, &[], &columns(&["t = 0"]), 2).unwrap_err();
    assert!(err.to_string().contains("no rows"), "{err}");
    let err = heatmap_sequence(&stem, &[group(vec![])], &columns(&["t = 0"]), 2).unwrap_err();
    assert!(err.to_string().contains("group 1 has no rows"), "{err}");
    let lilad = || group(vec![row("LILAD", vec![vec![0.0; 4]])]);
    let err = heatmap_sequence(&stem, &[lilad()], &[], 2).unwrap_err();
    assert!(err.to_string().contains("no columns"), "{err}");
    let err = heatmap_sequence(&stem, &[lilad()], &columns(&["t = 0", "t = 5"]), 2).unwrap_err();
    assert!(
        err.to_string()
            .contains("`LILAD` has 1 frames for 2 columns"),
        "{err}"
    );
    let groups = [group(vec![
        row("Ground truth", vec![vec![0.0; 4], vec![0.0; 4]]),
        row("ICL", vec![vec![0.0; 4], vec![0.0; 3]]),
    ])];
    let err =
        heatmap_sequence(&stem, &groups, &columns(&["step 0", "step 5\nt = 0.25"]), 2).unwrap_err();
    assert!(
        err.to_string()
            .contains("row `ICL`, column `step 5 t = 0.25` has 3 values, expected 2 x 2 = 4"),
        "{err}"
    );
    let err = heatmap_sequence(&stem, &groups, &columns(&["a", "b"]), 0).unwrap_err();
    assert!(err.to_string().contains("grid size"), "{err}");

    assert!(listing(dir.path()).is_empty());
}

#[test]
fn a_failed_write_leaves_no_temporary_file() {
    let dir = tempfile::tempdir().unwrap();
    // The target name is taken by a directory, so the final rename fails.
    fs::create_dir(dir.path().join("figure.png")).unwrap();
    fs::write(dir.path().join("figure.png").join("keep"), "x").unwrap();
    let groups = [HeatmapGroup {
        rows: vec![HeatmapRow {
            label: "a".into(),
            frames: vec![vec![1.0]],
        }],
        scale: HeatmapScale::Diverging,
        bar_label: "u".into(),
    }];
    let columns = ["t = 0".to_string()];
    let err = heatmap_sequence(&dir.path().join("figure"), &groups, &columns, 1).unwrap_err();
    assert!(format!("{err:#}").contains("figure.png"), "{err:#}");
    assert_eq!(listing(dir.path()), ["figure.png"]);
}
