//! [`LyapunovConfig`]: the transformer behind `V`, the warping constants and the rank of the
//! context-conditioned quadratic part.

use burn::config::Config;
use burn::tensor::Device;
use lilad_icl_transformer::{InContextTransformerConfig, ModelError};
use lilad_tensor::ParamInit;

use crate::model::LyapunovModel;
use crate::warp::Warp;

/// Configuration of a [`LyapunovModel`], built with [`init`](LyapunovConfig::init).
///
/// ```
/// use lilad_icl_transformer::InContextTransformerConfig;
/// use lilad_lyapunov::LyapunovConfig;
/// use lilad_tensor::{BackendKind, tensor_from_f32, tensor_to_vec};
///
/// let device = BackendKind::default().device();
/// let transformer = InContextTransformerConfig::new(2, 1)
///     .with_d_model(16)
///     .with_n_layer(1)
///     .with_n_head(2)
///     .with_max_context(8);
/// let v = LyapunovConfig::with_quadratic(transformer, 2).init_seeded(3, &device);
/// let x = tensor_from_f32(&[1.0, 0.0, 0.0, 1.0], [1, 2, 2], &device);
/// let y = tensor_from_f32(&[0.9, 0.0, 0.0, 0.9], [1, 2, 2], &device);
/// let context = v.encode_context(x, y).unwrap();
/// let states = tensor_from_f32(&[0.0, 0.0, 0.3, -0.4], [1, 2, 2], &device);
/// let values = tensor_to_vec(v.values(&context, states, 2).unwrap());
/// assert_eq!(values[0], 0.0); // V(0 | C) = 0 exactly
/// assert!(values[1] >= 1e-3 * 0.25); // V(x | C) >= eps |x|^2
/// ```
#[derive(Config, Debug, PartialEq)]
pub struct LyapunovConfig {
    /// The in-context transformer computing `Vraw` and `L(C)`; its `output_dim` must be
    /// `1 + quadratic_rank * state_dim` ([`LyapunovConfig::output_dim`]).
    pub transformer: InContextTransformerConfig,
    /// Scale `c` of the `tanh` squashing `Vraw` into `[-c, c]`.
    #[config(default = 1.0)]
    pub c: f64,
    /// Smoothing width `delta` of the smoothed ReLU.
    #[config(default = 0.1)]
    pub delta: f64,
    /// Weight `eps` of `|x|^2`, which makes the origin the unique minimum.
    #[config(default = 1e-3)]
    pub eps: f64,
    /// Rows `r` of the context-conditioned quadratic part `|L(C) x|^2`, `L(C)` an `r x n`
    /// matrix read from the transformer's output at the origin query. 0 (the default) is the
    /// paper's warping alone.
    #[config(default = 0)]
    pub quadratic_rank: usize,
    /// Read `L` at the query itself, `|L(x | C) x|^2`, instead of at the origin: `V` can then
    /// be any `x^T P(x | C) x`, a state-dependent quadratic form (still zero at the origin and
    /// non-negative).
    #[config(default = false)]
    pub quadratic_per_state: bool,
}

impl LyapunovConfig {
    /// A Lyapunov model over `state_dim`-dimensional states with the paper's
    /// small GPT-2 `(128, 6, 4)`, context 128, and the default warping.
    pub fn for_state_dim(state_dim: usize) -> Self {
        Self::new(InContextTransformerConfig::paper_small(state_dim, 1))
    }

    /// The transformer output width `V` needs: `Vraw`, then the `rank x state_dim` entries
    /// of `L(C)`.
    pub fn output_dim(state_dim: usize, quadratic_rank: usize) -> usize {
        1 + quadratic_rank * state_dim
    }

    /// A Lyapunov model over `transformer` (whose `output_dim` is set here) with a quadratic
    /// part of rank `quadratic_rank` and the default warping.
    pub fn with_quadratic(
        mut transformer: InContextTransformerConfig,
        quadratic_rank: usize,
    ) -> Self {
        transformer.output_dim = Self::output_dim(transformer.state_dim, quadratic_rank);
        Self::new(transformer).with_quadratic_rank(quadratic_rank)
    }

    /// The warping constants.
    pub fn warp(&self) -> Warp {
        Warp {
            c: self.c,
            delta: self.delta,
            eps: self.eps,
        }
    }

    /// Checks that the configuration describes a model that can be built.
    pub fn validate(&self) -> Result<(), ModelError> {
        self.transformer.validate()?;
        if self.transformer.fixed_origin {
            return Err(ModelError::InvalidConfig(
                "a Lyapunov model reads the transformer's raw outputs: transformer.fixed_origin \
                 must be false"
                    .into(),
            ));
        }
        // Checked: the rank of a damaged configuration file may be any number.
        let expected = (self.quadratic_rank.checked_mul(self.transformer.state_dim))
            .and_then(|entries| entries.checked_add(1));
        if expected != Some(self.transformer.output_dim) {
            let expected = expected.map_or("more than usize::MAX".into(), |n| n.to_string());
            return Err(ModelError::InvalidConfig(format!(
                "a Lyapunov model reads Vraw and a {} x {} matrix L(C) from the transformer: \
                 transformer.output_dim must be 1 + quadratic_rank * state_dim = {expected}, got {} \
                 (LyapunovConfig::with_quadratic sets it)",
                self.quadratic_rank, self.transformer.state_dim, self.transformer.output_dim
            )));
        }
        for (name, value) in [("c", self.c), ("delta", self.delta), ("eps", self.eps)] {
            if !value.is_finite() || value <= 0.0 {
                return Err(ModelError::InvalidConfig(format!(
                    "{name} must be positive and finite, got {value}"
                )));
            }
        }
        Ok(())
    }

    /// Builds the model on `device`, its weights drawn from seed 0 (see
    /// [`init_seeded`](Self::init_seeded)).
    ///
    /// # Panics
    ///
    /// If [`validate`](Self::validate) rejects the configuration; use
    /// [`try_init`](Self::try_init) to get the error instead.
    #[track_caller]
    pub fn init(&self, device: &Device) -> LyapunovModel {
        self.init_seeded(0, device)
    }

    /// Builds the model on `device`, its weights drawn from `seed` on the host
    /// ([`ParamInit`], through its child `"lyapunov"`, so a dynamics model and a Lyapunov model
    /// of one seed do not share their draws).
    ///
    /// # Panics
    ///
    /// If [`validate`](Self::validate) rejects the configuration; use
    /// [`try_init_seeded`](Self::try_init_seeded) to get the error instead.
    #[track_caller]
    pub fn init_seeded(&self, seed: u64, device: &Device) -> LyapunovModel {
        match self.try_init_seeded(seed, device) {
            Ok(model) => model,
            Err(err) => panic!("{err}"),
        }
    }

    /// [`init`](Self::init), or why the configuration cannot be built.
    pub fn try_init(&self, device: &Device) -> Result<LyapunovModel, ModelError> {
        self.try_init_seeded(0, device)
    }

    /// [`init_seeded`](Self::init_seeded), or why the configuration cannot be built.
    pub fn try_init_seeded(&self, seed: u64, device: &Device) -> Result<LyapunovModel, ModelError> {
        self.validate()?;
        let params = ParamInit::new(seed).child("lyapunov");
        Ok(LyapunovModel::new(
            self.clone(),
            self.transformer.try_init_with(&params, device)?,
        ))
    }
}
