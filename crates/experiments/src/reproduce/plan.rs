//! The trainings of a run: each model's configuration, its place in the cache (a hash of
//! what determines it), the order the jobs start in, and the jobs run on the workers.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use lilad_dataset::DynamicsMethod;
use lilad_lyapunov::TrainedModel;
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{MODEL_DIR, Method, Profile, TrainConfig};

use super::{Options, Reproduction, SystemRun};
use crate::baselines::{BaselineConfig, BaselineRun};
use crate::files::write_atomic;
use crate::manifest::ModelEntry;
use crate::method::MethodId;
use crate::training::train_in_context;
use crate::workers::Workers;

/// One model to train (or load from the cache): which, where it goes, and what the manifest
/// records of it.
struct TrainingJob<'a> {
    /// Its place in the order planned: system by system, seed by seed, the methods in order.
    planned: usize,
    /// Index of its system in the round's [`SystemRun`]s.
    system: usize,
    /// Index of its training seed (0: the first).
    seed: usize,
    method: MethodId,
    /// A warm-started LILAD's: the ICL model whose `G` it starts from (a job of its own,
    /// which this one waits for).
    start_from: Option<PathBuf>,
    what: JobKind<'a>,
    /// The configuration as the manifest records it.
    config: serde_json::Value,
    hash: String,
    dir: PathBuf,
}

/// What a [`TrainingJob`] trains.
enum JobKind<'a> {
    /// ICL or LILAD, through [`train_in_context`].
    InContext(&'a TrainConfig),
    /// MAML or CVaR.
    Baseline {
        baseline: BaselineConfig,
        run: BaselineRun<'a>,
    },
}

impl TrainingJob<'_> {
    /// The stage's name: `train <method>`, with its seed after the first (`train icl (seed 2)`).
    fn stage(&self) -> String {
        match self.seed {
            0 => format!("train {}", self.method),
            k => format!("train {} (seed {})", self.method, k + 1),
        }
    }

    /// The order the jobs start in, the longest first so that the last to start are short
    /// and the workers end close together: by method, LILAD (several times ICL's cost), ICL,
    /// MAML (about twice CVaR's), CVaR, except that ICL comes first when LILAD starts from its
    /// `G` (`warm`); within a method, systems of more state dimensions (longer steps) first.
    fn start_order(
        &self,
        runs: &[SystemRun],
        warm: bool,
    ) -> (usize, std::cmp::Reverse<usize>, usize) {
        use MethodId::{Cvar, Icl, Lilad, Maml};
        let order = if warm {
            [Icl, Lilad, Maml, Cvar]
        } else {
            [Lilad, Icl, Maml, Cvar]
        };
        let method = order
            .iter()
            .position(|&m| m == self.method)
            .unwrap_or(usize::MAX);
        (
            method,
            std::cmp::Reverse(runs[self.system].spec.dim()),
            self.seed,
        )
    }
}

/// A trained model, as a [`TrainingJob`] returns it.
enum Trained {
    // Boxed: a run's outcome holds two models, the baseline a pointer.
    InContext(Box<lilad_trainer::RunOutcome>),
    Baseline {
        method: Box<dyn DynamicsMethod + Send>,
        /// Whether the cache held it finished.
        reused: bool,
    },
}

impl Trained {
    /// Whether the model was found finished in the cache and loaded.
    fn reused(&self) -> bool {
        match self {
            Trained::InContext(outcome) => outcome.already_done,
            Trained::Baseline { reused, .. } => *reused,
        }
    }
}

/// A finished [`TrainingJob`]: the model, the job's wall time, and the training time the
/// manifest reports (the model's own when it was reused).
struct Done {
    trained: Trained,
    seconds: f64,
    training_seconds: Option<f64>,
}

/// One system's trained models under one seed, by method.
#[derive(Default)]
pub(super) struct SystemModels {
    pub in_context: BTreeMap<MethodId, TrainedModel>,
    pub baselines: BTreeMap<MethodId, Box<dyn DynamicsMethod + Send>>,
}

/// How many models train at once by default: one per core on a CPU backend at the smoke and
/// quick profiles; one on a GPU (its kernels take a whole step at once) and at the paper
/// profile (whose pools, all held at once, would take gigabytes).
pub fn default_jobs(profile: Profile, backend: BackendKind) -> usize {
    let cpu = BackendKind::CPU.contains(&backend);
    if cpu && profile != Profile::Paper {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        1
    }
}

/// The file beside a cached model that keeps its training wall time.
const TRAINING_SECONDS_FILE: &str = "training-seconds.txt";

/// The training time of the model in `dir`: measured now when this run trained it (and
/// written beside it), read back when it was reused.
fn training_seconds(dir: &Path, reused: bool, seconds: f64) -> Result<Option<f64>> {
    let file = dir.join(TRAINING_SECONDS_FILE);
    if reused {
        return Ok(std::fs::read_to_string(&file)
            .ok()
            .and_then(|s| s.trim().parse().ok()));
    }
    write_atomic(&file, format!("{seconds:.3}\n").as_bytes())?;
    Ok(Some(seconds))
}

/// A short, stable hash of what determines a trained model.
fn config_hash(parts: &[&str]) -> String {
    let mut hasher = crc32fast::Hasher::new();
    for part in parts {
        hasher.update(part.as_bytes());
        hasher.update(&[0]);
    }
    format!("{:08x}", hasher.finalize())
}

/// What of the system's definition a trained model depends on, as JSON: all of it but the
/// test protocol, the stress sweep and the training settings (part of the configuration), so
/// that another test draw, other stress axes or more test tasks reuse the cached models.
pub(super) fn training_json(spec: &SystemSpec) -> Result<String> {
    let mut value = serde_json::to_value(spec)?;
    if let Some(fields) = value.as_object_mut() {
        fields.remove("test");
        fields.remove("stress");
        // What `[train]` sets reaches the model through its configuration, hashed beside.
        fields.remove("train");
    }
    Ok(serde_json::to_string(&value)?)
}

/// What of the in-context configuration the baselines share, part of their hash: the pool,
/// the training split and the context size (the test-time context of every method).
fn shared_with_baselines(config: &TrainConfig) -> String {
    format!(
        "pool {} x {}, validation {}, context {}",
        config.pool_tasks, config.pairs_per_task, config.validation_tasks, config.model.context
    )
}

/// With `force`, removes a cached model so it is trained again, holding the entry's lock
/// ([`crate::lock`]) while it does: a process training or loading the entry holds that lock,
/// and removing the files under it would tear the model it is writing or reading.
///
/// When another holder has the lock this fails at once, the entry left as it is, where a
/// training of the entry waits for it ([`crate::lock::lock_entry`]): waiting here would remove
/// the other run's model the moment it was finished. The lock is released once the entry is
/// gone; whoever takes it next finds no model and trains it.
fn forget_if_forced(dir: &Path, force: bool) -> Result<()> {
    if !force || !dir.exists() {
        return Ok(());
    }
    let Some(_lock) = crate::lock::try_lock_entry(dir)? else {
        bail!(
            "cannot remove {} to train it again: another process holds its lock {} while it \
             trains or loads the model; wait until that run has finished, then force the \
             retraining again",
            dir.display(),
            crate::lock::lock_path(dir).display()
        );
    };
    std::fs::remove_dir_all(dir)
        .with_context(|| format!("removing {} (forced to train again)", dir.display()))
}

/// The configuration of `method` read from `path` (a LILAD or ICL configuration file).
fn method_config_file(path: &Path, method: Method) -> Result<TrainConfig> {
    let config = TrainConfig::from_toml_file(path)?;
    if config.method != method {
        bail!(
            "{}: field `method` is `{}`; a configuration for {} has method = \"{}\"",
            path.display(),
            config.method.name(),
            method.name(),
            method.name()
        );
    }
    Ok(config)
}

/// The in-context methods' training configurations: the profile's, or those read from the
/// configuration files, which stand for every system; the seed applies to both.
pub(super) struct InContextConfigs {
    profile: Profile,
    seed: Option<u64>,
    /// LILAD as Algorithm 1 alone.
    lilad_from_scratch: bool,
    icl_file: Option<TrainConfig>,
    lilad_file: Option<TrainConfig>,
}

impl InContextConfigs {
    /// Reads and checks the configuration files the options name, LILAD's first.
    pub(super) fn from_options(options: &Options) -> Result<Self> {
        let lilad_file = (options.lilad_config.as_deref())
            .map(|path| method_config_file(path, Method::Lilad))
            .transpose()
            .context("LILAD's configuration file")?;
        let icl_file = (options.icl_config.as_deref())
            .map(|path| method_config_file(path, Method::Icl))
            .transpose()
            .context("ICL's configuration file")?;
        Ok(Self {
            profile: options.profile,
            seed: options.seed,
            lilad_from_scratch: options.lilad_from_scratch,
            icl_file,
            lilad_file,
        })
    }

    /// ICL's configuration on `spec` under training seed `seed` (0: the first).
    pub(super) fn icl(&self, spec: &SystemSpec, seed: usize) -> TrainConfig {
        self.configured(self.icl_file.as_ref(), Method::Icl, spec, seed)
    }

    /// LILAD's configuration on `spec` under training seed `seed`; its pool and context sizes
    /// are every method's.
    pub(super) fn lilad(&self, spec: &SystemSpec, seed: usize) -> TrainConfig {
        self.configured(self.lilad_file.as_ref(), Method::Lilad, spec, seed)
    }

    /// The configuration of seed `seed`: the first seed's with its `seed` advanced by `seed`.
    fn configured(
        &self,
        file: Option<&TrainConfig>,
        method: Method,
        spec: &SystemSpec,
        seed: usize,
    ) -> TrainConfig {
        let mut config = match file {
            Some(config) => config.clone(),
            None if method == Method::Lilad && self.lilad_from_scratch => {
                TrainConfig::from_scratch(self.profile, method, spec.dim(), &spec.train)
            }
            None => TrainConfig::profile(self.profile, method, spec.dim(), &spec.train),
        };
        if let Some(seed) = self.seed {
            config.seed = seed;
        }
        config.seed += seed as u64;
        config
    }
}

impl<'r> Reproduction<'r> {
    /// Where the model of `method` on `spec` with configuration hash `hash` is cached.
    fn model_dir(&self, spec: &SystemSpec, method: MethodId, hash: &str) -> PathBuf {
        self.root
            .join("models")
            .join(format!("{}-{method}-{hash}", spec.name))
    }

    /// Trains every selected model of every system of `runs` (a stage each), or loads it when
    /// finished in `<root>/models/<system>-<method>-<hash>/`, `jobs` at a time on the cores
    /// ([`Workers`]), the longest first ([`TrainingJob::start_order`]), a warm-started LILAD
    /// after the ICL it starts from; records each in the manifest, in the systems' order.
    ///
    /// Each training gives the numbers it gives alone: none draws from a generator another
    /// touches, and none depends on how many threads it gets.
    pub(super) fn train_models(
        &mut self,
        runs: &[SystemRun],
        jobs: usize,
    ) -> Result<Vec<Vec<SystemModels>>> {
        let splits: Vec<Vec<usize>> = runs
            .iter()
            .map(|run| {
                let validation = run.lilad_configs[0].validation_tasks;
                run.pool.train_validation_split(validation).0
            })
            .collect();
        let mut planned = self.plan_training(runs, &splits)?;
        let warm = planned.iter().any(|job| job.start_from.is_some());
        planned.sort_by_key(|job| job.start_order(runs, warm));
        // A warm-started LILAD waits for the ICL whose G it starts from.
        let after: Vec<Option<usize>> = planned
            .iter()
            .map(|job| {
                let from = job.start_from.as_ref()?;
                planned
                    .iter()
                    .position(|other| other.dir.join(MODEL_DIR) == *from)
            })
            .collect();
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let workers = Workers::new(jobs, planned.len(), cores);
        let done = workers.run_after(&after, |i| self.train_job(&planned[i], runs))?;
        Ok(self.collect_models(runs, planned, done))
    }

    /// One job on a worker: the model trained or loaded, its stage reported, its training
    /// time kept beside it.
    fn train_job(&self, job: &TrainingJob, runs: &[SystemRun]) -> Result<Done> {
        let run = &runs[job.system];
        let stage = job.stage();
        // Another process on the same results directory trains this entry once, not beside it.
        let _lock = crate::lock::lock_entry(&job.dir, || {
            self.observer.note(&format!(
                "waiting for another process to finish {}",
                job.dir.display()
            ));
        })?;
        self.matrix.start(&run.spec.name, &stage);
        let t = Instant::now();
        let trained = match &job.what {
            JobKind::InContext(config) => Trained::InContext(Box::new(train_in_context(
                run.spec,
                config,
                &run.pool,
                self.options.backend,
                &job.dir,
                job.start_from.as_deref(),
                true,
                self.observer,
            )?)),
            JobKind::Baseline { baseline, run } => {
                let (method, reused) = baseline.train(run)?;
                Trained::Baseline { method, reused }
            }
        };
        let seconds = t.elapsed().as_secs_f64();
        self.matrix.done(&run.spec.name, &stage, seconds);
        // Kept beside the model as soon as it is done, for a rerun that reuses it.
        let training_seconds = training_seconds(&job.dir, trained.reused(), seconds)?;
        Ok(Done {
            trained,
            seconds,
            training_seconds,
        })
    }

    /// The finished jobs back in the systems' order (the order planned), recorded in the
    /// manifest, their models by system and seed.
    fn collect_models(
        &mut self,
        runs: &[SystemRun],
        planned: Vec<TrainingJob>,
        done: Vec<Done>,
    ) -> Vec<Vec<SystemModels>> {
        let mut finished: Vec<(TrainingJob, Done)> = planned.into_iter().zip(done).collect();
        finished.sort_by_key(|(job, _)| job.planned);
        let seeds = self.options.seeds as usize;
        let mut models: Vec<Vec<SystemModels>> = runs
            .iter()
            .map(|_| (0..seeds).map(|_| SystemModels::default()).collect())
            .collect();
        for (job, done) in finished {
            let system = &runs[job.system].spec.name;
            self.record_stage(system, &job.stage(), done.seconds);
            self.models.push(ModelEntry {
                system: system.clone(),
                method: job.method.to_string(),
                seed: job.seed + 1,
                dir: job.dir,
                config_hash: job.hash,
                config: job.config,
                reused: done.trained.reused(),
                training_seconds: done.training_seconds,
            });
            let entry = &mut models[job.system][job.seed];
            match done.trained {
                Trained::InContext(outcome) => {
                    entry.in_context.insert(job.method, outcome.model);
                }
                Trained::Baseline { method, .. } => {
                    entry.baselines.insert(job.method, method);
                }
            }
        }
        models
    }

    /// The models to train, system by system and seed by seed: ICL and LILAD, then MAML and
    /// CVaR on the system's training tasks (`splits`), those selected; when forced their
    /// cached directories are removed first.
    fn plan_training<'a>(
        &self,
        runs: &'a [SystemRun],
        splits: &'a [Vec<usize>],
    ) -> Result<Vec<TrainingJob<'a>>>
    where
        'r: 'a,
    {
        let mut planned = Vec::new();
        for (system, run) in runs.iter().enumerate() {
            for seed in 0..self.options.seeds as usize {
                self.plan_in_context(run, system, seed, &mut planned)?;
                self.plan_baselines(run, system, seed, &splits[system], &mut planned)?;
            }
        }
        Ok(planned)
    }

    /// ICL and LILAD of one system under training seed `seed`, appended to `planned`. A
    /// warm-started LILAD needs the ICL model of its seed, selected or not, and its hash
    /// covers that ICL's.
    fn plan_in_context<'a>(
        &self,
        run: &'a SystemRun,
        system: usize,
        seed: usize,
        planned: &mut Vec<TrainingJob<'a>>,
    ) -> Result<()> {
        let spec = run.spec;
        let lilad = &run.lilad_configs[seed];
        let icl = &run.icl_configs[seed];
        let warm = self.methods.contains(&MethodId::Lilad) && lilad.warm_start.is_some();
        let backend = self.options.backend.name();
        let icl_hash = config_hash(&[&icl.to_toml(), &run.spec_json, backend]);
        let icl_dir = self.model_dir(spec, MethodId::Icl, &icl_hash);
        for (method, config) in [(MethodId::Icl, icl), (MethodId::Lilad, lilad)] {
            let needed = self.methods.contains(&method) || (method == MethodId::Icl && warm);
            if !needed {
                continue;
            }
            let start_from = (method == MethodId::Lilad && warm).then(|| icl_dir.join(MODEL_DIR));
            let hash = match &start_from {
                // The G it starts from is part of what the model is.
                Some(_) => config_hash(&[
                    &config.to_toml(),
                    &run.spec_json,
                    backend,
                    &format!("G from icl-{icl_hash}"),
                ]),
                None => config_hash(&[&config.to_toml(), &run.spec_json, backend]),
            };
            let dir = self.model_dir(spec, method, &hash);
            forget_if_forced(&dir, self.options.force)?;
            planned.push(TrainingJob {
                planned: planned.len(),
                system,
                seed,
                method,
                start_from,
                what: JobKind::InContext(config),
                config: serde_json::to_value(config)?,
                hash,
                dir,
            });
        }
        Ok(())
    }

    /// MAML and CVaR of one system under training seed `seed` on its training tasks `split`,
    /// those selected, appended to `planned`. A baseline's hash covers the pool, split and
    /// context it shares with the in-context models ([`shared_with_baselines`]).
    fn plan_baselines<'a>(
        &self,
        run: &'a SystemRun,
        system: usize,
        seed: usize,
        split: &'a [usize],
        planned: &mut Vec<TrainingJob<'a>>,
    ) -> Result<()>
    where
        'r: 'a,
    {
        let spec = run.spec;
        for &method in &self.methods {
            let options = self.options;
            let Some(baseline) =
                BaselineConfig::of(method, options.profile, options.seed, split.len())
            else {
                continue;
            };
            let baseline = baseline.with_seed_offset(seed as u64);
            let config = serde_json::to_value(&baseline)?;
            let hash = config_hash(&[
                &config.to_string(),
                &run.spec_json,
                options.backend.name(),
                &shared_with_baselines(&run.lilad_configs[0]),
            ]);
            let dir = self.model_dir(spec, method, &hash);
            forget_if_forced(&dir, options.force)?;
            let baseline_run = BaselineRun {
                system: &spec.name,
                pool: &run.pool,
                train_tasks: split,
                dir: dir.clone(),
                backend: options.backend,
                progress: self.observer,
            };
            planned.push(TrainingJob {
                planned: planned.len(),
                system,
                seed,
                method,
                start_from: None,
                what: JobKind::Baseline {
                    baseline,
                    run: baseline_run,
                },
                config,
                hash,
                dir,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forcing_an_entry_another_holder_has_locked_fails_and_keeps_it() {
        let root = tempfile::tempdir().unwrap();
        let entry = root.path().join("models").join("sp-icl-0123");
        let trained = entry.join(MODEL_DIR).join("trained.json");
        std::fs::create_dir_all(trained.parent().unwrap()).unwrap();
        std::fs::write(&trained, b"{}").unwrap();
        let held = crate::lock::lock_entry(&entry, || panic!("nobody holds it yet")).unwrap();

        let err = forget_if_forced(&entry, true).unwrap_err().to_string();
        assert!(
            err.contains(&entry.display().to_string())
                && err.contains("another process holds its lock")
                && err.contains("sp-icl-0123.lock"),
            "{err}"
        );
        assert_eq!(std::fs::read(&trained).unwrap(), b"{}");

        // Released, the entry goes, and the lock is free again for its next training.
        drop(held);
        forget_if_forced(&entry, true).unwrap();
        assert!(!entry.exists());
        assert!(crate::lock::try_lock_entry(&entry).unwrap().is_some());
    }

    #[test]
    fn without_force_a_locked_entry_is_left_alone() {
        let root = tempfile::tempdir().unwrap();
        let entry = root.path().join("sp-icl-0123");
        std::fs::create_dir_all(&entry).unwrap();
        let _held = crate::lock::lock_entry(&entry, || panic!("nobody holds it yet")).unwrap();
        forget_if_forced(&entry, false).unwrap();
        assert!(entry.is_dir());
    }
}
