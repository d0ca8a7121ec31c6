//! SQLite: webhooks and their outbox; as the PostGIS store's `webhooks.rs`.

use super::*;

fn list_of(text: &str) -> Vec<String> {
    serde_json::from_str(text).unwrap_or_default()
}

pub(super) async fn create_webhook(
    store: &SqliteStore,
    w: &NewWebhook<'_>,
) -> Result<(), StoreError> {
    let r = sqlx::query(
        "INSERT INTO webhooks (webhook_id, url, events, site_ids, secret, created_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6)
         ON CONFLICT (webhook_id) DO NOTHING",
    )
    .bind(w.webhook_id)
    .bind(w.url)
    .bind(json_list(w.events))
    .bind(json_list(w.site_ids))
    .bind(w.secret)
    .bind(now_us())
    .execute(&store.pool)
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

pub(super) async fn webhooks(store: &SqliteStore) -> Result<Vec<WebhookInfo>, StoreError> {
    Ok(sqlx::query(
        "SELECT w.webhook_id, w.url, w.events, w.site_ids, w.created_at, w.disabled_at, w.disabled_reason,
            (SELECT count(*) FROM webhook_outbox o WHERE o.webhook_id = w.webhook_id AND o.delivered_at IS NOT NULL),
            (SELECT count(*) FROM webhook_outbox o WHERE o.webhook_id = w.webhook_id AND o.delivered_at IS NULL),
            (SELECT o.last_error FROM webhook_outbox o WHERE o.webhook_id = w.webhook_id AND o.delivered_at IS NULL
               AND o.last_error IS NOT NULL ORDER BY o.attempts DESC, o.seq LIMIT 1)
         FROM webhooks w ORDER BY w.created_at, w.webhook_id",
    )
    .fetch_all(&store.pool)
    .await
    .doing("listing webhooks")?
    .iter()
    .map(|r| WebhookInfo {
        webhook_id: r.get(0),
        url: r.get(1),
        events: list_of(r.get(2)),
        site_ids: list_of(r.get(3)),
        created_at: time(r.get(4)),
        disabled_at: r.get::<Option<i64>, _>(5).map(time),
        disabled_reason: r.get(6),
        delivered: r.get(7),
        pending: r.get(8),
        last_error: r.get(9),
    })
    .collect())
}

pub(super) async fn delete_webhook(
    store: &SqliteStore,
    webhook_id: &str,
) -> Result<(), StoreError> {
    let mut tx = store.begin_immediate().await?;
    sqlx::query("DELETE FROM webhook_outbox WHERE webhook_id = ?1")
        .bind(webhook_id)
        .execute(&mut *tx.tx)
        .await
        .doing("deleting a webhook's outbox")?;
    let r = sqlx::query("DELETE FROM webhooks WHERE webhook_id = ?1")
        .bind(webhook_id)
        .execute(&mut *tx.tx)
        .await
        .doing("deleting a webhook")?;
    if r.rows_affected() == 0 {
        return Err(StoreError::NotFound(format!(
            "webhook {webhook_id} does not exist"
        )));
    }
    tx.tx.commit().await.doing("committing")
}

pub(super) async fn set_webhook_disabled(
    store: &SqliteStore,
    webhook_id: &str,
    disabled_reason: Option<&str>,
) -> Result<(), StoreError> {
    let mut tx = store.begin_immediate().await?;
    let changed = sqlx::query(
        "UPDATE webhooks SET disabled_at = CASE WHEN ?2 IS NULL THEN NULL ELSE ?3 END,
            disabled_reason = ?2
         WHERE webhook_id = ?1 AND (disabled_at IS NULL) = (?2 IS NOT NULL)",
    )
    .bind(webhook_id)
    .bind(disabled_reason)
    .bind(tx.now)
    .execute(&mut *tx.tx)
    .await
    .doing("enabling or disabling a webhook")?
    .rows_affected();
    if changed == 0 {
        let exists: bool =
            sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM webhooks WHERE webhook_id = ?1)")
                .bind(webhook_id)
                .fetch_one(&mut *tx.tx)
                .await
                .doing("looking a webhook up")?;
        if !exists {
            return Err(StoreError::NotFound(format!(
                "webhook {webhook_id} does not exist"
            )));
        }
    } else if disabled_reason.is_none() {
        sqlx::query(
            "UPDATE webhook_outbox SET attempts = 0, next_attempt_at = ?2
             WHERE webhook_id = ?1 AND delivered_at IS NULL",
        )
        .bind(webhook_id)
        .bind(tx.now)
        .execute(&mut *tx.tx)
        .await
        .doing("making a webhook's deliveries due")?;
    }
    tx.tx.commit().await.doing("committing")
}

pub(super) async fn claim_deliveries(
    store: &SqliteStore,
    limit: i64,
    lease: std::time::Duration,
) -> Result<Vec<Delivery>, StoreError> {
    // Most polls find nothing due: look first without the write lock, which ingest needs.
    let due: Option<i64> = sqlx::query_scalar(
        "SELECT 1 FROM webhook_outbox WHERE delivered_at IS NULL AND next_attempt_at <= ?1 LIMIT 1",
    )
    .bind(now_us())
    .fetch_optional(&store.pool)
    .await
    .doing("looking for due webhook deliveries")?;
    if due.is_none() {
        return Ok(Vec::new());
    }
    // BEGIN IMMEDIATE holds the database's write lock: one claimer at a time.
    let mut tx = store.begin_immediate().await?;
    let now = tx.now;
    let rows: Vec<Delivery> = sqlx::query(
        "SELECT o.webhook_id, w.url, w.secret, o.site_id, o.seq, o.attempts FROM webhook_outbox o
         JOIN webhooks w ON w.webhook_id = o.webhook_id AND w.disabled_at IS NULL
         WHERE o.delivered_at IS NULL AND o.next_attempt_at <= ?1
         ORDER BY o.next_attempt_at, o.seq LIMIT ?2",
    )
    .bind(now)
    .bind(limit)
    .fetch_all(&mut *tx.tx)
    .await
    .doing("claiming webhook deliveries")?
    .iter()
    .map(|r| Delivery {
        webhook_id: r.get(0),
        url: r.get(1),
        secret: r.get(2),
        site_id: r.get(3),
        seq: r.get(4),
        attempts: r.get::<i64, _>(5) as i32,
    })
    .collect();
    let until = now + lease.as_micros() as i64;
    for d in &rows {
        sqlx::query(
            "UPDATE webhook_outbox SET next_attempt_at = ?4 WHERE webhook_id = ?1 AND site_id = ?2 AND seq = ?3",
        )
        .bind(&d.webhook_id)
        .bind(&d.site_id)
        .bind(d.seq)
        .bind(until)
        .execute(&mut *tx.tx)
        .await
        .doing("claiming webhook deliveries")?;
    }
    tx.tx.commit().await.doing("committing")?;
    Ok(rows)
}

pub(super) async fn delivery_done(
    store: &SqliteStore,
    d: &Delivery,
    status: u16,
) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE webhook_outbox SET delivered_at = ?4, last_status = ?5, last_error = NULL
         WHERE webhook_id = ?1 AND site_id = ?2 AND seq = ?3",
    )
    .bind(&d.webhook_id)
    .bind(&d.site_id)
    .bind(d.seq)
    .bind(now_us())
    .bind(status as i64)
    .execute(&store.pool)
    .await
    .doing("recording a webhook delivery")?;
    Ok(())
}

pub(super) async fn delivery_failed(
    store: &SqliteStore,
    d: &Delivery,
    status: Option<u16>,
    error: &str,
    retry_at: Option<DateTime<Utc>>,
) -> Result<(), StoreError> {
    let mut tx = store.begin_immediate().await?;
    sqlx::query(
        "UPDATE webhook_outbox SET attempts = attempts + 1, last_status = ?4, last_error = ?5,
            next_attempt_at = COALESCE(?6, next_attempt_at)
         WHERE webhook_id = ?1 AND site_id = ?2 AND seq = ?3",
    )
    .bind(&d.webhook_id)
    .bind(&d.site_id)
    .bind(d.seq)
    .bind(status.map(|s| s as i64))
    .bind(error)
    .bind(retry_at.map(us))
    .execute(&mut *tx.tx)
    .await
    .doing("recording a failed webhook delivery")?;
    if retry_at.is_none() {
        let disabled = sqlx::query(
            "UPDATE webhooks SET disabled_at = ?2, disabled_reason = ?3
             WHERE webhook_id = ?1 AND disabled_at IS NULL",
        )
        .bind(&d.webhook_id)
        .bind(tx.now)
        .bind(error)
        .execute(&mut *tx.tx)
        .await
        .doing("disabling a webhook")?;
        if disabled.rows_affected() == 1 {
            // Told in the journal of the site whose delivery failed, in the same
            // transaction (other webhooks that take the event hear of it).
            let event = d.disabled_event(error);
            journal(&mut tx.tx, tx.now, &d.site_id, &[event]).await?;
        }
    }
    tx.tx.commit().await.doing("committing")
}
