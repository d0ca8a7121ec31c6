//! The OpenAPI 3.1 description of the HTTP API (utoipa), served at `/api/v1/openapi.json`
//! with an offline Swagger UI at `/api/v1/docs/`, and committed as `openapi/openapi.json`
//! (a test fails when the two drift; `pvfleet openapi > openapi/openapi.json` regenerates).
//!
//! Bodies the handlers build as JSON are described here by schema types of the same shape;
//! schemathesis (run by scripts/test against a live server) checks every answer against
//! them, so a drift between the two fails the suite.

use serde_json::Value;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{IntoParams, Modify, OpenApi, ToSchema};

/// The defect filters of the list, the exports, the network link and the map (one
/// description for all of them: `api::defects::FILTER_PARAMS` is what they accept).
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)]
pub struct DefectFilters {
    /// min_lon,min_lat,max_lon,max_lat
    bbox: Option<String>,
    /// Canonical classes, comma-separated
    class: Option<String>,
    /// none, thermal, safety (or 1, 2, 3), comma-separated
    severity: Option<String>,
    /// Statuses, comma-separated
    status: Option<String>,
    /// Evidence states (confirmed, probable, unconfirmed, transient), comma-separated
    evidence: Option<String>,
    /// Lowest conf_max, [0, 1]
    min_conf: Option<f64>,
    /// RFC 3339
    first_seen_after: Option<String>,
    /// RFC 3339
    first_seen_before: Option<String>,
    /// RFC 3339
    last_seen_after: Option<String>,
    /// RFC 3339
    last_seen_before: Option<String>,
    /// Seen on this flight
    flight: Option<String>,
    /// Seen by this UAV
    uav: Option<String>,
}

/// The token as a query parameter, for clients that send no headers (Google Earth).
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)]
pub struct QueryToken {
    /// The token, when no Authorization header can be sent
    access_token: Option<String>,
}

/// An RFC 9457 problem: every error answer of the API.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct Problem {
    /// Always `about:blank`.
    #[schema(example = "about:blank")]
    r#type: String,
    /// Short summary of the status.
    #[schema(example = "Invalid request")]
    title: String,
    /// The HTTP status.
    #[schema(example = 422)]
    status: u16,
    /// What went wrong, for people.
    detail: String,
    /// For 422: each bad field.
    errors: Option<Vec<ProblemField>>,
}

/// One bad field of a request or report.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct ProblemField {
    /// JSON pointer into the body, or `/name` of a query parameter.
    #[schema(example = "/detections/3/conf")]
    pointer: String,
    /// Why.
    #[schema(example = "must be within [0, 1], got 1.5")]
    detail: String,
    /// The kind of problem.
    #[schema(example = "out_of_range")]
    reason: String,
}

/// A v1 detection report (docs/DESIGN: the wire contract). Unknown fields are kept.
#[derive(ToSchema)]
#[allow(dead_code, non_snake_case)]
pub struct Report {
    /// Idempotency key per UAV; derived from the content when absent.
    report_id: Option<String>,
    /// The plant.
    #[schema(example = "PV-PLANT-08")]
    site_id: String,
    /// The UAV.
    #[schema(example = "M300 RTK")]
    uav: String,
    /// The flight.
    flight_id: Option<String>,
    /// RFC 3339.
    ts_utc: String,
    /// Plane-of-array irradiance, W/m² (extension).
    irradiance_Wm2: Option<f64>,
    /// Onboard-merged detections.
    detections: Vec<Detection>,
}

/// One detection of a report.
#[derive(ToSchema)]
#[allow(dead_code, non_snake_case)]
pub struct Detection {
    /// Unique within the report.
    id: String,
    /// The label (any; mapped to a canonical class).
    #[schema(example = "hotspot_single")]
    class: String,
    /// Confidence, [0, 1].
    conf: f64,
    /// Peak temperature, °C.
    temp_C: Option<f64>,
    /// Module reference temperature, °C (extension).
    ref_temp_C: Option<f64>,
    /// Irradiance, W/m² (extension).
    irradiance_Wm2: Option<f64>,
    /// `[lat, lon]`.
    centroid_wgs84: Vec<f64>,
    /// `[[lat, lon], …]`, at least 3 distinct vertices.
    polygon_wgs84: Vec<Vec<f64>>,
    /// Media links (`rgb`, `tiff`, others kept).
    #[schema(value_type = Object)]
    media: Option<Value>,
    /// Frames merged on board.
    observations: Option<u32>,
    /// RFC 3339.
    captured_utc: Option<String>,
}

/// Whether a report is stored (a UAV outbox's end-to-end confirmation).
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct ReportStatus {
    report_id: String,
    uav: String,
    site_id: String,
    /// `stored`.
    status: String,
    received_at: String,
    consolidation_seq: i64,
}

/// A defect as the list and the dashboards show it.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct Defect {
    /// Stable id.
    defect_id: String,
    site_id: String,
    /// Canonical class.
    class: String,
    /// The label as sent.
    label: String,
    /// Sightings per class.
    #[schema(value_type = Object)]
    class_histogram: Value,
    /// none, thermal or safety.
    severity: String,
    /// IEC TS 62446-3 class of abnormality, 1–3.
    coa: u8,
    conf_max: f64,
    conf_mean: f64,
    temp_peak_c: Option<f64>,
    /// ΔT over the module reference, K (at 1000 W/m² when irradiance was sent).
    delta_t_k: Option<f64>,
    /// `[lat, lon]`.
    centroid_wgs84: Vec<f64>,
    area_m2: f64,
    power_loss_fraction: f64,
    /// Sightings.
    observations: i64,
    flights: i64,
    uavs: i64,
    first_seen: String,
    last_seen: String,
    /// open, acknowledged, dispatched, resolved, false_positive.
    status: String,
    /// Media of the best sighting.
    #[schema(value_type = Option<Object>)]
    media: Option<Value>,
    updated_at: String,
}

/// A defect with its sightings, merges and audit trail.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct DefectDetail {
    #[schema(inline)]
    #[serde(flatten)]
    defect: Defect,
    /// GeoJSON Polygon.
    #[schema(value_type = Object)]
    polygon: Value,
    /// Its sightings (at most 1,000, oldest first).
    #[schema(value_type = Vec<Object>)]
    observation_list: Vec<Value>,
    /// Defects merged into it.
    #[schema(value_type = Vec<Object>)]
    merged_from: Vec<Value>,
    /// Status changes, oldest first.
    #[schema(value_type = Vec<Object>)]
    status_history: Vec<Value>,
}

/// One page of the defect list.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct DefectPage {
    site_id: String,
    /// The order used.
    #[schema(example = "-last_seen")]
    sort: String,
    limit: i64,
    defects: Vec<Defect>,
    /// Pass as `cursor` for the next page; null on the last.
    next_cursor: Option<String>,
    /// The next page's path, filters kept.
    next: Option<String>,
}

/// A merged-away defect: follow `Location`.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct MergedRedirect {
    defect_id: String,
    merged_into: String,
}

/// A site in the list.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct SiteItem {
    site_id: String,
    name: String,
    reports: i64,
    open_defects: i64,
    open_safety_defects: i64,
    url: String,
}

/// The sites a token may read.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct SiteList {
    sites: Vec<SiteItem>,
}

/// A site's overview.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct SiteDetail {
    site_id: String,
    name: String,
    /// eps_m, min_pts, consolidation, coa2_delta_t_k, coa3_delta_t_k, module_power_w.
    #[schema(value_type = Object)]
    settings: Value,
    created_at: String,
    reports: i64,
    observations: i64,
    last_alarm_seq: i64,
    modules: i64,
    uavs: i64,
    flights: i64,
    last_report_at: Option<String>,
    defects: i64,
    open_defects: i64,
    #[schema(value_type = Object)]
    by_status: Value,
    #[schema(value_type = Object)]
    open_by_class: Value,
    #[schema(value_type = Object)]
    open_by_severity: Value,
    /// Σ power-loss fraction of open defects × rated module power.
    estimated_affected_kw: f64,
}

/// A flight.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct Flight {
    flight_id: String,
    uav: String,
    first_report_at: String,
    last_report_at: String,
    reports: i64,
    detections: i64,
    /// Distinct defects it saw.
    defects: i64,
    /// `bbox` `[min_lon, min_lat, max_lon, max_lat]` and `bbox_area_m2`.
    #[schema(value_type = Option<Object>)]
    coverage: Option<Value>,
}

/// A site's flights, newest first.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct FlightList {
    site_id: String,
    flights: Vec<Flight>,
}

/// A UAV of a site.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct Uav {
    uav: String,
    model: Option<String>,
    registered_at: String,
    flights: i64,
    reports: i64,
    detections: i64,
    last_report_at: Option<String>,
}

/// A site's UAVs.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct UavList {
    site_id: String,
    uavs: Vec<Uav>,
}

/// One poll of the alarm journal.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct AlarmPage {
    site_id: String,
    after_seq: i64,
    /// Pass as `after_seq` next time.
    last_seq: i64,
    /// True when `limit` events came back: ask again at once.
    more: bool,
    events: Vec<crate::store::AlarmEvent>,
}

/// Readiness.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct Readiness {
    /// `ready` or `not ready`.
    status: String,
    /// `up` or `down`.
    database: String,
    /// `up`, `down` or `not configured`.
    broker: String,
}

/// A new site.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct NewSite {
    site_id: String,
    name: Option<String>,
    /// DBSCAN radius, m (default 1.0).
    eps_m: Option<f64>,
    /// DBSCAN minimum neighbourhood (default 2).
    min_pts: Option<i32>,
}

/// A UAV to register.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct NewUav {
    uav_id: String,
    model: Option<String>,
}

/// A recluster request.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct ReclusterRequest {
    eps_m: Option<f64>,
    min_pts: Option<i32>,
    /// `plain` or `module_aware` (how sightings link).
    consolidation: Option<String>,
    /// `statistical` (split each cluster into the defects it holds; new sites) or `none`.
    split: Option<String>,
    /// Position error assumed where a report states none, m per axis (default 0.25, RTK).
    pos_sigma_m: Option<f64>,
}

/// A status change.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct StatusChange {
    /// open, acknowledged, dispatched, resolved or false_positive.
    #[schema(example = "acknowledged")]
    status: String,
    comment: Option<String>,
    /// The person acting.
    by: Option<String>,
    /// Refuse unless the defect is in this status now.
    expected_status: Option<String>,
}

/// Severity settings of a site (absent: keep).
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct SeveritySettings {
    coa2_delta_t_k: Option<f64>,
    coa3_delta_t_k: Option<f64>,
    module_power_w: Option<f64>,
}

/// What a severity change did.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct Regrade {
    /// `coa2_delta_t_k`, `coa3_delta_t_k`.
    #[schema(value_type = Object)]
    thresholds: Value,
    module_power_w: f64,
    defects: usize,
    escalated: usize,
    eased: usize,
}

/// Adds the bearer scheme (and the query-token scheme of the exports).
struct Security;

impl Modify for Security {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let c = openapi.components.get_or_insert_with(Default::default);
        c.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .bearer_format("pvf_<id>_<secret>")
                    .description(Some("A pvfleet token: `pvfleet token create`."))
                    .build(),
            ),
        );
        c.add_security_scheme(
            "access_token",
            SecurityScheme::ApiKey(ApiKey::Query(ApiKeyValue::with_description(
                "access_token",
                "The same token as a query parameter, for GIS tools that send no headers (Google Earth). Exports only.",
            ))),
        );
    }
}

/// Adds the request timeout's `408` answer to every operation, and the rate limit's `429`
/// (problem+json with `Retry-After`) to every operation the limit applies to: all but the
/// health probes and `/metrics`.
struct EdgeLimits;

impl Modify for EdgeLimits {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::header::HeaderBuilder;
        use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
        let problem = ContentBuilder::new()
            .schema(Some(Ref::from_schema_name("Problem")))
            .build();
        let answer = ResponseBuilder::new()
            .description(
                "Too many requests: this client's IP or token is over its rate limit \
                 (rate_limit_per_ip, rate_limit_per_token); retry after Retry-After seconds",
            )
            .header(
                "Retry-After",
                HeaderBuilder::new()
                    .schema(utoipa::openapi::schema::Object::with_type(
                        utoipa::openapi::schema::Type::Integer,
                    ))
                    .description(Some("Seconds to wait"))
                    .build(),
            )
            .content("application/problem+json", problem.clone())
            .build();
        let timeout = ResponseBuilder::new()
            .description(
                "Request timeout: the request, its body included, took longer than \
                 request_timeout_s; nothing of it was stored (a retry is safe)",
            )
            .content("application/problem+json", problem.clone())
            .build();
        for (path, item) in openapi.paths.paths.iter_mut() {
            let probe = matches!(path.as_str(), "/healthz" | "/readyz" | "/metrics");
            for op in [
                &mut item.get,
                &mut item.post,
                &mut item.patch,
                &mut item.delete,
                &mut item.put,
            ]
            .into_iter()
            .flatten()
            {
                op.responses
                    .responses
                    .entry("408".into())
                    .or_insert_with(|| timeout.clone().into());
                if !probe {
                    op.responses
                        .responses
                        .entry("429".into())
                        .or_insert_with(|| answer.clone().into());
                }
            }
        }
    }
}

/// The API description.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "pvfleet",
        description = "Fleet consolidation of UAV PV-inspection reports into one geo-located defect list: ingest, dashboards, GIS exports and SCADA polling. Errors are RFC 9457 problem+json.",
        license(name = "MIT OR Apache-2.0"),
    ),
    modifiers(&Security, &EdgeLimits),
    paths(
        super::healthz, super::readyz, super::metrics,
        super::post_report, super::get_report, super::get_defect, super::get_site_defect,
        super::defects::patch_defect, super::defects::patch_site_defect, super::defects::list_defects,
        super::export::geojson, super::export::kml, super::export::kmz, super::export::network_link, super::map::map_svg, super::export::csv,
        super::sites::list_sites, super::sites::get_site, super::sites::list_flights, super::sites::list_uavs,
        super::sites::alarms, super::sites::alarms_csv, super::sites::summary, super::sites::summary_csv,
        super::create_site, super::set_site_severity, super::register_uav, super::import_layout, super::recluster,
        super::create_token, super::list_tokens, super::revoke_token,
    ),
    components(schemas(
        Problem, ProblemField, Report, Detection, crate::ingest::IngestResult,
        crate::ingest::ReportState, crate::ingest::Assignment, crate::ingest::DefectPair, ReportStatus,
        Defect, DefectDetail, DefectPage, MergedRedirect, SiteItem, SiteList, SiteDetail, Flight,
        FlightList, Uav, UavList, AlarmPage, crate::store::AlarmEvent,
        crate::store::ScadaSummary, Readiness, NewSite, NewUav, ReclusterRequest,
        StatusChange, SeveritySettings, Regrade,
    )),
    tags(
        (name = "ingest", description = "Reports from UAVs"),
        (name = "defects", description = "Defects for O&M dashboards and the operator workflow"),
        (name = "exports", description = "GeoJSON, KML and CSV of a site's defects"),
        (name = "sites", description = "Sites, flights and UAVs"),
        (name = "scada", description = "Alarm journal and summary registers for SCADA (docs/SCADA.md)"),
        (name = "admin", description = "Sites, UAVs, layouts, tokens"),
        (name = "ops", description = "Health, readiness, metrics"),
    )
)]
pub struct ApiDoc;

/// The description, versioned like the crate.
pub fn spec() -> utoipa::openapi::OpenApi {
    let mut doc = ApiDoc::openapi();
    doc.info.version = env!("CARGO_PKG_VERSION").to_string();
    doc
}

/// The description as pretty JSON (what `openapi/openapi.json` holds).
pub fn spec_json() -> String {
    let mut s = spec().to_pretty_json().expect("the spec serialises");
    s.push('\n');
    s
}
