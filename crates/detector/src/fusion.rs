//! The palette-invariant thermal–RGB fusion detector (the paper's model), in burn on its
//! pure-Rust CPU backend (the choice is measured in docs/FUSION.md).
//!
//! A shared thermal encoder f_θ runs on each of the M = 4 palette renderings of the frame;
//! their mean z̄ is the thermal embedding and L_pal = (1/M) Σ‖z_m − z̄‖² pulls the renderings
//! together. An RGB encoder g_φ runs on the CLAHE-normalised registered RGB frame. The gate
//! g = σ(W_g[z̄ ‖ r] + b_g) (per channel and location, a 1 × 1 convolution) mixes them,
//! u = g ⊙ z̄ + (1 − g) ⊙ r, and an anchor-free head at stride 8 predicts a class heatmap and,
//! per location, the distances to the box's four sides. Loss = focal (CenterNet's, on a
//! Gaussian-splatted heatmap) + λ_box GIoU + λ_pal L_pal. The thermal-only, RGB-only and
//! fusion-without-L_pal variants of the ablation are the same network with parts off.

use crate::clahe::Clahe;
use crate::dataset::{Sample, CLASSES};
use crate::palette::{grey_table, normalise, render, render_table, ColourTable, Palette, Span};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::TensorData;

/// Output stride of the head.
pub const STRIDE: usize = 8;
/// Feature channels.
const C: usize = 32;
/// Palette renderings per frame (the paper's M).
pub const M: usize = 4;

/// Which parts of the network run (the ablation's variants).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// The thermal stream alone (mean of the palette embeddings).
    ThermalOnly,
    /// The RGB stream alone.
    RgbOnly,
    /// Gated fusion of both.
    Fusion,
}

impl std::str::FromStr for Variant {
    type Err = String;

    /// `fusion`, `thermal_only` or `rgb_only`.
    fn from_str(s: &str) -> Result<Variant, String> {
        match s {
            "fusion" => Ok(Variant::Fusion),
            "thermal_only" => Ok(Variant::ThermalOnly),
            "rgb_only" => Ok(Variant::RgbOnly),
            v => Err(format!(
                "variant {v:?}: use fusion, thermal_only or rgb_only"
            )),
        }
    }
}

/// Three stride-2 convolutions and one more: stride 8, `C` channels.
#[derive(Module, Debug)]
struct Encoder {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
    c4: Conv2d,
}

fn conv(i: usize, o: usize, k: usize, stride: usize, dev: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([i, o], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .init(dev)
}

impl Encoder {
    fn new(dev: &Device) -> Self {
        Encoder {
            c1: conv(3, 16, 3, 2, dev),
            c2: conv(16, C, 3, 2, dev),
            c3: conv(C, C, 3, 2, dev),
            c4: conv(C, C, 3, 1, dev),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = relu(self.c1.forward(x));
        let x = relu(self.c2.forward(x));
        let x = relu(self.c3.forward(x));
        relu(self.c4.forward(x))
    }
}

/// The network.
#[derive(Module, Debug)]
pub struct FusionNet {
    thermal: Encoder,
    rgb: Encoder,
    gate: Conv2d,
    head: Conv2d,
    cls: Conv2d,
    boxes: Conv2d,
}

/// The network's layers, borrowed, for [`crate::inference::FusionInference`].
pub(crate) struct Parts<'a> {
    pub thermal: [&'a Conv2d; 4],
    pub rgb: [&'a Conv2d; 4],
    pub gate: &'a Conv2d,
    pub head: &'a Conv2d,
    pub cls: &'a Conv2d,
    pub boxes: &'a Conv2d,
}

/// What the network says of a batch: class probabilities `[B, K, h, w]`, box distances
/// `[B, 4, h, w]` (left, top, right, bottom, in strides) and the palette-invariance term.
pub struct Output {
    /// Class probabilities.
    pub heat: Tensor<4>,
    /// Box side distances, strides.
    pub boxes: Tensor<4>,
    /// L_pal (zero for the RGB-only variant).
    pub l_pal: Tensor<1>,
}

impl FusionNet {
    /// The layers, in the order the forward pass runs them.
    pub(crate) fn parts(&self) -> Parts<'_> {
        fn e(e: &Encoder) -> [&Conv2d; 4] {
            [&e.c1, &e.c2, &e.c3, &e.c4]
        }
        Parts {
            thermal: e(&self.thermal),
            rgb: e(&self.rgb),
            gate: &self.gate,
            head: &self.head,
            cls: &self.cls,
            boxes: &self.boxes,
        }
    }

    /// A freshly initialised network on `dev`.
    pub fn new(dev: &Device) -> Self {
        FusionNet {
            thermal: Encoder::new(dev),
            rgb: Encoder::new(dev),
            gate: conv(2 * C, C, 1, 1, dev),
            head: conv(C, C, 3, 1, dev),
            cls: conv(C, CLASSES.len(), 1, 1, dev),
            boxes: conv(C, 4, 1, 1, dev),
        }
    }

    /// Runs a batch: `palettes` `[B·m, 3, H, W]` (each frame's m renderings in a row; M in
    /// training), `rgb` `[B, 3, H, W]`.
    pub fn forward(&self, palettes: Tensor<4>, rgb: Tensor<4>, variant: Variant) -> Output {
        let [b, _, _, _] = rgb.dims();
        let dev = rgb.device();
        let (z, l_pal) = if variant == Variant::RgbOnly {
            (None, Tensor::zeros([1], &dev))
        } else {
            // M renderings per frame in training; at inference any number (one is enough
            // for a palette-invariant encoder, and a quarter of the thermal stream's time).
            let m = palettes.dims()[0] / b;
            let z = self.thermal.forward(palettes);
            let [_, c, h, w] = z.dims();
            let z: Tensor<5> = z.reshape([b, m, c, h, w]);
            let zbar: Tensor<4> = z.clone().mean_dim(1).squeeze_dim(1);
            let l_pal = (z - zbar.clone().unsqueeze_dim(1))
                .powf_scalar(2.0)
                .sum_dim(2)
                .mean();
            (Some(zbar), l_pal)
        };
        let u = match (variant, z) {
            (Variant::ThermalOnly, Some(zbar)) => zbar,
            (Variant::RgbOnly, _) => self.rgb.forward(rgb),
            (_, Some(zbar)) => {
                let r = self.rgb.forward(rgb);
                let g = sigmoid(
                    self.gate
                        .forward(Tensor::cat(vec![zbar.clone(), r.clone()], 1)),
                );
                g.clone() * zbar + (g.neg() + 1.0) * r
            }
            (_, None) => unreachable!("the thermal stream runs unless RGB-only"),
        };
        let f = relu(self.head.forward(u));
        // The heatmap starts at the prior p ≈ 0.1 (bias −2.19, as CenterNet and RetinaNet
        // initialise): at p = 0.5 the first steps' focal loss over thousands of negatives
        // swamps everything. Box sides are exp of a tanh-bounded value, not of a clamped
        // one: a clamp's zero gradient once froze the box branch for good.
        let logits = self.cls.forward(f.clone()).sub_scalar(2.19);
        let sides = self
            .boxes
            .forward(f)
            .div_scalar(4.0)
            .tanh()
            .mul_scalar(4.0)
            .exp();
        Output {
            heat: sigmoid(logits).clamp(1e-4, 1.0 - 1e-4),
            boxes: sides,
            l_pal,
        }
    }
}

/// A batch of samples as the network and the loss take it.
pub struct Batch {
    /// `[B·M, 3, H, W]` in [0, 1].
    pub palettes: Tensor<4>,
    /// `[B, 3, H, W]` in [0, 1], CLAHE-normalised.
    pub rgb: Tensor<4>,
    /// Target heatmap `[B, K, h, w]`: a Gaussian at each box centre, 1 at the centre.
    pub heat: Tensor<4>,
    /// Target box distances at the centres `[B, 4, h, w]` (strides).
    pub boxes: Tensor<4>,
    /// 1 at box centres `[B, 1, h, w]`.
    pub centres: Tensor<4>,
}

/// Interleaved RGB bytes as `[3, H, W]` floats in [0, 1], appended to `out`.
fn push_chw(rgb: &[u8], w: usize, h: usize, out: &mut Vec<f32>) {
    for c in 0..3 {
        out.extend((0..w * h).map(|i| rgb[i * 3 + c] as f32 / 255.0));
    }
}

/// One frame's network inputs before the palettes: its 8-bit thermal map (auto-gain 1–99 %)
/// and its CLAHE-normalised registered RGB (interleaved bytes). One function for training,
/// evaluation and the onboard detector, so they cannot drift apart.
pub fn normalised_input(
    temps: &[f32],
    rgb: &[u8],
    (width, height): (usize, usize),
    clahe: &Clahe,
) -> (Vec<u8>, Vec<u8>) {
    // The two are independent: each on its own core where there are two.
    rayon::join(
        || {
            let span = Span::Auto {
                low_pct: 1.0,
                high_pct: 99.0,
            };
            normalise(temps, span).0
        },
        || clahe.apply_rgb(rgb, width, height),
    )
}

/// The map's renderings in `palettes`, interleaved RGB bytes each.
pub fn renderings_of(gray: &[u8], palettes: &[Palette]) -> Vec<Vec<u8>> {
    palettes.iter().map(|p| render(gray, *p)).collect()
}

/// Appends one frame's network inputs (its renderings through `tables`, its RGB; as
/// [`normalised_input`]), each `[3, H, W]` in [0, 1].
pub fn push_inputs(
    temps: &[f32],
    rgb: &[u8],
    (width, height): (usize, usize),
    tables: &[ColourTable],
    clahe: &Clahe,
    (palette_out, rgb_out): (&mut Vec<f32>, &mut Vec<f32>),
) {
    let (gray, rgb) = normalised_input(temps, rgb, (width, height), clahe);
    for t in tables {
        push_chw(&render_table(&gray, t), width, height, palette_out);
    }
    push_chw(&rgb, width, height, rgb_out);
}

/// The M palettes of a frame's renderings: `palettes` cycled (the four training palettes:
/// one each; a single held-out palette: four of it, the palette-shift test).
pub fn cycled(palettes: &[Palette]) -> Vec<Palette> {
    assert!(!palettes.is_empty(), "at least one palette");
    (0..M).map(|m| palettes[m % palettes.len()]).collect()
}

/// The colour tables of a frame's thermal inputs: the M renderings in `palettes` cycled,
/// and, for a model trained with it (`normalised`), the normalised single-channel map
/// itself after them ([`grey_table`]): M + 1 inputs, whose embeddings the thermal stream
/// averages alike.
pub fn input_tables(palettes: &[Palette], normalised: bool) -> Vec<ColourTable> {
    let mut t: Vec<ColourTable> = cycled(palettes).iter().map(|p| p.lut()).collect();
    if normalised {
        t.push(grey_table());
    }
    t
}

impl Batch {
    /// Renders the palettes, CLAHE and targets of `samples` (all of one size) on `dev`. The
    /// M renderings of a frame cycle through `palettes` (the four training palettes: one
    /// each; a single held-out palette: four of it, the palette-shift test).
    pub fn new(
        samples: &[Sample],
        palettes: &[Palette],
        width: usize,
        height: usize,
        dev: &Device,
    ) -> Batch {
        let tables = vec![input_tables(palettes, false); samples.len()];
        Batch::with_tables(samples, &tables, width, height, dev)
    }

    /// As [`Batch::new`], each frame rendered through its own colour tables (`tables[n]`
    /// for `samples[n]`, the same number for every frame): training with palettes drawn
    /// per frame, and models with the normalised map as an input.
    pub fn with_tables(
        samples: &[Sample],
        tables: &[Vec<ColourTable>],
        width: usize,
        height: usize,
        dev: &Device,
    ) -> Batch {
        assert_eq!(tables.len(), samples.len(), "one list of tables a frame");
        let m = tables.first().map_or(M, Vec::len);
        assert!(
            m > 0 && tables.iter().all(|t| t.len() == m),
            "every frame has the same number of renderings"
        );
        let (gw, gh) = (width / STRIDE, height / STRIDE);
        let k = CLASSES.len();
        let b = samples.len();
        let mut palette_data = Vec::with_capacity(b * m * 3 * width * height);
        let mut rgb = Vec::with_capacity(b * 3 * width * height);
        let mut heat = vec![0f32; b * k * gw * gh];
        let mut boxes = vec![0f32; b * 4 * gw * gh];
        let mut centres = vec![0f32; b * gw * gh];
        let clahe = Clahe::default();
        for (n, s) in samples.iter().enumerate() {
            push_inputs(
                &s.temps,
                &s.rgb,
                (width, height),
                &tables[n],
                &clahe,
                (&mut palette_data, &mut rgb),
            );
            for gt in &s.boxes {
                let class = CLASSES
                    .iter()
                    .position(|c| *c == gt.class)
                    .expect("dataset classes");
                let (x0, y0, x1, y1) = gt.bbox;
                let (cx, cy) = (
                    (x0 + x1) / 2.0 / STRIDE as f32,
                    (y0 + y1) / 2.0 / STRIDE as f32,
                );
                let (gx, gy) = ((cx as usize).min(gw - 1), (cy as usize).min(gh - 1));
                // Gaussian radius from the box size (CenterNet's spirit), at least a cell.
                let sigma = (((x1 - x0).min(y1 - y0) / STRIDE as f32) / 3.0).max(0.6);
                for yy in 0..gh {
                    for xx in 0..gw {
                        let d2 = (xx as f32 - gx as f32).powi(2) + (yy as f32 - gy as f32).powi(2);
                        let g = (-d2 / (2.0 * sigma * sigma)).exp();
                        let at = ((n * k + class) * gh + yy) * gw + xx;
                        heat[at] = heat[at].max(g);
                    }
                }
                // Distances from the centre cell's middle to the box sides, in strides.
                let (px, py) = (gx as f32 + 0.5, gy as f32 + 0.5);
                let d = [
                    (px - x0 / STRIDE as f32).max(0.05),
                    (py - y0 / STRIDE as f32).max(0.05),
                    (x1 / STRIDE as f32 - px).max(0.05),
                    (y1 / STRIDE as f32 - py).max(0.05),
                ];
                for (j, v) in d.iter().enumerate() {
                    boxes[((n * 4 + j) * gh + gy) * gw + gx] = *v;
                }
                centres[(n * gh + gy) * gw + gx] = 1.0;
            }
        }
        let t =
            |v: Vec<f32>, shape: [usize; 4]| Tensor::<4>::from_data(TensorData::new(v, shape), dev);
        Batch {
            palettes: t(palette_data, [b * m, 3, height, width]),
            rgb: t(rgb, [b, 3, height, width]),
            heat: t(heat, [b, k, gh, gw]),
            boxes: t(boxes, [b, 4, gh, gw]),
            centres: t(centres, [b, 1, gh, gw]),
        }
    }
}

/// The loss terms of one batch.
pub struct Losses {
    /// Focal + λ_box GIoU + λ_pal L_pal.
    pub total: Tensor<1>,
    /// CenterNet focal loss on the heatmap.
    pub focal: f32,
    /// 1 − GIoU at the box centres.
    pub giou: f32,
    /// L_pal.
    pub pal: f32,
}

/// The weights of the loss terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    /// λ_box.
    pub boxes: f32,
    /// λ_pal (0: fusion without palette invariance).
    pub pal: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            boxes: 2.0,
            pal: 0.1,
        }
    }
}

/// The loss of `out` against `batch`.
pub fn loss(out: &Output, batch: &Batch, w: LossWeights) -> Losses {
    let p = out.heat.clone();
    let y = batch.heat.clone();
    let pos = y.clone().greater_equal_elem(0.999).float();
    let n_pos = pos.clone().sum().into_scalar::<f32>().max(1.0);
    // CenterNet: −(1−p)² log p at centres; −(1−y)⁴ p² log(1−p) elsewhere.
    let l_pos = ((p.clone().neg() + 1.0).powf_scalar(2.0) * p.clone().log()) * pos.clone();
    let l_neg =
        ((y.neg() + 1.0).powf_scalar(4.0) * p.clone().powf_scalar(2.0) * (p.neg() + 1.0).log())
            * (pos.neg() + 1.0);
    let focal = (l_pos + l_neg).sum().neg().div_scalar(n_pos);
    // GIoU of boxes sharing their anchor point: sides measured from it.
    let d = out.boxes.clone();
    let t = batch.boxes.clone();
    let side = |x: &Tensor<4>, i: usize| x.clone().narrow(1, i, 1);
    let (pl, pt, pr, pb) = (side(&d, 0), side(&d, 1), side(&d, 2), side(&d, 3));
    let (tl, tt, tr, tb) = (side(&t, 0), side(&t, 1), side(&t, 2), side(&t, 3));
    let area_p = (pl.clone() + pr.clone()) * (pt.clone() + pb.clone());
    let area_t = (tl.clone() + tr.clone()) * (tt.clone() + tb.clone());
    let iw = pl.clone().min_pair(tl.clone()) + pr.clone().min_pair(tr.clone());
    let ih = pt.clone().min_pair(tt.clone()) + pb.clone().min_pair(tb.clone());
    let inter = iw * ih;
    let union = area_p + area_t - inter.clone() + 1e-6;
    let ew = pl.max_pair(tl) + pr.max_pair(tr);
    let eh = pt.max_pair(tt) + pb.max_pair(tb);
    let enclosing = ew * eh + 1e-6;
    let giou = inter / union.clone() - (enclosing.clone() - union) / enclosing;
    let l_giou = ((giou.neg() + 1.0) * batch.centres.clone())
        .sum()
        .div_scalar(batch.centres.clone().sum().into_scalar::<f32>().max(1.0));
    let total =
        focal.clone() + l_giou.clone().mul_scalar(w.boxes) + out.l_pal.clone().mul_scalar(w.pal);
    Losses {
        focal: focal.into_scalar(),
        giou: l_giou.into_scalar(),
        pal: out.l_pal.clone().into_scalar(),
        total,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{sample, DatasetConfig};
    use burn::optim::{AdamWConfig, GradientsParams};

    fn batch(n: u64, dev: &Device) -> Batch {
        let cfg = DatasetConfig {
            width: 64,
            height: 48,
            ..Default::default()
        };
        // Samples with at least one box, so the loss has positives.
        let samples: Vec<Sample> = (0..)
            .map(|i| sample(&cfg, i))
            .filter(|s| !s.boxes.is_empty())
            .take(n as usize)
            .collect();
        Batch::new(&samples, &Palette::TRAINING, 64, 48, dev)
    }

    #[test]
    fn the_targets_mark_each_box_centre() {
        let dev = Device::flex();
        let b = batch(3, &dev);
        let centres: f32 = b.centres.clone().sum().into_scalar();
        assert!(centres >= 3.0, "{centres}");
        let peaks: f32 = b
            .heat
            .clone()
            .greater_equal_elem(0.999)
            .float()
            .sum()
            .into_scalar();
        assert!(peaks >= centres - 0.5, "a heat peak at every centre");
        assert_eq!(b.palettes.dims(), [3 * M, 3, 48, 64]);
        assert_eq!(b.boxes.dims(), [3, 4, 6, 8]);
    }

    #[test]
    fn every_variant_runs_and_only_thermal_ones_pay_l_pal() {
        let _generator = crate::burn_generator();
        let dev = Device::flex();
        let net = FusionNet::new(&dev);
        let b = batch(2, &dev);
        for v in [Variant::ThermalOnly, Variant::RgbOnly, Variant::Fusion] {
            let out = net.forward(b.palettes.clone(), b.rgb.clone(), v);
            assert_eq!(out.heat.dims(), [2, CLASSES.len(), 6, 8]);
            let l = loss(&out, &b, LossWeights::default());
            assert!(l.focal.is_finite() && l.giou.is_finite(), "{v:?}");
            assert_eq!(l.pal == 0.0, v == Variant::RgbOnly, "{v:?}: {}", l.pal);
        }
    }

    #[test]
    fn a_few_training_steps_lower_the_loss() {
        // Seeded (under the lock: the generator is global), so the start is the same on
        // every run; unseeded, one start in many fell short of the bar.
        let _one_at_a_time = crate::burn_generator();
        let dev = Device::flex().autodiff();
        dev.seed(2025);
        let mut net = FusionNet::new(&dev);
        let mut opt = AdamWConfig::new().init();
        let b = batch(4, &dev);
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..12 {
            let out = net.forward(b.palettes.clone(), b.rgb.clone(), Variant::Fusion);
            let l = loss(&out, &b, LossWeights::default());
            let v: f32 = l.total.clone().into_scalar();
            first.get_or_insert(v);
            last = v;
            let grads = GradientsParams::from_grads(l.total.backward(), &net);
            net = opt.step(3e-3, net, grads);
        }
        let first = first.unwrap();
        assert!(last < 0.8 * first, "loss {first} → {last}");
    }
}
