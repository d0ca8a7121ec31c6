//! What weighing reports costs the statistical split, against the same split on positions
//! only in the same run (`SplitParams::reports` off: the anchor). Three clusters, the
//! shapes a site's lock sees: a close pair listed by the same nine reports; one defect seen by
//! 500 reports (a site flown over and over, below the binning bound); a chain of twelve
//! defects 1.05 m apart, once listed whole by nine flights (each report lists twelve: scored
//! sighting by sighting) and once by 108 one-sighting reports.
//!
//! `cargo run --release -p pvfleet-core --example split_bench [-- RUNS]`

use pvfleet_core::geodesy::{destination, LatLon, LocalFrame};
use pvfleet_core::split::{split_cluster, SplitParams, SplitSighting};
use std::time::Instant;

/// Deterministic Gaussian noise (Box–Muller on splitmix64).
struct Noise(u64);

impl Noise {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        let (a, b) = (self.unit().max(1e-300), self.unit());
        (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
    }
}

/// `reports` reports, each listing one sighting of every spot in `spots`.
fn listed(spots: &[LatLon], reports: u32, first: u32, noise: &mut Noise) -> Vec<SplitSighting> {
    let mut out = Vec::new();
    for r in first..first + reports {
        for &c in spots {
            let f = LocalFrame::new(c);
            out.push(SplitSighting {
                at: f.to_geo((0.25 * noise.gauss(), 0.25 * noise.gauss())),
                sigma_m: 0.25,
                module: None,
                report: Some(r),
            });
        }
    }
    out
}

/// Median wall time of `split_cluster` over `runs`, µs, and the parts found.
fn time(s: &[SplitSighting], params: &SplitParams, runs: usize) -> (f64, usize) {
    let mut t = Vec::with_capacity(runs);
    let mut parts = 0;
    for _ in 0..runs {
        let start = Instant::now();
        let labels = split_cluster(s, params);
        t.push(start.elapsed().as_secs_f64() * 1e6);
        parts = labels.iter().copied().max().map_or(0, |m| m as usize + 1);
    }
    t.sort_by(f64::total_cmp);
    (t[runs / 2], parts)
}

fn main() {
    let runs: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(51);
    let a = LatLon::new(49.4072, 26.9841);
    let mut noise = Noise(2025);
    let chain: Vec<LatLon> = (0..12)
        .map(|i| destination(a, 90.0, 1.05 * i as f64))
        .collect();
    let clusters: Vec<(&str, Vec<SplitSighting>)> = vec![
        (
            "pair 0.55 m apart, 9 reports listing both",
            listed(&[a, destination(a, 90.0, 0.55)], 9, 0, &mut noise),
        ),
        ("one defect, 500 reports", listed(&[a], 500, 0, &mut noise)),
        (
            "chain of 12, 9 reports listing all",
            listed(&chain, 9, 0, &mut noise),
        ),
        ("chain of 12, 108 one-sighting reports", {
            let mut s = Vec::new();
            for (i, &c) in chain.iter().enumerate() {
                s.extend(listed(&[c], 9, 9 * i as u32, &mut noise));
            }
            s
        }),
    ];
    println!("| cluster | sightings | positions only (anchor) | positions and reports | ratio |");
    println!("|---|---:|---:|---:|---:|");
    for (name, s) in &clusters {
        let anchor = SplitParams {
            reports: false,
            ..SplitParams::default()
        };
        let (t0, k0) = time(s, &anchor, runs);
        let (t1, k1) = time(s, &SplitParams::default(), runs);
        println!(
            "| {name} | {} | {t0:.0} µs ({k0} defects) | {t1:.0} µs ({k1} defects) | {:.2} |",
            s.len(),
            t1 / t0
        );
    }
}
