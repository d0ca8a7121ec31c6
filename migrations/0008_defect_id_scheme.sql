-- Defect ids hash the site and the UAV with the report and detection ids (scheme 2).
-- Scheme 1 hashed the report and detection ids alone; report ids are idempotency keys per
-- UAV, so two UAVs (or two sites) that sent the same ids shared one defect id, and one of
-- the two defects disappeared from the list. A site's stored ids are re-derived by the
-- data step that follows every migration (src/fleet/upgrade.rs): each old id stays as a
-- merged record that redirects to its new id, with its workflow status carried over.
-- Sites that exist now are scheme 1 until that step ran; new sites start at scheme 2.
ALTER TABLE sites ADD COLUMN defect_id_scheme smallint NOT NULL DEFAULT 1;
ALTER TABLE sites ALTER COLUMN defect_id_scheme SET DEFAULT 2;
