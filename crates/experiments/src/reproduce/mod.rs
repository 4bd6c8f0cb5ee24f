//! The whole experiment matrix: [`reproduce`] trains every method on every system, evaluates
//! them, and writes the tables, the figures and the manifest.
//!
//! Every system's pool, then every model trained (cached by configuration hash, resumable),
//! side by side on the cores ([`Workers`](crate::workers::Workers)); then for each system in
//! turn every method evaluated under every seed through
//! [`lilad_dataset::evaluate_protocols`] on the test protocol and its out-of-box twin, the
//! paired comparisons and the stress sweep, `table1.{md,csv,json}`, `stress.{md,csv,json}`
//! and the figures under `<out>/<profile>/`; at the end `manifest.json`.
//!
//! The matrix splits into shards ([`Shard`], [`train_shard`]): processes on one machine or
//! on several sharing the results directory each train their shard's models, then a run
//! without a shard loads them all and writes the tables, the same bytes as a single run's.
//! [`status`] says where every model stands.
//!
//! ```no_run
//! use lilad_experiments::{MethodId, Silent, reproduce::{Options, reproduce}};
//!
//! let options = Options {
//!     systems: vec!["sp".into()],
//!     methods: vec![MethodId::Icl, MethodId::Lilad],
//!     ..Options::new(lilad_trainer::Profile::Smoke, "results".into())
//! };
//! let outcome = reproduce(&options, &Silent)?;
//! println!("{}", outcome.table_markdown.unwrap_or_default());
//! # Ok::<(), anyhow::Error>(())
//! ```

mod evaluation;
mod plan;
mod shard;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use lilad_certify::{CertifyConfig, Precision};
use lilad_dataset::{StressSweep, TaskPool, TestProtocol};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{Profile, TrainConfig};

use crate::files::write_atomic;
use crate::manifest::{Manifest, ModelEntry, Provenance, Stage};
use crate::method::{Column, MethodId};
use crate::observer::{Observer, Stages};
use crate::stress::StressResults;
use crate::table::{self, PaperTable, SystemResults};

pub use plan::default_jobs;
pub use shard::{
    CellModel, ModelState, ModelStatus, Shard, ShardArg, assign, cells, shard_of_models,
};

/// What [`reproduce`] runs: the plain settings of `cargo xtask reproduce-table1` and `stress`.
#[derive(Clone, Debug)]
pub struct Options {
    /// The training profile.
    pub profile: Profile,
    /// The backend every model trains and runs on.
    pub backend: BackendKind,
    /// Systems: built-in names or system files.
    pub systems: Vec<String>,
    /// Methods; the tables keep the paper's order whatever the order here.
    pub methods: Vec<MethodId>,
    /// Seed of every training run (`None`: each profile's).
    pub seed: Option<u64>,
    /// Training seeds: the first is `seed`, the others the ones after it. At least 1.
    pub seeds: u64,
    /// Test tasks to draw instead of each system's `[test] tasks`.
    pub test_tasks: Option<u64>,
    /// Results root; the run writes into `<out>/<profile>/`, its pools into `<out>/pools/`.
    pub out: PathBuf,
    /// Retrain every model instead of reusing finished ones.
    pub force: bool,
    /// LILAD's configuration file, for every system, instead of the profile's.
    pub lilad_config: Option<PathBuf>,
    /// ICL's configuration file, for every system, instead of the profile's.
    pub icl_config: Option<PathBuf>,
    /// LILAD as the paper's Algorithm 1, from scratch, instead of from the ICL `G`.
    pub lilad_from_scratch: bool,
    /// How many models train at once (`None`: [`default_jobs`]).
    pub jobs: Option<usize>,
    /// The precision LILAD's certificates rest on ([`Precision::F64`]: `V` re-evaluated in
    /// `f64` at every state; the certificate table says where the verdicts differ).
    pub recheck: Precision,
    /// Evaluate the table's protocols (`table1.*`, Figures 1 and 2).
    pub table: bool,
    /// Run the stress sweep (`stress.*`, Figure 3).
    pub stress: bool,
    /// Train only this shard's cells of the plan ([`shard`](Shard)) into the shared results
    /// directory, and evaluate nothing: a run without it on the same directory then loads
    /// every model and writes the tables.
    pub shard: Option<Shard>,
    /// The command as given, recorded in the manifest.
    pub command: Vec<String>,
    /// The checkout the run comes from, recorded in the manifest.
    pub provenance: Provenance,
}

impl Options {
    /// Every built-in system and every method at `profile`, one seed, the table and the
    /// stress sweep, the profile's own settings, into `out`.
    pub fn new(profile: Profile, out: PathBuf) -> Self {
        Self {
            profile,
            backend: BackendKind::default(),
            systems: lilad_systems::BUILTIN_SYSTEMS
                .iter()
                .map(|s| s.to_string())
                .collect(),
            methods: MethodId::ALL.to_vec(),
            seed: None,
            seeds: 1,
            test_tasks: None,
            out,
            force: false,
            lilad_config: None,
            icl_config: None,
            lilad_from_scratch: false,
            jobs: None,
            recheck: Precision::F32,
            table: true,
            stress: true,
            shard: None,
            command: Vec::new(),
            provenance: Provenance::default(),
        }
    }

    /// `<out>/<profile>/`, where the run writes.
    pub fn root(&self) -> PathBuf {
        self.out.join(self.profile.name())
    }

    /// The checks a caller cannot leave to the type: at least one seed, test task, system and
    /// method, and something to evaluate.
    fn check(&self) -> Result<()> {
        anyhow::ensure!(self.seeds >= 1, "seeds: at least one training seed");
        anyhow::ensure!(
            self.test_tasks != Some(0),
            "test tasks: at least one test task"
        );
        anyhow::ensure!(
            !self.systems.is_empty(),
            "systems: name at least one system"
        );
        anyhow::ensure!(
            !self.methods.is_empty(),
            "methods: name at least one method"
        );
        anyhow::ensure!(
            self.table || self.stress,
            "nothing to evaluate: the table, the stress sweep or both"
        );
        Ok(())
    }
}

/// What a finished [`reproduce`] wrote.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// `<out>/<profile>/`.
    pub root: PathBuf,
    /// `table1.md` (with the table run).
    pub table_markdown: Option<String>,
    /// `stress.md` (with the stress sweep).
    pub stress_markdown: Option<String>,
    /// The run's wall time.
    pub seconds: f64,
}

/// Runs the experiment matrix of `options`, reporting to `observer`: the systems' pools,
/// their models trained side by side, then each system evaluated in turn, the tables written
/// after each (an interrupted run keeps what it finished); at the end Figure 3 and the
/// manifest.
///
/// With [`Options::shard`] it trains that shard's cells alone ([`train_shard`]).
pub fn reproduce(options: &Options, observer: &dyn Observer) -> Result<Outcome> {
    let started = Instant::now();
    options.check()?;
    let specs = load_specs(options)?;
    if let Some(shard) = options.shard {
        return train_shard(options, shard, &specs, observer, started);
    }
    let columns = Column::of_methods(&options.methods);
    let root = options.root();
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let paper = PaperTable::builtin();
    let mut reproduction = Reproduction::new(options, root, specs.len(), observer)?;
    let jobs = jobs(options);
    let mut results = Results::default();
    for round in specs.chunks(per_round(jobs, specs.len())) {
        let (runs, models) = reproduction.round(round, jobs, None)?;
        for (run, models) in runs.iter().zip(models) {
            let (table, stress) = reproduction.evaluate_system(run, models, &paper)?;
            results.table.extend(table);
            results.stress.extend(stress);
            results.write(&reproduction.root, &paper, &columns)?;
        }
    }
    reproduction.finish(started, &results, &paper, &columns)
}

/// The systems of `options`, loaded.
fn load_specs(options: &Options) -> Result<Vec<SystemSpec>> {
    options
        .systems
        .iter()
        .map(|s| SystemSpec::load(s).with_context(|| format!("system `{s}`")))
        .collect()
}

/// How many models train at once.
fn jobs(options: &Options) -> usize {
    options
        .jobs
        .unwrap_or_else(|| default_jobs(options.profile, options.backend))
}

/// How many of `systems` systems a round holds: with one job at a time a round per system, so
/// that only its pool is held; with more one round, every system's trainings on the workers
/// together.
fn per_round(jobs: usize, systems: usize) -> usize {
    if jobs == 1 { 1 } else { systems.max(1) }
}

/// Trains the cells [`assign`] gives `shard` (every seed's, each cell's dependencies with it)
/// into the shared results directory, and writes no table and no manifest. Only the systems
/// with a cell in the shard have their pools generated or loaded.
pub fn train_shard(
    options: &Options,
    shard: Shard,
    specs: &[SystemSpec],
    observer: &dyn Observer,
    started: Instant,
) -> Result<Outcome> {
    let root = options.root();
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let mut reproduction = Reproduction::new(options, root, specs.len(), observer)?;
    let statuses = reproduction.statuses(specs, shard.count)?.models;
    // A cached model is skipped (unless forced): a resubmitted array trains what is missing.
    let mine: Vec<&ModelStatus> = statuses
        .iter()
        .filter(|s| s.shard == shard.index && (options.force || s.state != ModelState::Cached))
        .collect();
    let cost: f64 = mine.iter().map(|s| s.model.cost).sum();
    let total: f64 = statuses.iter().map(|s| s.model.cost).sum();
    observer.note(&format!(
        "shard {shard}: {} of the plan's {} models, {:.0}% of its expected cost",
        mine.len(),
        statuses.len(),
        100.0 * cost / total.max(f64::MIN_POSITIVE)
    ));
    let only: BTreeSet<PathBuf> = mine.iter().map(|s| s.model.dir.clone()).collect();
    let systems: Vec<SystemSpec> = specs
        .iter()
        .filter(|spec| mine.iter().any(|s| s.model.system == spec.name))
        .cloned()
        .collect();
    let jobs = jobs(options);
    for round in systems.chunks(per_round(jobs, systems.len())) {
        reproduction.round(round, jobs, Some(&only))?;
    }
    reproduction.matrix.finish();
    Ok(Outcome {
        root: reproduction.root,
        table_markdown: None,
        stress_markdown: None,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The plan of a run as the shards see it ([`status`]).
#[derive(Clone, Debug)]
pub struct PlanStatus {
    /// Every model, in the plan's order (system by system, seed by seed, the methods in
    /// order), with where it stands and its shard.
    pub models: Vec<ModelStatus>,
    /// How many cells the models make: the most shards that each get one.
    pub cells: usize,
}

/// Every model of the plan of `options` with where it stands in the cache and the shard of
/// `shards` that trains it: what `--status` lists. Reads the cache and its locks; generates
/// no pool and trains nothing.
pub fn status(options: &Options, shards: usize) -> Result<PlanStatus> {
    options.check()?;
    let specs = load_specs(options)?;
    let silent = crate::observer::Silent;
    let reproduction = Reproduction::new(options, options.root(), specs.len(), &silent)?;
    reproduction.statuses(&specs, shards.max(1))
}

/// The systems evaluated so far: their table results and stress sweeps.
#[derive(Default)]
struct Results {
    table: Vec<SystemResults>,
    stress: Vec<StressResults>,
}

impl Results {
    /// Writes the tables of what the run evaluates (`table1.*`, `stress.*`).
    fn write(&self, root: &Path, paper: &PaperTable, columns: &[Column]) -> Result<()> {
        if !self.table.is_empty() {
            table::write_tables(root, &self.table, paper, columns)?;
        }
        if !self.stress.is_empty() {
            crate::stress::write_tables(root, &self.stress, columns)?;
        }
        Ok(())
    }
}

impl SystemRun<'_> {
    /// What of the system the plan of its models needs.
    fn configs(&self) -> plan::SystemConfigs<'_> {
        plan::SystemConfigs {
            spec: self.spec,
            spec_json: &self.spec_json,
            seeds: &self.in_context,
        }
    }
}

/// What one system's stages share: the system, the in-context configurations (one per
/// seed), the training pool and the test protocols.
struct SystemRun<'s> {
    spec: &'s SystemSpec,
    /// What of the system's definition training depends on, as JSON
    /// ([`plan::training_json`]), part of every model's configuration hash.
    spec_json: String,
    /// The in-context methods' configurations, one per training seed.
    in_context: plan::InContextSeeds,
    pool: TaskPool,
    /// The test protocol from initial states in the training box.
    protocol: TestProtocol,
    /// The same tasks and contexts from initial states out of the box.
    out_of_box: TestProtocol,
    /// The stress sweep over the test tasks, when the run evaluates it.
    stress: Option<StressSweep>,
}

/// The state a run shares across its stages: where it writes, its progress, and the stages
/// and models it has recorded for the manifest.
struct Reproduction<'r> {
    options: &'r Options,
    /// `<out>/<profile>/`: tables, manifest, figures and `models/`, the model cache.
    root: PathBuf,
    /// `<out>/pools/`: the pool cache.
    pools: PathBuf,
    /// The selected methods, in the table's order.
    methods: Vec<MethodId>,
    configs: plan::InContextConfigs,
    certify: CertifyConfig,
    observer: &'r dyn Observer,
    /// The overall progress: a unit per method evaluated on a system.
    matrix: Box<dyn Stages + 'r>,
    stages: Vec<Stage>,
    models: Vec<ModelEntry>,
}

impl<'r> Reproduction<'r> {
    /// Starts the overall progress of `systems` x methods and reads the configuration files.
    fn new(
        options: &'r Options,
        root: PathBuf,
        systems: usize,
        observer: &'r dyn Observer,
    ) -> Result<Self> {
        let methods: Vec<MethodId> = MethodId::ALL
            .into_iter()
            .filter(|m| options.methods.contains(m))
            .collect();
        let label = if options.table { "table 1" } else { "stress" };
        let matrix = observer.stages(label, (systems * methods.len()) as u64, "methods evaluated");
        let configs = plan::InContextConfigs::from_options(options)?;
        Ok(Self {
            options,
            root,
            pools: options.out.join("pools"),
            methods,
            configs,
            certify: CertifyConfig {
                recheck: options.recheck,
                ..CertifyConfig::default()
            },
            observer,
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

    /// A round of systems: their pools (in order), then every selected model of every one
    /// trained (or loaded), `jobs` at a time. Returns the systems and their models, in order.
    fn round<'s>(
        &mut self,
        specs: &'s [SystemSpec],
        jobs: usize,
        only: Option<&BTreeSet<PathBuf>>,
    ) -> Result<(Vec<SystemRun<'s>>, Vec<Vec<plan::SystemModels>>)> {
        let runs = specs
            .iter()
            .map(|spec| self.pool_stage(spec))
            .collect::<Result<Vec<_>>>()?;
        let models = self.train_models(&runs, jobs, only)?;
        Ok((runs, models))
    }

    /// The in-context configurations of `spec`, one per training seed: ICL's, then LILAD's.
    fn in_context_configs(&self, spec: &SystemSpec) -> plan::InContextSeeds {
        let seeds = 0..self.options.seeds as usize;
        let icl = seeds.clone().map(|k| self.configs.icl(spec, k)).collect();
        let lilad: Vec<TrainConfig> = seeds.map(|k| self.configs.lilad(spec, k)).collect();
        let matched = lilad.iter().map(TrainConfig::matched_icl).collect();
        plan::InContextSeeds {
            icl,
            lilad,
            matched,
        }
    }

    /// Every model of the plan of `specs` (no pool needed), where it stands in the cache,
    /// and the shard of `shards` that trains it ([`shard::cells`], [`assign`]).
    fn statuses(&self, specs: &[SystemSpec], shards: usize) -> Result<PlanStatus> {
        let owned = specs
            .iter()
            .map(|spec| {
                Ok((
                    spec,
                    plan::training_json(spec)?,
                    self.in_context_configs(spec),
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let configs: Vec<plan::SystemConfigs> = owned
            .iter()
            .map(|(spec, json, seeds)| plan::SystemConfigs {
                spec,
                spec_json: json,
                seeds,
            })
            .collect();
        let models = self.plan_models(&configs)?;
        let costs: Vec<f64> = models
            .iter()
            .map(|m| m.cost(specs[m.system].dim()))
            .collect();
        let after = plan::dependencies(&models.iter().collect::<Vec<_>>());
        let cell_count = cells(&after).len();
        let shards = shard_of_models(&costs, &after, shards);
        let mut statuses = Vec::with_capacity(models.len());
        for ((model, cost), shard) in models.iter().zip(costs).zip(shards) {
            statuses.push(ModelStatus {
                model: CellModel {
                    system: specs[model.system].name.clone(),
                    seed: model.seed + 1,
                    method: model.method,
                    dir: model.dir.clone(),
                    cost,
                    selected: model.selected,
                },
                state: plan::model_state(model)?,
                shard,
            });
        }
        Ok(PlanStatus {
            models: statuses,
            cells: cell_count,
        })
    }

    /// The pool stage: the system's configurations, its training pool (generated into
    /// `<out>/pools/`, or loaded from there) and its test protocols.
    fn pool_stage<'s>(&mut self, spec: &'s SystemSpec) -> Result<SystemRun<'s>> {
        let in_context = self.in_context_configs(spec);
        // Every seed's pool and context are the first's: only the seed differs.
        let lilad_config = &in_context.lilad[0];
        self.matrix.start(&spec.name, "pool");
        let t = Instant::now();
        let pool = crate::training::pool_of_size(
            spec,
            lilad_config.pool_tasks,
            lilad_config.pairs_per_task,
            &self.pools,
            self.observer,
        )?;
        self.stage_done(&spec.name, "pool", t);
        // One test-time context size for every method: the in-context models' context.
        let test_spec = with_test_tasks(spec, self.options.test_tasks);
        let context = lilad_config.model.context;
        let protocol = TestProtocol::with_context_pairs(&test_spec, context);
        let out_of_box = TestProtocol::out_of_box(&test_spec, context);
        let stress = self
            .options
            .stress
            .then(|| StressSweep::new(&test_spec, context));
        Ok(SystemRun {
            spec,
            spec_json: plan::training_json(spec)?,
            in_context,
            pool,
            protocol,
            out_of_box,
            stress,
        })
    }

    /// Ends the run: writes Figure 3 (with the stress sweep) and `<root>/manifest.json`
    /// (`stress-manifest.json` for the sweep alone: command, commit, machine, every model and
    /// stage, total time).
    fn finish(
        self,
        started: Instant,
        results: &Results,
        paper: &PaperTable,
        columns: &[Column],
    ) -> Result<Outcome> {
        #[cfg(feature = "figures")]
        if !results.stress.is_empty() {
            let paths = crate::stress::figure3(&self.root, &results.stress, columns)?;
            let paths: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
            self.observer
                .note(&format!("figure 3: {}", paths.join(", ")));
        }
        self.matrix.finish();
        let options = self.options;
        let seconds = started.elapsed().as_secs_f64();
        let manifest = Manifest {
            command: options.command.clone(),
            commit: options.provenance.commit.clone(),
            worktree_clean: options.provenance.worktree_clean,
            version: env!("CARGO_PKG_VERSION").to_string(),
            profile: options.profile.name().into(),
            backend: options.backend.name().into(),
            seed: options.seed,
            seeds: options.seeds,
            test_tasks: options.test_tasks,
            machine: crate::manifest::Machine::this(),
            models: self.models,
            stages: self.stages,
            total_seconds: seconds,
        };
        let name = if options.table {
            "manifest.json"
        } else {
            "stress-manifest.json"
        };
        write_atomic(
            &self.root.join(name),
            serde_json::to_string_pretty(&manifest)?.as_bytes(),
        )?;
        Ok(Outcome {
            root: self.root,
            table_markdown: options
                .table
                .then(|| table::markdown(&results.table, paper, columns)),
            stress_markdown: (!results.stress.is_empty())
                .then(|| crate::stress::markdown(&results.stress, columns)),
            seconds,
        })
    }
}

/// `spec` with `tasks` test tasks instead of its `[test] tasks`, or as it is.
fn with_test_tasks(spec: &SystemSpec, tasks: Option<u64>) -> SystemSpec {
    let mut spec = spec.clone();
    if let Some(tasks) = tasks {
        spec.test.tasks = tasks as usize;
    }
    spec
}
