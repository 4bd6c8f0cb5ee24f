//! Properties of drawn tasks: equilibrium, convergence, beta against the true dynamics.

use lilad_systems::rng::{Purpose, stream};
use lilad_systems::{BUILTIN_SYSTEMS, InitialStateSampler, SystemSpec, spectral_radius_at_origin};
use proptest::prelude::*;

const DRAWS: usize = 200;

fn norm(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}

#[test]
fn every_drawn_task_has_its_equilibrium_at_the_origin() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let zero = vec![0.0; spec.dim()];
        for task in spec.draw_tasks(5, DRAWS) {
            assert_eq!(
                task.step(&zero),
                zero,
                "{name}: f(0) != 0 for parameters {:?}",
                task.params
            );
        }
    }
}

#[test]
fn drawn_parameters_are_physical_and_reproducible() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let many = spec.draw_tasks(9, 50);
        let few = spec.draw_tasks(9, 10);
        for (a, b) in few.iter().zip(&many) {
            assert_eq!(
                a.params, b.params,
                "{name}: task i must not depend on how many are drawn"
            );
        }
        for task in &many {
            for (v, &positive) in task.params.iter().zip(&spec.parameters.positive) {
                assert!(
                    !positive || *v > 0.0,
                    "{name}: non-physical draw {:?}",
                    task.params
                );
            }
        }
        assert_ne!(
            spec.draw_tasks(10, 1)[0].params,
            many[0].params,
            "{name}: seeds must matter"
        );
    }
}

#[test]
fn parameter_draws_follow_the_configured_gaussian() {
    // SP's parameters are at least 3 standard deviations from 0, so the positivity redraw leaves
    // the Gaussian's moments intact (DP's masses, 2.2 deviations from 0, come out truncated).
    let spec = SystemSpec::builtin("sp").unwrap();
    let draws: Vec<Vec<f64>> = (0..20_000)
        .map(|i| spec.draw_parameters(&mut stream(3, Purpose::Parameters, i)))
        .collect();
    for (k, (&mean, &var)) in spec
        .parameters
        .mean
        .iter()
        .zip(&spec.parameters.variance)
        .enumerate()
    {
        let m = draws.iter().map(|d| d[k]).sum::<f64>() / draws.len() as f64;
        let v = draws.iter().map(|d| (d[k] - m).powi(2)).sum::<f64>() / draws.len() as f64;
        let se = (var / draws.len() as f64).sqrt();
        assert!(
            (m - mean).abs() < 5.0 * se + 0.002,
            "parameter {k}: mean {m} vs {mean}"
        );
        assert!(
            (v / var - 1.0).abs() < 0.06,
            "parameter {k}: variance {v} vs {var}"
        );
    }
}

#[test]
fn rollouts_from_the_initial_state_box_converge_within_the_horizon() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let d = spec.dim();
        let mut total = 0;
        let mut converged = 0;
        for (i, task) in spec.draw_tasks(21, 100).iter().enumerate() {
            let x0s = spec.sample_initial_states(21, i as u64, 4);
            let traj = task.rollouts(&x0s, spec.horizon);
            let len = (spec.horizon + 1) * d;
            for t in traj.chunks(len) {
                total += 1;
                let end = norm(&t[len - d..]);
                if end <= spec.converged_radius {
                    converged += 1;
                }
                assert!(
                    end < norm(&t[..d]),
                    "{name}: a rollout grew: {:?}",
                    task.params
                );
            }
        }
        let share = converged as f64 / total as f64;
        assert!(
            share >= 0.99,
            "{name}: only {:.1}% of rollouts converged",
            100.0 * share
        );
    }
}

#[test]
fn beta_fits_the_true_dynamics() {
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let tasks = spec.draw_tasks(33, DRAWS);
        let fitting = tasks
            .iter()
            .filter(|t| spectral_radius_at_origin(t).powi(2) < spec.beta)
            .count();
        assert!(
            fitting * 100 >= 99 * DRAWS,
            "{name}: rho^2 < beta for only {fitting} of {DRAWS} tasks"
        );
    }
}

#[test]
fn spectral_radius_of_a_linear_map_is_exact() {
    // Pendulum linearised at 0 with the Euler map: J = [[1, h], [-k h, 1 - c h]].
    let mut spec = SystemSpec::builtin("sp").unwrap();
    spec.discretisation.scheme = lilad_systems::Scheme::Euler;
    spec.discretisation.substeps = 1;
    spec.discretisation.dt = 0.01;
    let task = spec.task(&[9.8, 3.0, 0.5]).unwrap();
    let (k, c, h): (f64, f64, f64) = (9.8 / 3.0, 0.5 / 9.0, 0.01);
    // Eigenvalues 1 + h mu with mu^2 + c mu + k = 0 (complex): |.|^2 = (1 - c h / 2)^2 + h^2 (k - c^2 / 4).
    let expected = ((1.0 - c * h / 2.0).powi(2) + h * h * (k - c * c / 4.0)).sqrt();
    assert!((spectral_radius_at_origin(&task) - expected).abs() < 1e-8);
}

#[test]
fn seir_keeps_each_population_on_its_conservation_manifold() {
    let spec = SystemSpec::builtin("seir").unwrap();
    for (i, task) in spec.draw_tasks(4, 20).iter().enumerate() {
        let x0s = spec.sample_initial_states(4, i as u64, 4);
        for x in task.rollouts(&x0s, spec.horizon).chunks(8) {
            for population in x.chunks(4) {
                assert!(
                    population.iter().sum::<f64>().abs() < 1e-12,
                    "S + E + I + R~ drifted: {population:?}"
                );
                assert!(
                    population[..3].iter().all(|&v| v >= -1e-12),
                    "negative compartment: {population:?}"
                );
            }
        }
    }
}

proptest! {
    #[test]
    fn initial_states_lie_in_their_sampler_set(seed in any::<u64>(), index in 0u64..1000) {
        for name in BUILTIN_SYSTEMS {
            let spec = SystemSpec::builtin(name).unwrap();
            let x = spec.sample_initial_states(seed, index, 3);
            match &spec.initial_states {
                InitialStateSampler::Box { low, high } => {
                    for s in x.chunks(spec.dim()) {
                        for ((v, lo), hi) in s.iter().zip(low).zip(high) {
                            prop_assert!(lo <= v && v <= hi);
                        }
                    }
                }
                InitialStateSampler::Cube { low, high } => {
                    prop_assert!(x.iter().all(|v| low <= v && v <= high));
                }
                InitialStateSampler::SeirSimplex { max_total } => {
                    for population in x.chunks(4) {
                        let outside: f64 = population[..3].iter().sum();
                        prop_assert!(population[..3].iter().all(|&v| v >= 0.0));
                        prop_assert!(outside <= max_total + 1e-12);
                        prop_assert!((population[3] + outside).abs() < 1e-15);
                    }
                }
            }
        }
    }

    #[test]
    fn a_step_is_finite_and_moves_towards_the_origin_on_average(seed in any::<u64>()) {
        // Not every step contracts (pendulums swing), but over the horizon every system loses norm.
        for name in BUILTIN_SYSTEMS {
            let spec = SystemSpec::builtin(name).unwrap();
            let task = &spec.draw_tasks(seed, 1)[0];
            let x0 = spec.sample_initial_states(seed, 0, 1);
            let traj = task.rollout(&x0, spec.horizon);
            prop_assert!(traj.iter().all(|v| v.is_finite()));
            let d = spec.dim();
            prop_assert!(norm(&traj[traj.len() - d..]) <= norm(&x0) + 1e-12);
        }
    }
}
