-- As migrations/0020_defect_counts.sql for PostGIS: a site's defect counts, kept by the
-- transaction that changes its defects, so the SCADA summary and the site overview do not
-- scan every defect of the site per poll. SQLite has one writer at a time, so each group
-- is one row updated in place by row triggers (PostGIS appends deltas instead).
CREATE TABLE defect_counts (
    site_id        TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    class          TEXT NOT NULL,
    coa            INTEGER NOT NULL,
    status         TEXT NOT NULL,
    evidence_state TEXT NOT NULL,
    invalid        INTEGER NOT NULL,
    n              INTEGER NOT NULL,
    loss           REAL NOT NULL,
    changed_at     INTEGER,
    PRIMARY KEY (site_id, class, coa, status, evidence_state, invalid)
) STRICT;

-- A row's arrival: +1 to its group if live; a merged-away row brings its change time only.
CREATE TRIGGER defect_counts_insert AFTER INSERT ON defects BEGIN
    INSERT INTO defect_counts VALUES (new.site_id, new.class, new.coa, new.status,
        new.evidence_state, new.capture_validity = 'invalid', new.merged_into IS NULL,
        CASE WHEN new.merged_into IS NULL THEN new.power_loss_fraction ELSE 0.0 END,
        new.updated_at)
    ON CONFLICT (site_id, class, coa, status, evidence_state, invalid) DO UPDATE SET
        n = n + excluded.n, loss = loss + excluded.loss,
        changed_at = max(COALESCE(changed_at, excluded.changed_at), excluded.changed_at);
END;

CREATE TRIGGER defect_counts_update AFTER UPDATE ON defects BEGIN
    UPDATE defect_counts SET n = n - 1, loss = loss - old.power_loss_fraction
    WHERE old.merged_into IS NULL AND site_id = old.site_id AND class = old.class
      AND coa = old.coa AND status = old.status AND evidence_state = old.evidence_state
      AND invalid = (old.capture_validity = 'invalid');
    INSERT INTO defect_counts VALUES (new.site_id, new.class, new.coa, new.status,
        new.evidence_state, new.capture_validity = 'invalid', new.merged_into IS NULL,
        CASE WHEN new.merged_into IS NULL THEN new.power_loss_fraction ELSE 0.0 END,
        new.updated_at)
    ON CONFLICT (site_id, class, coa, status, evidence_state, invalid) DO UPDATE SET
        n = n + excluded.n, loss = loss + excluded.loss,
        changed_at = max(COALESCE(changed_at, excluded.changed_at), excluded.changed_at);
END;

-- A site being deleted takes its counts with it (the foreign key): only existing groups
-- are lowered, nothing is added.
CREATE TRIGGER defect_counts_delete AFTER DELETE ON defects WHEN old.merged_into IS NULL BEGIN
    UPDATE defect_counts SET n = n - 1, loss = loss - old.power_loss_fraction
    WHERE site_id = old.site_id AND class = old.class AND coa = old.coa
      AND status = old.status AND evidence_state = old.evidence_state
      AND invalid = (old.capture_validity = 'invalid');
END;

-- The counts of the defects already stored.
INSERT INTO defect_counts
SELECT site_id, class, coa, status, evidence_state, capture_validity = 'invalid',
       sum(merged_into IS NULL),
       sum(CASE WHEN merged_into IS NULL THEN power_loss_fraction ELSE 0.0 END),
       max(updated_at)
FROM defects GROUP BY 1, 2, 3, 4, 5, 6;
