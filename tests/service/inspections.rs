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
            layout_geojson(10).to_string(),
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
    // NUL and other control characters never reach the database (schemathesis found it).
    let (s, p) = group(
        &app,
        &operator,
        json!({"inspection_id": "x", "flights": [{"uav": "U1\u{0}", "flight_id": "F2"}]}),
    )
    .await;
    assert_eq!(s, 422, "{p}");
    assert_eq!(p["errors"][0]["pointer"], "/flights/0/uav");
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

    // Taken out again: F2 belongs to no inspection; a second time, or another's, is 404.
    let delete = |path: &str, token: &str| {
        app.http
            .delete(app.url(path))
            .bearer_auth(token.to_string())
            .send()
    };
    let path = "/api/v1/sites/S1/inspections/2026-summer/flights/F2?uav=U1";
    assert_eq!(delete(path, &viewer).await.unwrap().status(), 403);
    assert_eq!(delete(path, &operator).await.unwrap().status(), 204);
    assert_eq!(delete(path, &operator).await.unwrap().status(), 404);
    let wrong = "/api/v1/sites/S1/inspections/2027-spring/flights/F1";
    assert_eq!(delete(wrong, &operator).await.unwrap().status(), 404);
    let summer = inspection(&app, "2026-summer").await;
    assert_eq!(summer["inspection"]["flights"], 1, "{summer}");
    let flights = app.get_json("/api/v1/sites/S1/flights", &viewer).await;
    let f2 = flights["flights"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["flight_id"] == "F2")
        .unwrap()
        .clone();
    assert_eq!(f2["inspection_id"], Value::Null);
    app.stop().await;
}

on_both!(two_inspections_compare_defect_by_defect, comparison_behaves);

/// A report of U1's flight `flight` in inspection `inspection`: detections at these
/// eastings with these ΔT, and coverage strips.
fn survey(
    id: &str,
    flight: &str,
    inspection: &str,
    dets: &[(f64, f64)],
    strips: &[(f64, f64)],
) -> Value {
    let dets = dets
        .iter()
        .enumerate()
        .map(|(i, (e, dt))| {
            let (lat, lon) = at(*e, 0.0);
            let mut d = detection(&format!("{id}-{i}"), "hotspot_single", 0.8, lat, lon);
            d["ref_temp_C"] = json!(70.0 - dt);
            d
        })
        .collect();
    let mut r = report(id, "S1", "U1", dets);
    r["flight_id"] = json!(flight);
    r["inspection_id"] = json!(inspection);
    let polygons: Vec<Value> = strips
        .iter()
        .map(|(a, b)| strip(*a, *b)[0].clone())
        .collect();
    r["coverage_wgs84"] = json!(polygons);
    r
}

async fn comparison_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let y1 = survey(
        "y1",
        "F1",
        "2025",
        &[
            (0.0, 12.0),
            (10.0, 12.0),
            (20.0, 20.0),
            (30.0, 38.0),
            (40.0, 15.0),
            (50.0, 15.0),
        ],
        &[(-5.0, 60.0)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &y1).await.0, 201);
    // A year later: 0 m as it was, 10 m 6 K hotter, 20 m 6 K cooler, 30 m past 40 K (CoA
    // 3), 40 m not looked at, 50 m looked at and gone, a new one at 25 m.
    let y2 = survey(
        "y2",
        "F2",
        "2026",
        &[
            (0.0, 14.0),
            (10.0, 18.0),
            (20.0, 14.0),
            (30.0, 41.0),
            (25.0, 12.0),
        ],
        &[(-5.0, 35.0), (45.0, 60.0)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &y2).await.0, 201);
    let c = app
        .get_json("/api/v1/sites/S1/inspections/2025/compare/2026", &app.admin)
        .await;
    assert_eq!(
        c["counts"],
        json!({"new": 1, "persisting": 1, "worsened": 2, "improved": 1, "resolved": 1, "not_covered": 1}),
        "{c}"
    );
    let change_at = |east: f64| -> String {
        let (lat, lon) = at(east, 0.0);
        c["defects"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| {
                (d["centroid_wgs84"][0].as_f64().unwrap() - lat).abs() < 1e-6
                    && (d["centroid_wgs84"][1].as_f64().unwrap() - lon).abs() < 1e-6
            })
            .unwrap_or_else(|| panic!("no defect at {east} m: {c}"))["change"]
            .as_str()
            .unwrap()
            .to_string()
    };
    for (east, change) in [
        (0.0, "persisting"),
        (10.0, "worsened"),
        (20.0, "improved"),
        (30.0, "worsened"),
        (40.0, "not_covered"),
        (50.0, "resolved"),
        (25.0, "new"),
    ] {
        assert_eq!(change_at(east), change, "at {east} m");
    }
    let thirty = c["defects"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["b"]["delta_t_k"] == 41.0)
        .unwrap();
    assert_eq!(
        (thirty["a"]["coa"].clone(), thirty["b"]["coa"].clone()),
        (json!(2), json!(3))
    );
    // A larger step: 6 K is no longer worse or better; the CoA rise still is.
    let wide = app
        .get_json(
            "/api/v1/sites/S1/inspections/2025/compare/2026?step_k=10",
            &app.admin,
        )
        .await;
    assert_eq!(wide["counts"]["worsened"], 1);
    assert_eq!(wide["counts"]["persisting"], 3);
    // The other way round: what was new is gone (its place was imaged by 2025).
    let back = app
        .get_json("/api/v1/sites/S1/inspections/2026/compare/2025", &app.admin)
        .await;
    assert_eq!(back["counts"]["resolved"], 1);
    assert_eq!(back["counts"]["new"], 2);
    assert_eq!(back["counts"]["improved"], 2);
    // CSV, one row per defect.
    let (s, csv) = app
        .get(
            "/api/v1/sites/S1/inspections/2025/compare/2026?format=csv",
            &app.admin,
        )
        .await;
    assert_eq!(s, 200);
    let lines: Vec<&str> = csv.lines().collect();
    assert!(
        lines[0].starts_with("defect_id,class,lat,lon,change,"),
        "{csv}"
    );
    assert_eq!(lines.len(), 8);
    assert_eq!(lines.iter().filter(|l| l.contains(",worsened,")).count(), 2);
    // A map of the changes.
    let (s, svg) = app
        .get(
            "/api/v1/sites/S1/inspections/2025/compare/2026?format=svg",
            &app.admin,
        )
        .await;
    assert_eq!(s, 200);
    for entry in [
        "new (1)",
        "persisting (1)",
        "worsened (2)",
        "improved (1)",
        "resolved (1)",
        "not covered (1)",
    ] {
        assert!(svg.contains(entry), "{entry} not in the map: {svg}");
    }
    // Bad requests name what is wrong.
    for (q, pointer) in [
        ("?step_k=0", "/step_k"),
        ("?format=xml", "/format"),
        ("?include_transient=maybe", "/include_transient"),
        ("?colour=1", "/colour"),
    ] {
        let (s, body) = app
            .get(
                &format!("/api/v1/sites/S1/inspections/2025/compare/2026{q}"),
                &app.admin,
            )
            .await;
        assert_eq!(s, 422, "{q}: {body}");
        assert!(body.contains(pointer), "{q}: {body}");
    }
    let (s, _) = app
        .get("/api/v1/sites/S1/inspections/2025/compare/2099", &app.admin)
        .await;
    assert_eq!(s, 404);
    app.stop().await;
}

on_both!(
    an_inspection_reports_as_pdf_with_the_apis_counts,
    pdf_behaves
);

/// The text of a PDF (poppler's pdftotext), white space collapsed.
fn pdf_text(pdf: &[u8]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.pdf");
    std::fs::write(&path, pdf).unwrap();
    let out = std::process::Command::new("pdftotext")
        .arg("-layout")
        .arg(&path)
        .arg("-")
        .output()
        .unwrap_or_else(|e| {
            panic!("pdftotext (Debian poppler-utils) is needed; scripts/test installs it: {e}")
        });
    assert!(
        out.status.success(),
        "pdftotext: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

async fn pdf_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let mut y1 = survey(
        "y1",
        "F1",
        "2025",
        &[(0.0, 12.0), (10.0, 45.0), (20.0, 5.0)],
        &[(-5.0, 30.0)],
    );
    y1["conditions"] = json!({"irradiance_poa_w_m2": 650.0, "wind_m_s": 2.0});
    assert_eq!(app.post_report(&app.ingest_u1, &y1).await.0, 201);
    let mut y2 = survey(
        "y2",
        "F2",
        "2026",
        &[(0.0, 18.0), (10.0, 46.0)],
        &[(-5.0, 30.0)],
    );
    y2["conditions"] = json!({"irradiance_poa_w_m2": 880.0});
    y2["ts_utc"] = json!("2026-09-30T10:12:33Z");
    assert_eq!(app.post_report(&app.ingest_u1, &y2).await.0, 201);

    let r = app
        .http
        .get(app.url("/api/v1/sites/S1/inspections/2026/report.pdf"))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/pdf");
    let pdf = r.bytes().await.unwrap();
    assert!(pdf.starts_with(b"%PDF-"));
    let text = pdf_text(&pdf);
    let api = inspection(&app, "2026").await;
    let i = &api["inspection"];
    for want in [
        "Thermographic inspection report".to_string(),
        "Plant one (S1)".to_string(),
        "Inspection 2026 (2026)".to_string(),
        format!("Defects seen {} (", i["defects"]["total"]),
        format!("Validity: {}", i["validity"]),
        "Irradiance (module plane) 880 W/m²".to_string(),
        "Compared with the previous inspection: 2025 (2025)".to_string(),
        // ΔT at 1000 W/m²: 18.5 → 20.5 K persists, 69.2 → 52.3 K improved.
        "worsened 0".to_string(),
        "improved 1".to_string(),
        "persisting 1".to_string(),
        "resolved 1".to_string(),
        "Map of the defects by CoA".to_string(),
        // The map grades as the tables do: by this inspection's own sightings.
        "CoA from this inspection's sightings".to_string(),
        "What became of each defect since 2025 (2025)".to_string(),
        "Defects of CoA 2 and 3 (2 listed, worst first)".to_string(),
    ] {
        let want = want.replace('"', "");
        assert!(text.contains(&want), "{want:?} not in the PDF: {text}");
    }
    // The summary's total row is the API's count by severity.
    let s = &i["defects"]["by_severity"];
    let total_row = format!(
        "all classes {} {} {} {}",
        s["none"], s["thermal"], s["safety"], i["defects"]["total"]
    );
    assert!(text.contains(&total_row), "{total_row:?} not in: {text}");
    // The first inspection has nothing before it; an unknown one is 404.
    let r = app
        .http
        .get(app.url("/api/v1/sites/S1/inspections/2025/report.pdf"))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    let first = pdf_text(&r.bytes().await.unwrap());
    assert!(!first.contains("Compared with the previous"), "{first}");
    assert!(first.contains("Validity: marginal"), "{first}");
    let (s, _) = app
        .get("/api/v1/sites/S1/inspections/nope/report.pdf", &app.admin)
        .await;
    assert_eq!(s, 404);
    app.stop().await;
}
