//! `pvfleet demo`: the whole system on one machine with nothing installed. It starts the
//! service on embedded defaults (a fresh SQLite store in the demo's data directory and the
//! embedded MQTT broker), flies a simulated fleet (3 UAVs over a plant of about 5 MW,
//! 10,000 modules, several passes, `pvfleet simulate`) whose reports arrive over MQTT and
//! HTTP, prints the summary table scored against the simulation's truth, then keeps
//! serving and prints the URLs to open and the token to use.

use crate::admin::{create_token, TokenRequest};
use crate::auth::Role;
use crate::config::{Config, Layer};
use crate::tools::simulate::{simulate, SimulateArgs, Transport};
use anyhow::Context;
use std::net::{SocketAddr, TcpListener};
use std::path::PathBuf;

/// What `pvfleet demo` was asked.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Where the demo keeps its store (emptied at start: each demo starts afresh).
    #[arg(long, value_name = "DIR", default_value = "pvfleet-demo")]
    pub data_dir: PathBuf,
    /// HTTP listen address (a free port is taken when this one is busy).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Where the embedded MQTT broker listens (a free port when busy).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:1883")]
    pub mqtt_listen: SocketAddr,
    /// Print the summary and stop instead of serving on.
    #[arg(long)]
    pub exit: bool,
    /// The plant and fleet.
    #[command(flatten)]
    pub fleet: crate::tools::eval::FleetArgs,
}

/// `addr`, or a free port on its interface when it is taken (said on stderr).
fn free_or(addr: SocketAddr, what: &str) -> SocketAddr {
    match TcpListener::bind(addr) {
        Ok(_) => addr,
        Err(_) => {
            let free = TcpListener::bind(SocketAddr::new(addr.ip(), 0))
                .and_then(|l| l.local_addr())
                .unwrap_or(addr);
            eprintln!("{what} {addr} is in use: using {free}");
            free
        }
    }
}

/// Runs the demo; returns when it was asked to exit, or on Ctrl-C.
pub async fn demo(args: &DemoArgs) -> anyhow::Result<()> {
    args.fleet.check()?;
    std::fs::create_dir_all(&args.data_dir)
        .with_context(|| format!("while creating {}", args.data_dir.display()))?;
    let db = args.data_dir.join("demo.db");
    for suffix in ["", "-wal", "-shm"] {
        let f = PathBuf::from(format!("{}{suffix}", db.display()));
        if f.exists() {
            std::fs::remove_file(&f)
                .with_context(|| format!("while emptying the demo store {}", f.display()))?;
        }
    }
    let listen = free_or(args.listen, "HTTP address");
    let config = Config::resolve(Layer {
        database_url: Some(format!("sqlite://{}", db.display())),
        data_dir: Some(args.data_dir.clone()),
        listen: Some(listen),
        mqtt_embedded_listen: Some(args.mqtt_listen.to_string()),
        // A 10,000-detection flight report is larger than the default 1 MiB.
        max_body_bytes: Some(16 << 20),
        ..Default::default()
    })?;
    let app = crate::startup::Application::build(config).await?;
    let addr = app.addr();
    let mqtt = app
        .embedded_mqtt_addr()
        .context("the demo needs the embedded MQTT broker (cargo feature embedded-broker)")?;
    let state = app.state().clone();
    let admin = create_token(
        &state.store,
        &TokenRequest {
            role: Role::Admin,
            sites: vec![],
            uav: None,
            label: Some("pvfleet demo".into()),
            expires_in_days: None,
        },
    )
    .await
    .map_err(|e| anyhow::anyhow!("could not make the demo's admin token: {e}"))?
    .token;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until(async move {
        tokio::select! {
            _ = stop_rx => {}
            _ = crate::startup::shutdown_signal() => {}
        }
    }));
    let base = format!("http://{addr}");
    println!(
        "pvfleet demo: service on {base} (embedded SQLite store {}, embedded MQTT broker mqtt://{mqtt})",
        db.display()
    );
    let site = "SIM-5MW";
    let summary = simulate(&SimulateArgs {
        url: base.clone(),
        token: admin.clone(),
        mqtt_url: Some(format!("mqtt://{mqtt}")),
        transport: Transport::Both,
        site: site.into(),
        fleet: args.fleet.clone(),
        no_rtk: false,
        import_layout: true,
    })
    .await?;
    println!("\n{}", summary.table());
    let q = format!("access_token={admin}");
    // Google Earth's link holds its token in a file made for sharing: a viewer token of
    // this site alone, not the admin's.
    let viewer = create_token(
        &state.store,
        &TokenRequest {
            role: Role::Viewer,
            sites: vec![site.into()],
            uav: None,
            label: Some("demo: Google Earth network link".into()),
            expires_in_days: None,
        },
    )
    .await
    .map_err(|e| anyhow::anyhow!("could not make the demo's viewer token: {e:?}"))?
    .token;
    // The console's link carries an operator token of this site (the workflow buttons
    // work; the admin token stays out of browsers). The page takes it from the fragment,
    // which never reaches the server or its logs, and removes it from the address bar.
    let operator = create_token(
        &state.store,
        &TokenRequest {
            role: Role::Operator,
            sites: vec![site.into()],
            uav: None,
            label: Some("demo: O&M console".into()),
            expires_in_days: None,
        },
    )
    .await
    .map_err(|e| anyhow::anyhow!("could not make the demo's operator token: {e:?}"))?
    .token;
    println!("\nThe O&M console (map, worklist, defects, alarms; operator token in the link):");
    println!("  {base}/console/#token={operator}\n");
    println!("Open in a browser, Google Earth or QGIS (the token is in the link):");
    println!("  map (SVG)          {base}/api/v1/sites/{site}/map.svg?{q}");
    println!(
        "  Google Earth (KML) {base}/api/v1/sites/{site}/network-link.kml?access_token={viewer}"
    );
    println!("  GeoJSON for GIS    {base}/api/v1/sites/{site}/defects.geojson?{q}");
    println!(
        "  the crew's list    {base}/api/v1/sites/{site}/defects.csv?evidence=confirmed,probable&{q}"
    );
    println!("  API docs           {base}/api/v1/docs/");
    println!("The inspection report of week 2 (PDF; each simulated week is one inspection):");
    println!(
        "  pvfleet report --database-url sqlite://{} --site {site} --inspection week-2 --out week-2.pdf",
        db.display()
    );
    println!("Ask the API (admin token {admin}):");
    println!("  curl -H 'Authorization: Bearer {admin}' '{base}/api/v1/sites/{site}/defects?evidence=confirmed,probable'");
    println!("  curl -H 'Authorization: Bearer {admin}' {base}/api/v1/scada/sites/{site}/summary");
    if args.exit {
        let _ = stop_tx.send(());
    } else {
        println!("Serving until Ctrl-C.");
    }
    server.await??;
    Ok(())
}
