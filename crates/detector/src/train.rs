//! Training of the fusion detector on the simulated dataset: `pvdetect train` is a thin
//! shell over [`train`]; scoring is [`crate::eval`], the weights' format [`crate::model`].
//!
//! Training draws its batches from the train split in a fixed order (so a seed reproduces
//! a run), saves the weights as SafeTensors every `checkpoint_every` steps with a small JSON
//! of its progress, and resumes from them.

use crate::dataset::{indices, sample, DatasetConfig, Sample, Split};
use crate::fusion::{input_tables, loss, Batch, FusionNet, LossWeights, Variant, M, STRIDE};
use crate::model::{load, weights_path, ModelError};
use crate::palette::{grey_table, inverted, random_table, ColourTable, Palette};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use pvfleet_core::rng::Rng;
use std::path::{Path, PathBuf};

/// What `pvdetect train` reads (TOML).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Dataset and initialisation seed.
    #[serde(default = "defaults::seed")]
    pub seed: u64,
    /// The network's initialisation and the palette draws, when they should differ from
    /// `seed` (which also fixes the dataset: runs of several `init_seed`s on one `seed`
    /// are scored on the same test frames, for the spread between runs).
    #[serde(default)]
    pub init_seed: Option<u64>,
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
    /// The paper's normalised single-channel map as one more thermal input beside the M
    /// renderings (in training, scoring and inference alike; [`input_tables`]).
    #[serde(default)]
    pub normalised_input: bool,
    /// Each of a training frame's M renderings drawn afresh (per step, frame and slot) from
    /// a wide pool instead of `palettes` cycled: one of `palettes`, one of them inverted, or
    /// a random colour ramp ([`random_table`]), a third each. Scoring still renders in
    /// `palettes` (or `pvdetect eval --palettes`).
    #[serde(default)]
    pub wide_palettes: bool,
    /// Headings drawn within ± this, degrees (default 8: along the rows; 180: rotation
    /// augmentation, any direction).
    #[serde(default = "defaults::max_yaw_deg")]
    pub max_yaw_deg: f64,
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
    pub fn max_yaw_deg() -> f64 {
        8.0
    }
}

/// Why training or evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The configuration.
    #[error("{0}")]
    Config(String),
    /// The weights.
    #[error(transparent)]
    Model(#[from] ModelError),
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
        self.variant.parse().map_err(TrainError::Config)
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
        if !(0.0..=180.0).contains(&self.max_yaw_deg) {
            return Err(TrainError::Config(format!(
                "max_yaw_deg must be within 0 to 180: {}",
                self.max_yaw_deg
            )));
        }
        Ok(DatasetConfig {
            seed: self.seed,
            width: self.width,
            height: self.height,
            palettes,
            max_yaw_deg: self.max_yaw_deg,
            ..Default::default()
        })
    }

    /// The colour tables of training frame `j` of step `step`: the M renderings (drawn from
    /// the wide pool when `wide_palettes`, else `palettes` cycled), then the normalised map
    /// when `normalised_input`.
    pub fn training_tables(&self, palettes: &[Palette], step: usize, j: usize) -> Vec<ColourTable> {
        if !self.wide_palettes {
            return input_tables(palettes, self.normalised_input);
        }
        let mut t: Vec<ColourTable> = (0..M)
            .map(|slot| {
                // Its own stream per (seed, step, frame, slot), so a resumed run draws the
                // same tables as an uninterrupted one.
                let mut rng = Rng(self.init_seed.unwrap_or(self.seed)
                    ^ ((step * self.batch + j) as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ ((slot as u64 + 1) << 58));
                rng.next_u64();
                match rng.below(3) {
                    0 => palettes[rng.below(palettes.len())].lut(),
                    1 => inverted(&palettes[rng.below(palettes.len())].lut()),
                    _ => random_table(&mut rng),
                }
            })
            .collect();
        if self.normalised_input {
            t.push(grey_table());
        }
        t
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

/// A file that could not be read or written, and why.
fn file_error(path: &Path, why: impl std::fmt::Display) -> TrainError {
    TrainError::File {
        path: path.to_path_buf(),
        message: why.to_string(),
    }
}

/// Where a run keeps its optimiser's state (AdamW's moments), so a resumed run continues
/// the same optimisation.
fn optimiser_path(dir: &Path) -> PathBuf {
    dir.join("optimizer.bpk")
}

/// Where a run keeps its parameters' ids: the optimiser's state is keyed by them, and a
/// network loaded from SafeTensors gets fresh random ones.
fn param_ids_path(dir: &Path) -> PathBuf {
    dir.join("param_ids.json")
}

/// The network's parameter ids, in visiting order.
fn param_ids(net: &FusionNet) -> Vec<u64> {
    struct Ids(Vec<u64>);
    impl burn::module::ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            self.0.push(p.id.val());
        }
    }
    let mut ids = Ids(Vec::new());
    net.visit(&mut ids);
    ids.0
}

/// The network with its parameters' ids set to `ids` (visiting order), values untouched.
fn with_param_ids(net: FusionNet, ids: &[u64]) -> FusionNet {
    use burn::module::{Param, ParamId};
    struct Reid<'a>(std::slice::Iter<'a, u64>);
    impl burn::module::ModuleMapper for Reid<'_> {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (id, value, mapper) = p.consume();
            let id = self.0.next().map_or(id, |saved| ParamId::from(*saved));
            Param::from_mapped_value(id, value, mapper)
        }
    }
    net.map(&mut Reid(ids.iter()))
}

/// Saves the weights, the optimiser and the progress, each by write-and-rename; the
/// progress last, as the commit point of the checkpoint.
fn save(
    net: &FusionNet,
    opt: &burn::optim::ModuleOptimizer,
    dir: &Path,
    log: &TrainLog,
) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(|e| file_error(dir, e))?;
    let w = weights_path(dir);
    let tmp = dir.join("model.safetensors.tmp");
    let mut store = SafetensorsStore::from_file(&tmp);
    net.save_into(&mut store).map_err(|e| file_error(&tmp, e))?;
    std::fs::rename(&tmp, &w).map_err(|e| file_error(&w, e))?;
    // A JSON file written whole, then renamed into place.
    let json = |path: &Path, text: String| {
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text).map_err(|e| file_error(path, e))?;
        std::fs::rename(&tmp, path).map_err(|e| file_error(path, e))
    };
    json(
        &param_ids_path(dir),
        serde_json::to_string(&param_ids(net)).expect("ids serialise"),
    )?;
    let o = optimiser_path(dir);
    let tmp = dir.join("optimizer.tmp.bpk");
    opt.save(&tmp).map_err(|e| file_error(&tmp, e))?;
    std::fs::rename(&tmp, &o).map_err(|e| file_error(&o, e))?;
    json(
        &progress_path(dir),
        serde_json::to_string_pretty(log).expect("the log serialises"),
    )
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
    dev.seed(cfg.init_seed.unwrap_or(cfg.seed));
    let mut log = TrainLog {
        config: cfg.clone(),
        steps_done: 0,
        seconds: 0.0,
        log: vec![],
    };
    let mut net = FusionNet::new(&dev);
    if let Ok(text) = std::fs::read_to_string(progress_path(dir)) {
        let prior: TrainLog =
            serde_json::from_str(&text).map_err(|e| file_error(&progress_path(dir), e))?;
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
    // A run from before the optimiser was saved resumes with fresh moments.
    if log.steps_done > 0 && optimiser_path(dir).exists() {
        let ids_path = param_ids_path(dir);
        let text = std::fs::read_to_string(&ids_path).map_err(|e| file_error(&ids_path, e))?;
        let ids: Vec<u64> = serde_json::from_str(&text).map_err(|e| file_error(&ids_path, e))?;
        net = with_param_ids(net, &ids);
        opt = opt
            .load(optimiser_path(dir))
            .map_err(|e| file_error(&optimiser_path(dir), e))?;
    }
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
        let tables: Vec<Vec<ColourTable>> = (0..samples.len())
            .map(|j| cfg.training_tables(&data.palettes, step, j))
            .collect();
        let b = Batch::with_tables(
            &samples,
            &tables,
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
            save(&net, &opt, dir, &log)?;
        }
    }
    Ok(log)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::evaluate;

    #[test]
    fn a_short_run_trains_saves_resumes_and_scores() {
        let _one_at_a_time = crate::burn_generator();
        let dir = tempfile_dir("short");
        let cfg = TrainConfig::from_toml(
            "steps = 6\nbatch = 2\nwidth = 64\nheight = 48\nframes = 12\ncheckpoint_every = 3\n",
        )
        .unwrap();
        let mut seen = Vec::new();
        let log = train(&cfg, &dir, |s, n, _| seen.push((s, n))).unwrap();
        assert_eq!(log.steps_done, 6);
        assert_eq!(seen.last(), Some(&(6, 6)));
        assert!(weights_path(&dir).exists() && optimiser_path(&dir).exists());
        // Resuming a finished run does nothing more; another configuration is refused.
        let again = train(&cfg, &dir, |_, _, _| panic!("nothing left to do")).unwrap();
        assert_eq!(again.steps_done, 6);
        let other = TrainConfig {
            steps: 7,
            ..cfg.clone()
        };
        assert!(train(&other, &dir, |_, _, _| {}).is_err());
        let net = load(&weights_path(&dir), &Device::flex()).unwrap();
        let s = evaluate(
            &net,
            &cfg.dataset().unwrap(),
            (Variant::Fusion, false),
            6,
            0.3,
        );
        assert_eq!(s.frames, 6);
        assert!((0.0..=1.0).contains(&s.map50) && s.fps > 0.0);
        assert!(!s.pr_curve.is_empty() && s.pr_curve.len() <= s.truths + 1);
        assert!(s
            .pr_curve
            .windows(2)
            .all(|w| w[0][0] <= w[1][0] && w[0][2] >= w[1][2]));
        assert!(s.pr_curve.iter().all(|p| (0.0..=1.0).contains(&p[1])));
        assert!(TrainConfig::from_toml("steps = 1\nvariant = \"both\"").is_err());
        assert!(TrainConfig::from_toml("steps = 1\nwidth = 100").is_err());
        assert!(TrainConfig::from_toml("steps = 1\nlearning_rate = 1").is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_resumed_run_ends_where_an_uninterrupted_one_does() {
        let base =
            "steps = 6\nbatch = 2\nwidth = 64\nheight = 48\nframes = 12\ncheckpoint_every = 3\n";
        // As shipped, and with palettes drawn per frame, the normalised map as an input
        // and headings in every direction (the draws must resume exactly too).
        for (k, extra) in [
            "",
            "wide_palettes = true\nnormalised_input = true\nmax_yaw_deg = 180\n",
        ]
        .iter()
        .enumerate()
        {
            resumes_exactly(
                &TrainConfig::from_toml(&format!("{base}{extra}")).unwrap(),
                k,
            );
        }
    }

    fn resumes_exactly(cfg: &TrainConfig, k: usize) {
        let cfg = cfg.clone();
        let _one_at_a_time = crate::burn_generator();
        let whole = tempfile_dir(&format!("resume{k}")).join("whole");
        let cut = tempfile_dir(&format!("resume{k}")).join("cut");
        train(&cfg, &whole, |_, _, _| {}).unwrap();
        // Killed after the checkpoint at step 3 (the progress bar's callback panics).
        let killed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            train(&cfg, &cut, |step, _, _| assert!(step < 4, "killed")).unwrap()
        }));
        assert!(killed.is_err());
        let resumed = train(&cfg, &cut, |step, _, _| assert!(step >= 4)).unwrap();
        assert_eq!(resumed.steps_done, 6);
        // The two networks' heatmaps on one frame.
        let data = cfg.dataset().unwrap();
        let frame = sample(&data, indices(data.seed, Split::Test, 1)[0]);
        let weights = |dir: &Path| -> Vec<f32> {
            let dev = Device::flex();
            let net = load(&weights_path(dir), &dev).unwrap();
            let tables = [input_tables(&data.palettes, cfg.normalised_input)];
            let b = Batch::with_tables(std::slice::from_ref(&frame), &tables, 64, 48, &dev);
            let out = net.forward(b.palettes, b.rgb, Variant::Fusion);
            out.heat.into_data().try_to_vec::<f32>().unwrap()
        };
        let (a, b) = (weights(&whole), weights(&cut));
        assert_eq!(a.len(), b.len());
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        // With the optimiser's moments restarted the outputs differ by far more.
        assert!(worst < 1e-5, "largest difference {worst}");
        let _ = std::fs::remove_dir_all(whole.parent().unwrap());
    }

    #[test]
    fn training_tables_are_drawn_per_frame_and_step_and_the_map_comes_last() {
        let plain =
            TrainConfig::from_toml("steps = 1\npalettes = [\"ironbow\", \"sepia\"]").unwrap();
        let pal = plain.dataset().unwrap().palettes;
        assert_eq!(plain.training_tables(&pal, 3, 1), input_tables(&pal, false));
        let wide = TrainConfig {
            wide_palettes: true,
            normalised_input: true,
            ..plain.clone()
        };
        let a = wide.training_tables(&pal, 3, 1);
        assert_eq!(a.len(), M + 1);
        assert_eq!(a[M], grey_table());
        assert_eq!(
            a,
            wide.training_tables(&pal, 3, 1),
            "fixed by seed, step and frame"
        );
        assert_ne!(a, wide.training_tables(&pal, 3, 0));
        assert_ne!(a, wide.training_tables(&pal, 4, 1));
        // Over many frames every kind of draw turns up, and never the held-out palettes.
        let allowed: Vec<ColourTable> = pal
            .iter()
            .flat_map(|p| [p.lut(), inverted(&p.lut())])
            .collect();
        let (mut named, mut random) = (0, 0);
        for step in 0..50 {
            for t in &wide.training_tables(&pal, step, 0)[..M] {
                assert_ne!(*t, Palette::Rainbow.lut());
                assert_ne!(*t, Palette::WhiteHot.lut());
                if allowed.contains(t) {
                    named += 1;
                } else {
                    random += 1;
                }
            }
        }
        assert!(named > 80 && random > 40, "{named} named, {random} random");
        assert!(TrainConfig::from_toml("steps = 1\nmax_yaw_deg = 200").is_err());
    }

    fn tempfile_dir(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("pvfleet-train-{}-{name}", std::process::id()))
    }
}
