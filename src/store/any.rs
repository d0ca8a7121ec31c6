//! [`AnyStore`], the backend chosen at start from `database_url`: PostGIS (`postgres://…`)
//! for production, or an embedded SQLite file (`sqlite://…`, the default when nothing is
//! configured), and [`AnyTx`], its transaction. The one place that names the backends.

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

/// The store chosen at start.
#[derive(Debug, Clone)]
pub enum AnyStore {
    /// PostgreSQL with PostGIS.
    Postgis(PgStore),
    /// An embedded SQLite file.
    Sqlite(SqliteStore),
}

/// The transaction of an [`AnyStore`].
pub enum AnyTx {
    /// PostgreSQL.
    Postgis(crate::store::postgres::PgTx),
    /// SQLite.
    Sqlite(crate::store::sqlite::LiteTx),
}

/// Calls the same method on whichever backend `$self` holds.
macro_rules! each {
    ($self:expr, $s:ident => $call:expr) => {
        match $self {
            AnyStore::Postgis($s) => $call,
            AnyStore::Sqlite($s) => $call,
        }
    };
}

/// Calls the same method on whichever transaction `$self` holds.
macro_rules! each_tx {
    ($self:expr, $t:ident => $call:expr) => {
        match $self {
            AnyTx::Postgis($t) => $call,
            AnyTx::Sqlite($t) => $call,
        }
    };
}

impl AnyStore {
    /// Connects to `url` (`postgres://…` or `sqlite://…`), retrying PostgreSQL for up to
    /// `wait`; a SQLite file (and its directory) is created when missing.
    pub async fn connect(
        url: &str,
        max_connections: u32,
        wait: std::time::Duration,
    ) -> Result<AnyStore, StoreError> {
        if url.starts_with("sqlite:") {
            Ok(AnyStore::Sqlite(
                SqliteStore::connect(url, max_connections).await?,
            ))
        } else {
            Ok(AnyStore::Postgis(
                PgStore::connect(url, max_connections, wait).await?,
            ))
        }
    }
}

impl AnyStore {
    /// What to change on the database server for ingest to keep its pace, if anything
    /// (PostGIS: `PgStore::autovacuum_advice`; SQLite has no server).
    pub async fn server_advice(&self) -> Option<String> {
        match self {
            AnyStore::Postgis(s) => s.autovacuum_advice().await,
            AnyStore::Sqlite(_) => None,
        }
    }

    /// The PostgreSQL pool, when this is PostGIS (benchmarks and tests that inspect rows).
    pub fn postgis_pool(&self) -> Option<&sqlx::PgPool> {
        match self {
            AnyStore::Postgis(s) => Some(s.pool()),
            AnyStore::Sqlite(_) => None,
        }
    }
}

impl Store for AnyStore {
    type Tx = AnyTx;

    fn backend(&self) -> &'static str {
        each!(self, s => s.backend())
    }
    async fn migrate(&self) -> Result<String, StoreError> {
        let version = each!(self, s => s.migrate().await)?;
        // The data step of migration 0008: re-derive legacy defect ids.
        crate::fleet::upgrade::upgrade_defect_ids(self).await?;
        Ok(version)
    }
    async fn ping(&self) -> bool {
        each!(self, s => s.ping().await)
    }
    async fn begin(&self) -> Result<AnyTx, StoreError> {
        match self {
            AnyStore::Postgis(s) => Ok(AnyTx::Postgis(s.begin().await?)),
            AnyStore::Sqlite(s) => Ok(AnyTx::Sqlite(s.begin().await?)),
        }
    }
    async fn create_site(
        &self,
        site_id: &str,
        name: &str,
        eps_m: f64,
        min_pts: i32,
    ) -> Result<Site, StoreError> {
        each!(self, s => s.create_site(site_id, name, eps_m, min_pts).await)
    }
    async fn site(&self, site_id: &str) -> Result<Option<Site>, StoreError> {
        each!(self, s => s.site(site_id).await)
    }
    async fn site_exists(&self, site_id: &str) -> Result<bool, StoreError> {
        each!(self, s => s.site_exists(site_id).await)
    }
    async fn register_uav(
        &self,
        site_id: &str,
        uav_id: &str,
        model: Option<&str>,
    ) -> Result<(), StoreError> {
        each!(self, s => s.register_uav(site_id, uav_id, model).await)
    }
    async fn insert_token(&self, t: &TokenRow<'_>) -> Result<(), StoreError> {
        each!(self, s => s.insert_token(t).await)
    }
    async fn authenticate(&self, token: &str) -> Result<Option<Principal>, StoreError> {
        each!(self, s => s.authenticate(token).await)
    }
    async fn list_tokens(&self) -> Result<Vec<TokenInfo>, StoreError> {
        each!(self, s => s.list_tokens().await)
    }
    async fn revoke_token(&self, token_id: &str) -> Result<(), StoreError> {
        each!(self, s => s.revoke_token(token_id).await)
    }
    async fn sites_with_defect_id_scheme_below(
        &self,
        scheme: i16,
    ) -> Result<Vec<String>, StoreError> {
        each!(self, s => s.sites_with_defect_id_scheme_below(scheme).await)
    }
    async fn has_tokens(&self) -> Result<bool, StoreError> {
        each!(self, s => s.has_tokens().await)
    }
    async fn prune_rejected(
        &self,
        before: chrono::DateTime<chrono::Utc>,
        keep: i64,
    ) -> Result<u64, StoreError> {
        each!(self, s => s.prune_rejected(before, keep).await)
    }
    async fn insert_rejected(
        &self,
        site_id: Option<&str>,
        uav_id: Option<&str>,
        transport: &str,
        raw: &[u8],
        reason: &str,
        problems: &Value,
    ) -> Result<(), StoreError> {
        // Kept for diagnosis, not as data: an oversized message (MQTT brings up to
        // MQTT_MAX_PACKET_BYTES) is kept as its first 64 KiB.
        let raw = &raw[..raw.len().min(REJECTED_KEPT_BYTES)];
        each!(self, s => s.insert_rejected(site_id, uav_id, transport, raw, reason, problems).await)
    }
    async fn report_status(
        &self,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Vec<(String, chrono::DateTime<chrono::Utc>, i64)>, StoreError> {
        each!(self, s => s.report_status(uav_id, report_id).await)
    }
    async fn site_detail(&self, site_id: &str) -> Result<Option<SiteDetail>, StoreError> {
        each!(self, s => s.site_detail(site_id).await)
    }
    async fn list_sites(&self, only: Option<&[String]>) -> Result<Vec<SiteItem>, StoreError> {
        each!(self, s => s.list_sites(only).await)
    }
    async fn flights(&self, site_id: &str, uav: Option<&str>) -> Result<Vec<Flight>, StoreError> {
        each!(self, s => s.flights(site_id, uav).await)
    }
    async fn uavs(&self, site_id: &str) -> Result<Vec<Uav>, StoreError> {
        each!(self, s => s.uavs(site_id).await)
    }
    async fn alarms(
        &self,
        site_id: &str,
        after_seq: i64,
        limit: i64,
    ) -> Result<Vec<AlarmEvent>, StoreError> {
        each!(self, s => s.alarms(site_id, after_seq, limit).await)
    }
    async fn scada_summary(&self, site_id: &str) -> Result<Option<ScadaSummary>, StoreError> {
        each!(self, s => s.scada_summary(site_id).await)
    }
    async fn open_defect_counts(&self) -> Result<Vec<OpenDefectCount>, StoreError> {
        each!(self, s => s.open_defect_counts().await)
    }
    async fn list_defects(&self, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError> {
        each!(self, s => s.list_defects(site_id, q).await)
    }
    async fn stream_defects(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectSummary>,
    ) -> Result<(), StoreError> {
        each!(self, s => s.stream_defects(site_id, q, out).await)
    }
    async fn stream_points(
        &self,
        site_id: &str,
        q: &DefectQuery,
        out: Sender<DefectPoint>,
    ) -> Result<(), StoreError> {
        each!(self, s => s.stream_points(site_id, q, out).await)
    }
    async fn defect_detail(
        &self,
        site_id: &str,
        defect_id: &str,
    ) -> Result<Option<(String, Result<DefectDetail, String>)>, StoreError> {
        each!(self, s => s.defect_detail(site_id, defect_id).await)
    }
    async fn sites_of(&self, defect_id: &str) -> Result<Vec<String>, StoreError> {
        each!(self, s => s.sites_of(defect_id).await)
    }
    async fn change_status(&self, c: &StatusChange<'_>) -> Result<StatusOutcome, StoreError> {
        each!(self, s => s.change_status(c).await)
    }
    async fn site_extent(&self, site_id: &str) -> Result<Option<MapBounds>, StoreError> {
        each!(self, s => s.site_extent(site_id).await)
    }
    async fn site_version(&self, site_id: &str) -> Result<Option<String>, StoreError> {
        each!(self, s => s.site_version(site_id).await)
    }
    async fn stream_modules(
        &self,
        site_id: &str,
        bounds: MapBounds,
        out: Sender<Vec<LatLon>>,
    ) -> Result<(), StoreError> {
        each!(self, s => s.stream_modules(site_id, bounds, out).await)
    }
    async fn ungroup_flights(
        &self,
        site_id: &str,
        inspection_id: &str,
        flight_id: &str,
        uav_id: Option<&str>,
    ) -> Result<u64, StoreError> {
        each!(self, s => s.ungroup_flights(site_id, inspection_id, flight_id, uav_id).await)
    }
    async fn create_webhook(&self, w: &NewWebhook<'_>) -> Result<(), StoreError> {
        each!(self, s => s.create_webhook(w).await)
    }
    async fn webhooks(&self) -> Result<Vec<WebhookInfo>, StoreError> {
        each!(self, s => s.webhooks().await)
    }
    async fn delete_webhook(&self, webhook_id: &str) -> Result<(), StoreError> {
        each!(self, s => s.delete_webhook(webhook_id).await)
    }
    async fn set_webhook_disabled(
        &self,
        webhook_id: &str,
        disabled_reason: Option<&str>,
    ) -> Result<(), StoreError> {
        each!(self, s => s.set_webhook_disabled(webhook_id, disabled_reason).await)
    }
    async fn claim_deliveries(
        &self,
        limit: i64,
        lease: std::time::Duration,
    ) -> Result<Vec<Delivery>, StoreError> {
        each!(self, s => s.claim_deliveries(limit, lease).await)
    }
    async fn delivery_done(&self, d: &Delivery, status: u16) -> Result<(), StoreError> {
        each!(self, s => s.delivery_done(d, status).await)
    }
    async fn delivery_failed(
        &self,
        d: &Delivery,
        status: Option<u16>,
        error: &str,
        retry_at: Option<chrono::DateTime<chrono::Utc>>,
    ) -> Result<(), StoreError> {
        each!(self, s => s.delivery_failed(d, status, error, retry_at).await)
    }
    async fn inspections(&self, site_id: &str) -> Result<Vec<InspectionRow>, StoreError> {
        each!(self, s => s.inspections(site_id).await)
    }
    async fn inspection_sightings(
        &self,
        site_id: &str,
        inspection_ids: &[String],
    ) -> Result<Vec<InspectionSighting>, StoreError> {
        each!(self, s => s.inspection_sightings(site_id, inspection_ids).await)
    }
    async fn inspection_coverage(
        &self,
        site_id: &str,
        inspection_id: &str,
    ) -> Result<Vec<Vec<LatLon>>, StoreError> {
        each!(self, s => s.inspection_coverage(site_id, inspection_id).await)
    }
    async fn group_flights(
        &self,
        site_id: &str,
        inspection_id: &str,
        name: Option<&str>,
        created_by: &str,
        flights: &[(String, String)],
    ) -> Result<Grouped, StoreError> {
        each!(self, s => s.group_flights(site_id, inspection_id, name, created_by, flights).await)
    }
}

impl SiteTx for AnyTx {
    async fn lock_site(&mut self, site_id: &str) -> Result<Option<LockedSite>, StoreError> {
        each_tx!(self, t => t.lock_site(site_id).await)
    }
    async fn load_layout(&mut self, site_id: &str) -> Result<Option<ModuleLayout>, StoreError> {
        each_tx!(self, t => t.load_layout(site_id).await)
    }
    async fn precheck(
        &mut self,
        site_id: &str,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Precheck, StoreError> {
        each_tx!(self, t => t.precheck(site_id, uav_id, report_id).await)
    }
    async fn observations_since(
        &mut self,
        site_id: &str,
        from_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError> {
        each_tx!(self, t => t.observations_since(site_id, from_obs_seq).await)
    }
    async fn observations_near(
        &mut self,
        site_id: &str,
        probes: &[Probe],
        tiles: Option<&[i64]>,
        before_obs_seq: i64,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        each_tx!(self, t => t.observations_near(site_id, probes, tiles, before_obs_seq).await)
    }
    async fn observations_by_seq(
        &mut self,
        site_id: &str,
        obs_seqs: &[i64],
    ) -> Result<Vec<ReplayRow>, StoreError> {
        each_tx!(self, t => t.observations_by_seq(site_id, obs_seqs).await)
    }
    async fn insert_observations(
        &mut self,
        site_id: &str,
        consolidation_seq: i64,
        rows: &[NewObservation],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.insert_observations(site_id, consolidation_seq, rows).await)
    }
    async fn record_merges(
        &mut self,
        site_id: &str,
        merges: &[(String, String)],
        reason: &str,
        report_id: Option<&str>,
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.record_merges(site_id, merges, reason, report_id).await)
    }
    async fn accumulators(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, DefectAccumulator>, StoreError> {
        each_tx!(self, t => t.accumulators(site_id, defect_ids).await)
    }
    async fn move_observations(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.move_observations(site_id, moves).await)
    }
    async fn move_hosted(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.move_hosted(site_id, moves).await)
    }
    async fn defect_members(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<Vec<(String, Observation)>, StoreError> {
        each_tx!(self, t => t.defect_members(site_id, defect_ids).await)
    }
    async fn upsert_defects(
        &mut self,
        site_id: &str,
        defects: &[(&DefectSummary, &DefectAccumulator)],
        marks: &[DefectMarks],
        evidence: &[EvidenceRow],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.upsert_defects(site_id, defects, marks, evidence).await)
    }
    async fn journal(&mut self, site_id: &str, events: &[JournalEvent]) -> Result<(), StoreError> {
        each_tx!(self, t => t.journal(site_id, events).await)
    }
    async fn reopen_resolved(
        &mut self,
        site_id: &str,
        defect_ids: &[&str],
        report_id: &str,
    ) -> Result<Vec<String>, StoreError> {
        each_tx!(self, t => t.reopen_resolved(site_id, defect_ids, report_id).await)
    }
    async fn insert_report(&mut self, r: &StoredReport<'_>) -> Result<(), StoreError> {
        each_tx!(self, t => t.insert_report(r).await)
    }
    async fn replace_layout(
        &mut self,
        site_id: &str,
        layout: &ModuleLayout,
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.replace_layout(site_id, layout).await)
    }
    async fn observation_positions(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        each_tx!(self, t => t.observation_positions(site_id).await)
    }
    async fn set_observation_modules(
        &mut self,
        site_id: &str,
        modules: &[(i64, Option<i32>)],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.set_observation_modules(site_id, modules).await)
    }
    async fn save_clustering(
        &mut self,
        site_id: &str,
        settings: &LockedSite,
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.save_clustering(site_id, settings).await)
    }
    async fn observation_defects(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<StoredAssignment>, StoreError> {
        each_tx!(self, t => t.observation_defects(site_id).await)
    }
    async fn set_observation_hosts(
        &mut self,
        site_id: &str,
        hosts: &[(i64, Option<i64>)],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.set_observation_hosts(site_id, hosts).await)
    }
    async fn save_severity(
        &mut self,
        site_id: &str,
        coa2_delta_t_k: f64,
        coa3_delta_t_k: f64,
        module_power_w: Option<f64>,
    ) -> Result<f64, StoreError> {
        each_tx!(self, t => t.save_severity(site_id, coa2_delta_t_k, coa3_delta_t_k, module_power_w).await)
    }
    async fn live_grades(&mut self, site_id: &str) -> Result<Vec<GradeRow>, StoreError> {
        each_tx!(self, t => t.live_grades(site_id).await)
    }
    async fn set_coas(&mut self, site_id: &str, coas: &[(String, i16)]) -> Result<(), StoreError> {
        each_tx!(self, t => t.set_coas(site_id, coas).await)
    }
    async fn carry_workflow(
        &mut self,
        site_id: &str,
        renames: &[(String, String)],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.carry_workflow(site_id, renames).await)
    }
    async fn set_defect_id_scheme(&mut self, site_id: &str, scheme: i16) -> Result<(), StoreError> {
        each_tx!(self, t => t.set_defect_id_scheme(site_id, scheme).await)
    }
    async fn insert_coverage(
        &mut self,
        site_id: &str,
        rows: &[CoverageRow],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.insert_coverage(site_id, rows).await)
    }
    async fn coverage_in_boxes(
        &mut self,
        site_id: &str,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<CoverageRow>, StoreError> {
        each_tx!(self, t => t.coverage_in_boxes(site_id, boxes).await)
    }
    async fn live_defects_in_box(
        &mut self,
        site_id: &str,
        bbox: [f64; 4],
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        each_tx!(self, t => t.live_defects_in_box(site_id, bbox).await)
    }
    async fn evidence_states(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, EvidenceRow>, StoreError> {
        each_tx!(self, t => t.evidence_states(site_id, defect_ids).await)
    }
    async fn set_evidence(
        &mut self,
        site_id: &str,
        rows: &[EvidenceRow],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.set_evidence(site_id, rows).await)
    }
    async fn flight_conditions(
        &mut self,
        site_id: &str,
        flight_id: &str,
        uav_id: Option<&str>,
    ) -> Result<Vec<FlightConditionsRow>, StoreError> {
        each_tx!(self, t => t.flight_conditions(site_id, flight_id, uav_id).await)
    }
    async fn graded_flights(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<FlightConditionsRow>, StoreError> {
        each_tx!(self, t => t.graded_flights(site_id).await)
    }
    async fn save_flight_conditions(
        &mut self,
        site_id: &str,
        row: &FlightConditionsRow,
        at: chrono::DateTime<chrono::Utc>,
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.save_flight_conditions(site_id, row, at).await)
    }
    async fn flight_validities(
        &mut self,
        site_id: &str,
        flight_hashes: &[u64],
    ) -> Result<HashMap<u64, CaptureValidity>, StoreError> {
        each_tx!(self, t => t.flight_validities(site_id, flight_hashes).await)
    }
    async fn defects_of_flight(
        &mut self,
        site_id: &str,
        uav_id: &str,
        flight_id: &str,
    ) -> Result<Vec<String>, StoreError> {
        each_tx!(self, t => t.defects_of_flight(site_id, uav_id, flight_id).await)
    }
    async fn set_capture_validity(
        &mut self,
        site_id: &str,
        rows: &[(String, CaptureValidity)],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.set_capture_validity(site_id, rows).await)
    }
    async fn live_defect_centroids(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        each_tx!(self, t => t.live_defect_centroids(site_id).await)
    }
    async fn set_defect_modules(
        &mut self,
        site_id: &str,
        modules: &[(String, Option<i32>)],
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.set_defect_modules(site_id, modules).await)
    }
    async fn save_validity_limits(
        &mut self,
        site_id: &str,
        limits: &ValidityLimits,
    ) -> Result<(), StoreError> {
        each_tx!(self, t => t.save_validity_limits(site_id, limits).await)
    }
    async fn commit(self) -> Result<(), StoreError> {
        each_tx!(self, t => t.commit().await)
    }
}
