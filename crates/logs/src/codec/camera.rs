//! Cameras: JPEG frames (`foxglove.CompressedImage`) and calibrations
//! (`foxglove.CameraCalibration`).

use bytes::Bytes;
use foxglove::messages::{CameraCalibration, CompressedImage};
use stalefusion_geom::CameraModel;

use crate::types::{CameraFrame, CameraInfo, names};

use super::*;

/// Encodes a camera frame as a `foxglove.CompressedImage` (format `jpeg`, frame `cam_<name>`).
pub fn encode_camera_frame(frame: &CameraFrame) -> Result<CompressedImage> {
    check_name(&frame.name)?;
    Ok(CompressedImage {
        timestamp: Some(timestamp(frame.t_c)?),
        frame_id: names::camera_frame(&frame.name),
        data: Bytes::from(frame.jpeg.clone()),
        format: "jpeg".to_string(),
    })
}

/// Decodes a `/cam_<name>/image` message; the format must be JPEG.
pub fn decode_camera_frame(name: &str, img: &CompressedImage) -> Result<CameraFrame> {
    let t_c = required_time(&img.timestamp)?;
    if !(img.format.eq_ignore_ascii_case("jpeg") || img.format.eq_ignore_ascii_case("jpg")) {
        return layout(format!("image format {:?}, expected \"jpeg\"", img.format));
    }
    Ok(CameraFrame {
        name: name.to_string(),
        t_c,
        jpeg: img.data.to_vec(),
    })
}

/// Encodes a camera's intrinsics as a `foxglove.CameraCalibration` (`plumb_bob`, zero
/// distortion, R = identity, P = [K | 0]). Rolling-shutter timing is not part of the schema; the
/// writer stores it in the `stalefusion.camera.<name>` metadata record.
pub fn encode_camera_info(info: &CameraInfo) -> Result<CameraCalibration> {
    check_name(&info.name)?;
    let m = &info.model;
    Ok(CameraCalibration {
        timestamp: Some(timestamp(info.t)?),
        frame_id: names::camera_frame(&info.name),
        width: m.width,
        height: m.height,
        distortion_model: "plumb_bob".to_string(),
        d: vec![0.0; 5],
        k: m.k().to_vec(),
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            m.fx, 0.0, m.cx, 0.0, //
            0.0, m.fy, m.cy, 0.0, //
            0.0, 0.0, 1.0, 0.0,
        ],
    })
}

/// Decodes a `/cam_<name>/camera_info` message; the timing comes from metadata.
pub fn decode_camera_info(
    name: &str,
    cal: &CameraCalibration,
    row_time_s: f64,
    exposure_s: f64,
) -> Result<CameraInfo> {
    let t = required_time(&cal.timestamp)?;
    if cal.k.len() != 9 {
        return layout(format!("K has {} values, expected 9", cal.k.len()));
    }
    if cal.d.iter().any(|&d| d != 0.0) {
        // The simulator renders ideal pinhole images; real data must be undistorted first.
        return layout("non-zero distortion (undistort images before converting)");
    }
    let (fx, cx, fy, cy) = (cal.k[0], cal.k[2], cal.k[4], cal.k[5]);
    if ![fx, cx, fy, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
        return layout(format!(
            "invalid intrinsics fx={fx} fy={fy} cx={cx} cy={cy}"
        ));
    }
    if cal.width == 0 || cal.height == 0 {
        return layout(format!("image size {}x{}", cal.width, cal.height));
    }
    Ok(CameraInfo {
        name: name.to_string(),
        t,
        model: CameraModel {
            width: cal.width,
            height: cal.height,
            fx,
            fy,
            cx,
            cy,
            row_time_s,
            exposure_s,
        },
    })
}
