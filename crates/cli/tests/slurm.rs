//! The experiment matrix in shards: `reproduce-table1 --shard`, `--status`, and `lilad slurm
//! submit`, its scripts and, on a one-node Slurm started by `scripts/slurm-local`, its jobs.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{lilad, stderr};

/// What a run printed on stdout.
fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A small smoke matrix: two systems, the warm-started LILAD with its ICL, and MAML.
const MATRIX: [&str; 8] = [
    "--profile",
    "smoke",
    "--systems",
    "sp,seir",
    "--methods",
    "icl,lilad,maml",
    "--quiet",
    "--skip-stress",
];

/// `lilad reproduce-table1 MATRIX --out out EXTRA`, checked to succeed.
fn reproduce(out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["reproduce-table1"];
    args.extend(MATRIX);
    args.extend(["--out", out.to_str().unwrap()]);
    args.extend(extra);
    let output = lilad(&args);
    assert!(output.status.success(), "{args:?}: {}", stderr(&output));
    output
}

/// The tables a run wrote under `<out>/smoke/` that are there.
fn tables(out: &Path) -> Vec<(String, Vec<u8>)> {
    [
        "table1.md",
        "table1.csv",
        "table1.json",
        "stress.md",
        "stress.csv",
        "stress.json",
    ]
    .iter()
    .filter_map(|name| {
        let bytes = std::fs::read(out.join("smoke").join(name)).ok()?;
        Some((name.to_string(), bytes))
    })
    .collect()
}

#[test]
fn shard_flags_out_of_range_are_errors_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    for (shard, wanted) in [
        ("0/2", "counts from 1 to N"),
        ("3/2", "1 to 2 here"),
        ("1/0", "at least 1"),
        ("half", "give I/N"),
    ] {
        let output = lilad(&["reproduce-table1", "--shard", shard, "--out", out]);
        assert!(!output.status.success(), "{shard}");
        let err = stderr(&output);
        assert!(
            err.contains("--shard") && err.contains(wanted),
            "{shard}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
    let output = Command::new(env!("CARGO_BIN_EXE_lilad"))
        .args(["reproduce-table1", "--shard", "slurm", "--out", out])
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("SLURM_ARRAY_TASK_COUNT")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let err = stderr(&output);
    assert!(
        err.contains("--shard slurm") && err.contains("SLURM_ARRAY_TASK_ID"),
        "{err}"
    );
    assert!(
        std::fs::read_dir(dir.path()).unwrap().next().is_none(),
        "nothing written"
    );
}

#[test]
fn shards_then_the_assembling_run_write_the_single_process_tables() {
    let single = tempfile::tempdir().unwrap();
    reproduce(single.path(), &[]);

    let sharded = tempfile::tempdir().unwrap();
    let status = reproduce(sharded.path(), &["--status", "--shard", "1/2"]);
    let listing = stdout(&status);
    // ICL and LILAD of each system share a cell; MAML is a cell of its own.
    assert!(
        listing.contains("6 models in 4 cells: 0 cached, 0 being trained, 6 missing"),
        "{listing}"
    );
    assert!(
        listing.contains("shard 1/2") && listing.contains("shard 2/2"),
        "{listing}"
    );
    let shard_of = |system: &str, method: &str| -> String {
        let line = listing
            .lines()
            .find(|l| l.contains(&format!(" {system} ")) && l.contains(&format!(" {method} ")))
            .unwrap_or_else(|| panic!("{system} {method} in\n{listing}"));
        line.split_whitespace().nth(1).unwrap().to_string()
    };
    for system in ["sp", "seir"] {
        assert_eq!(shard_of(system, "icl"), shard_of(system, "lilad"));
    }

    // The two shards side by side on one results directory, as two array tasks run.
    let shard = |i: &str| {
        let mut args: Vec<String> = vec!["reproduce-table1".into()];
        args.extend(MATRIX.iter().map(|s| s.to_string()));
        args.extend(["--out".into(), sharded.path().display().to_string()]);
        args.extend(["--shard".into(), format!("{i}/2")]);
        Command::new(env!("CARGO_BIN_EXE_lilad"))
            .args(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (first, second) = (shard("1"), shard("2"));
    for child in [first, second] {
        let output = child.wait_with_output().unwrap();
        assert!(output.status.success(), "{}", stderr(&output));
        assert!(stdout(&output).is_empty(), "a shard prints no table");
    }
    assert!(tables(sharded.path()).is_empty(), "a shard writes no table");
    let listing = stdout(&reproduce(sharded.path(), &["--status"]));
    assert!(
        listing.contains("6 cached, 0 being trained, 0 missing"),
        "{listing}"
    );

    let assembled = reproduce(sharded.path(), &[]);
    let single_tables = tables(single.path());
    assert_eq!(single_tables.len(), 3, "table1.{{md,csv,json}}");
    assert_eq!(tables(sharded.path()), single_tables);
    assert_eq!(
        stdout(&assembled),
        std::fs::read_to_string(single.path().join("smoke/table1.md")).unwrap()
    );
}

/// `lilad slurm submit MATRIX --out out ARGS`.
fn submit(out: &Path, args: &[&str], path: Option<&Path>) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_lilad"));
    command
        .args(["slurm", "submit"])
        .args(MATRIX)
        .args(["--out", out.to_str().unwrap()])
        .args(args);
    if let Some(path) = path {
        command.env("PATH", path);
    }
    command.output().unwrap()
}

#[test]
fn dry_run_scripts_hold_the_array_the_dependency_and_every_option() {
    let dir = tempfile::tempdir().unwrap();
    let output = submit(
        dir.path(),
        &[
            "--seed",
            "7",
            "--parallel",
            "2",
            "--partition",
            "gpu",
            "--gpus-per-task",
            "1",
            "--cpus-per-task",
            "4",
            "--time",
            "1-00:00:00",
            "--sbatch-arg",
            "--mem=8G",
            "--sbatch-arg=--qos=low",
            "--dry-run",
        ],
        None,
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let text = stdout(&output);
    // One task per cell by default: sp's and seir's ICL with LILAD, and their MAML.
    for wanted in [
        "#SBATCH --array=0-3%2",
        "#SBATCH --partition=gpu",
        "#SBATCH --gpus-per-task=1",
        "#SBATCH --cpus-per-task=4",
        "#SBATCH --time=1-00:00:00",
        "#SBATCH --mem=8G",
        "#SBATCH --qos=low",
        "--dependency=afterok:$ARRAY_JOB",
        "--shard slurm",
        "--seed 7",
        "--systems sp,seir",
        "--methods icl,lilad,maml",
        "--skip-stress",
        "--quiet",
    ] {
        assert!(text.contains(wanted), "{wanted} in\n{text}");
    }
    assert!(
        !dir.path().join("smoke").exists(),
        "a dry run writes nothing"
    );

    let output = submit(dir.path(), &["--shard", "1/2", "--dry-run"], None);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("--shard: `slurm submit` gives each array task"));

    let output = submit(dir.path(), &["--tasks", "3", "--dry-run"], None);
    assert!(
        stdout(&output).contains("#SBATCH --array=0-2\n"),
        "{}",
        stdout(&output)
    );
}

#[test]
fn submitting_without_sbatch_says_how_to_install_slurm_or_use_shards() {
    let dir = tempfile::tempdir().unwrap();
    let empty = tempfile::tempdir().unwrap();
    let output = submit(dir.path(), &["--tasks", "2"], Some(empty.path()));
    assert!(!output.status.success());
    let err = stderr(&output);
    assert!(
        err.contains("`sbatch` not found")
            && err.contains("apt-get install slurm-client")
            && err.contains("--shard I/N"),
        "{err}"
    );
}

/// A one-node Slurm cluster started by `scripts/slurm-local`, stopped when dropped.
struct LocalSlurm {
    script: PathBuf,
    dir: tempfile::TempDir,
    conf: PathBuf,
}

impl LocalSlurm {
    fn start() -> Self {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/slurm-local");
        let dir = tempfile::tempdir().unwrap();
        let output = Command::new(&script)
            .args(["start", dir.path().to_str().unwrap()])
            .output()
            .unwrap();
        let cluster = Self {
            script,
            conf: dir.path().join("slurm.conf"),
            dir,
        };
        assert!(output.status.success(), "{}", stderr(&output));
        cluster
    }

    /// `tool args`, with this cluster's configuration.
    fn run(&self, tool: &str, args: &[&str]) -> String {
        let output = Command::new(tool)
            .args(args)
            .env("SLURM_CONF", &self.conf)
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "{tool} {args:?}: {}",
            stderr(&output)
        );
        stdout(&output)
    }

    /// Waits until no job of `ids` is pending or running (no time limit: the test runner's
    /// own stops a hung run).
    fn wait(&self, ids: &str) {
        while !self.run("squeue", &["-h", "-j", ids]).trim().is_empty() {
            std::thread::sleep(std::time::Duration::from_millis(500));
        }
    }
}

impl Drop for LocalSlurm {
    fn drop(&mut self) {
        let _ = Command::new(&self.script)
            .args(["stop", self.dir.path().to_str().unwrap()])
            .status();
    }
}

/// A child process, killed if it is still running when dropped (a failed assertion).
struct Running(Option<std::process::Child>);

impl Running {
    /// Waits for the process and collects what it printed.
    fn wait(mut self) -> Output {
        self.0.take().unwrap().wait_with_output().unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(child) = &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// What a single-process run of the smoke profile writes under `<out>/smoke/`.
const SMOKE_OUTPUTS: [&str; 10] = [
    "table1.md",
    "table1.csv",
    "table1.json",
    "manifest.json",
    "stress.md",
    "stress.csv",
    "stress.json",
    "figures/figure1.png",
    "figures/figure2.svg",
    "figures/figure3.png",
];

/// Needs root and Debian's slurm-wlm and munge: `.ci/run` installs them and runs it with
/// `--ignored`.
#[test]
#[ignore = "needs root and slurm-wlm and munge installed (.ci/run)"]
fn the_smoke_matrix_through_slurm_writes_the_single_process_tables() {
    let cluster = LocalSlurm::start();
    let sharded = tempfile::tempdir().unwrap();
    let mut command = Command::new(env!("CARGO_BIN_EXE_lilad"));
    command
        .args([
            "slurm",
            "submit",
            "--profile",
            "smoke",
            "--quiet",
            "--tasks",
            "3",
        ])
        .args(["--out", sharded.path().to_str().unwrap()])
        .env("SLURM_CONF", &cluster.conf);
    let output = command.output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    let text = stdout(&output);
    let ids: Vec<&str> = text
        .lines()
        .find_map(|l| l.strip_prefix("watch:  squeue -j "))
        .unwrap_or_else(|| panic!("job ids in\n{text}"))
        .split(',')
        .collect();

    // The single-process run to compare with, beside the jobs rather than after them: each
    // keeps about 1.7 of two cores busy, so together they finish sooner than one after the
    // other. Its own directory, so it shares nothing with them.
    let single = tempfile::tempdir().unwrap();
    let single_run = Running(Some(
        Command::new(env!("CARGO_BIN_EXE_lilad"))
            .args(["reproduce-table1", "--profile", "smoke", "--quiet", "--out"])
            .arg(single.path())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    ));

    cluster.wait(&ids.join(","));
    let array = cluster.run("scontrol", &["show", "job", ids[0]]);
    let assemble = cluster.run("scontrol", &["show", "job", ids[1]]);
    assert_eq!(array.matches("JobState=COMPLETED").count(), 3, "{array}");
    assert!(assemble.contains("JobState=COMPLETED"), "{assemble}");

    let output = single_run.wait();
    assert!(output.status.success(), "{}", stderr(&output));
    // The end-to-end check of the whole smoke profile, every system and method and the stress
    // sweep (`.ci/run` has no smoke run of its own): every output there, none empty.
    for name in SMOKE_OUTPUTS {
        let path = single.path().join("smoke").join(name);
        let len = std::fs::metadata(&path).map_or(0, |m| m.len());
        assert!(len > 0, "the smoke run wrote no {}", path.display());
    }
    let single_tables = tables(single.path());
    assert_eq!(single_tables.len(), 6, "table1.* and stress.*");
    assert_eq!(tables(sharded.path()), single_tables);
}
