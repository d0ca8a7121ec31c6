//! `pvfleet simulate`: a simulated fleet (`pvfleet_sim::flight`) flying a plant and sending
//! its v1 reports to a running service the way UAVs do: over HTTP (`POST /api/v1/reports`
//! with each UAV's ingest token) and over MQTT (QoS 1 to the UAV's reports topic, confirmed
//! by the receipt the service publishes after its commit). It sets the site up through the
//! admin API (site, UAVs, ingest tokens, optionally the module layout), then scores what the
//! service stored against the simulation's ground truth.

use anyhow::{bail, Context};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::geodesy::{haversine_m, LatLon};
use pvfleet_sim::flight::{dedup_onboard, fly, reports, Camera, Defect, DetectorModel, FlightPlan};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::time::Duration;

/// How the reports travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    /// Every UAV over HTTP.
    Http,
    /// Every UAV over MQTT.
    Mqtt,
    /// The first UAV over MQTT, the others over HTTP.
    Both,
}

/// What `pvfleet simulate` was asked.
#[derive(Debug, Clone, clap::Args)]
pub struct SimulateArgs {
    /// The service's base URL.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub url: String,
    /// An admin token (it sets up the site, the UAVs and their ingest tokens).
    #[arg(long, env = "PVFLEET_TOKEN", hide_env_values = true)]
    pub token: String,
    /// The MQTT broker the service listens on (needed for `--transport mqtt|both`).
    #[arg(long)]
    pub mqtt_url: Option<String>,
    /// How reports travel.
    #[arg(long, value_enum, default_value_t = Transport::Http)]
    pub transport: Transport,
    /// The site to report on (created when missing).
    #[arg(long, default_value = "SIM-5MW")]
    pub site: String,
    /// The plant and fleet (the same as `pvfleet eval` simulates).
    #[command(flatten)]
    pub fleet: crate::tools::eval::FleetArgs,
    /// Fly with plain GNSS instead of RTK.
    #[arg(long)]
    pub no_rtk: bool,
    /// Import the plant's module layout first (turns module-aware consolidation on).
    #[arg(long)]
    pub import_layout: bool,
}

/// What the simulated fleet did and how the service's defect list scores against the truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationSummary {
    /// Ground-truth defects.
    pub truth: usize,
    /// Flights flown.
    pub flights: usize,
    /// Frames the onboard detectors processed.
    pub frames: u64,
    /// Per-frame detections (what frame-wise reporting would have sent).
    pub frame_detections: usize,
    /// Onboard-de-duplicated detections sent.
    pub detections_sent: usize,
    /// Of those, repeats of a defect already sent (by this or another flight).
    pub duplicates_sent: usize,
    /// Reports sent over HTTP and over MQTT.
    pub reports_http: usize,
    /// See `reports_http`.
    pub reports_mqtt: usize,
    /// Bytes of report JSON sent.
    pub bytes_sent: usize,
    /// Bytes the same flights' imagery would have streamed (thermal R-JPEG + RGB JPEG per
    /// processed frame).
    pub imagery_bytes: f64,
    /// Minutes flown.
    pub minutes: f64,
    /// Live defects the service lists for the site.
    pub defects: usize,
    /// Of those, a second (or later) record of a true defect.
    pub duplicate_defects: usize,
    /// True defects that some listed defect stands for.
    pub found: usize,
    /// True defects next to a listed defect that stands for another one (merged away).
    pub hidden_by_merges: usize,
    /// Listed defects that stand for no true defect (glare false alarms).
    pub false_alarms: usize,
    /// Listed defects whose evidence is `confirmed` or `probable` (docs/EVIDENCE.md).
    pub actionable: usize,
    /// Of those, glare (standing for no true defect).
    pub actionable_glare: usize,
    /// True defects that a confirmed or probable listed defect stands for.
    pub actionable_found: usize,
}

impl SimulationSummary {
    /// The summary as a table for people.
    pub fn table(&self) -> String {
        let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
        let rows = [
            (
                "flights flown",
                format!("{} ({:.0} min)", self.flights, self.minutes),
            ),
            ("frames processed onboard", self.frames.to_string()),
            (
                "observations (per-frame detections)",
                self.frame_detections.to_string(),
            ),
            (
                "detections sent after onboard de-duplication",
                format!(
                    "{} in {} reports ({} HTTP, {} MQTT)",
                    self.detections_sent,
                    self.reports_http + self.reports_mqtt,
                    self.reports_http,
                    self.reports_mqtt
                ),
            ),
            ("ground-truth defects", self.truth.to_string()),
            (
                "unique defects listed by the service",
                self.defects.to_string(),
            ),
            (
                "duplicate-induced FPs before consolidation",
                format!(
                    "{} of {} sent ({:.1} %)",
                    self.duplicates_sent,
                    self.detections_sent,
                    pct(self.duplicates_sent, self.detections_sent)
                ),
            ),
            (
                "duplicate-induced FPs after consolidation",
                format!(
                    "{} of {} listed ({:.1} %)",
                    self.duplicate_defects,
                    self.defects,
                    pct(self.duplicate_defects, self.defects)
                ),
            ),
            (
                "unique-defect recall",
                format!(
                    "{:.3} ({} of {})",
                    self.found as f64 / self.truth.max(1) as f64,
                    self.found,
                    self.truth
                ),
            ),
            (
                "true defects hidden by over-merges",
                self.hidden_by_merges.to_string(),
            ),
            (
                "listed defects that are glare (no true defect)",
                self.false_alarms.to_string(),
            ),
            (
                "listed as confirmed or probable",
                format!(
                    "{} ({} glare, {:.1} %)",
                    self.actionable,
                    self.actionable_glare,
                    pct(self.actionable_glare, self.actionable)
                ),
            ),
            (
                "true defects seen: confirmed or probable",
                format!(
                    "{:.3} ({} of {})",
                    self.actionable_found as f64 / self.found.max(1) as f64,
                    self.actionable_found,
                    self.found
                ),
            ),
            (
                "bytes sent / raw imagery",
                format!(
                    "{:.2} MB / {:.0} MB ({:.4} %)",
                    self.bytes_sent as f64 / 1e6,
                    self.imagery_bytes / 1e6,
                    100.0 * self.bytes_sent as f64 / self.imagery_bytes.max(1.0)
                ),
            ),
        ];
        let w = rows.iter().map(|r| r.0.len()).max().unwrap_or(0);
        let mut out = String::new();
        for (k, v) in rows {
            out.push_str(&format!("  {k:<w$}  {v}\n"));
        }
        out
    }
}

/// Imagery bytes per processed frame: thermal R-JPEG (≈ 0.33 MB) + RGB JPEG (≈ 1.0 MB).
const IMAGERY_BYTES_PER_FRAME: f64 = 1.33e6;

/// The admin side of the HTTP API, for the tools that drive a running service.
pub(crate) struct Api {
    pub(crate) http: reqwest::Client,
    pub(crate) base: String,
    pub(crate) admin: String,
}

impl Api {
    pub(crate) async fn post(
        &self,
        path: &str,
        token: &str,
        body: &Value,
    ) -> anyhow::Result<(u16, Value)> {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(token)
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .with_context(|| format!("while POSTing {path} to {}", self.base))?;
        let status = r.status().as_u16();
        let v = r.json().await.unwrap_or(Value::Null);
        Ok((status, v))
    }

    pub(crate) async fn get(&self, path: &str) -> anyhow::Result<Value> {
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .bearer_auth(&self.admin)
            .send()
            .await
            .with_context(|| format!("while GETting {path} from {}", self.base))?;
        let status = r.status();
        let v: Value = r.json().await.unwrap_or(Value::Null);
        if !status.is_success() {
            bail!(
                "GET {path}: {status}: {}",
                v["detail"].as_str().unwrap_or("")
            );
        }
        Ok(v)
    }

    /// Creates what is missing; "already there" (409) is fine.
    pub(crate) async fn ensure(&self, path: &str, body: Value) -> anyhow::Result<()> {
        let (s, v) = self.post(path, &self.admin, &body).await?;
        match s {
            200 | 201 | 409 => Ok(()),
            401 | 403 => bail!("the token is not an admin token ({s} from {path})"),
            _ => bail!("{path}: {s}: {}", v["detail"].as_str().unwrap_or("")),
        }
    }
}

impl Api {
    /// Creates the site and registers the UAVs (both when missing) and makes each UAV an
    /// ingest token: UAV id → token.
    pub(crate) async fn set_up_fleet(
        &self,
        site: &str,
        name: &str,
        uavs: &[String],
        label: &str,
    ) -> anyhow::Result<HashMap<String, String>> {
        self.ensure(
            "/api/v1/admin/sites",
            json!({"site_id": site, "name": name}),
        )
        .await?;
        let mut tokens = HashMap::new();
        for u in uavs {
            self.ensure(
                &format!("/api/v1/admin/sites/{site}/uavs"),
                json!({"uav_id": u, "model": "DJI M300 RTK + H20T (simulated)"}),
            )
            .await?;
            let (s, v) = self
                .post(
                    "/api/v1/admin/tokens",
                    &self.admin,
                    &json!({"role": "ingest", "sites": [site], "uav": u, "label": label}),
                )
                .await?;
            if s != 201 {
                bail!("could not make an ingest token for {u}: {s}");
            }
            tokens.insert(
                u.clone(),
                v["token"].as_str().unwrap_or_default().to_string(),
            );
        }
        Ok(tokens)
    }
}

/// Publishes reports over MQTT with QoS 1 and waits for each receipt.
async fn send_mqtt(
    broker: &str,
    site: &str,
    uav: &str,
    reports: &[String],
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<()> {
    let settings = crate::mqtt::MqttSettings::from_url(broker, format!("pvfleet-sim-{uav}"), None)
        .map_err(|e| anyhow::anyhow!("--mqtt-url: {e}"))?;
    let mut opts = rumqttc::MqttOptions::new(
        format!("pvfleet-sim-{uav}"),
        settings.host.clone(),
        settings.port,
    );
    opts.set_keep_alive(Duration::from_secs(15));
    opts.set_max_packet_size(4 << 20, 4 << 20);
    if let Some((u, p)) = &settings.credentials {
        opts.set_credentials(u.clone(), p.clone());
    }
    let (client, mut events) = rumqttc::AsyncClient::new(opts, 256);
    client
        .subscribe(
            crate::mqtt::receipt_topic(site, uav),
            rumqttc::QoS::AtLeastOnce,
        )
        .await?;
    let topic = format!("pvfleet/v1/sites/{site}/uavs/{uav}/reports");
    let mut waiting: std::collections::HashSet<String> = std::collections::HashSet::new();
    let mut ids = Vec::with_capacity(reports.len());
    for r in reports {
        let v: Value = serde_json::from_str(r)?;
        ids.push(v["report_id"].as_str().unwrap_or_default().to_string());
    }
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Value>();
    let subscribed = std::sync::Arc::new(tokio::sync::Notify::new());
    let sub2 = subscribed.clone();
    let pump = tokio::spawn(async move {
        loop {
            match events.poll().await {
                Ok(rumqttc::Event::Incoming(rumqttc::Packet::SubAck(_))) => sub2.notify_one(),
                Ok(rumqttc::Event::Incoming(rumqttc::Packet::Publish(p))) => {
                    if let Ok(v) = serde_json::from_slice::<Value>(&p.payload) {
                        let _ = tx.send(v);
                    }
                }
                Ok(_) => {}
                Err(e) => {
                    tracing::warn!(error = %e, "simulated UAV lost the broker; reconnecting");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
            }
        }
    });
    tokio::time::timeout(Duration::from_secs(15), subscribed.notified())
        .await
        .context("the broker did not confirm the receipts subscription")?;
    for (r, id) in reports.iter().zip(&ids) {
        client
            .publish(
                &topic,
                rumqttc::QoS::AtLeastOnce,
                false,
                r.as_bytes().to_vec(),
            )
            .await?;
        waiting.insert(id.clone());
    }
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    while !waiting.is_empty() {
        let v = tokio::time::timeout_at(deadline, rx.recv())
            .await
            .map_err(|_| {
                anyhow::anyhow!("{} reports of {uav} got no receipt in 120 s", waiting.len())
            })?
            .context("the MQTT connection closed")?;
        let id = v["report_id"].as_str().unwrap_or_default();
        match v["status"].as_str() {
            Some("stored" | "duplicate") => {
                if waiting.remove(id) {
                    bar.inc(1);
                }
            }
            _ => bail!("the service rejected report {id}: {}", v["reason"]),
        }
    }
    pump.abort();
    let _ = client.disconnect().await;
    Ok(())
}

/// Every live defect of the site, through the list's cursor.
/// Every live defect of the site: its centroid and whether its evidence is `confirmed` or
/// `probable`.
async fn all_defects(api: &Api, site: &str) -> anyhow::Result<Vec<(LatLon, bool)>> {
    let mut out = Vec::new();
    let mut path = format!("/api/v1/sites/{site}/defects?limit=1000&sort=id");
    loop {
        let v = api.get(&path).await?;
        for d in v["defects"].as_array().into_iter().flatten() {
            let c = &d["centroid_wgs84"];
            if let (Some(lat), Some(lon)) = (c[0].as_f64(), c[1].as_f64()) {
                let actionable = matches!(
                    d["evidence"]["state"].as_str(),
                    Some("confirmed" | "probable")
                );
                out.push((LatLon::new(lat, lon), actionable));
            }
        }
        match v["next"].as_str() {
            Some(next) => path = next.to_string(),
            None => return Ok(out),
        }
    }
}

/// Matches listed defects to the truth: each listed defect stands for the nearest true
/// defect within 0.75 m (none: a false alarm). Returns (found, duplicates, hidden,
/// false alarms).
pub fn match_truth(truth: &[Defect], listed: &[LatLon]) -> (usize, usize, usize, usize) {
    let mut stands_for: HashMap<usize, usize> = HashMap::new();
    let mut false_alarms = 0;
    for p in listed {
        let best = truth
            .iter()
            .enumerate()
            .map(|(i, d)| (i, haversine_m(*p, d.position)))
            .filter(|(_, m)| *m <= 0.75)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match best {
            Some((i, _)) => *stands_for.entry(i).or_default() += 1,
            None => false_alarms += 1,
        }
    }
    let found = stands_for.len();
    let duplicates = stands_for.values().map(|n| n - 1).sum();
    let hidden = truth
        .iter()
        .enumerate()
        .filter(|(i, d)| {
            !stands_for.contains_key(i) && listed.iter().any(|p| haversine_m(*p, d.position) <= 1.5)
        })
        .count();
    (found, duplicates, hidden, false_alarms)
}

/// Flies the fleet, sends the reports and scores the service's defect list.
pub async fn simulate(args: &SimulateArgs) -> anyhow::Result<SimulationSummary> {
    args.fleet.check()?;
    let fleet = &args.fleet;
    if args.transport != Transport::Http && args.mqtt_url.is_none() {
        bail!("--transport {:?} needs --mqtt-url", args.transport);
    }
    crate::install_tls_provider();
    let api = Api {
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()?,
        base: args.url.trim_end_matches('/').to_string(),
        admin: args.token.clone(),
    };
    let (p, truth) = pvfleet_sim::eval::scenario(&fleet.config());
    let site = args.site.as_str();
    let uavs: Vec<String> = (1..=fleet.uavs).map(|k| format!("M300-{k:02}")).collect();
    let tokens = api
        .set_up_fleet(
            site,
            &format!("Simulated plant, {:.1} MW", p.megawatts()),
            &uavs,
            "pvfleet simulate",
        )
        .await?;
    if args.import_layout {
        let r = api
            .http
            .post(format!("{}/api/v1/admin/sites/{site}/layout", api.base))
            .bearer_auth(&api.admin)
            .header("content-type", "application/geo+json")
            .body(p.geojson())
            .send()
            .await?;
        if !r.status().is_success() {
            bail!("importing the layout: {}", r.status());
        }
    }
    let plan = FlightPlan {
        rtk: !args.no_rtk,
        ..Default::default()
    };
    let n_flights = fleet.uavs * fleet.flights;
    let bar = indicatif::ProgressBar::new(n_flights as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} {msg:28} {bar:30} {pos}/{len} ({elapsed})",
        )
        .expect("a valid template"),
    );
    bar.set_message("flying");
    let start = chrono::DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
        .expect("a literal time")
        .to_utc();
    let mut summary = SimulationSummary {
        truth: truth.len(),
        flights: n_flights,
        frames: 0,
        frame_detections: 0,
        detections_sent: 0,
        duplicates_sent: 0,
        reports_http: 0,
        reports_mqtt: 0,
        bytes_sent: 0,
        imagery_bytes: 0.0,
        minutes: 0.0,
        defects: 0,
        duplicate_defects: 0,
        found: 0,
        hidden_by_merges: 0,
        false_alarms: 0,
        actionable: 0,
        actionable_glare: 0,
        actionable_found: 0,
    };
    let mut sent_truths = std::collections::HashSet::new();
    let mut batches: Vec<(String, Vec<String>)> = Vec::new();
    for k in 0..n_flights {
        let uav = &uavs[k % fleet.uavs];
        let week = k / fleet.uavs;
        let mut frng = pvfleet_sim::eval::flight_rng(fleet.seed, k);
        let f = fly(
            &p,
            &truth,
            &plan,
            &Camera::default(),
            &DetectorModel::default(),
            &mut frng,
        );
        let merged = dedup_onboard(
            &f.detections,
            DbscanParams::default(),
            Some(f.frame_sigma_m),
        );
        for m in &merged {
            if let Some(t) = m.truth {
                if !sent_truths.insert(t) {
                    summary.duplicates_sent += 1;
                }
            }
        }
        summary.frames += f.frames as u64;
        summary.frame_detections += f.detections.len();
        summary.detections_sent += merged.len();
        summary.minutes += f.duration_s / 60.0;
        let t0 = start
            + chrono::Duration::weeks(week as i64)
            + chrono::Duration::minutes(70 * (k % fleet.uavs) as i64);
        // Each week's flights are one survey of the plant: one inspection.
        let rs = reports(
            &pvfleet_sim::flight::FlightLabel {
                site,
                uav,
                flight_id: &format!("{uav}-w{}", week + 1),
                inspection: Some(&format!("week-{}", week + 1)),
            },
            t0,
            &f,
            &merged,
            50,
        );
        summary.bytes_sent += rs.iter().map(String::len).sum::<usize>();
        batches.push((uav.clone(), rs));
        bar.inc(1);
    }
    summary.imagery_bytes = summary.frames as f64 * IMAGERY_BYTES_PER_FRAME;
    let total: usize = batches.iter().map(|b| b.1.len()).sum();
    bar.set_position(0);
    bar.set_length(total as u64);
    bar.set_message("sending reports");
    for (uav, rs) in &batches {
        let over_mqtt = match args.transport {
            Transport::Http => false,
            Transport::Mqtt => true,
            Transport::Both => uav == &uavs[0],
        };
        if over_mqtt {
            let broker = args.mqtt_url.as_deref().expect("checked above");
            send_mqtt(broker, site, uav, rs, &bar).await?;
            summary.reports_mqtt += rs.len();
        } else {
            for r in rs {
                let v: Value = serde_json::from_str(r)?;
                let (s, answer) = api.post("/api/v1/reports", &tokens[uav], &v).await?;
                if s != 201 && s != 200 {
                    bail!(
                        "report {} was refused: {s}: {}",
                        v["report_id"],
                        answer["detail"]
                    );
                }
                summary.reports_http += 1;
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    let defects = all_defects(&api, site).await?;
    let listed: Vec<LatLon> = defects.iter().map(|d| d.0).collect();
    let (found, dups, hidden, false_alarms) = match_truth(&truth, &listed);
    let actionable: Vec<LatLon> = defects.iter().filter(|d| d.1).map(|d| d.0).collect();
    let (actionable_found, _, _, actionable_glare) = match_truth(&truth, &actionable);
    summary.actionable = actionable.len();
    summary.actionable_glare = actionable_glare;
    summary.actionable_found = actionable_found;
    summary.false_alarms = false_alarms;
    summary.defects = listed.len();
    summary.found = found;
    summary.duplicate_defects = dups;
    summary.hidden_by_merges = hidden;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvfleet_core::taxonomy::DefectClass;

    #[test]
    fn listed_defects_match_the_truth_they_stand_for() {
        let d = |lat: f64| Defect {
            class: DefectClass::HotspotSingle,
            module: 0,
            position: LatLon::new(lat, 26.98),
            delta_t_k: 10.0,
            size_m: 0.16,
        };
        let m = 1.0 / 111_195.0; // a metre of latitude
        let truth = vec![d(49.4), d(49.4 + 1.05 * m), d(49.4 + 10.0 * m)];
        // One record for the first, a second record of it, none for the second (merged
        // into the first's record), one far from everything (glare).
        let listed = vec![
            LatLon::new(49.4 + 0.1 * m, 26.98),
            LatLon::new(49.4 - 0.2 * m, 26.98),
            LatLon::new(49.4 + 30.0 * m, 26.98),
        ];
        assert_eq!(match_truth(&truth, &listed), (1, 1, 1, 1));
    }
}
