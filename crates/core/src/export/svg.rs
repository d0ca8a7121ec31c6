//! An SVG map of a site's defects for people to look at: the module layout (when the site
//! has one) in grey, each defect coloured by its class of abnormality, a legend with the
//! counts, a scale bar and a north arrow. Written as a stream: modules, then defects, then
//! the legend, so memory stays flat on a site of any size.
//!
//! The projection is a local equirectangular one centred on the map (x east, y north, in
//! metres): over a plant's few kilometres its distortion is far below a pixel, and north is
//! straight up, which is what the arrow says.

use super::xml_escape;
use crate::geodesy::{LatLon, MEAN_EARTH_RADIUS_M};
use crate::merge::DefectSummary;
use crate::taxonomy::ClassOfAbnormality;
use std::fmt::Write as _;
use std::io::{self, Write};

/// Width of the whole picture, px.
const WIDTH: f64 = 1000.0;
/// Margin around the map, px.
const MARGIN: f64 = 20.0;
/// Height of the title band, px.
const HEADER: f64 = 56.0;
/// Height of the legend band, px.
const FOOTER: f64 = 96.0;
/// Tallest the map area may get, px.
const MAX_MAP_HEIGHT: f64 = 1200.0;
/// Smallest extent shown, m (a lone defect still gets some context).
const MIN_EXTENT_M: f64 = 20.0;
/// Radius of a defect drawn as a dot, px.
const DOT_R: f64 = 4.0;

/// The part of the globe the map shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapBounds {
    /// South edge, degrees.
    pub min_lat: f64,
    /// West edge, degrees.
    pub min_lon: f64,
    /// North edge, degrees.
    pub max_lat: f64,
    /// East edge, degrees.
    pub max_lon: f64,
}

/// Fill colour and label of each class of abnormality.
pub fn coa_colour(coa: ClassOfAbnormality) -> &'static str {
    match coa {
        ClassOfAbnormality::NoAbnormality => "#2e9d3a",
        ClassOfAbnormality::ThermalAbnormality => "#f59e0b",
        ClassOfAbnormality::SafetyRelevant => "#dc2626",
    }
}

/// What a map's colours say.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapKey {
    /// Each defect's class of abnormality (transient ones faded).
    Coa,
    /// What became of each defect between two inspections: its `change` attribute
    /// ([`crate::compare::Change`]).
    Change,
}

/// Fill colour of each change between two inspections, in [`crate::compare::Change::ALL`]
/// order: new red, persisting amber, worsened dark red, improved blue, resolved green, not
/// covered grey.
pub const CHANGE_COLOURS: [&str; 6] = [
    "#dc2626", "#f59e0b", "#7f1d1d", "#2563eb", "#16a34a", "#9ca3af",
];

fn coa_label(coa: ClassOfAbnormality) -> &'static str {
    match coa {
        ClassOfAbnormality::NoAbnormality => "CoA 1 · no abnormality",
        ClassOfAbnormality::ThermalAbnormality => "CoA 2 · thermal abnormality",
        ClassOfAbnormality::SafetyRelevant => "CoA 3 · safety relevant",
    }
}

const COAS: [ClassOfAbnormality; 3] = [
    ClassOfAbnormality::NoAbnormality,
    ClassOfAbnormality::ThermalAbnormality,
    ClassOfAbnormality::SafetyRelevant,
];

/// Maps WGS84 to picture pixels.
#[derive(Debug, Clone, Copy)]
struct Frame {
    lat0: f64,
    lon0: f64,
    cos_lat0: f64,
    /// Pixels per metre.
    scale: f64,
    map_w: f64,
    map_h: f64,
}

const M_PER_DEG: f64 = MEAN_EARTH_RADIUS_M * std::f64::consts::PI / 180.0;

impl Frame {
    fn new(b: Option<MapBounds>) -> Frame {
        let b = b.unwrap_or(MapBounds {
            min_lat: 0.0,
            min_lon: 0.0,
            max_lat: 0.0,
            max_lon: 0.0,
        });
        let lat0 = (b.min_lat + b.max_lat) / 2.0;
        let lon0 = (b.min_lon + b.max_lon) / 2.0;
        let cos_lat0 = lat0.to_radians().cos();
        let w_m = ((b.max_lon - b.min_lon) * cos_lat0 * M_PER_DEG).max(MIN_EXTENT_M) * 1.06;
        let h_m = ((b.max_lat - b.min_lat) * M_PER_DEG).max(MIN_EXTENT_M) * 1.06;
        let avail_w = WIDTH - 2.0 * MARGIN;
        let scale = (avail_w / w_m).min(MAX_MAP_HEIGHT / h_m);
        Frame {
            lat0,
            lon0,
            cos_lat0,
            scale,
            map_w: avail_w,
            map_h: (h_m * scale).max(200.0),
        }
    }

    fn px(&self, p: LatLon) -> (f64, f64) {
        let x = (p.lon_deg - self.lon0) * self.cos_lat0 * M_PER_DEG;
        let y = (p.lat_deg - self.lat0) * M_PER_DEG;
        (
            MARGIN + self.map_w / 2.0 + x * self.scale,
            HEADER + self.map_h / 2.0 - y * self.scale,
        )
    }

    fn height(&self) -> f64 {
        HEADER + self.map_h + FOOTER
    }
}

/// The longest 1-2-5 length in metres that fits in `max_px` at `scale` px/m.
pub fn scale_bar_m(scale: f64, max_px: f64) -> f64 {
    let max_m = max_px / scale;
    let mut best = 0.0;
    let mut e = 10f64.powi(max_m.log10().floor() as i32 - 1);
    while e <= max_m {
        for k in [1.0, 2.0, 5.0] {
            if k * e <= max_m {
                best = k * e;
            }
        }
        e *= 10.0;
    }
    best
}

fn metres_label(m: f64) -> String {
    if m >= 1000.0 {
        format!("{} km", m / 1000.0)
    } else if m >= 1.0 {
        format!("{m} m")
    } else {
        format!("{} cm", (m * 100.0).round())
    }
}

/// Writes the map one element at a time: [`SvgMapWriter::write_module`] for every module
/// first, then [`SvgMapWriter::write_defect`] for every defect, then
/// [`SvgMapWriter::finish`].
pub struct SvgMapWriter<W: Write> {
    out: W,
    frame: Frame,
    key: MapKey,
    /// Defects drawn per legend entry (CoA 1–3, or each change).
    counts: Vec<u64>,
    /// Defects drawn faded: evidence `transient` (looked at again and not re-seen).
    transient: u64,
    modules: u64,
    in_defects: bool,
    line: String,
}

impl<W: Write> SvgMapWriter<W> {
    /// Starts the picture. `bounds` is what the map shows (`None`: an empty site), `title`
    /// and `subtitle` go in the header.
    pub fn new(out: W, title: &str, subtitle: &str, bounds: Option<MapBounds>) -> io::Result<Self> {
        Self::keyed(out, title, subtitle, bounds, MapKey::Coa)
    }

    /// As [`SvgMapWriter::new`], the defects coloured by `key`.
    pub fn keyed(
        mut out: W,
        title: &str,
        subtitle: &str,
        bounds: Option<MapBounds>,
        key: MapKey,
    ) -> io::Result<Self> {
        let frame = Frame::new(bounds);
        let h = frame.height().round();
        write!(
            out,
            "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n\
             <svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{WIDTH}\" height=\"{h}\" \
             viewBox=\"0 0 {WIDTH} {h}\" font-family=\"DejaVu Sans, Arial, sans-serif\">\n\
             <title>{t}</title>\n\
             <rect width=\"100%\" height=\"100%\" fill=\"#ffffff\"/>\n\
             <text x=\"{MARGIN}\" y=\"26\" font-size=\"18\" font-weight=\"bold\">{t}</text>\n\
             <text x=\"{MARGIN}\" y=\"45\" font-size=\"12\" fill=\"#555\">{s}</text>\n\
             <rect x=\"{MARGIN}\" y=\"{HEADER}\" width=\"{w}\" height=\"{mh}\" fill=\"#f4f6f2\" \
             stroke=\"#bbb\"/>\n\
             <g id=\"modules\" fill=\"#d5d9de\" stroke=\"#9aa3ad\" stroke-width=\"0.4\">\n",
            t = xml_escape(title),
            s = xml_escape(subtitle),
            w = frame.map_w,
            mh = frame.map_h.round(),
        )?;
        if bounds.is_none() {
            writeln!(
                out,
                "<text x=\"{}\" y=\"{}\" font-size=\"14\" fill=\"#777\" \
                 text-anchor=\"middle\">No defects to show</text>",
                WIDTH / 2.0,
                HEADER + frame.map_h / 2.0
            )?;
        }
        Ok(SvgMapWriter {
            out,
            frame,
            key,
            counts: vec![
                0;
                match key {
                    MapKey::Coa => 3,
                    MapKey::Change => CHANGE_COLOURS.len(),
                }
            ],
            modules: 0,
            in_defects: false,
            transient: 0,
            line: String::with_capacity(512),
        })
    }

    /// Appends `ring` as an SVG points list to the line being built.
    fn points(&mut self, ring: &[LatLon]) {
        for (i, p) in ring.iter().enumerate() {
            let (x, y) = self.frame.px(*p);
            let sep = if i == 0 { "" } else { " " };
            let _ = write!(self.line, "{sep}{x:.1},{y:.1}");
        }
    }

    /// Draws one module of the layout (an open or closed ring). Modules come before defects.
    pub fn write_module(&mut self, ring: &[LatLon]) -> io::Result<()> {
        if self.in_defects {
            return Err(io::Error::other("modules must be drawn before defects"));
        }
        self.line.clear();
        self.line.push_str("<polygon points=\"");
        self.points(ring);
        self.line.push_str("\"/>\n");
        self.modules += 1;
        self.out.write_all(self.line.as_bytes())
    }

    /// Draws one defect: its polygon where that is big enough to see, else a dot, in the
    /// colour of its class of abnormality, with a tooltip; faded when its evidence (the
    /// `evidence_state` attribute) is `transient`.
    pub fn write_defect(&mut self, d: &DefectSummary) -> io::Result<()> {
        if !self.in_defects {
            self.out
                .write_all(b"</g>\n<g id=\"defects\" stroke=\"#333\" stroke-width=\"0.6\">\n")?;
            self.in_defects = true;
        }
        let state = d
            .attributes
            .get("evidence_state")
            .and_then(|v| v.as_str())
            .unwrap_or("");
        let (colour, faded) = match self.key {
            // The legend counts a transient defect apart from its CoA: it needs no crew.
            MapKey::Coa if state == "transient" => {
                self.transient += 1;
                (
                    coa_colour(d.coa),
                    " fill-opacity=\"0.18\" stroke-opacity=\"0.3\"",
                )
            }
            MapKey::Coa => {
                self.counts[d.coa.number() as usize - 1] += 1;
                (coa_colour(d.coa), "")
            }
            MapKey::Change => {
                let change = d
                    .attributes
                    .get("change")
                    .and_then(|v| v.as_str())
                    .and_then(crate::compare::Change::from_name);
                let k = crate::compare::Change::ALL
                    .iter()
                    .position(|c| Some(*c) == change)
                    .unwrap_or(CHANGE_COLOURS.len() - 1);
                self.counts[k] += 1;
                (CHANGE_COLOURS[k], "")
            }
        };
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in &d.polygon {
            let (x, y) = self.frame.px(*p);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        self.line.clear();
        if d.polygon.len() >= 3 && (x1 - x0).max(y1 - y0) >= 2.0 * DOT_R {
            let _ = write!(self.line, "<polygon fill=\"{colour}\"{faded} points=\"");
            self.points(&d.polygon);
            self.line.push_str("\">");
        } else {
            let (x, y) = self.frame.px(d.centroid);
            let _ = write!(
                self.line,
                "<circle fill=\"{colour}\"{faded} cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"{DOT_R}\">"
            );
        }
        let dt = d
            .delta_t_k
            .map(|t| format!(", ΔT {t:.1} K"))
            .unwrap_or_default();
        let _ = writeln!(
            self.line,
            "<title>{} · {} · CoA {}{dt} · {} sightings{}</title>{}",
            xml_escape(&d.id),
            d.class.name(),
            d.coa.number(),
            d.observation_count,
            if state.is_empty() {
                String::new()
            } else {
                format!(" · {}", xml_escape(state))
            },
            if self.line.starts_with("<polygon") {
                "</polygon>"
            } else {
                "</circle>"
            }
        );
        self.out.write_all(self.line.as_bytes())
    }

    /// Draws the legend, the scale bar and the north arrow, closes the picture and returns
    /// the writer and the defects drawn per legend entry (CoA 1, 2, 3 with transient ones
    /// left out, or each change).
    pub fn finish(mut self) -> io::Result<(W, Vec<u64>)> {
        let f = self.frame;
        let mut s = String::with_capacity(2048);
        s.push_str("</g>\n");
        // North arrow, top right of the map.
        let (ax, ay) = (MARGIN + f.map_w - 24.0, HEADER + 14.0);
        let _ = writeln!(
            s,
            "<g id=\"north-arrow\"><polygon points=\"{ax},{ay} {l},{b} {ax},{m} {r},{b}\" \
             fill=\"#222\"/><text x=\"{ax}\" y=\"{t}\" font-size=\"13\" font-weight=\"bold\" \
             text-anchor=\"middle\">N</text></g>",
            l = ax - 9.0,
            r = ax + 9.0,
            b = ay + 26.0,
            m = ay + 19.0,
            t = ay + 42.0,
        );
        // Legend and counts, below the map.
        let top = HEADER + f.map_h + 22.0;
        let _ = write!(s, "<g id=\"legend\" font-size=\"12\">");
        let entries: Vec<(&str, String)> = match self.key {
            MapKey::Coa => COAS
                .iter()
                .map(|c| (coa_colour(*c), coa_label(*c).to_string()))
                .collect(),
            MapKey::Change => crate::compare::Change::ALL
                .iter()
                .zip(CHANGE_COLOURS)
                .map(|(c, colour)| (colour, c.name().replace('_', " ")))
                .collect(),
        };
        let step = if entries.len() > 3 { 160.0 } else { 230.0 };
        for (i, (colour, label)) in entries.iter().enumerate() {
            let x = MARGIN + i as f64 * step;
            let _ = write!(
                s,
                "<circle cx=\"{cx}\" cy=\"{cy}\" r=\"6\" fill=\"{c}\" stroke=\"#333\" \
                 stroke-width=\"0.6\"/><text x=\"{tx}\" y=\"{ty}\">{label} ({n})</text>",
                cx = x + 6.0,
                cy = top - 4.0,
                c = colour,
                tx = x + 18.0,
                ty = top,
                label = xml_escape(label),
                n = self.counts[i],
            );
        }
        if self.modules > 0 {
            // Beside the CoA entries, or below the six changes.
            let (x, top) = if entries.len() > 3 {
                (MARGIN + 3.0 * 230.0, top + 18.0)
            } else {
                (MARGIN + 3.0 * 230.0, top)
            };
            let _ = write!(
                s,
                "<rect x=\"{x}\" y=\"{y}\" width=\"14\" height=\"10\" fill=\"#d5d9de\" \
                 stroke=\"#9aa3ad\"/><text x=\"{tx}\" y=\"{top}\">module ({n})</text>",
                y = top - 9.0,
                tx = x + 20.0,
                n = self.modules,
            );
        }
        if self.transient > 0 {
            let y = top + 18.0;
            let _ = write!(
                s,
                "<circle cx=\"{cx}\" cy=\"{cy}\" r=\"6\" fill=\"{c}\" fill-opacity=\"0.18\" \
                 stroke=\"#333\" stroke-opacity=\"0.3\" stroke-width=\"0.6\"/><text x=\"{tx}\" \
                 y=\"{y}\">faded: transient, looked at again and not re-seen ({n})</text>",
                cx = MARGIN + 6.0,
                cy = y - 4.0,
                c = coa_colour(ClassOfAbnormality::ThermalAbnormality),
                tx = MARGIN + 18.0,
                n = self.transient,
            );
        }
        s.push_str("</g>\n");
        // Scale bar, below the legend.
        let bar_m = scale_bar_m(f.scale, f.map_w / 4.0);
        let bar_px = bar_m * f.scale;
        let (bx, by) = (MARGIN, top + 40.0);
        let _ = writeln!(
            s,
            "<g id=\"scale-bar\" font-size=\"12\"><rect x=\"{bx}\" y=\"{y0}\" width=\"{half:.1}\" \
             height=\"6\" fill=\"#222\"/><rect x=\"{x1:.1}\" y=\"{y0}\" width=\"{half:.1}\" \
             height=\"6\" fill=\"#fff\" stroke=\"#222\"/><text x=\"{bx}\" y=\"{ty}\">0</text>\
             <text x=\"{x2:.1}\" y=\"{ty}\" text-anchor=\"middle\">{label}</text></g>",
            y0 = by - 6.0,
            half = bar_px / 2.0,
            x1 = bx + bar_px / 2.0,
            x2 = bx + bar_px,
            ty = by + 14.0,
            label = metres_label(bar_m),
        );
        s.push_str("</svg>\n");
        self.out.write_all(s.as_bytes())?;
        self.out.flush()?;
        Ok((self.out, self.counts))
    }

    /// The underlying writer (a streaming caller drains a buffer between elements).
    pub fn get_mut(&mut self) -> &mut W {
        &mut self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::destination;

    fn summary_at(lat: f64, lon: f64) -> DefectSummary {
        let mut d = crate::export::fixtures::defects()[0].clone();
        let c = LatLon::new(lat, lon);
        d.centroid = c;
        d.polygon = [45.0, 135.0, 225.0, 315.0]
            .iter()
            .map(|b| destination(c, *b, 0.5))
            .collect();
        d
    }

    #[test]
    fn scale_bars_are_round_and_fit() {
        assert_eq!(scale_bar_m(1.0, 240.0), 200.0);
        assert_eq!(scale_bar_m(10.0, 240.0), 20.0);
        assert_eq!(scale_bar_m(0.1, 240.0), 2000.0);
        assert_eq!(scale_bar_m(100.0, 240.0), 2.0);
        assert_eq!(scale_bar_m(3.0, 240.0), 50.0);
        for s in [0.013, 0.7, 2.9, 41.0] {
            let m = scale_bar_m(s, 240.0);
            assert!(m * s <= 240.0 && m * s > 240.0 / 5.0, "{s}: {m}");
        }
        assert_eq!(metres_label(2000.0), "2 km");
        assert_eq!(metres_label(50.0), "50 m");
    }

    #[test]
    fn north_is_up_and_east_is_right() {
        let f = Frame::new(Some(MapBounds {
            min_lat: 49.41,
            min_lon: 26.98,
            max_lat: 49.412,
            max_lon: 26.983,
        }));
        let (x0, y0) = f.px(LatLon::new(49.411, 26.981));
        let (x1, y1) = f.px(LatLon::new(49.4115, 26.9815));
        assert!(x1 > x0 && y1 < y0);
        // 1 m east is `scale` pixels.
        let east = LatLon::new(
            49.411,
            26.981 + 1.0 / (M_PER_DEG * 49.411f64.to_radians().cos()),
        );
        let (xe, _) = f.px(east);
        assert!((xe - x0 - f.scale).abs() < 1e-3 * f.scale);
        // Every corner of the bounds is inside the map area.
        for p in [LatLon::new(49.41, 26.98), LatLon::new(49.412, 26.983)] {
            let (x, y) = f.px(p);
            assert!((MARGIN..=MARGIN + f.map_w).contains(&x), "{x}");
            assert!((HEADER..=HEADER + f.map_h).contains(&y), "{y}");
        }
    }

    #[test]
    fn a_map_counts_and_colours_every_defect() {
        let defects: Vec<DefectSummary> = (0..7)
            .map(|i| {
                let mut d = summary_at(49.41 + i as f64 * 1e-4, 26.98);
                d.coa = COAS[i % 3];
                d.id = format!("d<{i}>");
                d
            })
            .collect();
        let b = MapBounds {
            min_lat: 49.41,
            min_lon: 26.98,
            max_lat: 49.4106,
            max_lon: 26.98,
        };
        let mut w = SvgMapWriter::new(Vec::new(), "PV & plant", "sub", Some(b)).unwrap();
        w.write_module(&[
            LatLon::new(49.41, 26.98),
            LatLon::new(49.41, 26.98001),
            LatLon::new(49.41001, 26.98001),
        ])
        .unwrap();
        for d in &defects {
            w.write_defect(d).unwrap();
        }
        let (out, counts) = w.finish().unwrap();
        assert_eq!(counts, [3, 2, 2]);
        let svg = String::from_utf8(out).unwrap();
        let drawn = svg.matches("<title>d&lt;").count();
        assert_eq!(drawn, 7);
        assert!(svg.contains("PV &amp; plant"));
        assert!(svg.contains("CoA 3 · safety relevant (2)"));
        assert!(svg.contains("module (1)"));
        assert!(svg.contains("id=\"north-arrow\"") && svg.contains("id=\"scale-bar\""));
        assert_eq!(
            svg.matches(coa_colour(ClassOfAbnormality::SafetyRelevant))
                .count(),
            3
        );
        assert!(svg.trim_end().ends_with("</svg>"));
    }

    #[test]
    fn transient_defects_are_drawn_faded_and_counted_apart() {
        let mut w = SvgMapWriter::new(Vec::new(), "p", "sub", None).unwrap();
        for (i, state) in ["confirmed", "transient", "transient", "probable"]
            .iter()
            .enumerate()
        {
            let mut d = summary_at(49.41 + i as f64 * 1e-4, 26.98);
            d.coa = ClassOfAbnormality::ThermalAbnormality;
            d.attributes
                .insert("evidence_state".into(), serde_json::json!(state));
            w.write_defect(&d).unwrap();
        }
        let (out, counts) = w.finish().unwrap();
        assert_eq!(counts, [0, 2, 0], "the two transient ones need no crew");
        let svg = String::from_utf8(out).unwrap();
        // Two faded defects and the faded legend entry.
        assert_eq!(svg.matches("fill-opacity=\"0.18\"").count(), 3, "{svg}");
        assert!(svg.contains("not re-seen (2)"));
        assert!(svg.contains("· transient</title>"));
    }

    #[test]
    fn modules_after_defects_are_refused() {
        let mut w = SvgMapWriter::new(Vec::new(), "t", "s", None).unwrap();
        w.write_defect(&summary_at(49.41, 26.98)).unwrap();
        assert!(w.write_module(&[LatLon::new(49.41, 26.98)]).is_err());
    }

    #[test]
    fn an_empty_site_still_draws_a_legend() {
        let (out, counts) = SvgMapWriter::new(Vec::new(), "t", "s", None)
            .unwrap()
            .finish()
            .unwrap();
        let svg = String::from_utf8(out).unwrap();
        assert_eq!(counts, [0, 0, 0]);
        assert!(svg.contains("No defects to show") && svg.contains("(0)"));
    }

    #[test]
    fn a_comparison_map_colours_and_counts_by_change() {
        let b = MapBounds {
            min_lat: 49.4,
            min_lon: 26.98,
            max_lat: 49.401,
            max_lon: 26.981,
        };
        let mut w = SvgMapWriter::keyed(Vec::new(), "t", "s", Some(b), MapKey::Change).unwrap();
        for change in ["new", "resolved", "new", "not_covered"] {
            let mut d = summary_at(49.4005, 26.9805);
            d.attributes
                .insert("change".into(), serde_json::json!(change));
            w.write_defect(&d).unwrap();
        }
        let (out, counts) = w.finish().unwrap();
        assert_eq!(counts, [2, 0, 0, 0, 1, 1]);
        let svg = String::from_utf8(out).unwrap();
        assert!(
            svg.contains("not covered (1)") && svg.contains("new (2)"),
            "{svg}"
        );
        assert!(svg.contains(CHANGE_COLOURS[4]));
    }
}
