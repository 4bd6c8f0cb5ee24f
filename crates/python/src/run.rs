//! Long calls with the GIL released, Ctrl-C watched, progress handed to Python.
//!
//! Python runs its signal handlers on the main thread only, and only while that thread holds
//! the GIL. [`interruptible`] therefore runs the work on a scoped thread and has the calling
//! thread wake every [`POLL`] to run them: a `KeyboardInterrupt` sets the work's stop flag,
//! the work ends at its next check (a training at its next step, leaving its run directory to
//! resume), and the interrupt is raised once the work has returned.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use lilad_experiments::{Counter, Observer, Stages};
use pyo3::prelude::*;

/// How often the waiting thread runs Python's signal handlers.
const POLL: Duration = Duration::from_millis(50);

/// `work(stop)` with the GIL released. The signal handlers run while it goes; the first
/// exception they raise (a `KeyboardInterrupt`) sets `stop` and is returned after `work` has
/// returned, whatever it returned.
pub fn interruptible<T: Send>(
    py: Python<'_>,
    stop: &Arc<AtomicBool>,
    work: impl FnOnce() -> T + Send,
) -> PyResult<T> {
    let (done, finished) = mpsc::channel();
    let (result, interrupt) = py.detach(move || {
        std::thread::scope(|scope| {
            scope.spawn(move || {
                // The receiver outlives the scope: the send cannot fail.
                let _ = done.send(work());
            });
            let mut interrupt = None;
            loop {
                match finished.recv_timeout(POLL) {
                    Ok(result) => return (result, interrupt),
                    Err(mpsc::RecvTimeoutError::Timeout) if interrupt.is_none() => {
                        if let Err(err) = Python::attach(|py| py.check_signals()) {
                            stop.store(true, Ordering::Relaxed);
                            interrupt = Some(err);
                        }
                    }
                    Err(mpsc::RecvTimeoutError::Timeout) => {}
                    // Only a panic of the work drops the sender unsent: a bug, raised as
                    // Python's PanicException.
                    Err(mpsc::RecvTimeoutError::Disconnected) => {
                        panic!("the work ended without a result")
                    }
                }
            }
        })
    });
    match interrupt {
        Some(err) => Err(err),
        None => Ok(result),
    }
}

/// An [`Observer`] that hands every event to a Python callable:
/// `progress(kind, label, position, total, message)` with `kind` one of `start`, `update`,
/// `end`, `line`, `note`, `warn`, `stage`. The first exception the callable raises stops the
/// work (through `stop`) and is kept for the caller to raise.
pub struct PyObserver {
    callback: Option<Py<PyAny>>,
    stop: Arc<AtomicBool>,
    error: Mutex<Option<PyErr>>,
}

impl PyObserver {
    /// Events to `callback` (none without one); its errors set `stop`.
    pub fn new(callback: Option<Py<PyAny>>, stop: Arc<AtomicBool>) -> Self {
        Self {
            callback,
            stop,
            error: Mutex::new(None),
        }
    }

    fn send(&self, kind: &str, label: &str, position: u64, total: u64, message: &str) {
        let Some(callback) = &self.callback else {
            return;
        };
        Python::attach(|py| {
            if let Err(err) = callback.call1(py, (kind, label, position, total, message)) {
                let mut slot = self.error.lock().unwrap_or_else(PoisonError::into_inner);
                if slot.is_none() {
                    *slot = Some(err);
                }
                self.stop.store(true, Ordering::Relaxed);
            }
        });
    }

    /// The first exception of the callback, if it raised one.
    pub fn take_error(&self) -> Option<PyErr> {
        self.error
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take()
    }
}

impl Observer for PyObserver {
    fn line(&self, text: &str) {
        self.send("line", "", 0, 0, text);
    }

    fn note(&self, text: &str) {
        self.send("note", "", 0, 0, text);
    }

    fn warn(&self, text: &str) {
        self.send("warn", "", 0, 0, text);
    }

    fn stage_started(&self, subject: &str, stage: &str) {
        self.send("stage", subject, 0, 0, stage);
    }

    fn training(&self, label: &str, steps: u64) -> Box<dyn Counter + '_> {
        Box::new(PyCounter {
            observer: self,
            label: label.to_string(),
            total: steps,
            position: 0,
        })
    }

    fn pool(&self, system: &str, tasks: u64) -> Box<dyn Counter + '_> {
        Box::new(PyCounter {
            observer: self,
            label: format!("{system} pool"),
            total: tasks,
            position: 0,
        })
    }

    fn stages(&self, label: &str, count: u64, unit: &str) -> Box<dyn Stages + '_> {
        self.send("start", label, 0, count, unit);
        Box::new(PyStages {
            observer: self,
            label: label.to_string(),
            total: count,
            done: std::sync::atomic::AtomicU64::new(0),
        })
    }
}

/// One counted piece of work reported to Python.
struct PyCounter<'o> {
    observer: &'o PyObserver,
    label: String,
    total: u64,
    position: u64,
}

impl Counter for PyCounter<'_> {
    fn start(&mut self, first: u64) {
        self.position = first;
        self.observer
            .send("start", &self.label, first, self.total, "");
    }

    fn update(&mut self, position: u64, message: String, _milestone: bool) {
        self.position = position;
        self.observer
            .send("update", &self.label, position, self.total, &message);
    }

    fn end_at(&mut self, position: u64, message: String) {
        self.position = position;
        self.observer
            .send("update", &self.label, position, position, &message);
    }
}

impl Drop for PyCounter<'_> {
    fn drop(&mut self) {
        self.observer
            .send("end", &self.label, self.position, self.total, "");
    }
}

/// A run's units of work reported to Python.
struct PyStages<'o> {
    observer: &'o PyObserver,
    label: String,
    total: u64,
    done: std::sync::atomic::AtomicU64,
}

impl Stages for PyStages<'_> {
    fn start(&self, subject: &str, stage: &str) {
        self.observer.send("stage", subject, 0, 0, stage);
    }

    fn inc(&self, n: u64) {
        let done = self.done.fetch_add(n, Ordering::Relaxed) + n;
        self.observer
            .send("update", &self.label, done, self.total, "");
    }

    fn finish(&self) {
        let done = self.done.load(Ordering::Relaxed);
        self.observer.send("end", &self.label, done, self.total, "");
    }
}
