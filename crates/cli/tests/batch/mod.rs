//! `predict --x0-file`'s inputs and outputs against a trained model: initial states checked
//! before any work, `--steps` refused where it cannot be held, the arrays written as one unit,
//! an interruption that leaves no temporary, chunks cut for long horizons without changing a
//! bit, and ICL's divergences counted.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use ndarray::{Array2, Array3};

use crate::common::{lilad, stderr};

/// `predict` of a model under a context, into a folder of its own.
pub struct Batch {
    model: PathBuf,
    context: PathBuf,
    dir: tempfile::TempDir,
}

impl Batch {
    pub fn new(model: &Path, context: &Path) -> Self {
        Self {
            model: model.to_owned(),
            context: context.to_owned(),
            dir: tempfile::tempdir().unwrap(),
        }
    }

    /// `name` in the folder, as a string.
    fn path(&self, name: &str) -> String {
        self.dir.path().join(name).to_str().unwrap().to_owned()
    }

    /// The arguments of `predict --x0-file x0 --steps steps` and `rest`.
    fn args<'a>(&'a self, x0: &'a str, steps: &'a str, rest: &[&'a str]) -> Vec<&'a str> {
        let mut args = vec![
            "predict",
            "--model",
            self.model.to_str().unwrap(),
            "--context",
            self.context.to_str().unwrap(),
            "--x0-file",
            x0,
            "--steps",
            steps,
        ];
        args.extend_from_slice(rest);
        args
    }

    fn run(&self, x0: &str, steps: &str, rest: &[&str]) -> Output {
        lilad(&self.args(x0, steps, rest))
    }

    /// The files in the folder, sorted, hidden ones (the temporaries) included.
    fn files(&self) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(self.dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    /// Writes `states` (`[S, 2]`) as a float64 `.npy` file `name`.
    fn write_npy(&self, name: &str, states: &[[f64; 2]]) -> String {
        let array = Array2::from_shape_fn((states.len(), 2), |(i, j)| states[i][j]);
        ndarray_npy::write_npy(self.path(name), &array).unwrap();
        self.path(name)
    }
}

/// A run that failed with every one of `parts` in its message, and no panic.
fn refused(out: &Output, parts: &[&str]) -> String {
    let message = stderr(out);
    assert!(!out.status.success(), "accepted: {message}");
    assert!(!message.contains("panicked"), "{message}");
    for part in parts {
        assert!(message.contains(part), "`{part}` not in: {message}");
    }
    message
}

/// `n` states on a ring of radius 0.1 to 1 around the origin.
fn states(n: usize) -> Vec<[f64; 2]> {
    (0..n)
        .map(|i| {
            let (r, a) = (0.1 + 0.9 * (i % 7) as f64 / 6.0, i as f64 * 0.7);
            [r * a.cos(), r * a.sin()]
        })
        .collect()
}

/// A value past `f32` in row 4, column 2 of a `.npy` and of a CSV file (line 5, under a
/// header), and in `--x0`: each refused before any work, naming the file, the row and the
/// column, and nothing written.
pub fn initial_states_past_f32_are_named_by_file_row_and_column(model: &Path, context: &Path) {
    let batch = Batch::new(model, context);
    let mut x0 = states(6);
    x0[3][1] = 1e39;
    let npy = batch.write_npy("x0.npy", &x0);
    let out = batch.path("out.npy");
    let message = refused(
        &batch.run(&npy, "5", &["--out", &out]),
        &["x0.npy", "row 4, column 2", "x0[3, 1]", "1e39", "float32"],
    );
    assert!(!message.contains("value 26 is not finite"), "{message}");
    let mut csv = String::from("theta,theta_dot\n");
    for x in &x0 {
        csv.push_str(&format!("{},{}\n", x[0], x[1]));
    }
    std::fs::write(batch.path("x0.csv"), csv).unwrap();
    refused(
        &batch.run(&batch.path("x0.csv"), "5", &["--out", &out]),
        &[
            "x0.csv",
            "line 5, column 2 (`theta_dot`)",
            "header",
            "1e39",
            "float32",
        ],
    );
    let single = lilad(&[
        "predict",
        "--model",
        model.to_str().unwrap(),
        "--context",
        context.to_str().unwrap(),
        "--x0",
        "0.1,-1e39",
        "--steps",
        "5",
    ]);
    refused(&single, &["--x0: value 2", "float32"]);
    assert_eq!(batch.files(), ["x0.csv", "x0.npy"]);
}

/// A `--steps` whose `steps + 1` overflows, or whose rollout cannot be held, is refused
/// naming `--steps`, with `--x0` and with `--x0-file`, before any file is made.
pub fn steps_past_what_can_be_held_are_refused_naming_steps(model: &Path, context: &Path) {
    let batch = Batch::new(model, context);
    let npy = batch.write_npy("x0.npy", &states(3));
    let out = batch.path("out.npy");
    for steps in ["18446744073709551615", "1000000000000000"] {
        refused(
            &batch.run(&npy, steps, &["--out", &out]),
            &["--steps", steps],
        );
        let single = lilad(&[
            "predict",
            "--model",
            model.to_str().unwrap(),
            "--context",
            context.to_str().unwrap(),
            "--x0",
            "0.1,0.2",
            "--steps",
            steps,
        ]);
        refused(&single, &["--steps", steps]);
    }
    assert_eq!(batch.files(), ["x0.npy"]);
}

/// The arrays are one unit: a `--gamma-out` that cannot be written is refused before any
/// work, leaving the old `--out` as it was (never a new `--out` beside an old `--gamma-out`),
/// and a later run replaces the whole set.
pub fn the_arrays_of_a_batch_are_replaced_together_or_not_at_all(model: &Path, context: &Path) {
    let batch = Batch::new(model, context);
    let (out, gamma, v) = (
        batch.path("out.npy"),
        batch.path("gamma.npy"),
        batch.path("v.npy"),
    );
    let old = batch.write_npy("old.npy", &states(4));
    let first = batch.run(
        &old,
        "6",
        &["--out", &out, "--gamma-out", &gamma, "--lyapunov-out", &v],
    );
    assert!(first.status.success(), "{}", stderr(&first));
    let read = |path: &str| std::fs::read(path).unwrap();
    let (old_out, old_gamma) = (read(&out), read(&gamma));
    let new = batch.write_npy("new.npy", &states(5));
    // `--gamma-out` a folder: refused naming it; the old set untouched.
    std::fs::create_dir(batch.path("folder.npy")).unwrap();
    let folder = batch.path("folder.npy");
    refused(
        &batch.run(&new, "6", &["--out", &out, "--gamma-out", &folder]),
        &["--gamma-out", "folder.npy", "is a folder"],
    );
    refused(
        &batch.run(&new, "6", &["--out", &out, "--gamma-out", &out]),
        &["--gamma-out and --out", "out.npy"],
    );
    assert_eq!(
        (read(&out), read(&gamma)),
        (old_out.clone(), old_gamma.clone())
    );
    // The next run replaces the set whole.
    let second = batch.run(
        &new,
        "6",
        &["--out", &out, "--gamma-out", &gamma, "--lyapunov-out", &v],
    );
    assert!(second.status.success(), "{}", stderr(&second));
    let states: Array3<f64> = ndarray_npy::read_npy(&out).unwrap();
    let gammas: Array2<f64> = ndarray_npy::read_npy(&gamma).unwrap();
    let values: Array2<f64> = ndarray_npy::read_npy(&v).unwrap();
    assert_eq!(
        (states.shape(), gammas.shape(), values.shape()),
        (&[5, 7, 2][..], &[5, 6][..], &[5, 7][..])
    );
    assert_eq!(
        batch.files(),
        [
            "folder.npy",
            "gamma.npy",
            "new.npy",
            "old.npy",
            "out.npy",
            "v.npy"
        ]
    );
}

/// SIGINT after the first chunk's progress line: the run exits non-zero saying so, leaves no
/// `.partial` file, and the set of an earlier run is as it was.
pub fn an_interrupted_batch_leaves_no_partial_file_and_the_old_set(model: &Path, context: &Path) {
    let batch = Batch::new(model, context);
    let (out, gamma) = (batch.path("out.npy"), batch.path("gamma.npy"));
    let x0 = batch.write_npy("x0.npy", &states(400));
    let small = batch.write_npy("small.npy", &states(2));
    let first = batch.run(&small, "20", &["--out", &out, "--gamma-out", &gamma]);
    assert!(first.status.success(), "{}", stderr(&first));
    let before = (std::fs::read(&out).unwrap(), std::fs::read(&gamma).unwrap());
    let mut child = Command::new(env!("CARGO_BIN_EXE_lilad"))
        .args(batch.args(
            &x0,
            "20",
            &["--out", &out, "--gamma-out", &gamma, "--chunk", "1"],
        ))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    for line in lines.by_ref() {
        let line = line.unwrap();
        let progress = line.starts_with("rolled out 1 of 400");
        seen.push(line);
        if progress {
            break;
        }
    }
    assert!(
        seen.last().is_some_and(|l| l.starts_with("rolled out")),
        "{seen:?}"
    );
    // The temporaries exist while the run goes on.
    assert!(
        batch.files().iter().any(|f| f.contains(".partial")),
        "{:?}",
        batch.files()
    );
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let rest: Vec<String> = lines.map(Result::unwrap).collect();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "{status:?}: {rest:?}");
    assert!(rest.iter().any(|l| l.contains("interrupted")), "{rest:?}");
    assert_eq!(
        batch.files(),
        ["gamma.npy", "out.npy", "small.npy", "x0.npy"]
    );
    assert_eq!(
        (std::fs::read(&out).unwrap(), std::fs::read(&gamma).unwrap()),
        before
    );
}

/// A horizon long for a chunk's memory (`--chunk-memory 1`, 1 MiB) cuts a big `--chunk` into
/// several, saying so; the arrays are those of a run one state a chunk, bit for bit.
pub fn a_long_horizon_cuts_the_chunk_and_keeps_every_bit(model: &Path, context: &Path) {
    let batch = Batch::new(model, context);
    let x0 = batch.write_npy("x0.npy", &states(25));
    let arrays = |name: &str, chunk: &str| {
        let (out, gamma) = (
            batch.path(&format!("{name}.npy")),
            batch.path(&format!("{name}-gamma.npy")),
        );
        let args = [
            "--out",
            &out,
            "--gamma-out",
            &gamma,
            "--chunk",
            chunk,
            "--chunk-memory",
            "1",
        ];
        let run = batch.run(&x0, "1000", &args);
        assert!(run.status.success(), "{}", stderr(&run));
        (
            stderr(&run),
            std::fs::read(&out).unwrap(),
            std::fs::read(&gamma).unwrap(),
        )
    };
    let (message, big_out, big_gamma) = arrays("big", "8192");
    // 1001 states of 2 values, about 104 kB a rollout: 10 rollouts a chunk of 1 MiB.
    assert!(
        message.contains("rolling out 10 states a chunk rather than --chunk 8192"),
        "{message}"
    );
    assert!(
        message.contains("rolled out 10 of 25") && message.contains("rolled out 25 of 25"),
        "{message}"
    );
    let (_, small_out, small_gamma) = arrays("small", "1");
    assert!(
        big_out == small_out && big_gamma == small_gamma,
        "the arrays differ"
    );
}

/// Growing spirals, `x_{k+1} = r R(theta) x_k` with `r > 1`, one task a rotation: `tasks`
/// directories of 3 CSV trajectories of 30 rows from near the origin.
fn record_growing(dir: &Path, tasks: usize) {
    for task in 0..tasks {
        let (r, theta) = (1.08 + 0.01 * task as f64, 0.2 + 0.05 * task as f64);
        let (s, c) = theta.sin_cos();
        let task_dir = dir.join(format!("condition-{task}"));
        std::fs::create_dir_all(&task_dir).unwrap();
        for run in 0..3 {
            let angle = 1.3 * (run + 2 * task) as f64;
            let mut x = [0.05 * angle.cos(), 0.05 * angle.sin()];
            let mut text = String::from("position,velocity\n");
            for _ in 0..30 {
                text.push_str(&format!("{},{}\n", x[0], x[1]));
                x = [r * (c * x[0] - s * x[1]), r * (s * x[0] + c * x[1])];
            }
            std::fs::write(task_dir.join(format!("run-{run}.csv")), text).unwrap();
        }
    }
}

/// An ICL model of growing spirals under a growing context: the rollouts that diverge (a
/// state not finite, or the last farther from the origin than the first, the evaluation's
/// rule) are counted in the JSON and on stderr and listed, each with the step it left the
/// floating-point range if it did.
#[test]
fn icl_divergences_are_counted_and_listed() {
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    record_growing(&dir.path().join("grow"), 6);
    let ok = |out: Output| {
        assert!(out.status.success(), "{}", stderr(&out));
        out
    };
    let pool = at("grow.pool");
    ok(lilad(&[
        "pool",
        "--from",
        &at("grow"),
        "--out",
        &pool,
        "--holdout",
        "1",
    ]));
    // The smoke profile's model, trained long enough to follow a context.
    let train = [
        "train",
        "--pool",
        &pool,
        "--method",
        "icl",
        "--profile",
        "smoke",
    ];
    let config = ok(lilad(&[&train[..], &["--print-config"][..]].concat()));
    let config = String::from_utf8(config.stdout)
        .unwrap()
        .replacen("steps = 20\n", "steps = 400\n", 1)
        .replacen("learning_rate = 0.001", "learning_rate = 0.01", 1);
    std::fs::write(at("icl.toml"), config).unwrap();
    let run = at("icl");
    let config = at("icl.toml");
    let rest = ["--config", &config, "--out", &run, "--quiet"];
    ok(lilad(&[&train[..], &rest[..]].concat()));
    // A context of 15 pairs from the first trajectory of a task.
    let rows: Vec<String> = std::fs::read_to_string(dir.path().join("grow/condition-0/run-0.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(str::to_owned)
        .collect();
    let mut context = String::from("x,v,next_x,next_v\n");
    for pair in rows[..16].windows(2) {
        context.push_str(&format!("{},{}\n", pair[0], pair[1]));
    }
    std::fs::write(at("context.csv"), context).unwrap();
    let batch = Batch::new(
        &dir.path().join("icl/model"),
        &dir.path().join("context.csv"),
    );
    let x0 = [
        [0.1, 0.0],
        [0.5, 0.5],
        [1.0, 1.0],
        [2.0, -2.0],
        [5.0, 5.0],
        [1e3, 1e3],
        [1e30, -1e30],
    ];
    let npy = batch.write_npy("x0.npy", &x0);
    let out = batch.path("out.npy");
    let run = ok(batch.run(&npy, "40", &["--out", &out]));
    let summary: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let divergence = &summary["divergence"];
    // The rule applied to what was written.
    let states: Array3<f64> = ndarray_npy::read_npy(&out).unwrap();
    let norm = |s: ndarray::ArrayView1<f64>| s.dot(&s).sqrt();
    let expected: Vec<(usize, Option<usize>)> = states
        .outer_iter()
        .enumerate()
        .filter_map(|(row, rollout)| {
            let first_bad = rollout
                .outer_iter()
                .position(|s| s.iter().any(|v| !v.is_finite()));
            let farther = norm(rollout.row(rollout.nrows() - 1)) > norm(rollout.row(0));
            (first_bad.is_some() || farther).then_some((row, first_bad))
        })
        .collect();
    assert!(!expected.is_empty(), "no rollout diverged: {summary}");
    assert_eq!(divergence["diverged"], expected.len(), "{summary}");
    assert_eq!(divergence["rollouts"], x0.len(), "{summary}");
    let listed: Vec<(usize, Option<usize>)> = divergence["diverged_states"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["row"].as_u64().unwrap() as usize,
                s["first_non_finite_step"].as_u64().map(|v| v as usize),
            )
        })
        .collect();
    assert_eq!(listed, expected, "{summary}");
    let said = format!(
        "divergence: {} of {} rollouts DIVERGED",
        expected.len(),
        x0.len()
    );
    assert!(stderr(&run).contains(&said), "{}", stderr(&run));
}
