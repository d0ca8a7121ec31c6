//! Capture conditions and validity through the real service, on both stores: flights graded
//! from what their reports measured and from an operator's posted measurement, each defect
//! the best of its flights, the filter, the CSV column, the SCADA count, the site's limits,
//! and two UAVs flying a flight of the same label kept apart.

use crate::helpers::*;
use pvfleet::auth::Role;
use serde_json::{json, Value};

on_both!(
    flights_and_defects_take_their_capture_validity,
    capture_behaves
);

fn det_at(id: &str, east: f64) -> Value {
    let (lat, lon) = at(east, 0.0);
    detection(id, "hotspot_single", 0.8, lat, lon)
}

/// A report of `uav`'s flight `flight` with detections at these eastings and, when given,
/// the report's measured conditions.
fn flight_report(
    id: &str,
    uav: &str,
    flight: &str,
    east: &[f64],
    conditions: Option<Value>,
) -> Value {
    let dets = east
        .iter()
        .enumerate()
        .map(|(i, e)| det_at(&format!("{id}-{i}"), *e))
        .collect();
    let mut r = report(id, "S1", uav, dets);
    r["flight_id"] = json!(flight);
    if let Some(c) = conditions {
        r["conditions"] = c;
    }
    r
}

fn defect_ids(body: &Value) -> Vec<String> {
    body["detections"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["defect_id"].as_str().unwrap().to_string())
        .collect()
}

async fn validity_of(app: &TestApp, id: &str) -> String {
    app.get_json(&format!("/api/v1/sites/S1/defects/{id}"), &app.admin)
        .await["capture_validity"]
        .as_str()
        .unwrap()
        .to_string()
}

async fn flight(app: &TestApp, uav: &str, flight: &str) -> Value {
    let all = app.get_json("/api/v1/sites/S1/flights", &app.admin).await;
    all["flights"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["uav"] == uav && f["flight_id"] == flight)
        .unwrap_or_else(|| panic!("no flight {uav}/{flight} in {all}"))
        .clone()
}

async fn post_conditions(app: &TestApp, path: &str, token: &str, body: Value) -> (u16, Value) {
    let r = app.post(path, token, body.to_string()).await;
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn capture_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let good =
        json!({"irradiance_poa_w_m2": 850.0, "wind_m_s": 2.0, "cloud_okta": 1, "ambient_c": 24.5});
    // U1's flight F1 in good conditions sees A (at 0 m) and D (at 60 m).
    let (s, r1) = app
        .post_report(
            &app.ingest_u1,
            &flight_report("r1", "U1", "F1", &[0.0, 60.0], Some(good)),
        )
        .await;
    assert_eq!(s, 201, "{r1}");
    let [a, d]: [String; 2] = defect_ids(&r1).try_into().unwrap();
    assert_eq!(validity_of(&app, &a).await, "valid");
    let f1 = flight(&app, "U1", "F1").await;
    assert_eq!(f1["validity"], "valid", "{f1}");
    assert_eq!(f1["validity_reasons"], json!([]));
    assert_eq!(f1["conditions"]["effective"]["irradiance_min_w_m2"], 850.0);
    assert_eq!(f1["conditions"]["effective"]["cloud_max_okta"], 1);

    // U2 flies a flight of the same label without conditions: its own row, its own counts.
    let (s, r2) = app
        .post_report(
            &app.ingest_u2,
            &flight_report("r1", "U2", "F1", &[20.0], None),
        )
        .await;
    assert_eq!(s, 201, "{r2}");
    let [b_id]: [String; 1] = defect_ids(&r2).try_into().unwrap();
    let u2f1 = flight(&app, "U2", "F1").await;
    assert_eq!(
        (u2f1["reports"].clone(), u2f1["detections"].clone()),
        (json!(1), json!(1))
    );
    assert_eq!(flight(&app, "U1", "F1").await["detections"], 2);
    assert_eq!(u2f1["validity"], "unknown");
    assert_eq!(u2f1["conditions"], Value::Null);
    assert_eq!(validity_of(&app, &b_id).await, "unknown");

    // U1's flight F2 under too little sun sees C (at 40 m) and A again.
    let dim = json!({"irradiance_poa_w_m2": 450.0});
    let (s, r3) = app
        .post_report(
            &app.ingest_u1,
            &flight_report("r3", "U1", "F2", &[40.0, 0.0], Some(dim)),
        )
        .await;
    assert_eq!(s, 201, "{r3}");
    let ids = defect_ids(&r3);
    let c = ids[0].clone();
    assert_eq!(ids[1], a, "A is seen again");
    let f2 = flight(&app, "U1", "F2").await;
    assert_eq!(f2["validity"], "invalid");
    assert!(
        f2["validity_reasons"][0]
            .as_str()
            .unwrap()
            .starts_with("irradiance 450 W/m² below the minimum of 600"),
        "{f2}"
    );
    assert_eq!(validity_of(&app, &c).await, "invalid");
    // A was also seen in a valid flight: the best of its flights.
    assert_eq!(validity_of(&app, &a).await, "valid");
    let summary = app
        .get_json("/api/v1/scada/sites/S1/summary", &app.admin)
        .await;
    assert_eq!(summary["open_seen_only_in_invalid_flights"], 1, "{summary}");

    // The list filters by it, the CSV carries it.
    let page = app
        .get_json(
            "/api/v1/sites/S1/defects?capture_validity=invalid",
            &app.admin,
        )
        .await;
    let listed: Vec<&str> = page["defects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["defect_id"].as_str().unwrap())
        .collect();
    assert_eq!(listed, [c.as_str()]);
    let (s, bad) = app
        .get(
            "/api/v1/sites/S1/defects?capture_validity=sunny",
            &app.admin,
        )
        .await;
    assert_eq!(s, 422, "{bad}");
    assert!(bad.contains("capture_validity"), "{bad}");
    let (s, csv) = app
        .get(
            "/api/v1/sites/S1/defects.csv?capture_validity=invalid,unknown",
            &app.admin,
        )
        .await;
    assert_eq!(s, 200);
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == "capture_validity")
        .unwrap();
    let mut rows: Vec<(String, String)> = lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].to_string(), f[col].to_string())
        })
        .collect();
    rows.sort();
    let mut expected = vec![
        (c.clone(), "invalid".to_string()),
        (b_id.clone(), "unknown".to_string()),
    ];
    expected.sort();
    assert_eq!(rows, expected);

    // Bad posts change nothing and name each bad member.
    let path = "/api/v1/sites/S1/flights/F2/conditions?uav=U1";
    let (s, p) = post_conditions(
        &app,
        path,
        &app.admin,
        json!({"cloud_okta": 11, "wind_m_s": "calm"}),
    )
    .await;
    assert_eq!(s, 422, "{p}");
    let pointers: Vec<&str> = p["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["pointer"].as_str().unwrap())
        .collect();
    assert!(
        pointers.contains(&"/cloud_okta") && pointers.contains(&"/wind_m_s"),
        "{p}"
    );
    let (s, p) = post_conditions(&app, path, &app.admin, json!({})).await;
    assert_eq!(s, 422, "{p}");
    // Unknown members are refused (they would be kept with NUL and all: schemathesis).
    let (s, p) = post_conditions(
        &app,
        path,
        &app.admin,
        json!({"wind_m_s": 1.0, "sunny": "y\u{0}es"}),
    )
    .await;
    assert_eq!(s, 422, "{p}");
    assert_eq!(p["errors"][0]["pointer"], "/sunny");
    // A control character in the path is refused at the edge, never a server error.
    let (s, p) = post_conditions(
        &app,
        "/api/v1/sites/S1/flights/F%002/conditions",
        &app.admin,
        json!({"wind_m_s": 1.0}),
    )
    .await;
    assert_eq!(s, 422, "{p}");
    let (s, _) = post_conditions(
        &app,
        "/api/v1/sites/S1/flights/F9/conditions",
        &app.admin,
        json!({"wind_m_s": 1.0}),
    )
    .await;
    assert_eq!(s, 404);
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    let (s, _) = post_conditions(&app, path, &viewer, json!({"irradiance_poa_w_m2": 820.0})).await;
    assert_eq!(s, 403);
    assert_eq!(flight(&app, "U1", "F2").await["validity"], "invalid");

    // A pyranometer's reading for F2: the flight and C become valid.
    let operator = token(&app.store, Role::Operator, &["S1"], None).await;
    let (s, p) =
        post_conditions(&app, path, &operator, json!({"irradiance_poa_w_m2": 820.0})).await;
    assert_eq!(s, 200, "{p}");
    assert_eq!(p["flights"][0]["validity"], "valid", "{p}");
    assert_eq!(
        p["flights"][0]["conditions"]["posted"]["irradiance_poa_w_m2"],
        820.0
    );
    assert_eq!(
        p["flights"][0]["conditions"]["reported"]["irradiance_min_w_m2"],
        450.0
    );
    assert!(p["defects_regraded"].as_u64().unwrap() >= 2, "{p}");
    assert_eq!(validity_of(&app, &c).await, "valid");
    let summary = app
        .get_json("/api/v1/scada/sites/S1/summary", &app.admin)
        .await;
    assert_eq!(summary["open_seen_only_in_invalid_flights"], 0);

    // A later report of F1 measures a cloud: F1 turns invalid, and with it D (seen only in
    // F1, not in this report); A keeps F2's posted grade.
    let cloud = json!({"irradiance_poa_w_m2": 520.0, "cloud_okta": 5});
    let (s, r4) = app
        .post_report(
            &app.ingest_u1,
            &flight_report("r4", "U1", "F1", &[], Some(cloud)),
        )
        .await;
    assert_eq!(s, 201, "{r4}");
    let f1 = flight(&app, "U1", "F1").await;
    assert_eq!(f1["validity"], "invalid", "{f1}");
    assert_eq!(f1["conditions"]["effective"]["irradiance_min_w_m2"], 520.0);
    assert_eq!(f1["conditions"]["effective"]["irradiance_max_w_m2"], 850.0);
    assert_eq!(validity_of(&app, &d).await, "invalid");
    assert_eq!(validity_of(&app, &a).await, "valid");

    // The site's limits: refused out of order, by pointer; applied, they regrade flights.
    let (s, p) = app
        .patch(
            "/api/v1/admin/sites/S1",
            &app.admin,
            json!({"capture_limits": {"irradiance_marginal_w_m2": 300.0}}),
        )
        .await;
    assert_eq!(s, 422, "{p}");
    assert_eq!(
        p["errors"][0]["pointer"],
        "/capture_limits/irradiance_marginal_w_m2"
    );
    let (s, p) = app
        .patch(
            "/api/v1/admin/sites/S1",
            &app.admin,
            json!({"capture_limits": {"irradiance_min_w_m2": 400.0, "cloud_max_okta": 6}}),
        )
        .await;
    assert_eq!(s, 200, "{p}");
    assert_eq!(p["capture_limits"]["irradiance_min_w_m2"], 400.0);
    assert_eq!(p["capture_limits"]["wind_max_m_s"], 7.8);
    assert!(p["flights_regraded"].as_u64().unwrap() >= 1, "{p}");
    assert_eq!(flight(&app, "U1", "F1").await["validity"], "marginal");
    assert_eq!(validity_of(&app, &d).await, "marginal");

    // A recluster re-derives every defect: validity follows from the flights again.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            json!({}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    assert_eq!(validity_of(&app, &d).await, "marginal");
    assert_eq!(validity_of(&app, &b_id).await, "unknown");
    app.stop().await;
}
