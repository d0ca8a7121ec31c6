//! The consolidation trade-off at fleet scale, on the synthetic block and on the real Pampa
//! layout (`tests/data/pampa-layout/`): first the service's consolidation (haversine DBSCAN
//! at ε = 1 m, min_pts 2, then the statistical split) without and with the layout imported,
//! against the targets; then every method over ε, for RTK and non-RTK accuracy. Prints the
//! markdown tables of docs/EVALUATION.md.
//!
//! `cargo run --release -p pvfleet-sim --bin consolidation-eval -- [LAYOUT.kml|LAYOUT.geojson]`
//! (with a file: only that layout). `-- --dense` prints only the saturation table instead:
//! the service's incremental consolidation on ground flown many times, at several
//! saturation levels.

use pvfleet_core::dbscan::{dbscan_haversine_grouped, DbscanParams};
use pvfleet_core::fleet::NO_GROUP;
use pvfleet_core::fleet::{batch_partition, ObservationKey, Sighting};
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::split::SplitParams;
use pvfleet_sim::{score, simulate, synthetic_layout, SimConfig};

#[derive(Clone, Copy)]
enum Mode {
    Plain,
    Linked,
    Split,
    Statistical { layout: bool, reports: bool },
}

/// One simulated run's sightings as the methods see them.
struct Sightings<'a> {
    pts: &'a [LatLon],
    /// The module each lies on ([`NO_GROUP`] off the layout).
    groups: &'a [u32],
    /// The flight (one report each) that carried it.
    flights: &'a [u32],
}

impl Sightings<'_> {
    /// Sighting `i` as the service holds it: keyed by its flight (one report a flight), its
    /// module as the split's prior when `layout`, with position error `sigma`.
    fn sighting(&self, i: usize, sigma: f64, layout: bool) -> Sighting {
        let g = self.groups[i];
        Sighting {
            at: self.pts[i],
            key: ObservationKey {
                captured: chrono::DateTime::UNIX_EPOCH,
                uav: String::new(),
                report_key: self.flights[i].to_string(),
                detection_id: i.to_string(),
            },
            group: NO_GROUP,
            module: (layout && g != NO_GROUP).then_some(g),
            sigma_m: sigma,
        }
    }
}

/// The service's consolidation on these sightings: grouped DBSCAN (plain linking), then
/// each cluster split with the stated σ, the modules as the prior when `layout`, and which
/// report carried which sighting when `reports` (each flight sends one report)
/// ([`batch_partition`], what the incremental engine reaches).
fn statistical(s: &Sightings, eps: f64, sigma: f64, layout: bool, reports: bool) -> Vec<u32> {
    let params = DbscanParams {
        eps_m: eps,
        min_pts: 2,
    };
    let sightings: Vec<Sighting> = (0..s.pts.len())
        .map(|i| s.sighting(i, sigma, layout))
        .collect();
    // Without reports: the split before it weighed them (positions and modules only).
    let split = SplitParams {
        reports,
        ..SplitParams::default()
    };
    batch_partition(&sightings, params, Some(&split)).expect("valid")
}

/// Splits each cluster by module where two or more modules each hold ≥ 2 of its sightings
/// and at least a quarter of them;
/// stray sightings (a module with one, or off the layout) join the nearest supported part.
fn split_by_module(pts: &[LatLon], groups: &[u32], labels: &[u32]) -> Vec<u32> {
    use std::collections::BTreeMap;
    let mut clusters: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (i, &l) in labels.iter().enumerate() {
        clusters.entry(l).or_default().push(i);
    }
    let mut out = labels.to_vec();
    let mut next = labels.iter().copied().max().map_or(0, |m| m + 1);
    for members in clusters.values() {
        let mut by_module: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for &i in members {
            by_module.entry(groups[i]).or_default().push(i);
        }
        let supported: Vec<(u32, LatLon)> = by_module
            .iter()
            .filter(|(g, v)| **g != NO_GROUP && v.len() >= 2 && v.len() * 4 >= members.len())
            .map(|(g, v)| {
                let n = v.len() as f64;
                (
                    *g,
                    LatLon::new(
                        v.iter().map(|&i| pts[i].lat_deg).sum::<f64>() / n,
                        v.iter().map(|&i| pts[i].lon_deg).sum::<f64>() / n,
                    ),
                )
            })
            .collect();
        if supported.len() < 2 {
            continue;
        }
        let ids: Vec<u32> = (0..supported.len())
            .map(|k| {
                if k == 0 {
                    out[members[0]]
                } else {
                    next + k as u32 - 1
                }
            })
            .collect();
        next += supported.len() as u32 - 1;
        for &i in members {
            let k = supported
                .iter()
                .position(|(g, _)| *g == groups[i])
                .unwrap_or_else(|| {
                    (0..supported.len())
                        .min_by(|&a, &b| {
                            pvfleet_core::geodesy::haversine_m(pts[i], supported[a].1).total_cmp(
                                &pvfleet_core::geodesy::haversine_m(pts[i], supported[b].1),
                            )
                        })
                        .expect("two or more")
                });
            out[i] = ids[k];
        }
    }
    out
}

/// Reads a layout file (KML or GeoJSON), or exits with one line.
fn read_layout(path: &str) -> ModuleLayout {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| {
        eprintln!("error: cannot read {path}: {e}");
        std::process::exit(1)
    });
    let l = if path.ends_with(".kml") {
        ModuleLayout::from_kml(&text)
    } else {
        ModuleLayout::from_geojson(&text)
    };
    l.unwrap_or_else(|e| {
        eprintln!("error: {path}: {e}");
        std::process::exit(1)
    })
}

/// One method's scores over seeds 1–5.
struct Runs(Vec<pvfleet_sim::Scores>);

impl Runs {
    /// Over seeds 1–5 of the default simulation at this accuracy.
    fn of(layout: &ModuleLayout, sigma: f64, labels: impl Fn(&Sightings) -> Vec<u32>) -> Runs {
        let cfg = SimConfig {
            sigma_m: sigma,
            ..SimConfig::default()
        };
        Runs::with(layout, &cfg, 1..=5, labels)
    }

    /// Over these seeds of this simulation (its seed replaced).
    fn with(
        layout: &ModuleLayout,
        base: &SimConfig,
        seeds: std::ops::RangeInclusive<u64>,
        mut labels: impl FnMut(&Sightings) -> Vec<u32>,
    ) -> Runs {
        Runs(
            seeds
                .map(|seed| {
                    let cfg = SimConfig { seed, ..*base };
                    let (truth, obs) = simulate(layout, &cfg);
                    let pts: Vec<LatLon> = obs.iter().map(|o| o.centroid).collect();
                    let groups: Vec<u32> = pts
                        .iter()
                        .map(|p| layout.locate(*p).unwrap_or(NO_GROUP))
                        .collect();
                    let flights: Vec<u32> = obs.iter().map(|o| o.flight as u32).collect();
                    let s = Sightings {
                        pts: &pts,
                        groups: &groups,
                        flights: &flights,
                    };
                    score(&obs, &labels(&s), truth.len())
                })
                .collect(),
        )
    }
    fn mean(&self, f: impl Fn(&pvfleet_sim::Scores) -> f64) -> f64 {
        self.0.iter().map(&f).sum::<f64>() / self.0.len() as f64
    }
    /// `mean [min–max]` of a per-seed figure.
    fn spread(&self, f: impl Fn(&pvfleet_sim::Scores) -> f64, digits: usize) -> String {
        let v: Vec<f64> = self.0.iter().map(&f).collect();
        let lo = v.iter().copied().fold(f64::MAX, f64::min);
        let hi = v.iter().copied().fold(f64::MIN, f64::max);
        format!("{:.digits$} [{lo:.digits$}–{hi:.digits$}]", self.mean(&f))
    }
    /// `mean ± standard error` of a per-seed figure.
    fn mean_se(&self, f: impl Fn(&pvfleet_sim::Scores) -> f64, digits: usize) -> String {
        let v: Vec<f64> = self.0.iter().map(&f).collect();
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        format!("{m:.digits$} ± {:.digits$}", (var / n).sqrt())
    }
}

fn share(n: usize, s: &pvfleet_sim::Scores) -> f64 {
    100.0 * n as f64 / s.seen.max(1) as f64
}

/// The targets table: the service's consolidation, each plant without and with its layout.
fn targets(plants: &[(String, ModuleLayout)]) {
    println!("| plant | layout | accuracy | defect records | unique-defect recall | duplicates (% of true defects) | over-merges (%) | records with a stray sighting | glare records | targets |");
    println!("|---|---|---|---:|---:|---:|---:|---:|---:|---|");
    for (name, layout) in plants {
        for (acc, sigma) in [("RTK (σ 0.25 m)", 0.25), ("no RTK (σ 1.0 m)", 1.0)] {
            for with_layout in [false, true] {
                let runs = Runs::of(layout, sigma, |s| {
                    statistical(s, 1.0, sigma, with_layout, true)
                });
                let recall = runs.mean(|s| s.recall);
                let dup = runs.mean(|s| share(s.duplicates_left, s));
                let over = runs.mean(|s| share(s.over_merges, s));
                let verdict = if sigma > 0.5 {
                    "reported (no target)".to_string()
                } else {
                    let ok = |b: bool| if b { "met" } else { "**not met**" };
                    format!(
                        "recall {}, duplicates {}, over-merges {}",
                        ok(recall >= 0.98),
                        ok(dup <= 2.0),
                        ok(over <= 1.0)
                    )
                };
                println!(
                    "| {name} | {} | {acc} | {:.0} | {} | {} | {} | {:.1} | {:.1} | {verdict} |",
                    if with_layout {
                        "imported (prior)"
                    } else {
                        "none"
                    },
                    runs.mean(|s| s.clusters as f64),
                    runs.spread(|s| s.recall, 3),
                    runs.spread(|s| share(s.duplicates_left, s), 1),
                    runs.spread(|s| share(s.over_merges, s), 1),
                    runs.mean(|s| s.mixed_records as f64),
                    runs.mean(|s| s.false_alarms as f64),
                );
            }
        }
    }
}

fn main() {
    let arg = std::env::args().nth(1);
    if arg.as_deref() == Some("--dense") {
        dense();
        return;
    }
    let plants: Vec<(String, ModuleLayout)> = match &arg {
        Some(path) => vec![(
            path.rsplit('/').next().unwrap_or(path).to_string(),
            read_layout(path),
        )],
        None => vec![
            (
                "synthetic 40×2×30".to_string(),
                synthetic_layout(LatLon::new(49.4072, 26.9841), 40, 2, 30),
            ),
            (
                "Pampa BP-A-1 (real)".to_string(),
                read_layout(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../../tests/data/pampa-layout/Paneles_BP-A-1.kml"
                )),
            ),
        ],
    };
    println!(
        "5 % of modules defective, 30 % of defects with a companion on the adjacent module across the row; 3 UAVs × 3 flights, p(detect) 0.9, 15 % fragments, 10 glare false alarms per flight; seeds 1–5 (mean [min–max] over seeds)."
    );
    println!();
    println!(
        "### The service's consolidation against the targets (ε 1 m, min_pts 2, statistical split)"
    );
    println!();
    targets(&plants);
    println!();
    println!("### How the split holds when the fleet differs from its assumptions (RTK, ε 1 m, no layout)");
    println!();
    println!("The split assumes a fragment rate of 0.3 (`SplitParams::fragment_rate`); seeds 1–{SENSITIVITY_SEEDS}, mean ± standard error over seeds.");
    println!();
    sensitivity(&plants);
    for (name, layout) in &plants {
        println!();
        println!(
            "### Every method over ε: {name} ({} modules)",
            layout.modules().len()
        );
        println!();
        methods(layout);
    }
}

/// The sweep: every method over ε, RTK and no RTK (means over seeds).
fn methods(layout: &ModuleLayout) {
    println!("| accuracy | method | eps (m) | defect records | unique-defect recall | duplicates left | over-merges | records with a stray sighting | glare records |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for (acc, sigma) in [("RTK (σ 0.25 m)", 0.25), ("no RTK (σ 1.0 m)", 1.0)] {
        for (method, mode) in [
            ("plain DBSCAN", Mode::Plain),
            ("module-aware (link on one module only)", Mode::Linked),
            (
                "module split (a module part needs ≥ 2 sightings and ≥ 25 % of the cluster)",
                Mode::Split,
            ),
            (
                "statistical split, positions only (no layout)",
                Mode::Statistical {
                    layout: false,
                    reports: false,
                },
            ),
            (
                "statistical split (no layout)",
                Mode::Statistical {
                    layout: false,
                    reports: true,
                },
            ),
            (
                "statistical split (layout as prior)",
                Mode::Statistical {
                    layout: true,
                    reports: true,
                },
            ),
        ] {
            for eps in [0.5, 1.0, 1.5, 2.0, 3.0] {
                let params = DbscanParams {
                    eps_m: eps,
                    min_pts: 2,
                };
                let runs = Runs::of(layout, sigma, |s| {
                    let plain = || {
                        dbscan_haversine_grouped(s.pts, None, params)
                            .expect("valid")
                            .labels
                    };
                    match mode {
                        Mode::Plain => plain(),
                        Mode::Linked => {
                            dbscan_haversine_grouped(s.pts, Some(s.groups), params)
                                .expect("valid")
                                .labels
                        }
                        Mode::Split => split_by_module(s.pts, s.groups, &plain()),
                        Mode::Statistical { layout, reports } => {
                            statistical(s, eps, sigma, layout, reports)
                        }
                    }
                });
                println!(
                    "| {acc} | {method} | {eps} | {:.0} | {:.3} | {:.0} | {:.0} | {:.0} | {:.0} |",
                    runs.mean(|s| s.clusters as f64),
                    runs.mean(|s| s.recall),
                    runs.mean(|s| s.duplicates_left as f64),
                    runs.mean(|s| s.over_merges as f64),
                    runs.mean(|s| s.mixed_records as f64),
                    runs.mean(|s| s.false_alarms as f64),
                );
            }
        }
    }
}

/// Seeds of each sensitivity row (more than the targets' five: the rows compare two splits).
const SENSITIVITY_SEEDS: u64 = 20;

/// The service's consolidation with the split's fragment rate at its default (0.3) while the
/// simulated fleet fragments more or less often and detects less often, beside the split on
/// positions only: whether the report counts still help where their assumptions are off.
fn sensitivity(plants: &[(String, ModuleLayout)]) {
    println!("| plant | simulated fleet | split | defect records | unique-defect recall | duplicates (% of true defects) | over-merges (%) |");
    println!("|---|---|---|---:|---:|---:|---:|");
    for (name, layout) in plants {
        for (p_detect, p_fragment) in [(0.9, 0.05), (0.9, 0.15), (0.9, 0.3), (0.6, 0.15)] {
            let cfg = SimConfig {
                sigma_m: 0.25,
                p_detect,
                p_fragment,
                ..SimConfig::default()
            };
            for (split, reports) in [("positions only", false), ("positions and reports", true)] {
                let runs = Runs::with(layout, &cfg, 1..=SENSITIVITY_SEEDS, |s| {
                    statistical(s, 1.0, 0.25, false, reports)
                });
                println!(
                    "| {name} | p(detect) {p_detect}, {:.0} % fragments | {split} | {:.0} | {} | {} | {} |",
                    100.0 * p_fragment,
                    runs.mean(|s| s.clusters as f64),
                    runs.mean_se(|s| s.recall, 3),
                    runs.mean_se(|s| share(s.duplicates_left, s), 2),
                    runs.mean_se(|s| share(s.over_merges, s), 2),
                );
            }
        }
    }
}

/// Passes over the same ground for the saturation table: 3 UAVs × this many flights each.
const DENSE_FLIGHTS_PER_UAV: usize = 20;
/// Seeds of the saturation table.
const DENSE_SEEDS: u64 = 3;

/// Saturation on dense ground: the service's incremental consolidation (the split weighing
/// reports, one report a flight, flights in order) of the synthetic block flown
/// [`DENSE_FLIGHTS_PER_UAV`] times by each of 3 UAVs, without saturation (every sighting
/// indexed: what the batch reference gives) and with a fine cell holding at most 32 (the
/// service's), 16, 8, 4 or 2 indexed sightings; how good the list stays and how many
/// sightings each true defect keeps indexed (what the working set's memory grows with).
fn dense() {
    use pvfleet_core::fleet::FleetClustering;
    let layout = synthetic_layout(LatLon::new(49.4072, 26.9841), 40, 2, 30);
    let cfg = SimConfig {
        flights_per_uav: DENSE_FLIGHTS_PER_UAV,
        ..SimConfig::default()
    };
    println!(
        "Synthetic block, 3 UAVs × {DENSE_FLIGHTS_PER_UAV} flights, RTK (σ 0.25 m), no layout, p(detect) 0.9, 15 % fragments; seeds 1–{DENSE_SEEDS}, mean [min–max]."
    );
    println!();
    println!("| saturation (indexed sightings a fine cell) | sightings | indexed, per true defect seen (glare's included) | indexed of all | unique-defect recall | duplicates (% of true defects) | over-merges (%) |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for per_cell in [None, Some(32), Some(16), Some(8), Some(4), Some(2)] {
        let mut indexed_share = Vec::new();
        let mut per_defect = Vec::new();
        let mut sightings = Vec::new();
        let runs = Runs::with(&layout, &cfg, 1..=DENSE_SEEDS, |s| {
            let params = DbscanParams {
                eps_m: 1.0,
                min_pts: 2,
            };
            let mut c =
                FleetClustering::with_split("S", params, SplitParams::default()).expect("valid");
            if let Some(k) = per_cell {
                c = c.with_saturation(k);
            }
            // One report a flight, in flight order; remember where each sighting went.
            let mut order: Vec<usize> = (0..s.pts.len()).collect();
            order.sort_by_key(|&i| (s.flights[i], i));
            let mut start = 0;
            while start < order.len() {
                let flight = s.flights[order[start]];
                let end = order[start..]
                    .iter()
                    .position(|&i| s.flights[i] != flight)
                    .map_or(order.len(), |n| start + n);
                let batch: Vec<Sighting> = order[start..end]
                    .iter()
                    .map(|&i| s.sighting(i, 0.25, false))
                    .collect();
                c.insert_report(&batch, flight as u64 + 1);
                start = end;
            }
            let inserted = c.labels();
            let mut labels = vec![0; s.pts.len()];
            for (k, &i) in order.iter().enumerate() {
                labels[i] = inserted[k];
            }
            indexed_share.push(c.indexed() as f64 / c.len().max(1) as f64);
            per_defect.push(c.indexed());
            sightings.push(c.len());
            labels
        });
        let per_true: Vec<f64> = per_defect
            .iter()
            .zip(&runs.0)
            .map(|(&n, sc)| n as f64 / sc.seen.max(1) as f64)
            .collect();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        println!(
            "| {} | {:.0} | {:.1} | {:.0} % | {} | {} | {} |",
            per_cell.map_or("none (every sighting indexed)".to_string(), |k| k
                .to_string()),
            mean(&sightings.iter().map(|&n| n as f64).collect::<Vec<_>>()),
            mean(&per_true),
            100.0 * mean(&indexed_share),
            runs.spread(|s| s.recall, 3),
            runs.spread(|s| share(s.duplicates_left, s), 1),
            runs.spread(|s| share(s.over_merges, s), 1),
        );
    }
}
