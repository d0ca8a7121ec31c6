-- Evidence across flights (docs/EVIDENCE.md): where each report's frames looked, and per
-- defect how many flights imaged its place and what that says about it being real.
CREATE TABLE report_coverage (
    site_id           text NOT NULL REFERENCES sites ON DELETE CASCADE,
    consolidation_seq bigint NOT NULL,
    idx               integer NOT NULL,
    -- The flight the polygon belongs to: UAV, a unit separator, the flight id ('' if none).
    flight_key        text NOT NULL,
    -- [[lat, lon], ...] as sent, and its box for the neighbour search.
    ring              jsonb NOT NULL,
    min_lat           double precision NOT NULL,
    min_lon           double precision NOT NULL,
    max_lat           double precision NOT NULL,
    max_lon           double precision NOT NULL,
    PRIMARY KEY (site_id, consolidation_seq, idx)
);

ALTER TABLE defects
    ADD COLUMN flights_covering integer NOT NULL DEFAULT 0,
    ADD COLUMN p_real double precision,
    ADD COLUMN evidence_state text NOT NULL DEFAULT 'unconfirmed'
        CHECK (evidence_state IN ('confirmed', 'probable', 'unconfirmed', 'transient'));
CREATE INDEX defects_by_evidence ON defects (site_id, evidence_state) WHERE merged_into IS NULL;
