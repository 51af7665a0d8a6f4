//! The two point-cloud files of nuScenes: LiDAR `.pcd.bin` (five little-endian `f32` per point:
//! x, y, z, intensity 0-255, ring) and the radars' binary PCD (an ASCII header naming the
//! fields, then packed little-endian records).

use std::path::Path;

use super::ImportError;

/// One LiDAR return as stored: sensor frame (nuScenes: x right, y forward, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawLidarPoint {
    /// Metres.
    pub xyz: [f32; 3],
    /// 0-255.
    pub intensity: f32,
    /// Beam index.
    pub ring: f32,
}

/// Reads a `.pcd.bin`; a length that is not a whole number of points is an error naming the
/// file and the offset of the cut point.
pub fn read_lidar_bin(path: &Path) -> Result<Vec<RawLidarPoint>, ImportError> {
    let bytes = std::fs::read(path).map_err(|source| ImportError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_lidar_bin(&bytes).map_err(|(offset, reason)| ImportError::File {
        path: path.to_path_buf(),
        offset,
        reason,
    })
}

/// [`read_lidar_bin`] on bytes: `Err((offset, reason))`.
pub fn parse_lidar_bin(bytes: &[u8]) -> Result<Vec<RawLidarPoint>, (u64, String)> {
    const STRIDE: usize = 20;
    if !bytes.len().is_multiple_of(STRIDE) {
        let whole = bytes.len() / STRIDE * STRIDE;
        return Err((
            whole as u64,
            format!(
                "{} bytes is not a whole number of 20-byte points (truncated?)",
                bytes.len()
            ),
        ));
    }
    Ok(bytes
        .chunks_exact(STRIDE)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            RawLidarPoint {
                xyz: [f(0), f(4), f(8)],
                intensity: f(12),
                ring: f(16),
            }
        })
        .collect())
}

/// One radar detection as stored (Continental ARS 408), the fields the import uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawRadarPoint {
    /// Sensor frame (x forward, y left, z up), metres.
    pub xyz: [f32; 3],
    /// Radar cross section, dBsm.
    pub rcs: f32,
    /// Velocity relative to the sensor, x and y, m/s (not ego-motion compensated).
    pub vxy: [f32; 2],
}

/// Reads a binary radar PCD (`DATA binary`); fields are found by name in the header.
pub fn read_radar_pcd(path: &Path) -> Result<Vec<RawRadarPoint>, ImportError> {
    let bytes = std::fs::read(path).map_err(|source| ImportError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_radar_pcd(&bytes).map_err(|(offset, reason)| ImportError::File {
        path: path.to_path_buf(),
        offset,
        reason,
    })
}

/// A field of a PCD header: byte offset in a record, size and type letter (`F`, `I`, `U`).
#[derive(Debug, Clone, Copy)]
struct Field {
    offset: usize,
    size: usize,
    kind: u8,
}

/// [`read_radar_pcd`] on bytes: `Err((offset, reason))`.
pub fn parse_radar_pcd(bytes: &[u8]) -> Result<Vec<RawRadarPoint>, (u64, String)> {
    let mut names: Vec<String> = Vec::new();
    let (mut sizes, mut types, mut counts) = (Vec::new(), Vec::new(), Vec::new());
    let mut points: Option<usize> = None;
    let mut pos = 0usize;
    let data_start = loop {
        let Some(nl) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            return Err((pos as u64, "header ends before `DATA`".into()));
        };
        let line = std::str::from_utf8(&bytes[pos..pos + nl])
            .map_err(|_| (pos as u64, "header line is not text".to_string()))?
            .trim();
        let line_at = pos as u64;
        pos += nl + 1;
        let mut words = line.split_whitespace();
        let key = words.next().unwrap_or("");
        let rest: Vec<&str> = words.collect();
        let numbers = |what: &str| -> Result<Vec<usize>, (u64, String)> {
            rest.iter()
                .map(|w| {
                    w.parse()
                        .map_err(|_| (line_at, format!("{what}: {w:?} is not a number")))
                })
                .collect()
        };
        match key {
            "FIELDS" => names = rest.iter().map(|s| s.to_string()).collect(),
            "SIZE" => sizes = numbers("SIZE")?,
            "TYPE" => {
                types = rest
                    .iter()
                    .map(|s| s.as_bytes().first().copied().unwrap_or(0))
                    .collect()
            }
            "COUNT" => counts = numbers("COUNT")?,
            "POINTS" => points = numbers("POINTS")?.first().copied(),
            "DATA" => {
                if rest.first() != Some(&"binary") {
                    return Err((
                        line_at,
                        format!("DATA {}: only binary PCD is read", rest.join(" ")),
                    ));
                }
                break pos;
            }
            _ => {}
        }
    };
    if names.is_empty() || sizes.len() != names.len() || types.len() != names.len() {
        return Err((0, "FIELDS, SIZE and TYPE differ in length".into()));
    }
    if counts.is_empty() {
        counts = vec![1; names.len()];
    }
    let mut fields = std::collections::HashMap::new();
    let mut stride = 0usize;
    for (i, name) in names.iter().enumerate() {
        fields.insert(
            name.as_str(),
            Field {
                offset: stride,
                size: sizes[i],
                kind: types[i],
            },
        );
        stride += sizes[i] * counts.get(i).copied().unwrap_or(1);
    }
    let field = |name: &str| -> Result<Field, (u64, String)> {
        let f = fields
            .get(name)
            .copied()
            .ok_or_else(|| (0, format!("no field `{name}`")))?;
        if f.kind != b'F' || f.size != 4 {
            return Err((0, format!("field `{name}` is not a 4-byte float")));
        }
        Ok(f)
    };
    let [x, y, z, rcs, vx, vy] = ["x", "y", "z", "rcs", "vx", "vy"].map(field);
    let (x, y, z, rcs, vx, vy) = (x?, y?, z?, rcs?, vx?, vy?);
    let n = points.ok_or_else(|| (0, "no POINTS line".to_string()))?;
    let data = &bytes[data_start..];
    if stride == 0 || data.len() < n * stride {
        let whole = data.len() / stride.max(1);
        return Err((
            (data_start + whole * stride) as u64,
            format!(
                "{n} points of {stride} bytes announced, {} bytes present (truncated?)",
                data.len()
            ),
        ));
    }
    Ok(data
        .chunks_exact(stride)
        .take(n)
        .map(|r| {
            let f = |f: Field| {
                let o = f.offset;
                f32::from_le_bytes([r[o], r[o + 1], r[o + 2], r[o + 3]])
            };
            RawRadarPoint {
                xyz: [f(x), f(y), f(z)],
                rcs: f(rcs),
                vxy: [f(vx), f(vy)],
            }
        })
        // nuScenes writes an empty scan as one NaN point.
        .filter(|p| p.xyz.iter().all(|v| v.is_finite()))
        .collect())
}

/// A binary radar PCD of `points` with nuScenes' 18 fields (the others written as 0), as the
/// devkit reads them: an empty scan as one NaN point, and a byte after the data (its reader
/// wants one).
pub fn write_radar_pcd(points: &[RawRadarPoint]) -> Vec<u8> {
    let empty = [RawRadarPoint {
        xyz: [f32::NAN; 3],
        rcs: f32::NAN,
        vxy: [f32::NAN; 2],
    }];
    let points = if points.is_empty() {
        &empty[..]
    } else {
        points
    };
    let mut out = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n\
         FIELDS x y z dyn_prop id rcs vx vy vx_comp vy_comp is_quality_valid ambig_state x_rms y_rms invalid_state pdh0 vx_rms vy_rms\n\
         SIZE 4 4 4 1 2 4 4 4 4 4 1 1 1 1 1 1 1 1\n\
         TYPE F F F I I F F F F F I I I I I I I I\n\
         COUNT 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1\n\
         WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n",
        n = points.len()
    )
    .into_bytes();
    for p in points {
        for v in [p.xyz[0], p.xyz[1], p.xyz[2]] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&[0u8; 3]); // dyn_prop, id
        out.extend_from_slice(&p.rcs.to_le_bytes());
        out.extend_from_slice(&p.vxy[0].to_le_bytes());
        out.extend_from_slice(&p.vxy[1].to_le_bytes());
        out.extend_from_slice(&[0u8; 8]); // vx_comp, vy_comp
        out.extend_from_slice(&[0u8; 8]); // the 1-byte fields
    }
    out.push(b'\n');
    out
}

/// A `.pcd.bin` of `points`, for fixtures and tests.
pub fn write_lidar_bin(points: &[RawLidarPoint]) -> Vec<u8> {
    let mut out = Vec::with_capacity(points.len() * 20);
    for p in points {
        for v in [p.xyz[0], p.xyz[1], p.xyz[2], p.intensity, p.ring] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lidar_bin_round_trips_and_a_cut_file_names_the_offset() {
        let pts = vec![
            RawLidarPoint {
                xyz: [1.0, -2.0, 0.5],
                intensity: 17.0,
                ring: 3.0,
            },
            RawLidarPoint {
                xyz: [f32::NAN, 4.0, 1.0],
                intensity: 255.0,
                ring: 31.0,
            },
        ];
        let bytes = write_lidar_bin(&pts);
        let back = parse_lidar_bin(&bytes).unwrap();
        assert_eq!(back[0], pts[0]);
        assert!(back[1].xyz[0].is_nan() && back[1].ring == 31.0);
        let (offset, reason) = parse_lidar_bin(&bytes[..33]).unwrap_err();
        assert_eq!(offset, 20);
        assert!(reason.contains("truncated"), "{reason}");
    }

    #[test]
    fn radar_pcd_round_trips_and_a_cut_file_names_the_offset() {
        let pts = vec![
            RawRadarPoint {
                xyz: [20.0, 1.5, 0.3],
                rcs: 7.5,
                vxy: [-3.0, 0.25],
            },
            RawRadarPoint {
                xyz: [55.0, -8.0, 0.0],
                rcs: -2.0,
                vxy: [0.0, 1.0],
            },
        ];
        let bytes = write_radar_pcd(&pts);
        assert_eq!(parse_radar_pcd(&bytes).unwrap(), pts);
        // An empty scan is written as one NaN point (as nuScenes does) and reads back empty.
        assert!(parse_radar_pcd(&write_radar_pcd(&[])).unwrap().is_empty());
        // The records, then the one byte the devkit's reader wants after them.
        let header = bytes.len() - 2 * 43 - 1;
        let (offset, reason) = parse_radar_pcd(&bytes[..bytes.len() - 10]).unwrap_err();
        assert_eq!(offset as usize, header + 43);
        assert!(reason.contains("truncated"), "{reason}");
        let ascii = String::from_utf8_lossy(&bytes[..header]).replace("binary", "ascii");
        assert!(
            parse_radar_pcd(ascii.as_bytes())
                .unwrap_err()
                .1
                .contains("only binary")
        );
    }
}
