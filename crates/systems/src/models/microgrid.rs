//! Network of microgrids with angle-droop control, voltages held at their set points.
//!
//! With `x_i = delta_i - delta*_i`:
//! ```text
//! J_i dx_i/dt = -D_i x_i - (P_i(delta* + x) - P_i(delta*))
//! P_i(delta)  = E_i^2 G_ii + sum_{k != i} E_i E_k |Y_ik| cos(delta_i - delta_k - gamma_ik)
//! ```
//! `Y` is the bus admittance matrix of the line list (`y = 1 / Z` per line, `Y_ik = -y`,
//! `Y_ii = sum of y`, no shunts), `gamma_ik = arg(Y_ik)` and `G_ii = Re(Y_ii)`. Subtracting
//! `P(delta*)` makes the origin an equilibrium for any set point. Random parameters: the droop
//! coefficients `D_1..D_n`.

use serde::{Deserialize, Serialize};

use super::{VectorField, check_positive};

/// One line of the network: a series impedance `r + j x` between two buses (1-based).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Line {
    /// First bus (1-based).
    pub from: usize,
    /// Second bus (1-based).
    pub to: usize,
    /// Series resistance (p.u.).
    pub r: f64,
    /// Series reactance (p.u.).
    pub x: f64,
}

/// The network's fixed data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MicrogridNetwork {
    /// Tracking time constants `J_i` (one per microgrid; their number is the dimension).
    pub inertia: Vec<f64>,
    /// Angle set points `delta*_i` (rad).
    pub set_point_angles: Vec<f64>,
    /// Voltage magnitudes `E*_i` (p.u.).
    pub voltages: Vec<f64>,
    /// Lines of the network.
    pub lines: Vec<Line>,
}

/// Polar form of the admittance matrix: what the power-flow equations need.
#[derive(Clone, Debug, PartialEq)]
pub struct Admittance {
    /// `|Y_ik|`, row-major `n x n` (zero where no line).
    pub magnitude: Vec<f64>,
    /// `arg(Y_ik)`, row-major.
    pub angle: Vec<f64>,
    /// `Re(Y_ii)`.
    pub conductance: Vec<f64>,
}

impl MicrogridNetwork {
    pub(crate) fn validate(&self, dim: usize) -> Result<(), (String, String)> {
        for (field, len) in [
            ("set_point_angles", self.set_point_angles.len()),
            ("voltages", self.voltages.len()),
        ] {
            if len != dim {
                return Err((
                    field.into(),
                    format!("needs {dim} entries (one per microgrid), got {len}"),
                ));
            }
        }
        for (i, &j) in self.inertia.iter().enumerate() {
            check_positive(&format!("inertia[{i}]"), j)?;
        }
        for (i, &e) in self.voltages.iter().enumerate() {
            check_positive(&format!("voltages[{i}]"), e)?;
        }
        if let Some(i) = self.set_point_angles.iter().position(|a| !a.is_finite()) {
            return Err((format!("set_point_angles[{i}]"), "must be finite".into()));
        }
        for (i, line) in self.lines.iter().enumerate() {
            for (end, bus) in [("from", line.from), ("to", line.to)] {
                if bus == 0 || bus > dim {
                    return Err((
                        format!("lines[{i}].{end}"),
                        format!("is a 1-based bus number and must lie in 1..={dim}, got {bus}"),
                    ));
                }
            }
            if line.from == line.to {
                return Err((format!("lines[{i}]"), "connects a bus to itself".into()));
            }
            if !(line.r.is_finite()
                && line.x.is_finite()
                && line.r >= 0.0
                && line.r.hypot(line.x) > 0.0)
            {
                return Err((
                    format!("lines[{i}]"),
                    format!(
                        "needs r >= 0 and a non-zero impedance, got r = {}, x = {}",
                        line.r, line.x
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The bus admittance matrix in polar form.
    pub fn admittance(&self) -> Admittance {
        let n = self.inertia.len();
        // Rectangular Y first: y = 1 / (r + j x) = (r - j x) / (r^2 + x^2).
        let mut re = vec![0.0; n * n];
        let mut im = vec![0.0; n * n];
        for line in &self.lines {
            let (a, b) = (line.from - 1, line.to - 1);
            let z2 = line.r * line.r + line.x * line.x;
            let (g, s) = (line.r / z2, -line.x / z2);
            for (i, k) in [(a, b), (b, a)] {
                re[i * n + k] -= g;
                im[i * n + k] -= s;
                re[i * n + i] += g;
                im[i * n + i] += s;
            }
        }
        let magnitude = re.iter().zip(&im).map(|(r, i)| r.hypot(*i)).collect();
        let angle = re.iter().zip(&im).map(|(r, i)| i.atan2(*r)).collect();
        let conductance = (0..n).map(|i| re[i * n + i]).collect();
        Admittance {
            magnitude,
            angle,
            conductance,
        }
    }
}

/// The network with one draw of droop coefficients.
#[derive(Clone, Debug, PartialEq)]
pub struct Microgrid {
    inertia: Vec<f64>,
    droop: Vec<f64>,
    set_point: Vec<f64>,
    voltages: Vec<f64>,
    admittance: Admittance,
    /// `P_i(delta*)`.
    set_point_power: Vec<f64>,
}

impl Microgrid {
    /// From the network and droop coefficients `[D_1, .., D_n]`.
    pub fn new(net: &MicrogridNetwork, droop: &[f64]) -> Self {
        let mut grid = Self {
            inertia: net.inertia.clone(),
            droop: droop.to_vec(),
            set_point: net.set_point_angles.clone(),
            voltages: net.voltages.clone(),
            admittance: net.admittance(),
            set_point_power: Vec::new(),
        };
        grid.set_point_power = (0..grid.inertia.len())
            .map(|i| grid.power(i, &grid.set_point, None))
            .collect();
        grid
    }

    /// Active power injection `P_i` at angles `base + offset`.
    #[inline]
    fn power(&self, i: usize, base: &[f64], offset: Option<&[f64]>) -> f64 {
        let n = self.inertia.len();
        let angle = |k: usize| base[k] + offset.map_or(0.0, |o| o[k]);
        let (e, y) = (&self.voltages, &self.admittance);
        let di = angle(i);
        let mut p = e[i] * e[i] * y.conductance[i];
        for k in (0..n).filter(|&k| k != i) {
            let mag = y.magnitude[i * n + k];
            if mag != 0.0 {
                p += e[i] * e[k] * mag * (di - angle(k) - y.angle[i * n + k]).cos();
            }
        }
        p
    }
}

impl VectorField for Microgrid {
    fn dim(&self) -> usize {
        self.inertia.len()
    }

    #[inline]
    fn eval(&self, x: &[f64], dxdt: &mut [f64]) {
        for i in 0..self.inertia.len() {
            let delta_p = self.power(i, &self.set_point, Some(x)) - self.set_point_power[i];
            dxdt[i] = (-self.droop[i] * x[i] - delta_p) / self.inertia[i];
        }
    }
}
