//! Drains the outbox to the service over HTTP(S) (`POST /api/v1/reports` with the UAV's
//! ingest token), oldest first. A report leaves the outbox only when the service answers
//! that it is stored (201, or 200 for a replay); a refusal that can never succeed (4xx: the
//! report is invalid, too large, or another body holds its id) moves it to the outbox's
//! `rejected/` folder with the service's answer, so it stops blocking the queue and stays
//! inspectable; anything else (no network, 5xx, 429) is retried with exponential backoff.
//! Bytes sent are counted, resends included, for the bandwidth figures.

use crate::outbox::{Outbox, OutboxError};
use std::time::Duration;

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
    /// The outbox.
    #[error(transparent)]
    Outbox(#[from] OutboxError),
    /// The token is refused: nothing will get through until it is fixed.
    #[error("the service refused the token ({0}); check --token")]
    Unauthorized(u16),
}

/// Drains `outbox` to `base_url` with `token`, retrying until `deadline` passes.
pub async fn drain_http(
    outbox: &mut Outbox,
    base_url: &str,
    token: &str,
    deadline: Duration,
) -> Result<SendSummary, PublishError> {
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .expect("an HTTP client builds");
    let url = format!("{}/api/v1/reports", base_url.trim_end_matches('/'));
    let until = tokio::time::Instant::now() + deadline;
    let mut s = SendSummary::default();
    let mut backoff = Duration::from_millis(200);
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
                    backoff = Duration::from_millis(200);
                    continue 'queue;
                }
                Ok(r) if r.status().as_u16() == 401 || r.status().as_u16() == 403 => {
                    return Err(PublishError::Unauthorized(r.status().as_u16()));
                }
                Ok(r) if r.status().is_client_error() && r.status().as_u16() != 429 => {
                    let status = r.status().as_u16();
                    let text = r.text().await.unwrap_or_default();
                    outbox.reject(&p.report_id, &format!("HTTP {status}: {text}"))?;
                    s.rejected += 1;
                    continue 'queue;
                }
                _ => {
                    s.retries += 1;
                    if tokio::time::Instant::now() + backoff > until {
                        break 'queue;
                    }
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(30));
                }
            }
        }
    }
    s.left = outbox.len();
    Ok(s)
}
