//! What every HTTP answer passes through on its way out and every request on its way in,
//! before any handler: security headers, per-client rate limits (per IP and per token), and
//! CORS when (and only when) origins are configured.
//!
//! The rate limiter is a token bucket per key (the client's IP; the bearer token's id) in
//! process memory: a replica limits what reaches it. The health probes and `/metrics` are
//! not limited. A refused request is answered
//! `429 Too Many Requests` as problem+json with `Retry-After`, before authentication, so a
//! flood of bad tokens costs no hashing.

use crate::api::error::ApiError;
pub use crate::config::{Cidr, RateLimits};
use crate::state::AppState;
use axum::extract::ConnectInfo;
use axum::http::{header, HeaderValue, Method};
use axum::response::{IntoResponse, Response};
use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The client a request comes from: the peer, or, when the peer is a trusted proxy, the
/// nearest address in `Forwarded` (RFC 7239) or else `X-Forwarded-For` that is not itself a
/// trusted proxy (headers a client sends itself are only believed as far as a proxy we
/// trust appended to them).
pub fn client_ip(peer: IpAddr, headers: &axum::http::HeaderMap, trusted: &[Cidr]) -> IpAddr {
    let is_trusted = |ip: IpAddr| trusted.iter().any(|c| c.contains(ip));
    if !is_trusted(peer) {
        return peer;
    }
    let values = |name: header::HeaderName| -> Vec<String> {
        headers
            .get_all(name)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .map(|x| x.trim().to_string())
            .collect()
    };
    let forwarded: Vec<String> = values(header::FORWARDED)
        .iter()
        .filter_map(|elem| {
            elem.split(';').find_map(|pair| {
                let (k, v) = pair.trim().split_once('=')?;
                k.trim()
                    .eq_ignore_ascii_case("for")
                    .then(|| v.trim().trim_matches('"').to_string())
            })
        })
        .collect();
    let chain = if forwarded.is_empty() {
        values(header::HeaderName::from_static("x-forwarded-for"))
    } else {
        forwarded
    };
    let parse = |s: &str| -> Option<IpAddr> {
        // `[2001:db8::1]:4711`, `192.0.2.1:4711`, or a bare address.
        let s = s
            .strip_prefix('[')
            .map_or(s, |r| r.split(']').next().unwrap_or(r));
        s.parse()
            .ok()
            .or_else(|| s.rsplit_once(':').and_then(|(a, _)| a.parse().ok()))
    };
    let mut client = peer;
    for hop in chain.iter().rev() {
        match parse(hop) {
            Some(ip) if is_trusted(ip) => client = ip,
            Some(ip) => return ip,
            // `unknown` or an obfuscated id: nothing nearer can be believed.
            None => return client,
        }
    }
    client
}

/// Whom a bucket belongs to.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum Client {
    Ip(IpAddr),
    Token(String),
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// The buckets of every client seen recently.
#[derive(Debug, Clone)]
pub struct RateLimiter {
    limits: RateLimits,
    buckets: Arc<Mutex<Buckets>>,
    trusted_proxies: Arc<[Cidr]>,
}

/// The buckets, and when idle ones were last forgotten.
#[derive(Debug, Default)]
struct Buckets {
    by_client: HashMap<Client, Bucket>,
    pruned: Option<Instant>,
}

/// Above this many clients, full (idle) buckets are forgotten, at most once a second (a
/// scan per request past 10,000 clients would make a flood of distinct clients quadratic).
const PRUNE_ABOVE: usize = 10_000;

impl RateLimiter {
    /// A limiter with no client seen yet.
    pub fn new(limits: RateLimits) -> Self {
        Self::behind(limits, &[])
    }

    /// A limiter that believes the forwarding headers of these proxies ([`client_ip`]).
    pub fn behind(limits: RateLimits, trusted_proxies: &[Cidr]) -> Self {
        RateLimiter {
            limits,
            buckets: Arc::new(Mutex::new(Buckets::default())),
            trusted_proxies: trusted_proxies.into(),
        }
    }

    /// Takes one request from `client`'s bucket of `per_minute` (burst `per_minute`, refilled
    /// evenly over the minute); the wait before the next would be allowed when refused.
    fn take(&self, client: Client, per_minute: u32, now: Instant) -> Result<(), Duration> {
        if per_minute == 0 {
            return Ok(());
        }
        let cap = per_minute as f64;
        let rate = cap / 60.0;
        let mut guard = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let all = &mut *guard;
        let due = all
            .pruned
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1));
        if all.by_client.len() > PRUNE_ABOVE && due {
            all.by_client
                .retain(|_, b| b.tokens + now.duration_since(b.at).as_secs_f64() * rate < cap);
            all.pruned = Some(now);
        }
        let b = all.by_client.entry(client).or_insert(Bucket {
            tokens: cap,
            at: now,
        });
        b.tokens = (b.tokens + now.duration_since(b.at).as_secs_f64() * rate).min(cap);
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - b.tokens) / rate))
        }
    }

    /// Checks a request of `ip` with `authorization` against both limits: which limit
    /// refused it (`ip` or `token`) and the wait, when one did.
    fn check(
        &self,
        ip: Option<IpAddr>,
        authorization: Option<&str>,
    ) -> Result<(), (&'static str, Duration)> {
        let now = Instant::now();
        if let Some(ip) = ip {
            self.take(Client::Ip(ip), self.limits.per_ip, now)
                .map_err(|w| ("ip", w))?;
        }
        if let Some(id) = authorization.and_then(token_key) {
            self.take(Client::Token(id), self.limits.per_token, now)
                .map_err(|w| ("token", w))?;
        }
        Ok(())
    }
}

/// The bucket key of a bearer token: a digest of the whole token, secret included. Token
/// ids are no secret (every viewer sees them in status histories), so a bucket keyed by the
/// id alone let anyone who knew one lock its holder out with wrong secrets; now requests
/// without the secret fill buckets of their own, and count against their client's IP.
fn token_key(authorization: &str) -> Option<String> {
    use sha2::Digest;
    let token = crate::auth::bearer(authorization)?;
    let d = sha2::Sha256::digest(token.as_bytes());
    Some(d.iter().take(8).map(|b| format!("{b:02x}")).collect())
}

/// The rate-limiting middleware.
pub async fn rate_limit(
    axum::extract::State((limiter, state)): axum::extract::State<(RateLimiter, AppState)>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    // The orchestrator's probes and the metrics scrape are cheap and must not be starved.
    if matches!(req.uri().path(), "/healthz" | "/readyz" | "/metrics") {
        return next.run(req).await;
    }
    let ip = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| client_ip(c.0.ip(), req.headers(), &limiter.trusted_proxies));
    let auth = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    match limiter.check(ip, auth) {
        Ok(()) => next.run(req).await,
        Err((scope, wait)) => {
            state
                .metrics
                .rate_limited
                .get_or_create(&vec![("scope".into(), scope.into())])
                .inc();
            let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
            let mut r = ApiError::TooManyRequests(secs).into_response();
            r.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(secs));
            r
        }
    }
}

/// The Content-Security-Policy of API answers: nothing may load, nothing may frame them.
const CSP_API: &str =
    "default-src 'none'; style-src 'unsafe-inline'; img-src data:; frame-ancestors 'none'";
/// The interactive API page (vendored Swagger UI: its scripts and styles are inline or ours).
const CSP_DOCS: &str = "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; frame-ancestors 'none'";

/// Adds the security headers to every answer (a handler's own values stay).
pub async fn security_headers(
    axum::extract::State(hsts): axum::extract::State<bool>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let docs = req.uri().path().starts_with("/api/v1/docs");
    // A token in the URL must not be kept by a cache (or a browser's) with the answer.
    let query_token = req
        .uri()
        .query()
        .is_some_and(|q| q.split('&').any(|p| p.starts_with("access_token=")));
    let mut r = next.run(req).await;
    if query_token {
        r.headers_mut()
            .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    let h = r.headers_mut();
    let mut set = |name: header::HeaderName, value: &'static str| {
        h.entry(name)
            .or_insert_with(|| HeaderValue::from_static(value));
    };
    set(header::X_CONTENT_TYPE_OPTIONS, "nosniff");
    set(header::X_FRAME_OPTIONS, "DENY");
    set(header::REFERRER_POLICY, "no-referrer");
    set(
        header::CONTENT_SECURITY_POLICY,
        if docs { CSP_DOCS } else { CSP_API },
    );
    if hsts {
        set(
            header::STRICT_TRANSPORT_SECURITY,
            "max-age=31536000; includeSubDomains",
        );
    }
    r
}

/// Makes every error answer problem+json: axum's own (an unknown route, a method the route
/// does not take, an extractor's rejection of a path or query) come as plain text or with no
/// body at all, which a client reading `application/problem+json` cannot parse. The status
/// and headers (`Allow` of a 405) stay; the text, when there is one, becomes the detail.
pub async fn problems_only(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    let r = next.run(req).await;
    let status = r.status();
    // A deliberate body (problem+json, or the JSON of `/readyz`'s 503) stays; only what has
    // no body or plain text is axum's own.
    let bare = r
        .headers()
        .get(header::CONTENT_TYPE)
        .is_none_or(|v| v.as_bytes().starts_with(b"text/plain"));
    if !(status.is_client_error() || status.is_server_error()) || !bare {
        return r;
    }
    let (mut parts, body) = r.into_parts();
    let text = axum::body::to_bytes(body, 4096).await.unwrap_or_default();
    let text = String::from_utf8_lossy(&text).trim().to_string();
    let title = status.canonical_reason().unwrap_or("Error");
    let detail = match status.as_u16() {
        404 if text.is_empty() => format!("no such endpoint: {method} {path}"),
        405 => format!("{method} is not allowed on {path}"),
        _ if text.is_empty() => title.to_string(),
        _ => text,
    };
    let body = serde_json::to_string(&super::schema::Problem {
        detail,
        errors: None,
        status: status.as_u16(),
        title,
        kind: "about:blank",
    })
    .expect("a problem serialises");
    parts.headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/problem+json"),
    );
    parts.headers.remove(header::CONTENT_LENGTH);
    Response::from_parts(parts, axum::body::Body::from(body))
}

/// The CORS layer for `origins` (exact origins, `https://host[:port]`), or none: without
/// configured origins no CORS header is ever sent and browsers keep other sites out.
pub fn cors(origins: &[HeaderValue]) -> Option<tower_http::cors::CorsLayer> {
    use tower_http::cors::{AllowOrigin, CorsLayer};
    (!origins.is_empty()).then(|| {
        CorsLayer::new()
            .allow_origin(AllowOrigin::list(origins.iter().cloned()))
            .allow_methods([Method::GET, Method::POST, Method::PATCH, Method::DELETE])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                header::CONTENT_ENCODING,
            ])
            .max_age(Duration::from_secs(600))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bucket_allows_its_burst_then_refills_over_the_minute() {
        let l = RateLimiter::new(RateLimits {
            per_ip: 60,
            per_token: 0,
        });
        let t0 = Instant::now();
        let ip = Client::Ip("10.0.0.1".parse().unwrap());
        for _ in 0..60 {
            assert!(l.take(ip.clone(), 60, t0).is_ok());
        }
        let wait = l.take(ip.clone(), 60, t0).unwrap_err();
        assert!((wait.as_secs_f64() - 1.0).abs() < 1e-6, "{wait:?}");
        // One a second comes back; another client is not affected.
        assert!(l
            .take(ip.clone(), 60, t0 + Duration::from_millis(1001))
            .is_ok());
        assert!(l.take(ip, 60, t0 + Duration::from_millis(1002)).is_err());
        assert!(l
            .take(Client::Ip("10.0.0.2".parse().unwrap()), 60, t0)
            .is_ok());
        // 0 is no limit.
        for _ in 0..1000 {
            assert!(l.take(Client::Token("x".into()), 0, t0).is_ok());
        }
    }

    #[test]
    fn idle_buckets_are_forgotten_at_most_once_a_second() {
        let l = RateLimiter::new(RateLimits {
            per_ip: 60,
            per_token: 0,
        });
        let t0 = Instant::now();
        let ip = |i: u32| Client::Ip(IpAddr::V4(std::net::Ipv4Addr::from(i)));
        for i in 0..(PRUNE_ABOVE as u32 + 500) {
            assert!(l.take(ip(i), 60, t0).is_ok());
        }
        // Past the threshold, the first take prunes (nothing is idle yet) and stamps it...
        assert!(l.take(ip(1 << 30), 60, t0).is_ok());
        let stamp = l.buckets.lock().unwrap().pruned;
        assert_eq!(stamp, Some(t0));
        // ...and takes within the second do not scan again.
        assert!(l
            .take(ip(1 << 31), 60, t0 + Duration::from_millis(500))
            .is_ok());
        assert_eq!(l.buckets.lock().unwrap().pruned, stamp);
        // A second on, every bucket has refilled: they are forgotten.
        assert!(l.take(ip(7), 60, t0 + Duration::from_secs(2)).is_ok());
        let b = l.buckets.lock().unwrap();
        assert!(b.by_client.len() <= 2, "{}", b.by_client.len());
    }

    #[test]
    fn address_blocks_parse_and_contain() {
        let c: Cidr = "10.0.0.0/8".parse().unwrap();
        assert!(c.contains("10.200.1.2".parse().unwrap()));
        assert!(!c.contains("11.0.0.1".parse().unwrap()));
        assert!(
            c.contains("::ffff:10.1.1.1".parse().unwrap()),
            "IPv4-mapped"
        );
        let one: Cidr = "127.0.0.1".parse().unwrap();
        assert!(one.contains("127.0.0.1".parse().unwrap()));
        assert!(!one.contains("127.0.0.2".parse().unwrap()));
        let v6: Cidr = "2001:db8::/32".parse().unwrap();
        assert!(v6.contains("2001:db8:1::5".parse().unwrap()));
        assert!(!v6.contains("10.0.0.1".parse().unwrap()));
        let all: Cidr = "0.0.0.0/0".parse().unwrap();
        assert!(all.contains("203.0.113.9".parse().unwrap()));
        for bad in ["10.0.0.0/33", "example.com", "10.0.0/8", "::/129", ""] {
            assert!(bad.parse::<Cidr>().is_err(), "{bad}");
        }
    }

    #[test]
    fn the_client_is_the_nearest_untrusted_hop_and_only_behind_a_trusted_proxy() {
        let trusted: Vec<Cidr> = vec!["10.0.0.0/8".parse().unwrap()];
        let proxy: IpAddr = "10.0.0.5".parse().unwrap();
        let h = |pairs: &[(&str, &str)]| {
            let mut m = axum::http::HeaderMap::new();
            for (k, v) in pairs {
                m.append(
                    axum::http::HeaderName::from_bytes(k.as_bytes()).unwrap(),
                    v.parse().unwrap(),
                );
            }
            m
        };
        let ip = |s: &str| s.parse::<IpAddr>().unwrap();
        // A client's own header, straight to us: ignored.
        let direct = ip("203.0.113.7");
        assert_eq!(
            client_ip(direct, &h(&[("x-forwarded-for", "1.2.3.4")]), &trusted),
            direct
        );
        // Behind the proxy: the address it appended, not what the client claimed before it.
        let xff = h(&[("x-forwarded-for", "1.2.3.4, 198.51.100.2")]);
        assert_eq!(client_ip(proxy, &xff, &trusted), ip("198.51.100.2"));
        // Two trusted hops are skipped.
        let xff = h(&[("x-forwarded-for", "198.51.100.2, 10.0.0.9")]);
        assert_eq!(client_ip(proxy, &xff, &trusted), ip("198.51.100.2"));
        // Forwarded (RFC 7239) wins, with ports and IPv6 brackets.
        let fwd = h(&[
            (
                "forwarded",
                "for=192.0.2.60;proto=https, for=\"[2001:db8::1]:4711\"",
            ),
            ("x-forwarded-for", "1.1.1.1"),
        ]);
        assert_eq!(client_ip(proxy, &fwd, &trusted), ip("2001:db8::1"));
        let fwd = h(&[("forwarded", "for=192.0.2.60:8080")]);
        assert_eq!(client_ip(proxy, &fwd, &trusted), ip("192.0.2.60"));
        // No header, or an unknown hop: the nearest believable address.
        assert_eq!(client_ip(proxy, &h(&[]), &trusted), proxy);
        let unknown = h(&[("forwarded", "for=unknown")]);
        assert_eq!(client_ip(proxy, &unknown, &trusted), proxy);
    }

    #[test]
    fn a_tokens_id_without_its_secret_does_not_share_its_bucket() {
        let id = "a1b2c3d4e5f6";
        let real = format!("pvf_{id}_{}", "9".repeat(64));
        let guessed = format!("pvf_{id}_{}", "0".repeat(64));
        let k = token_key(&format!("Bearer {real}")).unwrap();
        assert_eq!(k.len(), 16);
        assert!(!k.contains(id), "the key shows neither id nor secret");
        assert_ne!(token_key(&format!("Bearer {guessed}")).unwrap(), k);
        // The scheme is case-insensitive (RFC 9110); other schemes have no token bucket.
        assert_eq!(token_key(&format!("bearer {real}")).unwrap(), k);
        assert!(token_key("Basic dXNlcjpwYXNz").is_none());
        // Someone hammering a known id with wrong secrets leaves the holder's bucket full.
        let l = RateLimiter::new(RateLimits {
            per_ip: 0,
            per_token: 60,
        });
        let t0 = Instant::now();
        for _ in 0..100 {
            let _ = l.check(None, Some(&format!("Bearer {guessed}")));
        }
        assert!(l.check(None, Some(&format!("Bearer {real}"))).is_ok());
        let _ = t0;
    }
}
