//! The store conformance suite: every scenario runs on PostGIS and on the embedded SQLite
//! store, through the real service (HTTP in, HTTP out) and the [`Store`] interface, with
//! the same assertions. A last test feeds both the same reports and requires the same
//! defects, journal and counts from each.

use crate::helpers::*;
use pvfleet::auth::Role;
use pvfleet::store::{AnyStore, SiteTx, Store, StoreError};
use serde_json::{json, Value};

on_both!(sites_uavs_and_tokens, sites_uavs_and_tokens_behave);
on_both!(reports_consolidate_replay_and_conflict, reports_behave);
on_both!(merges_redirect_and_journal, merges_behave);
on_both!(list_filters_sorts_and_cursors, list_behaves);
on_both!(status_workflow_and_reopen, status_behaves);
on_both!(exports_and_map, exports_behave);
on_both!(layout_recluster_and_severity, site_settings_behave);
on_both!(a_failed_transaction_leaves_nothing, rollback_behaves);
on_both!(
    the_summary_counts_follow_every_change_of_the_defects,
    counts_behave
);
on_both!(
    rejected_reports_are_kept_within_their_retention,
    retention_behaves
);
on_both!(
    a_working_set_dropped_and_read_again_gives_the_whole_historys_defects,
    working_set_behaves
);
on_both!(
    absorbed_sightings_stay_in_the_store_and_follow_their_hosts,
    absorbed_behaves
);

async fn app(backend: Backend) -> TestApp {
    spawn_app_on(backend, None, "", None).await
}

fn det_at(id: &str, class: &str, conf: f64, east: f64, north: f64) -> Value {
    let (lat, lon) = at(east, north);
    detection(id, class, conf, lat, lon)
}

async fn sites_uavs_and_tokens_behave(b: Backend) {
    let app = app(b).await;
    let s = &app.store;
    assert!(s.site_exists("S1").await.unwrap());
    assert!(!s.site_exists("nope").await.unwrap());
    let again = s.create_site("S1", "dup", 1.0, 2).await;
    assert!(matches!(again, Err(StoreError::Conflict(_))), "{again:?}");
    let site = s.create_site("S9", "Nine", 0.8, 3).await.unwrap();
    assert_eq!(
        (site.eps_m, site.min_pts, site.consolidation_seq),
        (0.8, 3, 0)
    );
    // A site without defects reads as zeros (the embedded store once panicked on the
    // integer 0 its empty sum of power loss gave).
    let detail = json_of(s.site_detail("S9").await.unwrap().unwrap());
    assert_eq!(detail["reports"], 0);
    assert_eq!(detail["estimated_affected_kw"], 0.0);
    let summary = s.scada_summary("S9").await.unwrap().unwrap();
    assert_eq!(summary.open_alarms, 0);
    assert!(matches!(
        s.register_uav("nope", "U9", None).await,
        Err(StoreError::NotFound(_))
    ));
    // Registering again keeps the model unless a new one is given.
    s.register_uav("S9", "U9", Some("M300")).await.unwrap();
    s.register_uav("S9", "U9", None).await.unwrap();
    let uavs = json_of(s.uavs("S9").await.unwrap());
    assert_eq!(uavs.as_array().unwrap().len(), 1);
    assert_eq!(uavs[0]["model"], "M300");
    // Tokens: a bound ingest token authenticates to its rights; a wrong secret, a revoked
    // token and an unknown id do not.
    let t = token(s, Role::Ingest, &["S9"], Some("U9")).await;
    let p = s.authenticate(&t).await.unwrap().expect("live token");
    assert_eq!(
        (p.role, p.uav_id.as_deref(), p.site_ids.clone()),
        (Role::Ingest, Some("U9"), vec!["S9".to_string()])
    );
    let mut wrong = t.clone();
    wrong.pop();
    wrong.push(if t.ends_with('a') { 'b' } else { 'a' });
    assert!(s.authenticate(&wrong).await.unwrap().is_none());
    assert!(s.authenticate("pvf_nope_secret").await.unwrap().is_none());
    let listed = s.list_tokens().await.unwrap();
    assert!(listed.iter().any(|i| i.token_id == p.token_id));
    s.revoke_token(&p.token_id).await.unwrap();
    assert!(s.authenticate(&t).await.unwrap().is_none());
    assert!(matches!(
        s.revoke_token("nope").await,
        Err(StoreError::NotFound(_))
    ));
    assert!(s.has_tokens().await.unwrap());
    // A token bound to a missing site is refused and nothing is stored.
    let before = s.list_tokens().await.unwrap().len();
    let bad = pvfleet::admin::create_token(
        s,
        &pvfleet::admin::TokenRequest {
            role: Role::Viewer,
            sites: vec!["nope".into()],
            uav: None,
            label: None,
            expires_in_days: None,
        },
    )
    .await;
    assert!(bad.is_err());
    assert_eq!(s.list_tokens().await.unwrap().len(), before);
    // Sites as the API lists them.
    let sites = app.get_json("/api/v1/sites", &app.admin).await;
    let ids: Vec<&str> = sites["sites"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["site_id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["S1", "S2", "S9"]);
    app.stop().await;
}

async fn reports_behave(b: Backend) {
    let app = app(b).await;
    let r1 = report(
        "r1",
        "S1",
        "U1",
        vec![
            det_at("a", "hotspot", 0.9, 0.0, 0.0),
            det_at("b", "diode", 0.8, 10.0, 0.0),
        ],
    );
    let (status, body) = app.post_report(&app.ingest_u1, &r1).await;
    assert_eq!(status, 201, "{body}");
    assert_eq!(body["status"], "stored");
    assert_eq!(body["consolidation_seq"], 1);
    // The same observation seen by U2 joins U1's defect.
    let r2 = report(
        "r2",
        "S1",
        "U2",
        vec![det_at("a2", "hotspot", 0.7, 0.3, 0.0)],
    );
    let (status, body2) = app.post_report(&app.ingest_u2, &r2).await;
    assert_eq!(status, 201, "{body2}");
    assert_eq!(body2["detections"][0]["assignment"], "joined");
    assert_eq!(
        body2["detections"][0]["defect_id"],
        body["detections"][0]["defect_id"]
    );
    // A replay answers the original result and writes nothing.
    let (status, replay) = app.post_report(&app.ingest_u1, &r1).await;
    assert_eq!(status, 200, "{replay}");
    assert_eq!(replay["status"], "duplicate");
    assert_eq!(replay["detections"], body["detections"]);
    // The same id with other content is a conflict.
    let mut other = r1.clone();
    other["detections"][0]["conf"] = json!(0.5);
    assert_eq!(app.post_report(&app.ingest_u1, &other).await.0, 409);
    // An unregistered UAV is refused by field.
    let t = token(&app.store, Role::Ingest, &["S1"], Some("U7")).await;
    let (status, problem) = app
        .post_report(
            &t,
            &report(
                "r7",
                "S1",
                "U7",
                vec![det_at("x", "hotspot", 0.9, 50.0, 0.0)],
            ),
        )
        .await;
    assert_eq!(status, 422, "{problem}");
    // Counts, report status, flights.
    let site = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(site["reports"], 2);
    assert_eq!(site["observations"], 3);
    assert_eq!(site["defects"], 2);
    assert_eq!(site["uavs"], 2);
    let stored = app.store.report_status("U1", "r1").await.unwrap();
    let stored: Vec<(String, i64)> = stored.into_iter().map(|s| (s.0, s.2)).collect();
    assert_eq!(stored, [("S1".to_string(), 1)]);
    assert!(app
        .store
        .report_status("U1", "nope")
        .await
        .unwrap()
        .is_empty());
    let flights = json_of(app.store.flights("S1", Some("U1")).await.unwrap());
    assert_eq!(flights.as_array().unwrap().len(), 1);
    assert_eq!(flights[0]["reports"], 1);
    assert_eq!(flights[0]["detections"], 2);
    assert_eq!(flights[0]["defects"], 2);
    let area = flights[0]["coverage"]["bbox_area_m2"].as_f64().unwrap();
    assert_eq!(
        area, 0.0,
        "both sightings on one parallel: a box of no area"
    );
    let uavs = json_of(app.store.uavs("S1").await.unwrap());
    assert_eq!(uavs[0]["reports"], 1);
    assert_eq!(uavs[1]["detections"], 1);
    app.stop().await;
}

async fn merges_behave(b: Backend) {
    let app = app(b).await;
    app.without_split("S1").await;
    // Two defects 1.6 m apart, then a sighting between them bridges both (eps 1 m).
    let r1 = report(
        "m1",
        "S1",
        "U1",
        vec![
            det_at("a", "hotspot", 0.9, 0.0, 0.0),
            det_at("b", "hotspot", 0.9, 0.1, 0.0),
            det_at("c", "hotspot", 0.9, 1.6, 0.0),
            det_at("d", "hotspot", 0.9, 1.7, 0.0),
        ],
    );
    let (_, first) = app.post_report(&app.ingest_u1, &r1).await;
    let older = first["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let younger = first["detections"][2]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_ne!(older, younger);
    let bridge = report(
        "m2",
        "S1",
        "U2",
        vec![
            det_at("e", "hotspot", 0.9, 0.8, 0.0),
            det_at("f", "hotspot", 0.9, 0.85, 0.0),
        ],
    );
    let (status, merged) = app.post_report(&app.ingest_u2, &bridge).await;
    assert_eq!(status, 201, "{merged}");
    assert_eq!(merged["merges"].as_array().unwrap().len(), 1, "{merged}");
    let survivor = merged["merges"][0]["into"].as_str().unwrap().to_string();
    let absorbed = merged["merges"][0]["from"].as_str().unwrap().to_string();
    // The merged-away id redirects to the survivor, which lists the merge and every sighting.
    let r = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap()
        .get(app.url(&format!("/api/v1/defects/{absorbed}")))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 308);
    let detail = app
        .get_json(&format!("/api/v1/defects/{survivor}"), &app.admin)
        .await;
    assert_eq!(detail["observations"], 6);
    assert_eq!(detail["observation_list"].as_array().unwrap().len(), 6);
    assert_eq!(detail["merged_from"][0]["from"], absorbed.as_str());
    assert_eq!(detail["polygon"]["type"], "Polygon");
    // The journal: raised twice, then merged; strictly increasing, gap-free.
    let alarms = app.store.alarms("S1", 0, 100).await.unwrap();
    let seqs: Vec<i64> = alarms.iter().map(|a| a.seq).collect();
    assert_eq!(seqs, (1..=seqs.len() as i64).collect::<Vec<_>>());
    let events: Vec<&str> = alarms.iter().map(|a| a.event.as_str()).collect();
    assert_eq!(&events[..2], ["raised", "raised"]);
    assert!(events.contains(&"merged"), "{events:?}");
    let merged_event = alarms.iter().find(|a| a.event == "merged").unwrap();
    assert_eq!(merged_event.class.as_deref(), Some("hotspot_single"));
    assert!(merged_event.alarm_code > 0);
    let after = app.store.alarms("S1", seqs[0], 1).await.unwrap();
    assert_eq!(after.len(), 1);
    assert_eq!(after[0].seq, seqs[1]);
    let scada = app.store.scada_summary("S1").await.unwrap().unwrap();
    assert_eq!(scada.open_alarms, 1);
    assert_eq!(scada.last_seq, *seqs.last().unwrap());
    assert!(app.store.scada_summary("nope").await.unwrap().is_none());
    app.stop().await;
}

/// Every page of `path`'s list, following cursors: the defect ids in order.
async fn all_pages(app: &TestApp, query: &str) -> Vec<String> {
    let mut ids = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let mut path = format!("/api/v1/sites/S1/defects?limit=3&{query}");
        if let Some(c) = &cursor {
            path.push_str(&format!("&cursor={c}"));
        }
        let page = app.get_json(&path, &app.admin).await;
        for d in page["defects"].as_array().unwrap() {
            ids.push(d["defect_id"].as_str().unwrap().to_string());
        }
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => return ids,
        }
    }
}

async fn list_behaves(b: Backend) {
    let app = app(b).await;
    let classes = ["hotspot", "diode", "soiling", "crack", "hotspot"];
    let mut dets = Vec::new();
    for i in 0..11 {
        let mut d = det_at(
            &format!("d{i}"),
            classes[i % classes.len()],
            0.5 + i as f64 * 0.04,
            i as f64 * 5.0,
            0.0,
        );
        // Some without a temperature: they sort lowest.
        if i % 4 == 0 {
            d.as_object_mut().unwrap().remove("temp_C");
        } else {
            d["temp_C"] = json!(40.0 + (i * 7 % 11) as f64);
        }
        dets.push(d);
    }
    let mut r = report("l1", "S1", "U1", dets);
    r["ts_utc"] = json!("2025-09-30T10:00:00Z");
    let (status, body) = app.post_report(&app.ingest_u1, &r).await;
    assert_eq!(status, 201, "{body}");
    let all = app
        .get_json("/api/v1/sites/S1/defects?limit=1000", &app.admin)
        .await;
    let all = all["defects"].as_array().unwrap().clone();
    assert_eq!(all.len(), 11);
    // Each order, paged three at a time, yields every defect once, in the order the
    // fields say.
    for (sort, key) in [
        ("last_seen", "last_seen"),
        ("first_seen", "first_seen"),
        ("temp_peak_c", "temp_peak_c"),
        ("conf_max", "conf_max"),
        ("severity", "coa"),
        ("id", "defect_id"),
    ] {
        for desc in [true, false] {
            let q = format!("sort={}{sort}", if desc { "-" } else { "" });
            let paged = all_pages(&app, &q).await;
            let mut expected = all.clone();
            expected.sort_by(|x, y| {
                let v = |d: &Value| match &d[key] {
                    Value::Number(n) => json!(n.as_f64().unwrap()),
                    Value::Null => json!(-1e300),
                    other => other.clone(),
                };
                let o = match (v(x), v(y)) {
                    (Value::Number(a), Value::Number(b)) => {
                        a.as_f64().unwrap().total_cmp(&b.as_f64().unwrap())
                    }
                    (a, b) => a.as_str().cmp(&b.as_str()),
                }
                .then_with(|| x["defect_id"].as_str().cmp(&y["defect_id"].as_str()));
                if desc {
                    o.reverse()
                } else {
                    o
                }
            });
            let expected: Vec<&str> = expected
                .iter()
                .map(|d| d["defect_id"].as_str().unwrap())
                .collect();
            assert_eq!(paged, expected, "{q}");
        }
    }
    // Filters.
    let count = |v: Value| v["defects"].as_array().unwrap().len();
    let q = |s: &str| format!("/api/v1/sites/S1/defects?limit=1000&{s}");
    assert_eq!(
        count(app.get_json(&q("class=hotspot_single"), &app.admin).await),
        5
    );
    assert_eq!(
        count(
            app.get_json(&q("class=hotspot_single,cracking"), &app.admin)
                .await
        ),
        7
    );
    assert_eq!(count(app.get_json(&q("min_conf=0.8"), &app.admin).await), 3);
    let (south, west) = at(-1.0, -1.0);
    let (north, east) = at(12.0, 1.0);
    let bbox = format!("bbox={west},{south},{east},{north}");
    assert_eq!(
        count(app.get_json(&q(&bbox), &app.admin).await),
        3,
        "{bbox}"
    );
    assert_eq!(count(app.get_json(&q("uav=U1"), &app.admin).await), 11);
    assert_eq!(count(app.get_json(&q("uav=U2"), &app.admin).await), 0);
    assert_eq!(
        count(app.get_json(&q("flight=U1-f1"), &app.admin).await),
        11
    );
    assert_eq!(count(app.get_json(&q("status=open"), &app.admin).await), 11);
    assert_eq!(
        count(
            app.get_json(&q("last_seen_after=2025-09-30T10:00:01Z"), &app.admin)
                .await
        ),
        0
    );
    app.stop().await;
}

async fn status_behaves(b: Backend) {
    let app = app(b).await;
    let r1 = report(
        "s1",
        "S1",
        "U1",
        vec![det_at("a", "hotspot", 0.9, 0.0, 0.0)],
    );
    let (_, body) = app.post_report(&app.ingest_u1, &r1).await;
    let id = body["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let path = format!("/api/v1/defects/{id}");
    let (status, v) = app
        .patch(
            &path,
            &app.admin,
            json!({"status": "acknowledged", "comment": "seen"}),
        )
        .await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["status"], "acknowledged");
    // Unchanged: no new audit entry.
    assert_eq!(
        app.patch(&path, &app.admin, json!({"status": "acknowledged"}))
            .await
            .0,
        200
    );
    // A stale expectation is refused.
    let (status, _) = app
        .patch(
            &path,
            &app.admin,
            json!({"status": "resolved", "expected_status": "open"}),
        )
        .await;
    assert_eq!(status, 409);
    assert_eq!(
        app.patch(&path, &app.admin, json!({"status": "resolved"}))
            .await
            .0,
        200
    );
    // Seen again: reopened by pvfleet, with its audit entry and a raised event.
    let r2 = report(
        "s2",
        "S1",
        "U2",
        vec![det_at("b", "hotspot", 0.9, 0.2, 0.0)],
    );
    assert_eq!(app.post_report(&app.ingest_u2, &r2).await.0, 201);
    let detail = app.get_json(&path, &app.admin).await;
    assert_eq!(detail["status"], "open");
    let history: Vec<(String, String, String)> = detail["status_history"]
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
    assert_eq!(history[2].0, "resolved");
    assert_eq!(history[2].2, "pvfleet");
    let events: Vec<String> = app
        .store
        .alarms("S1", 0, 100)
        .await
        .unwrap()
        .into_iter()
        .map(|a| a.event)
        .collect();
    assert_eq!(events, ["raised", "updated", "cleared", "raised"]);
    assert_eq!(app.store.sites_of(&id).await.unwrap(), ["S1"]);
    app.stop().await;
}

async fn exports_behave(b: Backend) {
    let app = app(b).await;
    let dets: Vec<Value> = (0..7)
        .map(|i| det_at(&format!("e{i}"), "hotspot", 0.9, i as f64 * 4.0, 2.0))
        .collect();
    assert_eq!(
        app.post_report(&app.ingest_u1, &report("x1", "S1", "U1", dets))
            .await
            .0,
        201
    );
    let (status, text) = app
        .get("/api/v1/sites/S1/defects.geojson", &app.admin)
        .await;
    assert_eq!(status, 200);
    let fc: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(fc["features"].as_array().unwrap().len(), 7);
    let ring = &fc["features"][0]["geometry"]["coordinates"][0];
    assert!(ring.as_array().unwrap().len() >= 4, "{ring}");
    let (status, kml) = app.get("/api/v1/sites/S1/defects.kml", &app.admin).await;
    assert_eq!(status, 200);
    assert_eq!(kml.matches("<Placemark").count(), 7);
    let (status, csv) = app.get("/api/v1/sites/S1/defects.csv", &app.admin).await;
    assert_eq!(status, 200);
    assert_eq!(csv.lines().count(), 8);
    let (status, svg) = app.get("/api/v1/sites/S1/map.svg", &app.admin).await;
    assert_eq!(status, 200);
    assert!(svg.contains("</svg>"));
    let extent = app.store.site_extent("S1").await.unwrap().unwrap();
    let (lat0, lon0) = at(0.0, 2.0);
    assert!(extent.min_lat < lat0 && lat0 < extent.max_lat, "{extent:?}");
    assert!(extent.min_lon < lon0 && lon0 < extent.max_lon, "{extent:?}");
    assert!(app.store.site_extent("S2").await.unwrap().is_none());
    app.stop().await;
}

async fn site_settings_behave(b: Backend) {
    let app = app(b).await;
    app.without_split("S1").await;
    // Two hot cells on neighbouring modules 1.2 m apart chain at eps 1.5 m without a layout.
    let r = report(
        "k1",
        "S1",
        "U1",
        vec![
            det_at("a", "hotspot", 0.9, 0.4, 0.0),
            det_at("b", "hotspot", 0.9, 0.5, 0.0),
            det_at("c", "hotspot", 0.9, 1.6, 0.0),
            det_at("d", "hotspot", 0.9, 1.7, 0.0),
        ],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &r).await.0, 201);
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            json!({"eps_m": 1.5}).to_string(),
        )
        .await;
    assert_eq!(r.status().as_u16(), 200, "{}", r.text().await.unwrap());
    assert_eq!(
        json_of(app.store.site_detail("S1").await.unwrap().unwrap())["defects"],
        1
    );
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout",
            &app.admin,
            layout_geojson(4).to_string(),
        )
        .await;
    assert_eq!(r.status().as_u16(), 200, "{}", r.text().await.unwrap());
    let detail = json_of(app.store.site_detail("S1").await.unwrap().unwrap());
    assert_eq!(detail["modules"], 4);
    assert_eq!(detail["settings"]["consolidation"], "module_aware");
    assert_eq!(
        detail["defects"], 2,
        "the layout keeps the two modules apart"
    );
    // The map draws the layout's 4 modules and the 2 defects.
    let (_, svg) = app.get("/api/v1/sites/S1/map.svg", &app.admin).await;
    assert!(svg.matches("<polygon").count() >= 4, "{svg}");
    // Severity thresholds regrade: ΔT 20 K is CoA 2 at 10/40 and CoA 3 at 5/15.
    let dt = report(
        "k2",
        "S1",
        "U2",
        vec![{
            let mut d = det_at("t", "hotspot", 0.9, 5.5, 0.0);
            d["ref_temp_C"] = json!(50.0);
            d
        }],
    );
    let (status, body) = app.post_report(&app.ingest_u2, &dt).await;
    assert_eq!(status, 201, "{body}");
    let id = body["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let before = app
        .get_json(&format!("/api/v1/defects/{id}"), &app.admin)
        .await;
    let (status, v) = app
        .patch(
            "/api/v1/admin/sites/S1",
            &app.admin,
            json!({"coa2_delta_t_k": 5.0, "coa3_delta_t_k": 15.0, "module_power_w": 500.0}),
        )
        .await;
    assert_eq!(status, 200, "{v}");
    let after = app
        .get_json(&format!("/api/v1/defects/{id}"), &app.admin)
        .await;
    assert_eq!(
        (before["coa"].clone(), after["coa"].clone()),
        (json!(2), json!(3))
    );
    let detail = json_of(app.store.site_detail("S1").await.unwrap().unwrap());
    assert_eq!(detail["settings"]["module_power_w"], 500.0);
    app.stop().await;
}

async fn rollback_behaves(b: Backend) {
    let app = app(b).await;
    let r = report(
        "t1",
        "S1",
        "U1",
        vec![det_at("a", "hotspot", 0.9, 0.0, 0.0)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &r).await.0, 201);
    let before = json_of(app.store.site_detail("S1").await.unwrap().unwrap());
    // Write through the interface, then drop the transaction: nothing stays.
    {
        let mut tx = app.store.begin().await.unwrap();
        let site = tx.lock_site("S1").await.unwrap().unwrap();
        tx.journal(
            "S1",
            &[pvfleet_core::journal::JournalEvent::merged(
                "X", "Y", None, None,
            )],
        )
        .await
        .unwrap();
        let changed = pvfleet::store::LockedSite {
            eps_m: 3.0,
            min_pts: 5,
            split: !site.split,
            split_reports: !site.split_reports,
            pos_sigma_m: 1.0,
            ..site.clone()
        };
        tx.save_clustering("S1", &changed).await.unwrap();
        assert_eq!(site.consolidation_seq, 1);
    }
    let after = json_of(app.store.site_detail("S1").await.unwrap().unwrap());
    assert_eq!(before, after);
    assert_eq!(app.store.alarms("S1", 0, 100).await.unwrap().len(), 1);
    assert!(app.store.ping().await);
    app.stop().await;
}

/// Numbers as f64 (70 and 70.0 are one temperature), recursively.
fn numbers_as_f64(v: &mut Value) {
    match v {
        Value::Number(n) => *v = json!(n.as_f64().unwrap()),
        Value::Array(a) => a.iter_mut().for_each(numbers_as_f64),
        Value::Object(o) => o.values_mut().for_each(numbers_as_f64),
        _ => {}
    }
}

/// The defects, journal and counts a fixed sequence of reports leaves, as comparable JSON.
async fn outcome_of(store: &AnyStore, app: &TestApp, site_id: &str) -> Value {
    let list = app
        .get_json(
            &format!("/api/v1/sites/{site_id}/defects?limit=1000&sort=id"),
            &app.admin,
        )
        .await;
    let defects: Vec<Value> = list["defects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            let mut d = d.clone();
            let obj = d.as_object_mut().unwrap();
            // Stamped by the database clock, and centroids compared to 1e-9°.
            obj.remove("updated_at");
            let c = obj["centroid_wgs84"].clone();
            obj.insert(
                "centroid_wgs84".into(),
                json!([
                    (c[0].as_f64().unwrap() * 1e9).round(),
                    (c[1].as_f64().unwrap() * 1e9).round()
                ]),
            );
            for k in ["conf_mean", "area_m2"] {
                let x = obj[k].as_f64().unwrap();
                obj.insert(k.into(), json!((x * 1e9).round()));
            }
            d
        })
        .collect();
    let journal: Vec<Value> = store
        .alarms(site_id, 0, 10_000)
        .await
        .unwrap()
        .into_iter()
        .map(|a| json!([a.seq, a.event, a.defect_id, a.alarm_code]))
        .collect();
    let mut site = json_of(store.site_detail(site_id).await.unwrap().unwrap());
    site.as_object_mut().unwrap().remove("created_at");
    site.as_object_mut().unwrap().remove("last_report_at");
    let mut out = json!({"defects": defects, "journal": journal, "site": site});
    numbers_as_f64(&mut out);
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn both_backends_give_the_same_defects_for_the_same_reports() {
    let pg = app(Backend::Postgis).await;
    let lite = app(Backend::Sqlite).await;
    // A small fleet: 3 passes of both UAVs over 20 defects with position noise, so that
    // sightings join, chain and merge.
    let mut reports = Vec::new();
    for pass in 0..3 {
        for (k, uav) in ["U1", "U2"].iter().enumerate() {
            let dets: Vec<Value> = (0..20)
                .map(|i| {
                    let jitter = ((pass * 7 + k * 3 + i) % 5) as f64 * 0.15;
                    let class = ["hotspot", "diode", "soiling", "bypass_diode"][i % 4];
                    det_at(
                        &format!("p{pass}d{i}"),
                        class,
                        0.6 + (i % 4) as f64 * 0.1,
                        (i as f64) * 3.0 + jitter,
                        jitter,
                    )
                })
                .collect();
            let mut r = report(&format!("p{pass}-{uav}"), "S1", uav, dets);
            r["flight_id"] = json!(format!("{uav}-pass{pass}"));
            r["ts_utc"] = json!(format!("2025-10-0{}T10:00:00Z", pass + 1));
            reports.push((*uav, r));
        }
    }
    for app in [&pg, &lite] {
        for (uav, r) in &reports {
            let t = if *uav == "U1" {
                &app.ingest_u1
            } else {
                &app.ingest_u2
            };
            let (status, body) = app.post_report(t, r).await;
            assert_eq!(status, 201, "{body}");
        }
    }
    let a = outcome_of(&pg.store, &pg, "S1").await;
    let b = outcome_of(&lite.store, &lite, "S1").await;
    let n = a["defects"].as_array().unwrap().len();
    assert!((15..=20).contains(&n), "120 sightings of 20 defects: {n}");
    assert_eq!(a["defects"], b["defects"]);
    assert_eq!(a["journal"], b["journal"]);
    assert_eq!(a["site"], b["site"]);
    assert_eq!(pg.store.backend(), "postgis");
    assert_eq!(lite.store.backend(), "sqlite");
    pg.stop().await;
    lite.stop().await;
}

/// The SCADA summary's and the site overview's counts (kept with the defects, not counted
/// per poll) against a recount of the defect list, after each kind of change.
async fn check_counts(app: &TestApp, step: &str) {
    let list = app
        .get_json("/api/v1/sites/S1/defects?limit=1000", &app.admin)
        .await;
    let defects = list["defects"].as_array().unwrap();
    let open = |d: &&Value| {
        ["open", "acknowledged", "dispatched"].contains(&d["status"].as_str().unwrap())
            && d["evidence"]["state"] != "transient"
    };
    let count_by = |keep: &dyn Fn(&&Value) -> bool, key: &dyn Fn(&Value) -> String| {
        let mut m = std::collections::BTreeMap::<String, i64>::new();
        for d in defects.iter().filter(|d| keep(d)) {
            *m.entry(key(d)).or_default() += 1;
        }
        m
    };
    let summary = app.store.scada_summary("S1").await.unwrap().unwrap();
    let detail = json_of(app.store.site_detail("S1").await.unwrap().unwrap());
    let n_open = defects.iter().filter(open).count() as i64;
    assert!(!defects.is_empty(), "{step}: defects to count");
    assert_eq!(summary.open_alarms, n_open, "{step}");
    assert_eq!(detail["open_defects"], n_open, "{step}");
    assert_eq!(detail["defects"], defects.len(), "{step}");
    for (coa, got) in [
        (1, summary.open_none),
        (2, summary.open_thermal),
        (3, summary.open_safety),
    ] {
        let want = defects
            .iter()
            .filter(open)
            .filter(|d| d["coa"] == coa)
            .count();
        assert_eq!(got, want as i64, "{step}: open of CoA {coa}");
    }
    let class = |d: &Value| d["class"].as_str().unwrap().to_string();
    assert_eq!(summary.open_by_class, count_by(&open, &class), "{step}");
    assert_eq!(
        json!(summary.open_by_class),
        detail["open_by_class"],
        "{step}"
    );
    let status = |d: &Value| d["status"].as_str().unwrap().to_string();
    assert_eq!(
        detail["by_status"],
        json!(count_by(&|_| true, &status)),
        "{step}"
    );
    let state = |d: &Value| d["evidence"]["state"].as_str().unwrap().to_string();
    let mut by_state = count_by(&|_| true, &state);
    for s in ["confirmed", "probable", "unconfirmed", "transient"] {
        by_state.entry(s.to_string()).or_default();
    }
    assert_eq!(summary.by_evidence, by_state, "{step}");
    let hottest = defects
        .iter()
        .filter(open)
        .filter_map(|d| d["temp_peak_c"].as_f64())
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))));
    assert_eq!(summary.highest_temp_c, hottest, "{step}");
    let newest = defects
        .iter()
        .map(|d| d["updated_at"].as_str().unwrap().to_string())
        .max()
        .unwrap();
    let last = summary.last_update.expect("a last change").to_rfc3339();
    assert!(
        last.as_str() >= &newest[..19],
        "{step}: last change {last} before the newest listed {newest}"
    );
}

async fn counts_behave(b: Backend) {
    let app = app(b).await;
    app.without_split("S1").await;
    let mut r = report(
        "c1",
        "S1",
        "U1",
        vec![
            det_at("a", "hotspot", 0.9, 0.0, 0.0),
            det_at("b", "hotspot", 0.9, 0.1, 0.0),
            det_at("c", "hotspot", 0.9, 1.6, 0.0),
            det_at("d", "hotspot", 0.9, 1.7, 0.0),
            det_at("e", "diode", 0.8, 20.0, 0.0),
            det_at("f", "soiling", 0.7, 40.0, 0.0),
            det_at("g", "crack", 0.9, 60.0, 0.0),
        ],
    );
    r["detections"][4]["temp_peak_c"] = json!(91.5);
    let (status, first) = app.post_report(&app.ingest_u1, &r).await;
    assert_eq!(status, 201, "{first}");
    check_counts(&app, "after the first report").await;
    // A second UAV's sightings: one bridges the first two defects (a merge), one re-sees
    // the diode (an update of a counted defect).
    let bridge = report(
        "c2",
        "S1",
        "U2",
        vec![
            det_at("h", "hotspot", 0.9, 0.8, 0.0),
            det_at("i", "hotspot", 0.9, 0.85, 0.0),
            det_at("j", "diode", 0.8, 20.1, 0.0),
        ],
    );
    let (status, merged) = app.post_report(&app.ingest_u2, &bridge).await;
    assert_eq!(status, 201, "{merged}");
    assert_eq!(merged["merges"].as_array().unwrap().len(), 1, "{merged}");
    check_counts(&app, "after a merge").await;
    // Operators close two: the hottest (so the summary's highest temperature moves) and
    // another as a false positive.
    let id = |i: usize| {
        first["detections"][i]["defect_id"]
            .as_str()
            .unwrap()
            .to_string()
    };
    for (i, to) in [(4, "resolved"), (5, "false_positive")] {
        let (status, v) = app
            .patch(
                &format!("/api/v1/defects/{}", id(i)),
                &app.admin,
                json!({ "status": to }),
            )
            .await;
        assert_eq!(status, 200, "{v}");
    }
    check_counts(&app, "after status changes").await;
    // A recluster rewrites the site's defects.
    let r = app
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &app.admin,
            json!({"eps_m": 1.5}).to_string(),
        )
        .await;
    assert_eq!(r.status().as_u16(), 200, "{}", r.text().await.unwrap());
    check_counts(&app, "after a recluster").await;
    // A failed transaction leaves the counts as they were.
    let before = app.store.scada_summary("S1").await.unwrap().unwrap();
    {
        let mut tx = app.store.begin().await.unwrap();
        let site = tx.lock_site("S1").await.unwrap().unwrap();
        tx.save_clustering("S1", &site).await.unwrap();
    }
    let after = app.store.scada_summary("S1").await.unwrap().unwrap();
    assert_eq!(
        (before.open_alarms, &before.open_by_class),
        (after.open_alarms, &after.open_by_class)
    );
    check_counts(&app, "after a rolled-back transaction").await;
    app.stop().await;
}

/// `rejected_reports` is bounded: refused reports past their age go, and beyond the cap the
/// oldest go first (a UAV sending garbage at its rate limit cannot grow it without end).
async fn retention_behaves(b: Backend) {
    let app = app(b).await;
    for i in 0..5 {
        app.store
            .insert_rejected(
                Some("S1"),
                Some("U1"),
                "http",
                format!("garbage {i}").as_bytes(),
                "malformed",
                &json!([]),
            )
            .await
            .unwrap();
    }
    let long_ago = chrono::Utc::now() - chrono::Duration::days(30);
    // Nothing is old yet; the cap of 2 keeps the two newest.
    assert_eq!(app.store.prune_rejected(long_ago, 2).await.unwrap(), 3);
    assert_eq!(
        app.store.prune_rejected(long_ago, 2).await.unwrap(),
        0,
        "idempotent"
    );
    if b == Backend::Postgis {
        let raws: Vec<Vec<u8>> =
            sqlx::query_scalar("SELECT raw FROM rejected_reports ORDER BY rejected_id")
                .fetch_all(app.pool())
                .await
                .unwrap();
        assert_eq!(raws, [b"garbage 3".to_vec(), b"garbage 4".to_vec()]);
    }
    // Everything received before now + 1 s is past an age of "now".
    let later = chrono::Utc::now() + chrono::Duration::seconds(1);
    assert_eq!(app.store.prune_rejected(later, 100).await.unwrap(), 2);
    app.stop().await;
}

/// The consolidation working set is a cache: a replica that keeps nothing between reports
/// (budget 0: dropped after each commit, unless its last read left it over half its size)
/// and reads what each report reaches from the store leaves the same defects, journal and
/// counts as one that keeps the site, on a simulated fleet (glare, coverage, a layout,
/// sightings that chain, merge and split).
async fn working_set_behaves(b: Backend) {
    let kept = app(b).await;
    let dropped = spawn_app_tuned(b, |c| c.consolidation_cache_bytes = 0).await;
    for app in [&kept, &dropped] {
        let args = pvfleet::tools::simulate::SimulateArgs {
            url: format!("http://{}", app.addr),
            token: app.admin.clone(),
            mqtt_url: None,
            transport: pvfleet::tools::simulate::Transport::Http,
            site: "SIM".into(),
            fleet: pvfleet::tools::eval::FleetArgs {
                modules: 1040,
                uavs: 2,
                flights: 3,
                seed: 5,
            },
            no_rtk: false,
            import_layout: true,
        };
        pvfleet::tools::simulate::simulate(&args).await.unwrap();
    }
    let a = outcome_of(&kept.store, &kept, "SIM").await;
    let d = outcome_of(&dropped.store, &dropped, "SIM").await;
    let n = a["defects"].as_array().unwrap().len();
    assert!(n >= 20, "{n} defects");
    assert_eq!(a["defects"], d["defects"]);
    assert_eq!(a["journal"], d["journal"]);
    assert_eq!(a["site"], d["site"]);
    // The one kept its working set whole; the other dropped its set again and again and
    // read what each report reached back from the store.
    let (k, d) = (kept.metrics().await, dropped.metrics().await);
    let stored = a["site"]["observations"].as_f64().unwrap();
    let held = "pvfleet_consolidation_index_observations";
    let drops = "pvfleet_consolidation_working_set_drops_total";
    let reads = "pvfleet_consolidation_working_set_reads_total";
    assert_eq!(
        metric(&k, held),
        stored,
        "the kept working set holds the site"
    );
    assert_eq!(metric(&k, drops), 0.0);
    assert_eq!(metric(&k, reads), 0.0);
    // What the kept set holds: every live defect of the site (the list shows the live
    // ones), and its indexed sightings among the held ones.
    assert_eq!(
        metric(&k, "pvfleet_consolidation_index_defects"),
        n as f64,
        "the kept working set holds every live defect"
    );
    let indexed = metric(&k, "pvfleet_consolidation_index_indexed");
    assert!(indexed > 0.0 && indexed <= stored, "{indexed} of {stored}");
    assert!(metric(&d, drops) >= 3.0, "{}", metric(&d, drops));
    assert!(metric(&d, reads) > 0.0);
    if b == Backend::Postgis {
        // The store's tile column (migration 0019) is the core's `tile_key`, which the
        // reads of a report's tiles rely on.
        let rows: Vec<(i64, f64, f64)> = sqlx::query_as(
            "SELECT tile, ST_Y(centroid::geometry), ST_X(centroid::geometry) FROM observations",
        )
        .fetch_all(dropped.pool())
        .await
        .unwrap();
        assert!(rows.len() as f64 >= stored);
        for (tile, lat, lon) in rows {
            let key =
                pvfleet_core::neighbourhood::tile_key(pvfleet_core::geodesy::LatLon::new(lat, lon));
            assert_eq!(tile, key, "({lat}, {lon})");
        }
    }
    kept.stop().await;
    dropped.stop().await;
}

/// Every stored sighting's defect and host.
async fn assignments(store: &AnyStore, site_id: &str) -> Vec<pvfleet::store::StoredAssignment> {
    let mut tx = store.begin().await.unwrap();
    tx.lock_site(site_id).await.unwrap().unwrap();
    tx.observation_defects(site_id).await.unwrap()
}

/// A dense site (three spots 0.6 and 0.7 m apart seen by 60 reports, so that fine cells
/// saturate and the split moves hosting sightings between defects): absorbed sightings
/// record their hosts and are never read back, yet a replica that drops its working set
/// after every report ends with the same defects, journal, counts and rows as one that
/// keeps it, every absorbed row has its host's defect, and a recluster changes nothing.
async fn absorbed_behaves(b: Backend) {
    let kept = app(b).await;
    let dropped = spawn_app_tuned(b, |c| c.consolidation_cache_bytes = 0).await;
    let spots = [(0.0, 0.0), (0.6, 0.0), (1.3, 0.0)];
    let per_report = 12;
    let reports = 60;
    for app in [&kept, &dropped] {
        for r in 0..reports {
            let dets: Vec<Value> = (0..per_report)
                .map(|i| {
                    let (e, n) = spots[i % 3];
                    // A deterministic scatter of up to 0.3 m about the spot.
                    let k = (r * per_report + i) as f64;
                    let (dist, bearing) = (0.3 * ((k * 0.618).fract()), k * 137.5);
                    let (de, dn) = (
                        dist * bearing.to_radians().sin(),
                        dist * bearing.to_radians().cos(),
                    );
                    det_at(&format!("d{i}"), "hotspot", 0.9, e + de, n + dn)
                })
                .collect();
            let (uav, token) = if r % 2 == 0 {
                ("U1", &app.ingest_u1)
            } else {
                ("U2", &app.ingest_u2)
            };
            let (status, body) = app
                .post_report(token, &report(&format!("dense-{r}"), "S1", uav, dets))
                .await;
            assert_eq!(status, 201, "report {r}: {body}");
        }
    }
    let a = outcome_of(&kept.store, &kept, "S1").await;
    let d = outcome_of(&dropped.store, &dropped, "S1").await;
    assert_eq!(a["defects"], d["defects"]);
    assert_eq!(a["journal"], d["journal"]);
    assert_eq!(a["site"], d["site"]);
    let rows = assignments(&dropped.store, "S1").await;
    assert_eq!(rows, assignments(&kept.store, "S1").await);
    assert_eq!(rows.len(), reports * per_report);
    let by_seq: std::collections::HashMap<i64, &pvfleet::store::StoredAssignment> =
        rows.iter().map(|r| (r.obs_seq, r)).collect();
    let absorbed = rows.iter().filter(|r| r.host_seq.is_some()).count();
    assert!(
        absorbed * 4 > rows.len(),
        "{absorbed} of {} absorbed",
        rows.len()
    );
    for row in &rows {
        if let Some(h) = row.host_seq {
            let host = by_seq[&h];
            assert!(
                h < row.obs_seq && host.host_seq.is_none(),
                "host {h} of {}",
                row.obs_seq
            );
            assert_eq!(
                row.defect_id, host.defect_id,
                "sighting {} and its host",
                row.obs_seq
            );
        }
    }
    // The replica that dropped its set read back, before each report, only the indexed
    // sightings stored before it (each report reaches all three spots).
    let reads = metric(
        &dropped.metrics().await,
        "pvfleet_consolidation_working_set_reads_total",
    ) as usize;
    let indexed_before: usize = (0..reports)
        .map(|r| {
            rows[..r * per_report]
                .iter()
                .filter(|x| x.host_seq.is_none())
                .count()
        })
        .sum();
    assert_eq!(reads, indexed_before, "sightings read back");
    // A recluster derives the same defects and hosts from the whole history.
    let r = dropped
        .post(
            "/api/v1/admin/sites/S1/recluster",
            &dropped.admin,
            json!({}).to_string(),
        )
        .await;
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["changed"], 0, "{body}");
    assert_eq!(body["new"], 0, "{body}");
    assert_eq!(assignments(&dropped.store, "S1").await, rows);
    kept.stop().await;
    dropped.stop().await;
}
