//! Importing a site's module layout: stored in `site_modules`, every stored sighting snapped
//! to its module again and the site's defects re-derived: with the statistical split, the
//! layout becomes its prior; without it, module-aware linking is turned on (unless asked to
//! keep plain).

use crate::fleet::consolidation::SiteConsolidation;
use crate::state::AppState;
use crate::store::{SiteTx, StoreError};
use pvfleet_core::layout::ModuleLayout;

/// What an import did.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct LayoutImport {
    /// Modules stored.
    pub modules: usize,
    /// Stored sightings that lie on a module.
    pub observations_on_modules: usize,
    /// Stored sightings in all.
    pub observations: usize,
    /// The recluster that followed (a site with the split, or module-aware).
    pub recluster: Option<crate::recluster::ReclusterSummary>,
}

/// Replaces the site's layout (module ids as given; module order is the import order) and
/// re-derives the site's defects with it: as the split's prior when the site splits
/// clusters, else (unless `keep_plain`) by turning module-aware linking on, which recovers
/// the defects plain DBSCAN loses on neighbouring modules (docs/EVALUATION.md).
pub async fn import_layout(
    state: &AppState,
    site_id: &str,
    layout: &ModuleLayout,
    keep_plain: bool,
) -> Result<LayoutImport, StoreError> {
    let Some(mut c) = SiteConsolidation::open_rebuilding(state, site_id).await? else {
        return Err(StoreError::NotFound(format!(
            "site {site_id} does not exist"
        )));
    };
    let site = c.site().clone();
    let tx = c.tx();
    tx.replace_layout(site_id, layout).await?;
    // Snap every stored sighting to the new layout.
    let snapped: Vec<(i64, Option<i32>)> = tx
        .observation_positions(site_id)
        .await?
        .into_iter()
        .map(|(seq, p)| (seq, layout.locate(p).map(|m| m as i32)))
        .collect();
    tx.set_observation_modules(site_id, &snapped).await?;
    // Every live defect on the module its centroid lies on (a recluster below re-derives
    // them with the same rule).
    let defects: Vec<(String, Option<i32>)> = tx
        .live_defect_centroids(site_id)
        .await?
        .into_iter()
        .map(|(id, c)| (id, layout.locate(c).map(|m| m as i32)))
        .collect();
    tx.set_defect_modules(site_id, &defects).await?;
    c.commit().await?;
    // With the statistical split the layout is the split's prior (at most one defect per
    // module) and linking stays plain: module-aware linking leaves the sightings that spill
    // over a module edge as duplicate records (docs/EVALUATION.md). Without the split, the
    // import turns module-aware linking on unless asked to keep plain.
    let module_aware = site.module_aware || (!keep_plain && !site.split);
    let recluster = if module_aware || site.split {
        Some(
            crate::recluster::recluster(
                state,
                site_id,
                crate::recluster::ReclusterSettings {
                    module_aware: Some(module_aware),
                    ..Default::default()
                },
            )
            .await?,
        )
    } else {
        None
    };
    Ok(LayoutImport {
        modules: layout.modules().len(),
        observations_on_modules: snapped.iter().filter(|m| m.1.is_some()).count(),
        observations: snapped.len(),
        recluster,
    })
}
