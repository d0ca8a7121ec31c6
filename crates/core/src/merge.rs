//! Merging a cluster of observations into one defect summary.
//!
//! The rules, each chosen so that the result does not depend on the order of observations:
//! - **polygon**: the convex hull of every member polygon's vertices, computed in a local
//!   metric frame. It contains the geometric union, is always one valid polygon (members
//!   that do not touch are bridged, which is right for one physical fault seen fragmented),
//!   and costs O(v log v) instead of a polygon union (see docs/BENCHMARKS.md). Andrew's
//!   monotone chain over a reused buffer: `geo`'s quickhull allocates per call and was the
//!   merge's largest cost.
//! - **centroid**: the confidence-weighted mean of member centroids (plain mean when all
//!   confidences are 0): repeated sightings average out positioning noise.
//! - **class**: the confidence-weighted vote; ties go to the class declared first in
//!   [`DefectClass`]. The histogram counts every member's class.
//! - **confidence**: the maximum, and the confidence-weighted mean Σc²/Σc.
//! - **temperature**: the peak of the members' peaks.
//! - **id**: derived from the earliest member (capture time, then UAV, report key and
//!   detection id), so it stays the same when later observations join; it hashes the site
//!   and the UAV with the report key, since report ids are unique only per UAV.

use crate::dbscan::Clustering;
use crate::geodesy::{LatLon, LocalFrame};
use crate::report::Media;
use crate::taxonomy::{ClassOfAbnormality, DefectClass};
use chrono::{DateTime, Utc};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

/// One detection as the merge sees it: a report's detection with its provenance.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The site the report is about.
    pub site_id: String,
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
    /// ΔT over the module's reference, K, normalised to 1000 W/m² when known
    /// ([`crate::report::Report::delta_t_k`]).
    pub delta_t_k: Option<f64>,
    /// Centroid, WGS84.
    pub centroid: LatLon,
    /// Open polygon ring, WGS84.
    pub ring: Vec<LatLon>,
    /// Capture time.
    pub captured: DateTime<Utc>,
    /// Media links.
    pub media: Option<Media>,
    /// Frames that saw it and frames that imaged it, when the report said
    /// (`frames_seen`, `frames_covering`).
    pub frames: Option<(u32, u32)>,
}

/// Within-flight persistence summed over a defect's sightings that stated it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FrameCounts {
    /// Sightings that stated their frame counts.
    pub sightings: u32,
    /// Frames that saw it, over those sightings.
    pub seen: u32,
    /// Frames that imaged its place, over those sightings.
    pub covering: u32,
}

impl FrameCounts {
    /// The counts of one sighting.
    pub fn of(o: &Observation) -> Self {
        match o.frames {
            Some((seen, covering)) => FrameCounts {
                sightings: 1,
                seen,
                covering,
            },
            None => FrameCounts::default(),
        }
    }

    /// Both counts together.
    pub fn add(&mut self, other: FrameCounts) {
        self.sightings = self.sightings.saturating_add(other.sightings);
        self.seen = self.seen.saturating_add(other.seen);
        self.covering = self.covering.saturating_add(other.covering);
    }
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
    /// Highest member ΔT over the module's reference, K (normalised to 1000 W/m² where
    /// the reports gave irradiance).
    pub delta_t_k: Option<f64>,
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
    /// Class of abnormality: the taxonomy default of the primary class until
    /// [`DefectSummary::grade`] applies a site's ΔT thresholds.
    pub coa: ClassOfAbnormality,
    /// Fraction of the module's power lost (taxonomy default of the primary class).
    pub power_loss_fraction: f64,
    /// Media of the highest-confidence observation.
    pub media: Option<Media>,
    /// Within-flight persistence over the sightings that stated it.
    pub frames: FrameCounts,
    /// Further properties a caller attaches (status, site, module id); written by the
    /// exporters after the summary's own fields.
    pub attributes: BTreeMap<String, Value>,
}

impl DefectSummary {
    /// An attribute as flat text: a string as it is, a missing or null one empty, any
    /// other value as its JSON (what the CSV writes, and the PDF's table).
    pub fn attribute_text(&self, key: &str) -> String {
        match self.attributes.get(key) {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Null) | None => String::new(),
            Some(v) => v.to_string(),
        }
    }

    /// Sets the class of abnormality from the primary class and ΔT under a site's
    /// thresholds ([`crate::taxonomy::SeverityThresholds::grade`]).
    pub fn grade(&mut self, thresholds: &crate::taxonomy::SeverityThresholds) {
        self.coa = thresholds.grade(self.class, self.delta_t_k);
    }
}

fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        s.push(DIGITS[(b >> 4) as usize] as char);
        s.push(DIGITS[(b & 15) as usize] as char);
    }
    s
}

/// A defect id from its earliest observation: `D` and 16 hex digits of SHA-256 over the
/// site, the UAV, the report key and the detection id (NUL-separated, after a scheme tag).
///
/// Report ids are idempotency keys per UAV, so two UAVs may both send a report "r1" with a
/// detection "d1": the UAV and the site are part of the id, or the two defects would share
/// one. Ids made before this scheme ([`legacy_defect_id`]) are re-derived by the service's
/// migration, which keeps a redirect from each old id.
pub fn defect_id(site_id: &str, uav: &str, report_key: &str, detection_id: &str) -> String {
    let mut h = Sha256::new();
    h.update(b"pvfleet-defect-v2");
    for part in [site_id, uav, report_key, detection_id] {
        h.update([0u8]);
        h.update(part.as_bytes());
    }
    let d = h.finalize();
    format!("D{}", hex(&d[..8]))
}

/// The id scheme before [`defect_id`]: the report key and detection id alone, which
/// collided across UAVs and sites. Kept to recognise and migrate stored ids.
pub fn legacy_defect_id(report_key: &str, detection_id: &str) -> String {
    let mut h = Sha256::new();
    h.update(report_key.as_bytes());
    h.update([0u8]);
    h.update(detection_id.as_bytes());
    let d = h.finalize();
    format!("D{}", hex(&d[..8]))
}

/// Reusable buffers, so that merging many clusters allocates only what the summaries keep.
#[derive(Debug, Default)]
pub struct MergeScratch {
    vertices: Vec<(f64, f64)>,
    hull: Vec<(f64, f64)>,
}

/// How many distinct values `key` takes over `members`, without allocating for small sets.
fn distinct<'a, K: Ord + 'a>(
    members: &[&'a Observation],
    key: impl Fn(&'a Observation) -> K,
) -> u32 {
    if members.len() <= 16 {
        let mut n = 0;
        for (i, a) in members.iter().enumerate() {
            let k = key(a);
            if !members[..i].iter().any(|b| key(b) == k) {
                n += 1;
            }
        }
        n
    } else {
        let mut keys: Vec<K> = members.iter().map(|o| key(o)).collect();
        keys.sort_unstable();
        keys.dedup();
        keys.len() as u32
    }
}

/// Merges one cluster into a defect summary. `members` must not be empty.
pub fn merge_cluster(members: &[&Observation]) -> DefectSummary {
    merge_cluster_with(&mut MergeScratch::default(), members)
}

/// [`merge_cluster`] reusing `scratch` between calls.
pub fn merge_cluster_with(scratch: &mut MergeScratch, members: &[&Observation]) -> DefectSummary {
    assert!(
        !members.is_empty(),
        "a cluster has at least one observation"
    );
    let earliest = members
        .iter()
        .min_by(|a, b| {
            (a.captured, &a.uav, &a.report_key, &a.detection_id).cmp(&(
                b.captured,
                &b.uav,
                &b.report_key,
                &b.detection_id,
            ))
        })
        .expect("non-empty");
    let frame = LocalFrame::new(earliest.centroid);

    let n_classes = DefectClass::ALL.len();
    let mut votes = [0.0f64; 32];
    let mut counts = [0u32; 32];
    debug_assert!(n_classes <= 32);
    let (mut sum_c, mut sum_c2, mut conf_max) = (0.0f64, 0.0f64, 0.0f64);
    let (mut cx, mut cy, mut mx, mut my) = (0.0, 0.0, 0.0, 0.0);
    let mut temp_peak_c: Option<f64> = None;
    let mut delta_t_k: Option<f64> = None;
    let (mut first_seen, mut last_seen) = (earliest.captured, earliest.captured);
    scratch.vertices.clear();
    let mut frames = FrameCounts::default();
    for o in members {
        frames.add(FrameCounts::of(o));
        votes[o.class as usize] += o.conf;
        counts[o.class as usize] += 1;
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
        if let Some(t) = o.delta_t_k {
            delta_t_k = Some(delta_t_k.map_or(t, |p| p.max(t)));
        }
        first_seen = first_seen.min(o.captured);
        last_seen = last_seen.max(o.captured);
        scratch
            .vertices
            .extend(o.ring.iter().map(|p| frame.to_local(*p)));
    }
    let n = members.len() as f64;
    let (ex, ey) = if sum_c > 0.0 {
        (cx / sum_c, cy / sum_c)
    } else {
        (mx / n, my / n)
    };
    // Weighted vote among the classes seen; ties go to the first declared class.
    let mut class = DefectClass::Other;
    let mut best_vote = f64::NEG_INFINITY;
    let mut class_histogram = BTreeMap::new();
    for (k, &c) in DefectClass::ALL.iter().enumerate() {
        if counts[k] > 0 {
            class_histogram.insert(c, counts[k]);
            if votes[k] > best_vote {
                best_vote = votes[k];
                class = c;
            }
        }
    }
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

    convex_hull(&mut scratch.vertices, &mut scratch.hull);
    let area_m2 = crate::geodesy::planar_area_centroid(&scratch.hull).0.abs();
    let polygon = scratch.hull.iter().map(|&xy| frame.to_geo(xy)).collect();
    DefectSummary {
        id: defect_id(
            &earliest.site_id,
            &earliest.uav,
            &earliest.report_key,
            &earliest.detection_id,
        ),
        class,
        label: best_of_class.label.clone(),
        class_histogram,
        conf_max,
        conf_mean: if sum_c > 0.0 { sum_c2 / sum_c } else { 0.0 },
        temp_peak_c,
        delta_t_k,
        centroid: frame.to_geo((ex, ey)),
        polygon,
        area_m2,
        observation_count: members.len() as u32,
        flight_count: distinct(members, |o| {
            crate::evidence::flight_of(&o.uav, o.flight_id.as_deref())
        }),
        uav_count: distinct(members, |o| o.uav.as_str()),
        first_seen,
        last_seen,
        coa: class.default_coa(),
        power_loss_fraction: class.power_loss_fraction(),
        media: best.media.clone(),
        frames,
        attributes: BTreeMap::new(),
    }
}

fn cross(o: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
}

/// Andrew's monotone chain: the counter-clockwise convex hull of `pts` (sorted in place)
/// into `hull`, as an open ring without collinear vertices. O(v log v).
pub fn convex_hull(pts: &mut [(f64, f64)], hull: &mut Vec<(f64, f64)>) {
    hull.clear();
    pts.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    if pts.len() < 3 {
        hull.extend_from_slice(pts);
        return;
    }
    for &p in pts.iter() {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(p);
    }
    let lower = hull.len() + 1;
    for &p in pts.iter().rev().skip(1) {
        while hull.len() >= lower && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(p);
    }
    hull.pop();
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
    let mut scratch = MergeScratch::default();
    (0..k)
        .map(|c| {
            members.clear();
            members.extend(
                order[start[c] as usize..start[c + 1] as usize]
                    .iter()
                    .map(|&i| &observations[i as usize]),
            );
            merge_cluster_with(&mut scratch, &members)
        })
        .collect()
}

impl DefectSummary {
    /// The polygon as a closed `geo_types::Polygon` with x = longitude, y = latitude
    /// (degrees), for use with the georust ecosystem.
    pub fn polygon_geo(&self) -> geo_types::Polygon<f64> {
        let ring: Vec<geo_types::Coord<f64>> = self
            .polygon
            .iter()
            .map(|p| geo_types::Coord {
                x: p.lon_deg,
                y: p.lat_deg,
            })
            .collect();
        geo_types::Polygon::new(geo_types::LineString::new(ring), Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn hull_is_convex_ccw_and_contains_every_point(
            mut pts in prop::collection::vec((-10.0f64..10.0, -10.0f64..10.0), 3..80),
        ) {
            let original = pts.clone();
            let mut hull = Vec::new();
            convex_hull(&mut pts, &mut hull);
            let n = hull.len();
            prop_assume!(n >= 3);
            for i in 0..n {
                let (a, b, c) = (hull[i], hull[(i + 1) % n], hull[(i + 2) % n]);
                prop_assert!(cross(a, b, c) > 0.0, "strictly convex and counter-clockwise");
                for &p in &original {
                    prop_assert!(cross(a, b, p) >= -1e-9, "{p:?} outside edge {i}");
                }
            }
        }
    }

    #[test]
    fn hull_of_a_square_with_inner_and_collinear_points() {
        let mut pts = vec![
            (0.0, 0.0),
            (2.0, 0.0),
            (1.0, 0.0),
            (2.0, 2.0),
            (0.0, 2.0),
            (1.0, 1.0),
        ];
        let mut hull = Vec::new();
        convex_hull(&mut pts, &mut hull);
        assert_eq!(hull, vec![(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)]);
    }
}

/// The running state of one defect's summary, so that a report's new sightings (and a
/// merge of two defects) update it in time proportional to what is added, never by
/// re-reading every stored sighting. Every field is mergeable: counts and sums, maxima,
/// first and last times, per-class votes, the distinct UAVs and flights, and the convex
/// hull (the hull of two hulls is the hull of all their vertices). [`Self::summary`] equals
/// [`merge_cluster`] over the same observations (property-tested), with the same tie rules.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DefectAccumulator {
    n: u32,
    sum_c: f64,
    sum_c2: f64,
    conf_max: f64,
    temp_peak_c: Option<f64>,
    /// Highest ΔT; absent in accumulators stored before ΔT existed.
    #[serde(default)]
    delta_t_k: Option<f64>,
    first_seen: DateTime<Utc>,
    last_seen: DateTime<Utc>,
    /// Confidence-weighted mean centroid (or the plain mean while Σc = 0) and the plain mean.
    weighted: LatLon,
    plain: LatLon,
    votes: BTreeMap<DefectClass, f64>,
    counts: BTreeMap<DefectClass, u32>,
    /// Per class: the best (conf, label) under merge_cluster's rule.
    best_by_class: BTreeMap<DefectClass, (f64, String)>,
    /// The best observation overall: (conf, report_key, detection_id, media).
    best: (f64, String, String, Option<Value>),
    uavs: std::collections::BTreeSet<String>,
    /// The distinct flights, as [`crate::evidence::flight_hash`]es, sorted.
    #[serde(deserialize_with = "flights_from_json")]
    flights: Vec<u64>,
    hull: Vec<LatLon>,
    /// The earliest sighting: (captured, UAV, report key, detection id).
    earliest: (DateTime<Utc>, String, String, String),
    /// Within-flight persistence (absent from accumulators stored before it).
    #[serde(default)]
    frames: FrameCounts,
}

/// Reads an accumulator's flights from JSON: the hashes, or the `[uav, flight]` pairs that
/// accumulators stored as JSON kept.
fn flights_from_json<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<u64>, D::Error> {
    #[derive(serde::Deserialize)]
    #[serde(untagged)]
    enum Flight {
        Hash(u64),
        Pair(String, Option<String>),
    }
    let mut out: Vec<u64> = <Vec<Flight> as serde::Deserialize>::deserialize(d)?
        .into_iter()
        .map(|f| match f {
            Flight::Hash(h) => h,
            Flight::Pair(uav, flight) => crate::evidence::flight_of(&uav, flight.as_deref()),
        })
        .collect();
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// The union of two sorted, duplicate-free lists, sorted.
fn union_sorted(a: &[u64], b: &[u64]) -> Vec<u64> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => {
                out.push(a[i]);
                i += 1;
            }
            std::cmp::Ordering::Greater => {
                out.push(b[j]);
                j += 1;
            }
            std::cmp::Ordering::Equal => {
                out.push(a[i]);
                i += 1;
                j += 1;
            }
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    out
}

fn max_opt(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    }
}

fn better_label(a: &(f64, String), b: &(f64, String)) -> bool {
    // merge_cluster: highest confidence, then the smaller label.
    a.0 > b.0 || (a.0 == b.0 && a.1 < b.1)
}

fn better_best(
    a: &(f64, String, String, Option<Value>),
    b: &(f64, String, String, Option<Value>),
) -> bool {
    // merge_cluster: highest confidence, then the smaller (report key, detection id).
    a.0 > b.0 || (a.0 == b.0 && (&a.1, &a.2) < (&b.1, &b.2))
}

impl DefectAccumulator {
    /// The state of a defect seen once.
    pub fn new(o: &Observation) -> Self {
        let mut hull_buf = Vec::new();
        let frame = LocalFrame::new(o.centroid);
        let mut pts: Vec<(f64, f64)> = o.ring.iter().map(|p| frame.to_local(*p)).collect();
        convex_hull(&mut pts, &mut hull_buf);
        DefectAccumulator {
            n: 1,
            sum_c: o.conf,
            sum_c2: o.conf * o.conf,
            conf_max: o.conf,
            temp_peak_c: o.temp_c,
            delta_t_k: o.delta_t_k,
            first_seen: o.captured,
            last_seen: o.captured,
            weighted: o.centroid,
            plain: o.centroid,
            votes: BTreeMap::from([(o.class, o.conf)]),
            counts: BTreeMap::from([(o.class, 1)]),
            best_by_class: BTreeMap::from([(o.class, (o.conf, o.label.clone()))]),
            best: (
                o.conf,
                o.report_key.clone(),
                o.detection_id.clone(),
                o.media
                    .as_ref()
                    .map(|m| serde_json::to_value(m).expect("media serialises")),
            ),
            uavs: std::iter::once(o.uav.clone()).collect(),
            flights: vec![crate::evidence::flight_of(&o.uav, o.flight_id.as_deref())],
            hull: hull_buf.into_iter().map(|xy| frame.to_geo(xy)).collect(),
            earliest: (
                o.captured,
                o.uav.clone(),
                o.report_key.clone(),
                o.detection_id.clone(),
            ),
            frames: FrameCounts::of(o),
        }
    }

    /// The state of a whole cluster.
    pub fn from_members(members: &[&Observation]) -> Self {
        let mut acc = DefectAccumulator::new(members[0]);
        for o in &members[1..] {
            acc.add(o);
        }
        acc
    }

    /// Adds one sighting.
    pub fn add(&mut self, o: &Observation) {
        self.merge(&DefectAccumulator::new(o));
    }

    /// Adds every sighting of another defect (a merge).
    pub fn merge(&mut self, other: &DefectAccumulator) {
        let frame = LocalFrame::new(self.weighted);
        let (wx, wy) = frame.to_local(self.weighted);
        let (ox, oy) = frame.to_local(other.weighted);
        let (ws, os) = (self.sum_c, other.sum_c);
        let (px, py) = frame.to_local(self.plain);
        let (qx, qy) = frame.to_local(other.plain);
        let (n1, n2) = (self.n as f64, other.n as f64);
        let plain = frame.to_geo((
            (px * n1 + qx * n2) / (n1 + n2),
            (py * n1 + qy * n2) / (n1 + n2),
        ));
        self.weighted = if ws + os > 0.0 {
            frame.to_geo((
                (wx * ws + ox * os) / (ws + os),
                (wy * ws + oy * os) / (ws + os),
            ))
        } else {
            plain
        };
        self.plain = plain;
        self.n += other.n;
        self.sum_c += other.sum_c;
        self.sum_c2 += other.sum_c2;
        self.conf_max = self.conf_max.max(other.conf_max);
        self.temp_peak_c = max_opt(self.temp_peak_c, other.temp_peak_c);
        self.delta_t_k = max_opt(self.delta_t_k, other.delta_t_k);
        self.first_seen = self.first_seen.min(other.first_seen);
        self.last_seen = self.last_seen.max(other.last_seen);
        for (c, v) in &other.votes {
            *self.votes.entry(*c).or_default() += v;
        }
        for (c, v) in &other.counts {
            *self.counts.entry(*c).or_default() += v;
        }
        for (c, b) in &other.best_by_class {
            match self.best_by_class.get(c) {
                Some(mine) if !better_label(b, mine) => {}
                _ => {
                    self.best_by_class.insert(*c, b.clone());
                }
            }
        }
        if better_best(&other.best, &self.best) {
            self.best = other.best.clone();
        }
        self.uavs.extend(other.uavs.iter().cloned());
        match other.flights.as_slice() {
            // A sighting's one flight: found or inserted in place, no new list.
            [f] => {
                if let Err(at) = self.flights.binary_search(f) {
                    self.flights.insert(at, *f);
                }
            }
            more => self.flights = union_sorted(&self.flights, more),
        }
        let mut pts: Vec<(f64, f64)> = self
            .hull
            .iter()
            .chain(&other.hull)
            .map(|p| frame.to_local(*p))
            .collect();
        let mut hull = Vec::new();
        convex_hull(&mut pts, &mut hull);
        self.hull = hull.into_iter().map(|xy| frame.to_geo(xy)).collect();
        if other.earliest < self.earliest {
            self.earliest = other.earliest.clone();
        }
        self.frames.add(other.frames);
    }

    /// The defect's summary under `id`.
    pub fn summary(&self, id: &str) -> DefectSummary {
        let mut class = DefectClass::Other;
        let mut best_vote = f64::NEG_INFINITY;
        for (&c, &v) in &self.votes {
            if v > best_vote {
                best_vote = v;
                class = c;
            }
        }
        let frame = LocalFrame::new(self.weighted);
        let local: Vec<(f64, f64)> = self.hull.iter().map(|p| frame.to_local(*p)).collect();
        let area_m2 = crate::geodesy::planar_area_centroid(&local).0.abs();
        DefectSummary {
            id: id.to_string(),
            class,
            label: self.best_by_class[&class].1.clone(),
            class_histogram: self.counts.clone(),
            conf_max: self.conf_max,
            conf_mean: if self.sum_c > 0.0 {
                self.sum_c2 / self.sum_c
            } else {
                0.0
            },
            temp_peak_c: self.temp_peak_c,
            delta_t_k: self.delta_t_k,
            centroid: self.weighted,
            polygon: self.hull.clone(),
            area_m2,
            observation_count: self.n,
            flight_count: self.flights.len() as u32,
            uav_count: self.uavs.len() as u32,
            first_seen: self.first_seen,
            last_seen: self.last_seen,
            coa: class.default_coa(),
            power_loss_fraction: class.power_loss_fraction(),
            media: self.best.3.clone().map(media_from_value),
            frames: self.frames,
            attributes: BTreeMap::new(),
        }
    }

    /// The distinct flights among the sightings, as [`crate::evidence::flight_hash`]es of
    /// their flight keys, sorted.
    pub fn flights(&self) -> &[u64] {
        &self.flights
    }

    /// The id a defect of `site_id` made of these sightings gets ([`defect_id`] of the
    /// earliest).
    pub fn derived_id(&self, site_id: &str) -> String {
        defect_id(
            site_id,
            &self.earliest.1,
            &self.earliest.2,
            &self.earliest.3,
        )
    }
}

/// Media links from their JSON form (unknown keys kept).
pub fn media_from_value(v: Value) -> Media {
    let mut m = Media::default();
    if let Value::Object(map) = v {
        for (k, v) in map {
            match (k.as_str(), v) {
                ("rgb", Value::String(s)) => m.rgb = Some(s),
                ("tiff", Value::String(s)) => m.tiff = Some(s),
                (_, v) => {
                    m.extra.insert(k, v);
                }
            }
        }
    }
    m
}

/// Why stored accumulator bytes could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unreadable defect accumulator: {0}")]
pub struct AccumulatorDecodeError(&'static str);

/// The first byte of the binary accumulator encoding, version 1. JSON (the encoding before
/// it) starts with `{`, so both are read.
const ACC_V1: u8 = 0xA1;
/// V2 adds the earliest sighting's UAV (the defect id hashes it).
const ACC_V2: u8 = 0xA2;
/// V3 adds the within-flight frame counts.
const ACC_V3: u8 = 0xA3;
/// V4 keeps the flights as eight-byte hashes instead of `(UAV, flight)` strings (a defect
/// flown over for years is seen by hundreds of flights).
const ACC_V4: u8 = 0xA4;
/// The first byte of [`DefectAccumulator::to_bytes`]'s encoding today.
pub const ACCUMULATOR_ENCODING: u8 = ACC_V4;

struct Enc(Vec<u8>);

impl Enc {
    fn uint(&mut self, mut v: u64) {
        // LEB128: small counts and lengths take one byte.
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                self.0.push(b);
                return;
            }
            self.0.push(b | 0x80);
        }
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn opt_f64(&mut self, v: Option<f64>) {
        match v {
            Some(x) => {
                self.0.push(1);
                self.f64(x);
            }
            None => self.0.push(0),
        }
    }
    fn str(&mut self, s: &str) {
        self.uint(s.len() as u64);
        self.0.extend_from_slice(s.as_bytes());
    }
    fn opt_str(&mut self, s: Option<&str>) {
        match s {
            Some(x) => {
                self.0.push(1);
                self.str(x);
            }
            None => self.0.push(0),
        }
    }
    fn time(&mut self, t: DateTime<Utc>) {
        self.0.extend_from_slice(&t.timestamp().to_le_bytes());
        self.uint(t.timestamp_subsec_nanos() as u64);
    }
    fn latlon(&mut self, p: LatLon) {
        self.f64(p.lat_deg);
        self.f64(p.lon_deg);
    }
    fn class(&mut self, c: DefectClass) {
        self.uint(c.code() as u64);
    }
}

struct Dec<'a>(&'a [u8]);

impl Dec<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], AccumulatorDecodeError> {
        if self.0.len() < n {
            return Err(AccumulatorDecodeError("truncated"));
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Ok(a)
    }
    fn byte(&mut self) -> Result<u8, AccumulatorDecodeError> {
        Ok(self.take(1)?[0])
    }
    fn uint(&mut self) -> Result<u64, AccumulatorDecodeError> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = self.byte()?;
            v |= ((b & 0x7f) as u64) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(AccumulatorDecodeError("overlong integer"))
    }
    fn len(&mut self) -> Result<usize, AccumulatorDecodeError> {
        let n = self.uint()? as usize;
        // Every element takes at least a byte: a length past the rest is corrupt.
        if n > self.0.len() {
            return Err(AccumulatorDecodeError("length past the end"));
        }
        Ok(n)
    }
    fn f64(&mut self) -> Result<f64, AccumulatorDecodeError> {
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn flag(&mut self) -> Result<bool, AccumulatorDecodeError> {
        match self.byte()? {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(AccumulatorDecodeError("bad flag")),
        }
    }
    fn opt_f64(&mut self) -> Result<Option<f64>, AccumulatorDecodeError> {
        Ok(if self.flag()? {
            Some(self.f64()?)
        } else {
            None
        })
    }
    fn str(&mut self) -> Result<String, AccumulatorDecodeError> {
        let n = self.len()?;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| AccumulatorDecodeError("not UTF-8"))
    }
    fn opt_str(&mut self) -> Result<Option<String>, AccumulatorDecodeError> {
        Ok(if self.flag()? {
            Some(self.str()?)
        } else {
            None
        })
    }
    fn time(&mut self) -> Result<DateTime<Utc>, AccumulatorDecodeError> {
        let secs = i64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes"));
        let nanos = self.uint()? as u32;
        DateTime::from_timestamp(secs, nanos).ok_or(AccumulatorDecodeError("time out of range"))
    }
    fn latlon(&mut self) -> Result<LatLon, AccumulatorDecodeError> {
        Ok(LatLon::new(self.f64()?, self.f64()?))
    }
    fn class(&mut self) -> Result<DefectClass, AccumulatorDecodeError> {
        let code = self.uint()?;
        DefectClass::ALL
            .iter()
            .copied()
            .find(|c| c.code() as u64 == code)
            .ok_or(AccumulatorDecodeError("unknown class code"))
    }
}

impl DefectAccumulator {
    /// The compact binary form stored per defect (about half the JSON's size, and several
    /// times cheaper to write and read; docs/BENCHMARKS.md). Exact: [`Self::from_bytes`]
    /// gives back an equal accumulator.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut e = Enc(Vec::with_capacity(256 + 24 * self.hull.len()));
        e.0.push(ACC_V4);
        e.uint(self.n as u64);
        e.f64(self.sum_c);
        e.f64(self.sum_c2);
        e.f64(self.conf_max);
        e.opt_f64(self.temp_peak_c);
        e.opt_f64(self.delta_t_k);
        e.time(self.first_seen);
        e.time(self.last_seen);
        e.latlon(self.weighted);
        e.latlon(self.plain);
        e.uint(self.votes.len() as u64);
        for (c, v) in &self.votes {
            e.class(*c);
            e.f64(*v);
        }
        e.uint(self.counts.len() as u64);
        for (c, n) in &self.counts {
            e.class(*c);
            e.uint(*n as u64);
        }
        e.uint(self.best_by_class.len() as u64);
        for (c, (conf, label)) in &self.best_by_class {
            e.class(*c);
            e.f64(*conf);
            e.str(label);
        }
        e.f64(self.best.0);
        e.str(&self.best.1);
        e.str(&self.best.2);
        e.opt_str(self.best.3.as_ref().map(|v| v.to_string()).as_deref());
        e.uint(self.uavs.len() as u64);
        for u in &self.uavs {
            e.str(u);
        }
        e.uint(self.flights.len() as u64);
        for f in &self.flights {
            e.0.extend_from_slice(&f.to_le_bytes());
        }
        e.uint(self.hull.len() as u64);
        for p in &self.hull {
            e.latlon(*p);
        }
        e.time(self.earliest.0);
        e.str(&self.earliest.1);
        e.str(&self.earliest.2);
        e.str(&self.earliest.3);
        e.uint(self.frames.sightings as u64);
        e.uint(self.frames.seen as u64);
        e.uint(self.frames.covering as u64);
        e.0
    }

    /// Reads [`Self::to_bytes`]'s form, or the JSON stored before it.
    pub fn from_bytes(b: &[u8]) -> Result<Self, AccumulatorDecodeError> {
        match b.first() {
            Some(&ACC_V1) | Some(&ACC_V2) | Some(&ACC_V3) | Some(&ACC_V4) => {}
            Some(b'{') => {
                return serde_json::from_slice(b).map_err(|_| AccumulatorDecodeError("bad JSON"))
            }
            _ => return Err(AccumulatorDecodeError("unknown encoding")),
        }
        let mut d = Dec(&b[1..]);
        let n = d.uint()? as u32;
        let (sum_c, sum_c2, conf_max) = (d.f64()?, d.f64()?, d.f64()?);
        let (temp_peak_c, delta_t_k) = (d.opt_f64()?, d.opt_f64()?);
        let (first_seen, last_seen) = (d.time()?, d.time()?);
        let (weighted, plain) = (d.latlon()?, d.latlon()?);
        let mut votes = BTreeMap::new();
        for _ in 0..d.len()? {
            votes.insert(d.class()?, d.f64()?);
        }
        let mut counts = BTreeMap::new();
        for _ in 0..d.len()? {
            counts.insert(d.class()?, d.uint()? as u32);
        }
        let mut best_by_class = BTreeMap::new();
        for _ in 0..d.len()? {
            let c = d.class()?;
            best_by_class.insert(c, (d.f64()?, d.str()?));
        }
        let best_conf = d.f64()?;
        let (key, det) = (d.str()?, d.str()?);
        let media = match d.opt_str()? {
            Some(text) => {
                Some(serde_json::from_str(&text).map_err(|_| AccumulatorDecodeError("bad media"))?)
            }
            None => None,
        };
        let mut uavs = std::collections::BTreeSet::new();
        for _ in 0..d.len()? {
            uavs.insert(d.str()?);
        }
        let n_flights = d.len()?;
        let mut flights = Vec::with_capacity(n_flights);
        if b[0] == ACC_V4 {
            for _ in 0..n_flights {
                flights.push(u64::from_le_bytes(d.take(8)?.try_into().expect("8 bytes")));
            }
            if flights.windows(2).any(|w| w[0] >= w[1]) {
                return Err(AccumulatorDecodeError("flights not sorted"));
            }
        } else {
            for _ in 0..n_flights {
                let (uav, flight) = (d.str()?, d.opt_str()?);
                flights.push(crate::evidence::flight_of(&uav, flight.as_deref()));
            }
            flights.sort_unstable();
            flights.dedup();
        }
        let n_hull = d.len()?;
        let mut hull = Vec::with_capacity(n_hull);
        for _ in 0..n_hull {
            hull.push(d.latlon()?);
        }
        // V1 did not keep the UAV: such an accumulator's `derived_id` is not its id, and
        // the service's id migration rewrites every one of them.
        let earliest = if b[0] == ACC_V1 {
            (d.time()?, String::new(), d.str()?, d.str()?)
        } else {
            (d.time()?, d.str()?, d.str()?, d.str()?)
        };
        let frames = if b[0] >= ACC_V3 {
            FrameCounts {
                sightings: d.uint()? as u32,
                seen: d.uint()? as u32,
                covering: d.uint()? as u32,
            }
        } else {
            FrameCounts::default()
        };
        if !d.0.is_empty() {
            return Err(AccumulatorDecodeError("trailing bytes"));
        }
        Ok(DefectAccumulator {
            n,
            sum_c,
            sum_c2,
            conf_max,
            temp_peak_c,
            delta_t_k,
            first_seen,
            last_seen,
            weighted,
            plain,
            votes,
            counts,
            best_by_class,
            best: (best_conf, key, det, media),
            uavs,
            flights,
            hull,
            earliest,
            frames,
        })
    }
}

#[cfg(test)]
mod accumulator_tests {
    use super::*;
    use crate::geodesy::{destination, haversine_m};
    use chrono::TimeZone;
    use proptest::prelude::*;

    fn obs(
        k: usize,
        c: LatLon,
        class: DefectClass,
        conf: f64,
        uav: usize,
        flight: usize,
    ) -> Observation {
        let ring = [45.0, 135.0, 225.0, 315.0]
            .iter()
            .map(|b| destination(c, *b, 0.3 + (k % 3) as f64 * 0.1))
            .collect();
        Observation {
            site_id: "s".into(),
            report_key: format!("r{}", k / 3),
            detection_id: format!("d{k}"),
            uav: format!("u{uav}"),
            flight_id: Some(format!("f{flight}")),
            class,
            label: format!("{}-{}", class.name(), k % 2),
            conf,
            temp_c: if k % 4 == 0 {
                None
            } else {
                Some(40.0 + k as f64)
            },
            delta_t_k: if k % 3 == 0 {
                None
            } else {
                Some((k % 47) as f64)
            },
            centroid: c,
            ring,
            captured: Utc.with_ymd_and_hms(2025, 1, 1, 0, 0, 0).unwrap()
                + chrono::Duration::minutes((k * 7 % 11) as i64),
            media: Some(Media {
                rgb: Some(format!("gs://b/{k}.jpg")),
                tiff: None,
                extra: Default::default(),
            }),
            frames: (k % 5 != 0).then_some((1 + (k % 3) as u32, 4 + (k % 4) as u32)),
        }
    }

    /// Six sightings by two UAVs over three flights each.
    fn six_sightings() -> Vec<Observation> {
        let c = LatLon::new(49.4, 26.98);
        (0..6)
            .map(|k| {
                let p = destination(c, 60.0 * k as f64, 0.2);
                obs(
                    k,
                    p,
                    DefectClass::ALL[0],
                    0.5 + 0.05 * k as f64,
                    k % 2,
                    k % 3,
                )
            })
            .collect()
    }

    #[test]
    fn an_accumulator_stored_with_flight_strings_reads_as_hashes() {
        // `to_bytes` of `six_sightings` written by the V3 encoder (flights as (UAV, flight)
        // strings), as defects stored before V4 hold it.
        const V3: &str = "a3060000000000000e409a99999999190340000000000000e83f010000000000804640010000000000001440808574670000000000d88774670000000000aab2983233b3484086a87744e1fa3a403233333333b348407b14ae47e1fa3a4001010000000000000e400101060101000000000000e83f10686f7473706f745f73696e676c652d31000000000000e83f02723102643501167b22726762223a2267733a2f2f622f352e6a7067227d02027530027531060275300102663002753001026631027530010266320275310102663002753101026631027531010266320805916a5533b348406f4a8dcde0fa3a407062122033b34840214b8dcde0fa3a408573511633b348407d32f2dde0fa3a403ed5fb1033b3484040d6dd1de1fa3a403ed5fb1033b348408bddcec1e1fa3a40d403544633b348403edecec1e1fa3a40c8f2145033b348402cf769b1e1fa3a4005916a5533b3484083537e71e1fa3a40808574670000000000027530027230026430040816";
        let bytes: Vec<u8> = (0..V3.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&V3[i..i + 2], 16).unwrap())
            .collect();
        let old = DefectAccumulator::from_bytes(&bytes).unwrap();
        let o = six_sightings();
        let refs: Vec<&Observation> = o.iter().collect();
        let now = DefectAccumulator::from_members(&refs);
        assert_eq!(old, now);
        let mut want: Vec<u64> = (0..2)
            .flat_map(|u| (0..3).map(move |f| (u, f)))
            .map(|(u, f)| crate::evidence::flight_of(&format!("u{u}"), Some(&format!("f{f}"))))
            .collect();
        want.sort_unstable();
        assert_eq!(old.flights(), want.as_slice());
        assert_eq!(old.summary("D1").flight_count, 6);
        // Written again, it is V4 and reads back equal.
        assert_eq!(now.to_bytes()[0], ACC_V4);
        assert_eq!(DefectAccumulator::from_bytes(&now.to_bytes()).unwrap(), now);
    }

    #[test]
    fn an_accumulator_stored_as_json_with_flight_pairs_reads_as_hashes() {
        let o = six_sightings();
        let refs: Vec<&Observation> = o.iter().collect();
        let acc = DefectAccumulator::from_members(&refs);
        let mut json = serde_json::to_value(&acc).unwrap();
        // The JSON form before V4 kept the flights as [uav, flight] pairs, in any order.
        json["flights"] = serde_json::json!([
            ["u1", "f2"],
            ["u0", "f0"],
            ["u1", "f0"],
            ["u0", "f1"],
            ["u0", "f2"],
            ["u1", "f1"],
            ["u0", "f0"]
        ]);
        let old = DefectAccumulator::from_bytes(&serde_json::to_vec(&json).unwrap()).unwrap();
        assert_eq!(old.flights(), acc.flights());
        assert_eq!(old.summary("D1").flight_count, 6);
    }

    #[test]
    fn unsorted_flight_hashes_are_refused() {
        let o = six_sightings();
        let refs: Vec<&Observation> = o.iter().collect();
        let mut acc = DefectAccumulator::from_members(&refs);
        acc.flights.reverse();
        assert_eq!(
            DefectAccumulator::from_bytes(&acc.to_bytes()),
            Err(AccumulatorDecodeError("flights not sorted"))
        );
    }

    proptest! {
        #[test]
        fn incremental_summary_equals_merge_cluster(
            parts in prop::collection::vec((0.0f64..360.0, 0.0f64..1.5, 0usize..4, prop_oneof![Just(0.0), 0.0f64..1.0], 0usize..3, 0usize..4), 1..25),
            split in 0usize..25,
        ) {
            let a = LatLon::new(49.4, 26.98);
            let members: Vec<Observation> = parts
                .iter()
                .enumerate()
                .map(|(k, &(b, d, c, conf, u, f))| obs(k, destination(a, b, d), DefectClass::ALL[c], conf, u, f))
                .collect();
            let refs: Vec<&Observation> = members.iter().collect();
            let batch = merge_cluster(&refs);
            // Two halves accumulated separately, then merged: as a report joining, or two
            // defects merging.
            let cut = 1 + split % refs.len();
            let mut acc = DefectAccumulator::from_members(&refs[..cut]);
            if cut < refs.len() {
                acc.merge(&DefectAccumulator::from_members(&refs[cut..]));
            }
            let inc = acc.summary(&batch.id);
            prop_assert_eq!(acc.derived_id("s"), batch.id.clone());
            prop_assert_eq!(inc.class, batch.class);
            prop_assert_eq!(&inc.label, &batch.label);
            prop_assert_eq!(&inc.class_histogram, &batch.class_histogram);
            prop_assert_eq!(inc.observation_count, batch.observation_count);
            prop_assert_eq!((inc.flight_count, inc.uav_count), (batch.flight_count, batch.uav_count));
            prop_assert_eq!((inc.first_seen, inc.last_seen), (batch.first_seen, batch.last_seen));
            prop_assert_eq!(inc.temp_peak_c, batch.temp_peak_c);
            prop_assert_eq!(&inc.media, &batch.media);
            prop_assert_eq!(inc.frames, batch.frames);
            prop_assert!((inc.conf_mean - batch.conf_mean).abs() < 1e-9);
            prop_assert!(haversine_m(inc.centroid, batch.centroid) < 1e-3);
            prop_assert!((inc.area_m2 - batch.area_m2).abs() < 1e-3 * batch.area_m2.max(1.0));
            // Stored and read back, in both encodings, it is the same accumulator.
            let bytes = acc.to_bytes();
            prop_assert_eq!(&DefectAccumulator::from_bytes(&bytes).unwrap(), &acc);
            // The JSON stored before is still read (serde_json parses floats to within an
            // ulp, not exactly: one reason the binary form replaced it).
            let json = serde_json::to_vec(&acc).unwrap();
            let old = DefectAccumulator::from_bytes(&json).unwrap();
            prop_assert_eq!(old.n, acc.n);
            prop_assert_eq!(&old.uavs, &acc.uavs);
            prop_assert!(haversine_m(old.weighted, acc.weighted) < 1e-6);
            prop_assert!(bytes.len() < json.len());
            // Any cut of the bytes is an error, never a panic or a different accumulator.
            let cut = split % bytes.len();
            prop_assert!(DefectAccumulator::from_bytes(&bytes[..cut]).is_err());
        }
    }
}
