//! Stable linear least squares.
//!
//! Given pairs `(x_j, y_j)`, `j = 1..n`, of dimension `d`, with `X = [x_1 .. x_n]` and
//! `Y = [y_1 .. y_n]` (`d x n`):
//! ```text
//! minimise  f(A) = sum_j |A x_j - y_j|^2 = |A X - Y|_F^2   subject to  |A|_2 <= r = 1 - eta
//! ```
//! The problem is convex (a convex quadratic over a norm ball). With `G = X X^T` and
//! `C = Y X^T`, `grad f(A) = 2 (A G - C)`, which is Lipschitz with `L = 2 lambda_max(G)`.
//!
//! 1. Least squares: `A_ls = C G^+` (the minimum-norm solution where `G` is singular). If
//!    `|A_ls|_2 <= r` it is optimal.
//! 2. Otherwise accelerated projected gradient (FISTA with restarts) from the projection of
//!    `A_ls`; the projection onto `{|A|_2 <= r}` clips the singular values at `r`.
//!    (It clips at `r (1 - 1e-12)`, so the reported norm never exceeds `r` through rounding.)
//! 3. Stopping is on a certificate, not an iteration count: for feasible `A` the Frank-Wolfe
//!    duality gap `gap(A) = <grad f(A), A> + r |grad f(A)|_*` (`|.|_*` the nuclear norm, the
//!    dual of the spectral norm) bounds `f(A) - f*` from above. The solver stops when
//!    `gap <= tolerance * max(f(A), f_scale)`, `f_scale = |Y|_F^2`.

use faer::Mat;
use serde::Serialize;

/// Settings of the solver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StableLinearConfig {
    /// Margin: the constraint is `|A|_2 <= 1 - eta`, `0 <= eta < 1`.
    pub eta: f64,
    /// Relative duality-gap tolerance.
    pub tolerance: f64,
    /// Safety cap on iterations; reaching it is reported, not hidden.
    pub max_iterations: usize,
}

impl Default for StableLinearConfig {
    fn default() -> Self {
        Self {
            eta: 0.01,
            tolerance: 1e-10,
            max_iterations: 100_000,
        }
    }
}

/// The fitted map and the evidence that it is optimal.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StableLinear {
    /// `A`, row-major `[d, d]`.
    pub matrix: Vec<f64>,
    /// State dimension.
    pub dim: usize,
    /// `|A|_2`.
    pub spectral_norm: f64,
    /// The bound `1 - eta`.
    pub norm_bound: f64,
    /// `f(A) = sum_j |A x_j - y_j|^2`.
    pub objective: f64,
    /// Certified upper bound on `f(A) - f*`.
    pub duality_gap: f64,
    /// Whether the constraint is active (the unconstrained fit was not stable enough).
    pub constrained: bool,
    /// Projected-gradient iterations (0 when least squares was already feasible).
    pub iterations: usize,
    /// Rank of `X X^T` (below `d`: rank-deficient data, minimum-norm answer).
    pub rank: usize,
    /// Whether the gap met the tolerance.
    pub converged: bool,
}

impl StableLinear {
    /// `A x` for one state.
    #[track_caller]
    pub fn apply(&self, x: &[f64]) -> Vec<f64> {
        assert_eq!(
            x.len(),
            self.dim,
            "state has length {}, the map has dimension {}",
            x.len(),
            self.dim
        );
        (0..self.dim)
            .map(|i| {
                (0..self.dim)
                    .map(|k| self.matrix[i * self.dim + k] * x[k])
                    .sum()
            })
            .collect()
    }
}

/// Data the solver cannot use.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum StableLinearError {
    /// No pairs at all.
    #[error("no state/next-state pairs given")]
    Empty,
    /// Buffers whose lengths do not fit `[n, d]`.
    #[error(
        "states ({states} values) and next states ({next_states} values) do not both hold n pairs of dimension {dim}"
    )]
    Shape {
        /// Length of the states buffer.
        states: usize,
        /// Length of the next-states buffer.
        next_states: usize,
        /// Dimension.
        dim: usize,
    },
    /// NaN or infinity in the data.
    #[error("pair {pair}, coordinate {coordinate} is not finite ({value})")]
    NonFinite {
        /// Pair index.
        pair: usize,
        /// Coordinate (`0..d` state, `d..2d` next state).
        coordinate: usize,
        /// The value.
        value: f64,
    },
    /// `eta` outside `[0, 1)`.
    #[error("eta must lie in [0, 1), got {0}")]
    Eta(f64),
    /// All states are zero: nothing to fit.
    #[error("every state is zero, so no linear map is determined")]
    ZeroStates,
}

/// Fits `A` with `|A|_2 <= 1 - eta` to pairs `states[j] -> next_states[j]` (both `[n, d]`).
///
/// ```
/// use lilad_baselines::{StableLinearConfig, fit_stable_linear};
///
/// // Pairs of x -> 2 x in one dimension: the best map within |A| <= 0.99 is 0.99.
/// let states = [1.0, -0.5, 0.25];
/// let next_states = [2.0, -1.0, 0.5];
/// let fit = fit_stable_linear(&states, &next_states, 1, &StableLinearConfig::default()).unwrap();
/// assert!(fit.constrained && fit.converged);
/// assert!((fit.matrix[0] - 0.99).abs() < 1e-9 && fit.spectral_norm <= fit.norm_bound);
/// ```
pub fn fit_stable_linear(
    states: &[f64],
    next_states: &[f64],
    dim: usize,
    config: &StableLinearConfig,
) -> Result<StableLinear, StableLinearError> {
    if !(0.0..1.0).contains(&config.eta) {
        return Err(StableLinearError::Eta(config.eta));
    }
    if dim == 0 || states.len() != next_states.len() || !states.len().is_multiple_of(dim) {
        return Err(StableLinearError::Shape {
            states: states.len(),
            next_states: next_states.len(),
            dim,
        });
    }
    let n = states.len() / dim;
    if n == 0 {
        return Err(StableLinearError::Empty);
    }
    for (offset, values) in [(0, states), (dim, next_states)] {
        if let Some(k) = values.iter().position(|v| !v.is_finite()) {
            return Err(StableLinearError::NonFinite {
                pair: k / dim,
                coordinate: offset + k % dim,
                value: values[k],
            });
        }
    }
    let x = Mat::<f64>::from_fn(dim, n, |i, j| states[j * dim + i]);
    let y = Mat::<f64>::from_fn(dim, n, |i, j| next_states[j * dim + i]);
    let gram = &x * x.transpose();
    let cross = &y * x.transpose();
    let f_scale = y.squared_norm_l2();
    let objective = |a: &Mat<f64>| (a * &x - &y).squared_norm_l2();

    let svd = gram.svd().expect("SVD of a finite symmetric matrix");
    let sing: Vec<f64> = svd.S().column_vector().iter().copied().collect();
    let largest = sing[0];
    if largest == 0.0 {
        return Err(StableLinearError::ZeroStates);
    }
    // Singular values below this are rounding noise of a rank-deficient G.
    let cutoff = largest * (dim as f64) * f64::EPSILON * 16.0;
    let rank = sing.iter().filter(|&&s| s > cutoff).count();
    let g_pinv = {
        let (u, v) = (svd.U(), svd.V());
        Mat::<f64>::from_fn(dim, dim, |i, j| {
            (0..rank).map(|k| v[(i, k)] * u[(j, k)] / sing[k]).sum()
        })
    };
    let a_ls = &cross * &g_pinv;
    let r = 1.0 - config.eta;
    let gradient = |a: &Mat<f64>| 2.0 * (a * &gram - &cross);
    let gap = |a: &Mat<f64>| {
        let g = gradient(a);
        let inner: f64 = (0..dim)
            .flat_map(|i| (0..dim).map(move |j| (i, j)))
            .map(|(i, j)| g[(i, j)] * a[(i, j)])
            .sum();
        let nuclear: f64 = g.singular_values().expect("SVD").iter().sum();
        (inner + r * nuclear).max(0.0)
    };
    let finish =
        |a: Mat<f64>, constrained: bool, iterations: usize, gap_value: f64, converged: bool| {
            StableLinear {
                matrix: (0..dim)
                    .flat_map(|i| (0..dim).map(move |j| (i, j)))
                    .map(|(i, j)| a[(i, j)])
                    .collect(),
                dim,
                spectral_norm: spectral_norm(&a),
                norm_bound: r,
                objective: objective(&a),
                duality_gap: gap_value,
                constrained,
                iterations,
                rank,
                converged,
            }
        };

    if spectral_norm(&a_ls) <= r {
        // Unconstrained optimum is feasible: its gradient is zero on the data's span.
        let g = gap(&a_ls);
        let converged = g <= config.tolerance * f_scale.max(objective(&a_ls));
        return Ok(finish(a_ls, false, 0, g, converged));
    }

    let step = 1.0 / (2.0 * largest);
    // Project a hair inside the ball so rounding in the SVD never reports |A|_2 > r.
    let r_inner = r * (1.0 - 1e-12);
    let mut a = project(&a_ls, r_inner);
    let mut momentum_point = a.clone();
    let mut t = 1.0f64;
    let mut f_prev = objective(&a);
    for iteration in 1..=config.max_iterations {
        let next = project(
            &(&momentum_point - step * gradient(&momentum_point)),
            r_inner,
        );
        let f_next = objective(&next);
        // Restart the momentum when the objective goes up (keeps FISTA monotone in practice).
        let t_next = if f_next > f_prev {
            1.0
        } else {
            0.5 * (1.0 + (1.0 + 4.0 * t * t).sqrt())
        };
        momentum_point = if f_next > f_prev {
            next.clone()
        } else {
            &next + ((t - 1.0) / t_next) * (&next - &a)
        };
        t = t_next;
        a = next;
        f_prev = f_next;
        // The gap needs an SVD: check it every few iterations.
        if iteration % 10 == 0 || iteration == config.max_iterations {
            let g = gap(&a);
            if g <= config.tolerance * f_scale.max(f_next) {
                return Ok(finish(a, true, iteration, g, true));
            }
        }
    }
    let g = gap(&a);
    Ok(finish(a, true, config.max_iterations, g, false))
}

/// `|A|_2`, the largest singular value.
fn spectral_norm(a: &Mat<f64>) -> f64 {
    a.singular_values().expect("SVD of a finite matrix")[0]
}

/// The nearest matrix with `|A|_2 <= r` in Frobenius norm: singular values clipped at `r`.
///
/// `P(i, j) = sum_k (u(i, k) s_k) v(j, k)`, each sum taken over `k = 0..d` in order, so the
/// result is that of the plain triple loop bit for bit; the loop runs over `j` innermost, on
/// contiguous copies, where it vectorises (this is most of a constrained fit's time).
fn project(a: &Mat<f64>, r: f64) -> Mat<f64> {
    let svd = a.svd().expect("SVD of a finite matrix");
    let (u, v) = (svd.U(), svd.V());
    let s: Vec<f64> = svd.S().column_vector().iter().map(|&s| s.min(r)).collect();
    let d = a.nrows();
    // `v_cols[k d + j] = v(j, k)`: column `k` of `V`.
    let v_cols: Vec<f64> = (0..d)
        .flat_map(|k| (0..d).map(move |j| v[(j, k)]))
        .collect();
    let mut rows = vec![0.0f64; d * d];
    for (i, row) in rows.chunks_exact_mut(d).enumerate() {
        for (k, v_col) in v_cols.chunks_exact(d).enumerate() {
            let us = u[(i, k)] * s[k];
            if k == 0 {
                // The first term as it is: a sum that starts from `-0.0`, as `Iterator::sum`'s.
                row.iter_mut().zip(v_col).for_each(|(p, &v)| *p = us * v);
            } else {
                row.iter_mut().zip(v_col).for_each(|(p, &v)| *p += us * v);
            }
        }
    }
    Mat::<f64>::from_fn(d, d, |i, j| rows[i * d + j])
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The clipped reconstruction written as the formula reads, the sums over `k` in order.
    fn project_reference(a: &Mat<f64>, r: f64) -> Mat<f64> {
        let svd = a.svd().unwrap();
        let (u, v) = (svd.U(), svd.V());
        let s: Vec<f64> = svd.S().column_vector().iter().map(|&s| s.min(r)).collect();
        let d = a.nrows();
        Mat::<f64>::from_fn(d, d, |i, j| {
            (0..d).map(|k| u[(i, k)] * s[k] * v[(j, k)]).sum()
        })
    }

    #[test]
    fn the_projection_is_the_formula_bit_for_bit_and_inside_the_ball() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for d in [1, 2, 3, 7, 16, 33] {
            let a = Mat::<f64>::from_fn(d, d, |_, _| rng.random_range(-2.0..2.0));
            for r in [0.01, 0.5, 0.99, 1e3] {
                let (got, want) = (project(&a, r), project_reference(&a, r));
                for i in 0..d {
                    for j in 0..d {
                        assert_eq!(
                            got[(i, j)].to_bits(),
                            want[(i, j)].to_bits(),
                            "d {d}, r {r}"
                        );
                    }
                }
                assert!(spectral_norm(&got) <= r * (1.0 + 1e-12), "d {d}, r {r}");
            }
        }
    }
}
