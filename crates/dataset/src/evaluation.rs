//! One evaluation path for every method.
//!
//! Every method of the comparison, LILAD included, is fitted on a training pool beforehand and
//! then evaluated the same way: for each test task of a [`TestProtocol`], adapt to the task's
//! test-time context ([`DynamicsMethod::adapt`]), roll out from each of the protocol's initial
//! states ([`AdaptedDynamics::rollout`]) for the protocol's horizon, and compare each rollout with
//! its ground truth.
//!
//! For a rollout `x_hat_0 = x_0, ..., x_hat_T` against the truth `x_0, ..., x_T` (`d` coordinates):
//!
//! ```text
//! MAE  = 1/(T d) sum_{t=1..T} sum_k |x_hat_t,k - x_t,k|
//! RMSE = sqrt(1/(T d) sum_{t=1..T} sum_k (x_hat_t,k - x_t,k)^2)
//! ```
//!
//! (the initial state, identical for both, is left out), and a method's score is the mean and the
//! population standard deviation of these over all `tasks x initial states` rollouts, as the
//! paper reports them. A rollout is *converged* when its final state lies within the system's
//! `converged_radius` of the origin, and *diverged* when it leaves the floating-point range or
//! ends farther from the origin than it started.

use serde::Serialize;

use crate::protocol::TestProtocol;

/// A test-time context: `n` state/next-state pairs of one task.
///
/// # Shapes
/// - `x`, `y`: `[n, dim]` row-major, `y[j] = f(x[j])`.
#[derive(Clone, Copy, Debug)]
pub struct ContextPairs<'a> {
    /// States.
    pub x: &'a [f32],
    /// Next states.
    pub y: &'a [f32],
    /// State dimension.
    pub dim: usize,
}

impl ContextPairs<'_> {
    /// Number of pairs `n`.
    pub fn len(&self) -> usize {
        self.x.len() / self.dim.max(1)
    }

    /// Whether the context holds no pair.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One predicted rollout.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodRollout {
    /// `[steps + 1, dim]`: the initial state, then each predicted state.
    pub states: Vec<f64>,
    /// Method-specific facts about the rollout (LILAD's stability certificate, for example),
    /// kept verbatim in the results.
    pub details: Option<serde_json::Value>,
}

/// A method adapted to one test-time context.
pub trait AdaptedDynamics {
    /// Rolls out `steps` steps from each initial state.
    ///
    /// # Shapes
    /// - `initial_states`: `[S, dim]`
    /// - result: `S` rollouts of `[steps + 1, dim]`
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError>;
}

/// A fitted method that adapts to a test-time context.
pub trait DynamicsMethod {
    /// The method's name in tables (`icl`, `maml`, `cvar`, `stable-linear`, `lilad`).
    fn name(&self) -> &str;

    /// Adapts to one task's context (a method without test-time adaptation ignores it).
    fn adapt<'a>(
        &'a self,
        context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError>;
}

/// Why a method could not be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum EvaluationError {
    /// The method failed to adapt or roll out.
    #[error("{method}: {message}")]
    Method {
        /// The method's name.
        method: String,
        /// What went wrong.
        message: String,
    },
    /// A rollout of the wrong size.
    #[error("{method}: rollout {index} has {got} values, expected {expected} ([steps + 1, dim])")]
    RolloutShape {
        /// The method's name.
        method: String,
        /// Rollout index within the task.
        index: usize,
        /// Values returned.
        got: usize,
        /// Values expected.
        expected: usize,
    },
}

impl EvaluationError {
    /// A method failure with its message.
    pub fn method(method: impl Into<String>, message: impl std::fmt::Display) -> Self {
        Self::Method {
            method: method.into(),
            message: message.to_string(),
        }
    }
}

/// Mean and population standard deviation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Summary {
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
}

impl Summary {
    /// The summary of `values` (NaN for none; infinite values make the mean infinite).
    pub fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// The score of one rollout.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RolloutScore {
    /// Test task.
    pub task: usize,
    /// Initial state.
    pub initial_state: usize,
    /// Mean absolute error over steps `1..=T` and coordinates.
    pub mae: f64,
    /// Root mean square error over steps `1..=T` and coordinates.
    pub rmse: f64,
    /// Euclidean norm of the final predicted state.
    pub final_norm: f64,
    /// `final_norm <= converged_radius` (false for a non-finite state).
    pub converged: bool,
    /// The rollout left the floating-point range or ended farther from the origin than it
    /// started.
    pub diverged: bool,
    /// The method's details for this rollout.
    pub details: Option<serde_json::Value>,
}

/// A method's evaluation on one protocol.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    /// Method name.
    pub method: String,
    /// System name.
    pub system: String,
    /// Every rollout's score, task-major.
    pub rollouts: Vec<RolloutScore>,
    /// MAE over the rollouts.
    pub mae: Summary,
    /// RMSE over the rollouts.
    pub rmse: Summary,
    /// Share of rollouts that converged.
    pub converged_share: f64,
    /// Rollouts that diverged ([`RolloutScore::diverged`]).
    pub diverged: usize,
}

/// MAE and RMSE of a predicted rollout against the truth (both `[T + 1, d]`), step 0 left out.
#[track_caller]
pub fn rollout_errors(predicted: &[f64], truth: &[f64], dim: usize) -> (f64, f64) {
    assert_eq!(
        predicted.len(),
        truth.len(),
        "rollout and truth differ in length"
    );
    let (mut abs, mut sq) = (0.0, 0.0);
    let tail = dim.min(truth.len());
    for (p, t) in predicted[tail..].iter().zip(&truth[tail..]) {
        let e = p - t;
        abs += e.abs();
        sq += e * e;
    }
    let count = (truth.len() - tail).max(1) as f64;
    let (mae, rmse) = (abs / count, (sq / count).sqrt());
    // A rollout that left the floating-point range scores infinitely badly, not NaN.
    let fix = |v: f64| if v.is_nan() { f64::INFINITY } else { v };
    (fix(mae), fix(rmse))
}

/// `|x|`, the distance to the origin the converged and diverged checks use.
pub(crate) fn euclidean_norm(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// Whether a rollout `[T + 1, dim]` diverged: it left the floating-point range, or its last
/// state lies farther from the origin than its first.
#[track_caller]
pub fn diverged(states: &[f64], dim: usize) -> bool {
    assert!(
        dim > 0 && states.len() >= dim,
        "a rollout holds at least its initial state"
    );
    let last = &states[states.len() - dim..];
    states.iter().any(|v| !v.is_finite()) || euclidean_norm(last) > euclidean_norm(&states[..dim])
}

/// Evaluates `method` on every task and initial state of `protocol`.
pub fn evaluate(
    method: &dyn DynamicsMethod,
    protocol: &TestProtocol,
    converged_radius: f64,
) -> Result<Evaluation, EvaluationError> {
    let d = protocol.dim;
    let expected = (protocol.horizon + 1) * d;
    let mut rollouts = Vec::new();
    for (task_index, task) in protocol.tasks.iter().enumerate() {
        let context = ContextPairs {
            x: &task.context_x,
            y: &task.context_y,
            dim: d,
        };
        let adapted = method.adapt(context)?;
        let predicted = adapted.rollout(&protocol.initial_states, protocol.horizon)?;
        if predicted.len() != protocol.initial_state_count() {
            return Err(EvaluationError::method(
                method.name(),
                format!(
                    "returned {} rollouts for {} initial states",
                    predicted.len(),
                    protocol.initial_state_count()
                ),
            ));
        }
        for (s, rollout) in predicted.into_iter().enumerate() {
            if rollout.states.len() != expected {
                return Err(EvaluationError::RolloutShape {
                    method: method.name().to_string(),
                    index: s,
                    got: rollout.states.len(),
                    expected,
                });
            }
            let (mae, rmse) =
                rollout_errors(&rollout.states, protocol.ground_truth(task_index, s), d);
            let final_norm = euclidean_norm(&rollout.states[expected - d..]);
            rollouts.push(RolloutScore {
                task: task_index,
                initial_state: s,
                mae,
                rmse,
                final_norm,
                converged: final_norm <= converged_radius,
                diverged: diverged(&rollout.states, d),
                details: rollout.details,
            });
        }
    }
    let maes: Vec<f64> = rollouts.iter().map(|r| r.mae).collect();
    let rmses: Vec<f64> = rollouts.iter().map(|r| r.rmse).collect();
    let converged = rollouts.iter().filter(|r| r.converged).count();
    let diverged = rollouts.iter().filter(|r| r.diverged).count();
    Ok(Evaluation {
        diverged,
        method: method.name().to_string(),
        system: protocol.system.clone(),
        converged_share: converged as f64 / rollouts.len().max(1) as f64,
        mae: Summary::of(&maes),
        rmse: Summary::of(&rmses),
        rollouts,
    })
}
