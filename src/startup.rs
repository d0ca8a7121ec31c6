//! Building and running the service: one [`Application::build`] shared by `main` and the
//! tests, so both run exactly the same thing.

use crate::config::Config;
use crate::state::AppState;
use crate::store::{AnyStore, Store};
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;

/// A built, not yet running, service.
pub struct Application {
    listener: TcpListener,
    modbus: Option<TcpListener>,
    state: AppState,
    first_start: Option<crate::admin::MadeToken>,
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The database.
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The embedded MQTT broker.
    #[cfg(feature = "embedded-broker")]
    #[error(transparent)]
    Broker(#[from] crate::broker::BrokerError),
    /// The first start's admin token could not be made.
    #[error("while making the first admin token: {0}")]
    FirstToken(#[from] crate::admin::AdminError),
    /// The listen address.
    #[error("while binding {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
}

impl Application {
    /// Connects to the database, migrates it, checks PostGIS and binds the listener (port 0
    /// picks a free one).
    pub async fn build(config: Config) -> Result<Application, StartError> {
        // The service's HTTP clients (webhooks) and TLS need a crypto provider; a service
        // embedded without `main` (a benchmark, a tool) would otherwise panic in the
        // webhook worker when it builds its client. Idempotent.
        crate::install_tls_provider();
        #[cfg(feature = "embedded-broker")]
        let mut config = config;
        let store = AnyStore::connect(
            &config.database_url,
            config.db_max_connections,
            Duration::from_secs(30),
        )
        .await?;
        let version = store.migrate().await?;
        tracing::info!(database = %config.redacted_database_url(), backend = store.backend(), %version, "database ready");
        if let Some(advice) = store.server_advice().await {
            tracing::warn!("{advice}");
        }
        // First start: no token at all, so nobody could administer the service. Make one
        // admin token; the caller shows it this once (only its hash is stored).
        let first_start = if store.has_tokens().await? {
            None
        } else {
            Some(
                crate::admin::create_token(
                    &store,
                    &crate::admin::TokenRequest {
                        role: crate::auth::Role::Admin,
                        sites: vec![],
                        uav: None,
                        label: Some("first start".into()),
                        expires_in_days: None,
                    },
                )
                .await?,
            )
        };
        #[cfg(feature = "embedded-broker")]
        if let (None, Some(wanted)) = (&config.mqtt, config.embedded_mqtt) {
            let addr = tokio::task::spawn_blocking(move || crate::broker::start(wanted))
                .await
                .expect("the broker start does not panic")?;
            config.embedded_mqtt = Some(addr);
            config.mqtt = Some(
                crate::mqtt::MqttSettings::from_url(
                    &format!("mqtt://{addr}"),
                    "pvfleet-embedded".into(),
                    None,
                )
                .expect("a plain mqtt:// URL"),
            );
        }
        let listener =
            TcpListener::bind(config.listen)
                .await
                .map_err(|source| StartError::Bind {
                    addr: config.listen,
                    source,
                })?;
        let modbus = match &config.modbus {
            Some(m) => {
                Some(
                    TcpListener::bind(m.listen)
                        .await
                        .map_err(|source| StartError::Bind {
                            addr: m.listen,
                            source,
                        })?,
                )
            }
            None => None,
        };
        Ok(Application {
            listener,
            modbus,
            state: AppState::new(config, store),
            first_start,
        })
    }

    /// The admin token made because the store held no token at all (its first start), to
    /// be shown once; `None` on every later start.
    pub fn first_start_token(&self) -> Option<&crate::admin::MadeToken> {
        self.first_start.as_ref()
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// The bound Modbus TCP address, when Modbus is on.
    pub fn modbus_addr(&self) -> Option<SocketAddr> {
        self.modbus.as_ref().and_then(|l| l.local_addr().ok())
    }

    /// Where the embedded MQTT broker listens, when it runs.
    pub fn embedded_mqtt_addr(&self) -> Option<SocketAddr> {
        self.state
            .config
            .embedded_mqtt
            .filter(|_| cfg!(feature = "embedded-broker"))
            .filter(|_| self.state.config.mqtt.is_some())
    }

    /// The shared state.
    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Serves until `shutdown` resolves, then lets in-flight requests finish (up to the
    /// configured grace period).
    pub async fn run_until(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let grace = self.state.config.shutdown_grace;
        let router = crate::api::router(self.state.clone());
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let mqtt = self
            .state
            .config
            .mqtt
            .clone()
            .map(|m| crate::mqtt::spawn(self.state.clone(), m, stop_rx.clone()));
        let modbus = match (self.modbus, &self.state.config.modbus) {
            (Some(listener), Some(m)) => {
                tracing::info!(addr = ?listener.local_addr().ok(), units = ?m.units, "Modbus TCP on");
                Some(crate::modbus::spawn(
                    self.state.clone(),
                    listener,
                    m.units.clone(),
                    stop_rx.clone(),
                ))
            }
            _ => None,
        };
        tokio::spawn(prune_rejected_reports(self.state.clone(), stop_rx.clone()));
        tokio::spawn(crate::webhooks::run(self.state.clone(), stop_rx.clone()));
        let limits = crate::http_server::ConnectionLimits {
            header_read_timeout: self.state.config.header_read_timeout,
            max_connections: self.state.config.max_connections,
        };
        let tls = match &self.state.config.https {
            Some(files) => {
                let tls =
                    Arc::new(crate::tls::ReloadableTls::load(files.clone()).map_err(|e| {
                        std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string())
                    })?);
                tracing::info!(cert = %files.cert_file.display(), client_certificates = files.client_ca_file.is_some(), "HTTPS only; SIGHUP reloads the certificate");
                // Registered here, before the service answers anyone: a SIGHUP that came
                // before its handler would end the process (the default action).
                #[cfg(unix)]
                match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
                    Ok(hup) => {
                        tokio::spawn(reload_on_sighup(tls.clone(), hup, stop_rx.clone()));
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "no SIGHUP handler: the certificate reloads only with a restart")
                    }
                }
                Some(tls)
            }
            None => None,
        };
        let server = crate::http_server::serve(self.listener, router, limits, tls, async move {
            shutdown.await;
            tracing::info!("stop requested: finishing in-flight requests");
            let _ = stop_tx.send(true);
        });
        let mut stop_rx2 = stop_rx.clone();
        let served = tokio::select! {
            r = server => r,
            _ = async move {
                let _ = stop_rx2.wait_for(|s| *s).await;
                tokio::time::sleep(grace).await;
            } => {
                tracing::warn!(?grace, "grace period over: stopping with requests still in flight");
                Ok(())
            }
        };
        if let Some(m) = modbus {
            let _ = tokio::time::timeout(grace, m).await;
        }
        if let Some(m) = mqtt {
            // The worker finishes (commits and acks) the message it holds, then disconnects.
            if tokio::time::timeout(grace, m).await.is_err() {
                tracing::warn!("MQTT worker did not stop within the grace period");
            }
        }
        served
    }
}

/// Reads the HTTPS certificate again on every SIGHUP until `stop`: connections already
/// open keep theirs; a renewal that does not load leaves the one in use.
#[cfg(unix)]
async fn reload_on_sighup(
    tls: Arc<crate::tls::ReloadableTls>,
    mut hup: tokio::signal::unix::Signal,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    loop {
        tokio::select! {
            _ = hup.recv() => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        match tls.reload() {
            Ok(()) => {
                tracing::info!(cert = %tls.files().cert_file.display(), "TLS certificate reloaded")
            }
            Err(e) => {
                tracing::error!(error = %e, "TLS certificate not reloaded: the previous one stays in use")
            }
        }
    }
}

/// Forgets refused reports past their retention (`rejected_retention_days`,
/// `rejected_max_rows`) at start and every hour, until `stop`. Every replica does it; the
/// deletes are idempotent.
async fn prune_rejected_reports(state: AppState, mut stop: tokio::sync::watch::Receiver<bool>) {
    let r = state.config.rejected_retention;
    loop {
        let before = chrono::Utc::now() - chrono::Duration::days(i64::from(r.days));
        match state
            .store
            .prune_rejected(before, i64::from(r.max_rows))
            .await
        {
            Ok(0) => {}
            Ok(n) => tracing::info!(
                forgotten = n,
                days = r.days,
                max_rows = r.max_rows,
                "rejected reports past their retention forgotten"
            ),
            Err(e) => {
                tracing::warn!(error = %e, "could not prune rejected reports; retrying in an hour")
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs(3600)) => {}
            _ = stop.wait_for(|s| *s) => return,
        }
    }
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
