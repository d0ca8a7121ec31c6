//! The SQL of serving defects: the filtered, sorted, cursor-paged list (also the source of
//! every export), a defect's detail, and the operator workflow's status changes.

use super::{Doing, StoreError};
use chrono::{DateTime, Utc};
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::journal::{EventDetail, Grade, JournalEvent, JournalKind};
use pvfleet_core::merge::{media_from_value, DefectSummary};
use pvfleet_core::taxonomy::{ClassOfAbnormality, DefectClass};
use serde_json::{json, Value};
use sqlx::postgres::PgRow;
use sqlx::{PgPool, Postgres, QueryBuilder, Row};
use std::collections::BTreeMap;

/// A defect's JSON as the API serves it (list items, detail, SCADA joins).
pub const DEFECT_JSON: &str = "jsonb_build_object(
    'defect_id', d.defect_id, 'site_id', d.site_id, 'class', d.class, 'label', d.label,
    'class_histogram', d.class_histogram,
    'severity', CASE d.coa WHEN 1 THEN 'none' WHEN 2 THEN 'thermal' ELSE 'safety' END, 'coa', d.coa,
    'conf_max', d.conf_max, 'conf_mean', d.conf_mean, 'temp_peak_c', d.temp_peak_c, 'delta_t_k', d.delta_t_k,
    'centroid_wgs84', jsonb_build_array(ST_Y(d.centroid::geometry), ST_X(d.centroid::geometry)),
    'area_m2', d.area_m2, 'power_loss_fraction', d.power_loss_fraction,
    'observations', d.observation_count, 'flights', d.flight_count, 'uavs', d.uav_count,
    'first_seen', d.first_seen, 'last_seen', d.last_seen, 'status', d.status, 'media', d.media,
    'evidence', jsonb_build_object('state', d.evidence_state, 'p_real', d.p_real,
        'flights_seen', d.flight_count, 'flights_covering', GREATEST(d.flights_covering, d.flight_count)),
    'updated_at', d.updated_at)";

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

    /// The SQL of the sort values before the id, with their types. Missing temperatures
    /// and ΔT sort as -1e300, below every valid value (and finite, so a cursor holds it).
    pub(crate) fn columns(self) -> &'static [(&'static str, KeyType)] {
        match self {
            SortKey::LastSeen => &[("d.last_seen", KeyType::Time)],
            SortKey::FirstSeen => &[("d.first_seen", KeyType::Time)],
            SortKey::TempPeak => &[("COALESCE(d.temp_peak_c, -1e300)", KeyType::Num)],
            SortKey::DeltaT => &[("COALESCE(d.delta_t_k, -1e300)", KeyType::Num)],
            SortKey::ConfMax => &[("d.conf_max", KeyType::Num)],
            SortKey::Severity => &[
                ("d.coa::float8", KeyType::Num),
                ("d.last_seen", KeyType::Time),
            ],
            SortKey::Id => &[],
        }
    }
}

impl SortKey {
    /// [`SortKey::columns`] in SQLite's terms (times are integer microseconds there).
    pub(crate) fn sqlite_columns(self) -> &'static [(&'static str, KeyType)] {
        match self {
            SortKey::Severity => &[
                ("CAST(d.coa AS REAL)", KeyType::Num),
                ("d.last_seen", KeyType::Time),
            ],
            other => other.columns(),
        }
    }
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
        let cols = sort.columns();
        if raw.len() != cols.len() {
            return None;
        }
        let mut values = Vec::with_capacity(raw.len());
        for (v, (_, ty)) in raw.iter().zip(cols) {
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

impl Default for DefectQuery {
    fn default() -> Self {
        DefectQuery {
            bbox: None,
            classes: vec![],
            coas: vec![],
            statuses: vec![],
            evidence: vec![],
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

/// Builds the list's SQL: `select` columns, then the filters, order and limit.
fn build(site_id: &str, q: &DefectQuery, select: &str) -> QueryBuilder<Postgres> {
    let mut b = QueryBuilder::new("SELECT ");
    b.push(select);
    for (col, _) in q.sort.columns() {
        b.push(", ").push(col);
    }
    b.push(" FROM defects d WHERE d.site_id = ");
    b.push_bind(site_id);
    b.push(" AND d.merged_into IS NULL");
    if let Some([w, s, e, n]) = q.bbox {
        b.push(" AND ST_Y(d.centroid::geometry) BETWEEN ")
            .push_bind(s)
            .push(" AND ")
            .push_bind(n);
        if w <= e {
            // The geography GiST index narrows first; the exact test follows.
            b.push(" AND d.centroid && ST_MakeEnvelope(")
                .push_bind(w)
                .push(", ")
                .push_bind(s)
                .push(", ")
                .push_bind(e)
                .push(", ")
                .push_bind(n)
                .push(", 4326)::geography");
            b.push(" AND ST_X(d.centroid::geometry) BETWEEN ")
                .push_bind(w)
                .push(" AND ")
                .push_bind(e);
        } else {
            b.push(" AND (ST_X(d.centroid::geometry) >= ")
                .push_bind(w)
                .push(" OR ST_X(d.centroid::geometry) <= ")
                .push_bind(e)
                .push(")");
        }
    }
    if !q.classes.is_empty() {
        let names: Vec<&str> = q.classes.iter().map(|c| c.name()).collect();
        b.push(" AND d.class = ANY(").push_bind(names).push(")");
    }
    if !q.coas.is_empty() {
        let coas: Vec<i16> = q.coas.iter().map(|c| c.number() as i16).collect();
        b.push(" AND d.coa = ANY(").push_bind(coas).push(")");
    }
    if !q.statuses.is_empty() {
        b.push(" AND d.status = ANY(")
            .push_bind(q.statuses.clone())
            .push(")");
    }
    if !q.evidence.is_empty() {
        let names: Vec<&str> = q.evidence.iter().map(|e| e.name()).collect();
        b.push(" AND d.evidence_state = ANY(")
            .push_bind(names)
            .push(")");
    }
    if let Some(c) = q.min_conf {
        b.push(" AND d.conf_max >= ").push_bind(c);
    }
    for (col, op, t) in [
        ("d.first_seen", ">=", q.first_seen_after),
        ("d.first_seen", "<=", q.first_seen_before),
        ("d.last_seen", ">=", q.last_seen_after),
        ("d.last_seen", "<=", q.last_seen_before),
    ] {
        if let Some(t) = t {
            b.push(format!(" AND {col} {op} ")).push_bind(t);
        }
    }
    if let Some(f) = &q.flight {
        // Through the flight's reports: no index on observations.flight_id to pay at ingest.
        b.push(
            " AND d.defect_id IN (SELECT o.defect_id FROM reports r JOIN observations o
              ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
              WHERE r.site_id = ",
        )
        .push_bind(site_id)
        .push(" AND r.flight_id = ")
        .push_bind(f.as_str())
        .push(")");
    }
    if let Some(u) = &q.uav {
        b.push(" AND d.defect_id IN (SELECT o.defect_id FROM observations o WHERE o.site_id = ")
            .push_bind(site_id)
            .push(" AND o.uav_id = ")
            .push_bind(u.as_str())
            .push(")");
    }
    let cols = q.sort.columns();
    if let Some(c) = &q.after {
        // Row comparison: everything strictly after the cursor in this order.
        b.push(" AND (");
        for (col, _) in cols {
            b.push(col).push(", ");
        }
        b.push("d.defect_id) ")
            .push(if q.desc { "<" } else { ">" })
            .push(" (");
        for v in &c.values {
            match v {
                KeyValue::Time(t) => b.push_bind(*t),
                KeyValue::Num(x) => b.push_bind(*x),
            };
            b.push(", ");
        }
        b.push_bind(c.defect_id.as_str()).push(")");
    }
    let dir = if q.desc { " DESC" } else { " ASC" };
    b.push(" ORDER BY ");
    for (col, _) in cols {
        b.push(col).push(dir).push(", ");
    }
    b.push("d.defect_id").push(dir);
    if let Some(n) = q.limit {
        b.push(" LIMIT ").push_bind(n);
    }
    b
}

fn key_values(row: &PgRow, sort: SortKey, first: usize) -> Vec<KeyValue> {
    sort.columns()
        .iter()
        .enumerate()
        .map(|(i, (_, ty))| match ty {
            KeyType::Time => KeyValue::Time(row.get(first + i)),
            KeyType::Num => KeyValue::Num(row.get(first + i)),
        })
        .collect()
}

/// One page of the list.
#[derive(Debug)]
pub struct DefectPage {
    /// The defects as JSON.
    pub defects: Vec<Value>,
    /// The cursor of the next page, when there is one.
    pub next: Option<Cursor>,
}

/// A page of a site's live defects (merged ones excluded).
pub async fn list(pool: &PgPool, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError> {
    let select = format!("{DEFECT_JSON}, d.defect_id");
    let mut b = build(site_id, &probe_query(q), &select);
    let rows = b.build().fetch_all(pool).await.doing("listing defects")?;
    Ok(page_of(q, &rows, |row| {
        (
            row.get::<Value, _>(0),
            key_values(row, q.sort, 2),
            row.get(1),
        )
    }))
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
    read: impl Fn(&R) -> (Value, Vec<KeyValue>, String),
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

/// The columns [`summary_from_row`] reads, in its order.
const SUMMARY_COLUMNS: &str = "d.defect_id, d.class, d.label, d.class_histogram, d.conf_max, d.conf_mean, d.temp_peak_c,
    d.delta_t_k, ST_Y(d.centroid::geometry), ST_X(d.centroid::geometry), ST_AsBinary(d.polygon), d.area_m2,
    d.observation_count, d.flight_count, d.uav_count, d.first_seen, d.last_seen, d.coa, d.power_loss_fraction,
    d.media, d.status, d.site_id, d.evidence_state, d.p_real, GREATEST(d.flights_covering, d.flight_count)";

/// A row of [`summary_query`] as a defect summary, with `status` and `site_id` attributes.
pub fn summary_from_row(r: &PgRow) -> DefectSummary {
    // Typed decoding (not through serde_json::Value): the exports read 100,000s of rows.
    let hist: sqlx::types::Json<BTreeMap<String, u32>> = r.get(3);
    let class_histogram: BTreeMap<DefectClass, u32> = hist
        .0
        .into_iter()
        .map(|(k, v)| (DefectClass::from_label(&k), v))
        .collect();
    let class: String = r.get(1);
    let coa: i16 = r.get(17);
    let media: Option<Value> = r.get(19);
    let wkb: &[u8] = r.get(10);
    let status: String = r.get(20);
    let site: String = r.get(21);
    let count = |i: usize| r.get::<i32, _>(i).max(0) as u32;
    let evidence_state: String = r.get(22);
    let p_real: Option<f64> = r.get(23);
    DefectSummary {
        id: r.get(0),
        class: DefectClass::from_label(&class),
        label: r.get(2),
        class_histogram,
        conf_max: r.get(4),
        conf_mean: r.get(5),
        temp_peak_c: r.get(6),
        delta_t_k: r.get(7),
        centroid: LatLon::new(r.get(8), r.get(9)),
        polygon: super::reports::parse_polygon_wkb(wkb).unwrap_or_default(),
        area_m2: r.get(11),
        observation_count: count(12),
        flight_count: count(13),
        uav_count: count(14),
        first_seen: r.get(15),
        last_seen: r.get(16),
        coa: ClassOfAbnormality::try_from(coa as u8)
            .unwrap_or(ClassOfAbnormality::ThermalAbnormality),
        power_loss_fraction: r.get(18),
        media: media.map(media_from_value),
        frames: Default::default(),
        attributes: evidence_attributes(status, site, evidence_state, p_real, count(13), count(24)),
    }
}

/// The attributes the exports write after a summary's own fields: the workflow status, the
/// site, and the evidence flattened (`evidence_state`, `p_real`, `flights_seen`,
/// `flights_covering`), as flat formats carry it.
pub fn evidence_attributes(
    status: String,
    site: String,
    evidence_state: String,
    p_real: Option<f64>,
    flights_seen: u32,
    flights_covering: u32,
) -> BTreeMap<String, Value> {
    BTreeMap::from([
        ("status".to_string(), json!(status)),
        ("site_id".to_string(), json!(site)),
        ("evidence_state".to_string(), json!(evidence_state)),
        ("p_real".to_string(), json!(p_real)),
        ("flights_seen".to_string(), json!(flights_seen)),
        ("flights_covering".to_string(), json!(flights_covering)),
    ])
}

/// The query of every defect the query selects, as [`summary_from_row`] reads them:
/// exports run it with `fetch`, so rows stream in constant memory however many defects a
/// site has.
pub fn summary_query(site_id: &str, q: &DefectQuery) -> QueryBuilder<Postgres> {
    build(site_id, q, SUMMARY_COLUMNS)
}

/// The sites holding a defect of this id, in site order.
pub async fn sites_of(pool: &PgPool, defect_id: &str) -> Result<Vec<String>, StoreError> {
    sqlx::query_scalar("SELECT site_id FROM defects WHERE defect_id = $1 ORDER BY site_id")
        .bind(defect_id)
        .fetch_all(pool)
        .await
        .doing("finding a defect's site")
}

/// What a status change did.
#[derive(Debug)]
pub enum StatusOutcome {
    /// Changed: the defect's new state.
    Changed(Value),
    /// Already in that status: nothing written.
    Unchanged(Value),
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

/// One entry of a defect's audit trail.
struct AuditEntry<'a> {
    from: &'a str,
    to: &'a str,
    actor: &'a str,
    token_id: Option<&'a str>,
    comment: Option<&'a str>,
    report_id: Option<&'a str>,
}

/// Appends a status change to a defect's audit trail.
async fn log_change(
    tx: &mut sqlx::PgConnection,
    site_id: &str,
    defect_id: &str,
    e: AuditEntry<'_>,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO defect_status_changes (site_id, defect_id, change_seq, actor, token_id, from_status, to_status, comment, report_id)
         SELECT $1, $2, COALESCE(max(change_seq), 0) + 1, $3, $4, $5, $6, $7, $8
         FROM defect_status_changes WHERE site_id = $1 AND defect_id = $2",
    )
    .bind(site_id)
    .bind(defect_id)
    .bind(e.actor)
    .bind(e.token_id)
    .bind(e.from)
    .bind(e.to)
    .bind(e.comment)
    .bind(e.report_id)
    .execute(&mut *tx)
    .await
    .doing("recording the status change")?;
    Ok(())
}

/// Moves a defect to `to` if `allowed(from, to)` (and it is in `expected` when given), with
/// its audit entry and journal event, in one transaction that holds the defect's row.
pub async fn change_status(
    pool: &PgPool,
    c: &super::StatusChange<'_>,
) -> Result<StatusOutcome, StoreError> {
    let super::StatusChange {
        site_id,
        defect_id,
        to,
        expected,
        comment,
        actor,
        token_id,
        allowed,
    } = *c;
    let mut tx = pool.begin().await.doing("starting the status change")?;
    let row = sqlx::query(
        "SELECT status, merged_into, class, coa, temp_peak_c FROM defects WHERE site_id = $1 AND defect_id = $2 FOR UPDATE",
    )
    .bind(site_id)
    .bind(defect_id)
    .fetch_optional(&mut *tx)
    .await
    .doing("reading the defect")?
    .ok_or_else(|| StoreError::NotFound(format!("no defect {defect_id:?}")))?;
    let from: String = row.get(0);
    if let Some(survivor) = row.get::<Option<String>, _>(1) {
        return Ok(StatusOutcome::Merged(survivor));
    }
    if let Some(e) = expected {
        if e != from {
            return Ok(StatusOutcome::Refused(format!(
                "defect {defect_id} is {from}, not {e} as expected: someone changed it first"
            )));
        }
    }
    if !allowed(&from, to) {
        return Ok(StatusOutcome::Refused(format!(
            "a defect that is {from} cannot become {to}; a closed defect (resolved, false_positive) can only be reopened (open)"
        )));
    }
    if from == to {
        let v = state_json(&mut tx, site_id, defect_id).await?;
        return Ok(StatusOutcome::Unchanged(v));
    }
    sqlx::query(
        "UPDATE defects SET status = $3, updated_at = now() WHERE site_id = $1 AND defect_id = $2",
    )
    .bind(site_id)
    .bind(defect_id)
    .bind(to)
    .execute(&mut *tx)
    .await
    .doing("changing the status")?;
    log_change(
        &mut tx,
        site_id,
        defect_id,
        AuditEntry {
            from: &from,
            to,
            actor,
            token_id: Some(token_id),
            comment,
            report_id: None,
        },
    )
    .await?;
    let class: String = row.get(2);
    let coa: i16 = row.get(3);
    let temp: Option<f64> = row.get(4);
    super::reports::journal(
        &mut tx,
        site_id,
        &[status_event(
            defect_id,
            &class,
            coa.into(),
            temp,
            to,
            &from,
            actor,
            comment,
        )],
    )
    .await?;
    let v = state_json(&mut tx, site_id, defect_id).await?;
    tx.commit().await.doing("committing the status change")?;
    Ok(StatusOutcome::Changed(v))
}

pub(crate) fn severity_name(coa: i16) -> &'static str {
    match coa {
        1 => "none",
        2 => "thermal",
        _ => "safety",
    }
}

async fn state_json(
    tx: &mut sqlx::PgConnection,
    site_id: &str,
    defect_id: &str,
) -> Result<Value, StoreError> {
    let q =
        format!("SELECT {DEFECT_JSON} FROM defects d WHERE d.site_id = $1 AND d.defect_id = $2");
    sqlx::query_scalar(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .bind(defect_id)
        .fetch_one(&mut *tx)
        .await
        .doing("reading the defect")
}

/// Reopens the resolved defects among `defect_ids` that a report observed again, with an
/// audit entry each; returns their ids (the caller journals them).
pub async fn reopen_resolved(
    tx: &mut sqlx::PgConnection,
    site_id: &str,
    defect_ids: &[&str],
    report_id: &str,
) -> Result<Vec<String>, StoreError> {
    if defect_ids.is_empty() {
        return Ok(vec![]);
    }
    let reopened: Vec<String> = sqlx::query_scalar(
        "UPDATE defects SET status = 'open', updated_at = now()
         WHERE site_id = $1 AND defect_id = ANY($2) AND status = 'resolved' RETURNING defect_id",
    )
    .bind(site_id)
    .bind(defect_ids)
    .fetch_all(&mut *tx)
    .await
    .doing("reopening resolved defects seen again")?;
    for id in &reopened {
        log_change(
            tx,
            site_id,
            id,
            AuditEntry {
                from: "resolved",
                to: "open",
                actor: "pvfleet",
                token_id: None,
                comment: Some("observed again after it was resolved"),
                report_id: Some(report_id),
            },
        )
        .await?;
    }
    Ok(reopened)
}

/// A defect's audit trail, oldest first.
pub async fn status_history(
    pool: &PgPool,
    site_id: &str,
    defect_id: &str,
) -> Result<Vec<Value>, StoreError> {
    sqlx::query_scalar(
        "SELECT jsonb_build_object('at', at, 'by', actor, 'token_id', token_id, 'from', from_status, 'to', to_status,
                'comment', comment, 'report_id', report_id)
         FROM defect_status_changes WHERE site_id = $1 AND defect_id = $2 ORDER BY change_seq",
    )
    .bind(site_id)
    .bind(defect_id)
    .fetch_all(pool)
    .await
    .doing("reading a defect's status history")
}
