//! The shared evaluation path counts diverged rollouts: ones that leave the floating-point
//! range or end farther from the origin than they started. Several protocols evaluated at once
//! give each protocol's evaluation alone, adapting once to a context they share.

use std::sync::atomic::{AtomicUsize, Ordering};

use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout, TestProtocol,
    evaluate, evaluate_protocols,
};
use lilad_systems::SystemSpec;

/// `x_{k+1} = factor x_k`, ignoring the context.
struct Scaling(f64);

impl DynamicsMethod for Scaling {
    fn name(&self) -> &str {
        "scaling"
    }

    fn adapt<'a>(
        &'a self,
        _context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError> {
        Ok(Box::new(Scaling(self.0)))
    }
}

impl AdaptedDynamics for Scaling {
    fn rollout(
        &self,
        initial_states: &[f64],
        steps: usize,
    ) -> Result<Vec<MethodRollout>, EvaluationError> {
        Ok(initial_states
            .chunks(2)
            .map(|x0| {
                let mut states = x0.to_vec();
                for k in 0..steps {
                    let next: Vec<f64> = states[2 * k..2 * k + 2]
                        .iter()
                        .map(|v| v * self.0)
                        .collect();
                    states.extend(next);
                }
                MethodRollout {
                    states,
                    details: None,
                }
            })
            .collect())
    }
}

#[test]
fn rollouts_that_blow_up_or_grow_count_as_diverged() {
    let spec = SystemSpec::builtin("sp").unwrap();
    let protocol = TestProtocol::with_context_pairs(&spec, 4);
    let rollouts = protocol.tasks.len() * protocol.initial_state_count();
    // 1e3 per step leaves the f64 range within the horizon: infinite, then NaN.
    let blown = evaluate(&Scaling(1e3), &protocol, spec.converged_radius).unwrap();
    assert_eq!(blown.diverged, rollouts);
    assert!(blown.rollouts.iter().all(|r| r.diverged && !r.converged));
    assert_eq!(blown.mae.mean, f64::INFINITY);
    // Growing by 1% a step stays finite but ends farther out than it started.
    let growing = evaluate(&Scaling(1.01), &protocol, spec.converged_radius).unwrap();
    assert!(growing.rollouts.iter().all(|r| r.mae.is_finite()));
    assert_eq!(growing.diverged, rollouts);
    // Contracting does not diverge, and converges.
    let contracting = evaluate(&Scaling(0.5), &protocol, spec.converged_radius).unwrap();
    assert_eq!(contracting.diverged, 0);
    assert_eq!(contracting.converged_share, 1.0);
    // The identity ends exactly where it started: not farther out, so not diverged.
    let identity = evaluate(&Scaling(1.0), &protocol, spec.converged_radius).unwrap();
    assert_eq!(identity.diverged, 0);
}

/// `x_{k+1} = a x_k` with `a = 0.9 tanh(sum y / sum x)` of the context: rollouts that tell
/// contexts apart. Counts its adaptations; fails on a context whose first value is in `fail_at`.
struct ContextFactor {
    adaptations: AtomicUsize,
    fail_at: Vec<f32>,
}

impl ContextFactor {
    fn new(fail_at: Vec<f32>) -> Self {
        Self {
            adaptations: AtomicUsize::new(0),
            fail_at,
        }
    }

    fn adaptations(&self) -> usize {
        self.adaptations.load(Ordering::SeqCst)
    }
}

impl DynamicsMethod for ContextFactor {
    fn name(&self) -> &str {
        "context-factor"
    }

    fn adapt<'a>(
        &'a self,
        context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError> {
        self.adaptations.fetch_add(1, Ordering::SeqCst);
        if self.fail_at.contains(&context.x[0]) {
            return Err(EvaluationError::method(
                self.name(),
                format!("context starting at {}", context.x[0]),
            ));
        }
        let sum = |v: &[f32]| v.iter().map(|&v| f64::from(v)).sum::<f64>();
        Ok(Box::new(Scaling(
            0.9 * (sum(context.y) / sum(context.x)).tanh(),
        )))
    }
}

#[test]
fn protocols_evaluated_together_give_each_alone_and_adapt_once_to_a_shared_context() {
    let spec = SystemSpec::builtin("sp").unwrap();
    let in_box = TestProtocol::with_context_pairs(&spec, 4);
    let out_of_box = TestProtocol::out_of_box(&spec, 4);
    let tasks = in_box.tasks.len();
    assert!(tasks >= 3, "the test needs a few tasks, sp has {tasks}");
    let radius = spec.converged_radius;

    let alone = ContextFactor::new(Vec::new());
    let expected = [
        evaluate(&alone, &in_box, radius).unwrap(),
        evaluate(&alone, &out_of_box, radius).unwrap(),
    ];
    assert_eq!(alone.adaptations(), 2 * tasks);
    // The factor differs between tasks, so a rollout under another task's context would show.
    let first_steps: Vec<f64> = expected[0]
        .rollouts
        .iter()
        .filter(|r| r.initial_state == 0)
        .map(|r| r.mae)
        .collect();
    assert!(first_steps.windows(2).any(|w| w[0] != w[1]));

    let together = ContextFactor::new(Vec::new());
    let evaluations = evaluate_protocols(&together, &[&in_box, &out_of_box], radius).unwrap();
    assert_eq!(evaluations, expected);
    assert_eq!(
        together.adaptations(),
        tasks,
        "one adaptation per shared context"
    );
    // Task-major order, every task and initial state once.
    let order: Vec<(usize, usize)> = evaluations[1]
        .rollouts
        .iter()
        .map(|r| (r.task, r.initial_state))
        .collect();
    let states = out_of_box.initial_state_count();
    let task_major: Vec<(usize, usize)> = (0..tasks)
        .flat_map(|t| (0..states).map(move |s| (t, s)))
        .collect();
    assert_eq!(order, task_major);

    // A protocol whose task 1 has another context adapts to that one anew.
    let mut changed = out_of_box.clone();
    for v in &mut changed.tasks[1].context_y {
        *v *= 0.5;
    }
    let mixed = ContextFactor::new(Vec::new());
    let evaluations = evaluate_protocols(&mixed, &[&in_box, &changed], radius).unwrap();
    assert_eq!(mixed.adaptations(), tasks + 1);
    assert_eq!(evaluations[0], expected[0]);
    assert_eq!(evaluations[1], evaluate(&mixed, &changed, radius).unwrap());
    assert_ne!(evaluations[1], expected[1]);
}

#[test]
fn a_failing_task_fails_the_evaluation_with_the_first_failing_tasks_error() {
    let spec = SystemSpec::builtin("sp").unwrap();
    let protocol = TestProtocol::with_context_pairs(&spec, 4);
    let first_value = |task: usize| protocol.tasks[task].context_x[0];
    // Two tasks fail; the one first in task order is reported, whichever thread ran it.
    let late = protocol.tasks.len() - 1;
    assert_ne!(first_value(1), first_value(late));
    let method = ContextFactor::new(vec![first_value(late), first_value(1)]);
    let err = evaluate_protocols(&method, &[&protocol, &protocol], spec.converged_radius)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("context starting at {}", first_value(1))),
        "{err}"
    );
    // Alone, the later task's failure is the one reported.
    let method = ContextFactor::new(vec![first_value(late)]);
    let err = evaluate(&method, &protocol, spec.converged_radius)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("context starting at {}", first_value(late))),
        "{err}"
    );
}
