//! Saving and loading a model as a directory: `config.json` (the
//! [`InContextTransformerConfig`]) beside `model.bpk` (the weights, a burn
//! record in the burnpack format).
//!
//! Loading reads each file once ([`SavedModel::read`]) and works on those bytes alone: what a
//! caller checked (a bundle's checksums) is what is parsed. It parses the configuration, then
//! the weights' record, then checks that the sizes the configuration gives fit in the weights
//! file ([`InContextTransformerConfig::check_fits_weights`]) before building anything, so a
//! damaged `d_model` cannot allocate gigabytes; it then builds the model from the saved
//! configuration and applies the weights, so weights that do not fit the configuration are an
//! error naming the parameter and both shapes.

use std::fs;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::{ModuleRecord, RecordError};
use burn::tensor::{Bytes, Device};

use crate::config::InContextTransformerConfig;
use crate::error::ModelError;
use crate::model::InContextTransformer;

/// File name of the configuration inside a saved model directory.
pub const CONFIG_FILE: &str = "config.json";
/// File name of the weights inside a saved model directory.
pub const WEIGHTS_FILE: &str = "model.bpk";

/// The fewest bytes a saved parameter takes: the narrowest float a weight is stored in
/// (`f16`, `bf16`). The models are saved in `f32`; a bound at 4 would refuse a model saved in
/// half precision, this one only configurations that cannot be the file's.
const MIN_BYTES_PER_PARAMETER: u64 = 2;

/// A saved model's two files, read into memory once: what
/// [`InContextTransformer::from_saved`] parses, and what a caller may check first (a
/// bundle's checksums) knowing that no other bytes are loaded.
#[derive(Clone, Debug)]
pub struct SavedModel {
    /// The directory the files are (or were) in: names them in errors, never read again.
    pub dir: PathBuf,
    /// The bytes of `config.json`.
    pub config: Vec<u8>,
    /// The bytes of `model.bpk`.
    pub weights: Vec<u8>,
}

impl SavedModel {
    /// Reads `config.json` and `model.bpk` from `dir`.
    pub fn read(dir: &Path) -> Result<Self, ModelError> {
        let read = |path: PathBuf| {
            fs::read(&path).map_err(|source| ModelError::Io {
                action: "reading",
                path,
                source,
            })
        };
        Ok(Self {
            dir: dir.to_owned(),
            config: read(dir.join(CONFIG_FILE))?,
            weights: read(dir.join(WEIGHTS_FILE))?,
        })
    }

    /// Where `config.json` is (or was).
    pub fn config_path(&self) -> PathBuf {
        self.dir.join(CONFIG_FILE)
    }

    /// Where `model.bpk` is (or was).
    pub fn weights_path(&self) -> PathBuf {
        self.dir.join(WEIGHTS_FILE)
    }

    /// The weights' burnpack record, read from the bytes held (no copy of the tensors' data):
    /// an error naming the weights file when they are not one; `config` names the sizes in it.
    pub fn record(self, config: &InContextTransformerConfig) -> Result<ModuleRecord, ModelError> {
        record_from_bytes(&self.weights_path(), self.weights, config)
    }
}

/// The burnpack record in `weights`, the bytes of the file `path`.
fn record_from_bytes(
    path: &Path,
    weights: Vec<u8>,
    config: &InContextTransformerConfig,
) -> Result<ModuleRecord, ModelError> {
    ModuleRecord::from_bytes(Bytes::from_bytes_vec(weights)).map_err(|err| ModelError::Weights {
        path: path.to_owned(),
        config: config.summary(),
        message: record_message(err),
    })
}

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
        let json = fs::read(path).map_err(|source| ModelError::Io {
            action: "reading",
            path: path.to_owned(),
            source,
        })?;
        Self::from_json(path, &json)
    }

    /// Parses and validates the bytes of a configuration written by
    /// [`save_json`](Self::save_json); `path` names them in errors.
    pub fn from_json(path: &Path, json: &[u8]) -> Result<Self, ModelError> {
        let config: Self = serde_json::from_slice(json).map_err(|err| ModelError::ConfigFile {
            path: path.to_owned(),
            message: err.to_string(),
        })?;
        config.validate().map_err(|err| err.in_config_file(path))?;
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

    /// The number of parameters of a model of these sizes, without building it; `None` when
    /// it does not fit in a `u64`.
    ///
    /// The embedding's `wte` (`3 state_dim -> d_model`, with bias) and position table
    /// (`max_context + 1` rows), per block two LayerNorms, `c_attn` (`d -> 3d`), `c_proj`
    /// (`d -> d`), the MLP's `c_fc` (`d -> 4d`) and `c_proj` (`4d -> d`), all with biases, then
    /// `ln_f` and the head (`d -> head_width`, with bias).
    pub fn parameter_count(&self) -> Option<u64> {
        let n = |v: usize| u64::try_from(v).ok();
        let (s, o, d) = (n(self.state_dim)?, n(self.output_dim)?, n(self.d_model)?);
        let head = if self.fixed_origin {
            o.checked_mul(s)?
        } else {
            o
        };
        let wte = s.checked_mul(3)?.checked_add(1)?.checked_mul(d)?;
        let wpe = n(self.max_context)?.checked_add(1)?.checked_mul(d)?;
        let block = d
            .checked_mul(d)?
            .checked_mul(12)?
            .checked_add(d.checked_mul(13)?)?;
        let blocks = n(self.n_layer)?.checked_mul(block)?;
        let head = d.checked_add(1)?.checked_mul(head)?;
        wte.checked_add(wpe)?
            .checked_add(blocks)?
            .checked_add(d.checked_mul(2)?)?
            .checked_add(head)
    }

    /// Checks, before anything is allocated, that a model of these sizes fits in the
    /// `weights_len` bytes of its weights file `weights`: each parameter takes at least
    /// two bytes there. The error names the configuration file `config` and the field most
    /// to blame, `prefix` before it (`transformer.` for a configuration nested in another).
    pub fn check_fits_weights(
        &self,
        config: &Path,
        prefix: &str,
        weights: &Path,
        weights_len: u64,
    ) -> Result<(), ModelError> {
        let most = weights_len / MIN_BYTES_PER_PARAMETER;
        let count = self.parameter_count();
        if count.is_some_and(|count| count <= most) {
            return Ok(());
        }
        let (field, value) = self.largest_term();
        let count = count.map_or("2^64 or more".to_owned(), |c| c.to_string());
        Err(ModelError::ConfigFile {
            path: config.to_owned(),
            message: format!(
                "{prefix}{field} = {value} makes a model of {count} parameters ({}), but {} \
                 holds {weights_len} bytes, room for at most {most} parameters: the \
                 configuration is damaged or belongs to other weights (retrain, or copy the \
                 model again)",
                self.summary(),
                weights.display()
            ),
        })
    }

    /// The size field whose value does most to the parameter count, with its value: the one
    /// whose smallest valid value leaves the fewest parameters.
    fn largest_term(&self) -> (&'static str, usize) {
        let fields: [(&'static str, usize, Self); 5] = [
            ("d_model", self.d_model, self.clone().with_d_model(1)),
            ("n_layer", self.n_layer, self.clone().with_n_layer(1)),
            (
                "max_context",
                self.max_context,
                self.clone().with_max_context(0),
            ),
            (
                "state_dim",
                self.state_dim,
                Self {
                    state_dim: 1,
                    ..self.clone()
                },
            ),
            (
                "output_dim",
                self.output_dim,
                Self {
                    output_dim: 1,
                    ..self.clone()
                },
            ),
        ];
        let (field, value, _) = fields
            .into_iter()
            .min_by_key(|(_, _, reduced)| reduced.parameter_count().unwrap_or(u64::MAX))
            .expect("five fields");
        (field, value)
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

    /// Loads a model saved by [`save`](Self::save) onto `device`, reading each file once.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self, ModelError> {
        Self::from_saved(SavedModel::read(dir.as_ref())?, device)
    }

    /// Builds the model whose files `saved` holds onto `device`: the configuration, the
    /// weights' record, the sizes checked against the weights' length, then the model.
    pub fn from_saved(saved: SavedModel, device: &Device) -> Result<Self, ModelError> {
        let config = InContextTransformerConfig::from_json(&saved.config_path(), &saved.config)?;
        let (config_path, weights_path) = (saved.config_path(), saved.weights_path());
        let weights_len = saved.weights.len() as u64;
        let record = saved.record(&config)?;
        config.check_fits_weights(&config_path, "", &weights_path, weights_len)?;
        config.try_init(device)?.apply_record(record, &weights_path)
    }

    /// Replaces the weights with those in a `model.bpk` file, checking that
    /// every parameter is present with the shape this model's configuration
    /// gives it.
    pub fn load_weights(self, path: &Path) -> Result<Self, ModelError> {
        let weights = fs::read(path).map_err(|source| ModelError::Io {
            action: "reading",
            path: path.to_owned(),
            source,
        })?;
        let record = record_from_bytes(path, weights, self.config())?;
        self.apply_record(record, path)
    }

    /// Applies a weights record read from `path` (which names it in errors), checking every
    /// parameter's presence and shape.
    pub fn apply_record(self, record: ModuleRecord, path: &Path) -> Result<Self, ModelError> {
        let config = self.config().summary();
        self.try_load_record(record)
            .map_err(|err| ModelError::Weights {
                path: path.to_owned(),
                config,
                message: record_message(err),
            })
    }
}

fn record_message(err: RecordError) -> String {
    match err {
        RecordError::Io(message) | RecordError::Validation(message) => message,
    }
}
