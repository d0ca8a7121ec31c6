-- Webhooks (docs/WEBHOOKS.md): journal events POSTed to subscribers, signed, from a durable
-- outbox filled in the transaction that writes the event (so none is lost across a crash).
CREATE TABLE webhooks (
    webhook_id      text PRIMARY KEY,
    url             text NOT NULL,
    -- Journal event names it takes (empty: all).
    events          text[] NOT NULL DEFAULT '{}',
    -- Sites it takes events of (empty: all).
    site_ids        text[] NOT NULL DEFAULT '{}',
    -- The HMAC key of its signatures (shared with the receiver, so kept as given).
    secret          text NOT NULL,
    created_at      timestamptz NOT NULL DEFAULT now(),
    disabled_at     timestamptz,
    disabled_reason text
);
CREATE TABLE webhook_outbox (
    webhook_id      text NOT NULL REFERENCES webhooks ON DELETE CASCADE,
    site_id         text NOT NULL,
    seq             bigint NOT NULL,
    attempts        integer NOT NULL DEFAULT 0,
    next_attempt_at timestamptz NOT NULL DEFAULT now(),
    delivered_at    timestamptz,
    last_status     integer,
    last_error      text,
    PRIMARY KEY (webhook_id, site_id, seq),
    FOREIGN KEY (site_id, seq) REFERENCES alarm_journal ON DELETE CASCADE
);
CREATE INDEX webhook_outbox_due ON webhook_outbox (next_attempt_at) WHERE delivered_at IS NULL;
