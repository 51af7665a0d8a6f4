//! Checkpoints of a run directory.
//!
//! ```text
//! <out>/
//!   metrics.jsonl
//!   checkpoints/
//!     step_00000004/
//!       model.bpk              the model: Burn `ModuleRecord` (burnpack), keeps ParamIds
//!       optim_<group>.bpk      one AdamW state per parameter group (Burn `OptimizerRecord`)
//!       state.json             CheckpointState, written last
//!     .tmp.step_00000008/      a checkpoint being written (ignored, removed on the next run)
//! ```
//!
//! `step_N` holds the state after `N` completed optimizer steps. A checkpoint is written into
//! `.tmp.step_N` and renamed to `step_N` when complete, so a directory named `step_N` is
//! always whole. Both burnpack files store the tensors' bytes verbatim, so a loaded checkpoint
//! is bit-exact. The model record stores each parameter's `ParamId` and loading restores it,
//! which is what keys the optimizer state (Burn's `OptimizerRecord` is keyed by `ParamId`).

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use serde::{Deserialize, Serialize};
use std::fs;
use std::path::{Path, PathBuf};

use crate::error::TrainError;
use crate::optim::{GroupOptimizers, OptimConfig, valid_group_name};

/// Directory under the run directory holding the checkpoints.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
/// File name of the model inside a checkpoint.
pub const MODEL_FILE: &str = "model.bpk";
/// File name of the run state inside a checkpoint (written last).
pub const STATE_FILE: &str = "state.json";
/// Version of [`CheckpointState`]'s layout.
pub const FORMAT_VERSION: u32 = 1;

const STEP_PREFIX: &str = "step_";
const TMP_PREFIX: &str = ".tmp.";

/// `state.json`: everything besides the weights that a resumed run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    /// [`FORMAT_VERSION`].
    pub format: u32,
    /// Completed optimizer steps.
    pub step: u64,
    /// Total steps of the run (the schedule depends on it).
    pub total_steps: u64,
    /// The run's seed. Randomness is a pure function of `(seed, step)` (see
    /// [`crate::trainer::StepInfo`]), so no generator state is stored.
    pub seed: u64,
    /// Hash of the settings that determine the results ([`crate::trainer::config_hash`]).
    pub config_hash: String,
    /// The last losses (oldest first), which feed the divergence guard's running median.
    pub loss_history: Vec<f64>,
    /// Wall-clock seconds spent training up to this checkpoint, over all invocations.
    pub wall_s: f64,
    /// Parameter groups with an optimizer-state file `optim_<group>.bpk`.
    pub groups: Vec<String>,
}

/// The directory of the checkpoint after `step` completed steps.
pub fn checkpoint_dir(out: &Path, step: u64) -> PathBuf {
    out.join(CHECKPOINTS_DIR)
        .join(format!("{STEP_PREFIX}{step:08}"))
}

/// The optimizer-state file of `group` inside checkpoint `dir`.
pub fn optimizer_file(dir: &Path, group: &str) -> PathBuf {
    dir.join(format!("optim_{group}.bpk"))
}

/// Complete checkpoints (`step_N` directories with a `state.json`), oldest first.
pub fn list(out: &Path) -> Result<Vec<(u64, PathBuf)>, TrainError> {
    let dir = out.join(CHECKPOINTS_DIR);
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let entries = fs::read_dir(&dir).map_err(|e| TrainError::io("cannot list", &dir, e))?;
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| TrainError::io("cannot list", &dir, e))?;
        let name = entry.file_name();
        let Some(step) = name
            .to_str()
            .and_then(|n| n.strip_prefix(STEP_PREFIX))
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        let path = entry.path();
        if path.join(STATE_FILE).is_file() {
            found.push((step, path));
        }
    }
    found.sort();
    Ok(found)
}

/// The newest complete checkpoint of run directory `out`, if any (incomplete `.tmp.` directories
/// and unreadable directories are ignored).
pub fn latest(out: &Path) -> Option<PathBuf> {
    list(out).ok()?.pop().map(|(_, path)| path)
}

/// Writes a checkpoint atomically: into `.tmp.step_N`, then renamed to `step_N` (an existing
/// `step_N` is moved aside to `.tmp.old.step_N` first and removed after). Returns the checkpoint
/// directory.
pub fn save<M: Module>(
    out: &Path,
    state: &CheckpointState,
    model: &M,
    optimizers: &GroupOptimizers,
) -> Result<PathBuf, TrainError> {
    let root = out.join(CHECKPOINTS_DIR);
    fs::create_dir_all(&root).map_err(|e| TrainError::io("cannot create", &root, e))?;
    let target = checkpoint_dir(out, state.step);
    let tmp = root.join(format!("{TMP_PREFIX}{STEP_PREFIX}{:08}", state.step));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| TrainError::io("cannot remove", &tmp, e))?;
    }
    fs::create_dir(&tmp).map_err(|e| TrainError::io("cannot create", &tmp, e))?;

    let model_path = tmp.join(MODEL_FILE);
    model
        .clone()
        .into_record()
        .save(&model_path)
        .map_err(|e| TrainError::record(&model_path, e))?;
    for name in &state.groups {
        let path = optimizer_file(&tmp, name);
        let optimizer = optimizers.get(name).ok_or_else(|| TrainError::Checkpoint {
            path: tmp.clone(),
            message: format!("no optimizer for group `{name}`"),
        })?;
        optimizer
            .save(&path)
            .map_err(|e| TrainError::record(&path, e))?;
    }
    let state_path = tmp.join(STATE_FILE);
    let json = serde_json::to_string_pretty(state).map_err(|source| TrainError::Json {
        path: state_path.clone(),
        source,
    })?;
    write_synced(&state_path, json.as_bytes())?;

    // Replacing a checkpoint: move the old one aside first, so `step_N` is never half-written.
    let old = root.join(format!("{TMP_PREFIX}old.{STEP_PREFIX}{:08}", state.step));
    if target.exists() {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(|e| TrainError::io("cannot remove", &old, e))?;
        }
        fs::rename(&target, &old).map_err(|e| TrainError::io("cannot rename", &target, e))?;
    }
    fs::rename(&tmp, &target).map_err(|e| TrainError::io("cannot rename", &tmp, e))?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(|e| TrainError::io("cannot remove", &old, e))?;
    }
    Ok(target)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    use std::io::Write;
    let mut file = fs::File::create(path).map_err(|e| TrainError::io("cannot create", path, e))?;
    file.write_all(bytes)
        .and_then(|()| file.sync_all())
        .map_err(|e| TrainError::io("cannot write", path, e))
}

/// Reads `state.json` of checkpoint `dir`.
pub fn load_state(dir: &Path) -> Result<CheckpointState, TrainError> {
    let path = dir.join(STATE_FILE);
    let text = fs::read_to_string(&path).map_err(|e| TrainError::io("cannot read", &path, e))?;
    let state: CheckpointState =
        serde_json::from_str(&text).map_err(|source| TrainError::Json {
            path: path.clone(),
            source,
        })?;
    if state.format != FORMAT_VERSION {
        return Err(TrainError::Checkpoint {
            path: dir.to_path_buf(),
            message: format!(
                "format {} is not the supported {FORMAT_VERSION}",
                state.format
            ),
        });
    }
    Ok(state)
}

/// Loads the weights of checkpoint `dir` into `model` (which fixes structure and device);
/// every parameter must be present with the same shape. Parameter ids are restored.
pub fn load_model<M: Module>(dir: &Path, model: M) -> Result<M, TrainError> {
    let path = dir.join(MODEL_FILE);
    let record = ModuleRecord::load(&path).map_err(|e| TrainError::record(&path, e))?;
    model
        .try_load_record(record)
        .map_err(|e| TrainError::record(&path, e))
}

/// Loads the optimizer states of checkpoint `dir` (groups named in `state`).
pub fn load_optimizers(
    dir: &Path,
    state: &CheckpointState,
    config: &OptimConfig,
) -> Result<GroupOptimizers, TrainError> {
    let mut optimizers = GroupOptimizers::new(config);
    for name in &state.groups {
        if !valid_group_name(name) {
            return Err(TrainError::Checkpoint {
                path: dir.to_path_buf(),
                message: format!("invalid group name `{name}` in {STATE_FILE}"),
            });
        }
        let path = optimizer_file(dir, name);
        let optimizer: ModuleOptimizer = config
            .adamw()
            .load(&path)
            .map_err(|e| TrainError::record(&path, e))?;
        optimizers.insert(name.clone(), optimizer);
    }
    Ok(optimizers)
}

/// Removes all but the newest `keep_last` complete checkpoints (at least the newest one is
/// always kept) and any leftover `.tmp.` directories.
pub fn prune(out: &Path, keep_last: usize) -> Result<(), TrainError> {
    remove_incomplete(out)?;
    let all = list(out)?;
    let keep = keep_last.max(1);
    let remove = all.len().saturating_sub(keep);
    for (_, path) in all.into_iter().take(remove) {
        fs::remove_dir_all(&path).map_err(|e| TrainError::io("cannot remove", &path, e))?;
    }
    Ok(())
}

/// Removes leftover `.tmp.` directories (checkpoints whose writing was interrupted).
pub fn remove_incomplete(out: &Path) -> Result<(), TrainError> {
    let dir = out.join(CHECKPOINTS_DIR);
    if !dir.exists() {
        return Ok(());
    }
    let entries = fs::read_dir(&dir).map_err(|e| TrainError::io("cannot list", &dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| TrainError::io("cannot list", &dir, e))?;
        if entry
            .file_name()
            .to_str()
            .is_some_and(|n| n.starts_with(TMP_PREFIX))
        {
            let path = entry.path();
            fs::remove_dir_all(&path).map_err(|e| TrainError::io("cannot remove", &path, e))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(step: u64) -> CheckpointState {
        CheckpointState {
            format: FORMAT_VERSION,
            step,
            total_steps: 10,
            seed: 1,
            config_hash: "x".into(),
            loss_history: vec![1.0, 0.5],
            wall_s: 0.0,
            groups: Vec::new(),
        }
    }

    fn fake(out: &Path, name: &str, with_state: bool) {
        let dir = out.join(CHECKPOINTS_DIR).join(name);
        fs::create_dir_all(&dir).unwrap();
        if with_state {
            fs::write(
                dir.join(STATE_FILE),
                serde_json::to_string(&state(0)).unwrap(),
            )
            .unwrap();
        }
    }

    #[test]
    fn latest_ignores_incomplete_and_tmp_dirs() {
        let out = tempfile::tempdir().unwrap();
        assert_eq!(latest(out.path()), None);
        fake(out.path(), "step_00000004", true);
        fake(out.path(), "step_00000008", true);
        // A checkpoint being written (or whose writing was killed) …
        fake(out.path(), ".tmp.step_00000012", true);
        // … a step dir without state.json, and a stray file.
        fake(out.path(), "step_00000016", false);
        fs::write(out.path().join(CHECKPOINTS_DIR).join("notes.txt"), "x").unwrap();
        assert_eq!(latest(out.path()), Some(checkpoint_dir(out.path(), 8)));

        prune(out.path(), 1).unwrap();
        assert!(
            !out.path()
                .join(CHECKPOINTS_DIR)
                .join(".tmp.step_00000012")
                .exists()
        );
        let steps: Vec<u64> = list(out.path())
            .unwrap()
            .into_iter()
            .map(|(s, _)| s)
            .collect();
        assert_eq!(steps, [8]);
    }

    #[test]
    fn prune_keeps_last_n_and_always_the_newest() {
        let out = tempfile::tempdir().unwrap();
        for s in [4, 8, 12, 16] {
            fake(out.path(), &format!("step_{s:08}"), true);
        }
        prune(out.path(), 2).unwrap();
        let steps: Vec<u64> = list(out.path())
            .unwrap()
            .into_iter()
            .map(|(s, _)| s)
            .collect();
        assert_eq!(steps, [12, 16]);
        prune(out.path(), 0).unwrap();
        let steps: Vec<u64> = list(out.path())
            .unwrap()
            .into_iter()
            .map(|(s, _)| s)
            .collect();
        assert_eq!(steps, [16]);
    }

    #[test]
    fn save_replaces_an_existing_checkpoint_and_loads_bit_exactly() {
        use burn::nn::{Linear, LinearConfig};
        use burn::prelude::*;
        let device = Device::flex().autodiff();
        let out = tempfile::tempdir().unwrap();
        let config = OptimConfig::default();
        let optimizers = GroupOptimizers::new(&config);
        let a: Linear = LinearConfig::new(3, 2).init(&device);
        let b: Linear = LinearConfig::new(3, 2).init(&device);
        save(out.path(), &state(4), &a, &optimizers).unwrap();
        let dir = save(out.path(), &state(4), &b, &optimizers).unwrap();
        assert_eq!(dir, checkpoint_dir(out.path(), 4));
        let names: Vec<String> = fs::read_dir(out.path().join(CHECKPOINTS_DIR))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names, ["step_00000004"]);
        let loaded = load_model(&dir, LinearConfig::new(3, 2).init(&device)).unwrap();
        assert_eq!(loaded.weight.id, b.weight.id);
        assert_eq!(
            loaded.weight.val().into_data().as_bytes(),
            b.weight.val().into_data().as_bytes()
        );
        let e = load_model(&dir, LinearConfig::new(3, 5).init(&device))
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.bpk"), "{e}");
    }

    #[test]
    fn state_round_trips_and_errors_name_the_file() {
        let out = tempfile::tempdir().unwrap();
        let dir = out.path().join("c");
        fs::create_dir_all(&dir).unwrap();
        let s = CheckpointState {
            loss_history: vec![0.1, 1.0 / 3.0, f64::from(0.7f32)],
            ..state(4)
        };
        fs::write(dir.join(STATE_FILE), serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!(load_state(&dir).unwrap(), s);
        fs::write(dir.join(STATE_FILE), "{\"step\": 1}").unwrap();
        let e = load_state(&dir).unwrap_err().to_string();
        assert!(e.contains("state.json"), "{e}");
        let e = load_state(&out.path().join("missing"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing/state.json"), "{e}");
    }
}
