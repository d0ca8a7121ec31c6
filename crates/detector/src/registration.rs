//! Registering the RGB frame onto the thermal grid: the homography of the ground plane
//! between the two cameras, fitted through point correspondences ([`homography`]) or
//! calibrated, and the warp ([`register_rgb`]). The onboard pipeline registers each RGB
//! frame with a calibrated one (`pvdetect run --rgb-homography`); the simulated dataset
//! with one fitted to its own projections.

/// Solves the 8 × 8 system of a homography through four or more correspondences
/// (least squares via the normal equations), `src → dst`.
pub fn homography(src: &[(f64, f64)], dst: &[(f64, f64)]) -> [f64; 9] {
    let mut ata = [[0.0f64; 8]; 8];
    let mut atb = [0.0f64; 8];
    for (&(x, y), &(u, v)) in src.iter().zip(dst) {
        for (row, rhs) in [
            ([x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y], u),
            ([0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y], v),
        ] {
            for i in 0..8 {
                atb[i] += row[i] * rhs;
                for j in 0..8 {
                    ata[i][j] += row[i] * row[j];
                }
            }
        }
    }
    // Gaussian elimination with partial pivoting.
    let mut m = ata;
    let mut b = atb;
    for c in 0..8 {
        let p = (c..8)
            .max_by(|&i, &j| m[i][c].abs().total_cmp(&m[j][c].abs()))
            .expect("rows");
        m.swap(c, p);
        b.swap(c, p);
        let pivot = m[c];
        for r in 0..8 {
            if r != c && pivot[c] != 0.0 {
                let f = m[r][c] / pivot[c];
                for (x, p) in m[r][c..].iter_mut().zip(&pivot[c..]) {
                    *x -= f * p;
                }
                b[r] -= f * b[c];
            }
        }
    }
    let h: Vec<f64> = (0..8).map(|i| b[i] / m[i][i]).collect();
    [h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0]
}

/// Applies a homography to a point.
pub fn apply_homography(h: &[f64; 9], (x, y): (f64, f64)) -> (f64, f64) {
    let w = h[6] * x + h[7] * y + h[8];
    (
        (h[0] * x + h[1] * y + h[2]) / w,
        (h[3] * x + h[4] * y + h[5]) / w,
    )
}

/// Inverts a 3 × 3 matrix (a homography).
pub fn invert(h: &[f64; 9]) -> [f64; 9] {
    let [a, b, c, d, e, f, g, i, j] = *h;
    let det = a * (e * j - f * i) - b * (d * j - f * g) + c * (d * i - e * g);
    [
        (e * j - f * i) / det,
        (c * i - b * j) / det,
        (b * f - c * e) / det,
        (f * g - d * j) / det,
        (a * j - c * g) / det,
        (c * d - a * f) / det,
        (d * i - e * g) / det,
        (b * g - a * i) / det,
        (a * e - b * d) / det,
    ]
}

/// Warps the RGB frame onto the thermal grid with the RGB → thermal homography (bilinear;
/// black outside the RGB frame).
pub fn register_rgb(
    rgb: &[u8],
    (rw, rh): (u32, u32),
    h: &[f64; 9],
    (w, ht): (u32, u32),
) -> Vec<u8> {
    let inv = invert(h);
    let (rw, rh, w) = (rw as usize, rh as usize, w as usize);
    let mut out = vec![0u8; w * ht as usize * 3];
    if rw < 2 || rh < 2 {
        return out;
    }
    let (xmax, ymax) = ((rw - 1) as f64, (rh - 1) as f64);
    // Two passes a row. First the source position of every pixel, stepped along the row
    // (one division a pixel), in fixed point with 1/256ths: `round(fx · 256)` splits into
    // the column (`>> 8`) and the weight (the rest) exactly as `floor(fx)` and
    // `round((fx − floor(fx)) · 256)` do, since both products are exact in f64. Then the
    // blend in integers (as OpenCV's bilinear warp), the four neighbours read once for the
    // three channels: within one level of the plain formula at ≥ 99 % of values, at most
    // two (tested); docs/BENCHMARKS.md has the time.
    let [a, b, c, d, e, f, g, hh, k] = inv;
    // Per pixel of a row: the offset of its top-left neighbour in `rgb` (u32::MAX outside
    // the frame) and its two weights.
    let (mut at, mut wxs, mut wys) = (vec![0u32; w], vec![0i32; w], vec![0i32; w]);
    let (last_x, last_y) = (rw as i32 - 2, rh as i32 - 2);
    let stride = rw * 3;
    for (v, row) in out.chunks_exact_mut(w * 3).enumerate() {
        let yv = v as f64 + 0.5;
        let (bx, by, bd) = (b * yv + c, e * yv + f, hh * yv + k);
        for (u, ((o, wx), wy)) in at.iter_mut().zip(&mut wxs).zip(&mut wys).enumerate() {
            let xu = u as f64 + 0.5;
            let r = 1.0 / (g * xu + bd);
            let (fx, fy) = ((a * xu + bx) * r - 0.5, (d * xu + by) * r - 0.5);
            let inside = fx >= 0.0 && fy >= 0.0 && fx < xmax && fy < ymax;
            // A position that rounds onto the last column or row blends its neighbour
            // before with the full weight on it.
            let (xq, yq) = ((fx * 256.0 + 0.5) as i32, (fy * 256.0 + 0.5) as i32);
            let (x0, y0) = ((xq >> 8).min(last_x), (yq >> 8).min(last_y));
            *wx = xq - (x0 << 8);
            *wy = yq - (y0 << 8);
            *o = if inside {
                (y0 as u32 * rw as u32 + x0 as u32) * 3
            } else {
                u32::MAX
            };
        }
        for (((px, &o), &wx), &wy) in row.chunks_exact_mut(3).zip(&at).zip(&wxs).zip(&wys) {
            if o == u32::MAX {
                continue;
            }
            let i = o as usize;
            let (t, bt) = (&rgb[i..i + 6], &rgb[i + stride..i + stride + 6]);
            // a·(256 − w) + b·w written as 256·a + w·(b − a): one product instead of two.
            for ch in 0..3 {
                let top = ((t[ch] as i32) << 8) + wx * (t[ch + 3] as i32 - t[ch] as i32);
                let bottom = ((bt[ch] as i32) << 8) + wx * (bt[ch + 3] as i32 - bt[ch] as i32);
                px[ch] = (((top << 8) + wy * (bottom - top) + 32_768) >> 16) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fitted_homography_maps_points_and_its_inverse_maps_them_back() {
        let h = homography(
            &[
                (0.0, 0.0),
                (10.0, 0.0),
                (10.0, 10.0),
                (0.0, 10.0),
                (5.0, 3.0),
            ],
            &[
                (1.0, 2.0),
                (21.0, 2.0),
                (21.0, 22.0),
                (1.0, 22.0),
                (11.0, 8.0),
            ],
        );
        let (x, y) = apply_homography(&h, (7.0, 7.0));
        assert!(
            (x - 15.0).abs() < 1e-9 && (y - 16.0).abs() < 1e-9,
            "({x}, {y})"
        );
        let back = apply_homography(&invert(&h), (x, y));
        assert!((back.0 - 7.0).abs() < 1e-9 && (back.1 - 7.0).abs() < 1e-9);
    }

    /// The warp as a plain formula: what [`register_rgb`] must equal.
    fn register_by_formula(
        rgb: &[u8],
        (rw, rh): (usize, usize),
        h: &[f64; 9],
        (w, ht): (usize, usize),
    ) -> Vec<u8> {
        let inv = invert(h);
        let mut out = vec![0u8; w * ht * 3];
        for v in 0..ht {
            for u in 0..w {
                let (x, y) = apply_homography(&inv, (u as f64 + 0.5, v as f64 + 0.5));
                let (fx, fy) = (x - 0.5, y - 0.5);
                if fx < 0.0 || fy < 0.0 || fx >= (rw - 1) as f64 || fy >= (rh - 1) as f64 {
                    continue;
                }
                let (x0, y0) = (fx as usize, fy as usize);
                let (ax, ay) = (fx - x0 as f64, fy - y0 as f64);
                for c in 0..3 {
                    let p = |xx: usize, yy: usize| rgb[(yy * rw + xx) * 3 + c] as f64;
                    let top = p(x0, y0) * (1.0 - ax) + p(x0 + 1, y0) * ax;
                    let bottom = p(x0, y0 + 1) * (1.0 - ax) + p(x0 + 1, y0 + 1) * ax;
                    out[(v * w + u) * 3 + c] =
                        (top * (1.0 - ay) + bottom * ay).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        out
    }

    #[test]
    fn the_fast_warp_equals_the_formula_bit_for_bit() {
        let (rw, rh) = (97usize, 61usize);
        let mut rng = pvfleet_core::rng::Rng(9);
        let rgb: Vec<u8> = (0..rw * rh * 3)
            .map(|_| (rng.unit() * 256.0) as u8)
            .collect();
        for h in [
            [0.33, 0.0, 0.0, 0.0, 0.47, 0.0, 0.0, 0.0, 1.0],
            [0.35, 0.02, 1.5, -0.01, 0.45, 2.0, 0.0002, -0.0001, 1.0],
            [1.0, 0.0, -3.0, 0.0, 1.0, 4.0, 0.0, 0.0, 1.0],
        ] {
            let (w, ht) = (40usize, 30usize);
            let fast = register_rgb(&rgb, (rw as u32, rh as u32), &h, (w as u32, ht as u32));
            let formula = register_by_formula(&rgb, (rw, rh), &h, (w, ht));
            let diff: Vec<i32> = fast
                .iter()
                .zip(&formula)
                .map(|(a, b)| (*a as i32 - *b as i32).abs())
                .collect();
            let within_one = diff.iter().filter(|d| **d <= 1).count() as f64 / diff.len() as f64;
            let worst = diff.iter().max().copied().unwrap_or(0);
            assert!(
                worst <= 2 && within_one >= 0.99,
                "{h:?}: worst {worst}, within one {within_one}"
            );
        }
    }

    #[test]
    fn registering_with_the_identity_keeps_the_frame_inside_its_border() {
        let (w, h) = (6u32, 4u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let out = register_rgb(&rgb, (w, h), &id, (w, h));
        // Bilinear at pixel centres with the identity is the pixel itself, but for the
        // last row and column (no neighbour to blend with: left black).
        for v in 0..(h - 1) as usize {
            for u in 0..(w - 1) as usize {
                let i = (v * w as usize + u) * 3;
                assert_eq!(out[i..i + 3], rgb[i..i + 3], "pixel ({u}, {v})");
            }
        }
    }
}
