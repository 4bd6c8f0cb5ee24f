//! What the command-line tests share: running `xtask` and reading what it said.

use std::process::{Command, Output};

/// Runs the `xtask` binary with `args` and waits for it.
pub fn xtask(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(args)
        .output()
        .expect("xtask runs")
}

/// What a run printed on stderr.
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}
