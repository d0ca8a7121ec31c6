//! The one path every report takes, whatever its transport: validate, authorise, then in
//! one transaction under the site's lock: idempotency check, fleet consolidation, and the
//! writes of observations, defects, merges, the alarm journal and the report itself. The
//! caller acknowledges (HTTP answer, MQTT ack) only after this returns `Ok`.

use crate::auth::Principal;
use crate::fleet::consolidation::{ReportConsolidated, SiteConsolidation};
use crate::state::AppState;
use crate::store::StoredReport;
use crate::store::{SiteTx, Store, StoreError};
use pvfleet_core::fleet::AssignmentStatus;
use pvfleet_core::report::{parse_report, Problem, ProblemKind, Rejection, Report};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::time::Instant;
use tracing::Instrument;

/// How a report arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// `POST /api/v1/reports`.
    Http,
    /// The MQTT reports topic.
    Mqtt,
    /// The command line.
    Cli,
}

impl Transport {
    /// The name stored and used as a metrics label.
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Http => "http",
            Transport::Mqtt => "mqtt",
            Transport::Cli => "cli",
        }
    }
}

/// A report that is stored: just now, or earlier (a replay).
#[derive(Debug, Clone, PartialEq)]
pub struct Accepted {
    /// True when the report was already stored and nothing new was written.
    pub duplicate: bool,
    /// The answer both transports give.
    pub result: IngestResult,
}

/// Whether the answer is the report's first or a replay's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReportState {
    /// Stored just now (HTTP 201).
    Stored,
    /// Stored earlier; nothing new written (HTTP 200).
    Duplicate,
}

/// What happened to each detection of a stored report: the answer to `POST
/// /api/v1/reports` and the MQTT ack, stored with the report so a replay gets it again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct IngestResult {
    /// The report id (sent or derived).
    pub report_id: String,
    /// Site.
    pub site_id: String,
    /// UAV.
    pub uav: String,
    /// `stored` (201) or `duplicate` (200, a replay).
    pub status: ReportState,
    /// Its place in the site's consolidation order.
    pub consolidation_seq: i64,
    /// Per detection, in the report's order.
    pub detections: Vec<Assignment>,
    /// Defects this report merged.
    pub merges: Vec<DefectPair>,
    /// Defects split off an existing one by the statistical split (`from` keeps the rest,
    /// `into` is the part now a defect of its own; empty in answers stored before the
    /// split existed).
    #[serde(default)]
    pub splits: Vec<DefectPair>,
}

/// A detection's defect.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Assignment {
    /// The detection id.
    pub id: String,
    /// Its defect.
    pub defect_id: String,
    /// `new`, `joined` or `merged`.
    #[schema(value_type = String, example = "new")]
    pub assignment: AssignmentStatus,
}

/// Two defects: one became part of the other (a merge), or one was split off the other.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[schema(as = Merge)]
pub struct DefectPair {
    /// The absorbed defect (a merge) or the one that keeps the rest (a split).
    pub from: String,
    /// The survivor (a merge) or the part split off (a split).
    pub into: String,
}

impl IngestResult {
    /// The answer for a report just consolidated.
    fn of(report: &Report, report_id: &str, done: &ReportConsolidated) -> Self {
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
}

/// Why a report was not stored.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The report is invalid; it will never become valid.
    #[error(transparent)]
    Invalid(#[from] Rejection),
    /// The caller may not send this report.
    #[error("{0}")]
    Forbidden(String),
    /// The same report id was stored earlier with different content.
    #[error("report {report_id} of UAV {uav} was already stored with different content")]
    Conflict {
        /// The report id.
        report_id: String,
        /// The UAV.
        uav: String,
    },
    /// The database failed; the report may be sent again.
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl IngestError {
    /// The metrics reason of a refusal.
    pub fn reason(&self) -> &'static str {
        match self {
            IngestError::Invalid(r) => r.primary_kind().as_str(),
            IngestError::Forbidden(_) => "forbidden",
            IngestError::Conflict { .. } => "conflict",
            IngestError::Store(_) => "store",
        }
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
        async move { consolidate_report(&task_state, report, &raw, transport).await }
            .in_current_span(),
    )
    .await
    .map_err(|e| {
        IngestError::Store(StoreError::Busy(format!(
            "the consolidation of this report failed: {e}"
        )))
    })?
}

/// Validated and authorised: the report's consolidation and writes, under the site's lock.
#[tracing::instrument(
    name = "consolidate_report",
    skip_all,
    fields(site = %report.site_id, uav = %report.uav, report_id = report.report_id.as_deref().unwrap_or(""), detections = report.detections.len())
)]
async fn consolidate_report(
    state: &AppState,
    report: Report,
    raw: &[u8],
    transport: Transport,
) -> Result<Accepted, IngestError> {
    let t_start = Instant::now();
    let Some(mut site) = SiteConsolidation::open(state, &report.site_id).await? else {
        return Err(problem(
            "/site_id",
            ProblemKind::OutOfRange,
            format!("unknown site {:?}", report.site_id),
        )
        .into());
    };
    let t_locked = t_start.elapsed();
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
    let done = site.add_report(&report, &report_id).await?;
    let result = IngestResult::of(&report, &report_id, &done);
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
    let t_written = t_start.elapsed();
    site.commit().await?;
    // Where a report's time goes under its site's lock, for tuning (`pvfleet::ingest=debug`).
    tracing::debug!(
        ?t_locked,
        ?t_written,
        t_committed = ?t_start.elapsed(),
        touched = done.touched,
        "report committed"
    );
    Ok(Accepted {
        duplicate: false,
        result,
    })
}
