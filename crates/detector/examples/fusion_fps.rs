//! Frames per second of the fusion detector behind the pipeline's detector interface on
//! the H20T's 640 × 512 thermal frames (with the registered RGB frame), against the ΔT
//! detector on the same frames and against the target (10 FPS) and the paper's
//! figure (24 FPS on a Jetson AGX Orin). The frames are the simulator's test split rendered
//! at 640 × 512 from 20–60 m, the training data's ground sampling distance, so the model
//! runs on them as shot (downscale 1); the downscale-4 row is a frame from 5–15 m shrunk
//! to the model's input. What is timed is the RGB frame's registration onto the thermal
//! grid (960 × 768 → 640 × 512) and `Detector::detect`: renderings, CLAHE, the network,
//! decoding and the boxes' temperatures. Prints a markdown table, then the network alone
//! on the same frames' inputs in burn's forward pass (what the detector ran before the
//! inference pass, and what training still runs) against the inference pass, with the
//! largest difference of their heatmaps.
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
    network_rows(&weights, &survey_frames);
}

/// burn's forward pass against the inference pass, the network alone on each frame's
/// inputs (normalised map, renderings, CLAHE; their making is timed in both).
fn network_rows(weights: &Path, frames: &[pvfleet_detector::dataset::Sample]) {
    use burn::prelude::*;
    use burn::tensor::TensorData;
    use pvfleet_detector::clahe::Clahe;
    use pvfleet_detector::fusion::{normalised_input, push_inputs};
    use pvfleet_detector::inference::FusionInference;
    use pvfleet_detector::palette::Palette;
    let dev = Device::flex();
    let net = pvfleet_detector::model::load(weights, &dev).expect("shipped weights");
    let fast = FusionInference::of(&net);
    let clahe = Clahe::default();
    let palettes = Palette::TRAINING;
    let (mut burn_ms, mut fast_ms, mut worst) = (Vec::new(), Vec::new(), 0f32);
    for s in frames {
        let size = (s.camera.width as usize, s.camera.height as usize);
        let rgb = register_rgb(&s.rgb_raw, s.rgb_size, &s.homography, (640, 512));
        let t = Instant::now();
        let (mut pal, mut rgb_chw) = (Vec::new(), Vec::new());
        push_inputs(
            &s.temps,
            &rgb,
            size,
            &palettes.map(Palette::lut),
            &clahe,
            (&mut pal, &mut rgb_chw),
        );
        let shape = |n| [n, 3, size.1, size.0];
        let out = net.forward(
            Tensor::from_data(TensorData::new(pal, shape(palettes.len())), &dev),
            Tensor::from_data(TensorData::new(rgb_chw, shape(1)), &dev),
            Variant::Fusion,
        );
        let heat: Vec<f32> = out.heat.into_data().try_to_vec().expect("f32");
        burn_ms.push(t.elapsed().as_secs_f64() * 1000.0);
        let t = Instant::now();
        let (gray, rgb) = normalised_input(&s.temps, &rgb, size, &clahe);
        let got = fast.run(&gray, &palettes, &rgb, size, Variant::Fusion);
        fast_ms.push(t.elapsed().as_secs_f64() * 1000.0);
        for (a, b) in got.heat.iter().zip(&heat) {
            worst = worst.max((a - b).abs());
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (b, f) = (median(&mut burn_ms), median(&mut fast_ms));
    println!();
    println!("The network alone, four renderings + RGB at 640 × 512 (inputs made inside the timed part):");
    println!();
    println!("| forward pass | ms per frame | vs burn |");
    println!("|---|---:|---:|");
    println!("| burn (anchor: the training framework's CPU backend) | {b:.1} | 1.00× |");
    println!(
        "| inference pass (`pvfleet_detector::inference`) | {f:.1} | {:.2}× faster |",
        b / f
    );
    println!();
    println!("Largest heatmap difference between the two over the frames: {worst:.2e}");
}
