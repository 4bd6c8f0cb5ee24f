//! The scalar functions the kernels inline: `erf`, `exp` and the normal distribution
//! function, branch-free so that the loops around them vectorise.
//!
//! ```text
//! erf(x)   ~ x P(x^2) / Q(x^2)       |x| clamped to 4 (erf(4) rounds to 1 in f32)
//! exp(x)   = 2^n e^r,  n = round(x / ln 2),  r = x - n ln 2,  e^r a degree-6 polynomial
//! Phi(x)   = (1 + erf(x / sqrt 2)) / 2
//! ```
//!
//! The `erf` is the rational approximation of Eigen and XLA, within `4e-7` of `erf` over the
//! line in `f32` arithmetic (the worst near `|x| = 3.9`, where the quotient's rounding shows;
//! `libm`'s `erff`, which burn calls, is within one unit in the last place, `6e-8` near `+-1`),
//! so `Phi` is within `2e-7`. The `exp` is Cephes' `expf` reduction and polynomial. Inputs
//! below `-87` give `exp(-87)` instead of a smaller number or zero, so the GELU derivative is
//! exact to `f32` there too (it is `x phi(x)` with `phi` below `1e-37`).

/// `1 / sqrt(2)`.
const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// `1 / sqrt(2 pi)`.
pub(super) const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

/// `erf(x)`, `x P(x^2) / Q(x^2)`, and `sign(x)` from `|x| = 3.92` on, where `erf` rounds to
/// `+-1` in `f32` (the quotient's own rounding leaves it a few units short of that).
#[inline(always)]
pub(super) fn erf(x: f32) -> f32 {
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
pub(super) fn normal_cdf(x: f32) -> f32 {
    0.5 + 0.5 * erf(x * FRAC_1_SQRT_2)
}

/// Test inputs and an independent `erf`, shared by the kernels' tests.
#[cfg(test)]
pub(super) mod reference {
    /// Points over `[-lim, lim]`, the ends and the origin included.
    pub(crate) fn grid(lim: f32, count: usize) -> Vec<f32> {
        (0..=count)
            .map(|i| -lim + 2.0 * lim * i as f32 / count as f32)
            .chain([0.0, -0.0, 1e-30, -1e-30])
            .collect()
    }

    /// `erf` in `f64` by its Maclaurin series (small `|x|`) or continued fraction of `erfc`:
    /// an independent reference, not the approximation under test.
    pub(crate) fn erf_reference(x: f64) -> f64 {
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
}

#[cfg(test)]
mod tests {
    use super::reference::erf_reference;
    use super::reference::grid;
    use super::*;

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
}
