//! The output warping that makes `V` positive definite.
//!
//! ```text
//! V(x | C) = sigma(c tanh(Vraw(x | C)) - c tanh(Vraw(0 | C))) + |L(C) x|^2 + eps |x|^2
//!
//!            { 0                 z <= 0
//! sigma(z) = { z^2 / (2 delta)   0 < z < delta
//!            { z - delta / 2     z >= delta
//! ```
//!
//! `sigma` (a smoothed ReLU) is continuously differentiable: both pieces
//! meet with value 0 and slope 0 at `z = 0`, and with value `delta / 2` and
//! slope 1 at `z = delta`.
//!
//! The quadratic part `|L(C) x|^2` (an `r x n` matrix `L(C)`, `r = 0` in the paper) is zero at
//! the origin and non-negative, so it keeps both guarantees; it lets `V` hold the quadratic
//! Lyapunov function `x^T P x` that the discrete Lyapunov equation gives for a stable
//! linearisation, which the bounded `tanh` part cannot grow into.

use burn::tensor::{Bool, Tensor};

/// `sigma(z)` for one value.
pub fn smoothed_relu_scalar(z: f64, delta: f64) -> f64 {
    if z <= 0.0 {
        0.0
    } else if z < delta {
        z * z / (2.0 * delta)
    } else {
        z - delta / 2.0
    }
}

/// `sigma(z)` element-wise.
///
/// # Shapes
///
/// - input: any
/// - output: the input's
pub fn smoothed_relu<const D: usize>(z: Tensor<D>, delta: f64) -> Tensor<D> {
    let positive = z.clamp_min(0.0);
    let quadratic = positive.clone().powi_scalar(2) / (2.0 * delta);
    let linear = positive.clone() - delta / 2.0;
    let below_delta = positive.lower_elem(delta);
    linear.mask_where(below_delta, quadratic)
}

/// The parameters of the warping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Warp {
    /// Scale of the `tanh`: the raw output is squashed into `[-c, c]`.
    pub c: f64,
    /// Smoothing width of `sigma`.
    pub delta: f64,
    /// Weight of `|x|^2`.
    pub eps: f64,
}

impl Warp {
    /// `c tanh(raw)`: the squashed raw output.
    ///
    /// # Shapes
    ///
    /// - raw: `[batch, queries]`
    /// - output: `[batch, queries]`
    pub fn squash(&self, raw: Tensor<2>) -> Tensor<2> {
        raw.tanh() * self.c
    }

    /// `V` at `states` from their squashed raw outputs and the squashed raw
    /// output at the origin under the same context prefix.
    ///
    /// A state that is exactly the origin takes `origin` itself as its raw
    /// value, so `V(0 | C)` is exactly `0` however the batch was evaluated.
    ///
    /// # Shapes
    ///
    /// - squashed: `[batch, queries]`
    /// - origin: `[batch, queries]` (or `[batch, 1]`, broadcast)
    /// - states: `[batch, queries, state_dim]`
    /// - output: `[batch, queries]`
    pub fn apply(&self, squashed: Tensor<2>, origin: Tensor<2>, states: Tensor<3>) -> Tensor<2> {
        self.network(squashed, origin, states.clone()) + self.floor(states)
    }

    /// `eps |x|^2`, the floor of `V`.
    ///
    /// # Shapes
    ///
    /// - states: `[batch, queries, state_dim]`
    /// - output: `[batch, queries]`
    pub fn floor(&self, states: Tensor<3>) -> Tensor<2> {
        let [batch, queries, _] = states.dims();
        states
            .powi_scalar(2)
            .sum_dim(2)
            .reshape([batch, queries])
            .mul_scalar(self.eps)
    }

    /// The network part `sigma(squashed - origin)`, exactly `0` at the origin.
    ///
    /// # Shapes
    ///
    /// - squashed: `[batch, queries]`
    /// - origin: `[batch, queries]` (or `[batch, 1]`, broadcast)
    /// - states: `[batch, queries, state_dim]`
    /// - output: `[batch, queries]`
    pub fn network(&self, squashed: Tensor<2>, origin: Tensor<2>, states: Tensor<3>) -> Tensor<2> {
        let [batch, queries, _] = states.dims();
        let origin = origin.expand([batch, queries]);
        // The sum of |x_i| is zero only when every component is.
        let at_origin: Tensor<2, Bool> = states
            .abs()
            .sum_dim(2)
            .reshape([batch, queries])
            .equal_elem(0.0);
        let squashed = squashed.mask_where(at_origin, origin.clone());
        smoothed_relu(squashed - origin, self.delta)
    }
}

/// The quadratic part `|L x|^2 = sum_r (sum_i L_ri x_i)^2`, one matrix per query.
///
/// # Shapes
///
/// - matrices: `[batch, queries, rank, state_dim]`
/// - states: `[batch, queries, state_dim]`
/// - output: `[batch, queries]`
pub fn quadratic(matrices: Tensor<4>, states: Tensor<3>) -> Tensor<2> {
    let [batch, queries, _] = states.dims();
    let rows = (matrices * states.unsqueeze_dim::<4>(2)).sum_dim(3); // [b, q, r, 1]
    rows.powi_scalar(2).sum_dim(2).reshape([batch, queries])
}
