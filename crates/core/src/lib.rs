//! # pvfleet-core
//!
//! The pure logic of pvfleet, shared by the cloud service and the onboard pipeline, with no
//! I/O of its own: the v1 report schema and its validation ([`report`]), the defect taxonomy
//! ([`taxonomy`]), WGS84 geodesy ([`geodesy`]), DBSCAN over the haversine distance
//! ([`dbscan`]), merging a cluster into one defect ([`merge`]) and streaming GeoJSON and KML
//! writers ([`export`]). Coordinates are WGS84 degrees, `[lat, lon]` unless a name says
//! otherwise; distances are metres.
//!
//! ```
//! use pvfleet_core::{consolidate, report::{parse_report, Limits}, dbscan::DbscanParams};
//! let body = br#"{"site_id":"PV-PLANT-08","uav":"M300 RTK","ts_utc":"2025-09-30T10:12:33Z",
//!   "detections":[
//!    {"id":"clu_012a","class":"hotspot_single","conf":0.91,"temp_C":82.4,
//!     "centroid_wgs84":[49.407251,26.984173],
//!     "polygon_wgs84":[[49.407249,26.984170],[49.407252,26.984175],[49.407247,26.984178]]}]}"#;
//! let report = parse_report(body, &Limits::default()).unwrap();
//! let defects = consolidate(&[report], DbscanParams::default()).unwrap();
//! assert_eq!(defects.len(), 1);
//! assert_eq!(defects[0].class.name(), "hotspot_single");
//! ```

pub mod alarm;
pub mod compare;
pub mod dbscan;
pub mod evidence;
pub mod export;
pub mod fleet;
pub mod geodesy;
pub mod inspection;
pub mod journal;
pub mod layout;
pub mod merge;
pub mod neighbourhood;
pub mod report;
pub mod rng;
pub mod split;
pub mod taxonomy;
pub mod topic;
pub mod validity;
pub mod webhook;
pub mod wire;

#[cfg(test)]
pub(crate) mod testutil;

use dbscan::{dbscan_haversine, DbscanError, DbscanParams};
use merge::{merge_clusters, DefectSummary, Observation};
use report::Report;

/// Flattens reports into observations, one per detection, in report then detection order.
pub fn observations(reports: &[Report]) -> Vec<Observation> {
    reports
        .iter()
        .flat_map(|r| {
            let key = r.effective_id();
            r.detections.iter().map(move |d| Observation {
                site_id: r.site_id.clone(),
                report_key: key.clone(),
                detection_id: d.id.clone(),
                uav: r.uav.clone(),
                flight_id: r.flight_id.clone(),
                class: d.class,
                label: d.label.clone(),
                conf: d.conf,
                temp_c: d.temp_c,
                delta_t_k: r.delta_t_k(d),
                centroid: d.centroid,
                ring: d.ring(),
                captured: r.capture_time(d),
                media: d.media.clone(),
                frames: d.frames_seen.zip(d.frames_covering),
            })
        })
        .collect()
}

/// Consolidates reports into defects: haversine DBSCAN over every detection's centroid,
/// then one merged defect per cluster, sorted by id so the output does not depend on the
/// order of the reports.
pub fn consolidate(
    reports: &[Report],
    params: DbscanParams,
) -> Result<Vec<DefectSummary>, DbscanError> {
    consolidate_observations(&observations(reports), params)
}

/// [`consolidate`] for observations already flattened.
pub fn consolidate_observations(
    obs: &[Observation],
    params: DbscanParams,
) -> Result<Vec<DefectSummary>, DbscanError> {
    let centroids: Vec<geodesy::LatLon> = obs.iter().map(|o| o.centroid).collect();
    let clustering = dbscan_haversine(&centroids, params)?;
    let mut defects = merge_clusters(obs, &clustering);
    defects.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(defects)
}
