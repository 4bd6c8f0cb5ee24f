//! The initial states of `predict`: every one checked before any work, then read from the
//! file a chunk at a time.
//!
//! A state is refused when a value is not finite, or is not finite once moved into the
//! model's `f32` coordinates the way [`lilad_certify::InContextMethod`] moves it
//! (`((x - x*) as f32) / s`, checked by [`ModelRange`]): a `1e39` would become `inf` only inside a chunk, after the work
//! of the chunks before it. The error names the file, the row and the column, 1-based: for a
//! CSV file the file's own line numbers (the header and comment lines counted, as an editor
//! shows them), for a `.npy` file the row of the array, with its NumPy index.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail, ensure};
use lilad_certify::ModelRange;
use lilad_dataset::npy::NpyRows;
use lilad_dataset::recorded::{CsvRow, CsvRows};

/// Rows a block of the checking pass reads from a `.npy` file.
const CHECK_BLOCK: usize = 1 << 16;

/// `--x0`, checked as a state of `--x0-file` is.
pub fn check_x0(range: &ModelRange<'_>, x0: &[f64]) -> Result<()> {
    range
        .check(
            x0,
            |k| format!("--x0: value {}", k + 1),
            "give a state within that range",
        )
        .map_err(anyhow::Error::msg)
}

/// What to do with a bad row of a file.
const FIX_ROW: &str = "drop the row or bring the state within that range";

/// The initial states of `--x0-file`: `.npy` `[states, d]` (float32 or float64) or CSV, one
/// state a row (a first row that is not all numbers is a header).
pub struct InitialStates {
    path: PathBuf,
    d: usize,
    states: usize,
    source: Source,
}

enum Source {
    /// Read by row offsets.
    Npy(NpyRows),
    /// Read in order; `next` is the row the reader is at.
    Csv { rows: CsvRows, next: usize },
}

impl InitialStates {
    /// Opens `path` and checks every state (the width, each value in `range`), keeping none.
    pub fn open(path: &Path, d: usize, range: &ModelRange<'_>) -> Result<Self> {
        let is_npy = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
        let source = if is_npy {
            let shape = format!(
                "initial states are a 2-dimensional [states, {d}] array, one state a row \
                 (np.save(path, x0.reshape(-1, {d})))"
            );
            Source::Npy(NpyRows::open(path, &shape)?)
        } else {
            Source::Csv {
                rows: CsvRows::open(path)?,
                next: 0,
            }
        };
        let mut initial = Self {
            path: path.to_owned(),
            d,
            states: 0,
            source,
        };
        initial.states = initial.check_all(range)?;
        ensure!(
            initial.states > 0,
            "{}: no initial states in the file",
            path.display()
        );
        if let Source::Csv { rows, next } = &mut initial.source {
            (*rows, *next) = (CsvRows::open(path)?, 0);
        }
        Ok(initial)
    }

    /// States in the file.
    pub fn states(&self) -> usize {
        self.states
    }

    /// The checking pass: every row read and checked, the number of rows returned.
    fn check_all(&mut self, range: &ModelRange<'_>) -> Result<usize> {
        let (path, d) = (self.path.clone(), self.d);
        let wide = |width: usize| {
            anyhow::anyhow!(
                "{}: row 1 has {width} columns, the model's states have {d}: one initial state \
                 a row, {d} columns",
                path.display()
            )
        };
        match &mut self.source {
            Source::Npy(rows) => {
                if rows.columns() != d {
                    return Err(wide(rows.columns()));
                }
                for first in (0..rows.rows()).step_by(CHECK_BLOCK) {
                    let count = CHECK_BLOCK.min(rows.rows() - first);
                    check_npy_rows(&path, range, first, &rows.read(first, count)?, d)?;
                }
                Ok(rows.rows())
            }
            Source::Csv { rows, .. } => {
                let mut count = 0;
                while let Some(row) = rows.next_row()? {
                    if row.values.len() != d {
                        return Err(wide(row.values.len()));
                    }
                    range
                        .check(row.values, |k| csv_place(&path, &row, k), FIX_ROW)
                        .map_err(anyhow::Error::msg)?;
                    count += 1;
                }
                Ok(count)
            }
        }
    }

    /// States `first..first + count` (`[count, d]`), in order: a chunk starts where the one
    /// before it ended. Each is checked again, so a file changed since [`open`](Self::open)
    /// is an error, never a state unchecked.
    pub fn read(&mut self, first: usize, count: usize, range: &ModelRange<'_>) -> Result<Vec<f64>> {
        let (path, d) = (&self.path, self.d);
        match &mut self.source {
            Source::Npy(rows) => {
                let values = rows.read(first, count)?;
                check_npy_rows(path, range, first, &values, d)?;
                Ok(values)
            }
            Source::Csv { rows, next } => {
                assert_eq!(*next, first, "chunks are read in order");
                let mut values = Vec::with_capacity(count * d);
                for _ in 0..count {
                    let Some(row) = rows.next_row()? else {
                        bail!(
                            "{}: the file changed during the run: it now ends before its {} \
                             initial states",
                            path.display(),
                            self.states
                        );
                    };
                    ensure!(
                        row.values.len() == d,
                        "{}: the file changed during the run: line {} has {} columns, not {d}",
                        path.display(),
                        row.line(),
                        row.values.len()
                    );
                    range
                        .check(row.values, |k| csv_place(path, &row, k), FIX_ROW)
                        .map_err(anyhow::Error::msg)?;
                    values.extend_from_slice(row.values);
                }
                *next += count;
                Ok(values)
            }
        }
    }
}

/// Rows `[n, d]` of a `.npy` file from row `first` on, checked.
fn check_npy_rows(
    path: &Path,
    range: &ModelRange<'_>,
    first: usize,
    values: &[f64],
    d: usize,
) -> Result<()> {
    for (i, state) in values.chunks(d).enumerate() {
        let row = first + i;
        let place = |k: usize| {
            format!(
                "{}: row {}, column {} (1-based; x0[{row}, {k}] in NumPy)",
                path.display(),
                row + 1,
                k + 1
            )
        };
        range
            .check(state, place, FIX_ROW)
            .map_err(anyhow::Error::msg)?;
    }
    Ok(())
}

/// Where value `k` of a CSV row is: the line as the file counts it, the column with its
/// header name.
fn csv_place(path: &Path, row: &CsvRow<'_>, k: usize) -> String {
    let line = row.line();
    let column = match row.names.get(k) {
        Some(name) => format!("{} (`{}`)", k + 1, lilad_dataset::quoted(name)),
        None => (k + 1).to_string(),
    };
    format!(
        "{}: line {line}, column {column} (1-based: lines as the file counts them, the header \
         and comments included)",
        path.display()
    )
}
