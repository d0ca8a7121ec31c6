//! Integration tests of pvfleet-core's public API, one module per topic.

mod dbscan;
mod fleet;
mod merge;
mod report;
