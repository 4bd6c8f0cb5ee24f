//! The command line as a user meets it: outputs and error messages.

mod batch;
mod common;

use std::path::Path;
use std::process::Command;

use common::{lilad, stderr};

#[test]
fn simulate_writes_json_with_steps_plus_one_states() {
    let out = lilad(&[
        "simulate",
        "--system",
        "dp",
        "--x0",
        "0.3,0,-0.2,0.1",
        "--steps",
        "25",
        "--format",
        "json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["system"], "dp");
    assert_eq!(json["dt"], 0.2);
    assert_eq!(json["params"]["m1"], 1.0);
    let states = json["states"].as_array().unwrap();
    assert_eq!(states.len(), 26);
    assert_eq!(states[0], serde_json::json!([0.3, 0.0, -0.2, 0.1]));
    assert!(states.iter().all(|s| s.as_array().unwrap().len() == 4));
}

#[test]
fn simulate_csv_uses_the_given_parameters() {
    let out = lilad(&[
        "simulate",
        "--system",
        "sp",
        "--params",
        "l=1.5,b=0.2",
        "--x0",
        "0.5,0",
        "--steps",
        "3",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "theta,theta_dot");
    assert_eq!(lines.len(), 5);
    // Against the library with the same parameters.
    let spec = lilad_systems::SystemSpec::builtin("sp").unwrap();
    let task = spec.task(&[9.8, 1.5, 0.2]).unwrap();
    let expected = task.rollout(&[0.5, 0.0], 3);
    let parsed: Vec<f64> = lines[1..]
        .iter()
        .flat_map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()))
        .collect();
    assert_eq!(parsed, expected);
}

#[test]
fn simulate_rejects_bad_input_with_clear_messages() {
    let cases: [(&[&str], &str); 5] = [
        (
            &[
                "--system", "sp", "--params", "mass=2", "--x0", "0,0", "--steps", "2",
            ],
            "no parameter `mass`",
        ),
        (
            &["--system", "sp", "--x0", "0.1,0.2,0.3", "--steps", "2"],
            "--x0 needs 2 values for system `sp`, got 3",
        ),
        (
            &["--system", "sp", "--x0", "0.1,inf", "--steps", "2"],
            "--x0[1] is not a finite number",
        ),
        (
            &[
                "--system", "sp", "--params", "g=nan", "--x0", "0,0", "--steps", "2",
            ],
            "parameters[0] is not a finite number",
        ),
        (
            &["--system", "xyz", "--x0", "0,0", "--steps", "2"],
            "unknown system `xyz`",
        ),
    ];
    for (args, expected) in cases {
        let out = lilad(&[&["simulate"], args].concat());
        assert!(!out.status.success());
        let message = stderr(&out);
        assert!(message.contains(expected), "{args:?}: {message}");
        assert!(!message.contains("panicked"), "{args:?}: {message}");
    }
}

#[test]
fn a_broken_system_file_names_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("my-sp.toml");
    let sp = include_str!("../../../data/systems/sp.toml").replace("dt = 0.5", "dt = -1.0");
    std::fs::write(&file, sp).unwrap();
    let out = lilad(&[
        "simulate",
        "--system",
        file.to_str().unwrap(),
        "--x0",
        "0,0",
        "--steps",
        "2",
    ]);
    assert!(!out.status.success());
    let message = stderr(&out);
    assert!(
        message.contains("my-sp.toml") && message.contains("discretisation.dt"),
        "{message}"
    );
}

#[test]
fn generate_writes_a_pool_that_loads() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("pools").join("mg.pool");
    let out = lilad(&[
        "generate",
        "--system",
        "mg",
        "--tasks",
        "3",
        "--pairs",
        "40",
        "--seed",
        "5",
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let spec = lilad_systems::SystemSpec::builtin("mg").unwrap();
    let pool = lilad_dataset::TaskPool::load_for(&file, &spec).unwrap();
    assert_eq!(
        (pool.tasks(), pool.pairs_per_task(), pool.dim(), pool.seed()),
        (3, 40, 5, 5)
    );
}

#[test]
fn systems_lists_every_system() {
    let out = lilad(&["systems", "--draws", "200", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = json
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["sp", "dp", "mg", "seir", "pde"]);
    for s in json.as_array().unwrap() {
        assert!(
            s["share_rho2_below_beta"].as_f64().unwrap() >= 0.99,
            "{}",
            s["name"]
        );
        assert!(
            s["share_converged"].as_f64().unwrap() >= 0.99,
            "{}",
            s["name"]
        );
    }
}

#[test]
fn context_start_near_usize_max_is_an_error_naming_start() {
    let dir = tempfile::tempdir().unwrap();
    let from = dir.path().join("run.csv");
    std::fs::write(&from, "x,v\n1,2\n3,4\n5,6\n").unwrap();
    let out = dir.path().join("context.csv");
    let context = |start: &str, pairs: &str| {
        lilad(&[
            "context",
            "--from",
            from.to_str().unwrap(),
            "--pairs",
            pairs,
            "--start",
            start,
            "--out",
            out.to_str().unwrap(),
        ])
    };
    for (start, pairs) in [("18446744073709551615", "1"), ("18446744073709551614", "2")] {
        let run = context(start, pairs);
        let message = stderr(&run);
        assert!(!run.status.success(), "{message}");
        assert!(!message.contains("panicked"), "{message}");
        assert!(
            message.contains(&format!("--start {start}")) && message.contains("overflows"),
            "{message}"
        );
    }
    // Past the rows, without overflow: how many pairs the rows hold.
    let run = context("18446744073709551613", "1");
    let message = stderr(&run);
    assert!(
        !run.status.success()
            && message.contains("3 rows hold 0 pairs from row 18446744073709551613"),
        "{message}"
    );
    assert!(!out.exists());
}

#[test]
fn a_deeply_nested_npy_header_is_refused_in_a_few_hundred_characters() {
    let dir = tempfile::tempdir().unwrap();
    let from = dir.path().join("deep.npy");
    // A version-2 header (a u32 length): 100,000 nested lists where the shape goes.
    let mut header = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': {}{}, }}",
        "[".repeat(100_000),
        "]".repeat(100_000)
    );
    while !(12 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x02\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u32).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(&[0; 16]);
    std::fs::write(&from, bytes).unwrap();
    let out = dir.path().join("context.csv");
    let run = lilad(&[
        "context",
        "--from",
        from.to_str().unwrap(),
        "--pairs",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    let message = stderr(&run);
    assert!(!run.status.success());
    assert!(
        message.contains("deep.npy") && message.len() < 600,
        "{} characters: {}",
        message.len(),
        &message[..message.len().min(600)]
    );
}

#[test]
fn fit_stable_linear_reads_a_csv_and_prints_json() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("pairs.csv");
    // y = 2 x: unstable, so the fit is the clipped map 0.9 I.
    std::fs::write(
        &file,
        "x1,x2,y1,y2\n# a comment\n1,0,2,0\n0,1,0,2\n1,1,2,2\n",
    )
    .unwrap();
    let out = lilad(&[
        "fit-stable-linear",
        "--pairs",
        file.to_str().unwrap(),
        "--eta",
        "0.1",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(json["spectral_norm"].as_f64().unwrap() <= 0.9);
    assert_eq!(json["constrained"], true);
    assert_eq!(json["pairs"], 3);
    let a = json["matrix"].as_array().unwrap();
    assert!(
        (a[0][0].as_f64().unwrap() - 0.9).abs() < 1e-9 && a[0][1].as_f64().unwrap().abs() < 1e-9
    );

    std::fs::write(&file, "1,0,2,0\n0,1,0,oops\n").unwrap();
    let out = lilad(&["fit-stable-linear", "--pairs", file.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("pairs.csv: line 2, column 4: `oops` is not a number"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn a_trained_model_predicts_from_a_users_pairs_and_rejects_a_wrong_dimension() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("sp-lilad");
    let pools = dir.path().join("pools");
    let out = lilad(&[
        "train",
        "--system",
        "sp",
        "--method",
        "lilad",
        "--profile",
        "smoke",
        "--out",
        run.to_str().unwrap(),
        "--pools",
        pools.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let model = run.join("model");
    assert!(model.join("trained.json").is_file());
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    // 12 steps (5 of V on the ICL G, 7 of the alternation), then at most 10 of the V fit.
    let steps = metrics.lines().count();
    assert!((12..=22).contains(&steps), "{steps} steps");
    // The ICL model it started from, trained first inside --out.
    assert!(run.join("icl").join("model").join("trained.json").is_file());
    assert!(
        stderr(&out).contains("starts from the G of an ICL model"),
        "{}",
        stderr(&out)
    );

    // A context from the true pendulum: x then f(x), via `simulate`.
    let sim = lilad(&[
        "simulate", "--system", "sp", "--x0", "0.6,0", "--steps", "12", "--format", "json",
    ]);
    let json: serde_json::Value = serde_json::from_slice(&sim.stdout).unwrap();
    let states = json["states"].as_array().unwrap();
    let mut csv = String::from("theta,theta_dot,next_theta,next_theta_dot\n");
    for pair in states.windows(2) {
        let (x, y) = (pair[0].as_array().unwrap(), pair[1].as_array().unwrap());
        csv.push_str(&format!("{},{},{},{}\n", x[0], x[1], y[0], y[1]));
    }
    let context = dir.path().join("context.csv");
    std::fs::write(&context, csv).unwrap();

    // `predict` from the model and the initial state (0.5, -0.2), with the context in the file
    // `context` and further arguments `rest`.
    let predict = |context: &Path, rest: &[&str]| {
        let mut args = vec![
            "predict",
            "--model",
            model.to_str().unwrap(),
            "--context",
            context.to_str().unwrap(),
            "--x0",
            "0.5,-0.2",
        ];
        args.extend_from_slice(rest);
        lilad(&args)
    };
    let out = predict(&context, &["--steps", "30", "--format", "json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let prediction: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(prediction["method"], "lilad");
    assert_eq!(prediction["states"].as_array().unwrap().len(), 31);
    assert_eq!(prediction["gamma"].as_array().unwrap().len(), 30);
    assert_eq!(prediction["certificate"]["decrease_holds"], true);
    // V decreases by beta at every step of the certified rollout.
    let v: Vec<f64> = prediction["lyapunov"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(v.windows(2).all(|w| w[1] <= 0.995 * w[0] + 1e-9), "{v:?}");
    assert_eq!(prediction["certificate"]["precision"], "f32");

    // The same rollout with its certificate on V in f64, the f32 one beside it.
    let out = predict(
        &context,
        &["--steps", "30", "--format", "json", "--recheck", "f64"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let rechecked: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rechecked["states"], prediction["states"]);
    assert_eq!(rechecked["certificate"]["precision"], "f64");
    assert_eq!(rechecked["f32_certificate"], prediction["certificate"]);
    assert_eq!(rechecked["certificate"]["decrease_holds"], true);
    let v64 = rechecked["lyapunov_f64"].as_array().unwrap();
    assert_eq!(v64.len(), 31);
    for (a, b) in v64.iter().zip(&v) {
        let a = a.as_f64().unwrap();
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "f64 {a}, f32 {b}");
    }
    assert!(
        stderr(&out).contains("certificate (V in f64"),
        "{}",
        stderr(&out)
    );
    let out = predict(&context, &["--steps", "3", "--recheck", "f16"]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("expected `f32` or `f64`"),
        "{}",
        stderr(&out)
    );

    // Three steps with the context in `wrong`.
    let wrong = dir.path().join("wrong.csv");
    let predict_with_wrong_context = || predict(&wrong, &["--steps", "3"]);

    // A three-dimensional context for a two-dimensional model.
    std::fs::write(&wrong, "1,2,3,4,5,6\n0.1,0.2,0.3,0.4,0.5,0.6\n").unwrap();
    let out = predict_with_wrong_context();
    assert!(!out.status.success());
    let message = stderr(&out);
    assert!(
        message.contains("wrong.csv")
            && message.contains("3-dimensional")
            && message.contains("takes 2"),
        "{message}"
    );
    assert!(!message.contains("panicked"), "{message}");

    // Non-finite values in the context are named by row and column.
    std::fs::write(&wrong, "0.1,0.2,0.3,NaN\n").unwrap();
    let out = predict_with_wrong_context();
    let message = stderr(&out);
    assert!(
        !out.status.success() && message.contains("line 1, column 4"),
        "{message}"
    );

    batch_predictions_are_single_ones_and_bad_batch_files_are_named(&model, &context, &prediction);
    batch::initial_states_past_f32_are_named_by_file_row_and_column(&model, &context);
    batch::steps_past_what_can_be_held_are_refused_naming_steps(&model, &context);
    batch::the_arrays_of_a_batch_are_replaced_together_or_not_at_all(&model, &context);
    batch::an_interrupted_batch_leaves_no_partial_file_and_the_old_set(&model, &context);
    batch::a_long_horizon_cuts_the_chunk_and_keeps_every_bit(&model, &context);
}

/// `predict --x0-file`: every rollout is the one `--x0` gives, in any chunks, and a bad file
/// of initial states is an error naming the file, the row and the column.
fn batch_predictions_are_single_ones_and_bad_batch_files_are_named(
    model: &Path,
    context: &Path,
    single: &serde_json::Value,
) {
    use ndarray::{Array1, Array2, Array3};
    let dir = tempfile::tempdir().unwrap();
    let file = |name: &str| dir.path().join(name);
    let path = |name: &str| file(name).to_str().unwrap().to_owned();
    // Five initial states, the single prediction's (0.5, -0.2) third.
    let x0 = [[0.1, 0.0], [-0.4, 0.3], [0.5, -0.2], [1.0, 1.0], [0.0, 0.0]];
    let mut csv = String::from("theta,theta_dot\n");
    for x in &x0 {
        csv.push_str(&format!("{},{}\n", x[0], x[1]));
    }
    std::fs::write(file("x0.csv"), csv).unwrap();
    let npy = Array2::from_shape_fn((5, 2), |(i, j)| x0[i][j]);
    ndarray_npy::write_npy(file("x0.npy"), &npy).unwrap();
    let batch = |x0_file: &str, rest: &[&str]| {
        let mut args = vec![
            "predict",
            "--model",
            model.to_str().unwrap(),
            "--context",
            context.to_str().unwrap(),
            "--x0-file",
            x0_file,
            "--steps",
            "30",
        ];
        args.extend_from_slice(rest);
        lilad(&args)
    };
    let (out, gamma, lyapunov) = (path("out.npy"), path("gamma.npy"), path("v.npy"));
    let run = batch(
        &path("x0.csv"),
        &[
            "--out",
            &out,
            "--gamma-out",
            &gamma,
            "--lyapunov-out",
            &lyapunov,
            "--chunk",
            "2",
        ],
    );
    assert!(run.status.success(), "{}", stderr(&run));
    let summary: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(summary["states"], 5);
    assert_eq!(summary["certificates"]["held"], 5);
    assert_eq!(summary["certificates"]["failed"], 0);
    let states: Array3<f64> = ndarray_npy::read_npy(&out).unwrap();
    let gammas: Array2<f64> = ndarray_npy::read_npy(&gamma).unwrap();
    let values: Array2<f64> = ndarray_npy::read_npy(&lyapunov).unwrap();
    assert_eq!(states.shape(), [5, 31, 2]);
    assert_eq!(gammas.shape(), [5, 30]);
    assert_eq!(values.shape(), [5, 31]);
    // The third rollout is the single prediction's, bit for bit.
    let column = |key: &str| -> Array1<f64> {
        single[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let single_states: Vec<f64> = single["states"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| s.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    assert_eq!(
        states
            .slice(ndarray::s![2, .., ..])
            .iter()
            .copied()
            .collect::<Vec<_>>(),
        single_states
    );
    assert_eq!(gammas.row(2), column("gamma"));
    // V is f32, written to the JSON in its shortest f32 form.
    assert_eq!(
        values.row(2).mapv(|v| v as f32),
        column("lyapunov").mapv(|v| v as f32)
    );
    // The origin stays put.
    assert!(
        states
            .slice(ndarray::s![4, .., ..])
            .iter()
            .all(|&v| v == 0.0)
    );
    // Another chunk size and the .npy file give the same arrays.
    let again = batch(
        &path("x0.npy"),
        &["--out", &path("again.npy"), "--chunk", "5"],
    );
    assert!(again.status.success(), "{}", stderr(&again));
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(file("again.npy")).unwrap()
    );

    // Bad files: each an error naming the file and what is wrong, never a panic.
    let refused = |name: &str, contents: Option<&str>, rest: &[&str], expected: &[&str]| {
        if let Some(contents) = contents {
            std::fs::write(file(name), contents).unwrap();
        }
        let out = batch(&path(name), rest);
        let message = stderr(&out);
        assert!(!out.status.success(), "{name} was accepted");
        assert!(!message.contains("panicked"), "{message}");
        for part in expected {
            assert!(message.contains(part), "{name}: `{part}` not in: {message}");
        }
    };
    let to = ["--out", &path("never.npy")];
    refused(
        "wide.csv",
        Some("1,2,3\n4,5,6\n"),
        &to,
        &["wide.csv", "3 columns", "have 2"],
    );
    refused(
        "nan.csv",
        Some("0.1,0.2\n0.3,NaN\n"),
        &to,
        &["nan.csv", "line 2, column 2"],
    );
    refused(
        "empty.csv",
        Some(""),
        &to,
        &["empty.csv", "no initial states"],
    );
    refused(
        "ragged.csv",
        Some("0.1,0.2\n0.3\n"),
        &to,
        &["ragged.csv", "line 2"],
    );
    ndarray_npy::write_npy(file("cube.npy"), &Array3::<f64>::zeros((2, 2, 2))).unwrap();
    refused(
        "cube.npy",
        None,
        &to,
        &["cube.npy", "3-dimensional array", "[states, 2]"],
    );
    let nan = Array2::from_shape_vec((2, 2), vec![0.1, 0.2, f64::NAN, 0.0]).unwrap();
    ndarray_npy::write_npy(file("nan.npy"), &nan).unwrap();
    refused(
        "nan.npy",
        None,
        &to,
        &[
            "nan.npy",
            "row 2, column 1 (1-based; x0[1, 0] in NumPy)",
            "NaN",
        ],
    );
    refused("x0.csv", None, &[], &["--out FILE.npy"]);
    assert!(!file("never.npy").exists());
}

#[test]
fn train_rejects_a_config_file_with_a_misspelt_field() {
    let dir = tempfile::tempdir().unwrap();
    let out = lilad(&[
        "train",
        "--system",
        "sp",
        "--method",
        "icl",
        "--profile",
        "smoke",
        "--print-config",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout)
        .unwrap()
        .replace("batch_tasks", "batch_task");
    let config = dir.path().join("bad.toml");
    std::fs::write(&config, text).unwrap();
    let out = lilad(&[
        "train",
        "--system",
        "sp",
        "--method",
        "icl",
        "--config",
        config.to_str().unwrap(),
        "--out",
        dir.path().join("run").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let message = stderr(&out);
    assert!(
        message.contains("bad.toml") && message.contains("batch_task"),
        "{message}"
    );
}

#[test]
fn a_rerun_reuses_the_cached_models_gives_the_same_table_and_keeps_training_times() {
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "reproduce-table1",
        "--profile",
        "smoke",
        "--systems",
        "sp",
        "--methods",
        "icl,maml,stable-linear",
        "--out",
        dir.path().to_str().unwrap(),
        "--skip-stress",
    ];
    let root = dir.path().join("smoke");
    let manifest = || -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(root.join("manifest.json")).unwrap()).unwrap()
    };
    let first = lilad(&args);
    assert!(first.status.success(), "{}", stderr(&first));
    let table = std::fs::read_to_string(root.join("table1.csv")).unwrap();
    let trained = manifest();
    let model = &trained["models"][0];
    assert_eq!(model["method"], "icl");
    assert_eq!(model["reused"], false);
    assert_eq!(trained["models"][1]["method"], "maml");
    assert_eq!(trained["models"][1]["reused"], false);
    let seconds = model["training_seconds"].as_f64().unwrap();
    assert!(seconds > 0.0, "{model}");

    let second = lilad(&args);
    assert!(second.status.success(), "{}", stderr(&second));
    let rerun = manifest();
    let model = &rerun["models"][0];
    assert_eq!(model["reused"], true);
    assert_eq!(
        rerun["models"][1]["reused"], true,
        "the cached MAML is loaded"
    );
    // Written with millisecond precision beside the model, read back as written.
    assert!(
        (model["training_seconds"].as_f64().unwrap() - seconds).abs() < 1e-3,
        "{model}"
    );
    assert_eq!(
        std::fs::read_to_string(root.join("table1.csv")).unwrap(),
        table,
        "a cached rerun must give the same numbers"
    );
}

#[test]
fn the_table_is_the_same_whatever_number_of_models_train_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let run = |jobs: &str| {
        let out_dir = dir.path().join(format!("jobs-{jobs}"));
        let out = lilad(&[
            "reproduce-table1",
            "--profile",
            "smoke",
            "--systems",
            "sp,dp",
            "--jobs",
            jobs,
            "--out",
            out_dir.to_str().unwrap(),
            "--quiet",
            "--skip-stress",
        ]);
        assert!(out.status.success(), "--jobs {jobs}: {}", stderr(&out));
        let root = out_dir.join("smoke");
        let manifest: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(root.join("manifest.json")).unwrap())
                .unwrap();
        let models: Vec<String> = manifest["models"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| {
                format!(
                    "{}-{}",
                    m["system"].as_str().unwrap(),
                    m["method"].as_str().unwrap()
                )
            })
            .collect();
        (std::fs::read(root.join("table1.json")).unwrap(), models)
    };
    // One model at a time, the systems one after the other; then three at once, on threads
    // of their own, the two systems' trainings mixed.
    let (one_at_a_time, models) = run("1");
    let (side_by_side, models_side_by_side) = run("3");
    assert!(
        one_at_a_time == side_by_side,
        "the trainings side by side changed table1.json"
    );
    // The manifest lists the models in the systems' order whichever finished first.
    let expected: Vec<String> = ["sp", "dp"]
        .iter()
        .flat_map(|s| ["icl", "icl-matched", "lilad", "maml", "cvar"].map(|m| format!("{s}-{m}")))
        .collect();
    assert_eq!(models, expected);
    assert_eq!(models_side_by_side, expected);

    let out = lilad(&[
        "reproduce-table1",
        "--jobs",
        "0",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--jobs"), "{}", stderr(&out));
}

/// Runs lilad with stderr going to the file `log`, as `lilad ... 2> log` does; returns
/// whether it succeeded, its stdout and the log.
fn lilad_logged(args: &[&str], log: &Path) -> (bool, String, String) {
    let file = std::fs::File::create(log).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_lilad"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(file)
        .output()
        .expect("lilad runs");
    let text = std::fs::read_to_string(log).unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        text,
    )
}

/// Whether `line` starts with a `[hh:mm:ssZ] ` time stamp.
fn is_stamped(line: &str) -> bool {
    let b = line.as_bytes();
    b.len() > 12
        && b[0] == b'['
        && b[9] == b'Z'
        && b[10] == b']'
        && b[11] == b' '
        && [1, 2, 4, 5, 7, 8].iter().all(|&i| b[i].is_ascii_digit())
        && b[3] == b':'
        && b[6] == b':'
}

/// The progress lines of a log: time-stamped, never a bar's control characters.
fn progress_lines(log: &str) -> Vec<&str> {
    assert!(!log.contains('\x1b') && !log.contains('\r'), "{log}");
    log.lines().filter(|l| is_stamped(l)).collect()
}

#[test]
fn training_into_a_log_file_prints_stage_and_step_lines_and_quiet_prints_none() {
    let dir = tempfile::tempdir().unwrap();
    let pools = dir.path().join("pools");
    let log = dir.path().join("train.log");
    let train = |out: &str, extra: &[&str]| {
        let out = dir.path().join(out);
        let mut args = vec![
            "train",
            "--system",
            "sp",
            "--method",
            "icl",
            "--profile",
            "smoke",
            "--out",
            out.to_str().unwrap(),
            "--pools",
            pools.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        lilad_logged(&args, &log)
    };

    let (ok, stdout, text) = train("run", &["--log-every", "5"]);
    assert!(ok, "{text}");
    assert!(stdout.is_empty(), "{stdout}");
    let lines = progress_lines(&text);
    let has = |needle: &str| lines.iter().any(|l| l.contains(needle));
    for needle in [
        "] sp: pool started",
        "] sp: generating pool ",
        "] sp: pool done in ",
        "] sp-icl: 20 steps started",
    ] {
        assert!(has(needle), "no `{needle}` in\n{text}");
    }
    // A line every 5 steps (10 and 20 are also validation steps), each with the step, the
    // losses and the rate.
    let steps: Vec<&&str> = lines
        .iter()
        .filter(|l| l.contains("] sp-icl step "))
        .collect();
    let numbers: Vec<&str> = steps
        .iter()
        .map(|l| l.split("step ").nth(1).unwrap().split(' ').next().unwrap())
        .collect();
    assert_eq!(numbers, ["5/20", "10/20", "15/20", "20/20"], "{text}");
    for line in &steps {
        assert!(
            line.contains(" G loss ") && line.contains(" data ") && line.contains(" steps/s"),
            "{line}"
        );
    }
    assert!(
        steps[1].contains("| val ") && steps[3].contains("done in"),
        "{text}"
    );
    assert!(
        text.lines()
            .last()
            .unwrap()
            .starts_with("trained icl on sp in "),
        "{text}"
    );

    // A pool cut to 300 bytes is rejected, named with the reason, and generated again; with
    // --quiet that warning and the final line are all there is.
    let pool = std::fs::read_dir(&pools)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "pool"))
        .unwrap();
    let bytes = std::fs::read(&pool).unwrap();
    std::fs::write(&pool, &bytes[..300]).unwrap();
    let (ok, stdout, text) = train("quiet", &["--quiet"]);
    assert!(ok, "{text}");
    assert!(stdout.is_empty(), "{stdout}");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2, "{text}");
    let warning = lines[0];
    assert!(
        warning.starts_with("warning: rejected the cached pool ")
            && warning.contains(pool.to_str().unwrap())
            && warning.contains("300")
            && warning.ends_with("; generating it again"),
        "{warning}"
    );
    assert!(lines[1].starts_with("trained icl on sp in "), "{text}");
    assert_eq!(
        std::fs::read(&pool).unwrap(),
        bytes,
        "the pool is generated again"
    );
}

#[test]
fn reproducing_into_a_log_file_prints_a_line_per_stage() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("run.log");
    let args = [
        "reproduce-table1",
        "--profile",
        "smoke",
        "--systems",
        "sp",
        "--methods",
        "icl,lilad",
        "--out",
        dir.path().to_str().unwrap(),
    ];
    let (ok, stdout, text) = lilad_logged(&args, &log);
    assert!(ok, "{text}");
    assert!(stdout.contains("MAE"), "the table on stdout: {stdout}");
    let lines = progress_lines(&text);
    let has = |needle: &str| lines.iter().any(|l| l.contains(needle));
    for stage in [
        "pool",
        "train icl",
        "train lilad",
        "evaluate lilad",
        "stress lilad",
        "figures",
    ] {
        assert!(
            has(&format!("] sp: {stage} started")),
            "no {stage} start in\n{text}"
        );
        assert!(
            has(&format!("] sp: {stage} done in ")),
            "no {stage} end in\n{text}"
        );
    }
    // LILAD's 12 steps (5 of V on ICL's G, 7 of the alternation), and up to 10 of the V fit, which ends the run when it meets its
    // target: either way the last line says the run is done.
    assert!(
        (12..=22).any(|n| has(&format!("] sp-lilad step {n}/{n} "))),
        "no end of sp-lilad in\n{text}"
    );
    for needle in [
        "] table 1: 2/2 methods evaluated",
        "] figure 1: ",
        "] figure 3: ",
    ] {
        assert!(has(needle), "no `{needle}` in\n{text}");
    }

    let (ok, quiet_stdout, text) = lilad_logged(&[&args[..], &["--quiet"]].concat(), &log);
    assert!(ok, "{text}");
    assert_eq!(quiet_stdout, stdout, "--quiet keeps the table");
    assert!(progress_lines(&text).is_empty(), "{text}");
    assert!(
        !text.contains(" step ") && !text.contains("started"),
        "{text}"
    );
}

#[test]
fn a_corrupted_cached_model_is_named_and_trained_again() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("run.log");
    let args = [
        "reproduce-table1",
        "--profile",
        "smoke",
        "--systems",
        "sp",
        "--methods",
        "icl,maml",
        "--out",
        dir.path().to_str().unwrap(),
        "--quiet",
        "--skip-stress",
    ];
    let (ok, _, text) = lilad_logged(&args, &log);
    assert!(ok, "{text}");
    let models = dir.path().join("smoke").join("models");
    let entry = |method: &str| {
        std::fs::read_dir(&models)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                name.starts_with(&format!("sp-{method}-")) && !name.ends_with(".tmp")
            })
            .unwrap()
    };
    let (icl, maml) = (entry("icl"), entry("maml"));
    std::fs::write(icl.join("model").join("trained.json"), "{\"meth").unwrap();
    std::fs::write(maml.join("model.bpk"), b"torn").unwrap();

    let (ok, _, text) = lilad_logged(&args, &log);
    assert!(ok, "{text}");
    for (dir, why) in [(&icl, "trained.json"), (&maml, "model.bpk")] {
        let prefix = format!("warning: rejected the cached model {}: ", dir.display());
        let line = text.lines().find(|l| l.starts_with(&prefix));
        let line = line.unwrap_or_else(|| panic!("no `{prefix}` in\n{text}"));
        assert!(
            line.contains(why) && line.ends_with("; training it again"),
            "{line}"
        );
    }
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("smoke").join("manifest.json")).unwrap(),
    )
    .unwrap();
    for model in manifest["models"].as_array().unwrap() {
        assert_eq!(model["reused"], false, "{model}");
    }
    // Trained again, the entries load on the next run.
    let (ok, _, text) = lilad_logged(&args, &log);
    assert!(ok && !text.contains("warning"), "{text}");
}

/// A smoke run of ICL, LILAD and stable-linear on `sp` into `dir`, without the stress sweep.
fn smoke_sp_args(dir: &Path) -> Vec<&str> {
    vec![
        "reproduce-table1",
        "--profile",
        "smoke",
        "--systems",
        "sp",
        "--methods",
        "icl,icl-matched,lilad,stable-linear",
        "--out",
        dir.to_str().unwrap(),
        "--skip-stress",
    ]
}

/// The tables of a smoke run of `sp` in `dir` with `extra` arguments: `table1.md`, `table1.json`
/// and the manifest.
fn smoke_sp(dir: &Path, extra: &[&str]) -> (String, serde_json::Value, serde_json::Value) {
    let mut args = smoke_sp_args(dir);
    args.push("--quiet");
    args.extend_from_slice(extra);
    let out = lilad(&args);
    assert!(out.status.success(), "{extra:?}: {}", stderr(&out));
    let root = dir.join("smoke");
    let read = |name: &str| std::fs::read_to_string(root.join(name)).unwrap();
    (
        read("table1.md"),
        serde_json::from_str(&read("table1.json")).unwrap(),
        serde_json::from_str(&read("manifest.json")).unwrap(),
    )
}

#[test]
fn one_seed_is_the_default_table_and_more_seeds_reuse_the_first_seeds_models() {
    let dir = tempfile::tempdir().unwrap();
    let (table, json, _) = smoke_sp(dir.path(), &[]);
    let other = tempfile::tempdir().unwrap();
    let (one_seed, one_seed_json, _) = smoke_sp(other.path(), &["--seeds", "1"]);
    assert_eq!(one_seed, table, "--seeds 1 is the default table");
    assert_eq!(one_seed_json, json);
    assert!(
        !table.contains("(seeds "),
        "one seed has no spread: {table}"
    );
    assert!(table.contains("| LILAD vs ICL (matched) |"), "{table}");
    assert!(!table.contains("| LILAD vs ICL (short) |"), "{table}");

    // Three seeds in the first run's directory: seed 1's models come from its cache.
    let (three, json3, manifest) = smoke_sp(dir.path(), &["--seeds", "3"]);
    for model in manifest["models"].as_array().unwrap() {
        let first = model["seed"] == 1;
        assert_eq!(model["reused"], first, "{model}");
    }
    let methods: Vec<(String, u64)> = manifest["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m["method"].as_str().unwrap().to_string(),
                m["seed"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        methods,
        [1, 2, 3]
            .into_iter()
            .flat_map(|s| ["icl", "icl-matched", "lilad"].map(|m| (m.to_string(), s)))
            .collect::<Vec<_>>()
    );
    let system = &json3["systems"][0];
    for method in [
        "icl",
        "icl-matched",
        "lilad",
        "lilad-uncertified",
        "stable-linear",
    ] {
        let seeds = system["evaluations"][method].as_array().unwrap();
        assert_eq!(seeds.len(), 3, "{method}");
        assert_eq!(
            seeds[0], json["systems"][0]["evaluations"][method][0],
            "{method}: seed 1's rollouts are those of the one-seed run"
        );
    }
    assert_ne!(
        system["evaluations"]["icl"][1], system["evaluations"]["icl"][0],
        "another seed trains another model"
    );
    // The tables show the spread between seeds, and the comparisons resample them.
    assert!(three.contains("(seeds "), "{three}");
    assert!(
        three.contains("5 test tasks and 3 training seeds"),
        "{three}"
    );
    let comparison = &system["comparisons"][0];
    assert_eq!(comparison["seeds"], 3);
    assert_eq!(comparison["tasks"], 5);
}

#[test]
fn more_test_tasks_widen_the_protocol_and_reuse_the_models() {
    let dir = tempfile::tempdir().unwrap();
    smoke_sp(dir.path(), &[]);
    let (table, json, manifest) = smoke_sp(dir.path(), &["--test-tasks", "7"]);
    for model in manifest["models"].as_array().unwrap() {
        assert_eq!(model["reused"], true, "{model}");
    }
    let rollouts = json["systems"][0]["evaluations"]["icl"][0]["rollouts"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(rollouts, 7 * 4);
    assert!(
        table.contains("| SP | 0.1 | 28/28 |") || table.contains("/28 |"),
        "{table}"
    );
    assert!(table.contains("resamples the 7 test tasks"), "{table}");
}

#[test]
fn bad_seed_and_task_counts_name_their_flag() {
    for (flag, value) in [("--seeds", "0"), ("--test-tasks", "0"), ("--seeds", "two")] {
        let out = lilad(&["reproduce-table1", "--profile", "smoke", flag, value]);
        assert!(!out.status.success(), "{flag} {value}");
        let message = stderr(&out);
        assert!(message.contains(flag), "{flag} {value}: {message}");
    }
    let out = lilad(&["stress", "--profile", "smoke", "--skip-stress"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--skip-stress"), "{}", stderr(&out));
}

#[test]
fn stress_writes_its_tables_and_figure_3() {
    let dir = tempfile::tempdir().unwrap();
    let out = lilad(&[
        "stress",
        "--profile",
        "smoke",
        "--systems",
        "sp",
        "--methods",
        "icl,lilad",
        "--out",
        dir.path().to_str().unwrap(),
        "--quiet",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let root = dir.path().join("smoke");
    let md = std::fs::read_to_string(root.join("stress.md")).unwrap();
    assert_eq!(
        String::from_utf8_lossy(&out.stdout),
        md,
        "the sweep on stdout is stress.md"
    );
    assert!(
        md.contains("## SP: 3200 steps, a base context of 16 pairs, 1 seed"),
        "{md}"
    );
    for row in [
        "| scale | x5 |",
        "| context pairs | 4 |",
        "| context pairs | 16 |",
        "| context noise | 10% |",
    ] {
        assert!(md.contains(row), "no {row} in {md}");
    }
    assert!(md.contains("every certificate held"), "{md}");
    // No table run: no table, and the sweep's own manifest.
    assert!(!root.join("table1.md").exists());
    assert!(root.join("stress-manifest.json").is_file());
    let csv = std::fs::read_to_string(root.join("stress.csv")).unwrap();
    // Header, then 3 methods (ICL, LILAD, its G) x (4 scales + 3 lengths, the smoke model's
    // 16 pairs among them, + 4 noise levels).
    assert_eq!(csv.lines().count(), 1 + 3 * 11, "{csv}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("stress.json")).unwrap()).unwrap();
    let cells = json["systems"][0]["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 11);
    assert_eq!(cells[0]["methods"]["lilad"]["rollouts"], 20);
    let png = image::open(root.join("figures").join("figure3.png")).unwrap();
    assert!(png.width() > 1000 && png.height() > 300);
}

/// The installed command knows nothing of the checkout it was built from: run from an empty
/// directory elsewhere, it finds its systems and the paper's table compiled in, and writes
/// under the working directory.
#[test]
fn lilad_runs_from_a_directory_outside_the_workspace() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_lilad"))
        .args([
            "reproduce-table1",
            "--profile",
            "smoke",
            "--systems",
            "sp",
            "--methods",
            "icl,lilad,stable-linear",
            "--skip-stress",
            "--quiet",
        ])
        .current_dir(dir.path())
        .output()
        .expect("lilad runs");
    assert!(out.status.success(), "{}", stderr(&out));
    let table = std::fs::read_to_string(dir.path().join("results/smoke/table1.md")).unwrap();
    assert!(table.contains("| SP | 2 | MAE |"), "{table}");
    assert!(table.contains("(paper 0.018 ± 0.068)"), "{table}");
    assert!(dir.path().join("results/pools").is_dir());
}

/// Two runs started at once on one new results directory: both finish, each model is trained
/// once (the other process waits for it and loads it), and the table is that of a run alone.
#[test]
fn two_runs_on_one_results_directory_both_finish_with_the_table_of_a_run_alone() {
    let alone = tempfile::tempdir().unwrap();
    let (table_alone, json_alone, _) = smoke_sp(alone.path(), &[]);

    let shared = tempfile::tempdir().unwrap();
    let args = smoke_sp_args(shared.path());
    let spawn = || {
        Command::new(env!("CARGO_BIN_EXE_lilad"))
            .args(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("lilad starts")
    };
    let (first, second) = (spawn(), spawn());
    for out in [
        first.wait_with_output().unwrap(),
        second.wait_with_output().unwrap(),
    ] {
        let err = stderr(&out);
        assert!(out.status.success(), "{err}");
        assert!(
            !err.contains("rejected"),
            "a run took the other's model for torn: {err}"
        );
    }
    let root = shared.path().join("smoke");
    let table = std::fs::read_to_string(root.join("table1.md")).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("table1.json")).unwrap()).unwrap();
    assert_eq!(table, table_alone);
    assert_eq!(json, json_alone);
    // No torn entry left behind: every model directory holds a finished model.
    for entry in std::fs::read_dir(root.join("models")).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            assert!(
                path.join("model").is_dir() || path.join("config.json").is_file(),
                "{}",
                path.display()
            );
        }
    }
}
