//! An operator's measurement of a flight's capture conditions (a pyranometer, the plant's
//! met station), posted through the API: stored with the flight, the flight graded again,
//! and the defects it saw re-derived ([`crate::fleet::capture`]), under the site's lock.

use crate::fleet::consolidation::SiteConsolidation;
use crate::state::AppState;
use crate::store::{FlightConditionsRow, SiteTx, StoreError};
use pvfleet_core::report::Conditions;

/// What posting a flight's conditions did.
#[derive(Debug)]
pub struct Posted {
    /// The flights of that label (one per UAV), as now stored.
    pub flights: Vec<FlightConditionsRow>,
    /// Defects whose validity was re-derived.
    pub defects_regraded: usize,
}

/// Stores an operator's measurement of a flight's conditions (every UAV's flight of that
/// label, or one UAV's), regrades the flights and their defects, in one transaction under
/// the site's lock. `NotFound` when the site or the flight does not exist.
pub async fn post_conditions(
    state: &AppState,
    site_id: &str,
    flight_id: &str,
    uav_id: Option<&str>,
    posted: &Conditions,
    actor: &str,
) -> Result<Posted, StoreError> {
    let Some(mut c) = SiteConsolidation::open(state, site_id).await? else {
        return Err(StoreError::NotFound(format!(
            "site {site_id} does not exist"
        )));
    };
    let limits = c.site().validity;
    let tx = c.tx();
    let rows = tx.flight_conditions(site_id, flight_id, uav_id).await?;
    if rows.is_empty() {
        return Err(StoreError::NotFound(match uav_id {
            Some(u) => format!("site {site_id} has no flight {flight_id:?} of UAV {u:?}"),
            None => format!("site {site_id} has no flight {flight_id:?}"),
        }));
    }
    let at = chrono::Utc::now();
    let mut changed = Vec::new();
    let mut out = Vec::with_capacity(rows.len());
    for stored in rows {
        let mut now = stored.clone();
        now.posted = Some(posted.clone());
        now.posted_at = Some(at);
        now.posted_by = Some(actor.to_string());
        now.validity = now.assess(&limits).validity;
        tx.save_flight_conditions(site_id, &now, at).await?;
        if now.validity != stored.validity {
            changed.push((now.uav_id.clone(), now.flight_id.clone()));
        }
        out.push(now);
    }
    let defects_regraded = crate::fleet::capture::regrade_defects_of(tx, site_id, &changed).await?;
    c.commit().await?;
    Ok(Posted {
        flights: out,
        defects_regraded,
    })
}
