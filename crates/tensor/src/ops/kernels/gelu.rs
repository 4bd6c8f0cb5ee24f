//! The exact GELU and its derivative, element by element.
//!
//! ```text
//! gelu(x)  = x Phi(x),            Phi(x) = (1 + erf(x / sqrt 2)) / 2
//! gelu'(x) = Phi(x) + x phi(x),   phi(x) = exp(-x^2 / 2) / sqrt(2 pi)
//! ```
//!
//! With `erf` and `exp` from `math`, `gelu(x)` is within `2e-7 |x|` of its `f64` value, and
//! `gelu'(x)` within `2e-7 (1 + |x|)` of it on the whole line, its limits 1 and 0. burn's
//! own `f32` GELU calls a scalar `erf` and `exp` per element, forward and backward.
//!
//! # Shapes
//! Equal-length slices: element `i` of the output from element `i` of the inputs.

use pulp::Arch;

use super::math::{FRAC_1_SQRT_2PI, exp, normal_cdf};

/// `x[i] = gelu(x[i])`, in place.
pub(crate) fn forward(x: &mut [f32]) {
    Arch::new().dispatch(Gelu { x });
}

simd_kernel! {
    struct Gelu<'a> {
        x: &'a mut [f32],
    }
    {
        for x in x.iter_mut() {
            *x *= normal_cdf(*x);
        }
    }
}

/// `out[i] = grad[i] gelu'(x[i])`.
#[track_caller]
pub(crate) fn backward(x: &[f32], grad: &[f32], out: &mut [f32]) {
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
            let exponent = -0.5 * x * x;
            let pdf = FRAC_1_SQRT_2PI * exp(exponent);
            // Past `|x| = 13.2` the exponent is below `exp`'s clamp at -87 and `x phi(x)` is
            // below `1e-36`: 0, as in burn's formula (which also gives `gelu'(+-inf) = 1, 0`);
            // `x` times the clamped `exp(-87)` would grow without bound.
            let tail = if exponent >= -87.0 { x * pdf } else { 0.0 };
            *out = grad * (normal_cdf(x) + tail);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::math::reference::{erf_reference, grid};
    use super::super::math::{FRAC_1_SQRT_2PI, exp, normal_cdf};
    use super::*;

    #[test]
    fn gelu_and_its_derivative_match_the_formulas_in_f64() {
        let x = grid(10.0, 20_001);
        let grad: Vec<f32> = (0..x.len()).map(|i| 1.0 + (i % 7) as f32 * 0.25).collect();
        let mut value = x.clone();
        let mut derivative = vec![0.0; x.len()];
        forward(&mut value);
        backward(&x, &grad, &mut derivative);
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
    fn the_vectorised_gelu_is_the_scalar_formula_bit_for_bit() {
        let x = grid(20.0, 4_001);
        let mut value = x.clone();
        forward(&mut value);
        for (&x, value) in x.iter().zip(&value) {
            assert_eq!(value.to_bits(), (x * normal_cdf(x)).to_bits(), "gelu({x})");
        }
    }

    #[test]
    fn the_derivative_has_burns_limits_at_extreme_inputs() {
        let x = [
            1e37f32,
            -1e37,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e30,
            -1e30,
            14.0,
            -14.0,
        ];
        let mut derivative = [f32::NAN; 8];
        backward(&x, &[1.0; 8], &mut derivative);
        assert_eq!(derivative, [1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
        // Within the clamp, the same bits as the formula without the cut.
        let inside = [13.0f32, -13.0, 5.0, -5.0];
        let mut got = [0.0; 4];
        backward(&inside, &[1.0; 4], &mut got);
        for (&x, &got) in inside.iter().zip(&got) {
            let want = normal_cdf(x) + x * (FRAC_1_SQRT_2PI * exp(-0.5 * x * x));
            assert_eq!(got.to_bits(), want.to_bits(), "gelu'({x})");
        }
    }
}
