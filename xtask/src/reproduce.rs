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
use lilad_dataset::{
    DynamicsMethod, Evaluation, StressSweep, TaskPool, TestProtocol, evaluate_protocols,
};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{MODEL_DIR, Method, Profile, TrainConfig, TrainedModel, write_atomic};
use serde::Serialize;

use crate::report::{ReportArgs, Reporter, Stages};
use crate::stress::SweepEvaluations;
use crate::table::{self, METHODS, PaperTable, SeedEvaluations, SystemResults};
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
    /// Train every model under N seeds: the first is --seed (or the profile's), the others
    /// the N - 1 after it. The pool and the test draw stay the same; the tables show the mean
    /// over seeds and the spread between them, and the comparisons resample seeds too.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    seeds: u64,
    /// Test tasks to draw, instead of each system's `[test] tasks` (the paper's 5).
    #[arg(long, value_name = "M", value_parser = clap::value_parser!(u64).range(1..))]
    test_tasks: Option<u64>,
    /// Leave out the stress sweep (`stress.md`, Figure 3) that follows each system's table.
    #[arg(long)]
    skip_stress: bool,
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
    /// Train LILAD as the paper's Algorithm 1, `G` and `V` from their seeded initialisation,
    /// instead of from the trained ICL `G` of the same seed (docs/REPRODUCTION.md).
    #[arg(long, conflicts_with = "lilad_config")]
    lilad_from_scratch: bool,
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
    /// Its place in the order planned: system by system, seed by seed, the methods in order.
    planned: usize,
    /// Index of its system in the round's [`SystemRun`]s.
    system: usize,
    /// Index of its training seed (0: the first).
    seed: usize,
    name: &'static str,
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
        baseline: crate::baselines::BaselineConfig,
        run: crate::baselines::BaselineRun<'a>,
    },
}

impl TrainingJob<'_> {
    /// The stage's name: `train <method>`, with its seed after the first (`train icl (seed 2)`).
    fn stage(&self) -> String {
        match self.seed {
            0 => format!("train {}", self.name),
            k => format!("train {} (seed {})", self.name, k + 1),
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
        let order = if warm {
            ["icl", "lilad", "maml", "cvar"]
        } else {
            ["lilad", "icl", "maml", "cvar"]
        };
        let method = order
            .iter()
            .position(|&m| m == self.name)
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
    /// Which training seed, 1 for the first (`--seeds`).
    seed: usize,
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
    seeds: u64,
    test_tasks: Option<u64>,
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
    from_scratch: bool,
) -> TrainConfig {
    let mut config = if from_scratch {
        TrainConfig::from_scratch(profile, method, &spec.name, spec.dim())
    } else {
        TrainConfig::profile(profile, method, &spec.name, spec.dim())
    };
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
    let mode = Mode {
        table: true,
        stress: !args.skip_stress,
    };
    run_mode(args, mode)
}

/// `cargo xtask stress`: the models of `reproduce-table1` (trained, or loaded from the cache),
/// then only the stress sweep: `stress.{md,csv,json}`, Figure 3 and `stress-manifest.json`.
pub fn run_stress(args: Args) -> Result<()> {
    if args.skip_stress {
        bail!("--skip-stress: `stress` runs nothing but the stress sweep; leave the flag out");
    }
    run_mode(
        args,
        Mode {
            table: false,
            stress: true,
        },
    )
}

/// What a run evaluates: the table's protocols, the stress sweep, or both.
#[derive(Clone, Copy, Debug)]
struct Mode {
    table: bool,
    stress: bool,
}

fn run_mode(args: Args, mode: Mode) -> Result<()> {
    let started = Instant::now();
    let methods = selected_methods(&args.methods)?;
    let columns = table_columns(&methods);
    let specs = load_systems(&args.systems)?;
    let root = args.out.join(args.profile.name());
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let paper = PaperTable::load(&workspace_root().join("data/paper-table1.json"))?;

    // Bars on a terminal; off one (a log file, CI), a line per stage started and done.
    let progress = Reporter::new(&args.report);
    let mut reproduction = Reproduction::new(&args, mode, root, methods, specs.len(), &progress)?;
    let jobs =
        (args.jobs.map(|n| n as usize)).unwrap_or_else(|| default_jobs(args.profile, args.backend));
    // One job at a time: a round per system, so that only its pool is held. More: one round,
    // every system's trainings on the workers together.
    let per_round = if jobs == 1 { 1 } else { specs.len().max(1) };
    let mut results = Results::default();
    for round in specs.chunks(per_round) {
        let (runs, models) = reproduction.round(round, jobs)?;
        for (run, models) in runs.iter().zip(models) {
            let (table, stress) = reproduction.evaluate_system(run, models, &paper)?;
            results.table.extend(table);
            results.stress.extend(stress);
            // The tables so far, after every system: an interrupted run keeps what it finished
            // (and the model cache every model it trained).
            results.write(&reproduction.root, &paper, &columns)?;
        }
    }
    reproduction.finish(started, &results, &paper, &columns)
}

/// The systems evaluated so far: their table results and stress sweeps.
#[derive(Default)]
struct Results {
    table: Vec<SystemResults>,
    stress: Vec<crate::stress::StressResults>,
}

impl Results {
    /// Writes the tables of what the run evaluates (`table1.*`, `stress.*`).
    fn write(&self, root: &Path, paper: &PaperTable, columns: &[&str]) -> Result<()> {
        if !self.table.is_empty() {
            write_tables(root, &self.table, paper, columns)?;
        }
        if !self.stress.is_empty() {
            crate::stress::write_tables(root, &self.stress, columns)?;
        }
        Ok(())
    }
}

/// The in-context methods' training configurations: the profile's, or those read from
/// `--icl-config` and `--lilad-config`, which stand for every system; `--seed` applies to both.
struct InContextConfigs {
    profile: Profile,
    seed: Option<u64>,
    /// `--lilad-from-scratch`: LILAD as Algorithm 1 alone.
    lilad_from_scratch: bool,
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
            lilad_from_scratch: args.lilad_from_scratch,
            icl_file,
            lilad_file,
        })
    }

    /// ICL's configuration on `spec` under training seed `seed` (0: the first).
    fn icl(&self, spec: &SystemSpec, seed: usize) -> TrainConfig {
        self.configured(self.icl_file.as_ref(), Method::Icl, spec, seed)
    }

    /// LILAD's configuration on `spec` under training seed `seed`; its pool and context sizes
    /// are every method's.
    fn lilad(&self, spec: &SystemSpec, seed: usize) -> TrainConfig {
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
            Some(config) => {
                let mut config = config.clone();
                if let Some(seed) = self.seed {
                    config.seed = seed;
                }
                config
            }
            None => in_context_config(
                self.profile,
                method,
                spec,
                self.seed,
                method == Method::Lilad && self.lilad_from_scratch,
            ),
        };
        config.seed += seed as u64;
        config
    }
}

/// What one system's stages share: the system, the in-context configurations, the training
/// pool and the test protocols.
struct SystemRun<'s> {
    spec: &'s SystemSpec,
    /// What of the system's definition training depends on, as JSON ([`training_json`]), part
    /// of every model's configuration hash.
    spec_json: String,
    /// ICL's and LILAD's configurations, one per training seed.
    icl_configs: Vec<TrainConfig>,
    lilad_configs: Vec<TrainConfig>,
    pool: TaskPool,
    /// The test protocol from initial states in the training box.
    protocol: TestProtocol,
    /// The same tasks and contexts from initial states out of the box.
    out_of_box: TestProtocol,
    /// The stress sweep over the test tasks, when the run evaluates it.
    stress: Option<StressSweep>,
}

/// One system's evaluations under both protocols, keyed by method (table column), one per
/// training seed.
#[derive(Default)]
struct Evaluations {
    in_box: SeedEvaluations,
    out_of_box: SeedEvaluations,
}

/// The state a run shares across its stages: where it writes, its progress display, and the
/// stages and models it has recorded for the manifest.
struct Reproduction<'r> {
    args: &'r Args,
    mode: Mode,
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
        mode: Mode,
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
            mode,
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
    ) -> Result<(Vec<SystemRun<'s>>, Vec<Vec<SystemModels>>)> {
        let runs = specs
            .iter()
            .map(|spec| self.pool_stage(spec))
            .collect::<Result<Vec<_>>>()?;
        let models = self.train_models(&runs, jobs)?;
        Ok((runs, models))
    }

    /// One system's evaluations (each method in the table's order, under every seed), its
    /// figures (of the first seed's models) and its results for the tables and for the stress
    /// sweep, those the run evaluates.
    fn evaluate_system(
        &mut self,
        run: &SystemRun,
        models: Vec<SystemModels>,
        paper: &PaperTable,
    ) -> Result<(Option<SystemResults>, Option<crate::stress::StressResults>)> {
        let (in_context, baselines): (Vec<_>, Vec<_>) = models
            .into_iter()
            .map(|m| (m.in_context, m.baselines))
            .unzip();
        let (evaluations, sweep) = self.evaluate_methods(run, &in_context, &baselines)?;
        let table = match self.mode.table {
            true => {
                self.figures(run, &in_context[0])?;
                Some(system_results(run, paper, &self.methods, evaluations)?)
            }
            false => None,
        };
        let stress = match &run.stress {
            Some(stress) => Some(crate::stress::results(
                &run.spec.name,
                run.spec.stress.horizon_factor,
                run.spec.converged_radius,
                stress,
                &sweep,
                &lilad_dataset::BootstrapConfig::default(),
            )?),
            None => None,
        };
        Ok((table, stress))
    }

    /// The pool stage: the system's configurations, its training pool (generated into
    /// `<out>/pools/`, or loaded from there) and its test protocols.
    fn pool_stage<'s>(&mut self, spec: &'s SystemSpec) -> Result<SystemRun<'s>> {
        let seeds = 0..self.args.seeds as usize;
        let icl_configs: Vec<TrainConfig> =
            seeds.clone().map(|k| self.configs.icl(spec, k)).collect();
        let lilad_configs: Vec<TrainConfig> = seeds.map(|k| self.configs.lilad(spec, k)).collect();
        // Every seed's pool and context are the first's: only the seed differs.
        let lilad_config = &lilad_configs[0];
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
        let test_spec = with_test_tasks(spec, self.args.test_tasks);
        let protocol = TestProtocol::with_context_pairs(&test_spec, lilad_config.model.context);
        let out_of_box = TestProtocol::out_of_box(&test_spec, lilad_config.model.context);
        let stress = self
            .mode
            .stress
            .then(|| StressSweep::new(&test_spec, lilad_config.model.context));
        let spec_json = training_json(spec)?;
        Ok(SystemRun {
            spec,
            spec_json,
            icl_configs,
            lilad_configs,
            pool,
            protocol,
            out_of_box,
            stress,
        })
    }

    /// Trains every selected model of every system of `runs` (a stage each), or loads it when
    /// finished in `<root>/models/<system>-<method>-<hash>/`, `jobs` at a time on the cores
    /// ([`Workers`]), the longest first ([`TrainingJob::start_order`]); records each in the
    /// manifest, in the systems' order.
    ///
    /// Each training gives the numbers it gives alone: none draws from a generator another
    /// touches, and none depends on how many threads it gets (docs/performance.md).
    fn train_models(&mut self, runs: &[SystemRun], jobs: usize) -> Result<Vec<Vec<SystemModels>>> {
        let splits: Vec<Vec<usize>> = runs
            .iter()
            .map(|run| {
                let (train, _) = run
                    .pool
                    .train_validation_split(run.lilad_configs[0].validation_tasks);
                train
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
        let (matrix, backend, progress) = (&self.matrix, self.args.backend, self.progress);
        let done = workers.run_after(&after, |i| {
            let job = &planned[i];
            let run = &runs[job.system];
            let stage = job.stage();
            matrix.start(&run.spec.name, &stage);
            let t = Instant::now();
            let trained = match &job.what {
                JobKind::InContext(config) => Trained::InContext(Box::new(train_in_context(
                    run.spec,
                    config,
                    &run.pool,
                    backend,
                    &job.dir,
                    job.start_from.as_deref(),
                    true,
                    progress,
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
        let seeds = self.args.seeds as usize;
        let mut models: Vec<Vec<SystemModels>> = runs
            .iter()
            .map(|_| (0..seeds).map(|_| SystemModels::default()).collect())
            .collect();
        for (job, done) in finished {
            let system = &runs[job.system].spec.name;
            self.record_stage(system, &job.stage(), done.seconds);
            self.models.push(ModelEntry {
                system: system.clone(),
                method: job.name.to_string(),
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
                    entry.in_context.insert(job.name, outcome.model);
                }
                Trained::Baseline { method, .. } => {
                    entry.baselines.insert(job.name, method);
                }
            }
        }
        Ok(models)
    }

    /// The models to train, system by system and seed by seed: ICL and LILAD, then MAML and
    /// CVaR on the system's training tasks (`splits`), those selected; with `--force` their
    /// cached directories are removed first. A baseline's hash covers the pool, split and
    /// context it shares with the in-context models ([`shared_with_baselines`]).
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
            for seed in 0..self.args.seeds as usize {
                self.plan_seed(run, system, seed, &splits[system], &mut planned)?;
            }
        }
        Ok(planned)
    }

    /// The models of one system under training seed `seed`, appended to `planned` (see
    /// [`plan_training`](Self::plan_training)).
    fn plan_seed<'a>(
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
        let lilad = &run.lilad_configs[seed];
        let icl = &run.icl_configs[seed];
        // A warm-started LILAD needs the ICL model of its seed, selected or not.
        let warm = self.methods.contains(&"lilad") && lilad.warm_start.is_some();
        let backend = self.args.backend.name();
        let icl_hash = config_hash(&[&icl.to_toml(), &run.spec_json, backend]);
        let icl_dir = self.model_dir(spec, "icl", &icl_hash);
        for (name, config) in [("icl", icl), ("lilad", lilad)] {
            let needed = self.methods.contains(&name) || (name == "icl" && warm);
            if !needed {
                continue;
            }
            let start_from = (name == "lilad" && warm).then(|| icl_dir.join(MODEL_DIR));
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
            let dir = self.model_dir(spec, name, &hash);
            forget_if_forced(&dir, self.args.force)?;
            planned.push(TrainingJob {
                planned: planned.len(),
                system,
                seed,
                name,
                start_from,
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
                split.len(),
            ) else {
                continue;
            };
            let baseline = baseline.with_seed_offset(seed as u64);
            let config = serde_json::to_value(&baseline)?;
            let hash = config_hash(&[
                &config.to_string(),
                &run.spec_json,
                self.args.backend.name(),
                &shared_with_baselines(&run.lilad_configs[0]),
            ]);
            let dir = self.model_dir(spec, name, &hash);
            forget_if_forced(&dir, self.args.force)?;
            let baseline_run = crate::baselines::BaselineRun {
                system: &spec.name,
                pool: &run.pool,
                train_tasks: split,
                dir: dir.clone(),
                backend: self.args.backend,
                progress: self.progress,
            };
            planned.push(TrainingJob {
                planned: planned.len(),
                system,
                seed,
                name,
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

    /// Every selected method in the table's order, under every training seed: the in-context
    /// models as trained (LILAD certified), the baselines trained (MAML, CVaR) or fitted per
    /// task (stable-linear, the same under every seed, so evaluated once); each evaluated on
    /// the table's protocols and the stress sweep (those the run evaluates), and LILAD's G
    /// uncertified beside LILAD, a diagnostic column.
    fn evaluate_methods(
        &mut self,
        run: &SystemRun,
        trained: &[BTreeMap<&'static str, TrainedModel>],
        baselines: &[BTreeMap<&'static str, Box<dyn DynamicsMethod + Send>>],
    ) -> Result<(Evaluations, SweepEvaluations)> {
        let mut evaluations = Evaluations::default();
        let mut sweep = SweepEvaluations::new();
        let stable_linear = crate::baselines::stable_linear();
        for name in self.methods.clone() {
            let seeds = if name == "stable-linear" {
                1
            } else {
                trained.len()
            };
            for seed in 0..seeds {
                let in_context;
                let method: &dyn DynamicsMethod = match name {
                    "icl" | "lilad" => {
                        in_context = InContextMethod::new(&trained[seed][name], name, self.certify);
                        &in_context
                    }
                    "maml" | "cvar" => baselines[seed][name].as_ref(),
                    "stable-linear" => stable_linear.as_ref(),
                    other => bail!("no such method `{other}`"),
                };
                // LILAD's G without the certificate, beside LILAD: what training did to G apart
                // from what gamma changes.
                let uncertified = (name == "lilad").then(|| {
                    InContextMethod::uncertified(&trained[seed][name], table::LILAD_UNCERTIFIED)
                });
                let diagnostic = uncertified.as_ref().map(|m| m as &dyn DynamicsMethod);
                for method in std::iter::once(method).chain(diagnostic) {
                    if self.mode.table {
                        self.evaluate_method(run, method, &mut evaluations)?;
                    }
                    if let Some(stress) = &run.stress {
                        self.stress_method(run, stress, method, &mut sweep)?;
                    }
                }
            }
            self.matrix.inc(1);
        }
        // Stable-linear's one evaluation stands for every seed's.
        let seeds = trained.len().max(1);
        for protocol in [&mut evaluations.in_box, &mut evaluations.out_of_box] {
            if let Some(once) = protocol.get_mut("stable-linear") {
                *once = vec![once[0].clone(); seeds];
            }
        }
        if let Some(once) = sweep.get_mut("stable-linear") {
            *once = vec![once[0].clone(); seeds];
        }
        Ok((evaluations, sweep))
    }

    /// The stage `stress <method>`: rolls the method out on every protocol of the sweep and
    /// appends the evaluations to its name's (one list per seed, in order).
    fn stress_method(
        &mut self,
        run: &SystemRun,
        stress: &StressSweep,
        method: &dyn DynamicsMethod,
        sweep: &mut SweepEvaluations,
    ) -> Result<()> {
        let spec = run.spec;
        let name = method.name().to_string();
        let seed = sweep.get(&name).map_or(0, Vec::len);
        let stage = match seed {
            0 => format!("stress {name}"),
            k => format!("stress {name} (seed {})", k + 1),
        };
        self.matrix.start(&spec.name, &stage);
        let t = Instant::now();
        let protocols: Vec<&TestProtocol> = stress.protocols.iter().collect();
        let evaluated = evaluate_protocols(method, &protocols, spec.converged_radius)
            .with_context(|| format!("the stress sweep of {name} on {}", spec.name))?;
        sweep.entry(name).or_default().push(evaluated);
        self.stage_done(&spec.name, &stage, t);
        Ok(())
    }

    /// The stage `evaluate <method>`: rolls the method out on the in-box and the out-of-box
    /// protocols and appends both evaluations to its name's (one per seed, in order).
    fn evaluate_method(
        &mut self,
        run: &SystemRun,
        method: &dyn DynamicsMethod,
        evaluations: &mut Evaluations,
    ) -> Result<()> {
        let spec = run.spec;
        let name = method.name().to_string();
        let seed = evaluations.in_box.get(&name).map_or(0, Vec::len);
        let stage = evaluate_stage(&name, seed);
        self.matrix.start(&spec.name, &stage);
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
        evaluations
            .in_box
            .entry(name.clone())
            .or_default()
            .push(in_box);
        evaluations
            .out_of_box
            .entry(name)
            .or_default()
            .push(out_of_box);
        self.stage_done(&spec.name, &stage, t);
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

    /// Ends the run: writes Figure 3 (with the stress sweep) and `<root>/manifest.json`
    /// (`stress-manifest.json` for the sweep alone: command, commit, machine, every model and
    /// stage, total time), prints the table (or the sweep) and where the run wrote.
    fn finish(
        self,
        started: Instant,
        results: &Results,
        paper: &PaperTable,
        columns: &[&str],
    ) -> Result<()> {
        if !results.stress.is_empty() {
            let paths = crate::stress::figure3(&self.root, &results.stress, columns)?;
            let paths: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
            self.progress
                .note(format!("figure 3: {}", paths.join(", ")));
        }
        self.matrix.finish_and_clear();
        let manifest = Manifest {
            command: std::env::args().collect(),
            commit: git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into()),
            worktree_clean: git(&["status", "--porcelain"]).map(|s| s.is_empty()),
            profile: self.args.profile.name().into(),
            backend: self.args.backend.name().into(),
            seed: self.args.seed,
            seeds: self.args.seeds,
            test_tasks: self.args.test_tasks,
            machine: machine(),
            models: self.models,
            stages: self.stages,
            total_seconds: started.elapsed().as_secs_f64(),
        };
        let name = if self.mode.table {
            "manifest.json"
        } else {
            "stress-manifest.json"
        };
        write_atomic(
            &self.root.join(name),
            serde_json::to_string_pretty(&manifest)?.as_bytes(),
        )?;
        if self.mode.table {
            print!("{}", table::markdown(&results.table, paper, columns));
        } else {
            print!("{}", crate::stress::markdown(&results.stress, columns));
        }
        eprintln!(
            "wrote {} in {:.1} min",
            self.root.display(),
            manifest.total_seconds / 60.0
        );
        Ok(())
    }
}

/// The system's results for the tables: both protocols' evaluations and their paired
/// comparisons, how many ground-truth rollouts converge, and the methods the paper did not run
/// on it.
fn system_results(
    run: &SystemRun,
    paper: &PaperTable,
    methods: &[&'static str],
    evaluations: Evaluations,
) -> Result<SystemResults> {
    let spec = run.spec;
    let paper_row = paper.systems.get(&table::paper_system_name(&spec.name));
    let beyond_paper = methods
        .iter()
        .filter(|m| paper_row.is_some() && paper.value(&spec.name, table::Metric::Mae, m).is_none())
        .map(|m| m.to_string())
        .collect();
    let columns = table_columns(methods);
    let bootstrap = lilad_dataset::BootstrapConfig::default();
    let compare = |evaluations: &SeedEvaluations| {
        table::comparisons(evaluations, &columns, &bootstrap)
            .with_context(|| format!("comparing the methods on {}", spec.name))
    };
    Ok(SystemResults {
        system: spec.name.clone(),
        dim: spec.dim(),
        converged_radius: spec.converged_radius,
        seeds: run.lilad_configs.len(),
        comparisons: compare(&evaluations.in_box)?,
        evaluations: evaluations.in_box,
        beyond_paper,
        truth_converged: run.protocol.ground_truth_converged(spec.converged_radius),
        out_of_box: table::OutOfBox {
            scale: spec.test.ood_scale,
            scaled: spec.test.ood_scaled.clone(),
            truth_converged: run.out_of_box.ground_truth_converged(spec.converged_radius),
            comparisons: compare(&evaluations.out_of_box)?,
            evaluations: evaluations.out_of_box,
        },
    })
}

/// What of the in-context configuration the baselines share, part of their hash: the pool,
/// the training split and the context size (the test-time context of every method).
fn shared_with_baselines(config: &TrainConfig) -> String {
    format!(
        "pool {} x {}, validation {}, context {}",
        config.pool_tasks, config.pairs_per_task, config.validation_tasks, config.model.context
    )
}

/// The stage `evaluate <method>`, with its seed after the first.
fn evaluate_stage(method: &str, seed: usize) -> String {
    match seed {
        0 => format!("evaluate {method}"),
        k => format!("evaluate {method} (seed {})", k + 1),
    }
}

/// `spec` with `tasks` test tasks instead of its `[test] tasks` (`--test-tasks`), or as it is.
fn with_test_tasks(spec: &SystemSpec, tasks: Option<u64>) -> SystemSpec {
    let mut spec = spec.clone();
    if let Some(tasks) = tasks {
        spec.test.tasks = tasks as usize;
    }
    spec
}

/// What of the system's definition a trained model depends on, as JSON: all of it but the
/// test protocol and the stress sweep, so that `--test-tasks`, another test draw or other
/// stress axes reuse the cached models.
fn training_json(spec: &SystemSpec) -> Result<String> {
    let mut value = serde_json::to_value(spec)?;
    if let Some(fields) = value.as_object_mut() {
        fields.remove("test");
        fields.remove("stress");
    }
    Ok(serde_json::to_string(&value)?)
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
