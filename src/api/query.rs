//! The query strings of the API: the defect filters, sort, limit and cursor read all at once
//! with every bad parameter named (pointer `/name`, the query read as an object), the
//! parameters an endpoint accepts, percent-encoding, and the site check every site-scoped
//! endpoint starts with.

use super::error::ApiError;
use super::schema::FILTER_PARAMS;
use crate::state::AppState;
use crate::store::Store;
use crate::store::{Cursor, DefectQuery, SortKey};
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

pub(crate) fn push(problems: &mut Vec<Problem>, name: &str, kind: ProblemKind, message: String) {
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
            "capture_validity" => {
                for s in list(v) {
                    match pvfleet_core::validity::CaptureValidity::from_name(s) {
                        Some(c) => q.capture.push(c),
                        None => push(
                            &mut problems,
                            name,
                            ProblemKind::OutOfRange,
                            format!(
                                "unknown capture validity {s:?}; valid, marginal, unknown, invalid"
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
            "inverter" | "combiner" | "string" | "table" => {
                let values: Vec<String> = list(v).map(str::to_string).collect();
                if values.is_empty() {
                    push(
                        &mut problems,
                        name,
                        ProblemKind::OutOfRange,
                        "must name at least one, comma-separated".into(),
                    );
                }
                match name {
                    "inverter" => q.inverters.extend(values),
                    "combiner" => q.combiners.extend(values),
                    "string" => q.strings.extend(values),
                    _ => q.tables.extend(values),
                }
            }
            "inspection" if !v.is_empty() => q.inspection = Some(v.clone()),
            "flight" if !v.is_empty() => q.flight = Some(v.clone()),
            "uav" if !v.is_empty() => q.uav = Some(v.clone()),
            "flight" | "uav" | "inspection" => push(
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

/// The query's filters as JSON (echoed by exports' metadata).
pub fn describe(q: &DefectQuery) -> Value {
    json!({
        "bbox": q.bbox, "class": q.classes.iter().map(|c| c.name()).collect::<Vec<_>>(),
        "severity": q.coas.iter().map(|c| c.severity()).collect::<Vec<_>>(),
        "status": q.statuses, "evidence": q.evidence.iter().map(|e| e.name()).collect::<Vec<_>>(),
        "capture_validity": q.capture.iter().map(|v| v.name()).collect::<Vec<_>>(),
        "inverter": q.inverters, "combiner": q.combiners, "string": q.strings, "table": q.tables,
        "min_conf": q.min_conf, "flight": q.flight, "uav": q.uav, "inspection": q.inspection,
    })
}

/// 404 unless the site exists.
pub async fn require_site(state: &AppState, site_id: &str) -> Result<(), ApiError> {
    if state.store.site_exists(site_id).await? {
        Ok(())
    } else {
        Err(ApiError::NotFound(format!("no site {site_id:?}")))
    }
}

/// The value of query parameter `name` among `pairs` (the first when repeated).
pub fn param<'a>(pairs: &'a [(String, String)], name: &str) -> Option<&'a str> {
    pairs
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v.as_str())
}

/// Rejects every query parameter but `allowed`, naming each stray one.
pub fn only_params(raw: Option<&str>, allowed: &[&str]) -> Result<Vec<(String, String)>, ApiError> {
    let pairs = url_pairs(raw.unwrap_or(""));
    let problems: Vec<_> = pairs
        .iter()
        .filter(|(k, _)| !allowed.contains(&k.as_str()))
        .map(|(k, _)| pvfleet_core::report::Problem {
            pointer: format!("/{k}"),
            message: if allowed.is_empty() {
                "unknown parameter; this endpoint takes none".into()
            } else {
                format!(
                    "unknown parameter; this endpoint takes {}",
                    allowed.join(", ")
                )
            },
            kind: ProblemKind::OutOfRange,
        })
        .collect();
    if problems.is_empty() {
        Ok(pairs)
    } else {
        Err(ApiError::InvalidRequest(pvfleet_core::report::Rejection {
            problems,
        }))
    }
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
}
