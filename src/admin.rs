//! Administration shared by the CLI and the admin endpoints: sites, UAVs, tokens. Input is
//! checked here once, so both paths refuse the same things with the same words.

use crate::auth::Role;
use crate::store::{Site, Store, StoreError};
use pvfleet_core::report::ProblemKind;
use serde::{Deserialize, Serialize};

/// Why an administrative change was refused or failed. The HTTP edge maps it once
/// (`From<AdminError> for AdminError`: a bad field is a 422 naming it); the command line
/// prints it as one line.
#[derive(Debug, thiserror::Error)]
pub enum AdminError {
    /// A bad field of the request.
    #[error("{pointer}: {message}")]
    Field {
        /// JSON pointer of the field (`/eps_m`, `/sites/0`).
        pointer: String,
        /// What is wrong with it.
        kind: ProblemKind,
        /// Why, in words.
        message: String,
    },
    /// The store refused (unknown site, duplicate) or failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// No randomness for a token's secret.
    #[error("no randomness for a token: {0}")]
    Randomness(String),
}

impl AdminError {
    /// A bad field.
    pub fn field(pointer: &str, kind: ProblemKind, message: impl Into<String>) -> AdminError {
        AdminError::Field {
            pointer: pointer.to_string(),
            kind,
            message: message.into(),
        }
    }
}

/// Ids follow the report's rules: non-empty, no `/`, `+`, `#`, control characters or
/// characters XML refuses (they would break every KML and SVG of the site).
pub fn check_id(what: &str, id: &str) -> Result<(), AdminError> {
    if id.trim().is_empty()
        || id.len() > 256
        || id
            .chars()
            .any(|c| pvfleet_core::report::not_xml_text(c) || matches!(c, '/' | '+' | '#'))
    {
        return Err(AdminError::field(
            &format!("/{what}"),
            pvfleet_core::report::ProblemKind::OutOfRange,
            format!(
                "{what} {id:?} must be 1–256 bytes without '/', '+', '#' or control characters"
            ),
        ));
    }
    Ok(())
}

/// A new site's id: 1 to 64 ASCII letters, digits, `.`, `_` or `-`, starting with a letter or
/// digit. Site ids name URLs, MQTT topics and files: `..`, a leading space or a look-alike
/// letter from another script (`РV-PLANT` with a Cyrillic Р) would make a second site that
/// reads like the first. (Sites made before this rule keep their ids.)
pub fn check_site_id(id: &str) -> Result<(), AdminError> {
    let ok = (1..=64).contains(&id.len())
        && id.as_bytes()[0].is_ascii_alphanumeric()
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if !ok {
        return Err(AdminError::field(
            "/site_id",
            pvfleet_core::report::ProblemKind::OutOfRange,
            format!(
                "site_id {id:?} must be 1–64 ASCII letters, digits, '.', '_' or '-', starting with a letter or digit"
            ),
        ));
    }
    Ok(())
}

/// Free text an operator types (a site's name, a UAV's model, a token's label): at most
/// 256 bytes, no control characters or characters XML refuses.
pub fn check_text(field: &str, text: Option<&str>) -> Result<(), AdminError> {
    match text {
        Some(t) if t.len() > 256 || t.chars().any(pvfleet_core::report::not_xml_text) => {
            Err(AdminError::field(
                &format!("/{field}"),
                pvfleet_core::report::ProblemKind::OutOfRange,
                format!(
                    "{field} must be at most 256 bytes without control characters, got {} bytes",
                    t.len()
                ),
            ))
        }
        _ => Ok(()),
    }
}

/// Checks clustering settings: eps within [0.01, 100000] m, min_pts at least 1.
pub fn check_settings(eps_m: Option<f64>, min_pts: Option<i32>) -> Result<(), AdminError> {
    if let Some(eps_m) = eps_m.filter(|e| !(0.01..=100_000.0).contains(e)) {
        return Err(AdminError::field(
            "/eps_m",
            pvfleet_core::report::ProblemKind::OutOfRange,
            format!("eps_m must be within [0.01, 100000], got {eps_m}"),
        ));
    }
    if let Some(min_pts) = min_pts.filter(|m| *m < 1) {
        return Err(AdminError::field(
            "/min_pts",
            pvfleet_core::report::ProblemKind::OutOfRange,
            format!("min_pts must be at least 1, got {min_pts}"),
        ));
    }
    Ok(())
}

/// Whether a consolidation name means module-aware: `module_aware` or `plain`.
pub fn parse_consolidation(name: &str) -> Result<bool, AdminError> {
    match name {
        "module_aware" => Ok(true),
        "plain" => Ok(false),
        other => Err(AdminError::field(
            "/consolidation",
            pvfleet_core::report::ProblemKind::OutOfRange,
            format!("consolidation must be plain or module_aware, not {other:?}"),
        )),
    }
}

/// Whether a split name means the statistical split: `statistical` or `none`.
pub fn parse_split(name: &str) -> Result<bool, AdminError> {
    match name {
        "statistical" => Ok(true),
        "none" => Ok(false),
        other => Err(AdminError::field(
            "/split",
            pvfleet_core::report::ProblemKind::OutOfRange,
            format!("split must be statistical or none, not {other:?}"),
        )),
    }
}

/// Checks a site's default position error, m per axis.
pub fn check_pos_sigma(pos_sigma_m: Option<f64>) -> Result<(), AdminError> {
    let max = pvfleet_core::report::MAX_POS_SIGMA_M;
    match pos_sigma_m {
        Some(s) if !(s > 0.0 && s <= max) => Err(AdminError::field(
            "/pos_sigma_m",
            pvfleet_core::report::ProblemKind::OutOfRange,
            format!("pos_sigma_m must be within (0, {max}] m, got {s}"),
        )),
        _ => Ok(()),
    }
}

/// Creates a site with clustering settings (defaults: the paper's eps 1.0 m, min_pts 2).
pub async fn create_site(
    store: &impl Store,
    site_id: &str,
    name: Option<&str>,
    eps_m: Option<f64>,
    min_pts: Option<i32>,
) -> Result<Site, AdminError> {
    check_site_id(site_id)?;
    check_text("name", name)?;
    check_settings(eps_m, min_pts)?;
    let (eps_m, min_pts) = (eps_m.unwrap_or(1.0), min_pts.unwrap_or(2));
    Ok(store
        .create_site(site_id, name.unwrap_or(site_id), eps_m, min_pts)
        .await?)
}

/// Registers a UAV on a site.
pub async fn register_uav(
    store: &impl Store,
    site_id: &str,
    uav_id: &str,
    model: Option<&str>,
) -> Result<(), AdminError> {
    check_id("uav_id", uav_id)?;
    check_text("model", model)?;
    Ok(store.register_uav(site_id, uav_id, model).await?)
}

/// What a new token may do.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TokenRequest {
    /// Role.
    pub role: Role,
    /// Sites (all but admin need at least one).
    #[serde(default)]
    pub sites: Vec<String>,
    /// UAV (ingest only, required there).
    pub uav: Option<String>,
    /// Free text.
    pub label: Option<String>,
    /// Days until it expires.
    pub expires_in_days: Option<u32>,
}

/// A token just made: the only time its secret is shown.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MadeToken {
    /// The public id (for listing and revoking).
    pub token_id: String,
    /// The bearer token itself.
    pub token: String,
    /// Its role.
    pub role: Role,
}

/// The longest a token may be made to last: ten years.
pub const MAX_TOKEN_DAYS: u32 = 3650;

/// Makes and stores a token.
pub async fn create_token(store: &impl Store, req: &TokenRequest) -> Result<MadeToken, AdminError> {
    use pvfleet_core::report::ProblemKind::{Missing, OutOfRange};
    match (req.role, &req.uav) {
        (Role::Ingest, None) => {
            return Err(AdminError::field(
                "/uav",
                Missing,
                "an ingest token needs its UAV",
            ))
        }
        (Role::Ingest, Some(u)) => check_id("uav", u)?,
        (_, Some(_)) => {
            return Err(AdminError::field(
                "/uav",
                OutOfRange,
                "only ingest tokens are bound to a UAV",
            ))
        }
        _ => {}
    }
    if req.role == Role::Admin && !req.sites.is_empty() {
        // It would be global anyway: refused rather than silently wider than asked.
        return Err(AdminError::field(
            "/sites",
            OutOfRange,
            "an admin token is global: it cannot be bound to sites (use an operator token for one site)",
        ));
    }
    check_text("label", req.label.as_deref())?;
    if req.role != Role::Admin && req.sites.is_empty() {
        return Err(AdminError::field(
            "/sites",
            Missing,
            format!("a {} token needs at least one site", req.role.as_str()),
        ));
    }
    if let Some(d) = req
        .expires_in_days
        .filter(|d| !(1..=MAX_TOKEN_DAYS).contains(d))
    {
        // Found by schemathesis: a huge value overflowed the expiry time and panicked.
        return Err(AdminError::field(
            "/expires_in_days",
            OutOfRange,
            format!("must be within [1, {MAX_TOKEN_DAYS}] days, got {d}"),
        ));
    }
    let t = crate::auth::generate().map_err(|e| AdminError::Randomness(e.to_string()))?;
    let expires = req
        .expires_in_days
        .map(|d| chrono::Utc::now() + chrono::Duration::days(d as i64));
    store
        .insert_token(&crate::store::TokenRow {
            token_id: &t.token_id,
            secret_hash: &t.secret_hash,
            role: req.role,
            uav_id: req.uav.as_deref(),
            site_ids: &req.sites,
            label: req.label.as_deref(),
            expires_at: expires,
        })
        .await?;
    Ok(MadeToken {
        token_id: t.token_id,
        token: t.token,
        role: req.role,
    })
}
