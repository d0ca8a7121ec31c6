//! KML 2.2 for Google Earth: a Document with one Style per severity and one Placemark per
//! defect (a Point and the Polygon in a MultiGeometry, ExtendedData with every exported
//! field, a description that links the media), streamed.
//!
//! Elements are written through the georust `kml` crate, which escapes text; the order of a
//! Placemark's children follows the OGC KML 2.2 schema (name, description, styleUrl,
//! ExtendedData, geometry). Media links become HTML links in the description only for
//! `http`, `https`, `gs` and `s3` URLs; anything else (`javascript:` above all) is shown as
//! text.

use super::{for_each_field, push_escaped, round_deg, xml_escape, Field};
use crate::geodesy::LatLon;
use crate::merge::DefectSummary;
use crate::taxonomy::ClassOfAbnormality;
use kml::types::{Element, LineStyle, PolyStyle, Style};
use kml::{Kml, KmlWriter};
use serde_json::Value;
use std::collections::HashMap;
use std::fmt::Write as _;
use std::io::{self, Write};

/// Errors while writing KML.
#[derive(Debug, thiserror::Error)]
pub enum KmlError {
    /// The underlying writer failed.
    #[error("while writing KML: {0}")]
    Io(#[from] io::Error),
    /// The kml crate refused an element.
    #[error("while writing KML: {0}")]
    Kml(#[from] kml::Error),
}

/// Writes a KML document one Placemark at a time.
pub struct KmlDocWriter<W: Write> {
    out: W,
    count: u64,
    /// One Placemark's text, reused.
    buf: String,
}

/// KML colours are aabbggrr.
fn style_colour(coa: ClassOfAbnormality) -> (&'static str, &'static str) {
    match coa {
        ClassOfAbnormality::NoAbnormality => ("ff00c000", "6600c000"),
        ClassOfAbnormality::ThermalAbnormality => ("ff00a5ff", "6600a5ff"),
        ClassOfAbnormality::SafetyRelevant => ("ff0000ff", "800000ff"),
    }
}

fn style_id(coa: ClassOfAbnormality) -> String {
    format!("coa{}", coa.number())
}

/// Whether a media link may become a clickable link.
pub fn is_linkable(url: &str) -> bool {
    let lower = url.trim().to_ascii_lowercase();
    ["http://", "https://", "gs://", "s3://"]
        .iter()
        .any(|s| lower.starts_with(s))
        && !url.chars().any(|c| c.is_control() || c.is_whitespace())
}

fn plural(n: u32, what: &str) -> String {
    if n == 1 {
        format!("1 {what}")
    } else {
        format!("{n} {what}s")
    }
}

/// The description: an HTML fragment (escaped again by the XML writer, as KML requires).
fn description(d: &DefectSummary) -> String {
    let mut h = format!(
        "<b>{}</b> ({}), severity {} (CoA {})<br/>confidence max {:.2}, mean {:.2}; {}, {}, {}",
        xml_escape(d.class.name()),
        xml_escape(&d.label),
        d.coa.severity(),
        d.coa.number(),
        d.conf_max,
        d.conf_mean,
        plural(d.observation_count, "observation"),
        plural(d.flight_count, "flight"),
        plural(d.uav_count, "UAV"),
    );
    if let Some(t) = d.temp_peak_c {
        h.push_str(&format!("<br/>peak {t:.1} °C"));
    }
    if let Some(t) = d.delta_t_k {
        h.push_str(&format!(", ΔT {t:.1} K"));
    }
    if let Some(m) = &d.media {
        for (name, url) in [("RGB", &m.rgb), ("TIFF", &m.tiff)] {
            if let Some(url) = url {
                if is_linkable(url) {
                    h.push_str(&format!(
                        "<br/><a href=\"{}\">{name}</a>",
                        xml_escape(url.trim())
                    ));
                } else {
                    h.push_str(&format!("<br/>{name}: {}", xml_escape(url)));
                }
            }
        }
    }
    h
}

fn text_el(name: &str, content: String) -> Element {
    Element {
        name: name.to_string(),
        attrs: HashMap::new(),
        content: Some(content),
        children: Vec::new(),
    }
}

fn push_coord(out: &mut String, p: LatLon) {
    let _ = write!(out, "{},{},0", round_deg(p.lon_deg), round_deg(p.lat_deg));
}

/// Writes one Placemark into `out`, directly: children in the schema's order (name,
/// description, styleUrl, ExtendedData, geometry); defaults (extrude, tessellate,
/// altitudeMode) left out. Going through the `kml` crate's element tree made the export
/// slower than ogr2ogr (docs/BENCHMARKS.md).
fn placemark(out: &mut String, d: &DefectSummary) {
    out.push_str("<Placemark id=\"");
    push_escaped(out, &d.id);
    out.push_str("\"><name>");
    push_escaped(out, d.class.name());
    out.push(' ');
    push_escaped(out, &d.id);
    out.push_str("</name><description>");
    push_escaped(out, &description(d));
    let _ = write!(
        out,
        "</description><styleUrl>#{}</styleUrl><ExtendedData>",
        style_id(d.coa)
    );
    for_each_field(d, |k, v| {
        out.push_str("<Data name=\"");
        push_escaped(out, k);
        out.push_str("\"><value>");
        match v {
            Field::Str(s) => push_escaped(out, s),
            Field::Text(s) => push_escaped(out, &s),
            // As serde_json writes numbers (shortest round trip; whole floats keep ".0").
            Field::Num(x) => {
                if let Some(n) = serde_json::Number::from_f64(x) {
                    let _ = write!(out, "{n}");
                }
            }
            Field::Int(n) => {
                let _ = write!(out, "{n}");
            }
            Field::Null | Field::Json(Value::Null) => {}
            Field::Json(Value::String(s)) => push_escaped(out, &s),
            Field::Json(other) => push_escaped(out, &other.to_string()),
        }
        out.push_str("</value></Data>");
    });
    out.push_str("</ExtendedData><MultiGeometry><Point><coordinates>");
    push_coord(out, d.centroid);
    out.push_str("</coordinates></Point><Polygon><outerBoundaryIs><LinearRing><coordinates>");
    for (i, p) in d.polygon.iter().chain(d.polygon.first()).enumerate() {
        if i > 0 {
            out.push(' ');
        }
        push_coord(out, *p);
    }
    out.push_str(
        "</coordinates></LinearRing></outerBoundaryIs></Polygon></MultiGeometry></Placemark>\n",
    );
}

impl<W: Write> KmlDocWriter<W> {
    /// Starts a document named `name`, with the three severity styles.
    pub fn new(mut out: W, name: &str) -> Result<Self, KmlError> {
        out.write_all(
            b"<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<kml xmlns=\"http://www.opengis.net/kml/2.2\"><Document>",
        )?;
        {
            let mut w = KmlWriter::<_, f64>::from_writer(&mut out);
            w.write(&Kml::Element(text_el("name", name.to_string())))?;
            for coa in [
                ClassOfAbnormality::NoAbnormality,
                ClassOfAbnormality::ThermalAbnormality,
                ClassOfAbnormality::SafetyRelevant,
            ] {
                let (line, fill) = style_colour(coa);
                w.write(&Kml::Style(Style {
                    id: Some(style_id(coa)),
                    line: Some(LineStyle {
                        color: line.into(),
                        width: 2.0,
                        ..Default::default()
                    }),
                    poly: Some(PolyStyle {
                        color: fill.into(),
                        ..Default::default()
                    }),
                    ..Default::default()
                }))?;
            }
        }
        out.write_all(b"\n")?;
        Ok(Self {
            out,
            count: 0,
            buf: String::with_capacity(4096),
        })
    }

    /// Writes one defect as a Placemark.
    pub fn write(&mut self, d: &DefectSummary) -> Result<(), KmlError> {
        self.buf.clear();
        placemark(&mut self.buf, d);
        self.out.write_all(self.buf.as_bytes())?;
        self.count += 1;
        Ok(())
    }

    /// The underlying writer (a streaming caller drains a buffer between Placemarks).
    pub fn get_mut(&mut self) -> &mut W {
        &mut self.out
    }

    /// Closes the document; returns the writer and the number of Placemarks written.
    pub fn finish(mut self) -> Result<(W, u64), KmlError> {
        self.out.write_all(b"</Document></kml>\n")?;
        self.out.flush()?;
        Ok((self.out, self.count))
    }
}

/// A KML document holding one NetworkLink that Google Earth reloads every `refresh_s`
/// seconds (and when the user asks), so a site's defects stay live on the globe. `href` is
/// the absolute URL of the defects document (KMZ or KML) to load.
pub fn network_link(name: &str, href: &str, refresh_s: u32) -> String {
    format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n\
         <kml xmlns=\"http://www.opengis.net/kml/2.2\"><Document><name>{name}</name>\
         <NetworkLink><name>{name}</name><open>1</open><refreshVisibility>0</refreshVisibility>\
         <flyToView>0</flyToView><Link><href>{href}</href><refreshMode>onInterval</refreshMode>\
         <refreshInterval>{refresh_s}</refreshInterval></Link></NetworkLink></Document></kml>\n",
        name = xml_escape(name),
        href = xml_escape(href),
    )
}

/// Writes every defect of an iterator as one KML document; returns the count.
pub fn write_kml<'a, W: Write>(
    out: W,
    name: &str,
    defects: impl IntoIterator<Item = &'a DefectSummary>,
) -> Result<u64, KmlError> {
    let mut w = KmlDocWriter::new(out, name)?;
    for d in defects {
        w.write(d)?;
    }
    Ok(w.finish()?.1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::{fixtures, properties};
    use kml::types::{Geometry, Placemark};

    fn render() -> String {
        let mut out = Vec::new();
        write_kml(&mut out, "PV-PLANT-08 defects", &fixtures::defects()).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn golden_file() {
        crate::testutil::assert_golden("defects.kml", &render());
    }

    fn placemarks(k: &Kml) -> Vec<Placemark> {
        match k {
            Kml::KmlDocument(d) => d.elements.iter().flat_map(placemarks).collect(),
            Kml::Document { elements, .. } => elements.iter().flat_map(placemarks).collect(),
            Kml::Folder(f) => f.elements.iter().flat_map(placemarks).collect(),
            Kml::Placemark(p) => vec![p.clone()],
            _ => vec![],
        }
    }

    #[test]
    fn reads_back_with_the_kml_crate() {
        let text = render();
        let doc: Kml = text.parse().expect("the kml crate parses our output");
        let pms = placemarks(&doc);
        assert_eq!(pms.len(), 3);
        let defects = fixtures::defects();
        for (pm, d) in pms.iter().zip(&defects) {
            assert_eq!(
                pm.name.as_deref(),
                Some(format!("{} {}", d.class.name(), d.id).as_str())
            );
            let Some(Geometry::MultiGeometry(mg)) = &pm.geometry else {
                panic!("expected a MultiGeometry");
            };
            assert!(matches!(mg.geometries[0], Geometry::Point(_)));
            let Geometry::Polygon(poly) = &mg.geometries[1] else {
                panic!("expected a Polygon");
            };
            assert_eq!(poly.outer.coords.len(), d.polygon.len() + 1);
            // ExtendedData carries every exported field, with the label intact.
            let ext = pm
                .children
                .iter()
                .find(|c| c.name == "ExtendedData")
                .unwrap();
            let fields: HashMap<String, String> = ext
                .children
                .iter()
                .map(|c| {
                    (
                        c.attrs["name"].clone(),
                        c.children[0].content.clone().unwrap_or_default(),
                    )
                })
                .collect();
            assert_eq!(fields.len(), properties(d).len());
            assert_eq!(fields["label"], d.label);
            assert_eq!(fields["id"], d.id);
        }
        // The hostile label survived as text and the description holds no live script.
        let hostile = &pms[1];
        let desc = hostile.description.as_deref().unwrap();
        assert!(!desc.contains("<script>"), "{desc}");
        assert!(!desc.contains("href=\"javascript"), "{desc}");
        assert!(desc.contains("RGB: javascript:alert(1)"));
    }

    #[test]
    fn only_safe_schemes_are_linked() {
        assert!(is_linkable("https://x/y.jpg"));
        assert!(is_linkable("gs://bucket/a.tif"));
        assert!(!is_linkable("javascript:alert(1)"));
        assert!(!is_linkable(" JAVASCRIPT:alert(1)"));
        assert!(!is_linkable("file:///etc/passwd"));
        assert!(!is_linkable("https://x/a b"));
    }

    #[test]
    fn a_network_link_reads_back_with_its_refresh() {
        let doc = network_link(
            "PV <8>",
            "https://h/api/v1/sites/S/defects.kmz?a=1&b=2",
            120,
        );
        let k: Kml = doc.parse().unwrap();
        let text = format!("{k:?}");
        assert!(text.contains("NetworkLink"), "{text}");
        assert!(doc.contains("<href>https://h/api/v1/sites/S/defects.kmz?a=1&amp;b=2</href>"));
        assert!(doc.contains("<refreshInterval>120</refreshInterval>"));
        assert!(doc.contains("<name>PV &lt;8&gt;</name>"));
    }
}
