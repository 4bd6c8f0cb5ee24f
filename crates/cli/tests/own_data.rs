//! A user's own system end to end on a tiny recorded set: `pool`, `beta`, `train --pool`
//! (ICL and LILAD, smoke profile), `evaluate` and `predict` with `.npy` files, and the errors
//! a user's data can trigger.

mod common;

use std::path::Path;
use std::process::Output;

use common::{lilad, stderr};

fn ok(out: Output) -> Output {
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
    out
}

fn fails_with(out: Output, parts: &[&str]) {
    let message = stderr(&out);
    assert!(!out.status.success(), "succeeded: {message}");
    assert!(!message.contains("panicked"), "{message}");
    for part in parts {
        assert!(message.contains(part), "`{part}` not in: {message}");
    }
}

/// A damped linear oscillator per task (rotation by `theta` shrunk by `r`), recorded with the
/// equilibrium at `offset`: `tasks` directories of 3 CSV trajectories of 30 rows.
fn record(dir: &Path, tasks: usize, offset: [f64; 2]) {
    for task in 0..tasks {
        let (r, theta) = (0.85 + 0.02 * task as f64, 0.2 + 0.05 * task as f64);
        let (s, c) = theta.sin_cos();
        let task_dir = dir.join(format!("condition-{task}"));
        std::fs::create_dir_all(&task_dir).unwrap();
        for run in 0..3 {
            let angle = 1.3 * (run + 2 * task) as f64;
            let mut x = [1.5 * angle.cos(), 1.5 * angle.sin()];
            let mut text = String::from("position,velocity\n");
            for _ in 0..30 {
                text.push_str(&format!("{},{}\n", x[0] + offset[0], x[1] + offset[1]));
                x = [r * (c * x[0] - s * x[1]), r * (s * x[0] + c * x[1])];
            }
            std::fs::write(task_dir.join(format!("run-{run}.csv")), text).unwrap();
        }
    }
}

#[test]
fn recorded_trajectories_go_from_pool_to_certified_prediction() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("oscillators");
    record(&data, 6, [2.0, 0.0]);
    let pool = dir.path().join("own.pool");
    let (data_s, pool_s) = (data.to_str().unwrap(), pool.to_str().unwrap());

    // The data settle at (2, 0): without --shift the pool is refused, with the fix named.
    fails_with(
        lilad(&["pool", "--from", data_s, "--out", pool_s, "--holdout", "1"]),
        &["do not settle near the origin", "is --shift 1.9"],
    );
    assert!(!pool.exists());
    let out = ok(lilad(&[
        "pool",
        "--from",
        data_s,
        "--out",
        pool_s,
        "--holdout",
        "1",
        "--shift",
        "2,0",
        "--dt",
        "0.1",
    ]));
    let said = stderr(&out);
    assert!(
        said.contains("6 tasks, 18 trajectories, 540 rows, 522 pairs, d = 2 (position, velocity), sampled every 0.1"),
        "{said}"
    );
    assert!(said.contains("5 training tasks x 87 pairs"), "{said}");

    // beta: the tasks are linear with rho^2 = r^2, the slowest r = 0.95 (task 5) unless it
    // is the held-out one; the suggestion lies between the slowest rho^2 and 1.
    let out = ok(lilad(&["beta", "--pool", pool_s, "--json"]));
    let beta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let tasks = beta["tasks"].as_array().unwrap();
    assert_eq!(tasks.len(), 5);
    let slowest = tasks
        .iter()
        .map(|t| t["rho_squared"].as_f64().unwrap())
        .fold(0.0, f64::max);
    let suggested = beta["beta"].as_f64().unwrap();
    assert!(slowest > 0.72 && slowest < 0.91, "{slowest}");
    assert!(suggested > slowest && suggested < 1.0, "{suggested}");
    for task in tasks {
        // A rotation shrinks every state.
        assert_eq!(task["shrinking_share"].as_f64().unwrap(), 1.0);
    }

    // `train` of `method` on the pool, smoke profile, into `own-<method>`.
    let train = |method: &str| {
        let run = dir.path().join(format!("own-{method}"));
        let out = ok(lilad(&[
            "train",
            "--pool",
            pool_s,
            "--method",
            method,
            "--profile",
            "smoke",
            "--out",
            run.to_str().unwrap(),
            "--quiet",
        ]));
        (run, out)
    };
    // ICL and LILAD on the pool; LILAD takes beta from the suggestion.
    let mut models = Vec::new();
    for method in ["icl", "lilad"] {
        let (run, out) = train(method);
        let trained: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(run.join("model").join("trained.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(trained["system"], "oscillators");
        // The pool's shift travels with the model.
        assert_eq!(trained["shift"], serde_json::json!([2.0, 0.0]));
        assert_eq!(
            trained["beta"].as_f64().unwrap(),
            suggested,
            "{}",
            stderr(&out)
        );
        assert!(
            trained["beta_source"]
                .as_str()
                .unwrap()
                .contains("lilad beta"),
            "{trained}"
        );
        models.push(run);
    }
    // MAML and CVaR on the same pool (MAML's support and query sets shrink to its 87 pairs).
    for method in ["maml", "cvar"] {
        models.push(train(method).0);
    }

    // Evaluate both (the run directory is accepted for the model directory) and stable-linear.
    let results = dir.path().join("evaluation");
    let out = ok(lilad(&[
        "evaluate",
        "--pool",
        pool_s,
        "--model",
        models[0].to_str().unwrap(),
        "--model",
        models[1].join("model").to_str().unwrap(),
        "--model",
        models[2].to_str().unwrap(),
        "--model",
        models[3].to_str().unwrap(),
        "--stable-linear",
        "--out",
        results.to_str().unwrap(),
    ]));
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(
        table.contains("| icl | 3 |") && table.contains("| lilad | 3 |"),
        "{table}"
    );
    for method in ["maml", "cvar", "stable-linear"] {
        assert!(table.contains(&format!("| {method} | 3 |")), "{table}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("evaluation.json")).unwrap())
            .unwrap();
    assert_eq!(report["held_out_tasks"], 1);
    // The smoke models take 16 context pairs; each trajectory then has 13 steps to predict.
    let rows = report["trajectories"].as_array().unwrap();
    assert_eq!(rows.len(), 15);
    for row in rows {
        assert_eq!(row["context_pairs"], 16);
        assert_eq!(row["steps"], 13);
        let mae = row["open_loop_mae"].as_f64().unwrap();
        assert!(mae.is_finite() && mae >= 0.0, "{row}");
        if row["method"] == "lilad" {
            assert_eq!(row["certified"], true, "{row}");
        } else {
            assert!(row["certified"].is_null(), "{row}");
        }
    }
    // Stable-linear fits the linear task exactly: its one-step error is rounding.
    let linear = &report["methods"][4];
    assert_eq!(linear["method"], "stable-linear");
    assert!(
        linear["one_step_mae"]["mean"].as_f64().unwrap() < 1e-4,
        "{linear}"
    );
    let csv = std::fs::read_to_string(results.join("evaluation.csv")).unwrap();
    assert_eq!(csv.lines().count(), 16, "{csv}");
    assert!(std::fs::read_to_string(results.join("evaluation.md")).unwrap() == table);

    // predict from a .npy context into a .npy, with the largest-root gamma search, in the
    // recorded coordinates (the equilibrium at (2, 0)).
    let held_out = TaskPoolHeldOut::of(&pool, [2.0, 0.0]);
    let context = dir.path().join("context.npy");
    lilad_dataset::recorded::write_npy_matrix(&context, 4, &held_out.pairs).unwrap();
    let prediction = dir.path().join("prediction.npy");
    let model = models[1].join("model");
    // `predict` from the LILAD model with the .npy context, for `steps` steps with the gamma
    // search `mode`, and further arguments `rest`.
    let predict = |steps: &str, mode: &str, rest: &[&str]| {
        let mut args = vec![
            "predict",
            "--model",
            model.to_str().unwrap(),
            "--context",
            context.to_str().unwrap(),
            "--x0",
            &held_out.x0,
            "--steps",
            steps,
            "--gamma-mode",
            mode,
        ];
        args.extend_from_slice(rest);
        lilad(&args)
    };
    ok(predict(
        "12",
        "largest-root:8",
        &["--out", prediction.to_str().unwrap()],
    ));
    // NaN marks the last state's gamma: read the array as it is, without the finiteness check
    // of trajectory files.
    let array: ndarray::Array2<f64> = ndarray_npy::read_npy(&prediction).unwrap();
    assert_eq!(array.dim(), (13, 4));
    let values: Vec<f64> = array.iter().copied().collect();
    // Each row: the state, gamma in [0, 1] (none after the last state), V decreasing by beta.
    for k in 0..12 {
        let gamma = values[k * 4 + 2];
        assert!((0.0..=1.0).contains(&gamma), "gamma {gamma} at step {k}");
        let (v, next) = (values[k * 4 + 3], values[(k + 1) * 4 + 3]);
        assert!(next <= suggested * v + 1e-9, "V {v} -> {next} at step {k}");
    }
    assert!(values[12 * 4 + 2].is_nan());
    // The states are in the recorded coordinates: the rollout starts at --x0 and follows the
    // recorded trajectory (which orbits (2, 0)) within the model's error.
    let x0: Vec<f64> = held_out.x0.split(',').map(|v| v.parse().unwrap()).collect();
    assert!((values[0] - x0[0]).abs() < 1e-12 && (values[1] - x0[1]).abs() < 1e-12);
    let error: f64 = (0..13)
        .map(|k| {
            (values[k * 4] - held_out.truth[2 * k]).abs()
                + (values[k * 4 + 1] - held_out.truth[2 * k + 1]).abs()
        })
        .sum::<f64>()
        / 26.0;
    assert!(
        error < 0.5,
        "mean error {error} against the recorded trajectory"
    );
    fails_with(
        predict("3", "largest-root:1", &[]),
        &["largest-root:1", "K >= 2"],
    );

    // `context` cuts a context from a recorded file as it is (a header, raw coordinates), and
    // names the --x0 that continues it; predict takes both.
    let recorded = data.join("condition-2").join("run-1.csv");
    let cut = dir.path().join("cut.csv");
    let out = ok(lilad(&[
        "context",
        "--from",
        recorded.to_str().unwrap(),
        "--pairs",
        "8",
        "--start",
        "3",
        "--out",
        cut.to_str().unwrap(),
    ]));
    let said = stderr(&out);
    let x0 = said
        .split("--x0 ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .unwrap_or_else(|| panic!("no --x0 in: {said}"))
        .to_string();
    let text = std::fs::read_to_string(&cut).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "position,velocity,next_position,next_velocity");
    assert_eq!(lines.len(), 9, "{text}");
    let recorded_text = std::fs::read_to_string(&recorded).unwrap();
    let rows: Vec<&str> = recorded_text.lines().skip(1).collect();
    assert_eq!(lines[1], format!("{},{}", rows[3], rows[4]));
    assert_eq!(x0, rows[11]);
    let out = ok(lilad(&[
        "predict",
        "--model",
        model.to_str().unwrap(),
        "--context",
        cut.to_str().unwrap(),
        "--x0",
        &x0,
        "--steps",
        "5",
        "--format",
        "json",
    ]));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["shift"], serde_json::json!([2.0, 0.0]));
    assert_eq!(json["context_pairs"], 8);
    let start: Vec<f64> = x0.split(',').map(|v| v.parse().unwrap()).collect();
    let first = json["states"][0].as_array().unwrap();
    // The model computes in f32: the first state is --x0 to f32 rounding.
    assert!(
        (first[0].as_f64().unwrap() - start[0]).abs() < 1e-6,
        "{start:?}: {json}"
    );
    assert!(
        stderr(&out).contains("V and the certificate about x - x*"),
        "{}",
        stderr(&out)
    );
    fails_with(
        lilad(&[
            "context",
            "--from",
            recorded.to_str().unwrap(),
            "--pairs",
            "40",
            "--out",
            cut.to_str().unwrap(),
        ]),
        &[
            "run-1.csv",
            "30 rows hold 29 pairs from row 0",
            "lower --pairs",
        ],
    );
}

/// The first held-out trajectory of a pool, back in the recorded coordinates (plus `shift`):
/// a `.npy` context of its first 10 pairs (`[n, 4]`), the state after them as `--x0`, and the
/// recorded states from there on.
struct TaskPoolHeldOut {
    pairs: Vec<f64>,
    x0: String,
    truth: Vec<f64>,
}

impl TaskPoolHeldOut {
    fn of(pool: &Path, shift: [f64; 2]) -> Self {
        let pool = lilad_dataset::TaskPool::load(pool).unwrap();
        let trajectory = &pool.held_out()[0].trajectories[0];
        let raw = |t: usize| {
            let s = trajectory.state(t);
            [s[0] + shift[0], s[1] + shift[1]]
        };
        let mut pairs = Vec::new();
        for t in 0..10 {
            pairs.extend_from_slice(&raw(t));
            pairs.extend_from_slice(&raw(t + 1));
        }
        let x0 = raw(10);
        Self {
            pairs,
            x0: format!("{},{}", x0[0], x0[1]),
            truth: (10..23).flat_map(raw).collect(),
        }
    }
}

#[test]
fn bad_recorded_data_and_misuse_get_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    record(&data, 3, [0.0, 0.0]);
    let pool = dir.path().join("p.pool");
    let (data_s, pool_s) = (data.to_str().unwrap(), pool.to_str().unwrap());

    // A NaN in one file: the file, line and column are named, and no pool is written.
    let bad = data.join("condition-1").join("run-2.csv");
    let text = std::fs::read_to_string(&bad).unwrap();
    std::fs::write(&bad, text.replacen("\n", "\nNaN,0\n", 1)).unwrap();
    fails_with(
        lilad(&["pool", "--from", data_s, "--out", pool_s]),
        &["run-2.csv", "line 2", "column 1 (`position`)", "NaN"],
    );
    assert!(!pool.exists());
    std::fs::write(&bad, &text).unwrap();

    // Too many held out, a shift of the wrong size, an empty directory.
    fails_with(
        lilad(&["pool", "--from", data_s, "--out", pool_s, "--holdout", "2"]),
        &["hold out at most 1", "--holdout"],
    );
    fails_with(
        lilad(&[
            "pool", "--from", data_s, "--out", pool_s, "--shift", "1,2,3",
        ]),
        &["--shift has 3 values", "have 2"],
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    fails_with(
        lilad(&["pool", "--from", empty.to_str().unwrap(), "--out", pool_s]),
        &["no task directories"],
    );

    // By default a pool holds one of the three tasks out, and can be evaluated on; one without
    // held-out tasks cannot.
    ok(lilad(&["pool", "--from", data_s, "--out", pool_s]));
    let pool = lilad_dataset::TaskPool::load(std::path::Path::new(pool_s)).unwrap();
    assert_eq!(pool.held_out().len(), 1);
    ok(lilad(&[
        "pool",
        "--from",
        data_s,
        "--out",
        pool_s,
        "--holdout",
        "0",
    ]));
    fails_with(
        lilad(&["evaluate", "--pool", pool_s, "--stable-linear"]),
        &["no held-out task", "--holdout K"],
    );
    // Not a model directory.
    ok(lilad(&[
        "pool",
        "--from",
        data_s,
        "--out",
        pool_s,
        "--holdout",
        "1",
    ]));
    fails_with(
        lilad(&["evaluate", "--pool", pool_s, "--model", data_s]),
        &["not a trained model"],
    );
}
