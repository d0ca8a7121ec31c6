//! Writes the small sample flight of `examples/flight/` (the README's `pvdetect` quick
//! start): 16 radiometric frames (16-bit TIFF, centi-kelvin, 160 × 128 px of an ideal
//! 13.5 mm camera with 48 µm pixels) of a row of four 2 × 1 m modules flown north at 8 m,
//! two hot spots on them, the pose log, the module layout as GeoJSON and a truth file.
//! Deterministic: the files it writes are the ones committed.
//!
//! `cargo run -p pvfleet-detector --example sample_flight -- examples/flight`

use pvfleet_core::geodesy::{LatLon, LocalFrame};
use pvfleet_detector::camera::{Intrinsics, Pose};
use pvfleet_detector::frames::{write_tiff16, POSE_COLUMNS};
use pvfleet_detector::radiometry::Radiometry;
use pvfleet_detector::synth::{render, two_hot_spots_on_a_row};
use std::fmt::Write as _;
use std::path::PathBuf;

fn main() {
    let out = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "examples/flight".into()),
    );
    std::fs::create_dir_all(out.join("frames")).expect("the output folder");
    // Inside the demo's simulated plant (SIM-5MW, origin 49.4 N 26.98 E), west of its rows.
    let origin = LatLon::new(49.40001, 26.97990);
    let f = LocalFrame::new(origin);
    let (modules, scene) = two_hot_spots_on_a_row(origin, "SAMPLE-C");
    let radiometry = Radiometry::CentiKelvin;
    let cam = Intrinsics::ideal(160, 128, 13.5, 48.0);
    let t0 = chrono::DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
        .expect("a time")
        .to_utc();
    let mut poses = format!("{POSE_COLUMNS}\n");
    for k in 0..16 {
        let at = f.to_geo((0.0, -0.5 + 0.6 * k as f64));
        let pose = Pose::nadir(at, 320.0, 8.0);
        let name = format!("frame_{k:03}.tif");
        let counts = render(&cam, &pose, &scene, &radiometry);
        write_tiff16(
            &out.join("frames").join(&name),
            cam.width,
            cam.height,
            &counts,
        )
        .expect("a frame");
        let captured = t0 + chrono::Duration::milliseconds(120 * k);
        writeln!(
            poses,
            "{name},{},{:.8},{:.8},{:.2},{:.2},0,0,0,-90,0,0",
            captured.to_rfc3339_opts(chrono::SecondsFormat::Millis, true),
            pose.lat_deg,
            pose.lon_deg,
            pose.h_ellipsoid_m,
            pose.altitude_agl_m
        )
        .expect("a string");
    }
    std::fs::write(out.join("poses.csv"), poses).expect("the pose log");
    let features: Vec<serde_json::Value> = modules
        .iter()
        .map(|m| {
            let mut ring: Vec<[f64; 2]> = m
                .ring
                .iter()
                .map(|p| [round(p.lon_deg), round(p.lat_deg)])
                .collect();
            ring.push(ring[0]);
            serde_json::json!({"type": "Feature", "properties": {"module_id": m.id},
                               "geometry": {"type": "Polygon", "coordinates": [ring]}})
        })
        .collect();
    let layout = serde_json::json!({"type": "FeatureCollection", "features": features});
    std::fs::write(
        out.join("layout.geojson"),
        serde_json::to_string_pretty(&layout).expect("json") + "\n",
    )
    .expect("the layout");
    let truth: Vec<[f64; 2]> = scene
        .hot
        .iter()
        .map(|h| [round(h.centre.lat_deg), round(h.centre.lon_deg)])
        .collect();
    std::fs::write(
        out.join("truth.json"),
        serde_json::to_string_pretty(
            &serde_json::json!({"hot_spots_lat_lon": truth, "temp_c": 70.0}),
        )
        .expect("json")
            + "\n",
    )
    .expect("the truth");
    eprintln!("sample flight written to {}", out.display());
}

fn round(x: f64) -> f64 {
    (x * 1e9).round() / 1e9
}
