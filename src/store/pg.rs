//! The PostGIS store: [`PgStore`] implements [`Store`] and [`PgTx`] implements [`SiteTx`]
//! over the SQL in [`super::reports`], [`super::defects`] and [`super::sites`].
//!
//! Geometry travels as WKT text built here and parsed by PostGIS (`ST_GeogFromText`), so
//! no geometry type crosses the driver; coordinates are written `lon lat` as WKT requires.

use super::backend::{GradeRow, SiteTx, StatusChange, Store};
use super::defects::{self, DefectPage, DefectQuery, StatusOutcome};
use super::reports::{
    self, polygon_wkt, CoverageRow, EvidenceRow, LockedSite, NewObservation, Precheck, ReplayRow,
    StoredReport,
};
use super::sites::{self, AlarmEvent, ScadaSummary};
use super::{Doing, Site, StoreError, TokenInfo, TokenRow, MIN_POSTGIS};
use crate::auth::{Principal, Role};
use pvfleet_core::export::svg::MapBounds;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::journal::JournalEvent;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::merge::{DefectAccumulator, DefectSummary, Observation};
use pvfleet_core::neighbourhood::Probe;
use serde_json::Value;
use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::Row;
use std::collections::HashMap;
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

    /// Creates a site.
    async fn create_site(
        &self,
        site_id: &str,
        name: &str,
        eps_m: f64,
        min_pts: i32,
    ) -> Result<Site, StoreError> {
        let r = sqlx::query(
            "INSERT INTO sites (site_id, name, eps_m, min_pts, split) VALUES ($1, $2, $3, $4, 'statistical')
             ON CONFLICT (site_id) DO NOTHING",
        )
        .bind(site_id)
        .bind(name)
        .bind(eps_m)
        .bind(min_pts)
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

    /// A site, if it exists.
    async fn site(&self, site_id: &str) -> Result<Option<Site>, StoreError> {
        let row = sqlx::query(
            "SELECT site_id, name, eps_m, min_pts, consolidation_seq, observation_count
             FROM sites WHERE site_id = $1",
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

    /// Registers a UAV on a site (idempotent).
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
            "INSERT INTO uavs (site_id, uav_id, model) VALUES ($1, $2, $3)
             ON CONFLICT (site_id, uav_id) DO UPDATE SET model = COALESCE(EXCLUDED.model, uavs.model)",
        )
        .bind(site_id)
        .bind(uav_id)
        .bind(model)
        .execute(&self.pool)
        .await
        .doing("registering a UAV")?;
        Ok(())
    }

    /// Stores a new token's hash and rights.
    async fn insert_token(&self, t: &TokenRow<'_>) -> Result<(), StoreError> {
        for s in t.site_ids {
            if self.site(s).await?.is_none() {
                return Err(StoreError::NotFound(format!("site {s} does not exist")));
            }
        }
        sqlx::query(
            "INSERT INTO tokens (token_id, secret_hash, role, uav_id, site_ids, label, expires_at)
             VALUES ($1, $2, $3, $4, $5, $6, $7)",
        )
        .bind(t.token_id)
        .bind(t.secret_hash)
        .bind(t.role.as_str())
        .bind(t.uav_id)
        .bind(t.site_ids)
        .bind(t.label)
        .bind(t.expires_at)
        .execute(&self.pool)
        .await
        .doing("storing a token")?;
        Ok(())
    }

    /// The principal a presented token stands for; `None` when it is unknown, wrong,
    /// revoked or expired (the caller cannot tell which, on purpose).
    async fn authenticate(&self, token: &str) -> Result<Option<Principal>, StoreError> {
        let Some((id, secret)) = crate::auth::split(token) else {
            return Ok(None);
        };
        let row = sqlx::query(
            "SELECT secret_hash, role, uav_id, site_ids, revoked_at IS NULL AND (expires_at IS NULL OR expires_at > now())
             FROM tokens WHERE token_id = $1",
        )
        .bind(id)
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
                site_ids: r.get(3),
                live: r.get(4),
            }),
        ))
    }

    /// Every token, newest first.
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
                Some(TokenInfo {
                    token_id: r.get(0),
                    role: Role::parse(&role)?,
                    uav_id: r.get(2),
                    site_ids: r.get(3),
                    label: r.get(4),
                    created_at: r.get(5),
                    expires_at: r.get(6),
                    revoked_at: r.get(7),
                })
            })
            .collect())
    }

    /// A defect as JSON with its observations (capture order, at most 1,000) and the
    /// defects merged into it; or, for a defect that was merged away, `Err(survivor)`.
    /// `None` when no defect has that id. Also returns the defect's site.
    async fn defect_detail(
        &self,
        site_id: &str,
        defect_id: &str,
    ) -> Result<Option<(String, Result<serde_json::Value, String>)>, StoreError> {
        let q = format!(
            "SELECT d.site_id, d.merged_into,
                    {} || jsonb_build_object('polygon', ST_AsGeoJSON(d.polygon)::jsonb)
             FROM defects d WHERE d.site_id = $1 AND d.defect_id = $2",
            defects::DEFECT_JSON
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(site_id)
            .bind(defect_id)
            .fetch_optional(&self.pool)
            .await
            .doing("reading a defect")?;
        let Some(r) = row else { return Ok(None) };
        let site: String = r.get(0);
        if let Some(survivor) = r.get::<Option<String>, _>(1) {
            return Ok(Some((site, Err(survivor))));
        }
        let mut detail: serde_json::Value = r.get(2);
        let obs: Vec<serde_json::Value> = sqlx::query_scalar(
            "SELECT jsonb_build_object('uav', o.uav_id, 'report_id', o.report_id, 'flight_id', o.flight_id,
                'detection_id', o.detection_id, 'class', o.class, 'label', o.label, 'conf', o.conf, 'temp_c', o.temp_c,
                'centroid_wgs84', jsonb_build_array(ST_Y(o.centroid::geometry), ST_X(o.centroid::geometry)),
                'captured_utc', o.captured_at, 'media', o.media, 'module_id', m.module_id)
             FROM observations o
             LEFT JOIN site_modules m ON m.site_id = o.site_id AND m.module_idx = o.module_idx
             WHERE o.site_id = $1 AND o.defect_id = $2 ORDER BY o.captured_at, o.obs_seq LIMIT 1000",
        )
        .bind(&site)
        .bind(defect_id)
        .fetch_all(&self.pool)
        .await
        .doing("reading a defect's observations")?;
        let merges: Vec<serde_json::Value> = sqlx::query_scalar(
            "SELECT jsonb_build_object('from', from_defect, 'merged_at', merged_at, 'reason', reason, 'report_id', report_id)
             FROM defect_merges WHERE site_id = $1 AND into_defect = $2 ORDER BY merged_at",
        )
        .bind(&site)
        .bind(defect_id)
        .fetch_all(&self.pool)
        .await
        .doing("reading a defect's merges")?;
        let history = defects::status_history(&self.pool, &site, defect_id).await?;
        detail["observation_list"] = serde_json::Value::Array(obs);
        detail["merged_from"] = serde_json::Value::Array(merges);
        detail["status_history"] = serde_json::Value::Array(history);
        Ok(Some((site, Ok(detail))))
    }

    /// Revokes a token; an unknown id is an error.
    async fn revoke_token(&self, token_id: &str) -> Result<(), StoreError> {
        let r = sqlx::query(
            "UPDATE tokens SET revoked_at = COALESCE(revoked_at, now()) WHERE token_id = $1",
        )
        .bind(token_id)
        .execute(&self.pool)
        .await
        .doing("revoking a token")?;
        if r.rows_affected() == 0 {
            return Err(StoreError::NotFound(format!("no token {token_id}")));
        }
        Ok(())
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
        sqlx::query_scalar("SELECT site_id FROM sites WHERE defect_id_scheme < $1 ORDER BY site_id")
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
        reports::insert_rejected(
            &self.pool, site_id, uav_id, transport, raw, reason, problems,
        )
        .await
    }

    async fn prune_rejected(
        &self,
        before: chrono::DateTime<chrono::Utc>,
        keep: i64,
    ) -> Result<u64, StoreError> {
        let old = sqlx::query("DELETE FROM rejected_reports WHERE received_at < $1")
            .bind(before)
            .execute(&self.pool)
            .await
            .doing("forgetting old rejected reports")?
            .rows_affected();
        let over = sqlx::query(
            "DELETE FROM rejected_reports WHERE rejected_id <= (
               SELECT rejected_id FROM rejected_reports ORDER BY rejected_id DESC OFFSET $1 LIMIT 1)",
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
    ) -> Result<Vec<(String, chrono::DateTime<chrono::Utc>, i64)>, StoreError> {
        reports::report_status(&self.pool, uav_id, report_id).await
    }

    async fn site_detail(&self, site_id: &str) -> Result<Option<Value>, StoreError> {
        sites::site_detail(&self.pool, site_id).await
    }

    async fn list_sites(&self, only: Option<&[String]>) -> Result<Vec<Value>, StoreError> {
        sites::list_sites(&self.pool, only).await
    }

    async fn flights(&self, site_id: &str, uav: Option<&str>) -> Result<Vec<Value>, StoreError> {
        sites::flights(&self.pool, site_id, uav).await
    }

    async fn uavs(&self, site_id: &str) -> Result<Vec<Value>, StoreError> {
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

    async fn list_defects(&self, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError> {
        defects::list(&self.pool, site_id, q).await
    }

    async fn stream_defects(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectSummary>,
    ) -> Result<(), StoreError> {
        use futures_util::TryStreamExt;
        let mut query = defects::summary_query(site_id, q);
        let mut rows = query.build().fetch(&self.pool);
        while let Some(row) = rows.try_next().await.doing("reading defects")? {
            if out.send(defects::summary_from_row(&row)).await.is_err() {
                break;
            }
        }
        Ok(())
    }

    async fn sites_of(&self, defect_id: &str) -> Result<Vec<String>, StoreError> {
        defects::sites_of(&self.pool, defect_id).await
    }

    async fn change_status(&self, c: &StatusChange<'_>) -> Result<StatusOutcome, StoreError> {
        defects::change_status(&self.pool, c).await
    }

    async fn site_version(&self, site_id: &str) -> Result<Option<String>, StoreError> {
        sqlx::query_scalar(super::site_version_sql!("$1"))
            .bind(site_id)
            .fetch_optional(&self.pool)
            .await
            .doing("reading the site's version")
    }

    async fn site_extent(&self, site_id: &str) -> Result<Option<MapBounds>, StoreError> {
        let row = sqlx::query(
            "SELECT ST_XMin(e), ST_YMin(e), ST_XMax(e), ST_YMax(e) FROM (
               SELECT ST_Extent(g) AS e FROM (
                 SELECT d.polygon::geometry AS g FROM defects d
                   WHERE d.site_id = $1 AND d.merged_into IS NULL
                 UNION ALL SELECT m.footprint::geometry FROM site_modules m WHERE m.site_id = $1
                 UNION ALL SELECT s.boundary::geometry FROM sites s
                   WHERE s.site_id = $1 AND s.boundary IS NOT NULL) parts) x",
        )
        .bind(site_id)
        .fetch_one(&self.pool)
        .await
        .doing("measuring the site's extent")?;
        let v: [Option<f64>; 4] = [row.get(0), row.get(1), row.get(2), row.get(3)];
        Ok(match v {
            [Some(min_lon), Some(min_lat), Some(max_lon), Some(max_lat)] => Some(MapBounds {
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
        let mut modules = sqlx::query(
            "SELECT ST_AsBinary(footprint) FROM site_modules
             WHERE site_id = $1
               AND footprint && ST_MakeEnvelope($2, $3, $4, $5, 4326)::geography
             ORDER BY module_idx",
        )
        .bind(site_id)
        .bind(b.min_lon)
        .bind(b.min_lat)
        .bind(b.max_lon)
        .bind(b.max_lat)
        .fetch(&self.pool);
        while let Some(row) = modules
            .try_next()
            .await
            .doing("reading the module layout")?
        {
            let ring = reports::parse_polygon_wkb(row.get(0)).unwrap_or_default();
            if out.send(ring).await.is_err() {
                break;
            }
        }
        Ok(())
    }
}

/// A PostgreSQL write transaction.
pub struct PgTx(pub sqlx::Transaction<'static, sqlx::Postgres>);

impl SiteTx for PgTx {
    async fn lock_site(&mut self, site_id: &str) -> Result<Option<LockedSite>, StoreError> {
        reports::lock_site(&mut self.0, site_id).await
    }

    async fn load_layout(&mut self, site_id: &str) -> Result<Option<ModuleLayout>, StoreError> {
        reports::load_layout(&mut self.0, site_id).await
    }

    async fn precheck(
        &mut self,
        site_id: &str,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Precheck, StoreError> {
        reports::precheck(&mut self.0, site_id, uav_id, report_id).await
    }

    async fn observations_since(
        &mut self,
        site_id: &str,
        from_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError> {
        reports::observations_since(&mut self.0, site_id, from_obs_seq).await
    }

    async fn observations_near(
        &mut self,
        site_id: &str,
        probes: &[Probe],
        before_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError> {
        reports::observations_near(&mut self.0, site_id, probes, before_obs_seq).await
    }

    async fn observations_by_seq(
        &mut self,
        site_id: &str,
        obs_seqs: &[i64],
    ) -> Result<Vec<ReplayRow>, StoreError> {
        reports::observations_by_seq(&mut self.0, site_id, obs_seqs).await
    }

    async fn insert_observations(
        &mut self,
        site_id: &str,
        consolidation_seq: i64,
        rows: &[NewObservation],
    ) -> Result<(), StoreError> {
        reports::insert_observations(&mut self.0, site_id, consolidation_seq, rows).await
    }

    async fn record_merges(
        &mut self,
        site_id: &str,
        merges: &[(String, String)],
        reason: &str,
        report_id: Option<&str>,
    ) -> Result<(), StoreError> {
        reports::record_merges(&mut self.0, site_id, merges, reason, report_id).await
    }

    async fn accumulators(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, DefectAccumulator>, StoreError> {
        reports::accumulators(&mut self.0, site_id, defect_ids).await
    }

    async fn move_observations(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        reports::move_observations(&mut self.0, site_id, moves).await
    }

    async fn defect_members(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<Vec<(String, Observation)>, StoreError> {
        reports::defect_members(&mut self.0, site_id, defect_ids).await
    }

    async fn upsert_defects(
        &mut self,
        site_id: &str,
        defects: &[(&DefectSummary, &DefectAccumulator)],
    ) -> Result<(), StoreError> {
        reports::upsert_defects(&mut self.0, site_id, defects).await
    }

    async fn journal(&mut self, site_id: &str, events: &[JournalEvent]) -> Result<(), StoreError> {
        reports::journal(&mut self.0, site_id, events).await
    }

    async fn reopen_resolved(
        &mut self,
        site_id: &str,
        defect_ids: &[&str],
        report_id: &str,
    ) -> Result<Vec<String>, StoreError> {
        defects::reopen_resolved(&mut self.0, site_id, defect_ids, report_id).await
    }

    async fn insert_report(&mut self, r: &StoredReport<'_>) -> Result<(), StoreError> {
        reports::insert_report(&mut self.0, r).await
    }

    async fn replace_layout(
        &mut self,
        site_id: &str,
        layout: &ModuleLayout,
    ) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM site_modules WHERE site_id = $1")
            .bind(site_id)
            .execute(&mut *self.0)
            .await
            .doing("removing the previous layout")?;
        let idx: Vec<i32> = (0..layout.modules().len() as i32).collect();
        let ids: Vec<&str> = layout.modules().iter().map(|m| m.id.as_str()).collect();
        let wkt: Vec<String> = layout
            .modules()
            .iter()
            .map(|m| polygon_wkt(&m.ring))
            .collect();
        sqlx::query(
            "INSERT INTO site_modules (site_id, module_idx, module_id, footprint)
             SELECT $1, i, m, ST_GeogFromText(w) FROM UNNEST($2::int4[], $3::text[], $4::text[]) AS x(i, m, w)",
        )
        .bind(site_id)
        .bind(&idx)
        .bind(&ids)
        .bind(&wkt)
        .execute(&mut *self.0)
        .await
        .doing("storing the layout")?;
        sqlx::query("UPDATE sites SET layout_version = layout_version + 1 WHERE site_id = $1")
            .bind(site_id)
            .execute(&mut *self.0)
            .await
            .doing("bumping the layout version")?;
        Ok(())
    }

    async fn observation_positions(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT obs_seq, ST_Y(centroid::geometry), ST_X(centroid::geometry) FROM observations
             WHERE site_id = $1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.0)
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
        let seqs: Vec<i64> = modules.iter().map(|m| m.0).collect();
        let idx: Vec<Option<i32>> = modules.iter().map(|m| m.1).collect();
        sqlx::query(
            "UPDATE observations o SET module_idx = x.m FROM UNNEST($2::bigint[], $3::int4[]) AS x(s, m)
             WHERE o.site_id = $1 AND o.obs_seq = x.s",
        )
        .bind(site_id)
        .bind(&seqs)
        .bind(&idx)
        .execute(&mut *self.0)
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
            "UPDATE sites SET eps_m = $2, min_pts = $3, consolidation = $4, split = $5, pos_sigma_m = $6
             WHERE site_id = $1",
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
        .execute(&mut *self.0)
        .await
        .doing("saving the site's settings")?;
        Ok(())
    }

    async fn observation_defects(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, String)>, StoreError> {
        Ok(sqlx::query(
            "SELECT obs_seq, defect_id FROM observations WHERE site_id = $1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.0)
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
            "UPDATE sites SET coa2_delta_t_k = $2, coa3_delta_t_k = $3, module_power_w = COALESCE($4, module_power_w)
             WHERE site_id = $1 RETURNING module_power_w",
        )
        .bind(site_id)
        .bind(coa2_delta_t_k)
        .bind(coa3_delta_t_k)
        .bind(module_power_w)
        .fetch_one(&mut *self.0)
        .await
        .doing("saving the severity settings")
    }

    async fn live_grades(&mut self, site_id: &str) -> Result<Vec<GradeRow>, StoreError> {
        Ok(sqlx::query(
            "SELECT defect_id, class, delta_t_k, coa, temp_peak_c FROM defects
             WHERE site_id = $1 AND merged_into IS NULL ORDER BY defect_id",
        )
        .bind(site_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading the site's defects")?
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3), r.get(4)))
        .collect())
    }

    async fn set_coas(&mut self, site_id: &str, coas: &[(String, i16)]) -> Result<(), StoreError> {
        if coas.is_empty() {
            return Ok(());
        }
        let ids: Vec<&str> = coas.iter().map(|c| c.0.as_str()).collect();
        let values: Vec<i16> = coas.iter().map(|c| c.1).collect();
        sqlx::query(
            "UPDATE defects d SET coa = x.c, updated_at = now() FROM UNNEST($2::text[], $3::int2[]) AS x(i, c)
             WHERE d.site_id = $1 AND d.defect_id = ANY($2::text[]) AND d.defect_id = x.i",
        )
        .bind(site_id)
        .bind(&ids)
        .bind(&values)
        .execute(&mut *self.0)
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
        let old: Vec<&str> = renames.iter().map(|r| r.0.as_str()).collect();
        let new: Vec<&str> = renames.iter().map(|r| r.1.as_str()).collect();
        sqlx::query(
            "UPDATE defects d SET status = o.status, created_at = o.created_at
             FROM UNNEST($2::text[], $3::text[]) AS x(old, new)
             JOIN defects o ON o.site_id = $1 AND o.defect_id = x.old
             WHERE d.site_id = $1 AND d.defect_id = x.new",
        )
        .bind(site_id)
        .bind(&old)
        .bind(&new)
        .execute(&mut *self.0)
        .await
        .doing("carrying renamed defects' status")?;
        sqlx::query(
            "UPDATE defect_status_changes c SET defect_id = x.new
             FROM UNNEST($2::text[], $3::text[]) AS x(old, new)
             WHERE c.site_id = $1 AND c.defect_id = x.old",
        )
        .bind(site_id)
        .bind(&old)
        .bind(&new)
        .execute(&mut *self.0)
        .await
        .doing("carrying renamed defects' status history")?;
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
        let seqs: Vec<i64> = rows.iter().map(|r| r.consolidation_seq).collect();
        let idx: Vec<i32> = rows.iter().map(|r| r.idx).collect();
        let keys: Vec<&str> = rows.iter().map(|r| r.flight_key.as_str()).collect();
        let rings: Vec<Value> = rows.iter().map(CoverageRow::ring_json).collect();
        let boxes: Vec<[f64; 4]> = rows.iter().map(CoverageRow::bbox).collect();
        let col = |k: usize| boxes.iter().map(|b| b[k]).collect::<Vec<f64>>();
        sqlx::query(
            "INSERT INTO report_coverage (site_id, consolidation_seq, idx, flight_key, ring, min_lat, min_lon, max_lat, max_lon)
             SELECT $1, * FROM UNNEST($2::int8[], $3::int4[], $4::text[], $5::jsonb[], $6::float8[], $7::float8[], $8::float8[], $9::float8[])",
        )
        .bind(site_id)
        .bind(&seqs)
        .bind(&idx)
        .bind(&keys)
        .bind(&rings)
        .bind(col(0))
        .bind(col(1))
        .bind(col(2))
        .bind(col(3))
        .execute(&mut *self.0)
        .await
        .doing("keeping a report's coverage")?;
        Ok(())
    }

    async fn coverage_in_boxes(
        &mut self,
        site_id: &str,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<CoverageRow>, StoreError> {
        let col = |k: usize| boxes.iter().map(|b| b[k]).collect::<Vec<f64>>();
        // The box expression is the one report_coverage_box indexes (0011).
        // Driven from the boxes, one index scan each; the site is written so that the
        // primary key cannot serve it (see `observations_near`).
        let rows = sqlx::query(
            "SELECT DISTINCT ON (c.consolidation_seq, c.idx) c.consolidation_seq, c.idx, c.flight_key, c.ring
             FROM UNNEST($2::float8[], $3::float8[], $4::float8[], $5::float8[]) AS b(lat0, lon0, lat1, lon1)
             JOIN report_coverage c
               ON box(point(c.min_lon, c.min_lat), point(c.max_lon, c.max_lat))
                  && box(point(b.lon0, b.lat0), point(b.lon1, b.lat1))
             WHERE coalesce(c.site_id, '') = $1
             ORDER BY c.consolidation_seq, c.idx",
        )
        .bind(site_id)
        .bind(col(0))
        .bind(col(1))
        .bind(col(2))
        .bind(col(3))
        .fetch_all(&mut *self.0)
        .await
        .doing("reading the coverage near a defect")?;
        Ok(rows.iter().map(coverage_row).collect())
    }

    async fn live_defects_in_box(
        &mut self,
        site_id: &str,
        bbox: [f64; 4],
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, ST_Y(centroid::geometry), ST_X(centroid::geometry) FROM defects
             WHERE site_id = $1 AND merged_into IS NULL AND evidence_state <> 'transient'
               AND centroid && ST_MakeEnvelope($3, $2, $5, $4, 4326)::geography",
        )
        .bind(site_id)
        .bind(bbox[0])
        .bind(bbox[1])
        .bind(bbox[2])
        .bind(bbox[3])
        .fetch_all(&mut *self.0)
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
             WHERE site_id = $1 AND defect_id = ANY($2)",
        )
        .bind(site_id)
        .bind(defect_ids)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading defects' evidence")?;
        Ok(rows
            .iter()
            .map(|r| EvidenceRow::stored(r.get(0), r.get(1), r.get(2), r.get(3)))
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
        let ids: Vec<&str> = rows.iter().map(|r| r.defect_id.as_str()).collect();
        let states: Vec<&str> = rows.iter().map(|r| r.state).collect();
        let p: Vec<Option<f64>> = rows.iter().map(|r| r.p_real).collect();
        let covering: Vec<i32> = rows.iter().map(|r| r.flights_covering).collect();
        sqlx::query(
            "UPDATE defects d SET evidence_state = x.s, p_real = x.p, flights_covering = x.c
             FROM UNNEST($2::text[], $3::text[], $4::float8[], $5::int4[]) AS x(i, s, p, c)
             WHERE d.site_id = $1 AND d.defect_id = ANY($2::text[]) AND d.defect_id = x.i",
        )
        .bind(site_id)
        .bind(&ids)
        .bind(&states)
        .bind(&p)
        .bind(&covering)
        .execute(&mut *self.0)
        .await
        .doing("writing defects' evidence")?;
        Ok(())
    }

    async fn set_defect_id_scheme(&mut self, site_id: &str, scheme: i16) -> Result<(), StoreError> {
        sqlx::query("UPDATE sites SET defect_id_scheme = $2 WHERE site_id = $1")
            .bind(site_id)
            .bind(scheme)
            .execute(&mut *self.0)
            .await
            .doing("recording the site's defect id scheme")?;
        Ok(())
    }

    async fn commit(self) -> Result<(), StoreError> {
        self.0.commit().await.doing("committing")
    }
}

/// A [`CoverageRow`] from `consolidation_seq, idx, flight_key, ring`.
fn coverage_row(r: &sqlx::postgres::PgRow) -> CoverageRow {
    CoverageRow {
        consolidation_seq: r.get(0),
        idx: r.get(1),
        flight_key: r.get(2),
        ring: reports::ring_from_json(&r.get::<Value, _>(3)),
    }
}
