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
    let rows: usize = shape[..D - 1].iter().product();
    let g = tensor_from_f32(&values(seed ^ 3, rows * d_out, 1.0), out_shape, device);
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
    let rows: usize = shape[..D - 1].iter().product();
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

/// The output and the gradients at `x`, the weight's base tensor and the bias, as bits, of
/// `sum(g * layer(x, view(base), bias))`.
fn pass_through_view(
    device: &Device,
    seed: u64,
    [batch, rows, d_in, d_out]: [usize; 4],
    base_shape: [usize; 2],
    view: &dyn Fn(Tensor<2>) -> Tensor<2>,
    layer: impl Fn(Tensor<3>, Tensor<2>, Option<Tensor<1>>) -> Tensor<3>,
) -> Pass {
    let x = tensor_from_f32(
        &values(seed, batch * rows * d_in, 2.0),
        [batch, rows, d_in],
        device,
    )
    .require_grad();
    let base_len = base_shape[0] * base_shape[1];
    let base = tensor_from_f32(&values(seed ^ 1, base_len, 0.5), base_shape, device).require_grad();
    let bias = tensor_from_f32(&values(seed ^ 2, d_out, 0.5), [d_out], device).require_grad();
    let output = layer(x.clone(), view(base.clone()), Some(bias.clone()));
    let g = tensor_from_f32(
        &values(seed ^ 3, batch * rows * d_out, 1.0),
        [batch, rows, d_out],
        device,
    );
    let grads = (output.clone() * g).sum().backward();
    Pass {
        output: bits(output),
        d_x: bits(x.grad(&grads).expect("x is tracked")),
        d_weight: bits(base.grad(&grads).expect("the base is tracked")),
        d_bias: Some(bits(bias.grad(&grads).expect("the bias is tracked"))),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    /// A transposed, a narrowed and an expanded weight, differentiated through the view to the
    /// tensor under it: burn's values and gradients bit for bit.
    #[test]
    fn views_of_the_weight_match_burns_linear_with_their_gradients(
        seed in any::<u64>(),
        batch in 1usize..4,
        rows in 1usize..20,
        d_in in 1usize..20,
        d_out in 1usize..20,
        kind in 0usize..4,
    ) {
        let (base_shape, view): ([usize; 2], Box<dyn Fn(Tensor<2>) -> Tensor<2>>) = match kind {
            0 => ([d_out, d_in], Box::new(|w: Tensor<2>| w.swap_dims(0, 1))),
            1 => ([d_in + 3, d_out + 2], Box::new(move |w: Tensor<2>| w.narrow(0, 2, d_in).narrow(1, 1, d_out))),
            2 => ([1, d_out], Box::new(move |w: Tensor<2>| w.expand([d_in, d_out]))),
            _ => ([d_in, 1], Box::new(move |w: Tensor<2>| w.expand([d_in, d_out]))),
        };
        let sizes = [batch, rows, d_in, d_out];
        for &backend in BackendKind::CPU {
            let device = backend.autodiff_device();
            let fused = pass_through_view(&device, seed, sizes, base_shape, &view, linear);
            let burns = pass_through_view(&device, seed, sizes, base_shape, &view, burns_linear);
            let what = format!("{backend:?}, view {kind}, {sizes:?}");
            prop_assert!(fused.output == burns.output, "{}: the outputs differ", what);
            prop_assert!(fused.d_x == burns.d_x, "{}: the gradients at x differ", what);
            prop_assert!(fused.d_weight == burns.d_weight, "{}: the gradients at the weight differ", what);
            prop_assert!(fused.d_bias == burns.d_bias, "{}: the gradients at the bias differ", what);
        }
    }

    /// Zero-sized batches, rows, inputs and outputs on flex: the shapes and the values of
    /// `x W + b` and of its gradients, computed on the host. (burn-flex 0.22's own product
    /// takes a segmentation fault in `gemm` on some of these shapes, `[0, 0, 0] x [0, 0]` the
    /// first, so it is not the reference here; burn-autodiff's `sum` of a tensor with an empty
    /// leading dimension differentiates to a gradient of another shape, so the batch is not
    /// empty.)
    #[test]
    fn zero_sized_dimensions_give_the_layer_and_its_gradients(
        seed in any::<u64>(),
        batch in 1usize..3,
        rows in 0usize..4,
        d_in in 0usize..4,
        d_out in 0usize..4,
    ) {
        let device = BackendKind::Flex.autodiff_device();
        let shape = [batch, rows, d_in];
        let fused = pass(&device, seed, shape, d_out, true, linear);
        let n = batch * rows;
        let (x, w, g) = (
            values(seed, n * d_in, 2.0),
            values(seed ^ 1, d_in * d_out, 0.5),
            values(seed ^ 3, n * d_out, 1.0),
        );
        let sum = |terms: &mut dyn Iterator<Item = f64>| terms.sum::<f64>();
        let want = [
            reference(seed, shape, d_out, true),
            (0..n * d_in)
                .map(|k| sum(&mut (0..d_out).map(|c| (g[k / d_in * d_out + c] * w[k % d_in * d_out + c]) as f64)))
                .collect(),
            (0..d_in * d_out)
                .map(|k| sum(&mut (0..n).map(|r| (x[r * d_in + k / d_out] * g[r * d_out + k % d_out]) as f64)))
                .collect(),
            (0..d_out).map(|c| sum(&mut (0..n).map(|r| g[r * d_out + c] as f64))).collect(),
        ];
        let got = [&fused.output, &fused.d_x, &fused.d_weight, fused.d_bias.as_ref().expect("a bias")];
        for (what, (got, want)) in ["output", "d_x", "d_weight", "d_bias"].iter().zip(got.iter().zip(&want)) {
            prop_assert_eq!(got.len(), want.len(), "{} of x {:?}, d_out {}", what, shape, d_out);
            for (g, w) in got.iter().zip(want) {
                let g = f32::from_bits(*g) as f64;
                prop_assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "{}: {} against {}", what, g, w);
            }
        }
    }
}
