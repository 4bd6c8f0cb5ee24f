//! `lilad predict --x0-file`: rollouts of many initial states under one encoded context.
//!
//! The states are rolled out `--chunk` at a time ([`AdaptedInContext::rollout_chunks`]) and
//! each chunk is written into the output arrays before the next starts, so memory holds the
//! initial states and one chunk's rollouts whatever their number:
//!
//! ```text
//! --out FILE.npy            float64 [states, steps + 1, d]   x_0 .. x_steps
//! --gamma-out FILE.npy      float64 [states, steps]          gamma of each step (LILAD)
//! --lyapunov-out FILE.npy   float64 [states, steps + 1]      V(x_k | C) (LILAD)
//! ```
//!
//! Each array is written to a temporary file beside its path and renamed when every chunk is
//! in: an interrupted run leaves the old file or none, never part of one. The certificates of
//! the rollouts are summarised in the JSON written on stdout.

use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use lilad_certify::{AdaptedInContext, Certificate, InContextRollout};
use lilad_dataset::atomic::{NamedTempFile, temporary_beside};
use serde::Serialize;

/// Initial states `[S, d]` from `path`: a `.npy` array `[S, d]` (float32 or float64) or CSV,
/// one state a row (a first row that is not all numbers is a header). Errors name the file,
/// the row and the column.
pub fn read_initial_states(path: &Path, d: usize) -> Result<Vec<f64>> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let (width, values) = if is_npy {
        lilad_dataset::recorded::read_npy_rows(
            path,
            &format!(
                "initial states are a 2-dimensional [states, {d}] array, one state a row \
                 (np.save(path, x0.reshape(-1, {d})))"
            ),
        )?
    } else {
        let (width, values, _) =
            lilad_dataset::recorded::read_csv_matrix(path).map_err(|err| match err {
                lilad_dataset::RecordedError::TooShort { .. } => {
                    anyhow::anyhow!("{}: no initial states in the file", path.display())
                }
                other => other.into(),
            })?;
        (width, values)
    };
    ensure!(
        !values.is_empty(),
        "{}: no initial states in the file",
        path.display()
    );
    ensure!(
        width == d,
        "{}: row 1 has {width} columns, the model's states have {d}: one initial state a row, \
         {d} columns",
        path.display()
    );
    Ok(values)
}

/// A float64 `.npy` array of a shape known up front, filled in row blocks in any order and
/// renamed into place by [`finish`](Self::finish); dropped before that, the temporary file is
/// removed.
struct NpyStream {
    path: PathBuf,
    file: BufWriter<NamedTempFile>,
    /// Byte offset of element 0 (after the header).
    data: u64,
    /// Values of one row of the leading axis.
    row: usize,
}

impl NpyStream {
    /// A temporary file beside `path` holding zeros of `shape`.
    fn create(option: &str, path: &Path, shape: &[usize]) -> Result<Self> {
        let cannot = || {
            format!(
                "{option}: cannot write {} (does its folder exist?)",
                path.display()
            )
        };
        let file = temporary_beside(path).with_context(cannot)?;
        ndarray_npy::write_zeroed_npy::<f64, _>(file.as_file(), shape).with_context(cannot)?;
        let elements: u64 = shape.iter().map(|&n| n as u64).product();
        let length = file.as_file().metadata().with_context(cannot)?.len();
        Ok(Self {
            path: path.to_owned(),
            file: BufWriter::new(file),
            data: length - 8 * elements,
            row: shape[1..].iter().product(),
        })
    }

    /// Writes `values` (whole rows) from row `first` on.
    fn write_rows(&mut self, first: usize, values: impl Iterator<Item = f64>) -> Result<()> {
        let offset = self.data + 8 * (first * self.row) as u64;
        self.file.seek(SeekFrom::Start(offset))?;
        for v in values {
            self.file.write_all(&v.to_le_bytes())?;
        }
        Ok(())
    }

    /// Flushes and renames the file into place.
    fn finish(self) -> Result<()> {
        let cannot = || format!("cannot move {} into place", self.path.display());
        let file = self
            .file
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(cannot)?;
        file.as_file().sync_all().with_context(cannot)?;
        file.persist(&self.path)
            .map_err(|e| e.error)
            .with_context(cannot)?;
        Ok(())
    }
}

/// Where a batch goes and how it is cut.
pub struct BatchOutput<'a> {
    /// The states' array.
    pub out: &'a Path,
    /// `gamma`'s array, if asked for.
    pub gamma: Option<&'a Path>,
    /// `V`'s array, if asked for.
    pub lyapunov: Option<&'a Path>,
    /// States a chunk.
    pub chunk: usize,
}

/// What the certificates of a batch say, in the JSON.
#[derive(Serialize, Default)]
pub struct CertificateSummary {
    /// Rollouts whose certificate holds (both checks).
    pub held: usize,
    /// Rollouts where it does not.
    pub failed: usize,
    /// The first of them (up to 100), by row of the initial-states file (0-based).
    pub failed_states: Vec<usize>,
    /// Mean share of attenuated steps.
    pub mean_attenuated_fraction: f64,
    /// Smallest `gamma` of any step.
    pub min_gamma: f64,
    /// Largest `V(x_{k+1}) / V(x_k)` of any step that ends outside the band.
    pub max_ratio: f64,
    /// Steps where the safe fallback `gamma = 0` was taken, in all.
    pub fallback_steps: usize,
    /// Steps that end in the band `{V <= B}`, in all.
    pub band_steps: usize,
}

impl CertificateSummary {
    fn add(&mut self, index: usize, c: &Certificate) {
        if c.holds() {
            self.held += 1;
        } else {
            self.failed += 1;
            if self.failed_states.len() < 100 {
                self.failed_states.push(index);
            }
        }
        let n = (self.held + self.failed) as f64;
        self.mean_attenuated_fraction +=
            (c.attenuated_fraction - self.mean_attenuated_fraction) / n;
        self.min_gamma = if n == 1.0 {
            c.min_gamma
        } else {
            self.min_gamma.min(c.min_gamma)
        };
        self.max_ratio = self.max_ratio.max(c.max_ratio);
        self.fallback_steps += c.fallback_steps;
        self.band_steps += c.band_steps;
    }
}

/// Rolls out every state of `x0` (`[S, d]`, in the coordinates `adapted` takes and gives),
/// writes the arrays and returns the certificates' summary (`None` for ICL). Progress goes to
/// stderr, a line a chunk.
pub fn roll_out(
    adapted: &AdaptedInContext<'_>,
    x0: &[f64],
    d: usize,
    steps: usize,
    output: &BatchOutput<'_>,
    certified: bool,
) -> Result<Option<CertificateSummary>> {
    let states = x0.len() / d;
    if !certified && (output.gamma.is_some() || output.lyapunov.is_some()) {
        bail!("--gamma-out and --lyapunov-out need a LILAD model: an ICL model has no gamma or V");
    }
    let mut out = NpyStream::create("--out", output.out, &[states, steps + 1, d])?;
    let mut gamma = output
        .gamma
        .map(|p| NpyStream::create("--gamma-out", p, &[states, steps]))
        .transpose()?;
    let mut lyapunov = output
        .lyapunov
        .map(|p| NpyStream::create("--lyapunov-out", p, &[states, steps + 1]))
        .transpose()?;
    let mut summary = CertificateSummary::default();
    let chunks = states.div_ceil(output.chunk);
    adapted.rollout_chunks(
        x0,
        steps,
        output.chunk,
        |first, rollouts: Vec<InContextRollout>| {
            out.write_rows(
                first,
                rollouts.iter().flat_map(|r| r.states.iter().copied()),
            )?;
            let certificates = rollouts.iter().filter_map(|r| r.certified.as_ref());
            for (k, c) in certificates.clone().enumerate() {
                summary.add(first + k, &c.certificate);
            }
            if let Some(gamma) = &mut gamma {
                gamma.write_rows(first, certificates.clone().flat_map(|c| c.gamma.clone()))?;
            }
            if let Some(lyapunov) = &mut lyapunov {
                let values = certificates.flat_map(|c| c.lyapunov.iter().map(|&v| f64::from(v)));
                lyapunov.write_rows(first, values)?;
            }
            if chunks > 1 {
                eprintln!(
                    "rolled out {} of {states} states",
                    (first + rollouts.len()).min(states)
                );
            }
            anyhow::Ok(())
        },
    )?;
    out.finish()?;
    gamma.map(NpyStream::finish).transpose()?;
    lyapunov.map(NpyStream::finish).transpose()?;
    Ok(certified.then_some(summary))
}
