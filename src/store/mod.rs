//! The PostGIS store: connection, migrations, the PostGIS version check, and the SQL of
//! sites, UAVs and tokens. The report transaction's SQL is in [`reports`].
//!
//! Geometry travels as WKT text built here and parsed by PostGIS (`ST_GeogFromText`), so
//! no geometry type crosses the driver; coordinates are written `lon lat` as WKT requires.

pub mod copy;
pub mod defects;
pub mod reports;
pub mod sites;

use crate::auth::{Principal, Role};
use chrono::{DateTime, Utc};
use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::Row;
use std::time::Duration;

/// Oldest PostGIS accepted: 3.0 (geography functions and `ST_MakeValid` behaviour relied on).
pub const MIN_POSTGIS: (u32, u32) = (3, 0);

/// Store errors, each naming what it was doing.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Could not connect.
    #[error("while connecting to the database at {url}: {source}")]
    Connect {
        /// The URL, password redacted.
        url: String,
        /// The driver's error.
        source: sqlx::Error,
    },
    /// Migrations failed.
    #[error("while migrating the database: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// PostGIS is missing or too old.
    #[error("PostGIS {found} is too old or missing: pvfleet needs PostGIS {}.{} or newer", MIN_POSTGIS.0, MIN_POSTGIS.1)]
    PostgisTooOld {
        /// What the server reported.
        found: String,
    },
    /// A query failed.
    #[error("while {doing}: {source}")]
    Query {
        /// What was being done.
        doing: &'static str,
        /// The driver's error.
        source: sqlx::Error,
    },
    /// A row that must exist does not.
    #[error("{0}")]
    NotFound(String),
    /// A row that must not exist does.
    #[error("{0}")]
    Conflict(String),
}

/// Attaches what was being done to a driver error.
pub trait Doing<T> {
    /// Maps the error into [`StoreError::Query`].
    fn doing(self, doing: &'static str) -> Result<T, StoreError>;
}

impl<T> Doing<T> for Result<T, sqlx::Error> {
    fn doing(self, doing: &'static str) -> Result<T, StoreError> {
        self.map_err(|source| StoreError::Query { doing, source })
    }
}

/// A site as stored.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Site {
    /// Id.
    pub site_id: String,
    /// Display name.
    pub name: String,
    /// DBSCAN radius, metres.
    pub eps_m: f64,
    /// DBSCAN minimum neighbourhood.
    pub min_pts: i32,
    /// Reports consolidated so far.
    pub consolidation_seq: i64,
    /// Observations held.
    pub observation_count: i64,
}

/// A token as listed (never with its secret).
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct TokenInfo {
    /// Public id.
    pub token_id: String,
    /// Role.
    pub role: Role,
    /// Bound UAV (ingest tokens).
    pub uav_id: Option<String>,
    /// Bound sites.
    pub site_ids: Vec<String>,
    /// Free text.
    pub label: Option<String>,
    /// Created.
    pub created_at: DateTime<Utc>,
    /// Expires.
    pub expires_at: Option<DateTime<Utc>>,
    /// Revoked.
    pub revoked_at: Option<DateTime<Utc>>,
}

/// A token to store: its id, the hash of its secret, and its rights.
#[derive(Debug, Clone)]
pub struct TokenRow<'a> {
    /// Public id.
    pub token_id: &'a str,
    /// SHA-256 of the secret.
    pub secret_hash: &'a [u8],
    /// Role.
    pub role: Role,
    /// Bound UAV (ingest tokens).
    pub uav_id: Option<&'a str>,
    /// Bound sites.
    pub site_ids: &'a [String],
    /// Free text.
    pub label: Option<&'a str>,
    /// Expiry.
    pub expires_at: Option<DateTime<Utc>>,
}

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

    /// The pool, for transactions.
    pub fn pool(&self) -> &PgPool {
        &self.pool
    }

    /// Applies the migrations in `migrations/`, then checks the PostGIS version.
    pub async fn migrate(&self) -> Result<String, StoreError> {
        sqlx::migrate!("./migrations").run(&self.pool).await?;
        self.check_postgis().await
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

    /// Whether the database answers.
    pub async fn ping(&self) -> bool {
        sqlx::query("SELECT 1").execute(&self.pool).await.is_ok()
    }

    /// Creates a site.
    pub async fn create_site(
        &self,
        site_id: &str,
        name: &str,
        eps_m: f64,
        min_pts: i32,
    ) -> Result<Site, StoreError> {
        let r = sqlx::query(
            "INSERT INTO sites (site_id, name, eps_m, min_pts) VALUES ($1, $2, $3, $4)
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
    pub async fn site(&self, site_id: &str) -> Result<Option<Site>, StoreError> {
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
    pub async fn register_uav(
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
    pub async fn insert_token(&self, t: &TokenRow<'_>) -> Result<(), StoreError> {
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
    pub async fn authenticate(&self, token: &str) -> Result<Option<Principal>, StoreError> {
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
        let Some(r) = row else {
            // Spend the same hashing work as for a known id.
            let _ = crate::auth::secret_matches(secret, &[0u8; 32]);
            return Ok(None);
        };
        let hash: Vec<u8> = r.get(0);
        let live: bool = r.get(4);
        if !crate::auth::secret_matches(secret, &hash) || !live {
            return Ok(None);
        }
        let role: String = r.get(1);
        Ok(Role::parse(&role).map(|role| Principal {
            token_id: id.to_string(),
            role,
            uav_id: r.get(2),
            site_ids: r.get(3),
        }))
    }

    /// Every token, newest first.
    pub async fn list_tokens(&self) -> Result<Vec<TokenInfo>, StoreError> {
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
    pub async fn defect_detail(
        &self,
        defect_id: &str,
    ) -> Result<Option<(String, Result<serde_json::Value, String>)>, StoreError> {
        let q = format!(
            "SELECT d.site_id, d.merged_into,
                    {} || jsonb_build_object('polygon', ST_AsGeoJSON(d.polygon)::jsonb)
             FROM defects d WHERE d.defect_id = $1 LIMIT 1",
            defects::DEFECT_JSON
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(q))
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
    pub async fn revoke_token(&self, token_id: &str) -> Result<(), StoreError> {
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
}
