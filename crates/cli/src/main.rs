//! `lilad`: the paper's Table 1 in one command, training, certified prediction on your own
//! trajectories, evaluation. `lilad --help` lists the subcommands; each is a module of
//! [`lilad_cli`].

use std::process::ExitCode;

use clap::Parser;
use lilad_cli::{Cli, Invocation};

// Training and bisection allocate and free megabyte-sized tensors at every operation. glibc
// hands such blocks back to the kernel and the next operation faults them in again, zeroed
// page by page; mimalloc keeps freed pages for reuse.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    match Cli::parse().command {
        Invocation::Run(command) => lilad_cli::exit_code(lilad_cli::run(command)),
        Invocation::HelpMarkdown => {
            print!("{}", lilad_cli::reference_markdown());
            ExitCode::SUCCESS
        }
    }
}
