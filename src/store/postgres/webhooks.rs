//! The SQL of webhooks: subscribers, and the durable outbox the alarm journal fills
//! ([`super::journal`]) and the delivery worker drains (docs/WEBHOOKS.md).

use crate::store::*;
use chrono::{DateTime, Utc};
use sqlx::{PgPool, Row};

pub(super) async fn create_webhook(pool: &PgPool, w: &NewWebhook<'_>) -> Result<(), StoreError> {
    let r = sqlx::query(
        "INSERT INTO webhooks (webhook_id, url, events, site_ids, secret) VALUES ($1, $2, $3, $4, $5)
         ON CONFLICT (webhook_id) DO NOTHING",
    )
    .bind(w.webhook_id)
    .bind(w.url)
    .bind(w.events)
    .bind(w.site_ids)
    .bind(w.secret)
    .execute(pool)
    .await
    .doing("creating a webhook")?;
    if r.rows_affected() == 0 {
        return Err(StoreError::Conflict(format!(
            "webhook {} already exists",
            w.webhook_id
        )));
    }
    Ok(())
}

pub(super) async fn webhooks(pool: &PgPool) -> Result<Vec<WebhookInfo>, StoreError> {
    Ok(sqlx::query(
        "SELECT w.webhook_id, w.url, w.events, w.site_ids, w.created_at, w.disabled_at, w.disabled_reason,
            (SELECT count(*) FROM webhook_outbox o WHERE o.webhook_id = w.webhook_id AND o.delivered_at IS NOT NULL),
            (SELECT count(*) FROM webhook_outbox o WHERE o.webhook_id = w.webhook_id AND o.delivered_at IS NULL),
            (SELECT o.last_error FROM webhook_outbox o WHERE o.webhook_id = w.webhook_id AND o.delivered_at IS NULL
               AND o.last_error IS NOT NULL ORDER BY o.attempts DESC, o.seq LIMIT 1)
         FROM webhooks w ORDER BY w.created_at, w.webhook_id",
    )
    .fetch_all(pool)
    .await
    .doing("listing webhooks")?
    .iter()
    .map(|r| WebhookInfo {
        webhook_id: r.get(0),
        url: r.get(1),
        events: r.get(2),
        site_ids: r.get(3),
        created_at: r.get(4),
        disabled_at: r.get(5),
        disabled_reason: r.get(6),
        delivered: r.get(7),
        pending: r.get(8),
        last_error: r.get(9),
    })
    .collect())
}

pub(super) async fn delete_webhook(pool: &PgPool, webhook_id: &str) -> Result<(), StoreError> {
    let r = sqlx::query("DELETE FROM webhooks WHERE webhook_id = $1")
        .bind(webhook_id)
        .execute(pool)
        .await
        .doing("deleting a webhook")?;
    if r.rows_affected() == 0 {
        return Err(StoreError::NotFound(format!(
            "webhook {webhook_id} does not exist"
        )));
    }
    Ok(())
}

pub(super) async fn set_webhook_disabled(
    pool: &PgPool,
    webhook_id: &str,
    disabled_reason: Option<&str>,
) -> Result<(), StoreError> {
    let mut tx = pool.begin().await.doing("starting a transaction")?;
    let changed = sqlx::query(
        "UPDATE webhooks SET disabled_at = CASE WHEN $2::text IS NULL THEN NULL ELSE now() END,
            disabled_reason = $2
         WHERE webhook_id = $1 AND (disabled_at IS NULL) = ($2::text IS NOT NULL)",
    )
    .bind(webhook_id)
    .bind(disabled_reason)
    .execute(&mut *tx)
    .await
    .doing("enabling or disabling a webhook")?
    .rows_affected();
    if changed == 0 {
        let exists: bool =
            sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM webhooks WHERE webhook_id = $1)")
                .bind(webhook_id)
                .fetch_one(&mut *tx)
                .await
                .doing("looking a webhook up")?;
        if !exists {
            return Err(StoreError::NotFound(format!(
                "webhook {webhook_id} does not exist"
            )));
        }
    } else if disabled_reason.is_none() {
        sqlx::query(
            "UPDATE webhook_outbox SET attempts = 0, next_attempt_at = now()
             WHERE webhook_id = $1 AND delivered_at IS NULL",
        )
        .bind(webhook_id)
        .execute(&mut *tx)
        .await
        .doing("making a webhook's deliveries due")?;
    }
    tx.commit().await.doing("committing")
}

pub(super) async fn claim_deliveries(
    pool: &PgPool,
    limit: i64,
    lease: std::time::Duration,
) -> Result<Vec<Delivery>, StoreError> {
    // SKIP LOCKED: replicas draining one outbox never claim the same delivery; the lease
    // makes a claim that a crashed replica never finished due again.
    Ok(sqlx::query(
        "WITH due AS (
            SELECT o.webhook_id, o.site_id, o.seq FROM webhook_outbox o
            JOIN webhooks w ON w.webhook_id = o.webhook_id AND w.disabled_at IS NULL
            WHERE o.delivered_at IS NULL AND o.next_attempt_at <= now()
            ORDER BY o.next_attempt_at, o.seq LIMIT $1
            FOR UPDATE OF o SKIP LOCKED)
         UPDATE webhook_outbox o SET next_attempt_at = now() + make_interval(secs => $2)
         FROM due, webhooks w
         WHERE o.webhook_id = due.webhook_id AND o.site_id = due.site_id AND o.seq = due.seq
           AND w.webhook_id = o.webhook_id
         RETURNING o.webhook_id, w.url, w.secret, o.site_id, o.seq, o.attempts",
    )
    .bind(limit)
    .bind(lease.as_secs_f64())
    .fetch_all(pool)
    .await
    .doing("claiming webhook deliveries")?
    .iter()
    .map(|r| Delivery {
        webhook_id: r.get(0),
        url: r.get(1),
        secret: r.get(2),
        site_id: r.get(3),
        seq: r.get(4),
        attempts: r.get(5),
    })
    .collect())
}

pub(super) async fn delivery_done(
    pool: &PgPool,
    d: &Delivery,
    status: u16,
) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE webhook_outbox SET delivered_at = now(), last_status = $4, last_error = NULL
         WHERE webhook_id = $1 AND site_id = $2 AND seq = $3",
    )
    .bind(&d.webhook_id)
    .bind(&d.site_id)
    .bind(d.seq)
    .bind(status as i32)
    .execute(pool)
    .await
    .doing("recording a webhook delivery")?;
    Ok(())
}

pub(super) async fn delivery_failed(
    pool: &PgPool,
    d: &Delivery,
    status: Option<u16>,
    error: &str,
    retry_at: Option<DateTime<Utc>>,
) -> Result<(), StoreError> {
    let mut tx = pool.begin().await.doing("starting a transaction")?;
    sqlx::query(
        "UPDATE webhook_outbox SET attempts = attempts + 1, last_status = $4, last_error = $5,
            next_attempt_at = COALESCE($6, next_attempt_at)
         WHERE webhook_id = $1 AND site_id = $2 AND seq = $3",
    )
    .bind(&d.webhook_id)
    .bind(&d.site_id)
    .bind(d.seq)
    .bind(status.map(|s| s as i32))
    .bind(error)
    .bind(retry_at)
    .execute(&mut *tx)
    .await
    .doing("recording a failed webhook delivery")?;
    if retry_at.is_none() {
        let disabled = sqlx::query(
            "UPDATE webhooks SET disabled_at = now(), disabled_reason = $2
             WHERE webhook_id = $1 AND disabled_at IS NULL",
        )
        .bind(&d.webhook_id)
        .bind(error)
        .execute(&mut *tx)
        .await
        .doing("disabling a webhook")?;
        if disabled.rows_affected() == 1 {
            // Told in the journal of the site whose delivery failed, in the same
            // transaction (other webhooks that take the event hear of it).
            let event = d.disabled_event(error);
            super::journal(&mut tx, &d.site_id, &[event]).await?;
        }
    }
    tx.commit().await.doing("committing")
}
