//! Weight I/O: a model is a directory with `model.bpk` (burnpack weights) and `model.json`
//! (the [`DetectorConfig`] it was built from), written atomically. Loading checks the config
//! first, so a checkpoint of another preset is refused with both names instead of failing
//! on a tensor shape.

use std::fs;
use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::{BurnpackStore, ModuleSnapshot, ModuleStore};

use crate::config::DetectorConfig;
use crate::error::DetectorError;
use crate::model::Detector;

/// The weights file inside a model directory.
pub const WEIGHTS_FILE: &str = "model.bpk";
/// The config file inside a model directory.
pub const CONFIG_FILE: &str = "model.json";

fn io_err(path: &Path, e: impl std::fmt::Display) -> DetectorError {
    DetectorError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// The detector's weights as burnpack bytes.
pub fn to_bytes(model: &Detector) -> Result<Vec<u8>, DetectorError> {
    let mut store = BurnpackStore::from_bytes(None);
    model.save_into(&mut store).map_err(|e| DetectorError::Io {
        path: PathBuf::from("<memory>"),
        message: format!("{e:?}"),
    })?;
    let bytes = store.get_bytes().map_err(|e| DetectorError::Io {
        path: PathBuf::from("<memory>"),
        message: format!("{e:?}"),
    })?;
    Ok(bytes.to_vec())
}

/// Writes `model` and `cfg` into the directory `dir` (created; files replaced atomically).
pub fn save(model: &Detector, cfg: &DetectorConfig, dir: &Path) -> Result<(), DetectorError> {
    fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let weights = to_bytes(model)?;
    write_atomic(dir, WEIGHTS_FILE, &weights)?;
    save_config(cfg, dir)
}

/// Writes `cfg` as the config of the model directory `dir` (replaced atomically), e.g. after
/// its score thresholds were calibrated.
pub fn save_config(cfg: &DetectorConfig, dir: &Path) -> Result<(), DetectorError> {
    let json = serde_json::to_string_pretty(cfg).map_err(|e| io_err(dir, e))?;
    write_atomic(dir, CONFIG_FILE, json.as_bytes())
}

fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), DetectorError> {
    let path = dir.join(name);
    stalefusion_logs::atomic::write_atomic(&path, bytes).map_err(|e| io_err(&path, e))
}

/// Reads the config saved in the model directory `dir`; configs saved before a field existed
/// get the value that meant what they were trained with ([`parse_config`]).
pub fn load_config(dir: &Path) -> Result<DetectorConfig, DetectorError> {
    let path = dir.join(CONFIG_FILE);
    let text = fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
    parse_config(&text).map_err(|e| io_err(&path, format!("not a model config: {e}")))
}

/// Fields added to the saved config after models were trained without them, with the value
/// that reproduces those models: `(section, field, value)`, section `""` for the top level. Burn's configs require every
/// field when read, so these are filled in before parsing.
const LEGACY_FIELDS: &[(&str, &str, &str)] = &[
    // The 3D head regressed its centre from the query state alone.
    ("head", "center3d", r#""absolute""#),
    ("head", "depth_prior_m", "40.0"),
    // Every query's depth started at the prior.
    ("head", "depth_from_points", "false"),
    // The depth map was read once, under the initial reference box.
    ("head", "depth_per_layer", "false"),
    // The depth map held the stride-8 cells only.
    ("head", "depth_fine_cells", "false"),
    // Raw point features, batch-norm statistics over every pillar row.
    ("lidar", "input_scale", "[]"),
    ("lidar", "real_point_norm", "false"),
    ("radar", "input_scale", "[]"),
    ("radar", "real_point_norm", "false"),
    // No dense auxiliary heads.
    (
        "",
        "dense",
        r#"{"fused_weight": 0.0, "camera_weight": 0.0, "hidden": 64, "depth_prior_m": 40.0}"#,
    ),
    // One score threshold for all classes.
    ("postprocess", "class_score_thresholds", "[]"),
    // No circle NMS.
    ("postprocess", "nms_radius_m", "[]"),
];

/// Parses a saved model config (`model.json`), filling in [`LEGACY_FIELDS`] that are absent.
pub fn parse_config(text: &str) -> Result<DetectorConfig, serde_json::Error> {
    let mut value: serde_json::Value = serde_json::from_str(text)?;
    for (section, field, legacy) in LEGACY_FIELDS {
        // An empty section names the top level.
        let parent = if section.is_empty() {
            Some(&mut value)
        } else {
            value.get_mut(*section)
        };
        if let Some(obj) = parent.and_then(|s| s.as_object_mut())
            && !obj.contains_key(*field)
        {
            obj.insert(field.to_string(), serde_json::from_str(legacy)?);
        }
    }
    serde_json::from_value(value)
}

/// Loads burnpack `bytes` into `model`; every tensor must be present and fit.
pub fn load_bytes(
    model: Detector,
    bytes: Vec<u8>,
    origin: &Path,
) -> Result<Detector, DetectorError> {
    let mut model = model;
    let mut store = BurnpackStore::from_bytes(Some(burn::tensor::Bytes::from_bytes_vec(bytes)));
    let result = model
        .load_from(&mut store)
        .map_err(|e| io_err(origin, format!("{e:?}")))?;
    if !result.errors.is_empty() || !result.missing.is_empty() {
        return Err(io_err(
            origin,
            format!(
                "weights do not fit the model: {} errors (first: {:?}), {} missing (first: {:?})",
                result.errors.len(),
                result.errors.first(),
                result.missing.len(),
                result.missing.first().map(|m| &m.0)
            ),
        ));
    }
    Ok(model)
}

/// What [`init_from`] loaded.
#[derive(Debug, Clone, PartialEq)]
pub struct InitReport {
    /// Tensors taken from the source.
    pub loaded: usize,
    /// Tensors of the model the source lacks (left as initialized), by name.
    pub kept: Vec<String>,
    /// Tensors of the source the model lacks (ignored), by name.
    pub unused: Vec<String>,
}

/// Initializes `model` from the model directory `dir` (e.g. a camera pre-training run's
/// `model/`): every tensor whose name exists in both (and, when `only` is not empty, starts
/// with one of its prefixes) is taken, the rest of `model` keeps its initialization. A tensor
/// of both names with another shape (or type) is an error that lists every such tensor, and
/// then nothing is loaded.
pub fn init_from(
    model: Detector,
    dir: &Path,
    only: &[String],
) -> Result<(Detector, InitReport), DetectorError> {
    let path = dir.join(WEIGHTS_FILE);
    let bytes = fs::read(&path).map_err(|e| io_err(&path, e))?;
    let mut trial = model.clone();
    let mut store = BurnpackStore::from_bytes(Some(burn::tensor::Bytes::from_bytes_vec(bytes)))
        .allow_partial(true);
    if !only.is_empty() {
        let prefixes: Vec<String> = only.iter().map(|p| regex_escape(p)).collect();
        store = store.with_regex(&format!("^({})", prefixes.join("|")));
    }
    // Shapes first, so that every mismatch is named (and nothing is applied).
    let mine: std::collections::BTreeMap<String, Vec<usize>> = trial
        .collect(None, None, false)
        .into_iter()
        .map(|t| (t.name.clone(), t.shape.to_vec()))
        .collect();
    let wanted = |name: &str| only.is_empty() || only.iter().any(|p| name.starts_with(p.as_str()));
    let theirs = store
        .get_all_tensors()
        .map_err(|e| io_err(&path, format!("{e:?}")))?;
    let mismatched: Vec<String> = theirs
        .iter()
        .filter(|(name, _)| wanted(name))
        .filter_map(|(name, t)| {
            let have = mine.get(name)?;
            let found = t.shape.to_vec();
            (*have != found)
                .then(|| format!("  {name}: the model has {have:?}, the source {found:?}"))
        })
        .collect();
    if !mismatched.is_empty() {
        return Err(io_err(
            &path,
            format!(
                "{} tensors do not fit the model, nothing loaded:\n{}",
                mismatched.len(),
                mismatched.join("\n")
            ),
        ));
    }
    let result = trial
        .load_from(&mut store)
        .map_err(|e| io_err(&path, format!("{e:?}")))?;
    if !result.errors.is_empty() {
        let list: Vec<String> = result.errors.iter().map(|e| format!("  {e}")).collect();
        return Err(io_err(
            &path,
            format!(
                "{} tensors do not fit the model, nothing loaded:\n{}",
                list.len(),
                list.join("\n")
            ),
        ));
    }
    if result.applied.is_empty() {
        return Err(io_err(
            &path,
            "no tensor of it fits the model: nothing to load",
        ));
    }
    let report = InitReport {
        loaded: result.applied.len(),
        kept: result
            .missing
            .iter()
            .map(|m| m.0.clone())
            .chain(result.skipped.iter().cloned())
            .collect(),
        unused: result.unused.clone(),
    };
    Ok((trial, report))
}

/// `text` with every regular-expression metacharacter escaped.
fn regex_escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        if "\\.+*?()|[]{}^$".contains(c) {
            out.push('\\');
        }
        out.push(c);
    }
    out
}

/// Loads the model in `dir` onto `device`. With `expected`, the saved config must equal it
/// (else [`DetectorError::WrongModel`] naming both presets); without, the saved config is
/// used. Returns the model and its config.
pub fn load(
    dir: &Path,
    expected: Option<&DetectorConfig>,
    device: &Device,
) -> Result<(Detector, DetectorConfig), DetectorError> {
    let saved = load_config(dir)?;
    if let Some(expected) = expected
        && let Some(difference) = saved.difference(expected)
    {
        return Err(DetectorError::WrongModel {
            path: dir.to_path_buf(),
            found: saved.preset.clone(),
            expected: expected.preset.clone(),
            difference,
        });
    }
    let path = dir.join(WEIGHTS_FILE);
    let bytes = fs::read(&path).map_err(|e| io_err(&path, e))?;
    let model = load_bytes(saved.init(device), bytes, &path)?;
    Ok((model, saved))
}
