//! Paired comparisons of two methods' MAE, with bootstrap intervals.
//!
//! Two methods `A` and `B` evaluated on the same test tasks (the same contexts and initial
//! states) under the same training seeds give, for seed `s` and task `t`, the mean MAE of each
//! over the task's rollouts, `a[s][t]` and `b[s][t]`. The comparison is the relative difference
//! of the means,
//!
//! ```text
//! r = sum_{s,t} a[s][t] / sum_{s,t} b[s][t] - 1
//! ```
//!
//! (negative: `A`'s MAE is lower). Its interval comes from a paired bootstrap over the units
//! that are drawn at random: the test tasks and, with more than one, the training seeds. A
//! resample draws `T` tasks and `S` seeds with replacement, independently (seeds and tasks are
//! crossed: every seed is evaluated on every task), and evaluates `r` on every drawn
//! `(seed, task)` pair, so both methods always see the same draw. The interval is the
//! percentile interval of the resampled `r`.
//!
//! The initial states are fixed by the protocol and averaged within each task: they are not
//! independent draws.
//!
//! A verdict reads the interval: [`Verdict::Better`] when it lies below 0, [`Verdict::Worse`]
//! above, [`Verdict::NoDifferent`] when it holds 0, [`Verdict::Undetermined`] when an end is not
//! a number (both methods' MAE infinite on some drawn task).

use serde::Serialize;

use crate::evaluation::Evaluation;
use lilad_systems::rng::{Purpose, stream};
use rand::Rng;

/// How a paired comparison draws its interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BootstrapConfig {
    /// Bootstrap resamples.
    pub resamples: usize,
    /// Coverage of the interval, in `(0, 1)`.
    pub confidence: f64,
    /// Seed of the resampling stream: the same seed gives the same interval.
    pub seed: u64,
}

impl Default for BootstrapConfig {
    /// 2000 resamples, a 95% interval, seed 0.
    fn default() -> Self {
        Self {
            resamples: 2000,
            confidence: 0.95,
            seed: 0,
        }
    }
}

/// What a comparison's interval says of `A` against `B`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    /// The whole interval lies below 0: `A`'s MAE is lower.
    Better,
    /// The interval holds 0.
    NoDifferent,
    /// The whole interval lies above 0: `A`'s MAE is higher.
    Worse,
    /// An end of the interval is not a number.
    Undetermined,
}

impl Verdict {
    /// The verdict of the interval `[low, high]`.
    pub fn of(low: f64, high: f64) -> Self {
        if low.is_nan() || high.is_nan() {
            Self::Undetermined
        } else if high < 0.0 {
            Self::Better
        } else if low > 0.0 {
            Self::Worse
        } else {
            Self::NoDifferent
        }
    }

    /// The word tables print.
    pub fn word(self) -> &'static str {
        match self {
            Self::Better => "better",
            Self::NoDifferent => "no different",
            Self::Worse => "worse",
            Self::Undetermined => "undetermined",
        }
    }
}

/// One paired comparison: `method` (A) against `baseline` (B).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Comparison {
    /// The method compared (A).
    pub method: String,
    /// The method it is compared with (B).
    pub baseline: String,
    /// `mean MAE(A) / mean MAE(B) - 1`.
    pub relative: f64,
    /// Lower end of the interval.
    pub low: f64,
    /// Upper end of the interval.
    pub high: f64,
    /// What the interval says.
    pub verdict: Verdict,
    /// Training seeds compared.
    pub seeds: usize,
    /// Test tasks compared.
    pub tasks: usize,
    /// How the interval was drawn.
    pub bootstrap: BootstrapConfig,
}

/// Why two sets of evaluations cannot be compared.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ComparisonError {
    /// No seed or no task.
    #[error("nothing to compare: {0}")]
    Empty(String),
    /// The two sides were not evaluated on the same seeds, tasks and initial states.
    #[error("{method} and {baseline} are not paired: {message}")]
    NotPaired {
        /// Method A.
        method: String,
        /// Method B.
        baseline: String,
        /// What differs.
        message: String,
    },
    /// The bootstrap's settings are out of range.
    #[error("bootstrap: {0}")]
    Config(String),
}

/// Per-unit means of two methods, `[seed][task]` row-major: the paired sample a comparison
/// resamples.
///
/// # Shapes
/// - `a`, `b`: `[seeds, tasks]`.
#[derive(Clone, Debug, PartialEq)]
pub struct PairedSample {
    /// Method A's mean MAE of each (seed, task).
    pub a: Vec<f64>,
    /// Method B's mean MAE of each (seed, task).
    pub b: Vec<f64>,
    /// Seeds `S`.
    pub seeds: usize,
    /// Tasks `T`.
    pub tasks: usize,
}

impl PairedSample {
    /// The sample of two methods' evaluations, one per seed in the same order: each task's
    /// mean MAE over its rollouts. Both sides must hold the same tasks and initial states under
    /// every seed.
    pub fn of(a: &[Evaluation], b: &[Evaluation]) -> Result<Self, ComparisonError> {
        let (method, baseline) = match (a.first(), b.first()) {
            (Some(a), Some(b)) => (a.method.clone(), b.method.clone()),
            _ => return Err(ComparisonError::Empty("no seed evaluated".into())),
        };
        let not_paired = |message: String| ComparisonError::NotPaired {
            method: method.clone(),
            baseline: baseline.clone(),
            message,
        };
        if a.len() != b.len() {
            return Err(not_paired(format!("{} seeds against {}", a.len(), b.len())));
        }
        let mut sample = Self {
            a: Vec::new(),
            b: Vec::new(),
            seeds: a.len(),
            tasks: 0,
        };
        for (seed, (ea, eb)) in a.iter().zip(b).enumerate() {
            let units = |e: &Evaluation| -> Vec<(usize, usize)> {
                e.rollouts
                    .iter()
                    .map(|r| (r.task, r.initial_state))
                    .collect()
            };
            if units(ea) != units(eb) {
                return Err(not_paired(format!(
                    "seed {}: the rollouts are of other tasks or initial states",
                    seed + 1
                )));
            }
            let (ta, tb) = (task_means(ea), task_means(eb));
            if seed == 0 {
                sample.tasks = ta.len();
            } else if ta.len() != sample.tasks {
                return Err(not_paired(format!(
                    "seed {} has {} tasks, seed 1 {}",
                    seed + 1,
                    ta.len(),
                    sample.tasks
                )));
            }
            sample.a.extend(ta);
            sample.b.extend(tb);
        }
        if sample.tasks == 0 {
            return Err(ComparisonError::Empty("no test task".into()));
        }
        Ok(sample)
    }

    /// `sum a / sum b - 1` over the (seed, task) units `seeds x tasks` (indices, repeats
    /// allowed).
    fn relative_on(&self, seeds: &[usize], tasks: &[usize]) -> f64 {
        let (mut sa, mut sb) = (0.0, 0.0);
        for &s in seeds {
            let row = s * self.tasks;
            for &t in tasks {
                sa += self.a[row + t];
                sb += self.b[row + t];
            }
        }
        sa / sb - 1.0
    }

    /// The relative difference over the whole sample.
    pub fn relative(&self) -> f64 {
        let seeds: Vec<usize> = (0..self.seeds).collect();
        let tasks: Vec<usize> = (0..self.tasks).collect();
        self.relative_on(&seeds, &tasks)
    }

    /// The bootstrap interval of [`relative`](Self::relative): tasks resampled, and seeds too
    /// when there are several (module docs).
    pub fn interval(&self, config: &BootstrapConfig) -> Result<(f64, f64), ComparisonError> {
        if config.resamples == 0 {
            return Err(ComparisonError::Config(
                "resamples must be at least 1".into(),
            ));
        }
        if !(config.confidence > 0.0 && config.confidence < 1.0) {
            return Err(ComparisonError::Config(format!(
                "confidence must lie in (0, 1), got {}",
                config.confidence
            )));
        }
        let mut rng = stream(config.seed, Purpose::Other, 0x00b0_0757);
        let mut seeds: Vec<usize> = (0..self.seeds).collect();
        let mut tasks = vec![0; self.tasks];
        let mut draws = Vec::with_capacity(config.resamples);
        for _ in 0..config.resamples {
            if self.seeds > 1 {
                seeds
                    .iter_mut()
                    .for_each(|s| *s = rng.random_range(0..self.seeds));
            }
            tasks
                .iter_mut()
                .for_each(|t| *t = rng.random_range(0..self.tasks));
            draws.push(self.relative_on(&seeds, &tasks));
        }
        draws.sort_by(f64::total_cmp);
        let tail = (1.0 - config.confidence) / 2.0;
        Ok((quantile(&draws, tail), quantile(&draws, 1.0 - tail)))
    }
}

/// Each task's mean MAE over its rollouts, in task order.
fn task_means(evaluation: &Evaluation) -> Vec<f64> {
    let mut means: Vec<(usize, f64, usize)> = Vec::new();
    for r in &evaluation.rollouts {
        match means.iter_mut().find(|(task, ..)| *task == r.task) {
            Some((_, sum, n)) => {
                *sum += r.mae;
                *n += 1;
            }
            None => means.push((r.task, r.mae, 1)),
        }
    }
    means.sort_by_key(|&(task, ..)| task);
    means
        .into_iter()
        .map(|(_, sum, n)| sum / n as f64)
        .collect()
}

/// The `q` quantile of sorted values, linearly interpolated between order statistics.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let position = q * (sorted.len() - 1) as f64;
    let (below, above) = (position.floor() as usize, position.ceil() as usize);
    let (lo, hi) = (sorted[below], sorted[above]);
    if below == above || lo == hi {
        lo
    } else {
        lo + (hi - lo) * (position - below as f64)
    }
}

/// Compares method `a` with method `b`, one evaluation of each per training seed (in the same
/// seed order), on the same protocol: the relative MAE difference, its bootstrap interval and
/// the verdict (module docs).
pub fn compare(
    a: &[Evaluation],
    b: &[Evaluation],
    config: &BootstrapConfig,
) -> Result<Comparison, ComparisonError> {
    let sample = PairedSample::of(a, b)?;
    let (low, high) = sample.interval(config)?;
    Ok(Comparison {
        method: a[0].method.clone(),
        baseline: b[0].method.clone(),
        relative: sample.relative(),
        low,
        high,
        verdict: Verdict::of(low, high),
        seeds: sample.seeds,
        tasks: sample.tasks,
        bootstrap: *config,
    })
}
