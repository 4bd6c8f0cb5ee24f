//! [`FusedAdam`]: burn's Adam with each step after the first in one pass over the parameter.
//!
//! ```text
//! m_t = beta_1 m_{t-1} + (1 - beta_1) g_t          v_t = beta_2 v_{t-1} + (1 - beta_2) g_t^2
//! p_t = p_{t-1} - lr (m_t c_t) / (sqrt(v_t) + epsilon s_t)
//! s_t = sqrt(1 - beta_2^t)                          c_t = s_t / (1 - beta_1^t)
//! ```
//!
//! the arithmetic of burn's `Adam` (without weight decay or AMSGrad), operation for operation,
//! so a run gives the numbers burn's optimiser gives, bit for bit, on every backend. burn
//! composes the step from a dozen tensor operations per parameter, each a pass over the
//! parameter and a buffer; on the small quick-profile models they run one after the other on
//! the thread that steps, while the threads of the batch shards wait (docs/notes/2026-12-18-performance-history.md).
//! On flex the fused step is one pass, in place where the tensors are not shared
//! ([`crate::ops::adam_step`]); the other backends keep burn's composition. The first step
//! (no moments yet) and the moves between devices are burn's `Adam`'s own.
//!
//! The state is burn's [`AdamState`], so optimiser records (checkpoints) are those of burn's
//! `Adam` and load into either.
//!
//! # Shapes
//! Any: the moments have the parameter's shape.

use burn::optim::{Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, Optimizer};
use burn::tensor::{Device, Tensor};

use crate::ops::{AdamCoefficients, adam_step};

/// Adam whose steps after the first run as one fused operation (see the module's
/// documentation). The defaults are burn's `AdamConfig`'s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusedAdam {
    /// The first moment's decay.
    pub beta_1: f32,
    /// The second moment's decay.
    pub beta_2: f32,
    /// Added to `sqrt(v)`, scaled by the second moment's bias correction as burn does.
    pub epsilon: f32,
}

impl Default for FusedAdam {
    /// burn's `AdamConfig::new()`: `beta_1 = 0.9`, `beta_2 = 0.999`, `epsilon = 1e-5`.
    fn default() -> Self {
        Self {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-5,
        }
    }
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        // The first step (no moments yet) is burn's own.
        let Some(state) = state else {
            return self.burn_adam().step(lr, tensor, grad, None);
        };
        let time = state.momentum.time + 1;
        let (correction, epsilon) = self.corrections(time);
        let (tensor, moment_1, moment_2) = adam_step(
            tensor,
            grad,
            state.momentum.moment_1,
            state.momentum.moment_2,
            AdamCoefficients {
                beta_1: self.beta_1,
                beta_2: self.beta_2,
                correction,
                epsilon,
                learning_rate: lr,
            },
        );
        let momentum = AdaptiveMomentumState::new(time, moment_1, moment_2);
        (tensor, Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}

impl FusedAdam {
    /// burn's `Adam` with these coefficients: it takes the first step, whose arithmetic is
    /// burn's composition on every backend.
    fn burn_adam(&self) -> Adam {
        AdamConfig::new()
            .with_beta_1(self.beta_1)
            .with_beta_2(self.beta_2)
            .with_epsilon(self.epsilon)
            .build()
    }

    /// `c_t` and `epsilon s_t` at step `time`, in `f32` as burn computes them.
    fn corrections(&self, time: usize) -> (f32, f32) {
        let time = time as i32;
        let bias_correction_2_sqrt = (1.0 - self.beta_2.powi(time)).sqrt();
        (
            bias_correction_2_sqrt / (1.0 - self.beta_1.powi(time)),
            self.epsilon * bias_correction_2_sqrt,
        )
    }
}
