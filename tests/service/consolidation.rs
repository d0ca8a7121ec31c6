//! Fleet consolidation through the service: across UAVs, merges, equality with the batch
//! algorithm, and two replicas on one database.

use crate::helpers::*;
use pvfleet::store::{SiteTx, Store};

use pvfleet_core::dbscan::{same_partition, DbscanParams};
use pvfleet_core::fleet::{batch_partition, ObservationKey, Sighting, NO_GROUP};
use pvfleet_core::report::{parse_report, Limits};
use serde_json::Value;
use std::collections::HashMap;

#[tokio::test]
async fn two_uavs_seeing_the_same_faults_make_one_defect_each() {
    let app = spawn_app().await;
    let faults = [at(0.0, 0.0), at(5.0, 0.0), at(0.0, 7.0)];
    let dets = |jitter: f64| -> Vec<Value> {
        faults
            .iter()
            .enumerate()
            .map(|(i, f)| {
                detection(
                    &format!("d{i}"),
                    "hotspot_single",
                    0.8,
                    f.0 + jitter * 1e-6,
                    f.1,
                )
            })
            .collect()
    };
    let (_, first) = app
        .post_report(&app.ingest_u1, &report("a", "S1", "U1", dets(1.0)))
        .await;
    let (s, second) = app
        .post_report(&app.ingest_u2, &report("b", "S1", "U2", dets(-2.0)))
        .await;
    assert_eq!(s, 201);
    for i in 0..3 {
        assert_eq!(
            second["detections"][i]["defect_id"],
            first["detections"][i]["defect_id"]
        );
        assert_eq!(second["detections"][i]["assignment"], "joined");
    }
    let rows: Vec<(i32, i32)> = sqlx::query_as(
        "SELECT observation_count, uav_count FROM defects WHERE merged_into IS NULL",
    )
    .fetch_all(app.pool())
    .await
    .unwrap();
    assert_eq!(rows, vec![(2, 2); 3]);
    app.stop().await;
}

#[tokio::test]
async fn a_bridging_observation_merges_and_the_oldest_id_survives() {
    let app = spawn_app().await;
    let (a, b, bridge) = (at(0.0, 0.0), at(1.8, 0.0), at(0.9, 0.0));
    let (_, r1) = app
        .post_report(
            &app.ingest_u1,
            &report(
                "a",
                "S1",
                "U1",
                vec![detection("x", "hotspot_single", 0.9, a.0, a.1)],
            ),
        )
        .await;
    let (_, r2) = app
        .post_report(
            &app.ingest_u2,
            &report(
                "b",
                "S1",
                "U2",
                vec![detection("y", "hotspot_single", 0.9, b.0, b.1)],
            ),
        )
        .await;
    let old = r1["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let young = r2["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_ne!(old, young);
    let (_, r3) = app
        .post_report(
            &app.ingest_u1,
            &report(
                "c",
                "S1",
                "U1",
                vec![detection("z", "hotspot_single", 0.7, bridge.0, bridge.1)],
            ),
        )
        .await;
    assert_eq!(r3["detections"][0]["defect_id"], old.as_str());
    assert_eq!(r3["detections"][0]["assignment"], "merged");
    assert_eq!(r3["merges"][0]["from"], young.as_str());
    let merged_into: Option<String> =
        sqlx::query_scalar("SELECT merged_into FROM defects WHERE defect_id = $1")
            .bind(&young)
            .fetch_one(app.pool())
            .await
            .unwrap();
    assert_eq!(merged_into.as_deref(), Some(old.as_str()));
    let n: i32 = sqlx::query_scalar("SELECT observation_count FROM defects WHERE defect_id = $1")
        .bind(&old)
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(n, 3);
    assert_eq!(app.count("defect_merges").await, 1);
    let merged_events: i64 =
        sqlx::query_scalar("SELECT count(*) FROM alarm_journal WHERE event = 'merged'")
            .fetch_one(app.pool())
            .await
            .unwrap();
    assert_eq!(merged_events, 1);
    // The absorbed defect's URL redirects to the survivor, which lists all three sightings.
    let viewer = token(&app.store, pvfleet::auth::Role::Viewer, &["S1"], None).await;
    let no_redirects = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let r = no_redirects
        .get(app.url(&format!("/api/v1/defects/{young}")))
        .bearer_auth(&viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 308);
    assert_eq!(
        r.headers()["location"],
        format!("/api/v1/defects/{old}").as_str()
    );
    let d: Value = app
        .http
        .get(app.url(&format!("/api/v1/defects/{young}")))
        .bearer_auth(&viewer)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(d["defect_id"], old.as_str());
    assert_eq!(d["observation_list"].as_array().unwrap().len(), 3);
    assert_eq!(d["merged_from"][0]["from"], young.as_str());
    // A token of another site sees nothing.
    let other = token(&app.store, pvfleet::auth::Role::Viewer, &["S2"], None).await;
    let r = app
        .http
        .get(app.url(&format!("/api/v1/defects/{old}")))
        .bearer_auth(&other)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    app.stop().await;
}

/// Seeded reports over a small plant block: faults on modules, several sightings each.
fn random_reports(seed: u64, n_reports: usize) -> Vec<(String, Value)> {
    let mut s = seed;
    let mut next = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) as f64 / (1u64 << 31) as f64
    };
    let faults: Vec<(f64, f64)> = (0..15)
        .map(|i| ((i % 5) as f64 * 1.05, (i / 5) as f64 * 2.2))
        .collect();
    (0..n_reports)
        .map(|r| {
            let uav = if r % 2 == 0 { "U1" } else { "U2" };
            let dets: Vec<Value> = (0..6)
                .map(|d| {
                    let f = faults[(next() * faults.len() as f64) as usize % faults.len()];
                    let p = at(f.0 + (next() - 0.5) * 0.8, f.1 + (next() - 0.5) * 0.8);
                    detection(
                        &format!("d{d}"),
                        "hotspot_single",
                        0.5 + next() * 0.5,
                        p.0,
                        p.1,
                    )
                })
                .collect();
            (uav.to_string(), report(&format!("r{r}"), "S1", uav, dets))
        })
        .collect()
}

/// The stored partition (defect of each (report, detection)) against batch DBSCAN.
async fn assert_equals_batch(app: &TestApp, reports: &[(String, Value)]) {
    let rows: Vec<(String, String, String)> = sqlx::query_as(
        "SELECT report_id, detection_id, defect_id FROM observations ORDER BY obs_seq",
    )
    .fetch_all(app.pool())
    .await
    .unwrap();
    let stored: HashMap<(String, String), String> =
        rows.into_iter().map(|(r, d, x)| ((r, d), x)).collect();
    let parsed: Vec<_> = reports
        .iter()
        .map(|(_, v)| parse_report(v.to_string().as_bytes(), &Limits::default()).unwrap())
        .collect();
    let obs = pvfleet_core::observations(&parsed);
    // New sites split clusters with the RTK default σ (no layout here).
    let sightings: Vec<Sighting> = obs
        .iter()
        .map(|o| Sighting {
            at: o.centroid,
            key: ObservationKey {
                captured: o.captured,
                uav: o.uav.clone(),
                report_key: o.report_key.clone(),
                detection_id: o.detection_id.clone(),
            },
            group: NO_GROUP,
            module: None,
            sigma_m: pvfleet_core::split::DEFAULT_SIGMA_M,
        })
        .collect();
    let batch = batch_partition(
        &sightings,
        DbscanParams::default(),
        Some(&pvfleet_core::split::SplitParams::default()),
    )
    .unwrap();
    let mut ids: HashMap<String, u32> = HashMap::new();
    let ours: Vec<u32> = obs
        .iter()
        .map(|o| {
            let d = &stored[&(o.report_key.clone(), o.detection_id.clone())];
            let next = ids.len() as u32;
            *ids.entry(d.clone()).or_insert(next)
        })
        .collect();
    assert!(
        same_partition(&ours, &batch),
        "the stored defects differ from batch DBSCAN with the split"
    );
    let live: i64 = sqlx::query_scalar("SELECT count(*) FROM defects WHERE merged_into IS NULL")
        .fetch_one(app.pool())
        .await
        .unwrap();
    let distinct: std::collections::HashSet<u32> = batch.iter().copied().collect();
    assert_eq!(live as usize, distinct.len());
    let total: i64 =
        sqlx::query_scalar("SELECT sum(observation_count) FROM defects WHERE merged_into IS NULL")
            .fetch_one(app.pool())
            .await
            .unwrap();
    assert_eq!(total as usize, obs.len());
}

#[tokio::test]
async fn stored_defects_equal_batch_dbscan_over_all_reports() {
    let app = spawn_app().await;
    let reports = random_reports(7, 20);
    for (uav, body) in &reports {
        let t = if uav == "U1" {
            &app.ingest_u1
        } else {
            &app.ingest_u2
        };
        let (s, r) = app.post_report(t, body).await;
        assert_eq!(s, 201, "{r}");
    }
    assert_equals_batch(&app, &reports).await;
    // The summaries kept up incrementally equal summaries recomputed from all sightings.
    let ids: Vec<String> = sqlx::query_scalar(
        "SELECT defect_id FROM defects WHERE site_id = 'S1' AND merged_into IS NULL",
    )
    .fetch_all(app.pool())
    .await
    .unwrap();
    let mut tx = app.store.begin().await.unwrap();
    // Every live defect carries a stored accumulator that reads back.
    let accs = tx.accumulators("S1", &ids).await.unwrap();
    assert_eq!(accs.len(), ids.len());
    let fresh = pvfleet::store::summarise_defects(&mut tx, "S1", &ids)
        .await
        .unwrap();
    for (s, _) in fresh {
        let (n, conf_max, conf_mean, uavs, flights, class): (i32, f64, f64, i32, i32, String) = sqlx::query_as(
            "SELECT observation_count, conf_max, conf_mean, uav_count, flight_count, class FROM defects WHERE defect_id = $1",
        )
        .bind(&s.id)
        .fetch_one(app.pool())
        .await
        .unwrap();
        assert_eq!(
            (n as u32, uavs as u32, flights as u32),
            (s.observation_count, s.uav_count, s.flight_count),
            "{}",
            s.id
        );
        assert_eq!(class, s.class.name());
        assert_eq!(conf_max, s.conf_max);
        assert!((conf_mean - s.conf_mean).abs() < 1e-9);
    }
    app.stop().await;
}

#[tokio::test]
async fn two_replicas_on_one_database_agree_with_one() {
    let app = spawn_app().await;
    let (addr2, stop2, task2) = start(&app.database_url).await;
    let reports = random_reports(11, 24);
    // Concurrent posts, split across both replicas.
    let mut handles = Vec::new();
    for (i, (uav, body)) in reports.iter().cloned().enumerate() {
        let t = if uav == "U1" {
            app.ingest_u1.clone()
        } else {
            app.ingest_u2.clone()
        };
        let addr = if i % 2 == 0 { app.addr } else { addr2 };
        let http = app.http.clone();
        handles.push(tokio::spawn(async move {
            http.post(format!("http://{addr}/api/v1/reports"))
                .bearer_auth(t)
                .header("content-type", "application/json")
                .body(body.to_string())
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }));
    }
    for h in handles {
        assert_eq!(h.await.unwrap(), 201);
    }
    assert_eq!(app.count("reports").await, 24);
    assert_equals_batch(&app, &reports).await;
    let _ = stop2.send(());
    task2.await.unwrap();
    app.stop().await;
}

#[tokio::test]
async fn recluster_with_a_smaller_eps_splits_and_says_so_and_keeps_ids() {
    let app = spawn_app().await;
    // DBSCAN's own ε at work: one defect per cluster.
    app.without_split("S1").await;
    let reports = random_reports(3, 12);
    for (uav, body) in &reports {
        let t = if uav == "U1" {
            &app.ingest_u1
        } else {
            &app.ingest_u2
        };
        assert_eq!(app.post_report(t, body).await.0, 201);
    }
    let before: Vec<String> =
        sqlx::query_scalar("SELECT defect_id FROM defects WHERE merged_into IS NULL ORDER BY 1")
            .fetch_all(app.pool())
            .await
            .unwrap();
    let state = pvfleet::state::AppState::new(config(&app.database_url, None), app.store.clone());
    // The same settings change nothing.
    let same = pvfleet::recluster::recluster(&state, "S1", Default::default())
        .await
        .unwrap();
    assert_eq!(
        (same.kept, same.changed, same.merged, same.split, same.new),
        (before.len(), 0, 0, 0, 0)
    );
    // A smaller eps splits the chains of neighbouring modules.
    let r = pvfleet::recluster::recluster(
        &state,
        "S1",
        pvfleet::recluster::ReclusterSettings {
            eps_m: Some(0.4),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    assert!(r.after > r.before && r.split > 0, "{r:?}");
    let params = DbscanParams {
        eps_m: 0.4,
        ..Default::default()
    };
    let parsed: Vec<_> = reports
        .iter()
        .map(|(_, v)| parse_report(v.to_string().as_bytes(), &Limits::default()).unwrap())
        .collect();
    let obs = pvfleet_core::observations(&parsed);
    let centroids: Vec<_> = obs.iter().map(|o| o.centroid).collect();
    let batch = pvfleet_core::dbscan::dbscan_haversine(&centroids, params).unwrap();
    assert_eq!(r.after, batch.n_clusters);
    // Ids of defects that persist are kept; the others redirect.
    let after: Vec<String> =
        sqlx::query_scalar("SELECT defect_id FROM defects WHERE merged_into IS NULL")
            .fetch_all(app.pool())
            .await
            .unwrap();
    assert!(before.iter().filter(|b| after.contains(b)).count() > 0);
    // The service goes on consolidating with the new settings, consistently.
    let more = random_reports(99, 3);
    for (i, (uav, body)) in more.iter().enumerate() {
        let mut body = body.clone();
        body["report_id"] = serde_json::json!(format!("after-{i}"));
        let t = if uav == "U1" {
            &app.ingest_u1
        } else {
            &app.ingest_u2
        };
        assert_eq!(app.post_report(t, &body).await.0, 201);
    }
    let total: i64 =
        sqlx::query_scalar("SELECT sum(observation_count) FROM defects WHERE merged_into IS NULL")
            .fetch_one(app.pool())
            .await
            .unwrap();
    assert_eq!(total, app.count("observations").await);
    app.stop().await;
}

/// A GeoJSON layout of one table: 2 tiers × 6 modules of 2.0 m × 1.0 m at the test origin,
/// tiers 1.05 m apart (centres), ids `T{tier}-C{col}`.
pub fn table_layout() -> String {
    use pvfleet_core::geodesy::{LatLon, LocalFrame};
    let f = LocalFrame::new(LatLon::new(49.407251, 26.984173));
    let mut features = Vec::new();
    for t in 0..2 {
        for c in 0..6 {
            let (x, y) = (c as f64 * 2.02, t as f64 * 1.05);
            let ring: Vec<[f64; 2]> = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0), (0.0, 0.0)]
                .iter()
                .map(|(dx, dy)| f.to_geo((x + dx, y + dy)))
                .map(|p| [p.lon_deg, p.lat_deg])
                .collect();
            features.push(serde_json::json!({"type": "Feature", "properties": {"module_id": format!("T{t}-C{c}")},
                "geometry": {"type": "Polygon", "coordinates": [ring]}}));
        }
    }
    serde_json::json!({"type": "FeatureCollection", "features": features}).to_string()
}

#[tokio::test]
async fn module_aware_consolidation_keeps_defects_on_neighbouring_modules_apart() {
    let app = spawn_app().await;
    app.without_split("S1").await;
    // Two hot spots 0.8 m apart, on the two tiers of one table (within eps = 1 m).
    let (a, b) = (at(1.0, 0.7), at(1.0, 1.5));
    let sight = |id: &str, uav: &str, jitter: f64| {
        report(
            id,
            "S1",
            uav,
            vec![
                detection("a", "hotspot_single", 0.9, a.0 + jitter * 1e-7, a.1),
                detection("b", "hotspot_single", 0.8, b.0 - jitter * 1e-7, b.1),
            ],
        )
    };
    assert_eq!(
        app.post_report(&app.ingest_u1, &sight("r1", "U1", 1.0))
            .await
            .0,
        201
    );
    assert_eq!(
        app.post_report(&app.ingest_u2, &sight("r2", "U2", -1.0))
            .await
            .0,
        201
    );
    let live = || async {
        sqlx::query_scalar::<_, i64>(
            "SELECT count(*) FROM defects WHERE site_id = 'S1' AND merged_into IS NULL",
        )
        .fetch_one(app.pool())
        .await
        .unwrap()
    };
    assert_eq!(
        live().await,
        1,
        "plain DBSCAN at eps 1 m chains the two modules"
    );
    // Import the layout; switching to module-aware needs it.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            serde_json::json!({"consolidation": "module_aware"}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 409, "no layout yet");
    let r = app
        .post("/api/v1/admin/sites/S1/layout", &app.admin, table_layout())
        .await;
    assert_eq!(r.status(), 200);
    let done: Value = r.json().await.unwrap();
    assert_eq!(
        (
            done["modules"].as_u64(),
            done["observations_on_modules"].as_u64()
        ),
        (Some(12), Some(4))
    );
    // Importing a layout turned module-aware consolidation on and split the chained defect.
    assert_eq!(done["recluster"]["split"], 1, "{done}");
    assert_eq!(live().await, 2);
    // Asking again changes nothing.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            serde_json::json!({"consolidation": "module_aware"}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 200);
    let summary: Value = r.json().await.unwrap();
    assert_eq!(
        (summary["kept"].as_u64(), summary["split"].as_u64()),
        (Some(2), Some(0)),
        "{summary}"
    );
    // New sightings go on consolidating module by module, and name their module.
    let (s, res) = app
        .post_report(&app.ingest_u1, &sight("r3", "U1", 2.0))
        .await;
    assert_eq!(s, 201);
    assert_eq!(res["detections"][0]["assignment"], "joined");
    assert_ne!(
        res["detections"][0]["defect_id"],
        res["detections"][1]["defect_id"]
    );
    assert_eq!(live().await, 2);
    let viewer = token(&app.store, pvfleet::auth::Role::Viewer, &["S1"], None).await;
    let id = res["detections"][1]["defect_id"].as_str().unwrap();
    let d: Value = app
        .http
        .get(app.url(&format!("/api/v1/defects/{id}")))
        .bearer_auth(&viewer)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let modules: Vec<&str> = d["observation_list"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["module_id"].as_str().unwrap())
        .collect();
    assert_eq!(modules, vec!["T1-C0"; 3]);
    // A second replica rebuilding from the database agrees.
    let second = restart_app(&app.database_url, None, "").await;
    let (s, res2) = second
        .post_report(&second.ingest_u2, &sight("r4", "U2", 0.5))
        .await;
    assert_eq!(s, 201);
    assert_eq!(res2["detections"][1]["defect_id"], id);
    assert_eq!(live().await, 2);
    second.stop().await;
    app.stop().await;
}
