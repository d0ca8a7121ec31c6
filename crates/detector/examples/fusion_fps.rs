//! Frames per second of the fusion detector behind the pipeline's detector interface on
//! the H20T's 640 × 512 thermal frames (with the registered RGB frame), against the ΔT
//! detector on the same frames and against the target (10 FPS) and the paper's
//! figure (24 FPS on a Jetson AGX Orin). The frames are the simulator's test split rendered
//! at 640 × 512 from 20–60 m, the training data's ground sampling distance, so the model
//! runs on them as shot (downscale 1); the downscale-4 row is a frame from 5–15 m shrunk
//! to the model's input. What is timed is the RGB frame's registration onto the thermal
//! grid (960 × 768 → 640 × 512) and `Detector::detect`: renderings, CLAHE, the network,
//! decoding and the boxes' temperatures. Prints a markdown table.
//!
//! `cargo run --release -p pvfleet-detector --example fusion_fps [-- FRAMES]`

use pvfleet_detector::dataset::{indices, sample, DatasetConfig, Split};
use pvfleet_detector::detector::{DeltaT, Detector, FrameView, FusionDetector};
use pvfleet_detector::fusion::Variant;
use pvfleet_detector::registration::register_rgb;
use std::path::Path;
use std::time::Instant;

fn main() {
    let frames: usize = std::env::args()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let weights =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/fusion/model.safetensors");
    let survey = DatasetConfig {
        width: 640,
        height: 512,
        altitude_m: (20.0, 60.0),
        ..DatasetConfig::default()
    };
    let low = DatasetConfig {
        width: 640,
        height: 512,
        ..DatasetConfig::default()
    };
    let render = |cfg: &DatasetConfig| -> Vec<_> {
        indices(cfg.seed, Split::Test, frames)
            .into_iter()
            .map(|i| sample(cfg, i))
            .collect()
    };
    let (survey_frames, low_frames) = (render(&survey), render(&low));
    let mut rows = Vec::new();
    let mut run = |name: &str,
                   det: &mut dyn Detector,
                   set: &[pvfleet_detector::dataset::Sample],
                   uses_rgb: bool| {
        let mut ms = Vec::new();
        let (mut found, mut truths, mut hits) = (0, 0, 0);
        for s in set {
            let t = Instant::now();
            // The RGB camera's frame onto the thermal grid by the calibrated homography
            // (for the detectors that look at it).
            let rgb =
                uses_rgb.then(|| register_rgb(&s.rgb_raw, s.rgb_size, &s.homography, (640, 512)));
            let view = FrameView {
                rgb: rgb.as_deref(),
                ..FrameView::of(s)
            };
            let hot = det.detect(&view);
            ms.push(t.elapsed().as_secs_f64() * 1000.0);
            found += hot.len();
            for g in &s.boxes {
                truths += 1;
                let (gx, gy) = ((g.bbox.0 + g.bbox.2) / 2.0, (g.bbox.1 + g.bbox.3) / 2.0);
                let tol = ((g.bbox.2 - g.bbox.0).max(g.bbox.3 - g.bbox.1) / 2.0).max(8.0) as f64;
                hits += hot.iter().any(|h| {
                    h.class == g.class
                        && (h.centroid.0 - gx as f64).abs() < tol
                        && (h.centroid.1 - gy as f64).abs() < tol
                }) as usize;
            }
        }
        ms.sort_by(f64::total_cmp);
        let median = ms[ms.len() / 2];
        rows.push((
            name.to_string(),
            median,
            1000.0 / median,
            found as f64 / set.len() as f64,
            hits as f64 / truths.max(1) as f64,
        ));
    };
    let mut fusion = FusionDetector::load(&weights, Variant::Fusion).expect("shipped weights");
    // One warm-up frame (allocations, the weights' first touch).
    fusion.detect(&FrameView::of(&survey_frames[0]));
    run(
        "fusion, 640 × 512 from 20–60 m (downscale 1)",
        &mut fusion,
        &survey_frames,
        true,
    );
    let mut single = FusionDetector::load(&weights, Variant::Fusion)
        .expect("shipped weights")
        .with_palettes(&[pvfleet_detector::palette::Palette::Ironbow]);
    run(
        "fusion, one rendering (ironbow), 640 × 512 from 20–60 m (downscale 1)",
        &mut single,
        &survey_frames,
        true,
    );
    fusion.downscale = 4;
    run(
        "fusion, 640 × 512 from 5–15 m (downscale 4 to 160 × 128)",
        &mut fusion,
        &low_frames,
        true,
    );
    run(
        "ΔT detector (anchor), 640 × 512 from 20–60 m",
        &mut DeltaT::default(),
        &survey_frames,
        false,
    );
    println!(
        "Median of {frames} test-split frames per row, 640 × 512 thermal + RGB registered onto it, {} threads:",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!();
    println!("| detector | ms per frame | FPS | vs target 10 FPS | vs paper 24 FPS (Orin) | detections per frame | recall (class, centre) |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for (name, ms, fps, per, recall) in rows {
        println!(
            "| {name} | {ms:.1} | {fps:.1} | {:.2}× | {:.2}× | {per:.1} | {recall:.3} |",
            fps / 10.0,
            fps / 24.0
        );
    }
}
