//! The service against a real PostGIS (started by scripts/test), one module per topic.

mod authz;
mod consolidation;
mod helpers;
mod ingest;
mod ops;
