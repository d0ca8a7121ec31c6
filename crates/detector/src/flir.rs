//! FLIR radiometric files as cameras write them: the **FFF** file (a record directory over
//! raw counts, the camera's calibration and the scene, GPS) and the **radiometric JPEG**
//! (the same FFF split over APP1 segments tagged `FLIR\0`, beside a visible preview). Pure:
//! bytes in, values out.
//!
//! The layout follows the format as exiftool documents it (`Image::ExifTool::FLIR`): a
//! 64-byte header `FFF\0` with the record directory's offset and length (big-endian), 32-byte
//! directory entries (type, subtype, version, id, offset, length), and per record its own byte
//! order (found from a field that must be small). Records read: raw data (type 1: width,
//! height, then 16-bit counts, raw or as a PNG), camera info (type 0x20: emissivity, object
//! distance, reflected, atmospheric and IR-window temperatures, window transmission,
//! humidity, Planck R1/R2/B/F/O, the atmospheric constants, camera and lens, time) and GPS
//! (type 0x2b). Other records (palette, picture-in-picture, measurement tools) are skipped.

use crate::radiometry::{PlanckProfile, Radiometry, Scene};

/// Kelvin at 0 °C.
const KELVIN: f64 = 273.15;

/// Why a file could not be read as a FLIR radiometric frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FlirError {
    /// Neither an FFF file nor a JPEG.
    #[error("not a FLIR file: it starts with neither FFF nor a JPEG marker")]
    NotFlir,
    /// A JPEG without FLIR APP1 segments (a plain or palette-rendered picture).
    #[error("not radiometric: the JPEG carries no FLIR APP1 segments (a plain or palette-rendered picture; DJI R-JPEGs need DJI's SDK, export TIFFs)")]
    NotRadiometric,
    /// The file ends before a structure it announces.
    #[error("truncated: {what} needs {need} bytes at offset {at}, the file has {have}")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Where.
        at: usize,
        /// Bytes it needs from there.
        need: usize,
        /// Bytes the file has.
        have: usize,
    },
    /// A record the frame needs is missing.
    #[error("no {0} record: the file holds no radiometric frame")]
    Missing(&'static str),
    /// A record whose content makes no sense (an unknown layout or byte order).
    #[error("unknown {what} record: {why}")]
    UnknownRecord {
        /// Which record.
        what: &'static str,
        /// Why.
        why: String,
    },
    /// The APP1 segments do not make one FFF (missing or repeated parts).
    #[error("the JPEG's FLIR segments are incomplete: {0}")]
    Segments(String),
}

/// The camera info record: calibration, scene and identity, as the camera wrote them
/// (temperatures in °C, humidity in %).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    /// Emissivity.
    pub emissivity: f64,
    /// Object distance, m.
    pub object_distance_m: f64,
    /// Reflected apparent temperature, °C.
    pub reflected_c: f64,
    /// Atmospheric temperature, °C.
    pub atmospheric_c: f64,
    /// IR window temperature, °C.
    pub ir_window_c: f64,
    /// IR window transmission.
    pub ir_window_transmission: f64,
    /// Relative humidity, %.
    pub relative_humidity_pct: f64,
    /// Planck R1.
    pub planck_r1: f64,
    /// Planck R2.
    pub planck_r2: f64,
    /// Planck B.
    pub planck_b: f64,
    /// Planck F.
    pub planck_f: f64,
    /// Planck O.
    pub planck_o: f64,
    /// Atmospheric transmission α1, α2, β1, β2, X.
    pub atmospheric: [f64; 5],
    /// The camera's calibrated range, °C (min, max).
    pub range_c: (f64, f64),
    /// Camera model.
    pub camera_model: String,
    /// Camera part number.
    pub camera_part_number: String,
    /// Camera serial number.
    pub camera_serial_number: String,
    /// Camera software.
    pub camera_software: String,
    /// Lens model.
    pub lens_model: String,
    /// Horizontal field of view, degrees.
    pub field_of_view_deg: f64,
    /// Median of the raw counts.
    pub raw_value_median: u16,
    /// Range of the raw counts.
    pub raw_value_range: u16,
    /// When the frame was taken, with the camera's UTC offset.
    pub taken: Option<chrono::DateTime<chrono::FixedOffset>>,
    /// Focus distance, m.
    pub focus_distance_m: f64,
    /// Frame rate, Hz.
    pub frame_rate: u16,
}

/// The GPS record.
#[derive(Debug, Clone, PartialEq)]
pub struct GpsInfo {
    /// Whether the fix was valid.
    pub valid: bool,
    /// Latitude, degrees (north positive).
    pub latitude_deg: f64,
    /// Longitude, degrees (east positive).
    pub longitude_deg: f64,
    /// Altitude, m.
    pub altitude_m: f64,
    /// Ground speed, as the camera states it (its unit in `speed_ref`: K km/h, M mph, N knots).
    pub speed: f64,
    /// The speed's unit reference.
    pub speed_ref: String,
    /// Track over ground, degrees.
    pub track_deg: f64,
    /// Map datum.
    pub map_datum: String,
}

/// One radiometric frame with what the camera recorded about it.
#[derive(Debug, Clone, PartialEq)]
pub struct FlirFrame {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Raw counts, row-major.
    pub raw: Vec<u16>,
    /// Whether the counts were stored as a PNG.
    pub png: bool,
    /// Calibration, scene and identity.
    pub camera: CameraInfo,
    /// The GPS record, where the camera wrote one.
    pub gps: Option<GpsInfo>,
}

impl FlirFrame {
    /// The conversion of this frame's counts to °C with its own calibration and scene
    /// (FLIR's model: docs of [`crate::radiometry`]).
    pub fn radiometry(&self) -> Radiometry {
        let c = &self.camera;
        Radiometry::Planck {
            profile: PlanckProfile {
                name: format!("{} {}", c.camera_model, c.camera_serial_number)
                    .trim()
                    .to_string(),
                version: 1,
                r1: c.planck_r1,
                r2: c.planck_r2,
                b: c.planck_b,
                f: c.planck_f,
                o: c.planck_o,
                atm: c.atmospheric,
            },
            scene: Scene {
                emissivity: c.emissivity,
                reflected_c: c.reflected_c,
                air_c: c.atmospheric_c,
                rh_pct: c.relative_humidity_pct,
                distance_m: c.object_distance_m,
                window_c: c.ir_window_c,
                window_transmission: c.ir_window_transmission,
            },
        }
    }
}

/// Reads a FLIR file: an FFF file, or a radiometric JPEG (by its first bytes).
pub fn read(bytes: &[u8]) -> Result<FlirFrame, FlirError> {
    if bytes.starts_with(b"FFF\0") {
        parse_fff(bytes)
    } else if bytes.starts_with(&[0xff, 0xd8]) {
        parse_fff(&fff_of_jpeg(bytes)?)
    } else {
        Err(FlirError::NotFlir)
    }
}

/// A little reader over one record, in the record's byte order.
struct Fields<'a> {
    b: &'a [u8],
    base: usize,
    little: bool,
    total: usize,
}

impl Fields<'_> {
    fn bytes(&self, what: &'static str, at: usize, n: usize) -> Result<&[u8], FlirError> {
        self.b.get(at..at + n).ok_or(FlirError::Truncated {
            what,
            at: self.base + at,
            need: n,
            have: self.total,
        })
    }
    fn u16(&self, what: &'static str, at: usize) -> Result<u16, FlirError> {
        let x: [u8; 2] = self.bytes(what, at, 2)?.try_into().expect("two bytes");
        Ok(if self.little {
            u16::from_le_bytes(x)
        } else {
            u16::from_be_bytes(x)
        })
    }
    fn u32(&self, what: &'static str, at: usize) -> Result<u32, FlirError> {
        let x: [u8; 4] = self.bytes(what, at, 4)?.try_into().expect("four bytes");
        Ok(if self.little {
            u32::from_le_bytes(x)
        } else {
            u32::from_be_bytes(x)
        })
    }
    fn i32(&self, what: &'static str, at: usize) -> Result<i32, FlirError> {
        self.u32(what, at).map(|v| v as i32)
    }
    fn f32(&self, what: &'static str, at: usize) -> Result<f64, FlirError> {
        self.u32(what, at).map(|v| f32::from_bits(v) as f64)
    }
    fn f64(&self, what: &'static str, at: usize) -> Result<f64, FlirError> {
        let x: [u8; 8] = self.bytes(what, at, 8)?.try_into().expect("eight bytes");
        Ok(if self.little {
            f64::from_le_bytes(x)
        } else {
            f64::from_be_bytes(x)
        })
    }
    /// A NUL-terminated string field of `n` bytes (lossy UTF-8, trimmed).
    fn text(&self, what: &'static str, at: usize, n: usize) -> Result<String, FlirError> {
        let raw = self.bytes(what, at, n)?;
        let end = raw.iter().position(|&c| c == 0).unwrap_or(n);
        Ok(String::from_utf8_lossy(&raw[..end]).trim().to_string())
    }
}

/// A record's fields, in the byte order where its first 16-bit value is small (FLIR writes
/// each record in the camera's order, and the raw data and camera info records begin with
/// 2, the GPS record with its 0-or-1 validity).
fn fields<'a>(
    file: &'a [u8],
    what: &'static str,
    offset: usize,
    len: usize,
) -> Result<Fields<'a>, FlirError> {
    let b = file
        .get(offset..offset.saturating_add(len))
        .ok_or(FlirError::Truncated {
            what,
            at: offset,
            need: len,
            have: file.len(),
        })?;
    let mut f = Fields {
        b,
        base: offset,
        little: true,
        total: file.len(),
    };
    let v = f.u16(what, 0)?;
    if v >= 0x100 {
        f.little = false;
        if f.u16(what, 0)? >= 0x100 {
            return Err(FlirError::UnknownRecord {
                what,
                why: format!("its byte-order field reads {v:#06x} either way"),
            });
        }
    }
    Ok(f)
}

/// Parses an FFF file.
pub fn parse_fff(file: &[u8]) -> Result<FlirFrame, FlirError> {
    if !file.starts_with(b"FFF\0") {
        return Err(FlirError::NotFlir);
    }
    let head = Fields {
        b: file,
        base: 0,
        little: false,
        total: file.len(),
    };
    let dir_offset = head.u32("the header", 24)? as usize;
    let entries = head.u32("the header", 28)? as usize;
    if entries > 4096 {
        return Err(FlirError::UnknownRecord {
            what: "directory",
            why: format!("{entries} entries"),
        });
    }
    let (mut raw, mut camera, mut gps) = (None, None, None);
    for k in 0..entries {
        let at = dir_offset + 32 * k;
        let kind = head.u16("a directory entry", at)?;
        let offset = head.u32("a directory entry", at + 12)? as usize;
        let len = head.u32("a directory entry", at + 16)? as usize;
        match kind {
            0x01 if raw.is_none() => raw = Some(raw_data(file, offset, len)?),
            0x20 if camera.is_none() => camera = Some(camera_info(file, offset, len)?),
            0x2b if gps.is_none() => gps = Some(gps_info(file, offset, len)?),
            _ => {}
        }
    }
    let (width, height, raw, png) = raw.ok_or(FlirError::Missing("raw data"))?;
    Ok(FlirFrame {
        width,
        height,
        raw,
        png,
        camera: camera.ok_or(FlirError::Missing("camera info"))?,
        gps,
    })
}

/// The raw data record: `(width, height, counts, stored as PNG)`.
fn raw_data(
    file: &[u8],
    offset: usize,
    len: usize,
) -> Result<(u32, u32, Vec<u16>, bool), FlirError> {
    let f = fields(file, "raw data", offset, len)?;
    let (w, h) = (
        f.u16("raw data", 2)? as usize,
        f.u16("raw data", 4)? as usize,
    );
    if w == 0 || h == 0 {
        return Err(FlirError::UnknownRecord {
            what: "raw data",
            why: format!("a {w} × {h} image"),
        });
    }
    let data = &f.b[32.min(f.b.len())..];
    if data.starts_with(b"\x89PNG") {
        let counts = png_counts(data, w, h)?;
        return Ok((w as u32, h as u32, counts, true));
    }
    let pixels = f.bytes("raw counts", 32, w * h * 2)?;
    let counts = pixels
        .chunks_exact(2)
        .map(|p| {
            if f.little {
                u16::from_le_bytes([p[0], p[1]])
            } else {
                u16::from_be_bytes([p[0], p[1]])
            }
        })
        .collect();
    Ok((w as u32, h as u32, counts, false))
}

/// Counts stored as a 16-bit greyscale PNG. FLIR writes the samples little-endian inside
/// the (big-endian) PNG, so each decoded sample is byte-swapped.
fn png_counts(data: &[u8], w: usize, h: usize) -> Result<Vec<u16>, FlirError> {
    let bad = |why: String| FlirError::UnknownRecord {
        what: "raw data (PNG)",
        why,
    };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(data));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(|e| bad(e.to_string()))?;
    let info = reader.info();
    if info.bit_depth != png::BitDepth::Sixteen || info.color_type != png::ColorType::Grayscale {
        return Err(bad(format!(
            "{:?} {:?}, not 16-bit greyscale",
            info.bit_depth, info.color_type
        )));
    }
    if (info.width as usize, info.height as usize) != (w, h) {
        return Err(bad(format!(
            "{} × {} inside a {w} × {h} record",
            info.width, info.height
        )));
    }
    let mut buf = vec![
        0u8;
        reader
            .output_buffer_size()
            .ok_or_else(|| bad("too large".into()))?
    ];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(e.to_string()))?;
    Ok(buf[..frame.buffer_size()]
        .chunks_exact(2)
        .map(|p| u16::from_le_bytes([p[0], p[1]]))
        .collect())
}

fn camera_info(file: &[u8], offset: usize, len: usize) -> Result<CameraInfo, FlirError> {
    let what = "camera info";
    let f = fields(file, what, offset, len)?;
    let c = |at| f.f32(what, at).map(|k| k - KELVIN);
    let rh = f.f32(what, 0x3c)?;
    let taken = {
        let secs = f.u32(what, 0x384)? as i64;
        let ms = f.u32(what, 0x388)? as i64;
        let tz_min = f.u16(what, 0x38c)? as i16 as i32;
        // The zone is stored as minutes to add to local time to get UTC (−60: UTC+1).
        chrono::FixedOffset::east_opt(-tz_min * 60).and_then(|tz| {
            chrono::DateTime::from_timestamp(secs, (ms.clamp(0, 999) * 1_000_000) as u32)
                .map(|t| t.with_timezone(&tz))
        })
    };
    Ok(CameraInfo {
        emissivity: f.f32(what, 0x20)?,
        object_distance_m: f.f32(what, 0x24)?,
        reflected_c: c(0x28)?,
        atmospheric_c: c(0x2c)?,
        ir_window_c: c(0x30)?,
        ir_window_transmission: f.f32(what, 0x34)?,
        // Stored as a fraction by current cameras, as % by some older ones.
        relative_humidity_pct: if rh > 2.0 { rh } else { rh * 100.0 },
        planck_r1: f.f32(what, 0x58)?,
        planck_b: f.f32(what, 0x5c)?,
        planck_f: f.f32(what, 0x60)?,
        atmospheric: [
            f.f32(what, 0x70)?,
            f.f32(what, 0x74)?,
            f.f32(what, 0x78)?,
            f.f32(what, 0x7c)?,
            f.f32(what, 0x80)?,
        ],
        range_c: (c(0x94)?, c(0x90)?),
        camera_model: f.text(what, 0xd4, 32)?,
        camera_part_number: f.text(what, 0xf4, 16)?,
        camera_serial_number: f.text(what, 0x104, 16)?,
        camera_software: f.text(what, 0x114, 16)?,
        lens_model: f.text(what, 0x170, 32)?,
        field_of_view_deg: f.f32(what, 0x1b4)?,
        planck_o: f.i32(what, 0x308)? as f64,
        planck_r2: f.f32(what, 0x30c)?,
        raw_value_median: f.u16(what, 0x338)?,
        raw_value_range: f.u16(what, 0x33c)?,
        taken,
        focus_distance_m: f.f32(what, 0x45c)?,
        frame_rate: f.u16(what, 0x464)?,
    })
}

fn gps_info(file: &[u8], offset: usize, len: usize) -> Result<GpsInfo, FlirError> {
    let what = "GPS";
    // The first field (valid, 0 or 1, 32 bits) tells the byte order by its low half.
    let mut f = fields(file, what, offset, len)?;
    if f.u32(what, 0)? > 1 {
        f.little = !f.little;
    }
    let lat_ref = f.text(what, 0x08, 2)?;
    let lon_ref = f.text(what, 0x0a, 2)?;
    let sign = |r: &str, neg: &str| {
        if r.eq_ignore_ascii_case(neg) {
            -1.0
        } else {
            1.0
        }
    };
    let lat = f.f64(what, 0x10)?.abs() * sign(&lat_ref, "S");
    let lon = f.f64(what, 0x18)?.abs() * sign(&lon_ref, "W");
    if !(lat.abs() <= 90.0 && lon.abs() <= 180.0) {
        return Err(FlirError::UnknownRecord {
            what,
            why: format!("position {lat}, {lon}"),
        });
    }
    Ok(GpsInfo {
        valid: f.u32(what, 0)? == 1,
        latitude_deg: lat,
        longitude_deg: lon,
        altitude_m: f.f32(what, 0x20)?,
        speed_ref: f.text(what, 0x44, 2)?,
        speed: f.f32(what, 0x4c)?,
        track_deg: f.f32(what, 0x50)?,
        map_datum: f.text(what, 0x58, 16)?,
    })
}

/// The FLIR APP1 segment header: `FLIR\0`, version 1, then the part's index and the last
/// part's index.
const APP1_TAG: &[u8; 5] = b"FLIR\0";
/// The most FFF bytes one APP1 segment carries (65,535 less the length field and header).
const APP1_CHUNK: usize = 65_535 - 2 - 8;

/// The FFF file carried in a radiometric JPEG's FLIR APP1 segments, in part order.
pub fn fff_of_jpeg(jpeg: &[u8]) -> Result<Vec<u8>, FlirError> {
    let mut parts: Vec<Option<&[u8]>> = Vec::new();
    let mut last: Option<u8> = None;
    let mut at = 2;
    let trunc = |what, at: usize, need| FlirError::Truncated {
        what,
        at,
        need,
        have: jpeg.len(),
    };
    while at < jpeg.len() {
        if jpeg[at] != 0xff {
            return Err(FlirError::UnknownRecord {
                what: "JPEG",
                why: format!("no marker at offset {at}"),
            });
        }
        let marker = *jpeg.get(at + 1).ok_or(trunc("a JPEG marker", at, 2))?;
        match marker {
            0xff => {
                at += 1; // fill byte
                continue;
            }
            0x01 | 0xd0..=0xd8 => {
                at += 2;
                continue;
            }
            0xd9 | 0xda => break, // the image data: no FLIR segment comes after it
            _ => {}
        }
        let len = u16::from_be_bytes([
            *jpeg.get(at + 2).ok_or(trunc("a JPEG segment", at, 4))?,
            *jpeg.get(at + 3).ok_or(trunc("a JPEG segment", at, 4))?,
        ]) as usize;
        let body = jpeg
            .get(at + 4..at + 2 + len)
            .ok_or(trunc("a JPEG segment", at, len + 2))?;
        if marker == 0xe1 && body.starts_with(APP1_TAG) && body.len() >= 8 {
            let (part, of) = (body[6], body[7]);
            if last.is_some_and(|l| l != of) || part > of {
                return Err(FlirError::Segments(format!(
                    "part {part} of {of} beside parts of {}",
                    last.unwrap_or(of)
                )));
            }
            last = Some(of);
            parts.resize(of as usize + 1, None);
            if parts[part as usize].replace(&body[8..]).is_some() {
                return Err(FlirError::Segments(format!("part {part} twice")));
            }
        }
        at += 2 + len;
    }
    if parts.is_empty() {
        return Err(FlirError::NotRadiometric);
    }
    let mut fff = Vec::new();
    for (k, p) in parts.iter().enumerate() {
        fff.extend_from_slice(p.ok_or_else(|| {
            FlirError::Segments(format!("part {k} of {} is missing", parts.len() - 1))
        })?);
    }
    Ok(fff)
}

/// A radiometric JPEG: `preview` (any JPEG) with `fff` inserted after its SOI as FLIR APP1
/// segments, as FLIR cameras write them. `None` when `preview` is not a JPEG or `fff` needs
/// more than 256 segments.
pub fn radiometric_jpeg(preview: &[u8], fff: &[u8]) -> Option<Vec<u8>> {
    if !preview.starts_with(&[0xff, 0xd8]) {
        return None;
    }
    let chunks: Vec<&[u8]> = fff.chunks(APP1_CHUNK).collect();
    let last = u8::try_from(chunks.len().checked_sub(1)?).ok()?;
    let mut out = Vec::with_capacity(preview.len() + fff.len() + 12 * chunks.len());
    out.extend_from_slice(&preview[..2]);
    for (k, c) in chunks.iter().enumerate() {
        out.extend_from_slice(&[0xff, 0xe1]);
        out.extend_from_slice(&((c.len() + 2 + 8) as u16).to_be_bytes());
        out.extend_from_slice(APP1_TAG);
        out.extend_from_slice(&[1, k as u8, last]);
        out.extend_from_slice(c);
    }
    out.extend_from_slice(&preview[2..]);
    Some(out)
}
