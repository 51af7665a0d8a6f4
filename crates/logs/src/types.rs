//! Plain in-memory forms of the messages in a stalefusion log. The writer encodes them as
//! Foxglove protobuf messages and the reader decodes them back; see `docs/log-format.md`.

use stalefusion_geom::{Box3, CameraModel, Class, Nanos, Pose};

/// One LiDAR return, in the LiDAR's own frame at the instant it was captured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LidarPoint {
    /// Position in the sensor frame (x forward, y left, z up), metres.
    pub xyz: [f32; 3],
    /// Return intensity, 0..1 (material reflectivity, falling with incidence angle).
    pub intensity: f32,
    /// Capture time relative to the sweep time `t_l`, seconds (`<= 0`): `T_i = t_l + t`.
    pub t: f32,
    /// Beam (laser) index, 0 = lowest.
    pub ring: u16,
}

/// One full 360° sweep of one spinning LiDAR. Published on `/lidar_<name>`.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarSweep {
    /// LiDAR name (topic `/lidar_<name>`, frame `lidar_<name>`).
    pub name: String,
    /// Sweep time `T_L` = the capture time of the sweep's last point, ns.
    pub t_l: Nanos,
    /// The returns.
    pub points: Vec<LidarPoint>,
}

/// One radar detection, in the radar's own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RadarPoint {
    /// Position in the sensor frame (x forward/boresight, y left, z up), metres.
    pub xyz: [f32; 3],
    /// Radar cross section, dBsm.
    pub rcs: f32,
    /// Signal-to-noise ratio, dB.
    pub snr: f32,
    /// Measured radial velocity relative to the sensor, m/s, positive moving away, wrapped
    /// into `[-doppler_interval / 2, doppler_interval / 2)` (velocity ambiguity).
    pub doppler: f32,
    /// Width of the unambiguous Doppler interval of the waveform that produced the point, m/s.
    pub doppler_interval: f32,
    /// Capture time relative to the scan time `t_r`, seconds (`<= 0`).
    pub t: f32,
}

/// One scan (one firing) of one radar. Published on `/radar_<name>`.
#[derive(Debug, Clone, PartialEq)]
pub struct RadarScan {
    /// Radar name (topic `/radar_<name>`, frame `radar_<name>`).
    pub name: String,
    /// Scan time = capture time of the scan's newest point, ns.
    pub t_r: Nanos,
    /// The detections.
    pub points: Vec<RadarPoint>,
}

/// One JPEG camera frame. Published on `/cam_<name>/image`.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Camera name (topics `/cam_<name>/...`, frame `cam_<name>`).
    pub name: String,
    /// Frame time `T_C`: when the first row stopped exposing, ns.
    pub t_c: Nanos,
    /// JPEG bytes.
    pub jpeg: Vec<u8>,
}

/// A camera's intrinsics and rolling-shutter timing. Published on `/cam_<name>/camera_info`
/// (timing in the `stalefusion.camera.<name>` metadata record).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    /// Camera name.
    pub name: String,
    /// Capture time of the calibration message, ns.
    pub t: Nanos,
    /// The model.
    pub model: CameraModel,
}

/// A transform `parent <- child` on `/tf`: the ego pose (`world <- ego`, 100 Hz) or a static
/// sensor extrinsic (`ego <- <sensor frame>`).
#[derive(Debug, Clone, PartialEq)]
pub struct Transform {
    /// Capture time, ns (0 for static extrinsics).
    pub t: Nanos,
    /// Parent frame id.
    pub parent: String,
    /// Child frame id.
    pub child: String,
    /// The transform mapping child coordinates into the parent frame.
    pub pose: Pose,
}

/// One ground-truth object.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    /// Track id, stable over the segment.
    pub track_id: u64,
    /// Class.
    pub class: Class,
    /// The box in the `world` frame at the label time, with its world-frame velocity.
    pub box3: Box3,
}

/// All ground-truth objects at one instant. Published on `/labels` as a Foxglove `SceneUpdate`.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelSet {
    /// Label time, ns (the simulator labels each LiDAR sweep end `T_L`).
    pub t: Nanos,
    /// The objects.
    pub objects: Vec<Label>,
}

/// One message of a log as a plain value, for writers that gather messages before writing
/// them in log-time order ([`crate::LogWriter::write`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// A LiDAR sweep on `/lidar_<name>`.
    Lidar(LidarSweep),
    /// A radar scan on `/radar_<name>`.
    Radar(RadarScan),
    /// A camera frame on `/cam_<name>/image`.
    Camera(CameraFrame),
    /// A calibration on `/cam_<name>/camera_info`.
    CameraInfo(CameraInfo),
    /// A transform on `/tf`.
    Transform(Transform),
    /// Ground truth on `/labels`.
    Labels(LabelSet),
}

impl Message {
    /// The message's capture (or label) time, its `publish_time` in the log.
    pub fn capture_time(&self) -> Nanos {
        match self {
            Message::Lidar(m) => m.t_l,
            Message::Radar(m) => m.t_r,
            Message::Camera(m) => m.t_c,
            Message::CameraInfo(m) => m.t,
            Message::Transform(m) => m.t,
            Message::Labels(m) => m.t,
        }
    }

    /// The topic it is written on.
    pub fn topic(&self) -> String {
        match self {
            Message::Lidar(m) => names::lidar_topic(&m.name),
            Message::Radar(m) => names::radar_topic(&m.name),
            Message::Camera(m) => names::camera_image_topic(&m.name),
            Message::CameraInfo(m) => names::camera_info_topic(&m.name),
            Message::Transform(_) => names::TF.to_string(),
            Message::Labels(_) => names::LABELS.to_string(),
        }
    }
}

/// Frame ids and topics, the contract of `docs/log-format.md`.
pub mod names {
    /// The fixed world frame.
    pub const WORLD: &str = "world";
    /// The vehicle frame.
    pub const EGO: &str = "ego";
    /// Transforms topic.
    pub const TF: &str = "/tf";
    /// Ground-truth labels topic.
    pub const LABELS: &str = "/labels";

    /// Topic of a LiDAR.
    pub fn lidar_topic(name: &str) -> String {
        format!("/lidar_{name}")
    }
    /// Frame id of a LiDAR.
    pub fn lidar_frame(name: &str) -> String {
        format!("lidar_{name}")
    }
    /// Topic of a radar.
    pub fn radar_topic(name: &str) -> String {
        format!("/radar_{name}")
    }
    /// Frame id of a radar.
    pub fn radar_frame(name: &str) -> String {
        format!("radar_{name}")
    }
    /// Image topic of a camera.
    pub fn camera_image_topic(name: &str) -> String {
        format!("/cam_{name}/image")
    }
    /// Calibration topic of a camera.
    pub fn camera_info_topic(name: &str) -> String {
        format!("/cam_{name}/camera_info")
    }
    /// Frame id of a camera.
    pub fn camera_frame(name: &str) -> String {
        format!("cam_{name}")
    }
    /// 3D detections of a camera (`foxglove.SceneUpdate` in the camera frame).
    pub fn detections_topic(name: &str) -> String {
        format!("/cam_{name}/detections")
    }
    /// 2D detections of a camera (`foxglove.ImageAnnotations` over its image).
    pub fn annotations_topic(name: &str) -> String {
        format!("/cam_{name}/annotations")
    }
}
