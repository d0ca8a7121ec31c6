-- pvfleet schema v1. Every table carries site_id (first in its key) so that the schema can be
-- distributed by site with Citus; `tokens` is global (a Citus reference table).
CREATE EXTENSION IF NOT EXISTS postgis;

CREATE TABLE sites (
    site_id           text PRIMARY KEY,
    name              text NOT NULL,
    boundary          geography(Polygon, 4326),
    eps_m             double precision NOT NULL DEFAULT 1.0 CHECK (eps_m >= 0.01 AND eps_m <= 100000),
    min_pts           integer NOT NULL DEFAULT 2 CHECK (min_pts >= 1),
    -- Reports consolidated so far: the order the fleet clustering replays them in.
    consolidation_seq bigint NOT NULL DEFAULT 0,
    -- Observations held so far (the next observation's obs_seq).
    observation_count bigint NOT NULL DEFAULT 0,
    -- Last alarm-journal sequence number handed out.
    alarm_seq         bigint NOT NULL DEFAULT 0,
    created_at        timestamptz NOT NULL DEFAULT now()
);

-- A UAV registered on a site: only registered UAVs may report on it.
CREATE TABLE uavs (
    site_id    text NOT NULL REFERENCES sites ON DELETE CASCADE,
    uav_id     text NOT NULL,
    model      text,
    created_at timestamptz NOT NULL DEFAULT now(),
    PRIMARY KEY (site_id, uav_id)
);

-- Bearer tokens: `pvf_<token_id>_<secret>`; only the SHA-256 of the secret is stored.
CREATE TABLE tokens (
    token_id    text PRIMARY KEY,
    secret_hash bytea NOT NULL,
    role        text NOT NULL CHECK (role IN ('ingest', 'viewer', 'operator', 'scada', 'admin')),
    uav_id      text,
    site_ids    text[] NOT NULL DEFAULT '{}',
    label       text,
    created_at  timestamptz NOT NULL DEFAULT now(),
    expires_at  timestamptz,
    revoked_at  timestamptz,
    CHECK ((role = 'ingest') = (uav_id IS NOT NULL))
);

CREATE TABLE flights (
    site_id         text NOT NULL REFERENCES sites ON DELETE CASCADE,
    flight_id       text NOT NULL,
    uav_id          text NOT NULL,
    first_report_at timestamptz NOT NULL,
    last_report_at  timestamptz NOT NULL,
    reports         integer NOT NULL DEFAULT 0,
    detections      integer NOT NULL DEFAULT 0,
    PRIMARY KEY (site_id, flight_id)
);

-- Accepted reports, raw as received; the idempotency key is (site, uav, report_id).
CREATE TABLE reports (
    site_id           text NOT NULL REFERENCES sites ON DELETE CASCADE,
    uav_id            text NOT NULL,
    report_id         text NOT NULL,
    body_sha256       bytea NOT NULL,
    raw               bytea NOT NULL,
    transport         text NOT NULL CHECK (transport IN ('http', 'mqtt', 'cli')),
    received_at       timestamptz NOT NULL DEFAULT now(),
    byte_size         integer NOT NULL,
    flight_id         text,
    ts_utc            timestamptz NOT NULL,
    detections        integer NOT NULL,
    consolidation_seq bigint NOT NULL,
    -- The answer given when it was stored, returned again on a replay.
    result            jsonb NOT NULL,
    PRIMARY KEY (site_id, uav_id, report_id),
    UNIQUE (site_id, consolidation_seq)
);
CREATE INDEX reports_by_uav ON reports (uav_id, report_id);

-- One row per detection.
CREATE TABLE observations (
    site_id           text NOT NULL REFERENCES sites ON DELETE CASCADE,
    obs_seq           bigint NOT NULL,
    consolidation_seq bigint NOT NULL,
    uav_id            text NOT NULL,
    report_id         text NOT NULL,
    report_key        text NOT NULL,
    flight_id         text,
    detection_id      text NOT NULL,
    class             text NOT NULL,
    label             text NOT NULL,
    conf              double precision NOT NULL,
    temp_c            double precision,
    centroid          geography(Point, 4326) NOT NULL,
    polygon           geography(Polygon, 4326) NOT NULL,
    media             jsonb,
    captured_at       timestamptz NOT NULL,
    defect_id         text NOT NULL,
    PRIMARY KEY (site_id, obs_seq)
);
CREATE INDEX observations_centroid ON observations USING gist (centroid);
CREATE INDEX observations_defect ON observations (site_id, defect_id);
CREATE INDEX observations_report ON observations (site_id, uav_id, report_id);

CREATE TABLE defects (
    site_id             text NOT NULL REFERENCES sites ON DELETE CASCADE,
    defect_id           text NOT NULL,
    class               text NOT NULL,
    label               text NOT NULL,
    class_histogram     jsonb NOT NULL,
    conf_max            double precision NOT NULL,
    conf_mean           double precision NOT NULL,
    temp_peak_c         double precision,
    centroid            geography(Point, 4326) NOT NULL,
    polygon             geography(Polygon, 4326) NOT NULL,
    area_m2             double precision NOT NULL,
    observation_count   integer NOT NULL,
    flight_count        integer NOT NULL,
    uav_count           integer NOT NULL,
    first_seen          timestamptz NOT NULL,
    last_seen           timestamptz NOT NULL,
    coa                 smallint NOT NULL CHECK (coa BETWEEN 1 AND 3),
    power_loss_fraction double precision NOT NULL,
    media               jsonb,
    status              text NOT NULL DEFAULT 'open'
                        CHECK (status IN ('open', 'acknowledged', 'dispatched', 'resolved', 'false_positive')),
    -- Set when this defect was merged into an older one; the row stays for redirects.
    merged_into         text,
    created_at          timestamptz NOT NULL DEFAULT now(),
    updated_at          timestamptz NOT NULL DEFAULT now(),
    PRIMARY KEY (site_id, defect_id)
);
CREATE INDEX defects_centroid ON defects USING gist (centroid);
CREATE INDEX defects_live ON defects (site_id, last_seen) WHERE merged_into IS NULL;

CREATE TABLE defect_merges (
    site_id     text NOT NULL REFERENCES sites ON DELETE CASCADE,
    from_defect text NOT NULL,
    into_defect text NOT NULL,
    merged_at   timestamptz NOT NULL DEFAULT now(),
    reason      text NOT NULL,
    report_id   text,
    PRIMARY KEY (site_id, from_defect)
);

-- Alarm events with a strictly increasing sequence per site (sites.alarm_seq).
CREATE TABLE alarm_journal (
    site_id   text NOT NULL REFERENCES sites ON DELETE CASCADE,
    seq       bigint NOT NULL,
    event     text NOT NULL CHECK (event IN ('raised', 'updated', 'escalated', 'cleared', 'merged')),
    defect_id text NOT NULL,
    at        timestamptz NOT NULL DEFAULT now(),
    payload   jsonb NOT NULL,
    PRIMARY KEY (site_id, seq)
);

-- Reports refused after authentication: kept for diagnosis, never consolidated.
CREATE TABLE rejected_reports (
    rejected_id bigserial,
    site_id     text NOT NULL DEFAULT '',
    uav_id      text,
    transport   text NOT NULL CHECK (transport IN ('http', 'mqtt', 'cli')),
    received_at timestamptz NOT NULL DEFAULT now(),
    raw         bytea NOT NULL,
    reason      text NOT NULL,
    problems    jsonb NOT NULL,
    PRIMARY KEY (site_id, rejected_id)
);
