//! Fleet consolidation state per site, kept in memory beside the database: a bounded
//! *working set*, not the site's history.
//!
//! The database is the source of truth: every report carries its place in the site's
//! consolidation order (`consolidation_seq`), every sighting its `obs_seq`. A replica keeps,
//! per site, a [`FleetClustering`] of some whole ε-components of the site's sightings
//! ([`pvfleet_core::neighbourhood`]): before a report goes in, the components it reaches
//! that are not held are read from the store near the report (PostGIS GiST / SQLite index)
//! and replayed in the site's order, so every replica derives the same defects and ids as
//! the whole history would. The working set only ever holds committed state (ingest takes
//! it out while it works and puts it back after the commit), and it may be dropped at any
//! time: when it is behind the database (another replica consolidated since), after a
//! failed transaction, or when the replica's memory budget (`consolidation_cache_mib`)
//! is spent ([`FleetCache::after_commit`]). Memory follows the ground being flown now, not
//! the site's history.

pub mod capture;
pub mod consolidation;
pub mod evidence;
pub mod upgrade;

use crate::store::{LockedSite, ReplayRow};
use crate::store::{SiteTx, StoreError};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::fleet::{FleetClustering, ObservationKey, Sighting, NO_GROUP};
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::neighbourhood::{ClosureSearch, MAX_TILES_PER_READ};
use pvfleet_core::split::SplitParams;
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

/// One site's working set: its clustering of whole components, which stored sighting
/// each held one is, and how far into the site's report order it is.
#[derive(Debug)]
pub struct SiteFleet {
    /// The clustering (local sighting indices).
    pub clustering: FleetClustering,
    /// The store's `obs_seq` of each held sighting, by local index.
    pub obs_seq: Vec<i64>,
    /// The sightings from before `start` read into this set: what the neighbour search must
    /// not read again (it reads only history before `start`, so later sightings, all held,
    /// need no entry).
    pub held: HashSet<i64>,
    /// The search over the store, as far as this set has taken it (a cell read once is
    /// not read again).
    pub search: ClosureSearch,
    /// The site's sightings when this set was made: every later one is held.
    pub start: i64,
    /// The last consolidation_seq applied.
    pub seq: i64,
    /// The site's sightings in the store when this state was current (the next `obs_seq`).
    pub observations: i64,
    /// Sightings read from the store into this set since it was made: a set filled mostly
    /// by reads is not dropped only to read the same components again (thrashing).
    pub read_total: usize,
    /// The defects of the components read back from the store into this set.
    pub read_defects: HashSet<String>,
    /// The share of recent reports' sightings that joined a defect read back from the
    /// store (an exponential average over reports, [`SiteFleet::note_report`]): ground that
    /// was dropped once and that reports keep landing on is hot, and a drop would only read
    /// it back again. (Joins to defects founded while the set lived say nothing: on fresh
    /// ground the UAVs of one pass join each other's defects, and the set is still cold
    /// once the pass moves on.)
    pub joined_share: f64,
    /// The last exact heap measurement: `(sightings held, bytes)`.
    measured: std::cell::Cell<(usize, usize)>,
    /// The site's module layout, when it has one (observations snap to its modules).
    pub layout: Option<Arc<ModuleLayout>>,
    /// Whether sightings link only on the same module.
    pub module_aware: bool,
    /// Whether clusters are split into the defects they hold.
    pub split: bool,
    /// The position error assumed where a report states none, m.
    pub pos_sigma_m: f64,
    /// The layout version this state was built with.
    pub layout_version: i64,
    /// Where the site's flights looked, read near the defects assessed.
    pub coverage: evidence::CoverageIndex,
}

impl SiteFleet {
    /// Estimated heap of the clustering and coverage held, bytes.
    pub fn heap_bytes(&self) -> usize {
        self.clustering.heap_bytes()
            + self.coverage.heap_bytes()
            + self.obs_seq.len() * 8
            + self.held.capacity() * 9
            + self.search.heap_bytes()
            + self.read_defects.capacity() * 41
    }

    /// [`SiteFleet::heap_bytes`] measured again only when the set grew by an eighth (or
    /// shrank) since the last measurement, and scaled in between: the exact figure walks
    /// every sighting, and this runs after every commit.
    pub fn heap_estimate(&self) -> usize {
        let n = self.clustering.len() + self.coverage.len();
        let (m, bytes) = self.measured.get();
        if m == 0 || n < m || n > m + m / 8 {
            let bytes = self.heap_bytes();
            self.measured.set((n, bytes));
            return bytes;
        }
        bytes * n / m
    }

    /// Reads from the store the components `batch` reaches that this set does not hold,
    /// and replays them in the site's order; returns the sightings read.
    pub async fn load_reach(
        &mut self,
        tx: &mut impl SiteTx,
        site_id: &str,
        site: &LockedSite,
        batch: &[Sighting],
    ) -> Result<usize, StoreError> {
        let t = std::time::Instant::now();
        self.search.reach_from(batch.iter().map(|s| s.at));
        let (mut rounds, mut probed, mut near_rows) = (0usize, 0usize, 0usize);
        let mut t_near = std::time::Duration::ZERO;
        loop {
            let probes = self.search.probes();
            if probes.is_empty() {
                break;
            }
            rounds += 1;
            probed += probes.len();
            let tn = std::time::Instant::now();
            let tiles = self.search.unread_tiles(&probes, MAX_TILES_PER_READ);
            let near = tx
                .observations_near(site_id, &probes, tiles.as_deref(), self.start)
                .await?;
            t_near += tn.elapsed();
            near_rows += near.len();
            let held = &self.held;
            self.search
                .offer(near.into_iter().filter(|(seq, _)| !held.contains(seq)));
        }
        let t_search = t.elapsed();
        let wanted = self.search.take_found();
        if wanted.is_empty() {
            return Ok(0);
        }
        let t = std::time::Instant::now();
        let found = tx.observations_by_seq(site_id, &wanted).await?;
        let t_by_seq = t.elapsed();
        if found.len() != wanted.len() {
            return Err(StoreError::Busy(format!(
                "site {site_id}: {} sightings found near the report but {} read back; retry",
                wanted.len(),
                found.len()
            )));
        }
        for r in &found {
            self.obs_seq.push(r.obs_seq);
            self.held.insert(r.obs_seq);
        }
        let t = std::time::Instant::now();
        let first = self.clustering.len() as u32;
        replay(&mut self.clustering, &found, site);
        for local in first..self.clustering.len() as u32 {
            let id = self.clustering.defect_of(local);
            if !self.read_defects.contains(id) {
                self.read_defects.insert(id.to_string());
            }
        }
        tracing::debug!(rounds, probed, near_rows, read = found.len(), ?t_near, ?t_search, ?t_by_seq, t_replay = ?t.elapsed(), "reach read");
        self.read_total += found.len();
        Ok(found.len())
    }

    /// Notes where a report's sightings went: `joined` of `sightings` joined defects read
    /// back from the store ([`SiteFleet::read_defects`]).
    pub fn note_report(&mut self, joined: usize, sightings: usize) {
        if sightings > 0 {
            let share = joined as f64 / sightings as f64;
            self.joined_share = 0.9 * self.joined_share + 0.1 * share;
        }
    }

    /// Whether recent reports landed mostly on defects read back from the store.
    pub fn is_hot(&self) -> bool {
        self.joined_share >= 0.5
    }

    /// The group an observation clusters in: its module when consolidation is module-aware.
    pub fn group(&self, module_idx: Option<i32>) -> u32 {
        group_of(self.module_aware, module_idx)
    }

    /// One sighting as this site's clustering takes it.
    pub fn sighting(
        &self,
        key: ObservationKey,
        at: pvfleet_core::geodesy::LatLon,
        module_idx: Option<i32>,
        pos_sigma_m: Option<f64>,
    ) -> Sighting {
        sighting(
            self.module_aware,
            self.pos_sigma_m,
            key,
            at,
            module_idx,
            pos_sigma_m,
        )
    }
}

fn group_of(module_aware: bool, module_idx: Option<i32>) -> u32 {
    match (module_aware, module_idx) {
        (true, Some(m)) => m as u32,
        _ => NO_GROUP,
    }
}

fn sighting(
    module_aware: bool,
    default_sigma_m: f64,
    key: ObservationKey,
    at: pvfleet_core::geodesy::LatLon,
    module_idx: Option<i32>,
    pos_sigma_m: Option<f64>,
) -> Sighting {
    Sighting {
        at,
        key,
        group: group_of(module_aware, module_idx),
        module: module_idx.map(|m| m as u32),
        sigma_m: pos_sigma_m.unwrap_or(default_sigma_m),
    }
}

/// The split a site's defects are derived with: none, or the statistical split, weighing
/// reports where the site's defects were derived so (new sites, and sites reclustered since).
pub fn split_params(site: &LockedSite) -> Option<SplitParams> {
    site.split.then(|| SplitParams {
        reports: site.split_reports,
        ..SplitParams::default()
    })
}

/// An empty clustering with the site's settings: DBSCAN with its ε and minPts, and the
/// statistical split when the site uses it.
pub fn clustering_for(site_id: &str, site: &LockedSite) -> Result<FleetClustering, StoreError> {
    let params = DbscanParams {
        eps_m: site.eps_m,
        min_pts: site.min_pts.max(1) as usize,
    };
    let built = if let Some(split) = split_params(site) {
        // The statistical consolidation also bounds its index where defects are seen over
        // and over (saturation); sites without the split keep exact DBSCAN, as their
        // stored defects were derived.
        FleetClustering::with_split(site_id, params, split)
            .map(|c| c.with_saturation(SATURATION_PER_CELL))
    } else {
        FleetClustering::new(site_id, params)
    };
    built.map_err(|e| {
        StoreError::Conflict(format!(
            "site {site_id} has unusable clustering settings: {e}"
        ))
    })
}

/// Indexed sightings a fine cell (ε/2√3 wide) holds before it absorbs more
/// ([`FleetClustering::with_saturation`]): about 300 a defect at RTK scatter.
pub const SATURATION_PER_CELL: u32 = 32;

/// The per-site slot: `None` until loaded, or after a failed transaction.
pub type Slot = Arc<tokio::sync::Mutex<Option<SiteFleet>>>;

/// What the consolidation working sets hold, summed over the cached sites.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IndexSize {
    /// Sightings held.
    pub observations: usize,
    /// Of those, the ones in the neighbour index (the rest were absorbed by saturation and
    /// cost a few bytes each).
    pub indexed: usize,
    /// Live defects held.
    pub defects: usize,
    /// Estimated heap bytes.
    pub bytes: usize,
}

/// Every site's slot, and the memory budget over all of them.
#[derive(Debug, Default)]
pub struct FleetCache {
    sites: Mutex<HashMap<String, Slot>>,
    /// Each site's index size at its last measurement, and when it last took a report.
    last_sizes: Mutex<HashMap<String, SiteSize>>,
    /// The most heap the working sets hold together, bytes.
    budget_bytes: usize,
}

/// A site's working set at its last measurement.
#[derive(Debug, Clone, Copy, Default)]
struct SiteSize {
    observations: usize,
    /// Of `observations`, those in the neighbour index (the rest were absorbed).
    indexed: usize,
    /// Live defects the working set holds.
    defects: usize,
    bytes: usize,
    used: Option<std::time::Instant>,
}

impl FleetCache {
    /// An empty cache whose working sets hold at most `budget_bytes` together.
    pub fn with_budget(budget_bytes: usize) -> Self {
        FleetCache {
            budget_bytes,
            ..Default::default()
        }
    }

    /// What every cached site's working set holds together. A site busy ingesting right
    /// now keeps the figures it had at its last measurement.
    pub fn index_size(&self) -> IndexSize {
        let slots: Vec<(String, Slot)> = {
            let m = self.sites.lock().expect("fleet cache lock");
            m.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
        };
        let mut last = self.last_sizes.lock().expect("fleet size lock");
        for (site, slot) in slots {
            if let Ok(g) = slot.try_lock() {
                let e = last.entry(site).or_default();
                e.observations = g.as_ref().map_or(0, |f| f.clustering.len());
                e.indexed = g.as_ref().map_or(0, |f| f.clustering.indexed());
                e.defects = g
                    .as_ref()
                    .map_or(0, |f| f.clustering.live_defects().count());
                e.bytes = g.as_ref().map_or(0, SiteFleet::heap_estimate);
            }
        }
        last.values().fold(IndexSize::default(), |a, s| IndexSize {
            observations: a.observations + s.observations,
            indexed: a.indexed + s.indexed,
            defects: a.defects + s.defects,
            bytes: a.bytes + s.bytes,
        })
    }

    /// The slot of a site (created empty on first use).
    pub fn slot(&self, site_id: &str) -> Slot {
        let mut m = self.sites.lock().expect("fleet cache lock");
        m.entry(site_id.to_string()).or_default().clone()
    }

    /// Keeps the budget after a commit put `fleet` back for `site_id`: a working set over
    /// the budget on its own is dropped, unless dropping it would only read the same
    /// components again on the next reports: half of it or more was read from the store
    /// since it was made, or recent reports' sightings mostly joined defects read back (a
    /// site flown over and over, [`SiteFleet::is_hot`]); such a set may grow to four times
    /// the budget. While the sets together are over it,
    /// other sites' are dropped, least recently used first (a site busy right now is
    /// skipped).
    /// Returns how many sets were dropped.
    pub fn after_commit(&self, site_id: &str, fleet: &mut Option<SiteFleet>) -> u64 {
        let mut dropped = 0;
        let bytes = fleet.as_ref().map_or(0, SiteFleet::heap_estimate);
        if let Some(f) = fleet.as_ref() {
            let cold = f.clustering.len() > 2 * f.read_total && !f.is_hot();
            if bytes > self.budget_bytes && (cold || bytes > 4 * self.budget_bytes) {
                tracing::debug!(
                    site_id,
                    bytes,
                    observations = f.clustering.len(),
                    indexed = f.clustering.indexed(),
                    clustering = f.clustering.heap_bytes(),
                    coverage = f.coverage.heap_bytes(),
                    search = f.search.heap_bytes(),
                    read = f.read_total,
                    joined_share = f.joined_share,
                    "consolidation working set over budget; dropped"
                );
                *fleet = None;
                dropped += 1;
            }
        }
        let mut last = self.last_sizes.lock().expect("fleet size lock");
        let me = last.entry(site_id.to_string()).or_default();
        me.bytes = fleet.as_ref().map_or(0, SiteFleet::heap_estimate);
        me.observations = fleet.as_ref().map_or(0, |f| f.clustering.len());
        me.indexed = fleet.as_ref().map_or(0, |f| f.clustering.indexed());
        me.used = Some(std::time::Instant::now());
        let mut total: usize = last.values().map(|s| s.bytes).sum();
        if total <= self.budget_bytes {
            return dropped;
        }
        let mut others: Vec<(String, SiteSize)> = last
            .iter()
            .filter(|(k, s)| k.as_str() != site_id && s.bytes > 0)
            .map(|(k, s)| (k.clone(), *s))
            .collect();
        others.sort_by_key(|(_, s)| s.used);
        let sites = self.sites.lock().expect("fleet cache lock");
        for (other, size) in others {
            if total <= self.budget_bytes {
                break;
            }
            let Some(slot) = sites.get(&other) else {
                continue;
            };
            if let Ok(mut g) = slot.try_lock() {
                *g = None;
                total -= size.bytes;
                dropped += 1;
                last.insert(other, SiteSize::default());
            }
        }
        dropped
    }
}

/// The stored hosts that a full replay of the site (`clustering`, local index `k` the
/// site's `stored[k]`) changes: `(obs_seq, host)` for each sighting whose absorption
/// differs from what is recorded (new settings, or sightings stored before hosts were
/// recorded). Written before the replay's moves, so that every absorbed sighting's row names
/// the host whose defect it has.
pub fn host_changes(
    clustering: &FleetClustering,
    stored: &[crate::store::StoredAssignment],
) -> Vec<(i64, Option<i64>)> {
    stored
        .iter()
        .enumerate()
        .filter_map(|(k, row)| {
            let host = clustering
                .host_of(k as u32)
                .map(|h| stored[h as usize].obs_seq);
            (host != row.host_seq).then_some((row.obs_seq, host))
        })
        .collect()
}

/// Inserts stored observations report by report (rows in consolidation order, all of a
/// site or whole components of it), as they were inserted when their reports were
/// committed, with the site's settings.
pub fn replay(clustering: &mut FleetClustering, rows: &[ReplayRow], site: &LockedSite) {
    let mut i = 0;
    while i < rows.len() {
        let seq = rows[i].consolidation_seq;
        let mut batch = Vec::new();
        while i < rows.len() && rows[i].consolidation_seq == seq {
            let r = &rows[i];
            batch.push(sighting(
                site.module_aware,
                site.pos_sigma_m,
                ObservationKey {
                    captured: r.captured,
                    uav: r.uav.clone(),
                    report_key: r.report_key.clone(),
                    detection_id: r.detection_id.clone(),
                },
                r.centroid,
                r.module_idx,
                r.pos_sigma_m,
            ));
            i += 1;
        }
        clustering.insert_report(&batch, seq as u64);
    }
}

/// Makes the slot's working set current for the site's committed state: kept when it is
/// exactly as far as the database (same settings, same last report, same sightings), else
/// started empty (the components a report needs are read then, [`SiteFleet::load_reach`]).
///
/// The slot only ever holds committed state (ingest takes it out while it works and puts it
/// back after the commit), so a working set behind the database means another replica (or
/// another path) changed the site since: it is dropped, never patched.
pub async fn catch_up(
    tx: &mut impl SiteTx,
    site_id: &str,
    site: &LockedSite,
    slot: &mut Option<SiteFleet>,
) -> Result<(), StoreError> {
    let params = DbscanParams {
        eps_m: site.eps_m,
        min_pts: site.min_pts.max(1) as usize,
    };
    let split = split_params(site);
    if site.defect_id_scheme < upgrade::DEFECT_ID_SCHEME {
        return Err(StoreError::Busy(format!(
            "site {site_id}: its defect ids are not yet migrated (run `pvfleet migrate`); retry"
        )));
    }
    let current = slot.as_ref().is_some_and(|f| {
        f.clustering.params() == params
            && f.clustering.split_params() == split
            && f.pos_sigma_m == site.pos_sigma_m
            && f.seq == site.consolidation_seq
            && f.observations == site.observation_count
            && f.module_aware == site.module_aware
            && f.layout_version == site.layout_version
    });
    if !current {
        let layout = tx.load_layout(site_id).await?.map(Arc::new);
        *slot = Some(SiteFleet::empty(site_id, site, layout)?);
    }
    Ok(())
}

impl SiteFleet {
    /// An empty working set for the site's current settings.
    pub fn empty(
        site_id: &str,
        site: &LockedSite,
        layout: Option<Arc<ModuleLayout>>,
    ) -> Result<SiteFleet, StoreError> {
        Ok(SiteFleet {
            clustering: clustering_for(site_id, site)?,
            obs_seq: Vec::new(),
            held: HashSet::new(),
            search: ClosureSearch::new(site.eps_m),
            start: site.observation_count,
            seq: site.consolidation_seq,
            observations: site.observation_count,
            read_total: 0,
            read_defects: HashSet::new(),
            joined_share: 0.0,
            measured: Default::default(),
            layout,
            module_aware: site.module_aware,
            split: site.split,
            pos_sigma_m: site.pos_sigma_m,
            layout_version: site.layout_version,
            coverage: Default::default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvfleet_core::geodesy::{destination, LatLon};

    fn site() -> LockedSite {
        LockedSite {
            eps_m: 1.0,
            min_pts: 2,
            consolidation_seq: 0,
            observation_count: 0,
            module_aware: false,
            split: true,
            split_reports: true,
            pos_sigma_m: 0.25,
            layout_version: 0,
            severity: Default::default(),
            defect_id_scheme: 2,
            validity: Default::default(),
        }
    }

    /// A set of 40 reports of 20 sightings on fresh spots: every report founds defects.
    fn filled() -> SiteFleet {
        let mut f = SiteFleet::empty("S", &site(), None).unwrap();
        let origin = LatLon::new(49.4, 26.98);
        for r in 0..40u32 {
            let batch: Vec<Sighting> = (0..20u32)
                .map(|d| {
                    f.sighting(
                        ObservationKey {
                            captured: chrono::DateTime::from_timestamp(1_700_000_000 + r as i64, 0)
                                .unwrap(),
                            uav: "U1".into(),
                            report_key: format!("r{r}"),
                            detection_id: format!("d{d}"),
                        },
                        destination(origin, 90.0, 5.0 * (r * 20 + d) as f64),
                        None,
                        None,
                    )
                })
                .collect();
            let out = f.clustering.insert_report(&batch, r as u64 + 1);
            let joined = out
                .assignments
                .iter()
                .filter(|a| f.read_defects.contains(&a.defect_id))
                .count();
            f.note_report(joined, batch.len());
        }
        f
    }

    #[test]
    fn a_set_over_budget_is_dropped_unless_reports_keep_landing_on_ground_read_back() {
        let bytes = filled().heap_estimate();
        let cache = FleetCache::with_budget(bytes / 2);
        // Fresh ground: nothing read back, nothing joined: dropped.
        let mut cold = Some(filled());
        assert!(!cold.as_ref().unwrap().is_hot());
        assert_eq!(cache.after_commit("S", &mut cold), 1);
        assert!(cold.is_none());
        // Ground read back once and landed on by report after report: kept (dropping it
        // would read the same components back on the next report) ...
        let mut hot = filled();
        for _ in 0..10 {
            hot.note_report(20, 20);
        }
        assert!(hot.is_hot());
        let mut hot = Some(hot);
        assert_eq!(cache.after_commit("S", &mut hot), 0);
        assert!(hot.is_some());
        // ... but not beyond four times the budget.
        let small = FleetCache::with_budget(bytes / 5);
        assert_eq!(small.after_commit("S", &mut hot), 1);
        // A set that turned cold again (reports moved on to fresh ground) is dropped.
        let mut cooled = filled();
        for _ in 0..10 {
            cooled.note_report(20, 20);
        }
        for _ in 0..10 {
            cooled.note_report(0, 20);
        }
        assert!(!cooled.is_hot());
        let mut cooled = Some(cooled);
        assert_eq!(cache.after_commit("S", &mut cooled), 1);
    }
}
