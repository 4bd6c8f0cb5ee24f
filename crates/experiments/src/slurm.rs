//! The experiment matrix as a Slurm job array: the batch scripts of `lilad slurm submit` and
//! their submission through `sbatch`.
//!
//! Slurm schedules; lilad only cuts. Task `k` of the array runs `reproduce-table1 --shard
//! slurm`, shard `k + 1` of the array's size ([`crate::reproduce::Shard::from_slurm`]), into
//! the shared results directory; one more job, held until every task has succeeded
//! (`--dependency=afterok`), runs `reproduce-table1` without `--shard`, which loads every
//! model and writes the tables. Submitting again after a failure or a preemption reruns the
//! array: its tasks skip the cached models and resume the others from their checkpoints.

use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};

/// The Slurm side of a submission: what the batch scripts ask of the scheduler.
#[derive(Clone, Debug, Default)]
pub struct SlurmOptions {
    /// Array tasks (shards). At least 1.
    pub tasks: usize,
    /// At most this many tasks at once (`--array=0-(N-1)%K`); `None`: as many as Slurm allows.
    pub parallel: Option<usize>,
    /// `--partition`.
    pub partition: Option<String>,
    /// `--gpus-per-task`, of every array task and of the assembling job.
    pub gpus_per_task: Option<u32>,
    /// `--cpus-per-task`.
    pub cpus_per_task: Option<u32>,
    /// `--time` of each task and of the assembling job (Slurm's forms: `MM`, `HH:MM:SS`,
    /// `D-HH`).
    pub time: Option<String>,
    /// More `sbatch` options, each written as an `#SBATCH` line of both scripts.
    pub sbatch_args: Vec<String>,
}

/// What is submitted: the two batch scripts and where they are written.
#[derive(Clone, Debug)]
pub struct Scripts {
    /// `<root>/slurm/`: the scripts, and `logs/` for the tasks' output.
    pub dir: PathBuf,
    /// The job array's script, `shards.sh`.
    pub array: String,
    /// The assembling job's script, `assemble.sh`.
    pub assemble: String,
}

impl Scripts {
    /// The job array's script file.
    pub fn array_path(&self) -> PathBuf {
        self.dir.join("shards.sh")
    }

    /// The assembling job's script file.
    pub fn assemble_path(&self) -> PathBuf {
        self.dir.join("assemble.sh")
    }

    /// The `sbatch` command lines that submit them, the assembling job's with its dependency
    /// on the array (`$ARRAY_JOB`), as a person would type them.
    pub fn commands(&self) -> [String; 2] {
        let path = |p: PathBuf| quote(&p.to_string_lossy());
        [
            format!("ARRAY_JOB=$(sbatch --parsable {})", path(self.array_path())),
            format!(
                "sbatch --parsable --dependency=afterok:$ARRAY_JOB {}",
                path(self.assemble_path())
            ),
        ]
    }
}

/// The job ids of a submission.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Submitted {
    /// The job array.
    pub array: String,
    /// The assembling job, held until every task of the array has succeeded.
    pub assemble: String,
}

/// The batch scripts that run `program` (the `lilad` binary) from `workdir`: the array's
/// tasks `program reproduce-table1 ARGS --shard slurm`, the assembling job `program
/// reproduce-table1 ARGS` without `--force` (it would train every model again), written
/// into `<root>/slurm/` by [`write`](fn@write).
pub fn scripts(
    program: &Path,
    workdir: &Path,
    args: &[String],
    root: &Path,
    options: &SlurmOptions,
) -> Result<Scripts> {
    if options.tasks == 0 {
        bail!("--tasks: a job array has at least one task");
    }
    if options.parallel == Some(0) {
        bail!("--parallel: at least one task at a time");
    }
    let dir = root.join("slurm");
    let logs = dir.join("logs");
    let mut array_range = format!("0-{}", options.tasks - 1);
    if let Some(k) = options.parallel {
        array_range.push_str(&format!("%{k}"));
    }
    let name = format!(
        "lilad-{}",
        root.file_name().unwrap_or_default().to_string_lossy()
    );
    let shard_args: Vec<String> = args
        .iter()
        .cloned()
        .chain(["--shard".into(), "slurm".into()])
        .collect();
    let assemble_args: Vec<String> = args.iter().filter(|a| *a != "--force").cloned().collect();
    let array = script(
        &[
            format!("--job-name={name}"),
            format!("--array={array_range}"),
            format!("--output={}", logs.join("shard-%A_%a.out").display()),
        ],
        options,
        workdir,
        program,
        &shard_args,
    );
    let assemble = script(
        &[
            format!("--job-name={name}-assemble"),
            format!("--output={}", logs.join("assemble-%j.out").display()),
            // A failed task leaves the dependency unmet for good: cancel the job then, rather
            // than leave it pending (a new submission brings a new one).
            "--kill-on-invalid-dep=yes".into(),
        ],
        options,
        workdir,
        program,
        &assemble_args,
    );
    Ok(Scripts {
        dir,
        array,
        assemble,
    })
}

/// A batch script: its `#SBATCH` lines (`own`, then the options'), then the command run from
/// `workdir`.
fn script(
    own: &[String],
    options: &SlurmOptions,
    workdir: &Path,
    program: &Path,
    args: &[String],
) -> String {
    let mut lines = vec!["#!/bin/bash".to_string()];
    let mut sbatch: Vec<String> = own.to_vec();
    if let Some(p) = &options.partition {
        sbatch.push(format!("--partition={p}"));
    }
    if let Some(g) = options.gpus_per_task {
        sbatch.push(format!("--gpus-per-task={g}"));
    }
    if let Some(c) = options.cpus_per_task {
        sbatch.push(format!("--cpus-per-task={c}"));
    }
    if let Some(t) = &options.time {
        sbatch.push(format!("--time={t}"));
    }
    sbatch.extend(options.sbatch_args.iter().cloned());
    lines.extend(sbatch.iter().map(|o| format!("#SBATCH {o}")));
    lines.push("set -euo pipefail".into());
    lines.push(format!("cd {}", quote(&workdir.to_string_lossy())));
    let command: Vec<String> = std::iter::once(program.to_string_lossy().into_owned())
        .chain(["reproduce-table1".to_string()])
        .chain(args.iter().cloned())
        .map(|a| quote(&a))
        .collect();
    lines.push(format!("exec {}", command.join(" ")));
    lines.push(String::new());
    lines.join("\n")
}

/// `s` quoted for bash when it needs to be.
fn quote(s: &str) -> String {
    let plain = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=,:+@%".contains(c));
    if plain {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// Writes the scripts into their directory (with `logs/`), executable.
pub fn write(scripts: &Scripts) -> Result<()> {
    let logs = scripts.dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    for (path, text) in [
        (scripts.array_path(), &scripts.array),
        (scripts.assemble_path(), &scripts.assemble),
    ] {
        crate::files::write_atomic(&path, text.as_bytes())?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755))
                .with_context(|| format!("making {} executable", path.display()))?;
        }
    }
    Ok(())
}

/// Submits the written scripts with `sbatch` (`sbatch` names the program, normally
/// `sbatch` on the `PATH`): the array, then the assembling job after it.
pub fn submit(scripts: &Scripts, sbatch: &Path) -> Result<Submitted> {
    let array = run_sbatch(sbatch, &[], &scripts.array_path())?;
    let dependency = format!("--dependency=afterok:{array}");
    let assemble = run_sbatch(sbatch, &[&dependency], &scripts.assemble_path())?;
    Ok(Submitted { array, assemble })
}

/// `sbatch --parsable [extra] script`: the job's id.
fn run_sbatch(sbatch: &Path, extra: &[&str], script: &Path) -> Result<String> {
    let output = match Command::new(sbatch)
        .arg("--parsable")
        .args(extra)
        .arg(script)
        .output()
    {
        Ok(output) => output,
        Err(err) if err.kind() == ErrorKind::NotFound => bail!(
            "`{}` not found: `lilad slurm submit` hands the shards to Slurm through sbatch. On \
             a cluster, run it where Slurm's client commands are installed (a login node; \
             Debian and Ubuntu: apt-get install slurm-client, with the cluster's slurm.conf). \
             Without Slurm, run the shards yourself: `lilad reproduce-table1 --shard I/N` for \
             I = 1 to N (on one machine or several sharing the results directory), then \
             `lilad reproduce-table1` once more without --shard to write the tables",
            sbatch.display()
        ),
        Err(err) => {
            return Err(err).with_context(|| format!("running {}", sbatch.display()));
        }
    };
    if !output.status.success() {
        bail!(
            "{} {}: {} {}",
            sbatch.display(),
            script.display(),
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        );
    }
    // `--parsable` prints `id` or `id;cluster`.
    let stdout = String::from_utf8_lossy(&output.stdout);
    let id = stdout
        .trim()
        .split(';')
        .next()
        .unwrap_or_default()
        .to_string();
    if id.is_empty() {
        bail!(
            "{} {} printed no job id",
            sbatch.display(),
            script.display()
        );
    }
    Ok(id)
}
