//! Trainings as the pipeline runs them: pools from the cache, ICL and LILAD runs into cache
//! entries or a user's run directory, each reporting to an [`Observer`].
//!
//! ```
//! use lilad_experiments::Silent;
//! use lilad_experiments::training::pool_of_size;
//! use lilad_systems::SystemSpec;
//!
//! let spec = SystemSpec::builtin("sp")?;
//! let cache = tempfile::tempdir()?;
//! let pool = pool_of_size(&spec, 3, 16, cache.path(), &Silent)?;
//! assert_eq!((pool.tasks(), pool.pairs_per_task()), (3, 16));
//! // The second call loads the cached file.
//! let again = pool_of_size(&spec, 3, 16, cache.path(), &Silent)?;
//! assert_eq!(again.states(), pool.states());
//! # Ok::<(), anyhow::Error>(())
//! ```

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::Instant;

use anyhow::{Context, Result};
use lilad_dataset::{PoolConfig, TaskPool};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{
    Event, Method, MetricsRecord, Profile, RunOptions, RunOutcome, TrainConfig, TrainDefaults,
    TrainError, ValidationMetrics,
};

use crate::observer::Observer;

/// A profile's configuration with the pool's sizes: every task but the validation ones
/// trains, and the context fits the pairs a task has (a note says when it was shortened).
pub fn fit_to_pool(
    mut config: TrainConfig,
    pool: &TaskPool,
    observer: &dyn Observer,
) -> Result<TrainConfig> {
    anyhow::ensure!(
        pool.tasks() >= 2,
        "the pool holds {} task(s); training needs two or more (one is held out for validation)",
        pool.tasks()
    );
    anyhow::ensure!(
        pool.pairs_per_task() >= 2,
        "the pool's tasks hold {} pair(s) each; a prompt needs at least 2 (record longer \
         trajectories)",
        pool.pairs_per_task()
    );
    config.pool_tasks = pool.tasks();
    config.pairs_per_task = pool.pairs_per_task();
    // A fifth of the tasks validate, as many as the profile's at most, and at least one.
    config.validation_tasks = (pool.tasks() / 5).clamp(1, config.validation_tasks);
    if config.model.context + 1 > pool.pairs_per_task() {
        let context = pool.pairs_per_task() - 1;
        observer.note(&format!(
            "note: the profile's context of {} pairs needs {} pairs per task, the pool has {}; \
             training with a context of {context}",
            config.model.context,
            config.model.context + 1,
            pool.pairs_per_task()
        ));
        config.model.context = context;
    }
    config.validate()?;
    Ok(config)
}

/// The ICL configuration whose model a warm-started `lilad` configuration starts from: the
/// profile's ICL for the same states (fitted to `pool` with `fit_pool`), with LILAD's seed.
/// An error when its sizes or split differ from LILAD's (a user's configuration file):
/// that ICL has to be trained separately then.
pub fn icl_to_start_from(
    profile: Profile,
    lilad: &TrainConfig,
    pool: &TaskPool,
    system: &TrainDefaults,
    fit_pool: bool,
    observer: &dyn Observer,
) -> Result<TrainConfig> {
    let mut icl = TrainConfig::profile(profile, Method::Icl, pool.dim(), system);
    if fit_pool {
        icl = fit_to_pool(icl, pool, observer)?;
    }
    icl.seed = lilad.seed;
    anyhow::ensure!(
        icl.model == lilad.model && icl.validation_tasks == lilad.validation_tasks,
        "this LILAD configuration starts from a trained G ([warm_start]) whose sizes or \
         validation split differ from the {} profile's ICL; train that ICL separately and \
         start from its model directory",
        profile.name()
    );
    Ok(icl)
}

/// The pool a configuration trains on, as a stage of its own: loaded from the cache when it
/// is there and passes its checks, generated (and cached, atomically) otherwise.
pub fn pool_for(
    spec: &SystemSpec,
    config: &TrainConfig,
    cache: &Path,
    observer: &dyn Observer,
) -> Result<TaskPool> {
    observer.stage_started(&spec.name, "pool");
    let start = Instant::now();
    let pool = pool_of_size(
        spec,
        config.pool_tasks,
        config.pairs_per_task,
        cache,
        observer,
    )?;
    observer.stage_done(&spec.name, "pool", start.elapsed().as_secs_f64());
    Ok(pool)
}

/// A pool of `tasks x pairs` with the system's pool seed, cached under `cache`.
///
/// A cached file that fails its checks (unreadable, truncated, corrupted, of another
/// definition of the system, or of another size) is named in a warning with the reason, and
/// generated again in its place.
pub fn pool_of_size(
    spec: &SystemSpec,
    tasks: usize,
    pairs: usize,
    cache: &Path,
    observer: &dyn Observer,
) -> Result<TaskPool> {
    let pool_config = PoolConfig {
        tasks,
        pairs_per_task: pairs,
        ..PoolConfig::from_spec(spec)
    };
    let path = cache.join(format!(
        "{}-{}x{}-seed{}.pool",
        spec.name, tasks, pairs, pool_config.seed
    ));
    // Shards of one matrix start together: one generates the pool, the others wait, then load.
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    let _lock = crate::lock::lock_entry(&path, || {
        observer.note(&format!(
            "waiting for another process to finish the pool {}",
            path.display()
        ));
    })?;
    match cached_pool(&path, spec, tasks, pairs) {
        Some(Ok(pool)) => {
            observer.line(&format!("{}: pool {} loaded", spec.name, path.display()));
            return Ok(pool);
        }
        Some(Err(why)) => {
            observer.warn(&format!(
                "rejected the cached pool {why}; generating it again"
            ));
        }
        None => {}
    }
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    observer.line(&format!(
        "{}: generating pool {} ({tasks} tasks x {pairs} pairs)",
        spec.name,
        path.display()
    ));
    // Tasks finish on the generator's threads, hence the lock and the shared count.
    let counter = Mutex::new(observer.pool(&spec.name, tasks as u64));
    let generated = AtomicU64::new(0);
    TaskPool::generate_to_file(spec, &pool_config, &path, || {
        let done = generated.fetch_add(1, Ordering::Relaxed) + 1;
        counter
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .update(done, String::new(), false);
    })?;
    drop(counter);
    Ok(TaskPool::load_for(&path, spec)?)
}

/// The pool cached at `path`: `None` when there is no file, the reason it cannot be used
/// (starting with the file's name) when it fails its checks.
fn cached_pool(
    path: &Path,
    spec: &SystemSpec,
    tasks: usize,
    pairs: usize,
) -> Option<Result<TaskPool, String>> {
    if !path.exists() {
        return None;
    }
    Some(match TaskPool::load_for(path, spec) {
        Ok(pool) if pool.tasks() == tasks && pool.pairs_per_task() == pairs => Ok(pool),
        Ok(pool) => Err(format!(
            "{}: holds {} tasks x {} pairs, its name says {tasks} x {pairs}",
            path.display(),
            pool.tasks(),
            pool.pairs_per_task()
        )),
        // The pool's errors name the file first.
        Err(err) => Err(err.to_string()),
    })
}

/// `<system>-<method>`, the label of a training's progress.
pub fn label(system: &str, method: &str) -> String {
    format!("{system}-{method}")
}

/// Trains (or resumes, or loads when finished) an ICL or LILAD run into the cache entry `dir`,
/// reporting its steps, losses and validations.
///
/// With `resume`, `dir` is treated as a cache entry: one whose `config.toml` is not this
/// configuration, or whose model or checkpoint cannot be read (a torn or corrupted
/// directory), is named in a warning with the reason, removed and trained again from scratch.
#[allow(clippy::too_many_arguments)]
pub fn train_in_context(
    spec: &SystemSpec,
    config: &TrainConfig,
    pool: &TaskPool,
    backend: BackendKind,
    dir: &Path,
    initial_dynamics: Option<&Path>,
    resume: bool,
    observer: &dyn Observer,
) -> Result<RunOutcome> {
    let label = label(&spec.name, config.method.name());
    let train = || {
        train_run(
            &label,
            config,
            pool,
            RunStart {
                beta: spec.beta,
                beta_source: None,
                initial_dynamics: initial_dynamics.map(Path::to_path_buf),
            },
            backend,
            dir,
            resume,
            observer,
        )
    };
    if resume {
        // A first try settles whether the entry is sound; only a rejected one runs again.
        let why = match foreign_config(dir, config) {
            Some(why) => why,
            None => {
                let had_entry = dir.join(lilad_trainer::CONFIG_FILE).is_file();
                match train() {
                    Err(err) if had_entry && is_unreadable_entry(&err, dir) => err.to_string(),
                    other => {
                        return other.map_err(|err| training_error(err, &spec.name, config, dir));
                    }
                }
            }
        };
        observer.warn(&format!(
            "rejected the cached model {}: {why}; training it again",
            dir.display()
        ));
        std::fs::remove_dir_all(dir)
            .with_context(|| format!("removing the rejected {}", dir.display()))?;
    }
    train().map_err(|err| training_error(err, &spec.name, config, dir))
}

/// Why `dir` holds a run of another configuration than `config`, when it does: a cache
/// entry's name is the hash of its configuration, so a `config.toml` that differs was torn
/// or edited.
fn foreign_config(dir: &Path, config: &TrainConfig) -> Option<String> {
    let path = dir.join(lilad_trainer::CONFIG_FILE);
    let written = std::fs::read(&path).ok()?;
    (written != config.to_toml().as_bytes()).then(|| {
        format!(
            "{} is not the configuration this entry was made for (torn or edited)",
            path.display()
        )
    })
}

/// Whether `err` says that something already in `dir` cannot be read: its finished model,
/// a checkpoint, or a file of either.
fn is_unreadable_entry(err: &TrainError, dir: &Path) -> bool {
    match err {
        TrainError::ConfigFile { path, .. } | TrainError::Checkpoint { path, .. } => {
            path.starts_with(dir)
        }
        TrainError::Io { action, path, .. } => {
            action.starts_with("reading") && path.starts_with(dir)
        }
        // Model errors of a run are those of loading the saved model or checkpoint weights
        // (a configuration that builds no model is refused before anything is read).
        TrainError::Model(_) => true,
        _ => false,
    }
}

/// A training error with what was being trained where.
pub fn training_error(
    err: TrainError,
    system: &str,
    config: &TrainConfig,
    dir: &Path,
) -> anyhow::Error {
    anyhow::Error::new(err).context(format!(
        "training {} on {system} in {}",
        config.method.name(),
        dir.display()
    ))
}

/// What a run starts from beside its configuration and pool: the decrease rate (and where it
/// came from, when not the system's), and a warm start's trained model.
#[derive(Clone, Debug)]
pub struct RunStart {
    /// The decrease rate `V` is trained for.
    pub beta: f64,
    /// Where `beta` came from, when not the system's (recorded in `trained.json`).
    pub beta_source: Option<String>,
    /// The trained model directory whose `G` a warm start begins from.
    pub initial_dynamics: Option<PathBuf>,
}

/// One call of [`lilad_trainer::run`] into `dir`, its events reported to `observer` under
/// `label`.
#[allow(clippy::too_many_arguments)]
pub fn train_run(
    label: &str,
    config: &TrainConfig,
    pool: &TaskPool,
    start: RunStart,
    backend: BackendKind,
    dir: &Path,
    resume: bool,
    observer: &dyn Observer,
) -> Result<RunOutcome, TrainError> {
    train_run_stoppable(
        label, config, pool, start, backend, dir, resume, observer, None,
    )
}

/// [`train_run`] that ends with [`TrainError::Stopped`] once `stop` is set (checked before
/// every step), its directory left to resume from its latest checkpoint.
#[allow(clippy::too_many_arguments)]
pub fn train_run_stoppable(
    label: &str,
    config: &TrainConfig,
    pool: &TaskPool,
    start: RunStart,
    backend: BackendKind,
    dir: &Path,
    resume: bool,
    observer: &dyn Observer,
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
) -> Result<RunOutcome, TrainError> {
    let device = backend.autodiff_device();
    let mut counter = observer.training(label, config.max_steps());
    let mut last_validation = String::new();
    let beta = start.beta;
    let options = RunOptions {
        dir: dir.to_owned(),
        resume,
        stop_after: None,
        stop,
        beta_source: start.beta_source,
        initial_dynamics: start.initial_dynamics,
    };
    let outcome = lilad_trainer::run(
        config,
        pool,
        beta,
        device,
        &options,
        &mut |event| match event {
            Event::Started { first_step, .. } => counter.start(first_step),
            Event::Step(record) => {
                if let Some(v) = &record.validation {
                    last_validation = validation_summary(v);
                }
                counter.update(
                    record.step.step + 1,
                    step_summary(record, &last_validation),
                    record.validation.is_some(),
                );
            }
            Event::Checkpoint(_) => {}
            Event::FitStopped { steps } => {
                counter.end_at(steps, format!("V fit met its target{last_validation}"))
            }
        },
    )?;
    drop(counter);
    if outcome.already_done {
        observer.line(&format!(
            "{label}: finished model in {} reused",
            dir.display()
        ));
    }
    Ok(outcome)
}

/// ` | val <data loss> viol <rate>%`: the last validation, as a training's progress shows it.
fn validation_summary(v: &ValidationMetrics) -> String {
    match v.violation_rate {
        Some(rate) => format!(" | val {:.4} viol {:.1}%", v.data_loss, 100.0 * rate),
        None => format!(" | val {:.4}", v.data_loss),
    }
}

/// `<phase> loss <loss> data <data loss>[ V-viol <violation>]` and the last validation.
fn step_summary(record: &MetricsRecord, last_validation: &str) -> String {
    let violation = record
        .step
        .violation
        .map_or(String::new(), |v| format!(" V-viol {v:.2e}"));
    format!(
        "{} loss {:.4} data {:.4}{violation}{last_validation}",
        record.step.phase.name(),
        record.step.loss,
        record.step.data_loss,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Keeps the warnings.
    #[derive(Default)]
    struct Warnings(Mutex<Vec<String>>);

    impl Observer for Warnings {
        fn warn(&self, text: &str) {
            self.0.lock().unwrap().push(text.to_string());
        }
    }

    /// An ICL run of a few steps on a small pool of `sp`: the smallest cache entry.
    fn tiny() -> (SystemSpec, TrainConfig, TaskPool) {
        let spec = SystemSpec::builtin("sp").unwrap();
        let mut config = TrainConfig::profile(Profile::Smoke, Method::Icl, 2, &spec.train);
        config.steps = 3;
        config.pool_tasks = 6;
        config.pairs_per_task = 20;
        config.validation_tasks = 2;
        config.validation_batches = 1;
        config.batch_tasks = 4;
        config.model.context = 8;
        config.checkpoint_every = 5;
        config.validate_every = 1000;
        let pool_config = PoolConfig {
            tasks: config.pool_tasks,
            pairs_per_task: config.pairs_per_task,
            ..PoolConfig::from_spec(&spec)
        };
        let pool = TaskPool::generate(&spec, &pool_config, || {});
        (spec, config, pool)
    }

    /// A finished model in a cache entry whose `trained.json` a power cut left empty or torn,
    /// or whose weights file is gone, is no model: named in a warning, then trained again, and
    /// the entry loads whole afterwards.
    #[test]
    fn a_torn_cached_model_is_warned_of_and_trained_again() {
        let (spec, config, pool) = tiny();
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("sp-icl-0123");
        let train = |observer: &Warnings| {
            train_in_context(
                &spec,
                &config,
                &pool,
                BackendKind::Flex,
                &dir,
                None,
                true,
                observer,
            )
            .unwrap()
        };
        assert!(!train(&Warnings::default()).already_done);
        let model = dir.join(lilad_trainer::MODEL_DIR);
        let trained = model.join(lilad_lyapunov::TRAINED_FILE);
        let whole = std::fs::read(&trained).unwrap();
        for damage in ["empty", "truncated", "without weights"] {
            match damage {
                "empty" => std::fs::write(&trained, b"").unwrap(),
                "truncated" => std::fs::write(&trained, &whole[..whole.len() / 2]).unwrap(),
                _ => std::fs::remove_file(model.join("dynamics").join("model.bpk")).unwrap(),
            }
            let observer = Warnings::default();
            let outcome = train(&observer);
            assert!(!outcome.already_done, "{damage}: reused");
            let warnings = observer.0.into_inner().unwrap();
            let prefix = format!("rejected the cached model {}: ", dir.display());
            assert!(
                warnings.len() == 1
                    && warnings[0].starts_with(&prefix)
                    && warnings[0].ends_with("; training it again"),
                "{damage}: {warnings:?}"
            );
            let reloaded = lilad_lyapunov::TrainedModel::load(&model, &BackendKind::Flex.device());
            assert!(reloaded.unwrap().checked(), "{damage}");
        }
        let observer = Warnings::default();
        assert!(train(&observer).already_done);
        assert!(observer.0.into_inner().unwrap().is_empty());
    }
}
