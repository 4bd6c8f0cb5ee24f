//! The same weights give the same values of V on every backend, and V is
//! exactly zero at the origin on each of them.

use burn::module::Module;
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_lyapunov::{LyapunovConfig, LyapunovModel};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};

fn tiny_config() -> LyapunovConfig {
    LyapunovConfig::new(
        InContextTransformerConfig::new(2, 1)
            .with_d_model(16)
            .with_n_layer(2)
            .with_n_head(2)
            .with_max_context(8),
    )
    .with_c(2.0)
    .with_delta(0.05)
    .with_eps(1e-2)
}

/// Deterministic pseudo-random values in `[-1, 1]` (a simple LCG).
fn uniform_buffer(seed: u64, len: usize) -> Vec<f32> {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let unit = (state >> 40) as f32 / (1u64 << 24) as f32; // [0, 1)
            2.0 * unit - 1.0
        })
        .collect()
}

fn max_abs_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    assert_eq!(a.dims(), b.dims(), "compared tensors differ in shape");
    tensor_to_vec(a)
        .iter()
        .zip(tensor_to_vec(b))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

/// The values of `V` that the losses and certification use, on `device`:
/// the training path's `V(x)`, `V(next)` and `V(0)` for every prefix, then
/// cached queries (with the origin among them) against prefix 4.
fn values(model: &LyapunovModel, device: &Device) -> Vec<Tensor<2>> {
    let shape = [2, 6, 2];
    let [x, y, next] = [1, 2, 3].map(|seed| uniform_buffer(seed, 2 * 6 * 2));
    let on = |data: &[f32]| tensor_from_f32(data, shape, device);
    let training = model.training_values(on(&x), on(&y), on(&next)).unwrap();
    let context = model.encode_context(on(&x), on(&y)).unwrap();
    let mut states = uniform_buffer(4, 2 * 20 * 2);
    // The origin among the queries of both batch elements.
    for at in [6, 7, 2 * 20 + 30, 2 * 20 + 31] {
        states[at] = 0.0;
    }
    let cached = model
        .values(&context, tensor_from_f32(&states, [2, 20, 2], device), 4)
        .unwrap();
    vec![
        training.at_state,
        training.at_next,
        training.at_origin,
        cached,
    ]
}

/// `model`'s values agree with those of its weights loaded on `other`, and
/// both are exactly zero at the origin.
fn assert_backends_agree(model: &LyapunovModel, other: BackendKind, tolerance: f32) {
    let device = model.net.device();
    let other_device = other.device();
    let copy = tiny_config()
        .init(&other_device)
        .try_load_record(model.clone().into_record())
        .unwrap();
    let names = ["V(x)", "V(next)", "V(0)", "cached V"];
    let ours = values(model, &device);
    let theirs = values(&copy, &other_device);
    for (values, backend) in [(&ours, "reference"), (&theirs, other.name())] {
        assert!(
            tensor_to_vec(values[2].clone()).iter().all(|&v| v == 0.0),
            "{backend}: V(0 | C) is not exactly 0"
        );
        let cached = tensor_to_vec(values[3].clone());
        for at in [3, 20 + 15] {
            assert_eq!(cached[at], 0.0, "{backend}: cached V(0 | C) at query {at}");
        }
    }
    for ((name, a), b) in names.iter().zip(ours).zip(theirs) {
        let diff = max_abs_diff(a, b.to_device(&device));
        assert!(diff <= tolerance, "{other}: {name} differs by {diff}");
    }
}

#[test]
fn ndarray_and_flex_agree() {
    let model = tiny_config().init(&BackendKind::Ndarray.seeded_device(6, false));
    assert_backends_agree(&model, BackendKind::Flex, 1e-4);
}

#[cfg(feature = "wgpu")]
#[test]
fn flex_and_wgpu_agree() {
    let model = tiny_config().init(&BackendKind::Flex.seeded_device(6, false));
    assert_backends_agree(&model, BackendKind::Wgpu, 1e-4);
}
