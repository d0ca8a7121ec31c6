//! A site's coverage (where its flights looked) and each defect's evidence from it.
//!
//! Reports may carry `coverage_wgs84`, the ground their frames imaged. The site keeps every
//! polygon in the store; a replica reads, into a grid of cells beside its working set, the
//! polygons of the cells holding the defects it assesses (each cell once);
//! a defect's `flights_covering` is then the flights whose coverage contains its centroid,
//! together with the flights that saw it, and [`pvfleet_core::evidence::assess`] turns the
//! counts into `p_real` and a state. Coverage grows with flights flown, not with sightings.
//!
//! After every report the defects it touched and the live defects inside its coverage are
//! re-assessed (coverage that arrives before a defect was first seen counts as well: a
//! cell is read whole from the store). A `transient` defect is re-assessed only when it is seen again
//! (coverage alone cannot change its state, and a site flown over and over would otherwise
//! re-assess every glare it ever recorded); its `flights_covering` then catches up.

use crate::store::{CoverageRow, EvidenceRow};
use crate::store::{SiteTx, StoreError};
use pvfleet_core::evidence::{assess, Evidence, EvidenceCounts, EvidenceParams, EvidenceState};
use pvfleet_core::geodesy::{ring_contains, LatLon};
use pvfleet_core::merge::{DefectAccumulator, DefectSummary};
use std::collections::{HashMap, HashSet};

/// Grid cell of the coverage index, degrees (about 55 m of latitude).
const CELL_DEG: f64 = 0.0005;

pub use pvfleet_core::evidence::{flight_hash, flight_key};

/// A site's coverage polygons near the defects assessed, for "which flights imaged this
/// point": the cells [`CoverageIndex::read_cells`] read hold every polygon of the site that
/// meets them.
///
/// Each cell lists its polygons by flight ([`flight_hash`]es, sorted), so that counting the
/// flights that imaged a point beyond those that saw it walks the two sorted lists and
/// tests only the polygons of the other flights: a site flown over hundreds of times costs
/// a comparison per flight, not a point-in-polygon test per frame.
#[derive(Debug, Clone, Default)]
pub struct CoverageIndex {
    polygons: Vec<(Vec<LatLon>, [f64; 4])>,
    grid: HashMap<(i64, i64), Vec<FlightPolygons>>,
    /// `(consolidation_seq, idx)` of each polygon held.
    held: HashSet<(i64, i32)>,
    /// Cells read whole from the store.
    read: HashSet<(i64, i64)>,
}

/// One flight's polygons in a cell: its [`flight_hash`] and their indexes.
type FlightPolygons = (u64, Vec<u32>);

fn cell(lat: f64, lon: f64) -> (i64, i64) {
    (
        (lat / CELL_DEG).floor() as i64,
        (lon / CELL_DEG).floor() as i64,
    )
}

impl CoverageIndex {
    /// Adds a polygon (once: a polygon held already is skipped).
    pub fn add(&mut self, row: &CoverageRow) {
        if !self.held.insert((row.consolidation_seq, row.idx)) {
            return;
        }
        let flight = flight_hash(&row.flight_key);
        let mut ring = row.ring.clone();
        if ring.len() > 1 && ring.first() == ring.last() {
            ring.pop();
        }
        let b = row.bbox();
        let k = self.polygons.len() as u32;
        self.polygons.push((ring, b));
        let (lo, hi) = (cell(b[0], b[1]), cell(b[2], b[3]));
        for i in lo.0..=hi.0 {
            for j in lo.1..=hi.1 {
                let by_flight = self.grid.entry((i, j)).or_default();
                match by_flight.binary_search_by_key(&flight, |(f, _)| *f) {
                    Ok(at) => by_flight[at].1.push(k),
                    Err(at) => by_flight.insert(at, (flight, vec![k])),
                }
            }
        }
    }

    /// Reads from the store every polygon meeting the cells of these points that are not
    /// read yet: afterwards [`CoverageIndex::flights_at`] answers for each point.
    pub async fn read_cells(
        &mut self,
        tx: &mut impl SiteTx,
        site_id: &str,
        points: impl IntoIterator<Item = LatLon>,
    ) -> Result<(), StoreError> {
        let mut cells: Vec<(i64, i64)> = points
            .into_iter()
            .map(|p| cell(p.lat_deg, p.lon_deg))
            .filter(|c| !self.read.contains(c))
            .collect();
        cells.sort_unstable();
        cells.dedup();
        if cells.is_empty() {
            return Ok(());
        }
        // A hair wider than the cell: a polygon whose box ends on its edge is in it.
        let pad = CELL_DEG * 1e-6;
        let boxes: Vec<[f64; 4]> = cells
            .iter()
            .map(|&(i, j)| {
                [
                    i as f64 * CELL_DEG - pad,
                    j as f64 * CELL_DEG - pad,
                    (i + 1) as f64 * CELL_DEG + pad,
                    (j + 1) as f64 * CELL_DEG + pad,
                ]
            })
            .collect();
        for row in tx.coverage_in_boxes(site_id, &boxes).await? {
            self.add(&row);
        }
        self.read.extend(cells);
        Ok(())
    }

    /// Polygons held.
    pub fn len(&self) -> usize {
        self.polygons.len()
    }

    /// Whether no coverage is held.
    pub fn is_empty(&self) -> bool {
        self.polygons.is_empty()
    }

    /// An estimate of the heap it uses, bytes.
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        self.polygons
            .iter()
            .map(|p| size_of::<(Vec<LatLon>, [f64; 4])>() + p.0.len() * size_of::<LatLon>())
            .sum::<usize>()
            + self
                .grid
                .values()
                .map(|v| 40 + v.iter().map(|(_, ks)| 40 + 4 * ks.len()).sum::<usize>())
                .sum::<usize>()
            + self.held.capacity() * 13
            + self.read.capacity() * 17
    }

    /// The flights whose coverage contains `p`, among the polygons held (all of the site's
    /// once `p`'s cell is read), sorted.
    pub fn flights_at(&self, p: LatLon) -> Vec<u64> {
        let mut out = Vec::new();
        self.each_flight_at(p, &[], |f| out.push(f));
        out
    }

    /// How many flights' coverage contains `p` besides the flights in `seen` (sorted).
    pub fn flights_at_beyond(&self, p: LatLon, seen: &[u64]) -> u32 {
        let mut n = 0;
        self.each_flight_at(p, seen, |_| n += 1);
        n
    }

    fn each_flight_at(&self, p: LatLon, skip: &[u64], mut found: impl FnMut(u64)) {
        let Some(by_flight) = self.grid.get(&cell(p.lat_deg, p.lon_deg)) else {
            return;
        };
        let mut skip = skip.iter().peekable();
        for (flight, polygons) in by_flight {
            // Both lists are sorted: step `skip` up to this flight.
            while skip.next_if(|s| *s < flight).is_some() {}
            if skip.peek() == Some(&flight) {
                continue;
            }
            let inside = polygons.iter().any(|&k| {
                let (ring, b) = &self.polygons[k as usize];
                p.lat_deg >= b[0]
                    && p.lat_deg <= b[2]
                    && p.lon_deg >= b[1]
                    && p.lon_deg <= b[3]
                    && ring_contains(ring, p)
            });
            if inside {
                found(*flight);
            }
        }
    }
}

/// A defect's evidence from its accumulator (the flights that saw it, its frame counts)
/// and the site's coverage.
pub fn evidence_of(
    summary: &DefectSummary,
    acc: &DefectAccumulator,
    coverage: &CoverageIndex,
) -> Evidence {
    let seen = acc.flights();
    let covering = seen.len() as u32 + coverage.flights_at_beyond(summary.centroid, seen);
    let frames = summary.frames;
    assess(
        EvidenceCounts {
            flights_seen: seen.len() as u32,
            flights_covering: covering,
            framed_sightings: frames.sightings,
            frames_seen: frames.seen,
            frames_covering: frames.covering,
        },
        &EvidenceParams::for_class(summary.class),
    )
}

/// An evidence state change worth a journal event: `(defect, from, to, p_real)`.
pub type StateChange = (String, EvidenceState, EvidenceState, Option<f64>);

/// What [`assess_covered`] found: every assessed defect's state, and the changes among them.
#[derive(Debug, Default)]
pub struct Refreshed {
    /// Each assessed defect's state now.
    pub states: HashMap<String, EvidenceState>,
    /// The defects whose state changed.
    pub changes: Vec<StateChange>,
}

/// The evidence of the defects a change is about to write ([`assess_known`]): their rows
/// carry it with their summaries, so a touched defect row is written once, not once for
/// its summary and again for its evidence (an update of a defect row writes an entry into
/// each of its indexes: the costliest write of ingest).
#[derive(Debug, Default)]
pub struct Assessed {
    /// Per defect, in the order given to [`assess_known`]: the evidence its row carries.
    pub rows: Vec<EvidenceRow>,
    refreshed: Refreshed,
}

/// Assesses the defects about to be written (summaries with their accumulators at hand),
/// before their rows are: the caller writes [`Assessed::rows`] with them, then calls
/// [`assess_covered`].
#[tracing::instrument(name = "evidence", skip_all, fields(known = known.len()))]
pub async fn assess_known(
    tx: &mut impl SiteTx,
    site_id: &str,
    coverage: &mut CoverageIndex,
    known: &[(&DefectSummary, &DefectAccumulator)],
) -> Result<Assessed, StoreError> {
    let t0 = std::time::Instant::now();
    let mut refreshed = Refreshed::default();
    let rows = against_stored(tx, site_id, coverage, known, &mut refreshed)
        .await?
        .into_iter()
        .map(|(row, _)| row)
        .collect();
    tracing::debug!(t = ?t0.elapsed(), "known defects assessed");
    Ok(Assessed { rows, refreshed })
}

/// After [`assess_known`]'s defects are written with their evidence: assesses the live,
/// non-transient defects inside `new_coverage` that it did not (looked at, not seen),
/// writes the evidence of those whose evidence changed, and returns every state and change.
#[tracing::instrument(name = "evidence", skip_all, fields(known = known.rows.len(), coverage = new_coverage.len()))]
pub async fn assess_covered(
    tx: &mut impl SiteTx,
    site_id: &str,
    coverage: &mut CoverageIndex,
    known: Assessed,
    new_coverage: &[CoverageRow],
) -> Result<Refreshed, StoreError> {
    let Assessed {
        rows: known_rows,
        mut refreshed,
    } = known;
    if new_coverage.is_empty() {
        return Ok(refreshed);
    }
    let t0 = std::time::Instant::now();
    let known_ids: HashSet<&str> = known_rows.iter().map(|r| r.defect_id.as_str()).collect();
    // One box query over the whole new coverage (a report's frames are one stretch of its
    // flight), then the exact test against each polygon.
    let boxes: Vec<[f64; 4]> = new_coverage.iter().map(CoverageRow::bbox).collect();
    let all = boxes.iter().fold(boxes[0], |a, b| {
        [
            a[0].min(b[0]),
            a[1].min(b[1]),
            a[2].max(b[2]),
            a[3].max(b[3]),
        ]
    });
    let mut inside: Vec<String> = Vec::new();
    for (id, c) in tx.live_defects_in_box(site_id, all).await? {
        let covered = new_coverage.iter().zip(&boxes).any(|(row, b)| {
            c.lat_deg >= b[0]
                && c.lat_deg <= b[2]
                && c.lon_deg >= b[1]
                && c.lon_deg <= b[3]
                && ring_contains(&row.ring, c)
        });
        if covered && !known_ids.contains(id.as_str()) {
            inside.push(id);
        }
    }
    let t_box = t0.elapsed();
    if inside.is_empty() {
        return Ok(refreshed);
    }
    let accs = tx.accumulators(site_id, &inside).await?;
    let summaries: Vec<(DefectSummary, &DefectAccumulator)> = inside
        .iter()
        .filter_map(|id| accs.get(id).map(|a| (a.summary(id), a)))
        .collect();
    let summaries: Vec<(&DefectSummary, &DefectAccumulator)> =
        summaries.iter().map(|(s, a)| (s, *a)).collect();
    // Only what changed is written: a re-flight over a defect already counted changes nothing.
    let rows: Vec<EvidenceRow> = against_stored(tx, site_id, coverage, &summaries, &mut refreshed)
        .await?
        .into_iter()
        .filter_map(|(row, unchanged)| (!unchanged).then_some(row))
        .collect();
    tx.set_evidence(site_id, &rows).await?;
    // Where the evidence step's time goes, cumulative (`pvfleet::fleet=debug`).
    tracing::debug!(
        inside = inside.len(),
        polygons = coverage.len(),
        ?t_box,
        t_written = ?t0.elapsed(),
        written = rows.len(),
        "covered defects assessed"
    );
    Ok(refreshed)
}

/// Assesses these defects against the coverage (reading the cells they lie in) and reads
/// their stored evidence: each one's row, and whether it equals the stored one; records
/// the states in `refreshed`, and the state changes.
async fn against_stored(
    tx: &mut impl SiteTx,
    site_id: &str,
    coverage: &mut CoverageIndex,
    defects: &[(&DefectSummary, &DefectAccumulator)],
    refreshed: &mut Refreshed,
) -> Result<Vec<(EvidenceRow, bool)>, StoreError> {
    coverage
        .read_cells(tx, site_id, defects.iter().map(|(s, _)| s.centroid))
        .await?;
    let assessed: Vec<(String, Evidence)> = defects
        .iter()
        .map(|(s, a)| (s.id.clone(), evidence_of(s, a, coverage)))
        .collect();
    let ids: Vec<String> = assessed.iter().map(|(id, _)| id.clone()).collect();
    let before = tx.evidence_states(site_id, &ids).await?;
    Ok(assessed
        .iter()
        .map(|(id, e)| {
            let stored = before.get(id);
            let was = stored
                .and_then(|s| EvidenceState::from_name(s.state))
                .unwrap_or(EvidenceState::Unconfirmed);
            if was != e.state {
                refreshed.changes.push((id.clone(), was, e.state, e.p_real));
            }
            refreshed.states.insert(id.clone(), e.state);
            let unchanged = stored.is_some_and(|s| {
                s.state == e.state.name()
                    && match (s.p_real, e.p_real) {
                        (Some(a), Some(b)) => (a - b).abs() < 1e-12,
                        (None, None) => true,
                        _ => false,
                    }
                    // Stored 0 (never written) reads as covered by the sighting flights.
                    && s.flights_covering.max(e.flights_seen as i32) == e.flights_covering as i32
            });
            let row = EvidenceRow {
                defect_id: id.clone(),
                state: e.state.name(),
                p_real: e.p_real,
                flights_covering: e.flights_covering as i32,
            };
            (row, unchanged)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvfleet_core::geodesy::destination;

    fn square(c: LatLon, half: f64, key: &str, seq: i64) -> CoverageRow {
        CoverageRow {
            consolidation_seq: seq,
            idx: 0,
            flight_key: key.into(),
            ring: [45.0, 135.0, 225.0, 315.0]
                .iter()
                .map(|b| destination(c, *b, half * std::f64::consts::SQRT_2))
                .collect(),
        }
    }

    #[test]
    fn flights_covering_a_point_are_found_once_each() {
        let a = LatLon::new(49.4, 26.98);
        let mut idx = CoverageIndex::default();
        idx.add(&square(a, 30.0, "u1\u{1f}f1", 1));
        idx.add(&square(destination(a, 90.0, 20.0), 30.0, "u1\u{1f}f1", 2));
        idx.add(&square(a, 100.0, "u2\u{1f}f1", 3));
        idx.add(&square(destination(a, 0.0, 500.0), 30.0, "u3\u{1f}f1", 4));
        let (u1, u2, u3) = (
            flight_hash("u1\u{1f}f1"),
            flight_hash("u2\u{1f}f1"),
            flight_hash("u3\u{1f}f1"),
        );
        let mut both = vec![u1, u2];
        both.sort_unstable();
        assert_eq!(idx.flights_at(a), both);
        assert!(idx.flights_at(destination(a, 180.0, 200.0)).is_empty());
        assert_eq!(idx.flights_at(destination(a, 0.0, 500.0)), [u3]);
        assert_eq!(idx.len(), 4);
        // Beyond the flights that saw it: only the others count.
        assert_eq!(idx.flights_at_beyond(a, &[]), 2);
        assert_eq!(idx.flights_at_beyond(a, &[u1]), 1);
        assert_eq!(idx.flights_at_beyond(a, &both), 0);
        let mut unrelated = vec![u3, u1 ^ 1, u2 ^ 1];
        unrelated.sort_unstable();
        assert_eq!(idx.flights_at_beyond(a, &unrelated), 2);
    }

    #[test]
    fn flight_keys_keep_uav_and_flight_apart() {
        assert_ne!(flight_key("u", None), flight_key("u", Some("f")));
        assert_ne!(flight_key("u1", Some("f")), flight_key("u2", Some("f")));
        assert_eq!(flight_key("u", Some("f")), flight_key("u", Some("f")));
    }
}
