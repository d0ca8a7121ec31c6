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

/// Escapes text for XML content and attribute values.
pub(crate) fn xml_escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            _ => o.push(c),
        }
    }
    o
}

/// Rounds degrees to 1e-8° (about 1 mm), which keeps files small and diffs stable.
pub(crate) fn round_deg(x: f64) -> f64 {
    (x * 1e8).round() / 1e8
}

/// A defect's exported fields, in a fixed order: its own fields, then its attributes.
/// `centroid_wgs84` is `[lat, lon]` like the v1 report, whatever the container's order.
pub fn properties(d: &DefectSummary) -> Map<String, Value> {
    let mut m = Map::new();
    let mut put = |k: &str, v: Value| {
        m.insert(k.to_string(), v);
    };
    put("id", json!(d.id));
    put("class", json!(d.class.name()));
    put("label", json!(d.label));
    put("severity", json!(d.coa.severity()));
    put("coa", json!(d.coa.number()));
    put("conf_max", json!(d.conf_max));
    put("conf_mean", json!((d.conf_mean * 1e6).round() / 1e6));
    put("temp_peak_c", json!(d.temp_peak_c));
    put(
        "delta_t_k",
        json!(d.delta_t_k.map(|t| (t * 1e3).round() / 1e3)),
    );
    put(
        "centroid_wgs84",
        json!([round_deg(d.centroid.lat_deg), round_deg(d.centroid.lon_deg)]),
    );
    put("area_m2", json!((d.area_m2 * 1e4).round() / 1e4));
    put("power_loss_fraction", json!(d.power_loss_fraction));
    put("observations", json!(d.observation_count));
    put("flights", json!(d.flight_count));
    put("uavs", json!(d.uav_count));
    put(
        "first_seen",
        json!(d.first_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true)),
    );
    put(
        "last_seen",
        json!(d.last_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true)),
    );
    let hist: Map<String, Value> = d
        .class_histogram
        .iter()
        .map(|(c, n)| (c.name().to_string(), json!(n)))
        .collect();
    put("class_histogram", Value::Object(hist));
    put(
        "media",
        d.media
            .as_ref()
            .map(|m| serde_json::to_value(m).expect("media serialises"))
            .unwrap_or(Value::Null),
    );
    for (k, v) in &d.attributes {
        if !m.contains_key(k) {
            m.insert(k.clone(), v.clone());
        }
    }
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
        vec![first, hostile, antimeridian]
    }
}
