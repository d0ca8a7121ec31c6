//! `pvfleet`: the command line of the pvfleet service. See the README for every command.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use pvfleet::admin::TokenRequest;
use pvfleet::auth::Role;
use pvfleet::config::{Config, Layer, LogFormat};
use pvfleet::consolidate::ConsolidateArgs;
use pvfleet::store::{AnyStore, Store};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// pvfleet turns UAV inspection reports of PV plants into one geo-located list of defects.
#[derive(Debug, Parser)]
#[command(name = "pvfleet", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Consolidate v1 report files (or directories of them) into one defect list.
    Consolidate(ConsolidateArgs),
    /// Run everything on embedded defaults: the service (SQLite store, embedded MQTT broker)
    /// and a simulated 3-UAV fleet over a 5 MW plant; print the summary, then keep serving.
    Demo(pvfleet::demo::DemoArgs),
    /// Run the ingestion service (HTTP and MQTT) on PostGIS or the embedded SQLite store.
    Serve(ServeArgs),
    /// Print the OpenAPI 3.1 description of the HTTP API (what openapi/openapi.json holds).
    Openapi,
    /// Ask a running service whether it is ready (`GET /readyz`): exit 0 when it is, 1 with
    /// one line saying why not (a container healthcheck: the image has no curl).
    Healthcheck {
        /// The service's base URL.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        url: String,
        /// PEM file of the CA a private HTTPS certificate is signed by.
        #[arg(long, value_name = "PEM")]
        ca_file: Option<std::path::PathBuf>,
    },
    /// Reproduce the paper's evaluations on simulated flights (docs/EVALUATION.md).
    Eval(pvfleet::eval::EvalArgs),
    /// Fly a simulated fleet over a simulated plant and send its reports to a running
    /// service (HTTP and/or MQTT), then score the service's defects against the truth.
    Simulate(pvfleet::simulate::SimulateArgs),
    /// Soak a running service: a simulated fleet at a steady rate for a long time (half
    /// over MQTT), with readers; throughput, latency, errors and the service's memory over
    /// time (docs/RELIABILITY.md).
    Soak(pvfleet::soak::SoakArgs),
    /// Apply the database migrations and check PostGIS, then exit.
    Migrate(DbArgs),
    /// Re-run a site's consolidation (after a settings change) and print what changed.
    Recluster {
        #[command(flatten)]
        db: DbArgs,
        /// The site.
        #[arg(long)]
        site: String,
        /// New DBSCAN radius, metres (kept when omitted).
        #[arg(long)]
        eps_m: Option<f64>,
        /// New DBSCAN minimum neighbourhood (kept when omitted).
        #[arg(long)]
        min_pts: Option<i32>,
        /// `plain` or `module_aware` (link sightings only on one module; needs a layout).
        #[arg(long, value_parser = ["plain", "module_aware"])]
        consolidation: Option<String>,
        /// `statistical` (split each DBSCAN cluster into the defects it holds, by their
        /// position errors; new sites' default) or `none` (one defect per cluster).
        #[arg(long, value_parser = ["statistical", "none"])]
        split: Option<String>,
        /// Position error assumed where a report states none, m per axis (0.25 with RTK).
        #[arg(long, value_name = "M")]
        pos_sigma_m: Option<f64>,
    },
    /// Sites (plants).
    #[command(subcommand)]
    Site(SiteCommand),
    /// UAVs allowed to report on a site.
    #[command(subcommand)]
    Uav(UavCommand),
    /// Bearer tokens.
    #[command(subcommand)]
    Token(TokenCommand),
}

/// Where the configuration comes from (for every command that talks to the database).
#[derive(Debug, clap::Args)]
struct DbArgs {
    /// TOML config file (also PVFLEET_CONFIG).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// postgres://… (PostGIS) or sqlite://FILE (also PVFLEET_DATABASE_URL; default the
    /// embedded store in the data directory).
    #[arg(long, value_name = "URL")]
    database_url: Option<String>,
    /// Data directory of the embedded store (also PVFLEET_DATA_DIR; default ./pvfleet-data).
    #[arg(long, value_name = "DIR")]
    data_dir: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    #[command(flatten)]
    db: DbArgs,
    /// HTTP listen address (also PVFLEET_LISTEN).
    #[arg(long, value_name = "ADDR")]
    listen: Option<SocketAddr>,
    /// `human` or `json` (also PVFLEET_LOG_FORMAT).
    #[arg(long, value_name = "FORMAT", value_parser = ["human", "json"])]
    log_format: Option<String>,
    /// Log filter (also PVFLEET_LOG_LEVEL).
    #[arg(long, value_name = "FILTER")]
    log_level: Option<String>,
    /// MQTT broker, mqtt://[user:pass@]host[:port] (also PVFLEET_MQTT_URL).
    #[arg(long, value_name = "URL")]
    mqtt_url: Option<String>,
    /// MQTT client id, stable per replica (also PVFLEET_MQTT_CLIENT_ID).
    #[arg(long, value_name = "ID")]
    mqtt_client_id: Option<String>,
    /// Shared-subscription group (also PVFLEET_MQTT_SHARED_GROUP).
    #[arg(long, value_name = "GROUP")]
    mqtt_shared_group: Option<String>,
    /// Where the embedded MQTT broker listens when no --mqtt-url is given, or `off`
    /// (also PVFLEET_MQTT_EMBEDDED_LISTEN; default 127.0.0.1:1883).
    #[arg(long, value_name = "ADDR")]
    mqtt_embedded_listen: Option<String>,
}

#[derive(Debug, Subcommand)]
enum SiteCommand {
    /// Import a site's module layout (GeoJSON FeatureCollection or KML of module footprints).
    ImportLayout {
        #[command(flatten)]
        db: DbArgs,
        /// The site.
        #[arg(long)]
        site: String,
        /// The layout file (.geojson, .json or .kml).
        file: PathBuf,
        /// Keep plain DBSCAN instead of turning module-aware consolidation on.
        #[arg(long)]
        keep_plain: bool,
    },
    /// Change a site's severity settings (ΔT thresholds, rated module power) and regrade
    /// its defects (docs/SEVERITY.md).
    SetSeverity {
        #[command(flatten)]
        db: DbArgs,
        /// The site.
        #[arg(long)]
        site: String,
        /// ΔT (K, at 1000 W/m²) from which a hot spot is CoA 2 (default 10).
        #[arg(long)]
        coa2_delta_t_k: Option<f64>,
        /// ΔT from which any fault is CoA 3 (default 40).
        #[arg(long)]
        coa3_delta_t_k: Option<f64>,
        /// Rated power of one module, W (default 400), for the estimated affected kW.
        #[arg(long)]
        module_power_w: Option<f64>,
    },
    /// Create a site.
    Create {
        #[command(flatten)]
        db: DbArgs,
        /// Site id (as in reports' site_id).
        site_id: String,
        /// Display name.
        #[arg(long)]
        name: Option<String>,
        /// DBSCAN radius, metres.
        #[arg(long)]
        eps_m: Option<f64>,
        /// DBSCAN minimum neighbourhood, the point itself included.
        #[arg(long)]
        min_pts: Option<i32>,
    },
}

#[derive(Debug, Subcommand)]
enum UavCommand {
    /// Register a UAV on a site.
    Register {
        #[command(flatten)]
        db: DbArgs,
        /// The site.
        #[arg(long)]
        site: String,
        /// UAV id (as in reports' uav).
        uav_id: String,
        /// Airframe and payload, free text.
        #[arg(long)]
        model: Option<String>,
    },
}

#[derive(Debug, Subcommand)]
enum TokenCommand {
    /// Create a token and print it (shown once).
    Create {
        #[command(flatten)]
        db: DbArgs,
        /// ingest, viewer, operator, scada or admin.
        #[arg(long, value_parser = ["ingest", "viewer", "operator", "scada", "admin"])]
        role: String,
        /// A site it is bound to (repeatable; not for admin).
        #[arg(long = "site")]
        sites: Vec<String>,
        /// The UAV an ingest token is bound to.
        #[arg(long)]
        uav: Option<String>,
        /// Free text, e.g. who holds it.
        #[arg(long)]
        label: Option<String>,
        /// Expire after this many days.
        #[arg(long)]
        expires_in_days: Option<u32>,
    },
    /// List tokens (never their secrets).
    List {
        #[command(flatten)]
        db: DbArgs,
    },
    /// Revoke a token by its id.
    Revoke {
        #[command(flatten)]
        db: DbArgs,
        /// The token id (the part after `pvf_`, before the second `_`).
        token_id: String,
    },
}

/// Defaults < file < environment < flags.
fn load_config(db: &DbArgs, flags: Layer) -> Result<Config> {
    let file = db
        .config
        .clone()
        .or_else(|| std::env::var_os("PVFLEET_CONFIG").map(PathBuf::from));
    let mut layer = Layer::default();
    if let Some(f) = &file {
        layer = layer.overlay(Layer::from_file(f)?);
    }
    layer = layer.overlay(Layer::from_env(std::env::vars())?);
    let flags = Layer {
        database_url: db.database_url.clone(),
        data_dir: db.data_dir.clone(),
        ..flags
    };
    Ok(Config::resolve(layer.overlay(flags))?)
}

async fn store(db: &DbArgs) -> Result<AnyStore> {
    let config = load_config(db, Layer::default())?;
    let store = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
    store.migrate().await?;
    Ok(store)
}

async fn run(command: Command) -> Result<()> {
    match command {
        // File commands: synchronous, on the runtime's thread (nothing else runs there).
        Command::Consolidate(args) => pvfleet::consolidate::run(&args),
        Command::Eval(args) => pvfleet::eval::eval(&args),
        Command::Demo(args) => {
            pvfleet::telemetry::init(LogFormat::Human, "warn");
            pvfleet::demo::demo(&args).await
        }
        Command::Soak(args) => {
            if let Some(json) = &args.replot {
                let svg = pvfleet::soak::replot(json)?;
                eprintln!("wrote {}", svg.display());
                return Ok(());
            }
            let s = pvfleet::soak::soak(&args).await?;
            println!("{}", s.markdown_row());
            eprintln!(
                "wrote {}/soak-{}.{{json,csv,svg}}",
                args.out.display(),
                args.label
            );
            Ok(())
        }
        Command::Simulate(args) => {
            let s = pvfleet::simulate::simulate(&args).await?;
            println!("{}", s.table());
            Ok(())
        }
        Command::Serve(args) => {
            let log_format = match args.log_format.as_deref() {
                Some("json") => Some(LogFormat::Json),
                Some(_) => Some(LogFormat::Human),
                None => None,
            };
            let config = load_config(
                &args.db,
                Layer {
                    listen: args.listen,
                    log_format,
                    log_level: args.log_level.clone(),
                    mqtt_url: args.mqtt_url.clone(),
                    mqtt_client_id: args.mqtt_client_id.clone(),
                    mqtt_shared_group: args.mqtt_shared_group.clone(),
                    mqtt_embedded_listen: args.mqtt_embedded_listen.clone(),
                    ..Default::default()
                },
            )?;
            pvfleet::telemetry::init(config.log_format, &config.log_level);
            let app = pvfleet::startup::Application::build(config).await?;
            let addr = app.addr();
            let state = app.state().clone();
            tracing::info!(%addr, backend = state.store.backend(), "pvfleet serving");
            let scheme = if state.config.https.is_some() {
                "https"
            } else {
                "http"
            };
            println!(
                "pvfleet serving on {scheme}://{addr} ({} store at {})",
                state.store.backend(),
                state.config.redacted_database_url()
            );
            println!("  reports: POST {scheme}://{addr}/api/v1/reports; API docs: {scheme}://{addr}/api/v1/docs/; health: /healthz, /readyz; metrics: /metrics");
            match (app.embedded_mqtt_addr(), &state.config.mqtt) {
                (Some(m), _) => println!("  MQTT: embedded broker on mqtt://{m} (no passwords: keep it on a trusted network)"),
                (None, Some(m)) => println!(
                    "  MQTT: subscribed at {}://{}:{}",
                    if m.tls.is_some() { "mqtts" } else { "mqtt" },
                    m.host,
                    m.port
                ),
                (None, None) => println!("  MQTT: off"),
            }
            // First start: no token at all, so nobody could administer it. Make one admin
            // token and show it this once (only its hash is stored).
            if !state.store.has_tokens().await? {
                let t = pvfleet::admin::create_token(
                    &state.store,
                    &TokenRequest {
                        role: Role::Admin,
                        sites: vec![],
                        uav: None,
                        label: Some("first start".into()),
                        expires_in_days: None,
                    },
                )
                .await
                .map_err(api_error)?;
                println!(
                    "  first start: admin token (shown once, keep it safe): {}",
                    t.token
                );
            }
            app.run_until(pvfleet::startup::shutdown_signal()).await?;
            tracing::info!("stopped");
            Ok(())
        }
        Command::Openapi => {
            print!("{}", pvfleet::api::openapi::spec_json());
            Ok(())
        }
        Command::Healthcheck { url, ca_file } => {
            let mut b = reqwest::Client::builder().timeout(Duration::from_secs(5));
            if let Some(f) = &ca_file {
                let pem = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
                let certs = reqwest::Certificate::from_pem_bundle(&pem)
                    .with_context(|| format!("{} holds no PEM certificate", f.display()))?;
                b = b.tls_certs_only(certs);
            }
            let readyz = format!("{}/readyz", url.trim_end_matches('/'));
            let r = b
                .build()?
                .get(&readyz)
                .send()
                .await
                .with_context(|| format!("no answer from {readyz}"))?;
            let status = r.status();
            let body = r.text().await.unwrap_or_default();
            if !status.is_success() {
                anyhow::bail!("not ready ({status}): {body}");
            }
            println!("{body}");
            Ok(())
        }
        Command::Migrate(db) => {
            let config = load_config(&db, Layer::default())?;
            let s = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
            let postgis = s.migrate().await?;
            println!(
                "database at {} is migrated (PostGIS {postgis})",
                config.redacted_database_url()
            );
            Ok(())
        }
        Command::Recluster {
            db,
            site,
            eps_m,
            min_pts,
            consolidation,
            split,
            pos_sigma_m,
        } => {
            let config = load_config(&db, Layer::default())?;
            let s = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
            s.migrate().await?;
            let state = pvfleet::state::AppState::new(config, s);
            let module_aware = consolidation
                .as_deref()
                .map(pvfleet::admin::parse_consolidation)
                .transpose()
                .map_err(api_error)?;
            let split = split
                .as_deref()
                .map(pvfleet::admin::parse_split)
                .transpose()
                .map_err(api_error)?;
            pvfleet::admin::check_pos_sigma(pos_sigma_m).map_err(api_error)?;
            let r = pvfleet::recluster::recluster(
                &state,
                &site,
                pvfleet::recluster::ReclusterSettings {
                    eps_m,
                    min_pts,
                    module_aware,
                    split,
                    pos_sigma_m,
                },
            )
            .await?;
            println!(
                "site {site}: {} observations, {} defects before, {} after: {} kept, {} changed, {} merged away, {} split, {} new",
                r.observations, r.before, r.after, r.kept, r.changed, r.merged, r.split, r.new
            );
            Ok(())
        }
        Command::Site(SiteCommand::ImportLayout {
            db,
            site,
            file,
            keep_plain,
        }) => {
            let text = std::fs::read_to_string(&file)
                .with_context(|| format!("while reading {}", file.display()))?;
            let is_kml = file
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("kml"));
            let layout = if is_kml {
                pvfleet_core::layout::ModuleLayout::from_kml(&text)?
            } else {
                pvfleet_core::layout::ModuleLayout::from_geojson(&text)?
            };
            let config = load_config(&db, Layer::default())?;
            let s = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
            s.migrate().await?;
            let state = pvfleet::state::AppState::new(config, s);
            let r = pvfleet::layout::import_layout(&state, &site, &layout, keep_plain).await?;
            println!(
                "site {site}: {} modules imported; {} of {} stored sightings lie on a module{}",
                r.modules,
                r.observations_on_modules,
                r.observations,
                if r.recluster.is_some() {
                    "; defects re-derived with it"
                } else {
                    ""
                }
            );
            Ok(())
        }
        Command::Site(SiteCommand::SetSeverity {
            db,
            site,
            coa2_delta_t_k,
            coa3_delta_t_k,
            module_power_w,
        }) => {
            let config = load_config(&db, Layer::default())?;
            let s = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
            s.migrate().await?;
            let state = pvfleet::state::AppState::new(config, s);
            let r = pvfleet::severity::set_site_severity(
                &state,
                &site,
                &pvfleet::severity::SeveritySettings {
                    coa2_delta_t_k,
                    coa3_delta_t_k,
                    module_power_w,
                },
            )
            .await?;
            println!(
                "site {site}: CoA 2 from ΔT {} K, CoA 3 from {} K, modules {} W; {} defects regraded: {} escalated, {} eased",
                r.thresholds.coa2_delta_t_k,
                r.thresholds.coa3_delta_t_k,
                r.module_power_w,
                r.defects,
                r.escalated,
                r.eased
            );
            Ok(())
        }
        Command::Site(SiteCommand::Create {
            db,
            site_id,
            name,
            eps_m,
            min_pts,
        }) => {
            let s = store(&db).await?;
            let site = pvfleet::admin::create_site(&s, &site_id, name.as_deref(), eps_m, min_pts)
                .await
                .map_err(api_error)?;
            println!(
                "site {} created (eps {} m, min_pts {})",
                site.site_id, site.eps_m, site.min_pts
            );
            Ok(())
        }
        Command::Uav(UavCommand::Register {
            db,
            site,
            uav_id,
            model,
        }) => {
            let s = store(&db).await?;
            pvfleet::admin::register_uav(&s, &site, &uav_id, model.as_deref())
                .await
                .map_err(api_error)?;
            println!("UAV {uav_id} registered on site {site}");
            Ok(())
        }
        Command::Token(TokenCommand::Create {
            db,
            role,
            sites,
            uav,
            label,
            expires_in_days,
        }) => {
            let s = store(&db).await?;
            let req = TokenRequest {
                role: Role::parse(&role).context("unknown role")?,
                sites,
                uav,
                label,
                expires_in_days,
            };
            let made = pvfleet::admin::create_token(&s, &req)
                .await
                .map_err(api_error)?;
            eprintln!(
                "token {} ({}) created; it is shown only now:",
                made.token_id, role
            );
            println!("{}", made.token);
            Ok(())
        }
        Command::Token(TokenCommand::List { db }) => {
            let s = store(&db).await?;
            for t in s.list_tokens().await? {
                println!(
                    "{}  {:<8} uav={} sites={} {}{}",
                    t.token_id,
                    t.role.as_str(),
                    t.uav_id.as_deref().unwrap_or("-"),
                    if t.site_ids.is_empty() {
                        "*".to_string()
                    } else {
                        t.site_ids.join(",")
                    },
                    t.label.as_deref().unwrap_or(""),
                    if t.revoked_at.is_some() {
                        "  (revoked)"
                    } else {
                        ""
                    },
                );
            }
            Ok(())
        }
        Command::Token(TokenCommand::Revoke { db, token_id }) => {
            let s = store(&db).await?;
            s.revoke_token(&token_id).await?;
            println!("token {token_id} revoked");
            Ok(())
        }
    }
}

/// Admin errors carry their own words; keep them for the one-line message.
fn api_error(e: pvfleet::api::error::ApiError) -> anyhow::Error {
    use pvfleet::api::error::ApiError as E;
    anyhow::anyhow!(match e {
        E::BadRequest(m)
        | E::NotFound(m)
        | E::Conflict(m)
        | E::Forbidden(m)
        | E::Internal(m)
        | E::Unavailable(m) => m,
        other => format!("{other:?}"),
    })
}

fn main() -> ExitCode {
    pvfleet::install_tls_provider();
    let cli = Cli::parse();
    let result = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("while starting the async runtime")
        .and_then(|rt| rt.block_on(run(cli.command)));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One readable line: the error and its causes.
            let causes: Vec<String> = e.chain().map(ToString::to_string).collect();
            eprintln!("error: {}", causes.join(": "));
            ExitCode::FAILURE
        }
    }
}
