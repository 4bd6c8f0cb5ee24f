//! LILAD's training steps at the quick profile's settings (model (32, 2, 4), context 32, batch
//! 16 in 2 shards) on SP (2 state dimensions) and on the PDE (100): one cycle of the profile's
//! alternation a sample, 10 steps of `G` and 5 of `V` through `Trainer::train_step` (the
//! shards' forward and backward passes, their sum and the optimiser's step), on a worker of
//! the rayon pool as `lilad_trainer::run` runs them. Reported in steps per second; `cargo
//! xtask throughput --profile quick` splits the rate by phase.
//!
//! A cycle, not a phase alone: each phase forks the frozen partner without tracking it, and
//! only the partner's own phase frees what those forks leave in the autodiff graph, so one
//! phase repeated alone slows down step after step, as no run does.
//!
//! The pool is small (`lilad_benches::timing_pool_size`). On flex unless
//! `LILAD_BENCH_BACKENDS` names others:
//!
//! ```text
//! cargo bench -p lilad-benches --bench lilad_step
//! ```

use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use lilad_benches::{bench_backends, timing_pool_size};
use lilad_dataset::{PoolConfig, TaskPool};
use lilad_systems::SystemSpec;
use lilad_tensor::BackendKind;
use lilad_trainer::{Method, Profile, TrainConfig, Trainer};

// mimalloc, as in xtask (see the crate docs).
lilad_benches::benchmark_allocator!();

fn lilad_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("lilad_step");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    for &backend in &bench_backends(&[BackendKind::default()]) {
        for system in ["sp", "pde"] {
            let spec = SystemSpec::builtin(system).unwrap();
            let mut config =
                // The alternation's steps cost the same from a warm start.
                TrainConfig::from_scratch(Profile::Quick, Method::Lilad, spec.dim(), &spec.train);
            // The alternation only, long enough that no sample reaches its end.
            config.steps = 1_000_000;
            config.lyapunov_fit = None;
            let cycle = config.switch_every + config.lyapunov_switch_every.unwrap_or(0);
            let (tasks, pairs_per_task) = timing_pool_size(&config);
            let pool_config = PoolConfig {
                tasks,
                pairs_per_task,
                ..PoolConfig::from_spec(&spec)
            };
            let pool = TaskPool::generate(&spec, &pool_config, || {});
            let device = backend.seeded_device(config.seed, true);
            let mut trainer = Trainer::new(config, &pool, spec.beta, device).unwrap();
            group.throughput(Throughput::Elements(cycle));
            let id = BenchmarkId::new(format!("quick-{system}/cycle-of-{cycle}"), backend);
            group.bench_function(id, |b| {
                b.iter(|| {
                    rayon::scope(|_| {
                        (0..cycle)
                            .map(|_| trainer.train_step().unwrap().loss)
                            .sum::<f32>()
                    })
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, lilad_step);
criterion_main!(benches);
