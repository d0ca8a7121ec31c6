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
            let mut at = |p: f32| {
                let k = ((p / 100.0) * last as f32).round() as usize;
                *v.select_nth_unstable_by(k.min(last), f32::total_cmp).1
            };
            let lo = at(low_pct);
            let hi = at(high_pct);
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
            if t.is_finite() {
                ((t - lo) * scale).round().clamp(0.0, 255.0) as u8
            } else {
                0
            }
        })
        .collect();
    (map, (lo, hi))
}

/// A rendering: interleaved RGB bytes, row-major.
pub fn render(gray: &[u8], palette: Palette) -> Vec<u8> {
    let lut = palette.lut();
    let mut out = vec![0u8; gray.len() * 3];
    for (o, &g) in out.chunks_exact_mut(3).zip(gray) {
        o.copy_from_slice(&lut[g as usize]);
    }
    out
}

/// The inputs the fusion model consumes for one frame: the normalised map and its
/// renderings in `palettes` (the four training palettes, or a held-out one repeated).
pub fn renderings(temps: &[f32], span: Span, palettes: &[Palette]) -> (Vec<u8>, Vec<Vec<u8>>) {
    let (gray, _) = normalise(temps, span);
    let r = palettes.iter().map(|p| render(&gray, *p)).collect();
    (gray, r)
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
