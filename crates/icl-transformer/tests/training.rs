//! Gradients are right and the model learns.

mod common;

use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams};
use common::{normal_buffer, normal_tensor, tiny_config};
use lilad_icl_transformer::InContextTransformer;
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};

/// `sum(G(prompt) * weights)`: a scalar that every output feeds.
fn probe_loss(
    model: &InContextTransformer,
    x: Tensor<3>,
    y: Tensor<3>,
    weights: &Tensor<3>,
) -> Tensor<1> {
    (model.forward(x, y).unwrap() * weights.clone()).sum()
}

/// Replaces element `index` of a `[rows, cols]` parameter by `value + shift`.
fn shifted(param: &Param<Tensor<2>>, index: [usize; 2], shift: f32) -> Param<Tensor<2>> {
    let tensor = param.val();
    let [_, cols] = tensor.dims();
    let mut values = tensor_to_vec(tensor.clone());
    values[index[0] * cols + index[1]] += shift;
    Param::from_tensor(tensor_from_f32(&values, tensor.dims(), &tensor.device()))
}

#[test]
fn autodiff_gradients_match_finite_differences() {
    let device = BackendKind::Flex.seeded_device(21, true);
    let model = tiny_config().init(&device);
    let shape = [2, 5, 2];
    let x = normal_tensor(1, shape, &device);
    let y = normal_tensor(2, shape, &device);
    let weights = normal_tensor(3, [2, 5, 2], &device);

    let grads = probe_loss(&model, x.clone(), y.clone(), &weights).backward();
    let attn_grad = tensor_to_vec(model.h[0].attn.c_attn.weight.grad(&grads).unwrap());
    let wte_grad = tensor_to_vec(model.embedding.wte.weight.grad(&grads).unwrap());

    let inference = model.valid();
    let (x, y, weights) = (x.inner(), y.inner(), weights.inner());
    let h = 3e-3;
    let mut checked = 0;
    // A query weight of the first attention layer and an input weight, read
    // through the whole network.
    for (which, index, analytic) in [
        ("c_attn", [3, 1], attn_grad[3 * 48 + 1]),
        ("c_attn", [7, 20], attn_grad[7 * 48 + 20]),
        ("c_attn", [2, 40], attn_grad[2 * 48 + 40]),
        ("wte", [4, 5], wte_grad[4 * 16 + 5]),
        ("wte", [1, 11], wte_grad[16 + 11]),
    ] {
        let loss_at = |shift: f32| {
            let mut model = inference.clone();
            match which {
                "c_attn" => {
                    model.h[0].attn.c_attn.weight =
                        shifted(&model.h[0].attn.c_attn.weight, index, shift)
                }
                _ => {
                    model.embedding.wte.weight = shifted(&model.embedding.wte.weight, index, shift)
                }
            }
            tensor_to_vec(probe_loss(&model, x.clone(), y.clone(), &weights))[0] as f64
        };
        let numeric = (loss_at(h) - loss_at(-h)) / (2.0 * h as f64);
        let analytic = analytic as f64;
        let error = (numeric - analytic).abs();
        assert!(
            error <= 1e-2 * analytic.abs().max(1e-2),
            "{which}{index:?}: autodiff {analytic:e}, finite difference {numeric:e}"
        );
        checked += 1;
    }
    assert_eq!(checked, 5);
}

#[test]
fn gradient_flows_into_the_inputs() {
    let device = BackendKind::Flex.seeded_device(22, true);
    let model = tiny_config().init(&device);
    let x = normal_tensor(1, [1, 4, 2], &device).require_grad();
    let y = normal_tensor(2, [1, 4, 2], &device).require_grad();
    let weights = normal_tensor(3, [1, 4, 2], &device);
    let grads = probe_loss(&model, x.clone(), y.clone(), &weights).backward();
    let y_grad = tensor_to_vec(y.grad(&grads).unwrap());
    // The last pair's y is never context for any output.
    assert!(y_grad[6..].iter().all(|&g| g == 0.0), "{y_grad:?}");
    assert!(y_grad[..6].iter().any(|&g| g != 0.0), "{y_grad:?}");
}

/// `mean |G - y|^2` over a batch of random prompts of the task `y = A x`.
fn linear_task_batch(step: u64, a: &[f32; 4], device: &Device) -> (Tensor<3>, Tensor<3>) {
    let (batch, pairs) = (16, 9);
    let x = normal_buffer(1000 + step, batch * pairs * 2);
    let y: Vec<f32> = x
        .chunks(2)
        .flat_map(|s| [a[0] * s[0] + a[1] * s[1], a[2] * s[0] + a[3] * s[1]])
        .collect();
    let shape = [batch, pairs, 2];
    (
        tensor_from_f32(&x, shape, device),
        tensor_from_f32(&y, shape, device),
    )
}

#[test]
fn training_on_a_linear_map_reduces_the_loss() {
    let device = BackendKind::default().seeded_device(23, true);
    let mut model = tiny_config().with_d_model(32).init(&device);
    let mut optimizer = AdamConfig::new().init();
    let a = [0.8, -0.5, 0.3, 0.9];
    let mut losses = Vec::new();
    for step in 0..300 {
        let (x, y) = linear_task_batch(step, &a, &device);
        let prediction = model.forward(x, y.clone()).unwrap();
        let loss = (prediction - y).powi_scalar(2).mean();
        losses.push(tensor_to_vec(loss.clone())[0]);
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optimizer.step(3e-3, model, grads);
    }
    let first: f32 = losses[..10].iter().sum::<f32>() / 10.0;
    let last: f32 = losses[losses.len() - 10..].iter().sum::<f32>() / 10.0;
    assert!(last < first / 5.0, "loss went from {first} to {last}");
}
