//! The embedded store: one SQLite file (WAL, `synchronous = FULL`: a committed report
//! survives a crash or power cut), the same behaviour as PostGIS behind the same
//! [`Store`] / [`SiteTx`] interface, proven by one conformance suite run against both.
//!
//! Schema in `migrations-sqlite/` (its header lists the differences). Geometry is computed
//! in Rust: centroids as `lat`/`lon` columns, polygons as WKT with their bounding box in
//! columns; JSON documents the API serves are built here, not in SQL. Lists are passed as
//! one JSON array parameter and read with `json_each`, so no statement has a variable
//! number of parameters. A write transaction is `BEGIN IMMEDIATE`: it takes the database's
//! one write lock up front, which serialises consolidation as PostGIS's advisory lock does.

use super::backend::{GradeRow, SiteTx, StatusChange, Store};
use super::defects::{
    page_of, probe_query, severity_name, status_event, DefectPage, DefectQuery, KeyType, KeyValue,
    StatusOutcome,
};
use super::reports::{
    parse_polygon_wkt, polygon_wkt, CoverageRow, EvidenceRow, LockedSite, NewObservation, Precheck,
    ReplayRow, StoredReport,
};
use super::sites::{evidence_counts, AlarmEvent, ScadaSummary};
use super::{Doing, Site, StoreError, TokenInfo, TokenRow};
use crate::auth::{Principal, Role};
use chrono::{DateTime, Utc};
use pvfleet_core::export::svg::MapBounds;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::journal::JournalEvent;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::merge::{media_from_value, DefectAccumulator, DefectSummary, Observation};
use pvfleet_core::neighbourhood::Probe;
use pvfleet_core::taxonomy::{ClassOfAbnormality, DefectClass, SeverityThresholds};
use serde_json::{json, Map, Value};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePool, SqlitePoolOptions,
    SqliteRow, SqliteSynchronous,
};
use sqlx::{QueryBuilder, Row, Sqlite};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::str::FromStr;
use std::time::Duration;
use tokio::sync::mpsc::Sender;

/// Rows per multi-row `INSERT` (SQLite allows 32,766 parameters per statement).
const ROWS_PER_INSERT: usize = 500;

/// Microseconds since the epoch: how times are stored.
fn us(t: DateTime<Utc>) -> i64 {
    t.timestamp_micros()
}

/// A stored time back.
fn time(v: i64) -> DateTime<Utc> {
    DateTime::from_timestamp_micros(v).unwrap_or_default()
}

/// A stored time as the API writes times (RFC 3339, `+00:00`, as PostgreSQL's JSON does).
fn time_json(v: Option<i64>) -> Value {
    v.map_or(Value::Null, |v| {
        json!(time(v).to_rfc3339_opts(chrono::SecondsFormat::AutoSi, false))
    })
}

fn now_us() -> i64 {
    us(Utc::now())
}

/// A JSON text column as a value (`NULL` and unreadable text as null).
fn json_col(v: Option<String>) -> Value {
    v.and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(Value::Null)
}

/// A list as the one JSON parameter `json_each` reads.
fn json_list<T: serde::Serialize>(items: &[T]) -> String {
    serde_json::to_string(items).expect("lists of plain values serialise")
}

/// `POLYGON((lon lat, …))` of an open ring (closed in the text).
fn wkt(ring: &[LatLon]) -> String {
    polygon_wkt(ring)
        .trim_start_matches("SRID=4326;")
        .to_string()
}

/// The ring's box: `[min_lat, min_lon, max_lat, max_lon]`.
fn ring_box(ring: &[LatLon]) -> [f64; 4] {
    ring.iter().fold(
        [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ],
        |b, p| {
            [
                b[0].min(p.lat_deg),
                b[1].min(p.lon_deg),
                b[2].max(p.lat_deg),
                b[3].max(p.lon_deg),
            ]
        },
    )
}

/// An open ring as a GeoJSON polygon (closed, `[lon, lat]`).
fn geojson_polygon(ring: &[LatLon]) -> Value {
    let pts: Vec<Value> = ring
        .iter()
        .chain(ring.first())
        .map(|p| json!([p.lon_deg, p.lat_deg]))
        .collect();
    json!({"type": "Polygon", "coordinates": [pts]})
}

/// The embedded store.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    pool: SqlitePool,
}

/// The file a `sqlite:` URL names (`sqlite://data/pvfleet.db`, `sqlite:///abs/x.db`).
fn file_of(url: &str) -> Option<std::path::PathBuf> {
    let rest = url
        .strip_prefix("sqlite://")
        .or(url.strip_prefix("sqlite:"))?;
    let path = rest.split('?').next().unwrap_or("");
    (!path.is_empty() && path != ":memory:").then(|| std::path::PathBuf::from(path))
}

/// Makes the database file readable by its owner only (0600): it holds token hashes, the
/// plant's layout and every report. SQLite gives its `-wal` and `-shm` files the database
/// file's permissions, so they follow. A file made before with wider permissions is
/// narrowed.
fn private_file(file: &std::path::Path) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        match std::fs::metadata(file) {
            Ok(m) if m.permissions().mode() & 0o077 != 0 => {
                tracing::warn!(file = %file.display(), "the database file was readable by others: now 0600");
                std::fs::set_permissions(file, std::fs::Permissions::from_mode(0o600))?;
            }
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                std::fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .mode(0o600)
                    .open(file)?;
            }
            Err(e) => return Err(e),
        }
    }
    #[cfg(not(unix))]
    let _ = file;
    Ok(())
}

impl SqliteStore {
    /// Opens (creating when missing, with its directory) the database file of `url`.
    pub async fn connect(url: &str, max_connections: u32) -> Result<SqliteStore, StoreError> {
        let connect_error = |source| StoreError::Connect {
            url: url.to_string(),
            source,
        };
        if let Some(dir) = file_of(url).as_deref().and_then(|f| f.parent()) {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| connect_error(sqlx::Error::Io(e)))?;
            }
        }
        if let Some(file) = file_of(url) {
            private_file(&file).map_err(|e| connect_error(sqlx::Error::Io(e)))?;
        }
        let options = SqliteConnectOptions::from_str(url)
            .map_err(connect_error)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a commit is on disk before the report is acknowledged.
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(30));
        let pool = SqlitePoolOptions::new()
            .max_connections(max_connections.max(2))
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options)
            .await
            .map_err(connect_error)?;
        Ok(SqliteStore { pool })
    }

    /// The pool.
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    async fn begin_immediate(&self) -> Result<LiteTx, StoreError> {
        Ok(LiteTx {
            tx: self
                .pool
                .begin_with("BEGIN IMMEDIATE")
                .await
                .doing("starting a transaction")?,
            now: now_us(),
        })
    }
}

/// Defect columns every defect reader selects, in the order [`defect_json`] and
/// [`defect_summary`] read them.
const DEFECT_COLUMNS: &str = "d.defect_id, d.site_id, d.class, d.label, d.class_histogram, d.coa, d.conf_max,
    d.conf_mean, d.temp_peak_c, d.delta_t_k, d.lat, d.lon, d.area_m2, d.power_loss_fraction, d.observation_count,
    d.flight_count, d.uav_count, d.first_seen, d.last_seen, d.status, d.media, d.updated_at, d.polygon,
    d.evidence_state, d.p_real, max(d.flights_covering, d.flight_count)";

/// Columns after [`DEFECT_COLUMNS`] start here.
const AFTER_DEFECT: usize = 26;

/// A defect row as the API's JSON (the same fields as PostGIS's `DEFECT_JSON`).
fn defect_json(r: &SqliteRow) -> Value {
    let coa: i64 = r.get(5);
    json!({
        "defect_id": r.get::<String, _>(0), "site_id": r.get::<String, _>(1),
        "class": r.get::<String, _>(2), "label": r.get::<String, _>(3),
        "class_histogram": json_col(r.get(4)),
        "severity": severity_name(coa as i16), "coa": coa,
        "conf_max": r.get::<f64, _>(6), "conf_mean": r.get::<f64, _>(7),
        "temp_peak_c": r.get::<Option<f64>, _>(8), "delta_t_k": r.get::<Option<f64>, _>(9),
        "centroid_wgs84": [r.get::<f64, _>(10), r.get::<f64, _>(11)],
        "area_m2": r.get::<f64, _>(12), "power_loss_fraction": r.get::<f64, _>(13),
        "observations": r.get::<i64, _>(14), "flights": r.get::<i64, _>(15), "uavs": r.get::<i64, _>(16),
        "first_seen": time_json(r.get(17)), "last_seen": time_json(r.get(18)),
        "status": r.get::<String, _>(19), "media": json_col(r.get(20)),
        "evidence": {"state": r.get::<String, _>(23), "p_real": r.get::<Option<f64>, _>(24),
                     "flights_seen": r.get::<i64, _>(15), "flights_covering": r.get::<i64, _>(25)},
        "updated_at": time_json(r.get(21)),
    })
}

/// A defect row as a summary, with `status` and `site_id` attributes (for the exports).
fn defect_summary(r: &SqliteRow) -> DefectSummary {
    let hist: BTreeMap<String, u32> = r
        .get::<Option<String>, _>(4)
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_default();
    let coa: i64 = r.get(5);
    let media = json_col(r.get(20));
    let count = |i: usize| r.get::<i64, _>(i).max(0) as u32;
    DefectSummary {
        id: r.get(0),
        class: DefectClass::from_label(&r.get::<String, _>(2)),
        label: r.get(3),
        class_histogram: hist
            .into_iter()
            .map(|(k, v)| (DefectClass::from_label(&k), v))
            .collect(),
        conf_max: r.get(6),
        conf_mean: r.get(7),
        temp_peak_c: r.get(8),
        delta_t_k: r.get(9),
        centroid: LatLon::new(r.get(10), r.get(11)),
        polygon: parse_polygon_wkt(&r.get::<String, _>(22)),
        area_m2: r.get(12),
        observation_count: count(14),
        flight_count: count(15),
        uav_count: count(16),
        first_seen: time(r.get(17)),
        last_seen: time(r.get(18)),
        coa: ClassOfAbnormality::try_from(coa as u8)
            .unwrap_or(ClassOfAbnormality::ThermalAbnormality),
        power_loss_fraction: r.get(13),
        media: (!media.is_null()).then(|| media_from_value(media)),
        frames: Default::default(),
        attributes: super::defects::evidence_attributes(
            r.get(19),
            r.get(1),
            r.get(23),
            r.get(24),
            count(15),
            count(25),
        ),
    }
}

/// The list's SQL (the PostGIS builder's twin): `DEFECT_COLUMNS`, the sort values, the
/// filters, the cursor seek, the order and the limit.
fn build_list(site_id: &str, q: &DefectQuery) -> QueryBuilder<Sqlite> {
    let cols = q.sort.sqlite_columns();
    let mut b = QueryBuilder::new("SELECT ");
    b.push(DEFECT_COLUMNS);
    for (col, _) in cols {
        b.push(", ").push(*col);
    }
    b.push(" FROM defects d WHERE d.site_id = ")
        .push_bind(site_id.to_string());
    b.push(" AND d.merged_into IS NULL");
    if let Some([w, s, e, n]) = q.bbox {
        b.push(" AND d.lat BETWEEN ")
            .push_bind(s)
            .push(" AND ")
            .push_bind(n);
        if w <= e {
            b.push(" AND d.lon BETWEEN ")
                .push_bind(w)
                .push(" AND ")
                .push_bind(e);
        } else {
            b.push(" AND (d.lon >= ")
                .push_bind(w)
                .push(" OR d.lon <= ")
                .push_bind(e)
                .push(")");
        }
    }
    if !q.classes.is_empty() {
        let names: Vec<&str> = q.classes.iter().map(|c| c.name()).collect();
        b.push(" AND d.class IN (SELECT value FROM json_each(")
            .push_bind(json_list(&names))
            .push("))");
    }
    if !q.coas.is_empty() {
        let coas: Vec<u8> = q.coas.iter().map(|c| c.number()).collect();
        b.push(" AND d.coa IN (SELECT value FROM json_each(")
            .push_bind(json_list(&coas))
            .push("))");
    }
    if !q.statuses.is_empty() {
        b.push(" AND d.status IN (SELECT value FROM json_each(")
            .push_bind(json_list(&q.statuses))
            .push("))");
    }
    if !q.evidence.is_empty() {
        let names: Vec<&str> = q.evidence.iter().map(|e| e.name()).collect();
        b.push(" AND d.evidence_state IN (SELECT value FROM json_each(")
            .push_bind(json_list(&names))
            .push("))");
    }
    if let Some(c) = q.min_conf {
        b.push(" AND d.conf_max >= ").push_bind(c);
    }
    for (col, op, t) in [
        ("d.first_seen", ">=", q.first_seen_after),
        ("d.first_seen", "<=", q.first_seen_before),
        ("d.last_seen", ">=", q.last_seen_after),
        ("d.last_seen", "<=", q.last_seen_before),
    ] {
        if let Some(t) = t {
            b.push(format!(" AND {col} {op} ")).push_bind(us(t));
        }
    }
    if let Some(f) = &q.flight {
        b.push(
            " AND d.defect_id IN (SELECT o.defect_id FROM reports r JOIN observations o
              ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
              WHERE r.site_id = ",
        )
        .push_bind(site_id.to_string())
        .push(" AND r.flight_id = ")
        .push_bind(f.clone())
        .push(")");
    }
    if let Some(u) = &q.uav {
        b.push(" AND d.defect_id IN (SELECT o.defect_id FROM observations o WHERE o.site_id = ")
            .push_bind(site_id.to_string())
            .push(" AND o.uav_id = ")
            .push_bind(u.clone())
            .push(")");
    }
    if let Some(c) = &q.after {
        b.push(" AND (");
        for (col, _) in cols {
            b.push(*col).push(", ");
        }
        b.push("d.defect_id) ")
            .push(if q.desc { "<" } else { ">" })
            .push(" (");
        for v in &c.values {
            match v {
                KeyValue::Time(t) => b.push_bind(us(*t)),
                KeyValue::Num(x) => b.push_bind(*x),
            };
            b.push(", ");
        }
        b.push_bind(c.defect_id.clone()).push(")");
    }
    let dir = if q.desc { " DESC" } else { " ASC" };
    b.push(" ORDER BY ");
    for (col, _) in cols {
        b.push(*col).push(dir).push(", ");
    }
    b.push("d.defect_id").push(dir);
    if let Some(n) = q.limit {
        b.push(" LIMIT ").push_bind(n);
    }
    b
}

/// Defects that still need work (the PostGIS store's `OPEN`).
/// Defects needing work: live, not closed by an operator, and not `transient` (glare, a
/// shadow: looked at again and not re-seen).
const OPEN: &str = "d.merged_into IS NULL AND d.status IN ('open', 'acknowledged', 'dispatched')
    AND d.evidence_state <> 'transient'";

/// Counts `(key, n)` of a grouping query as a JSON object.
async fn counts(
    pool: &SqlitePool,
    sql: &'static str,
    site_id: &str,
) -> Result<Map<String, Value>, StoreError> {
    let rows = sqlx::query(sql)
        .bind(site_id)
        .fetch_all(pool)
        .await
        .doing("counting a site's defects")?;
    Ok(rows
        .iter()
        .map(|r| (r.get::<String, _>(0), json!(r.get::<i64, _>(1))))
        .collect())
}

/// Round to `digits` decimals, as the PostGIS store's `round(…::numeric, digits)`.
fn round_to(x: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (x * k).round() / k
}

impl Store for SqliteStore {
    type Tx = LiteTx;

    fn backend(&self) -> &'static str {
        "sqlite"
    }

    async fn migrate(&self) -> Result<String, StoreError> {
        super::migrations::migrator(super::migrations::SQLITE)
            .run(&self.pool)
            .await?;
        let v: String = sqlx::query_scalar("SELECT sqlite_version()")
            .fetch_one(&self.pool)
            .await
            .doing("reading the SQLite version")?;
        Ok(format!("SQLite {v}"))
    }

    async fn ping(&self) -> bool {
        sqlx::query("SELECT 1").execute(&self.pool).await.is_ok()
    }

    async fn begin(&self) -> Result<LiteTx, StoreError> {
        self.begin_immediate().await
    }

    async fn create_site(
        &self,
        site_id: &str,
        name: &str,
        eps_m: f64,
        min_pts: i32,
    ) -> Result<Site, StoreError> {
        let r = sqlx::query(
            "INSERT INTO sites (site_id, name, eps_m, min_pts, created_at, defect_id_scheme, split)
             VALUES (?1, ?2, ?3, ?4, ?5, 2, 'statistical')
             ON CONFLICT (site_id) DO NOTHING",
        )
        .bind(site_id)
        .bind(name)
        .bind(eps_m)
        .bind(min_pts)
        .bind(now_us())
        .execute(&self.pool)
        .await
        .doing("creating a site")?;
        if r.rows_affected() == 0 {
            return Err(StoreError::Conflict(format!(
                "site {site_id} already exists"
            )));
        }
        self.site(site_id)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("site {site_id}")))
    }

    async fn site(&self, site_id: &str) -> Result<Option<Site>, StoreError> {
        let row = sqlx::query(
            "SELECT site_id, name, eps_m, min_pts, consolidation_seq, observation_count
             FROM sites WHERE site_id = ?1",
        )
        .bind(site_id)
        .fetch_optional(&self.pool)
        .await
        .doing("reading a site")?;
        Ok(row.map(|r| Site {
            site_id: r.get(0),
            name: r.get(1),
            eps_m: r.get(2),
            min_pts: r.get(3),
            consolidation_seq: r.get(4),
            observation_count: r.get(5),
        }))
    }

    async fn register_uav(
        &self,
        site_id: &str,
        uav_id: &str,
        model: Option<&str>,
    ) -> Result<(), StoreError> {
        if self.site(site_id).await?.is_none() {
            return Err(StoreError::NotFound(format!(
                "site {site_id} does not exist"
            )));
        }
        sqlx::query(
            "INSERT INTO uavs (site_id, uav_id, model, created_at) VALUES (?1, ?2, ?3, ?4)
             ON CONFLICT (site_id, uav_id) DO UPDATE SET model = COALESCE(excluded.model, uavs.model)",
        )
        .bind(site_id)
        .bind(uav_id)
        .bind(model)
        .bind(now_us())
        .execute(&self.pool)
        .await
        .doing("registering a UAV")?;
        Ok(())
    }

    async fn insert_token(&self, t: &TokenRow<'_>) -> Result<(), StoreError> {
        for s in t.site_ids {
            if self.site(s).await?.is_none() {
                return Err(StoreError::NotFound(format!("site {s} does not exist")));
            }
        }
        sqlx::query(
            "INSERT INTO tokens (token_id, secret_hash, role, uav_id, site_ids, label, expires_at, created_at)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
        )
        .bind(t.token_id)
        .bind(t.secret_hash)
        .bind(t.role.as_str())
        .bind(t.uav_id)
        .bind(json_list(t.site_ids))
        .bind(t.label)
        .bind(t.expires_at.map(us))
        .bind(now_us())
        .execute(&self.pool)
        .await
        .doing("storing a token")?;
        Ok(())
    }

    async fn authenticate(&self, token: &str) -> Result<Option<Principal>, StoreError> {
        let Some((id, secret)) = crate::auth::split(token) else {
            return Ok(None);
        };
        let row = sqlx::query(
            "SELECT secret_hash, role, uav_id, site_ids,
                    revoked_at IS NULL AND (expires_at IS NULL OR expires_at > ?2)
             FROM tokens WHERE token_id = ?1",
        )
        .bind(id)
        .bind(now_us())
        .fetch_optional(&self.pool)
        .await
        .doing("checking a token")?;
        Ok(super::principal_of(
            id,
            secret,
            row.map(|r| super::StoredToken {
                secret_hash: r.get(0),
                role: r.get(1),
                uav_id: r.get(2),
                site_ids: serde_json::from_str(&r.get::<String, _>(3)).unwrap_or_default(),
                live: r.get(4),
            }),
        ))
    }

    async fn list_tokens(&self) -> Result<Vec<TokenInfo>, StoreError> {
        let rows = sqlx::query(
            "SELECT token_id, role, uav_id, site_ids, label, created_at, expires_at, revoked_at
             FROM tokens ORDER BY created_at DESC, token_id",
        )
        .fetch_all(&self.pool)
        .await
        .doing("listing tokens")?;
        Ok(rows
            .into_iter()
            .filter_map(|r| {
                let role: String = r.get(1);
                let sites: String = r.get(3);
                Some(TokenInfo {
                    token_id: r.get(0),
                    role: Role::parse(&role)?,
                    uav_id: r.get(2),
                    site_ids: serde_json::from_str(&sites).unwrap_or_default(),
                    label: r.get(4),
                    created_at: time(r.get(5)),
                    expires_at: r.get::<Option<i64>, _>(6).map(time),
                    revoked_at: r.get::<Option<i64>, _>(7).map(time),
                })
            })
            .collect())
    }

    async fn revoke_token(&self, token_id: &str) -> Result<(), StoreError> {
        let r = sqlx::query(
            "UPDATE tokens SET revoked_at = COALESCE(revoked_at, ?2) WHERE token_id = ?1",
        )
        .bind(token_id)
        .bind(now_us())
        .execute(&self.pool)
        .await
        .doing("revoking a token")?;
        if r.rows_affected() == 0 {
            return Err(StoreError::NotFound(format!("no token {token_id}")));
        }
        Ok(())
    }

    async fn sites_with_defect_id_scheme_below(
        &self,
        scheme: i16,
    ) -> Result<Vec<String>, StoreError> {
        sqlx::query_scalar("SELECT site_id FROM sites WHERE defect_id_scheme < ?1 ORDER BY site_id")
            .bind(scheme)
            .fetch_all(&self.pool)
            .await
            .doing("looking for sites with legacy defect ids")
    }

    async fn has_tokens(&self) -> Result<bool, StoreError> {
        sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM tokens)")
            .fetch_one(&self.pool)
            .await
            .doing("looking for tokens")
    }

    async fn insert_rejected(
        &self,
        site_id: Option<&str>,
        uav_id: Option<&str>,
        transport: &str,
        raw: &[u8],
        reason: &str,
        problems: &Value,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO rejected_reports (site_id, uav_id, transport, raw, reason, problems, received_at)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        )
        .bind(site_id.unwrap_or(""))
        .bind(uav_id)
        .bind(transport)
        .bind(raw)
        .bind(reason)
        .bind(problems.to_string())
        .bind(now_us())
        .execute(&self.pool)
        .await
        .doing("storing a rejected report")?;
        Ok(())
    }

    async fn prune_rejected(
        &self,
        before: chrono::DateTime<chrono::Utc>,
        keep: i64,
    ) -> Result<u64, StoreError> {
        let old = sqlx::query("DELETE FROM rejected_reports WHERE received_at < ?1")
            .bind(us(before))
            .execute(&self.pool)
            .await
            .doing("forgetting old rejected reports")?
            .rows_affected();
        let over = sqlx::query(
            "DELETE FROM rejected_reports WHERE rejected_id <= (
               SELECT rejected_id FROM rejected_reports ORDER BY rejected_id DESC LIMIT 1 OFFSET ?1)",
        )
        .bind(keep)
        .execute(&self.pool)
        .await
        .doing("capping the rejected reports")?
        .rows_affected();
        Ok(old + over)
    }

    async fn report_status(
        &self,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Vec<(String, DateTime<Utc>, i64)>, StoreError> {
        let rows = sqlx::query(
            "SELECT site_id, received_at, consolidation_seq FROM reports WHERE uav_id = ?1 AND report_id = ?2
             ORDER BY received_at, site_id",
        )
        .bind(uav_id)
        .bind(report_id)
        .fetch_all(&self.pool)
        .await
        .doing("looking up a report")?;
        Ok(rows
            .iter()
            .map(|r| (r.get(0), time(r.get(1)), r.get(2)))
            .collect())
    }

    async fn site_detail(&self, site_id: &str) -> Result<Option<Value>, StoreError> {
        let q = format!(
            "SELECT s.site_id, s.name, s.eps_m, s.min_pts, s.consolidation, s.coa2_delta_t_k, s.coa3_delta_t_k,
                s.module_power_w, s.created_at, s.consolidation_seq, s.observation_count, s.alarm_seq,
                (SELECT count(*) FROM site_modules m WHERE m.site_id = s.site_id),
                (SELECT count(*) FROM uavs u WHERE u.site_id = s.site_id),
                (SELECT count(*) FROM flights f WHERE f.site_id = s.site_id),
                (SELECT max(f.last_report_at) FROM flights f WHERE f.site_id = s.site_id),
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND d.merged_into IS NULL),
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
                COALESCE((SELECT sum(d.power_loss_fraction) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}), 0.0),
                s.split, s.pos_sigma_m
             FROM sites s WHERE s.site_id = ?1"
        );
        let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(site_id)
            .fetch_optional(&self.pool)
            .await
            .doing("reading a site")?
        else {
            return Ok(None);
        };
        let by_status = counts(
            &self.pool,
            "SELECT d.status, count(*) FROM defects d WHERE d.site_id = ?1 AND d.merged_into IS NULL GROUP BY d.status",
            site_id,
        )
        .await?;
        let by_class = counts(
            &self.pool,
            "SELECT d.class, count(*) FROM defects d WHERE d.site_id = ?1
               AND d.merged_into IS NULL AND d.status IN ('open', 'acknowledged', 'dispatched')
               AND d.evidence_state <> 'transient' GROUP BY d.class",
            site_id,
        )
        .await?;
        let by_severity = counts(
            &self.pool,
            "SELECT CASE d.coa WHEN 1 THEN 'none' WHEN 2 THEN 'thermal' ELSE 'safety' END, count(*)
             FROM defects d WHERE d.site_id = ?1
               AND d.merged_into IS NULL AND d.status IN ('open', 'acknowledged', 'dispatched')
               AND d.evidence_state <> 'transient' GROUP BY 1",
            site_id,
        )
        .await?;
        let power_w: f64 = r.get(7);
        let loss: f64 = r.get(18);
        Ok(Some(json!({
            "site_id": r.get::<String, _>(0), "name": r.get::<String, _>(1),
            "settings": {"eps_m": r.get::<f64, _>(2), "min_pts": r.get::<i64, _>(3),
                "consolidation": r.get::<String, _>(4), "split": r.get::<String, _>(19),
                "pos_sigma_m": r.get::<f64, _>(20), "coa2_delta_t_k": r.get::<f64, _>(5),
                "coa3_delta_t_k": r.get::<f64, _>(6), "module_power_w": power_w},
            "created_at": time_json(r.get(8)),
            "reports": r.get::<i64, _>(9), "observations": r.get::<i64, _>(10),
            "last_alarm_seq": r.get::<i64, _>(11),
            "modules": r.get::<i64, _>(12), "uavs": r.get::<i64, _>(13), "flights": r.get::<i64, _>(14),
            "last_report_at": time_json(r.get(15)),
            "defects": r.get::<i64, _>(16), "open_defects": r.get::<i64, _>(17),
            "by_status": by_status, "open_by_class": by_class, "open_by_severity": by_severity,
            "estimated_affected_kw": round_to(loss * power_w / 1000.0, 3),
        })))
    }

    async fn list_sites(&self, only: Option<&[String]>) -> Result<Vec<Value>, StoreError> {
        let q = format!(
            "SELECT s.site_id, s.name, s.consolidation_seq,
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN} AND d.coa = 3)
             FROM sites s WHERE ?1 IS NULL OR s.site_id IN (SELECT value FROM json_each(?1))
             ORDER BY s.site_id"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(only.map(json_list))
            .fetch_all(&self.pool)
            .await
            .doing("listing sites")?;
        Ok(rows
            .iter()
            .map(|r| {
                let id: String = r.get(0);
                json!({"site_id": id, "name": r.get::<String, _>(1), "reports": r.get::<i64, _>(2),
                       "open_defects": r.get::<i64, _>(3), "open_safety_defects": r.get::<i64, _>(4),
                       "url": format!("/api/v1/sites/{id}")})
            })
            .collect())
    }

    async fn flights(&self, site_id: &str, uav: Option<&str>) -> Result<Vec<Value>, StoreError> {
        let rows = sqlx::query(
            "SELECT f.flight_id, f.uav_id, f.first_report_at, f.last_report_at, f.reports, f.detections,
                (SELECT count(DISTINCT o.defect_id) FROM reports r JOIN observations o
                    ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
                    WHERE r.site_id = f.site_id AND r.flight_id = f.flight_id),
                f.min_lat, f.min_lon, f.max_lat, f.max_lon
             FROM flights f
             WHERE f.site_id = ?1 AND (?2 IS NULL OR f.uav_id = ?2)
             ORDER BY f.last_report_at DESC, f.flight_id",
        )
        .bind(site_id)
        .bind(uav)
        .fetch_all(&self.pool)
        .await
        .doing("listing flights")?;
        Ok(rows
            .iter()
            .map(|r| {
                let b: [Option<f64>; 4] = [r.get(7), r.get(8), r.get(9), r.get(10)];
                let coverage = match b {
                    [Some(s), Some(w), Some(n), Some(e)] => {
                        let ring = [
                            LatLon::new(s, w),
                            LatLon::new(s, e),
                            LatLon::new(n, e),
                            LatLon::new(n, w),
                        ];
                        json!({"bbox": [w, s, e, n],
                               "bbox_area_m2": round_to(pvfleet_core::geodesy::polygon_area_m2(&ring), 1)})
                    }
                    _ => Value::Null,
                };
                json!({"flight_id": r.get::<String, _>(0), "uav": r.get::<String, _>(1),
                       "first_report_at": time_json(r.get(2)), "last_report_at": time_json(r.get(3)),
                       "reports": r.get::<i64, _>(4), "detections": r.get::<i64, _>(5),
                       "defects": r.get::<i64, _>(6), "coverage": coverage})
            })
            .collect())
    }

    async fn uavs(&self, site_id: &str) -> Result<Vec<Value>, StoreError> {
        let rows = sqlx::query(
            "SELECT u.uav_id, u.model, u.created_at,
                (SELECT count(*) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id),
                COALESCE((SELECT sum(f.reports) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0),
                COALESCE((SELECT sum(f.detections) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0),
                (SELECT max(r.received_at) FROM reports r WHERE r.site_id = u.site_id AND r.uav_id = u.uav_id)
             FROM uavs u WHERE u.site_id = ?1 ORDER BY u.uav_id",
        )
        .bind(site_id)
        .fetch_all(&self.pool)
        .await
        .doing("listing UAVs")?;
        Ok(rows
            .iter()
            .map(|r| {
                json!({"uav": r.get::<String, _>(0), "model": r.get::<Option<String>, _>(1),
                       "registered_at": time_json(r.get(2)), "flights": r.get::<i64, _>(3),
                       "reports": r.get::<i64, _>(4), "detections": r.get::<i64, _>(5),
                       "last_report_at": time_json(r.get(6))})
            })
            .collect())
    }

    async fn alarms(
        &self,
        site_id: &str,
        after_seq: i64,
        limit: i64,
    ) -> Result<Vec<AlarmEvent>, StoreError> {
        let rows = sqlx::query(
            "SELECT j.seq, j.at, j.event, j.defect_id, j.payload,
                    COALESCE(j.payload ->> '$.class', d.class),
                    COALESCE(CAST(j.payload ->> '$.coa' AS INTEGER), d.coa),
                    COALESCE(j.payload ->> '$.temp_peak_c',
                             CASE WHEN json_type(j.payload, '$.class') IS NOT NULL THEN NULL ELSE d.temp_peak_c END)
             FROM alarm_journal j
             LEFT JOIN defects d ON d.site_id = j.site_id
                AND d.defect_id = COALESCE(j.payload ->> '$.into', j.defect_id)
             WHERE j.site_id = ?1 AND j.seq > ?2 ORDER BY j.seq LIMIT ?3",
        )
        .bind(site_id)
        .bind(after_seq)
        .bind(limit)
        .fetch_all(&self.pool)
        .await
        .doing("reading the alarm journal")?;
        Ok(rows
            .iter()
            .map(|r| {
                AlarmEvent::new(
                    r.get(0),
                    time(r.get(1)),
                    r.get(2),
                    r.get(3),
                    json_col(r.get(4)),
                    r.get(5),
                    r.get::<Option<i64>, _>(6).map(|c| c as i32),
                    r.get(7),
                )
            })
            .collect())
    }

    async fn scada_summary(&self, site_id: &str) -> Result<Option<ScadaSummary>, StoreError> {
        let q = format!(
            "SELECT s.alarm_seq,
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN} AND d.coa = 1),
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN} AND d.coa = 2),
                (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN} AND d.coa = 3),
                (SELECT max(d.temp_peak_c) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
                (SELECT max(d.delta_t_k) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
                COALESCE((SELECT sum(d.power_loss_fraction) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}), 0.0)
                    * s.module_power_w / 1000.0,
                (SELECT max(d.updated_at) FROM defects d WHERE d.site_id = s.site_id)
             FROM sites s WHERE s.site_id = ?1"
        );
        let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(site_id)
            .fetch_optional(&self.pool)
            .await
            .doing("reading the SCADA summary")?
        else {
            return Ok(None);
        };
        let by_class = counts(
            &self.pool,
            "SELECT d.class, count(*) FROM defects d WHERE d.site_id = ?1
               AND d.merged_into IS NULL AND d.status IN ('open', 'acknowledged', 'dispatched')
               AND d.evidence_state <> 'transient' GROUP BY d.class",
            site_id,
        )
        .await?;
        let by_evidence = counts(
            &self.pool,
            "SELECT d.evidence_state, count(*) FROM defects d WHERE d.site_id = ?1
               AND d.merged_into IS NULL GROUP BY d.evidence_state",
            site_id,
        )
        .await?;
        Ok(Some(ScadaSummary {
            site_id: site_id.to_string(),
            last_seq: r.get(0),
            open_alarms: r.get(1),
            open_none: r.get(2),
            open_thermal: r.get(3),
            open_safety: r.get(4),
            open_by_class: by_class
                .into_iter()
                .map(|(k, v)| (k, v.as_i64().unwrap_or(0)))
                .collect(),
            highest_temp_c: r.get(5),
            highest_delta_t_k: r.get(6),
            affected_kw: round_to(r.get(7), 3),
            by_evidence: evidence_counts(
                by_evidence
                    .into_iter()
                    .map(|(k, v)| (k, v.as_i64().unwrap_or(0))),
            ),
            last_update: r.get::<Option<i64>, _>(8).map(time),
            heartbeat: Utc::now().timestamp(),
        }))
    }

    async fn list_defects(&self, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError> {
        let rows = build_list(site_id, &probe_query(q))
            .build()
            .fetch_all(&self.pool)
            .await
            .doing("listing defects")?;
        Ok(page_of(q, &rows, |row| {
            let values = q
                .sort
                .sqlite_columns()
                .iter()
                .enumerate()
                .map(|(k, (_, ty))| match ty {
                    KeyType::Time => KeyValue::Time(time(row.get(AFTER_DEFECT + k))),
                    KeyType::Num => KeyValue::Num(row.get(AFTER_DEFECT + k)),
                })
                .collect();
            (defect_json(row), values, row.get(0))
        }))
    }

    async fn stream_defects(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectSummary>,
    ) -> Result<(), StoreError> {
        use futures_util::TryStreamExt;
        let mut query = build_list(site_id, q);
        let mut rows = query.build().fetch(&self.pool);
        while let Some(row) = rows.try_next().await.doing("reading defects")? {
            if out.send(defect_summary(&row)).await.is_err() {
                break;
            }
        }
        Ok(())
    }

    async fn defect_detail(
        &self,
        site_id: &str,
        defect_id: &str,
    ) -> Result<Option<(String, Result<Value, String>)>, StoreError> {
        let q = format!(
            "SELECT {DEFECT_COLUMNS}, d.merged_into FROM defects d WHERE d.site_id = ?1 AND d.defect_id = ?2"
        );
        let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(site_id)
            .bind(defect_id)
            .fetch_optional(&self.pool)
            .await
            .doing("reading a defect")?
        else {
            return Ok(None);
        };
        let site: String = r.get(1);
        if let Some(survivor) = r.get::<Option<String>, _>(AFTER_DEFECT) {
            return Ok(Some((site, Err(survivor))));
        }
        let mut detail = defect_json(&r);
        detail["polygon"] = geojson_polygon(&parse_polygon_wkt(&r.get::<String, _>(22)));
        let obs: Vec<Value> = sqlx::query(
            "SELECT o.uav_id, o.report_id, o.flight_id, o.detection_id, o.class, o.label, o.conf, o.temp_c,
                    o.lat, o.lon, o.captured_at, o.media, m.module_id
             FROM observations o
             LEFT JOIN site_modules m ON m.site_id = o.site_id AND m.module_idx = o.module_idx
             WHERE o.site_id = ?1 AND o.defect_id = ?2 ORDER BY o.captured_at, o.obs_seq LIMIT 1000",
        )
        .bind(&site)
        .bind(defect_id)
        .fetch_all(&self.pool)
        .await
        .doing("reading a defect's observations")?
        .iter()
        .map(|o| {
            json!({"uav": o.get::<String, _>(0), "report_id": o.get::<String, _>(1),
                   "flight_id": o.get::<Option<String>, _>(2), "detection_id": o.get::<String, _>(3),
                   "class": o.get::<String, _>(4), "label": o.get::<String, _>(5), "conf": o.get::<f64, _>(6),
                   "temp_c": o.get::<Option<f64>, _>(7),
                   "centroid_wgs84": [o.get::<f64, _>(8), o.get::<f64, _>(9)],
                   "captured_utc": time_json(o.get(10)), "media": json_col(o.get(11)),
                   "module_id": o.get::<Option<String>, _>(12)})
        })
        .collect();
        let merges: Vec<Value> = sqlx::query(
            "SELECT from_defect, merged_at, reason, report_id FROM defect_merges
             WHERE site_id = ?1 AND into_defect = ?2 ORDER BY merged_at",
        )
        .bind(&site)
        .bind(defect_id)
        .fetch_all(&self.pool)
        .await
        .doing("reading a defect's merges")?
        .iter()
        .map(|m| {
            json!({"from": m.get::<String, _>(0), "merged_at": time_json(m.get(1)),
                   "reason": m.get::<String, _>(2), "report_id": m.get::<Option<String>, _>(3)})
        })
        .collect();
        let history: Vec<Value> = sqlx::query(
            "SELECT at, actor, token_id, from_status, to_status, comment, report_id
             FROM defect_status_changes WHERE site_id = ?1 AND defect_id = ?2 ORDER BY change_seq",
        )
        .bind(&site)
        .bind(defect_id)
        .fetch_all(&self.pool)
        .await
        .doing("reading a defect's status history")?
        .iter()
        .map(|h| {
            json!({"at": time_json(h.get(0)), "by": h.get::<String, _>(1),
                   "token_id": h.get::<Option<String>, _>(2), "from": h.get::<String, _>(3),
                   "to": h.get::<String, _>(4), "comment": h.get::<Option<String>, _>(5),
                   "report_id": h.get::<Option<String>, _>(6)})
        })
        .collect();
        detail["observation_list"] = Value::Array(obs);
        detail["merged_from"] = Value::Array(merges);
        detail["status_history"] = Value::Array(history);
        Ok(Some((site, Ok(detail))))
    }

    async fn sites_of(&self, defect_id: &str) -> Result<Vec<String>, StoreError> {
        sqlx::query_scalar("SELECT site_id FROM defects WHERE defect_id = ?1 ORDER BY site_id")
            .bind(defect_id)
            .fetch_all(&self.pool)
            .await
            .doing("finding a defect's site")
    }

    async fn change_status(&self, c: &StatusChange<'_>) -> Result<StatusOutcome, StoreError> {
        let mut tx = self.begin_immediate().await?;
        let now = tx.now;
        let conn = &mut *tx.tx;
        let row = sqlx::query(
            "SELECT status, merged_into, class, coa, temp_peak_c FROM defects WHERE site_id = ?1 AND defect_id = ?2",
        )
        .bind(c.site_id)
        .bind(c.defect_id)
        .fetch_optional(&mut *conn)
        .await
        .doing("reading the defect")?
        .ok_or_else(|| StoreError::NotFound(format!("no defect {:?}", c.defect_id)))?;
        let from: String = row.get(0);
        if let Some(survivor) = row.get::<Option<String>, _>(1) {
            return Ok(StatusOutcome::Merged(survivor));
        }
        if let Some(e) = c.expected {
            if e != from {
                return Ok(StatusOutcome::Refused(format!(
                    "defect {} is {from}, not {e} as expected: someone changed it first",
                    c.defect_id
                )));
            }
        }
        if !(c.allowed)(&from, c.to) {
            return Ok(StatusOutcome::Refused(format!(
                "a defect that is {from} cannot become {}; a closed defect (resolved, false_positive) can only be reopened (open)",
                c.to
            )));
        }
        if from == c.to {
            return Ok(StatusOutcome::Unchanged(
                defect_state(conn, c.site_id, c.defect_id).await?,
            ));
        }
        sqlx::query(
            "UPDATE defects SET status = ?3, updated_at = ?4 WHERE site_id = ?1 AND defect_id = ?2",
        )
        .bind(c.site_id)
        .bind(c.defect_id)
        .bind(c.to)
        .bind(now)
        .execute(&mut *conn)
        .await
        .doing("changing the status")?;
        log_change(
            conn,
            now,
            c.site_id,
            c.defect_id,
            [&from, c.to, c.actor],
            Some(c.token_id),
            c.comment,
            None,
        )
        .await?;
        let class: String = row.get(2);
        let coa: i64 = row.get(3);
        let temp: Option<f64> = row.get(4);
        journal(
            conn,
            now,
            c.site_id,
            &[status_event(
                c.defect_id,
                &class,
                coa,
                temp,
                c.to,
                &from,
                c.actor,
                c.comment,
            )],
        )
        .await?;
        let v = defect_state(conn, c.site_id, c.defect_id).await?;
        tx.commit().await?;
        Ok(StatusOutcome::Changed(v))
    }

    async fn site_version(&self, site_id: &str) -> Result<Option<String>, StoreError> {
        sqlx::query_scalar(super::site_version_sql!("?1"))
            .bind(site_id)
            .fetch_optional(&self.pool)
            .await
            .doing("reading the site's version")
    }

    async fn site_extent(&self, site_id: &str) -> Result<Option<MapBounds>, StoreError> {
        let row = sqlx::query(
            "SELECT min(a), min(o), max(z), max(w) FROM (
               SELECT min_lat AS a, min_lon AS o, max_lat AS z, max_lon AS w FROM defects
                 WHERE site_id = ?1 AND merged_into IS NULL
               UNION ALL SELECT min_lat, min_lon, max_lat, max_lon FROM site_modules WHERE site_id = ?1)",
        )
        .bind(site_id)
        .fetch_one(&self.pool)
        .await
        .doing("measuring the site's extent")?;
        let boundary: Option<String> =
            sqlx::query_scalar("SELECT boundary FROM sites WHERE site_id = ?1")
                .bind(site_id)
                .fetch_optional(&self.pool)
                .await
                .doing("reading the site's boundary")?
                .flatten();
        let mut b: [Option<f64>; 4] = [row.get(0), row.get(1), row.get(2), row.get(3)];
        if let Some(ring) = boundary
            .map(|w| parse_polygon_wkt(&w))
            .filter(|r| !r.is_empty())
        {
            let r = ring_box(&ring);
            let pick =
                |x: Option<f64>, y: f64, f: fn(f64, f64) -> f64| Some(x.map_or(y, |x| f(x, y)));
            b = [
                pick(b[0], r[0], f64::min),
                pick(b[1], r[1], f64::min),
                pick(b[2], r[2], f64::max),
                pick(b[3], r[3], f64::max),
            ];
        }
        Ok(match b {
            [Some(min_lat), Some(min_lon), Some(max_lat), Some(max_lon)] => Some(MapBounds {
                min_lat,
                min_lon,
                max_lat,
                max_lon,
            }),
            _ => None,
        })
    }

    async fn stream_modules(
        &self,
        site_id: &str,
        b: MapBounds,
        out: Sender<Vec<LatLon>>,
    ) -> Result<(), StoreError> {
        use futures_util::TryStreamExt;
        let mut rows = sqlx::query(
            "SELECT footprint FROM site_modules
             WHERE site_id = ?1 AND max_lon >= ?2 AND min_lon <= ?4 AND max_lat >= ?3 AND min_lat <= ?5
             ORDER BY module_idx",
        )
        .bind(site_id)
        .bind(b.min_lon)
        .bind(b.min_lat)
        .bind(b.max_lon)
        .bind(b.max_lat)
        .fetch(&self.pool);
        while let Some(row) = rows.try_next().await.doing("reading the module layout")? {
            if out
                .send(parse_polygon_wkt(&row.get::<String, _>(0)))
                .await
                .is_err()
            {
                break;
            }
        }
        Ok(())
    }
}

/// A defect's state as the status endpoints answer it.
async fn defect_state(
    conn: &mut SqliteConnection,
    site_id: &str,
    defect_id: &str,
) -> Result<Value, StoreError> {
    let q =
        format!("SELECT {DEFECT_COLUMNS} FROM defects d WHERE d.site_id = ?1 AND d.defect_id = ?2");
    let r = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .bind(defect_id)
        .fetch_one(&mut *conn)
        .await
        .doing("reading the defect")?;
    Ok(defect_json(&r))
}

/// Appends a status change `[from, to, actor]` to a defect's audit trail.
#[allow(clippy::too_many_arguments)]
async fn log_change(
    conn: &mut SqliteConnection,
    now: i64,
    site_id: &str,
    defect_id: &str,
    [from, to, actor]: [&str; 3],
    token_id: Option<&str>,
    comment: Option<&str>,
    report_id: Option<&str>,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO defect_status_changes (site_id, defect_id, change_seq, at, actor, token_id, from_status, to_status,
            comment, report_id)
         SELECT ?1, ?2, COALESCE(max(change_seq), 0) + 1, ?3, ?4, ?5, ?6, ?7, ?8, ?9
         FROM defect_status_changes WHERE site_id = ?1 AND defect_id = ?2",
    )
    .bind(site_id)
    .bind(defect_id)
    .bind(now)
    .bind(actor)
    .bind(token_id)
    .bind(from)
    .bind(to)
    .bind(comment)
    .bind(report_id)
    .execute(&mut *conn)
    .await
    .doing("recording the status change")?;
    Ok(())
}

/// Appends alarm events with the site's next sequence numbers (the transaction holds the
/// write lock, so they are gap-free and strictly increasing).
async fn journal(
    conn: &mut SqliteConnection,
    now: i64,
    site_id: &str,
    events: &[JournalEvent],
) -> Result<(), StoreError> {
    if events.is_empty() {
        return Ok(());
    }
    let last: i64 = sqlx::query_scalar(
        "UPDATE sites SET alarm_seq = alarm_seq + ?2 WHERE site_id = ?1 RETURNING alarm_seq",
    )
    .bind(site_id)
    .bind(events.len() as i64)
    .fetch_one(&mut *conn)
    .await
    .doing("reserving alarm sequence numbers")?;
    let first = last - events.len() as i64 + 1;
    for (k, chunk) in events.chunks(ROWS_PER_INSERT).enumerate() {
        let mut b: QueryBuilder<Sqlite> = QueryBuilder::new(
            "INSERT INTO alarm_journal (site_id, seq, event, defect_id, at, payload) ",
        );
        b.push_values(chunk.iter().enumerate(), |mut row, (i, e)| {
            row.push_bind(site_id.to_string())
                .push_bind(first + (k * ROWS_PER_INSERT + i) as i64)
                .push_bind(e.kind.name())
                .push_bind(e.defect_id.clone())
                .push_bind(now)
                .push_bind(e.payload().to_string());
        });
        b.build()
            .execute(&mut *conn)
            .await
            .doing("writing the alarm journal")?;
    }
    Ok(())
}

/// A SQLite write transaction, with the time its writes are stamped with.
pub struct LiteTx {
    tx: sqlx::Transaction<'static, Sqlite>,
    now: i64,
}

impl SiteTx for LiteTx {
    async fn lock_site(&mut self, site_id: &str) -> Result<Option<LockedSite>, StoreError> {
        // BEGIN IMMEDIATE already holds the write lock.
        let row = sqlx::query(
            "SELECT eps_m, min_pts, consolidation_seq, observation_count, consolidation = 'module_aware',
                    layout_version, coa2_delta_t_k, coa3_delta_t_k, defect_id_scheme, split = 'statistical',
                    pos_sigma_m
             FROM sites WHERE site_id = ?1",
        )
        .bind(site_id)
        .fetch_optional(&mut *self.tx)
        .await
        .doing("reading the site")?;
        Ok(row.map(|r| LockedSite {
            eps_m: r.get(0),
            min_pts: r.get(1),
            consolidation_seq: r.get(2),
            observation_count: r.get(3),
            module_aware: r.get(4),
            layout_version: r.get(5),
            severity: SeverityThresholds {
                coa2_delta_t_k: r.get(6),
                coa3_delta_t_k: r.get(7),
            },
            defect_id_scheme: r.get::<i64, _>(8) as i16,
            split: r.get(9),
            pos_sigma_m: r.get(10),
        }))
    }

    async fn load_layout(&mut self, site_id: &str) -> Result<Option<ModuleLayout>, StoreError> {
        let rows = sqlx::query(
            "SELECT module_id, footprint FROM site_modules WHERE site_id = ?1 ORDER BY module_idx",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
        .await
        .doing("loading the module layout")?;
        super::reports::layout_of(
            site_id,
            rows.into_iter()
                .map(|r| pvfleet_core::layout::Module {
                    id: r.get(0),
                    ring: parse_polygon_wkt(&r.get::<String, _>(1)),
                })
                .collect(),
        )
    }

    async fn precheck(
        &mut self,
        site_id: &str,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Precheck, StoreError> {
        let row = sqlx::query(
            "SELECT EXISTS (SELECT 1 FROM uavs WHERE site_id = ?1 AND uav_id = ?2), r.body_sha256, r.result
             FROM (SELECT 1) AS one
             LEFT JOIN reports r ON r.site_id = ?1 AND r.uav_id = ?2 AND r.report_id = ?3",
        )
        .bind(site_id)
        .bind(uav_id)
        .bind(report_id)
        .fetch_one(&mut *self.tx)
        .await
        .doing("checking the UAV's registration and the report id")?;
        let digest: Option<Vec<u8>> = row.get(1);
        Ok(Precheck {
            uav_registered: row.get(0),
            stored: digest.map(|d| (d, json_col(row.get(2)))),
        })
    }

    async fn observations_since(
        &mut self,
        site_id: &str,
        from_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT consolidation_seq, lat, lon, captured_at, report_key, detection_id, module_idx, uav_id,
                    pos_sigma_m, obs_seq
             FROM observations WHERE site_id = ?1 AND obs_seq >= ?2 ORDER BY obs_seq",
        )
        .bind(site_id)
        .bind(from_obs_seq)
        .fetch_all(&mut *self.tx)
        .await
        .doing("loading observations to replay the site's consolidation")?;
        Ok(rows.iter().map(replay_row).collect())
    }

    async fn observations_near(
        &mut self,
        site_id: &str,
        probes: &[Probe],
        before_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError> {
        // A latitude range on (site_id, lat) per probe box, then the exact box test.
        let mut out = Vec::new();
        let mut seen = HashSet::new();
        for probe in probes {
            for b in probe.boxes() {
                let rows = sqlx::query(
                    "SELECT consolidation_seq, lat, lon, captured_at, report_key, detection_id, module_idx, uav_id,
                            pos_sigma_m, obs_seq
                     FROM observations
                     WHERE site_id = ?1 AND lat BETWEEN ?2 AND ?4 AND lon BETWEEN ?3 AND ?5
                       AND obs_seq < ?6",
                )
                .bind(site_id)
                .bind(b[0])
                .bind(b[1])
                .bind(b[2])
                .bind(b[3])
                .bind(before_obs_seq)
                .fetch_all(&mut *self.tx)
                .await
                .doing("reading the sightings near a report")?;
                out.extend(
                    rows.iter()
                        .map(replay_row)
                        .filter(|r| seen.insert(r.obs_seq)),
                );
            }
        }
        Ok(out)
    }

    async fn observations_by_seq(
        &mut self,
        site_id: &str,
        obs_seqs: &[i64],
    ) -> Result<Vec<ReplayRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT consolidation_seq, lat, lon, captured_at, report_key, detection_id, module_idx, uav_id,
                    pos_sigma_m, obs_seq
             FROM observations
             WHERE site_id = ?1 AND obs_seq IN (SELECT value FROM json_each(?2)) ORDER BY obs_seq",
        )
        .bind(site_id)
        .bind(serde_json::to_string(obs_seqs).expect("integers serialise"))
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading the sightings a report reaches")?;
        Ok(rows.iter().map(replay_row).collect())
    }

    async fn insert_observations(
        &mut self,
        site_id: &str,
        consolidation_seq: i64,
        rows: &[NewObservation],
    ) -> Result<(), StoreError> {
        for chunk in rows.chunks(ROWS_PER_INSERT) {
            let mut b: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO observations (site_id, obs_seq, consolidation_seq, uav_id, report_id, report_key,
                    flight_id, detection_id, class, label, conf, temp_c, lat, lon, polygon, media, captured_at,
                    defect_id, module_idx, delta_t_k, pos_sigma_m) ",
            );
            b.push_values(chunk, |mut row, r| {
                let o = &r.observation;
                row.push_bind(site_id.to_string())
                    .push_bind(r.obs_seq)
                    .push_bind(consolidation_seq)
                    .push_bind(o.uav.clone())
                    .push_bind(r.report_id.clone())
                    .push_bind(o.report_key.clone())
                    .push_bind(o.flight_id.clone())
                    .push_bind(o.detection_id.clone())
                    .push_bind(o.class.name())
                    .push_bind(o.label.clone())
                    .push_bind(o.conf)
                    .push_bind(o.temp_c)
                    .push_bind(o.centroid.lat_deg)
                    .push_bind(o.centroid.lon_deg)
                    .push_bind(wkt(&o.ring))
                    .push_bind(
                        o.media
                            .as_ref()
                            .map(|m| serde_json::to_string(m).expect("media serialises")),
                    )
                    .push_bind(us(o.captured))
                    .push_bind(r.defect_id.clone())
                    .push_bind(r.module_idx)
                    .push_bind(o.delta_t_k)
                    .push_bind(r.pos_sigma_m);
            });
            b.build()
                .execute(&mut *self.tx)
                .await
                .doing("storing the observations")?;
        }
        Ok(())
    }

    async fn record_merges(
        &mut self,
        site_id: &str,
        merges: &[(String, String)],
        reason: &str,
        report_id: Option<&str>,
    ) -> Result<(), StoreError> {
        if merges.is_empty() {
            return Ok(());
        }
        let pairs = json_list(merges);
        // `m(f, i)`: each merge's absorbed and surviving defect.
        const M: &str = "WITH m(f, i) AS (SELECT value ->> 0, value ->> 1 FROM json_each(?2)) ";
        for (sql, doing) in [
            ("UPDATE observations SET defect_id = (SELECT i FROM m WHERE f = observations.defect_id)
              WHERE site_id = ?1 AND defect_id IN (SELECT f FROM m)",
             "moving merged defects' observations"),
            ("UPDATE defects SET merged_into = (SELECT i FROM m WHERE f = defects.defect_id), updated_at = ?3
              WHERE site_id = ?1 AND defect_id IN (SELECT f FROM m)",
             "marking defects merged"),
            // Earlier merges into an absorbed defect now point at its survivor.
            ("UPDATE defects SET merged_into = (SELECT i FROM m WHERE f = defects.merged_into), updated_at = ?3
              WHERE site_id = ?1 AND merged_into IN (SELECT f FROM m)",
             "re-pointing earlier merges"),
        ] {
            sqlx::query(sqlx::AssertSqlSafe(format!("{M}{sql}")))
                .bind(site_id)
                .bind(&pairs)
                .bind(self.now)
                .execute(&mut *self.tx)
                .await
                .doing(doing)?;
        }
        sqlx::query(
            "INSERT INTO defect_merges (site_id, from_defect, into_defect, merged_at, reason, report_id)
             SELECT ?1, value ->> 0, value ->> 1, ?3, ?4, ?5 FROM json_each(?2) WHERE true
             ON CONFLICT (site_id, from_defect) DO UPDATE SET into_defect = excluded.into_defect,
                merged_at = excluded.merged_at, reason = excluded.reason, report_id = excluded.report_id",
        )
        .bind(site_id)
        .bind(&pairs)
        .bind(self.now)
        .bind(reason)
        .bind(report_id)
        .execute(&mut *self.tx)
        .await
        .doing("recording merges")?;
        Ok(())
    }

    async fn accumulators(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, DefectAccumulator>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, acc FROM defects
             WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2)) AND acc IS NOT NULL",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .fetch_all(&mut *self.tx)
        .await
        .doing("loading defect accumulators")?;
        Ok(rows
            .into_iter()
            .filter_map(|r| {
                let id: String = r.get(0);
                let v: Vec<u8> = r.get(1);
                match DefectAccumulator::from_bytes(&v) {
                    Ok(a) => Some((id, a)),
                    Err(e) => {
                        tracing::warn!(defect = %id, error = %e, "unreadable defect accumulator");
                        None
                    }
                }
            })
            .collect())
    }

    async fn move_observations(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        if moves.is_empty() {
            return Ok(());
        }
        sqlx::query(
            "UPDATE observations SET defect_id = x.d
             FROM (SELECT value ->> 0 AS s, value ->> 1 AS d FROM json_each(?2)) AS x
             WHERE observations.site_id = ?1 AND observations.obs_seq = x.s",
        )
        .bind(site_id)
        .bind(json_list(moves))
        .execute(&mut *self.tx)
        .await
        .doing("moving observations")?;
        Ok(())
    }

    async fn defect_members(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<Vec<(String, Observation)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, report_key, detection_id, uav_id, flight_id, class, label, conf, temp_c,
                    lat, lon, polygon, captured_at, media, delta_t_k
             FROM observations WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2))
             ORDER BY defect_id, obs_seq",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .fetch_all(&mut *self.tx)
        .await
        .doing("loading the members of changed defects")?;
        Ok(rows
            .into_iter()
            .map(|r| {
                let media = json_col(r.get(13));
                (
                    r.get(0),
                    Observation {
                        site_id: site_id.to_string(),
                        report_key: r.get(1),
                        detection_id: r.get(2),
                        uav: r.get(3),
                        flight_id: r.get(4),
                        class: DefectClass::from_label(&r.get::<String, _>(5)),
                        label: r.get(6),
                        conf: r.get(7),
                        temp_c: r.get(8),
                        delta_t_k: r.get(14),
                        centroid: LatLon::new(r.get(9), r.get(10)),
                        ring: parse_polygon_wkt(&r.get::<String, _>(11)),
                        captured: time(r.get(12)),
                        media: (!media.is_null()).then(|| media_from_value(media)),
                        frames: None,
                    },
                )
            })
            .collect())
    }

    async fn upsert_defects(
        &mut self,
        site_id: &str,
        defects: &[(&DefectSummary, &DefectAccumulator)],
    ) -> Result<(), StoreError> {
        let now = self.now;
        for chunk in defects.chunks(ROWS_PER_INSERT) {
            let mut b: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO defects (site_id, defect_id, class, label, class_histogram, conf_max, conf_mean,
                    temp_peak_c, delta_t_k, lat, lon, polygon, min_lat, min_lon, max_lat, max_lon, area_m2,
                    observation_count, flight_count, uav_count, first_seen, last_seen, coa, power_loss_fraction,
                    media, acc, created_at, updated_at) ",
            );
            b.push_values(chunk, |mut row, &(d, acc)| {
                let hist: Map<String, Value> = d
                    .class_histogram
                    .iter()
                    .map(|(c, n)| (c.name().to_string(), Value::from(*n)))
                    .collect();
                let [a, o, z, w] = ring_box(&d.polygon);
                row.push_bind(site_id.to_string())
                    .push_bind(d.id.clone())
                    .push_bind(d.class.name())
                    .push_bind(d.label.clone())
                    .push_bind(Value::Object(hist).to_string())
                    .push_bind(d.conf_max)
                    .push_bind(d.conf_mean)
                    .push_bind(d.temp_peak_c)
                    .push_bind(d.delta_t_k)
                    .push_bind(d.centroid.lat_deg)
                    .push_bind(d.centroid.lon_deg)
                    .push_bind(wkt(&d.polygon))
                    .push_bind(if a.is_finite() { a } else { d.centroid.lat_deg })
                    .push_bind(if o.is_finite() { o } else { d.centroid.lon_deg })
                    .push_bind(if z.is_finite() { z } else { d.centroid.lat_deg })
                    .push_bind(if w.is_finite() { w } else { d.centroid.lon_deg })
                    .push_bind(d.area_m2)
                    .push_bind(d.observation_count as i64)
                    .push_bind(d.flight_count as i64)
                    .push_bind(d.uav_count as i64)
                    .push_bind(us(d.first_seen))
                    .push_bind(us(d.last_seen))
                    .push_bind(d.coa.number() as i64)
                    .push_bind(d.power_loss_fraction)
                    .push_bind(
                        d.media
                            .as_ref()
                            .map(|m| serde_json::to_string(m).expect("media serialises")),
                    )
                    .push_bind(acc.to_bytes())
                    .push_bind(now)
                    .push_bind(now);
            });
            b.push(
                " ON CONFLICT (site_id, defect_id) DO UPDATE SET class = excluded.class, label = excluded.label,
                class_histogram = excluded.class_histogram, conf_max = excluded.conf_max,
                conf_mean = excluded.conf_mean, temp_peak_c = excluded.temp_peak_c, delta_t_k = excluded.delta_t_k,
                lat = excluded.lat, lon = excluded.lon, polygon = excluded.polygon, min_lat = excluded.min_lat,
                min_lon = excluded.min_lon, max_lat = excluded.max_lat, max_lon = excluded.max_lon,
                area_m2 = excluded.area_m2, observation_count = excluded.observation_count,
                flight_count = excluded.flight_count, uav_count = excluded.uav_count,
                first_seen = excluded.first_seen, last_seen = excluded.last_seen, coa = excluded.coa,
                power_loss_fraction = excluded.power_loss_fraction, media = excluded.media, acc = excluded.acc,
                merged_into = NULL, updated_at = excluded.updated_at",
            );
            b.build()
                .execute(&mut *self.tx)
                .await
                .doing("writing the changed defects")?;
        }
        Ok(())
    }

    async fn journal(&mut self, site_id: &str, events: &[JournalEvent]) -> Result<(), StoreError> {
        journal(&mut self.tx, self.now, site_id, events).await
    }

    async fn reopen_resolved(
        &mut self,
        site_id: &str,
        defect_ids: &[&str],
        report_id: &str,
    ) -> Result<Vec<String>, StoreError> {
        if defect_ids.is_empty() {
            return Ok(vec![]);
        }
        let reopened: Vec<String> = sqlx::query_scalar(
            "UPDATE defects SET status = 'open', updated_at = ?3
             WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2)) AND status = 'resolved'
             RETURNING defect_id",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .bind(self.now)
        .fetch_all(&mut *self.tx)
        .await
        .doing("reopening resolved defects seen again")?;
        for id in &reopened {
            log_change(
                &mut self.tx,
                self.now,
                site_id,
                id,
                ["resolved", "open", "pvfleet"],
                None,
                Some("observed again after it was resolved"),
                Some(report_id),
            )
            .await?;
        }
        Ok(reopened)
    }

    async fn insert_report(&mut self, r: &StoredReport<'_>) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO reports (site_id, uav_id, report_id, body_sha256, raw, transport, byte_size, flight_id, ts_utc,
                detections, consolidation_seq, result, received_at)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
        )
        .bind(r.site_id)
        .bind(r.uav_id)
        .bind(r.report_id)
        .bind(r.body_sha256)
        .bind(r.raw)
        .bind(r.transport)
        .bind(r.raw.len() as i64)
        .bind(r.flight_id)
        .bind(us(r.ts_utc))
        .bind(r.detections)
        .bind(r.consolidation_seq)
        .bind(r.result.to_string())
        .bind(self.now)
        .execute(&mut *self.tx)
        .await
        .doing("storing the report")?;
        if let Some(flight) = r.flight_id {
            // PostgreSQL's LEAST/GREATEST ignore NULLs; SQLite's min/max do not.
            let keep = |f: &str, c: &str| {
                format!(
                    "{c} = CASE WHEN flights.{c} IS NULL THEN excluded.{c} WHEN excluded.{c} IS NULL THEN flights.{c}
                     ELSE {f}(flights.{c}, excluded.{c}) END"
                )
            };
            let sql = format!(
                "INSERT INTO flights (site_id, flight_id, uav_id, first_report_at, last_report_at, reports, detections,
                    min_lat, min_lon, max_lat, max_lon)
                 VALUES (?1, ?2, ?3, ?4, ?4, 1, ?5, ?6, ?7, ?8, ?9)
                 ON CONFLICT (site_id, flight_id) DO UPDATE SET
                    first_report_at = min(flights.first_report_at, excluded.first_report_at),
                    last_report_at = max(flights.last_report_at, excluded.last_report_at),
                    reports = flights.reports + 1, detections = flights.detections + excluded.detections,
                    {}, {}, {}, {}",
                keep("min", "min_lat"),
                keep("min", "min_lon"),
                keep("max", "max_lat"),
                keep("max", "max_lon"),
            );
            sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(r.site_id)
                .bind(flight)
                .bind(r.uav_id)
                .bind(us(r.ts_utc))
                .bind(r.detections)
                .bind(r.bbox.map(|b| b[0]))
                .bind(r.bbox.map(|b| b[1]))
                .bind(r.bbox.map(|b| b[2]))
                .bind(r.bbox.map(|b| b[3]))
                .execute(&mut *self.tx)
                .await
                .doing("storing the report's flight")?;
        }
        sqlx::query(
            "UPDATE sites SET consolidation_seq = ?2, observation_count = observation_count + ?3 WHERE site_id = ?1",
        )
        .bind(r.site_id)
        .bind(r.consolidation_seq)
        .bind(r.detections)
        .execute(&mut *self.tx)
        .await
        .doing("advancing the site's counters")?;
        Ok(())
    }

    async fn replace_layout(
        &mut self,
        site_id: &str,
        layout: &ModuleLayout,
    ) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM site_modules WHERE site_id = ?1")
            .bind(site_id)
            .execute(&mut *self.tx)
            .await
            .doing("removing the previous layout")?;
        let modules = layout.modules();
        for (k, chunk) in modules.chunks(ROWS_PER_INSERT).enumerate() {
            let mut b: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO site_modules (site_id, module_idx, module_id, footprint, min_lat, min_lon, max_lat, max_lon) ",
            );
            b.push_values(chunk.iter().enumerate(), |mut row, (i, m)| {
                let [a, o, z, w] = ring_box(&m.ring);
                row.push_bind(site_id.to_string())
                    .push_bind((k * ROWS_PER_INSERT + i) as i64)
                    .push_bind(m.id.clone())
                    .push_bind(wkt(&m.ring))
                    .push_bind(a)
                    .push_bind(o)
                    .push_bind(z)
                    .push_bind(w);
            });
            b.build()
                .execute(&mut *self.tx)
                .await
                .doing("storing the layout")?;
        }
        sqlx::query("UPDATE sites SET layout_version = layout_version + 1 WHERE site_id = ?1")
            .bind(site_id)
            .execute(&mut *self.tx)
            .await
            .doing("bumping the layout version")?;
        Ok(())
    }

    async fn observation_positions(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT obs_seq, lat, lon FROM observations WHERE site_id = ?1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading sightings to snap")?;
        Ok(rows
            .iter()
            .map(|r| (r.get(0), LatLon::new(r.get(1), r.get(2))))
            .collect())
    }

    async fn set_observation_modules(
        &mut self,
        site_id: &str,
        modules: &[(i64, Option<i32>)],
    ) -> Result<(), StoreError> {
        if modules.is_empty() {
            return Ok(());
        }
        sqlx::query(
            "UPDATE observations SET module_idx = x.m
             FROM (SELECT value ->> 0 AS s, value ->> 1 AS m FROM json_each(?2)) AS x
             WHERE observations.site_id = ?1 AND observations.obs_seq = x.s",
        )
        .bind(site_id)
        .bind(json_list(modules))
        .execute(&mut *self.tx)
        .await
        .doing("snapping sightings to modules")?;
        Ok(())
    }

    async fn save_clustering(
        &mut self,
        site_id: &str,
        settings: &LockedSite,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE sites SET eps_m = ?2, min_pts = ?3, consolidation = ?4, split = ?5, pos_sigma_m = ?6
             WHERE site_id = ?1",
        )
        .bind(site_id)
        .bind(settings.eps_m)
        .bind(settings.min_pts)
        .bind(if settings.module_aware {
            "module_aware"
        } else {
            "plain"
        })
        .bind(if settings.split { "statistical" } else { "none" })
        .bind(settings.pos_sigma_m)
        .execute(&mut *self.tx)
        .await
        .doing("saving the site's settings")?;
        Ok(())
    }

    async fn observation_defects(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, String)>, StoreError> {
        Ok(sqlx::query(
            "SELECT obs_seq, defect_id FROM observations WHERE site_id = ?1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading the current assignment")?
        .into_iter()
        .map(|r| (r.get(0), r.get(1)))
        .collect())
    }

    async fn save_severity(
        &mut self,
        site_id: &str,
        coa2_delta_t_k: f64,
        coa3_delta_t_k: f64,
        module_power_w: Option<f64>,
    ) -> Result<f64, StoreError> {
        sqlx::query_scalar(
            "UPDATE sites SET coa2_delta_t_k = ?2, coa3_delta_t_k = ?3, module_power_w = COALESCE(?4, module_power_w)
             WHERE site_id = ?1 RETURNING module_power_w",
        )
        .bind(site_id)
        .bind(coa2_delta_t_k)
        .bind(coa3_delta_t_k)
        .bind(module_power_w)
        .fetch_one(&mut *self.tx)
        .await
        .doing("saving the severity settings")
    }

    async fn live_grades(&mut self, site_id: &str) -> Result<Vec<GradeRow>, StoreError> {
        Ok(sqlx::query(
            "SELECT defect_id, class, delta_t_k, coa, temp_peak_c FROM defects
             WHERE site_id = ?1 AND merged_into IS NULL ORDER BY defect_id",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading the site's defects")?
        .iter()
        .map(|r| {
            (
                r.get(0),
                r.get(1),
                r.get(2),
                r.get::<i64, _>(3) as i16,
                r.get(4),
            )
        })
        .collect())
    }

    async fn set_coas(&mut self, site_id: &str, coas: &[(String, i16)]) -> Result<(), StoreError> {
        if coas.is_empty() {
            return Ok(());
        }
        sqlx::query(
            "UPDATE defects SET coa = x.c, updated_at = ?3
             FROM (SELECT value ->> 0 AS i, value ->> 1 AS c FROM json_each(?2)) AS x
             WHERE defects.site_id = ?1 AND defects.defect_id = x.i",
        )
        .bind(site_id)
        .bind(json_list(coas))
        .bind(self.now)
        .execute(&mut *self.tx)
        .await
        .doing("regrading defects")?;
        Ok(())
    }

    async fn carry_workflow(
        &mut self,
        site_id: &str,
        renames: &[(String, String)],
    ) -> Result<(), StoreError> {
        if renames.is_empty() {
            return Ok(());
        }
        let pairs = json_list(renames);
        // `x(old, new)`: each renamed defect's old and new id.
        const X: &str = "WITH x(old, new) AS (SELECT value ->> 0, value ->> 1 FROM json_each(?2)) ";
        for (sql, doing) in [
            ("UPDATE defects SET
                 status = (SELECT o.status FROM x JOIN defects o ON o.site_id = ?1 AND o.defect_id = x.old
                           WHERE x.new = defects.defect_id),
                 created_at = (SELECT o.created_at FROM x JOIN defects o ON o.site_id = ?1 AND o.defect_id = x.old
                               WHERE x.new = defects.defect_id)
              WHERE site_id = ?1 AND defect_id IN (SELECT new FROM x)",
             "carrying renamed defects' status"),
            ("UPDATE defect_status_changes SET defect_id = (SELECT new FROM x WHERE x.old = defect_status_changes.defect_id)
              WHERE site_id = ?1 AND defect_id IN (SELECT old FROM x)",
             "carrying renamed defects' status history"),
        ] {
            sqlx::query(sqlx::AssertSqlSafe(format!("{X}{sql}")))
                .bind(site_id)
                .bind(&pairs)
                .execute(&mut *self.tx)
                .await
                .doing(doing)?;
        }
        Ok(())
    }

    async fn insert_coverage(
        &mut self,
        site_id: &str,
        rows: &[CoverageRow],
    ) -> Result<(), StoreError> {
        if rows.is_empty() {
            return Ok(());
        }
        let items: Vec<Value> = rows
            .iter()
            .map(|r| {
                let b = r.bbox();
                json!([
                    r.consolidation_seq,
                    r.idx,
                    r.flight_key,
                    r.ring_json().to_string(),
                    b[0],
                    b[1],
                    b[2],
                    b[3]
                ])
            })
            .collect();
        sqlx::query(
            "INSERT INTO report_coverage (site_id, consolidation_seq, idx, flight_key, ring, min_lat, min_lon, max_lat, max_lon)
             SELECT ?1, value ->> 0, value ->> 1, value ->> 2, value ->> 3, value ->> 4, value ->> 5, value ->> 6, value ->> 7
             FROM json_each(?2) WHERE true",
        )
        .bind(site_id)
        .bind(Value::Array(items).to_string())
        .execute(&mut *self.tx)
        .await
        .doing("keeping a report's coverage")?;
        Ok(())
    }

    async fn coverage_in_boxes(
        &mut self,
        site_id: &str,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<CoverageRow>, StoreError> {
        let mut out = Vec::new();
        let mut seen = HashSet::new();
        for b in boxes {
            let rows = sqlx::query(
                "SELECT c.consolidation_seq, c.idx, c.flight_key, c.ring
                 FROM report_coverage_box r JOIN report_coverage c ON c.rowid = r.id
                 WHERE r.max_lat >= ?2 AND r.min_lat <= ?4 AND r.max_lon >= ?3 AND r.min_lon <= ?5
                   AND c.site_id = ?1",
            )
            .bind(site_id)
            .bind(b[0])
            .bind(b[1])
            .bind(b[2])
            .bind(b[3])
            .fetch_all(&mut *self.tx)
            .await
            .doing("reading the coverage near a defect")?;
            out.extend(
                rows.iter()
                    .map(coverage_row)
                    .filter(|c| seen.insert((c.consolidation_seq, c.idx))),
            );
        }
        Ok(out)
    }

    async fn live_defects_in_box(
        &mut self,
        site_id: &str,
        bbox: [f64; 4],
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, lat, lon FROM defects
             WHERE site_id = ?1 AND merged_into IS NULL AND evidence_state <> 'transient'
               AND lat BETWEEN ?2 AND ?4 AND lon BETWEEN ?3 AND ?5",
        )
        .bind(site_id)
        .bind(bbox[0])
        .bind(bbox[1])
        .bind(bbox[2])
        .bind(bbox[3])
        .fetch_all(&mut *self.tx)
        .await
        .doing("finding the defects a report's coverage holds")?;
        Ok(rows
            .iter()
            .map(|r| (r.get(0), LatLon::new(r.get(1), r.get(2))))
            .collect())
    }

    async fn evidence_states(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, EvidenceRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, evidence_state, p_real, flights_covering FROM defects
             WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2))",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading defects' evidence")?;
        Ok(rows
            .iter()
            .map(|r| EvidenceRow::stored(r.get(0), r.get(1), r.get(2), r.get::<i64, _>(3) as i32))
            .collect())
    }

    async fn set_evidence(
        &mut self,
        site_id: &str,
        rows: &[EvidenceRow],
    ) -> Result<(), StoreError> {
        if rows.is_empty() {
            return Ok(());
        }
        let items: Vec<Value> = rows
            .iter()
            .map(|r| json!([r.defect_id, r.state, r.p_real, r.flights_covering]))
            .collect();
        sqlx::query(
            "UPDATE defects SET evidence_state = x.s, p_real = x.p, flights_covering = x.c
             FROM (SELECT value ->> 0 AS i, value ->> 1 AS s, value ->> 2 AS p, value ->> 3 AS c
                   FROM json_each(?2)) AS x
             WHERE defects.site_id = ?1 AND defects.defect_id = x.i",
        )
        .bind(site_id)
        .bind(Value::Array(items).to_string())
        .execute(&mut *self.tx)
        .await
        .doing("writing defects' evidence")?;
        Ok(())
    }

    async fn set_defect_id_scheme(&mut self, site_id: &str, scheme: i16) -> Result<(), StoreError> {
        sqlx::query("UPDATE sites SET defect_id_scheme = ?2 WHERE site_id = ?1")
            .bind(site_id)
            .bind(scheme)
            .execute(&mut *self.tx)
            .await
            .doing("recording the site's defect id scheme")?;
        Ok(())
    }

    async fn commit(self) -> Result<(), StoreError> {
        self.tx.commit().await.doing("committing")
    }
}

/// A [`ReplayRow`] from the columns both replay queries select, in their order.
fn replay_row(r: &SqliteRow) -> ReplayRow {
    ReplayRow {
        consolidation_seq: r.get(0),
        centroid: LatLon::new(r.get(1), r.get(2)),
        captured: time(r.get(3)),
        report_key: r.get(4),
        detection_id: r.get(5),
        module_idx: r.get(6),
        uav: r.get(7),
        pos_sigma_m: r.get(8),
        obs_seq: r.get(9),
    }
}

/// A [`CoverageRow`] from `consolidation_seq, idx, flight_key, ring`.
fn coverage_row(r: &SqliteRow) -> CoverageRow {
    CoverageRow {
        consolidation_seq: r.get(0),
        idx: r.get(1),
        flight_key: r.get(2),
        ring: super::reports::ring_from_json(&json_col(r.get(3))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sqlite_url_names_its_file() {
        assert_eq!(
            file_of("sqlite://data/pvfleet.db"),
            Some("data/pvfleet.db".into())
        );
        assert_eq!(
            file_of("sqlite:///var/lib/pvfleet/x.db?mode=rwc"),
            Some("/var/lib/pvfleet/x.db".into())
        );
        assert_eq!(file_of("sqlite::memory:"), None);
        assert_eq!(file_of("postgres://x"), None);
    }

    #[test]
    fn times_round_trip_through_microseconds() {
        let t = DateTime::parse_from_rfc3339("2026-12-13T10:00:00.123456Z")
            .unwrap()
            .with_timezone(&Utc);
        assert_eq!(time(us(t)), t);
        assert_eq!(
            time_json(Some(us(t))),
            json!("2026-12-13T10:00:00.123456+00:00")
        );
    }
}
