//! The OpenAPI 3.1 description of the HTTP API (utoipa), served at `/api/v1/openapi.json`
//! with an offline Swagger UI at `/api/v1/docs/`, and committed as `openapi/openapi.json`
//! (a test fails when the two drift; `pvfleet openapi > openapi/openapi.json` regenerates).
//!
//! Bodies the handlers build as JSON are described here by schema types of the same shape;
//! schemathesis (run by scripts/test against a live server) checks every answer against
//! them, so a drift between the two fails the suite.

use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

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
        super::points::points, super::points::modules, super::me,
        super::sites::list_sites, super::sites::get_site, super::sites::list_flights, super::sites::post_flight_conditions, super::sites::list_uavs,
        super::inspections::list_inspections, super::inspections::get_inspection, super::inspections::group_flights,
        super::inspections::compare_inspections, super::inspections::report_pdf,
        super::inspections::ungroup_flight,
        super::sites::alarms, super::sites::alarms_csv, super::sites::summary, super::sites::summary_csv,
        super::create_site, super::set_site_severity, super::register_uav, super::import_layout, super::recluster,
        super::create_token, super::list_tokens, super::revoke_token,
        super::webhooks::create_webhook, super::webhooks::list_webhooks, super::webhooks::delete_webhook, super::webhooks::change_webhook,
    ),
    components(schemas(
        super::schema::Problem, super::schema::ProblemField, super::schema::Report, super::schema::Detection,
        crate::ingest::IngestResult, crate::ingest::ReportState, crate::ingest::Assignment,
        crate::ingest::DefectPair, super::schema::ReportStatus,
        crate::store::Defect, crate::store::DefectEvidence, crate::store::DefectDetail,
        crate::store::DefectSighting, crate::store::DefectMerge, crate::store::StatusHistoryEntry,
        super::schema::DefectPage, super::schema::MergedRedirect, crate::store::SiteItem,
        super::schema::SiteList, crate::store::SiteDetail, crate::store::Basemap, crate::store::SiteSettings,
        crate::store::Flight, crate::store::FlightCoverage, crate::store::FlightConditions, super::schema::FlightList,
        super::schema::Conditions, super::schema::ConditionsPosted, crate::severity::CaptureLimits,
        crate::inspection::Inspection, crate::inspection::Period, crate::inspection::InspectionCoverage,
        crate::inspection::InspectionDefects, super::inspections::InspectionList, super::inspections::InspectionDetail,
        super::inspections::FlightRef, super::inspections::GroupFlights, super::inspections::MovedFlight,
        super::inspections::FlightsGrouped, super::webhooks::WebhookRequest, super::webhooks::WebhookList, super::webhooks::WebhookChange,
        crate::store::WebhookInfo, crate::inspection::Comparison, crate::inspection::ComparedDefect,
        crate::inspection::SeenIn,
        crate::store::Uav, super::schema::UavList, super::schema::UavRegistered,
        super::schema::AlarmPage, crate::store::AlarmEvent, crate::store::ScadaSummary,
        super::schema::Readiness, super::schema::Me, super::schema::NewSite, super::schema::NewUav,
        super::schema::ReclusterRequest, super::defects::StatusChange,
        crate::severity::SeveritySettings, crate::severity::Regrade,
    )),
    tags(
        (name = "ingest", description = "Reports from UAVs"),
        (name = "defects", description = "Defects for O&M dashboards and the operator workflow"),
        (name = "exports", description = "GeoJSON, KML and CSV of a site's defects"),
        (name = "sites", description = "Sites, flights and UAVs"),
        (name = "inspections", description = "Inspections: survey campaigns of a site (docs/INSPECTIONS.md)"),
        (name = "scada", description = "Alarm journal and summary registers for SCADA (docs/SCADA.md)"),
        (name = "admin", description = "Sites, UAVs, layouts, tokens"),
        (name = "auth", description = "The token's own identity"),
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

#[cfg(test)]
mod tests {
    /// The report and detection schemas list the contract's fields, and only those (their
    /// tables are the parser's, held by pvfleet-core's tests).
    #[test]
    fn the_described_report_has_the_fields_the_parser_reads() {
        let spec = serde_json::to_value(super::spec()).unwrap();
        for (name, table) in [
            ("Report", pvfleet_core::wire::REPORT_FIELDS),
            ("Detection", pvfleet_core::wire::DETECTION_FIELDS),
        ] {
            let schema = &spec["components"]["schemas"][name];
            let mut described: Vec<&str> = schema["properties"]
                .as_object()
                .unwrap()
                .keys()
                .map(String::as_str)
                .collect();
            let mut parsed: Vec<&str> = table.iter().map(|f| f.name).collect();
            described.sort_unstable();
            parsed.sort_unstable();
            assert_eq!(described, parsed, "{name}");
            let mut required: Vec<&str> = schema["required"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_str().unwrap())
                .collect();
            let mut wanted: Vec<&str> = table
                .iter()
                .filter(|f| f.required)
                .map(|f| f.name)
                .collect();
            required.sort_unstable();
            wanted.sort_unstable();
            assert_eq!(required, wanted, "{name}");
        }
    }
}
