//! `pvfleet recluster`: re-run a site's consolidation with (new) settings and say what
//! changed.
//!
//! The site's reports are replayed in their committed order through the same incremental
//! engine the service uses, so the result is the batch DBSCAN partition under the new
//! settings and every replica, rebuilding its state the same way, derives the same ids.
//! Where a cluster persists it keeps its id (the id of its oldest defect); a defect absorbed
//! by another points at it (`merged_into`, its URL redirects), and a defect that split keeps
//! its id on the part holding its earliest observation. With the statistical split, the
//! split layer's id rules apply ([`pvfleet_core::fleet::FleetClustering::with_split`]).

use crate::fleet::consolidation::SiteConsolidation;
use crate::state::AppState;
use crate::store::{summarise_defects, SiteTx, StoreError};
use pvfleet_core::journal::{JournalEvent, JournalKind, Rederivation};
use std::collections::{BTreeMap, HashMap, HashSet};

/// What a recluster changed.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct ReclusterSummary {
    /// Observations re-clustered.
    pub observations: usize,
    /// Live defects before.
    pub before: usize,
    /// Live defects after.
    pub after: usize,
    /// Defects whose membership did not change.
    pub kept: usize,
    /// Defects that kept their id but gained or lost observations.
    pub changed: usize,
    /// Defects absorbed into another.
    pub merged: usize,
    /// Defects whose observations now fall into several defects.
    pub split: usize,
    /// Defects that did not exist before.
    pub new: usize,
}

/// New consolidation settings for a recluster; `None` keeps the site's.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReclusterSettings {
    /// DBSCAN radius, m.
    pub eps_m: Option<f64>,
    /// DBSCAN minimum neighbourhood.
    pub min_pts: Option<i32>,
    /// Link sightings only on one module (needs a layout).
    pub module_aware: Option<bool>,
    /// Split clusters into the defects they hold ([`pvfleet_core::split`]).
    pub split: Option<bool>,
    /// Position error assumed where a report states none, m.
    pub pos_sigma_m: Option<f64>,
}

/// Re-clusters `site_id`, optionally with new settings, in one transaction.
pub async fn recluster(
    state: &AppState,
    site_id: &str,
    settings: ReclusterSettings,
) -> Result<ReclusterSummary, StoreError> {
    // Whatever happens, this replica rebuilds its state from the database next time.
    let Some(mut c) = SiteConsolidation::open_rebuilding(state, site_id).await? else {
        return Err(StoreError::NotFound(format!(
            "site {site_id} does not exist"
        )));
    };
    let site = c.site_mut();
    site.eps_m = settings.eps_m.unwrap_or(site.eps_m);
    site.min_pts = settings.min_pts.unwrap_or(site.min_pts);
    site.module_aware = settings.module_aware.unwrap_or(site.module_aware);
    site.split = settings.split.unwrap_or(site.split);
    // Every sighting is replayed: a split site gets the split this build derives with.
    site.split_reports = site.split;
    site.pos_sigma_m = settings.pos_sigma_m.unwrap_or(site.pos_sigma_m);
    let site = c.site().clone();
    let tx = c.tx();
    let layout = tx.load_layout(site_id).await?.map(std::sync::Arc::new);
    if site.module_aware && layout.is_none() {
        return Err(StoreError::Conflict(format!(
            "site {site_id} has no module layout: import one before turning module-aware consolidation on"
        )));
    }
    let mut clustering = crate::fleet::clustering_for(site_id, &site)?;
    tx.save_clustering(site_id, &site).await?;
    // Replay every report in committed order.
    let rows = tx.observations_since(site_id, 0).await?;
    crate::fleet::replay(&mut clustering, &rows, &site);
    let old = tx.observation_defects(site_id).await?;
    let new: Vec<String> = (0..old.len() as u32)
        .map(|o| clustering.defect_of(o).to_string())
        .collect();

    // Compare old and new membership.
    let mut old_members: HashMap<&str, Vec<usize>> = HashMap::new();
    let mut new_members: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (k, (o, n)) in old.iter().zip(&new).enumerate() {
        old_members.entry(o.defect_id.as_str()).or_default().push(k);
        new_members.entry(n.as_str()).or_default().push(k);
    }
    let mut summary = ReclusterSummary {
        observations: old.len(),
        before: old_members.len(),
        after: new_members.len(),
        ..Default::default()
    };
    for (id, members) in &new_members {
        match old_members.get(id) {
            Some(m) if m == members => summary.kept += 1,
            Some(_) => summary.changed += 1,
            None => summary.new += 1,
        }
    }
    let mut absorbed: Vec<(&str, &str)> = Vec::new();
    for (id, members) in &old_members {
        let targets: HashSet<&str> = members.iter().map(|&k| new[k].as_str()).collect();
        if targets.len() > 1 {
            summary.split += 1;
        }
        if !new_members.contains_key(id) {
            // Gone: point it at where most of its observations went.
            let mut count: HashMap<&str, usize> = HashMap::new();
            for &k in members {
                *count.entry(new[k].as_str()).or_default() += 1;
            }
            let into = count
                .into_iter()
                .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(a.0)))
                .map(|x| x.0)
                .expect("members");
            absorbed.push((id, into));
            summary.merged += 1;
        }
    }

    // Write the new assignment, the summaries, merges and journal.
    // Only the observations whose defect changed are written.
    let moves: Vec<(i64, String)> = old
        .iter()
        .zip(&new)
        .filter(|(o, n)| &o.defect_id != *n)
        .map(|(o, n)| (o.obs_seq, n.clone()))
        .collect();
    tx.set_observation_hosts(site_id, &crate::fleet::host_changes(&clustering, &old))
        .await?;
    tx.move_observations(site_id, &moves).await?;
    let ids: Vec<String> = new_members.keys().map(|s| s.to_string()).collect();
    let mut summaries = summarise_defects(tx, site_id, &ids).await?;
    for (s, _) in &mut summaries {
        s.grade(&site.severity);
    }
    let rows_out: Vec<_> = summaries.iter().map(|(s, a)| (s, a)).collect();
    let marks =
        crate::fleet::capture::defect_marks(tx, site_id, &rows_out, layout.as_deref()).await?;
    // Evidence follows the new membership, written with the summaries (counts journal
    // nothing here: the defects' alarms were raised or cleared by their sightings, and a
    // recluster is no sighting).
    let mut coverage = crate::fleet::evidence::CoverageIndex::default();
    let evidence =
        crate::fleet::evidence::assess_known(tx, site_id, &mut coverage, &rows_out).await?;
    tx.upsert_defects(site_id, &rows_out, &marks, &evidence.rows)
        .await?;
    let reason = format!(
        "recluster at eps {} m, min_pts {}",
        site.eps_m, site.min_pts
    );
    let pairs: Vec<(String, String)> = absorbed
        .iter()
        .map(|(f, i)| (f.to_string(), i.to_string()))
        .collect();
    tx.record_merges(site_id, &pairs, &reason, None).await?;
    let mut events: Vec<JournalEvent> = absorbed
        .iter()
        .map(|(from, into)| JournalEvent::merged(from, into, None, Some(Rederivation::Recluster)))
        .collect();
    for (s, _) in &summaries {
        if old_members.get(s.id.as_str()) != new_members.get(s.id.as_str()) {
            let kind = if old_members.contains_key(s.id.as_str()) {
                JournalKind::Updated
            } else {
                JournalKind::Raised
            };
            events.push(JournalEvent::rederived(kind, s, Rederivation::Recluster));
        }
    }
    c.journal(events);
    // This replica's working set stays empty (the consolidation opened rebuilding): the
    // next report reads what it reaches under the new settings.
    c.commit().await?;
    Ok(summary)
}
