-- As migrations/0018_webhook_disabled_event.sql for PostGIS. SQLite cannot change a CHECK
-- in place: the journal is rebuilt. Dropping it would cascade to the webhook outbox, so
-- the outbox is kept aside and put back (no pending delivery is lost).
CREATE TEMP TABLE outbox_kept AS SELECT * FROM webhook_outbox;
DELETE FROM webhook_outbox;
CREATE TABLE alarm_journal_rebuilt (
    site_id   TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    seq       INTEGER NOT NULL,
    event     TEXT NOT NULL CHECK (event IN ('raised', 'updated', 'escalated', 'cleared', 'merged',
                                             'webhook_disabled')),
    defect_id TEXT NOT NULL,
    at        INTEGER NOT NULL,
    payload   TEXT NOT NULL,
    PRIMARY KEY (site_id, seq)
) STRICT;
INSERT INTO alarm_journal_rebuilt (site_id, seq, event, defect_id, at, payload)
    SELECT site_id, seq, event, defect_id, at, payload FROM alarm_journal;
DROP TABLE alarm_journal;
ALTER TABLE alarm_journal_rebuilt RENAME TO alarm_journal;
INSERT INTO webhook_outbox SELECT * FROM outbox_kept;
DROP TABLE outbox_kept;
