//! The shared evaluation path scores a method exactly as a direct computation does.

mod common;

use common::{linear_tasks, task_set};
use lilad_baselines::{
    CvarConfig, MlpConfig, StableLinearConfig, StableLinearMethod, fit_stable_linear, train_cvar_on,
};
use lilad_dataset::{ContextPairs, DynamicsMethod, TestProtocol, evaluate};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;

/// MAE and RMSE over steps `1..=T`, computed here without the crate's helper.
fn errors(predicted: &[f64], truth: &[f64], d: usize) -> (f64, f64) {
    let tail = predicted.len() - d;
    let mae = predicted[d..]
        .iter()
        .zip(&truth[d..])
        .map(|(p, t)| (p - t).abs())
        .sum::<f64>()
        / tail as f64;
    let mse = predicted[d..]
        .iter()
        .zip(&truth[d..])
        .map(|(p, t)| (p - t).powi(2))
        .sum::<f64>()
        / tail as f64;
    (mae, mse.sqrt())
}

fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * a.abs().max(b.abs()).max(1e-300)
}

#[test]
fn stable_linear_scores_the_same_through_evaluate_and_by_hand() {
    let spec = SystemSpec::builtin("sp").unwrap();
    let protocol = TestProtocol::new(&spec);
    let d = protocol.dim;
    let method = StableLinearMethod::default();
    assert_eq!(method.name(), "stable-linear");
    let evaluation = evaluate(&method, &protocol, 1e-2).unwrap();

    let (mut maes, mut rmses) = (Vec::new(), Vec::new());
    for (t, task) in protocol.tasks.iter().enumerate() {
        let x: Vec<f64> = task.context_x.iter().map(|&v| f64::from(v)).collect();
        let y: Vec<f64> = task.context_y.iter().map(|&v| f64::from(v)).collect();
        let fit = fit_stable_linear(&x, &y, d, &StableLinearConfig::default()).unwrap();
        assert!(fit.spectral_norm <= 1.0 - 0.01 + 1e-12);
        for s in 0..protocol.initial_state_count() {
            let mut state = protocol.initial_state(s).to_vec();
            let mut rollout = state.clone();
            for _ in 0..protocol.horizon {
                state = (0..d)
                    .map(|i| (0..d).map(|k| fit.matrix[i * d + k] * state[k]).sum())
                    .collect();
                rollout.extend(&state);
            }
            let (mae, rmse) = errors(&rollout, protocol.ground_truth(t, s), d);
            maes.push(mae);
            rmses.push(rmse);
        }
    }
    assert_eq!(evaluation.method, "stable-linear");
    assert_eq!(evaluation.rollouts.len(), maes.len());
    for (score, (mae, rmse)) in evaluation.rollouts.iter().zip(maes.iter().zip(&rmses)) {
        assert!(close(score.mae, *mae), "{} vs {mae}", score.mae);
        assert!(close(score.rmse, *rmse), "{} vs {rmse}", score.rmse);
    }
    let (mae_mean, mae_std) = mean_std(&maes);
    let (rmse_mean, rmse_std) = mean_std(&rmses);
    assert!(close(evaluation.mae.mean, mae_mean) && close(evaluation.mae.std, mae_std));
    assert!(close(evaluation.rmse.mean, rmse_mean) && close(evaluation.rmse.std, rmse_std));
    assert!(mae_mean.is_finite() && mae_mean > 0.0);
}

#[test]
fn a_learned_baseline_scores_the_same_through_evaluate_and_by_hand() {
    // A tiny CVaR model on a 2-d pendulum protocol: evaluate() must agree with rolling out
    // through the method interface and scoring by hand.
    let spec = SystemSpec::builtin("sp").unwrap();
    let protocol = TestProtocol::new(&spec);
    let train = linear_tasks(31, 4, 20, 0.1);
    let config = CvarConfig {
        mlp: MlpConfig {
            hidden: vec![4],
            ..MlpConfig::default()
        },
        tasks_per_batch: 2,
        pairs_per_task: 8,
        steps: 3,
        ..CvarConfig::default()
    };
    let model = train_cvar_on(
        &task_set(&train),
        &config,
        &BackendKind::default().device(),
        |_| {},
    )
    .unwrap();
    let evaluation = evaluate(&model, &protocol, 1e-2).unwrap();
    let mut maes = Vec::new();
    for (t, task) in protocol.tasks.iter().enumerate() {
        let context = ContextPairs {
            x: &task.context_x,
            y: &task.context_y,
            dim: protocol.dim,
        };
        let rollouts = model
            .adapt(context)
            .unwrap()
            .rollout(&protocol.initial_states, protocol.horizon)
            .unwrap();
        for (s, r) in rollouts.iter().enumerate() {
            maes.push(errors(&r.states, protocol.ground_truth(t, s), protocol.dim).0);
        }
    }
    let (mean, std) = mean_std(&maes);
    assert!(
        close(evaluation.mae.mean, mean),
        "{} vs {mean}",
        evaluation.mae.mean
    );
    assert!(close(evaluation.mae.std, std));
}
