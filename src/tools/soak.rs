//! `pvfleet soak`: a simulated fleet sending reports to a running service at a steady rate
//! for a long time, half of the UAVs over HTTP and half over MQTT, while a SCADA poller and a
//! dashboard read. It measures what a soak is for: throughput held, latency (HTTP: request
//! to answer; MQTT: publish to receipt) per window and overall, errors, and the service's
//! resident memory over time, which must stay flat. Writes a JSON summary, a CSV of 10 s
//! windows and an SVG plot.

use crate::tools::simulate::Api;
use anyhow::{bail, Context};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_sim::flight::{dedup_onboard, fly, reports, Camera, DetectorModel, FlightPlan};
use serde::Serialize;
use serde_json::Value;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What `pvfleet soak` was asked.
#[derive(Debug, Clone, clap::Args)]
pub struct SoakArgs {
    /// The service's base URL.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub url: String,
    /// An admin token (it sets up the site, the UAVs and their ingest tokens).
    #[arg(long, env = "PVFLEET_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Resend each UAV's first pass over and over (same report ids: answered as
    /// duplicates, nothing new stored): the whole ingest path without the index growing.
    #[arg(long)]
    pub replays: bool,
    /// Fly every pass over the same ground (new report ids, the same defects): each defect
    /// is re-observed thousands of times, the dense case the consolidation index must
    /// survive (docs/RELIABILITY.md).
    #[arg(long, conflicts_with = "replays")]
    pub same_ground: bool,
    /// Consolidate the site with exact DBSCAN, one defect per cluster (no statistical split,
    /// no saturation): the consolidation before the clean-list issue, as the anchor a run
    /// is compared with.
    #[arg(long)]
    pub exact_dbscan: bool,
    /// Only redraw the SVG of an earlier run from its JSON (beside it), then exit.
    #[arg(long, value_name = "JSON")]
    pub replot: Option<PathBuf>,
    /// The broker the service listens on; without it every UAV uses HTTP.
    #[arg(long)]
    pub mqtt_url: Option<String>,
    /// Simulated UAVs (half over MQTT when --mqtt-url is given).
    #[arg(long, default_value_t = 20)]
    pub uavs: usize,
    /// Seconds between two reports of one UAV at 1× (a UAV flushing its outbox).
    #[arg(long, default_value_t = 10.0)]
    pub interval_s: f64,
    /// Rate multiplier: 10 sends ten times as often.
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    /// How long to run, seconds.
    #[arg(long, default_value_t = 600)]
    pub duration_s: u64,
    /// The service's process id, to sample its resident memory (Linux /proc).
    #[arg(long)]
    pub service_pid: Option<u32>,
    /// The site to report on (created when missing).
    #[arg(long, default_value = "SOAK")]
    pub site: String,
    /// A name for this run in the outputs.
    #[arg(long, default_value = "soak")]
    pub label: String,
    /// Where the JSON, CSV and SVG go.
    #[arg(long, default_value = "target/soak")]
    pub out: PathBuf,
}

/// One sent report.
#[derive(Debug, Clone, Copy)]
struct Sample {
    /// Seconds since the start when the answer came.
    t_s: f64,
    latency_ms: f64,
    ok: bool,
    mqtt: bool,
}

/// A 10 s window of the run.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Window {
    /// End of the window, seconds since the start.
    pub t_s: f64,
    /// Reports stored (or duplicate) per second.
    pub reports_per_s: f64,
    /// Errors in the window.
    pub errors: usize,
    /// Latency percentiles, ms.
    pub p50_ms: f64,
    /// See `p50_ms`.
    pub p99_ms: f64,
    /// The service's resident memory at the window's end, MiB.
    pub rss_mib: Option<f64>,
    /// Of that, the consolidation index (every observation of the site stays in memory:
    /// `pvfleet_consolidation_index_bytes`), MiB.
    pub index_mib: Option<f64>,
}

/// What the run measured.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct SoakSummary {
    /// The run's name.
    pub label: String,
    /// UAVs, and of those over MQTT.
    pub uavs: usize,
    /// See `uavs`.
    pub uavs_mqtt: usize,
    /// Seconds run.
    pub duration_s: f64,
    /// The rate asked for, reports/s over the fleet.
    pub target_reports_per_s: f64,
    /// Reports stored per second, and detections.
    pub reports_per_s: f64,
    /// See `reports_per_s`.
    pub detections_per_s: f64,
    /// Reports answered stored or duplicate.
    pub reports_ok: usize,
    /// Reports refused, failed or unanswered within 30 s.
    pub errors: usize,
    /// Latency over the run, ms: HTTP and MQTT together, then each.
    pub p50_ms: f64,
    /// See `p50_ms`.
    pub p99_ms: f64,
    /// See `p50_ms`.
    pub max_ms: f64,
    /// p99 of the HTTP reports.
    pub p99_http_ms: f64,
    /// p99 of the MQTT reports (publish to receipt).
    pub p99_mqtt_ms: f64,
    /// Resident memory of the service: first sample, last, largest, MiB.
    pub rss_start_mib: Option<f64>,
    /// See `rss_start_mib`.
    pub rss_end_mib: Option<f64>,
    /// See `rss_start_mib`.
    pub rss_max_mib: Option<f64>,
    /// Least-squares slope of the resident memory over the second half, MiB per minute.
    pub rss_slope_mib_per_min: Option<f64>,
    /// The consolidation index at the end, MiB, and the observations it holds.
    pub index_end_mib: Option<f64>,
    /// See `index_end_mib`.
    pub index_observations: Option<u64>,
    /// Of those, the ones in the neighbour index at the end (the rest were absorbed).
    #[serde(default)]
    pub index_indexed: Option<u64>,
    /// Live defects the index held at the end.
    #[serde(default)]
    pub index_defects: Option<u64>,
    /// Slope of the resident memory less the index over the second half, MiB per minute:
    /// what must be flat.
    pub rest_slope_mib_per_min: Option<f64>,
    /// Reads (SCADA polls and dashboard pages) answered, and failed.
    pub reads_ok: usize,
    /// See `reads_ok`.
    pub reads_failed: usize,
    /// The 10 s windows.
    pub windows: Vec<Window>,
}

impl SoakSummary {
    /// A Markdown table row: label, UAVs, target and achieved rate, latency, errors, memory.
    pub fn markdown_row(&self) -> String {
        let mem = match (self.rss_start_mib, self.rss_end_mib, self.rss_max_mib) {
            (Some(a), Some(b), Some(m)) => format!(
                "{a:.0} → {b:.0} (max {m:.0}); {:+.2} MiB/min",
                self.rss_slope_mib_per_min.unwrap_or(0.0)
            ),
            _ => "not sampled".into(),
        };
        let index = match (self.index_end_mib, self.index_observations) {
            (Some(m), Some(n)) => format!(
                "{m:.1} MiB for {n} observations{}; the rest {:+.2} MiB/min",
                match (self.index_indexed, self.index_defects) {
                    (Some(i), Some(d)) => format!(" ({i} indexed, {d} defects)"),
                    _ => String::new(),
                },
                self.rest_slope_mib_per_min.unwrap_or(0.0)
            ),
            _ => "not sampled".into(),
        };
        format!(
            "| {} | {} ({} MQTT) | {:.0} s | {:.1} | {:.1} | {:.0} | {:.1} | {:.1} (HTTP {:.1}, MQTT {:.1}) | {:.0} | {} | {} / {} | {mem} | {index} |",
            self.label,
            self.uavs,
            self.uavs_mqtt,
            self.duration_s,
            self.target_reports_per_s,
            self.reports_per_s,
            self.detections_per_s,
            self.p50_ms,
            self.p99_ms,
            self.p99_http_ms,
            self.p99_mqtt_ms,
            self.max_ms,
            self.errors,
            self.reads_ok,
            self.reads_failed,
        )
    }
}

/// The value at quantile `q` of `v` (sorted here), 0 when empty.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let i = ((v.len() as f64 - 1.0) * q).round() as usize;
    v[i.min(v.len() - 1)]
}

/// Least-squares slope of y over x.
fn slope(points: &[(f64, f64)]) -> Option<f64> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |a, p| (a.0 + p.0 / n, a.1 + p.1 / n));
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// Resident memory of `pid` in MiB (Linux).
fn rss_mib(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

/// The service's consolidation index, from its `/metrics`: (MiB, observations, and of
/// those indexed, and live defects held; the last two where the service reports them).
async fn index_of(
    http: &reqwest::Client,
    base: &str,
) -> Option<(f64, u64, Option<u64>, Option<u64>)> {
    let text = http
        .get(format!("{base}/metrics"))
        .send()
        .await
        .ok()?
        .text()
        .await
        .ok()?;
    let value = |name: &str| -> Option<f64> {
        text.lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' '))
            .and_then(|v| v.trim().parse().ok())
    };
    Some((
        value("pvfleet_consolidation_index_bytes")? / (1024.0 * 1024.0),
        value("pvfleet_consolidation_index_observations")? as u64,
        value("pvfleet_consolidation_index_indexed").map(|v| v as u64),
        value("pvfleet_consolidation_index_defects").map(|v| v as u64),
    ))
}

/// Report bodies for each UAV, from simulated flights over a 5 MW plant; a UAV cycles
/// through its own and sends each with a fresh id and time (a re-inspection).
fn fleet_reports(site: &str, uavs: &[String]) -> Vec<Vec<Value>> {
    let cfg = pvfleet_sim::eval::EvalConfig {
        modules: 10_000,
        uavs: uavs.len(),
        flights_per_uav: 1,
        seed: 2025,
        ..Default::default()
    };
    let (plant, truth) = pvfleet_sim::eval::scenario(&cfg);
    let start = chrono::Utc::now();
    uavs.iter()
        .enumerate()
        .map(|(k, uav)| {
            let mut rng = pvfleet_sim::eval::flight_rng(cfg.seed, k);
            let f = fly(
                &plant,
                &truth,
                &FlightPlan::default(),
                &Camera::default(),
                &DetectorModel::default(),
                &mut rng,
            );
            let merged = dedup_onboard(
                &f.detections,
                DbscanParams::default(),
                Some(f.frame_sigma_m),
            );
            reports(
                &pvfleet_sim::flight::FlightLabel {
                    site,
                    uav,
                    flight_id: &format!("{uav}-soak"),
                    inspection: None,
                },
                start,
                &f,
                &merged,
                50,
            )
            .iter()
            .filter_map(|r| serde_json::from_str(r).ok())
            .collect()
        })
        .collect()
}

/// How far north each pass of a UAV over its flight moves: fresh ground (the next plant
/// section), so that a defect is re-observed about as often as real re-inspections see it
/// (by the other UAVs on the same pass), not thousands of times in ten minutes.
const PASS_SHIFT_DEG: f64 = 0.004;

/// The next report of a UAV: its `n`-th, with a unique id and the current time, on the
/// ground of its pass.
fn next_report(pool: &[Value], uav: &str, n: usize, same_ground: bool) -> Value {
    let pass = n / pool.len();
    let moved = if same_ground { 0 } else { pass };
    let mut r = pool[n % pool.len()].clone();
    r["report_id"] = Value::from(format!("{uav}-soak-{n:07}"));
    r["flight_id"] = Value::from(format!("{uav}-soak-{pass}"));
    r["ts_utc"] =
        Value::from(chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true));
    let shift = |p: &mut Value| {
        if let Some(lat) = p[0].as_f64() {
            p[0] = Value::from(lat + PASS_SHIFT_DEG * moved as f64);
        }
    };
    if let Some(ds) = r["detections"].as_array_mut() {
        for d in ds {
            d.as_object_mut().map(|o| o.remove("captured_utc"));
            shift(&mut d["centroid_wgs84"]);
            if let Some(ring) = d["polygon_wgs84"].as_array_mut() {
                ring.iter_mut().for_each(shift);
            }
        }
    }
    r
}

/// The `n`-th report of a UAV: a fresh one, or in replay mode its first pass again.
fn report_to_send(
    first_pass: &[Value],
    pool: &[Value],
    uav: &str,
    n: usize,
    same_ground: bool,
) -> Value {
    if first_pass.is_empty() {
        next_report(pool, uav, n, same_ground)
    } else {
        first_pass[n % first_pass.len()].clone()
    }
}

type Log = Arc<Mutex<Vec<Sample>>>;

/// What each simulated UAV needs: who it is, what it sends, how often, until when, and
/// where it records.
struct UavRun {
    uav: String,
    /// In replay mode the first pass, resent byte for byte (see `SoakArgs::replays`);
    /// empty otherwise.
    first_pass: Vec<Value>,
    pool: Vec<Value>,
    /// Every pass over the same ground (`SoakArgs::same_ground`).
    same_ground: bool,
    every: Duration,
    until: Instant,
    t0: Instant,
    log: Log,
}

fn record(log: &Log, t0: Instant, sent: Instant, ok: bool, mqtt: bool) {
    let now = Instant::now();
    log.lock().expect("not poisoned").push(Sample {
        t_s: (now - t0).as_secs_f64(),
        latency_ms: (now - sent).as_secs_f64() * 1e3,
        ok,
        mqtt,
    });
}

/// One UAV over HTTP: a report every `every`, one at a time.
async fn http_uav(http: reqwest::Client, url: String, token: String, run: UavRun) {
    let UavRun {
        uav,
        first_pass,
        pool,
        same_ground,
        every,
        until,
        t0,
        log,
    } = run;
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut n = 0;
    while Instant::now() < until {
        tick.tick().await;
        if Instant::now() >= until {
            break;
        }
        let body = report_to_send(&first_pass, &pool, &uav, n, same_ground).to_string();
        n += 1;
        let sent = Instant::now();
        let ok = match http
            .post(format!("{url}/api/v1/reports"))
            .bearer_auth(&token)
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
        {
            Ok(r) => matches!(r.status().as_u16(), 200 | 201),
            Err(_) => false,
        };
        record(&log, t0, sent, ok, false);
    }
}

/// One UAV over MQTT: publishes QoS 1 and waits for the receipt, one at a time.
async fn mqtt_uav(
    broker: crate::mqtt::MqttSettings,
    site: String,
    run: UavRun,
) -> anyhow::Result<()> {
    let UavRun {
        uav,
        first_pass,
        pool,
        same_ground,
        every,
        until,
        t0,
        log,
    } = run;
    let mut opts = rumqttc::MqttOptions::new(
        format!("pvfleet-soak-{uav}"),
        broker.host.clone(),
        broker.port,
    );
    opts.set_keep_alive(Duration::from_secs(15));
    opts.set_max_packet_size(4 << 20, 4 << 20);
    if let Some((u, p)) = &broker.credentials {
        opts.set_credentials(u.clone(), p.clone());
    }
    let (client, mut events) = rumqttc::AsyncClient::new(opts, 64);
    client
        .subscribe(
            crate::mqtt::receipt_topic(&site, &uav),
            rumqttc::QoS::AtLeastOnce,
        )
        .await?;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Value>();
    let (sub_tx, mut sub_rx) = tokio::sync::mpsc::unbounded_channel::<()>();
    let pump = tokio::spawn(async move {
        loop {
            match events.poll().await {
                Ok(rumqttc::Event::Incoming(rumqttc::Packet::SubAck(_))) => {
                    let _ = sub_tx.send(());
                }
                Ok(rumqttc::Event::Incoming(rumqttc::Packet::Publish(p))) => {
                    if let Ok(v) = serde_json::from_slice::<Value>(&p.payload) {
                        let _ = tx.send(v);
                    }
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        }
    });
    tokio::time::timeout(Duration::from_secs(15), sub_rx.recv())
        .await
        .context("the broker did not confirm the receipts subscription")?;
    let topic = format!("pvfleet/v1/sites/{site}/uavs/{uav}/reports");
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut n = 0;
    while Instant::now() < until {
        tick.tick().await;
        if Instant::now() >= until {
            break;
        }
        let r = report_to_send(&first_pass, &pool, &uav, n, same_ground);
        n += 1;
        let id = r["report_id"].as_str().unwrap_or_default().to_string();
        let sent = Instant::now();
        client
            .publish(&topic, rumqttc::QoS::AtLeastOnce, false, r.to_string())
            .await?;
        let got = tokio::time::timeout(Duration::from_secs(30), async {
            while let Some(v) = rx.recv().await {
                if v["report_id"] == id.as_str() {
                    return matches!(v["status"].as_str(), Some("stored" | "duplicate"));
                }
            }
            false
        })
        .await
        .unwrap_or(false);
        record(&log, t0, sent, got, true);
    }
    pump.abort();
    let _ = client.disconnect().await;
    Ok(())
}

/// Runs the soak and writes its outputs.
pub async fn soak(args: &SoakArgs) -> anyhow::Result<SoakSummary> {
    if args.uavs == 0 || args.interval_s <= 0.0 || args.rate <= 0.0 || args.duration_s == 0 {
        bail!("--uavs, --interval-s, --rate and --duration-s must be positive");
    }
    let token = args
        .token
        .clone()
        .context("--token (or PVFLEET_TOKEN) is needed: an admin token of the service")?;
    crate::install_tls_provider();
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .pool_max_idle_per_host(args.uavs + 4)
        .build()?;
    let api = Api {
        http: http.clone(),
        base: args.url.trim_end_matches('/').to_string(),
        admin: token.clone(),
    };
    let uavs: Vec<String> = (1..=args.uavs).map(|k| format!("SOAK-{k:03}")).collect();
    let tokens = api
        .set_up_fleet(&args.site, "Soak plant (simulated)", &uavs, "pvfleet soak")
        .await?;
    if args.exact_dbscan {
        let (status, body) = api
            .post(
                &format!("/api/v1/admin/sites/{}/recluster", args.site),
                &token,
                &serde_json::json!({"split": "none"}),
            )
            .await?;
        anyhow::ensure!(
            status == 200,
            "switching the site to exact DBSCAN: {status} {body}"
        );
    }
    let broker = match &args.mqtt_url {
        Some(u) => Some(
            crate::mqtt::MqttSettings::from_url(u, "pvfleet-soak".into(), None)
                .map_err(|e| anyhow::anyhow!("--mqtt-url: {e}"))?,
        ),
        None => None,
    };
    let pools = fleet_reports(&args.site, &uavs);
    let detections_per_report = {
        let all: Vec<usize> = pools
            .iter()
            .flatten()
            .map(|r| r["detections"].as_array().map_or(0, Vec::len))
            .collect();
        all.iter().sum::<usize>() as f64 / all.len().max(1) as f64
    };
    let every = Duration::from_secs_f64(args.interval_s / args.rate);
    let t0 = Instant::now();
    let until = t0 + Duration::from_secs(args.duration_s);
    let log: Log = Arc::new(Mutex::new(Vec::new()));
    let mut tasks = tokio::task::JoinSet::new();
    let mut uavs_mqtt = 0;
    for (k, uav) in uavs.iter().enumerate() {
        let pool = pools[k].clone();
        if pool.is_empty() {
            continue;
        }
        // Spread the UAVs over the interval so they do not all send at once.
        let phase = every.mul_f64(k as f64 / uavs.len() as f64);
        let run = UavRun {
            uav: uav.clone(),
            first_pass: if args.replays {
                (0..pool.len())
                    .map(|i| next_report(&pool, uav, i, false))
                    .collect()
            } else {
                Vec::new()
            },
            pool,
            same_ground: args.same_ground,
            every,
            until,
            t0,
            log: log.clone(),
        };
        match (&broker, k % 2 == 1) {
            (Some(b), true) => {
                uavs_mqtt += 1;
                let (b, site) = (b.clone(), args.site.clone());
                tasks.spawn(async move {
                    tokio::time::sleep(phase).await;
                    mqtt_uav(b, site, run).await
                });
            }
            _ => {
                let (http, url, token) = (http.clone(), api.base.clone(), tokens[uav].clone());
                tasks.spawn(async move {
                    tokio::time::sleep(phase).await;
                    http_uav(http, url, token, run).await;
                    Ok(())
                });
            }
        }
    }
    // Readers: a SCADA poll every 2 s and a dashboard page every 10 s.
    let reads = Arc::new(Mutex::new((0usize, 0usize)));
    for (path, period) in [
        (format!("/api/v1/scada/sites/{}/summary", args.site), 2.0),
        (
            format!(
                "/api/v1/sites/{}/defects?limit=100&sort=-temp_peak_c",
                args.site
            ),
            10.0,
        ),
    ] {
        let (http, url, token, reads) =
            (http.clone(), api.base.clone(), token.clone(), reads.clone());
        tasks.spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs_f64(period));
            while Instant::now() < until {
                tick.tick().await;
                if Instant::now() >= until {
                    break;
                }
                let ok = match http
                    .get(format!("{url}{path}"))
                    .bearer_auth(&token)
                    .send()
                    .await
                {
                    Ok(r) => r.status().is_success() && r.bytes().await.is_ok(),
                    Err(_) => false,
                };
                let mut g = reads.lock().expect("not poisoned");
                if ok {
                    g.0 += 1;
                } else {
                    g.1 += 1;
                }
            }
            Ok(())
        });
    }
    // Memory samples and progress, every second.
    let bar = indicatif::ProgressBar::new(args.duration_s).with_style(
        indicatif::ProgressStyle::with_template("{spinner} {msg:40} {bar:30} {pos}/{len} s")
            .expect("a valid template"),
    );
    let mut rss: Vec<(f64, f64)> = Vec::new();
    let mut index: Vec<(f64, f64, u64)> = Vec::new();
    // The last reading's indexed sightings and defects held.
    let mut held: (Option<u64>, Option<u64>) = (None, None);
    let mut second = 0u64;
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_secs(1)).await;
        second += 1;
        let t = t0.elapsed().as_secs_f64();
        if let Some(m) = args.service_pid.and_then(rss_mib) {
            rss.push((t, m));
            if second % 5 == 0 {
                if let Some((mib, n, indexed, defects)) = index_of(&http, &api.base).await {
                    index.push((t, mib, n));
                    held = (indexed, defects);
                }
            }
        }
        let (ok, err) = {
            let g = log.lock().expect("not poisoned");
            (
                g.iter().filter(|s| s.ok).count(),
                g.iter().filter(|s| !s.ok).count(),
            )
        };
        bar.set_position((t as u64).min(args.duration_s));
        bar.set_message(format!("{} reports stored, {err} errors", ok));
    }
    bar.finish_and_clear();
    while let Some(r) = tasks.join_next().await {
        r.context("a simulated UAV panicked")??;
    }
    // Rates over the asked duration: a report answered after it (the last one in flight)
    // is not counted.
    let elapsed = args.duration_s as f64;
    let samples: Vec<Sample> = log
        .lock()
        .expect("not poisoned")
        .iter()
        .filter(|s| s.t_s <= elapsed)
        .copied()
        .collect();
    let mut windows = Vec::new();
    let mut w_end = 10.0;
    while w_end <= elapsed + 1e-9 {
        let in_w: Vec<&Sample> = samples
            .iter()
            .filter(|s| s.t_s > w_end - 10.0 && s.t_s <= w_end)
            .collect();
        let mut lat: Vec<f64> = in_w.iter().filter(|s| s.ok).map(|s| s.latency_ms).collect();
        windows.push(Window {
            t_s: w_end,
            reports_per_s: in_w.iter().filter(|s| s.ok).count() as f64 / 10.0,
            errors: in_w.iter().filter(|s| !s.ok).count(),
            p50_ms: quantile(&mut lat, 0.5),
            p99_ms: quantile(&mut lat, 0.99),
            rss_mib: rss
                .iter()
                .rev()
                .find(|(t, _)| *t <= w_end + 0.5)
                .map(|(_, m)| *m),
            index_mib: index
                .iter()
                .rev()
                .find(|(t, ..)| *t <= w_end + 0.5)
                .map(|(_, m, _)| *m),
        });
        w_end += 10.0;
    }
    let ok: Vec<&Sample> = samples.iter().filter(|s| s.ok).collect();
    let lat = |f: &dyn Fn(&Sample) -> bool| -> Vec<f64> {
        ok.iter().filter(|s| f(s)).map(|s| s.latency_ms).collect()
    };
    let mut all = lat(&|_| true);
    let second_half: Vec<(f64, f64)> = rss
        .iter()
        .filter(|(t, _)| *t >= elapsed / 2.0)
        .map(|(t, m)| (t / 60.0, *m))
        .collect();
    // The resident memory less the index, where both were sampled at once.
    let rest: Vec<(f64, f64)> = index
        .iter()
        .filter(|(t, ..)| *t >= elapsed / 2.0)
        .filter_map(|(t, mib, _)| {
            rss.iter()
                .find(|(rt, _)| (rt - t).abs() < 0.5)
                .map(|(_, r)| (t / 60.0, r - mib))
        })
        .collect();
    let (reads_ok, reads_failed) = *reads.lock().expect("not poisoned");
    let summary = SoakSummary {
        label: args.label.clone(),
        uavs: args.uavs,
        uavs_mqtt,
        duration_s: elapsed,
        target_reports_per_s: args.uavs as f64 / every.as_secs_f64(),
        reports_per_s: ok.len() as f64 / elapsed,
        detections_per_s: ok.len() as f64 * detections_per_report / elapsed,
        reports_ok: ok.len(),
        errors: samples.len() - ok.len(),
        p50_ms: quantile(&mut all, 0.5),
        p99_ms: quantile(&mut all, 0.99),
        max_ms: all.last().copied().unwrap_or(0.0),
        p99_http_ms: quantile(&mut lat(&|s| !s.mqtt), 0.99),
        p99_mqtt_ms: quantile(&mut lat(&|s| s.mqtt), 0.99),
        rss_start_mib: rss.first().map(|r| r.1),
        rss_end_mib: rss.last().map(|r| r.1),
        rss_max_mib: rss.iter().map(|r| r.1).reduce(f64::max),
        rss_slope_mib_per_min: slope(&second_half),
        index_end_mib: index.last().map(|i| i.1),
        index_observations: index.last().map(|i| i.2),
        index_indexed: held.0,
        index_defects: held.1,
        rest_slope_mib_per_min: slope(&rest),
        reads_ok,
        reads_failed,
        windows,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("while creating {}", args.out.display()))?;
    let base = args.out.join(format!("soak-{}", args.label));
    std::fs::write(
        base.with_extension("json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    let mut csv = String::from("t_s,reports_per_s,errors,p50_ms,p99_ms,rss_mib,index_mib\n");
    for w in &summary.windows {
        let mib = |m: Option<f64>| m.map_or(String::new(), |m| format!("{m:.1}"));
        csv.push_str(&format!(
            "{:.0},{:.2},{},{:.1},{:.1},{},{}\n",
            w.t_s,
            w.reports_per_s,
            w.errors,
            w.p50_ms,
            w.p99_ms,
            mib(w.rss_mib),
            mib(w.index_mib)
        ));
    }
    std::fs::write(base.with_extension("csv"), csv)?;
    std::fs::write(base.with_extension("svg"), plot(&summary))?;
    Ok(summary)
}

/// Redraws the SVG of an earlier run from its JSON summary; returns where it wrote.
pub fn replot(json: &std::path::Path) -> anyhow::Result<PathBuf> {
    let text = std::fs::read_to_string(json)
        .with_context(|| format!("while reading {}", json.display()))?;
    let summary: SoakSummary = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a pvfleet soak summary", json.display()))?;
    let svg = json.with_extension("svg");
    std::fs::write(&svg, plot(&summary))
        .with_context(|| format!("while writing {}", svg.display()))?;
    Ok(svg)
}

/// Three stacked panels over time: reports/s, p50 and p99 latency, resident memory.
pub fn plot(s: &SoakSummary) -> String {
    let (w, panel_h, left, top) = (760.0, 150.0, 70.0, 40.0);
    let t_max = s.windows.last().map_or(1.0, |x| x.t_s).max(1.0);
    type Series<'a> = (&'a str, &'a str, Vec<(f64, f64)>);
    let panels: Vec<(&str, Vec<Series>)> = vec![
        (
            "reports/s",
            vec![(
                "stored",
                "#1f77b4",
                s.windows.iter().map(|x| (x.t_s, x.reports_per_s)).collect(),
            )],
        ),
        (
            "latency, ms",
            vec![
                (
                    "p50",
                    "#2ca02c",
                    s.windows.iter().map(|x| (x.t_s, x.p50_ms)).collect(),
                ),
                (
                    "p99",
                    "#d62728",
                    s.windows.iter().map(|x| (x.t_s, x.p99_ms)).collect(),
                ),
            ],
        ),
        (
            "service memory, MiB",
            vec![
                (
                    "RSS",
                    "#9467bd",
                    s.windows
                        .iter()
                        .filter_map(|x| x.rss_mib.map(|m| (x.t_s, m)))
                        .collect(),
                ),
                (
                    "index",
                    "#ff7f0e",
                    s.windows
                        .iter()
                        .filter_map(|x| x.index_mib.map(|m| (x.t_s, m)))
                        .collect(),
                ),
                (
                    "rest",
                    "#7f7f7f",
                    s.windows
                        .iter()
                        .filter_map(|x| Some((x.t_s, x.rss_mib? - x.index_mib?)))
                        .collect(),
                ),
            ],
        ),
    ];
    let h = top + panels.len() as f64 * (panel_h + 40.0) + 20.0;
    let mut out = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\
         <text x=\"{left}\" y=\"22\" font-size=\"15\">pvfleet soak: {} ({} UAVs, {:.1} reports/s asked, {} errors)</text>",
        pvfleet_core::export::xml_escape(&s.label),
        s.uavs,
        s.target_reports_per_s,
        s.errors
    );
    let plot_w = w - left - 20.0;
    for (i, (title, series)) in panels.iter().enumerate() {
        let y0 = top + i as f64 * (panel_h + 40.0) + 10.0;
        let y_max = series
            .iter()
            .flat_map(|x| x.2.iter().map(|p| p.1))
            .fold(0.0f64, f64::max)
            .max(1e-9)
            * 1.15;
        out.push_str(&format!(
            "<text x=\"{left}\" y=\"{:.1}\">{title}</text>\
             <rect x=\"{left}\" y=\"{y0:.1}\" width=\"{plot_w:.1}\" height=\"{panel_h}\" fill=\"none\" stroke=\"#999\"/>\
             <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\
             <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">0</text>\
             <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{:.0} s</text>",
            y0 - 4.0,
            left - 4.0,
            y0 + 10.0,
            fmt_axis(y_max),
            left - 4.0,
            y0 + panel_h,
            left + plot_w,
            y0 + panel_h + 14.0,
            t_max
        ));
        for (k, (name, colour, pts)) in series.iter().enumerate() {
            let path: Vec<String> = pts
                .iter()
                .map(|(t, v)| {
                    format!(
                        "{:.1},{:.1}",
                        left + plot_w * t / t_max,
                        y0 + panel_h - panel_h * v / y_max
                    )
                })
                .collect();
            out.push_str(&format!(
                "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.5\" points=\"{}\"/>\
                 <text x=\"{:.1}\" y=\"{:.1}\" fill=\"{colour}\">{name}</text>",
                path.join(" "),
                left + plot_w - 50.0 * (series.len() - k) as f64,
                y0 - 4.0
            ));
        }
    }
    out.push_str("</svg>\n");
    out
}

fn fmt_axis(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_slopes() {
        let mut v = vec![5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(quantile(&mut v, 0.5), 3.0);
        assert_eq!(quantile(&mut v, 0.99), 5.0);
        assert_eq!(quantile(&mut [], 0.5), 0.0);
        let flat: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 100.0)).collect();
        assert_eq!(slope(&flat), Some(0.0));
        let rising: Vec<(f64, f64)> = (0..10)
            .map(|i| (i as f64, 100.0 + 2.5 * i as f64))
            .collect();
        assert!((slope(&rising).unwrap() - 2.5).abs() < 1e-9);
        assert_eq!(slope(&flat[..2]), None);
    }

    #[test]
    fn each_report_of_a_uav_gets_its_own_id_and_flight() {
        let pool = vec![
            serde_json::json!({"report_id": "x", "detections": [{"id": "a",
            "captured_utc": "2025-01-01T00:00:00Z", "centroid_wgs84": [49.0, 26.0],
            "polygon_wgs84": [[49.0, 26.0], [49.1, 26.0], [49.0, 26.1]]}]}),
        ];
        let a = next_report(&pool, "U", 0, false);
        let b = next_report(&pool, "U", 1, false);
        assert_ne!(a["report_id"], b["report_id"]);
        assert_ne!(a["flight_id"], b["flight_id"]);
        assert!(a["detections"][0].get("captured_utc").is_none());
        // The second pass is on fresh ground, moved as a whole.
        assert_eq!(a["detections"][0]["centroid_wgs84"][0], 49.0);
        let lat = |v: &Value, i: usize| v["detections"][0]["polygon_wgs84"][i][0].as_f64().unwrap();
        assert!((lat(&b, 1) - lat(&a, 1) - PASS_SHIFT_DEG).abs() < 1e-12);
        assert_eq!(b["detections"][0]["centroid_wgs84"][1], 26.0);
        // On the same ground (the dense soak) the second pass is where the first was.
        let c = next_report(&pool, "U", 1, true);
        assert_ne!(c["report_id"], a["report_id"]);
        assert_eq!(
            c["detections"][0]["polygon_wgs84"],
            a["detections"][0]["polygon_wgs84"]
        );
    }

    #[test]
    fn the_plot_is_svg_with_a_line_per_series() {
        let s = SoakSummary {
            label: "<t>".into(),
            uavs: 2,
            uavs_mqtt: 1,
            duration_s: 20.0,
            target_reports_per_s: 0.2,
            reports_per_s: 0.2,
            detections_per_s: 5.0,
            reports_ok: 4,
            errors: 0,
            p50_ms: 10.0,
            p99_ms: 20.0,
            max_ms: 20.0,
            p99_http_ms: 20.0,
            p99_mqtt_ms: 15.0,
            rss_start_mib: Some(40.0),
            rss_end_mib: Some(41.0),
            rss_max_mib: Some(41.0),
            rss_slope_mib_per_min: Some(0.1),
            index_end_mib: Some(1.0),
            index_observations: Some(4000),
            index_indexed: Some(1500),
            index_defects: Some(300),
            rest_slope_mib_per_min: Some(0.0),
            reads_ok: 3,
            reads_failed: 0,
            windows: (1..=2)
                .map(|i| Window {
                    t_s: 10.0 * i as f64,
                    reports_per_s: 0.2,
                    errors: 0,
                    p50_ms: 10.0,
                    p99_ms: 20.0,
                    rss_mib: Some(40.0 + i as f64),
                    index_mib: Some(1.0),
                })
                .collect(),
        };
        let svg = plot(&s);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<polyline").count(), 6);
        assert!(svg.contains("&lt;t&gt;"), "the label is escaped");
        assert!(s.markdown_row().contains("40 → 41 (max 41)"));
    }
}
