//! `pvfleet`: the command line of the pvfleet service.
//!
//! Subcommands:
//! - `consolidate`: read v1 report files, validate them, cluster every detection across
//!   them with haversine DBSCAN and write the defects as GeoJSON and KML. It uses the same
//!   core code as the service, for analysts who hold report files.

mod consolidate;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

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
}

/// Arguments of `pvfleet consolidate`.
#[derive(Debug, clap::Args)]
pub struct ConsolidateArgs {
    /// Report files (JSON, v1) or directories searched recursively for `*.json`.
    #[arg(required = true, value_name = "REPORT.json|DIR")]
    pub inputs: Vec<PathBuf>,
    /// DBSCAN radius in metres (great-circle).
    #[arg(long, default_value_t = 1.0, value_name = "METRES")]
    pub eps_m: f64,
    /// DBSCAN minimum neighbourhood size, the point itself included.
    #[arg(long, default_value_t = 2, value_name = "N")]
    pub min_pts: usize,
    /// Write the defects as an RFC 7946 GeoJSON FeatureCollection here.
    #[arg(long, value_name = "OUT.geojson")]
    pub geojson: Option<PathBuf>,
    /// Write the defects as a KML 2.2 document here.
    #[arg(long, value_name = "OUT.kml")]
    pub kml: Option<PathBuf>,
    /// Skip invalid reports (each is reported on stderr) instead of refusing to write.
    #[arg(long)]
    pub skip_invalid: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Consolidate(args) => consolidate::run(&args),
    };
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
