//! Inspections through the real service, on both stores: flights joining one by their
//! reports' `inspection_id`, an operator grouping and moving flights, the period, validity,
//! coverage share of the layout and the defect counts, and refused requests storing nothing.

use crate::helpers::*;
use pvfleet::auth::Role;
use serde_json::{json, Value};

on_both!(
    inspections_group_flights_and_count_what_they_saw,
    inspections_behave
);

/// A row of `n` modules 2 m wide along the test plant's origin (centres at 2i − 0.05 m).
fn layout(n: usize) -> Value {
    let features: Vec<Value> = (0..n)
        .map(|i| {
            let x = i as f64 * 2.0 - 1.0;
            let ring: Vec<[f64; 2]> = [
                (x, -1.0),
                (x + 1.9, -1.0),
                (x + 1.9, 1.0),
                (x, 1.0),
                (x, -1.0),
            ]
            .iter()
            .map(|&(e, n)| {
                let (lat, lon) = at(e, n);
                [lon, lat]
            })
            .collect();
            json!({"type": "Feature", "properties": {"module_id": format!("M{i}")},
                   "geometry": {"type": "Polygon", "coordinates": [ring]}})
        })
        .collect();
    json!({"type": "FeatureCollection", "features": features})
}

/// A `[lat, lon]` rectangle from east `e0` to `e1` m, 3 m either side of the row.
fn strip(e0: f64, e1: f64) -> Value {
    let ring: Vec<[f64; 2]> = [(e0, -3.0), (e1, -3.0), (e1, 3.0), (e0, 3.0)]
        .iter()
        .map(|&(e, n)| {
            let (lat, lon) = at(e, n);
            [lat, lon]
        })
        .collect();
    json!([ring])
}

fn flight_report(id: &str, uav: &str, flight: &str, east: &[f64]) -> Value {
    let dets = east
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let (lat, lon) = at(*e, 0.0);
            detection(&format!("{id}-{i}"), "hotspot_single", 0.8, lat, lon)
        })
        .collect();
    let mut r = report(id, "S1", uav, dets);
    r["flight_id"] = json!(flight);
    r
}

async fn inspection(app: &TestApp, id: &str) -> Value {
    app.get_json(&format!("/api/v1/sites/S1/inspections/{id}"), &app.admin)
        .await
}

async fn group(app: &TestApp, token: &str, body: Value) -> (u16, Value) {
    let r = app
        .post("/api/v1/sites/S1/inspections", token, body.to_string())
        .await;
    let s = r.status().as_u16();
    (s, r.json().await.unwrap_or(Value::Null))
}

async fn inspections_behave(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout",
            &app.admin,
            layout(10).to_string(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    // U1's flight F1 of the summer inspection, in good conditions, imaged modules 0–4.
    let mut r1 = flight_report("r1", "U1", "F1", &[1.0, 5.0]);
    r1["inspection_id"] = json!("2026-summer");
    r1["conditions"] = json!({"irradiance_poa_w_m2": 880.0});
    r1["coverage_wgs84"] = strip(-2.0, 9.0);
    assert_eq!(app.post_report(&app.ingest_u1, &r1).await.0, 201);
    // U2's flight F7 of the same inspection, conditions unknown, no coverage stated.
    let mut r2 = flight_report("r2", "U2", "F7", &[15.0]);
    r2["inspection_id"] = json!("2026-summer");
    assert_eq!(app.post_report(&app.ingest_u2, &r2).await.0, 201);
    // U1's flight F2 names no inspection; a later report of F1 names another one: F1 stays.
    assert_eq!(
        app.post_report(&app.ingest_u1, &flight_report("r3", "U1", "F2", &[17.0]))
            .await
            .0,
        201
    );
    let mut r4 = flight_report("r4", "U1", "F1", &[]);
    r4["inspection_id"] = json!("2026-autumn");
    assert_eq!(app.post_report(&app.ingest_u1, &r4).await.0, 201);

    let list = app
        .get_json("/api/v1/sites/S1/inspections", &app.admin)
        .await;
    let ids: Vec<&str> = list["inspections"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["inspection_id"].as_str().unwrap())
        .collect();
    assert_eq!(
        ids,
        ["2026-summer"],
        "a flight in an inspection stays: {list}"
    );
    let d = inspection(&app, "2026-summer").await;
    let i = &d["inspection"];
    assert_eq!(
        (
            i["flights"].clone(),
            i["uavs"].clone(),
            i["reports"].clone(),
            i["detections"].clone()
        ),
        (json!(2), json!(2), json!(3), json!(3)),
        "{i}"
    );
    assert_eq!(
        i["validity"], "unknown",
        "as valid as its worst flight: {i}"
    );
    assert_eq!(
        i["flights_by_validity"],
        json!({"valid": 1, "unknown": 1, "marginal": 0, "invalid": 0})
    );
    assert_eq!(
        i["coverage"],
        json!({"modules": 10, "modules_imaged": 5, "share": 0.5, "polygons": 1})
    );
    assert_eq!(i["defects"]["total"], 3, "{i}");
    assert_eq!(i["defects"]["by_class"], json!({"hotspot_single": 3}));
    let by_sev: i64 = i["defects"]["by_severity"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_i64().unwrap())
        .sum();
    assert_eq!(by_sev, 3);
    assert_eq!(i["defects"]["by_capture_validity"]["valid"], 2);
    assert_eq!(i["defects"]["by_capture_validity"]["unknown"], 1);
    assert!(i["period"]["start"].as_str().is_some(), "{i}");
    let flights: Vec<(&str, &str)> = d["flights"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["uav"].as_str().unwrap(), f["flight_id"].as_str().unwrap()))
        .collect();
    assert_eq!(flights.len(), 2);
    assert!(flights.contains(&("U1", "F1")) && flights.contains(&("U2", "F7")));

    // Refused requests store nothing.
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    let operator = token(&app.store, Role::Operator, &["S1"], None).await;
    let (s, _) = group(&app, &viewer, json!({"inspection_id": "x"})).await;
    assert_eq!(s, 403);
    let (s, p) = group(
        &app,
        &operator,
        json!({"inspection_id": "bad", "flights": [{"uav": "U1", "flight_id": "F2"}, {"uav": "U1", "flight_id": "F9"}]}),
    )
    .await;
    assert_eq!(s, 422, "{p}");
    assert_eq!(p["errors"][0]["pointer"], "/flights/1", "{p}");
    let (s, _) = app
        .get("/api/v1/sites/S1/inspections/bad", &app.admin)
        .await;
    assert_eq!(s, 404, "nothing of a refused request is stored");
    let (s, p) = group(&app, &operator, json!({"inspection_id": "a/b"})).await;
    assert_eq!(s, 422, "{p}");
    assert_eq!(p["errors"][0]["pointer"], "/inspection_id");
    let (s, _) = group(
        &app,
        &operator,
        json!({"inspection_id": "x", "flights": "F2"}),
    )
    .await;
    assert_eq!(s, 400);

    // The operator puts F2 in the summer inspection and renames it; a new one takes F7.
    let (s, p) = group(
        &app,
        &operator,
        json!({"inspection_id": "2026-summer", "name": "Summer 2026 — plant 8",
               "flights": [{"uav": "U1", "flight_id": "F2"}]}),
    )
    .await;
    assert_eq!(s, 200, "{p}");
    assert_eq!(p["inspection"]["flights"], 3);
    assert_eq!(p["inspection"]["name"], "Summer 2026 — plant 8");
    assert_eq!(p["moved"], json!([]));
    let (s, p) = group(
        &app,
        &operator,
        json!({"inspection_id": "2027-spring", "flights": [{"uav": "U2", "flight_id": "F7"}]}),
    )
    .await;
    assert_eq!(s, 201, "{p}");
    assert_eq!(
        p["moved"],
        json!([{"uav": "U2", "flight_id": "F7", "from": "2026-summer"}])
    );
    assert_eq!(p["inspection"]["name"], "2027-spring");
    assert_eq!(p["inspection"]["coverage"]["polygons"], 0);
    let summer = inspection(&app, "2026-summer").await;
    assert_eq!(summer["inspection"]["flights"], 2);
    assert_eq!(summer["inspection"]["validity"], "unknown");
    assert_eq!(summer["inspection"]["defects"]["total"], 3, "{summer}");
    let flights = app.get_json("/api/v1/sites/S1/flights", &viewer).await;
    let f7 = flights["flights"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["flight_id"] == "F7")
        .unwrap()
        .clone();
    assert_eq!(f7["inspection_id"], "2027-spring");
    let (s, _) = app.get("/api/v1/sites/S1/inspections/nope", &viewer).await;
    assert_eq!(s, 404);
    app.stop().await;
}
