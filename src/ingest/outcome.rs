//! What ingest answers: a report stored (its detections' defects) or why it was not, and
//! how it came. Both transports answer from these values.

use crate::store::StoreError;
use pvfleet_core::fleet::AssignmentStatus;
use pvfleet_core::report::Rejection;
use serde::{Deserialize, Serialize};

/// How a report arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// `POST /api/v1/reports`.
    Http,
    /// The MQTT reports topic.
    Mqtt,
    /// The command line.
    Cli,
}

impl Transport {
    /// The name stored and used as a metrics label.
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Http => "http",
            Transport::Mqtt => "mqtt",
            Transport::Cli => "cli",
        }
    }
}

/// A report that is stored: just now, or earlier (a replay).
#[derive(Debug, Clone, PartialEq)]
pub struct Accepted {
    /// True when the report was already stored and nothing new was written.
    pub duplicate: bool,
    /// The answer both transports give.
    pub result: IngestResult,
}

/// Whether the answer is the report's first or a replay's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReportState {
    /// Stored just now (HTTP 201).
    Stored,
    /// Stored earlier; nothing new written (HTTP 200).
    Duplicate,
}

/// What happened to each detection of a stored report: the answer to `POST
/// /api/v1/reports` and the MQTT ack, stored with the report so a replay gets it again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct IngestResult {
    /// The report id (sent or derived).
    pub report_id: String,
    /// Site.
    pub site_id: String,
    /// UAV.
    pub uav: String,
    /// `stored` (201) or `duplicate` (200, a replay).
    pub status: ReportState,
    /// Its place in the site's consolidation order.
    pub consolidation_seq: i64,
    /// Per detection, in the report's order.
    pub detections: Vec<Assignment>,
    /// Defects this report merged.
    pub merges: Vec<DefectPair>,
    /// Defects split off an existing one by the statistical split (`from` keeps the rest,
    /// `into` is the part now a defect of its own; empty in answers stored before the
    /// split existed).
    #[serde(default)]
    pub splits: Vec<DefectPair>,
}

/// A detection's defect.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Assignment {
    /// The detection id.
    pub id: String,
    /// Its defect.
    pub defect_id: String,
    /// `new`, `joined` or `merged`.
    #[schema(value_type = String, example = "new")]
    pub assignment: AssignmentStatus,
}

/// Two defects: one became part of the other (a merge), or one was split off the other.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[schema(as = Merge)]
pub struct DefectPair {
    /// The absorbed defect (a merge) or the one that keeps the rest (a split).
    pub from: String,
    /// The survivor (a merge) or the part split off (a split).
    pub into: String,
}

/// Why a report was not stored.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The report is invalid; it will never become valid.
    #[error(transparent)]
    Invalid(#[from] Rejection),
    /// The caller may not send this report.
    #[error("{0}")]
    Forbidden(String),
    /// The same report id was stored earlier with different content.
    #[error("report {report_id} of UAV {uav} was already stored with different content")]
    Conflict {
        /// The report id.
        report_id: String,
        /// The UAV.
        uav: String,
    },
    /// The database failed; the report may be sent again.
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl IngestError {
    /// The metrics reason of a refusal.
    pub fn reason(&self) -> &'static str {
        match self {
            IngestError::Invalid(r) => r.primary_kind().as_str(),
            IngestError::Forbidden(_) => "forbidden",
            IngestError::Conflict { .. } => "conflict",
            IngestError::Store(_) => "store",
        }
    }
}
