//! The administration commands: `migrate`, `recluster`, `site …`, `uav register` and
//! `token …`, each on the database the configuration names.

use super::{load_config, open_state, open_store, DbArgs};
use anyhow::{Context, Result};
use clap::Subcommand;
use pvfleet::admin::TokenRequest;
use pvfleet::auth::Role;
use pvfleet::config::Layer;
use pvfleet::store::{AnyStore, Store};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Subcommand)]
pub enum SiteCommand {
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
        /// A level of the electrical hierarchy read from other properties than the
        /// defaults: `LEVEL=NAME[,NAME…]`, LEVEL one of inverter, combiner, string, table
        /// (repeatable; docs/LAYOUT.md).
        #[arg(long = "field", value_name = "LEVEL=NAMES")]
        fields: Vec<String>,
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
pub enum UavCommand {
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
pub enum TokenCommand {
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

/// Applies the migrations and says so.
pub async fn migrate(db: DbArgs) -> Result<()> {
    let config = load_config(&db, Layer::default())?;
    let s = AnyStore::connect(&config.database_url, 2, Duration::from_secs(10)).await?;
    let postgis = s.migrate().await?;
    println!(
        "database at {} is migrated (PostGIS {postgis})",
        config.redacted_database_url()
    );
    if let Some(advice) = s.server_advice().await {
        eprintln!("warning: {advice}");
    }
    Ok(())
}

/// Re-runs a site's consolidation with new settings and prints what changed.
pub async fn recluster(
    db: DbArgs,
    site: String,
    eps_m: Option<f64>,
    min_pts: Option<i32>,
    consolidation: Option<String>,
    split: Option<String>,
    pos_sigma_m: Option<f64>,
) -> Result<()> {
    let state = open_state(&db).await?;
    let module_aware = consolidation
        .as_deref()
        .map(pvfleet::admin::parse_consolidation)
        .transpose()?;
    let split = split
        .as_deref()
        .map(pvfleet::admin::parse_split)
        .transpose()?;
    pvfleet::admin::check_pos_sigma(pos_sigma_m)?;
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

/// `pvfleet site …`.
pub async fn site(command: SiteCommand) -> Result<()> {
    match command {
        SiteCommand::ImportLayout {
            db,
            site,
            file,
            keep_plain,
            fields,
        } => {
            let text = std::fs::read_to_string(&file)
                .with_context(|| format!("while reading {}", file.display()))?;
            let is_kml = file
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("kml"));
            let mut layout = if is_kml {
                pvfleet_core::layout::ModuleLayout::from_kml(&text)?
            } else {
                pvfleet_core::layout::ModuleLayout::from_geojson(&text)?
            };
            let mut map = pvfleet_core::layout::FieldMap::default();
            for f in &fields {
                let (level, names) = f.split_once('=').with_context(|| {
                    format!("--field {f:?}: expected LEVEL=NAME[,NAME…], e.g. table=Mesa")
                })?;
                let names: Vec<String> = names
                    .split(',')
                    .map(|n| n.trim().to_string())
                    .filter(|n| !n.is_empty())
                    .collect();
                map = map.with(level.trim(), names).with_context(|| {
                    format!("--field {f:?}: the level must be inverter, combiner, string or table")
                })?;
            }
            layout.remap(&map);
            let state = open_state(&db).await?;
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
        SiteCommand::SetSeverity {
            db,
            site,
            coa2_delta_t_k,
            coa3_delta_t_k,
            module_power_w,
        } => {
            let state = open_state(&db).await?;
            let r = pvfleet::severity::set_site_severity(
                &state,
                &site,
                &pvfleet::severity::SeveritySettings {
                    coa2_delta_t_k,
                    coa3_delta_t_k,
                    module_power_w,
                    capture_limits: None,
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
        SiteCommand::Create {
            db,
            site_id,
            name,
            eps_m,
            min_pts,
        } => {
            let s = open_store(&db).await?;
            let site =
                pvfleet::admin::create_site(&s, &site_id, name.as_deref(), eps_m, min_pts).await?;
            println!(
                "site {} created (eps {} m, min_pts {})",
                site.site_id, site.eps_m, site.min_pts
            );
            Ok(())
        }
    }
}

/// `pvfleet uav …`.
pub async fn uav(command: UavCommand) -> Result<()> {
    match command {
        UavCommand::Register {
            db,
            site,
            uav_id,
            model,
        } => {
            let s = open_store(&db).await?;
            pvfleet::admin::register_uav(&s, &site, &uav_id, model.as_deref()).await?;
            println!("UAV {uav_id} registered on site {site}");
            Ok(())
        }
    }
}

/// `pvfleet token …`.
pub async fn token(command: TokenCommand) -> Result<()> {
    match command {
        TokenCommand::Create {
            db,
            role,
            sites,
            uav,
            label,
            expires_in_days,
        } => {
            let s = open_store(&db).await?;
            let req = TokenRequest {
                role: Role::parse(&role).context("unknown role")?,
                sites,
                uav,
                label,
                expires_in_days,
            };
            let made = pvfleet::admin::create_token(&s, &req).await?;
            eprintln!(
                "token {} ({}) created; it is shown only now:",
                made.token_id, role
            );
            println!("{}", made.token);
            Ok(())
        }
        TokenCommand::List { db } => {
            let s = open_store(&db).await?;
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
        TokenCommand::Revoke { db, token_id } => {
            let s = open_store(&db).await?;
            s.revoke_token(&token_id).await?;
            println!("token {token_id} revoked");
            Ok(())
        }
    }
}
