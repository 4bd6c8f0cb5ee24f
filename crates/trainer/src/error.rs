//! [`TrainError`]: what stops a training run.

use std::path::PathBuf;

use lilad_icl_transformer::ModelError;

/// Why a run cannot start, continue or be saved.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A configuration field is wrong.
    #[error("training config: field `{field}` {message}")]
    Config {
        /// The field, dotted for nested tables (`dynamics.learning_rate`).
        field: String,
        /// What is wrong and what would be right.
        message: String,
    },
    /// A configuration file cannot be parsed or is invalid.
    #[error("{}: {message}", path.display())]
    ConfigFile {
        /// The file.
        path: PathBuf,
        /// The parser's or validator's message.
        message: String,
    },
    /// The pool does not fit the configuration.
    #[error("pool: {0}")]
    Pool(String),
    /// A model error (shapes, weights, saving).
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A file-system error.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The run directory holds a run of another configuration.
    #[error(
        "{}: this directory holds a run of another configuration; train in another directory \
         (or delete this one to start over)",
        path.display()
    )]
    OtherRun {
        /// The run's configuration file.
        path: PathBuf,
    },
    /// Another run is training in the run directory (it holds the directory's lock).
    #[error(
        "{}: another run is training in this directory; wait for it to finish, or train in \
         another directory",
        path.display()
    )]
    Busy {
        /// The run directory.
        path: PathBuf,
    },
    /// The run directory holds an unfinished run of this configuration, and the run was not
    /// asked to resume it.
    #[error(
        "{}: holds an unfinished run of this configuration; resume it to continue",
        path.display()
    )]
    Unfinished {
        /// The run directory.
        path: PathBuf,
    },
    /// A checkpoint that cannot be read or does not belong to this run.
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The run was asked to stop ([`RunOptions::stop`](crate::RunOptions)) before it finished.
    #[error(
        "{}: training stopped at step {step} as asked; resume the run to continue it from {}",
        path.display(),
        checkpoint.as_ref().map_or("the start (no checkpoint written yet)".to_string(), |p| p.display().to_string())
    )]
    Stopped {
        /// The run directory.
        path: PathBuf,
        /// The steps done when it stopped.
        step: u64,
        /// The latest checkpoint, where a resumed run continues.
        checkpoint: Option<PathBuf>,
    },
    /// The loss became NaN or infinite.
    #[error(
        "step {step}: the {what} became {value}; the run stopped. The last good checkpoint is {}; lower the learning rate or enable grad_clip and resume from it",
        checkpoint.as_ref().map_or("none (no checkpoint written yet)".to_string(), |p| p.display().to_string())
    )]
    NonFinite {
        /// The step whose loss is not finite.
        step: u64,
        /// Which quantity.
        what: &'static str,
        /// Its value.
        value: f32,
        /// The last checkpoint written, left intact.
        checkpoint: Option<PathBuf>,
    },
}

impl TrainError {
    pub(crate) fn io(
        action: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| TrainError::Io {
            action,
            path,
            source,
        }
    }
}
