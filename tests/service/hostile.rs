//! What a hostile probe of the built service found, each reproduced through the real
//! service: a token locked out by someone who knows only its id, XML-invalid characters
//! that broke every KML of a site, media links that run script or leak NTLM hashes, an
//! admin token silently wider than asked, look-alike and dot site ids, unbounded free text,
//! a year-9999 clock, the bearer scheme's case, error answers that were not problem+json,
//! and a world-readable SQLite file.

use crate::helpers::*;
use serde_json::{json, Value};

/// The pointers of a 422 problem.
async fn pointers(r: reqwest::Response) -> Vec<String> {
    assert_eq!(r.status(), 422);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.unwrap();
    p["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["pointer"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test]
async fn knowing_a_tokens_id_locks_nobody_out() {
    let app = spawn_app_tuned(Backend::Postgis, |c| {
        c.rate_limits.per_token = 5;
        c.rate_limits.per_ip = 0;
    })
    .await;
    // Ids are visible to every viewer (status histories); the secret is not.
    let (id, _) = pvfleet::auth::split(&app.admin).unwrap();
    let forged = format!("pvf_{id}_{}", "0".repeat(64));
    let mut codes = Vec::new();
    for _ in 0..8 {
        codes.push(app.get("/api/v1/sites", &forged).await.0);
    }
    assert_eq!(codes[..5], [401; 5], "{codes:?}");
    assert_eq!(codes[7], 429, "the forger is limited: {codes:?}");
    // The holder is not.
    assert_eq!(app.get("/api/v1/sites", &app.admin).await.0, 200);
    app.stop().await;
}

#[tokio::test]
async fn the_bearer_scheme_is_case_insensitive_and_every_error_is_problem_json() {
    let app = spawn_app().await;
    for scheme in ["bearer", "BEARER", "Bearer"] {
        let r = app
            .http
            .get(app.url("/api/v1/sites"))
            .header("authorization", format!("{scheme} {}", app.admin))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{scheme}");
    }
    let problem = |r: reqwest::Response, status: u16| async move {
        assert_eq!(r.status(), status);
        assert_eq!(r.headers()["content-type"], "application/problem+json");
        let allow = r.headers().get("allow").cloned();
        let p: Value = r.json().await.unwrap();
        assert_eq!(p["status"], status);
        assert!(!p["detail"].as_str().unwrap().is_empty(), "{p}");
        (p, allow)
    };
    // An unknown route, a method the route does not take, a query that does not parse.
    let (p, _) = problem(
        app.http
            .get(app.url("/api/v1/nothing-here"))
            .send()
            .await
            .unwrap(),
        404,
    )
    .await;
    assert_eq!(p["detail"], "no such endpoint: GET /api/v1/nothing-here");
    let (p, allow) = problem(
        app.http
            .delete(app.url("/api/v1/reports"))
            .send()
            .await
            .unwrap(),
        405,
    )
    .await;
    assert_eq!(p["detail"], "DELETE is not allowed on /api/v1/reports");
    assert!(allow.is_some(), "405 keeps its Allow header");
    let (_, _) = problem(
        app.http
            .get(app.url("/api/v1/reports/r1?site=S1&site=S2&uav=U1"))
            .bearer_auth(&app.ingest_u1)
            .send()
            .await
            .unwrap(),
        400,
    )
    .await;
    app.stop().await;
}

#[tokio::test]
async fn characters_xml_refuses_and_links_that_run_or_leak_are_refused_at_ingest() {
    let app = spawn_app().await;
    let cases: Vec<(Value, &str)> = vec![
        (json!({"class": "hotspot\u{FFFE}"}), "/detections/0/class"),
        (json!({"id": "d\u{FFFF}"}), "/detections/0/id"),
        (
            json!({"media": {"rgb": " javascript:alert(1)"}}),
            "/detections/0/media/rgb",
        ),
        (
            json!({"media": {"rgb": "\\\\evil\\share\\x.jpg"}}),
            "/detections/0/media/rgb",
        ),
        (
            json!({"media": {"thermal": "javascript:alert(1)"}}),
            "/detections/0/media/thermal",
        ),
        (
            json!({"media": {"<script>": "https://example.com/a.jpg"}}),
            "/detections/0/media/<script>",
        ),
    ];
    for (k, (change, pointer)) in cases.into_iter().enumerate() {
        let mut r = u1_report(&format!("h-{k}"), 0.0);
        for (key, v) in change.as_object().unwrap() {
            r["detections"][0][key] = v.clone();
        }
        let got = pointers(
            app.http
                .post(app.url("/api/v1/reports"))
                .bearer_auth(&app.ingest_u1)
                .json(&r)
                .send()
                .await
                .unwrap(),
        )
        .await;
        assert_eq!(got, [pointer], "case {k}");
    }
    let mut r = u1_report("h-year", 0.0);
    r["ts_utc"] = json!("9999-12-31T23:59:59Z");
    let got = pointers(
        app.http
            .post(app.url("/api/v1/reports"))
            .bearer_auth(&app.ingest_u1)
            .json(&r)
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(got, ["/ts_utc"]);
    // A clock that was never set (1970) is still kept: its reports are real.
    let mut r = u1_report("h-1970", 0.0);
    r["ts_utc"] = json!("1970-01-01T00:00:00Z");
    assert_eq!(app.post_report(&app.ingest_u1, &r).await.0, 201);
    // Extra media links of good form are kept; nothing refused was stored.
    let mut r = u1_report("h-ok", 8.0);
    r["detections"][0]["media"] =
        json!({"rgb": "https://example.com/a.jpg", "ir_raw": "s3://b/a.tif"});
    assert_eq!(app.post_report(&app.ingest_u1, &r).await.0, 201);
    assert_eq!(app.count("reports").await, 2);
    // The site's KML stays readable XML.
    let (status, kml) = app.get("/api/v1/sites/S1/defects.kml", &app.admin).await;
    assert_eq!(status, 200);
    assert!(!kml.contains('\u{FFFE}') && !kml.contains('\u{FFFF}'));
    app.stop().await;
}

#[tokio::test]
async fn admin_input_is_as_strict_as_reports() {
    let app = spawn_app().await;
    let post = |path: &str, body: Value| {
        app.http
            .post(app.url(path))
            .bearer_auth(&app.admin)
            .json(&body)
            .send()
    };
    // An admin token bound to a site would be global all the same: refused.
    let got = pointers(
        post(
            "/api/v1/admin/tokens",
            json!({"role": "admin", "sites": ["S1"]}),
        )
        .await
        .unwrap(),
    )
    .await;
    assert_eq!(got, ["/sites"]);
    // Site ids that read like another, or like a path.
    for id in [
        "..",
        " S1",
        "S1 ",
        "РV-PLANT-08",
        "a/b",
        ".hidden",
        "-x",
        "",
    ] {
        let got = pointers(
            post("/api/v1/admin/sites", json!({"site_id": id}))
                .await
                .unwrap(),
        )
        .await;
        assert_eq!(got, ["/site_id"], "{id:?}");
    }
    // Free text is bounded and has no control characters.
    let long = "x".repeat(257);
    let got = pointers(
        post(
            "/api/v1/admin/sites",
            json!({"site_id": "PV-9", "name": long}),
        )
        .await
        .unwrap(),
    )
    .await;
    assert_eq!(got, ["/name"]);
    let got = pointers(
        post(
            "/api/v1/admin/sites/S1/uavs",
            json!({"uav_id": "U9", "model": "M300\u{7}"}),
        )
        .await
        .unwrap(),
    )
    .await;
    assert_eq!(got, ["/model"]);
    let got = pointers(
        post(
            "/api/v1/admin/tokens",
            json!({"role": "viewer", "sites": ["S1"], "label": "a\u{FFFE}"}),
        )
        .await
        .unwrap(),
    )
    .await;
    assert_eq!(got, ["/label"]);
    // Good ones still pass.
    let r = post(
        "/api/v1/admin/sites",
        json!({"site_id": "PV-PLANT_09.b", "name": "Planta Ñandú"}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    app.stop().await;
}

#[cfg(unix)]
#[tokio::test]
async fn the_sqlite_file_is_readable_by_its_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let url = fresh_store(Backend::Sqlite).await;
    let file = std::path::PathBuf::from(url.strip_prefix("sqlite://").unwrap());
    let store = pvfleet::store::AnyStore::connect(&url, 2, std::time::Duration::from_secs(5))
        .await
        .unwrap();
    pvfleet::store::Store::migrate(&store).await.unwrap();
    let mode = std::fs::metadata(&file).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "{mode:o}");
    drop(store);
    // A file made world-readable before is narrowed on the next open.
    std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o644)).unwrap();
    let again = pvfleet::store::AnyStore::connect(&url, 2, std::time::Duration::from_secs(5))
        .await
        .unwrap();
    let mode = std::fs::metadata(&file).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "{mode:o}");
    drop(again);
}
