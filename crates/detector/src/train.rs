//! Training and evaluation of the fusion detector on the simulated dataset: `pvdetect train`
//! and `pvdetect eval` are thin shells over [`train`] and [`evaluate`].
//!
//! Training draws its batches from the train split in a fixed order (so a seed reproduces
//! a run), saves the weights as SafeTensors every `checkpoint_every` steps with a small JSON
//! of its progress, and resumes from them. Evaluation decodes the heatmap's peaks into boxes
//! and scores them against the test split: AP per class at IoU 0.5 and averaged over
//! 0.5:0.95 (all-point interpolation), macro-F1 and recall at the confidence threshold, and
//! the recall of small targets (boxes under 64 px² of the thermal frame).

use crate::dataset::{indices, sample, DatasetConfig, GtBox, Sample, Split, CLASSES};
use crate::fusion::{loss, Batch, FusionNet, LossWeights, Variant, STRIDE};
use crate::palette::Palette;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use std::path::{Path, PathBuf};

/// What `pvdetect train` reads (TOML).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Dataset and initialisation seed.
    #[serde(default = "defaults::seed")]
    pub seed: u64,
    /// Optimiser steps.
    pub steps: usize,
    /// Frames per step.
    #[serde(default = "defaults::batch")]
    pub batch: usize,
    /// Learning rate (AdamW).
    #[serde(default = "defaults::lr")]
    pub lr: f64,
    /// Frame size (the thermal frame; multiples of 8).
    #[serde(default = "defaults::width")]
    pub width: u32,
    /// See `width`.
    #[serde(default = "defaults::height")]
    pub height: u32,
    /// `fusion`, `thermal_only` or `rgb_only`.
    #[serde(default = "defaults::variant")]
    pub variant: String,
    /// λ_pal (0: without palette invariance).
    #[serde(default = "defaults::lambda_pal")]
    pub lambda_pal: f32,
    /// λ_box.
    #[serde(default = "defaults::lambda_box")]
    pub lambda_box: f32,
    /// The palettes the training frames are shot in (default the four training palettes;
    /// three for the palette-shift test).
    #[serde(default)]
    pub palettes: Vec<String>,
    /// Train-split frames drawn from (cycled).
    #[serde(default = "defaults::frames")]
    pub frames: usize,
    /// Save every this many steps.
    #[serde(default = "defaults::checkpoint_every")]
    pub checkpoint_every: usize,
}

mod defaults {
    pub fn seed() -> u64 {
        2025
    }
    pub fn batch() -> usize {
        8
    }
    pub fn lr() -> f64 {
        2e-3
    }
    pub fn width() -> u32 {
        160
    }
    pub fn height() -> u32 {
        128
    }
    pub fn variant() -> String {
        "fusion".into()
    }
    pub fn lambda_pal() -> f32 {
        0.1
    }
    pub fn lambda_box() -> f32 {
        2.0
    }
    pub fn frames() -> usize {
        4000
    }
    pub fn checkpoint_every() -> usize {
        200
    }
}

/// Why training or evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The configuration.
    #[error("{0}")]
    Config(String),
    /// Reading or writing a file.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

impl TrainConfig {
    /// The variant named by `variant`.
    pub fn variant(&self) -> Result<Variant, TrainError> {
        match self.variant.as_str() {
            "fusion" => Ok(Variant::Fusion),
            "thermal_only" => Ok(Variant::ThermalOnly),
            "rgb_only" => Ok(Variant::RgbOnly),
            v => Err(TrainError::Config(format!(
                "variant {v:?}: use fusion, thermal_only or rgb_only"
            ))),
        }
    }

    /// The dataset the configuration trains on.
    pub fn dataset(&self) -> Result<DatasetConfig, TrainError> {
        if self.width % STRIDE as u32 != 0 || self.height % STRIDE as u32 != 0 || self.width < 32 {
            return Err(TrainError::Config(format!(
                "width and height must be multiples of {STRIDE}, at least 32: {} × {}",
                self.width, self.height
            )));
        }
        let palettes = if self.palettes.is_empty() {
            Palette::TRAINING.to_vec()
        } else {
            self.palettes
                .iter()
                .map(|p| {
                    Palette::ALL
                        .iter()
                        .copied()
                        .find(|q| q.name() == p)
                        .ok_or_else(|| TrainError::Config(format!("unknown palette {p:?}")))
                })
                .collect::<Result<_, _>>()?
        };
        Ok(DatasetConfig {
            seed: self.seed,
            width: self.width,
            height: self.height,
            palettes,
            ..Default::default()
        })
    }

    /// Parses a TOML configuration.
    pub fn from_toml(text: &str) -> Result<TrainConfig, TrainError> {
        let c: TrainConfig =
            toml::from_str(text).map_err(|e| TrainError::Config(e.message().to_string()))?;
        c.variant()?;
        c.dataset()?;
        if c.steps == 0 || c.batch == 0 || c.frames == 0 {
            return Err(TrainError::Config(
                "steps, batch and frames must be positive".into(),
            ));
        }
        Ok(c)
    }
}

/// Where a run keeps its weights and progress.
pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join("model.safetensors")
}

fn progress_path(dir: &Path) -> PathBuf {
    dir.join("progress.json")
}

/// One logged step.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepLog {
    /// Step number (1-based).
    pub step: usize,
    /// Total loss.
    pub loss: f32,
    /// Focal term.
    pub focal: f32,
    /// 1 − GIoU term.
    pub giou: f32,
    /// L_pal.
    pub pal: f32,
}

/// What a training run did.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainLog {
    /// The configuration.
    pub config: TrainConfig,
    /// Steps done.
    pub steps_done: usize,
    /// Seconds spent (this run and the runs it resumed).
    pub seconds: f64,
    /// Every `log_every`-th step.
    pub log: Vec<StepLog>,
}

/// Saves the weights and the progress, each through a temporary file renamed into place.
fn save(net: &FusionNet, dir: &Path, log: &TrainLog) -> Result<(), TrainError> {
    let file = |path: &Path, message: String| TrainError::File {
        path: path.to_path_buf(),
        message,
    };
    std::fs::create_dir_all(dir).map_err(|e| file(dir, e.to_string()))?;
    let w = weights_path(dir);
    let tmp = dir.join("model.safetensors.tmp");
    let mut store = SafetensorsStore::from_file(&tmp);
    net.save_into(&mut store)
        .map_err(|e| file(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, &w).map_err(|e| file(&w, e.to_string()))?;
    let p = progress_path(dir);
    let text = serde_json::to_string_pretty(log).expect("the log serialises");
    std::fs::write(p.with_extension("json.tmp"), text).map_err(|e| file(&p, e.to_string()))?;
    std::fs::rename(p.with_extension("json.tmp"), &p).map_err(|e| file(&p, e.to_string()))
}

/// Loads weights into a fresh network on `dev`.
pub fn load(path: &Path, dev: &Device) -> Result<FusionNet, TrainError> {
    let mut net = FusionNet::new(dev);
    let mut store = SafetensorsStore::from_file(path);
    net.load_from(&mut store).map_err(|e| TrainError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(net)
}

/// Trains (or resumes, when `dir` holds a run of the same configuration) and returns the
/// log. `on_step(step, total, loss)` reports progress.
pub fn train(
    cfg: &TrainConfig,
    dir: &Path,
    mut on_step: impl FnMut(usize, usize, f32),
) -> Result<TrainLog, TrainError> {
    let variant = cfg.variant()?;
    let data = cfg.dataset()?;
    let dev = Device::flex().autodiff();
    dev.seed(cfg.seed);
    let mut log = TrainLog {
        config: cfg.clone(),
        steps_done: 0,
        seconds: 0.0,
        log: vec![],
    };
    let mut net = FusionNet::new(&dev);
    if let Ok(text) = std::fs::read_to_string(progress_path(dir)) {
        let prior: TrainLog = serde_json::from_str(&text).map_err(|e| TrainError::File {
            path: progress_path(dir),
            message: e.to_string(),
        })?;
        if prior.config != *cfg {
            return Err(TrainError::Config(format!(
                "{} holds a run of another configuration: use a new folder",
                dir.display()
            )));
        }
        net = load(&weights_path(dir), &dev)?;
        log = prior;
    }
    let train_ids = indices(cfg.seed, Split::Train, cfg.frames);
    let mut opt = AdamWConfig::new().init();
    let weights = LossWeights {
        boxes: cfg.lambda_box,
        pal: cfg.lambda_pal,
    };
    let started = std::time::Instant::now();
    let base_seconds = log.seconds;
    for step in log.steps_done..cfg.steps {
        // Rendering is a third of a step: the frames of a batch render on two threads.
        let ids: Vec<u64> = (0..cfg.batch)
            .map(|j| train_ids[(step * cfg.batch + j) % train_ids.len()])
            .collect();
        let (first, second) = ids.split_at(ids.len() / 2);
        let samples: Vec<Sample> = std::thread::scope(|s| {
            let other = s.spawn(|| first.iter().map(|i| sample(&data, *i)).collect::<Vec<_>>());
            let mine: Vec<Sample> = second.iter().map(|i| sample(&data, *i)).collect();
            let mut all = other.join().expect("rendering does not panic");
            all.extend(mine);
            all
        });
        let b = Batch::new(
            &samples,
            &data.palettes,
            cfg.width as usize,
            cfg.height as usize,
            &dev,
        );
        let out = net.forward(b.palettes.clone(), b.rgb.clone(), variant);
        let l = loss(&out, &b, weights);
        let total: f32 = l.total.clone().into_scalar();
        if !total.is_finite() {
            return Err(TrainError::Config(format!(
                "the loss diverged at step {} (lower lr)",
                step + 1
            )));
        }
        let grads = GradientsParams::from_grads(l.total.backward(), &net);
        // Cosine decay to a tenth.
        let t = step as f64 / cfg.steps as f64;
        let lr = cfg.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos()));
        net = opt.step(lr, net, grads);
        log.steps_done = step + 1;
        if step % 10 == 0 || step + 1 == cfg.steps {
            log.log.push(StepLog {
                step: step + 1,
                loss: total,
                focal: l.focal,
                giou: l.giou,
                pal: l.pal,
            });
        }
        on_step(step + 1, cfg.steps, total);
        if (step + 1) % cfg.checkpoint_every == 0 || step + 1 == cfg.steps {
            log.seconds = base_seconds + started.elapsed().as_secs_f64();
            save(&net, dir, &log)?;
        }
    }
    Ok(log)
}

/// One detection in thermal pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detected {
    /// Class index into [`CLASSES`].
    pub class: usize,
    /// Confidence.
    pub conf: f32,
    /// Box `(u0, v0, u1, v1)`.
    pub bbox: (f32, f32, f32, f32),
}

/// Decodes one frame's heatmap peaks (3 × 3 local maxima above `min_conf`) into boxes.
pub fn decode(heat: &[f32], sides: &[f32], gw: usize, gh: usize, min_conf: f32) -> Vec<Detected> {
    let k = heat.len() / (gw * gh);
    let mut out = Vec::new();
    for c in 0..k {
        let at = |x: usize, y: usize| heat[(c * gh + y) * gw + x];
        for y in 0..gh {
            for x in 0..gw {
                let p = at(x, y);
                if p < min_conf {
                    continue;
                }
                let peak = (y.saturating_sub(1)..(y + 2).min(gh))
                    .flat_map(|yy| (x.saturating_sub(1)..(x + 2).min(gw)).map(move |xx| (xx, yy)))
                    .all(|(xx, yy)| at(xx, yy) <= p);
                if !peak {
                    continue;
                }
                let s = |j: usize| sides[(j * gh + y) * gw + x] * STRIDE as f32;
                let (px, py) = (
                    (x as f32 + 0.5) * STRIDE as f32,
                    (y as f32 + 0.5) * STRIDE as f32,
                );
                out.push(Detected {
                    class: c,
                    conf: p,
                    bbox: (px - s(0), py - s(1), px + s(2), py + s(3)),
                });
            }
        }
    }
    out
}

fn iou(a: (f32, f32, f32, f32), b: (f32, f32, f32, f32)) -> f32 {
    let iw = (a.2.min(b.2) - a.0.max(b.0)).max(0.0);
    let ih = (a.3.min(b.3) - a.1.max(b.1)).max(0.0);
    let inter = iw * ih;
    let area = |r: (f32, f32, f32, f32)| (r.2 - r.0).max(0.0) * (r.3 - r.1).max(0.0);
    inter / (area(a) + area(b) - inter).max(1e-6)
}

/// All-point interpolated AP of detections `(conf, true positive)` against `n_gt` truths.
fn average_precision(mut scored: Vec<(f32, bool)>, n_gt: usize) -> f64 {
    if n_gt == 0 {
        return f64::NAN;
    }
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut points = Vec::with_capacity(scored.len());
    for (_, hit) in &scored {
        if *hit {
            tp += 1;
        } else {
            fp += 1;
        }
        points.push((tp as f64 / n_gt as f64, tp as f64 / (tp + fp) as f64));
    }
    // Precision made monotone from the right, integrated over recall.
    let mut ap = 0.0;
    let mut best = 0.0f64;
    let mut prev_recall = points.last().map_or(0.0, |p| p.0);
    for &(r, p) in points.iter().rev() {
        ap += (prev_recall - r) * best;
        best = best.max(p);
        prev_recall = r;
    }
    ap + prev_recall * best
}

/// The scores of a model on the test split.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Scores {
    /// Frames scored.
    pub frames: usize,
    /// Boxes in them.
    pub truths: usize,
    /// mAP at IoU 0.5 over the classes present.
    pub map50: f64,
    /// mAP averaged over IoU 0.5:0.95 (step 0.05).
    pub map50_95: f64,
    /// Macro-F1 at the confidence threshold.
    pub macro_f1: f64,
    /// Recall at the threshold (IoU 0.5, right class).
    pub recall: f64,
    /// Recall of boxes under 64 px².
    pub small_recall: f64,
    /// AP@0.5 per class name.
    pub ap50: Vec<(String, f64)>,
    /// Frames per second of the model alone (batch 1, this machine).
    pub fps: f64,
}

/// Per class, each detection's `(confidence, true positive)`.
type Scored = Vec<Vec<(f32, bool)>>;

/// Matches detections to truths greedily by confidence at `thr`: per class, `(conf, hit)`
/// lists and the number of truths, and which truths were found.
fn matches(
    frames: &[(Vec<Detected>, Vec<GtBox>)],
    thr: f32,
) -> (Scored, Vec<usize>, Vec<Vec<bool>>) {
    let k = CLASSES.len();
    let mut scored = vec![Vec::new(); k];
    let mut n_gt = vec![0usize; k];
    let mut found = Vec::new();
    for (dets, gts) in frames {
        let mut used = vec![false; gts.len()];
        let mut dets = dets.clone();
        dets.sort_by(|a, b| b.conf.total_cmp(&a.conf));
        for d in &dets {
            let best = gts
                .iter()
                .enumerate()
                .filter(|(i, g)| !used[*i] && CLASSES[d.class] == g.class)
                .map(|(i, g)| (i, iou(d.bbox, g.bbox)))
                .filter(|(_, o)| *o >= thr)
                .max_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, _)) = best {
                used[i] = true;
            }
            scored[d.class].push((d.conf, best.is_some()));
        }
        for g in gts {
            n_gt[CLASSES.iter().position(|c| *c == g.class).expect("known")] += 1;
        }
        found.push(used);
    }
    (scored, n_gt, found)
}

/// Scores weights on the first `frames` test-split frames of `data`.
pub fn evaluate(
    net: &FusionNet,
    data: &DatasetConfig,
    variant: Variant,
    frames: usize,
    conf_threshold: f32,
) -> Scores {
    let dev = Device::flex();
    let (w, h) = (data.width as usize, data.height as usize);
    let (gw, gh) = (w / STRIDE, h / STRIDE);
    let mut scored_frames = Vec::new();
    let mut model_seconds = 0.0;
    for i in indices(data.seed, Split::Test, frames) {
        let s = sample(data, i);
        let b = Batch::new(std::slice::from_ref(&s), &data.palettes, w, h, &dev);
        let t = std::time::Instant::now();
        let out = net.forward(b.palettes, b.rgb, variant);
        let heat: Vec<f32> = out.heat.into_data().try_to_vec::<f32>().expect("f32");
        let sides: Vec<f32> = out.boxes.into_data().try_to_vec::<f32>().expect("f32");
        model_seconds += t.elapsed().as_secs_f64();
        scored_frames.push((decode(&heat, &sides, gw, gh, 0.01), s.boxes.clone()));
    }
    let truths: usize = scored_frames.iter().map(|f| f.1.len()).sum();
    let map_at = |thr: f32| {
        let (scored, n_gt, _) = matches(&scored_frames, thr);
        let aps: Vec<f64> = scored
            .into_iter()
            .zip(&n_gt)
            .map(|(s, n)| average_precision(s, *n))
            .collect();
        let present: Vec<f64> = aps.iter().copied().filter(|a| !a.is_nan()).collect();
        (
            present.iter().sum::<f64>() / present.len().max(1) as f64,
            aps,
        )
    };
    // mAP at IoU 0.5, 0.55, …, 0.95; the first is mAP@0.5, with its per-class APs.
    let mut at_thresholds = (0..10).map(|k| map_at(0.5 + 0.05 * k as f32));
    let (map50, aps) = at_thresholds.next().expect("ten thresholds");
    let map50_95 = (map50 + at_thresholds.map(|m| m.0).sum::<f64>()) / 10.0;
    // Operating point: detections above the threshold.
    let kept: Vec<(Vec<Detected>, Vec<GtBox>)> = scored_frames
        .iter()
        .map(|(d, g)| {
            (
                d.iter()
                    .copied()
                    .filter(|x| x.conf >= conf_threshold)
                    .collect(),
                g.clone(),
            )
        })
        .collect();
    let (scored, n_gt, found) = matches(&kept, 0.5);
    let f1s: Vec<f64> = scored
        .iter()
        .zip(&n_gt)
        .filter(|(_, n)| **n > 0)
        .map(|(s, n)| {
            let tp = s.iter().filter(|x| x.1).count() as f64;
            let (p, r) = (tp / s.len().max(1) as f64, tp / *n as f64);
            if p + r > 0.0 {
                2.0 * p * r / (p + r)
            } else {
                0.0
            }
        })
        .collect();
    let hits: usize = found.iter().flatten().filter(|x| **x).count();
    let (mut small, mut small_hit) = (0usize, 0usize);
    for ((_, gts), used) in kept.iter().zip(&found) {
        for (g, u) in gts.iter().zip(used) {
            if g.area() < 64.0 {
                small += 1;
                small_hit += *u as usize;
            }
        }
    }
    Scores {
        frames: scored_frames.len(),
        truths,
        map50,
        map50_95,
        macro_f1: f1s.iter().sum::<f64>() / f1s.len().max(1) as f64,
        recall: hits as f64 / truths.max(1) as f64,
        small_recall: small_hit as f64 / small.max(1) as f64,
        ap50: CLASSES
            .iter()
            .zip(aps)
            .map(|(c, a)| (c.name().to_string(), a))
            .collect(),
        fps: scored_frames.len() as f64 / model_seconds.max(1e-9),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn average_precision_of_known_rankings() {
        // Perfect ranking of 2 truths: AP 1; a false positive first halves the precision
        // at both recalls.
        assert!((average_precision(vec![(0.9, true), (0.8, true)], 2) - 1.0).abs() < 1e-12);
        let ap = average_precision(vec![(0.9, false), (0.8, true), (0.7, true)], 2);
        assert!((ap - 2.0 / 3.0).abs() < 1e-12, "{ap}");
        assert!((average_precision(vec![(0.9, true)], 2) - 0.5).abs() < 1e-12);
        assert!(average_precision(vec![], 0).is_nan());
    }

    #[test]
    fn decoding_finds_peaks_and_their_boxes() {
        let (gw, gh) = (4, 3);
        let mut heat = vec![0.0f32; 2 * gw * gh];
        heat[gw + 2] = 0.9; // class 0 at (2, 1)
        heat[gw + 1] = 0.5; // a shoulder, not a peak
        let mut sides = vec![1.0f32; 4 * gw * gh];
        sides[gw + 2] = 0.5; // left side of the peak
        let d = decode(&heat, &sides, gw, gh, 0.1);
        assert_eq!(d.len(), 1);
        let s = STRIDE as f32;
        assert_eq!(
            d[0].bbox,
            (2.5 * s - 0.5 * s, 1.5 * s - s, 2.5 * s + s, 1.5 * s + s)
        );
        assert!((iou(d[0].bbox, d[0].bbox) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn a_short_run_trains_saves_resumes_and_scores() {
        let dir = tempfile_dir();
        let cfg = TrainConfig::from_toml(
            "steps = 6\nbatch = 2\nwidth = 64\nheight = 48\nframes = 12\ncheckpoint_every = 3\n",
        )
        .unwrap();
        let mut seen = Vec::new();
        let log = train(&cfg, &dir, |s, n, _| seen.push((s, n))).unwrap();
        assert_eq!(log.steps_done, 6);
        assert_eq!(seen.last(), Some(&(6, 6)));
        assert!(weights_path(&dir).exists());
        // Resuming a finished run does nothing more; another configuration is refused.
        let again = train(&cfg, &dir, |_, _, _| panic!("nothing left to do")).unwrap();
        assert_eq!(again.steps_done, 6);
        let other = TrainConfig {
            steps: 7,
            ..cfg.clone()
        };
        assert!(train(&other, &dir, |_, _, _| {}).is_err());
        let net = load(&weights_path(&dir), &Device::flex()).unwrap();
        let s = evaluate(&net, &cfg.dataset().unwrap(), Variant::Fusion, 6, 0.3);
        assert_eq!(s.frames, 6);
        assert!((0.0..=1.0).contains(&s.map50) && s.fps > 0.0);
        assert!(TrainConfig::from_toml("steps = 1\nvariant = \"both\"").is_err());
        assert!(TrainConfig::from_toml("steps = 1\nwidth = 100").is_err());
        assert!(TrainConfig::from_toml("steps = 1\nlearning_rate = 1").is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn tempfile_dir() -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("pvfleet-train-{}-{}", std::process::id(), line!()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }
}
