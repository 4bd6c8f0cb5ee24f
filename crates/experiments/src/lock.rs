//! Cache entries shared by processes: an advisory lock per entry, held while the entry is
//! trained or loaded.
//!
//! Two runs on one results directory train each model once: the second to reach an entry
//! waits until the first has finished it, then finds the model there and loads it, instead of
//! taking the first one's checkpoints for a torn entry. The lock is the operating system's
//! ([`std::fs::File::lock`]) on a file beside the entry, `<entry>.lock`, so it is released
//! when its holder exits, however it exits.

use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// An entry's lock, held until dropped.
#[derive(Debug)]
pub struct EntryLock {
    _file: File,
}

/// The lock file of the cache entry `dir`.
pub fn lock_path(dir: &Path) -> PathBuf {
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(".lock");
    dir.with_file_name(name)
}

/// Locks the cache entry `dir`, waiting for a process that holds it; `waiting` is called
/// once, before the wait, when another process holds it.
pub fn lock_entry(dir: &Path, waiting: impl FnOnce()) -> Result<EntryLock> {
    let (file, path) = open_lock(dir)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            waiting();
            file.lock()
                .with_context(|| format!("waiting for the lock {}", path.display()))?;
        }
        Err(TryLockError::Error(err)) => {
            return Err(err).with_context(|| format!("locking {}", path.display()));
        }
    }
    Ok(EntryLock { _file: file })
}

/// Locks the cache entry `dir` if no one holds it: `None` when another holder has it (another
/// process, or another lock of this one), without waiting.
pub fn try_lock_entry(dir: &Path) -> Result<Option<EntryLock>> {
    let (file, path) = open_lock(dir)?;
    match file.try_lock() {
        Ok(()) => Ok(Some(EntryLock { _file: file })),
        Err(TryLockError::WouldBlock) => Ok(None),
        Err(TryLockError::Error(err)) => {
            Err(err).with_context(|| format!("locking {}", path.display()))
        }
    }
}

/// The lock file of `dir`, created (with its directory) when missing, and its path.
fn open_lock(dir: &Path) -> Result<(File, PathBuf)> {
    let path = lock_path(dir);
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("opening the lock {}", path.display()))?;
    Ok((file, path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_waits_until_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let entry = dir.path().join("models").join("sp-icl-0123");
        let first = lock_entry(&entry, || panic!("nobody holds it yet")).unwrap();
        assert!(lock_path(&entry).ends_with("models/sp-icl-0123.lock"));
        let (sender, receiver) = std::sync::mpsc::channel();
        let waiter = {
            let entry = entry.clone();
            std::thread::spawn(move || {
                let mut waited = false;
                let _second = lock_entry(&entry, || waited = true).unwrap();
                sender.send(waited).unwrap();
            })
        };
        // The second holder cannot have it while the first does.
        assert!(
            receiver
                .recv_timeout(std::time::Duration::from_millis(200))
                .is_err()
        );
        drop(first);
        assert!(receiver.recv().unwrap(), "the second lock waited");
        waiter.join().unwrap();
    }

    #[test]
    fn trying_a_held_lock_gives_none_and_a_free_one_the_lock() {
        let dir = tempfile::tempdir().unwrap();
        let entry = dir.path().join("models").join("sp-icl-0123");
        let held = lock_entry(&entry, || panic!("nobody holds it yet")).unwrap();
        assert!(try_lock_entry(&entry).unwrap().is_none());
        drop(held);
        let taken = try_lock_entry(&entry).unwrap();
        assert!(taken.is_some());
        assert!(try_lock_entry(&entry).unwrap().is_none());
    }
}
