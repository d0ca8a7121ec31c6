//! The SQL of accepting a report: the per-site lock, idempotency, observations, defects,
//! merges, coverage, evidence, reopening, and rejected reports; [`PgTx`], the site
//! transaction. Every function here runs inside the one transaction of a report (except
//! [`insert_rejected`], `prune_rejected` and [`report_status`]).
//!
//! A lookup of a site's rows by a list of keys (`key = ANY($2)`, a join on an array, a
//! bounding box) names the site as `site_id = (SELECT $1::text)`, not `site_id = $1`: the
//! planner then weighs the site as an average one of the table (`1 / n_distinct`) instead
//! of by its statistics (the subquery is an InitPlan: evaluated once, still an index
//! condition). A site added to an established table is not in them until the
//! next ANALYZE (which a big table reaches only after 10 % of it has changed), so it was
//! planned as one row, and its key list became a filter on a scan of the whole site
//! (`Index Cond: site_id`, `Filter: key = ANY`): each report's lookups grew with the site
//! (a 60-tile read of a 40,000-row site: 18 ms instead of 0.3 ms). Statistics gathered
//! while the whole table was tiny mislead about the keys too, which no form of a query
//! can undo: there only a prompt ANALYZE helps (autovacuum_naptime 10 s, as deployed;
//! docs/BENCHMARKS.md). Were the schema distributed by site with Citus (migration 0001),
//! these would name the site plainly again: Citus routes a statement by a plain value.

use super::copy::CopyText;
use super::*;
use crate::store::*;
use chrono::{DateTime, Utc};
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::journal::JournalEvent;
use pvfleet_core::layout::ModuleLayout;
use pvfleet_core::merge::{DefectAccumulator, DefectSummary, Observation};
use pvfleet_core::neighbourhood::Probe;
use pvfleet_core::taxonomy::DefectClass;
use pvfleet_core::validity::{CaptureValidity, ValidityLimits};
use serde_json::Value;
use sqlx::{PgConnection, PgPool, Row};
use std::collections::HashMap;

/// Takes the site's advisory lock for this transaction (serialising consolidation of the
/// site across connections and replicas) and reads the site; `None` if it does not exist.
pub async fn lock_site(
    tx: &mut PgConnection,
    site_id: &str,
) -> Result<Option<LockedSite>, StoreError> {
    // Custom plans for the rest of this transaction: a generic plan cached while a table
    // was small (a new site, statistics not yet gathered) kept scanning the whole site for
    // id lookups long after it had grown, and halved ingest (docs/BENCHMARKS.md).
    sqlx::query(
        "SELECT set_config('plan_cache_mode', 'force_custom_plan', true),
                pg_advisory_xact_lock(hashtextextended('pvfleet/site/' || $1, 0))",
    )
    .bind(site_id)
    .execute(&mut *tx)
    .await
    .doing("taking the site's consolidation lock")?;
    let row = sqlx::query(
        "SELECT eps_m, min_pts, consolidation_seq, observation_count, consolidation = 'module_aware', layout_version,
                coa2_delta_t_k, coa3_delta_t_k, defect_id_scheme, split = 'statistical', pos_sigma_m,
                validity_irradiance_min_w_m2, validity_irradiance_marginal_w_m2, validity_wind_max_m_s,
                validity_wind_marginal_m_s, validity_cloud_max_okta, split_reports
         FROM sites WHERE site_id = $1 FOR UPDATE",
    )
    .bind(site_id)
    .fetch_optional(&mut *tx)
    .await
    .doing("reading the site")?;
    Ok(row.map(|r| LockedSite {
        eps_m: r.get(0),
        min_pts: r.get(1),
        consolidation_seq: r.get(2),
        observation_count: r.get(3),
        module_aware: r.get(4),
        layout_version: r.get(5),
        severity: pvfleet_core::taxonomy::SeverityThresholds {
            coa2_delta_t_k: r.get(6),
            coa3_delta_t_k: r.get(7),
        },
        defect_id_scheme: r.get(8),
        split: r.get(9),
        pos_sigma_m: r.get(10),
        validity: pvfleet_core::validity::ValidityLimits {
            irradiance_min_w_m2: r.get(11),
            irradiance_marginal_w_m2: r.get(12),
            wind_max_m_s: r.get(13),
            wind_marginal_m_s: r.get(14),
            cloud_max_okta: r.get::<i16, _>(15).clamp(0, 8) as u8,
        },
        split_reports: r.get(16),
    }))
}

/// The site's module layout, if it has one.
pub async fn load_layout(
    tx: &mut PgConnection,
    site_id: &str,
) -> Result<Option<pvfleet_core::layout::ModuleLayout>, StoreError> {
    let rows = sqlx::query(
        "SELECT module_id, ST_AsText(footprint::geometry) FROM site_modules WHERE site_id = $1 ORDER BY module_idx",
    )
    .bind(site_id)
    .fetch_all(&mut *tx)
    .await
    .doing("loading the module layout")?;
    layout_of(
        site_id,
        rows.into_iter()
            .map(|r| {
                pvfleet_core::layout::Module::new(
                    r.get::<String, _>(0),
                    parse_polygon_wkt(&r.get::<String, _>(1)),
                )
            })
            .collect(),
    )
}

/// Reads the [`Precheck`] of a report, in one round trip.
pub async fn precheck(
    tx: &mut PgConnection,
    site_id: &str,
    uav_id: &str,
    report_id: &str,
) -> Result<Precheck, StoreError> {
    let row = sqlx::query(
        "SELECT EXISTS (SELECT 1 FROM uavs WHERE site_id = $1 AND uav_id = $2), r.body_sha256, r.result
         FROM (SELECT 1) AS one
         LEFT JOIN reports r ON r.site_id = $1 AND r.uav_id = $2 AND r.report_id = $3",
    )
    .bind(site_id)
    .bind(uav_id)
    .bind(report_id)
    .fetch_one(&mut *tx)
    .await
    .doing("checking the UAV's registration and the report id")?;
    let digest: Option<Vec<u8>> = row.get(1);
    Ok(Precheck {
        uav_registered: row.get(0),
        stored: digest.map(|d| (d, row.get(2))),
    })
}

/// The site's observations from `from_obs_seq` on, in consolidation order (observation
/// sequence numbers are handed out in that order, so this is "every report consolidated
/// after the first `from_obs_seq` observations", read as a primary-key range).
pub async fn observations_since(
    tx: &mut PgConnection,
    site_id: &str,
    from_obs_seq: i64,
) -> Result<Vec<ReplayRow>, StoreError> {
    let rows = sqlx::query(
        "SELECT consolidation_seq, ST_Y(centroid::geometry), ST_X(centroid::geometry), captured_at, report_key, detection_id,
                module_idx, uav_id, pos_sigma_m, obs_seq
         FROM observations WHERE site_id = $1 AND obs_seq >= $2 ORDER BY obs_seq",
    )
    .bind(site_id)
    .bind(from_obs_seq)
    .fetch_all(&mut *tx)
    .await
    .doing("loading observations to replay the site's consolidation")?;
    Ok(rows.iter().map(replay_row).collect())
}

/// A [`ReplayRow`] from the columns both replay queries select, in their order.
fn replay_row(r: &sqlx::postgres::PgRow) -> ReplayRow {
    ReplayRow {
        consolidation_seq: r.get(0),
        centroid: LatLon::new(r.get(1), r.get(2)),
        captured: r.get(3),
        report_key: r.get(4),
        detection_id: r.get(5),
        module_idx: r.get(6),
        uav: r.get(7),
        pos_sigma_m: r.get(8),
        obs_seq: r.get(9),
    }
}

/// `(obs_seq, centroid)` of the site's observations before `before_obs_seq` within each
/// probe's radius (at least; each once, in no order): every observation of `tiles` (the
/// unread ones that hold the probes' discs), by the `(site_id, tile)` btree (migration
/// 0019: one index scan of a sorted key list, for a whole report), or, where no tiles are
/// given (too many of them, near a pole), by great-circle distance on the centroid's GiST
/// index, a scan per probe.
pub async fn observations_near(
    tx: &mut PgConnection,
    site_id: &str,
    probes: &[Probe],
    tiles: Option<&[i64]>,
    before_obs_seq: i64,
) -> Result<Vec<(i64, LatLon)>, StoreError> {
    // The history bound is written so that no btree index can serve it: with statistics a
    // little stale (a site growing fast) the planner ANDed the primary key's range
    // `obs_seq < $n`, estimated at 99 rows and in fact the whole site, into every probe
    // (200 ms a report in the soak). It is a filter on the few rows found.
    let rows = if let Some(tiles) = tiles {
        if tiles.is_empty() {
            return Ok(Vec::new());
        }
        sqlx::query(
            "SELECT obs_seq, ST_Y(centroid::geometry), ST_X(centroid::geometry)
             FROM observations
             WHERE site_id = (SELECT $1::text) AND tile = ANY($2) AND obs_seq + 0 < $3 AND host_seq IS NULL",
        )
        .bind(site_id)
        .bind(tiles)
        .bind(before_obs_seq)
        .fetch_all(&mut *tx)
        .await
    } else {
        let lat: Vec<f64> = probes.iter().map(|p| p.at.lat_deg).collect();
        let lon: Vec<f64> = probes.iter().map(|p| p.at.lon_deg).collect();
        let radius: Vec<f64> = probes.iter().map(|p| p.radius_m).collect();
        // Driven from the probes, one GiST index scan each (a semi-join from the site's
        // observations would scan all of them); the site is written so that no btree
        // serves it either. Each probe is its own subquery (LATERAL, fenced by OFFSET 0),
        // as in `coverage_in_boxes`: a join could be planned as a scan of every row when
        // the statistics lag a fast-growing table.
        sqlx::query(
            "SELECT DISTINCT ON (o.obs_seq) o.obs_seq, o.lat, o.lon
             FROM UNNEST($2::float8[], $3::float8[], $4::float8[]) AS p(lat, lon, r)
             CROSS JOIN LATERAL (
                 SELECT o.obs_seq, ST_Y(o.centroid::geometry) AS lat, ST_X(o.centroid::geometry) AS lon
                 FROM observations o
                 WHERE ST_DWithin(o.centroid, ST_SetSRID(ST_MakePoint(p.lon, p.lat), 4326)::geography, p.r, false)
                   AND coalesce(o.site_id, '') = $1 AND o.obs_seq + 0 < $5 AND o.host_seq IS NULL
                 OFFSET 0) o
             ORDER BY o.obs_seq",
        )
        .bind(site_id)
        .bind(&lat)
        .bind(&lon)
        .bind(&radius)
        .bind(before_obs_seq)
        .fetch_all(&mut *tx)
        .await
    }
    .doing("reading the sightings near a report")?;
    Ok(rows
        .iter()
        .map(|r| (r.get(0), LatLon::new(r.get(1), r.get(2))))
        .collect())
}

/// These observations of the site (by `obs_seq`), in consolidation order.
pub async fn observations_by_seq(
    tx: &mut PgConnection,
    site_id: &str,
    obs_seqs: &[i64],
) -> Result<Vec<ReplayRow>, StoreError> {
    let rows = sqlx::query(
        "SELECT consolidation_seq, ST_Y(centroid::geometry), ST_X(centroid::geometry), captured_at, report_key, detection_id,
                module_idx, uav_id, pos_sigma_m, obs_seq
         FROM observations WHERE site_id = (SELECT $1::text) AND obs_seq = ANY($2) ORDER BY obs_seq",
    )
    .bind(site_id)
    .bind(obs_seqs)
    .fetch_all(&mut *tx)
    .await
    .doing("reading the sightings a report reaches")?;
    Ok(rows.iter().map(replay_row).collect())
}

/// Inserts a report's observations with one `COPY` (geography parsed from EWKT by PostGIS).
pub async fn insert_observations(
    tx: &mut PgConnection,
    site_id: &str,
    consolidation_seq: i64,
    rows: &[NewObservation],
) -> Result<(), StoreError> {
    if rows.is_empty() {
        return Ok(());
    }
    let mut text = CopyText::with_capacity(rows.len() * 400);
    for r in rows {
        let o = &r.observation;
        let media = o
            .media
            .as_ref()
            .map(|m| serde_json::to_string(m).expect("media serialises"));
        text.text(site_id)
            .plain(r.obs_seq)
            .plain(consolidation_seq)
            .text(&o.uav)
            .text(&r.report_id)
            .text(&o.report_key)
            .opt_text(o.flight_id.as_deref())
            .text(&o.detection_id)
            .text(o.class.name())
            .text(&o.label)
            .plain(o.conf)
            .opt_plain(o.temp_c)
            .text(&point_wkt(o.centroid))
            .text(&polygon_wkt(&o.ring))
            .opt_text(media.as_deref())
            .time(o.captured)
            .text(&r.defect_id)
            .opt_plain(r.module_idx)
            .opt_plain(o.delta_t_k)
            .opt_plain(r.pos_sigma_m)
            .opt_plain(r.host_seq);
        text.end_row();
    }
    let mut copy = tx
        .copy_in_raw(
            "COPY observations (site_id, obs_seq, consolidation_seq, uav_id, report_id, report_key, flight_id,
                detection_id, class, label, conf, temp_c, centroid, polygon, media, captured_at, defect_id, module_idx,
                delta_t_k, pos_sigma_m, host_seq)
             FROM STDIN",
        )
        .await
        .doing("starting the observations COPY")?;
    copy.send(text.as_bytes())
        .await
        .doing("sending the observations")?;
    copy.finish().await.doing("storing the observations")?;
    Ok(())
}

/// Records merges `(from, into)`: the absorbed defects' observations follow, their rows
/// point on (and so do earlier merges into them, so a redirect is one hop), and each merge is
/// logged. Set-based: a report that bridges hundreds of defects costs three statements.
pub async fn record_merges(
    tx: &mut PgConnection,
    site_id: &str,
    merges: &[(String, String)],
    reason: &str,
    report_id: Option<&str>,
) -> Result<(), StoreError> {
    if merges.is_empty() {
        return Ok(());
    }
    let from: Vec<&str> = merges.iter().map(|m| m.0.as_str()).collect();
    let into: Vec<&str> = merges.iter().map(|m| m.1.as_str()).collect();
    // Each join also states its rows as an index condition (`= ANY`): with only the join
    // to go on, and a site's statistics stale, the planner scanned every row of the site.
    sqlx::query(
        "UPDATE observations o SET defect_id = x.i FROM UNNEST($2::text[], $3::text[]) AS x(f, i)
         WHERE o.site_id = (SELECT $1::text) AND o.defect_id = ANY($2::text[]) AND o.defect_id = x.f",
    )
    .bind(site_id)
    .bind(&from)
    .bind(&into)
    .execute(&mut *tx)
    .await
    .doing("moving merged defects' observations")?;
    sqlx::query(
        "UPDATE defects d SET merged_into = x.i, updated_at = now() FROM UNNEST($2::text[], $3::text[]) AS x(f, i)
         WHERE d.site_id = (SELECT $1::text) AND d.defect_id = ANY($2::text[]) AND d.defect_id = x.f",
    )
    .bind(site_id)
    .bind(&from)
    .bind(&into)
    .execute(&mut *tx)
    .await
    .doing("marking defects merged")?;
    // Earlier merges into an absorbed defect now point at its survivor: a redirect is one hop.
    sqlx::query(
        "UPDATE defects d SET merged_into = x.i, updated_at = now() FROM UNNEST($2::text[], $3::text[]) AS x(f, i)
         WHERE d.site_id = (SELECT $1::text) AND d.merged_into = ANY($2::text[]) AND d.merged_into = x.f",
    )
    .bind(site_id)
    .bind(&from)
    .bind(&into)
    .execute(&mut *tx)
    .await
    .doing("re-pointing earlier merges")?;
    sqlx::query(
        "INSERT INTO defect_merges (site_id, from_defect, into_defect, reason, report_id)
         SELECT $1, f, i, $4, $5 FROM UNNEST($2::text[], $3::text[]) AS x(f, i)
         ON CONFLICT (site_id, from_defect) DO UPDATE SET into_defect = EXCLUDED.into_defect,
            merged_at = now(), reason = EXCLUDED.reason, report_id = EXCLUDED.report_id",
    )
    .bind(site_id)
    .bind(&from)
    .bind(&into)
    .bind(reason)
    .bind(report_id)
    .execute(&mut *tx)
    .await
    .doing("recording merges")?;
    Ok(())
}

/// The stored accumulators of the given defects (those that have one).
pub async fn accumulators(
    tx: &mut PgConnection,
    site_id: &str,
    defect_ids: &[String],
) -> Result<std::collections::HashMap<String, DefectAccumulator>, StoreError> {
    // Planned for its ids (the ingest transaction forces custom plans, `lock_site`): a
    // generic plan of this lookup once scanned the whole site (docs/BENCHMARKS.md).
    let rows = sqlx::query(
        "SELECT defect_id, acc FROM defects WHERE site_id = (SELECT $1::text) AND defect_id = ANY($2) AND acc IS NOT NULL",
    )
    .bind(site_id)
    .bind(defect_ids)
    .fetch_all(&mut *tx)
    .await
    .doing("loading defect accumulators")?;
    Ok(rows
        .into_iter()
        .filter_map(|r| {
            let id: String = r.get(0);
            let v: &[u8] = r.get(1);
            match DefectAccumulator::from_bytes(v) {
                Ok(a) => Some((id, a)),
                Err(e) => {
                    // Recomputed from the sightings instead; say so, it should not happen.
                    tracing::warn!(defect = %id, error = %e, "unreadable defect accumulator");
                    None
                }
            }
        })
        .collect())
}

/// Moves observations `(obs_seq, defect)` to other defects (border points that found a
/// nearer core), in one statement.
pub async fn move_observations(
    tx: &mut PgConnection,
    site_id: &str,
    moves: &[(i64, String)],
) -> Result<(), StoreError> {
    set_defects_by(tx, site_id, moves, "obs_seq", "moving observations").await
}

/// Moves the sightings hosted by these `(obs_seq, defect)` with their hosts (by the partial
/// `(site_id, host_seq)` index: only absorbed sightings are in it).
pub async fn move_hosted(
    tx: &mut PgConnection,
    site_id: &str,
    moves: &[(i64, String)],
) -> Result<(), StoreError> {
    set_defects_by(
        tx,
        site_id,
        moves,
        "host_seq",
        "moving absorbed sightings with their hosts",
    )
    .await
}

/// Sets `defect_id` of the rows whose `key` (`obs_seq` or `host_seq`) is one of `moves`'
/// sequence numbers to its defect, in one statement; rows already there are not rewritten.
async fn set_defects_by(
    tx: &mut PgConnection,
    site_id: &str,
    moves: &[(i64, String)],
    key: &'static str,
    doing: &'static str,
) -> Result<(), StoreError> {
    if moves.is_empty() {
        return Ok(());
    }
    let seqs: Vec<i64> = moves.iter().map(|m| m.0).collect();
    let into: Vec<&str> = moves.iter().map(|m| m.1.as_str()).collect();
    // `key` is one of two column names written here, never input.
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "UPDATE observations o SET defect_id = x.d FROM UNNEST($2::bigint[], $3::text[]) AS x(s, d)
         WHERE o.site_id = (SELECT $1::text) AND o.{key} = ANY($2::bigint[]) AND o.{key} = x.s
           AND o.defect_id <> x.d"
    )))
    .bind(site_id)
    .bind(&seqs)
    .bind(&into)
    .execute(&mut *tx)
    .await
    .doing(doing)?;
    Ok(())
}

/// Every observation of the given defects, grouped by defect.
pub async fn defect_members(
    tx: &mut PgConnection,
    site_id: &str,
    defect_ids: &[String],
) -> Result<Vec<(String, Observation)>, StoreError> {
    let rows = sqlx::query(
        "SELECT defect_id, report_key, detection_id, uav_id, flight_id, class, label, conf, temp_c,
                ST_Y(centroid::geometry), ST_X(centroid::geometry), ST_AsText(polygon::geometry), captured_at, media, delta_t_k
         FROM observations WHERE site_id = (SELECT $1::text) AND defect_id = ANY($2) ORDER BY defect_id, obs_seq",
    )
    .bind(site_id)
    .bind(defect_ids)
    .fetch_all(&mut *tx)
    .await
    .doing("loading the members of changed defects")?;
    rows.into_iter()
        .map(|r| {
            let class: String = r.get(5);
            let wkt: String = r.get(11);
            let media: Option<Value> = r.get(13);
            Ok((
                r.get(0),
                Observation {
                    site_id: site_id.to_string(),
                    report_key: r.get(1),
                    detection_id: r.get(2),
                    uav: r.get(3),
                    flight_id: r.get(4),
                    class: DefectClass::from_label(&class),
                    label: r.get(6),
                    conf: r.get(7),
                    temp_c: r.get(8),
                    delta_t_k: r.get(14),
                    centroid: LatLon::new(r.get(9), r.get(10)),
                    ring: parse_polygon_wkt(&wkt),
                    captured: r.get(12),
                    media: media.map(pvfleet_core::merge::media_from_value),
                    frames: None,
                },
            ))
        })
        .collect()
}

/// Writes defect summaries (insert or update), keeping operator status.
pub async fn upsert_defects(
    tx: &mut PgConnection,
    site_id: &str,
    defects: &[(&DefectSummary, &DefectAccumulator)],
    marks: &[DefectMarks],
    evidence: &[EvidenceRow],
) -> Result<(), StoreError> {
    assert_eq!(defects.len(), marks.len(), "one set of marks per defect");
    assert_eq!(defects.len(), evidence.len(), "one evidence row per defect");
    debug_assert!(defects
        .iter()
        .zip(evidence)
        .all(|((d, _), e)| d.id == e.defect_id));
    let capture: Vec<&str> = marks.iter().map(|m| m.capture.name()).collect();
    let modules: Vec<Option<i32>> = marks.iter().map(|m| m.module_idx).collect();
    let states: Vec<&str> = evidence.iter().map(|e| e.state).collect();
    let p_real: Vec<Option<f64>> = evidence.iter().map(|e| e.p_real).collect();
    let covering: Vec<i32> = evidence.iter().map(|e| e.flights_covering).collect();
    if defects.is_empty() {
        return Ok(());
    }
    // One statement for all of them: a 10,000-detection flight touches thousands.
    let n = defects.len();
    let (mut id, mut class, mut label, mut hist) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let (mut cmax, mut cmean, mut temp, mut cen, mut poly) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut area, mut nobs, mut nfl, mut nuav, mut first, mut last, mut coa, mut loss, mut media) = (
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
    );
    let mut accs = Vec::with_capacity(n);
    let mut dts = Vec::with_capacity(n);
    for &(d, acc) in defects {
        accs.push(acc.to_bytes());
        let h: serde_json::Map<String, Value> = d
            .class_histogram
            .iter()
            .map(|(c, n)| (c.name().to_string(), Value::from(*n)))
            .collect();
        id.push(d.id.clone());
        class.push(d.class.name());
        label.push(d.label.clone());
        hist.push(Value::Object(h));
        cmax.push(d.conf_max);
        cmean.push(d.conf_mean);
        temp.push(d.temp_peak_c);
        dts.push(d.delta_t_k);
        cen.push(point_wkt(d.centroid));
        poly.push(polygon_wkt(&d.polygon));
        area.push(d.area_m2);
        nobs.push(d.observation_count as i32);
        nfl.push(d.flight_count as i32);
        nuav.push(d.uav_count as i32);
        first.push(d.first_seen);
        last.push(d.last_seen);
        coa.push(d.coa.number() as i16);
        loss.push(d.power_loss_fraction);
        media.push(
            d.media
                .as_ref()
                .map(|m| serde_json::to_value(m).expect("media serialises")),
        );
    }
    sqlx::query(
        // INSERT … ON CONFLICT, not UPDATE … FROM UNNEST + INSERT: the UPDATE's join is a
        // planner choice, and with a site's statistics stale it chose to scan every defect
        // of the site (20,000 rows for a 50-detection report; found by the ingest bench).
        // ON CONFLICT always probes the primary key.
        "INSERT INTO defects (site_id, defect_id, class, label, class_histogram, conf_max, conf_mean, temp_peak_c,
            centroid, polygon, area_m2, observation_count, flight_count, uav_count, first_seen, last_seen, coa,
            power_loss_fraction, media, acc, delta_t_k, capture_validity, module_idx,
            evidence_state, p_real, flights_covering)
         SELECT $1, i, c, l, h, cx, cm, t, ST_GeogFromText(ce), ST_GeogFromText(po), a, no, nf, nu, fs, ls, co, lo, me, ac, dt, cv, mi,
                es, pr, fc
         FROM UNNEST($2::text[], $3::text[], $4::text[], $5::jsonb[], $6::float8[], $7::float8[], $8::float8[],
                     $9::text[], $10::text[], $11::float8[], $12::int4[], $13::int4[], $14::int4[],
                     $15::timestamptz[], $16::timestamptz[], $17::int2[], $18::float8[], $19::jsonb[], $20::bytea[],
                     $21::float8[], $22::text[], $23::int4[], $24::text[], $25::float8[], $26::int4[])
              AS x(i, c, l, h, cx, cm, t, ce, po, a, no, nf, nu, fs, ls, co, lo, me, ac, dt, cv, mi, es, pr, fc)
         ON CONFLICT (site_id, defect_id) DO UPDATE SET class = EXCLUDED.class, label = EXCLUDED.label,
            class_histogram = EXCLUDED.class_histogram, conf_max = EXCLUDED.conf_max, conf_mean = EXCLUDED.conf_mean,
            temp_peak_c = EXCLUDED.temp_peak_c, centroid = EXCLUDED.centroid, polygon = EXCLUDED.polygon,
            area_m2 = EXCLUDED.area_m2, observation_count = EXCLUDED.observation_count,
            flight_count = EXCLUDED.flight_count, uav_count = EXCLUDED.uav_count, first_seen = EXCLUDED.first_seen,
            last_seen = EXCLUDED.last_seen, coa = EXCLUDED.coa, power_loss_fraction = EXCLUDED.power_loss_fraction,
            media = EXCLUDED.media, acc = EXCLUDED.acc, delta_t_k = EXCLUDED.delta_t_k, merged_into = NULL,
            capture_validity = EXCLUDED.capture_validity, module_idx = EXCLUDED.module_idx,
            evidence_state = EXCLUDED.evidence_state, p_real = EXCLUDED.p_real,
            flights_covering = EXCLUDED.flights_covering, updated_at = now()",
    )
    .bind(site_id)
    .bind(&id)
    .bind(&class)
    .bind(&label)
    .bind(&hist)
    .bind(&cmax)
    .bind(&cmean)
    .bind(&temp)
    .bind(&cen)
    .bind(&poly)
    .bind(&area)
    .bind(&nobs)
    .bind(&nfl)
    .bind(&nuav)
    .bind(&first)
    .bind(&last)
    .bind(&coa)
    .bind(&loss)
    .bind(&media)
    .bind(&accs)
    .bind(&dts)
    .bind(&capture)
    .bind(&modules)
    .bind(&states)
    .bind(&p_real)
    .bind(&covering)
    .execute(&mut *tx)
    .await
    .doing("writing the changed defects")?;
    fold_defect_counts(tx, site_id).await
}

/// Folds the site's committed `defect_counts` deltas (and this transaction's) into one row
/// per group (migration 0020): what a reader sums stays a few dozen rows. Rows appended by
/// transactions not yet committed are not seen, so not folded, and count once when they
/// commit. Empty groups go, but for the one holding the site's last change time.
pub(super) async fn fold_defect_counts(
    tx: &mut PgConnection,
    site_id: &str,
) -> Result<(), StoreError> {
    sqlx::query(
        "WITH gone AS (DELETE FROM defect_counts WHERE site_id = $1 RETURNING *),
              last AS (SELECT max(changed_at) AS at FROM gone)
         INSERT INTO defect_counts
         SELECT g.site_id, g.class, g.coa, g.status, g.evidence_state, g.invalid,
                sum(g.n), sum(g.loss), max(g.changed_at)
         FROM gone g GROUP BY 1, 2, 3, 4, 5, 6
         HAVING sum(g.n) <> 0 OR max(g.changed_at) = (SELECT at FROM last)",
    )
    .bind(site_id)
    .execute(&mut *tx)
    .await
    .doing("folding the defect counts")?;
    Ok(())
}

/// Stores the report, its flight, and advances the site's counters.
pub async fn insert_report(tx: &mut PgConnection, r: &StoredReport<'_>) -> Result<(), StoreError> {
    // One statement: the report, its flight (when named) and the site's counters.
    sqlx::query(
        "WITH report AS (
            INSERT INTO reports (site_id, uav_id, report_id, body_sha256, raw, transport, byte_size, flight_id, ts_utc,
                detections, consolidation_seq, result)
            VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)
         ), inspection AS (
            INSERT INTO inspections (site_id, inspection_id, name, created_by)
            SELECT $1, $17, $17, 'report ' || $2 || '/' || $3 WHERE $8::text IS NOT NULL AND $17::text IS NOT NULL
                -- Only when the flight joins it (a flight in an inspection stays there).
                AND NOT EXISTS (SELECT 1 FROM flights f WHERE f.site_id = $1 AND f.uav_id = $2
                    AND f.flight_id = $8 AND f.inspection_id IS NOT NULL)
            ON CONFLICT DO NOTHING
         ), flight AS (
            INSERT INTO flights (site_id, flight_id, uav_id, first_report_at, last_report_at, reports, detections,
                min_lat, min_lon, max_lat, max_lon, inspection_id)
            SELECT $1, $8, $2, $9, $9, 1, $10, $13, $14, $15, $16, $17 WHERE $8::text IS NOT NULL
            ON CONFLICT (site_id, uav_id, flight_id) DO UPDATE SET
                inspection_id = COALESCE(flights.inspection_id, EXCLUDED.inspection_id),
                first_report_at = LEAST(flights.first_report_at, EXCLUDED.first_report_at),
                last_report_at = GREATEST(flights.last_report_at, EXCLUDED.last_report_at),
                reports = flights.reports + 1, detections = flights.detections + EXCLUDED.detections,
                min_lat = LEAST(flights.min_lat, EXCLUDED.min_lat), min_lon = LEAST(flights.min_lon, EXCLUDED.min_lon),
                max_lat = GREATEST(flights.max_lat, EXCLUDED.max_lat), max_lon = GREATEST(flights.max_lon, EXCLUDED.max_lon)
         )
         UPDATE sites SET consolidation_seq = $11, observation_count = observation_count + $10 WHERE site_id = $1",
    )
    .bind(r.site_id)
    .bind(r.uav_id)
    .bind(r.report_id)
    .bind(r.body_sha256)
    .bind(r.raw)
    .bind(r.transport)
    .bind(r.raw.len() as i32)
    .bind(r.flight_id)
    .bind(r.ts_utc)
    .bind(r.detections)
    .bind(r.consolidation_seq)
    .bind(r.result)
    .bind(r.bbox.map(|b| b[0]))
    .bind(r.bbox.map(|b| b[1]))
    .bind(r.bbox.map(|b| b[2]))
    .bind(r.bbox.map(|b| b[3]))
    .bind(r.inspection_id)
    .execute(&mut *tx)
    .await
    .doing("storing the report")?;
    Ok(())
}

/// Keeps a refused report for diagnosis (its own short transaction).
pub async fn insert_rejected(
    pool: &PgPool,
    site_id: Option<&str>,
    uav_id: Option<&str>,
    transport: &str,
    raw: &[u8],
    reason: &str,
    problems: &Value,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO rejected_reports (site_id, uav_id, transport, raw, reason, problems) VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(site_id.unwrap_or(""))
    .bind(uav_id)
    .bind(transport)
    .bind(raw)
    .bind(reason)
    .bind(problems)
    .execute(pool)
    .await
    .doing("storing a rejected report")?;
    Ok(())
}

/// Whether a UAV's report is stored: (site, received time, consolidation seq).
pub async fn report_status(
    pool: &PgPool,
    uav_id: &str,
    report_id: &str,
) -> Result<Vec<(String, DateTime<Utc>, i64)>, StoreError> {
    let rows = sqlx::query(
        "SELECT site_id, received_at, consolidation_seq FROM reports WHERE uav_id = $1 AND report_id = $2
         ORDER BY received_at, site_id",
    )
    .bind(uav_id)
    .bind(report_id)
    .fetch_all(pool)
    .await
    .doing("looking up a report")?;
    Ok(rows
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2)))
        .collect())
}

/// Reopens the resolved defects among `defect_ids` that a report observed again, with an
/// audit entry each; returns their ids (the caller journals them).
pub async fn reopen_resolved(
    tx: &mut sqlx::PgConnection,
    site_id: &str,
    defect_ids: &[&str],
    report_id: &str,
) -> Result<Vec<String>, StoreError> {
    if defect_ids.is_empty() {
        return Ok(vec![]);
    }
    let reopened: Vec<String> = sqlx::query_scalar(
        "UPDATE defects SET status = 'open', updated_at = now()
         WHERE site_id = (SELECT $1::text) AND defect_id = ANY($2) AND status = 'resolved' RETURNING defect_id",
    )
    .bind(site_id)
    .bind(defect_ids)
    .fetch_all(&mut *tx)
    .await
    .doing("reopening resolved defects seen again")?;
    for id in &reopened {
        log_change(
            tx,
            site_id,
            id,
            AuditEntry {
                from: "resolved",
                to: "open",
                actor: "pvfleet",
                token_id: None,
                comment: Some("observed again after it was resolved"),
                report_id: Some(report_id),
            },
        )
        .await?;
    }
    Ok(reopened)
}

/// A PostgreSQL write transaction.
pub struct PgTx(pub sqlx::Transaction<'static, sqlx::Postgres>);

impl SiteTx for PgTx {
    async fn lock_site(&mut self, site_id: &str) -> Result<Option<LockedSite>, StoreError> {
        lock_site(&mut self.0, site_id).await
    }

    async fn load_layout(&mut self, site_id: &str) -> Result<Option<ModuleLayout>, StoreError> {
        load_layout(&mut self.0, site_id).await
    }

    async fn precheck(
        &mut self,
        site_id: &str,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Precheck, StoreError> {
        precheck(&mut self.0, site_id, uav_id, report_id).await
    }

    async fn observations_since(
        &mut self,
        site_id: &str,
        from_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError> {
        observations_since(&mut self.0, site_id, from_obs_seq).await
    }

    async fn observations_near(
        &mut self,
        site_id: &str,
        probes: &[Probe],
        tiles: Option<&[i64]>,
        before_obs_seq: i64,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        observations_near(&mut self.0, site_id, probes, tiles, before_obs_seq).await
    }

    async fn observations_by_seq(
        &mut self,
        site_id: &str,
        obs_seqs: &[i64],
    ) -> Result<Vec<ReplayRow>, StoreError> {
        observations_by_seq(&mut self.0, site_id, obs_seqs).await
    }

    async fn insert_observations(
        &mut self,
        site_id: &str,
        consolidation_seq: i64,
        rows: &[NewObservation],
    ) -> Result<(), StoreError> {
        insert_observations(&mut self.0, site_id, consolidation_seq, rows).await
    }

    async fn record_merges(
        &mut self,
        site_id: &str,
        merges: &[(String, String)],
        reason: &str,
        report_id: Option<&str>,
    ) -> Result<(), StoreError> {
        record_merges(&mut self.0, site_id, merges, reason, report_id).await
    }

    async fn accumulators(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, DefectAccumulator>, StoreError> {
        accumulators(&mut self.0, site_id, defect_ids).await
    }

    async fn move_observations(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        move_observations(&mut self.0, site_id, moves).await
    }

    async fn move_hosted(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        move_hosted(&mut self.0, site_id, moves).await
    }

    async fn defect_members(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<Vec<(String, Observation)>, StoreError> {
        defect_members(&mut self.0, site_id, defect_ids).await
    }

    async fn upsert_defects(
        &mut self,
        site_id: &str,
        defects: &[(&DefectSummary, &DefectAccumulator)],
        marks: &[DefectMarks],
        evidence: &[EvidenceRow],
    ) -> Result<(), StoreError> {
        upsert_defects(&mut self.0, site_id, defects, marks, evidence).await
    }

    async fn journal(&mut self, site_id: &str, events: &[JournalEvent]) -> Result<(), StoreError> {
        journal(&mut self.0, site_id, events).await
    }

    async fn reopen_resolved(
        &mut self,
        site_id: &str,
        defect_ids: &[&str],
        report_id: &str,
    ) -> Result<Vec<String>, StoreError> {
        reopen_resolved(&mut self.0, site_id, defect_ids, report_id).await
    }

    async fn insert_report(&mut self, r: &StoredReport<'_>) -> Result<(), StoreError> {
        insert_report(&mut self.0, r).await
    }

    async fn replace_layout(
        &mut self,
        site_id: &str,
        layout: &ModuleLayout,
    ) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM site_modules WHERE site_id = $1")
            .bind(site_id)
            .execute(&mut *self.0)
            .await
            .doing("removing the previous layout")?;
        let idx: Vec<i32> = (0..layout.modules().len() as i32).collect();
        let ids: Vec<&str> = layout.modules().iter().map(|m| m.id.as_str()).collect();
        let wkt: Vec<String> = layout
            .modules()
            .iter()
            .map(|m| polygon_wkt(&m.ring))
            .collect();
        let props: Vec<Option<Value>> = layout
            .modules()
            .iter()
            .map(|m| {
                (!m.properties.is_empty())
                    .then(|| serde_json::to_value(&m.properties).expect("text serialises"))
            })
            .collect();
        let level =
            |f: fn(&pvfleet_core::layout::Hierarchy) -> &Option<String>| -> Vec<Option<&str>> {
                layout
                    .modules()
                    .iter()
                    .map(|m| f(&m.hierarchy).as_deref())
                    .collect()
            };
        sqlx::query(
            "INSERT INTO site_modules (site_id, module_idx, module_id, footprint, properties, inverter, combiner,
                string_name, table_name)
             SELECT $1, i, m, ST_GeogFromText(w), p, inv, cb, st, tb
             FROM UNNEST($2::int4[], $3::text[], $4::text[], $5::jsonb[], $6::text[], $7::text[], $8::text[], $9::text[])
                AS x(i, m, w, p, inv, cb, st, tb)",
        )
        .bind(site_id)
        .bind(&idx)
        .bind(&ids)
        .bind(&wkt)
        .bind(&props)
        .bind(level(|h| &h.inverter))
        .bind(level(|h| &h.combiner))
        .bind(level(|h| &h.string))
        .bind(level(|h| &h.table))
        .execute(&mut *self.0)
        .await
        .doing("storing the layout")?;
        sqlx::query(
            "UPDATE sites SET layout_version = layout_version + 1, inverters = $2 WHERE site_id = $1",
        )
        .bind(site_id)
        .bind(serde_json::to_value(layout_inverters(layout)).expect("names serialise"))
        .execute(&mut *self.0)
            .await
            .doing("bumping the layout version")?;
        Ok(())
    }

    async fn observation_positions(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT obs_seq, ST_Y(centroid::geometry), ST_X(centroid::geometry) FROM observations
             WHERE site_id = $1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading sightings to snap")?;
        Ok(rows
            .iter()
            .map(|r| (r.get(0), LatLon::new(r.get(1), r.get(2))))
            .collect())
    }

    async fn set_observation_modules(
        &mut self,
        site_id: &str,
        modules: &[(i64, Option<i32>)],
    ) -> Result<(), StoreError> {
        let seqs: Vec<i64> = modules.iter().map(|m| m.0).collect();
        let idx: Vec<Option<i32>> = modules.iter().map(|m| m.1).collect();
        sqlx::query(
            "UPDATE observations o SET module_idx = x.m FROM UNNEST($2::bigint[], $3::int4[]) AS x(s, m)
             WHERE o.site_id = $1 AND o.obs_seq = x.s",
        )
        .bind(site_id)
        .bind(&seqs)
        .bind(&idx)
        .execute(&mut *self.0)
        .await
        .doing("snapping sightings to modules")?;
        Ok(())
    }

    async fn save_clustering(
        &mut self,
        site_id: &str,
        settings: &LockedSite,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE sites SET eps_m = $2, min_pts = $3, consolidation = $4, split = $5, pos_sigma_m = $6,
                split_reports = $7
             WHERE site_id = $1",
        )
        .bind(site_id)
        .bind(settings.eps_m)
        .bind(settings.min_pts)
        .bind(if settings.module_aware {
            "module_aware"
        } else {
            "plain"
        })
        .bind(if settings.split { "statistical" } else { "none" })
        .bind(settings.pos_sigma_m)
        .bind(settings.split_reports)
        .execute(&mut *self.0)
        .await
        .doing("saving the site's settings")?;
        Ok(())
    }

    async fn observation_defects(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<StoredAssignment>, StoreError> {
        Ok(sqlx::query(
            "SELECT obs_seq, defect_id, host_seq FROM observations WHERE site_id = $1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading the current assignment")?
        .into_iter()
        .map(|r| StoredAssignment {
            obs_seq: r.get(0),
            defect_id: r.get(1),
            host_seq: r.get(2),
        })
        .collect())
    }

    async fn set_observation_hosts(
        &mut self,
        site_id: &str,
        hosts: &[(i64, Option<i64>)],
    ) -> Result<(), StoreError> {
        if hosts.is_empty() {
            return Ok(());
        }
        let seqs: Vec<i64> = hosts.iter().map(|h| h.0).collect();
        let host: Vec<Option<i64>> = hosts.iter().map(|h| h.1).collect();
        sqlx::query(
            "UPDATE observations o SET host_seq = x.h FROM UNNEST($2::bigint[], $3::bigint[]) AS x(s, h)
             WHERE o.site_id = (SELECT $1::text) AND o.obs_seq = ANY($2::bigint[]) AND o.obs_seq = x.s",
        )
        .bind(site_id)
        .bind(&seqs)
        .bind(&host)
        .execute(&mut *self.0)
        .await
        .doing("recording the absorbed sightings' hosts")?;
        Ok(())
    }

    async fn save_severity(
        &mut self,
        site_id: &str,
        coa2_delta_t_k: f64,
        coa3_delta_t_k: f64,
        module_power_w: Option<f64>,
    ) -> Result<f64, StoreError> {
        sqlx::query_scalar(
            "UPDATE sites SET coa2_delta_t_k = $2, coa3_delta_t_k = $3, module_power_w = COALESCE($4, module_power_w)
             WHERE site_id = $1 RETURNING module_power_w",
        )
        .bind(site_id)
        .bind(coa2_delta_t_k)
        .bind(coa3_delta_t_k)
        .bind(module_power_w)
        .fetch_one(&mut *self.0)
        .await
        .doing("saving the severity settings")
    }

    async fn live_grades(&mut self, site_id: &str) -> Result<Vec<GradeRow>, StoreError> {
        Ok(sqlx::query(
            "SELECT defect_id, class, delta_t_k, coa, temp_peak_c FROM defects
             WHERE site_id = $1 AND merged_into IS NULL ORDER BY defect_id",
        )
        .bind(site_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading the site's defects")?
        .iter()
        .map(|r| GradeRow {
            defect_id: r.get("defect_id"),
            class: r.get("class"),
            delta_t_k: r.get("delta_t_k"),
            coa: r.get("coa"),
            temp_peak_c: r.get("temp_peak_c"),
        })
        .collect())
    }

    async fn set_coas(&mut self, site_id: &str, coas: &[(String, i16)]) -> Result<(), StoreError> {
        if coas.is_empty() {
            return Ok(());
        }
        let ids: Vec<&str> = coas.iter().map(|c| c.0.as_str()).collect();
        let values: Vec<i16> = coas.iter().map(|c| c.1).collect();
        sqlx::query(
            "UPDATE defects d SET coa = x.c, updated_at = now() FROM UNNEST($2::text[], $3::int2[]) AS x(i, c)
             WHERE d.site_id = (SELECT $1::text) AND d.defect_id = ANY($2::text[]) AND d.defect_id = x.i",
        )
        .bind(site_id)
        .bind(&ids)
        .bind(&values)
        .execute(&mut *self.0)
        .await
        .doing("regrading defects")?;
        Ok(())
    }

    async fn carry_workflow(
        &mut self,
        site_id: &str,
        renames: &[(String, String)],
    ) -> Result<(), StoreError> {
        if renames.is_empty() {
            return Ok(());
        }
        let old: Vec<&str> = renames.iter().map(|r| r.0.as_str()).collect();
        let new: Vec<&str> = renames.iter().map(|r| r.1.as_str()).collect();
        sqlx::query(
            "UPDATE defects d SET status = o.status, created_at = o.created_at
             FROM UNNEST($2::text[], $3::text[]) AS x(old, new)
             JOIN defects o ON o.site_id = $1 AND o.defect_id = x.old
             WHERE d.site_id = $1 AND d.defect_id = x.new",
        )
        .bind(site_id)
        .bind(&old)
        .bind(&new)
        .execute(&mut *self.0)
        .await
        .doing("carrying renamed defects' status")?;
        sqlx::query(
            "UPDATE defect_status_changes c SET defect_id = x.new
             FROM UNNEST($2::text[], $3::text[]) AS x(old, new)
             WHERE c.site_id = $1 AND c.defect_id = x.old",
        )
        .bind(site_id)
        .bind(&old)
        .bind(&new)
        .execute(&mut *self.0)
        .await
        .doing("carrying renamed defects' status history")?;
        Ok(())
    }

    async fn insert_coverage(
        &mut self,
        site_id: &str,
        rows: &[CoverageRow],
    ) -> Result<(), StoreError> {
        if rows.is_empty() {
            return Ok(());
        }
        let seqs: Vec<i64> = rows.iter().map(|r| r.consolidation_seq).collect();
        let idx: Vec<i32> = rows.iter().map(|r| r.idx).collect();
        let keys: Vec<&str> = rows.iter().map(|r| r.flight_key.as_str()).collect();
        let rings: Vec<Value> = rows.iter().map(CoverageRow::ring_json).collect();
        let boxes: Vec<[f64; 4]> = rows.iter().map(CoverageRow::bbox).collect();
        let col = |k: usize| boxes.iter().map(|b| b[k]).collect::<Vec<f64>>();
        sqlx::query(
            "INSERT INTO report_coverage (site_id, consolidation_seq, idx, flight_key, ring, min_lat, min_lon, max_lat, max_lon)
             SELECT $1, * FROM UNNEST($2::int8[], $3::int4[], $4::text[], $5::jsonb[], $6::float8[], $7::float8[], $8::float8[], $9::float8[])",
        )
        .bind(site_id)
        .bind(&seqs)
        .bind(&idx)
        .bind(&keys)
        .bind(&rings)
        .bind(col(0))
        .bind(col(1))
        .bind(col(2))
        .bind(col(3))
        .execute(&mut *self.0)
        .await
        .doing("keeping a report's coverage")?;
        Ok(())
    }

    async fn coverage_in_boxes(
        &mut self,
        site_id: &str,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<CoverageRow>, StoreError> {
        let col = |k: usize| boxes.iter().map(|b| b[k]).collect::<Vec<f64>>();
        // The box expression is the one report_coverage_box indexes (0011).
        // Driven from the boxes, one index scan each; the site is written so that the
        // primary key cannot serve it (see `observations_near`). Each box is its own
        // subquery (LATERAL, fenced by OFFSET 0 so it is not flattened into a join): with
        // the table's statistics behind a fast-growing site, the planner once joined the
        // boxes to a sequential scan of every coverage row (250–340 ms a read in the soak).
        let rows = sqlx::query(
            "SELECT DISTINCT ON (c.consolidation_seq, c.idx) c.consolidation_seq, c.idx, c.flight_key, c.ring
             FROM UNNEST($2::float8[], $3::float8[], $4::float8[], $5::float8[]) AS b(lat0, lon0, lat1, lon1)
             CROSS JOIN LATERAL (
                 SELECT c.consolidation_seq, c.idx, c.flight_key, c.ring FROM report_coverage c
                 WHERE box(point(c.min_lon, c.min_lat), point(c.max_lon, c.max_lat))
                       && box(point(b.lon0, b.lat0), point(b.lon1, b.lat1))
                   AND coalesce(c.site_id, '') = $1
                 OFFSET 0) c
             ORDER BY c.consolidation_seq, c.idx",
        )
        .bind(site_id)
        .bind(col(0))
        .bind(col(1))
        .bind(col(2))
        .bind(col(3))
        .fetch_all(&mut *self.0)
        .await
        .doing("reading the coverage near a defect")?;
        Ok(rows.iter().map(coverage_row).collect())
    }

    async fn live_defects_in_box(
        &mut self,
        site_id: &str,
        bbox: [f64; 4],
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, ST_Y(centroid::geometry), ST_X(centroid::geometry) FROM defects
             WHERE site_id = (SELECT $1::text) AND merged_into IS NULL AND evidence_state <> 'transient'
               AND centroid && ST_MakeEnvelope($3, $2, $5, $4, 4326)::geography",
        )
        .bind(site_id)
        .bind(bbox[0])
        .bind(bbox[1])
        .bind(bbox[2])
        .bind(bbox[3])
        .fetch_all(&mut *self.0)
        .await
        .doing("finding the defects a report's coverage holds")?;
        Ok(rows
            .iter()
            .map(|r| (r.get(0), LatLon::new(r.get(1), r.get(2))))
            .collect())
    }

    async fn evidence_states(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, EvidenceRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, evidence_state, p_real, flights_covering FROM defects
             WHERE site_id = (SELECT $1::text) AND defect_id = ANY($2)",
        )
        .bind(site_id)
        .bind(defect_ids)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading defects' evidence")?;
        Ok(rows
            .iter()
            .map(|r| EvidenceRow::stored(r.get(0), r.get(1), r.get(2), r.get(3)))
            .collect())
    }

    async fn set_evidence(
        &mut self,
        site_id: &str,
        rows: &[EvidenceRow],
    ) -> Result<(), StoreError> {
        if rows.is_empty() {
            return Ok(());
        }
        let ids: Vec<&str> = rows.iter().map(|r| r.defect_id.as_str()).collect();
        let states: Vec<&str> = rows.iter().map(|r| r.state).collect();
        let p: Vec<Option<f64>> = rows.iter().map(|r| r.p_real).collect();
        let covering: Vec<i32> = rows.iter().map(|r| r.flights_covering).collect();
        sqlx::query(
            "UPDATE defects d SET evidence_state = x.s, p_real = x.p, flights_covering = x.c
             FROM UNNEST($2::text[], $3::text[], $4::float8[], $5::int4[]) AS x(i, s, p, c)
             WHERE d.site_id = (SELECT $1::text) AND d.defect_id = ANY($2::text[]) AND d.defect_id = x.i",
        )
        .bind(site_id)
        .bind(&ids)
        .bind(&states)
        .bind(&p)
        .bind(&covering)
        .execute(&mut *self.0)
        .await
        .doing("writing defects' evidence")?;
        Ok(())
    }

    async fn set_defect_id_scheme(&mut self, site_id: &str, scheme: i16) -> Result<(), StoreError> {
        sqlx::query("UPDATE sites SET defect_id_scheme = $2 WHERE site_id = $1")
            .bind(site_id)
            .bind(scheme)
            .execute(&mut *self.0)
            .await
            .doing("recording the site's defect id scheme")?;
        Ok(())
    }

    async fn flight_conditions(
        &mut self,
        site_id: &str,
        flight_id: &str,
        uav_id: Option<&str>,
    ) -> Result<Vec<FlightConditionsRow>, StoreError> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {FLIGHT_CONDITIONS} FROM flights
             WHERE site_id = $1 AND flight_id = $2 AND ($3::text IS NULL OR uav_id = $3) ORDER BY uav_id"
        )))
        .bind(site_id)
        .bind(flight_id)
        .bind(uav_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading a flight's conditions")?;
        Ok(rows.iter().map(flight_conditions_row).collect())
    }

    async fn graded_flights(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<FlightConditionsRow>, StoreError> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {FLIGHT_CONDITIONS} FROM flights
             WHERE site_id = $1 AND (conditions_reported IS NOT NULL OR conditions_posted IS NOT NULL)
             ORDER BY uav_id, flight_id"
        )))
        .bind(site_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading the site's flight conditions")?;
        Ok(rows.iter().map(flight_conditions_row).collect())
    }

    async fn save_flight_conditions(
        &mut self,
        site_id: &str,
        row: &FlightConditionsRow,
        at: chrono::DateTime<chrono::Utc>,
    ) -> Result<(), StoreError> {
        let reported = row
            .reported
            .as_ref()
            .map(|r| serde_json::to_value(r).expect("a conditions range serialises"));
        let posted = row
            .posted
            .as_ref()
            .map(|p| serde_json::to_value(p).expect("conditions serialise"));
        sqlx::query(
            "INSERT INTO flights (site_id, flight_id, uav_id, first_report_at, last_report_at, reports, detections,
                conditions_reported, conditions_posted, conditions_posted_at, conditions_posted_by, flight_hash, validity)
             VALUES ($1, $2, $3, $4, $4, 0, 0, $5, $6, $7, $8, $9, $10)
             ON CONFLICT (site_id, uav_id, flight_id) DO UPDATE SET
                conditions_reported = EXCLUDED.conditions_reported, conditions_posted = EXCLUDED.conditions_posted,
                conditions_posted_at = EXCLUDED.conditions_posted_at, conditions_posted_by = EXCLUDED.conditions_posted_by,
                flight_hash = EXCLUDED.flight_hash, validity = EXCLUDED.validity",
        )
        .bind(site_id)
        .bind(&row.flight_id)
        .bind(&row.uav_id)
        .bind(at)
        .bind(reported)
        .bind(posted)
        .bind(row.posted_at)
        .bind(&row.posted_by)
        .bind(row.flight_hash() as i64)
        .bind(row.validity.name())
        .execute(&mut *self.0)
        .await
        .doing("writing a flight's conditions")?;
        Ok(())
    }

    async fn flight_validities(
        &mut self,
        site_id: &str,
        flight_hashes: &[u64],
    ) -> Result<HashMap<u64, CaptureValidity>, StoreError> {
        if flight_hashes.is_empty() {
            return Ok(HashMap::new());
        }
        let hashes: Vec<i64> = flight_hashes.iter().map(|h| *h as i64).collect();
        let rows = sqlx::query(
            "SELECT flight_hash, validity FROM flights
             WHERE site_id = (SELECT $1::text) AND validity <> 'unknown' AND flight_hash = ANY($2)",
        )
        .bind(site_id)
        .bind(&hashes)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading flights' validity")?;
        Ok(rows
            .iter()
            .filter_map(|r| {
                let v = CaptureValidity::from_name(r.get::<&str, _>(1))?;
                Some((r.get::<i64, _>(0) as u64, v))
            })
            .collect())
    }

    async fn defects_of_flight(
        &mut self,
        site_id: &str,
        uav_id: &str,
        flight_id: &str,
    ) -> Result<Vec<String>, StoreError> {
        let rows = sqlx::query(
            "SELECT DISTINCT o.defect_id FROM reports r JOIN observations o
                ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
             JOIN defects d ON d.site_id = o.site_id AND d.defect_id = o.defect_id AND d.merged_into IS NULL
             WHERE r.site_id = $1 AND r.uav_id = $2 AND r.flight_id = $3
             ORDER BY o.defect_id",
        )
        .bind(site_id)
        .bind(uav_id)
        .bind(flight_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading a flight's defects")?;
        Ok(rows.iter().map(|r| r.get(0)).collect())
    }

    async fn set_capture_validity(
        &mut self,
        site_id: &str,
        rows: &[(String, CaptureValidity)],
    ) -> Result<(), StoreError> {
        if rows.is_empty() {
            return Ok(());
        }
        let ids: Vec<&str> = rows.iter().map(|r| r.0.as_str()).collect();
        let v: Vec<&str> = rows.iter().map(|r| r.1.name()).collect();
        sqlx::query(
            "UPDATE defects d SET capture_validity = x.v, updated_at = now()
             FROM UNNEST($2::text[], $3::text[]) AS x(i, v)
             WHERE d.site_id = (SELECT $1::text) AND d.defect_id = ANY($2::text[]) AND d.defect_id = x.i
               AND d.capture_validity IS DISTINCT FROM x.v",
        )
        .bind(site_id)
        .bind(&ids)
        .bind(&v)
        .execute(&mut *self.0)
        .await
        .doing("writing defects' capture validity")?;
        Ok(())
    }

    async fn live_defect_centroids(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, ST_Y(centroid::geometry), ST_X(centroid::geometry) FROM defects
             WHERE site_id = $1 AND merged_into IS NULL",
        )
        .bind(site_id)
        .fetch_all(&mut *self.0)
        .await
        .doing("reading live defects' centroids")?;
        Ok(rows
            .iter()
            .map(|r| (r.get(0), LatLon::new(r.get(1), r.get(2))))
            .collect())
    }

    async fn set_defect_modules(
        &mut self,
        site_id: &str,
        modules: &[(String, Option<i32>)],
    ) -> Result<(), StoreError> {
        if modules.is_empty() {
            return Ok(());
        }
        let ids: Vec<&str> = modules.iter().map(|m| m.0.as_str()).collect();
        let idx: Vec<Option<i32>> = modules.iter().map(|m| m.1).collect();
        sqlx::query(
            "UPDATE defects d SET module_idx = x.m
             FROM UNNEST($2::text[], $3::int4[]) AS x(i, m)
             WHERE d.site_id = (SELECT $1::text) AND d.defect_id = ANY($2::text[]) AND d.defect_id = x.i
               AND d.module_idx IS DISTINCT FROM x.m",
        )
        .bind(site_id)
        .bind(&ids)
        .bind(&idx)
        .execute(&mut *self.0)
        .await
        .doing("setting defects' modules")?;
        Ok(())
    }

    async fn save_validity_limits(
        &mut self,
        site_id: &str,
        l: &ValidityLimits,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE sites SET validity_irradiance_min_w_m2 = $2, validity_irradiance_marginal_w_m2 = $3,
                validity_wind_max_m_s = $4, validity_wind_marginal_m_s = $5, validity_cloud_max_okta = $6
             WHERE site_id = $1",
        )
        .bind(site_id)
        .bind(l.irradiance_min_w_m2)
        .bind(l.irradiance_marginal_w_m2)
        .bind(l.wind_max_m_s)
        .bind(l.wind_marginal_m_s)
        .bind(l.cloud_max_okta as i16)
        .execute(&mut *self.0)
        .await
        .doing("saving the site's capture-condition limits")?;
        Ok(())
    }

    async fn commit(self) -> Result<(), StoreError> {
        self.0.commit().await.doing("committing")
    }
}

/// The columns [`flight_conditions_row`] reads.
const FLIGHT_CONDITIONS: &str =
    "uav_id, flight_id, conditions_reported, conditions_posted, conditions_posted_at,
    conditions_posted_by, validity";

/// A flight's conditions from its row ([`FLIGHT_CONDITIONS`]).
fn flight_conditions_row(r: &sqlx::postgres::PgRow) -> FlightConditionsRow {
    FlightConditionsRow {
        uav_id: r.get(0),
        flight_id: r.get(1),
        reported: reported_conditions(r.get(2)),
        posted: posted_conditions(r.get(3)),
        posted_at: r.get(4),
        posted_by: r.get(5),
        validity: CaptureValidity::from_name(r.get::<&str, _>(6))
            .unwrap_or(CaptureValidity::Unknown),
    }
}

/// A [`CoverageRow`] from `consolidation_seq, idx, flight_key, ring`.
fn coverage_row(r: &sqlx::postgres::PgRow) -> CoverageRow {
    CoverageRow {
        consolidation_seq: r.get(0),
        idx: r.get(1),
        flight_key: r.get(2),
        ring: ring_from_json(&r.get::<Value, _>(3)),
    }
}

pub(super) async fn prune_rejected(
    store: &PgStore,
    before: chrono::DateTime<chrono::Utc>,
    keep: i64,
) -> Result<u64, StoreError> {
    let old = sqlx::query("DELETE FROM rejected_reports WHERE received_at < $1")
        .bind(before)
        .execute(&store.pool)
        .await
        .doing("forgetting old rejected reports")?
        .rows_affected();
    let over = sqlx::query(
        "DELETE FROM rejected_reports WHERE rejected_id <= (
           SELECT rejected_id FROM rejected_reports ORDER BY rejected_id DESC OFFSET $1 LIMIT 1)",
    )
    .bind(keep)
    .execute(&store.pool)
    .await
    .doing("capping the rejected reports")?
    .rows_affected();
    Ok(old + over)
}

#[cfg(test)]
mod wkb_tests {
    use super::*;

    fn wkb(little: bool, pts: &[(f64, f64)]) -> Vec<u8> {
        let mut b = vec![little as u8];
        let u = |v: u32| {
            if little {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            }
        };
        let f = |v: f64| {
            if little {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            }
        };
        b.extend(u(3));
        b.extend(u(1));
        b.extend(u(pts.len() as u32));
        for (x, y) in pts {
            b.extend(f(*x));
            b.extend(f(*y));
        }
        b
    }

    #[test]
    fn wkb_and_wkt_read_the_same_ring() {
        let pts = [
            (26.98, 49.41),
            (26.99, 49.41),
            (26.99, 49.42),
            (26.98, 49.41),
        ];
        let wkt = "POLYGON((26.98 49.41,26.99 49.41,26.99 49.42,26.98 49.41))";
        for little in [true, false] {
            assert_eq!(
                parse_polygon_wkb(&wkb(little, &pts)).unwrap(),
                parse_polygon_wkt(wkt)
            );
        }
        assert_eq!(parse_polygon_wkt(wkt).len(), 3, "open ring");
    }

    #[test]
    fn other_bytes_are_not_a_polygon() {
        let pts = [(1.0, 2.0), (3.0, 4.0), (5.0, 6.0), (1.0, 2.0)];
        let good = wkb(true, &pts);
        assert!(
            parse_polygon_wkb(&good[..good.len() - 3]).is_none(),
            "truncated"
        );
        let mut point = good.clone();
        point[1] = 1;
        assert!(parse_polygon_wkb(&point).is_none(), "a Point");
        assert!(parse_polygon_wkb(&[7]).is_none());
        assert!(parse_polygon_wkb(&[]).is_none());
    }
}
