//! The v1.0 tables of a nuScenes dataroot (`<dataroot>/<version>/<table>.json`), the fields
//! the import reads, and lookups by token that name the table and token they miss.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde::de::DeserializeOwned;

use super::ImportError;

/// The versions the import knows (`v1.0-mini`, `v1.0-trainval`, `v1.0-test`).
pub const VERSIONS: [&str; 3] = ["v1.0-mini", "v1.0-trainval", "v1.0-test"];

/// A scene: 20 s of driving.
#[derive(Debug, Clone, Deserialize)]
pub struct Scene {
    /// Token.
    pub token: String,
    /// Name, e.g. `scene-0061`.
    pub name: String,
    /// The first keyframe.
    pub first_sample_token: String,
}

/// A keyframe (2 Hz): the time annotations are given at.
#[derive(Debug, Clone, Deserialize)]
pub struct Sample {
    /// Token.
    pub token: String,
    /// Microseconds since the Unix epoch.
    pub timestamp: u64,
    /// The next keyframe of the scene, empty at the end.
    pub next: String,
    /// The scene.
    pub scene_token: String,
}

/// One sensor reading (a LiDAR sweep, a camera image, a radar scan), keyframe or not.
#[derive(Debug, Clone, Deserialize)]
pub struct SampleData {
    /// Token.
    pub token: String,
    /// The keyframe it belongs to (the closest one for sweeps).
    pub sample_token: String,
    /// The ego pose at its timestamp.
    pub ego_pose_token: String,
    /// The sensor's calibration.
    pub calibrated_sensor_token: String,
    /// Capture time, microseconds since the Unix epoch.
    pub timestamp: u64,
    /// The file, relative to the dataroot.
    pub filename: String,
    /// Image size (cameras), pixels; 0 otherwise.
    #[serde(default)]
    pub width: u32,
    /// Image height, pixels.
    #[serde(default)]
    pub height: u32,
    /// Whether it is the keyframe's own reading.
    pub is_key_frame: bool,
}

/// The ego pose (`global <- ego`).
#[derive(Debug, Clone, Deserialize)]
pub struct EgoPose {
    /// Token.
    pub token: String,
    /// Microseconds since the Unix epoch.
    pub timestamp: u64,
    /// Quaternion `w, x, y, z`.
    pub rotation: [f64; 4],
    /// Metres.
    pub translation: [f64; 3],
}

/// A sensor's calibration in one log (`ego <- sensor`, and the intrinsics of a camera).
#[derive(Debug, Clone, Deserialize)]
pub struct CalibratedSensor {
    /// Token.
    pub token: String,
    /// The sensor.
    pub sensor_token: String,
    /// Metres.
    pub translation: [f64; 3],
    /// Quaternion `w, x, y, z`.
    pub rotation: [f64; 4],
    /// `K` (3 x 3, row-major rows) of a camera; empty otherwise.
    #[serde(default)]
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// A sensor: its channel (`LIDAR_TOP`, `CAM_FRONT`, `RADAR_FRONT_LEFT`, ...) and modality.
#[derive(Debug, Clone, Deserialize)]
pub struct Sensor {
    /// Token.
    pub token: String,
    /// Channel name.
    pub channel: String,
    /// `lidar`, `camera` or `radar`.
    pub modality: String,
}

/// One box of one object at one keyframe, in the global frame.
#[derive(Debug, Clone, Deserialize)]
pub struct SampleAnnotation {
    /// Token.
    pub token: String,
    /// The keyframe.
    pub sample_token: String,
    /// The object.
    pub instance_token: String,
    /// Its attributes (`cycle.with_rider`, ...).
    #[serde(default)]
    pub attribute_tokens: Vec<String>,
    /// Box centre, metres.
    pub translation: [f64; 3],
    /// Width, length, height, metres.
    pub size: [f64; 3],
    /// Quaternion `w, x, y, z`.
    pub rotation: [f64; 4],
    /// The object's previous annotation, empty if none.
    pub prev: String,
    /// Its next annotation, empty if none.
    pub next: String,
}

/// An object across a scene.
#[derive(Debug, Clone, Deserialize)]
pub struct Instance {
    /// Token.
    pub token: String,
    /// Its category.
    pub category_token: String,
}

/// A category (`vehicle.car`, `human.pedestrian.adult`, ...) or an attribute
/// (`cycle.with_rider`, ...).
#[derive(Debug, Clone, Deserialize)]
pub struct Named {
    /// Token.
    pub token: String,
    /// Name.
    pub name: String,
}

/// One table, indexed by token.
#[derive(Debug)]
pub struct Table<T> {
    /// The JSON file it was read from.
    pub path: PathBuf,
    /// The rows, in file order.
    pub rows: Vec<T>,
    by_token: HashMap<String, usize>,
}

/// A row with a token.
pub trait Tokened {
    /// Its token.
    fn token(&self) -> &str;
}

macro_rules! tokened {
    ($($t:ty),*) => {$(
        impl Tokened for $t {
            fn token(&self) -> &str {
                &self.token
            }
        }
    )*};
}
tokened!(
    Scene,
    Sample,
    SampleData,
    EgoPose,
    CalibratedSensor,
    Sensor,
    SampleAnnotation,
    Instance,
    Named
);

impl<T: Tokened + DeserializeOwned> Table<T> {
    fn load(dir: &Path, name: &str) -> Result<Self, ImportError> {
        let path = dir.join(format!("{name}.json"));
        let text = std::fs::read_to_string(&path).map_err(|source| ImportError::Io {
            path: path.clone(),
            source,
        })?;
        let mut de = serde_json::Deserializer::from_str(&text);
        let rows: Vec<T> =
            serde::Deserialize::deserialize(&mut de).map_err(|source| ImportError::Json {
                path: path.clone(),
                source,
            })?;
        let by_token = rows
            .iter()
            .enumerate()
            .map(|(i, r)| (r.token().to_string(), i))
            .collect();
        Ok(Self {
            path,
            rows,
            by_token,
        })
    }

    /// The row of `token`, or an error naming this table and the token.
    pub fn get(&self, token: &str) -> Result<&T, ImportError> {
        self.by_token
            .get(token)
            .map(|&i| &self.rows[i])
            .ok_or_else(|| ImportError::Token {
                table: self.path.clone(),
                token: token.to_string(),
            })
    }
}

/// The tables of one version of a dataroot.
#[derive(Debug)]
pub struct Tables {
    /// The dataroot (file names are relative to it).
    pub dataroot: PathBuf,
    /// `scene.json`.
    pub scene: Table<Scene>,
    /// `sample.json`.
    pub sample: Table<Sample>,
    /// `sample_data.json`.
    pub sample_data: Table<SampleData>,
    /// `ego_pose.json`.
    pub ego_pose: Table<EgoPose>,
    /// `calibrated_sensor.json`.
    pub calibrated_sensor: Table<CalibratedSensor>,
    /// `sensor.json`.
    pub sensor: Table<Sensor>,
    /// `sample_annotation.json`.
    pub sample_annotation: Table<SampleAnnotation>,
    /// `instance.json`.
    pub instance: Table<Instance>,
    /// `category.json`.
    pub category: Table<Named>,
    /// `attribute.json`.
    pub attribute: Table<Named>,
    /// Rows of `sample_data` per sample token, in file order (built once: a scene's import
    /// looks up its keyframes' readings instead of scanning the whole table).
    pub data_of_sample: HashMap<String, Vec<usize>>,
    /// Rows of `sample_annotation` per sample token, in file order.
    pub annotations_of_sample: HashMap<String, Vec<usize>>,
}

impl Tables {
    /// Reads the tables of `version` under `dataroot`; an unknown version, a missing table or
    /// a malformed one is an error naming it.
    pub fn load(dataroot: &Path, version: &str) -> Result<Self, ImportError> {
        if !VERSIONS.contains(&version) {
            return Err(ImportError::Version(version.to_string()));
        }
        let dir = dataroot.join(version);
        let sample_data: Table<SampleData> = Table::load(&dir, "sample_data")?;
        let sample_annotation: Table<SampleAnnotation> = Table::load(&dir, "sample_annotation")?;
        let data_of_sample = rows_by(&sample_data.rows, |d| &d.sample_token);
        let annotations_of_sample = rows_by(&sample_annotation.rows, |a| &a.sample_token);
        Ok(Self {
            dataroot: dataroot.to_path_buf(),
            scene: Table::load(&dir, "scene")?,
            sample: Table::load(&dir, "sample")?,
            sample_data,
            ego_pose: Table::load(&dir, "ego_pose")?,
            calibrated_sensor: Table::load(&dir, "calibrated_sensor")?,
            sensor: Table::load(&dir, "sensor")?,
            sample_annotation,
            instance: Table::load(&dir, "instance")?,
            category: Table::load(&dir, "category")?,
            attribute: Table::load(&dir, "attribute")?,
            data_of_sample,
            annotations_of_sample,
        })
    }
}

/// The row indices of `rows` per value of `key`, in file order.
fn rows_by<T>(rows: &[T], key: impl Fn(&T) -> &String) -> HashMap<String, Vec<usize>> {
    let mut out: HashMap<String, Vec<usize>> = HashMap::new();
    for (i, r) in rows.iter().enumerate() {
        out.entry(key(r).clone()).or_default().push(i);
    }
    out
}
