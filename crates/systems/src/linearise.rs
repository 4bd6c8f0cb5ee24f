//! Linearisation of the discrete map at the origin.
//!
//! `J = D f(0)` is computed by central differences of the integrated map,
//! `J e_j ~ (f(h e_j) - f(-h e_j)) / (2 h)`, with truncation error `O(h^2)`. Its spectral
//! radius `rho` bounds how fast trajectories near the origin can decay: a Lyapunov function
//! with `V >= eps |x|^2` and `V(f(x)) <= beta V(x)` needs `rho^2 <= beta`.
//!
//! Where the flow conserves linear quantities `C x` (SEIR), the origin is stable only on the
//! invariant subspace `C x = 0`; there `rho` is that of `Q^T J Q` with `Q` an orthonormal basis
//! of the null space of `C` (the subspace is invariant, so `J Q = Q (Q^T J Q)`).

use faer::Mat;

use crate::task::Task;

/// Central-difference step: balances truncation (`h^2`) against rounding (`eps / h`).
const STEP: f64 = 1e-5;

/// `D f(0)`, row-major `[d, d]` (`J[i * d + j] = d f_i / d x_j`).
pub fn discrete_jacobian_at_origin(task: &Task) -> Vec<f64> {
    let d = task.dim();
    let mut stepper = task.stepper();
    let mut jac = vec![0.0; d * d];
    let (mut plus, mut minus) = (vec![0.0; d], vec![0.0; d]);
    let mut probe = vec![0.0; d];
    for j in 0..d {
        probe[j] = STEP;
        stepper.step(&task.model, &probe, &mut plus);
        probe[j] = -STEP;
        stepper.step(&task.model, &probe, &mut minus);
        probe[j] = 0.0;
        for i in 0..d {
            jac[i * d + j] = (plus[i] - minus[i]) / (2.0 * STEP);
        }
    }
    jac
}

/// Spectral radius `max |lambda|` of a square matrix, row-major `[d, d]`.
#[track_caller]
pub fn spectral_radius(matrix: &[f64], d: usize) -> f64 {
    assert_eq!(matrix.len(), d * d, "a [d, d] matrix");
    let m = Mat::<f64>::from_fn(d, d, |r, c| matrix[r * d + c]);
    m.eigenvalues()
        .expect("eigenvalues of a finite matrix")
        .iter()
        .map(|l| l.norm())
        .fold(0.0, f64::max)
}

/// The least-squares linear map `A` with `y_j ~ A x_j` for pairs `[n, d]` row-major: the `A`
/// minimising `sum_j |y_j - A x_j|^2`, returned row-major `[d, d]` (minimum-norm where the
/// states do not span `R^d`). No intercept: the origin is the equilibrium, `f(0) = 0`.
#[track_caller]
pub fn fit_linear_map(states: &[f64], next_states: &[f64], d: usize) -> Vec<f64> {
    assert!(
        d > 0 && states.len() == next_states.len() && states.len().is_multiple_of(d),
        "pairs of [n, d] states"
    );
    let n = states.len() / d;
    let x = Mat::<f64>::from_fn(n, d, |r, c| states[r * d + c]);
    let y = Mat::<f64>::from_fn(n, d, |r, c| next_states[r * d + c]);
    // Y = X A^T in the least-squares sense: A^T = pinv(X) Y, through the SVD of X.
    let svd = x.thin_svd().expect("SVD of a finite matrix");
    let (u, sigma, v) = (svd.U(), svd.S().column_vector(), svd.V());
    let cutoff = sigma.iter().copied().fold(0.0, f64::max) * f64::EPSILON * n.max(d) as f64;
    let uty = u.transpose() * &y;
    let at = Mat::<f64>::from_fn(d, d, |r, c| {
        (0..sigma.nrows())
            .filter(|&k| sigma[k] > cutoff)
            .map(|k| v[(r, k)] * uty[(k, c)] / sigma[k])
            .sum()
    });
    let mut a = vec![0.0; d * d];
    for r in 0..d {
        for c in 0..d {
            a[r * d + c] = at[(c, r)];
        }
    }
    a
}

/// Spectral radius of `D f(0)`, restricted to the conserved-quantity subspace where there is one.
pub fn spectral_radius_at_origin(task: &Task) -> f64 {
    let d = task.dim();
    let jac = discrete_jacobian_at_origin(task);
    let j = Mat::<f64>::from_fn(d, d, |r, c| jac[r * d + c]);
    let restricted = if task.conserved.is_empty() {
        j
    } else {
        let q = null_space_basis(&task.conserved, d);
        q.transpose() * &j * &q
    };
    let n = restricted.nrows();
    let values: Vec<f64> = (0..n * n).map(|k| restricted[(k / n, k % n)]).collect();
    spectral_radius(&values, n)
}

/// Orthonormal basis (columns) of `{x : C x = 0}` for the rows `C` (assumed independent).
fn null_space_basis(rows: &[Vec<f64>], d: usize) -> Mat<f64> {
    let k = rows.len();
    // The last d - k right singular vectors of C span its null space.
    let c = Mat::<f64>::from_fn(k, d, |r, col| rows[r][col]);
    // Pad C to a square matrix so the SVD returns a full V.
    let padded = Mat::<f64>::from_fn(d, d, |r, col| if r < k { c[(r, col)] } else { 0.0 });
    let svd = padded.svd().expect("SVD of a finite matrix");
    let v = svd.V();
    Mat::<f64>::from_fn(d, d - k, |r, col| v[(r, k + col)])
}
