//! MAML: the finite-difference Hessian-vector product, the meta-gradient, meta-training,
//! adaptation, saving and configuration errors.

mod common;

use common::{linear_tasks, task_set};
use lilad_baselines::maml::{TaskSplit, inner_adapt, task_meta_gradient};
use lilad_baselines::{
    BaselineError, MamlConfig, MamlModel, MamlOrder, MlpConfig, MlpParams, hessian_vector_product,
    train_maml_on,
};
use lilad_dataset::{ContextPairs, DynamicsMethod};
use lilad_tensor::{BackendKind, Device, ParamInit, Tensor, tensor_from_f32};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

fn device() -> Device {
    BackendKind::default().device()
}

fn normal_vec(seed: u64, n: usize, std: f32) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let z: f32 = StandardNormal.sample(&mut rng);
            std * z
        })
        .collect::<Vec<f32>>()
}

fn tiny_mlp() -> MlpConfig {
    MlpConfig {
        hidden: vec![8],
        ..MlpConfig::default()
    }
}

/// `L(theta) = sum_k 0.5 |W_k M_k|_F^2 + sum_k 0.5 c_k |b_k|^2`, whose Hessian maps
/// `(V_k, u_k)` to `(V_k M_k M_k^T, c_k u_k)`; the gradient comes from autodiff.
#[test]
fn finite_difference_hvp_matches_the_analytic_one_on_a_quadratic() {
    let device = device();
    let mlp = tiny_mlp().init(2, &ParamInit::new(0), &device);
    let theta = mlp.params();
    let theta = theta.from_vec_like(&normal_vec(1, theta.len(), 0.7));
    let v = theta.from_vec_like(&normal_vec(2, theta.len(), 1.3));
    let mixers: Vec<Tensor<2>> = theta
        .weights
        .iter()
        .enumerate()
        .map(|(k, w)| {
            let cols = w.dims()[1];
            tensor_from_f32(
                &normal_vec(10 + k as u64, cols * cols, 0.8),
                [cols, cols],
                &device,
            )
        })
        .collect();
    let curvatures = [0.5f32, 2.0];
    let grad = |p: &MlpParams| -> MlpParams {
        let leaves = p.leaves();
        let mut loss = Tensor::<1>::zeros([1], &device.clone().autodiff());
        for (w, m) in leaves.weights.iter().zip(&mixers) {
            let wm = w.clone().matmul(m.clone().autodiff());
            loss = loss + wm.powi_scalar(2).sum() * 0.5;
        }
        for (b, c) in leaves.biases.iter().zip(curvatures) {
            loss = loss + b.clone().powi_scalar(2).sum() * (0.5 * c);
        }
        let grads = loss.backward();
        MlpParams {
            weights: leaves
                .weights
                .iter()
                .map(|w| w.grad(&grads).unwrap())
                .collect(),
            biases: leaves
                .biases
                .iter()
                .map(|b| b.grad(&grads).unwrap())
                .collect(),
        }
    };
    let analytic = MlpParams {
        weights: v
            .weights
            .iter()
            .zip(&mixers)
            .map(|(vw, m)| vw.clone().matmul(m.clone().matmul(m.clone().transpose())))
            .collect(),
        biases: v
            .biases
            .iter()
            .zip(curvatures)
            .map(|(vb, c)| vb.clone() * c)
            .collect(),
    };
    for step in [5e-3, 1e-2] {
        let numeric = hessian_vector_product(grad, &theta, &v, step);
        let error = numeric.add_scaled(-1.0, &analytic).norm() / analytic.norm();
        assert!(error < 1e-4, "step {step}: relative error {error:e}");
    }
}

fn split_of(task: &(Vec<f32>, Vec<f32>), p: usize, device: &Device) -> TaskSplit {
    let n = task.0.len() / 2;
    let q = n - p;
    TaskSplit {
        support_x: tensor_from_f32(&task.0[..2 * p], [p, 2], device),
        support_y: tensor_from_f32(&task.1[..2 * p], [p, 2], device),
        query_x: tensor_from_f32(&task.0[2 * p..], [q, 2], device),
        query_y: tensor_from_f32(&task.1[2 * p..], [q, 2], device),
    }
}

/// The full meta-gradient is the gradient of `J(theta) = L_Q(theta - alpha grad L_S(theta))`:
/// it matches a central difference of `J` along random directions, and does so much better
/// than the first-order one, which ignores the Hessian.
#[test]
fn full_meta_gradient_is_the_gradient_of_the_meta_objective() {
    let device = device();
    let tasks = linear_tasks(3, 1, 30, 0.3);
    let split = split_of(&tasks[0], 12, &device);
    let mlp = tiny_mlp().init(2, &ParamInit::new(0), &device);
    let theta = mlp.params();
    let theta = theta.from_vec_like(&normal_vec(4, theta.len(), 0.5));
    let mut config = MamlConfig {
        mlp: tiny_mlp(),
        alpha: 0.3,
        inner_steps: 2,
        ..MamlConfig::default()
    };
    let meta_objective = |p: &MlpParams| -> f64 {
        let adapted = inner_adapt(&mlp, p, &split.support_x, &split.support_y, 0.3, 2);
        f64::from(mlp.loss(&adapted, &split.query_x, &split.query_y))
    };
    config.order = MamlOrder::Full;
    let (_, _, full) = task_meta_gradient(&mlp, &theta, &split, &config);
    config.order = MamlOrder::FirstOrder;
    let (_, _, first) = task_meta_gradient(&mlp, &theta, &split, &config);
    let (mut full_error, mut first_error, mut scale) = (0.0, 0.0, 0.0);
    for seed in 0..4 {
        let u = theta.from_vec_like(&normal_vec(100 + seed, theta.len(), 1.0));
        let u = u.scaled((1.0 / u.norm()) as f32);
        let h = 1e-2;
        let numeric = (meta_objective(&theta.add_scaled(h, &u))
            - meta_objective(&theta.add_scaled(-h, &u)))
            / (2.0 * f64::from(h));
        full_error += (full.dot(&u) - numeric).abs();
        first_error += (first.dot(&u) - numeric).abs();
        scale += numeric.abs();
    }
    assert!(
        full_error < 0.02 * scale,
        "full: error {full_error:e} against derivatives of size {scale:e}"
    );
    assert!(
        full_error < 0.2 * first_error,
        "full error {full_error:e} is not well below the first-order error {first_error:e}"
    );
}

fn training_config(order: MamlOrder, steps: usize) -> MamlConfig {
    MamlConfig {
        mlp: MlpConfig {
            hidden: vec![16],
            ..MlpConfig::default()
        },
        order,
        alpha: 0.1,
        meta_learning_rate: 1e-2,
        tasks_per_batch: 4,
        support_pairs: 10,
        query_pairs: 20,
        steps,
        seed: 7,
        ..MamlConfig::default()
    }
}

#[test]
fn one_inner_step_lowers_held_out_query_losses_after_meta_training() {
    let train = linear_tasks(11, 16, 40, 0.25);
    let mut losses = Vec::new();
    let model = train_maml_on(
        &task_set(&train),
        &training_config(MamlOrder::FirstOrder, 250),
        &device(),
        |p| losses.push(p.query_loss),
    )
    .unwrap();
    assert_eq!(losses.len(), 250);
    let first: f32 = losses[..10].iter().sum::<f32>() / 10.0;
    let last: f32 = losses[losses.len() - 10..].iter().sum::<f32>() / 10.0;
    // Measured: 0.196 to 0.139 from this seed; a model that did not learn stays near 1.
    assert!(last < 0.8 * first, "meta-loss went from {first} to {last}");

    let held_out = linear_tasks(12, 6, 40, 0.25);
    let (mut before, mut after) = (0.0, 0.0);
    for (x, y) in &held_out {
        let support = ContextPairs {
            x: &x[..20],
            y: &y[..20],
            dim: 2,
        };
        let query = ContextPairs {
            x: &x[20..],
            y: &y[20..],
            dim: 2,
        };
        let adapted = model.adapt_params(support).unwrap();
        before += model.pairs_loss(&model.meta_params(), query).unwrap();
        after += model.pairs_loss(&adapted, query).unwrap();
    }
    assert!(
        after < 0.9 * before,
        "mean query loss {before} before adaptation, {after} after"
    );
}

#[test]
fn full_and_first_order_both_train_and_are_deterministic() {
    let train = linear_tasks(13, 8, 30, 0.25);
    for order in [MamlOrder::Full, MamlOrder::FirstOrder] {
        let config = training_config(order, 30);
        let run = || {
            let mut losses = Vec::new();
            let model = train_maml_on(&task_set(&train), &config, &device(), |p| {
                losses.push(p.query_loss)
            })
            .unwrap();
            (model.meta_params().to_vec(), losses)
        };
        let (params, losses) = run();
        assert!(
            losses.iter().all(|l| l.is_finite()),
            "{order:?}: {losses:?}"
        );
        assert!(
            losses[losses.len() - 1] < losses[0],
            "{order:?}: meta-loss went from {} to {}",
            losses[0],
            losses[losses.len() - 1]
        );
        assert_eq!(
            run().0,
            params,
            "{order:?}: same seed, different parameters"
        );
    }
}

#[test]
fn adapts_rolls_out_saves_and_loads() {
    let train = linear_tasks(14, 6, 30, 0.25);
    let mut config = training_config(MamlOrder::FirstOrder, 5);
    config.test_inner_steps = 3;
    let model = train_maml_on(&task_set(&train), &config, &device(), |_| {}).unwrap();
    assert_eq!(model.name(), "maml");
    let context = ContextPairs {
        x: &train[0].0,
        y: &train[0].1,
        dim: 2,
    };
    let initial = [0.5, -0.2, 1.0, 0.3, 0.0, 0.0];
    let rollouts = model.adapt(context).unwrap().rollout(&initial, 7).unwrap();
    assert_eq!(rollouts.len(), 3);
    for (s, r) in rollouts.iter().enumerate() {
        assert_eq!(r.states.len(), 8 * 2);
        assert_eq!(&r.states[..2], &initial[2 * s..2 * s + 2]);
        assert!(r.states.iter().all(|v| v.is_finite()));
    }
    // Adaptation changes the parameters.
    let meta = model.meta_params().to_vec();
    let adapted = model.adapt_params(context).unwrap().to_vec();
    assert_ne!(meta, adapted);

    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let loaded = MamlModel::load(dir.path(), &device()).unwrap();
    assert_eq!(loaded.config(), model.config());
    assert_eq!(loaded.meta_params().to_vec(), meta);
    let again = loaded.adapt(context).unwrap().rollout(&initial, 7).unwrap();
    assert_eq!(again, rollouts);
}

fn field_of(err: BaselineError) -> &'static str {
    match err {
        BaselineError::InvalidConfig { field, .. } => field,
        other => panic!("expected a configuration error, got {other}"),
    }
}

#[test]
fn configuration_errors_name_the_field() {
    let train = linear_tasks(15, 4, 20, 0.25);
    let tasks = task_set(&train);
    let base = training_config(MamlOrder::Full, 1);
    let cases: Vec<(&str, MamlConfig)> = vec![
        (
            "alpha",
            MamlConfig {
                alpha: 0.0,
                ..base.clone()
            },
        ),
        (
            "alpha",
            MamlConfig {
                alpha: f64::NAN,
                ..base.clone()
            },
        ),
        (
            "inner_steps",
            MamlConfig {
                inner_steps: 0,
                ..base.clone()
            },
        ),
        (
            "test_inner_steps",
            MamlConfig {
                test_inner_steps: 0,
                ..base.clone()
            },
        ),
        (
            "meta_learning_rate",
            MamlConfig {
                meta_learning_rate: -1.0,
                ..base.clone()
            },
        ),
        (
            "tasks_per_batch",
            MamlConfig {
                tasks_per_batch: 0,
                ..base.clone()
            },
        ),
        (
            "tasks_per_batch",
            MamlConfig {
                tasks_per_batch: 5,
                ..base.clone()
            },
        ),
        (
            "support_pairs",
            MamlConfig {
                support_pairs: 0,
                ..base.clone()
            },
        ),
        (
            "query_pairs",
            MamlConfig {
                query_pairs: 0,
                ..base.clone()
            },
        ),
        (
            "support_pairs",
            MamlConfig {
                support_pairs: 10,
                query_pairs: 11,
                ..base.clone()
            },
        ),
        (
            "steps",
            MamlConfig {
                steps: 0,
                ..base.clone()
            },
        ),
        (
            "hvp_step",
            MamlConfig {
                hvp_step: 0.0,
                ..base.clone()
            },
        ),
        (
            "mlp.hidden",
            MamlConfig {
                mlp: MlpConfig {
                    hidden: vec![4, 0],
                    ..MlpConfig::default()
                },
                ..base.clone()
            },
        ),
    ];
    for (field, config) in cases {
        let err = train_maml_on(&tasks, &config, &device(), |_| {}).unwrap_err();
        let message = err.to_string();
        assert_eq!(field_of(err), field, "{message}");
        assert!(message.contains(field), "{message}");
    }
    // Unknown fields in a JSON configuration are rejected, missing ones take defaults.
    assert!(serde_json::from_str::<MamlConfig>(r#"{"alpah": 0.1}"#).is_err());
    let parsed: MamlConfig = serde_json::from_str(r#"{"order": "full", "alpha": 0.2}"#).unwrap();
    assert_eq!(parsed.order, MamlOrder::Full);
    assert_eq!(parsed.steps, MamlConfig::default().steps);
}
