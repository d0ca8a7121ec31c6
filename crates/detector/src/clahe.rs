//! CLAHE (contrast-limited adaptive histogram equalisation) for the RGB stream, on
//! luminance, the way OpenCV's `createCLAHE(clipLimit, tileGridSize).apply` does it on an
//! 8-bit channel: the image (padded by reflection to a multiple of the grid) is cut into
//! tiles; each tile's histogram is clipped at `clip_limit × tile pixels / 256` (at least 1),
//! the excess spread evenly with the remainder stepped over the bins; each tile's
//! cumulative histogram is its lookup table; every pixel blends the tables of the four
//! nearest tile centres bilinearly. Checked against OpenCV on committed fixtures
//! (`tests/fixtures`, made by `scripts/fixtures/make_clahe_fixture.py`).

/// CLAHE settings (OpenCV's defaults: clip 40, 8 × 8 tiles; 2.0 is common for imagery).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clahe {
    /// Contrast limit, relative to a flat histogram.
    pub clip_limit: f64,
    /// Tiles across.
    pub tiles_x: usize,
    /// Tiles down.
    pub tiles_y: usize,
}

impl Default for Clahe {
    fn default() -> Self {
        Clahe {
            clip_limit: 2.0,
            tiles_x: 8,
            tiles_y: 8,
        }
    }
}

/// Reflect-101 index into `0..n` (`-1 → 1`, `n → n − 2`), OpenCV's default border.
fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let mut i = i;
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * (n - 1) - i };
    }
    i as usize
}

/// `x.round_ties_even()` saturated to `u8`, for `x` in [0, 2²³): adding and taking away
/// 2²³ leaves no fraction bits, so the FPU's round-to-nearest-even does the rounding.
/// `f32::round_ties_even` is a library call per pixel on baseline x86-64 (no SSE4.1
/// `roundss`); this is two additions the compiler can vectorise.
#[inline]
fn round_u8(x: f32) -> u8 {
    const SHIFT: f32 = 8_388_608.0; // 2^23
    let r = (x.max(0.0) + SHIFT) - SHIFT;
    r.min(255.0) as u8
}

impl Clahe {
    /// Equalises one 8-bit channel (`width × height`, row-major).
    pub fn apply_gray(&self, img: &[u8], width: usize, height: usize) -> Vec<u8> {
        assert_eq!(img.len(), width * height, "image size");
        let (tx, ty) = (self.tiles_x.max(1), self.tiles_y.max(1));
        // The extended image is a multiple of the grid (padded on the right and bottom).
        let ext_w = if width % tx == 0 {
            width
        } else {
            width + tx - width % tx
        };
        let ext_h = if height % ty == 0 {
            height
        } else {
            height + ty - height % ty
        };
        let (tw, th) = (ext_w / tx, ext_h / ty);
        let tile_px = tw * th;
        let clip = ((self.clip_limit * tile_px as f64 / 256.0) as usize).max(1);
        let scale = 255.0f32 / tile_px as f32;
        let mut luts = vec![[0u8; 256]; tx * ty];
        for (t, lut) in luts.iter_mut().enumerate() {
            let (cx, cy) = (t % tx, t / tx);
            let mut hist = [0usize; 256];
            for y in cy * th..(cy + 1) * th {
                let row = &img[reflect101(y as isize, height) * width..][..width];
                let (x0, x1) = (cx * tw, (cx + 1) * tw);
                // Inside the image a slice; only the padding reflects.
                for &v in &row[x0.min(width)..x1.min(width)] {
                    hist[v as usize] += 1;
                }
                for x in x0.max(width)..x1 {
                    hist[row[reflect101(x as isize, width)] as usize] += 1;
                }
            }
            if self.clip_limit > 0.0 {
                let mut clipped = 0;
                for h in hist.iter_mut() {
                    if *h > clip {
                        clipped += *h - clip;
                        *h = clip;
                    }
                }
                let batch = clipped / 256;
                let mut residual = clipped - batch * 256;
                for h in hist.iter_mut() {
                    *h += batch;
                }
                if let Some(step) = 256usize.checked_div(residual) {
                    let step = step.max(1);
                    let mut i = 0;
                    while i < 256 && residual > 0 {
                        hist[i] += 1;
                        residual -= 1;
                        i += step;
                    }
                }
            }
            let mut sum = 0usize;
            for (i, h) in hist.iter().enumerate() {
                sum += h;
                lut[i] = (sum as f32 * scale).round_ties_even().clamp(0.0, 255.0) as u8;
            }
        }
        let (inv_tw, inv_th) = (1.0f32 / tw as f32, 1.0f32 / th as f32);
        // Per column, once: the two tiles it blends and the weight (OpenCV does the same);
        // then runs of columns that blend the same two tiles, so the inner loop reads four
        // fixed tables with no index arithmetic.
        let cols: Vec<(usize, usize, f32)> = (0..width)
            .map(|x| {
                let txf = x as f32 * inv_tw - 0.5;
                let tx1 = txf.floor() as isize;
                let xa = txf - tx1 as f32;
                (tx1.max(0) as usize, ((tx1 + 1) as usize).min(tx - 1), xa)
            })
            .collect();
        let xa: Vec<f32> = cols.iter().map(|c| c.2).collect();
        let xa1: Vec<f32> = cols.iter().map(|c| 1.0 - c.2).collect();
        let mut runs: Vec<(usize, usize, usize, usize)> = Vec::new(); // (x0, x1, s1, s2)
        for (x, &(s1, s2, _)) in cols.iter().enumerate() {
            match runs.last_mut() {
                Some(r) if r.2 == s1 && r.3 == s2 => r.1 = x + 1,
                _ => runs.push((x, x + 1, s1, s2)),
            }
        }
        let mut out = vec![0u8; width * height];
        for y in 0..height {
            let tyf = y as f32 * inv_th - 0.5;
            let ty1 = tyf.floor() as isize;
            let ya = tyf - ty1 as f32;
            let ya1 = 1.0 - ya;
            let (t1, t2) = (ty1.max(0) as usize, ((ty1 + 1) as usize).min(ty - 1));
            let (top, bottom) = (&luts[t1 * tx..(t1 + 1) * tx], &luts[t2 * tx..(t2 + 1) * tx]);
            let src = &img[y * width..(y + 1) * width];
            let dst = &mut out[y * width..(y + 1) * width];
            for &(x0, x1, s1, s2) in &runs {
                let (tl, tr, bl, br) = (&top[s1], &top[s2], &bottom[s1], &bottom[s2]);
                for (((d, &v), &a), &a1) in dst[x0..x1]
                    .iter_mut()
                    .zip(&src[x0..x1])
                    .zip(&xa[x0..x1])
                    .zip(&xa1[x0..x1])
                {
                    let v = v as usize;
                    let res = (tl[v] as f32 * a1 + tr[v] as f32 * a) * ya1
                        + (bl[v] as f32 * a1 + br[v] as f32 * a) * ya;
                    *d = round_u8(res);
                }
            }
        }
        out
    }

    /// Equalises an RGB image (interleaved, 8-bit) on its luminance: to full-range YCbCr
    /// (BT.601), CLAHE on Y, back; colour (Cb, Cr) is kept.
    pub fn apply_rgb(&self, rgb: &[u8], width: usize, height: usize) -> Vec<u8> {
        assert_eq!(rgb.len(), width * height * 3, "image size");
        // Luma in 16.16 fixed point (BT.601 weights), rounded.
        let y: Vec<u8> = rgb
            .chunks_exact(3)
            .map(|p| {
                ((19595 * p[0] as u32 + 38470 * p[1] as u32 + 7471 * p[2] as u32 + 32768) >> 16)
                    as u8
            })
            .collect();
        let ye = self.apply_gray(&y, width, height);
        // Keeping Cb and Cr is adding the luma change to every channel.
        let mut out = vec![0u8; rgb.len()];
        for (((o, p), &old), &new) in out
            .chunks_exact_mut(3)
            .zip(rgb.chunks_exact(3))
            .zip(&y)
            .zip(&ye)
        {
            let d = new as i16 - old as i16;
            o[0] = (p[0] as i16 + d).clamp(0, 255) as u8;
            o[1] = (p[1] as i16 + d).clamp(0, 255) as u8;
            o[2] = (p[2] as i16 + d).clamp(0, 255) as u8;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn read_pgm(name: &str) -> (usize, usize, Vec<u8>) {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // "P5\n{w} {h}\n255\n" then the pixels.
        let mut fields = Vec::new();
        let mut at = 0;
        while fields.len() < 4 {
            while bytes[at].is_ascii_whitespace() {
                at += 1;
            }
            let start = at;
            while !bytes[at].is_ascii_whitespace() {
                at += 1;
            }
            fields.push(String::from_utf8(bytes[start..at].to_vec()).unwrap());
        }
        assert_eq!(fields[0], "P5");
        let (w, h): (usize, usize) = (fields[1].parse().unwrap(), fields[2].parse().unwrap());
        (w, h, bytes[at + 1..].to_vec())
    }

    /// Tolerance: none. The implementation is bit-exact with OpenCV 5.1.0 on every fixture
    /// (the padded case included); the fixture script records the OpenCV version. If a
    /// regenerated fixture from another OpenCV differs, allow one grey level here and say why.
    #[test]
    fn the_fast_rounding_is_round_ties_even() {
        // Every value the blend can produce lies in [0, 255]; check a dense sweep, the
        // halves and their neighbours.
        let mut x = 0.0f32;
        while x <= 256.0 {
            let want = x.round_ties_even().clamp(0.0, 255.0) as u8;
            assert_eq!(round_u8(x), want, "{x}");
            for y in [
                x + 0.5,
                f32::from_bits((x + 0.5).to_bits() + 1),
                f32::from_bits((x + 0.5).to_bits() - 1),
            ] {
                assert_eq!(
                    round_u8(y),
                    y.round_ties_even().clamp(0.0, 255.0) as u8,
                    "{y}"
                );
            }
            x += 1.0 / 64.0;
        }
        assert_eq!(round_u8(-3.0), 0);
        assert_eq!(round_u8(300.0), 255);
    }

    #[test]
    fn matches_opencv_on_the_fixtures() {
        let cases = std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clahe_cases.txt"),
        )
        .unwrap();
        let mut n = 0;
        for line in cases
            .lines()
            .filter(|l| !l.starts_with('#') && !l.is_empty())
        {
            let f: Vec<&str> = line.split_whitespace().collect();
            let c = Clahe {
                clip_limit: f[1].parse().unwrap(),
                tiles_x: f[2].parse().unwrap(),
                tiles_y: f[3].parse().unwrap(),
            };
            let (w, h, input) = read_pgm(&format!("clahe_{}_in.pgm", f[0]));
            let (_, _, expected) = read_pgm(&format!("clahe_{}_out.pgm", f[0]));
            let got = c.apply_gray(&input, w, h);
            let diffs: Vec<i32> = got
                .iter()
                .zip(&expected)
                .map(|(a, b)| (*a as i32 - *b as i32).abs())
                .collect();
            let worst = diffs.iter().max().copied().unwrap_or(0);
            let exact = diffs.iter().filter(|d| **d == 0).count() as f64 / diffs.len() as f64;
            assert!(worst == 0, "case {}: worst {worst}, exact {exact:.4}", f[0]);
            n += 1;
        }
        assert_eq!(n, 3);
    }

    /// A binary PPM (P6, as the fixture script writes it): width, height, RGB bytes.
    fn read_ppm(name: &str) -> (usize, usize, Vec<u8>) {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let head: Vec<&[u8]> = bytes.splitn(4, |b| *b == b'\n').collect();
        assert_eq!(head[0], b"P6");
        let dims: Vec<usize> = std::str::from_utf8(head[1])
            .unwrap()
            .split(' ')
            .map(|x| x.parse().unwrap())
            .collect();
        (dims[0], dims[1], head[3].to_vec())
    }

    #[test]
    fn the_rgb_path_matches_opencvs_ycrcb_round_trip_within_a_stated_bound() {
        // OpenCV (the fixture script): RGB → YCrCb (8-bit Cr and Cb), CLAHE on Y, back. Ours
        // keeps Cr and Cb exactly (adds the luma change to each channel), so the two differ
        // by OpenCV's rounding of Cr and Cb and its conversions back: the bound is stated
        // here and measured below.
        let (w, h, input) = read_ppm("clahe_rgb_in.ppm");
        let (_, _, expected) = read_ppm("clahe_rgb_out.ppm");
        let got = Clahe {
            clip_limit: 2.0,
            tiles_x: 8,
            tiles_y: 8,
        }
        .apply_rgb(&input, w, h);
        let diffs: Vec<i32> = got
            .iter()
            .zip(&expected)
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .collect();
        let worst = diffs.iter().max().copied().unwrap();
        let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
        let within_one = diffs.iter().filter(|d| **d <= 1).count() as f64 / diffs.len() as f64;
        eprintln!(
            "RGB CLAHE against OpenCV: worst {worst}, mean {mean:.3}, within 1: {within_one:.4}"
        );
        assert!(
            worst <= 3 && mean <= 0.6 && within_one >= 0.95,
            "worst {worst}, mean {mean}, within one {within_one}"
        );
    }

    #[test]
    fn low_contrast_spreads_over_more_of_the_range() {
        // A dim ramp of 20 grey levels comes out with a wider spread (CLAHE is local, so
        // order is kept within a tile, not across the image).
        let (w, h) = (64, 64);
        let img: Vec<u8> = (0..w * h).map(|i| 100 + ((i % w) * 20 / w) as u8).collect();
        let c = Clahe {
            clip_limit: 40.0,
            tiles_x: 2,
            tiles_y: 2,
        };
        let out = c.apply_gray(&img, w, h);
        let spread = |v: &[u8]| {
            let m = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (*x as f64 - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        assert!(
            spread(&out) > 2.0 * spread(&img),
            "{} vs {}",
            spread(&out),
            spread(&img)
        );
        // Within the first tile's half (16 px, before any blending with the next tile),
        // brighter in stays brighter out.
        assert!(
            out[..16].windows(2).all(|p| p[1] >= p[0]),
            "{:?}",
            &out[..16]
        );
    }

    #[test]
    fn grey_rgb_equals_the_grey_channel_and_colour_survives() {
        let (w, h, grey) = read_pgm("clahe_a_in.pgm");
        let rgb: Vec<u8> = grey.iter().flat_map(|g| [*g, *g, *g]).collect();
        let c = Clahe::default();
        let out = c.apply_rgb(&rgb, w, h);
        let eq = c.apply_gray(&grey, w, h);
        for (px, g) in out.chunks(3).zip(&eq) {
            assert!(px.iter().all(|v| (*v as i32 - *g as i32).abs() <= 1));
        }
        // A reddish image stays reddish.
        let red: Vec<u8> = grey
            .iter()
            .flat_map(|g| [g.saturating_add(60), *g / 2, *g / 2])
            .collect();
        let out = c.apply_rgb(&red, w, h);
        let (r, g): (u64, u64) = out
            .chunks(3)
            .fold((0, 0), |a, p| (a.0 + p[0] as u64, a.1 + p[1] as u64));
        assert!(r > g * 3 / 2);
    }

    #[test]
    fn borders_reflect_like_opencv() {
        assert_eq!(
            (
                reflect101(-1, 5),
                reflect101(-2, 5),
                reflect101(5, 5),
                reflect101(6, 5)
            ),
            (1, 2, 3, 2)
        );
        assert_eq!(reflect101(3, 1), 0);
    }
}
