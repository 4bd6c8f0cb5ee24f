//! A system's definition as read from `data/systems/<name>.toml`.
//!
//! A [`SystemSpec`] holds everything that makes a benchmark system: the model and its fixed
//! constants, the Gaussian distribution of its random parameters, the discretisation (sampling
//! interval, integrator, sub-steps), the Lyapunov coefficient `beta` that fits that discretisation,
//! the initial-state sampler and the horizons of pool and test rollouts.
//!
//! Parsing is strict (`deny_unknown_fields` everywhere) and is followed by [`SystemSpec::validate`],
//! which checks what the TOML grammar cannot: vector lengths against the model's dimension and
//! parameter count, positivity of variances and intervals, and consistency of the boxes. Every
//! error names the file and the field.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::SpecError;
use crate::models::ModelSpec;

/// A whole system definition: model, parameter distribution, discretisation and protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SystemSpec {
    /// Short name used on the command line (`sp`, `dp`, `mg`, `seir`, `pde`).
    pub name: String,
    /// Human-readable title.
    pub title: String,
    /// One name per state coordinate; its length is the state dimension.
    pub state_names: Vec<String>,
    /// Lyapunov decrease coefficient: a certified model must satisfy `V(x_{k+1}) <= beta V(x_k)`.
    pub beta: f64,
    /// Steps of a ground-truth test rollout.
    pub horizon: usize,
    /// A rollout whose final state has Euclidean norm below this radius counts as converged.
    pub converged_radius: f64,
    /// The continuous-time model and its fixed constants.
    pub model: ModelSpec,
    /// Gaussian distribution of the random parameters.
    pub parameters: ParameterDistribution,
    /// How the continuous-time model becomes the discrete map `x_{k+1} = f(x_k)`.
    pub discretisation: Discretisation,
    /// How initial states of rollouts are drawn.
    pub initial_states: InitialStateSampler,
    /// Multi-task pool defaults.
    pub pool: PoolDefaults,
    /// The test-time protocol.
    pub test: TestDefaults,
    /// The stress sweep's axes (a file without the table gets [`StressAxes::default`]).
    #[serde(default)]
    pub stress: StressAxes,
    /// What the training profiles take from the system (a file without the table gets
    /// [`TrainDefaults::default`]).
    #[serde(default)]
    pub train: TrainDefaults,
}

/// The system's own settings of the training profiles: `[train.paper]`, the paper's Table 2
/// for it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainDefaults {
    /// The paper profile's iteration count and `G`'s learning rate.
    pub paper: PaperTraining,
}

/// The paper's training of one system (its Table 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PaperTraining {
    /// Training iterations of ICL (LILAD's follow from them).
    pub steps: u64,
    /// `G`'s learning rate (constant).
    pub dynamics_learning_rate: f64,
}

impl Default for PaperTraining {
    /// The paper's longest run and its common rate: 2,000,000 steps at `1e-8`.
    fn default() -> Self {
        Self {
            steps: 2_000_000,
            dynamics_learning_rate: 1e-8,
        }
    }
}

/// The axes of the stress sweep: the test protocol's tasks evaluated again with one setting
/// moved at a time, every rollout `horizon_factor` times the protocol's horizon.
///
/// Each axis holds the values its cells take; the others stay at their base (scale 1, the
/// model's own context, no noise).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StressAxes {
    /// Factors of the test initial states, applied as `test.ood_scale` is (only the
    /// coordinates of `test.ood_scaled`; the SEIR model back on its manifold). Positive.
    pub scales: Vec<f64>,
    /// Context lengths in pairs, beside the model's own context. At least 1.
    pub context_pairs: Vec<usize>,
    /// Gaussian noise on the context's states and next states, its standard deviation a
    /// fraction of each coordinate's root mean square over the task's context. At least 0.
    pub noise: Vec<f64>,
    /// Every stress rollout runs this many times the protocol's `horizon`. At least 1.
    pub horizon_factor: usize,
}

impl Default for StressAxes {
    /// Scales 1, 2, 3 and 5; contexts of 4, 8 and 16 pairs; noise 0, 1%, 5% and 10%; four
    /// times the horizon.
    fn default() -> Self {
        Self {
            scales: vec![1.0, 2.0, 3.0, 5.0],
            context_pairs: vec![4, 8, 16],
            noise: vec![0.0, 0.01, 0.05, 0.1],
            horizon_factor: 4,
        }
    }
}

/// Independent Gaussian parameters `theta ~ N(mean, diag(variance))`.
///
/// The entries of `variance` are variances, not standard deviations (the paper writes
/// `Sigma = diag(...)`). A parameter marked `positive` is physical (a length, a mass, a rate):
/// a draw with any non-positive positive-marked entry is redrawn. `lower_bounds`, where given,
/// also redraws draws at or below a bound: far tails of the Gaussian (a 5 cm pendulum, a
/// 5 g mass) make the sampled map stiff or aliased at the system's `dt`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParameterDistribution {
    /// Names, in the order the model expects them.
    pub names: Vec<String>,
    /// Means.
    pub mean: Vec<f64>,
    /// Variances (>= 0; 0 fixes the parameter at its mean).
    pub variance: Vec<f64>,
    /// Which parameters must be strictly positive.
    pub positive: Vec<bool>,
    /// Optional strict lower bounds, one per parameter (empty: none beyond positivity).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lower_bounds: Vec<f64>,
}

impl ParameterDistribution {
    /// The strict lower bound of parameter `i` for draws (`-inf` where there is none).
    pub fn lower_bound(&self, i: usize) -> f64 {
        let positive = if self.positive[i] {
            0.0
        } else {
            f64::NEG_INFINITY
        };
        self.lower_bounds
            .get(i)
            .map_or(positive, |&b| b.max(positive))
    }
}

/// The integrator that turns the vector field into a sampled map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scheme {
    /// Classical fourth-order Runge-Kutta.
    Rk4,
    /// Explicit (forward) Euler.
    Euler,
}

/// Sampling interval and integrator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Discretisation {
    /// Integrator.
    pub scheme: Scheme,
    /// Sampling interval between consecutive states (time units of the model).
    pub dt: f64,
    /// Integrator steps per sample: each of length `dt / substeps`.
    pub substeps: usize,
}

/// How initial states are drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub enum InitialStateSampler {
    /// Uniform in the axis-aligned box `[low, high]`.
    Box {
        /// Lower corner.
        low: Vec<f64>,
        /// Upper corner.
        high: Vec<f64>,
    },
    /// Uniform in the cube `[low, high]^d` (the same bounds for every coordinate).
    Cube {
        /// Lower bound of every coordinate.
        low: f64,
        /// Upper bound of every coordinate.
        high: f64,
    },
    /// Compartment fractions `S, E, I >= 0` uniform on the simplex `S + E + I <= max_total` of
    /// each population, with `R~ = -(S + E + I)` so the state lies on the conservation manifold.
    SeirSimplex {
        /// Largest initial share of the population outside the removed class.
        max_total: f64,
    },
}

/// Defaults for the multi-task pool (the paper's Table 2 sizes).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoolDefaults {
    /// Number of parameter draws `M`.
    pub tasks: usize,
    /// State/next-state pairs per task `N`.
    pub pairs_per_task: usize,
    /// Each pool rollout from a fresh random initial state contributes this many pairs.
    pub rollout_steps: usize,
    /// Seed of the training pool.
    pub seed: u64,
}

/// Defaults for the test-time protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestDefaults {
    /// Number of test-time parameter draws (the paper uses 5).
    pub tasks: usize,
    /// Seed of the test-time draws: distinct from the pool's.
    pub seed: u64,
    /// Pairs in each test task's context.
    pub context_pairs: usize,
    /// Fixed initial states, the same for every test task. If empty, `sampled_initial_states`
    /// states are drawn once from the initial-state sampler with the test seed.
    #[serde(default)]
    pub initial_states: Vec<Vec<f64>>,
    /// How many initial states to draw when `initial_states` is empty.
    #[serde(default)]
    pub sampled_initial_states: usize,
    /// The out-of-box protocol starts from the test initial states with the coordinates in
    /// `ood_scaled` multiplied by this factor (default 2.5): outside the box the pool was drawn
    /// from, where only a certificate says anything about stability.
    #[serde(default = "default_ood_scale")]
    pub ood_scale: f64,
    /// Names of the coordinates `ood_scale` multiplies (default: every coordinate). The SEIR
    /// model then puts each population back on its conservation manifold, `R~ = -(S + E + I)`.
    #[serde(default)]
    pub ood_scaled: Vec<String>,
}

fn default_ood_scale() -> f64 {
    2.5
}

impl SystemSpec {
    /// State dimension.
    pub fn dim(&self) -> usize {
        self.state_names.len()
    }

    /// The out-of-box initial states of `initial_states` (`[S, d]`): the coordinates named in
    /// `test.ood_scaled` (all when empty) multiplied by `test.ood_scale`; for the SEIR model each
    /// population's `R~` is then set to `-(S + E + I)`, so the state stays on the conservation
    /// manifold the system converges on.
    ///
    /// # Panics
    ///
    /// If `initial_states` is not a whole number of states.
    #[track_caller]
    pub fn out_of_box_initial_states(&self, initial_states: &[f64]) -> Vec<f64> {
        self.scaled_initial_states(initial_states, self.test.ood_scale)
    }

    /// `initial_states` (`[S, d]`) with the coordinates of `test.ood_scaled` (all when empty)
    /// multiplied by `factor`, as [`out_of_box_initial_states`](Self::out_of_box_initial_states)
    /// does with `test.ood_scale`; the SEIR model's populations back on their manifold.
    ///
    /// # Panics
    ///
    /// If `initial_states` is not a whole number of states.
    #[track_caller]
    pub fn scaled_initial_states(&self, initial_states: &[f64], factor: f64) -> Vec<f64> {
        let d = self.dim();
        assert!(
            initial_states.len().is_multiple_of(d.max(1)),
            "{} values are not a whole number of {d}-dimensional states",
            initial_states.len()
        );
        let t = &self.test;
        let scaled: Vec<bool> = self
            .state_names
            .iter()
            .map(|name| t.ood_scaled.is_empty() || t.ood_scaled.contains(name))
            .collect();
        let mut out = initial_states.to_vec();
        for state in out.chunks_mut(d) {
            for (value, &scale) in state.iter_mut().zip(&scaled) {
                if scale {
                    *value *= factor;
                }
            }
            if matches!(self.model, ModelSpec::Seir(_)) {
                // [S, E, I, R~] per population.
                for population in state.chunks_mut(4) {
                    population[3] = -(population[0] + population[1] + population[2]);
                }
            }
        }
        out
    }

    /// Parses and validates a spec from TOML text; `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: impl Into<PathBuf>) -> Result<Self, SpecError> {
        let origin = origin.into();
        let spec: SystemSpec = toml::from_str(text).map_err(|e| SpecError::Parse {
            file: origin.clone(),
            message: e.to_string(),
        })?;
        spec.validate(&origin)?;
        Ok(spec)
    }

    /// Reads, parses and validates a spec file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, SpecError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| SpecError::Io {
            file: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Checks everything the TOML grammar cannot; `origin` names the file in the error.
    pub fn validate(&self, origin: &Path) -> Result<(), SpecError> {
        let bad = |field: &str, message: String| SpecError::Invalid {
            file: origin.to_path_buf(),
            field: field.to_string(),
            message,
        };
        let dim = self.dim();
        let model_dim = self.model.dim();
        if dim != model_dim {
            return Err(bad(
                "state_names",
                format!(
                    "model `{}` has {model_dim} states, but {dim} state names are given",
                    self.model.kind_name()
                ),
            ));
        }
        if !(self.beta > 0.0 && self.beta < 1.0) {
            return Err(bad(
                "beta",
                format!("must lie in (0, 1), got {}", self.beta),
            ));
        }
        if self.horizon == 0 {
            return Err(bad("horizon", "must be at least 1".into()));
        }
        if !(self.converged_radius.is_finite() && self.converged_radius > 0.0) {
            return Err(bad(
                "converged_radius",
                format!("must be a positive number, got {}", self.converged_radius),
            ));
        }

        let p = &self.parameters;
        let expected = self.model.parameter_names();
        if p.names != expected {
            return Err(bad(
                "parameters.names",
                format!(
                    "model `{}` takes parameters {:?} in this order, got {:?}",
                    self.model.kind_name(),
                    expected,
                    p.names
                ),
            ));
        }
        let n = expected.len();
        for (field, len) in [
            ("parameters.mean", p.mean.len()),
            ("parameters.variance", p.variance.len()),
            ("parameters.positive", p.positive.len()),
        ] {
            if len != n {
                return Err(bad(
                    field,
                    format!("needs {n} entries (one per parameter {expected:?}), got {len}"),
                ));
            }
        }
        if !p.lower_bounds.is_empty() && p.lower_bounds.len() != n {
            return Err(bad(
                "parameters.lower_bounds",
                format!(
                    "needs {n} entries (one per parameter {expected:?}) or none, got {}",
                    p.lower_bounds.len()
                ),
            ));
        }
        for (i, (&m, &v)) in p.mean.iter().zip(&p.variance).enumerate() {
            if !m.is_finite() {
                return Err(bad(
                    &format!("parameters.mean[{i}]"),
                    format!("must be finite, got {m}"),
                ));
            }
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(
                    &format!("parameters.variance[{i}]"),
                    format!("is a variance and must be >= 0, got {v}"),
                ));
            }
            if p.positive[i] && m <= 0.0 {
                return Err(bad(
                    &format!("parameters.mean[{i}]"),
                    format!(
                        "parameter `{}` is marked positive, so its mean must be > 0, got {m}",
                        p.names[i]
                    ),
                ));
            }
            if p.lower_bounds.get(i).is_some_and(|&b| b.is_nan() || m <= b) {
                return Err(bad(
                    &format!("parameters.lower_bounds[{i}]"),
                    format!(
                        "must be a number below the mean of `{}` ({m}), got {}",
                        p.names[i], p.lower_bounds[i]
                    ),
                ));
            }
        }

        let d = &self.discretisation;
        if !(d.dt.is_finite() && d.dt > 0.0) {
            return Err(bad(
                "discretisation.dt",
                format!("must be a positive number, got {}", d.dt),
            ));
        }
        if d.substeps == 0 {
            return Err(bad("discretisation.substeps", "must be at least 1".into()));
        }

        match &self.initial_states {
            InitialStateSampler::Box { low, high } => {
                for (field, v) in [
                    ("initial_states.box.low", low),
                    ("initial_states.box.high", high),
                ] {
                    if v.len() != dim {
                        return Err(bad(
                            field,
                            format!("needs {dim} entries (the state dimension), got {}", v.len()),
                        ));
                    }
                }
                if let Some(i) = (0..dim)
                    .find(|&i| !(low[i].is_finite() && high[i].is_finite() && low[i] <= high[i]))
                {
                    return Err(bad(
                        &format!("initial_states.box.low[{i}]"),
                        format!(
                            "needs finite low <= high, got low {} and high {}",
                            low[i], high[i]
                        ),
                    ));
                }
            }
            InitialStateSampler::Cube { low, high } => {
                if !(low.is_finite() && high.is_finite() && low <= high) {
                    return Err(bad(
                        "initial_states.cube",
                        format!("needs finite low <= high, got low {low} and high {high}"),
                    ));
                }
            }
            InitialStateSampler::SeirSimplex { max_total } => {
                if !matches!(self.model, ModelSpec::Seir(_)) {
                    return Err(bad(
                        "initial_states.seir-simplex",
                        "applies to the `seir` model only; use `box` instead".into(),
                    ));
                }
                if !(*max_total > 0.0 && *max_total <= 1.0) {
                    return Err(bad(
                        "initial_states.seir-simplex.max_total",
                        format!("is a population share and must lie in (0, 1], got {max_total}"),
                    ));
                }
            }
        }

        let pool = &self.pool;
        for (field, v) in [
            ("pool.tasks", pool.tasks),
            ("pool.pairs_per_task", pool.pairs_per_task),
            ("pool.rollout_steps", pool.rollout_steps),
        ] {
            if v == 0 {
                return Err(bad(field, "must be at least 1".into()));
            }
        }
        let t = &self.test;
        if t.tasks == 0 {
            return Err(bad("test.tasks", "must be at least 1".into()));
        }
        if t.context_pairs == 0 {
            return Err(bad("test.context_pairs", "must be at least 1".into()));
        }
        if t.seed == pool.seed {
            return Err(bad(
                "test.seed",
                format!(
                    "must differ from pool.seed ({}) so test tasks are fresh draws",
                    pool.seed
                ),
            ));
        }
        if t.initial_states.is_empty() && t.sampled_initial_states == 0 {
            return Err(bad(
                "test.initial_states",
                "give fixed initial states, or set test.sampled_initial_states > 0".into(),
            ));
        }
        if !(t.ood_scale.is_finite() && t.ood_scale > 0.0) {
            return Err(bad(
                "test.ood_scale",
                format!("must be positive and finite, got {}", t.ood_scale),
            ));
        }
        for (i, name) in t.ood_scaled.iter().enumerate() {
            if !self.state_names.contains(name) {
                return Err(bad(
                    &format!("test.ood_scaled[{i}]"),
                    format!(
                        "`{name}` is not a state name; choose from {}",
                        self.state_names.join(", ")
                    ),
                ));
            }
        }
        for (i, x0) in t.initial_states.iter().enumerate() {
            if x0.len() != dim {
                return Err(bad(
                    &format!("test.initial_states[{i}]"),
                    format!(
                        "needs {dim} entries (the state dimension), got {}",
                        x0.len()
                    ),
                ));
            }
            if x0.iter().any(|v| !v.is_finite()) {
                return Err(bad(
                    &format!("test.initial_states[{i}]"),
                    "must be finite".into(),
                ));
            }
        }
        self.validate_stress(&bad)?;
        let paper = &self.train.paper;
        if paper.steps == 0 {
            return Err(bad("train.paper.steps", "must be at least 1".into()));
        }
        if !(paper.dynamics_learning_rate.is_finite() && paper.dynamics_learning_rate > 0.0) {
            return Err(bad(
                "train.paper.dynamics_learning_rate",
                format!("must be positive, got {}", paper.dynamics_learning_rate),
            ));
        }
        self.model
            .validate(dim)
            .map_err(|(field, message)| bad(&format!("model.{field}"), message))
    }

    /// The checks of the `[stress]` table: no empty axis, values in range.
    fn validate_stress(&self, bad: &dyn Fn(&str, String) -> SpecError) -> Result<(), SpecError> {
        let s = &self.stress;
        let empty = |field: &str| bad(field, "must hold at least one value".into());
        if s.scales.is_empty() {
            return Err(empty("stress.scales"));
        }
        if s.context_pairs.is_empty() {
            return Err(empty("stress.context_pairs"));
        }
        if s.noise.is_empty() {
            return Err(empty("stress.noise"));
        }
        for (i, &v) in s.scales.iter().enumerate() {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(
                    &format!("stress.scales[{i}]"),
                    format!("must be positive and finite, got {v}"),
                ));
            }
        }
        if let Some(i) = s.context_pairs.iter().position(|&n| n == 0) {
            return Err(bad(
                &format!("stress.context_pairs[{i}]"),
                "must be at least 1".into(),
            ));
        }
        for (i, &v) in s.noise.iter().enumerate() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(
                    &format!("stress.noise[{i}]"),
                    format!("must be a finite fraction at least 0 (0.05 is 5%), got {v}"),
                ));
            }
        }
        if s.horizon_factor == 0 {
            return Err(bad("stress.horizon_factor", "must be at least 1".into()));
        }
        Ok(())
    }
}
