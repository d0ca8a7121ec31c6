//! One site's consolidation, as one value: the site's slot and row lock, the transaction,
//! the clustering caught up to the committed state, and the journal events it gathers.
//!
//! Every path that changes a site's defects goes through a [`SiteConsolidation`]: ingest
//! ([`SiteConsolidation::add_report`]), `pvfleet recluster` and layout imports
//! ([`crate::recluster`], [`crate::layout`]) and severity changes ([`crate::severity`]).
//! (The id upgrade of [`super::upgrade`] runs in `migrate`, before any replica holds
//! state, on the store alone.) Its state follows the transaction: the clustering is taken out of
//! the slot when the consolidation opens and goes back only after [`SiteConsolidation::commit`];
//! a consolidation dropped before (an error, a cancelled request, a panic) leaves the slot
//! empty, and the next one rebuilds it from the database.

use super::{catch_up, SiteFleet};
use crate::state::AppState;
use crate::store::{summarise_defects, AnyTx, SiteTx, Store, StoreError};
use crate::store::{CoverageRow, LockedSite, NewObservation};
use pvfleet_core::alarm::{alarm_event, Before};
use pvfleet_core::evidence::EvidenceState;
use pvfleet_core::fleet::{AssignmentStatus, InsertOutcome, ObservationKey};
use pvfleet_core::journal::{EventDetail, Grade, JournalEvent, JournalKind};
use pvfleet_core::merge::{DefectAccumulator, DefectSummary, Observation};
use pvfleet_core::report::Report;
use std::collections::{HashMap, HashSet};
use std::time::Instant;
use tokio::sync::OwnedMutexGuard;

/// A site locked for consolidation (see the module header).
pub struct SiteConsolidation {
    state: AppState,
    site_id: String,
    site: LockedSite,
    tx: AnyTx,
    slot: OwnedMutexGuard<Option<SiteFleet>>,
    /// The clustering, once taken out of the slot (`taken`): a consolidation that never
    /// needed it (a duplicate report) leaves the slot as it was.
    fleet: Option<SiteFleet>,
    taken: bool,
    /// Reports consolidated by this value (each takes the next `consolidation_seq`).
    reports_added: i64,
    journal: Vec<JournalEvent>,
}

/// What consolidating one report did.
#[derive(Debug, Clone)]
pub struct ReportConsolidated {
    /// Its place in the site's consolidation order.
    pub consolidation_seq: i64,
    /// The clustering's outcome: each detection's defect, merges, splits.
    pub outcome: InsertOutcome,
    /// Defects whose summaries changed.
    pub touched: usize,
}

impl SiteConsolidation {
    /// Takes the site's slot (this replica's state) and then its row lock in a new
    /// transaction; `None` when the site does not exist.
    pub async fn open(state: &AppState, site_id: &str) -> Result<Option<Self>, StoreError> {
        let slot = state.fleets.slot(site_id).lock_owned().await;
        Self::with_slot(state, site_id, slot).await
    }

    /// As [`open`](Self::open), discarding this replica's state first: for a change that
    /// re-derives the site (a recluster, a layout import, an id upgrade).
    pub async fn open_rebuilding(
        state: &AppState,
        site_id: &str,
    ) -> Result<Option<Self>, StoreError> {
        let mut slot = state.fleets.slot(site_id).lock_owned().await;
        *slot = None;
        Self::with_slot(state, site_id, slot).await
    }

    /// As [`open`](Self::open), with the site's slot already taken (a group of reports
    /// waiting for it, [`crate::ingest`]).
    pub async fn with_slot(
        state: &AppState,
        site_id: &str,
        slot: OwnedMutexGuard<Option<SiteFleet>>,
    ) -> Result<Option<Self>, StoreError> {
        let mut tx = state.store.begin().await?;
        let Some(site) = tx.lock_site(site_id).await? else {
            return Ok(None);
        };
        Ok(Some(SiteConsolidation {
            state: state.clone(),
            site_id: site_id.to_string(),
            site,
            tx,
            slot,
            fleet: None,
            taken: false,
            reports_added: 0,
            journal: Vec::new(),
        }))
    }

    /// The site's settings and counters as locked.
    pub fn site(&self) -> &LockedSite {
        &self.site
    }

    /// The site's settings, to change for this transaction (a recluster's new settings).
    pub fn site_mut(&mut self) -> &mut LockedSite {
        &mut self.site
    }

    /// The site's id.
    pub fn site_id(&self) -> &str {
        &self.site_id
    }

    /// The transaction, for the writes that are not consolidation's own (the report row, a
    /// layout, settings).
    pub fn tx(&mut self) -> &mut AnyTx {
        &mut self.tx
    }

    /// Queues journal events, written with the commit.
    pub fn journal(&mut self, events: impl IntoIterator<Item = JournalEvent>) {
        self.journal.extend(events);
    }

    /// Takes the clustering out of the slot (once): from here on the slot is empty until
    /// the commit, so whatever ends this consolidation early leaves no half-applied state.
    fn take_fleet(&mut self) {
        if !self.taken {
            self.fleet = self.slot.take();
            self.taken = true;
        }
    }

    /// Writes the queued journal events and commits; the clustering then goes back into the
    /// slot, as far into the site's order as this transaction went.
    #[tracing::instrument(name = "commit", skip_all, fields(site = %self.site_id))]
    pub async fn commit(mut self) -> Result<(), StoreError> {
        if !self.journal.is_empty() {
            self.tx.journal(&self.site_id, &self.journal).await?;
        }
        self.tx.commit().await?;
        if self.taken {
            if let Some(f) = self.fleet.as_mut() {
                f.seq = self.site.consolidation_seq + self.reports_added;
            }
            let mut fleet = self.fleet.take();
            let dropped = self.state.fleets.after_commit(&self.site_id, &mut fleet);
            self.state.metrics.working_set_drops.inc_by(dropped);
            *self.slot = fleet;
        }
        Ok(())
    }

    /// Consolidates one validated, authorised report that is not stored yet: clusters its
    /// sightings, writes observations, merges, moves, the touched defects' summaries and
    /// grades, coverage and evidence, reopens resolved defects seen again, and queues the
    /// journal events. The report row itself is the caller's.
    #[tracing::instrument(name = "add_report", skip_all)]
    pub async fn add_report(
        &mut self,
        report: &Report,
        report_id: &str,
    ) -> Result<ReportConsolidated, StoreError> {
        self.take_fleet();
        // Reports consolidated earlier in this transaction are in the clustering already.
        if self.reports_added == 0 {
            catch_up(&mut self.tx, &self.site_id, &self.site, &mut self.fleet).await?;
        }
        let fleet = self.fleet.as_mut().expect("caught up");
        let tx = &mut self.tx;
        let site_id = self.site_id.as_str();
        let consolidation_seq = self.site.consolidation_seq + self.reports_added + 1;
        let observations: Vec<Observation> =
            pvfleet_core::observations(std::slice::from_ref(report));
        // The next sightings' places in the site's order.
        let base = fleet.observations;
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
        // The components the report reaches, read from the store where not held.
        let t = Instant::now();
        let read = fleet.load_reach(tx, site_id, &self.site, &batch).await?;
        let t_read = t.elapsed();
        self.state.metrics.working_set_reads.inc_by(read as u64);
        let t = Instant::now();
        let local_base = fleet.clustering.len() as u32;
        let outcome = fleet
            .clustering
            .insert_report(&batch, consolidation_seq as u64);
        for k in 0..batch.len() as i64 {
            fleet.obs_seq.push(base + k);
        }
        // The host each absorbed sighting follows (hosts are earlier, indexed sightings).
        let hosts: Vec<Option<i64>> = (0..batch.len() as u32)
            .map(|k| {
                let host = fleet.clustering.host_of(local_base + k)?;
                Some(fleet.obs_seq[host as usize])
            })
            .collect();
        fleet.observations += batch.len() as i64;
        let joined = outcome
            .assignments
            .iter()
            .filter(|a| {
                a.status != AssignmentStatus::New && fleet.read_defects.contains(&a.defect_id)
            })
            .count();
        fleet.note_report(joined, batch.len());
        self.state
            .metrics
            .consolidation_seconds
            .observe(t.elapsed().as_secs_f64());
        let t_consolidated = t.elapsed();

        let rows: Vec<NewObservation> = observations
            .into_iter()
            .zip(&outcome.assignments)
            .zip(&modules)
            .zip(&sigmas)
            .zip(&hosts)
            .enumerate()
            .map(
                |(i, ((((observation, a), m), sigma), host))| NewObservation {
                    obs_seq: base + i as i64,
                    observation,
                    report_id: report_id.to_string(),
                    defect_id: a.defect_id.clone(),
                    module_idx: *m,
                    pos_sigma_m: *sigma,
                    host_seq: *host,
                },
            )
            .collect();
        let t = Instant::now();
        tx.insert_observations(site_id, consolidation_seq, &rows)
            .await?;
        let merges: Vec<(String, String)> = outcome
            .merges
            .iter()
            .map(|m| (m.from.clone(), m.into.clone()))
            .collect();
        tx.record_merges(
            site_id,
            &merges,
            "an observation of this report bridged both defects",
            Some(report_id),
        )
        .await?;
        let moves: Vec<(i64, String)> = outcome
            .moves
            .iter()
            .map(|mv| (fleet.obs_seq[mv.observation as usize], mv.into.clone()))
            .collect();
        tx.move_observations(site_id, &moves).await?;
        // Absorbed sightings this working set never read follow their hosts in the store.
        tx.move_hosted(site_id, &moves).await?;
        let t_observations = t.elapsed();
        // Update the summary of every defect whose membership changed: from its stored
        // accumulator plus what this report added (cost proportional to the report), or from
        // all its observations when it lost one (a border move) or has no accumulator yet.
        let t = Instant::now();
        let mut touched = updated_summaries(tx, site_id, &outcome, &rows).await?;
        let t_summaries = t.elapsed();
        for (now, _, before) in &mut touched {
            now.grade(&self.site.severity);
            if let Some(b) = before {
                b.grade(&self.site.severity);
            }
        }
        let rows_out: Vec<_> = touched.iter().map(|(s, a, _)| (s, a)).collect();
        // Capture validity: this report's measured conditions into its flight's grade
        // first, then each touched defect the best of its flights.
        let regraded_flight = super::capture::fold_report(tx, site_id, &self.site, report).await?;
        let marks =
            super::capture::defect_marks(tx, site_id, &rows_out, fleet.layout.as_deref()).await?;
        let t_marks = t.elapsed();
        // Evidence: where this report looked, and what that says of the defects it touched
        // (written with their summaries, one write a row) and of those it looked at without
        // seeing them.
        let t_evidence_start = Instant::now();
        let coverage = CoverageRow::of_report(report, consolidation_seq);
        tx.insert_coverage(site_id, &coverage).await?;
        for row in &coverage {
            fleet.coverage.add(row);
        }
        let known =
            super::evidence::assess_known(tx, site_id, &mut fleet.coverage, &rows_out).await?;
        let mut t_evidence = t_evidence_start.elapsed();
        let t = Instant::now();
        tx.upsert_defects(site_id, &rows_out, &marks, &known.rows)
            .await?;
        let t_upserted = t.elapsed();
        if let Some(flight) = regraded_flight {
            // The flight's grade changed: the defects it saw before this report too.
            super::capture::regrade_defects_of(tx, site_id, &[flight]).await?;
        }
        let t_defects = t.elapsed();
        let t = Instant::now();
        let evidence =
            super::evidence::assess_covered(tx, site_id, &mut fleet.coverage, known, &coverage)
                .await?;
        t_evidence += t.elapsed();

        // A resolved defect seen again reopens: the fault is back (or the repair did not
        // hold).
        let t = Instant::now();
        let touched_ids: Vec<&str> = touched.iter().map(|(s, _, _)| s.id.as_str()).collect();
        let reopened: HashSet<String> = tx
            .reopen_resolved(site_id, &touched_ids, report_id)
            .await?
            .into_iter()
            .collect();
        let events = report_events(&outcome, &touched, &reopened, &evidence, report_id);
        self.journal.extend(events);
        let t_journal = t.elapsed();
        self.reports_added += 1;
        // Where a report's time goes, for tuning (`pvfleet::fleet=debug`).
        tracing::debug!(
            detections = rows.len(),
            touched = touched.len(),
            merges = outcome.merges.len(),
            moves = moves.len(),
            read,
            ?t_read,
            ?t_consolidated,
            ?t_observations,
            ?t_defects,
            ?t_summaries,
            ?t_marks,
            ?t_upserted,
            ?t_evidence,
            ?t_journal,
            "report consolidated"
        );
        Ok(ReportConsolidated {
            consolidation_seq,
            touched: touched.len(),
            outcome,
        })
    }
}

/// A touched defect's new summary and accumulator, and its summary before the report
/// (`None` when it is new or was rebuilt from its sightings).
type Touched = (DefectSummary, DefectAccumulator, Option<DefectSummary>);

/// The journal events one report is worth: merges, alarms of the defects it touched (new,
/// split off, reopened, worse), and the evidence changes SCADA acts on.
fn report_events(
    outcome: &InsertOutcome,
    touched: &[Touched],
    reopened: &HashSet<String>,
    evidence: &super::evidence::Refreshed,
    report_id: &str,
) -> Vec<JournalEvent> {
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
    let mut events: Vec<JournalEvent> = outcome
        .merges
        .iter()
        .map(|m| JournalEvent::merged(&m.from, &m.into, Some(report_id), None))
        .collect();
    for (s, _, before) in touched {
        let sighting = |split_from: Option<&str>, reopened: bool| EventDetail::Sighting {
            grade: Grade::of(s),
            observations: s.observation_count,
            report_id: report_id.to_string(),
            split_from: split_from.map(String::from),
            reopened,
        };
        if reopened.contains(&s.id) {
            events.push(JournalEvent {
                kind: JournalKind::Raised,
                defect_id: s.id.clone(),
                detail: sighting(None, true),
            });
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
            events.push(JournalEvent {
                kind: event.into(),
                defect_id: s.id.clone(),
                detail: sighting(split_from.get(s.id.as_str()).copied(), false),
            });
        }
    }
    // Evidence changes the SCADA side acts on: a transient clears its alarm, a transient
    // seen again raises one, and a confirmation updates it.
    let by_id: HashMap<&str, &DefectSummary> =
        touched.iter().map(|(s, _, _)| (s.id.as_str(), s)).collect();
    for (id, from, to, p_real) in &evidence.changes {
        let kind = match (from, to) {
            (_, EvidenceState::Transient) if !created.contains(id.as_str()) => JournalKind::Cleared,
            (EvidenceState::Transient, _) => JournalKind::Raised,
            (_, EvidenceState::Confirmed) => JournalKind::Updated,
            _ => continue,
        };
        events.push(JournalEvent::evidence(
            kind,
            id,
            (*from, *to),
            *p_real,
            report_id,
            by_id.get(id.as_str()).map(|s| Grade::of(s)),
        ));
    }
    events
}

/// The new summaries (with accumulators) of the defects an insert touched.
async fn updated_summaries(
    tx: &mut AnyTx,
    site_id: &str,
    outcome: &InsertOutcome,
    rows: &[NewObservation],
) -> Result<Vec<Touched>, StoreError> {
    let mut stored = tx
        .accumulators(site_id, &accumulators_wanted(outcome))
        .await?;
    let mut added: HashMap<&str, Vec<&Observation>> = HashMap::new();
    for r in rows {
        added
            .entry(r.defect_id.as_str())
            .or_default()
            .push(&r.observation);
    }
    let (mut out, recompute) = accumulate(outcome, &added, &mut stored);
    let rebuilt = summarise_defects(tx, site_id, &recompute).await?;
    tracing::debug!(
        accumulated = out.len(),
        rebuilt = rebuilt.len(),
        sightings_read = rebuilt
            .iter()
            .map(|(s, _)| s.observation_count)
            .sum::<u32>(),
        "touched defects summarised"
    );
    out.extend(rebuilt.into_iter().map(|(s, a)| (s, a, None)));
    Ok(out)
}

/// The stored accumulators [`accumulate`] reads: the touched defects' and those merged into
/// them.
fn accumulators_wanted(outcome: &InsertOutcome) -> Vec<String> {
    let mut wanted: Vec<String> = outcome.touched.clone();
    wanted.extend(outcome.merges.iter().map(|m| m.from.clone()));
    wanted
}

/// Applies one insert to the touched defects' stored accumulators (taken out of `stored`):
/// each new summary is its stored accumulator, plus those of the defects merged into it,
/// plus the report's sightings it gained (`added`, by defect). Returns those, and the ids
/// that must be summarised from their rows instead: a defect that gained or lost existing
/// sightings (a border move, a split), that absorbed a defect which lost some of its
/// sightings elsewhere in the same insert (that defect's accumulator still holds them), that
/// lives again after a merge (its stored accumulator is stale), or that has none stored.
fn accumulate(
    outcome: &InsertOutcome,
    added: &HashMap<&str, Vec<&Observation>>,
    stored: &mut HashMap<String, DefectAccumulator>,
) -> (Vec<Touched>, Vec<String>) {
    let moved: HashSet<&str> = outcome
        .moves
        .iter()
        .flat_map(|m| [m.from.as_str(), m.into.as_str()])
        .chain(outcome.revived.iter().map(String::as_str))
        .collect();
    let created: HashSet<&str> = outcome
        .assignments
        .iter()
        .filter(|a| a.status == AssignmentStatus::New)
        .map(|a| a.defect_id.as_str())
        .collect();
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
            if moved.contains(m.from.as_str()) {
                recompute.push(id.clone());
                continue 'defects;
            }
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
    (out, recompute)
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvfleet_core::dbscan::DbscanParams;
    use pvfleet_core::fleet::{FleetClustering, Sighting, NO_GROUP};
    use pvfleet_core::geodesy::{LatLon, LocalFrame};
    use pvfleet_core::rng::Rng;
    use pvfleet_core::split::SplitParams;
    use pvfleet_core::taxonomy::DefectClass;

    /// Reports over a row of neighbouring defects (0.5–1.5 m apart: DBSCAN chains them,
    /// the split separates them), each flight seeing some of them once, in a random order.
    fn flights(rng: &mut Rng) -> Vec<Vec<Observation>> {
        let frame = LocalFrame::new(LatLon::new(48.0, 11.0));
        let mut x = 0.0;
        let truth: Vec<(f64, f64)> = (0..rng.below(6) + 3)
            .map(|_| {
                x += rng.range((0.5, 1.5));
                (x, rng.range((-0.3, 0.3)))
            })
            .collect();
        let t0 = chrono::DateTime::parse_from_rfc3339("2026-06-01T10:00:00Z")
            .unwrap()
            .with_timezone(&chrono::Utc);
        (0..rng.below(20) + 10)
            .map(|f| {
                let uav = format!("U{}", f % 3);
                truth
                    .iter()
                    .enumerate()
                    .filter_map(|(d, &(x, y))| {
                        if !rng.chance(0.6) {
                            return None;
                        }
                        let at = frame.to_geo((x + 0.15 * rng.gauss(), y + 0.15 * rng.gauss()));
                        Some(Observation {
                            site_id: "S".into(),
                            report_key: format!("r{f}"),
                            detection_id: format!("d{d}"),
                            uav: uav.clone(),
                            flight_id: Some(format!("f{f}")),
                            class: DefectClass::HotspotSingle,
                            label: "hotspot".into(),
                            conf: 0.9,
                            temp_c: None,
                            delta_t_k: Some(10.0),
                            centroid: at,
                            ring: vec![at],
                            captured: t0 + chrono::Duration::minutes(f as i64),
                            media: None,
                            frames: None,
                        })
                    })
                    .collect()
            })
            .filter(|r: &Vec<Observation>| !r.is_empty())
            .collect()
    }

    /// Bug: a defect absorbed in the same insert in which some of its sightings moved to
    /// a third defect handed its whole stored accumulator to its survivor, which then
    /// counted those sightings twice (a live defect with one sighting too many).
    #[test]
    fn accumulators_follow_membership_in_any_report_order() {
        let mut recomputed = 0;
        for seed in 0..60u64 {
            let mut rng = Rng(seed);
            let mut reports = flights(&mut rng);
            // Any order: the order concurrent replicas happen to consolidate in.
            for i in (1..reports.len()).rev() {
                reports.swap(i, rng.below(i + 1));
            }
            let params = DbscanParams {
                eps_m: 1.0,
                min_pts: 2,
            };
            let mut clustering = FleetClustering::with_split("S", params, SplitParams::default())
                .unwrap()
                .with_saturation(crate::fleet::SATURATION_PER_CELL);
            let mut seen: Vec<Observation> = Vec::new();
            let mut store: HashMap<String, DefectAccumulator> = HashMap::new();
            for (k, report) in reports.iter().enumerate() {
                let batch: Vec<Sighting> = report
                    .iter()
                    .map(|o| Sighting {
                        at: o.centroid,
                        key: ObservationKey {
                            captured: o.captured,
                            uav: o.uav.clone(),
                            report_key: o.report_key.clone(),
                            detection_id: o.detection_id.clone(),
                        },
                        group: NO_GROUP,
                        module: None,
                        sigma_m: 0.15,
                    })
                    .collect();
                let outcome = clustering.insert_report(&batch, k as u64 + 1);
                seen.extend(report.iter().cloned());
                let mut added: HashMap<&str, Vec<&Observation>> = HashMap::new();
                for (a, o) in outcome.assignments.iter().zip(report) {
                    added.entry(a.defect_id.as_str()).or_default().push(o);
                }
                let mut stored: HashMap<String, DefectAccumulator> = accumulators_wanted(&outcome)
                    .into_iter()
                    .filter_map(|id| store.get(&id).map(|a| (id, a.clone())))
                    .collect();
                let (out, recompute) = accumulate(&outcome, &added, &mut stored);
                recomputed += recompute.len();
                for (s, a, _) in out {
                    store.insert(s.id, a);
                }
                for id in recompute {
                    let members: Vec<&Observation> = clustering
                        .members(&id)
                        .unwrap()
                        .iter()
                        .map(|&i| &seen[i as usize])
                        .collect();
                    store.insert(id, DefectAccumulator::from_members(&members));
                }
                for id in clustering.live_defects() {
                    let n = clustering.members(id).unwrap().len();
                    assert_eq!(
                        store[id].summary(id).observation_count as usize,
                        n,
                        "seed {seed}, report {k}: defect {id}"
                    );
                }
            }
        }
        // The row's defects did split and merge: the paths under test ran.
        assert!(recomputed > 0);
    }
}
