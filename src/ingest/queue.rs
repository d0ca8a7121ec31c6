//! Group commit: a site's validated reports wait in its queue, and whichever of their tasks
//! takes the site's lock first consolidates every report waiting then, in arrival order, in
//! one transaction: one lock, one catch-up, one journal write and one commit (one WAL
//! flush) for all of them. Each report's answer goes back to its own task.
//!
//! A report is consolidated exactly as it would be alone: [`SiteConsolidation`] takes
//! several reports in one transaction in order, each with the next `consolidation_seq`, so
//! ids and summaries do not depend on how reports were grouped.
//!
//! [`SiteConsolidation`]: crate::fleet::consolidation::SiteConsolidation

use super::outcome::{Accepted, IngestError, Transport};
use prometheus_client::metrics::gauge::Gauge;
use pvfleet_core::report::Report;
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::oneshot;

/// The most detections one transaction takes from a queue (a larger report goes alone):
/// enough to share a transaction's fixed costs among many small reports, few enough that
/// the first report of a group is not kept waiting long for the last.
pub const MAX_GROUP_DETECTIONS: usize = 2_000;

/// The most reports one transaction takes from a queue.
pub const MAX_GROUP_REPORTS: usize = 64;

/// A validated, authorised report waiting for its site's consolidation.
pub struct Queued {
    /// The report.
    pub report: Report,
    /// Its body as received (stored with it).
    pub raw: Vec<u8>,
    /// How it came.
    pub transport: Transport,
    /// Its place among every report queued by this replica (set by [`IngestQueues::push`]).
    ticket: u64,
    /// Where its answer goes (taken by [`Queued::answer`]).
    reply: Option<oneshot::Sender<Result<Accepted, IngestError>>>,
    /// The backlog gauge: counted up here, down when the report leaves the queue's care
    /// (answered, or dropped unanswered by a consolidation that panicked).
    waiting: Gauge,
}

/// What waits for a [`Queued`] report's answer.
pub type Answer = oneshot::Receiver<Result<Accepted, IngestError>>;

impl Queued {
    /// A report to queue, counted in `waiting`, and where its answer will come.
    pub fn new(
        report: Report,
        raw: Vec<u8>,
        transport: Transport,
        waiting: &Gauge,
    ) -> (Self, Answer) {
        let (reply, answer) = oneshot::channel();
        waiting.inc();
        let queued = Queued {
            report,
            raw,
            transport,
            ticket: 0,
            reply: Some(reply),
            waiting: waiting.clone(),
        };
        (queued, answer)
    }

    /// Sends the answer (the caller's task waits for it; a caller gone is no matter).
    pub fn answer(mut self, result: Result<Accepted, IngestError>) {
        if let Some(reply) = self.reply.take() {
            let _ = reply.send(result);
        }
    }
}

impl Drop for Queued {
    fn drop(&mut self) {
        self.waiting.dec();
    }
}

/// Each site's reports waiting for its lock (see the module header).
#[derive(Default)]
pub struct IngestQueues {
    sites: Mutex<HashMap<String, Arc<Mutex<VecDeque<Queued>>>>>,
    next_ticket: AtomicU64,
}

impl IngestQueues {
    fn queue(&self, site_id: &str) -> Arc<Mutex<VecDeque<Queued>>> {
        let mut sites = self.sites.lock().expect("ingest queues lock");
        sites.entry(site_id.to_string()).or_default().clone()
    }

    /// Puts a report at the end of its site's queue; returns its ticket, for [`take`](Self::take).
    pub fn push(&self, mut queued: Queued) -> u64 {
        let ticket = self.next_ticket.fetch_add(1, Ordering::Relaxed);
        queued.ticket = ticket;
        let queue = self.queue(&queued.report.site_id);
        let mut q = queue.lock().expect("ingest queue lock");
        q.push_back(queued);
        tracing::trace!(waiting = q.len(), "report queued");
        ticket
    }

    /// For the task of the report with this `ticket`, holding the site's lock: while that
    /// report still waits, takes the reports at the head of the site's queue, in order (at
    /// least one, then as many as fit [`MAX_GROUP_DETECTIONS`] and [`MAX_GROUP_REPORTS`]);
    /// once another task has taken it, nothing: that task answers it, and this one must not
    /// hold its caller up with later reports.
    pub fn take(&self, site_id: &str, ticket: u64) -> Vec<Queued> {
        let queue = self.queue(site_id);
        let mut queue = queue.lock().expect("ingest queue lock");
        let mut group = Vec::new();
        if !queue.iter().any(|q| q.ticket == ticket) {
            return group;
        }
        let mut detections = 0;
        while let Some(next) = queue.front() {
            let n = next.report.detections.len();
            if !group.is_empty()
                && (detections + n > MAX_GROUP_DETECTIONS || group.len() == MAX_GROUP_REPORTS)
            {
                break;
            }
            detections += n;
            group.extend(queue.pop_front());
        }
        tracing::trace!(taken = group.len(), left = queue.len(), "group taken");
        group
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvfleet_core::report::parse_report;

    fn report(site: &str, id: &str, detections: usize) -> Report {
        let dets: Vec<_> = (0..detections)
            .map(|i| {
                let (lat, lon) = (48.0, 11.0 + i as f64 * 1e-4);
                serde_json::json!({"id": format!("d{i}"), "class": "hotspot_single", "conf": 0.9,
                    "centroid_wgs84": [lat, lon],
                    "polygon_wgs84": [[lat - 1e-6, lon - 1e-6], [lat - 1e-6, lon + 1e-6],
                                      [lat + 1e-6, lon + 1e-6], [lat + 1e-6, lon - 1e-6]]})
            })
            .collect();
        let body = serde_json::json!({"report_id": id, "site_id": site, "uav": "U1",
            "ts_utc": "2026-06-01T10:00:00Z", "detections": dets});
        let limits = pvfleet_core::report::Limits {
            max_detections: 10_000,
            max_body_bytes: 16 << 20,
            ..Default::default()
        };
        parse_report(body.to_string().as_bytes(), &limits).expect("a valid report")
    }

    fn queued(site: &str, id: &str, detections: usize) -> Queued {
        Queued::new(
            report(site, id, detections),
            vec![],
            Transport::Http,
            &Gauge::default(),
        )
        .0
    }

    fn ids(group: &[Queued]) -> Vec<String> {
        group
            .iter()
            .map(|q| q.report.report_id.clone().unwrap())
            .collect()
    }

    #[test]
    fn a_group_takes_the_sites_waiting_reports_in_order_within_its_bounds() {
        let q = IngestQueues::default();
        assert!(q.take("S", 0).is_empty());
        let a = q.push(queued("S", "a", 1_500));
        let other = q.push(queued("T", "other", 1));
        q.push(queued("S", "b", 400));
        let c = q.push(queued("S", "c", 200));
        q.push(queued("S", "d", 10));
        // 1,500 + 400 fit, c would go over: it heads the next group.
        assert_eq!(ids(&q.take("S", a)), ["a", "b"]);
        // a was taken: its task takes nothing more.
        assert!(q.take("S", a).is_empty());
        assert_eq!(ids(&q.take("S", c)), ["c", "d"]);
        assert!(q.take("S", c).is_empty());
        assert_eq!(ids(&q.take("T", other)), ["other"]);
        // A report over the bound still goes, alone; a task whose report waits behind
        // others takes those first.
        q.push(queued("S", "big", 10_000));
        let e = q.push(queued("S", "e", 1));
        assert_eq!(ids(&q.take("S", e)), ["big"]);
        assert_eq!(ids(&q.take("S", e)), ["e"]);
        let mut last = 0;
        for i in 0..MAX_GROUP_REPORTS + 3 {
            last = q.push(queued("S", &format!("r{i}"), 1));
        }
        assert_eq!(q.take("S", last).len(), MAX_GROUP_REPORTS);
        assert_eq!(q.take("S", last).len(), 3);
    }

    /// Bug: a consolidation that panicked dropped its group's reports unanswered and left
    /// the backlog gauge counting them for ever.
    #[test]
    fn the_backlog_gauge_counts_each_report_until_it_is_answered_or_dropped() {
        let waiting = Gauge::default();
        let (a, mut answer_a) = Queued::new(report("S", "a", 1), vec![], Transport::Http, &waiting);
        let (b, mut answer_b) = Queued::new(report("S", "b", 1), vec![], Transport::Mqtt, &waiting);
        assert_eq!(waiting.get(), 2);
        a.answer(Err(IngestError::Forbidden("no".into())));
        assert_eq!(waiting.get(), 1);
        assert!(matches!(
            answer_a.try_recv(),
            Ok(Err(IngestError::Forbidden(_)))
        ));
        drop(b);
        assert_eq!(waiting.get(), 0);
        assert!(answer_b.try_recv().is_err());
    }
}
