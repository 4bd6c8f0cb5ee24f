//! `cargo xtask`: the maintainers' tools, and every command of `lilad` under the same name.
//!
//! - `cargo xtask <command>`: `lilad <command>` ([`lilad_cli`]), built from this checkout:
//!   `reproduce-table1`, `stress`, `train`, `predict`, `evaluate`, `pool`, `beta`,
//!   `systems`, `simulate`, `generate`, `fit-stable-linear`.
//! - `cargo xtask compare-pytorch`: the training step of `G` timed beside PyTorch's, and with
//!   `--rollouts` the certified rollouts, with `--curves` both against context and state size.
//! - `cargo xtask throughput`: training steps/s and certified states/s on one backend.

mod compare_pytorch;
mod compare_rollouts;
mod cost_curves;
mod throughput;

use std::process::ExitCode;

// Training and bisection allocate and free megabyte-sized tensors at every operation. glibc
// hands such blocks back to the kernel and the next operation faults them in again, zeroed
// page by page; mimalloc keeps freed pages for reuse.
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
    /// Every command of `lilad`, under the same names.
    #[command(flatten)]
    Lilad(lilad_cli::Command),
    /// Time our training step of G against a PyTorch reference of it on this machine (needs torch).
    ComparePytorch(compare_pytorch::Args),
    /// Time LILAD's training step, gamma bisection and a matrix multiply on one backend.
    Throughput(throughput::Args),
}

fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Lilad(command) => lilad_cli::run(command),
        Command::ComparePytorch(args) => compare_pytorch::run(args),
        Command::Throughput(args) => throughput::run(args),
    };
    lilad_cli::exit_code(result)
}

/// The workspace root (xtask lives one level below it): where the maintainers' tools find
/// `benches/`.
fn workspace_root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask has a parent directory")
        .to_path_buf()
}
