//! Palette-rendered frames (no radiometry, as archives of fleet imagery often hold them):
//! a JPEG's colours read back through its palette ([`crate::palette::Inverse`], the palette
//! named or recognised) to a map over the span it was rendered with. The span is what the
//! operator states (`--span-c`): a palette frame carries no absolute temperature, so what is
//! found is **relative**: ΔT over the surroundings in the stated span's kelvins, no °C.
//!
//! Without a layout in the frame, hot spots are found against a local background: the
//! upper quartile of each block (3/32 of the frame's short side, 48 px on 640 × 512:
//! the modules' level, the gaps between rows being cooler), interpolated between block
//! centres; pixels at least
//! `min_delta_k` above it form 8-connected components; a component of `min_pixels` to
//! `max_pixels` is a hot spot with its box, peak ΔT and size. This is a screening of archives, not the
//! onboard detector (which grades per module from the layout): it says where to look.

use crate::palette::{recognise, Inverse, Palette, UnknownPalette};

/// Why a palette frame could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RelativeError {
    /// Not a JPEG the decoder reads.
    #[error("not a readable JPEG: {0}")]
    Jpeg(String),
    /// Its colours are no known palette.
    #[error(transparent)]
    Palette(#[from] UnknownPalette),
    /// A span that is no span.
    #[error("the span must be two temperatures, cold then hot, °C (got {0} to {1})")]
    Span(f32, f32),
}

/// An 8-bit RGB frame decoded from a JPEG: (width, height, interleaved RGB).
pub fn decode_jpeg(bytes: &[u8]) -> Result<(u32, u32, Vec<u8>), RelativeError> {
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut d = zune_jpeg::JpegDecoder::new_with_options(
        zune_core::bytestream::ZCursor::new(bytes),
        options,
    );
    let rgb = d
        .decode()
        .map_err(|e| RelativeError::Jpeg(format!("{e:?}")))?;
    let info = d
        .info()
        .ok_or_else(|| RelativeError::Jpeg("no image header".into()))?;
    let (w, h) = (info.width as u32, info.height as u32);
    if rgb.len() != (w * h * 3) as usize {
        return Err(RelativeError::Jpeg(format!(
            "{} bytes for a {w} × {h} RGB frame",
            rgb.len()
        )));
    }
    Ok((w, h, rgb))
}

/// A palette frame read back to relative temperatures.
#[derive(Debug, Clone, PartialEq)]
pub struct RelativeFrame {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// The palette it was read with.
    pub palette: Palette,
    /// Whether the palette was recognised from the colours (rather than named).
    pub recognised: bool,
    /// Mean colour distance to the palette, RGB units.
    pub mean_error: f64,
    /// The stated span, °C (cold, hot).
    pub span_c: (f32, f32),
    /// Temperatures on the stated span, row-major: relative (their differences hold, their
    /// level only as well as the span).
    pub temps: Vec<f32>,
}

/// Reads a rendered frame (interleaved RGB) back through `palette` (or the one its colours
/// show) over `span_c`.
pub fn read_relative(
    width: u32,
    height: u32,
    rgb: &[u8],
    palette: Option<Palette>,
    span_c: (f32, f32),
) -> Result<RelativeFrame, RelativeError> {
    if !(span_c.0.is_finite() && span_c.1.is_finite() && span_c.1 > span_c.0) {
        return Err(RelativeError::Span(span_c.0, span_c.1));
    }
    let (palette, recognised) = match palette {
        Some(p) => (p, false),
        None => (recognise(rgb)?.palette, true),
    };
    let (map, mean_error) = Inverse::new(palette).frame(rgb);
    Ok(RelativeFrame {
        width,
        height,
        palette,
        recognised,
        mean_error,
        span_c,
        temps: crate::palette::to_celsius(&map, span_c),
    })
}

/// What the screening looks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScreenSettings {
    /// ΔT over the local background that makes a pixel hot, K (of the stated span).
    pub min_delta_k: f32,
    /// The smallest hot spot, pixels.
    pub min_pixels: usize,
    /// The largest, pixels (larger warm areas are whole rows or ground, not hot spots).
    pub max_pixels: usize,
}

impl Default for ScreenSettings {
    fn default() -> Self {
        ScreenSettings {
            min_delta_k: 5.0,
            min_pixels: 6,
            max_pixels: 2_000,
        }
    }
}

/// A hot spot found against the local background.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeHotSpot {
    /// Its box, pixels: (left, top, right, bottom), inclusive.
    pub bbox: (u32, u32, u32, u32),
    /// Its pixels.
    pub pixels: usize,
    /// Its highest ΔT over the background, K of the stated span.
    pub peak_delta_k: f32,
    /// Where that peak is, (column, row).
    pub peak: (u32, u32),
}

/// The background's block side for a frame: 3/32 of its short side, 12 to 64 px (48 px on
/// a 640 × 512 frame, 12 on 160 × 128).
fn block_of(w: usize, h: usize) -> usize {
    (w.min(h) * 3 / 32).clamp(12, 64)
}

/// The local background: each block's upper quartile, bilinear between block centres.
fn background(t: &[f32], w: usize, h: usize) -> Vec<f32> {
    let block = block_of(w, h);
    let (bw, bh) = (w.div_ceil(block), h.div_ceil(block));
    let mut med = vec![0f32; bw * bh];
    let mut buf = Vec::with_capacity(block * block);
    for by in 0..bh {
        for bx in 0..bw {
            buf.clear();
            for y in by * block..((by + 1) * block).min(h) {
                buf.extend_from_slice(&t[y * w + bx * block..y * w + ((bx + 1) * block).min(w)]);
            }
            // The upper quartile: a block is mostly modules and the gaps between rows are
            // cooler; the modules' level is the reference a hot spot stands out from.
            let k = ((buf.len() * 3) / 4).min(buf.len() - 1);
            med[by * bw + bx] = *buf.select_nth_unstable_by(k, f32::total_cmp).1;
        }
    }
    let at = |bx: isize, by: isize| {
        med[(by.clamp(0, bh as isize - 1) as usize) * bw + bx.clamp(0, bw as isize - 1) as usize]
    };
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let fy = (y as f32 + 0.5) / block as f32 - 0.5;
        let (y0, ty) = (fy.floor() as isize, fy - fy.floor());
        for x in 0..w {
            let fx = (x as f32 + 0.5) / block as f32 - 0.5;
            let (x0, tx) = (fx.floor() as isize, fx - fx.floor());
            let top = at(x0, y0) * (1.0 - tx) + at(x0 + 1, y0) * tx;
            let bottom = at(x0, y0 + 1) * (1.0 - tx) + at(x0 + 1, y0 + 1) * tx;
            out[y * w + x] = top * (1.0 - ty) + bottom * ty;
        }
    }
    out
}

/// The hot spots of a relative frame, hottest first.
pub fn screen(f: &RelativeFrame, s: &ScreenSettings) -> Vec<RelativeHotSpot> {
    let (w, h) = (f.width as usize, f.height as usize);
    let bg = background(&f.temps, w, h);
    let delta: Vec<f32> = f.temps.iter().zip(&bg).map(|(t, b)| t - b).collect();
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if seen[start] || delta[start] < s.min_delta_k {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut spot = RelativeHotSpot {
            bbox: (u32::MAX, u32::MAX, 0, 0),
            pixels: 0,
            peak_delta_k: f32::MIN,
            peak: (0, 0),
        };
        while let Some(i) = stack.pop() {
            let (x, y) = ((i % w) as u32, (i / w) as u32);
            spot.pixels += 1;
            spot.bbox = (
                spot.bbox.0.min(x),
                spot.bbox.1.min(y),
                spot.bbox.2.max(x),
                spot.bbox.3.max(y),
            );
            if delta[i] > spot.peak_delta_k {
                (spot.peak_delta_k, spot.peak) = (delta[i], (x, y));
            }
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if !seen[j] && delta[j] >= s.min_delta_k {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if spot.pixels >= s.min_pixels && spot.pixels <= s.max_pixels {
            out.push(spot);
        }
    }
    out.sort_by(|a, b| b.peak_delta_k.total_cmp(&a.peak_delta_k));
    out
}

/// The frame with each hot spot's box drawn (2 px, cyan, which no thermal palette uses),
/// as interleaved RGB.
pub fn draw_boxes(rgb: &[u8], width: u32, spots: &[RelativeHotSpot]) -> Vec<u8> {
    let mut out = rgb.to_vec();
    let height = (rgb.len() / 3) as u32 / width.max(1);
    let mut put = |x: i64, y: i64| {
        if x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height {
            let i = (y as usize * width as usize + x as usize) * 3;
            out[i..i + 3].copy_from_slice(&[0, 255, 255]);
        }
    };
    for s in spots {
        let (l, t, r, b) = (
            s.bbox.0 as i64 - 2,
            s.bbox.1 as i64 - 2,
            s.bbox.2 as i64 + 2,
            s.bbox.3 as i64 + 2,
        );
        for k in 0..2 {
            for x in l..=r {
                put(x, t - k);
                put(x, b + k);
            }
            for y in t..=b {
                put(l - k, y);
                put(r + k, y);
            }
        }
    }
    out
}

/// The header of the screening's CSV.
pub const CSV_HEADER: &str = "file,palette,recognised,mean_colour_error,left,top,right,bottom,pixels,peak_col,peak_row,peak_delta_k";

/// One CSV row per hot spot of `frame` (file `file`), as `pvdetect screen` lists them.
pub fn csv_rows(file: &str, frame: &RelativeFrame, spots: &[RelativeHotSpot]) -> String {
    spots
        .iter()
        .map(|s| {
            format!(
                "{},{},{},{:.2},{},{},{},{},{},{},{},{:.2}\n",
                file.replace([',', '"', '\n', '\r'], "_"),
                frame.palette.name(),
                frame.recognised,
                frame.mean_error,
                s.bbox.0,
                s.bbox.1,
                s.bbox.2,
                s.bbox.3,
                s.pixels,
                s.peak.0,
                s.peak.1,
                s.peak_delta_k
            )
        })
        .collect()
}

/// Interleaved RGB as a PNG file's bytes.
pub fn png_rgb8(width: u32, height: u32, rgb: &[u8]) -> Vec<u8> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("a PNG header into memory");
        w.write_image_data(rgb).expect("a PNG into memory");
    }
    bytes
}

/// The screening scored on simulated frames rendered the way an archive holds them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScreenScore {
    /// Frames screened.
    pub frames: usize,
    /// Labelled defects with ΔT at or above the screening's threshold.
    pub hot_defects: usize,
    /// Of those, with a hot spot's peak inside their box (2 px of slack).
    pub found: usize,
    /// Hot spots whose peak lies in no labelled box (glare, edges, defects below the
    /// threshold).
    pub unmatched_spots: usize,
    /// Hot spots.
    pub spots: usize,
    /// Frames that could not be read back (palette not recognised, JPEG not decoded):
    /// their hot defects count as missed.
    pub unreadable: usize,
}

impl ScreenScore {
    /// found / hot defects.
    pub fn recall(&self) -> f64 {
        self.found as f64 / self.hot_defects.max(1) as f64
    }
}

/// How an archive's frames were spanned when they were rendered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArchiveSpan {
    /// Locked by the pilot for the survey: 15 K below to 30 K above the modules (the
    /// frame's median), so hot spots keep their heat.
    Locked,
    /// The camera's auto-gain: each frame's 1st to 99th percentile, which clips whatever
    /// is hotter than 99 % of the frame (small hot spots among them).
    AutoGain,
}

/// Screens `n` test-split frames of the simulated dataset, each rendered in `palette` over
/// `span` (and that span stated when read back, the palette recognised from the colours),
/// and scores the hot spots against the labels.
pub fn score_on_simulated(
    cfg: &crate::dataset::DatasetConfig,
    n: usize,
    palette: Palette,
    span: ArchiveSpan,
    settings: &ScreenSettings,
) -> ScreenScore {
    use crate::dataset::{indices, sample, Split};
    let samples: Vec<crate::dataset::Sample> = indices(cfg.seed, Split::Test, n)
        .into_iter()
        .map(|i| sample(cfg, i))
        .collect();
    score_samples(&samples, palette, span, None, settings)
}

/// A frame encoded as a baseline JPEG at `quality` (1–100), as a camera or an archive
/// stores palette renderings.
pub fn encode_jpeg(rgb: &[u8], width: u32, height: u32, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality.clamp(1, 100))
        .encode(rgb, width, height, image::ExtendedColorType::Rgb8)
        .expect("an RGB frame of its stated size encodes");
    out
}

/// [`score_on_simulated`] over samples already rendered (one set scored in every palette
/// and span); with `jpeg_quality`, each rendering goes through a JPEG file at that quality
/// and back (the product's decoder), as archive frames do.
pub fn score_samples(
    samples: &[crate::dataset::Sample],
    palette: Palette,
    span: ArchiveSpan,
    jpeg_quality: Option<u8>,
    settings: &ScreenSettings,
) -> ScreenScore {
    use crate::palette::{normalise, render, Span};
    let mut score = ScreenScore::default();
    for s in samples {
        let (width, height) = (s.camera.width, s.camera.height);
        let chosen = match span {
            ArchiveSpan::AutoGain => Span::Auto {
                low_pct: 1.0,
                high_pct: 99.0,
            },
            ArchiveSpan::Locked => {
                let mut v = s.temps.clone();
                let k = v.len() / 2;
                let median = *v.select_nth_unstable_by(k, f32::total_cmp).1;
                Span::Fixed {
                    min_c: median - 15.0,
                    max_c: median + 30.0,
                }
            }
        };
        let (gray, span) = normalise(&s.temps, chosen);
        let hot = |b: &&crate::dataset::GtBox| b.delta_t_k >= settings.min_delta_k;
        let mut rgb = render(&gray, palette);
        // A frame read back or not, its hot defects are there to be found.
        score.hot_defects += s.boxes.iter().filter(hot).count();
        if let Some(q) = jpeg_quality {
            match decode_jpeg(&encode_jpeg(&rgb, width, height, q)) {
                Ok((_, _, decoded)) => rgb = decoded,
                Err(_) => {
                    score.unreadable += 1;
                    continue;
                }
            }
        }
        let Ok(f) = read_relative(width, height, &rgb, None, span) else {
            score.unreadable += 1;
            continue;
        };
        let spots = screen(&f, settings);
        score.frames += 1;
        score.spots += spots.len();
        let inside = |b: &crate::dataset::GtBox, (x, y): (u32, u32)| {
            let (x, y) = (x as f32, y as f32);
            b.bbox.0 - 2.0 <= x && x <= b.bbox.2 + 2.0 && b.bbox.1 - 2.0 <= y && y <= b.bbox.3 + 2.0
        };
        for b in s.boxes.iter().filter(hot) {
            if spots.iter().any(|sp| inside(b, sp.peak)) {
                score.found += 1;
            }
        }
        score.unmatched_spots += spots
            .iter()
            .filter(|sp| !s.boxes.iter().any(|b| inside(b, sp.peak)))
            .count();
    }
    score
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::palette::{normalise, render, Span};

    /// A 160 × 128 frame: a warm gradient (modules and ground), three hot spots of 12, 8
    /// and 3 K, rendered in `palette` over 20–60 °C.
    fn rendered(palette: Palette) -> (Vec<u8>, Vec<(u32, u32, f32)>) {
        let (w, h) = (160usize, 128usize);
        let spots = vec![(40u32, 30u32, 12.0f32), (110, 90, 8.0), (130, 20, 3.0)];
        let temps: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let mut t = 35.0 + 0.03 * x + 0.02 * y;
                for &(sx, sy, dt) in &spots {
                    if (x - sx as f32).abs() <= 2.0 && (y - sy as f32).abs() <= 2.0 {
                        t += dt;
                    }
                }
                t
            })
            .collect();
        let (gray, _) = normalise(
            &temps,
            Span::Fixed {
                min_c: 20.0,
                max_c: 60.0,
            },
        );
        (render(&gray, palette), spots)
    }

    /// The screening of a frame from [`rendered`] finds the 12 K and 8 K spots (not the 3 K
    /// one, below the 5 K threshold), each inside its box and its ΔT within `tol_k`.
    fn assert_two_hot_spots(f: &RelativeFrame, truth: &[(u32, u32, f32)], tol_k: f32, what: &str) {
        let spots = screen(f, &ScreenSettings::default());
        assert_eq!(spots.len(), 2, "{what}: {spots:?}");
        for (s, &(x, y, dt)) in spots.iter().zip(truth) {
            assert!(
                s.bbox.0 <= x && x <= s.bbox.2 && s.bbox.1 <= y && y <= s.bbox.3,
                "{what}: {s:?} misses ({x}, {y})"
            );
            assert!(
                (s.peak_delta_k - dt).abs() < tol_k,
                "{what}: {s:?} for {dt} K"
            );
        }
    }

    #[test]
    fn hot_spots_are_found_in_every_palette_with_their_delta_t() {
        for p in Palette::TRAINING {
            let (rgb, truth) = rendered(p);
            let f = read_relative(160, 128, &rgb, None, (20.0, 60.0)).unwrap();
            assert_eq!(f.palette, p, "recognised");
            assert_two_hot_spots(&f, &truth, 0.6, p.name());
        }
    }

    #[test]
    fn a_span_that_is_no_span_and_a_foreign_palette_are_refused() {
        let (rgb, _) = rendered(Palette::Ironbow);
        assert!(matches!(
            read_relative(160, 128, &rgb, None, (60.0, 20.0)),
            Err(RelativeError::Span(..))
        ));
        let green = [0u8, 255, 0].repeat(160 * 128);
        let e = read_relative(160, 128, &green, None, (20.0, 60.0)).unwrap_err();
        assert!(e.to_string().starts_with("unknown palette"), "{e}");
        assert!(decode_jpeg(b"not a jpeg").is_err());
    }

    #[test]
    fn on_simulated_archive_frames_most_hot_defects_are_found() {
        let cfg = crate::dataset::DatasetConfig::default();
        let score =
            |span| score_on_simulated(&cfg, 20, Palette::Ironbow, span, &ScreenSettings::default());
        let (locked, auto) = (score(ArchiveSpan::Locked), score(ArchiveSpan::AutoGain));
        eprintln!(
            "locked {locked:?} {:.2}; auto-gain {auto:?} {:.2}",
            locked.recall(),
            auto.recall()
        );
        assert_eq!(locked.frames, 20);
        assert!(locked.hot_defects > 5, "{locked:?}");
        assert!(locked.recall() > 0.5, "{locked:?}");
        // Auto-gain clips the hot spots: their heat, and so recall, is lost.
        assert!(auto.recall() <= locked.recall(), "{auto:?} {locked:?}");
    }

    /// Through a JPEG file at an archive's quality (its compression noise),
    /// the palette is still recognised and the two hot spots found, their ΔT within a
    /// stated bound: 1.5 K at quality 90 and 75 (a map step is 40 K / 255 ≈ 0.16 K).
    #[test]
    fn a_palette_frame_through_jpeg_is_still_read_and_screened() {
        for p in Palette::TRAINING {
            let (rgb, truth) = rendered(p);
            for q in [90u8, 75] {
                let (w, h, back) = decode_jpeg(&encode_jpeg(&rgb, 160, 128, q)).unwrap();
                assert_eq!((w, h), (160, 128));
                assert_ne!(back, rgb, "JPEG is lossy");
                let f = read_relative(160, 128, &back, None, (20.0, 60.0)).unwrap();
                assert_eq!(f.palette, p, "{} at quality {q}: recognised", p.name());
                assert_two_hot_spots(&f, &truth, 1.5, &format!("{} at {q}", p.name()));
            }
        }
    }

    #[test]
    fn boxes_are_drawn_around_the_spots_only() {
        let (rgb, _) = rendered(Palette::WhiteHot);
        let f = read_relative(160, 128, &rgb, Some(Palette::WhiteHot), (20.0, 60.0)).unwrap();
        let spots = screen(&f, &ScreenSettings::default());
        let drawn = draw_boxes(&rgb, 160, &spots);
        let changed = drawn
            .chunks(3)
            .zip(rgb.chunks(3))
            .filter(|(a, b)| a != b)
            .count();
        assert!(changed > 0 && changed < 200, "{changed}");
        let png = png_rgb8(160, 128, &drawn);
        assert!(png.starts_with(b"\x89PNG"));
    }
}
