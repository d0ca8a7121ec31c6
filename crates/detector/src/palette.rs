//! Thermal palettes: a temperature map rendered as a camera would show it, in ironbow,
//! white-hot, black-hot, rainbow and sepia, over a fixed span or an automatic one (per-frame
//! percentiles, as cameras' auto-gain does). The normalised single-channel map is kept too:
//! every palette is a lookup of that same map, which is what lets the fusion model learn
//! an embedding that does not depend on the palette.

/// A thermal palette.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Palette {
    /// Black → violet → red → yellow → white (FLIR's "iron").
    Ironbow,
    /// Black (cold) → white (hot).
    WhiteHot,
    /// White (cold) → black (hot).
    BlackHot,
    /// Blue → cyan → green → yellow → red.
    Rainbow,
    /// Dark brown → cream.
    Sepia,
}

impl Palette {
    /// Every palette.
    pub const ALL: [Palette; 5] = [
        Palette::Ironbow,
        Palette::WhiteHot,
        Palette::BlackHot,
        Palette::Rainbow,
        Palette::Sepia,
    ];

    /// The four palettes of the paper's multi-palette training (M = 4).
    pub const TRAINING: [Palette; 4] = [
        Palette::Ironbow,
        Palette::WhiteHot,
        Palette::Rainbow,
        Palette::Sepia,
    ];

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Palette::Ironbow => "ironbow",
            Palette::WhiteHot => "whitehot",
            Palette::BlackHot => "blackhot",
            Palette::Rainbow => "rainbow",
            Palette::Sepia => "sepia",
        }
    }

    /// Control points: (position in [0, 1], RGB).
    fn stops(self) -> &'static [(f64, [u8; 3])] {
        match self {
            Palette::Ironbow => &[
                (0.0, [0, 0, 0]),
                (0.15, [32, 0, 120]),
                (0.35, [145, 0, 155]),
                (0.55, [220, 40, 40]),
                (0.75, [250, 140, 0]),
                (0.9, [255, 220, 40]),
                (1.0, [255, 255, 255]),
            ],
            Palette::WhiteHot => &[(0.0, [0, 0, 0]), (1.0, [255, 255, 255])],
            Palette::BlackHot => &[(0.0, [255, 255, 255]), (1.0, [0, 0, 0])],
            Palette::Rainbow => &[
                (0.0, [0, 0, 160]),
                (0.25, [0, 200, 255]),
                (0.5, [0, 220, 0]),
                (0.75, [255, 230, 0]),
                (1.0, [230, 0, 0]),
            ],
            Palette::Sepia => &[
                (0.0, [30, 18, 8]),
                (0.4, [112, 66, 20]),
                (0.75, [196, 150, 90]),
                (1.0, [255, 240, 205]),
            ],
        }
    }

    /// The 256-entry lookup table.
    pub fn lut(self) -> [[u8; 3]; 256] {
        let stops = self.stops();
        let mut lut = [[0u8; 3]; 256];
        for (i, slot) in lut.iter_mut().enumerate() {
            let x = i as f64 / 255.0;
            let k = stops
                .windows(2)
                .position(|w| x <= w[1].0)
                .unwrap_or(stops.len() - 2);
            let ((x0, c0), (x1, c1)) = (stops[k], stops[k + 1]);
            let t = ((x - x0) / (x1 - x0)).clamp(0.0, 1.0);
            for ch in 0..3 {
                slot[ch] = (c0[ch] as f64 + t * (c1[ch] as f64 - c0[ch] as f64)).round() as u8;
            }
        }
        lut
    }
}

/// The temperature span mapped onto the palette.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Span {
    /// A fixed span, °C.
    Fixed {
        /// Coldest shown.
        min_c: f32,
        /// Hottest shown.
        max_c: f32,
    },
    /// Per frame, between two percentiles of its finite pixels (auto-gain).
    Auto {
        /// Lower percentile, [0, 100).
        low_pct: f32,
        /// Upper percentile, (low, 100].
        high_pct: f32,
    },
}

/// The span a frame is shown with, °C.
pub fn resolve_span(temps: &[f32], span: Span) -> (f32, f32) {
    match span {
        Span::Fixed { min_c, max_c } => (min_c, max_c),
        Span::Auto { low_pct, high_pct } => {
            let mut v: Vec<f32> = temps.iter().copied().filter(|t| t.is_finite()).collect();
            if v.is_empty() {
                return (0.0, 1.0);
            }
            let last = v.len() - 1;
            let rank = |p: f32| (((p / 100.0) * last as f32).round() as usize).min(last);
            let (k_lo, k_hi) = (rank(low_pct), rank(high_pct));
            let lo = *v.select_nth_unstable_by(k_lo, f32::total_cmp).1;
            // The upper order statistic lies in the part above the lower one (the same
            // value as selecting in the whole, on half the values or less).
            let hi = if k_hi >= k_lo {
                *v[k_lo..]
                    .select_nth_unstable_by(k_hi - k_lo, f32::total_cmp)
                    .1
            } else {
                *v.select_nth_unstable_by(k_hi, f32::total_cmp).1
            };
            (lo, hi)
        }
    }
}

/// The normalised single-channel map (0 = the span's cold end, 255 = hot end; `NaN` → 0)
/// and the span used.
pub fn normalise(temps: &[f32], span: Span) -> (Vec<u8>, (f32, f32)) {
    let (lo, hi) = resolve_span(temps, span);
    let scale = if hi > lo { 255.0 / (hi - lo) } else { 0.0 };
    let map = temps
        .iter()
        .map(|&t| {
            // round(x) clamped to 0..=255, as floor(x + 0.5) in f64 (exact for every f32
            // x ≥ 0; `f32::round` is a library call on baseline x86-64).
            let x = ((t - lo) * scale) as f64;
            if t.is_finite() && x > 0.0 {
                (x.min(255.0) + 0.5) as u8
            } else {
                0
            }
        })
        .collect();
    (map, (lo, hi))
}

/// A rendering: interleaved RGB bytes, row-major.
pub fn render(gray: &[u8], palette: Palette) -> Vec<u8> {
    render_table(gray, &palette.lut())
}

/// A colour table: the colour of each of the normalised map's 256 levels (a palette's
/// [`Palette::lut`], or one drawn for training).
pub type ColourTable = [[u8; 3]; 256];

/// The map rendered through `table`: interleaved RGB bytes, row-major.
pub fn render_table(gray: &[u8], table: &ColourTable) -> Vec<u8> {
    let mut out = vec![0u8; gray.len() * 3];
    for (o, &g) in out.chunks_exact_mut(3).zip(gray) {
        o.copy_from_slice(&table[g as usize]);
    }
    out
}

/// The normalised single-channel map itself as an input: level `i` as grey `i` in each of
/// the three channels (the paper keeps it beside the renderings; no palette changes it).
pub fn grey_table() -> ColourTable {
    std::array::from_fn(|i| [i as u8; 3])
}

/// `table` read backwards: cold shown as hot was (an inverted palette, as black-hot is
/// white-hot inverted).
pub fn inverted(table: &ColourTable) -> ColourTable {
    std::array::from_fn(|i| table[255 - i])
}

/// A random colour ramp: 2 to 6 stops at sorted random levels, the ends included, each a
/// random colour at least 80 (RGB distance) from the stop before it, linear between them.
/// Its luminance need not rise with temperature (as rainbow's does not), so a model trained
/// on many such ramps cannot rely on "bright is hot".
pub fn random_table(rng: &mut pvfleet_core::rng::Rng) -> ColourTable {
    let n = 2 + rng.below(5);
    let mut at: Vec<f64> = (0..n - 2).map(|_| rng.unit()).collect();
    at.push(0.0);
    at.push(1.0);
    at.sort_by(f64::total_cmp);
    let mut colours: Vec<[f64; 3]> = Vec::with_capacity(n);
    while colours.len() < n {
        let c = [
            rng.range((0.0, 255.0)),
            rng.range((0.0, 255.0)),
            rng.range((0.0, 255.0)),
        ];
        let far = colours.last().is_none_or(|p: &[f64; 3]| {
            (0..3).map(|k| (p[k] - c[k]).powi(2)).sum::<f64>().sqrt() >= 80.0
        });
        if far {
            colours.push(c);
        }
    }
    std::array::from_fn(|i| {
        let x = i as f64 / 255.0;
        let k = at.windows(2).position(|w| x <= w[1]).unwrap_or(n - 2);
        let t = if at[k + 1] > at[k] {
            ((x - at[k]) / (at[k + 1] - at[k])).clamp(0.0, 1.0)
        } else {
            0.0
        };
        std::array::from_fn(|ch| {
            (colours[k][ch] + t * (colours[k + 1][ch] - colours[k][ch])).round() as u8
        })
    })
}

/// The inputs the fusion model consumes for one frame: the normalised map and its
/// renderings in `palettes` (the four training palettes, or a held-out one repeated).
pub fn renderings(temps: &[f32], span: Span, palettes: &[Palette]) -> (Vec<u8>, Vec<Vec<u8>>) {
    let (gray, _) = normalise(temps, span);
    let r = palettes.iter().map(|p| render(&gray, *p)).collect();
    (gray, r)
}

/// A palette read backwards: each colour to the map value (0 = the span's cold end, 255 =
/// the hot end) whose palette colour is nearest (RGB distance). Distinct colours are looked
/// up once per frame.
#[derive(Debug, Clone)]
pub struct Inverse {
    /// The palette.
    pub palette: Palette,
    lut: [[u8; 3]; 256],
}

/// What a rendered frame's colours say about its palette.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recognised {
    /// The palette whose colours are nearest.
    pub palette: Palette,
    /// The frame's mean distance to that palette's colours, RGB units (JPEG noise is a few).
    pub mean_error: f64,
}

/// Why a frame's palette could not be named.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("unknown palette: the nearest known one, {}, is {:.1} RGB units off on average (at most {MAX_PALETTE_ERROR} is accepted); name it with --palette, or render the frames with a known one", .nearest.name(), .mean_error)]
pub struct UnknownPalette {
    /// The nearest known palette.
    pub nearest: Palette,
    /// Its mean distance.
    pub mean_error: f64,
}

/// The largest mean colour distance at which a frame is taken to be in a known palette.
pub const MAX_PALETTE_ERROR: f64 = 12.0;

fn dist2(a: [u8; 3], b: [u8; 3]) -> u32 {
    (0..3)
        .map(|k| (a[k] as i32 - b[k] as i32).pow(2) as u32)
        .sum()
}

impl Inverse {
    /// The inverse of `palette`.
    pub fn new(palette: Palette) -> Self {
        Inverse {
            palette,
            lut: palette.lut(),
        }
    }

    /// The map value of one colour and its squared distance to the palette's colour.
    pub fn value(&self, c: [u8; 3]) -> (u8, u32) {
        let mut best = (0u8, u32::MAX);
        for (i, &l) in self.lut.iter().enumerate() {
            let d = dist2(c, l);
            if d < best.1 {
                best = (i as u8, d);
            }
        }
        best
    }

    /// A frame's map values (interleaved RGB in, one value per pixel out) and its mean
    /// colour distance to the palette.
    pub fn frame(&self, rgb: &[u8]) -> (Vec<u8>, f64) {
        let mut memo: std::collections::HashMap<[u8; 3], (u8, u32)> = Default::default();
        let mut total = 0.0;
        let out: Vec<u8> = rgb
            .chunks_exact(3)
            .map(|p| {
                let c = [p[0], p[1], p[2]];
                let (v, d) = *memo.entry(c).or_insert_with(|| self.value(c));
                total += (d as f64).sqrt();
                v
            })
            .collect();
        let n = out.len().max(1) as f64;
        (out, total / n)
    }
}

/// Names a rendered frame's palette from its colours (a sample of at most 20,000 pixels):
/// the known palette whose colours lie nearest, if within [`MAX_PALETTE_ERROR`]. Grey frames
/// read as white-hot (black-hot has the same colours reversed: name it to read one).
pub fn recognise(rgb: &[u8]) -> Result<Recognised, UnknownPalette> {
    let pixels = rgb.len() / 3;
    let step = (pixels / 20_000).max(1);
    let sample: Vec<u8> = rgb
        .chunks_exact(3)
        .step_by(step)
        .flatten()
        .copied()
        .collect();
    let best = Palette::ALL
        .iter()
        .map(|&p| Recognised {
            palette: p,
            mean_error: Inverse::new(p).frame(&sample).1,
        })
        // Ties (white-hot and black-hot on a grey frame) go to the first listed.
        .min_by(|a, b| a.mean_error.total_cmp(&b.mean_error))
        .expect("palettes");
    if best.mean_error <= MAX_PALETTE_ERROR {
        Ok(best)
    } else {
        Err(UnknownPalette {
            nearest: best.palette,
            mean_error: best.mean_error,
        })
    }
}

/// Map values (0–255) back to °C over the span the frame was rendered with.
pub fn to_celsius(map: &[u8], (min_c, max_c): (f32, f32)) -> Vec<f32> {
    let step = (max_c - min_c) / 255.0;
    map.iter().map(|&v| min_c + v as f32 * step).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rendered_frames_invert_to_their_temperatures_within_a_step() {
        // A smooth field with hot spots, rendered in each palette over a fixed span, read
        // back: within one map step (0.16 K over 40 K) wherever the palette's colours are
        // distinct, which every palette's are here but a few of sepia's and ironbow's ends.
        let (w, h) = (120usize, 90usize);
        let temps: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let hot = if (x - 40.0).abs() < 3.0 && (y - 30.0).abs() < 3.0 {
                    15.0
                } else {
                    0.0
                };
                30.0 + 0.1 * x + 0.05 * y + hot
            })
            .collect();
        let span = (20.0f32, 60.0f32);
        let fixed = Span::Fixed {
            min_c: span.0,
            max_c: span.1,
        };
        let step = (span.1 - span.0) / 255.0;
        for p in Palette::ALL {
            let (gray, _) = normalise(&temps, fixed);
            let rgb = render(&gray, p);
            let (back, err) = Inverse::new(p).frame(&rgb);
            assert!(err < 1.0, "{}: {err}", p.name());
            let t = to_celsius(&back, span);
            let worst = temps
                .iter()
                .zip(&t)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 1.5 * step + 1e-4, "{}: {worst} K", p.name());
            // And the palette is recognised from the rendering alone (grey as white-hot).
            let named = recognise(&rgb).unwrap();
            let want = if p == Palette::BlackHot {
                Palette::WhiteHot
            } else {
                p
            };
            assert_eq!(named.palette, want, "{}", p.name());
        }
    }

    #[test]
    fn jpeg_like_noise_costs_a_few_steps_and_a_foreign_palette_is_refused() {
        let gray: Vec<u8> = (0..=255u8).cycle().take(256 * 40).collect();
        let rgb = render(&gray, Palette::Ironbow);
        let mut rng = pvfleet_core::rng::Rng(5);
        let noisy: Vec<u8> = rgb
            .iter()
            .map(|&c| (c as f64 + rng.gauss() * 3.0).round().clamp(0.0, 255.0) as u8)
            .collect();
        let (back, err) = Inverse::new(Palette::Ironbow).frame(&noisy);
        assert!(err < MAX_PALETTE_ERROR, "{err}");
        let mean_steps = back
            .iter()
            .zip(&gray)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / gray.len() as f64;
        assert!(mean_steps < 3.0, "{mean_steps}");
        // Pure greens and magentas are no known palette.
        let foreign: Vec<u8> = (0..5000)
            .flat_map(|i| {
                if i % 2 == 0 {
                    [0, 255, 0]
                } else {
                    [255, 0, 255]
                }
            })
            .collect();
        let e = recognise(&foreign).unwrap_err();
        assert!(e.mean_error > MAX_PALETTE_ERROR);
        assert!(e.to_string().starts_with("unknown palette"), "{e}");
    }

    fn luma(c: [u8; 3]) -> f64 {
        0.299 * c[0] as f64 + 0.587 * c[1] as f64 + 0.114 * c[2] as f64
    }

    #[test]
    fn palettes_run_cold_to_hot_end_to_end() {
        for p in [Palette::Ironbow, Palette::WhiteHot, Palette::Sepia] {
            let lut = p.lut();
            for w in lut.windows(2) {
                assert!(
                    luma(w[1]) >= luma(w[0]) - 1.0,
                    "{}: luminance falls",
                    p.name()
                );
            }
            assert!(luma(lut[255]) > luma(lut[0]) + 150.0, "{}", p.name());
        }
        let bh = Palette::BlackHot.lut();
        assert_eq!((bh[0], bh[255]), ([255, 255, 255], [0, 0, 0]));
        let rb = Palette::Rainbow.lut();
        assert!(
            rb[0][2] > rb[0][0] && rb[255][0] > rb[255][2],
            "blue cold, red hot"
        );
        assert_eq!(Palette::Ironbow.lut()[0], [0, 0, 0]);
        assert_eq!(Palette::Ironbow.lut()[255], [255, 255, 255]);
    }

    /// The fast normalisation equals `round(x).clamp(0, 255)` and the span the sorted
    /// values' order statistics, on shuffled temperatures with NaNs and the rounding's edges.
    #[test]
    fn the_fast_normalisation_equals_rounding_and_the_span_equals_sorting() {
        let mut rng = pvfleet_core::rng::Rng(17);
        let mut temps: Vec<f32> = (0..20_000)
            .map(|i| match i % 97 {
                0 => f32::NAN,
                1 => f32::INFINITY,
                _ => (rng.unit() * 80.0 - 10.0) as f32,
            })
            .collect();
        // x = 0.49999997 (the float below ½) must round to 0, x = 0.5 to 1, 254.5 to 255.
        temps.extend([0.499_999_97_f32, 0.5, 254.5, 254.499_98, -0.3, 300.0]);
        let (g, (lo, hi)) = normalise(
            &temps,
            Span::Fixed {
                min_c: 0.0,
                max_c: 255.0,
            },
        );
        assert_eq!((lo, hi), (0.0, 255.0));
        for (t, q) in temps.iter().zip(&g) {
            let want = if t.is_finite() {
                t.round().clamp(0.0, 255.0) as u8
            } else {
                0
            };
            assert_eq!(*q, want, "{t}");
        }
        for (low_pct, high_pct) in [(1.0, 99.0), (0.0, 100.0), (50.0, 50.0), (90.0, 10.0)] {
            let mut sorted: Vec<f32> = temps.iter().copied().filter(|t| t.is_finite()).collect();
            sorted.sort_by(f32::total_cmp);
            let last = sorted.len() - 1;
            let at = |p: f32| sorted[(((p / 100.0) * last as f32).round() as usize).min(last)];
            assert_eq!(
                resolve_span(&temps, Span::Auto { low_pct, high_pct }),
                (at(low_pct), at(high_pct)),
                "{low_pct}–{high_pct} %"
            );
        }
    }

    #[test]
    fn a_fixed_span_clamps_and_an_auto_span_follows_percentiles() {
        let temps: Vec<f32> = (0..1000).map(|i| i as f32 / 10.0).collect(); // 0.0 … 99.9
        let (g, span) = normalise(
            &temps,
            Span::Fixed {
                min_c: 20.0,
                max_c: 40.0,
            },
        );
        assert_eq!(span, (20.0, 40.0));
        assert_eq!(
            (g[100], g[200], g[300], g[400], g[999]),
            (0, 0, 128, 255, 255)
        );
        let (lo, hi) = resolve_span(
            &temps,
            Span::Auto {
                low_pct: 1.0,
                high_pct: 99.0,
            },
        );
        assert!(
            (lo - 1.0).abs() < 0.11 && (hi - 98.9).abs() < 0.11,
            "{lo} {hi}"
        );
    }

    #[test]
    fn every_rendering_is_a_lookup_of_one_map() {
        let temps = [f32::NAN, 25.0, 30.0, 35.0, 60.0];
        let (gray, renders) = renderings(
            &temps,
            Span::Fixed {
                min_c: 25.0,
                max_c: 35.0,
            },
            &Palette::TRAINING,
        );
        assert_eq!(gray, [0, 0, 128, 255, 255]);
        for (r, p) in renders.iter().zip(Palette::TRAINING) {
            assert_eq!(r.len(), temps.len() * 3);
            let lut = p.lut();
            for (px, g) in r.chunks(3).zip(&gray) {
                assert_eq!(px, lut[*g as usize]);
            }
        }
    }

    #[test]
    fn a_flat_or_empty_frame_does_not_divide_by_zero() {
        let (g, _) = normalise(
            &[30.0; 4],
            Span::Auto {
                low_pct: 1.0,
                high_pct: 99.0,
            },
        );
        assert_eq!(g, [0, 0, 0, 0]);
        assert_eq!(
            resolve_span(
                &[f32::NAN],
                Span::Auto {
                    low_pct: 0.0,
                    high_pct: 100.0
                }
            ),
            (0.0, 1.0)
        );
    }

    #[test]
    fn the_normalised_map_as_an_input_is_the_white_hot_table_and_inversion_undoes_itself() {
        // The onboard detector feeds the normalised map as the white-hot rendering: the
        // two must be the same bytes.
        assert_eq!(grey_table(), Palette::WhiteHot.lut());
        assert_eq!(inverted(&Palette::WhiteHot.lut()), Palette::BlackHot.lut());
        for p in Palette::ALL {
            assert_eq!(inverted(&inverted(&p.lut())), p.lut());
        }
        let gray: Vec<u8> = (0..=255).collect();
        assert_eq!(
            render_table(&gray, &grey_table()),
            render(&gray, Palette::WhiteHot)
        );
    }

    #[test]
    fn random_ramps_are_fixed_by_their_seed_varied_and_never_flat() {
        let draw = |seed: u64| random_table(&mut pvfleet_core::rng::Rng(seed));
        assert_eq!(draw(5), draw(5));
        let tables: Vec<ColourTable> = (0..200).map(draw).collect();
        let mut distinct = tables.clone();
        distinct.sort();
        distinct.dedup();
        assert_eq!(distinct.len(), tables.len(), "200 seeds, 200 ramps");
        let dist = |a: [u8; 3], b: [u8; 3]| {
            (0..3)
                .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let mut falling = 0;
        for t in &tables {
            // The stop after the first is at least 80 away and lies on the table, so the
            // ramp moves at least that far from its cold end (within rounding).
            let reach = t.iter().map(|c| dist(*c, t[0])).fold(0.0, f64::max);
            assert!(reach >= 79.0, "a ramp that barely changes: {reach}");
            let luma = |c: [u8; 3]| 0.299 * c[0] as f64 + 0.587 * c[1] as f64 + 0.114 * c[2] as f64;
            falling += usize::from(luma(t[255]) < luma(t[0]));
        }
        // Luminance falls towards hot in a good share of them: "bright is hot" cannot hold.
        assert!((40..=160).contains(&falling), "{falling} of 200 fall");
    }
}
