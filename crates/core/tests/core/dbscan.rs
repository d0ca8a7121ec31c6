//! Haversine DBSCAN: against scikit-learn on a committed fixture, against the brute-force
//! reference on random inputs, and on the places where grids usually break.

use proptest::prelude::*;
use pvfleet_core::dbscan::{
    dbscan_bruteforce, dbscan_haversine, same_partition, Clustering, DbscanParams, PointKind,
};
use pvfleet_core::geodesy::{destination, haversine_m, LatLon, MEAN_EARTH_RADIUS_M};

struct Fixture {
    points: Vec<LatLon>,
    /// Per parameter set: (params, sklearn labels, sklearn core flags).
    runs: Vec<(DbscanParams, Vec<i64>, Vec<bool>)>,
}

fn fixture() -> Fixture {
    let text = include_str!("../fixtures/dbscan_sklearn.csv");
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let sets: Vec<DbscanParams> = header[2..]
        .chunks(2)
        .map(|c| {
            let name = c[0].trim_end_matches("_label");
            let (eps, min) = name.trim_start_matches("eps").split_once("_min").unwrap();
            DbscanParams {
                eps_m: eps.parse().unwrap(),
                min_pts: min.parse().unwrap(),
            }
        })
        .collect();
    let mut points = Vec::new();
    let mut runs: Vec<(DbscanParams, Vec<i64>, Vec<bool>)> =
        sets.iter().map(|p| (*p, Vec::new(), Vec::new())).collect();
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        points.push(LatLon::new(f[0].parse().unwrap(), f[1].parse().unwrap()));
        for (k, run) in runs.iter_mut().enumerate() {
            run.1.push(f[2 + 2 * k].parse().unwrap());
            run.2.push(f[3 + 2 * k] == "1");
        }
    }
    Fixture { points, runs }
}

/// scikit-learn's labels with each noise point turned into a cluster of its own.
fn sklearn_partition(labels: &[i64]) -> Vec<u32> {
    let max = labels.iter().copied().max().unwrap_or(-1);
    let mut next = (max + 1) as u32;
    labels
        .iter()
        .map(|&l| {
            if l < 0 {
                next += 1;
                next - 1
            } else {
                l as u32
            }
        })
        .collect()
}

#[test]
fn matches_scikit_learn_on_the_committed_fixture() {
    let fx = fixture();
    assert!(
        fx.points.len() >= 10_000,
        "the fixture holds {} points",
        fx.points.len()
    );
    for (params, sk_labels, sk_core) in &fx.runs {
        let ours = dbscan_haversine(&fx.points, *params).unwrap();
        // Core points agree exactly.
        for (i, &core) in sk_core.iter().enumerate() {
            assert_eq!(
                ours.kinds[i] == PointKind::Core,
                core,
                "core flag of point {i} at {params:?}"
            );
        }
        // Noise agrees exactly.
        for (i, &l) in sk_labels.iter().enumerate() {
            assert_eq!(
                ours.kinds[i] == PointKind::Noise,
                l < 0,
                "noise flag of point {i} at {params:?}"
            );
        }
        if params.min_pts <= 2 {
            // No border points can exist: the partitions must be identical.
            assert!(
                same_partition(&ours.labels, &sklearn_partition(sk_labels)),
                "{params:?}"
            );
        } else {
            // Core points form the same clusters; a border point may be claimed by either
            // neighbouring cluster (scikit-learn takes the first to reach it), but must sit
            // within ε of a core point of the cluster it joined.
            let core_idx: Vec<usize> = (0..sk_core.len()).filter(|&i| sk_core[i]).collect();
            let ours_core: Vec<u32> = core_idx.iter().map(|&i| ours.labels[i]).collect();
            let sk_core_labels: Vec<u32> = core_idx.iter().map(|&i| sk_labels[i] as u32).collect();
            assert!(same_partition(&ours_core, &sk_core_labels), "{params:?}");
            for i in 0..fx.points.len() {
                if ours.kinds[i] == PointKind::Border {
                    assert!(core_idx.iter().any(|&c| ours.labels[c] == ours.labels[i]
                        && haversine_m(fx.points[c], fx.points[i]) <= params.eps_m + 1e-9));
                }
            }
        }
    }
}

fn check_against_bruteforce(points: &[LatLon], params: DbscanParams) -> Result<(), TestCaseError> {
    let fast = dbscan_haversine(points, params).unwrap();
    let slow = dbscan_bruteforce(points, params);
    prop_assert_eq!(&fast.kinds, &slow.kinds);
    prop_assert!(same_partition(&fast.labels, &slow.labels));
    prop_assert_eq!(fast.n_clusters, slow.n_clusters);
    Ok(())
}

/// Points scattered around a few centres near `anchor`, in a box of `half_m`.
fn scattered(anchor: LatLon, seeds: &[(f64, f64, f64)], half_m: f64) -> Vec<LatLon> {
    seeds
        .iter()
        .map(|&(b, d, j)| {
            let c = destination(anchor, b, d * half_m);
            destination(c, j * 360.0, (j * 7.0).fract() * 1.5)
        })
        .collect()
}

fn anchors() -> impl Strategy<Value = LatLon> {
    prop_oneof![
        (-60.0f64..60.0, -180.0f64..180.0).prop_map(|(a, b)| LatLon::new(a, b)),
        // Across the antimeridian.
        (
            -70.0f64..70.0,
            prop_oneof![Just(180.0), Just(-180.0), Just(179.99999)]
        )
            .prop_map(|(a, b)| LatLon::new(a, b)),
        // Around the poles.
        (
            prop_oneof![Just(90.0), Just(-90.0), Just(89.99995)],
            -180.0f64..180.0
        )
            .prop_map(|(a, b)| LatLon::new(a, b)),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn equals_bruteforce_on_random_clustered_points(
        anchor in anchors(),
        seeds in prop::collection::vec((0.0f64..360.0, 0.0f64..1.0, 0.0f64..1.0), 0..300),
        half_m in 2.0f64..40.0,
        eps_m in 0.3f64..3.0,
        min_pts in 1usize..6,
    ) {
        let pts = scattered(anchor, &seeds, half_m);
        check_against_bruteforce(&pts, DbscanParams { eps_m, min_pts })?;
    }

    #[test]
    fn equals_bruteforce_on_degenerate_points(
        anchor in anchors(),
        cells in prop::collection::vec((0u8..6, 0u8..6, 1u8..4), 1..60),
        spacing in prop_oneof![Just(0.5f64), Just(1.0), Just(0.999), Just(1.001)],
        min_pts in 1usize..5,
    ) {
        // Points on a lattice at the spacing of eps (distances land on the threshold),
        // each repeated exactly 1-3 times.
        let mut pts = Vec::new();
        for &(x, y, reps) in &cells {
            let p = destination(destination(anchor, 90.0, x as f64 * spacing), 0.0, y as f64 * spacing);
            for _ in 0..reps {
                pts.push(p);
            }
        }
        check_against_bruteforce(&pts, DbscanParams { eps_m: 1.0, min_pts })?;
    }

    #[test]
    fn partition_does_not_depend_on_input_order(
        anchor in anchors(),
        seeds in prop::collection::vec((0.0f64..360.0, 0.0f64..1.0, 0.0f64..1.0), 1..200),
        rot in 0usize..200,
        min_pts in 1usize..5,
    ) {
        let pts = scattered(anchor, &seeds, 10.0);
        let params = DbscanParams { eps_m: 1.0, min_pts };
        let a = dbscan_haversine(&pts, params).unwrap();
        // Reverse and rotate, then map the labels back to the original order.
        let n = pts.len();
        let perm: Vec<usize> = (0..n).rev().cycle().skip(rot % n).take(n).collect();
        let shuffled: Vec<LatLon> = perm.iter().map(|&i| pts[i]).collect();
        let b = dbscan_haversine(&shuffled, params).unwrap();
        let mut back = vec![0u32; n];
        for (k, &i) in perm.iter().enumerate() {
            back[i] = b.labels[k];
        }
        prop_assert!(same_partition(&a.labels, &back));
    }
}

fn run(points: &[LatLon]) -> Clustering {
    dbscan_haversine(points, DbscanParams::default()).unwrap()
}

#[test]
fn pairs_across_the_antimeridian_cluster() {
    let a = LatLon::new(-16.5, 179.999_997);
    let b = destination(a, 90.0, 0.8);
    assert!(b.lon_deg < 0.0, "b is across the antimeridian: {b:?}");
    let c = run(&[a, b]);
    assert_eq!(c.labels[0], c.labels[1]);
    assert_eq!(c.n_clusters, 1);
}

#[test]
fn pairs_across_the_pole_cluster() {
    // 0.4 m from the pole on opposite meridians: 0.8 m apart.
    let lat = 90.0 - (0.4 / MEAN_EARTH_RADIUS_M).to_degrees();
    let c = run(&[
        LatLon::new(lat, 10.0),
        LatLon::new(lat, -170.0),
        LatLon::new(90.0, 0.0),
    ]);
    assert_eq!(c.n_clusters, 1);
    let c = run(&[LatLon::new(-lat, 10.0), LatLon::new(-lat, -170.0)]);
    assert_eq!(c.n_clusters, 1);
}

#[test]
fn noise_points_are_clusters_of_their_own() {
    let a = LatLon::new(49.4, 26.98);
    let pts = [a, destination(a, 0.0, 10.0), destination(a, 0.0, 20.0)];
    let c = run(&pts);
    assert_eq!(c.n_clusters, 3);
    assert!(c.kinds.iter().all(|k| *k == PointKind::Noise));
    assert_eq!(
        c.members().iter().map(Vec::len).collect::<Vec<_>>(),
        vec![1, 1, 1]
    );
}

#[test]
fn the_threshold_is_inclusive_like_scikit_learn() {
    let a = LatLon::new(10.0, 10.0);
    let b = destination(a, 0.0, 0.999_999);
    let far = destination(a, 0.0, 1.000_001);
    assert_eq!(run(&[a, b]).n_clusters, 1);
    assert_eq!(run(&[a, far]).n_clusters, 2);
}

#[test]
fn bad_parameters_and_points_are_refused() {
    let p = [LatLon::new(0.0, 0.0)];
    assert!(dbscan_haversine(
        &p,
        DbscanParams {
            eps_m: 0.0,
            min_pts: 2
        }
    )
    .is_err());
    assert!(dbscan_haversine(
        &p,
        DbscanParams {
            eps_m: f64::NAN,
            min_pts: 2
        }
    )
    .is_err());
    assert!(dbscan_haversine(
        &p,
        DbscanParams {
            eps_m: 1.0,
            min_pts: 0
        }
    )
    .is_err());
    let bad = [LatLon::new(91.0, 0.0)];
    assert!(dbscan_haversine(&bad, DbscanParams::default()).is_err());
    let empty = dbscan_haversine(&[], DbscanParams::default()).unwrap();
    assert_eq!(empty.n_clusters, 0);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(100))]

    #[test]
    fn grouped_equals_bruteforce_grouped(
        anchor in anchors(),
        seeds in prop::collection::vec((0.0f64..360.0, 0.0f64..1.0, 0.0f64..1.0, 0u32..4), 0..200),
        min_pts in 1usize..5,
    ) {
        let pts = scattered(anchor, &seeds.iter().map(|s| (s.0, s.1, s.2)).collect::<Vec<_>>(), 8.0);
        let groups: Vec<u32> = seeds.iter().map(|s| if s.3 == 3 { u32::MAX } else { s.3 }).collect();
        let params = DbscanParams { eps_m: 1.0, min_pts };
        let fast = pvfleet_core::dbscan::dbscan_haversine_grouped(&pts, Some(&groups), params).unwrap();
        let slow = pvfleet_core::dbscan::dbscan_bruteforce_grouped(&pts, Some(&groups), params);
        prop_assert_eq!(&fast.kinds, &slow.kinds);
        prop_assert!(same_partition(&fast.labels, &slow.labels));
        // No cluster spans two groups.
        for (i, j) in (0..pts.len()).flat_map(|i| (0..pts.len()).map(move |j| (i, j))) {
            if fast.labels[i] == fast.labels[j] && fast.kinds[i] == PointKind::Core && fast.kinds[j] == PointKind::Core {
                prop_assert_eq!(groups[i], groups[j]);
            }
        }
    }
}
