//! Cache entries shared by processes: an advisory lock per entry, held while the entry is
//! trained or loaded.
//!
//! Two runs on one results directory train each model once: the second to reach an entry
//! waits until the first has finished it, then finds the model there and loads it, instead of
//! taking the first one's checkpoints for a torn entry. The lock is the operating system's
//! ([`std::fs::File::lock`]) on a file beside the entry, `<entry>.lock`, so it is released
//! when its holder exits, however it exits. The holder writes `<host> <pid>` into the file,
//! so that `--status` can say who trains an entry ([`holder`]); the words outlive the lock,
//! and only a held lock makes them current.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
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
    Ok(held(file))
}

/// The lock `file`, now held, with this process written into it as its holder. The record is
/// for people reading `--status`; failing to write it leaves the lock as good.
fn held(mut file: File) -> EntryLock {
    let record = format!("{} {}\n", this_host(), std::process::id());
    let _ = file
        .set_len(0)
        .and_then(|()| file.rewind())
        .and_then(|()| file.write_all(record.as_bytes()));
    EntryLock { _file: file }
}

/// This machine's host name (`unknown-host` when the system gives none).
pub fn this_host() -> String {
    #[cfg(unix)]
    let name = nix::unistd::gethostname()
        .ok()
        .and_then(|name| name.into_string().ok());
    #[cfg(not(unix))]
    let name = std::env::var("COMPUTERNAME").ok();
    name.unwrap_or_else(|| "unknown-host".into())
}

/// Who holds the lock of the cache entry `dir`: `None` when no one does (or there is no lock
/// file), `Some(record)` when another process (or another lock of this one) holds it, with the
/// `<host> <pid>` its holder wrote, `None` inside when it wrote none yet.
pub fn holder(dir: &Path) -> Result<Option<Option<String>>> {
    let path = lock_path(dir);
    let mut file = match File::open(&path) {
        Ok(file) => file,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(err) => return Err(err).with_context(|| format!("opening {}", path.display())),
    };
    match file.try_lock_shared() {
        Ok(()) => Ok(None),
        Err(TryLockError::WouldBlock) => {
            let mut record = String::new();
            let _ = file.read_to_string(&mut record);
            let record = record.trim();
            Ok(Some((!record.is_empty()).then(|| record.to_string())))
        }
        Err(TryLockError::Error(err)) => {
            Err(err).with_context(|| format!("checking the lock {}", path.display()))
        }
    }
}

/// Locks the cache entry `dir` if no one holds it: `None` when another holder has it (another
/// process, or another lock of this one), without waiting.
pub fn try_lock_entry(dir: &Path) -> Result<Option<EntryLock>> {
    let (file, path) = open_lock(dir)?;
    match file.try_lock() {
        Ok(()) => Ok(Some(held(file))),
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
