//! Capture validity (IEC TS 62446-3, docs/SEVERITY.md): each flight's conditions gathered as
//! its reports arrive or an operator posts them, graded by the site's limits; each defect's
//! validity the best of the flights that saw it ([`pvfleet_core::validity`]).
//!
//! A defect's flights are in its accumulator, so a defect written by ingest, a recluster or
//! an id upgrade gets its validity with its row ([`defect_validities`]); when a flight's
//! grade changes (a report measures worse conditions, an operator posts a measurement, the
//! site's limits change), the defects that flight saw are re-derived
//! ([`regrade_defects_of`]).

use crate::store::{DefectMarks, FlightConditionsRow, LockedSite, SiteTx, StoreError};
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::merge::{DefectAccumulator, DefectSummary};
use pvfleet_core::report::Report;
use pvfleet_core::validity::{CaptureValidity, ConditionsRange, ValidityLimits};
use std::collections::{BTreeSet, HashMap};

/// A defect's validity from its flights and their grades (ungraded flights are `unknown`).
fn best_of(acc: &DefectAccumulator, grades: &HashMap<u64, CaptureValidity>) -> CaptureValidity {
    CaptureValidity::best(
        acc.flights()
            .iter()
            .map(|f| grades.get(f).copied().unwrap_or(CaptureValidity::Unknown)),
    )
}

/// Each of these defects' marks (in their order): its capture validity
/// ([`defect_validities`]) and the module of `layout` its centroid lies on.
pub async fn defect_marks(
    tx: &mut impl SiteTx,
    site_id: &str,
    defects: &[(&DefectSummary, &DefectAccumulator)],
    layout: Option<&ModuleLayout>,
) -> Result<Vec<DefectMarks>, StoreError> {
    let capture = defect_validities(tx, site_id, defects).await?;
    Ok(defects
        .iter()
        .zip(capture)
        .map(|((s, _), capture)| DefectMarks {
            capture,
            module_idx: layout.and_then(|l| l.locate(s.centroid)).map(|m| m as i32),
        })
        .collect())
}

/// The capture validity of each of these defects (in their order), from the grades of the
/// flights their accumulators hold.
pub async fn defect_validities(
    tx: &mut impl SiteTx,
    site_id: &str,
    defects: &[(&DefectSummary, &DefectAccumulator)],
) -> Result<Vec<CaptureValidity>, StoreError> {
    let accs: Vec<&DefectAccumulator> = defects.iter().map(|(_, a)| *a).collect();
    let grades = grades_of(tx, site_id, &accs).await?;
    Ok(accs.iter().map(|a| best_of(a, &grades)).collect())
}

async fn grades_of(
    tx: &mut impl SiteTx,
    site_id: &str,
    accs: &[&DefectAccumulator],
) -> Result<HashMap<u64, CaptureValidity>, StoreError> {
    let flights: BTreeSet<u64> = accs
        .iter()
        .flat_map(|a| a.flights().iter().copied())
        .collect();
    let flights: Vec<u64> = flights.into_iter().collect();
    tx.flight_validities(site_id, &flights).await
}

/// Re-derives the capture validity of every live defect these flights (`(uav, flight)`)
/// saw; returns how many defects were looked at.
pub async fn regrade_defects_of(
    tx: &mut impl SiteTx,
    site_id: &str,
    flights: &[(String, String)],
) -> Result<usize, StoreError> {
    let mut ids: BTreeSet<String> = BTreeSet::new();
    for (uav, flight) in flights {
        ids.extend(tx.defects_of_flight(site_id, uav, flight).await?);
    }
    if ids.is_empty() {
        return Ok(0);
    }
    let ids: Vec<String> = ids.into_iter().collect();
    let accs = tx.accumulators(site_id, &ids).await?;
    let refs: Vec<&DefectAccumulator> = accs.values().collect();
    let grades = grades_of(tx, site_id, &refs).await?;
    let rows: Vec<(String, CaptureValidity)> = accs
        .iter()
        .map(|(id, a)| (id.clone(), best_of(a, &grades)))
        .collect();
    tx.set_capture_validity(site_id, &rows).await?;
    Ok(rows.len())
}

/// Gathers what a report measured into its flight's conditions and regrades the flight;
/// `Some((uav, flight))` when the flight's grade changed (its other defects then need
/// [`regrade_defects_of`], after this report's defects are written). A report without a
/// flight id, or that measured nothing, changes nothing.
pub async fn fold_report(
    tx: &mut impl SiteTx,
    site_id: &str,
    site: &LockedSite,
    report: &Report,
) -> Result<Option<(String, String)>, StoreError> {
    let (Some(flight), Some(range)) = (&report.flight_id, ConditionsRange::of_report(report))
    else {
        return Ok(None);
    };
    let stored = tx
        .flight_conditions(site_id, flight, Some(&report.uav))
        .await?
        .pop()
        .unwrap_or_else(|| FlightConditionsRow::new(&report.uav, flight));
    let mut now = stored.clone();
    now.reported = Some(match &stored.reported {
        Some(r) => r.union(&range),
        None => range,
    });
    now.validity = now.assess(&site.validity).validity;
    if now == stored {
        return Ok(None);
    }
    tx.save_flight_conditions(site_id, &now, report.ts_utc)
        .await?;
    Ok((now.validity != stored.validity).then_some((now.uav_id, now.flight_id)))
}

/// Saves new limits and regrades every flight with conditions and the defects of those
/// whose grade changed: `(flights regraded, defects looked at)`.
pub async fn apply_limits(
    tx: &mut impl SiteTx,
    site_id: &str,
    limits: &ValidityLimits,
) -> Result<(usize, usize), StoreError> {
    tx.save_validity_limits(site_id, limits).await?;
    let mut changed = Vec::new();
    for stored in tx.graded_flights(site_id).await? {
        let v = stored.assess(limits).validity;
        if v != stored.validity {
            let mut now = stored.clone();
            now.validity = v;
            // The row exists: `at` only stamps a new one.
            tx.save_flight_conditions(site_id, &now, chrono::Utc::now())
                .await?;
            changed.push((now.uav_id, now.flight_id));
        }
    }
    let defects = regrade_defects_of(tx, site_id, &changed).await?;
    Ok((changed.len(), defects))
}
