-- Inspections; as migrations/0014_inspections.sql for PostGIS.
CREATE TABLE inspections (
    site_id       TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    inspection_id TEXT NOT NULL,
    name          TEXT NOT NULL,
    created_at    INTEGER NOT NULL,
    created_by    TEXT NOT NULL,
    PRIMARY KEY (site_id, inspection_id)
) STRICT;
ALTER TABLE flights ADD COLUMN inspection_id TEXT;
CREATE INDEX flights_inspection ON flights (site_id, inspection_id) WHERE inspection_id IS NOT NULL;
