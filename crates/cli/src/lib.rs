//! The `lilad` command, as a library: its subcommands ([`Command`]) and their runs
//! ([`run`]), so that `cargo xtask` offers every one of them under the same names.
//!
//! Each subcommand is a module of its own: its arguments, then the library call
//! ([`lilad_experiments`], [`lilad_dataset`], ...), then what it prints. Progress goes to
//! stderr through [`report::Reporter`]: bars on a terminal, time-stamped lines in a log,
//! nothing with `--quiet`.

mod batch;
mod context;
mod evaluate;
mod fit_stable_linear;
mod generate;
mod interrupt;
mod pool;
mod predict;
pub mod report;
mod reproduce;
mod simulate;
mod slurm;
mod systems;
mod train;
mod util;

use std::process::ExitCode;

pub use util::{load_system, write_json_atomically};

/// The command that writes `docs/cli.md` from [`reference_markdown`], as its first line and
/// the reference test's failure message say.
pub const REGENERATE_REFERENCE: &str = "cargo run -p lilad-cli -- help-markdown > docs/cli.md";

/// The `lilad` command line: every [`Command`], and the hidden `help-markdown`.
#[derive(clap::Parser)]
#[command(
    name = "lilad",
    about = "Learning in-context, Lyapunov-stable, adaptive dynamics models",
    version
)]
pub struct Cli {
    /// What to run.
    #[command(subcommand)]
    pub command: Invocation,
}

/// What `lilad` was asked to run.
// Parsed once per process and moved into `run`: the size of the `Run` variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(clap::Subcommand)]
pub enum Invocation {
    /// One of the subcommands shared with `cargo xtask`.
    #[command(flatten)]
    Run(Command),
    /// Print the command-line reference (docs/cli.md) as Markdown.
    #[command(name = "help-markdown", hide = true)]
    HelpMarkdown,
}

/// The command-line reference of `lilad` as Markdown, generated from the clap definitions
/// ([`Cli`]): every subcommand with its arguments, their help and defaults; hidden ones are
/// left out. `docs/cli.md` is this text, and a test fails when the two differ.
pub fn reference_markdown() -> String {
    use clap::CommandFactory as _;
    let options = clap_markdown::MarkdownOptions::new()
        .title("The `lilad` command line".to_owned())
        .show_footer(false);
    let body = clap_markdown::help_markdown_command_custom(&Cli::command(), &options);
    format!(
        "<!-- Generated from the clap definitions by `lilad help-markdown`: do not edit; \
         regenerate with `{REGENERATE_REFERENCE}`. -->\n\n{body}"
    )
}

/// The subcommands of `lilad` (and of `cargo xtask`).
#[derive(clap::Subcommand)]
pub enum Command {
    /// List the systems and their settings, with rho^2 of the drawn tasks against beta.
    Systems(systems::Args),
    /// Write one ground-truth trajectory to stdout.
    Simulate(simulate::Args),
    /// Generate a multi-task pool of state/next-state pairs and save it.
    Generate(generate::Args),
    /// Build a pool from your own recorded trajectories (`DIR/<task>/<trajectory>.csv` or `.npy`).
    Pool(pool::Args),
    /// Fit each task of a pool near the origin and suggest the decrease rate beta.
    Beta(pool::BetaArgs),
    /// Fit the stable-linear baseline (|A|_2 <= 1 - eta) to pairs from a CSV file.
    FitStableLinear(fit_stable_linear::Args),
    /// Train ICL, LILAD, MAML or CVaR on a system's task pool (resumable, with checkpoints).
    Train(train::Args),
    /// Cut a context file of state/next-state pairs from a recorded trajectory, for `predict`.
    Context(context::Args),
    /// Adapt a trained ICL or LILAD model to your own pairs and roll it out (certified for LILAD).
    Predict(predict::Args),
    /// Score trained models on a recorded pool's held-out trajectories (one-step, open loop).
    Evaluate(evaluate::Args),
    /// The paper's Table 1, the stress sweep and Figures 1 to 3: every system, every method,
    /// one command.
    #[command(name = "reproduce-table1")]
    ReproduceTable1(reproduce::Args),
    /// The stress sweep alone: every method with the initial states scaled, the contexts cut
    /// or noisy, over a longer horizon (the models of reproduce-table1, trained or cached).
    Stress(reproduce::Args),
    /// Run the reproduce-table1 matrix on a Slurm cluster: a job array of shards, then the tables.
    Slurm(slurm::Args),
}

/// Runs `command`.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Systems(args) => systems::run(args),
        Command::Simulate(args) => simulate::run(args),
        Command::Generate(args) => generate::run(args),
        Command::Pool(args) => pool::run(args),
        Command::Beta(args) => pool::run_beta(args),
        Command::FitStableLinear(args) => fit_stable_linear::run(args),
        Command::Train(args) => train::run(args),
        Command::Context(args) => context::run(args),
        Command::Predict(args) => predict::run(args),
        Command::Evaluate(args) => evaluate::run(args),
        Command::ReproduceTable1(args) => reproduce::run(args),
        Command::Stress(args) => reproduce::run_stress(args),
        Command::Slurm(args) => slurm::run(args),
    }
}

/// The exit status of a command's result: on an error, its message and the chain of causes
/// on stderr, never a backtrace (a user's mistake is not a crash).
pub fn exit_code(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}
