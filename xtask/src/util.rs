//! Helpers shared by the commands.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use lilad_systems::{BUILTIN_SYSTEMS, SystemSpec};

/// The workspace root (xtask lives one level below it).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask has a parent directory")
        .to_path_buf()
}

/// A system by built-in name or path. Built-in names read `data/systems/<name>.toml` from the
/// workspace, so edits to those files take effect; a path loads a user's variant.
pub fn load_system(name_or_path: &str) -> Result<SystemSpec> {
    let file = workspace_root()
        .join("data/systems")
        .join(format!("{name_or_path}.toml"));
    let spec = if BUILTIN_SYSTEMS.contains(&name_or_path) && file.exists() {
        SystemSpec::from_file(relative(&file))?
    } else {
        SystemSpec::load(name_or_path)?
    };
    Ok(spec)
}

/// `path` relative to the current directory when it lies below it (shorter messages).
fn relative(path: &Path) -> PathBuf {
    std::env::current_dir()
        .ok()
        .and_then(|cwd| path.strip_prefix(cwd).ok().map(Path::to_path_buf))
        .unwrap_or_else(|| path.to_path_buf())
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

/// State/next-state pairs read from a user's CSV file.
pub struct CsvPairs {
    /// State dimension `d`.
    pub dim: usize,
    /// States `[n, d]`.
    pub states: Vec<f64>,
    /// Next states `[n, d]`.
    pub next_states: Vec<f64>,
}

/// Reads pairs, one a row: `x_1..x_d, f(x)_1..f(x)_d`. A first row that is not all numbers is a
/// header; lines starting with `#` are comments. Errors name the file, the row and the column.
pub fn read_pairs_csv(path: &Path) -> Result<CsvPairs> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("{}: cannot open the pairs file", path.display()))?;
    let mut values = Vec::new();
    let mut width = None;
    for (row, record) in reader.records().enumerate() {
        let record = record
            .with_context(|| format!("{}: row {} is not valid CSV", path.display(), row + 1))?;
        let parsed: Vec<Option<f64>> = record.iter().map(|s| s.parse::<f64>().ok()).collect();
        if row == 0 && parsed.iter().any(Option::is_none) {
            continue; // a header
        }
        let w = *width.get_or_insert(record.len());
        anyhow::ensure!(
            record.len() == w,
            "{}: row {} has {} columns, earlier rows have {w}",
            path.display(),
            row + 1,
            record.len()
        );
        anyhow::ensure!(
            w % 2 == 0 && w > 0,
            "{}: rows have {w} columns; a pair needs an even number (x then f(x), d columns each)",
            path.display()
        );
        for (col, (v, s)) in parsed.iter().zip(record.iter()).enumerate() {
            match v {
                Some(v) if v.is_finite() => values.push(*v),
                _ => anyhow::bail!(
                    "{}: row {}, column {}: `{s}` is not a finite number",
                    path.display(),
                    row + 1,
                    col + 1
                ),
            }
        }
    }
    let Some(w) = width else {
        anyhow::bail!("{}: no pairs in the file", path.display());
    };
    let dim = w / 2;
    let (mut states, mut next_states) = (Vec::new(), Vec::new());
    for row in values.chunks(w) {
        states.extend_from_slice(&row[..dim]);
        next_states.extend_from_slice(&row[dim..]);
    }
    Ok(CsvPairs {
        dim,
        states,
        next_states,
    })
}
