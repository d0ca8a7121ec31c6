//! The SQL of the dashboards' site views: sites with their counts, flights with their
//! coverage, UAVs, and the SCADA journal and summary.

use super::{Doing, StoreError};
use serde_json::Value;
use sqlx::PgPool;

/// Whether the site exists.
pub async fn site_exists(pool: &PgPool, site_id: &str) -> Result<bool, StoreError> {
    sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM sites WHERE site_id = $1)")
        .bind(site_id)
        .fetch_one(pool)
        .await
        .doing("looking up a site")
}

/// Defects that still need work: not merged away, not resolved, not a false positive.
/// Defects needing work: live, not closed by an operator, and not `transient` (glare, a
/// shadow: looked at again and not re-seen).
const OPEN: &str = "d.merged_into IS NULL AND d.status IN ('open', 'acknowledged', 'dispatched')
    AND d.evidence_state <> 'transient'";

/// One site's overview: settings, and counts of its live defects by class, severity and
/// status, with the estimated affected power of the open ones.
pub async fn site_detail(pool: &PgPool, site_id: &str) -> Result<Option<Value>, StoreError> {
    let q = format!(
        "SELECT jsonb_build_object(
            'site_id', s.site_id, 'name', s.name,
            'settings', jsonb_build_object('eps_m', s.eps_m, 'min_pts', s.min_pts, 'consolidation', s.consolidation,
                'split', s.split, 'pos_sigma_m', s.pos_sigma_m,
                'coa2_delta_t_k', s.coa2_delta_t_k, 'coa3_delta_t_k', s.coa3_delta_t_k, 'module_power_w', s.module_power_w),
            'created_at', s.created_at,
            'reports', s.consolidation_seq, 'observations', s.observation_count, 'last_alarm_seq', s.alarm_seq,
            'modules', (SELECT count(*) FROM site_modules m WHERE m.site_id = s.site_id),
            'uavs', (SELECT count(*) FROM uavs u WHERE u.site_id = s.site_id),
            'flights', (SELECT count(*) FROM flights f WHERE f.site_id = s.site_id),
            'last_report_at', (SELECT max(f.last_report_at) FROM flights f WHERE f.site_id = s.site_id),
            'defects', (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND d.merged_into IS NULL),
            'open_defects', (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
            'by_status', COALESCE((SELECT jsonb_object_agg(status, n) FROM (SELECT d.status, count(*) AS n FROM defects d
                WHERE d.site_id = s.site_id AND d.merged_into IS NULL GROUP BY d.status) x), '{{}}'),
            'open_by_class', COALESCE((SELECT jsonb_object_agg(class, n) FROM (SELECT d.class, count(*) AS n FROM defects d
                WHERE d.site_id = s.site_id AND {OPEN} GROUP BY d.class) x), '{{}}'),
            'open_by_severity', COALESCE((SELECT jsonb_object_agg(sev, n) FROM (SELECT CASE d.coa WHEN 1 THEN 'none' WHEN 2 THEN 'thermal' ELSE 'safety' END AS sev,
                count(*) AS n FROM defects d WHERE d.site_id = s.site_id AND {OPEN} GROUP BY 1) x), '{{}}'),
            'estimated_affected_kw', COALESCE((SELECT round((sum(d.power_loss_fraction) * s.module_power_w / 1000.0)::numeric, 3)
                FROM defects d WHERE d.site_id = s.site_id AND {OPEN}), 0)
         ) FROM sites s WHERE s.site_id = $1"
    );
    sqlx::query_scalar(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .fetch_optional(pool)
        .await
        .doing("reading a site")
}

/// The sites a reader may see (`None`: all), with their open-defect counts.
pub async fn list_sites(pool: &PgPool, only: Option<&[String]>) -> Result<Vec<Value>, StoreError> {
    let q = format!(
        "SELECT jsonb_build_object('site_id', s.site_id, 'name', s.name, 'reports', s.consolidation_seq,
            'open_defects', (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
            'open_safety_defects', (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN} AND d.coa = 3),
            'url', '/api/v1/sites/' || s.site_id)
         FROM sites s WHERE $1::text[] IS NULL OR s.site_id = ANY($1) ORDER BY s.site_id"
    );
    sqlx::query_scalar(sqlx::AssertSqlSafe(q))
        .bind(only)
        .fetch_all(pool)
        .await
        .doing("listing sites")
}

/// A site's flights (of one UAV when given), newest first, each with its coverage (the box
/// around its sightings and that box's area) and the defects it saw.
pub async fn flights(
    pool: &PgPool,
    site_id: &str,
    uav: Option<&str>,
) -> Result<Vec<Value>, StoreError> {
    sqlx::query_scalar(
        "SELECT jsonb_build_object('flight_id', f.flight_id, 'uav', f.uav_id,
            'first_report_at', f.first_report_at, 'last_report_at', f.last_report_at,
            'reports', f.reports, 'detections', f.detections,
            'defects', (SELECT count(DISTINCT o.defect_id) FROM reports r JOIN observations o
                ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
                WHERE r.site_id = f.site_id AND r.flight_id = f.flight_id),
            'coverage', CASE WHEN f.min_lat IS NOT NULL THEN jsonb_build_object(
                'bbox', jsonb_build_array(f.min_lon, f.min_lat, f.max_lon, f.max_lat),
                'bbox_area_m2', round(ST_Area(ST_MakeEnvelope(f.min_lon, f.min_lat, f.max_lon, f.max_lat, 4326)::geography)::numeric, 1)) END)
         FROM flights f
         WHERE f.site_id = $1 AND ($2::text IS NULL OR f.uav_id = $2)
         ORDER BY f.last_report_at DESC, f.flight_id",
    )
    .bind(site_id)
    .bind(uav)
    .fetch_all(pool)
    .await
    .doing("listing flights")
}

/// A site's UAVs with what each sent.
pub async fn uavs(pool: &PgPool, site_id: &str) -> Result<Vec<Value>, StoreError> {
    sqlx::query_scalar(
        "SELECT jsonb_build_object('uav', u.uav_id, 'model', u.model, 'registered_at', u.created_at,
            'flights', (SELECT count(*) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id),
            'reports', COALESCE((SELECT sum(f.reports) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0),
            'detections', COALESCE((SELECT sum(f.detections) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0),
            'last_report_at', (SELECT max(r.received_at) FROM reports r WHERE r.site_id = u.site_id AND r.uav_id = u.uav_id))
         FROM uavs u WHERE u.site_id = $1 ORDER BY u.uav_id",
    )
    .bind(site_id)
    .fetch_all(pool)
    .await
    .doing("listing UAVs")
}

/// One alarm-journal event as the SCADA endpoints serve it.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct AlarmEvent {
    /// The site's sequence number: strictly increasing, gap-free.
    pub seq: i64,
    /// When it was journalled.
    pub at: chrono::DateTime<chrono::Utc>,
    /// raised, updated, escalated, cleared or merged.
    pub event: String,
    /// The event's numeric code (docs/SCADA.md).
    pub event_code: u16,
    /// class code × 10 + CoA (docs/SCADA.md); 0 when the class is unknown.
    pub alarm_code: u16,
    /// The defect.
    pub defect_id: String,
    /// Its class then.
    pub class: Option<String>,
    /// Its class code.
    pub class_code: Option<u16>,
    /// Its CoA then.
    pub coa: Option<i64>,
    /// none, thermal or safety.
    pub severity: Option<String>,
    /// Its peak temperature then.
    pub temp_peak_c: Option<f64>,
    /// Everything journalled with it.
    #[schema(value_type = Object)]
    pub payload: Value,
}

/// The numeric code of a journal event (docs/SCADA.md).
pub fn event_code(event: &str) -> u16 {
    match event {
        "raised" => 1,
        "updated" => 2,
        "escalated" => 3,
        "cleared" => 4,
        "merged" => 5,
        _ => 0,
    }
}

/// Events after `after_seq`, oldest first, at most `limit`. For `merged` events (which name
/// no class) the surviving defect's current class is given.
pub async fn alarms(
    pool: &PgPool,
    site_id: &str,
    after_seq: i64,
    limit: i64,
) -> Result<Vec<AlarmEvent>, StoreError> {
    use sqlx::Row;
    let rows = sqlx::query(
        "SELECT j.seq, j.at, j.event, j.defect_id, j.payload,
                COALESCE(j.payload->>'class', d.class), COALESCE((j.payload->>'coa')::int, d.coa),
                COALESCE((j.payload->>'temp_peak_c')::float8, CASE WHEN j.payload ? 'class' THEN NULL ELSE d.temp_peak_c END)
         FROM alarm_journal j
         LEFT JOIN defects d ON d.site_id = j.site_id AND d.defect_id = COALESCE(j.payload->>'into', j.defect_id)
         WHERE j.site_id = $1 AND j.seq > $2 ORDER BY j.seq LIMIT $3",
    )
    .bind(site_id)
    .bind(after_seq)
    .bind(limit)
    .fetch_all(pool)
    .await
    .doing("reading the alarm journal")?;
    Ok(rows
        .into_iter()
        .map(|r| {
            AlarmEvent::new(
                r.get(0),
                r.get(1),
                r.get(2),
                r.get(3),
                r.get(4),
                r.get(5),
                r.get(6),
                r.get(7),
            )
        })
        .collect())
}

impl AlarmEvent {
    /// An event from its journal row and the class, CoA and temperature it stands for.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        seq: i64,
        at: chrono::DateTime<chrono::Utc>,
        event: String,
        defect_id: String,
        payload: Value,
        class: Option<String>,
        coa: Option<i32>,
        temp_peak_c: Option<f64>,
    ) -> AlarmEvent {
        let class_code = class
            .as_deref()
            .map(|c| pvfleet_core::taxonomy::DefectClass::from_label(c).code());
        AlarmEvent {
            seq,
            at,
            event_code: event_code(&event),
            event,
            alarm_code: match (class_code, coa) {
                (Some(c), Some(k)) => c * 10 + k as u16,
                _ => 0,
            },
            defect_id,
            class,
            class_code,
            coa: coa.map(i64::from),
            severity: coa.map(|c| {
                match c {
                    1 => "none",
                    2 => "thermal",
                    _ => "safety",
                }
                .to_string()
            }),
            temp_peak_c,
            payload,
        }
    }
}

/// The SCADA summary registers of a site (docs/SCADA.md).
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct ScadaSummary {
    /// The site.
    pub site_id: String,
    /// Open alarms (defects needing work).
    pub open_alarms: i64,
    /// Open alarms of CoA 1.
    pub open_none: i64,
    /// Open alarms of CoA 2.
    pub open_thermal: i64,
    /// Open alarms of CoA 3.
    pub open_safety: i64,
    /// Open alarms per class name.
    pub open_by_class: std::collections::BTreeMap<String, i64>,
    /// The hottest open defect's peak temperature.
    pub highest_temp_c: Option<f64>,
    /// The largest open ΔT.
    pub highest_delta_t_k: Option<f64>,
    /// Estimated power affected by open defects.
    pub affected_kw: f64,
    /// Live defects by evidence state (confirmed, probable, unconfirmed, transient; every
    /// state present, 0 when none).
    pub by_evidence: std::collections::BTreeMap<String, i64>,
    /// When a defect of the site last changed.
    pub last_update: Option<chrono::DateTime<chrono::Utc>>,
    /// The last journal sequence number.
    pub last_seq: i64,
    /// Seconds since the Unix epoch when this answer was made: a poller that sees it stop
    /// advancing knows the service (not the plant) went quiet.
    pub heartbeat: i64,
}

/// Counts by evidence state with every state present (0 when none).
pub fn evidence_counts(
    counts: impl Iterator<Item = (String, i64)>,
) -> std::collections::BTreeMap<String, i64> {
    let mut out: std::collections::BTreeMap<String, i64> =
        pvfleet_core::evidence::EvidenceState::ALL
            .iter()
            .map(|s| (s.name().to_string(), 0))
            .collect();
    for (k, n) in counts {
        *out.entry(k).or_default() += n;
    }
    out
}

/// Reads the summary, or `None` for an unknown site.
pub async fn scada_summary(
    pool: &PgPool,
    site_id: &str,
) -> Result<Option<ScadaSummary>, StoreError> {
    use sqlx::Row;
    // One pass over the site's live defects, grouped, instead of a scan per figure (a
    // poller asks every few seconds, and a site holds hundreds of thousands of defects).
    let q = format!(
        "WITH g AS (
            SELECT d.class, d.evidence_state, d.coa, ({OPEN}) AS open, count(*) AS n,
                   max(d.temp_peak_c) AS t, max(d.delta_t_k) AS dt, sum(d.power_loss_fraction) AS loss
            FROM defects d WHERE d.site_id = $1 AND d.merged_into IS NULL
            GROUP BY 1, 2, 3, 4)
         SELECT s.alarm_seq,
            COALESCE((SELECT sum(n) FROM g WHERE open), 0)::bigint,
            COALESCE((SELECT sum(n) FROM g WHERE open AND coa = 1), 0)::bigint,
            COALESCE((SELECT sum(n) FROM g WHERE open AND coa = 2), 0)::bigint,
            COALESCE((SELECT sum(n) FROM g WHERE open AND coa = 3), 0)::bigint,
            COALESCE((SELECT jsonb_object_agg(class, n) FROM (SELECT class, sum(n)::bigint AS n FROM g
                WHERE open GROUP BY class) x), '{{}}'),
            (SELECT max(t) FROM g WHERE open),
            (SELECT max(dt) FROM g WHERE open),
            COALESCE((SELECT sum(loss) FROM g WHERE open) * s.module_power_w / 1000.0, 0),
            (SELECT max(d.updated_at) FROM defects d WHERE d.site_id = s.site_id),
            extract(epoch FROM now())::bigint,
            COALESCE((SELECT jsonb_object_agg(evidence_state, n) FROM (SELECT evidence_state, sum(n)::bigint AS n
                FROM g GROUP BY evidence_state) x), '{{}}')
         FROM sites s WHERE s.site_id = $1"
    );
    let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .fetch_optional(pool)
        .await
        .doing("reading the SCADA summary")?
    else {
        return Ok(None);
    };
    let by_class: Value = r.get(5);
    Ok(Some(ScadaSummary {
        site_id: site_id.to_string(),
        last_seq: r.get(0),
        open_alarms: r.get(1),
        open_none: r.get(2),
        open_thermal: r.get(3),
        open_safety: r.get(4),
        open_by_class: by_class
            .as_object()
            .map(|m| {
                m.iter()
                    .map(|(k, v)| (k.clone(), v.as_i64().unwrap_or(0)))
                    .collect()
            })
            .unwrap_or_default(),
        highest_temp_c: r.get(6),
        highest_delta_t_k: r.get(7),
        affected_kw: (r.get::<f64, _>(8) * 1000.0).round() / 1000.0,
        by_evidence: evidence_counts(
            r.get::<Value, _>(11)
                .as_object()
                .into_iter()
                .flatten()
                .map(|(k, v)| (k.clone(), v.as_i64().unwrap_or(0))),
        ),
        last_update: r.get(9),
        heartbeat: r.get(10),
    }))
}
