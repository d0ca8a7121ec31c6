//! SQLite: sites, UAVs, flights, the SCADA alarms and summary, the map's extent.

use super::*;

/// Defects that still need work (the PostGIS store's `OPEN`).
/// Defects needing work: live, not closed by an operator, and not `transient` (glare, a
/// shadow: looked at again and not re-seen).
pub(super) const OPEN: &str =
    "d.merged_into IS NULL AND d.status IN ('open', 'acknowledged', 'dispatched')
    AND d.evidence_state <> 'transient'";

pub(super) async fn create_site(
    store: &SqliteStore,
    site_id: &str,
    name: &str,
    eps_m: f64,
    min_pts: i32,
) -> Result<Site, StoreError> {
    let r = sqlx::query(
        "INSERT INTO sites (site_id, name, eps_m, min_pts, created_at, defect_id_scheme, split, split_reports)
         VALUES (?1, ?2, ?3, ?4, ?5, 2, 'statistical', 1)
         ON CONFLICT (site_id) DO NOTHING",
    )
    .bind(site_id)
    .bind(name)
    .bind(eps_m)
    .bind(min_pts)
    .bind(now_us())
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

pub(super) async fn site(store: &SqliteStore, site_id: &str) -> Result<Option<Site>, StoreError> {
    let row = sqlx::query(
        "SELECT site_id, name, eps_m, min_pts, consolidation_seq, observation_count
         FROM sites WHERE site_id = ?1",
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

pub(super) async fn register_uav(
    store: &SqliteStore,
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
        "INSERT INTO uavs (site_id, uav_id, model, created_at) VALUES (?1, ?2, ?3, ?4)
         ON CONFLICT (site_id, uav_id) DO UPDATE SET model = COALESCE(excluded.model, uavs.model)",
    )
    .bind(site_id)
    .bind(uav_id)
    .bind(model)
    .bind(now_us())
    .execute(&store.pool)
    .await
    .doing("registering a UAV")?;
    Ok(())
}

pub(super) async fn sites_with_defect_id_scheme_below(
    store: &SqliteStore,
    scheme: i16,
) -> Result<Vec<String>, StoreError> {
    sqlx::query_scalar("SELECT site_id FROM sites WHERE defect_id_scheme < ?1 ORDER BY site_id")
        .bind(scheme)
        .fetch_all(&store.pool)
        .await
        .doing("looking for sites with legacy defect ids")
}

pub(super) async fn site_detail(
    store: &SqliteStore,
    site_id: &str,
) -> Result<Option<SiteDetail>, StoreError> {
    let q = format!(
        "SELECT s.site_id, s.name, s.eps_m, s.min_pts, s.consolidation, s.coa2_delta_t_k, s.coa3_delta_t_k,
            s.module_power_w, s.created_at, s.consolidation_seq, s.observation_count, s.alarm_seq,
            (SELECT count(*) FROM site_modules m WHERE m.site_id = s.site_id),
            (SELECT count(*) FROM uavs u WHERE u.site_id = s.site_id),
            (SELECT count(*) FROM flights f WHERE f.site_id = s.site_id),
            (SELECT max(f.last_report_at) FROM flights f WHERE f.site_id = s.site_id),
            {COUNTS},
            s.split, s.pos_sigma_m,
            (SELECT count(*) FROM flights f WHERE f.site_id = s.site_id AND f.last_report_at >= ?2),
            s.validity_irradiance_min_w_m2, s.validity_irradiance_marginal_w_m2, s.validity_wind_max_m_s,
            s.validity_wind_marginal_m_s, s.validity_cloud_max_okta, s.inverters, s.split_reports
         FROM sites s WHERE s.site_id = ?1"
    );
    let month_ago = now_us() - 30 * 86_400 * 1_000_000;
    let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .bind(month_ago)
        .fetch_optional(&store.pool)
        .await
        .doing("reading a site")?
    else {
        return Ok(None);
    };
    let counts = counts_of(r.get(16));
    let power_w: f64 = r.get(7);
    let loss = counts.open_loss();
    let open_by_inverter = inverter_rollups(
        &inverter_names(r.get(25)),
        inverter_rows(store, site_id).await?,
        power_w,
    );
    Ok(Some(SiteDetail {
        open_by_inverter,
        basemap: None,
        by_status: counts.by_status(),
        created_at: time(r.get(8)),
        defects: counts.live(),
        estimated_affected_kw: round_to(loss * power_w / 1000.0, 3),
        flights: r.get(14),
        flights_last_30_days: r.get(19),
        last_alarm_seq: r.get(11),
        last_report_at: r.get::<Option<i64>, _>(15).map(time),
        modules: r.get(12),
        name: r.get(1),
        observations: r.get(10),
        open_by_class: counts.open_by_class(),
        open_by_evidence: counts.open_status_by_evidence(),
        open_by_severity: counts.open_by_severity(),
        open_defects: counts.open_total(),
        reports: r.get(9),
        settings: SiteSettings {
            capture_limits: crate::severity::CaptureLimits {
                irradiance_min_w_m2: r.get(20),
                irradiance_marginal_w_m2: r.get(21),
                wind_max_m_s: r.get(22),
                wind_marginal_m_s: r.get(23),
                cloud_max_okta: r.get::<i64, _>(24).clamp(0, 8) as u8,
            },
            coa2_delta_t_k: r.get(5),
            coa3_delta_t_k: r.get(6),
            consolidation: r.get(4),
            eps_m: r.get(2),
            min_pts: r.get(3),
            module_power_w: power_w,
            pos_sigma_m: r.get(18),
            split: r.get(17),
            split_reports: r.get(26),
        },
        site_id: r.get(0),
        uavs: r.get(13),
    }))
}

pub(super) async fn list_sites(
    store: &SqliteStore,
    only: Option<&[String]>,
) -> Result<Vec<SiteItem>, StoreError> {
    let q = format!(
        "SELECT s.site_id, s.name, s.consolidation_seq,
            (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
            (SELECT count(*) FROM defects d WHERE d.site_id = s.site_id AND {OPEN} AND d.coa = 3)
         FROM sites s WHERE ?1 IS NULL OR s.site_id IN (SELECT value FROM json_each(?1))
         ORDER BY s.site_id"
    );
    let rows = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(only.map(json_list))
        .fetch_all(&store.pool)
        .await
        .doing("listing sites")?;
    Ok(rows
        .iter()
        .map(|r| site_item(r.get(0), r.get(1), r.get(2), r.get(3), r.get(4)))
        .collect())
}

/// A site's flights with the distinct defects each saw. The flight's reports are read first
/// (`CROSS JOIN` fixes SQLite's join order: left to itself, SQLite walked every sighting of
/// the site and looked for its report among the flight's, 22 s for one flight of 100,000
/// sightings; now each report's sightings by their index, 0.15 s).
pub(super) const FLIGHTS_SQL: &str =
    "SELECT f.flight_id, f.uav_id, f.first_report_at, f.last_report_at, f.reports, f.detections,
        (SELECT count(DISTINCT o.defect_id) FROM reports r CROSS JOIN observations o
            ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
            WHERE r.site_id = f.site_id AND r.uav_id = f.uav_id AND r.flight_id = f.flight_id),
        f.min_lat, f.min_lon, f.max_lat, f.max_lon,
        f.conditions_reported, f.conditions_posted, f.conditions_posted_at, f.conditions_posted_by,
        s.validity_irradiance_min_w_m2, s.validity_irradiance_marginal_w_m2, s.validity_wind_max_m_s,
        s.validity_wind_marginal_m_s, s.validity_cloud_max_okta, f.inspection_id
     FROM flights f JOIN sites s ON s.site_id = f.site_id
     WHERE f.site_id = ?1 AND (?2 IS NULL OR f.uav_id = ?2)
     ORDER BY f.last_report_at DESC, f.flight_id, f.uav_id";

pub(super) async fn flights(
    store: &SqliteStore,
    site_id: &str,
    uav: Option<&str>,
) -> Result<Vec<Flight>, StoreError> {
    let rows = sqlx::query(FLIGHTS_SQL)
        .bind(site_id)
        .bind(uav)
        .fetch_all(&store.pool)
        .await
        .doing("listing flights")?;
    Ok(rows
        .iter()
        .map(|r| {
            let b: [Option<f64>; 4] = [r.get(7), r.get(8), r.get(9), r.get(10)];
            let coverage = match b {
                [Some(s), Some(w), Some(n), Some(e)] => {
                    let ring = [
                        LatLon::new(s, w),
                        LatLon::new(s, e),
                        LatLon::new(n, e),
                        LatLon::new(n, w),
                    ];
                    Some(FlightCoverage {
                        bbox: [w, s, e, n],
                        bbox_area_m2: round_to(pvfleet_core::geodesy::polygon_area_m2(&ring), 1),
                    })
                }
                _ => None,
            };
            let json = |i: usize| {
                r.get::<Option<String>, _>(i)
                    .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            };
            let limits = pvfleet_core::validity::ValidityLimits {
                irradiance_min_w_m2: r.get(15),
                irradiance_marginal_w_m2: r.get(16),
                wind_max_m_s: r.get(17),
                wind_marginal_m_s: r.get(18),
                cloud_max_okta: r.get::<i64, _>(19).clamp(0, 8) as u8,
            };
            let (conditions, validity, validity_reasons) = FlightConditionsRow {
                uav_id: r.get(1),
                flight_id: r.get(0),
                reported: reported_conditions(json(11)),
                posted: posted_conditions(json(12)),
                posted_at: r.get::<Option<i64>, _>(13).map(time),
                posted_by: r.get(14),
                validity: pvfleet_core::validity::CaptureValidity::Unknown,
            }
            .answer(&limits);
            Flight {
                conditions,
                inspection_id: r.get(20),
                validity,
                validity_reasons,
                coverage,
                defects: r.get(6),
                detections: r.get(5),
                first_report_at: time(r.get(2)),
                flight_id: r.get(0),
                last_report_at: time(r.get(3)),
                reports: r.get(4),
                uav: r.get(1),
            }
        })
        .collect())
}

pub(super) async fn uavs(store: &SqliteStore, site_id: &str) -> Result<Vec<Uav>, StoreError> {
    let rows = sqlx::query(
        "SELECT u.uav_id, u.model, u.created_at,
            (SELECT count(*) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id),
            COALESCE((SELECT sum(f.reports) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0),
            COALESCE((SELECT sum(f.detections) FROM flights f WHERE f.site_id = u.site_id AND f.uav_id = u.uav_id), 0),
            (SELECT max(r.received_at) FROM reports r WHERE r.site_id = u.site_id AND r.uav_id = u.uav_id)
         FROM uavs u WHERE u.site_id = ?1 ORDER BY u.uav_id",
    )
    .bind(site_id)
    .fetch_all(&store.pool)
    .await
    .doing("listing UAVs")?;
    Ok(rows
        .iter()
        .map(|r| Uav {
            detections: r.get(5),
            flights: r.get(3),
            last_report_at: r.get::<Option<i64>, _>(6).map(time),
            model: r.get(1),
            registered_at: time(r.get(2)),
            reports: r.get(4),
            uav: r.get(0),
        })
        .collect())
}

pub(super) async fn alarms(
    store: &SqliteStore,
    site_id: &str,
    after_seq: i64,
    limit: i64,
) -> Result<Vec<AlarmEvent>, StoreError> {
    let rows = sqlx::query(
        "SELECT j.seq, j.at, j.event, j.defect_id, j.payload,
                COALESCE(j.payload ->> '$.class', d.class),
                COALESCE(CAST(j.payload ->> '$.coa' AS INTEGER), d.coa),
                COALESCE(j.payload ->> '$.temp_peak_c',
                         CASE WHEN json_type(j.payload, '$.class') IS NOT NULL THEN NULL ELSE d.temp_peak_c END)
         FROM alarm_journal j
         LEFT JOIN defects d ON d.site_id = j.site_id
            AND d.defect_id = COALESCE(j.payload ->> '$.into', j.defect_id)
         WHERE j.site_id = ?1 AND j.seq > ?2 ORDER BY j.seq LIMIT ?3",
    )
    .bind(site_id)
    .bind(after_seq)
    .bind(limit)
    .fetch_all(&store.pool)
    .await
    .doing("reading the alarm journal")?;
    Ok(rows
        .iter()
        .map(|r| {
            AlarmEvent::new(
                r.get(0),
                time(r.get(1)),
                r.get(2),
                r.get(3),
                json_col(r.get(4)),
                r.get(5),
                r.get::<Option<i64>, _>(6).map(|c| c as i32),
                r.get(7),
            )
        })
        .collect())
}

/// The open defects on modules with an inverter: `(inverter, coa, count, Σ loss)`.
/// The names of a `sites.inverters` array, in name order.
fn inverter_names(text: String) -> Vec<String> {
    let mut names: Vec<String> = serde_json::from_str(&text).unwrap_or_default();
    names.sort_unstable();
    names
}

async fn inverter_rows(
    store: &SqliteStore,
    site_id: &str,
) -> Result<Vec<(String, i16, i64, f64)>, StoreError> {
    Ok(
        sqlx::query_as::<_, (String, i64, i64, f64)>(sqlx::AssertSqlSafe(format!(
            "SELECT m.inverter, d.coa, count(*), sum(d.power_loss_fraction)
         FROM defects d JOIN site_modules m ON m.site_id = d.site_id AND m.module_idx = d.module_idx
         WHERE d.site_id = ?1 AND {OPEN} AND m.inverter IS NOT NULL
         GROUP BY m.inverter, d.coa ORDER BY m.inverter, d.coa"
        )))
        .bind(site_id)
        .fetch_all(&store.pool)
        .await
        .doing("counting open defects per inverter")?
        .into_iter()
        .map(|(i, c, n, l)| (i, c as i16, n, l))
        .collect(),
    )
}

pub(super) async fn scada_summary(
    store: &SqliteStore,
    site_id: &str,
) -> Result<Option<ScadaSummary>, StoreError> {
    // The counts from `defect_counts` (kept with the defects; SQLite 0012). The hottest
    // open defect is still a scan of the site's defects here: the embedded store serves a
    // site or a demo, PostGIS reads it from its sort index.
    let q = format!(
        "SELECT s.alarm_seq, {COUNTS},
            (SELECT max(d.temp_peak_c) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
            (SELECT max(d.delta_t_k) FROM defects d WHERE d.site_id = s.site_id AND {OPEN}),
            (SELECT max(c.changed_at) FROM defect_counts c WHERE c.site_id = s.site_id),
            s.inverters, s.module_power_w
         FROM sites s WHERE s.site_id = ?1"
    );
    let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .fetch_optional(&store.pool)
        .await
        .doing("reading the SCADA summary")?
    else {
        return Ok(None);
    };
    let counts = counts_of(r.get(1));
    let power_w: f64 = r.get(6);
    let inverters = inverter_rollups(
        &inverter_names(r.get(5)),
        inverter_rows(store, site_id).await?,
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
            last_update: r.get::<Option<i64>, _>(4).map(time),
            heartbeat: Utc::now().timestamp(),
        },
    )))
}

/// A site's defect counts (`defect_counts`) as one JSON text, for a query over `sites s`
/// ([`counts_of`]).
const COUNTS: &str = "(SELECT json_group_array(json_array(c.class, c.coa, c.status,
        c.evidence_state, c.invalid, c.n, c.loss))
    FROM defect_counts c WHERE c.site_id = s.site_id)";

/// [`COUNTS`]' text as counts.
fn counts_of(text: &str) -> DefectCounts {
    DefectCounts::from_json(&serde_json::from_str(text).unwrap_or(Value::Null))
}

pub(super) async fn site_version(
    store: &SqliteStore,
    site_id: &str,
) -> Result<Option<String>, StoreError> {
    sqlx::query_scalar(super::site_version_sql!("?1"))
        .bind(site_id)
        .fetch_optional(&store.pool)
        .await
        .doing("reading the site's version")
}

pub(super) async fn site_extent(
    store: &SqliteStore,
    site_id: &str,
) -> Result<Option<MapBounds>, StoreError> {
    let row = sqlx::query(
        "SELECT min(a), min(o), max(z), max(w) FROM (
           SELECT min_lat AS a, min_lon AS o, max_lat AS z, max_lon AS w FROM defects
             WHERE site_id = ?1 AND merged_into IS NULL
           UNION ALL SELECT min_lat, min_lon, max_lat, max_lon FROM site_modules WHERE site_id = ?1)",
    )
    .bind(site_id)
    .fetch_one(&store.pool)
    .await
    .doing("measuring the site's extent")?;
    let boundary: Option<String> =
        sqlx::query_scalar("SELECT boundary FROM sites WHERE site_id = ?1")
            .bind(site_id)
            .fetch_optional(&store.pool)
            .await
            .doing("reading the site's boundary")?
            .flatten();
    let mut b: [Option<f64>; 4] = [row.get(0), row.get(1), row.get(2), row.get(3)];
    if let Some(ring) = boundary
        .map(|w| parse_polygon_wkt(&w))
        .filter(|r| !r.is_empty())
    {
        let r = ring_box(&ring);
        let pick = |x: Option<f64>, y: f64, f: fn(f64, f64) -> f64| Some(x.map_or(y, |x| f(x, y)));
        b = [
            pick(b[0], r[0], f64::min),
            pick(b[1], r[1], f64::min),
            pick(b[2], r[2], f64::max),
            pick(b[3], r[3], f64::max),
        ];
    }
    Ok(match b {
        [Some(min_lat), Some(min_lon), Some(max_lat), Some(max_lon)] => Some(MapBounds {
            min_lat,
            min_lon,
            max_lat,
            max_lon,
        }),
        _ => None,
    })
}

pub(super) async fn open_defect_counts(
    store: &SqliteStore,
) -> Result<Vec<OpenDefectCount>, StoreError> {
    Ok(sqlx::query(OPEN_DEFECT_COUNTS_SQL)
        .fetch_all(&store.pool)
        .await
        .doing("counting open defects")?
        .iter()
        .map(|r| OpenDefectCount {
            site_id: r.get("site_id"),
            coa: r.get::<i64, _>("coa") as i16,
            evidence_state: r.get("evidence_state"),
            count: r.get("n"),
        })
        .collect())
}

pub(super) async fn inspections(
    store: &SqliteStore,
    site_id: &str,
) -> Result<Vec<InspectionRow>, StoreError> {
    Ok(sqlx::query(
        "SELECT inspection_id, name, created_at, created_by FROM inspections
         WHERE site_id = ?1 ORDER BY created_at, inspection_id",
    )
    .bind(site_id)
    .fetch_all(&store.pool)
    .await
    .doing("listing inspections")?
    .iter()
    .map(|r| InspectionRow {
        inspection_id: r.get(0),
        name: r.get(1),
        created_at: time(r.get(2)),
        created_by: r.get(3),
    })
    .collect())
}

pub(super) async fn inspection_coverage(
    store: &SqliteStore,
    site_id: &str,
    inspection_id: &str,
) -> Result<Vec<Vec<LatLon>>, StoreError> {
    Ok(sqlx::query(
        "SELECT rc.ring FROM flights f
         CROSS JOIN reports r ON r.site_id = f.site_id AND r.uav_id = f.uav_id AND r.flight_id = f.flight_id
         CROSS JOIN report_coverage rc ON rc.site_id = r.site_id AND rc.consolidation_seq = r.consolidation_seq
         WHERE f.site_id = ?1 AND f.inspection_id = ?2
         ORDER BY rc.consolidation_seq, rc.idx",
    )
    .bind(site_id)
    .bind(inspection_id)
    .fetch_all(&store.pool)
    .await
    .doing("reading an inspection's coverage")?
    .iter()
    .map(|r| ring_from_json(&json_col(r.get(0))))
    .collect())
}

pub(super) async fn group_flights(
    store: &SqliteStore,
    site_id: &str,
    inspection_id: &str,
    name: Option<&str>,
    created_by: &str,
    flights: &[(String, String)],
) -> Result<Grouped, StoreError> {
    let mut tx = store.begin_immediate().await?;
    let mut missing = Vec::new();
    let mut moved = Vec::new();
    for (k, (uav, flight)) in flights.iter().enumerate() {
        let row = sqlx::query(
            "SELECT inspection_id FROM flights WHERE site_id = ?1 AND uav_id = ?2 AND flight_id = ?3",
        )
        .bind(site_id)
        .bind(uav)
        .bind(flight)
        .fetch_optional(&mut *tx.tx)
        .await
        .doing("reading the flights to group")?;
        match row {
            None => missing.push(k),
            Some(r) => {
                if let Some(from) = r.get::<Option<String>, _>(0).filter(|f| f != inspection_id) {
                    moved.push((uav.clone(), flight.clone(), from));
                }
            }
        }
    }
    if !missing.is_empty() {
        return Ok(Grouped::MissingFlights(missing));
    }
    let existed =
        sqlx::query("SELECT 1 FROM inspections WHERE site_id = ?1 AND inspection_id = ?2")
            .bind(site_id)
            .bind(inspection_id)
            .fetch_optional(&mut *tx.tx)
            .await
            .doing("reading the inspection")?
            .is_some();
    sqlx::query(
        "INSERT INTO inspections (site_id, inspection_id, name, created_at, created_by)
         VALUES (?1, ?2, COALESCE(?3, ?2), ?4, ?5)
         ON CONFLICT (site_id, inspection_id) DO UPDATE SET name = COALESCE(?3, inspections.name)",
    )
    .bind(site_id)
    .bind(inspection_id)
    .bind(name)
    .bind(tx.now)
    .bind(created_by)
    .execute(&mut *tx.tx)
    .await
    .doing("storing the inspection")?;
    for (uav, flight) in flights {
        sqlx::query(
            "UPDATE flights SET inspection_id = ?2 WHERE site_id = ?1 AND uav_id = ?3 AND flight_id = ?4",
        )
        .bind(site_id)
        .bind(inspection_id)
        .bind(uav)
        .bind(flight)
        .execute(&mut *tx.tx)
        .await
        .doing("grouping flights")?;
    }
    tx.tx.commit().await.doing("committing")?;
    Ok(Grouped::Done {
        created: !existed,
        moved,
    })
}

pub(super) async fn inspection_sightings(
    store: &SqliteStore,
    site_id: &str,
    inspection_ids: &[String],
) -> Result<Vec<InspectionSighting>, StoreError> {
    Ok(sqlx::query(
        "SELECT d.defect_id, d.class, d.lat, d.lon, x.inspection_id, x.dt, x.n, d.evidence_state,
                d.capture_validity, d.power_loss_fraction
         FROM (SELECT o.defect_id, f.inspection_id, max(o.delta_t_k) AS dt, count(*) AS n
               FROM flights f
               CROSS JOIN reports r ON r.site_id = f.site_id AND r.uav_id = f.uav_id AND r.flight_id = f.flight_id
               CROSS JOIN observations o ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
               WHERE f.site_id = ?1 AND f.inspection_id IN (SELECT value FROM json_each(?2))
               GROUP BY 1, 2) x
         JOIN defects d ON d.site_id = ?1 AND d.defect_id = x.defect_id AND d.merged_into IS NULL
         ORDER BY d.defect_id, x.inspection_id",
    )
    .bind(site_id)
    .bind(json_list(inspection_ids))
    .fetch_all(&store.pool)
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
