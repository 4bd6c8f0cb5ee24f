//! The fused operations against burn's own on every CPU backend: the same values, and through
//! autodiff the same gradients, on random inputs; strided views included. The fused attention
//! against a query-by-query composition of burn's operations (no mask: each query's visible
//! keys cut out).

use burn::module::Param;
use burn::nn::LayerNormConfig;
use burn::tensor::activation::{gelu, softmax};
use lilad_tensor::ops::{causal_attention, layer_norm, prefix_attention, softmax_last};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};
use proptest::prelude::*;

mod common;
use common::values;

#[track_caller]
fn assert_close<const D: usize>(what: &str, got: Tensor<D>, want: Tensor<D>, tolerance: f32) {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes differ");
    for (i, (g, w)) in tensor_to_vec(got)
        .iter()
        .zip(tensor_to_vec(want))
        .enumerate()
    {
        assert!(
            (g - w).abs() <= tolerance * (1.0 + w.abs()),
            "{what}[{i}]: {g} against burn's {w}"
        );
    }
}

/// The gradient of `sum(weights * op(x))` at `x`, on `device` (an autodiff device).
fn gradient_at(
    device: &Device,
    x: &[f32],
    shape: [usize; 3],
    weights: &[f32],
    op: impl Fn(Tensor<3>) -> Tensor<3>,
) -> Tensor<3> {
    let x = tensor_from_f32(x, shape, device).require_grad();
    let loss = (op(x.clone()) * tensor_from_f32(weights, shape, device)).sum();
    let grads = loss.backward();
    x.grad(&grads).expect("x is tracked")
}

/// Multi-head attention query by query from burn's operations: query `i` against the first
/// `prefixes[i]` context keys and its own, `softmax(q K^T / sqrt(hd)) V`, heads concatenated.
///
/// # Shapes
/// - query_qkv: `[batch, queries, 3 d]`, context_qkv: `[batch, context, 3 d]`
/// - output: `[batch, queries, d]`
fn attention_query_by_query(
    query_qkv: Tensor<3>,
    context_qkv: Tensor<3>,
    prefixes: &[usize],
    n_head: usize,
) -> Tensor<3> {
    let [batch, queries, width] = query_qkv.dims();
    let d = width / 3;
    let head_dim = d / n_head;
    let heads = |qkv: &Tensor<3>, part: usize| {
        let tokens = qkv.dims()[1];
        qkv.clone()
            .narrow(2, part * d, d)
            .reshape([batch, tokens, n_head, head_dim])
            .swap_dims(1, 2) // [batch, heads, tokens, head_dim]
    };
    let (query, own_key, own_value) = (
        heads(&query_qkv, 0),
        heads(&query_qkv, 1),
        heads(&query_qkv, 2),
    );
    let (key, value) = (heads(&context_qkv, 1), heads(&context_qkv, 2));
    let outputs = prefixes
        .iter()
        .enumerate()
        .map(|(i, &prefix)| {
            let mut keys = vec![own_key.clone().narrow(2, i, 1)];
            let mut values = vec![own_value.clone().narrow(2, i, 1)];
            if prefix > 0 {
                keys.insert(0, key.clone().narrow(2, 0, prefix));
                values.insert(0, value.clone().narrow(2, 0, prefix));
            }
            let scores = query
                .clone()
                .narrow(2, i, 1)
                .matmul(Tensor::cat(keys, 2).swap_dims(2, 3))
                / (head_dim as f64).sqrt(); // [b, h, 1, prefix + 1]
            softmax(scores, 3).matmul(Tensor::cat(values, 2)) // [b, h, 1, hd]
        })
        .collect();
    Tensor::cat(outputs, 2)
        .swap_dims(1, 2)
        .reshape([batch, queries, d])
}

/// The fused attention against [`attention_query_by_query`] on every CPU backend, in value and
/// in the gradients at the queries' and the context's projections: `batch` elements, `n_head`
/// heads of `head_dim`, a context of `context` tokens (the queries' own when `causal`), one
/// query per prefix.
fn attention_against_burns(
    seed: u64,
    [batch, n_head, head_dim, context]: [usize; 4],
    prefixes: &[usize],
    causal: bool,
) {
    let (queries, width) = (prefixes.len(), 3 * n_head * head_dim);
    let query_values = values(seed, batch * queries * width, 2.0);
    let context_values = values(seed ^ 1, batch * context * width, 2.0);
    let weights = values(seed ^ 2, batch * queries * width / 3, 1.0);
    for &backend in BackendKind::CPU {
        let device = backend.autodiff_device();
        let name = backend.name();
        let query_qkv =
            tensor_from_f32(&query_values, [batch, queries, width], &device).require_grad();
        let context_qkv = if causal {
            query_qkv.clone()
        } else {
            tensor_from_f32(&context_values, [batch, context, width], &device).require_grad()
        };
        let fused = if causal {
            causal_attention(query_qkv.clone(), n_head)
        } else {
            prefix_attention(query_qkv.clone(), context_qkv.clone(), prefixes, n_head)
        };
        let burns =
            attention_query_by_query(query_qkv.clone(), context_qkv.clone(), prefixes, n_head);
        assert_close(
            &format!("{name} attention"),
            fused.clone(),
            burns.clone(),
            2e-6,
        );
        let w = tensor_from_f32(&weights, [batch, queries, width / 3], &device);
        let fused_grads = (fused * w.clone()).sum().backward();
        let burns_grads = (burns * w).sum().backward();
        assert_close(
            &format!("{name} attention gradient at the queries' projections"),
            query_qkv.grad(&fused_grads).unwrap(),
            query_qkv.grad(&burns_grads).unwrap(),
            2e-5,
        );
        if causal {
            continue;
        }
        let fused_at_context = context_qkv.grad(&fused_grads).unwrap();
        match context_qkv.grad(&burns_grads) {
            Some(burns_at_context) => assert_close(
                &format!("{name} attention gradient at the context's projections"),
                fused_at_context,
                burns_at_context,
                2e-5,
            ),
            // No query sees a context token.
            None => assert!(tensor_to_vec(fused_at_context).iter().all(|&g| g == 0.0)),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn attention_matches_burns_query_by_query_in_value_and_gradient(
        seed in any::<u64>(),
        batch in 1usize..3,
        n_head in 1usize..4,
        head_dim in 1usize..10,
        queries in 1usize..7,
        context in 0usize..6,
        prefix_seeds in proptest::collection::vec(any::<usize>(), 7),
        causal in any::<bool>(),
    ) {
        let context = if causal { queries } else { context };
        let prefixes: Vec<usize> = if causal {
            (0..queries).collect()
        } else {
            prefix_seeds[..queries].iter().map(|p| p % (context + 1)).collect()
        };
        attention_against_burns(seed, [batch, n_head, head_dim, context], &prefixes, causal);
    }

    #[test]
    fn gelu_and_softmax_match_burns_in_value_and_gradient(
        seed in any::<u64>(),
        batch in 1usize..4,
        rows in 1usize..7,
        cols in 1usize..40,
    ) {
        let shape = [batch, rows, cols];
        let len = batch * rows * cols;
        let x = values(seed, len, 8.0);
        let weights = values(seed ^ 1, len, 1.0);
        for &backend in BackendKind::CPU {
            let device = backend.device();
            let input = || tensor_from_f32(&x, shape, &device);
            // The fused erf is within 4e-7 of erf, so the GELU within 2e-7 |x|: 1.6e-6 at the
            // inputs' largest |x| of 8, where burn's rounds to within 1e-7.
            assert_close("gelu", lilad_tensor::ops::gelu(input()), gelu(input()), 2e-6);
            assert_close("softmax", softmax_last(input()), softmax(input(), 2), 1e-6);

            let autodiff = backend.autodiff_device();
            let fused = gradient_at(&autodiff, &x, shape, &weights, lilad_tensor::ops::gelu);
            let burns = gradient_at(&autodiff, &x, shape, &weights, gelu);
            assert_close("gelu gradient", fused, burns, 2e-6);
            let fused = gradient_at(&autodiff, &x, shape, &weights, softmax_last);
            let burns = gradient_at(&autodiff, &x, shape, &weights, |x| softmax(x, 2));
            assert_close("softmax gradient", fused, burns, 2e-6);
        }
    }

    #[test]
    fn layer_norm_matches_burns_in_value_and_in_every_gradient(
        seed in any::<u64>(),
        batch in 1usize..4,
        rows in 1usize..6,
        n in 2usize..40,
    ) {
        let shape = [batch, rows, n];
        let len = batch * rows * n;
        let x = values(seed, len, 3.0);
        let weights = values(seed ^ 1, len, 1.0);
        let gamma = values(seed ^ 2, n, 1.5);
        let beta = values(seed ^ 3, n, 0.5);
        for &backend in BackendKind::CPU {
            for autodiff in [false, true] {
                let device = if autodiff { backend.autodiff_device() } else { backend.device() };
                let mut ln = LayerNormConfig::new(n).with_epsilon(1e-5).init(&device);
                ln.gamma = Param::from_tensor(tensor_from_f32(&gamma, [n], &device));
                ln.beta = Some(Param::from_tensor(tensor_from_f32(&beta, [n], &device)));
                let beta_param = ln.beta.clone().expect("set above");
                let mut input = tensor_from_f32(&x, shape, &device);
                if autodiff {
                    input = input.require_grad();
                }
                let fused = layer_norm(input.clone(), ln.gamma.val(), beta_param.val(), 1e-5);
                let burns = ln.forward(input.clone());
                assert_close("layer norm", fused.clone(), burns.clone(), 2e-6);
                if !autodiff {
                    continue;
                }
                let w = tensor_from_f32(&weights, shape, &device);
                let fused_grads = (fused * w.clone()).sum().backward();
                let burns_grads = (burns * w).sum().backward();
                // The gradient at x scales with 1 / std of its row: where two values of a short
                // row nearly agree, two f32 evaluations of the same formula in another order
                // part by up to about 1e-4 of it (measured: 4.264921 against 4.264469). The
                // exact formula is checked in f64 against central differences (ops/kernels/layer_norm.rs).
                assert_close(
                    "layer norm gradient at x",
                    input.grad(&fused_grads).unwrap(),
                    input.grad(&burns_grads).unwrap(),
                    5e-4,
                );
                assert_close(
                    "layer norm gradient at gamma",
                    ln.gamma.grad(&fused_grads).unwrap(),
                    ln.gamma.grad(&burns_grads).unwrap(),
                    2e-5,
                );
                assert_close(
                    "layer norm gradient at beta",
                    beta_param.grad(&fused_grads).unwrap(),
                    beta_param.grad(&burns_grads).unwrap(),
                    2e-5,
                );
            }
        }
    }
}

/// Strided views (a transposed tensor, a narrowed one) give what their contiguous copies give:
/// the fused operations copy them into place first.
#[test]
fn strided_views_give_the_values_of_their_contiguous_copies() {
    let device = BackendKind::Flex.device();
    let x = tensor_from_f32(&values(5, 2 * 6 * 9, 6.0), [2, 6, 9], &device);
    let transposed = x.clone().swap_dims(1, 2); // [2, 9, 6], strided
    let copy = tensor_from_f32(&tensor_to_vec(transposed.clone()), [2, 9, 6], &device);
    let gelu_fused = lilad_tensor::ops::gelu(transposed.clone());
    assert_close("gelu", gelu_fused, gelu(copy.clone()), 1e-6);
    assert_close("softmax", softmax_last(transposed), softmax(copy, 2), 1e-6);
    let narrowed = x.narrow(2, 2, 5); // [2, 6, 5]
    let copy = tensor_from_f32(&tensor_to_vec(narrowed.clone()), [2, 6, 5], &device);
    assert_close("softmax", softmax_last(narrowed), softmax(copy, 2), 1e-6);
}

/// Masked scores (`-inf`) get weight zero and a zero gradient, as in burn's softmax.
#[test]
fn masked_scores_get_zero_weight_and_zero_gradient() {
    for &backend in BackendKind::CPU {
        let device = backend.autodiff_device();
        let scores = [0.5, f32::NEG_INFINITY, -1.0, 2.0, f32::NEG_INFINITY, 0.0];
        let weights = [1.0, 2.0, -1.0, 0.5, 3.0, 1.0];
        let gradient = tensor_to_vec(gradient_at(
            &device,
            &scores,
            [1, 2, 3],
            &weights,
            softmax_last,
        ));
        let output = tensor_to_vec(softmax_last(tensor_from_f32(&scores, [1, 2, 3], &device)));
        for i in [1, 4] {
            assert_eq!(output[i], 0.0, "{}: masked weight", backend.name());
            assert_eq!(gradient[i], 0.0, "{}: masked gradient", backend.name());
        }
        assert!(
            gradient.iter().all(|g| g.is_finite()),
            "{}: {gradient:?}",
            backend.name()
        );
    }
}

/// `got` and `want` agree within `tolerance`, or are both NaN, element by element.
#[track_caller]
fn assert_close_or_nan<const D: usize>(
    what: &str,
    got: Tensor<D>,
    want: Tensor<D>,
    tolerance: f32,
) {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes differ");
    for (i, (g, w)) in tensor_to_vec(got)
        .iter()
        .zip(tensor_to_vec(want))
        .enumerate()
    {
        let agree = if w.is_nan() || g.is_nan() {
            w.is_nan() && g.is_nan()
        } else if w.is_infinite() || g.is_infinite() {
            *g == w
        } else {
            (g - w).abs() <= tolerance * (1.0 + w.abs())
        };
        assert!(agree, "{what}[{i}]: {g} against burn's {w}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, failure_persistence: None, ..ProptestConfig::default() })]

    /// Rows with `NaN`, `+inf` and `-inf` among their values: the softmax and its gradient are
    /// burn's, `NaN` where burn's is.
    #[test]
    fn softmax_of_non_finite_values_matches_burns(
        seed in any::<u64>(),
        rows in 1usize..6,
        cols in 1usize..12,
        specials in proptest::collection::vec((any::<usize>(), 0usize..3), 0..6),
    ) {
        let shape = [1, rows, cols];
        let mut x = values(seed, rows * cols, 4.0);
        for (at, kind) in specials {
            let at = at % x.len();
            x[at] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][kind];
        }
        let weights = values(seed ^ 1, rows * cols, 1.0);
        for &backend in BackendKind::CPU {
            let device = backend.device();
            let input = || tensor_from_f32(&x, shape, &device);
            let name = backend.name();
            assert_close_or_nan(&format!("{name} softmax"), softmax_last(input()), softmax(input(), 2), 1e-6);
            let autodiff = backend.autodiff_device();
            let fused = gradient_at(&autodiff, &x, shape, &weights, softmax_last);
            let burns = gradient_at(&autodiff, &x, shape, &weights, |x| softmax(x, 2));
            assert_close_or_nan(&format!("{name} softmax gradient"), fused, burns, 2e-6);
        }
    }

    /// The GELU and its gradient past `|x| = 8`, up to `|x| = 1e4`: burn's within the fused
    /// erf's `2e-7 |x|`.
    #[test]
    fn gelu_far_from_the_origin_matches_burns(
        seed in any::<u64>(),
        scale in prop_oneof![Just(8.0f32), Just(30.0), Just(1e4)],
        len in 1usize..64,
    ) {
        let shape = [1, 1, len];
        let x = values(seed, len, scale);
        let weights = values(seed ^ 1, len, 1.0);
        for &backend in BackendKind::CPU {
            let device = backend.device();
            let input = || tensor_from_f32(&x, shape, &device);
            let name = backend.name();
            assert_close(&format!("{name} gelu"), lilad_tensor::ops::gelu(input()), gelu(input()), 2e-6);
            let autodiff = backend.autodiff_device();
            let fused = gradient_at(&autodiff, &x, shape, &weights, lilad_tensor::ops::gelu);
            let burns = gradient_at(&autodiff, &x, shape, &weights, gelu);
            assert_close(&format!("{name} gelu gradient"), fused, burns, 2e-6);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3, failure_persistence: None, ..ProptestConfig::default() })]

    /// More queries than a block of 64: the forward pass's blocks and the backward pass over
    /// every query of a batch element, against burn's composition query by query.
    #[test]
    fn attention_past_one_block_of_queries_matches_burns(
        seed in any::<u64>(),
        queries in 65usize..140,
        context in 0usize..80,
        causal in any::<bool>(),
    ) {
        let context = if causal { queries } else { context };
        let prefixes: Vec<usize> = if causal {
            (0..queries).collect()
        } else {
            (0..queries).map(|i| (i * 7 + seed as usize % 5) % (context + 1)).collect()
        };
        attention_against_burns(seed, [2, 2, 3, context], &prefixes, causal);
    }
}
