//! Errors of the systems crate.

use std::path::PathBuf;

/// A system definition that cannot be read or does not make sense.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    /// The file could not be read.
    #[error("{}: cannot read the file: {message}", file.display())]
    Io {
        /// The file.
        file: PathBuf,
        /// What the operating system said.
        message: String,
    },
    /// The file is not valid TOML for a system, or has unknown or missing fields.
    #[error("{}: {message}", file.display())]
    Parse {
        /// The file.
        file: PathBuf,
        /// The parser's message, which names the line, column and field.
        message: String,
    },
    /// The file parses but a value is inconsistent.
    #[error("{}: field `{field}` {message}", file.display())]
    Invalid {
        /// The file.
        file: PathBuf,
        /// The offending field, as a TOML path.
        field: String,
        /// What is wrong and what would be right.
        message: String,
    },
    /// No built-in system of that name.
    #[error(
        "unknown system `{0}`; built-in systems are sp, dp, mg, seir, pde (or give a path to a .toml file)"
    )]
    Unknown(String),
}

/// A request that does not fit a system (wrong parameter name, wrong state length...).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum UsageError {
    /// A parameter name the system does not have.
    #[error("system `{system}` has no parameter `{name}`; its parameters are {known:?}")]
    UnknownParameter {
        /// The system.
        system: String,
        /// The unknown name.
        name: String,
        /// The names it has.
        known: Vec<String>,
    },
    /// A vector of the wrong length.
    #[error("{what} needs {expected} values for system `{system}`, got {got}")]
    WrongLength {
        /// The system.
        system: String,
        /// What was given (`x0`, `parameters`...).
        what: String,
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// A NaN or infinite value.
    #[error("{what}[{index}] is not a finite number ({value})")]
    NonFinite {
        /// What was given.
        what: String,
        /// Position.
        index: usize,
        /// The value.
        value: f64,
    },
    /// A parameter that must be positive is not.
    #[error("parameter `{name}` of system `{system}` must be positive, got {value}")]
    NonPositive {
        /// The system.
        system: String,
        /// Parameter name.
        name: String,
        /// The value.
        value: f64,
    },
}
