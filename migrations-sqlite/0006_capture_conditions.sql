-- Capture conditions and validity; as migrations/0013_capture_conditions.sql for PostGIS.
-- A flight is a UAV's: the table is rebuilt keyed by (site, UAV, flight), its rows
-- re-derived from the stored reports.
CREATE TABLE flights_by_uav (
    site_id         TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    flight_id       TEXT NOT NULL,
    uav_id          TEXT NOT NULL,
    first_report_at INTEGER NOT NULL,
    last_report_at  INTEGER NOT NULL,
    reports         INTEGER NOT NULL DEFAULT 0,
    detections      INTEGER NOT NULL DEFAULT 0,
    min_lat REAL, min_lon REAL, max_lat REAL, max_lon REAL,
    conditions_reported  TEXT,
    conditions_posted    TEXT,
    conditions_posted_at INTEGER,
    conditions_posted_by TEXT,
    flight_hash          INTEGER,
    validity             TEXT NOT NULL DEFAULT 'unknown'
        CHECK (validity IN ('valid', 'marginal', 'invalid', 'unknown')),
    PRIMARY KEY (site_id, uav_id, flight_id)
) STRICT;
INSERT INTO flights_by_uav (site_id, flight_id, uav_id, first_report_at, last_report_at, reports, detections,
    min_lat, min_lon, max_lat, max_lon)
SELECT r.site_id, r.flight_id, r.uav_id, min(r.ts_utc), max(r.ts_utc), count(*), sum(r.detections),
    (SELECT min(o.lat) FROM reports q JOIN observations o ON o.site_id = q.site_id AND o.uav_id = q.uav_id AND o.report_id = q.report_id
        WHERE q.site_id = r.site_id AND q.uav_id = r.uav_id AND q.flight_id = r.flight_id),
    (SELECT min(o.lon) FROM reports q JOIN observations o ON o.site_id = q.site_id AND o.uav_id = q.uav_id AND o.report_id = q.report_id
        WHERE q.site_id = r.site_id AND q.uav_id = r.uav_id AND q.flight_id = r.flight_id),
    (SELECT max(o.lat) FROM reports q JOIN observations o ON o.site_id = q.site_id AND o.uav_id = q.uav_id AND o.report_id = q.report_id
        WHERE q.site_id = r.site_id AND q.uav_id = r.uav_id AND q.flight_id = r.flight_id),
    (SELECT max(o.lon) FROM reports q JOIN observations o ON o.site_id = q.site_id AND o.uav_id = q.uav_id AND o.report_id = q.report_id
        WHERE q.site_id = r.site_id AND q.uav_id = r.uav_id AND q.flight_id = r.flight_id)
FROM reports r
WHERE r.flight_id IS NOT NULL
GROUP BY r.site_id, r.uav_id, r.flight_id;
DROP TABLE flights;
ALTER TABLE flights_by_uav RENAME TO flights;
CREATE INDEX flights_graded ON flights (site_id, flight_hash) WHERE validity <> 'unknown';

ALTER TABLE sites ADD COLUMN validity_irradiance_min_w_m2 REAL NOT NULL DEFAULT 600;
ALTER TABLE sites ADD COLUMN validity_irradiance_marginal_w_m2 REAL NOT NULL DEFAULT 700;
ALTER TABLE sites ADD COLUMN validity_wind_max_m_s REAL NOT NULL DEFAULT 7.8;
ALTER TABLE sites ADD COLUMN validity_wind_marginal_m_s REAL NOT NULL DEFAULT 4;
ALTER TABLE sites ADD COLUMN validity_cloud_max_okta INTEGER NOT NULL DEFAULT 2;

ALTER TABLE defects ADD COLUMN capture_validity TEXT NOT NULL DEFAULT 'unknown'
    CHECK (capture_validity IN ('valid', 'marginal', 'invalid', 'unknown'));
