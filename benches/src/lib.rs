//! Shared helpers of the criterion benchmarks in `benches/`, the training step of `G` that
//! both the `train_step` benchmark and `cargo xtask compare-pytorch` time ([`TrainStepBench`]),
//! and the certification that both the `gamma` benchmark and `cargo xtask throughput` time
//! ([`GammaBench`]).
//!
//! The benchmarks run on the CPU backends unless `LILAD_BENCH_BACKENDS` names others
//! ([`bench_backends`]); a GPU backend needs its feature built in:
//!
//! ```text
//! LILAD_BENCH_BACKENDS=wgpu cargo bench -p lilad-benches --features wgpu --bench gamma
//! ```
//!
//! With the default `mimalloc` feature every benchmark binary declares mimalloc, the allocator
//! of the `xtask` binary, as its `#[global_allocator]` ([`benchmark_allocator!`]), so the
//! numbers are those a user's training and certification runs see; `--no-default-features`
//! measures with the system allocator. The library itself declares none: a binary that links
//! it (`xtask`) keeps its own.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use lilad_certify::{CertifiedModel, CertifyConfig, CertifyError, EncodedContext};
use lilad_icl_transformer::{InContextTransformer, InContextTransformerConfig, ModelError};
use lilad_lyapunov::{LyapunovConfig, LyapunovModel};
use lilad_tensor::{BackendKind, Device, Tensor, tensor_from_f32, tensor_to_vec};
use lilad_trainer::TrainConfig;
use lilad_trainer::shard::{BatchShard, batch_shards, sum_gradients};

/// The environment variable that names the backends a benchmark runs on.
pub const BACKENDS_VAR: &str = "LILAD_BENCH_BACKENDS";

/// The backends a benchmark runs on: those `LILAD_BENCH_BACKENDS` names (comma-separated,
/// `wgpu` or `flex,wgpu`), else `default`. A name this build cannot run ends the benchmark
/// with a message that says which feature builds it, not a panic.
pub fn bench_backends(default: &[BackendKind]) -> Vec<BackendKind> {
    let Ok(text) = std::env::var(BACKENDS_VAR) else {
        return default.to_vec();
    };
    parse_backends(&text).unwrap_or_else(|message| {
        eprintln!("error: {BACKENDS_VAR}={text}: {message}");
        std::process::exit(2)
    })
}

/// The backends of a comma-separated list, in its order, each once.
pub fn parse_backends(text: &str) -> Result<Vec<BackendKind>, String> {
    let mut backends = Vec::new();
    for name in text
        .split(',')
        .map(str::trim)
        .filter(|name| !name.is_empty())
    {
        let backend = name.parse::<BackendKind>().map_err(|err| err.to_string())?;
        if !backends.contains(&backend) {
            backends.push(backend);
        }
    }
    if backends.is_empty() {
        return Err(format!(
            "names no backend; name one of {}",
            BackendKind::names()
        ));
    }
    Ok(backends)
}

/// Declares the benchmarks' `#[global_allocator]`: mimalloc with the `mimalloc` feature, else
/// none (the system allocator). Each benchmark binary invokes it once at its top level.
///
/// Training and bisection allocate and free megabyte-sized tensors at every operation. glibc
/// hands such blocks back to the kernel and the next operation faults them in again, zeroed
/// page by page; mimalloc keeps freed pages for reuse (docs/notes/2026-12-18-performance-history.md).
#[macro_export]
macro_rules! benchmark_allocator {
    () => {
        #[cfg(feature = "mimalloc")]
        #[global_allocator]
        static ALLOCATOR: $crate::MiMalloc = $crate::MiMalloc;
    };
}

/// The allocator [`benchmark_allocator!`] declares.
#[cfg(feature = "mimalloc")]
#[doc(hidden)]
pub use mimalloc::MiMalloc;

/// Deterministic inputs in `[-1, 1)`: the same buffer for the same `(seed, len)` on every run
/// and machine, so benchmark inputs do not depend on a random number generator.
pub fn buffer(seed: u32, len: usize) -> Vec<f32> {
    (0..len as u32)
        .map(|i| {
            ((i.wrapping_mul(2654435761).wrapping_add(seed * 40503)) >> 8) as f32
                / (1u32 << 23) as f32
                - 1.0
        })
        .collect()
}

/// Prompts in one batch of the training step.
pub const BATCH: usize = 32;
/// Dimension of a state in the training step.
pub const STATE_DIM: usize = 2;
/// Adam's learning rate in the training step.
pub const LEARNING_RATE: f64 = 1e-4;
/// Shard counts the training step is timed at: 1 is one graph.
pub const SHARDS: [usize; 3] = [1, 2, 4];
/// [`buffer`] seeds of the context states `x` and next states `y`.
pub const INPUT_SEEDS: [u32; 2] = [1, 2];
/// Seed of the model's initial weights ([`InContextTransformerConfig::init_seeded`]).
pub const WEIGHT_SEED: u64 = 0;

/// One model size of the training step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepSize {
    /// Short name: `small` or `paper`.
    pub key: &'static str,
    /// The benchmark's group name, e.g. `small-64x2x4-ctx64`.
    pub name: &'static str,
    /// Width of the residual stream.
    pub d_model: usize,
    /// Number of transformer blocks.
    pub n_layer: usize,
    /// Number of attention heads.
    pub n_head: usize,
    /// Context pairs; a prompt has `context + 1` pairs, one token each.
    pub context: usize,
}

/// The sizes the training step is timed at: a small CPU size and the paper's.
pub const STEP_SIZES: [StepSize; 2] = [
    StepSize {
        key: "small",
        name: "small-64x2x4-ctx64",
        d_model: 64,
        n_layer: 2,
        n_head: 4,
        context: 64,
    },
    StepSize {
        key: "paper",
        name: "paper-128x6x4-ctx128",
        d_model: 128,
        n_layer: 6,
        n_head: 4,
        context: 128,
    },
];

impl StepSize {
    /// This size with a context of `context` pairs (its key and name stay).
    pub fn with_context(self, context: usize) -> Self {
        Self { context, ..self }
    }

    /// The size whose [`key`](Self::key) is `key`.
    pub fn by_key(key: &str) -> Option<StepSize> {
        STEP_SIZES.into_iter().find(|size| size.key == key)
    }

    /// Pairs (and tokens) of one prompt: `context + 1`.
    pub fn pairs(&self) -> usize {
        self.context + 1
    }

    /// The shape `[BATCH, pairs, STATE_DIM]` of the inputs.
    pub fn input_shape(&self) -> [usize; 3] {
        [BATCH, self.pairs(), STATE_DIM]
    }

    /// The model's configuration at this size (the paper's linear output layer).
    pub fn config(&self) -> InContextTransformerConfig {
        self.config_for(STATE_DIM, STATE_DIM)
    }

    /// The configuration at this size for `state_dim`-dimensional states and `outputs` outputs
    /// a token (`state_dim` for `G`, 1 for `V`'s transformer).
    pub fn config_for(&self, state_dim: usize, outputs: usize) -> InContextTransformerConfig {
        InContextTransformerConfig::new(state_dim, outputs)
            .with_d_model(self.d_model)
            .with_n_layer(self.n_layer)
            .with_n_head(self.n_head)
            .with_max_context(self.context)
    }

    /// The inputs `x` and `y` as flat row-major buffers of [`input_shape`](Self::input_shape).
    pub fn inputs(&self) -> [Vec<f32>; 2] {
        let len = self.input_shape().iter().product();
        INPUT_SEEDS.map(|seed| buffer(seed, len))
    }
}

/// One training step of `G` at one size, ready to run again and again: the forward pass over
/// every prefix of [`BATCH`] prompts, MSE loss, backward pass and an Adam update at
/// [`LEARNING_RATE`], with the gradient from one graph or summed over shards computed in
/// parallel on the current rayon pool (`lilad_trainer::shard`, as the trainer does it).
pub struct TrainStepBench {
    device: Device,
    x: Tensor<3>,
    y: Tensor<3>,
    shards: Vec<BatchShard>,
    model: Option<InContextTransformer>,
    optimizer: ModuleOptimizer,
}

impl TrainStepBench {
    /// The model at `size` with its initial weights from [`WEIGHT_SEED`], the inputs from
    /// [`INPUT_SEEDS`] and a fresh Adam, on `backend` with autodiff; the batch cut into
    /// `shards` shards.
    pub fn new(size: StepSize, backend: BackendKind, shards: usize) -> Self {
        Self::with_state_dim(size, STATE_DIM, backend, shards)
    }

    /// [`new`](Self::new) for `state_dim`-dimensional states: the inputs are
    /// `buffer(seed, BATCH (context + 1) state_dim)` for the same seeds.
    pub fn with_state_dim(
        size: StepSize,
        state_dim: usize,
        backend: BackendKind,
        shards: usize,
    ) -> Self {
        let device = backend.seeded_device(0, true);
        let shape = [BATCH, size.pairs(), state_dim];
        let [x, y] = INPUT_SEEDS
            .map(|seed| tensor_from_f32(&buffer(seed, shape.iter().product()), shape, &device));
        Self {
            model: Some(
                size.config_for(state_dim, state_dim)
                    .init_seeded(WEIGHT_SEED, &device),
            ),
            optimizer: AdamConfig::new().init(),
            shards: batch_shards(BATCH, shards),
            device,
            x,
            y,
        }
    }

    /// The model as it is now.
    pub fn model(&self) -> &InContextTransformer {
        self.model
            .as_ref()
            .expect("the model is put back every step")
    }

    /// Runs one step and returns the batch's loss before the update.
    pub fn step(&mut self) -> f64 {
        let current = self.model.take().expect("the model is put back every step");
        let (grads, losses) = sum_gradients(&current, &self.shards, |shard| {
            self.shard_step(&current, shard)
        })
        .expect("the inputs fit the model");
        let next = self.optimizer.step(LEARNING_RATE, current, grads);
        // Reading a weight waits for the step to finish on lazy backends.
        let _ = tensor_to_vec(next.head.bias.as_ref().expect("head has a bias").val());
        self.model = Some(next);
        losses.iter().sum()
    }

    /// One shard's weighted loss and gradients, on a fork of the model.
    fn shard_step(
        &self,
        model: &InContextTransformer,
        shard: &BatchShard,
    ) -> Result<(GradientsParams, f64), ModelError> {
        let fork = model.clone().fork(&self.device);
        let (x, y) = (shard.of(&self.x), shard.of(&self.y));
        let prediction = fork.forward(x, y.clone())?;
        let loss = (prediction - y).powi_scalar(2).mean();
        let value = shard.weight * tensor_to_vec(loss.clone())[0] as f64;
        let grads = GradientsParams::from_grads(loss.mul_scalar(shard.weight).backward(), &fork);
        Ok((grads, value))
    }
}

/// The pool a timing of `config`'s training steps needs, `(tasks, pairs per task)`: the batch's
/// tasks and the held-out ones, each with twice a prompt's pairs. A step's cost does not depend
/// on the pool's size, so neither the benchmark nor `cargo xtask throughput` generates the
/// profile's.
pub fn timing_pool_size(config: &TrainConfig) -> (usize, usize) {
    (
        config.batch_tasks + config.validation_tasks,
        2 * (config.model.context + 1),
    )
}

/// Decrease rate the certification of [`GammaBench`] certifies for.
pub const GAMMA_BETA: f64 = 0.9;
/// Scale of the states [`GammaBench`] certifies: near the origin an untrained `G`'s offset
/// dominates, `V` grows along `G` and nearly every state needs bisection, which is what the
/// benchmark measures.
pub const GAMMA_STATE_SCALE: f32 = 0.02;

/// gamma bisection under one encoded context: models, the context's pairs and the states.
///
/// The context holds `pairs` pairs of [`buffer`]s (seeds 1 and 2, the next states scaled by
/// 0.9); a batch of `n` states is `buffer(3 + n)` times [`GAMMA_STATE_SCALE`]. The models are
/// untrained, their weights drawn on the host from a seed ([`InContextTransformerConfig::
/// init_seeded`]), so every backend certifies the same models.
pub struct GammaBench {
    dynamics: InContextTransformer,
    lyapunov: LyapunovModel,
    context_x: Vec<f32>,
    context_y: Vec<f32>,
}

impl GammaBench {
    /// The benchmark's models at `size` (the paper's linear head, `V` with the default warp),
    /// weights from [`WEIGHT_SEED`], on `backend` without autodiff, under a context of
    /// `size.context` pairs of [`STATE_DIM`]-dimensional states.
    pub fn new(size: StepSize, backend: BackendKind) -> Self {
        Self::with_state_dim(size, STATE_DIM, backend)
    }

    /// [`new`](Self::new) for states of `state_dim` dimensions.
    pub fn with_state_dim(size: StepSize, state_dim: usize, backend: BackendKind) -> Self {
        let device = backend.device();
        Self::with_models(
            size.config_for(state_dim, state_dim)
                .init_seeded(WEIGHT_SEED, &device),
            LyapunovConfig::new(size.config_for(state_dim, 1)).init_seeded(WEIGHT_SEED, &device),
            size.context,
        )
    }

    /// Given models (on a device without autodiff) under a context of `pairs` pairs.
    pub fn with_models(
        dynamics: InContextTransformer,
        lyapunov: LyapunovModel,
        pairs: usize,
    ) -> Self {
        let len = pairs * dynamics.config().state_dim;
        let scaled = |values: Vec<f32>, scale: f32| values.into_iter().map(|v| v * scale).collect();
        Self {
            context_x: buffer(1, len),
            context_y: scaled(buffer(2, len), 0.9),
            dynamics,
            lyapunov,
        }
    }

    /// The certified model at [`GAMMA_BETA`] with the default settings.
    pub fn certified(&self) -> Result<CertifiedModel<'_>, CertifyError> {
        CertifiedModel::new(
            &self.dynamics,
            &self.lyapunov,
            GAMMA_BETA,
            CertifyConfig::default(),
        )
    }

    /// The context, encoded once for both models.
    pub fn encode(&self, model: &CertifiedModel<'_>) -> Result<EncodedContext, CertifyError> {
        model.encode(&self.context_x, &self.context_y)
    }

    /// `G`.
    pub fn dynamics(&self) -> &InContextTransformer {
        &self.dynamics
    }

    /// `V`.
    pub fn lyapunov(&self) -> &LyapunovModel {
        &self.lyapunov
    }

    /// The context's states and next states, `[pairs, state_dim]` each.
    pub fn context(&self) -> (&[f32], &[f32]) {
        (&self.context_x, &self.context_y)
    }

    /// The context's pairs.
    pub fn pairs(&self) -> usize {
        self.context_x.len() / self.dynamics.config().state_dim
    }

    /// `batch` states, `[batch, state_dim]` row-major.
    pub fn states(&self, batch: usize) -> Vec<f32> {
        let len = batch * self.dynamics.config().state_dim;
        buffer(3 + batch as u32, len)
            .into_iter()
            .map(|v| v * GAMMA_STATE_SCALE)
            .collect()
    }

    /// About the floating-point operations of one query of `G` or `V` against the cached
    /// context: `n_layer (24 d^2 + 4 (p + 1) d)` (`c_attn` `6 d^2`, `c_proj` `2 d^2`, the MLP
    /// `16 d^2`, attention over the `p` pairs and the query itself).
    pub fn flops_per_query(&self) -> f64 {
        let config = self.dynamics.config();
        let (d, p) = (config.d_model as f64, self.pairs() as f64);
        config.n_layer as f64 * (24.0 * d * d + 4.0 * (p + 1.0) * d)
    }
}

/// One parameter of the model under its GPT-2 name (`h.0.attn.c_attn.weight`, ...), in the
/// model's layout: a linear layer computes `x W + b` with `W` of shape `[d_in, d_out]`;
/// LayerNorms have `gamma` and `beta`.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedParameter {
    /// GPT-2 name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub values: Vec<f32>,
}

/// Every parameter of `model`, named as in GPT-2, in the order of the model's layers.
pub fn named_parameters(model: &InContextTransformer) -> Vec<NamedParameter> {
    let mut out = Vec::new();
    push_linear(&mut out, "embedding.wte", &model.embedding.wte);
    push_tensor(&mut out, "embedding.wpe", model.embedding.wpe.val());
    for (layer, block) in model.h.iter().enumerate() {
        let name = |part: &str| format!("h.{layer}.{part}");
        push_layer_norm(&mut out, &name("ln_1"), &block.ln_1);
        push_linear(&mut out, &name("attn.c_attn"), &block.attn.c_attn);
        push_linear(&mut out, &name("attn.c_proj"), &block.attn.c_proj);
        push_layer_norm(&mut out, &name("ln_2"), &block.ln_2);
        push_linear(&mut out, &name("mlp.c_fc"), &block.mlp.c_fc);
        push_linear(&mut out, &name("mlp.c_proj"), &block.mlp.c_proj);
    }
    push_layer_norm(&mut out, "ln_f", &model.ln_f);
    push_linear(&mut out, "head", &model.head);
    out
}

fn push_tensor<const D: usize>(out: &mut Vec<NamedParameter>, name: &str, tensor: Tensor<D>) {
    out.push(NamedParameter {
        name: name.to_owned(),
        shape: tensor.dims().to_vec(),
        values: tensor_to_vec(tensor),
    });
}

fn push_linear(out: &mut Vec<NamedParameter>, name: &str, linear: &burn::nn::Linear) {
    push_tensor(out, &format!("{name}.weight"), linear.weight.val());
    if let Some(bias) = &linear.bias {
        push_tensor(out, &format!("{name}.bias"), bias.val());
    }
}

fn push_layer_norm(out: &mut Vec<NamedParameter>, name: &str, norm: &burn::nn::LayerNorm) {
    push_tensor(out, &format!("{name}.gamma"), norm.gamma.val());
    if let Some(beta) = &norm.beta {
        push_tensor(out, &format!("{name}.beta"), beta.val());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffer_is_in_range_and_fixed() {
        let values = buffer(1, 1000);
        assert!(values.iter().all(|v| (-1.0..1.0).contains(v)));
        // The first values pin the formula that benches/pytorch/train_step.py reproduces.
        let expected = |words: &[u32]| {
            words
                .iter()
                .map(|&w| w as f32 / (1u32 << 23) as f32 - 1.0)
                .collect::<Vec<_>>()
        };
        assert_eq!(buffer(1, 3), expected(&[158, 10369047, 3960721]));
        assert_eq!(buffer(2, 2), expected(&[316, 10369206]));
    }

    #[test]
    fn named_parameters_cover_every_weight_with_gpt2_names() {
        let size = StepSize {
            key: "tiny",
            name: "tiny",
            d_model: 8,
            n_layer: 2,
            n_head: 2,
            context: 4,
        };
        let model = size
            .config()
            .init_seeded(WEIGHT_SEED, &BackendKind::Flex.device());
        let params = named_parameters(&model);
        let count: usize = params.iter().map(|p| p.values.len()).sum();
        assert_eq!(count, model.num_params());
        let find = |name: &str| params.iter().find(|p| p.name == name).expect(name);
        assert_eq!(find("embedding.wte.weight").shape, [3 * STATE_DIM, 8]);
        assert_eq!(find("embedding.wpe").shape, [5, 8]);
        assert_eq!(find("h.1.attn.c_attn.weight").shape, [8, 24]);
        assert_eq!(find("h.1.mlp.c_proj.weight").shape, [32, 8]);
        assert_eq!(find("ln_f.gamma").values, [1.0; 8]);
        assert_eq!(find("head.bias").shape, [STATE_DIM]);
    }

    #[test]
    fn backend_lists_parse_in_order_once() {
        assert_eq!(
            parse_backends(" flex, ndarray,flex "),
            Ok(vec![BackendKind::Flex, BackendKind::Ndarray])
        );
        let empty = parse_backends(" , ").unwrap_err();
        assert!(
            empty.contains("names no backend") && empty.contains("flex"),
            "{empty}"
        );
        let unknown = parse_backends("flex,metal").unwrap_err();
        assert!(unknown.contains("unknown backend `metal`"), "{unknown}");
    }

    #[test]
    fn gamma_bench_certifies_its_states() {
        let size = StepSize {
            key: "tiny",
            name: "tiny",
            d_model: 8,
            n_layer: 1,
            n_head: 2,
            context: 6,
        };
        let bench = GammaBench::new(size, BackendKind::Flex);
        assert_eq!(bench.pairs(), 6);
        // 1 layer at d = 8 over 6 pairs: 24 * 64 + 4 * 7 * 8.
        assert_eq!(bench.flops_per_query(), 1760.0);
        let model = bench.certified().unwrap();
        let context = bench.encode(&model).unwrap();
        let states = bench.states(5);
        assert_eq!(states.len(), 5 * STATE_DIM);
        assert!(states.iter().all(|v| v.abs() <= GAMMA_STATE_SCALE));
        let batch = model.gamma(&context, &states).unwrap();
        assert_eq!(batch.gamma.len(), 5);
        // The certified decrease at every state, attenuated or not.
        for i in 0..5 {
            let scaled: Vec<f32> = batch.prediction[i * STATE_DIM..(i + 1) * STATE_DIM]
                .iter()
                .map(|&p| batch.gamma[i] as f32 * p)
                .collect();
            let at_next = model.lyapunov_values(&context, &scaled).unwrap()[0];
            let at_state = model
                .lyapunov_values(&context, &states[i * STATE_DIM..(i + 1) * STATE_DIM])
                .unwrap()[0];
            // The step's guarantee, and below it the search's target.
            let guarantee = (GAMMA_BETA * at_state as f64).max(model.band());
            assert!(
                (at_next as f64) < model.target(at_state) && (at_next as f64) <= guarantee,
                "state {i}: V {at_state} -> {at_next}"
            );
        }
    }

    #[test]
    fn shards_give_the_one_graph_loss() {
        let size = STEP_SIZES[0];
        let one = TrainStepBench::new(size, BackendKind::Flex, 1).step();
        let four = TrainStepBench::new(size, BackendKind::Flex, 4).step();
        assert!(one.is_finite() && one > 0.0);
        assert!((one - four).abs() <= 1e-6 * one, "{one} vs {four}");
    }
}
