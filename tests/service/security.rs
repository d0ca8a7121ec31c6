//! The HTTP edge's protections through the real service: security headers on every answer,
//! no CORS unless origins are configured (then only for them), and the per-IP and
//! per-token rate limits answering 429 problem+json with `Retry-After` before any token is
//! checked.

use crate::helpers::{config, fresh_store, json_of, Backend};
use pvfleet::auth::Role;
use pvfleet::config::{Config, Layer};
use pvfleet::startup::Application;
use pvfleet::store::{AnyStore, Store};
use std::net::SocketAddr;
use std::time::Duration;

/// A service on a fresh SQLite store with `tweak` applied to the test configuration.
async fn serve(tweak: impl FnOnce(&mut Layer)) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    serve_on(&fresh_store(Backend::Sqlite).await, tweak).await
}

/// [`serve`] on an existing store.
async fn serve_on(
    url: &str,
    tweak: impl FnOnce(&mut Layer),
) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    pvfleet::install_tls_provider();
    let base = config(url, None);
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

/// Reads until the server closes the connection; what it sent.
async fn read_to_close(stream: &mut tokio::net::TcpStream) -> String {
    use tokio::io::AsyncReadExt;
    let mut out = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(30), stream.read_to_end(&mut out)).await;
    String::from_utf8_lossy(&out).into_owned()
}

#[tokio::test]
async fn slow_and_idle_clients_are_cut_off_and_connections_are_capped() {
    use tokio::io::AsyncWriteExt;
    let url = fresh_store(Backend::Sqlite).await;
    let store = AnyStore::connect(&url, 2, Duration::from_secs(5))
        .await
        .unwrap();
    store.migrate().await.unwrap();
    pvfleet::admin::create_site(&store, "S1", None, None, None)
        .await
        .unwrap();
    pvfleet::admin::register_uav(&store, "S1", "U1", None)
        .await
        .unwrap();
    let admin = crate::helpers::token(&store, Role::Admin, &[], None).await;
    let (addr, _stop) = serve_on(&url, |l| {
        l.header_read_timeout_s = Some(1);
        l.request_timeout_s = Some(2);
        l.max_connections = Some(2);
    })
    .await;

    // Slowloris: headers a line at a time, never finished. The server hangs up even though
    // the client keeps sending; the client stops trying after 30 lines (6 s).
    let mut slow = tokio::net::TcpStream::connect(addr).await.unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let mut lines_sent = 0;
    for i in 0..30 {
        tokio::time::sleep(Duration::from_millis(200)).await;
        if slow
            .write_all(format!("X-{i}: y\r\n").as_bytes())
            .await
            .is_err()
        {
            break;
        }
        lines_sent += 1;
        let mut probe = [0u8; 1];
        if let Ok(Ok(0)) =
            tokio::time::timeout(Duration::from_millis(1), slow.peek(&mut probe)).await
        {
            break;
        }
    }
    assert!(
        lines_sent < 30,
        "a client sending headers forever kept its connection"
    );

    // A slow body: the headers on time, then a byte every 200 ms of a 2,000-byte report.
    let mut trickle = tokio::net::TcpStream::connect(addr).await.unwrap();
    trickle
        .write_all(
            format!(
                "POST /api/v1/reports HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {admin}\r\n\
                 Content-Type: application/json\r\nContent-Length: 2000\r\n\r\n{{"
            )
            .as_bytes(),
        )
        .await
        .unwrap();
    let feeder = tokio::spawn(async move {
        for _ in 0..40 {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if trickle.write_all(b" ").await.is_err() {
                break;
            }
        }
        trickle
    });
    let mut trickle = feeder.await.unwrap();
    let answer = read_to_close(&mut trickle).await;
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("application/problem+json"), "{answer}");

    // Two connections are the cap here: two idle ones hold both slots, and a third client
    // is served only once the header deadline has closed one of them.
    let mut idle_a = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut idle_b = tokio::net::TcpStream::connect(addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<&str>();
    let tx_a = tx.clone();
    let closer = tokio::spawn(async move {
        let a = read_to_close(&mut idle_a).await;
        let _ = tx_a.send("an idle connection closed");
        let b = read_to_close(&mut idle_b).await;
        (a, b)
    });
    let third = tokio::spawn(async move {
        let r = reqwest::get(format!("http://{addr}/healthz"))
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let _ = tx.send("the third client answered");
    });
    assert_eq!(rx.recv().await, Some("an idle connection closed"));
    assert_eq!(rx.recv().await, Some("the third client answered"));
    third.await.unwrap();
    closer.await.unwrap();
    // Nothing of the slow report was stored.
    let site = json_of(store.site_detail("S1").await.unwrap().unwrap());
    assert_eq!(site["reports"], 0);
}

/// Behind a trusted reverse proxy the per-IP limit counts each client by the address the
/// proxy forwarded; a client's own forwarding header, sent straight, is not believed.
#[tokio::test]
async fn behind_a_trusted_proxy_each_client_has_its_own_limit() {
    let get = |addr: SocketAddr, xff: &'static str| async move {
        reqwest::Client::new()
            .get(format!("http://{addr}/api/v1/sites"))
            .header("x-forwarded-for", xff)
            .send()
            .await
            .unwrap()
            .status()
            .as_u16()
    };
    let (addr, _stop) = serve(|l| {
        l.rate_limit_per_ip = Some(3);
        l.trusted_proxies = Some("127.0.0.1/32".into());
    })
    .await;
    let first: Vec<u16> = [
        get(addr, "198.51.100.1").await,
        get(addr, "198.51.100.1").await,
        get(addr, "198.51.100.1").await,
        get(addr, "198.51.100.1").await,
    ]
    .into();
    assert_eq!(first, [401, 401, 401, 429]);
    assert_eq!(
        get(addr, "198.51.100.2").await,
        401,
        "another client behind the proxy"
    );
    // Without the proxy trusted, the header is the client's own claim: one bucket for all.
    let (addr, _stop2) = serve(|l| l.rate_limit_per_ip = Some(3)).await;
    for xff in ["198.51.100.1", "198.51.100.2", "198.51.100.3"] {
        assert_eq!(get(addr, xff).await, 401);
    }
    assert_eq!(get(addr, "198.51.100.4").await, 429);
}

#[tokio::test]
async fn the_first_start_makes_one_admin_token_and_later_starts_none() {
    let url = fresh_store(Backend::Sqlite).await;
    let layer = || Layer {
        database_url: Some(config(&url, None).database_url),
        listen: Some("127.0.0.1:0".parse().unwrap()),
        mqtt_embedded_listen: Some("off".into()),
        ..Default::default()
    };
    let first = Application::build(Config::resolve(layer()).unwrap())
        .await
        .unwrap();
    let token = first
        .first_start_token()
        .expect("an empty store gets an admin token")
        .token
        .clone();
    assert_eq!(first.first_start_token().unwrap().role, Role::Admin);
    let addr = first.addr();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(first.run_until(async move {
        let _ = rx.await;
    }));
    // The token administers the service.
    let r = reqwest::Client::new()
        .get(format!("http://{addr}/api/v1/admin/tokens"))
        .bearer_auth(&token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let listed: serde_json::Value = r.json().await.unwrap();
    assert_eq!(listed.as_array().map(Vec::len), Some(1), "{listed}");
    let _ = tx.send(());
    task.await.unwrap().unwrap();
    // The next start finds it and makes none.
    let again = Application::build(Config::resolve(layer()).unwrap())
        .await
        .unwrap();
    assert!(again.first_start_token().is_none());
    let store = AnyStore::connect(
        &again.state().config.database_url,
        1,
        Duration::from_secs(5),
    )
    .await
    .unwrap();
    assert_eq!(store.list_tokens().await.unwrap().len(), 1);
}
