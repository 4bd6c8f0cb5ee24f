//! The trainings of a run: each model's configuration, its place in the cache (a hash of
//! what determines it), the order the jobs start in, and the jobs run on the workers.

use std::collections::{BTreeMap, BTreeSet};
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

/// The in-context methods' configurations of one system, one per training seed.
pub(super) struct InContextSeeds {
    /// ICL's: the profile's (the *short* ICL, where LILAD's `G` trains longer).
    pub icl: Vec<TrainConfig>,
    /// LILAD's; its pool and context sizes are every method's.
    pub lilad: Vec<TrainConfig>,
    /// The matched ICL of each LILAD ([`TrainConfig::matched_icl`]).
    pub matched: Vec<TrainConfig>,
}

/// What of a system the plan of its models needs: its definition and the in-context
/// configurations, not its pool.
pub(super) struct SystemConfigs<'a> {
    pub spec: &'a SystemSpec,
    /// [`training_json`] of `spec`.
    pub spec_json: &'a str,
    pub seeds: &'a InContextSeeds,
}

impl SystemConfigs<'_> {
    /// How many tasks of the pool the models train on: the pool's, less the in-context
    /// validation tasks ([`lilad_dataset::TaskPool::train_validation_split`]).
    fn train_tasks(&self) -> usize {
        let config = &self.seeds.lilad[0];
        config.pool_tasks.saturating_sub(config.validation_tasks)
    }
}

/// One model of the plan: which, where it is cached, what the manifest records of it. Known
/// before any pool is generated, so that `--status` and the shards need none.
pub(super) struct PlannedModel<'a> {
    /// Index of its system in the plan's [`SystemConfigs`].
    pub system: usize,
    /// Index of its training seed (0: the first).
    pub seed: usize,
    pub method: MethodId,
    /// Whether the run selected the method (a warm-started LILAD's ICL may be unselected).
    pub selected: bool,
    /// A warm-started LILAD's: the ICL model whose `G` it starts from (a model of its own,
    /// which this one waits for).
    pub start_from: Option<PathBuf>,
    what: ModelKind<'a>,
    /// The configuration as the manifest records it.
    config: serde_json::Value,
    hash: String,
    pub dir: PathBuf,
}

/// What a [`PlannedModel`] trains.
enum ModelKind<'a> {
    /// ICL or LILAD, through [`train_in_context`].
    InContext(&'a TrainConfig),
    /// MAML or CVaR.
    Baseline(BaselineConfig),
}

/// The cost model the shards are balanced by, fitted to the quick profile's 20 trainings
/// on the AVX2 VM of docs/BENCHMARKS.md (one core each): a transformer step costs its tokens
/// times `n_layer d_model^2 + STATE_WORK dim d_model` units, a LILAD step `LILAD_V_WORK`
/// times the transformer's share more (its `V` network and three groups of queries, whatever
/// the state's dimension), a baseline step its pairs times the MLP's hidden weights (the
/// state's dimension barely shows at these widths) times `BASELINE_WORK`.
const STATE_WORK: f64 = 3.0;
/// See [`STATE_WORK`].
const LILAD_V_WORK: f64 = 3.6;
/// See [`STATE_WORK`].
const BASELINE_WORK: f64 = 0.36;
/// Seconds of one core of that VM per unit at the quick profile's sizes, the unit of
/// [`PlannedModel::cost`] (larger models do more work a second: the unit compares models).
const SECONDS_PER_WORK: f64 = 1.78e-8;

impl PlannedModel<'_> {
    /// The expected cost of training it ([`STATE_WORK`]): its steps times the work of a step,
    /// which grows with the batch, the context, the model's width and depth and the state's
    /// dimension `dim`.
    pub fn cost(&self, dim: usize) -> f64 {
        let work = match &self.what {
            ModelKind::InContext(config) => {
                let m = &config.model;
                let transformer = (m.n_layer * m.d_model * m.d_model) as f64;
                let state = STATE_WORK * (dim * m.d_model) as f64;
                let v = if self.method == MethodId::Lilad {
                    LILAD_V_WORK * transformer
                } else {
                    0.0
                };
                let tokens = (config.batch_tasks * (m.context + 1)) as f64;
                // ICL's steps are all G's; the matched ICL skips LILAD's V steps.
                let steps = if self.method == MethodId::Lilad {
                    config.max_steps()
                } else {
                    config.dynamics_steps()
                };
                steps as f64 * tokens * (transformer + state + v)
            }
            ModelKind::Baseline(baseline) => baseline.training_work() * BASELINE_WORK,
        };
        work * SECONDS_PER_WORK
    }
}

/// One model to train (or load from the cache) in this run.
struct TrainingJob<'a> {
    /// Its place in the order planned: system by system, seed by seed, the methods in order.
    planned: usize,
    model: PlannedModel<'a>,
}

impl TrainingJob<'_> {
    /// The stage's name: `train <method>`, with its seed after the first (`train icl (seed 2)`).
    fn stage(&self) -> String {
        match self.model.seed {
            0 => format!("train {}", self.model.method),
            k => format!("train {} (seed {})", self.model.method, k + 1),
        }
    }

    /// The order the jobs start in, the longest first so that the last to start are short
    /// and the workers end close together: by method, LILAD (several times ICL's cost), ICL,
    /// the matched ICL, MAML (about twice CVaR's), CVaR, except that ICL comes first when
    /// LILAD and the matched ICL start from its `G` (`warm`); within a method, systems of more
    /// state dimensions (longer steps) first.
    fn start_order(
        &self,
        runs: &[SystemRun],
        warm: bool,
    ) -> (usize, std::cmp::Reverse<usize>, usize) {
        use MethodId::{Cvar, Icl, IclMatched, Lilad, Maml};
        let order = if warm {
            [Icl, Lilad, IclMatched, Maml, Cvar]
        } else {
            [Lilad, Icl, IclMatched, Maml, Cvar]
        };
        let method = order
            .iter()
            .position(|&m| m == self.model.method)
            .unwrap_or(usize::MAX);
        (
            method,
            std::cmp::Reverse(runs[self.model.system].spec.dim()),
            self.model.seed,
        )
    }
}

/// For each model of `models`, the index of the model it starts from (a warm-started LILAD's
/// ICL), when that one is among them.
pub(super) fn dependencies(models: &[&PlannedModel]) -> Vec<Option<usize>> {
    models
        .iter()
        .map(|model| {
            let from = model.start_from.as_ref()?;
            models
                .iter()
                .position(|other| other.dir.join(MODEL_DIR) == *from)
        })
        .collect()
}

/// Where the model of `dir` stands in the cache: finished (an in-context run's `model/`, a
/// baseline's configuration file, each written last and atomically), locked by a process
/// training it, or missing.
pub(super) fn model_state(model: &PlannedModel) -> Result<super::shard::ModelState> {
    use super::shard::ModelState;
    let dir = &model.dir;
    let finished = match model.what {
        ModelKind::InContext(_) => dir.join(MODEL_DIR).is_dir(),
        ModelKind::Baseline(_) => dir.join(lilad_baselines::CONFIG_FILE).is_file(),
    };
    if finished {
        return Ok(ModelState::Cached);
    }
    if let Some(holder) = crate::lock::holder(dir)? {
        return Ok(ModelState::Locked { holder });
    }
    let resumable = dir.join(lilad_trainer::CHECKPOINTS_DIR).is_dir();
    Ok(ModelState::Missing { resumable })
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
    /// With `only`, the models of those cache entries alone (a shard's).
    ///
    /// Each training gives the numbers it gives alone: none draws from a generator another
    /// touches, and none depends on how many threads it gets.
    pub(super) fn train_models(
        &mut self,
        runs: &[SystemRun],
        jobs: usize,
        only: Option<&BTreeSet<PathBuf>>,
    ) -> Result<Vec<Vec<SystemModels>>> {
        let splits: Vec<Vec<usize>> = runs
            .iter()
            .map(|run| {
                let validation = run.in_context.lilad[0].validation_tasks;
                run.pool.train_validation_split(validation).0
            })
            .collect();
        let configs: Vec<SystemConfigs> = runs.iter().map(SystemRun::configs).collect();
        let models = self.plan_models(&configs)?;
        let mut planned: Vec<TrainingJob> = models
            .into_iter()
            .filter(|model| only.is_none_or(|only| only.contains(&model.dir)))
            .enumerate()
            .map(|(planned, model)| TrainingJob { planned, model })
            .collect();
        for job in &planned {
            forget_if_forced(&job.model.dir, self.options.force)?;
        }
        let warm = planned.iter().any(|job| job.model.start_from.is_some());
        planned.sort_by_key(|job| job.start_order(runs, warm));
        // A warm-started LILAD waits for the ICL whose G it starts from.
        let after = dependencies(&planned.iter().map(|job| &job.model).collect::<Vec<_>>());
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let workers = Workers::new(jobs, planned.len(), cores);
        let done = workers.run_after(&after, |i| self.train_job(&planned[i], runs, &splits))?;
        Ok(self.collect_models(runs, planned, done))
    }

    /// One job on a worker: the model trained or loaded, its stage reported, its training
    /// time kept beside it.
    fn train_job(
        &self,
        job: &TrainingJob,
        runs: &[SystemRun],
        splits: &[Vec<usize>],
    ) -> Result<Done> {
        let model = &job.model;
        let run = &runs[model.system];
        let stage = job.stage();
        // Another process on the same results directory trains this entry once, not beside it.
        let _lock = crate::lock::lock_entry(&model.dir, || {
            self.observer.note(&format!(
                "waiting for another process to finish {}",
                model.dir.display()
            ));
        })?;
        self.matrix.start(&run.spec.name, &stage);
        let t = Instant::now();
        let trained = match &model.what {
            ModelKind::InContext(config) => Trained::InContext(Box::new(train_in_context(
                run.spec,
                config,
                &run.pool,
                self.options.backend,
                &model.dir,
                model.start_from.as_deref(),
                true,
                self.observer,
            )?)),
            ModelKind::Baseline(baseline) => {
                let baseline_run = BaselineRun {
                    system: &run.spec.name,
                    pool: &run.pool,
                    train_tasks: &splits[model.system],
                    dir: model.dir.clone(),
                    backend: self.options.backend,
                    progress: self.observer,
                };
                let (method, reused) = baseline.train(&baseline_run)?;
                Trained::Baseline { method, reused }
            }
        };
        let seconds = t.elapsed().as_secs_f64();
        self.matrix.done(&run.spec.name, &stage, seconds);
        // Kept beside the model as soon as it is done, for a rerun that reuses it.
        let training_seconds = training_seconds(&model.dir, trained.reused(), seconds)?;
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
            let stage = job.stage();
            let model = job.model;
            let system = &runs[model.system].spec.name;
            self.record_stage(system, &stage, done.seconds);
            self.models.push(ModelEntry {
                system: system.clone(),
                method: model.method.to_string(),
                seed: model.seed + 1,
                dir: model.dir,
                config_hash: model.hash,
                config: model.config,
                reused: done.trained.reused(),
                training_seconds: done.training_seconds,
            });
            let entry = &mut models[model.system][model.seed];
            match done.trained {
                Trained::InContext(outcome) => {
                    entry.in_context.insert(model.method, outcome.model);
                }
                Trained::Baseline { method, .. } => {
                    entry.baselines.insert(model.method, method);
                }
            }
        }
        models
    }

    /// The models of `systems`, system by system and seed by seed: ICL and LILAD, then MAML
    /// and CVaR, those selected (and a warm-started LILAD's ICL).
    pub(super) fn plan_models<'a>(
        &self,
        systems: &[SystemConfigs<'a>],
    ) -> Result<Vec<PlannedModel<'a>>>
    where
        'r: 'a,
    {
        let mut planned = Vec::new();
        for (system, configs) in systems.iter().enumerate() {
            for seed in 0..self.options.seeds as usize {
                self.plan_in_context(configs, system, seed, &mut planned)?;
                self.plan_baselines(configs, system, seed, &mut planned)?;
            }
        }
        Ok(planned)
    }

    /// ICL, LILAD and the matched ICL of one system under training seed `seed`, those
    /// selected, appended to `planned`. A warm-started LILAD and its matched ICL need the ICL
    /// model of their seed, selected or not, and their hashes cover that ICL's.
    fn plan_in_context<'a>(
        &self,
        configs: &SystemConfigs<'a>,
        system: usize,
        seed: usize,
        planned: &mut Vec<PlannedModel<'a>>,
    ) -> Result<()> {
        let spec = configs.spec;
        let seeds = configs.seeds;
        let (icl, lilad, matched) = (&seeds.icl[seed], &seeds.lilad[seed], &seeds.matched[seed]);
        let warm = lilad.warm_start.is_some()
            && [MethodId::Lilad, MethodId::IclMatched]
                .iter()
                .any(|m| self.methods.contains(m));
        let backend = self.options.backend.name();
        let icl_hash = config_hash(&[&icl.to_toml(), configs.spec_json, backend]);
        let icl_dir = self.model_dir(spec, MethodId::Icl, &icl_hash);
        let methods = [
            (MethodId::Icl, icl),
            (MethodId::IclMatched, matched),
            (MethodId::Lilad, lilad),
        ];
        for (method, config) in methods {
            let selected = self.methods.contains(&method);
            // A warm-started LILAD or matched ICL needs its ICL, selected or not.
            let needed = selected || (method == MethodId::Icl && warm);
            if !needed {
                continue;
            }
            let start_from = (method != MethodId::Icl && warm).then(|| icl_dir.join(MODEL_DIR));
            let hash = match &start_from {
                // The G it starts from is part of what the model is.
                Some(_) => config_hash(&[
                    &config.to_toml(),
                    configs.spec_json,
                    backend,
                    &format!("G from icl-{icl_hash}"),
                ]),
                None => config_hash(&[&config.to_toml(), configs.spec_json, backend]),
            };
            planned.push(PlannedModel {
                system,
                seed,
                method,
                selected,
                start_from,
                what: ModelKind::InContext(config),
                config: serde_json::to_value(config)?,
                dir: self.model_dir(spec, method, &hash),
                hash,
            });
        }
        Ok(())
    }

    /// MAML and CVaR of one system under training seed `seed`, those selected, appended to
    /// `planned`. A baseline's hash covers the pool, split and context it shares with the
    /// in-context models ([`shared_with_baselines`]).
    fn plan_baselines<'a>(
        &self,
        configs: &SystemConfigs<'a>,
        system: usize,
        seed: usize,
        planned: &mut Vec<PlannedModel<'a>>,
    ) -> Result<()> {
        let spec = configs.spec;
        let options = self.options;
        for &method in &self.methods {
            let Some(baseline) =
                BaselineConfig::of(method, options.profile, options.seed, configs.train_tasks())
            else {
                continue;
            };
            let baseline = baseline.with_seed_offset(seed as u64);
            let config = serde_json::to_value(&baseline)?;
            let hash = config_hash(&[
                &config.to_string(),
                configs.spec_json,
                options.backend.name(),
                &shared_with_baselines(&configs.seeds.lilad[0]),
            ]);
            planned.push(PlannedModel {
                system,
                seed,
                method,
                selected: true,
                start_from: None,
                what: ModelKind::Baseline(baseline),
                config,
                dir: self.model_dir(spec, method, &hash),
                hash,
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
