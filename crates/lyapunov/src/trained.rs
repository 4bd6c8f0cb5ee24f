//! [`TrainedModel`]: a trained `G` (and `V` for LILAD) with its state scale, as a directory.
//!
//! ```text
//! DIR/trained.json    method, system, beta, steps, state scale, checksums
//! DIR/dynamics/       G (config.json + model.bpk)
//! DIR/lyapunov/       V (LILAD only)
//! ```
//!
//! `trained.json` records the CRC-32 of each of the other four (two for ICL) files, and of its
//! own fields, and loading checks them: a damaged weights file, or a damaged or edited `beta`
//! or scale, is an error naming the file, not another model. The files read are those four,
//! by fixed names under `DIR`: nothing in the JSON names a path.
//!
//! The bundle is what inference needs: the trainer writes it, certification and prediction read
//! it, and neither of those depends on training. The models work in scaled coordinates
//! `z = x / s`; [`TrainedModel::scale`] converts.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use lilad_dataset::StateScale;
use lilad_icl_transformer::{CONFIG_FILE, InContextTransformer, ModelError, WEIGHTS_FILE};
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
    /// The equilibrium subtracted from the recorded states of the pool trained on (its
    /// `--shift`), `[d]`: the models work in `x - shift`, a user's data are in `x`. Absent for
    /// the built-in systems and for recorded data used as they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shift: Option<Vec<f64>>,
    /// The CRC-32 of each model file, as 8 hex digits, by its path under the bundle
    /// (`dynamics/model.bpk`, ...), and under `trained.json` that of this description's other
    /// fields (serde_json's compact form, so whitespace does not count): written by
    /// [`TrainedModel::save`], checked by [`TrainedModel::load`]. `None` in a bundle saved
    /// before bundles carried them (it loads unchecked; see [`TrainedModel::checked`]) and in
    /// a model not yet saved; a bundle saved before the description's own entry loads with its
    /// model files checked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checksums: Option<BTreeMap<String, String>>,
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

    /// Whether [`load`](Self::load) checked every model file against a checksum (false for a
    /// bundle saved before bundles carried them, and for a model not loaded from disk).
    pub fn checked(&self) -> bool {
        self.info.checksums.is_some()
    }

    /// Saves into `dir` (created if missing), `trained.json` last, with the checksums of the
    /// files written before it.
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
        let mut checksums = BTreeMap::new();
        for file in model_files(self.info.method) {
            checksums.insert(file.clone(), checksum(&dir.join(&file))?);
        }
        let mut info = TrainedInfo {
            checksums: Some(checksums),
            ..self.info.clone()
        };
        let own = description_checksum(&info);
        info.checksums
            .as_mut()
            .expect("set above")
            .insert(TRAINED_FILE.to_owned(), own);
        let path = dir.join(TRAINED_FILE);
        let json = serde_json::to_string_pretty(&info).expect("always serialises");
        lilad_dataset::atomic::write_atomic(&path, json.as_bytes()).map_err(|source| {
            ModelError::Io {
                action: "writing",
                path,
                source,
            }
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
        verify(dir, &info)?;
        let dynamics = InContextTransformer::load(dir.join(DYNAMICS_DIR), device)?;
        let lyapunov = match info.method {
            Method::Lilad => Some(LyapunovModel::load(dir.join(LYAPUNOV_DIR), device)?),
            Method::Icl => None,
        };
        if let Some(shift) = info
            .shift
            .as_ref()
            .filter(|s| s.len() != dynamics.config().state_dim)
        {
            return Err(ModelError::ConfigFile {
                path,
                message: format!(
                    "shift has {} coordinates but the model's states have {}",
                    shift.len(),
                    dynamics.config().state_dim
                ),
            });
        }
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

/// The model files of a bundle of `method`, as paths under it.
fn model_files(method: Method) -> Vec<String> {
    let dirs: &[&str] = match method {
        Method::Icl => &[DYNAMICS_DIR],
        Method::Lilad => &[DYNAMICS_DIR, LYAPUNOV_DIR],
    };
    dirs.iter()
        .flat_map(|dir| [CONFIG_FILE, WEIGHTS_FILE].map(|file| format!("{dir}/{file}")))
        .collect()
}

/// The CRC-32 of the file at `path`, as 8 hex digits.
fn checksum(path: &Path) -> Result<String, ModelError> {
    let bytes = fs::read(path).map_err(|source| ModelError::Io {
        action: "reading",
        path: path.to_owned(),
        source,
    })?;
    Ok(format!("{:08x}", crc32fast::hash(&bytes)))
}

/// The description's own checksum: the CRC-32 of `info` without its `trained.json` entry,
/// serialised compactly. Serialising what was parsed gives the bytes that were written
/// (`f64`s print as their shortest round-trip form), whatever the file's whitespace.
fn description_checksum(info: &TrainedInfo) -> String {
    let mut bare = info.clone();
    if let Some(checksums) = &mut bare.checksums {
        checksums.remove(TRAINED_FILE);
    }
    let bytes = serde_json::to_vec(&bare).expect("always serialises");
    format!("{:08x}", crc32fast::hash(&bytes))
}

/// Checks the bundle in `dir` against the checksums of its `info` (from its `trained.json`):
/// the description itself when it records its own, then every model file; nothing for a
/// bundle without checksums. An error names the first file that differs or has no checksum,
/// or an entry for a file the bundle has not.
fn verify(dir: &Path, info: &TrainedInfo) -> Result<(), ModelError> {
    let Some(checksums) = &info.checksums else {
        return Ok(());
    };
    let description = dir.join(TRAINED_FILE);
    if let Some(recorded) = checksums.get(TRAINED_FILE) {
        let actual = description_checksum(info);
        if &actual != recorded {
            return Err(ModelError::ConfigFile {
                path: description,
                message: format!(
                    "its fields' checksum is {actual}, it records {recorded}: the file is \
                     damaged or was edited (retrain, or copy the bundle again)"
                ),
            });
        }
    }
    let files = model_files(info.method);
    for file in &files {
        let path = dir.join(file);
        let Some(recorded) = checksums.get(file) else {
            return Err(ModelError::ConfigFile {
                path: description,
                message: format!("no checksum of `{file}`; the file is damaged or was edited"),
            });
        };
        let actual = checksum(&path)?;
        if &actual != recorded {
            return Err(ModelError::ConfigFile {
                path,
                message: format!(
                    "its checksum is {actual}, trained.json records {recorded}: the file is \
                     damaged (retrain, or copy the bundle again)"
                ),
            });
        }
    }
    if let Some(other) = checksums
        .keys()
        .find(|key| key.as_str() != TRAINED_FILE && !files.contains(key))
    {
        return Err(ModelError::ConfigFile {
            path: description,
            message: format!(
                "a checksum of `{other}`, which is no file of a {} bundle; the file is damaged \
                 or was edited",
                info.method.name()
            ),
        });
    }
    Ok(())
}
