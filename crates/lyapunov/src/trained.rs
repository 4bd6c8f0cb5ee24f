//! [`TrainedModel`]: a trained `G` (and `V` for LILAD) with its state scale, as a directory.
//!
//! ```text
//! DIR/trained.json    method, system, beta, steps, state scale
//! DIR/dynamics/       G (config.json + model.bpk)
//! DIR/lyapunov/       V (LILAD only)
//! ```
//!
//! The bundle is what inference needs: the trainer writes it, certification and prediction read
//! it, and neither of those depends on training. The models work in scaled coordinates
//! `z = x / s`; [`TrainedModel::scale`] converts.

use std::fs;
use std::path::Path;

use lilad_dataset::StateScale;
use lilad_icl_transformer::{InContextTransformer, ModelError};
use lilad_tensor::Device;
use serde::{Deserialize, Serialize};

use crate::LyapunovModel;

/// File holding a trained model's description.
pub const TRAINED_FILE: &str = "trained.json";
/// Sub-directory holding `G`.
pub const DYNAMICS_DIR: &str = "dynamics";
/// Sub-directory holding `V`.
pub const LYAPUNOV_DIR: &str = "lyapunov";

/// How a bundle's `G` was trained, which decides whether it carries a `V`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// `G` alone on the data term: the paper's ICL baseline.
    Icl,
    /// Algorithm 1: `G` and `V` in alternation.
    Lilad,
}

impl Method {
    /// The name used on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Method::Icl => "icl",
            Method::Lilad => "lilad",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "icl" => Ok(Method::Icl),
            "lilad" => Ok(Method::Lilad),
            other => Err(format!(
                "unknown in-context method `{other}`: expected icl or lilad"
            )),
        }
    }
}

/// The description stored beside the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedInfo {
    /// ICL or LILAD.
    pub method: Method,
    /// System (or recorded pool) trained on.
    pub system: String,
    /// The decrease rate `V` was trained for.
    pub beta: f64,
    /// Where `beta` came from when it was not the system's own (for example the suggestion of
    /// `cargo xtask beta` for a recorded pool); absent for the built-in systems.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta_source: Option<String>,
    /// Steps trained.
    pub steps: u64,
    /// Scale of the coordinates the models see.
    pub scale: StateScale,
}

/// A trained `G` (and `V` for LILAD) with its state scale.
///
/// # Example
/// ```no_run
/// use lilad_lyapunov::TrainedModel;
/// use lilad_tensor::BackendKind;
///
/// let device = BackendKind::default().device();
/// let model = TrainedModel::load("results/quick/train/sp-lilad/model".as_ref(), &device)?;
/// println!("{} on {}: {}-dimensional states", model.info.method.name(), model.info.system, model.dim());
/// # Ok::<(), lilad_lyapunov::ModelError>(())
/// ```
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
    pub fn save(&self, dir: &Path) -> Result<(), ModelError> {
        fs::create_dir_all(dir).map_err(|source| ModelError::Io {
            action: "creating",
            path: dir.to_owned(),
            source,
        })?;
        self.dynamics.save(dir.join(DYNAMICS_DIR))?;
        if let Some(lyapunov) = &self.lyapunov {
            lyapunov.save(dir.join(LYAPUNOV_DIR))?;
        }
        let path = dir.join(TRAINED_FILE);
        let json = serde_json::to_string_pretty(&self.info).expect("always serialises");
        fs::write(&path, json).map_err(|source| ModelError::Io {
            action: "writing",
            path,
            source,
        })
    }

    /// Loads a model saved by [`save`](Self::save) onto `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let path = dir.join(TRAINED_FILE);
        let json = fs::read_to_string(&path).map_err(|source| ModelError::Io {
            action: "reading (is this a trained model directory, e.g. results/quick/models/sp-lilad-<hash>/model?)",
            path: path.clone(),
            source,
        })?;
        let info: TrainedInfo =
            serde_json::from_str(&json).map_err(|err| ModelError::ConfigFile {
                path: path.clone(),
                message: err.to_string(),
            })?;
        let dynamics = InContextTransformer::load(dir.join(DYNAMICS_DIR), device)?;
        let lyapunov = match info.method {
            Method::Lilad => Some(LyapunovModel::load(dir.join(LYAPUNOV_DIR), device)?),
            Method::Icl => None,
        };
        if info.scale.scale.len() != dynamics.config().state_dim {
            return Err(ModelError::ConfigFile {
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
