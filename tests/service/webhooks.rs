//! Webhooks through the real service against a local receiver, on both stores: signed
//! deliveries retried until acknowledged and then never sent again, deliveries queued
//! while the receiver is down kept across a restart of the service, a webhook disabled
//! after repeated failure, and bad subscriptions refused by pointer.

use crate::helpers::*;
use pvfleet::auth::Role;
use serde_json::{json, Value};
use std::sync::{Arc, Mutex};
use std::time::Duration;

on_both!(webhooks_deliver_signed_events_exactly_once, webhooks_behave);

/// One request the receiver got: its body as JSON, its timestamp and signature headers,
/// and its raw body.
type Got = (Value, String, String, String);

/// What the receiver got: each request's headers of interest and body.
#[derive(Clone, Default)]
struct Inbox {
    got: Arc<Mutex<Vec<Got>>>,
    /// Answer this status to the next requests while > 0 (counts down), else 200.
    fail_next: Arc<Mutex<u32>>,
    /// Answer 503 to everything while set.
    down: Arc<Mutex<bool>>,
}

/// A local receiver on a free port: its URL and inbox.
async fn receiver() -> (String, Inbox) {
    use axum::http::{HeaderMap, StatusCode};
    let inbox = Inbox::default();
    let i = inbox.clone();
    let app = axum::Router::new().route(
        "/hook",
        axum::routing::post(move |headers: HeaderMap, body: String| {
            let i = i.clone();
            async move {
                let h = |k: &str| {
                    headers
                        .get(k)
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or_default()
                        .to_string()
                };
                let v: Value = serde_json::from_str(&body).unwrap_or(Value::Null);
                i.got.lock().unwrap().push((
                    v,
                    h("x-pvfleet-timestamp"),
                    h("x-pvfleet-signature"),
                    body,
                ));
                if *i.down.lock().unwrap() {
                    return StatusCode::SERVICE_UNAVAILABLE;
                }
                let mut f = i.fail_next.lock().unwrap();
                if *f > 0 {
                    *f -= 1;
                    return StatusCode::INTERNAL_SERVER_ERROR;
                }
                StatusCode::OK
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (format!("http://{addr}/hook"), inbox)
}

async fn subscribe(app: &TestApp, body: Value) -> (u16, Value) {
    let r = app
        .post("/api/v1/admin/webhooks", &app.admin, body.to_string())
        .await;
    let s = r.status().as_u16();
    (s, r.json().await.unwrap_or(Value::Null))
}

/// Waits until `ok` holds of the inbox (20 s at most).
async fn until(inbox: &Inbox, what: &str, ok: impl Fn(&[Got]) -> bool) {
    for _ in 0..400 {
        if ok(&inbox.got.lock().unwrap()) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!(
        "timed out waiting for {what}: got {}",
        inbox.got.lock().unwrap().len()
    );
}

async fn webhook(app: &TestApp, id: &str) -> Value {
    let all = app.get_json("/api/v1/admin/webhooks", &app.admin).await;
    all["webhooks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|w| w["webhook_id"] == id)
        .cloned()
        .unwrap_or_else(|| panic!("no webhook {id}: {all}"))
}

fn det(id: &str, east: f64) -> Value {
    let (lat, lon) = at(east, 0.0);
    detection(id, "hotspot_single", 0.8, lat, lon)
}

const SECRET: &str = "a shared secret, 32 bytes long..";

async fn webhooks_behave(b: Backend) {
    let tune = |c: &mut pvfleet::config::Config| {
        c.webhooks.base = Duration::from_millis(40);
        c.webhooks.max_attempts = 4;
    };
    let app = spawn_app_tuned(b, tune).await;
    let (url, inbox) = receiver().await;

    // Bad subscriptions are refused by pointer.
    for (body, pointer) in [
        (json!({"url": "ftp://x/y", "secret": SECRET}), "/url"),
        (json!({"url": "https://u:p@h/x", "secret": SECRET}), "/url"),
        (json!({"url": url, "secret": "short"}), "/secret"),
        (
            json!({"url": url, "secret": SECRET, "events": ["raised", "exploded"]}),
            "/events/1",
        ),
        (
            json!({"url": url, "secret": SECRET, "sites": ["NOPE"]}),
            "/sites/0",
        ),
        // Hostile but valid JSON (found by schemathesis: NUL reached the database).
        (
            json!({"url": url, "secret": "a secret with a \u{0} in it"}),
            "/secret",
        ),
        (
            json!({"url": url, "secret": SECRET, "sites": ["S1\u{0}"]}),
            "/sites/0",
        ),
        (
            json!({"url": format!("{url}\u{0}x"), "secret": SECRET}),
            "/url",
        ),
    ] {
        let (s, p) = subscribe(&app, body).await;
        assert_eq!(s, 422, "{p}");
        assert_eq!(p["errors"][0]["pointer"], pointer, "{p}");
    }
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    let r = app
        .post(
            "/api/v1/admin/webhooks",
            &viewer,
            json!({"url": url, "secret": SECRET}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 403);

    // A subscriber of S1's raised events; the receiver fails twice, then takes it.
    let (s, w) = subscribe(
        &app,
        json!({"url": url, "secret": SECRET, "events": ["raised"], "sites": ["S1"]}),
    )
    .await;
    assert_eq!(s, 201, "{w}");
    let id = w["webhook_id"].as_str().unwrap().to_string();
    assert!(w.get("secret").is_none(), "the secret is never shown: {w}");
    *inbox.fail_next.lock().unwrap() = 2;
    let (s, r1) = app
        .post_report(
            &app.ingest_u1,
            &report("w1", "S1", "U1", vec![det("a", 0.0)]),
        )
        .await;
    assert_eq!(s, 201, "{r1}");
    let defect = r1["detections"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    until(&inbox, "the third attempt", |g| g.len() >= 3).await;
    // Then nothing more for it: a delivery acknowledged is never sent again.
    tokio::time::sleep(Duration::from_millis(600)).await;
    let got = inbox.got.lock().unwrap().clone();
    assert_eq!(got.len(), 3, "two failures, one success, no more");
    let ids: Vec<&Value> = got.iter().map(|g| &g.0["delivery_id"]).collect();
    assert!(
        ids.iter().all(|d| *d == ids[0]),
        "one delivery id on every attempt: {ids:?}"
    );
    let (body, ts, sig, raw) = &got[2];
    assert_eq!(body["event"]["event"], "raised");
    assert_eq!(body["event"]["defect_id"], defect.as_str());
    assert_eq!(body["site_id"], "S1");
    assert_eq!(
        sig,
        &pvfleet_core::webhook::signature(SECRET, ts.parse().unwrap(), raw.as_bytes()),
        "the signature checks out"
    );
    let w = webhook(&app, &id).await;
    assert_eq!(
        (w["delivered"].clone(), w["pending"].clone()),
        (json!(1), json!(0)),
        "{w}"
    );
    // S2's events and other kinds are not its.
    let ingest_u3 = token(&app.store, Role::Ingest, &["S2"], Some("U3")).await;
    let (s, _) = app
        .post_report(&ingest_u3, &report("w2", "S2", "U3", vec![det("b", 0.0)]))
        .await;
    assert_eq!(s, 201);

    // The receiver goes down; an event waits in the outbox across a restart.
    *inbox.down.lock().unwrap() = true;
    let before = inbox.got.lock().unwrap().len();
    let (s, _) = app
        .post_report(
            &app.ingest_u1,
            &report("w3", "S1", "U1", vec![det("c", 30.0)]),
        )
        .await;
    assert_eq!(s, 201);
    until(&inbox, "an attempt while down", |g| g.len() > before).await;
    let database_url = app.database_url.clone();
    app.stop().await;
    *inbox.down.lock().unwrap() = false;
    let app = restart_app_tuned(&database_url, tune).await;
    until(&inbox, "the queued event after the restart", |g| {
        g.iter()
            .any(|(v, ..)| v["event"]["defect_id"] != defect.as_str() && v["site_id"] == "S1")
            && g.last().is_some_and(|(v, ..)| v["site_id"] == "S1")
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let w = webhook(&app, &id).await;
    assert_eq!(
        (w["delivered"].clone(), w["pending"].clone()),
        (json!(2), json!(0)),
        "{w}"
    );
    assert!(
        inbox
            .got
            .lock()
            .unwrap()
            .iter()
            .all(|(v, ..)| v["site_id"] == "S1"),
        "S2's event went to no one"
    );

    // A receiver that always fails: disabled after 4 attempts, then left alone; the
    // disabling is a journal event, which a second webhook that takes it hears of.
    let (watch_url, watch) = receiver().await;
    let (s, w2) = subscribe(
        &app,
        json!({"url": watch_url, "secret": SECRET, "events": ["webhook_disabled"]}),
    )
    .await;
    assert_eq!(s, 201, "{w2}");
    *inbox.fail_next.lock().unwrap() = 1_000;
    let before = inbox.got.lock().unwrap().len();
    let (s, _) = app
        .post_report(
            &app.ingest_u1,
            &report("w4", "S1", "U1", vec![det("d", 60.0)]),
        )
        .await;
    assert_eq!(s, 201);
    until(&inbox, "four failed attempts", |g| g.len() >= before + 4).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(
        inbox.got.lock().unwrap().len(),
        before + 4,
        "no attempt after the fourth"
    );
    let w = webhook(&app, &id).await;
    assert!(w["disabled_at"].is_string(), "{w}");
    assert!(
        w["disabled_reason"]
            .as_str()
            .unwrap()
            .starts_with("4 failed attempts"),
        "{w}"
    );
    assert_eq!(w["pending"], 1);
    until(&watch, "the webhook_disabled event", |g| !g.is_empty()).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let told = watch.got.lock().unwrap().clone();
    assert_eq!(told.len(), 1, "one event, told once: {told:?}");
    let e = &told[0].0["event"];
    assert_eq!(e["event"], "webhook_disabled", "{e}");
    assert_eq!(
        (e["event_code"].as_i64(), e["defect_id"].as_str()),
        (Some(6), Some(""))
    );
    assert_eq!(e["payload"]["webhook_id"], id.as_str(), "{e}");
    assert_eq!(e["payload"]["attempts"], 4, "{e}");
    assert!(
        e["payload"]["url"].as_str().unwrap().ends_with("/hook"),
        "{e}"
    );
    let journal = app
        .get_json(
            "/api/v1/scada/sites/S1/alarms?after_seq=0&limit=1000",
            &app.admin,
        )
        .await;
    let disabled: Vec<&Value> = journal["events"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["event"] == "webhook_disabled")
        .collect();
    assert_eq!(disabled.len(), 1, "{journal}");
    assert_eq!(disabled[0]["seq"], e["seq"]);
    let metrics = app.metrics().await;
    assert!(
        metrics.contains("pvfleet_webhooks_disabled_total 1"),
        "{metrics}"
    );

    // Enabled again in place: the pending delivery is due at once and arrives, with the
    // id it failed with; paused again, it keeps its reason; bad changes are refused.
    let patch = |id: String, body: Value| {
        let app = &app;
        async move {
            let r = app
                .http
                .patch(app.url(&format!("/api/v1/admin/webhooks/{id}")))
                .bearer_auth(&app.admin)
                .json(&body)
                .send()
                .await
                .unwrap();
            let s = r.status().as_u16();
            (s, r.json::<Value>().await.unwrap_or(Value::Null))
        }
    };
    let failed_id = inbox.got.lock().unwrap().last().unwrap().0["delivery_id"].clone();
    *inbox.fail_next.lock().unwrap() = 0;
    let (s, w) = patch(id.clone(), json!({"enabled": true})).await;
    assert_eq!(s, 200, "{w}");
    assert!(
        w["disabled_at"].is_null() && w["disabled_reason"].is_null(),
        "{w}"
    );
    until(&inbox, "the pending delivery after enabling", |g| {
        g.len() > before + 4
    })
    .await;
    assert_eq!(
        inbox.got.lock().unwrap()[before + 4].0["delivery_id"],
        failed_id
    );
    for _ in 0..100 {
        if webhook(&app, &id).await["pending"] == 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(webhook(&app, &id).await["pending"], 0);
    let (s, w) = patch(id.clone(), json!({"enabled": false})).await;
    assert_eq!(s, 200, "{w}");
    assert!(
        w["disabled_reason"]
            .as_str()
            .unwrap()
            .starts_with("paused by token"),
        "{w}"
    );
    assert_eq!(patch(id.clone(), json!({"enabled": "yes"})).await.0, 400);
    assert_eq!(
        patch(id.clone(), json!({"enabled": true, "url": "x"}))
            .await
            .0,
        400
    );
    assert_eq!(
        patch("wh_nope".into(), json!({"enabled": true})).await.0,
        404
    );

    // Unsubscribed: gone, and an unknown id is 404.
    let r = app
        .http
        .delete(app.url(&format!("/api/v1/admin/webhooks/{id}")))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let r = app
        .http
        .delete(app.url(&format!("/api/v1/admin/webhooks/{id}")))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    app.stop().await;
}
