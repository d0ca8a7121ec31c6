//! Webhooks (docs/WEBHOOKS.md): every alarm-journal event a webhook takes goes into a
//! durable outbox in the transaction that writes the event; this worker drains it. Each
//! delivery is one POST of the event with its id and an HMAC-SHA256 signature; a 2xx marks
//! it delivered (never sent again), anything else retries it with jittered exponential
//! backoff, and after `webhook_max_attempts` failures the webhook is disabled. Deliveries
//! survive restarts (the outbox is in the database) and replicas share the outbox (claims
//! are leased, `SKIP LOCKED`).

use crate::state::AppState;
use crate::store::{Delivery, Store, StoreError};
use std::time::Duration;

/// How long one POST may take.
const POST_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a claimed delivery is this replica's before another may take it.
const LEASE: Duration = Duration::from_secs(60);
/// How often the outbox is looked at when it had nothing due.
const POLL: Duration = Duration::from_millis(250);
/// Deliveries claimed at once.
const BATCH: i64 = 32;
/// The longest wait between attempts.
const MAX_WAIT: Duration = Duration::from_secs(3600);

/// The headers of a delivery.
pub mod header {
    /// `{site_id}:{seq}`: the event's id, the same on every attempt (receivers dedupe by it).
    pub const DELIVERY: &str = "x-pvfleet-delivery";
    /// The journal event's name (raised, escalated, updated, cleared, merged).
    pub const EVENT: &str = "x-pvfleet-event";
    /// Unix seconds when this attempt was signed.
    pub const TIMESTAMP: &str = "x-pvfleet-timestamp";
    /// `sha256=` and the hex HMAC-SHA256 of `{timestamp}.{body}` under the secret.
    pub const SIGNATURE: &str = "x-pvfleet-signature";
}

/// Drains the outbox until `stop`.
pub async fn run(state: AppState, mut stop: tokio::sync::watch::Receiver<bool>) {
    let http = match reqwest::Client::builder()
        .timeout(POST_TIMEOUT)
        .redirect(reqwest::redirect::Policy::none())
        .build()
    {
        Ok(c) => c,
        Err(e) => {
            tracing::error!(error = %e, "webhooks: no HTTP client; deliveries wait");
            return;
        }
    };
    loop {
        let sent = match drain_once(&state, &http).await {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!(error = %e, "webhooks: could not read the outbox; retrying");
                0
            }
        };
        if sent == 0 {
            tokio::select! {
                _ = tokio::time::sleep(POLL) => {}
                _ = stop.wait_for(|s| *s) => return,
            }
        } else if *stop.borrow() {
            return;
        }
    }
}

/// Claims and sends one batch of due deliveries; how many were claimed.
pub async fn drain_once(state: &AppState, http: &reqwest::Client) -> Result<usize, StoreError> {
    let due = state.store.claim_deliveries(BATCH, LEASE).await?;
    for d in &due {
        deliver(state, http, d).await?;
    }
    Ok(due.len())
}

async fn deliver(state: &AppState, http: &reqwest::Client, d: &Delivery) -> Result<(), StoreError> {
    // The event as the SCADA journal serves it.
    let Some(event) = state
        .store
        .alarms(&d.site_id, d.seq - 1, 1)
        .await?
        .into_iter()
        .find(|e| e.seq == d.seq)
    else {
        // The site (and its journal) is gone: nothing to send.
        return state.store.delivery_done(d, 0).await;
    };
    let id = d.id();
    let body = serde_json::to_vec(&serde_json::json!({
        "delivery_id": id,
        "webhook_id": d.webhook_id,
        "site_id": d.site_id,
        "event": event,
    }))
    .expect("a delivery serialises");
    let ts = chrono::Utc::now().timestamp();
    let kind = serde_json::to_value(&event)
        .ok()
        .and_then(|v| v["event"].as_str().map(str::to_string))
        .unwrap_or_default();
    let answer = http
        .post(&d.url)
        .header(reqwest::header::CONTENT_TYPE, "application/json")
        .header(header::DELIVERY, &id)
        .header(header::EVENT, kind)
        .header(header::TIMESTAMP, ts.to_string())
        .header(
            header::SIGNATURE,
            pvfleet_core::webhook::signature(&d.secret, ts, &body),
        )
        .body(body)
        .send()
        .await;
    let (status, error) = match answer {
        Ok(r) if r.status().is_success() => {
            state.metrics.webhook_deliveries.inc();
            return state.store.delivery_done(d, r.status().as_u16()).await;
        }
        Ok(r) => (
            Some(r.status().as_u16()),
            format!("the receiver answered {}", r.status()),
        ),
        Err(e) => (None, format!("could not POST: {e}")),
    };
    state.metrics.webhook_failures.inc();
    let attempts = d.attempts as u32 + 1;
    if attempts >= state.config.webhooks.max_attempts {
        let reason = format!("{attempts} failed attempts of delivery {id}; last: {error}");
        tracing::warn!(webhook = %d.webhook_id, url = %d.url, %reason, "webhook disabled");
        state.metrics.webhooks_disabled.inc();
        return state.store.delivery_failed(d, status, &reason, None).await;
    }
    let mut unit = [0u8; 8];
    let jitter = match getrandom::fill(&mut unit) {
        Ok(()) => (u64::from_le_bytes(unit) >> 11) as f64 / (1u64 << 53) as f64,
        Err(_) => 0.5,
    };
    let wait =
        pvfleet_core::webhook::backoff(attempts, state.config.webhooks.base, MAX_WAIT, jitter);
    let retry_at = chrono::Utc::now()
        + chrono::Duration::from_std(wait).unwrap_or_else(|_| chrono::Duration::hours(1));
    tracing::info!(webhook = %d.webhook_id, delivery = %id, attempts, ?wait, %error, "webhook delivery failed; will retry");
    state
        .store
        .delivery_failed(d, status, &error, Some(retry_at))
        .await
}
