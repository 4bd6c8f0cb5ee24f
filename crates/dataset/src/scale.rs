//! Per-coordinate scaling of states for learning.
//!
//! `x_scaled = x / s` with `s_k` the root mean square of coordinate `k` over a pool's states.
//! There is deliberately no shift: `0 / s = 0`, so the origin stays the equilibrium and
//! `f(0) = 0` holds in scaled coordinates too; the scaled map is `x -> f(s * x) / s`. Coordinates
//! that are identically zero keep `s = 1`.

use serde::{Deserialize, Serialize};

use crate::pool::TaskPool;

/// Per-coordinate scale factors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StateScale {
    /// `s_k > 0` for each coordinate.
    pub scale: Vec<f32>,
}

impl StateScale {
    /// No scaling.
    pub fn identity(dim: usize) -> Self {
        Self {
            scale: vec![1.0; dim],
        }
    }

    /// Root mean square of each coordinate over the pool's states.
    pub fn from_pool(pool: &TaskPool) -> Self {
        let d = pool.dim();
        let mut sums = vec![0f64; d];
        for x in pool.states().chunks_exact(d) {
            for (s, v) in sums.iter_mut().zip(x) {
                *s += (*v as f64) * (*v as f64);
            }
        }
        let count = (pool.states().len() / d) as f64;
        let scale = sums
            .iter()
            .map(|s| {
                let rms = (s / count).sqrt() as f32;
                if rms.is_finite() && rms > f32::MIN_POSITIVE {
                    rms
                } else {
                    1.0
                }
            })
            .collect();
        Self { scale }
    }

    /// Divides states `[.., d]` in place by the scale.
    pub fn apply(&self, values: &mut [f32]) {
        for x in values.chunks_exact_mut(self.scale.len()) {
            for (v, s) in x.iter_mut().zip(&self.scale) {
                *v /= s;
            }
        }
    }

    /// Multiplies scaled states `[.., d]` in place by the scale.
    pub fn invert(&self, values: &mut [f32]) {
        for x in values.chunks_exact_mut(self.scale.len()) {
            for (v, s) in x.iter_mut().zip(&self.scale) {
                *v *= s;
            }
        }
    }
}
