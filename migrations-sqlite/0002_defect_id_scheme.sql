-- Defect ids hash the site and the UAV with the report and detection ids (scheme 2); as
-- migrations/0008_defect_id_scheme.sql for PostGIS. SQLite cannot change a column's
-- default afterwards, so new sites are inserted with scheme 2 explicitly.
ALTER TABLE sites ADD COLUMN defect_id_scheme INTEGER NOT NULL DEFAULT 1;
