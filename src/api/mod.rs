//! The HTTP edge: routes, authentication, and the mapping of results to answers.

pub(crate) mod cache;
pub mod console;
pub mod defects;
pub mod error;
pub mod export;
pub mod guard;
pub mod inspections;
pub mod map;
pub mod openapi;
pub mod points;
pub mod query;
pub mod schema;
pub mod sites;
pub mod webhooks;

use crate::auth::{Principal, Role};
use crate::ingest::{accept_report, Transport};
use crate::state::AppState;
use crate::store::Store;
use axum::body::{to_bytes, Body};
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, patch, post};
use axum::{Json, Router};
use error::ApiError;
use serde::Deserialize;
use std::time::Duration;
use tower_http::compression::CompressionLayer;
use tower_http::decompression::RequestDecompressionLayer;
use tower_http::trace::TraceLayer;

/// The largest module layout `POST …/layout` takes, bytes (about 180,000 modules).
pub const LAYOUT_MAX_BYTES: usize = 64 << 20;

/// The service's routes.
pub fn router(state: AppState) -> Router {
    let timeout = state.config.request_timeout;
    let limiter =
        guard::RateLimiter::behind(state.config.rate_limits, &state.config.trusted_proxies);
    let hsts = state.config.https.is_some()
        || state
            .config
            .public_url
            .as_deref()
            .is_some_and(|u| u.starts_with("https://"));
    let cors = guard::cors(&state.config.cors_allowed_origins);
    let app = Router::new()
        .route("/api/v1/me", get(me))
        .route(
            "/api/v1/sites/{site_id}/map/points",
            get(points::points).layer(CompressionLayer::new()),
        )
        .route(
            "/api/v1/sites/{site_id}/map/modules",
            get(points::modules).layer(CompressionLayer::new()),
        )
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/api/v1/reports", post(post_report))
        .route("/api/v1/reports/{report_id}", get(get_report))
        .route(
            "/api/v1/defects/{defect_id}",
            get(get_defect).patch(defects::patch_defect),
        )
        .route("/api/v1/sites", get(sites::list_sites))
        .route("/api/v1/sites/{site_id}", get(sites::get_site))
        .route("/api/v1/sites/{site_id}/flights", get(sites::list_flights))
        .route(
            "/api/v1/sites/{site_id}/flights/{flight_id}/conditions",
            post(sites::post_flight_conditions),
        )
        .route(
            "/api/v1/sites/{site_id}/inspections",
            get(inspections::list_inspections).post(inspections::group_flights),
        )
        .route(
            "/api/v1/sites/{site_id}/inspections/{inspection_id}",
            get(inspections::get_inspection),
        )
        .route(
            "/api/v1/sites/{site_id}/inspections/{inspection_id}/flights/{flight_id}",
            delete(inspections::ungroup_flight),
        )
        .route(
            "/api/v1/sites/{site_id}/inspections/{inspection_id}/report.pdf",
            get(inspections::report_pdf),
        )
        .route(
            "/api/v1/sites/{site_id}/inspections/{a}/compare/{b}",
            get(inspections::compare_inspections),
        )
        .route("/api/v1/sites/{site_id}/uavs", get(sites::list_uavs))
        .route(
            "/api/v1/sites/{site_id}/defects",
            get(defects::list_defects),
        )
        .route(
            "/api/v1/sites/{site_id}/defects/{defect_id}",
            get(get_site_defect).patch(defects::patch_site_defect),
        )
        .route(
            "/api/v1/sites/{site_id}/defects.geojson",
            get(export::geojson),
        )
        .route("/api/v1/sites/{site_id}/defects.kml", get(export::kml))
        .route("/api/v1/sites/{site_id}/defects.kmz", get(export::kmz))
        .route(
            "/api/v1/sites/{site_id}/network-link.kml",
            get(export::network_link),
        )
        .route("/api/v1/sites/{site_id}/map.svg", get(map::map_svg))
        .route("/api/v1/sites/{site_id}/defects.csv", get(export::csv))
        .route("/api/v1/scada/sites/{site_id}/alarms", get(sites::alarms))
        .route(
            "/api/v1/scada/sites/{site_id}/alarms.csv",
            get(sites::alarms_csv),
        )
        .route("/api/v1/scada/sites/{site_id}/summary", get(sites::summary))
        .route(
            "/api/v1/scada/sites/{site_id}/summary.csv",
            get(sites::summary_csv),
        )
        .route("/api/v1/admin/sites", post(create_site))
        .route("/api/v1/admin/sites/{site_id}", patch(set_site_severity))
        .route("/api/v1/admin/sites/{site_id}/uavs", post(register_uav))
        .route(
            "/api/v1/admin/sites/{site_id}/layout",
            // A plant's layout is large (10,000 modules ≈ 3.5 MB of GeoJSON).
            post(import_layout).layer(axum::extract::DefaultBodyLimit::max(LAYOUT_MAX_BYTES)),
        )
        .route("/api/v1/admin/sites/{site_id}/recluster", post(recluster))
        .route("/api/v1/admin/tokens", post(create_token).get(list_tokens))
        .route("/api/v1/admin/tokens/{token_id}", delete(revoke_token))
        .route(
            "/api/v1/admin/webhooks",
            post(webhooks::create_webhook).get(webhooks::list_webhooks),
        )
        .route(
            "/api/v1/admin/webhooks/{webhook_id}",
            delete(webhooks::delete_webhook).patch(webhooks::change_webhook),
        )
        // Every routed request's duration by its route template (bounded labels: the
        // templates, not the paths) and status.
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            record_request,
        ))
        // The O&M console's pages (not the API: like the docs page, not in its description).
        .merge(console::router())
        // The spec at /api/v1/openapi.json and an interactive page at /api/v1/docs/, both
        // served from the binary (Swagger UI vendored: nothing is fetched at run time).
        .merge(
            utoipa_swagger_ui::SwaggerUi::new("/api/v1/docs")
                .url("/api/v1/openapi.json", openapi::spec()),
        )
        .layer(
            RequestDecompressionLayer::new()
                .gzip(true)
                .pass_through_unaccepted(false),
        )
        .layer(axum::middleware::from_fn_with_state(
            timeout.max(Duration::from_secs(1)),
            request_timeout,
        ))
        .layer(axum::middleware::from_fn(refuse_nul))
        .layer(axum::middleware::from_fn(guard::problems_only))
        // Before authentication and body reading: a flood costs no hashing or parsing.
        .layer(axum::middleware::from_fn_with_state(
            (limiter, state.clone()),
            guard::rate_limit,
        ))
        // A panic answers 500 problem+json instead of dropping the connection.
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(on_panic))
        .layer(axum::middleware::from_fn_with_state(
            hsts,
            guard::security_headers,
        ))
        .layer(TraceLayer::new_for_http())
        .with_state(state);
    match cors {
        Some(cors) => app.layer(cors),
        None => app,
    }
}

/// Records a routed request's duration under its route template and status.
async fn record_request(
    axum::extract::State(state): axum::extract::State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or("unmatched", |m| m.as_str())
        .to_string();
    let started = std::time::Instant::now();
    let resp = next.run(req).await;
    state
        .metrics
        .http_request_seconds
        .get_or_create(&vec![
            ("route".to_string(), route),
            ("status".to_string(), resp.status().as_u16().to_string()),
        ])
        .observe(started.elapsed().as_secs_f64());
    resp
}

/// Answers 408 problem+json when a request, reading its body included, takes longer than
/// `limit`. The handler's future is dropped: an open transaction rolls back.
async fn request_timeout(
    axum::extract::State(limit): axum::extract::State<Duration>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(resp) => resp,
        Err(_) => ApiError::Timeout(limit).into_response(),
    }
}

/// Refuses a URL whose path or query holds a NUL byte (`%00`): no id can contain one and
/// PostgreSQL text cannot hold one, so it would otherwise fail as a server error (found by
/// schemathesis). The problem names the parameter.
async fn refuse_nul(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let uri = req.uri();
    let bad = if uri.path().contains("%00") {
        Some("/path".to_string())
    } else {
        uri.query().and_then(|q| {
            query::url_pairs(q)
                .into_iter()
                .find(|(k, v)| k.contains('\0') || v.contains('\0'))
                .map(|(k, _)| format!("/{}", k.replace('\0', "")))
        })
    };
    match bad {
        Some(pointer) => ApiError::field(
            &pointer,
            pvfleet_core::report::ProblemKind::OutOfRange,
            "must not contain a NUL byte",
        )
        .into_response(),
        None => next.run(req).await,
    }
}

fn on_panic(cause: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let what = cause
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| cause.downcast_ref::<&str>().copied())
        .unwrap_or("a panic");
    ApiError::Internal(format!("handler panicked: {what}")).into_response()
}

/// The bearer token's principal, or 401.
async fn principal(state: &AppState, headers: &HeaderMap) -> Result<Principal, ApiError> {
    let token = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(crate::auth::bearer)
        .ok_or(ApiError::Unauthorized)?;
    state
        .store
        .authenticate(token)
        .await?
        .ok_or(ApiError::Unauthorized)
}

/// For exports that GIS tools fetch without headers (Google Earth's NetworkLink): the
/// bearer token, or else an `access_token` query parameter (RFC 6750 §2.3).
pub(crate) struct QueryAuth {
    /// Who is asking.
    pub principal: Principal,
    /// The query without the token.
    pub rest: Option<String>,
    /// The token itself (a NetworkLink document hands it on to Google Earth).
    pub token: String,
}

async fn principal_or_query_token(
    state: &AppState,
    headers: &HeaderMap,
    raw: Option<&str>,
) -> Result<QueryAuth, ApiError> {
    if let Some(token) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(crate::auth::bearer)
    {
        return Ok(QueryAuth {
            principal: principal(state, headers).await?,
            rest: raw.map(String::from),
            token: token.trim().to_string(),
        });
    }
    if headers.contains_key(header::AUTHORIZATION) {
        return Err(ApiError::Unauthorized);
    }
    let pairs = query::url_pairs(raw.unwrap_or(""));
    let token = pairs
        .iter()
        .find(|(k, _)| k == schema::ACCESS_TOKEN_PARAM)
        .map(|(_, v)| v.trim().to_string())
        .ok_or(ApiError::Unauthorized)?;
    let p = state
        .store
        .authenticate(&token)
        .await?
        .ok_or(ApiError::Unauthorized)?;
    let rest: Vec<String> = pairs
        .iter()
        .filter(|(k, _)| k != schema::ACCESS_TOKEN_PARAM)
        .map(|(k, v)| {
            format!(
                "{}={}",
                query::encode_component(k),
                query::encode_component(v)
            )
        })
        .collect();
    Ok(QueryAuth {
        principal: p,
        rest: Some(rest.join("&")),
        token,
    })
}

/// Takes parameter `name` out of a query string: its value (when given) and the rest,
/// re-encoded. A parameter given twice is one problem, named by pointer.
pub(crate) fn take_param(
    raw: Option<&str>,
    name: &str,
) -> Result<(Option<String>, Option<String>), ApiError> {
    let pairs = query::url_pairs(raw.unwrap_or(""));
    let mut value = None;
    let mut rest = Vec::new();
    for (k, v) in pairs {
        if k == name {
            if value.is_some() {
                return Err(ApiError::field(
                    &format!("/{name}"),
                    pvfleet_core::report::ProblemKind::Duplicate,
                    "is given twice; give one value",
                ));
            }
            value = Some(v);
        } else {
            rest.push(format!(
                "{}={}",
                query::encode_component(&k),
                query::encode_component(&v)
            ));
        }
    }
    Ok((value, Some(rest.join("&"))))
}

/// Who may read a site's data through an endpoint.
#[derive(Debug, Clone, Copy)]
enum Reader {
    /// Dashboards and exports: viewer, operator, admin.
    Dashboard,
    /// The SCADA alarm endpoints: scada, viewer, operator, admin.
    Scada,
}

impl Reader {
    /// 403 unless the principal's role reads this kind of endpoint and its sites include
    /// `site`.
    fn check(self, p: &Principal, site: &str) -> Result<(), ApiError> {
        let role_ok = match self {
            Reader::Dashboard => matches!(p.role, Role::Viewer | Role::Operator | Role::Admin),
            Reader::Scada => matches!(
                p.role,
                Role::Scada | Role::Viewer | Role::Operator | Role::Admin
            ),
        };
        if !role_ok {
            return Err(ApiError::Forbidden(match self {
                Reader::Dashboard => "this needs a viewer, operator or admin token".into(),
                Reader::Scada => "this needs a scada, viewer, operator or admin token".into(),
            }));
        }
        if !p.allows_site(site) {
            return Err(ApiError::Forbidden(format!(
                "this token may not read site {site:?}"
            )));
        }
        Ok(())
    }
}

/// 403 unless the token is an operator's or an admin's (and, with `site`, may act on it);
/// `doing` names the action in the refusal.
async fn operator(
    state: &AppState,
    headers: &HeaderMap,
    site: Option<&str>,
    doing: &str,
) -> Result<Principal, ApiError> {
    let p = principal(state, headers).await?;
    if !matches!(p.role, Role::Operator | Role::Admin) {
        return Err(ApiError::Forbidden(format!(
            "{doing} needs an operator or admin token"
        )));
    }
    if let Some(site) = site.filter(|s| !p.allows_site(s)) {
        return Err(ApiError::Forbidden(format!(
            "this token may not act on site {site:?}"
        )));
    }
    Ok(p)
}

async fn admin(state: &AppState, headers: &HeaderMap) -> Result<Principal, ApiError> {
    let p = principal(state, headers).await?;
    if p.role != Role::Admin {
        return Err(ApiError::Forbidden("this needs an admin token".into()));
    }
    Ok(p)
}

/// `GET /api/v1/me`: who the token is (the console shows what its role may do).
#[utoipa::path(get, path = "/api/v1/me", tag = "auth",
    summary = "The token's own identity: its id, role, sites and UAV",
    responses(
        (status = 200, description = "Who this token is", body = schema::Me),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = [])))]
async fn me(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Json<schema::Me>, ApiError> {
    let p = principal(&state, &headers).await?;
    Ok(Json(schema::Me {
        role: p.role.as_str(),
        site_ids: p.site_ids,
        token_id: p.token_id,
        uav_id: p.uav_id,
    }))
}

#[utoipa::path(get, path = "/healthz", tag = "ops", summary = "Liveness",
    responses((status = 200, description = "The process is up", body = String, content_type = "text/plain")))]
async fn healthz() -> &'static str {
    "ok\n"
}

#[utoipa::path(get, path = "/readyz", tag = "ops", summary = "Readiness: database and broker reachable",
    responses((status = 200, description = "Ready", body = schema::Readiness),
              (status = 503, description = "Not ready", body = schema::Readiness)))]
async fn readyz(State(state): State<AppState>) -> Response {
    let db = state.store.ping().await;
    let broker = state
        .config
        .mqtt
        .as_ref()
        .map(|_| state.metrics.mqtt_connected.get() == 1);
    let up = |b: bool| if b { "up" } else { "down" };
    let ready = db && broker.unwrap_or(true);
    let body = schema::Readiness {
        broker: broker.map_or("not configured", up),
        database: up(db),
        status: if ready { "ready" } else { "not ready" },
    };
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(body)).into_response()
}

#[utoipa::path(get, path = "/metrics", tag = "ops", summary = "Prometheus metrics (OpenMetrics text)",
    responses((status = 200, description = "Metrics", body = String, content_type = "application/openmetrics-text")))]
async fn metrics(State(state): State<AppState>) -> Response {
    let size = state.fleets.index_size();
    state
        .metrics
        .index_observations
        .set(size.observations as i64);
    state.metrics.index_indexed.set(size.indexed as i64);
    state.metrics.index_defects.set(size.defects as i64);
    state.metrics.index_bytes.set(size.bytes as i64);
    // Read at each scrape, so the gauge is never behind the store; a store that cannot
    // answer leaves the last counts (and the scrape still answers: /metrics is how one
    // sees that the store is down).
    match state.store.open_defect_counts().await {
        Ok(counts) => state.metrics.set_open_defects(&counts),
        Err(e) => tracing::warn!(error = %e, "open defect counts for /metrics"),
    }
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        state.metrics.render(),
    )
        .into_response()
}

#[utoipa::path(
    post,
    path = "/api/v1/reports",
    tag = "ingest",
    summary = "Store a v1 report (gzip allowed); idempotent per UAV and report id",
    request_body(content = schema::Report, content_type = "application/json"),
    responses(
        (status = 201, description = "Stored: each detection's defect", body = crate::ingest::IngestResult),
        (status = 200, description = "A replay: the original answer, nothing stored", body = crate::ingest::IngestResult),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 409, description = "The same report id with different content", body = schema::Problem, content_type = "application/problem+json"),
        (status = 413, description = "Larger than the body limit", body = schema::Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not application/json", body = schema::Problem, content_type = "application/problem+json"),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json"),
        (status = 503, description = "A dependency is down; retry", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
async fn post_report(
    State(state): State<AppState>,
    conn_tls: Option<axum::Extension<crate::tls::ConnectionTls>>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    // With tls_client_ca_file set, a UAV proves itself by its certificate too (the token
    // alone, copied off a drone, is not enough).
    if state
        .config
        .https
        .as_ref()
        .is_some_and(|h| h.client_ca_file.is_some())
        && !conn_tls.is_some_and(|t| t.client_certificate)
    {
        return Err(ApiError::Forbidden(
            "reports need a client certificate signed by the service's tls_client_ca_file".into(),
        ));
    }
    if let Some(ct) = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
    {
        let mime = ct.split(';').next().unwrap_or("").trim();
        if !mime.eq_ignore_ascii_case("application/json") {
            return Err(ApiError::UnsupportedMediaType(format!(
                "reports are application/json, not {mime}"
            )));
        }
    }
    let limit = state.config.limits.max_body_bytes;
    // The limit applies after decompression, so a small gzip bomb is cut off too.
    let bytes = to_bytes(body, limit).await.map_err(|e| {
        if std::error::Error::source(&e).is_some_and(|s| s.is::<http_body_util::LengthLimitError>())
            || e.to_string().contains("length limit")
        {
            ApiError::TooLarge(limit)
        } else {
            ApiError::BadRequest(format!("could not read the body: {e}"))
        }
    })?;
    let accepted = accept_report(&state, &p, &bytes, Transport::Http).await?;
    let status = if accepted.duplicate {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((status, Json(accepted.result)).into_response())
}

#[derive(Deserialize)]
struct ReportQuery {
    uav: Option<String>,
    site: Option<String>,
}

#[utoipa::path(
    get,
    path = "/api/v1/reports/{report_id}",
    tag = "ingest",
    summary = "Whether a report is stored (ingest token of its UAV, or admin with ?uav=)",
    params(("report_id" = String, Path), ("uav" = Option<String>, Query, description = "The UAV (admin tokens only)"),
           ("site" = Option<String>, Query, description = "The site, where the UAV id is registered on several the token may see")),
    responses(
        (status = 200, description = "Stored", body = schema::ReportStatus),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 409, description = "Stored on several sites the token may see: add ?site=", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
async fn get_report(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(report_id): Path<String>,
    Query(q): Query<ReportQuery>,
) -> Result<Json<schema::ReportStatus>, ApiError> {
    let p = principal(&state, &headers).await?;
    let uav = match p.role {
        Role::Ingest => p.uav_id.clone().expect("ingest tokens carry a UAV"),
        Role::Admin => q
            .uav
            .ok_or_else(|| ApiError::BadRequest("an admin must name the UAV: ?uav=ID".into()))?,
        _ => {
            return Err(ApiError::Forbidden(
                "only a UAV's ingest token (or an admin) may ask".into(),
            ))
        }
    };
    // The same UAV id on two sites may have sent the same report id to each: only the
    // token's sites count, and `?site=` picks one.
    let found: Vec<_> = state
        .store
        .report_status(&uav, &report_id)
        .await?
        .into_iter()
        .filter(|r| p.allows_site(&r.0) && q.site.as_deref().is_none_or(|s| s == r.0))
        .collect();
    match found.as_slice() {
        [(site_id, received_at, seq)] => Ok(Json(schema::ReportStatus {
            consolidation_seq: *seq,
            received_at: *received_at,
            report_id,
            site_id: site_id.clone(),
            status: "stored",
            uav,
        })),
        [] => Err(ApiError::NotFound(format!(
            "no stored report {report_id:?} of UAV {uav:?}"
        ))),
        several => Err(ApiError::Conflict(format!(
            "report {report_id:?} of UAV {uav:?} is stored on several sites ({}): add ?site=",
            several
                .iter()
                .map(|r| r.0.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ))),
    }
}

#[utoipa::path(
    get,
    path = "/api/v1/defects/{defect_id}",
    tag = "defects",
    summary = "A defect with its sightings, merges and audit trail; a merged id redirects",
    params(("defect_id" = String, Path)),
    responses(
        (status = 200, description = "The defect", body = crate::store::DefectDetail),
        (status = 308, description = "Merged into another defect: see Location", body = schema::MergedRedirect),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 409, description = "A legacy id that names records on several sites: use the site-scoped URL", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
/// A defect with its observations; a merged-away id redirects (308) to its survivor.
async fn get_defect(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(defect_id): Path<String>,
) -> Result<Response, ApiError> {
    let p = defect_reader(&state, &headers).await?;
    let site = defects::site_of_defect(&state, &p, &defect_id).await?;
    defect_answer(&state, &site, &defect_id, false).await
}

#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects/{defect_id}",
    tag = "defects",
    summary = "A defect of a site with its sightings, merges and audit trail; a merged id redirects",
    params(("site_id" = String, Path), ("defect_id" = String, Path)),
    responses(
        (status = 200, description = "The defect", body = crate::store::DefectDetail),
        (status = 308, description = "Merged into another defect: see Location", body = schema::MergedRedirect),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
/// A defect of one site; a merged-away id redirects (308) to its survivor on that site.
async fn get_site_defect(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((site_id, defect_id)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let p = defect_reader(&state, &headers).await?;
    if !p.allows_site(&site_id) {
        // Do not reveal that a defect exists on a site the token cannot see.
        return Err(ApiError::NotFound(format!("no defect {defect_id:?}")));
    }
    defect_answer(&state, &site_id, &defect_id, true).await
}

async fn defect_reader(state: &AppState, headers: &HeaderMap) -> Result<Principal, ApiError> {
    let p = principal(state, headers).await?;
    if !matches!(p.role, Role::Viewer | Role::Operator | Role::Admin) {
        return Err(ApiError::Forbidden(
            "reading defects needs a viewer, operator or admin token".into(),
        ));
    }
    Ok(p)
}

async fn defect_answer(
    state: &AppState,
    site: &str,
    defect_id: &str,
    scoped: bool,
) -> Result<Response, ApiError> {
    let (_, detail) = state
        .store
        .defect_detail(site, defect_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no defect {defect_id:?}")))?;
    match detail {
        Ok(d) => Ok(([(header::ETAG, cache::defect_tag(&d).header())], Json(d)).into_response()),
        Err(survivor) => Ok((
            StatusCode::PERMANENT_REDIRECT,
            [(
                header::LOCATION,
                defects::defect_url(site, &survivor, scoped),
            )],
            Json(schema::MergedRedirect {
                defect_id: defect_id.to_string(),
                merged_into: survivor,
            }),
        )
            .into_response()),
    }
}

/// A request body as `T`, or 400 naming what the JSON lacks.
pub(super) fn json_body<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    serde_json::from_slice(bytes)
        .map_err(|e| ApiError::BadRequest(format!("invalid JSON body: {e}")))
}

#[utoipa::path(
    post,
    path = "/api/v1/admin/sites",
    tag = "admin",
    summary = "Create a site",
    request_body(content = schema::NewSite, content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = crate::store::Site),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 409, description = "Conflicts with the stored state", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
async fn create_site(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    admin(&state, &headers).await?;
    let s: schema::NewSite = json_body(&body)?;
    let site = crate::admin::create_site(
        &state.store,
        &s.site_id,
        s.name.as_deref(),
        s.eps_m,
        s.min_pts,
    )
    .await?;
    Ok((StatusCode::CREATED, Json(site)).into_response())
}

#[utoipa::path(
    post,
    path = "/api/v1/admin/sites/{site_id}/uavs",
    tag = "admin",
    summary = "Register a UAV on a site",
    params(("site_id" = String, Path, description = "The site")),
    request_body(content = schema::NewUav, content_type = "application/json"),
    responses(
        (status = 201, description = "Registered", body = schema::UavRegistered),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 409, description = "Conflicts with the stored state", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
async fn register_uav(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    admin(&state, &headers).await?;
    let u: schema::NewUav = json_body(&body)?;
    crate::admin::register_uav(&state.store, &site_id, &u.uav_id, u.model.as_deref()).await?;
    Ok((
        StatusCode::CREATED,
        Json(schema::UavRegistered {
            site_id,
            uav_id: u.uav_id,
        }),
    )
        .into_response())
}

#[derive(Deserialize)]
struct LayoutQuery {
    /// `plain` keeps plain DBSCAN; default: module-aware.
    consolidation: Option<String>,
    /// The property names of each level of the electrical hierarchy (comma-separated; in
    /// place of the defaults, docs/LAYOUT.md).
    inverter: Option<String>,
    combiner: Option<String>,
    string: Option<String>,
    table: Option<String>,
}

#[utoipa::path(
    post,
    path = "/api/v1/admin/sites/{site_id}/layout",
    tag = "admin",
    summary = "Import a module layout (GeoJSON FeatureCollection or KML of footprints, with the owner's properties)",
    params(
        ("site_id" = String, Path, description = "The site"),
        ("consolidation" = Option<String>, Query, description = "`plain` keeps plain DBSCAN"),
        ("inverter" = Option<String>, Query, description = "The property naming each module's inverter (comma-separated names, first found wins; default: inverter, inverter_id, inv, inversor)"),
        ("combiner" = Option<String>, Query, description = "The property naming its combiner box (default: combiner, combiner_box, combiner_id, cb, string_box, caja)"),
        ("string" = Option<String>, Query, description = "The property naming its string (default: string, string_id, str, cadena, string_no)"),
        ("table" = Option<String>, Query, description = "The property naming its table (default: table, table_id, mesa, tracker, rack, structure)")
    ),
    request_body(content = Object, content_type = "application/geo+json"),
    responses(
        (status = 200, description = "Imported", body = crate::layout::LayoutImport),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
/// Replaces a site's module layout (a GeoJSON FeatureCollection of module footprints) and,
/// unless `?consolidation=plain`, turns module-aware consolidation on.
async fn import_layout(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    Query(q): Query<LayoutQuery>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    admin(&state, &headers).await?;
    let text = std::str::from_utf8(&body)
        .map_err(|_| ApiError::BadRequest("the layout is not UTF-8".into()))?;
    let mut layout = pvfleet_core::layout::ModuleLayout::from_text(text)
        .map_err(|e| ApiError::BadRequest(e.to_string()))?;
    let mut map = pvfleet_core::layout::FieldMap::default();
    for (level, names) in [
        ("inverter", &q.inverter),
        ("combiner", &q.combiner),
        ("string", &q.string),
        ("table", &q.table),
    ] {
        if let Some(names) = names {
            let names: Vec<String> = names
                .split(',')
                .map(|n| n.trim().to_string())
                .filter(|n| !n.is_empty())
                .collect();
            if names.is_empty() {
                return Err(ApiError::field(
                    &format!("/{level}"),
                    pvfleet_core::report::ProblemKind::OutOfRange,
                    "must name at least one property",
                ));
            }
            map = map.with(level, names).expect("a known level");
        }
    }
    layout.remap(&map);
    let keep_plain = match q.consolidation.as_deref() {
        Some(name) => !crate::admin::parse_consolidation(name)?,
        None => false,
    };
    let done = crate::layout::import_layout(&state, &site_id, &layout, keep_plain).await?;
    Ok(Json(done).into_response())
}

#[utoipa::path(
    post,
    path = "/api/v1/admin/sites/{site_id}/recluster",
    tag = "admin",
    summary = "Re-run a site's consolidation, optionally with new settings",
    params(("site_id" = String, Path, description = "The site")),
    request_body(content = schema::ReclusterRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "What changed", body = crate::recluster::ReclusterSummary),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
/// Re-runs a site's consolidation, optionally with new settings.
async fn recluster(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    admin(&state, &headers).await?;
    let r: schema::ReclusterRequest = if body.is_empty() {
        schema::ReclusterRequest::default()
    } else {
        json_body(&body)?
    };
    let module_aware = r
        .consolidation
        .as_deref()
        .map(crate::admin::parse_consolidation)
        .transpose()?;
    let split = r
        .split
        .as_deref()
        .map(crate::admin::parse_split)
        .transpose()?;
    crate::admin::check_settings(r.eps_m, r.min_pts)?;
    crate::admin::check_pos_sigma(r.pos_sigma_m)?;
    let summary = crate::recluster::recluster(
        &state,
        &site_id,
        crate::recluster::ReclusterSettings {
            eps_m: r.eps_m,
            min_pts: r.min_pts,
            module_aware,
            split,
            pos_sigma_m: r.pos_sigma_m,
        },
    )
    .await?;
    Ok(Json(summary).into_response())
}

#[utoipa::path(
    patch,
    path = "/api/v1/admin/sites/{site_id}",
    tag = "admin",
    summary = "Change a site's severity settings and regrade its defects",
    params(("site_id" = String, Path, description = "The site")),
    request_body(content = crate::severity::SeveritySettings, content_type = "application/json"),
    responses(
        (status = 200, description = "Regraded", body = crate::severity::Regrade),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
/// Changes a site's ΔT thresholds and rated module power and regrades its defects.
async fn set_site_severity(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    admin(&state, &headers).await?;
    let s: crate::severity::SeveritySettings = json_body(&body)?;
    match crate::severity::set_site_severity(&state, &site_id, &s).await {
        Ok(r) => Ok(Json(r).into_response()),
        Err(crate::severity::SeverityError::Invalid(pointer, m)) => Err(ApiError::field(
            &pointer,
            pvfleet_core::report::ProblemKind::OutOfRange,
            m,
        )),
        Err(crate::severity::SeverityError::Store(e)) => Err(e.into()),
    }
}

#[utoipa::path(
    post,
    path = "/api/v1/admin/tokens",
    tag = "admin",
    summary = "Create a token (its secret is shown once)",
    request_body(content = crate::admin::TokenRequest, content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = crate::admin::MadeToken),
        (status = 400, description = "A body that is not the expected JSON", body = schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
async fn create_token(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    admin(&state, &headers).await?;
    let req: crate::admin::TokenRequest = json_body(&body)?;
    let made = crate::admin::create_token(&state.store, &req).await?;
    Ok((StatusCode::CREATED, Json(made)).into_response())
}

#[utoipa::path(
    get,
    path = "/api/v1/admin/tokens",
    tag = "admin",
    summary = "List tokens (never their secrets)",
    responses(
        (status = 200, description = "Tokens", body = Vec<crate::store::TokenInfo>),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
async fn list_tokens(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    admin(&state, &headers).await?;
    Ok(Json(state.store.list_tokens().await?).into_response())
}

#[utoipa::path(
    delete,
    path = "/api/v1/admin/tokens/{token_id}",
    tag = "admin",
    summary = "Revoke a token",
    params(("token_id" = String, Path)),
    responses(
        (status = 204, description = "Revoked"),
        (status = 401, description = "No, unknown, revoked or expired token", body = schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
async fn revoke_token(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(token_id): Path<String>,
) -> Result<StatusCode, ApiError> {
    admin(&state, &headers).await?;
    state.store.revoke_token(&token_id).await?;
    Ok(StatusCode::NO_CONTENT)
}
