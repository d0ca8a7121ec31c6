//! What every request handler and ingest path shares.

use crate::config::Config;
use crate::fleet::FleetCache;
use crate::metrics::Metrics;
use crate::store::AnyStore;
use std::sync::Arc;

/// Shared application state (cheap to clone).
#[derive(Clone)]
pub struct AppState(Arc<Inner>);

/// The shared parts.
pub struct Inner {
    /// The resolved configuration.
    pub config: Config,
    /// The database.
    pub store: AnyStore,
    /// Per-site fleet clustering.
    pub fleets: FleetCache,
    /// Prometheus metrics.
    pub metrics: Metrics,
    /// Each site's reports waiting for its consolidation (group commit).
    pub ingest_queues: crate::ingest::queue::IngestQueues,
}

impl AppState {
    /// Bundles the parts.
    pub fn new(config: Config, store: AnyStore) -> Self {
        AppState(Arc::new(Inner {
            fleets: FleetCache::with_budget(config.consolidation_cache_bytes),
            config,
            store,
            metrics: Metrics::default(),
            ingest_queues: Default::default(),
        }))
    }
}

impl std::ops::Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.0
    }
}
