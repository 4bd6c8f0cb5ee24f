//! [`InContextTransformerConfig`]: the sizes of an in-context transformer.
//!
//! The paper's GPT-2 sizes `(d_model, n_layer, n_head)` are `(128, 6, 4)`
//! with a context of 128 pairs and `(512, 12, 8)` with 256 pairs.

use burn::config::Config;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use lilad_tensor::ParamInit;

use crate::error::ModelError;
use crate::model::InContextTransformer;

/// Configuration of an [`InContextTransformer`], built with
/// [`init`](InContextTransformerConfig::init).
#[derive(Config, Debug, PartialEq)]
pub struct InContextTransformerConfig {
    /// Dimension of a state `x` (and of the next state `y` in a context pair).
    pub state_dim: usize,
    /// Dimension of one prediction: `state_dim` for the dynamics model, 1 for
    /// the Lyapunov model.
    pub output_dim: usize,
    /// Width of the residual stream.
    #[config(default = 128)]
    pub d_model: usize,
    /// Number of transformer blocks.
    #[config(default = 6)]
    pub n_layer: usize,
    /// Number of attention heads; must divide `d_model`.
    #[config(default = 4)]
    pub n_head: usize,
    /// The longest context prefix a query can be conditioned on. A prompt
    /// holds at most `max_context + 1` pairs (the last one serves only as a
    /// query), and the position table has `max_context + 1` rows.
    #[config(default = 128)]
    pub max_context: usize,
    /// Epsilon of every LayerNorm.
    #[config(default = 1e-5)]
    pub layer_norm_eps: f64,
    /// Output `M(x | C) x`, with the head giving an `output_dim x state_dim` matrix `M` per
    /// token, instead of the head's output itself: zero at the origin for every context (the
    /// equilibrium the method assumes). `false`, the paper's linear output layer, by default.
    #[config(default = false)]
    pub fixed_origin: bool,
    /// How the head's outputs fill `M` with `fixed_origin`: row by row or column by column
    /// ([`MatrixLayout`]). `None` is [`MatrixLayout::Rows`], so a saved model whose
    /// configuration names no layout loads in the one it was trained in.
    pub matrix_layout: Option<MatrixLayout>,
}

/// The order in which the head's `output_dim * state_dim` outputs fill the matrix `M` of a
/// fixed-origin model. Both give the same family of models with the same initial
/// distribution; they differ in which product runs without rearranging the head's weight.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatrixLayout {
    /// `M[i, j] = head(z)[i * state_dim + j]`: the first rows of `M` are the head's first
    /// outputs, and forming `M` reads the head's output as it is.
    #[default]
    Rows,
    /// `M[i, j] = head(z)[j * output_dim + i]`: the head's weight, stored `[d_model,
    /// (j, i)]`, is as it stands the `[(k, j), i]` matrix of the product that applies `M`
    /// without forming it (used where `output_dim > d_model`), which the rows layout copies
    /// into that order in every forward pass and its gradient back in every backward pass.
    Columns,
}

impl MatrixLayout {
    /// The layout whose forward pass copies nothing for a fixed-origin head of `output_dim`
    /// rows on a `d_model`-wide stream: columns where `M x` is applied without forming `M`
    /// (`output_dim > d_model`), rows where `M` is formed.
    pub fn without_copies(output_dim: usize, d_model: usize) -> Self {
        if applies_m_without_forming_it(output_dim, d_model) {
            Self::Columns
        } else {
            Self::Rows
        }
    }
}

/// Whether a fixed-origin head of `output_dim` rows on a `d_model`-wide stream applies `M x`
/// by the outer products `z x^T` instead of forming `M`: where `M`'s `output_dim * state_dim`
/// entries per token outnumber the outer product's `d_model * state_dim`. The model's forward
/// pass and [`MatrixLayout::without_copies`] both decide by it.
pub(crate) fn applies_m_without_forming_it(output_dim: usize, d_model: usize) -> bool {
    output_dim > d_model
}

impl InContextTransformerConfig {
    /// The paper's small GPT-2: `(d_model, n_layer, n_head) = (128, 6, 4)`,
    /// context 128.
    pub fn paper_small(state_dim: usize, output_dim: usize) -> Self {
        Self::new(state_dim, output_dim)
    }

    /// The paper's large GPT-2: `(512, 12, 8)`, context 256.
    pub fn paper_large(state_dim: usize, output_dim: usize) -> Self {
        Self::new(state_dim, output_dim)
            .with_d_model(512)
            .with_n_layer(12)
            .with_n_head(8)
            .with_max_context(256)
    }

    /// Width of the output layer `head`: `output_dim`, or `output_dim * state_dim` entries of
    /// `M` with `fixed_origin`.
    pub fn head_width(&self) -> usize {
        if self.fixed_origin {
            self.output_dim * self.state_dim
        } else {
            self.output_dim
        }
    }

    /// How the head's outputs fill `M` (meaningful with `fixed_origin` alone).
    pub fn layout(&self) -> MatrixLayout {
        self.matrix_layout.unwrap_or_default()
    }

    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.n_head
    }

    /// Width of one input token: the previous pair `(x, y)` and the query `x`.
    pub fn token_dim(&self) -> usize {
        3 * self.state_dim
    }

    /// Checks that the sizes describe a model that can be built.
    pub fn validate(&self) -> Result<(), ModelError> {
        let invalid = |reason: String| Err(ModelError::InvalidConfig(reason));
        if self.state_dim == 0 {
            return invalid("state_dim must be at least 1".into());
        }
        if self.output_dim == 0 {
            return invalid("output_dim must be at least 1".into());
        }
        if self.n_layer == 0 {
            return invalid("n_layer must be at least 1".into());
        }
        if self.n_head == 0 || !self.d_model.is_multiple_of(self.n_head) {
            return invalid(format!(
                "n_head ({}) must be positive and divide d_model ({})",
                self.n_head, self.d_model
            ));
        }
        if self.layer_norm_eps.is_nan() || self.layer_norm_eps <= 0.0 {
            return invalid(format!(
                "layer_norm_eps must be positive, got {}",
                self.layer_norm_eps
            ));
        }
        Ok(())
    }

    /// Builds a model with GPT-2 initialisation from seed 0 on `device`
    /// (see [`init_seeded`](Self::init_seeded)).
    ///
    /// # Panics
    ///
    /// If [`validate`](Self::validate) rejects the configuration; use
    /// [`try_init`](Self::try_init) to get the error instead.
    #[track_caller]
    pub fn init(&self, device: &Device) -> InContextTransformer {
        self.init_seeded(0, device)
    }

    /// Builds a model with GPT-2 initialisation drawn from `seed` on `device`: the same seed
    /// gives the same weights on every backend, whatever else runs in the process
    /// ([`ParamInit`]).
    ///
    /// # Panics
    ///
    /// If [`validate`](Self::validate) rejects the configuration; use
    /// [`try_init_seeded`](Self::try_init_seeded) to get the error instead.
    ///
    /// # Example
    ///
    /// ```
    /// use lilad_icl_transformer::InContextTransformerConfig;
    /// use lilad_tensor::{BackendKind, tensor_from_f32, tensor_to_vec};
    ///
    /// let device = BackendKind::default().device();
    /// let config = InContextTransformerConfig::new(2, 2)
    ///     .with_d_model(16)
    ///     .with_n_layer(1)
    ///     .with_n_head(2)
    ///     .with_max_context(8);
    /// let g = config.init_seeded(7, &device);
    /// // One prompt of 3 pairs: a prediction for each prefix, and a cache for further queries.
    /// let x = tensor_from_f32(&[1.0, 0.0, 0.0, 1.0, 0.5, 0.5], [1, 3, 2], &device);
    /// let y = tensor_from_f32(&[0.9, 0.0, 0.0, 0.9, 0.45, 0.45], [1, 3, 2], &device);
    /// let (out, cache) = g.forward_with_cache(x, y).unwrap();
    /// assert_eq!(out.dims(), [1, 3, 2]);
    /// let query = tensor_from_f32(&[0.5, 0.5], [1, 1, 2], &device);
    /// let cached = tensor_to_vec(g.query(&cache, query, 2).unwrap());
    /// let full = tensor_to_vec(out.narrow(1, 2, 1)); // the full pass's prediction at prefix 2
    /// assert!(cached.iter().zip(&full).all(|(a, b)| (a - b).abs() <= 1e-5));
    /// ```
    #[track_caller]
    pub fn init_seeded(&self, seed: u64, device: &Device) -> InContextTransformer {
        match self.try_init_seeded(seed, device) {
            Ok(model) => model,
            Err(err) => panic!("{err}"),
        }
    }

    /// [`init`](Self::init), or why the configuration cannot be built.
    pub fn try_init(&self, device: &Device) -> Result<InContextTransformer, ModelError> {
        self.try_init_seeded(0, device)
    }

    /// [`init_seeded`](Self::init_seeded), or why the configuration cannot be built.
    pub fn try_init_seeded(
        &self,
        seed: u64,
        device: &Device,
    ) -> Result<InContextTransformer, ModelError> {
        self.try_init_with(&ParamInit::new(seed), device)
    }

    /// Builds a model whose weights `params` draws, or says why the configuration cannot be
    /// built.
    pub fn try_init_with(
        &self,
        params: &ParamInit,
        device: &Device,
    ) -> Result<InContextTransformer, ModelError> {
        self.validate()?;
        Ok(InContextTransformer::new(self.clone(), params, device))
    }
}
