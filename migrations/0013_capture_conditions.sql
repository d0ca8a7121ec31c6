-- Capture conditions and validity (IEC TS 62446-3, docs/SEVERITY.md).
--
-- A flight is a UAV's: two UAVs may fly a flight of the same label (the onboard pipeline
-- names flights per UAV), and until now they shared one row, counted together under the
-- first UAV. The rows are re-derived from the stored reports, one per (UAV, flight).
ALTER TABLE flights DROP CONSTRAINT flights_pkey;
DELETE FROM flights;
INSERT INTO flights (site_id, flight_id, uav_id, first_report_at, last_report_at, reports, detections,
    min_lat, min_lon, max_lat, max_lon)
SELECT r.site_id, r.flight_id, r.uav_id, min(r.ts_utc), max(r.ts_utc), count(*), sum(r.detections),
    min(b.min_lat), min(b.min_lon), max(b.max_lat), max(b.max_lon)
FROM reports r
LEFT JOIN LATERAL (
    SELECT min(ST_Y(o.centroid::geometry)) AS min_lat, min(ST_X(o.centroid::geometry)) AS min_lon,
           max(ST_Y(o.centroid::geometry)) AS max_lat, max(ST_X(o.centroid::geometry)) AS max_lon
    FROM observations o
    WHERE o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
) b ON true
WHERE r.flight_id IS NOT NULL
GROUP BY r.site_id, r.uav_id, r.flight_id;
ALTER TABLE flights ADD PRIMARY KEY (site_id, uav_id, flight_id);

-- What the flight's reports measured (a JSON range per quantity), what an operator posted
-- (the conditions object as sent, with who and when), and the grade of the two together.
-- flight_hash is the flight's key as the defects' accumulators hold it
-- (pvfleet_core::evidence::flight_of), written with the conditions.
ALTER TABLE flights
    ADD COLUMN conditions_reported jsonb,
    ADD COLUMN conditions_posted jsonb,
    ADD COLUMN conditions_posted_at timestamptz,
    ADD COLUMN conditions_posted_by text,
    ADD COLUMN flight_hash bigint,
    ADD COLUMN validity text NOT NULL DEFAULT 'unknown'
        CHECK (validity IN ('valid', 'marginal', 'invalid', 'unknown'));
-- The flights with a grade, looked up by the defects' flights at ingest.
CREATE INDEX flights_graded ON flights (site_id, flight_hash) WHERE validity <> 'unknown';

-- A site's limits (defaults: docs/SEVERITY.md).
ALTER TABLE sites
    ADD COLUMN validity_irradiance_min_w_m2 double precision NOT NULL DEFAULT 600,
    ADD COLUMN validity_irradiance_marginal_w_m2 double precision NOT NULL DEFAULT 700,
    ADD COLUMN validity_wind_max_m_s double precision NOT NULL DEFAULT 7.8,
    ADD COLUMN validity_wind_marginal_m_s double precision NOT NULL DEFAULT 4,
    ADD COLUMN validity_cloud_max_okta smallint NOT NULL DEFAULT 2;

-- A defect's capture validity: the best of the flights that saw it ('invalid': seen only in
-- invalid flights).
ALTER TABLE defects
    ADD COLUMN capture_validity text NOT NULL DEFAULT 'unknown'
        CHECK (capture_validity IN ('valid', 'marginal', 'invalid', 'unknown'));
