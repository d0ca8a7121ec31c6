//! Importing a site's module layout: stored in `site_modules`, every stored sighting snapped
//! to its module again, module-aware consolidation turned on (unless asked to keep plain)
//! and the site's defects re-derived.

use crate::state::AppState;
use crate::store::reports::{self, polygon_wkt};
use crate::store::{Doing, StoreError};
use pvfleet_core::layout::ModuleLayout;
use sqlx::Row;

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
    let mut tx = state
        .store
        .pool()
        .begin()
        .await
        .doing("starting the layout import")?;
    let Some(site) = reports::lock_site(&mut tx, site_id).await? else {
        return Err(StoreError::NotFound(format!(
            "site {site_id} does not exist"
        )));
    };
    sqlx::query("DELETE FROM site_modules WHERE site_id = $1")
        .bind(site_id)
        .execute(&mut *tx)
        .await
        .doing("removing the previous layout")?;
    let idx: Vec<i32> = (0..layout.modules().len() as i32).collect();
    let ids: Vec<&str> = layout.modules().iter().map(|m| m.id.as_str()).collect();
    let wkt: Vec<String> = layout
        .modules()
        .iter()
        .map(|m| polygon_wkt(&m.ring))
        .collect();
    sqlx::query(
        "INSERT INTO site_modules (site_id, module_idx, module_id, footprint)
         SELECT $1, i, m, ST_GeogFromText(w) FROM UNNEST($2::int4[], $3::text[], $4::text[]) AS x(i, m, w)",
    )
    .bind(site_id)
    .bind(&idx)
    .bind(&ids)
    .bind(&wkt)
    .execute(&mut *tx)
    .await
    .doing("storing the layout")?;
    sqlx::query("UPDATE sites SET layout_version = layout_version + 1 WHERE site_id = $1")
        .bind(site_id)
        .execute(&mut *tx)
        .await
        .doing("bumping the layout version")?;
    // Snap every stored sighting to the new layout.
    let rows = sqlx::query(
        "SELECT obs_seq, ST_Y(centroid::geometry), ST_X(centroid::geometry) FROM observations WHERE site_id = $1",
    )
    .bind(site_id)
    .fetch_all(&mut *tx)
    .await
    .doing("reading sightings to snap")?;
    let seqs: Vec<i64> = rows.iter().map(|r| r.get(0)).collect();
    let modules: Vec<Option<i32>> = rows
        .iter()
        .map(|r| {
            layout
                .locate(pvfleet_core::geodesy::LatLon::new(r.get(1), r.get(2)))
                .map(|m| m as i32)
        })
        .collect();
    sqlx::query(
        "UPDATE observations o SET module_idx = x.m FROM UNNEST($2::bigint[], $3::int4[]) AS x(s, m)
         WHERE o.site_id = $1 AND o.obs_seq = x.s",
    )
    .bind(site_id)
    .bind(&seqs)
    .bind(&modules)
    .execute(&mut *tx)
    .await
    .doing("snapping sightings to modules")?;
    tx.commit().await.doing("committing the layout import")?;
    drop(guard);
    let module_aware = site.module_aware || !keep_plain;
    let recluster = if module_aware {
        Some(crate::recluster::recluster(state, site_id, None, None, Some(true)).await?)
    } else {
        None
    };
    Ok(LayoutImport {
        modules: layout.modules().len(),
        observations_on_modules: modules.iter().filter(|m| m.is_some()).count(),
        observations: modules.len(),
        recluster,
    })
}
