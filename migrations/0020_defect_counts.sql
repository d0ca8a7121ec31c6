-- A site's defect counts, kept in the transaction that changes its defects, so the SCADA
-- summary and the site overview stop scanning every defect of the site per poll (330 ms at
-- 61,000 defects, growing with the site; docs/RELIABILITY.md).
--
-- Rows are deltas: each statement that writes defects appends, per group it touched, the
-- live defects gained or lost and their power loss, and when the group last changed. A
-- reader sums a site's rows; ingest folds them into one row per group in its own
-- transaction (`upsert_defects`). Appending instead of updating one row per group means a
-- status change never waits on a report being consolidated on the same site, and a fold
-- only takes the rows committed before it, so none is counted twice.
CREATE TABLE defect_counts (
    site_id        text NOT NULL REFERENCES sites ON DELETE CASCADE,
    class          text NOT NULL,
    coa            smallint NOT NULL,
    status         text NOT NULL,
    evidence_state text NOT NULL,
    invalid        boolean NOT NULL,
    n              bigint NOT NULL,
    loss           double precision NOT NULL,
    changed_at     timestamptz
);
CREATE INDEX defect_counts_site ON defect_counts (site_id);

-- Live rows count +1 as they arrive and −1 as they leave; a merged-away row still brings
-- its change time (the summary's `last_update` covers every defect row, as before).
CREATE FUNCTION defect_counts_delta() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP = 'INSERT' THEN
        INSERT INTO defect_counts
        SELECT site_id, class, coa, status, evidence_state, capture_validity = 'invalid',
               count(*) FILTER (WHERE merged_into IS NULL),
               COALESCE(sum(power_loss_fraction) FILTER (WHERE merged_into IS NULL), 0),
               max(updated_at)
        FROM new_rows GROUP BY 1, 2, 3, 4, 5, 6;
    ELSIF TG_OP = 'UPDATE' THEN
        INSERT INTO defect_counts
        SELECT site_id, class, coa, status, evidence_state, invalid, sum(dn), sum(dl), max(at)
        FROM (
            SELECT site_id, class, coa, status, evidence_state, capture_validity = 'invalid' AS invalid,
                   (merged_into IS NULL)::int AS dn,
                   CASE WHEN merged_into IS NULL THEN power_loss_fraction ELSE 0 END AS dl,
                   updated_at AS at
            FROM new_rows
            UNION ALL
            SELECT site_id, class, coa, status, evidence_state, capture_validity = 'invalid',
                   -1, -power_loss_fraction, NULL
            FROM old_rows WHERE merged_into IS NULL
        ) x GROUP BY 1, 2, 3, 4, 5, 6
        HAVING sum(dn) <> 0 OR sum(dl) <> 0 OR max(at) IS NOT NULL;
    ELSE
        -- A site being deleted takes its counts with it (the foreign key): nothing to add.
        INSERT INTO defect_counts
        SELECT o.site_id, o.class, o.coa, o.status, o.evidence_state, o.capture_validity = 'invalid',
               -count(*), -sum(o.power_loss_fraction), NULL
        FROM old_rows o
        WHERE o.merged_into IS NULL AND EXISTS (SELECT 1 FROM sites s WHERE s.site_id = o.site_id)
        GROUP BY 1, 2, 3, 4, 5, 6;
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER defect_counts_insert AFTER INSERT ON defects
    REFERENCING NEW TABLE AS new_rows FOR EACH STATEMENT EXECUTE FUNCTION defect_counts_delta();
CREATE TRIGGER defect_counts_update AFTER UPDATE ON defects
    REFERENCING OLD TABLE AS old_rows NEW TABLE AS new_rows
    FOR EACH STATEMENT EXECUTE FUNCTION defect_counts_delta();
CREATE TRIGGER defect_counts_delete AFTER DELETE ON defects
    REFERENCING OLD TABLE AS old_rows FOR EACH STATEMENT EXECUTE FUNCTION defect_counts_delta();

-- The counts of the defects already stored.
INSERT INTO defect_counts
SELECT site_id, class, coa, status, evidence_state, capture_validity = 'invalid',
       count(*) FILTER (WHERE merged_into IS NULL),
       COALESCE(sum(power_loss_fraction) FILTER (WHERE merged_into IS NULL), 0),
       max(updated_at)
FROM defects GROUP BY 1, 2, 3, 4, 5, 6;
