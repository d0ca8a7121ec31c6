//! Fleet consolidation state per site, kept in memory beside the database.
//!
//! The database is the source of truth: every report carries its place in the site's
//! consolidation order (`consolidation_seq`). Each replica keeps a [`FleetClustering`] per
//! site and, under the site's advisory lock, first replays whatever reports other replicas
//! consolidated since (cost proportional to those reports), then inserts the new one. The
//! replay is the same sequence of inserts, so every replica derives the same defect ids.
//! The slot holds committed state only: ingest takes the clustering out while it works and
//! puts it back after the commit, so a transaction that fails, is rolled back or is dropped
//! half-way leaves the slot empty, and the next report rebuilds it from the database.

pub mod consolidation;
pub mod evidence;
pub mod upgrade;

use crate::store::reports::{LockedSite, ReplayRow};
use crate::store::{SiteTx, StoreError};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::fleet::{FleetClustering, ObservationKey, Sighting, NO_GROUP};
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::split::SplitParams;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// One site's clustering and how far into the site's report order it is.
#[derive(Debug)]
pub struct SiteFleet {
    /// The clustering.
    pub clustering: FleetClustering,
    /// The last consolidation_seq applied.
    pub seq: i64,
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
    /// Where the site's flights looked (every report's `coverage_wgs84`).
    pub coverage: evidence::CoverageIndex,
}

impl SiteFleet {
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

/// An empty clustering with the site's settings: DBSCAN with its ε and minPts, and the
/// statistical split when the site uses it.
pub fn clustering_for(site_id: &str, site: &LockedSite) -> Result<FleetClustering, StoreError> {
    let params = DbscanParams {
        eps_m: site.eps_m,
        min_pts: site.min_pts.max(1) as usize,
    };
    let built = if site.split {
        // The statistical consolidation also bounds its index where defects are seen over
        // and over (saturation); sites without the split keep exact DBSCAN, as their
        // stored defects were derived.
        FleetClustering::with_split(site_id, params, SplitParams::default())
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

/// Every site's slot.
#[derive(Debug, Default)]
pub struct FleetCache {
    sites: Mutex<HashMap<String, Slot>>,
    /// Each site's index size at its last measurement (`index_size`).
    last_sizes: Mutex<HashMap<String, (usize, usize)>>,
}

impl FleetCache {
    /// Observations held and estimated heap bytes over every cached site's index. A site
    /// busy ingesting right now keeps the figure it had at its last measurement.
    pub fn index_size(&self) -> (usize, usize) {
        let slots: Vec<(String, Slot)> = {
            let m = self.sites.lock().expect("fleet cache lock");
            m.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
        };
        let mut last = self.last_sizes.lock().expect("fleet size lock");
        for (site, slot) in slots {
            if let Ok(g) = slot.try_lock() {
                let size = g.as_ref().map_or((0, 0), |f| {
                    (
                        f.clustering.len(),
                        f.clustering.heap_bytes() + f.coverage.heap_bytes(),
                    )
                });
                last.insert(site, size);
            }
        }
        last.values().fold((0, 0), |a, (n, b)| (a.0 + n, a.1 + b))
    }

    /// The slot of a site (created empty on first use).
    pub fn slot(&self, site_id: &str) -> Slot {
        let mut m = self.sites.lock().expect("fleet cache lock");
        m.entry(site_id.to_string()).or_default().clone()
    }
}

/// Inserts stored observations report by report (rows in consolidation order), exactly as
/// they were inserted when their reports were committed, with the site's settings.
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
        clustering.insert_sightings(&batch);
    }
}

/// Brings the slot's clustering up to the site's committed state, rebuilding it when the
/// settings changed, it is missing, or it disagrees with the database.
///
/// The slot only ever holds committed state (ingest takes it out while it works and puts it
/// back after the commit), so a disagreement means another path changed the site without
/// this replica's knowledge: the state is rebuilt from the database at once, and only if a
/// fresh rebuild still disagrees is the report refused, as [`StoreError::Busy`] (retry).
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
    let split = site.split.then(SplitParams::default);
    if site.defect_id_scheme < upgrade::DEFECT_ID_SCHEME {
        return Err(StoreError::Busy(format!(
            "site {site_id}: its defect ids are not yet migrated (run `pvfleet migrate`); retry"
        )));
    }
    for fresh_rebuild in [false, true] {
        let stale = match slot {
            Some(f) => {
                f.clustering.params() != params
                    || f.clustering.split_params() != split
                    || f.pos_sigma_m != site.pos_sigma_m
                    || f.seq > site.consolidation_seq
                    || f.module_aware != site.module_aware
                    || f.layout_version != site.layout_version
            }
            None => true,
        };
        if stale {
            let clustering = clustering_for(site_id, site)?;
            let layout = tx.load_layout(site_id).await?.map(Arc::new);
            *slot = Some(SiteFleet {
                clustering,
                seq: 0,
                layout,
                module_aware: site.module_aware,
                split: site.split,
                pos_sigma_m: site.pos_sigma_m,
                layout_version: site.layout_version,
                coverage: Default::default(),
            });
        }
        let fleet = slot.as_mut().expect("just set");
        if fleet.seq < site.consolidation_seq {
            for row in tx.coverage_since(site_id, fleet.seq).await? {
                fleet.coverage.add(&row);
            }
            let rows = tx
                .observations_since(site_id, fleet.clustering.len() as i64)
                .await?;
            replay(&mut fleet.clustering, &rows, site);
            fleet.seq = site.consolidation_seq;
        }
        // Reports without detections leave no rows, so counts are what is compared.
        let held = fleet.clustering.len();
        if held as i64 == site.observation_count {
            return Ok(());
        }
        *slot = None;
        if fresh_rebuild {
            return Err(StoreError::Busy(format!(
                "site {site_id}: a fresh fleet clustering holds {held} observations but the database {}; retry",
                site.observation_count
            )));
        }
        tracing::warn!(
            site_id,
            held,
            stored = site.observation_count,
            "fleet clustering disagreed with the database; rebuilding it"
        );
    }
    unreachable!("the second pass returns")
}
