//! Double (two-link) damped pendulum, as the paper writes it.
//!
//! State `x = (theta1, dtheta1/dt, theta2, dtheta2/dt)`, `Delta = x1 - x3`,
//! `den = 2 m1 + m2 - m2 cos(2 x1 - 2 x3)`:
//! ```text
//! dx1/dt = x2
//! dx2/dt = [-g (2 m1 + m2) sin x1 - m2 g sin(x1 - 2 x3)
//!           - 2 sin(Delta) m2 (x4^2 l2 + x2^2 l1 cos Delta)] / (l1 den) - b1 x2
//! dx3/dt = x4
//! dx4/dt = [2 sin(Delta) (x2^2 l1 (m1 + m2) + g (m1 + m2) cos x1 + x4^2 l2 m2 cos Delta)]
//!          / (l2 den) - b2 x4
//! ```
//! Random parameters `(g, l1, l2, m1, m2, b1, b2)`. The damping acts directly on the angular
//! accelerations (`- b x`), not through `b / (m l^2)` as for the simple pendulum.

use serde::{Deserialize, Serialize};

use super::VectorField;

/// The double pendulum has no constants beyond its random parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoublePendulumConstants {}

/// The double pendulum with one parameter draw.
#[derive(Clone, Debug, PartialEq)]
pub struct DoublePendulum {
    /// Gravity.
    pub g: f64,
    /// Length of the first link.
    pub l1: f64,
    /// Length of the second link.
    pub l2: f64,
    /// First mass.
    pub m1: f64,
    /// Second mass.
    pub m2: f64,
    /// Damping of the first joint.
    pub b1: f64,
    /// Damping of the second joint.
    pub b2: f64,
}

impl DoublePendulum {
    /// From `[g, l1, l2, m1, m2, b1, b2]`.
    pub fn new(p: &[f64]) -> Self {
        Self {
            g: p[0],
            l1: p[1],
            l2: p[2],
            m1: p[3],
            m2: p[4],
            b1: p[5],
            b2: p[6],
        }
    }
}

impl VectorField for DoublePendulum {
    fn dim(&self) -> usize {
        4
    }

    #[inline]
    fn eval(&self, x: &[f64], dxdt: &mut [f64]) {
        let Self {
            g,
            l1,
            l2,
            m1,
            m2,
            b1,
            b2,
        } = *self;
        let (x1, x2, x3, x4) = (x[0], x[1], x[2], x[3]);
        let delta = x1 - x3;
        let (sin_d, cos_d) = delta.sin_cos();
        let den = 2.0 * m1 + m2 - m2 * (2.0 * delta).cos();
        dxdt[0] = x2;
        dxdt[1] = (-g * (2.0 * m1 + m2) * x1.sin()
            - m2 * g * (x1 - 2.0 * x3).sin()
            - 2.0 * sin_d * m2 * (x4 * x4 * l2 + x2 * x2 * l1 * cos_d))
            / (l1 * den)
            - b1 * x2;
        dxdt[2] = x4;
        dxdt[3] = 2.0
            * sin_d
            * (x2 * x2 * l1 * (m1 + m2) + g * (m1 + m2) * x1.cos() + x4 * x4 * l2 * m2 * cos_d)
            / (l2 * den)
            - b2 * x4;
    }
}
