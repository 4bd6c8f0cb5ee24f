//! The fused linear layer against burn's `linear` on every CPU backend: the same values bit
//! for bit, and through autodiff the same gradients at the input, the weight and the bias, on
//! random inputs of the shapes the models use (one product over all the rows, one per batch
//! element, a 2-D input) and on random shapes; strided inputs and weights included.

use burn::tensor::module::linear as burns_linear;
use lilad_tensor::ops::linear;
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};
use proptest::prelude::*;

mod common;
use common::values;

fn bits<const D: usize>(tensor: Tensor<D>) -> Vec<u32> {
    tensor_to_vec(tensor).iter().map(|v| v.to_bits()).collect()
}

/// The output and the gradients of `sum(g * layer(x))` at `x`, the weight and the bias.
struct Pass {
    output: Vec<u32>,
    d_x: Vec<u32>,
    d_weight: Vec<u32>,
    d_bias: Option<Vec<u32>>,
}

/// One pass of `layer` on `device` (an autodiff device) at the inputs of `seed`.
fn pass<const D: usize>(
    device: &Device,
    seed: u64,
    shape: [usize; D],
    d_out: usize,
    with_bias: bool,
    layer: impl Fn(Tensor<D>, Tensor<2>, Option<Tensor<1>>) -> Tensor<D>,
) -> Pass {
    let d_in = shape[D - 1];
    let len: usize = shape.iter().product();
    let x = tensor_from_f32(&values(seed, len, 2.0), shape, device).require_grad();
    let weight =
        tensor_from_f32(&values(seed ^ 1, d_in * d_out, 0.5), [d_in, d_out], device).require_grad();
    let bias = with_bias
        .then(|| tensor_from_f32(&values(seed ^ 2, d_out, 0.5), [d_out], device).require_grad());
    let output = layer(x.clone(), weight.clone(), bias.clone());
    let mut out_shape = shape;
    out_shape[D - 1] = d_out;
    let g = tensor_from_f32(
        &values(seed ^ 3, len / d_in * d_out, 1.0),
        out_shape,
        device,
    );
    let grads = (output.clone() * g).sum().backward();
    Pass {
        output: bits(output),
        d_x: bits(x.grad(&grads).expect("x is tracked")),
        d_weight: bits(weight.grad(&grads).expect("the weight is tracked")),
        d_bias: bias.map(|b| bits(b.grad(&grads).expect("the bias is tracked"))),
    }
}

/// `x W + b` on the host in `f64`, the inputs of `pass`.
fn reference<const D: usize>(
    seed: u64,
    shape: [usize; D],
    d_out: usize,
    with_bias: bool,
) -> Vec<f64> {
    let d_in = shape[D - 1];
    let rows = shape.iter().product::<usize>() / d_in;
    let x = values(seed, rows * d_in, 2.0);
    let weight = values(seed ^ 1, d_in * d_out, 0.5);
    let bias = values(seed ^ 2, d_out, 0.5);
    (0..rows)
        .flat_map(|r| (0..d_out).map(move |c| (r, c)))
        .map(|(r, c)| {
            let dot: f64 = (0..d_in)
                .map(|i| x[r * d_in + i] as f64 * weight[i * d_out + c] as f64)
                .sum();
            dot + if with_bias { bias[c] as f64 } else { 0.0 }
        })
        .collect()
}

#[track_caller]
fn assert_same_as_burns<const D: usize>(seed: u64, shape: [usize; D], d_out: usize) {
    for &backend in BackendKind::CPU {
        let device = backend.autodiff_device();
        for with_bias in [true, false] {
            let fused = pass(&device, seed, shape, d_out, with_bias, linear);
            let d_in = shape[D - 1] as f64;
            for (i, (got, want)) in fused
                .output
                .iter()
                .zip(reference(seed, shape, d_out, with_bias))
                .enumerate()
            {
                let got = f32::from_bits(*got) as f64;
                assert!(
                    (got - want).abs() <= 1e-6 * d_in * (1.0 + want.abs()),
                    "{backend:?}, x {shape:?}, d_out {d_out}: output {i} is {got}, x W + b {want}"
                );
            }
            let burns = pass(&device, seed, shape, d_out, with_bias, burns_linear);
            let what = format!("{backend:?}, x {shape:?}, d_out {d_out}, bias {with_bias}");
            assert!(fused.output == burns.output, "{what}: the outputs differ");
            assert!(fused.d_x == burns.d_x, "{what}: the gradients at x differ");
            assert!(
                fused.d_weight == burns.d_weight,
                "{what}: the gradients at the weight differ"
            );
            assert!(
                fused.d_bias == burns.d_bias,
                "{what}: the gradients at the bias differ"
            );
        }
    }
}

#[test]
fn the_models_layers_match_burns_linear_bit_for_bit() {
    // The quick profile's layers: c_attn, c_proj, c_fc, the MLP's c_proj, a head, the
    // embedding (8 prompts of 33 tokens); a 2-D input (the baselines' MLP).
    for (i, (shape, d_out)) in [
        ([8, 33, 32], 96),
        ([8, 33, 32], 32),
        ([8, 33, 32], 128),
        ([8, 33, 128], 32),
        ([8, 33, 32], 3),
        ([8, 33, 6], 32),
        ([4, 64, 32], 32),
    ]
    .into_iter()
    .enumerate()
    {
        assert_same_as_burns(i as u64, shape, d_out);
    }
    assert_same_as_burns(9, [300, 8], 64);
    assert_same_as_burns(10, [2, 3, 33, 16], 24);
}

#[test]
fn large_products_match_burns_linear_bit_for_bit() {
    // Products past flex's thresholds, where gemm and the batch loop run in parallel.
    assert_same_as_burns(20, [4, 200, 200], 200);
    assert_same_as_burns(21, [64, 40, 32], 40);
    assert_same_as_burns(22, [8192, 32], 96);
}

#[test]
fn strided_inputs_and_weights_match_burns_linear() {
    for &backend in BackendKind::CPU {
        let device = backend.autodiff_device();
        let x = tensor_from_f32(&values(30, 5 * 7 * 12, 2.0), [5, 7, 12], &device);
        let weight = tensor_from_f32(&values(31, 9 * 16, 0.5), [9, 16], &device);
        let bias = tensor_from_f32(&values(32, 16, 0.5), [16], &device);
        // A column slice of x, a transposed-and-sliced weight, a sliced bias.
        let x = x.narrow(2, 3, 9); // [5, 7, 9], rows 12 apart
        let weight = weight.swap_dims(0, 1).narrow(0, 2, 9).swap_dims(0, 1); // [9, 9]
        let bias = bias.narrow(0, 4, 9);
        let fused = linear(x.clone(), weight.clone(), Some(bias.clone()));
        let burns = burns_linear(x, weight, Some(bias));
        assert_eq!(bits(fused), bits(burns), "{backend:?}: strided operands");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn random_shapes_match_burns_linear_bit_for_bit(
        seed in any::<u64>(),
        batch in 1usize..5,
        rows in 1usize..40,
        d_in in 1usize..40,
        d_out in 1usize..40,
    ) {
        assert_same_as_burns(seed, [batch, rows, d_in], d_out);
        assert_same_as_burns(seed, [rows, d_in], d_out);
    }
}
