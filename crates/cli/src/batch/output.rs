//! The arrays of a batch, written as one unit.
//!
//! Each array is written to a temporary beside its path (`.NAME.XXXXXX.partial.npy`,
//! registered with [`crate::interrupt`] so a signal removes it). When every chunk is in,
//! [`Outputs::commit`] finishes them all, then, with the interruption handler held
//! off: removes an existing `--out`, renames `--gamma-out` and `--lyapunov-out` into place,
//! and `--out` last, each by `lilad_dataset::atomic::persist` (synced before its rename, its
//! directory after). Hence the rule: **an `--out` is only ever beside the `--gamma-out` and
//! `--lyapunov-out` of its own run.** An error or an interruption before the renames leaves
//! every old file as it was and no temporary; an I/O error during them leaves no `--out`
//! (its partners may be new), so a present `--out` means a complete set.

use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use lilad_dataset::atomic::{NamedTempFile, persist, temporary_beside};

use crate::interrupt::{self, Pending};

/// A float64 `.npy` array of a shape known up front, in a temporary file filled in row blocks.
struct NpyStream {
    option: &'static str,
    path: PathBuf,
    file: BufWriter<NamedTempFile>,
    pending: Pending,
    /// Byte offset of element 0 (after the header).
    data: u64,
    /// Values of one row of the leading axis.
    row: u64,
}

impl NpyStream {
    /// A registered temporary file beside `path` holding zeros of `shape`.
    fn create(option: &'static str, path: &Path, shape: &[usize]) -> Result<Self> {
        let cannot = || {
            format!(
                "{option}: cannot write {} (does its folder exist?)",
                path.display()
            )
        };
        let (file, pending) = interrupt::create(
            || temporary_beside(path),
            |file: &NamedTempFile| file.path().to_owned(),
        )
        .with_context(cannot)?;
        ndarray_npy::write_zeroed_npy::<f64, _>(file.as_file(), shape).with_context(cannot)?;
        let elements: u64 = shape.iter().map(|&n| n as u64).product();
        let length = file.as_file().metadata().with_context(cannot)?.len();
        Ok(Self {
            option,
            path: path.to_owned(),
            file: BufWriter::new(file),
            pending,
            data: length - 8 * elements,
            row: shape[1..].iter().map(|&n| n as u64).product(),
        })
    }

    /// Writes `values` (whole rows) from row `first` on.
    fn write_rows(&mut self, first: usize, values: impl Iterator<Item = f64>) -> Result<()> {
        let cannot = || format!("{}: cannot write {}", self.option, self.path.display());
        let offset = self.data + 8 * first as u64 * self.row;
        self.file
            .seek(SeekFrom::Start(offset))
            .with_context(cannot)?;
        for v in values {
            self.file.write_all(&v.to_le_bytes()).with_context(cannot)?;
        }
        Ok(())
    }

    /// The complete temporary, flushed and on disk, with its registration.
    fn finish(self) -> Result<(&'static str, PathBuf, NamedTempFile, Pending)> {
        let cannot = || format!("{}: cannot write {}", self.option, self.path.display());
        let file = self
            .file
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(cannot)?;
        Ok((self.option, self.path, file, self.pending))
    }
}

/// The arrays of a batch: `--out` first, then the partners asked for.
pub struct Outputs {
    streams: Vec<NpyStream>,
}

impl Outputs {
    /// The temporaries of `outputs` (`(option, path, shape)`, `--out` first), after checking
    /// that the paths are distinct files.
    pub fn create(outputs: &[(&'static str, &Path, Vec<usize>)]) -> Result<Self> {
        for (k, (option, path, _)) in outputs.iter().enumerate() {
            if path.is_dir() {
                bail!(
                    "{option}: {} is a folder; name the .npy file to write",
                    path.display()
                );
            }
            let same = |other: &Path| absolute(other) == absolute(path);
            if let Some((other, _, _)) = outputs[..k].iter().find(|(_, p, _)| same(p)) {
                bail!(
                    "{option} and {other} both name {}: give each array its own file",
                    path.display()
                );
            }
        }
        let streams = outputs
            .iter()
            .map(|(option, path, shape)| NpyStream::create(option, path, shape))
            .collect::<Result<_>>()?;
        Ok(Self { streams })
    }

    /// Writes rows from row `first` on: `values[k]` into array `k` (in the order given to
    /// [`create`](Self::create)).
    pub fn write_rows<'a>(
        &mut self,
        first: usize,
        values: impl IntoIterator<Item = Box<dyn Iterator<Item = f64> + 'a>>,
    ) -> Result<()> {
        for (stream, values) in self.streams.iter_mut().zip(values) {
            stream.write_rows(first, values)?;
        }
        Ok(())
    }

    /// Every array renamed into place, `--out` last (the module's rule).
    pub fn commit(self) -> Result<()> {
        let mut files = Vec::new();
        let mut registrations = Vec::new();
        for stream in self.streams {
            let (option, path, file, pending) = stream.finish()?;
            files.push((option, path, file));
            registrations.push(pending);
        }
        let result = {
            let mut registered = interrupt::lock();
            let temporaries: Vec<PathBuf> = files.iter().map(|f| f.2.path().to_owned()).collect();
            let result = rename_out_last(files);
            // Renamed or removed either way: nothing of these is left for the handler.
            registered.retain(|p| !temporaries.contains(p));
            result
        };
        // After the lock is released: each unregisters itself, taking the lock.
        drop(registrations);
        result
    }
}

/// Removes the old `--out` (`files[0]`'s path), renames the others into place and `--out`
/// last. On an error the temporaries not yet renamed are dropped, so removed.
fn rename_out_last(mut files: Vec<(&'static str, PathBuf, NamedTempFile)>) -> Result<()> {
    let out = files.remove(0);
    match std::fs::remove_file(&out.1) {
        Ok(()) => {}
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => {}
        Err(err) => {
            let message = format!("{}: cannot replace {}", out.0, out.1.display());
            return Err(anyhow::Error::new(err).context(message));
        }
    }
    for (option, path, file) in files.into_iter().chain([out]) {
        persist(file, &path).with_context(|| {
            format!(
                "{option}: cannot move the new {} into place",
                path.display()
            )
        })?;
    }
    Ok(())
}

/// `path` made absolute (not resolving links), to compare two options' paths.
fn absolute(path: &Path) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Names in `dir`, sorted.
    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn a_failed_rename_of_a_partner_leaves_no_out_beside_the_old_partners() {
        let dir = tempfile::tempdir().unwrap();
        let (out, gamma, v) = (
            dir.path().join("out.npy"),
            dir.path().join("gamma.npy"),
            dir.path().join("v.npy"),
        );
        for path in [&out, &gamma, &v] {
            std::fs::write(path, b"old").unwrap();
        }
        let outputs = Outputs::create(&[
            ("--out", out.as_path(), vec![1, 2, 2]),
            ("--gamma-out", gamma.as_path(), vec![1, 1]),
            ("--lyapunov-out", v.as_path(), vec![1, 2]),
        ])
        .unwrap();
        // `--lyapunov-out` becomes a folder with a file in it after the checks: its rename
        // fails after `--gamma-out`'s succeeded.
        std::fs::remove_file(&v).unwrap();
        std::fs::create_dir(&v).unwrap();
        std::fs::write(v.join("keep"), b"").unwrap();
        let err = outputs.commit().unwrap_err().to_string();
        assert!(err.contains("--lyapunov-out"), "{err}");
        assert!(!out.exists(), "a new or old --out beside a new --gamma-out");
        assert_ne!(std::fs::read(&gamma).unwrap(), b"old");
        assert_eq!(names(dir.path()), ["gamma.npy", "v.npy"]);
        assert!(interrupt::lock().iter().all(|p| !p.starts_with(dir.path())));
    }

    #[test]
    fn a_set_committed_replaces_every_old_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let (out, gamma) = (dir.path().join("out.npy"), dir.path().join("gamma.npy"));
        std::fs::write(&out, b"old").unwrap();
        std::fs::write(&gamma, b"old").unwrap();
        let mut outputs = Outputs::create(&[
            ("--out", out.as_path(), vec![1, 2, 1]),
            ("--gamma-out", gamma.as_path(), vec![1, 1]),
        ])
        .unwrap();
        outputs
            .write_rows(
                0,
                [
                    Box::new([1.0, 2.0].into_iter()) as Box<dyn Iterator<Item = f64>>,
                    Box::new([0.5].into_iter()) as Box<dyn Iterator<Item = f64>>,
                ],
            )
            .unwrap();
        outputs.commit().unwrap();
        let states: ndarray::Array3<f64> = ndarray_npy::read_npy(&out).unwrap();
        assert_eq!(states.iter().copied().collect::<Vec<_>>(), [1.0, 2.0]);
        let gammas: ndarray::Array2<f64> = ndarray_npy::read_npy(&gamma).unwrap();
        assert_eq!(gammas[[0, 0]], 0.5);
        assert_eq!(names(dir.path()), ["gamma.npy", "out.npy"]);
    }

    #[test]
    fn two_options_naming_one_file_or_a_folder_are_refused_before_any_file_is_made() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out.npy");
        let err = Outputs::create(&[
            ("--out", out.as_path(), vec![1, 1, 1]),
            ("--gamma-out", out.as_path(), vec![1, 0]),
        ])
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("--gamma-out and --out"), "{err}");
        let err = Outputs::create(&[("--out", dir.path(), vec![1, 1, 1])])
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("is a folder"), "{err}");
        assert!(names(dir.path()).is_empty());
    }
}
