//! One Adam step after the first, in place, element by element.
//!
//! ```text
//! m <- m beta_1 + g (1 - beta_1)      v <- v beta_2 + (g g) (1 - beta_2)
//! p <- p - ((m correction) / (sqrt(v) + epsilon)) learning_rate
//! ```
//!
//! # Shapes
//! Equal-length slices: the parameter, its gradient and its two moments.

use pulp::Arch;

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
pub(crate) fn step(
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
