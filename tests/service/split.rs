//! The statistical split through the real service, on both stores: defects on neighbouring
//! modules that DBSCAN chains become two defects once the sightings say so (the older keeps
//! its id, the new one is raised naming where it split from), one defect's scattered
//! sightings stay one, and with a layout imported a defect whose sightings spill over a
//! module edge stays one (where module-aware linking made two).

use crate::helpers::*;
use pvfleet::store::Store;
use pvfleet_core::geodesy::{haversine_m, LatLon};
use serde_json::Value;

on_both!(
    neighbouring_defects_split_and_a_scattered_one_stays_whole,
    neighbours_behave
);
on_both!(
    with_a_layout_a_defect_spilling_over_a_module_edge_stays_one,
    spill_behaves
);
on_both!(
    a_site_split_without_report_evidence_keeps_it_until_reclustered,
    report_evidence_behaves
);

/// Deterministic scatter of a few centimetres to 0.2 m (well within RTK's σ of 0.25 m).
const JITTER: [(f64, f64); 8] = [
    (0.10, 0.00),
    (-0.12, 0.05),
    (0.02, -0.15),
    (0.06, 0.11),
    (-0.05, -0.07),
    (0.15, -0.03),
    (-0.09, 0.14),
    (0.00, 0.08),
];

fn sighting(id: &str, spot: (f64, f64), k: usize) -> Value {
    let j = JITTER[k % JITTER.len()];
    let (lat, lon) = at(spot.0 + j.0, spot.1 + j.1);
    detection(id, "hotspot_single", 0.9, lat, lon)
}

fn point(p: (f64, f64)) -> LatLon {
    let (lat, lon) = at(p.0, p.1);
    LatLon::new(lat, lon)
}

async fn live_defects(app: &TestApp) -> Vec<Value> {
    app.get_json("/api/v1/sites/S1/defects?limit=100", &app.admin)
        .await["defects"]
        .as_array()
        .unwrap()
        .clone()
}

fn centroid(d: &Value) -> LatLon {
    LatLon::new(
        d["centroid_wgs84"][0].as_f64().unwrap(),
        d["centroid_wgs84"][1].as_f64().unwrap(),
    )
}

async fn neighbours_behave(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    // Two hot spots on the two tiers of a table, 1.05 m apart: within ε = 1 m of each
    // other's sightings, so DBSCAN chains them into one cluster.
    let (a, b_spot) = ((2.0, 0.5), (2.0, 1.55));
    // Flight 1 sees A twice and B once: too little to tell two defects from one.
    let first = report(
        "f1",
        "S1",
        "U1",
        vec![
            sighting("a1", a, 0),
            sighting("a2", a, 1),
            sighting("b1", b_spot, 2),
        ],
    );
    let (status, r) = app.post_report(&app.ingest_u1, &first).await;
    assert_eq!(status, 201, "{r}");
    let a_id = r["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(
        r["detections"]
            .as_array()
            .unwrap()
            .iter()
            .all(|d| d["defect_id"] == a_id.as_str()),
        "one defect after one look: {r}"
    );
    // Flights 2–4 (both UAVs) see both well.
    let mut split_seen: Option<Value> = None;
    for f in 2..=4 {
        let (uav, token) = if f % 2 == 0 {
            ("U2", &app.ingest_u2)
        } else {
            ("U1", &app.ingest_u1)
        };
        let body = report(
            &format!("f{f}"),
            "S1",
            uav,
            vec![
                sighting("a1", a, 2 * f),
                sighting("a2", a, 2 * f + 1),
                sighting("b1", b_spot, 2 * f + 3),
                sighting("b2", b_spot, 2 * f + 4),
            ],
        );
        let (status, r) = app.post_report(token, &body).await;
        assert_eq!(status, 201, "{r}");
        if !r["splits"].as_array().unwrap().is_empty() {
            split_seen.get_or_insert(r);
        }
    }
    let split = split_seen.expect("a report split the cluster");
    assert_eq!(split["splits"][0]["from"], a_id.as_str(), "{split}");
    let b_id = split["splits"][0]["into"].as_str().unwrap().to_string();
    assert_ne!(b_id, a_id);
    // Two live defects, each where its spot is, the older keeping its id.
    let defects = live_defects(&app).await;
    assert_eq!(defects.len(), 2, "{defects:?}");
    for d in &defects {
        let c = centroid(d);
        let (near_a, near_b) = (haversine_m(c, point(a)), haversine_m(c, point(b_spot)));
        if d["defect_id"] == a_id.as_str() {
            assert!(near_a < 0.2, "A's defect {near_a} m from A");
        } else {
            assert_eq!(d["defect_id"], b_id.as_str());
            assert!(near_b < 0.2, "B's defect {near_b} m from B");
        }
    }
    // Every sighting counted once, on its own defect.
    let total: i64 = defects
        .iter()
        .map(|d| d["observations"].as_i64().unwrap())
        .sum();
    assert_eq!(total, 3 + 3 * 4);
    // SCADA hears of B as a new defect that split off A.
    let journal = app.store.alarms("S1", 0, 100).await.unwrap();
    let raised_b = journal
        .iter()
        .find(|e| e.event == "raised" && e.defect_id == b_id)
        .unwrap_or_else(|| panic!("no raised event for {b_id}: {journal:?}"));
    assert_eq!(raised_b.payload["split_from"], a_id.as_str());
    // The split-off defect's page answers, and A's URL still is A.
    let (status, _) = app
        .get(&format!("/api/v1/sites/S1/defects/{b_id}"), &app.admin)
        .await;
    assert_eq!(status, 200);
    // A resend of a split report is a duplicate and changes nothing.
    let again = report(
        "f4",
        "S1",
        "U2",
        vec![
            sighting("a1", a, 8),
            sighting("a2", a, 9),
            sighting("b1", b_spot, 11),
            sighting("b2", b_spot, 12),
        ],
    );
    let (status, r) = app.post_report(&app.ingest_u2, &again).await;
    assert_eq!((status, r["status"].as_str()), (200, Some("duplicate")));
    assert_eq!(live_defects(&app).await.len(), 2);

    // A third spot far away, seen eight times with scatter: one defect, never split.
    let c_spot = (20.0, 0.5);
    let dets: Vec<Value> = (0..8)
        .map(|k| sighting(&format!("c{k}"), c_spot, k))
        .collect();
    let (status, r) = app
        .post_report(&app.ingest_u1, &report("f5", "S1", "U1", dets))
        .await;
    assert_eq!(status, 201, "{r}");
    let c_ids: std::collections::HashSet<&str> = r["detections"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["defect_id"].as_str().unwrap())
        .collect();
    assert_eq!(c_ids.len(), 1, "{r}");
    assert_eq!(live_defects(&app).await.len(), 3);
    app.stop().await;
}

async fn spill_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout",
            &app.admin,
            crate::consolidation::table_layout(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(
        (
            site["settings"]["consolidation"].as_str(),
            site["settings"]["split"].as_str()
        ),
        (Some("plain"), Some("statistical")),
        "a split site keeps plain linking; the layout is the split's prior: {site}"
    );
    // A hot spot 5 cm below the edge between the tiers (tier 0 spans 0–1 m north, tier 1
    // 1.05–2.05 m): its scattered sightings land on both modules.
    let spot = (3.0, 0.95);
    for f in 0..4 {
        let dets: Vec<Value> = (0..3)
            .map(|k| sighting(&format!("s{k}"), spot, 3 * f + k))
            .collect();
        let (status, r) = app
            .post_report(&app.ingest_u1, &report(&format!("e{f}"), "S1", "U1", dets))
            .await;
        assert_eq!(status, 201, "{r}");
    }
    let defects = live_defects(&app).await;
    assert_eq!(
        defects.len(),
        1,
        "one defect, not one per module: {defects:?}"
    );
    assert_eq!(defects[0]["observations"], 12);
    // Module-aware linking (no split) would have made one record per module.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            serde_json::json!({"split": "none", "consolidation": "module_aware"}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    assert_eq!(live_defects(&app).await.len(), 2);
    // And back: the split with the layout as prior joins them again.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            serde_json::json!({"split": "statistical", "consolidation": "plain"}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    assert_eq!(live_defects(&app).await.len(), 1);
    // A bad setting is a problem naming the field.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            serde_json::json!({"pos_sigma_m": -1.0}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 422);
    let p: Value = r.json().await.unwrap();
    assert!(p.to_string().contains("/pos_sigma_m"), "{p}");
    app.stop().await;
}

/// Two spots `gap` m apart, each listed once by each of six reports: the sightings the
/// service gets, and what the core's split makes of them with and without the reports.
fn close_pair(gap: f64) -> (Vec<Value>, usize, usize) {
    use pvfleet_core::split::{split_cluster, SplitParams, SplitSighting};
    let (a, b) = ((20.0, 8.0), (20.0 + gap, 8.0));
    let mut reports = Vec::new();
    let mut sightings = Vec::new();
    for f in 0..6 {
        let dets = vec![sighting("a", a, 2 * f), sighting("b", b, 2 * f + 5)];
        for d in &dets {
            sightings.push(SplitSighting {
                at: LatLon::new(
                    d["centroid_wgs84"][0].as_f64().unwrap(),
                    d["centroid_wgs84"][1].as_f64().unwrap(),
                ),
                sigma_m: 0.25,
                module: None,
                report: Some(f as u32),
            });
        }
        reports.push(report(&format!("p{f}"), "S1", "U1", dets));
    }
    let parts = |reports: bool| {
        let params = SplitParams {
            reports,
            ..SplitParams::default()
        };
        let labels = split_cluster(&sightings, &params);
        labels.iter().copied().max().map_or(0, |m| m as usize + 1)
    };
    (reports, parts(false), parts(true))
}

async fn report_evidence_behaves(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(
        site["settings"]["split_reports"], true,
        "a new site: {site}"
    );
    // A site whose defects were derived before the split weighed reports (migration 0022
    // leaves existing sites so).
    exec(
        &app.store,
        "UPDATE sites SET split_reports = false WHERE site_id = 'S1'",
    )
    .await;
    // A gap the positions alone do not split but the reports do (the core's split says
    // which; the test needs them to differ).
    let (reports, positions_only, with_reports) = close_pair(0.55);
    assert_eq!((positions_only, with_reports), (1, 2));
    for r in &reports {
        let (status, body) = app.post_report(&app.ingest_u1, r).await;
        assert_eq!(status, 201, "{body}");
    }
    assert_eq!(
        live_defects(&app).await.len(),
        positions_only,
        "the site keeps the split its defects were derived with"
    );
    // A recluster replays everything: the site gets this build's split.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            String::new(),
        )
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(site["settings"]["split_reports"], true, "{site}");
    let defects = live_defects(&app).await;
    assert_eq!(defects.len(), with_reports, "{defects:?}");
    // Each spot's record holds its six sightings.
    for d in &defects {
        assert_eq!(d["observations"], 6, "{d}");
    }
    app.stop().await;
}
