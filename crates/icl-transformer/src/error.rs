//! [`ModelError`]: what can go wrong building, feeding, saving or loading a
//! model.

use std::path::{Path, PathBuf};

/// An error from an in-context model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The configuration cannot be built.
    #[error("invalid model configuration: {0}")]
    InvalidConfig(String),

    /// An input tensor's shape does not fit the model.
    #[error("{what} has shape {got:?}, expected {expected}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// Its shape.
        got: Vec<usize>,
        /// What the model needs, in words (e.g. `[batch, pairs, 2]`).
        expected: String,
    },

    /// A prompt holds more pairs than the position table covers.
    #[error(
        "{what} has {pairs} pairs, but the model takes at most {max} (max_context = {max_context})"
    )]
    TooManyPairs {
        /// Which input.
        what: &'static str,
        /// Number of pairs given.
        pairs: usize,
        /// The most the model accepts.
        max: usize,
        /// The model's `max_context`.
        max_context: usize,
    },

    /// A query asked for a context prefix the cache does not hold.
    #[error(
        "context prefix {prefix} is out of range: the cache holds {cached} pairs and the model conditions on at most {max_context}"
    )]
    PrefixOutOfRange {
        /// The prefix length asked for.
        prefix: usize,
        /// Number of pairs in the cache.
        cached: usize,
        /// The model's `max_context`.
        max_context: usize,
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
    #[error("parsing the configuration {path}: {message}")]
    ConfigFile {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },

    /// Saved weights could not be read, or do not fit the configuration
    /// saved beside them.
    #[error("weights {path} do not fit the configuration ({config}): {message}")]
    Weights {
        /// The weights file.
        path: PathBuf,
        /// A summary of the configuration the weights were loaded into.
        config: String,
        /// What mismatched.
        message: String,
    },
}

impl ModelError {
    /// This error as one of the configuration file `path` it was read from: an
    /// [`InvalidConfig`](Self::InvalidConfig) becomes a [`ConfigFile`](Self::ConfigFile)
    /// naming the file; any other is returned as it is.
    pub fn in_config_file(self, path: &Path) -> Self {
        match self {
            Self::InvalidConfig(message) => Self::ConfigFile {
                path: path.to_owned(),
                message,
            },
            other => other,
        }
    }
}
