//! Service configuration, layered: built-in defaults, then an optional TOML file
//! (`--config FILE` or `PVFLEET_CONFIG`), then `PVFLEET_*` environment variables, then
//! command-line flags. Unknown keys are an error in every layer. Every key is documented in
//! the README's configuration table; [`KEYS`] is the list both are checked against.

mod settings;

use serde::Deserialize;
pub use settings::{parse_units, Cidr, ModbusSettings, MqttSettings, RateLimits};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// Every configuration key, with its environment variable and a one-line description.
pub const KEYS: &[(&str, &str)] = &[
    (
        "database_url",
        "postgres://user@host:5432/pvfleet (PostGIS) or sqlite://FILE (default sqlite://<data_dir>/pvfleet.db)",
    ),
    (
        "data_dir",
        "where the embedded store keeps its file (default ./pvfleet-data)",
    ),
    ("listen", "HTTP listen address (default 127.0.0.1:8080)"),
    ("log_format", "`human` or `json` (default human)"),
    (
        "log_level",
        "tracing filter, e.g. `info` or `pvfleet=debug,info` (default info)",
    ),
    ("db_max_connections", "database pool size (default 10)"),
    (
        "max_body_bytes",
        "largest report body after decompression, bytes (default 1048576)",
    ),
    (
        "max_detections",
        "most detections per report (default 2000: what fits in the default max_body_bytes)",
    ),
    (
        "max_polygon_vertices",
        "most vertices per polygon (default 256)",
    ),
    (
        "request_timeout_s",
        "per-request timeout, seconds (default 30)",
    ),
    (
        "header_read_timeout_s",
        "how long a client may take to send a request's headers, and how long an idle keep-alive connection stays open, seconds (default 10)",
    ),
    (
        "max_connections",
        "most HTTP connections open at once; further clients wait in the listen queue (default 1024)",
    ),
    (
        "rate_limit_per_ip",
        "HTTP requests a minute from one client IP, burst included (default 1200; 0: no limit)",
    ),
    (
        "rate_limit_per_token",
        "HTTP requests a minute with one bearer token (default 600; 0: no limit)",
    ),
    (
        "cors_allowed_origins",
        "browser origins allowed to call the API, comma-separated (https://dash.example.com); default none: no CORS headers",
    ),
    (
        "shutdown_grace_s",
        "how long in-flight work may take after a stop signal (default 30)",
    ),
    (
        "mqtt_url",
        "MQTT broker, mqtt://[user:pass@]host[:port]; unset: the embedded broker (see mqtt_embedded_listen)",
    ),
    (
        "mqtt_embedded_listen",
        "where the embedded MQTT broker listens when mqtt_url is unset (default 127.0.0.1:1883; `off`: no MQTT ingest)",
    ),
    (
        "mqtt_client_id",
        "MQTT client id, stable per replica (default pvfleet-<hostname>)",
    ),
    (
        "mqtt_shared_group",
        "shared-subscription group so replicas split the load (default none)",
    ),
    (
        "modbus_listen",
        "Modbus TCP listen address for SCADA registers, e.g. 0.0.0.0:502; unset: off",
    ),
    (
        "modbus_units",
        "Modbus unit id of each site, e.g. `1=PV-PLANT-08,2=PV-PLANT-09` (needed with modbus_listen)",
    ),
    (
        "public_url",
        "the URL clients reach the service at, for links in KML network links (default: from the request)",
    ),
    (
        "console_basemap_url",
        "a tile URL the console's site map draws under the defects, e.g. an orthophoto: `https://tiles.example.com/{site_id}/{z}/{x}/{y}.png` (`{site_id}` is the site's; default none: no basemap, nothing fetched)",
    ),
    (
        "console_basemap_attribution",
        "the basemap's attribution, shown on the map (e.g. `© Example Orthophoto 2026`)",
    ),
    (
        "rejected_retention_days",
        "days refused reports are kept for diagnosis in rejected_reports (default 30)",
    ),
    (
        "rejected_max_rows",
        "most refused reports kept; the oldest go first (default 100000)",
    ),
    (
        "consolidation_cache_mib",
        "the most memory this replica's consolidation working sets hold, MiB: beyond it a site's working set is dropped and re-read from the database near the next report (default 16)",
    ),
    (
        "webhook_retry_base_ms",
        "the first wait before a failed webhook delivery is retried, ms; each later wait doubles (jittered ×0.5–1.5, at most an hour) (default 1000)",
    ),
    (
        "webhook_max_attempts",
        "failed attempts of one delivery after which its webhook is disabled (default 12)",
    ),
    (
        "trusted_proxies",
        "reverse proxies (address blocks, comma-separated: 10.0.0.0/8,::1) whose Forwarded / X-Forwarded-For the per-IP rate limit believes; default none: the peer address",
    ),
    (
        "database_url_file",
        "a file holding database_url (a Docker or Kubernetes secret); not with database_url",
    ),
    (
        "mqtt_password_file",
        "a file holding the password of mqtt_url's user (replaces one in the URL)",
    ),
    (
        "tls_cert_file",
        "PEM certificate chain of the HTTPS listener; with tls_key_file the service speaks HTTPS only (reloaded on SIGHUP)",
    ),
    (
        "tls_key_file",
        "PEM private key of tls_cert_file",
    ),
    (
        "tls_client_ca_file",
        "PEM CA certificates of UAV client certificates: reports are then accepted only over connections with one (bearer tokens still apply)",
    ),
    (
        "mqtt_ca_file",
        "PEM CA certificates to trust for an mqtts:// broker instead of the system's roots",
    ),
    (
        "mqtt_client_cert_file",
        "PEM client certificate for an mqtts:// broker that requires one (with mqtt_client_key_file)",
    ),
    (
        "mqtt_client_key_file",
        "PEM private key of mqtt_client_cert_file",
    ),
];

/// `PVFLEET_*` variables that other pvfleet tools and the compose file read: the service
/// ignores them (any other unknown `PVFLEET_` variable is an error, to catch typos).
pub const OTHER_TOOLS_VARS: &[(&str, &str)] = &[
    (
        "PVFLEET_CONFIG",
        "the configuration file of `pvfleet` (not a key: names the file)",
    ),
    (
        "PVFLEET_TOKEN",
        "bearer token of `pvdetect send`, `pvfleet simulate` and `pvfleet soak`",
    ),
    (
        "PVFLEET_DB_PASSWORD",
        "docker-compose.yml: the database password the compose file puts into database_url",
    ),
    (
        "PVFLEET_MQTT_PASSWORD",
        "docker-compose.yml: the broker password the compose file puts into mqtt_url",
    ),
];

/// A configuration problem, named by its key and layer.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("while reading config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML or has an unknown or mistyped key.
    #[error("in config file {path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// An environment variable that is not a known key, or has a bad value.
    #[error("environment variable {var}: {message}")]
    Env {
        /// The variable.
        var: String,
        /// What is wrong.
        message: String,
    },
    /// A required key has no value in any layer.
    #[error("{key} is required: set it in the config file, as PVFLEET_{env}, or as --{flag}")]
    Missing {
        /// The key.
        key: &'static str,
        /// Its environment name (upper case).
        env: String,
        /// Its flag name.
        flag: String,
    },
    /// A value out of range.
    #[error("{key}: {message}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// What is wrong.
        message: String,
    },
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Readable lines for a terminal.
    Human,
    /// One JSON object per line for log collectors.
    Json,
}

/// One layer of configuration: every key optional.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Layer {
    /// See [`KEYS`].
    pub database_url: Option<String>,
    /// See [`KEYS`].
    pub data_dir: Option<PathBuf>,
    /// See [`KEYS`].
    pub listen: Option<SocketAddr>,
    /// See [`KEYS`].
    pub log_format: Option<LogFormat>,
    /// See [`KEYS`].
    pub log_level: Option<String>,
    /// See [`KEYS`].
    pub db_max_connections: Option<u32>,
    /// See [`KEYS`].
    pub max_body_bytes: Option<usize>,
    /// See [`KEYS`].
    pub max_detections: Option<usize>,
    /// See [`KEYS`].
    pub max_polygon_vertices: Option<usize>,
    /// See [`KEYS`].
    pub request_timeout_s: Option<u64>,
    /// See [`KEYS`].
    pub header_read_timeout_s: Option<u64>,
    /// See [`KEYS`].
    pub max_connections: Option<usize>,
    /// See [`KEYS`].
    pub shutdown_grace_s: Option<u64>,
    /// See [`KEYS`].
    pub rate_limit_per_ip: Option<u32>,
    /// See [`KEYS`].
    pub rate_limit_per_token: Option<u32>,
    /// See [`KEYS`].
    pub cors_allowed_origins: Option<String>,
    /// See [`KEYS`].
    pub mqtt_url: Option<String>,
    /// See [`KEYS`].
    pub mqtt_embedded_listen: Option<String>,
    /// See [`KEYS`].
    pub mqtt_client_id: Option<String>,
    /// See [`KEYS`].
    pub mqtt_shared_group: Option<String>,
    /// See [`KEYS`].
    pub modbus_listen: Option<SocketAddr>,
    /// See [`KEYS`].
    pub modbus_units: Option<String>,
    /// See [`KEYS`].
    pub public_url: Option<String>,
    /// See [`KEYS`].
    pub console_basemap_url: Option<String>,
    /// See [`KEYS`].
    pub console_basemap_attribution: Option<String>,
    /// See [`KEYS`].
    pub rejected_retention_days: Option<u32>,
    /// See [`KEYS`].
    pub rejected_max_rows: Option<u32>,
    /// See [`KEYS`].
    pub consolidation_cache_mib: Option<u32>,
    /// See [`KEYS`].
    pub webhook_retry_base_ms: Option<u64>,
    /// See [`KEYS`].
    pub webhook_max_attempts: Option<u32>,
    /// See [`KEYS`].
    pub trusted_proxies: Option<String>,
    /// See [`KEYS`].
    pub database_url_file: Option<PathBuf>,
    /// See [`KEYS`].
    pub mqtt_password_file: Option<PathBuf>,
    /// See [`KEYS`].
    pub tls_cert_file: Option<PathBuf>,
    /// See [`KEYS`].
    pub tls_key_file: Option<PathBuf>,
    /// See [`KEYS`].
    pub tls_client_ca_file: Option<PathBuf>,
    /// See [`KEYS`].
    pub mqtt_ca_file: Option<PathBuf>,
    /// See [`KEYS`].
    pub mqtt_client_cert_file: Option<PathBuf>,
    /// See [`KEYS`].
    pub mqtt_client_key_file: Option<PathBuf>,
}

impl Layer {
    /// Keys set in `over` replace those of `self`.
    pub fn overlay(self, over: Layer) -> Layer {
        Layer {
            database_url: over.database_url.or(self.database_url),
            data_dir: over.data_dir.or(self.data_dir),
            mqtt_embedded_listen: over.mqtt_embedded_listen.or(self.mqtt_embedded_listen),
            listen: over.listen.or(self.listen),
            log_format: over.log_format.or(self.log_format),
            log_level: over.log_level.or(self.log_level),
            db_max_connections: over.db_max_connections.or(self.db_max_connections),
            max_body_bytes: over.max_body_bytes.or(self.max_body_bytes),
            max_detections: over.max_detections.or(self.max_detections),
            max_polygon_vertices: over.max_polygon_vertices.or(self.max_polygon_vertices),
            request_timeout_s: over.request_timeout_s.or(self.request_timeout_s),
            header_read_timeout_s: over.header_read_timeout_s.or(self.header_read_timeout_s),
            max_connections: over.max_connections.or(self.max_connections),
            shutdown_grace_s: over.shutdown_grace_s.or(self.shutdown_grace_s),
            rate_limit_per_ip: over.rate_limit_per_ip.or(self.rate_limit_per_ip),
            rate_limit_per_token: over.rate_limit_per_token.or(self.rate_limit_per_token),
            cors_allowed_origins: over.cors_allowed_origins.or(self.cors_allowed_origins),
            mqtt_url: over.mqtt_url.or(self.mqtt_url),
            mqtt_client_id: over.mqtt_client_id.or(self.mqtt_client_id),
            mqtt_shared_group: over.mqtt_shared_group.or(self.mqtt_shared_group),
            modbus_listen: over.modbus_listen.or(self.modbus_listen),
            modbus_units: over.modbus_units.or(self.modbus_units),
            public_url: over.public_url.or(self.public_url),
            console_basemap_url: over.console_basemap_url.or(self.console_basemap_url),
            console_basemap_attribution: over
                .console_basemap_attribution
                .or(self.console_basemap_attribution),
            rejected_retention_days: over
                .rejected_retention_days
                .or(self.rejected_retention_days),
            rejected_max_rows: over.rejected_max_rows.or(self.rejected_max_rows),
            consolidation_cache_mib: over
                .consolidation_cache_mib
                .or(self.consolidation_cache_mib),
            webhook_retry_base_ms: over.webhook_retry_base_ms.or(self.webhook_retry_base_ms),
            webhook_max_attempts: over.webhook_max_attempts.or(self.webhook_max_attempts),
            trusted_proxies: over.trusted_proxies.or(self.trusted_proxies),
            database_url_file: over.database_url_file.or(self.database_url_file),
            mqtt_password_file: over.mqtt_password_file.or(self.mqtt_password_file),
            tls_cert_file: over.tls_cert_file.or(self.tls_cert_file),
            tls_key_file: over.tls_key_file.or(self.tls_key_file),
            tls_client_ca_file: over.tls_client_ca_file.or(self.tls_client_ca_file),
            mqtt_ca_file: over.mqtt_ca_file.or(self.mqtt_ca_file),
            mqtt_client_cert_file: over.mqtt_client_cert_file.or(self.mqtt_client_cert_file),
            mqtt_client_key_file: over.mqtt_client_key_file.or(self.mqtt_client_key_file),
        }
    }

    /// Reads a TOML file layer.
    pub fn from_file(path: &Path) -> Result<Layer, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        toml::from_str(&text).map_err(|e| ConfigError::File {
            path: path.to_path_buf(),
            message: e.message().to_string(),
        })
    }

    /// Reads the `PVFLEET_*` variables from `vars`. `PVFLEET_CONFIG` names the file, and
    /// the variables of [`OTHER_TOOLS_VARS`] belong to other tools: neither is a key; any
    /// other unknown `PVFLEET_` variable is an error.
    pub fn from_env(
        vars: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Layer, ConfigError> {
        let mut table = toml::Table::new();
        for (var, value) in vars {
            let Some(key) = var.strip_prefix("PVFLEET_") else {
                continue;
            };
            if OTHER_TOOLS_VARS.iter().any(|(v, _)| *v == var) {
                continue;
            }
            let key = key.to_ascii_lowercase();
            if !KEYS.iter().any(|(k, _)| *k == key) {
                return Err(ConfigError::Env {
                    var,
                    message: "is not a pvfleet setting (see the README's configuration table)"
                        .into(),
                });
            }
            // Numbers stay numbers; anything else is a string.
            let v = value
                .parse::<i64>()
                .map(toml::Value::Integer)
                .unwrap_or(toml::Value::String(value));
            table.insert(key, v);
        }
        Layer::deserialize(table).map_err(|e| ConfigError::Env {
            var: "PVFLEET_*".into(),
            message: e.message().to_string(),
        })
    }
}

/// The resolved service configuration (its `Debug` redacts passwords: it may be logged).
#[derive(Clone)]
pub struct Config {
    /// PostgreSQL or SQLite URL (kept out of logs: see [`Config::redacted_database_url`]).
    pub database_url: String,
    /// The data directory (the embedded store's file is in it by default).
    pub data_dir: PathBuf,
    /// Where the embedded MQTT broker listens when no `mqtt_url` is set (`None`: off).
    pub embedded_mqtt: Option<SocketAddr>,
    /// HTTP listen address.
    pub listen: SocketAddr,
    /// Log format.
    pub log_format: LogFormat,
    /// Log filter.
    pub log_level: String,
    /// Pool size.
    pub db_max_connections: u32,
    /// Report validation limits.
    pub limits: pvfleet_core::report::Limits,
    /// Request timeout.
    pub request_timeout: std::time::Duration,
    /// How long a client may take over a request's headers (slow clients are cut off), also
    /// the idle keep-alive limit.
    pub header_read_timeout: std::time::Duration,
    /// Most HTTP connections served at once.
    pub max_connections: usize,
    /// Shutdown grace period.
    pub shutdown_grace: std::time::Duration,
    /// MQTT ingest, when configured.
    pub mqtt: Option<MqttSettings>,
    /// The Modbus TCP server, when configured.
    pub modbus: Option<ModbusSettings>,
    /// The service's public base URL (no trailing slash), when configured.
    pub public_url: Option<String>,
    /// The console's basemap tile URL template (`{site_id}`, `{z}`, `{x}`, `{y}`), if any.
    pub console_basemap_url: Option<String>,
    /// Its attribution.
    pub console_basemap_attribution: Option<String>,
    /// Per-IP and per-token request limits.
    pub rate_limits: RateLimits,
    /// Origins allowed by CORS (none: no CORS headers).
    pub cors_allowed_origins: Vec<axum::http::HeaderValue>,
    /// The HTTPS listener's files, when the service speaks HTTPS (then only HTTPS).
    pub https: Option<crate::tls::ServerTlsFiles>,
    /// Reverse proxies whose forwarding headers name the client.
    pub trusted_proxies: Vec<Cidr>,
    /// How long, and how many, refused reports are kept.
    pub rejected_retention: RejectedRetention,
    /// The most heap the consolidation working sets hold together, bytes
    /// ([`crate::fleet::FleetCache`]).
    pub consolidation_cache_bytes: usize,
    /// How webhook deliveries are retried.
    pub webhooks: WebhookRetry,
}

/// How failed webhook deliveries are retried (docs/WEBHOOKS.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WebhookRetry {
    /// The first wait.
    pub base: std::time::Duration,
    /// Failed attempts of one delivery after which its webhook is disabled.
    pub max_attempts: u32,
}

/// How long, and how many, refused reports `rejected_reports` keeps (a UAV sending garbage
/// at its rate limit must not grow it without end).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RejectedRetention {
    /// Days a refused report is kept.
    pub days: u32,
    /// Most refused reports kept.
    pub max_rows: u32,
}

impl std::fmt::Debug for Config {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Config")
            .field("database_url", &self.redacted_database_url())
            .field("data_dir", &self.data_dir)
            .field("embedded_mqtt", &self.embedded_mqtt)
            .field("listen", &self.listen)
            .field("log_format", &self.log_format)
            .field("log_level", &self.log_level)
            .field("db_max_connections", &self.db_max_connections)
            .field("limits", &self.limits)
            .field("request_timeout", &self.request_timeout)
            .field("header_read_timeout", &self.header_read_timeout)
            .field("max_connections", &self.max_connections)
            .field("shutdown_grace", &self.shutdown_grace)
            .field("mqtt", &self.mqtt)
            .field("modbus", &self.modbus)
            .field("public_url", &self.public_url)
            .field("rate_limits", &self.rate_limits)
            .field("cors_allowed_origins", &self.cors_allowed_origins)
            .field("https", &self.https)
            .field("trusted_proxies", &self.trusted_proxies)
            .field("rejected_retention", &self.rejected_retention)
            .field("consolidation_cache_bytes", &self.consolidation_cache_bytes)
            .field("webhooks", &self.webhooks)
            .finish()
    }
}

impl Config {
    /// Resolves a merged layer into a configuration, with defaults.
    pub fn resolve(layer: Layer) -> Result<Config, ConfigError> {
        let data_dir = layer
            .data_dir
            .clone()
            .unwrap_or_else(|| PathBuf::from("pvfleet-data"));
        let database_url = match (&layer.database_url, &layer.database_url_file) {
            (Some(_), Some(_)) => {
                return Err(ConfigError::Invalid {
                    key: "database_url_file",
                    message: "is set together with database_url: set one of them".into(),
                })
            }
            (None, Some(f)) => secret_file("database_url_file", f)?,
            (Some(u), None) => u.clone(),
            (None, None) => format!("sqlite://{}/pvfleet.db", data_dir.display()),
        };
        if !(database_url.starts_with("postgres://")
            || database_url.starts_with("postgresql://")
            || database_url.starts_with("sqlite:"))
        {
            return Err(ConfigError::Invalid {
                key: "database_url",
                message: format!(
                    "`{}` is neither postgres://… nor sqlite://…",
                    redact_url(&database_url)
                ),
            });
        }
        let embedded_mqtt = match layer.mqtt_embedded_listen.as_deref() {
            _ if layer.mqtt_url.is_some() => None,
            Some("off") => None,
            Some(a) => Some(a.parse::<SocketAddr>().map_err(|_| ConfigError::Invalid {
                key: "mqtt_embedded_listen",
                message: format!("`{a}` is not an address like 127.0.0.1:1883 (or `off`)"),
            })?),
            None if cfg!(feature = "embedded-broker") => {
                Some("127.0.0.1:1883".parse().expect("static address"))
            }
            None => None,
        };
        if embedded_mqtt.is_some() && !cfg!(feature = "embedded-broker") {
            return Err(ConfigError::Invalid {
                key: "mqtt_embedded_listen",
                message: "this build has no embedded broker (cargo feature embedded-broker); set mqtt_url or `off`".into(),
            });
        }
        let limits = pvfleet_core::report::Limits {
            max_body_bytes: layer.max_body_bytes.unwrap_or(1024 * 1024),
            max_detections: layer.max_detections.unwrap_or(2_000),
            max_polygon_vertices: layer.max_polygon_vertices.unwrap_or(256),
            ..Default::default()
        };
        if limits.max_body_bytes < 1024 {
            return Err(ConfigError::Invalid {
                key: "max_body_bytes",
                message: "must be at least 1024".into(),
            });
        }
        let header_read_timeout_s = layer.header_read_timeout_s.unwrap_or(10);
        if header_read_timeout_s == 0 {
            return Err(ConfigError::Invalid {
                key: "header_read_timeout_s",
                message:
                    "must be at least 1 (a slow client would otherwise hold its connection forever)"
                        .into(),
            });
        }
        let max_connections = layer.max_connections.unwrap_or(1024);
        if max_connections == 0 {
            return Err(ConfigError::Invalid {
                key: "max_connections",
                message: "must be at least 1".into(),
            });
        }
        let db_max_connections = layer.db_max_connections.unwrap_or(10);
        if db_max_connections == 0 {
            return Err(ConfigError::Invalid {
                key: "db_max_connections",
                message: "must be at least 1".into(),
            });
        }
        let mqtt_password = match &layer.mqtt_password_file {
            Some(f) if layer.mqtt_url.is_some() => Some(secret_file("mqtt_password_file", f)?),
            Some(_) => {
                return Err(ConfigError::Invalid {
                    key: "mqtt_password_file",
                    message: "is set but mqtt_url is not".into(),
                })
            }
            None => None,
        };
        let mqtt_tls_files = [
            ("mqtt_ca_file", &layer.mqtt_ca_file),
            ("mqtt_client_cert_file", &layer.mqtt_client_cert_file),
            ("mqtt_client_key_file", &layer.mqtt_client_key_file),
        ];
        let mqtt = match &layer.mqtt_url {
            Some(url) => {
                let client_id = layer.mqtt_client_id.clone().unwrap_or_else(|| {
                    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
                    format!("pvfleet-{}", host.trim())
                        .trim_end_matches('-')
                        .to_string()
                });
                let mut m = MqttSettings::from_url(url, client_id, layer.mqtt_shared_group.clone())
                    .map_err(|message| ConfigError::Invalid {
                        key: "mqtt_url",
                        message,
                    })?;
                if let Some(password) = mqtt_password {
                    let Some((user, _)) = &m.credentials else {
                        return Err(ConfigError::Invalid {
                            key: "mqtt_password_file",
                            message: "mqtt_url names no user (mqtt://user@host) for the password"
                                .into(),
                        });
                    };
                    m.credentials = Some((user.clone(), password));
                }
                match (&m.tls, mqtt_tls_files.iter().find(|f| f.1.is_some())) {
                    (None, Some((key, _))) => {
                        return Err(ConfigError::Invalid {
                            key,
                            message: "is for an mqtts:// broker, and mqtt_url is mqtt://".into(),
                        })
                    }
                    (Some(_), _) => {
                        m.tls = Some(
                            crate::tls::MqttTls::load(
                                layer.mqtt_ca_file.as_deref(),
                                layer.mqtt_client_cert_file.as_deref(),
                                layer.mqtt_client_key_file.as_deref(),
                            )
                            .map_err(|e| ConfigError::Invalid {
                                key: tls_key_of(&e, &mqtt_tls_files),
                                message: e.to_string(),
                            })?,
                        )
                    }
                    (None, None) => {}
                }
                Some(m)
            }
            None => {
                if let Some((key, _)) = mqtt_tls_files.iter().find(|f| f.1.is_some()) {
                    return Err(ConfigError::Invalid {
                        key,
                        message: "is set but mqtt_url is not".into(),
                    });
                }
                None
            }
        };
        let https = match (&layer.tls_cert_file, &layer.tls_key_file) {
            (None, None) => {
                if layer.tls_client_ca_file.is_some() {
                    return Err(ConfigError::Invalid {
                        key: "tls_client_ca_file",
                        message: "needs HTTPS: set tls_cert_file and tls_key_file".into(),
                    });
                }
                None
            }
            (Some(cert), Some(key)) => {
                let files = crate::tls::ServerTlsFiles {
                    cert_file: cert.clone(),
                    key_file: key.clone(),
                    client_ca_file: layer.tls_client_ca_file.clone(),
                };
                // Loaded once here so that a bad file stops the start with its name.
                crate::tls::server_config(&files).map_err(|e| ConfigError::Invalid {
                    key: tls_key_of(
                        &e,
                        &[
                            ("tls_cert_file", &layer.tls_cert_file),
                            ("tls_key_file", &layer.tls_key_file),
                            ("tls_client_ca_file", &layer.tls_client_ca_file),
                        ],
                    ),
                    message: e.to_string(),
                })?;
                Some(files)
            }
            (Some(_), None) => {
                return Err(ConfigError::Invalid {
                    key: "tls_key_file",
                    message: "is needed with tls_cert_file".into(),
                })
            }
            (None, Some(_)) => {
                return Err(ConfigError::Invalid {
                    key: "tls_cert_file",
                    message: "is needed with tls_key_file".into(),
                })
            }
        };
        let modbus = match (layer.modbus_listen, &layer.modbus_units) {
            (None, None) => None,
            (None, Some(_)) => {
                return Err(ConfigError::Invalid {
                    key: "modbus_units",
                    message: "is set but modbus_listen is not".into(),
                })
            }
            (Some(_), None) => {
                return Err(ConfigError::Invalid {
                    key: "modbus_units",
                    message: "is needed with modbus_listen (e.g. 1=PV-PLANT-08)".into(),
                })
            }
            (Some(listen), Some(units)) => Some(ModbusSettings {
                listen,
                units: parse_units(units).map_err(|message| ConfigError::Invalid {
                    key: "modbus_units",
                    message,
                })?,
            }),
        };
        let public_url = match layer.public_url {
            Some(u) if !(u.starts_with("http://") || u.starts_with("https://")) => {
                return Err(ConfigError::Invalid {
                    key: "public_url",
                    message: format!("`{u}` is not an http:// or https:// URL"),
                })
            }
            Some(u) => Some(u.trim_end_matches('/').to_string()),
            None => None,
        };
        let console_basemap_url = match layer.console_basemap_url {
            Some(u)
                if !(u.starts_with("https://") || u.starts_with("http://"))
                    || !["{z}", "{x}", "{y}"].iter().all(|p| u.contains(p)) =>
            {
                return Err(ConfigError::Invalid {
                    key: "console_basemap_url",
                    message: format!(
                        "`{u}` is not an http(s) tile URL with {{z}}, {{x}} and {{y}}"
                    ),
                })
            }
            u => u,
        };
        let cors_allowed_origins = match &layer.cors_allowed_origins {
            None => Vec::new(),
            Some(list) => list
                .split(',')
                .map(str::trim)
                .filter(|o| !o.is_empty())
                .map(|o| {
                    let bad = |why: &str| ConfigError::Invalid {
                        key: "cors_allowed_origins",
                        message: format!("`{o}` {why}"),
                    };
                    let rest = o
                        .strip_prefix("https://")
                        .or_else(|| o.strip_prefix("http://"))
                        .ok_or_else(|| bad("is not an http:// or https:// origin"))?;
                    if rest.is_empty() || rest.contains('/') || rest.contains('*') {
                        return Err(bad(
                            "is not an origin: scheme://host[:port], no path, no wildcard",
                        ));
                    }
                    axum::http::HeaderValue::from_str(o).map_err(|_| bad("is not a header value"))
                })
                .collect::<Result<_, _>>()?,
        };
        let trusted_proxies = match &layer.trusted_proxies {
            None => Vec::new(),
            Some(list) => list
                .split(',')
                .filter(|s| !s.trim().is_empty())
                .map(|s| {
                    s.parse().map_err(|message| ConfigError::Invalid {
                        key: "trusted_proxies",
                        message,
                    })
                })
                .collect::<Result<_, _>>()?,
        };
        let rejected_retention = RejectedRetention {
            days: layer.rejected_retention_days.unwrap_or(30),
            max_rows: layer.rejected_max_rows.unwrap_or(100_000),
        };
        if rejected_retention.days == 0 {
            return Err(ConfigError::Invalid {
                key: "rejected_retention_days",
                message: "must be at least 1".into(),
            });
        }
        let consolidation_cache_bytes =
            layer.consolidation_cache_mib.unwrap_or(16) as usize * 1024 * 1024;
        let webhooks = WebhookRetry {
            base: std::time::Duration::from_millis(layer.webhook_retry_base_ms.unwrap_or(1000)),
            max_attempts: layer.webhook_max_attempts.unwrap_or(12),
        };
        if webhooks.base.is_zero() || webhooks.max_attempts == 0 {
            return Err(ConfigError::Invalid {
                key: if webhooks.base.is_zero() {
                    "webhook_retry_base_ms"
                } else {
                    "webhook_max_attempts"
                },
                message: "must be at least 1".into(),
            });
        }
        Ok(Config {
            webhooks,
            consolidation_cache_bytes,
            rejected_retention,
            trusted_proxies,
            https,
            rate_limits: RateLimits {
                per_ip: layer.rate_limit_per_ip.unwrap_or(1200),
                per_token: layer.rate_limit_per_token.unwrap_or(600),
            },
            cors_allowed_origins,
            mqtt,
            modbus,
            public_url,
            console_basemap_url,
            console_basemap_attribution: layer.console_basemap_attribution,
            database_url,
            data_dir,
            embedded_mqtt,
            listen: layer
                .listen
                .unwrap_or_else(|| "127.0.0.1:8080".parse().expect("static address")),
            log_format: layer.log_format.unwrap_or(LogFormat::Human),
            log_level: layer.log_level.unwrap_or_else(|| "info".into()),
            db_max_connections,
            limits,
            request_timeout: std::time::Duration::from_secs(layer.request_timeout_s.unwrap_or(30)),
            header_read_timeout: std::time::Duration::from_secs(header_read_timeout_s),
            max_connections,
            shutdown_grace: std::time::Duration::from_secs(layer.shutdown_grace_s.unwrap_or(30)),
        })
    }

    /// The database URL with any password replaced by `***`, for logs and errors.
    pub fn redacted_database_url(&self) -> String {
        redact_url(&self.database_url)
    }
}

/// The contents of a secret file, without the line end an editor or `echo` adds.
fn secret_file(key: &'static str, path: &Path) -> Result<String, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Invalid {
        key,
        message: format!("{}: {e}", path.display()),
    })?;
    let value = text.trim_end_matches(['\n', '\r']).to_string();
    if value.is_empty() {
        return Err(ConfigError::Invalid {
            key,
            message: format!("{} is empty", path.display()),
        });
    }
    Ok(value)
}

/// The key whose file a TLS error names (the first key when none does).
fn tls_key_of(e: &crate::tls::TlsError, keys: &[(&'static str, &Option<PathBuf>)]) -> &'static str {
    let named = match e {
        crate::tls::TlsError::Read { path, .. }
        | crate::tls::TlsError::Missing { path, .. }
        | crate::tls::TlsError::Validity { path, .. }
        | crate::tls::TlsError::Refused { path, .. } => path,
    };
    keys.iter()
        .find(|(_, p)| p.as_deref() == Some(named.as_path()))
        .map_or(keys[0].0, |(k, _)| k)
}

/// Replaces the password of a URL's userinfo with `***`.
pub fn redact_url(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let (auth, host) = match rest.rsplit_once('@') {
        Some(x) => x,
        None => return url.to_string(),
    };
    match auth.split_once(':') {
        Some((user, _)) => format!("{scheme}://{user}:***@{host}"),
        None => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    }

    #[test]
    fn layers_override_in_order() {
        let file: Layer = toml::from_str(
            "database_url = \"postgres://a\"\nlisten = \"127.0.0.1:9000\"\nmax_detections = 5",
        )
        .unwrap();
        let envl = Layer::from_env(env(&[
            ("PVFLEET_LISTEN", "127.0.0.1:9001"),
            ("HOME", "/root"),
        ]))
        .unwrap();
        let flags = Layer {
            max_detections: Some(7),
            ..Default::default()
        };
        let c =
            Config::resolve(Layer::default().overlay(file).overlay(envl).overlay(flags)).unwrap();
        assert_eq!(c.database_url, "postgres://a");
        assert_eq!(c.listen.port(), 9001);
        assert_eq!(c.limits.max_detections, 7);
        assert_eq!(c.limits.max_polygon_vertices, 256);
    }

    #[test]
    fn unknown_keys_are_errors_in_every_layer() {
        assert!(toml::from_str::<Layer>("databse_url = \"x\"").is_err());
        let e = Layer::from_env(env(&[("PVFLEET_DATABSE_URL", "x")])).unwrap_err();
        assert!(e.to_string().contains("PVFLEET_DATABSE_URL"), "{e}");
        assert!(Layer::from_env(env(&[("PVFLEET_CONFIG", "/etc/pvfleet.toml")])).is_ok());
        let e = Layer::from_env(env(&[("PVFLEET_MAX_DETECTIONS", "many")])).unwrap_err();
        assert!(
            e.to_string().contains("max_detections") || e.to_string().contains("invalid"),
            "{e}"
        );
    }

    #[test]
    fn every_key_is_documented_in_the_readme() {
        let readme = include_str!("../../README.md");
        for (key, _) in KEYS {
            assert!(readme.contains(&format!("`{key}`")), "README lacks {key}");
            assert!(
                readme.contains(&format!("PVFLEET_{}", key.to_ascii_uppercase())),
                "README lacks PVFLEET_{}",
                key.to_ascii_uppercase()
            );
        }
        for (var, _) in OTHER_TOOLS_VARS {
            assert!(readme.contains(&format!("`{var}`")), "README lacks {var}");
        }
    }

    #[test]
    fn other_tools_variables_are_not_settings_and_typos_still_are_errors() {
        let l = Layer::from_env(env(&[
            ("PVFLEET_TOKEN", "pvf_x"),
            ("PVFLEET_DB_PASSWORD", "pw"),
            ("PVFLEET_MQTT_PASSWORD", "pw"),
            ("PVFLEET_CONFIG", "/etc/pvfleet.toml"),
        ]))
        .unwrap();
        assert_eq!(l, Layer::default());
        let e = Layer::from_env(env(&[("PVFLEET_TOKENS", "x")])).unwrap_err();
        assert!(e.to_string().contains("PVFLEET_TOKENS"), "{e}");
    }

    #[test]
    fn no_configuration_means_the_embedded_store_and_broker() {
        let c = Config::resolve(Layer::default()).unwrap();
        assert_eq!(c.database_url, "sqlite://pvfleet-data/pvfleet.db");
        assert_eq!(c.embedded_mqtt, Some("127.0.0.1:1883".parse().unwrap()));
        assert!(c.mqtt.is_none());
        let c = Config::resolve(Layer {
            data_dir: Some("/var/lib/pvfleet".into()),
            mqtt_embedded_listen: Some("off".into()),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(c.database_url, "sqlite:///var/lib/pvfleet/pvfleet.db");
        assert_eq!(c.embedded_mqtt, None);
        // An external broker replaces the embedded one.
        let c = Config::resolve(Layer {
            mqtt_url: Some("mqtt://broker:1883".into()),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(c.embedded_mqtt, None);
        assert!(c.mqtt.is_some());
    }

    #[test]
    fn bad_store_and_broker_settings_say_what_is_wrong() {
        let e = Config::resolve(Layer {
            database_url: Some("mysql://u:secret@h/db".into()),
            ..Default::default()
        })
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "database_url: `mysql://u:***@h/db` is neither postgres://… nor sqlite://…"
        );
        let e = Config::resolve(Layer {
            mqtt_embedded_listen: Some("everywhere".into()),
            ..Default::default()
        })
        .unwrap_err();
        assert!(
            e.to_string()
                .starts_with("mqtt_embedded_listen: `everywhere`"),
            "{e}"
        );
    }

    #[test]
    fn modbus_needs_both_keys_and_good_units() {
        let base = || Layer {
            database_url: Some("postgres://a".into()),
            ..Default::default()
        };
        let on = Config::resolve(Layer {
            modbus_listen: Some("127.0.0.1:5020".parse().unwrap()),
            modbus_units: Some("1=PV-PLANT-08".into()),
            ..base()
        })
        .unwrap();
        assert_eq!(on.modbus.unwrap().units[&1], "PV-PLANT-08");
        assert!(Config::resolve(base()).unwrap().modbus.is_none());
        for layer in [
            Layer {
                modbus_units: Some("1=A".into()),
                ..base()
            },
            Layer {
                modbus_listen: Some("127.0.0.1:5020".parse().unwrap()),
                ..base()
            },
            Layer {
                modbus_listen: Some("127.0.0.1:5020".parse().unwrap()),
                modbus_units: Some("x=A".into()),
                ..base()
            },
        ] {
            let e = Config::resolve(layer).unwrap_err();
            assert!(e.to_string().starts_with("modbus_units: "), "{e}");
        }
    }

    #[test]
    fn public_urls_must_be_http() {
        let e = Config::resolve(Layer {
            database_url: Some("postgres://a".into()),
            public_url: Some("ftp://x".into()),
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("public_url"), "{e}");
    }

    #[test]
    fn a_basemap_is_an_http_tile_url() {
        for bad in [
            "ftp://t/{z}/{x}/{y}.png",
            "https://t/tiles.png",
            "javascript:{z}{x}{y}",
        ] {
            let e = Config::resolve(Layer {
                database_url: Some("postgres://a".into()),
                console_basemap_url: Some(bad.into()),
                ..Default::default()
            })
            .unwrap_err();
            assert!(e.to_string().starts_with("console_basemap_url: "), "{e}");
        }
        let c = Config::resolve(Layer {
            database_url: Some("postgres://a".into()),
            console_basemap_url: Some("https://t/{site_id}/{z}/{x}/{y}.png".into()),
            ..Default::default()
        })
        .unwrap();
        assert!(c.console_basemap_url.is_some());
    }

    #[test]
    fn a_logged_configuration_shows_no_password() {
        let c = Config::resolve(Layer {
            database_url: Some("postgres://pv:db-secret@h:5432/pvfleet".into()),
            mqtt_url: Some("mqtt://svc:mqtt-secret@broker:1883".into()),
            ..Default::default()
        })
        .unwrap();
        let shown = format!("{c:?}");
        assert!(
            !shown.contains("db-secret") && !shown.contains("mqtt-secret"),
            "{shown}"
        );
        assert!(
            shown.contains("pv:***@h") && shown.contains("\"svc\", \"***\""),
            "{shown}"
        );
    }

    #[test]
    fn passwords_are_redacted() {
        assert_eq!(
            redact_url("postgres://u:secret@h:5432/db"),
            "postgres://u:***@h:5432/db"
        );
        assert_eq!(redact_url("postgres://u@h/db"), "postgres://u@h/db");
    }
}
