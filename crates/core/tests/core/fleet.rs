//! Incremental fleet consolidation equals batch DBSCAN after every report, with stable ids.

use chrono::{Duration, TimeZone, Utc};
use proptest::prelude::*;
use pvfleet_core::dbscan::{dbscan_haversine, same_partition, DbscanParams};
use pvfleet_core::fleet::{AssignmentStatus, FleetClustering, ObservationKey, Sighting};
use pvfleet_core::geodesy::{destination, haversine_m, LatLon};
use pvfleet_core::neighbourhood::ClosureSearch;
use pvfleet_core::split::SplitParams;
use std::collections::HashSet;

fn key(report: usize, det: usize) -> ObservationKey {
    ObservationKey {
        captured: Utc.with_ymd_and_hms(2025, 9, 1, 8, 0, 0).unwrap()
            + Duration::minutes(report as i64),
        uav: "u1".into(),
        report_key: format!("r{report}"),
        detection_id: format!("d{det}"),
    }
}

fn anchors() -> impl Strategy<Value = LatLon> {
    prop_oneof![
        (-60.0f64..60.0, -180.0f64..180.0).prop_map(|(a, b)| LatLon::new(a, b)),
        (-70.0f64..70.0, prop_oneof![Just(180.0), Just(-180.0)])
            .prop_map(|(a, b)| LatLon::new(a, b)),
        (prop_oneof![Just(90.0), Just(-89.99995)], -180.0f64..180.0)
            .prop_map(|(a, b)| LatLon::new(a, b)),
    ]
}

/// Runs the reports through the incremental engine, checking it against batch DBSCAN after
/// every report, and the id rules throughout.
fn check(reports: &[Vec<LatLon>], params: DbscanParams) -> Result<(), TestCaseError> {
    let mut fleet = FleetClustering::new("s1", params).unwrap();
    let mut all: Vec<LatLon> = Vec::new();
    let mut ever: HashSet<String> = HashSet::new();
    for (r, pts) in reports.iter().enumerate() {
        let batch: Vec<(LatLon, ObservationKey)> = pts
            .iter()
            .enumerate()
            .map(|(d, p)| (*p, key(r, d)))
            .collect();
        let before_live: HashSet<String> = fleet.live_defects().map(String::from).collect();
        let out = fleet.insert(&batch);
        all.extend(pts.iter().copied());
        prop_assert_eq!(out.assignments.len(), pts.len());
        let batch_result = dbscan_haversine(&all, params).unwrap();
        prop_assert_eq!(&fleet.kinds(), &batch_result.kinds);
        prop_assert!(
            same_partition(&fleet.labels(), &batch_result.labels),
            "partition differs after report {}",
            r
        );
        // Statuses tell the truth.
        for a in &out.assignments {
            match a.status {
                AssignmentStatus::New => prop_assert!(!before_live.contains(&a.defect_id)),
                AssignmentStatus::Joined | AssignmentStatus::Merged => {
                    prop_assert!(before_live.contains(&a.defect_id))
                }
            }
        }
        // Merges keep the older id: the survivor existed before.
        for m in &out.merges {
            prop_assert!(before_live.contains(&m.into));
            prop_assert_eq!(fleet.resolve(&m.from), fleet.resolve(&m.into));
        }
        // Every id ever handed out still resolves to a live defect; ids are never reused.
        let live: HashSet<String> = fleet.live_defects().map(String::from).collect();
        for a in &out.assignments {
            ever.insert(a.defect_id.clone());
        }
        for id in &ever {
            let to = fleet.resolve(id).map(String::from);
            prop_assert!(to.as_ref().is_some_and(|t| live.contains(t)), "{} lost", id);
        }
        // A live defect not merged away keeps its id.
        let merged: HashSet<&String> = out.merges.iter().map(|m| &m.from).collect();
        for id in &before_live {
            prop_assert!(
                live.contains(id) || merged.contains(id),
                "{} vanished without a merge",
                id
            );
        }
        // Members agree with the labels.
        let members: usize = live.iter().map(|id| fleet.members(id).unwrap().len()).sum();
        prop_assert_eq!(members, all.len());
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(150))]

    #[test]
    fn incremental_equals_batch_on_random_report_sequences(
        anchor in anchors(),
        reports in prop::collection::vec(
            prop::collection::vec((0.0f64..360.0, 0.0f64..12.0), 0..25), 1..12),
        eps_m in 0.5f64..2.0,
        min_pts in 1usize..6,
    ) {
        let reports: Vec<Vec<LatLon>> = reports
            .iter()
            .map(|r| r.iter().map(|&(b, d)| destination(anchor, b, d)).collect())
            .collect();
        check(&reports, DbscanParams { eps_m, min_pts })?;
    }

    #[test]
    fn incremental_equals_batch_on_lattice_reports(
        anchor in anchors(),
        reports in prop::collection::vec(prop::collection::vec((0u8..6, 0u8..4), 1..10), 1..10),
        min_pts in 1usize..5,
    ) {
        // Defects on modules exactly eps apart, re-observed report after report.
        let reports: Vec<Vec<LatLon>> = reports
            .iter()
            .map(|r| r.iter().map(|&(x, y)| {
                destination(destination(anchor, 90.0, x as f64), 0.0, y as f64)
            }).collect())
            .collect();
        check(&reports, DbscanParams { eps_m: 1.0, min_pts })?;
    }
}

#[test]
fn a_bridge_merges_two_defects_and_the_oldest_id_survives() {
    let a = LatLon::new(49.4, 26.98);
    let mut fleet = FleetClustering::new("s1", DbscanParams::default()).unwrap();
    let first = fleet.insert(&[(a, key(0, 0)), (destination(a, 90.0, 0.5), key(0, 1))]);
    let b = destination(a, 90.0, 1.9);
    let second = fleet.insert(&[(b, key(1, 0)), (destination(b, 90.0, 0.5), key(1, 1))]);
    assert_ne!(
        first.assignments[0].defect_id,
        second.assignments[0].defect_id
    );
    assert!(second
        .assignments
        .iter()
        .all(|x| x.status == AssignmentStatus::New));
    // A detection between them bridges the two: one defect, with the first id.
    let bridge = fleet.insert(&[(destination(a, 90.0, 1.2), key(2, 0))]);
    let old = &first.assignments[0].defect_id;
    assert_eq!(&bridge.assignments[0].defect_id, old);
    assert_eq!(bridge.assignments[0].status, AssignmentStatus::Merged);
    assert_eq!(bridge.merges.len(), 1);
    assert_eq!(&bridge.merges[0].into, old);
    assert_eq!(
        fleet.resolve(&second.assignments[0].defect_id),
        Some(old.as_str())
    );
    assert_eq!(fleet.live_defects().count(), 1);
    assert_eq!(fleet.members(old).unwrap().len(), 5);
    // A later sighting just joins.
    let again = fleet.insert(&[(destination(a, 45.0, 0.2), key(3, 0))]);
    assert_eq!(again.assignments[0].status, AssignmentStatus::Joined);
    assert_eq!(&again.assignments[0].defect_id, old);
}

#[test]
fn the_same_report_and_detection_ids_from_two_uavs_or_sites_are_two_defects() {
    // Report ids are idempotency keys per UAV: two UAVs both send "r0"/"d0", far apart.
    let a = LatLon::new(49.4, 26.98);
    let b = destination(a, 90.0, 1100.0);
    let mut fleet = FleetClustering::new("s1", DbscanParams::default()).unwrap();
    let first = fleet.insert(&[(a, key(0, 0))]);
    let other_uav = ObservationKey {
        uav: "u2".into(),
        ..key(0, 0)
    };
    let second = fleet.insert(&[(b, other_uav.clone())]);
    assert_eq!(second.assignments[0].status, AssignmentStatus::New);
    assert_ne!(
        first.assignments[0].defect_id,
        second.assignments[0].defect_id
    );
    assert_eq!(fleet.live_defects().count(), 2);
    // The same UAV and report on another site: another id again.
    let mut elsewhere = FleetClustering::new("s2", DbscanParams::default()).unwrap();
    let third = elsewhere.insert(&[(a, key(0, 0))]);
    assert_ne!(
        third.assignments[0].defect_id,
        first.assignments[0].defect_id
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(80))]

    #[test]
    fn grouped_incremental_equals_grouped_batch(
        anchor in anchors(),
        reports in prop::collection::vec(
            prop::collection::vec((0.0f64..360.0, 0.0f64..8.0, 0u32..3), 0..20), 1..8),
        min_pts in 1usize..5,
    ) {
        let params = DbscanParams { eps_m: 1.0, min_pts };
        let mut fleet = FleetClustering::new("s1", params).unwrap();
        let (mut all, mut groups) = (Vec::new(), Vec::new());
        for (r, pts) in reports.iter().enumerate() {
            let batch: Vec<_> = pts
                .iter()
                .enumerate()
                .map(|(d, &(b, dist, g))| (destination(anchor, b, dist), key(r, d), g))
                .collect();
            fleet.insert_grouped(&batch);
            all.extend(batch.iter().map(|b| b.0));
            groups.extend(batch.iter().map(|b| b.2));
            let batch_result = pvfleet_core::dbscan::dbscan_haversine_grouped(&all, Some(&groups), params).unwrap();
            prop_assert_eq!(&fleet.kinds(), &batch_result.kinds);
            prop_assert!(same_partition(&fleet.labels(), &batch_result.labels));
        }
    }
}

#[test]
fn the_index_size_grows_with_the_observations_it_holds() {
    let mut fleet = FleetClustering::new("s1", DbscanParams::default()).unwrap();
    let empty = fleet.heap_bytes();
    let origin = LatLon::new(49.4, 26.98);
    let mut sizes = Vec::new();
    for r in 0..20 {
        let batch: Vec<(LatLon, ObservationKey)> = (0..50)
            .map(|d| {
                (
                    destination(origin, 90.0, 3.0 * (r * 50 + d) as f64),
                    key(r, d),
                )
            })
            .collect();
        fleet.insert(&batch);
        sizes.push(fleet.heap_bytes());
    }
    assert_eq!(fleet.len(), 1000);
    // At least the per-point vectors and keys, at most a few hundred bytes a point.
    let per_point = (sizes[19] - empty) as f64 / 1000.0;
    assert!(
        (60.0..600.0).contains(&per_point),
        "{per_point} bytes a point"
    );
    assert!(sizes.windows(2).all(|w| w[1] > w[0]), "{sizes:?}");
}

fn batch_split(all: &[Sighting], params: DbscanParams) -> Vec<u32> {
    pvfleet_core::fleet::batch_partition(all, params, Some(&SplitParams::default())).unwrap()
}

/// Report `r`'s sightings: each `(centre, bearing, distance, module half)` scattered around
/// one of `centres`, two modules per centre (the group when `module_aware`).
fn report_around(
    centres: &[LatLon],
    r: usize,
    pts: &[(usize, f64, f64, u32)],
    module_aware: bool,
    sigma_m: f64,
) -> Vec<Sighting> {
    pts.iter()
        .enumerate()
        .map(|(d, &(c, b, dist, m))| {
            let module = c as u32 * 2 + m;
            Sighting {
                at: destination(centres[c], b, dist),
                key: key(r, d),
                group: if module_aware {
                    module
                } else {
                    pvfleet_core::fleet::NO_GROUP
                },
                module: Some(module),
                sigma_m,
            }
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(60))]

    /// Incremental consolidation with the statistical split equals the batch reference
    /// after every report, and the id rules hold: every sighting's defect is live, an id
    /// once seen always resolves to a live defect, statuses tell the truth.
    #[test]
    fn split_incremental_equals_split_batch(
        anchor in anchors(),
        reports in prop::collection::vec(
            prop::collection::vec((0usize..3, 0.0f64..360.0, 0.0f64..0.6, 0u32..2), 0..16), 1..8),
        sigma in prop_oneof![Just(0.25), Just(0.5)],
        module_aware in any::<bool>(),
    ) {
        let params = DbscanParams { eps_m: 1.0, min_pts: 2 };
        let mut fleet = FleetClustering::with_split("s1", params, SplitParams::default()).unwrap();
        // Three defect sites 1.05 m apart along a row, each sighting scattered around one.
        let centres = [anchor, destination(anchor, 90.0, 1.05), destination(anchor, 90.0, 2.1)];
        let mut all: Vec<Sighting> = Vec::new();
        let mut ever: HashSet<String> = HashSet::new();
        for (r, pts) in reports.iter().enumerate() {
            let batch = report_around(&centres, r, pts, module_aware, sigma);
            let before_live: HashSet<String> = fleet.live_defects().map(String::from).collect();
            let out = fleet.insert_sightings(&batch);
            all.extend(batch.iter().cloned());
            prop_assert_eq!(out.assignments.len(), batch.len());
            prop_assert!(
                same_partition(&fleet.labels(), &batch_split(&all, params)),
                "partition differs after report {}", r
            );
            let live: HashSet<String> = fleet.live_defects().map(String::from).collect();
            for a in &out.assignments {
                prop_assert!(live.contains(&a.defect_id));
                if a.status != AssignmentStatus::New {
                    prop_assert!(before_live.contains(&a.defect_id));
                }
            }
            for m in &out.merges {
                prop_assert!(!live.contains(&m.from) || out.revived.contains(&m.from));
                prop_assert!(before_live.contains(&m.from));
            }
            for i in 0..all.len() as u32 {
                prop_assert!(live.contains(fleet.defect_of(i)));
            }
            ever.extend(out.assignments.iter().map(|a| a.defect_id.clone()));
            for id in &ever {
                let now = fleet.resolve(id);
                prop_assert!(now.is_some_and(|n| live.contains(n)), "{} resolves to {:?}", id, now);
            }
        }
    }
}

#[test]
fn a_split_keeps_the_older_defects_id_and_names_the_new_part_after_its_first_sighting() {
    let params = DbscanParams {
        eps_m: 1.0,
        min_pts: 2,
    };
    let mut fleet = FleetClustering::with_split("s1", params, SplitParams::default()).unwrap();
    let a = LatLon::new(49.4, 26.98);
    let b = destination(a, 0.0, 1.05);
    let sight = |p: LatLon, r: usize, d: usize| Sighting {
        at: p,
        key: key(r, d),
        group: pvfleet_core::fleet::NO_GROUP,
        module: None,
        sigma_m: 0.25,
    };
    // Flight 1 sees A twice and B once; B's one sighting chains into A's cluster.
    let first = fleet.insert_sightings(&[
        sight(a, 0, 0),
        sight(destination(a, 90.0, 0.1), 0, 1),
        sight(destination(b, 180.0, 0.4), 0, 2),
    ]);
    let a_id = first.assignments[0].defect_id.clone();
    assert!(
        first.assignments.iter().all(|x| x.defect_id == a_id),
        "{first:?}"
    );
    // Flights 2–4 see B well: it becomes a defect of its own, named after its first sighting.
    let mut out = Default::default();
    for r in 1..4 {
        out = fleet.insert_sightings(&[
            sight(destination(a, 180.0, 0.05 * r as f64), r, 0),
            sight(destination(b, 90.0, 0.05 * r as f64), r, 1),
            sight(destination(b, 0.0, 0.05 * r as f64), r, 2),
        ]);
        if !out.splits.is_empty() {
            break;
        }
    }
    assert_eq!(out.splits.len(), 1, "{out:?}");
    assert_eq!(out.splits[0].from, a_id);
    let b_id = fleet.defect_of(2).to_string();
    assert_ne!(b_id, a_id);
    assert_eq!(fleet.defect_of(0), a_id);
    assert_eq!(
        b_id,
        pvfleet_core::merge::defect_id("s1", "u1", "r0", "d2"),
        "the new part is named after its earliest sighting"
    );
    assert!(out
        .moves
        .iter()
        .any(|m| m.observation == 2 && m.into == b_id));
    assert_eq!(fleet.live_defects().count(), 2);
}

/// What the service's database does with an outcome: new rows get their assignment, merges
/// re-point every row of the absorbed defect, moves re-point one row.
fn apply(mirror: &mut Vec<String>, out: &pvfleet_core::fleet::InsertOutcome) {
    mirror.extend(out.assignments.iter().map(|a| a.defect_id.clone()));
    for m in &out.merges {
        for d in mirror.iter_mut() {
            if *d == m.from {
                *d = m.into.clone();
            }
        }
    }
    for mv in &out.moves {
        mirror[mv.observation as usize] = mv.into.clone();
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(60))]

    /// The outcome of every insert, applied as the service applies it to its rows, keeps
    /// the rows equal to the clustering, with the split and with saturation absorbing most
    /// sightings (a low per-cell bound forces it); every absorbed sighting is counted.
    #[test]
    fn outcomes_applied_as_the_store_does_track_the_clustering(
        anchor in anchors(),
        reports in prop::collection::vec(
            prop::collection::vec((0usize..3, 0.0f64..360.0, 0.0f64..0.5), 0..24), 1..10),
        per_cell in 2u32..6,
        split in any::<bool>(),
    ) {
        let params = DbscanParams { eps_m: 1.0, min_pts: 2 };
        let base = if split {
            FleetClustering::with_split("s1", params, SplitParams::default()).unwrap()
        } else {
            FleetClustering::new("s1", params).unwrap()
        };
        let mut fleet = base.with_saturation(per_cell);
        let centres = [anchor, destination(anchor, 90.0, 1.05), destination(anchor, 0.0, 0.7)];
        let mut mirror: Vec<String> = Vec::new();
        for (r, pts) in reports.iter().enumerate() {
            let batch: Vec<Sighting> = pts
                .iter()
                .enumerate()
                .map(|(d, &(c, b, dist))| Sighting {
                    at: destination(centres[c], b, dist),
                    key: key(r, d),
                    group: pvfleet_core::fleet::NO_GROUP,
                    module: None,
                    sigma_m: 0.25,
                })
                .collect();
            let out = fleet.insert_sightings(&batch);
            prop_assert_eq!(out.assignments.len(), batch.len());
            apply(&mut mirror, &out);
            prop_assert_eq!(mirror.len(), fleet.len());
            for (i, d) in mirror.iter().enumerate() {
                prop_assert_eq!(d.as_str(), fleet.defect_of(i as u32), "row {} after report {}", i, r);
            }
            let live: Vec<String> = fleet.live_defects().map(String::from).collect();
            let held: usize = live.iter().map(|id| fleet.members(id).unwrap().len()).sum();
            prop_assert_eq!(held, fleet.len());
        }
    }
}

#[test]
fn a_defect_seen_thousands_of_times_keeps_a_bounded_index() {
    let params = DbscanParams {
        eps_m: 1.0,
        min_pts: 2,
    };
    let mut fleet = FleetClustering::with_split("s1", params, SplitParams::default())
        .unwrap()
        .with_saturation(32);
    let a = LatLon::new(49.4, 26.98);
    let b = destination(a, 0.0, 1.05);
    // Deterministic scatter (σ ≈ 0.2 m) around two spots 1.05 m apart, 200 reports.
    let mut state = 7u64;
    let mut unit = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    for r in 0..200 {
        let batch: Vec<Sighting> = (0..20)
            .map(|d| {
                let spot = if d % 2 == 0 { a } else { b };
                let (u, v) = (unit(), unit());
                let radius = 0.2 * (-2.0 * u.ln()).sqrt();
                Sighting {
                    at: destination(spot, v * 360.0, radius),
                    key: key(r, d),
                    group: pvfleet_core::fleet::NO_GROUP,
                    module: None,
                    sigma_m: 0.25,
                }
            })
            .collect();
        fleet.insert_sightings(&batch);
    }
    assert_eq!(fleet.len(), 4000);
    assert!(
        fleet.indexed() < 1500,
        "{} of 4000 sightings indexed",
        fleet.indexed()
    );
    // Still two defects, each holding (almost) only its own spot's sightings.
    let live: Vec<String> = fleet.live_defects().map(String::from).collect();
    assert_eq!(live.len(), 2, "{live:?}");
    let of_a = fleet.defect_of(0).to_string();
    let wrong = (0..4000u32)
        .filter(|&i| (i % 2 == 0) != (fleet.defect_of(i) == of_a))
        .count();
    assert!(wrong < 80, "{wrong} of 4000 sightings on the other defect");
}

/// What a replica holds in the working-set design: whole ε-components of the site, with
/// the store's id (global sighting index) of each sighting it holds.
struct WorkingSet {
    clustering: FleetClustering,
    global: Vec<usize>,
    held: HashSet<usize>,
    search: ClosureSearch,
}

fn working_set(split: bool) -> WorkingSet {
    let params = DbscanParams {
        eps_m: 1.0,
        min_pts: 2,
    };
    let clustering = if split {
        FleetClustering::with_split("s1", params, SplitParams::default())
            .unwrap()
            .with_saturation(3)
    } else {
        FleetClustering::new("s1", params).unwrap()
    };
    WorkingSet {
        clustering,
        global: Vec::new(),
        held: HashSet::new(),
        search: ClosureSearch::new(1.0),
    }
}

impl WorkingSet {
    /// Loads what `batch` reaches and the set does not hold from a store of `rows` sightings
    /// (by global index), `row(g)` answering `(report, sighting)` or `None` for a row the
    /// store does not return, replayed report by report in the site's order. Returns the
    /// first local index loaded.
    fn load_reach<'a>(
        &mut self,
        batch: &[Sighting],
        rows: usize,
        row: impl Fn(usize) -> Option<(usize, &'a Sighting)>,
    ) -> u32 {
        let first = self.clustering.len() as u32;
        self.search.reach_from(batch.iter().map(|s| s.at));
        loop {
            let probes = self.search.probes();
            if probes.is_empty() {
                break;
            }
            let near: Vec<(i64, LatLon)> = (0..rows)
                .filter(|g| !self.held.contains(g))
                .filter_map(|g| row(g).map(|(_, s)| (g, s)))
                .filter(|(_, s)| probes.iter().any(|p| haversine_m(p.at, s.at) <= p.radius_m))
                .map(|(g, s)| (g as i64, s.at))
                .collect();
            self.search.offer(near);
        }
        let mut found: Vec<usize> = self
            .search
            .take_found()
            .iter()
            .map(|&g| g as usize)
            .collect();
        found.sort_unstable();
        let mut i = 0;
        while i < found.len() {
            let report = row(found[i]).expect("found rows were answered").0;
            let mut replay = Vec::new();
            while i < found.len() {
                let (r, s) = row(found[i]).expect("found rows were answered");
                if r != report {
                    break;
                }
                replay.push(s.clone());
                self.global.push(found[i]);
                self.held.insert(found[i]);
                i += 1;
            }
            self.clustering.insert_report(&replay, report as u64);
        }
        first
    }
}

/// Assignments, merges and splits, moves, touched: an outcome in comparable form.
type Canonical = (
    Vec<String>,
    Vec<(String, String)>,
    Vec<(usize, String)>,
    Vec<String>,
);

/// An outcome in global sighting indices, with its id lists sorted, for comparison.
fn canonical(out: &pvfleet_core::fleet::InsertOutcome, global: &[usize]) -> Canonical {
    let mut merges: Vec<(String, String)> = out
        .merges
        .iter()
        .map(|m| (m.from.clone(), m.into.clone()))
        .chain(out.splits.iter().map(|s| (s.into.clone(), s.from.clone())))
        .collect();
    merges.sort();
    let mut moves: Vec<(usize, String)> = out
        .moves
        .iter()
        .map(|m| (global[m.observation as usize], m.into.clone()))
        .collect();
    moves.sort();
    let mut touched = out.touched.clone();
    touched.extend(out.revived.iter().cloned());
    touched.sort();
    (
        out.assignments
            .iter()
            .map(|a| a.defect_id.clone())
            .collect(),
        merges,
        moves,
        touched,
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(80))]

    /// The working-set design gives every report the outcome the whole history gives: before
    /// each report the replica loads (from a store answering the search's probes) the
    /// components the report reaches that it does not hold, replayed in the site's order,
    /// and it may drop everything it holds between any two reports.
    #[test]
    fn a_working_set_of_whole_components_gives_the_whole_historys_outcomes(
        anchor in anchors(),
        reports in prop::collection::vec(
            (prop::collection::vec((0usize..4, 0.0f64..360.0, 0.0f64..0.9, 0u32..2), 0..14),
             any::<bool>()), 1..12),
        split in any::<bool>(),
        module_aware in any::<bool>(),
    ) {
        // Four spots along a row, two of them 1.05 m apart and two far off, so that reports
        // reach some components and not others.
        let centres = [
            anchor,
            destination(anchor, 90.0, 1.05),
            destination(anchor, 90.0, 6.0),
            destination(anchor, 0.0, 9.0),
        ];
        let mut whole = working_set(split).clustering;
        let mut ws = working_set(split);
        // The store: every sighting so far, with the report it came in.
        let mut stored: Vec<(usize, Sighting)> = Vec::new();
        for (r, (pts, drop_first)) in reports.iter().enumerate() {
            let batch = report_around(&centres, r, pts, module_aware, 0.25);
            if *drop_first {
                ws = working_set(split);
            }
            // Load what the report reaches and the replica does not hold.
            ws.load_reach(&batch, stored.len(), |g| Some((stored[g].0, &stored[g].1)));
            let base = stored.len();
            let expected = whole.insert_sightings(&batch);
            let global_whole: Vec<usize> = (0..base + batch.len()).collect();
            let got = ws.clustering.insert_report(&batch, r as u64);
            for (k, s) in batch.iter().enumerate() {
                ws.global.push(base + k);
                ws.held.insert(base + k);
                stored.push((r, s.clone()));
            }
            prop_assert_eq!(
                canonical(&got, &ws.global),
                canonical(&expected, &global_whole),
                "report {}", r
            );
            // Every sighting held has the defect the whole history gives it.
            for (local, &g) in ws.global.iter().enumerate() {
                prop_assert_eq!(ws.clustering.defect_of(local as u32), whole.defect_of(g as u32));
            }
        }
    }
}

/// A saturated clustering (two indexed sightings a fine cell, so most are absorbed), with
/// the split or without.
fn saturated(split: bool) -> FleetClustering {
    let params = DbscanParams {
        eps_m: 1.0,
        min_pts: 2,
    };
    let base = if split {
        FleetClustering::with_split("s1", params, SplitParams::default()).unwrap()
    } else {
        FleetClustering::new("s1", params).unwrap()
    };
    base.with_saturation(2)
}

/// One stored sighting as the service keeps it: its report, the sighting, the host it was
/// absorbed by (a global index) and its defect.
struct StoredSighting {
    report: usize,
    sighting: Sighting,
    host: Option<usize>,
    defect: String,
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(80))]

    /// Absorbed sightings left in the store: the replica's neighbour search never reads a
    /// sighting with a recorded host, the store moves absorbed rows with their hosts, and
    /// still every report gets the whole history's assignments and merges, every stored
    /// row the whole history's defect, and every recorded host the whole history's host.
    #[test]
    fn absorbed_sightings_left_in_the_store_keep_the_whole_historys_defects(
        anchor in anchors(),
        reports in prop::collection::vec(
            (prop::collection::vec((0usize..4, 0.0f64..360.0, 0.0f64..0.9, 0u32..2), 0..14),
             any::<bool>()), 1..20),
        split in any::<bool>(),
        module_aware in any::<bool>(),
    ) {
        // Three spots 0.6 and 0.7 m apart, so that clusters chain, split and move their
        // (hosting) sightings between defects, and one far off (counted when the test was
        // written: some 400 moves of absorbed rows the working set did not hold).
        let centres = [
            anchor,
            destination(anchor, 90.0, 0.6),
            destination(anchor, 90.0, 1.3),
            destination(anchor, 0.0, 9.0),
        ];
        let mut whole = saturated(split);
        let fresh = || WorkingSet {
            clustering: saturated(split),
            global: Vec::new(),
            held: HashSet::new(),
            search: ClosureSearch::new(1.0),
        };
        let mut ws = fresh();
        let mut store: Vec<StoredSighting> = Vec::new();
        let mut absorbed = 0usize;
        for (r, (pts, drop_first)) in reports.iter().enumerate() {
            let batch = report_around(&centres, r, pts, module_aware, 0.25);
            if *drop_first {
                ws = fresh();
            }
            // The store never answers with an absorbed row.
            let first = ws.load_reach(&batch, store.len(), |g| {
                let row = &store[g];
                row.host.is_none().then_some((row.report, &row.sighting))
            });
            // What the store read back was indexed, and indexed it stays.
            for local in first..ws.clustering.len() as u32 {
                prop_assert_eq!(ws.clustering.host_of(local), None);
            }
            let base = store.len();
            let local_base = ws.clustering.len() as u32;
            let expected = whole.insert_sightings(&batch);
            let got = ws.clustering.insert_report(&batch, r as u64);
            let global_whole: Vec<usize> = (0..base + batch.len()).collect();
            for k in 0..batch.len() {
                ws.global.push(base + k);
                ws.held.insert(base + k);
            }
            let (ga, gm, _, _) = canonical(&got, &ws.global);
            let (ea, em, _, _) = canonical(&expected, &global_whole);
            prop_assert_eq!(ga, ea, "assignments, report {}", r);
            prop_assert_eq!(gm, em, "merges and splits, report {}", r);
            // The store, as the service writes it: the rows with their hosts, merges
            // re-point, moves re-point a row and the rows it hosts.
            for (k, (s, a)) in batch.iter().zip(&got.assignments).enumerate() {
                let host = ws.clustering.host_of(local_base + k as u32).map(|h| ws.global[h as usize]);
                absorbed += usize::from(host.is_some());
                store.push(StoredSighting {
                    report: r,
                    sighting: s.clone(),
                    host,
                    defect: a.defect_id.clone(),
                });
            }
            for m in &got.merges {
                for row in store.iter_mut().filter(|row| row.defect == m.from) {
                    row.defect = m.into.clone();
                }
            }
            for mv in &got.moves {
                let g = ws.global[mv.observation as usize];
                store[g].defect = mv.into.clone();
                for row in store.iter_mut().filter(|row| row.host == Some(g)) {
                    row.defect = mv.into.clone();
                }
            }
            for (g, row) in store.iter().enumerate() {
                prop_assert_eq!(row.defect.as_str(), whole.defect_of(g as u32), "row {} after report {}", g, r);
                prop_assert_eq!(row.host, whole.host_of(g as u32).map(|h| h as usize), "host of row {}", g);
            }
        }
        // Up to 14 sightings a report within 0.9 m of four spots, two indexed a fine cell:
        // a long enough sequence absorbs.
        if store.len() > 120 {
            prop_assert!(absorbed > 0, "{} sightings, none absorbed", store.len());
        }
    }
}

#[test]
fn dense_reports_leave_most_sightings_absorbed_and_hosted() {
    // One spot seen 60 times: the whole history's hosts are earlier, indexed sightings.
    let mut fleet = saturated(true);
    let spot = LatLon::new(49.4, 26.98);
    for r in 0..60 {
        let batch: Vec<Sighting> = (0..5)
            .map(|d| Sighting {
                at: destination(spot, (r * 5 + d) as f64 * 47.0, 0.05 * (d as f64)),
                key: key(r, d),
                group: pvfleet_core::fleet::NO_GROUP,
                module: None,
                sigma_m: 0.25,
            })
            .collect();
        fleet.insert_sightings(&batch);
    }
    let hosts: Vec<Option<u32>> = (0..fleet.len() as u32).map(|i| fleet.host_of(i)).collect();
    let absorbed = hosts.iter().filter(|h| h.is_some()).count();
    assert!(absorbed > 250, "{absorbed} of 300 absorbed");
    for (i, h) in hosts.iter().enumerate() {
        if let Some(h) = *h {
            assert!((h as usize) < i, "host {h} of {i} comes first");
            assert_eq!(fleet.host_of(h), None, "a host is indexed");
            assert_eq!(fleet.defect_of(i as u32), fleet.defect_of(h));
        }
    }
}
