//! Helpers shared by the commands.

use std::path::Path;

use anyhow::{Context, Result};
use lilad_systems::SystemSpec;
use serde::Serialize;

/// A system by built-in name (compiled in) or by the path of a system file (a user's
/// variant).
pub fn load_system(name_or_path: &str) -> Result<SystemSpec> {
    Ok(SystemSpec::load(name_or_path)?)
}

/// Parses `v1,v2,...` into numbers, naming the option on error.
pub fn parse_vector(option: &str, text: &str) -> Result<Vec<f64>> {
    text.split(',')
        .enumerate()
        .map(|(i, s)| {
            let s = s.trim();
            s.parse::<f64>()
                .map_err(|_| anyhow::anyhow!("{option}: value {} (`{s}`) is not a number", i + 1))
        })
        .collect()
}

/// Parses `name=value,name=value`.
pub fn parse_assignments(option: &str, text: &str) -> Result<Vec<(String, f64)>> {
    text.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|item| {
            let (name, value) = item.split_once('=').ok_or_else(|| {
                anyhow::anyhow!("{option}: `{item}` is not of the form name=value")
            })?;
            let value: f64 = value.trim().parse().map_err(|_| {
                anyhow::anyhow!(
                    "{option}: value of `{}` (`{value}`) is not a number",
                    name.trim()
                )
            })?;
            Ok((name.trim().to_string(), value))
        })
        .collect()
}

/// State/next-state pairs read from a user's file.
pub struct Pairs {
    /// State dimension `d`.
    pub dim: usize,
    /// States `[n, d]`.
    pub states: Vec<f64>,
    /// Next states `[n, d]`.
    pub next_states: Vec<f64>,
}

/// Reads pairs, one a row: `x_1..x_d, f(x)_1..f(x)_d`, from a CSV file (a first row that is
/// not all numbers is a header; lines starting with `#` are comments) or a `.npy` array
/// `[n, 2 d]` of float32 or float64. Errors name the file, the row and the column.
pub fn read_pairs(path: &Path) -> Result<Pairs> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let (width, values) = if is_npy {
        lilad_dataset::recorded::read_npy_matrix(path)?
    } else {
        let (width, values, _) = lilad_dataset::recorded::read_csv_matrix(path)?;
        (width, values)
    };
    anyhow::ensure!(
        !values.is_empty(),
        "{}: no pairs in the file",
        path.display()
    );
    anyhow::ensure!(
        width % 2 == 0,
        "{}: rows have {width} columns; a pair needs an even number (x then f(x), d columns each)",
        path.display()
    );
    let dim = width / 2;
    let (mut states, mut next_states) = (Vec::new(), Vec::new());
    for row in values.chunks(width) {
        states.extend_from_slice(&row[..dim]);
        next_states.extend_from_slice(&row[dim..]);
    }
    Ok(Pairs {
        dim,
        states,
        next_states,
    })
}

/// Parses `--gamma-mode`: `bisection`, or `largest-root` with an optional grid size
/// (`largest-root:16`, 16 by default).
pub fn parse_gamma_mode(text: &str) -> Result<lilad_certify::GammaMode, String> {
    text.parse()
}

/// `--recheck`: `f32` (the certificate on `V` as the models run) or `f64` (every state's `V`
/// re-evaluated in double precision on the CPU, the verdict on those values).
pub fn parse_precision(text: &str) -> Result<lilad_certify::Precision, String> {
    text.parse()
}

/// Writes `value` as JSON to `path` atomically ([`lilad_dataset::atomic::write_atomic`]: a
/// temporary file beside it, synced, then a rename), so an interrupted run leaves the old file or the new one,
/// never half of one. `option` (the command-line option that named `path`) starts the error.
pub fn write_json_atomically<T: Serialize>(option: &str, path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    lilad_dataset::atomic::write_atomic(path, text.as_bytes()).with_context(|| {
        format!(
            "{option}: cannot write {} (does its folder exist?)",
            path.display()
        )
    })
}

/// `values` as `a, b, c`, each in its shortest exact form.
pub fn join_values(values: &[f64]) -> String {
    values
        .iter()
        .map(f64::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}
