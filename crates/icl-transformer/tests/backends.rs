//! The same weights give the same outputs on every backend.

mod common;

use burn::module::Module;
use common::{max_abs_diff, normal_buffer, tiny_config};
use lilad_icl_transformer::InContextTransformer;
use lilad_tensor::{BackendKind, tensor_from_f32};

/// Full pass and cached queries of `model` and of its weights on `other`.
fn assert_backends_agree(model: &InContextTransformer, other: BackendKind, tolerance: f32) {
    let device = model.device();
    let other_device = other.device();
    let copy = model
        .config()
        .init(&other_device)
        .try_load_record(model.clone().into_record())
        .unwrap();
    let shape = [2, 7, 2];
    let x = normal_buffer(1, 2 * 7 * 2);
    let y = normal_buffer(2, 2 * 7 * 2);
    let queries = normal_buffer(3, 2 * 50 * 2);

    let full = model
        .forward(
            tensor_from_f32(&x, shape, &device),
            tensor_from_f32(&y, shape, &device),
        )
        .unwrap();
    let full_other = copy
        .forward(
            tensor_from_f32(&x, shape, &other_device),
            tensor_from_f32(&y, shape, &other_device),
        )
        .unwrap()
        .to_device(&device);
    let diff = max_abs_diff(full, full_other);
    assert!(diff <= tolerance, "{other}: full pass differs by {diff}");

    let cache = model
        .encode_context(
            tensor_from_f32(&x, shape, &device),
            tensor_from_f32(&y, shape, &device),
        )
        .unwrap();
    let cache_other = copy
        .encode_context(
            tensor_from_f32(&x, shape, &other_device),
            tensor_from_f32(&y, shape, &other_device),
        )
        .unwrap();
    let cached = model
        .query(&cache, tensor_from_f32(&queries, [2, 50, 2], &device), 4)
        .unwrap();
    let cached_other = copy
        .query(
            &cache_other,
            tensor_from_f32(&queries, [2, 50, 2], &other_device),
            4,
        )
        .unwrap()
        .to_device(&device);
    let diff = max_abs_diff(cached, cached_other);
    assert!(
        diff <= tolerance,
        "{other}: cached queries differ by {diff}"
    );
}

#[test]
fn ndarray_and_flex_agree() {
    let model = tiny_config().init(&BackendKind::Ndarray.seeded_device(5, false));
    assert_backends_agree(&model, BackendKind::Flex, 1e-4);
}

#[cfg(feature = "wgpu")]
#[test]
fn flex_and_wgpu_agree() {
    let model = tiny_config().init(&BackendKind::Flex.seeded_device(5, false));
    assert_backends_agree(&model, BackendKind::Wgpu, 1e-4);
}
