//! # pvfleet
//!
//! The cloud side of pvfleet: an Axum service that ingests v1 inspection reports from many
//! UAVs, consolidates every site's detections across flights and UAVs into defects with
//! stable ids (haversine DBSCAN, incremental and equal to a batch run), and keeps them in
//! PostGIS. The pure logic lives in `pvfleet-core`; this crate is the I/O around it:
//! configuration ([`config`]), HTTP ([`api`]), the ingest path shared by every transport
//! ([`ingest`]), the store ([`store`]), per-site clustering state ([`fleet`]), auth
//! ([`auth`]), and the `consolidate` subcommand for report files ([`consolidate`]).

pub mod admin;
pub mod api;
pub mod auth;
#[cfg(feature = "embedded-broker")]
pub mod broker;
pub mod conditions;
pub mod config;
pub mod fleet;
pub mod http_server;
pub mod ingest;
pub mod inspection;
pub mod layout;
pub mod metrics;
pub mod modbus;
pub mod mqtt;
pub mod recluster;
pub mod severity;
pub mod startup;
pub mod state;
pub mod store;
pub mod telemetry;
pub mod tls;
pub mod tools;
pub mod webhooks;

/// Installs rustls' ring crypto provider for every TLS client in the process (HTTPS in
/// `simulate`, and in tests); idempotent. Each binary calls it first thing.
pub fn install_tls_provider() {
    // ring, not aws-lc-rs: aws-lc-rs (which adds post-quantum key exchange) needs cmake to
    // build, which the build machines do not have.
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
}
