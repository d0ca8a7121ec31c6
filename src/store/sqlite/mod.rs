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
//!
//! Laid out as the PostGIS backend: `ingest` ([`LiteTx`]), `serving`, `sites`, `tokens`;
//! this file holds the connection, the column helpers they share and the `Store` impl.

mod ingest;
mod serving;
mod sites;
mod tokens;
mod webhooks;

pub use ingest::LiteTx;

use crate::auth::{Principal, Role};
use crate::store::*;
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
        sites::create_site(self, site_id, name, eps_m, min_pts).await
    }

    async fn site(&self, site_id: &str) -> Result<Option<Site>, StoreError> {
        sites::site(self, site_id).await
    }

    async fn register_uav(
        &self,
        site_id: &str,
        uav_id: &str,
        model: Option<&str>,
    ) -> Result<(), StoreError> {
        sites::register_uav(self, site_id, uav_id, model).await
    }

    async fn insert_token(&self, t: &TokenRow<'_>) -> Result<(), StoreError> {
        tokens::insert_token(self, t).await
    }

    async fn authenticate(&self, token: &str) -> Result<Option<Principal>, StoreError> {
        tokens::authenticate(self, token).await
    }

    async fn list_tokens(&self) -> Result<Vec<TokenInfo>, StoreError> {
        tokens::list_tokens(self).await
    }

    async fn revoke_token(&self, token_id: &str) -> Result<(), StoreError> {
        tokens::revoke_token(self, token_id).await
    }

    async fn sites_with_defect_id_scheme_below(
        &self,
        scheme: i16,
    ) -> Result<Vec<String>, StoreError> {
        sites::sites_with_defect_id_scheme_below(self, scheme).await
    }

    async fn has_tokens(&self) -> Result<bool, StoreError> {
        tokens::has_tokens(self).await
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
        ingest::insert_rejected(self, site_id, uav_id, transport, raw, reason, problems).await
    }

    async fn prune_rejected(
        &self,
        before: chrono::DateTime<chrono::Utc>,
        keep: i64,
    ) -> Result<u64, StoreError> {
        ingest::prune_rejected(self, before, keep).await
    }

    async fn report_status(
        &self,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Vec<(String, DateTime<Utc>, i64)>, StoreError> {
        ingest::report_status(self, uav_id, report_id).await
    }

    async fn site_detail(&self, site_id: &str) -> Result<Option<SiteDetail>, StoreError> {
        sites::site_detail(self, site_id).await
    }

    async fn list_sites(&self, only: Option<&[String]>) -> Result<Vec<SiteItem>, StoreError> {
        sites::list_sites(self, only).await
    }

    async fn flights(&self, site_id: &str, uav: Option<&str>) -> Result<Vec<Flight>, StoreError> {
        sites::flights(self, site_id, uav).await
    }

    async fn ungroup_flights(
        &self,
        site_id: &str,
        inspection_id: &str,
        flight_id: &str,
        uav_id: Option<&str>,
    ) -> Result<u64, StoreError> {
        Ok(sqlx::query(
            "UPDATE flights SET inspection_id = NULL
             WHERE site_id = ?1 AND inspection_id = ?2 AND flight_id = ?3 AND (?4 IS NULL OR uav_id = ?4)",
        )
        .bind(site_id)
        .bind(inspection_id)
        .bind(flight_id)
        .bind(uav_id)
        .execute(&self.pool)
        .await
        .doing("taking flights out of an inspection")?
        .rows_affected())
    }

    async fn create_webhook(&self, w: &NewWebhook<'_>) -> Result<(), StoreError> {
        webhooks::create_webhook(self, w).await
    }

    async fn webhooks(&self) -> Result<Vec<WebhookInfo>, StoreError> {
        webhooks::webhooks(self).await
    }

    async fn delete_webhook(&self, webhook_id: &str) -> Result<(), StoreError> {
        webhooks::delete_webhook(self, webhook_id).await
    }
    async fn set_webhook_disabled(
        &self,
        webhook_id: &str,
        disabled_reason: Option<&str>,
    ) -> Result<(), StoreError> {
        webhooks::set_webhook_disabled(self, webhook_id, disabled_reason).await
    }

    async fn claim_deliveries(
        &self,
        limit: i64,
        lease: std::time::Duration,
    ) -> Result<Vec<Delivery>, StoreError> {
        webhooks::claim_deliveries(self, limit, lease).await
    }

    async fn delivery_done(&self, d: &Delivery, status: u16) -> Result<(), StoreError> {
        webhooks::delivery_done(self, d, status).await
    }

    async fn delivery_failed(
        &self,
        d: &Delivery,
        status: Option<u16>,
        error: &str,
        retry_at: Option<chrono::DateTime<chrono::Utc>>,
    ) -> Result<(), StoreError> {
        webhooks::delivery_failed(self, d, status, error, retry_at).await
    }

    async fn inspections(&self, site_id: &str) -> Result<Vec<InspectionRow>, StoreError> {
        sites::inspections(self, site_id).await
    }

    async fn inspection_sightings(
        &self,
        site_id: &str,
        inspection_ids: &[String],
    ) -> Result<Vec<InspectionSighting>, StoreError> {
        sites::inspection_sightings(self, site_id, inspection_ids).await
    }

    async fn inspection_coverage(
        &self,
        site_id: &str,
        inspection_id: &str,
    ) -> Result<Vec<Vec<LatLon>>, StoreError> {
        sites::inspection_coverage(self, site_id, inspection_id).await
    }

    async fn group_flights(
        &self,
        site_id: &str,
        inspection_id: &str,
        name: Option<&str>,
        created_by: &str,
        flights: &[(String, String)],
    ) -> Result<Grouped, StoreError> {
        sites::group_flights(self, site_id, inspection_id, name, created_by, flights).await
    }

    async fn uavs(&self, site_id: &str) -> Result<Vec<Uav>, StoreError> {
        sites::uavs(self, site_id).await
    }

    async fn alarms(
        &self,
        site_id: &str,
        after_seq: i64,
        limit: i64,
    ) -> Result<Vec<AlarmEvent>, StoreError> {
        sites::alarms(self, site_id, after_seq, limit).await
    }

    async fn scada_summary(&self, site_id: &str) -> Result<Option<ScadaSummary>, StoreError> {
        sites::scada_summary(self, site_id).await
    }
    async fn open_defect_counts(&self) -> Result<Vec<OpenDefectCount>, StoreError> {
        sites::open_defect_counts(self).await
    }

    async fn list_defects(&self, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError> {
        serving::list_defects(self, site_id, q).await
    }

    async fn stream_defects(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectSummary>,
    ) -> Result<(), StoreError> {
        serving::stream_defects(self, site_id, q, out).await
    }

    async fn stream_points(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectPoint>,
    ) -> Result<(), StoreError> {
        serving::stream_points(self, site_id, q, out).await
    }

    async fn defect_detail(
        &self,
        site_id: &str,
        defect_id: &str,
    ) -> Result<Option<(String, Result<DefectDetail, String>)>, StoreError> {
        serving::defect_detail(self, site_id, defect_id).await
    }

    async fn sites_of(&self, defect_id: &str) -> Result<Vec<String>, StoreError> {
        serving::sites_of(self, defect_id).await
    }

    async fn change_status(&self, c: &StatusChange<'_>) -> Result<StatusOutcome, StoreError> {
        serving::change_status(self, c).await
    }

    async fn site_version(&self, site_id: &str) -> Result<Option<String>, StoreError> {
        sites::site_version(self, site_id).await
    }

    async fn site_extent(&self, site_id: &str) -> Result<Option<MapBounds>, StoreError> {
        sites::site_extent(self, site_id).await
    }

    async fn stream_modules(
        &self,
        site_id: &str,
        b: MapBounds,
        out: Sender<Vec<LatLon>>,
    ) -> Result<(), StoreError> {
        serving::stream_modules(self, site_id, b, out).await
    }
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
    // Each event into the outbox of every enabled webhook that takes it, in the same
    // transaction: a committed event is never lost to its subscribers.
    sqlx::query(
        "INSERT INTO webhook_outbox (webhook_id, site_id, seq, next_attempt_at)
         SELECT w.webhook_id, a.site_id, a.seq, ?4 FROM alarm_journal a JOIN webhooks w
           ON w.disabled_at IS NULL
          AND (w.events = '[]' OR a.event IN (SELECT value FROM json_each(w.events)))
          AND (w.site_ids = '[]' OR a.site_id IN (SELECT value FROM json_each(w.site_ids)))
         WHERE a.site_id = ?1 AND a.seq BETWEEN ?2 AND ?3",
    )
    .bind(site_id)
    .bind(first)
    .bind(last)
    .bind(now)
    .execute(&mut *conn)
    .await
    .doing("queueing webhook deliveries")?;
    Ok(())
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

    /// The flights' defect count reads each of the flight's reports by `reports_flight`
    /// and its sightings by `observations_report`: the plan SQLite chose by itself walked
    /// the site's sightings for each flight (22 s for 100,000 sightings).
    #[tokio::test]
    async fn the_flights_query_reads_a_flights_reports_first() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}/plan.db", dir.path().display());
        let store = SqliteStore::connect(&url, 1).await.unwrap();
        store.migrate().await.unwrap();
        let plan: Vec<String> = sqlx::query(sqlx::AssertSqlSafe(format!(
            "EXPLAIN QUERY PLAN {}",
            sites::FLIGHTS_SQL
        )))
        .bind("S")
        .bind(None::<String>)
        .fetch_all(&store.pool)
        .await
        .unwrap()
        .iter()
        .map(|r| r.get::<String, _>(3))
        .collect();
        let reports = plan
            .iter()
            .position(|d| d.contains("r USING INDEX reports_flight"));
        let sightings = plan
            .iter()
            .position(|d| d.contains("o USING INDEX observations_report"));
        assert!(
            matches!((reports, sightings), (Some(a), Some(b)) if a < b),
            "{plan:#?}"
        );
    }

    #[test]
    fn times_round_trip_through_microseconds() {
        let t = DateTime::parse_from_rfc3339("2026-12-13T10:00:00.123456Z")
            .unwrap()
            .with_timezone(&Utc);
        assert_eq!(time(us(t)), t);
    }
}
