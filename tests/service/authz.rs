//! Who may do what: no token, wrong role, wrong site, wrong UAV, revoked, unknown site.

use crate::helpers::*;
use pvfleet::auth::Role;
use serde_json::Value;

#[tokio::test]
async fn the_authz_matrix_of_report_ingest() {
    let app = spawn_app().await;
    let a = at(0.0, 0.0);
    let ok = report(
        "r-1",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    // No token.
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .body(ok.to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    // A malformed and an unknown token.
    assert_eq!(app.post_report("nonsense", &ok).await.0, 401);
    let forged = format!("pvf_{}_{}", "0".repeat(12), "0".repeat(64));
    assert_eq!(app.post_report(&forged, &ok).await.0, 401);
    // Wrong role.
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    assert_eq!(app.post_report(&viewer, &ok).await.0, 403);
    let scada = token(&app.store, Role::Scada, &["S1"], None).await;
    assert_eq!(app.post_report(&scada, &ok).await.0, 403);
    // Another UAV's token.
    assert_eq!(app.post_report(&app.ingest_u2, &ok).await.0, 403);
    // The right UAV on a site its token is not bound to.
    let other_site = report(
        "r-2",
        "S2",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &other_site).await.0, 403);
    // An admin may ingest for anyone, but the UAV must be registered on the site.
    let unregistered = report(
        "r-3",
        "S1",
        "U9",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    let (s, p) = app.post_report(&app.admin, &unregistered).await;
    assert_eq!(s, 422);
    assert_eq!(p["errors"][0]["pointer"], "/uav");
    let unknown_site = report(
        "r-4",
        "NOPE",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    let (s, p) = app.post_report(&app.admin, &unknown_site).await;
    assert_eq!(s, 422);
    assert_eq!(p["errors"][0]["pointer"], "/site_id");
    assert_eq!(app.count("observations").await, 0);
    // An expired token is refused.
    let expired = expired_ingest_token(&app.store).await;
    assert_eq!(app.post_report(&expired, &ok).await.0, 401);
    // Revoked tokens stop working at once.
    assert_eq!(app.post_report(&app.ingest_u1, &ok).await.0, 201);
    let id = app.ingest_u1.split('_').nth(1).unwrap().to_string();
    let r = app
        .http
        .delete(app.url(&format!("/api/v1/admin/tokens/{id}")))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let again = report(
        "r-5",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &again).await.0, 401);
    app.stop().await;
}

#[tokio::test]
async fn admin_endpoints_need_an_admin() {
    let app = spawn_app().await;
    let body = serde_json::json!({"site_id": "S9", "name": "Nine"});
    let r = app
        .post("/api/v1/admin/sites", &app.ingest_u1, body.to_string())
        .await;
    assert_eq!(r.status(), 403);
    let r = app
        .post("/api/v1/admin/sites", &app.admin, body.to_string())
        .await;
    assert_eq!(r.status(), 201);
    let r = app
        .post("/api/v1/admin/sites", &app.admin, body.to_string())
        .await;
    assert_eq!(r.status(), 409);
    let r = app
        .post(
            "/api/v1/admin/sites/S9/uavs",
            &app.admin,
            serde_json::json!({"uav_id": "U7"}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 201);
    let r = app
        .post(
            "/api/v1/admin/tokens",
            &app.admin,
            serde_json::json!({"role": "ingest", "sites": ["S9"], "uav": "U7"}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 201);
    let made: Value = r.json().await.unwrap();
    let t = made["token"].as_str().unwrap().to_string();
    let a = at(0.0, 0.0);
    let rep = report(
        "r-1",
        "S9",
        "U7",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    assert_eq!(app.post_report(&t, &rep).await.0, 201);
    // Listing never shows secrets.
    let r = app
        .http
        .get(app.url("/api/v1/admin/tokens"))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    let text = r.text().await.unwrap();
    assert!(!text.contains(t.split('_').nth(2).unwrap()));
    // Bad admin input is a 422 problem naming the field.
    let r = app
        .post(
            "/api/v1/admin/tokens",
            &app.admin,
            serde_json::json!({"role": "ingest", "sites": ["S9"]}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 422);
    let p: serde_json::Value = r.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/uav");
    // An expiry beyond ten years (once a panic: the time overflowed) is refused.
    let r = app
        .post(
            "/api/v1/admin/tokens",
            &app.admin,
            serde_json::json!({"role": "admin", "expires_in_days": 2147483646u32}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 422);
    let p: serde_json::Value = r.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/expires_in_days");
    app.stop().await;
}
