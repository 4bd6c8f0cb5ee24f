//! Unfinished outputs removed when the process is interrupted (SIGINT, SIGTERM, SIGHUP).
//!
//! A temporary output is registered here from its creation ([`create`]) until it is renamed
//! into place or dropped ([`Pending`]). On a signal, the handler removes every registered file,
//! says so on stderr and exits with status 130: an interrupted run leaves no `.partial` file.
//!
//! Invariant: the list is locked while a temporary is created and registered, and while a set
//! of outputs is renamed into place ([`lock`]), so the handler sees either none of a set's
//! renames or all of them.

use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, OnceLock, PoisonError};

use anyhow::Result;

/// The temporary outputs of this process not yet renamed into place.
static PENDING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

/// Exit status of an interrupted run (128 + SIGINT, as a shell reports it).
const INTERRUPTED: i32 = 130;

/// The registered temporaries, locked: hold it across a set of renames.
pub fn lock() -> MutexGuard<'static, Vec<PathBuf>> {
    // A panic elsewhere while locked leaves a list that is still a list of paths.
    PENDING.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Installs the handler, once per process.
pub fn install() -> Result<()> {
    static INSTALLED: OnceLock<Result<(), String>> = OnceLock::new();
    INSTALLED
        .get_or_init(|| ctrlc::set_handler(on_signal).map_err(|err| err.to_string()))
        .clone()
        .map_err(|err| anyhow::anyhow!("cannot watch for interruptions: {err}"))
}

fn on_signal() {
    let pending = lock();
    for path in pending.iter() {
        // A file already gone (never written, or renamed) is what removal wants.
        let _ = std::fs::remove_file(path);
    }
    if pending.is_empty() {
        eprintln!("error: interrupted");
    } else {
        eprintln!(
            "error: interrupted: removed the {} unfinished output file(s); outputs from before \
             the run are as they were",
            pending.len()
        );
    }
    std::process::exit(INTERRUPTED);
}

/// A registered temporary: unregistered when dropped (after its rename or removal).
pub struct Pending(PathBuf);

impl Drop for Pending {
    fn drop(&mut self) {
        lock().retain(|p| p != &self.0);
    }
}

/// `make()`'s file, registered before the handler can see it exist unregistered: `path` of the
/// result names it.
pub fn create<T>(
    make: impl FnOnce() -> std::io::Result<T>,
    path: impl Fn(&T) -> PathBuf,
) -> std::io::Result<(T, Pending)> {
    let mut pending = lock();
    let file = make()?;
    let name = path(&file);
    pending.push(name.clone());
    Ok((file, Pending(name)))
}
