-- Inspections (survey campaigns, docs/INSPECTIONS.md): a named group of a site's flights,
-- made by the first report of a flight that names one, or by an operator.
CREATE TABLE inspections (
    site_id       text NOT NULL REFERENCES sites ON DELETE CASCADE,
    inspection_id text NOT NULL,
    name          text NOT NULL,
    created_at    timestamptz NOT NULL DEFAULT now(),
    -- `report <uav>/<report_id>` or `token <id>`.
    created_by    text NOT NULL,
    PRIMARY KEY (site_id, inspection_id)
);
-- A flight belongs to at most one inspection.
ALTER TABLE flights ADD COLUMN inspection_id text;
CREATE INDEX flights_inspection ON flights (site_id, inspection_id) WHERE inspection_id IS NOT NULL;
