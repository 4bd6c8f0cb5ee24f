//! [`LyapunovModel`]: `V(x | C)`, the warped in-context transformer.
//!
//! # Shapes
//!
//! - context x, context y: `[batch, pairs, state_dim]`
//! - states: `[batch, queries, state_dim]`
//! - values: `[batch, queries]`

use std::path::Path;

use burn::module::Module;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};
use lilad_icl_transformer::{
    CONFIG_FILE, ContextCache, InContextTransformer, ModelError, WEIGHTS_FILE,
};

use crate::config::LyapunovConfig;
use crate::warp::Warp;

/// The Lyapunov model.
#[derive(Module, Debug)]
pub struct LyapunovModel {
    /// The transformer computing `Vraw(x | C)`.
    pub net: InContextTransformer,
    #[module(skip)]
    config: LyapunovConfig,
}

/// A batch of contexts encoded for `V`: the transformer's cache and the
/// squashed origin value `c tanh(Vraw(0 | C_p))` of every prefix `p`.
#[derive(Debug, Clone)]
pub struct LyapunovContext {
    cache: ContextCache,
    /// `[batch, prefixes]`, column `p` for prefix `p`.
    origin: Tensor<2>,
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
}

impl LyapunovValues {
    /// The violation of the decrease condition, `max(V(G(x)) - beta V(x), 0)`,
    /// `[batch, pairs]`.
    pub fn decrease_violation(&self, beta: f64) -> Tensor<2> {
        relu(self.at_next.clone() - self.at_state.clone() * beta)
    }
}

impl LyapunovModel {
    pub(crate) fn new(config: LyapunovConfig, net: InContextTransformer) -> Self {
        Self { net, config }
    }

    /// The configuration the model was built from.
    pub fn config(&self) -> &LyapunovConfig {
        &self.config
    }

    /// The warping constants.
    pub fn warp(&self) -> Warp {
        self.config.warp()
    }

    /// Encodes a batch of contexts once and computes `Vraw(0 | C_p)` for every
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
        let origins = Tensor::zeros(
            [cache.batch(), prefixes, self.net.config().state_dim],
            &cache.device(),
        );
        let raw = self.net.query_prefixes(&cache, origins, &prefix_list)?; // [b, prefixes, 1]
        let origin = self.warp().squash(raw.squeeze_dim(2)); // [b, prefixes]
        Ok(LyapunovContext { cache, origin })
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
        let raw = self.net.query(&context.cache, states.clone(), prefix)?; // [b, q, 1]
        let origin = context.origin.clone().narrow(1, prefix, 1); // [b, 1]
        Ok(self
            .warp()
            .apply(self.warp().squash(raw.squeeze_dim(2)), origin, states))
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
        let raw = self
            .net
            .query_prefixes(&context.cache, states.clone(), prefixes)?; // [b, q, 1]
        let index = prefix_index(prefixes, &states.device());
        let origin = context.origin.clone().select(1, index); // [b, q]
        Ok(self
            .warp()
            .apply(self.warp().squash(raw.squeeze_dim(2)), origin, states))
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
        let (raw_state, cache) = self.net.forward_with_cache(context_x.clone(), context_y)?; // [b, p, 1]
        let prefixes: Vec<usize> = (0..pairs).collect();
        let raw_origin = self
            .net
            .query_prefixes(&cache, context_x.zeros_like(), &prefixes)?; // [b, p, 1]
        let warp = self.warp();
        Ok(warp.apply(
            warp.squash(raw_state.squeeze_dim(2)),
            warp.squash(raw_origin.squeeze_dim(2)),
            context_x,
        ))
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
        if next.dims() != context_x.dims() {
            return Err(ModelError::Shape {
                what: "next states",
                got: next.dims().to_vec(),
                expected: format!("{:?}, the shape of context x", context_x.dims()),
            });
        }
        let [batch, pairs, _] = context_x.dims();
        // The prompt's own tokens give Vraw(x_j | C_j).
        let (raw_state, cache) = self.net.forward_with_cache(context_x.clone(), context_y)?; // [b, p, 1]
        // The next states and the origin as queries at every prefix, one pass.
        let origins = next.zeros_like();
        let queries = Tensor::cat(vec![next.clone(), origins.clone()], 1); // [b, 2p, n]
        let prefixes: Vec<usize> = (0..pairs).chain(0..pairs).collect();
        let raw_queries = self.net.query_prefixes(&cache, queries, &prefixes)?; // [b, 2p, 1]
        let squashed = self.warp().squash(raw_queries.squeeze_dim(2)); // [b, 2p]
        let squashed_next = squashed.clone().narrow(1, 0, pairs);
        let origin = squashed.narrow(1, pairs, pairs); // [b, p]

        let warp = self.warp();
        let at_state = warp.apply(
            warp.squash(raw_state.squeeze_dim(2)),
            origin.clone(),
            context_x,
        );
        let at_next = warp.apply(squashed_next, origin.clone(), next);
        let at_origin = warp.apply(origin.clone(), origin, origins);
        debug_assert_eq!(at_state.dims(), [batch, pairs]);
        Ok(LyapunovValues {
            at_state,
            at_next,
            at_origin,
        })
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

    /// Loads a model saved by [`save`](Self::save) onto `device`.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self, ModelError> {
        let dir = dir.as_ref();
        let path = dir.join(CONFIG_FILE);
        let json = std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
            action: "reading",
            path: path.clone(),
            source,
        })?;
        let config: LyapunovConfig =
            serde_json::from_str(&json).map_err(|err| ModelError::ConfigFile {
                path,
                message: err.to_string(),
            })?;
        let model = config.try_init(device)?;
        let net = model.net.load_weights(&dir.join(WEIGHTS_FILE))?;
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
