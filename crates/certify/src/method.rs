//! ICL and LILAD through the shared evaluation path ([`lilad_dataset::DynamicsMethod`]).
//!
//! [`InContextMethod`] wraps a [`TrainedModel`]:
//!
//! - ICL (a model without `V`): `x_{k+1} = G(x_k | C)`.
//! - LILAD: `x_{k+1} = gamma(x_k) G(x_k | C)`, the certified rollout, with each rollout's
//!   [`Certificate`] in its details.
//!
//! The models see states divided by the trained model's state scale; the rollouts come back in
//! the system's own coordinates. A context longer than the model's `max_context` is cut to its
//! first `max_context` pairs (pairs are shuffled, so any prefix is a fair sample).

use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout,
};
use lilad_icl_transformer::ContextCache;
use lilad_tensor::{tensor_from_f32, tensor_to_vec};
use lilad_trainer::TrainedModel;

use crate::gamma::{CertifiedModel, CertifyConfig, EncodedContext};

/// A trained in-context model (ICL or LILAD) as a comparison method.
pub struct InContextMethod<'m> {
    model: &'m TrainedModel,
    name: String,
    certify: CertifyConfig,
}

impl<'m> InContextMethod<'m> {
    /// The method of `model`: certified rollouts when it has a Lyapunov model, plain ones
    /// otherwise. `name` is the table's name for it (`icl`, `lilad`).
    pub fn new(model: &'m TrainedModel, name: impl Into<String>, certify: CertifyConfig) -> Self {
        Self {
            model,
            name: name.into(),
            certify,
        }
    }

    fn error(&self, err: impl std::fmt::Display) -> EvaluationError {
        EvaluationError::method(&self.name, err)
    }

    /// The context scaled and cut to the model's size.
    fn scaled_context(
        &self,
        context: ContextPairs<'_>,
    ) -> Result<(Vec<f32>, Vec<f32>), EvaluationError> {
        let d = self.model.dim();
        if context.dim != d {
            return Err(self.error(format!(
                "the context has {}-dimensional states, the model takes {d}",
                context.dim
            )));
        }
        if context.x.len() != context.y.len()
            || !context.x.len().is_multiple_of(d)
            || context.is_empty()
        {
            return Err(self.error(format!(
                "a context needs as many next states as states, a whole number of {d}-vectors, at least one pair (got {} and {} values)",
                context.x.len(),
                context.y.len()
            )));
        }
        if let Some(bad) = context
            .x
            .iter()
            .chain(context.y)
            .position(|v| !v.is_finite())
        {
            return Err(self.error(format!("context value {bad} is not finite")));
        }
        let pairs = context.len().min(self.model.dynamics.config().max_context);
        let mut x = context.x[..pairs * d].to_vec();
        let mut y = context.y[..pairs * d].to_vec();
        self.model.scale().apply(&mut x);
        self.model.scale().apply(&mut y);
        Ok((x, y))
    }
}

impl DynamicsMethod for InContextMethod<'_> {
    fn name(&self) -> &str {
        &self.name
    }

    fn adapt<'a>(
        &'a self,
        context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError> {
        let (x, y) = self.scaled_context(context)?;
        let d = self.model.dim();
        let pairs = x.len() / d;
        match &self.model.lyapunov {
            Some(lyapunov) => {
                let certified = CertifiedModel::new(
                    &self.model.dynamics,
                    lyapunov,
                    self.model.info.beta,
                    self.certify,
                )
                .map_err(|e| self.error(e))?;
                let encoded = certified.encode(&x, &y).map_err(|e| self.error(e))?;
                Ok(Box::new(AdaptedLilad {
                    method: self,
                    certified,
                    encoded,
                }))
            }
            None => {
                let device = self.model.dynamics.device();
                let cache = self
                    .model
                    .dynamics
                    .encode_context(
                        tensor_from_f32(&x, [1, pairs, d], &device),
                        tensor_from_f32(&y, [1, pairs, d], &device),
                    )
                    .map_err(|e| self.error(e))?;
                Ok(Box::new(AdaptedIcl {
                    method: self,
                    cache,
                    prefix: pairs,
                }))
            }
        }
    }
}

/// Initial states scaled into the model's coordinates, as `f32`.
fn scaled_initial_states(method: &InContextMethod<'_>, initial_states: &[f64]) -> Vec<f32> {
    let mut x: Vec<f32> = initial_states.iter().map(|&v| v as f32).collect();
    method.model.scale().apply(&mut x);
    x
}

/// Scaled `f32` states back to the system's coordinates.
fn unscaled(method: &InContextMethod<'_>, mut states: Vec<f32>) -> Vec<f64> {
    method.model.scale().invert(&mut states);
    states.into_iter().map(f64::from).collect()
}

struct AdaptedIcl<'a> {
    method: &'a InContextMethod<'a>,
    cache: ContextCache,
    prefix: usize,
}

impl AdaptedDynamics for AdaptedIcl<'_> {
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError> {
        let d = self.method.model.dim();
        let s = initial_states.len() / d;
        let g = &self.method.model.dynamics;
        let device = g.device();
        let mut state = scaled_initial_states(self.method, initial_states);
        let mut trajectories: Vec<Vec<f32>> = state.chunks(d).map(<[f32]>::to_vec).collect();
        for _ in 0..steps {
            let queries = tensor_from_f32(&state, [1, s, d], &device);
            let next = g
                .query(&self.cache, queries, self.prefix)
                .map_err(|e| self.method.error(e))?;
            state = tensor_to_vec(next);
            for (trajectory, x) in trajectories.iter_mut().zip(state.chunks(d)) {
                trajectory.extend_from_slice(x);
            }
        }
        Ok(trajectories
            .into_iter()
            .map(|t| MethodRollout {
                states: unscaled(self.method, t),
                details: None,
            })
            .collect())
    }
}

struct AdaptedLilad<'a> {
    method: &'a InContextMethod<'a>,
    certified: CertifiedModel<'a>,
    encoded: EncodedContext,
}

impl AdaptedDynamics for AdaptedLilad<'_> {
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError> {
        let x0 = scaled_initial_states(self.method, initial_states);
        let rollouts = self
            .certified
            .rollout(&self.encoded, &x0, steps)
            .map_err(|e| self.method.error(e))?;
        Ok(rollouts
            .into_iter()
            .map(|r| MethodRollout {
                details: Some(serde_json::json!({
                    "certificate": r.certificate,
                    "certified": r.certificate.holds(),
                    "attenuated_steps": r.attenuated.iter().filter(|&&a| a).count(),
                })),
                states: unscaled(self.method, r.states),
            })
            .collect())
    }
}
