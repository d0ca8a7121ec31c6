//! Health, readiness and metrics.

use crate::helpers::*;

#[tokio::test]
async fn health_readiness_and_metrics() {
    let app = spawn_app().await;
    let r = app.http.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = app.http.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let a = at(0.0, 0.0);
    app.post_report(
        &app.ingest_u1,
        &report(
            "r",
            "S1",
            "U1",
            vec![detection("d", "hotspot_single", 0.9, a.0, a.1)],
        ),
    )
    .await;
    let mut bad = report(
        "r2",
        "S1",
        "U1",
        vec![detection("d", "hotspot_single", 0.9, a.0, a.1)],
    );
    bad["detections"][0]["conf"] = serde_json::json!(7);
    app.post_report(&app.ingest_u1, &bad).await;
    let text = app.metrics().await;
    assert!(
        text.contains("pvfleet_reports_accepted_total{transport=\"http\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("pvfleet_detections_accepted_total{transport=\"http\"} 1"),
        "{text}"
    );
    assert!(
        text.contains(
            "pvfleet_reports_rejected_total{transport=\"http\",reason=\"out_of_range\"} 1"
        ),
        "{text}"
    );
    assert!(
        text.contains("pvfleet_ingest_seconds_count{transport=\"http\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("pvfleet_consolidation_seconds_count 1"),
        "{text}"
    );
    // Every routed request by its route template and status: the two reports (one
    // stored, one refused), the probes; the build's version.
    for line in [
        "pvfleet_http_request_duration_seconds_count{route=\"/api/v1/reports\",status=\"201\"} 1",
        "pvfleet_http_request_duration_seconds_count{route=\"/api/v1/reports\",status=\"422\"} 1",
        "pvfleet_http_request_duration_seconds_count{route=\"/healthz\",status=\"200\"} 1",
        "pvfleet_http_request_duration_seconds_count{route=\"/readyz\",status=\"200\"} 1",
    ] {
        assert!(text.contains(line), "{line} in\n{text}");
    }
    assert!(
        text.contains(&format!(
            "pvfleet_build_info{{version=\"{}\"}} 1",
            env!("CARGO_PKG_VERSION")
        )),
        "{text}"
    );
    // A defect's path is counted under its template, never its id.
    let (status, _) = app
        .get("/api/v1/sites/S1/defects/Dnothing", &app.admin)
        .await;
    assert_eq!(status, 404);
    let text = app.metrics().await;
    assert!(
        text.contains("route=\"/api/v1/sites/{site_id}/defects/{defect_id}\",status=\"404\""),
        "{text}"
    );
    assert!(!text.contains("Dnothing"), "{text}");
    app.stop().await;
}

#[tokio::test]
async fn readiness_fails_when_the_database_is_gone() {
    let app = spawn_app().await;
    // Drop the test database from under the service.
    let server = server_url();
    let name = app.database_url.rsplit('/').next().unwrap().to_string();
    let mut conn = <sqlx::PgConnection as sqlx::Connection>::connect(&server)
        .await
        .unwrap();
    app.pool().close().await;
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "DROP DATABASE {name} WITH (FORCE)"
    )))
    .execute(&mut conn)
    .await
    .unwrap();
    let r = app.http.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(r.status(), 503);
    app.stop().await;
}

#[tokio::test]
async fn the_spec_and_its_docs_page_are_served_offline() {
    let app = crate::helpers::spawn_app().await;
    let r = app
        .http
        .get(app.url("/api/v1/openapi.json"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let served: serde_json::Value = r.json().await.unwrap();
    let committed: serde_json::Value =
        serde_json::from_str(&pvfleet::api::openapi::spec_json()).unwrap();
    assert_eq!(served, committed);
    let r = app.http.get(app.url("/api/v1/docs/")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let page = r.text().await.unwrap();
    assert!(page.contains("swagger-ui"), "{page}");
    // Its assets come from the binary, not a CDN.
    assert!(
        !page.contains("https://"),
        "the docs page must not load anything from the internet"
    );
    let r = app
        .http
        .get(app.url("/api/v1/docs/swagger-ui-bundle.js"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.bytes().await.unwrap().len() > 100_000);
    app.stop().await;
}

#[tokio::test]
async fn the_shipped_dashboard_reads_only_metrics_the_service_exposes() {
    let app = spawn_app().await;
    // A family is exposed once it has a series: store a report, replay it, refuse one.
    let a = at(0.0, 0.0);
    let good = report(
        "r",
        "S1",
        "U1",
        vec![detection("d", "hotspot_single", 0.9, a.0, a.1)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &good).await.0, 201);
    assert_eq!(app.post_report(&app.ingest_u1, &good).await.0, 200);
    let mut bad = good.clone();
    bad["report_id"] = serde_json::json!("r-bad");
    bad["detections"][0]["conf"] = serde_json::json!(7);
    assert_eq!(app.post_report(&app.ingest_u1, &bad).await.0, 422);
    let exposed = app.metrics().await;
    let dashboard: serde_json::Value =
        serde_json::from_str(include_str!("../../deploy/grafana/pvfleet-dashboard.json"))
            .expect("the dashboard is JSON");
    let mut exprs = Vec::new();
    for panel in dashboard["panels"].as_array().expect("panels") {
        for target in panel["targets"].as_array().expect("targets") {
            exprs.push(target["expr"].as_str().expect("an expression").to_string());
        }
    }
    assert!(exprs.len() >= 10, "{exprs:?}");
    let mut names = std::collections::BTreeSet::new();
    for e in &exprs {
        let mut rest = e.as_str();
        while let Some(i) = rest.find("pvfleet_") {
            let name: String = rest[i..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            rest = &rest[i + name.len()..];
            names.insert(name);
        }
    }
    for name in &names {
        // A counter is exposed as NAME_total, a histogram as NAME_bucket/_sum/_count; the
        // TYPE line carries the family's own name.
        let family = ["_bucket", "_count", "_sum", "_total"]
            .iter()
            .find_map(|s| name.strip_suffix(s))
            .unwrap_or(name);
        assert!(
            exposed.contains(&format!("# TYPE {family} ")),
            "the dashboard reads {name}, which /metrics does not expose:\n{exposed}"
        );
    }
    assert!(names.len() >= 12, "{names:?}");
    app.stop().await;
}

/// The `pvfleet_open_defects` series of a scrape: (site, severity, evidence) → count.
fn open_defect_series(scrape: &str) -> std::collections::BTreeMap<(String, String, String), i64> {
    let mut out = std::collections::BTreeMap::new();
    for line in scrape
        .lines()
        .filter(|l| l.starts_with("pvfleet_open_defects{"))
    {
        let (labels, value) = line["pvfleet_open_defects{".len()..]
            .split_once("} ")
            .expect("a series line");
        let label = |name: &str| {
            let start = labels.find(&format!("{name}=\"")).expect(name) + name.len() + 2;
            labels[start..start + labels[start..].find('"').unwrap()].to_string()
        };
        out.insert(
            (label("site"), label("severity"), label("evidence")),
            value.trim().parse().expect("a count"),
        );
    }
    out
}

async fn open_defects_gauge_follows_the_list(backend: Backend) {
    let app = spawn_app_on(backend, None, "m", None).await;
    // Three defects far apart: two hot spots and a soiling patch.
    let d = |id: &str, class: &str, east: f64| {
        let p = at(east, 0.0);
        detection(id, class, 0.9, p.0, p.1)
    };
    let r = report(
        "r1",
        "S1",
        "U1",
        vec![
            d("a", "hotspot_single", 0.0),
            d("b", "hotspot_single", 40.0),
            d("c", "soiling", 80.0),
        ],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &r).await.0, 201);
    let list = app
        .get_json("/api/v1/sites/S1/defects?limit=1000", &app.admin)
        .await;
    let defects = list["defects"].as_array().unwrap().clone();
    assert_eq!(defects.len(), 3, "{list}");
    // What the list says, counted as the gauge counts it.
    let expect = |defects: &[serde_json::Value]| {
        let mut m = std::collections::BTreeMap::new();
        for d in defects {
            let key = (
                "S1".to_string(),
                d["severity"].as_str().unwrap().to_string(),
                d["evidence"]["state"].as_str().unwrap().to_string(),
            );
            *m.entry(key).or_insert(0) += 1;
        }
        m
    };
    assert_eq!(open_defect_series(&app.metrics().await), expect(&defects));
    // Resolving one takes it out; the series of a combination with none left goes away.
    let gone = &defects[0];
    let path = format!(
        "/api/v1/sites/S1/defects/{}",
        gone["defect_id"].as_str().unwrap()
    );
    let (s, v) = app
        .patch(&path, &app.admin, serde_json::json!({"status": "resolved"}))
        .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        open_defect_series(&app.metrics().await),
        expect(&defects[1..])
    );
}

#[tokio::test]
async fn the_open_defects_gauge_counts_each_site_s_open_defects_postgis() {
    open_defects_gauge_follows_the_list(Backend::Postgis).await;
}

#[tokio::test]
async fn the_open_defects_gauge_counts_each_site_s_open_defects_sqlite() {
    open_defects_gauge_follows_the_list(Backend::Sqlite).await;
}
