//! Writes the sample v1 reports in `examples/reports/` that the README's first command
//! consolidates: three UAVs flying one block of a plant near the paper's coordinates, each
//! report holding what that flight's onboard de-duplication kept (some defects seen twice
//! as fragments, one glare false alarm, one label the taxonomy does not know).
//!
//! `cargo run -p pvfleet-core --example sample_reports -- examples/reports`
//!
//! Deterministic: the same files every run.

use pvfleet_core::geodesy::{LatLon, LocalFrame};
use serde_json::{json, Value};

use pvfleet_core::rng::Rng;

/// Noise of about `sigma`: the sum of three uniforms, centred.
fn noise(rng: &mut Rng, sigma: f64) -> f64 {
    (rng.unit() + rng.unit() + rng.unit() - 1.5) * 2.0 * sigma
}

fn r7(x: f64) -> f64 {
    (x * 1e7).round() / 1e7
}

#[allow(clippy::too_many_arguments)] // a flat list reads best in this generator
fn detection(
    frame: &LocalFrame,
    id: String,
    label: &str,
    conf: f64,
    temp_c: f64,
    (x, y): (f64, f64),
    half: (f64, f64),
    media: &str,
    captured: &str,
) -> Value {
    let c = frame.to_geo((x, y));
    let ring: Vec<[f64; 2]> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
        .iter()
        .map(|(sx, sy)| {
            let p = frame.to_geo((x + sx * half.0, y + sy * half.1));
            [r7(p.lat_deg), r7(p.lon_deg)]
        })
        .collect();
    json!({
        "id": id, "class": label, "conf": (conf * 100.0f64).round() / 100.0,
        "temp_C": (temp_c * 10.0f64).round() / 10.0,
        "centroid_wgs84": [r7(c.lat_deg), r7(c.lon_deg)],
        "polygon_wgs84": ring,
        "media": {"rgb": format!("gs://pvfleet-demo/{media}.jpg"), "tiff": format!("gs://pvfleet-demo/{media}.tif")},
        "captured_utc": captured,
    })
}

fn main() {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "examples/reports".into());
    std::fs::create_dir_all(&dir).unwrap();
    let frame = LocalFrame::new(LatLon::new(49.407251, 26.984173));
    // Modules 1.05 m apart (east) in rows 2.2 m apart (north); defects on these modules.
    // The first two are on neighbouring modules: at eps 1 m they chain into one defect,
    // the known limit that a module layout (the serving issue) lifts.
    let faults: [(u32, u32, &str, f64); 12] = [
        (2, 0, "hotspot_single", 78.0),
        (3, 0, "hotspot_single", 64.0),
        (9, 1, "Diode", 55.0),
        (14, 1, "junction box heat", 91.0),
        (20, 2, "Hot-Spot-Multi", 70.0),
        (23, 2, "hotspot_single", 66.0),
        (27, 3, "Offline-Module", 52.0),
        (33, 3, "Soiling", 41.0),
        (5, 4, "hot cell", 73.0),
        (17, 5, "substring open circuit", 57.0),
        (30, 6, "Cracking", 48.0),
        (38, 7, "break", 45.0),
    ];
    let uavs = ["M300-01", "M300-02", "M300-03"];
    let mut rng = Rng(20_250_930);
    for (u, uav) in uavs.iter().enumerate() {
        let flight = format!("2025-09-30-{}", (b'a' + u as u8) as char);
        let mut dets = Vec::new();
        for (k, &(col, row, label, temp)) in faults.iter().enumerate() {
            // Each UAV misses one fault in six.
            if (k + u) % 6 == 5 {
                continue;
            }
            let (x, y) = (col as f64 * 1.05, row as f64 * 2.2);
            let minute = 10 + u * 20 + k;
            let captured = format!(
                "2025-09-30T{:02}:{:02}:{:02}Z",
                9 + minute / 60,
                minute % 60,
                (k * 7) % 60
            );
            let fragments = if (k + u) % 4 == 0 { 2 } else { 1 };
            for f in 0..fragments {
                let pos = (x + noise(&mut rng, 0.25), y + noise(&mut rng, 0.25));
                let conf = 0.55 + 0.4 * rng.unit();
                dets.push(detection(
                    &frame,
                    format!("clu_{k:03}{}", (b'a' + f as u8) as char),
                    label,
                    conf,
                    temp + noise(&mut rng, 2.0),
                    pos,
                    (0.3 + 0.2 * rng.unit(), 0.3 + 0.2 * rng.unit()),
                    &format!("{flight}/{k:03}_{f}"),
                    &captured,
                ));
            }
        }
        // A glare false alarm somewhere different on each flight, and an unknown label.
        let glare = (8.0 + 11.0 * u as f64, 13.0 + noise(&mut rng, 0.5));
        dets.push(detection(
            &frame,
            "clu_900a".into(),
            "hotspot_single",
            0.41,
            58.0,
            glare,
            (0.2, 0.2),
            &format!("{flight}/glare"),
            "2025-09-30T10:59:00Z",
        ));
        dets.push(detection(
            &frame,
            "clu_901a".into(),
            "bird nest",
            0.6,
            35.0,
            (44.0 + 0.3 * u as f64, 10.0),
            (0.4, 0.3),
            &format!("{flight}/nest"),
            "2025-09-30T10:59:30Z",
        ));
        let report = json!({
            "report_id": format!("{uav}-{flight}"),
            "site_id": "PV-PLANT-08",
            "uav": uav,
            "flight_id": flight,
            "ts_utc": format!("2025-09-30T{:02}:00:00Z", 10 + u),
            "detections": dets,
        });
        let path = format!("{dir}/{uav}_{flight}.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report).unwrap() + "\n").unwrap();
        eprintln!("wrote {path}");
    }
}
