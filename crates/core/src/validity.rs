//! Whether a flight's thermography counts: its capture conditions gathered over its reports
//! ([`ConditionsRange`]), overlaid with what an operator posted, and graded against a site's
//! limits ([`ValidityLimits`]) after IEC TS 62446-3 (irradiance in the module plane, wind,
//! cloud): `valid`, `marginal`, `invalid` or `unknown` ([`CaptureValidity`]). A defect's
//! capture validity is the best of the flights that saw it, so "seen only in invalid flights"
//! is `invalid`. Defaults and their sources: docs/SEVERITY.md.

use crate::report::{Conditions, Report};
use serde::{Deserialize, Serialize};
use std::fmt;

/// A flight's (or a defect's) standing under the capture conditions, worst first: the
/// order is the one "the best of several flights" takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum CaptureValidity {
    /// A measured condition was outside the site's limits.
    Invalid,
    /// The irradiance in the module plane was not measured (and nothing measured was out of
    /// limits).
    Unknown,
    /// Within the limits, but close to one of them.
    Marginal,
    /// Irradiance measured and every measured condition comfortably within the limits.
    Valid,
}

impl CaptureValidity {
    /// Every state, worst first.
    pub const ALL: [CaptureValidity; 4] = [
        CaptureValidity::Invalid,
        CaptureValidity::Unknown,
        CaptureValidity::Marginal,
        CaptureValidity::Valid,
    ];

    /// Its name in the API, the store and the exports.
    pub fn name(self) -> &'static str {
        match self {
            CaptureValidity::Invalid => "invalid",
            CaptureValidity::Unknown => "unknown",
            CaptureValidity::Marginal => "marginal",
            CaptureValidity::Valid => "valid",
        }
    }

    /// The state of a name.
    pub fn from_name(name: &str) -> Option<CaptureValidity> {
        Self::ALL.into_iter().find(|v| v.name() == name)
    }

    /// The best of several flights' states; `unknown` when there are none.
    pub fn best(states: impl IntoIterator<Item = CaptureValidity>) -> CaptureValidity {
        states.into_iter().max().unwrap_or(CaptureValidity::Unknown)
    }
}

impl fmt::Display for CaptureValidity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A site's capture-condition limits (docs/SEVERITY.md gives the defaults' sources).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValidityLimits {
    /// Below this irradiance in the module plane a flight is invalid, W/m².
    pub irradiance_min_w_m2: f64,
    /// Below this (and at or above the minimum) it is marginal, W/m².
    pub irradiance_marginal_w_m2: f64,
    /// Above this wind speed a flight is invalid, m/s.
    pub wind_max_m_s: f64,
    /// Above this (and at or below the maximum) it is marginal, m/s.
    pub wind_marginal_m_s: f64,
    /// Above this cloud cover a flight is invalid, okta.
    pub cloud_max_okta: u8,
}

impl Default for ValidityLimits {
    fn default() -> Self {
        ValidityLimits {
            irradiance_min_w_m2: 600.0,
            irradiance_marginal_w_m2: 700.0,
            wind_max_m_s: 7.8,
            wind_marginal_m_s: 4.0,
            cloud_max_okta: 2,
        }
    }
}

impl ValidityLimits {
    /// Why these limits cannot be used: `(field, message)` for each bad one.
    pub fn problems(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        let finite_in = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !finite_in(self.irradiance_min_w_m2, 0.0, 1600.0) {
            out.push((
                "irradiance_min_w_m2",
                "must be a number from 0 to 1600 W/m²".to_string(),
            ));
        }
        if !finite_in(self.irradiance_marginal_w_m2, 0.0, 1600.0)
            || self.irradiance_marginal_w_m2 < self.irradiance_min_w_m2
        {
            out.push((
                "irradiance_marginal_w_m2",
                format!(
                    "must be a number from irradiance_min_w_m2 ({}) to 1600 W/m²",
                    self.irradiance_min_w_m2
                ),
            ));
        }
        if !finite_in(self.wind_max_m_s, 0.0, 60.0) {
            out.push((
                "wind_max_m_s",
                "must be a number from 0 to 60 m/s".to_string(),
            ));
        }
        if !finite_in(self.wind_marginal_m_s, 0.0, 60.0)
            || self.wind_marginal_m_s > self.wind_max_m_s
        {
            out.push((
                "wind_marginal_m_s",
                format!(
                    "must be a number from 0 to wind_max_m_s ({}) m/s",
                    self.wind_max_m_s
                ),
            ));
        }
        if self.cloud_max_okta > 8 {
            out.push(("cloud_max_okta", "must be an okta from 0 to 8".to_string()));
        }
        out
    }
}

/// The conditions of a flight over all its reports and detections that stated any: each
/// quantity's range (the worst end is what the grade reads). Stored as JSON with the flight.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ConditionsRange {
    /// Lowest irradiance in the module plane, W/m².
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub irradiance_min_w_m2: Option<f64>,
    /// Highest irradiance in the module plane, W/m².
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub irradiance_max_w_m2: Option<f64>,
    /// Lowest air temperature, °C.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambient_min_c: Option<f64>,
    /// Highest air temperature, °C.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambient_max_c: Option<f64>,
    /// Highest wind speed, m/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wind_max_m_s: Option<f64>,
    /// Highest cloud cover, okta.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cloud_max_okta: Option<u8>,
    /// Highest module temperature, °C.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub module_temp_max_c: Option<f64>,
}

fn lower(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(x), Some(y)) => Some(x.min(y)),
        (x, y) => x.or(y),
    }
}

fn higher(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(x), Some(y)) => Some(x.max(y)),
        (x, y) => x.or(y),
    }
}

impl ConditionsRange {
    /// Whether nothing was measured.
    pub fn is_empty(&self) -> bool {
        *self == ConditionsRange::default()
    }

    /// The range of one set of conditions.
    pub fn of(c: &Conditions) -> ConditionsRange {
        ConditionsRange {
            irradiance_min_w_m2: c.irradiance_poa_w_m2,
            irradiance_max_w_m2: c.irradiance_poa_w_m2,
            ambient_min_c: c.ambient_c,
            ambient_max_c: c.ambient_c,
            wind_max_m_s: c.wind_m_s,
            cloud_max_okta: c.cloud_okta,
            module_temp_max_c: c.module_temp_c,
        }
    }

    /// What a report states: its own and its detections' conditions, and the irradiance
    /// each detection was normalised with (`irradiance_Wm2` included); `None` when it
    /// states nothing.
    pub fn of_report(r: &Report) -> Option<ConditionsRange> {
        let mut range = r.conditions.as_ref().map(Self::of).unwrap_or_default();
        for d in &r.detections {
            if let Some(c) = &d.conditions {
                range = range.union(&Self::of(c));
            }
            let e = r.irradiance_for(d);
            range.irradiance_min_w_m2 = lower(range.irradiance_min_w_m2, e);
            range.irradiance_max_w_m2 = higher(range.irradiance_max_w_m2, e);
        }
        if r.detections.is_empty() {
            let e = r.irradiance_wm2;
            range.irradiance_min_w_m2 = lower(range.irradiance_min_w_m2, e);
            range.irradiance_max_w_m2 = higher(range.irradiance_max_w_m2, e);
        }
        (!range.is_empty()).then_some(range)
    }

    /// Both ranges together.
    pub fn union(&self, o: &ConditionsRange) -> ConditionsRange {
        ConditionsRange {
            irradiance_min_w_m2: lower(self.irradiance_min_w_m2, o.irradiance_min_w_m2),
            irradiance_max_w_m2: higher(self.irradiance_max_w_m2, o.irradiance_max_w_m2),
            ambient_min_c: lower(self.ambient_min_c, o.ambient_min_c),
            ambient_max_c: higher(self.ambient_max_c, o.ambient_max_c),
            wind_max_m_s: higher(self.wind_max_m_s, o.wind_max_m_s),
            cloud_max_okta: match (self.cloud_max_okta, o.cloud_max_okta) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            },
            module_temp_max_c: higher(self.module_temp_max_c, o.module_temp_max_c),
        }
    }

    /// These conditions with an operator's measurement in place of what the reports said,
    /// quantity by quantity (a posted irradiance replaces the reported range; a quantity
    /// not posted keeps the reports').
    pub fn overlaid(&self, posted: &Conditions) -> ConditionsRange {
        let p = Self::of(posted);
        let pick = |posted: Option<f64>, reported: Option<f64>| posted.or(reported);
        ConditionsRange {
            irradiance_min_w_m2: pick(p.irradiance_min_w_m2, self.irradiance_min_w_m2),
            irradiance_max_w_m2: pick(p.irradiance_max_w_m2, self.irradiance_max_w_m2),
            ambient_min_c: pick(p.ambient_min_c, self.ambient_min_c),
            ambient_max_c: pick(p.ambient_max_c, self.ambient_max_c),
            wind_max_m_s: pick(p.wind_max_m_s, self.wind_max_m_s),
            cloud_max_okta: p.cloud_max_okta.or(self.cloud_max_okta),
            module_temp_max_c: pick(p.module_temp_max_c, self.module_temp_max_c),
        }
    }
}

/// A flight's grade and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Assessment {
    /// The grade.
    pub validity: CaptureValidity,
    /// One line per limit crossed or approached, worst first (empty when `valid`, and
    /// naming the missing irradiance when `unknown`).
    pub reasons: Vec<String>,
}

/// Grades conditions against limits: `invalid` when a measured quantity is outside a limit;
/// else `unknown` without a measured irradiance; else `marginal` when one is within its
/// margin; else `valid`. Quantities not measured (wind, cloud) do not lower the grade.
pub fn assess(c: &ConditionsRange, limits: &ValidityLimits) -> Assessment {
    let mut invalid = Vec::new();
    let mut marginal = Vec::new();
    if let Some(e) = c.irradiance_min_w_m2 {
        if e < limits.irradiance_min_w_m2 {
            invalid.push(format!(
                "irradiance {e} W/m² below the minimum of {} W/m²",
                limits.irradiance_min_w_m2
            ));
        } else if e < limits.irradiance_marginal_w_m2 {
            marginal.push(format!(
                "irradiance {e} W/m² below {} W/m²",
                limits.irradiance_marginal_w_m2
            ));
        }
    }
    if let Some(w) = c.wind_max_m_s {
        if w > limits.wind_max_m_s {
            invalid.push(format!(
                "wind {w} m/s above the maximum of {} m/s",
                limits.wind_max_m_s
            ));
        } else if w > limits.wind_marginal_m_s {
            marginal.push(format!(
                "wind {w} m/s above {} m/s",
                limits.wind_marginal_m_s
            ));
        }
    }
    if let Some(o) = c.cloud_max_okta {
        if o > limits.cloud_max_okta {
            invalid.push(format!(
                "cloud cover {o} okta above the maximum of {} okta",
                limits.cloud_max_okta
            ));
        }
    }
    let validity = if !invalid.is_empty() {
        CaptureValidity::Invalid
    } else if c.irradiance_min_w_m2.is_none() {
        invalid.push("no irradiance in the module plane was measured".to_string());
        CaptureValidity::Unknown
    } else if !marginal.is_empty() {
        CaptureValidity::Marginal
    } else {
        CaptureValidity::Valid
    };
    invalid.extend(marginal);
    Assessment {
        validity,
        reasons: invalid,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn measured(e: Option<f64>, wind: Option<f64>, cloud: Option<u8>) -> ConditionsRange {
        ConditionsRange::of(&Conditions {
            irradiance_poa_w_m2: e,
            wind_m_s: wind,
            cloud_okta: cloud,
            ..Default::default()
        })
    }

    #[test]
    fn the_default_limits_grade_as_documented() {
        let l = ValidityLimits::default();
        let g = |e, w, c| assess(&measured(e, w, c), &l).validity;
        assert_eq!(g(Some(850.0), Some(2.0), Some(1)), CaptureValidity::Valid);
        assert_eq!(g(Some(850.0), None, None), CaptureValidity::Valid);
        assert_eq!(g(Some(650.0), None, None), CaptureValidity::Marginal);
        assert_eq!(g(Some(850.0), Some(5.0), None), CaptureValidity::Marginal);
        assert_eq!(g(Some(599.0), None, None), CaptureValidity::Invalid);
        assert_eq!(g(Some(850.0), Some(9.0), None), CaptureValidity::Invalid);
        assert_eq!(g(Some(850.0), None, Some(3)), CaptureValidity::Invalid);
        assert_eq!(g(None, Some(2.0), Some(0)), CaptureValidity::Unknown);
        // Out of limits is invalid even without irradiance.
        assert_eq!(g(None, Some(12.0), None), CaptureValidity::Invalid);
        // At the limits themselves: in.
        assert_eq!(
            g(Some(600.0), Some(7.8), Some(2)),
            CaptureValidity::Marginal
        );
        assert_eq!(g(Some(700.0), Some(4.0), Some(2)), CaptureValidity::Valid);
    }

    #[test]
    fn reasons_name_each_limit_worst_first() {
        let a = assess(
            &measured(Some(550.0), Some(5.0), Some(4)),
            &ValidityLimits::default(),
        );
        assert_eq!(a.validity, CaptureValidity::Invalid);
        assert_eq!(a.reasons.len(), 3);
        assert!(a.reasons[0].starts_with("irradiance 550 W/m² below the minimum"));
        assert!(a.reasons[1].starts_with("cloud cover 4 okta"));
        assert!(a.reasons[2].starts_with("wind 5 m/s above 4 m/s"));
        let u = assess(&measured(None, None, None), &ValidityLimits::default());
        assert_eq!(u.validity, CaptureValidity::Unknown);
        assert_eq!(
            u.reasons,
            ["no irradiance in the module plane was measured"]
        );
    }

    #[test]
    fn a_posted_measurement_replaces_the_reported_quantity_only() {
        let reported = measured(Some(500.0), Some(3.0), None);
        let posted = Conditions {
            irradiance_poa_w_m2: Some(820.0),
            ..Default::default()
        };
        let e = reported.overlaid(&posted);
        assert_eq!(e.irradiance_min_w_m2, Some(820.0));
        assert_eq!(e.irradiance_max_w_m2, Some(820.0));
        assert_eq!(e.wind_max_m_s, Some(3.0));
        assert_eq!(
            assess(&e, &ValidityLimits::default()).validity,
            CaptureValidity::Valid
        );
    }

    #[test]
    fn a_defect_takes_the_best_of_its_flights() {
        use CaptureValidity::*;
        assert_eq!(CaptureValidity::best([]), Unknown);
        assert_eq!(CaptureValidity::best([Invalid, Invalid]), Invalid);
        assert_eq!(CaptureValidity::best([Invalid, Unknown]), Unknown);
        assert_eq!(CaptureValidity::best([Invalid, Valid, Marginal]), Valid);
        for v in CaptureValidity::ALL {
            assert_eq!(CaptureValidity::from_name(v.name()), Some(v));
        }
    }

    #[test]
    fn limits_out_of_order_are_named() {
        let l = ValidityLimits {
            irradiance_marginal_w_m2: 500.0,
            wind_marginal_m_s: 9.0,
            cloud_max_okta: 9,
            ..Default::default()
        };
        let names: Vec<&str> = l.problems().iter().map(|p| p.0).collect();
        assert_eq!(
            names,
            [
                "irradiance_marginal_w_m2",
                "wind_marginal_m_s",
                "cloud_max_okta"
            ]
        );
        assert!(ValidityLimits::default().problems().is_empty());
    }

    fn range() -> impl Strategy<Value = ConditionsRange> {
        (
            proptest::option::of(100.0..1400.0f64),
            proptest::option::of(0.0..15.0f64),
            proptest::option::of(0u8..=8),
        )
            .prop_map(|(e, w, c)| measured(e, w, c))
    }

    proptest! {
        #[test]
        fn gathering_is_order_free_and_never_improves_a_flight(
            parts in proptest::collection::vec(range(), 1..8),
            shift in 0usize..8,
        ) {
            let l = ValidityLimits::default();
            let fold = |xs: &[ConditionsRange]| xs.iter().fold(ConditionsRange::default(), |a, b| a.union(b));
            let all = fold(&parts);
            let mut rotated = parts.clone();
            rotated.rotate_left(shift % parts.len());
            prop_assert_eq!(&fold(&rotated), &all);
            // More measurements of a flight can only show it worse, never better (except
            // that a first irradiance turns "unknown" into a grade).
            let first = assess(&parts[0], &l).validity;
            let whole = assess(&all, &l).validity;
            if first != CaptureValidity::Unknown && whole != CaptureValidity::Unknown {
                prop_assert!(whole <= first);
            }
        }
    }
}
