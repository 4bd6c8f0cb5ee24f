//! `cargo xtask reproduce-table1`: the whole experiment matrix, the table, the figures and the
//! manifest.
//!
//! For each system: the pool, every method trained (cached by configuration hash, resumable),
//! the test protocol with one test-time context size for all methods, every method evaluated
//! through [`lilad_dataset::evaluate`], then `table1.{md,csv,json}`, `manifest.json` and the
//! figures under `<out>/<profile>/`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use lilad_certify::{CertifyConfig, InContextMethod};
use lilad_dataset::{DynamicsMethod, Evaluation, TestProtocol, evaluate};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{Method, Profile, TrainConfig, TrainedModel, write_atomic};
use serde::Serialize;

use crate::report::{ReportArgs, Reporter};
use crate::table::{self, METHODS, PaperTable, SystemResults};
use crate::train::{pool_of_size, train_in_context};
use crate::util::{load_system, workspace_root};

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
fn training_seconds(dir: &Path, reused: bool, since: Instant) -> Result<Option<f64>> {
    let file = dir.join(TRAINING_SECONDS_FILE);
    if reused {
        return Ok(std::fs::read_to_string(&file)
            .ok()
            .and_then(|s| s.trim().parse().ok()));
    }
    let seconds = since.elapsed().as_secs_f64();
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
    let cpu = cpuinfo
        .lines()
        .find_map(|l| {
            l.strip_prefix("model name")
                .map(|r| r.trim_start_matches([' ', '\t', ':']).to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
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

pub fn run(args: Args) -> Result<()> {
    let started = Instant::now();
    for m in &args.methods {
        if !METHODS.contains(&m.as_str()) {
            bail!(
                "--methods: unknown method `{m}`; choose from {}",
                METHODS.join(",")
            );
        }
    }
    let methods: Vec<&str> = METHODS
        .iter()
        .copied()
        .filter(|m| args.methods.iter().any(|a| a == m))
        .collect();
    // The table's columns: the methods, and LILAD's uncertified G beside LILAD.
    let mut columns = methods.clone();
    if methods.contains(&"lilad") {
        columns.push(table::LILAD_UNCERTIFIED);
    }
    let specs: Vec<SystemSpec> = args
        .systems
        .iter()
        .map(|s| load_system(s).with_context(|| format!("--systems: `{s}`")))
        .collect::<Result<_>>()?;
    let root = args.out.join(args.profile.name());
    let pools = args.out.join("pools");
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let paper = PaperTable::load(&workspace_root().join("data/paper-table1.json"))?;

    // Bars on a terminal; off one (a log file, CI), a line per stage started and done.
    let progress = Reporter::new(&args.report);
    let matrix = progress.stages(
        "table 1",
        (specs.len() * methods.len()) as u64,
        "methods evaluated",
    );
    let mut stages = Vec::new();
    let mut models = Vec::new();
    let mut results = Vec::new();
    let certify = CertifyConfig::default();

    let lilad_file = (args.lilad_config.as_deref())
        .map(|path| method_config_file(path, Method::Lilad, "--lilad-config"))
        .transpose()?;
    let icl_file = (args.icl_config.as_deref())
        .map(|path| method_config_file(path, Method::Icl, "--icl-config"))
        .transpose()?;
    // A configuration file stands for every system; --seed still applies.
    let configured = |file: &Option<TrainConfig>, method: Method, spec: &SystemSpec| match file {
        Some(config) => {
            let mut config = config.clone();
            if let Some(seed) = args.seed {
                config.seed = seed;
            }
            config
        }
        None => in_context_config(args.profile, method, spec, args.seed),
    };
    for spec in &specs {
        let icl_config = configured(&icl_file, Method::Icl, spec);
        let lilad_config = configured(&lilad_file, Method::Lilad, spec);
        let mut stage = |name: &str, since: Instant| {
            let seconds = since.elapsed().as_secs_f64();
            matrix.done(&spec.name, name, seconds);
            stages.push(Stage {
                system: spec.name.clone(),
                stage: name.to_string(),
                seconds,
            })
        };
        matrix.start(&spec.name, "pool");
        let t = Instant::now();
        let pool = pool_of_size(
            spec,
            lilad_config.pool_tasks,
            lilad_config.pairs_per_task,
            &pools,
            &progress,
        )?;
        stage("pool", t);
        // One test-time context size for every method: the in-context models' context.
        let protocol = TestProtocol::with_context_pairs(spec, lilad_config.model.context);
        let out_of_box = TestProtocol::out_of_box(spec, lilad_config.model.context);
        let spec_json = serde_json::to_string(spec)?;

        let mut trained: BTreeMap<&str, TrainedModel> = BTreeMap::new();
        for (name, config) in [("icl", &icl_config), ("lilad", &lilad_config)] {
            if !methods.contains(&name) {
                continue;
            }
            matrix.start(&spec.name, &format!("train {name}"));
            let toml = config.to_toml();
            let hash = config_hash(&[&toml, &spec_json, args.backend.name()]);
            let dir = root
                .join("models")
                .join(format!("{}-{name}-{hash}", spec.name));
            forget_if_forced(&dir, args.force)?;
            let t = Instant::now();
            let outcome =
                train_in_context(spec, config, &pool, args.backend, &dir, true, &progress)?;
            stage(&format!("train {name}"), t);
            let reused = outcome.already_done;
            let training_seconds = training_seconds(&dir, reused, t)?;
            models.push(ModelEntry {
                system: spec.name.clone(),
                method: name.to_string(),
                dir: dir.clone(),
                config_hash: hash,
                config: serde_json::to_value(config)?,
                reused,
                training_seconds,
            });
            trained.insert(name, outcome.model);
        }

        let (train_tasks, _) = pool.train_validation_split(lilad_config.validation_tasks);
        let mut evaluations: BTreeMap<String, Evaluation> = BTreeMap::new();
        let mut out_of_box_evaluations: BTreeMap<String, Evaluation> = BTreeMap::new();
        for &name in &methods {
            let t = Instant::now();
            let method: Box<dyn DynamicsMethod + '_> = match name {
                "icl" | "lilad" => Box::new(InContextMethod::new(&trained[name], name, certify)),
                "stable-linear" => crate::baselines::stable_linear(),
                "maml" | "cvar" => {
                    matrix.start(&spec.name, &format!("train {name}"));
                    let baseline = crate::baselines::BaselineConfig::of(
                        name,
                        args.profile,
                        args.seed,
                        train_tasks.len(),
                    )
                    .expect("maml and cvar are trained baselines");
                    let config = serde_json::to_value(&baseline)?;
                    let hash = config_hash(&[
                        &config.to_string(),
                        &spec_json,
                        args.backend.name(),
                        &lilad_config.to_toml(),
                    ]);
                    let dir = root
                        .join("models")
                        .join(format!("{}-{name}-{hash}", spec.name));
                    forget_if_forced(&dir, args.force)?;
                    let run = crate::baselines::BaselineRun {
                        spec,
                        pool: &pool,
                        train_tasks: &train_tasks,
                        dir: dir.clone(),
                        backend: args.backend,
                        progress: &progress,
                    };
                    let reused = run.is_finished();
                    let method = baseline.train(&run)?;
                    stage(&format!("train {name}"), t);
                    let training_seconds = training_seconds(&dir, reused, t)?;
                    models.push(ModelEntry {
                        system: spec.name.clone(),
                        method: name.to_string(),
                        dir,
                        config_hash: hash,
                        config,
                        reused,
                        training_seconds,
                    });
                    method
                }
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
                let name = method.name().to_string();
                matrix.start(&spec.name, &format!("evaluate {name}"));
                let t = Instant::now();
                for (protocol, into) in [
                    (&protocol, &mut evaluations),
                    (&out_of_box, &mut out_of_box_evaluations),
                ] {
                    let evaluation = evaluate(method.as_ref(), protocol, spec.converged_radius)
                        .with_context(|| format!("evaluating {name} on {}", spec.name))?;
                    into.insert(name.clone(), evaluation);
                }
                stage(&format!("evaluate {name}"), t);
            }
            matrix.inc(1);
        }
        let paper_row = paper.systems.get(&table::paper_system_name(&spec.name));
        let beyond_paper = methods
            .iter()
            .filter(|m| {
                paper_row.is_some() && paper.value(&spec.name, table::Metric::Mae, m).is_none()
            })
            .map(|m| m.to_string())
            .collect();
        let system_results = SystemResults {
            system: spec.name.clone(),
            dim: spec.dim(),
            converged_radius: spec.converged_radius,
            evaluations,
            beyond_paper,
            truth_converged: protocol.ground_truth_converged(spec.converged_radius),
            out_of_box: table::OutOfBox {
                scale: spec.test.ood_scale,
                scaled: spec.test.ood_scaled.clone(),
                truth_converged: out_of_box.ground_truth_converged(spec.converged_radius),
                evaluations: out_of_box_evaluations,
            },
        };
        matrix.start(&spec.name, "figures");
        let t = Instant::now();
        crate::figures_of_run::draw(spec, &protocol, &trained, &root, &progress)?;
        stage("figures", t);
        results.push(system_results);
        // The table so far, after every system: an interrupted run keeps what it finished.
        write_tables(&root, &results, &paper, &columns)?;
    }
    matrix.finish_and_clear();

    let manifest = Manifest {
        command: std::env::args().collect(),
        commit: git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into()),
        worktree_clean: git(&["status", "--porcelain"]).map(|s| s.is_empty()),
        profile: args.profile.name().into(),
        backend: args.backend.name().into(),
        seed: args.seed,
        machine: machine(),
        models,
        stages,
        total_seconds: started.elapsed().as_secs_f64(),
    };
    write_atomic(
        &root.join("manifest.json"),
        serde_json::to_string_pretty(&manifest)?.as_bytes(),
    )?;
    print!("{}", table::markdown(&results, &paper, &columns));
    eprintln!(
        "wrote {} in {:.1} min",
        root.display(),
        manifest.total_seconds / 60.0
    );
    Ok(())
}

/// With `--force`, removes a cached model so it is trained again.
fn forget_if_forced(dir: &Path, force: bool) -> Result<()> {
    if force && dir.exists() {
        std::fs::remove_dir_all(dir)
            .with_context(|| format!("removing {} (--force)", dir.display()))?;
    }
    Ok(())
}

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
