//! `pvdetect run`: a folder of 16-bit TIFF thermal frames and their pose log through the
//! onboard pipeline (no learned model: the radiometric ΔT detector), into the durable
//! outbox as v1 reports, ready to be sent and confirmed. `pvdetect temps`: a FLIR
//! radiometric file's temperatures as CSV, for checking against other tools.

use clap::{Parser, Subcommand};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_detector::camera::Intrinsics;
use pvfleet_detector::detector::FusionDetector;
use pvfleet_detector::eval::ReacquireRule;
use pvfleet_detector::frames::{read_poses, read_tiff16, read_tiff_rgb8};
use pvfleet_detector::fusion::Variant;
use pvfleet_detector::outbox::{Outbox, OutboxLimits};
use pvfleet_detector::pipeline::{FlightPipeline, Frame, ModuleFootprint};
use pvfleet_detector::radiometry::{CountsToCelsius, PlanckProfile, Radiometry, Scene};
use pvfleet_detector::registration::register_rgb;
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
    /// Scores the fusion weights or the ΔT baseline on the simulated test split (mAP, F1,
    /// recall, small-target recall), optionally with re-acquisition.
    Eval(EvalArgs),
    /// Draws the precision–recall curves written by `eval --curve` into one SVG.
    PrPlot(PrPlotArgs),
    /// Palette-rendered JPEG frames (no radiometry) read back through their palette over a
    /// stated span and screened for hot spots against the local background: relative ΔT,
    /// each frame drawn with its boxes (PNG) and every spot listed (CSV).
    Screen(ScreenArgs),
    /// Scores `screen` on simulated frames rendered as archives hold them (each training
    /// palette; span locked or auto-gain), over several seeds: a markdown table.
    ScreenEval(ScreenEvalArgs),
    /// A FLIR radiometric file's temperatures (FFF, or a radiometric JPEG) as CSV
    /// `row,col,raw,temp_c`, converted with the file's own calibration and scene; the
    /// metadata used goes to standard error.
    Temps(TempsArgs),
}

#[derive(Debug, clap::Args)]
struct ScreenEvalArgs {
    /// Test-split frames per seed.
    #[arg(long, default_value_t = 100)]
    frames: usize,
    /// Seeds (datasets drawn anew), from 2025.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
}

fn screen_eval(a: &ScreenEvalArgs) -> Result<String, String> {
    use pvfleet_detector::dataset::{indices, sample, DatasetConfig, Split};
    use pvfleet_detector::palette::Palette;
    use pvfleet_detector::relative::{score_samples, ArchiveSpan, ScreenSettings};
    if a.frames == 0 || a.seeds == 0 {
        return Err("--frames and --seeds must be at least 1".into());
    }
    let settings = ScreenSettings::default();
    // (span, JPEG quality): each rendering as rendered, and through a JPEG file at two
    // archive qualities (locked span only: auto-gain is already the worse).
    let spans = [
        ("locked", ArchiveSpan::Locked, None),
        ("locked", ArchiveSpan::Locked, Some(90u8)),
        ("locked", ArchiveSpan::Locked, Some(75)),
        ("auto-gain", ArchiveSpan::AutoGain, None),
    ];
    // (palette, span) → per-seed scores.
    let mut scores: Vec<Vec<pvfleet_detector::relative::ScreenScore>> =
        vec![Vec::new(); Palette::TRAINING.len() * spans.len()];
    let bar = indicatif::ProgressBar::new(a.seeds * a.frames as u64);
    for seed in 2025..2025 + a.seeds {
        let cfg = DatasetConfig {
            seed,
            ..Default::default()
        };
        let samples: Vec<_> = indices(seed, Split::Test, a.frames)
            .into_iter()
            .map(|i| {
                bar.inc(1);
                sample(&cfg, i)
            })
            .collect();
        for (pi, p) in Palette::TRAINING.iter().enumerate() {
            for (si, (_, span, jpeg)) in spans.iter().enumerate() {
                scores[pi * spans.len() + si]
                    .push(score_samples(&samples, *p, *span, *jpeg, &settings));
            }
        }
    }
    bar.finish_and_clear();
    let spread = |v: Vec<f64>, digits: usize| {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let lo = v.iter().copied().fold(f64::MAX, f64::min);
        let hi = v.iter().copied().fold(f64::MIN, f64::max);
        format!("{mean:.digits$} [{lo:.digits$}–{hi:.digits$}]")
    };
    let mut md = format!(
        "| palette | span | frames as | hot defects (ΔT ≥ {} K) | recall | unmatched spots a frame | frames not read |\n|---|---|---|---:|---:|---:|---:|\n",
        settings.min_delta_k
    );
    for (pi, p) in Palette::TRAINING.iter().enumerate() {
        for (si, (name, _, jpeg)) in spans.iter().enumerate() {
            let v = &scores[pi * spans.len() + si];
            md.push_str(&format!(
                "| {} | {name} | {} | {} | {} | {} | {} |\n",
                p.name(),
                jpeg.map_or("rendered".to_string(), |q| format!("JPEG q{q}")),
                v.iter().map(|s| s.hot_defects).sum::<usize>(),
                spread(v.iter().map(|s| s.recall()).collect(), 3),
                spread(
                    v.iter()
                        .map(|s| s.unmatched_spots as f64 / s.frames.max(1) as f64)
                        .collect(),
                    2
                ),
                v.iter().map(|s| s.unreadable).sum::<usize>(),
            ));
        }
    }
    Ok(format!(
        "{md}\n{} seeds ({}–{}) × {} test frames each; mean [min–max] over the seeds.",
        a.seeds,
        2025,
        2025 + a.seeds - 1,
        a.frames
    ))
}

#[derive(Debug, clap::Args)]
struct ScreenArgs {
    /// The frames: JPEG files, or folders of them.
    #[arg(required = true)]
    frames: Vec<PathBuf>,
    /// The span the frames were rendered with, °C: cold,hot (a palette frame carries none).
    #[arg(long, value_name = "MIN,MAX")]
    span_c: String,
    /// Their palette: auto (recognised from each frame's colours), ironbow, whitehot,
    /// blackhot, rainbow or sepia.
    #[arg(long, default_value = "auto")]
    palette: String,
    /// ΔT over the local background that makes a pixel hot, K.
    #[arg(long, default_value_t = 5.0)]
    min_delta_k: f32,
    /// The smallest hot spot, pixels.
    #[arg(long, default_value_t = 6)]
    min_pixels: usize,
    /// Where the drawn frames (PNG) and `hot-spots.csv` go (created when missing).
    #[arg(long)]
    out: PathBuf,
}

fn screen_cmd(a: &ScreenArgs) -> Result<String, String> {
    use pvfleet_detector::palette::Palette;
    use pvfleet_detector::relative;
    let span = a
        .span_c
        .split_once(',')
        .and_then(|(lo, hi)| {
            Some((
                lo.trim().parse::<f32>().ok()?,
                hi.trim().parse::<f32>().ok()?,
            ))
        })
        .ok_or_else(|| format!("--span-c {:?}: two temperatures, cold,hot (°C)", a.span_c))?;
    let palette = match a.palette.as_str() {
        "auto" => None,
        name => Some(
            Palette::ALL
                .into_iter()
                .find(|p| p.name() == name)
                .ok_or_else(|| {
                    format!(
                        "--palette {name:?}: auto, {}",
                        Palette::ALL.map(|p| p.name()).join(", ")
                    )
                })?,
        ),
    };
    let mut files = Vec::new();
    for f in &a.frames {
        if f.is_dir() {
            files.extend(files_with(f, &["jpg", "jpeg"])?);
        } else {
            files.push(f.clone());
        }
    }
    if files.is_empty() {
        return Err("no JPEG frames given".into());
    }
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let settings = relative::ScreenSettings {
        min_delta_k: a.min_delta_k,
        min_pixels: a.min_pixels,
        ..Default::default()
    };
    let mut csv = format!("{}\n", relative::CSV_HEADER);
    let bar = indicatif::ProgressBar::new(files.len() as u64);
    let mut total = 0;
    for path in &files {
        let name = path.display();
        let bytes = std::fs::read(path).map_err(|e| format!("{name}: {e}"))?;
        if pvfleet_detector::flir::fff_of_jpeg(&bytes).is_ok() {
            return Err(format!(
                "{name}: a FLIR radiometric JPEG: its temperatures are absolute, use `pvdetect temps` or `run`"
            ));
        }
        let (w, h, rgb) = relative::decode_jpeg(&bytes).map_err(|e| format!("{name}: {e}"))?;
        let f = relative::read_relative(w, h, &rgb, palette, span)
            .map_err(|e| format!("{name}: {e}"))?;
        let spots = relative::screen(&f, &settings);
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let png = relative::png_rgb8(w, h, &relative::draw_boxes(&rgb, w, &spots));
        let png_path = a.out.join(format!("{stem}.png"));
        std::fs::write(&png_path, png).map_err(|e| format!("{}: {e}", png_path.display()))?;
        let file = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        csv.push_str(&relative::csv_rows(&file, &f, &spots));
        total += spots.len();
        bar.inc(1);
    }
    bar.finish_and_clear();
    let list = a.out.join("hot-spots.csv");
    std::fs::write(&list, csv).map_err(|e| format!("{}: {e}", list.display()))?;
    Ok(format!(
        "{} frames, {total} hot spots (relative ΔT ≥ {} K over {}–{} °C): {} and the drawn frames in {}",
        files.len(),
        a.min_delta_k,
        span.0,
        span.1,
        list.display(),
        a.out.display()
    ))
}

#[derive(Debug, clap::Args)]
struct TempsArgs {
    /// The file: FLIR FFF or radiometric JPEG.
    file: PathBuf,
    /// Every Nth pixel along rows and columns (1: every pixel).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    every: u32,
    /// Where the CSV goes.
    #[arg(long)]
    csv: PathBuf,
}

/// What a FLIR file says about itself, for a person checking the conversion.
fn flir_metadata(f: &pvfleet_detector::flir::FlirFrame) -> String {
    let c = &f.camera;
    let mut out = format!(
        "camera: {} (part {}, serial {}, software {}), {} × {} px{}\n\
         planck: R1 {} R2 {} B {} F {} O {}; atmosphere: alpha1 {} alpha2 {} beta1 {} beta2 {} X {}\n\
         scene: emissivity {:.4}, distance {:.2} m, reflected {:.2} °C, air {:.2} °C, humidity {:.1} %, IR window {:.2} °C transmitting {:.3}\n",
        c.camera_model,
        c.camera_part_number,
        c.camera_serial_number,
        c.camera_software,
        f.width,
        f.height,
        if f.png { " (counts stored as PNG)" } else { "" },
        c.planck_r1,
        c.planck_r2,
        c.planck_b,
        c.planck_f,
        c.planck_o,
        c.atmospheric[0],
        c.atmospheric[1],
        c.atmospheric[2],
        c.atmospheric[3],
        c.atmospheric[4],
        c.emissivity,
        c.object_distance_m,
        c.reflected_c,
        c.atmospheric_c,
        c.relative_humidity_pct,
        c.ir_window_c,
        c.ir_window_transmission,
    );
    if let Some(t) = c.taken {
        out.push_str(&format!("taken: {}\n", t.to_rfc3339()));
    }
    if let Some(g) = &f.gps {
        out.push_str(&format!(
            "gps: {:.7}, {:.7}, altitude {:.2} m, track {:.1}°, {} ({})\n",
            g.latitude_deg,
            g.longitude_deg,
            g.altitude_m,
            g.track_deg,
            g.map_datum,
            if g.valid { "valid" } else { "not valid" }
        ));
    }
    out
}

fn temps(a: &TempsArgs) -> Result<String, String> {
    let bytes = std::fs::read(&a.file).map_err(|e| format!("{}: {e}", a.file.display()))?;
    let f =
        pvfleet_detector::flir::read(&bytes).map_err(|e| format!("{}: {e}", a.file.display()))?;
    eprint!("{}", flir_metadata(&f));
    let r = f.radiometry();
    r.validate()
        .map_err(|e| format!("{}: {e}", a.file.display()))?;
    let step = a.every as usize;
    let mut csv = String::from("row,col,raw,temp_c\n");
    let (mut n, mut lo, mut hi, mut outside) = (0usize, f64::MAX, f64::MIN, 0usize);
    for row in (0..f.height as usize).step_by(step) {
        for col in (0..f.width as usize).step_by(step) {
            let raw = f.raw[row * f.width as usize + col];
            match r.celsius(raw) {
                Some(t) => {
                    csv.push_str(&format!("{row},{col},{raw},{t:.6}\n"));
                    (lo, hi) = (lo.min(t), hi.max(t));
                }
                None => {
                    csv.push_str(&format!("{row},{col},{raw},\n"));
                    outside += 1;
                }
            }
            n += 1;
        }
    }
    std::fs::write(&a.csv, csv).map_err(|e| format!("{}: {e}", a.csv.display()))?;
    Ok(format!(
        "{n} pixels of {} to {}: {lo:.2} to {hi:.2} °C{}",
        a.file.display(),
        a.csv.display(),
        if outside > 0 {
            format!(" ({outside} outside the calibration, left empty)")
        } else {
            String::new()
        }
    ))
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
    /// Weights (SafeTensors; not read with `--detector delta-t`).
    #[arg(long, default_value = "models/fusion/model.safetensors")]
    weights: PathBuf,
    /// What is scored: `fusion` (the weights, as the configuration's variant) or `delta-t`
    /// (the radiometric baseline; the configuration gives only the test frames).
    #[arg(long, default_value = "fusion")]
    detector: String,
    /// Re-acquire the uncertain small detections (re-aim, re-shoot, confirm or drop), as
    /// the onboard controller does.
    #[arg(long)]
    reacquire: bool,
    /// Write the scores with the precision–recall curve to this JSON file (for `pvdetect
    /// pr-plot`), labelled `--label`.
    #[arg(long)]
    curve: Option<PathBuf>,
    /// The curve's label (default: the detector and configuration).
    #[arg(long)]
    label: Option<String>,
    /// Score the `validation` split instead of `test` (to tune thresholds on).
    #[arg(long, default_value = "test")]
    split: String,
    /// Re-acquisition: a re-shot detection confirms at this confidence.
    #[arg(long, default_value_t = ReacquireRule::default().tau_confirm)]
    tau_confirm: f64,
    /// Re-acquisition: hand the re-shot views to the detector as shot, not turned back
    /// about the principal point first (the default for weights trained with
    /// `max_yaw_deg` ≥ 90, rotation augmentation).
    #[arg(long)]
    as_shot: bool,
    /// Re-acquisition: detections below this confidence are uncertain (τ_ra).
    #[arg(long, default_value_t = ReacquireRule::default().tau_ra)]
    tau_ra: f64,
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
        pvfleet_detector::model::weights_path(&a.out).display()
    ))
}

fn eval_cmd(a: &EvalArgs) -> Result<String, String> {
    use pvfleet_detector::dataset::{Sample, Split};
    use pvfleet_detector::eval::{
        delta_t_detections, model_detections, reacquire, score, ReacquireStats,
    };
    use pvfleet_detector::fusion::input_tables;
    use pvfleet_detector::model::{load, Detected};
    use pvfleet_detector::train::TrainConfig;
    let text =
        std::fs::read_to_string(&a.config).map_err(|e| format!("{}: {e}", a.config.display()))?;
    let mut cfg =
        TrainConfig::from_toml(&text).map_err(|e| format!("{}: {e}", a.config.display()))?;
    if !a.palettes.is_empty() {
        cfg.palettes = a.palettes.clone();
    }
    let data = cfg.dataset().map_err(|e| e.to_string())?;
    let variant = cfg.variant().map_err(|e| e.to_string())?;
    let mut stats = ReacquireStats::default();
    let rule = ReacquireRule {
        tau_confirm: a.tau_confirm,
        tau_ra: a.tau_ra,
        turn_back: !(a.as_shot || cfg.max_yaw_deg >= 90.0),
        ..ReacquireRule::default()
    };
    let split = match a.split.as_str() {
        "test" => Split::Test,
        "validation" => Split::Validation,
        s => return Err(format!("--split {s:?}: use test or validation")),
    };
    // The scored detector: a frame's detections and the seconds the detector took.
    type Detect<'a> = Box<dyn Fn(&Sample) -> (Vec<Detected>, f64) + 'a>;
    let dev = burn::prelude::Device::flex();
    let net;
    let detect: Detect = match a.detector.as_str() {
        "delta-t" => Box::new(delta_t_detections),
        "fusion" => {
            net = load(&a.weights, &dev).map_err(|e| e.to_string())?;
            let tables = input_tables(&data.palettes, cfg.normalised_input);
            Box::new(move |s: &Sample| model_detections(&net, variant, s, &tables, &dev))
        }
        d => return Err(format!("--detector {d:?}: use fusion or delta-t")),
    };
    let bar = indicatif::ProgressBar::new(a.frames as u64);
    let s = score(&data, split, a.frames, a.threshold, |i, s| {
        bar.inc(1);
        let (found, secs) = detect(s);
        if !a.reacquire {
            return (found, secs);
        }
        let found = reacquire(&data, i, s, found, &rule, &mut stats, |shot| detect(shot).0);
        (found, secs)
    });
    bar.finish_and_clear();
    let label = a.label.clone().unwrap_or_else(|| {
        format!(
            "{} ({}){}",
            a.detector,
            a.config.display(),
            if a.reacquire { " + re-acquisition" } else { "" }
        )
    });
    let mut out = serde_json::to_value(&s).expect("scores serialise");
    out["label"] = label.into();
    if a.reacquire {
        out["reacquisition"] = serde_json::to_value(stats).expect("stats serialise");
    }
    if let Some(path) = &a.curve {
        std::fs::write(path, serde_json::to_vec_pretty(&out).expect("json"))
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    // The curve goes to the file; the line printed stays short.
    out.as_object_mut().expect("an object").remove("pr_curve");
    Ok(serde_json::to_string(&out).expect("scores serialise"))
}

#[derive(Debug, clap::Args)]
struct PrPlotArgs {
    /// The SVG to write.
    #[arg(long)]
    out: PathBuf,
    /// The title above the plot.
    #[arg(
        long,
        default_value = "Precision–recall at IoU 0.5 (simulated test split)"
    )]
    title: String,
    /// Curves written by `pvdetect eval --curve`.
    #[arg(required = true)]
    curves: Vec<PathBuf>,
}

fn pr_plot(a: &PrPlotArgs) -> Result<String, String> {
    let mut curves = Vec::new();
    for path in &a.curves {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let points: Vec<[f64; 3]> = serde_json::from_value(v["pr_curve"].clone())
            .map_err(|e| format!("{}: no pr_curve: {e}", path.display()))?;
        let label = v["label"].as_str().unwrap_or("?").to_string();
        let map50 = v["map50"].as_f64().unwrap_or(f64::NAN);
        curves.push(pvfleet_detector::plot::Curve {
            label: format!("{label}: mAP@0.5 {map50:.3}"),
            points: points.iter().map(|p| (p[0], p[1])).collect(),
        });
    }
    let svg = pvfleet_detector::plot::pr_svg(&a.title, &curves);
    std::fs::write(&a.out, svg).map_err(|e| format!("{}: {e}", a.out.display()))?;
    Ok(format!("{} curves in {}", curves.len(), a.out.display()))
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
    /// PEM file of the CA a private mqtts:// broker's or https:// service's certificate is
    /// signed by (default: the system's trusted roots).
    #[arg(long, value_name = "PEM")]
    ca_file: Option<PathBuf>,
    /// PEM file of this UAV's client certificate, for an https:// service that asks for
    /// one (with --client-key).
    #[arg(long, value_name = "PEM", requires = "client_key")]
    client_cert: Option<PathBuf>,
    /// PEM file of the client certificate's key.
    #[arg(long, value_name = "PEM", requires = "client_cert")]
    client_key: Option<PathBuf>,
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
        let read = |f: &PathBuf| std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()));
        let tls = pvfleet_detector::publish::HttpTls {
            ca_pem: a.ca_file.as_ref().map(read).transpose()?,
            identity_pem: match (&a.client_cert, &a.client_key) {
                (Some(c), Some(k)) => Some([read(c)?, read(k)?].concat()),
                _ => None,
            },
        };
        rt.block_on(pvfleet_detector::publish::drain_http(
            &mut outbox,
            &a.url,
            token,
            &tls,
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
    /// Folder of thermal frames: 16-bit TIFFs named by the pose log, or (without one) FLIR
    /// radiometric files (FFF, radiometric JPEG), each with its own calibration, scene, GPS
    /// position and time.
    #[arg(long)]
    frames: PathBuf,
    /// Pose log (CSV: file,captured_utc,lat_deg,lon_deg,h_ellipsoid_m,altitude_agl_m,roll_deg,
    /// pitch_deg,yaw_deg,gimbal_pitch_deg,gimbal_yaw_deg,gimbal_roll_deg, optionally then
    /// h_accuracy_m, the receiver's horizontal error at the frame); without it the folder's
    /// FLIR files give the poses.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// FLIR files without a pose log: the height above the modules, m (their GPS altitude is
    /// above sea level, not above the ground).
    #[arg(long)]
    altitude_agl: Option<f64>,
    /// FLIR files without a pose log: the gimbal's pitch, degrees (−90: straight down).
    #[arg(long, default_value_t = -90.0, allow_hyphen_values = true)]
    gimbal_pitch_deg: f64,
    /// FLIR files without a pose log: the heading, degrees from north (default: each file's
    /// GPS track).
    #[arg(long)]
    heading_deg: Option<f64>,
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
    /// The per-frame detector: `delta-t` (radiometric rules) or `fusion` (the learned
    /// thermal–RGB model, `--weights`).
    #[arg(long, default_value = "delta-t")]
    detector: String,
    /// The fusion model's weights (SafeTensors, from `pvdetect train`).
    #[arg(long, default_value = "models/fusion/model.safetensors")]
    weights: PathBuf,
    /// The variant the weights were trained as: fusion, thermal_only or rgb_only.
    #[arg(long, default_value = "fusion")]
    variant: String,
    /// Folder of 8-bit RGB TIFF frames named as the thermal ones (the fusion detector's RGB
    /// stream; without it the RGB stream sees a flat grey frame).
    #[arg(long)]
    rgb_frames: Option<PathBuf>,
    /// The calibrated RGB → thermal pixel homography, 9 numbers row-major (with
    /// `--rgb-frames`).
    #[arg(long, value_delimiter = ',')]
    rgb_homography: Option<Vec<f64>>,
    /// Thermal pixels per model pixel; default from the first frame's altitude (the model's
    /// training ground sampling distance).
    #[arg(long)]
    downscale: Option<usize>,
    /// Counts format of TIFF frames: `centikelvin`, or `planck:R1,R2,B,F,O` with the scene
    /// flags below (FLIR files carry their own).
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
    /// The gimbal and IMU attitude error, degrees (1σ per frame): what one defect's
    /// detections scatter by from frame to frame, so what tells hot spots on neighbouring
    /// modules apart from one defect seen several times.
    #[arg(long, default_value_t = pvfleet_detector::pipeline::ATTITUDE_SIGMA_DEG, allow_hyphen_values = true)]
    attitude_sigma_deg: f64,
    /// The GNSS receiver's horizontal error, m (1σ per axis: about 0.03 with an RTK fix, 1–2
    /// without). With it each detection states its position error (`pos_sigma_m`), so the
    /// service weighs it; without it the site's default applies (0.25 m, RTK). A pose log
    /// with the `h_accuracy_m` column gives it frame by frame (this fills its empty cells).
    #[arg(long, allow_hyphen_values = true)]
    gnss_sigma_m: Option<f64>,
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
        scene: Scene::new(a.emissivity, a.reflected_c, a.air_c, a.rh, a.distance_m),
    })
}

/// Where a run's frames come from.
enum FrameSource {
    /// TIFF frames named by a pose log.
    Tiff(Vec<pvfleet_detector::frames::PoseLine>),
    /// FLIR files, in name order.
    Flir(Vec<PathBuf>),
}

/// The files of `dir` whose extension is one of `extensions` (any case), in name order.
fn files_with(dir: &std::path::Path, extensions: &[&str]) -> Result<Vec<PathBuf>, String> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| extensions.iter().any(|e| x.eq_ignore_ascii_case(e)))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// The folder's FLIR files (`.fff`, `.jpg`, `.jpeg`), in name order.
fn flir_files(dir: &std::path::Path) -> Result<Vec<PathBuf>, String> {
    let files = files_with(dir, &["fff", "jpg", "jpeg"])?;
    if files.is_empty() {
        return Err(format!(
            "{}: no FLIR files (.fff, .jpg) in it; TIFF frames need a pose log (--poses)",
            dir.display()
        ));
    }
    Ok(files)
}

/// One FLIR file as a frame of the run.
struct FlirInput {
    file: String,
    width: u32,
    height: u32,
    raw: Vec<u16>,
    radiometry: Radiometry,
    pose: pvfleet_detector::camera::Pose,
    captured: chrono::DateTime<chrono::Utc>,
}

/// Reads a FLIR file, its pose from its GPS and the run's flags.
fn load_flir(path: &std::path::Path, a: &RunArgs) -> Result<FlirInput, String> {
    let name = path.display();
    let bytes = std::fs::read(path).map_err(|e| format!("{name}: {e}"))?;
    let f = pvfleet_detector::flir::read(&bytes).map_err(|e| format!("{name}: {e}"))?;
    let agl = a.altitude_agl.ok_or_else(|| {
        format!("{name}: FLIR files without a pose log need --altitude-agl (their GPS altitude is above sea level)")
    })?;
    let gps = f.gps.as_ref().filter(|g| g.valid).ok_or_else(|| {
        format!("{name}: no valid GPS fix in the file: give a pose log (--poses)")
    })?;
    let captured =
        f.camera.taken.map(|t| t.to_utc()).ok_or_else(|| {
            format!("{name}: no capture time in the file: give a pose log (--poses)")
        })?;
    let pose = pvfleet_detector::camera::Pose {
        lat_deg: gps.latitude_deg,
        lon_deg: gps.longitude_deg,
        h_ellipsoid_m: gps.altitude_m,
        altitude_agl_m: agl,
        roll_deg: 0.0,
        pitch_deg: 0.0,
        yaw_deg: a.heading_deg.unwrap_or(gps.track_deg),
        gimbal_pitch_deg: a.gimbal_pitch_deg,
        gimbal_yaw_deg: 0.0,
        gimbal_roll_deg: 0.0,
    };
    Ok(FlirInput {
        file: path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        width: f.width,
        height: f.height,
        radiometry: f.radiometry(),
        raw: f.raw,
        pose,
        captured,
    })
}

fn run(a: &RunArgs) -> Result<String, String> {
    if !(a.attitude_sigma_deg > 0.0 && a.attitude_sigma_deg <= 10.0) {
        return Err(format!(
            "--attitude-sigma-deg {}: give the attitude error in degrees, above 0 and at most 10",
            a.attitude_sigma_deg
        ));
    }
    if let Some(m) = a.gnss_sigma_m {
        if !(m > 0.0 && m <= pvfleet_core::report::MAX_POS_SIGMA_M) {
            return Err(format!(
                "--gnss-sigma-m {m}: give the receiver's error in metres, above 0 and at most {}",
                pvfleet_core::report::MAX_POS_SIGMA_M
            ));
        }
    }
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
    let source = match &a.poses {
        Some(path) => {
            let poses = read_poses(path).map_err(|e| e.to_string())?;
            if poses.is_empty() {
                return Err(format!("{}: no frames listed", path.display()));
            }
            FrameSource::Tiff(poses)
        }
        None => FrameSource::Flir(flir_files(&a.frames)?),
    };
    let counts = match &source {
        FrameSource::Tiff(_) => counts,
        // The first file's own conversion (the loop follows each file's).
        FrameSource::Flir(files) => CountsToCelsius::new(load_flir(&files[0], a)?.radiometry)
            .map_err(|e| format!("{}: {e}", files[0].display()))?,
    };
    let first_agl = match &source {
        FrameSource::Tiff(poses) => poses[0].pose.altitude_agl_m,
        FrameSource::Flir(_) => a.altitude_agl.unwrap_or(10.0),
    };
    let mut pipeline = FlightPipeline::new(cam, counts, modules, &a.site, &a.uav, &a.flight)
        .with_attitude_sigma_deg(a.attitude_sigma_deg);
    pipeline.set_gnss_sigma_m(a.gnss_sigma_m);
    let homography: Option<[f64; 9]> = match (&a.rgb_frames, &a.rgb_homography) {
        (Some(_), Some(h)) => Some(h.as_slice().try_into().map_err(|_| {
            format!(
                "--rgb-homography: 9 numbers (row-major 3 × 3), not {}",
                h.len()
            )
        })?),
        (Some(_), None) => return Err("--rgb-frames needs --rgb-homography".into()),
        (None, Some(_)) => return Err("--rgb-homography needs --rgb-frames".into()),
        (None, None) => None,
    };
    match a.detector.as_str() {
        "delta-t" => {}
        "fusion" => {
            let variant: Variant = a.variant.parse()?;
            let mut det = FusionDetector::load(&a.weights, variant).map_err(|e| e.to_string())?;
            det.downscale = a
                .downscale
                .unwrap_or_else(|| FusionDetector::downscale_for(cam.width, first_agl));
            pipeline = pipeline.with_detector(Box::new(det));
        }
        d => return Err(format!("--detector {d:?}: use delta-t or fusion")),
    }
    let n = match &source {
        FrameSource::Tiff(poses) => poses.len(),
        FrameSource::Flir(files) => files.len(),
    };
    let bar = indicatif::ProgressBar::new(n as u64);
    let (mut hot, mut last) = (0, None);
    for k in 0..n {
        let (file, w, h, raw, pose, captured) = match &source {
            FrameSource::Tiff(poses) => {
                let p = &poses[k];
                // The log's accuracy at this frame, else the flight's.
                pipeline.set_gnss_sigma_m(p.h_accuracy_m.or(a.gnss_sigma_m));
                let (w, h, raw) =
                    read_tiff16(&a.frames.join(&p.file)).map_err(|e| e.to_string())?;
                (p.file.clone(), w, h, raw, p.pose, p.captured)
            }
            FrameSource::Flir(files) => {
                let f = load_flir(&files[k], a)?;
                if f.radiometry != pipeline.counts().radiometry {
                    pipeline.set_counts(
                        CountsToCelsius::new(f.radiometry)
                            .map_err(|e| format!("{}: {e}", files[k].display()))?,
                    );
                }
                (f.file, f.width, f.height, f.raw, f.pose, f.captured)
            }
        };
        if (w, h) != (cam.width, cam.height) {
            return Err(format!(
                "{file}: {w} × {h} px, the camera is {} × {}",
                cam.width, cam.height
            ));
        }
        let rgb = match (&a.rgb_frames, &homography) {
            (Some(dir), Some(to_thermal)) => {
                let (rw, rh, rgb) = read_tiff_rgb8(&dir.join(&file)).map_err(|e| e.to_string())?;
                Some(register_rgb(&rgb, (rw, rh), to_thermal, (w, h)))
            }
            _ => None,
        };
        hot += pipeline.process(&Frame {
            raw,
            pose,
            captured,
            rgb,
        });
        last = Some(last.map_or(captured, |l: chrono::DateTime<chrono::Utc>| l.max(captured)));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let frames = pipeline.frames();
    let last = last.expect("at least one frame");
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
            client_cert: None,
            client_key: None,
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
        Command::PrPlot(args) => pr_plot(args),
        Command::Temps(args) => temps(args),
        Command::Screen(args) => screen_cmd(args),
        Command::ScreenEval(args) => screen_eval(args),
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
