//! The same training step as `candle_step`, in burn (ndarray backend, autodiff, Adam).
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::Distribution;
use std::time::Instant;

const B: usize = 8;
const M: usize = 4;
const H: usize = 128;
const W: usize = 160;
const C: usize = 32;
const K: usize = 8;

#[derive(Module, Debug)]
struct Encoder {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
}

fn conv(i: usize, o: usize, k: usize, stride: usize, dev: &Device) -> Conv2d {
    Conv2dConfig::new([i, o], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .init(dev)
}

impl Encoder {
    fn new(dev: &Device) -> Self {
        Encoder { c1: conv(3, 16, 3, 2, dev), c2: conv(16, C, 3, 2, dev), c3: conv(C, C, 3, 2, dev) }
    }
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.c3.forward(relu(self.c2.forward(relu(self.c1.forward(x))))))
    }
}

#[derive(Module, Debug)]
struct Fusion {
    thermal: Encoder,
    rgb: Encoder,
    gate: Conv2d,
    h1: Conv2d,
    cls: Conv2d,
    bx: Conv2d,
}

fn main() {
    // `flex` (burn's recommended pure-Rust CPU backend) unless BURN_CPU=ndarray.
    #[allow(deprecated)]
    let dev = if std::env::var("BURN_CPU").as_deref() == Ok("ndarray") {
        Device::ndarray().autodiff()
    } else {
        Device::flex().autodiff()
    };
    let mut model = Fusion {
        thermal: Encoder::new(&dev),
        rgb: Encoder::new(&dev),
        gate: conv(2 * C, C, 1, 1, &dev),
        h1: conv(C, C, 3, 1, &dev),
        cls: conv(C, K, 1, 1, &dev),
        bx: conv(C, 4, 1, 1, &dev),
    };
    let mut opt = AdamWConfig::new().init();
    let palettes = Tensor::<4>::random([B * M, 3, H, W], Distribution::Uniform(0.0, 1.0), &dev);
    let rgb = Tensor::<4>::random([B, 3, H, W], Distribution::Uniform(0.0, 1.0), &dev);
    let (hh, ww) = (H / 8, W / 8);
    let target = Tensor::<4>::random([B, K, hh, ww], Distribution::Uniform(0.0, 1.0), &dev)
        .greater_elem(0.98)
        .float();
    let tbox = Tensor::<4>::random([B, 4, hh, ww], Distribution::Uniform(0.0, 4.0), &dev);
    let mut times = vec![];
    for step in 0..12 {
        let t = Instant::now();
        let z: Tensor<5> = model.thermal.forward(palettes.clone()).reshape([B, M, C, hh, ww]);
        let zbar: Tensor<4> = z.clone().mean_dim(1).squeeze_dim(1);
        let l_pal = (z - zbar.clone().unsqueeze_dim(1)).powf_scalar(2.0).sum_dim(2).mean();
        let r = model.rgb.forward(rgb.clone());
        let g = sigmoid(model.gate.forward(Tensor::cat(vec![zbar.clone(), r.clone()], 1)));
        let u = g.clone() * zbar + (g.neg() + 1.0) * r;
        let f = relu(model.h1.forward(u));
        let p = sigmoid(model.cls.forward(f.clone())).clamp(1e-4, 1.0 - 1e-4);
        let pt = p.clone() * target.clone() + (p.neg() + 1.0) * (target.clone().neg() + 1.0);
        let focal = ((pt.clone().neg() + 1.0).powf_scalar(2.0) * pt.log()).mul_scalar(-0.25).mean();
        let b = relu(model.bx.forward(f));
        let pos = target.clone().max_dim(1);
        let l_box = ((b - tbox.clone()).abs() * pos).sum().div_scalar(B as f32);
        let loss = focal + l_box + l_pal.mul_scalar(0.1);
        let value: f32 = loss.clone().into_scalar();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = opt.step(1e-3, model, grads);
        let ms = t.elapsed().as_secs_f64() * 1000.0;
        if step >= 2 {
            times.push(ms);
        }
        if step % 4 == 0 {
            println!("step {step}: loss {value:.4}, {ms:.0} ms");
        }
    }
    times.sort_by(f64::total_cmp);
    println!("burn: median {:.0} ms per step (batch {B}, {M} palettes + RGB, {W}x{H})", times[times.len() / 2]);
}
