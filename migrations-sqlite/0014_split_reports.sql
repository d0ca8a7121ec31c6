-- Whether a site's statistical split also weighs which report listed which sighting
-- (docs/EVALUATION.md). Sites that exist keep the split their defects were derived with
-- until an operator reclusters them; new sites get it.
ALTER TABLE sites ADD COLUMN split_reports INTEGER NOT NULL DEFAULT 0 CHECK (split_reports IN (0, 1));
