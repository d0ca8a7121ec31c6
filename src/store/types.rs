//! The store's vocabulary, the same for every backend: what a site transaction reads and
//! writes (locked site, replay and coverage rows, new observations, evidence, stored
//! reports), the defect list's query, sort keys, cursor and page, status outcomes, the
//! SCADA alarm events and summary, and the few pure helpers both backends share (paging,
//! status events, severity names, WKT text).

use crate::store::*;
use chrono::{DateTime, Utc};
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::journal::{EventDetail, Grade, JournalEvent, JournalKind};
use pvfleet_core::merge::Observation;
use pvfleet_core::taxonomy::{ClassOfAbnormality, DefectClass};
use serde_json::{json, Value};
use std::collections::BTreeMap;

/// The site row, read under its lock.
#[derive(Debug, Clone)]
pub struct LockedSite {
    /// DBSCAN radius.
    pub eps_m: f64,
    /// DBSCAN minimum neighbourhood.
    pub min_pts: i32,
    /// Reports consolidated so far.
    pub consolidation_seq: i64,
    /// Observations held (next obs_seq).
    pub observation_count: i64,
    /// Link sightings only on the same module (needs a layout).
    pub module_aware: bool,
    /// Split each DBSCAN cluster into the defects it holds ([`pvfleet_core::split`]).
    pub split: bool,
    /// The split also weighs which report listed which sighting
    /// ([`pvfleet_core::split::SplitParams::reports`]): new sites, and any site reclustered
    /// with the split since.
    pub split_reports: bool,
    /// Position error assumed for a sighting whose report states none, m per axis.
    pub pos_sigma_m: f64,
    /// Bumped on every layout import.
    pub layout_version: i64,
    /// ΔT thresholds of the class of abnormality.
    pub severity: pvfleet_core::taxonomy::SeverityThresholds,
    /// How the site's defect ids are derived: 2 hashes the site and UAV
    /// ([`pvfleet_core::merge::defect_id`]); 1 until the upgrade step re-derived them.
    pub defect_id_scheme: i16,
    /// The capture-condition limits its flights are graded by.
    pub validity: pvfleet_core::validity::ValidityLimits,
}

/// What is known of a report before consolidating it: whether its UAV is registered on the
/// site, and (for a replay) the stored content hash and answer.
#[derive(Debug)]
pub struct Precheck {
    /// The UAV is registered on the site.
    pub uav_registered: bool,
    /// `(body_sha256, result)` when this report id of this UAV is already stored.
    pub stored: Option<(Vec<u8>, Value)>,
}

/// One observation to replay into the fleet clustering.
#[derive(Debug, Clone)]
pub struct ReplayRow {
    /// The observation's place in the site's order (`obs_seq`).
    pub obs_seq: i64,
    /// The report's place in the site's consolidation order.
    pub consolidation_seq: i64,
    /// Centroid.
    pub centroid: LatLon,
    /// Capture time.
    pub captured: DateTime<Utc>,
    /// The UAV that sent it.
    pub uav: String,
    /// Report key.
    pub report_key: String,
    /// Detection id.
    pub detection_id: String,
    /// The module it lies on.
    pub module_idx: Option<i32>,
    /// The position error its report stated, m.
    pub pos_sigma_m: Option<f64>,
}

/// One polygon of a report's coverage, as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct CoverageRow {
    /// The report's place in the site's consolidation order.
    pub consolidation_seq: i64,
    /// The polygon's place in its report's coverage.
    pub idx: i32,
    /// The flight it belongs to ([`pvfleet_core::evidence::flight_key`]).
    pub flight_key: String,
    /// The ring, [lat, lon] vertices as sent.
    pub ring: Vec<LatLon>,
}

/// `[min_lat, min_lon, max_lat, max_lon]` of points (a ring that crosses the antimeridian
/// gets the whole longitude range: coverage there is looked up by its exact test).
pub fn bbox_of(ring: &[LatLon]) -> [f64; 4] {
    let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    for p in ring {
        b[0] = b[0].min(p.lat_deg);
        b[1] = b[1].min(p.lon_deg);
        b[2] = b[2].max(p.lat_deg);
        b[3] = b[3].max(p.lon_deg);
    }
    if b[3] - b[1] > 180.0 {
        b[1] = -180.0;
        b[3] = 180.0;
    }
    b
}

/// A ring from its JSON form (rows written by [`CoverageRow::ring_json`]).
pub fn ring_from_json(v: &Value) -> Vec<LatLon> {
    v.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some(LatLon::new(p.get(0)?.as_f64()?, p.get(1)?.as_f64()?)))
                .collect()
        })
        .unwrap_or_default()
}

/// A defect's evidence as written.
#[derive(Debug, Clone, PartialEq)]
pub struct EvidenceRow {
    /// The defect.
    pub defect_id: String,
    /// Its state's name.
    pub state: &'static str,
    /// P(real), when known.
    pub p_real: Option<f64>,
    /// Distinct flights that imaged its place.
    pub flights_covering: i32,
}

/// A webhook to create.
#[derive(Debug, Clone)]
pub struct NewWebhook<'a> {
    /// Its id.
    pub webhook_id: &'a str,
    /// Where deliveries are POSTed.
    pub url: &'a str,
    /// Journal event names it takes (empty: all).
    pub events: &'a [String],
    /// Sites it takes events of (empty: all).
    pub site_ids: &'a [String],
    /// The HMAC key of its signatures.
    pub secret: &'a str,
}

/// A webhook as the admin API shows it (never its secret).
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct WebhookInfo {
    /// Its id.
    pub webhook_id: String,
    /// Where deliveries are POSTed.
    pub url: String,
    /// Journal event names it takes (empty: all).
    pub events: Vec<String>,
    /// Sites it takes events of (empty: all).
    pub site_ids: Vec<String>,
    /// When it was made, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub created_at: DateTime<Utc>,
    /// When repeated failure disabled it, RFC 3339; null while enabled.
    #[serde(serialize_with = "rfc3339_opt")]
    #[schema(value_type = Option<String>)]
    pub disabled_at: Option<DateTime<Utc>>,
    /// Why it was disabled.
    pub disabled_reason: Option<String>,
    /// Deliveries acknowledged by the receiver (2xx).
    pub delivered: i64,
    /// Deliveries not yet acknowledged.
    pub pending: i64,
    /// The latest failure of a pending delivery.
    pub last_error: Option<String>,
}

/// A delivery claimed for sending.
#[derive(Debug, Clone, PartialEq)]
pub struct Delivery {
    /// The webhook.
    pub webhook_id: String,
    /// Its URL.
    pub url: String,
    /// Its secret.
    pub secret: String,
    /// The event's site.
    pub site_id: String,
    /// The event's journal sequence number.
    pub seq: i64,
    /// Failed attempts so far.
    pub attempts: i32,
}

impl Delivery {
    /// `{site_id}:{seq}`: the event's id, the same on every attempt (receivers dedupe by it).
    pub fn id(&self) -> String {
        format!("{}:{}", self.site_id, self.seq)
    }

    /// The journal event that says this delivery's webhook was disabled, this attempt (its
    /// last) having failed for `reason`.
    pub fn disabled_event(&self, reason: &str) -> pvfleet_core::journal::JournalEvent {
        pvfleet_core::journal::JournalEvent::webhook_disabled(
            &self.webhook_id,
            &self.url,
            &self.id(),
            self.attempts as u32 + 1,
            reason,
        )
    }
}

/// What a defect row carries beyond its summary: its capture validity, and the module of
/// the site's layout its centroid lies on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DefectMarks {
    /// The best grade of the flights that saw it.
    pub capture: pvfleet_core::validity::CaptureValidity,
    /// Its module (index in the layout's import order), if it lies on one.
    pub module_idx: Option<i32>,
}

/// A flight's capture conditions as stored: what its reports measured, what an operator
/// posted, and the grade of the two together.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightConditionsRow {
    /// The UAV that flew it.
    pub uav_id: String,
    /// The flight's label.
    pub flight_id: String,
    /// What its reports and detections measured, gathered.
    pub reported: Option<pvfleet_core::validity::ConditionsRange>,
    /// An operator's measurement, as posted.
    pub posted: Option<pvfleet_core::report::Conditions>,
    /// When it was posted.
    pub posted_at: Option<DateTime<Utc>>,
    /// Who posted it (the token's label or id).
    pub posted_by: Option<String>,
    /// The grade stored with them.
    pub validity: pvfleet_core::validity::CaptureValidity,
}

impl FlightConditionsRow {
    /// A flight with nothing measured yet.
    pub fn new(uav_id: &str, flight_id: &str) -> Self {
        FlightConditionsRow {
            uav_id: uav_id.to_string(),
            flight_id: flight_id.to_string(),
            reported: None,
            posted: None,
            posted_at: None,
            posted_by: None,
            validity: pvfleet_core::validity::CaptureValidity::Unknown,
        }
    }

    /// The conditions the grade reads: the reports' with the posted quantities in place.
    pub fn effective(&self) -> Option<pvfleet_core::validity::ConditionsRange> {
        match (&self.reported, &self.posted) {
            (None, None) => None,
            (r, Some(p)) => Some(r.clone().unwrap_or_default().overlaid(p)),
            (Some(r), None) => Some(r.clone()),
        }
    }

    /// The grade of these conditions under `limits`.
    pub fn assess(
        &self,
        limits: &pvfleet_core::validity::ValidityLimits,
    ) -> pvfleet_core::validity::Assessment {
        pvfleet_core::validity::assess(&self.effective().unwrap_or_default(), limits)
    }

    /// The flight's key as the defects' accumulators hold it.
    pub fn flight_hash(&self) -> u64 {
        pvfleet_core::evidence::flight_of(&self.uav_id, Some(&self.flight_id))
    }
}

/// A posted conditions object as stored (JSON), read back.
pub fn posted_conditions(v: Option<Value>) -> Option<pvfleet_core::report::Conditions> {
    v.and_then(|v| pvfleet_core::report::validate_conditions(&v, "").ok())
}

/// A reported conditions range as stored (JSON), read back.
pub fn reported_conditions(v: Option<Value>) -> Option<pvfleet_core::validity::ConditionsRange> {
    v.and_then(|v| serde_json::from_value(v).ok())
}

/// WKT of a point, `lon lat` order.
pub fn point_wkt(p: LatLon) -> String {
    format!("SRID=4326;POINT({} {})", p.lon_deg, p.lat_deg)
}

/// WKT of an open ring as a closed polygon, `lon lat` order.
pub fn polygon_wkt(ring: &[LatLon]) -> String {
    let mut s = String::from("SRID=4326;POLYGON((");
    for p in ring.iter().chain(ring.first()) {
        s.push_str(&format!("{} {},", p.lon_deg, p.lat_deg));
    }
    s.pop();
    s.push_str("))");
    s
}

/// One observation row to insert.
#[derive(Debug, Clone)]
pub struct NewObservation {
    /// Site-wide index (the fleet clustering's insertion index).
    pub obs_seq: i64,
    /// The observation.
    pub observation: Observation,
    /// The report's id as sent (or derived).
    pub report_id: String,
    /// Its defect.
    pub defect_id: String,
    /// The module it lies on.
    pub module_idx: Option<i32>,
    /// The position error its report stated, m.
    pub pos_sigma_m: Option<f64>,
    /// The sighting that hosts it when saturation absorbed it (it follows that sighting's
    /// defect and the neighbour search does not read it back).
    pub host_seq: Option<i64>,
}

/// A stored sighting's defect and host, as a full replay compares them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredAssignment {
    /// The sighting's place in the site's order.
    pub obs_seq: i64,
    /// Its defect.
    pub defect_id: String,
    /// The sighting that hosts it, when it was absorbed.
    pub host_seq: Option<i64>,
}

/// Parses PostGIS's `POLYGON((lon lat,...))` into an open [lat, lon] ring.
pub(crate) fn parse_polygon_wkt(wkt: &str) -> Vec<LatLon> {
    let inner = wkt
        .trim_start_matches("POLYGON")
        .trim_start_matches('(')
        .split(')')
        .next()
        .unwrap_or("");
    let mut ring: Vec<LatLon> = inner
        .split(',')
        .filter_map(|pair| {
            let mut it = pair.split_whitespace().map(|x| x.parse::<f64>());
            match (it.next(), it.next()) {
                (Some(Ok(lon)), Some(Ok(lat))) => Some(LatLon::new(lat, lon)),
                _ => None,
            }
        })
        .collect();
    if ring.len() > 1 && ring.first() == ring.last() {
        ring.pop();
    }
    ring
}

/// The report row and the site's counters after consolidating it.
#[derive(Debug, Clone)]
pub struct StoredReport<'a> {
    /// Site.
    pub site_id: &'a str,
    /// UAV.
    pub uav_id: &'a str,
    /// Idempotency key.
    pub report_id: &'a str,
    /// Canonical content hash.
    pub body_sha256: &'a [u8],
    /// Bytes as received.
    pub raw: &'a [u8],
    /// `http`, `mqtt` or `cli`.
    pub transport: &'a str,
    /// Flight.
    pub flight_id: Option<&'a str>,
    /// The inspection its flight joins (when the flight is in none yet).
    pub inspection_id: Option<&'a str>,
    /// Report time.
    pub ts_utc: DateTime<Utc>,
    /// Detections in it.
    pub detections: i32,
    /// Its place in the consolidation order.
    pub consolidation_seq: i64,
    /// The answer given.
    pub result: &'a Value,
    /// The box around its detections' centroids: `[min_lat, min_lon, max_lat, max_lon]`.
    pub bbox: Option<[f64; 4]>,
}

/// What the list can be sorted by. Every order ends with the defect id, so it is total and
/// a cursor resumes exactly where a page ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SortKey {
    /// Latest sighting (the default, newest first).
    LastSeen,
    /// Earliest sighting.
    FirstSeen,
    /// Peak temperature (defects without one sort as coldest).
    TempPeak,
    /// ΔT over the module reference (defects without one sort lowest).
    DeltaT,
    /// Highest confidence.
    ConfMax,
    /// Class of abnormality, then latest sighting.
    Severity,
    /// Defect id alone: stable even while defects are updated.
    Id,
}

/// The type of one sort value, for the cursor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum KeyType {
    Time,
    Num,
}

/// One sort value of a cursor.
#[derive(Debug, Clone, PartialEq)]
pub enum KeyValue {
    /// A time.
    Time(DateTime<Utc>),
    /// A number.
    Num(f64),
}

/// Where a page ended: the sort it belongs to and the last row's sort values and id.
#[derive(Debug, Clone, PartialEq)]
pub struct Cursor {
    /// The sort.
    pub sort: SortKey,
    /// Descending?
    pub desc: bool,
    /// The last row's sort values.
    pub values: Vec<KeyValue>,
    /// The last row's defect id.
    pub defect_id: String,
}

fn hex_encode(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn hex_decode(text: &str) -> Option<Vec<u8>> {
    if text.len() % 2 != 0 || text.len() > 4096 {
        return None;
    }
    (0..text.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(text.get(i..i + 2)?, 16).ok())
        .collect()
}

/// A validated defect query: filters, order, page.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectQuery {
    /// Longitude/latitude box `[min_lon, min_lat, max_lon, max_lat]` (RFC 7946 order;
    /// `min_lon > max_lon` crosses the antimeridian).
    pub bbox: Option<[f64; 4]>,
    /// Canonical classes.
    pub classes: Vec<DefectClass>,
    /// Classes of abnormality.
    pub coas: Vec<ClassOfAbnormality>,
    /// Operator statuses.
    pub statuses: Vec<String>,
    /// Evidence states.
    pub evidence: Vec<pvfleet_core::evidence::EvidenceState>,
    /// Capture validities.
    pub capture: Vec<pvfleet_core::validity::CaptureValidity>,
    /// On modules of these inverters.
    pub inverters: Vec<String>,
    /// On modules of these combiner boxes.
    pub combiners: Vec<String>,
    /// On modules of these strings.
    pub strings: Vec<String>,
    /// On modules of these tables.
    pub tables: Vec<String>,
    /// Seen by a flight of this inspection.
    pub inspection: Option<String>,
    /// Lowest `conf_max`.
    pub min_conf: Option<f64>,
    /// First seen at or after.
    pub first_seen_after: Option<DateTime<Utc>>,
    /// First seen at or before.
    pub first_seen_before: Option<DateTime<Utc>>,
    /// Last seen at or after.
    pub last_seen_after: Option<DateTime<Utc>>,
    /// Last seen at or before.
    pub last_seen_before: Option<DateTime<Utc>>,
    /// Seen on this flight.
    pub flight: Option<String>,
    /// Seen by this UAV.
    pub uav: Option<String>,
    /// Order.
    pub sort: SortKey,
    /// Descending?
    pub desc: bool,
    /// Resume after this row.
    pub after: Option<Cursor>,
    /// Rows at most (`None`: all, for exports).
    pub limit: Option<i64>,
}

/// One page of the list.
#[derive(Debug)]
pub struct DefectPage {
    /// The defects.
    pub defects: Vec<Defect>,
    /// The cursor of the next page, when there is one.
    pub next: Option<Cursor>,
}

/// The query of a page: one row more than asked, so the answer shows whether a next page
/// exists without a count.
pub(crate) fn probe_query(q: &DefectQuery) -> DefectQuery {
    let mut probe = q.clone();
    probe.limit = Some(q.limit.unwrap_or(100) + 1);
    probe
}

/// A page from the rows of [`probe_query`]: each row read as its JSON, its sort values and
/// its id by `read`; the cursor is the last row shown when one more came back.
pub(crate) fn page_of<R>(
    q: &DefectQuery,
    rows: &[R],
    read: impl Fn(&R) -> (Defect, Vec<KeyValue>, String),
) -> DefectPage {
    let limit = q.limit.unwrap_or(100).max(0) as usize;
    let more = rows.len() > limit;
    let mut defects = Vec::with_capacity(rows.len().min(limit));
    let mut next = None;
    for (i, row) in rows.iter().take(limit).enumerate() {
        let (json, values, defect_id) = read(row);
        defects.push(json);
        if more && i + 1 == limit {
            next = Some(Cursor {
                sort: q.sort,
                desc: q.desc,
                values,
                defect_id,
            });
        }
    }
    DefectPage { defects, next }
}

/// The attributes the exports write after a summary's own fields: the workflow status, the
/// site, the evidence flattened (`evidence_state`, `p_real`, `flights_seen`,
/// `flights_covering`), as flat formats carry it, and the capture validity.
pub fn evidence_attributes(
    status: String,
    site: String,
    evidence_state: String,
    p_real: Option<f64>,
    flights_seen: u32,
    flights_covering: u32,
    capture_validity: String,
) -> BTreeMap<String, Value> {
    BTreeMap::from([
        ("capture_validity".to_string(), json!(capture_validity)),
        ("status".to_string(), json!(status)),
        ("site_id".to_string(), json!(site)),
        ("evidence_state".to_string(), json!(evidence_state)),
        ("p_real".to_string(), json!(p_real)),
        ("flights_seen".to_string(), json!(flights_seen)),
        ("flights_covering".to_string(), json!(flights_covering)),
    ])
}

/// What a status change did.
#[derive(Debug)]
pub enum StatusOutcome {
    /// Changed: the defect's new state.
    Changed(Defect),
    /// Already in that status: nothing written.
    Unchanged(Defect),
    /// The id was merged into this survivor.
    Merged(String),
    /// The workflow (or `expected_status`) refuses it: why.
    Refused(String),
}

/// The journal event a status change is worth to SCADA (the defect's class, CoA and peak
/// temperature as stored).
#[allow(clippy::too_many_arguments)]
pub(crate) fn status_event(
    defect_id: &str,
    class: &str,
    coa: i64,
    temp_peak_c: Option<f64>,
    to: &str,
    from: &str,
    by: &str,
    comment: Option<&str>,
) -> JournalEvent {
    let kind = match to {
        "resolved" | "false_positive" => JournalKind::Cleared,
        "open" => JournalKind::Raised,
        _ => JournalKind::Updated,
    };
    let coa = u8::try_from(coa)
        .ok()
        .and_then(|n| ClassOfAbnormality::try_from(n).ok())
        .unwrap_or(ClassOfAbnormality::SafetyRelevant);
    JournalEvent {
        kind,
        defect_id: defect_id.to_string(),
        detail: EventDetail::Status {
            grade: Grade::new(DefectClass::from_label(class), coa, temp_peak_c),
            status: to.to_string(),
            from_status: from.to_string(),
            by: by.to_string(),
            comment: comment.map(String::from),
        },
    }
}

pub(crate) fn severity_name(coa: i16) -> &'static str {
    // The taxonomy names them; a stored CoA outside 1–3 (the schema refuses it) reads as
    // the worst.
    u8::try_from(coa)
        .ok()
        .and_then(|c| ClassOfAbnormality::try_from(c).ok())
        .unwrap_or(ClassOfAbnormality::SafetyRelevant)
        .severity()
}

/// One alarm-journal event as the SCADA endpoints serve it.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct AlarmEvent {
    /// The site's sequence number: strictly increasing, gap-free.
    pub seq: i64,
    /// When it was journalled.
    pub at: chrono::DateTime<chrono::Utc>,
    /// raised, updated, escalated, cleared, merged, or webhook_disabled.
    pub event: String,
    /// The event's numeric code (docs/SCADA.md).
    pub event_code: u16,
    /// class code × 10 + CoA (docs/SCADA.md); 0 when the class is unknown.
    pub alarm_code: u16,
    /// The defect (empty for `webhook_disabled`, which names none).
    pub defect_id: String,
    /// Its class then.
    pub class: Option<String>,
    /// Its class code.
    pub class_code: Option<u16>,
    /// Its CoA then.
    pub coa: Option<i64>,
    /// none, thermal or safety.
    pub severity: Option<String>,
    /// Its peak temperature then.
    pub temp_peak_c: Option<f64>,
    /// Everything journalled with it.
    #[schema(value_type = Object)]
    pub payload: Value,
}

/// The numeric code of a journal event (docs/SCADA.md).
pub fn event_code(event: &str) -> u16 {
    match event {
        "raised" => 1,
        "updated" => 2,
        "escalated" => 3,
        "cleared" => 4,
        "merged" => 5,
        "webhook_disabled" => 6,
        _ => 0,
    }
}

/// The SCADA summary registers of a site (docs/SCADA.md).
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct ScadaSummary {
    /// The site.
    pub site_id: String,
    /// Open alarms (defects needing work).
    pub open_alarms: i64,
    /// Open alarms of CoA 1.
    pub open_none: i64,
    /// Open alarms of CoA 2.
    pub open_thermal: i64,
    /// Open alarms of CoA 3.
    pub open_safety: i64,
    /// Open alarms per class name.
    pub open_by_class: std::collections::BTreeMap<String, i64>,
    /// The hottest open defect's peak temperature.
    pub highest_temp_c: Option<f64>,
    /// The largest open ΔT.
    pub highest_delta_t_k: Option<f64>,
    /// Estimated power affected by open defects.
    pub affected_kw: f64,
    /// Live defects by evidence state (confirmed, probable, unconfirmed, transient; every
    /// state present, 0 when none).
    pub by_evidence: std::collections::BTreeMap<String, i64>,
    /// Open defects seen only in flights whose capture conditions were out of limits
    /// (capture validity `invalid`; docs/SEVERITY.md): their ΔT is not to be trusted.
    pub open_seen_only_in_invalid_flights: i64,
    /// Open alarms per inverter of the layout's electrical hierarchy (docs/LAYOUT.md), the
    /// inverters with one or more.
    pub open_by_inverter: std::collections::BTreeMap<String, i64>,
    /// Every inverter of the layout, in name order (the order of the Modbus map's inverter
    /// blocks), with its open alarms by severity and their affected power.
    pub inverters: Vec<InverterRollup>,
    /// When a defect of the site last changed.
    pub last_update: Option<chrono::DateTime<chrono::Utc>>,
    /// The last journal sequence number.
    pub last_seq: i64,
    /// Seconds since the Unix epoch when this answer was made: a poller that sees it stop
    /// advancing knows the service (not the plant) went quiet.
    pub heartbeat: i64,
}

/// Counts by evidence state with every state present (0 when none).
pub fn evidence_counts(
    counts: impl Iterator<Item = (String, i64)>,
) -> std::collections::BTreeMap<String, i64> {
    let mut out: std::collections::BTreeMap<String, i64> =
        pvfleet_core::evidence::EvidenceState::ALL
            .iter()
            .map(|s| (s.name().to_string(), 0))
            .collect();
    for (k, n) in counts {
        *out.entry(k).or_default() += n;
    }
    out
}

impl CoverageRow {
    /// A report's coverage polygons, as rows of its flight at `consolidation_seq`.
    pub fn of_report(
        report: &pvfleet_core::report::Report,
        consolidation_seq: i64,
    ) -> Vec<CoverageRow> {
        let flight_key =
            pvfleet_core::evidence::flight_key(&report.uav, report.flight_id.as_deref());
        report
            .coverage
            .iter()
            .flatten()
            .enumerate()
            .map(|(idx, ring)| CoverageRow {
                consolidation_seq,
                idx: idx as i32,
                flight_key: flight_key.clone(),
                ring: ring.clone(),
            })
            .collect()
    }

    /// `[min_lat, min_lon, max_lat, max_lon]`.
    pub fn bbox(&self) -> [f64; 4] {
        bbox_of(&self.ring)
    }

    /// The ring as JSON `[[lat, lon], ...]`.
    pub fn ring_json(&self) -> Value {
        Value::Array(
            self.ring
                .iter()
                .map(|p| serde_json::json!([p.lat_deg, p.lon_deg]))
                .collect(),
        )
    }
}

impl EvidenceRow {
    /// A stored row read back, keyed by its defect (the state name as stored; an unknown
    /// one reads as `unconfirmed`).
    pub fn stored(
        defect_id: String,
        state: &str,
        p_real: Option<f64>,
        flights_covering: i32,
    ) -> (String, EvidenceRow) {
        let state = pvfleet_core::evidence::EvidenceState::from_name(state)
            .unwrap_or(pvfleet_core::evidence::EvidenceState::Unconfirmed)
            .name();
        (
            defect_id.clone(),
            EvidenceRow {
                defect_id,
                state,
                p_real,
                flights_covering,
            },
        )
    }
}

impl SortKey {
    /// Parses `last_seen`, `temp_peak_c`, ... (the API's names).
    pub fn parse(name: &str) -> Option<SortKey> {
        Some(match name {
            "last_seen" => SortKey::LastSeen,
            "first_seen" => SortKey::FirstSeen,
            "temp_peak_c" => SortKey::TempPeak,
            "delta_t_k" => SortKey::DeltaT,
            "conf_max" => SortKey::ConfMax,
            "severity" => SortKey::Severity,
            "id" => SortKey::Id,
            _ => return None,
        })
    }

    /// The API's name.
    pub fn name(self) -> &'static str {
        match self {
            SortKey::LastSeen => "last_seen",
            SortKey::FirstSeen => "first_seen",
            SortKey::TempPeak => "temp_peak_c",
            SortKey::DeltaT => "delta_t_k",
            SortKey::ConfMax => "conf_max",
            SortKey::Severity => "severity",
            SortKey::Id => "id",
        }
    }

    /// Every name, for error messages and the spec.
    pub const NAMES: [&'static str; 7] = [
        "last_seen",
        "first_seen",
        "temp_peak_c",
        "delta_t_k",
        "conf_max",
        "severity",
        "id",
    ];

    /// The types of the sort values before the id (each backend's `sort_columns` gives
    /// their SQL, in this order). Missing temperatures and ΔT sort as -1e300, below every
    /// valid value (and finite, so a cursor holds it).
    pub(crate) fn key_types(self) -> &'static [KeyType] {
        // (The SQL of these values: `sort_columns`, below.)
        match self {
            SortKey::LastSeen | SortKey::FirstSeen => &[KeyType::Time],
            SortKey::TempPeak | SortKey::DeltaT | SortKey::ConfMax => &[KeyType::Num],
            SortKey::Severity => &[KeyType::Num, KeyType::Time],
            SortKey::Id => &[],
        }
    }
}

impl SortKey {
    /// The SQL of the sort values before the id, in the order of [`SortKey::key_types`]:
    /// the same in both backends but for the CoA as a number (`coa_number`, the expression
    /// each backend's sort index is built on). Missing temperatures and ΔT sort as -1e300.
    pub(crate) fn sort_columns(self, coa_number: &'static str) -> Vec<&'static str> {
        match self {
            SortKey::LastSeen => vec!["d.last_seen"],
            SortKey::FirstSeen => vec!["d.first_seen"],
            SortKey::TempPeak => vec!["COALESCE(d.temp_peak_c, -1e300)"],
            SortKey::DeltaT => vec!["COALESCE(d.delta_t_k, -1e300)"],
            SortKey::ConfMax => vec!["d.conf_max"],
            SortKey::Severity => vec![coa_number, "d.last_seen"],
            SortKey::Id => vec![],
        }
    }
}

/// The names the sort values are selected under, in the order of [`SortKey::key_types`].
pub(crate) const SORT_VALUES: [&str; 3] = ["sort_value_0", "sort_value_1", "sort_value_2"];

impl Cursor {
    /// The opaque form handed to clients: hex of a small JSON document.
    pub fn encode(&self) -> String {
        let values: Vec<Value> = self
            .values
            .iter()
            .map(|v| match v {
                KeyValue::Time(t) => json!(t.to_rfc3339_opts(chrono::SecondsFormat::Micros, true)),
                KeyValue::Num(x) => json!(x),
            })
            .collect();
        let doc = json!({"s": self.sort.name(), "d": self.desc, "v": values, "id": self.defect_id});
        hex_encode(doc.to_string().as_bytes())
    }

    /// Reads a cursor back; `None` when it is not one of ours.
    pub fn decode(text: &str) -> Option<Cursor> {
        let bytes = hex_decode(text)?;
        let doc: Value = serde_json::from_slice(&bytes).ok()?;
        let sort = SortKey::parse(doc["s"].as_str()?)?;
        let desc = doc["d"].as_bool()?;
        let raw = doc["v"].as_array()?;
        let types = sort.key_types();
        if raw.len() != types.len() {
            return None;
        }
        let mut values = Vec::with_capacity(raw.len());
        for (v, ty) in raw.iter().zip(types) {
            values.push(match ty {
                KeyType::Time => KeyValue::Time(
                    DateTime::parse_from_rfc3339(v.as_str()?)
                        .ok()?
                        .with_timezone(&Utc),
                ),
                KeyType::Num => KeyValue::Num(v.as_f64()?),
            });
        }
        Some(Cursor {
            sort,
            desc,
            values,
            defect_id: doc["id"].as_str()?.to_string(),
        })
    }
}

impl Default for DefectQuery {
    fn default() -> Self {
        DefectQuery {
            bbox: None,
            classes: vec![],
            coas: vec![],
            statuses: vec![],
            evidence: vec![],
            capture: vec![],
            inverters: vec![],
            combiners: vec![],
            strings: vec![],
            tables: vec![],
            inspection: None,
            min_conf: None,
            first_seen_after: None,
            first_seen_before: None,
            last_seen_after: None,
            last_seen_before: None,
            flight: None,
            uav: None,
            sort: SortKey::LastSeen,
            desc: true,
            after: None,
            limit: Some(100),
        }
    }
}

impl AlarmEvent {
    /// An event from its journal row and the class, CoA and temperature it stands for.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        seq: i64,
        at: chrono::DateTime<chrono::Utc>,
        event: String,
        defect_id: String,
        payload: Value,
        class: Option<String>,
        coa: Option<i32>,
        temp_peak_c: Option<f64>,
    ) -> AlarmEvent {
        let class_code = class
            .as_deref()
            .map(|c| pvfleet_core::taxonomy::DefectClass::from_label(c).code());
        AlarmEvent {
            seq,
            at,
            event_code: event_code(&event),
            event,
            alarm_code: match (class_code, coa) {
                (Some(c), Some(k)) => c * 10 + k as u16,
                _ => 0,
            },
            defect_id,
            class,
            class_code,
            coa: coa.map(i64::from),
            severity: coa.map(|c| {
                match c {
                    1 => "none",
                    2 => "thermal",
                    _ => "safety",
                }
                .to_string()
            }),
            temp_peak_c,
            payload,
        }
    }
}

/// The layout of stored modules (`None` when there are none; a layout that no longer
/// builds is a conflict naming the site).
pub(crate) fn layout_of(
    site_id: &str,
    modules: Vec<pvfleet_core::layout::Module>,
) -> Result<Option<pvfleet_core::layout::ModuleLayout>, StoreError> {
    if modules.is_empty() {
        return Ok(None);
    }
    pvfleet_core::layout::ModuleLayout::new(modules)
        .map(Some)
        .map_err(|e| {
            StoreError::Conflict(format!(
                "the stored layout of site {site_id} is unusable: {e}"
            ))
        })
}

/// Serializes a time as the API writes every time: RFC 3339 with `+00:00`, fractional
/// seconds as needed (0, 3, 6 or 9 digits).
pub fn rfc3339<S: serde::Serializer>(t: &DateTime<Utc>, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(&t.to_rfc3339_opts(chrono::SecondsFormat::AutoSi, false))
}

/// [`rfc3339`] of an optional time.
pub fn rfc3339_opt<S: serde::Serializer>(
    t: &Option<DateTime<Utc>>,
    s: S,
) -> Result<S::Ok, S::Error> {
    match t {
        Some(t) => rfc3339(t, s),
        None => s.serialize_none(),
    }
}

// The one shape of a defect's answer (a list item, the head of its detail, the answer of a
// status change): both backends read their rows into it and OpenAPI describes this type,
// so the answer and its description cannot drift. Fields are in alphabetical order, the
// order the answer had when it was built as a JSON map.
/// A defect as the list and the dashboards show it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Defect {
    /// Area of its polygon (the hull of its sightings), m².
    pub area_m2: f64,
    /// The best grade of the flights that saw it (valid, marginal, unknown, invalid;
    /// `invalid`: seen only in flights whose capture conditions were out of limits).
    pub capture_validity: String,
    /// `[lat, lon]`.
    pub centroid_wgs84: [f64; 2],
    /// Canonical class.
    pub class: String,
    /// Sightings per class.
    #[schema(value_type = Object)]
    pub class_histogram: Value,
    /// IEC TS 62446-3 class of abnormality, 1–3.
    #[schema(minimum = 1, maximum = 3)]
    pub coa: i16,
    /// Highest confidence of its sightings.
    pub conf_max: f64,
    /// Confidence-weighted mean confidence.
    pub conf_mean: f64,
    /// Stable id.
    pub defect_id: String,
    /// ΔT over the module reference, K (at 1000 W/m² when irradiance was sent).
    pub delta_t_k: Option<f64>,
    /// Whether it is real: seen, and not seen where the fleet looked (docs/EVIDENCE.md).
    pub evidence: DefectEvidence,
    /// Its first sighting, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub first_seen: DateTime<Utc>,
    /// Distinct flights that saw it.
    pub flights: i64,
    /// The label as sent (of its best sighting of its class).
    pub label: String,
    /// Its last sighting, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub last_seen: DateTime<Utc>,
    /// Media of the best sighting.
    #[schema(value_type = Option<Object>)]
    pub media: Option<Value>,
    /// The module of the site's layout it lies on, with its place in the electrical
    /// hierarchy; null off the layout or without one.
    pub module: Option<DefectModule>,
    /// Sightings.
    pub observations: i64,
    /// Share of a module's power it costs (taxonomy default of its class).
    pub power_loss_fraction: f64,
    /// none, thermal or safety (the CoA's name).
    pub severity: &'static str,
    /// The site.
    pub site_id: String,
    /// open, acknowledged, dispatched, resolved, false_positive.
    pub status: String,
    /// Peak temperature, °C.
    pub temp_peak_c: Option<f64>,
    /// Distinct UAVs that saw it.
    pub uavs: i64,
    /// When its row last changed, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub updated_at: DateTime<Utc>,
}

/// The module a defect lies on (docs/LAYOUT.md).
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct DefectModule {
    /// The owner's module id.
    pub module_id: String,
    /// Its inverter.
    pub inverter: Option<String>,
    /// Its combiner box.
    pub combiner: Option<String>,
    /// Its string.
    pub string: Option<String>,
    /// Its table.
    pub table: Option<String>,
}

impl DefectModule {
    /// The module of a defect row's `module_id, inverter, combiner, string_name,
    /// table_name` (none without a module id).
    pub fn of(
        module_id: Option<String>,
        inverter: Option<String>,
        combiner: Option<String>,
        string: Option<String>,
        table: Option<String>,
    ) -> Option<DefectModule> {
        Some(DefectModule {
            module_id: module_id?,
            inverter,
            combiner,
            string,
            table,
        })
    }

    /// As the flat exports carry it: `module_id`, `inverter`, `combiner`, `string`, `table`.
    pub fn attributes(m: Option<&DefectModule>, into: &mut BTreeMap<String, Value>) {
        let Some(m) = m else { return };
        into.insert("module_id".into(), json!(m.module_id));
        for (k, v) in [
            ("inverter", &m.inverter),
            ("combiner", &m.combiner),
            ("string", &m.string),
            ("table", &m.table),
        ] {
            if let Some(v) = v {
                into.insert(k.into(), json!(v));
            }
        }
    }
}

/// The SQL that joins a defect (`d`) to its module (`m`), for every defect reader.
pub const DEFECT_WITH_MODULE: &str =
    "defects d LEFT JOIN site_modules m ON m.site_id = d.site_id AND m.module_idx = d.module_idx";

/// The module columns every defect reader selects (after its own), by these names.
pub const MODULE_COLUMNS: &str = "m.module_id, m.inverter, m.combiner, m.string_name, m.table_name";

/// A defect's evidence in its answer.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct DefectEvidence {
    /// Flights whose coverage contains it, the sighting flights included.
    pub flights_covering: i64,
    /// Distinct flights that saw it.
    pub flights_seen: i64,
    /// P(real); null while nothing but the sighting flight is known.
    pub p_real: Option<f64>,
    /// confirmed, probable, unconfirmed or transient.
    pub state: String,
}

/// A defect with its sightings, merges and audit trail (`GET` of one defect).
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct DefectDetail {
    // Flattened: the detail is the defect's fields and these. (No doc comment: utoipa would
    // wrap the inlined schema in a `oneOf` to carry it.)
    #[serde(flatten)]
    #[schema(inline)]
    pub(crate) defect: Defect,
    /// Defects merged into it, oldest first.
    pub merged_from: Vec<DefectMerge>,
    /// Its sightings (at most 1,000, oldest first).
    pub observation_list: Vec<DefectSighting>,
    /// Its polygon, a GeoJSON Polygon (`[lon, lat]` positions).
    #[schema(value_type = Object)]
    pub polygon: Value,
    /// Status changes, oldest first.
    pub status_history: Vec<StatusHistoryEntry>,
}

/// One sighting of a defect in its detail.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct DefectSighting {
    /// When the frame was captured, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub captured_utc: DateTime<Utc>,
    /// `[lat, lon]`.
    pub centroid_wgs84: [f64; 2],
    /// Canonical class.
    pub class: String,
    /// Confidence, [0, 1].
    pub conf: f64,
    /// The detection's id in its report.
    pub detection_id: String,
    /// The flight.
    pub flight_id: Option<String>,
    /// The label as sent.
    pub label: String,
    /// Media links.
    #[schema(value_type = Option<Object>)]
    pub media: Option<Value>,
    /// The module it lies on, with a layout.
    pub module_id: Option<String>,
    /// The report.
    pub report_id: String,
    /// Peak temperature, °C.
    pub temp_c: Option<f64>,
    /// The UAV.
    pub uav: String,
}

/// A defect merged into another.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct DefectMerge {
    /// The defect merged away.
    pub from: String,
    /// When, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub merged_at: DateTime<Utc>,
    /// Why.
    pub reason: String,
    /// The report that bridged both, when a report did.
    pub report_id: Option<String>,
}

/// One status change of a defect's audit trail.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct StatusHistoryEntry {
    /// When, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub at: DateTime<Utc>,
    /// Who (the person named, and the token).
    pub by: String,
    /// Free text.
    pub comment: Option<String>,
    /// The status before.
    pub from: String,
    /// The report that reopened it, for a reopening.
    pub report_id: Option<String>,
    /// The status after.
    pub to: String,
    /// The token used.
    pub token_id: Option<String>,
}

/// A site in the list.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct SiteItem {
    /// Its name.
    pub name: String,
    /// Open defects (open, acknowledged or dispatched; not `transient`).
    pub open_defects: i64,
    /// Open defects of CoA 3.
    pub open_safety_defects: i64,
    /// Reports consolidated.
    pub reports: i64,
    /// The site.
    pub site_id: String,
    /// Its overview's path.
    pub url: String,
}

/// A site's consolidation and grading settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct SiteSettings {
    /// The capture-condition limits its flights are graded by (docs/SEVERITY.md).
    pub capture_limits: crate::severity::CaptureLimits,
    /// ΔT from which a thermal class is CoA 2, K.
    pub coa2_delta_t_k: f64,
    /// ΔT from which a thermal class is CoA 3, K.
    pub coa3_delta_t_k: f64,
    /// `plain` or `module_aware` (how sightings link).
    pub consolidation: String,
    /// DBSCAN radius, m.
    pub eps_m: f64,
    /// DBSCAN minimum neighbourhood.
    pub min_pts: i64,
    /// Rated power of one module, W.
    pub module_power_w: f64,
    /// Position error assumed where a report states none, m per axis.
    pub pos_sigma_m: f64,
    /// `statistical` or `none` (whether a cluster is split into the defects it holds).
    pub split: String,
    /// Whether the split also weighs which report listed which sighting (a report lists one
    /// defect once): new sites, and sites reclustered with the split since it exists.
    pub split_reports: bool,
}

/// One defect as a map draws it (`GET …/map/points`): what the list's row holds, less
/// everything but position, grade, state and ΔT.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectPoint {
    /// Its id.
    pub defect_id: String,
    /// Centroid latitude, degrees.
    pub lat: f64,
    /// Centroid longitude, degrees.
    pub lon: f64,
    /// Class of abnormality, 1–3.
    pub coa: i16,
    /// Canonical class.
    pub class: String,
    /// Evidence state.
    pub evidence_state: String,
    /// Workflow status.
    pub status: String,
    /// ΔT, K.
    pub delta_t_k: Option<f64>,
}

impl DefectPoint {
    /// A point from a row with the columns `defect_id, lat, lon, coa, class,
    /// evidence_state, status, delta_t_k` (both backends select them under these names).
    pub(crate) fn from_row<'r, R: sqlx::Row>(r: &'r R) -> Self
    where
        &'static str: sqlx::ColumnIndex<R>,
        String: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
        f64: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
        i16: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
        Option<f64>: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    {
        DefectPoint {
            defect_id: r.get("defect_id"),
            lat: r.get("lat"),
            lon: r.get("lon"),
            coa: r.get("coa"),
            class: r.get("class"),
            evidence_state: r.get("evidence_state"),
            status: r.get("status"),
            delta_t_k: r.get("delta_t_k"),
        }
    }
}

/// The tiles a site's map is drawn on (the console's `console_basemap_url`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Basemap {
    /// A tile URL template (`{z}`, `{x}`, `{y}`).
    pub url: String,
    /// Its attribution, shown on the map.
    pub attribution: Option<String>,
}

/// One inverter's open defects.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct InverterRollup {
    /// The inverter.
    pub inverter: String,
    /// Its open defects (as `open_defects` counts them).
    pub open: i64,
    /// The same by severity: none, thermal, safety (every one present).
    pub by_severity: BTreeMap<String, i64>,
    /// Σ power-loss fraction of them × the site's rated module power, kW.
    pub affected_kw: f64,
}

/// Every inverter a layout names, in name order (byte order): the order the rollups and the
/// Modbus blocks list them in (docs/SCADA.md).
pub fn layout_inverters(layout: &pvfleet_core::layout::ModuleLayout) -> Vec<String> {
    let names: std::collections::BTreeSet<&str> = layout
        .modules()
        .iter()
        .filter_map(|m| m.hierarchy.inverter.as_deref())
        .collect();
    names.into_iter().map(str::to_string).collect()
}

/// Folds `(inverter, coa, count, Σ power-loss fraction)` rows into one rollup per inverter:
/// every one of `inverters` (the layout's, [`layout_inverters`]) listed, 0 when it has no
/// open defect, in name order.
pub fn inverter_rollups(
    inverters: &[String],
    rows: Vec<(String, i16, i64, f64)>,
    module_power_w: f64,
) -> Vec<InverterRollup> {
    let empty = |inverter: String| InverterRollup {
        inverter,
        open: 0,
        by_severity: ["none", "thermal", "safety"]
            .iter()
            .map(|s| (s.to_string(), 0))
            .collect(),
        affected_kw: 0.0,
    };
    let mut by: BTreeMap<String, InverterRollup> = inverters
        .iter()
        .map(|i| (i.clone(), empty(i.clone())))
        .collect();
    for (inverter, coa, n, loss) in rows {
        let r = by
            .entry(inverter.clone())
            .or_insert_with(|| empty(inverter));
        r.open += n;
        *r.by_severity
            .entry(severity_name(coa).to_string())
            .or_default() += n;
        r.affected_kw += loss * module_power_w / 1000.0;
    }
    by.into_values()
        .map(|mut r| {
            r.affected_kw = round_to(r.affected_kw, 3);
            r
        })
        .collect()
}

/// The inverters of `rollups` with one or more open defects, and how many.
pub fn open_by_inverter(rollups: &[InverterRollup]) -> BTreeMap<String, i64> {
    rollups
        .iter()
        .filter(|r| r.open > 0)
        .map(|r| (r.inverter.clone(), r.open))
        .collect()
}

/// A site's overview.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct SiteDetail {
    /// The tiles its map is drawn on, when the service is configured with some.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub basemap: Option<Basemap>,
    /// Live defects by status.
    pub by_status: BTreeMap<String, i64>,
    /// When it was created, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub created_at: DateTime<Utc>,
    /// Live defects.
    pub defects: i64,
    /// Σ power-loss fraction of open defects × rated module power, kW.
    pub estimated_affected_kw: f64,
    /// Flights flown.
    pub flights: i64,
    /// Flights with a report in the last 30 days.
    pub flights_last_30_days: i64,
    /// The last alarm-journal sequence number.
    pub last_alarm_seq: i64,
    /// The last report's time, RFC 3339.
    #[serde(serialize_with = "rfc3339_opt")]
    #[schema(value_type = Option<String>)]
    pub last_report_at: Option<DateTime<Utc>>,
    /// Modules of its layout.
    pub modules: i64,
    /// Its name.
    pub name: String,
    /// Sightings stored.
    pub observations: i64,
    /// Open defects per inverter of the layout's electrical hierarchy (docs/LAYOUT.md): every
    /// inverter of the layout, in name order, those without open defects too; empty without
    /// a hierarchy.
    pub open_by_inverter: Vec<InverterRollup>,
    /// Defects in an open status (open, acknowledged, dispatched) by evidence state,
    /// `transient` included: what "open" leaves out, and why.
    pub open_by_evidence: BTreeMap<String, i64>,
    /// Open defects by class.
    pub open_by_class: BTreeMap<String, i64>,
    /// Open defects by severity (none, thermal, safety).
    pub open_by_severity: BTreeMap<String, i64>,
    /// Open defects.
    pub open_defects: i64,
    /// Reports consolidated.
    pub reports: i64,
    /// Its settings.
    pub settings: SiteSettings,
    /// The site.
    pub site_id: String,
    /// UAVs registered.
    pub uavs: i64,
}

/// The ground a flight's reports covered.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct FlightCoverage {
    /// `[min_lon, min_lat, max_lon, max_lat]` of its detections.
    pub bbox: [f64; 4],
    /// The box's area, m².
    pub bbox_area_m2: f64,
}

/// A flight.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Flight {
    /// Where its detections lie; null before any.
    pub coverage: Option<FlightCoverage>,
    /// Distinct defects it saw.
    pub defects: i64,
    /// Detections reported.
    pub detections: i64,
    /// Its first report, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub first_report_at: DateTime<Utc>,
    /// The flight.
    pub flight_id: String,
    /// Its last report, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub last_report_at: DateTime<Utc>,
    /// Reports sent.
    pub reports: i64,
    /// The UAV.
    pub uav: String,
    /// Its capture conditions; null while nothing was measured or posted.
    pub conditions: Option<FlightConditions>,
    /// The inspection it belongs to, if any.
    pub inspection_id: Option<String>,
    /// Its grade under the site's limits (IEC TS 62446-3, docs/SEVERITY.md): valid,
    /// marginal, invalid or unknown.
    pub validity: &'static str,
    /// Why it is not `valid`: each limit crossed or approached, worst first.
    pub validity_reasons: Vec<String>,
}

/// An inspection as stored: a named group of a site's flights.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectionRow {
    /// Its id.
    pub inspection_id: String,
    /// Its name.
    pub name: String,
    /// When it was made.
    pub created_at: DateTime<Utc>,
    /// What made it: `report <uav>/<report_id>` or `token <id>`.
    pub created_by: String,
}

/// A live defect as one inspection's flights saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectionSighting {
    /// The defect.
    pub defect_id: String,
    /// Its class, as stored.
    pub class: String,
    /// Its centroid.
    pub centroid: LatLon,
    /// The inspection.
    pub inspection_id: String,
    /// The highest ΔT of its sightings in that inspection, K.
    pub delta_t_k: Option<f64>,
    /// Its sightings in that inspection.
    pub sightings: i64,
    /// Its evidence state now.
    pub evidence_state: String,
    /// Its capture validity now.
    pub capture_validity: String,
    /// The share of a module's power its class costs.
    pub power_loss_fraction: f64,
}

/// What grouping flights into an inspection did.
#[derive(Debug, Clone, PartialEq)]
pub enum Grouped {
    /// Stored: whether the inspection was new, and the flights that left another
    /// inspection for it (`(uav, flight, from)`).
    Done {
        /// The inspection did not exist before.
        created: bool,
        /// Flights moved from another inspection.
        moved: Vec<(String, String, String)>,
    },
    /// Nothing stored: these flights (indices into the request) do not exist.
    MissingFlights(Vec<usize>),
}

/// A flight's capture conditions in its answer.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct FlightConditions {
    /// What the grade reads: the reports' measurements with the posted quantities in place,
    /// as ranges (`irradiance_min_w_m2`, `irradiance_max_w_m2`, `ambient_min_c`,
    /// `ambient_max_c`, `wind_max_m_s`, `cloud_max_okta`, `module_temp_max_c`).
    #[schema(value_type = Object)]
    pub effective: Value,
    /// What its reports and detections measured, gathered (same members); null when none did.
    #[schema(value_type = Option<Object>)]
    pub reported: Option<Value>,
    /// An operator's measurement (`POST …/flights/{flight_id}/conditions`), as posted.
    #[schema(value_type = Option<Object>)]
    pub posted: Option<Value>,
    /// When it was posted, RFC 3339.
    #[serde(serialize_with = "rfc3339_opt")]
    #[schema(value_type = Option<String>)]
    pub posted_at: Option<DateTime<Utc>>,
    /// Who posted it.
    pub posted_by: Option<String>,
}

impl FlightConditionsRow {
    /// The flight answer's `conditions`, `validity` and `validity_reasons` under `limits`.
    pub fn answer(
        &self,
        limits: &pvfleet_core::validity::ValidityLimits,
    ) -> (Option<FlightConditions>, &'static str, Vec<String>) {
        let a = self.assess(limits);
        let conditions = self.effective().map(|e| FlightConditions {
            effective: serde_json::to_value(e).expect("a conditions range serialises"),
            reported: self
                .reported
                .as_ref()
                .map(|r| serde_json::to_value(r).expect("a conditions range serialises")),
            posted: self
                .posted
                .as_ref()
                .map(|p| serde_json::to_value(p).expect("conditions serialise")),
            posted_at: self.posted_at,
            posted_by: self.posted_by.clone(),
        });
        (conditions, a.validity.name(), a.reasons)
    }
}

/// A UAV of a site.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Uav {
    /// Detections reported.
    pub detections: i64,
    /// Flights flown.
    pub flights: i64,
    /// Its last report's arrival, RFC 3339.
    #[serde(serialize_with = "rfc3339_opt")]
    #[schema(value_type = Option<String>)]
    pub last_report_at: Option<DateTime<Utc>>,
    /// The model, as registered.
    pub model: Option<String>,
    /// When it was registered, RFC 3339.
    #[serde(serialize_with = "rfc3339")]
    #[schema(value_type = String)]
    pub registered_at: DateTime<Utc>,
    /// Reports sent.
    pub reports: i64,
    /// The UAV.
    pub uav: String,
}

/// Round to `digits` decimals, as the PostGIS store's `round(…::numeric, digits)`.
pub(crate) fn round_to(x: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (x * k).round() / k
}

/// A site's list item (its overview's path from its id).
pub(crate) fn site_item(
    site_id: String,
    name: String,
    reports: i64,
    open_defects: i64,
    open_safety_defects: i64,
) -> SiteItem {
    SiteItem {
        url: format!("/api/v1/sites/{site_id}"),
        name,
        open_defects,
        open_safety_defects,
        reports,
        site_id,
    }
}

/// How many defects of a site are open (open, acknowledged or dispatched) with one CoA and
/// one evidence state (`transient` included): the `/metrics` gauge's rows.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenDefectCount {
    /// The site.
    pub site_id: String,
    /// The class of abnormality, 1–3.
    pub coa: i16,
    /// confirmed, probable, unconfirmed or transient.
    pub evidence_state: String,
    /// How many.
    pub count: i64,
}

/// The SQL of [`OpenDefectCount`]s, the same in both backends: from the defect counts kept
/// with the defects ([`DefectCounts`]), not a scan of every defect of every site per scrape.
pub(crate) const OPEN_DEFECT_COUNTS_SQL: &str =
    "SELECT c.site_id, c.coa, c.evidence_state, CAST(sum(c.n) AS BIGINT) AS n
     FROM defect_counts c
     WHERE c.status IN ('open', 'acknowledged', 'dispatched')
     GROUP BY c.site_id, c.coa, c.evidence_state
     HAVING sum(c.n) <> 0
     ORDER BY c.site_id, c.coa, c.evidence_state";

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Serialize)]
    struct At {
        #[serde(serialize_with = "rfc3339")]
        at: DateTime<Utc>,
        #[serde(serialize_with = "rfc3339_opt")]
        maybe: Option<DateTime<Utc>>,
    }

    #[test]
    fn times_are_written_as_rfc3339_with_an_offset_and_the_digits_they_need() {
        let t = |s: &str| DateTime::parse_from_rfc3339(s).unwrap().with_timezone(&Utc);
        let json = |at: &At| serde_json::to_value(at).unwrap();
        assert_eq!(
            json(&At {
                at: t("2026-12-13T10:00:00.123456Z"),
                maybe: None
            }),
            json!({"at": "2026-12-13T10:00:00.123456+00:00", "maybe": null})
        );
        assert_eq!(
            json(&At {
                at: t("2026-12-13T10:00:00Z"),
                maybe: Some(t("2026-12-13T10:00:00.5Z"))
            }),
            json!({"at": "2026-12-13T10:00:00+00:00", "maybe": "2026-12-13T10:00:00.500+00:00"})
        );
    }

    #[test]
    fn every_coa_has_the_taxonomy_s_severity_name() {
        for c in [
            ClassOfAbnormality::NoAbnormality,
            ClassOfAbnormality::ThermalAbnormality,
            ClassOfAbnormality::SafetyRelevant,
        ] {
            assert_eq!(severity_name(u8::from(c) as i16), c.severity());
        }
        // Outside 1–3 (the schema refuses it): the worst, never a panic.
        assert_eq!(severity_name(0), "safety");
        assert_eq!(severity_name(-7), "safety");
    }
}

/// One group of a site's defects as the defect counts keep them (`defect_counts`, kept by
/// triggers on `defects` in the same transaction; migrations 0020 / SQLite 0012): live
/// defects of one class, CoA, status, evidence state and capture validity, their summed
/// power loss, and when a defect of the group (live or merged away) last changed.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectCountRow {
    /// Defect class.
    pub class: String,
    /// Class of abnormality, 1–3.
    pub coa: i16,
    /// Workflow status.
    pub status: String,
    /// Evidence state.
    pub evidence_state: String,
    /// Capture validity `invalid`.
    pub invalid: bool,
    /// Live defects.
    pub n: i64,
    /// Σ power-loss fraction of the live defects.
    pub loss: f64,
}

/// What a store reads beside a site's counts for its SCADA summary.
#[derive(Debug, Clone, Copy)]
pub struct SummaryReads {
    /// The site's alarm journal sequence.
    pub last_seq: i64,
    /// The hottest open defect's peak, °C.
    pub highest_temp_c: Option<f64>,
    /// The largest open ΔT, K.
    pub highest_delta_t_k: Option<f64>,
    /// When the counts last changed.
    pub last_update: Option<DateTime<Utc>>,
    /// The store's clock, Unix seconds.
    pub heartbeat: i64,
}

impl ScadaSummary {
    /// The summary of `site_id` from its defect counts, its inverters' rollups, its module
    /// power and what the store read beside them: one builder for both stores.
    pub fn from_counts(
        site_id: &str,
        counts: &DefectCounts,
        inverters: Vec<InverterRollup>,
        power_w: f64,
        reads: SummaryReads,
    ) -> ScadaSummary {
        ScadaSummary {
            open_by_inverter: open_by_inverter(&inverters),
            inverters,
            open_seen_only_in_invalid_flights: counts.open_invalid(),
            site_id: site_id.to_string(),
            last_seq: reads.last_seq,
            open_alarms: counts.open_total(),
            open_none: counts.open_of_coa(1),
            open_thermal: counts.open_of_coa(2),
            open_safety: counts.open_of_coa(3),
            open_by_class: counts.open_by_class(),
            highest_temp_c: reads.highest_temp_c,
            highest_delta_t_k: reads.highest_delta_t_k,
            affected_kw: round_to(counts.open_loss() * power_w / 1000.0, 3),
            by_evidence: counts.by_evidence(),
            last_update: reads.last_update,
            heartbeat: reads.heartbeat,
        }
    }
}

/// A site's defect figures from its counts: the SCADA summary and the site overview read
/// these instead of scanning the site's defects (a poller asks every few seconds, and a
/// site holds hundreds of thousands of defects). One reading for both stores.
#[derive(Debug, Clone, Default)]
pub struct DefectCounts(pub Vec<DefectCountRow>);

impl DefectCounts {
    /// Whether a group needs work: not closed by an operator and not `transient` (the
    /// stores' `OPEN`).
    fn open(r: &DefectCountRow) -> bool {
        Self::open_status(r) && r.evidence_state != "transient"
    }

    fn open_status(r: &DefectCountRow) -> bool {
        matches!(r.status.as_str(), "open" | "acknowledged" | "dispatched")
    }

    fn sum(&self, keep: impl Fn(&DefectCountRow) -> bool) -> i64 {
        self.0.iter().filter(|r| keep(r)).map(|r| r.n).sum()
    }

    /// Counts by `key` of the groups `keep` keeps, keys with none left out.
    fn by(
        &self,
        keep: impl Fn(&DefectCountRow) -> bool,
        key: impl Fn(&DefectCountRow) -> String,
    ) -> BTreeMap<String, i64> {
        let mut out = BTreeMap::new();
        for r in self.0.iter().filter(|r| keep(r)) {
            *out.entry(key(r)).or_insert(0) += r.n;
        }
        out.retain(|_, n| *n != 0);
        out
    }

    /// Live defects.
    pub fn live(&self) -> i64 {
        self.sum(|_| true)
    }

    /// Open defects.
    pub fn open_total(&self) -> i64 {
        self.sum(Self::open)
    }

    /// Open defects of one CoA.
    pub fn open_of_coa(&self, coa: i16) -> i64 {
        self.sum(|r| Self::open(r) && r.coa == coa)
    }

    /// Open defects seen only in flights out of the capture limits.
    pub fn open_invalid(&self) -> i64 {
        self.sum(|r| Self::open(r) && r.invalid)
    }

    /// Σ power-loss fraction of the open defects.
    pub fn open_loss(&self) -> f64 {
        let s: f64 = self
            .0
            .iter()
            .filter(|r| Self::open(r))
            .map(|r| r.loss)
            .sum();
        // Kept by adding and subtracting: a group emptied can hold a rounding residue.
        if s.abs() < 1e-9 {
            0.0
        } else {
            s
        }
    }

    /// Open defects by class.
    pub fn open_by_class(&self) -> BTreeMap<String, i64> {
        self.by(Self::open, |r| r.class.clone())
    }

    /// Open defects by severity name.
    pub fn open_by_severity(&self) -> BTreeMap<String, i64> {
        self.by(Self::open, |r| severity_name(r.coa).to_string())
    }

    /// Live defects by status.
    pub fn by_status(&self) -> BTreeMap<String, i64> {
        self.by(|_| true, |r| r.status.clone())
    }

    /// Live defects by evidence state, every state present.
    pub fn by_evidence(&self) -> BTreeMap<String, i64> {
        evidence_counts(self.by(|_| true, |r| r.evidence_state.clone()).into_iter())
    }

    /// Defects of an open status (transient ones included) by evidence state.
    pub fn open_status_by_evidence(&self) -> BTreeMap<String, i64> {
        self.by(Self::open_status, |r| r.evidence_state.clone())
    }
}

impl DefectCounts {
    /// The counts as both stores' queries return them: a JSON array of
    /// `[class, coa, status, evidence_state, invalid, n, loss]` (invalid as a boolean or
    /// 0/1).
    pub fn from_json(v: &Value) -> DefectCounts {
        let row = |r: &Value| -> Option<DefectCountRow> {
            let a = r.as_array()?;
            let text = |i: usize| a.get(i)?.as_str().map(str::to_string);
            let invalid = a.get(4)?;
            Some(DefectCountRow {
                class: text(0)?,
                coa: i16::try_from(a.get(1)?.as_i64()?).ok()?,
                status: text(2)?,
                evidence_state: text(3)?,
                invalid: invalid.as_bool().or(invalid.as_i64().map(|i| i != 0))?,
                n: a.get(5)?
                    .as_i64()
                    .or(a.get(5)?.as_f64().map(|f| f as i64))?,
                loss: a.get(6)?.as_f64()?,
            })
        };
        DefectCounts(v.as_array().into_iter().flatten().filter_map(row).collect())
    }
}
