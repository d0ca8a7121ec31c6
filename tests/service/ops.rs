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
