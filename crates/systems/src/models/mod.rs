//! The continuous-time models `dx/dt = F(x; theta)` of the five benchmark systems.
//!
//! Each model is a plain struct holding its parameters, built once per task from the spec's
//! fixed constants and one parameter draw; [`VectorField::eval`] writes `F(x)` into a caller
//! buffer and allocates nothing, so integrators can call it in their inner loop.

mod double_pendulum;
mod microgrid;
mod reaction_diffusion;
mod seir;
mod simple_pendulum;

pub use double_pendulum::{DoublePendulum, DoublePendulumConstants};
pub use microgrid::{Line, Microgrid, MicrogridNetwork};
pub use reaction_diffusion::{GridConstants, ReactionDiffusion};
pub use seir::{Seir, SeirConstants};
pub use simple_pendulum::{PendulumConstants, SimplePendulum};

use serde::{Deserialize, Serialize};

/// A vector field `F: R^d -> R^d`.
pub trait VectorField {
    /// State dimension `d`.
    fn dim(&self) -> usize;
    /// Writes `F(x)` into `dxdt`; both slices have length `dim()`.
    fn eval(&self, x: &[f64], dxdt: &mut [f64]);
}

/// Which model a system uses, with the constants that are not drawn at random.
///
/// In TOML this is a table named after the model, e.g. `[model.simple-pendulum]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum ModelSpec {
    /// One-link damped pendulum.
    SimplePendulum(PendulumConstants),
    /// Two-link damped pendulum.
    DoublePendulum(DoublePendulumConstants),
    /// Angle-droop network of microgrids.
    Microgrid(MicrogridNetwork),
    /// Two interacting SEIR populations, shifted so the disease-free state is the origin.
    Seir(SeirConstants),
    /// Reaction-diffusion PDE on a square grid with zero Dirichlet boundary.
    ReactionDiffusion(GridConstants),
}

/// A model instantiated with one parameter draw.
#[derive(Clone, Debug, PartialEq)]
pub enum Model {
    /// See [`SimplePendulum`].
    SimplePendulum(SimplePendulum),
    /// See [`DoublePendulum`].
    DoublePendulum(DoublePendulum),
    /// See [`Microgrid`].
    Microgrid(Microgrid),
    /// See [`Seir`].
    Seir(Seir),
    /// See [`ReactionDiffusion`].
    ReactionDiffusion(ReactionDiffusion),
}

impl ModelSpec {
    /// The model's name as written in TOML.
    pub fn kind_name(&self) -> &'static str {
        match self {
            ModelSpec::SimplePendulum(_) => "simple-pendulum",
            ModelSpec::DoublePendulum(_) => "double-pendulum",
            ModelSpec::Microgrid(_) => "microgrid",
            ModelSpec::Seir(_) => "seir",
            ModelSpec::ReactionDiffusion(_) => "reaction-diffusion",
        }
    }

    /// State dimension implied by the model and its constants.
    pub fn dim(&self) -> usize {
        match self {
            ModelSpec::SimplePendulum(_) => 2,
            ModelSpec::DoublePendulum(_) => 4,
            ModelSpec::Microgrid(net) => net.inertia.len(),
            ModelSpec::Seir(_) => 8,
            ModelSpec::ReactionDiffusion(grid) => grid.size * grid.size,
        }
    }

    /// Names of the random parameters, in the order [`ModelSpec::instantiate`] takes them.
    pub fn parameter_names(&self) -> Vec<String> {
        let names: Vec<String> = match self {
            ModelSpec::SimplePendulum(_) => ["g", "l", "b"].map(String::from).to_vec(),
            ModelSpec::DoublePendulum(_) => ["g", "l1", "l2", "m1", "m2", "b1", "b2"]
                .map(String::from)
                .to_vec(),
            ModelSpec::Microgrid(net) => (1..=net.inertia.len()).map(|i| format!("D{i}")).collect(),
            ModelSpec::Seir(_) => ["beta11", "beta22", "gamma1", "gamma2"]
                .map(String::from)
                .to_vec(),
            ModelSpec::ReactionDiffusion(_) => vec!["alpha".to_string()],
        };
        names
    }

    /// Checks the constants; on error returns the offending field (relative to the model
    /// table) and a message.
    pub fn validate(&self, dim: usize) -> Result<(), (String, String)> {
        match self {
            ModelSpec::SimplePendulum(c) => c.validate(),
            ModelSpec::DoublePendulum(_) => Ok(()),
            ModelSpec::Microgrid(net) => net.validate(dim),
            ModelSpec::Seir(c) => c.validate(),
            ModelSpec::ReactionDiffusion(g) => g.validate(),
        }
        .map_err(|(field, message)| (format!("{}.{field}", self.kind_name()), message))
    }

    /// Builds the vector field for one parameter vector (in [`ModelSpec::parameter_names`] order).
    ///
    /// # Panics
    /// If `params` has the wrong length; callers validate user input first.
    #[track_caller]
    pub fn instantiate(&self, params: &[f64]) -> Model {
        assert_eq!(
            params.len(),
            self.parameter_names().len(),
            "model `{}` takes {} parameters",
            self.kind_name(),
            self.parameter_names().len()
        );
        match self {
            ModelSpec::SimplePendulum(c) => Model::SimplePendulum(SimplePendulum::new(c, params)),
            ModelSpec::DoublePendulum(_) => Model::DoublePendulum(DoublePendulum::new(params)),
            ModelSpec::Microgrid(net) => Model::Microgrid(Microgrid::new(net, params)),
            ModelSpec::Seir(c) => Model::Seir(Seir::new(c, params)),
            ModelSpec::ReactionDiffusion(g) => {
                Model::ReactionDiffusion(ReactionDiffusion::new(g, params[0]))
            }
        }
    }

    /// Linear functionals `c . x` that the flow conserves (rows of length `dim`).
    ///
    /// The SEIR model conserves `S + E + I + R~` of each population; its origin is
    /// exponentially stable only on the manifold where these vanish.
    pub fn conserved_quantities(&self) -> Vec<Vec<f64>> {
        match self {
            ModelSpec::Seir(_) => (0..2)
                .map(|p| (0..8).map(|i| if i / 4 == p { 1.0 } else { 0.0 }).collect())
                .collect(),
            _ => Vec::new(),
        }
    }
}

impl VectorField for Model {
    fn dim(&self) -> usize {
        match self {
            Model::SimplePendulum(m) => m.dim(),
            Model::DoublePendulum(m) => m.dim(),
            Model::Microgrid(m) => m.dim(),
            Model::Seir(m) => m.dim(),
            Model::ReactionDiffusion(m) => m.dim(),
        }
    }

    #[inline]
    fn eval(&self, x: &[f64], dxdt: &mut [f64]) {
        match self {
            Model::SimplePendulum(m) => m.eval(x, dxdt),
            Model::DoublePendulum(m) => m.eval(x, dxdt),
            Model::Microgrid(m) => m.eval(x, dxdt),
            Model::Seir(m) => m.eval(x, dxdt),
            Model::ReactionDiffusion(m) => m.eval(x, dxdt),
        }
    }
}

/// `Err((field, message))` unless `v` is finite and strictly positive.
pub(crate) fn check_positive(field: &str, v: f64) -> Result<(), (String, String)> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err((
            field.to_string(),
            format!("must be a positive number, got {v}"),
        ))
    }
}
