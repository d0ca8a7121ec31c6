//! Sites, flights and UAVs for dashboards, and the SCADA polling endpoints (JSON and CSV).

use super::error::ApiError;
use super::query::{only_params, require_site};
use super::{principal, Reader};
use crate::state::AppState;
use crate::store::Store;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::Json;
use pvfleet_core::export::csv::field as csv_field;
use pvfleet_core::report::ProblemKind;
use serde_json::Value;

/// `GET /api/v1/sites`: the sites the token may read.
#[utoipa::path(
    get,
    path = "/api/v1/sites",
    tag = "sites",
    summary = "The sites the token may read",
    responses(
        (status = 200, description = "Sites", body = super::schema::SiteList),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn list_sites(
    State(state): State<AppState>,
    headers: HeaderMap,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    if !matches!(
        p.role,
        crate::auth::Role::Viewer | crate::auth::Role::Operator | crate::auth::Role::Admin
    ) {
        return Err(ApiError::Forbidden(
            "listing sites needs a viewer, operator or admin token".into(),
        ));
    }
    only_params(raw.as_deref(), &[])?;
    let only = (p.role != crate::auth::Role::Admin).then_some(p.site_ids.as_slice());
    let sites = state.store.list_sites(only).await?;
    Ok(Json(super::schema::SiteList { sites }).into_response())
}

/// `GET /api/v1/sites/{site_id}`: settings and counts by class, severity and status.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}",
    tag = "sites",
    summary = "A site: settings, counts by class, severity and status, affected kW",
    params(("site_id" = String, Path, description = "The site")),
    responses(
        (status = 200, description = "The site", body = crate::store::SiteDetail),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn get_site(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Dashboard.check(&p, &site_id)?;
    only_params(raw.as_deref(), &[])?;
    let mut v = state
        .store
        .site_detail(&site_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no site {site_id:?}")))?;
    v.basemap = state
        .config
        .console_basemap_url
        .as_ref()
        .map(|u| crate::store::Basemap {
            url: u.replace("{site_id}", &super::query::encode_component(&site_id)),
            attribution: state.config.console_basemap_attribution.clone(),
        });
    Ok(Json(v).into_response())
}

/// `GET /api/v1/sites/{site_id}/flights[?uav=U]`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/flights",
    tag = "sites",
    summary = "A site's flights with coverage and counts",
    params(("site_id" = String, Path, description = "The site"), ("uav" = Option<String>, Query, description = "Only this UAV's")),
    responses(
        (status = 200, description = "Flights", body = super::schema::FlightList),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn list_flights(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Dashboard.check(&p, &site_id)?;
    let pairs = only_params(raw.as_deref(), &["uav"])?;
    require_site(&state, &site_id).await?;
    let uav = super::query::param(&pairs, "uav");
    let flights = state.store.flights(&site_id, uav).await?;
    Ok(Json(super::schema::FlightList { flights, site_id }).into_response())
}

/// `POST /api/v1/sites/{site_id}/flights/{flight_id}/conditions[?uav=U]`: an operator's
/// measurement of a flight's capture conditions (a pyranometer, the plant's met station).
#[utoipa::path(
    post,
    path = "/api/v1/sites/{site_id}/flights/{flight_id}/conditions",
    tag = "sites",
    summary = "Post a flight's measured capture conditions (operator); regrades the flight and its defects",
    description = "The posted quantities replace what the flight's reports measured (the others keep the reports'); the flight is graded by the site's limits (valid, marginal, invalid, unknown; docs/SEVERITY.md) and every defect it saw gets its capture validity again. Without `uav`, every UAV's flight of this label takes the measurement. Posting again replaces the earlier measurement.",
    params(
        ("site_id" = String, Path, description = "The site"),
        ("flight_id" = String, Path, description = "The flight's label"),
        ("uav" = Option<String>, Query, description = "Only this UAV's flight of that label")
    ),
    request_body(content = super::schema::Conditions, content_type = "application/json"),
    responses(
        (status = 200, description = "Stored; the flights as they now stand", body = super::schema::ConditionsPosted),
        (status = 400, description = "A body that is not JSON", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such site or flight", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn post_flight_conditions(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((site_id, flight_id)): Path<(String, String)>,
    RawQuery(raw): RawQuery,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    let p = super::operator(
        &state,
        &headers,
        Some(&site_id),
        "posting a flight's conditions",
    )
    .await?;
    let pairs = only_params(raw.as_deref(), &["uav"])?;
    let uav = super::query::param(&pairs, "uav");
    let value: Value = super::json_body(&body)?;
    let posted =
        pvfleet_core::report::validate_conditions(&value, "").map_err(ApiError::InvalidRequest)?;
    // A report may carry members of its own; an operator's measurement is only what
    // pvfleet grades by (a typo must not pass silently).
    if let Some(k) = posted.extra.keys().next() {
        return Err(ApiError::field(
            &format!("/{}", k.replace('~', "~0").replace('/', "~1")),
            ProblemKind::OutOfRange,
            "unknown member; irradiance_poa_w_m2, ambient_c, wind_m_s, cloud_okta, module_temp_c",
        ));
    }
    // No flight has an id with control characters (reports refuse them).
    if [Some(flight_id.as_str()), uav]
        .into_iter()
        .flatten()
        .any(|v| v.chars().any(pvfleet_core::report::not_xml_text))
    {
        return Err(crate::store::StoreError::NotFound(format!(
            "site {site_id} has no such flight"
        ))
        .into());
    }
    let measured = pvfleet_core::validity::ConditionsRange::of(&posted);
    if measured.is_empty() {
        return Err(ApiError::field(
            "",
            ProblemKind::Missing,
            "must measure at least one of irradiance_poa_w_m2, ambient_c, wind_m_s, cloud_okta, module_temp_c",
        ));
    }
    let actor = format!("token {}", p.token_id);
    let done =
        crate::conditions::post_conditions(&state, &site_id, &flight_id, uav, &posted, &actor)
            .await?;
    // The flights of that label as the list shows them.
    let flights = state
        .store
        .flights(&site_id, uav)
        .await?
        .into_iter()
        .filter(|f| f.flight_id == flight_id)
        .collect();
    debug_assert!(!done.flights.is_empty());
    Ok(Json(super::schema::ConditionsPosted {
        site_id,
        flights,
        defects_regraded: done.defects_regraded,
    })
    .into_response())
}

/// `GET /api/v1/sites/{site_id}/uavs`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/uavs",
    tag = "sites",
    summary = "A site's UAVs",
    params(("site_id" = String, Path, description = "The site")),
    responses(
        (status = 200, description = "UAVs", body = super::schema::UavList),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn list_uavs(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Dashboard.check(&p, &site_id)?;
    only_params(raw.as_deref(), &[])?;
    require_site(&state, &site_id).await?;
    let uavs = state.store.uavs(&site_id).await?;
    Ok(Json(super::schema::UavList { site_id, uavs }).into_response())
}

/// Most events one poll returns.
pub const MAX_ALARMS: i64 = 1000;

fn alarm_params(raw: Option<&str>) -> Result<(i64, i64), ApiError> {
    let pairs = only_params(raw, &["after_seq", "limit"])?;
    let mut problems = Vec::new();
    let mut after = 0;
    let mut limit = 100;
    for (k, v) in &pairs {
        match (k.as_str(), v.parse::<i64>()) {
            ("after_seq", Ok(n)) if n >= 0 => after = n,
            ("limit", Ok(n)) if (1..=MAX_ALARMS).contains(&n) => limit = n,
            (k, _) => problems.push(pvfleet_core::report::Problem {
                pointer: format!("/{k}"),
                message: if k == "limit" {
                    format!("must be a whole number within [1, {MAX_ALARMS}], got {v:?}")
                } else {
                    format!("must be a whole number ≥ 0 (the last sequence number seen), got {v:?}")
                },
                kind: ProblemKind::OutOfRange,
            }),
        }
    }
    if problems.is_empty() {
        Ok((after, limit))
    } else {
        Err(ApiError::InvalidRequest(pvfleet_core::report::Rejection {
            problems,
        }))
    }
}

/// `GET /api/v1/scada/sites/{site_id}/alarms?after_seq=N&limit=M`: journal events after N,
/// oldest first. A poller that stores `last_seq` and asks again after it never misses nor
/// repeats an event.
#[utoipa::path(
    get,
    path = "/api/v1/scada/sites/{site_id}/alarms",
    tag = "scada",
    summary = "Alarm events after a sequence number",
    params(("site_id" = String, Path, description = "The site"), ("after_seq" = Option<i64>, Query, description = "The last sequence number seen (default 0)"), ("limit" = Option<i64>, Query, description = "1–1000, default 100")),
    responses(
        (status = 200, description = "Events", body = super::schema::AlarmPage),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn alarms(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Scada.check(&p, &site_id)?;
    let (after, limit) = alarm_params(raw.as_deref())?;
    require_site(&state, &site_id).await?;
    let events = state.store.alarms(&site_id, after, limit).await?;
    let last = events.last().map_or(after, |e| e.seq);
    Ok(Json(super::schema::AlarmPage {
        after_seq: after,
        more: events.len() as i64 == limit,
        events,
        last_seq: last,
        site_id,
    })
    .into_response())
}

fn opt<T: ToString>(v: &Option<T>) -> String {
    v.as_ref().map(ToString::to_string).unwrap_or_default()
}

fn csv_response(body: String) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/csv; charset=utf-8; header=present",
        )],
        body,
    )
        .into_response()
}

/// `GET /api/v1/scada/sites/{site_id}/alarms.csv`: the same events for simple pollers.
#[utoipa::path(
    get,
    path = "/api/v1/scada/sites/{site_id}/alarms.csv",
    tag = "scada",
    summary = "Alarm events as CSV",
    params(("site_id" = String, Path, description = "The site"), ("after_seq" = Option<i64>, Query, description = "The last sequence number seen (default 0)"), ("limit" = Option<i64>, Query, description = "1–1000, default 100")),
    responses(
        (status = 200, description = "Events", body = String, content_type = "text/csv"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn alarms_csv(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Scada.check(&p, &site_id)?;
    let (after, limit) = alarm_params(raw.as_deref())?;
    require_site(&state, &site_id).await?;
    let events = state.store.alarms(&site_id, after, limit).await?;
    let mut out = String::from(
        "seq,at,event,event_code,alarm_code,defect_id,class,class_code,coa,severity,temp_peak_c\r\n",
    );
    for e in &events {
        let row = [
            e.seq.to_string(),
            e.at.to_rfc3339_opts(chrono::SecondsFormat::Millis, true),
            e.event.clone(),
            e.event_code.to_string(),
            e.alarm_code.to_string(),
            e.defect_id.clone(),
            opt(&e.class),
            opt(&e.class_code),
            opt(&e.coa),
            opt(&e.severity),
            opt(&e.temp_peak_c),
        ];
        let fields: Vec<String> = row.iter().map(|f| csv_field(f)).collect();
        out.push_str(&fields.join(","));
        out.push_str("\r\n");
    }
    Ok(csv_response(out))
}

async fn summary_of(
    state: &AppState,
    site_id: &str,
) -> Result<crate::store::ScadaSummary, ApiError> {
    state
        .store
        .scada_summary(site_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no site {site_id:?}")))
}

/// `GET /api/v1/scada/sites/{site_id}/summary`: flat registers for SCADA.
#[utoipa::path(
    get,
    path = "/api/v1/scada/sites/{site_id}/summary",
    tag = "scada",
    summary = "Summary registers",
    params(("site_id" = String, Path, description = "The site")),
    responses(
        (status = 200, description = "Registers", body = crate::store::ScadaSummary),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn summary(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Scada.check(&p, &site_id)?;
    only_params(raw.as_deref(), &[])?;
    Ok(Json(summary_of(&state, &site_id).await?).into_response())
}

/// `GET /api/v1/scada/sites/{site_id}/summary.csv`: `register,value` rows.
#[utoipa::path(
    get,
    path = "/api/v1/scada/sites/{site_id}/summary.csv",
    tag = "scada",
    summary = "Summary registers as CSV",
    params(("site_id" = String, Path, description = "The site")),
    responses(
        (status = 200, description = "Registers", body = String, content_type = "text/csv"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn summary_csv(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Scada.check(&p, &site_id)?;
    only_params(raw.as_deref(), &[])?;
    let s = summary_of(&state, &site_id).await?;
    let v: Value = serde_json::to_value(&s).expect("a summary serialises");
    let mut out = String::from("register,value\r\n");
    register_rows(&mut out, "", &v);
    Ok(csv_response(out))
}

/// One `register,value` row per leaf of `v`: objects' keys and arrays' indices joined by
/// dots (`open_by_class.hotspot_single`, `inverters.0.by_severity.safety`).
fn register_rows(out: &mut String, prefix: &str, v: &Value) {
    let name = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match v {
        Value::Object(m) => m.iter().for_each(|(k, v)| register_rows(out, &name(k), v)),
        Value::Array(a) => a
            .iter()
            .enumerate()
            .for_each(|(k, v)| register_rows(out, &name(&k.to_string()), v)),
        Value::Null => out.push_str(&format!("{},\r\n", csv_field(prefix))),
        Value::String(s) => out.push_str(&format!("{},{}\r\n", csv_field(prefix), csv_field(s))),
        other => out.push_str(&format!("{},{other}\r\n", csv_field(prefix))),
    }
}
