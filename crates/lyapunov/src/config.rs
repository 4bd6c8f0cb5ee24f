//! [`LyapunovConfig`]: the transformer behind `V` and the warping constants.

use burn::config::Config;
use burn::tensor::Device;
use lilad_icl_transformer::{InContextTransformerConfig, ModelError};

use crate::model::LyapunovModel;
use crate::warp::Warp;

/// Configuration of a [`LyapunovModel`], built with [`init`](LyapunovConfig::init).
#[derive(Config, Debug, PartialEq)]
pub struct LyapunovConfig {
    /// The in-context transformer computing `Vraw`; its `output_dim` must be 1.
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
}

impl LyapunovConfig {
    /// A Lyapunov model over `state_dim`-dimensional states with the paper's
    /// small GPT-2 `(128, 6, 4)`, context 128, and the default warping.
    pub fn for_state_dim(state_dim: usize) -> Self {
        Self::new(InContextTransformerConfig::paper_small(state_dim, 1))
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
        if self.transformer.output_dim != 1 {
            return Err(ModelError::InvalidConfig(format!(
                "a Lyapunov model has a scalar output: transformer.output_dim must be 1, got {}",
                self.transformer.output_dim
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

    /// Builds the model on `device`.
    ///
    /// # Panics
    ///
    /// If [`validate`](Self::validate) rejects the configuration; use
    /// [`try_init`](Self::try_init) to get the error instead.
    #[track_caller]
    pub fn init(&self, device: &Device) -> LyapunovModel {
        match self.try_init(device) {
            Ok(model) => model,
            Err(err) => panic!("{err}"),
        }
    }

    /// Builds the model on `device`, or says why the configuration cannot be built.
    pub fn try_init(&self, device: &Device) -> Result<LyapunovModel, ModelError> {
        self.validate()?;
        Ok(LyapunovModel::new(
            self.clone(),
            self.transformer.try_init(device)?,
        ))
    }
}
