//! Changing a site's severity settings (ΔT thresholds, rated module power): stored under
//! the site's lock, every live defect regraded, and each CoA that changed journalled
//! (`escalated` when worse, `updated` when better), so SCADA follows.

use crate::fleet::consolidation::SiteConsolidation;
use crate::state::AppState;
use crate::store::{SiteTx, StoreError};
use pvfleet_core::journal::{EventDetail, Grade, JournalEvent, JournalKind};
use pvfleet_core::taxonomy::{DefectClass, SeverityThresholds};
use pvfleet_core::validity::ValidityLimits;

/// The settings to change (`None`: keep).
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SeveritySettings {
    /// ΔT from which a hot spot is CoA 2, K.
    pub coa2_delta_t_k: Option<f64>,
    /// ΔT from which any fault is CoA 3, K.
    pub coa3_delta_t_k: Option<f64>,
    /// Rated power of one module, W.
    pub module_power_w: Option<f64>,
    /// The capture-condition limits flights are graded by (members not given are kept).
    pub capture_limits: Option<CaptureLimitsChange>,
}

/// A change of a site's capture-condition limits (`None`: keep).
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CaptureLimitsChange {
    /// Below this irradiance in the module plane a flight is invalid, W/m² (default 600).
    pub irradiance_min_w_m2: Option<f64>,
    /// Below this it is marginal, W/m² (default 700).
    pub irradiance_marginal_w_m2: Option<f64>,
    /// Above this wind speed a flight is invalid, m/s (default 7.8: 28 km/h).
    pub wind_max_m_s: Option<f64>,
    /// Above this it is marginal, m/s (default 4).
    pub wind_marginal_m_s: Option<f64>,
    /// Above this cloud cover a flight is invalid, okta (default 2).
    pub cloud_max_okta: Option<u8>,
}

/// A site's capture-condition limits (docs/SEVERITY.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct CaptureLimits {
    /// Below this irradiance in the module plane a flight is invalid, W/m².
    pub irradiance_min_w_m2: f64,
    /// Below this it is marginal, W/m².
    pub irradiance_marginal_w_m2: f64,
    /// Above this wind speed a flight is invalid, m/s.
    pub wind_max_m_s: f64,
    /// Above this it is marginal, m/s.
    pub wind_marginal_m_s: f64,
    /// Above this cloud cover a flight is invalid, okta.
    pub cloud_max_okta: u8,
}

impl From<ValidityLimits> for CaptureLimits {
    fn from(l: ValidityLimits) -> Self {
        CaptureLimits {
            irradiance_min_w_m2: l.irradiance_min_w_m2,
            irradiance_marginal_w_m2: l.irradiance_marginal_w_m2,
            wind_max_m_s: l.wind_max_m_s,
            wind_marginal_m_s: l.wind_marginal_m_s,
            cloud_max_okta: l.cloud_max_okta,
        }
    }
}

impl CaptureLimitsChange {
    /// `limits` with this change applied.
    fn applied_to(&self, l: ValidityLimits) -> ValidityLimits {
        ValidityLimits {
            irradiance_min_w_m2: self.irradiance_min_w_m2.unwrap_or(l.irradiance_min_w_m2),
            irradiance_marginal_w_m2: self
                .irradiance_marginal_w_m2
                .unwrap_or(l.irradiance_marginal_w_m2),
            wind_max_m_s: self.wind_max_m_s.unwrap_or(l.wind_max_m_s),
            wind_marginal_m_s: self.wind_marginal_m_s.unwrap_or(l.wind_marginal_m_s),
            cloud_max_okta: self.cloud_max_okta.unwrap_or(l.cloud_max_okta),
        }
    }
}

/// What a change did.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Regrade {
    /// The thresholds now in force: `coa2_delta_t_k`, `coa3_delta_t_k`.
    #[schema(value_type = Object)]
    pub thresholds: SeverityThresholds,
    /// The rated module power now in force, W.
    pub module_power_w: f64,
    /// Live defects looked at.
    pub defects: usize,
    /// Those whose CoA got worse.
    pub escalated: usize,
    /// Those whose CoA got better.
    pub eased: usize,
    /// The capture-condition limits now in force.
    pub capture_limits: CaptureLimits,
    /// Flights whose grade changed with new limits.
    pub flights_regraded: usize,
    /// Defects whose capture validity was re-derived.
    pub defects_regraded: usize,
}

/// Why a change was refused.
#[derive(Debug, thiserror::Error)]
pub enum SeverityError {
    /// A value does not make sense: the field's JSON pointer and why.
    #[error("{0}: {1}")]
    Invalid(String, String),
    /// The database failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Applies `s` to the site and regrades its defects, in one transaction.
pub async fn set_site_severity(
    state: &AppState,
    site_id: &str,
    s: &SeveritySettings,
) -> Result<Regrade, SeverityError> {
    if let Some(w) = s.module_power_w {
        if !(w > 0.0 && w <= 5000.0) {
            return Err(SeverityError::Invalid(
                "/module_power_w".into(),
                format!("must be within (0, 5000] W, got {w}"),
            ));
        }
    }
    // The site's consolidation lock: a report consolidated meanwhile grades with the new
    // thresholds or is regraded here, never neither.
    let Some(mut c) = SiteConsolidation::open(state, site_id).await? else {
        return Err(StoreError::NotFound(format!("site {site_id} does not exist")).into());
    };
    let site = c.site().clone();
    let tx = c.tx();
    let thresholds = SeverityThresholds {
        coa2_delta_t_k: s.coa2_delta_t_k.unwrap_or(site.severity.coa2_delta_t_k),
        coa3_delta_t_k: s.coa3_delta_t_k.unwrap_or(site.severity.coa3_delta_t_k),
    };
    thresholds.validate().map_err(|m| {
        let field = if s.coa3_delta_t_k.is_some() && s.coa2_delta_t_k.is_none() {
            "/coa3_delta_t_k"
        } else {
            "/coa2_delta_t_k"
        };
        SeverityError::Invalid(field.into(), m)
    })?;
    let limits = match &s.capture_limits {
        Some(change) => {
            let l = change.applied_to(site.validity);
            if let Some((field, m)) = l.problems().into_iter().next() {
                return Err(SeverityError::Invalid(
                    format!("/capture_limits/{field}"),
                    m,
                ));
            }
            Some(l)
        }
        None => None,
    };
    let power = tx
        .save_severity(
            site_id,
            thresholds.coa2_delta_t_k,
            thresholds.coa3_delta_t_k,
            s.module_power_w,
        )
        .await?;
    let rows = tx.live_grades(site_id).await?;
    let mut coas = Vec::new();
    let mut events = Vec::new();
    let (mut escalated, mut eased) = (0, 0);
    for row in &rows {
        let class = DefectClass::from_label(&row.class);
        let new = thresholds.grade(class, row.delta_t_k);
        let old = row.coa;
        if new.number() as i16 == old {
            continue;
        }
        let worse = new.number() as i16 > old;
        if worse {
            escalated += 1;
        } else {
            eased += 1;
        }
        events.push(JournalEvent {
            kind: if worse {
                JournalKind::Escalated
            } else {
                JournalKind::Updated
            },
            defect_id: row.defect_id.clone(),
            detail: EventDetail::Regraded {
                grade: Grade::new(class, new, row.temp_peak_c),
                from_coa: old.clamp(0, 255) as u8,
                reason: "the site's severity thresholds changed",
            },
        });
        coas.push((row.defect_id.clone(), new.number() as i16));
    }
    tx.set_coas(site_id, &coas).await?;
    let (flights_regraded, defects_regraded) = match &limits {
        Some(l) => crate::fleet::capture::apply_limits(tx, site_id, l).await?,
        None => (0, 0),
    };
    c.journal(events);
    c.commit().await?;
    Ok(Regrade {
        thresholds,
        module_power_w: power,
        defects: rows.len(),
        escalated,
        eased,
        capture_limits: limits.unwrap_or(site.validity).into(),
        flights_regraded,
        defects_regraded,
    })
}
