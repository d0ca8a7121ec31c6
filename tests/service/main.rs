//! The service against a real PostGIS (started by scripts/test), one module per topic.

/// Runs `scenario` on both backends (each on its own fresh store).
macro_rules! on_both {
    ($name:ident, $scenario:ident) => {
        mod $name {
            use super::*;
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn postgis() {
                $scenario(Backend::Postgis).await;
            }
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn sqlite() {
                $scenario(Backend::Sqlite).await;
            }
        }
    };
}

mod authz;
mod bad_input;
mod broker;
mod capture;
mod conformance;
mod console;
mod consolidation;
mod deploy;
mod evidence;
mod faults;
mod figures;
mod helpers;
mod hierarchy;
mod hostile;
mod ingest;
mod inspections;
mod integrity;
mod maps;
mod modbus;
mod mqtt;
mod onboard;
mod ops;
mod outbox;
mod partition;
mod security;
mod serving;
mod simulate;
mod split;
mod tls;
mod webhooks;
