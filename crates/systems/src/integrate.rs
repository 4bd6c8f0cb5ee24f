//! One sampling interval of the discrete map `x_{k+1} = f(x_k)`.
//!
//! With `h = dt / substeps`, each sample applies `substeps` steps of
//! - RK4: `k1 = F(y)`, `k2 = F(y + h/2 k1)`, `k3 = F(y + h/2 k2)`, `k4 = F(y + h k3)`,
//!   `y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4)` (global error `O(h^4)`);
//! - explicit Euler: `y <- y + h F(y)` (the paper's PDE map with `substeps = 1`).
//!
//! A [`Stepper`] owns its stage buffers, so stepping allocates nothing.

use crate::models::VectorField;
use crate::spec::{Discretisation, Scheme};

/// Integrator state: scheme, step length and scratch buffers for one dimension.
#[derive(Clone, Debug)]
pub struct Stepper {
    scheme: Scheme,
    h: f64,
    substeps: usize,
    k1: Vec<f64>,
    k2: Vec<f64>,
    k3: Vec<f64>,
    k4: Vec<f64>,
    stage: Vec<f64>,
}

impl Stepper {
    /// A stepper for states of dimension `dim`.
    pub fn new(discretisation: &Discretisation, dim: usize) -> Self {
        Self {
            scheme: discretisation.scheme,
            h: discretisation.dt / discretisation.substeps as f64,
            substeps: discretisation.substeps,
            k1: vec![0.0; dim],
            k2: vec![0.0; dim],
            k3: vec![0.0; dim],
            k4: vec![0.0; dim],
            stage: vec![0.0; dim],
        }
    }

    /// Writes `f(x)`, the state one sampling interval after `x`, into `out`.
    #[track_caller]
    pub fn step(&mut self, field: &impl VectorField, x: &[f64], out: &mut [f64]) {
        let d = self.k1.len();
        assert!(
            x.len() == d && out.len() == d,
            "state has length {} and {}, stepper expects {d}",
            x.len(),
            out.len()
        );
        out.copy_from_slice(x);
        let h = self.h;
        for _ in 0..self.substeps {
            match self.scheme {
                Scheme::Euler => {
                    field.eval(out, &mut self.k1);
                    for (y, k) in out.iter_mut().zip(&self.k1) {
                        *y += h * k;
                    }
                }
                Scheme::Rk4 => {
                    field.eval(out, &mut self.k1);
                    axpy_into(&mut self.stage, out, 0.5 * h, &self.k1);
                    field.eval(&self.stage, &mut self.k2);
                    axpy_into(&mut self.stage, out, 0.5 * h, &self.k2);
                    field.eval(&self.stage, &mut self.k3);
                    axpy_into(&mut self.stage, out, h, &self.k3);
                    field.eval(&self.stage, &mut self.k4);
                    let w = h / 6.0;
                    for ((((y, k1), k2), k3), k4) in out
                        .iter_mut()
                        .zip(&self.k1)
                        .zip(&self.k2)
                        .zip(&self.k3)
                        .zip(&self.k4)
                    {
                        *y += w * (k1 + 2.0 * (k2 + k3) + k4);
                    }
                }
            }
        }
    }
}

/// `dst = y + a * k`.
#[inline]
fn axpy_into(dst: &mut [f64], y: &[f64], a: f64, k: &[f64]) {
    for ((d, y), k) in dst.iter_mut().zip(y).zip(k) {
        *d = y + a * k;
    }
}
