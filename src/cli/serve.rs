//! `pvfleet serve` and `pvfleet healthcheck`: the service itself, and the probe a
//! container runs against it.

use super::{load_config, DbArgs};
use anyhow::{Context, Result};
use pvfleet::config::{Layer, LogFormat};
use pvfleet::store::Store;
use std::net::SocketAddr;
use std::time::Duration;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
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

/// Runs the service until a shutdown signal.
pub async fn serve(args: ServeArgs) -> Result<()> {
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
        (Some(m), _) => println!(
            "  MQTT: embedded broker on mqtt://{m} (no passwords: keep it on a trusted network)"
        ),
        (None, Some(m)) => println!(
            "  MQTT: subscribed at {}://{}:{}",
            if m.tls.is_some() { "mqtts" } else { "mqtt" },
            m.host,
            m.port
        ),
        (None, None) => println!("  MQTT: off"),
    }
    if let Some(t) = app.first_start_token() {
        println!(
            "  first start: admin token (shown once, keep it safe): {}",
            t.token
        );
    }
    app.run_until(pvfleet::startup::shutdown_signal()).await?;
    tracing::info!("stopped");
    Ok(())
}

/// Asks a running service whether it is ready: `Ok` with its answer, else why not.
pub async fn healthcheck(url: String, ca_file: Option<std::path::PathBuf>) -> Result<()> {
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
