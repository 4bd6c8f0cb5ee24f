//! `cargo xtask`: the project's automation.
//!
//! - `cargo xtask systems`: the benchmark systems, their settings, and how `beta` fits them.
//! - `cargo xtask simulate`: one ground-truth trajectory, as CSV or JSON on stdout.
//! - `cargo xtask generate`: a multi-task pool file.
//! - `cargo xtask pool`: a pool from your own recorded trajectories (CSV or `.npy`).
//! - `cargo xtask beta`: which decrease rate `beta` a pool's data allow.
//! - `cargo xtask fit-stable-linear`: the stable-linear baseline on a user's CSV of pairs.
//! - `cargo xtask train`: one training run (ICL, LILAD, MAML, CVaR), resumable.
//! - `cargo xtask predict`: a trained model adapted to a user's pairs, rolled out.
//! - `cargo xtask evaluate`: trained models on a recorded pool's held-out trajectories.
//! - `cargo xtask reproduce-table1`: the paper's Table 1 and figures, end to end.
//! - `cargo xtask stress`: the stress sweep alone (scaled initial states, short or noisy
//!   contexts, a longer horizon).
//! - `cargo xtask compare-pytorch`: the training step of `G` timed beside PyTorch's.
//! - `cargo xtask throughput`: training steps/s and certified states/s on one backend.
//!
//! Progress goes to stderr (module `report`): bars on a terminal, plain lines in a log file.

mod baselines;
mod compare_pytorch;
mod evaluate;
mod figures;
mod figures_of_run;
mod generate;
mod pool;
mod predict;
mod report;
mod reproduce;
mod simulate;
mod stable_linear;
mod stress;
mod systems;
mod table;
mod throughput;
mod train;
mod util;
mod workers;

use std::process::ExitCode;

// Training and bisection allocate and free megabyte-sized tensors at every operation. glibc
// hands such blocks back to the kernel and the next operation faults them in again, zeroed
// page by page; mimalloc keeps freed pages for reuse (docs/performance.md).
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "cargo xtask",
    about = "Automation for the lilad workspace",
    version
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the systems and their settings, with rho^2 of the drawn tasks against beta.
    Systems(systems::Args),
    /// Write one ground-truth trajectory to stdout.
    Simulate(simulate::Args),
    /// Generate a multi-task pool of state/next-state pairs and save it.
    Generate(generate::Args),
    /// Build a pool from your own recorded trajectories (DIR/<task>/<trajectory>.csv or .npy).
    Pool(pool::Args),
    /// Fit each task of a pool near the origin and suggest the decrease rate beta.
    Beta(pool::BetaArgs),
    /// Fit the stable-linear baseline (|A|_2 <= 1 - eta) to pairs from a CSV file.
    FitStableLinear(stable_linear::Args),
    /// Train ICL or LILAD on a system's task pool (resumable, with checkpoints).
    Train(train::Args),
    /// Adapt a trained ICL or LILAD model to your own pairs and roll it out (certified for LILAD).
    Predict(predict::Args),
    /// Score trained models on a recorded pool's held-out trajectories (one-step, open loop).
    Evaluate(evaluate::Args),
    /// The paper's Table 1, Figure 1 and Figure 2: every system, every method, one command.
    #[command(name = "reproduce-table1")]
    ReproduceTable1(reproduce::Args),
    /// The stress sweep alone: every method with the initial states scaled, the contexts cut
    /// or noisy, over a longer horizon (the models of reproduce-table1, trained or cached).
    Stress(reproduce::Args),
    /// Time our training step of G against a PyTorch reference of it on this machine (needs torch).
    ComparePytorch(compare_pytorch::Args),
    /// Time LILAD's training step, gamma bisection and a matrix multiply on one backend.
    Throughput(throughput::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Systems(args) => systems::run(args),
        Command::Simulate(args) => simulate::run(args),
        Command::Generate(args) => generate::run(args),
        Command::Pool(args) => pool::run(args),
        Command::Beta(args) => pool::run_beta(args),
        Command::FitStableLinear(args) => stable_linear::run(args),
        Command::Train(args) => train::run(args),
        Command::Predict(args) => predict::run(args),
        Command::Evaluate(args) => evaluate::run(args),
        Command::ReproduceTable1(args) => reproduce::run(args),
        Command::Stress(args) => reproduce::run_stress(args),
        Command::ComparePytorch(args) => compare_pytorch::run(args),
        Command::Throughput(args) => throughput::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // A user mistake gets its message and the chain of causes, never a backtrace.
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}
