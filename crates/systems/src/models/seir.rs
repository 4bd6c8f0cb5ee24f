//! Two interacting SEIR populations, shifted so the disease-free state is the origin.
//!
//! State `(S1, E1, I1, R~1, S2, E2, I2, R~2)` with `R~i = Ri - 1` (fractions of each
//! population, so `S + E + I + R~ = 0` on the physical manifold):
//! ```text
//! dS1/dt  = -b11 S1 I1 - b12 S1 I2 - v1 S1      dS2/dt  = -b22 S2 I2 - b21 S2 I1 - v2 S2
//! dE1/dt  =  b11 S1 I1 + b12 S1 I2 - sigma E1   dE2/dt  =  b22 S2 I2 + b21 S2 I1 - sigma E2
//! dI1/dt  =  sigma E1 - gamma1 I1               dI2/dt  =  sigma E2 - gamma2 I2
//! dR~1/dt =  gamma1 I1 + v1 S1                  dR~2/dt =  gamma2 I2 + v2 S2
//! ```
//! Random parameters `(b11, b22, gamma1, gamma2)`; `b12, b21, sigma, v1, v2` are constants.
//! The paper's first form drops the minus before `v2 S2`; its shifted form, used here, has it.

use serde::{Deserialize, Serialize};

use super::{VectorField, check_positive};

/// Constants of the SEIR model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeirConstants {
    /// Transmission from population 2 to population 1.
    pub beta12: f64,
    /// Transmission from population 1 to population 2.
    pub beta21: f64,
    /// Incubation rate (1 / incubation period).
    pub sigma: f64,
    /// Vaccination rate of population 1.
    pub v1: f64,
    /// Vaccination rate of population 2.
    pub v2: f64,
}

impl SeirConstants {
    pub(crate) fn validate(&self) -> Result<(), (String, String)> {
        for (f, v) in [("beta12", self.beta12), ("beta21", self.beta21)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err((f.into(), format!("must be >= 0, got {v}")));
            }
        }
        check_positive("sigma", self.sigma)?;
        check_positive("v1", self.v1)?;
        check_positive("v2", self.v2)
    }
}

/// SEIR with one parameter draw.
#[derive(Clone, Debug, PartialEq)]
pub struct Seir {
    /// Transmission matrix `[[b11, b12], [b21, b22]]`.
    pub transmission: [[f64; 2]; 2],
    /// Recovery rates.
    pub recovery: [f64; 2],
    /// Vaccination rates.
    pub vaccination: [f64; 2],
    /// Incubation rate.
    pub sigma: f64,
}

impl Seir {
    /// From constants and `[b11, b22, gamma1, gamma2]`.
    pub fn new(c: &SeirConstants, p: &[f64]) -> Self {
        Self {
            transmission: [[p[0], c.beta12], [c.beta21, p[1]]],
            recovery: [p[2], p[3]],
            vaccination: [c.v1, c.v2],
            sigma: c.sigma,
        }
    }
}

impl VectorField for Seir {
    fn dim(&self) -> usize {
        8
    }

    #[inline]
    fn eval(&self, x: &[f64], dxdt: &mut [f64]) {
        let infectious = [x[2], x[6]];
        for p in 0..2 {
            let o = 4 * p;
            let (s, e, i) = (x[o], x[o + 1], x[o + 2]);
            let force =
                self.transmission[p][0] * infectious[0] + self.transmission[p][1] * infectious[1];
            let infection = force * s;
            let vaccinated = self.vaccination[p] * s;
            dxdt[o] = -infection - vaccinated;
            dxdt[o + 1] = infection - self.sigma * e;
            dxdt[o + 2] = self.sigma * e - self.recovery[p] * i;
            dxdt[o + 3] = self.recovery[p] * i + vaccinated;
        }
    }
}
