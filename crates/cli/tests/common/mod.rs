//! What the command-line tests share: running `lilad` and reading what it said.

use std::process::{Command, Output};

/// Runs the `lilad` binary with `args` and waits for it.
pub fn lilad(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lilad"))
        .args(args)
        .output()
        .expect("lilad runs")
}

/// What a run printed on stderr.
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}
