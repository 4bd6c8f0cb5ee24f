//! Reaction-diffusion surrogate on an `n x n` grid with zero Dirichlet boundary.
//!
//! ```text
//! du/dt = alpha L u + f_r(u),   f_r(u) = -u (1 + u^2)  (element-wise)
//! (L u)_{r,c} = (u_{r+1,c} + u_{r-1,c} + u_{r,c+1} + u_{r,c-1} - 4 u_{r,c}) / dx^2
//! ```
//! with `u = 0` outside the grid, states ordered row-major (`index = r * n + c`, the paper's
//! `x_{1,1}, x_{1,2}, ...`). The paper writes `alpha grad U`; the discrete operator it names is
//! the Laplacian, used here. `L` is symmetric negative definite, so the origin is the unique
//! equilibrium. The paper's discrete map is one explicit Euler step of this field.

use serde::{Deserialize, Serialize};

use super::{VectorField, check_positive};

/// Grid constants.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConstants {
    /// Nodes per side (`n`); the state dimension is `n^2`.
    pub size: usize,
    /// Grid spacing.
    pub spacing: f64,
}

impl GridConstants {
    pub(crate) fn validate(&self) -> Result<(), (String, String)> {
        if self.size < 2 {
            return Err((
                "size".into(),
                format!("must be at least 2, got {}", self.size),
            ));
        }
        check_positive("spacing", self.spacing)
    }
}

/// The PDE surrogate with one diffusion coefficient.
#[derive(Clone, Debug, PartialEq)]
pub struct ReactionDiffusion {
    /// Nodes per side.
    pub size: usize,
    /// `alpha / dx^2`: the stencil weight.
    pub diffusion: f64,
}

impl ReactionDiffusion {
    /// From grid constants and the diffusion coefficient `alpha`.
    pub fn new(g: &GridConstants, alpha: f64) -> Self {
        Self {
            size: g.size,
            diffusion: alpha / (g.spacing * g.spacing),
        }
    }

    /// The dense `n^2 x n^2` discrete Laplacian `L` (row-major), for tests and analysis.
    pub fn laplacian_matrix(size: usize, spacing: f64) -> Vec<f64> {
        let d = size * size;
        let w = 1.0 / (spacing * spacing);
        let mut l = vec![0.0; d * d];
        for r in 0..size {
            for c in 0..size {
                let i = r * size + c;
                l[i * d + i] = -4.0 * w;
                let mut link = |rr: usize, cc: usize| l[i * d + rr * size + cc] = w;
                if r > 0 {
                    link(r - 1, c);
                }
                if r + 1 < size {
                    link(r + 1, c);
                }
                if c > 0 {
                    link(r, c - 1);
                }
                if c + 1 < size {
                    link(r, c + 1);
                }
            }
        }
        l
    }
}

impl VectorField for ReactionDiffusion {
    fn dim(&self) -> usize {
        self.size * self.size
    }

    #[inline]
    fn eval(&self, u: &[f64], dudt: &mut [f64]) {
        let n = self.size;
        for r in 0..n {
            for c in 0..n {
                let i = r * n + c;
                let up = if r > 0 { u[i - n] } else { 0.0 };
                let down = if r + 1 < n { u[i + n] } else { 0.0 };
                let left = if c > 0 { u[i - 1] } else { 0.0 };
                let right = if c + 1 < n { u[i + 1] } else { 0.0 };
                let ui = u[i];
                let laplacian = up + down + left + right - 4.0 * ui;
                dudt[i] = self.diffusion * laplacian - ui * (1.0 + ui * ui);
            }
        }
    }
}
