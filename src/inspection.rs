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
    /// By severity: `none`, `thermal`, `safety` (every one present): the CoA of the
    /// highest ΔT among this inspection's own sightings of each defect.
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
    let rings = crate::store::collected(|tx| store.stream_modules(site_id, bounds, tx)).await?;
    Ok(rings
        .iter()
        .filter_map(|r| pvfleet_core::geodesy::polygon_centroid(r))
        .collect())
}

fn all_of<'a>(names: impl IntoIterator<Item = &'a str>) -> BTreeMap<String, i64> {
    names.into_iter().map(|n| (n.to_string(), 0)).collect()
}

/// A defect as one inspection saw it: its highest ΔT among that inspection's sightings and
/// the CoA that ΔT grades to under the site's thresholds (not the defect's grade over all
/// its sightings: an inspection reports what it found).
pub fn graded(
    s: &crate::store::InspectionSighting,
    thresholds: &pvfleet_core::taxonomy::SeverityThresholds,
) -> pvfleet_core::taxonomy::ClassOfAbnormality {
    thresholds.grade(
        pvfleet_core::taxonomy::DefectClass::from_label(&s.class),
        s.delta_t_k,
    )
}

/// The site's severity thresholds.
pub async fn thresholds_of(
    store: &AnyStore,
    site_id: &str,
) -> Result<pvfleet_core::taxonomy::SeverityThresholds, StoreError> {
    let Some(site) = store.site_detail(site_id).await? else {
        return Err(StoreError::NotFound(format!(
            "site {site_id} does not exist"
        )));
    };
    Ok(pvfleet_core::taxonomy::SeverityThresholds {
        coa2_delta_t_k: site.settings.coa2_delta_t_k,
        coa3_delta_t_k: site.settings.coa3_delta_t_k,
    })
}

/// What an inspection amounts to, from its row, the site's flights (those of other
/// inspections are skipped), the site's module centres and its severity thresholds.
pub async fn assess(
    store: &AnyStore,
    site_id: &str,
    row: &InspectionRow,
    site_flights: &[Flight],
    modules: &[LatLon],
    thresholds: &pvfleet_core::taxonomy::SeverityThresholds,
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
    for s in store
        .inspection_sightings(site_id, std::slice::from_ref(&row.inspection_id))
        .await?
    {
        defects.total += 1;
        *defects
            .by_severity
            .entry(graded(&s, thresholds).severity().to_string())
            .or_default() += 1;
        *defects.by_class.entry(s.class).or_default() += 1;
        *defects.by_evidence.entry(s.evidence_state).or_default() += 1;
        *defects
            .by_capture_validity
            .entry(s.capture_validity)
            .or_default() += 1;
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

/// A defect as one side of a comparison saw it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct SeenIn {
    /// Its sightings in that inspection.
    pub sightings: i64,
    /// The highest ΔT of those sightings, K.
    pub delta_t_k: Option<f64>,
    /// The CoA that ΔT grades to under the site's thresholds, 1–3.
    pub coa: u8,
}

/// What became of one defect between two inspections.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ComparedDefect {
    /// The defect.
    pub defect_id: String,
    /// Its canonical class.
    pub class: String,
    /// `[lat, lon]`.
    pub centroid_wgs84: [f64; 2],
    /// new, persisting, worsened, improved, resolved or not_covered.
    pub change: &'static str,
    /// As the earlier inspection saw it; null when it did not.
    pub a: Option<SeenIn>,
    /// As the later inspection saw it; null when it did not.
    pub b: Option<SeenIn>,
    /// Whether the later inspection imaged its place (seen there, or inside its coverage).
    pub covered_in_b: bool,
}

/// Two inspections compared.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Comparison {
    /// The site.
    pub site_id: String,
    /// The earlier inspection.
    pub a: String,
    /// The later inspection.
    pub b: String,
    /// The ΔT step that counts as worse or better, K.
    pub step_k: f64,
    /// Whether transient defects (looked at again, never re-seen) are in it.
    pub include_transient: bool,
    /// Defects by change (every change present).
    pub counts: BTreeMap<String, i64>,
    /// Every defect either inspection saw, by id.
    pub defects: Vec<ComparedDefect>,
}

/// Compares inspection `a` with a later `b`: each live defect either saw (transient ones
/// only with `include_transient`), classified by [`pvfleet_core::compare::classify`] under
/// the site's thresholds. `NotFound` when the site
/// or either inspection does not exist.
pub async fn compare(
    store: &AnyStore,
    site_id: &str,
    a: &str,
    b: &str,
    step_k: f64,
    include_transient: bool,
    thresholds: &pvfleet_core::taxonomy::SeverityThresholds,
) -> Result<Comparison, StoreError> {
    use pvfleet_core::compare::{classify, Change, Seen};
    let known = store.inspections(site_id).await?;
    for id in [a, b] {
        if !known.iter().any(|r| r.inspection_id == id) {
            return Err(StoreError::NotFound(format!(
                "site {site_id} has no inspection {id:?}"
            )));
        }
    }
    let rows = store
        .inspection_sightings(site_id, &[a.to_string(), b.to_string()])
        .await?;
    // One entry per defect: (class, centroid, seen in a, seen in b).
    type Sides = (
        String,
        LatLon,
        Option<(i64, Option<f64>)>,
        Option<(i64, Option<f64>)>,
    );
    let mut by_defect: BTreeMap<String, Sides> = BTreeMap::new();
    for r in rows {
        // Glare and shadows (looked at again, never re-seen) are no defect to follow from
        // one inspection to the next, unless asked for.
        if !include_transient && r.evidence_state == "transient" {
            continue;
        }
        let e = by_defect
            .entry(r.defect_id.clone())
            .or_insert_with(|| (r.class.clone(), r.centroid, None, None));
        let side = Some((r.sightings, r.delta_t_k));
        // Comparing an inspection with itself: both sides are the one inspection.
        if r.inspection_id == a {
            e.2 = side;
        }
        if r.inspection_id == b {
            e.3 = side;
        }
    }
    let centres: Vec<LatLon> = by_defect.values().map(|v| v.1).collect();
    let covered =
        pvfleet_core::inspection::imaged(&centres, &store.inspection_coverage(site_id, b).await?);
    let mut counts = all_of(Change::ALL.iter().map(|c| c.name()));
    let mut defects = Vec::with_capacity(by_defect.len());
    for ((id, (class_name, c, sa, sb)), in_coverage) in by_defect.into_iter().zip(covered) {
        let class = pvfleet_core::taxonomy::DefectClass::from_label(&class_name);
        let seen = |s: Option<(i64, Option<f64>)>| s.map(|(_, dt)| Seen { delta_t_k: dt });
        let covered_in_b = in_coverage || sb.is_some();
        let Some(change) = classify(class, seen(sa), seen(sb), covered_in_b, thresholds, step_k)
        else {
            continue;
        };
        *counts.entry(change.name().to_string()).or_default() += 1;
        let side = |s: Option<(i64, Option<f64>)>| {
            s.map(|(n, dt)| SeenIn {
                sightings: n,
                delta_t_k: dt.map(|t| (t * 1e3).round() / 1e3),
                coa: thresholds.grade(class, dt).number(),
            })
        };
        defects.push(ComparedDefect {
            defect_id: id,
            class: class_name,
            centroid_wgs84: [c.lat_deg, c.lon_deg],
            change: change.name(),
            a: side(sa),
            b: side(sb),
            covered_in_b,
        });
    }
    Ok(Comparison {
        site_id: site_id.to_string(),
        a: a.to_string(),
        b: b.to_string(),
        step_k,
        include_transient,
        counts,
        defects,
    })
}

/// A comparison as CSV: one row per defect (`defect_id,class,lat,lon,change,a_sightings,
/// a_delta_t_k,a_coa,b_sightings,b_delta_t_k,b_coa,covered_in_b`), fields quoted as the
/// defect CSV's are.
pub fn comparison_csv(c: &Comparison) -> String {
    use pvfleet_core::export::csv::field;
    let mut out = String::from(
        "defect_id,class,lat,lon,change,a_sightings,a_delta_t_k,a_coa,b_sightings,b_delta_t_k,b_coa,covered_in_b\r\n",
    );
    let side = |s: &Option<SeenIn>| match s {
        Some(s) => [
            s.sightings.to_string(),
            s.delta_t_k.map(|t| t.to_string()).unwrap_or_default(),
            s.coa.to_string(),
        ],
        None => [String::new(), String::new(), String::new()],
    };
    for d in &c.defects {
        let mut row = vec![
            field(&d.defect_id),
            field(&d.class),
            d.centroid_wgs84[0].to_string(),
            d.centroid_wgs84[1].to_string(),
            d.change.to_string(),
        ];
        row.extend(side(&d.a));
        row.extend(side(&d.b));
        row.push(d.covered_in_b.to_string());
        out.push_str(&row.join(","));
        out.push_str("\r\n");
    }
    out
}
