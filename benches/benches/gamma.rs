//! gamma bisection throughput: states certified per second.
//!
//! For one encoded test-time context, the batched path certifies a batch of states together
//! (each bisection step one batched query of V against the cached context). The
//! straightforward port of the paper's procedure certifies one state at a time and runs the
//! full prompt (context + query) through the model for every evaluation of G and V.
//!
//! Sizes: the small CPU size (64, 2, 4) with context 64 and the paper's (128, 6, 4) with
//! context 128; batches of 1, 64 and 4096 states (the straightforward path's rate does not
//! depend on the batch: it is measured on a few states). Also a plain f32 matrix multiply on
//! the same backend, the yardstick for the arithmetic rate. The models, context and states are
//! [`lilad_benches::GammaBench`]'s, the ones `cargo xtask throughput` times.
//!
//! On flex unless `LILAD_BENCH_BACKENDS` names other backends:
//!
//! ```text
//! cargo bench -p lilad-benches --bench gamma
//! LILAD_BENCH_BACKENDS=wgpu cargo bench -p lilad-benches --features wgpu --bench gamma
//! ```

use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use lilad_benches::{GAMMA_BETA, GammaBench, STEP_SIZES, bench_backends, buffer};
use lilad_certify::CertifyConfig;
use lilad_icl_transformer::InContextTransformer;
use lilad_lyapunov::LyapunovModel;
use lilad_tensor::{BackendKind, Tensor, tensor_from_f32, tensor_to_vec};

// mimalloc, as in xtask (see the crate docs).
lilad_benches::benchmark_allocator!();

const STATE_DIM: usize = lilad_benches::STATE_DIM;

/// The straightforward port: one state, the whole prompt re-encoded for every evaluation.
struct Straightforward<'a> {
    g: &'a InContextTransformer,
    v: &'a LyapunovModel,
    context_x: Vec<f32>,
    context_y: Vec<f32>,
    pairs: usize,
}

impl Straightforward<'_> {
    /// Runs the prompt `context + (query, 0)` and reads the last output.
    fn prompt(&self, query: &[f32]) -> (Tensor<3>, Tensor<3>) {
        let device = self.g.device();
        let mut x = self.context_x.clone();
        x.extend_from_slice(query);
        let mut y = self.context_y.clone();
        y.extend(std::iter::repeat_n(0.0, STATE_DIM));
        let shape = [1, self.pairs + 1, STATE_DIM];
        (
            tensor_from_f32(&x, shape, &device),
            tensor_from_f32(&y, shape, &device),
        )
    }

    fn g(&self, x: &[f32]) -> Vec<f32> {
        let (px, py) = self.prompt(x);
        let out = tensor_to_vec(self.g.forward(px, py).unwrap());
        out[self.pairs * STATE_DIM..].to_vec()
    }

    fn v(&self, x: &[f32]) -> f32 {
        let (px, py) = self.prompt(x);
        *tensor_to_vec(self.v.forward(px, py).unwrap())
            .last()
            .unwrap()
    }

    fn gamma(&self, x: &[f32], config: &CertifyConfig) -> f64 {
        let prediction = self.g(x);
        let target = GAMMA_BETA * (1.0 - config.margin) * self.v(x) as f64;
        let scaled = |g: f64| {
            prediction
                .iter()
                .map(|&p| g as f32 * p)
                .collect::<Vec<f32>>()
        };
        if (self.v(&prediction) as f64) < target {
            return 1.0;
        }
        let (mut lo, mut hi) = (0.0, 1.0);
        while hi - lo > config.tolerance {
            let mid = 0.5 * (lo + hi);
            if (self.v(&scaled(mid)) as f64) < target {
                lo = mid
            } else {
                hi = mid
            }
        }
        lo
    }
}

fn gamma_throughput(c: &mut Criterion) {
    let backends = bench_backends(&[BackendKind::default()]);
    let config = CertifyConfig::default();
    let mut group = c.benchmark_group("gamma");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    // The backend in the name only where the run names backends: the default run's names
    // carry no backend, as the recorded figures' names do (docs/BENCHMARKS.md).
    let named = |name: &str, backend: BackendKind| match backends.as_slice() {
        [BackendKind::Flex] => name.to_owned(),
        _ => format!("{name}/{backend}"),
    };
    for &backend in &backends {
        for size in STEP_SIZES {
            let bench = GammaBench::new(size, backend);
            let model = bench.certified().unwrap();
            let encoded = bench.encode(&model).unwrap();
            for batch in [1usize, 64, 4096] {
                let states = bench.states(batch);
                let attenuated = model
                    .gamma(&encoded, &states)
                    .unwrap()
                    .attenuated
                    .iter()
                    .filter(|&&a| a)
                    .count();
                let id = named(&format!("{}/batched", size.name), backend);
                eprintln!("gamma/{id}/{batch}: {attenuated} of {batch} states attenuated");
                group.throughput(Throughput::Elements(batch as u64));
                group.bench_function(BenchmarkId::new(id, batch), |b| {
                    b.iter(|| model.gamma(&encoded, &states).unwrap())
                });
            }
            let (context_x, context_y) = bench.context();
            let naive = Straightforward {
                g: bench.dynamics(),
                v: bench.lyapunov(),
                context_x: context_x.to_vec(),
                context_y: context_y.to_vec(),
                pairs: bench.pairs(),
            };
            let states = bench.states(4);
            group.throughput(Throughput::Elements(4));
            group.bench_function(
                BenchmarkId::new(named(&format!("{}/straightforward", size.name), backend), 4),
                |b| {
                    b.iter(|| {
                        states
                            .chunks(STATE_DIM)
                            .map(|x| naive.gamma(x, &config))
                            .sum::<f64>()
                    })
                },
            );
        }
    }
    group.finish();

    // The yardstick: one f32 matrix multiply on the same backend, 2 n^3 flops.
    let mut group = c.benchmark_group("matmul");
    group.sample_size(10);
    for &backend in &backends {
        let device = backend.device();
        for n in [256usize, 1024] {
            let a: Tensor<2> = tensor_from_f32(&buffer(5, n * n), [n, n], &device);
            let b: Tensor<2> = tensor_from_f32(&buffer(6, n * n), [n, n], &device);
            group.throughput(Throughput::Elements((2 * n * n * n) as u64));
            let id = BenchmarkId::new(named("f32-flops", backend), n);
            group.bench_function(id, |bench| {
                bench.iter(|| tensor_to_vec(a.clone().matmul(b.clone())))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, gamma_throughput);
criterion_main!(benches);
