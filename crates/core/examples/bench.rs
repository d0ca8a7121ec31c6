//! Benchmark of haversine DBSCAN and cluster merging on a synthetic plant.
//!
//! `cargo run --release -p pvfleet-core --example bench -- N [--write DIR]`
//!
//! The plant: modules on a 1.05 m grid near (49.4072°N, 26.9841°E); N·0.95 observations of
//! defects on random modules, each defect seen 1–6 times with Gaussian noise of σ 0.2–0.4 m;
//! N·0.05 isolated false detections anywhere on the plant; shuffled; seeded (splitmix64),
//! so every run and the scikit-learn side see the same points. Prints one JSON line per
//! measurement. Peak memory is measured by a counting allocator around the call: bytes
//! allocated beyond what was live before it (output included).
//!
//! With `--write DIR` it writes `points.f64` (lat, lon pairs, little-endian f64) and
//! `labels.u32` (our labels) for `scripts/bench/sklearn_dbscan.py` to compare against.

use pvfleet_core::dbscan::{dbscan_haversine, DbscanParams};
use pvfleet_core::geodesy::{LatLon, LocalFrame};
use pvfleet_core::merge::{merge_clusters, Observation};
use pvfleet_core::taxonomy::DefectClass;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = LIVE.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            if new > l.size() {
                let now = LIVE.fetch_add(new - l.size(), Ordering::Relaxed) + new - l.size();
                PEAK.fetch_max(now, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(l.size() - new, Ordering::Relaxed);
            }
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f`, returning its result, seconds taken and peak bytes allocated beyond the start.
fn measure<T>(f: impl FnOnce() -> T) -> (T, f64, usize) {
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let t = Instant::now();
    let out = f();
    let secs = t.elapsed().as_secs_f64();
    (out, secs, PEAK.load(Ordering::Relaxed) - base)
}

use pvfleet_core::rng::Rng as SplitMix;

/// The synthetic plant's observations: (centroid, class) in shuffled order.
fn plant(n: usize, seed: u64) -> Vec<(LatLon, DefectClass)> {
    let mut rng = SplitMix(seed);
    let frame = LocalFrame::new(LatLon::new(49.4072, 26.9841));
    let true_obs = n - n / 20;
    // About 3.5 observations per defect; one module in ten defective.
    let modules = ((true_obs as f64 / 3.5) * 10.0) as u64;
    let side = (modules as f64).sqrt().ceil() as u64;
    let pitch = 1.05;
    let mut out = Vec::with_capacity(n);
    while out.len() < true_obs {
        let m = rng.below((side * side) as usize) as u64;
        let (cx, cy) = ((m % side) as f64 * pitch, (m / side) as f64 * pitch);
        let class = DefectClass::ALL[rng.below(12)];
        let sigma = 0.2 + 0.2 * rng.unit();
        for _ in 0..(1 + rng.below(6)) {
            if out.len() == true_obs {
                break;
            }
            let p = frame.to_geo((cx + sigma * rng.gauss(), cy + sigma * rng.gauss()));
            out.push((p, class));
        }
    }
    let extent = side as f64 * pitch;
    while out.len() < n {
        let p = frame.to_geo((rng.unit() * extent, rng.unit() * extent));
        out.push((p, DefectClass::Other));
    }
    for i in (1..out.len()).rev() {
        let j = rng.below(i + 1);
        out.swap(i, j);
    }
    out
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args
        .get(1)
        .and_then(|a| a.replace('_', "").parse().ok())
        .expect("usage: bench N [--write DIR] [--no-merge]");
    let write = args
        .iter()
        .position(|a| a == "--write")
        .map(|i| std::path::PathBuf::from(&args[i + 1]));
    let merge = !args.iter().any(|a| a == "--no-merge");
    let params = DbscanParams {
        eps_m: 1.0,
        min_pts: 2,
    };
    let data = plant(n, 0x5eed_0001);
    let points: Vec<LatLon> = data.iter().map(|d| d.0).collect();

    // Warm-up on a small slice so page faults of the allocator are not billed to the run.
    let _ = dbscan_haversine(&points[..points.len().min(10_000)], params);
    let (clustering, secs, peak) = measure(|| dbscan_haversine(&points, params).unwrap());
    println!(
        "{{\"what\":\"dbscan\",\"n\":{n},\"seconds\":{secs:.4},\"peak_bytes\":{peak},\"bytes_per_point\":{:.1},\"clusters\":{}}}",
        peak as f64 / n as f64,
        clustering.n_clusters
    );
    if merge {
        let frame_half = 0.25;
        let obs: Vec<Observation> = data
            .iter()
            .enumerate()
            .map(|(i, (c, class))| {
                let f = LocalFrame::new(*c);
                let ring = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .iter()
                    .map(|(x, y)| f.to_geo((x * frame_half, y * frame_half)))
                    .collect();
                Observation {
                    site_id: "bench".into(),
                    report_key: format!("r{}", i / 50),
                    detection_id: format!("d{i}"),
                    uav: format!("uav-{}", i % 3),
                    flight_id: Some(format!("f{}", i % 7)),
                    class: *class,
                    label: class.name().to_string(),
                    conf: 0.5 + 0.5 * ((i * 7919) % 1000) as f64 / 1000.0,
                    temp_c: Some(40.0 + (i % 50) as f64),
                    delta_t_k: Some((i % 50) as f64),
                    centroid: *c,
                    ring,
                    captured: chrono::DateTime::from_timestamp(
                        1_727_690_000 + (i % 3600) as i64,
                        0,
                    )
                    .unwrap(),
                    media: None,
                    frames: None,
                }
            })
            .collect();
        let (defects, secs, peak) = measure(|| merge_clusters(&obs, &clustering));
        println!(
            "{{\"what\":\"merge\",\"n\":{n},\"seconds\":{secs:.4},\"peak_bytes\":{peak},\"defects\":{}}}",
            defects.len()
        );
        if let Some(dir) = &write {
            // The polygons and labels, for the PostGIS ST_Union anchor: one WKT row each.
            use std::io::Write;
            let f = std::fs::File::create(dir.join("polygons.tsv")).unwrap();
            let mut w = std::io::BufWriter::new(f);
            for (o, l) in obs.iter().zip(&clustering.labels) {
                let ring: Vec<String> = o
                    .ring
                    .iter()
                    .chain(std::iter::once(&o.ring[0]))
                    .map(|p| format!("{} {}", p.lon_deg, p.lat_deg))
                    .collect();
                writeln!(w, "{l}\tSRID=4326;POLYGON(({}))", ring.join(",")).unwrap();
            }
        }
    }
    // Files are written after every measurement, so their writeback cannot disturb one.
    if let Some(dir) = &write {
        std::fs::create_dir_all(dir).unwrap();
        let mut buf = Vec::with_capacity(n * 16);
        for p in &points {
            buf.extend_from_slice(&p.lat_deg.to_le_bytes());
            buf.extend_from_slice(&p.lon_deg.to_le_bytes());
        }
        std::fs::write(dir.join("points.f64"), buf).unwrap();
        let labels: Vec<u8> = clustering
            .labels
            .iter()
            .flat_map(|l| l.to_le_bytes())
            .collect();
        std::fs::write(dir.join("labels.u32"), labels).unwrap();
    }
}
