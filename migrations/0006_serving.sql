-- Serving the O&M side: the operator workflow's audit trail, per-site severity thresholds
-- and rated module power, ΔT on observations and defects, and the list's sort indexes.

-- Every status change of a defect: who, when, from, to, why. Automatic changes (a resolved
-- defect observed again) name the actor `pvfleet`.
CREATE TABLE defect_status_changes (
    site_id     text NOT NULL REFERENCES sites ON DELETE CASCADE,
    defect_id   text NOT NULL,
    change_seq  bigint NOT NULL,
    at          timestamptz NOT NULL DEFAULT now(),
    actor       text NOT NULL,
    token_id    text,
    from_status text NOT NULL,
    to_status   text NOT NULL,
    comment     text,
    report_id   text,
    PRIMARY KEY (site_id, defect_id, change_seq)
);

-- IEC TS 62446-3 class of abnormality from ΔT (docs/SEVERITY.md): at or above
-- coa2_delta_t_k a thermal abnormality (CoA 2), at or above coa3_delta_t_k safety-relevant
-- (CoA 3); below, no abnormality (CoA 1). Rated module power for estimated affected kW.
ALTER TABLE sites
    ADD COLUMN coa2_delta_t_k double precision NOT NULL DEFAULT 10.0,
    ADD COLUMN coa3_delta_t_k double precision NOT NULL DEFAULT 40.0,
    ADD COLUMN module_power_w double precision NOT NULL DEFAULT 400.0,
    ADD CONSTRAINT sites_delta_t_order CHECK (coa2_delta_t_k > 0 AND coa3_delta_t_k > coa2_delta_t_k AND coa3_delta_t_k <= 500),
    ADD CONSTRAINT sites_module_power CHECK (module_power_w > 0 AND module_power_w <= 5000);

-- ΔT of a sighting: peak over the module's reference temperature, normalised to
-- 1000 W/m² when the report carried irradiance. NULL when the report gave no reference.
ALTER TABLE observations ADD COLUMN delta_t_k double precision;
-- The defect's ΔT: the highest of its sightings.
ALTER TABLE defects ADD COLUMN delta_t_k double precision;

-- The list's default order (newest first) and its cursor seek. Other orders sort the
-- filtered rows: every index on defects or observations is paid by every ingest.
DROP INDEX defects_live;
CREATE INDEX defects_live ON defects (site_id, last_seen, defect_id) WHERE merged_into IS NULL;
-- Resolved defects, found again when a report re-observes them.
CREATE INDEX defects_resolved ON defects (site_id, defect_id) WHERE status = 'resolved';
-- A flight's reports (its observations follow through observations_report), for the
-- list's flight filter and the flight view.
CREATE INDEX reports_flight ON reports (site_id, flight_id) WHERE flight_id IS NOT NULL;
-- A flight's coverage, kept as its reports arrive: the box around its sightings.
ALTER TABLE flights
    ADD COLUMN min_lat double precision, ADD COLUMN min_lon double precision,
    ADD COLUMN max_lat double precision, ADD COLUMN max_lon double precision;
