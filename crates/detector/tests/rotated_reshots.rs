//! The fusion detector inside the onboard pipeline's re-acquisition
//! ([`FlightPipeline::process_with`]): each candidate is re-aimed by the Rodrigues gimbal
//! command and re-shot, and near nadir a yaw–pitch gimbal turns far in yaw to tilt
//! sideways, so the re-shot view is turned by up to 90°. The pipeline hands the re-shot to
//! the detector as shot, with no turning back: the shipped weights must still confirm most
//! of the true defects they found in the first frame there. (Weights trained with rotation
//! augmentation, `models/fusion-rotation.toml`, scored lower at the schedule tried:
//! docs/EVALUATION.md.)

use chrono::{DateTime, Utc};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::geodesy::{haversine_m, LatLon};
use pvfleet_detector::camera::pixel_to_wgs84;
use pvfleet_detector::dataset::{
    indices, map_pixel, reshoot, sample, DatasetConfig, Reshot, Sample, Split,
};
use pvfleet_detector::detector::FusionDetector;
use pvfleet_detector::fusion::Variant;
use pvfleet_detector::pipeline::{FlightPipeline, Frame};
use pvfleet_detector::radiometry::{CountsToCelsius, Radiometry};
use pvfleet_detector::reacquire::{GimbalLimits, Reacquisition};
use pvfleet_detector::train::TrainConfig;
use std::path::{Path, PathBuf};

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

/// A dataset sample as the camera delivers it: centi-kelvin counts (0.01 K steps, the
/// radiometry the pipeline is given), its pose and its registered RGB.
fn frame_of(s: &Sample, at: DateTime<Utc>) -> Frame {
    Frame {
        raw: s
            .temps
            .iter()
            .map(|t| ((*t as f64 + 273.15) * 100.0).round() as u16)
            .collect(),
        pose: s.pose,
        captured: at,
        rgb: Some(s.rgb.clone()),
    }
}

/// What re-acquisition did over `frames` with the weights in `dir`: re-shots taken and
/// confirmed, and the true defects (a listed defect within 0.5 m of one) the flight lists
/// without re-acquisition (`first`) and with it (`kept`: candidates whose turned re-shot
/// confirmed them). Each frame is its own flight: the scenes all sit at the same place.
#[derive(Debug, Default, Clone, Copy)]
struct Tally {
    reshots: u32,
    confirmed: u32,
    first: u32,
    kept: u32,
    /// The largest turn of a re-shot view against its frame, degrees.
    turned_deg: f64,
}

impl Tally {
    /// The share of the true defects found in the first frame that their re-shot kept.
    fn kept_share(&self) -> f64 {
        self.kept as f64 / self.first.max(1) as f64
    }
}

/// The true defects a pipeline lists at the end of a one-frame flight.
fn true_listed(p: FlightPipeline, truths: &[LatLon], t0: DateTime<Utc>) -> u32 {
    let mut n = 0;
    for r in p.finish(DbscanParams::default(), 1000, t0) {
        for d in &r.detections {
            n += u32::from(truths.iter().any(|g| haversine_m(*g, d.centroid) < 0.5));
        }
    }
    n
}

/// How far the re-shot `shot` of `frame` is turned about its optical axis, degrees: the
/// direction its rows run in, seen in the frame.
fn turn_deg(shot: &Sample, frame: &Sample) -> f64 {
    let (cx, cy) = (shot.camera.cx, shot.camera.cy);
    match (
        map_pixel(shot, frame, (cx, cy)),
        map_pixel(shot, frame, (cx + 10.0, cy)),
    ) {
        (Some(a), Some(b)) => (b.1 - a.1).atan2(b.0 - a.0).to_degrees().abs(),
        _ => 0.0,
    }
}

fn tally(dir: &str, data: &DatasetConfig, frames: &[u64]) -> Tally {
    let t0: DateTime<Utc> = "2026-06-01T09:00:00Z".parse().unwrap();
    let weights = models().join(dir).join("model.safetensors");
    let mut t = Tally::default();
    for &index in frames {
        let s = sample(data, index);
        let truths: Vec<LatLon> = s
            .boxes
            .iter()
            .filter_map(|b| {
                let (u, v) = ((b.bbox.0 + b.bbox.2) / 2.0, (b.bbox.1 + b.bbox.3) / 2.0);
                pixel_to_wgs84(&s.camera, &s.pose, u as f64, v as f64)
            })
            .collect();
        let pipeline = || {
            let det = FusionDetector::load(&weights, Variant::Fusion).unwrap();
            let counts = CountsToCelsius::new(Radiometry::CentiKelvin).unwrap();
            FlightPipeline::new(s.camera, counts, Vec::new(), "S1", "U1", "F1")
                .with_detector(Box::new(det))
        };
        let mut plain = pipeline();
        plain.process(&frame_of(&s, t0));
        t.first += true_listed(plain, &truths, t0);
        // Every detection is a candidate (τ_ra 1), and a re-shot confirms when it sees
        // anything near its centre: what is measured is what the detector makes of the
        // turned view.
        let mut policy = Reacquisition::new(1.0, 1e9, 20);
        policy.tau_confirm = 0.1;
        policy.confirm_radius_px = 12.0;
        let mut p = pipeline().with_reacquisition(policy, GimbalLimits::h20t());
        let mut k = 0;
        p.process_with(&frame_of(&s, t0), |pose| {
            k += 1;
            let shot = reshoot(
                data,
                index,
                Reshot {
                    pitch_deg: pose.gimbal_pitch_deg,
                    yaw_deg: pose.gimbal_yaw_deg,
                    k,
                },
            );
            t.turned_deg = t.turned_deg.max(turn_deg(&shot, &s));
            Some(frame_of(&shot, t0 + chrono::Duration::seconds(k as i64)))
        });
        let stats = p.reshot_stats();
        t.reshots += stats.reshots;
        t.confirmed += stats.confirmed;
        t.kept += true_listed(p, &truths, t0);
    }
    t
}

#[test]
fn the_fusion_detector_confirms_true_defects_in_turned_reshots_as_shot() {
    let cfg =
        TrainConfig::from_toml(&std::fs::read_to_string(models().join("fusion.toml")).unwrap())
            .unwrap();
    let data = cfg.dataset().unwrap();
    let frames: Vec<u64> = indices(data.seed, Split::Test, 60)
        .into_iter()
        .filter(|i| !sample(&data, *i).boxes.is_empty())
        .take(12)
        .collect();
    let t = tally("fusion", &data, &frames);
    eprintln!("{t:?}");
    // Measured when written: 27 re-shots, 17 confirmed; 8 of the 12 true defects found in
    // the first frames kept (0.67), views turned by up to 173°.
    assert!(t.turned_deg > 30.0, "the re-shots are turned views: {t:?}");
    assert!(t.reshots >= 12 && t.first >= 6, "{t:?}");
    assert!(t.kept_share() >= 0.5, "{t:?}");
    assert!(
        t.confirmed < t.reshots,
        "some candidates are dropped: {t:?}"
    );
}
