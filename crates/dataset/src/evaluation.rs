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

use rayon::prelude::*;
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
///
/// `Sync`: [`evaluate`] adapts to several tasks' contexts at once, from several threads.
pub trait DynamicsMethod: Sync {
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

impl Evaluation {
    /// One evaluation of the rollouts of several (one per training seed, of the same method
    /// and system), in their order: the summaries over all of them. Of one evaluation, that
    /// evaluation itself.
    ///
    /// # Panics
    ///
    /// If `evaluations` is empty.
    #[track_caller]
    pub fn pooled(evaluations: &[Evaluation]) -> Evaluation {
        match evaluations {
            [] => panic!("pooling needs at least one evaluation"),
            [one] => one.clone(),
            [first, ..] => {
                let rollouts = evaluations
                    .iter()
                    .flat_map(|e| e.rollouts.iter().cloned())
                    .collect();
                summarise(&first.method, &first.system, rollouts)
            }
        }
    }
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
///
/// The same as [`evaluate_protocols`] with one protocol.
pub fn evaluate(
    method: &dyn DynamicsMethod,
    protocol: &TestProtocol,
    converged_radius: f64,
) -> Result<Evaluation, EvaluationError> {
    let mut evaluations = evaluate_protocols(method, &[protocol], converged_radius)?;
    Ok(evaluations.pop().expect("one evaluation per protocol"))
}

/// Evaluates `method` on several protocols of one system, one [`Evaluation`] per protocol in
/// their order.
///
/// Task `i` is adapted to once for protocols in a row whose task `i` has the same context (the
/// out-of-box protocol shares the in-box one's tasks and contexts), and rolled out from each
/// protocol's initial states; a task with another context than the protocol's before is
/// adapted to anew. Tasks are evaluated in parallel: a task's rollouts depend on its context
/// and initial states alone, so the scores are those of one task after the other, in task
/// order (the first failing task's error, if any).
pub fn evaluate_protocols(
    method: &dyn DynamicsMethod,
    protocols: &[&TestProtocol],
    converged_radius: f64,
) -> Result<Vec<Evaluation>, EvaluationError> {
    let tasks = protocols.iter().map(|p| p.tasks.len()).max().unwrap_or(0);
    // [task][protocol]: the task's scores under each protocol that has it.
    // Collected in full before the errors are looked at: rayon's own `Result` collection
    // keeps whichever error a thread met first, not the first task's.
    let per_task: Vec<Vec<Vec<RolloutScore>>> = (0..tasks)
        .into_par_iter()
        .map(|task_index| score_task(method, protocols, task_index, converged_radius))
        .collect::<Vec<_>>()
        .into_iter()
        .collect::<Result<_, _>>()?;
    // Each protocol's scores, task-major, moved out of the per-task lists.
    let mut rollouts: Vec<Vec<RolloutScore>> = protocols.iter().map(|_| Vec::new()).collect();
    for task_scores in per_task {
        for (into, scores) in rollouts.iter_mut().zip(task_scores) {
            into.extend(scores);
        }
    }
    Ok(protocols
        .iter()
        .zip(rollouts)
        .map(|(protocol, rollouts)| summarise(method.name(), &protocol.system, rollouts))
        .collect())
}

/// Task `task_index`'s scores under each protocol, `[protocol][initial state]` (empty for a
/// protocol with fewer tasks), adapting anew only where the context differs from the one
/// adapted to last.
fn score_task(
    method: &dyn DynamicsMethod,
    protocols: &[&TestProtocol],
    task_index: usize,
    converged_radius: f64,
) -> Result<Vec<Vec<RolloutScore>>, EvaluationError> {
    // The context adapted to last and the adapted model.
    let mut adapted: Option<(ContextPairs<'_>, Box<dyn AdaptedDynamics + '_>)> = None;
    let mut scores = Vec::with_capacity(protocols.len());
    for protocol in protocols {
        let Some(task) = protocol.tasks.get(task_index) else {
            scores.push(Vec::new());
            continue;
        };
        let context = ContextPairs {
            x: &task.context_x,
            y: &task.context_y,
            dim: protocol.dim,
        };
        let same_context = adapted.as_ref().is_some_and(|(last, _)| {
            last.dim == context.dim && last.x == context.x && last.y == context.y
        });
        if !same_context {
            adapted = Some((context, method.adapt(context)?));
        }
        let (_, dynamics) = adapted.as_ref().expect("adapted above");
        scores.push(score_rollouts(
            method,
            dynamics.as_ref(),
            protocol,
            task_index,
            converged_radius,
        )?);
    }
    Ok(scores)
}

/// The rollouts of `dynamics` from every initial state of `protocol`, scored against task
/// `task_index`'s ground truth.
fn score_rollouts(
    method: &dyn DynamicsMethod,
    dynamics: &dyn AdaptedDynamics,
    protocol: &TestProtocol,
    task_index: usize,
    converged_radius: f64,
) -> Result<Vec<RolloutScore>, EvaluationError> {
    let d = protocol.dim;
    let expected = (protocol.horizon + 1) * d;
    let predicted = dynamics.rollout(&protocol.initial_states, protocol.horizon)?;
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
    predicted
        .into_iter()
        .enumerate()
        .map(|(s, rollout)| {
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
            Ok(RolloutScore {
                task: task_index,
                initial_state: s,
                mae,
                rmse,
                final_norm,
                converged: final_norm <= converged_radius,
                diverged: diverged(&rollout.states, d),
                details: rollout.details,
            })
        })
        .collect()
}

/// The evaluation of `rollouts`: their scores and the summaries over them.
fn summarise(method: &str, system: &str, rollouts: Vec<RolloutScore>) -> Evaluation {
    let maes: Vec<f64> = rollouts.iter().map(|r| r.mae).collect();
    let rmses: Vec<f64> = rollouts.iter().map(|r| r.rmse).collect();
    let converged = rollouts.iter().filter(|r| r.converged).count();
    let diverged = rollouts.iter().filter(|r| r.diverged).count();
    Evaluation {
        diverged,
        method: method.to_string(),
        system: system.to_string(),
        converged_share: converged as f64 / rollouts.len().max(1) as f64,
        mae: Summary::of(&maes),
        rmse: Summary::of(&rmses),
        rollouts,
    }
}
