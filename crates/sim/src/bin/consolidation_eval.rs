//! The consolidation trade-off at fleet scale: plain haversine DBSCAN against
//! module-aware DBSCAN (neighbours only on the same module), over eps, for RTK and
//! non-RTK position accuracy. Prints the markdown table of docs/EVALUATION.md.
//!
//! `cargo run --release -p pvfleet-sim --bin consolidation-eval -- [LAYOUT.kml|LAYOUT.geojson]`
//! (default: a synthetic block of 40 rows × 2 tiers × 30 modules).

use pvfleet_core::dbscan::{dbscan_haversine_grouped, DbscanParams};
use pvfleet_core::fleet::NO_GROUP;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::split::{split_cluster, SplitParams, SplitSighting};
use pvfleet_sim::{score, simulate, synthetic_layout, SimConfig};

#[derive(Clone, Copy)]
enum Mode {
    Plain,
    Linked,
    Split,
    Statistical { layout: bool },
}

/// Plain DBSCAN, then each cluster split by [`split_cluster`] with the stated σ (and the
/// modules as the prior when `layout`).
fn statistical(
    pts: &[LatLon],
    groups: &[u32],
    labels: &[u32],
    sigma: f64,
    layout: bool,
) -> Vec<u32> {
    use std::collections::BTreeMap;
    let mut clusters: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (i, &l) in labels.iter().enumerate() {
        clusters.entry(l).or_default().push(i);
    }
    let mut out = vec![0; labels.len()];
    let mut next = 0;
    for members in clusters.values() {
        let s: Vec<SplitSighting> = members
            .iter()
            .map(|&i| SplitSighting {
                at: pts[i],
                sigma_m: sigma,
                module: (layout && groups[i] != NO_GROUP).then_some(groups[i]),
            })
            .collect();
        let parts = split_cluster(&s, &SplitParams::default());
        let k = parts.iter().copied().max().unwrap_or(0) + 1;
        for (&i, &p) in members.iter().zip(&parts) {
            out[i] = next + p;
        }
        next += k;
    }
    out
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

fn main() {
    let arg = std::env::args().nth(1);
    let (layout, name) = match &arg {
        Some(path) => {
            let text = std::fs::read_to_string(path).unwrap_or_else(|e| {
                eprintln!("error: cannot read {path}: {e}");
                std::process::exit(1)
            });
            let l = if path.ends_with(".kml") {
                ModuleLayout::from_kml(&text)
            } else {
                ModuleLayout::from_geojson(&text)
            };
            let l = l.unwrap_or_else(|e| {
                eprintln!("error: {e}");
                std::process::exit(1)
            });
            (l, path.rsplit('/').next().unwrap_or(path).to_string())
        }
        None => (
            synthetic_layout(LatLon::new(49.4072, 26.9841), 40, 2, 30),
            "synthetic 40×2×30".to_string(),
        ),
    };
    println!(
        "Layout: {name}, {} modules. 5 % of modules defective, 30 % of defects with a companion on the adjacent module across the row; 3 UAVs × 3 flights, p(detect) 0.9, 15 % fragments, 10 glare false alarms per flight; seeds 1–5 pooled.",
        layout.modules().len()
    );
    println!();
    println!("| accuracy | method | eps (m) | defect records | unique-defect recall | duplicates left | over-merges | glare records |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    for (acc, sigma) in [("RTK (σ 0.25 m)", 0.25), ("no RTK (σ 1.0 m)", 1.0)] {
        for (method, mode) in [
            ("plain DBSCAN", Mode::Plain),
            ("module-aware (link on one module only)", Mode::Linked),
            (
                "module split (a module part needs ≥ 2 sightings and ≥ 25 % of the cluster)",
                Mode::Split,
            ),
            (
                "statistical split (no layout)",
                Mode::Statistical { layout: false },
            ),
            (
                "statistical split (layout as prior)",
                Mode::Statistical { layout: true },
            ),
        ] {
            for eps in [0.5, 1.0, 1.5, 2.0] {
                let (mut rec, mut dup, mut over, mut fa, mut cl, mut n) = (0.0, 0, 0, 0, 0, 0);
                for seed in 1..=5 {
                    let cfg = SimConfig {
                        sigma_m: sigma,
                        seed,
                        ..SimConfig::default()
                    };
                    let (truth, obs) = simulate(&layout, &cfg);
                    let pts: Vec<LatLon> = obs.iter().map(|o| o.centroid).collect();
                    let groups: Vec<u32> = pts
                        .iter()
                        .map(|p| layout.locate(*p).unwrap_or(NO_GROUP))
                        .collect();
                    let params = DbscanParams {
                        eps_m: eps,
                        min_pts: 2,
                    };
                    let plain = || {
                        dbscan_haversine_grouped(&pts, None, params)
                            .expect("valid")
                            .labels
                    };
                    let labels = match mode {
                        Mode::Plain => plain(),
                        Mode::Linked => {
                            dbscan_haversine_grouped(&pts, Some(&groups), params)
                                .expect("valid")
                                .labels
                        }
                        Mode::Split => split_by_module(&pts, &groups, &plain()),
                        Mode::Statistical { layout } => {
                            statistical(&pts, &groups, &plain(), sigma, layout)
                        }
                    };
                    let s = score(&obs, &labels, truth.len());
                    rec += s.recall;
                    dup += s.duplicates_left;
                    over += s.over_merges;
                    fa += s.false_alarms;
                    cl += s.clusters;
                    n += 1;
                }
                println!(
                    "| {acc} | {method} | {eps} | {} | {:.3} | {} | {} | {} |",
                    cl / n,
                    rec / n as f64,
                    dup / n,
                    over / n,
                    fa / n
                );
            }
        }
    }
}
