-- Webhooks; as migrations/0016_webhooks.sql for PostGIS (lists as JSON arrays).
CREATE TABLE webhooks (
    webhook_id      TEXT PRIMARY KEY,
    url             TEXT NOT NULL,
    events          TEXT NOT NULL DEFAULT '[]',
    site_ids        TEXT NOT NULL DEFAULT '[]',
    secret          TEXT NOT NULL,
    created_at      INTEGER NOT NULL,
    disabled_at     INTEGER,
    disabled_reason TEXT
) STRICT;
CREATE TABLE webhook_outbox (
    webhook_id      TEXT NOT NULL REFERENCES webhooks ON DELETE CASCADE,
    site_id         TEXT NOT NULL,
    seq             INTEGER NOT NULL,
    attempts        INTEGER NOT NULL DEFAULT 0,
    next_attempt_at INTEGER NOT NULL,
    delivered_at    INTEGER,
    last_status     INTEGER,
    last_error      TEXT,
    PRIMARY KEY (webhook_id, site_id, seq),
    FOREIGN KEY (site_id, seq) REFERENCES alarm_journal ON DELETE CASCADE
) STRICT;
CREATE INDEX webhook_outbox_due ON webhook_outbox (next_attempt_at) WHERE delivered_at IS NULL;
