//! `cargo xtask reproduce-table1`: the whole experiment matrix, the table, the figures and the
//! manifest.
//!
//! Every system's pool, then every method trained (cached by configuration hash, resumable),
//! the trainings side by side on the cores ([`Workers`]); then for each system in turn the
//! test protocol with one test-time context size for all methods, every method evaluated
//! through [`lilad_dataset::evaluate_protocols`], `table1.{md,csv,json}` and the figures under
//! `<out>/<profile>/`; at the end `manifest.json`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use lilad_certify::{CertifyConfig, InContextMethod};
use lilad_dataset::{DynamicsMethod, Evaluation, TaskPool, TestProtocol, evaluate_protocols};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{Method, Profile, TrainConfig, TrainedModel, write_atomic};
use serde::Serialize;

use crate::report::{ReportArgs, Reporter, Stages};
use crate::table::{self, METHODS, PaperTable, SystemResults};
use crate::train::{pool_of_size, train_in_context};
use crate::util::{load_system, workspace_root};
use crate::workers::Workers;

/// Arguments of `cargo xtask reproduce-table1`.
#[derive(clap::Args)]
pub struct Args {
    /// smoke (minutes, checks the pipeline), quick (the CPU reproduction), paper (Table 2 sizes,
    /// for a GPU through --backend wgpu).
    #[arg(long, default_value = "quick")]
    profile: Profile,
    /// Backend: ndarray, flex or wgpu (when built with it).
    #[arg(long, default_value_t = BackendKind::default())]
    backend: BackendKind,
    /// Systems, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "sp,dp,mg,seir,pde")]
    systems: Vec<String>,
    /// Methods, comma separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "icl,maml,cvar,stable-linear,lilad"
    )]
    methods: Vec<String>,
    /// Seed of every training run (default: each profile's).
    #[arg(long)]
    seed: Option<u64>,
    /// Results root; the run writes into <out>/<profile>/.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Retrain every model instead of reusing finished ones.
    #[arg(long)]
    force: bool,
    /// Train LILAD with this configuration (TOML, as `train --print-config` writes it) on
    /// every system instead of the profile's; cached under its own hash.
    #[arg(long, value_name = "FILE.toml")]
    lilad_config: Option<PathBuf>,
    /// Train ICL with this configuration instead of the profile's (as `--lilad-config`).
    #[arg(long, value_name = "FILE.toml")]
    icl_config: Option<PathBuf>,
    /// How many models train at once, the cores shared out among them (default: one per core
    /// on a CPU backend at the smoke and quick profiles, one otherwise). With 1 the systems run
    /// one after the other, each pool held only while its system trains; the numbers are the
    /// same with any N.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    jobs: Option<u64>,
    #[command(flatten)]
    report: ReportArgs,
}

/// The configuration of `method` read from `path` (`--lilad-config`, `--icl-config`).
fn method_config_file(path: &Path, method: Method, flag: &str) -> Result<TrainConfig> {
    let config = TrainConfig::from_toml_file(path)?;
    if config.method != method {
        bail!(
            "{flag} {}: field `method` is `{}`; this option takes a configuration with \
             method = \"{}\"",
            path.display(),
            config.method.name(),
            method.name()
        );
    }
    Ok(config)
}

/// One model to train (or load from the cache) in [`Reproduction::train_models`]: which, where
/// it goes, and what the manifest records of it.
struct TrainingJob<'a> {
    /// Its place in the order planned: system by system, each system's methods in order.
    planned: usize,
    /// Index of its system in the round's [`SystemRun`]s.
    system: usize,
    name: &'static str,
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
        baseline: crate::baselines::BaselineConfig,
        run: crate::baselines::BaselineRun<'a>,
    },
}

impl TrainingJob<'_> {
    /// The order the jobs start in, the longest first so that the last to start are short
    /// and the workers end close together: by method, LILAD (several times ICL's cost), ICL,
    /// MAML (about twice CVaR's), CVaR; within a method, systems of more state dimensions
    /// (longer steps) first.
    fn start_order(&self, runs: &[SystemRun]) -> (usize, std::cmp::Reverse<usize>) {
        let method = ["lilad", "icl", "maml", "cvar"]
            .iter()
            .position(|&m| m == self.name)
            .unwrap_or(usize::MAX);
        (method, std::cmp::Reverse(runs[self.system].spec.dim()))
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

/// One system's trained models, by method.
#[derive(Default)]
struct SystemModels {
    in_context: BTreeMap<&'static str, TrainedModel>,
    baselines: BTreeMap<&'static str, Box<dyn DynamicsMethod + Send>>,
}

/// How many models train at once unless `--jobs` says: one per core on a CPU backend at the
/// smoke and quick profiles; one on a GPU (its kernels take a whole step at once) and at the
/// paper profile (whose pools, all held at once, would take gigabytes).
fn default_jobs(profile: Profile, backend: BackendKind) -> usize {
    let cpu = BackendKind::CPU.contains(&backend);
    if cpu && profile != Profile::Paper {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        1
    }
}

/// Wall time of one stage.
#[derive(Clone, Debug, Serialize)]
struct Stage {
    system: String,
    stage: String,
    seconds: f64,
}

/// A trained model's place in the cache.
#[derive(Clone, Debug, Serialize)]
struct ModelEntry {
    system: String,
    method: String,
    dir: PathBuf,
    config_hash: String,
    config: serde_json::Value,
    /// Whether this run found the model finished in the cache and loaded it.
    reused: bool,
    /// Wall time of the training run that finished the model (kept beside it, so a rerun
    /// that reuses the model still reports it; a resumed run counts only its own part).
    training_seconds: Option<f64>,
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

#[derive(Serialize)]
struct Manifest {
    command: Vec<String>,
    commit: String,
    worktree_clean: Option<bool>,
    profile: String,
    backend: String,
    seed: Option<u64>,
    machine: Machine,
    models: Vec<ModelEntry>,
    stages: Vec<Stage>,
    total_seconds: f64,
}

#[derive(Serialize)]
struct Machine {
    cpu: String,
    threads: usize,
    memory_gib: f64,
    os: String,
}

fn machine() -> Machine {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let cpu =
        crate::util::cpu_model(&cpuinfo).unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let memory_kib: f64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|r| r.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0.0);
    Machine {
        cpu,
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        memory_gib: memory_kib / (1024.0 * 1024.0),
        os: std::env::consts::OS.to_string(),
    }
}

fn git(args: &[&str]) -> Option<String> {
    let out = std::process::Command::new("git")
        .args(args)
        .current_dir(workspace_root())
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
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

/// The training configuration of an in-context method under the profile and seed.
fn in_context_config(
    profile: Profile,
    method: Method,
    spec: &SystemSpec,
    seed: Option<u64>,
) -> TrainConfig {
    let mut config = TrainConfig::profile(profile, method, &spec.name, spec.dim());
    if let Some(seed) = seed {
        config.seed = seed;
    }
    config
}

/// The selected methods in the table's order, after checking every `--methods` name.
fn selected_methods(requested: &[String]) -> Result<Vec<&'static str>> {
    for m in requested {
        if !METHODS.contains(&m.as_str()) {
            bail!(
                "--methods: unknown method `{m}`; choose from {}",
                METHODS.join(",")
            );
        }
    }
    Ok(METHODS
        .iter()
        .copied()
        .filter(|m| requested.iter().any(|a| a == m))
        .collect())
}

/// The table's columns: the methods, and LILAD's uncertified G beside LILAD.
fn table_columns(methods: &[&'static str]) -> Vec<&'static str> {
    let mut columns = methods.to_vec();
    if methods.contains(&"lilad") {
        columns.push(table::LILAD_UNCERTIFIED);
    }
    columns
}

/// The systems named by `--systems`, loaded from their definitions.
fn load_systems(names: &[String]) -> Result<Vec<SystemSpec>> {
    names
        .iter()
        .map(|s| load_system(s).with_context(|| format!("--systems: `{s}`")))
        .collect()
}

/// `cargo xtask reproduce-table1`: checks the arguments, then the systems' pools, their models
/// trained side by side ([`Reproduction::round`]), then each system evaluated in turn,
/// writing `table1.{md,csv,json}` after each; ends with `manifest.json` and the table on
/// stdout.
pub fn run(args: Args) -> Result<()> {
    let started = Instant::now();
    let methods = selected_methods(&args.methods)?;
    let columns = table_columns(&methods);
    let specs = load_systems(&args.systems)?;
    let root = args.out.join(args.profile.name());
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let paper = PaperTable::load(&workspace_root().join("data/paper-table1.json"))?;

    // Bars on a terminal; off one (a log file, CI), a line per stage started and done.
    let progress = Reporter::new(&args.report);
    let mut reproduction = Reproduction::new(&args, root, methods, specs.len(), &progress)?;
    let jobs =
        (args.jobs.map(|n| n as usize)).unwrap_or_else(|| default_jobs(args.profile, args.backend));
    // One job at a time: a round per system, so that only its pool is held. More: one round,
    // every system's trainings on the workers together.
    let per_round = if jobs == 1 { 1 } else { specs.len().max(1) };
    let mut results = Vec::new();
    for round in specs.chunks(per_round) {
        let (runs, models) = reproduction.round(round, jobs)?;
        for (run, models) in runs.iter().zip(models) {
            results.push(reproduction.evaluate_system(run, models, &paper)?);
            // The table so far, after every system: an interrupted run keeps what it finished
            // (and the model cache every model it trained).
            write_tables(&reproduction.root, &results, &paper, &columns)?;
        }
    }
    reproduction.finish(started, &results, &paper, &columns)
}

/// The in-context methods' training configurations: the profile's, or those read from
/// `--icl-config` and `--lilad-config`, which stand for every system; `--seed` applies to both.
struct InContextConfigs {
    profile: Profile,
    seed: Option<u64>,
    icl_file: Option<TrainConfig>,
    lilad_file: Option<TrainConfig>,
}

impl InContextConfigs {
    /// Reads and checks the configuration files the arguments name, `--lilad-config` first.
    fn from_args(args: &Args) -> Result<Self> {
        let lilad_file = (args.lilad_config.as_deref())
            .map(|path| method_config_file(path, Method::Lilad, "--lilad-config"))
            .transpose()?;
        let icl_file = (args.icl_config.as_deref())
            .map(|path| method_config_file(path, Method::Icl, "--icl-config"))
            .transpose()?;
        Ok(Self {
            profile: args.profile,
            seed: args.seed,
            icl_file,
            lilad_file,
        })
    }

    /// ICL's configuration on `spec`.
    fn icl(&self, spec: &SystemSpec) -> TrainConfig {
        self.configured(self.icl_file.as_ref(), Method::Icl, spec)
    }

    /// LILAD's configuration on `spec`; its pool and context sizes are every method's.
    fn lilad(&self, spec: &SystemSpec) -> TrainConfig {
        self.configured(self.lilad_file.as_ref(), Method::Lilad, spec)
    }

    fn configured(
        &self,
        file: Option<&TrainConfig>,
        method: Method,
        spec: &SystemSpec,
    ) -> TrainConfig {
        match file {
            Some(config) => {
                let mut config = config.clone();
                if let Some(seed) = self.seed {
                    config.seed = seed;
                }
                config
            }
            None => in_context_config(self.profile, method, spec, self.seed),
        }
    }
}

/// What one system's stages share: the system, the in-context configurations, the training
/// pool and the test protocols.
struct SystemRun<'s> {
    spec: &'s SystemSpec,
    /// The system's definition as JSON, part of every model's configuration hash.
    spec_json: String,
    icl_config: TrainConfig,
    lilad_config: TrainConfig,
    pool: TaskPool,
    /// The test protocol from initial states in the training box.
    protocol: TestProtocol,
    /// The same tasks and contexts from initial states out of the box.
    out_of_box: TestProtocol,
}

/// One system's evaluations under both protocols, keyed by method (table column).
#[derive(Default)]
struct Evaluations {
    in_box: BTreeMap<String, Evaluation>,
    out_of_box: BTreeMap<String, Evaluation>,
}

/// The state a run shares across its stages: where it writes, its progress display, and the
/// stages and models it has recorded for the manifest.
struct Reproduction<'r> {
    args: &'r Args,
    /// `<out>/<profile>/`: tables, manifest, figures and `models/`, the model cache.
    root: PathBuf,
    /// `<out>/pools/`: the pool cache.
    pools: PathBuf,
    /// The selected methods, in the table's order.
    methods: Vec<&'static str>,
    configs: InContextConfigs,
    certify: CertifyConfig,
    progress: &'r Reporter,
    /// The overall progress: a unit per method evaluated on a system.
    matrix: Stages<'r>,
    stages: Vec<Stage>,
    models: Vec<ModelEntry>,
}

impl<'r> Reproduction<'r> {
    /// Starts the overall progress of `systems` x `methods` and reads the configuration files.
    fn new(
        args: &'r Args,
        root: PathBuf,
        methods: Vec<&'static str>,
        systems: usize,
        progress: &'r Reporter,
    ) -> Result<Self> {
        let matrix = progress.stages(
            "table 1",
            (systems * methods.len()) as u64,
            "methods evaluated",
        );
        let configs = InContextConfigs::from_args(args)?;
        Ok(Self {
            args,
            root,
            pools: args.out.join("pools"),
            methods,
            configs,
            certify: CertifyConfig::default(),
            progress,
            matrix,
            stages: Vec::new(),
            models: Vec::new(),
        })
    }

    /// Ends stage `name` of `system`, begun at `since`: reports it and records its wall time.
    fn stage_done(&mut self, system: &str, name: &str, since: Instant) {
        let seconds = since.elapsed().as_secs_f64();
        self.matrix.done(system, name, seconds);
        self.record_stage(system, name, seconds);
    }

    /// Records the wall time of stage `name` of `system` for the manifest.
    fn record_stage(&mut self, system: &str, name: &str, seconds: f64) {
        self.stages.push(Stage {
            system: system.to_string(),
            stage: name.to_string(),
            seconds,
        })
    }

    /// Where the model of `method` on `spec` with configuration hash `hash` is cached.
    fn model_dir(&self, spec: &SystemSpec, method: &str, hash: &str) -> PathBuf {
        self.root
            .join("models")
            .join(format!("{}-{method}-{hash}", spec.name))
    }

    /// A round of systems: their pools (in order), then every selected model of every one
    /// trained (or loaded), `jobs` at a time. Returns the systems and their models, in order.
    fn round<'s>(
        &mut self,
        specs: &'s [SystemSpec],
        jobs: usize,
    ) -> Result<(Vec<SystemRun<'s>>, Vec<SystemModels>)> {
        let runs = specs
            .iter()
            .map(|spec| self.pool_stage(spec))
            .collect::<Result<Vec<_>>>()?;
        let models = self.train_models(&runs, jobs)?;
        Ok((runs, models))
    }

    /// One system's evaluations (each method in the table's order), its figures and its
    /// results for the tables.
    fn evaluate_system(
        &mut self,
        run: &SystemRun,
        models: SystemModels,
        paper: &PaperTable,
    ) -> Result<SystemResults> {
        let evaluations = self.evaluate_methods(run, &models.in_context, models.baselines)?;
        let results = system_results(run, paper, &self.methods, evaluations);
        self.figures(run, &models.in_context)?;
        Ok(results)
    }

    /// The pool stage: the system's configurations, its training pool (generated into
    /// `<out>/pools/`, or loaded from there) and its test protocols.
    fn pool_stage<'s>(&mut self, spec: &'s SystemSpec) -> Result<SystemRun<'s>> {
        let icl_config = self.configs.icl(spec);
        let lilad_config = self.configs.lilad(spec);
        self.matrix.start(&spec.name, "pool");
        let t = Instant::now();
        let pool = pool_of_size(
            spec,
            lilad_config.pool_tasks,
            lilad_config.pairs_per_task,
            &self.pools,
            self.progress,
        )?;
        self.stage_done(&spec.name, "pool", t);
        // One test-time context size for every method: the in-context models' context.
        let protocol = TestProtocol::with_context_pairs(spec, lilad_config.model.context);
        let out_of_box = TestProtocol::out_of_box(spec, lilad_config.model.context);
        let spec_json = serde_json::to_string(spec)?;
        Ok(SystemRun {
            spec,
            spec_json,
            icl_config,
            lilad_config,
            pool,
            protocol,
            out_of_box,
        })
    }

    /// Trains every selected model of every system of `runs` (a stage each), or loads it when
    /// finished in `<root>/models/<system>-<method>-<hash>/`, `jobs` at a time on the cores
    /// ([`Workers`]), the longest first ([`TrainingJob::start_order`]); records each in the
    /// manifest, in the systems' order.
    ///
    /// Each training gives the numbers it gives alone: none draws from a generator another
    /// touches, and none depends on how many threads it gets (docs/performance.md).
    fn train_models(&mut self, runs: &[SystemRun], jobs: usize) -> Result<Vec<SystemModels>> {
        let splits: Vec<Vec<usize>> = runs
            .iter()
            .map(|run| {
                let (train, _) = run
                    .pool
                    .train_validation_split(run.lilad_config.validation_tasks);
                train
            })
            .collect();
        let mut planned = self.plan_training(runs, &splits)?;
        planned.sort_by_key(|job| job.start_order(runs));
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let workers = Workers::new(jobs, planned.len(), cores);
        let (matrix, backend, progress) = (&self.matrix, self.args.backend, self.progress);
        let done = workers.run(planned.len(), |i| {
            let job = &planned[i];
            let run = &runs[job.system];
            let stage = format!("train {}", job.name);
            matrix.start(&run.spec.name, &stage);
            let t = Instant::now();
            let trained = match &job.what {
                JobKind::InContext(config) => Trained::InContext(Box::new(train_in_context(
                    run.spec, config, &run.pool, backend, &job.dir, true, progress,
                )?)),
                JobKind::Baseline { baseline, run } => {
                    let (method, reused) = baseline.train(run)?;
                    Trained::Baseline { method, reused }
                }
            };
            let seconds = t.elapsed().as_secs_f64();
            matrix.done(&run.spec.name, &stage, seconds);
            // Kept beside the model as soon as it is done, for a rerun that reuses it.
            let training_seconds = training_seconds(&job.dir, trained.reused(), seconds)?;
            Ok(Done {
                trained,
                seconds,
                training_seconds,
            })
        })?;
        // Back in the systems' order (the order planned) for the manifest.
        let mut finished: Vec<(TrainingJob, Done)> = planned.into_iter().zip(done).collect();
        finished.sort_by_key(|(job, _)| job.planned);
        let mut models: Vec<SystemModels> = runs.iter().map(|_| SystemModels::default()).collect();
        for (job, done) in finished {
            let system = &runs[job.system].spec.name;
            self.record_stage(system, &format!("train {}", job.name), done.seconds);
            self.models.push(ModelEntry {
                system: system.clone(),
                method: job.name.to_string(),
                dir: job.dir,
                config_hash: job.hash,
                config: job.config,
                reused: done.trained.reused(),
                training_seconds: done.training_seconds,
            });
            let entry = &mut models[job.system];
            match done.trained {
                Trained::InContext(outcome) => {
                    entry.in_context.insert(job.name, outcome.model);
                }
                Trained::Baseline { method, .. } => {
                    entry.baselines.insert(job.name, method);
                }
            }
        }
        Ok(models)
    }

    /// The models to train, system by system: ICL and LILAD, then MAML and CVaR on the
    /// system's training tasks (`splits`), those selected; with `--force` their cached
    /// directories are removed first. A baseline's hash covers LILAD's configuration too,
    /// whose pool and context the baselines share.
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
            let spec = run.spec;
            for (name, config) in [("icl", &run.icl_config), ("lilad", &run.lilad_config)] {
                if !self.methods.contains(&name) {
                    continue;
                }
                let hash =
                    config_hash(&[&config.to_toml(), &run.spec_json, self.args.backend.name()]);
                let dir = self.model_dir(spec, name, &hash);
                forget_if_forced(&dir, self.args.force)?;
                planned.push(TrainingJob {
                    planned: planned.len(),
                    system,
                    name,
                    what: JobKind::InContext(config),
                    config: serde_json::to_value(config)?,
                    hash,
                    dir,
                });
            }
            for &name in &self.methods {
                let Some(baseline) = crate::baselines::BaselineConfig::of(
                    name,
                    self.args.profile,
                    self.args.seed,
                    splits[system].len(),
                ) else {
                    continue;
                };
                let config = serde_json::to_value(&baseline)?;
                let hash = config_hash(&[
                    &config.to_string(),
                    &run.spec_json,
                    self.args.backend.name(),
                    &run.lilad_config.to_toml(),
                ]);
                let dir = self.model_dir(spec, name, &hash);
                forget_if_forced(&dir, self.args.force)?;
                let baseline_run = crate::baselines::BaselineRun {
                    system: &spec.name,
                    pool: &run.pool,
                    train_tasks: &splits[system],
                    dir: dir.clone(),
                    backend: self.args.backend,
                    progress: self.progress,
                };
                planned.push(TrainingJob {
                    planned: planned.len(),
                    system,
                    name,
                    what: JobKind::Baseline {
                        baseline,
                        run: baseline_run,
                    },
                    config,
                    hash,
                    dir,
                });
            }
        }
        Ok(planned)
    }

    /// Every selected method in the table's order: the in-context models as trained (LILAD
    /// certified), the baselines trained (MAML, CVaR) or fitted per task (stable-linear);
    /// each evaluated, and LILAD's G uncertified beside LILAD, a diagnostic column.
    fn evaluate_methods(
        &mut self,
        run: &SystemRun,
        trained: &BTreeMap<&str, TrainedModel>,
        mut baselines: BTreeMap<&'static str, Box<dyn DynamicsMethod + Send>>,
    ) -> Result<Evaluations> {
        let mut evaluations = Evaluations::default();
        for name in self.methods.clone() {
            let method: Box<dyn DynamicsMethod + '_> = match name {
                "icl" | "lilad" => {
                    Box::new(InContextMethod::new(&trained[name], name, self.certify))
                }
                "stable-linear" => crate::baselines::stable_linear(),
                "maml" | "cvar" => baselines
                    .remove(name)
                    .expect("every selected baseline was trained"),
                other => bail!("no such method `{other}`"),
            };
            // LILAD's G without the certificate, beside LILAD: what training did to G apart
            // from what gamma changes.
            let uncertified = (name == "lilad").then(|| {
                Box::new(InContextMethod::uncertified(
                    &trained[name],
                    table::LILAD_UNCERTIFIED,
                )) as Box<dyn DynamicsMethod + '_>
            });
            for method in std::iter::once(method).chain(uncertified) {
                self.evaluate_method(run, method.as_ref(), &mut evaluations)?;
            }
            self.matrix.inc(1);
        }
        Ok(evaluations)
    }

    /// The stage `evaluate <method>`: rolls the method out on the in-box and the out-of-box
    /// protocols and keeps both evaluations under its name.
    fn evaluate_method(
        &mut self,
        run: &SystemRun,
        method: &dyn DynamicsMethod,
        evaluations: &mut Evaluations,
    ) -> Result<()> {
        let spec = run.spec;
        let name = method.name().to_string();
        self.matrix.start(&spec.name, &format!("evaluate {name}"));
        let t = Instant::now();
        // One adaptation per test task serves both protocols: they share tasks and contexts.
        let [in_box, out_of_box]: [Evaluation; 2] = evaluate_protocols(
            method,
            &[&run.protocol, &run.out_of_box],
            spec.converged_radius,
        )
        .with_context(|| format!("evaluating {name} on {}", spec.name))?
        .try_into()
        .expect("one evaluation per protocol");
        evaluations.in_box.insert(name.clone(), in_box);
        evaluations.out_of_box.insert(name.clone(), out_of_box);
        self.stage_done(&spec.name, &format!("evaluate {name}"), t);
        Ok(())
    }

    /// The stage `figures`: the system's figures of ICL and LILAD under `<root>/figures/`
    /// (none unless both were trained).
    fn figures(&mut self, run: &SystemRun, trained: &BTreeMap<&str, TrainedModel>) -> Result<()> {
        let spec = run.spec;
        self.matrix.start(&spec.name, "figures");
        let t = Instant::now();
        crate::figures_of_run::draw(spec, &run.protocol, trained, &self.root, self.progress)?;
        self.stage_done(&spec.name, "figures", t);
        Ok(())
    }

    /// Ends the run: writes `<root>/manifest.json` (command, commit, machine, every model and
    /// stage, total time), prints the table and where the run wrote.
    fn finish(
        self,
        started: Instant,
        results: &[SystemResults],
        paper: &PaperTable,
        columns: &[&str],
    ) -> Result<()> {
        self.matrix.finish_and_clear();
        let manifest = Manifest {
            command: std::env::args().collect(),
            commit: git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into()),
            worktree_clean: git(&["status", "--porcelain"]).map(|s| s.is_empty()),
            profile: self.args.profile.name().into(),
            backend: self.args.backend.name().into(),
            seed: self.args.seed,
            machine: machine(),
            models: self.models,
            stages: self.stages,
            total_seconds: started.elapsed().as_secs_f64(),
        };
        write_atomic(
            &self.root.join("manifest.json"),
            serde_json::to_string_pretty(&manifest)?.as_bytes(),
        )?;
        print!("{}", table::markdown(results, paper, columns));
        eprintln!(
            "wrote {} in {:.1} min",
            self.root.display(),
            manifest.total_seconds / 60.0
        );
        Ok(())
    }
}

/// The system's results for the tables: both protocols' evaluations, how many ground-truth
/// rollouts converge, and the methods the paper did not run on it.
fn system_results(
    run: &SystemRun,
    paper: &PaperTable,
    methods: &[&str],
    evaluations: Evaluations,
) -> SystemResults {
    let spec = run.spec;
    let paper_row = paper.systems.get(&table::paper_system_name(&spec.name));
    let beyond_paper = methods
        .iter()
        .filter(|m| paper_row.is_some() && paper.value(&spec.name, table::Metric::Mae, m).is_none())
        .map(|m| m.to_string())
        .collect();
    SystemResults {
        system: spec.name.clone(),
        dim: spec.dim(),
        converged_radius: spec.converged_radius,
        evaluations: evaluations.in_box,
        beyond_paper,
        truth_converged: run.protocol.ground_truth_converged(spec.converged_radius),
        out_of_box: table::OutOfBox {
            scale: spec.test.ood_scale,
            scaled: spec.test.ood_scaled.clone(),
            truth_converged: run.out_of_box.ground_truth_converged(spec.converged_radius),
            evaluations: evaluations.out_of_box,
        },
    }
}

/// With `--force`, removes a cached model so it is trained again.
fn forget_if_forced(dir: &Path, force: bool) -> Result<()> {
    if force && dir.exists() {
        std::fs::remove_dir_all(dir)
            .with_context(|| format!("removing {} (--force)", dir.display()))?;
    }
    Ok(())
}

/// Writes `<root>/table1.md`, `table1.csv` and `table1.json` (every rollout's errors, each
/// certificate) from the systems finished so far.
fn write_tables(
    root: &Path,
    results: &[SystemResults],
    paper: &PaperTable,
    methods: &[&str],
) -> Result<()> {
    write_atomic(
        &root.join("table1.md"),
        table::markdown(results, paper, methods).as_bytes(),
    )?;
    write_atomic(
        &root.join("table1.csv"),
        table::csv(results, paper, methods)?.as_bytes(),
    )?;
    let json = serde_json::json!({
        "paper_source": paper.source,
        "metrics": "MAE and RMSE per rollout over steps 1..=horizon and all coordinates; mean and population std over tasks x initial states",
        "systems": results,
    });
    write_atomic(
        &root.join("table1.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    Ok(())
}
