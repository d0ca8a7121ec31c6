-- The running state of each defect's summary (pvfleet_core::merge::DefectAccumulator), so a
-- report updates the defects it touches without re-reading all their observations. NULL:
-- recomputed from the observations on next touch.
ALTER TABLE defects ADD COLUMN acc jsonb;
