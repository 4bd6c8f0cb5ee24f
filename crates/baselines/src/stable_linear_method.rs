//! Stable-linear as a [`DynamicsMethod`]: `adapt` fits `A` with `|A|_2 <= 1 - eta` on the
//! test-time context ([`fit_stable_linear`]), and the rollout iterates `x_{t+1} = A x_t`.

use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout,
};

use crate::stable_linear::{StableLinear, StableLinearConfig, fit_stable_linear};

/// Name of the method in tables.
pub const STABLE_LINEAR_NAME: &str = "stable-linear";

/// The stable-linear baseline with its solver settings.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StableLinearMethod {
    /// Solver settings.
    pub config: StableLinearConfig,
}

struct AdaptedLinear {
    fit: StableLinear,
}

impl AdaptedDynamics for AdaptedLinear {
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError> {
        let d = self.fit.dim;
        if !initial_states.len().is_multiple_of(d) {
            return Err(EvaluationError::method(
                STABLE_LINEAR_NAME,
                format!(
                    "{} initial-state values are not [S, {d}]",
                    initial_states.len()
                ),
            ));
        }
        Ok(initial_states
            .chunks_exact(d)
            .map(|x0| {
                let mut states = Vec::with_capacity((steps + 1) * d);
                states.extend_from_slice(x0);
                let mut x = x0.to_vec();
                for _ in 0..steps {
                    x = self.fit.apply(&x);
                    states.extend_from_slice(&x);
                }
                MethodRollout {
                    states,
                    details: Some(serde_json::json!({
                        "spectral_norm": self.fit.spectral_norm,
                        "constrained": self.fit.constrained,
                        "duality_gap": self.fit.duality_gap,
                        "rank": self.fit.rank,
                        "converged": self.fit.converged,
                    })),
                }
            })
            .collect())
    }
}

impl DynamicsMethod for StableLinearMethod {
    fn name(&self) -> &str {
        STABLE_LINEAR_NAME
    }

    fn adapt<'a>(
        &'a self,
        context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError> {
        let x: Vec<f64> = context.x.iter().map(|&v| f64::from(v)).collect();
        let y: Vec<f64> = context.y.iter().map(|&v| f64::from(v)).collect();
        let fit = fit_stable_linear(&x, &y, context.dim, &self.config)
            .map_err(|err| EvaluationError::method(STABLE_LINEAR_NAME, err))?;
        Ok(Box::new(AdaptedLinear { fit }))
    }
}
