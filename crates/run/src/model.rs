//! Finding and loading a trained model: a model directory (`model.json` + `model.bpk`, as
//! `stalefusion train` writes at the end), a trainer checkpoint (`state.json`; the config is
//! the run's `model.json` two levels up), or a run directory (its final model, else its
//! latest checkpoint).

use std::path::{Path, PathBuf};

use burn::prelude::*;
use stalefusion_data::SampleConfig;
use stalefusion_detector::{Detector, DetectorConfig, io};

use crate::error::RunError;

/// The final model's directory inside a run directory.
pub const FINAL_MODEL_DIR: &str = "model";

/// What a `--checkpoint` path points at.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    /// A model directory written by [`io::save`].
    Model(PathBuf),
    /// A trainer checkpoint and the run's model config file.
    Checkpoint {
        /// The checkpoint directory.
        dir: PathBuf,
        /// The run's `model.json`.
        config: PathBuf,
    },
}

impl ModelSource {
    /// The run directory the model belongs to: the parent of a run's final `model/`, the run
    /// of a checkpoint; `None` for a model directory of its own.
    pub fn run_dir(&self) -> Option<PathBuf> {
        match self {
            ModelSource::Model(dir) => dir
                .file_name()
                .is_some_and(|n| n == FINAL_MODEL_DIR)
                .then(|| dir.parent().map(Path::to_path_buf))
                .flatten(),
            ModelSource::Checkpoint { config, .. } => config.parent().map(Path::to_path_buf),
        }
    }
}

impl ModelSource {
    /// The sample assembly the model was trained with: `data.sample` of the `run.toml` of its
    /// run (or beside a model directory of its own), so that inference feeds it the same
    /// features, image size and pillars; `None` when there is no such file. Keys the file
    /// predates take their defaults.
    pub fn trained_sample_config(&self) -> Result<Option<SampleConfig>, RunError> {
        let path = match self {
            ModelSource::Model(dir) => self.run_dir().unwrap_or_else(|| dir.clone()),
            ModelSource::Checkpoint { .. } => match self.run_dir() {
                Some(dir) => dir,
                None => return Ok(None),
            },
        }
        .join("run.toml");
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(None);
        };
        let value: toml::Value = toml::from_str(&text).map_err(|source| RunError::RunFile {
            path: path.clone(),
            source,
        })?;
        let Some(sample) = value.get("data").and_then(|d| d.get("sample")) else {
            return Ok(Some(SampleConfig::default()));
        };
        sample
            .clone()
            .try_into()
            .map(Some)
            .map_err(|e: toml::de::Error| RunError::Invalid {
                path,
                reason: format!("data.sample: {e}"),
            })
    }
}

/// Works out what `path` is (see the [module docs](self)).
pub fn locate(path: &Path) -> Result<ModelSource, RunError> {
    if path.join(io::CONFIG_FILE).is_file() && path.join(io::WEIGHTS_FILE).is_file() {
        return Ok(ModelSource::Model(path.to_path_buf()));
    }
    if path.join("state.json").is_file() {
        let run = path
            .parent()
            .and_then(Path::parent)
            .ok_or_else(|| RunError::NotAModel {
                path: path.to_path_buf(),
                reason: "a checkpoint outside a run directory".into(),
            })?;
        return Ok(ModelSource::Checkpoint {
            dir: path.to_path_buf(),
            config: run.join(io::CONFIG_FILE),
        });
    }
    let final_model = path.join(FINAL_MODEL_DIR);
    if final_model.join(io::CONFIG_FILE).is_file() {
        return Ok(ModelSource::Model(final_model));
    }
    if let Some(latest) = stalefusion_train::checkpoint::latest(path) {
        return locate(&latest);
    }
    Err(RunError::NotAModel {
        path: path.to_path_buf(),
        reason: format!(
            "neither a model directory ({} + {}), a checkpoint (state.json) nor a run \
             directory with a model or checkpoints",
            io::CONFIG_FILE,
            io::WEIGHTS_FILE
        ),
    })
}

/// Loads the model at `path` (see [`locate`]) onto `device`.
pub fn load(path: &Path, device: &Device) -> Result<(Detector, DetectorConfig), RunError> {
    match locate(path)? {
        ModelSource::Model(dir) => Ok(io::load(&dir, None, device)?),
        ModelSource::Checkpoint { dir, config } => {
            let cfg = io::load_config(config.parent().unwrap_or(Path::new(".")))?;
            let model = stalefusion_train::checkpoint::load_model(&dir, cfg.init(device))?;
            Ok((model, cfg))
        }
    }
}

/// The backend named in a run config, as a plain device: `flex` (the CPU backend),
/// `ndarray`, `wgpu` (the default adapter), `wgpu:N` (discrete GPU N), `wgpu:cpu` (a software
/// adapter such as Mesa's llvmpipe), `cuda` / `cuda:N`. Backends other than flex need a build
/// with their feature.
pub fn device(name: &str) -> Result<Device, RunError> {
    let (base, index) = name
        .split_once(':')
        .map_or((name, None), |(b, i)| (b, Some(i)));
    let parse_index = |i: Option<&str>| -> Result<usize, RunError> {
        i.map_or(Ok(0), |i| {
            i.parse()
                .map_err(|_| RunError::Device(format!("device {name:?}: {i:?} is not an index")))
        })
    };
    // Only the GPU backends take an index; without them these are unused.
    let _ = (&parse_index, index);
    match base {
        // The CPU backend has one device; naming it twice is allowed (it exercises the
        // data-parallel path).
        "flex" => Ok(Device::flex()),
        // Deprecated upstream in favour of flex; kept here for comparison figures.
        #[cfg(feature = "ndarray")]
        #[allow(deprecated)]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(match index {
            None => burn::tensor::DeviceKind::DefaultDevice,
            Some("cpu") => burn::tensor::DeviceKind::Cpu,
            Some(_) => burn::tensor::DeviceKind::DiscreteGpu(parse_index(index)?),
        })),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(parse_index(index)?)),
        // (Backends built in are matched above.)
        #[allow(unreachable_patterns)]
        "ndarray" | "wgpu" | "cuda" => Err(RunError::Device(format!(
            "device {name:?} is not in this build; rebuild with `--features {name}` or use \"flex\""
        ))),
        other => Err(RunError::Device(format!(
            "unknown device {other:?}: expected \"flex\", \"ndarray\", \"wgpu\" or \"cuda\""
        ))),
    }
}
