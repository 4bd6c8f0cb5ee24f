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
//! filled row by row or column by column ([`MatrixLayout`]).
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
use crate::config::{InContextTransformerConfig, MatrixLayout, applies_m_without_forming_it};
use crate::embedding::TokenEmbedding;
use crate::error::ModelError;
use crate::init;
use crate::norm::layer_norm;
use lilad_tensor::ParamInit;
// burn's `linear`, the products written straight into their outputs on flex.
use lilad_tensor::ops::{linear, linear_layer};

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
        let (features, cache) = self.features_with_cache(context_x.clone(), context_y)?;
        let outputs = self.config.output_dim;
        Ok((self.head_outputs(features, context_x, outputs), cache))
    }

    /// The features `z = ln_f(h_L)` the head reads, for every prefix of a batch of prompts,
    /// and the prompts' context cache: [`forward_with_cache`](Self::forward_with_cache) is
    /// [`head_outputs`](Self::head_outputs) of them. For callers that read only some outputs
    /// of some tokens.
    ///
    /// # Shapes
    ///
    /// - context_x, context_y: `[batch, pairs, state_dim]`
    /// - output: `[batch, pairs, d_model]`
    pub fn features_with_cache(
        &self,
        context_x: Tensor<3>,
        context_y: Tensor<3>,
    ) -> Result<(Tensor<3>, ContextCache), ModelError> {
        let (hidden, cache) = self.encode(context_x, context_y)?;
        Ok((self.final_norm(hidden), cache))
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
        let features = self.query_features(cache, queries.clone(), prefix)?;
        let outputs = self.config.output_dim;
        Ok(self.head_outputs(features, queries, outputs))
    }

    /// The features `z = ln_f(h_L)` of queries against the same prefix: [`query`](Self::query)
    /// is [`head_outputs`](Self::head_outputs) of them.
    ///
    /// # Shapes
    ///
    /// - queries: `[batch, queries, state_dim]`, `batch == cache.batch()`
    /// - output: `[batch, queries, d_model]`
    pub fn query_features(
        &self,
        cache: &ContextCache,
        queries: Tensor<3>,
        prefix: usize,
    ) -> Result<Tensor<3>, ModelError> {
        let hidden = self.query_hidden(cache, queries, Prefixes::Uniform(prefix))?;
        Ok(self.final_norm(hidden))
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
        let features = self.query_prefixes_features(cache, queries.clone(), prefixes)?;
        let outputs = self.config.output_dim;
        Ok(self.head_outputs(features, queries, outputs))
    }

    /// The features `z = ln_f(h_L)` of queries, query `q` conditioned on the first
    /// `prefixes[q]` pairs: [`query_prefixes`](Self::query_prefixes) is
    /// [`head_outputs`](Self::head_outputs) of them.
    ///
    /// # Shapes
    ///
    /// - queries: `[batch, queries, state_dim]`, `prefixes.len() == queries`
    /// - output: `[batch, queries, d_model]`
    pub fn query_prefixes_features(
        &self,
        cache: &ContextCache,
        queries: Tensor<3>,
        prefixes: &[usize],
    ) -> Result<Tensor<3>, ModelError> {
        let hidden = self.query_hidden(cache, queries, Prefixes::PerQuery(prefixes))?;
        Ok(self.final_norm(hidden))
    }

    /// `ln_f(hidden)`.
    fn final_norm(&self, hidden: Tensor<3>) -> Tensor<3> {
        layer_norm(&self.ln_f, hidden, self.config.layer_norm_eps) // [b, t, d]
    }

    /// The first `outputs` outputs of the head at `features` (see
    /// [`features_with_cache`](Self::features_with_cache)): `head(z)`, or with `fixed_origin`
    /// the matrix `M = head(z)` of each token applied to its query, `M x`. Only the first
    /// `outputs` columns of the head (with `fixed_origin`, rows of `M`) are computed: the
    /// values are those of the whole head's first `outputs` outputs.
    ///
    /// # Shapes
    ///
    /// - features: `[batch, tokens, d_model]`
    /// - queries: `[batch, tokens, state_dim]`
    /// - output: `[batch, tokens, outputs]`, `1 <= outputs <= output_dim`
    #[track_caller]
    pub fn head_outputs(
        &self,
        features: Tensor<3>,
        queries: Tensor<3>,
        outputs: usize,
    ) -> Tensor<3> {
        let m = self.config.output_dim;
        assert!(
            (1..=m).contains(&outputs),
            "head_outputs: {outputs} outputs asked of a head of {m}"
        );
        if !self.config.fixed_origin {
            return self.head_columns(features, outputs);
        }
        if applies_m_without_forming_it(m, self.config.d_model) {
            self.matrices_applied_by_outer_product(features, queries, outputs)
        } else {
            self.matrices_formed_and_applied(features, queries, outputs)
        }
    }

    /// The head's first `columns` columns at `features`: the whole layer where that is all of
    /// it, else its weight and bias narrowed to them.
    ///
    /// # Shapes
    ///
    /// - features: `[batch, tokens, d_model]`
    /// - output: `[batch, tokens, columns]`
    ///
    /// A token's outputs do not depend on the other tokens of the batch, bit for bit: a
    /// product of one column takes another path in `gemm` (one whose sums change order with
    /// the number of rows, past 64 of them), so one column is computed as the first of two.
    fn head_columns(&self, features: Tensor<3>, columns: usize) -> Tensor<3> {
        let width = self.config.head_width();
        if columns == 1 {
            let weight = self.head.weight.val(); // [d, width]
            let bias = self.head.bias.as_ref().map(|b| b.val());
            let (weight, bias) = if width >= 2 {
                (weight.narrow(1, 0, 2), bias.map(|b| b.narrow(0, 0, 2)))
            } else {
                (
                    Tensor::cat(vec![weight.clone(), weight], 1),
                    bias.map(|b| Tensor::cat(vec![b.clone(), b], 0)),
                )
            };
            return linear(features, weight, bias).narrow(2, 0, 1);
        }
        if columns == width {
            return linear_layer(&self.head, features);
        }
        let weight = self.head.weight.val().narrow(1, 0, columns); // [d, columns]
        let bias = self
            .head
            .bias
            .as_ref()
            .map(|b| b.val().narrow(0, 0, columns));
        linear(features, weight, bias)
    }

    /// `M x` with the first `m` rows of `M = head(z)` formed as an `[m, state_dim]` matrix per
    /// token.
    ///
    /// # Shapes
    ///
    /// - features (`ln_f`'s output `z`): `[batch, tokens, d_model]`
    /// - queries: `[batch, tokens, state_dim]`
    /// - output: `[batch, tokens, m]`
    fn matrices_formed_and_applied(
        &self,
        features: Tensor<3>,
        queries: Tensor<3>,
        m: usize,
    ) -> Tensor<3> {
        let [batch, tokens, n] = queries.dims();
        match self.config.layout() {
            MatrixLayout::Rows => {
                let matrices = self
                    .head_columns(features, m * n)
                    .reshape([batch, tokens, m, n]); // [b, t, m, n]
                (matrices * queries.unsqueeze_dim::<4>(2)) // [b, t, m, n]
                    .sum_dim(3)
                    .reshape([batch, tokens, m])
            }
            MatrixLayout::Columns => {
                // The first m rows of M are not the head's first outputs here: the whole head.
                let rows_of_m = self.config.output_dim;
                let transposed = linear_layer(&self.head, features)
                    .reshape([batch, tokens, n, rows_of_m])
                    .narrow(3, 0, m); // [b, t, n, m]: M^T
                (transposed * queries.unsqueeze_dim::<4>(3)) // [b, t, n, m]
                    .sum_dim(2)
                    .reshape([batch, tokens, m])
            }
        }
    }

    /// `M x` without forming `M`: with `M[i, j] = sum_k z_k W[k, (i, j)] + b[(i, j)]`,
    ///
    /// ```text
    /// (M x)_i = sum_{k, j} (z_k x_j) W[k, (i, j)] + sum_j b[(i, j)] x_j
    /// ```
    ///
    /// one product of the outer products `z x^T` (`d * n` per token) with `W` as a `[(k, j), i]`
    /// matrix: a copy of the weight in the rows layout, the stored weight itself in the columns
    /// layout ([`MatrixLayout`]), whose `(i, j)` index is `j * output_dim + i`. The same
    /// arithmetic as forming `M`, but the largest intermediate holds
    /// `d * n` values per token instead of `m * n` (a 100-dimensional state: 10 000 entries of
    /// `M` against 3 200 at `d = 32`), and the product has depth `d * n` instead of `d`, which
    /// the matrix-multiply kernels run near their peak where the narrow one is bound by writing
    /// `M` out. Only used where `m > d`: below, forming `M` is the smaller of the two.
    ///
    /// # Shapes
    ///
    /// - features (`ln_f`'s output `z`): `[batch, tokens, d_model]`
    /// - queries: `[batch, tokens, state_dim]`
    /// - output: `[batch, tokens, m]`, the first `m` rows of `M` applied
    fn matrices_applied_by_outer_product(
        &self,
        features: Tensor<3>,
        queries: Tensor<3>,
        m: usize,
    ) -> Tensor<3> {
        let [batch, tokens, n] = queries.dims();
        let (d, rows_of_m) = (self.config.d_model, self.config.output_dim);
        let rows = batch * tokens;
        let layout = self.config.layout();
        let weight = self.head.weight.val(); // [d, head_width]
        let weight = match layout {
            // A copy of the weight in the forward pass and of its gradient in the backward one.
            MatrixLayout::Rows => weight
                .reshape([d, rows_of_m, n])
                .narrow(1, 0, m)
                .swap_dims(1, 2)
                .reshape([d * n, m]),
            // The weight as it is stored.
            MatrixLayout::Columns => weight.reshape([d * n, rows_of_m]).narrow(1, 0, m),
        }; // [(k, j), i]
        let queries = queries.reshape([rows, n]); // [b t, n]
        let outer = (features.reshape([rows, d, 1]) * queries.clone().reshape([rows, 1, n]))
            .reshape([rows, d * n]); // [b t, (k, j)]
        let mut out = outer.matmul(weight); // [b t, m]
        if let Some(bias) = &self.head.bias {
            let bias = match layout {
                MatrixLayout::Rows => bias
                    .val()
                    .reshape([rows_of_m, n])
                    .narrow(0, 0, m)
                    .transpose(),
                MatrixLayout::Columns => bias.val().reshape([n, rows_of_m]).narrow(1, 0, m),
            }; // [j, i]
            out = out + queries.matmul(bias);
        }
        out.reshape([batch, tokens, m])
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
        // In the context's precision, so a model cast to f64 encodes in f64 throughout.
        let zero_pair = Tensor::zeros([batch, 1, 2 * state_dim], (&device, context_x.dtype()));
        let previous_pairs = Tensor::cat(vec![zero_pair, pairs_xy], 1); // [b, p + 1, 2n]

        let tokens = self.embedding.forward(
            previous_pairs.clone().narrow(1, 0, pairs),
            context_x,
            self.embedding.positions(pairs),
        ); // [b, p, d]

        let mut hidden = tokens;
        let mut layers = Vec::with_capacity(self.h.len());
        for block in &self.h {
            let (next, kv) = block.forward_context(hidden);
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
                let prefixes = vec![prefix; count];
                for (block, kv) in self.h.iter().zip(&cache.layers) {
                    hidden = block.forward_query(hidden, kv, &prefixes);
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
                for (block, kv) in self.h.iter().zip(&cache.layers) {
                    hidden = block.forward_query(hidden, kv, prefixes);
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

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use lilad_tensor::{BackendKind, tensor_from_f32, tensor_to_vec};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    use super::*;

    fn normal(rng: &mut ChaCha8Rng, len: usize) -> Vec<f32> {
        (0..len).map(|_| rng.sample(StandardNormal)).collect()
    }

    /// Both ways of applying the fixed-origin head give `(M x)_i = sum_j M[i, j] x_j` with
    /// `M[i, j] = sum_k z_k W[k, e] + b[e]`, `e = i n + j` in the rows layout and `j m + i` in
    /// the columns layout, summed here on the host in `f64`, on either side of the `m > d`
    /// switch and with a nonzero bias.
    #[test]
    fn both_head_products_equal_m_x_summed_on_the_host() {
        let device = BackendKind::Flex.device();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // (state_dim, output_dim, d_model): m above d (the outer product is the one used) and
        // below it.
        let sizes = [(6, 6, 4), (3, 2, 8), (5, 3, 2)];
        for ((n, m, d), layout) in sizes
            .into_iter()
            .flat_map(|size| [MatrixLayout::Rows, MatrixLayout::Columns].map(|l| (size, l)))
        {
            let entry_index = |i: usize, j: usize| match layout {
                MatrixLayout::Rows => i * n + j,
                MatrixLayout::Columns => j * m + i,
            };
            let mut model = InContextTransformerConfig::new(n, m)
                .with_d_model(d)
                .with_n_head(1)
                .with_n_layer(1)
                .with_max_context(4)
                .with_fixed_origin(true)
                .with_matrix_layout(Some(layout))
                .init_seeded(3, &device);
            let bias = normal(&mut rng, m * n);
            model.head.bias = Some(Param::from_tensor(tensor_from_f32(&bias, [m * n], &device)));
            let weight = tensor_to_vec(model.head.weight.val());
            let (batch, tokens) = (2, 3);
            let z = normal(&mut rng, batch * tokens * d);
            let x = normal(&mut rng, batch * tokens * n);
            let mut expected = vec![0.0f64; batch * tokens * m];
            for row in 0..batch * tokens {
                for i in 0..m {
                    for j in 0..n {
                        let e = entry_index(i, j);
                        let entry = (0..d)
                            .map(|k| z[row * d + k] as f64 * weight[k * m * n + e] as f64)
                            .sum::<f64>()
                            + bias[e] as f64;
                        expected[row * m + i] += entry * x[row * n + j] as f64;
                    }
                }
            }
            let features = || tensor_from_f32(&z, [batch, tokens, d], &device);
            let queries = || tensor_from_f32(&x, [batch, tokens, n], &device);
            let outputs = [
                model.matrices_formed_and_applied(features(), queries(), m),
                model.matrices_applied_by_outer_product(features(), queries(), m),
            ];
            for output in outputs {
                assert_eq!(output.dims(), [batch, tokens, m]);
                for (got, want) in tensor_to_vec(output).iter().zip(&expected) {
                    assert!(
                        (*got as f64 - want).abs() <= 1e-5 * (1.0 + want.abs()),
                        "(n, m, d) = {:?}, {layout:?}: {got} against {want}",
                        (n, m, d)
                    );
                }
            }
        }
    }
}
