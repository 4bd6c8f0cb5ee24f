//! ICL and LILAD through the shared evaluation path ([`lilad_dataset::DynamicsMethod`]).
//!
//! [`InContextMethod`] wraps a [`TrainedModel`]:
//!
//! - ICL (a model without `V`): `x_{k+1} = G(x_k | C)`.
//! - LILAD: `x_{k+1} = gamma(x_k) G(x_k | C)`, the certified rollout, with each rollout's
//!   [`Certificate`](crate::Certificate) in its details; [`InContextMethod::uncertified`] rolls out its `G` alone.
//!
//! The models see states divided by the trained model's state scale; the rollouts come back in
//! the system's own coordinates. A context longer than the model's `max_context` is cut to its
//! first `max_context` pairs (pairs are shuffled, so any prefix is a fair sample).
//!
//! A model trained on a recorded pool made with an equilibrium shift `x*` works in `x - x*`,
//! the pool's coordinates, and so does this method by default (the evaluation protocol's
//! data are the pool's). [`InContextMethod::in_recorded_coordinates`] takes contexts and
//! initial states in the recorded coordinates `x` and returns the rollouts' states there;
//! `gamma`, `V` and the certificate stay about `x - x*`.

use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout,
};
use lilad_icl_transformer::ContextCache;
use lilad_lyapunov::TrainedModel;
use lilad_tensor::{tensor_from_f32, tensor_to_vec};

use crate::gamma::{CertifiedModel, CertifyConfig, EncodedContext, batched_queries};
use crate::rollout::CertifiedRollout;

/// A trained in-context model (ICL or LILAD) as a comparison method.
pub struct InContextMethod<'m> {
    model: &'m TrainedModel,
    name: String,
    certify: CertifyConfig,
    /// Whether a model with `V` rolls out `gamma G` (true) or `G` alone.
    certified: bool,
    /// Whether states come and go in the recorded coordinates `x` (the model's shift added
    /// back) rather than in the model's `x - x*`.
    recorded: bool,
}

impl<'m> InContextMethod<'m> {
    /// The method of `model`: certified rollouts when it has a Lyapunov model, plain ones
    /// otherwise. `name` is the table's name for it (`icl`, `lilad`).
    pub fn new(model: &'m TrainedModel, name: impl Into<String>, certify: CertifyConfig) -> Self {
        Self {
            model,
            name: name.into(),
            certify,
            certified: true,
            recorded: false,
        }
    }

    /// Contexts, initial states and the rollouts' states in the recorded coordinates `x` of a
    /// model trained on a shifted pool (its [`TrainedInfo::shift`](lilad_lyapunov::TrainedInfo)
    /// `x*`): each is moved to `x - x*` before the model sees it, and the rollouts back. The
    /// same as [`new`](Self::new) for a model without a shift.
    pub fn in_recorded_coordinates(self) -> Self {
        Self {
            recorded: true,
            ..self
        }
    }

    /// The equilibrium subtracted from states coming in and added to states going out.
    fn shift(&self) -> Option<&[f64]> {
        self.model.info.shift.as_deref().filter(|_| self.recorded)
    }

    /// The model's `G` rolled out alone, `x_{k+1} = G(x_k | C)`, whether or not it has a `V`:
    /// for LILAD, what training did to `G` apart from what the certificate changes.
    pub fn uncertified(model: &'m TrainedModel, name: impl Into<String>) -> Self {
        Self {
            certified: false,
            ..Self::new(model, name, CertifyConfig::default())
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
        if let Some(shift) = self.shift() {
            for values in [&mut x, &mut y] {
                for (v, s) in values.iter_mut().zip(shift.iter().cycle()) {
                    *v = (f64::from(*v) - s) as f32;
                }
            }
        }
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
        Ok(Box::new(self.adapt_in_context(context)?))
    }
}

impl InContextMethod<'_> {
    /// Encodes `context` once (its first `max_context` pairs): the adapted model, whose
    /// rollouts keep LILAD's `gamma`, `V` and certificate (the table path, through
    /// [`DynamicsMethod::adapt`], keeps only the certificate).
    pub fn adapt_in_context(
        &self,
        context: ContextPairs<'_>,
    ) -> Result<AdaptedInContext<'_>, EvaluationError> {
        let (x, y) = self.scaled_context(context)?;
        let d = self.model.dim();
        let pairs = x.len() / d;
        let lyapunov = self.model.lyapunov.as_ref().filter(|_| self.certified);
        let encoded = match lyapunov {
            Some(lyapunov) => {
                let certified = CertifiedModel::new(
                    &self.model.dynamics,
                    lyapunov,
                    self.model.info.beta,
                    self.certify,
                )
                .map_err(|e| self.error(e))?;
                let encoded = certified.encode(&x, &y).map_err(|e| self.error(e))?;
                Encoded::Lilad { certified, encoded }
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
                Encoded::Icl { cache }
            }
        };
        Ok(AdaptedInContext {
            method: self,
            context_pairs: pairs,
            encoded,
        })
    }
}

/// Initial states shifted (in recorded coordinates) and scaled into the model's
/// coordinates, as `f32`.
fn scaled_initial_states(method: &InContextMethod<'_>, initial_states: &[f64]) -> Vec<f32> {
    let mut x: Vec<f32> = match method.shift() {
        Some(shift) => initial_states
            .iter()
            .zip(shift.iter().cycle())
            .map(|(v, s)| (v - s) as f32)
            .collect(),
        None => initial_states.iter().map(|&v| v as f32).collect(),
    };
    method.model.scale().apply(&mut x);
    x
}

/// Scaled `f32` states back to the system's (or the recorded) coordinates.
fn unscaled(method: &InContextMethod<'_>, mut states: Vec<f32>) -> Vec<f64> {
    method.model.scale().invert(&mut states);
    match method.shift() {
        Some(shift) => states
            .into_iter()
            .zip(shift.iter().cycle())
            .map(|(v, s)| f64::from(v) + s)
            .collect(),
        None => states.into_iter().map(f64::from).collect(),
    }
}

/// One rollout of an adapted in-context model.
///
/// # Shapes
/// `states`: `[steps + 1, d]`.
#[derive(Clone, Debug)]
pub struct InContextRollout {
    /// The trajectory in the system's coordinates (the recorded ones, through
    /// [`InContextMethod::in_recorded_coordinates`]), `x_0` first.
    pub states: Vec<f64>,
    /// LILAD's certified rollout: `gamma` of each step, `V` at each state and the
    /// certificate. Its `states` and `V` are in the model's (scaled) coordinates, where the
    /// certificate holds. `None` for ICL.
    pub certified: Option<CertifiedRollout>,
}

/// An in-context model adapted to one context: the context encoded once, for any number of
/// rollouts.
pub struct AdaptedInContext<'a> {
    method: &'a InContextMethod<'a>,
    context_pairs: usize,
    encoded: Encoded<'a>,
}

// One value per adapted model, never in a collection: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
enum Encoded<'a> {
    Icl {
        cache: ContextCache,
    },
    Lilad {
        certified: CertifiedModel<'a>,
        encoded: EncodedContext,
    },
}

impl AdaptedInContext<'_> {
    /// The pairs the model conditions on: the context's, cut to the model's `max_context`.
    pub fn context_pairs(&self) -> usize {
        self.context_pairs
    }

    /// Rollouts of `steps` steps from initial states `[S, d]` (system coordinates, or the
    /// recorded ones), advanced together: certified for LILAD, plain for ICL.
    pub fn rollouts(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<InContextRollout>, EvaluationError> {
        let method = self.method;
        let x0 = scaled_initial_states(method, initial_states);
        let rollouts = match &self.encoded {
            Encoded::Lilad { certified, encoded } => certified
                .rollout(encoded, &x0, steps)
                .map_err(|e| method.error(e))?
                .into_iter()
                .map(|r| InContextRollout {
                    states: unscaled(method, r.states.clone()),
                    certified: Some(r),
                })
                .collect(),
            Encoded::Icl { cache } => self
                .plain_rollouts(cache, x0, steps)?
                .into_iter()
                .map(|t| InContextRollout {
                    states: unscaled(method, t),
                    certified: None,
                })
                .collect(),
        };
        Ok(rollouts)
    }

    /// [`rollouts`](Self::rollouts) of any number of initial states `[S, d]`, `chunk` states
    /// at a time: each chunk's rollouts go to `sink` with the index of its first state, in
    /// order, before the next chunk starts, so memory holds one chunk's rollouts whatever `S`
    /// is. The rollouts are the same, bit for bit, for any `chunk` and as each state rolled
    /// out alone. An error of `sink` stops the rollouts and is returned.
    ///
    /// See [`CertifiedModel::rollout_chunks`] for an example on untrained models.
    pub fn rollout_chunks<E: From<EvaluationError>>(
        &self,
        initial_states: &[f64],
        steps: usize,
        chunk: usize,
        mut sink: impl FnMut(usize, Vec<InContextRollout>) -> Result<(), E>,
    ) -> Result<(), E> {
        let d = self.method.model.dim();
        if chunk == 0 || !initial_states.len().is_multiple_of(d) {
            return Err(self
                .method
                .error(format!(
                    "rollouts need a chunk of at least one state and whole {d}-vectors (chunk {chunk}, {} values)",
                    initial_states.len()
                ))
                .into());
        }
        for (k, states) in initial_states.chunks(chunk * d).enumerate() {
            sink(k * chunk, self.rollouts(states, steps)?)?;
        }
        Ok(())
    }

    /// ICL's plain rollouts in the model's coordinates, `[steps + 1, d]` each: one query of
    /// `G` per step and chunk of at most [`GAMMA_CHUNK`](crate::GAMMA_CHUNK) states, the chunks on
    /// the rayon pool.
    fn plain_rollouts(
        &self,
        cache: &ContextCache,
        x0: Vec<f32>,
        steps: usize,
    ) -> Result<Vec<Vec<f32>>, EvaluationError> {
        let method = self.method;
        let d = method.model.dim();
        let g = &method.model.dynamics;
        let device = g.device();
        let mut trajectories: Vec<Vec<f32>> = x0.chunks(d).map(<[f32]>::to_vec).collect();
        let mut state = x0;
        for _ in 0..steps {
            state = batched_queries(&state, d, d, |queries, rows| {
                let queries = tensor_from_f32(queries, [1, rows, d], &device);
                g.query(cache, queries, self.context_pairs)
                    .map(tensor_to_vec)
                    .map_err(|e| method.error(e))
            })?;
            for (trajectory, x) in trajectories.iter_mut().zip(state.chunks(d)) {
                trajectory.extend_from_slice(x);
            }
        }
        Ok(trajectories)
    }
}

impl AdaptedDynamics for AdaptedInContext<'_> {
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError> {
        Ok(self
            .rollouts(initial_states, steps)?
            .into_iter()
            .map(|r| MethodRollout {
                details: r.certified.map(|c| {
                    let mut details = serde_json::json!({
                        "certificate": c.certificate,
                        "certified": c.certificate.holds(),
                        "attenuated_steps": c.attenuated.iter().filter(|&&a| a).count(),
                    });
                    // Beside a verdict on V in f64, the f32 one it re-checked.
                    if let Some(f32_certificate) = &c.f32_certificate {
                        details["f32_certified"] = f32_certificate.holds().into();
                    }
                    details
                }),
                states: r.states,
            })
            .collect())
    }
}
