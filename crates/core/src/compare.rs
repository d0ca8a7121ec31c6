//! Comparing two inspections of a site (docs/INSPECTIONS.md): what became of each defect
//! between an earlier inspection `a` and a later `b`: `new`, `persisting`, `worsened` (ΔT up
//! by at least a set step, or the CoA up), `improved`, `resolved` (looked at in `b` and not
//! seen) or `not_covered` (seen in `a`, and `b` did not look there). Pure.

use crate::taxonomy::{DefectClass, SeverityThresholds};

/// What became of a defect between two inspections.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Change {
    /// Seen in `b`, not in `a`.
    New,
    /// Seen in both, ΔT and CoA within the step.
    Persisting,
    /// Seen in both, ΔT up by the step or more, or the CoA up.
    Worsened,
    /// Seen in both, ΔT down by the step or more, or the CoA down.
    Improved,
    /// Seen in `a`, and `b` looked at its place without seeing it.
    Resolved,
    /// Seen in `a`, and `b` did not look at its place.
    NotCovered,
}

impl Change {
    /// Every change, in the order answers list them.
    pub const ALL: [Change; 6] = [
        Change::New,
        Change::Persisting,
        Change::Worsened,
        Change::Improved,
        Change::Resolved,
        Change::NotCovered,
    ];

    /// Its name in answers.
    pub fn name(self) -> &'static str {
        match self {
            Change::New => "new",
            Change::Persisting => "persisting",
            Change::Worsened => "worsened",
            Change::Improved => "improved",
            Change::Resolved => "resolved",
            Change::NotCovered => "not_covered",
        }
    }

    /// The change of a name.
    pub fn from_name(name: &str) -> Option<Change> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// A defect as one inspection saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seen {
    /// Its highest ΔT among that inspection's sightings, K (none without a reference
    /// temperature).
    pub delta_t_k: Option<f64>,
}

/// The ΔT step that counts as worse or better by default, K.
pub const DEFAULT_STEP_K: f64 = 5.0;

/// What became of a defect of class `class`: seen in `a` and `b` as given, `covered_in_b`
/// whether `b` imaged its place (a sighting in `b` counts as covering), graded under the
/// site's thresholds. `None` when neither inspection saw it.
pub fn classify(
    class: DefectClass,
    a: Option<Seen>,
    b: Option<Seen>,
    covered_in_b: bool,
    thresholds: &SeverityThresholds,
    step_k: f64,
) -> Option<Change> {
    Some(match (a, b) {
        (None, None) => return None,
        (None, Some(_)) => Change::New,
        (Some(_), None) if covered_in_b => Change::Resolved,
        (Some(_), None) => Change::NotCovered,
        (Some(a), Some(b)) => {
            let (ca, cb) = (
                thresholds.grade(class, a.delta_t_k).number(),
                thresholds.grade(class, b.delta_t_k).number(),
            );
            let rise = match (a.delta_t_k, b.delta_t_k) {
                (Some(x), Some(y)) => y - x,
                _ => 0.0,
            };
            if cb > ca || rise >= step_k {
                Change::Worsened
            } else if cb < ca || -rise >= step_k {
                Change::Improved
            } else {
                Change::Persisting
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn seen(dt: Option<f64>) -> Option<Seen> {
        Some(Seen { delta_t_k: dt })
    }

    #[test]
    fn each_change_as_documented() {
        let t = SeverityThresholds::default();
        let c = |a, b, cov| classify(DefectClass::HotspotSingle, a, b, cov, &t, 5.0);
        assert_eq!(c(None, None, true), None);
        assert_eq!(c(None, seen(Some(12.0)), true), Some(Change::New));
        assert_eq!(c(seen(Some(12.0)), None, true), Some(Change::Resolved));
        assert_eq!(c(seen(Some(12.0)), None, false), Some(Change::NotCovered));
        assert_eq!(
            c(seen(Some(12.0)), seen(Some(15.0)), true),
            Some(Change::Persisting)
        );
        assert_eq!(
            c(seen(Some(12.0)), seen(Some(17.0)), true),
            Some(Change::Worsened)
        );
        assert_eq!(
            c(seen(Some(20.0)), seen(Some(14.9)), true),
            Some(Change::Improved)
        );
        // The CoA crossing a threshold counts even by less than the step: 38 → 41 K is
        // thermal → safety.
        assert_eq!(
            c(seen(Some(38.0)), seen(Some(41.0)), true),
            Some(Change::Worsened)
        );
        assert_eq!(
            c(seen(Some(11.0)), seen(Some(8.0)), true),
            Some(Change::Improved)
        );
        // Without ΔT on one side there is no rise to measure: the class default on both.
        assert_eq!(
            c(seen(None), seen(Some(30.0)), true),
            Some(Change::Persisting)
        );
    }

    proptest! {
        #[test]
        fn swapping_the_inspections_swaps_worse_and_better(
            a in 0.0..80.0f64, b in 0.0..80.0f64,
        ) {
            let t = SeverityThresholds::default();
            let c = |x: f64, y: f64| classify(DefectClass::HotspotSingle, seen(Some(x)), seen(Some(y)), true, &t, 5.0).unwrap();
            let (ab, ba) = (c(a, b), c(b, a));
            let mirrored = match ab {
                Change::Worsened => Change::Improved,
                Change::Improved => Change::Worsened,
                other => other,
            };
            prop_assert_eq!(ba, mirrored);
        }
    }
}
