//! The electrical hierarchy through the real service, on both stores: the owner's module
//! properties kept by a layout import (GeoJSON and KML, default and overridden field
//! maps), each defect's module with its inverter, combiner, string and table in answers,
//! filters and the CSV, and the per-inverter rollups of the site and SCADA summaries.

use crate::helpers::*;
use serde_json::{json, Value};

on_both!(
    defects_carry_their_module_and_roll_up_per_inverter,
    hierarchy_behaves
);

/// Six modules 2 m wide in a row (centres near 2i m), two inverters of three modules.
fn layout() -> Value {
    let features: Vec<Value> = (0..6)
        .map(|i| {
            let x = i as f64 * 2.0 - 0.95;
            let ring: Vec<[f64; 2]> = [(x, -1.0), (x + 1.9, -1.0), (x + 1.9, 1.0), (x, 1.0), (x, -1.0)]
                .iter()
                .map(|&(e, n)| {
                    let (lat, lon) = at(e, n);
                    [lon, lat]
                })
                .collect();
            json!({"type": "Feature",
                   "properties": {"module_id": format!("M{i}"), "Inverter": format!("INV-{}", 1 + i / 3),
                                  "combiner_box": if i % 3 < 2 { "CB-A" } else { "CB-B" },
                                  "String No": i + 1, "Mesa": format!("T-{}", 1 + i / 2)},
                   "geometry": {"type": "Polygon", "coordinates": [ring]}})
        })
        .collect();
    json!({"type": "FeatureCollection", "features": features})
}

fn det(id: &str, east: f64) -> Value {
    let (lat, lon) = at(east, 0.0);
    detection(id, "hotspot_single", 0.8, lat, lon)
}

async fn list_ids(app: &TestApp, query: &str) -> Vec<String> {
    let page = app
        .get_json(&format!("/api/v1/sites/S1/defects?{query}"), &app.admin)
        .await;
    let mut ids: Vec<String> = page["defects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["defect_id"].as_str().unwrap().to_string())
        .collect();
    ids.sort();
    ids
}

async fn module_of(app: &TestApp, id: &str) -> Value {
    app.get_json(&format!("/api/v1/sites/S1/defects/{id}"), &app.admin)
        .await["module"]
        .clone()
}

async fn hierarchy_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    // A defect before the layout exists, on what will be module 1.
    let (s, r1) = app
        .post_report(
            &app.ingest_u1,
            &report("h1", "S1", "U1", vec![det("a", 2.0)]),
        )
        .await;
    assert_eq!(s, 201, "{r1}");
    let on_m1 = r1["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(module_of(&app, &on_m1).await, Value::Null);
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout",
            &app.admin,
            layout().to_string(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    // After it: one on module 4, one off the layout.
    let (s, r2) = app
        .post_report(
            &app.ingest_u1,
            &report("h2", "S1", "U1", vec![det("b", 8.0), det("c", 40.0)]),
        )
        .await;
    assert_eq!(s, 201, "{r2}");
    let on_m4 = r2["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let off = r2["detections"][1]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        module_of(&app, &on_m1).await,
        json!({"module_id": "M1", "inverter": "INV-1", "combiner": "CB-A", "string": "2", "table": "T-1"})
    );
    assert_eq!(module_of(&app, &on_m4).await["inverter"], "INV-2");
    assert_eq!(module_of(&app, &on_m4).await["combiner"], "CB-A");
    assert_eq!(module_of(&app, &off).await, Value::Null);

    // Filters by each level.
    assert_eq!(list_ids(&app, "inverter=INV-2").await, [on_m4.as_str()]);
    let mut both = vec![on_m1.clone(), on_m4.clone()];
    both.sort();
    assert_eq!(list_ids(&app, "inverter=INV-1,INV-2").await, both);
    assert_eq!(list_ids(&app, "table=T-1").await, [on_m1.as_str()]);
    assert_eq!(
        list_ids(&app, "string=5&combiner=CB-A").await,
        [on_m4.as_str()]
    );
    assert!(list_ids(&app, "inverter=INV-9").await.is_empty());
    let (s, body) = app
        .get("/api/v1/sites/S1/defects?inverter=", &app.admin)
        .await;
    assert_eq!(s, 422, "{body}");
    assert!(body.contains("inverter"), "{body}");

    // The CSV's columns.
    let (s, csv) = app
        .get("/api/v1/sites/S1/defects.csv?inverter=INV-1", &app.admin)
        .await;
    assert_eq!(s, 200);
    let lines: Vec<&str> = csv.lines().collect();
    let header: Vec<&str> = lines[0].split(',').collect();
    let row: Vec<&str> = lines[1].split(',').collect();
    let col = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!(
        (
            col("module_id"),
            col("inverter"),
            col("combiner"),
            col("string"),
            col("table")
        ),
        ("M1", "INV-1", "CB-A", "2", "T-1")
    );

    // Rollups: the site and SCADA summaries per inverter.
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    let rollup = site["open_by_inverter"].as_array().unwrap();
    assert_eq!(rollup.len(), 2, "{site}");
    assert_eq!(rollup[0]["inverter"], "INV-1");
    assert_eq!(rollup[0]["open"], 1);
    let sev: i64 = rollup[0]["by_severity"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_i64().unwrap())
        .sum();
    assert_eq!(sev, 1);
    assert!(rollup[0]["affected_kw"].as_f64().unwrap() >= 0.0);
    assert_eq!(
        site["settings"]["capture_limits"]["irradiance_min_w_m2"],
        600.0
    );
    let summary = app
        .get_json("/api/v1/scada/sites/S1/summary", &app.admin)
        .await;
    assert_eq!(summary["open_by_inverter"], json!({"INV-1": 1, "INV-2": 1}));

    // Another field map: the inverter read from `Mesa`; a bad one is refused by name.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout?inverter=Mesa",
            &app.admin,
            layout().to_string(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    assert_eq!(module_of(&app, &on_m4).await["inverter"], "T-3");
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout?table=,",
            &app.admin,
            layout().to_string(),
        )
        .await;
    assert_eq!(r.status(), 422);

    // A KML layout over HTTP, its ExtendedData as the properties.
    let placemark = |id: &str, mesa: &str, inv: &str, e0: f64| {
        let ring: Vec<String> = [
            (e0, -1.0),
            (e0 + 1.9, -1.0),
            (e0 + 1.9, 1.0),
            (e0, 1.0),
            (e0, -1.0),
        ]
        .iter()
        .map(|&(e, n)| {
            let (lat, lon) = at(e, n);
            format!("{lon},{lat},0")
        })
        .collect();
        format!(
            "<Placemark><ExtendedData><Data name=\"Id integer\"><value>{id}</value></Data>\
             <Data name=\"Mesa\"><value>{mesa}</value></Data><Data name=\"Inversor\"><value>{inv}</value></Data>\
             </ExtendedData><Polygon><outerBoundaryIs><LinearRing><coordinates>{}</coordinates>\
             </LinearRing></outerBoundaryIs></Polygon></Placemark>",
            ring.join(" ")
        )
    };
    let kml = format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?><kml xmlns=\"http://www.opengis.net/kml/2.2\"><Document>{}{}</Document></kml>",
        placemark("001_001", "Mesa_001", "I-7", 20.05),
        placemark("001_002", "Mesa_001", "I-7", 7.05)
    );
    let r = app
        .post("/api/v1/admin/sites/S1/layout", &app.admin, kml)
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    assert_eq!(
        module_of(&app, &on_m4).await,
        json!({"module_id": "001_002", "inverter": "I-7", "combiner": null, "string": null, "table": "Mesa_001"})
    );
    assert_eq!(
        module_of(&app, &on_m1).await,
        Value::Null,
        "off the new layout"
    );
    app.stop().await;
}
