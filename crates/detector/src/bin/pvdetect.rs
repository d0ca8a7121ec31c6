//! `pvdetect run`: a folder of 16-bit TIFF thermal frames and their pose log through the
//! onboard pipeline (no learned model: the radiometric ΔT detector), into the durable
//! outbox as v1 reports, ready to be sent and confirmed.

use clap::{Parser, Subcommand};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_detector::camera::Intrinsics;
use pvfleet_detector::frames::{read_poses, read_tiff16};
use pvfleet_detector::outbox::{Outbox, OutboxLimits};
use pvfleet_detector::pipeline::{FlightPipeline, Frame, ModuleFootprint};
use pvfleet_detector::radiometry::{CountsToCelsius, PlanckProfile, Radiometry, Scene};
use std::path::PathBuf;
use std::process::ExitCode;

/// pvdetect runs the onboard pipeline on recorded frames.
#[derive(Debug, Parser)]
#[command(name = "pvdetect", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Frames + poses → ΔT detections → WGS84 → within-flight DBSCAN → reports in the outbox.
    Run(Box<RunArgs>),
    /// Sends the outbox to the service over HTTP or MQTT; a report leaves it only when the
    /// service confirms it stored it (HTTP answer or MQTT receipt).
    Send(SendArgs),
    /// Trains the fusion detector on the simulated dataset (TOML config; resumes a run in
    /// the same folder).
    Train(TrainArgs),
    /// Scores weights on the simulated test split (mAP, F1, recall, small-target recall).
    Eval(EvalArgs),
}

#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// The training configuration (TOML; see models/fusion.toml).
    #[arg(long)]
    config: PathBuf,
    /// Where the weights and the progress go (and a run resumes from).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
struct EvalArgs {
    /// Weights (SafeTensors).
    #[arg(long)]
    weights: PathBuf,
    /// The configuration they were trained with (its size, seed and variant).
    #[arg(long)]
    config: PathBuf,
    /// Test-split frames to score.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Render the model's M inputs in these palettes instead of the training ones
    /// (comma-separated, cycled; one palette the model never saw is the palette-shift test).
    #[arg(long, value_delimiter = ',')]
    palettes: Vec<String>,
    /// Confidence of the operating point (F1, recall).
    #[arg(long, default_value_t = 0.3)]
    threshold: f32,
}

fn train_cmd(a: &TrainArgs) -> Result<String, String> {
    use pvfleet_detector::train::{train, TrainConfig};
    let text =
        std::fs::read_to_string(&a.config).map_err(|e| format!("{}: {e}", a.config.display()))?;
    let cfg = TrainConfig::from_toml(&text).map_err(|e| format!("{}: {e}", a.config.display()))?;
    let bar = indicatif::ProgressBar::new(cfg.steps as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} steps, {msg} [{elapsed_precise} < {eta_precise}]",
        )
        .expect("a valid template"),
    );
    let log = train(&cfg, &a.out, |step, _, loss| {
        bar.set_position(step as u64);
        bar.set_message(format!("loss {loss:.3}"));
    })
    .map_err(|e| e.to_string())?;
    bar.finish_and_clear();
    let first = log.log.first().map_or(f32::NAN, |l| l.loss);
    let last = log.log.last().map_or(f32::NAN, |l| l.loss);
    Ok(format!(
        "{} steps of {} frames in {:.0} s, loss {first:.3} → {last:.3}; weights in {}",
        log.steps_done,
        cfg.batch,
        log.seconds,
        pvfleet_detector::train::weights_path(&a.out).display()
    ))
}

fn eval_cmd(a: &EvalArgs) -> Result<String, String> {
    use pvfleet_detector::train::{evaluate, load, TrainConfig};
    let text =
        std::fs::read_to_string(&a.config).map_err(|e| format!("{}: {e}", a.config.display()))?;
    let mut cfg =
        TrainConfig::from_toml(&text).map_err(|e| format!("{}: {e}", a.config.display()))?;
    if !a.palettes.is_empty() {
        cfg.palettes = a.palettes.clone();
    }
    let data = cfg.dataset().map_err(|e| e.to_string())?;
    let variant = cfg.variant().map_err(|e| e.to_string())?;
    let net = load(&a.weights, &burn::prelude::Device::flex()).map_err(|e| e.to_string())?;
    let s = evaluate(&net, &data, variant, a.frames, a.threshold);
    Ok(serde_json::to_string(&s).expect("scores serialise"))
}

#[derive(Debug, clap::Args)]
struct SendArgs {
    /// Outbox folder.
    #[arg(long)]
    outbox: PathBuf,
    /// Where to: the service's base URL (http://…), or its MQTT broker
    /// (mqtt://[uav:password@]host[:port]).
    #[arg(long, alias = "publish")]
    url: String,
    /// The UAV's ingest token (HTTP).
    #[arg(long, env = "PVFLEET_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// MQTT client id (default pvdetect-<first UAV in the outbox>).
    #[arg(long)]
    client_id: Option<String>,
    /// PEM file of the CA a private mqtts:// broker's certificate is signed by (default:
    /// the system's trusted roots).
    #[arg(long, value_name = "PEM")]
    ca_file: Option<PathBuf>,
    /// Give up retrying after this many seconds (what is left stays in the outbox).
    #[arg(long, default_value_t = 300)]
    timeout_s: u64,
}

fn send(a: &SendArgs) -> Result<String, String> {
    let mut outbox = Outbox::open(&a.outbox, OutboxLimits::default()).map_err(|e| e.to_string())?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let deadline = std::time::Duration::from_secs(a.timeout_s);
    let s = if a.url.starts_with("mqtt://") || a.url.starts_with("mqtts://") {
        let uav = outbox
            .pending()
            .map_err(|e| e.to_string())?
            .first()
            .and_then(|p| serde_json::from_slice::<serde_json::Value>(&p.body).ok())
            .and_then(|v| v["uav"].as_str().map(String::from))
            .unwrap_or_else(|| "uav".into());
        let client_id = a.client_id.clone().unwrap_or(format!("pvdetect-{uav}"));
        let mut target = pvfleet_detector::publish::MqttTarget::from_url(&a.url, &client_id)
            .map_err(|e| e.to_string())?;
        if let Some(f) = &a.ca_file {
            let pem = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
            target = target.with_ca(pem).map_err(|e| e.to_string())?;
        }
        rt.block_on(pvfleet_detector::publish::drain_mqtt(
            &mut outbox,
            &target,
            deadline,
        ))
    } else if a.url.starts_with("http://") || a.url.starts_with("https://") {
        let token = a
            .token
            .as_deref()
            .ok_or("sending over HTTP needs --token (or PVFLEET_TOKEN)")?;
        rt.block_on(pvfleet_detector::publish::drain_http(
            &mut outbox,
            &a.url,
            token,
            deadline,
        ))
    } else {
        return Err(format!(
            "--url must be http(s)://… (the service) or mqtt(s)://… (its broker), got {:?}",
            a.url
        ));
    }
    .map_err(|e| e.to_string())?;
    let line = format!(
        "{} stored, {} rejected (see {}/rejected), {} retries, {} bytes sent, {} left",
        s.stored,
        s.rejected,
        a.outbox.display(),
        s.retries,
        s.bytes_sent,
        s.left
    );
    if s.left > 0 {
        Err(format!(
            "{line}: the service did not answer in {} s",
            a.timeout_s
        ))
    } else {
        Ok(line)
    }
}

#[derive(Debug, clap::Args)]
struct RunArgs {
    /// Folder of 16-bit TIFF thermal frames.
    #[arg(long)]
    frames: PathBuf,
    /// Pose log (CSV: file,captured_utc,lat_deg,lon_deg,h_ellipsoid_m,altitude_agl_m,roll_deg,
    /// pitch_deg,yaw_deg,gimbal_pitch_deg,gimbal_yaw_deg,gimbal_roll_deg).
    #[arg(long)]
    poses: PathBuf,
    /// The site's module layout (GeoJSON or KML, with module ids).
    #[arg(long)]
    layout: PathBuf,
    /// Site id.
    #[arg(long)]
    site: String,
    /// UAV id.
    #[arg(long)]
    uav: String,
    /// Flight id.
    #[arg(long)]
    flight: String,
    /// Outbox folder (created when missing).
    #[arg(long)]
    outbox: PathBuf,
    /// Camera: h20t-thermal, or WIDTHxHEIGHT:FOCAL_MM:PIXEL_UM for a distortion-free one.
    #[arg(long, default_value = "h20t-thermal")]
    camera: String,
    /// Counts format: `centikelvin`, or `planck:R1,R2,B,F,O` with the scene flags below.
    #[arg(long, default_value = "centikelvin")]
    radiometry: String,
    /// Emissivity (Planck).
    #[arg(long, default_value_t = 0.85)]
    emissivity: f64,
    /// Reflected apparent temperature, °C (Planck).
    #[arg(long, default_value_t = 0.0)]
    reflected_c: f64,
    /// Air temperature, °C (Planck).
    #[arg(long, default_value_t = 20.0)]
    air_c: f64,
    /// Relative humidity, % (Planck).
    #[arg(long, default_value_t = 50.0)]
    rh: f64,
    /// Distance to the modules, m (Planck; default: each frame's height above ground is
    /// not used, give the typical one).
    #[arg(long, default_value_t = 10.0)]
    distance_m: f64,
    /// Detections per report.
    #[arg(long, default_value_t = 50)]
    per_report: usize,
    /// Then send the outbox: the service (http://…) or its broker (mqtt://…), as `send`.
    #[arg(long, value_name = "URL")]
    publish: Option<String>,
    /// The UAV's ingest token (with --publish http://…).
    #[arg(long, env = "PVFLEET_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Give up sending after this many seconds (what is left stays in the outbox).
    #[arg(long, default_value_t = 300)]
    timeout_s: u64,
}

fn camera(spec: &str) -> Result<Intrinsics, String> {
    if spec == "h20t-thermal" {
        return Ok(Intrinsics::h20t_thermal());
    }
    let bad = || format!("--camera {spec:?}: use h20t-thermal or WIDTHxHEIGHT:FOCAL_MM:PIXEL_UM");
    let (size, rest) = spec.split_once(':').ok_or_else(bad)?;
    let (w, h) = size.split_once('x').ok_or_else(bad)?;
    let (f, p) = rest.split_once(':').ok_or_else(bad)?;
    let num = |s: &str| s.parse::<f64>().ok().filter(|x| *x > 0.0).ok_or_else(bad);
    Ok(Intrinsics::ideal(
        w.parse().map_err(|_| bad())?,
        h.parse().map_err(|_| bad())?,
        num(f)?,
        num(p)?,
    ))
}

fn radiometry(a: &RunArgs) -> Result<Radiometry, String> {
    if a.radiometry == "centikelvin" {
        return Ok(Radiometry::CentiKelvin);
    }
    let consts = a.radiometry.strip_prefix("planck:").ok_or_else(|| {
        format!(
            "--radiometry {:?}: use centikelvin or planck:R1,R2,B,F,O",
            a.radiometry
        )
    })?;
    let v: Vec<f64> = consts
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            format!(
                "--radiometry {:?}: five numbers after planck:",
                a.radiometry
            )
        })?;
    let [r1, r2, b, f, o] = v[..] else {
        return Err(format!(
            "--radiometry {:?}: five numbers after planck:",
            a.radiometry
        ));
    };
    let mut profile = PlanckProfile::example_flir();
    (
        profile.name,
        profile.r1,
        profile.r2,
        profile.b,
        profile.f,
        profile.o,
    ) = ("command line".into(), r1, r2, b, f, o);
    Ok(Radiometry::Planck {
        profile,
        scene: Scene {
            emissivity: a.emissivity,
            reflected_c: a.reflected_c,
            air_c: a.air_c,
            rh_pct: a.rh,
            distance_m: a.distance_m,
        },
    })
}

fn run(a: &RunArgs) -> Result<String, String> {
    let cam = camera(&a.camera)?;
    let counts = CountsToCelsius::new(radiometry(a)?).map_err(|e| e.to_string())?;
    let text =
        std::fs::read_to_string(&a.layout).map_err(|e| format!("{}: {e}", a.layout.display()))?;
    let layout = if a
        .layout
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("kml"))
    {
        ModuleLayout::from_kml(&text)
    } else {
        ModuleLayout::from_geojson(&text)
    }
    .map_err(|e| format!("{}: {e}", a.layout.display()))?;
    let modules = ModuleFootprint::from_modules(layout.modules(), 60);
    let poses = read_poses(&a.poses).map_err(|e| e.to_string())?;
    if poses.is_empty() {
        return Err(format!("{}: no frames listed", a.poses.display()));
    }
    let mut pipeline = FlightPipeline::new(cam, counts, modules, &a.site, &a.uav, &a.flight);
    let bar = indicatif::ProgressBar::new(poses.len() as u64);
    let mut hot = 0;
    for p in &poses {
        let (w, h, raw) = read_tiff16(&a.frames.join(&p.file)).map_err(|e| e.to_string())?;
        if (w, h) != (cam.width, cam.height) {
            return Err(format!(
                "{}: {w} × {h} px, the camera is {} × {}",
                p.file, cam.width, cam.height
            ));
        }
        hot += pipeline.process(&Frame {
            raw,
            pose: p.pose,
            captured: p.captured,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    let frames = pipeline.frames();
    let last = poses.last().map(|p| p.captured).expect("not empty");
    let reports = pipeline.finish(DbscanParams::default(), a.per_report, last);
    let mut outbox = Outbox::open(&a.outbox, OutboxLimits::default()).map_err(|e| e.to_string())?;
    let mut detections = 0;
    for r in &reports {
        detections += r.detections.len();
        let body = serde_json::to_vec(r).map_err(|e| e.to_string())?;
        outbox.push(&body).map_err(|e| e.to_string())?;
    }
    let queued = format!(
        "{frames} frames, {hot} hot spots, {detections} detections in {} reports queued in {} ({} waiting)",
        reports.len(),
        a.outbox.display(),
        outbox.len()
    );
    drop(outbox);
    match &a.publish {
        None => Ok(queued),
        Some(url) => send(&SendArgs {
            outbox: a.outbox.clone(),
            url: url.clone(),
            token: a.token.clone(),
            client_id: None,
            ca_file: None,
            timeout_s: a.timeout_s,
        })
        .map(|sent| format!("{queued}; {sent}"))
        .map_err(|e| format!("{queued}; {e}")),
    }
}

fn main() -> ExitCode {
    pvfleet_detector::install_tls_provider();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Run(args) => run(args),
        Command::Send(args) => send(args),
        Command::Train(args) => train_cmd(args),
        Command::Eval(args) => eval_cmd(args),
    };
    match result {
        Ok(line) => {
            println!("{line}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("pvdetect: {e}");
            ExitCode::FAILURE
        }
    }
}
