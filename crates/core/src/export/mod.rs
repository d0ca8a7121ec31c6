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
use chrono::SecondsFormat;
use serde_json::{json, Map, Value};

/// Appends `s` escaped for XML text and attributes. Characters XML 1.0 does not allow at
/// all (control characters but tab and line ends, U+FFFE, U+FFFF) become U+FFFD: ingest
/// refuses them, and one that got in some other way must not make a whole KML unreadable.
pub(crate) fn push_escaped(out: &mut String, s: &str) {
    let bytes = s.as_bytes();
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
    /// A JSON value (histogram, media, centroid pair, an attribute).
    Json(Value),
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
            Field::Json(v) => v.clone(),
        }
    }
}

/// The built-in field names, in the (sorted) order [`for_each_field`] gives them.
pub const FIELD_NAMES: [&str; 19] = [
    "area_m2",
    "centroid_wgs84",
    "class",
    "class_histogram",
    "coa",
    "conf_max",
    "conf_mean",
    "delta_t_k",
    "first_seen",
    "flights",
    "id",
    "label",
    "last_seen",
    "media",
    "observations",
    "power_loss_fraction",
    "severity",
    "temp_peak_c",
    "uavs",
];

fn builtin<'a>(d: &'a DefectSummary, name: &str) -> Field<'a> {
    let opt = |x: Option<f64>| x.map_or(Field::Null, Field::Num);
    match name {
        "area_m2" => Field::Num((d.area_m2 * 1e4).round() / 1e4),
        "centroid_wgs84" => Field::Json(json!([
            round_deg(d.centroid.lat_deg),
            round_deg(d.centroid.lon_deg)
        ])),
        "class" => Field::Str(d.class.name()),
        "class_histogram" => Field::Json(Value::Object(
            d.class_histogram
                .iter()
                .map(|(c, n)| (c.name().to_string(), json!(n)))
                .collect(),
        )),
        "coa" => Field::Int(d.coa.number() as u64),
        "conf_max" => Field::Num(d.conf_max),
        "conf_mean" => Field::Num((d.conf_mean * 1e6).round() / 1e6),
        "delta_t_k" => opt(d.delta_t_k.map(|t| (t * 1e3).round() / 1e3)),
        "first_seen" => Field::Text(d.first_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true)),
        "flights" => Field::Int(d.flight_count as u64),
        "id" => Field::Str(&d.id),
        "label" => Field::Str(&d.label),
        "last_seen" => Field::Text(d.last_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true)),
        "media" => d.media.as_ref().map_or(Field::Null, |m| {
            Field::Json(serde_json::to_value(m).expect("media serialises"))
        }),
        "observations" => Field::Int(d.observation_count as u64),
        "power_loss_fraction" => Field::Num(d.power_loss_fraction),
        "severity" => Field::Str(d.coa.severity()),
        "temp_peak_c" => opt(d.temp_peak_c),
        "uavs" => Field::Int(d.uav_count as u64),
        _ => Field::Null,
    }
}

/// Calls `f` with each exported field of a defect, sorted by name: its own fields
/// ([`FIELD_NAMES`]), then its attributes merged in (a built-in name wins). The one place
/// that decides what a defect's exported fields are; [`properties`] collects it into a map,
/// the KML writer streams it without building one.
pub fn for_each_field<'a>(d: &'a DefectSummary, mut f: impl FnMut(&'a str, Field<'a>)) {
    let mut attrs = d
        .attributes
        .iter()
        .filter(|(k, _)| !FIELD_NAMES.contains(&k.as_str()))
        .peekable();
    for name in FIELD_NAMES {
        while let Some((k, v)) = attrs.next_if(|(k, _)| k.as_str() < name) {
            f(k, Field::Json(v.clone()));
        }
        f(name, builtin(d, name));
    }
    for (k, v) in attrs {
        f(k, Field::Json(v.clone()));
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
