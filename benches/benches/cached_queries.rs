//! Evaluating a large batch of queries against one cached context prefix
//! (the shape of the gamma bisection and of certification), at the paper's
//! size on each CPU backend, without autodiff.
//!
//! On the CPU backends unless `LILAD_BENCH_BACKENDS` names others:
//!
//! ```text
//! cargo bench -p lilad-benches --bench cached_queries
//! LILAD_BENCH_BACKENDS=wgpu cargo bench -p lilad-benches --features wgpu --bench cached_queries
//! ```

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use lilad_benches::{bench_backends, buffer};
use lilad_icl_transformer::InContextTransformerConfig;
use lilad_tensor::{BackendKind, tensor_from_f32, tensor_to_vec};
use std::time::Duration;

// mimalloc, as in xtask (see the crate docs).
lilad_benches::benchmark_allocator!();

const STATE_DIM: usize = 2;
const CONTEXT: usize = 128;
const QUERIES: usize = 4096;

fn cached_queries(c: &mut Criterion) {
    let mut group = c.benchmark_group("cached_queries");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(6));
    for &backend in &bench_backends(BackendKind::CPU) {
        let device = backend.seeded_device(0, false);
        let model = InContextTransformerConfig::paper_small(STATE_DIM, 1).init(&device);
        let shape = [1, CONTEXT + 1, STATE_DIM];
        let len = (CONTEXT + 1) * STATE_DIM;
        let x = tensor_from_f32(&buffer(1, len), shape, &device);
        let y = tensor_from_f32(&buffer(2, len), shape, &device);
        let cache = model.encode_context(x, y).expect("shapes fit");
        let queries = tensor_from_f32(
            &buffer(3, QUERIES * STATE_DIM),
            [1, QUERIES, STATE_DIM],
            &device,
        );
        group.bench_function(BenchmarkId::new("4096-queries-prefix128", backend), |b| {
            b.iter(|| {
                let out = model
                    .query(&cache, queries.clone(), CONTEXT)
                    .expect("shapes fit");
                tensor_to_vec(out).len()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, cached_queries);
criterion_main!(benches);
