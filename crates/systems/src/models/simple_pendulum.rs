//! Simple (one-link) damped pendulum.
//!
//! ```text
//! dx1/dt = x2
//! dx2/dt = -(g / l) sin(x1) - b / (m l^2) x2
//! ```
//! with `x1 = theta` (angle from the hanging-down equilibrium) and `x2 = dtheta/dt`.
//! Random parameters `(g, l, b)`; the mass `m` is a constant (1 in the paper).

use serde::{Deserialize, Serialize};

use super::{VectorField, check_positive};

/// Constants of the simple pendulum.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PendulumConstants {
    /// Point mass `m`.
    pub mass: f64,
}

impl PendulumConstants {
    pub(crate) fn validate(&self) -> Result<(), (String, String)> {
        check_positive("mass", self.mass)
    }
}

/// The pendulum with one parameter draw.
#[derive(Clone, Debug, PartialEq)]
pub struct SimplePendulum {
    /// `g / l`.
    pub stiffness: f64,
    /// `b / (m l^2)`.
    pub damping: f64,
}

impl SimplePendulum {
    /// From constants and `[g, l, b]`.
    pub fn new(c: &PendulumConstants, params: &[f64]) -> Self {
        let (g, l, b) = (params[0], params[1], params[2]);
        Self {
            stiffness: g / l,
            damping: b / (c.mass * l * l),
        }
    }
}

impl VectorField for SimplePendulum {
    fn dim(&self) -> usize {
        2
    }

    #[inline]
    fn eval(&self, x: &[f64], dxdt: &mut [f64]) {
        dxdt[0] = x[1];
        dxdt[1] = -self.stiffness * x[0].sin() - self.damping * x[1];
    }
}
