//! Evidence across flights through the real service, on both stores: coverage that looked
//! and did not see, within-flight frame counts, the states they give, the filter, the flat
//! formats and the SCADA journal.

use crate::helpers::*;
use pvfleet::store::Store;
use serde_json::{json, Value};

on_both!(evidence_follows_coverage_and_frames, evidence_behaves);
on_both!(reports_without_coverage_guess_nothing, no_coverage_behaves);

/// A square coverage ring of half-size `half` m around a point of the test plant.
fn square(east: f64, north: f64, half: f64) -> Value {
    let ring: Vec<[f64; 2]> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
        .iter()
        .map(|(dx, dy)| {
            let (lat, lon) = at(east + dx * half, north + dy * half);
            [lat, lon]
        })
        .collect();
    json!(ring)
}

fn det_at(id: &str, east: f64, north: f64) -> Value {
    let (lat, lon) = at(east, north);
    detection(id, "hotspot_single", 0.8, lat, lon)
}

/// A report of `uav`'s flight `flight` that imaged the 100 m square around the origin.
fn flight_report(id: &str, uav: &str, flight: &str, dets: Vec<Value>) -> Value {
    let mut r = report(id, "S1", uav, dets);
    r["flight_id"] = json!(flight);
    r["coverage_wgs84"] = json!([square(0.0, 0.0, 50.0)]);
    r
}

async fn evidence_of(app: &TestApp, id: &str) -> Value {
    app.get_json(&format!("/api/v1/defects/{id}"), &app.admin)
        .await["evidence"]
        .clone()
}

async fn evidence_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    // Flight 0 looks at the east of the square first (x 5..45 m) and sees only a far corner.
    let mut f0 = flight_report("f0", "U1", "f0", vec![det_at("far", 45.0, 45.0)]);
    f0["coverage_wgs84"] = json!([square(25.0, 0.0, 20.0)]);
    let (s, _) = app.post_report(&app.ingest_u1, &f0).await;
    assert_eq!(s, 201);
    // Flight 1: a glare at (10, 0) and a defect at (-10, 0).
    let (s, first) = app
        .post_report(
            &app.ingest_u1,
            &flight_report(
                "f1",
                "U1",
                "f1",
                vec![det_at("g", 10.0, 0.0), det_at("d", -10.0, 0.0)],
            ),
        )
        .await;
    assert_eq!(s, 201, "{first}");
    let glare = first["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let real = first["detections"][1]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    // Coverage that came before the glare was first seen counts: two flights imaged it.
    let e = evidence_of(&app, &glare).await;
    assert_eq!(
        (e["flights_seen"].clone(), e["flights_covering"].clone()),
        (json!(1), json!(2)),
        "{e}"
    );
    let e = evidence_of(&app, &real).await;
    assert_eq!(
        (e["flights_seen"].clone(), e["flights_covering"].clone()),
        (json!(1), json!(1)),
        "{e}"
    );
    // Flights 2–4 (the other UAV too) look again: the defect is seen by two of them, the
    // glare never.
    for (k, (uav, token)) in [
        ("U2", &app.ingest_u2),
        ("U1", &app.ingest_u1),
        ("U2", &app.ingest_u2),
    ]
    .into_iter()
    .enumerate()
    {
        let flight = format!("f{}", k + 2);
        let dets = if k < 2 {
            vec![det_at(&format!("d{k}"), -10.1, 0.1)]
        } else {
            vec![det_at("elsewhere", 30.0, -30.0)]
        };
        let (s, a) = app
            .post_report(token, &flight_report(&flight, uav, &flight, dets))
            .await;
        assert_eq!(s, 201, "{a}");
    }
    let e = evidence_of(&app, &real).await;
    assert_eq!(
        e["state"], "confirmed",
        "seen by 3 of 4 covering flights: {e}"
    );
    assert_eq!(
        (e["flights_seen"].clone(), e["flights_covering"].clone()),
        (json!(3), json!(4))
    );
    assert!(e["p_real"].as_f64().unwrap() > 0.95, "{e}");
    let e = evidence_of(&app, &glare).await;
    assert_eq!(
        e["state"], "transient",
        "seen once, covered five times: {e}"
    );
    // Once transient it is re-assessed only when seen again (coverage alone cannot change
    // its state): its counts stop where it turned transient, at the third covering flight.
    assert!(e["p_real"].as_f64().unwrap() <= 0.05, "{e}");
    assert_eq!(e["flights_covering"], 3, "{e}");

    // Within one flight, on ground no other flight imaged: frames that imaged a spot and
    // did not see it are evidence too.
    let mut framed = flight_report(
        "f5",
        "U1",
        "f5",
        vec![det_at("blink", 200.0, 0.0), det_at("steady", 210.0, 0.0)],
    );
    framed["coverage_wgs84"] = json!([square(205.0, 0.0, 20.0)]);
    framed["detections"][0]["frames_seen"] = json!(1);
    framed["detections"][0]["frames_covering"] = json!(7);
    framed["detections"][1]["frames_seen"] = json!(6);
    framed["detections"][1]["frames_covering"] = json!(7);
    let (s, a) = app.post_report(&app.ingest_u1, &framed).await;
    assert_eq!(s, 201, "{a}");
    let blink = a["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let steady = a["detections"][1]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(evidence_of(&app, &blink).await["state"], "transient");
    assert_eq!(evidence_of(&app, &steady).await["state"], "probable");

    // The list filters by state; nothing is hidden by default.
    let all = app.get_json("/api/v1/sites/S1/defects", &app.admin).await;
    let ids = |v: &Value| -> Vec<String> {
        v["defects"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d["defect_id"].as_str().unwrap().to_string())
            .collect()
    };
    let listed = ids(&all);
    assert!(listed.contains(&glare) && listed.contains(&blink));
    let kept = ids(&app
        .get_json(
            "/api/v1/sites/S1/defects?evidence=confirmed,probable",
            &app.admin,
        )
        .await);
    assert!(kept.contains(&real) && kept.contains(&steady), "{kept:?}");
    assert!(!kept.contains(&glare) && !kept.contains(&blink), "{kept:?}");
    let (st, problem) = app
        .get("/api/v1/sites/S1/defects?evidence=real", &app.admin)
        .await;
    assert_eq!(st, 422, "{problem}");
    assert!(problem.contains("/evidence"), "{problem}");
    // Flat formats carry it flattened.
    let (_, csv) = app
        .get(
            "/api/v1/sites/S1/defects.csv?evidence=transient",
            &app.admin,
        )
        .await;
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "evidence_state").unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // The glare, the blink, and the two one-off sightings at (45, 45) and (30, −30) that
    // the later flights covered without seeing them again.
    assert_eq!(rows.len(), 4, "{csv}");
    assert!(rows.iter().all(|r| r[col] == "transient"), "{csv}");
    assert!(csv.contains(&glare) && csv.contains(&blink), "{csv}");
    let (_, gj) = app
        .get(
            "/api/v1/sites/S1/defects.geojson?evidence=confirmed",
            &app.admin,
        )
        .await;
    let gj: Value = serde_json::from_str(&gj).unwrap();
    let props = &gj["features"][0]["properties"];
    assert_eq!(props["evidence_state"], "confirmed", "{props}");
    assert_eq!(props["flights_covering"], 4);
    let (_, kml) = app
        .get(
            "/api/v1/sites/S1/defects.kml?evidence=confirmed",
            &app.admin,
        )
        .await;
    assert!(kml.contains("<SimpleData name=\"evidence_state\">confirmed</SimpleData>"));

    // SCADA: the glare's alarm was cleared when it turned transient; the blink, transient
    // from its first sighting, never alarmed; the defect's confirmation is an update.
    let journal = app.store.alarms("S1", 0, 1000).await.unwrap();
    let of = |id: &str| -> Vec<(String, Value)> {
        journal
            .iter()
            .filter(|a| a.defect_id == id)
            .map(|a| (a.event.clone(), a.payload.clone()))
            .collect()
    };
    let g = of(&glare);
    assert_eq!(g.first().map(|e| e.0.as_str()), Some("raised"), "{g:?}");
    assert!(
        g.iter()
            .any(|(e, p)| e == "cleared" && p["evidence"] == "transient"),
        "{g:?}"
    );
    assert!(of(&blink).is_empty(), "{:?}", of(&blink));
    assert!(
        of(&real)
            .iter()
            .any(|(e, p)| e == "updated" && p["evidence"] == "confirmed"),
        "{:?}",
        of(&real)
    );

    // Seen again, the glare spot is re-assessed from the whole coverage: every flight that
    // imaged it counts (f0–f4 and this one; two of six seeing it is still transient).
    let (s, a) = app
        .post_report(
            &app.ingest_u2,
            &flight_report("f6", "U2", "f6", vec![det_at("g-again", 10.05, 0.05)]),
        )
        .await;
    assert_eq!(s, 201, "{a}");
    assert_eq!(a["detections"][0]["defect_id"], glare.as_str(), "{a}");
    let e = evidence_of(&app, &glare).await;
    assert_eq!(
        (e["flights_seen"].clone(), e["flights_covering"].clone()),
        (json!(2), json!(6)),
        "{e}"
    );
    app.stop().await;
}

async fn no_coverage_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let (s, a) = app
        .post_report(
            &app.ingest_u1,
            &report("plain", "S1", "U1", vec![det_at("x", 0.0, 0.0)]),
        )
        .await;
    assert_eq!(s, 201);
    let id = a["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let e = evidence_of(&app, &id).await;
    assert_eq!(e["state"], "unconfirmed", "{e}");
    assert_eq!(e["p_real"], Value::Null, "no coverage, no guess: {e}");
    assert_eq!(
        (e["flights_seen"].clone(), e["flights_covering"].clone()),
        (json!(1), json!(1))
    );
    // Bad coverage and frame counts are refused by pointer, nothing stored.
    let mut bad = report("bad", "S1", "U1", vec![det_at("y", 5.0, 0.0)]);
    bad["coverage_wgs84"] = json!([[[0.0, 0.0], [0.0, 0.0]]]);
    bad["detections"][0]["frames_seen"] = json!(5);
    bad["detections"][0]["frames_covering"] = json!(2);
    let (s, problem) = app.post_report(&app.ingest_u1, &bad).await;
    assert_eq!(s, 422, "{problem}");
    let pointers: Vec<&str> = problem["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["pointer"].as_str().unwrap())
        .collect();
    assert!(pointers.contains(&"/coverage_wgs84/0"), "{pointers:?}");
    assert!(
        pointers.contains(&"/detections/0/frames_covering"),
        "{pointers:?}"
    );
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(site["reports"], 1);
    app.stop().await;
}
