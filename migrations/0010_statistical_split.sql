-- The statistical split of DBSCAN clusters into the defects they hold (docs/EVALUATION.md):
-- per site whether clusters are split and the position error assumed where a report states
-- none; per sighting the error its report stated. Sites that exist keep their consolidation
-- ('none') until an operator reclusters them with the split; new sites get it.
ALTER TABLE sites ADD COLUMN split text NOT NULL DEFAULT 'none'
    CHECK (split IN ('none', 'statistical'));
ALTER TABLE sites ADD COLUMN pos_sigma_m double precision NOT NULL DEFAULT 0.25
    CHECK (pos_sigma_m > 0 AND pos_sigma_m <= 100);
ALTER TABLE observations ADD COLUMN pos_sigma_m double precision
    CHECK (pos_sigma_m IS NULL OR pos_sigma_m > 0);

-- The defects a report's coverage re-assesses (docs/EVIDENCE.md): live and not transient. A
-- transient one changes only when seen again, so a site flown over and over does not
-- re-assess every glare it ever recorded.
CREATE INDEX defects_assessable ON defects USING gist (centroid)
    WHERE merged_into IS NULL AND evidence_state <> 'transient';
