//! Writes a stalefusion log: one chunked, zstd-compressed MCAP file per segment.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use foxglove::Encode;
use stalefusion_geom::{CameraModel, Nanos, Pose};

use crate::codec::{self, CodecError};
use crate::error::{LogError, Result};
use crate::fastindex::{self, ChannelTimes};
use crate::types::{
    CameraFrame, CameraInfo, LabelSet, LidarSweep, Message, RadarScan, Transform, names,
};

/// MCAP header profile of stalefusion logs.
pub const PROFILE: &str = "stalefusion";
/// Name of the metadata record with a camera's rolling-shutter timing: `stalefusion.camera.<name>`.
pub fn camera_metadata_name(camera: &str) -> String {
    format!("stalefusion.camera.{camera}")
}

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCompression {
    /// zstd (the default).
    Zstd,
    /// LZ4 frames.
    Lz4,
    /// Uncompressed chunks.
    None,
}

/// Options of [`LogWriter::create_with`]. The defaults are what the layout prescribes.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Chunk compression.
    pub compression: ChunkCompression,
    /// Target uncompressed chunk size, bytes (a chunk closes once it exceeds this). Messages of
    /// a quarter of this or more get a chunk of their own.
    pub chunk_size: u64,
    /// Whether to write the `stalefusion.index` attachment (turn off only to test readers on
    /// files as other tools write them).
    pub write_index: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            compression: ChunkCompression::Zstd,
            chunk_size: 1 << 20,
            write_index: true,
        }
    }
}

struct ChannelState {
    id: u16,
    topic: String,
    sequence: u32,
    times: Vec<(u64, u64)>,
    max_point_age_ns: u64,
}

/// Writes a log. Messages go to the file in the order they are given; channels and schemas
/// are registered on first use. The file is written as `<path>.<pid>-<n>.tmp` and renamed to
/// `path` by [`LogWriter::finish`], so an interrupted writer never leaves a file that looks
/// complete (dropping an unfinished writer deletes the `.tmp`).
pub struct LogWriter {
    path: PathBuf,
    tmp: PathBuf,
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    channels: HashMap<String, usize>,
    states: Vec<ChannelState>,
    camera_timing: HashMap<String, (u64, u64)>,
    write_index: bool,
    isolate_above: u64,
    buf: Vec<u8>,
}

impl LogWriter {
    /// Starts a log at `path` with the default options.
    pub fn create(path: impl AsRef<Path>) -> Result<Self> {
        Self::create_with(path, WriterOptions::default())
    }

    /// Starts a log at `path`.
    pub fn create_with(path: impl AsRef<Path>, options: WriterOptions) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let tmp = crate::atomic::tmp_path(&path);
        let file = File::create(&tmp).map_err(|source| LogError::Io {
            path: tmp.clone(),
            source,
        })?;
        let compression = match options.compression {
            ChunkCompression::Zstd => Some(mcap::Compression::Zstd),
            ChunkCompression::Lz4 => Some(mcap::Compression::Lz4),
            ChunkCompression::None => None,
        };
        let opts = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("stalefusion-logs/", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(options.chunk_size))
            // Single-threaded compression: byte-identical output for the same input (the
            // simulator's determinism promise) and segments are written in parallel anyway.
            .compression_threads(0);
        let mcap = opts
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|source| LogError::Write {
                path: path.clone(),
                source,
            })?;
        Ok(Self {
            path,
            tmp,
            mcap: Some(mcap),
            channels: HashMap::new(),
            states: Vec::new(),
            camera_timing: HashMap::new(),
            write_index: options.write_index,
            isolate_above: (options.chunk_size / 4).max(1),
            buf: Vec::new(),
        })
    }

    /// The final path of the log.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn mcap_err(&self, source: mcap::McapError) -> LogError {
        LogError::Write {
            path: self.path.clone(),
            source,
        }
    }

    fn encode_err(&self, topic: &str, source: CodecError) -> LogError {
        LogError::Encode {
            path: self.path.clone(),
            topic: topic.to_string(),
            source,
        }
    }

    fn channel<M: Encode>(&mut self, topic: &str) -> Result<usize> {
        if let Some(&i) = self.channels.get(topic) {
            return Ok(i);
        }
        let Some(w) = self.mcap.as_mut() else {
            return Err(self.mcap_err(mcap::McapError::AttemptedWriteAfterFailure));
        };
        let res = (|| {
            let schema_id = match M::get_schema() {
                Some(s) => w.add_schema(&s.name, &s.encoding, &s.data)?,
                None => 0,
            };
            w.add_channel(
                schema_id,
                topic,
                &M::get_message_encoding(),
                &BTreeMap::new(),
            )
        })();
        let id = res.map_err(|e| self.mcap_err(e))?;
        self.states.push(ChannelState {
            id,
            topic: topic.to_string(),
            sequence: 0,
            times: Vec::new(),
            max_point_age_ns: 0,
        });
        self.channels
            .insert(topic.to_string(), self.states.len() - 1);
        Ok(self.states.len() - 1)
    }

    /// Writes any Foxglove message (e.g. detections for an inference log) on `topic`.
    pub fn write_message<M: Encode>(
        &mut self,
        topic: &str,
        message: &M,
        publish_time: Nanos,
        log_time: Nanos,
    ) -> Result<()> {
        self.write_with_age(topic, message, publish_time, log_time, 0)
    }

    fn write_with_age<M: Encode>(
        &mut self,
        topic: &str,
        message: &M,
        publish_time: Nanos,
        log_time: Nanos,
        point_age_ns: u64,
    ) -> Result<()> {
        let ci = self.channel::<M>(topic)?;
        self.buf.clear();
        if let Err(e) = message.encode(&mut self.buf) {
            return Err(self.encode_err(topic, CodecError::Protobuf(e.to_string())));
        }
        let header = mcap::records::MessageHeader {
            channel_id: self.states[ci].id,
            sequence: self.states[ci].sequence,
            log_time,
            publish_time,
        };
        // A large message (a LiDAR sweep) gets a chunk of its own, so that reading the small
        // topics interleaved with it (poses, radar, labels) never decompresses a point cloud.
        // The file order of messages is unchanged.
        let large = self.buf.len() as u64 >= self.isolate_above;
        let res = match self.mcap.as_mut() {
            Some(w) if large => w
                .flush()
                .and_then(|()| w.write_to_known_channel(&header, &self.buf))
                .and_then(|()| w.flush()),
            Some(w) => w.write_to_known_channel(&header, &self.buf),
            None => Err(mcap::McapError::AttemptedWriteAfterFailure),
        };
        res.map_err(|e| self.mcap_err(e))?;
        let state = &mut self.states[ci];
        state.sequence = state.sequence.wrapping_add(1);
        state.times.push((log_time, publish_time));
        state.max_point_age_ns = state.max_point_age_ns.max(point_age_ns);
        Ok(())
    }

    /// Writes a LiDAR sweep on `/lidar_<name>` (capture time `T_L`, arrival `log_time`).
    pub fn write_lidar(&mut self, sweep: &LidarSweep, log_time: Nanos) -> Result<()> {
        let topic = names::lidar_topic(&sweep.name);
        let msg = codec::encode_lidar(sweep).map_err(|e| self.encode_err(&topic, e))?;
        let age = max_age_ns(sweep.points.iter().map(|p| p.t));
        self.write_with_age(&topic, &msg, sweep.t_l, log_time, age)
    }

    /// Writes a radar scan on `/radar_<name>` (capture time `T_R`, arrival `log_time`).
    pub fn write_radar(&mut self, scan: &RadarScan, log_time: Nanos) -> Result<()> {
        let topic = names::radar_topic(&scan.name);
        let msg = codec::encode_radar(scan).map_err(|e| self.encode_err(&topic, e))?;
        let age = max_age_ns(scan.points.iter().map(|p| p.t));
        self.write_with_age(&topic, &msg, scan.t_r, log_time, age)
    }

    /// Writes a JPEG frame on `/cam_<name>/image` (capture time `T_C`, arrival `log_time`).
    pub fn write_camera_frame(&mut self, frame: &CameraFrame, log_time: Nanos) -> Result<()> {
        let topic = names::camera_image_topic(&frame.name);
        let msg = codec::encode_camera_frame(frame).map_err(|e| self.encode_err(&topic, e))?;
        self.write_message(&topic, &msg, frame.t_c, log_time)
    }

    /// Writes a calibration on `/cam_<name>/camera_info`, and the `stalefusion.camera.<name>`
    /// metadata record with the rolling-shutter timing when it is new or changed.
    pub fn write_camera_info(&mut self, info: &CameraInfo, log_time: Nanos) -> Result<()> {
        let topic = names::camera_info_topic(&info.name);
        let msg = codec::encode_camera_info(info).map_err(|e| self.encode_err(&topic, e))?;
        let m = &info.model;
        let timing = (m.row_time_s.to_bits(), m.exposure_s.to_bits());
        if self.camera_timing.get(&info.name) != Some(&timing) {
            let mut meta = BTreeMap::new();
            meta.insert("row_time_s".to_string(), m.row_time_s.to_string());
            meta.insert("exposure_s".to_string(), m.exposure_s.to_string());
            self.write_metadata(&camera_metadata_name(&info.name), &meta)?;
            self.camera_timing.insert(info.name.clone(), timing);
        }
        self.write_message(&topic, &msg, info.t, log_time)
    }

    /// Writes a transform on `/tf` (capture time `tf.t`, arrival `log_time`).
    pub fn write_transform(&mut self, tf: &Transform, log_time: Nanos) -> Result<()> {
        let msg = codec::encode_transform(tf).map_err(|e| self.encode_err(names::TF, e))?;
        self.write_message(names::TF, &msg, tf.t, log_time)
    }

    /// Writes ground truth on `/labels` (label time `labels.t`, arrival `log_time`).
    pub fn write_labels(&mut self, labels: &LabelSet, log_time: Nanos) -> Result<()> {
        let msg = codec::encode_labels(labels).map_err(|e| self.encode_err(names::LABELS, e))?;
        self.write_message(names::LABELS, &msg, labels.t, log_time)
    }

    /// Writes `message` on its topic, arriving at `log_time` (the typed writers above, by kind).
    pub fn write(&mut self, message: &Message, log_time: Nanos) -> Result<()> {
        match message {
            Message::Lidar(m) => self.write_lidar(m, log_time),
            Message::Radar(m) => self.write_radar(m, log_time),
            Message::Camera(m) => self.write_camera_frame(m, log_time),
            Message::CameraInfo(m) => self.write_camera_info(m, log_time),
            Message::Transform(m) => self.write_transform(m, log_time),
            Message::Labels(m) => self.write_labels(m, log_time),
        }
    }

    /// Writes a rig's static records at `t` (capture and arrival): every `(frame, ego <- sensor)`
    /// extrinsic on `/tf` (capture time 0: valid at every time), then every `(camera name,
    /// intrinsics)` calibration.
    pub fn write_rig(
        &mut self,
        extrinsics: &[(String, Pose)],
        cameras: &[(String, CameraModel)],
        t: Nanos,
    ) -> Result<()> {
        for (child, pose) in extrinsics {
            let tf = Transform {
                t: 0,
                parent: names::EGO.into(),
                child: child.clone(),
                pose: *pose,
            };
            self.write_transform(&tf, t)?;
        }
        for (name, model) in cameras {
            let info = CameraInfo {
                name: name.clone(),
                t,
                model: *model,
            };
            self.write_camera_info(&info, t)?;
        }
        Ok(())
    }

    /// Writes one camera image's detections: the 3D boxes on `/cam_<camera>/detections`
    /// (`SceneUpdate`) and the 2D boxes on `/cam_<camera>/annotations` (`ImageAnnotations`),
    /// both stamped with the image's capture time `t` and arriving at `log_time`.
    pub fn write_detections(
        &mut self,
        camera: &str,
        t: Nanos,
        detections: &[stalefusion_geom::Detection],
        log_time: Nanos,
    ) -> Result<()> {
        let topic3 = names::detections_topic(camera);
        let topic2 = names::annotations_topic(camera);
        let scene = codec::encode_detections_3d(t, camera, detections)
            .map_err(|e| self.encode_err(&topic3, e))?;
        let image =
            codec::encode_detections_2d(t, detections).map_err(|e| self.encode_err(&topic2, e))?;
        self.write_message(&topic3, &scene, t, log_time)?;
        self.write_message(&topic2, &image, t, log_time)
    }

    /// Writes an MCAP metadata record (e.g. `stalefusion.segment`). It closes the current chunk,
    /// so write metadata at the start or the end rather than between messages.
    pub fn write_metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<()> {
        let record = mcap::records::Metadata {
            name: name.to_string(),
            metadata: map.clone(),
        };
        let Some(w) = self.mcap.as_mut() else {
            return Err(self.mcap_err(mcap::McapError::AttemptedWriteAfterFailure));
        };
        w.write_metadata(&record).map_err(|e| self.mcap_err(e))
    }

    /// Writes the index attachment and the summary, and renames the `.tmp` file to `path`.
    pub fn finish(mut self) -> Result<()> {
        let Some(mut w) = self.mcap.take() else {
            return Err(self.mcap_err(mcap::McapError::AttemptedWriteAfterFailure));
        };
        let res = (|| -> std::result::Result<BufWriter<File>, mcap::McapError> {
            if self.write_index {
                let mut chans: Vec<ChannelTimes> = self
                    .states
                    .iter()
                    .map(|s| ChannelTimes {
                        id: s.id,
                        topic: s.topic.clone(),
                        max_point_age_ns: s.max_point_age_ns,
                        times: s.times.clone(),
                    })
                    .collect();
                chans.sort_by_key(|c| c.id);
                w.attach(&mcap::Attachment {
                    log_time: 0,
                    create_time: 0,
                    name: fastindex::NAME.to_string(),
                    media_type: fastindex::MEDIA_TYPE.to_string(),
                    data: Cow::Owned(fastindex::encode(&chans)),
                })?;
            }
            w.finish()?;
            Ok(w.into_inner())
        })();
        let buf = res.map_err(|e| self.mcap_err(e))?;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| LogError::Io { path, source }
        };
        let file = buf
            .into_inner()
            .map_err(|e| io(&self.tmp)(e.into_error()))?;
        file.sync_all().map_err(io(&self.tmp))?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).map_err(io(&self.path))?;
        Ok(())
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        if let Some(w) = self.mcap.take() {
            // Not finished: the `.tmp` is incomplete by definition; don't leave it behind.
            drop(w);
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// The largest `-t` (seconds, t <= 0) of a message's points, in ns (non-finite values ignored).
fn max_age_ns(ts: impl Iterator<Item = f32>) -> u64 {
    let oldest = ts
        .filter(|t| t.is_finite())
        .fold(0.0f64, |a, t| a.max(-(t as f64)));
    (oldest * 1e9).ceil() as u64
}
