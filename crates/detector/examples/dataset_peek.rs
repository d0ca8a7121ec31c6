//! Writes a few rendered training samples as PPM files (thermal in its palette, RGB as shot,
//! RGB registered, boxes drawn) for looking at: `cargo run --example dataset_peek -- DIR N`.

use pvfleet_detector::dataset::{sample, DatasetConfig};
use std::io::Write;

fn ppm(path: &std::path::Path, w: u32, h: u32, rgb: &[u8]) {
    let mut f = std::fs::File::create(path).expect("writable");
    write!(f, "P6\n{w} {h}\n255\n").unwrap();
    f.write_all(rgb).unwrap();
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).map_or("dataset-peek", |s| s.as_str()));
    let n: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(6);
    std::fs::create_dir_all(&dir).expect("a folder");
    let cfg = DatasetConfig::default();
    for i in 0..n {
        let s = sample(&cfg, i);
        let (w, h) = (cfg.width, cfg.height);
        let mut boxed = s.thermal_rgb.clone();
        let mut reg = s.rgb.clone();
        for b in &s.boxes {
            let (u0, v0, u1, v1) = (
                b.bbox.0 as u32,
                b.bbox.1 as u32,
                (b.bbox.2 as u32).min(w - 1),
                (b.bbox.3 as u32).min(h - 1),
            );
            for img in [&mut boxed, &mut reg] {
                for u in u0..=u1 {
                    for v in [v0, v1] {
                        img[((v * w + u) * 3) as usize..][..3].copy_from_slice(&[0, 255, 0]);
                    }
                }
                for v in v0..=v1 {
                    for u in [u0, u1] {
                        img[((v * w + u) * 3) as usize..][..3].copy_from_slice(&[0, 255, 0]);
                    }
                }
            }
        }
        ppm(&dir.join(format!("{i:03}_thermal.ppm")), w, h, &boxed);
        ppm(&dir.join(format!("{i:03}_rgb_registered.ppm")), w, h, &reg);
        ppm(
            &dir.join(format!("{i:03}_rgb_raw.ppm")),
            s.rgb_size.0,
            s.rgb_size.1,
            &s.rgb_raw,
        );
        let classes: Vec<&str> = s.boxes.iter().map(|b| b.class.name()).collect();
        println!(
            "{i}: {} m, {:.1} m/s, {}, glare {}, {classes:?}",
            s.altitude_m.round(),
            s.speed_mps,
            s.palette.name(),
            s.glare
        );
    }
}
