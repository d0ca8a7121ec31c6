//! A plant with its electrical hierarchy, ground-truth defects of every class with a ΔT,
//! and UAVs flying lawnmower surveys over it frame by frame: what each frame's detector
//! sees (misses, glare false alarms, fragments), the onboard de-duplication (haversine
//! DBSCAN over the flight's detections, the paper's Algorithm 1) and the v1 reports that
//! leave the drone. Deterministic for a seed; every detection keeps its truth.
//!
//! The sensing model, each constant named and documented where it is defined:
//! - the camera is the H20T's radiometric thermal core (640 × 512, 12 µm pixels, 13.5 mm
//!   lens), so the ground sampling distance is `pitch × altitude / focal`;
//! - a defect is visible in a frame when its centre is in the footprint; it is detected with
//!   a probability that falls with its size in pixels (altitude), with motion blur
//!   (`speed × thermal time constant`, relative to the hot area's size) and with a small ΔT;
//! - the reported position carries the pose error: a per-flight GNSS bias (RTK or not) and
//!   per-frame attitude and pixel error;
//! - glare false alarms appear per frame at random spots and follow the drone (specular
//!   reflections move with the viewpoint), so they rarely line up across frames.

use crate::Rng;
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::geodesy::{LatLon, LocalFrame};
use pvfleet_core::layout::{Module, ModuleLayout};
use pvfleet_core::taxonomy::DefectClass;
use serde_json::{json, Value};

/// Module size and spacing of the simulated plant, metres.
const MODULE_W: f64 = 2.0;
const MODULE_H: f64 = 1.0;
const GAP_X: f64 = 0.02;
const GAP_Y: f64 = 0.05;
/// Modules per string (one tier of a table); strings per combiner; combiners per inverter.
const STRING_LEN: usize = 26;
const STRINGS_PER_COMBINER: usize = 12;
const COMBINERS_PER_INVERTER: usize = 8;
/// Gap between tables in a row, and between rows of tables, metres.
const TABLE_GAP: f64 = 1.0;
const ROW_GAP: f64 = 4.0;
/// Rated power of one module, W (for the plant's size in MW).
pub const MODULE_POWER_W: f64 = 500.0;

/// Where a module sits in the plant's electrical hierarchy.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModulePlace {
    /// Row of tables.
    pub row: usize,
    /// Table in the row.
    pub table: usize,
    /// String (global index).
    pub string: usize,
    /// Combiner box.
    pub combiner: usize,
    /// Inverter.
    pub inverter: usize,
}

/// A simulated plant: the module layout and each module's place.
#[derive(Debug, Clone)]
pub struct Plant {
    /// The layout (module ids `INV{i}-CB{c}-S{s}-M{m}`).
    pub layout: ModuleLayout,
    /// Per module, in layout order.
    pub places: Vec<ModulePlace>,
    /// South-west corner.
    pub origin: LatLon,
    /// Extent east and north, metres.
    pub size_m: (f64, f64),
}

/// A plant of about `modules` modules: rows of tables of two tiers of one string each,
/// `tables_per_row` tables a row.
pub fn plant(origin: LatLon, modules: usize, tables_per_row: usize) -> Plant {
    let f = LocalFrame::new(origin);
    let per_table = 2 * STRING_LEN;
    let tables = modules.div_ceil(per_table);
    let rows = tables.div_ceil(tables_per_row);
    let table_w = STRING_LEN as f64 * (MODULE_W + GAP_X) + TABLE_GAP;
    let row_pitch = 2.0 * (MODULE_H + GAP_Y) + ROW_GAP;
    let mut list = Vec::with_capacity(tables * per_table);
    let mut places = Vec::with_capacity(tables * per_table);
    for t in 0..tables {
        let (row, table) = (t / tables_per_row, t % tables_per_row);
        for tier in 0..2 {
            let string = t * 2 + tier;
            let combiner = string / STRINGS_PER_COMBINER;
            let inverter = combiner / COMBINERS_PER_INVERTER;
            for m in 0..STRING_LEN {
                let x = table as f64 * table_w + m as f64 * (MODULE_W + GAP_X);
                let y = row as f64 * row_pitch + tier as f64 * (MODULE_H + GAP_Y);
                let ring = [
                    (0.0, 0.0),
                    (MODULE_W, 0.0),
                    (MODULE_W, MODULE_H),
                    (0.0, MODULE_H),
                ]
                .iter()
                .map(|(dx, dy)| f.to_geo((x + dx, y + dy)))
                .collect();
                list.push(Module::new(
                    format!("INV{inverter:02}-CB{combiner:03}-S{string:04}-M{m:02}"),
                    ring,
                ));
                places.push(ModulePlace {
                    row,
                    table,
                    string,
                    combiner,
                    inverter,
                });
            }
        }
    }
    Plant {
        layout: ModuleLayout::new(list).expect("the simulated layout is valid"),
        places,
        origin,
        size_m: (tables_per_row as f64 * table_w, rows as f64 * row_pitch),
    }
}

impl Plant {
    /// Rated power, MW.
    pub fn megawatts(&self) -> f64 {
        self.places.len() as f64 * MODULE_POWER_W / 1e6
    }

    /// The layout as a GeoJSON FeatureCollection a site can import (`module_id`, and the
    /// electrical hierarchy as further properties).
    pub fn geojson(&self) -> String {
        let features: Vec<Value> = self
            .layout
            .modules()
            .iter()
            .zip(&self.places)
            .map(|(m, p)| {
                let mut ring: Vec<[f64; 2]> = m.ring.iter().map(|q| [q.lon_deg, q.lat_deg]).collect();
                ring.push(ring[0]);
                json!({"type": "Feature",
                       "properties": {"module_id": m.id, "row": p.row, "table": p.table,
                                      "string": p.string, "combiner": p.combiner, "inverter": p.inverter},
                       "geometry": {"type": "Polygon", "coordinates": [ring]}})
            })
            .collect();
        json!({"type": "FeatureCollection", "features": features}).to_string()
    }
}

/// A ground-truth defect.
#[derive(Debug, Clone, PartialEq)]
pub struct Defect {
    /// Its class.
    pub class: DefectClass,
    /// The module it is on.
    pub module: u32,
    /// Where (for a module- or string-wide defect: the module's centre).
    pub position: LatLon,
    /// Peak temperature over the module's reference, K.
    pub delta_t_k: f64,
    /// Size of the hot area, metres (what the detector must resolve).
    pub size_m: f64,
}

/// The class mix of defects and their ΔT range, K, and hot-area size, m. Shares follow the
/// orders of magnitude of published IR surveys (docs/TAXONOMY.md): single hot cells dominate.
const CLASS_MIX: [(DefectClass, f64, (f64, f64), f64); 10] = [
    (DefectClass::HotspotSingle, 0.38, (8.0, 40.0), 0.16),
    (DefectClass::HotspotMulti, 0.14, (6.0, 30.0), 0.35),
    (DefectClass::SubstringOpen, 0.12, (3.0, 8.0), 0.6),
    (DefectClass::JunctionBoxHeat, 0.06, (15.0, 50.0), 0.12),
    (DefectClass::ModuleOffline, 0.05, (2.0, 6.0), 1.0),
    (DefectClass::GlassBreakage, 0.04, (4.0, 20.0), 0.3),
    (DefectClass::Cracking, 0.06, (2.0, 10.0), 0.25),
    (DefectClass::Soiling, 0.08, (1.5, 6.0), 0.4),
    (DefectClass::Shading, 0.04, (1.0, 4.0), 0.5),
    (DefectClass::Vegetation, 0.03, (1.5, 5.0), 0.5),
];

/// Seeds defects on `fraction` of the modules, with the class mix above; a share of them in
/// pairs on the module across the row (the fleet-scale chaining case, docs/EVALUATION.md).
pub fn seed_defects(
    plant: &Plant,
    fraction: f64,
    pair_fraction: f64,
    rng: &mut Rng,
) -> Vec<Defect> {
    let modules = plant.layout.modules();
    let n = ((modules.len() as f64) * fraction).round() as usize;
    let mut taken = vec![false; modules.len()];
    let mut out = Vec::with_capacity(n);
    let total: f64 = CLASS_MIX.iter().map(|c| c.1).sum();
    let make = |m: usize, rng: &mut Rng| {
        let mut pick = rng.unit() * total;
        let mut entry = CLASS_MIX[0];
        for c in CLASS_MIX {
            if pick < c.1 {
                entry = c;
                break;
            }
            pick -= c.1;
        }
        let (class, _, (lo, hi), size_m) = entry;
        let f = LocalFrame::new(modules[m].ring[0]);
        let whole = size_m >= 0.6;
        let (x, y) = if whole {
            (MODULE_W / 2.0, MODULE_H / 2.0)
        } else {
            (
                0.15 + rng.unit() * (MODULE_W - 0.3),
                0.15 + rng.unit() * (MODULE_H - 0.3),
            )
        };
        Defect {
            class,
            module: m as u32,
            position: f.to_geo((x, y)),
            delta_t_k: lo + rng.unit() * (hi - lo),
            size_m,
        }
    };
    while out.len() < n {
        let m = rng.below(modules.len());
        if taken[m] {
            continue;
        }
        taken[m] = true;
        out.push(make(m, rng));
        if rng.unit() < pair_fraction {
            // The module in the other tier of the same table, same column.
            let p = &plant.places[m];
            let col = m % STRING_LEN;
            let other_string = p.string ^ 1;
            let n2 = other_string * STRING_LEN + col;
            if n2 < modules.len() && !taken[n2] {
                taken[n2] = true;
                out.push(make(n2, rng));
            }
        }
    }
    out
}

/// What became of a defect a year on (the truth a comparison of the two inspections is
/// scored against, docs/EVALUATION.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Repaired or replaced: gone in year two.
    Repaired,
    /// Hotter: ΔT up 6–20 K.
    Grown,
    /// Cooler (cleaned, the shade cut back, a bypass diode replaced): ΔT down 6–12 K, to at
    /// least 1 K.
    Eased,
    /// The same fault, ΔT within ±0.7 K (1σ).
    Unchanged,
}

/// How a plant changes over a year.
#[derive(Debug, Clone, Copy)]
pub struct YearParams {
    /// Share of defects repaired.
    pub p_repaired: f64,
    /// Share that grow.
    pub p_grown: f64,
    /// Share that ease.
    pub p_eased: f64,
    /// New defects, as a share of the modules.
    pub new_fraction: f64,
}

impl Default for YearParams {
    fn default() -> Self {
        YearParams {
            p_repaired: 0.15,
            p_grown: 0.15,
            p_eased: 0.05,
            new_fraction: 0.01,
        }
    }
}

/// The plant a year on.
#[derive(Debug, Clone, PartialEq)]
pub struct NextYear {
    /// The defects present in year two (what its flights see).
    pub defects: Vec<Defect>,
    /// For each of `defects`, its id over both years: year one's index for a defect that
    /// stayed, `year_one.len() + k` for the `k`-th new one.
    pub ids: Vec<u32>,
    /// Each year-one defect's fate.
    pub fates: Vec<Fate>,
}

/// Ages the plant by a year: each of `year_one` is repaired, grows, eases or stays (shares
/// in `params`), and new defects appear on modules that had none (the class mix and pairing
/// of [`seed_defects`]).
pub fn next_year(
    plant: &Plant,
    year_one: &[Defect],
    params: &YearParams,
    rng: &mut Rng,
) -> NextYear {
    let mut out = NextYear {
        defects: Vec::with_capacity(year_one.len()),
        ids: Vec::with_capacity(year_one.len()),
        fates: Vec::with_capacity(year_one.len()),
    };
    for (k, d) in year_one.iter().enumerate() {
        let pick = rng.unit();
        let fate = if pick < params.p_repaired {
            Fate::Repaired
        } else if pick < params.p_repaired + params.p_grown {
            Fate::Grown
        } else if pick < params.p_repaired + params.p_grown + params.p_eased {
            Fate::Eased
        } else {
            Fate::Unchanged
        };
        out.fates.push(fate);
        let delta_t_k = match fate {
            Fate::Repaired => continue,
            Fate::Grown => d.delta_t_k + 6.0 + rng.unit() * 14.0,
            Fate::Eased => (d.delta_t_k - 6.0 - rng.unit() * 6.0).max(1.0),
            Fate::Unchanged => (d.delta_t_k + rng.gauss() * 0.7).max(1.0),
        };
        out.defects.push(Defect { delta_t_k, ..*d });
        out.ids.push(k as u32);
    }
    // New defects on modules free in both years: seeded over the plant, the taken ones
    // dropped (the fraction is of the modules, so this is close to `new_fraction`).
    let taken: std::collections::HashSet<u32> = year_one.iter().map(|d| d.module).collect();
    let fresh = seed_defects(plant, params.new_fraction, 0.3, rng);
    for (k, d) in fresh
        .into_iter()
        .filter(|d| !taken.contains(&d.module))
        .enumerate()
    {
        out.ids.push((year_one.len() + k) as u32);
        out.defects.push(d);
    }
    out
}

/// The H20T's radiometric thermal camera.
#[derive(Debug, Clone, Copy)]
pub struct Camera {
    /// Pixels across and along track.
    pub width_px: u32,
    /// Pixels along track.
    pub height_px: u32,
    /// Pixel pitch, m.
    pub pitch_m: f64,
    /// Focal length, m.
    pub focal_m: f64,
    /// Microbolometer thermal time constant, s (motion blur ≈ speed × this).
    pub time_constant_s: f64,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            width_px: 640,
            height_px: 512,
            pitch_m: 12e-6,
            focal_m: 13.5e-3,
            time_constant_s: 0.010,
        }
    }
}

impl Camera {
    /// Ground sampling distance at `altitude_m`, m per pixel.
    pub fn gsd_m(&self, altitude_m: f64) -> f64 {
        self.pitch_m * altitude_m / self.focal_m
    }
}

/// How a UAV flies a survey.
#[derive(Debug, Clone, Copy)]
pub struct FlightPlan {
    /// Height above the modules, m.
    pub altitude_m: f64,
    /// Ground speed, m/s.
    pub speed_mps: f64,
    /// Side overlap of neighbouring lines, [0, 1).
    pub side_overlap: f64,
    /// Frames the onboard detector processes per second.
    pub detector_hz: f64,
    /// RTK fix (per-flight bias σ 0.03 m) or plain GNSS (σ 1.5 m).
    pub rtk: bool,
}

impl Default for FlightPlan {
    fn default() -> Self {
        FlightPlan {
            altitude_m: 10.0,
            speed_mps: 5.0,
            side_overlap: 0.3,
            detector_hz: 5.0,
            rtk: true,
        }
    }
}

/// The detector's error model.
#[derive(Debug, Clone, Copy)]
pub struct DetectorModel {
    /// Best per-frame detection probability (large, sharp, hot target).
    pub p_max: f64,
    /// Hot-area size in pixels at which detection is 50 % likely.
    pub half_size_px: f64,
    /// Motion blur as a share of the hot area's size at which detection falls to 1/e (the
    /// smear relative to the target, not in pixels: flying lower magnifies both).
    pub blur_scale: f64,
    /// ΔT at which detection is 50 % likely, K.
    pub half_delta_t_k: f64,
    /// Glare false alarms per frame (Poisson mean).
    pub glare_per_frame: f64,
    /// Probability a detection comes as two fragments.
    pub p_fragment: f64,
    /// Probability the class is wrong (confused with another class of the mix).
    pub p_confusion: f64,
}

impl Default for DetectorModel {
    fn default() -> Self {
        DetectorModel {
            p_max: 0.92,
            half_size_px: 9.0,
            blur_scale: 0.8,
            half_delta_t_k: 2.5,
            glare_per_frame: 0.01,
            p_fragment: 0.08,
            p_confusion: 0.05,
        }
    }
}

fn logistic(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

impl DetectorModel {
    /// Probability that one frame at ground sampling distance `gsd_m` with motion blur
    /// `blur_m` (metres on the ground) detects `d`.
    pub fn p_detect(&self, d: &Defect, gsd_m: f64, blur_m: f64) -> f64 {
        let size_px = d.size_m / gsd_m;
        self.p_max
            * logistic((size_px - self.half_size_px) / (0.25 * self.half_size_px))
            * (-(blur_m / d.size_m / self.blur_scale).powi(2)).exp()
            * logistic((d.delta_t_k - self.half_delta_t_k) / 0.8)
    }
}

/// One detection in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDetection {
    /// Frame number within the flight.
    pub frame: u32,
    /// Seconds since take-off.
    pub t_s: f64,
    /// Reported (projected) centre.
    pub centroid: LatLon,
    /// Reported class.
    pub class: DefectClass,
    /// Confidence.
    pub conf: f64,
    /// Peak temperature, °C.
    pub temp_c: f64,
    /// The true defect, `None` for glare.
    pub truth: Option<u32>,
}

/// One survey line of a flight: where its frames were taken.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    /// North offset of the line from the plant's origin, m.
    pub y: f64,
    /// Each frame's (seconds since take-off, east offset m), in time order.
    pub frames: Vec<(f64, f64)>,
    /// The frames' east offsets, sorted (for counting the frames that imaged a point).
    sorted_x: Vec<f64>,
}

/// What one flight produced.
#[derive(Debug, Clone)]
pub struct Flight {
    /// The plant's origin, which the lines' offsets count from.
    pub origin: LatLon,
    /// A frame's ground footprint: across and along the line, m.
    pub footprint_m: (f64, f64),
    /// The survey lines flown.
    pub lines: Vec<Line>,
    /// Frames processed.
    pub frames: u32,
    /// Flight time, s.
    pub duration_s: f64,
    /// Every frame detection.
    pub detections: Vec<FrameDetection>,
    /// (defect, frame) pairs where the defect was in view: the frame-level recall's base.
    pub in_view: u64,
    /// Of those, detected.
    pub detected_in_view: u64,
    /// The position error the UAV states for its detections (`pos_sigma_m`): its per-flight
    /// GNSS error and per-frame attitude and pixel error together, m per axis.
    pub stated_sigma_m: f64,
    /// The scatter of one defect's frame detections within the flight (attitude and pixel
    /// error; the GNSS bias is common to the flight), m per axis: what onboard
    /// de-duplication splits clusters by.
    pub frame_sigma_m: f64,
}

/// Ambient module temperature the ΔT adds to, °C.
pub const REFERENCE_TEMP_C: f64 = 45.0;
/// Attitude error of the gimbal and IMU, degrees (1σ, per frame).
const ATTITUDE_ERR_DEG: f64 = 0.3;
/// Turn time at the end of each survey line, s.
const TURN_S: f64 = 6.0;

/// Flies one lawnmower survey over the plant (lines east–west, along the rows).
pub fn fly(
    plant: &Plant,
    truth: &[Defect],
    plan: &FlightPlan,
    cam: &Camera,
    det: &DetectorModel,
    rng: &mut Rng,
) -> Flight {
    let f = LocalFrame::new(plant.origin);
    let gsd = cam.gsd_m(plan.altitude_m);
    let across = cam.width_px as f64 * gsd; // the long side across track
    let along = cam.height_px as f64 * gsd;
    let spacing = plan.speed_mps / plan.detector_hz;
    let line_step = across * (1.0 - plan.side_overlap);
    let blur_m = plan.speed_mps * cam.time_constant_s;
    // Per-flight GNSS bias, metres east and north.
    let bias_sigma = if plan.rtk { 0.03 } else { 1.5 };
    let bias = (rng.gauss() * bias_sigma, rng.gauss() * bias_sigma);
    let frame_sigma = ((plan.altitude_m * ATTITUDE_ERR_DEG.to_radians().tan()).powi(2)
        + (2.0 * gsd).powi(2)
        + if plan.rtk { 0.0 } else { 0.3f64.powi(2) })
    .sqrt();
    // Defects sorted by x for the in-view query.
    let local: Vec<(f64, f64)> = truth.iter().map(|d| f.to_local(d.position)).collect();
    let mut by_x: Vec<usize> = (0..truth.len()).collect();
    by_x.sort_by(|&a, &b| local[a].0.total_cmp(&local[b].0));
    let xs: Vec<f64> = by_x.iter().map(|&i| local[i].0).collect();
    let (w, h) = plant.size_m;
    let lines = ((h / line_step).ceil() as usize).max(1);
    let mut out = Flight {
        origin: plant.origin,
        footprint_m: (across, along),
        lines: Vec::with_capacity(lines),
        frames: 0,
        duration_s: 0.0,
        detections: Vec::new(),
        in_view: 0,
        detected_in_view: 0,
        stated_sigma_m: (bias_sigma * bias_sigma + frame_sigma * frame_sigma).sqrt(),
        frame_sigma_m: frame_sigma,
    };
    let mut t = 0.0;
    for line in 0..lines {
        let y = (line as f64 + 0.5) * line_step;
        let steps = (w / spacing).ceil() as usize;
        let mut this_line = Line {
            y,
            frames: Vec::with_capacity(steps + 1),
            sorted_x: Vec::new(),
        };
        for s in 0..=steps {
            let x = if line % 2 == 0 {
                s as f64 * spacing
            } else {
                w - s as f64 * spacing
            };
            this_line.frames.push((t, x));
            let frame = out.frames;
            out.frames += 1;
            let lo = xs.partition_point(|&v| v < x - across / 2.0);
            let hi = xs.partition_point(|&v| v <= x + across / 2.0);
            let offset = |rng: &mut Rng| {
                (
                    bias.0 + rng.gauss() * frame_sigma,
                    bias.1 + rng.gauss() * frame_sigma,
                )
            };
            for &k in &by_x[lo..hi] {
                let (dx, dy) = local[k];
                if (dy - y).abs() > along / 2.0 {
                    continue;
                }
                out.in_view += 1;
                let d = &truth[k];
                let p = det.p_detect(d, gsd, blur_m);
                if rng.unit() >= p {
                    continue;
                }
                out.detected_in_view += 1;
                let parts = if rng.unit() < det.p_fragment { 2 } else { 1 };
                for part in 0..parts {
                    let (ex, ey) = offset(rng);
                    let frag = if parts == 2 {
                        (part as f64 - 0.5) * 0.4 * d.size_m.max(0.3)
                    } else {
                        0.0
                    };
                    let class = if rng.unit() < det.p_confusion {
                        CLASS_MIX[rng.below(CLASS_MIX.len())].0
                    } else {
                        d.class
                    };
                    out.detections.push(FrameDetection {
                        frame,
                        t_s: t,
                        centroid: f.to_geo((dx + ex + frag, dy + ey)),
                        class,
                        conf: (0.45 + 0.5 * p + rng.gauss() * 0.05).clamp(0.3, 0.99),
                        temp_c: REFERENCE_TEMP_C + d.delta_t_k + rng.gauss() * 0.7,
                        truth: Some(k as u32),
                    });
                }
            }
            // Glare: Poisson arrivals (Knuth), at random spots of this frame.
            let mut glare = 0;
            let mut prod = rng.unit();
            let limit = (-det.glare_per_frame).exp();
            while prod > limit {
                glare += 1;
                prod *= rng.unit();
            }
            for _ in 0..glare {
                let gx = x + (rng.unit() - 0.5) * across;
                let gy = y + (rng.unit() - 0.5) * along;
                out.detections.push(FrameDetection {
                    frame,
                    t_s: t,
                    centroid: f.to_geo((gx, gy)),
                    class: DefectClass::HotspotSingle,
                    conf: (0.35 + rng.unit() * 0.35).min(0.99),
                    temp_c: REFERENCE_TEMP_C + 3.0 + rng.unit() * 10.0,
                    truth: None,
                });
            }
            t += 1.0 / plan.detector_hz;
        }
        this_line.sorted_x = this_line.frames.iter().map(|f| f.1).collect();
        this_line.sorted_x.sort_by(f64::total_cmp);
        out.lines.push(this_line);
        t += TURN_S;
    }
    out.duration_s = t;
    out
}

impl Flight {
    /// How many of the flight's frames imaged `p`.
    pub fn frames_covering(&self, p: LatLon) -> u32 {
        let (x, y) = LocalFrame::new(self.origin).to_local(p);
        let (across, along) = self.footprint_m;
        self.lines
            .iter()
            .filter(|l| (y - l.y).abs() <= along / 2.0)
            .map(|l| {
                let lo = l.sorted_x.partition_point(|&v| v < x - across / 2.0);
                let hi = l.sorted_x.partition_point(|&v| v <= x + across / 2.0);
                (hi - lo) as u32
            })
            .sum()
    }

    /// The ground the frames taken in `[t0, t1)` imaged: one rectangle per line flown in
    /// that time, as [lat, lon] rings.
    pub fn coverage(&self, t0: f64, t1: f64) -> Vec<Vec<LatLon>> {
        let f = LocalFrame::new(self.origin);
        let (across, along) = self.footprint_m;
        self.lines
            .iter()
            .filter_map(|l| {
                let xs = l
                    .frames
                    .iter()
                    .filter(|(t, _)| *t >= t0 && *t < t1)
                    .map(|(_, x)| *x);
                let (lo, hi) = xs.fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x), b.max(x)));
                (lo <= hi).then(|| {
                    let (x0, x1) = (lo - across / 2.0, hi + across / 2.0);
                    let (y0, y1) = (l.y - along / 2.0, l.y + along / 2.0);
                    [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
                        .iter()
                        .map(|&xy| f.to_geo(xy))
                        .collect()
                })
            })
            .collect()
    }
}

/// One de-duplicated detection of a flight: a cluster of frame detections.
#[derive(Debug, Clone, PartialEq)]
pub struct MergedDetection {
    /// Mean centre of the members.
    pub centroid: LatLon,
    /// Confidence-weighted class vote.
    pub class: DefectClass,
    /// Highest member confidence.
    pub conf: f64,
    /// Highest member temperature.
    pub temp_c: f64,
    /// Member frame detections.
    pub members: usize,
    /// Distinct frames among the members.
    pub frames_seen: u32,
    /// The majority truth of the members (`None`: glare).
    pub truth: Option<u32>,
    /// Time of the first member, s.
    pub t_s: f64,
}

/// The onboard clustering of one flight's frame detections: DBSCAN, then, with
/// `split_sigma_m`, each cluster split into the defects it holds by that scatter
/// ([`pvfleet_core::split::split_flight`], what the product's onboard pipeline runs). A
/// label per detection; `None` for unusable parameters.
pub fn onboard_labels(
    dets: &[FrameDetection],
    params: DbscanParams,
    split_sigma_m: Option<f64>,
) -> Option<Vec<u32>> {
    let points: Vec<LatLon> = dets.iter().map(|d| d.centroid).collect();
    let sigmas = split_sigma_m.map(|s| vec![s; points.len()]);
    pvfleet_core::split::split_flight(&points, sigmas.as_deref(), params)
        .ok()
        .map(|c| c.labels)
}
/// The onboard de-duplication: the flight's frame detections clustered by
/// [`onboard_labels`] (DBSCAN, split by `split_sigma_m` when given), every part (noise
/// singletons included) merged into one detection.
pub fn dedup_onboard(
    dets: &[FrameDetection],
    params: DbscanParams,
    split_sigma_m: Option<f64>,
) -> Vec<MergedDetection> {
    let Some(labels) = onboard_labels(dets, params, split_sigma_m) else {
        return Vec::new();
    };
    let n = labels.iter().copied().max().map_or(0, |m| m as usize + 1);
    let mut groups: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, &l) in labels.iter().enumerate() {
        groups[l as usize].push(i);
    }
    groups
        .into_iter()
        .filter(|g| !g.is_empty())
        .map(|g| {
            let n = g.len() as f64;
            let mut votes: std::collections::BTreeMap<DefectClass, f64> = Default::default();
            let mut truths: std::collections::BTreeMap<Option<u32>, usize> = Default::default();
            for &i in &g {
                *votes.entry(dets[i].class).or_default() += dets[i].conf;
                *truths.entry(dets[i].truth).or_default() += 1;
            }
            MergedDetection {
                centroid: LatLon::new(
                    g.iter().map(|&i| dets[i].centroid.lat_deg).sum::<f64>() / n,
                    g.iter().map(|&i| dets[i].centroid.lon_deg).sum::<f64>() / n,
                ),
                class: votes
                    .iter()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map(|x| *x.0)
                    .unwrap_or(DefectClass::Other),
                conf: g.iter().map(|&i| dets[i].conf).fold(0.0, f64::max),
                temp_c: g.iter().map(|&i| dets[i].temp_c).fold(f64::MIN, f64::max),
                members: g.len(),
                frames_seen: {
                    let mut frames: Vec<u32> = g.iter().map(|&i| dets[i].frame).collect();
                    frames.sort_unstable();
                    frames.dedup();
                    frames.len() as u32
                },
                truth: truths
                    .iter()
                    .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
                    .and_then(|x| *x.0),
                t_s: g.iter().map(|&i| dets[i].t_s).fold(f64::MAX, f64::min),
            }
        })
        .collect()
}

/// Who flew a flight, as its reports name it.
#[derive(Debug, Clone, Copy)]
pub struct FlightLabel<'a> {
    /// The site.
    pub site: &'a str,
    /// The UAV.
    pub uav: &'a str,
    /// The flight.
    pub flight_id: &'a str,
    /// The inspection it belongs to, if any.
    pub inspection: Option<&'a str>,
}

/// The v1 reports of a flight: one per `per_report` merged detections, in flight order, as
/// the compact JSON that leaves the drone (square polygons of the hot area, media links),
/// each with the ground its frames imaged (`coverage_wgs84`: the frames since the previous
/// report, the last report to the end of the flight) and per detection the frames that saw
/// it and that imaged it (`frames_seen`, `frames_covering`) and the position error the UAV
/// states (`pos_sigma_m`).
pub fn reports(
    label: &FlightLabel<'_>,
    start: chrono::DateTime<chrono::Utc>,
    flight: &Flight,
    merged: &[MergedDetection],
    per_report: usize,
) -> Vec<String> {
    let FlightLabel {
        site,
        uav,
        flight_id,
        inspection,
    } = *label;
    let mut sorted: Vec<&MergedDetection> = merged.iter().collect();
    sorted.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let chunks: Vec<&[&MergedDetection]> = sorted.chunks(per_report.max(1)).collect();
    let n_chunks = chunks.len();
    let mut window_start = 0.0;
    chunks
        .into_iter()
        .enumerate()
        .map(|(k, chunk)| {
            let window_end = if k + 1 == n_chunks {
                f64::INFINITY
            } else {
                // Up to the first detection of the next report.
                sorted[(k + 1) * per_report.max(1)].t_s
            };
            let coverage: Vec<Vec<[f64; 2]>> = flight
                .coverage(window_start, window_end)
                .iter()
                .map(|ring| {
                    ring.iter()
                        .map(|p| [round7(p.lat_deg), round7(p.lon_deg)])
                        .collect()
                })
                .collect();
            window_start = window_end;
            let dets: Vec<Value> = chunk
                .iter()
                .enumerate()
                .map(|(i, m)| {
                    let f = LocalFrame::new(m.centroid);
                    let r = 0.2;
                    let ring: Vec<[f64; 2]> = [(-r, -r), (r, -r), (r, r), (-r, r)]
                        .iter()
                        .map(|&p| f.to_geo(p))
                        .map(|p| [round7(p.lat_deg), round7(p.lon_deg)])
                        .collect();
                    let at = start + chrono::Duration::milliseconds((m.t_s * 1000.0) as i64);
                    let covering = flight.frames_covering(m.centroid).max(m.frames_seen);
                    // The reference is each detection's (the contract reads it there: a
                    // report-level one was kept as an unknown field and gave no ΔT).
                    json!({"id": format!("clu_{k:03}_{i:03}"), "class": m.class.name(),
                           "ref_temp_C": REFERENCE_TEMP_C,
                           "frames_seen": m.frames_seen, "frames_covering": covering,
                           "pos_sigma_m": (flight.stated_sigma_m * 1000.0).round() / 1000.0,
                           "conf": (m.conf * 100.0).round() / 100.0,
                           "temp_C": (m.temp_c * 10.0).round() / 10.0,
                           "centroid_wgs84": [round7(m.centroid.lat_deg), round7(m.centroid.lon_deg)],
                           "polygon_wgs84": ring,
                           "captured_utc": at.to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
                           "media": {"rgb": format!("s3://pvfleet-media/{flight_id}/{k:03}_{i:03}.jpg")}})
                })
                .collect();
            let ts = start
                + chrono::Duration::milliseconds(
                    (chunk.last().map_or(0.0, |m| m.t_s) * 1000.0) as i64,
                );
            let mut r = json!({"report_id": format!("{flight_id}-{k:03}"), "site_id": site, "uav": uav,
                   "flight_id": flight_id, "ts_utc": ts.to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
                   "detections": dets, "coverage_wgs84": coverage});
            if let Some(i) = inspection {
                r["inspection_id"] = json!(i);
            }
            r["conditions"] = conditions_at(flight.origin, ts);
            r.to_string()
        })
        .collect()
}

/// The capture conditions a report states at `at` over a plant at `origin` (report v1
/// `conditions`, docs/SEVERITY.md): a clear summer day, the irradiance in the module plane
/// following the sun (1000 W/m² at solar noon, falling with the hour angle; below 600, the
/// capture floor, about 4.4 h from noon), a light breeze that varies within the minute, one
/// okta of cloud, and the modules' reference temperature.
pub fn conditions_at(origin: LatLon, at: chrono::DateTime<chrono::Utc>) -> Value {
    use chrono::Timelike;
    let utc_h = at.num_seconds_from_midnight() as f64 / 3600.0;
    let from_noon_h = (utc_h + origin.lon_deg / 15.0 - 12.0).rem_euclid(24.0);
    let from_noon_h = from_noon_h.min(24.0 - from_noon_h);
    let angle = (from_noon_h * 12.0).min(90.0).to_radians();
    let minute = at.num_seconds_from_midnight() as f64 / 60.0;
    json!({
        "irradiance_poa_w_m2": (1000.0 * angle.cos()).round(),
        "ambient_c": ((18.0 + 8.0 * (from_noon_h * 15.0).min(90.0).to_radians().cos()) * 10.0).round() / 10.0,
        "wind_m_s": ((2.75 + 0.75 * (minute / 7.0).sin()) * 10.0).round() / 10.0,
        "cloud_okta": 1,
        "module_temp_c": REFERENCE_TEMP_C,
    })
}

fn round7(x: f64) -> f64 {
    (x * 1e7).round() / 1e7
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvfleet_core::geodesy::haversine_m;

    fn small() -> Plant {
        plant(LatLon::new(49.4, 26.98), 520, 5)
    }

    #[test]
    fn the_plant_has_its_hierarchy_and_imports_as_a_layout() {
        let p = small();
        assert_eq!(p.places.len(), 520);
        assert!((p.megawatts() - 0.26).abs() < 1e-9);
        assert_eq!(p.places[0].string, 0);
        assert_eq!(
            p.places[STRING_LEN].string, 1,
            "the second tier is the next string"
        );
        let back = ModuleLayout::from_geojson(&p.geojson()).unwrap();
        assert_eq!(back.modules().len(), 520);
        assert!(back.modules()[0].id.starts_with("INV00-CB000-S0000-M00"));
    }

    #[test]
    fn the_sun_sets_the_irradiance_through_the_day() {
        let at = |h: u32, lon: f64| {
            let t = chrono::DateTime::parse_from_rfc3339(&format!("2026-06-01T{h:02}:00:00Z"))
                .unwrap()
                .to_utc();
            conditions_at(LatLon::new(49.4, lon), t)["irradiance_poa_w_m2"]
                .as_f64()
                .unwrap()
        };
        assert_eq!(at(12, 0.0), 1000.0, "solar noon at Greenwich");
        assert_eq!(at(10, 30.0), 1000.0, "two hours east is noon at 10:00 UTC");
        assert!(at(9, 0.0) < at(11, 0.0) && at(15, 0.0) < at(13, 0.0));
        assert!(
            at(7, 0.0) < 600.0,
            "early morning is below the capture floor"
        );
        assert_eq!(at(0, 0.0), 0.0, "night");
    }

    #[test]
    fn gsd_and_footprint_follow_the_camera() {
        let c = Camera::default();
        assert!((c.gsd_m(10.0) - 0.008_888_9).abs() < 1e-6);
        assert!((c.width_px as f64 * c.gsd_m(10.0) - 5.69).abs() < 0.01);
    }

    #[test]
    fn detection_gets_harder_with_altitude_speed_and_small_delta_t() {
        let m = DetectorModel::default();
        let c = Camera::default();
        let d = Defect {
            class: DefectClass::HotspotSingle,
            module: 0,
            position: LatLon::new(0.0, 0.0),
            delta_t_k: 20.0,
            size_m: 0.16,
        };
        let p = |alt: f64, v: f64, dt: f64| {
            let g = c.gsd_m(alt);
            m.p_detect(
                &Defect {
                    delta_t_k: dt,
                    ..d.clone()
                },
                g,
                v * c.time_constant_s,
            )
        };
        assert!(p(5.0, 5.0, 20.0) > p(10.0, 5.0, 20.0));
        assert!(p(10.0, 5.0, 20.0) > p(15.0, 5.0, 20.0));
        assert!(p(10.0, 2.0, 20.0) > p(10.0, 10.0, 20.0));
        assert!(p(10.0, 5.0, 20.0) > p(10.0, 5.0, 2.0));
        assert!(p(10.0, 5.0, 20.0) <= m.p_max);
    }

    #[test]
    fn a_year_on_defects_are_repaired_grow_ease_or_stay_and_new_ones_appear() {
        let p = plant(LatLon::new(49.4, 26.98), 4000, 12);
        let one = seed_defects(&p, 0.05, 0.3, &mut Rng(3));
        let params = YearParams::default();
        let two = next_year(&p, &one, &params, &mut Rng(4));
        assert_eq!(two, next_year(&p, &one, &params, &mut Rng(4)), "seeded");
        assert_eq!(two.fates.len(), one.len());
        assert_eq!(two.defects.len(), two.ids.len());
        let stayed: Vec<(u32, &Defect)> = two
            .ids
            .iter()
            .zip(&two.defects)
            .filter(|(&id, _)| (id as usize) < one.len())
            .map(|(&id, d)| (id, d))
            .collect();
        let share =
            |f: Fate| two.fates.iter().filter(|&&x| x == f).count() as f64 / one.len() as f64;
        // 200 defects: each share within about three standard errors.
        assert!((share(Fate::Repaired) - params.p_repaired).abs() < 0.08);
        assert!((share(Fate::Grown) - params.p_grown).abs() < 0.08);
        assert_eq!(
            stayed.len(),
            one.len() - two.fates.iter().filter(|&&f| f == Fate::Repaired).count(),
            "every defect but the repaired ones is there a year on"
        );
        for (id, d) in stayed {
            let before = &one[id as usize];
            assert_eq!(
                (d.module, d.class, d.position),
                (before.module, before.class, before.position)
            );
            let rise = d.delta_t_k - before.delta_t_k;
            match two.fates[id as usize] {
                Fate::Grown => assert!((6.0..=20.0).contains(&rise), "{rise}"),
                Fate::Eased => assert!(rise <= -6.0 || d.delta_t_k == 1.0, "{rise}"),
                Fate::Unchanged => assert!(rise.abs() < 5.0 || d.delta_t_k == 1.0, "{rise}"),
                Fate::Repaired => unreachable!("a repaired defect is gone"),
            }
        }
        let old: std::collections::HashSet<u32> = one.iter().map(|d| d.module).collect();
        let new: Vec<(u32, &Defect)> = two
            .ids
            .iter()
            .zip(&two.defects)
            .filter(|(&id, _)| id as usize >= one.len())
            .map(|(&id, d)| (id, d))
            .collect();
        assert!(new.len() > 20, "about 1 % of 4,000 modules: {}", new.len());
        for (k, (id, d)) in new.iter().enumerate() {
            assert_eq!(
                *id as usize,
                one.len() + k,
                "new ids count on from year one's"
            );
            assert!(
                !old.contains(&d.module),
                "a new defect is on a module free in year one"
            );
        }
    }

    #[test]
    fn a_flight_is_deterministic_sees_its_truth_and_dedups_onboard() {
        let p = small();
        let mut rng = Rng(5);
        let truth = seed_defects(&p, 0.05, 0.3, &mut rng);
        assert!(truth.len() >= 26);
        let fly_once = || {
            let mut r = Rng(9);
            fly(
                &p,
                &truth,
                &FlightPlan::default(),
                &Camera::default(),
                &DetectorModel::default(),
                &mut r,
            )
        };
        let a = fly_once();
        let b = fly_once();
        assert_eq!(a.detections, b.detections);
        assert!(a.frames > 100);
        let seen: std::collections::HashSet<u32> =
            a.detections.iter().filter_map(|d| d.truth).collect();
        assert!(
            seen.len() as f64 >= 0.8 * truth.len() as f64,
            "{} of {}",
            seen.len(),
            truth.len()
        );
        for d in &a.detections {
            if let Some(t) = d.truth {
                assert!(haversine_m(d.centroid, truth[t as usize].position) < 1.0);
            }
        }
        let merged = dedup_onboard(&a.detections, DbscanParams::default(), None);
        assert!(
            merged.len() < a.detections.len() / 2,
            "overlapping frames repeat each defect"
        );
        assert_eq!(
            merged.iter().map(|m| m.members).sum::<usize>(),
            a.detections.len()
        );
    }

    #[test]
    fn reports_are_valid_v1_of_every_detection() {
        let p = small();
        let mut rng = Rng(5);
        let truth = seed_defects(&p, 0.05, 0.3, &mut rng);
        let fl = fly(
            &p,
            &truth,
            &FlightPlan::default(),
            &Camera::default(),
            &DetectorModel::default(),
            &mut rng,
        );
        let merged = dedup_onboard(&fl.detections, DbscanParams::default(), None);
        let start = chrono::DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
            .unwrap()
            .to_utc();
        let rs = reports(
            &FlightLabel {
                site: "SIM",
                uav: "M300-01",
                flight_id: "M300-01-w1",
                inspection: None,
            },
            start,
            &fl,
            &merged,
            40,
        );
        let mut n = 0;
        let mut coverage = Vec::new();
        for r in &rs {
            let parsed = pvfleet_core::report::parse_report(r.as_bytes(), &Default::default())
                .unwrap_or_else(|e| panic!("{e:?}"));
            n += parsed.detections.len();
            // Every field is the contract's (nothing left unread), and every detection has
            // a ΔT to grade by.
            assert!(
                parsed.extra.is_empty(),
                "unknown fields: {:?}",
                parsed.extra
            );
            // Each report states its capture conditions, within what a clear day gives.
            let c = parsed.conditions.as_ref().expect("conditions");
            let irr = c.irradiance_poa_w_m2.expect("irradiance");
            assert!((0.0..=1000.0).contains(&irr), "{irr}");
            assert!(
                c.wind_m_s.is_some_and(|w| (2.0..=3.5).contains(&w)),
                "{c:?}"
            );
            for d in &parsed.detections {
                let (seen, covering) = (d.frames_seen.unwrap(), d.frames_covering.unwrap());
                assert!(seen >= 1 && seen <= covering, "{seen} of {covering}");
                assert!(parsed.delta_t_k(d).is_some(), "a detection without ΔT");
                assert!(
                    d.extra.is_empty(),
                    "unknown detection fields: {:?}",
                    d.extra
                );
            }
            coverage.extend(parsed.coverage.unwrap());
        }
        assert_eq!(n, merged.len());
        // Together the reports' coverage holds every place the flight imaged: each true
        // defect lies in some polygon, and no frame is lost between two reports.
        let inside = |p: LatLon| {
            coverage
                .iter()
                .any(|ring| pvfleet_core::geodesy::ring_contains(ring, p))
        };
        for d in &truth {
            if fl.frames_covering(d.position) > 0 {
                assert!(inside(d.position), "a covered defect outside the coverage");
            }
        }
        // A defect is imaged by several overlapping frames; glare shows in one.
        let real: Vec<&MergedDetection> = merged.iter().filter(|m| m.truth.is_some()).collect();
        let glare: Vec<&MergedDetection> = merged.iter().filter(|m| m.truth.is_none()).collect();
        let mean = |v: &[&MergedDetection]| {
            v.iter().map(|m| m.frames_seen as f64).sum::<f64>() / v.len().max(1) as f64
        };
        assert!(
            mean(&real) > 2.0 * mean(&glare),
            "{} vs {}",
            mean(&real),
            mean(&glare)
        );
    }
}
