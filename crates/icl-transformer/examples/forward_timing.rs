//! Wall time of an inference forward pass of `G` and of a batch of cached
//! queries on each backend compiled in (wgpu with the cargo feature `wgpu`).
//!
//! ```text
//! cargo run -p lilad-icl-transformer --features wgpu --example forward_timing [BACKEND...]
//! ```
//!
//! Two sizes: the small `(64, 2, 4)` model and the paper's `(128, 6, 4)`,
//! batch 32 prompts of `context + 1` pairs of 2-dimensional states (the
//! training-step benchmark's shapes, without autodiff), and 1024 queries
//! against prefix `context` of one encoded prompt. The first call on a
//! backend is timed on its own: on wgpu it includes compiling the shaders.
//! Every time ends by copying the output back to the host, so asynchronous
//! backends are timed to completion.

use std::time::{Duration, Instant};

use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};

const STATE_DIM: usize = 2;
const BATCH: usize = 32;
const QUERIES: usize = 1024;
const REPEATS: usize = 5;

/// Deterministic values in `[-1, 1)` (a simple LCG).
fn buffer(seed: u64, len: usize) -> Vec<f32> {
    let mut state = seed.wrapping_add(1);
    (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn tensor(seed: u64, shape: [usize; 3], device: &Device) -> Tensor<3> {
    tensor_from_f32(&buffer(seed, shape.iter().product()), shape, device)
}

/// The first call's time and the median of `REPEATS` further calls.
fn time(mut run: impl FnMut() -> usize) -> (Duration, Duration) {
    let start = Instant::now();
    run();
    let first = start.elapsed();
    let mut times: Vec<Duration> = (0..REPEATS)
        .map(|_| {
            let start = Instant::now();
            run();
            start.elapsed()
        })
        .collect();
    times.sort();
    (first, times[REPEATS / 2])
}

fn report(backend: BackendKind, what: &str, (first, median): (Duration, Duration)) {
    println!(
        "{:>8}  {what:<40} first {:>9.1} ms   median of {REPEATS} {:>9.1} ms",
        backend.name(),
        first.as_secs_f64() * 1e3,
        median.as_secs_f64() * 1e3
    );
}

fn measure(backend: BackendKind, name: &str, config: &InContextTransformerConfig) {
    let device = backend.seeded_device(0, false);
    let model: InContextTransformer = config.init(&device);
    let pairs = config.max_context + 1;
    let shape = [BATCH, pairs, STATE_DIM];
    let (x, y) = (tensor(1, shape, &device), tensor(2, shape, &device));
    let forward = time(|| {
        let out = model.forward(x.clone(), y.clone()).expect("shapes fit");
        tensor_to_vec(out).len()
    });
    report(
        backend,
        &format!("{name}: forward, {BATCH} x {pairs} tokens"),
        forward,
    );

    let one = [1, pairs, STATE_DIM];
    let cache = model
        .encode_context(tensor(3, one, &device), tensor(4, one, &device))
        .expect("shapes fit");
    let queries = tensor(5, [1, QUERIES, STATE_DIM], &device);
    let cached = time(|| {
        let out = model
            .query(&cache, queries.clone(), config.max_context)
            .expect("shapes fit");
        tensor_to_vec(out).len()
    });
    report(
        backend,
        &format!("{name}: {QUERIES} queries, prefix {}", config.max_context),
        cached,
    );
}

fn main() {
    let backends: Vec<BackendKind> = std::env::args()
        .skip(1)
        .map(|name| name.parse().unwrap_or_else(|err| panic!("{err}")))
        .collect();
    let backends = if backends.is_empty() {
        BackendKind::ALL.to_vec()
    } else {
        backends
    };
    let small = InContextTransformerConfig::new(STATE_DIM, STATE_DIM)
        .with_d_model(64)
        .with_n_layer(2)
        .with_n_head(4)
        .with_max_context(64);
    let paper = InContextTransformerConfig::paper_small(STATE_DIM, STATE_DIM);
    for backend in backends {
        measure(backend, "(64, 2, 4)", &small);
        measure(backend, "(128, 6, 4)", &paper);
    }
}
