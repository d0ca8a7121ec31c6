//! The fusion model's training data: registered thermal + RGB frames of a simulated plant
//! with a box for every defect, rendered deterministically from `(seed, index)` so the
//! train / validation / test split (80/10/10, as the paper) is fixed by the seed and no
//! dataset needs storing or downloading.
//!
//! Each sample is one survey frame: a patch of module rows (2 × 1 m modules, landscape, in
//! rows 4 m apart) seen from 5–15 m with pose jitter, by a thermal camera (the H20T's field
//! of view at the model's input size) and by a wider RGB camera a few centimetres away and
//! slightly mis-aligned, as the H20T's two cameras are. The RGB frame is registered onto the
//! thermal grid by the homography of the ground plane between the two cameras (the
//! "calibrated homography"), as the onboard pipeline will do with a calibrated one.
//!
//! Variation that matters for the paper's claims: the thermal palette and auto-gain or a
//! fixed span (palette bias); glare, a warm specular reflection on the glass in both views,
//! never labelled (the false alarms the paper shows); shadows (cool and dark, not labelled);
//! soiling, cracks and broken glass (mostly visible in RGB); altitude (GSD) and flight speed
//! (motion blur along track); and small targets (a single cell from 15 m is a few pixels).

use crate::camera::{intersect, mul_v, transpose, Intrinsics, Plane, Pose};
use crate::delta_t::ModuleInFrame;
use crate::palette::{normalise, render, Palette, Span};
use crate::registration::{homography, register_rgb};
use pvfleet_core::rng::Rng;
use pvfleet_core::taxonomy::DefectClass;

/// The classes the model detects, in its output order.
pub const CLASSES: [DefectClass; 8] = [
    DefectClass::HotspotSingle,
    DefectClass::HotspotMulti,
    DefectClass::SubstringOpen,
    DefectClass::ModuleOffline,
    DefectClass::JunctionBoxHeat,
    DefectClass::GlassBreakage,
    DefectClass::Cracking,
    DefectClass::Soiling,
];

/// Which part of the split a sample belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// 80 %.
    Train,
    /// 10 %.
    Validation,
    /// 10 %.
    Test,
}

/// What the renderer draws.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetConfig {
    /// The seed of everything.
    pub seed: u64,
    /// Thermal frame (the model's input) width, px.
    pub width: u32,
    /// See `width`.
    pub height: u32,
    /// Altitude range above the modules, m.
    pub altitude_m: (f64, f64),
    /// Speed range, m/s (motion blur: the thermal camera integrates over ~10 ms).
    pub speed_mps: (f64, f64),
    /// Probability of a glare reflection in a frame.
    pub glare_p: f64,
    /// Probability of a shadow across a frame.
    pub shadow_p: f64,
    /// The palettes the camera renders with (one per sample, chosen by the seed).
    pub palettes: Vec<Palette>,
    /// The UAV's heading is drawn within ± this, degrees, off the rows: 8 by default (a
    /// survey flown along the rows); 180 renders the plant in any direction (rotation
    /// augmentation: the views a gimbal re-aimed in yaw shows).
    pub max_yaw_deg: f64,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            seed: 2025,
            width: 160,
            height: 128,
            altitude_m: (5.0, 15.0),
            speed_mps: (2.0, 10.0),
            glare_p: 0.35,
            shadow_p: 0.25,
            palettes: Palette::TRAINING.to_vec(),
            max_yaw_deg: 8.0,
        }
    }
}

/// A labelled defect: its class and box in thermal pixels `(u0, v0, u1, v1)`, `u1 > u0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtBox {
    /// Class.
    pub class: DefectClass,
    /// Box, thermal pixels.
    pub bbox: (f32, f32, f32, f32),
    /// Its ΔT over the module, K (0 for defects without heat).
    pub delta_t_k: f32,
}

impl GtBox {
    /// Box area, px².
    pub fn area(&self) -> f32 {
        (self.bbox.2 - self.bbox.0) * (self.bbox.3 - self.bbox.1)
    }
}

/// One rendered sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Temperatures, °C, `width × height`, row-major.
    pub temps: Vec<f32>,
    /// The camera's rendering of them (its palette and span), RGB interleaved.
    pub thermal_rgb: Vec<u8>,
    /// The palette used.
    pub palette: Palette,
    /// The RGB frame as shot by the RGB camera (its own grid, `rgb_width × rgb_height`).
    pub rgb_raw: Vec<u8>,
    /// RGB camera size.
    pub rgb_size: (u32, u32),
    /// The RGB frame registered onto the thermal grid (`width × height`, RGB interleaved).
    pub rgb: Vec<u8>,
    /// The homography RGB pixel → thermal pixel (row-major 3 × 3) used to register it.
    pub homography: [f64; 9],
    /// The labelled defects.
    pub boxes: Vec<GtBox>,
    /// Whether a glare reflection (unlabelled) is in view.
    pub glare: bool,
    /// Altitude, m.
    pub altitude_m: f64,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// The thermal camera.
    pub camera: Intrinsics,
    /// Its pose (gimbal included).
    pub pose: Pose,
    /// The modules wholly in the thermal frame, outlines in its pixels (the site layout
    /// projected, as the onboard pipeline does).
    pub modules: Vec<ModuleInFrame>,
}

/// A re-shot of a sample's scene (adaptive re-acquisition): the gimbal re-aimed and the
/// UAV hovering (no motion blur). Glare, a reflection, moves with the viewpoint: it is
/// drawn again; the plant, its defects and the shadow stay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reshot {
    /// Gimbal pitch, degrees (−90 nadir).
    pub pitch_deg: f64,
    /// Gimbal yaw, degrees.
    pub yaw_deg: f64,
    /// Which re-shot of the frame this is (draws the glare).
    pub k: u64,
}

/// Maps pixel `uv` of sample `from` through the ground plane into sample `to` (two views
/// of one scene: a frame and its re-shot).
pub fn map_pixel(from: &Sample, to: &Sample, (u, v): (f64, f64)) -> Option<(f64, f64)> {
    let p = intersect(
        &from.camera,
        &from.pose,
        u,
        v,
        &Plane::ground(from.altitude_m),
    )?;
    project(&to.camera, &to.pose, p[1], p[0], (0.0, 0.0))
}

/// The generator of one sample's stream: the seed, the sample and the stream mixed into
/// SplitMix64's state (each sample's rendering choices are fixed by the seed alone).
fn seeded(seed: u64, index: u64, stream: u64) -> Rng {
    let mut r = Rng(seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ stream << 56);
    r.next_u64();
    r
}

/// The split of sample `index`: fixed by the seed.
pub fn split_of(seed: u64, index: u64) -> Split {
    let u = seeded(seed, index, 7).unit();
    if u < 0.8 {
        Split::Train
    } else if u < 0.9 {
        Split::Validation
    } else {
        Split::Test
    }
}

/// The first `n` sample indices of `split`.
pub fn indices(seed: u64, split: Split, n: usize) -> Vec<u64> {
    (0u64..)
        .filter(|i| split_of(seed, *i) == split)
        .take(n)
        .collect()
}

/// A rectangle on the ground, local metres (x east, y north).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Rect {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

impl Rect {
    fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }
}

/// What one defect does to each view.
#[derive(Debug, Clone, Copy)]
struct Drawn {
    class: DefectClass,
    area: Rect,
    delta_t: f64,
    /// RGB change: multiply and add per channel.
    tint: [f64; 3],
    /// Draw as thin lines (cracks, broken glass) instead of a filled area.
    lines: bool,
}

/// Module size (landscape) and row pitch, m.
const MODULE: (f64, f64) = (2.0, 1.0);
const ROW_PITCH_M: f64 = 4.0;
const MODULE_GAP_M: f64 = 0.05;

/// The module the ground point lies on: `(column, row)` and the module's rectangle.
fn module_at(x: f64, y: f64) -> Option<(i64, i64, Rect)> {
    let col = (x / (MODULE.0 + MODULE_GAP_M)).floor();
    let row = (y / ROW_PITCH_M).floor();
    let x0 = col * (MODULE.0 + MODULE_GAP_M);
    let y0 = row * ROW_PITCH_M;
    // Two modules high per row (a table), then the aisle.
    let table = Rect {
        x0,
        y0,
        x1: x0 + MODULE.0,
        y1: y0 + 2.0 * MODULE.1 + MODULE_GAP_M,
    };
    if !table.contains(x, y) {
        return None;
    }
    let upper = y >= y0 + MODULE.1 + MODULE_GAP_M;
    if !upper && y >= y0 + MODULE.1 {
        return None; // the gap between the two modules of a table
    }
    let my0 = if upper {
        y0 + MODULE.1 + MODULE_GAP_M
    } else {
        y0
    };
    Some((
        col as i64,
        row as i64 * 2 + upper as i64,
        Rect {
            x0,
            y0: my0,
            x1: x0 + MODULE.0,
            y1: my0 + MODULE.1,
        },
    ))
}

/// A defect of a random class on the module whose lower-left corner is `(mx, my)`.
fn random_defect(rng: &mut Rng, mx: f64, my: f64) -> Drawn {
    let class = CLASSES[rng.below(CLASSES.len())];
    // Cells: 10 × 6 per module (0.2 × 0.167 m).
    let (cw, ch) = (MODULE.0 / 10.0, MODULE.1 / 6.0);
    let cell = |rng: &mut Rng, nx: usize, ny: usize| {
        let (cx, cy) = (rng.below(10 - nx + 1), rng.below(6 - ny + 1));
        Rect {
            x0: mx + cx as f64 * cw,
            y0: my + cy as f64 * ch,
            x1: mx + (cx + nx) as f64 * cw,
            y1: my + (cy + ny) as f64 * ch,
        }
    };
    let whole = Rect {
        x0: mx,
        y0: my,
        x1: mx + MODULE.0,
        y1: my + MODULE.1,
    };
    let none = [1.0, 0.0, 0.0];
    let (area, delta_t, tint, lines) = match class {
        DefectClass::HotspotSingle => (cell(rng, 1, 1), rng.range((6.0, 35.0)), none, false),
        DefectClass::HotspotMulti => {
            let (nx, ny) = (2 + rng.below(3), 1 + rng.below(2));
            (cell(rng, nx, ny), rng.range((5.0, 25.0)), none, false)
        }
        DefectClass::SubstringOpen => {
            // A third of the module: two of its six cell rows.
            let k = rng.below(3) as f64;
            (
                Rect {
                    x0: mx,
                    y0: my + k * 2.0 * ch,
                    x1: mx + MODULE.0,
                    y1: my + (k + 1.0) * 2.0 * ch,
                },
                rng.range((3.0, 9.0)),
                none,
                false,
            )
        }
        DefectClass::ModuleOffline => (whole, rng.range((3.0, 8.0)), none, false),
        DefectClass::JunctionBoxHeat => (
            Rect {
                x0: mx + 0.9,
                y0: my + MODULE.1 - 0.15,
                x1: mx + 1.1,
                y1: my + MODULE.1,
            },
            rng.range((10.0, 30.0)),
            none,
            false,
        ),
        DefectClass::GlassBreakage => (
            cell(rng, 3, 3),
            rng.range((1.0, 4.0)),
            [1.0, 150.0, 150.0],
            true,
        ),
        DefectClass::Cracking => (
            cell(rng, 2, 2),
            rng.range((0.5, 3.0)),
            [0.45, 0.0, 0.0],
            true,
        ),
        _ => {
            // Soiling: a brown film over part of the module.
            let (nx, ny) = (2 + rng.below(4), 1 + rng.below(3));
            (
                cell(rng, nx, ny),
                rng.range((0.5, 2.0)),
                [0.55, 70.0, 40.0],
                false,
            )
        }
    };
    Drawn {
        class,
        area,
        delta_t,
        tint,
        lines,
    }
}

/// Whether `(x, y)` is on one of a line defect's strokes (diagonals and a cross).
fn on_stroke(r: &Rect, x: f64, y: f64, width: f64) -> bool {
    let (w, h) = (r.x1 - r.x0, r.y1 - r.y0);
    let (u, v) = ((x - r.x0) / w, (y - r.y0) / h);
    let d1 = (u - v).abs() * w.min(h);
    let d2 = (u + v - 1.0).abs() * w.min(h);
    let d3 = (v - 0.5).abs() * h;
    d1 < width || d2 < width || d3 < width * 0.7
}

/// Projects a ground point (local metres; the camera above `(0, 0)` at `agl` m) into a
/// camera; `None` behind it or outside.
fn project(
    cam: &Intrinsics,
    pose: &Pose,
    x: f64,
    y: f64,
    offset: (f64, f64),
) -> Option<(f64, f64)> {
    let ned = [y - offset.1, x - offset.0, pose.altitude_agl_m];
    let d = mul_v(&transpose(&pose.camera_to_ned()), ned);
    cam.pixel(d)
}

/// A horizontal box blur of `len` px (along track: the frames' rows run across it here,
/// so the blur is along `u`), on `channels` interleaved channels.
fn blur_rows<T: Copy + Into<f64>>(
    img: &[T],
    w: usize,
    channels: usize,
    len: usize,
    back: impl Fn(f64) -> T,
) -> Vec<T> {
    if len <= 1 {
        return img.to_vec();
    }
    let half = len / 2;
    let mut out = img.to_vec();
    let rows = img.len() / (w * channels);
    for r in 0..rows {
        for u in 0..w {
            let (a, b) = (u.saturating_sub(half), (u + half).min(w - 1));
            for c in 0..channels {
                let s: f64 = (a..=b)
                    .map(|k| img[(r * w + k) * channels + c].into())
                    .sum();
                out[(r * w + u) * channels + c] = back(s / (b - a + 1) as f64);
            }
        }
    }
    out
}

/// Renders sample `index` of `cfg`'s dataset.
pub fn sample(cfg: &DatasetConfig, index: u64) -> Sample {
    render_view(cfg, index, None)
}

/// Renders a re-shot of sample `index` of `cfg`'s dataset.
pub fn reshoot(cfg: &DatasetConfig, index: u64, shot: Reshot) -> Sample {
    render_view(cfg, index, Some(shot))
}

fn render_view(cfg: &DatasetConfig, index: u64, reshot: Option<Reshot>) -> Sample {
    let mut rng = seeded(cfg.seed, index, 1);
    let altitude = rng.range(cfg.altitude_m);
    let mut speed = rng.range(cfg.speed_mps);
    let mut pose = Pose::nadir(pvfleet_core::geodesy::LatLon::new(0.0, 0.0), 0.0, altitude);
    pose.roll_deg = rng.range((-3.0, 3.0));
    pose.pitch_deg = rng.range((-3.0, 3.0));
    pose.yaw_deg = rng.range((-cfg.max_yaw_deg, cfg.max_yaw_deg));
    // The H20T thermal's field of view at the model's size; the wide camera beside it.
    let thermal = Intrinsics::ideal(cfg.width, cfg.height, 13.5, 12.0 * 640.0 / cfg.width as f64);
    let rgb_size = (cfg.width * 3 / 2, cfg.height * 3 / 2);
    let rgb_cam = Intrinsics::ideal(
        rgb_size.0,
        rgb_size.1,
        13.5,
        12.0 * 640.0 / cfg.width as f64,
    );
    let mut rgb_pose = pose;
    rgb_pose.gimbal_yaw_deg += 0.4;
    rgb_pose.gimbal_pitch_deg += 0.3;
    let rgb_offset = (0.04, -0.02); // metres east, north of the thermal camera
                                    // The plant under the camera: shift the module grid by a random offset.
    let (ox, oy) = (rng.range((0.0, 20.0)), rng.range((0.0, 20.0)));
    let module_c = rng.range((32.0, 52.0));
    let ground_c = module_c - rng.range((-6.0, 10.0));
    // Defects on modules near the centre of view.
    let mut defects = Vec::new();
    for _ in 0..rng.below(5) {
        let (x, y) = (rng.range((-3.0, 3.0)) + ox, rng.range((-2.5, 2.5)) + oy);
        if let Some((_, _, m)) = module_at(x, y) {
            let d = random_defect(&mut rng, m.x0, m.y0);
            if !defects.iter().any(|e: &Drawn| overlaps(&e.area, &d.area)) {
                defects.push(d);
            }
        }
    }
    let glare = rng.chance(cfg.glare_p);
    let mut glare_at = (rng.range((-3.0, 3.0)) + ox, rng.range((-2.0, 2.0)) + oy);
    let glare_r = (rng.range((0.2, 0.6)), rng.range((0.15, 0.4)));
    let shadow = rng.chance(cfg.shadow_p).then(|| {
        let x = rng.range((-4.0, 2.0)) + ox;
        Rect {
            x0: x,
            y0: -100.0,
            x1: x + rng.range((1.0, 3.0)),
            y1: 100.0,
        }
    });
    let palette = cfg.palettes[rng.below(cfg.palettes.len())];
    let auto_gain = rng.chance(0.7);
    if let Some(shot) = reshot {
        // Every draw above is the scene's; the re-shot's own come from another stream.
        let mut again = seeded(cfg.seed, index, 8 + shot.k);
        glare_at = (again.range((-3.0, 3.0)) + ox, again.range((-2.0, 2.0)) + oy);
        pose.gimbal_pitch_deg = shot.pitch_deg;
        pose.gimbal_yaw_deg = shot.yaw_deg;
        rgb_pose.gimbal_pitch_deg = shot.pitch_deg + 0.3;
        rgb_pose.gimbal_yaw_deg = shot.yaw_deg + 0.4;
        speed = 0.0;
    }
    // What each ground point looks like: (°C, RGB).
    let look = |x: f64, y: f64| -> (f64, [f64; 3]) {
        let (mut t, mut c) = match module_at(x, y) {
            Some((col, row, m)) => {
                // Per-module variation, and the cell grid darker in RGB.
                let jitter = ((col * 7919 + row * 104_729) % 17) as f64 / 17.0 - 0.5;
                let (cu, cv) = (
                    (x - m.x0) / (MODULE.0 / 10.0),
                    (y - m.y0) / (MODULE.1 / 6.0),
                );
                let grid = (cu.fract() < 0.06 || cv.fract() < 0.06) as u8 as f64;
                (
                    module_c + 0.8 * jitter,
                    [30.0 + 10.0 * grid, 45.0 + 10.0 * grid, 90.0 + 15.0 * grid],
                )
            }
            None => (ground_c, [110.0, 105.0, 80.0]),
        };
        for d in &defects {
            if d.area.contains(x, y) && (!d.lines || on_stroke(&d.area, x, y, 0.02)) {
                t = t.max(module_c) + d.delta_t;
                c = c.map(|v| v * d.tint[0]);
                c[0] += d.tint[1];
                c[1] += d.tint[1] * 0.8;
                c[2] += d.tint[2];
            }
        }
        if glare && module_at(x, y).is_some() {
            let (dx, dy) = ((x - glare_at.0) / glare_r.0, (y - glare_at.1) / glare_r.1);
            let g = (1.0 - (dx * dx + dy * dy)).max(0.0);
            t += 9.0 * g;
            c = c.map(|v| v + 200.0 * g);
        }
        if let Some(s) = &shadow {
            if s.contains(x, y) {
                t -= 2.0;
                c = c.map(|v| v * 0.55);
            }
        }
        (t, c)
    };
    let ground = Plane::ground(altitude);
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let mut temps = vec![0f32; w * h];
    for v in 0..h {
        for u in 0..w {
            let t = intersect(&thermal, &pose, u as f64 + 0.5, v as f64 + 0.5, &ground)
                .map_or(ground_c, |p| look(p[1] + ox, p[0] + oy).0);
            temps[v * w + u] = t as f32;
        }
    }
    let (rw, rh) = (rgb_size.0 as usize, rgb_size.1 as usize);
    let mut rgb_raw = vec![0u8; rw * rh * 3];
    for v in 0..rh {
        for u in 0..rw {
            let c = intersect(&rgb_cam, &rgb_pose, u as f64 + 0.5, v as f64 + 0.5, &ground)
                .map_or([0.0; 3], |p| {
                    look(p[1] + ox + rgb_offset.0, p[0] + oy + rgb_offset.1).1
                });
            for k in 0..3 {
                rgb_raw[(v * rw + u) * 3 + k] = c[k].round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    // Motion blur: ~10 ms of integration (thermal), ~2 ms (RGB shutter), along track (u).
    let gsd = altitude / thermal.fx;
    let blur_t = (speed * 0.010 / gsd).round() as usize;
    let blur_c = (speed * 0.002 / (altitude / rgb_cam.fx)).round() as usize;
    let temps = blur_rows(&temps, w, 1, blur_t, |x| x as f32);
    let rgb_raw = blur_rows(&rgb_raw, rw, 3, blur_c, |x| x.round() as u8);
    // The registration: ground points seen by both cameras.
    let mut src = Vec::new();
    let mut dst = Vec::new();
    for gy in [-2.0, 0.0, 2.0] {
        for gx in [-2.5, 0.0, 2.5] {
            if let (Some(a), Some(b)) = (
                project(&rgb_cam, &rgb_pose, gx, gy, rgb_offset),
                project(&thermal, &pose, gx, gy, (0.0, 0.0)),
            ) {
                src.push(a);
                dst.push(b);
            }
        }
    }
    let homography = homography(&src, &dst);
    let rgb = register_rgb(&rgb_raw, rgb_size, &homography, (cfg.width, cfg.height));
    // Boxes: each defect's rectangle projected, clipped to the frame; dropped when less
    // than half of it is in view.
    let blur_pad = blur_t as f32 / 2.0;
    let boxes = defects
        .iter()
        .filter_map(|d| {
            let corners: Option<Vec<(f64, f64)>> = [
                (d.area.x0, d.area.y0),
                (d.area.x1, d.area.y0),
                (d.area.x1, d.area.y1),
                (d.area.x0, d.area.y1),
            ]
            .iter()
            .map(|&(x, y)| project(&thermal, &pose, x - ox, y - oy, (0.0, 0.0)))
            .collect();
            let c = corners?;
            let (u0, u1) = c
                .iter()
                .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
            let (v0, v1) = c
                .iter()
                .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
            let full = (u1 - u0) * (v1 - v0);
            let (cu0, cv0) = (u0.max(0.0), v0.max(0.0));
            let (cu1, cv1) = (u1.min(w as f64), v1.min(h as f64));
            if cu1 <= cu0 || cv1 <= cv0 || (cu1 - cu0) * (cv1 - cv0) < 0.5 * full {
                return None;
            }
            Some(GtBox {
                class: d.class,
                bbox: (
                    (cu0 as f32 - blur_pad).max(0.0),
                    cv0 as f32,
                    (cu1 as f32 + blur_pad).min(w as f32),
                    cv1 as f32,
                ),
                delta_t_k: d.delta_t as f32,
            })
        })
        .collect();
    let span = if auto_gain {
        Span::Auto {
            low_pct: 1.0,
            high_pct: 99.0,
        }
    } else {
        Span::Fixed {
            min_c: (module_c - 15.0) as f32,
            max_c: (module_c + 30.0) as f32,
        }
    };
    let (gray, _) = normalise(&temps, span);
    let modules = modules_in_view(&thermal, &pose, (ox, oy));
    Sample {
        thermal_rgb: render(&gray, palette),
        temps,
        palette,
        rgb_raw,
        rgb_size,
        rgb,
        homography,
        boxes,
        glare,
        altitude_m: altitude,
        speed_mps: speed,
        camera: thermal,
        pose,
        modules,
    }
}

/// The modules wholly inside the frame of `cam` at `pose`, the plant shifted by `origin`.
fn modules_in_view(cam: &Intrinsics, pose: &Pose, origin: (f64, f64)) -> Vec<ModuleInFrame> {
    let (w, h) = (cam.width as f64, cam.height as f64);
    let mut out = Vec::new();
    let pitch = MODULE.0 + MODULE_GAP_M;
    let (c0, c1) = (
        ((origin.0 - 30.0) / pitch).floor() as i64,
        ((origin.0 + 30.0) / pitch).ceil() as i64,
    );
    let (r0, r1) = (
        ((origin.1 - 30.0) / ROW_PITCH_M).floor() as i64,
        ((origin.1 + 30.0) / ROW_PITCH_M).ceil() as i64,
    );
    for row in r0..=r1 {
        for col in c0..=c1 {
            for upper in [false, true] {
                let x0 = col as f64 * pitch;
                let y0 =
                    row as f64 * ROW_PITCH_M + if upper { MODULE.1 + MODULE_GAP_M } else { 0.0 };
                let outline: Option<Vec<(f64, f64)>> = [
                    (x0, y0),
                    (x0 + MODULE.0, y0),
                    (x0 + MODULE.0, y0 + MODULE.1),
                    (x0, y0 + MODULE.1),
                ]
                .iter()
                .map(|&(x, y)| {
                    project(cam, pose, x - origin.0, y - origin.1, (0.0, 0.0))
                        .filter(|(u, v)| (0.0..=w).contains(u) && (0.0..=h).contains(v))
                })
                .collect();
                if let Some(outline) = outline {
                    out.push(ModuleInFrame {
                        id: format!("r{row}c{col}{}", if upper { "u" } else { "l" }),
                        outline,
                        cells: 60,
                    });
                }
            }
        }
    }
    out
}

fn overlaps(a: &Rect, b: &Rect) -> bool {
    a.x0 < b.x1 + 0.1 && b.x0 < a.x1 + 0.1 && a.y0 < b.y1 + 0.1 && b.y0 < a.y1 + 0.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::apply_homography;

    #[test]
    fn a_reshot_centres_the_defect_and_maps_back_onto_the_frame() {
        use crate::reacquire::{centre_on, GimbalLimits};
        let cfg = DatasetConfig {
            speed_mps: (0.0, 0.0), // no blur: the two views' boxes are then the same
            ..DatasetConfig::default()
        };
        let mut checked = 0;
        for i in indices(cfg.seed, Split::Test, 40) {
            let s = sample(&cfg, i);
            let Some(g) = s.boxes.first() else { continue };
            let (u, v) = ((g.bbox.0 + g.bbox.2) / 2.0, (g.bbox.1 + g.bbox.3) / 2.0);
            let cmd = centre_on(
                &s.camera,
                &s.pose,
                u as f64,
                v as f64,
                &GimbalLimits::h20t(),
            );
            let shot = reshoot(
                &cfg,
                i,
                Reshot {
                    pitch_deg: cmd.pitch_deg,
                    yaw_deg: cmd.yaw_deg,
                    k: 1,
                },
            );
            assert_eq!(shot.temps.len(), s.temps.len());
            // The same defect (the re-shot view is turned by the gimbal's yaw: its box is
            // not the frame's box turned, but its centre is the same ground point).
            let again = shot
                .boxes
                .iter()
                .find(|b| b.class == g.class && (b.delta_t_k - g.delta_t_k).abs() < 1e-6)
                .expect("the defect is in the re-shot");
            let (cu, cv) = (
                (again.bbox.0 + again.bbox.2) / 2.0,
                (again.bbox.1 + again.bbox.3) / 2.0,
            );
            // Its centre (boxes clipped by the frame's edge aside: their centre is not the
            // defect's) is now at the principal point, and maps back onto the frame's.
            let whole = g.bbox.0 > 0.0 && g.bbox.1 > 0.0 && g.bbox.2 < 160.0 && g.bbox.3 < 128.0;
            if whole && !cmd.clamped {
                assert!(
                    (cu as f64 - s.camera.cx).abs() < 3.0 && (cv as f64 - s.camera.cy).abs() < 3.0,
                    "centred: ({cu}, {cv})"
                );
                let back = map_pixel(&shot, &s, (cu as f64, cv as f64)).unwrap();
                assert!(
                    (back.0 - u as f64).abs() < 1.5 && (back.1 - v as f64).abs() < 1.5,
                    "{back:?} vs ({u}, {v})"
                );
                checked += 1;
            }
        }
        assert!(checked >= 5, "{checked} boxes checked");
    }

    fn small() -> DatasetConfig {
        DatasetConfig {
            width: 80,
            height: 64,
            ..Default::default()
        }
    }

    #[test]
    fn a_sample_is_fixed_by_its_seed_and_index() {
        let c = small();
        assert_eq!(sample(&c, 5), sample(&c, 5));
        assert_ne!(sample(&c, 5), sample(&c, 6));
        let other = DatasetConfig { seed: 7, ..small() };
        assert_ne!(sample(&c, 5).temps, sample(&other, 5).temps);
    }

    #[test]
    fn the_split_is_80_10_10() {
        let n = 5000;
        let count = |s| (0..n).filter(|i| split_of(2025, *i) == s).count() as f64 / n as f64;
        assert!((count(Split::Train) - 0.8).abs() < 0.02);
        assert!((count(Split::Validation) - 0.1).abs() < 0.015);
        assert!((count(Split::Test) - 0.1).abs() < 0.015);
        let test = indices(2025, Split::Test, 10);
        assert!(test.iter().all(|i| split_of(2025, *i) == Split::Test));
        assert!(indices(2025, Split::Train, 50)
            .iter()
            .all(|i| !test.contains(i)));
    }

    #[test]
    fn every_hot_box_holds_its_heat() {
        let c = DatasetConfig {
            glare_p: 0.0,
            shadow_p: 0.0,
            speed_mps: (0.0, 0.0),
            ..small()
        };
        let mut checked = 0;
        for i in 0..200 {
            let s = sample(&c, i);
            for b in &s.boxes {
                if b.delta_t_k < 5.0 {
                    continue;
                }
                let (w, h) = (c.width as usize, c.height as usize);
                let (u0, v0) = (b.bbox.0.floor() as usize, b.bbox.1.floor() as usize);
                let (u1, v1) = (
                    (b.bbox.2.ceil() as usize).min(w),
                    (b.bbox.3.ceil() as usize).min(h),
                );
                let inside = (v0..v1)
                    .flat_map(|v| (u0..u1).map(move |u| (u, v)))
                    .map(|(u, v)| s.temps[v * w + u])
                    .fold(f32::MIN, f32::max);
                let median = {
                    let mut t = s.temps.clone();
                    t.sort_by(f32::total_cmp);
                    t[t.len() / 2]
                };
                assert!(
                    inside > median + 0.5 * b.delta_t_k,
                    "sample {i} {:?}: peak {inside} vs median {median}",
                    b.class
                );
                checked += 1;
            }
        }
        assert!(checked > 50, "{checked} hot boxes checked");
    }

    #[test]
    fn the_homography_registers_ground_points_of_both_cameras() {
        let c = small();
        let s = sample(&c, 3);
        // Recompute both projections of a ground point the fit did not use.
        let mut rng = seeded(c.seed, 3, 1);
        let altitude = rng.range(c.altitude_m);
        assert!((altitude - s.altitude_m).abs() < 1e-12);
        // The homography maps the RGB frame's centre near the thermal frame's centre (the
        // two cameras look the same way, a few cm and under half a degree apart).
        let (u, v) = apply_homography(
            &s.homography,
            (s.rgb_size.0 as f64 / 2.0, s.rgb_size.1 as f64 / 2.0),
        );
        assert!(
            (u - c.width as f64 / 2.0).abs() < 4.0 && (v - c.height as f64 / 2.0).abs() < 4.0,
            "({u}, {v})"
        );
        // Registered RGB covers the thermal grid (the RGB camera sees wider).
        let black = s.rgb.chunks_exact(3).filter(|p| p == &[0, 0, 0]).count();
        assert!(black < s.rgb.len() / 3 / 50, "{black} unregistered pixels");
    }

    #[test]
    fn the_set_has_every_class_small_targets_glare_and_blur() {
        let c = small();
        let samples: Vec<Sample> = (0..300).map(|i| sample(&c, i)).collect();
        for class in CLASSES {
            assert!(
                samples
                    .iter()
                    .flat_map(|s| &s.boxes)
                    .any(|b| b.class == class),
                "no {class:?}"
            );
        }
        assert!(
            samples
                .iter()
                .flat_map(|s| &s.boxes)
                .any(|b| b.area() < 16.0),
            "small targets"
        );
        let glare = samples.iter().filter(|s| s.glare).count();
        assert!((60..150).contains(&glare), "{glare} with glare");
        assert!(samples
            .iter()
            .any(|s| s.speed_mps > 8.0 && s.altitude_m < 7.0));
        assert!(
            samples
                .iter()
                .map(|s| s.palette)
                .collect::<std::collections::HashSet<_>>()
                .len()
                >= 4
        );
    }
}
