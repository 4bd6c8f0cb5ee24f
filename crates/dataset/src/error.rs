//! Errors of pool files.

use std::path::PathBuf;

/// A pool file that cannot be written, read or trusted.
#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    /// An operating-system error.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Not a pool file at all.
    #[error("{}: not a lilad pool file (wrong magic bytes); generate one with `cargo xtask generate`", path.display())]
    NotAPool {
        /// The file.
        path: PathBuf,
    },
    /// A pool written by another version of the format.
    #[error("{}: pool format version {found}, this build reads version {expected}; regenerate the pool", path.display())]
    Version {
        /// The file.
        path: PathBuf,
        /// Version in the file.
        found: u32,
        /// Version this build reads.
        expected: u32,
    },
    /// The file is shorter or longer than its header says.
    #[error("{}: file is truncated or padded: the header announces {expected} bytes, the file has {found}", path.display())]
    Length {
        /// The file.
        path: PathBuf,
        /// Bytes the header implies.
        expected: u64,
        /// Bytes on disk.
        found: u64,
    },
    /// The header or the data are damaged.
    #[error("{}: corrupted pool: {detail}", path.display())]
    Corrupted {
        /// The file.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
    /// The data contain NaN or infinity.
    #[error("{}: task {task}, pair {pair}, coordinate {coordinate} is not finite ({value})", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// Task index.
        task: usize,
        /// Pair index within the task.
        pair: usize,
        /// Coordinate (`0..d` for the state, `d..2d` for the next state).
        coordinate: usize,
        /// The value.
        value: f32,
    },
    /// Pairs handed to [`crate::TaskPool::from_pairs`] that do not make a pool.
    #[error("cannot build a pool of `{system}` from these pairs: {detail}")]
    InvalidPairs {
        /// The pool's system name.
        system: String,
        /// What is wrong.
        detail: String,
    },
    /// A valid pool of another system, or of another definition of the same system.
    #[error("{}: {detail}", path.display())]
    WrongSystem {
        /// The file.
        path: PathBuf,
        /// What differs.
        detail: String,
    },
}
