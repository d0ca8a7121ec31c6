//! KML 2.2 for Google Earth: a Document with one Style per severity and one Placemark per
//! defect (a Point and the Polygon in a MultiGeometry, ExtendedData with every exported
//! field, a description that links the media), streamed.
//!
//! Elements are written through the georust `kml` crate, which escapes text; the order of a
//! Placemark's children follows the OGC KML 2.2 schema (name, description, styleUrl,
//! ExtendedData, geometry). Media links become HTML links in the description only for
//! `http`, `https`, `gs` and `s3` URLs; anything else (`javascript:` above all) is shown as
//! text.

use super::{for_each_field, push_deg, push_escaped, push_u64, xml_escape, Field};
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
    buf: Buffers,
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

/// Appends the description: an HTML fragment in a CDATA section (text in it escaped once,
/// as HTML; the section needs no second escaping, and `]]>` cannot occur in escaped text).
fn push_description(out: &mut String, d: &DefectSummary) {
    out.push_str("<b>");
    push_escaped(out, d.class.name());
    out.push_str("</b> (");
    push_escaped(out, &d.label);
    let _ = write!(
        out,
        "), severity {} (CoA {})<br/>confidence max {:.2}, mean {:.2}; ",
        d.coa.severity(),
        d.coa.number(),
        d.conf_max,
        d.conf_mean,
    );
    for (i, (n, what)) in [
        (d.observation_count, "observation"),
        (d.flight_count, "flight"),
        (d.uav_count, "UAV"),
    ]
    .into_iter()
    .enumerate()
    {
        if i > 0 {
            out.push_str(", ");
        }
        push_u64(out, n as u64);
        out.push(' ');
        out.push_str(what);
        if n != 1 {
            out.push('s');
        }
    }
    if let Some(t) = d.temp_peak_c {
        let _ = write!(out, "<br/>peak {t:.1} °C");
    }
    if let Some(t) = d.delta_t_k {
        let _ = write!(out, ", ΔT {t:.1} K");
    }
    if let Some(m) = &d.media {
        for (name, url) in [("RGB", &m.rgb), ("TIFF", &m.tiff)] {
            if let Some(url) = url {
                if is_linkable(url) {
                    out.push_str("<br/><a href=\"");
                    push_escaped(out, url.trim());
                    let _ = write!(out, "\">{name}</a>");
                } else {
                    let _ = write!(out, "<br/>{name}: ");
                    push_escaped(out, url);
                }
            }
        }
    }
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
    push_deg(out, p.lon_deg);
    out.push(',');
    push_deg(out, p.lat_deg);
    out.push_str(",0");
}

/// The id of the document's Schema, which every Placemark's SchemaData names.
const SCHEMA_ID: &str = "defect";

/// The fields the Schema declares, with their KML types, sorted by name: a defect's own
/// fields ([`FIELD_NAMES`](super::FIELD_NAMES)) and the attributes the service gives every exported defect
/// (workflow status, site, evidence, module). Typed fields reach GIS tools as numbers, not
/// text; an attribute not listed here, or whose value does not have the declared type, is
/// written as untyped `Data`.
const SCHEMA_FIELDS: [(&str, &str); 31] = [
    ("area_m2", "double"),
    ("capture_validity", "string"),
    ("centroid_wgs84", "string"),
    ("class", "string"),
    ("class_histogram", "string"),
    ("coa", "int"),
    ("combiner", "string"),
    ("conf_max", "double"),
    ("conf_mean", "double"),
    ("delta_t_k", "double"),
    ("evidence_state", "string"),
    ("first_seen", "string"),
    ("flights", "int"),
    ("flights_covering", "int"),
    ("flights_seen", "int"),
    ("id", "string"),
    ("inverter", "string"),
    ("label", "string"),
    ("last_seen", "string"),
    ("media", "string"),
    ("module_id", "string"),
    ("observations", "int"),
    ("p_real", "double"),
    ("power_loss_fraction", "double"),
    ("severity", "string"),
    ("site_id", "string"),
    ("status", "string"),
    ("string", "string"),
    ("table", "string"),
    ("temp_peak_c", "double"),
    ("uavs", "int"),
];

/// Whether the schema declares this attribute with its value's type (see
/// [`SCHEMA_FIELDS`]); a null fits any type.
fn attribute_is_declared(name: &str, v: &Value) -> bool {
    let Ok(i) = SCHEMA_FIELDS.binary_search_by(|(n, _)| n.cmp(&name)) else {
        return false;
    };
    match (SCHEMA_FIELDS[i].1, v) {
        (_, Value::Null) | ("string", Value::String(_)) | ("double", Value::Number(_)) => true,
        ("int", Value::Number(n)) => n.is_i64(),
        _ => false,
    }
}

/// Appends a field's value as XML text.
fn push_value(out: &mut String, scratch: &mut String, v: &Field) {
    match v {
        Field::Str(s) => push_escaped(out, s),
        Field::Text(s) => push_escaped(out, s),
        // As serde_json writes numbers (shortest round trip; whole floats keep ".0").
        Field::Num(x) => {
            if let Some(n) = serde_json::Number::from_f64(*x) {
                let _ = write!(out, "{n}");
            }
        }
        Field::Int(n) => push_u64(out, *n),
        Field::Null | Field::Attr(Value::Null) => {}
        Field::Attr(Value::String(s)) => push_escaped(out, s),
        other => {
            scratch.clear();
            other.push_json(scratch);
            push_escaped(out, scratch);
        }
    }
}

/// Buffers one Placemark is written with, reused from one to the next.
#[derive(Default)]
struct Buffers {
    /// The Placemark.
    out: String,
    /// Its SchemaData's SimpleData elements (written after any untyped Data, as the
    /// schema orders them).
    typed: String,
    /// One structured value's JSON text.
    scratch: String,
}

/// Writes one Placemark into `b.out`, directly: children in the schema's order (name,
/// description, styleUrl, ExtendedData, geometry); defaults (extrude, tessellate,
/// altitudeMode) and empty typed fields left out. Going through the `kml` crate's element
/// tree made the export slower than ogr2ogr (docs/BENCHMARKS.md).
fn placemark(b: &mut Buffers, d: &DefectSummary) {
    let Buffers {
        out,
        typed,
        scratch,
    } = b;
    out.push_str("<Placemark id=\"");
    push_escaped(out, &d.id);
    out.push_str("\"><name>");
    push_escaped(out, d.class.name());
    out.push(' ');
    push_escaped(out, &d.id);
    out.push_str("</name><description><![CDATA[");
    push_description(out, d);
    let _ = write!(
        out,
        "]]></description><styleUrl>#{}</styleUrl><ExtendedData>",
        style_id(d.coa)
    );
    typed.clear();
    for_each_field(d, |k, v| {
        // A defect's own fields are all declared (a test holds the list to it); only
        // attributes are looked up.
        let declared = match &v {
            Field::Attr(a) => attribute_is_declared(k, a),
            _ => true,
        };
        if declared {
            if matches!(v, Field::Null | Field::Attr(Value::Null)) {
                return;
            }
            // Declared names are plain ASCII: nothing to escape.
            typed.push_str("<SimpleData name=\"");
            typed.push_str(k);
            typed.push_str("\">");
            push_value(typed, scratch, &v);
            typed.push_str("</SimpleData>");
        } else {
            out.push_str("<Data name=\"");
            push_escaped(out, k);
            out.push_str("\"><value>");
            push_value(out, scratch, &v);
            out.push_str("</value></Data>");
        }
    });
    let _ = write!(out, "<SchemaData schemaUrl=\"#{SCHEMA_ID}\">");
    out.push_str(typed);
    out.push_str("</SchemaData></ExtendedData><MultiGeometry><Point><coordinates>");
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
        let mut schema = format!("<Schema name=\"{SCHEMA_ID}\" id=\"{SCHEMA_ID}\">");
        for (name, ty) in SCHEMA_FIELDS {
            let _ = write!(schema, "<SimpleField type=\"{ty}\" name=\"{name}\"/>");
        }
        schema.push_str("</Schema>\n");
        out.write_all(schema.as_bytes())?;
        Ok(Self {
            out,
            count: 0,
            buf: Buffers {
                out: String::with_capacity(4096),
                ..Default::default()
            },
        })
    }

    /// Writes one defect as a Placemark.
    pub fn write(&mut self, d: &DefectSummary) -> Result<(), KmlError> {
        self.buf.out.clear();
        placemark(&mut self.buf, d);
        self.out.write_all(self.buf.out.as_bytes())?;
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
            // ExtendedData carries every exported field that has a value (typed ones in
            // the SchemaData, others as Data), with the label intact.
            let ext = pm
                .children
                .iter()
                .find(|c| c.name == "ExtendedData")
                .unwrap();
            let mut fields: HashMap<String, String> = HashMap::new();
            for c in &ext.children {
                match c.name.as_str() {
                    "Data" => {
                        fields.insert(
                            c.attrs["name"].clone(),
                            c.children[0].content.clone().unwrap_or_default(),
                        );
                    }
                    "SchemaData" => {
                        assert_eq!(c.attrs["schemaUrl"], "#defect");
                        for f in &c.children {
                            assert_eq!(f.name, "SimpleData");
                            fields.insert(
                                f.attrs["name"].clone(),
                                f.content.clone().unwrap_or_default(),
                            );
                        }
                    }
                    other => panic!("unexpected {other} in ExtendedData"),
                }
            }
            let props = properties(d);
            let with_values = props.values().filter(|v| !v.is_null()).count();
            assert_eq!(fields.len(), with_values, "{fields:?}");
            for (k, v) in &props {
                let text = match v {
                    Value::Null => continue,
                    Value::String(s) => s.clone(),
                    other => other.to_string(),
                };
                assert_eq!(fields[k], text, "{k}");
            }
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
    fn the_schema_declares_every_field_of_a_defect_sorted() {
        let names: Vec<&str> = SCHEMA_FIELDS.iter().map(|f| f.0).collect();
        let mut sorted = names.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(
            names, sorted,
            "sorted and unique (looked up by binary search)"
        );
        for f in crate::export::FIELD_NAMES {
            assert!(names.contains(&f), "{f} is not declared");
        }
        let doc = render();
        for (name, ty) in SCHEMA_FIELDS {
            assert!(doc.contains(&format!("<SimpleField type=\"{ty}\" name=\"{name}\"/>")));
        }
    }

    #[test]
    fn an_attribute_of_another_type_is_written_untyped() {
        let mut d = fixtures::defects().remove(0);
        d.attributes
            .insert("p_real".into(), serde_json::json!("high"));
        d.attributes
            .insert("inspector note".into(), serde_json::json!("<checked>"));
        let mut b = Buffers::default();
        placemark(&mut b, &d);
        assert!(
            b.out
                .contains("<Data name=\"p_real\"><value>high</value></Data>"),
            "{}",
            b.out
        );
        assert!(b
            .out
            .contains("<Data name=\"inspector note\"><value>&lt;checked&gt;</value></Data>"));
        assert!(!b.out.contains("<SimpleData name=\"p_real\">"));
        // Untyped Data come before the SchemaData, as KML 2.2 orders them.
        assert!(b.out.find("<Data ").unwrap() < b.out.find("<SchemaData").unwrap());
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
