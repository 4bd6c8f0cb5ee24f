//! The MAML, CVaR and stable-linear baselines as the table trains and evaluates them.
//!
//! MAML and CVaR train on the same pool and the same training split as ICL and LILAD, and are
//! cached like them: `<root>/models/<system>-<method>-<hash>/` holds the saved model, written
//! atomically. A cached model that fails to load is named in a warning with the reason and
//! trained again.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use lilad_baselines::{
    BaselineError, CvarConfig, CvarModel, MamlConfig, MamlModel, StableLinearConfig,
    StableLinearMethod, train_cvar, train_maml,
};
use lilad_dataset::{DynamicsMethod, TaskPool};
use lilad_tensor::BackendKind;
use lilad_trainer::{Profile, TrainConfig};

use crate::method::MethodId;
use crate::observer::Observer;

/// The configuration of MAML under a profile (batches of at most `train_tasks` tasks).
pub fn maml_config(profile: Profile, seed: Option<u64>, train_tasks: usize) -> MamlConfig {
    let base = MamlConfig::default();
    let steps = match profile {
        Profile::Smoke => 20,
        Profile::Quick => base.steps,
        Profile::Paper => 20_000,
    };
    MamlConfig {
        steps,
        tasks_per_batch: base.tasks_per_batch.min(train_tasks),
        seed: seed.unwrap_or(base.seed),
        ..base
    }
}

/// The configuration of CVaR under a profile (batches of at most `train_tasks` tasks).
pub fn cvar_config(profile: Profile, seed: Option<u64>, train_tasks: usize) -> CvarConfig {
    let base = CvarConfig::default();
    let steps = match profile {
        Profile::Smoke => 20,
        Profile::Quick => base.steps,
        Profile::Paper => 20_000,
    };
    CvarConfig {
        steps,
        tasks_per_batch: base.tasks_per_batch.min(train_tasks),
        seed: seed.unwrap_or(base.seed),
        ..base
    }
}

/// Where a trained baseline goes and what it trains on.
pub struct BaselineRun<'a> {
    /// The system's (or recorded pool's) name.
    pub system: &'a str,
    /// The training pool.
    pub pool: &'a TaskPool,
    /// Training tasks (the validation tasks of the in-context runs are left out).
    pub train_tasks: &'a [usize],
    /// Model directory (cached: a finished model is loaded, not retrained).
    pub dir: PathBuf,
    /// Backend.
    pub backend: BackendKind,
    /// Where the training reports its progress.
    pub progress: &'a dyn Observer,
}

/// Saves into a staging directory, then moves it into place ([`lilad_trainer::replace_dir`]).
fn save_atomically(dir: &Path, save: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let staged = dir.with_extension("tmp");
    let _ = std::fs::remove_dir_all(&staged);
    save(&staged)?;
    Ok(lilad_trainer::replace_dir(&staged, dir)?)
}

/// A trained baseline's configuration: MAML's or CVaR's.
///
/// Serialised as the inner configuration alone, the form its cache hash is taken of.
#[derive(Clone, Debug, serde::Serialize)]
#[serde(untagged)]
pub enum BaselineConfig {
    /// MAML.
    Maml(MamlConfig),
    /// CVaR.
    Cvar(CvarConfig),
}

impl BaselineConfig {
    /// The profile's configuration of the trained baseline `method` (MAML or CVaR; `None`
    /// for any other method), in batches of at most `train_tasks` tasks.
    pub fn of(
        method: MethodId,
        profile: Profile,
        seed: Option<u64>,
        train_tasks: usize,
    ) -> Option<Self> {
        match method {
            MethodId::Maml => Some(Self::Maml(maml_config(profile, seed, train_tasks))),
            MethodId::Cvar => Some(Self::Cvar(cvar_config(profile, seed, train_tasks))),
            _ => None,
        }
    }

    /// The profile's configuration of the trained baseline `method` for the split of the
    /// in-context configuration `in_context`. MAML's support and query sets shrink to fit a
    /// pool with fewer pairs per task than they take (a recorded pool of short trajectories;
    /// the built-in pools are far larger), and a note says so.
    pub fn for_split(
        method: MethodId,
        profile: Profile,
        in_context: &TrainConfig,
        observer: &dyn Observer,
    ) -> Option<Self> {
        let train_tasks = in_context.pool_tasks - in_context.validation_tasks;
        let mut config = Self::of(method, profile, None, train_tasks)?;
        let pairs = in_context.pairs_per_task;
        if let Self::Maml(maml) = &mut config
            && maml.support_pairs + maml.query_pairs > pairs
        {
            let support = maml.support_pairs.min((pairs / 3).max(1));
            let query = maml.query_pairs.min(pairs - support);
            observer.note(&format!(
                "note: MAML's {} support and {} query pairs exceed the pool's {pairs} pairs per \
                 task; using {support} and {query}",
                maml.support_pairs, maml.query_pairs
            ));
            (maml.support_pairs, maml.query_pairs) = (support, query);
        }
        Some(config)
    }

    /// The same configuration with its seed advanced by `offset` (0: unchanged), for the
    /// training seeds after the first (`reproduce-table1 --seeds`).
    pub fn with_seed_offset(mut self, offset: u64) -> Self {
        match &mut self {
            Self::Maml(config) => config.seed += offset,
            Self::Cvar(config) => config.seed += offset,
        }
        self
    }

    /// The work of the whole training, the expected cost the shards are balanced by: steps
    /// times pairs a step times the MLP's hidden weights (times the inner steps and the
    /// meta-step for MAML).
    pub fn training_work(&self) -> f64 {
        let weights = |mlp: &lilad_baselines::MlpConfig| -> usize {
            let products: usize = mlp.hidden.windows(2).map(|w| w[0] * w[1]).sum();
            products + mlp.hidden.iter().sum::<usize>()
        };
        match self {
            Self::Maml(c) => {
                let pairs = c.tasks_per_batch * (c.support_pairs + c.query_pairs);
                (c.steps * pairs * weights(&c.mlp) * (c.inner_steps + 2)) as f64
            }
            Self::Cvar(c) => {
                (c.steps * c.tasks_per_batch * c.pairs_per_task * weights(&c.mlp)) as f64
            }
        }
    }

    /// Trains the baseline, or loads it when `run.dir` holds a finished model that loads (one
    /// that does not is named, removed and trained again). Returns the model and whether it
    /// was loaded from the cache.
    pub fn train(&self, run: &BaselineRun<'_>) -> Result<(Box<dyn DynamicsMethod + Send>, bool)> {
        Ok(match self {
            Self::Maml(config) => {
                let (model, reused) = maml(run, config)?;
                (Box::new(model), reused)
            }
            Self::Cvar(config) => {
                let (model, reused) = cvar(run, config)?;
                (Box::new(model), reused)
            }
        })
    }
}

impl BaselineRun<'_> {
    /// `<system>-<method>`, the label of the bar and the lines.
    fn label(&self, method: MethodId) -> String {
        crate::training::label(self.system, method.name())
    }

    /// The model cached in `dir`, loaded with `load`: `None` when there is none, or when the
    /// one there fails to load, which is then named in a warning with the reason and removed so
    /// that it is trained again.
    fn cached<M>(
        &self,
        method: MethodId,
        load: impl FnOnce(&Path) -> Result<M, BaselineError>,
    ) -> Result<Option<M>> {
        if !self.dir.join(lilad_baselines::CONFIG_FILE).is_file() {
            return Ok(None);
        }
        match load(&self.dir) {
            Ok(model) => {
                self.progress.line(&format!(
                    "{}: finished model in {} reused",
                    self.label(method),
                    self.dir.display()
                ));
                Ok(Some(model))
            }
            Err(err) => {
                self.progress.warn(&format!(
                    "rejected the cached model {}: {err}; training it again",
                    self.dir.display()
                ));
                std::fs::remove_dir_all(&self.dir)
                    .with_context(|| format!("removing the rejected {}", self.dir.display()))?;
                Ok(None)
            }
        }
    }
}

/// Trains MAML (or loads it when `run.dir` holds a finished model); whether it was loaded.
fn maml(run: &BaselineRun<'_>, config: &MamlConfig) -> Result<(MamlModel, bool)> {
    if let Some(model) = run.cached(MethodId::Maml, |dir| {
        MamlModel::load(dir, &run.backend.device())
    })? {
        return Ok((model, true));
    }
    let device = run.backend.autodiff_device();
    let mut bar = run
        .progress
        .training(&run.label(MethodId::Maml), config.steps as u64);
    bar.start(0);
    let model = train_maml(run.pool, run.train_tasks, config, &device, |p| {
        let message = format!("support {:.4} query {:.4}", p.support_loss, p.query_loss);
        bar.update(p.step as u64, message, false);
    })
    .with_context(|| format!("training MAML on {}", run.system))?;
    drop(bar);
    save_atomically(&run.dir, |dir| Ok(model.save(dir)?))?;
    Ok((MamlModel::load(&run.dir, &run.backend.device())?, false))
}

/// Trains CVaR (or loads it when `run.dir` holds a finished model); whether it was loaded.
fn cvar(run: &BaselineRun<'_>, config: &CvarConfig) -> Result<(CvarModel, bool)> {
    if let Some(model) = run.cached(MethodId::Cvar, |dir| {
        CvarModel::load(dir, &run.backend.device())
    })? {
        return Ok((model, true));
    }
    let device = run.backend.autodiff_device();
    let mut bar = run
        .progress
        .training(&run.label(MethodId::Cvar), config.steps as u64);
    bar.start(0);
    let model = train_cvar(run.pool, run.train_tasks, config, &device, |p| {
        let message = format!(
            "objective {:.4} mean {:.4} tau {:.3}/{:.3}",
            p.objective, p.mean_loss, p.tau_sample, p.tau_task
        );
        bar.update(p.step as u64, message, false);
    })
    .with_context(|| format!("training CVaR on {}", run.system))?;
    drop(bar);
    save_atomically(&run.dir, |dir| Ok(model.save(dir)?))?;
    Ok((CvarModel::load(&run.dir, &run.backend.device())?, false))
}

/// The stable-linear baseline: nothing to train, fitted on each test-time context.
///
/// The table stops the solver at a relative duality gap of `1e-6` (the objective is within a
/// millionth of the constrained optimum) or 5000 iterations: with fewer context pairs than
/// dimensions (the PDE's 100) the least-squares problem is rank deficient and the default
/// `1e-10` takes minutes per fit. Each rollout's details say whether the gap was met.
pub fn stable_linear() -> Box<dyn DynamicsMethod> {
    Box::new(StableLinearMethod {
        config: StableLinearConfig {
            tolerance: 1e-6,
            max_iterations: 5000,
            ..StableLinearConfig::default()
        },
    })
}
