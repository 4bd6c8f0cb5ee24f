//! [`TrainedModel`]: a trained `G` (and `V` for LILAD) with its state scale, as a directory.
//!
//! ```text
//! DIR/trained.json    format, method, system, beta, steps, state scale, checksums
//! DIR/dynamics/       G (config.json + model.bpk)
//! DIR/lyapunov/       V (LILAD only)
//! ```
//!
//! `trained.json` records the CRC-32 of each of the other four (two for ICL) files, and of its
//! own fields, and loading checks them: a damaged weights file, or a damaged or edited `beta`
//! or scale, is an error naming the file, not another model. The files read are those four,
//! by fixed names under `DIR`, each read once: the bytes checked are the bytes parsed, and
//! nothing in the JSON names a path.
//!
//! `format` ([`BUNDLE_FORMAT`]) tells a bundle that must carry every checksum from one that
//! need not: a bundle with a `format` and a checksum missing is an error; one without
//! `format` loads with what it records checked, and [`TrainedModel::unchecked`] names what it
//! could not check, for the caller to warn of.
//!
//! The bundle is what inference needs: the trainer writes it, certification and prediction read
//! it, and neither of those depends on training. The models work in scaled coordinates
//! `z = x / s`; [`TrainedModel::scale`] converts.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use lilad_dataset::StateScale;
use lilad_icl_transformer::{
    CONFIG_FILE, InContextTransformer, ModelError, SavedModel, WEIGHTS_FILE,
};
use lilad_tensor::Device;
use serde::{Deserialize, Serialize};

use crate::LyapunovModel;

/// File holding a trained model's description.
pub const TRAINED_FILE: &str = "trained.json";
/// Sub-directory holding `G`.
pub const DYNAMICS_DIR: &str = "dynamics";
/// Sub-directory holding `V`.
pub const LYAPUNOV_DIR: &str = "lyapunov";
/// The format of the bundles [`TrainedModel::save`] writes, recorded in `trained.json` as
/// `format`: a bundle of this format records the checksum of every model file and of
/// `trained.json`'s own fields, and loading requires them all. A later format that changes
/// what a bundle holds gets the next number; a reader refuses formats newer than its own.
pub const BUNDLE_FORMAT: u64 = 1;
/// The key of the format in `trained.json`, beside [`TrainedInfo`]'s fields.
const FORMAT_KEY: &str = "format";
/// What [`TrainedModel::unchecked`] says of a bundle that records no checksums.
const NO_CHECKSUMS: &str = "the bundle records no checksums (saved before bundles carried \
    them): its model files and trained.json load unchecked; retrain it to have them checked";
/// What [`TrainedModel::unchecked`] says of a bundle whose `trained.json` has no checksum of its
/// own fields.
const NO_OWN_CHECKSUM: &str = "trained.json records no checksum of its own fields (saved \
    before bundles carried one): its beta, scale and other fields load unchecked; retrain the \
    model to have them checked";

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
    /// The step of its schedule the run ended at: every step LILAD ran (`G`'s and `V`'s), and
    /// for an ICL on LILAD's schedule (the matched ICL) the position in that schedule, the
    /// `V` steps it skips counted (2500 where it ran 1000 steps of `G`).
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
    /// fields and its `format` (serde_json's compact form, so whitespace does not count):
    /// written by [`TrainedModel::save`], checked by [`TrainedModel::load`], all required in a
    /// bundle with a `format`. `None` in a bundle without a `format` that carries none (it
    /// loads unchecked; see [`TrainedModel::unchecked`]) and in a model not yet saved; a bundle
    /// without a `format` whose checksums lack the description's own entry loads with its model
    /// files checked.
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

    /// What [`load`](Self::load) could not check, as a sentence naming the missing check for
    /// the caller to show as a warning: `None` when every model file and `trained.json`'s own
    /// fields were checked (every bundle of a [`BUNDLE_FORMAT`]), a message for a bundle without a
    /// `format` that lacks a checksum, and for a model not loaded from disk.
    pub fn unchecked(&self) -> Option<&'static str> {
        match &self.info.checksums {
            None => Some(NO_CHECKSUMS),
            Some(checksums) if !checksums.contains_key(TRAINED_FILE) => Some(NO_OWN_CHECKSUM),
            Some(_) => None,
        }
    }

    /// Whether [`load`](Self::load) checked the whole bundle against its checksums: every
    /// model file and `trained.json`'s own fields ([`unchecked`](Self::unchecked) says what
    /// was not).
    pub fn checked(&self) -> bool {
        self.unchecked().is_none()
    }

    /// Saves into `dir` (created if missing), `trained.json` last, in the current
    /// [`BUNDLE_FORMAT`], with the checksums of the files written before it and of its own
    /// fields.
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
            checksums.insert(file.clone(), file_checksum(&dir.join(&file))?);
        }
        let mut info = TrainedInfo {
            checksums: Some(checksums),
            ..self.info.clone()
        };
        let own = description_checksum(Some(BUNDLE_FORMAT), &info);
        if let Some(checksums) = &mut info.checksums {
            checksums.insert(TRAINED_FILE.to_owned(), own);
        }
        let path = dir.join(TRAINED_FILE);
        let json = serde_json::to_string_pretty(&Described {
            format: Some(BUNDLE_FORMAT),
            info: &info,
        })
        .expect("always serialises");
        lilad_dataset::atomic::write_atomic(&path, json.as_bytes()).map_err(|source| {
            ModelError::Io {
                action: "writing",
                path,
                source,
            }
        })
    }

    /// Loads a model saved by [`save`](Self::save) onto `device`. Each file is read once and
    /// what is checked against the checksums is what is parsed ([`from_bytes`](Self::from_bytes)
    /// of the files read).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let path = dir.join(TRAINED_FILE);
        let json = fs::read(&path).map_err(|source| ModelError::Io {
            action: "reading (is this a trained model directory, e.g. results/quick/models/sp-lilad-<hash>/model?)",
            path: path.clone(),
            source,
        })?;
        let description = Description::parse(&path, &json)?;
        let mut files = BTreeMap::new();
        for file in model_files(description.info.method) {
            let path = dir.join(&file);
            let bytes = fs::read(&path).map_err(|source| ModelError::Io {
                action: "reading",
                path,
                source,
            })?;
            files.insert(file, bytes);
        }
        Self::from_description(dir, description, files, device)
    }

    /// Loads a bundle held in memory onto `device`: `files` maps each file's path under the
    /// bundle (`trained.json`, `dynamics/config.json`, `dynamics/model.bpk`, ...) to its bytes,
    /// and `dir` only names them in errors; nothing is read from disk. The checks are
    /// [`load`](Self::load)'s, on these bytes; other entries of `files` are not read.
    pub fn from_bytes(
        dir: &Path,
        mut files: BTreeMap<String, Vec<u8>>,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let json = take_file(dir, &mut files, TRAINED_FILE)?;
        let description = Description::parse(&dir.join(TRAINED_FILE), &json)?;
        Self::from_description(dir, description, files, device)
    }

    /// The bundle of `description` and the model files in `files`: the description and every
    /// file checked against the checksums, then the models built from those same bytes.
    fn from_description(
        dir: &Path,
        description: Description,
        mut files: BTreeMap<String, Vec<u8>>,
        device: &Device,
    ) -> Result<Self, ModelError> {
        description.check()?;
        let info = description.info;
        check_files(dir, &info, &files)?;
        let mut saved = |sub: &str| -> Result<SavedModel, ModelError> {
            Ok(SavedModel {
                dir: dir.join(sub),
                config: take_file(dir, &mut files, &format!("{sub}/{CONFIG_FILE}"))?,
                weights: take_file(dir, &mut files, &format!("{sub}/{WEIGHTS_FILE}"))?,
            })
        };
        let dynamics = InContextTransformer::from_saved(saved(DYNAMICS_DIR)?, device)?;
        let lyapunov = match info.method {
            Method::Lilad => Some(LyapunovModel::from_saved(saved(LYAPUNOV_DIR)?, device)?),
            Method::Icl => None,
        };
        check_dimensions(&dir.join(TRAINED_FILE), &info, dynamics.config().state_dim)?;
        Ok(Self {
            info,
            dynamics,
            lyapunov,
        })
    }
}

/// `trained.json` as written: the bundle's format (omitted when `None`, as a bundle without a
/// `format` reads) before the description's fields, at the top level of one object.
#[derive(Serialize)]
struct Described<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    format: Option<u64>,
    #[serde(flatten)]
    info: &'a TrainedInfo,
}

/// `trained.json` as read: its format and the description.
struct Description {
    path: PathBuf,
    format: Option<u64>,
    info: TrainedInfo,
}

impl Description {
    /// Parses the bytes of `trained.json` (at `path`, which names it in errors): one object,
    /// its `format` a positive integer no newer than [`BUNDLE_FORMAT`] when present, its other
    /// keys [`TrainedInfo`]'s fields, unknown ones refused.
    fn parse(path: &Path, json: &[u8]) -> Result<Self, ModelError> {
        let error = |message: String| ModelError::ConfigFile {
            path: path.to_owned(),
            message,
        };
        let mut fields: serde_json::Map<String, serde_json::Value> =
            serde_json::from_slice(json).map_err(|err| error(err.to_string()))?;
        let format = match fields.remove(FORMAT_KEY) {
            None => None,
            Some(value) => match value.as_u64() {
                Some(format @ 1..=BUNDLE_FORMAT) => Some(format),
                Some(format) if format > BUNDLE_FORMAT => {
                    return Err(error(format!(
                        "`{FORMAT_KEY}` is {format}, and this version of lilad reads bundles \
                         of format {BUNDLE_FORMAT} and before: upgrade lilad to load it"
                    )));
                }
                _ => {
                    return Err(error(format!(
                        "`{FORMAT_KEY}` is {value}, not a bundle format (a positive integer): \
                         the file is damaged or was edited (retrain, or copy the bundle again)"
                    )));
                }
            },
        };
        let info = serde_json::from_value(serde_json::Value::Object(fields))
            .map_err(|err| error(err.to_string()))?;
        Ok(Self {
            path: path.to_owned(),
            format,
            info,
        })
    }

    /// Checks the description against its own checksum. A bundle with a `format` must record
    /// every checksum; one without a `format` is checked against those it has.
    /// An error names `trained.json`.
    fn check(&self) -> Result<(), ModelError> {
        let error = |message: String| ModelError::ConfigFile {
            path: self.path.clone(),
            message,
        };
        let own = self.info.checksums.as_ref().map(|c| c.get(TRAINED_FILE));
        let recorded = match (self.format, own) {
            (_, Some(Some(recorded))) => recorded,
            (None, _) => return Ok(()),
            (Some(format), None) => {
                return Err(error(format!(
                    "no `checksums`, which every bundle of format {format} records: the file \
                     is damaged or was edited (retrain, or copy the bundle again)"
                )));
            }
            (Some(format), Some(None)) => {
                return Err(error(format!(
                    "no checksum of trained.json's own fields (`checksums.\"{TRAINED_FILE}\"`), \
                     which every bundle of format {format} records: the file is damaged or was \
                     edited (retrain, or copy the bundle again)"
                )));
            }
        };
        let actual = description_checksum(self.format, &self.info);
        if &actual != recorded {
            return Err(error(format!(
                "its fields' checksum is {actual}, it records {recorded}: the file is damaged \
                 or was edited (retrain, or copy the bundle again)"
            )));
        }
        Ok(())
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

/// The bytes of `file` (a path under the bundle `dir`), taken out of `files`; an error naming
/// the file when they are not there.
fn take_file(
    dir: &Path,
    files: &mut BTreeMap<String, Vec<u8>>,
    file: &str,
) -> Result<Vec<u8>, ModelError> {
    files.remove(file).ok_or_else(|| missing(dir, file))
}

/// The error of a bundle without `file` among the files it was given.
fn missing(dir: &Path, file: &str) -> ModelError {
    ModelError::Io {
        action: "reading",
        path: dir.join(file),
        source: std::io::Error::new(std::io::ErrorKind::NotFound, "not among the bundle's files"),
    }
}

/// The CRC-32 of `bytes`, as 8 hex digits.
fn checksum(bytes: &[u8]) -> String {
    format!("{:08x}", crc32fast::hash(bytes))
}

/// The CRC-32 of the file at `path`, as 8 hex digits.
fn file_checksum(path: &Path) -> Result<String, ModelError> {
    let bytes = fs::read(path).map_err(|source| ModelError::Io {
        action: "reading",
        path: path.to_owned(),
        source,
    })?;
    Ok(checksum(&bytes))
}

/// The description's own checksum: the CRC-32 of `format` and `info` without its
/// `trained.json` entry, serialised compactly as `trained.json` holds them. Serialising what was
/// parsed gives the bytes that were written (`f64`s print as their shortest round-trip form),
/// whatever the file's whitespace; without a format the bytes are those of `info` alone, the
/// bytes a bundle without a `format` checksums.
fn description_checksum(format: Option<u64>, info: &TrainedInfo) -> String {
    let mut bare = info.clone();
    if let Some(checksums) = &mut bare.checksums {
        checksums.remove(TRAINED_FILE);
    }
    let described = Described {
        format,
        info: &bare,
    };
    checksum(&serde_json::to_vec(&described).expect("always serialises"))
}

/// Checks the model files held in `files` against the checksums of `info`: nothing for a
/// bundle without checksums. An error names the first file that differs or has no checksum,
/// or an entry for a file the bundle has not.
fn check_files(
    dir: &Path,
    info: &TrainedInfo,
    files: &BTreeMap<String, Vec<u8>>,
) -> Result<(), ModelError> {
    let Some(checksums) = &info.checksums else {
        return Ok(());
    };
    let description = dir.join(TRAINED_FILE);
    let names = model_files(info.method);
    for file in &names {
        let Some(recorded) = checksums.get(file) else {
            return Err(ModelError::ConfigFile {
                path: description,
                message: format!("no checksum of `{file}`; the file is damaged or was edited"),
            });
        };
        let bytes = files.get(file).ok_or_else(|| missing(dir, file))?;
        let actual = checksum(bytes);
        if &actual != recorded {
            return Err(ModelError::ConfigFile {
                path: dir.join(file),
                message: format!(
                    "its checksum is {actual}, trained.json records {recorded}: the file is \
                     damaged (retrain, or copy the bundle again)"
                ),
            });
        }
    }
    if let Some(other) = checksums
        .keys()
        .find(|key| key.as_str() != TRAINED_FILE && !names.contains(key))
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

/// Checks that the shift and the scale `info` records (from `trained.json` at `path`) have one
/// coordinate per state coordinate of the model, `dim`.
fn check_dimensions(path: &Path, info: &TrainedInfo, dim: usize) -> Result<(), ModelError> {
    let lengths = [
        ("shift", info.shift.as_ref().map(Vec::len)),
        ("scale", Some(info.scale.scale.len())),
    ];
    for (field, length) in lengths {
        if let Some(length) = length.filter(|&length| length != dim) {
            return Err(ModelError::ConfigFile {
                path: path.to_owned(),
                message: format!(
                    "{field} has {length} coordinates but the model's states have {dim}"
                ),
            });
        }
    }
    Ok(())
}
