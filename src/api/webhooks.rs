//! The admin API of webhooks (docs/WEBHOOKS.md): subscribe a URL to journal events, list
//! subscribers with their delivery counts, unsubscribe.

use super::error::ApiError;
use super::schema::Problem;
use crate::state::AppState;
use crate::store::{NewWebhook, Store};
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use pvfleet_core::report::ProblemKind;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The journal event names a webhook may take.
pub const EVENTS: [&str; 6] = [
    "raised",
    "escalated",
    "updated",
    "cleared",
    "merged",
    "webhook_disabled",
];

/// A webhook to create.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WebhookRequest {
    /// Where deliveries are POSTed: an absolute `https://` (or `http://`) URL.
    pub url: String,
    /// Journal events it takes: raised, escalated, updated, cleared, merged,
    /// webhook_disabled (default: all).
    #[serde(default)]
    pub events: Vec<String>,
    /// Sites it takes events of (default: all).
    #[serde(default)]
    pub sites: Vec<String>,
    /// The HMAC-SHA256 key of its signatures, 16–256 bytes, shared with the receiver.
    pub secret: String,
}

/// A webhook as made.
#[derive(Debug, Serialize, ToSchema)]
pub struct WebhookList {
    /// Every webhook, oldest first.
    pub webhooks: Vec<crate::store::WebhookInfo>,
}

fn check(req: &WebhookRequest) -> Result<(), ApiError> {
    let url = reqwest::Url::parse(&req.url)
        .map_err(|e| ApiError::field("/url", ProblemKind::OutOfRange, format!("not a URL: {e}")))?;
    if !matches!(url.scheme(), "https" | "http") || url.host_str().is_none() {
        return Err(ApiError::field(
            "/url",
            ProblemKind::OutOfRange,
            "must be an absolute https:// or http:// URL",
        ));
    }
    if req.url.len() > 2048
        || !url.username().is_empty()
        || url.password().is_some()
        || req.url.chars().any(pvfleet_core::report::not_xml_text)
    {
        return Err(ApiError::field(
            "/url",
            ProblemKind::OutOfRange,
            "must be at most 2048 bytes, without user, password or control characters (the signature authenticates)",
        ));
    }
    for (k, e) in req.events.iter().enumerate() {
        if !EVENTS.contains(&e.as_str()) {
            return Err(ApiError::field(
                &format!("/events/{k}"),
                ProblemKind::OutOfRange,
                format!("unknown event {e:?}; {}", EVENTS.join(", ")),
            ));
        }
    }
    if req.secret.chars().any(pvfleet_core::report::not_xml_text) {
        return Err(ApiError::field(
            "/secret",
            ProblemKind::OutOfRange,
            "must have no control characters",
        ));
    }
    for (k, s) in req.sites.iter().enumerate() {
        if s.is_empty() || s.len() > 256 || s.chars().any(pvfleet_core::report::not_xml_text) {
            return Err(ApiError::field(
                &format!("/sites/{k}"),
                ProblemKind::OutOfRange,
                format!("site {s:?} does not exist"),
            ));
        }
    }
    if !(16..=256).contains(&req.secret.len()) {
        return Err(ApiError::field(
            "/secret",
            ProblemKind::OutOfRange,
            format!("must be 16 to 256 bytes, got {}", req.secret.len()),
        ));
    }
    Ok(())
}

/// A webhook as the listing shows it, right after this request wrote it.
async fn listed(state: &AppState, id: &str) -> Result<crate::store::WebhookInfo, ApiError> {
    state
        .store
        .webhooks()
        .await?
        .into_iter()
        .find(|w| w.webhook_id == id)
        .ok_or_else(|| ApiError::Internal(format!("webhook {id} vanished")))
}

/// `POST /api/v1/admin/webhooks`.
#[utoipa::path(
    post,
    path = "/api/v1/admin/webhooks",
    tag = "admin",
    summary = "Subscribe a URL to journal events (signed, retried, never lost)",
    request_body(content = WebhookRequest, content_type = "application/json"),
    responses(
        (status = 201, description = "Subscribed", body = crate::store::WebhookInfo),
        (status = 400, description = "A body that is not the expected JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn create_webhook(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    super::admin(&state, &headers).await?;
    let req: WebhookRequest = super::json_body(&body)?;
    check(&req)?;
    for (k, s) in req.sites.iter().enumerate() {
        if !state.store.site_exists(s).await? {
            return Err(ApiError::field(
                &format!("/sites/{k}"),
                ProblemKind::OutOfRange,
                format!("site {s:?} does not exist"),
            ));
        }
    }
    let mut raw = [0u8; 8];
    getrandom::fill(&mut raw)
        .map_err(|e| ApiError::Internal(format!("no randomness for a webhook id: {e}")))?;
    let id: String = std::iter::once("wh_".to_string())
        .chain(raw.iter().map(|b| format!("{b:02x}")))
        .collect();
    state
        .store
        .create_webhook(&NewWebhook {
            webhook_id: &id,
            url: &req.url,
            events: &req.events,
            site_ids: &req.sites,
            secret: &req.secret,
        })
        .await?;
    let made = listed(&state, &id).await?;
    Ok((StatusCode::CREATED, Json(made)).into_response())
}

/// `GET /api/v1/admin/webhooks`.
#[utoipa::path(
    get,
    path = "/api/v1/admin/webhooks",
    tag = "admin",
    summary = "Webhooks with their delivery counts (never their secrets)",
    responses(
        (status = 200, description = "Webhooks", body = WebhookList),
        (status = 401, description = "No, unknown, revoked or expired token", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn list_webhooks(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    super::admin(&state, &headers).await?;
    Ok(Json(WebhookList {
        webhooks: state.store.webhooks().await?,
    })
    .into_response())
}

/// `DELETE /api/v1/admin/webhooks/{webhook_id}`.
#[utoipa::path(
    delete,
    path = "/api/v1/admin/webhooks/{webhook_id}",
    tag = "admin",
    summary = "Unsubscribe (pending deliveries are dropped)",
    params(("webhook_id" = String, Path, description = "The webhook")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "No, unknown, revoked or expired token", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn delete_webhook(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(webhook_id): Path<String>,
) -> Result<Response, ApiError> {
    super::admin(&state, &headers).await?;
    state.store.delete_webhook(&webhook_id).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// A change to a webhook.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WebhookChange {
    /// `true` enables a disabled webhook (its pending deliveries are due at once, their
    /// attempts counted afresh); `false` pauses it (deliveries keep queueing, none is sent).
    pub enabled: bool,
}

/// `PATCH /api/v1/admin/webhooks/{webhook_id}`.
#[utoipa::path(
    patch,
    path = "/api/v1/admin/webhooks/{webhook_id}",
    tag = "admin",
    summary = "Enable a disabled webhook again, or pause one",
    params(("webhook_id" = String, Path, description = "The webhook")),
    request_body(content = WebhookChange, content_type = "application/json"),
    responses(
        (status = 200, description = "The webhook now", body = crate::store::WebhookInfo),
        (status = 400, description = "A body that is not the expected JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn change_webhook(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(webhook_id): Path<String>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    let p = super::admin(&state, &headers).await?;
    let change: WebhookChange = super::json_body(&body)?;
    let reason = format!("paused by token {}", p.token_id);
    state
        .store
        .set_webhook_disabled(&webhook_id, (!change.enabled).then_some(reason.as_str()))
        .await?;
    let now = listed(&state, &webhook_id).await?;
    Ok(Json(now).into_response())
}
