//! Drains the outbox to the service, oldest first, over HTTP ([`drain_http`]: `POST
//! /api/v1/reports` with the UAV's ingest token) or MQTT ([`drain_mqtt`]: QoS 1 to the
//! UAV's reports topic). A report leaves the outbox only when the service says it is stored:
//! over HTTP its 201 (or 200 for a replay), over MQTT its receipt (a broker's PUBACK only
//! says the broker has it, and a broker without persistence loses it on restart). A refusal
//! that can never succeed (HTTP 4xx, or a `rejected` receipt: the report is invalid, too
//! large, or another body holds its id) moves it to the outbox's `rejected/` folder with the
//! service's answer, so it stops blocking the queue and stays inspectable; anything else (no
//! network, 5xx, 408, 429, no receipt) is retried with exponential backoff and full jitter,
//! honouring a 429's or 503's `Retry-After`. With the service's
//! idempotency (a resend answers `duplicate`) delivery is exactly-once end to end. Bytes
//! sent are counted, resends included, for the bandwidth figures.

use crate::outbox::{Outbox, OutboxError};
use std::time::Duration;

/// Waits between retries: exponential (200 ms, doubling up to 30 s) with full jitter (each
/// wait a uniform draw between 0 and the current cap), so that a fleet that lost the service
/// at the same moment does not come back in lockstep and knock it over again. A server's
/// `Retry-After` is a floor.
#[derive(Debug, Clone)]
pub struct Backoff {
    cap: Duration,
    state: u64,
}

/// The first cap of [`Backoff`].
const BACKOFF_FIRST: Duration = Duration::from_millis(200);
/// The largest cap of [`Backoff`].
const BACKOFF_MAX: Duration = Duration::from_secs(30);

impl Backoff {
    /// A backoff seeded from the clock and the process (UAVs differ from each other).
    pub fn new() -> Self {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        Self::with_seed(t ^ (u64::from(std::process::id()) << 32))
    }

    /// A backoff with a fixed seed (tests).
    pub fn with_seed(seed: u64) -> Self {
        Backoff {
            cap: BACKOFF_FIRST,
            state: seed | 1,
        }
    }

    /// Back to the first cap (after a success).
    pub fn reset(&mut self) {
        self.cap = BACKOFF_FIRST;
    }

    /// The next wait: a draw in [0, cap] (the cap then doubles), at least `retry_after`.
    pub fn next(&mut self, retry_after: Option<Duration>) -> Duration {
        // xorshift64*: enough to spread a fleet's retries.
        self.state ^= self.state >> 12;
        self.state ^= self.state << 25;
        self.state ^= self.state >> 27;
        let draw =
            (self.state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64;
        let wait = self.cap.mul_f64(draw);
        self.cap = (self.cap * 2).min(BACKOFF_MAX);
        retry_after.map_or(wait, |r| r.max(wait))
    }
}

impl Default for Backoff {
    fn default() -> Self {
        Self::new()
    }
}

/// The wait a 429 or 503 asks for in `Retry-After` (delta-seconds; at most an hour).
fn retry_after(r: &reqwest::Response) -> Option<Duration> {
    let status = r.status().as_u16();
    if status != 429 && status != 503 {
        return None;
    }
    let secs: u64 = r
        .headers()
        .get(reqwest::header::RETRY_AFTER)?
        .to_str()
        .ok()?
        .trim()
        .parse()
        .ok()?;
    Some(Duration::from_secs(secs.min(3600)))
}

/// Whether an HTTP answer refuses the report for good: a 4xx, except 408 (the service timed
/// the request out: the report may even be stored, and a resend says `duplicate`) and 429
/// (rate limited). A report moved to `rejected/` on a passing state would be lost.
pub fn is_final_refusal(status: u16) -> bool {
    (400..500).contains(&status) && status != 408 && status != 429
}

/// How a drain went.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SendSummary {
    /// Reports the service confirmed.
    pub stored: usize,
    /// Reports it refused for good (moved to `rejected/`).
    pub rejected: usize,
    /// Attempts that failed and were retried.
    pub retries: usize,
    /// Request bytes sent, resends included.
    pub bytes_sent: u64,
    /// Reports still waiting (the deadline came first).
    pub left: usize,
}

/// Why a drain stopped early.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    /// The broker URL is not `mqtt://[user:pass@]host[:port]`.
    #[error("{0}")]
    BadUrl(String),
    /// The outbox.
    #[error(transparent)]
    Outbox(#[from] OutboxError),
    /// A CA file or client certificate that does not load.
    #[error("TLS: {0}")]
    BadTls(String),
    /// The token is refused: nothing will get through until it is fixed.
    #[error("the service refused the token ({0}); check --token")]
    Unauthorized(u16),
}

/// How an HTTPS service is trusted and how the UAV proves itself (besides its token).
#[derive(Debug, Clone, Default)]
pub struct HttpTls {
    /// PEM of the CA(s) a private service's certificate is signed by: trusted instead of
    /// the system's roots.
    pub ca_pem: Option<Vec<u8>>,
    /// PEM of the UAV's client certificate followed by its key, for a service that asks
    /// for one (`tls_client_ca_file`).
    pub identity_pem: Option<Vec<u8>>,
}

impl HttpTls {
    /// The HTTP client these settings make.
    fn client(&self) -> Result<reqwest::Client, PublishError> {
        let mut b = reqwest::Client::builder().timeout(Duration::from_secs(30));
        if let Some(pem) = &self.ca_pem {
            let certs = reqwest::Certificate::from_pem_bundle(pem)
                .map_err(|e| PublishError::BadTls(format!("the CA file: {e}")))?;
            if certs.is_empty() {
                return Err(PublishError::BadTls(
                    "the CA file holds no certificate".into(),
                ));
            }
            b = b.tls_certs_only(certs);
        }
        if let Some(pem) = &self.identity_pem {
            let id = reqwest::Identity::from_pem(pem)
                .map_err(|e| PublishError::BadTls(format!("the client certificate: {e}")))?;
            b = b.identity(id);
        }
        b.build()
            .map_err(|e| PublishError::BadTls(format!("the HTTPS client: {e}")))
    }
}

/// Drains `outbox` to `base_url` with `token`, retrying until `deadline` passes.
pub async fn drain_http(
    outbox: &mut Outbox,
    base_url: &str,
    token: &str,
    tls: &HttpTls,
    deadline: Duration,
) -> Result<SendSummary, PublishError> {
    crate::install_tls_provider();
    let client = tls.client()?;
    let url = format!("{}/api/v1/reports", base_url.trim_end_matches('/'));
    let until = tokio::time::Instant::now() + deadline;
    let mut s = SendSummary::default();
    let mut backoff = Backoff::new();
    'queue: for p in outbox.pending()? {
        loop {
            s.bytes_sent += p.body.len() as u64;
            let answer = client
                .post(&url)
                .bearer_auth(token)
                .header("content-type", "application/json")
                .body(p.body.clone())
                .send()
                .await;
            match answer {
                Ok(r) if r.status().as_u16() == 200 || r.status().as_u16() == 201 => {
                    outbox.confirm(&p.report_id)?;
                    s.stored += 1;
                    backoff.reset();
                    continue 'queue;
                }
                Ok(r) if r.status().as_u16() == 401 || r.status().as_u16() == 403 => {
                    return Err(PublishError::Unauthorized(r.status().as_u16()));
                }
                Ok(r) if is_final_refusal(r.status().as_u16()) => {
                    let status = r.status().as_u16();
                    let text = r.text().await.unwrap_or_default();
                    outbox.reject(&p.report_id, &format!("HTTP {status}: {text}"))?;
                    s.rejected += 1;
                    continue 'queue;
                }
                other => {
                    s.retries += 1;
                    let wait = backoff.next(other.as_ref().ok().and_then(retry_after));
                    if tokio::time::Instant::now() + wait > until {
                        break 'queue;
                    }
                    tokio::time::sleep(wait).await;
                }
            }
        }
    }
    s.left = outbox.len();
    Ok(s)
}

/// Where and as whom to publish over MQTT.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MqttTarget {
    /// Broker host.
    pub host: String,
    /// Broker port.
    pub port: u16,
    /// User name and password (with the shipped Mosquitto ACL: the UAV id and its
    /// password).
    pub credentials: Option<(String, String)>,
    /// Client id (stable per UAV).
    pub client_id: String,
    /// TLS (`mqtts://`): `Some(None)` trusts the system's roots, `Some(Some(pem))` this CA.
    pub tls: Option<Option<Vec<u8>>>,
}

impl MqttTarget {
    /// Parses `mqtt://[user:pass@]host[:port]` (port 1883 by default) or `mqtts://…` (TLS,
    /// port 8883 by default, the system's trusted roots; [`MqttTarget::with_ca`] for a
    /// private CA).
    pub fn from_url(url: &str, client_id: &str) -> Result<MqttTarget, PublishError> {
        let b = pvfleet_core::topic::BrokerUrl::parse(url).map_err(PublishError::BadUrl)?;
        Ok(MqttTarget {
            host: b.host,
            port: b.port,
            credentials: b.credentials,
            client_id: client_id.into(),
            tls: b.tls.then_some(None),
        })
    }

    /// Trusts the CA certificate(s) in `pem` (a private broker's) instead of the system's
    /// roots; only for `mqtts://`.
    pub fn with_ca(mut self, pem: Vec<u8>) -> Result<MqttTarget, PublishError> {
        match self.tls {
            Some(_) => {
                self.tls = Some(Some(pem));
                Ok(self)
            }
            None => Err(PublishError::BadUrl(
                "a CA certificate is for mqtts:// (TLS) brokers".into(),
            )),
        }
    }
}

/// What the MQTT event loop tells the drain.
enum Heard {
    /// Connected and subscribed to every receipts topic: safe to publish.
    Ready,
    /// A receipt: `(report_id, status, reason)`.
    Receipt(String, String, String),
}

/// The site and UAV a report body names (its topic).
fn topic_of(body: &[u8]) -> Option<(String, String)> {
    let v: serde_json::Value = serde_json::from_slice(body).ok()?;
    Some((v["site_id"].as_str()?.into(), v["uav"].as_str()?.into()))
}

/// Drains `outbox` over MQTT: subscribes to the receipts of every UAV and site its reports
/// name (again after every reconnect: a broker without persistence forgets subscriptions),
/// publishes every unconfirmed report (QoS 1) to its reports topic, and confirms or rejects
/// each by its receipt; what has no receipt after a wait is published again, the wait
/// doubling (3 s to 30 s), until the outbox is empty or `deadline` passes.
pub async fn drain_mqtt(
    outbox: &mut Outbox,
    target: &MqttTarget,
    deadline: Duration,
) -> Result<SendSummary, PublishError> {
    use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
    let until = tokio::time::Instant::now() + deadline;
    let mut s = SendSummary::default();
    let mut topics: Vec<(String, String)> = Vec::new();
    for p in outbox.pending()? {
        match topic_of(&p.body) {
            Some(t) if !topics.contains(&t) => topics.push(t),
            Some(_) => {}
            None => {
                // Not a report the service could ever take (the outbox holds only valid
                // JSON, so this is a body without site or UAV).
                outbox.reject(&p.report_id, "no site_id or uav: no topic to publish to")?;
                s.rejected += 1;
            }
        }
    }
    if outbox.is_empty() {
        return Ok(s);
    }
    let mut opts = MqttOptions::new(&target.client_id, &target.host, target.port);
    opts.set_keep_alive(Duration::from_secs(10));
    opts.set_max_packet_size(64 * 1024 * 1024, 64 * 1024 * 1024);
    if let Some((u, p)) = &target.credentials {
        opts.set_credentials(u, p);
    }
    match &target.tls {
        None => {}
        Some(ca) => {
            crate::install_tls_provider();
            opts.set_transport(match ca {
                Some(pem) => rumqttc::Transport::tls(pem.clone(), None, None),
                None => rumqttc::Transport::tls_with_default_config(),
            });
        }
    }
    let (client, mut events) = AsyncClient::new(opts, 1000);
    let (heard_tx, mut heard) = tokio::sync::mpsc::unbounded_channel::<Heard>();
    let subscriber = client.clone();
    let receipt_topics: Vec<String> = topics
        .iter()
        .map(|(site, uav)| pvfleet_core::topic::receipts_topic(site, uav))
        .collect();
    let wanted_acks = receipt_topics.len();
    let event_loop = tokio::spawn(async move {
        let mut acks = 0;
        loop {
            match events.poll().await {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    acks = 0;
                    for t in &receipt_topics {
                        let _ = subscriber.subscribe(t, QoS::AtLeastOnce).await;
                    }
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => {
                    acks += 1;
                    if acks == wanted_acks {
                        let _ = heard_tx.send(Heard::Ready);
                    }
                }
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let v: serde_json::Value =
                        serde_json::from_slice(&p.payload).unwrap_or_default();
                    if let Some(id) = v["report_id"].as_str() {
                        let _ = heard_tx.send(Heard::Receipt(
                            id.into(),
                            v["status"].as_str().unwrap_or_default().into(),
                            v["reason"].as_str().unwrap_or_default().into(),
                        ));
                    }
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        }
    });
    let mut wait = Duration::from_secs(3);
    let mut ready = false;
    let mut first = true;
    while !outbox.is_empty() && tokio::time::Instant::now() < until {
        // Publish only once subscribed, or a fast receipt would be missed.
        while !ready {
            match tokio::time::timeout_at(until, heard.recv()).await {
                Ok(Some(Heard::Ready)) => ready = true,
                Ok(Some(Heard::Receipt(..))) => {}
                _ => break,
            }
        }
        if !ready {
            break;
        }
        if !first {
            s.retries += outbox.len();
        }
        first = false;
        for p in outbox.pending()? {
            let Some((site, uav)) = topic_of(&p.body) else {
                continue;
            };
            s.bytes_sent += p.body.len() as u64;
            let topic = pvfleet_core::topic::reports_topic(&site, &uav);
            if client
                .publish(topic, QoS::AtLeastOnce, false, p.body)
                .await
                .is_err()
            {
                break;
            }
        }
        // Collect receipts until everything is confirmed or the wait passes; a reconnect
        // (Ready again) means the broker may have lost what it held: publish again.
        let window = (tokio::time::Instant::now() + wait).min(until);
        let mut progressed = false;
        loop {
            match tokio::time::timeout_at(window, heard.recv()).await {
                Ok(Some(Heard::Receipt(id, status, reason))) => match status.as_str() {
                    "stored" | "duplicate" if outbox.confirm(&id)? => {
                        s.stored += 1;
                        progressed = true;
                    }
                    "rejected"
                        if outbox.reject(&id, &format!("rejected by the service: {reason}"))? =>
                    {
                        s.rejected += 1;
                        progressed = true;
                    }
                    _ => {}
                },
                Ok(Some(Heard::Ready)) => break,
                Ok(None) | Err(_) => {
                    ready = true;
                    break;
                }
            }
            if outbox.is_empty() {
                break;
            }
        }
        wait = if progressed {
            Duration::from_secs(3)
        } else {
            (wait * 2).min(Duration::from_secs(30))
        };
    }
    let _ = client.disconnect().await;
    event_loop.abort();
    s.left = outbox.len();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_has_full_jitter_under_a_doubling_cap_and_honours_retry_after() {
        let mut b = Backoff::with_seed(7);
        let mut caps = Vec::new();
        for _ in 0..12 {
            caps.push(b.cap);
            let w = b.next(None);
            assert!(w <= *caps.last().unwrap(), "{w:?} over {caps:?}");
        }
        assert_eq!(caps[0], BACKOFF_FIRST);
        assert_eq!(caps[1], BACKOFF_FIRST * 2);
        assert_eq!(*caps.last().unwrap(), BACKOFF_MAX);
        // Draws spread over the whole range (full jitter), not around the cap.
        let mut b = Backoff::with_seed(42);
        let draws: Vec<f64> = (0..400)
            .map(|_| {
                b.reset();
                b.next(None).as_secs_f64() / BACKOFF_FIRST.as_secs_f64()
            })
            .collect();
        assert!(draws.iter().any(|d| *d < 0.1) && draws.iter().any(|d| *d > 0.9));
        let mean = draws.iter().sum::<f64>() / draws.len() as f64;
        assert!((0.4..0.6).contains(&mean), "{mean}");
        // Two UAVs seeded differently wait differently.
        let (mut u1, mut u2) = (Backoff::with_seed(1), Backoff::with_seed(2));
        assert_ne!(u1.next(None), u2.next(None));
        // The server's Retry-After is a floor, and resets do not lower it.
        let mut b = Backoff::with_seed(3);
        assert!(b.next(Some(Duration::from_secs(5))) >= Duration::from_secs(5));
    }

    #[test]
    fn passing_refusals_are_retried_and_final_ones_set_aside() {
        // A 408 (the service timed the request out) moved an innocent report to rejected/.
        for retried in [408, 429, 500, 502, 503, 504] {
            assert!(!is_final_refusal(retried), "{retried}");
        }
        for final_ in [400, 404, 409, 413, 415, 422] {
            assert!(is_final_refusal(final_), "{final_}");
        }
    }

    #[test]
    fn mqtt_urls_parse_with_and_without_credentials() {
        let t = MqttTarget::from_url("mqtt://U1:secret@broker.local:8883", "uav-U1").unwrap();
        assert_eq!(
            (t.host.as_str(), t.port, t.credentials),
            ("broker.local", 8883, Some(("U1".into(), "secret".into())))
        );
        let t = MqttTarget::from_url("mqtt://10.0.0.2", "x").unwrap();
        assert_eq!((t.port, t.credentials, t.tls), (1883, None, None));
        let t = MqttTarget::from_url("mqtts://broker.local", "x").unwrap();
        assert_eq!((t.port, t.tls.clone()), (8883, Some(None)));
        assert!(t.with_ca(b"pem".to_vec()).unwrap().tls == Some(Some(b"pem".to_vec())));
        assert!(MqttTarget::from_url("mqtt://h", "x")
            .unwrap()
            .with_ca(vec![])
            .is_err());
        assert!(MqttTarget::from_url("https://x", "x").is_err());
        assert!(MqttTarget::from_url("mqtt://:1883", "x").is_err());
    }
}
