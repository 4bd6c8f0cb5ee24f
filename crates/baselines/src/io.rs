//! Saving and loading a learned baseline as a directory, as the project saves its models:
//! `config.json` (the method's configuration, the state dimension and scale) beside
//! `model.bpk` (the weights, a burn record in the burnpack format). Loading builds the module
//! from the saved configuration and then applies the weights, so weights that do not fit are
//! an error naming the parameter and both shapes.

use std::fs;
use std::path::Path;

use burn::module::Module;
use burn::store::{ModuleRecord, RecordError};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::BaselineError;

/// File name of the configuration inside a saved model directory.
pub const CONFIG_FILE: &str = "config.json";
/// File name of the weights inside a saved model directory.
pub const WEIGHTS_FILE: &str = "model.bpk";

/// Writes `meta` as `dir/config.json` and `module` as `dir/model.bpk` (`dir` is created).
pub(crate) fn save<M: Module>(
    dir: &Path,
    meta: &impl Serialize,
    module: &M,
) -> Result<(), BaselineError> {
    fs::create_dir_all(dir).map_err(|source| BaselineError::Io {
        action: "creating",
        path: dir.to_owned(),
        source,
    })?;
    let path = dir.join(CONFIG_FILE);
    let json = serde_json::to_string_pretty(meta).expect("a configuration always serialises");
    fs::write(&path, json).map_err(|source| BaselineError::Io {
        action: "writing",
        path: path.clone(),
        source,
    })?;
    let weights = dir.join(WEIGHTS_FILE);
    module
        .clone()
        .save_file(&weights)
        .map_err(|err| BaselineError::Weights {
            path: weights,
            message: record_message(err),
        })
}

/// Reads `dir/config.json`.
pub(crate) fn load_meta<T: DeserializeOwned>(dir: &Path) -> Result<T, BaselineError> {
    let path = dir.join(CONFIG_FILE);
    let json = fs::read_to_string(&path).map_err(|source| BaselineError::Io {
        action: "reading",
        path: path.clone(),
        source,
    })?;
    serde_json::from_str(&json).map_err(|err| BaselineError::ConfigFile {
        path,
        message: err.to_string(),
    })
}

/// Loads `dir/model.bpk` into `module` (built from the saved configuration).
pub(crate) fn load_weights<M: Module>(dir: &Path, module: M) -> Result<M, BaselineError> {
    let path = dir.join(WEIGHTS_FILE);
    fs::metadata(&path).map_err(|source| BaselineError::Io {
        action: "reading",
        path: path.clone(),
        source,
    })?;
    let error = |err| BaselineError::Weights {
        path: path.clone(),
        message: record_message(err),
    };
    let record = ModuleRecord::load(&path).map_err(error)?;
    module.try_load_record(record).map_err(error)
}

fn record_message(err: RecordError) -> String {
    match err {
        RecordError::Io(message) | RecordError::Validation(message) => message,
    }
}

/// Checks that a saved model's description names the expected method and a scale that fits
/// its dimension.
pub(crate) fn check_meta(
    dir: &Path,
    method: &str,
    expected: &str,
    scale_len: usize,
    dim: usize,
) -> Result<(), BaselineError> {
    let bad_file = |message: String| BaselineError::ConfigFile {
        path: dir.join(CONFIG_FILE),
        message,
    };
    if method != expected {
        return Err(bad_file(format!(
            "holds a `{method}` model, not `{expected}`"
        )));
    }
    if scale_len != dim || dim == 0 {
        return Err(bad_file(format!(
            "the scale has {scale_len} coordinates for dimension {dim}"
        )));
    }
    Ok(())
}
