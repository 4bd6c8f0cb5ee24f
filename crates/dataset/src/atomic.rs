//! Files that appear whole or not at all, and stay so after a power cut.
//!
//! A file is written under a temporary name in its target's directory (so the final rename
//! stays on one file system and replaces the target atomically) and renamed into place when
//! complete. The temporary name is `.{stem}.{random}.partial[.{extension}]`: hidden, unique to
//! one writer (created with `O_EXCL`), and ending in the target's extension for encoders that
//! choose the format from it. A temporary never renamed is removed when dropped, so an error or
//! a panic half-way leaves the target as it was.
//!
//! Every rename into place goes through [`persist`] (or [`persist_path`]), which makes it
//! durable: the temporary's data are flushed to the disk before the rename, and the directory
//! entry the rename wrote after it. Without the first, a power cut can leave the new name on an
//! empty or partial file (the file system may commit the rename before the data); without the
//! second, the rename itself may be lost. Both are `fsync` on unix; elsewhere the file's flush
//! is the platform's `sync_all`, and directories are not synced (the standard library cannot
//! open one there to flush it).

use std::fs::File;
use std::io::{self, Write};
use std::path::Path;

pub use tempfile::{NamedTempFile, TempPath};

/// A new, empty temporary file beside `path`, removed on drop unless moved into place by
/// [`persist`] (which renames it to `path`, durably).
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
    builder.tempfile_in(parent_of(path))
}

/// Writes `contents` to `path` atomically and durably: a temporary file beside it, then
/// [`persist`].
pub fn write_atomic(path: &Path, contents: &[u8]) -> io::Result<()> {
    let mut file = temporary_beside(path)?;
    file.write_all(contents)?;
    persist(file, path)
}

/// Moves the complete temporary `file` (from [`temporary_beside`]) to `path`: its data synced
/// to the disk, then the rename, then the directory holding both synced, so that after a
/// crash or a power cut `path` is the old file or the whole new one. On an error the
/// temporary is removed and `path` left as it was (unless the rename was done and only the
/// directory's sync failed: then `path` is new, and may not survive a power cut).
///
/// Callers that buffer must flush into `file` first (`BufWriter::into_inner`).
pub fn persist(file: NamedTempFile, path: &Path) -> io::Result<()> {
    file.as_file().sync_all()?;
    file.persist(path).map_err(|err| err.error)?;
    sync_parent(path)
}

/// [`persist`] for a temporary known by its path alone (written by an encoder that opens the
/// file itself): the file is opened again to sync it.
pub fn persist_path(temporary: TempPath, path: &Path) -> io::Result<()> {
    File::open(&temporary)?.sync_all()?;
    temporary.persist(path).map_err(|err| err.error)?;
    sync_parent(path)
}

/// Flushes the entries of directory `dir` (the names renamed or created in it) to the disk.
/// On unix an `fsync` of the directory, an error if it cannot be opened; elsewhere nothing
/// (see the module's documentation).
pub fn sync_dir(dir: &Path) -> io::Result<()> {
    #[cfg(unix)]
    {
        File::open(dir)?.sync_all()
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        Ok(())
    }
}

/// [`sync_dir`] of the directory holding `path`: after a rename to `path`, what makes the
/// rename survive a power cut.
pub fn sync_parent(path: &Path) -> io::Result<()> {
    sync_dir(parent_of(path))
}

/// Flushes every file under the directory `dir` and every directory in it, `dir` included,
/// to the disk: what a directory written in full and then renamed into place as a whole
/// needs before its rename, as [`persist`] does for a file. Links are not followed.
pub fn sync_tree(dir: &Path) -> io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let kind = entry.file_type()?;
        if kind.is_dir() {
            sync_tree(&entry.path())?;
        } else if kind.is_file() {
            File::open(entry.path())?.sync_all()?;
        }
    }
    sync_dir(dir)
}

/// The directory holding `path`: its parent, or `.` for a bare file name.
fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    }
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
    fn persist_moves_the_whole_file_into_place_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pool.bin");
        write_atomic(&path, b"old").unwrap();
        // Buffered, as the pool writer does: what `persist` syncs is what was flushed.
        let mut out = std::io::BufWriter::new(temporary_beside(&path).unwrap());
        let contents: Vec<u8> = (0..100_000u32).flat_map(|i| i.to_le_bytes()).collect();
        out.write_all(&contents).unwrap();
        persist(out.into_inner().unwrap(), &path).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), contents);
        assert_eq!(names(dir.path()), ["pool.bin"]);
    }

    #[test]
    fn persist_path_moves_a_file_an_encoder_wrote_by_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("figure.png");
        let temporary = temporary_beside(&path).unwrap().into_temp_path();
        std::fs::write(&temporary, b"drawn").unwrap();
        persist_path(temporary, &path).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"drawn");
        assert_eq!(names(dir.path()), ["figure.png"]);
    }

    #[cfg(unix)]
    #[test]
    fn syncing_a_directory_opens_it() {
        let dir = tempfile::tempdir().unwrap();
        sync_dir(dir.path()).unwrap();
        let err = sync_dir(&dir.path().join("gone")).unwrap_err();
        assert_eq!(err.kind(), std::io::ErrorKind::NotFound);
    }

    #[test]
    fn a_tree_is_synced_file_by_file_and_left_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("model");
        std::fs::create_dir_all(model.join("dynamics")).unwrap();
        std::fs::write(model.join("trained.json"), b"{}").unwrap();
        std::fs::write(model.join("dynamics").join("model.bpk"), b"weights").unwrap();
        sync_tree(&model).unwrap();
        assert_eq!(names(&model), ["dynamics", "trained.json"]);
        assert_eq!(
            std::fs::read(model.join("dynamics").join("model.bpk")).unwrap(),
            b"weights"
        );
        assert!(sync_tree(&dir.path().join("gone")).is_err());
    }

    #[test]
    fn a_bare_file_name_is_synced_in_the_working_directory() {
        assert_eq!(parent_of(Path::new("table.json")), Path::new("."));
        assert_eq!(parent_of(Path::new("out/table.json")), Path::new("out"));
    }

    #[test]
    fn a_missing_directory_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(write_atomic(&dir.path().join("no/such/file.csv"), b"x").is_err());
    }
}
