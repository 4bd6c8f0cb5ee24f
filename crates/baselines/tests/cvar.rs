//! CVaR: the value-at-risk variables of the nested objective converge to the quantiles,
//! training, the method interface, saving and configuration errors.

mod common;

use common::{linear_tasks, task_set};
use lilad_baselines::{
    BaselineError, CvarConfig, CvarModel, MlpConfig, SampleVar, nested_cvar, train_cvar_on,
};
use lilad_dataset::{ContextPairs, DynamicsMethod};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn device() -> Device {
    BackendKind::default().device()
}

/// The `ceil(a n)`-th smallest value: the `a`-quantile, the unique value at risk when `a n` is
/// not an integer.
fn quantile(values: &[f64], a: f64) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted[(a * values.len() as f64).ceil() as usize - 1]
}

/// `CVaR_a` of equally likely values, Rockafellar-Uryasev at the quantile.
fn cvar(values: &[f64], a: f64) -> f64 {
    let q = quantile(values, a);
    q + values.iter().map(|v| (v - q).max(0.0)).sum::<f64>() / ((1.0 - a) * values.len() as f64)
}

/// Minimises the nested objective over the `tau`s alone, for fixed losses `[tasks, n]`, by
/// subgradient descent with a decaying step. Returns `(tau_1, tau_2)`.
fn fit_taus(losses: &[f32], tasks: usize, per_task_tau: bool, a1: f64, a2: f64) -> (Vec<f32>, f32) {
    let device = device().autodiff();
    let n = losses.len() / tasks;
    let losses = tensor_from_f32(losses, [tasks, n], &device);
    let count = if per_task_tau { tasks } else { 1 };
    let mut tau_1 = vec![0f32; count];
    let mut tau_2 = 0f32;
    for t in 0..6000 {
        let t1 = tensor_from_f32(&tau_1, [count], &device).require_grad();
        let t2 = tensor_from_f32(&[tau_2], [1], &device).require_grad();
        let objective = nested_cvar(losses.clone(), t1.clone(), t2.clone(), a1, a2);
        let grads = objective.backward();
        let g1 = tensor_to_vec(t1.grad(&grads).unwrap());
        let g2 = tensor_to_vec(t2.grad(&grads).unwrap())[0];
        let step = 0.3 / (1.0 + t as f32 / 50.0);
        for (tau, g) in tau_1.iter_mut().zip(g1) {
            *tau -= step * g.signum() * g.abs().min(1.0);
        }
        tau_2 -= step * g2.signum() * g2.abs().min(1.0);
    }
    (tau_1, tau_2)
}

fn random_losses(seed: u64, count: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count).map(|_| rng.random_range(0.0..2.0f32)).collect()
}

fn rows(losses: &[f32], n: usize) -> Vec<Vec<f64>> {
    losses
        .chunks(n)
        .map(|r| r.iter().map(|&v| f64::from(v)).collect())
        .collect()
}

const TOLERANCE: f64 = 2e-2;

#[test]
fn per_task_taus_converge_to_the_sample_and_task_quantiles() {
    // 5 tasks x 10 losses; a_1 n = 7.5 and a_2 M = 1.5 are not integers, so both quantiles
    // are unique minimisers.
    let (tasks, n, a1, a2) = (5, 10, 0.75, 0.3);
    let losses = random_losses(1, tasks * n);
    let (tau_1, tau_2) = fit_taus(&losses, tasks, true, a1, a2);
    let rows = rows(&losses, n);
    let risks: Vec<f64> = rows.iter().map(|row| cvar(row, a1)).collect();
    let q = quantile(&risks, a2);
    assert!(
        (f64::from(tau_2) - q).abs() < TOLERANCE,
        "tau_2 {tau_2}, quantile of the task CVaRs {q}"
    );
    // A task in the task-level tail (risk above tau_2) has its tau_1 at its own
    // a_1-quantile; the objective does not depend on the tau_1 of the others, as long as
    // their risk stays out of the tail.
    let mut in_tail = 0;
    for (i, (row, tau)) in rows.iter().zip(&tau_1).enumerate() {
        let tau = f64::from(*tau);
        if risks[i] > q + TOLERANCE {
            in_tail += 1;
            let quantile = quantile(row, a1);
            assert!(
                (tau - quantile).abs() < TOLERANCE,
                "task {i}: tau_1 {tau}, quantile {quantile}"
            );
        } else {
            let risk =
                tau + row.iter().map(|l| (l - tau).max(0.0)).sum::<f64>() / ((1.0 - a1) * n as f64);
            assert!(
                risk <= q + TOLERANCE,
                "task {i}: risk {risk} entered the tail"
            );
        }
    }
    assert_eq!(in_tail, 3);
}

#[test]
fn shared_tau_converges_to_the_quantiles() {
    let (n, a1, a2) = (10, 0.75, 0.7);
    // One task: tau_1 is its a_1-quantile and tau_2 its CVaR (the only task risk).
    let losses = random_losses(2, n);
    let (tau_1, tau_2) = fit_taus(&losses, 1, false, a1, a2);
    let row = &rows(&losses, n)[0];
    let q = quantile(row, a1);
    assert!(
        (f64::from(tau_1[0]) - q).abs() < TOLERANCE,
        "tau_1 {}, quantile {q}",
        tau_1[0]
    );
    let risk = cvar(row, a1);
    assert!(
        (f64::from(tau_2) - risk).abs() < TOLERANCE,
        "tau_2 {tau_2}, CVaR {risk}"
    );

    // Several tasks whose losses are the same values in other orders, and a shift of them:
    // tau_2 is the a_2-quantile of the task risks R_i(tau_1) at the learned shared tau_1.
    let tasks = 5;
    let base = random_losses(3, n);
    let mut losses = Vec::new();
    for i in 0..tasks {
        let mut row = base.clone();
        row.rotate_left(i);
        losses.extend(row.iter().map(|v| v + 0.1 * i as f32));
    }
    let (tau_1, tau_2) = fit_taus(&losses, tasks, false, a1, a2);
    let t1 = f64::from(tau_1[0]);
    let risks: Vec<f64> = rows(&losses, n)
        .iter()
        .map(|row| {
            t1 + row.iter().map(|l| (l - t1).max(0.0)).sum::<f64>() / ((1.0 - a1) * n as f64)
        })
        .collect();
    let q = quantile(&risks, a2);
    assert!(
        (f64::from(tau_2) - q).abs() < TOLERANCE,
        "tau_2 {tau_2}, quantile of R_i {q}"
    );
}

#[test]
fn nested_cvar_of_equal_losses_is_that_loss() {
    let device = device();
    let losses = tensor_from_f32(&[0.5f32; 12], [3, 4], &device);
    let zero = Tensor::<1>::zeros([1], &device);
    let value = tensor_to_vec(nested_cvar(
        losses,
        zero.clone() + 0.5,
        zero + 0.5,
        0.9,
        0.8,
    ))[0];
    assert!((value - 0.5).abs() < 1e-6, "{value}");
}

fn training_config(sample_var: SampleVar, steps: usize) -> CvarConfig {
    CvarConfig {
        mlp: MlpConfig {
            hidden: vec![16],
            ..MlpConfig::default()
        },
        sample_level: 0.8,
        task_level: 0.7,
        sample_var,
        learning_rate: 1e-2,
        tasks_per_batch: 4,
        pairs_per_task: 16,
        steps,
        seed: 3,
        ..CvarConfig::default()
    }
}

#[test]
fn training_lowers_the_objective_and_the_model_ignores_the_context() {
    let train = linear_tasks(21, 8, 30, 0.2);
    for sample_var in [SampleVar::Shared, SampleVar::PerTask] {
        let mut objectives = Vec::new();
        let config = training_config(sample_var, 200);
        let model = train_cvar_on(&task_set(&train), &config, &device(), |p| {
            objectives.push(p.objective)
        })
        .unwrap();
        let first: f32 = objectives[..10].iter().sum::<f32>() / 10.0;
        let last: f32 = objectives[objectives.len() - 10..].iter().sum::<f32>() / 10.0;
        assert!(
            last < 0.6 * first,
            "{sample_var:?}: objective {first} -> {last}"
        );
        let (tau_1, tau_2) = model.taus();
        let expected = if sample_var == SampleVar::Shared {
            1
        } else {
            8
        };
        assert_eq!(tau_1.len(), expected);
        assert!(tau_2.is_finite() && tau_1.iter().all(|t| t.is_finite()));

        assert_eq!(model.name(), "cvar");
        let initial = [0.4, -0.7, 1.2, 0.1];
        let a = ContextPairs {
            x: &train[0].0,
            y: &train[0].1,
            dim: 2,
        };
        let b = ContextPairs {
            x: &train[5].0[..6],
            y: &train[5].1[..6],
            dim: 2,
        };
        let ra = model.adapt(a).unwrap().rollout(&initial, 5).unwrap();
        let rb = model.adapt(b).unwrap().rollout(&initial, 5).unwrap();
        assert_eq!(ra, rb, "the context must not matter");
        assert_eq!(ra.len(), 2);
        assert_eq!(ra[1].states.len(), 12);

        let dir = tempfile::tempdir().unwrap();
        model.save(dir.path()).unwrap();
        let loaded = CvarModel::load(dir.path(), &device()).unwrap();
        assert_eq!(loaded.config(), model.config());
        assert_eq!(loaded.taus(), model.taus());
        assert_eq!(loaded.adapt(a).unwrap().rollout(&initial, 5).unwrap(), ra);
    }
}

#[test]
fn configuration_errors_name_the_field() {
    let train = linear_tasks(22, 4, 20, 0.25);
    let tasks = task_set(&train);
    let base = training_config(SampleVar::Shared, 1);
    let cases: Vec<(&str, CvarConfig)> = vec![
        (
            "sample_level",
            CvarConfig {
                sample_level: 1.0,
                ..base.clone()
            },
        ),
        (
            "sample_level",
            CvarConfig {
                sample_level: 0.0,
                ..base.clone()
            },
        ),
        (
            "task_level",
            CvarConfig {
                task_level: f64::NAN,
                ..base.clone()
            },
        ),
        (
            "learning_rate",
            CvarConfig {
                learning_rate: 0.0,
                ..base.clone()
            },
        ),
        (
            "tasks_per_batch",
            CvarConfig {
                tasks_per_batch: 0,
                ..base.clone()
            },
        ),
        (
            "tasks_per_batch",
            CvarConfig {
                tasks_per_batch: 5,
                ..base.clone()
            },
        ),
        (
            "pairs_per_task",
            CvarConfig {
                pairs_per_task: 0,
                ..base.clone()
            },
        ),
        (
            "pairs_per_task",
            CvarConfig {
                pairs_per_task: 21,
                ..base.clone()
            },
        ),
        (
            "steps",
            CvarConfig {
                steps: 0,
                ..base.clone()
            },
        ),
        (
            "mlp.hidden",
            CvarConfig {
                mlp: MlpConfig {
                    hidden: vec![0],
                    ..MlpConfig::default()
                },
                ..base.clone()
            },
        ),
    ];
    for (field, config) in cases {
        let err = train_cvar_on(&tasks, &config, &device(), |_| {}).unwrap_err();
        let message = err.to_string();
        match err {
            BaselineError::InvalidConfig { field: got, .. } => assert_eq!(got, field, "{message}"),
            other => panic!("expected a configuration error, got {other}"),
        }
        assert!(message.contains(field), "{message}");
    }
    assert!(serde_json::from_str::<CvarConfig>(r#"{"sample_levle": 0.9}"#).is_err());
    let parsed: CvarConfig = serde_json::from_str(r#"{"sample_var": "per-task"}"#).unwrap();
    assert_eq!(parsed.sample_var, SampleVar::PerTask);
}
