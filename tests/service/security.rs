//! The HTTP edge's protections through the real service: security headers on every answer,
//! no CORS unless origins are configured (then only for them), and the per-IP and
//! per-token rate limits answering 429 problem+json with `Retry-After` before any token is
//! checked.

use crate::helpers::{config, fresh_store, Backend};
use pvfleet::config::{Config, Layer};
use pvfleet::startup::Application;
use std::net::SocketAddr;

/// A service on a fresh SQLite store with `tweak` applied to the test configuration.
async fn serve(tweak: impl FnOnce(&mut Layer)) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    pvfleet::install_tls_provider();
    let url = fresh_store(Backend::Sqlite).await;
    let base = config(&url, None);
    let mut layer = Layer {
        database_url: Some(base.database_url.clone()),
        listen: Some("127.0.0.1:0".parse().unwrap()),
        mqtt_embedded_listen: Some("off".into()),
        ..Default::default()
    };
    tweak(&mut layer);
    let app = Application::build(Config::resolve(layer).unwrap())
        .await
        .expect("the service starts");
    let addr = app.addr();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        app.run_until(async move {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    (addr, tx)
}

#[tokio::test]
async fn every_answer_carries_the_security_headers_and_no_cors_by_default() {
    let (addr, _stop) = serve(|_| {}).await;
    let http = reqwest::Client::new();
    for path in ["/healthz", "/api/v1/sites", "/api/v1/docs/", "/nowhere"] {
        let r = http
            .get(format!("http://{addr}{path}"))
            .header("Origin", "https://evil.example")
            .send()
            .await
            .unwrap();
        let h = r.headers();
        assert_eq!(h["x-content-type-options"], "nosniff", "{path}");
        assert_eq!(h["x-frame-options"], "DENY", "{path}");
        assert_eq!(h["referrer-policy"], "no-referrer", "{path}");
        let csp = h["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("frame-ancestors 'none'"), "{path}: {csp}");
        if !path.starts_with("/api/v1/docs") {
            assert!(csp.starts_with("default-src 'none'"), "{path}: {csp}");
        }
        assert!(h.get("access-control-allow-origin").is_none(), "{path}");
        // No public https URL configured: no HSTS (it would pin a plain-HTTP deployment).
        assert!(h.get("strict-transport-security").is_none());
    }
    // A preflight from any origin gets no allowance either.
    let r = http
        .request(
            reqwest::Method::OPTIONS,
            format!("http://{addr}/api/v1/sites"),
        )
        .header("Origin", "https://evil.example")
        .header("Access-Control-Request-Method", "GET")
        .send()
        .await
        .unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
}

#[tokio::test]
async fn cors_allows_exactly_the_configured_origins() {
    let (addr, _stop) = serve(|l| {
        l.cors_allowed_origins = Some("https://dash.example.com, http://localhost:3000".into());
        l.public_url = Some("https://pvfleet.example.com".into());
    })
    .await;
    let http = reqwest::Client::new();
    let preflight = |origin: &'static str| {
        http.request(
            reqwest::Method::OPTIONS,
            format!("http://{addr}/api/v1/sites"),
        )
        .header("Origin", origin)
        .header("Access-Control-Request-Method", "GET")
        .header("Access-Control-Request-Headers", "authorization")
        .send()
    };
    let ok = preflight("https://dash.example.com").await.unwrap();
    assert_eq!(
        ok.headers()["access-control-allow-origin"],
        "https://dash.example.com"
    );
    let allowed = ok.headers()["access-control-allow-headers"]
        .to_str()
        .unwrap()
        .to_ascii_lowercase();
    assert!(allowed.contains("authorization"), "{allowed}");
    let other = preflight("https://evil.example").await.unwrap();
    assert!(other.headers().get("access-control-allow-origin").is_none());
    // With a public https URL the answers pin HTTPS.
    let r = http
        .get(format!("http://{addr}/healthz"))
        .send()
        .await
        .unwrap();
    assert!(r.headers()["strict-transport-security"]
        .to_str()
        .unwrap()
        .starts_with("max-age="));
    // A wildcard or a path is not an origin: the configuration is refused.
    for bad in ["*", "https://dash.example.com/app", "dash.example.com"] {
        let err = Config::resolve(Layer {
            cors_allowed_origins: Some(bad.into()),
            ..Default::default()
        })
        .unwrap_err()
        .to_string();
        assert!(err.starts_with("cors_allowed_origins:"), "{bad}: {err}");
    }
}

#[tokio::test]
async fn the_rate_limits_answer_429_with_retry_after_per_ip_and_per_token() {
    let (addr, _stop) = serve(|l| {
        l.rate_limit_per_ip = Some(30);
        l.rate_limit_per_token = Some(10);
    })
    .await;
    let http = reqwest::Client::new();
    let get = |token: Option<&str>| {
        let mut r = http.get(format!("http://{addr}/api/v1/sites"));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        r.send()
    };
    // One token: 10 answered (401: not a stored token; the limit comes first), then 429.
    let token = format!("pvf_{}_{}", "0123456789ab", "f".repeat(64));
    let mut codes = Vec::new();
    for _ in 0..12 {
        codes.push(get(Some(&token)).await.unwrap().status().as_u16());
    }
    // (A slow machine may see one more refilled in the meantime: 1 a 6 s.)
    assert_eq!(codes[..10], [401; 10], "{codes:?}");
    assert_eq!(codes[11], 429, "{codes:?}");
    let r = get(Some(&token)).await.unwrap();
    assert_eq!(r.status(), 429);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let wait: u64 = r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=6).contains(&wait), "{wait}");
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["status"], 429);
    // Another token from the same address still gets through, until the address's own
    // limit (30 a minute; 13 taken above) is spent.
    let other = format!("pvf_{}_{}", "ba9876543210", "e".repeat(64));
    let mut from_ip = Vec::new();
    for _ in 0..20 {
        from_ip.push(get(None).await.unwrap().status().as_u16());
    }
    let passed = from_ip.iter().filter(|c| **c == 401).count();
    assert!((17..=18).contains(&passed), "{from_ip:?}");
    assert_eq!(from_ip[19], 429, "{from_ip:?}");
    assert_eq!(get(Some(&other)).await.unwrap().status(), 429);
    // Health checks and the metrics scrape are not limited, and count the refusals.
    let r = reqwest::get(format!("http://{addr}/metrics"))
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let text = r.text().await.unwrap();
    let count = |scope: &str| -> u64 {
        let key = format!("pvfleet_http_rate_limited_total{{scope=\"{scope}\"}} ");
        text.lines()
            .find_map(|l| l.strip_prefix(&key))
            .map_or(0, |v| v.trim().parse().unwrap())
    };
    assert!(count("token") >= 2 && count("ip") >= 2, "{text}");
    assert_eq!(
        reqwest::get(format!("http://{addr}/healthz"))
            .await
            .unwrap()
            .status(),
        200
    );
}
