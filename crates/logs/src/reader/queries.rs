//! The typed queries, one block per message kind: LiDAR sweeps, radar scans and buffers,
//! camera frames and calibrations, transforms and the ego track, labels.

use std::collections::BTreeMap;
use std::sync::Arc;

use foxglove::messages::{
    CameraCalibration, CompressedImage, FrameTransform, PointCloud, SceneUpdate,
};
use stalefusion_geom::{Nanos, Pose, PoseTrack};

use crate::codec::{self, schema};
use crate::error::{Damage, Result};
use crate::types::{CameraFrame, CameraInfo, LabelSet, LidarSweep, RadarScan, Transform, names};
use crate::writer::camera_metadata_name;

use super::*;

impl LogReader {
    // -----------------------------------------------------------------------------------------
    // LiDAR

    /// The sweeps of LiDAR `name`, by capture time `T_L`.
    pub fn lidar_sweeps(&self, name: &str) -> &[IndexEntry] {
        self.topic_index(&names::lidar_topic(name))
    }

    /// Decodes one LiDAR sweep.
    pub fn lidar_sweep(&self, e: &IndexEntry) -> Result<LidarSweep> {
        let Some(name) = lidar_name(self.topic_of(e)) else {
            return Err(self.wrong_topic(e, "LiDAR"));
        };
        let pc: PointCloud = self.decode_as(e, schema::POINT_CLOUD)?;
        self.decoded(e, codec::decode_lidar(name, &pc))
    }

    /// The sweep of LiDAR `name` whose `T_L` is closest to `t`.
    pub fn lidar_sweep_closest(&self, name: &str, t: Nanos) -> Result<Option<LidarSweep>> {
        self.closest(&names::lidar_topic(name), t)
            .map(|e| self.lidar_sweep(&e))
            .transpose()
    }

    // -----------------------------------------------------------------------------------------
    // Radar

    /// The scans of radar `name`, by scan time `T_R`.
    pub fn radar_scans(&self, name: &str) -> &[IndexEntry] {
        self.topic_index(&names::radar_topic(name))
    }

    /// Decodes one radar scan.
    pub fn radar_scan(&self, e: &IndexEntry) -> Result<RadarScan> {
        let Some(name) = radar_name(self.topic_of(e)) else {
            return Err(self.wrong_topic(e, "radar"));
        };
        let pc: PointCloud = self.decode_as(e, schema::POINT_CLOUD)?;
        self.decoded(e, codec::decode_radar(name, &pc))
    }

    /// Every radar point whose own capture time `T_R + t` lies in `[t0, t1]`, from the radars
    /// named (all radars if `radars` is empty). Points are filtered one by one, not by scan, so
    /// a window may take part of a scan. Order: by radar as given (or sorted), then scan
    /// capture time, then point order. Points with a non-finite `t` have no time and are left
    /// out; other NaN values pass through.
    pub fn radar_points_in(
        &self,
        radars: &[&str],
        t0: Nanos,
        t1: Nanos,
    ) -> Result<Vec<TimedRadarPoint>> {
        let all;
        let list: Vec<&str> = if radars.is_empty() {
            all = self.radars();
            all.iter().map(String::as_str).collect()
        } else {
            radars.to_vec()
        };
        // Candidate scans of every radar, decoded in file order so that each chunk is
        // decompressed once even when the window spans more chunks than the cache holds.
        let mut todo: Vec<(usize, IndexEntry)> = Vec::new();
        let mut radar_names: Vec<Arc<str>> = Vec::new();
        for name in list {
            let Some(topic) = self.topic(&names::radar_topic(name)) else {
                continue;
            };
            radar_names.push(Arc::from(name));
            let span = topic.max_point_age_ns.unwrap_or(DEFAULT_MAX_SCAN_SPAN_NS);
            // Every point is at or before its scan time: scans before t0 hold nothing in the
            // window, scans later than t1 + span neither.
            let e = &topic.entries;
            let lo = e.partition_point(|x| x.publish_time < t0);
            let hi = e.partition_point(|x| x.publish_time <= t1.saturating_add(span));
            todo.extend(
                e[lo..hi.max(lo)]
                    .iter()
                    .map(|x| (radar_names.len() - 1, *x)),
            );
        }
        let order = |l: &Loc| match *l {
            Loc::Chunk { chunk, offset } => (0, chunk as u64, offset),
            Loc::Raw { offset } => (1, offset, 0),
        };
        let mut by_file: Vec<usize> = (0..todo.len()).collect();
        by_file.sort_by_key(|&i| order(&todo[i].1.loc));
        let mut scans: Vec<Option<RadarScan>> = vec![None; todo.len()];
        for i in by_file {
            scans[i] = Some(self.radar_scan(&todo[i].1)?);
        }
        let mut out = Vec::new();
        for ((radar, _), scan) in todo.iter().zip(scans) {
            let Some(scan) = scan else { continue };
            for p in &scan.points {
                if !p.t.is_finite() {
                    continue;
                }
                let ti = scan.t_r as i128 + (p.t as f64 * 1e9).round() as i128;
                if ti >= t0 as i128 && ti <= t1 as i128 {
                    out.push(TimedRadarPoint {
                        radar: radar_names[*radar].clone(),
                        t: ti as Nanos,
                        point: *p,
                    });
                }
            }
        }
        Ok(out)
    }

    // -----------------------------------------------------------------------------------------
    // Cameras

    /// The frames of camera `name`, by capture time `T_C`.
    pub fn camera_frames(&self, name: &str) -> &[IndexEntry] {
        self.topic_index(&names::camera_image_topic(name))
    }

    /// Decodes one camera frame.
    pub fn camera_frame(&self, e: &IndexEntry) -> Result<CameraFrame> {
        let Some(name) = camera_name(self.topic_of(e), "/image") else {
            return Err(self.wrong_topic(e, "camera image"));
        };
        let img: CompressedImage = self.decode_as(e, schema::COMPRESSED_IMAGE)?;
        self.decoded(e, codec::decode_camera_frame(name, &img))
    }

    /// The frame of camera `name` whose `T_C` is closest to `t` (on a tie, the earlier one).
    pub fn closest_camera_frame(&self, name: &str, t: Nanos) -> Result<Option<CameraFrame>> {
        self.closest(&names::camera_image_topic(name), t)
            .map(|e| self.camera_frame(&e))
            .transpose()
    }

    /// Camera `name`'s intrinsics (its newest calibration message) with the rolling-shutter
    /// timing of the `stalefusion.camera.<name>` metadata (0 when the record is absent:
    /// a global-shutter camera).
    pub fn camera_info(&self, name: &str) -> Result<Option<CameraInfo>> {
        let Some(e) = self
            .topic_index(&names::camera_info_topic(name))
            .last()
            .copied()
        else {
            return Ok(None);
        };
        let meta_name = camera_metadata_name(name);
        let (mut row_time_s, mut exposure_s) = (0.0, 0.0);
        if let Some(rec) = self.metadata.iter().rev().find(|m| m.name == meta_name) {
            for (key, slot) in [
                ("row_time_s", &mut row_time_s),
                ("exposure_s", &mut exposure_s),
            ] {
                let Some(v) = rec.map.get(key) else { continue };
                match v.trim().parse::<f64>() {
                    Ok(x) if x.is_finite() && x >= 0.0 => *slot = x,
                    _ => {
                        let what = format!("metadata record {meta_name:?}");
                        let reason = format!("{key} = {v:?} is not a non-negative number");
                        return Err(self.fail(Damage::new(&self.path, rec.offset, what, reason)));
                    }
                }
            }
        }
        let cal: CameraCalibration = self.decode_as(&e, schema::CAMERA_CALIBRATION)?;
        self.decoded(
            &e,
            codec::decode_camera_info(name, &cal, row_time_s, exposure_s),
        )
        .map(Some)
    }

    // -----------------------------------------------------------------------------------------
    // Transforms

    /// Decodes one `/tf` message.
    pub fn transform(&self, e: &IndexEntry) -> Result<Transform> {
        if self.topic_of(e) != names::TF {
            return Err(self.wrong_topic(e, "/tf"));
        }
        let ft: FrameTransform = self.decode_as(e, schema::FRAME_TRANSFORM)?;
        self.decoded(e, codec::decode_transform(&ft))
    }

    fn tf(&self) -> &TfCache {
        self.tf.get_or_init(|| {
            let mut ego = Vec::new();
            let mut extrinsics = BTreeMap::new();
            for e in self.topic_index(names::TF) {
                // Unreadable transforms are skipped here; `transform` recorded them in damage().
                let Ok(tf) = self.transform(e) else { continue };
                if tf.parent == names::WORLD && tf.child == names::EGO {
                    ego.push((tf.t, tf.pose));
                } else if tf.parent == names::EGO {
                    // Entries are in capture order: the newest extrinsic wins.
                    extrinsics.insert(tf.child, tf.pose);
                }
            }
            TfCache {
                ego: PoseTrack::from_samples(ego),
                extrinsics,
            }
        })
    }

    /// The ego trajectory `world <- ego` from `/tf` (decoded once, then cached). Unreadable
    /// transforms are skipped and listed in [`LogReader::damage`].
    pub fn ego_track(&self) -> &PoseTrack {
        &self.tf().ego
    }

    /// The static extrinsic `ego <- frame` (e.g. `lidar_top`, `cam_front`), if logged.
    pub fn extrinsic(&self, frame: &str) -> Option<Pose> {
        self.tf().extrinsics.get(frame).copied()
    }

    /// All static extrinsics `ego <- frame`, by frame id.
    pub fn extrinsics(&self) -> &BTreeMap<String, Pose> {
        &self.tf().extrinsics
    }

    // -----------------------------------------------------------------------------------------
    // Labels

    /// The label sets, by label time.
    pub fn labels(&self) -> &[IndexEntry] {
        self.topic_index(names::LABELS)
    }

    /// Decodes one label set.
    pub fn label_set(&self, e: &IndexEntry) -> Result<LabelSet> {
        if self.topic_of(e) != names::LABELS {
            return Err(self.wrong_topic(e, "/labels"));
        }
        let su: SceneUpdate = self.decode_as(e, schema::SCENE_UPDATE)?;
        self.decoded(e, codec::decode_labels(&su, e.publish_time))
    }

    /// The label set whose time is closest to `t` (on a tie, the earlier one).
    pub fn labels_closest(&self, t: Nanos) -> Result<Option<LabelSet>> {
        self.closest(names::LABELS, t)
            .map(|e| self.label_set(&e))
            .transpose()
    }
}
