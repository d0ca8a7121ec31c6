//! Prometheus metrics, served at `/metrics` in the text exposition format.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

type Labels = Vec<(String, String)>;

fn latency_histogram() -> Histogram {
    // 0.5 ms … ~16 s.
    Histogram::new(exponential_buckets(0.0005, 2.0, 16))
}

/// The service's metrics.
pub struct Metrics {
    registry: Registry,
    /// Reports stored, by transport.
    pub reports_accepted: Family<Labels, Counter>,
    /// Detections stored, by transport.
    pub detections_accepted: Family<Labels, Counter>,
    /// Replays answered from the store, by transport.
    pub reports_duplicate: Family<Labels, Counter>,
    /// Reports refused, by transport and reason.
    pub reports_rejected: Family<Labels, Counter>,
    /// Time from receipt to commit, by transport.
    pub ingest_seconds: Family<Labels, Histogram, fn() -> Histogram>,
    /// Reports waiting for their site's consolidation or in it (group commit's backlog).
    pub ingest_waiting: Gauge,
    /// Reports committed per consolidation transaction (group commit).
    pub ingest_group_reports: Histogram,
    /// Time spent in fleet consolidation per report.
    pub consolidation_seconds: Histogram,
    /// 1 while connected to the MQTT broker.
    pub mqtt_connected: Gauge,
    /// HTTP requests refused by a rate limit, by scope (`ip`, `token`).
    pub rate_limited: Family<Labels, Counter>,
    /// Observations held in memory by the consolidation indexes of the cached sites.
    pub index_observations: Gauge,
    /// Estimated heap bytes of those indexes.
    pub index_bytes: Gauge,
    /// Of the observations held, those in the neighbour index (the rest were absorbed).
    pub index_indexed: Gauge,
    /// Live defects the working sets hold.
    pub index_defects: Gauge,
    /// Consolidation working sets dropped (over the memory budget).
    pub working_set_drops: Counter,
    /// Stored sightings read back into working sets (components a report reached).
    pub working_set_reads: Counter,
    /// Webhook deliveries a receiver acknowledged.
    pub webhook_deliveries: Counter,
    /// Webhook delivery attempts that failed.
    pub webhook_failures: Counter,
    /// Webhooks disabled after repeated failure.
    pub webhooks_disabled: Counter,
    /// HTTP requests by route template and status: time to the response's head (a
    /// streamed export's body is not included).
    pub http_request_seconds: Family<Labels, Histogram, fn() -> Histogram>,
    /// 1, labelled with the service's version.
    pub build_info: Family<Labels, Gauge>,
    /// Open defects by site, severity and evidence state, read from the store at each
    /// scrape ([`Metrics::set_open_defects`]).
    pub open_defects: Family<Labels, Gauge>,
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::with_prefix("pvfleet");
        let m = Metrics {
            reports_accepted: Family::default(),
            detections_accepted: Family::default(),
            reports_duplicate: Family::default(),
            reports_rejected: Family::default(),
            ingest_seconds: Family::new_with_constructor(latency_histogram),
            consolidation_seconds: latency_histogram(),
            ingest_waiting: Gauge::default(),
            ingest_group_reports: Histogram::new(exponential_buckets(1.0, 2.0, 7)),
            mqtt_connected: Gauge::default(),
            rate_limited: Family::default(),
            index_observations: Gauge::default(),
            index_bytes: Gauge::default(),
            index_indexed: Gauge::default(),
            index_defects: Gauge::default(),
            working_set_drops: Counter::default(),
            working_set_reads: Counter::default(),
            webhook_deliveries: Counter::default(),
            webhook_failures: Counter::default(),
            webhooks_disabled: Counter::default(),
            http_request_seconds: Family::new_with_constructor(latency_histogram),
            build_info: Family::default(),
            open_defects: Family::default(),
            registry: Registry::default(),
        };
        registry.register(
            "reports_accepted",
            "Reports stored",
            m.reports_accepted.clone(),
        );
        registry.register(
            "detections_accepted",
            "Detections stored",
            m.detections_accepted.clone(),
        );
        registry.register(
            "reports_duplicate",
            "Replayed reports answered from the store",
            m.reports_duplicate.clone(),
        );
        registry.register(
            "reports_rejected",
            "Reports refused, by reason",
            m.reports_rejected.clone(),
        );
        registry.register(
            "ingest_seconds",
            "Receipt to commit of a report",
            m.ingest_seconds.clone(),
        );
        registry.register(
            "consolidation_seconds",
            "Fleet consolidation of one report",
            m.consolidation_seconds.clone(),
        );
        registry.register(
            "ingest_waiting_reports",
            "Reports waiting for their site's consolidation or in it",
            m.ingest_waiting.clone(),
        );
        registry.register(
            "ingest_group_reports",
            "Reports committed per consolidation transaction (reports waiting for a site share one)",
            m.ingest_group_reports.clone(),
        );
        registry.register(
            "mqtt_connected",
            "1 while connected to the MQTT broker",
            m.mqtt_connected.clone(),
        );
        registry.register(
            "http_rate_limited",
            "HTTP requests refused by a rate limit, by scope",
            m.rate_limited.clone(),
        );
        registry.register(
            "consolidation_index_observations",
            "Observations held in memory by the consolidation indexes of the cached sites",
            m.index_observations.clone(),
        );
        registry.register(
            "consolidation_index_indexed",
            "Of the observations held, those in the neighbour index (the rest were absorbed by saturation)",
            m.index_indexed.clone(),
        );
        registry.register(
            "consolidation_index_defects",
            "Live defects held by the consolidation working sets of the cached sites",
            m.index_defects.clone(),
        );
        registry.register(
            "consolidation_index_bytes",
            "Estimated heap bytes of the consolidation working sets (bounded by consolidation_cache_mib)",
            m.index_bytes.clone(),
        );
        registry.register(
            "webhook_deliveries",
            "Webhook deliveries a receiver acknowledged (2xx)",
            m.webhook_deliveries.clone(),
        );
        registry.register(
            "webhook_delivery_failures",
            "Webhook delivery attempts that failed (retried, or disabling the webhook)",
            m.webhook_failures.clone(),
        );
        registry.register(
            "webhooks_disabled",
            "Webhooks disabled after repeated delivery failure",
            m.webhooks_disabled.clone(),
        );
        registry.register(
            "consolidation_working_set_drops",
            "Consolidation working sets dropped to keep the memory budget",
            m.working_set_drops.clone(),
        );
        registry.register(
            "consolidation_working_set_reads",
            "Stored sightings read back into consolidation working sets",
            m.working_set_reads.clone(),
        );
        registry.register(
            "http_request_duration_seconds",
            "HTTP requests by route template and status, to the response's head",
            m.http_request_seconds.clone(),
        );
        // Both limits' series exist from the start at 0 (a dashboard shows "none refused",
        // not "no data").
        for scope in ["ip", "token"] {
            m.rate_limited
                .get_or_create(&vec![("scope".to_string(), scope.to_string())])
                .inc_by(0);
        }
        m.build_info
            .get_or_create(&vec![(
                "version".to_string(),
                env!("CARGO_PKG_VERSION").to_string(),
            )])
            .set(1);
        registry.register(
            "build_info",
            "1, labelled with the running pvfleet version",
            m.build_info.clone(),
        );
        registry.register(
            "open_defects",
            "Open defects (open, acknowledged, dispatched) by site, severity and evidence state, read from the store at each scrape",
            m.open_defects.clone(),
        );
        Metrics { registry, ..m }
    }
}

impl Metrics {
    /// The label set of one transport.
    pub fn transport(t: &str) -> Labels {
        vec![("transport".into(), t.into())]
    }

    /// Counts a refused report.
    pub fn rejected(&self, transport: &str, reason: &str) {
        self.reports_rejected
            .get_or_create(&vec![
                ("transport".into(), transport.into()),
                ("reason".into(), reason.into()),
            ])
            .inc();
    }

    /// Replaces the open-defect gauge's series with these counts (a combination no longer
    /// present disappears: a site whose last open defect closed shows no stale series).
    pub fn set_open_defects(&self, counts: &[crate::store::OpenDefectCount]) {
        self.open_defects.clear();
        for c in counts {
            self.open_defects
                .get_or_create(&vec![
                    ("site".to_string(), c.site_id.clone()),
                    (
                        "severity".to_string(),
                        crate::store::severity_name(c.coa).to_string(),
                    ),
                    ("evidence".to_string(), c.evidence_state.clone()),
                ])
                .set(c.count);
        }
    }

    /// The text exposition.
    pub fn render(&self) -> String {
        let mut out = String::new();
        encode(&mut out, &self.registry).expect("writing to a String cannot fail");
        out
    }
}
