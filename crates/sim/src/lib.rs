//! # pvfleet-sim
//!
//! A seeded simulator of what a fleet sees on a plant, with the ground truth kept, and the
//! scores that say how well consolidation recovered the truth. Pure: no I/O.
//!
//! The plant is a module layout (synthetic rows of 2.0 m × 1.0 m modules, or a real one
//! such as the Pampa KML). Ground-truth defects sit on random modules, a share of them in
//! pairs on modules adjacent across the row (centres about 1.05 m apart, the case where
//! eps = 1 m chains). Several UAVs fly several flights; each flight sees each defect with a
//! probability, reports it once after onboard de-duplication (sometimes twice: a fragment
//! the onboard step did not merge), with Gaussian position error of the flight's accuracy
//! (RTK or not), plus glare false alarms at random places.

pub mod eval;
pub mod flight;
pub mod plot;

use pvfleet_core::geodesy::{destination, LatLon, LocalFrame};
use pvfleet_core::layout::{Module, ModuleLayout};

/// The workspace's seedable generator (SplitMix64).
pub use pvfleet_core::rng::Rng;

/// A synthetic block of a plant: `rows` rows of tables, each table `tiers` modules high
/// (north–south, 1.0 m modules with 5 cm gaps) and `cols` modules wide (2.0 m, 2 cm gaps),
/// tables 4 m apart north–south. Module ids read `R{row}-T{tier}-C{col}`.
pub fn synthetic_layout(origin: LatLon, rows: usize, tiers: usize, cols: usize) -> ModuleLayout {
    let f = LocalFrame::new(origin);
    let mut modules = Vec::with_capacity(rows * tiers * cols);
    for r in 0..rows {
        for t in 0..tiers {
            for c in 0..cols {
                let x = c as f64 * 2.02;
                let y = r as f64 * (tiers as f64 * 1.05 + 4.0) + t as f64 * 1.05;
                let ring = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)]
                    .iter()
                    .map(|(dx, dy)| f.to_geo((x + dx, y + dy)))
                    .collect();
                modules.push(Module::new(format!("R{r}-T{t}-C{c}"), ring));
            }
        }
    }
    ModuleLayout::new(modules).expect("a synthetic layout is valid")
}

/// What to simulate.
#[derive(Debug, Clone)]
pub struct SimConfig {
    /// Share of modules with a defect.
    pub defect_fraction: f64,
    /// Share of defects that get a companion on the module adjacent across the row.
    pub adjacent_pair_fraction: f64,
    /// UAVs.
    pub uavs: usize,
    /// Flights per UAV.
    pub flights_per_uav: usize,
    /// Probability that a flight reports a defect.
    pub p_detect: f64,
    /// Probability that a reported defect comes as two fragments.
    pub p_fragment: f64,
    /// Position error σ per axis, metres (RTK with attitude and terrain error ≈ 0.25).
    pub sigma_m: f64,
    /// Glare false alarms per flight.
    pub glare_per_flight: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            defect_fraction: 0.05,
            adjacent_pair_fraction: 0.3,
            uavs: 3,
            flights_per_uav: 3,
            p_detect: 0.9,
            p_fragment: 0.15,
            sigma_m: 0.25,
            glare_per_flight: 10,
            seed: 1,
        }
    }
}

/// One simulated detection with its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SimObservation {
    /// Reported centroid.
    pub centroid: LatLon,
    /// The true defect it sees; `None` for a glare false alarm.
    pub truth: Option<u32>,
    /// Which flight (and so which report) it came in.
    pub flight: usize,
}

/// A ground-truth defect.
#[derive(Debug, Clone, PartialEq)]
pub struct TrueDefect {
    /// Module index in the layout.
    pub module: u32,
    /// Where on the module.
    pub position: LatLon,
}

fn module_frame(m: &Module) -> (LocalFrame, f64, f64, f64, f64) {
    let f = LocalFrame::new(m.ring[0]);
    let pts: Vec<(f64, f64)> = m.ring.iter().map(|p| f.to_local(*p)).collect();
    let (x0, x1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (y0, y1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    (f, x0, x1, y0, y1)
}

/// A random point well inside a module (10 cm from its edges).
fn point_on(m: &Module, rng: &mut Rng) -> LatLon {
    let (f, x0, x1, y0, y1) = module_frame(m);
    let x = x0 + 0.1 + rng.unit() * (x1 - x0 - 0.2).max(0.0);
    let y = y0 + 0.1 + rng.unit() * (y1 - y0 - 0.2).max(0.0);
    f.to_geo((x, y))
}

/// Ground truth and every flight's reported detections.
pub fn simulate(layout: &ModuleLayout, cfg: &SimConfig) -> (Vec<TrueDefect>, Vec<SimObservation>) {
    let mut rng = Rng(cfg.seed);
    let modules = layout.modules();
    let n_defects = ((modules.len() as f64) * cfg.defect_fraction).round() as usize;
    let mut taken = vec![false; modules.len()];
    let mut truth = Vec::new();
    while truth.len() < n_defects {
        let m = rng.below(modules.len());
        if taken[m] {
            continue;
        }
        taken[m] = true;
        let position = point_on(&modules[m], &mut rng);
        truth.push(TrueDefect {
            module: m as u32,
            position,
        });
        if rng.unit() < cfg.adjacent_pair_fraction {
            // The neighbour across the row: the module just north, if the layout has one.
            let probe = destination(
                pvfleet_core::geodesy::polygon_centroid(&modules[m].ring).unwrap(),
                0.0,
                1.05,
            );
            if let Some(n) = layout.locate(probe) {
                if !taken[n as usize] {
                    taken[n as usize] = true;
                    let position = point_on(&modules[n as usize], &mut rng);
                    truth.push(TrueDefect {
                        module: n,
                        position,
                    });
                }
            }
        }
    }
    let extent = {
        let f = LocalFrame::new(modules[0].ring[0]);
        modules.iter().flat_map(|m| m.ring.iter()).fold(
            (f64::MAX, f64::MIN, f64::MAX, f64::MIN),
            |a, p| {
                let (x, y) = f.to_local(*p);
                (a.0.min(x), a.1.max(x), a.2.min(y), a.3.max(y))
            },
        )
    };
    let f0 = LocalFrame::new(modules[0].ring[0]);
    let mut obs = Vec::new();
    let jitter = |p: LatLon, rng: &mut Rng, s: f64| {
        let f = LocalFrame::new(p);
        f.to_geo((rng.gauss() * s, rng.gauss() * s))
    };
    for flight in 0..cfg.uavs * cfg.flights_per_uav {
        for (k, d) in truth.iter().enumerate() {
            if rng.unit() >= cfg.p_detect {
                continue;
            }
            let parts = if rng.unit() < cfg.p_fragment { 2 } else { 1 };
            for _ in 0..parts {
                obs.push(SimObservation {
                    centroid: jitter(d.position, &mut rng, cfg.sigma_m),
                    truth: Some(k as u32),
                    flight,
                });
            }
        }
        for _ in 0..cfg.glare_per_flight {
            let x = extent.0 + rng.unit() * (extent.1 - extent.0);
            let y = extent.2 + rng.unit() * (extent.3 - extent.2);
            obs.push(SimObservation {
                centroid: f0.to_geo((x, y)),
                truth: None,
                flight,
            });
        }
    }
    (truth, obs)
}

/// How well a clustering recovered the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scores {
    /// True defects seen at least once.
    pub seen: usize,
    /// Clusters (defect records) produced.
    pub clusters: usize,
    /// Share of seen true defects that are the majority of some cluster.
    pub recall: f64,
    /// Extra records: clusters whose majority is a true defect already counted.
    pub duplicates_left: usize,
    /// Over-merges: records that hold most of the sightings of two or more true defects
    /// (two real defects listed as one; the second is lost to recall as well).
    pub over_merges: usize,
    /// Records that hold any sighting of a second true defect (a stray sighting assigned to
    /// its neighbour's record; both defects may still be listed).
    pub mixed_records: usize,
    /// Clusters made of glare only.
    pub false_alarms: usize,
}

/// Scores `labels` (one per observation) against the truth.
pub fn score(obs: &[SimObservation], labels: &[u32], n_truth: usize) -> Scores {
    use std::collections::{BTreeMap, HashSet};
    let mut clusters: BTreeMap<u32, Vec<Option<u32>>> = BTreeMap::new();
    for (o, &l) in obs.iter().zip(labels) {
        clusters.entry(l).or_default().push(o.truth);
    }
    let seen: HashSet<u32> = obs.iter().filter_map(|o| o.truth).collect();
    let mut found: HashSet<u32> = HashSet::new();
    let (mut duplicates_left, mut mixed_records, mut false_alarms) = (0, 0, 0);
    // Each true defect's home: the record holding most of its sightings (ties: lowest).
    let mut per_truth: BTreeMap<u32, BTreeMap<u32, usize>> = BTreeMap::new();
    for (o, &l) in obs.iter().zip(labels) {
        if let Some(t) = o.truth {
            *per_truth.entry(t).or_default().entry(l).or_default() += 1;
        }
    }
    let mut homes: BTreeMap<u32, usize> = BTreeMap::new();
    for records in per_truth.values() {
        let home = records
            .iter()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
            .map(|x| *x.0)
            .expect("a seen defect has a record");
        *homes.entry(home).or_default() += 1;
    }
    let over_merges = homes.values().filter(|&&n| n >= 2).count();
    for members in clusters.values() {
        let mut counts: BTreeMap<u32, usize> = BTreeMap::new();
        for t in members.iter().flatten() {
            *counts.entry(*t).or_default() += 1;
        }
        if counts.is_empty() {
            false_alarms += 1;
            continue;
        }
        if counts.len() > 1 {
            mixed_records += 1;
        }
        let major = counts
            .iter()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
            .map(|x| *x.0)
            .unwrap();
        if !found.insert(major) {
            duplicates_left += 1;
        }
    }
    let _ = n_truth;
    Scores {
        seen: seen.len(),
        clusters: clusters.len(),
        recall: found.len() as f64 / seen.len().max(1) as f64,
        duplicates_left,
        over_merges,
        mixed_records,
        false_alarms,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulation_is_deterministic_and_keeps_its_truth() {
        let layout = synthetic_layout(LatLon::new(49.4, 26.98), 4, 2, 20);
        let cfg = SimConfig::default();
        let (t1, o1) = simulate(&layout, &cfg);
        let (t2, o2) = simulate(&layout, &cfg);
        assert_eq!(t1, t2);
        assert_eq!(o1, o2);
        assert!(!t1.is_empty());
        // Every true observation lies near its defect.
        for o in &o1 {
            if let Some(t) = o.truth {
                assert!(
                    pvfleet_core::geodesy::haversine_m(o.centroid, t1[t as usize].position)
                        < 6.0 * cfg.sigma_m + 0.01
                );
            }
        }
    }

    #[test]
    fn scores_count_what_they_say() {
        let o = |t: Option<u32>| SimObservation {
            centroid: LatLon::new(0.0, 0.0),
            truth: t,
            flight: 0,
        };
        let obs = vec![
            o(Some(0)),
            o(Some(0)),
            o(Some(1)),
            o(Some(0)),
            o(None),
            o(Some(2)),
        ];
        // Cluster 0 merges truths 0 and 1 (an over-merge that hides truth 1); cluster 1 is a
        // second record of truth 0; cluster 2 is glare; cluster 3 is truth 2.
        let s = score(&obs, &[0, 0, 0, 1, 2, 3], 3);
        assert_eq!((s.clusters, s.over_merges, s.false_alarms), (4, 1, 1));
        assert_eq!((s.duplicates_left, s.mixed_records), (1, 1));
        assert!(
            (s.recall - 2.0 / 3.0).abs() < 1e-12,
            "truth 1 was lost in the merge"
        );
        // A stray sighting of truth 1 in truth 0's record mixes it, but truth 1 keeps its
        // own record: no over-merge, nothing lost.
        let obs = vec![o(Some(0)), o(Some(0)), o(Some(1)), o(Some(1)), o(Some(1))];
        let s = score(&obs, &[0, 0, 0, 1, 1], 2);
        assert_eq!((s.over_merges, s.mixed_records, s.recall), (0, 1, 1.0));
    }
}
