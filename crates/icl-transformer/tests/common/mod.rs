//! Helpers shared by the integration tests: tiny models and random prompts.

#![allow(dead_code)]

use lilad_icl_transformer::InContextTransformerConfig;
use lilad_tensor::{Device, Tensor, tensor_from_f32, tensor_to_vec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// A model small enough for tests to run in the dev profile in seconds.
pub fn tiny_config() -> InContextTransformerConfig {
    InContextTransformerConfig::new(2, 2)
        .with_d_model(16)
        .with_n_layer(2)
        .with_n_head(2)
        .with_max_context(8)
}

/// `len` standard normal values from `seed`.
pub fn normal_buffer(seed: u64, len: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..len)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

/// A random `[batch, pairs, dim]` tensor.
pub fn normal_tensor(seed: u64, shape: [usize; 3], device: &Device) -> Tensor<3> {
    tensor_from_f32(&normal_buffer(seed, shape.iter().product()), shape, device)
}

/// The largest absolute element-wise difference.
pub fn max_abs_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    assert_eq!(a.dims(), b.dims(), "compared tensors differ in shape");
    tensor_to_vec(a)
        .iter()
        .zip(tensor_to_vec(b))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}
