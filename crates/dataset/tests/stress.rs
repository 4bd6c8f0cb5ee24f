//! The stress sweep's cells: scaled initial states (SEIR on its manifold), contexts of the
//! configured length, noise of the configured size, the longer horizon, and a rollout made to
//! blow up counted as diverged.

use lilad_dataset::stress::{coordinate_rms, with_context_noise};
use lilad_dataset::{
    AdaptedDynamics, ContextPairs, DynamicsMethod, EvaluationError, MethodRollout, StressAxis,
    StressSweep, TestProtocol, evaluate_protocols,
};
use lilad_systems::SystemSpec;

/// A system with few test tasks, for speed.
fn spec(name: &str, tasks: usize) -> SystemSpec {
    let mut spec = SystemSpec::builtin(name).unwrap();
    spec.test.tasks = tasks;
    spec
}

#[test]
fn every_cell_moves_its_axis_and_keeps_the_base_elsewhere() {
    let spec = spec("sp", 3);
    let sweep = StressSweep::new(&spec, 32);
    assert_eq!(sweep.horizon, 4 * spec.horizon);
    let base = &sweep.protocols[0];
    assert_eq!(base.horizon, sweep.horizon);
    assert_eq!(
        base,
        &TestProtocol::with_context_pairs(
            &{
                let mut long = spec.clone();
                long.horizon *= 4;
                long
            },
            32
        )
    );
    let values = |axis| sweep.axis(axis).map(|c| c.value).collect::<Vec<_>>();
    assert_eq!(values(StressAxis::Scale), vec![1.0, 2.0, 3.0, 5.0]);
    // The model's own length among the configured ones, sorted.
    assert_eq!(values(StressAxis::ContextPairs), vec![4.0, 8.0, 16.0, 32.0]);
    assert_eq!(values(StressAxis::Noise), vec![0.0, 0.01, 0.05, 0.1]);
    // Base cells share the base protocol; the others have one each: 1 + 3 + 3 + 3.
    assert_eq!(sweep.protocols.len(), 10);
    for cell in &sweep.cells {
        let p = &sweep.protocols[cell.protocol];
        assert_eq!(p.tasks.len(), 3);
        assert_eq!(p.horizon, sweep.horizon);
        match cell.axis {
            StressAxis::Scale => {
                let expected: Vec<f64> =
                    base.initial_states.iter().map(|v| v * cell.value).collect();
                assert_eq!(p.initial_states, expected, "scale {}", cell.value);
                assert_eq!(p.context_pairs, 32);
                assert_eq!(p.tasks[1].context_x, base.tasks[1].context_x);
            }
            StressAxis::ContextPairs => {
                let n = cell.value as usize;
                assert_eq!(p.context_pairs, n);
                assert!(p.tasks.iter().all(|t| t.context_x.len() == n * 2));
                assert!(p.tasks.iter().all(|t| t.context_y.len() == n * 2));
                assert_eq!(p.initial_states, base.initial_states);
                assert_eq!(p.tasks[2].ground_truth, base.tasks[2].ground_truth);
                // The context of n pairs is the one the protocol draws with n pairs.
                let drawn = TestProtocol::with_context_pairs(&spec, n);
                assert_eq!(p.tasks[0].context_x, drawn.tasks[0].context_x);
            }
            StressAxis::Noise => {
                assert_eq!(p.context_pairs, 32);
                assert_eq!(p.tasks[0].ground_truth, base.tasks[0].ground_truth);
                if cell.value == 0.0 {
                    assert_eq!(cell.protocol, 0);
                } else {
                    assert_ne!(p.tasks[0].context_x, base.tasks[0].context_x);
                }
            }
        }
    }
}

#[test]
fn the_ground_truth_of_a_scaled_cell_starts_from_its_scaled_states() {
    let spec = spec("mg", 2);
    let sweep = StressSweep::new(&spec, 16);
    let cell = sweep
        .axis(StressAxis::Scale)
        .find(|c| c.value == 3.0)
        .unwrap();
    let p = &sweep.protocols[cell.protocol];
    let d = spec.dim();
    for task in 0..p.tasks.len() {
        for s in 0..p.initial_state_count() {
            let truth = p.ground_truth(task, s);
            assert_eq!(truth.len(), (sweep.horizon + 1) * d);
            assert_eq!(&truth[..d], p.initial_state(s));
        }
    }
}

#[test]
fn seir_scales_its_infected_compartments_and_stays_on_its_manifold() {
    let spec = spec("seir", 1);
    let sweep = StressSweep::new(&spec, 16);
    let base = &sweep.protocols[0];
    for cell in sweep.axis(StressAxis::Scale) {
        let p = &sweep.protocols[cell.protocol];
        for s in 0..p.initial_state_count() {
            let (x, x0) = (p.initial_state(s), base.initial_state(s));
            for population in 0..2 {
                let [sus, exp, inf, rem] = [0, 1, 2, 3].map(|k| x[4 * population + k]);
                // S unchanged, E and I scaled, R~ = -(S + E + I).
                assert_eq!(sus, x0[4 * population]);
                assert_eq!(exp, x0[4 * population + 1] * cell.value);
                assert_eq!(inf, x0[4 * population + 2] * cell.value);
                assert!((sus + exp + inf + rem).abs() < 1e-12, "{x:?}");
            }
        }
    }
}

#[test]
fn context_noise_has_the_configured_size_and_is_the_same_every_time() {
    let spec = spec("dp", 4);
    let base = TestProtocol::with_context_pairs(&spec, 128);
    let level = 0.05;
    let noisy = with_context_noise(&base, level, spec.test.seed, 2);
    assert_eq!(noisy, with_context_noise(&base, level, spec.test.seed, 2));
    assert_ne!(noisy, with_context_noise(&base, level, spec.test.seed, 3));
    let d = spec.dim();
    // Per coordinate: the noise's RMS over every task's states and next states, in units of
    // that task's coordinate RMS, is `level` (4 x 256 draws a coordinate: within 10%).
    for k in 0..d {
        let (mut sum, mut n) = (0.0, 0);
        for (b, t) in base.tasks.iter().zip(&noisy.tasks) {
            let rms = coordinate_rms(&b.context_x, &b.context_y, d);
            let pairs = b
                .context_x
                .iter()
                .zip(&t.context_x)
                .chain(b.context_y.iter().zip(&t.context_y));
            for (j, (clean, dirty)) in pairs.enumerate() {
                if j % d == k {
                    let e = f64::from(*dirty) - f64::from(*clean);
                    sum += (e / rms[k]).powi(2);
                    n += 1;
                }
            }
        }
        let measured = (sum / n as f64).sqrt();
        assert!(
            (measured / level - 1.0).abs() < 0.1,
            "coordinate {k}: noise RMS {measured} for level {level}"
        );
    }
    // Nothing else moves.
    assert_eq!(noisy.initial_states, base.initial_states);
    assert_eq!(noisy.tasks[3].ground_truth, base.tasks[3].ground_truth);
}

/// A method whose rollouts double the state each step: blows up from any non-zero state.
struct Doubling;

struct Doubled;

impl DynamicsMethod for Doubling {
    fn name(&self) -> &str {
        "doubling"
    }
    fn adapt<'a>(
        &'a self,
        _context: ContextPairs<'_>,
    ) -> Result<Box<dyn AdaptedDynamics + 'a>, EvaluationError> {
        Ok(Box::new(Doubled))
    }
}

impl AdaptedDynamics for Doubled {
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
                    let next: Vec<f64> = states[2 * k..2 * k + 2].iter().map(|v| 2.0 * v).collect();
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
fn a_rollout_made_to_blow_up_is_counted_as_diverged_in_every_cell() {
    let spec = spec("sp", 2);
    let sweep = StressSweep::new(&spec, 8);
    let protocols: Vec<&TestProtocol> = sweep.protocols.iter().collect();
    let evaluations = evaluate_protocols(&Doubling, &protocols, spec.converged_radius).unwrap();
    assert_eq!(evaluations.len(), sweep.protocols.len());
    for e in &evaluations {
        assert_eq!(e.diverged, e.rollouts.len());
        assert!(e.rollouts.iter().all(|r| r.diverged && !r.converged));
        assert!(e.mae.mean.is_infinite());
    }
}
