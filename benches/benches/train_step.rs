//! One training step of the in-context transformer G (forward over every
//! prefix, MSE loss, backward, Adam) on each CPU backend, at the paper's
//! size and at a small one, with the batch's gradient from one graph or
//! summed over 2 or 4 shards computed in parallel (`lilad_trainer::shard`,
//! as the trainer does it).
//!
//! ```text
//! cargo bench -p lilad-benches --bench train_step
//! ```

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use lilad_benches::buffer;
use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_tensor::{BackendKind, Tensor, tensor_from_f32, tensor_to_vec};
use lilad_trainer::shard::{batch_shards, sum_gradients};
use std::time::Duration;

/// `(name, d_model, n_layer, n_head, context)`.
const SIZES: [(&str, usize, usize, usize, usize); 2] = [
    ("small-64x2x4-ctx64", 64, 2, 4, 64),
    ("paper-128x6x4-ctx128", 128, 6, 4, 128),
];
const BATCH: usize = 32;
const STATE_DIM: usize = 2;
/// Shards of the batch: 1 is one graph.
const SHARDS: [usize; 3] = [1, 2, 4];

fn train_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("train_step");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    for (name, d_model, n_layer, n_head, context) in SIZES {
        for &backend in BackendKind::CPU {
            let device = backend.seeded_device(0, true);
            let config = InContextTransformerConfig::new(STATE_DIM, STATE_DIM)
                .with_d_model(d_model)
                .with_n_layer(n_layer)
                .with_n_head(n_head)
                .with_max_context(context);
            let pairs = context + 1;
            let shape = [BATCH, pairs, STATE_DIM];
            let len = BATCH * pairs * STATE_DIM;
            let x: Tensor<3> = tensor_from_f32(&buffer(1, len), shape, &device);
            let y: Tensor<3> = tensor_from_f32(&buffer(2, len), shape, &device);
            for shards in SHARDS {
                let mut model: Option<InContextTransformer> = Some(config.init(&device));
                let mut optimizer = AdamConfig::new().init();
                let cut = batch_shards(BATCH, shards);
                let id = match shards {
                    1 => BenchmarkId::new(name, backend),
                    _ => BenchmarkId::new(name, format!("{backend}-{shards}-shards")),
                };
                group.bench_function(id, |b| {
                    b.iter(|| {
                        let current = model.take().expect("the model is put back every step");
                        let (grads, losses) = sum_gradients(&current, &cut, |shard| {
                            let fork = current.clone().fork(&device);
                            let (x, y) = (shard.of(&x), shard.of(&y));
                            let prediction = fork.forward(x, y.clone())?;
                            let loss = (prediction - y).powi_scalar(2).mean();
                            let value = shard.weight * tensor_to_vec(loss.clone())[0] as f64;
                            let grads = GradientsParams::from_grads(
                                loss.mul_scalar(shard.weight).backward(),
                                &fork,
                            );
                            Ok::<_, lilad_icl_transformer::ModelError>((grads, value))
                        })
                        .expect("shapes fit");
                        let next = optimizer.step(1e-4, current, grads);
                        // Reading a weight waits for the step to finish on lazy backends.
                        let _ = tensor_to_vec(next.head.bias.as_ref().expect("bias").val());
                        model = Some(next);
                        losses.iter().sum::<f64>()
                    })
                });
            }
        }
    }
    group.finish();
}

criterion_group!(benches, train_step);
criterion_main!(benches);
