//! The fused operations on inputs at the edges of what burn accepts: values a query cannot see
//! that are not finite, prefixes that do not fit the context, empty dimensions, and the GELU
//! far out on the line; through autodiff where the operation has a backward pass. The fused
//! kernels run on flex; on ndarray the same calls are burn's own operations, checked here where
//! burn itself takes the input.

use std::panic::{AssertUnwindSafe, catch_unwind};

use lilad_tensor::ops::{
    causal_attention, gelu, layer_norm, linear, prefix_attention, softmax_last,
};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};

mod common;
use common::values;

/// The panic message of `f`, which must panic.
#[track_caller]
fn panic_message(f: impl FnOnce()) -> String {
    let payload = catch_unwind(AssertUnwindSafe(f)).expect_err("expected a panic");
    payload
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default()
}

/// Prefix attention of three queries (prefixes 2, 3 and 7) over 8 context tokens, two heads of
/// 2, where context token `bad`'s key and value are NaN: the outputs of the first two queries,
/// which do not see it, and the gradients at their projections.
fn prefix_attention_with_a_bad_token(device: &Device, bad: Option<usize>) -> (Vec<f32>, Vec<f32>) {
    let (context, d) = (8, 4);
    let mut context_qkv = values(11, context * 3 * d, 1.0);
    if let Some(bad) = bad {
        context_qkv[bad * 3 * d + d..(bad + 1) * 3 * d].fill(f32::NAN);
    }
    let query = tensor_from_f32(&values(13, 3 * 3 * d, 1.0), [1, 3, 3 * d], device).require_grad();
    let context_qkv = tensor_from_f32(&context_qkv, [1, context, 3 * d], device);
    let out = prefix_attention(query.clone(), context_qkv, &[2, 3, 7], 2);
    let weights = tensor_from_f32(&values(12, 3 * d, 1.0), [1, 3, d], device);
    // The third query sees the NaN token: its output, and through it the loss, are NaN; the
    // loss reads the first two only.
    let seen = (out.clone() * weights).slice([0..1, 0..2, 0..d]);
    let grads = seen.sum().backward();
    let grad = tensor_to_vec(query.grad(&grads).expect("tracked"));
    let out = tensor_to_vec(out);
    (out[..2 * d].to_vec(), grad[..2 * 3 * d].to_vec())
}

/// On flex, whose fused attention multiplies the weights of a block of queries with every key
/// that some query of the block sees. (burn's composition on the other backends is a masked
/// softmax, and carries the NaN as PyTorch's would.)
#[test]
fn a_token_a_query_does_not_see_reaches_neither_its_output_nor_its_gradient() {
    let device = BackendKind::Flex.autodiff_device();
    let (clean_out, clean_grad) = prefix_attention_with_a_bad_token(&device, None);
    let (out, grad) = prefix_attention_with_a_bad_token(&device, Some(5));
    for (what, got, want) in [
        ("output", &out, &clean_out),
        ("gradient", &grad, &clean_grad),
    ] {
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-6 * (1.0 + w.abs()),
                "{what}[{i}]: {g} against {w} without the NaN token"
            );
        }
    }
    // Causal: a future token's NaN reaches no past output.
    let (tokens, d) = (8, 4);
    let mut qkv = values(14, tokens * 3 * d, 1.0);
    qkv[5 * 3 * d..6 * 3 * d].fill(f32::NAN);
    let out = tensor_to_vec(causal_attention(
        tensor_from_f32(&qkv, [1, tokens, 3 * d], &device),
        2,
    ));
    assert!(out[..5 * d].iter().all(|v| v.is_finite()), "{out:?}");
    assert!(out[5 * d..].iter().all(|v| v.is_nan()), "{out:?}");
}

#[test]
fn a_prefix_past_the_context_or_a_wrong_count_is_refused_on_every_path() {
    for &backend in BackendKind::CPU {
        let device = backend.device();
        let d = 4;
        let query = tensor_from_f32(&values(1, 2 * 3 * d, 1.0), [1, 2, 3 * d], &device);
        let context = tensor_from_f32(&values(2, 3 * 3 * d, 1.0), [1, 3, 3 * d], &device);
        let longer = panic_message(|| {
            prefix_attention(query.clone(), context.clone(), &[1, 4], 2);
        });
        assert!(
            longer.contains("prefix of 4 tokens in a context of 3"),
            "{}: {longer}",
            backend.name()
        );
        // No context key visible: the count is still checked.
        let count = panic_message(|| {
            prefix_attention(query.clone(), context.clone(), &[0, 0, 0], 2);
        });
        assert!(
            count.contains("3 prefixes for 2 queries"),
            "{}: {count}",
            backend.name()
        );
    }
}

#[test]
fn empty_last_dimensions_give_empty_outputs_and_gradients() {
    // burn-ndarray's own softmax refuses an empty axis ("Cannot compute arg over an empty
    // axis"); flex's takes it, and so does the fused backward pass.
    let device = BackendKind::Flex.autodiff_device();
    let x = Tensor::<2>::zeros([3, 0], &device).require_grad();
    let grads = softmax_last(x.clone()).sum().backward();
    assert_eq!(x.grad(&grads).map(|g| g.dims()), Some([3, 0]));

    // LayerNorm over no features: the composed backward pass (ndarray) and the fused one.
    for &backend in BackendKind::CPU {
        let device = backend.autodiff_device();
        let x = Tensor::<2>::zeros([3, 0], &device).require_grad();
        let gamma = Tensor::<1>::zeros([0], &device).require_grad();
        let beta = Tensor::<1>::zeros([0], &device).require_grad();
        let out = layer_norm(x.clone(), gamma.clone(), beta, 1e-5);
        let grads = out.sum().backward();
        let name = backend.name();
        assert_eq!(x.grad(&grads).map(|g| g.dims()), Some([3, 0]), "{name}");
        assert_eq!(gamma.grad(&grads).map(|g| g.dims()), Some([0]), "{name}");
    }

    // A layer of no outputs, with a bias, on flex's fused path.
    let x = tensor_from_f32(&values(3, 6, 1.0), [2, 3], &device).require_grad();
    let weight = Tensor::<2>::zeros([3, 0], &device).require_grad();
    let bias = Tensor::<1>::zeros([0], &device).require_grad();
    let out = linear(x.clone(), weight, Some(bias));
    assert_eq!(out.dims(), [2, 0]);
    let grads = out.sum().backward();
    assert_eq!(
        tensor_to_vec(x.grad(&grads).expect("tracked")),
        vec![0.0; 6]
    );
}

/// The fused GELU on flex against burn-flex's own at finite inputs, and its limits 1 and 0 at
/// the infinities (where burn-flex's is NaN; burn-ndarray's own derivative is NaN at every one
/// of these inputs, and ndarray runs burn's).
#[test]
fn the_gelu_derivative_has_burns_limits_far_out_on_the_line() {
    let x = [
        1e37f32,
        -1e37,
        f32::INFINITY,
        f32::NEG_INFINITY,
        1e30,
        -1e30,
    ];
    let device = BackendKind::Flex.autodiff_device();
    let derivative = |f: fn(Tensor<1>) -> Tensor<1>| {
        let input = tensor_from_f32(&x, [6], &device).require_grad();
        let grads = f(input.clone()).sum().backward();
        tensor_to_vec(input.grad(&grads).expect("tracked"))
    };
    let fused = derivative(gelu);
    assert_eq!(fused, [1.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
    let burns = derivative(burn::tensor::activation::gelu);
    for i in [0, 1, 4, 5] {
        assert_eq!(fused[i], burns[i], "gelu'({})", x[i]);
    }
}
