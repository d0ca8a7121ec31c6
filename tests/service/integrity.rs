//! Integrity under hostile-but-valid use, through the real service on both stores: the same
//! report and detection ids from two UAVs and from two sites; ids stored under the legacy
//! scheme re-derived by the migration, with redirects; and a request cut off half-way
//! through consolidation, after which the site must go on taking reports.

use crate::helpers::*;
use pvfleet::auth::Role;
use pvfleet::store::{AnyStore, Store};
use pvfleet_core::geodesy::{haversine_m, LatLon};
use pvfleet_core::merge::legacy_defect_id;
use serde_json::{json, Value};
use std::time::Duration;

on_both!(
    same_ids_from_two_uavs_and_sites_are_two_defects,
    same_ids_behave
);
on_both!(legacy_ids_are_rederived_with_redirects, legacy_ids_behave);
on_both!(
    a_request_cut_off_mid_consolidation_leaves_the_site_working,
    cut_off_behaves
);

fn det_at(id: &str, east: f64, north: f64) -> Value {
    let (lat, lon) = at(east, north);
    detection(id, "hotspot", 0.9, lat, lon)
}

fn centroid(v: &Value) -> LatLon {
    LatLon::new(
        v["centroid_wgs84"][0].as_f64().unwrap(),
        v["centroid_wgs84"][1].as_f64().unwrap(),
    )
}

fn point(east: f64, north: f64) -> LatLon {
    let (lat, lon) = at(east, north);
    LatLon::new(lat, lon)
}

async fn same_ids_behave(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    // Report ids are idempotency keys per UAV: U1 and U2 both send "r1" with a detection
    // "d1", 1.1 km apart (the onboard pipeline names reports by flight label and detections
    // by index, so this happens in normal use).
    let (s1, a) = app
        .post_report(
            &app.ingest_u1,
            &report("r1", "S1", "U1", vec![det_at("d1", 0.0, 0.0)]),
        )
        .await;
    let (s2, b2) = app
        .post_report(
            &app.ingest_u2,
            &report("r1", "S1", "U2", vec![det_at("d1", 1100.0, 0.0)]),
        )
        .await;
    assert_eq!((s1, s2), (201, 201), "{a} {b2}");
    for r in [&a, &b2] {
        assert_eq!(r["detections"][0]["assignment"], "new", "{r}");
    }
    let id1 = a["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let id2 = b2["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_ne!(id1, id2, "two defects 1.1 km apart share an id");
    let list = app.get_json("/api/v1/sites/S1/defects", &app.admin).await;
    let items = list["defects"].as_array().unwrap();
    assert_eq!(items.len(), 2, "{list}");
    // Each id answers its own defect, where it was seen, with its own small area.
    for (id, east) in [(&id1, 0.0), (&id2, 1100.0)] {
        let d = app
            .get_json(&format!("/api/v1/defects/{id}"), &app.admin)
            .await;
        assert!(haversine_m(centroid(&d), point(east, 0.0)) < 0.5, "{d}");
        assert!(d["area_m2"].as_f64().unwrap() < 2.0, "{d}");
        assert_eq!(d["observations"], 1, "{d}");
    }
    // The same UAV id, report id and detection id on another site: a third defect.
    pvfleet::admin::register_uav(&app.store, "S2", "U1", None)
        .await
        .unwrap();
    let u1_s2 = token(&app.store, Role::Ingest, &["S2"], Some("U1")).await;
    let (s3, c) = app
        .post_report(
            &u1_s2,
            &report("r1", "S2", "U1", vec![det_at("d1", 0.0, 0.0)]),
        )
        .await;
    assert_eq!(s3, 201, "{c}");
    let id3 = c["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(id3 != id1 && id3 != id2, "{id3} repeats a defect of S1");
    // The outbox asks whether its report is stored: U1's token on S2 is told about S2's
    // report, not 404 because S1's copy came first; an admin names the site.
    let status = app.get_json("/api/v1/reports/r1", &u1_s2).await;
    assert_eq!(status["site_id"], "S2", "{status}");
    let (st, _) = app.get("/api/v1/reports/r1?uav=U1", &app.admin).await;
    assert_eq!(st, 409, "on two sites: ambiguous for an admin");
    let status = app
        .get_json("/api/v1/reports/r1?uav=U1&site=S1", &app.admin)
        .await;
    assert_eq!(status["site_id"], "S1", "{status}");
    // Looked up by site: each site answers only its own.
    let (st, _) = app
        .get(&format!("/api/v1/sites/S2/defects/{id3}"), &app.admin)
        .await;
    assert_eq!(st, 200);
    let (st, _) = app
        .get(&format!("/api/v1/sites/S1/defects/{id3}"), &app.admin)
        .await;
    assert_eq!(st, 404);
    // A viewer of S1 does not see S2's defect, by either URL.
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    assert_eq!(
        app.get(&format!("/api/v1/defects/{id3}"), &viewer).await.0,
        404
    );
    assert_eq!(
        app.get(&format!("/api/v1/sites/S2/defects/{id3}"), &viewer)
            .await
            .0,
        404
    );
    // A status change touches one defect only.
    let (st, v) = app
        .patch(
            &format!("/api/v1/sites/S1/defects/{id1}"),
            &app.admin,
            json!({"status": "acknowledged"}),
        )
        .await;
    assert_eq!(st, 200, "{v}");
    for (path, want) in [
        (format!("/api/v1/defects/{id1}"), "acknowledged"),
        (format!("/api/v1/defects/{id2}"), "open"),
        (format!("/api/v1/defects/{id3}"), "open"),
    ] {
        assert_eq!(
            app.get_json(&path, &app.admin).await["status"],
            want,
            "{path}"
        );
    }
    app.stop().await;
}

async fn legacy_ids_behave(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    // U1 flies first (two defects), U2 later with the same report and detection ids.
    let mut r1 = report(
        "r1",
        "S1",
        "U1",
        vec![det_at("d1", 0.0, 0.0), det_at("d2", 10.0, 0.0)],
    );
    r1["ts_utc"] = json!("2025-09-30T10:00:00Z");
    let r2 = report("r1", "S1", "U2", vec![det_at("d1", 1100.0, 0.0)]);
    let (_, a) = app.post_report(&app.ingest_u1, &r1).await;
    let (_, b2) = app.post_report(&app.ingest_u2, &r2).await;
    let ids = |v: &Value, k: usize| {
        v["detections"][k]["defect_id"]
            .as_str()
            .unwrap()
            .to_string()
    };
    let (u1_d1, u1_d2, u2_d1) = (ids(&a, 0), ids(&a, 1), ids(&b2, 0));
    let (st, _) = app
        .patch(
            &format!("/api/v1/defects/{u1_d1}"),
            &app.admin,
            json!({"status": "acknowledged", "comment": "crew booked"}),
        )
        .await;
    assert_eq!(st, 200);
    let (database_url, store) = (app.database_url.clone(), app.store.clone());
    app.stop().await;

    // Put the site back as the legacy scheme left it: ids from the report and detection ids
    // alone, so U1's and U2's "d1" share one id and one row (the second overwrote the first).
    let x = legacy_defect_id("r1", "d1");
    let y = legacy_defect_id("r1", "d2");
    for sql in [
        format!(
            "UPDATE observations SET defect_id = '{x}' WHERE defect_id IN ('{u1_d1}', '{u2_d1}')"
        ),
        format!("UPDATE observations SET defect_id = '{y}' WHERE defect_id = '{u1_d2}'"),
        format!("DELETE FROM defects WHERE defect_id = '{u2_d1}'"),
        format!("UPDATE defects SET defect_id = '{x}' WHERE defect_id = '{u1_d1}'"),
        format!("UPDATE defects SET defect_id = '{y}' WHERE defect_id = '{u1_d2}'"),
        format!("UPDATE defect_status_changes SET defect_id = '{x}' WHERE defect_id = '{u1_d1}'"),
        "UPDATE sites SET defect_id_scheme = 1 WHERE site_id = 'S1'".to_string(),
    ] {
        exec(&store, &sql).await;
    }
    let live = |s: AnyStore| async move {
        s.list_defects("S1", &Default::default())
            .await
            .unwrap()
            .defects
            .len()
    };
    assert_eq!(live(store.clone()).await, 2, "the collision hid a defect");
    let journal_before = store.alarms("S1", 0, 1000).await.unwrap().len();

    // The migration (as every start runs it) re-derives the ids.
    store.migrate().await.unwrap();
    assert_eq!(live(store.clone()).await, 3, "the hidden defect is back");
    let app = restart_app(&database_url, None, "").await;
    // Each old id redirects to the defect holding its earliest sighting, which keeps the
    // workflow state and history the operator gave it.
    let no_redirects = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    for (old, new) in [(&x, &u1_d1), (&y, &u1_d2)] {
        let r = no_redirects
            .get(app.url(&format!("/api/v1/defects/{old}")))
            .bearer_auth(&app.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 308, "{old}");
        assert_eq!(
            r.headers()["location"].to_str().unwrap(),
            format!("/api/v1/defects/{new}")
        );
    }
    let d = app
        .get_json(&format!("/api/v1/defects/{u1_d1}"), &app.admin)
        .await;
    assert_eq!(d["status"], "acknowledged", "{d}");
    assert_eq!(d["status_history"].as_array().unwrap().len(), 1, "{d}");
    assert!(haversine_m(centroid(&d), point(0.0, 0.0)) < 0.5, "{d}");
    let d = app
        .get_json(&format!("/api/v1/defects/{u2_d1}"), &app.admin)
        .await;
    assert_eq!(d["status"], "open", "{d}");
    assert!(haversine_m(centroid(&d), point(1100.0, 0.0)) < 0.5, "{d}");
    // SCADA pollers learn the new ids from the journal.
    let events: Vec<(String, String)> = app
        .store
        .alarms("S1", 0, 1000)
        .await
        .unwrap()
        .into_iter()
        .skip(journal_before)
        .map(|a| (a.event, a.defect_id))
        .collect();
    let mut want = vec![
        ("merged".to_string(), x.clone()),
        ("merged".to_string(), y.clone()),
        ("raised".to_string(), u2_d1.clone()),
    ];
    want.sort();
    let mut got = events.clone();
    got.sort();
    assert_eq!(got, want);
    // The in-memory clustering rebuilt from the database agrees with the new ids: U2 seen
    // again joins its own defect.
    let (st, again) = app
        .post_report(
            &app.ingest_u2,
            &report("r2", "S1", "U2", vec![det_at("d1", 1100.2, 0.0)]),
        )
        .await;
    assert_eq!(st, 201, "{again}");
    assert_eq!(again["detections"][0]["assignment"], "joined");
    assert_eq!(again["detections"][0]["defect_id"], json!(u2_d1));
    // Running the migration again changes nothing.
    let before = app.store.alarms("S1", 0, 1000).await.unwrap().len();
    app.store.migrate().await.unwrap();
    assert_eq!(app.store.alarms("S1", 0, 1000).await.unwrap().len(), before);
    app.stop().await;
}

async fn cut_off_behaves(b: Backend) {
    // Requests are cut off (408) after one second.
    let app = spawn_app_tuned(b, |c| c.request_timeout = Duration::from_secs(1)).await;
    let dets: Vec<Value> = (0..200)
        .map(|i| {
            det_at(
                &format!("c{i}"),
                (i % 20) as f64 * 3.0,
                (i / 20) as f64 * 3.0,
            )
        })
        .collect();
    let first = report("cut", "S1", "U1", dets);
    // PostGIS: hold a lock that blocks the report's writes after its sightings were
    // clustered, so that the timeout cuts it off exactly there. (SQLite takes its write lock
    // when the transaction begins, before any clustering, so nothing outside can stop it
    // half-way; there the same scenario runs unhindered and must behave the same.)
    let blocker = match &app.store {
        AnyStore::Postgis(s) => {
            let mut c = s.pool().acquire().await.unwrap().detach();
            sqlx::query("BEGIN").execute(&mut c).await.unwrap();
            sqlx::query("LOCK TABLE observations IN SHARE MODE")
                .execute(&mut c)
                .await
                .unwrap();
            Some(c)
        }
        AnyStore::Sqlite(_) => None,
    };
    let (status, answer) = app.post_report(&app.ingest_u1, &first).await;
    if blocker.is_some() {
        assert_eq!(status, 408, "{answer}");
    } else {
        assert!(status == 201 || status == 408, "{status} {answer}");
    }
    if let Some(mut c) = blocker {
        sqlx::query("COMMIT").execute(&mut c).await.unwrap();
    }
    // The report was not cut off in the store: its consolidation went on and committed
    // whole, so a client that lost the answer and sends again is told `duplicate`.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while app
        .store
        .report_status("U1", "cut")
        .await
        .unwrap()
        .is_empty()
    {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the cut-off report never landed"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (status, again) = app.post_report(&app.ingest_u1, &first).await;
    assert_eq!(
        (status, again["status"].as_str()),
        (200, Some("duplicate")),
        "{again}"
    );
    // Another UAV's report on the site is taken at once (it was a 409, "fleet clustering
    // holds N observations but the database M", and then the site alternated 408/409).
    let (status, next) = app
        .post_report(
            &app.ingest_u2,
            &report("next", "S1", "U2", vec![det_at("n", 0.2, 0.0)]),
        )
        .await;
    assert_eq!(status, 201, "{next}");
    assert_eq!(next["detections"][0]["assignment"], "joined", "{next}");
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(site["observations"], 201, "{site}");
    assert_eq!(site["defects"], 200, "{site}");
    app.stop().await;
}
