-- Whether a site's statistical split also weighs which report listed which sighting
-- (docs/EVALUATION.md: a report lists one defect once, so two sightings of one report in a
-- cluster are most likely two defects). Sites that exist keep the split their defects were
-- derived with until an operator reclusters them; new sites get it.
ALTER TABLE sites ADD COLUMN split_reports boolean NOT NULL DEFAULT false;
