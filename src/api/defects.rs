//! Defects for O&M dashboards: the filtered, cursor-paged list of a site, and the operator
//! workflow (`PATCH /api/v1/defects/{id}`). Query parameters are checked all at once and
//! every bad one is named (pointer `/name`, the query read as an object).

use super::error::ApiError;
use super::query::{encode_component, parse_query, push, url_pairs, STATUSES};
use super::{principal, Reader};
use crate::auth::Principal;
use crate::state::AppState;
use crate::store::Store;
use crate::store::{self, Cursor};
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use pvfleet_core::report::{ProblemKind, Rejection};

/// `GET /api/v1/sites/{site_id}/defects`: one page of the site's live defects.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects",
    tag = "defects",
    summary = "A page of the site's defects: filters, sort, cursor",
    params(("site_id" = String, Path, description = "The site"),
        super::schema::DefectFilters,
        ("sort" = Option<String>, Query, description = "last_seen, first_seen, temp_peak_c, delta_t_k, conf_max, severity, id; prefix - for descending (default -last_seen)"),
        ("limit" = Option<i64>, Query, description = "1–1000, default 100"),
        ("cursor" = Option<String>, Query, description = "next_cursor of the previous page")),
    responses(
        (status = 200, description = "A page", body = super::schema::DefectPage),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn list_defects(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let p = principal(&state, &headers).await?;
    Reader::Dashboard.check(&p, &site_id)?;
    let q = parse_query(raw.as_deref(), true).map_err(ApiError::InvalidRequest)?;
    // The site's existence, read with its version (the list's entity tag).
    let tag = super::cache::site_tag(&state, &site_id, "list", raw.as_deref()).await?;
    if let Some(r) = super::cache::unchanged(&headers, &tag) {
        return Ok(r);
    }
    let page = state.store.list_defects(&site_id, &q).await?;
    let next_cursor = page.next.as_ref().map(Cursor::encode);
    let next = next_cursor.as_ref().map(|c| {
        let mut pairs: Vec<(String, String)> = raw
            .as_deref()
            .map(url_pairs)
            .unwrap_or_default()
            .into_iter()
            .filter(|(k, _)| k != "cursor")
            .collect();
        pairs.push(("cursor".into(), c.clone()));
        format!(
            "/api/v1/sites/{}/defects?{}",
            encode_component(&site_id),
            pairs
                .iter()
                .map(|(k, v)| format!("{}={}", encode_component(k), encode_component(v)))
                .collect::<Vec<_>>()
                .join("&")
        )
    });
    Ok((
        [
            (header::ETAG, tag.header()),
            (
                header::CACHE_CONTROL,
                axum::http::HeaderValue::from_static(super::cache::REVALIDATE),
            ),
        ],
        Json(super::schema::DefectPage {
            defects: page.defects,
            limit: q.limit.unwrap_or(100),
            next,
            next_cursor,
            site_id,
            sort: format!("{}{}", if q.desc { "-" } else { "" }, q.sort.name()),
        }),
    )
        .into_response())
}

/// A status change (the body of `PATCH /api/v1/defects/{id}`).
#[derive(Debug, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StatusChange {
    /// open, acknowledged, dispatched, resolved or false_positive.
    #[schema(example = "acknowledged")]
    pub status: String,
    /// Why (shown in the audit trail).
    pub comment: Option<String>,
    /// The person acting, when the token is shared (a dashboard's); recorded with the token.
    pub by: Option<String>,
    /// Refuse (409) unless the defect is in this status now: optimistic concurrency for
    /// two operators working the same defect.
    pub expected_status: Option<String>,
}

/// Whether the workflow allows `from → to`. Forward along open → acknowledged →
/// dispatched → resolved (skipping allowed), false_positive from any open state, back one
/// step or to open from an open state, and a closed defect only reopens.
pub fn transition_allowed(from: &str, to: &str) -> bool {
    let rank = |s: &str| STATUSES.iter().position(|x| *x == s);
    match (from, to) {
        (a, b) if a == b => true,
        ("resolved" | "false_positive", "open") => true,
        ("resolved" | "false_positive", _) => false,
        (_, "false_positive") => true,
        (a, b) => rank(a).is_some() && rank(b).is_some(),
    }
}

fn check_change(c: &StatusChange) -> Result<(), ApiError> {
    let mut problems = Vec::new();
    if !STATUSES.contains(&c.status.as_str()) {
        push(
            &mut problems,
            "status",
            ProblemKind::OutOfRange,
            format!("unknown status {:?}; {}", c.status, STATUSES.join(", ")),
        );
    }
    if let Some(s) = &c.expected_status {
        if !STATUSES.contains(&s.as_str()) {
            push(
                &mut problems,
                "expected_status",
                ProblemKind::OutOfRange,
                format!("unknown status {s:?}; {}", STATUSES.join(", ")),
            );
        }
    }
    for (name, v, max) in [("comment", &c.comment, 2000), ("by", &c.by, 200)] {
        if let Some(v) = v {
            if v.chars().count() > max || v.chars().any(|ch| ch.is_control() && ch != '\n') {
                push(
                    &mut problems,
                    name,
                    ProblemKind::OutOfRange,
                    format!("must be at most {max} characters without control characters"),
                );
            }
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(ApiError::InvalidRequest(Rejection { problems }))
    }
}

/// The one site of `defect_id` that the principal may see. Ids hash their site, so an id
/// names one defect; a legacy id that two sites shared (before the id scheme 2 migration)
/// is refused with the site-scoped URL to use instead.
pub async fn site_of_defect(
    state: &AppState,
    p: &Principal,
    defect_id: &str,
) -> Result<String, ApiError> {
    let mut sites = state.store.sites_of(defect_id).await?;
    // Do not reveal that a defect exists on a site the token cannot see.
    sites.retain(|s| p.allows_site(s));
    match sites.len() {
        0 => Err(ApiError::NotFound(format!("no defect {defect_id:?}"))),
        1 => Ok(sites.remove(0)),
        _ => Err(ApiError::Conflict(format!(
            "defect id {defect_id:?} names a record on several sites ({}): use /api/v1/sites/{{site_id}}/defects/{defect_id}",
            sites.join(", ")
        ))),
    }
}

/// Where a defect of `site_id` is found: the site-scoped URL, or the plain one.
pub fn defect_url(site_id: &str, defect_id: &str, scoped: bool) -> String {
    if scoped {
        format!("/api/v1/sites/{site_id}/defects/{defect_id}")
    } else {
        format!("/api/v1/defects/{defect_id}")
    }
}

/// `PATCH /api/v1/defects/{defect_id}`: moves a defect through the operator workflow.
#[utoipa::path(
    patch,
    path = "/api/v1/defects/{defect_id}",
    tag = "defects",
    summary = "Move a defect through the workflow (operator)",
    params(("defect_id" = String, Path)),
    request_body(content = StatusChange, content_type = "application/json"),
    responses(
        (status = 200, description = "Its state now", body = crate::store::Defect),
        (status = 308, description = "Merged into another defect: see Location", body = super::schema::MergedRedirect),
        (status = 400, description = "A body that is not the expected JSON", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 409, description = "Conflicts with the stored state", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 412, description = "`If-Match` names the defect as it no longer is: read it again", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn patch_defect(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(defect_id): Path<String>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    let p = super::operator(&state, &headers, None, "changing a defect's status").await?;
    let change: StatusChange = super::json_body(&body)?;
    check_change(&change)?;
    let site = site_of_defect(&state, &p, &defect_id).await?;
    change_defect(&state, &headers, &p, &site, &defect_id, &change, false).await
}

/// `PATCH /api/v1/sites/{site_id}/defects/{defect_id}`: as the plain URL, on one site.
#[utoipa::path(
    patch,
    path = "/api/v1/sites/{site_id}/defects/{defect_id}",
    tag = "defects",
    summary = "Move a defect of a site through the workflow (operator)",
    params(("site_id" = String, Path), ("defect_id" = String, Path)),
    request_body(content = StatusChange, content_type = "application/json"),
    responses(
        (status = 200, description = "Its state now", body = crate::store::Defect),
        (status = 308, description = "Merged into another defect: see Location", body = super::schema::MergedRedirect),
        (status = 400, description = "A body that is not the expected JSON", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 409, description = "Conflicts with the stored state", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 412, description = "`If-Match` names the defect as it no longer is: read it again", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn patch_site_defect(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((site_id, defect_id)): Path<(String, String)>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    let p = super::operator(&state, &headers, None, "changing a defect's status").await?;
    let change: StatusChange = super::json_body(&body)?;
    check_change(&change)?;
    if !p.allows_site(&site_id) {
        return Err(ApiError::NotFound(format!("no defect {defect_id:?}")));
    }
    change_defect(&state, &headers, &p, &site_id, &defect_id, &change, true).await
}

/// The defect's answer (`GET`) as it is now, for its tag; `None` when merged away or gone.
async fn current_detail(
    state: &AppState,
    site: &str,
    defect_id: &str,
) -> Result<Option<crate::store::DefectDetail>, ApiError> {
    Ok(state
        .store
        .defect_detail(site, defect_id)
        .await?
        .and_then(|(_, d)| d.ok()))
}

async fn change_defect(
    state: &AppState,
    headers: &HeaderMap,
    p: &Principal,
    site: &str,
    defect_id: &str,
    change: &StatusChange,
    scoped: bool,
) -> Result<Response, ApiError> {
    // `If-Match` (the ETag of the defect as the client read it): refused with 412 when
    // anything of it changed since, a stricter guard than `expected_status`.
    if headers.contains_key(header::IF_MATCH) {
        if let Some(now) = current_detail(state, site, defect_id).await? {
            let tag = super::cache::defect_tag(&now);
            if !super::cache::if_match_holds(headers, &tag) {
                return Err(ApiError::PreconditionFailed(format!(
                    "defect {defect_id} changed since it was read (its ETag is now {}): read it again",
                    tag.header().to_str().unwrap_or_default()
                )));
            }
        }
    }
    let actor = match &change.by {
        Some(by) => format!("{by} (token {})", p.token_id),
        None => format!("token {}", p.token_id),
    };
    match state
        .store
        .change_status(&crate::store::StatusChange {
            site_id: site,
            defect_id,
            to: &change.status,
            expected: change.expected_status.as_deref(),
            comment: change.comment.as_deref(),
            actor: &actor,
            token_id: &p.token_id,
            allowed: transition_allowed,
        })
        .await?
    {
        store::StatusOutcome::Changed(v) | store::StatusOutcome::Unchanged(v) => {
            // The tag of the defect's GET answer now, for the next If-Match.
            let mut r = Json(v).into_response();
            if let Some(now) = current_detail(state, site, defect_id).await? {
                r.headers_mut()
                    .insert(header::ETAG, super::cache::defect_tag(&now).header());
            }
            Ok(r)
        }
        store::StatusOutcome::Merged(survivor) => Ok((
            StatusCode::PERMANENT_REDIRECT,
            [(header::LOCATION, defect_url(site, &survivor, scoped))],
            Json(super::schema::MergedRedirect {
                defect_id: defect_id.to_string(),
                merged_into: survivor,
            }),
        )
            .into_response()),
        store::StatusOutcome::Refused(why) => Err(ApiError::Conflict(why)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_workflow() {
        assert!(transition_allowed("open", "acknowledged"));
        assert!(transition_allowed("open", "resolved"));
        assert!(transition_allowed("dispatched", "acknowledged"));
        assert!(transition_allowed("acknowledged", "false_positive"));
        assert!(transition_allowed("resolved", "open"));
        assert!(!transition_allowed("resolved", "dispatched"));
        assert!(!transition_allowed("false_positive", "resolved"));
    }
}
