//! The store interface every backend implements: [`Store`] (sites, UAVs, tokens, reports,
//! serving) and its transaction [`SiteTx`] (one site's consolidation), with the small
//! request types they take. Both backends pass the one conformance suite in
//! `tests/service/conformance.rs`; the service only ever talks to this interface.

use crate::auth::Principal;
use crate::store::*;
use pvfleet_core::export::svg::MapBounds;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::journal::JournalEvent;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::merge::{DefectAccumulator, DefectSummary, Observation};
use pvfleet_core::neighbourhood::Probe;
use pvfleet_core::validity::{CaptureValidity, ValidityLimits};
use serde_json::Value;
use std::collections::HashMap;
use tokio::sync::mpsc::Sender;

/// How much of a refused report's body is kept in `rejected_reports`.
pub const REJECTED_KEPT_BYTES: usize = 64 * 1024;

/// One live defect's grading inputs (what a change of the site's thresholds re-grades).
#[derive(Debug, Clone, PartialEq)]
pub struct GradeRow {
    /// The defect.
    pub defect_id: String,
    /// Its class, as stored (a canonical name).
    pub class: String,
    /// Its ΔT over the module reference, K.
    pub delta_t_k: Option<f64>,
    /// Its class of abnormality now, 1–3.
    pub coa: i16,
    /// Its peak temperature, °C.
    pub temp_peak_c: Option<f64>,
}

/// A status change asked for by an operator.
#[derive(Debug, Clone, Copy)]
pub struct StatusChange<'a> {
    /// The site.
    pub site_id: &'a str,
    /// The defect.
    pub defect_id: &'a str,
    /// The new status.
    pub to: &'a str,
    /// Refuse unless the defect is in this status now.
    pub expected: Option<&'a str>,
    /// Free text for the audit trail.
    pub comment: Option<&'a str>,
    /// Who (the token's label or id).
    pub actor: &'a str,
    /// The token used.
    pub token_id: &'a str,
    /// The workflow: whether `from → to` is allowed.
    pub allowed: fn(&str, &str) -> bool,
}

/// A store: sites, UAVs, tokens, reports, defects and the alarm journal.
///
/// Writes that consolidate a site run in a [`SiteTx`] from [`Store::begin`], which holds
/// the site's lock once [`SiteTx::lock_site`] returns.
#[allow(async_fn_in_trait)]
pub trait Store: Clone + Send + Sync + 'static {
    /// The backend's transaction.
    type Tx: SiteTx;

    /// `postgis` or `sqlite`.
    fn backend(&self) -> &'static str;
    /// Applies the schema migrations; returns the database's version line.
    async fn migrate(&self) -> Result<String, StoreError>;
    /// Whether the database answers.
    async fn ping(&self) -> bool;
    /// Starts a write transaction.
    async fn begin(&self) -> Result<Self::Tx, StoreError>;

    /// Creates a site; an existing id is a conflict.
    async fn create_site(
        &self,
        site_id: &str,
        name: &str,
        eps_m: f64,
        min_pts: i32,
    ) -> Result<Site, StoreError>;
    /// A site, if it exists.
    async fn site(&self, site_id: &str) -> Result<Option<Site>, StoreError>;
    /// Whether the site exists.
    async fn site_exists(&self, site_id: &str) -> Result<bool, StoreError> {
        Ok(self.site(site_id).await?.is_some())
    }
    /// Registers a UAV on a site (idempotent; a later model replaces the earlier).
    async fn register_uav(
        &self,
        site_id: &str,
        uav_id: &str,
        model: Option<&str>,
    ) -> Result<(), StoreError>;
    /// Stores a new token's hash and rights; every bound site must exist.
    async fn insert_token(&self, t: &TokenRow<'_>) -> Result<(), StoreError>;
    /// The principal a presented token stands for; `None` when it is unknown, wrong,
    /// revoked or expired.
    async fn authenticate(&self, token: &str) -> Result<Option<Principal>, StoreError>;
    /// Every token, newest first.
    async fn list_tokens(&self) -> Result<Vec<TokenInfo>, StoreError>;
    /// Revokes a token; an unknown id is an error.
    async fn revoke_token(&self, token_id: &str) -> Result<(), StoreError>;
    /// Whether any token exists (first start creates the admin token when none does).
    async fn has_tokens(&self) -> Result<bool, StoreError>;
    /// Sites whose defect ids follow a scheme older than `scheme`.
    async fn sites_with_defect_id_scheme_below(
        &self,
        scheme: i16,
    ) -> Result<Vec<String>, StoreError>;

    /// Keeps a refused report for diagnosis (through [`AnyStore`], at most
    /// [`REJECTED_KEPT_BYTES`] of it).
    async fn insert_rejected(
        &self,
        site_id: Option<&str>,
        uav_id: Option<&str>,
        transport: &str,
        raw: &[u8],
        reason: &str,
        problems: &Value,
    ) -> Result<(), StoreError>;
    /// Forgets refused reports received before `before`, then all but the newest `keep`;
    /// how many went.
    async fn prune_rejected(
        &self,
        before: chrono::DateTime<chrono::Utc>,
        keep: i64,
    ) -> Result<u64, StoreError>;
    /// Whether a UAV's report is stored: (site, received time, consolidation seq).
    /// Every stored report of this UAV and id, oldest first: `(site, received, seq)`. A UAV
    /// id may be registered on several sites, and report ids are unique per site and UAV.
    async fn report_status(
        &self,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Vec<(String, chrono::DateTime<chrono::Utc>, i64)>, StoreError>;

    /// One site's overview with its defect counts.
    async fn site_detail(&self, site_id: &str) -> Result<Option<SiteDetail>, StoreError>;
    /// The sites a reader may see (`None`: all).
    async fn list_sites(&self, only: Option<&[String]>) -> Result<Vec<SiteItem>, StoreError>;
    /// A site's flights (of one UAV when given), newest first.
    async fn flights(&self, site_id: &str, uav: Option<&str>) -> Result<Vec<Flight>, StoreError>;
    /// A site's inspections, oldest first.
    async fn inspections(&self, site_id: &str) -> Result<Vec<InspectionRow>, StoreError>;
    /// The live defects these inspections' flights saw, per defect and inspection, in
    /// defect order.
    async fn inspection_sightings(
        &self,
        site_id: &str,
        inspection_ids: &[String],
    ) -> Result<Vec<InspectionSighting>, StoreError>;
    /// The coverage polygons of an inspection's reports.
    async fn inspection_coverage(
        &self,
        site_id: &str,
        inspection_id: &str,
    ) -> Result<Vec<Vec<LatLon>>, StoreError>;
    /// Makes an inspection (or renames it, when `name` is given) and puts these flights
    /// (`(uav, flight)`) in it, in one transaction; nothing when a flight does not exist.
    async fn group_flights(
        &self,
        site_id: &str,
        inspection_id: &str,
        name: Option<&str>,
        created_by: &str,
        flights: &[(String, String)],
    ) -> Result<Grouped, StoreError>;
    /// Takes flights of this label (of one UAV when given) out of an inspection; how many.
    async fn ungroup_flights(
        &self,
        site_id: &str,
        inspection_id: &str,
        flight_id: &str,
        uav_id: Option<&str>,
    ) -> Result<u64, StoreError>;
    /// Creates a webhook; an existing id is a conflict.
    async fn create_webhook(&self, w: &NewWebhook<'_>) -> Result<(), StoreError>;
    /// Every webhook with its delivery counts, oldest first.
    async fn webhooks(&self) -> Result<Vec<WebhookInfo>, StoreError>;
    /// Deletes a webhook and its outbox; an unknown id is `NotFound`.
    async fn delete_webhook(&self, webhook_id: &str) -> Result<(), StoreError>;
    /// Enables a webhook again (its pending deliveries due now, their attempts counted
    /// afresh), or (`disabled_reason` given) disables it with that reason; an unknown id is
    /// `NotFound`. Enabling an enabled webhook, or disabling a disabled one, changes nothing.
    async fn set_webhook_disabled(
        &self,
        webhook_id: &str,
        disabled_reason: Option<&str>,
    ) -> Result<(), StoreError>;
    /// Claims up to `limit` due deliveries of enabled webhooks for `lease` (another
    /// replica skips them meanwhile; after it they are due again), oldest due first.
    async fn claim_deliveries(
        &self,
        limit: i64,
        lease: std::time::Duration,
    ) -> Result<Vec<Delivery>, StoreError>;
    /// Records a delivery the receiver acknowledged.
    async fn delivery_done(&self, d: &Delivery, status: u16) -> Result<(), StoreError>;
    /// Records a failed attempt: due again at `retry_at`, or (`None`) the webhook disabled
    /// with `error` as the reason.
    async fn delivery_failed(
        &self,
        d: &Delivery,
        status: Option<u16>,
        error: &str,
        retry_at: Option<chrono::DateTime<chrono::Utc>>,
    ) -> Result<(), StoreError>;
    /// A site's UAVs with what each sent.
    async fn uavs(&self, site_id: &str) -> Result<Vec<Uav>, StoreError>;
    /// Alarm-journal events after `after_seq`, oldest first, at most `limit`.
    async fn alarms(
        &self,
        site_id: &str,
        after_seq: i64,
        limit: i64,
    ) -> Result<Vec<AlarmEvent>, StoreError>;
    /// The SCADA summary, or `None` for an unknown site.
    async fn scada_summary(&self, site_id: &str) -> Result<Option<ScadaSummary>, StoreError>;
    /// Every site's open defects counted by CoA and evidence state (for `/metrics`).
    async fn open_defect_counts(&self) -> Result<Vec<OpenDefectCount>, StoreError>;

    /// A page of a site's live defects.
    async fn list_defects(&self, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError>;
    /// Sends every defect the query selects, in its order, into `out` (exports and the map
    /// stream them in constant memory). Stops quietly when the receiver is gone.
    async fn stream_defects(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectSummary>,
    ) -> Result<(), StoreError>;
    /// As [`Store::stream_defects`], each defect as a map point only (a few columns: what
    /// a browser map of 100,000 defects can take).
    async fn stream_points(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectPoint>,
    ) -> Result<(), StoreError>;
    /// A defect with its sightings, merges and audit trail; `Err(survivor)` for one merged
    /// away; `None` when unknown. With its site.
    async fn defect_detail(
        &self,
        site_id: &str,
        defect_id: &str,
    ) -> Result<Option<(String, Result<DefectDetail, String>)>, StoreError>;
    /// The sites that hold a defect (or merged record) of this id, in site order: one for
    /// every id made since ids hash the site, possibly several for a legacy id.
    async fn sites_of(&self, defect_id: &str) -> Result<Vec<String>, StoreError>;
    /// An operator's status change, with its audit entry and journal event.
    async fn change_status(&self, c: &StatusChange<'_>) -> Result<StatusOutcome, StoreError>;
    /// The extent of the site's modules, boundary and live defects.
    async fn site_extent(&self, site_id: &str) -> Result<Option<MapBounds>, StoreError>;
    /// What changes whenever anything a site's lists and exports show can change (reports
    /// consolidated, journal events, the layout, settings, thresholds, the name), as text;
    /// `None` when the site does not exist. Entity tags are made from it.
    async fn site_version(&self, site_id: &str) -> Result<Option<String>, StoreError>;
    /// Sends the footprints of the site's modules that meet `bounds` into `out`, in module
    /// order.
    async fn stream_modules(
        &self,
        site_id: &str,
        bounds: MapBounds,
        out: Sender<Vec<LatLon>>,
    ) -> Result<(), StoreError>;
}

/// The write transaction of a store: everything a report, a layout import, a recluster or a
/// severity change writes, committed together or not at all (dropping it rolls back).
#[allow(async_fn_in_trait)]
pub trait SiteTx: Send {
    /// Takes the site's lock for this transaction and reads the site.
    async fn lock_site(&mut self, site_id: &str) -> Result<Option<LockedSite>, StoreError>;
    /// The site's module layout, if it has one.
    async fn load_layout(&mut self, site_id: &str) -> Result<Option<ModuleLayout>, StoreError>;
    /// Whether the UAV is registered, and the stored hash and answer of a replay.
    async fn precheck(
        &mut self,
        site_id: &str,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Precheck, StoreError>;
    /// The site's observations from `from_obs_seq` on, in consolidation order.
    async fn observations_since(
        &mut self,
        site_id: &str,
        from_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError>;
    /// `(obs_seq, centroid)` of the site's observations before `before_obs_seq` that host
    /// none (absorbed sightings, with a `host_seq`, change no clustering) within
    /// each probe's disc (at least; each once, in no order): the store's half of
    /// [`pvfleet_core::neighbourhood::ClosureSearch`], which needs only where they are (the
    /// ones it reaches are read whole by [`SiteTx::observations_by_seq`]). `tiles`, where
    /// given, are the tiles (`pvfleet_core::neighbourhood::tile_key`) that hold the discs
    /// and were not read before: a store keyed by tile reads just these (and nothing when
    /// there are none), another reads the discs.
    async fn observations_near(
        &mut self,
        site_id: &str,
        probes: &[Probe],
        tiles: Option<&[i64]>,
        before_obs_seq: i64,
    ) -> Result<Vec<(i64, LatLon)>, StoreError>;
    /// These observations of the site (by `obs_seq`), in consolidation order.
    async fn observations_by_seq(
        &mut self,
        site_id: &str,
        obs_seqs: &[i64],
    ) -> Result<Vec<ReplayRow>, StoreError>;
    /// Inserts a report's observations.
    async fn insert_observations(
        &mut self,
        site_id: &str,
        consolidation_seq: i64,
        rows: &[NewObservation],
    ) -> Result<(), StoreError>;
    /// Records merges `(from, into)`: observations follow, rows and earlier merges point on.
    async fn record_merges(
        &mut self,
        site_id: &str,
        merges: &[(String, String)],
        reason: &str,
        report_id: Option<&str>,
    ) -> Result<(), StoreError>;
    /// The stored accumulators of the given defects (those that have one).
    async fn accumulators(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, DefectAccumulator>, StoreError>;
    /// Moves observations `(obs_seq, defect)` to other defects.
    async fn move_observations(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError>;
    /// Moves the sightings hosted by these `(obs_seq, defect)` (absorbed into them,
    /// `host_seq`) to the same defects: an absorbed sighting follows its host.
    async fn move_hosted(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError>;
    /// Every observation of the given defects, by defect id then sequence.
    async fn defect_members(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<Vec<(String, Observation)>, StoreError>;
    /// Writes defect summaries (insert or update) with each one's marks and evidence
    /// (`marks[i]` and `evidence[i]` are `defects[i]`'s), keeping operator status.
    async fn upsert_defects(
        &mut self,
        site_id: &str,
        defects: &[(&DefectSummary, &DefectAccumulator)],
        marks: &[DefectMarks],
        evidence: &[EvidenceRow],
    ) -> Result<(), StoreError>;
    /// Appends alarm events with the site's next sequence numbers.
    async fn journal(&mut self, site_id: &str, events: &[JournalEvent]) -> Result<(), StoreError>;
    /// Reopens the resolved defects among `defect_ids`, with an audit entry each.
    async fn reopen_resolved(
        &mut self,
        site_id: &str,
        defect_ids: &[&str],
        report_id: &str,
    ) -> Result<Vec<String>, StoreError>;
    /// Stores the report, its flight, and advances the site's counters.
    async fn insert_report(&mut self, r: &StoredReport<'_>) -> Result<(), StoreError>;

    /// Replaces the site's module layout and bumps its layout version.
    async fn replace_layout(
        &mut self,
        site_id: &str,
        layout: &ModuleLayout,
    ) -> Result<(), StoreError>;
    /// Every stored sighting's sequence number and centroid.
    async fn observation_positions(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, LatLon)>, StoreError>;
    /// Sets the module of sightings `(obs_seq, module_idx)`.
    async fn set_observation_modules(
        &mut self,
        site_id: &str,
        modules: &[(i64, Option<i32>)],
    ) -> Result<(), StoreError>;
    /// Saves the site's clustering settings (ε, minPts, linking, split, default σ).
    async fn save_clustering(
        &mut self,
        site_id: &str,
        settings: &LockedSite,
    ) -> Result<(), StoreError>;
    /// Every sighting's defect and host, in sequence order.
    async fn observation_defects(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<StoredAssignment>, StoreError>;
    /// Sets the host of sightings `(obs_seq, host_seq)` (`None`: indexed).
    async fn set_observation_hosts(
        &mut self,
        site_id: &str,
        hosts: &[(i64, Option<i64>)],
    ) -> Result<(), StoreError>;
    /// Saves the severity thresholds (and the module power when given); returns the power.
    async fn save_severity(
        &mut self,
        site_id: &str,
        coa2_delta_t_k: f64,
        coa3_delta_t_k: f64,
        module_power_w: Option<f64>,
    ) -> Result<f64, StoreError>;
    /// The site's live defects' grading inputs, by id.
    async fn live_grades(&mut self, site_id: &str) -> Result<Vec<GradeRow>, StoreError>;
    /// Sets defects' CoA `(defect_id, coa)`.
    async fn set_coas(&mut self, site_id: &str, coas: &[(String, i16)]) -> Result<(), StoreError>;
    /// For each `(old, new)` id pair of a renamed defect: the new defect takes the old one's
    /// workflow (status, creation time and status history).
    async fn carry_workflow(
        &mut self,
        site_id: &str,
        renames: &[(String, String)],
    ) -> Result<(), StoreError>;
    /// Records that the site's defect ids follow scheme `scheme`.
    async fn set_defect_id_scheme(&mut self, site_id: &str, scheme: i16) -> Result<(), StoreError>;
    /// Keeps a report's coverage polygons.
    async fn insert_coverage(
        &mut self,
        site_id: &str,
        rows: &[CoverageRow],
    ) -> Result<(), StoreError>;
    /// The coverage polygons whose boxes meet any of these `[min_lat, min_lon, max_lat,
    /// max_lon]` boxes (each once, in no order).
    async fn coverage_in_boxes(
        &mut self,
        site_id: &str,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<CoverageRow>, StoreError>;
    /// Live defects whose centroid lies in `[min_lat, min_lon, max_lat, max_lon]`.
    async fn live_defects_in_box(
        &mut self,
        site_id: &str,
        bbox: [f64; 4],
    ) -> Result<Vec<(String, LatLon)>, StoreError>;
    /// The stored evidence of these defects, by id (`flights_covering` as stored: 0 until
    /// first written).
    async fn evidence_states(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, EvidenceRow>, StoreError>;
    /// Writes defects' evidence.
    async fn set_evidence(&mut self, site_id: &str, rows: &[EvidenceRow])
        -> Result<(), StoreError>;
    /// The stored conditions of the flights of this label (of one UAV when given), by UAV.
    async fn flight_conditions(
        &mut self,
        site_id: &str,
        flight_id: &str,
        uav_id: Option<&str>,
    ) -> Result<Vec<FlightConditionsRow>, StoreError>;
    /// Every flight of the site with measured or posted conditions.
    async fn graded_flights(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<FlightConditionsRow>, StoreError>;
    /// Writes a flight's conditions and grade; a flight without a row yet gets one (no
    /// reports counted, first seen at `at`).
    async fn save_flight_conditions(
        &mut self,
        site_id: &str,
        row: &FlightConditionsRow,
        at: chrono::DateTime<chrono::Utc>,
    ) -> Result<(), StoreError>;
    /// The grades of those of these flights (by [`FlightConditionsRow::flight_hash`]) that
    /// have one other than `unknown`.
    async fn flight_validities(
        &mut self,
        site_id: &str,
        flight_hashes: &[u64],
    ) -> Result<HashMap<u64, CaptureValidity>, StoreError>;
    /// The live defects a flight saw.
    async fn defects_of_flight(
        &mut self,
        site_id: &str,
        uav_id: &str,
        flight_id: &str,
    ) -> Result<Vec<String>, StoreError>;
    /// Sets defects' capture validity.
    async fn set_capture_validity(
        &mut self,
        site_id: &str,
        rows: &[(String, CaptureValidity)],
    ) -> Result<(), StoreError>;
    /// Every live defect's centroid.
    async fn live_defect_centroids(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(String, LatLon)>, StoreError>;
    /// Sets defects' modules `(defect_id, module_idx)`.
    async fn set_defect_modules(
        &mut self,
        site_id: &str,
        modules: &[(String, Option<i32>)],
    ) -> Result<(), StoreError>;
    /// Saves the site's capture-condition limits.
    async fn save_validity_limits(
        &mut self,
        site_id: &str,
        limits: &ValidityLimits,
    ) -> Result<(), StoreError>;
    /// Commits.
    async fn commit(self) -> Result<(), StoreError>;
}

/// The summaries of the given defects recomputed from all their sightings (each keeps its
/// id), with their accumulators.
pub async fn summarise_defects(
    tx: &mut impl SiteTx,
    site_id: &str,
    defect_ids: &[String],
) -> Result<Vec<(DefectSummary, DefectAccumulator)>, StoreError> {
    let members = tx.defect_members(site_id, defect_ids).await?;
    let mut by_defect: std::collections::BTreeMap<String, Vec<Observation>> = Default::default();
    for (id, o) in members {
        by_defect.entry(id).or_default().push(o);
    }
    Ok(by_defect
        .into_iter()
        .map(|(id, obs)| {
            let refs: Vec<&Observation> = obs.iter().collect();
            let acc = DefectAccumulator::from_members(&refs);
            (acc.summary(&id), acc)
        })
        .collect())
}
