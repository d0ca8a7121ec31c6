-- pvfleet's embedded schema: the PostGIS schema (migrations/) in SQLite terms, for one
-- machine without a database server. Same tables, keys and checks; the differences:
--   * times are INTEGER microseconds since the Unix epoch (UTC), so they order and compare
--     as numbers;
--   * points are `lat`/`lon` REAL columns and polygons WKT text (`POLYGON((lon lat,…))`),
--     with each polygon's bounding box in columns for the map's extent and filters;
--   * lists (a token's sites) and JSON documents are TEXT holding JSON;
--   * there is no advisory lock: a report's transaction is BEGIN IMMEDIATE, which holds
--     the database's single write lock from its first statement.
-- STRICT tables: a value of the wrong type is an error, not silently stored.

CREATE TABLE sites (
    site_id           TEXT PRIMARY KEY,
    name              TEXT NOT NULL,
    boundary          TEXT,
    eps_m             REAL NOT NULL DEFAULT 1.0 CHECK (eps_m >= 0.01 AND eps_m <= 100000),
    min_pts           INTEGER NOT NULL DEFAULT 2 CHECK (min_pts >= 1),
    consolidation_seq INTEGER NOT NULL DEFAULT 0,
    observation_count INTEGER NOT NULL DEFAULT 0,
    alarm_seq         INTEGER NOT NULL DEFAULT 0,
    created_at        INTEGER NOT NULL,
    consolidation     TEXT NOT NULL DEFAULT 'plain' CHECK (consolidation IN ('plain', 'module_aware')),
    layout_version    INTEGER NOT NULL DEFAULT 0,
    coa2_delta_t_k    REAL NOT NULL DEFAULT 10.0,
    coa3_delta_t_k    REAL NOT NULL DEFAULT 40.0,
    module_power_w    REAL NOT NULL DEFAULT 400.0,
    CHECK (coa2_delta_t_k > 0 AND coa3_delta_t_k > coa2_delta_t_k AND coa3_delta_t_k <= 500),
    CHECK (module_power_w > 0 AND module_power_w <= 5000)
) STRICT;

CREATE TABLE uavs (
    site_id    TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    uav_id     TEXT NOT NULL,
    model      TEXT,
    created_at INTEGER NOT NULL,
    PRIMARY KEY (site_id, uav_id)
) STRICT;

CREATE TABLE tokens (
    token_id    TEXT PRIMARY KEY,
    secret_hash BLOB NOT NULL,
    role        TEXT NOT NULL CHECK (role IN ('ingest', 'viewer', 'operator', 'scada', 'admin')),
    uav_id      TEXT,
    site_ids    TEXT NOT NULL DEFAULT '[]',
    label       TEXT,
    created_at  INTEGER NOT NULL,
    expires_at  INTEGER,
    revoked_at  INTEGER,
    CHECK ((role = 'ingest') = (uav_id IS NOT NULL))
) STRICT;

CREATE TABLE flights (
    site_id         TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    flight_id       TEXT NOT NULL,
    uav_id          TEXT NOT NULL,
    first_report_at INTEGER NOT NULL,
    last_report_at  INTEGER NOT NULL,
    reports         INTEGER NOT NULL DEFAULT 0,
    detections      INTEGER NOT NULL DEFAULT 0,
    min_lat REAL, min_lon REAL, max_lat REAL, max_lon REAL,
    PRIMARY KEY (site_id, flight_id)
) STRICT;

CREATE TABLE reports (
    site_id           TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    uav_id            TEXT NOT NULL,
    report_id         TEXT NOT NULL,
    body_sha256       BLOB NOT NULL,
    raw               BLOB NOT NULL,
    transport         TEXT NOT NULL CHECK (transport IN ('http', 'mqtt', 'cli')),
    received_at       INTEGER NOT NULL,
    byte_size         INTEGER NOT NULL,
    flight_id         TEXT,
    ts_utc            INTEGER NOT NULL,
    detections        INTEGER NOT NULL,
    consolidation_seq INTEGER NOT NULL,
    result            TEXT NOT NULL,
    PRIMARY KEY (site_id, uav_id, report_id),
    UNIQUE (site_id, consolidation_seq)
) STRICT;
CREATE INDEX reports_by_uav ON reports (uav_id, report_id);
CREATE INDEX reports_flight ON reports (site_id, flight_id) WHERE flight_id IS NOT NULL;

CREATE TABLE observations (
    site_id           TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    obs_seq           INTEGER NOT NULL,
    consolidation_seq INTEGER NOT NULL,
    uav_id            TEXT NOT NULL,
    report_id         TEXT NOT NULL,
    report_key        TEXT NOT NULL,
    flight_id         TEXT,
    detection_id      TEXT NOT NULL,
    class             TEXT NOT NULL,
    label             TEXT NOT NULL,
    conf              REAL NOT NULL,
    temp_c            REAL,
    lat               REAL NOT NULL,
    lon               REAL NOT NULL,
    polygon           TEXT NOT NULL,
    media             TEXT,
    captured_at       INTEGER NOT NULL,
    defect_id         TEXT NOT NULL,
    module_idx        INTEGER,
    delta_t_k         REAL,
    PRIMARY KEY (site_id, obs_seq)
) STRICT;
CREATE INDEX observations_defect ON observations (site_id, defect_id);
CREATE INDEX observations_report ON observations (site_id, uav_id, report_id);

CREATE TABLE defects (
    site_id             TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    defect_id           TEXT NOT NULL,
    class               TEXT NOT NULL,
    label               TEXT NOT NULL,
    class_histogram     TEXT NOT NULL,
    conf_max            REAL NOT NULL,
    conf_mean           REAL NOT NULL,
    temp_peak_c         REAL,
    delta_t_k           REAL,
    lat                 REAL NOT NULL,
    lon                 REAL NOT NULL,
    polygon             TEXT NOT NULL,
    min_lat REAL NOT NULL, min_lon REAL NOT NULL, max_lat REAL NOT NULL, max_lon REAL NOT NULL,
    area_m2             REAL NOT NULL,
    observation_count   INTEGER NOT NULL,
    flight_count        INTEGER NOT NULL,
    uav_count           INTEGER NOT NULL,
    first_seen          INTEGER NOT NULL,
    last_seen           INTEGER NOT NULL,
    coa                 INTEGER NOT NULL CHECK (coa BETWEEN 1 AND 3),
    power_loss_fraction REAL NOT NULL,
    media               TEXT,
    acc                 BLOB,
    status              TEXT NOT NULL DEFAULT 'open'
                        CHECK (status IN ('open', 'acknowledged', 'dispatched', 'resolved', 'false_positive')),
    merged_into         TEXT,
    created_at          INTEGER NOT NULL,
    updated_at          INTEGER NOT NULL,
    PRIMARY KEY (site_id, defect_id)
) STRICT;
CREATE INDEX defects_live ON defects (site_id, last_seen, defect_id) WHERE merged_into IS NULL;
CREATE INDEX defects_merged_into ON defects (site_id, merged_into) WHERE merged_into IS NOT NULL;
CREATE INDEX defects_by_id ON defects (defect_id);

CREATE TABLE defect_merges (
    site_id     TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    from_defect TEXT NOT NULL,
    into_defect TEXT NOT NULL,
    merged_at   INTEGER NOT NULL,
    reason      TEXT NOT NULL,
    report_id   TEXT,
    PRIMARY KEY (site_id, from_defect)
) STRICT;

CREATE TABLE alarm_journal (
    site_id   TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    seq       INTEGER NOT NULL,
    event     TEXT NOT NULL CHECK (event IN ('raised', 'updated', 'escalated', 'cleared', 'merged')),
    defect_id TEXT NOT NULL,
    at        INTEGER NOT NULL,
    payload   TEXT NOT NULL,
    PRIMARY KEY (site_id, seq)
) STRICT;

CREATE TABLE rejected_reports (
    rejected_id INTEGER PRIMARY KEY AUTOINCREMENT,
    site_id     TEXT NOT NULL DEFAULT '',
    uav_id      TEXT,
    transport   TEXT NOT NULL CHECK (transport IN ('http', 'mqtt', 'cli')),
    received_at INTEGER NOT NULL,
    raw         BLOB NOT NULL,
    reason      TEXT NOT NULL,
    problems    TEXT NOT NULL
) STRICT;

CREATE TABLE site_modules (
    site_id    TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    module_idx INTEGER NOT NULL,
    module_id  TEXT NOT NULL,
    footprint  TEXT NOT NULL,
    min_lat REAL NOT NULL, min_lon REAL NOT NULL, max_lat REAL NOT NULL, max_lon REAL NOT NULL,
    PRIMARY KEY (site_id, module_idx),
    UNIQUE (site_id, module_id)
) STRICT;

CREATE TABLE defect_status_changes (
    site_id     TEXT NOT NULL REFERENCES sites ON DELETE CASCADE,
    defect_id   TEXT NOT NULL,
    change_seq  INTEGER NOT NULL,
    at          INTEGER NOT NULL,
    actor       TEXT NOT NULL,
    token_id    TEXT,
    from_status TEXT NOT NULL,
    to_status   TEXT NOT NULL,
    comment     TEXT,
    report_id   TEXT,
    PRIMARY KEY (site_id, defect_id, change_seq)
) STRICT;
