//! Frames on disk: 16-bit single-channel TIFF thermal frames (uncompressed, LZW or deflate),
//! and the pose log that goes with a folder of them (one CSV line per frame).

use crate::camera::Pose;
use chrono::{DateTime, Utc};
use std::path::{Path, PathBuf};

/// Why a frame or the pose log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Not a 16-bit single-channel TIFF.
    #[error("{path}: {message}")]
    Tiff {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A bad pose line.
    #[error("{path} line {line}: {message}")]
    Pose {
        /// The file.
        path: PathBuf,
        /// The line, from 1.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// Opens and decodes a TIFF: (width, height, samples), any sample type.
fn decode_tiff(path: &Path) -> Result<(u32, u32, tiff::decoder::DecodingResult), FrameError> {
    let bad = |e: tiff::TiffError| FrameError::Tiff {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file = std::fs::File::open(path).map_err(|source| FrameError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut dec = tiff::decoder::Decoder::new(std::io::BufReader::new(file)).map_err(bad)?;
    let (w, h) = dec.dimensions().map_err(bad)?;
    Ok((w, h, dec.read_image().map_err(bad)?))
}

/// Writes an uncompressed TIFF of colour type `C`.
fn encode_tiff<C: tiff::encoder::colortype::ColorType>(
    path: &Path,
    width: u32,
    height: u32,
    data: &[C::Inner],
) -> Result<(), FrameError>
where
    [C::Inner]: tiff::encoder::TiffValue,
{
    let bad = |e: tiff::TiffError| FrameError::Tiff {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file = std::fs::File::create(path).map_err(|source| FrameError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    tiff::encoder::TiffEncoder::new(std::io::BufWriter::new(file))
        .map_err(bad)?
        .write_image::<C>(width, height, data)
        .map_err(bad)
}

fn wrong_kind(path: &Path, message: &str) -> FrameError {
    FrameError::Tiff {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Reads a 16-bit single-channel TIFF: (width, height, counts row-major).
pub fn read_tiff16(path: &Path) -> Result<(u32, u32, Vec<u16>), FrameError> {
    match decode_tiff(path)? {
        (w, h, tiff::decoder::DecodingResult::U16(v)) if v.len() == (w * h) as usize => {
            Ok((w, h, v))
        }
        (_, _, tiff::decoder::DecodingResult::U16(_)) => Err(wrong_kind(
            path,
            "more than one channel; a thermal frame has one",
        )),
        _ => Err(wrong_kind(
            path,
            "not 16-bit samples; a radiometric frame is 16-bit",
        )),
    }
}

/// Writes a 16-bit single-channel TIFF (uncompressed).
pub fn write_tiff16(
    path: &Path,
    width: u32,
    height: u32,
    counts: &[u16],
) -> Result<(), FrameError> {
    encode_tiff::<tiff::encoder::colortype::Gray16>(path, width, height, counts)
}

/// Reads an 8-bit RGB TIFF (the payload's visible frame): (width, height, RGB interleaved).
pub fn read_tiff_rgb8(path: &Path) -> Result<(u32, u32, Vec<u8>), FrameError> {
    match decode_tiff(path)? {
        (w, h, tiff::decoder::DecodingResult::U8(v)) if v.len() == (w * h * 3) as usize => {
            Ok((w, h, v))
        }
        _ => Err(wrong_kind(path, "not an 8-bit RGB image")),
    }
}

/// Writes an 8-bit RGB TIFF (uncompressed).
pub fn write_tiff_rgb8(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), FrameError> {
    encode_tiff::<tiff::encoder::colortype::RGB8>(path, width, height, rgb)
}

/// One line of the pose log.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseLine {
    /// The frame's file name, relative to the frames folder.
    pub file: String,
    /// When it was taken.
    pub captured: DateTime<Utc>,
    /// The pose.
    pub pose: Pose,
    /// The GNSS receiver's horizontal error at the frame, m (1σ per axis), from the
    /// optional last column [`POSE_ACCURACY_COLUMN`]; `None` without it or when empty.
    pub h_accuracy_m: Option<f64>,
}

/// The optional last column of a pose log: the receiver's horizontal error at each frame,
/// m (1σ; about 0.03 with an RTK fix, 1–2 without; empty where unknown), so that the
/// detections state their position error frame by frame (an RTK fix lost over part of a
/// plant).
pub const POSE_ACCURACY_COLUMN: &str = "h_accuracy_m";

/// The header of a pose log (the columns, in order).
pub const POSE_COLUMNS: &str = "file,captured_utc,lat_deg,lon_deg,h_ellipsoid_m,altitude_agl_m,roll_deg,pitch_deg,yaw_deg,gimbal_pitch_deg,gimbal_yaw_deg,gimbal_roll_deg";

/// Reads a pose log: the header [`POSE_COLUMNS`] (with [`POSE_ACCURACY_COLUMN`] after it or
/// not), then one line per frame.
pub fn read_poses(path: &Path) -> Result<Vec<PoseLine>, FrameError> {
    let text = std::fs::read_to_string(path).map_err(|source| FrameError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let err = |line: usize, message: String| FrameError::Pose {
        path: path.to_path_buf(),
        line,
        message,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let with_accuracy = format!("{POSE_COLUMNS},{POSE_ACCURACY_COLUMN}");
    let header = lines.next().map(|(_, h)| h.trim());
    let columns = if header == Some(POSE_COLUMNS) {
        12
    } else if header == Some(with_accuracy.as_str()) {
        13
    } else {
        let want = format!("`{POSE_COLUMNS}`, optionally with `,{POSE_ACCURACY_COLUMN}`");
        return Err(err(1, format!("the header must be {want}")));
    };
    lines
        .map(|(i, l)| {
            let f: Vec<&str> = l.split(',').map(str::trim).collect();
            if f.len() != columns {
                return Err(err(
                    i + 1,
                    format!("{} fields, the header has {columns}", f.len()),
                ));
            }
            let h_accuracy_m = match f.get(12) {
                None | Some(&"") => None,
                Some(v) => Some(
                    v.parse::<f64>()
                        .ok()
                        .filter(|x| *x > 0.0 && *x <= pvfleet_core::report::MAX_POS_SIGMA_M)
                        .ok_or_else(|| {
                            err(
                                i + 1,
                                format!(
                                    "{POSE_ACCURACY_COLUMN} {v:?}: metres, above 0 and at most {}",
                                    pvfleet_core::report::MAX_POS_SIGMA_M
                                ),
                            )
                        })?,
                ),
            };
            let captured = DateTime::parse_from_rfc3339(f[1])
                .map_err(|e| err(i + 1, format!("captured_utc {:?}: {e}", f[1])))?
                .to_utc();
            let mut n = [0.0f64; 10];
            for (k, v) in f[2..12].iter().enumerate() {
                n[k] = v
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| {
                        err(i + 1, format!("column {} is not a number: {v:?}", k + 3))
                    })?;
            }
            if !(-90.0..=90.0).contains(&n[0]) || !(-180.0..=180.0).contains(&n[1]) || n[3] <= 0.0 {
                return Err(err(
                    i + 1,
                    "latitude, longitude or height above ground out of range".into(),
                ));
            }
            Ok(PoseLine {
                file: f[0].to_string(),
                captured,
                pose: Pose {
                    lat_deg: n[0],
                    lon_deg: n[1],
                    h_ellipsoid_m: n[2],
                    altitude_agl_m: n[3],
                    roll_deg: n[4],
                    pitch_deg: n[5],
                    yaw_deg: n[6],
                    gimbal_pitch_deg: n[7],
                    gimbal_yaw_deg: n[8],
                    gimbal_roll_deg: n[9],
                },
                h_accuracy_m,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_round_trips_through_tiff() {
        let dir = std::env::temp_dir().join(format!("pvfleet-tiff-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.tif");
        let counts: Vec<u16> = (0..64 * 48).map(|i| (i * 13 % 65521) as u16).collect();
        write_tiff16(&path, 64, 48, &counts).unwrap();
        assert_eq!(read_tiff16(&path).unwrap(), (64, 48, counts));
        std::fs::write(dir.join("bad.tif"), b"not a tiff").unwrap();
        assert!(read_tiff16(&dir.join("bad.tif")).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn pose_logs_parse_and_bad_lines_say_where() {
        let dir = std::env::temp_dir().join(format!("pvfleet-poses-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("poses.csv");
        std::fs::write(
            &path,
            format!(
                "{POSE_COLUMNS}\nf0.tif,2026-06-01T09:00:00Z,49.4,26.98,330,10,0,0,90,-90,0,0\n"
            ),
        )
        .unwrap();
        let p = read_poses(&path).unwrap();
        assert_eq!((p[0].file.as_str(), p[0].pose.yaw_deg), ("f0.tif", 90.0));
        std::fs::write(
            &path,
            format!("{POSE_COLUMNS}\nf0.tif,2026-06-01T09:00:00Z,49.4,x,330,10,0,0,90,-90,0,0\n"),
        )
        .unwrap();
        let e = read_poses(&path).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("column 4"), "{e}");
        // The optional accuracy column: a value, or empty where the receiver gave none.
        std::fs::write(
            &path,
            format!(
                "{POSE_COLUMNS},{POSE_ACCURACY_COLUMN}\nf0.tif,2026-06-01T09:00:00Z,49.4,26.98,330,10,0,0,90,-90,0,0,1.5\nf1.tif,2026-06-01T09:00:01Z,49.4,26.98,330,10,0,0,90,-90,0,0,\n"
            ),
        )
        .unwrap();
        let p = read_poses(&path).unwrap();
        assert_eq!((p[0].h_accuracy_m, p[1].h_accuracy_m), (Some(1.5), None));
        for bad in ["0", "-1", "x", "NaN", "51"] {
            std::fs::write(
                &path,
                format!(
                    "{POSE_COLUMNS},{POSE_ACCURACY_COLUMN}\nf0.tif,2026-06-01T09:00:00Z,49.4,26.98,330,10,0,0,90,-90,0,0,{bad}\n"
                ),
            )
            .unwrap();
            let e = read_poses(&path).unwrap_err().to_string();
            assert!(
                e.contains("line 2") && e.contains(POSE_ACCURACY_COLUMN),
                "{bad}: {e}"
            );
        }
        // Without the column in the header, a 13th field is one too many.
        std::fs::write(
            &path,
            format!("{POSE_COLUMNS}\nf0.tif,2026-06-01T09:00:00Z,49.4,26.98,330,10,0,0,90,-90,0,0,1.5\n"),
        )
        .unwrap();
        let e = read_poses(&path).unwrap_err().to_string();
        assert!(e.contains("13 fields, the header has 12"), "{e}");
        std::fs::write(&path, "file,when\n").unwrap();
        assert!(read_poses(&path)
            .unwrap_err()
            .to_string()
            .contains("header"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
