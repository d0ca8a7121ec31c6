//! The command line: what each command takes ([`Cli`]) and where it goes ([`run`]). One file
//! per command group: [`serve`] (the service and its health probe), [`admin`] (database
//! administration), [`tools`] (demo, soak, simulate); the file commands (`consolidate`,
//! `eval`) and `openapi` are the library's own.

pub mod admin;
pub mod serve;
pub mod tools;

use admin::{SiteCommand, TokenCommand, UavCommand};
use anyhow::Result;
use clap::{Parser, Subcommand};
use pvfleet::config::{Config, Layer};
use pvfleet::state::AppState;
use pvfleet::store::{AnyStore, Store};
use pvfleet::tools::consolidate::ConsolidateArgs;
use serve::ServeArgs;
use std::path::PathBuf;
use std::time::Duration;

/// pvfleet turns UAV inspection reports of PV plants into one geo-located list of defects.
#[derive(Debug, Parser)]
#[command(name = "pvfleet", version, about, long_about = None)]
pub struct Cli {
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// Every command.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Consolidate v1 report files (or directories of them) into one defect list.
    Consolidate(ConsolidateArgs),
    /// Run everything on embedded defaults: the service (SQLite store, embedded MQTT broker)
    /// and a simulated 3-UAV fleet over a 5 MW plant; print the summary, then keep serving.
    Demo(pvfleet::tools::demo::DemoArgs),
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
    Eval(pvfleet::tools::eval::EvalArgs),
    /// Fly a simulated fleet over a simulated plant and send its reports to a running
    /// service (HTTP and/or MQTT), then score the service's defects against the truth.
    Simulate(pvfleet::tools::simulate::SimulateArgs),
    /// Soak a running service: a simulated fleet at a steady rate for a long time (half
    /// over MQTT), with readers; throughput, latency, errors and the service's memory over
    /// time (docs/RELIABILITY.md).
    Soak(pvfleet::tools::soak::SoakArgs),
    /// Apply the database migrations and check PostGIS, then exit.
    Migrate(DbArgs),
    /// Write an inspection's report as PDF (cover, conditions and validity, summary by
    /// class and CoA, map, CoA 2–3 defects, comparison with the previous inspection).
    Report {
        #[command(flatten)]
        db: DbArgs,
        /// The site.
        #[arg(long)]
        site: String,
        /// The inspection.
        #[arg(long)]
        inspection: String,
        /// Where to write the PDF.
        #[arg(long, value_name = "FILE.pdf")]
        out: PathBuf,
    },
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
pub struct DbArgs {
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

/// Defaults < file < environment < flags.
pub fn load_config(db: &DbArgs, flags: Layer) -> Result<Config> {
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

/// The configured store, migrated.
pub async fn open_store(db: &DbArgs) -> Result<AnyStore> {
    let config = load_config(db, Layer::default())?;
    let store = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
    store.migrate().await?;
    Ok(store)
}

/// The configuration and its store, migrated, as the service's state (for the commands that
/// run consolidation: recluster, layout import, severity).
pub async fn open_state(db: &DbArgs) -> Result<AppState> {
    let config = load_config(db, Layer::default())?;
    let store = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
    store.migrate().await?;
    Ok(AppState::new(config, store))
}

/// Runs one command.
pub async fn run(command: Command) -> Result<()> {
    match command {
        // File commands: synchronous, on the runtime's thread (nothing else runs there).
        Command::Consolidate(args) => pvfleet::tools::consolidate::run(&args),
        Command::Eval(args) => pvfleet::tools::eval::eval(&args),
        Command::Demo(args) => tools::demo(args).await,
        Command::Soak(args) => tools::soak(args).await,
        Command::Simulate(args) => tools::simulate(args).await,
        Command::Serve(args) => serve::serve(args).await,
        Command::Openapi => {
            print!("{}", pvfleet::api::openapi::spec_json());
            Ok(())
        }
        Command::Healthcheck { url, ca_file } => serve::healthcheck(url, ca_file).await,
        Command::Migrate(db) => admin::migrate(db).await,
        Command::Report {
            db,
            site,
            inspection,
            out,
        } => {
            let state = open_state(&db).await?;
            let pdf = pvfleet::api::inspections::inspection_pdf(&state, &site, &inspection).await?;
            std::fs::write(&out, &pdf.bytes)
                .map_err(|e| anyhow::anyhow!("while writing {}: {e}", out.display()))?;
            println!(
                "{}: the report of inspection {inspection} of site {site}, {} pages",
                out.display(),
                pdf.pages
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
        } => admin::recluster(db, site, eps_m, min_pts, consolidation, split, pos_sigma_m).await,
        Command::Site(c) => admin::site(c).await,
        Command::Uav(c) => admin::uav(c).await,
        Command::Token(c) => admin::token(c).await,
    }
}
