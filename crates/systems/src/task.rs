//! Tasks: a system instantiated with one parameter vector, and its rollouts.
//!
//! A [`Task`] is the deterministic discrete map `f_theta` of one parameter draw. Drawing tasks,
//! sampling initial states and rolling out are all seeded through [`crate::rng::stream`], so the
//! same seed gives the same tasks and trajectories on any number of threads.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp1, Normal};
use rayon::prelude::*;

use crate::error::UsageError;
use crate::integrate::Stepper;
use crate::models::{Model, VectorField};
use crate::rng::{Purpose, stream};
use crate::spec::{Discretisation, InitialStateSampler, SystemSpec};

/// Parameter draws with a non-positive physical parameter are redrawn; this many attempts
/// without success means the distribution puts almost no mass on physical values.
const MAX_REDRAWS: usize = 100_000;

/// One instance of a system: its parameters and its discrete map.
#[derive(Clone, Debug)]
pub struct Task {
    /// Parameter values, in the spec's `parameters.names` order.
    pub params: Vec<f64>,
    /// The vector field.
    pub model: Model,
    /// The sampling interval and integrator.
    pub discretisation: Discretisation,
    /// Linear functionals the flow conserves (see [`crate::ModelSpec::conserved_quantities`]).
    pub conserved: Vec<Vec<f64>>,
}

impl Task {
    /// State dimension.
    pub fn dim(&self) -> usize {
        self.model.dim()
    }

    /// A fresh integrator for this task.
    pub fn stepper(&self) -> Stepper {
        Stepper::new(&self.discretisation, self.dim())
    }

    /// `f(x)`: the state one sampling interval after `x`.
    pub fn step(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.dim()];
        self.stepper().step(&self.model, x, &mut out);
        out
    }

    /// Writes the rollout `x_0, f(x_0), ..., f^steps(x_0)` into `out` (length `(steps + 1) * d`).
    #[track_caller]
    pub fn rollout_into(&self, stepper: &mut Stepper, x0: &[f64], out: &mut [f64]) {
        let d = self.dim();
        assert_eq!(
            x0.len(),
            d,
            "initial state has length {}, the system has dimension {d}",
            x0.len()
        );
        assert_eq!(
            out.len() % d,
            0,
            "rollout buffer length {} is not a multiple of {d}",
            out.len()
        );
        out[..d].copy_from_slice(x0);
        for k in 1..out.len() / d {
            let (done, rest) = out.split_at_mut(k * d);
            stepper.step(&self.model, &done[(k - 1) * d..], &mut rest[..d]);
        }
    }

    /// The rollout from `x0`: `steps + 1` states, row-major `[steps + 1, d]`.
    pub fn rollout(&self, x0: &[f64], steps: usize) -> Vec<f64> {
        let mut out = vec![0.0; (steps + 1) * self.dim()];
        self.rollout_into(&mut self.stepper(), x0, &mut out);
        out
    }

    /// Rollouts from many initial states in parallel.
    ///
    /// # Shapes
    /// `x0s`: `[k, d]` row-major; returns `[k, steps + 1, d]`.
    #[track_caller]
    pub fn rollouts(&self, x0s: &[f64], steps: usize) -> Vec<f64> {
        let d = self.dim();
        assert_eq!(
            x0s.len() % d,
            0,
            "initial states length {} is not a multiple of {d}",
            x0s.len()
        );
        let len = (steps + 1) * d;
        let mut out = vec![0.0; x0s.len() / d * len];
        out.par_chunks_mut(len)
            .zip(x0s.par_chunks(d))
            .for_each_init(
                || self.stepper(),
                |stepper, (traj, x0)| self.rollout_into(stepper, x0, traj),
            );
        out
    }
}

/// Rollouts of every task from every initial state, all in parallel.
///
/// # Shapes
/// `x0s`: `[S, d]`; returns `[T, S, steps + 1, d]` for `T = tasks.len()`.
#[track_caller]
pub fn rollout_tasks(tasks: &[Task], x0s: &[f64], steps: usize) -> Vec<f64> {
    let Some(d) = tasks.first().map(Task::dim) else {
        return Vec::new();
    };
    assert!(
        tasks.iter().all(|t| t.dim() == d),
        "tasks of different dimensions"
    );
    assert_eq!(
        x0s.len() % d,
        0,
        "initial states length {} is not a multiple of {d}",
        x0s.len()
    );
    let states = x0s.len() / d;
    let len = (steps + 1) * d;
    let mut out = vec![0.0; tasks.len() * states * len];
    out.par_chunks_mut(len).enumerate().for_each(|(k, traj)| {
        let (task, s) = (&tasks[k / states], k % states);
        task.rollout_into(&mut task.stepper(), &x0s[s * d..(s + 1) * d], traj);
    });
    out
}

impl SystemSpec {
    /// The mean parameters.
    pub fn nominal_parameters(&self) -> Vec<f64> {
        self.parameters.mean.clone()
    }

    /// Instantiates the system with the given parameters, checking them.
    pub fn task(&self, params: &[f64]) -> Result<Task, UsageError> {
        let names = &self.parameters.names;
        if params.len() != names.len() {
            return Err(UsageError::WrongLength {
                system: self.name.clone(),
                what: "parameters".into(),
                expected: names.len(),
                got: params.len(),
            });
        }
        check_finite("parameters", params)?;
        for (i, &v) in params.iter().enumerate() {
            if self.parameters.positive[i] && v <= 0.0 {
                return Err(UsageError::NonPositive {
                    system: self.name.clone(),
                    name: names[i].clone(),
                    value: v,
                });
            }
        }
        Ok(self.task_unchecked(params.to_vec()))
    }

    fn task_unchecked(&self, params: Vec<f64>) -> Task {
        Task {
            model: self.model.instantiate(&params),
            params,
            discretisation: self.discretisation,
            conserved: self.model.conserved_quantities(),
        }
    }

    /// Nominal parameters with some replaced by name (`name=value` overrides).
    pub fn parameters_with(&self, overrides: &[(String, f64)]) -> Result<Vec<f64>, UsageError> {
        let mut params = self.nominal_parameters();
        for (name, value) in overrides {
            let Some(i) = self.parameters.names.iter().position(|n| n == name) else {
                return Err(UsageError::UnknownParameter {
                    system: self.name.clone(),
                    name: name.clone(),
                    known: self.parameters.names.clone(),
                });
            };
            params[i] = *value;
        }
        Ok(params)
    }

    /// Checks a state vector given by a user (length and finiteness).
    pub fn check_state(&self, what: &str, x: &[f64]) -> Result<(), UsageError> {
        if x.len() != self.dim() {
            return Err(UsageError::WrongLength {
                system: self.name.clone(),
                what: what.into(),
                expected: self.dim(),
                got: x.len(),
            });
        }
        check_finite(what, x)
    }

    /// One parameter draw from `N(mean, diag(variance))`, redrawing non-physical samples
    /// (non-positive physical parameters, or values at or below `lower_bounds`).
    pub fn draw_parameters(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        let p = &self.parameters;
        let normals: Vec<Normal<f64>> = p
            .mean
            .iter()
            .zip(&p.variance)
            .map(|(&m, &v)| {
                Normal::new(m, v.sqrt()).expect("validated: finite mean, variance >= 0")
            })
            .collect();
        for _ in 0..MAX_REDRAWS {
            let draw: Vec<f64> = normals.iter().map(|n| n.sample(rng)).collect();
            if draw.iter().enumerate().all(|(i, &v)| v > p.lower_bound(i)) {
                return draw;
            }
        }
        panic!(
            "system `{}`: {MAX_REDRAWS} parameter draws in a row fell below a lower bound; \
             the distribution puts almost no mass on physical values",
            self.name
        )
    }

    /// `count` tasks; task `i` draws from its own stream, so task `i` is the same whatever
    /// `count` is.
    pub fn draw_tasks(&self, seed: u64, count: usize) -> Vec<Task> {
        (0..count)
            .map(|i| {
                self.task_unchecked(self.draw_parameters(&mut stream(
                    seed,
                    Purpose::Parameters,
                    i as u64,
                )))
            })
            .collect()
    }

    /// Writes one initial state drawn from the spec's sampler into `out`.
    pub fn sample_initial_state(&self, rng: &mut impl Rng, out: &mut [f64]) {
        match &self.initial_states {
            InitialStateSampler::Box { low, high } => {
                for ((o, &lo), &hi) in out.iter_mut().zip(low).zip(high) {
                    *o = uniform(rng, lo, hi);
                }
            }
            InitialStateSampler::Cube { low, high } => {
                for o in out.iter_mut() {
                    *o = uniform(rng, *low, *high);
                }
            }
            InitialStateSampler::SeirSimplex { max_total } => {
                for population in out.chunks_mut(4) {
                    // Normalised exponentials are uniform on the simplex; the fourth is the slack.
                    let e: [f64; 4] = std::array::from_fn(|_| Exp1.sample(rng));
                    let total: f64 = e.iter().sum();
                    let mut outside_removed = 0.0;
                    for (c, ei) in population.iter_mut().zip(&e).take(3) {
                        *c = max_total * ei / total;
                        outside_removed += *c;
                    }
                    population[3] = -outside_removed;
                }
            }
        }
    }

    /// `count` initial states `[count, d]`, drawn from the stream `(seed, InitialStates, index)`.
    pub fn sample_initial_states(&self, seed: u64, index: u64, count: usize) -> Vec<f64> {
        let d = self.dim();
        let mut rng = stream(seed, Purpose::InitialStates, index);
        let mut out = vec![0.0; count * d];
        for x in out.chunks_mut(d) {
            self.sample_initial_state(&mut rng, x);
        }
        out
    }
}

/// Uniform in `[low, high)`; `low` itself for a degenerate interval.
fn uniform(rng: &mut impl Rng, low: f64, high: f64) -> f64 {
    if high > low {
        rng.random_range(low..high)
    } else {
        low
    }
}

fn check_finite(what: &str, x: &[f64]) -> Result<(), UsageError> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(UsageError::NonFinite {
            what: what.into(),
            index,
            value: x[index],
        }),
        None => Ok(()),
    }
}
