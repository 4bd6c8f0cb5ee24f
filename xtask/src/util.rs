//! Helpers shared by the commands.

use std::path::{Path, PathBuf};

use anyhow::Result;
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
