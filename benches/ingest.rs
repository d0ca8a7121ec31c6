//! Sustained-ingest benchmark of the service with durable commits and consolidation on,
//! with PostgreSQL COPY of the same rows measured in the same run.
//!
//! Run through `scripts/bench/ingest` (it starts a durable private PostgreSQL and a private
//! Mosquitto and sets PVBENCH_DATABASE_URL / PVBENCH_MQTT_URL). Prints markdown rows.
//! `PVBENCH_EXACT_DBSCAN=1` runs the sites without the statistical split (the anchor);
//! `PVBENCH_CACHE_MIB` sets the consolidation working-set budget (default 16 MiB).

use pvfleet::admin::{create_site, create_token, register_uav, TokenRequest};
use pvfleet::auth::{Principal, Role};
use pvfleet::config::{Config, Layer};
use pvfleet::ingest::{accept_report, Transport};
use pvfleet::startup::Application;
use pvfleet::store::PgStore;
use pvfleet_core::geodesy::{destination, LatLon};
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::{json, Value};
use sqlx::Connection;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

struct Rng(u64);
impl Rng {
    fn unit(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A report of `k` detections on a plant of 1.05 m modules near 49.41°N where one module in
/// ten is defective: each detection is a sighting of a defective module, 0.3 m noise.
fn make_report(
    rng: &mut Rng,
    id: &str,
    site: &str,
    uav: &str,
    k: usize,
    side_modules: u32,
) -> Value {
    let origin = LatLon::new(49.4072, 26.9841);
    let defective = (side_modules * side_modules / 10).max(1);
    let dets: Vec<Value> = (0..k)
        .map(|d| {
            // The defective modules are every tenth one, scattered by a multiplicative hash.
            let nth = (rng.unit() * defective as f64) as u64;
            let m = ((nth * 10).wrapping_mul(2654435761)
                % (side_modules as u64 * side_modules as u64)) as u32;
            let (x, y) = (
                (m % side_modules) as f64 * 1.05,
                (m / side_modules) as f64 * 1.05,
            );
            let c = destination(
                destination(origin, 90.0, x + (rng.unit() - 0.5) * 0.6),
                0.0,
                y + (rng.unit() - 0.5) * 0.6,
            );
            let ring: Vec<[f64; 2]> = [45.0, 135.0, 225.0, 315.0]
                .iter()
                .map(|b| destination(c, *b, 0.35))
                .map(|p| [p.lat_deg, p.lon_deg])
                .collect();
            json!({"id": format!("d{d}"), "class": "hotspot_single", "conf": 0.5 + rng.unit() * 0.5,
                   "temp_C": 60.0 + rng.unit() * 30.0, "centroid_wgs84": [c.lat_deg, c.lon_deg],
                   "polygon_wgs84": ring, "media": {"rgb": format!("gs://b/{id}/{d}.jpg")}})
        })
        .collect();
    json!({"report_id": id, "site_id": site, "uav": uav, "flight_id": format!("{uav}-bench"),
           "ts_utc": "2025-09-30T10:12:33Z", "detections": dets})
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

struct Run {
    what: String,
    reports: usize,
    detections: usize,
    secs: f64,
    lat_ms: Vec<f64>,
}

impl Run {
    fn row(&mut self, copy_rows_per_s: f64) -> String {
        self.lat_ms.sort_by(f64::total_cmp);
        let dps = self.detections as f64 / self.secs;
        format!(
            "| {} | {:.0} | {:.0} | {:.1} | {:.1} | {:.0} % |",
            self.what,
            self.reports as f64 / self.secs,
            dps,
            pct(&self.lat_ms, 0.5),
            pct(&self.lat_ms, 0.99),
            100.0 * dps / copy_rows_per_s
        )
    }
}

#[allow(clippy::too_many_arguments)] // a bench's knobs, listed flat
async fn http_run(
    addr: std::net::SocketAddr,
    token: &str,
    site: &str,
    uav: &str,
    k: usize,
    concurrency: usize,
    per_worker: usize,
    rate: Option<f64>,
    tag: &str,
) -> Run {
    pvfleet::install_tls_provider();
    let lat = Arc::new(Mutex::new(Vec::new()));
    let started = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..concurrency {
        // A client (connection pool) of its own per worker: each worker stands for a UAV.
        let (http, token, site, uav, lat, tag) = (
            reqwest::Client::new(),
            token.to_string(),
            site.to_string(),
            uav.to_string(),
            lat.clone(),
            tag.to_string(),
        );
        tasks.push(tokio::spawn(async move {
            let mut rng = Rng(w as u64 * 7919 + 1);
            let bodies: Vec<String> = (0..per_worker)
                .map(|i| {
                    make_report(&mut rng, &format!("{tag}-{w}-{i}"), &site, &uav, k, 1500)
                        .to_string()
                })
                .collect();
            let t0 = Instant::now();
            for (i, b) in bodies.into_iter().enumerate() {
                if let Some(r) = rate {
                    let due = t0 + Duration::from_secs_f64(i as f64 * concurrency as f64 / r);
                    tokio::time::sleep_until(due.into()).await;
                }
                let t = Instant::now();
                let s = http
                    .post(format!("http://{addr}/api/v1/reports"))
                    .bearer_auth(&token)
                    .header("content-type", "application/json")
                    .body(b)
                    .send()
                    .await
                    .unwrap()
                    .status();
                assert_eq!(s, 201);
                lat.lock().unwrap().push(t.elapsed().as_secs_f64() * 1000.0);
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    let secs = started.elapsed().as_secs_f64();
    let lat_ms = Arc::try_unwrap(lat).unwrap().into_inner().unwrap();
    Run {
        what: String::new(),
        reports: lat_ms.len(),
        detections: lat_ms.len() * k,
        secs,
        lat_ms,
    }
}

async fn mqtt_run(broker: (&str, u16), site: &str, uav: &str, k: usize, n: usize) -> Run {
    let mut opts = MqttOptions::new(format!("bench-{uav}-{k}"), broker.0, broker.1);
    opts.set_keep_alive(Duration::from_secs(30));
    opts.set_max_packet_size(4 << 20, 4 << 20);
    let (client, mut ev) = AsyncClient::new(opts, 10_000);
    client
        .subscribe(pvfleet::mqtt::receipt_topic(site, uav), QoS::AtLeastOnce)
        .await
        .unwrap();
    let sent: Arc<Mutex<HashMap<String, Instant>>> = Arc::default();
    let (done_tx, mut done_rx) = tokio::sync::mpsc::unbounded_channel::<f64>();
    let sent2 = sent.clone();
    tokio::spawn(async move {
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let v: Value = serde_json::from_slice(&p.payload).unwrap_or(Value::Null);
                    if let Some(id) = v["report_id"].as_str() {
                        if let Some(t) = sent2.lock().unwrap().remove(id) {
                            let _ = done_tx.send(t.elapsed().as_secs_f64() * 1000.0);
                        }
                    }
                }
                Ok(_) => {}
                Err(e) => panic!("bench MQTT client: {e}"),
            }
        }
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut rng = Rng(4242);
    let bodies: Vec<(String, String)> = (0..n)
        .map(|i| {
            let id = format!("mq-{uav}-{k}-{i}");
            (
                id.clone(),
                make_report(&mut rng, &id, site, uav, k, 1500).to_string(),
            )
        })
        .collect();
    let started = Instant::now();
    for (id, b) in bodies {
        sent.lock().unwrap().insert(id, Instant::now());
        client
            .publish(
                format!("pvfleet/v1/sites/{site}/uavs/{uav}/reports"),
                QoS::AtLeastOnce,
                false,
                b,
            )
            .await
            .unwrap();
    }
    let mut lat_ms = Vec::with_capacity(n);
    while lat_ms.len() < n {
        lat_ms.push(
            tokio::time::timeout(Duration::from_secs(120), done_rx.recv())
                .await
                .unwrap()
                .unwrap(),
        );
    }
    Run {
        what: String::new(),
        reports: n,
        detections: n * k,
        secs: started.elapsed().as_secs_f64(),
        lat_ms,
    }
}

/// COPY of `rows` observation rows (the same columns, geography parsed from WKT) into a
/// table shaped like `observations`: the physical ceiling.
async fn copy_anchor(db: &str, rows: usize) -> f64 {
    let mut conn = sqlx::PgConnection::connect(db).await.unwrap();
    sqlx::query("CREATE TABLE obs_copy (LIKE observations INCLUDING ALL)")
        .execute(&mut conn)
        .await
        .unwrap();
    let mut rng = Rng(99);
    let mut text = String::new();
    for i in 0..rows {
        let r = make_report(&mut rng, "c", "S1", "U1", 1, 1500);
        let d = &r["detections"][0];
        let (lat, lon) = (
            d["centroid_wgs84"][0].as_f64().unwrap(),
            d["centroid_wgs84"][1].as_f64().unwrap(),
        );
        let ring: Vec<String> = d["polygon_wgs84"]
            .as_array()
            .unwrap()
            .iter()
            .chain(std::iter::once(&d["polygon_wgs84"][0]))
            .map(|p| format!("{} {}", p[1], p[0]))
            .collect();
        text.push_str(&format!(
            "S1\t{i}\t1\tU1\tr{}\tr{}\tf\td{i}\thotspot_single\thotspot_single\t{}\t{}\tSRID=4326;POINT({lon} {lat})\tSRID=4326;POLYGON(({}))\t{{\"rgb\":\"gs://b/x.jpg\"}}\t2025-09-30 10:12:31+00\tD{i}\t\\N\t\\N\t\\N\t\\N\n",
            i / 50, i / 50, d["conf"], d["temp_C"], ring.join(",")
        ));
    }
    let t = Instant::now();
    let mut copy = conn.copy_in_raw("COPY obs_copy FROM STDIN").await.unwrap();
    copy.send(text.as_bytes()).await.unwrap();
    copy.finish().await.unwrap();
    let rps = rows as f64 / t.elapsed().as_secs_f64();
    sqlx::query("DROP TABLE obs_copy")
        .execute(&mut conn)
        .await
        .unwrap();
    rps
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    if let Ok(filter) = std::env::var("PVBENCH_TRACE") {
        pvfleet::telemetry::init(pvfleet::config::LogFormat::Human, &filter);
    }
    let server = std::env::var("PVBENCH_DATABASE_URL").expect("run through scripts/bench/ingest");
    let mqtt = std::env::var("PVBENCH_MQTT_URL").expect("run through scripts/bench/ingest");
    let seed_obs: usize = std::env::var("PVBENCH_SEED_OBSERVATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let scale: usize = std::env::var("PVBENCH_SCALE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let (base, _) = server.rsplit_once('/').unwrap();
    let db = format!("{base}/pvbench");
    {
        let mut c = sqlx::PgConnection::connect(&server).await.unwrap();
        let _ = sqlx::query("DROP DATABASE IF EXISTS pvbench WITH (FORCE)")
            .execute(&mut c)
            .await;
        sqlx::query("CREATE DATABASE pvbench")
            .execute(&mut c)
            .await
            .unwrap();
    }
    let config = Config::resolve(Layer {
        database_url: Some(db.clone()),
        listen: Some("127.0.0.1:0".parse().unwrap()),
        mqtt_url: Some(mqtt.clone()),
        mqtt_client_id: Some("pvbench-service".into()),
        max_body_bytes: Some(16 << 20),
        // The 10,000-detection flight is one report.
        max_detections: Some(10_000),
        db_max_connections: Some(8),
        // The clients are all on one address, hundreds of requests a second: the rate
        // limits (on by default since the hardening issue) answered 429 and broke the run.
        rate_limit_per_ip: Some(0),
        rate_limit_per_token: Some(0),
        // PVBENCH_CACHE_MIB: the consolidation working-set budget (a large one holds the
        // whole site, as the design before the working set did: the anchor).
        consolidation_cache_mib: std::env::var("PVBENCH_CACHE_MIB")
            .ok()
            .map(|v| v.parse().expect("PVBENCH_CACHE_MIB is MiB")),
        ..Default::default()
    })
    .unwrap();
    let app = Application::build(config).await.unwrap();
    let addr = app.addr();
    let state = app.state().clone();
    let store = PgStore::connect(&db, 2, Duration::from_secs(5))
        .await
        .unwrap();
    for s in ["S1", "S2", "BIG"] {
        create_site(&store, s, None, None, None).await.unwrap();
    }
    for (s, u) in [("S1", "U1"), ("S1", "U2"), ("S2", "U3"), ("BIG", "U9")] {
        register_uav(&store, s, u, None).await.unwrap();
    }
    // PVBENCH_EXACT_DBSCAN=1: the consolidation before the statistical split (one defect per
    // DBSCAN cluster, every sighting indexed), the anchor the split is compared with.
    if std::env::var_os("PVBENCH_EXACT_DBSCAN").is_some() {
        for s in ["S1", "S2", "BIG"] {
            pvfleet::recluster::recluster(
                &state,
                s,
                pvfleet::recluster::ReclusterSettings {
                    split: Some(false),
                    ..Default::default()
                },
            )
            .await
            .unwrap();
        }
        println!("(exact DBSCAN, no statistical split)");
    }
    let tok = |role, sites: &[&str], uav: Option<&str>| TokenRequest {
        role,
        sites: sites.iter().map(|s| s.to_string()).collect(),
        uav: uav.map(String::from),
        label: None,
        expires_in_days: None,
    };
    let t1 = create_token(&store, &tok(Role::Ingest, &["S1"], Some("U1")))
        .await
        .unwrap()
        .token;
    let t2 = create_token(&store, &tok(Role::Ingest, &["S1"], Some("U2")))
        .await
        .unwrap()
        .token;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server_task = tokio::spawn(app.run_until(async move {
        let _ = rx.await;
    }));
    tokio::time::sleep(Duration::from_millis(500)).await;

    let only_flight = std::env::var_os("PVBENCH_ONLY_FLIGHT").is_some();
    eprintln!("COPY anchor...");
    let copy_rps = copy_anchor(&db, 100_000).await;
    let mut rows = Vec::new();
    if !only_flight {
        eprintln!("HTTP, 50 detections, 4 clients...");
        let mut r = http_run(addr, &t1, "S1", "U1", 50, 4, 150 * scale, None, "h50").await;
        r.what = "HTTP, 50 detections/report, 4 concurrent clients".into();
        rows.push(r.row(copy_rps));
        eprintln!("{}", rows.last().unwrap());
        eprintln!("HTTP, 1000 detections, 4 clients...");
        let mut r = http_run(addr, &t2, "S1", "U2", 1000, 4, 10 * scale, None, "h1k").await;
        r.what = "HTTP, 1,000 detections/report, 4 concurrent clients".into();
        rows.push(r.row(copy_rps));
        eprintln!("{}", rows.last().unwrap());
        eprintln!("HTTP at 100 reports/s of 50 detections...");
        let mut r = http_run(
            addr,
            &t1,
            "S1",
            "U1",
            50,
            4,
            250 * scale,
            Some(100.0),
            "rate",
        )
        .await;
        r.what = "HTTP, 50 detections/report, paced at 100 reports/s".into();
        rows.push(r.row(copy_rps));
        eprintln!("{}", rows.last().unwrap());
        let (host, port) = mqtt.trim_start_matches("mqtt://").rsplit_once(':').unwrap();
        let port: u16 = port.parse().unwrap();
        eprintln!("MQTT, 50 detections...");
        let mut r = mqtt_run((host, port), "S2", "U3", 50, 400 * scale).await;
        r.what = "MQTT QoS 1, 50 detections/report, publish → receipt".into();
        rows.push(r.row(copy_rps));
        eprintln!("{}", rows.last().unwrap());
        eprintln!("MQTT, 1000 detections...");
        let mut r = mqtt_run((host, port), "S2", "U3", 1000, 20 * scale).await;
        r.what = "MQTT QoS 1, 1,000 detections/report, publish → receipt".into();
        rows.push(r.row(copy_rps));
        eprintln!("{}", rows.last().unwrap());
    }

    // A 10,000-detection flight into a site already holding `seed_obs` observations.
    eprintln!("seeding site BIG with {seed_obs} observations...");
    let admin = Principal {
        token_id: "bench".into(),
        role: Role::Admin,
        uav_id: None,
        site_ids: vec![],
    };
    let mut rng = Rng(777);
    // About 3.5 sightings per defect, as the DBSCAN bench.
    let side = ((seed_obs as f64 / 3.5 * 10.0).sqrt() as u32).max(100);
    let t_seed = Instant::now();
    let mut seeded = 0;
    let mut i = 0;
    while seeded < seed_obs {
        let k = 5000.min(seed_obs - seeded);
        let body = make_report(&mut rng, &format!("seed-{i}"), "BIG", "U9", k, side).to_string();
        accept_report(&state, &admin, body.as_bytes(), Transport::Cli)
            .await
            .unwrap();
        seeded += k;
        i += 1;
        if i % 20 == 0 {
            eprintln!(
                "  {seeded} observations ({:.0}/s)",
                seeded as f64 / t_seed.elapsed().as_secs_f64()
            );
        }
    }
    let mut flight_ms = Vec::new();
    for run in 0..3 {
        let body = make_report(
            &mut rng,
            &format!("flight-{run}"),
            "BIG",
            "U9",
            10_000,
            side,
        )
        .to_string();
        let t = Instant::now();
        accept_report(&state, &admin, body.as_bytes(), Transport::Cli)
            .await
            .unwrap();
        flight_ms.push(t.elapsed().as_secs_f64() * 1000.0);
    }
    flight_ms.sort_by(f64::total_cmp);
    // What a defect row weighs (a row over ~2 kB is TOASTed, and each update pays for it).
    let (acc_b, poly_b, row_b, toast_b): (f64, f64, f64, i64) = sqlx::query_as(
        "SELECT avg(pg_column_size(acc))::float8, avg(pg_column_size(polygon))::float8,
                avg(pg_column_size(d.*))::float8,
                (SELECT pg_relation_size(reltoastrelid) FROM pg_class WHERE relname = 'defects')
         FROM defects d WHERE site_id = 'BIG'",
    )
    .fetch_one(
        state
            .store
            .postgis_pool()
            .expect("the benchmark runs on PostGIS"),
    )
    .await
    .unwrap();

    println!("COPY of observation rows (same columns, geography from WKT): {copy_rps:.0} rows/s");
    println!();
    println!("| run | reports/s | detections/s | p50 ms | p99 ms | of COPY rows/s |");
    println!("|---|---:|---:|---:|---:|---:|");
    for r in rows {
        println!("{r}");
    }
    println!();
    println!(
        "10,000-detection flight into a site holding {seed_obs} observations (in-process accept, commit included): {:.0} / {:.0} / {:.0} ms (3 runs)",
        flight_ms[0], flight_ms[1], flight_ms[2]
    );
    println!(
        "defect rows of site BIG: accumulator {acc_b:.0} B, polygon {poly_b:.0} B, whole row {row_b:.0} B on average; TOAST {toast_b} B"
    );
    let _ = tx.send(());
    let _ = server_task.await;
}
