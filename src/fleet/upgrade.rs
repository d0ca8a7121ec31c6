//! The data step of migration 0008: re-deriving a site's defect ids under scheme 2.
//!
//! Scheme 1 hashed a defect's earliest report key and detection id alone, so two UAVs (or
//! sites) that sent the same ids shared one defect id and one of the two defects was lost
//! from the list. Scheme 2 ([`pvfleet_core::merge::defect_id`]) hashes the site and the UAV
//! too. The step replays the site's sightings in their committed order, as every replica
//! does, and then:
//! - each old id becomes a merged record (`merged_into`, so its URL redirects with 308) that
//!   points at the new defect holding its earliest sighting (the one its id derived from);
//!   that defect takes the old one's status, creation time and status history;
//! - a collided id's other sightings form the defects they always were (new records, open);
//! - the journal gets a `merged` event per renamed id (reason `id_scheme`) and a `raised`
//!   event per defect that was hidden by a collision, so SCADA pollers re-key.
//!
//! It runs under the site's lock, in one transaction per site, right after the schema
//! migrations (every `migrate`, including the service's start); a site already at scheme 2
//! is not touched, so it runs once.

use super::replay;
use crate::store::{summarise_defects, AnyStore, SiteTx, Store, StoreError};
use pvfleet_core::journal::{JournalEvent, JournalKind, Rederivation};
use std::collections::{BTreeMap, BTreeSet, HashMap};

/// The defect id scheme this build derives ids with.
pub const DEFECT_ID_SCHEME: i16 = 2;

/// What re-deriving one site's ids changed.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct IdUpgrade {
    /// Live defects before.
    pub before: usize,
    /// Live defects after (more than before where ids had collided).
    pub after: usize,
    /// Old ids that now redirect to a new one.
    pub renamed: usize,
    /// Old ids whose sightings were several defects (collisions undone).
    pub split: usize,
}

/// Re-derives the ids of every site still on an older scheme.
pub async fn upgrade_defect_ids(store: &AnyStore) -> Result<Vec<(String, IdUpgrade)>, StoreError> {
    let mut done = Vec::new();
    for site_id in store
        .sites_with_defect_id_scheme_below(DEFECT_ID_SCHEME)
        .await?
    {
        let u = upgrade_site(store, &site_id).await?;
        if u.renamed > 0 || u.split > 0 {
            tracing::info!(
                site_id,
                renamed = u.renamed,
                split = u.split,
                before = u.before,
                after = u.after,
                "defect ids re-derived (scheme {DEFECT_ID_SCHEME}); each old id redirects"
            );
        }
        done.push((site_id, u));
    }
    Ok(done)
}

/// Re-derives one site's defect ids in one transaction.
pub async fn upgrade_site(store: &AnyStore, site_id: &str) -> Result<IdUpgrade, StoreError> {
    let mut tx = store.begin().await?;
    let Some(site) = tx.lock_site(site_id).await? else {
        return Ok(IdUpgrade::default());
    };
    if site.defect_id_scheme >= DEFECT_ID_SCHEME {
        // Another replica did it first.
        return Ok(IdUpgrade::default());
    }
    let mut clustering = super::clustering_for(site_id, &site)?;
    let rows = tx.observations_since(site_id, 0).await?;
    replay(&mut clustering, &rows, &site);
    let old = tx.observation_defects(site_id).await?;
    if old.len() != clustering.len() {
        return Err(StoreError::Busy(format!(
            "site {site_id}: {} sightings replayed but {} stored; retry",
            clustering.len(),
            old.len()
        )));
    }
    let new: Vec<String> = (0..old.len() as u32)
        .map(|o| clustering.defect_of(o).to_string())
        .collect();

    // Each old defect goes to the new defect holding its earliest sighting (capture time,
    // then sequence): the sighting its id was derived from.
    let mut spread: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
    let mut earliest: HashMap<&str, (chrono::DateTime<chrono::Utc>, usize)> = HashMap::new();
    for (k, (o, n)) in old.iter().zip(&new).enumerate() {
        let o = &o.defect_id;
        spread.entry(o).or_default().insert(n);
        let e = earliest.entry(o).or_insert((rows[k].captured, k));
        if (rows[k].captured, k) < *e {
            *e = (rows[k].captured, k);
        }
    }
    let target: HashMap<&str, &str> = earliest
        .iter()
        .map(|(o, (_, k))| (*o, new[*k].as_str()))
        .collect();
    let mut renames: Vec<(String, String)> = target
        .iter()
        .filter(|(o, t)| o != t)
        .map(|(o, t)| (o.to_string(), t.to_string()))
        .collect();
    renames.sort();
    let mut upgrade = IdUpgrade {
        before: spread.len(),
        renamed: renames.len(),
        split: spread.values().filter(|to| to.len() > 1).count(),
        ..Default::default()
    };
    // Old ids become merged records pointing at their new ids (their sightings follow) ...
    tx.record_merges(
        site_id,
        &renames,
        "defect id re-derived: ids hash the site and the UAV (scheme 2)",
        None,
    )
    .await?;
    // ... and a collided id's other sightings go to the defects they belong to.
    let moves: Vec<(i64, String)> = old
        .iter()
        .zip(&new)
        .filter(|(o, n)| target[o.defect_id.as_str()] != n.as_str())
        .map(|(o, n)| (o.obs_seq, n.clone()))
        .collect();
    tx.set_observation_hosts(site_id, &super::host_changes(&clustering, &old))
        .await?;
    tx.move_observations(site_id, &moves).await?;
    let live: BTreeSet<&str> = new.iter().map(String::as_str).collect();
    upgrade.after = live.len();
    let ids: Vec<String> = live.iter().map(|s| s.to_string()).collect();
    let mut summaries = summarise_defects(&mut tx, site_id, &ids).await?;
    for (s, _) in &mut summaries {
        s.grade(&site.severity);
    }
    let rows_out: Vec<_> = summaries.iter().map(|(s, a)| (s, a)).collect();
    let layout = tx.load_layout(site_id).await?;
    let marks = super::capture::defect_marks(&mut tx, site_id, &rows_out, layout.as_ref()).await?;
    let mut coverage = super::evidence::CoverageIndex::default();
    let evidence =
        super::evidence::assess_known(&mut tx, site_id, &mut coverage, &rows_out).await?;
    tx.upsert_defects(site_id, &rows_out, &marks, &evidence.rows)
        .await?;
    tx.carry_workflow(site_id, &renames).await?;

    let targets: BTreeSet<&str> = target.values().copied().collect();
    let mut events = Vec::new();
    for (from, into) in &renames {
        events.push(JournalEvent::merged(
            from,
            into,
            None,
            Some(Rederivation::IdScheme),
        ));
    }
    for (s, _) in &summaries {
        if !targets.contains(s.id.as_str()) {
            events.push(JournalEvent::rederived(
                JournalKind::Raised,
                s,
                Rederivation::IdScheme,
            ));
        }
    }
    tx.journal(site_id, &events).await?;
    tx.set_defect_id_scheme(site_id, DEFECT_ID_SCHEME).await?;
    tx.commit().await?;
    Ok(upgrade)
}
