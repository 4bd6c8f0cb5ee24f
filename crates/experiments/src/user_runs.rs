//! Trainings into a user's own run directory: `lilad train` and Python's `lilad.train`.
//!
//! Unlike the cache entries of `reproduce-table1` ([`crate::training::train_in_context`]),
//! whatever a user's directory holds is theirs: an unreadable model or checkpoint there is an
//! error, never a reason to start over. Both front ends run the same steps in the same order,
//! so the same settings give the same directories:
//!
//! 1. a warm-started LILAD given no trained `G` first trains the profile's ICL of the same
//!    seed into [`UserRun::icl_out`] (or finds it finished there);
//! 2. the run itself trains (or resumes, or finds finished) into [`UserRun::out`].
//!
//! MAML and CVaR train with [`train_baseline`], on the split of the profile's in-context runs.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::Result;
use lilad_dataset::TaskPool;
use lilad_tensor::BackendKind;
use lilad_trainer::{Profile, RunOutcome, TrainConfig, TrainDefaults, TrainError};

use crate::MethodId;
use crate::baselines::{BaselineConfig, BaselineRun};
use crate::observer::Observer;
use crate::training::{RunStart, icl_to_start_from, label, train_run_stoppable};

/// One ICL or LILAD training into a user's run directory.
pub struct UserRun<'a> {
    /// The configuration (the profile's, fitted to a recorded pool, or the user's file).
    pub config: &'a TrainConfig,
    /// The training pool.
    pub pool: &'a TaskPool,
    /// The profile whose ICL a warm-started LILAD starts from.
    pub profile: Profile,
    /// The system's training defaults (the defaults for a recorded pool).
    pub defaults: &'a TrainDefaults,
    /// Whether the pool is a user's: the warm start's ICL is then fitted to it as well.
    pub recorded: bool,
    /// The decrease rate `V` is trained for, and where it came from when not the system's.
    pub beta: (f64, Option<String>),
    /// A trained model directory whose `G` a warm start begins from; without one, a warm
    /// start trains its ICL first.
    pub dynamics_from: Option<PathBuf>,
    /// Backend.
    pub backend: BackendKind,
    /// The run directory.
    pub out: PathBuf,
    /// Where the ICL of a warm start without `dynamics_from` trains.
    pub icl_out: PathBuf,
    /// Continue the run in `out` from its latest checkpoint.
    pub resume: bool,
    /// Set to stop the training at its next step, leaving its directory to resume.
    pub stop: Option<Arc<AtomicBool>>,
}

/// Why a user's training failed, by stage, so that a front end can say what to do in its own
/// words (its flags or arguments).
#[derive(Debug, thiserror::Error)]
pub enum UserRunError {
    /// The warm start's ICL cannot be the profile's: the configuration's sizes or split
    /// differ from it (a user's file). That ICL has to be trained separately then.
    #[error(transparent)]
    WarmStart(anyhow::Error),
    /// The ICL a warm start trains first failed.
    #[error("training icl on {system} in {}", dir.display())]
    Icl {
        /// The pool's system.
        system: String,
        /// The ICL's run directory.
        dir: PathBuf,
        /// The failure.
        #[source]
        source: Box<TrainError>,
    },
    /// The run itself failed.
    #[error("training {method} on {system} in {}", dir.display())]
    Run {
        /// ICL or LILAD.
        method: &'static str,
        /// The pool's system.
        system: String,
        /// The run directory.
        dir: PathBuf,
        /// The failure.
        #[source]
        source: Box<TrainError>,
    },
}

/// What a front end calls the settings a failed run's hint names: its flags or arguments.
pub struct HintWords {
    /// The trained `G` to start from: `--dynamics-from` or `dynamics_from`.
    pub dynamics_from: &'static str,
    /// The run directory: `--out` or `out`.
    pub out: &'static str,
    /// Continuing a run: `--resume` or `resume=True`.
    pub resume: &'static str,
}

impl UserRunError {
    /// The error with what was trained where and what to do, in `words`.
    pub fn explained(self, words: &HintWords) -> anyhow::Error {
        let what = self.to_string();
        match self {
            Self::WarmStart(err) => err.context(format!(
                "pass the model directory of an ICL you trained with {}",
                words.dynamics_from
            )),
            Self::Icl { source, .. } => anyhow::Error::new(*source).context(what).context(format!(
                "the ICL model a warm-started LILAD starts from (or pass one with {})",
                words.dynamics_from
            )),
            Self::Run { source, .. } => {
                let hint = match source.as_ref() {
                    TrainError::OtherRun { .. } => Some(format!("choose another {}", words.out)),
                    TrainError::Busy { .. } => {
                        Some(format!("wait for it, or choose another {}", words.out))
                    }
                    TrainError::Unfinished { .. } | TrainError::Stopped { .. } => {
                        Some(format!("pass {} to continue it", words.resume))
                    }
                    TrainError::NonFinite { .. } => Some(format!("rerun with {}", words.resume)),
                    _ => None,
                };
                let what = match hint {
                    Some(hint) => format!("{what} ({hint})"),
                    None => what,
                };
                anyhow::Error::new(*source).context(what)
            }
        }
    }
}

impl UserRun<'_> {
    /// The warm start's ICL (trained first when needed), then the run. Returns the outcome
    /// and the model's directory (`out/model`).
    pub fn train(&self, observer: &dyn Observer) -> Result<(RunOutcome, PathBuf), UserRunError> {
        let system = self.pool.system().to_string();
        let initial_dynamics = match (&self.config.warm_start, &self.dynamics_from) {
            (Some(_), None) => Some(self.train_icl_to_start_from(&system, observer)?),
            (_, given) => given.clone(),
        };
        let start = RunStart {
            beta: self.beta.0,
            beta_source: self.beta.1.clone(),
            initial_dynamics,
        };
        let method = self.config.method.name();
        let outcome = self
            .train_one(
                &label(&system, method),
                self.config,
                start,
                &self.out,
                self.resume,
                observer,
            )
            .map_err(|source| UserRunError::Run {
                method,
                system: system.clone(),
                dir: self.out.clone(),
                source: Box::new(source),
            })?;
        Ok((outcome, self.out.join(lilad_trainer::MODEL_DIR)))
    }

    /// The profile's ICL of the same seed, trained into `icl_out` (or found finished there);
    /// its model directory.
    fn train_icl_to_start_from(
        &self,
        system: &str,
        observer: &dyn Observer,
    ) -> Result<PathBuf, UserRunError> {
        let icl = icl_to_start_from(
            self.profile,
            self.config,
            self.pool,
            self.defaults,
            self.recorded,
            observer,
        )
        .map_err(UserRunError::WarmStart)?;
        observer.line(&format!(
            "{system}-lilad starts from the G of an ICL model: training it first in {}",
            self.icl_out.display()
        ));
        let start = RunStart {
            beta: 0.99,
            beta_source: Some("unused by ICL".into()),
            initial_dynamics: None,
        };
        self.train_one(
            &label(system, "icl"),
            &icl,
            start,
            &self.icl_out,
            true,
            observer,
        )
        .map_err(|source| UserRunError::Icl {
            system: system.to_string(),
            dir: self.icl_out.clone(),
            source: Box::new(source),
        })?;
        Ok(self.icl_out.join(lilad_trainer::MODEL_DIR))
    }

    fn train_one(
        &self,
        label: &str,
        config: &TrainConfig,
        start: RunStart,
        dir: &Path,
        resume: bool,
        observer: &dyn Observer,
    ) -> Result<RunOutcome, TrainError> {
        train_run_stoppable(
            label,
            config,
            self.pool,
            start,
            self.backend,
            dir,
            resume,
            observer,
            self.stop.clone(),
        )
    }
}

/// MAML or CVaR trained into `dir` on the pool and split of the profile's in-context runs
/// (`in_context`), with the profile's own configuration of the baseline. A finished model in
/// `dir` is loaded, not retrained.
pub fn train_baseline(
    method: MethodId,
    profile: Profile,
    pool: &TaskPool,
    in_context: &TrainConfig,
    dir: &Path,
    backend: BackendKind,
    observer: &dyn Observer,
) -> Result<()> {
    let config = BaselineConfig::for_split(method, profile, in_context, observer)
        .ok_or_else(|| anyhow::anyhow!("{} is not a trained baseline", method.name()))?;
    let train_tasks: Vec<usize> =
        (0..in_context.pool_tasks - in_context.validation_tasks).collect();
    let run = BaselineRun {
        system: pool.system(),
        pool,
        train_tasks: &train_tasks,
        dir: dir.to_path_buf(),
        backend,
        progress: observer,
    };
    config.train(&run)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const WORDS: HintWords = HintWords {
        dynamics_from: "--g",
        out: "--dir",
        resume: "--again",
    };

    fn run_error(source: TrainError) -> String {
        let err = UserRunError::Run {
            method: "lilad",
            system: "sp".into(),
            dir: PathBuf::from("runs/sp"),
            source: Box::new(source),
        };
        format!("{:#}", err.explained(&WORDS))
    }

    #[test]
    fn a_failed_run_says_what_to_do_in_the_front_ends_words() {
        let path = PathBuf::from("runs/sp");
        let unfinished = run_error(TrainError::Unfinished { path: path.clone() });
        assert!(
            unfinished
                .starts_with("training lilad on sp in runs/sp (pass --again to continue it): "),
            "{unfinished}"
        );
        let other = run_error(TrainError::OtherRun {
            path: path.join("config.toml"),
        });
        assert!(
            other.starts_with("training lilad on sp in runs/sp (choose another --dir): "),
            "{other}"
        );
        let busy = run_error(TrainError::Busy { path });
        assert!(
            busy.contains("(wait for it, or choose another --dir)"),
            "{busy}"
        );

        let icl = UserRunError::Icl {
            system: "sp".into(),
            dir: PathBuf::from("runs/sp/icl"),
            source: Box::new(TrainError::Busy {
                path: PathBuf::from("runs/sp/icl"),
            }),
        };
        let icl = format!("{:#}", icl.explained(&WORDS));
        assert!(
            icl.starts_with(
                "the ICL model a warm-started LILAD starts from (or pass one with --g): training \
                 icl on sp in runs/sp/icl: "
            ),
            "{icl}"
        );
        let warm = UserRunError::WarmStart(anyhow::anyhow!("sizes differ"));
        assert_eq!(
            format!("{:#}", warm.explained(&WORDS)),
            "pass the model directory of an ICL you trained with --g: sizes differ"
        );
    }
}
