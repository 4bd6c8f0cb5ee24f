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
    #[error("{}: not a lilad pool file (wrong magic bytes)", path.display())]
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

/// Recorded trajectories that cannot be read or made into a pool ([`crate::recorded`]).
///
/// Every message names the file, and the row and column where there is one.
#[derive(Debug, thiserror::Error)]
pub enum RecordedError {
    /// An operating-system error.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A directory without task directories.
    #[error(
        "{}: no task directories{}; lay the data out as DIR/<task>/<trajectory>.csv (or .npy), one directory per operating condition",
        path.display(),
        if *loose_files > 0 { format!(" ({loose_files} trajectory files lie directly in it: move them into a task directory)") } else { String::new() }
    )]
    NoTasks {
        /// The directory.
        path: PathBuf,
        /// Trajectory files found directly in it.
        loose_files: usize,
    },
    /// A task directory without trajectory files.
    #[error("{}: no .csv or .npy trajectory in this task directory", path.display())]
    EmptyTask {
        /// The task directory.
        path: PathBuf,
    },
    /// A trajectory of another dimension than the first one read.
    #[error("{}: {found}-dimensional states, but {} has {expected}; every task must record the same state", path.display(), first.display())]
    Dimension {
        /// The file.
        path: PathBuf,
        /// Its dimension.
        found: usize,
        /// The dimension of the first file.
        expected: usize,
        /// The first file read.
        first: PathBuf,
    },
    /// A trajectory without a single pair.
    #[error("{}: {rows} row(s); a trajectory needs at least 2 rows to make a state/next-state pair", path.display())]
    TooShort {
        /// The file.
        path: PathBuf,
        /// Rows found.
        rows: usize,
    },
    /// A CSV row with another number of values than the first.
    #[error("{}: line {line} has {found} values, expected {expected} like the rows before it", path.display())]
    Ragged {
        /// The file.
        path: PathBuf,
        /// Line in the file (1-based).
        line: u64,
        /// Values on it.
        found: usize,
        /// Values of the first row (or header).
        expected: usize,
    },
    /// NaN or infinity.
    #[error("{}: {row}, column {column} is {value}; every value must be a finite number (drop or interpolate the sample)", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// Where (`line 7` for CSV, `row 6 (0-based)` for `.npy`).
        row: String,
        /// Column (with its header name where there is one).
        column: String,
        /// The value as written.
        value: String,
    },
    /// A CSV field that is not a number.
    #[error("{}: line {line}, column {column}: `{value}` is not a number", path.display())]
    NotANumber {
        /// The file.
        path: PathBuf,
        /// Line in the file (1-based).
        line: u64,
        /// Column (with its header name where there is one).
        column: String,
        /// The field.
        value: String,
    },
    /// A CSV file the parser rejects.
    #[error("{}: {message}", path.display())]
    Csv {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A `.npy` file that cannot be read as a `[T, d]` float matrix.
    #[error("{}: {detail}", path.display())]
    Npy {
        /// The file.
        path: PathBuf,
        /// What is wrong and how to fix it.
        detail: String,
    },
    /// Trajectories that do not make a pool (too few tasks for the hold-out, too few pairs).
    #[error("{}: {detail}", path.display())]
    Pool {
        /// The directory read.
        path: PathBuf,
        /// What is wrong and how to fix it.
        detail: String,
    },
}

/// The most characters of a file's contents an error quotes ([`quoted`]).
pub const QUOTE_LIMIT: usize = 200;

/// `text` (a file's contents, or a parser's message that quotes them) as an error may quote
/// it: whole when it has at most [`QUOTE_LIMIT`] characters, else its first and last
/// `QUOTE_LIMIT / 2` with an ellipsis between and the total length after. A file's field or
/// header can be any length; a message about it stays a few lines.
///
/// ```
/// use lilad_dataset::quoted;
///
/// assert_eq!(quoted("1.5e"), "1.5e");
/// let long = quoted(&"[".repeat(100_000));
/// assert!(long.len() < 300 && long.contains("…") && long.contains("100000 characters"));
/// ```
pub fn quoted(text: &str) -> String {
    let length = text.chars().count();
    if length <= QUOTE_LIMIT {
        return text.to_owned();
    }
    let half = QUOTE_LIMIT / 2;
    let head: String = text.chars().take(half).collect();
    let tail: String = text.chars().skip(length - half).collect();
    format!("{head} … {tail} ({length} characters in all)")
}
