//! Which alarm event, if any, a change of a defect's summary is worth to SCADA.
//!
//! A re-flight re-sights most defects of a site; journalling every sighting would flood a
//! poller with events that change nothing an operator acts on. So a defect raises once,
//! escalates when its class of abnormality gets worse, and is `updated` only when its class
//! changes, its CoA improves, or its peak temperature rises by at least
//! [`TEMP_RISE_UPDATE_K`]. Observation counts and last-seen times change on the defect row
//! without an event.

use crate::merge::DefectSummary;

/// A rise of the peak temperature, in kelvin, that is worth an `updated` event.
pub const TEMP_RISE_UPDATE_K: f64 = 1.0;

/// An alarm event of the site's journal caused by consolidation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlarmEvent {
    /// A new defect.
    Raised,
    /// Its class of abnormality got worse.
    Escalated,
    /// Its class, CoA (for the better) or peak temperature changed.
    Updated,
}

impl AlarmEvent {
    /// The journal's event name.
    pub fn name(self) -> &'static str {
        match self {
            AlarmEvent::Raised => "raised",
            AlarmEvent::Escalated => "escalated",
            AlarmEvent::Updated => "updated",
        }
    }
}

/// What the defect looked like before this report.
#[derive(Debug, Clone, Copy)]
pub enum Before<'a> {
    /// It did not exist.
    New,
    /// Its summary.
    Known(&'a DefectSummary),
    /// It existed but its summary was not at hand (rebuilt from its sightings).
    Unknown,
}

/// The event a defect's new summary is worth, or `None`.
pub fn alarm_event(before: Before<'_>, now: &DefectSummary) -> Option<AlarmEvent> {
    let b = match before {
        Before::New => return Some(AlarmEvent::Raised),
        Before::Unknown => return Some(AlarmEvent::Updated),
        Before::Known(b) => b,
    };
    if now.coa > b.coa {
        return Some(AlarmEvent::Escalated);
    }
    let hotter = match (b.temp_peak_c, now.temp_peak_c) {
        (Some(t0), Some(t1)) => t1 - t0 >= TEMP_RISE_UPDATE_K,
        (None, Some(_)) => true,
        _ => false,
    };
    (now.class != b.class || now.coa < b.coa || hotter).then_some(AlarmEvent::Updated)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::merge::{merge_cluster, Observation};
    use crate::taxonomy::{ClassOfAbnormality, DefectClass};

    fn summary() -> DefectSummary {
        let o = Observation {
            site_id: "s".into(),
            report_key: "r".into(),
            detection_id: "d".into(),
            uav: "u".into(),
            flight_id: None,
            class: DefectClass::HotspotSingle,
            label: "hotspot_single".into(),
            conf: 0.9,
            temp_c: Some(60.0),
            delta_t_k: None,
            centroid: crate::geodesy::LatLon::new(49.41, 26.98),
            ring: vec![
                crate::geodesy::LatLon::new(49.41, 26.98),
                crate::geodesy::LatLon::new(49.41001, 26.98),
                crate::geodesy::LatLon::new(49.41001, 26.98001),
            ],
            captured: chrono::DateTime::UNIX_EPOCH,
            media: None,
            frames: None,
        };
        merge_cluster(&[&o])
    }

    #[test]
    fn a_new_defect_raises_and_an_unknown_past_updates() {
        let s = summary();
        assert_eq!(alarm_event(Before::New, &s), Some(AlarmEvent::Raised));
        assert_eq!(alarm_event(Before::Unknown, &s), Some(AlarmEvent::Updated));
    }

    #[test]
    fn a_plain_resighting_is_silent() {
        let b = summary();
        let mut now = b.clone();
        now.observation_count += 1;
        now.temp_peak_c = Some(60.0 + TEMP_RISE_UPDATE_K * 0.5);
        assert_eq!(alarm_event(Before::Known(&b), &now), None);
    }

    #[test]
    fn worse_coa_escalates_better_coa_class_or_heat_updates() {
        let b = summary();
        let mut now = b.clone();
        now.coa = ClassOfAbnormality::SafetyRelevant;
        assert_eq!(
            alarm_event(Before::Known(&b), &now),
            Some(AlarmEvent::Escalated)
        );
        let mut b3 = b.clone();
        b3.coa = ClassOfAbnormality::SafetyRelevant;
        assert_eq!(
            alarm_event(Before::Known(&b3), &b),
            Some(AlarmEvent::Updated)
        );
        let mut now = b.clone();
        now.class = DefectClass::Cracking;
        assert_eq!(
            alarm_event(Before::Known(&b), &now),
            Some(AlarmEvent::Updated)
        );
        let mut now = b.clone();
        now.temp_peak_c = Some(60.0 + TEMP_RISE_UPDATE_K);
        assert_eq!(
            alarm_event(Before::Known(&b), &now),
            Some(AlarmEvent::Updated)
        );
    }
}
