//! Saving and loading a model as a directory: `config.json` (the
//! [`InContextTransformerConfig`]) beside `model.bpk` (the weights, a burn
//! record in the burnpack format). Loading builds the model from the saved
//! configuration and then applies the weights, so weights that do not fit
//! the configuration are an error naming the parameter and both shapes.

use std::fs;
use std::path::Path;

use burn::module::Module;
use burn::store::{ModuleRecord, RecordError};
use burn::tensor::Device;

use crate::config::InContextTransformerConfig;
use crate::error::ModelError;
use crate::model::InContextTransformer;

/// File name of the configuration inside a saved model directory.
pub const CONFIG_FILE: &str = "config.json";
/// File name of the weights inside a saved model directory.
pub const WEIGHTS_FILE: &str = "model.bpk";

impl InContextTransformerConfig {
    /// Writes the configuration as pretty JSON.
    pub fn save_json(&self, path: &Path) -> Result<(), ModelError> {
        let json = serde_json::to_string_pretty(self).expect("a config always serialises");
        fs::write(path, json).map_err(|source| ModelError::Io {
            action: "writing",
            path: path.to_owned(),
            source,
        })
    }

    /// Reads and validates a configuration written by [`save_json`](Self::save_json).
    pub fn load_json(path: &Path) -> Result<Self, ModelError> {
        let json = fs::read_to_string(path).map_err(|source| ModelError::Io {
            action: "reading",
            path: path.to_owned(),
            source,
        })?;
        let config: Self = serde_json::from_str(&json).map_err(|err| ModelError::ConfigFile {
            path: path.to_owned(),
            message: err.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// A one-line summary for error messages.
    pub fn summary(&self) -> String {
        format!(
            "state_dim {}, output_dim {}, d_model {}, n_layer {}, n_head {}, max_context {}",
            self.state_dim,
            self.output_dim,
            self.d_model,
            self.n_layer,
            self.n_head,
            self.max_context
        )
    }
}

impl InContextTransformer {
    /// Saves the model into `dir` (created if missing) as `config.json` and
    /// `model.bpk`.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<(), ModelError> {
        let dir = dir.as_ref();
        fs::create_dir_all(dir).map_err(|source| ModelError::Io {
            action: "creating",
            path: dir.to_owned(),
            source,
        })?;
        self.config().save_json(&dir.join(CONFIG_FILE))?;
        let weights = dir.join(WEIGHTS_FILE);
        self.clone()
            .save_file(&weights)
            .map_err(|err| ModelError::Weights {
                path: weights.clone(),
                config: self.config().summary(),
                message: record_message(err),
            })
    }

    /// Loads a model saved by [`save`](Self::save) onto `device`.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self, ModelError> {
        let dir = dir.as_ref();
        let config = InContextTransformerConfig::load_json(&dir.join(CONFIG_FILE))?;
        config
            .try_init(device)?
            .load_weights(&dir.join(WEIGHTS_FILE))
    }

    /// Replaces the weights with those in a `model.bpk` file, checking that
    /// every parameter is present with the shape this model's configuration
    /// gives it.
    pub fn load_weights(self, path: &Path) -> Result<Self, ModelError> {
        fs::metadata(path).map_err(|source| ModelError::Io {
            action: "reading",
            path: path.to_owned(),
            source,
        })?;
        let config = self.config().summary();
        let weights_error = |err| ModelError::Weights {
            path: path.to_owned(),
            config: config.clone(),
            message: record_message(err),
        };
        let record = ModuleRecord::load(path).map_err(weights_error)?;
        self.try_load_record(record).map_err(weights_error)
    }
}

fn record_message(err: RecordError) -> String {
    match err {
        RecordError::Io(message) | RecordError::Validation(message) => message,
    }
}
