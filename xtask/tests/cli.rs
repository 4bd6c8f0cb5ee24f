//! The command line as a user meets it: outputs and error messages.

use std::process::{Command, Output};

fn xtask(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(args)
        .output()
        .expect("xtask runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn simulate_writes_json_with_steps_plus_one_states() {
    let out = xtask(&[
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
    let out = xtask(&[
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
        let out = xtask(&[&["simulate"], args].concat());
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
    let sp = include_str!("../../data/systems/sp.toml").replace("dt = 0.5", "dt = -1.0");
    std::fs::write(&file, sp).unwrap();
    let out = xtask(&[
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
    let out = xtask(&[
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
    let out = xtask(&["systems", "--draws", "200", "--json"]);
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
fn fit_stable_linear_reads_a_csv_and_prints_json() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("pairs.csv");
    // y = 2 x: unstable, so the fit is the clipped map 0.9 I.
    std::fs::write(
        &file,
        "x1,x2,y1,y2\n# a comment\n1,0,2,0\n0,1,0,2\n1,1,2,2\n",
    )
    .unwrap();
    let out = xtask(&[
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
    let out = xtask(&["fit-stable-linear", "--pairs", file.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("pairs.csv: row 2, column 4: `oops` is not a finite number"),
        "{}",
        stderr(&out)
    );
}
