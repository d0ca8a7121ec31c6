//! The API's own answer types, beside the store's ([`crate::store::Defect`] and its
//! detail): each handler answers with one of these, and `openapi.rs` describes the same
//! types, so an answer and its description cannot drift. Fields are in alphabetical order,
//! the order of the answers when they were built as JSON maps.

use crate::store::Defect;
use serde::Serialize;
use utoipa::openapi::path::{Parameter, ParameterBuilder, ParameterIn};
use utoipa::openapi::schema::{KnownFormat, ObjectBuilder, Schema, SchemaFormat, Type};
use utoipa::openapi::Required;
use utoipa::{IntoParams, ToSchema};

/// The query parameter that carries a token for clients that send no headers (Google
/// Earth): the exports and the map read it, and OpenAPI names it.
pub const ACCESS_TOKEN_PARAM: &str = "access_token";

/// The defect filters of the list, the exports, the network link and the map, described
/// from the table the parser reads ([`FILTER_PARAMS`]): the description
/// lists exactly what is accepted.
pub struct DefectFilters;

impl IntoParams for DefectFilters {
    fn into_params(_: impl Fn() -> Option<ParameterIn>) -> Vec<Parameter> {
        FILTER_PARAMS
            .iter()
            .map(|f| {
                let schema = if f.number {
                    ObjectBuilder::new()
                        .schema_type(Type::Number)
                        .format(Some(SchemaFormat::KnownFormat(KnownFormat::Double)))
                } else {
                    ObjectBuilder::new().schema_type(Type::String)
                };
                query_param(f.name, f.description, schema)
            })
            .collect()
    }
}

/// The token as a query parameter ([`ACCESS_TOKEN_PARAM`]).
pub struct QueryToken;

impl IntoParams for QueryToken {
    fn into_params(_: impl Fn() -> Option<ParameterIn>) -> Vec<Parameter> {
        vec![query_param(
            ACCESS_TOKEN_PARAM,
            "The token, when no Authorization header can be sent",
            ObjectBuilder::new().schema_type(Type::String),
        )]
    }
}

fn query_param(name: &str, description: &str, schema: ObjectBuilder) -> Parameter {
    ParameterBuilder::new()
        .name(name)
        .parameter_in(ParameterIn::Query)
        .description(Some(description))
        .required(Required::False)
        .schema(Some(schema.build()))
        .build()
}

/// One page of the defect list.
#[derive(Debug, Serialize, ToSchema)]
pub struct DefectPage {
    /// The defects of this page.
    pub defects: Vec<Defect>,
    /// The page size used (1–1000).
    pub limit: i64,
    /// The next page's path, filters kept; null on the last.
    pub next: Option<String>,
    /// Pass as `cursor` for the next page; null on the last.
    pub next_cursor: Option<String>,
    /// The site.
    pub site_id: String,
    /// The order used.
    #[schema(example = "-last_seen")]
    pub sort: String,
}

/// A merged-away defect: follow `Location` to the survivor.
#[derive(Debug, Serialize, ToSchema)]
pub struct MergedRedirect {
    /// The id asked for.
    pub defect_id: String,
    /// The defect it was merged into.
    pub merged_into: String,
}

/// The sites a token may read.
#[derive(Debug, Serialize, ToSchema)]
pub struct SiteList {
    /// The sites, by id.
    pub sites: Vec<crate::store::SiteItem>,
}

/// A site's flights, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct FlightList {
    /// The flights.
    pub flights: Vec<crate::store::Flight>,
    /// The site.
    pub site_id: String,
}

/// A site's UAVs.
#[derive(Debug, Serialize, ToSchema)]
pub struct UavList {
    /// The site.
    pub site_id: String,
    /// The UAVs, by id.
    pub uavs: Vec<crate::store::Uav>,
}

/// One poll of the alarm journal.
#[derive(Debug, Serialize, ToSchema)]
pub struct AlarmPage {
    /// The `after_seq` asked for.
    pub after_seq: i64,
    /// The events after it, oldest first.
    pub events: Vec<crate::store::AlarmEvent>,
    /// Pass as `after_seq` next time.
    pub last_seq: i64,
    /// True when `limit` events came back: ask again at once.
    pub more: bool,
    /// The site.
    pub site_id: String,
}

/// Who a token is (`GET /api/v1/me`).
#[derive(Debug, Serialize, ToSchema)]
pub struct Me {
    /// ingest, viewer, operator, scada or admin.
    #[schema(example = "operator")]
    pub role: &'static str,
    /// The sites it is bound to (empty for admin, which reaches every site).
    pub site_ids: Vec<String>,
    /// Its public id.
    pub token_id: String,
    /// The UAV an ingest token sends for.
    pub uav_id: Option<String>,
}

/// Readiness.
#[derive(Debug, Serialize, ToSchema)]
pub struct Readiness {
    /// `up`, `down` or `not configured`.
    pub broker: &'static str,
    /// `up` or `down`.
    pub database: &'static str,
    /// `ready` or `not ready`.
    pub status: &'static str,
}

/// Whether a report is stored (a UAV outbox's end-to-end confirmation).
#[derive(Debug, Serialize, ToSchema)]
pub struct ReportStatus {
    /// Its place in the site's consolidation order.
    pub consolidation_seq: i64,
    /// When it was stored, RFC 3339.
    #[serde(serialize_with = "crate::store::rfc3339")]
    #[schema(value_type = String)]
    pub received_at: chrono::DateTime<chrono::Utc>,
    /// The report.
    pub report_id: String,
    /// Its site.
    pub site_id: String,
    /// `stored`.
    pub status: &'static str,
    /// The UAV.
    pub uav: String,
}

/// A registered UAV.
#[derive(Debug, Serialize, ToSchema)]
pub struct UavRegistered {
    /// The site.
    pub site_id: String,
    /// The UAV.
    pub uav_id: String,
}

/// An RFC 9457 problem: every error answer of the API.
#[derive(Debug, Serialize, ToSchema)]
pub struct Problem {
    /// What went wrong, for people.
    pub detail: String,
    /// For 422: each bad field.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub errors: Option<Vec<ProblemField>>,
    /// The HTTP status.
    #[schema(example = 422)]
    pub status: u16,
    /// Short summary of the status.
    #[schema(example = "Invalid request")]
    pub title: &'static str,
    /// Always `about:blank`.
    #[serde(rename = "type")]
    #[schema(example = "about:blank")]
    pub kind: &'static str,
}

/// One bad field of a request or report.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProblemField {
    /// Why.
    #[schema(example = "must be within [0, 1], got 1.5")]
    pub detail: String,
    /// JSON pointer into the body, or `/name` of a query parameter.
    #[schema(example = "/detections/3/conf")]
    pub pointer: String,
    /// The kind of problem.
    #[schema(example = "out_of_range")]
    pub reason: &'static str,
}

/// A new site.
#[derive(Debug, serde::Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewSite {
    /// The site's id.
    pub site_id: String,
    /// Its name (default: the id).
    pub name: Option<String>,
    /// DBSCAN radius, m (default 1.0).
    pub eps_m: Option<f64>,
    /// DBSCAN minimum neighbourhood (default 2).
    pub min_pts: Option<i32>,
}

/// A UAV to register.
#[derive(Debug, serde::Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewUav {
    /// The UAV's id, as its reports name it.
    pub uav_id: String,
    /// Its model.
    pub model: Option<String>,
}

/// A recluster request (absent: keep).
#[derive(Debug, Default, serde::Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReclusterRequest {
    /// DBSCAN radius, m.
    pub eps_m: Option<f64>,
    /// DBSCAN minimum neighbourhood.
    pub min_pts: Option<i32>,
    /// `plain` or `module_aware` (how sightings link).
    pub consolidation: Option<String>,
    /// `statistical` (split each cluster into the defects it holds; new sites) or `none`.
    pub split: Option<String>,
    /// Position error assumed where a report states none, m per axis (default 0.25, RTK).
    pub pos_sigma_m: Option<f64>,
}

/// The query parameters of the list and of the exports (which take no cursor or limit by
/// default: they stream everything that matches).
pub const FILTER_PARAMS: [FilterParam; 18] = [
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
    FilterParam::text(
        "capture_validity",
        "Capture validities (valid, marginal, unknown, invalid: seen only in invalid flights), comma-separated",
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
    FilterParam::text(
        "inverter",
        "On modules of these inverters (the layout's electrical hierarchy), comma-separated",
    ),
    FilterParam::text("combiner", "On modules of these combiner boxes, comma-separated"),
    FilterParam::text("string", "On modules of these strings, comma-separated"),
    FilterParam::text("table", "On modules of these tables, comma-separated"),
    FilterParam::text("flight", "Seen on this flight"),
    FilterParam::text("inspection", "Seen by a flight of this inspection"),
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

/// The body of `POST /api/v1/reports`: a v1 detection report, described from the
/// contract's table ([`pvfleet_core::wire::REPORT_FIELDS`]), the one the parser reads (the
/// report is parsed by hand, every bad field named by its JSON pointer; unknown fields are
/// kept).
pub struct Report;

/// One detection of a [`Report`] ([`pvfleet_core::wire::DETECTION_FIELDS`]).
pub struct Detection;

impl utoipa::PartialSchema for Report {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        wire_object(
            pvfleet_core::wire::REPORT_FIELDS,
            "A v1 detection report (docs/DESIGN: the wire contract). Unknown fields are kept.",
        )
    }
}

impl ToSchema for Report {
    fn schemas(
        schemas: &mut Vec<(
            String,
            utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
        )>,
    ) {
        schemas.push((
            Detection::name().into(),
            <Detection as utoipa::PartialSchema>::schema(),
        ));
    }
}

impl utoipa::PartialSchema for Detection {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        wire_object(
            pvfleet_core::wire::DETECTION_FIELDS,
            "One detection of a report. Unknown fields are kept.",
        )
    }
}

impl ToSchema for Detection {}

/// Capture conditions ([`pvfleet_core::wire::CONDITIONS_FIELDS`]): in a report, a detection,
/// or posted for a flight.
pub struct Conditions;

impl utoipa::PartialSchema for Conditions {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        wire_object(
            pvfleet_core::wire::CONDITIONS_FIELDS,
            "Capture conditions, measured (all optional, at least one when posted; other keys kept).",
        )
    }
}

impl ToSchema for Conditions {}

/// What posting a flight's conditions did.
#[derive(Debug, Serialize, ToSchema)]
pub struct ConditionsPosted {
    /// The site.
    pub site_id: String,
    /// The flights of that label (one per UAV) as they now stand.
    pub flights: Vec<crate::store::Flight>,
    /// Defects whose capture validity was re-derived because a flight's grade changed.
    pub defects_regraded: usize,
}

/// An object schema of a contract table: each field with its type, bounds, meaning and
/// example; the required ones listed.
fn wire_object(
    fields: &[pvfleet_core::wire::WireField],
    description: &str,
) -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
    Schema::Object(wire_fields(fields, description)).into()
}

/// The object of a contract table's fields.
fn wire_fields(
    fields: &[pvfleet_core::wire::WireField],
    description: &str,
) -> utoipa::openapi::schema::Object {
    let mut object = ObjectBuilder::new()
        .schema_type(Type::Object)
        .description(Some(description));
    for f in fields {
        let mut property = wire_type(f.ty);
        let examples: Vec<serde_json::Value> = f
            .example
            .iter()
            .map(|e| serde_json::from_str(e).expect("the contract's examples are JSON"))
            .collect();
        match &mut property {
            Schema::Object(o) => (o.description, o.examples) = (Some(f.doc.into()), examples),
            Schema::Array(a) => (a.description, a.examples) = (Some(f.doc.into()), examples),
            _ => unreachable!("contract types are objects or arrays"),
        }
        object = object.property(f.name, property);
        if f.required {
            object = object.required(f.name);
        }
    }
    object.build()
}

/// The schema of one contract type (without its description).
fn wire_type(ty: pvfleet_core::wire::WireType) -> Schema {
    use pvfleet_core::wire::WireType;
    use utoipa::openapi::schema::ArrayBuilder;
    use utoipa::openapi::{Ref, RefOr};
    let number = || {
        ObjectBuilder::new()
            .schema_type(Type::Number)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::Double)))
    };
    let position = || {
        ArrayBuilder::new()
            .items(number())
            .min_items(Some(2))
            .max_items(Some(2))
            .description(Some("`[lat, lon]`, WGS84 degrees"))
    };
    let polygon = || {
        ArrayBuilder::new()
            .items(position())
            .min_items(Some(3))
            .description(Some("`[[lat, lon], …]`, at least 3 distinct vertices"))
    };
    match ty {
        WireType::Text => Schema::Object(
            // Not empty nor only white space, as the parser holds.
            ObjectBuilder::new()
                .schema_type(Type::String)
                .min_length(Some(1))
                .pattern(Some(r"\S"))
                .build(),
        ),
        WireType::Timestamp => Schema::Object(
            ObjectBuilder::new()
                .schema_type(Type::String)
                .format(Some(SchemaFormat::KnownFormat(KnownFormat::DateTime)))
                .build(),
        ),
        WireType::Number(b) => {
            let n = number().maximum(Some(b.max));
            let n = if b.exclusive_min {
                n.exclusive_minimum(Some(b.min))
            } else {
                n.minimum(Some(b.min))
            };
            Schema::Object(n.build())
        }
        WireType::Count(min) => Schema::Object(
            ObjectBuilder::new()
                .schema_type(Type::Integer)
                .minimum(Some(min))
                .build(),
        ),
        WireType::Integer(min, max) => Schema::Object(
            ObjectBuilder::new()
                .schema_type(Type::Integer)
                .minimum(Some(min))
                .maximum(Some(max))
                .build(),
        ),
        WireType::Conditions => Schema::Object(wire_fields(
            pvfleet_core::wire::CONDITIONS_FIELDS,
            "Capture conditions (all optional; other keys kept).",
        )),
        WireType::Position => Schema::Array(position().build()),
        WireType::Polygon => Schema::Array(polygon().build()),
        WireType::Polygons => Schema::Array(ArrayBuilder::new().items(polygon()).build()),
        WireType::Detections => Schema::Array(
            ArrayBuilder::new()
                .items(RefOr::<Schema>::Ref(Ref::from_schema_name(
                    Detection::name(),
                )))
                .build(),
        ),
        WireType::Media => Schema::Object(
            ObjectBuilder::new()
                .schema_type(Type::Object)
                .additional_properties(Some(ObjectBuilder::new().schema_type(Type::String)))
                .build(),
        ),
    }
}
