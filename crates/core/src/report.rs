//! Report v1: the JSON a UAV sends, its serde types and its validation.
//!
//! [`parse_report`] turns bytes into a validated [`Report`] or into a [`Rejection`] listing
//! *every* problem found, each named by the JSON pointer (RFC 6901) of the offending field:
//! `/detections/3/conf: must be within [0, 1]`. HTTP and MQTT ingest both call it, so both
//! transports accept and reject exactly the same reports.
//!
//! Coordinates are `[latitude, longitude]` pairs in WGS84 degrees, as in the paper's
//! listing. Unknown fields are kept in the `extra` maps and written back by `Serialize`, so
//! nothing a UAV sent is lost.

use crate::geodesy::{LatLon, LocalFrame};
use crate::taxonomy::DefectClass;
use chrono::{DateTime, SecondsFormat, Utc};
use serde::ser::{SerializeMap, Serializer};
use serde::Serialize;
use serde_json::{Map, Value};
use sha2::{Digest, Sha256};
use std::collections::HashSet;
use std::fmt;

/// Limits that keep one report from exhausting the service. All are configurable.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Largest accepted body in bytes (after decompression). Default 1 MiB.
    pub max_body_bytes: usize,
    /// Most detections in one report. Default 10,000.
    pub max_detections: usize,
    /// Most vertices in one polygon (a closing vertex included). Default 256.
    pub max_polygon_vertices: usize,
    /// Largest distance in metres from a detection's centroid to its polygon. Default 50 m.
    pub max_centroid_offset_m: f64,
    /// Largest polygon area in m². Default 2,000 m² (a whole table of modules).
    pub max_polygon_area_m2: f64,
    /// Longest identifier or label, in bytes. Default 256.
    pub max_string_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: 1024 * 1024,
            // Agrees with the body limit: an onboard detection is about 380 bytes of compact
            // JSON, so 2,000 of them fit in 1 MiB (10,000 never could).
            max_detections: 2_000,
            max_polygon_vertices: 256,
            max_centroid_offset_m: 50.0,
            max_polygon_area_m2: 2_000.0,
            max_string_bytes: 256,
        }
    }
}

use crate::wire::{known, CONFIDENCE, IRRADIANCE_WM2, POS_SIGMA_M, TEMPERATURE_C};
/// The fields of a report that the contract defines (every other field is kept as given,
/// in `extra`), with their types and meaning; the API description is built from the same
/// table.
pub use crate::wire::{DETECTION_FIELDS, REPORT_FIELDS};

/// Why a field was refused; the service counts rejects by this reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProblemKind {
    /// The body is not JSON (or not UTF-8).
    Malformed,
    /// The body is larger than the limit.
    TooLarge,
    /// A required field is absent.
    Missing,
    /// A field has the wrong JSON type.
    WrongType,
    /// A number or string is outside its allowed range or form.
    OutOfRange,
    /// A timestamp is not RFC 3339.
    Timestamp,
    /// A polygon is degenerate, self-intersecting, too large or far from its centroid.
    Geometry,
    /// A detection id repeats within the report.
    Duplicate,
    /// A configured count limit is exceeded.
    Limit,
}

impl ProblemKind {
    /// The snake_case name, used as a metrics label.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Malformed => "malformed",
            Self::TooLarge => "too_large",
            Self::Missing => "missing",
            Self::WrongType => "wrong_type",
            Self::OutOfRange => "out_of_range",
            Self::Timestamp => "timestamp",
            Self::Geometry => "geometry",
            Self::Duplicate => "duplicate",
            Self::Limit => "limit",
        }
    }
}

/// One thing wrong with a report, named by its JSON pointer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    /// RFC 6901 JSON pointer to the field ("" is the whole body).
    pub pointer: String,
    /// What is wrong, for a person.
    pub message: String,
    /// The reason category.
    pub kind: ProblemKind,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.pointer.is_empty() {
            write!(f, "(body): {}", self.message)
        } else {
            write!(f, "{}: {}", self.pointer, self.message)
        }
    }
}

/// A refused report: every problem found, in document order.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("report rejected: {}", .problems.iter().map(ToString::to_string).collect::<Vec<_>>().join("; "))]
pub struct Rejection {
    /// Each problem with its pointer; never empty.
    pub problems: Vec<Problem>,
}

impl Rejection {
    /// The kind of the first problem: the one reason a reject is counted under.
    pub fn primary_kind(&self) -> ProblemKind {
        self.problems
            .first()
            .map(|p| p.kind)
            .unwrap_or(ProblemKind::Malformed)
    }
}

/// Media links for a detection. Unknown keys are kept.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Media {
    /// Link to the RGB frame.
    pub rgb: Option<String>,
    /// Link to the radiometric TIFF.
    pub tiff: Option<String>,
    /// Any other media keys, as sent.
    pub extra: Map<String, Value>,
}

/// The conditions a capture was made in (`conditions`, optional; an extension of v1): what
/// IEC TS 62446-3 asks an inspection to state. Unknown keys are kept.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Conditions {
    /// Irradiance in the plane of the modules, W/m².
    pub irradiance_poa_w_m2: Option<f64>,
    /// Air temperature, °C.
    pub ambient_c: Option<f64>,
    /// Wind speed, m/s.
    pub wind_m_s: Option<f64>,
    /// Cloud cover, okta (0–8).
    pub cloud_okta: Option<u8>,
    /// Module temperature, °C.
    pub module_temp_c: Option<f64>,
    /// Any other keys, as sent.
    pub extra: Map<String, Value>,
}

/// One onboard-merged detection of a report.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// Onboard cluster id, unique within the report.
    pub id: String,
    /// The canonical class the label maps to.
    pub class: DefectClass,
    /// The label exactly as sent (`class` on the wire).
    pub label: String,
    /// Confidence in [0, 1].
    pub conf: f64,
    /// Peak temperature in °C (`temp_C` on the wire).
    pub temp_c: Option<f64>,
    /// The module's reference temperature in °C, a healthy area of the same module or its
    /// neighbours (`ref_temp_C`, optional; an extension of v1): ΔT is `temp_C` over it.
    pub ref_temp_c: Option<f64>,
    /// Plane-of-array irradiance in W/m² when the frame was taken (`irradiance_Wm2`,
    /// optional; overrides the report's): ΔT is normalised to 1000 W/m² with it.
    pub irradiance_wm2: Option<f64>,
    /// Centroid, WGS84 [lat, lon] (`centroid_wgs84`).
    pub centroid: LatLon,
    /// Polygon vertices as sent, WGS84 [lat, lon] (`polygon_wgs84`); see [`Detection::ring`].
    pub polygon: Vec<LatLon>,
    /// Media links.
    pub media: Option<Media>,
    /// Frames merged on board.
    pub observations: Option<u32>,
    /// Capture time.
    pub captured_utc: Option<DateTime<Utc>>,
    /// One-sigma position error per axis, m (`pos_sigma_m`, optional; an extension of v1).
    pub pos_sigma_m: Option<f64>,
    /// Frames of the flight in which it was detected (`frames_seen`, optional).
    pub frames_seen: Option<u32>,
    /// Frames of the flight that imaged its place (`frames_covering`, optional; at least
    /// `frames_seen`): within-flight persistence, evidence that it is real.
    pub frames_covering: Option<u32>,
    /// The conditions its frame was taken in (`conditions`, optional; overrides the
    /// report's).
    pub conditions: Option<Conditions>,
    /// Unknown fields, as sent.
    pub extra: Map<String, Value>,
}

impl Detection {
    /// The polygon as an open ring: the closing vertex and repeated consecutive vertices
    /// removed. Validation guarantees at least 3 distinct vertices and no self-intersection.
    pub fn ring(&self) -> Vec<LatLon> {
        open_ring(&self.polygon)
    }
}

/// A validated v1 report.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// The sender's idempotency key, when it sent one; see [`Report::effective_id`].
    pub report_id: Option<String>,
    /// The site (plant) id.
    pub site_id: String,
    /// The UAV's id (`uav` on the wire).
    pub uav: String,
    /// The flight id, when sent.
    pub flight_id: Option<String>,
    /// The inspection (survey campaign) its flight belongs to (`inspection_id`, optional;
    /// an extension of v1).
    pub inspection_id: Option<String>,
    /// When the report was made.
    pub ts_utc: DateTime<Utc>,
    /// Plane-of-array irradiance in W/m² for every detection that gives none
    /// (`irradiance_Wm2`, optional; an extension of v1).
    pub irradiance_wm2: Option<f64>,
    /// The detections.
    pub detections: Vec<Detection>,
    /// The ground the report's frames imaged, as polygons ([lat, lon] rings as sent;
    /// `coverage_wgs84`, optional; an extension of v1): where the flight looked, so that a
    /// defect inside and not seen counts against being real.
    pub coverage: Option<Vec<Vec<LatLon>>>,
    /// The conditions the report's frames were taken in (`conditions`, optional).
    pub conditions: Option<Conditions>,
    /// Unknown top-level fields, as sent.
    pub extra: Map<String, Value>,
}

impl Report {
    /// A detection's ΔT in kelvin: its peak temperature over its module's reference,
    /// scaled to 1000 W/m² by the irradiance (the detection's, else the report's) when
    /// known, as IEC TS 62446-3 compares hot spots. `None` without both temperatures.
    pub fn delta_t_k(&self, d: &Detection) -> Option<f64> {
        let dt = d.temp_c? - d.ref_temp_c?;
        Some(match self.irradiance_for(d) {
            Some(g) => dt * 1000.0 / g,
            None => dt,
        })
    }

    /// The plane-of-array irradiance a detection was seen under, W/m²: the detection's
    /// `irradiance_Wm2`, else its measured `conditions`, else the report's (in that order).
    pub fn irradiance_for(&self, d: &Detection) -> Option<f64> {
        let measured = |c: &Option<Conditions>| c.as_ref().and_then(|c| c.irradiance_poa_w_m2);
        d.irradiance_wm2
            .or(measured(&d.conditions))
            .or(self.irradiance_wm2)
            .or(measured(&self.conditions))
    }

    /// The idempotency key: `report_id` when sent, else `sha256:` and the first 32 hex
    /// digits of the SHA-256 of the canonical payload (keys sorted, no whitespace), so the
    /// same content always yields the same key whatever its formatting.
    pub fn effective_id(&self) -> String {
        if let Some(id) = &self.report_id {
            return id.clone();
        }
        let digest = self.content_digest();
        let hex: String = digest[..16].iter().map(|b| format!("{b:02x}")).collect();
        format!("sha256:{hex}")
    }

    /// SHA-256 of the canonical payload (keys sorted, no whitespace): equal for the same
    /// content however it was formatted. A replay under the same id must match it.
    pub fn content_digest(&self) -> [u8; 32] {
        let value = serde_json::to_value(self).expect("a report always serialises");
        let mut canonical = String::new();
        write_canonical(&value, &mut canonical);
        Sha256::digest(canonical.as_bytes()).into()
    }

    /// The time an observation counts from: the detection's capture time or else the
    /// report's time.
    pub fn capture_time(&self, d: &Detection) -> DateTime<Utc> {
        d.captured_utc.unwrap_or(self.ts_utc)
    }
}

/// Canonical JSON: object keys sorted, no whitespace. Independent of serde_json's
/// `preserve_order` feature, which another crate in the build may switch on.
fn write_canonical(v: &Value, out: &mut String) {
    match v {
        Value::Object(m) => {
            let mut keys: Vec<&String> = m.keys().collect();
            keys.sort();
            out.push('{');
            for (i, k) in keys.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String(k.clone()).to_string());
                out.push(':');
                write_canonical(&m[k], out);
            }
            out.push('}');
        }
        Value::Array(a) => {
            out.push('[');
            for (i, x) in a.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_canonical(x, out);
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}

fn rfc3339(t: &DateTime<Utc>) -> String {
    t.to_rfc3339_opts(SecondsFormat::AutoSi, true)
}

fn latlon_json(p: &LatLon) -> [f64; 2] {
    [p.lat_deg, p.lon_deg]
}

impl Serialize for Media {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(None)?;
        if let Some(v) = &self.rgb {
            m.serialize_entry("rgb", v)?;
        }
        if let Some(v) = &self.tiff {
            m.serialize_entry("tiff", v)?;
        }
        for (k, v) in &self.extra {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl Serialize for Conditions {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(None)?;
        if let Some(v) = self.irradiance_poa_w_m2 {
            m.serialize_entry("irradiance_poa_w_m2", &v)?;
        }
        if let Some(v) = self.ambient_c {
            m.serialize_entry("ambient_c", &v)?;
        }
        if let Some(v) = self.wind_m_s {
            m.serialize_entry("wind_m_s", &v)?;
        }
        if let Some(v) = self.cloud_okta {
            m.serialize_entry("cloud_okta", &v)?;
        }
        if let Some(v) = self.module_temp_c {
            m.serialize_entry("module_temp_c", &v)?;
        }
        for (k, v) in &self.extra {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl Serialize for Detection {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(None)?;
        m.serialize_entry("id", &self.id)?;
        m.serialize_entry("class", &self.label)?;
        m.serialize_entry("conf", &self.conf)?;
        if let Some(t) = self.temp_c {
            m.serialize_entry("temp_C", &t)?;
        }
        if let Some(t) = self.ref_temp_c {
            m.serialize_entry("ref_temp_C", &t)?;
        }
        if let Some(g) = self.irradiance_wm2 {
            m.serialize_entry("irradiance_Wm2", &g)?;
        }
        m.serialize_entry("centroid_wgs84", &latlon_json(&self.centroid))?;
        let poly: Vec<[f64; 2]> = self.polygon.iter().map(latlon_json).collect();
        m.serialize_entry("polygon_wgs84", &poly)?;
        if let Some(media) = &self.media {
            m.serialize_entry("media", media)?;
        }
        if let Some(n) = self.observations {
            m.serialize_entry("observations", &n)?;
        }
        if let Some(t) = &self.captured_utc {
            m.serialize_entry("captured_utc", &rfc3339(t))?;
        }
        if let Some(s) = self.pos_sigma_m {
            m.serialize_entry("pos_sigma_m", &s)?;
        }
        if let Some(n) = self.frames_seen {
            m.serialize_entry("frames_seen", &n)?;
        }
        if let Some(n) = self.frames_covering {
            m.serialize_entry("frames_covering", &n)?;
        }
        if let Some(c) = &self.conditions {
            m.serialize_entry("conditions", c)?;
        }
        for (k, v) in &self.extra {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl Serialize for Report {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(None)?;
        if let Some(id) = &self.report_id {
            m.serialize_entry("report_id", id)?;
        }
        m.serialize_entry("site_id", &self.site_id)?;
        m.serialize_entry("uav", &self.uav)?;
        if let Some(f) = &self.flight_id {
            m.serialize_entry("flight_id", f)?;
        }
        if let Some(i) = &self.inspection_id {
            m.serialize_entry("inspection_id", i)?;
        }
        m.serialize_entry("ts_utc", &rfc3339(&self.ts_utc))?;
        if let Some(g) = self.irradiance_wm2 {
            m.serialize_entry("irradiance_Wm2", &g)?;
        }
        m.serialize_entry("detections", &self.detections)?;
        if let Some(c) = &self.coverage {
            let rings: Vec<Vec<[f64; 2]>> = c
                .iter()
                .map(|r| r.iter().map(latlon_json).collect())
                .collect();
            m.serialize_entry("coverage_wgs84", &rings)?;
        }
        if let Some(c) = &self.conditions {
            m.serialize_entry("conditions", c)?;
        }
        for (k, v) in &self.extra {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

/// At most this many coverage polygons per report.
pub const MAX_COVERAGE_POLYGONS: usize = 1_000;
/// At most this ground area per coverage polygon, m² (a frame strip along a 2 km line).
pub const MAX_COVERAGE_AREA_M2: f64 = 200_000.0;
/// The largest position error a detection may state, m (beyond it a sighting says nothing
/// about which module it is on).
pub const MAX_POS_SIGMA_M: f64 = POS_SIGMA_M.max;

/// Parses and validates a report body with the given limits.
///
/// ```
/// use pvfleet_core::report::{parse_report, Limits};
/// let body = br#"{"site_id":"S","uav":"U","ts_utc":"2025-09-30T10:12:33Z","detections":[
///   {"id":"a","class":"hotspot_single","conf":1.5,
///    "centroid_wgs84":[49.4,26.9],"polygon_wgs84":[[49.4,26.9]]}]}"#;
/// let err = parse_report(body, &Limits::default()).unwrap_err();
/// let msgs: Vec<String> = err.problems.iter().map(|p| p.to_string()).collect();
/// assert!(msgs.contains(&"/detections/0/conf: must be within [0, 1], got 1.5".to_string()));
/// assert!(msgs.iter().any(|m| m.starts_with("/detections/0/polygon_wgs84:")));
/// ```
pub fn parse_report(body: &[u8], limits: &Limits) -> Result<Report, Rejection> {
    let reject = |kind, message: String| Rejection {
        problems: vec![Problem {
            pointer: String::new(),
            message,
            kind,
        }],
    };
    if body.len() > limits.max_body_bytes {
        return Err(reject(
            ProblemKind::TooLarge,
            format!(
                "body is {} bytes, more than the limit of {} bytes",
                body.len(),
                limits.max_body_bytes
            ),
        ));
    }
    let value: Value = serde_json::from_slice(body)
        .map_err(|e| reject(ProblemKind::Malformed, format!("malformed JSON: {e}")))?;
    validate_value(&value, limits)
}

/// Validates an already parsed JSON value as a v1 report.
pub fn validate_value(value: &Value, limits: &Limits) -> Result<Report, Rejection> {
    let mut v = Validator {
        limits,
        problems: Vec::new(),
    };
    let report = v.report(value);
    match report {
        Some(r) if v.problems.is_empty() => Ok(r),
        _ => {
            if v.problems.is_empty() {
                v.push("", ProblemKind::Malformed, "not a valid report".into());
            }
            Err(Rejection {
                problems: v.problems,
            })
        }
    }
}

/// Validates a capture-conditions object on its own (an operator posting a flight's
/// measured conditions), with each bad member named by a pointer under `pointer`.
pub fn validate_conditions(value: &Value, pointer: &str) -> Result<Conditions, Rejection> {
    let limits = Limits::default();
    let mut v = Validator {
        limits: &limits,
        problems: Vec::new(),
    };
    match v.conditions(value, pointer) {
        Some(c) if v.problems.is_empty() => Ok(c),
        _ => Err(Rejection {
            problems: v.problems,
        }),
    }
}

/// Escapes one JSON-pointer reference token (RFC 6901 §3).
fn escape_token(t: &str) -> String {
    t.replace('~', "~0").replace('/', "~1")
}

/// A number as an error message shows it: plain while short, in exponent form when huge or
/// tiny (`1e308`, not 309 digits).
struct Shown(f64);

impl std::fmt::Display for Shown {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a != 0.0 && !(1e-6..1e15).contains(&a) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

fn json_type(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

struct Validator<'l> {
    limits: &'l Limits,
    problems: Vec<Problem>,
}

/// How a string field is constrained.
#[derive(Clone, Copy)]
enum StrRule {
    /// Any non-empty text within the length limit.
    Text,
    /// An identifier that also appears in MQTT topics: no `/`, `+`, `#` or control chars.
    TopicSafe,
    /// A media link: an absolute URL of an allowed scheme ([`MEDIA_SCHEMES`]) or a relative
    /// path, with no `..` segment (`/` or `\` separated; links end up in KML descriptions and
    /// dashboards: `javascript:`, `data:` or `file:` there would run or read on a viewer's
    /// machine).
    MediaLink,
}

/// The URL schemes a media link may have (lower case); a link without a scheme is a path
/// relative to the operator's media store.
pub const MEDIA_SCHEMES: [&str; 4] = ["https", "http", "gs", "s3"];

/// Why a media link is refused, if it is.
pub fn media_link_problem(link: &str) -> Option<String> {
    // A leading space hides a scheme from a check that reads from the first character, and
    // browsers strip it before following the link (" javascript:…").
    if link.chars().any(char::is_whitespace) {
        return Some("must not contain white space (percent-encode it as %20)".into());
    }
    let scheme_end = link.find(':').filter(|i| {
        link[..*i]
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '+' | '-' | '.'))
    });
    let rest = match scheme_end {
        Some(i) => {
            let scheme = link[..i].to_ascii_lowercase();
            if !MEDIA_SCHEMES.contains(&scheme.as_str()) {
                return Some(format!(
                    "scheme `{scheme}:` is not allowed (https, http, gs, s3, or a relative path)"
                ));
            }
            let Some(rest) = link[i + 1..].strip_prefix("//") else {
                return Some(format!("must be {scheme}://host/path"));
            };
            rest
        }
        None if link.starts_with('/') => {
            return Some("must be a URL or a relative path, not an absolute path".into())
        }
        // `\\host\share\x.jpg` is a UNC path: clicked on Windows it sends the user's NTLM
        // hash to that host. (Inside a URL a backslash is only part of an object's key.)
        None if link.contains('\\') => return Some(
            "a relative path must not contain a backslash (a UNC or Windows path is not a link)"
                .into(),
        ),
        None => link,
    };
    let path = rest.split(['?', '#']).next().unwrap_or("");
    // Percent-encoded dots are dots to whoever follows the link, and some servers take a
    // backslash for a slash.
    let decoded = path.replace("%2e", ".").replace("%2E", ".");
    if decoded.split(['/', '\\']).any(|seg| seg == "..") {
        return Some("must not contain a `..` path segment".into());
    }
    None
}

/// A character XML 1.0 does not allow in text (what KML, GPX and SVG readers refuse the
/// whole file over): control characters and the noncharacters U+FFFE and U+FFFF. (Tab and
/// line ends are allowed by XML but refused here as control characters in ids and labels.)
pub fn not_xml_text(c: char) -> bool {
    c.is_control() || c == '\u{FFFE}' || c == '\u{FFFF}'
}

/// The first instant no report time may reach: a clock set to year 9999 is a broken clock,
/// not a flight (and sorts every list wrong). Any past time is accepted: a UAV whose clock
/// was never set reports 1970, and its reports are kept.
fn latest_timestamp() -> DateTime<Utc> {
    DateTime::from_timestamp(4_102_444_800, 0).expect("2100-01-01 is a time")
}

/// A key of `media` besides `rgb` and `tiff`: short, plain.
fn media_key_ok(k: &str) -> bool {
    (1..=32).contains(&k.len())
        && k.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

impl Validator<'_> {
    fn push(&mut self, pointer: &str, kind: ProblemKind, message: String) {
        self.problems.push(Problem {
            pointer: pointer.to_string(),
            message,
            kind,
        });
    }

    fn string(&mut self, v: &Value, ptr: &str, rule: StrRule) -> Option<String> {
        let Value::String(s) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!("must be a string, got {}", json_type(v)),
            );
            return None;
        };
        if s.trim().is_empty() {
            self.push(ptr, ProblemKind::OutOfRange, "must not be empty".into());
            return None;
        }
        if s.len() > self.limits.max_string_bytes {
            self.push(
                ptr,
                ProblemKind::Limit,
                format!(
                    "must be at most {} bytes, got {}",
                    self.limits.max_string_bytes,
                    s.len()
                ),
            );
            return None;
        }
        if s.chars().any(not_xml_text)
            || matches!(rule, StrRule::TopicSafe) && s.contains(['/', '+', '#'])
        {
            let what = match rule {
                StrRule::TopicSafe => {
                    "must not contain '/', '+', '#', control characters or U+FFFE/U+FFFF"
                }
                StrRule::Text | StrRule::MediaLink => {
                    "must not contain control characters or U+FFFE/U+FFFF (not allowed in XML: KML readers refuse the whole file)"
                }
            };
            self.push(ptr, ProblemKind::OutOfRange, what.into());
            return None;
        }
        if matches!(rule, StrRule::MediaLink) {
            if let Some(why) = media_link_problem(s) {
                self.push(ptr, ProblemKind::OutOfRange, why);
                return None;
            }
        }
        Some(s.clone())
    }

    fn required<'v>(
        &mut self,
        obj: &'v Map<String, Value>,
        key: &str,
        ptr: &str,
    ) -> Option<&'v Value> {
        let v = obj.get(key);
        if v.is_none() {
            self.push(
                &format!("{ptr}/{}", escape_token(key)),
                ProblemKind::Missing,
                "is required".into(),
            );
        }
        v
    }

    fn number(&mut self, v: &Value, ptr: &str) -> Option<f64> {
        match v.as_f64() {
            Some(x) if x.is_finite() => Some(x),
            Some(_) => {
                self.push(
                    ptr,
                    ProblemKind::OutOfRange,
                    "must be a finite number".into(),
                );
                None
            }
            None => {
                self.push(
                    ptr,
                    ProblemKind::WrongType,
                    format!("must be a number, got {}", json_type(v)),
                );
                None
            }
        }
    }

    fn timestamp(&mut self, v: &Value, ptr: &str) -> Option<DateTime<Utc>> {
        let Value::String(s) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!("must be an RFC 3339 timestamp string, got {}", json_type(v)),
            );
            return None;
        };
        match DateTime::parse_from_rfc3339(s) {
            Ok(t) if t.with_timezone(&Utc) >= latest_timestamp() => {
                self.push(
                    ptr,
                    ProblemKind::Timestamp,
                    format!("must be before 2100-01-01T00:00:00Z, got {s}"),
                );
                None
            }
            Ok(t) => Some(t.with_timezone(&Utc)),
            Err(e) => {
                self.push(
                    ptr,
                    ProblemKind::Timestamp,
                    format!("must be an RFC 3339 timestamp such as 2025-09-30T10:12:33Z ({e})"),
                );
                None
            }
        }
    }

    fn position(&mut self, v: &Value, ptr: &str) -> Option<LatLon> {
        let Value::Array(a) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!(
                    "must be a [latitude, longitude] array, got {}",
                    json_type(v)
                ),
            );
            return None;
        };
        if a.len() != 2 {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!(
                    "must be a [latitude, longitude] pair, got {} values",
                    a.len()
                ),
            );
            return None;
        }
        let lat = self.number(&a[0], &format!("{ptr}/0"));
        let lon = self.number(&a[1], &format!("{ptr}/1"));
        let lat = lat.filter(|lat| {
            let ok = (-90.0..=90.0).contains(lat);
            if !ok {
                self.push(
                    &format!("{ptr}/0"),
                    ProblemKind::OutOfRange,
                    format!("latitude must be within [-90, 90], got {}", Shown(*lat)),
                );
            }
            ok
        });
        let lon = lon.filter(|lon| {
            let ok = (-180.0..=180.0).contains(lon);
            if !ok {
                self.push(
                    &format!("{ptr}/1"),
                    ProblemKind::OutOfRange,
                    format!("longitude must be within [-180, 180], got {}", Shown(*lon)),
                );
            }
            ok
        });
        Some(LatLon::new(lat?, lon?))
    }

    fn report(&mut self, value: &Value) -> Option<Report> {
        let Value::Object(obj) = value else {
            self.push(
                "",
                ProblemKind::WrongType,
                format!("a report must be a JSON object, got {}", json_type(value)),
            );
            return None;
        };
        let report_id = obj
            .get("report_id")
            .and_then(|v| self.string(v, "/report_id", StrRule::TopicSafe));
        let report_id_ok = obj.get("report_id").is_none() || report_id.is_some();
        let site_id = self
            .required(obj, "site_id", "")
            .and_then(|v| self.string(v, "/site_id", StrRule::TopicSafe));
        let uav = self
            .required(obj, "uav", "")
            .and_then(|v| self.string(v, "/uav", StrRule::TopicSafe));
        let flight_id = obj
            .get("flight_id")
            .and_then(|v| self.string(v, "/flight_id", StrRule::Text));
        let flight_ok = obj.get("flight_id").is_none() || flight_id.is_some();
        let inspection_id = obj
            .get("inspection_id")
            .and_then(|v| self.string(v, "/inspection_id", StrRule::TopicSafe));
        let inspection_ok = obj.get("inspection_id").is_none() || inspection_id.is_some();
        let ts_utc = self
            .required(obj, "ts_utc", "")
            .and_then(|v| self.timestamp(v, "/ts_utc"));
        let irradiance_wm2 = obj
            .get("irradiance_Wm2")
            .and_then(|v| self.irradiance(v, "/irradiance_Wm2"));
        let detections = self
            .required(obj, "detections", "")
            .and_then(|v| self.detections(v));
        let coverage = obj.get("coverage_wgs84").and_then(|v| self.coverage(v));
        let coverage_ok = obj.get("coverage_wgs84").is_none() || coverage.is_some();
        let conditions = obj
            .get("conditions")
            .and_then(|v| self.conditions(v, "/conditions"));
        let conditions_ok = obj.get("conditions").is_none() || conditions.is_some();
        let extra: Map<String, Value> = obj
            .iter()
            .filter(|(k, _)| !known(REPORT_FIELDS, k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        if !(report_id_ok && flight_ok && inspection_ok && coverage_ok && conditions_ok) {
            return None;
        }
        Some(Report {
            report_id,
            site_id: site_id?,
            uav: uav?,
            flight_id,
            inspection_id,
            ts_utc: ts_utc?,
            irradiance_wm2,
            detections: detections?,
            coverage,
            conditions,
            extra,
        })
    }

    /// `coverage_wgs84`: at most [`MAX_COVERAGE_POLYGONS`] polygons, each a valid ring of at
    /// most [`MAX_COVERAGE_AREA_M2`].
    fn coverage(&mut self, v: &Value) -> Option<Vec<Vec<LatLon>>> {
        let ptr = "/coverage_wgs84";
        let Value::Array(items) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!("must be an array of polygons, got {}", json_type(v)),
            );
            return None;
        };
        if items.len() > MAX_COVERAGE_POLYGONS {
            self.push(
                ptr,
                ProblemKind::Limit,
                format!(
                    "holds {} polygons, more than the limit of {MAX_COVERAGE_POLYGONS}",
                    items.len()
                ),
            );
            return None;
        }
        let mut out = Vec::with_capacity(items.len());
        let mut ok = true;
        for (i, item) in items.iter().enumerate() {
            let p = format!("{ptr}/{i}");
            match self.polygon(item, &p) {
                Some(ring) => {
                    let area = crate::geodesy::polygon_area_m2(&open_ring(&ring));
                    if area > MAX_COVERAGE_AREA_M2 {
                        self.push(
                            &p,
                            ProblemKind::OutOfRange,
                            format!(
                                "covers {} m², more than one frame strip can ({MAX_COVERAGE_AREA_M2} m²)",
                                Shown(area.round())
                            ),
                        );
                        ok = false;
                    } else {
                        out.push(ring);
                    }
                }
                None => ok = false,
            }
        }
        ok.then_some(out)
    }

    /// A count of frames: a whole number ≥ `min`.
    fn frame_count(&mut self, v: &Value, ptr: &str, min: u64) -> Option<u32> {
        match v.as_u64() {
            Some(n) if n >= min && n <= u32::MAX as u64 => Some(n as u32),
            _ => {
                self.push(
                    ptr,
                    ProblemKind::OutOfRange,
                    format!("must be a whole number ≥ {min}, got {v}"),
                );
                None
            }
        }
    }

    fn detections(&mut self, v: &Value) -> Option<Vec<Detection>> {
        let Value::Array(items) = v else {
            self.push(
                "/detections",
                ProblemKind::WrongType,
                format!("must be an array, got {}", json_type(v)),
            );
            return None;
        };
        if items.len() > self.limits.max_detections {
            self.push(
                "/detections",
                ProblemKind::Limit,
                format!(
                    "holds {} detections, more than the limit of {}",
                    items.len(),
                    self.limits.max_detections
                ),
            );
            return None;
        }
        let mut out = Vec::with_capacity(items.len());
        let mut ids: HashSet<&str> = HashSet::with_capacity(items.len());
        let mut all_ok = true;
        for (i, item) in items.iter().enumerate() {
            let ptr = format!("/detections/{i}");
            if let Some(Value::String(id)) = item.get("id") {
                if !ids.insert(id.as_str()) {
                    self.push(
                        &format!("{ptr}/id"),
                        ProblemKind::Duplicate,
                        format!("duplicate detection id {id:?} within the report"),
                    );
                    all_ok = false;
                }
            }
            match self.detection(item, &ptr) {
                Some(d) => out.push(d),
                None => all_ok = false,
            }
        }
        all_ok.then_some(out)
    }

    fn detection(&mut self, v: &Value, ptr: &str) -> Option<Detection> {
        let Value::Object(obj) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!("a detection must be an object, got {}", json_type(v)),
            );
            return None;
        };
        let before = self.problems.len();
        let id = self
            .required(obj, "id", ptr)
            .and_then(|v| self.string(v, &format!("{ptr}/id"), StrRule::Text));
        let label = self
            .required(obj, "class", ptr)
            .and_then(|v| self.string(v, &format!("{ptr}/class"), StrRule::Text));
        let conf = self
            .required(obj, "conf", ptr)
            .and_then(|v| self.within(v, &format!("{ptr}/conf"), CONFIDENCE, "", ""));
        let temp_c = obj
            .get("temp_C")
            .and_then(|v| self.temperature(v, &format!("{ptr}/temp_C")));
        let ref_temp_c = obj
            .get("ref_temp_C")
            .and_then(|v| self.temperature(v, &format!("{ptr}/ref_temp_C")));
        let irradiance_wm2 = obj
            .get("irradiance_Wm2")
            .and_then(|v| self.irradiance(v, &format!("{ptr}/irradiance_Wm2")));
        let centroid = self
            .required(obj, "centroid_wgs84", ptr)
            .and_then(|v| self.position(v, &format!("{ptr}/centroid_wgs84")));
        let polygon = self
            .required(obj, "polygon_wgs84", ptr)
            .and_then(|v| self.polygon(v, &format!("{ptr}/polygon_wgs84")));
        let media = obj
            .get("media")
            .and_then(|v| self.media(v, &format!("{ptr}/media")));
        let observations = obj.get("observations").and_then(|v| {
            let p = format!("{ptr}/observations");
            match v.as_u64() {
                Some(n) if n >= 1 && n <= u32::MAX as u64 => Some(n as u32),
                _ => {
                    self.push(
                        &p,
                        ProblemKind::OutOfRange,
                        format!("must be a whole number ≥ 1, got {v}"),
                    );
                    None
                }
            }
        });
        let captured_utc = obj
            .get("captured_utc")
            .and_then(|v| self.timestamp(v, &format!("{ptr}/captured_utc")));
        let pos_sigma_m = obj
            .get("pos_sigma_m")
            .and_then(|v| self.within(v, &format!("{ptr}/pos_sigma_m"), POS_SIGMA_M, "", " m"));
        let frames_seen = obj
            .get("frames_seen")
            .and_then(|v| self.frame_count(v, &format!("{ptr}/frames_seen"), 1));
        let frames_covering = obj
            .get("frames_covering")
            .and_then(|v| self.frame_count(v, &format!("{ptr}/frames_covering"), 1));
        let conditions = obj
            .get("conditions")
            .and_then(|v| self.conditions(v, &format!("{ptr}/conditions")));
        if obj.contains_key("frames_seen") != obj.contains_key("frames_covering") {
            self.push(
                ptr,
                ProblemKind::Missing,
                "frames_seen and frames_covering go together: send both or neither".into(),
            );
        } else if let (Some(s), Some(c)) = (frames_seen, frames_covering) {
            if s > c {
                self.push(
                    &format!("{ptr}/frames_covering"),
                    ProblemKind::OutOfRange,
                    format!("must be at least frames_seen ({s}), got {c}"),
                );
            }
        }
        if let (Some(c), Some(poly)) = (centroid, &polygon) {
            self.polygon_geometry(c, poly, ptr);
        }
        if self.problems.len() > before {
            return None;
        }
        let label = label?;
        let extra = obj
            .iter()
            .filter(|(k, _)| !known(DETECTION_FIELDS, k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        Some(Detection {
            id: id?,
            class: DefectClass::from_label(&label),
            label,
            conf: conf?,
            temp_c,
            ref_temp_c,
            irradiance_wm2,
            centroid: centroid?,
            polygon: polygon?,
            media,
            observations,
            captured_utc,
            pos_sigma_m,
            frames_seen,
            frames_covering,
            conditions,
            extra,
        })
    }

    /// A temperature in °C: hotter than any module fire or colder than any plant is a unit
    /// or sensor fault.
    fn temperature(&mut self, v: &Value, ptr: &str) -> Option<f64> {
        self.within(v, ptr, TEMPERATURE_C, "a temperature in °C ", "")
    }

    /// Irradiance in W/m²: above zero and below the solar constant's ~1,361 W/m² plus
    /// albedo headroom.
    fn irradiance(&mut self, v: &Value, ptr: &str) -> Option<f64> {
        self.within(v, ptr, IRRADIANCE_WM2, "an irradiance in W/m² ", "")
    }

    /// A finite number within `b`; refused as "must be {what}within {b}{unit}, got x".
    fn within(
        &mut self,
        v: &Value,
        ptr: &str,
        b: crate::wire::Bounds,
        what: &str,
        unit: &str,
    ) -> Option<f64> {
        self.number(v, ptr).filter(|x| {
            let ok = b.contains(*x);
            if !ok {
                self.push(
                    ptr,
                    ProblemKind::OutOfRange,
                    format!(
                        "must be {what}within {}{unit}, got {}",
                        b.shown(),
                        Shown(*x)
                    ),
                );
            }
            ok
        })
    }

    /// `conditions`: an object of [`crate::wire::CONDITIONS_FIELDS`] within their bounds;
    /// other keys are kept.
    fn conditions(&mut self, v: &Value, ptr: &str) -> Option<Conditions> {
        let Value::Object(obj) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!(
                    "must be an object of capture conditions, got {}",
                    json_type(v)
                ),
            );
            return None;
        };
        let before = self.problems.len();
        let mut bounded = |key: &str, b: crate::wire::Bounds, unit: &str| {
            obj.get(key)
                .and_then(|v| self.within(v, &format!("{ptr}/{key}"), b, "", unit))
        };
        let irradiance_poa_w_m2 = bounded("irradiance_poa_w_m2", IRRADIANCE_WM2, " W/m²");
        let ambient_c = bounded("ambient_c", crate::wire::AMBIENT_C, " °C");
        let wind_m_s = bounded("wind_m_s", crate::wire::WIND_M_S, " m/s");
        let module_temp_c = bounded("module_temp_c", TEMPERATURE_C, " °C");
        let cloud_okta = obj.get("cloud_okta").and_then(|v| match v.as_u64() {
            Some(n) if n <= 8 => Some(n as u8),
            _ => {
                self.push(
                    &format!("{ptr}/cloud_okta"),
                    ProblemKind::OutOfRange,
                    format!("must be a whole number of okta within [0, 8], got {v}"),
                );
                None
            }
        });
        if self.problems.len() > before {
            return None;
        }
        Some(Conditions {
            irradiance_poa_w_m2,
            ambient_c,
            wind_m_s,
            cloud_okta,
            module_temp_c,
            extra: obj
                .iter()
                .filter(|(k, _)| !known(crate::wire::CONDITIONS_FIELDS, k))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        })
    }

    fn media(&mut self, v: &Value, ptr: &str) -> Option<Media> {
        let Value::Object(obj) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!("must be an object of media links, got {}", json_type(v)),
            );
            return None;
        };
        let mut media = Media::default();
        for (k, val) in obj {
            match k.as_str() {
                "rgb" => media.rgb = self.string(val, &format!("{ptr}/rgb"), StrRule::MediaLink),
                "tiff" => media.tiff = self.string(val, &format!("{ptr}/tiff"), StrRule::MediaLink),
                _ => {
                    let p = format!("{ptr}/{}", escape_token(k));
                    if !media_key_ok(k) {
                        self.push(
                            &p,
                            ProblemKind::OutOfRange,
                            "a media key is 1 to 32 letters, digits, '_' or '-'".into(),
                        );
                    } else if let Some(link) = self.string(val, &p, StrRule::MediaLink) {
                        media.extra.insert(k.clone(), Value::String(link));
                    }
                }
            }
        }
        Some(media)
    }

    fn polygon(&mut self, v: &Value, ptr: &str) -> Option<Vec<LatLon>> {
        let Value::Array(items) = v else {
            self.push(
                ptr,
                ProblemKind::WrongType,
                format!(
                    "must be an array of [latitude, longitude] pairs, got {}",
                    json_type(v)
                ),
            );
            return None;
        };
        if items.len() > self.limits.max_polygon_vertices {
            self.push(
                ptr,
                ProblemKind::Limit,
                format!(
                    "has {} vertices, more than the limit of {}",
                    items.len(),
                    self.limits.max_polygon_vertices
                ),
            );
            return None;
        }
        let mut out = Vec::with_capacity(items.len());
        let mut ok = true;
        for (i, item) in items.iter().enumerate() {
            match self.position(item, &format!("{ptr}/{i}")) {
                Some(p) => out.push(p),
                None => ok = false,
            }
        }
        if !ok {
            return None;
        }
        let ring = open_ring(&out);
        let distinct = {
            let mut d: Vec<(u64, u64)> = ring
                .iter()
                .map(|p| (p.lat_deg.to_bits(), p.lon_deg.to_bits()))
                .collect();
            d.sort_unstable();
            d.dedup();
            d.len()
        };
        if distinct < 3 {
            self.push(
                ptr,
                ProblemKind::Geometry,
                format!("must have at least 3 distinct vertices, got {distinct}"),
            );
            return None;
        }
        Some(out)
    }

    /// Checks that need both the polygon and the centroid, in a local metric frame.
    fn polygon_geometry(&mut self, centroid: LatLon, polygon: &[LatLon], ptr: &str) {
        let ring = open_ring(polygon);
        let frame = LocalFrame::new(ring[0]);
        let pts: Vec<(f64, f64)> = ring.iter().map(|p| frame.to_local(*p)).collect();
        let pp = format!("{ptr}/polygon_wgs84");
        if let Some((i, j)) = first_self_intersection(&pts) {
            self.push(
                &pp,
                ProblemKind::Geometry,
                format!("is self-intersecting or degenerate (edges {i} and {j} cross or overlap)"),
            );
            return;
        }
        let area = crate::geodesy::planar_area_centroid(&pts).0.abs();
        // Below 1 cm² a "polygon" is a line or a point: no camera resolves that.
        if area < 1e-4 {
            self.push(
                &pp,
                ProblemKind::Geometry,
                format!("is degenerate: its area is {area:.2e} m², below 1 cm²"),
            );
        } else if area > self.limits.max_polygon_area_m2 {
            self.push(
                &pp,
                ProblemKind::Geometry,
                format!(
                    "covers {area:.0} m², more than the limit of {:.0} m²",
                    self.limits.max_polygon_area_m2
                ),
            );
        }
        let c = frame.to_local(centroid);
        let off = distance_to_polygon(c, &pts);
        if off > self.limits.max_centroid_offset_m {
            self.push(
                &format!("{ptr}/centroid_wgs84"),
                ProblemKind::Geometry,
                format!(
                    "lies {off:.1} m from its polygon, more than the limit of {:.0} m",
                    self.limits.max_centroid_offset_m
                ),
            );
        }
    }
}

/// Drops the closing vertex and consecutive repeats: closed and unclosed rings are the same.
pub fn open_ring(poly: &[LatLon]) -> Vec<LatLon> {
    let mut ring: Vec<LatLon> = Vec::with_capacity(poly.len());
    for p in poly {
        if ring.last() != Some(p) {
            ring.push(*p);
        }
    }
    while ring.len() > 1 && ring.first() == ring.last() {
        ring.pop();
    }
    ring
}

fn orient(a: (f64, f64), b: (f64, f64), c: (f64, f64)) -> f64 {
    (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0)
}

fn on_segment(a: (f64, f64), b: (f64, f64), p: (f64, f64)) -> bool {
    p.0 >= a.0.min(b.0) && p.0 <= a.0.max(b.0) && p.1 >= a.1.min(b.1) && p.1 <= a.1.max(b.1)
}

fn segments_intersect(a: (f64, f64), b: (f64, f64), c: (f64, f64), d: (f64, f64)) -> bool {
    let (d1, d2) = (orient(c, d, a), orient(c, d, b));
    let (d3, d4) = (orient(a, b, c), orient(a, b, d));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on_segment(c, d, a))
        || (d2 == 0.0 && on_segment(c, d, b))
        || (d3 == 0.0 && on_segment(a, b, c))
        || (d4 == 0.0 && on_segment(a, b, d))
}

/// The first pair of edges of an open ring that cross, touch or (for neighbours) fold back
/// onto each other; `None` for a simple polygon. O(n²) on at most a few hundred vertices.
pub fn first_self_intersection(pts: &[(f64, f64)]) -> Option<(usize, usize)> {
    let n = pts.len();
    let edge = |i: usize| (pts[i], pts[(i + 1) % n]);
    for i in 0..n {
        for j in (i + 1)..n {
            let (a, b) = edge(i);
            let (c, d) = edge(j);
            let adjacent = j == i + 1 || (i == 0 && j == n - 1);
            if adjacent {
                // They share one vertex; they must not be collinear and overlapping.
                let (shared, p, q) = if j == i + 1 { (b, a, d) } else { (a, b, c) };
                if orient(shared, p, q) == 0.0
                    && ((p.0 - shared.0) * (q.0 - shared.0) + (p.1 - shared.1) * (q.1 - shared.1))
                        > 0.0
                {
                    return Some((i, j));
                }
                if n == 3 && orient(a, b, d) == 0.0 && orient(a, b, c) == 0.0 {
                    return Some((i, j));
                }
                continue;
            }
            if segments_intersect(a, b, c, d) {
                return Some((i, j));
            }
        }
    }
    None
}

/// Distance in the ring's units from a point to a polygon: 0 inside, else to the nearest edge.
pub fn distance_to_polygon(p: (f64, f64), pts: &[(f64, f64)]) -> f64 {
    let n = pts.len();
    let mut inside = false;
    let mut best = f64::INFINITY;
    for i in 0..n {
        let (a, b) = (pts[i], pts[(i + 1) % n]);
        if (a.1 > p.1) != (b.1 > p.1) && p.0 < (b.0 - a.0) * (p.1 - a.1) / (b.1 - a.1) + a.0 {
            inside = !inside;
        }
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len2 = dx * dx + dy * dy;
        let t = if len2 > 0.0 {
            (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (qx, qy) = (a.0 + t * dx, a.1 + t * dy);
        best = best.min((p.0 - qx).hypot(p.1 - qy));
    }
    if inside {
        0.0
    } else {
        best
    }
}
