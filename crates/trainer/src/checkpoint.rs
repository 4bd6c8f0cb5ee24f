//! Atomic checkpoints of a run: models, optimiser states and the step.
//!
//! ```text
//! DIR/checkpoints/step-00000500/   dynamics/, lyapunov/, optim-dynamics.bpk, optim-lyapunov.bpk, state.json
//! DIR/checkpoints/LATEST           "step-00000500"
//! ```
//!
//! A checkpoint is written into a temporary directory, renamed into place, and only then named
//! in `LATEST` (itself written to a temporary file and renamed). A crash at any moment leaves
//! `LATEST` naming a complete checkpoint, or no `LATEST` at all. Older checkpoints are removed
//! after `LATEST` moves on.
//!
//! Nothing else needs saving for an exact resume: prompts of step `k` are a pure function of
//! `(seed, k)`, the learning rate and the phase of step `k` are functions of `k`, and burn's
//! records keep the parameter ids the optimiser states are keyed by. `state.json` adds whether
//! the `V` fit had already met its target.

use std::fs;
use std::path::{Path, PathBuf};

use burn::optim::OptimizerRecord;
use lilad_icl_transformer::InContextTransformer;
use lilad_lyapunov::LyapunovModel;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;
use crate::trainer::Trainer;
use lilad_lyapunov::{DYNAMICS_DIR, LYAPUNOV_DIR};

/// Sub-directory of a run holding its checkpoints.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
const LATEST_FILE: &str = "LATEST";
const STATE_FILE: &str = "state.json";
const OPTIM_DYNAMICS: &str = "optim-dynamics.bpk";
const OPTIM_LYAPUNOV: &str = "optim-lyapunov.bpk";

#[derive(Serialize, Deserialize)]
struct CheckpointState {
    /// The next step to run.
    step: u64,
    /// The configuration, as TOML, to refuse a resume under another one.
    config: String,
    /// Whether the `V` fit had met its target (the run is over).
    #[serde(default)]
    fit_done: bool,
}

/// Writes `contents` to `path` atomically and durably ([`lilad_dataset::atomic::write_atomic`]:
/// a temporary file in the same directory, synced, then a rename).
pub(crate) fn write_atomic(path: &Path, contents: &[u8]) -> Result<(), TrainError> {
    lilad_dataset::atomic::write_atomic(path, contents).map_err(TrainError::io("writing", path))
}

/// Replaces directory `target` by the complete directory `staged`: the old one is moved aside
/// first, so `target` is at every moment either the old directory, the new one, or (between two
/// renames) absent, never half-written. Durably: every file of `staged` is synced to the disk
/// before the renames and the directory holding `target` after them
/// ([`lilad_dataset::atomic::sync_tree`]), so a power cut cannot leave `target` naming files
/// whose data never reached the disk.
pub fn replace_dir(staged: &Path, target: &Path) -> Result<(), TrainError> {
    lilad_dataset::atomic::sync_tree(staged).map_err(TrainError::io("syncing", staged))?;
    if target.exists() {
        let old = target.with_extension("old");
        let _ = fs::remove_dir_all(&old);
        fs::rename(target, &old).map_err(TrainError::io("moving aside", target))?;
        fs::rename(staged, target).map_err(TrainError::io("renaming into", target))?;
        let _ = fs::remove_dir_all(&old);
    } else {
        fs::rename(staged, target).map_err(TrainError::io("renaming into", target))?;
    }
    lilad_dataset::atomic::sync_parent(target)
        .map_err(TrainError::io("syncing the directory of", target))
}

fn record_error(path: &Path) -> impl FnOnce(burn::store::RecordError) -> TrainError + '_ {
    move |err| TrainError::Checkpoint {
        path: path.to_owned(),
        message: format!("{err:?}"),
    }
}

impl Trainer<'_> {
    /// Writes a checkpoint of the current step under `run_dir` and returns its path.
    pub fn save_checkpoint(&self, run_dir: &Path) -> Result<PathBuf, TrainError> {
        let root = run_dir.join(CHECKPOINTS_DIR);
        fs::create_dir_all(&root).map_err(TrainError::io("creating", &root))?;
        let name = format!("step-{:08}", self.step);
        let staged = root.join(format!(".tmp-{name}"));
        let _ = fs::remove_dir_all(&staged);
        fs::create_dir_all(&staged).map_err(TrainError::io("creating", &staged))?;

        self.dynamics.save(staged.join(DYNAMICS_DIR))?;
        let path = staged.join(OPTIM_DYNAMICS);
        self.dynamics_optim
            .to_record()
            .save(&path)
            .map_err(record_error(&path))?;
        if let (Some(lyapunov), Some(optim)) = (&self.lyapunov, &self.lyapunov_optim) {
            lyapunov.save(staged.join(LYAPUNOV_DIR))?;
            let path = staged.join(OPTIM_LYAPUNOV);
            optim.to_record().save(&path).map_err(record_error(&path))?;
        }
        let state = CheckpointState {
            step: self.step,
            config: self.config.to_toml(),
            fit_done: self.fit_done,
        };
        write_atomic(
            &staged.join(STATE_FILE),
            serde_json::to_string_pretty(&state)
                .expect("always serialises")
                .as_bytes(),
        )?;

        let target = root.join(&name);
        replace_dir(&staged, &target)?;
        write_atomic(&root.join(LATEST_FILE), name.as_bytes())?;
        // Only now that LATEST names the new checkpoint may the old ones go.
        if let Ok(entries) = fs::read_dir(&root) {
            for entry in entries.flatten() {
                let file_name = entry.file_name();
                let file_name = file_name.to_string_lossy();
                if file_name.starts_with("step-") && file_name != name {
                    let _ = fs::remove_dir_all(entry.path());
                }
            }
        }
        Ok(target)
    }

    /// The latest complete checkpoint under `run_dir`, if any.
    pub fn latest_checkpoint(run_dir: &Path) -> Option<PathBuf> {
        let root = run_dir.join(CHECKPOINTS_DIR);
        let name = fs::read_to_string(root.join(LATEST_FILE)).ok()?;
        let path = root.join(name.trim());
        path.join(STATE_FILE).is_file().then_some(path)
    }

    /// Restores models, optimiser states and the step from `checkpoint`, which must have been
    /// written by a run of the same configuration.
    pub fn load_checkpoint(&mut self, checkpoint: &Path) -> Result<(), TrainError> {
        let state_path = checkpoint.join(STATE_FILE);
        let json =
            fs::read_to_string(&state_path).map_err(TrainError::io("reading", &state_path))?;
        let state: CheckpointState =
            serde_json::from_str(&json).map_err(|err| TrainError::Checkpoint {
                path: checkpoint.to_owned(),
                message: format!("unreadable state.json: {err}"),
            })?;
        if state.config != self.config.to_toml() {
            return Err(TrainError::Checkpoint {
                path: checkpoint.to_owned(),
                message: "was written by a run with another configuration; start a new run in \
                          another directory, or this one over without resuming"
                    .into(),
            });
        }
        let device = self.device.clone();
        // The checkpoint holds G, a warm start's included.
        self.needs_dynamics = false;
        self.dynamics = InContextTransformer::load(checkpoint.join(DYNAMICS_DIR), &device)?;
        let path = checkpoint.join(OPTIM_DYNAMICS);
        let record = OptimizerRecord::load(&path).map_err(record_error(&path))?;
        self.dynamics_optim = self.dynamics_optim.clone().load_record(record);
        if self.lyapunov.is_some() {
            self.lyapunov = Some(LyapunovModel::load(checkpoint.join(LYAPUNOV_DIR), &device)?);
            let path = checkpoint.join(OPTIM_LYAPUNOV);
            let record = OptimizerRecord::load(&path).map_err(record_error(&path))?;
            let optim = self
                .lyapunov_optim
                .take()
                .expect("LILAD has two optimisers");
            self.lyapunov_optim = Some(optim.load_record(record));
        }
        self.step = state.step;
        self.fit_done = state.fit_done;
        Ok(())
    }
}
