//! `lilad slurm submit`: the experiment matrix as a Slurm job array and an assembling job
//! ([`lilad_experiments::slurm`]).

use std::path::PathBuf;

use anyhow::{Context, Result};
use lilad_experiments::slurm::{self, SlurmOptions};

use crate::reproduce;

/// Arguments of `lilad slurm`.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: SlurmCommand,
}

#[derive(clap::Subcommand)]
enum SlurmCommand {
    /// Submit the reproduce-table1 matrix as a job array, one shard a task, and an assembling
    /// job that writes the tables once every task has succeeded.
    Submit(SubmitArgs),
}

/// Arguments of `lilad slurm submit`: those of `reproduce-table1`, then Slurm's.
#[derive(clap::Args)]
struct SubmitArgs {
    #[command(flatten)]
    reproduce: reproduce::Args,
    /// Array tasks, each a shard of the plan (default: one per cell, every model but a
    /// warm-started LILAD's ICL, which trains in its LILAD's task).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    tasks: Option<u64>,
    /// At most K array tasks run at once (`--array=0-(N-1)%K`).
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u64).range(1..))]
    parallel: Option<u64>,
    /// Slurm partition of every job.
    #[arg(long, value_name = "P")]
    partition: Option<String>,
    /// GPUs of each task (with --backend wgpu or cuda).
    #[arg(long, value_name = "G")]
    gpus_per_task: Option<u32>,
    /// CPU cores of each task: the trainings of a task share them.
    #[arg(long, value_name = "C")]
    cpus_per_task: Option<u32>,
    /// Time limit of each task and of the assembling job (`HH:MM:SS`, `D-HH:MM`, ...).
    #[arg(long, value_name = "T")]
    time: Option<String>,
    /// Another sbatch option for both scripts, as sbatch takes it (`--mem=16G`); repeatable.
    #[arg(long = "sbatch-arg", value_name = "ARG", allow_hyphen_values = true)]
    sbatch_args: Vec<String>,
    /// Print the scripts and the sbatch commands; write and submit nothing.
    #[arg(long)]
    dry_run: bool,
    /// The sbatch program.
    #[arg(long, value_name = "PATH", default_value = "sbatch")]
    sbatch: PathBuf,
}

/// Runs `lilad slurm`.
pub fn run(args: Args) -> Result<()> {
    match args.command {
        SlurmCommand::Submit(args) => submit(args),
    }
}

/// `lilad slurm submit`: the scripts under `<out>/<profile>/slurm/`, then the array and the
/// assembling job, their ids and how to watch them.
fn submit(args: SubmitArgs) -> Result<()> {
    if let Some(flag) = args.reproduce.per_process_flag() {
        anyhow::bail!(
            "{flag}: `slurm submit` gives each array task its shard (--shard slurm); leave the \
             flag out, and run `reproduce-table1 --status` to see where the models stand"
        );
    }
    let passed = args.reproduce.to_args();
    let out = args.reproduce.out().to_path_buf();
    let options = args.reproduce.options(true, true)?;
    let tasks = match args.tasks {
        Some(n) => n as usize,
        None => lilad_experiments::reproduce::status(&options, 1)?.cells,
    };
    let program = std::env::current_exe().context("finding the lilad binary to run")?;
    let workdir = std::env::current_dir().context("reading the working directory")?;
    let root = out.join(options.profile.name());
    let slurm_options = SlurmOptions {
        tasks,
        parallel: args.parallel.map(|k| k as usize),
        partition: args.partition,
        gpus_per_task: args.gpus_per_task,
        cpus_per_task: args.cpus_per_task,
        time: args.time,
        sbatch_args: args.sbatch_args,
    };
    let scripts = slurm::scripts(&program, &workdir, &passed, &root, &slurm_options)?;
    if args.dry_run {
        println!("# {}\n{}", scripts.array_path().display(), scripts.array);
        println!(
            "# {}\n{}",
            scripts.assemble_path().display(),
            scripts.assemble
        );
        println!("# submitted with (dry run: nothing written or submitted)");
        for command in scripts.commands() {
            println!("{command}");
        }
        return Ok(());
    }
    slurm::write(&scripts)?;
    let submitted = slurm::submit(&scripts, &args.sbatch)?;
    println!(
        "job array {} ({tasks} tasks, shards 1/{tasks} to {tasks}/{tasks}); assembling job {} \
         after it succeeds",
        submitted.array, submitted.assemble
    );
    println!(
        "watch:  squeue -j {},{}",
        submitted.array, submitted.assemble
    );
    println!("logs:   {}", scripts.dir.join("logs").display());
    println!(
        "models: {} reproduce-table1 {} --status --shard 1/{tasks}",
        program.display(),
        passed.join(" ")
    );
    println!(
        "a task failed or was preempted: submit again; cached models are skipped, the others \
         resume from their checkpoints"
    );
    Ok(())
}
