//! The PostGIS store: [`PgStore`] implements [`Store`] and [`PgTx`] implements [`SiteTx`],
//! over the SQL in [`ingest`], [`serving`], [`sites`] and [`tokens`] (and [`copy`], the
//! COPY text of bulk inserts). Shared here: the audit trail and the journal writes, and the
//! WKB polygon reader.
//!
//! Geometry travels as WKT text built here and parsed by PostGIS (`ST_GeogFromText`), so
//! no geometry type crosses the driver; coordinates are written `lon lat` as WKT requires.

pub mod copy;
pub mod ingest;
pub mod serving;
pub mod sites;
pub mod tokens;
pub mod webhooks;

pub use ingest::PgTx;

use crate::auth::{Principal, Role};
use crate::store::*;
use pvfleet_core::export::svg::MapBounds;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::journal::JournalEvent;
use pvfleet_core::merge::DefectSummary;
use serde_json::Value;
use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::PgConnection;
use sqlx::Row;
use std::time::Duration;
use tokio::sync::mpsc::Sender;

/// The connection pool and the store's operations.
#[derive(Debug, Clone)]
pub struct PgStore {
    pool: PgPool,
}

impl PgStore {
    /// Connects (retrying for up to `wait`), so a service started beside its database
    /// comes up once the database does.
    pub async fn connect(
        url: &str,
        max_connections: u32,
        wait: Duration,
    ) -> Result<PgStore, StoreError> {
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            let attempt = PgPoolOptions::new()
                .max_connections(max_connections)
                .acquire_timeout(Duration::from_secs(5))
                .connect(url)
                .await;
            match attempt {
                Ok(pool) => return Ok(PgStore { pool }),
                Err(e) if tokio::time::Instant::now() >= deadline => {
                    return Err(StoreError::Connect {
                        url: crate::config::redact_url(url),
                        source: e,
                    })
                }
                Err(e) => {
                    tracing::warn!(error = %e, "database not reachable yet, retrying");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
            }
        }
    }

    /// The PostGIS library version, or an error when it is older than [`MIN_POSTGIS`].
    pub async fn check_postgis(&self) -> Result<String, StoreError> {
        let found: Option<String> = sqlx::query_scalar("SELECT postgis_lib_version()")
            .fetch_one(&self.pool)
            .await
            .ok();
        let found = found.unwrap_or_else(|| "(not installed)".into());
        let mut parts = found.split('.').map(|p| p.parse::<u32>().unwrap_or(0));
        let v = (parts.next().unwrap_or(0), parts.next().unwrap_or(0));
        if v < MIN_POSTGIS {
            return Err(StoreError::PostgisTooOld { found });
        }
        Ok(found)
    }

    /// Advice when the server's autovacuum visits less often than every 10 s (PostgreSQL's
    /// default is a minute) or is off: dead defect versions and statistics that lag a
    /// growing site then slow every report (half the ingest benchmark's throughput,
    /// docs/BENCHMARKS.md). Advice, not an error: the service is correct either way.
    pub async fn autovacuum_advice(&self) -> Option<String> {
        let settings: Result<(String, i64), _> = sqlx::query_as(
            "SELECT current_setting('autovacuum'),
                    (SELECT setting::bigint FROM pg_settings WHERE name = 'autovacuum_naptime')",
        )
        .fetch_one(&self.pool)
        .await;
        match settings {
            Ok((on, _)) if on != "on" => Some(
                "autovacuum is off on this PostgreSQL server: ingest slows as defect rows are \
                 rewritten and statistics go stale (README, \"The service\")"
                    .into(),
            ),
            Ok((_, naptime_s)) if naptime_s > 10 => Some(format!(
                "autovacuum_naptime is {naptime_s} s on this PostgreSQL server: busy sites ingest \
                 slower until autovacuum visits; set autovacuum_naptime = 10s (README, \"The service\")"
            )),
            Ok(_) => None,
            Err(e) => {
                tracing::debug!(error = %e, "could not read the autovacuum settings");
                None
            }
        }
    }

    /// The pool, for transactions.
    pub fn pool(&self) -> &PgPool {
        &self.pool
    }
}

impl Store for PgStore {
    type Tx = PgTx;

    fn backend(&self) -> &'static str {
        "postgis"
    }

    /// Applies the migrations in `migrations/`, then checks the PostGIS version.
    async fn migrate(&self) -> Result<String, StoreError> {
        super::migrations::migrator(super::migrations::POSTGIS)
            .run(&self.pool)
            .await?;
        self.check_postgis().await
    }

    /// Whether the database answers.
    async fn ping(&self) -> bool {
        sqlx::query("SELECT 1").execute(&self.pool).await.is_ok()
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

    async fn defect_detail(
        &self,
        site_id: &str,
        defect_id: &str,
    ) -> Result<Option<(String, Result<DefectDetail, String>)>, StoreError> {
        serving::defect_detail(self, site_id, defect_id).await
    }

    async fn revoke_token(&self, token_id: &str) -> Result<(), StoreError> {
        tokens::revoke_token(self, token_id).await
    }

    async fn begin(&self) -> Result<PgTx, StoreError> {
        Ok(PgTx(
            self.pool.begin().await.doing("starting a transaction")?,
        ))
    }

    async fn site_exists(&self, site_id: &str) -> Result<bool, StoreError> {
        sites::site_exists(&self.pool, site_id).await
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
        ingest::insert_rejected(
            &self.pool, site_id, uav_id, transport, raw, reason, problems,
        )
        .await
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
    ) -> Result<Vec<(String, chrono::DateTime<chrono::Utc>, i64)>, StoreError> {
        ingest::report_status(&self.pool, uav_id, report_id).await
    }

    async fn site_detail(&self, site_id: &str) -> Result<Option<SiteDetail>, StoreError> {
        sites::site_detail(&self.pool, site_id).await
    }

    async fn list_sites(&self, only: Option<&[String]>) -> Result<Vec<SiteItem>, StoreError> {
        sites::list_sites(&self.pool, only).await
    }

    async fn flights(&self, site_id: &str, uav: Option<&str>) -> Result<Vec<Flight>, StoreError> {
        sites::flights(&self.pool, site_id, uav).await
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
             WHERE site_id = $1 AND inspection_id = $2 AND flight_id = $3 AND ($4::text IS NULL OR uav_id = $4)",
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
        webhooks::create_webhook(&self.pool, w).await
    }

    async fn webhooks(&self) -> Result<Vec<WebhookInfo>, StoreError> {
        webhooks::webhooks(&self.pool).await
    }

    async fn delete_webhook(&self, webhook_id: &str) -> Result<(), StoreError> {
        webhooks::delete_webhook(&self.pool, webhook_id).await
    }
    async fn set_webhook_disabled(
        &self,
        webhook_id: &str,
        disabled_reason: Option<&str>,
    ) -> Result<(), StoreError> {
        webhooks::set_webhook_disabled(&self.pool, webhook_id, disabled_reason).await
    }

    async fn claim_deliveries(
        &self,
        limit: i64,
        lease: std::time::Duration,
    ) -> Result<Vec<Delivery>, StoreError> {
        webhooks::claim_deliveries(&self.pool, limit, lease).await
    }

    async fn delivery_done(&self, d: &Delivery, status: u16) -> Result<(), StoreError> {
        webhooks::delivery_done(&self.pool, d, status).await
    }

    async fn delivery_failed(
        &self,
        d: &Delivery,
        status: Option<u16>,
        error: &str,
        retry_at: Option<chrono::DateTime<chrono::Utc>>,
    ) -> Result<(), StoreError> {
        webhooks::delivery_failed(&self.pool, d, status, error, retry_at).await
    }

    async fn inspections(&self, site_id: &str) -> Result<Vec<InspectionRow>, StoreError> {
        sites::inspections(&self.pool, site_id).await
    }

    async fn inspection_sightings(
        &self,
        site_id: &str,
        inspection_ids: &[String],
    ) -> Result<Vec<InspectionSighting>, StoreError> {
        sites::inspection_sightings(&self.pool, site_id, inspection_ids).await
    }

    async fn inspection_coverage(
        &self,
        site_id: &str,
        inspection_id: &str,
    ) -> Result<Vec<Vec<LatLon>>, StoreError> {
        sites::inspection_coverage(&self.pool, site_id, inspection_id).await
    }

    async fn group_flights(
        &self,
        site_id: &str,
        inspection_id: &str,
        name: Option<&str>,
        created_by: &str,
        flights: &[(String, String)],
    ) -> Result<Grouped, StoreError> {
        sites::group_flights(
            &self.pool,
            site_id,
            inspection_id,
            name,
            created_by,
            flights,
        )
        .await
    }

    async fn uavs(&self, site_id: &str) -> Result<Vec<Uav>, StoreError> {
        sites::uavs(&self.pool, site_id).await
    }

    async fn alarms(
        &self,
        site_id: &str,
        after_seq: i64,
        limit: i64,
    ) -> Result<Vec<AlarmEvent>, StoreError> {
        sites::alarms(&self.pool, site_id, after_seq, limit).await
    }

    async fn scada_summary(&self, site_id: &str) -> Result<Option<ScadaSummary>, StoreError> {
        sites::scada_summary(&self.pool, site_id).await
    }
    async fn open_defect_counts(&self) -> Result<Vec<OpenDefectCount>, StoreError> {
        sites::open_defect_counts(self).await
    }

    async fn list_defects(&self, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError> {
        serving::list(&self.pool, site_id, q).await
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

    async fn sites_of(&self, defect_id: &str) -> Result<Vec<String>, StoreError> {
        serving::sites_of(&self.pool, defect_id).await
    }

    async fn change_status(&self, c: &StatusChange<'_>) -> Result<StatusOutcome, StoreError> {
        serving::change_status(&self.pool, c).await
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

/// Appends a status change to a defect's audit trail.
pub(super) async fn log_change(
    tx: &mut sqlx::PgConnection,
    site_id: &str,
    defect_id: &str,
    e: AuditEntry<'_>,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO defect_status_changes (site_id, defect_id, change_seq, actor, token_id, from_status, to_status, comment, report_id)
         SELECT $1, $2, COALESCE(max(change_seq), 0) + 1, $3, $4, $5, $6, $7, $8
         FROM defect_status_changes WHERE site_id = $1 AND defect_id = $2",
    )
    .bind(site_id)
    .bind(defect_id)
    .bind(e.actor)
    .bind(e.token_id)
    .bind(e.from)
    .bind(e.to)
    .bind(e.comment)
    .bind(e.report_id)
    .execute(&mut *tx)
    .await
    .doing("recording the status change")?;
    Ok(())
}

/// Parses a 2D WKB polygon (`ST_AsBinary`) into its exterior ring, open, as [lat, lon];
/// `None` when the bytes are not one. Several times cheaper than WKT for the exports.
pub(crate) fn parse_polygon_wkb(b: &[u8]) -> Option<Vec<LatLon>> {
    let little = match b.first()? {
        0 => false,
        1 => true,
        _ => return None,
    };
    let u32_at = |i: usize| -> Option<u32> {
        let x: [u8; 4] = b.get(i..i + 4)?.try_into().ok()?;
        Some(if little {
            u32::from_le_bytes(x)
        } else {
            u32::from_be_bytes(x)
        })
    };
    let f64_at = |i: usize| -> Option<f64> {
        let x: [u8; 8] = b.get(i..i + 8)?.try_into().ok()?;
        Some(if little {
            f64::from_le_bytes(x)
        } else {
            f64::from_be_bytes(x)
        })
    };
    if u32_at(1)? != 3 || u32_at(5)? == 0 {
        return None; // not a 2D Polygon, or an empty one
    }
    let n = u32_at(9)? as usize;
    let mut ring = Vec::with_capacity(n);
    for k in 0..n {
        let at = 13 + 16 * k;
        ring.push(LatLon::new(f64_at(at + 8)?, f64_at(at)?));
    }
    if ring.len() > 1 && ring.first() == ring.last() {
        ring.pop();
    }
    Some(ring)
}

/// Appends alarm events with the site's next sequence numbers.
pub async fn journal(
    tx: &mut PgConnection,
    site_id: &str,
    events: &[JournalEvent],
) -> Result<(), StoreError> {
    if events.is_empty() {
        return Ok(());
    }
    let kinds: Vec<&str> = events.iter().map(|e| e.kind.name()).collect();
    let ids: Vec<&str> = events.iter().map(|e| e.defect_id.as_str()).collect();
    let payloads: Vec<Value> = events.iter().map(JournalEvent::payload).collect();
    // Reserving the sequence numbers and writing the events is one statement; the UPDATE
    // takes the site row's lock, so sequences are gap-free and strictly increasing.
    sqlx::query(
        // Each event also goes into the outbox of every enabled webhook that takes it, in
        // the same statement: a committed event is never lost to its subscribers.
        "WITH s AS (UPDATE sites SET alarm_seq = alarm_seq + $2 WHERE site_id = $1 RETURNING alarm_seq),
         a AS (
            INSERT INTO alarm_journal (site_id, seq, event, defect_id, payload)
            SELECT $1, s.alarm_seq - $2 + x.n, x.e, x.d, x.p
            FROM s, UNNEST($3::text[], $4::text[], $5::jsonb[]) WITH ORDINALITY AS x(e, d, p, n)
            RETURNING site_id, seq, event)
         INSERT INTO webhook_outbox (webhook_id, site_id, seq)
         SELECT w.webhook_id, a.site_id, a.seq FROM a JOIN webhooks w
           ON w.disabled_at IS NULL
          AND (cardinality(w.events) = 0 OR a.event = ANY(w.events))
          AND (cardinality(w.site_ids) = 0 OR a.site_id = ANY(w.site_ids))",
    )
    .bind(site_id)
    .bind(events.len() as i64)
    .bind(&kinds)
    .bind(&ids)
    .bind(&payloads)
    .execute(&mut *tx)
    .await
    .doing("writing the alarm journal")?;
    Ok(())
}

/// One entry of a defect's audit trail.
pub(super) struct AuditEntry<'a> {
    pub(super) from: &'a str,
    pub(super) to: &'a str,
    pub(super) actor: &'a str,
    pub(super) token_id: Option<&'a str>,
    pub(super) comment: Option<&'a str>,
    pub(super) report_id: Option<&'a str>,
}
