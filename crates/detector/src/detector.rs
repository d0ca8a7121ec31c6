//! The onboard pipeline's detector interface: what a detector sees of one frame
//! ([`FrameView`]: °C, the registered RGB frame if the UAV shot one, the layout's modules
//! in view) and what it returns (hot spots in pixels with class and confidence). Two
//! detectors stand behind it: the radiometric ΔT rules ([`DeltaT`], needs no model) and the
//! learned thermal–RGB fusion model ([`FusionDetector`], the shipped weights).

use crate::clahe::Clahe;
use crate::dataset::CLASSES;
use crate::delta_t::{detect, inside, DeltaTSettings, HotSpot, ModuleInFrame};
use crate::fusion::{normalised_input, FusionNet, Variant, STRIDE};
use crate::inference::{FusionInference, InferenceOutput};
use crate::model::{decode, load, ModelError};
use crate::palette::Palette;
use burn::prelude::*;
use std::borrow::Cow;
use std::path::Path;

/// One frame as a detector sees it.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    /// Temperatures, °C, `width × height`, row-major.
    pub temps: &'a [f32],
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// The RGB frame registered onto the thermal grid (`width × height`, RGB interleaved),
    /// when the payload shot one.
    pub rgb: Option<&'a [u8]>,
    /// The layout's modules wholly in view, outlines in pixels.
    pub modules: &'a [ModuleInFrame],
}

impl<'a> FrameView<'a> {
    /// A simulated sample as the pipeline would see it (its registered RGB frame included).
    pub fn of(s: &'a crate::dataset::Sample) -> FrameView<'a> {
        FrameView {
            temps: &s.temps,
            width: s.camera.width as usize,
            height: s.camera.height as usize,
            rgb: Some(&s.rgb),
            modules: &s.modules,
        }
    }
}

/// A per-frame defect detector.
pub trait Detector {
    /// Its name in logs and tables.
    fn name(&self) -> &'static str;
    /// The hot spots (defects) of one frame.
    fn detect(&mut self, frame: &FrameView<'_>) -> Vec<HotSpot>;
}

/// The radiometric ΔT detector ([`crate::delta_t`]): module-relative thresholds and shape
/// rules, no model.
#[derive(Debug, Clone, Copy, Default)]
pub struct DeltaT(pub DeltaTSettings);

impl Detector for DeltaT {
    fn name(&self) -> &'static str {
        "delta-t"
    }

    fn detect(&mut self, f: &FrameView<'_>) -> Vec<HotSpot> {
        detect(f.temps, f.width, f.height, f.modules, &self.0)
    }
}

/// The fusion model as a detector. Frames are downscaled by `downscale` (area average) to
/// the ground sampling distance the model was trained at, padded to a multiple of the
/// stride, run, and the boxes mapped back to the frame's pixels.
pub struct FusionDetector {
    net: FusionInference,
    variant: Variant,
    palettes: Vec<Palette>,
    /// Whether the normalised map goes in after the renderings.
    normalised: bool,
    /// Peaks below this confidence are not reported.
    pub min_conf: f32,
    /// Input pixels per model pixel (1: the frame as shot).
    pub downscale: usize,
    clahe: Clahe,
}

impl FusionDetector {
    /// The weights at `path` (SafeTensors, as `pvdetect train` writes them), run as
    /// `variant` (the variant they were trained as).
    ///
    /// A model trained with the normalised map as an input (its `progress.json` beside the
    /// weights says `normalised_input`) gets it here too.
    pub fn load(path: &Path, variant: Variant) -> Result<FusionDetector, ModelError> {
        let det = FusionDetector::new(&load(path, &Device::flex())?, variant);
        Ok(det.with_normalised_input(trained_with_normalised_input(path)))
    }

    /// Adds the normalised single-channel map after the renderings, as a model trained
    /// with `normalised_input` takes it. The map as an input is the white-hot rendering
    /// exactly (level `i` as grey `i`; `palette::tests`), so it runs as one more palette.
    pub fn with_normalised_input(mut self, on: bool) -> Self {
        self.normalised = on;
        self
    }

    /// A detector over a network already in memory (its weights copied into the
    /// inference pass, [`FusionInference`]).
    pub fn new(net: &FusionNet, variant: Variant) -> FusionDetector {
        FusionDetector {
            net: FusionInference::of(net),
            variant,
            palettes: Palette::TRAINING.to_vec(),
            normalised: false,
            min_conf: 0.3,
            downscale: 1,
            clahe: Clahe::default(),
        }
    }

    /// Renders the thermal frame in `palettes` (one rendering each) instead of the four
    /// training palettes. One palette runs the thermal encoder once instead of four times:
    /// the embedding is palette-invariant by training, so z̄ of one rendering stands for the
    /// mean (docs/EVALUATION.md has what it costs).
    pub fn with_palettes(mut self, palettes: &[Palette]) -> Self {
        assert!(!palettes.is_empty(), "at least one palette");
        self.palettes = palettes.to_vec();
        self
    }

    /// The ground sampling distance the model was trained at, for an altitude and frame
    /// width: the downscale that matches frames of `width` px shot from `altitude_m` to
    /// the training data (160 px across the H20T's field of view from 5–15 m, 10 m
    /// typical), at least 1.
    pub fn downscale_for(width: u32, altitude_m: f64) -> usize {
        let train_gsd = 10.0 / 160.0;
        let gsd = altitude_m / width as f64;
        ((train_gsd / gsd).round() as usize).max(1)
    }
}

/// Whether the weights at `path` were trained with the normalised map as an input: the
/// training run's `progress.json` beside them says so (weights without one, as copied
/// alone, were not).
fn trained_with_normalised_input(path: &Path) -> bool {
    let progress = path.with_file_name("progress.json");
    std::fs::read_to_string(progress)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["config"]["normalised_input"].as_bool())
        .unwrap_or(false)
}

/// Area-average downscale by `d` of a `w × h` grid of `ch` channels, to `(w/d) × (h/d)`
/// rounded up to a multiple of `STRIDE` (the edge replicated).
fn shrink<T: Copy + Into<f32>>(
    data: &[T],
    (w, h): (usize, usize),
    ch: usize,
    d: usize,
) -> (Vec<f32>, usize, usize) {
    let (sw, sh) = (w.div_ceil(d), h.div_ceil(d));
    let (pw, ph) = (sw.div_ceil(STRIDE) * STRIDE, sh.div_ceil(STRIDE) * STRIDE);
    let mut out = vec![0f32; pw * ph * ch];
    for y in 0..ph {
        for x in 0..pw {
            let (x0, y0) = ((x.min(sw - 1)) * d, (y.min(sh - 1)) * d);
            let (x1, y1) = ((x0 + d).min(w), (y0 + d).min(h));
            let n = ((x1 - x0) * (y1 - y0)) as f32;
            for c in 0..ch {
                let mut sum = 0f32;
                for yy in y0..y1 {
                    for xx in x0..x1 {
                        sum += data[(yy * w + xx) * ch + c].into();
                    }
                }
                out[(y * pw + x) * ch + c] = sum / n;
            }
        }
    }
    (out, pw, ph)
}

impl Detector for FusionDetector {
    fn name(&self) -> &'static str {
        "fusion"
    }

    fn detect(&mut self, f: &FrameView<'_>) -> Vec<HotSpot> {
        let d = self.downscale.max(1);
        // Without an RGB frame (a thermal-only payload, a night flight) the RGB stream
        // sees a flat grey frame: the gate learned to lean on the thermal embedding there.
        let grey;
        let rgb_in = match f.rgb {
            Some(rgb) => rgb,
            None => {
                grey = vec![128u8; f.width * f.height * 3];
                &grey
            }
        };
        // A frame run as shot on the stride's grid is its own shrink (one pixel's average is
        // itself): no copy.
        let as_shot = d == 1 && f.width % STRIDE == 0 && f.height % STRIDE == 0;
        let (temps, rgb, pw, ph): (Cow<[f32]>, Cow<[u8]>, _, _) = if as_shot {
            (f.temps.into(), rgb_in.into(), f.width, f.height)
        } else {
            let (temps, pw, ph) = shrink(f.temps, (f.width, f.height), 1, d);
            let (rgb, _, _) = shrink(rgb_in, (f.width, f.height), 3, d);
            let rgb: Vec<u8> = rgb.iter().map(|v| v.round() as u8).collect();
            (temps.into(), rgb.into(), pw, ph)
        };
        let (gray, rgb) = normalised_input(&temps, &rgb, (pw, ph), &self.clahe);
        let inputs: Cow<[Palette]> = if self.normalised {
            let mut v = self.palettes.clone();
            v.push(Palette::WhiteHot);
            v.into()
        } else {
            self.palettes.as_slice().into()
        };
        let InferenceOutput { heat, sides } =
            self.net.run(&gray, &inputs, &rgb, (pw, ph), self.variant);
        let found = decode(&heat, &sides, pw / STRIDE, ph / STRIDE, self.min_conf);
        found
            .into_iter()
            .filter_map(|det| {
                let s = d as f32;
                let clip = |v: f32, n: usize| (v * s).clamp(0.0, n as f32 - 1.0) as usize;
                let bbox = (
                    clip(det.bbox.0, f.width),
                    clip(det.bbox.1, f.height),
                    clip(det.bbox.2, f.width),
                    clip(det.bbox.3, f.height),
                );
                (bbox.2 > bbox.0 && bbox.3 > bbox.1).then(|| hot_spot(f, &det, bbox))
            })
            .collect()
    }
}

/// A decoded box as a hot spot: its module (the one its centre is on, if any), the peak
/// in the box over the median of the ring around it (the module's own surface).
fn hot_spot(
    f: &FrameView<'_>,
    det: &crate::model::Detected,
    bbox: (usize, usize, usize, usize),
) -> HotSpot {
    let centroid = (
        (bbox.0 + bbox.2) as f64 / 2.0 + 0.5,
        (bbox.1 + bbox.3) as f64 / 2.0 + 0.5,
    );
    let module_id = f
        .modules
        .iter()
        .find(|m| inside(&m.outline, centroid.0, centroid.1))
        .map(|m| m.id.clone())
        .unwrap_or_default();
    let mut peak = f32::MIN;
    for y in bbox.1..=bbox.3 {
        for x in bbox.0..=bbox.2 {
            peak = peak.max(f.temps[y * f.width + x]);
        }
    }
    let (bw, bh) = (bbox.2 - bbox.0 + 1, bbox.3 - bbox.1 + 1);
    let (rx0, ry0) = (bbox.0.saturating_sub(bw), bbox.1.saturating_sub(bh));
    let (rx1, ry1) = (
        (bbox.2 + bw).min(f.width - 1),
        (bbox.3 + bh).min(f.height - 1),
    );
    let mut ring: Vec<f32> = (ry0..=ry1)
        .flat_map(|y| (rx0..=rx1).map(move |x| (x, y)))
        .filter(|&(x, y)| !(bbox.0..=bbox.2).contains(&x) || !(bbox.1..=bbox.3).contains(&y))
        .map(|(x, y)| f.temps[y * f.width + x])
        .collect();
    let reference = if ring.is_empty() {
        peak
    } else {
        let mid = ring.len() / 2;
        *ring.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    HotSpot {
        module_id,
        class: CLASSES[det.class],
        centroid,
        bbox,
        area_px: bw * bh,
        peak_c: peak,
        reference_c: reference,
        delta_t_k: peak - reference,
        conf: det.conf as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{indices, sample, DatasetConfig, Split};

    #[test]
    fn shrinking_averages_blocks_and_pads_to_the_stride() {
        let (w, h) = (20, 12);
        let data: Vec<f32> = (0..w * h).map(|i| (i % w) as f32).collect();
        let (out, pw, ph) = shrink(&data, (w, h), 1, 2);
        assert_eq!((pw, ph), (16, 8));
        // Columns 0 and 1 average to 0.5; the padding repeats the last real column (9).
        assert_eq!(out[0], 0.5);
        assert_eq!(out[9], 18.5);
        assert_eq!(out[15], 18.5);
        assert_eq!(out[7 * pw], out[5 * pw], "padded rows repeat the last one");
    }

    #[test]
    fn a_model_trained_with_the_normalised_map_is_known_by_its_progress_file() {
        let dir = std::env::temp_dir().join(format!("pvfleet-normalised-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let weights = dir.join("model.safetensors");
        // Weights alone (copied without their run), or from a run before the option.
        assert!(!trained_with_normalised_input(&weights));
        std::fs::write(dir.join("progress.json"), r#"{"config": {"steps": 3}}"#).unwrap();
        assert!(!trained_with_normalised_input(&weights));
        std::fs::write(
            dir.join("progress.json"),
            r#"{"config": {"steps": 3, "normalised_input": true}}"#,
        )
        .unwrap();
        assert!(trained_with_normalised_input(&weights));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_downscale_matches_the_training_gsd() {
        // 640 px from 40 m is the training data's 160 px from 10 m.
        assert_eq!(FusionDetector::downscale_for(640, 40.0), 1);
        assert_eq!(FusionDetector::downscale_for(640, 10.0), 4);
        assert_eq!(FusionDetector::downscale_for(160, 10.0), 1);
    }

    #[test]
    fn the_shipped_weights_behind_the_interface_find_the_test_frames_defects() {
        let _generator = crate::burn_generator();
        let weights =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/fusion/model.safetensors");
        let mut det = FusionDetector::load(&weights, Variant::Fusion).unwrap();
        let data = DatasetConfig::default();
        let (mut truths, mut hits, mut on_module) = (0, 0, 0);
        for i in indices(data.seed, Split::Test, 30) {
            let s = sample(&data, i);
            let view = FrameView::of(&s);
            let found = det.detect(&view);
            on_module += found.iter().filter(|h| !h.module_id.is_empty()).count();
            for g in &s.boxes {
                truths += 1;
                let (gx, gy) = ((g.bbox.0 + g.bbox.2) / 2.0, (g.bbox.1 + g.bbox.3) / 2.0);
                hits += found.iter().any(|h| {
                    h.class == g.class
                        && (h.centroid.0 - gx as f64).abs() < 6.0
                        && (h.centroid.1 - gy as f64).abs() < 6.0
                }) as usize;
            }
            for h in &found {
                assert!(h.bbox.2 < view.width && h.bbox.3 < view.height);
                assert!(h.peak_c >= h.reference_c - 20.0 && h.conf >= 0.3);
            }
        }
        assert!(truths > 10);
        // The evaluation's recall at this threshold is ~0.58; a broken mapping finds ~none.
        assert!(hits * 3 >= truths, "{hits} of {truths}");
        assert!(
            on_module > 0,
            "detections are placed on the layout's modules"
        );
    }
}
