//! One training step of the in-context transformer G (forward over every
//! prefix, MSE loss, backward, Adam) on each CPU backend, at the paper's
//! size and at a small one, with the batch's gradient from one graph or
//! summed over 2 or 4 shards computed in parallel (`lilad_trainer::shard`,
//! as the trainer does it).
//!
//! The step is [`lilad_benches::TrainStepBench`], the one `cargo xtask compare-pytorch` times
//! against PyTorch.
//!
//! On the CPU backends unless `LILAD_BENCH_BACKENDS` names others:
//!
//! ```text
//! cargo bench -p lilad-benches --bench train_step
//! LILAD_BENCH_BACKENDS=wgpu cargo bench -p lilad-benches --features wgpu --bench train_step
//! ```

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use lilad_benches::{SHARDS, STEP_SIZES, TrainStepBench, bench_backends};
use lilad_tensor::BackendKind;
use std::time::Duration;

// mimalloc, as in xtask (see the crate docs).
lilad_benches::benchmark_allocator!();

fn train_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("train_step");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    for size in STEP_SIZES {
        for &backend in &bench_backends(BackendKind::CPU) {
            for shards in SHARDS {
                let mut bench = TrainStepBench::new(size, backend, shards);
                let id = match shards {
                    1 => BenchmarkId::new(size.name, backend),
                    _ => BenchmarkId::new(size.name, format!("{backend}-{shards}-shards")),
                };
                group.bench_function(id, |b| b.iter(|| bench.step()));
            }
        }
    }
    group.finish();
}

criterion_group!(benches, train_step);
criterion_main!(benches);
