-- Evidence across flights; as migrations/0009_evidence.sql for PostGIS.
CREATE TABLE report_coverage (
    site_id           TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    consolidation_seq INTEGER NOT NULL,
    idx               INTEGER NOT NULL,
    flight_key        TEXT NOT NULL,
    ring              TEXT NOT NULL,
    min_lat           REAL NOT NULL,
    min_lon           REAL NOT NULL,
    max_lat           REAL NOT NULL,
    max_lon           REAL NOT NULL,
    PRIMARY KEY (site_id, consolidation_seq, idx)
);

ALTER TABLE defects ADD COLUMN flights_covering INTEGER NOT NULL DEFAULT 0;
ALTER TABLE defects ADD COLUMN p_real REAL;
ALTER TABLE defects ADD COLUMN evidence_state TEXT NOT NULL DEFAULT 'unconfirmed'
    CHECK (evidence_state IN ('confirmed', 'probable', 'unconfirmed', 'transient'));
CREATE INDEX defects_by_evidence ON defects (site_id, evidence_state) WHERE merged_into IS NULL;
