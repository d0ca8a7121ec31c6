//! Inspections over HTTP: list a site's, read one with its flights, and group flights into
//! one (docs/INSPECTIONS.md).

use super::error::ApiError;
use super::query::{only_params, require_site};
use super::{principal, Reader};
use crate::inspection::{assess, module_centres, Inspection};
use crate::state::AppState;
use crate::store::{Flight, Grouped, Store, StoreError};
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use pvfleet_core::report::ProblemKind;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// A site's inspections.
#[derive(Debug, Serialize, ToSchema)]
pub struct InspectionList {
    /// The site.
    pub site_id: String,
    /// Oldest first.
    pub inspections: Vec<Inspection>,
}

/// One inspection with its flights.
#[derive(Debug, Serialize, ToSchema)]
pub struct InspectionDetail {
    /// What it amounts to.
    pub inspection: Inspection,
    /// Its flights, newest first.
    pub flights: Vec<Flight>,
}

/// A flight named by its UAV and label.
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FlightRef {
    /// The UAV.
    pub uav: String,
    /// The flight's label.
    pub flight_id: String,
}

/// Making an inspection or putting flights in one.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GroupFlights {
    /// The inspection (made when new): 1–256 bytes without `/`, `+`, `#` or control
    /// characters.
    pub inspection_id: String,
    /// Its name (kept when absent; the id when new).
    pub name: Option<String>,
    /// Flights to put in it; a flight in another inspection moves to this one.
    #[serde(default)]
    pub flights: Vec<FlightRef>,
}

/// A flight that left another inspection.
#[derive(Debug, Serialize, ToSchema)]
pub struct MovedFlight {
    /// The UAV.
    pub uav: String,
    /// The flight's label.
    pub flight_id: String,
    /// The inspection it was in.
    pub from: String,
}

/// What grouping did.
#[derive(Debug, Serialize, ToSchema)]
pub struct FlightsGrouped {
    /// The inspection as it now stands.
    pub inspection: Inspection,
    /// Flights moved from another inspection.
    pub moved: Vec<MovedFlight>,
}

/// A download's file name: anything but ASCII letters, digits, `-`, `_` and `.` in the
/// ids made `_`, safe for a `Content-Disposition` header.
fn file_name(name: &str) -> String {
    name.chars()
        .map(|ch| {
            if ch.is_ascii_alphanumeric() || "-_.".contains(ch) {
                ch
            } else {
                '_'
            }
        })
        .collect()
}

/// What every inspection read checks: a dashboard token that may read the site, only the
/// `allowed` query parameters (returned), and that the site exists.
async fn read_site(
    state: &AppState,
    headers: &HeaderMap,
    site_id: &str,
    raw: Option<&str>,
    allowed: &[&str],
) -> Result<Vec<(String, String)>, ApiError> {
    let p = principal(state, headers).await?;
    Reader::Dashboard.check(&p, site_id)?;
    let pairs = only_params(raw, allowed)?;
    require_site(state, site_id).await?;
    Ok(pairs)
}

async fn detail(state: &AppState, site_id: &str, id: &str) -> Result<InspectionDetail, ApiError> {
    let rows = state.store.inspections(site_id).await?;
    let Some(row) = rows.iter().find(|r| r.inspection_id == id) else {
        return Err(
            StoreError::NotFound(format!("site {site_id} has no inspection {id:?}")).into(),
        );
    };
    let flights = state.store.flights(site_id, None).await?;
    let modules = module_centres(&state.store, site_id).await?;
    let thresholds = crate::inspection::thresholds_of(&state.store, site_id).await?;
    let inspection = assess(&state.store, site_id, row, &flights, &modules, &thresholds).await?;
    let flights = flights
        .into_iter()
        .filter(|f| f.inspection_id.as_deref() == Some(id))
        .collect();
    Ok(InspectionDetail {
        inspection,
        flights,
    })
}

/// `GET /api/v1/sites/{site_id}/inspections`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/inspections",
    tag = "inspections",
    summary = "A site's inspections: period, flights, validity, coverage and defect counts",
    params(("site_id" = String, Path, description = "The site")),
    responses(
        (status = 200, description = "Inspections, oldest first", body = InspectionList),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn list_inspections(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    read_site(&state, &headers, &site_id, raw.as_deref(), &[]).await?;
    let rows = state.store.inspections(&site_id).await?;
    let flights = state.store.flights(&site_id, None).await?;
    let modules = if rows.is_empty() {
        Vec::new()
    } else {
        module_centres(&state.store, &site_id).await?
    };
    let thresholds = crate::inspection::thresholds_of(&state.store, &site_id).await?;
    let mut inspections = Vec::with_capacity(rows.len());
    for row in &rows {
        inspections
            .push(assess(&state.store, &site_id, row, &flights, &modules, &thresholds).await?);
    }
    Ok(Json(InspectionList {
        site_id,
        inspections,
    })
    .into_response())
}

/// `GET /api/v1/sites/{site_id}/inspections/{inspection_id}`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/inspections/{inspection_id}",
    tag = "inspections",
    summary = "One inspection with its flights",
    params(("site_id" = String, Path, description = "The site"), ("inspection_id" = String, Path, description = "The inspection")),
    responses(
        (status = 200, description = "The inspection", body = InspectionDetail),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn get_inspection(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((site_id, inspection_id)): Path<(String, String)>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    read_site(&state, &headers, &site_id, raw.as_deref(), &[]).await?;
    Ok(Json(detail(&state, &site_id, &inspection_id).await?).into_response())
}

/// `POST /api/v1/sites/{site_id}/inspections`.
#[utoipa::path(
    post,
    path = "/api/v1/sites/{site_id}/inspections",
    tag = "inspections",
    summary = "Make an inspection or put flights in one (operator)",
    description = "Makes the inspection when it is new (201) and puts the named flights in it; a flight that was in another inspection moves (the answer lists it). Every flight must exist: one that does not refuses the whole request with 422, naming it by pointer, and nothing is stored.",
    params(("site_id" = String, Path, description = "The site")),
    request_body(content = GroupFlights, content_type = "application/json"),
    responses(
        (status = 200, description = "Flights put in an existing inspection", body = FlightsGrouped),
        (status = 201, description = "The inspection was made", body = FlightsGrouped),
        (status = 400, description = "A body that is not the expected JSON", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn group_flights(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    body: axum::body::Bytes,
) -> Result<Response, ApiError> {
    let p = super::operator(
        &state,
        &headers,
        Some(&site_id),
        "grouping flights into an inspection",
    )
    .await?;
    let req: GroupFlights = super::json_body(&body)?;
    crate::admin::check_id("inspection_id", &req.inspection_id)?;
    crate::admin::check_text("name", req.name.as_deref())?;
    if req.name.as_deref().is_some_and(|n| n.trim().is_empty()) {
        return Err(ApiError::field(
            "/name",
            ProblemKind::OutOfRange,
            "name must not be empty",
        ));
    }
    for (k, f) in req.flights.iter().enumerate() {
        for (name, v) in [("uav", &f.uav), ("flight_id", &f.flight_id)] {
            if v.trim().is_empty()
                || v.len() > 256
                || v.chars().any(pvfleet_core::report::not_xml_text)
            {
                return Err(ApiError::field(
                    &format!("/flights/{k}/{name}"),
                    ProblemKind::OutOfRange,
                    format!("{name} must be 1–256 bytes without control characters"),
                ));
            }
        }
    }
    require_site(&state, &site_id).await?;
    let flights: Vec<(String, String)> = req
        .flights
        .iter()
        .map(|f| (f.uav.clone(), f.flight_id.clone()))
        .collect();
    let created_by = format!("token {}", p.token_id);
    let (created, moved) = match state
        .store
        .group_flights(
            &site_id,
            &req.inspection_id,
            req.name.as_deref(),
            &created_by,
            &flights,
        )
        .await?
    {
        Grouped::Done { created, moved } => (created, moved),
        Grouped::MissingFlights(missing) => {
            let k = missing[0];
            return Err(ApiError::field(
                &format!("/flights/{k}"),
                ProblemKind::OutOfRange,
                format!(
                    "site {site_id} has no flight {:?} of UAV {:?}{}",
                    flights[k].1,
                    flights[k].0,
                    if missing.len() > 1 {
                        format!(
                            " (and {} more flights that do not exist)",
                            missing.len() - 1
                        )
                    } else {
                        String::new()
                    }
                ),
            ));
        }
    };
    let d = detail(&state, &site_id, &req.inspection_id).await?;
    let answer = FlightsGrouped {
        inspection: d.inspection,
        moved: moved
            .into_iter()
            .map(|(uav, flight_id, from)| MovedFlight {
                uav,
                flight_id,
                from,
            })
            .collect(),
    };
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(answer)).into_response())
}

/// `GET /api/v1/sites/{site_id}/inspections/{a}/compare/{b}[?step_k=5&format=csv]`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/inspections/{a}/compare/{b}",
    tag = "inspections",
    summary = "What became of each defect between an inspection and a later one",
    description = "Each live defect either inspection saw: `new` (seen in b only), `persisting`, `worsened` (ΔT up by `step_k` or more, or the CoA up), `improved`, `resolved` (b imaged its place and did not see it) or `not_covered` (b did not look there). ΔT and CoA per side are from that inspection's own sightings. `format=csv` answers CSV, `format=svg` a map of the defects coloured by change.",
    params(
        ("site_id" = String, Path, description = "The site"),
        ("a" = String, Path, description = "The earlier inspection"),
        ("b" = String, Path, description = "The later inspection"),
        ("step_k" = Option<f64>, Query, description = "The ΔT step that counts as worse or better, K, (0, 100] (default 5)"),
        ("format" = Option<String>, Query, description = "`json` (default), `csv`, or `svg` (a map of the defects coloured by change)"),
        ("include_transient" = Option<bool>, Query, description = "Also the transient defects (looked at again, never re-seen: glare, shadows); default false")
    ),
    responses(
        (status = 200, description = "The comparison", body = crate::inspection::Comparison),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn compare_inspections(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((site_id, a, b)): Path<(String, String, String)>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let pairs = read_site(
        &state,
        &headers,
        &site_id,
        raw.as_deref(),
        &["step_k", "format", "include_transient"],
    )
    .await?;
    let get = |k: &str| super::query::param(&pairs, k);
    let step_k = match get("step_k") {
        None => pvfleet_core::compare::DEFAULT_STEP_K,
        Some(v) => match v.parse::<f64>() {
            Ok(s) if s > 0.0 && s <= 100.0 => s,
            _ => {
                return Err(ApiError::field(
                    "/step_k",
                    ProblemKind::OutOfRange,
                    format!("must be a number within (0, 100] K, got {v:?}"),
                ))
            }
        },
    };
    let format = match get("format") {
        None => "json",
        Some(f @ ("json" | "csv" | "svg")) => f,
        Some(other) => {
            return Err(ApiError::field(
                "/format",
                ProblemKind::OutOfRange,
                format!("must be json, csv or svg, got {other:?}"),
            ))
        }
    };
    let include_transient = match get("include_transient") {
        None | Some("false") => false,
        Some("true") => true,
        Some(other) => {
            return Err(ApiError::field(
                "/include_transient",
                ProblemKind::OutOfRange,
                format!("must be true or false, got {other:?}"),
            ))
        }
    };
    let thresholds = crate::inspection::thresholds_of(&state.store, &site_id).await?;
    let c = crate::inspection::compare(
        &state.store,
        &site_id,
        &a,
        &b,
        step_k,
        include_transient,
        &thresholds,
    )
    .await?;
    if format == "svg" {
        let svg = super::map::comparison_svg(&state, &site_id, &c)
            .await
            .map_err(ApiError::Internal)?;
        return Ok(([(axum::http::header::CONTENT_TYPE, "image/svg+xml")], svg).into_response());
    }
    if format == "csv" {
        let name = file_name(&format!("{site_id}-{a}-vs-{b}.csv"));
        return Ok((
            [
                (
                    axum::http::header::CONTENT_TYPE,
                    "text/csv; charset=utf-8".to_string(),
                ),
                (
                    axum::http::header::CONTENT_DISPOSITION,
                    format!("attachment; filename=\"{name}\""),
                ),
            ],
            crate::inspection::comparison_csv(&c),
        )
            .into_response());
    }
    Ok(Json(c).into_response())
}

/// `GET /api/v1/sites/{site_id}/inspections/{inspection_id}/report.pdf`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/inspections/{inspection_id}/report.pdf",
    tag = "inspections",
    summary = "The inspection's report as PDF: cover, conditions and validity, summary by class and CoA, map, CoA 2-3 defects, comparison",
    params(("site_id" = String, Path, description = "The site"), ("inspection_id" = String, Path, description = "The inspection")),
    responses(
        (status = 200, description = "The report", body = String, content_type = "application/pdf"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn report_pdf(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((site_id, inspection_id)): Path<(String, String)>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    read_site(&state, &headers, &site_id, raw.as_deref(), &[]).await?;
    let pdf = match inspection_pdf(&state, &site_id, &inspection_id).await {
        Ok(pdf) => pdf,
        Err(ReportFailed::Store(e)) => return Err(e.into()),
        Err(other) => return Err(ApiError::Internal(other.to_string())),
    };
    let name = file_name(&format!("{site_id}-{inspection_id}.pdf"));
    Ok((
        [
            (
                axum::http::header::CONTENT_TYPE,
                "application/pdf".to_string(),
            ),
            (
                axum::http::header::CONTENT_DISPOSITION,
                format!("inline; filename=\"{name}\""),
            ),
        ],
        pdf.bytes,
    )
        .into_response())
}

/// Why an inspection's report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportFailed {
    /// The store failed, or the site or inspection does not exist.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The map could not be drawn.
    #[error("drawing the map: {0}")]
    Map(String),
    /// The PDF could not be written.
    #[error(transparent)]
    Pdf(#[from] pvfleet_report::ReportError),
}

fn range_text(lo: Option<f64>, hi: Option<f64>, unit: &str) -> Option<String> {
    match (lo, hi) {
        (Some(a), Some(b)) if (a - b).abs() < 1e-9 => Some(format!("{a:.0} {unit}")),
        (Some(a), Some(b)) => Some(format!("{a:.0}–{b:.0} {unit}")),
        (Some(a), None) | (None, Some(a)) => Some(format!("{a:.0} {unit}")),
        (None, None) => None,
    }
}

/// The inspection report of `inspection_id` as a PDF (docs/INSPECTIONS.md): cover with the
/// site, period, conditions and validity; the summary by class and CoA with affected kW;
/// the map of the defects its flights saw; every CoA 2–3 one of them; the comparison with
/// the inspection before it.
pub async fn inspection_pdf(
    state: &crate::state::AppState,
    site_id: &str,
    inspection_id: &str,
) -> Result<pvfleet_report::Pdf, ReportFailed> {
    use crate::inspection::{compare, graded};
    use crate::store::InspectionRow;
    use chrono::{DateTime, Utc};
    use pvfleet_core::evidence::EvidenceState;
    use pvfleet_core::taxonomy::ClassOfAbnormality;
    use pvfleet_report::{DefectRow, InspectionReport, SummaryRow};
    use std::collections::BTreeMap;
    let store = &state.store;
    let Some(site) = store.site_detail(site_id).await? else {
        return Err(StoreError::NotFound(format!("site {site_id} does not exist")).into());
    };
    let rows = store.inspections(site_id).await?;
    let Some(row) = rows.iter().find(|r| r.inspection_id == inspection_id) else {
        return Err(StoreError::NotFound(format!(
            "site {site_id} has no inspection {inspection_id:?}"
        ))
        .into());
    };
    let flights = store.flights(site_id, None).await?;
    let modules = module_centres(store, site_id).await?;
    let thresholds = pvfleet_core::taxonomy::SeverityThresholds {
        coa2_delta_t_k: site.settings.coa2_delta_t_k,
        coa3_delta_t_k: site.settings.coa3_delta_t_k,
    };
    let insp = assess(store, site_id, row, &flights, &modules, &thresholds).await?;
    let mine: Vec<&Flight> = flights
        .iter()
        .filter(|f| f.inspection_id.as_deref() == Some(inspection_id))
        .collect();

    let day = |t: DateTime<Utc>| t.format("%Y-%m-%d %H:%M UTC").to_string();
    let mut facts = vec![
        (
            "Period".to_string(),
            insp.period
                .as_ref()
                .map(|p| format!("{} – {}", day(p.start), day(p.end)))
                .unwrap_or_else(|| "no flights yet".into()),
        ),
        (
            "Flights".to_string(),
            format!(
                "{} by {} UAV{} ({} reports, {} detections)",
                insp.flights,
                insp.uavs,
                if insp.uavs == 1 { "" } else { "s" },
                insp.reports,
                insp.detections
            ),
        ),
        (
            "Coverage".to_string(),
            match &insp.coverage {
                Some(c) if c.polygons > 0 => format!(
                    "{} of {} modules imaged ({:.1} %)",
                    c.modules_imaged,
                    c.modules,
                    c.share * 100.0
                ),
                Some(c) => format!("{} modules; the reports stated no coverage", c.modules),
                None => "no module layout".into(),
            },
        ),
        (
            "Defects seen".to_string(),
            format!(
                "{} ({} none, {} thermal, {} safety)",
                insp.defects.total,
                insp.defects.by_severity["none"],
                insp.defects.by_severity["thermal"],
                insp.defects.by_severity["safety"]
            ),
        ),
    ];
    facts.push((
        "Severity thresholds".to_string(),
        format!(
            "CoA 2 from ΔT {} K, CoA 3 from {} K; modules {} W",
            site.settings.coa2_delta_t_k,
            site.settings.coa3_delta_t_k,
            site.settings.module_power_w
        ),
    ));

    // Conditions over its flights, and why it is not valid.
    let eff: Vec<pvfleet_core::validity::ConditionsRange> = mine
        .iter()
        .filter_map(|f| f.conditions.as_ref())
        .filter_map(|c| serde_json::from_value(c.effective.clone()).ok())
        .collect();
    let all = eff.iter().fold(
        pvfleet_core::validity::ConditionsRange::default(),
        |a, b| a.union(b),
    );
    let mut conditions = Vec::new();
    for (label, text) in [
        (
            "Irradiance (module plane)",
            range_text(all.irradiance_min_w_m2, all.irradiance_max_w_m2, "W/m²"),
        ),
        (
            "Air temperature",
            range_text(all.ambient_min_c, all.ambient_max_c, "°C"),
        ),
        (
            "Wind, highest",
            all.wind_max_m_s.map(|w| format!("{w:.1} m/s")),
        ),
        (
            "Cloud cover, highest",
            all.cloud_max_okta.map(|o| format!("{o} okta")),
        ),
        (
            "Module temperature, highest",
            all.module_temp_max_c.map(|t| format!("{t:.0} °C")),
        ),
    ] {
        conditions.push((
            label.to_string(),
            text.unwrap_or_else(|| "not measured".into()),
        ));
    }
    conditions.push((
        "Flights by validity".to_string(),
        insp.flights_by_validity
            .iter()
            .map(|(k, n)| format!("{n} {k}"))
            .collect::<Vec<_>>()
            .join(", "),
    ));
    let mut reasons: Vec<String> = mine
        .iter()
        .flat_map(|f| {
            f.validity_reasons
                .iter()
                .map(move |r| format!("{} / {}: {r}", f.uav, f.flight_id))
        })
        .collect();
    reasons.truncate(12);

    // The summary by class and CoA, with affected kW.
    // Each defect as this inspection saw it (its own ΔT and CoA).
    let seen = store
        .inspection_sightings(site_id, &[inspection_id.to_string()])
        .await?;
    let mut by_class: BTreeMap<String, SummaryRow> = BTreeMap::new();
    for s in &seen {
        let r = by_class
            .entry(s.class.clone())
            .or_insert_with(|| SummaryRow {
                class: s.class.clone(),
                by_coa: [0; 3],
                affected_kw: 0.0,
            });
        r.by_coa[(graded(s, &thresholds).number().clamp(1, 3) - 1) as usize] += 1;
        r.affected_kw += s.power_loss_fraction * site.settings.module_power_w / 1000.0;
    }
    let as_seen: BTreeMap<&str, &crate::store::InspectionSighting> =
        seen.iter().map(|s| (s.defect_id.as_str(), s)).collect();

    // The map and the CoA 2–3 defects of its flights.
    let q = crate::store::DefectQuery {
        inspection: Some(inspection_id.to_string()),
        // Every one (the default query is a page of the list).
        limit: None,
        ..Default::default()
    };
    // The map colours each defect as the tables grade it: by this inspection's sightings.
    let grades: std::collections::HashMap<String, ClassOfAbnormality> = seen
        .iter()
        .map(|s| (s.defect_id.clone(), graded(s, &thresholds)))
        .collect();
    let map_svg = Some(
        super::map::inspection_svg(state, site_id, inspection_id, &grades)
            .await
            .map_err(ReportFailed::Map)?,
    );
    // Transient ones (looked at again and never re-seen: glare, shadows) are left out of
    // the crew's table; the summary above counts them. CoA and ΔT are this inspection's.
    let worst = crate::store::DefectQuery {
        evidence: vec![
            EvidenceState::Confirmed,
            EvidenceState::Probable,
            EvidenceState::Unconfirmed,
        ],
        sort: crate::store::SortKey::Severity,
        desc: true,
        ..q
    };
    let mut defects: Vec<DefectRow> =
        crate::store::collected(|tx| store.stream_defects(site_id, &worst, tx))
            .await?
            .into_iter()
            .filter_map(|d| {
                let s = as_seen.get(d.id.as_str())?;
                let coa = graded(s, &thresholds);
                if coa == ClassOfAbnormality::NoAbnormality {
                    return None;
                }
                let inv_string = [d.attribute_text("inverter"), d.attribute_text("string")]
                    .into_iter()
                    .filter(|s| !s.is_empty())
                    .collect::<Vec<_>>()
                    .join(" / ");
                Some(DefectRow {
                    id: d.id.clone(),
                    module: d.attribute_text("module_id"),
                    inverter_string: inv_string,
                    class: d.class.name().to_string(),
                    delta_t: s.delta_t_k.map(|t| format!("{t:.1}")).unwrap_or_default(),
                    coa: coa.number(),
                    evidence: d.attribute_text("evidence_state"),
                    link: d
                        .media
                        .as_ref()
                        .and_then(|m| m.rgb.clone())
                        .unwrap_or_default(),
                })
            })
            .collect();
    // Worst first by this inspection's grade, then hottest.
    defects.sort_by(|a, b| {
        b.coa.cmp(&a.coa).then(
            b.delta_t
                .parse::<f64>()
                .unwrap_or(f64::MIN)
                .total_cmp(&a.delta_t.parse::<f64>().unwrap_or(f64::MIN)),
        )
    });

    // The inspection before it (by its period's start), compared.
    let mut earlier: Vec<(DateTime<Utc>, &InspectionRow)> = Vec::new();
    for r in rows.iter().filter(|r| r.inspection_id != inspection_id) {
        let start = flights
            .iter()
            .filter(|f| f.inspection_id.as_deref() == Some(r.inspection_id.as_str()))
            .map(|f| f.first_report_at)
            .min();
        if let (Some(s), Some(p)) = (start, &insp.period) {
            if s < p.start {
                earlier.push((s, r));
            }
        }
    }
    earlier.sort_by_key(|e| e.0);
    let mut comparison_map_svg = None;
    let comparison = match earlier.last() {
        Some((_, prev)) => {
            let c = compare(
                store,
                site_id,
                &prev.inspection_id,
                inspection_id,
                pvfleet_core::compare::DEFAULT_STEP_K,
                false,
                &thresholds,
            )
            .await?;
            comparison_map_svg = Some(
                super::map::comparison_svg(state, site_id, &c)
                    .await
                    .map_err(ReportFailed::Map)?,
            );
            Some((
                format!("{} ({})", prev.name, prev.inspection_id),
                pvfleet_core::compare::Change::ALL
                    .iter()
                    .map(|ch| (ch.name().replace('_', " "), c.counts[ch.name()]))
                    .collect(),
            ))
        }
        None => None,
    };

    let report = InspectionReport {
        site: format!("{} ({})", site.name, site_id),
        inspection: format!("Inspection {} ({})", insp.name, insp.inspection_id),
        facts,
        validity: (insp.validity.to_string(), reasons),
        conditions,
        summary: by_class.into_values().collect(),
        map_svg,
        comparison_map_svg,
        defects_note: {
            let transient = insp
                .defects
                .by_evidence
                .get("transient")
                .copied()
                .unwrap_or(0);
            format!("Left out: {transient} transient defects (looked at again, never re-seen: glare, shadows).")
        },
        defects,
        comparison,
        footer: format!(
            "pvfleet {} · {} · {} · made {}",
            env!("CARGO_PKG_VERSION"),
            site_id,
            inspection_id,
            day(Utc::now())
        ),
    };
    Ok(pvfleet_report::render(&report)?)
}

/// `DELETE /api/v1/sites/{site_id}/inspections/{inspection_id}/flights/{flight_id}[?uav=U]`.
#[utoipa::path(
    delete,
    path = "/api/v1/sites/{site_id}/inspections/{inspection_id}/flights/{flight_id}",
    tag = "inspections",
    summary = "Take a flight out of an inspection (operator); it joins none",
    params(
        ("site_id" = String, Path, description = "The site"),
        ("inspection_id" = String, Path, description = "The inspection"),
        ("flight_id" = String, Path, description = "The flight's label"),
        ("uav" = Option<String>, Query, description = "Only this UAV's flight of that label (default: every UAV's)")
    ),
    responses(
        (status = 204, description = "Taken out"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such flight in that inspection", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []))
)]
pub async fn ungroup_flight(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((site_id, inspection_id, flight_id)): Path<(String, String, String)>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    super::operator(
        &state,
        &headers,
        Some(&site_id),
        "taking a flight out of an inspection",
    )
    .await?;
    let pairs = only_params(raw.as_deref(), &["uav"])?;
    let uav = super::query::param(&pairs, "uav");
    let storable = |v: &str| !v.chars().any(pvfleet_core::report::not_xml_text);
    let n = if storable(&flight_id) && storable(&inspection_id) && uav.is_none_or(storable) {
        state
            .store
            .ungroup_flights(&site_id, &inspection_id, &flight_id, uav)
            .await?
    } else {
        0
    };
    if n == 0 {
        return Err(StoreError::NotFound(format!(
            "inspection {inspection_id:?} of site {site_id} has no flight {flight_id:?}{}",
            uav.map(|u| format!(" of UAV {u:?}")).unwrap_or_default()
        ))
        .into());
    }
    Ok(StatusCode::NO_CONTENT.into_response())
}
