//! The one path every report takes, whatever its transport: validate, authorise, then in
//! one transaction under the site's lock: idempotency check, fleet consolidation, and the
//! writes of observations, defects, merges, the alarm journal and the report itself. The
//! caller acknowledges (HTTP answer, MQTT ack) only after this returns `Ok`.

use crate::auth::Principal;
use crate::fleet::consolidation::{ReportConsolidated, SiteConsolidation};
use crate::state::AppState;
use crate::store::StoredReport;
use crate::store::{SiteTx, Store, StoreError};
use pvfleet_core::report::{parse_report, Problem, ProblemKind, Rejection, Report};
use serde_json::{json, Value};
use std::time::Instant;
use tracing::Instrument;

mod outcome;
pub mod queue;

pub use outcome::*;

/// The answer for a report just consolidated.
fn result_of(report: &Report, report_id: &str, done: &ReportConsolidated) -> IngestResult {
    let pair = |from: &str, into: &str| DefectPair {
        from: from.to_string(),
        into: into.to_string(),
    };
    IngestResult {
        report_id: report_id.to_string(),
        site_id: report.site_id.clone(),
        uav: report.uav.clone(),
        status: ReportState::Stored,
        consolidation_seq: done.consolidation_seq,
        detections: report
            .detections
            .iter()
            .zip(&done.outcome.assignments)
            .map(|(d, a)| Assignment {
                id: d.id.clone(),
                defect_id: a.defect_id.clone(),
                assignment: a.status,
            })
            .collect(),
        merges: (done.outcome.merges.iter())
            .map(|m| pair(&m.from, &m.into))
            .collect(),
        splits: (done.outcome.splits.iter())
            .map(|m| pair(&m.from, &m.into))
            .collect(),
    }
}

fn problem(pointer: &str, kind: ProblemKind, message: String) -> Rejection {
    Rejection {
        problems: vec![Problem {
            pointer: pointer.into(),
            message,
            kind,
        }],
    }
}

/// Accepts one report body from an authenticated caller.
///
/// Runs in an `ingest` span (transport, body size); the site-locked part in a
/// `consolidate_report` span (site, UAV, report id, detections), so every log line of a report
/// names it.
#[tracing::instrument(name = "ingest", skip_all, fields(transport = transport.as_str(), bytes = raw.len()))]
pub async fn accept_report(
    state: &AppState,
    principal: &Principal,
    raw: &[u8],
    transport: Transport,
) -> Result<Accepted, IngestError> {
    let started = Instant::now();
    let t = transport.as_str();
    let result = accept_inner(state, principal, raw, transport).await;
    match &result {
        Ok(a) if a.duplicate => {
            state
                .metrics
                .reports_duplicate
                .get_or_create(&crate::metrics::Metrics::transport(t))
                .inc();
        }
        Ok(a) => {
            let labels = crate::metrics::Metrics::transport(t);
            state.metrics.reports_accepted.get_or_create(&labels).inc();
            let n = a.result.detections.len() as u64;
            state
                .metrics
                .detections_accepted
                .get_or_create(&labels)
                .inc_by(n);
            state
                .metrics
                .ingest_seconds
                .get_or_create(&labels)
                .observe(started.elapsed().as_secs_f64());
        }
        Err(e) => state.metrics.rejected(t, e.reason()),
    };
    if let Err(e) = &result {
        keep_rejected(state, principal, raw, transport, e).await;
    }
    result
}

/// Keeps a refused report for diagnosis, the same way whatever its transport: every
/// refusal that sending again cannot change (invalid, forbidden, conflicting) is kept in
/// `rejected_reports`; a store failure is not (the report is retried, not refused). The
/// caller is authenticated, so this is no open sink; a report for a site the caller may
/// not see is kept without that site.
async fn keep_rejected(
    state: &AppState,
    principal: &Principal,
    raw: &[u8],
    transport: Transport,
    e: &IngestError,
) {
    let problems = match e {
        IngestError::Invalid(rejection) => {
            serde_json::to_value(&rejection.problems).unwrap_or(Value::Null)
        }
        IngestError::Forbidden(_) | IngestError::Conflict { .. } => {
            json!([{"pointer": "", "message": e.to_string()}])
        }
        IngestError::Store(_) => return,
    };
    let reason = match e {
        IngestError::Invalid(r) => r.primary_kind().as_str(),
        other => other.reason(),
    };
    let site = serde_json::from_slice::<Value>(raw)
        .ok()
        .and_then(|v| v["site_id"].as_str().map(String::from))
        .filter(|s| principal.allows_site(s));
    if let Err(err) = state
        .store
        .insert_rejected(
            site.as_deref(),
            principal.uav_id.as_deref(),
            transport.as_str(),
            raw,
            reason,
            &problems,
        )
        .await
    {
        tracing::warn!(error = %err, "could not keep a rejected report");
    }
}

async fn accept_inner(
    state: &AppState,
    principal: &Principal,
    raw: &[u8],
    transport: Transport,
) -> Result<Accepted, IngestError> {
    let report = parse_report(raw, &state.config.limits)?;
    if !principal.may_ingest(&report.site_id, &report.uav) {
        return Err(IngestError::Forbidden(format!(
            "this token may not send reports of UAV {:?} on site {:?}",
            report.uav, report.site_id
        )));
    }
    // The site-locked part runs as a task of its own: a caller that goes away (a request
    // cancelled or timed out) does not cut a consolidation off half-way, so no site pays
    // for it with a cold rebuild, and the report is committed or rolled back whole (a
    // caller that lost the answer sends again and gets `duplicate`).
    let task_state = state.clone();
    let raw = raw.to_vec();
    tokio::spawn(
        async move { consolidate_queued(&task_state, report, raw, transport).await }
            .in_current_span(),
    )
    .await
    .map_err(|e| {
        IngestError::Store(StoreError::Busy(format!(
            "the consolidation of this report failed: {e}"
        )))
    })?
}

/// Queues the report behind its site's others, then waits for its answer or the site's
/// lock, whichever comes first; with the lock it consolidates every report waiting (group
/// commit, [`queue`]). A report is answered by the task that takes it, at the latest its
/// own: a task takes reports from the queue only while its own still waits there, so it
/// never holds its caller up with later reports.
async fn consolidate_queued(
    state: &AppState,
    report: Report,
    raw: Vec<u8>,
    transport: Transport,
) -> Result<Accepted, IngestError> {
    let site_id = report.site_id.clone();
    let (queued, mut answer) =
        queue::Queued::new(report, raw, transport, &state.metrics.ingest_waiting);
    let ticket = state.ingest_queues.push(queued);
    let closed = || {
        IngestError::Store(StoreError::Busy(
            "the consolidation of this report failed; send it again".into(),
        ))
    };
    loop {
        // Either this report's answer comes (a task before took it into its group), or
        // the site's lock does: then take the reports waiting, as long as this one is
        // among them.
        let slot = tokio::select! {
            biased;
            result = &mut answer => return result.unwrap_or_else(|_| Err(closed())),
            slot = state.fleets.slot(&site_id).lock_owned() => slot,
        };
        let group = state.ingest_queues.take(&site_id, ticket);
        if group.is_empty() {
            // Taken by the task before, which answers it as soon as its commit is done (the
            // lock goes first).
            drop(slot);
            return answer.await.unwrap_or_else(|_| Err(closed()));
        }
        consolidate_group(state, &site_id, slot, group).await;
    }
}

/// Consolidates a group of one site's reports in one transaction, in order, and answers
/// each. A refusal (unknown UAV, conflicting replay) writes nothing and leaves the others
/// be; a store failure rolls the transaction back, and a group of several is then tried
/// again report by report, so that one report's failure fails no other.
async fn consolidate_group(
    state: &AppState,
    site_id: &str,
    slot: tokio::sync::OwnedMutexGuard<Option<crate::fleet::SiteFleet>>,
    group: Vec<queue::Queued>,
) {
    let n = group.len();
    let t_start = Instant::now();
    let answers = match SiteConsolidation::with_slot(state, site_id, slot).await {
        Ok(Some(mut site)) => {
            let mut answers = Vec::with_capacity(n);
            let mut failed = None;
            for q in &group {
                match consolidate_report(&mut site, &q.report, &q.raw, q.transport).await {
                    Err(IngestError::Store(e)) => {
                        failed = Some(e);
                        break;
                    }
                    answer => answers.push(answer),
                }
            }
            let failed = match failed {
                None => site.commit().await.err(),
                Some(e) => {
                    // Rolled back, and the site's slot let go (taken again below).
                    drop(site);
                    Some(e)
                }
            };
            match failed {
                None => answers,
                Some(e) if n == 1 => vec![Err(IngestError::Store(e))],
                Some(e) => {
                    tracing::warn!(error = %e, reports = n, "a group of reports failed; consolidating them one by one");
                    for q in group {
                        let slot = state.fleets.slot(site_id).lock_owned().await;
                        Box::pin(consolidate_group(state, site_id, slot, vec![q])).await;
                    }
                    return;
                }
            }
        }
        Ok(None) => group
            .iter()
            .map(|_| {
                Err(problem(
                    "/site_id",
                    ProblemKind::OutOfRange,
                    format!("unknown site {site_id:?}"),
                )
                .into())
            })
            .collect(),
        Err(e) => {
            // Each report gets the failure (the first as it came, the others as a retry).
            let again = e.to_string();
            std::iter::once(Err(IngestError::Store(e)))
                .chain((1..n).map(|_| Err(IngestError::Store(StoreError::Busy(again.clone())))))
                .collect()
        }
    };
    tracing::debug!(reports = n, t = ?t_start.elapsed(), "group committed");
    if answers.iter().any(|a| a.is_ok()) {
        state.metrics.ingest_group_reports.observe(n as f64);
    }
    for (q, answer) in group.into_iter().zip(answers) {
        q.answer(answer);
    }
}

/// One report of a group: the idempotency check, its consolidation and its report row, in
/// the group's transaction.
#[tracing::instrument(
    name = "consolidate_report",
    skip_all,
    fields(site = %report.site_id, uav = %report.uav, report_id = report.report_id.as_deref().unwrap_or(""), detections = report.detections.len())
)]
async fn consolidate_report(
    site: &mut SiteConsolidation,
    report: &Report,
    raw: &[u8],
    transport: Transport,
) -> Result<Accepted, IngestError> {
    let t_start = Instant::now();
    let report_id = report.effective_id();
    let digest = report.content_digest();
    let pre = site
        .tx()
        .precheck(&report.site_id, &report.uav, &report_id)
        .await?;
    if !pre.uav_registered {
        return Err(problem(
            "/uav",
            ProblemKind::OutOfRange,
            format!(
                "UAV {:?} is not registered on site {:?}",
                report.uav, report.site_id
            ),
        )
        .into());
    }
    if let Some((stored, result)) = pre.stored {
        if stored.as_slice() != digest.as_slice() {
            return Err(IngestError::Conflict {
                report_id,
                uav: report.uav.clone(),
            });
        }
        let mut result: IngestResult = serde_json::from_value(result).map_err(|e| {
            StoreError::Corrupt(format!(
                "the stored answer of report {report_id} does not read back: {e}"
            ))
        })?;
        result.status = ReportState::Duplicate;
        return Ok(Accepted {
            duplicate: true,
            result,
        });
    }
    let done = site.add_report(report, &report_id).await?;
    let result = result_of(report, &report_id, &done);
    let stored_result = serde_json::to_value(&result).expect("answers serialise");
    site.tx()
        .insert_report(&StoredReport {
            site_id: &report.site_id,
            uav_id: &report.uav,
            report_id: &report_id,
            body_sha256: &digest,
            raw,
            transport: transport.as_str(),
            flight_id: report.flight_id.as_deref(),
            inspection_id: report.inspection_id.as_deref(),
            ts_utc: report.ts_utc,
            detections: report.detections.len() as i32,
            consolidation_seq: done.consolidation_seq,
            result: &stored_result,
            bbox: report
                .detections
                .iter()
                .map(|d| d.centroid)
                .fold(None, |b, c| {
                    let [a, o, z, w] = b.unwrap_or([c.lat_deg, c.lon_deg, c.lat_deg, c.lon_deg]);
                    Some([
                        a.min(c.lat_deg),
                        o.min(c.lon_deg),
                        z.max(c.lat_deg),
                        w.max(c.lon_deg),
                    ])
                }),
        })
        .await?;
    // Where a report's time goes under its site's lock, for tuning (`pvfleet::ingest=debug`).
    tracing::debug!(
        t_written = ?t_start.elapsed(),
        touched = done.touched,
        "report written"
    );
    Ok(Accepted {
        duplicate: false,
        result,
    })
}
