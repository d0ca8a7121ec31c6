//! Importing a site's module layout: stored in `site_modules`, every stored sighting snapped
//! to its module again, module-aware consolidation turned on (unless asked to keep plain)
//! and the site's defects re-derived.

use crate::state::AppState;
use crate::store::{SiteTx, Store, StoreError};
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
    /// The recluster that followed, for a module-aware site.
    pub recluster: Option<crate::recluster::ReclusterSummary>,
}

/// Replaces the site's layout (module ids as given; module order is the import order) and,
/// unless `keep_plain`, turns module-aware consolidation on: with a layout it recovers every
/// defect where plain DBSCAN loses those on neighbouring modules (docs/EVALUATION.md).
pub async fn import_layout(
    state: &AppState,
    site_id: &str,
    layout: &ModuleLayout,
    keep_plain: bool,
) -> Result<LayoutImport, StoreError> {
    let slot = state.fleets.slot(site_id);
    let mut guard = slot.lock().await;
    *guard = None;
    let mut tx = state.store.begin().await?;
    let Some(site) = tx.lock_site(site_id).await? else {
        return Err(StoreError::NotFound(format!(
            "site {site_id} does not exist"
        )));
    };
    tx.replace_layout(site_id, layout).await?;
    // Snap every stored sighting to the new layout.
    let snapped: Vec<(i64, Option<i32>)> = tx
        .observation_positions(site_id)
        .await?
        .into_iter()
        .map(|(seq, p)| (seq, layout.locate(p).map(|m| m as i32)))
        .collect();
    tx.set_observation_modules(site_id, &snapped).await?;
    tx.commit().await?;
    drop(guard);
    let module_aware = site.module_aware || !keep_plain;
    let recluster = if module_aware {
        Some(crate::recluster::recluster(state, site_id, None, None, Some(true)).await?)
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
