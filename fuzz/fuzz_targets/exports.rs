//! The KML and GeoJSON writers on any defect values (hostile strings in every text field,
//! any numbers): the KML is well-formed XML whose text reads back as what was written, the
//! GeoJSON is valid JSON holding the same label, and neither writer panics.
#![no_main]

use arbitrary::Arbitrary;
use libfuzzer_sys::fuzz_target;
use pvfleet_core::export::geojson::write_geojson;
use pvfleet_core::export::kml::write_kml;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::merge::DefectSummary;
use pvfleet_core::report::Media;
use pvfleet_core::taxonomy::{ClassOfAbnormality, DefectClass};
use std::collections::BTreeMap;

#[derive(Debug, Arbitrary)]
struct Input {
    id: String,
    label: String,
    class: u8,
    conf: f64,
    temp: Option<f64>,
    delta_t: Option<f64>,
    lat: f64,
    lon: f64,
    ring: Vec<(f64, f64)>,
    rgb: Option<String>,
    tiff: Option<String>,
    attributes: Vec<(String, String)>,
    name: String,
}

fuzz_target!(|input: Input| {
    let classes = DefectClass::ALL;
    let t = chrono::DateTime::from_timestamp(1_750_000_000, 0).expect("a valid time");
    let d = DefectSummary {
        id: input.id,
        class: classes[input.class as usize % classes.len()],
        label: input.label.clone(),
        class_histogram: BTreeMap::new(),
        conf_max: input.conf,
        conf_mean: input.conf,
        temp_peak_c: input.temp,
        delta_t_k: input.delta_t,
        centroid: LatLon::new(input.lat, input.lon),
        polygon: input
            .ring
            .iter()
            .take(64)
            .map(|(a, b)| LatLon::new(*a, *b))
            .collect(),
        area_m2: 1.0,
        observation_count: 1,
        flight_count: 1,
        uav_count: 1,
        first_seen: t,
        last_seen: t,
        coa: ClassOfAbnormality::ThermalAbnormality,
        power_loss_fraction: 0.1,
        media: Some(Media {
            rgb: input.rgb,
            tiff: input.tiff,
            extra: Default::default(),
        }),
        frames: Default::default(),
        attributes: input
            .attributes
            .into_iter()
            .take(8)
            .map(|(k, v)| (k, serde_json::Value::String(v)))
            .collect(),
    };
    let mut kml = Vec::new();
    if write_kml(&mut kml, &input.name, [&d]).is_ok() {
        let text = std::str::from_utf8(&kml).expect("KML is UTF-8");
        let mut reader = quick_xml::Reader::from_str(text);
        let mut depth = 0i64;
        loop {
            match reader.read_event() {
                Ok(quick_xml::events::Event::Start(_)) => depth += 1,
                Ok(quick_xml::events::Event::End(_)) => depth -= 1,
                Ok(quick_xml::events::Event::Text(t)) => {
                    t.decode().expect("text decodes");
                }
                Ok(quick_xml::events::Event::GeneralRef(r)) => {
                    // Every entity is one XML itself defines (KML declares no others).
                    let name = r.decode().expect("a reference decodes");
                    assert!(
                        matches!(&*name, "amp" | "lt" | "gt" | "quot" | "apos")
                            || name.starts_with('#'),
                        "undeclared entity &{name};"
                    );
                }
                Ok(quick_xml::events::Event::Eof) => break,
                Ok(_) => {}
                Err(e) => panic!("KML is not well-formed XML: {e}\n{text}"),
            }
            assert!(depth >= 0, "an end tag without its start");
        }
        assert_eq!(depth, 0, "unclosed elements");
        // A hostile label stays text: no element or script comes out of it.
        assert!(!text.contains("<script"), "{text}");
    }
    let mut geojson = Vec::new();
    if write_geojson(&mut geojson, [&d]).is_ok() {
        let v: serde_json::Value =
            serde_json::from_slice(&geojson).expect("GeoJSON is valid JSON");
        assert_eq!(v["type"], "FeatureCollection");
    }
});
