//! The five systems of the paper, embedded from `data/systems/*.toml` so the crate works on its
//! own; the files in the repository are the ones to copy and edit for a variant.

use std::path::Path;

use crate::error::SpecError;
use crate::spec::SystemSpec;

/// `(name, file contents)` of the built-in systems, in the paper's order.
const FILES: [(&str, &str); 5] = [
    ("sp", include_str!("../../../data/systems/sp.toml")),
    ("dp", include_str!("../../../data/systems/dp.toml")),
    ("mg", include_str!("../../../data/systems/mg.toml")),
    ("seir", include_str!("../../../data/systems/seir.toml")),
    ("pde", include_str!("../../../data/systems/pde.toml")),
];

/// Names of the built-in systems, in the paper's order.
pub const BUILTIN_SYSTEMS: [&str; 5] = ["sp", "dp", "mg", "seir", "pde"];

impl SystemSpec {
    /// A built-in system by name (`sp`, `dp`, `mg`, `seir`, `pde`).
    pub fn builtin(name: &str) -> Result<Self, SpecError> {
        let (_, text) = FILES
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| SpecError::Unknown(name.to_string()))?;
        Self::from_toml_str(text, Path::new("data/systems").join(format!("{name}.toml")))
    }

    /// A built-in name, or else a path to a `.toml` file.
    pub fn load(name_or_path: &str) -> Result<Self, SpecError> {
        if BUILTIN_SYSTEMS.contains(&name_or_path) {
            Self::builtin(name_or_path)
        } else if name_or_path.ends_with(".toml") || Path::new(name_or_path).exists() {
            Self::from_file(name_or_path)
        } else {
            Err(SpecError::Unknown(name_or_path.to_string()))
        }
    }
}
