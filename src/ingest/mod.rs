//! The one path every report takes, whatever its transport: validate, authorise, then in
//! one transaction under the site's lock: idempotency check, fleet consolidation, and the
//! writes of observations, defects, merges, the alarm journal and the report itself. The
//! caller acknowledges (HTTP answer, MQTT ack) only after this returns `Ok`.

use crate::auth::Principal;
use crate::fleet::catch_up;
use crate::state::AppState;
use crate::store::reports::{self, CoverageRow, NewObservation, StoredReport};
use crate::store::{AnyTx, SiteTx, Store, StoreError};
use pvfleet_core::alarm::{alarm_event, Before};
use pvfleet_core::evidence::EvidenceState;
use pvfleet_core::fleet::{AssignmentStatus, ObservationKey};
use pvfleet_core::merge::{DefectAccumulator, DefectSummary, Observation};
use pvfleet_core::report::{parse_report, Problem, ProblemKind, Rejection, Report};
use serde_json::{json, Value};
use std::collections::{HashMap, HashSet};
use std::time::Instant;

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
    /// The answer: per detection, its defect and whether that defect is new, joined or
    /// merged.
    pub result: Value,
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
            let n = a.result["detections"].as_array().map_or(0, Vec::len) as u64;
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
    tokio::spawn(async move { consolidate_report(&task_state, report, &raw, transport).await })
        .await
        .map_err(|e| {
            IngestError::Store(StoreError::Busy(format!(
                "the consolidation of this report failed: {e}"
            )))
        })?
}

/// Validated and authorised: the report's consolidation and writes, under the site's lock.
async fn consolidate_report(
    state: &AppState,
    report: Report,
    raw: &[u8],
    transport: Transport,
) -> Result<Accepted, IngestError> {
    let t_start = Instant::now();
    let slot = state.fleets.slot(&report.site_id);
    let mut fleet_slot = slot.lock().await;
    let t_slot = t_start.elapsed();
    let mut tx = state.store.begin().await?;
    let Some(site) = tx.lock_site(&report.site_id).await? else {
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
    let pre = tx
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
    if let Some((stored, mut result)) = pre.stored {
        if stored.as_slice() != digest.as_slice() {
            return Err(IngestError::Conflict {
                report_id,
                uav: report.uav.clone(),
            });
        }
        result["status"] = json!("duplicate");
        return Ok(Accepted {
            duplicate: true,
            result,
        });
    }
    // The slot holds committed state only: the clustering is taken out while this report
    // works on it and goes back after the commit. Whatever ends this early (an error, a
    // rollback, a panic, a drop) leaves the slot empty, and the next report rebuilds it
    // from the database.
    let mut fleet = fleet_slot.take();
    catch_up(&mut tx, &report.site_id, &site, &mut fleet).await?;
    let result = consolidate_and_write(
        state, &mut tx, &report, &report_id, &digest, raw, transport, &site, &mut fleet,
    )
    .await?;
    let t_written = t_start.elapsed();
    tx.commit().await?;
    // Where a report's time goes under its site's lock, for tuning (`pvfleet::ingest=debug`).
    tracing::debug!(
        ?t_slot,
        ?t_locked,
        ?t_written,
        t_committed = ?t_start.elapsed(),
        "report committed"
    );
    if let Some(f) = fleet.as_mut() {
        f.seq = site.consolidation_seq + 1;
    }
    *fleet_slot = fleet;
    Ok(Accepted {
        duplicate: false,
        result,
    })
}

/// A touched defect's new summary and accumulator, and its summary before the report
/// (`None` when it is new or was rebuilt from its sightings).
type Touched = (DefectSummary, DefectAccumulator, Option<DefectSummary>);

/// The new summaries (with accumulators) of the defects an insert touched.
async fn updated_summaries(
    tx: &mut AnyTx,
    site_id: &str,
    outcome: &pvfleet_core::fleet::InsertOutcome,
    rows: &[NewObservation],
) -> Result<Vec<Touched>, StoreError> {
    // A defect that lost or gained existing sightings (a border move, a split), or lives
    // again after a merge (its stored accumulator is stale), is summarised from its rows.
    let moved: HashSet<&str> = outcome
        .moves
        .iter()
        .flat_map(|m| [m.from.as_str(), m.into.as_str()])
        .chain(outcome.revived.iter().map(String::as_str))
        .collect();
    let mut wanted: Vec<String> = outcome.touched.clone();
    wanted.extend(outcome.merges.iter().map(|m| m.from.clone()));
    let mut stored = tx.accumulators(site_id, &wanted).await?;
    let created: HashSet<&str> = outcome
        .assignments
        .iter()
        .filter(|a| a.status == AssignmentStatus::New)
        .map(|a| a.defect_id.as_str())
        .collect();
    let mut added: HashMap<&str, Vec<&Observation>> = HashMap::new();
    for r in rows {
        added
            .entry(r.defect_id.as_str())
            .or_default()
            .push(&r.observation);
    }
    let mut out = Vec::with_capacity(outcome.touched.len());
    let mut recompute = Vec::new();
    'defects: for id in &outcome.touched {
        if moved.contains(id.as_str()) {
            recompute.push(id.clone());
            continue;
        }
        let mut before = None;
        let mut acc = if created.contains(id.as_str()) {
            None
        } else {
            match stored.remove(id) {
                Some(a) => {
                    before = Some(a.summary(id));
                    Some(a)
                }
                None => {
                    recompute.push(id.clone());
                    continue;
                }
            }
        };
        for m in outcome.merges.iter().filter(|m| &m.into == id) {
            match (acc.as_mut(), stored.get(&m.from)) {
                (Some(a), Some(f)) => a.merge(f),
                _ => {
                    recompute.push(id.clone());
                    continue 'defects;
                }
            }
        }
        for o in added.get(id.as_str()).into_iter().flatten() {
            match acc.as_mut() {
                Some(a) => a.add(o),
                None => acc = Some(DefectAccumulator::new(o)),
            }
        }
        let acc = acc.expect("a touched defect has sightings");
        out.push((acc.summary(id), acc, before));
    }
    out.extend(
        crate::store::summarise_defects(tx, site_id, &recompute)
            .await?
            .into_iter()
            .map(|(s, a)| (s, a, None)),
    );
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
async fn consolidate_and_write(
    state: &AppState,
    tx: &mut AnyTx,
    report: &Report,
    report_id: &str,
    digest: &[u8; 32],
    raw: &[u8],
    transport: Transport,
    site: &reports::LockedSite,
    fleet_slot: &mut Option<crate::fleet::SiteFleet>,
) -> Result<Value, StoreError> {
    let fleet = fleet_slot.as_mut().expect("caught up");
    let consolidation_seq = site.consolidation_seq + 1;
    let observations: Vec<Observation> = pvfleet_core::observations(std::slice::from_ref(report));
    let base = fleet.clustering.len() as i64;
    // Snap each sighting to the module it lies on, when the site has a layout.
    let modules: Vec<Option<i32>> = observations
        .iter()
        .map(|o| {
            fleet
                .layout
                .as_ref()
                .and_then(|l| l.locate(o.centroid))
                .map(|m| m as i32)
        })
        .collect();
    // The position error each detection stated (observations are in detection order).
    let sigmas: Vec<Option<f64>> = report.detections.iter().map(|d| d.pos_sigma_m).collect();
    let batch: Vec<_> = observations
        .iter()
        .zip(&modules)
        .zip(&sigmas)
        .map(|((o, m), sigma)| {
            fleet.sighting(
                ObservationKey {
                    captured: o.captured,
                    uav: o.uav.clone(),
                    report_key: o.report_key.clone(),
                    detection_id: o.detection_id.clone(),
                },
                o.centroid,
                *m,
                *sigma,
            )
        })
        .collect();
    let t = Instant::now();
    let outcome = fleet.clustering.insert_sightings(&batch);
    state
        .metrics
        .consolidation_seconds
        .observe(t.elapsed().as_secs_f64());

    let rows: Vec<NewObservation> = observations
        .into_iter()
        .zip(&outcome.assignments)
        .zip(&modules)
        .zip(&sigmas)
        .enumerate()
        .map(|(i, (((observation, a), m), sigma))| NewObservation {
            obs_seq: base + i as i64,
            observation,
            report_id: report_id.to_string(),
            defect_id: a.defect_id.clone(),
            module_idx: *m,
            pos_sigma_m: *sigma,
        })
        .collect();
    let t_consolidated = t.elapsed();
    let t = Instant::now();
    tx.insert_observations(&report.site_id, consolidation_seq, &rows)
        .await?;
    let t_observations = t.elapsed();
    let t = Instant::now();
    let merges: Vec<(String, String)> = outcome
        .merges
        .iter()
        .map(|m| (m.from.clone(), m.into.clone()))
        .collect();
    tx.record_merges(
        &report.site_id,
        &merges,
        "an observation of this report bridged both defects",
        Some(report_id),
    )
    .await?;
    let moves: Vec<(i64, String)> = outcome
        .moves
        .iter()
        .map(|mv| (mv.observation as i64, mv.into.clone()))
        .collect();
    tx.move_observations(&report.site_id, &moves).await?;
    let t_merges = t.elapsed();
    // Update the summary of every defect whose membership changed: from its stored
    // accumulator plus what this report added (cost proportional to the report), or from all
    // its observations when it lost one (a border move) or has no accumulator yet.
    let t = Instant::now();
    let mut touched = updated_summaries(tx, &report.site_id, &outcome, &rows).await?;
    for (now, _, before) in &mut touched {
        now.grade(&site.severity);
        if let Some(b) = before {
            b.grade(&site.severity);
        }
    }
    let t_summaries = t.elapsed();
    let t = Instant::now();
    let rows_out: Vec<_> = touched.iter().map(|(s, a, _)| (s, a)).collect();
    tx.upsert_defects(&report.site_id, &rows_out).await?;
    let t_defects = t.elapsed();

    // Evidence: where this report looked, and what that says of the defects it touched and
    // of those it looked at without seeing them.
    let t = Instant::now();
    let coverage = CoverageRow::of_report(report, consolidation_seq);
    tx.insert_coverage(&report.site_id, &coverage).await?;
    for row in &coverage {
        fleet.coverage.add(row);
    }
    let evidence =
        crate::fleet::evidence::refresh(tx, &report.site_id, &fleet.coverage, &rows_out, &coverage)
            .await?;
    let t_evidence = t.elapsed();

    // New to the list: created by this report, split off an existing defect, or a merged
    // defect that is one of its own again.
    let split_from: HashMap<&str, &str> = outcome
        .splits
        .iter()
        .map(|x| (x.into.as_str(), x.from.as_str()))
        .collect();
    let created: HashSet<&str> = outcome
        .assignments
        .iter()
        .filter(|a| a.status == AssignmentStatus::New)
        .map(|a| a.defect_id.as_str())
        .chain(split_from.keys().copied())
        .chain(outcome.revived.iter().map(String::as_str))
        .collect();
    let mut events: Vec<(&str, String, Value)> = Vec::new();
    for m in &outcome.merges {
        events.push((
            "merged",
            m.from.clone(),
            json!({"from": m.from, "into": m.into, "report_id": report_id}),
        ));
    }
    // A resolved defect seen again reopens: the fault is back (or the repair did not hold).
    let t = Instant::now();
    let touched_ids: Vec<&str> = touched.iter().map(|(s, _, _)| s.id.as_str()).collect();
    let reopened: HashSet<String> = tx
        .reopen_resolved(&report.site_id, &touched_ids, report_id)
        .await?
        .into_iter()
        .collect();
    let t_reopen = t.elapsed();
    let t = Instant::now();
    for (s, _, before) in &touched {
        if reopened.contains(&s.id) {
            events.push((
                "raised",
                s.id.clone(),
                json!({"class": s.class.name(), "coa": s.coa.number(), "severity": s.coa.severity(),
                       "temp_peak_c": s.temp_peak_c, "observations": s.observation_count, "report_id": report_id,
                       "reopened": true}),
            ));
            continue;
        }
        let before = match before {
            Some(b) => Before::Known(b),
            None if created.contains(s.id.as_str()) => Before::New,
            None => Before::Unknown,
        };
        // A transient defect (glare, a shadow) never alarms.
        if evidence.states.get(&s.id) == Some(&EvidenceState::Transient) {
            continue;
        }
        if let Some(event) = alarm_event(before, s) {
            let mut payload = json!({"class": s.class.name(), "coa": s.coa.number(), "severity": s.coa.severity(),
                       "temp_peak_c": s.temp_peak_c, "observations": s.observation_count, "report_id": report_id});
            if let Some(from) = split_from.get(s.id.as_str()) {
                payload["split_from"] = json!(from);
            }
            events.push((event.name(), s.id.clone(), payload));
        }
    }
    // Evidence changes the SCADA side acts on: a transient clears its alarm, a transient
    // seen again raises one, and a confirmation updates it.
    let by_id: HashMap<&str, &DefectSummary> =
        touched.iter().map(|(s, _, _)| (s.id.as_str(), s)).collect();
    for (id, from, to, p_real) in &evidence.changes {
        let event = match (from, to) {
            (_, EvidenceState::Transient) if !created.contains(id.as_str()) => "cleared",
            (EvidenceState::Transient, _) => "raised",
            (_, EvidenceState::Confirmed) => "updated",
            _ => continue,
        };
        let mut payload = json!({"evidence": to.name(), "evidence_was": from.name(),
                                 "p_real": p_real, "report_id": report_id});
        if let Some(s) = by_id.get(id.as_str()) {
            payload["class"] = json!(s.class.name());
            payload["coa"] = json!(s.coa.number());
            payload["severity"] = json!(s.coa.severity());
        }
        events.push((event, id.clone(), payload));
    }
    tx.journal(&report.site_id, &events).await?;
    let t_journal = t.elapsed();
    let t = Instant::now();

    let detections: Vec<Value> = report
        .detections
        .iter()
        .zip(&outcome.assignments)
        .map(|(d, a)| json!({"id": d.id, "defect_id": a.defect_id, "assignment": a.status}))
        .collect();
    let merges: Vec<Value> = outcome
        .merges
        .iter()
        .map(|m| json!({"from": m.from, "into": m.into}))
        .collect();
    let result = json!({
        "report_id": report_id,
        "site_id": report.site_id,
        "uav": report.uav,
        "status": "stored",
        "consolidation_seq": consolidation_seq,
        "detections": detections,
        "merges": merges,
        "splits": outcome
            .splits
            .iter()
            .map(|x| json!({"from": x.from, "into": x.into}))
            .collect::<Vec<_>>(),
    });
    tx.insert_report(&StoredReport {
        site_id: &report.site_id,
        uav_id: &report.uav,
        report_id,
        body_sha256: digest,
        raw,
        transport: transport.as_str(),
        flight_id: report.flight_id.as_deref(),
        ts_utc: report.ts_utc,
        detections: report.detections.len() as i32,
        consolidation_seq,
        result: &result,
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
    let t_report = t.elapsed();
    // Where a report's time goes, for tuning (`pvfleet::ingest=debug`).
    tracing::debug!(
        detections = rows.len(),
        touched = touched.len(),
        merges = outcome.merges.len(),
        ?t_consolidated,
        ?t_observations,
        ?t_merges,
        moves = moves.len(),
        ?t_summaries,
        ?t_reopen,
        ?t_defects,
        ?t_evidence,
        ?t_journal,
        ?t_report,
        "report written"
    );
    Ok(result)
}
