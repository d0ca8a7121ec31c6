//! Inspections (survey campaigns, docs/INSPECTIONS.md): a named group of a site's flights,
//! made by the first report of a flight that names one (`inspection_id`) or by an operator,
//! and what it amounts to: its period, flights and their capture validity, the share of the
//! site's modules its frames imaged, and the defects it saw by class, CoA, evidence and
//! capture validity.

use crate::store::{AnyStore, Flight, InspectionRow, Store, StoreError};
use chrono::{DateTime, Utc};
use pvfleet_core::evidence::EvidenceState;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::validity::CaptureValidity;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};

/// An inspection and what it amounts to.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Inspection {
    /// Its id.
    pub inspection_id: String,
    /// Its name.
    pub name: String,
    /// The site.
    pub site_id: String,
    /// When it was made, RFC 3339.
    #[serde(serialize_with = "crate::store::rfc3339")]
    #[schema(value_type = String)]
    pub created_at: DateTime<Utc>,
    /// What made it: `report <uav>/<report_id>` or `token <id>`.
    pub created_by: String,
    /// From its first flight's first report to its last flight's last report; null without
    /// flights.
    pub period: Option<Period>,
    /// Its flights.
    pub flights: i64,
    /// Distinct UAVs that flew them.
    pub uavs: i64,
    /// Reports of its flights.
    pub reports: i64,
    /// Detections of its flights.
    pub detections: i64,
    /// The worst capture validity of its flights (an inspection is valid when every flight
    /// is; docs/SEVERITY.md); `unknown` without flights.
    pub validity: &'static str,
    /// Its flights by capture validity (every grade present).
    pub flights_by_validity: BTreeMap<String, i64>,
    /// The share of the site's modules its frames imaged (from the reports'
    /// `coverage_wgs84` and the layout); null when the site has no layout.
    pub coverage: Option<InspectionCoverage>,
    /// The live defects its flights saw.
    pub defects: InspectionDefects,
}

/// An inspection's period.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Period {
    /// Its first report, RFC 3339.
    #[serde(serialize_with = "crate::store::rfc3339")]
    #[schema(value_type = String)]
    pub start: DateTime<Utc>,
    /// Its last report, RFC 3339.
    #[serde(serialize_with = "crate::store::rfc3339")]
    #[schema(value_type = String)]
    pub end: DateTime<Utc>,
}

/// How much of the site an inspection imaged.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct InspectionCoverage {
    /// The site's modules.
    pub modules: i64,
    /// Those whose centre lies inside a coverage polygon of its reports.
    pub modules_imaged: i64,
    /// `modules_imaged / modules`, 0–1 (4 decimals).
    pub share: f64,
    /// Coverage polygons its reports sent (0: the reports stated no coverage, so the share
    /// says nothing).
    pub polygons: i64,
}

/// The live defects an inspection's flights saw, counted.
#[derive(Debug, Clone, PartialEq, Default, Serialize, utoipa::ToSchema)]
pub struct InspectionDefects {
    /// All of them.
    pub total: i64,
    /// By canonical class.
    pub by_class: BTreeMap<String, i64>,
    /// By severity: `none`, `thermal`, `safety` (CoA 1–3; every one present).
    pub by_severity: BTreeMap<String, i64>,
    /// By evidence state (every state present).
    pub by_evidence: BTreeMap<String, i64>,
    /// By capture validity (every grade present).
    pub by_capture_validity: BTreeMap<String, i64>,
}

/// The site's module centres (empty without a layout).
pub async fn module_centres(store: &AnyStore, site_id: &str) -> Result<Vec<LatLon>, StoreError> {
    let Some(bounds) = store.site_extent(site_id).await? else {
        return Ok(Vec::new());
    };
    let (tx, mut rx) = tokio::sync::mpsc::channel(1024);
    let read = store.stream_modules(site_id, bounds, tx);
    let collect = async {
        let mut out = Vec::new();
        while let Some(ring) = rx.recv().await {
            if let Some(c) = pvfleet_core::geodesy::polygon_centroid(&ring) {
                out.push(c);
            }
        }
        out
    };
    let (read, out) = tokio::join!(read, collect);
    read?;
    Ok(out)
}

fn all_of<'a>(names: impl IntoIterator<Item = &'a str>) -> BTreeMap<String, i64> {
    names.into_iter().map(|n| (n.to_string(), 0)).collect()
}

/// What an inspection amounts to, from its row, the site's flights (those of other
/// inspections are skipped) and the site's module centres.
pub async fn assess(
    store: &AnyStore,
    site_id: &str,
    row: &InspectionRow,
    site_flights: &[Flight],
    modules: &[LatLon],
) -> Result<Inspection, StoreError> {
    let flights: Vec<&Flight> = site_flights
        .iter()
        .filter(|f| f.inspection_id.as_deref() == Some(row.inspection_id.as_str()))
        .collect();
    let period = match (
        flights.iter().map(|f| f.first_report_at).min(),
        flights.iter().map(|f| f.last_report_at).max(),
    ) {
        (Some(start), Some(end)) => Some(Period { start, end }),
        _ => None,
    };
    let grades: Vec<CaptureValidity> = flights
        .iter()
        .map(|f| CaptureValidity::from_name(f.validity).unwrap_or(CaptureValidity::Unknown))
        .collect();
    let mut flights_by_validity = all_of(CaptureValidity::ALL.iter().map(|v| v.name()));
    for g in &grades {
        *flights_by_validity.entry(g.name().to_string()).or_default() += 1;
    }
    let coverage = if modules.is_empty() {
        None
    } else {
        let polygons = store
            .inspection_coverage(site_id, &row.inspection_id)
            .await?;
        let hit = pvfleet_core::inspection::imaged(modules, &polygons)
            .into_iter()
            .filter(|b| *b)
            .count() as i64;
        Some(InspectionCoverage {
            modules: modules.len() as i64,
            modules_imaged: hit,
            share: (hit as f64 / modules.len() as f64 * 1e4).round() / 1e4,
            polygons: polygons.len() as i64,
        })
    };
    let mut defects = InspectionDefects {
        by_severity: all_of(["none", "thermal", "safety"]),
        by_evidence: all_of(EvidenceState::ALL.iter().map(|s| s.name())),
        by_capture_validity: all_of(CaptureValidity::ALL.iter().map(|v| v.name())),
        ..Default::default()
    };
    for (class, coa, evidence, capture, n) in store
        .inspection_defects(site_id, &row.inspection_id)
        .await?
    {
        defects.total += n;
        *defects.by_class.entry(class).or_default() += n;
        *defects
            .by_severity
            .entry(crate::store::severity_name(coa).to_string())
            .or_default() += n;
        *defects.by_evidence.entry(evidence).or_default() += n;
        *defects.by_capture_validity.entry(capture).or_default() += n;
    }
    Ok(Inspection {
        inspection_id: row.inspection_id.clone(),
        name: row.name.clone(),
        site_id: site_id.to_string(),
        created_at: row.created_at,
        created_by: row.created_by.clone(),
        period,
        flights: flights.len() as i64,
        uavs: flights
            .iter()
            .map(|f| f.uav.as_str())
            .collect::<BTreeSet<_>>()
            .len() as i64,
        reports: flights.iter().map(|f| f.reports).sum(),
        detections: flights.iter().map(|f| f.detections).sum(),
        // An inspection is as valid as its worst flight.
        validity: grades
            .iter()
            .min()
            .copied()
            .unwrap_or(CaptureValidity::Unknown)
            .name(),
        flights_by_validity,
        coverage,
        defects,
    })
}
