//! Logging: tracing to stderr, human-readable or JSON.

use crate::config::LogFormat;
use tracing_subscriber::EnvFilter;

/// The filter with the embedded broker's own logs off unless `filter` names `rumqttd`:
/// rumqttd logs every ordinary client disconnect as an error. Its start and failures are
/// logged by `pvfleet::broker`.
fn with_quiet_broker(filter: &str) -> String {
    if filter.contains("rumqttd") {
        filter.to_string()
    } else {
        format!("{filter},rumqttd=off")
    }
}

/// Installs the global subscriber (once; later calls are ignored, as tests need).
pub fn init(format: LogFormat, filter: &str) {
    let filter = EnvFilter::try_new(with_quiet_broker(filter))
        .unwrap_or_else(|_| EnvFilter::new(with_quiet_broker("info")));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_broker_is_quiet_unless_asked() {
        assert_eq!(super::with_quiet_broker("info"), "info,rumqttd=off");
        assert_eq!(
            super::with_quiet_broker("info,rumqttd=debug"),
            "info,rumqttd=debug"
        );
    }
}
