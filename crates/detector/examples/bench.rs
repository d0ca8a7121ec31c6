//! Per-stage time of the onboard pipeline without the learned model, per frame: a 640 × 512
//! radiometric thermal frame and a 1920 × 1080 RGB frame (run through `scripts/bench/detector`,
//! pinned to one core). Prints a markdown table; the frames are synthetic (a field of
//! modules at 10 m with hot spots), deterministic. The RGB frame goes the way the fusion
//! model's input is made (`fusion::push_inputs`): registered onto the thermal grid, then
//! CLAHE on the registered 640 × 512 frame; CLAHE on the full 1920 × 1080 frame is timed
//! beside it, outside the pipeline's total, for the anchor of that size.

use pvfleet_detector::camera::{pixel_to_wgs84, wgs84_to_pixel, Intrinsics, Pose};
use pvfleet_detector::clahe::Clahe;
use pvfleet_detector::delta_t::{detect, DeltaTSettings, ModuleInFrame};
use pvfleet_detector::palette::{normalise, render, Palette, Span};
use pvfleet_detector::radiometry::{CountsToCelsius, PlanckProfile, Radiometry, Scene};
use pvfleet_detector::registration::register_rgb;
use std::time::Instant;

const TW: usize = 640;
const TH: usize = 512;
const RW: usize = 1920;
const RH: usize = 1080;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let frames: usize = std::env::var("PVBENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(40);
    let radiometry = Radiometry::Planck {
        profile: PlanckProfile::example_flir(),
        scene: Scene::new(0.85, -10.0, 25.0, 50.0, 10.0),
    };
    // Modules of 225 × 112 px (2 × 1 m at 0.89 cm/px) in a grid, 45 °C, some hot cells.
    let mut modules = Vec::new();
    for r in 0..4 {
        for c in 0..3 {
            let (u0, v0) = (c as f64 * 215.0 - 10.0, r as f64 * 128.0 + 6.0);
            modules.push(ModuleInFrame {
                id: format!("M{r}{c}"),
                outline: vec![
                    (u0, v0),
                    (u0 + 225.0, v0),
                    (u0 + 225.0, v0 + 112.0),
                    (u0, v0 + 112.0),
                ],
                cells: 72,
            });
        }
    }
    let mut temps_truth = vec![30.0f64; TW * TH];
    for (k, m) in modules.iter().enumerate() {
        let (u0, v0) = m.outline[0];
        for v in 0..112 {
            for u in 0..225 {
                let (x, y) = (u0 as isize + u, v0 as isize + v);
                if (0..TW as isize).contains(&x) && (0..TH as isize).contains(&y) {
                    let hot = k % 3 == 0 && (60..80).contains(&u) && (40..58).contains(&v);
                    temps_truth[y as usize * TW + x as usize] =
                        45.0 + ((u * 7 + v * 3) % 5) as f64 * 0.1 + if hot { 18.0 } else { 0.0 };
                }
            }
        }
    }
    let raw: Vec<u16> = temps_truth
        .iter()
        .map(|t| radiometry.counts(*t).round() as u16)
        .collect();
    let rgb: Vec<u8> = (0..RW * RH * 3)
        .map(|i| (60 + (i / 3 % RW) * 80 / RW + (i / 3 / RW % 37)) as u8)
        .collect();
    let cam = Intrinsics::h20t_thermal();
    let pose = Pose {
        lat_deg: 49.4072,
        lon_deg: 26.9841,
        h_ellipsoid_m: 320.0,
        altitude_agl_m: 10.0,
        roll_deg: 1.0,
        pitch_deg: -2.0,
        yaw_deg: 88.0,
        gimbal_pitch_deg: -90.0,
        gimbal_yaw_deg: 0.0,
        gimbal_roll_deg: 0.0,
    };
    let clahe = Clahe::default();
    // The conversion table is built when the camera or scene changes, not per frame.
    let tb = Instant::now();
    let table = CountsToCelsius::new(radiometry.clone()).expect("valid scene");
    let table_ms = tb.elapsed().as_secs_f64() * 1000.0;
    // The frame as the camera writes it: a 16-bit TIFF file (in the page cache, as a file
    // just written by the camera would be).
    let tiff_path = std::env::temp_dir().join(format!("pvbench-{}.tiff", std::process::id()));
    pvfleet_detector::frames::write_tiff16(&tiff_path, TW as u32, TH as u32, &raw)
        .expect("a temporary TIFF");
    let (mut t_tiff, mut t_rad, mut t_pal, mut t_clahe, mut t_det, mut t_proj, mut t_all) =
        (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
    let mut t_reg = vec![];
    // The RGB camera's frame onto the thermal grid: the calibrated homography of a
    // boresighted pair, here a plain scale (the warp costs the same whatever it is).
    let to_thermal = [
        TW as f64 / RW as f64,
        0.0,
        0.0,
        0.0,
        TH as f64 / RH as f64,
        0.0,
        0.0,
        0.0,
        1.0,
    ];
    let mut found = 0;
    for _ in 0..frames {
        let tr = Instant::now();
        let (_, _, read) = pvfleet_detector::frames::read_tiff16(&tiff_path).expect("reads back");
        assert_eq!(read.len(), raw.len());
        let t0 = Instant::now();
        let temps = table.frame(&read);
        let t1 = Instant::now();
        let (gray, _) = normalise(
            &temps,
            Span::Auto {
                low_pct: 1.0,
                high_pct: 99.0,
            },
        );
        let mut bytes = 0;
        for p in [
            Palette::Ironbow,
            Palette::WhiteHot,
            Palette::Rainbow,
            Palette::Sepia,
            Palette::BlackHot,
        ] {
            bytes += render(&gray, p).len();
        }
        let t2 = Instant::now();
        let registered = register_rgb(
            &rgb,
            (RW as u32, RH as u32),
            &to_thermal,
            (TW as u32, TH as u32),
        );
        let t2b = Instant::now();
        let eq = clahe.apply_rgb(&registered, TW, TH);
        let t3 = Instant::now();
        let hot = detect(&temps, TW, TH, &modules, &DeltaTSettings::default());
        let t4 = Instant::now();
        let mut acc = 0.0;
        for h in &hot {
            let p = pixel_to_wgs84(&cam, &pose, h.centroid.0, h.centroid.1).expect("ground");
            acc += p.lat_deg;
        }
        // The layout's module corners into the frame (48 points).
        for m in &modules {
            for &(u, v) in &m.outline {
                if let Some(p) = pixel_to_wgs84(&cam, &pose, u, v) {
                    acc += wgs84_to_pixel(&cam, &pose, p).map_or(0.0, |q| q.0);
                }
            }
        }
        let t5 = Instant::now();
        found = hot.len();
        std::hint::black_box((bytes, eq.len(), acc));
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1000.0;
        t_tiff.push(ms(tr, t0));
        t_rad.push(ms(t0, t1));
        t_pal.push(ms(t1, t2));
        t_reg.push(ms(t2, t2b));
        t_clahe.push(ms(t2b, t3));
        t_det.push(ms(t3, t4));
        t_proj.push(ms(t4, t5));
        t_all.push(ms(tr, t5));
    }
    let _ = std::fs::remove_file(&tiff_path);
    // For reference (not in the pipeline): CLAHE on the whole RGB frame, the anchor's size.
    let full: Vec<f64> = (0..frames)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(clahe.apply_rgb(&rgb, RW, RH).len());
            t.elapsed().as_secs_f64() * 1000.0
        })
        .collect();
    let total = median(t_all);
    println!(
        "Per frame, median of {frames} ({found} hot spots found per frame, 12 modules in view):"
    );
    println!();
    println!("| stage | ms per frame |");
    println!("|---|---:|");
    println!(
        "| reading the 16-bit TIFF, 640 × 512 (uncompressed) | {:.2} |",
        median(t_tiff)
    );
    println!("| radiometry (Planck with emissivity, reflections, atmosphere; table lookup), 640 × 512 | {:.2} |", median(t_rad));
    println!(
        "| 5 palette renderings + normalised map (auto-gain 1–99 %) | {:.2} |",
        median(t_pal)
    );
    println!(
        "| RGB → thermal registration (1920 × 1080 warped onto 640 × 512) | {:.2} |",
        median(t_reg)
    );
    println!(
        "| CLAHE on the registered RGB's luminance, 640 × 512, 8 × 8 tiles | {:.2} |",
        median(t_clahe)
    );
    println!("| ΔT detector, 12 modules | {:.2} |", median(t_det));
    println!(
        "| projection (hot spots to WGS84; 48 module corners there and back) | {:.2} |",
        median(t_proj)
    );
    println!("| **whole non-model pipeline** | **{total:.2}** |");
    println!(
        "| (for reference, not in the pipeline: CLAHE on the whole RGB frame, 1920 × 1080) | {:.2} |",
        median(full)
    );
    println!();
    println!("The radiometry table (all 65,536 counts) is built once per camera and scene: {table_ms:.2} ms.");
}
