-- As migrations/0021_absorbed_hosts.sql for PostGIS: an absorbed sighting records its
-- host, follows its host's defect, and is not read back by the neighbour search.
ALTER TABLE observations ADD COLUMN host_seq INTEGER;
DROP INDEX observations_lat;
CREATE INDEX observations_lat ON observations (site_id, lat) WHERE host_seq IS NULL;
CREATE INDEX observations_host ON observations (site_id, host_seq) WHERE host_seq IS NOT NULL;
