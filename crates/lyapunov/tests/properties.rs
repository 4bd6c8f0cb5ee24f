//! V is positive definite for every context, exactly zero at the origin, and
//! its cached and training paths agree.

use burn::module::Module;
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_lyapunov::{LyapunovConfig, LyapunovModel, smoothed_relu, smoothed_relu_scalar};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};
use proptest::prelude::*;

fn tiny_config() -> LyapunovConfig {
    with_quadratic(0)
}

/// The tiny model with a quadratic part of `rank` rows (0: the paper's warping alone).
fn with_quadratic(rank: usize) -> LyapunovConfig {
    LyapunovConfig::with_quadratic(
        InContextTransformerConfig::new(2, 1)
            .with_d_model(16)
            .with_n_layer(2)
            .with_n_head(2)
            .with_max_context(8),
        rank,
    )
    .with_c(2.0)
    .with_delta(0.05)
    .with_eps(1e-2)
}

/// Deterministic pseudo-random values in `[-scale, scale]` (a simple LCG,
/// enough for test inputs).
fn uniform_buffer(seed: u64, len: usize, scale: f32) -> Vec<f32> {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let unit = (state >> 40) as f32 / (1u64 << 24) as f32; // [0, 1)
            scale * (2.0 * unit - 1.0)
        })
        .collect()
}

fn tensor(seed: u64, shape: [usize; 3], scale: f32, device: &Device) -> Tensor<3> {
    tensor_from_f32(
        &uniform_buffer(seed, shape.iter().product(), scale),
        shape,
        device,
    )
}

fn squared_norms(states: &[f32], dim: usize) -> Vec<f32> {
    states
        .chunks(dim)
        .map(|s| s.iter().map(|v| v * v).sum())
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, failure_persistence: None, ..ProptestConfig::default() })]

    /// At every prefix: V(0 | C) is exactly 0, and V(x | C) >= eps |x|^2 > 0
    /// for x != 0, with the origin evaluated in the same batch as other states, with and
    /// without the quadratic part.
    #[test]
    fn v_is_positive_definite(
        seed in any::<u64>(),
        pairs in 1usize..=9,
        scale in 0.01f32..10.0,
        rank in 0usize..=3,
        per_state in any::<bool>(),
    ) {
        let config = with_quadratic(rank).with_quadratic_per_state(per_state);
        let device = BackendKind::Flex.device();
        let model = config.init_seeded(seed, &device);
        let x = tensor(seed ^ 1, [2, pairs, 2], 1.0, &device);
        let y = tensor(seed ^ 2, [2, pairs, 2], 1.0, &device);
        let context = model.encode_context(x, y).unwrap();
        let count = 40;
        let mut states = uniform_buffer(seed ^ 3, 2 * count * 2, scale);
        // Put the origin among the states of both batch elements.
        for at in [0, 1, 2 * 17, 2 * 17 + 1, 2 * count + 10, 2 * count + 11] {
            states[at] = 0.0;
        }
        let norms = squared_norms(&states, 2);
        let shape = [2, count, 2];
        let mut saw_warp = false;
        for prefix in 0..=pairs.min(8) {
            let values = tensor_to_vec(model.values(&context, tensor_from_f32(&states, shape, &device), prefix).unwrap());
            for (q, (&v, &norm)) in values.iter().zip(&norms).enumerate() {
                if norm == 0.0 {
                    prop_assert_eq!(v, 0.0, "V(0 | C_{}) at query {}", prefix, q);
                } else {
                    let floor = config.eps as f32 * norm;
                    prop_assert!(v >= floor && v > 0.0, "V = {} < eps |x|^2 = {} at query {}", v, floor, q);
                    saw_warp |= v > floor * 1.001;
                }
            }
        }
        prop_assert!(saw_warp, "the warped term never contributed");
    }

    /// The training path's values equal the cached query path's, with and without the
    /// quadratic part, and V's parts add up to V.
    #[test]
    fn training_values_match_cached_values(
        seed in any::<u64>(),
        pairs in 1usize..=9,
        rank in 0usize..=3,
        per_state in any::<bool>(),
    ) {
        let config = with_quadratic(rank).with_quadratic_per_state(per_state);
        let device = BackendKind::Flex.device();
        let model = config.init_seeded(seed, &device);
        let x = tensor(seed ^ 1, [3, pairs, 2], 1.0, &device);
        let y = tensor(seed ^ 2, [3, pairs, 2], 1.0, &device);
        let next = tensor(seed ^ 3, [3, pairs, 2], 1.0, &device);
        let values = model
            .training_values_with_truth(x.clone(), y.clone(), next.clone())
            .unwrap();
        prop_assert!(tensor_to_vec(values.at_origin.clone()).iter().all(|&v| v == 0.0));

        let context = model.encode_context(x.clone(), y.clone()).unwrap();
        let prefixes: Vec<usize> = (0..pairs).collect();
        let at_state = model.values_prefixes(&context, x.clone(), &prefixes).unwrap();
        let at_next = model.values_prefixes(&context, next, &prefixes).unwrap();
        let at_truth = model.values_prefixes(&context, y.clone(), &prefixes).unwrap();
        let forward = model.forward(x.clone(), y).unwrap();
        let floor = squared_norms(&tensor_to_vec(x), 2)
            .iter()
            .map(|n| n * config.eps as f32)
            .collect::<Vec<_>>();
        let parts = tensor_to_vec(values.network_at_state.clone())
            .iter()
            .zip(tensor_to_vec(values.quadratic_at_state.clone()))
            .zip(&floor)
            .map(|((n, q), f)| n + q + f)
            .collect::<Vec<_>>();
        let quadratic = tensor_to_vec(values.quadratic_at_state.clone());
        prop_assert!(quadratic.iter().all(|&q| q >= 0.0));
        prop_assert_eq!(rank == 0, quadratic.iter().all(|&q| q == 0.0));
        for (name, a, b) in [
            ("V(x)", values.at_state.clone(), at_state.clone()),
            ("V(G(x))", values.at_next.clone(), at_next),
            ("V(y)", values.at_truth.clone().unwrap(), at_truth),
            ("forward", forward, at_state),
            ("parts", values.at_state.clone(), tensor_from_f32(&parts, [3, pairs], &device)),
        ] {
            let diff = tensor_to_vec(a).iter().zip(tensor_to_vec(b)).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            prop_assert!(diff <= 1e-5, "{} differs by {}", name, diff);
        }
    }
}

#[test]
fn origin_in_the_prompt_has_zero_value() {
    let device = BackendKind::Flex.seeded_device(1, false);
    let model = tiny_config().init(&device);
    let mut x = uniform_buffer(1, 6 * 2, 1.0);
    x[4] = 0.0;
    x[5] = 0.0; // x_2 = 0
    let x = tensor_from_f32(&x, [1, 6, 2], &device);
    let y = tensor(2, [1, 6, 2], 1.0, &device);
    let values = tensor_to_vec(model.forward(x.clone(), y.clone()).unwrap());
    assert_eq!(values[2], 0.0);
    assert!(
        values.iter().enumerate().all(|(j, &v)| j == 2 || v > 0.0),
        "{values:?}"
    );
    let training = model.training_values(x.clone(), y, x).unwrap();
    assert_eq!(tensor_to_vec(training.at_state)[2], 0.0);
    assert_eq!(tensor_to_vec(training.at_next)[2], 0.0);
}

#[test]
fn smoothed_relu_is_c1_at_zero_and_delta() {
    let delta = 0.05;
    let h = 1e-7;
    let slope = |z: f64| {
        (smoothed_relu_scalar(z + h, delta) - smoothed_relu_scalar(z - h, delta)) / (2.0 * h)
    };
    for knot in [0.0, delta] {
        let (left, right) = (
            smoothed_relu_scalar(knot - 1e-9, delta),
            smoothed_relu_scalar(knot + 1e-9, delta),
        );
        assert!(
            (left - right).abs() < 1e-8,
            "jump at {knot}: {left} vs {right}"
        );
        let (left, right) = (slope(knot - 1e-5), slope(knot + 1e-5));
        assert!(
            (left - right).abs() < 1e-3,
            "kink at {knot}: slopes {left} vs {right}"
        );
    }
    assert_eq!(smoothed_relu_scalar(-1.0, delta), 0.0);
    assert!((smoothed_relu_scalar(0.025, delta) - 0.025f64.powi(2) / 0.1).abs() < 1e-12);
    assert!((smoothed_relu_scalar(1.0, delta) - 0.975).abs() < 1e-12);

    // The tensor version: the same values and autodiff slopes either side of the knots.
    let device = BackendKind::Flex.autodiff_device();
    let points = [-0.5, -1e-4, 1e-4, 0.02, delta - 1e-4, delta + 1e-4, 0.3];
    let z = Tensor::<1>::from_floats(points.map(|p| p as f32), &device).require_grad();
    let sigma = smoothed_relu(z.clone(), delta);
    let values = tensor_to_vec(sigma.clone());
    for (&p, &v) in points.iter().zip(&values) {
        assert!(
            (v as f64 - smoothed_relu_scalar(p, delta)).abs() < 1e-6,
            "sigma({p}) = {v}"
        );
    }
    let grads = sigma.sum().backward();
    let slopes = tensor_to_vec(z.grad(&grads).unwrap());
    let expected = points.map(|p: f64| {
        if p <= 0.0 {
            0.0
        } else if p < delta {
            p / delta
        } else {
            1.0
        }
    });
    for ((&p, &s), e) in points.iter().zip(&slopes).zip(expected) {
        assert!(
            (s as f64 - e).abs() < 1e-4,
            "sigma'({p}) = {s}, expected {e}"
        );
    }
    // Slopes either side of each knot agree to O(1e-4 / delta).
    assert!((slopes[1] - slopes[2]).abs() < 3e-3);
    assert!((slopes[4] - slopes[5]).abs() < 3e-3);
}

#[test]
fn gradient_flows_through_the_predicted_next_state() {
    let device = BackendKind::Flex.seeded_device(4, true);
    let model = tiny_config().init(&device);
    let x = tensor(1, [2, 5, 2], 1.0, &device);
    let y = tensor(2, [2, 5, 2], 1.0, &device);
    let next = tensor(3, [2, 5, 2], 1.0, &device).require_grad();
    let values = model.training_values(x, y, next.clone()).unwrap();
    let grads = values.decrease_violation(0.0).sum().backward();
    let grad = tensor_to_vec(next.grad(&grads).unwrap());
    assert!(grad.iter().all(|g| g.is_finite()));
    assert!(
        grad.iter().filter(|&&g| g != 0.0).count() > grad.len() / 2,
        "{grad:?}"
    );
    // And into V's own weights.
    assert!(model.net.head.weight.grad(&grads).is_some());
}

#[test]
fn save_load_round_trip_and_config_checks() {
    let device = BackendKind::Flex.seeded_device(5, false);
    let model = tiny_config().init(&device);
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let loaded = LyapunovModel::load(dir.path(), &device).unwrap();
    assert_eq!(loaded.config(), model.config());
    let x = tensor(1, [2, 5, 2], 1.0, &device);
    let y = tensor(2, [2, 5, 2], 1.0, &device);
    assert_eq!(
        tensor_to_vec(model.forward(x.clone(), y.clone()).unwrap()),
        tensor_to_vec(loaded.forward(x, y).unwrap())
    );
    let copy = tiny_config()
        .init(&device)
        .try_load_record(model.into_record());
    assert!(copy.is_ok());

    let mut wide = tiny_config();
    wide.transformer.output_dim = 2;
    let err = wide.try_init(&device).unwrap_err();
    assert!(
        err.to_string()
            .contains("output_dim must be 1 + quadratic_rank * state_dim = 1, got 2"),
        "{err}"
    );
    // A quadratic part needs its matrix's entries from the transformer.
    let mut narrow = with_quadratic(2);
    narrow.transformer.output_dim = 1;
    let err = narrow.try_init(&device).unwrap_err();
    assert!(err.to_string().contains("= 5, got 1"), "{err}");
    let err = tiny_config().with_delta(0.0).try_init(&device).unwrap_err();
    assert!(err.to_string().contains("delta"), "{err}");
}
