//! The integrator: RK4 order and bookkeeping of sub-steps.

use lilad_systems::{Discretisation, Scheme, SystemSpec, Task};

fn with_substeps(task: &Task, scheme: Scheme, substeps: usize) -> Task {
    let mut t = task.clone();
    t.discretisation = Discretisation {
        scheme,
        dt: task.discretisation.dt,
        substeps,
    };
    t
}

fn error(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

#[test]
fn rk4_error_drops_sixteenfold_when_the_step_halves() {
    for name in ["sp", "dp", "mg", "seir"] {
        let spec = SystemSpec::builtin(name).unwrap();
        let task = spec.task(&spec.nominal_parameters()).unwrap();
        let x0 = spec.sample_initial_states(3, 0, 1);
        // Reference: far finer steps over one long interval so the error is well above rounding.
        let mut long = task.clone();
        long.discretisation.dt *= 4.0;
        let reference = with_substeps(&long, Scheme::Rk4, 4096).step(&x0);
        let coarse = error(&with_substeps(&long, Scheme::Rk4, 16).step(&x0), &reference);
        let fine = error(&with_substeps(&long, Scheme::Rk4, 32).step(&x0), &reference);
        let ratio = coarse / fine;
        assert!(
            (12.0..20.0).contains(&ratio),
            "{name}: RK4 error ratio {ratio} (coarse {coarse:e}, fine {fine:e})"
        );
    }
}

#[test]
fn euler_error_halves_when_the_step_halves() {
    let spec = SystemSpec::builtin("sp").unwrap();
    let task = spec.task(&spec.nominal_parameters()).unwrap();
    let x0 = [0.7, -0.3];
    let reference = with_substeps(&task, Scheme::Rk4, 2048).step(&x0);
    let coarse = error(
        &with_substeps(&task, Scheme::Euler, 64).step(&x0),
        &reference,
    );
    let fine = error(
        &with_substeps(&task, Scheme::Euler, 128).step(&x0),
        &reference,
    );
    let ratio = coarse / fine;
    assert!((1.8..2.2).contains(&ratio), "Euler error ratio {ratio}");
}

#[test]
fn rollout_applies_the_map_repeatedly() {
    let spec = SystemSpec::builtin("dp").unwrap();
    let task = spec.task(&spec.nominal_parameters()).unwrap();
    let x0 = [0.3, 0.0, -0.2, 0.1];
    let traj = task.rollout(&x0, 5);
    assert_eq!(&traj[..4], &x0);
    for k in 0..5 {
        assert_eq!(
            task.step(&traj[k * 4..(k + 1) * 4]),
            &traj[(k + 1) * 4..(k + 2) * 4]
        );
    }
    // The parallel batch gives the same trajectories as one at a time.
    let x0s = spec.sample_initial_states(11, 0, 9);
    let batch = task.rollouts(&x0s, 5);
    for (s, x0) in x0s.chunks(4).enumerate() {
        assert_eq!(&batch[s * 24..(s + 1) * 24], &task.rollout(x0, 5)[..]);
    }
}

#[test]
fn rollouts_of_many_tasks_match_one_at_a_time() {
    let spec = SystemSpec::builtin("mg").unwrap();
    let tasks = spec.draw_tasks(2, 3);
    let x0s = spec.sample_initial_states(2, 0, 4);
    let all = lilad_systems::rollout_tasks(&tasks, &x0s, 7);
    let len = 8 * 5;
    assert_eq!(all.len(), 3 * 4 * len);
    for (t, task) in tasks.iter().enumerate() {
        for (s, x0) in x0s.chunks(5).enumerate() {
            let k = t * 4 + s;
            assert_eq!(&all[k * len..(k + 1) * len], &task.rollout(x0, 7)[..]);
        }
    }
}
