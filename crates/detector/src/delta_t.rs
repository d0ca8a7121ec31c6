//! The radiometric ΔT detector: palette-independent by construction (it reads °C, never a
//! rendering). Per module: the reference temperature is the median of the module's pixels;
//! pixels at least `min_delta_t_k` above it form 4-connected components; each component is
//! classified by shape against the module's own axes. A module that is warm as a whole
//! cannot show against its own median: with three or more modules in the frame, a module
//! whose median is `min_delta_t_k` above the row's (the median of the modules' medians) is
//! reported whole, as `module_offline`.
//!
//! | rule (first match) | class |
//! |---|---|
//! | the module's median ≥ ΔT above the row's | `module_offline` |
//! | covers ≥ 70 % of the module | `module_offline` |
//! | spans ≥ 70 % of the long side and 20–45 % of the short side | `substring_open` |
//! | ≤ 1.5 cells, ΔT ≥ 10 K, centred across and within 15 % of a short edge | `junction_box_heat` |
//! | ≤ 2.5 cells | `hotspot_single` |
//! | otherwise | `hotspot_multi` |
//!
//! It is the baseline the fusion model is compared with, and the fallback when no model is
//! loaded. Confidence grows with the ΔT margin over the threshold and with size in pixels.

use pvfleet_core::taxonomy::DefectClass;

/// A module as it appears in the frame: its outline in pixel coordinates (from the layout
/// projected through the camera model, or from a segmentation).
#[derive(Debug, Clone, PartialEq)]
pub struct ModuleInFrame {
    /// The layout's module id.
    pub id: String,
    /// Outline, pixel (u, v) corners in order.
    pub outline: Vec<(f64, f64)>,
    /// Cells of the module (60 or 72 for most).
    pub cells: u32,
}

/// The detector's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeltaTSettings {
    /// Pixels this much above the module's median are hot, K.
    pub min_delta_t_k: f32,
    /// Components smaller than this are noise, px.
    pub min_area_px: usize,
}

impl Default for DeltaTSettings {
    fn default() -> Self {
        DeltaTSettings {
            min_delta_t_k: 3.0,
            min_area_px: 4,
        }
    }
}

/// One detection of the ΔT detector, in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct HotSpot {
    /// The module it is on.
    pub module_id: String,
    /// Its class by the shape rules.
    pub class: DefectClass,
    /// Centroid, px.
    pub centroid: (f64, f64),
    /// Bounding box, px: (u0, v0, u1, v1), inclusive.
    pub bbox: (usize, usize, usize, usize),
    /// Pixels.
    pub area_px: usize,
    /// Peak temperature, °C.
    pub peak_c: f32,
    /// Module reference (median) temperature, °C.
    pub reference_c: f32,
    /// Peak over reference, K.
    pub delta_t_k: f32,
    /// Confidence, [0, 1].
    pub conf: f64,
}

/// Whether `(x, y)` is inside the polygon `poly` (even–odd rule).
pub(crate) fn inside(poly: &[(f64, f64)], x: f64, y: f64) -> bool {
    let mut inside = false;
    let n = poly.len();
    for i in 0..n {
        let (xi, yi) = poly[i];
        let (xj, yj) = poly[(i + n - 1) % n];
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
    }
    inside
}

/// The x thresholds where a horizontal line at `y` crosses the polygon's edges, sorted:
/// the terms [`inside`] compares `x` with, so `x` is inside exactly when an odd number of
/// them exceed it. One row's worth of [`inside`] calls in one pass over the edges.
fn crossings(poly: &[(f64, f64)], y: f64, out: &mut Vec<f64>) {
    out.clear();
    let n = poly.len();
    for i in 0..n {
        let (xi, yi) = poly[i];
        let (xj, yj) = poly[(i + n - 1) % n];
        if (yi > y) != (yj > y) {
            out.push((xj - xi) * (y - yi) / (yj - yi) + xi);
        }
    }
    out.sort_by(f64::total_cmp);
}

/// A module's pixels: their median, centroid, bounding box and count.
struct ModulePixels {
    reference: f32,
    centroid: (f64, f64),
    /// Bounding box (u0, v0, u1, v1), inclusive.
    bbox: (usize, usize, usize, usize),
    count: usize,
    /// Inside the outline, per pixel of the bounding box.
    mask: Vec<bool>,
}

fn module_pixels(
    temps: &[f32],
    width: usize,
    height: usize,
    m: &ModuleInFrame,
) -> Option<ModulePixels> {
    if m.outline.len() < 3 {
        return None;
    }
    let (mut u0, mut v0, mut u1, mut v1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for &(u, v) in &m.outline {
        u0 = u0.min(u);
        v0 = v0.min(v);
        u1 = u1.max(u);
        v1 = v1.max(v);
    }
    let (bu0, bv0) = (u0.floor().max(0.0) as usize, v0.floor().max(0.0) as usize);
    let (bu1, bv1) = (
        (u1.ceil() as usize).min(width.saturating_sub(1)),
        (v1.ceil() as usize).min(height.saturating_sub(1)),
    );
    if bu0 > bu1 || bv0 > bv1 {
        return None;
    }
    let bw = bu1 - bu0 + 1;
    let mut mask = vec![false; bw * (bv1 - bv0 + 1)];
    let mut values = Vec::new();
    let (mut cu, mut cv) = (0.0, 0.0);
    let mut xs = Vec::with_capacity(m.outline.len());
    for v in bv0..=bv1 {
        // Scanline form of `inside` (the same comparisons): walk the row's crossings.
        crossings(&m.outline, v as f64 + 0.5, &mut xs);
        let mut passed = 0; // crossings at or left of the pixel centre
        for u in bu0..=bu1 {
            let x = u as f64 + 0.5;
            while passed < xs.len() && xs[passed] <= x {
                passed += 1;
            }
            let t = temps[v * width + u];
            if (xs.len() - passed) % 2 == 1 && t.is_finite() {
                mask[(v - bv0) * bw + (u - bu0)] = true;
                values.push(t);
                cu += x;
                cv += v as f64 + 0.5;
            }
        }
    }
    if values.len() < 8 {
        return None;
    }
    let n = values.len();
    let mid = n / 2;
    let reference = *values.select_nth_unstable_by(mid, f32::total_cmp).1;
    Some(ModulePixels {
        reference,
        centroid: (cu / n as f64, cv / n as f64),
        bbox: (bu0, bv0, bu1, bv1),
        count: n,
        mask,
    })
}

/// Runs the detector on a temperature frame (`width × height`, row-major, °C).
pub fn detect(
    temps: &[f32],
    width: usize,
    height: usize,
    modules: &[ModuleInFrame],
    s: &DeltaTSettings,
) -> Vec<HotSpot> {
    let mut out = Vec::new();
    // Each module's pixels once: for the row reference and for its own components.
    let measured: Vec<Option<ModulePixels>> = modules
        .iter()
        .map(|m| module_pixels(temps, width, height, m))
        .collect();
    let medians: Vec<Option<f32>> = measured
        .iter()
        .map(|p| p.as_ref().map(|p| p.reference))
        .collect();
    let mut known: Vec<f32> = medians.iter().flatten().copied().collect();
    let row_reference = (known.len() >= 3).then(|| {
        let mid = known.len() / 2;
        *known.select_nth_unstable_by(mid, f32::total_cmp).1
    });
    for (k, (m, median)) in modules.iter().zip(&medians).enumerate() {
        let (Some(median), Some(row)) = (median, row_reference) else {
            continue;
        };
        if median - row >= s.min_delta_t_k {
            let p = measured[k].as_ref().expect("measured above");
            out.push(HotSpot {
                module_id: m.id.clone(),
                class: DefectClass::ModuleOffline,
                centroid: p.centroid,
                bbox: p.bbox,
                area_px: p.count,
                peak_c: *median,
                reference_c: row,
                delta_t_k: median - row,
                conf: (0.5 + ((median - row - s.min_delta_t_k) as f64 / 10.0) * 0.45).min(0.95),
            });
        }
    }
    for (m, px) in modules.iter().zip(measured) {
        let Some(px) = px else {
            continue;
        };
        let (bu0, bv0, bu1, bv1) = px.bbox;
        let (bw, bh) = (bu1 - bu0 + 1, bv1 - bv0 + 1);
        let (mask, reference, module_px) = (px.mask, px.reference, px.count);
        // The module's axes from its longest outline edge.
        let (mut ax, mut ay, mut best) = (1.0, 0.0, 0.0);
        for i in 0..m.outline.len() {
            let (p, q) = (m.outline[i], m.outline[(i + 1) % m.outline.len()]);
            let (dx, dy) = (q.0 - p.0, q.1 - p.1);
            let len = dx.hypot(dy);
            if len > best {
                (ax, ay, best) = (dx / len, dy / len, len);
            }
        }
        let project = |u: f64, v: f64| (u * ax + v * ay, -u * ay + v * ax);
        let (mut l0, mut l1, mut s0, mut s1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(u, v) in &m.outline {
            let (l, t) = project(u, v);
            l0 = l0.min(l);
            l1 = l1.max(l);
            s0 = s0.min(t);
            s1 = s1.max(t);
        }
        let (long, short) = ((l1 - l0).max(1e-9), (s1 - s0).max(1e-9));
        // Hot pixels, then 4-connected components by flood fill.
        let hot: Vec<bool> = (0..bw * bh)
            .map(|k| {
                let (u, v) = (bu0 + k % bw, bv0 + k / bw);
                mask[k] && temps[v * width + u] - reference >= s.min_delta_t_k
            })
            .collect();
        let mut seen = vec![false; bw * bh];
        for start in 0..bw * bh {
            if !hot[start] || seen[start] {
                continue;
            }
            let mut stack = vec![start];
            seen[start] = true;
            let mut pixels = Vec::new();
            while let Some(k) = stack.pop() {
                pixels.push(k);
                let (x, y) = (k % bw, k / bw);
                let mut push = |nx: usize, ny: usize| {
                    let j = ny * bw + nx;
                    if hot[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                };
                if x > 0 {
                    push(x - 1, y);
                }
                if x + 1 < bw {
                    push(x + 1, y);
                }
                if y > 0 {
                    push(x, y - 1);
                }
                if y + 1 < bh {
                    push(x, y + 1);
                }
            }
            if pixels.len() < s.min_area_px {
                continue;
            }
            let (mut cu, mut cv, mut peak) = (0.0, 0.0, f32::MIN);
            let (mut pu0, mut pv0, mut pu1, mut pv1) = (usize::MAX, usize::MAX, 0, 0);
            let (mut cl0, mut cl1, mut cs0, mut cs1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for &k in &pixels {
                let (u, v) = (bu0 + k % bw, bv0 + k / bw);
                let (fu, fv) = (u as f64 + 0.5, v as f64 + 0.5);
                cu += fu;
                cv += fv;
                peak = peak.max(temps[v * width + u]);
                pu0 = pu0.min(u);
                pv0 = pv0.min(v);
                pu1 = pu1.max(u);
                pv1 = pv1.max(v);
                let (l, t) = project(fu, fv);
                cl0 = cl0.min(l - 0.5);
                cl1 = cl1.max(l + 0.5);
                cs0 = cs0.min(t - 0.5);
                cs1 = cs1.max(t + 0.5);
            }
            let n = pixels.len() as f64;
            let (cu, cv) = (cu / n, cv / n);
            let share = n / module_px as f64;
            let cells = share * m.cells.max(1) as f64;
            let (span_long, span_short) = ((cl1 - cl0) / long, (cs1 - cs0) / short);
            let (cl, cs) = project(cu, cv);
            let along = (cl - l0) / long; // 0 … 1 along the module
            let across = (cs - s0) / short;
            let dt = peak - reference;
            let class = if share >= 0.7 {
                DefectClass::ModuleOffline
            } else if span_long >= 0.7 && (0.2..=0.45).contains(&span_short) {
                DefectClass::SubstringOpen
            } else if cells <= 1.5
                && dt >= 10.0
                && (along <= 0.15 || along >= 0.85)
                && (0.3..=0.7).contains(&across)
            {
                DefectClass::JunctionBoxHeat
            } else if cells <= 2.5 {
                DefectClass::HotspotSingle
            } else {
                DefectClass::HotspotMulti
            };
            let margin = ((dt - s.min_delta_t_k) as f64 / 10.0).clamp(0.0, 1.0);
            let size = (n / 16.0).min(1.0);
            out.push(HotSpot {
                module_id: m.id.clone(),
                class,
                centroid: (cu, cv),
                bbox: (pu0, pv0, pu1, pv1),
                area_px: pixels.len(),
                peak_c: peak,
                reference_c: reference,
                delta_t_k: dt,
                conf: (0.35 + 0.45 * margin + 0.15 * size).min(0.99),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scanline_crossings_agree_with_the_point_test() {
        // Convex, concave and tilted outlines, pixel centres over and around them.
        let shapes: [&[(f64, f64)]; 3] = [
            &[(10.2, 5.1), (60.7, 7.9), (58.3, 40.2), (8.9, 37.5)],
            &[
                (0.0, 0.0),
                (30.0, 0.0),
                (30.0, 30.0),
                (15.0, 10.0),
                (0.0, 30.0),
            ],
            &[(5.5, 20.0), (20.0, 5.5), (34.5, 20.0), (20.0, 34.5)],
        ];
        let mut xs = Vec::new();
        for poly in shapes {
            for v in 0..45 {
                let y = v as f64 + 0.5;
                crossings(poly, y, &mut xs);
                for u in 0..70 {
                    let x = u as f64 + 0.5;
                    let odd = xs.iter().filter(|t| **t > x).count() % 2 == 1;
                    assert_eq!(odd, inside(poly, x, y), "({x}, {y}) of {poly:?}");
                }
            }
        }
    }

    const W: usize = 200;
    const H: usize = 100;

    /// One 120 × 60 px module (10 × 6 cells of 12 × 10 px... 72 px² cells: 60 cells)
    /// at (40, 20) in a 200 × 100 frame, at 40 °C on 30 °C background.
    fn frame() -> (Vec<f32>, ModuleInFrame) {
        let mut t = vec![30.0f32; W * H];
        for v in 20..80 {
            for u in 40..160 {
                // A little texture, so the median is a median.
                t[v * W + u] = 40.0 + ((u * 7 + v * 3) % 5) as f32 * 0.1;
            }
        }
        let m = ModuleInFrame {
            id: "M-1".into(),
            outline: vec![(40.0, 20.0), (160.0, 20.0), (160.0, 80.0), (40.0, 80.0)],
            cells: 60,
        };
        (t, m)
    }

    fn heat(t: &mut [f32], u0: usize, v0: usize, w: usize, h: usize, k: f32) {
        for v in v0..v0 + h {
            for u in u0..u0 + w {
                t[v * W + u] += k;
            }
        }
    }

    fn one(t: &[f32], m: &ModuleInFrame) -> HotSpot {
        let found = detect(t, W, H, std::slice::from_ref(m), &DeltaTSettings::default());
        assert_eq!(found.len(), 1, "{found:?}");
        found.into_iter().next().unwrap()
    }

    #[test]
    fn a_healthy_module_has_nothing() {
        let (t, m) = frame();
        assert!(detect(&t, W, H, &[m], &DeltaTSettings::default()).is_empty());
    }

    #[test]
    fn one_hot_cell_is_a_single_hotspot_with_its_delta_t() {
        let (mut t, m) = frame();
        heat(&mut t, 90, 40, 11, 11, 20.0);
        let h = one(&t, &m);
        assert_eq!(h.class, DefectClass::HotspotSingle);
        assert!((h.delta_t_k - 20.0).abs() < 0.6, "{}", h.delta_t_k);
        assert!((h.reference_c - 40.2).abs() < 0.3);
        assert!((h.centroid.0 - 95.5).abs() < 0.01 && (h.centroid.1 - 45.5).abs() < 0.01);
        assert!(h.conf > 0.7);
    }

    #[test]
    fn shapes_decide_the_class() {
        let (base, m) = frame();
        let cases = [
            ((70, 30, 36, 24, 12.0), DefectClass::HotspotMulti),
            ((42, 40, 116, 18, 6.0), DefectClass::SubstringOpen),
            ((150, 45, 8, 10, 25.0), DefectClass::JunctionBoxHeat),
        ];
        for ((u, v, w, h, k), class) in cases {
            let mut t = base.clone();
            heat(&mut t, u, v, w, h, k);
            let found = one(&t, &m);
            assert_eq!(found.class, class, "{found:?}");
        }
    }

    #[test]
    fn a_module_warm_as_a_whole_shows_against_its_row() {
        // Three modules 50 × 30 px side by side; the middle one 5 K warmer throughout.
        let mut t = vec![30.0f32; W * H];
        let mut modules = Vec::new();
        for k in 0..3 {
            let u0 = 20 + k * 55;
            for v in 30..60 {
                for u in u0..u0 + 50 {
                    t[v * W + u] = if k == 1 { 45.0 } else { 40.0 } + ((u + v) % 3) as f32 * 0.1;
                }
            }
            let (a, b) = (u0 as f64, (u0 + 50) as f64);
            modules.push(ModuleInFrame {
                id: format!("M-{k}"),
                outline: vec![(a, 30.0), (b, 30.0), (b, 60.0), (a, 60.0)],
                cells: 60,
            });
        }
        let found = detect(&t, W, H, &modules, &DeltaTSettings::default());
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!(
            (found[0].module_id.as_str(), found[0].class),
            ("M-1", DefectClass::ModuleOffline)
        );
        assert!((found[0].delta_t_k - 5.0).abs() < 0.2);
        // With one module only there is no row to compare with: nothing is claimed.
        assert!(detect(&t, W, H, &modules[1..2], &DeltaTSettings::default()).is_empty());
    }

    #[test]
    fn a_rotated_module_is_read_along_its_own_axes() {
        // The substring strip again, on a module drawn at 90° (long side vertical).
        let mut t = vec![30.0f32; W * H];
        for v in 0..100 {
            for u in 70..110 {
                t[v * W + u] = 40.0;
            }
        }
        for v in 2..98 {
            for u in 76..89 {
                t[v * W + u] += 6.0;
            }
        }
        let m = ModuleInFrame {
            id: "M-2".into(),
            outline: vec![(70.0, 0.0), (110.0, 0.0), (110.0, 100.0), (70.0, 100.0)],
            cells: 60,
        };
        assert_eq!(one(&t, &m).class, DefectClass::SubstringOpen);
    }

    #[test]
    fn specks_below_the_area_floor_are_noise() {
        let (mut t, m) = frame();
        heat(&mut t, 100, 50, 1, 2, 30.0);
        assert!(detect(&t, W, H, &[m], &DeltaTSettings::default()).is_empty());
    }
}
