//! The site's alarm journal as typed events: what consolidation, a recluster, a severity
//! change or a person's status change tells SCADA, built as values and serialised once (by
//! the store) into the payload the alarms endpoint serves (docs/SCADA.md).
//!
//! The payload's shape is the journal's contract: each [`EventDetail`] variant serialises
//! to the same fields, with the grade (`class`, `coa`, `severity`, `temp_peak_c`) flattened
//! beside what caused the event.

use crate::alarm::AlarmEvent;
use crate::evidence::EvidenceState;
use crate::merge::DefectSummary;
use crate::taxonomy::{ClassOfAbnormality, DefectClass};
use serde::Serialize;

/// The journal's event names (docs/SCADA.md gives their codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JournalKind {
    /// A defect to act on: new, reopened, or no longer transient.
    Raised,
    /// Its class of abnormality got worse.
    Escalated,
    /// Something an operator reads changed (class, a better CoA, heat, evidence, status).
    Updated,
    /// Nothing to act on any more (resolved, false positive, transient).
    Cleared,
    /// The defect is now part of another.
    Merged,
    /// A webhook was disabled after repeated failed deliveries (no defect: docs/WEBHOOKS.md).
    WebhookDisabled,
}

impl JournalKind {
    /// The name stored in the journal.
    pub fn name(self) -> &'static str {
        match self {
            JournalKind::Raised => "raised",
            JournalKind::Escalated => "escalated",
            JournalKind::Updated => "updated",
            JournalKind::Cleared => "cleared",
            JournalKind::Merged => "merged",
            JournalKind::WebhookDisabled => "webhook_disabled",
        }
    }
}

impl From<AlarmEvent> for JournalKind {
    fn from(e: AlarmEvent) -> Self {
        match e {
            AlarmEvent::Raised => JournalKind::Raised,
            AlarmEvent::Escalated => JournalKind::Escalated,
            AlarmEvent::Updated => JournalKind::Updated,
        }
    }
}

/// How bad a defect is, as every event that names it carries it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Grade {
    /// The class's name.
    pub class: &'static str,
    /// The CoA, 1 to 3.
    pub coa: u8,
    /// `none`, `thermal` or `safety`.
    pub severity: &'static str,
    /// The peak temperature seen, °C.
    pub temp_peak_c: Option<f64>,
}

impl Grade {
    /// A defect's grade from its class, CoA and peak temperature.
    pub fn new(class: DefectClass, coa: ClassOfAbnormality, temp_peak_c: Option<f64>) -> Self {
        Grade {
            class: class.name(),
            coa: coa.number(),
            severity: coa.severity(),
            temp_peak_c,
        }
    }

    /// The grade of a summarised defect.
    pub fn of(s: &DefectSummary) -> Self {
        Grade::new(s.class, s.coa, s.temp_peak_c)
    }
}

/// Why the defect's membership was derived again without a new sighting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rederivation {
    /// `pvfleet recluster` or a layout import.
    Recluster,
    /// The migration to per-UAV, per-site defect ids.
    IdScheme,
}

/// What caused an event, and what it says.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum EventDetail {
    /// A report's sightings changed the defect (new, split off, worse, hotter) or
    /// reopened it.
    Sighting {
        /// The defect's grade now.
        #[serde(flatten)]
        grade: Grade,
        /// Its sightings now.
        observations: u32,
        /// The report.
        report_id: String,
        /// The defect it was split off, when it was.
        #[serde(skip_serializing_if = "Option::is_none")]
        split_from: Option<String>,
        /// True when a resolved defect was seen again.
        #[serde(skip_serializing_if = "std::ops::Not::not")]
        reopened: bool,
    },
    /// The defect was absorbed by another.
    Merge {
        /// The absorbed defect (the event's defect).
        from: String,
        /// The survivor.
        into: String,
        /// The report whose sighting bridged both, when a report did.
        #[serde(skip_serializing_if = "Option::is_none")]
        report_id: Option<String>,
        /// Why, when no report did.
        #[serde(skip_serializing_if = "Option::is_none")]
        reason: Option<Rederivation>,
    },
    /// Its evidence state changed.
    Evidence {
        /// The state now.
        evidence: &'static str,
        /// The state before.
        evidence_was: &'static str,
        /// Its probability of being real now (none without coverage).
        p_real: Option<f64>,
        /// The report whose sightings or coverage changed it.
        report_id: String,
        /// The defect's grade, when the report touched it.
        #[serde(flatten)]
        grade: Option<Grade>,
    },
    /// Its membership was derived again (a recluster, an id migration).
    Rederived {
        /// The defect's grade now.
        #[serde(flatten)]
        grade: Grade,
        /// Its sightings now.
        observations: u32,
        /// Why.
        reason: Rederivation,
    },
    /// The site's severity thresholds changed its CoA.
    Regraded {
        /// The defect's grade now.
        #[serde(flatten)]
        grade: Grade,
        /// Its CoA before.
        from_coa: u8,
        /// Why.
        reason: &'static str,
    },
    /// A webhook stopped after repeated failed deliveries.
    WebhookDisabled {
        /// The webhook.
        webhook_id: String,
        /// Where it POSTed to.
        url: String,
        /// The delivery that failed last (`{site_id}:{seq}`).
        delivery_id: String,
        /// Its failed attempts.
        attempts: u32,
        /// Why, in words (the last failure).
        reason: String,
    },
    /// A person changed its workflow status.
    Status {
        /// The defect's grade.
        #[serde(flatten)]
        grade: Grade,
        /// The status now.
        status: String,
        /// The status before.
        from_status: String,
        /// Who.
        by: String,
        /// Their comment.
        comment: Option<String>,
    },
}

/// One event of a site's alarm journal.
#[derive(Debug, Clone, PartialEq)]
pub struct JournalEvent {
    /// The event.
    pub kind: JournalKind,
    /// The defect it is about.
    pub defect_id: String,
    /// What caused it.
    pub detail: EventDetail,
}

impl JournalEvent {
    /// The payload stored beside the event (a JSON object).
    pub fn payload(&self) -> serde_json::Value {
        serde_json::to_value(&self.detail).expect("journal payloads serialise")
    }

    /// Webhook `webhook_id` (POSTing to `url`) was disabled after `attempts` failed
    /// attempts of delivery `delivery_id`, the last failing for `reason`. It names no
    /// defect: its `defect_id` is empty.
    pub fn webhook_disabled(
        webhook_id: &str,
        url: &str,
        delivery_id: &str,
        attempts: u32,
        reason: &str,
    ) -> Self {
        JournalEvent {
            kind: JournalKind::WebhookDisabled,
            defect_id: String::new(),
            detail: EventDetail::WebhookDisabled {
                webhook_id: webhook_id.to_string(),
                url: url.to_string(),
                delivery_id: delivery_id.to_string(),
                attempts,
                reason: reason.to_string(),
            },
        }
    }

    /// `from` was absorbed into `into`.
    pub fn merged(
        from: &str,
        into: &str,
        report_id: Option<&str>,
        reason: Option<Rederivation>,
    ) -> Self {
        JournalEvent {
            kind: JournalKind::Merged,
            defect_id: from.to_string(),
            detail: EventDetail::Merge {
                from: from.to_string(),
                into: into.to_string(),
                report_id: report_id.map(String::from),
                reason,
            },
        }
    }

    /// A defect whose membership was derived again.
    pub fn rederived(kind: JournalKind, s: &DefectSummary, reason: Rederivation) -> Self {
        JournalEvent {
            kind,
            defect_id: s.id.clone(),
            detail: EventDetail::Rederived {
                grade: Grade::of(s),
                observations: s.observation_count,
                reason,
            },
        }
    }

    /// An evidence state change caused by `report_id`.
    pub fn evidence(
        kind: JournalKind,
        defect_id: &str,
        (from, to): (EvidenceState, EvidenceState),
        p_real: Option<f64>,
        report_id: &str,
        grade: Option<Grade>,
    ) -> Self {
        JournalEvent {
            kind,
            defect_id: defect_id.to_string(),
            detail: EventDetail::Evidence {
                evidence: to.name(),
                evidence_was: from.name(),
                p_real,
                report_id: report_id.to_string(),
                grade,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn grade() -> Grade {
        Grade::new(
            DefectClass::HotspotSingle,
            ClassOfAbnormality::ThermalAbnormality,
            Some(71.5),
        )
    }

    #[test]
    fn a_sighting_payload_carries_the_grade_flat_and_omits_what_did_not_happen() {
        let e = EventDetail::Sighting {
            grade: grade(),
            observations: 3,
            report_id: "r1".into(),
            split_from: None,
            reopened: false,
        };
        assert_eq!(
            serde_json::to_value(&e).unwrap(),
            json!({"class": "hotspot_single", "coa": 2, "severity": "thermal",
                   "temp_peak_c": 71.5, "observations": 3, "report_id": "r1"})
        );
        let e = EventDetail::Sighting {
            grade: grade(),
            observations: 3,
            report_id: "r1".into(),
            split_from: Some("Dx".into()),
            reopened: true,
        };
        let v = serde_json::to_value(&e).unwrap();
        assert_eq!(v["split_from"], "Dx");
        assert_eq!(v["reopened"], true);
    }

    #[test]
    fn merges_name_their_cause_and_evidence_its_states() {
        let m = JournalEvent::merged("Da", "Db", None, Some(Rederivation::IdScheme));
        assert_eq!(m.kind.name(), "merged");
        assert_eq!(m.defect_id, "Da");
        assert_eq!(
            m.payload(),
            json!({"from": "Da", "into": "Db", "reason": "id_scheme"})
        );
        let e = JournalEvent::evidence(
            JournalKind::Cleared,
            "Da",
            (EvidenceState::Unconfirmed, EvidenceState::Transient),
            Some(0.04),
            "r9",
            None,
        );
        assert_eq!(
            e.payload(),
            json!({"evidence": "transient", "evidence_was": "unconfirmed", "p_real": 0.04,
                   "report_id": "r9"})
        );
        let e = JournalEvent::evidence(
            JournalKind::Updated,
            "Da",
            (EvidenceState::Probable, EvidenceState::Confirmed),
            Some(0.99),
            "r9",
            Some(grade()),
        );
        assert_eq!(e.payload()["coa"], 2);
        assert_eq!(e.payload()["evidence"], "confirmed");
    }

    #[test]
    fn status_and_regrade_payloads_keep_the_grade() {
        let s = EventDetail::Status {
            grade: grade(),
            status: "resolved".into(),
            from_status: "open".into(),
            by: "crew 4".into(),
            comment: None,
        };
        let v = serde_json::to_value(&s).unwrap();
        assert_eq!(v["status"], "resolved");
        assert_eq!(v["class"], "hotspot_single");
        assert!(v["comment"].is_null());
        let r = EventDetail::Regraded {
            grade: grade(),
            from_coa: 3,
            reason: "the site's severity thresholds changed",
        };
        assert_eq!(serde_json::to_value(&r).unwrap()["from_coa"], 3);
    }
}
