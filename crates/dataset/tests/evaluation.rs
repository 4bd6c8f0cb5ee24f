//! The shared evaluation path counts diverged rollouts: ones that leave the floating-point
//! range or end farther from the origin than they started.

use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout, TestProtocol,
    evaluate,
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
