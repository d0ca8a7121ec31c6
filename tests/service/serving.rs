//! Serving: the defect list (filters, order, cursors), the operator workflow, SCADA polling,
//! exports, and the site, flight and UAV views, against real PostGIS.

use crate::helpers::*;
use pvfleet::auth::Role;
use serde_json::{json, Value};
use std::collections::HashSet;

/// A site S1 with `n` defects 5 m apart in a row, alternating classes, each seen once by
/// U1 on flight U1-f1, temperatures rising by 1 °C.
async fn site_with_defects(app: &TestApp, n: usize) -> Vec<Value> {
    let dets: Vec<Value> = (0..n)
        .map(|i| {
            let p = at(5.0 * i as f64, 0.0);
            let class = if i % 2 == 0 {
                "hotspot_single"
            } else {
                "Diode"
            };
            let mut d = detection(
                &format!("d{i}"),
                class,
                0.5 + 0.4 * (i as f64 / n as f64),
                p.0,
                p.1,
            );
            d["temp_C"] = json!(50.0 + i as f64);
            d["captured_utc"] = json!(format!("2025-09-30T10:{:02}:00Z", i % 60));
            d
        })
        .collect();
    let (status, res) = app
        .post_report(&app.ingest_u1, &report("r-many", "S1", "U1", dets))
        .await;
    assert_eq!(status, 201, "{res}");
    res["detections"].as_array().unwrap().clone()
}

#[tokio::test]
async fn the_list_filters_sorts_and_pages_without_gaps_or_repeats() {
    let app = spawn_app().await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    site_with_defects(&app, 25).await;
    // Every page of 7, newest first, joined, is every defect exactly once, in order.
    let mut seen = Vec::new();
    let mut path = "/api/v1/sites/S1/defects?limit=7&sort=-temp_peak_c".to_string();
    loop {
        let page = app.get_json(&path, &viewer).await;
        let defects = page["defects"].as_array().unwrap();
        assert!(defects.len() <= 7);
        seen.extend(defects.iter().map(|d| {
            (
                d["defect_id"].as_str().unwrap().to_string(),
                d["temp_peak_c"].as_f64().unwrap(),
            )
        }));
        match page["next"].as_str() {
            Some(next) => path = next.to_string(),
            None => break,
        }
    }
    assert_eq!(seen.len(), 25);
    assert_eq!(seen.iter().map(|s| &s.0).collect::<HashSet<_>>().len(), 25);
    assert!(
        seen.windows(2).all(|w| w[0].1 >= w[1].1),
        "descending temperature"
    );
    // Filters.
    let hot = app
        .get_json(
            "/api/v1/sites/S1/defects?class=hotspot_single&limit=1000",
            &viewer,
        )
        .await;
    assert_eq!(hot["defects"].as_array().unwrap().len(), 13);
    assert!(hot["defects"]
        .as_array()
        .unwrap()
        .iter()
        .all(|d| d["class"] == "hotspot_single"));
    let confident = app
        .get_json("/api/v1/sites/S1/defects?min_conf=0.7&limit=1000", &viewer)
        .await;
    assert!(confident["defects"]
        .as_array()
        .unwrap()
        .iter()
        .all(|d| d["conf_max"].as_f64().unwrap() >= 0.7));
    // bbox is min_lon,min_lat,max_lon,max_lat; at() gives (lat, lon).
    let (sw, ne) = (at(-1.0, -1.0), at(11.0, 1.0));
    let boxed = app
        .get_json(
            &format!(
                "/api/v1/sites/S1/defects?bbox={},{},{},{}",
                sw.1, sw.0, ne.1, ne.0
            ),
            &viewer,
        )
        .await;
    assert_eq!(
        boxed["defects"].as_array().unwrap().len(),
        3,
        "defects at 0, 5 and 10 m"
    );
    let by_flight = app
        .get_json(
            "/api/v1/sites/S1/defects?flight=U1-f1&uav=U1&limit=1000",
            &viewer,
        )
        .await;
    assert_eq!(by_flight["defects"].as_array().unwrap().len(), 25);
    let none = app
        .get_json("/api/v1/sites/S1/defects?uav=U2", &viewer)
        .await;
    assert_eq!(none["defects"].as_array().unwrap().len(), 0);
    // Bad parameters: 422 naming each.
    let (status, text) = app
        .get(
            "/api/v1/sites/S1/defects?severity=hot&limit=5000&colour=red",
            &viewer,
        )
        .await;
    assert_eq!(status, 422, "{text}");
    let v: Value = serde_json::from_str(&text).unwrap();
    let pointers: Vec<&str> = v["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["pointer"].as_str().unwrap())
        .collect();
    assert_eq!(pointers, ["/severity", "/limit", "/colour"]);
    // Another site's token sees nothing of S1.
    let other = token(&app.store, Role::Viewer, &["S2"], None).await;
    assert_eq!(app.get("/api/v1/sites/S1/defects", &other).await.0, 403);
    assert_eq!(
        app.get("/api/v1/sites/NOPE/defects", &app.admin).await.0,
        404
    );
    app.stop().await;
}

#[tokio::test]
async fn operators_move_defects_through_the_workflow_with_an_audit_trail() {
    let app = spawn_app().await;
    let operator = token(&app.store, Role::Operator, &["S1"], None).await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    let dets = site_with_defects(&app, 2).await;
    let id = dets[0]["defect_id"].as_str().unwrap().to_string();
    let path = format!("/api/v1/defects/{id}");
    let (s, _) = app
        .patch(&path, &viewer, json!({"status": "acknowledged"}))
        .await;
    assert_eq!(s, 403, "a viewer may not change status");
    let (s, v) = app
        .patch(
            &path,
            &operator,
            json!({"status": "acknowledged", "comment": "seen on dashboard", "by": "Ana"}),
        )
        .await;
    assert_eq!(
        (s, v["status"].as_str()),
        (200, Some("acknowledged")),
        "{v}"
    );
    let (s, v) = app
        .patch(
            &path,
            &operator,
            json!({"status": "dispatched", "expected_status": "open"}),
        )
        .await;
    assert_eq!(s, 409, "someone else moved it first: {v}");
    let (s, _) = app
        .patch(&path, &operator, json!({"status": "resolved"}))
        .await;
    assert_eq!(s, 200);
    let (s, v) = app
        .patch(&path, &operator, json!({"status": "dispatched"}))
        .await;
    assert_eq!(s, 409, "a resolved defect only reopens: {v}");
    let (s, v) = app
        .patch(&path, &operator, json!({"status": "fixed", "colour": 1}))
        .await;
    assert_eq!(s, 400, "unknown body field: {v}");
    let (s, v) = app
        .patch(&path, &operator, json!({"status": "fixed"}))
        .await;
    assert_eq!(
        (s, v["errors"][0]["pointer"].as_str()),
        (422, Some("/status")),
        "{v}"
    );
    // Observed again after it was resolved: it reopens, with an event and an audit entry.
    let p = at(0.0, 0.0);
    let again = report(
        "r-again",
        "S1",
        "U2",
        vec![detection("x", "hotspot_single", 0.9, p.0, p.1)],
    );
    let ingest_u2 = app.ingest_u2.clone();
    let (s, _) = app.post_report(&ingest_u2, &again).await;
    assert_eq!(s, 201);
    let d = app.get_json(&path, &viewer).await;
    assert_eq!(d["status"], "open");
    let history: Vec<(String, String, String)> = d["status_history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| {
            (
                h["from"].as_str().unwrap().into(),
                h["to"].as_str().unwrap().into(),
                h["by"].as_str().unwrap().into(),
            )
        })
        .collect();
    assert_eq!(history.len(), 3, "{history:?}");
    assert_eq!(
        (history[0].1.as_str(), history[1].1.as_str()),
        ("acknowledged", "resolved")
    );
    assert!(history[0].2.starts_with("Ana (token "), "{history:?}");
    assert_eq!(
        (
            history[2].0.as_str(),
            history[2].1.as_str(),
            history[2].2.as_str()
        ),
        ("resolved", "open", "pvfleet")
    );
    let events: Vec<(String, Option<bool>)> = sqlx::query_as(
        "SELECT event, (payload->>'reopened')::bool FROM alarm_journal WHERE defect_id = $1 ORDER BY seq",
    )
    .bind(&id)
    .fetch_all(app.pool())
    .await
    .unwrap();
    let names: Vec<&str> = events.iter().map(|e| e.0.as_str()).collect();
    assert_eq!(names, ["raised", "updated", "cleared", "raised"]);
    assert_eq!(events[3].1, Some(true));
    app.stop().await;
}

#[tokio::test]
async fn a_scada_poller_never_misses_or_repeats_an_event() {
    let app = spawn_app().await;
    let scada = token(&app.store, Role::Scada, &["S1"], None).await;
    site_with_defects(&app, 9).await;
    let mut seqs = Vec::new();
    let mut after = 0;
    loop {
        let v = app
            .get_json(
                &format!("/api/v1/scada/sites/S1/alarms?after_seq={after}&limit=4"),
                &scada,
            )
            .await;
        let events = v["events"].as_array().unwrap();
        for e in events {
            seqs.push(e["seq"].as_i64().unwrap());
            assert_eq!(e["event"], "raised");
            assert_eq!(e["event_code"], 1);
            let class_code = e["class_code"].as_u64().unwrap();
            assert_eq!(
                e["alarm_code"].as_u64().unwrap(),
                class_code * 10 + e["coa"].as_u64().unwrap()
            );
        }
        if events.is_empty() {
            break;
        }
        after = v["last_seq"].as_i64().unwrap();
    }
    assert_eq!(seqs, (1..=9).collect::<Vec<i64>>());
    let (status, csv) = app
        .get("/api/v1/scada/sites/S1/alarms.csv?after_seq=7", &scada)
        .await;
    assert_eq!(status, 200);
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "seq,at,event,event_code,alarm_code,defect_id,class,class_code,coa,severity,temp_peak_c"
    );
    assert_eq!(lines.len(), 3, "{csv}");
    assert!(lines[1].starts_with("8,"));
    let s = app.get_json("/api/v1/scada/sites/S1/summary", &scada).await;
    assert_eq!(s["open_alarms"], 9);
    assert_eq!(s["open_thermal"], 9);
    assert_eq!(s["highest_temp_c"], 58.0);
    assert_eq!(s["last_seq"], 9);
    assert_eq!(s["open_by_class"]["hotspot_single"], 5);
    assert!(s["heartbeat"].as_i64().unwrap() > 1_700_000_000);
    let (status, csv) = app.get("/api/v1/scada/sites/S1/summary.csv", &scada).await;
    assert_eq!(status, 200);
    assert!(csv.lines().any(|l| l == "open_alarms,9"), "{csv}");
    assert!(
        csv.lines().any(|l| l == "open_by_class.substring_open,4"),
        "{csv}"
    );
    // A SCADA token reads alarms only.
    assert_eq!(app.get("/api/v1/sites/S1/defects", &scada).await.0, 403);
    assert_eq!(
        app.get("/api/v1/scada/sites/S1/alarms?after_seq=-1", &scada)
            .await
            .0,
        422
    );
    let s2 = token(&app.store, Role::Scada, &["S2"], None).await;
    assert_eq!(app.get("/api/v1/scada/sites/S1/summary", &s2).await.0, 403);
    app.stop().await;
}

#[tokio::test]
async fn exports_carry_every_matching_defect() {
    let app = spawn_app().await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    site_with_defects(&app, 30).await;
    let (status, text) = app
        .get(
            "/api/v1/sites/S1/defects.geojson?class=substring_open",
            &viewer,
        )
        .await;
    assert_eq!(status, 200, "{text}");
    let fc: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(fc["type"], "FeatureCollection");
    let features = fc["features"].as_array().unwrap();
    assert_eq!(features.len(), 15);
    assert!(features.iter().all(
        |f| f["properties"]["class"] == "substring_open" && f["properties"]["status"] == "open"
    ));
    let (status, kml) = app.get("/api/v1/sites/S1/defects.kml", &viewer).await;
    assert_eq!(status, 200);
    assert_eq!(kml.matches("<Placemark").count(), 30);
    assert!(kml.trim_end().ends_with("</kml>"));
    let (status, csv) = app
        .get("/api/v1/sites/S1/defects.csv?min_conf=0.8", &viewer)
        .await;
    assert_eq!(status, 200);
    let rows: Vec<&str> = csv.lines().collect();
    assert!(rows[0].starts_with("id,class,label,severity,coa,conf_max,temp_peak_c,delta_t_k,"));
    let expected = app
        .get_json("/api/v1/sites/S1/defects?min_conf=0.8&limit=1000", &viewer)
        .await;
    assert_eq!(
        rows.len() - 1,
        expected["defects"].as_array().unwrap().len()
    );
    // Google Earth sends no headers: the token may come as access_token.
    let r = app
        .http
        .get(app.url(&format!(
            "/api/v1/sites/S1/defects.kml?access_token={viewer}&class=hotspot_single"
        )))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.text().await.unwrap().matches("<Placemark").count(), 15);
    let r = app
        .http
        .get(app.url("/api/v1/sites/S1/defects.kml"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    app.stop().await;
}

#[tokio::test]
async fn site_flight_and_uav_views_count_what_was_seen() {
    let app = spawn_app().await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    site_with_defects(&app, 6).await;
    let sites = app.get_json("/api/v1/sites", &viewer).await;
    let ids: Vec<&str> = sites["sites"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["site_id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["S1"], "a viewer of S1 sees S1 only");
    assert_eq!(
        app.get_json("/api/v1/sites", &app.admin).await["sites"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    let s = app.get_json("/api/v1/sites/S1", &viewer).await;
    assert_eq!(s["open_defects"], 6);
    assert_eq!(s["open_by_class"]["hotspot_single"], 3);
    assert_eq!(s["open_by_severity"]["thermal"], 6);
    assert_eq!(s["by_status"]["open"], 6);
    // 3 × 0.05 + 3 × 0.333 of a 400 W module.
    assert_eq!(
        s["estimated_affected_kw"].as_f64().unwrap(),
        ((3.0 * 0.05 + 3.0 * 0.333) * 0.4 * 1000.0_f64).round() / 1000.0
    );
    let f = app.get_json("/api/v1/sites/S1/flights", &viewer).await;
    let flights = f["flights"].as_array().unwrap();
    assert_eq!(flights.len(), 1);
    assert_eq!(
        (
            flights[0]["flight_id"].as_str(),
            flights[0]["detections"].as_i64(),
            flights[0]["defects"].as_i64()
        ),
        (Some("U1-f1"), Some(6), Some(6))
    );
    let bbox = flights[0]["coverage"]["bbox"].as_array().unwrap();
    assert!(bbox[0].as_f64().unwrap() < bbox[2].as_f64().unwrap());
    let u = app.get_json("/api/v1/sites/S1/uavs", &viewer).await;
    let uavs = u["uavs"].as_array().unwrap();
    assert_eq!(uavs.len(), 2);
    assert_eq!(
        (uavs[0]["uav"].as_str(), uavs[0]["detections"].as_i64()),
        (Some("U1"), Some(6))
    );
    assert_eq!(uavs[1]["reports"], 0);
    app.stop().await;
}

#[tokio::test]
async fn delta_t_grades_severity_under_the_sites_thresholds() {
    let app = spawn_app().await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    let (a, b, c) = (at(0.0, 0.0), at(10.0, 0.0), at(20.0, 0.0));
    let mut mild = detection("mild", "hotspot_single", 0.9, a.0, a.1);
    mild["temp_C"] = json!(45.0);
    mild["ref_temp_C"] = json!(40.0);
    let mut hot = detection("hot", "hotspot_single", 0.9, b.0, b.1);
    hot["temp_C"] = json!(80.0);
    hot["ref_temp_C"] = json!(40.0);
    let mut dim = detection("dim", "hotspot_single", 0.9, c.0, c.1);
    dim["temp_C"] = json!(60.0);
    dim["ref_temp_C"] = json!(40.0);
    dim["irradiance_Wm2"] = json!(500.0); // 20 K at 500 W/m² is 40 K at 1000 W/m²
    let (s, res) = app
        .post_report(
            &app.ingest_u1,
            &report("r-dt", "S1", "U1", vec![mild, hot, dim]),
        )
        .await;
    assert_eq!(s, 201, "{res}");
    let v = app
        .get_json("/api/v1/sites/S1/defects?sort=delta_t_k", &viewer)
        .await;
    let got: Vec<(f64, &str)> = v["defects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            (
                d["delta_t_k"].as_f64().unwrap(),
                d["severity"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(got, [(5.0, "none"), (40.0, "safety"), (40.0, "safety")]);
    app.stop().await;
}

#[tokio::test]
async fn changing_a_sites_thresholds_regrades_and_journals() {
    let app = spawn_app().await;
    let scada = token(&app.store, Role::Scada, &["S1"], None).await;
    let a = at(0.0, 0.0);
    let mut d = detection("d", "hotspot_single", 0.9, a.0, a.1);
    d["temp_C"] = json!(70.0);
    d["ref_temp_C"] = json!(40.0); // ΔT 30 K: CoA 2 under the default 10/40 K
    let (s, _) = app
        .post_report(&app.ingest_u1, &report("r", "S1", "U1", vec![d]))
        .await;
    assert_eq!(s, 201);
    let path = "/api/v1/admin/sites/S1";
    let r = app
        .http
        .patch(app.url(path))
        .bearer_auth(&app.admin)
        .body(json!({"coa3_delta_t_k": 25.0, "module_power_w": 550.0}).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(
        (v["escalated"].as_u64(), v["eased"].as_u64()),
        (Some(1), Some(0)),
        "{v}"
    );
    let alarms = app.get_json("/api/v1/scada/sites/S1/alarms", &scada).await;
    let events: Vec<&str> = alarms["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["event"].as_str().unwrap())
        .collect();
    assert_eq!(events, ["raised", "escalated"]);
    assert_eq!(alarms["events"][1]["severity"], "safety");
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(site["settings"]["coa3_delta_t_k"], 25.0);
    assert_eq!(site["settings"]["module_power_w"], 550.0);
    // Thresholds out of order are refused, naming the field, and change nothing.
    let r = app
        .http
        .patch(app.url(path))
        .bearer_auth(&app.admin)
        .body(json!({"coa2_delta_t_k": 30.0}).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["errors"][0]["pointer"], "/coa2_delta_t_k");
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(site["settings"]["coa2_delta_t_k"], 10.0);
    // Only an admin may.
    let operator = token(&app.store, Role::Operator, &["S1"], None).await;
    let r = app
        .http
        .patch(app.url(path))
        .bearer_auth(&operator)
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    app.stop().await;
}

#[tokio::test]
async fn a_nul_byte_in_a_url_is_a_named_problem_not_a_server_error() {
    // Found by schemathesis: PostgreSQL text cannot hold NUL, so lookups failed with 500.
    let app = spawn_app().await;
    let (status, text) = app
        .get("/api/v1/sites/S1/flights?uav=U%001", &app.admin)
        .await;
    assert_eq!(status, 422, "{text}");
    let v: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["errors"][0]["pointer"], "/uav");
    let (status, _) = app.get("/api/v1/reports/r%00?uav=U1", &app.admin).await;
    assert_eq!(status, 422);
    let (status, _) = app
        .get("/api/v1/sites/S1/defects?flight=f%00", &app.admin)
        .await;
    assert_eq!(status, 422);
    app.stop().await;
}
