//! Pairs generated per second for each system.
//!
//! - `pairs/<system>`: one task's pairs on one thread (the per-core rate of RK4 or Euler steps
//!   plus the shuffle and the f32 conversion).
//! - `pool/<system>`: a whole pool of 8 tasks on all threads, as `cargo xtask generate` runs it.
//!
//! Run with `cargo bench -p lilad-benches --bench pool_generation`.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use lilad_dataset::{PoolConfig, TaskPool, task_pairs};
use lilad_systems::{BUILTIN_SYSTEMS, SystemSpec};

// mimalloc, as in xtask (see the crate docs).
lilad_benches::benchmark_allocator!();

const PAIRS: usize = 4000;

fn pairs_per_second(c: &mut Criterion) {
    let mut group = c.benchmark_group("pairs");
    group.sample_size(20);
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let task = &spec.draw_tasks(1, 1)[0];
        let d = spec.dim();
        let (mut x, mut y) = (vec![0f32; PAIRS * d], vec![0f32; PAIRS * d]);
        group.throughput(Throughput::Elements(PAIRS as u64));
        group.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter(|| task_pairs(&spec, task, 1, 0, spec.pool.rollout_steps, &mut x, &mut y))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("pool");
    group.sample_size(10);
    for name in BUILTIN_SYSTEMS {
        let spec = SystemSpec::builtin(name).unwrap();
        let config = PoolConfig {
            tasks: 8,
            pairs_per_task: PAIRS,
            rollout_steps: spec.pool.rollout_steps,
            seed: 1,
        };
        group.throughput(Throughput::Elements(
            (config.tasks * config.pairs_per_task) as u64,
        ));
        group.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter(|| TaskPool::generate(&spec, &config, || {}))
        });
    }
    group.finish();
}

criterion_group!(benches, pairs_per_second);
criterion_main!(benches);
