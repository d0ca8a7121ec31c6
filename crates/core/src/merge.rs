//! Merging a cluster of observations into one defect summary.
//!
//! The rules, each chosen so that the result does not depend on the order of observations:
//! - **polygon**: the convex hull of every member polygon's vertices, computed in a local
//!   metric frame. It contains the geometric union, is always one valid polygon (members
//!   that do not touch are bridged, which is right for one physical fault seen fragmented),
//!   and costs O(v log v) instead of a polygon union (see docs/BENCHMARKS.md).
//! - **centroid**: the confidence-weighted mean of member centroids (plain mean when all
//!   confidences are 0): repeated sightings average out positioning noise.
//! - **class**: the confidence-weighted vote; ties go to the class declared first in
//!   [`DefectClass`]. The histogram counts every member's class.
//! - **confidence**: the maximum, and the confidence-weighted mean Σc²/Σc.
//! - **temperature**: the peak of the members' peaks.
//! - **id**: derived from the earliest member (capture time, then report key, then detection
//!   id), so it stays the same when later observations join.

use crate::dbscan::Clustering;
use crate::geodesy::{LatLon, LocalFrame};
use crate::report::Media;
use crate::taxonomy::{ClassOfAbnormality, DefectClass};
use chrono::{DateTime, Utc};
use geo::ConvexHull;
use geo_types::{Coord, MultiPoint, Point};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

/// One detection as the merge sees it: a report's detection with its provenance.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The report's idempotency key ([`crate::report::Report::effective_id`]).
    pub report_key: String,
    /// The detection's id within the report.
    pub detection_id: String,
    /// The UAV that saw it.
    pub uav: String,
    /// The flight, when known.
    pub flight_id: Option<String>,
    /// Canonical class.
    pub class: DefectClass,
    /// The label as sent.
    pub label: String,
    /// Confidence, [0, 1].
    pub conf: f64,
    /// Peak temperature, °C.
    pub temp_c: Option<f64>,
    /// Centroid, WGS84.
    pub centroid: LatLon,
    /// Open polygon ring, WGS84.
    pub ring: Vec<LatLon>,
    /// Capture time.
    pub captured: DateTime<Utc>,
    /// Media links.
    pub media: Option<Media>,
}

/// One physical defect: the summary of a cluster of observations.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectSummary {
    /// Stable id, from the earliest observation ([`defect_id`]).
    pub id: String,
    /// Primary class (confidence-weighted vote).
    pub class: DefectClass,
    /// The label as sent by the highest-confidence member of the primary class.
    pub label: String,
    /// Observations per class.
    pub class_histogram: BTreeMap<DefectClass, u32>,
    /// Highest member confidence.
    pub conf_max: f64,
    /// Confidence-weighted mean confidence, Σc²/Σc.
    pub conf_mean: f64,
    /// Highest member peak temperature, °C.
    pub temp_peak_c: Option<f64>,
    /// Location, WGS84.
    pub centroid: LatLon,
    /// Open, counter-clockwise ring (convex hull of the members), WGS84.
    pub polygon: Vec<LatLon>,
    /// Area of `polygon`, m².
    pub area_m2: f64,
    /// Number of observations.
    pub observation_count: u32,
    /// Distinct flights among the observations.
    pub flight_count: u32,
    /// Distinct UAVs among the observations.
    pub uav_count: u32,
    /// Earliest capture time.
    pub first_seen: DateTime<Utc>,
    /// Latest capture time.
    pub last_seen: DateTime<Utc>,
    /// Class of abnormality (the taxonomy default of the primary class).
    pub coa: ClassOfAbnormality,
    /// Fraction of the module's power lost (taxonomy default of the primary class).
    pub power_loss_fraction: f64,
    /// Media of the highest-confidence observation.
    pub media: Option<Media>,
    /// Further properties a caller attaches (status, site, module id); written by the
    /// exporters after the summary's own fields.
    pub attributes: BTreeMap<String, Value>,
}

/// A defect id from its earliest observation: `D` and 16 hex digits of SHA-256 over the
/// report key and detection id.
pub fn defect_id(report_key: &str, detection_id: &str) -> String {
    let mut h = Sha256::new();
    h.update(report_key.as_bytes());
    h.update([0u8]);
    h.update(detection_id.as_bytes());
    let d = h.finalize();
    let hex: String = d[..8].iter().map(|b| format!("{b:02x}")).collect();
    format!("D{hex}")
}

/// Merges one cluster into a defect summary. `members` must not be empty.
pub fn merge_cluster(members: &[&Observation]) -> DefectSummary {
    assert!(
        !members.is_empty(),
        "a cluster has at least one observation"
    );
    let earliest = members
        .iter()
        .min_by(|a, b| {
            (a.captured, &a.report_key, &a.detection_id).cmp(&(
                b.captured,
                &b.report_key,
                &b.detection_id,
            ))
        })
        .expect("non-empty");
    let frame = LocalFrame::new(earliest.centroid);

    let mut votes: BTreeMap<DefectClass, f64> = BTreeMap::new();
    let mut class_histogram: BTreeMap<DefectClass, u32> = BTreeMap::new();
    let (mut sum_c, mut sum_c2, mut conf_max) = (0.0f64, 0.0f64, 0.0f64);
    let (mut cx, mut cy, mut mx, mut my) = (0.0, 0.0, 0.0, 0.0);
    let mut temp_peak_c: Option<f64> = None;
    let (mut first_seen, mut last_seen) = (earliest.captured, earliest.captured);
    let mut vertices: Vec<Coord<f64>> = Vec::new();
    let mut flights: Vec<(&str, Option<&str>)> = Vec::with_capacity(members.len());
    let mut uavs: Vec<&str> = Vec::with_capacity(members.len());
    for o in members {
        *votes.entry(o.class).or_default() += o.conf;
        *class_histogram.entry(o.class).or_default() += 1;
        sum_c += o.conf;
        sum_c2 += o.conf * o.conf;
        conf_max = conf_max.max(o.conf);
        let (x, y) = frame.to_local(o.centroid);
        cx += o.conf * x;
        cy += o.conf * y;
        mx += x;
        my += y;
        if let Some(t) = o.temp_c {
            temp_peak_c = Some(temp_peak_c.map_or(t, |p| p.max(t)));
        }
        first_seen = first_seen.min(o.captured);
        last_seen = last_seen.max(o.captured);
        for p in &o.ring {
            let (x, y) = frame.to_local(*p);
            vertices.push(Coord { x, y });
        }
        uavs.push(&o.uav);
        flights.push((&o.uav, o.flight_id.as_deref()));
    }
    uavs.sort_unstable();
    uavs.dedup();
    flights.sort_unstable();
    flights.dedup();
    let n = members.len() as f64;
    let (ex, ey) = if sum_c > 0.0 {
        (cx / sum_c, cy / sum_c)
    } else {
        (mx / n, my / n)
    };
    // Weighted vote; BTreeMap order breaks ties towards the first declared class.
    let class = votes
        .iter()
        .fold(None::<(DefectClass, f64)>, |best, (&c, &v)| match best {
            Some((_, bv)) if bv >= v => best,
            _ => Some((c, v)),
        })
        .map(|(c, _)| c)
        .expect("non-empty");
    let best_of_class = members
        .iter()
        .filter(|o| o.class == class)
        .max_by(|a, b| {
            a.conf
                .total_cmp(&b.conf)
                .then_with(|| b.label.cmp(&a.label))
        })
        .expect("the primary class has a member");
    let best = members
        .iter()
        .max_by(|a, b| {
            a.conf.total_cmp(&b.conf).then_with(|| {
                (&b.report_key, &b.detection_id).cmp(&(&a.report_key, &a.detection_id))
            })
        })
        .expect("non-empty");

    let (hull, area_m2) = hull_ring(vertices);
    let polygon = hull.into_iter().map(|xy| frame.to_geo(xy)).collect();
    DefectSummary {
        id: defect_id(&earliest.report_key, &earliest.detection_id),
        class,
        label: best_of_class.label.clone(),
        class_histogram,
        conf_max,
        conf_mean: if sum_c > 0.0 { sum_c2 / sum_c } else { 0.0 },
        temp_peak_c,
        centroid: frame.to_geo((ex, ey)),
        polygon,
        area_m2,
        observation_count: members.len() as u32,
        flight_count: flights.len() as u32,
        uav_count: uavs.len() as u32,
        first_seen,
        last_seen,
        coa: class.default_coa(),
        power_loss_fraction: class.power_loss_fraction(),
        media: best.media.clone(),
        attributes: BTreeMap::new(),
    }
}

/// The counter-clockwise convex hull (open ring) of local points, and its area.
fn hull_ring(vertices: Vec<Coord<f64>>) -> (Vec<(f64, f64)>, f64) {
    let mp: MultiPoint<f64> = vertices.into_iter().map(Point::from).collect();
    let hull = mp.convex_hull();
    let mut ring: Vec<(f64, f64)> = hull.exterior().coords().map(|c| (c.x, c.y)).collect();
    if ring.len() > 1 && ring.first() == ring.last() {
        ring.pop();
    }
    let (signed, _) = crate::geodesy::planar_area_centroid(&ring);
    if signed < 0.0 {
        ring.reverse();
    }
    (ring, signed.abs())
}

/// Merges every cluster of a clustering. `observations[i]` has label
/// `clustering.labels[i]`. Defects come out in label order.
pub fn merge_clusters(observations: &[Observation], clustering: &Clustering) -> Vec<DefectSummary> {
    assert_eq!(observations.len(), clustering.labels.len());
    // Counting sort by label: one flat member array, no per-cluster allocation.
    let k = clustering.n_clusters;
    let mut start = vec![0u32; k + 1];
    for &l in &clustering.labels {
        start[l as usize + 1] += 1;
    }
    for i in 0..k {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; observations.len()];
    for (i, &l) in clustering.labels.iter().enumerate() {
        order[fill[l as usize] as usize] = i as u32;
        fill[l as usize] += 1;
    }
    let mut members: Vec<&Observation> = Vec::new();
    (0..k)
        .map(|c| {
            members.clear();
            members.extend(
                order[start[c] as usize..start[c + 1] as usize]
                    .iter()
                    .map(|&i| &observations[i as usize]),
            );
            merge_cluster(&members)
        })
        .collect()
}
