//! One training step of the fusion model (shared thermal encoder over 4 palette renderings,
//! RGB encoder, gated fusion, anchor-free head, focal + L1-box + palette-invariance loss,
//! AdamW), timed, in candle.
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{conv2d, Conv2d, Conv2dConfig, Optimizer, VarBuilder, VarMap};
use std::time::Instant;

const B: usize = 8;
const M: usize = 4;
const H: usize = 128;
const W: usize = 160;
const C: usize = 32;
const K: usize = 8;

struct Encoder {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
}

impl Encoder {
    fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        let s2 = Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
        Ok(Encoder {
            c1: conv2d(3, 16, 3, s2, vb.pp("c1"))?,
            c2: conv2d(16, C, 3, s2, vb.pp("c2"))?,
            c3: conv2d(C, C, 3, s2, vb.pp("c3"))?,
        })
    }
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.c3.forward(&self.c2.forward(&self.c1.forward(x)?.relu()?)?.relu()?)?.relu()
    }
}

fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let thermal = Encoder::new(vb.pp("thermal"))?;
    let rgb_enc = Encoder::new(vb.pp("rgb"))?;
    let same = Conv2dConfig { padding: 1, ..Default::default() };
    let gate = conv2d(2 * C, C, 1, Default::default(), vb.pp("gate"))?;
    let h1 = conv2d(C, C, 3, same, vb.pp("h1"))?;
    let cls = conv2d(C, K, 1, Default::default(), vb.pp("cls"))?;
    let bx = conv2d(C, 4, 1, Default::default(), vb.pp("box"))?;
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-3)?;
    let palettes = Tensor::rand(0f32, 1., (B * M, 3, H, W), &dev)?;
    let rgb = Tensor::rand(0f32, 1., (B, 3, H, W), &dev)?;
    let (hh, ww) = (H / 8, W / 8);
    let target = Tensor::rand(0f32, 1., (B, K, hh, ww), &dev)?.ge(0.98)?.to_dtype(DType::F32)?;
    let tbox = Tensor::rand(0f32, 4., (B, 4, hh, ww), &dev)?;
    let mut times = vec![];
    for step in 0..12 {
        let t = Instant::now();
        let z = thermal.forward(&palettes)?.reshape((B, M, C, hh, ww))?;
        let zbar = z.mean(1)?;
        let l_pal = z.broadcast_sub(&zbar.unsqueeze(1)?)?.sqr()?.sum(2)?.mean_all()?;
        let r = rgb_enc.forward(&rgb)?;
        let g = candle_nn::ops::sigmoid(&gate.forward(&Tensor::cat(&[&zbar, &r], 1)?)?)?;
        let u = (g.mul(&zbar)? + (g.affine(-1.0, 1.0)?).mul(&r)?)?;
        let f = h1.forward(&u)?.relu()?;
        let p = candle_nn::ops::sigmoid(&cls.forward(&f)?)?.clamp(1e-4, 1.0 - 1e-4)?;
        // Focal loss (alpha 0.25, gamma 2).
        let pt = (p.mul(&target)? + (p.affine(-1.0, 1.0)?).mul(&target.affine(-1.0, 1.0)?)?)?;
        let focal = (pt.affine(-1.0, 1.0)?.sqr()?.mul(&pt.log()?)?.affine(-0.25, 0.0)?).mean_all()?;
        let b = bx.forward(&f)?.relu()?;
        let pos = target.max_keepdim(1)?;
        let l_box = (b - &tbox)?.abs()?.broadcast_mul(&pos)?.sum_all()?.affine(1.0 / (B as f64), 0.0)?;
        let loss = ((focal + l_box)? + l_pal.affine(0.1, 0.0)?)?;
        opt.backward_step(&loss)?;
        let ms = t.elapsed().as_secs_f64() * 1000.0;
        if step >= 2 {
            times.push(ms);
        }
        if step % 4 == 0 {
            println!("step {step}: loss {:.4}, {ms:.0} ms", loss.to_scalar::<f32>()?);
        }
        let _ = D::Minus1;
    }
    times.sort_by(f64::total_cmp);
    println!("candle: median {:.0} ms per step (batch {B}, {M} palettes + RGB, {W}x{H})", times[times.len() / 2]);
    Ok(())
}
