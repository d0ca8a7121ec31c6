//! The FLIR reader on a real camera's file (examples/flir-duo-pro-r/, a FLIR Duo Pro R
//! frame): the metadata as exiftool dumps it, the counts as exiftool extracts them, °C as
//! flirpy converts them (within 0.01 °C at every listed pixel); the same frame as a
//! radiometric JPEG, with big-endian and PNG-compressed counts; and bad files, each
//! refused with its reason.

use pvfleet_detector::flir::{self, FlirError, FlirFrame};
use std::collections::BTreeMap;
use std::path::PathBuf;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../examples/flir-duo-pro-r")
        .join(name)
}

fn fff() -> Vec<u8> {
    std::fs::read(data("frame_000000.fff")).unwrap()
}

fn frame() -> FlirFrame {
    flir::parse_fff(&fff()).unwrap()
}

/// exiftool's dump: `Tag Name : value` lines.
fn exiftool() -> BTreeMap<String, String> {
    std::fs::read_to_string(data("frame_000000.txt"))
        .unwrap()
        .lines()
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

/// Degrees as exiftool prints them: `53 deg 26' 56.06" N`.
fn dms(deg: f64, pos: char, neg: char) -> String {
    let a = deg.abs();
    let d = a.trunc();
    let m = ((a - d) * 60.0).trunc();
    let s = ((a - d) * 60.0 - m) * 60.0;
    format!(
        "{d:.0} deg {m:.0}' {s:.2}\" {}",
        if deg < 0.0 { neg } else { pos }
    )
}

#[test]
fn the_duo_pro_r_frame_reads_as_exiftool_dumps_it() {
    let f = frame();
    let c = &f.camera;
    let g = f.gps.as_ref().expect("the frame has a GPS record");
    let ours: Vec<(&str, String)> = vec![
        ("Raw Thermal Image Width", f.width.to_string()),
        ("Raw Thermal Image Height", f.height.to_string()),
        ("Emissivity", format!("{:.2}", c.emissivity)),
        ("Object Distance", format!("{:.2} m", c.object_distance_m)),
        (
            "Reflected Apparent Temperature",
            format!("{:.1} C", c.reflected_c),
        ),
        (
            "Atmospheric Temperature",
            format!("{:.1} C", c.atmospheric_c),
        ),
        ("IR Window Temperature", format!("{:.1} C", c.ir_window_c)),
        (
            "IR Window Transmission",
            format!("{:.2}", c.ir_window_transmission),
        ),
        (
            "Relative Humidity",
            format!("{:.1} %", c.relative_humidity_pct),
        ),
        ("Planck R1", format!("{}", c.planck_r1)),
        ("Planck B", format!("{}", c.planck_b)),
        ("Planck F", format!("{}", c.planck_f)),
        ("Planck O", format!("{}", c.planck_o)),
        ("Planck R2", format!("{}", c.planck_r2)),
        (
            "Atmospheric Trans Alpha 1",
            format!("{:.6}", c.atmospheric[0]),
        ),
        (
            "Atmospheric Trans Alpha 2",
            format!("{:.6}", c.atmospheric[1]),
        ),
        (
            "Atmospheric Trans Beta 1",
            format!("{:.6}", c.atmospheric[2]),
        ),
        (
            "Atmospheric Trans Beta 2",
            format!("{:.6}", c.atmospheric[3]),
        ),
        ("Atmospheric Trans X", format!("{:.6}", c.atmospheric[4])),
        (
            "Camera Temperature Range Max",
            format!("{:.1} C", c.range_c.1),
        ),
        (
            "Camera Temperature Range Min",
            format!("{:.1} C", c.range_c.0),
        ),
        ("Camera Model", c.camera_model.clone()),
        ("Camera Part Number", c.camera_part_number.clone()),
        ("Camera Serial Number", c.camera_serial_number.clone()),
        ("Camera Software", c.camera_software.clone()),
        ("Lens Model", c.lens_model.clone()),
        ("Field Of View", format!("{:.1} deg", c.field_of_view_deg)),
        ("Raw Value Median", c.raw_value_median.to_string()),
        ("Raw Value Range", c.raw_value_range.to_string()),
        (
            "Date/Time Original",
            c.taken
                .expect("a time")
                .format("%Y:%m:%d %H:%M:%S%.3f%:z")
                .to_string(),
        ),
        ("Focus Distance", format!("{:.1} m", c.focus_distance_m)),
        ("Frame Rate", c.frame_rate.to_string()),
        ("GPS Valid", if g.valid { "Yes" } else { "No" }.into()),
        ("GPS Latitude", dms(g.latitude_deg, 'N', 'S')),
        ("GPS Longitude", dms(g.longitude_deg, 'E', 'W')),
        ("GPS Altitude", format!("{:.2} m", g.altitude_m)),
        ("GPS Speed", format!("{:.2}", g.speed)),
        ("GPS Track", format!("{:.2}", g.track_deg)),
        ("GPS Map Datum", g.map_datum.clone()),
    ];
    let dump = exiftool();
    let wrong: Vec<String> = ours
        .iter()
        .filter(|(k, v)| dump.get(*k) != Some(v))
        .map(|(k, v)| format!("{k}: ours {v:?}, exiftool {:?}", dump.get(*k)))
        .collect();
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
    assert_eq!(ours.len(), 39, "every field compared");
}

#[test]
fn the_counts_are_those_exiftool_extracts() {
    let f = frame();
    let (w, h, raw) =
        pvfleet_detector::frames::read_tiff16(&data("raw_thermal_16bit.tif")).unwrap();
    assert_eq!((f.width, f.height), (w, h));
    assert!(!f.png);
    assert_eq!(f.raw, raw);
}

#[test]
fn celsius_within_a_hundredth_of_flirpy_at_every_listed_pixel() {
    let f = frame();
    let r = f.radiometry();
    let text = std::fs::read_to_string(data("flirpy_reference_every8px.csv")).unwrap();
    let (mut n, mut worst, mut sum) = (0, 0.0f64, 0.0);
    for line in text.lines().skip(1) {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        let (row, col, raw, want) = (v[0] as usize, v[1] as usize, v[2] as u16, v[3]);
        assert_eq!(
            f.raw[row * f.width as usize + col],
            raw,
            "pixel {row},{col}"
        );
        let got = r.celsius(raw).expect("in the calibration");
        let err = (got - want).abs();
        assert!(err < 0.01, "pixel {row},{col}: {got} °C, flirpy {want} °C");
        worst = worst.max(err);
        sum += err;
        n += 1;
    }
    assert_eq!(n, 5120);
    eprintln!(
        "{n} pixels: mean |Δ| {:.4} °C, worst {worst:.4} °C",
        sum / n as f64
    );
    // The one-path model (τ over the whole distance) is what was 0.13 °C off.
    let pvfleet_detector::radiometry::Radiometry::Planck { profile, scene } = &r else {
        unreachable!()
    };
    let whole = profile.transmission(scene.distance_m, scene.air_c, scene.rh_pct);
    let half = profile.transmission(scene.distance_m / 2.0, scene.air_c, scene.rh_pct);
    assert!((whole - half * half).abs() > 1e-3, "{whole} {half}");
}

/// A tiny real JPEG (8 × 8 grey), the visible preview a radiometric JPEG carries.
const PREVIEW: &[u8] = include_bytes!("fixtures/preview_8x8.jpg");

#[test]
fn a_radiometric_jpeg_reads_as_its_fff() {
    let fff = fff();
    let jpeg = flir::radiometric_jpeg(PREVIEW, &fff).unwrap();
    assert!(jpeg.len() > fff.len() && jpeg.starts_with(&[0xff, 0xd8]));
    assert!(
        jpeg.ends_with(&[0xff, 0xd9]),
        "the preview's image data follows"
    );
    let segments = jpeg
        .windows(9)
        .filter(|w| w.starts_with(&[0xff, 0xe1]) && &w[4..9] == b"FLIR\0")
        .count();
    assert_eq!(
        segments,
        fff.len().div_ceil(65_525),
        "FFF split over APP1 segments"
    );
    assert_eq!(flir::fff_of_jpeg(&jpeg).unwrap(), fff);
    assert_eq!(flir::read(&jpeg).unwrap(), frame());
    assert_eq!(flir::read(&fff).unwrap(), frame());
}

/// The FFF with its raw data record replaced by `record` (appended, the directory entry
/// pointed at it).
fn with_raw_record(record: &[u8]) -> Vec<u8> {
    let mut f = fff();
    let dir = u32::from_be_bytes(f[24..28].try_into().unwrap()) as usize;
    assert_eq!(
        u16::from_be_bytes([f[dir], f[dir + 1]]),
        1,
        "entry 0 is the raw data"
    );
    let at = f.len() as u32;
    f[dir + 12..dir + 16].copy_from_slice(&at.to_be_bytes());
    f[dir + 16..dir + 20].copy_from_slice(&(record.len() as u32).to_be_bytes());
    f.extend_from_slice(record);
    f
}

/// The raw data record's 32-byte header, as the camera wrote it.
fn raw_header() -> Vec<u8> {
    let f = fff();
    let dir = u32::from_be_bytes(f[24..28].try_into().unwrap()) as usize;
    let off = u32::from_be_bytes(f[dir + 12..dir + 16].try_into().unwrap()) as usize;
    f[off..off + 32].to_vec()
}

#[test]
fn counts_read_in_either_byte_order_and_from_a_png() {
    let want = frame();
    // Big-endian: every 16-bit field of the header and every count swapped.
    let mut be: Vec<u8> = raw_header().chunks(2).flat_map(|p| [p[1], p[0]]).collect();
    be.extend(want.raw.iter().flat_map(|v| v.to_be_bytes()));
    let got = flir::parse_fff(&with_raw_record(&be)).unwrap();
    assert_eq!(
        (got.raw == want.raw, got.width, got.height),
        (true, 640, 512)
    );

    // PNG: 16-bit greyscale with each sample's bytes little-endian (as FLIR writes it).
    let mut png_bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png_bytes, want.width, want.height);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        let mut w = enc.write_header().unwrap();
        let samples: Vec<u8> = want.raw.iter().flat_map(|v| v.to_le_bytes()).collect();
        w.write_image_data(&samples).unwrap();
    }
    let mut record = raw_header();
    record.extend_from_slice(&png_bytes);
    let got = flir::parse_fff(&with_raw_record(&record)).unwrap();
    assert!(got.png);
    assert!(got.raw == want.raw, "the PNG's counts are the raw ones");
    assert!(png_bytes.len() < want.raw.len() * 2, "and smaller");
}

#[test]
fn bad_files_are_refused_with_their_reason() {
    let fff = fff();
    let err = |bytes: &[u8]| flir::read(bytes).unwrap_err();
    // Truncated: in the directory, and in the counts.
    assert!(
        matches!(err(&fff[..80]), FlirError::Truncated { .. }),
        "{}",
        err(&fff[..80])
    );
    let cut = err(&fff[..100_000]);
    assert!(matches!(cut, FlirError::Truncated { .. }), "{cut}");
    assert!(cut.to_string().starts_with("truncated: "), "{cut}");
    // Not a FLIR file at all, and a JPEG without radiometry.
    assert_eq!(err(b"\x89PNG\r\n\x1a\n...."), FlirError::NotFlir);
    assert_eq!(err(PREVIEW), FlirError::NotRadiometric);
    // A radiometric JPEG missing one of its parts.
    let jpeg = flir::radiometric_jpeg(PREVIEW, &fff).unwrap();
    let second = jpeg
        .windows(9)
        .enumerate()
        .filter(|(_, w)| w.starts_with(&[0xff, 0xe1]) && &w[4..9] == b"FLIR\0")
        .nth(1)
        .unwrap()
        .0;
    let len = u16::from_be_bytes([jpeg[second + 2], jpeg[second + 3]]) as usize;
    let mut gap = jpeg[..second].to_vec();
    gap.extend_from_slice(&jpeg[second + 2 + len..]);
    assert!(matches!(err(&gap), FlirError::Segments(_)), "{}", err(&gap));
    // A raw data record whose byte-order field reads nothing known either way.
    let mut odd = raw_header();
    odd[0..2].copy_from_slice(&[0xff, 0xfe]);
    odd.extend(std::iter::repeat_n(0u8, 640 * 512 * 2));
    let e = err(&with_raw_record(&odd));
    assert!(matches!(e, FlirError::UnknownRecord { .. }), "{e}");
    // No raw data at all: the entry's type cleared.
    let mut none = fff.clone();
    let dir = u32::from_be_bytes(none[24..28].try_into().unwrap()) as usize;
    none[dir..dir + 2].copy_from_slice(&[0, 0]);
    assert_eq!(err(&none), FlirError::Missing("raw data"));
}
