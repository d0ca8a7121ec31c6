//! The fusion network's forward pass for inference on the CPU, outside burn: the same
//! layers and weights ([`FusionNet`]), run as tiled im2col + one matrix product per tile
//! (the `gemm` crate burn's CPU backend also calls) on channel-last buffers, with the
//! tiles of every image of a layer shared out over the cores.
//!
//! Why not burn's forward: at the H20T's 640 × 512 with four palette renderings it spends
//! most of its time in a direct convolution for layers of few input channels (the first two
//! of each encoder), ~13 GFLOP/s on two cores (docs/BENCHMARKS.md). Training, evaluation
//! and the ablations keep burn; the onboard detector runs this, tested equal to burn's
//! forward within float rounding (the sums are taken in another order).

use crate::fusion::{FusionNet, Variant};
use crate::palette::Palette;
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use rayon::prelude::*;

/// Output positions per tile: the tile's im2col rows (positions × kernel taps) stay in a
/// core's cache (288 taps: 0.6 MB), and a 640 × 512 layer has hundreds of tiles to share.
const TILE: usize = 512;

/// One convolution with its weights laid out for a channel-last product.
#[derive(Debug, Clone)]
struct Layer {
    k: usize,
    stride: usize,
    pad: usize,
    cin: usize,
    cout: usize,
    /// `[(ky, kx, ci), co]`, row-major: an im2col row times this is an output position.
    w: Vec<f32>,
    /// `[co]`.
    b: Vec<f32>,
}

impl Layer {
    fn of(conv: &Conv2d) -> Layer {
        let [cout, cin, k, k2] = conv.weight.val().dims();
        assert_eq!(k, k2, "square kernels");
        assert_eq!(conv.groups, 1, "no grouped convolutions");
        assert_eq!(conv.dilation, [1, 1], "no dilation");
        assert_eq!(conv.stride[0], conv.stride[1], "the same stride both ways");
        let pad = match conv.padding {
            PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => t,
            PaddingConfig2d::Valid => 0,
            ref p => panic!("padding {p:?} is not used by the network"),
        };
        let src: Vec<f32> = conv
            .weight
            .val()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 weights");
        let mut w = vec![0f32; k * k * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                for ky in 0..k {
                    for kx in 0..k {
                        w[((ky * k + kx) * cin + ci) * cout + co] =
                            src[((co * cin + ci) * k + ky) * k + kx];
                    }
                }
            }
        }
        let b = match &conv.bias {
            Some(b) => b
                .val()
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .expect("f32"),
            None => vec![0.0; cout],
        };
        Layer {
            k,
            stride: conv.stride[0],
            pad,
            cin,
            cout,
            w,
            b,
        }
    }

    /// Output positions per tile: [`TILE`], more where the kernel has few taps (a 3-channel
    /// input's 27), so each product has rows enough to pay for its packing.
    fn tile_positions(&self) -> usize {
        TILE.max(TILE * 128 / (self.k * self.k * self.cin))
    }

    /// The output size for a `w × h` input.
    fn out_size(&self, (w, h): (usize, usize)) -> (usize, usize) {
        (
            (w + 2 * self.pad - self.k) / self.stride + 1,
            (h + 2 * self.pad - self.k) / self.stride + 1,
        )
    }

    /// Runs the layer on each of `inputs` (channel-last `w × h × cin`), with ReLU after if
    /// `relu`; the tiles of all of them in one parallel pass.
    fn run(&self, inputs: &[&[f32]], size: (usize, usize), relu: bool) -> Vec<Vec<f32>> {
        for x in inputs {
            assert_eq!(x.len(), size.0 * size.1 * self.cin, "input size");
        }
        let ow = self.out_size(size).0;
        self.par_tiles(
            inputs.len(),
            size,
            self.tile_positions(),
            |i, p0, chunk, col| self.tile(inputs[i], size, ow, p0, chunk, col, relu),
        )
    }

    /// The layer on `count` images of `size`, its output split in tiles of `tile` positions
    /// that `f(image, first position, tile, scratch)` fills, all images' tiles in one
    /// parallel pass.
    fn par_tiles<F>(&self, count: usize, size: (usize, usize), tile: usize, f: F) -> Vec<Vec<f32>>
    where
        F: Fn(usize, usize, &mut [f32], &mut Vec<f32>) + Sync,
    {
        let (ow, oh) = self.out_size(size);
        let mut outs = vec![vec![0f32; ow * oh * self.cout]; count];
        let tiles: Vec<(usize, usize, &mut [f32])> = outs
            .iter_mut()
            .enumerate()
            .flat_map(|(i, out)| {
                out.chunks_mut(tile * self.cout)
                    .enumerate()
                    .map(move |(t, chunk)| (i, t * tile, chunk))
            })
            .collect();
        tiles
            .into_par_iter()
            .for_each_init(Vec::new, |col, (i, p0, chunk)| f(i, p0, chunk, col));
        outs
    }

    /// A first layer (3 input channels) with ReLU on the renderings of one 8-bit map in
    /// `palettes`, without rendering them. A rendering is the palette's colour table applied
    /// to the map, so each kernel tap's product with a pixel's colour depends on the pixel's
    /// map value alone: 256 rows per tap and palette, computed once per frame (9 × 256 × 16
    /// products), and a position's output is the sum of one row per tap. Taps in the zero
    /// padding add nothing, as in the convolution.
    fn run_on_palettes(
        &self,
        gray: &[u8],
        palettes: &[Palette],
        (w, h): (usize, usize),
    ) -> Vec<Vec<f32>> {
        assert_eq!(self.cin, 3, "palette renderings have three channels");
        assert_eq!(gray.len(), w * h, "map size");
        let (taps, co) = (self.k * self.k, self.cout);
        let tables: Vec<Vec<f32>> = palettes
            .iter()
            .map(|p| {
                let lut = p.lut();
                let mut t = vec![0f32; taps * 256 * co];
                for tap in 0..taps {
                    for (g, colour) in lut.iter().enumerate() {
                        let row = &mut t[(tap * 256 + g) * co..][..co];
                        for (c, &v) in colour.iter().enumerate() {
                            let x = v as f32 / 255.0;
                            let wr = &self.w[(tap * 3 + c) * co..][..co];
                            for (r, &wv) in row.iter_mut().zip(wr) {
                                *r += wv * x;
                            }
                        }
                    }
                }
                t
            })
            .collect();
        let ow = self.out_size((w, h)).0;
        self.par_tiles(palettes.len(), (w, h), TILE * 4, |i, p0, chunk, _| {
            let table = &tables[i];
            for (j, out) in chunk.chunks_exact_mut(co).enumerate() {
                let (oy, ox) = ((p0 + j) / ow, (p0 + j) % ow);
                out.copy_from_slice(&self.b);
                for ky in 0..self.k {
                    let iy = (oy * self.stride + ky) as isize - self.pad as isize;
                    if iy < 0 || iy as usize >= h {
                        continue;
                    }
                    for kx in 0..self.k {
                        let ix = (ox * self.stride + kx) as isize - self.pad as isize;
                        if ix < 0 || ix as usize >= w {
                            continue;
                        }
                        let g = gray[iy as usize * w + ix as usize] as usize;
                        let row = &table[((ky * self.k + kx) * 256 + g) * co..][..co];
                        for (o, &r) in out.iter_mut().zip(row) {
                            *o += r;
                        }
                    }
                }
                for v in out.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        })
    }

    /// One tile: output positions `p0..p0 + chunk.len() / cout` of a `ow`-wide output.
    #[allow(clippy::too_many_arguments)]
    fn tile(
        &self,
        x: &[f32],
        (w, h): (usize, usize),
        ow: usize,
        p0: usize,
        chunk: &mut [f32],
        col: &mut Vec<f32>,
        relu: bool,
    ) {
        let n = chunk.len() / self.cout;
        let taps = self.k * self.k * self.cin;
        let (lhs, lhs_rs): (&[f32], usize) = if self.k == 1 && self.stride == 1 {
            // A 1 × 1 convolution's im2col rows are the input itself.
            (&x[p0 * self.cin..(p0 + n) * self.cin], self.cin)
        } else {
            col.clear();
            col.resize(n * taps, 0.0);
            for (j, row) in col.chunks_exact_mut(taps).enumerate() {
                let (oy, ox) = ((p0 + j) / ow, (p0 + j) % ow);
                let ix0 = (ox * self.stride) as isize - self.pad as isize;
                for ky in 0..self.k {
                    let iy = (oy * self.stride + ky) as isize - self.pad as isize;
                    let span = self.k * self.cin;
                    if iy >= 0 && (iy as usize) < h && ix0 >= 0 && ix0 as usize + self.k <= w {
                        // The row's taps are side by side in the input: one copy.
                        let from = (iy as usize * w + ix0 as usize) * self.cin;
                        row[ky * span..(ky + 1) * span].copy_from_slice(&x[from..from + span]);
                        continue;
                    }
                    for kx in 0..self.k {
                        let ix = (ox * self.stride + kx) as isize - self.pad as isize;
                        let at = (ky * self.k + kx) * self.cin;
                        let dst = &mut row[at..at + self.cin];
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                            let from = (iy as usize * w + ix as usize) * self.cin;
                            dst.copy_from_slice(&x[from..from + self.cin]);
                        } else {
                            dst.fill(0.0); // zero padding
                        }
                    }
                }
            }
            (col.as_slice(), taps)
        };
        for out in chunk.chunks_exact_mut(self.cout) {
            out.copy_from_slice(&self.b);
        }
        matmul_acc(chunk, lhs, lhs_rs, &self.w, n, taps, self.cout);
        if relu {
            for v in chunk.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }
}

/// `dst[n × m] += lhs[n × k] · rhs[k × m]`, all row-major (`lhs` rows `lhs_rs` apart).
fn matmul_acc(
    dst: &mut [f32],
    lhs: &[f32],
    lhs_rs: usize,
    rhs: &[f32],
    n: usize,
    k: usize,
    m: usize,
) {
    assert_eq!(dst.len(), n * m, "destination size");
    assert!(k <= lhs_rs, "lhs row stride");
    assert!(n == 0 || lhs.len() >= (n - 1) * lhs_rs + k, "lhs size");
    assert_eq!(rhs.len(), k * m, "rhs size");
    if n == 0 {
        return;
    }
    // SAFETY: the asserts above keep every element gemm reads or writes inside the three
    // slices (row-major: column stride 1, row strides m, lhs_rs, m), `dst` is borrowed
    // mutably and does not alias the inputs; gemm is told to run on this thread only.
    unsafe {
        gemm::gemm(
            n,
            m,
            k,
            dst.as_mut_ptr(),
            1,
            m as isize,
            true,
            lhs.as_ptr(),
            1,
            lhs_rs as isize,
            rhs.as_ptr(),
            1,
            m as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Three stride-2 convolutions and one more, as in the network.
#[derive(Debug, Clone)]
struct Encoder([Layer; 4]);

impl Encoder {
    /// Each of `inputs` (channel-last, 3 channels) to its stride-8 embedding.
    fn run(&self, inputs: Vec<Vec<f32>>, size: (usize, usize)) -> Vec<Vec<f32>> {
        let refs: Vec<&[f32]> = inputs.iter().map(|v| v.as_slice()).collect();
        let first = self.0[0].run(&refs, size, true);
        self.rest(first, self.0[0].out_size(size))
    }

    /// The renderings of an 8-bit map in `palettes` to their embeddings.
    fn run_on_palettes(
        &self,
        gray: &[u8],
        palettes: &[Palette],
        size: (usize, usize),
    ) -> Vec<Vec<f32>> {
        let first = self.0[0].run_on_palettes(gray, palettes, size);
        self.rest(first, self.0[0].out_size(size))
    }

    /// The layers after the first, on its outputs of `size`.
    fn rest(&self, mut x: Vec<Vec<f32>>, mut size: (usize, usize)) -> Vec<Vec<f32>> {
        for layer in &self.0[1..] {
            let refs: Vec<&[f32]> = x.iter().map(|v| v.as_slice()).collect();
            let next = layer.run(&refs, size, true);
            size = layer.out_size(size);
            x = next;
        }
        x
    }
}

/// The network's weights, laid out for [`FusionInference::run`].
#[derive(Debug, Clone)]
pub struct FusionInference {
    thermal: Encoder,
    rgb: Encoder,
    gate: Layer,
    head: Layer,
    /// The class and box convolutions as one (classes, then the four sides).
    out: Layer,
    classes: usize,
}

/// What the network says of a frame, channel-first as burn's output: class probabilities
/// `[K, h, w]` and box side distances `[4, h, w]` (strides).
#[derive(Debug, Clone)]
pub struct InferenceOutput {
    /// Class probabilities.
    pub heat: Vec<f32>,
    /// Box side distances.
    pub sides: Vec<f32>,
}

impl FusionInference {
    /// The weights of `net`, copied.
    pub fn of(net: &FusionNet) -> FusionInference {
        let p = net.parts();
        let enc = |e: [&Conv2d; 4]| Encoder(e.map(Layer::of));
        let (cls, boxes) = (Layer::of(p.cls), Layer::of(p.boxes));
        let mut out = cls.clone();
        out.cout = cls.cout + boxes.cout;
        out.w = (0..cls.cin)
            .flat_map(|i| {
                cls.w[i * cls.cout..(i + 1) * cls.cout]
                    .iter()
                    .chain(&boxes.w[i * boxes.cout..(i + 1) * boxes.cout])
                    .copied()
            })
            .collect();
        out.b = cls.b.iter().chain(&boxes.b).copied().collect();
        FusionInference {
            thermal: enc(p.thermal),
            rgb: enc(p.rgb),
            gate: Layer::of(p.gate),
            head: Layer::of(p.head),
            out,
            classes: cls.cout,
        }
    }

    /// Runs one frame: its normalised 8-bit thermal map rendered in `palettes` (as
    /// [`crate::palette::renderings`] renders it) and its CLAHE-normalised registered RGB
    /// (interleaved bytes), both of `size` (a multiple of the stride), as `variant`.
    pub fn run(
        &self,
        gray: &[u8],
        palettes: &[Palette],
        rgb: &[u8],
        size: (usize, usize),
        variant: Variant,
    ) -> InferenceOutput {
        let unit = |b: &[u8]| -> Vec<f32> { b.iter().map(|&v| v as f32 / 255.0).collect() };
        // The thermal renderings and the RGB frame go through their encoders in one pass per
        // layer where both run, so the cores share all of their tiles.
        let (zbar, r) = match variant {
            Variant::RgbOnly => (None, Some(self.rgb.run(vec![unit(rgb)], size).remove(0))),
            Variant::ThermalOnly => (Some(self.thermal_mean(gray, palettes, size)), None),
            Variant::Fusion => {
                let (z, r) = rayon::join(
                    || self.thermal_mean(gray, palettes, size),
                    || self.rgb.run(vec![unit(rgb)], size).remove(0),
                );
                (Some(z), Some(r))
            }
        };
        let size8 = self.thermal_out_size(size);
        let c = self.head.cin;
        let u = match (zbar, r) {
            (Some(z), None) => z,
            (None, Some(r)) => r,
            (Some(z), Some(r)) => {
                // g = σ(W_g [z̄ ‖ r] + b_g); u = g ⊙ z̄ + (1 − g) ⊙ r.
                let cat: Vec<f32> = z
                    .chunks_exact(c)
                    .zip(r.chunks_exact(c))
                    .flat_map(|(a, b)| a.iter().chain(b).copied())
                    .collect();
                let g = self.gate.run(&[&cat], size8, false).remove(0);
                g.iter()
                    .zip(z.iter().zip(&r))
                    .map(|(&g, (&z, &r))| {
                        let g = sigmoid(g);
                        g * z + (1.0 - g) * r
                    })
                    .collect()
            }
            (None, None) => unreachable!("every variant runs a stream"),
        };
        let f = self.head.run(&[&u], size8, true).remove(0);
        let o = self.out.run(&[&f], size8, false).remove(0);
        // Channel-last to channel-first, with the head's activations (as in the network:
        // the prior's bias, the clamp; the sides exp of a tanh-bounded value).
        let n = size8.0 * size8.1;
        let k = self.classes;
        let mut heat = vec![0f32; k * n];
        let mut sides = vec![0f32; 4 * n];
        for (p, v) in o.chunks_exact(k + 4).enumerate() {
            for c in 0..k {
                heat[c * n + p] = sigmoid(v[c] - 2.19).clamp(1e-4, 1.0 - 1e-4);
            }
            for j in 0..4 {
                sides[j * n + p] = ((v[k + j] / 4.0).tanh() * 4.0).exp();
            }
        }
        InferenceOutput { heat, sides }
    }

    /// z̄: the mean of the thermal encoder's embeddings of the renderings.
    fn thermal_mean(&self, gray: &[u8], palettes: &[Palette], size: (usize, usize)) -> Vec<f32> {
        assert!(!palettes.is_empty(), "at least one rendering");
        let z = self.thermal.run_on_palettes(gray, palettes, size);
        let m = z.len() as f32;
        let mut mean = vec![0f32; z[0].len()];
        for e in &z {
            for (a, b) in mean.iter_mut().zip(e) {
                *a += b;
            }
        }
        for a in &mut mean {
            *a /= m;
        }
        mean
    }

    fn thermal_out_size(&self, mut size: (usize, usize)) -> (usize, usize) {
        for l in &self.thermal.0 {
            size = l.out_size(size);
        }
        size
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clahe::Clahe;
    use crate::dataset::{indices, sample, DatasetConfig, Split};
    use crate::fusion::{normalised_input, renderings_of};
    use burn::prelude::*;
    use burn::tensor::TensorData;

    /// Channel-last bytes as burn's `[B, 3, H, W]` input in [0, 1].
    fn chw(frames: &[&[u8]], (w, h): (usize, usize), dev: &Device) -> Tensor<4> {
        let mut v = Vec::new();
        for f in frames {
            for c in 0..3 {
                v.extend((0..w * h).map(|i| f[i * 3 + c] as f32 / 255.0));
            }
        }
        Tensor::from_data(TensorData::new(v, [frames.len(), 3, h, w]), dev)
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn the_inference_pass_equals_burns_forward_on_every_variant() {
        let _generator = crate::burn_generator();
        let dev = Device::flex();
        // The shipped weights (a trained network has the activations that matter: a fresh
        // one's are mostly near the prior) on a test frame with defects, at the training size
        // (its layers end mid-tile: 80 × 64, 40 × 32, 20 × 16 positions).
        let weights = crate::model::weights_path(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/fusion"),
        );
        let net = crate::model::load(&weights, &dev).expect("shipped weights");
        let fast = FusionInference::of(&net);
        let cfg = DatasetConfig::default();
        let s = indices(cfg.seed, Split::Test, 20)
            .into_iter()
            .map(|i| sample(&cfg, i))
            .find(|s| s.boxes.len() >= 2)
            .expect("a test frame with defects");
        let size = (s.camera.width as usize, s.camera.height as usize);
        let (gray, rgb) = normalised_input(&s.temps, &s.rgb, size, &Clahe::default());
        let renders = renderings_of(&gray, &Palette::TRAINING);
        for variant in [Variant::Fusion, Variant::ThermalOnly, Variant::RgbOnly] {
            let refs: Vec<&[u8]> = renders.iter().map(|r| r.as_slice()).collect();
            let slow = net.forward(chw(&refs, size, &dev), chw(&[&rgb], size, &dev), variant);
            let heat: Vec<f32> = slow.heat.into_data().try_to_vec().unwrap();
            let sides: Vec<f32> = slow.boxes.into_data().try_to_vec().unwrap();
            let got = fast.run(&gray, &Palette::TRAINING, &rgb, size, variant);
            assert_eq!(got.heat.len(), heat.len(), "{variant:?}");
            let (dh, ds) = (max_diff(&got.heat, &heat), max_diff(&got.sides, &sides));
            assert!(dh < 1e-4, "{variant:?}: heat differs by {dh}");
            assert!(ds < 1e-3, "{variant:?}: sides differ by {ds}");
            // Not a vacuous comparison: some locations are well above the prior.
            let top = heat.iter().copied().fold(0.0, f32::max);
            assert!(
                top > 0.3,
                "{variant:?}: the most confident location is at {top}"
            );
        }
    }

    #[test]
    fn a_layer_matches_the_convolution_formula_at_the_edges() {
        let _generator = crate::burn_generator();
        // A 3 × 3 stride-2 layer with padding on a 5 × 3 input of 2 channels, by hand.
        let dev = Device::flex();
        let conv = burn::nn::conv::Conv2dConfig::new([2, 3], [3, 3])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&dev);
        let layer = Layer::of(&conv);
        let (w, h) = (5, 3);
        let x: Vec<f32> = (0..w * h * 2).map(|i| (i as f32 * 0.37).sin()).collect();
        let got = layer.run(&[&x], (w, h), false).remove(0);
        let (ow, oh) = layer.out_size((w, h));
        assert_eq!((ow, oh), (3, 2));
        let wt: Vec<f32> = conv.weight.val().into_data().try_to_vec().unwrap();
        let b: Vec<f32> = conv
            .bias
            .as_ref()
            .unwrap()
            .val()
            .into_data()
            .try_to_vec()
            .unwrap();
        for oy in 0..oh {
            for ox in 0..ow {
                for co in 0..3 {
                    let mut want = b[co];
                    for ci in 0..2 {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) =
                                    ((oy * 2 + ky) as isize - 1, (ox * 2 + kx) as isize - 1);
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                want += wt[((co * 2 + ci) * 3 + ky) * 3 + kx]
                                    * x[(iy as usize * w + ix as usize) * 2 + ci];
                            }
                        }
                    }
                    let g = got[(oy * ow + ox) * 3 + co];
                    assert!((g - want).abs() < 1e-5, "({ox}, {oy}, {co}): {g} vs {want}");
                }
            }
        }
    }
}
