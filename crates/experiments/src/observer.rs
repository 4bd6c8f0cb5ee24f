//! What a long piece of work reports while it goes: the [`Observer`] a caller hands in.
//!
//! The library never prints. A pipeline announces its stages (a system's pool, a training, an
//! evaluation), counts the steps of a training or the tasks of a pool through a [`Counter`],
//! the whole run's units of work through a [`Stages`], and passes on lines, notes and
//! warnings. The command line turns these into bars on a terminal and time-stamped lines in a
//! log; [`Silent`] ignores them.
//!
//! Every method has a default that does nothing, so an observer implements what it shows.
//!
//! ```
//! use std::sync::Mutex;
//! use lilad_experiments::Observer;
//!
//! /// Keeps the warnings, shows nothing else.
//! #[derive(Default)]
//! struct Warnings(Mutex<Vec<String>>);
//!
//! impl Observer for Warnings {
//!     fn warn(&self, text: &str) {
//!         self.0.lock().unwrap().push(text.to_string());
//!     }
//! }
//!
//! let observer = Warnings::default();
//! observer.warn("rejected the cached pool");
//! observer.note("not kept");
//! assert_eq!(*observer.0.lock().unwrap(), ["rejected the cached pool"]);
//! ```

/// The progress of one counted piece of work (a training's steps, a pool's tasks).
///
/// Dropping it ends the piece of work.
pub trait Counter: Send {
    /// The work starts at `first` (a resumed training starts past 0).
    fn start(&mut self, _first: u64) {}
    /// `position` units done; `message` says what the last one measured, `milestone` marks
    /// one a log should always show (a validation).
    fn update(&mut self, _position: u64, _message: String, _milestone: bool) {}
    /// The work ended early, at `position` (a V fit that met its target), saying why.
    fn end_at(&mut self, _position: u64, _message: String) {}
}

/// The overall progress of a run: stages of subjects (systems), and units of work done.
pub trait Stages: Sync {
    /// Stage `stage` of `subject` started.
    fn start(&self, _subject: &str, _stage: &str) {}
    /// Stage `stage` of `subject` ended after `seconds`.
    fn done(&self, _subject: &str, _stage: &str, _seconds: f64) {}
    /// `n` more units of the run's work are done.
    fn inc(&self, _n: u64) {}
    /// The run is over.
    fn finish(&self) {}
}

/// Where a pipeline reports what it does.
pub trait Observer: Sync {
    /// A line for a log only (what a bar on a terminal shows anyway).
    fn line(&self, _text: &str) {}
    /// A note for the user (the files a stage wrote).
    fn note(&self, _text: &str) {}
    /// A warning: something was wrong and was dealt with (a rejected cache entry).
    fn warn(&self, _text: &str) {}
    /// Stage `stage` of `subject` started, outside a run's [`Stages`].
    fn stage_started(&self, _subject: &str, _stage: &str) {}
    /// Stage `stage` of `subject` ended after `seconds`, outside a run's [`Stages`].
    fn stage_done(&self, _subject: &str, _stage: &str, _seconds: f64) {}
    /// A training of `steps` steps, labelled `label` (`sp-lilad`).
    fn training(&self, _label: &str, _steps: u64) -> Box<dyn Counter + '_> {
        Box::new(Ignored)
    }
    /// The generation of a pool of `tasks` tasks of `system`.
    fn pool(&self, _system: &str, _tasks: u64) -> Box<dyn Counter + '_> {
        Box::new(Ignored)
    }
    /// A run of `count` units of work (`unit`: what one is), labelled `label`.
    fn stages(&self, _label: &str, _count: u64, _unit: &str) -> Box<dyn Stages + '_> {
        Box::new(Ignored)
    }
}

/// An observer that shows nothing.
#[derive(Clone, Copy, Debug, Default)]
pub struct Silent;

impl Observer for Silent {}

/// A counter and a run that record nothing.
struct Ignored;

impl Counter for Ignored {}

impl Stages for Ignored {}
