//! [`BaselineError`]: what can go wrong configuring, training, saving or loading a learned
//! baseline (MAML, CVaR).

use std::path::PathBuf;

/// An error from a learned baseline.
#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    /// A configuration field has a value the method cannot use.
    #[error("invalid configuration: `{field}` {message}")]
    InvalidConfig {
        /// The offending field, as spelled in the JSON configuration (`mlp.hidden`, `alpha`, ...).
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },

    /// Training data the method cannot use.
    #[error("invalid training data: {0}")]
    Data(String),

    /// Training produced a non-finite loss.
    #[error("training diverged at step {step}: the loss is {loss}")]
    Diverged {
        /// Meta-step or step.
        step: usize,
        /// The loss.
        loss: f32,
    },

    /// Reading or writing a file failed.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done (`reading`, `writing`, ...).
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },

    /// A saved configuration could not be parsed.
    #[error("parsing {path}: {message}")]
    ConfigFile {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },

    /// Saved weights could not be read, or do not fit the configuration saved beside them.
    #[error("weights {path} do not fit the saved configuration: {message}")]
    Weights {
        /// The weights file.
        path: PathBuf,
        /// What mismatched.
        message: String,
    },
}

impl BaselineError {
    /// An [`InvalidConfig`](Self::InvalidConfig) error.
    pub(crate) fn config(field: &'static str, message: impl Into<String>) -> Self {
        Self::InvalidConfig {
            field,
            message: message.into(),
        }
    }
}
