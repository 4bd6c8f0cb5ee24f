//! LayerNorm's backward pass along rows, eight rows side by side.
//!
//! ```text
//! x^ = (x - mean) r,  r = 1 / sqrt(var + eps)      per row, var the biased variance
//! dgamma = sum_rows g x^,  dbeta = sum_rows g,  dx = r (g gamma - mean(g gamma) - x^ mean(g gamma x^))
//! ```
//!
//! Each row's sums add its features in order, as a loop over that row alone would (the same
//! bits), but [`ROWS`] rows at a time, one per vector lane.
//!
//! # Shapes
//! - x, grad, dx: rows of `gamma.len()` features
//! - gamma, dgamma, dbeta: `[features]`

use pulp::Arch;

/// LayerNorm's backward pass over rows of `gamma.len()` features: from the input `x`, the
/// scale `gamma` and the gradient `grad` at the output, the gradients at `x` (into `dx`), at
/// `gamma` and at the shift (summed over the rows into `dgamma`, `dbeta`, which start at zero).
///
/// ```text
/// x^ = (x - mean) r,  r = 1 / sqrt(var + eps)      per row, var the biased variance
/// dgamma = sum_rows g x^,  dbeta = sum_rows g,  dx = r (g gamma - mean(g gamma) - x^ mean(g gamma x^))
/// ```
#[track_caller]
pub(crate) fn backward(
    x: &[f32],
    gamma: &[f32],
    grad: &[f32],
    epsilon: f32,
    dx: &mut [f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
) {
    let n = gamma.len();
    if x.is_empty() && grad.is_empty() && dx.is_empty() {
        // No rows, or rows of no features: nothing to differentiate, the parameter gradients
        // stay zero.
        return;
    }
    assert!(
        n > 0 && x.len().is_multiple_of(n),
        "layer norm backward: {} values are not rows of {n}",
        x.len()
    );
    assert_eq!(
        x.len(),
        grad.len(),
        "layer norm backward: input and gradient lengths differ"
    );
    assert_eq!(
        x.len(),
        dx.len(),
        "layer norm backward: input and output lengths differ"
    );
    assert!(
        dgamma.len() == n && dbeta.len() == n,
        "layer norm backward: parameter gradients of {n}"
    );
    Arch::new().dispatch(LayerNormBackward {
        x,
        gamma,
        grad,
        epsilon,
        dx,
        dgamma,
        dbeta,
    });
}

simd_kernel! {
    struct LayerNormBackward<'a> {
        x: &'a [f32],
        gamma: &'a [f32],
        grad: &'a [f32],
        epsilon: f32,
        dx: &'a mut [f32],
        dgamma: &'a mut [f32],
        dbeta: &'a mut [f32],
    }
    {
        let n = gamma.len();
        let inv_n = 1.0 / n as f32;
        // Each row's sums add its features in order, as a loop over that row alone would
        // (the same bits), but ROWS rows at a time, one per vector lane (the block transposed
        // into `[feature, row]`): a row's additions depend on each other, and one row at a
        // time they ran one after the other, on one lane.
        let rows = x.len() / n;
        let mut x_t = vec![0.0f32; n * ROWS];
        let mut dxhat_t = vec![0.0f32; n * ROWS];
        for first in (0..rows).step_by(ROWS) {
            let count = ROWS.min(rows - first);
            if count < ROWS {
                // Lanes past the last row hold zeros, and are not written back.
                x_t.fill(0.0);
                dxhat_t.fill(0.0);
            }
            for l in 0..count {
                let at = (first + l) * n;
                for i in 0..n {
                    x_t[i * ROWS + l] = x[at + i];
                    dxhat_t[i * ROWS + l] = grad[at + i] * gamma[i];
                }
            }
            let stats = block_statistics(&x_t, &dxhat_t, n, inv_n, epsilon);
            for (l, stats) in stats.iter().enumerate().take(count) {
                let at = (first + l) * n;
                let (x, g, dx) = (&x[at..at + n], &grad[at..at + n], &mut dx[at..at + n]);
                for i in 0..n {
                    let xhat = (x[i] - stats.mean) * stats.r;
                    dgamma[i] += g[i] * xhat;
                    dbeta[i] += g[i];
                    dx[i] = stats.r
                        * (g[i] * gamma[i] - stats.mean_dxhat - xhat * stats.mean_dxhat_xhat);
                }
            }
        }
    }
}

/// Rows of a LayerNorm backward pass side by side, one per lane.
const ROWS: usize = 8;

/// What LayerNorm's backward pass needs of one row: its mean, `r = 1 / sqrt(var + eps)`, and
/// the means of `dxhat = g gamma` and of `dxhat x^` over its features.
#[derive(Clone, Copy, Debug, PartialEq)]
struct RowStatistics {
    mean: f32,
    r: f32,
    mean_dxhat: f32,
    mean_dxhat_xhat: f32,
}

/// [`RowStatistics`] of `ROWS` rows from their values and `dxhat` transposed (`[n, ROWS]`).
/// Each lane adds its row's terms in the order of the features, from the start values of
/// `Iterator::sum` (`-0.0`) and of the explicit sums (`0.0`), so every row gets the bits a
/// loop over that row alone gives.
#[inline(always)]
fn block_statistics(
    x_t: &[f32],
    dxhat_t: &[f32],
    n: usize,
    inv_n: f32,
    epsilon: f32,
) -> [RowStatistics; ROWS] {
    let lanes = |i: usize, of: &[f32]| -> [f32; ROWS] {
        of[i * ROWS..(i + 1) * ROWS]
            .try_into()
            .expect("ROWS values")
    };
    let mut sum = [-0.0f32; ROWS];
    for i in 0..n {
        let x = lanes(i, x_t);
        for l in 0..ROWS {
            sum[l] += x[l];
        }
    }
    let mean = sum.map(|s| s * inv_n);
    let mut squares = [-0.0f32; ROWS];
    for i in 0..n {
        let x = lanes(i, x_t);
        for l in 0..ROWS {
            let centred = x[l] - mean[l];
            squares[l] += centred * centred;
        }
    }
    let r = squares.map(|s| 1.0 / (s * inv_n + epsilon).sqrt());
    let (mut sum_dxhat, mut sum_dxhat_xhat) = ([0.0f32; ROWS], [0.0f32; ROWS]);
    for i in 0..n {
        let (x, dxhat) = (lanes(i, x_t), lanes(i, dxhat_t));
        for l in 0..ROWS {
            let xhat = (x[l] - mean[l]) * r[l];
            sum_dxhat[l] += dxhat[l];
            sum_dxhat_xhat[l] += dxhat[l] * xhat;
        }
    }
    std::array::from_fn(|l| RowStatistics {
        mean: mean[l],
        r: r[l],
        mean_dxhat: sum_dxhat[l] * inv_n,
        mean_dxhat_xhat: sum_dxhat_xhat[l] * inv_n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// LayerNorm's backward pass one row at a time, each sum a loop over the row: the bits
    /// the blocked kernel must reproduce.
    fn layer_norm_backward_row_by_row(
        x: &[f32],
        gamma: &[f32],
        grad: &[f32],
        epsilon: f32,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let n = gamma.len();
        let inv_n = 1.0 / n as f32;
        let (mut dx, mut dgamma, mut dbeta) = (vec![0.0; x.len()], vec![0.0; n], vec![0.0; n]);
        for ((x, g), dx) in x.chunks(n).zip(grad.chunks(n)).zip(dx.chunks_mut(n)) {
            let mean = x.iter().sum::<f32>() * inv_n;
            let var = x.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() * inv_n;
            let r = 1.0 / (var + epsilon).sqrt();
            let (mut sum_dxhat, mut sum_dxhat_xhat) = (0.0f32, 0.0f32);
            for i in 0..n {
                let xhat = (x[i] - mean) * r;
                let dxhat = g[i] * gamma[i];
                sum_dxhat += dxhat;
                sum_dxhat_xhat += dxhat * xhat;
                dgamma[i] += g[i] * xhat;
                dbeta[i] += g[i];
            }
            let (mean_dxhat, mean_dxhat_xhat) = (sum_dxhat * inv_n, sum_dxhat_xhat * inv_n);
            for i in 0..n {
                let xhat = (x[i] - mean) * r;
                dx[i] = r * (g[i] * gamma[i] - mean_dxhat - xhat * mean_dxhat_xhat);
            }
        }
        (dx, dgamma, dbeta)
    }

    #[test]
    fn the_blocked_layer_norm_backward_gives_the_bits_of_the_row_by_row_loop() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = |scale: f32| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * scale
        };
        // Row counts below, at and past a block of eight (lanes left empty), widths odd and
        // even, a row of zeros and one of negative zeros.
        for (rows, n) in [
            (1, 5),
            (7, 32),
            (8, 32),
            (9, 3),
            (17, 32),
            (33, 64),
            (16, 1),
        ] {
            let mut x: Vec<f32> = (0..rows * n).map(|_| next(6.0)).collect();
            x[..n].fill(0.0);
            if rows > 1 {
                x[n..2 * n].fill(-0.0);
            }
            let gamma: Vec<f32> = (0..n).map(|_| 1.0 + next(1.0)).collect();
            let grad: Vec<f32> = (0..rows * n).map(|_| next(2.0)).collect();
            let (mut dx, mut dgamma, mut dbeta) = (vec![0.0; rows * n], vec![0.0; n], vec![0.0; n]);
            backward(&x, &gamma, &grad, 1e-5, &mut dx, &mut dgamma, &mut dbeta);
            let want = layer_norm_backward_row_by_row(&x, &gamma, &grad, 1e-5);
            let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&dx), bits(&want.0), "dx, {rows} rows of {n}");
            assert_eq!(bits(&dgamma), bits(&want.1), "dgamma, {rows} rows of {n}");
            assert_eq!(bits(&dbeta), bits(&want.2), "dbeta, {rows} rows of {n}");
        }
    }

    #[test]
    fn the_layer_norm_backward_matches_central_differences_of_the_f64_layer_norm() {
        let (rows, n, epsilon) = (3, 6, 1e-5);
        let x: Vec<f32> = (0..rows * n)
            .map(|i| ((i * 7) % 13) as f32 * 0.37 - 2.0)
            .collect();
        let gamma: Vec<f32> = (0..n).map(|i| 0.5 + i as f32 * 0.3).collect();
        let beta: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 0.2).collect();
        let grad: Vec<f32> = (0..rows * n)
            .map(|i| ((i * 5) % 11) as f32 * 0.2 - 1.0)
            .collect();
        // L = sum g * LN(x; gamma, beta), in f64.
        let loss = |x: &[f64], gamma: &[f64], beta: &[f64]| -> f64 {
            let mut total = 0.0;
            for r in 0..rows {
                let row = &x[r * n..(r + 1) * n];
                let mean = row.iter().sum::<f64>() / n as f64;
                let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
                for i in 0..n {
                    let y = (row[i] - mean) / (var + epsilon as f64).sqrt() * gamma[i] + beta[i];
                    total += grad[r * n + i] as f64 * y;
                }
            }
            total
        };
        let to64 = |v: &[f32]| v.iter().map(|&v| v as f64).collect::<Vec<_>>();
        let (x64, gamma64, beta64) = (to64(&x), to64(&gamma), to64(&beta));
        let h = 1e-6;
        let difference = |which: usize, at: usize| {
            let mut args = [x64.clone(), gamma64.clone(), beta64.clone()];
            args[which][at] += h;
            let up = loss(&args[0], &args[1], &args[2]);
            args[which][at] -= 2.0 * h;
            let down = loss(&args[0], &args[1], &args[2]);
            (up - down) / (2.0 * h)
        };
        let (mut dx, mut dgamma, mut dbeta) = (vec![0.0; rows * n], vec![0.0; n], vec![0.0; n]);
        backward(&x, &gamma, &grad, epsilon, &mut dx, &mut dgamma, &mut dbeta);
        for (which, got) in [(0, &dx), (1, &dgamma), (2, &dbeta)] {
            for (at, &value) in got.iter().enumerate() {
                let want = difference(which, at);
                assert!(
                    (value as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()),
                    "gradient {which}[{at}]: {value} against {want}"
                );
            }
        }
    }
}
