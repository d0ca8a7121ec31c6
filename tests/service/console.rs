//! The console's server side on both stores: the page and its assets (hashed, cached, a
//! strict CSP), `/api/v1/me`, the map's compact points and modules (the list's filters and
//! auth, gzip), and the site detail's console fields. The pages themselves run in a real
//! browser (tests/console, scripts/check/console).

use crate::helpers::*;
use pvfleet::auth::Role;
use serde_json::Value;
use std::io::Read;

/// Site S1 with `n` defects in a row ([`row_report`]), reported now (this month's flight).
async fn row_of_defects(app: &TestApp, n: usize) {
    let mut r = row_report(n);
    r["ts_utc"] = Value::String(chrono::Utc::now().to_rfc3339());
    r["flight_id"] = Value::String("F-now".into());
    let (status, res) = app.post_report(&app.ingest_u1, &r).await;
    assert_eq!(status, 201, "{res}");
}

async fn raw(app: &TestApp, path: &str, token: Option<&str>, gzip: bool) -> reqwest::Response {
    let mut r = app.http.get(app.url(path));
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    if gzip {
        r = r.header("accept-encoding", "gzip");
    }
    r.send().await.unwrap()
}

async fn console_page_and_assets(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let no_redirects = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let r = no_redirects.get(app.url("/")).send().await.unwrap();
    assert_eq!(r.status(), 308);
    assert_eq!(r.headers()["location"], "/console/");
    let r = raw(&app, "/console/", None, false).await;
    assert_eq!(r.status(), 200);
    let csp = r.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(
        csp.contains("script-src 'self'") && !csp.contains("unsafe"),
        "{csp}"
    );
    assert!(csp.contains("connect-src 'self'"), "{csp}");
    assert_eq!(r.headers()["cache-control"], "no-cache");
    let page = r.text().await.unwrap();
    // Every script and stylesheet of the page is served, cached for good under its hash.
    let urls: Vec<&str> = page
        .split(['"'])
        .filter(|s| s.starts_with("/console/assets/"))
        .collect();
    assert!(urls.len() >= 4, "{page}");
    for url in &urls {
        let r = raw(&app, url, None, true).await;
        assert_eq!(r.status(), 200, "{url}");
        assert_eq!(
            r.headers()["cache-control"],
            "public, max-age=31536000, immutable"
        );
        if url.ends_with(".js") {
            assert!(r.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with("text/javascript"));
            assert_eq!(r.headers()["content-encoding"], "gzip", "{url}");
        }
    }
    // An older page's hash gets this build's file, uncached; an unknown file a 404 problem.
    let old = urls[0].replacen("/console/assets/", "/console/assets/0000000000000000-", 1);
    let r = raw(&app, &old, None, false).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["cache-control"], "no-store");
    let r = raw(&app, "/console/assets/x/../../etc/passwd", None, false).await;
    assert_eq!(r.status(), 404);
    app.stop().await;
}
on_both!(
    the_console_page_names_its_assets_by_hash_under_a_strict_csp,
    console_page_and_assets
);

async fn me_says_who_the_token_is(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    let scada = token(&app.store, Role::Scada, &["S2"], None).await;
    for (t, role, sites) in [
        (&app.admin, "admin", vec![]),
        (&viewer, "viewer", vec!["S1"]),
        (&scada, "scada", vec!["S2"]),
        (&app.ingest_u1, "ingest", vec!["S1"]),
    ] {
        let me = app.get_json("/api/v1/me", t).await;
        assert_eq!(me["role"], role, "{me}");
        assert_eq!(me["site_ids"], serde_json::json!(sites), "{me}");
        assert_eq!(me["token_id"].as_str().unwrap().len(), 12, "{me}");
        assert!(t.contains(me["token_id"].as_str().unwrap()));
    }
    assert_eq!(
        app.get_json("/api/v1/me", &app.ingest_u1).await["uav_id"],
        "U1"
    );
    let (status, body) = app.get("/api/v1/me", "pvf_000000000000_nope").await;
    assert_eq!(status, 401, "{body}");
    app.stop().await;
}
on_both!(
    me_answers_each_role_with_its_sites,
    me_says_who_the_token_is
);

/// Every defect of the list, paged through.
async fn listed_ids(app: &TestApp, query: &str) -> Vec<String> {
    let mut ids = Vec::new();
    let mut next = format!("/api/v1/sites/S1/defects?limit=3&{query}");
    loop {
        let page = app.get_json(&next, &app.admin).await;
        for d in page["defects"].as_array().unwrap() {
            ids.push(d["defect_id"].as_str().unwrap().to_string());
        }
        match page["next"].as_str() {
            Some(n) => next = n.to_string(),
            None => break,
        }
    }
    ids.sort();
    ids
}

async fn points_follow_the_list(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    row_of_defects(&app, 9).await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    for query in ["", "severity=3", "class=hotspot_single", "bbox=0,0,1,1"] {
        let r = raw(
            &app,
            &format!("/api/v1/sites/S1/map/points?{query}"),
            Some(&viewer),
            true,
        )
        .await;
        assert_eq!(r.status(), 200, "{query}");
        // Streamed through gzip to its end (an unfused stream panicked there).
        assert_eq!(r.headers()["content-encoding"], "gzip");
        let mut text = String::new();
        flate2::read::GzDecoder::new(&r.bytes().await.unwrap()[..])
            .read_to_string(&mut text)
            .unwrap();
        let points: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(points["columns"][0], "defect_id");
        let classes = points["classes"].as_array().unwrap();
        let rows = points["rows"].as_array().unwrap();
        let mut ids: Vec<String> = rows
            .iter()
            .map(|r| r[0].as_str().unwrap().to_string())
            .collect();
        ids.sort();
        assert_eq!(ids, listed_ids(&app, query).await, "{query}");
        for row in rows {
            let class = classes[row[4].as_u64().unwrap() as usize].as_str().unwrap();
            let coa = row[3].as_u64().unwrap();
            assert_eq!(
                coa,
                if class == "junction_box_heat" { 3 } else { 2 },
                "{row}"
            );
            assert_eq!(
                points["statuses"][row[6].as_u64().unwrap() as usize],
                "open"
            );
            assert_eq!(
                points["evidence_states"][row[5].as_u64().unwrap() as usize],
                "unconfirmed"
            );
        }
    }
    assert_eq!(
        listed_ids(&app, "severity=3").await.len(),
        4,
        "the filter narrows"
    );
    // The same auth as the list: a SCADA token and another site's viewer are refused; a
    // bad filter is named.
    let scada = token(&app.store, Role::Scada, &["S1"], None).await;
    let other = token(&app.store, Role::Viewer, &["S2"], None).await;
    for (t, want) in [(&scada, 403), (&other, 403)] {
        let (status, body) = app.get("/api/v1/sites/S1/map/points", t).await;
        assert_eq!(status, want, "{body}");
    }
    let (status, body) = app
        .get("/api/v1/sites/S1/map/points?severity=7", &viewer)
        .await;
    assert_eq!(status, 422, "{body}");
    assert!(body.contains("/severity"), "{body}");
    let (status, _) = app.get("/api/v1/sites/NOPE/map/points", &app.admin).await;
    assert_eq!(status, 404);
    app.stop().await;
}
on_both!(
    map_points_are_the_lists_defects_compactly,
    points_follow_the_list
);

async fn modules_and_extent(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    let empty = app
        .get_json("/api/v1/sites/S1/map/modules", &app.admin)
        .await;
    assert_eq!(empty["extent"], Value::Null);
    assert_eq!(empty["modules"], serde_json::json!([]));
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout",
            &app.admin,
            crate::consolidation::table_layout(),
        )
        .await;
    assert_eq!(r.status(), 200);
    row_of_defects(&app, 3).await;
    let m = app
        .get_json("/api/v1/sites/S1/map/modules", &app.admin)
        .await;
    let modules = m["modules"].as_array().unwrap();
    assert_eq!(modules.len(), 12);
    let [w, s, e, n] = [0, 1, 2, 3].map(|i| m["extent"][i].as_f64().unwrap());
    for ring in modules {
        let ring = ring.as_array().unwrap();
        assert_eq!(ring.len(), 8, "four corners as lat, lon");
        for pair in ring.chunks(2) {
            let (lat, lon) = (pair[0].as_f64().unwrap(), pair[1].as_f64().unwrap());
            assert!((s..=n).contains(&lat) && (w..=e).contains(&lon));
        }
    }
    let (status, _) = app
        .get("/api/v1/sites/S1/map/modules?class=x", &app.admin)
        .await;
    assert_eq!(status, 422, "modules take no filters");
    app.stop().await;
}
on_both!(
    map_modules_are_the_layout_and_the_extent,
    modules_and_extent
);

async fn site_detail_for_the_console(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    row_of_defects(&app, 4).await;
    let d = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(d["flights_last_30_days"], 1, "{d}");
    assert_eq!(d["open_by_evidence"], serde_json::json!({"unconfirmed": 4}));
    // Closed defects leave the evidence counts.
    let id = listed_ids(&app, "").await[0].clone();
    let (status, body) = app
        .patch(
            &format!("/api/v1/sites/S1/defects/{id}"),
            &app.admin,
            serde_json::json!({"status": "false_positive"}),
        )
        .await;
    assert_eq!(status, 200, "{body}");
    let d = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(d["open_by_evidence"], serde_json::json!({"unconfirmed": 3}));
    app.stop().await;
}
on_both!(
    the_site_detail_counts_evidence_and_recent_flights,
    site_detail_for_the_console
);

async fn basemap_is_configured(b: Backend) {
    let app = spawn_app_tuned(b, |c| {
        c.console_basemap_url = Some("https://tiles.example.com/{site_id}/{z}/{x}/{y}.png".into());
        c.console_basemap_attribution = Some("© Example 2026".into());
    })
    .await;
    let d = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert_eq!(
        d["basemap"],
        serde_json::json!({"url": "https://tiles.example.com/S1/{z}/{x}/{y}.png", "attribution": "© Example 2026"})
    );
    app.stop().await;
    // None by default: the answer has no basemap at all.
    let app = spawn_app_on(b, None, "", None).await;
    let d = app.get_json("/api/v1/sites/S1", &app.admin).await;
    assert!(d.get("basemap").is_none(), "{d}");
    app.stop().await;
}
on_both!(
    a_configured_basemap_reaches_the_site_detail,
    basemap_is_configured
);
