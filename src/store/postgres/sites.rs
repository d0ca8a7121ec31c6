//! The SQL of sites: creating and reading them, registering UAVs, the dashboards' views
//! (sites with their counts, flights with their coverage, UAVs), the SCADA journal and
//! summary, a site's version and map extent.

use super::*;
use crate::store::*;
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

/// A site's defect counts (`defect_counts`, summed per group) as one JSON value, for a
/// query over `sites s` ([`DefectCounts::from_json`]).
const COUNTS: &str = "COALESCE((SELECT json_agg(json_build_array(x.class, x.coa, x.status,
        x.evidence_state, x.invalid, x.n, x.loss))
    FROM (SELECT c.class, c.coa, c.status, c.evidence_state, c.invalid, sum(c.n) AS n, sum(c.loss) AS loss
          FROM defect_counts c WHERE c.site_id = s.site_id GROUP BY 1, 2, 3, 4, 5) x), '[]')";

/// The open defects on modules with an inverter: `(inverter, coa, count, Σ loss)`.
async fn inverter_rows(
    pool: &PgPool,
    site_id: &str,
) -> Result<Vec<(String, i16, i64, f64)>, StoreError> {
    sqlx::query_as::<_, (String, i16, i64, f64)>(sqlx::AssertSqlSafe(format!(
        "SELECT m.inverter, d.coa, count(*), sum(d.power_loss_fraction)
         FROM defects d JOIN site_modules m ON m.site_id = d.site_id AND m.module_idx = d.module_idx
         WHERE d.site_id = $1 AND {OPEN} AND m.inverter IS NOT NULL
         GROUP BY m.inverter, d.coa ORDER BY m.inverter, d.coa"
    )))
    .bind(site_id)
    .fetch_all(pool)
    .await
    .doing("counting open defects per inverter")
}

/// The names of a `sites.inverters` array, in name order.
fn inverter_names(v: Value) -> Vec<String> {
    let mut names: Vec<String> = serde_json::from_value(v).unwrap_or_default();
    names.sort_unstable();
    names
}

/// One site's overview: settings, and counts of its live defects by class, severity and
/// status, with the estimated affected power of the open ones.
pub async fn site_detail(pool: &PgPool, site_id: &str) -> Result<Option<SiteDetail>, StoreError> {
    let q = format!(
        "SELECT s.site_id, s.name, s.eps_m, s.min_pts, s.consolidation, s.split, s.split_reports, s.pos_sigma_m,
            s.coa2_delta_t_k, s.coa3_delta_t_k, s.module_power_w, s.created_at, s.inverters,
            s.validity_irradiance_min_w_m2, s.validity_irradiance_marginal_w_m2, s.validity_wind_max_m_s,
            s.validity_wind_marginal_m_s, s.validity_cloud_max_okta,
            s.consolidation_seq AS reports, s.observation_count AS observations, s.alarm_seq,
            (SELECT count(*) FROM site_modules m WHERE m.site_id = s.site_id) AS modules,
            (SELECT count(*) FROM uavs u WHERE u.site_id = s.site_id) AS uavs,
            (SELECT count(*) FROM flights f WHERE f.site_id = s.site_id) AS flights,
            (SELECT count(*) FROM flights f WHERE f.site_id = s.site_id
               AND f.last_report_at >= now() - interval '30 days') AS flights_30d,
            (SELECT max(f.last_report_at) FROM flights f WHERE f.site_id = s.site_id) AS last_report_at,
            {COUNTS} AS counts
         FROM sites s WHERE s.site_id = $1"
    );
    let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .fetch_optional(pool)
        .await
        .doing("reading a site")?
    else {
        return Ok(None);
    };
    let counts = DefectCounts::from_json(&r.get::<Value, _>("counts"));
    let power_w: f64 = r.get("module_power_w");
    let loss = counts.open_loss();
    let open_by_inverter = inverter_rollups(
        &inverter_names(r.get("inverters")),
        inverter_rows(pool, site_id).await?,
        power_w,
    );
    Ok(Some(SiteDetail {
        open_by_inverter,
        basemap: None,
        by_status: counts.by_status(),
        created_at: r.get("created_at"),
        defects: counts.live(),
        estimated_affected_kw: round_to(loss * power_w / 1000.0, 3),
        flights: r.get("flights"),
        flights_last_30_days: r.get("flights_30d"),
        last_alarm_seq: r.get("alarm_seq"),
        last_report_at: r.get("last_report_at"),
        modules: r.get("modules"),
        name: r.get("name"),
        observations: r.get("observations"),
        open_by_class: counts.open_by_class(),
        open_by_evidence: counts.open_status_by_evidence(),
        open_by_severity: counts.open_by_severity(),
        open_defects: counts.open_total(),
        reports: r.get("reports"),
        settings: SiteSettings {
            capture_limits: crate::severity::CaptureLimits {
                irradiance_min_w_m2: r.get("validity_irradiance_min_w_m2"),
                irradiance_marginal_w_m2: r.get("validity_irradiance_marginal_w_m2"),
                wind_max_m_s: r.get("validity_wind_max_m_s"),
                wind_marginal_m_s: r.get("validity_wind_marginal_m_s"),
                cloud_max_okta: r.get::<i16, _>("validity_cloud_max_okta").clamp(0, 8) as u8,
            },
            coa2_delta_t_k: r.get("coa2_delta_t_k"),
            coa3_delta_t_k: r.get("coa3_delta_t_k"),
            consolidation: r.get("consolidation"),
            eps_m: r.get("eps_m"),
            min_pts: r.get::<i32, _>("min_pts") as i64,
            module_power_w: power_w,
            pos_sigma_m: r.get("pos_sigma_m"),
            split: r.get("split"),
            split_reports: r.get("split_reports"),
        },
        site_id: r.get("site_id"),
        uavs: r.get("uavs"),
    }))
}

/// The sites a reader may see (`None`: all), with their open-defect counts.
pub async fn list_sites(
    pool: &PgPool,
    only: Option<&[String]>,
) -> Result<Vec<SiteItem>, StoreError> {
    let q = format!(
        "SELECT s.site_id, s.name, s.consolidation_seq AS reports,
            (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}) AS open_defects,
            (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN} AND d.coa = 3)
                AS open_safety_defects
         FROM sites s WHERE $1::text[] IS NULL OR s.site_id = ANY($1) ORDER BY s.site_id"
    );
    Ok(sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(only)
        .fetch_all(pool)
        .await
        .doing("listing sites")?
        .iter()
        .map(|r| {
            site_item(
                r.get("site_id"),
                r.get("name"),
                r.get("reports"),
                r.get("open_defects"),
                r.get("open_safety_defects"),
            )
        })
        .collect())
}

/// A site's flights (of one UAV when given), newest first, each with its coverage (the box
/// around its sightings and that box's area) and the defects it saw.
pub async fn flights(
    pool: &PgPool,
    site_id: &str,
    uav: Option<&str>,
) -> Result<Vec<Flight>, StoreError> {
    Ok(sqlx::query(
        "SELECT f.flight_id, f.uav_id, f.first_report_at, f.last_report_at, f.reports, f.detections,
            (SELECT count(DISTINCT o.defect_id) FROM reports r JOIN observations o
                ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
                WHERE r.site_id = f.site_id AND r.uav_id = f.uav_id AND r.flight_id = f.flight_id) AS defects,
            f.min_lat, f.min_lon, f.max_lat, f.max_lon,
            ST_Area(ST_MakeEnvelope(f.min_lon, f.min_lat, f.max_lon, f.max_lat, 4326)::geography) AS bbox_area_m2,
            f.conditions_reported, f.conditions_posted, f.conditions_posted_at, f.conditions_posted_by, f.validity,
            f.inspection_id,
            s.validity_irradiance_min_w_m2, s.validity_irradiance_marginal_w_m2, s.validity_wind_max_m_s,
            s.validity_wind_marginal_m_s, s.validity_cloud_max_okta
         FROM flights f JOIN sites s ON s.site_id = f.site_id
         WHERE f.site_id = $1 AND ($2::text IS NULL OR f.uav_id = $2)
         ORDER BY f.last_report_at DESC, f.flight_id, f.uav_id",
    )
    .bind(site_id)
    .bind(uav)
    .fetch_all(pool)
    .await
    .doing("listing flights")?
    .iter()
    .map(|r| {
        let bbox: [Option<f64>; 4] = [r.get("min_lon"), r.get("min_lat"), r.get("max_lon"), r.get("max_lat")];
        let limits = pvfleet_core::validity::ValidityLimits {
            irradiance_min_w_m2: r.get("validity_irradiance_min_w_m2"),
            irradiance_marginal_w_m2: r.get("validity_irradiance_marginal_w_m2"),
            wind_max_m_s: r.get("validity_wind_max_m_s"),
            wind_marginal_m_s: r.get("validity_wind_marginal_m_s"),
            cloud_max_okta: r.get::<i16, _>("validity_cloud_max_okta").clamp(0, 8) as u8,
        };
        let (conditions, validity, validity_reasons) = FlightConditionsRow {
            uav_id: r.get("uav_id"),
            flight_id: r.get("flight_id"),
            reported: reported_conditions(r.get("conditions_reported")),
            posted: posted_conditions(r.get("conditions_posted")),
            posted_at: r.get("conditions_posted_at"),
            posted_by: r.get("conditions_posted_by"),
            validity: pvfleet_core::validity::CaptureValidity::Unknown,
        }
        .answer(&limits);
        Flight {
            conditions,
            inspection_id: r.get("inspection_id"),
            validity,
            validity_reasons,
            coverage: match (bbox, r.get::<Option<f64>, _>("bbox_area_m2")) {
                ([Some(w), Some(s), Some(e), Some(n)], Some(area)) => Some(FlightCoverage {
                    bbox: [w, s, e, n],
                    bbox_area_m2: round_to(area, 1),
                }),
                _ => None,
            },
            defects: r.get("defects"),
            detections: r.get::<i32, _>("detections") as i64,
            first_report_at: r.get("first_report_at"),
            flight_id: r.get("flight_id"),
            last_report_at: r.get("last_report_at"),
            reports: r.get::<i32, _>("reports") as i64,
            uav: r.get("uav_id"),
        }
    })
    .collect())
}

/// A site's UAVs with what each sent.
pub async fn uavs(pool: &PgPool, site_id: &str) -> Result<Vec<Uav>, StoreError> {
    Ok(sqlx::query(
        "SELECT u.uav_id, u.model, u.created_at,
            (SELECT count(*) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id) AS flights,
            COALESCE((SELECT sum(f.reports) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0)::int8
                AS reports,
            COALESCE((SELECT sum(f.detections) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0)::int8
                AS detections,
            (SELECT max(r.received_at) FROM reports r WHERE r.site_id = u.site_id AND r.uav_id = u.uav_id)
                AS last_report_at
         FROM uavs u WHERE u.site_id = $1 ORDER BY u.uav_id",
    )
    .bind(site_id)
    .fetch_all(pool)
    .await
    .doing("listing UAVs")?
    .iter()
    .map(|r| Uav {
        detections: r.get("detections"),
        flights: r.get("flights"),
        last_report_at: r.get("last_report_at"),
        model: r.get("model"),
        registered_at: r.get("created_at"),
        reports: r.get("reports"),
        uav: r.get("uav_id"),
    })
    .collect())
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

/// Reads the summary, or `None` for an unknown site.
pub async fn scada_summary(
    pool: &PgPool,
    site_id: &str,
) -> Result<Option<ScadaSummary>, StoreError> {
    use sqlx::Row;
    // The counts from `defect_counts` (kept with the defects), the hottest open defect by
    // the temperature sort indexes: no scan of the site's defects per poll. One statement,
    // one snapshot.
    let q = format!(
        "SELECT s.alarm_seq, {COUNTS},
            (SELECT d.temp_peak_c FROM defects d WHERE d.site_id = s.site_id AND {OPEN}
               AND d.temp_peak_c IS NOT NULL ORDER BY COALESCE(d.temp_peak_c, -1e300) DESC LIMIT 1),
            (SELECT d.delta_t_k FROM defects d WHERE d.site_id = s.site_id AND {OPEN}
               AND d.delta_t_k IS NOT NULL ORDER BY COALESCE(d.delta_t_k, -1e300) DESC LIMIT 1),
            (SELECT max(c.changed_at) FROM defect_counts c WHERE c.site_id = s.site_id),
            extract(epoch FROM now())::bigint,
            s.inverters, s.module_power_w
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
    let counts = DefectCounts::from_json(&r.get::<Value, _>(1));
    let power_w: f64 = r.get(7);
    let inverters = inverter_rollups(
        &inverter_names(r.get(6)),
        inverter_rows(pool, site_id).await?,
        power_w,
    );
    Ok(Some(ScadaSummary::from_counts(
        site_id,
        &counts,
        inverters,
        power_w,
        SummaryReads {
            last_seq: r.get(0),
            highest_temp_c: r.get(2),
            highest_delta_t_k: r.get(3),
            last_update: r.get(4),
            heartbeat: r.get(5),
        },
    )))
}

/// Creates a site.
pub(super) async fn create_site(
    store: &PgStore,
    site_id: &str,
    name: &str,
    eps_m: f64,
    min_pts: i32,
) -> Result<Site, StoreError> {
    let r = sqlx::query(
        "INSERT INTO sites (site_id, name, eps_m, min_pts, split, split_reports)
         VALUES ($1, $2, $3, $4, 'statistical', true)
         ON CONFLICT (site_id) DO NOTHING",
    )
    .bind(site_id)
    .bind(name)
    .bind(eps_m)
    .bind(min_pts)
    .execute(&store.pool)
    .await
    .doing("creating a site")?;
    if r.rows_affected() == 0 {
        return Err(StoreError::Conflict(format!(
            "site {site_id} already exists"
        )));
    }
    store
        .site(site_id)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("site {site_id}")))
}

/// A site, if it exists.
pub(super) async fn site(store: &PgStore, site_id: &str) -> Result<Option<Site>, StoreError> {
    let row = sqlx::query(
        "SELECT site_id, name, eps_m, min_pts, consolidation_seq, observation_count
         FROM sites WHERE site_id = $1",
    )
    .bind(site_id)
    .fetch_optional(&store.pool)
    .await
    .doing("reading a site")?;
    Ok(row.map(|r| Site {
        site_id: r.get(0),
        name: r.get(1),
        eps_m: r.get(2),
        min_pts: r.get(3),
        consolidation_seq: r.get(4),
        observation_count: r.get(5),
    }))
}

/// Registers a UAV on a site (idempotent).
pub(super) async fn register_uav(
    store: &PgStore,
    site_id: &str,
    uav_id: &str,
    model: Option<&str>,
) -> Result<(), StoreError> {
    if store.site(site_id).await?.is_none() {
        return Err(StoreError::NotFound(format!(
            "site {site_id} does not exist"
        )));
    }
    sqlx::query(
        "INSERT INTO uavs (site_id, uav_id, model) VALUES ($1, $2, $3)
         ON CONFLICT (site_id, uav_id) DO UPDATE SET model = COALESCE(EXCLUDED.model, uavs.model)",
    )
    .bind(site_id)
    .bind(uav_id)
    .bind(model)
    .execute(&store.pool)
    .await
    .doing("registering a UAV")?;
    Ok(())
}

pub(super) async fn sites_with_defect_id_scheme_below(
    store: &PgStore,
    scheme: i16,
) -> Result<Vec<String>, StoreError> {
    sqlx::query_scalar("SELECT site_id FROM sites WHERE defect_id_scheme < $1 ORDER BY site_id")
        .bind(scheme)
        .fetch_all(&store.pool)
        .await
        .doing("looking for sites with legacy defect ids")
}

pub(super) async fn site_version(
    store: &PgStore,
    site_id: &str,
) -> Result<Option<String>, StoreError> {
    sqlx::query_scalar(super::site_version_sql!("$1"))
        .bind(site_id)
        .fetch_optional(&store.pool)
        .await
        .doing("reading the site's version")
}

pub(super) async fn site_extent(
    store: &PgStore,
    site_id: &str,
) -> Result<Option<MapBounds>, StoreError> {
    let row = sqlx::query(
        "SELECT ST_XMin(e), ST_YMin(e), ST_XMax(e), ST_YMax(e) FROM (
           SELECT ST_Extent(g) AS e FROM (
             SELECT d.polygon::geometry AS g FROM defects d
               WHERE d.site_id = $1 AND d.merged_into IS NULL
             UNION ALL SELECT m.footprint::geometry FROM site_modules m WHERE m.site_id = $1
             UNION ALL SELECT s.boundary::geometry FROM sites s
               WHERE s.site_id = $1 AND s.boundary IS NOT NULL) parts) x",
    )
    .bind(site_id)
    .fetch_one(&store.pool)
    .await
    .doing("measuring the site's extent")?;
    let v: [Option<f64>; 4] = [row.get(0), row.get(1), row.get(2), row.get(3)];
    Ok(match v {
        [Some(min_lon), Some(min_lat), Some(max_lon), Some(max_lat)] => Some(MapBounds {
            min_lat,
            min_lon,
            max_lat,
            max_lon,
        }),
        _ => None,
    })
}

pub(super) async fn open_defect_counts(
    store: &PgStore,
) -> Result<Vec<OpenDefectCount>, StoreError> {
    Ok(sqlx::query(OPEN_DEFECT_COUNTS_SQL)
        .fetch_all(&store.pool)
        .await
        .doing("counting open defects")?
        .iter()
        .map(|r| OpenDefectCount {
            site_id: r.get("site_id"),
            coa: r.get("coa"),
            evidence_state: r.get("evidence_state"),
            count: r.get("n"),
        })
        .collect())
}

/// A site's inspections, oldest first.
pub(super) async fn inspections(
    pool: &PgPool,
    site_id: &str,
) -> Result<Vec<InspectionRow>, StoreError> {
    Ok(sqlx::query(
        "SELECT inspection_id, name, created_at, created_by FROM inspections
         WHERE site_id = $1 ORDER BY created_at, inspection_id",
    )
    .bind(site_id)
    .fetch_all(pool)
    .await
    .doing("listing inspections")?
    .iter()
    .map(|r| InspectionRow {
        inspection_id: r.get(0),
        name: r.get(1),
        created_at: r.get(2),
        created_by: r.get(3),
    })
    .collect())
}

/// The coverage polygons of an inspection's reports.
pub(super) async fn inspection_coverage(
    pool: &PgPool,
    site_id: &str,
    inspection_id: &str,
) -> Result<Vec<Vec<LatLon>>, StoreError> {
    Ok(sqlx::query(
        "SELECT rc.ring FROM report_coverage rc
         JOIN reports r ON r.site_id = rc.site_id AND r.consolidation_seq = rc.consolidation_seq
         JOIN flights f ON f.site_id = r.site_id AND f.uav_id = r.uav_id AND f.flight_id = r.flight_id
         WHERE rc.site_id = $1 AND f.inspection_id = $2
         ORDER BY rc.consolidation_seq, rc.idx",
    )
    .bind(site_id)
    .bind(inspection_id)
    .fetch_all(pool)
    .await
    .doing("reading an inspection's coverage")?
    .iter()
    .map(|r| ring_from_json(&r.get::<Value, _>(0)))
    .collect())
}

/// Makes or renames an inspection and puts flights in it, in one transaction.
pub(super) async fn group_flights(
    pool: &PgPool,
    site_id: &str,
    inspection_id: &str,
    name: Option<&str>,
    created_by: &str,
    flights: &[(String, String)],
) -> Result<Grouped, StoreError> {
    let mut tx = pool.begin().await.doing("starting a transaction")?;
    let uavs: Vec<&str> = flights.iter().map(|f| f.0.as_str()).collect();
    let ids: Vec<&str> = flights.iter().map(|f| f.1.as_str()).collect();
    let rows = sqlx::query(
        "SELECT x.n, f.inspection_id, f.flight_id IS NOT NULL
         FROM UNNEST($2::text[], $3::text[]) WITH ORDINALITY AS x(u, fl, n)
         LEFT JOIN flights f ON f.site_id = $1 AND f.uav_id = x.u AND f.flight_id = x.fl
         ORDER BY x.n",
    )
    .bind(site_id)
    .bind(&uavs)
    .bind(&ids)
    .fetch_all(&mut *tx)
    .await
    .doing("reading the flights to group")?;
    let missing: Vec<usize> = rows
        .iter()
        .filter(|r| !r.get::<bool, _>(2))
        .map(|r| r.get::<i64, _>(0) as usize - 1)
        .collect();
    if !missing.is_empty() {
        return Ok(Grouped::MissingFlights(missing));
    }
    let moved = rows
        .iter()
        .filter_map(|r| {
            let from: Option<String> = r.get(1);
            let k = r.get::<i64, _>(0) as usize - 1;
            from.filter(|f| f != inspection_id)
                .map(|f| (flights[k].0.clone(), flights[k].1.clone(), f))
        })
        .collect();
    let created = sqlx::query(
        "INSERT INTO inspections (site_id, inspection_id, name, created_by)
         VALUES ($1, $2, COALESCE($3, $2), $4)
         ON CONFLICT (site_id, inspection_id) DO UPDATE SET name = COALESCE($3, inspections.name)
         RETURNING (xmax = 0)",
    )
    .bind(site_id)
    .bind(inspection_id)
    .bind(name)
    .bind(created_by)
    .fetch_one(&mut *tx)
    .await
    .doing("storing the inspection")?
    .get::<bool, _>(0);
    sqlx::query(
        "UPDATE flights f SET inspection_id = $2
         FROM UNNEST($3::text[], $4::text[]) AS x(u, fl)
         WHERE f.site_id = $1 AND f.uav_id = x.u AND f.flight_id = x.fl",
    )
    .bind(site_id)
    .bind(inspection_id)
    .bind(&uavs)
    .bind(&ids)
    .execute(&mut *tx)
    .await
    .doing("grouping flights")?;
    tx.commit().await.doing("committing")?;
    Ok(Grouped::Done { created, moved })
}

/// The live defects these inspections' flights saw, per defect and inspection.
pub(super) async fn inspection_sightings(
    pool: &PgPool,
    site_id: &str,
    inspection_ids: &[String],
) -> Result<Vec<InspectionSighting>, StoreError> {
    Ok(sqlx::query(
        "SELECT d.defect_id, d.class, ST_Y(d.centroid::geometry), ST_X(d.centroid::geometry),
                x.inspection_id, x.dt, x.n, d.evidence_state, d.capture_validity, d.power_loss_fraction
         FROM (SELECT o.defect_id, f.inspection_id, max(o.delta_t_k) AS dt, count(*) AS n
               FROM flights f
               JOIN reports r ON r.site_id = f.site_id AND r.uav_id = f.uav_id AND r.flight_id = f.flight_id
               JOIN observations o ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
               WHERE f.site_id = $1 AND f.inspection_id = ANY($2)
               GROUP BY 1, 2) x
         JOIN defects d ON d.site_id = $1 AND d.defect_id = x.defect_id AND d.merged_into IS NULL
         ORDER BY d.defect_id, x.inspection_id",
    )
    .bind(site_id)
    .bind(inspection_ids)
    .fetch_all(pool)
    .await
    .doing("reading inspections' sightings")?
    .iter()
    .map(|r| InspectionSighting {
        defect_id: r.get(0),
        class: r.get(1),
        centroid: LatLon::new(r.get(2), r.get(3)),
        inspection_id: r.get(4),
        delta_t_k: r.get(5),
        sightings: r.get(6),
        evidence_state: r.get(7),
        capture_validity: r.get(8),
        power_loss_fraction: r.get(9),
    })
    .collect())
}
