//! Defects for O&M dashboards: the filtered, cursor-paged list of a site, and the operator
//! workflow (`PATCH /api/v1/defects/{id}`). Query parameters are checked all at once and
//! every bad one is named (pointer `/name`, the query read as an object).

use super::error::ApiError;
use super::{principal, Reader};
use crate::auth::Principal;
use crate::state::AppState;
use crate::store::Store;
use crate::store::{self, Cursor, DefectQuery, SortKey};
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use chrono::{DateTime, Utc};
use pvfleet_core::evidence::EvidenceState;
use pvfleet_core::report::{Problem, ProblemKind, Rejection};
use pvfleet_core::taxonomy::{ClassOfAbnormality, DefectClass};
use serde_json::{json, Value};

/// The operator statuses, in workflow order.
pub const STATUSES: [&str; 5] = [
    "open",
    "acknowledged",
    "dispatched",
    "resolved",
    "false_positive",
];

/// Most rows one page may hold.
pub const MAX_LIMIT: i64 = 1000;

/// The query parameters of the list and of the exports (which take no cursor or limit by
/// default: they stream everything that matches).
pub const FILTER_PARAMS: [FilterParam; 12] = [
    FilterParam::text("bbox", "min_lon,min_lat,max_lon,max_lat"),
    FilterParam::text("class", "Canonical classes, comma-separated"),
    FilterParam::text(
        "severity",
        "none, thermal, safety (or 1, 2, 3), comma-separated",
    ),
    FilterParam::text("status", "Statuses, comma-separated"),
    FilterParam::text(
        "evidence",
        "Evidence states (confirmed, probable, unconfirmed, transient), comma-separated",
    ),
    FilterParam {
        name: "min_conf",
        number: true,
        description: "Lowest conf_max, [0, 1]",
    },
    FilterParam::text("first_seen_after", "RFC 3339"),
    FilterParam::text("first_seen_before", "RFC 3339"),
    FilterParam::text("last_seen_after", "RFC 3339"),
    FilterParam::text("last_seen_before", "RFC 3339"),
    FilterParam::text("flight", "Seen on this flight"),
    FilterParam::text("uav", "Seen by this UAV"),
];

/// One filter of [`FILTER_PARAMS`]: what the parser accepts and what OpenAPI describes
/// (`schema::DefectFilters` is built from this table).
#[derive(Debug, Clone, Copy)]
pub struct FilterParam {
    /// The query parameter.
    pub name: &'static str,
    /// Whether its value is a number (else text).
    pub number: bool,
    /// For the API description.
    pub description: &'static str,
}

impl FilterParam {
    const fn text(name: &'static str, description: &'static str) -> Self {
        FilterParam {
            name,
            number: false,
            description,
        }
    }
}

fn push(problems: &mut Vec<Problem>, name: &str, kind: ProblemKind, message: String) {
    problems.push(Problem {
        pointer: format!("/{name}"),
        message,
        kind,
    });
}

fn time(problems: &mut Vec<Problem>, name: &str, v: &str) -> Option<DateTime<Utc>> {
    match DateTime::parse_from_rfc3339(v) {
        Ok(t) => Some(t.with_timezone(&Utc)),
        Err(e) => {
            push(
                problems,
                name,
                ProblemKind::Timestamp,
                format!("must be an RFC 3339 time, got {v:?} ({e})"),
            );
            None
        }
    }
}

/// Splits `a,b,c`, dropping empty parts.
fn list(v: &str) -> impl Iterator<Item = &str> {
    v.split(',').map(str::trim).filter(|s| !s.is_empty())
}

/// Parses the list's (or an export's) query string. `paged`: whether `sort`, `limit` and
/// `cursor` are allowed. Every problem is reported, not just the first.
pub fn parse_query(raw: Option<&str>, paged: bool) -> Result<DefectQuery, Rejection> {
    let mut q = DefectQuery {
        limit: if paged { Some(100) } else { None },
        ..DefectQuery::default()
    };
    let mut problems = Vec::new();
    let mut cursor_text = None;
    let mut seen = std::collections::HashSet::new();
    let pairs: Vec<(String, String)> = raw.map(url_pairs).unwrap_or_default();
    for (name, v) in &pairs {
        let name = name.as_str();
        if !seen.insert(name.to_string()) {
            push(
                &mut problems,
                name,
                ProblemKind::Duplicate,
                "is given twice; give one value (lists are comma-separated)".into(),
            );
            continue;
        }
        match name {
            "bbox" => {
                let parts: Vec<Option<f64>> = v
                    .split(',')
                    .map(|p| p.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
                    .collect();
                match parts.as_slice() {
                    [Some(w), Some(s), Some(e), Some(n)]
                        if (-180.0..=180.0).contains(w)
                            && (-180.0..=180.0).contains(e)
                            && (-90.0..=90.0).contains(s)
                            && (-90.0..=90.0).contains(n)
                            && s <= n =>
                    {
                        q.bbox = Some([*w, *s, *e, *n])
                    }
                    _ => push(
                        &mut problems,
                        name,
                        ProblemKind::OutOfRange,
                        format!("must be min_lon,min_lat,max_lon,max_lat in degrees (min_lat ≤ max_lat), got {v:?}"),
                    ),
                }
            }
            "class" => {
                for c in list(v) {
                    match DefectClass::ALL.iter().find(|k| k.name() == c) {
                        Some(k) => q.classes.push(*k),
                        None => push(
                            &mut problems,
                            name,
                            ProblemKind::OutOfRange,
                            format!(
                                "unknown class {c:?}; classes: {}",
                                DefectClass::ALL
                                    .iter()
                                    .map(|k| k.name())
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            ),
                        ),
                    }
                }
            }
            "severity" => {
                for s in list(v) {
                    let coa = match s {
                        "none" | "1" => Some(ClassOfAbnormality::NoAbnormality),
                        "thermal" | "2" => Some(ClassOfAbnormality::ThermalAbnormality),
                        "safety" | "3" => Some(ClassOfAbnormality::SafetyRelevant),
                        _ => None,
                    };
                    match coa {
                        Some(c) => q.coas.push(c),
                        None => push(
                            &mut problems,
                            name,
                            ProblemKind::OutOfRange,
                            format!(
                                "unknown severity {s:?}; none, thermal, safety (or CoA 1, 2, 3)"
                            ),
                        ),
                    }
                }
            }
            "status" => {
                for s in list(v) {
                    if STATUSES.contains(&s) {
                        q.statuses.push(s.to_string());
                    } else {
                        push(
                            &mut problems,
                            name,
                            ProblemKind::OutOfRange,
                            format!("unknown status {s:?}; {}", STATUSES.join(", ")),
                        );
                    }
                }
            }
            "evidence" => {
                for s in list(v) {
                    match EvidenceState::from_name(s) {
                        Some(e) => q.evidence.push(e),
                        None => push(
                            &mut problems,
                            name,
                            ProblemKind::OutOfRange,
                            format!(
                                "unknown evidence state {s:?}; confirmed, probable, unconfirmed, transient"
                            ),
                        ),
                    }
                }
            }
            "min_conf" => match v.parse::<f64>() {
                Ok(c) if (0.0..=1.0).contains(&c) => q.min_conf = Some(c),
                _ => push(
                    &mut problems,
                    name,
                    ProblemKind::OutOfRange,
                    format!("must be a number within [0, 1], got {v:?}"),
                ),
            },
            "first_seen_after" => q.first_seen_after = time(&mut problems, name, v),
            "first_seen_before" => q.first_seen_before = time(&mut problems, name, v),
            "last_seen_after" => q.last_seen_after = time(&mut problems, name, v),
            "last_seen_before" => q.last_seen_before = time(&mut problems, name, v),
            "flight" if !v.is_empty() => q.flight = Some(v.clone()),
            "uav" if !v.is_empty() => q.uav = Some(v.clone()),
            "flight" | "uav" => push(
                &mut problems,
                name,
                ProblemKind::OutOfRange,
                "must not be empty".into(),
            ),
            "sort" if paged => {
                let (desc, key) = match v.strip_prefix('-') {
                    Some(k) => (true, k),
                    None => (false, v.as_str()),
                };
                match SortKey::parse(key) {
                    Some(k) => {
                        q.sort = k;
                        q.desc = desc;
                    }
                    None => push(
                        &mut problems,
                        name,
                        ProblemKind::OutOfRange,
                        format!(
                            "unknown sort {v:?}; one of {} (prefix - for descending)",
                            SortKey::NAMES.join(", ")
                        ),
                    ),
                }
            }
            "limit" if paged => match v.parse::<i64>() {
                Ok(n) if (1..=MAX_LIMIT).contains(&n) => q.limit = Some(n),
                _ => push(
                    &mut problems,
                    name,
                    ProblemKind::OutOfRange,
                    format!("must be a whole number within [1, {MAX_LIMIT}], got {v:?}"),
                ),
            },
            "cursor" if paged => cursor_text = Some(v.clone()),
            _ => push(
                &mut problems,
                name,
                ProblemKind::OutOfRange,
                format!(
                    "unknown parameter; this endpoint takes {}",
                    allowed(paged).join(", ")
                ),
            ),
        }
    }
    if let Some(text) = cursor_text {
        match Cursor::decode(&text) {
            Some(c) if c.sort == q.sort && c.desc == q.desc => q.after = Some(c),
            Some(_) => push(
                &mut problems,
                "cursor",
                ProblemKind::OutOfRange,
                "belongs to another sort order; keep the sort of the page it came from".into(),
            ),
            None => push(
                &mut problems,
                "cursor",
                ProblemKind::Malformed,
                "is not a cursor this service handed out".into(),
            ),
        }
    }
    if problems.is_empty() {
        Ok(q)
    } else {
        Err(Rejection { problems })
    }
}

fn allowed(paged: bool) -> Vec<&'static str> {
    let mut v: Vec<&str> = FILTER_PARAMS.iter().map(|f| f.name).collect();
    if paged {
        v.extend(["sort", "limit", "cursor"]);
    }
    v
}

/// `application/x-www-form-urlencoded` pairs (`+` is a space, `%XX` a byte); a query
/// that is not even that reads as no pairs and the caller's checks name what is missing.
pub fn url_pairs(raw: &str) -> Vec<(String, String)> {
    serde_urlencoded::from_str(raw).unwrap_or_default()
}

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

/// Percent-encodes everything but unreserved characters (RFC 3986).
pub fn encode_component(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'~') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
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
    let p = operator(&state, &headers).await?;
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
    let p = operator(&state, &headers).await?;
    let change: StatusChange = super::json_body(&body)?;
    check_change(&change)?;
    if !p.allows_site(&site_id) {
        return Err(ApiError::NotFound(format!("no defect {defect_id:?}")));
    }
    change_defect(&state, &headers, &p, &site_id, &defect_id, &change, true).await
}

async fn operator(state: &AppState, headers: &HeaderMap) -> Result<Principal, ApiError> {
    let p = principal(state, headers).await?;
    if !matches!(
        p.role,
        crate::auth::Role::Operator | crate::auth::Role::Admin
    ) {
        return Err(ApiError::Forbidden(
            "changing a defect's status needs an operator or admin token".into(),
        ));
    }
    Ok(p)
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

/// The query's filters as JSON (echoed by exports' metadata).
pub fn describe(q: &DefectQuery) -> Value {
    json!({
        "bbox": q.bbox, "class": q.classes.iter().map(|c| c.name()).collect::<Vec<_>>(),
        "severity": q.coas.iter().map(|c| c.severity()).collect::<Vec<_>>(),
        "status": q.statuses, "evidence": q.evidence.iter().map(|e| e.name()).collect::<Vec<_>>(),
        "min_conf": q.min_conf, "flight": q.flight, "uav": q.uav,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bad_parameter_is_named() {
        let e = parse_query(
            Some(
                "bbox=1,2,3&class=hotspot_single,nope&severity=bad&min_conf=2&limit=0&sort=zz&x=1",
            ),
            true,
        )
        .unwrap_err();
        let pointers: Vec<&str> = e.problems.iter().map(|p| p.pointer.as_str()).collect();
        assert_eq!(
            pointers,
            [
                "/bbox",
                "/class",
                "/severity",
                "/min_conf",
                "/limit",
                "/sort",
                "/x"
            ]
        );
    }

    #[test]
    fn a_good_query_parses() {
        let q = parse_query(
            Some("bbox=26.9%2C49.4%2C27.0%2C49.5&class=hotspot_single,cracking&severity=safety,2&status=open&min_conf=0.5&last_seen_after=2025-09-30T00:00:00Z&sort=-temp_peak_c&limit=10&flight=f+1"),
            true,
        )
        .unwrap();
        assert_eq!(q.bbox, Some([26.9, 49.4, 27.0, 49.5]));
        assert_eq!(
            q.classes,
            [DefectClass::HotspotSingle, DefectClass::Cracking]
        );
        assert_eq!(
            q.coas,
            [
                ClassOfAbnormality::SafetyRelevant,
                ClassOfAbnormality::ThermalAbnormality
            ]
        );
        assert_eq!(q.statuses, ["open"]);
        assert_eq!(q.min_conf, Some(0.5));
        assert!(q.last_seen_after.is_some());
        assert_eq!(
            (q.sort, q.desc, q.limit),
            (SortKey::TempPeak, true, Some(10))
        );
        assert_eq!(q.flight.as_deref(), Some("f 1"));
    }

    #[test]
    fn exports_take_no_paging() {
        let e = parse_query(Some("limit=5&cursor=00"), false).unwrap_err();
        assert_eq!(e.problems.len(), 2);
        assert_eq!(parse_query(None, false).unwrap().limit, None);
    }

    #[test]
    fn cursors_round_trip_and_stay_with_their_sort() {
        let c = Cursor {
            sort: SortKey::Severity,
            desc: true,
            values: vec![
                crate::store::KeyValue::Num(3.0),
                crate::store::KeyValue::Time(
                    DateTime::parse_from_rfc3339("2025-09-30T10:12:31.5Z")
                        .unwrap()
                        .with_timezone(&Utc),
                ),
            ],
            defect_id: "D1".into(),
        };
        assert_eq!(Cursor::decode(&c.encode()), Some(c.clone()));
        let raw = format!("sort=-severity&cursor={}", c.encode());
        assert_eq!(
            parse_query(Some(&raw), true).unwrap().after,
            Some(c.clone())
        );
        let raw = format!("sort=last_seen&cursor={}", c.encode());
        assert_eq!(
            parse_query(Some(&raw), true).unwrap_err().problems[0].pointer,
            "/cursor"
        );
        assert!(Cursor::decode("zz").is_none());
    }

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
