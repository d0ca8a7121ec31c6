//! Service configuration, layered: built-in defaults, then an optional TOML file
//! (`--config FILE` or `PVFLEET_CONFIG`), then `PVFLEET_*` environment variables, then
//! command-line flags. Unknown keys are an error in every layer. Every key is documented in
//! the README's configuration table; [`KEYS`] is the list both are checked against.

use serde::Deserialize;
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
        "most detections per report (default 10000)",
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

    /// Reads the `PVFLEET_*` variables from `vars`. `PVFLEET_CONFIG` names the file and is
    /// not a key; any other unknown `PVFLEET_` variable is an error.
    pub fn from_env(
        vars: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Layer, ConfigError> {
        let mut table = toml::Table::new();
        for (var, value) in vars {
            let Some(key) = var.strip_prefix("PVFLEET_") else {
                continue;
            };
            if key == "CONFIG" {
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
    pub mqtt: Option<crate::mqtt::MqttSettings>,
    /// The Modbus TCP server, when configured.
    pub modbus: Option<crate::modbus::ModbusSettings>,
    /// The service's public base URL (no trailing slash), when configured.
    pub public_url: Option<String>,
    /// Per-IP and per-token request limits.
    pub rate_limits: crate::api::guard::RateLimits,
    /// Origins allowed by CORS (none: no CORS headers).
    pub cors_allowed_origins: Vec<axum::http::HeaderValue>,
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
        let database_url = layer
            .database_url
            .clone()
            .unwrap_or_else(|| format!("sqlite://{}/pvfleet.db", data_dir.display()));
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
            max_detections: layer.max_detections.unwrap_or(10_000),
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
        let mqtt = match &layer.mqtt_url {
            Some(url) => {
                let client_id = layer.mqtt_client_id.clone().unwrap_or_else(|| {
                    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
                    format!("pvfleet-{}", host.trim())
                        .trim_end_matches('-')
                        .to_string()
                });
                Some(
                    crate::mqtt::MqttSettings::from_url(
                        url,
                        client_id,
                        layer.mqtt_shared_group.clone(),
                    )
                    .map_err(|message| ConfigError::Invalid {
                        key: "mqtt_url",
                        message,
                    })?,
                )
            }
            None => None,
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
            (Some(listen), Some(units)) => Some(crate::modbus::ModbusSettings {
                listen,
                units: crate::modbus::parse_units(units).map_err(|message| {
                    ConfigError::Invalid {
                        key: "modbus_units",
                        message,
                    }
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
        Ok(Config {
            rate_limits: crate::api::guard::RateLimits {
                per_ip: layer.rate_limit_per_ip.unwrap_or(1200),
                per_token: layer.rate_limit_per_token.unwrap_or(600),
            },
            cors_allowed_origins,
            mqtt,
            modbus,
            public_url,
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
        let readme = include_str!("../README.md");
        for (key, _) in KEYS {
            assert!(readme.contains(&format!("`{key}`")), "README lacks {key}");
            assert!(
                readme.contains(&format!("PVFLEET_{}", key.to_ascii_uppercase())),
                "README lacks PVFLEET_{}",
                key.to_ascii_uppercase()
            );
        }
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
