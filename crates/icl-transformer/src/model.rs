//! [`InContextTransformer`]: the in-context GPT-2, `G(x | C)`.
//!
//! One token per context prefix (see [`crate::embedding`]), pre-LayerNorm
//! GPT-2 blocks, a final LayerNorm `ln_f` and a linear output layer `head`:
//!
//! ```text
//! h_0 = embed(prompt)
//! h_l = block_l(h_{l-1})                 l = 1..n_layer
//! out = head(ln_f(h_L))                  or, with fixed_origin,
//! out = M x,  M = head(ln_f(h_L)) as an [output_dim, state_dim] matrix per token
//! ```
//!
//! With `fixed_origin` the output is zero at `x = 0` exactly, for every context: the method's
//! equilibrium is the origin of every task, and any smooth `f` with `f(0) = 0` is
//! `f(x) = M(x) x` with `M(x) = int_0^1 Df(t x) dt`, so nothing is lost.
//!
//! Output `j` of a prompt of `P` pairs is conditioned on pairs `0..j` and
//! the query `x_j`, for every `j` in one pass.
//!
//! # Shapes
//!
//! - context x, context y: `[batch, pairs, state_dim]`
//! - queries: `[batch, queries, state_dim]`
//! - output: `[batch, pairs or queries, output_dim]`

use burn::module::Module;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::block::Block;
use crate::cache::ContextCache;
use crate::config::InContextTransformerConfig;
use crate::embedding::TokenEmbedding;
use crate::error::ModelError;
use crate::init;
use lilad_tensor::ParamInit;

/// The in-context transformer.
#[derive(Module, Debug)]
pub struct InContextTransformer {
    /// Input layer and position table.
    pub embedding: TokenEmbedding,
    /// The transformer blocks.
    pub h: Vec<Block>,
    /// Final LayerNorm.
    pub ln_f: LayerNorm,
    /// Output layer, `d_model -> output_dim`.
    pub head: Linear,
    #[module(skip)]
    config: InContextTransformerConfig,
}

impl InContextTransformer {
    /// Builds the model; the configuration is assumed valid (see
    /// [`InContextTransformerConfig::try_init`]).
    pub(crate) fn new(
        config: InContextTransformerConfig,
        params: &ParamInit,
        device: &Device,
    ) -> Self {
        Self {
            embedding: TokenEmbedding::new(
                config.state_dim,
                config.d_model,
                config.max_context,
                params,
                device,
            ),
            h: (0..config.n_layer)
                .map(|layer| Block::new(&config, params, &format!("h.{layer}"), device))
                .collect(),
            ln_f: init::layer_norm(config.d_model, config.layer_norm_eps, device),
            head: init::linear(
                params,
                "head",
                [config.d_model, config.head_width()],
                init::INIT_STD,
                device,
            ),
            config,
        }
    }

    /// The configuration the model was built from.
    pub fn config(&self) -> &InContextTransformerConfig {
        &self.config
    }

    /// The device the weights live on.
    pub fn device(&self) -> Device {
        self.head.weight.val().device()
    }

    /// The predictions for every prefix of a batch of prompts.
    ///
    /// Output `j` is `G(x_j | pairs 0..j)`: conditioned on the first `j`
    /// pairs and the query `x_j` (output 0 sees an empty context).
    ///
    /// # Shapes
    ///
    /// - context_x, context_y: `[batch, pairs, state_dim]`, `1 <= pairs <= max_context + 1`
    /// - output: `[batch, pairs, output_dim]`
    pub fn forward(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
    ) -> Result<Tensor<3>, ModelError> {
        Ok(self.forward_with_cache(context_x, context_y)?.0)
    }

    /// [`forward`](Self::forward), also returning the context cache of the
    /// prompts, so further queries can be evaluated against any of their
    /// prefixes without encoding them again.
    ///
    /// # Shapes
    ///
    /// - context_x, context_y: `[batch, pairs, state_dim]`
    /// - output: `[batch, pairs, output_dim]`
    pub fn forward_with_cache(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
    ) -> Result<(Tensor<3>, ContextCache), ModelError> {
        let (hidden, cache) = self.encode(context_x.clone(), context_y)?;
        Ok((self.read_out(hidden, context_x), cache))
    }

    /// Encodes a batch of contexts once, for [`query`](Self::query) and
    /// [`query_prefixes`](Self::query_prefixes).
    ///
    /// # Shapes
    ///
    /// - context_x, context_y: `[batch, pairs, state_dim]`, `1 <= pairs <= max_context + 1`
    pub fn encode_context(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
    ) -> Result<ContextCache, ModelError> {
        Ok(self.encode(context_x, context_y)?.1)
    }

    /// `G(query | first prefix pairs of the context)` for a batch of queries,
    /// every query against the same prefix of its batch element's context.
    ///
    /// Queries attend to the cached context and to themselves, not to each
    /// other: the result for one query does not depend on the others, and
    /// equals the full forward pass for a query that is part of the prompt.
    ///
    /// # Shapes
    ///
    /// - queries: `[batch, queries, state_dim]`, `batch == cache.batch()`
    /// - output: `[batch, queries, output_dim]`
    pub fn query(
        &self,
        cache: &ContextCache,
        queries: Tensor<3>,
        prefix: usize,
    ) -> Result<Tensor<3>, ModelError> {
        let hidden = self.query_hidden(cache, queries.clone(), Prefixes::Uniform(prefix))?;
        Ok(self.read_out(hidden, queries))
    }

    /// Like [`query`](Self::query) with a prefix per query: query `q` is
    /// conditioned on the first `prefixes[q]` pairs of its context.
    ///
    /// # Shapes
    ///
    /// - queries: `[batch, queries, state_dim]`, `prefixes.len() == queries`
    /// - output: `[batch, queries, output_dim]`
    pub fn query_prefixes(
        &self,
        cache: &ContextCache,
        queries: Tensor<3>,
        prefixes: &[usize],
    ) -> Result<Tensor<3>, ModelError> {
        let hidden = self.query_hidden(cache, queries.clone(), Prefixes::PerQuery(prefixes))?;
        Ok(self.read_out(hidden, queries))
    }

    /// `head(ln_f(hidden))`, or with `fixed_origin` the matrix `M = head(ln_f(hidden))` of each
    /// token applied to its query, `M x`.
    ///
    /// # Shapes
    ///
    /// - hidden: `[batch, tokens, d_model]`
    /// - queries: `[batch, tokens, state_dim]`
    /// - output: `[batch, tokens, output_dim]`
    fn read_out(&self, hidden: Tensor<3>, queries: Tensor<3>) -> Tensor<3> {
        let out = self.head.forward(self.ln_f.forward(hidden)); // [b, t, head width]
        if !self.config.fixed_origin {
            return out;
        }
        let [batch, tokens, n] = queries.dims();
        let m = self.config.output_dim;
        let matrices = out.reshape([batch, tokens, m, n]); // [b, t, m, n]
        (matrices * queries.unsqueeze_dim::<4>(2)) // [b, t, m, n]
            .sum_dim(3)
            .reshape([batch, tokens, m])
    }

    /// Runs the context tokens through every block.
    fn encode(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
    ) -> Result<(Tensor<3>, ContextCache), ModelError> {
        let [batch, pairs, _] = self.check_context(&context_x, &context_y)?;
        let device = context_x.device();
        let state_dim = self.config.state_dim;

        let pairs_xy = Tensor::cat(vec![context_x.clone(), context_y], 2); // [b, p, 2n]
        let zero_pair = Tensor::zeros([batch, 1, 2 * state_dim], &device);
        let previous_pairs = Tensor::cat(vec![zero_pair, pairs_xy], 1); // [b, p + 1, 2n]

        let tokens = self.embedding.forward(
            previous_pairs.clone().narrow(1, 0, pairs),
            context_x,
            self.embedding.positions(pairs),
        ); // [b, p, d]

        // One mask for every layer and head: token i attends to tokens 0..=i.
        let causal_mask = additive_mask(pairs, pairs, |i, k| k <= i, &device);
        let mut hidden = tokens;
        let mut layers = Vec::with_capacity(self.h.len());
        for block in &self.h {
            let (next, kv) = block.forward_context(hidden, &causal_mask);
            hidden = next;
            layers.push(kv);
        }
        let cache = ContextCache {
            previous_pairs,
            layers,
            batch,
            pairs,
        };
        Ok((hidden, cache))
    }

    /// Runs query tokens through every block against the cached context.
    fn query_hidden(
        &self,
        cache: &ContextCache,
        queries: Tensor<3>,
        prefixes: Prefixes<'_>,
    ) -> Result<Tensor<3>, ModelError> {
        let [batch, count, state_dim] = queries.dims();
        if batch != cache.batch || state_dim != self.config.state_dim {
            return Err(ModelError::Shape {
                what: "queries",
                got: queries.dims().to_vec(),
                expected: format!(
                    "[{}, queries, {}] (the cache's batch, the model's state_dim)",
                    cache.batch, self.config.state_dim
                ),
            });
        }
        let device = queries.device();
        match prefixes {
            Prefixes::Uniform(prefix) => {
                self.check_prefix(cache, prefix)?;
                let previous_pair = cache.previous_pairs.clone().narrow(1, prefix, 1); // [b, 1, 2n]
                let position = self.embedding.wpe.val().narrow(0, prefix, 1); // [1, d]
                let mut hidden = self.embedding.forward(previous_pair, queries, position);
                for (block, kv) in self.h.iter().zip(&cache.layers) {
                    hidden = block.forward_query(hidden, kv, prefix, None);
                }
                Ok(hidden)
            }
            Prefixes::PerQuery(prefixes) => {
                if prefixes.len() != count {
                    return Err(ModelError::Shape {
                        what: "queries",
                        got: queries.dims().to_vec(),
                        expected: format!("{} queries, one per prefix given", prefixes.len()),
                    });
                }
                for &prefix in prefixes {
                    self.check_prefix(cache, prefix)?;
                }
                // Only the context tokens some query may see.
                let visible = prefixes.iter().copied().max().unwrap_or(0);
                let index = Tensor::<1, Int>::from_data(
                    TensorData::new(
                        prefixes.iter().map(|&p| p as i64).collect::<Vec<_>>(),
                        [count],
                    ),
                    &device,
                );
                let previous_pair = cache.previous_pairs.clone().select(1, index.clone()); // [b, q, 2n]
                let position = self.embedding.positions_at(index); // [q, d]
                let mut hidden = self.embedding.forward(previous_pair, queries, position);
                let mask = additive_mask(count, visible, |q, k| k < prefixes[q], &device);
                for (block, kv) in self.h.iter().zip(&cache.layers) {
                    hidden = block.forward_query(hidden, kv, visible, Some(&mask));
                }
                Ok(hidden)
            }
        }
    }

    fn check_context(&self, x: &Tensor<3>, y: &Tensor<3>) -> Result<[usize; 3], ModelError> {
        let n = self.config.state_dim;
        let dims = x.dims();
        if dims[2] != n || dims[1] == 0 {
            return Err(ModelError::Shape {
                what: "context x",
                got: dims.to_vec(),
                expected: format!("[batch, pairs >= 1, {n}] (state_dim = {n})"),
            });
        }
        if y.dims() != dims {
            return Err(ModelError::Shape {
                what: "context y",
                got: y.dims().to_vec(),
                expected: format!("{dims:?}, the shape of context x"),
            });
        }
        let max = self.config.max_context + 1;
        if dims[1] > max {
            return Err(ModelError::TooManyPairs {
                what: "context",
                pairs: dims[1],
                max,
                max_context: self.config.max_context,
            });
        }
        Ok(dims)
    }

    fn check_prefix(&self, cache: &ContextCache, prefix: usize) -> Result<(), ModelError> {
        if prefix > cache.pairs || prefix > self.config.max_context {
            return Err(ModelError::PrefixOutOfRange {
                prefix,
                cached: cache.pairs,
                max_context: self.config.max_context,
            });
        }
        Ok(())
    }
}

/// Which context prefix each query is conditioned on.
enum Prefixes<'a> {
    /// Every query against the same prefix.
    Uniform(usize),
    /// Query `q` against prefix `prefixes[q]`.
    PerQuery(&'a [usize]),
}

/// An additive attention mask `[1, 1, rows, cols]`: `0` where `visible(row,
/// col)`, `-inf` elsewhere.
fn additive_mask(
    rows: usize,
    cols: usize,
    visible: impl Fn(usize, usize) -> bool,
    device: &Device,
) -> Tensor<4> {
    let values: Vec<f32> = (0..rows)
        .flat_map(|row| (0..cols).map(move |col| (row, col)))
        .map(|(row, col)| {
            if visible(row, col) {
                0.0
            } else {
                f32::NEG_INFINITY
            }
        })
        .collect();
    Tensor::from_data(TensorData::new(values, [1, 1, rows, cols]), device)
}
