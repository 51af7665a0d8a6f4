//! A training run described by one TOML file: data sources and their train/validation split,
//! sample assembly (mode, augmentation), the model preset with overrides, the trainer and
//! the evaluation sets.
//!
//! ```toml
//! name = "augmented"
//!
//! [data]
//! val_every = 5                    # every 5th log (sorted by path) is validation
//! calib_every = 8                  # every 8th of the others calibrates the thresholds
//! batch_size = 4
//! [[data.sim]]                     # simulated data: generated on first use
//! config = "configs/sim/default.toml"
//! dir = "out/sim/default"
//! [data.sample.mode]               # how training samples are assembled
//! kind = "augmented"
//! p_s = 0.5
//! t_j = 0.1
//!
//! [model]
//! preset = "small"                 # tiny | small | paper | path to a model TOML
//! [model.override.head]            # any key of the preset, replaced
//! num_queries = 50
//!
//! [train]                          # the trainer (steps, checkpoints, optimizer, seed)
//! steps = 2000
//! seed = 1
//!
//! [eval]
//! sets = ["synchronized", "camera-stale-100ms"]
//! ```
//!
//! Relative paths are taken from the current directory (run the commands from the
//! repository root, as the README does).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use stalefusion_data::{LoaderConfig, Mode, Reference, SampleConfig};
use stalefusion_detector::ModelConfig;
use stalefusion_eval::MatchCriterion;
use stalefusion_fusion::Modality;

use stalefusion_train::TrainerConfig;

use crate::error::RunError;
use crate::policy::Policy;

/// A simulated data source: the simulator config and the directory of its logs (simulated
/// there first if it holds no logs yet).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSource {
    /// Simulator config (TOML).
    pub config: PathBuf,
    /// Where the logs are (or will be) written.
    pub dir: PathBuf,
    /// Override of the config's number of segments.
    #[serde(default)]
    pub segments: Option<usize>,
}

/// The `[data]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// Simulated sources.
    #[serde(default)]
    pub sim: Vec<SimSource>,
    /// Directories (or files) of recorded logs.
    #[serde(default)]
    pub logs: Vec<PathBuf>,
    /// Every `val_every`-th log (sorted by path, counting from 1) is a validation log; the
    /// rest train. With one log only, it is used for both (and a warning says so).
    #[serde(default = "default_val_every")]
    pub val_every: usize,
    /// Of the remaining logs, every `calib_every`-th (counting from 1) is a calibration log:
    /// not trained on, used by `stalefusion calibrate` to choose the per-class score
    /// thresholds, so that nothing is chosen on the validation logs. 0: no calibration logs.
    #[serde(default)]
    pub calib_every: usize,
    /// Assembly of training samples (mode, augmentation, dt feature, pillars, ignore rule).
    #[serde(default)]
    pub sample: SampleConfig,
    /// Samples per training step.
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
    /// Loader threads assembling samples ahead of training.
    #[serde(default = "default_workers")]
    pub workers: usize,
}

fn default_val_every() -> usize {
    5
}
fn default_batch_size() -> usize {
    4
}
fn default_workers() -> usize {
    2
}
fn default_device() -> String {
    "flex".into()
}

/// The `[model]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// A built-in preset (`tiny`, `small`, `paper`) or a path to a model TOML.
    pub preset: String,
    /// Keys replacing the preset's (same layout as the model TOML).
    #[serde(default, rename = "override")]
    pub overrides: toml::Table,
    /// Start from the weights of this model: a finished run's directory (its `model/`) or a
    /// model directory, e.g. a camera pre-training. Every tensor of the same name is taken
    /// (the rest keeps its initialization); one of another shape is an error listing all of
    /// them. Only a fresh run loads it; a resumed run continues from its checkpoint.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// With `init_from`: take only the tensors whose name starts with one of these (e.g.
    /// `["backbone", "dense_camera"]` after a camera pre-training); empty: all.
    #[serde(default)]
    pub init_only: Vec<String>,
}

/// The `[eval]` table: what `stalefusion eval` measures by default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSection {
    /// Validation sets by name (see [`EvalSet::parse`]).
    #[serde(default = "default_sets")]
    pub sets: Vec<String>,
    /// The matching rule.
    #[serde(default)]
    pub criterion: MatchCriterion,
    /// Score threshold of precision, recall and F1.
    #[serde(default = "default_threshold")]
    pub score_threshold: f32,
    /// At most this many samples per set, evenly spread over the validation logs.
    #[serde(default = "default_max_samples")]
    pub max_samples: usize,
    /// Samples per forward pass.
    #[serde(default = "default_eval_batch")]
    pub batch_size: usize,
}

fn default_sets() -> Vec<String> {
    [
        "synchronized",
        "camera-stale-100ms",
        "lidar-stale-100ms",
        "radar-stale-100ms",
        "camera-dropout",
        "on-vehicle",
    ]
    .map(String::from)
    .to_vec()
}
fn default_threshold() -> f32 {
    0.3
}
fn default_max_samples() -> usize {
    400
}
fn default_eval_batch() -> usize {
    4
}

impl Default for EvalSection {
    fn default() -> Self {
        Self {
            sets: default_sets(),
            criterion: MatchCriterion::default(),
            score_threshold: default_threshold(),
            max_samples: default_max_samples(),
            batch_size: default_eval_batch(),
        }
    }
}

/// A whole run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The model's name in tables (default: the config file's stem).
    #[serde(default)]
    pub name: Option<String>,
    /// The backend: `flex` (the default CPU backend); `ndarray`, `wgpu` and `cuda` need a
    /// build with that feature.
    #[serde(default = "default_device")]
    pub device: String,
    /// Data-parallel training: the batch of every step is split over these devices (the
    /// first holds the model), e.g. `["cuda:0", "cuda:1"]`; empty: `device` alone.
    #[serde(default)]
    pub devices: Vec<String>,
    /// What the run trains: the whole detector, or the camera pre-training stage.
    #[serde(default)]
    pub stage: Stage,
    /// Data.
    pub data: DataSection,
    /// Model.
    pub model: ModelSection,
    /// The trainer: steps, checkpoints, seed, optimizer.
    pub train: TrainerConfig,
    /// Evaluation.
    #[serde(default)]
    pub eval: EvalSection,
}

/// A training stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The whole detector on its losses.
    #[default]
    Detector,
    /// Camera pre-training: the image backbone and the dense camera head alone, on the
    /// images (LiDAR and radar are not read by the loss). A later run takes the weights with
    /// `[model] init_from` (and `init_only = ["backbone", "dense_camera"]`).
    Camera,
}

/// Sets `dotted.key` in `table`, creating tables on the way; a number selects an array
/// element (`data.sim.0.segments`).
fn set_dotted(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err("empty key".into());
    }
    let mut at = table
        .entry(parts[0].to_string())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    for part in &parts[1..] {
        at = match at {
            toml::Value::Table(t) => t
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new())),
            toml::Value::Array(a) => {
                let i: usize = part
                    .parse()
                    .map_err(|_| format!("{part:?} is not an index of an array"))?;
                let len = a.len();
                a.get_mut(i)
                    .ok_or_else(|| format!("index {i} is out of range (the array has {len})"))?
            }
            _ => return Err(format!("cannot set {part:?} inside a value")),
        };
    }
    *at = value;
    Ok(())
}

/// Replaces the keys of `base` found in `over`, recursively through tables; a table that
/// names another variant (its `kind` or `type` tag differs, e.g. `[data.sample.mode]`) is
/// replaced whole, since the old variant's fields mean nothing to the new one.
fn merge(base: &mut toml::Table, over: &toml::Table) {
    let retagged = |b: &toml::Table, o: &toml::Table| {
        ["kind", "type"]
            .iter()
            .any(|tag| o.get(*tag).is_some_and(|t| b.get(*tag) != Some(t)))
    };
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) if !retagged(b, o) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// The files of a run TOML's `base = "<file>"` chain with their tables, the deepest base
/// first and the named file last (a base's path is relative to the file naming it).
fn base_chain(path: &Path) -> Result<Vec<(PathBuf, toml::Table)>, RunError> {
    let mut chain: Vec<(PathBuf, toml::Table)> = Vec::new();
    let mut next = Some(path.to_path_buf());
    while let Some(file) = next.take() {
        if chain.iter().any(|(c, _)| same_file(c, &file)) {
            let names: Vec<String> = chain.iter().map(|(c, _)| c.display().to_string()).collect();
            return Err(RunError::Invalid {
                path: path.to_path_buf(),
                reason: format!(
                    "`base` makes a cycle: {} -> {}",
                    names.join(" -> "),
                    file.display()
                ),
            });
        }
        let mut table: toml::Table = stalefusion_config::load(&file)?;
        match table.remove("base") {
            None => {}
            Some(toml::Value::String(b)) => {
                next = Some(file.parent().unwrap_or(Path::new("")).join(b));
            }
            Some(other) => {
                return Err(RunError::Invalid {
                    path: file,
                    reason: format!("key `base`: a file name (string) expected, got {other}"),
                });
            }
        }
        chain.push((file, table));
    }
    chain.reverse();
    Ok(chain)
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

/// Whether the dotted `key` (`data.sim[0].config`, as config errors name it) is written in
/// `table`.
fn has_key(table: &toml::Table, key: &str) -> bool {
    let mut at: Option<&toml::Value> = None;
    for part in key.split('.') {
        let (name, indices) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        let found = match at {
            None => table.get(name),
            Some(toml::Value::Table(t)) => t.get(name),
            Some(_) => None,
        };
        let Some(mut v) = found else {
            return false;
        };
        for ix in indices.split(['[', ']']).filter(|x| !x.is_empty()) {
            match (v, ix.parse::<usize>()) {
                (toml::Value::Array(a), Ok(i)) if i < a.len() => v = &a[i],
                _ => return false,
            }
        }
        at = Some(v);
    }
    true
}

impl RunConfig {
    /// Reads a run TOML; unknown keys are errors naming the key, the line and the file. A
    /// file may start from another with `base = "<file>"` (relative to it) and list only
    /// what differs; an error then names the file whose key it is.
    pub fn load(path: &Path) -> Result<Self, RunError> {
        let chain = base_chain(path)?;
        let mut cfg: RunConfig = if chain.len() == 1 {
            // No base: parse the file itself, so errors carry its lines and columns.
            stalefusion_config::load(path)?
        } else {
            let mut table = toml::Table::new();
            for (_, t) in &chain {
                merge(&mut table, t);
            }
            let text = toml::to_string(&table).map_err(|source| RunError::Toml {
                path: path.to_path_buf(),
                source,
            })?;
            stalefusion_config::from_str(&text, path).map_err(|e| match e {
                // Lines of the merged text would mislead: name the file that wrote the key.
                stalefusion_config::ConfigError::Invalid { key, message, .. } => {
                    let owner = chain
                        .iter()
                        .rev()
                        .find(|(_, t)| has_key(t, &key))
                        .map_or(path, |(f, _)| f.as_path());
                    let role = if owner == path {
                        let bases: Vec<String> = chain[..chain.len() - 1]
                            .iter()
                            .map(|(f, _)| f.display().to_string())
                            .collect();
                        format!("over its base {}", bases.join(", "))
                    } else {
                        format!("a base of {}", path.display())
                    };
                    RunError::Key {
                        path: owner.to_path_buf(),
                        role,
                        key,
                        message,
                    }
                }
                other => RunError::ConfigFile(other),
            })?
        };
        // A name is the file's own: a base's name is not inherited.
        if chain.last().is_some_and(|(_, t)| !t.contains_key("name")) {
            cfg.name = None;
        }
        if cfg.name.is_none() {
            cfg.name = path.file_stem().map(|s| s.to_string_lossy().into_owned());
        }
        cfg.validate().map_err(|reason| RunError::Invalid {
            path: path.to_path_buf(),
            reason,
        })?;
        Ok(cfg)
    }

    /// [`load`](Self::load), then `overrides` applied: `(dotted.key, TOML value)` pairs such
    /// as `("data.sample.mode.p_s", "0.05")` or `("name", "\"ps-0.05\"")` (a bare word that
    /// is not a TOML value is taken as a string).
    pub fn load_with(path: &Path, overrides: &[(String, String)]) -> Result<Self, RunError> {
        let cfg = Self::load(path)?;
        if overrides.is_empty() {
            return Ok(cfg);
        }
        let mut table = toml::Table::try_from(&cfg).map_err(|source| RunError::Toml {
            path: path.to_path_buf(),
            source,
        })?;
        for (key, value) in overrides {
            let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.clone()));
            set_dotted(&mut table, key, parsed).map_err(|m| RunError::Invalid {
                path: path.to_path_buf(),
                reason: format!("--set {key}={value}: {m}"),
            })?;
        }
        let origin = PathBuf::from(format!("{} (with --set)", path.display()));
        let text = toml::to_string(&table).map_err(|source| RunError::Toml {
            path: origin.clone(),
            source,
        })?;
        let cfg: RunConfig = stalefusion_config::from_str(&text, &origin)?;
        cfg.validate().map_err(|reason| RunError::Invalid {
            path: origin,
            reason,
        })?;
        Ok(cfg)
    }

    /// The model's name in tables.
    pub fn name(&self) -> &str {
        self.name.as_deref().unwrap_or("model")
    }

    /// Checks values the types cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.data.sim.is_empty() && self.data.logs.is_empty() {
            return Err("data: give at least one [[data.sim]] source or a data.logs path".into());
        }
        if self.data.val_every < 2 {
            return Err(format!(
                "data.val_every must be >= 2 (1 would leave nothing to train on), got {}",
                self.data.val_every
            ));
        }
        self.data
            .sample
            .validate()
            .map_err(|m| format!("data.sample.{m}"))?;
        if self.data.batch_size == 0 {
            return Err("data.batch_size must be >= 1".into());
        }
        if self.devices.len() > self.data.batch_size {
            return Err(format!(
                "devices: {} devices but data.batch_size is {}; every device needs a sample",
                self.devices.len(),
                self.data.batch_size
            ));
        }
        self.train.validate().map_err(|m| format!("train.{m}"))?;
        for set in &self.eval.sets {
            EvalSet::parse(set).map_err(|m| format!("eval.sets: {m}"))?;
        }
        if self.eval.batch_size == 0 {
            return Err("eval.batch_size must be >= 1".into());
        }
        Ok(())
    }

    /// The model description: the preset with `[model.override]` applied.
    pub fn model_config(&self) -> Result<ModelConfig, RunError> {
        let base = ModelConfig::preset_or_file(&self.model.preset)?;
        if self.model.overrides.is_empty() {
            return Ok(base);
        }
        let mut table = toml::Table::try_from(&base).map_err(|source| RunError::Toml {
            path: PathBuf::from(format!("model preset {}", self.model.preset)),
            source,
        })?;
        merge(&mut table, &self.model.overrides);
        let text = toml::to_string(&table).map_err(|source| RunError::Toml {
            path: PathBuf::from("[model.override]"),
            source,
        })?;
        Ok(stalefusion_config::from_str(
            &text,
            Path::new("[model.override]"),
        )?)
    }

    /// The training devices: `devices`, or `device` alone (plain devices; wrap with
    /// `autodiff()` to train).
    pub fn training_devices(&self) -> Result<Vec<burn::prelude::Device>, RunError> {
        if self.devices.is_empty() {
            return Ok(vec![crate::model::device(&self.device)?]);
        }
        self.devices
            .iter()
            .map(|d| crate::model::device(d))
            .collect()
    }

    /// Loader settings for training.
    pub fn loader(&self) -> LoaderConfig {
        LoaderConfig {
            batch_size: self.data.batch_size,
            shuffle: true,
            seed: self.train.seed,
            workers: self.data.workers,
            drop_last: true,
            ..LoaderConfig::default()
        }
    }
}

/// A validation set: an assembly mode and, at inference, the modalities dropped.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalSet {
    /// The set's name as written in configs and tables.
    pub name: String,
    /// How its samples are assembled.
    pub mode: Mode,
    /// The modalities dropped at inference (`<modality>-dropout` sets; LiDAR and radar for
    /// `camera-only`).
    pub drop: Vec<Modality>,
    /// The reference convention, where the name gives one (`@on-time`, `@capture`); else the
    /// run's `data.sample.reference`.
    pub reference: Option<Reference>,
    /// A policy for stale data applied to every sample (`+consume`, `+drop`, `+drop-camera`,
    /// `+threshold-<ms>ms`): the modality it drops is dropped at inference, on top of `drop`.
    pub policy: Option<Policy>,
}

impl EvalSet {
    /// Parses a set name: `synchronized`, `camera-stale-<ms>ms`, `lidar-stale-<ms>ms`,
    /// `radar-stale-<ms>ms`, `on-vehicle`, `camera-dropout` / `lidar-dropout` /
    /// `radar-dropout` (synchronized samples, that modality dropped at inference) or
    /// `camera-only` (synchronized samples, LiDAR and radar dropped), optionally followed by
    /// `+<policy>` to apply a policy for stale data to each sample (`on-vehicle+consume`,
    /// `on-vehicle+drop`, `on-vehicle+threshold-150ms`; [`Policy`]) and by `@on-time` or
    /// `@capture` to assemble it under that reference convention (`camera-stale-100ms@capture`).
    pub fn parse(full: &str) -> Result<Self, String> {
        let (name, reference) = match full.split_once('@') {
            Some((name, r)) => (name, Some(Reference::from_name(r)?)),
            None => (full, None),
        };
        let (name, policy) = match name.split_once('+') {
            Some((name, p)) => (name, Some(parse_policy(p)?)),
            None => (name, None),
        };
        let drop = match name {
            "camera-dropout" => vec![Modality::Camera],
            "lidar-dropout" => vec![Modality::Lidar],
            "radar-dropout" => vec![Modality::Radar],
            "camera-only" => vec![Modality::Lidar, Modality::Radar],
            _ => vec![],
        };
        let mode = if !drop.is_empty() {
            Mode::Synchronized
        } else {
            Mode::from_name(name, &Mode::Synchronized)?
        };
        if matches!(mode, Mode::Augmented { .. }) {
            return Err(format!(
                "{name:?} is a training mode, not an evaluation set"
            ));
        }
        Ok(Self {
            name: full.to_string(),
            mode,
            drop,
            reference,
            policy,
        })
    }
}

/// `consume`, `drop`, `drop-<modality>` or `threshold-<ms>ms`.
fn parse_policy(name: &str) -> Result<Policy, String> {
    if let Some(ms) = name
        .strip_prefix("threshold-")
        .and_then(|r| r.strip_suffix("ms"))
    {
        let ms: f64 = ms
            .parse()
            .map_err(|_| format!("policy {name:?}: {ms:?} is not a number of milliseconds"))?;
        return Policy::from_name("threshold", ms / 1000.0);
    }
    match name {
        "threshold" => Err(format!(
            "policy {name:?}: give the threshold, e.g. threshold-150ms"
        )),
        _ => Policy::from_name(name, 0.0)
            .map_err(|_| format!("unknown policy {name:?}: expected consume, drop, drop-<modality> or threshold-<ms>ms")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RUN: &str = r#"
name = "t"
[data]
[[data.sim]]
config = "configs/sim/tiny.toml"
dir = "out/sim/tiny"
[data.sample.mode]
kind = "augmented"
p_s = 0.0125
[model]
preset = "tiny"
[model.override.head]
num_queries = 12
[train]
steps = 10
"#;

    fn write(text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("run.toml");
        std::fs::write(&path, text).expect("write");
        (dir, path)
    }

    #[test]
    fn a_run_config_inherits_its_base_and_errors_name_the_file_of_the_key() {
        let (dir, base) = write(RUN);
        let child = dir.path().join("child.toml");
        std::fs::write(
            &child,
            "base = \"run.toml\"\nname = \"child\"\n[data.sample.mode]\nkind = \"synchronized\"\n",
        )
        .expect("write");
        let parent = RunConfig::load(&base).expect("base");
        assert!(matches!(parent.data.sample.mode, Mode::Augmented { .. }));
        // Another mode replaces the base's mode table whole (its p_s would be unknown here).
        let cfg = RunConfig::load(&child).expect("child");
        assert_eq!(cfg.name(), "child");
        assert_eq!(cfg.data.sample.mode, Mode::Synchronized);
        // Everything else is the base's.
        assert_eq!(cfg.model, parent.model);
        assert_eq!(cfg.train, parent.train);
        assert_eq!(cfg.data.sim, parent.data.sim);
        // A grandchild in another directory: its base is relative to itself.
        let sub = dir.path().join("sub");
        std::fs::create_dir(&sub).expect("mkdir");
        let grand = sub.join("grand.toml");
        std::fs::write(&grand, "base = \"../child.toml\"\n[data]\nbatch_size = 3\n")
            .expect("write");
        let g = RunConfig::load(&grand).expect("grandchild");
        assert_eq!((g.name(), g.data.batch_size), ("grand", 3));
        assert_eq!(g.data.sample.mode, Mode::Synchronized);
        // A wrong key names the file that wrote it.
        std::fs::write(&grand, "base = \"../child.toml\"\n[data]\nbatch = 3\n").expect("write");
        let e = RunConfig::load(&grand).unwrap_err().to_string();
        assert!(e.contains("batch") && e.contains("grand.toml"), "{e}");
        std::fs::write(&grand, "base = \"../child.toml\"\n").expect("write");
        std::fs::write(
            &child,
            "base = \"run.toml\"\n[data.sample.mode]\nkind = \"augmented\"\np_ss = 1.0\n",
        )
        .expect("write");
        let e = RunConfig::load(&grand).unwrap_err().to_string();
        assert!(
            e.contains("p_ss") && e.contains("child.toml") && e.contains("a base of"),
            "{e}"
        );
        // A missing base and a cycle are errors naming the files.
        std::fs::write(&child, "base = \"nope.toml\"\n").expect("write");
        let e = RunConfig::load(&child).unwrap_err().to_string();
        assert!(e.contains("nope.toml"), "{e}");
        std::fs::write(&child, "base = \"sub/grand.toml\"\n").expect("write");
        let e = RunConfig::load(&grand).unwrap_err().to_string();
        assert!(e.contains("cycle") && e.contains("grand.toml"), "{e}");
        std::fs::write(&child, "base = 3\n").expect("write");
        let e = RunConfig::load(&child).unwrap_err().to_string();
        assert!(e.contains("base") && e.contains("child.toml"), "{e}");
    }

    #[test]
    fn every_shipped_run_config_loads_and_the_augmented_one_differs_in_its_mode_only() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).expect("configs/train") {
            let path = entry.expect("entry").path();
            if path.extension().is_some_and(|x| x == "toml") {
                RunConfig::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 5, "{n} run configs");
        let base = RunConfig::load(&dir.join("small-baseline.toml")).expect("baseline");
        let aug = RunConfig::load(&dir.join("small-augmented.toml")).expect("augmented");
        assert!(matches!(aug.data.sample.mode, Mode::Augmented { p_s, .. } if p_s == 0.0125));
        assert_eq!(aug.name(), "augmented");
        let same_but_mode = RunConfig {
            name: aug.name.clone(),
            data: DataSection {
                sample: SampleConfig {
                    mode: aug.data.sample.mode,
                    ..base.data.sample.clone()
                },
                ..base.data.clone()
            },
            ..base.clone()
        };
        assert_eq!(aug, same_but_mode);
    }

    #[test]
    fn a_run_config_loads_with_overrides_and_model_overrides() {
        let (_dir, path) = write(RUN);
        let cfg = RunConfig::load_with(
            &path,
            &[
                ("data.sample.mode.p_s".into(), "0.2".into()),
                ("name".into(), "ps-0.2".into()),
                ("train.steps".into(), "30".into()),
                ("data.sim.0.segments".into(), "3".into()),
            ],
        )
        .expect("load");
        assert_eq!(cfg.name(), "ps-0.2");
        assert_eq!(cfg.train.steps, 30);
        assert_eq!(cfg.data.sim[0].segments, Some(3));
        assert!(matches!(cfg.data.sample.mode, Mode::Augmented { p_s, .. } if p_s == 0.2));
        let model = cfg.model_config().expect("model");
        assert_eq!(model.head.num_queries, 12);
        assert_eq!(model.preset, "tiny");
    }

    #[test]
    fn wrong_keys_name_the_key_and_the_file() {
        let (_dir, path) = write(&RUN.replace("steps = 10", "step = 10"));
        let err = RunConfig::load(&path).unwrap_err().to_string();
        assert!(err.contains("step") && err.contains("run.toml"), "{err}");
        let (_dir, path) = write(&RUN.replace("num_queries = 12", "num_query = 12"));
        let cfg = RunConfig::load(&path).expect("load");
        let err = cfg.model_config().unwrap_err().to_string();
        assert!(err.contains("num_query"), "{err}");
        let (_dir, path) = write(RUN);
        let err = RunConfig::load_with(&path, &[("data.batch".into(), "3".into())])
            .unwrap_err()
            .to_string();
        assert!(err.contains("batch") && err.contains("--set"), "{err}");
    }

    #[test]
    fn set_names_parse_and_training_modes_are_not_sets() {
        let s = EvalSet::parse("camera-dropout").expect("set");
        assert_eq!(
            (s.mode, s.drop),
            (Mode::Synchronized, vec![Modality::Camera])
        );
        let s = EvalSet::parse("camera-only").expect("set");
        assert_eq!(
            (s.mode, s.drop),
            (Mode::Synchronized, vec![Modality::Lidar, Modality::Radar])
        );
        let s = EvalSet::parse("radar-stale-100ms").expect("set");
        assert!(matches!(s.mode, Mode::Stale { radar_s, .. } if (radar_s - 0.1).abs() < 1e-12));
        assert!(EvalSet::parse("augmented").is_err());
        assert_eq!(
            EvalSet::parse("radar-stale-100ms").expect("set").reference,
            None
        );
        let s = EvalSet::parse("camera-stale-100ms@capture").expect("set");
        assert_eq!(s.name, "camera-stale-100ms@capture");
        assert_eq!(s.reference, Some(Reference::Capture));
        assert_eq!(
            s.mode,
            EvalSet::parse("camera-stale-100ms").expect("set").mode
        );
        let e = EvalSet::parse("camera-stale-100ms@later").unwrap_err();
        assert!(e.contains("later") && e.contains("capture"), "{e}");
        let s = EvalSet::parse("on-vehicle+threshold-150ms@capture").expect("set");
        assert_eq!(s.policy, Some(Policy::Threshold { threshold_s: 0.15 }));
        assert_eq!(s.reference, Some(Reference::Capture));
        assert!(matches!(s.mode, Mode::OnVehicle { .. }));
        assert_eq!(
            EvalSet::parse("on-vehicle+drop").expect("set").policy,
            Some(Policy::Drop)
        );
        assert_eq!(
            EvalSet::parse("on-vehicle+drop-camera")
                .expect("set")
                .policy,
            Some(Policy::DropStale(Modality::Camera))
        );
        assert_eq!(EvalSet::parse("on-vehicle").expect("set").policy, None);
        for bad in [
            "on-vehicle+sometimes",
            "on-vehicle+threshold",
            "on-vehicle+drop-sonar",
            "on-vehicle+threshold-xms",
            "on-vehicle+threshold--5ms",
        ] {
            assert!(EvalSet::parse(bad).is_err(), "{bad}");
        }
        assert!(EvalSet::parse("camera-stale").is_err());
    }
}
