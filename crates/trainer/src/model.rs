//! [`TrainedModel`]: what a run leaves behind, as a directory.
//!
//! ```text
//! DIR/trained.json    method, system, beta, steps, state scale
//! DIR/dynamics/       G (config.json + model.bpk)
//! DIR/lyapunov/       V (LILAD only)
//! ```
//!
//! The models work in scaled coordinates `z = x / s`; [`TrainedModel::scale`] converts.

use std::fs;
use std::path::Path;

use lilad_dataset::StateScale;
use lilad_icl_transformer::InContextTransformer;
use lilad_lyapunov::LyapunovModel;
use lilad_tensor::Device;
use serde::{Deserialize, Serialize};

use crate::config::Method;
use crate::error::TrainError;

/// File holding a trained model's description.
pub const TRAINED_FILE: &str = "trained.json";
/// Sub-directory holding `G`.
pub const DYNAMICS_DIR: &str = "dynamics";
/// Sub-directory holding `V`.
pub const LYAPUNOV_DIR: &str = "lyapunov";

/// The description stored beside the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedInfo {
    /// ICL or LILAD.
    pub method: Method,
    /// System trained on.
    pub system: String,
    /// The decrease rate `V` was trained for.
    pub beta: f64,
    /// Steps trained.
    pub steps: u64,
    /// Scale of the coordinates the models see.
    pub scale: StateScale,
}

/// A trained `G` (and `V` for LILAD) with its state scale.
#[derive(Debug, Clone)]
pub struct TrainedModel {
    /// Description.
    pub info: TrainedInfo,
    /// The dynamics model `G`.
    pub dynamics: InContextTransformer,
    /// The Lyapunov model `V` (LILAD).
    pub lyapunov: Option<LyapunovModel>,
}

impl TrainedModel {
    /// State dimension.
    pub fn dim(&self) -> usize {
        self.dynamics.config().state_dim
    }

    /// The state scale.
    pub fn scale(&self) -> &StateScale {
        &self.info.scale
    }

    /// Saves into `dir` (created if missing).
    pub fn save(&self, dir: &Path) -> Result<(), TrainError> {
        fs::create_dir_all(dir).map_err(TrainError::io("creating", dir))?;
        self.dynamics.save(dir.join(DYNAMICS_DIR))?;
        if let Some(lyapunov) = &self.lyapunov {
            lyapunov.save(dir.join(LYAPUNOV_DIR))?;
        }
        let path = dir.join(TRAINED_FILE);
        let json = serde_json::to_string_pretty(&self.info).expect("always serialises");
        fs::write(&path, json).map_err(TrainError::io("writing", path))
    }

    /// Loads a model saved by [`save`](Self::save) onto `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, TrainError> {
        let path = dir.join(TRAINED_FILE);
        let json = fs::read_to_string(&path).map_err(|source| TrainError::Io {
            action: "reading (is this a trained model directory, e.g. results/quick/models/sp-lilad-<hash>/model?)",
            path: path.clone(),
            source,
        })?;
        let info: TrainedInfo =
            serde_json::from_str(&json).map_err(|err| TrainError::ConfigFile {
                path: path.clone(),
                message: err.to_string(),
            })?;
        let dynamics = InContextTransformer::load(dir.join(DYNAMICS_DIR), device)?;
        let lyapunov = match info.method {
            Method::Lilad => Some(LyapunovModel::load(dir.join(LYAPUNOV_DIR), device)?),
            Method::Icl => None,
        };
        if info.scale.scale.len() != dynamics.config().state_dim {
            return Err(TrainError::ConfigFile {
                path,
                message: format!(
                    "scale has {} coordinates but the model's states have {}",
                    info.scale.scale.len(),
                    dynamics.config().state_dim
                ),
            });
        }
        Ok(Self {
            info,
            dynamics,
            lyapunov,
        })
    }
}
