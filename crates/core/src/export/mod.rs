//! Streaming writers for defect lists: GeoJSON (RFC 7946), KML 2.2 (and KMZ), CSV and an
//! SVG map.
//!
//! Both write one defect at a time into any `io::Write`, so memory stays flat however many
//! defects a site has. Both carry the same fields, named the same way: [`properties`] is the
//! one place that decides what a defect's exported fields are.

pub mod csv;
pub mod geojson;
pub mod kml;
pub mod kmz;
pub mod svg;

use crate::merge::DefectSummary;
use crate::taxonomy::DefectClass;
use chrono::SecondsFormat;
use serde_json::{json, Map, Value};
use std::collections::BTreeMap;

/// Appends `s` escaped for XML text and attributes. Characters XML 1.0 does not allow at
/// all (control characters but tab and line ends, U+FFFE, U+FFFF) become U+FFFD: ingest
/// refuses them, and one that got in some other way must not make a whole KML unreadable.
pub(crate) fn push_escaped(out: &mut String, s: &str) {
    let bytes = s.as_bytes();
    // Most text (ids, names, times) needs nothing: one pass over a table, then one copy.
    if !bytes.iter().any(|&b| NEEDS_ESCAPE[b as usize]) {
        out.push_str(s);
        return;
    }
    let mut last = 0;
    for (i, &b) in bytes.iter().enumerate() {
        let (rep, len) = match b {
            b'&' => ("&amp;", 1),
            b'<' => ("&lt;", 1),
            b'>' => ("&gt;", 1),
            b'"' => ("&quot;", 1),
            b'\'' => ("&#39;", 1),
            0x00..=0x1f if !matches!(b, b'\t' | b'\n' | b'\r') => ("\u{FFFD}", 1),
            // U+FFFE and U+FFFF: EF BF BE, EF BF BF.
            0xef if bytes.get(i + 1) == Some(&0xbf)
                && matches!(bytes.get(i + 2), Some(0xbe | 0xbf)) =>
            {
                ("\u{FFFD}", 3)
            }
            _ => continue,
        };
        if i < last {
            continue;
        }
        out.push_str(&s[last..i]);
        out.push_str(rep);
        last = i + len;
    }
    out.push_str(&s[last..]);
}

/// The bytes [`push_escaped`] may replace: markup, quotes, controls, and 0xEF (the lead byte
/// of U+FFFE and U+FFFF).
const NEEDS_ESCAPE: [bool; 256] = {
    let mut t = [false; 256];
    let mut b = 0;
    while b < 0x20 {
        t[b] = !matches!(b, 0x09 | 0x0a | 0x0d);
        b += 1;
    }
    t[b'&' as usize] = true;
    t[b'<' as usize] = true;
    t[b'>' as usize] = true;
    t[b'"' as usize] = true;
    t[b'\'' as usize] = true;
    t[0xef] = true;
    t
};

/// Appends a coordinate rounded to 1e-8° exactly as `round_deg(x)` prints with `{}` (the
/// shortest decimal that reads back, which for eight decimals of a degree is those eight
/// decimals with trailing zeros cut), without going through float formatting: the KML
/// writer prints three numbers a vertex.
pub(crate) fn push_deg(out: &mut String, x: f64) {
    let k = (x * 1e8).round();
    if !k.is_finite() || k.abs() >= 9.0e15 {
        // Not a coordinate: print it as it is.
        use std::fmt::Write as _;
        let _ = write!(out, "{}", round_deg(x));
        return;
    }
    let k = k as i64;
    if k < 0 {
        out.push('-');
    } else if k == 0 && x.is_sign_negative() {
        // (-0.4e-8 rounds to -0.0, which `{}` prints as "-0")
        out.push('-');
    }
    let k = k.unsigned_abs();
    let (int, mut frac) = (k / 100_000_000, k % 100_000_000);
    push_u64(out, int);
    if frac != 0 {
        let mut digits = 8;
        while frac % 10 == 0 {
            frac /= 10;
            digits -= 1;
        }
        out.push('.');
        let mut buf = [b'0'; 8];
        for i in (0..digits).rev() {
            buf[i] = b'0' + (frac % 10) as u8;
            frac /= 10;
        }
        out.extend(buf[..digits].iter().map(|&b| b as char));
    }
}

/// Appends a whole number in decimal.
pub(crate) fn push_u64(out: &mut String, mut n: u64) {
    let mut buf = [0u8; 20];
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (n % 10) as u8;
        n /= 10;
        if n == 0 {
            break;
        }
    }
    out.extend(buf[i..].iter().map(|&b| b as char));
}

/// Escapes text for XML content and attribute values.
pub fn xml_escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    push_escaped(&mut o, s);
    o
}

/// Rounds degrees to 1e-8° (about 1 mm), which keeps files small and diffs stable.
pub(crate) fn round_deg(x: f64) -> f64 {
    (x * 1e8).round() / 1e8
}

/// One exported field's value, borrowed where it can be (the writers run it per defect).
#[derive(Debug, Clone, PartialEq)]
pub enum Field<'a> {
    /// Text.
    Str(&'a str),
    /// Text made for the export (times).
    Text(String),
    /// A number (already rounded as exported).
    Num(f64),
    /// A whole number.
    Int(u64),
    /// No value.
    Null,
    /// `[lat, lon]`, rounded as exported (the centroid).
    Pair(f64, f64),
    /// Sightings by class (the class histogram), an object keyed by class name.
    Histogram(&'a BTreeMap<DefectClass, u32>),
    /// A JSON value made for the export (media).
    Json(Value),
    /// An attribute's JSON value.
    Attr(&'a Value),
}

impl Field<'_> {
    /// As a JSON value.
    pub fn to_value(&self) -> Value {
        match self {
            Field::Str(s) => json!(s),
            Field::Text(s) => json!(s),
            Field::Num(x) => json!(x),
            Field::Int(n) => json!(n),
            Field::Null => Value::Null,
            Field::Pair(a, b) => json!([a, b]),
            Field::Histogram(h) => Value::Object(
                h.iter()
                    .map(|(c, n)| (c.name().to_string(), json!(n)))
                    .collect(),
            ),
            Field::Json(v) => v.clone(),
            Field::Attr(v) => (*v).clone(),
        }
    }

    /// Appends the value as compact JSON text, the same text as `to_value().to_string()`
    /// (numbers as serde_json writes them, object keys sorted), without building the value.
    pub fn push_json(&self, out: &mut String) {
        use std::fmt::Write as _;
        let num = |out: &mut String, x: f64| match serde_json::Number::from_f64(x) {
            Some(n) => {
                let _ = write!(out, "{n}");
            }
            None => out.push_str("null"),
        };
        match self {
            Field::Str(s) => push_json_str(out, s),
            Field::Text(s) => push_json_str(out, s),
            Field::Num(x) => num(out, *x),
            Field::Int(n) => push_u64(out, *n),
            Field::Null => out.push_str("null"),
            Field::Pair(a, b) => {
                out.push('[');
                num(out, *a);
                out.push(',');
                num(out, *b);
                out.push(']');
            }
            Field::Histogram(h) => {
                let mut by_name: Vec<(&str, u32)> = h.iter().map(|(c, n)| (c.name(), *n)).collect();
                by_name.sort_unstable();
                out.push('{');
                for (i, (name, n)) in by_name.into_iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    push_json_str(out, name);
                    out.push(':');
                    push_u64(out, n as u64);
                }
                out.push('}');
            }
            Field::Json(v) => {
                let _ = write!(out, "{v}");
            }
            Field::Attr(v) => {
                let _ = write!(out, "{v}");
            }
        }
    }
}

/// Appends a JSON string literal.
fn push_json_str(out: &mut String, s: &str) {
    if s.bytes().all(|b| b >= 0x20 && b != b'"' && b != b'\\') {
        out.push('"');
        out.push_str(s);
        out.push('"');
    } else {
        out.push_str(&serde_json::to_string(s).expect("a string serialises"));
    }
}

/// Reads one built-in field of a defect.
type Getter = for<'a> fn(&'a DefectSummary) -> Field<'a>;

fn opt(x: Option<f64>) -> Field<'static> {
    x.map_or(Field::Null, Field::Num)
}

/// A defect's own exported fields, sorted by name, each with how it is read (a table, not
/// a match on the name: the writers read 19 fields a defect).
const BUILTINS: [(&str, Getter); 19] = [
    ("area_m2", |d| Field::Num((d.area_m2 * 1e4).round() / 1e4)),
    ("centroid_wgs84", |d| {
        Field::Pair(round_deg(d.centroid.lat_deg), round_deg(d.centroid.lon_deg))
    }),
    ("class", |d| Field::Str(d.class.name())),
    ("class_histogram", |d| Field::Histogram(&d.class_histogram)),
    ("coa", |d| Field::Int(d.coa.number() as u64)),
    ("conf_max", |d| Field::Num(d.conf_max)),
    ("conf_mean", |d| {
        Field::Num((d.conf_mean * 1e6).round() / 1e6)
    }),
    ("delta_t_k", |d| {
        opt(d.delta_t_k.map(|t| (t * 1e3).round() / 1e3))
    }),
    ("first_seen", |d| {
        Field::Text(d.first_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true))
    }),
    ("flights", |d| Field::Int(d.flight_count as u64)),
    ("id", |d| Field::Str(&d.id)),
    ("label", |d| Field::Str(&d.label)),
    ("last_seen", |d| {
        Field::Text(d.last_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true))
    }),
    ("media", |d| {
        d.media.as_ref().map_or(Field::Null, |m| {
            Field::Json(serde_json::to_value(m).expect("media serialises"))
        })
    }),
    ("observations", |d| Field::Int(d.observation_count as u64)),
    ("power_loss_fraction", |d| Field::Num(d.power_loss_fraction)),
    ("severity", |d| Field::Str(d.coa.severity())),
    ("temp_peak_c", |d| opt(d.temp_peak_c)),
    ("uavs", |d| Field::Int(d.uav_count as u64)),
];

/// The built-in field names, in the (sorted) order [`for_each_field`] gives them.
pub const FIELD_NAMES: [&str; 19] = {
    let mut names = [""; 19];
    let mut i = 0;
    while i < names.len() {
        names[i] = BUILTINS[i].0;
        i += 1;
    }
    names
};

/// Calls `f` with each exported field of a defect, sorted by name: its own fields
/// ([`FIELD_NAMES`]), then its attributes merged in (a built-in name wins). The one place
/// that decides what a defect's exported fields are; [`properties`] collects it into a map,
/// the KML writer streams it without building one.
pub fn for_each_field<'a>(d: &'a DefectSummary, mut f: impl FnMut(&'a str, Field<'a>)) {
    let mut attrs = d
        .attributes
        .iter()
        .filter(|(k, _)| FIELD_NAMES.binary_search(&k.as_str()).is_err())
        .peekable();
    for (name, get) in BUILTINS {
        while let Some((k, v)) = attrs.next_if(|(k, _)| k.as_str() < name) {
            f(k, Field::Attr(v));
        }
        f(name, get(d));
    }
    for (k, v) in attrs {
        f(k, Field::Attr(v));
    }
}

/// A defect's exported fields as a JSON object (sorted by name; see [`for_each_field`]).
/// `centroid_wgs84` is `[lat, lon]` like the v1 report, whatever the container's order.
pub fn properties(d: &DefectSummary) -> Map<String, Value> {
    let mut m = Map::new();
    for_each_field(d, |k, v| {
        m.insert(k.to_string(), v.to_value());
    });
    m
}

#[cfg(test)]
mod number_tests {
    use super::*;
    use proptest::prelude::*;

    fn deg(x: f64) -> String {
        let mut s = String::new();
        push_deg(&mut s, x);
        s
    }

    #[test]
    fn the_field_names_are_sorted_and_unique() {
        // for_each_field merges attributes in by order, and looks names up by bisection.
        assert!(
            FIELD_NAMES.windows(2).all(|w| w[0] < w[1]),
            "{FIELD_NAMES:?}"
        );
    }

    #[test]
    fn degrees_print_as_the_rounded_float_does() {
        for x in [
            0.0,
            -0.0,
            -0.3e-8,
            0.5e-8,
            1e-8,
            -1e-8,
            49.4072512,
            -180.0,
            179.99999999,
            26.984173,
            1e300,
            f64::NAN,
        ] {
            assert_eq!(deg(x), format!("{}", round_deg(x)), "{x}");
        }
    }

    proptest! {
        #[test]
        fn any_coordinate_prints_as_the_rounded_float_does(x in -360.0f64..360.0) {
            prop_assert_eq!(deg(x), format!("{}", round_deg(x)));
        }

        #[test]
        fn whole_numbers_print_as_display_does(n in any::<u64>()) {
            let mut s = String::new();
            push_u64(&mut s, n);
            prop_assert_eq!(s, n.to_string());
        }

        #[test]
        fn escaping_takes_the_fast_path_only_when_nothing_changes(s in "\\PC{0,40}") {
            let mut fast = String::new();
            push_escaped(&mut fast, &s);
            let slow: String = s.chars().map(|c| match c {
                '&' => "&amp;".to_string(),
                '<' => "&lt;".to_string(),
                '>' => "&gt;".to_string(),
                '"' => "&quot;".to_string(),
                '\'' => "&#39;".to_string(),
                '\u{fffe}' | '\u{ffff}' => "\u{FFFD}".to_string(),
                c if (c as u32) < 0x20 && !matches!(c, '\t' | '\n' | '\r') => "\u{FFFD}".to_string(),
                c => c.to_string(),
            }).collect();
            prop_assert_eq!(fast, slow);
        }
    }
}

#[cfg(test)]
pub(crate) mod fixtures {
    //! Defects for the writers' golden tests: ordinary, hostile strings, antimeridian.
    use crate::geodesy::{destination, LatLon};
    use crate::merge::{merge_cluster, DefectSummary, Observation};
    use crate::report::Media;
    use crate::taxonomy::DefectClass;
    use chrono::{TimeZone, Utc};

    fn square(c: LatLon, half_m: f64) -> Vec<LatLon> {
        [45.0, 135.0, 225.0, 315.0]
            .iter()
            .map(|b| destination(c, *b, half_m * std::f64::consts::SQRT_2))
            .collect()
    }

    fn obs(id: &str, c: LatLon, class: DefectClass, label: &str, conf: f64) -> Observation {
        Observation {
            site_id: "s-1".into(),
            report_key: "r-1".into(),
            detection_id: id.into(),
            uav: "M300 RTK".into(),
            flight_id: Some("2025-09-30-a".into()),
            class,
            label: label.into(),
            conf,
            temp_c: Some(60.0 + conf * 20.0),
            delta_t_k: Some(conf * 30.0),
            centroid: c,
            ring: square(c, 0.4),
            captured: Utc.with_ymd_and_hms(2025, 9, 30, 10, 12, 31).unwrap(),
            media: Some(Media {
                rgb: Some(format!("gs://bucket/{id}.jpg")),
                tiff: Some(format!("gs://bucket/{id}.tif")),
                extra: Default::default(),
            }),
            frames: None,
        }
    }

    pub fn defects() -> Vec<DefectSummary> {
        let a = LatLon::new(49.407251, 26.984173);
        let a2 = destination(a, 80.0, 0.3);
        let first = merge_cluster(&[
            &obs(
                "clu_012a",
                a,
                DefectClass::HotspotSingle,
                "hotspot_single",
                0.91,
            ),
            &obs("clu_012b", a2, DefectClass::HotspotSingle, "Hot-Spot", 0.7),
        ]);
        let mut hostile = obs(
            "x<&>\"'",
            destination(a, 180.0, 12.0),
            DefectClass::Other,
            "<script>alert('x')</script> & \"quotes\"",
            0.5,
        );
        hostile.media = Some(Media {
            rgb: Some("javascript:alert(1)".into()),
            tiff: Some("https://example.com/a?b=1&c=<2>".into()),
            extra: Default::default(),
        });
        let hostile = merge_cluster(&[&hostile]);
        let am = obs(
            "am",
            LatLon::new(-16.5, 179.999_998),
            DefectClass::JunctionBoxHeat,
            "junction box heat",
            0.8,
        );
        let antimeridian = merge_cluster(&[&am]);
        // The service attaches the evidence flattened, as every flat format carries it.
        let mut first = first;
        for (k, v) in [
            ("evidence_state", serde_json::json!("confirmed")),
            ("p_real", serde_json::json!(0.97)),
            ("flights_seen", serde_json::json!(3)),
            ("flights_covering", serde_json::json!(4)),
        ] {
            first.attributes.insert(k.into(), v);
        }
        vec![first, hostile, antimeridian]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn characters_xml_refuses_never_reach_a_file() {
        assert_eq!(xml_escape("a<b & 'c'"), "a&lt;b &amp; &#39;c&#39;");
        assert_eq!(
            xml_escape("x\u{FFFE}y\u{FFFF}z\u{1}\tq\u{FFFD}"),
            "x\u{FFFD}y\u{FFFD}z\u{FFFD}\tq\u{FFFD}"
        );
        // Other characters of the same bytes' neighbourhood stay.
        assert_eq!(xml_escape("\u{FFEF}\u{EFBF}é"), "\u{FFEF}\u{EFBF}é");
    }

    #[test]
    fn fields_come_sorted_with_attributes_merged_and_built_ins_winning() {
        let mut d = fixtures::defects()[0].clone();
        d.attributes.insert("status".into(), json!("open"));
        d.attributes.insert("aaa_first".into(), json!(1));
        d.attributes.insert("zzz_last".into(), json!(2));
        d.attributes.insert("class".into(), json!("not the class"));
        let mut names = Vec::new();
        for_each_field(&d, |k, _| names.push(k.to_string()));
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted);
        assert_eq!(names.first().map(String::as_str), Some("aaa_first"));
        assert_eq!(names.last().map(String::as_str), Some("zzz_last"));
        // The built-ins, the fixture's four evidence attributes and the three added here.
        assert_eq!(names.len(), FIELD_NAMES.len() + 4 + 3);
        let p = properties(&d);
        assert_eq!(p["class"], json!(d.class.name()), "a built-in name wins");
        assert_eq!(p["status"], json!("open"));
        assert_eq!(p.keys().cloned().collect::<Vec<_>>(), names);
    }
}
