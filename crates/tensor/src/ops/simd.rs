//! The fused kernels' `f32` loops, compiled for the CPU's vector extensions.
//!
//! ```text
//! erf(x)   ~ x P(x^2) / Q(x^2)       |x| clamped to 4 (erf(4) rounds to 1 in f32)
//! exp(x)   = 2^n e^r,  n = round(x / ln 2),  r = x - n ln 2,  e^r a degree-6 polynomial
//! gelu(x)  = x Phi(x),                Phi(x) = (1 + erf(x / sqrt 2)) / 2
//! gelu'(x) = Phi(x) + x phi(x),       phi(x) = exp(-x^2 / 2) / sqrt(2 pi)
//! softmax'(y, g)_i = y_i (g_i - sum_k g_k y_k)        along a row
//! LayerNorm's backward pass along a row, eight rows side by side (see [`layer_norm_backward`])
//! Adam after its first step (see [`adam_step`])
//! ```
//!
//! Branch-free, so that the loops vectorise: [`pulp::Arch::dispatch`] runs each one compiled for
//! the widest extensions the CPU has (AVX2 and FMA on x86-64), chosen at run time. Each loop is
//! the body of a [`pulp::WithSimd`] implementation (`simd_kernel!`), which `dispatch` inlines
//! into a function compiled with those extensions. burn's own
//! `f32` GELU calls a scalar `erf` and `exp` per element, forward and backward; on the quick
//! profile's LILAD step they were a fifth of the time (docs/notes/2026-12-18-performance-history.md).
//!
//! The `erf` is the rational approximation of Eigen and XLA, within `4e-7` of `erf` over the
//! line in `f32` arithmetic (the worst near `|x| = 3.9`, where the quotient's rounding shows;
//! `libm`'s `erff`, which burn calls, is within one unit in the last place, `6e-8` near `+-1`),
//! so `Phi` is within `2e-7` and `gelu(x)` within `2e-7 |x|`.
//! The `exp` is
//! Cephes' `expf` reduction and polynomial. Inputs below `-87` give `exp(-87)` instead of a
//! smaller number or zero, so the GELU derivative is exact to `f32` there too (it is `x phi(x)`
//! with `phi` below `1e-37`).
//!
//! # Shapes
//! Every kernel takes equal-length slices: element `i` of the output from element `i` of the
//! inputs, or for the softmax backward, rows of `row_len` elements.

use pulp::Arch;

/// `1 / sqrt(2)`.
const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// `1 / sqrt(2 pi)`.
const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

/// `erf(x)`, `x P(x^2) / Q(x^2)`, and `sign(x)` from `|x| = 3.92` on, where `erf` rounds to
/// `+-1` in `f32` (the quotient's own rounding leaves it a few units short of that).
#[inline(always)]
fn erf(x: f32) -> f32 {
    let ratio = rational_erf(x.clamp(-4.0, 4.0));
    if x.abs() >= 3.92 {
        1.0f32.copysign(x)
    } else {
        ratio
    }
}

/// The rational approximation itself.
#[inline(always)]
fn rational_erf(x: f32) -> f32 {
    let x2 = x * x;
    let mut p = -2.726_142_3e-10_f32;
    p = p * x2 + 2.770_681_4e-8;
    p = p * x2 + -2.101_024e-6;
    p = p * x2 + -5.692_506_4e-5;
    p = p * x2 + -7.349_906_3e-4;
    p = p * x2 + -2.954_6e-3;
    p = p * x2 + -1.609_603_3e-2;
    let mut q = -1.456_607_2e-5_f32;
    q = q * x2 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329e-3;
    q = q * x2 + -1.426_474e-2;
    x * p / q
}

/// `exp(x)` for `x` in `[-87, 88]` (clamped there).
#[inline(always)]
pub(super) fn exp(x: f32) -> f32 {
    // 1.5 * 2^23: adding it rounds to an integer, held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let n_bits = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    // ln 2 in two parts, so that n * LN2_HI is exact.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let er = p * r * r + r + 1.0;
    er * f32::from_bits(((n_bits + 127) << 23) as u32)
}

/// `Phi(x) = (1 + erf(x / sqrt 2)) / 2`.
#[inline(always)]
fn normal_cdf(x: f32) -> f32 {
    0.5 + 0.5 * erf(x * FRAC_1_SQRT_2)
}

/// `out[i] = gelu(x[i])`.
#[track_caller]
pub(crate) fn gelu(x: &[f32], out: &mut [f32]) {
    assert_eq!(x.len(), out.len(), "gelu: input and output lengths differ");
    Arch::new().dispatch(Gelu { x, out });
}

simd_kernel! {
    struct Gelu<'a> {
        x: &'a [f32],
        out: &'a mut [f32],
    }
    {
        for (out, &x) in out.iter_mut().zip(x) {
            *out = x * normal_cdf(x);
        }
    }
}

/// `out[i] = grad[i] gelu'(x[i])`.
#[track_caller]
pub(crate) fn gelu_backward(x: &[f32], grad: &[f32], out: &mut [f32]) {
    assert_eq!(
        x.len(),
        grad.len(),
        "gelu backward: input and gradient lengths differ"
    );
    assert_eq!(
        x.len(),
        out.len(),
        "gelu backward: input and output lengths differ"
    );
    Arch::new().dispatch(GeluBackward { x, grad, out });
}

simd_kernel! {
    struct GeluBackward<'a> {
        x: &'a [f32],
        grad: &'a [f32],
        out: &'a mut [f32],
    }
    {
        for ((out, &x), &grad) in out.iter_mut().zip(x).zip(grad) {
            let pdf = FRAC_1_SQRT_2PI * exp(-0.5 * x * x);
            *out = grad * (normal_cdf(x) + x * pdf);
        }
    }
}

/// The softmax's backward pass along rows of `row_len`: `out = y (g - sum(g y))` per row, from
/// the softmax's output `y` and the gradient `g` at it.
#[track_caller]
pub(crate) fn softmax_backward(output: &[f32], grad: &[f32], out: &mut [f32], row_len: usize) {
    assert_eq!(
        output.len(),
        grad.len(),
        "softmax backward: output and gradient lengths differ"
    );
    assert_eq!(output.len(), out.len(), "softmax backward: lengths differ");
    assert!(
        row_len > 0 && output.len().is_multiple_of(row_len),
        "softmax backward: {} elements are not rows of {row_len}",
        output.len()
    );
    Arch::new().dispatch(SoftmaxBackward {
        output,
        grad,
        out,
        row_len,
    });
}

simd_kernel! {
    struct SoftmaxBackward<'a> {
        output: &'a [f32],
        grad: &'a [f32],
        out: &'a mut [f32],
        row_len: usize,
    }
    {
        let rows = output
            .chunks_exact(row_len)
            .zip(grad.chunks_exact(row_len))
            .zip(out.chunks_exact_mut(row_len));
        for ((y, g), out) in rows {
            let weighted: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
            for ((out, &y), &g) in out.iter_mut().zip(y).zip(g) {
                *out = y * (g - weighted);
            }
        }
    }
}

/// LayerNorm's backward pass over rows of `gamma.len()` features: from the input `x`, the
/// scale `gamma` and the gradient `grad` at the output, the gradients at `x` (into `dx`), at
/// `gamma` and at the shift (summed over the rows into `dgamma`, `dbeta`, which start at zero).
///
/// ```text
/// x^ = (x - mean) r,  r = 1 / sqrt(var + eps)      per row, var the biased variance
/// dgamma = sum_rows g x^,  dbeta = sum_rows g,  dx = r (g gamma - mean(g gamma) - x^ mean(g gamma x^))
/// ```
#[track_caller]
pub(crate) fn layer_norm_backward(
    x: &[f32],
    gamma: &[f32],
    grad: &[f32],
    epsilon: f32,
    dx: &mut [f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
) {
    let n = gamma.len();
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

/// The coefficients of one Adam step (burn's `Adam`, the formula of `crate::adam`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamCoefficients {
    /// `beta_1`, the first moment's decay.
    pub beta_1: f32,
    /// `beta_2`, the second moment's decay.
    pub beta_2: f32,
    /// `sqrt(1 - beta_2^t) / (1 - beta_1^t)`, both bias corrections in one factor.
    pub correction: f32,
    /// `epsilon sqrt(1 - beta_2^t)`, added to `sqrt(v)`.
    pub epsilon: f32,
    /// The learning rate (rounded to `f32` where it multiplies, as burn's scalars are).
    pub learning_rate: f64,
}

/// One Adam step in place, element by element in the order of burn's composition (each
/// operation rounded to `f32` as burn rounds it, no fused multiply-adds), so the numbers are
/// burn's bit for bit:
///
/// ```text
/// m <- m beta_1 + g (1 - beta_1)      v <- v beta_2 + (g g) (1 - beta_2)
/// p <- p - ((m correction) / (sqrt(v) + epsilon)) learning_rate
/// ```
#[track_caller]
pub(crate) fn adam_step(
    param: &mut [f32],
    grad: &[f32],
    moment_1: &mut [f32],
    moment_2: &mut [f32],
    c: AdamCoefficients,
) {
    let n = param.len();
    assert!(
        grad.len() == n && moment_1.len() == n && moment_2.len() == n,
        "adam step: the parameter, its gradient and its moments differ in length"
    );
    Arch::new().dispatch(AdamStep {
        param,
        grad,
        moment_1,
        moment_2,
        c,
    });
}

simd_kernel! {
    struct AdamStep<'a> {
        param: &'a mut [f32],
        grad: &'a [f32],
        moment_1: &'a mut [f32],
        moment_2: &'a mut [f32],
        c: AdamCoefficients,
    }
    {
        let (decay_1, decay_2) = (1.0 - c.beta_1, 1.0 - c.beta_2);
        let learning_rate = c.learning_rate as f32;
        let all = param
            .iter_mut()
            .zip(grad)
            .zip(moment_1.iter_mut().zip(moment_2.iter_mut()));
        for ((p, &g), (m, v)) in all {
            *m = *m * c.beta_1 + g * decay_1;
            *v = *v * c.beta_2 + (g * g) * decay_2;
            let update = (*m * c.correction) / (v.sqrt() + c.epsilon);
            *p -= update * learning_rate;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points over `[-lim, lim]`, the ends and the origin included.
    fn grid(lim: f32, count: usize) -> Vec<f32> {
        (0..=count)
            .map(|i| -lim + 2.0 * lim * i as f32 / count as f32)
            .chain([0.0, -0.0, 1e-30, -1e-30])
            .collect()
    }

    /// `erf` in `f64` by its Maclaurin series (small `|x|`) or continued fraction of `erfc`:
    /// an independent reference, not the approximation under test.
    fn erf_reference(x: f64) -> f64 {
        let a = x.abs();
        let value = if a < 2.5 {
            let mut term = a;
            let mut sum = a;
            for n in 1..200 {
                term *= -a * a / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // erfc(a) = exp(-a^2) / sqrt(pi) / (a + 1/2 / (a + 1 / (a + 3/2 / (a + ...))))
            let mut fraction = a;
            for k in (1..200).rev() {
                fraction = a + (k as f64 / 2.0) / fraction;
            }
            1.0 - (-a * a).exp() / std::f64::consts::PI.sqrt() / fraction
        };
        value.copysign(x)
    }

    #[test]
    fn erf_is_within_4e_7_of_the_series_and_exactly_one_in_the_tails() {
        for x in grid(6.0, 24_000) {
            let got = erf(x) as f64;
            let want = erf_reference(x as f64);
            assert!(
                (got - want).abs() <= 4e-7,
                "erf({x}) = {got}, expected {want}"
            );
        }
        for x in [3.92f32, 4.5, 10.0, 1e30, f32::INFINITY] {
            assert_eq!((erf(x), erf(-x)), (1.0, -1.0), "erf(+-{x})");
        }
    }

    #[test]
    fn exp_is_within_two_units_in_the_last_place() {
        for x in grid(87.0, 50_000) {
            let got = exp(x);
            let want = (x as f64).exp();
            let ulp = (want as f32).to_bits().abs_diff(got.to_bits());
            assert!(ulp <= 2, "exp({x}) = {got}, expected {want} ({ulp} ulp)");
        }
        // Below the range: the clamp's value, not zero or a subnormal.
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert!(exp(-87.0) > 0.0);
    }

    #[test]
    fn gelu_and_its_derivative_match_the_formulas_in_f64() {
        let x = grid(10.0, 20_001);
        let grad: Vec<f32> = (0..x.len()).map(|i| 1.0 + (i % 7) as f32 * 0.25).collect();
        let mut value = vec![0.0; x.len()];
        let mut derivative = vec![0.0; x.len()];
        gelu(&x, &mut value);
        gelu_backward(&x, &grad, &mut derivative);
        for i in 0..x.len() {
            let xi = x[i] as f64;
            let cdf = 0.5 * (1.0 + erf_reference(xi / 2f64.sqrt()));
            let pdf = (-0.5 * xi * xi).exp() / (2.0 * std::f64::consts::PI).sqrt();
            let want_value = xi * cdf;
            let want_derivative = grad[i] as f64 * (cdf + xi * pdf);
            // Phi within 2e-7 (erf within 4e-7), and f32 rounding of the products.
            let tolerance =
                |want: f64| 2e-7 * xi.abs() * grad[i] as f64 + 2e-7 * (1.0 + want.abs());
            assert!(
                (value[i] as f64 - want_value).abs() <= tolerance(want_value),
                "gelu({xi}) = {}, expected {want_value}",
                value[i]
            );
            assert!(
                (derivative[i] as f64 - want_derivative).abs() <= tolerance(want_derivative),
                "gelu'({xi}) = {}, expected {want_derivative}",
                derivative[i]
            );
        }
    }

    #[test]
    fn the_softmax_backward_is_the_jacobian_transposed_times_the_gradient() {
        let row_len = 5;
        let logits: Vec<f64> = (0..3 * row_len)
            .map(|i| ((i * 7) % 11) as f64 * 0.3 - 1.5)
            .collect();
        let grad: Vec<f32> = (0..3 * row_len)
            .map(|i| ((i * 5) % 9) as f32 * 0.2 - 0.8)
            .collect();
        let mut output = vec![0.0f32; logits.len()];
        for (row, out) in logits.chunks(row_len).zip(output.chunks_mut(row_len)) {
            let total: f64 = row.iter().map(|l| l.exp()).sum();
            for (o, l) in out.iter_mut().zip(row) {
                *o = (l.exp() / total) as f32;
            }
        }
        let mut got = vec![0.0; logits.len()];
        softmax_backward(&output, &grad, &mut got, row_len);
        for r in 0..3 {
            for i in 0..row_len {
                // sum_k g_k dy_k/dl_i, with dy_k/dl_i = y_k (delta_ki - y_i).
                let want: f64 = (0..row_len)
                    .map(|k| {
                        let (yk, yi) = (
                            output[r * row_len + k] as f64,
                            output[r * row_len + i] as f64,
                        );
                        grad[r * row_len + k] as f64 * yk * (if k == i { 1.0 } else { 0.0 } - yi)
                    })
                    .sum();
                let at = r * row_len + i;
                assert!(
                    (got[at] as f64 - want).abs() <= 1e-6,
                    "row {r}, {i}: {} vs {want}",
                    got[at]
                );
            }
        }
    }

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
            layer_norm_backward(&x, &gamma, &grad, 1e-5, &mut dx, &mut dgamma, &mut dbeta);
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
        layer_norm_backward(&x, &gamma, &grad, epsilon, &mut dx, &mut dgamma, &mut dbeta);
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
