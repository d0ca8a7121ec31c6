//! Serving benchmark (run through `scripts/bench/serve`): a site of 100,000 defects in
//! PostGIS, the service in-process, and
//!  - the GeoJSON, KML and KMZ exports over HTTP, timed and with the heap's peak growth
//!    while they stream (a counting allocator; 10,000- and 100,000-defect sites, so constant
//!    memory shows as equal peaks), against `ogr2ogr -f KML` and `-f GeoJSON` reading the
//!    same rows from the same PostGIS table in the same run;
//!  - the defect list over HTTP: a mix of filters, sorts and cursor pages, p50 / p99.

use pvfleet::admin::{create_site, create_token, register_uav, TokenRequest};
use pvfleet::auth::{Principal, Role};
use pvfleet::config::{Config, Layer};
use pvfleet::ingest::{accept_report, Transport};
use pvfleet::startup::Application;
use pvfleet::store::PgStore;
use pvfleet_core::geodesy::{destination, LatLon};
use serde_json::{json, Value};
use sqlx::Connection;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Counts live heap bytes and their peak.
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
}

#[global_allocator]
static ALLOC: Counting = Counting;

const CLASSES: [&str; 5] = [
    "hotspot_single",
    "hotspot_multi",
    "junction_box_heat",
    "substring_open",
    "soiling",
];

/// A report of `k` detections on distinct modules (3 m apart, so each is its own defect),
/// starting at module `first`.
fn make_report(id: &str, site: &str, uav: &str, first: usize, k: usize) -> Value {
    let origin = LatLon::new(49.4072, 26.9841);
    let per_row = 400;
    let dets: Vec<Value> = (first..first + k)
        .map(|m| {
            let (x, y) = ((m % per_row) as f64 * 3.0, (m / per_row) as f64 * 3.0);
            let c = destination(destination(origin, 90.0, x), 0.0, y);
            let ring: Vec<[f64; 2]> = [45.0, 135.0, 225.0, 315.0]
                .iter()
                .map(|b| destination(c, *b, 0.35))
                .map(|p| [p.lat_deg, p.lon_deg])
                .collect();
            // Confidence and temperature from independent hashes (correlated ones made the
            // "hot and confident" query scan half the site: see docs/BENCHMARKS.md).
            let h = (m as u64).wrapping_mul(2654435761) % 1000;
            let t = ((m as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) % 400;
            json!({"id": format!("d{m}"), "class": CLASSES[m % CLASSES.len()],
                   "conf": 0.5 + h as f64 / 2000.0, "temp_C": 55.0 + t as f64 / 10.0,
                   "centroid_wgs84": [c.lat_deg, c.lon_deg], "polygon_wgs84": ring,
                   "captured_utc": format!("2025-09-{:02}T10:{:02}:00Z", 1 + m % 28, m % 60),
                   "media": {"rgb": format!("https://media.example/{id}/{m}.jpg"),
                             "tiff": format!("https://media.example/{id}/{m}.tif")}})
        })
        .collect();
    json!({"report_id": id, "site_id": site, "uav": uav, "flight_id": format!("{uav}-{}", first / 20_000),
           "ts_utc": "2025-09-30T10:12:33Z", "ref_temp_C": 45.0, "detections": dets})
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// GETs `url`, reading the body chunk by chunk and dropping it: bytes and seconds.
async fn fetch(http: &reqwest::Client, url: &str, token: &str) -> (usize, f64) {
    let t = Instant::now();
    let mut r = http.get(url).bearer_auth(token).send().await.unwrap();
    assert_eq!(r.status(), 200, "{url}");
    let mut n = 0;
    while let Some(c) = r.chunk().await.unwrap() {
        n += c.len();
    }
    (n, t.elapsed().as_secs_f64())
}

async fn seed(state: &pvfleet::state::AppState, site: &str, uav: &str, n: usize) {
    let admin = Principal {
        token_id: "bench".into(),
        role: Role::Admin,
        uav_id: None,
        site_ids: vec![],
    };
    let t = Instant::now();
    let per = 2000;
    for (i, first) in (0..n).step_by(per).enumerate() {
        let body = make_report(&format!("{site}-{i}"), site, uav, first, per.min(n - first));
        accept_report(state, &admin, body.to_string().as_bytes(), Transport::Cli)
            .await
            .unwrap();
        if (first + per) % 20_000 == 0 {
            eprintln!(
                "  {site}: {} defects ({:.0}/s)",
                first + per,
                (first + per) as f64 / t.elapsed().as_secs_f64()
            );
        }
    }
}

/// Runs ogr2ogr on the site's live defects (the columns the export carries): seconds, bytes.
fn ogr2ogr(format: &str, pg: &str, site: &str, out: &str) -> (f64, u64) {
    let sql = format!(
        "SELECT defect_id AS id, class, label, coa, conf_max, conf_mean, temp_peak_c, delta_t_k, \
         area_m2, power_loss_fraction, observation_count AS observations, flight_count AS flights, \
         uav_count AS uavs, first_seen, last_seen, status, site_id, class_histogram::text, \
         media::text, polygon::geometry AS geom FROM defects \
         WHERE site_id = '{site}' AND merged_into IS NULL"
    );
    let _ = std::fs::remove_file(out);
    let t = Instant::now();
    let s = std::process::Command::new("ogr2ogr")
        .args(["-f", format, out, pg, "-sql", &sql, "-nln", "defects"])
        .status()
        .expect("ogr2ogr (gdal-bin) is installed by scripts/bench/serve");
    let secs = t.elapsed().as_secs_f64();
    assert!(s.success(), "ogr2ogr -f {format} failed");
    (secs, std::fs::metadata(out).unwrap().len())
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let server = std::env::var("PVBENCH_DATABASE_URL").expect("run through scripts/bench/serve");
    let n: usize = std::env::var("PVBENCH_DEFECTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000);
    let small = n / 10;
    let (base, _) = server.rsplit_once('/').unwrap();
    let dbname = "pvbench_serve";
    let db = format!("{base}/{dbname}");
    {
        let mut c = sqlx::PgConnection::connect(&server).await.unwrap();
        let _ = sqlx::query(sqlx::AssertSqlSafe(format!(
            "DROP DATABASE IF EXISTS {dbname} WITH (FORCE)"
        )))
        .execute(&mut c)
        .await;
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {dbname}")))
            .execute(&mut c)
            .await
            .unwrap();
    }
    let config = Config::resolve(Layer {
        database_url: Some(db.clone()),
        listen: Some("127.0.0.1:0".parse().unwrap()),
        max_body_bytes: Some(16 << 20),
        db_max_connections: Some(8),
        mqtt_embedded_listen: Some("off".into()),
        // Tests and benches drive hundreds of requests a second from one address; the
        // limits have their own test.
        rate_limit_per_ip: Some(0),
        rate_limit_per_token: Some(0),
        ..Default::default()
    })
    .unwrap();
    let app = Application::build(config).await.unwrap();
    let addr = app.addr();
    let state = app.state().clone();
    let store = PgStore::connect(&db, 2, Duration::from_secs(5))
        .await
        .unwrap();
    for (s, u) in [("BIG", "U9"), ("SMALL", "U8")] {
        create_site(&store, s, None, None, None).await.unwrap();
        register_uav(&store, s, u, None).await.unwrap();
    }
    let viewer = create_token(
        &store,
        &TokenRequest {
            role: Role::Viewer,
            sites: vec!["BIG".into(), "SMALL".into()],
            uav: None,
            label: None,
            expires_in_days: None,
        },
    )
    .await
    .unwrap()
    .token;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server_task = tokio::spawn(app.run_until(async move {
        let _ = rx.await;
    }));
    eprintln!("seeding {n} + {small} defects...");
    seed(&state, "BIG", "U9", n).await;
    seed(&state, "SMALL", "U8", small).await;
    sqlx::query("ANALYZE")
        .execute(
            state
                .store
                .postgis_pool()
                .expect("the benchmark runs on PostGIS"),
        )
        .await
        .unwrap();
    let live: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM defects WHERE site_id = 'BIG' AND merged_into IS NULL",
    )
    .fetch_one(
        state
            .store
            .postgis_pool()
            .expect("the benchmark runs on PostGIS"),
    )
    .await
    .unwrap();
    assert_eq!(live as usize, n, "every detection is its own defect");
    pvfleet::install_tls_provider();
    let http = reqwest::Client::new();

    // Exports.
    let mut export_rows = Vec::new();
    let mut times = std::collections::HashMap::new();
    // PVBENCH_ONLY=kml (a format): that export alone, run PVBENCH_REPEAT times (default 3),
    // and its anchor; no list rounds. For profiling one writer.
    let only = std::env::var("PVBENCH_ONLY").ok();
    let repeat: usize = std::env::var("PVBENCH_REPEAT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    for format in ["geojson", "kml", "kmz"] {
        if only.as_deref().is_some_and(|o| o != format) {
            continue;
        }
        for site in ["SMALL", "BIG"] {
            let url = format!("http://{addr}/api/v1/sites/{site}/defects.{format}");
            fetch(&http, &url, &viewer).await; // warm
            let mut secs = Vec::new();
            let mut bytes = 0;
            let mut peak = 0;
            for _ in 0..repeat {
                let before = LIVE.load(Ordering::Relaxed);
                PEAK.store(before, Ordering::Relaxed);
                let (b, s) = fetch(&http, &url, &viewer).await;
                peak = peak.max(PEAK.load(Ordering::Relaxed).saturating_sub(before));
                bytes = b;
                secs.push(s);
            }
            let defects = if site == "BIG" { n } else { small };
            let m = median(secs);
            times.insert((format, site), m);
            eprintln!("  {format} {site}: {m:.3} s, {bytes} B, peak heap +{peak} B");
            export_rows.push(format!(
                "| pvfleet `defects.{format}` | {defects} | {m:.2} s | {:.0} | {:.1} MB | {:.2} MB |",
                defects as f64 / m,
                bytes as f64 / 1e6,
                peak as f64 / 1e6
            ));
        }
    }
    let pg = {
        // postgres://user@host:port/db → GDAL's PG: connection string.
        let rest = db.trim_start_matches("postgres://");
        let (user, rest) = rest.split_once('@').unwrap();
        let (hostport, dbn) = rest.split_once('/').unwrap();
        let (host, port) = hostport.split_once(':').unwrap();
        format!("PG:host={host} port={port} user={user} dbname={dbn}")
    };
    let out_dir = std::env::var("PVBENCH_OUT").unwrap_or_else(|_| "target/bench-serve".into());
    let mut anchor_rows = Vec::new();
    let mut ratios = Vec::new();
    for (format, driver, ext) in [("kml", "KML", "kml"), ("geojson", "GeoJSON", "geojson")] {
        if !times.contains_key(&(format, "BIG")) {
            continue;
        }
        let runs: Vec<(f64, u64)> = (0..3)
            .map(|_| ogr2ogr(driver, &pg, "BIG", &format!("{out_dir}/ogr.{ext}")))
            .collect();
        let m = median(runs.iter().map(|r| r.0).collect());
        let ours = times[&(format, "BIG")];
        eprintln!(
            "  ogr2ogr -f {driver}: {m:.3} s ({:.1}× pvfleet's time)",
            m / ours
        );
        anchor_rows.push(format!(
            "| `ogr2ogr -f {driver}` (same rows, same table) | {n} | {m:.2} s | {:.0} | {:.1} MB | – |",
            n as f64 / m,
            runs[0].1 as f64 / 1e6
        ));
        ratios.push(format!(
            "{}: pvfleet {ours:.2} s vs ogr2ogr {m:.2} s, **{:.1}× faster**",
            driver,
            m / ours
        ));
    }

    // The defect list.
    let first_page: Value = serde_json::from_str(
        &http
            .get(format!(
                "http://{addr}/api/v1/sites/BIG/defects?sort=-temp_peak_c&limit=100"
            ))
            .bearer_auth(&viewer)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap(),
    )
    .unwrap();
    assert_eq!(first_page["defects"].as_array().unwrap().len(), 100);
    let queries: Vec<(&str, String)> = vec![
        ("first page, default sort (-last_seen)", "".into()),
        ("class filter", "class=junction_box_heat".into()),
        ("severity filter", "severity=safety".into()),
        (
            "bbox of ~30 × 30 m",
            "bbox=26.9841,49.4072,26.9845,49.40747".into(),
        ),
        (
            "min_conf + sort by temperature",
            "min_conf=0.9&sort=-temp_peak_c".into(),
        ),
        (
            "last-seen window",
            "last_seen_after=2025-09-10T00:00:00Z&last_seen_before=2025-09-12T00:00:00Z".into(),
        ),
        ("flight filter", "flight=U9-2".into()),
        ("sort by severity", "sort=-severity&limit=500".into()),
    ];
    let mut list_rows = Vec::new();
    let mut all = Vec::new();
    for (what, q) in queries.iter().filter(|_| only.is_none()) {
        let mut lat = Vec::new();
        for _ in 0..60 {
            // Each round walks five pages with the cursor.
            let mut url = format!("http://{addr}/api/v1/sites/BIG/defects?{q}");
            for _ in 0..5 {
                let t = Instant::now();
                let text = http
                    .get(&url)
                    .bearer_auth(&viewer)
                    .send()
                    .await
                    .unwrap()
                    .text()
                    .await
                    .unwrap();
                lat.push(t.elapsed().as_secs_f64() * 1000.0);
                let v: Value = serde_json::from_str(&text).unwrap();
                match v["next_cursor"].as_str() {
                    Some(c) => {
                        url = format!("http://{addr}/api/v1/sites/BIG/defects?{q}&cursor={c}")
                    }
                    None => break,
                }
            }
        }
        lat.sort_by(f64::total_cmp);
        eprintln!(
            "  list {what}: p50 {:.1} ms, p99 {:.1} ms ({} requests)",
            pct(&lat, 0.5),
            pct(&lat, 0.99),
            lat.len()
        );
        list_rows.push(format!(
            "| {what} | `{q}` | {} | {:.1} | {:.1} |",
            lat.len(),
            pct(&lat, 0.5),
            pct(&lat, 0.99)
        ));
        all.extend(lat);
    }
    all.sort_by(f64::total_cmp);

    println!("Exports of a site's defects (median of 3, body read and dropped by the client):");
    println!();
    println!("| what | defects | time | defects/s | size | peak heap growth |");
    println!("|---|---:|---:|---:|---:|---:|");
    for r in export_rows.iter().chain(&anchor_rows) {
        println!("{r}");
    }
    println!();
    for r in &ratios {
        println!("- {r}");
    }
    println!();
    println!("Defect list on a site of {n} defects (one client, 5 cursor pages per round):");
    println!();
    println!("| query | parameters | requests | p50 ms | p99 ms |");
    println!("|---|---|---:|---:|---:|");
    for r in &list_rows {
        println!("{r}");
    }
    if !all.is_empty() {
        println!(
            "| **all** | | {} | {:.1} | **{:.1}** |",
            all.len(),
            pct(&all, 0.5),
            pct(&all, 0.99)
        );
    }
    let _ = tx.send(());
    let _ = server_task.await;
}
