//! Pools from recorded trajectories: a user's own system, many runs under unknown conditions.
//!
//! ```text
//! DIR/<task>/<trajectory>.csv   rows of d numbers (a header of state names is optional)
//! DIR/<task>/<trajectory>.npy   a [T, d] array, float32 or float64
//! ```
//! One directory per task (one operating condition: one drone, one battery, one grid operating
//! point), one file per recorded trajectory in it, each row the state at a fixed sampling
//! interval. Consecutive rows make state/next-state pairs `(x_t, x_{t+1})`.
//!
//! The method needs the equilibrium at the origin, `f(0) = 0`: [`TrajectorySet::shift`]
//! subtracts a known equilibrium `x*` from every state, and [`TrajectorySet::equilibrium_check`]
//! says whether the data settle near the origin.
//!
//! [`TrajectorySet::to_pool`] holds out `K` tasks chosen with a seed (kept whole, as
//! trajectories, for evaluation) and turns every other task's pairs into a pool task: all its
//! pairs, shuffled with the seed, cut to the same number `N` for every task. The result is a
//! [`TaskPool`] in the usual file format, whose header records where the data came from.

use std::path::{Path, PathBuf};

use lilad_systems::rng::{Purpose, stream};
use ndarray::Array2;
use ndarray_npy::{ReadDataError, ReadNpyError, ReadableElement};
use rand::seq::SliceRandom;

use crate::error::{RecordedError, quoted};
use crate::format::{HeldOutHeader, RecordedHeader};
use crate::pool::{RECORDED_FINGERPRINT, TaskPool};

/// One recorded trajectory.
///
/// # Shapes
/// - `states`: `[T, dim]` row-major, `T >= 2`.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// The file's name (for messages and tables).
    pub name: String,
    /// State dimension `d`.
    pub dim: usize,
    /// The rows, `[T, d]`.
    pub states: Vec<f64>,
}

impl Trajectory {
    /// Number of rows `T`.
    pub fn rows(&self) -> usize {
        self.states.len() / self.dim.max(1)
    }

    /// The `pairs` pairs `[x_t, x_{t+1}]` for `t` in `start..start + pairs`, one a row of
    /// `2 d` values (what a test-time context file holds); `None` when row `start + pairs` is
    /// past the trajectory's end.
    ///
    /// # Shapes
    /// - output: `[pairs, 2 d]`, row-major
    pub fn context(&self, start: usize, pairs: usize) -> Option<Vec<f64>> {
        let end = start.checked_add(pairs)?;
        if end >= self.rows() {
            return None;
        }
        Some(
            (start..end)
                .flat_map(|t| self.state(t).iter().chain(self.state(t + 1)).copied())
                .collect(),
        )
    }

    /// Row `t`, `[d]`.
    pub fn state(&self, t: usize) -> &[f64] {
        &self.states[t * self.dim..(t + 1) * self.dim]
    }

    /// Number of state/next-state pairs, `T - 1`.
    pub fn pairs(&self) -> usize {
        self.rows().saturating_sub(1)
    }
}

/// One task: the trajectories recorded under one operating condition.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedTask {
    /// The task (its directory's name).
    pub name: String,
    /// Its trajectories, in file-name order.
    pub trajectories: Vec<Trajectory>,
}

impl RecordedTask {
    /// Pairs over all trajectories.
    pub fn pairs(&self) -> usize {
        self.trajectories.iter().map(Trajectory::pairs).sum()
    }
}

/// Every task read from a directory.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectorySet {
    /// The directory read.
    pub source: PathBuf,
    /// State dimension `d`, the same for every trajectory.
    pub dim: usize,
    /// State names from a CSV header (empty when no file had one).
    pub state_names: Vec<String>,
    /// Tasks, in directory-name order.
    pub tasks: Vec<RecordedTask>,
    /// The equilibrium subtracted so far ([`Self::shift`]), `[d]`.
    pub shift: Vec<f64>,
}

/// How far the data settle from the origin ([`TrajectorySet::equilibrium_check`]).
#[derive(Clone, Debug, PartialEq)]
pub struct EquilibriumCheck {
    /// Mean of the trajectories' last rows, `[d]`: where the data settle.
    pub final_mean: Vec<f64>,
    /// `|final_mean|`.
    pub final_mean_norm: f64,
    /// Root mean square of `|x|` over every row: the data's scale.
    pub rms_norm: f64,
}

impl EquilibriumCheck {
    /// `|final_mean|` above this share of the data's scale means the trajectories settle
    /// somewhere else than the origin.
    pub const TOLERANCE: f64 = 0.5;

    /// Whether the trajectories settle near the origin.
    pub fn settles_near_origin(&self) -> bool {
        self.final_mean_norm <= Self::TOLERANCE * self.rms_norm
    }

    /// The shift that would move the settling point to the origin, in the data's own
    /// coordinates (`shift` already applied added back), each value to 4 decimals and joined
    /// by `separator`.
    pub fn settling_point(&self, shift: &[f64], separator: &str) -> String {
        self.final_mean
            .iter()
            .zip(shift)
            .map(|(m, s)| format!("{:.4}", m + s))
            .collect::<Vec<_>>()
            .join(separator)
    }

    /// `the trajectories do not settle near the origin: ...`, what the check found, for the
    /// error or warning of a front end that then says how to fix it.
    pub fn finding(&self) -> String {
        format!(
            "the trajectories do not settle near the origin: their last rows average {:.3} \
             from it, against a typical |x| of {:.3}. The method needs the equilibrium at the \
             origin (f(0) = 0)",
            self.final_mean_norm, self.rms_norm
        )
    }
}

/// The file extensions read as trajectories.
const EXTENSIONS: [&str; 2] = ["csv", "npy"];

impl TrajectorySet {
    /// Reads every task directory of `dir` and every `.csv` / `.npy` trajectory in them.
    ///
    /// Errors name the file, and the row and column where there is one: an empty directory,
    /// a task without trajectories, a value that is not a finite number, ragged rows, a
    /// trajectory of one row, trajectories of different dimension, an unreadable `.npy`.
    pub fn read_dir(dir: &Path) -> Result<Self, RecordedError> {
        let mut task_dirs = Vec::new();
        let mut loose_files = 0;
        for entry in sorted_entries(dir)? {
            if entry.is_dir() {
                task_dirs.push(entry);
            } else if is_trajectory_file(&entry) {
                loose_files += 1;
            }
        }
        if task_dirs.is_empty() {
            return Err(RecordedError::NoTasks {
                path: dir.to_owned(),
                loose_files,
            });
        }
        let mut set = Self {
            source: dir.to_owned(),
            dim: 0,
            state_names: Vec::new(),
            tasks: Vec::with_capacity(task_dirs.len()),
            shift: Vec::new(),
        };
        // The first trajectory read fixes the dimension every other must have.
        let mut first: Option<PathBuf> = None;
        for task_dir in task_dirs {
            let files: Vec<PathBuf> = sorted_entries(&task_dir)?
                .into_iter()
                .filter(|p| p.is_file() && is_trajectory_file(p))
                .collect();
            if files.is_empty() {
                return Err(RecordedError::EmptyTask { path: task_dir });
            }
            let mut trajectories = Vec::with_capacity(files.len());
            for file in files {
                let (trajectory, names) = read_trajectory(&file)?;
                match &first {
                    None => {
                        set.dim = trajectory.dim;
                        first = Some(file.clone());
                    }
                    Some(first) if trajectory.dim != set.dim => {
                        return Err(RecordedError::Dimension {
                            path: file,
                            found: trajectory.dim,
                            expected: set.dim,
                            first: first.clone(),
                        });
                    }
                    Some(_) => {}
                }
                if set.state_names.is_empty() {
                    set.state_names = names;
                }
                trajectories.push(trajectory);
            }
            set.tasks.push(RecordedTask {
                name: file_name(&task_dir),
                trajectories,
            });
        }
        set.shift = vec![0.0; set.dim];
        Ok(set)
    }

    /// Number of trajectories over all tasks.
    pub fn trajectories(&self) -> usize {
        self.tasks.iter().map(|t| t.trajectories.len()).sum()
    }

    /// Number of rows over all trajectories.
    pub fn rows(&self) -> usize {
        self.all_trajectories().map(Trajectory::rows).sum()
    }

    /// Number of pairs over all tasks.
    pub fn pairs(&self) -> usize {
        self.tasks.iter().map(RecordedTask::pairs).sum()
    }

    fn all_trajectories(&self) -> impl Iterator<Item = &Trajectory> {
        self.tasks.iter().flat_map(|t| &t.trajectories)
    }

    /// Subtracts the equilibrium `x*` from every state, so that the origin is the equilibrium.
    #[track_caller]
    pub fn shift(&mut self, equilibrium: &[f64]) {
        assert_eq!(
            equilibrium.len(),
            self.dim,
            "the equilibrium has the states' dimension"
        );
        for trajectory in self.tasks.iter_mut().flat_map(|t| &mut t.trajectories) {
            for row in trajectory.states.chunks_mut(self.dim) {
                for (v, s) in row.iter_mut().zip(equilibrium) {
                    *v -= s;
                }
            }
        }
        for (total, s) in self.shift.iter_mut().zip(equilibrium) {
            *total += s;
        }
    }

    /// Where the trajectories settle against the data's scale.
    pub fn equilibrium_check(&self) -> EquilibriumCheck {
        let d = self.dim;
        let mut final_mean = vec![0.0; d];
        let (mut squares, mut rows) = (0.0, 0usize);
        for trajectory in self.all_trajectories() {
            for (m, v) in final_mean
                .iter_mut()
                .zip(trajectory.state(trajectory.rows() - 1))
            {
                *m += v;
            }
            squares += trajectory.states.iter().map(|v| v * v).sum::<f64>();
            rows += trajectory.rows();
        }
        let count = self.trajectories().max(1) as f64;
        final_mean.iter_mut().for_each(|m| *m /= count);
        EquilibriumCheck {
            final_mean_norm: final_mean.iter().map(|v| v * v).sum::<f64>().sqrt(),
            final_mean,
            rms_norm: (squares / rows.max(1) as f64).sqrt(),
        }
    }

    /// The tasks a pool holds out for evaluation unless told otherwise: a fifth of them, at
    /// least one, and never so many that fewer than the two the trainer needs remain (0 for a
    /// set of two tasks or fewer).
    pub fn default_holdout(&self) -> usize {
        let count = self.tasks.len();
        (count / 5).max(1).min(count.saturating_sub(2))
    }

    /// The pool of the tasks not held out, and the `holdout` tasks held out (chosen with
    /// `seed`), as a [`TaskPool`] named `system`.
    ///
    /// Every training task contributes `pairs_per_task` of its pairs, drawn without
    /// replacement with `seed`; by default the number of pairs of the task with the fewest.
    /// At least two tasks must remain for training (the trainer validates on one of them).
    pub fn to_pool(
        &self,
        system: &str,
        holdout: usize,
        seed: u64,
        pairs_per_task: Option<usize>,
        sampling_interval: Option<f64>,
    ) -> Result<TaskPool, RecordedError> {
        let invalid = |detail: String| RecordedError::Pool {
            path: self.source.clone(),
            detail,
        };
        let count = self.tasks.len();
        if holdout + 2 > count {
            return Err(invalid(format!(
                "{count} tasks cannot hold {holdout} out for evaluation and leave the two or \
                 more the trainer needs (one to train on, one to validate on): hold out at most \
                 {} or record more tasks",
                count.saturating_sub(2)
            )));
        }
        let mut order: Vec<usize> = (0..count).collect();
        order.shuffle(&mut stream(seed, Purpose::Other, 0));
        let mut held_out_ids = order[..holdout].to_vec();
        held_out_ids.sort_unstable();
        let train_ids: Vec<usize> = (0..count).filter(|i| !held_out_ids.contains(i)).collect();

        let fewest = train_ids
            .iter()
            .map(|&i| (self.tasks[i].pairs(), i))
            .min()
            .expect("at least two training tasks");
        let n = match pairs_per_task {
            Some(0) => return Err(invalid("pairs per task: at least 1".into())),
            Some(n) if n > fewest.0 => {
                return Err(invalid(format!(
                    "{n} pairs per task, but training task `{}` has only {} pairs; give at \
                     most {} or leave it out (every task then gives as many as the task with \
                     the fewest)",
                    self.tasks[fewest.1].name, fewest.0, fewest.0
                )));
            }
            Some(n) => n,
            None => fewest.0,
        };
        let d = self.dim;
        let mut states = Vec::with_capacity(train_ids.len() * n * d);
        let mut next_states = Vec::with_capacity(train_ids.len() * n * d);
        for &i in &train_ids {
            let task = &self.tasks[i];
            let mut pairs: Vec<(usize, usize)> = task
                .trajectories
                .iter()
                .enumerate()
                .flat_map(|(k, tr)| (0..tr.pairs()).map(move |t| (k, t)))
                .collect();
            pairs.shuffle(&mut stream(seed, Purpose::Shuffle, i as u64));
            for &(k, t) in &pairs[..n] {
                let trajectory = &task.trajectories[k];
                states.extend(trajectory.state(t).iter().map(|&v| v as f32));
                next_states.extend(trajectory.state(t + 1).iter().map(|&v| v as f32));
            }
        }
        let mut pool = TaskPool::from_pairs(system, d, n, states, next_states)
            .map_err(|err| invalid(err.to_string()))?;
        // Held-out rows are stored as f32: round them now, so that a saved and reloaded pool
        // equals this one.
        let held_out: Vec<RecordedTask> = held_out_ids
            .iter()
            .map(|&i| RecordedTask {
                name: self.tasks[i].name.clone(),
                trajectories: self.tasks[i]
                    .trajectories
                    .iter()
                    .map(|tr| Trajectory {
                        states: tr.states.iter().map(|&v| f64::from(v as f32)).collect(),
                        ..tr.clone()
                    })
                    .collect(),
            })
            .collect();
        pool.header.seed = seed;
        pool.header.spec_fingerprint = RECORDED_FINGERPRINT.to_string();
        pool.header.recorded = Some(RecordedHeader {
            source: self.source.display().to_string(),
            task_names: train_ids
                .iter()
                .map(|&i| self.tasks[i].name.clone())
                .collect(),
            state_names: self.state_names.clone(),
            shift: self.shift.clone(),
            sampling_interval,
            held_out: held_out
                .iter()
                .map(|task| HeldOutHeader {
                    name: task.name.clone(),
                    trajectories: task
                        .trajectories
                        .iter()
                        .map(|tr| (tr.name.clone(), tr.rows()))
                        .collect(),
                })
                .collect(),
        });
        pool.held_out = held_out;
        debug_assert!(pool.header.recorded_fits());
        Ok(pool)
    }
}

/// The entries of `dir`, sorted by name, hidden ones left out.
fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, RecordedError> {
    let io = |source| RecordedError::Io {
        path: dir.to_owned(),
        source,
    };
    let mut entries = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        if !file_name(&path).starts_with('.') {
            entries.push(path);
        }
    }
    entries.sort();
    Ok(entries)
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn is_trajectory_file(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Reads one trajectory file (`.csv` or `.npy`), with the CSV header's state names if any.
pub fn read_trajectory(path: &Path) -> Result<(Trajectory, Vec<String>), RecordedError> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let (dim, states, names) = if is_npy {
        let (dim, states) = read_npy_matrix(path)?;
        (dim, states, Vec::new())
    } else {
        read_csv_matrix(path)?
    };
    let trajectory = Trajectory {
        name: file_name(path),
        dim,
        states,
    };
    if trajectory.rows() < 2 {
        return Err(RecordedError::TooShort {
            path: path.to_owned(),
            rows: trajectory.rows(),
        });
    }
    Ok((trajectory, names))
}

/// A CSV matrix: `(columns, rows row-major, header names)`. Rows are file lines; a first line
/// that is not all numbers is the header.
pub fn read_csv_matrix(path: &Path) -> Result<(usize, Vec<f64>, Vec<String>), RecordedError> {
    let mut rows = CsvRows::open(path)?;
    let mut values = Vec::new();
    while let Some(row) = rows.next_row()? {
        values.extend_from_slice(row.values);
    }
    if rows.dim() == 0 {
        return Err(RecordedError::TooShort {
            path: path.to_owned(),
            rows: 0,
        });
    }
    Ok((rows.dim, values, rows.names))
}

/// The rows of a CSV matrix one at a time, for a file too large to hold: the rules of
/// [`read_csv_matrix`] (a first line that is not all numbers is the header, `#` starts a
/// comment, every row as wide as the first, every value a finite number), checked row by row.
///
/// ```
/// # let dir = tempfile::tempdir()?;
/// # let path = dir.path().join("x0.csv");
/// std::fs::write(&path, "theta,omega\n0.1,0\n# a comment\n-0.2,0.5\n")?;
/// let mut rows = lilad_dataset::recorded::CsvRows::open(&path)?;
/// assert_eq!(rows.next_row()?.unwrap().values, [0.1, 0.0]);
/// let row = rows.next_row()?.unwrap();
/// assert_eq!((row.values, row.line()), (&[-0.2, 0.5][..], 4));
/// assert_eq!(row.names, ["theta", "omega"]);
/// assert!(rows.next_row()?.is_none());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct CsvRows {
    path: PathBuf,
    reader: csv::Reader<std::fs::File>,
    record: csv::StringRecord,
    names: Vec<String>,
    /// Values a row: the header's or the first row's width, 0 before either is read.
    dim: usize,
    row: Vec<f64>,
    /// Where the reader began reading the row last read: its byte offset in the file.
    byte: u64,
}

/// One row of a [`CsvRows`].
#[derive(Debug)]
pub struct CsvRow<'a> {
    /// Its values, `[d]`.
    pub values: &'a [f64],
    /// The header's names (empty without a header).
    pub names: &'a [String],
    path: &'a Path,
    byte: u64,
}

impl CsvRow<'_> {
    /// The line of the file the row is on: 1-based, as an editor counts, the header and
    /// comment lines included. Counted from the file itself (`line_at`): for an error's
    /// message, not for every row.
    pub fn line(&self) -> u64 {
        line_at(self.path, self.byte)
    }
}

/// The 1-based line of the first record the CSV reader reads from byte `byte` on.
///
/// The reader's own line count cannot be used: it gives the line where it began reading, so
/// the first of the comment lines before a record, and it counts a `\r\n` ending late. The
/// file is read from its start: lines that end before `byte`, hold nothing after it but the
/// line ending, or (from `byte` on) are comments or empty are passed over. `0` where the file
/// cannot be read again.
fn line_at(path: &Path, byte: u64) -> u64 {
    use std::io::BufRead;
    let Ok(file) = std::fs::File::open(path) else {
        return 0;
    };
    let mut reader = std::io::BufReader::new(file);
    let (mut line, mut start, mut text) = (1, 0u64, Vec::new());
    loop {
        text.clear();
        match reader.read_until(b'\n', &mut text) {
            Ok(0) | Err(_) => return line,
            Ok(n) => {
                let end = start + n as u64;
                let from = usize::try_from(byte.saturating_sub(start)).map_or(n, |f| f.min(n));
                let blank = text[from..].iter().all(|&b| b == b'\r' || b == b'\n');
                let comment = start >= byte && text.first() == Some(&b'#');
                if end > byte && !blank && !comment {
                    return line;
                }
                (line, start) = (line + 1, end);
            }
        }
    }
}

impl CsvRows {
    /// Opens `path`; nothing is read yet.
    pub fn open(path: &Path) -> Result<Self, RecordedError> {
        let reader = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .trim(csv::Trim::All)
            .comment(Some(b'#'))
            .from_path(path)
            .map_err(|err| csv_error(path, err))?;
        Ok(Self {
            path: path.to_owned(),
            reader,
            record: csv::StringRecord::new(),
            names: Vec::new(),
            dim: 0,
            row: Vec::new(),
            byte: 0,
        })
    }

    /// Values a row (0 until the header or the first row is read).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The next row, `None` at the end of the file.
    pub fn next_row(&mut self) -> Result<Option<CsvRow<'_>>, RecordedError> {
        loop {
            let read = self.reader.read_record(&mut self.record);
            if !read.map_err(|err| csv_error(&self.path, err))? {
                return Ok(None);
            }
            self.byte = self.record.position().map_or(0, csv::Position::byte);
            let first = self.dim == 0 && self.names.is_empty();
            if first && self.record.iter().any(|v| v.parse::<f64>().is_err()) {
                self.names = self.record.iter().map(str::to_string).collect();
                self.dim = self.names.len();
                continue;
            }
            self.parse_record()?;
            return Ok(Some(CsvRow {
                values: &self.row,
                names: &self.names,
                path: &self.path,
                byte: self.byte,
            }));
        }
    }

    /// The current record's values into `row`, or the error naming its line and column.
    fn parse_record(&mut self) -> Result<(), RecordedError> {
        let path = &self.path;
        let line = || line_at(path, self.byte);
        if self.dim == 0 {
            self.dim = self.record.len();
        }
        if self.record.len() != self.dim {
            return Err(RecordedError::Ragged {
                path: path.to_owned(),
                line: line(),
                found: self.record.len(),
                expected: self.dim,
            });
        }
        self.row.clear();
        for (column, text) in self.record.iter().enumerate() {
            match text.parse::<f64>() {
                Ok(v) if v.is_finite() => self.row.push(v),
                Ok(_) => {
                    return Err(RecordedError::NonFinite {
                        path: path.to_owned(),
                        row: format!("line {}", line()),
                        column: column_label(&self.names, column),
                        value: quoted(text),
                    });
                }
                Err(_) => {
                    return Err(RecordedError::NotANumber {
                        path: path.to_owned(),
                        line: line(),
                        column: column_label(&self.names, column),
                        value: quoted(text),
                    });
                }
            }
        }
        Ok(())
    }
}

fn column_label(names: &[String], column: usize) -> String {
    match names.get(column) {
        Some(name) => format!("{} (`{}`)", column + 1, quoted(name)),
        None => (column + 1).to_string(),
    }
}

fn csv_error(path: &Path, err: csv::Error) -> RecordedError {
    let message = err.to_string();
    match err.into_kind() {
        csv::ErrorKind::Io(source) => RecordedError::Io {
            path: path.to_owned(),
            source,
        },
        _ => RecordedError::Csv {
            path: path.to_owned(),
            message: quoted(&message),
        },
    }
}

/// What lilad reads of a `.npy` file's elements, and how to save others so.
pub(crate) const NPY_TYPES: &str =
    "lilad reads float32 or float64 (save with np.save(path, x.astype(np.float64)))";

/// A `.npy` matrix `[T, d]` of float32 or float64: `(d, rows row-major)`.
pub fn read_npy_matrix(path: &Path) -> Result<(usize, Vec<f64>), RecordedError> {
    read_npy_rows(
        path,
        "a trajectory is a 2-dimensional [T, d] array (one row per sample; reshape a single \
         state series with x.reshape(-1, 1))",
    )
}

/// A `.npy` matrix of float32 or float64, `(columns, rows row-major)`, with `shape` (what the
/// rows are, the shape and the fix) in the error for an array of another dimension.
pub fn read_npy_rows(path: &Path, shape: &str) -> Result<(usize, Vec<f64>), RecordedError> {
    let npy = |detail: String| RecordedError::Npy {
        path: path.to_owned(),
        detail,
    };
    let explain = |err: ReadNpyError| match err {
        ReadNpyError::WrongNdim(_, found) => {
            npy(format!("holds a {found}-dimensional array; {shape}"))
        }
        ReadNpyError::WrongDescriptor(descr) => npy(format!(
            "holds elements of type {}; {NPY_TYPES}",
            quoted(&descr.to_string())
        )),
        // The parser's messages quote the header, which a damaged file makes any length.
        other => npy(quoted(&other.to_string())),
    };
    let io = |source| RecordedError::Io {
        path: path.to_owned(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    check_npy_header_length(path, &mut file)?;
    let array: Array2<Float> = match ndarray_npy::ReadNpyExt::read_npy(file) {
        Ok(array) => array,
        Err(ReadNpyError::Io(source)) => return Err(io(source)),
        Err(other) => return Err(explain(other)),
    };
    let dim = array.ncols();
    if dim == 0 {
        return Err(npy(format!("has no columns; {shape}")));
    }
    // `iter` walks the logical (row-major) order whatever the file's memory order.
    let values: Vec<f64> = array.iter().map(|v| v.0).collect();
    if let Some(at) = values.iter().position(|v| !v.is_finite()) {
        return Err(RecordedError::NonFinite {
            path: path.to_owned(),
            row: format!("row {} (0-based)", at / dim),
            column: format!("{} (0-based)", at % dim),
            value: values[at].to_string(),
        });
    }
    Ok((dim, values))
}

/// Refuses a `.npy` file whose header runs past the file's end: ndarray-npy allocates the
/// header length the file declares before it reads the header (up to 4 GiB in a version 2 or
/// 3 file). The format fixes the preamble: 6 bytes of magic and 2 of version, then the header
/// length, a little-endian `u16` in version 1 and a `u32` after. A preamble that is not one
/// is left for ndarray-npy to name. `file` (opened from `path`) is left at its start.
pub(crate) fn check_npy_header_length(
    path: &Path,
    file: &mut std::fs::File,
) -> Result<(), RecordedError> {
    use std::io::{Read, Seek};
    let io = |source| RecordedError::Io {
        path: path.to_owned(),
        source,
    };
    let file_len = file.metadata().map_err(io)?.len();
    let mut preamble = Vec::with_capacity(12);
    file.by_ref()
        .take(12)
        .read_to_end(&mut preamble)
        .map_err(io)?;
    file.rewind().map_err(io)?;
    let declared = match preamble.as_slice() {
        [b'\x93', b'N', b'U', b'M', b'P', b'Y', 1, _, a, b, ..] => {
            10 + u64::from(u16::from_le_bytes([*a, *b]))
        }
        [b'\x93', b'N', b'U', b'M', b'P', b'Y', 2 | 3, _, a, b, c, d] => {
            12 + u64::from(u32::from_le_bytes([*a, *b, *c, *d]))
        }
        _ => return Ok(()),
    };
    if declared > file_len {
        return Err(RecordedError::Npy {
            path: path.to_owned(),
            detail: format!(
                "its header claims to end at byte {declared}, past the end of the file \
                 ({file_len} bytes): the file is damaged"
            ),
        });
    }
    Ok(())
}

/// A float32 or float64 element of a `.npy` array, as `f64`.
///
/// ndarray-npy allocates the length a header declares before it reads the data, so a header
/// of a few bytes could claim terabytes. This element reads what the file holds first, and
/// hands it to `f64`'s reader (or `f32`'s, for the other descriptor) only when it holds at
/// least 4 bytes for every declared element: the allocation is then at most twice the file.
#[derive(Clone, Copy, Debug)]
struct Float(f64);

impl ReadableElement for Float {
    fn read_to_end_exact_vec<R: std::io::Read>(
        mut reader: R,
        descriptor: &py_literal::Value,
        len: usize,
    ) -> Result<Vec<Self>, ReadDataError> {
        let mut bytes = Vec::new();
        reader.read_to_end(&mut bytes)?;
        if len.checked_mul(4).is_none_or(|needed| needed > bytes.len()) {
            return Err(ReadDataError::MissingData);
        }
        match f64::read_to_end_exact_vec(bytes.as_slice(), descriptor, len) {
            Ok(values) => Ok(values.into_iter().map(Float).collect()),
            Err(ReadDataError::WrongDescriptor(_)) => {
                f32::read_to_end_exact_vec(bytes.as_slice(), descriptor, len)
                    .map(|values| values.into_iter().map(|v| Float(v.into())).collect())
            }
            Err(err) => Err(err),
        }
    }
}

/// Writes `[rows, columns]` row-major values as a float64 `.npy` file, atomically (a temporary
/// file beside `path`, then a rename).
#[track_caller]
pub fn write_npy_matrix(path: &Path, columns: usize, values: &[f64]) -> Result<(), RecordedError> {
    assert!(
        columns > 0 && values.len().is_multiple_of(columns),
        "values fill whole rows"
    );
    let array = Array2::from_shape_vec((values.len() / columns, columns), values.to_vec())
        .expect("the shape fits the values");
    let mut bytes = Vec::new();
    ndarray_npy::WriteNpyExt::write_npy(&array, &mut bytes).map_err(|err| RecordedError::Npy {
        path: path.to_owned(),
        detail: err.to_string(),
    })?;
    crate::atomic::write_atomic(path, &bytes).map_err(|source| RecordedError::Io {
        path: path.to_owned(),
        source,
    })
}
