//! The service against a real PostGIS (started by scripts/test), one module per topic.

mod authz;
mod bad_input;
mod broker;
mod conformance;
mod consolidation;
mod deploy;
mod faults;
mod figures;
mod helpers;
mod ingest;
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
