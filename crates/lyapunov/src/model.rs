//! [`LyapunovModel`]: `V(x | C)`, the warped in-context transformer.
//!
//! # Shapes
//!
//! - context x, context y: `[batch, pairs, state_dim]`
//! - states: `[batch, queries, state_dim]`
//! - values: `[batch, queries]`
//! - `L(C)`: `[batch, prefixes or queries, rank, state_dim]`

use std::path::Path;

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::activation::relu;
use burn::tensor::{Device, FloatDType, Int, Tensor, TensorData};
use lilad_icl_transformer::{
    CONFIG_FILE, ContextCache, InContextTransformer, ModelError, SavedModel,
};

use crate::config::LyapunovConfig;
use crate::warp::{Warp, quadratic};

/// The Lyapunov model.
#[derive(Module, Debug)]
pub struct LyapunovModel {
    /// The transformer computing `Vraw(x | C)`.
    pub net: InContextTransformer,
    #[module(skip)]
    config: LyapunovConfig,
}

/// A batch of contexts encoded for `V`: the transformer's cache, the
/// squashed origin value `c tanh(Vraw(0 | C_p))` of every prefix `p`, and
/// `L(C_p)` when `V` has a quadratic part.
#[derive(Debug, Clone)]
pub struct LyapunovContext {
    cache: ContextCache,
    /// `[batch, prefixes]`, column `p` for prefix `p`.
    origin: Tensor<2>,
    /// `[batch, prefixes, rank, state_dim]`, `L(C_p)` for prefix `p`.
    quadratic: Option<Tensor<4>>,
}

impl LyapunovContext {
    /// The transformer's context cache.
    pub fn cache(&self) -> &ContextCache {
        &self.cache
    }

    /// Number of context pairs encoded.
    pub fn pairs(&self) -> usize {
        self.cache.pairs()
    }

    /// Number of prefixes `V` can be evaluated under (`0..prefixes()`).
    pub fn prefixes(&self) -> usize {
        self.origin.dims()[1]
    }
}

/// `V` at the states, at the predicted next states and at the origin, for
/// every prefix `j` of a batch of prompts.
#[derive(Debug, Clone)]
pub struct LyapunovValues {
    /// `V(x_j | C_j)`, `[batch, pairs]`.
    pub at_state: Tensor<2>,
    /// `V(G(x_j) | C_j)`, `[batch, pairs]`.
    pub at_next: Tensor<2>,
    /// `V(0 | C_j)`, `[batch, pairs]`: exactly zero, returned so callers can
    /// check it.
    pub at_origin: Tensor<2>,
    /// `V(y_j | C_j)` at the true next states `y_j` of the prompt, `[batch, pairs]`, when
    /// asked for ([`LyapunovModel::training_values_with_truth`]).
    pub at_truth: Option<Tensor<2>>,
    /// The network part `sigma(c tanh(Vraw(x_j)) - c tanh(Vraw(0)))` of `V(x_j | C_j)`,
    /// `[batch, pairs]`; zero where the smoothed ReLU is flat (and passes no gradient).
    pub network_at_state: Tensor<2>,
    /// The quadratic part `|L(C_j) x_j|^2` of `V(x_j | C_j)`, `[batch, pairs]` (zeros without
    /// one).
    pub quadratic_at_state: Tensor<2>,
}

impl LyapunovValues {
    /// The violation of the decrease condition, `max(V(G(x)) - beta V(x), 0)`,
    /// `[batch, pairs]`.
    pub fn decrease_violation(&self, beta: f64) -> Tensor<2> {
        relu(self.at_next.clone() - self.at_state.clone() * beta)
    }
}

/// `V` from the transformer's outputs, split into its parts.
struct Parts {
    network: Tensor<2>,
    quadratic: Option<Tensor<2>>,
    floor: Tensor<2>,
}

impl Parts {
    fn total(&self) -> Tensor<2> {
        let value = self.network.clone() + self.floor.clone();
        match &self.quadratic {
            Some(quadratic) => value + quadratic.clone(),
            None => value,
        }
    }
}

impl LyapunovModel {
    pub(crate) fn new(config: LyapunovConfig, net: InContextTransformer) -> Self {
        Self { net, config }
    }

    /// A copy of the model on `device` with every parameter cast to `f64`: `V` from the same
    /// weights in double precision (the certificate's re-check). Its contexts and states are
    /// `f64` tensors too; every operation then runs in `f64`, the fused ones through their
    /// composed form (their kernels are `f32` only).
    pub fn to_f64(&self, device: &Device) -> Self {
        struct ToF64<'a>(&'a Device);
        impl ModuleMapper for ToF64<'_> {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                param.map(|t| t.to_device(self.0).cast(FloatDType::F64))
            }
        }
        self.clone().map(&mut ToF64(device))
    }

    /// The configuration the model was built from.
    pub fn config(&self) -> &LyapunovConfig {
        &self.config
    }

    /// The warping constants.
    pub fn warp(&self) -> Warp {
        self.config.warp()
    }

    /// How many of the head's `1 + r n` outputs `V` reads at a state other than the origin:
    /// all where each state has its own `L` (`quadratic_per_state`), else `Vraw` alone (`L`
    /// is the origin query's), so the head's other columns are not computed there.
    fn outputs_at_states(&self) -> usize {
        if self.config.quadratic_per_state {
            self.net.config().output_dim
        } else {
            1
        }
    }

    /// The head's outputs `V` reads at `states` from their features.
    ///
    /// # Shapes
    ///
    /// - features: `[batch, queries, d_model]`
    /// - states: `[batch, queries, state_dim]`
    /// - output: `[batch, queries, outputs_at_states]`
    fn raw_at_states(&self, features: Tensor<3>, states: Tensor<3>) -> Tensor<3> {
        self.net
            .head_outputs(features, states, self.outputs_at_states())
    }

    /// The squashed `c tanh(Vraw)` of raw outputs `[batch, queries, 1 + r n]` (or their first
    /// column alone), `[batch, queries]`.
    fn squashed(&self, raw: Tensor<3>) -> Tensor<2> {
        self.warp().squash(raw.narrow(2, 0, 1).squeeze_dim(2))
    }

    /// `L` of raw outputs `[batch, queries, 1 + r n]` at origin queries,
    /// `[batch, queries, r, n]`; `None` without a quadratic part.
    fn matrices(&self, raw: Tensor<3>) -> Option<Tensor<4>> {
        let rank = self.config.quadratic_rank;
        let n = self.net.config().state_dim;
        (rank > 0).then(|| {
            let [batch, queries, _] = raw.dims();
            raw.narrow(2, 1, rank * n)
                .reshape([batch, queries, rank, n])
        })
    }

    /// The matrices of the quadratic part for queries whose raw outputs are `raw`: read from
    /// `raw` itself with `quadratic_per_state`, else the context's `at_origin`.
    fn matrices_for(&self, raw: &Tensor<3>, at_origin: Option<Tensor<4>>) -> Option<Tensor<4>> {
        if self.config.quadratic_per_state {
            self.matrices(raw.clone())
        } else {
            at_origin
        }
    }

    /// `V`'s parts at `states`: the network part from their squashed raw outputs and the
    /// origin's, the quadratic part from `L`, and the floor.
    fn parts(
        &self,
        squashed: Tensor<2>,
        origin: Tensor<2>,
        matrices: Option<Tensor<4>>,
        states: Tensor<3>,
    ) -> Parts {
        let warp = self.warp();
        Parts {
            network: warp.network(squashed, origin, states.clone()),
            quadratic: matrices.map(|l| quadratic(l, states.clone())),
            floor: warp.floor(states),
        }
    }

    /// Encodes a batch of contexts once and computes `Vraw(0 | C_p)` (and `L(C_p)`) for every
    /// prefix `p` they allow, in one pass of origin queries.
    ///
    /// # Shapes
    ///
    /// - context_x, context_y: `[batch, pairs, state_dim]`
    pub fn encode_context(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
    ) -> Result<LyapunovContext, ModelError> {
        let cache = self.net.encode_context(context_x, context_y)?;
        let prefixes = cache.pairs().min(self.net.config().max_context) + 1;
        let prefix_list: Vec<usize> = (0..prefixes).collect();
        // In the cache's precision (f64 for a model cast by `to_f64`).
        let origins = Tensor::zeros(
            [cache.batch(), prefixes, self.net.config().state_dim],
            (&cache.device(), cache.dtype()),
        );
        let raw = self.net.query_prefixes(&cache, origins, &prefix_list)?; // [b, prefixes, 1 + rn]
        Ok(LyapunovContext {
            cache,
            origin: self.squashed(raw.clone()), // [b, prefixes]
            quadratic: self.matrices(raw),      // [b, prefixes, r, n]
        })
    }

    /// `V(states | first prefix pairs)`, every state against the same prefix.
    ///
    /// # Shapes
    ///
    /// - states: `[batch, queries, state_dim]`, `batch == context batch`
    /// - output: `[batch, queries]`
    pub fn values(
        &self,
        context: &LyapunovContext,
        states: Tensor<3>,
        prefix: usize,
    ) -> Result<Tensor<2>, ModelError> {
        let [batch, queries, n] = states.dims();
        let features = self
            .net
            .query_features(&context.cache, states.clone(), prefix)?; // [b, q, d]
        let raw = self.raw_at_states(features, states.clone()); // [b, q, 1 or 1 + rn]
        let origin = context.origin.clone().narrow(1, prefix, 1); // [b, 1]
        let at_origin = context.quadratic.clone().map(|l| {
            let rank = l.dims()[2];
            l.narrow(1, prefix, 1).expand([batch, queries, rank, n]) // [b, q, r, n]
        });
        let matrices = self.matrices_for(&raw, at_origin);
        Ok(self
            .parts(self.squashed(raw), origin, matrices, states)
            .total())
    }

    /// `V(states[q] | first prefixes[q] pairs)`, a prefix per state.
    ///
    /// # Shapes
    ///
    /// - states: `[batch, queries, state_dim]`, `prefixes.len() == queries`
    /// - output: `[batch, queries]`
    pub fn values_prefixes(
        &self,
        context: &LyapunovContext,
        states: Tensor<3>,
        prefixes: &[usize],
    ) -> Result<Tensor<2>, ModelError> {
        let features =
            self.net
                .query_prefixes_features(&context.cache, states.clone(), prefixes)?; // [b, q, d]
        let raw = self.raw_at_states(features, states.clone()); // [b, q, 1 or 1 + rn]
        let index = prefix_index(prefixes, &states.device());
        let origin = context.origin.clone().select(1, index.clone()); // [b, q]
        let at_origin = context.quadratic.clone().map(|l| l.select(1, index)); // [b, q, r, n]
        let matrices = self.matrices_for(&raw, at_origin);
        Ok(self
            .parts(self.squashed(raw), origin, matrices, states)
            .total())
    }

    /// `V(x_j | C_j)` for every prefix `j` of a batch of prompts.
    ///
    /// # Shapes
    ///
    /// - context_x, context_y: `[batch, pairs, state_dim]`
    /// - output: `[batch, pairs]`
    pub fn forward(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
    ) -> Result<Tensor<2>, ModelError> {
        let pairs = context_x.dims()[1];
        // The prompt's own tokens give Vraw(x_j | C_j); the origin is one
        // query per prefix against the same encoding.
        let (features, cache) = self.net.features_with_cache(context_x.clone(), context_y)?; // [b, p, d]
        let raw_state = self.raw_at_states(features, context_x.clone()); // [b, p, 1 or 1 + rn]
        let prefixes: Vec<usize> = (0..pairs).collect();
        let raw_origin = self
            .net
            .query_prefixes(&cache, context_x.zeros_like(), &prefixes)?; // [b, p, 1 + rn]
        let matrices = self.matrices_for(&raw_state, self.matrices(raw_origin.clone()));
        Ok(self
            .parts(
                self.squashed(raw_state),
                self.squashed(raw_origin),
                matrices,
                context_x,
            )
            .total())
    }

    /// The three values the LILAD losses need, from one encoded context:
    /// `V(x_j | C_j)`, `V(next_j | C_j)` and `V(0 | C_j)` for every prefix `j`.
    ///
    /// `next` is typically `G(x_j | C_j)` from the dynamics model's forward
    /// pass; the result stays differentiable through it (pass
    /// `next.detach()` to train `V` alone).
    ///
    /// # Shapes
    ///
    /// - context_x, context_y, next: `[batch, pairs, state_dim]`
    /// - outputs: `[batch, pairs]` each
    pub fn training_values(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
        next: Tensor<3>,
    ) -> Result<LyapunovValues, ModelError> {
        self.training_values_inner(context_x, context_y, next, false)
    }

    /// [`training_values`](Self::training_values) and `V(y_j | C_j)` at the prompt's true next
    /// states `y_j` (`at_truth`), in the same pass. The true transitions satisfy the decrease
    /// wherever `beta` fits the system, so they give `V` a target that does not move with `G`.
    ///
    /// # Shapes
    ///
    /// - context_x, context_y, next: `[batch, pairs, state_dim]`
    /// - outputs: `[batch, pairs]` each
    pub fn training_values_with_truth(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
        next: Tensor<3>,
    ) -> Result<LyapunovValues, ModelError> {
        self.training_values_inner(context_x, context_y, next, true)
    }

    fn training_values_inner(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
        next: Tensor<3>,
        with_truth: bool,
    ) -> Result<LyapunovValues, ModelError> {
        if next.dims() != context_x.dims() {
            return Err(ModelError::Shape {
                what: "next states",
                got: next.dims().to_vec(),
                expected: format!("{:?}, the shape of context x", context_x.dims()),
            });
        }
        let [batch, pairs, _] = context_x.dims();
        // The prompt's own tokens give Vraw(x_j | C_j).
        let (features, cache) = self
            .net
            .features_with_cache(context_x.clone(), context_y.clone())?; // [b, p, d]
        let raw_state = self.raw_at_states(features, context_x.clone()); // [b, p, 1 or 1 + rn]
        // The next states (the true ones too, when asked) and the origin as queries at every
        // prefix. V(y_j | C_j) conditions on pairs 0..j, which do not hold y_j.
        let origins = next.zeros_like();
        let mut queries = vec![next.clone()];
        if with_truth {
            queries.push(context_y.clone());
        }
        queries.push(origins.clone());
        let groups = queries.len();
        // Where V is frozen (G's phase: its parameters untracked, so its encoding of the prompt
        // is a constant), only the queries at G's predictions carry a gradient: they run alone,
        // and the other groups in a pass autodiff does not record, which keeps the backward
        // pass off them. Where V trains every group is tracked, and one pass over all of them
        // is fewer operations. Each query attends to the cache and to itself alone, so the
        // grouping changes no value.
        let features = if raw_state.is_tracked() {
            self.group_features(&cache, queries.clone(), pairs)?
        } else {
            let constants = queries[1..].to_vec();
            let mut features = self.group_features(&cache, vec![queries[0].clone()], pairs)?;
            features.extend(self.group_features(&cache, constants, pairs)?);
            features
        }; // [b, p, d] each
        // The origin's raw outputs hold L; the other groups need only theirs that V reads.
        let group = |g: usize| -> Tensor<3> {
            let (features, states) = (features[g].clone(), queries[g].clone());
            if g == groups - 1 {
                let outputs = self.net.config().output_dim;
                self.net.head_outputs(features, states, outputs) // [b, p, 1 + rn]
            } else {
                self.raw_at_states(features, states) // [b, p, 1 or 1 + rn]
            }
        };
        let raw_origin = group(groups - 1);
        let origin = self.squashed(raw_origin.clone()); // [b, p]
        let matrices = self.matrices(raw_origin.clone()); // [b, p, r, n]
        let value_at = |raw: Tensor<3>, states: Tensor<3>| {
            let matrices = self.matrices_for(&raw, matrices.clone());
            self.parts(self.squashed(raw), origin.clone(), matrices, states)
        };

        let state = value_at(raw_state, context_x);
        let at_next = value_at(group(0), next).total();
        let at_truth = with_truth.then(|| value_at(group(1), context_y).total());
        let at_origin = value_at(raw_origin, origins).total();
        debug_assert_eq!(at_next.dims(), [batch, pairs]);
        Ok(LyapunovValues {
            at_state: state.total(),
            at_next,
            at_origin,
            at_truth,
            quadratic_at_state: state
                .quadratic
                .clone()
                .unwrap_or_else(|| state.network.zeros_like()),
            network_at_state: state.network,
        })
    }

    /// The transformer's features at each group of `[batch, pairs, state_dim]` states, state
    /// `j` of every group conditioned on the first `j` pairs, in one pass of queries.
    ///
    /// # Shapes
    ///
    /// - groups: each `[batch, pairs, state_dim]`
    /// - output: one `[batch, pairs, d_model]` per group
    fn group_features(
        &self,
        cache: &ContextCache,
        groups: Vec<Tensor<3>>,
        pairs: usize,
    ) -> Result<Vec<Tensor<3>>, ModelError> {
        let count = groups.len();
        let prefixes: Vec<usize> = (0..count).flat_map(|_| 0..pairs).collect();
        let features =
            self.net
                .query_prefixes_features(cache, Tensor::cat(groups, 1), &prefixes)?; // [b, count p, d]
        Ok((0..count)
            .map(|g| features.clone().narrow(1, g * pairs, pairs))
            .collect())
    }

    /// Saves the model into `dir` as `config.json` (the [`LyapunovConfig`])
    /// and `model.bpk`.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<(), ModelError> {
        let dir = dir.as_ref();
        self.net.save(dir)?;
        // Overwrite the transformer's config with the full Lyapunov config.
        let path = dir.join(CONFIG_FILE);
        let json = serde_json::to_string_pretty(&self.config).expect("a config always serialises");
        std::fs::write(&path, json).map_err(|source| ModelError::Io {
            action: "writing",
            path,
            source,
        })
    }

    /// Loads a model saved by [`save`](Self::save) onto `device`, reading each file once.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self, ModelError> {
        Self::from_saved(SavedModel::read(dir.as_ref())?, device)
    }

    /// Builds the model whose files `saved` holds onto `device`: the configuration (the full
    /// Lyapunov one), the weights' record, the transformer's sizes checked against the weights'
    /// length before anything is built ([`InContextTransformerConfig::check_fits_weights`]),
    /// then the model.
    ///
    /// [`InContextTransformerConfig::check_fits_weights`]:
    /// lilad_icl_transformer::InContextTransformerConfig::check_fits_weights
    pub fn from_saved(saved: SavedModel, device: &Device) -> Result<Self, ModelError> {
        let (config_path, weights_path) = (saved.config_path(), saved.weights_path());
        let config: LyapunovConfig =
            serde_json::from_slice(&saved.config).map_err(|err| ModelError::ConfigFile {
                path: config_path.clone(),
                message: err.to_string(),
            })?;
        config
            .validate()
            .map_err(|err| err.in_config_file(&config_path))?;
        let weights_len = saved.weights.len() as u64;
        let record = saved.record(&config.transformer)?;
        config.transformer.check_fits_weights(
            &config_path,
            "transformer.",
            &weights_path,
            weights_len,
        )?;
        let model = config.try_init(device)?;
        let net = model.net.apply_record(record, &weights_path)?;
        Ok(Self::new(config, net))
    }
}

fn prefix_index(prefixes: &[usize], device: &Device) -> Tensor<1, Int> {
    Tensor::from_data(
        TensorData::new(
            prefixes.iter().map(|&p| p as i64).collect::<Vec<_>>(),
            [prefixes.len()],
        ),
        device,
    )
}
