//! Where pvfleet keeps its data, laid out by backend:
//!
//! - [`traits`]: the interface, [`Store`] and its site transaction [`SiteTx`];
//! - [`types`]: what crosses it, the same for both backends (rows, queries, pages, events);
//! - [`any`]: [`AnyStore`], the backend chosen at start, the one place naming both;
//! - [`postgres`] and [`sqlite`]: each backend, in the same four files by job: `ingest`
//!   (a report's transaction, rejected reports), `serving` (the defect list, detail,
//!   exports, status changes), `sites` (sites, UAVs, flights, SCADA, the map extent) and
//!   `tokens`; each backend's `mod.rs` holds its connection and the `Store` impl, which
//!   only hands each call to its job's file;
//! - [`migrations`]: the embedded schema of both.
//!
//! Files inside one backend's folder import each other through its `mod.rs` (`use
//! super::*`): the folder is one unit, its helpers shared by its jobs; no backend imports the
//! other.

pub mod any;
pub mod migrations;
pub mod postgres;
pub mod sqlite;
pub mod traits;
pub mod types;

pub use any::{AnyStore, AnyTx};
pub use postgres::PgStore;
pub use sqlite::SqliteStore;
pub use traits::{summarise_defects, GradeRow, SiteTx, StatusChange, Store, REJECTED_KEPT_BYTES};
pub use types::*;

use crate::auth::Role;
use chrono::{DateTime, Utc};

/// Oldest PostGIS accepted: 3.0 (geography functions and `ST_MakeValid` behaviour relied on).
pub const MIN_POSTGIS: (u32, u32) = (3, 0);

/// The expression of a site's version ([`Store::site_version`]), the same in both
/// backends' SQL: every column whose change can change what the site's lists show. (A macro
/// so that each backend's statement stays one static string.)
macro_rules! site_version_sql {
    ($placeholder:literal) => {
        concat!(
            "SELECT consolidation_seq || '/' || alarm_seq || '/' || layout_version || '/' || eps_m || '/' || min_pts || '/' || consolidation || '/' || split || '/' || pos_sigma_m || '/' || coa2_delta_t_k || '/' || coa3_delta_t_k || '/' || module_power_w || '/' || defect_id_scheme || '/' || name FROM sites WHERE site_id = ",
            $placeholder
        )
    };
}
pub(crate) use site_version_sql;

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
    /// A passing state that the same request, sent again, gets past: the caller should
    /// retry (HTTP 503 with `Retry-After`; MQTT: not acked, retried).
    #[error("{0}")]
    Busy(String),
    /// Stored data does not read back as what this version wrote (a fault to look into,
    /// not the caller's).
    #[error("{0}")]
    Corrupt(String),
}

/// Everything a streaming read (`read(sender)`: `stream_defects`, `stream_modules`, …)
/// sends, collected, for the few callers that need it whole (a PDF, a comparison map).
pub async fn collected<T, Fut>(
    read: impl FnOnce(tokio::sync::mpsc::Sender<T>) -> Fut,
) -> Result<Vec<T>, StoreError>
where
    Fut: std::future::Future<Output = Result<(), StoreError>>,
{
    let (tx, mut rx) = tokio::sync::mpsc::channel(1024);
    let read = read(tx);
    let collect = async {
        let mut out = Vec::new();
        while let Some(x) = rx.recv().await {
            out.push(x);
        }
        out
    };
    let (read, out) = tokio::join!(read, collect);
    read?;
    Ok(out)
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

/// A token row as the backends read it for [`Store::authenticate`]: its secret's hash,
/// role, UAV, sites, and whether it is live (not revoked, not expired).
pub(crate) struct StoredToken {
    pub(crate) secret_hash: Vec<u8>,
    pub(crate) role: String,
    pub(crate) uav_id: Option<String>,
    pub(crate) site_ids: Vec<String>,
    pub(crate) live: bool,
}

/// The principal token `id` with `secret` stands for, given its stored row (`None`: no such
/// id). An unknown id spends the same hashing work as a known one, so timing does not tell
/// them apart; a wrong secret, a dead token or an unknown role is `None` alike.
pub(crate) fn principal_of(
    id: &str,
    secret: &str,
    stored: Option<StoredToken>,
) -> Option<crate::auth::Principal> {
    let Some(t) = stored else {
        let _ = crate::auth::secret_matches(secret, &[0u8; 32]);
        return None;
    };
    if !crate::auth::secret_matches(secret, &t.secret_hash) || !t.live {
        return None;
    }
    Role::parse(&t.role).map(|role| crate::auth::Principal {
        token_id: id.to_string(),
        role,
        uav_id: t.uav_id,
        site_ids: t.site_ids,
    })
}
