-- A sighting absorbed by saturation (a fine cell that already holds its share of indexed
-- sightings, docs/ARCHITECTURE.md "Absorbed sightings stay in the store") records the
-- sighting that hosts it: it follows its host's defect, changes no clustering, and so the
-- neighbour search never reads it back. Sightings stored before this migration have no
-- host recorded and are read as before (a recluster records them).
ALTER TABLE observations ADD COLUMN host_seq bigint;
DROP INDEX observations_tile;
CREATE INDEX observations_tile ON observations (site_id, tile) WHERE host_seq IS NULL;
-- A host that changes defect takes its absorbed sightings with it.
CREATE INDEX observations_host ON observations (site_id, host_seq) WHERE host_seq IS NOT NULL;
