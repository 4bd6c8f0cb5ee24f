//! The five systems of the paper, embedded from `data/systems/*.toml` so the crate works on its
//! own; the files in the repository are the ones to copy and edit for a variant. The crate
//! includes them from `crates/systems/data/`, symbolic links to the repository's files, so a
//! packaged crate carries them.

use std::path::Path;

use crate::error::SpecError;
use crate::spec::SystemSpec;

/// `(name, file contents)` of the built-in systems, in the paper's order.
const FILES: [(&str, &str); 5] = [
    ("sp", include_str!("../data/sp.toml")),
    ("dp", include_str!("../data/dp.toml")),
    ("mg", include_str!("../data/mg.toml")),
    ("seir", include_str!("../data/seir.toml")),
    ("pde", include_str!("../data/pde.toml")),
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
    ///
    /// ```
    /// use lilad_systems::SystemSpec;
    ///
    /// let dp = SystemSpec::load("dp").unwrap(); // a built-in system
    /// assert_eq!((dp.dim(), dp.state_names[0].as_str()), (4, "theta1"));
    /// assert!(SystemSpec::load("no-such-system").is_err());
    /// ```
    ///
    /// ```no_run
    /// // A system file: a copy of one in `data/systems/`, edited.
    /// let variant = lilad_systems::SystemSpec::load("my-systems/dp-heavy.toml").unwrap();
    /// ```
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
