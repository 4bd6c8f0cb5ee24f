//! [`run`]: a whole training run into a directory, resumable.
//!
//! ```text
//! DIR/config.toml      the configuration
//! DIR/metrics.jsonl    one JSON object per step (validation fields on validation steps)
//! DIR/checkpoints/     see [`crate::checkpoint`]
//! DIR/model/           the trained model (see [`TrainedModel`]), written when the run ends
//! DIR/.lock            locked while a run trains here
//! ```
//!
//! One run at a time: a second process asked to train into a directory a run holds fails at
//! once with [`TrainError::Busy`] (the operating system's advisory lock on `DIR/.lock`,
//! released however its holder exits), since two runs would interleave their checkpoints and
//! metrics.

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::module::Module;
use lilad_dataset::TaskPool;
use lilad_tensor::Device;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{replace_dir, write_atomic};
use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::trainer::{Phase, StepMetrics, Trainer, ValidationMetrics};
use lilad_lyapunov::{TrainedInfo, TrainedModel};

/// The configuration file of a run directory.
pub const CONFIG_FILE: &str = "config.toml";
/// The metrics file of a run directory.
pub const METRICS_FILE: &str = "metrics.jsonl";
/// The trained model inside a run directory.
pub const MODEL_DIR: &str = "model";
/// The lock file of a run directory, held while a run trains there.
pub const LOCK_FILE: &str = ".lock";

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// The step's own metrics.
    #[serde(flatten)]
    pub step: StepMetrics,
    /// Steps per second over this step.
    pub steps_per_s: f64,
    /// Held-out validation after this step, when it ran.
    pub validation: Option<ValidationMetrics>,
}

/// What a run reports while it goes.
#[derive(Debug)]
pub enum Event<'a> {
    /// The run starts (or resumes) at `first_step` of `steps`.
    Started {
        /// First step to run.
        first_step: u64,
        /// The most steps the run takes (a V fit that meets its target ends it sooner).
        steps: u64,
    },
    /// A step ended.
    Step(&'a MetricsRecord),
    /// A checkpoint was written.
    Checkpoint(&'a Path),
    /// The V fit met its target: the run ends after `steps` steps, before its most.
    FitStopped {
        /// Steps run in all.
        steps: u64,
    },
}

/// Where a run stands: finished, or where it stopped.
#[derive(Debug)]
pub struct RunOutcome {
    /// The trained model (also saved in `DIR/model`), on the inference device (`device`
    /// without autodiff) whether it was trained now or loaded.
    pub model: TrainedModel,
    /// Whether the model was already there and nothing ran.
    pub already_done: bool,
}

/// Options of [`run`].
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// The run directory.
    pub dir: PathBuf,
    /// Continue from the latest checkpoint in `dir` (a fresh start when there is none).
    pub resume: bool,
    /// Stop after this many steps of this call (for tests of interrupted runs).
    pub stop_after: Option<u64>,
    /// Checked before every step: once set, the run ends with [`TrainError::Stopped`],
    /// leaving its directory to resume from its latest checkpoint (a caller's interruption,
    /// such as Ctrl-C in a host language that owns the signal).
    pub stop: Option<Arc<AtomicBool>>,
    /// Where `beta` came from when it is not the system's own, recorded in the model's
    /// `trained.json` ([`TrainedInfo::beta_source`]).
    pub beta_source: Option<String>,
    /// The trained model directory (a [`TrainedModel`]'s, usually an ICL model of the same pool,
    /// sizes and seed) whose `G` a run with a [`WarmStart`](crate::WarmStart) starts from.
    pub initial_dynamics: Option<PathBuf>,
}

/// Trains `config` on `pool` into `options.dir`.
///
/// - A directory holding a finished model of the same configuration returns it without
///   training.
/// - With `resume`, a run continues from its latest checkpoint and ends with the weights an
///   uninterrupted run gets; without it, a directory holding another run is an error.
/// - A NaN or infinite loss stops the run with [`TrainError::NonFinite`], naming the step and
///   the last checkpoint, which stays intact.
///
/// The loop runs on a thread of rayon's global pool while the calling thread waits (from a
/// thread of that pool, on it), so `observer` is called from there and must be `Send`.
pub fn run(
    config: &TrainConfig,
    pool: &TaskPool,
    beta: f64,
    device: Device,
    options: &RunOptions,
    observer: &mut (dyn FnMut(Event<'_>) + Send),
) -> Result<RunOutcome, TrainError> {
    // The loop runs on a thread of rayon's pool (the caller waits for it): from there each
    // step's shards are split with the stepping thread computing the first, where from outside
    // the pool every step is handed to the pool's threads and the stepping thread woken when
    // they are done (docs/notes/2026-12-18-performance-history.md, "The stepping thread and the hand-offs").
    rayon::scope(|_| run_on_this_thread(config, pool, beta, device, options, observer))
}

fn run_on_this_thread(
    config: &TrainConfig,
    pool: &TaskPool,
    beta: f64,
    device: Device,
    options: &RunOptions,
    observer: &mut (dyn FnMut(Event<'_>) + Send),
) -> Result<RunOutcome, TrainError> {
    config.validate()?;
    let dir = &options.dir;
    let _lock = lock_dir(dir)?;
    if let Some(model) = claim_dir(config, options, &device)? {
        return Ok(RunOutcome {
            model,
            already_done: true,
        });
    }
    let mut trainer = Trainer::new(config.clone(), pool, beta, device.clone())?;
    let mut last_checkpoint = None;
    if options.resume
        && let Some(checkpoint) = Trainer::latest_checkpoint(dir)
    {
        trainer.load_checkpoint(&checkpoint)?;
        last_checkpoint = Some(checkpoint);
    } else {
        start_dynamics(&mut trainer, options.initial_dynamics.as_deref(), &device)?;
    }
    let metrics_path = dir.join(METRICS_FILE);
    truncate_metrics(&metrics_path, trainer.step_index())?;
    let mut metrics = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(TrainError::io("opening", &metrics_path))?;

    observer(Event::Started {
        first_step: trainer.step_index(),
        steps: config.max_steps(),
    });
    let mut ran = 0;
    while !trainer.is_done() {
        if options
            .stop
            .as_ref()
            .is_some_and(|stop| stop.load(Ordering::Relaxed))
        {
            return Err(TrainError::Stopped {
                path: dir.clone(),
                step: trainer.step_index(),
                checkpoint: last_checkpoint,
            });
        }
        if options.stop_after.is_some_and(|limit| ran >= limit) {
            return Err(TrainError::Checkpoint {
                path: dir.clone(),
                message: format!("stopped after {ran} steps as asked"),
            });
        }
        let before = trainer.step_index();
        let record = timed_step(&mut trainer, last_checkpoint.as_ref())?;
        ran += 1;
        let done = trainer.step_index();
        let line = serde_json::to_string(&record).expect("always serialises");
        writeln!(metrics, "{line}").map_err(TrainError::io("writing", &metrics_path))?;
        observer(Event::Step(&record));
        if trainer.is_done() && done < config.max_steps() {
            observer(Event::FitStopped { steps: done });
        }
        // A schedule that skips steps may jump over a multiple: passing one counts.
        if crate::trainer::crosses_multiple(before, done, config.checkpoint_every)
            || trainer.is_done()
        {
            metrics
                .flush()
                .map_err(TrainError::io("writing", &metrics_path))?;
            let path = trainer.save_checkpoint(dir)?;
            observer(Event::Checkpoint(&path));
            last_checkpoint = Some(path);
        }
    }
    Ok(RunOutcome {
        model: save_model(&trainer, pool, beta, options)?,
        already_done: false,
    })
}

/// Locks the run directory `dir` (creating it) for this run, or fails with
/// [`TrainError::Busy`] if another run holds it. The lock lasts as long as the file.
fn lock_dir(dir: &Path) -> Result<File, TrainError> {
    fs::create_dir_all(dir).map_err(TrainError::io("creating", dir))?;
    let path = dir.join(LOCK_FILE);
    let file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(TrainError::io("opening", &path))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(TryLockError::WouldBlock) => Err(TrainError::Busy {
            path: dir.to_owned(),
        }),
        Err(TryLockError::Error(err)) => Err(TrainError::io("locking", &path)(err)),
    }
}

/// Claims `options.dir` for `config`: writes the configuration into a new directory, or
/// checks that the one there is the same. The trained model when the run there has finished;
/// an error when the directory holds another run, or an unfinished one that is not resumed.
fn claim_dir(
    config: &TrainConfig,
    options: &RunOptions,
    device: &Device,
) -> Result<Option<TrainedModel>, TrainError> {
    // The directory exists: `lock_dir` created it.
    let dir = &options.dir;
    let config_path = dir.join(CONFIG_FILE);
    let toml = config.to_toml();
    match fs::read_to_string(&config_path) {
        Ok(existing) if existing != toml => Err(TrainError::OtherRun { path: config_path }),
        Ok(_) => {
            let model_dir = dir.join(MODEL_DIR);
            if model_dir.is_dir() {
                return Ok(Some(TrainedModel::load(
                    &model_dir,
                    &device.clone().inner(),
                )?));
            }
            if !options.resume && Trainer::latest_checkpoint(dir).is_some() {
                return Err(TrainError::Unfinished { path: dir.clone() });
            }
            Ok(None)
        }
        Err(_) => {
            write_atomic(&config_path, toml.as_bytes())?;
            Ok(None)
        }
    }
}

/// One training step, its validation when due, and its time; a non-finite loss names the last
/// checkpoint to resume from.
fn timed_step(
    trainer: &mut Trainer<'_>,
    last_checkpoint: Option<&PathBuf>,
) -> Result<MetricsRecord, TrainError> {
    let started = Instant::now();
    let step = trainer.train_step().map_err(|err| match err {
        TrainError::NonFinite {
            step, what, value, ..
        } => TrainError::NonFinite {
            step,
            what,
            value,
            checkpoint: last_checkpoint.cloned(),
        },
        other => other,
    })?;
    let elapsed = started.elapsed().as_secs_f64();
    let validation = if trainer.validation_due() {
        let validation = trainer.validate()?;
        trainer.observe_validation(&validation);
        Some(validation)
    } else {
        None
    };
    Ok(MetricsRecord {
        step,
        steps_per_s: 1.0 / elapsed.max(1e-9),
        validation,
    })
}

/// The finished run's model, saved into `<dir>/model` (staged, then moved into place).
fn save_model(
    trainer: &Trainer<'_>,
    pool: &TaskPool,
    beta: f64,
    options: &RunOptions,
) -> Result<TrainedModel, TrainError> {
    let model = TrainedModel {
        info: TrainedInfo {
            method: trainer.config().method,
            system: pool.system().to_string(),
            beta,
            beta_source: options.beta_source.clone(),
            steps: trainer.step_index(),
            scale: trainer.scale().clone(),
            checksums: None,
            shift: pool
                .recorded()
                .map(|r| r.shift.clone())
                .filter(|shift| shift.iter().any(|&v| v != 0.0)),
        },
        dynamics: trainer.dynamics().valid(),
        lyapunov: trainer.lyapunov().map(Module::valid),
    };
    let staged = options.dir.join(".tmp-model");
    let _ = fs::remove_dir_all(&staged);
    model.save(&staged)?;
    replace_dir(&staged, &options.dir.join(MODEL_DIR))?;
    Ok(model)
}

/// A fresh run's `G`: the seeded one, or, with a warm start, the `G` of the trained model in
/// `initial` (an error when one is given without the other).
fn start_dynamics(
    trainer: &mut Trainer<'_>,
    initial: Option<&Path>,
    device: &Device,
) -> Result<(), TrainError> {
    match (&trainer.config().warm_start, initial) {
        (None, None) => Ok(()),
        (None, Some(dir)) => Err(TrainError::Config {
            field: "warm_start".into(),
            message: format!(
                "a G to start from was given ({}), but the configuration has no [warm_start] table",
                dir.display()
            ),
        }),
        (Some(_), None) => Err(TrainError::Config {
            field: "warm_start".into(),
            message: "the configuration starts from a trained G, and no model to take it from was \
                      given"
                .into(),
        }),
        (Some(_), Some(dir)) => {
            let trained = TrainedModel::load(dir, &device.clone().inner())?;
            let dynamics = lilad_icl_transformer::InContextTransformer::load(
                dir.join(lilad_lyapunov::DYNAMICS_DIR),
                device,
            )?;
            trainer.start_from(dynamics, trained.scale())
        }
    }
}

/// Keeps the metrics of steps before `next_step` (those a resumed run does not repeat).
fn truncate_metrics(path: &Path, next_step: u64) -> Result<(), TrainError> {
    let Ok(file) = fs::File::open(path) else {
        return Ok(());
    };
    let mut kept = String::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(TrainError::io("reading", path))?;
        match serde_json::from_str::<MetricsRecord>(&line) {
            Ok(record) if record.step.step < next_step => {
                kept.push_str(&line);
                kept.push('\n');
            }
            // A half-written last line of a killed run, or a step to be redone.
            _ => {}
        }
    }
    write_atomic(path, kept.as_bytes())
}

/// Reads a run's metrics.
pub fn read_metrics(dir: &Path) -> Result<Vec<MetricsRecord>, TrainError> {
    let path = dir.join(METRICS_FILE);
    let text = fs::read_to_string(&path).map_err(TrainError::io("reading", &path))?;
    text.lines()
        .map(|line| {
            serde_json::from_str(line).map_err(|err| TrainError::ConfigFile {
                path: path.clone(),
                message: err.to_string(),
            })
        })
        .collect()
}

impl Phase {
    /// The phase's name in logs.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Dynamics => "G",
            Phase::Lyapunov => "V",
        }
    }
}
