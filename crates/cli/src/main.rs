//! `lilad`: the paper's Table 1 in one command, training, certified prediction on your own
//! trajectories, evaluation. `lilad --help` lists the subcommands; each is a module of
//! [`lilad_cli`].

use std::process::ExitCode;

use clap::Parser;

// Training and bisection allocate and free megabyte-sized tensors at every operation. glibc
// hands such blocks back to the kernel and the next operation faults them in again, zeroed
// page by page; mimalloc keeps freed pages for reuse.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "lilad",
    about = "Learning in-context, Lyapunov-stable, adaptive dynamics models",
    version
)]
struct Cli {
    #[command(subcommand)]
    command: lilad_cli::Command,
}

fn main() -> ExitCode {
    lilad_cli::exit_code(lilad_cli::run(Cli::parse().command))
}
