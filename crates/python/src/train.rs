//! Training (`lilad train`: ICL and LILAD, MAML and CVaR), evaluation (`lilad evaluate`) and the paper's
//! Table 1 (`lilad reproduce-table1`), each through the library calls the command makes, in
//! the same order, so that the same settings give the same run directories.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use lilad_certify::{CertifyConfig, GammaMode};
use lilad_dataset::TaskPool;
use lilad_experiments::evaluate::{EvaluateOptions, evaluate_loaded, evaluate_pool};
use lilad_experiments::training::{fit_to_pool, pool_for};
use lilad_experiments::user_runs::{HintWords, UserRun, train_baseline as train_baseline_run};
use lilad_experiments::{MethodId, Observer};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{Method, Profile, TrainConfig, TrainDefaults};
use pyo3::prelude::*;

use crate::errors::{OrRaise, to_py, value_error};
use crate::model::{Model, backend};
use crate::pool::Pool;
use crate::run::{PyObserver, interruptible};

/// What to train on: a system's generated pool, or a pool (with its file, if any).
enum Source<'a> {
    System(Box<SystemSpec>),
    Pool(&'a TaskPool, Option<PathBuf>),
}

/// Everything one training needs, checked.
struct Plan<'a> {
    source: Source<'a>,
    config: TrainConfig,
    profile: Profile,
    beta: (f64, Option<String>),
    backend: BackendKind,
    out: PathBuf,
    pools: PathBuf,
    resume: bool,
    dynamics_from: Option<PathBuf>,
}

/// `lilad train --method icl|lilad`: trains (or resumes, with `resume`) into `out` and
/// returns the model of `out/model`. `progress(kind, label, position, total, message)` gets
/// the events; Ctrl-C stops the run at its next step, leaving `out` to resume.
#[pyfunction]
#[pyo3(signature = (
    system=None, pool=None, *, method, out, profile="quick", seed=None, beta=None,
    config=None, resume=false, backend=None, pools=None, dynamics_from=None,
    from_scratch=false, progress=None
))]
#[allow(clippy::too_many_arguments)]
pub fn train(
    py: Python<'_>,
    system: Option<&str>,
    pool: Option<&Pool>,
    method: &str,
    out: PathBuf,
    profile: &str,
    seed: Option<u64>,
    beta: Option<f64>,
    config: Option<PathBuf>,
    resume: bool,
    backend: Option<&str>,
    pools: Option<PathBuf>,
    dynamics_from: Option<PathBuf>,
    from_scratch: bool,
    progress: Option<Py<PyAny>>,
) -> PyResult<Model> {
    let method = match method {
        "icl" => Method::Icl,
        "lilad" => Method::Lilad,
        "maml" | "cvar" => {
            return Err(value_error(format!(
                "method: `{method}` is a baseline: _lilad.train_baseline trains it (lilad.train \
                 sends it there)"
            )));
        }
        other => {
            return Err(value_error(format!(
                "method: unknown method `{other}`: expected icl, lilad, maml or cvar"
            )));
        }
    };
    let profile = self::profile(profile)?;
    let backend = self::backend(backend)?;
    if from_scratch && (config.is_some() || dynamics_from.is_some()) {
        return Err(value_error(
            "from_scratch: LILAD from scratch takes neither config nor dynamics_from",
        ));
    }
    if let Some(beta) = beta
        && !(beta.is_finite() && beta > 0.0 && beta < 1.0)
    {
        return Err(value_error(format!("beta must lie in (0, 1), got {beta}")));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let observer = PyObserver::new(progress, Arc::clone(&stop));
    let source = source(system, pool)?;
    let profile_config = |dim: usize, defaults: &TrainDefaults| {
        if from_scratch {
            TrainConfig::from_scratch(profile, method, dim, defaults)
        } else {
            TrainConfig::profile(profile, method, dim, defaults)
        }
    };
    let mut config = match (&config, &source) {
        (Some(path), _) => TrainConfig::from_toml_file(path).or_raise()?,
        (None, Source::System(spec)) => profile_config(spec.dim(), &spec.train),
        (None, Source::Pool(pool, _)) => fit_to_pool(
            profile_config(pool.dim(), &TrainDefaults::default()),
            pool,
            &observer,
        )
        .or_raise()?,
    };
    if config.method != method {
        return Err(value_error(format!(
            "method {} but the config trains {}; make them agree",
            method.name(),
            config.method.name()
        )));
    }
    if let Some(seed) = seed {
        config.seed = seed;
    }
    let beta = match (&source, beta) {
        (_, Some(beta)) => (beta, Some("beta".to_string())),
        (Source::System(spec), None) => (spec.beta, None),
        (Source::Pool(pool, path), None) => pool_beta(pool, path.as_deref(), method)?,
    };
    let plan = Plan {
        source,
        config,
        profile,
        beta,
        backend,
        out,
        pools: pools.unwrap_or_else(|| Path::new("results").join("pools")),
        resume,
        dynamics_from,
    };
    let result = interruptible(py, &stop, || plan.run(&observer, &stop));
    if let Some(err) = observer.take_error() {
        return Err(err);
    }
    let (model, dir) = result?.map_err(to_py)?;
    Ok(Model {
        model: Arc::new(model),
        path: Some(dir),
    })
}

/// `beta` for a pool trained without one, as `lilad train --pool` takes it: the pool's
/// suggestion (an error for LILAD where there is none; ICL never uses it).
fn pool_beta(
    pool: &TaskPool,
    path: Option<&Path>,
    method: Method,
) -> PyResult<(f64, Option<String>)> {
    let suggestion = lilad_dataset::suggest_beta(pool);
    let origin = match path {
        Some(path) => format!("`lilad beta --pool {}`", path.display()),
        None => "lilad.suggest_beta(pool)".to_string(),
    };
    match (suggestion.beta, method) {
        (Some(beta), _) => Ok((
            beta,
            Some(format!("suggested by {origin}: {}", suggestion.reason)),
        )),
        (None, Method::Lilad) => Err(value_error(format!(
            "no beta can be suggested for LILAD ({}); pass beta if you know one",
            suggestion.reason
        ))),
        (None, Method::Icl) => Ok((
            0.99,
            Some("unused by ICL; no beta could be suggested for this pool".into()),
        )),
    }
}

impl Plan<'_> {
    /// The pool, then [`UserRun::train`]: `lilad train`'s steps. Returns the model and its
    /// directory.
    fn run(
        &self,
        observer: &dyn Observer,
        stop: &Arc<AtomicBool>,
    ) -> anyhow::Result<(lilad_lyapunov::TrainedModel, PathBuf)> {
        let generated;
        let (pool, defaults, recorded) = match &self.source {
            Source::System(spec) => {
                generated = pool_for(spec, &self.config, &self.pools, observer)?;
                (&generated, spec.train.clone(), false)
            }
            Source::Pool(pool, _) => (*pool, TrainDefaults::default(), true),
        };
        let run = UserRun {
            config: &self.config,
            pool,
            profile: self.profile,
            defaults: &defaults,
            recorded,
            beta: self.beta.clone(),
            dynamics_from: self.dynamics_from.clone(),
            backend: self.backend,
            out: self.out.clone(),
            icl_out: self.out.join("icl"),
            resume: self.resume,
            stop: Some(Arc::clone(stop)),
        };
        let (outcome, dir) = run.train(observer).map_err(|err| err.explained(&HINTS))?;
        Ok((outcome.model, dir))
    }
}

/// A failed run's hint in `lilad.train`'s words.
const HINTS: HintWords = HintWords {
    dynamics_from: "dynamics_from",
    out: "out",
    resume: "resume=True",
};

/// `lilad train --method maml|cvar`: the baseline trained into `out` on the pool and split of
/// the profile's in-context runs; returns `out`. A finished model there is loaded, not
/// retrained.
#[pyfunction]
#[pyo3(signature = (
    system=None, pool=None, *, method, out, profile="quick", backend=None, pools=None,
    progress=None
))]
#[allow(clippy::too_many_arguments)]
pub fn train_baseline(
    py: Python<'_>,
    system: Option<&str>,
    pool: Option<&Pool>,
    method: &str,
    out: PathBuf,
    profile: &str,
    backend: Option<&str>,
    pools: Option<PathBuf>,
    progress: Option<Py<PyAny>>,
) -> PyResult<PathBuf> {
    let method = match method {
        "maml" => MethodId::Maml,
        "cvar" => MethodId::Cvar,
        other => {
            return Err(value_error(format!(
                "method: unknown baseline `{other}`: expected maml or cvar"
            )));
        }
    };
    let profile = self::profile(profile)?;
    let backend = self::backend(backend)?;
    let source = source(system, pool)?;
    let pools = pools.unwrap_or_else(|| Path::new("results").join("pools"));
    let stop = Arc::new(AtomicBool::new(false));
    let observer = PyObserver::new(progress, Arc::clone(&stop));
    let result = interruptible(py, &stop, || {
        let generated;
        let (pool, in_context) = match &source {
            Source::System(spec) => {
                let in_context =
                    TrainConfig::profile(profile, Method::Lilad, spec.dim(), &spec.train);
                generated = pool_for(spec, &in_context, &pools, &observer)?;
                (&generated, in_context)
            }
            Source::Pool(pool, _) => {
                let in_context = TrainConfig::profile(
                    profile,
                    Method::Lilad,
                    pool.dim(),
                    &TrainDefaults::default(),
                );
                (*pool, fit_to_pool(in_context, pool, &observer)?)
            }
        };
        train_baseline_run(method, profile, pool, &in_context, &out, backend, &observer)
    });
    if let Some(err) = observer.take_error() {
        return Err(err);
    }
    result?.or_raise()?;
    Ok(out)
}

/// A profile by name, as `--profile` takes it.
fn profile(name: &str) -> PyResult<Profile> {
    name.parse()
        .map_err(|err: String| value_error(format!("profile: {err}")))
}

/// What to train on, from `system` or `pool` (exactly one).
fn source<'a>(system: Option<&str>, pool: Option<&'a Pool>) -> PyResult<Source<'a>> {
    match (system, pool) {
        (Some(system), None) => Ok(Source::System(Box::new(
            SystemSpec::load(system).or_raise()?,
        ))),
        (None, Some(pool)) => Ok(Source::Pool(&pool.pool, pool.file())),
        _ => Err(value_error(
            "give what to train on: a system (a built-in name or a TOML path) or a pool",
        )),
    }
}

/// `lilad evaluate --pool FILE --model DIR...`: the evaluation as JSON (`evaluation.json`).
/// `pool` is a pool file, or a pool in memory (one never saved: the report names it
/// `<system> (in memory)`).
#[pyfunction]
#[pyo3(signature = (pool, models, stable_linear=false, context_pairs=None, gamma_mode="bisection", backend=None))]
pub fn evaluate_json(
    py: Python<'_>,
    pool: &Bound<'_, PyAny>,
    models: Vec<PathBuf>,
    stable_linear: bool,
    context_pairs: Option<usize>,
    gamma_mode: &str,
    backend: Option<&str>,
) -> PyResult<String> {
    if models.is_empty() && !stable_linear {
        return Err(value_error(
            "models: give at least one trained model directory (or stable_linear=True)",
        ));
    }
    let mode: GammaMode = gamma_mode
        .parse()
        .map_err(|err| value_error(format!("gamma_mode: {err}")))?;
    let bound = pool.cast::<Pool>().ok();
    let in_memory = bound.as_ref().map(|pool| &pool.get().pool);
    let path: PathBuf = match &in_memory {
        Some(_) => PathBuf::new(),
        None => pool.extract().map_err(|_| {
            pyo3::exceptions::PyTypeError::new_err("pool: expected a Pool or a pool file's path")
        })?,
    };
    let options = EvaluateOptions {
        pool: path,
        models,
        stable_linear,
        context_pairs,
        certify: CertifyConfig {
            mode,
            ..CertifyConfig::default()
        },
        backend: self::backend(backend)?,
    };
    let report = py
        .detach(|| match in_memory {
            Some(pool) => {
                let name = format!("{} (in memory)", pool.system());
                evaluate_loaded(pool, &name, &options, &lilad_experiments::Silent)
            }
            None => evaluate_pool(&options, &lilad_experiments::Silent),
        })
        .map_err(|err| {
            if err.to_string().contains("no held-out task") {
                err.context("pool: build it with held-out tasks (holdout=K)")
            } else {
                err
            }
        })
        .or_raise()?;
    serde_json::to_string(&report).or_raise()
}

/// `lilad reproduce-table1`: the whole matrix into `out/<profile>/`; returns that directory.
#[pyfunction]
#[pyo3(signature = (
    *, profile="quick", systems=None, methods=None, seed=None, seeds=1, out=None,
    force=false, skip_stress=false, backend=None, jobs=None, progress=None
))]
#[allow(clippy::too_many_arguments)]
pub fn reproduce_table1(
    py: Python<'_>,
    profile: &str,
    systems: Option<Vec<String>>,
    methods: Option<Vec<String>>,
    seed: Option<u64>,
    seeds: u64,
    out: Option<PathBuf>,
    force: bool,
    skip_stress: bool,
    backend: Option<&str>,
    jobs: Option<usize>,
    progress: Option<Py<PyAny>>,
) -> PyResult<PathBuf> {
    let profile = self::profile(profile)?;
    if seeds == 0 || jobs == Some(0) {
        return Err(value_error("seeds and jobs must be at least 1"));
    }
    let mut options = lilad_experiments::reproduce::Options::new(
        profile,
        out.unwrap_or_else(|| PathBuf::from("results")),
    );
    if let Some(systems) = systems {
        options.systems = systems;
    }
    if let Some(methods) = methods {
        options.methods = methods
            .iter()
            .map(|name| method_id(name))
            .collect::<PyResult<_>>()?;
    }
    options.backend = self::backend(backend)?;
    options.seed = seed;
    options.seeds = seeds;
    options.force = force;
    options.jobs = jobs;
    options.table = true;
    options.stress = !skip_stress;
    options.command = vec!["lilad.reproduce_table1".into()];
    options.provenance = std::env::current_dir()
        .map(|dir| lilad_experiments::manifest::Provenance::of_checkout(&dir))
        .unwrap_or_default();
    let stop = Arc::new(AtomicBool::new(false));
    let observer = PyObserver::new(progress, Arc::clone(&stop));
    let result = interruptible(py, &stop, || {
        lilad_experiments::reproduce::reproduce(&options, &observer)
    });
    if let Some(err) = observer.take_error() {
        return Err(err);
    }
    let outcome = result?.or_raise()?;
    Ok(outcome.root)
}

/// A method of the table by its command-line name.
fn method_id(name: &str) -> PyResult<MethodId> {
    MethodId::ALL
        .iter()
        .copied()
        .find(|m| m.name() == name)
        .ok_or_else(|| {
            value_error(format!(
                "methods: unknown method `{name}`: expected icl, icl-matched, maml, cvar, \
                 stable-linear or lilad"
            ))
        })
}
