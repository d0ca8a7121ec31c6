//! # pvfleet-report
//!
//! The inspection report as a PDF (docs/INSPECTIONS.md): a cover with the site, the
//! period, the capture conditions and their validity; the summary by class and class of
//! abnormality with affected kW; the map (pvfleet's own SVG map, embedded as vectors); a
//! table of every CoA 2–3 defect with its module, inverter and string; and the comparison
//! with the previous inspection. Pure: an [`InspectionReport`] in, PDF bytes out, made with
//! krilla (+ krilla-svg for the map) and the DejaVu Sans fonts embedded in the binary
//! (`fonts/`, with their licence), so nothing is fetched and no browser is needed.

use krilla::color::rgb;
use krilla::geom::{PathBuilder, Point, Size, Transform};
use krilla::num::NormalizedF32;
use krilla::page::PageSettings;
use krilla::paint::{Fill, Stroke};
use krilla::surface::Surface;
use krilla::text::{Font, TextDirection};
use krilla::Document;
use krilla_svg::{SurfaceExt, SvgSettings};
use std::sync::Arc;

static REGULAR: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");
static BOLD: &[u8] = include_bytes!("../fonts/DejaVuSans-Bold.ttf");

/// A4 portrait, points.
const PAGE_W: f32 = 595.0;
const PAGE_H: f32 = 842.0;
const MARGIN: f32 = 48.0;

/// What the report shows (formatted by the caller, in the words it wants printed).
#[derive(Debug, Clone, Default)]
pub struct InspectionReport {
    /// The site's name and id, e.g. `Plant 8 (PV-PLANT-08)`.
    pub site: String,
    /// The inspection's name and id.
    pub inspection: String,
    /// `label: value` lines of the cover (period, flights, UAVs, coverage, …).
    pub facts: Vec<(String, String)>,
    /// The inspection's validity, e.g. `valid`, and why not (one line each).
    pub validity: (String, Vec<String>),
    /// `label: value` lines of the capture conditions.
    pub conditions: Vec<(String, String)>,
    /// The summary by class: one row per class.
    pub summary: Vec<SummaryRow>,
    /// The map as an SVG document (pvfleet's `map.svg`); none: no map page.
    pub map_svg: Option<String>,
    /// The map of the comparison (defects coloured by change); none: no such page.
    pub comparison_map_svg: Option<String>,
    /// Every CoA 2–3 defect, worst first.
    pub defects: Vec<DefectRow>,
    /// A line under the defect table's title (what it leaves out), or empty.
    pub defects_note: String,
    /// The comparison with the previous inspection: its name and `(change, count)` rows.
    pub comparison: Option<(String, Vec<(String, i64)>)>,
    /// The footer: who made it and when.
    pub footer: String,
}

/// One class's row of the summary.
#[derive(Debug, Clone, PartialEq)]
pub struct SummaryRow {
    /// The class.
    pub class: String,
    /// Defects of CoA 1, 2, 3.
    pub by_coa: [i64; 3],
    /// Estimated affected power, kW.
    pub affected_kw: f64,
}

/// One CoA 2–3 defect of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectRow {
    /// Its id.
    pub id: String,
    /// Its module, or empty.
    pub module: String,
    /// Its inverter / string, or empty.
    pub inverter_string: String,
    /// Its class.
    pub class: String,
    /// Its ΔT, K, formatted, or empty.
    pub delta_t: String,
    /// Its CoA, 2 or 3.
    pub coa: u8,
    /// Its evidence state.
    pub evidence: String,
    /// A link to its thumbnail, or empty.
    pub link: String,
}

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The map is not an SVG document usvg reads.
    #[error("the map is not a readable SVG: {0}")]
    Map(String),
    /// The PDF writer refused.
    #[error("writing the PDF: {0}")]
    Pdf(String),
}

struct Fonts {
    regular: Font,
    bold: Font,
}

/// How the maps' SVG is read: with the embedded fonts as its sans-serif.
fn svg_options() -> usvg::Options<'static> {
    let mut db = usvg::fontdb::Database::new();
    db.load_font_data(REGULAR.to_vec());
    db.load_font_data(BOLD.to_vec());
    db.set_sans_serif_family("DejaVu Sans");
    usvg::Options {
        fontdb: Arc::new(db),
        ..Default::default()
    }
}

fn fonts() -> Fonts {
    let load = |data: &'static [u8]| {
        Font::new(Arc::new(data.to_vec()).into(), 0).expect("the embedded DejaVu font reads")
    };
    Fonts {
        regular: load(REGULAR),
        bold: load(BOLD),
    }
}

fn colour(r: u8, g: u8, b: u8) -> Fill {
    Fill {
        paint: rgb::Color::new(r, g, b).into(),
        opacity: NormalizedF32::ONE,
        rule: Default::default(),
    }
}

/// The colour of a CoA, as the map draws it.
fn coa_colour(coa: u8) -> (u8, u8, u8) {
    match coa {
        3 => (200, 30, 30),
        2 => (230, 140, 0),
        _ => (40, 150, 60),
    }
}

/// At most as many characters of `s` as a column of `width` points holds at `size` (an
/// ellipsis when cut): DejaVu Sans's digits and most letters are at most about 0.62 em.
fn fit(s: &str, width: f32, size: f32) -> String {
    let chars = ((width / (0.62 * size)).floor() as usize).max(1);
    if s.chars().count() <= chars {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(chars.saturating_sub(1)).collect();
        t.push('…');
        t
    }
}

/// An RGB colour.
type Rgb = (u8, u8, u8);

/// A table row: its cells, and the colour of the square before it (if any).
type Row = (Vec<String>, Option<Rgb>);

/// A page being written, top-down: `y` is the next baseline from the top.
struct Writer {
    pages: Vec<Vec<Op>>,
    y: f32,
}

/// One drawing operation, replayed onto the page's surface at the end (krilla's surface
/// borrows its page, so pages are recorded first).
enum Op {
    Text {
        x: f32,
        y: f32,
        size: f32,
        bold: bool,
        fill: (u8, u8, u8),
        text: String,
    },
    Line {
        x0: f32,
        y0: f32,
        x1: f32,
        y1: f32,
        width: f32,
        grey: u8,
    },
    Rect {
        x: f32,
        y: f32,
        w: f32,
        h: f32,
        fill: (u8, u8, u8),
    },
    Svg {
        tree: Box<usvg::Tree>,
        x: f32,
        y: f32,
        w: f32,
        h: f32,
    },
}

impl Writer {
    fn new() -> Self {
        Writer {
            pages: vec![Vec::new()],
            y: MARGIN,
        }
    }

    fn page(&mut self) -> &mut Vec<Op> {
        self.pages.last_mut().expect("a page")
    }

    fn new_page(&mut self) {
        self.pages.push(Vec::new());
        self.y = MARGIN;
    }

    /// A new page unless `h` more points fit on this one.
    fn room(&mut self, h: f32) {
        if self.y + h > PAGE_H - MARGIN - 20.0 {
            self.new_page();
        }
    }

    fn text(&mut self, x: f32, size: f32, bold: bool, fill: (u8, u8, u8), text: &str) {
        let y = self.y;
        self.page().push(Op::Text {
            x,
            y,
            size,
            bold,
            fill,
            text: text.to_string(),
        });
    }

    fn heading(&mut self, text: &str) {
        self.room(40.0);
        self.y += 22.0;
        self.text(MARGIN, 14.0, true, (20, 40, 80), text);
        self.y += 6.0;
        let y = self.y;
        self.page().push(Op::Line {
            x0: MARGIN,
            y0: y,
            x1: PAGE_W - MARGIN,
            y1: y,
            width: 0.6,
            grey: 120,
        });
        self.y += 14.0;
    }

    fn facts(&mut self, rows: &[(String, String)]) {
        for (k, v) in rows {
            self.room(15.0);
            self.text(MARGIN, 10.0, true, (60, 60, 60), &fit(k, 175.0, 10.0));
            self.text(
                MARGIN + 180.0,
                10.0,
                false,
                (20, 20, 20),
                &fit(v, PAGE_W - 2.0 * MARGIN - 180.0, 10.0),
            );
            self.y += 15.0;
        }
    }

    /// A table: column `(title, width)`s and rows of cells; a header row on every page it
    /// spans, light bands every other row, and `mark` a coloured square before a row.
    fn table(&mut self, cols: &[(&str, f32)], rows: &[Row]) {
        let size = 7.5;
        let header = |w: &mut Writer| {
            w.room(30.0);
            let mut x = MARGIN;
            let y = w.y - 9.5;
            w.page().push(Op::Rect {
                x: MARGIN,
                y,
                w: PAGE_W - 2.0 * MARGIN,
                h: 13.0,
                fill: (225, 230, 240),
            });
            for (title, width) in cols {
                w.text(
                    x + 2.0,
                    size,
                    true,
                    (20, 20, 40),
                    &fit(title, *width - 4.0, size),
                );
                x += width;
            }
            w.y += 14.0;
        };
        header(self);
        for (k, (cells, mark)) in rows.iter().enumerate() {
            if self.y + 12.0 > PAGE_H - MARGIN - 20.0 {
                self.new_page();
                header(self);
            }
            if k % 2 == 1 {
                let y = self.y - 9.0;
                self.page().push(Op::Rect {
                    x: MARGIN,
                    y,
                    w: PAGE_W - 2.0 * MARGIN,
                    h: 12.0,
                    fill: (245, 246, 250),
                });
            }
            let mut x = MARGIN;
            for (i, ((_, width), cell)) in cols.iter().zip(cells).enumerate() {
                let mut at = x + 2.0;
                if i == 0 {
                    if let Some(c) = mark {
                        let y = self.y - 7.0;
                        self.page().push(Op::Rect {
                            x: at,
                            y,
                            w: 6.0,
                            h: 6.0,
                            fill: *c,
                        });
                        at += 9.0;
                    }
                }
                self.text(
                    at,
                    size,
                    false,
                    (20, 20, 20),
                    &fit(cell, *width - (at - x) - 2.0, size),
                );
                x += width;
            }
            self.y += 12.0;
        }
    }
}

/// A report made.
#[derive(Debug, Clone)]
pub struct Pdf {
    /// The document.
    pub bytes: Vec<u8>,
    /// Its pages.
    pub pages: usize,
}

/// Makes the PDF.
pub fn render(r: &InspectionReport) -> Result<Pdf, ReportError> {
    let fonts = fonts();
    let mut w = Writer::new();

    // The cover.
    w.y += 30.0;
    w.text(
        MARGIN,
        22.0,
        true,
        (20, 40, 80),
        "Thermographic inspection report",
    );
    w.y += 30.0;
    w.text(
        MARGIN,
        14.0,
        false,
        (20, 20, 20),
        &fit(&r.site, PAGE_W - 2.0 * MARGIN, 14.0),
    );
    w.y += 20.0;
    w.text(
        MARGIN,
        12.0,
        false,
        (60, 60, 60),
        &fit(&r.inspection, PAGE_W - 2.0 * MARGIN, 12.0),
    );
    w.y += 10.0;
    w.heading("The inspection");
    w.facts(&r.facts);
    w.heading("Capture conditions and validity (IEC TS 62446-3)");
    let (validity, reasons) = &r.validity;
    let tone = match validity.as_str() {
        "valid" => (40, 150, 60),
        "marginal" => (230, 140, 0),
        "invalid" => (200, 30, 30),
        _ => (90, 90, 90),
    };
    w.text(MARGIN, 11.0, true, tone, &format!("Validity: {validity}"));
    w.y += 16.0;
    for reason in reasons {
        w.room(14.0);
        w.text(
            MARGIN + 10.0,
            9.5,
            false,
            (60, 60, 60),
            &fit(&format!("• {reason}"), PAGE_W - 2.0 * MARGIN - 10.0, 9.5),
        );
        w.y += 13.0;
    }
    w.facts(&r.conditions);

    // The summary by class and CoA.
    w.heading("Summary by class and class of abnormality (CoA)");
    let mut rows: Vec<Row> = r
        .summary
        .iter()
        .map(|s| {
            (
                vec![
                    s.class.clone(),
                    s.by_coa[0].to_string(),
                    s.by_coa[1].to_string(),
                    s.by_coa[2].to_string(),
                    s.by_coa.iter().sum::<i64>().to_string(),
                    format!("{:.2}", s.affected_kw),
                ],
                None,
            )
        })
        .collect();
    let total = |i: usize| r.summary.iter().map(|s| s.by_coa[i]).sum::<i64>();
    rows.push((
        vec![
            "all classes".into(),
            total(0).to_string(),
            total(1).to_string(),
            total(2).to_string(),
            (total(0) + total(1) + total(2)).to_string(),
            format!(
                "{:.2}",
                r.summary.iter().map(|s| s.affected_kw).sum::<f64>()
            ),
        ],
        None,
    ));
    w.table(
        &[
            ("class", 170.0),
            ("CoA 1", 58.0),
            ("CoA 2", 58.0),
            ("CoA 3", 58.0),
            ("defects", 65.0),
            ("affected kW", 90.0),
        ],
        &rows,
    );

    if let Some((previous, changes)) = &r.comparison {
        w.heading(&format!(
            "Compared with the previous inspection: {previous}"
        ));
        let rows: Vec<_> = changes
            .iter()
            .map(|(c, n)| (vec![c.clone(), n.to_string()], None))
            .collect();
        w.table(&[("change", 200.0), ("defects", 80.0)], &rows);
    }

    // The maps, each on a page of its own.
    let maps = [
        (r.map_svg.as_ref(), "Map of the defects by CoA".to_string()),
        (
            r.comparison_map_svg.as_ref(),
            match &r.comparison {
                Some((previous, _)) => format!("What became of each defect since {previous}"),
                None => "What became of each defect".to_string(),
            },
        ),
    ];
    for (svg, title) in maps {
        let Some(svg) = svg else { continue };
        let tree = usvg::Tree::from_data(svg.as_bytes(), &svg_options())
            .map_err(|e| ReportError::Map(e.to_string()))?;
        w.new_page();
        w.heading(&title);
        let (tw, th) = (tree.size().width(), tree.size().height());
        let avail_w = PAGE_W - 2.0 * MARGIN;
        let avail_h = PAGE_H - w.y - MARGIN - 20.0;
        let scale = (avail_w / tw).min(avail_h / th);
        let y = w.y;
        w.page().push(Op::Svg {
            tree: Box::new(tree),
            x: MARGIN,
            y,
            w: tw * scale,
            h: th * scale,
        });
        w.y += th * scale + 10.0;
    }

    // Every CoA 2–3 defect.
    w.new_page();
    w.heading(&format!(
        "Defects of CoA 2 and 3 ({} listed, worst first)",
        r.defects.len()
    ));
    if !r.defects_note.is_empty() {
        w.text(
            MARGIN,
            8.5,
            false,
            (80, 80, 80),
            &fit(&r.defects_note, PAGE_W - 2.0 * MARGIN, 8.5),
        );
        w.y += 16.0;
    }
    let rows: Vec<_> = r
        .defects
        .iter()
        .map(|d| {
            (
                vec![
                    d.id.clone(),
                    d.module.clone(),
                    d.inverter_string.clone(),
                    d.class.clone(),
                    d.delta_t.clone(),
                    d.coa.to_string(),
                    d.evidence.clone(),
                    d.link.clone(),
                ],
                Some(coa_colour(d.coa)),
            )
        })
        .collect();
    w.table(
        &[
            ("defect", 96.0),
            ("module", 100.0),
            ("inv. / str.", 48.0),
            ("class", 70.0),
            ("ΔT K", 28.0),
            ("CoA", 22.0),
            ("evidence", 52.0),
            ("thumbnail", 83.0),
        ],
        &rows,
    );
    if r.defects.is_empty() {
        w.text(
            MARGIN,
            10.0,
            false,
            (60, 60, 60),
            "No defect of CoA 2 or 3 was seen.",
        );
    }

    // Replay the pages onto the document, with a footer.
    let mut doc = Document::new();
    let n = w.pages.len();
    for (k, ops) in w.pages.iter().enumerate() {
        let settings = PageSettings::from_wh(PAGE_W, PAGE_H)
            .ok_or_else(|| ReportError::Pdf("bad page size".into()))?;
        let mut page = doc.start_page_with(settings);
        let mut s = page.surface();
        for op in ops {
            draw(&mut s, &fonts, op);
        }
        draw(
            &mut s,
            &fonts,
            &Op::Text {
                x: MARGIN,
                y: PAGE_H - 28.0,
                size: 7.5,
                bold: false,
                fill: (110, 110, 110),
                text: fit(
                    &format!("{} · page {} of {n}", r.footer, k + 1),
                    PAGE_W - 2.0 * MARGIN,
                    7.5,
                ),
            },
        );
        s.finish();
        page.finish();
    }
    let bytes = doc
        .finish()
        .map_err(|e| ReportError::Pdf(format!("{e:?}")))?;
    Ok(Pdf { bytes, pages: n })
}

fn draw(s: &mut Surface<'_>, fonts: &Fonts, op: &Op) {
    match op {
        Op::Text {
            x,
            y,
            size,
            bold,
            fill,
            text,
        } => {
            s.set_stroke(None);
            s.set_fill(Some(colour(fill.0, fill.1, fill.2)));
            let font = if *bold { &fonts.bold } else { &fonts.regular };
            s.draw_text(
                Point::from_xy(*x, *y),
                font.clone(),
                *size,
                text,
                false,
                TextDirection::Auto,
            );
        }
        Op::Line {
            x0,
            y0,
            x1,
            y1,
            width,
            grey,
        } => {
            let mut pb = PathBuilder::new();
            pb.move_to(*x0, *y0);
            pb.line_to(*x1, *y1);
            if let Some(path) = pb.finish() {
                s.set_fill(None);
                s.set_stroke(Some(Stroke {
                    paint: rgb::Color::new(*grey, *grey, *grey).into(),
                    width: *width,
                    ..Default::default()
                }));
                s.draw_path(&path);
            }
        }
        Op::Rect { x, y, w, h, fill } => {
            let mut pb = PathBuilder::new();
            pb.move_to(*x, *y);
            pb.line_to(x + w, *y);
            pb.line_to(x + w, y + h);
            pb.line_to(*x, y + h);
            pb.close();
            if let Some(path) = pb.finish() {
                s.set_stroke(None);
                s.set_fill(Some(colour(fill.0, fill.1, fill.2)));
                s.draw_path(&path);
            }
        }
        Op::Svg { tree, x, y, w, h } => {
            if let Some(size) = Size::from_wh(*w, *h) {
                s.push_transform(&Transform::from_translate(*x, *y));
                s.draw_svg(tree, size, SvgSettings::default());
                s.pop();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(defects: usize) -> InspectionReport {
        InspectionReport {
            site: "Plant 8 (PV-PLANT-08)".into(),
            inspection: "Summer 2026 (2026-summer)".into(),
            facts: vec![("Flights".into(), "3 (2 UAVs)".into())],
            validity: ("marginal".into(), vec!["irradiance 650 W/m² below 700 W/m²".into()]),
            conditions: vec![("Irradiance".into(), "650–880 W/m²".into())],
            summary: vec![SummaryRow {
                class: "hotspot_single".into(),
                by_coa: [1, 7, 2],
                affected_kw: 1.25,
            }],
            map_svg: Some(
                "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"200\" height=\"100\"><circle cx=\"50\" cy=\"50\" r=\"20\" fill=\"orange\"/><text x=\"90\" y=\"50\" font-family=\"sans-serif\">legend</text></svg>".into(),
            ),
            defects: (0..defects)
                .map(|i| DefectRow {
                    id: format!("D{i:016x}"),
                    module: format!("M{i}"),
                    inverter_string: "INV-1 / 3".into(),
                    class: "hotspot_single".into(),
                    delta_t: "27.3".into(),
                    coa: if i % 3 == 0 { 3 } else { 2 },
                    evidence: "confirmed".into(),
                    link: "s3://media/x.jpg".into(),
                })
                .collect(),
            comparison: Some(("Spring 2026".into(), vec![("new".into(), 4), ("resolved".into(), 1)])),
            comparison_map_svg: None,
            defects_note: String::new(),
            footer: "made by pvfleet".into(),
        }
    }

    #[test]
    fn a_report_is_a_pdf_with_a_page_per_part() {
        let pdf = render(&sample(3)).unwrap();
        assert!(pdf.bytes.starts_with(b"%PDF-"));
        // Cover and summary, map, defects: three pages.
        assert_eq!(pdf.pages, 3);
        let mut no_map = sample(3);
        no_map.map_svg = None;
        assert_eq!(render(&no_map).unwrap().pages, 2);
    }

    #[test]
    fn long_tables_run_over_pages() {
        let few = render(&sample(10)).unwrap().pages;
        let many = render(&sample(200)).unwrap().pages;
        // About 55 rows a page.
        assert!(many >= few + 3, "{many} vs {few}");
    }

    #[test]
    fn a_map_that_is_not_svg_is_refused() {
        let mut r = sample(1);
        r.map_svg = Some("not svg".into());
        assert!(matches!(render(&r), Err(ReportError::Map(_))));
    }

    #[test]
    fn text_is_cut_to_its_column() {
        assert_eq!(fit("short", 100.0, 10.0), "short");
        let cut = fit("a very long defect class name indeed", 50.0, 10.0);
        assert!(cut.ends_with('…') && cut.chars().count() <= 9, "{cut}");
    }
}
