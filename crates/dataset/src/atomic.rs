//! Files that appear whole or not at all.
//!
//! A file is written under a temporary name in its target's directory (so the final rename
//! stays on one file system and replaces the target atomically) and renamed into place when
//! complete. The temporary name is `.{stem}.{random}.partial[.{extension}]`: hidden, unique to
//! one writer (created with `O_EXCL`), and ending in the target's extension for encoders that
//! choose the format from it. A temporary never renamed is removed when dropped, so an error or
//! a panic half-way leaves the target as it was.

use std::io::{self, Write};
use std::path::Path;

pub use tempfile::NamedTempFile;

/// A new, empty temporary file beside `path`, removed on drop unless
/// [`persist`](NamedTempFile::persist)ed (which renames it to `path`).
///
/// Its permissions are those `File::create` would give (the process's umask applies), not
/// the owner-only mode of `tempfile`'s default, since the file becomes a result that others
/// may read.
pub fn temporary_beside(path: &Path) -> io::Result<NamedTempFile> {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let suffix = match path.extension() {
        Some(extension) => format!(".partial.{}", extension.to_string_lossy()),
        None => ".partial".to_owned(),
    };
    let prefix = format!(".{stem}.");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(&suffix);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    builder.tempfile_in(dir)
}

/// Writes `contents` to `path` atomically: a temporary file beside it, then a rename.
pub fn write_atomic(path: &Path, contents: &[u8]) -> io::Result<()> {
    let mut file = temporary_beside(path)?;
    file.write_all(contents)?;
    file.persist(path).map(drop).map_err(|err| err.error)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn a_written_file_replaces_the_target_and_leaves_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("table.json");
        write_atomic(&path, b"old").unwrap();
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        assert_eq!(names(dir.path()), ["table.json"]);
    }

    #[test]
    fn an_unfinished_temporary_is_removed_and_the_target_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("states.npy");
        write_atomic(&path, b"kept").unwrap();
        {
            let mut partial = temporary_beside(&path).unwrap();
            partial.write_all(b"half").unwrap();
            let name = partial.path().file_name().unwrap().to_string_lossy();
            assert!(
                name.starts_with(".states.") && name.ends_with(".partial.npy"),
                "{name}"
            );
            assert_eq!(names(dir.path()).len(), 2);
        }
        assert_eq!(names(dir.path()), ["states.npy"]);
        assert_eq!(std::fs::read(&path).unwrap(), b"kept");
    }

    #[test]
    fn two_temporaries_of_one_path_never_share_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model");
        let (a, b) = (
            temporary_beside(&path).unwrap(),
            temporary_beside(&path).unwrap(),
        );
        assert_ne!(a.path(), b.path());
        assert!(
            a.path()
                .file_name()
                .unwrap()
                .to_string_lossy()
                .ends_with(".partial")
        );
    }

    #[cfg(unix)]
    #[test]
    fn results_are_readable_as_created_files_are() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let (atomic, plain) = (dir.path().join("a"), dir.path().join("b"));
        write_atomic(&atomic, b"x").unwrap();
        std::fs::write(&plain, b"x").unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&atomic), mode(&plain));
    }

    #[test]
    fn a_missing_directory_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(write_atomic(&dir.path().join("no/such/file.csv"), b"x").is_err());
    }
}
