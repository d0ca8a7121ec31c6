//! The SQL of serving defects: the filtered, sorted, cursor-paged list (also the source of
//! every export), a defect's detail, and the operator workflow's status changes.

use super::*;
use crate::store::*;
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::merge::{media_from_value, DefectSummary};
use pvfleet_core::taxonomy::{ClassOfAbnormality, DefectClass};
use serde_json::Value;
use sqlx::postgres::PgRow;
use sqlx::{PgPool, Postgres, QueryBuilder, Row};
use std::collections::BTreeMap;

/// The columns [`defect_from_row`] reads, by name.
pub const DEFECT_COLUMNS: &str =
    "d.defect_id, d.site_id, d.class, d.label, d.class_histogram, d.coa,
    d.conf_max, d.conf_mean, d.temp_peak_c, d.delta_t_k,
    ST_Y(d.centroid::geometry) AS lat, ST_X(d.centroid::geometry) AS lon, d.area_m2,
    d.power_loss_fraction, d.observation_count, d.flight_count, d.uav_count, d.first_seen,
    d.last_seen, d.status, d.media, d.evidence_state, d.p_real,
    GREATEST(d.flights_covering, d.flight_count) AS flights_covering, d.updated_at, d.capture_validity,
    m.module_id, m.inverter, m.combiner, m.string_name, m.table_name";

/// A defect's row ([`DEFECT_COLUMNS`]) as its answer.
pub fn defect_from_row(r: &PgRow) -> Defect {
    let coa: i16 = r.get("coa");
    let flights = r.get::<i32, _>("flight_count") as i64;
    Defect {
        area_m2: r.get("area_m2"),
        capture_validity: r.get("capture_validity"),
        centroid_wgs84: [r.get("lat"), r.get("lon")],
        class: r.get("class"),
        class_histogram: r
            .get::<Option<Value>, _>("class_histogram")
            .unwrap_or(Value::Null),
        coa,
        conf_max: r.get("conf_max"),
        conf_mean: r.get("conf_mean"),
        defect_id: r.get("defect_id"),
        delta_t_k: r.get("delta_t_k"),
        evidence: DefectEvidence {
            flights_covering: r.get::<i32, _>("flights_covering") as i64,
            flights_seen: flights,
            p_real: r.get("p_real"),
            state: r.get("evidence_state"),
        },
        first_seen: r.get("first_seen"),
        flights,
        label: r.get("label"),
        last_seen: r.get("last_seen"),
        media: r.get::<Option<Value>, _>("media").filter(|m| !m.is_null()),
        module: DefectModule::of(
            r.get("module_id"),
            r.get("inverter"),
            r.get("combiner"),
            r.get("string_name"),
            r.get("table_name"),
        ),
        observations: r.get::<i32, _>("observation_count") as i64,
        power_loss_fraction: r.get("power_loss_fraction"),
        severity: severity_name(coa),
        site_id: r.get("site_id"),
        status: r.get("status"),
        temp_peak_c: r.get("temp_peak_c"),
        uavs: r.get::<i32, _>("uav_count") as i64,
        updated_at: r.get("updated_at"),
    }
}

/// The CoA as a number, as this backend's severity sort index is built on it.
const COA_NUMBER: &str = "d.coa::float8";

fn sort_columns(sort: SortKey) -> Vec<&'static str> {
    sort.sort_columns(COA_NUMBER)
}

/// Builds the list's SQL: `select` columns, then the filters, order and limit.
fn build(site_id: &str, q: &DefectQuery, select: &str) -> QueryBuilder<Postgres> {
    let mut b = QueryBuilder::new("SELECT ");
    b.push(select);
    for (col, name) in sort_columns(q.sort).iter().zip(SORT_VALUES) {
        b.push(", ").push(col).push(" AS ").push(name);
    }
    b.push(" FROM ")
        .push(DEFECT_WITH_MODULE)
        .push(" WHERE d.site_id = ");
    b.push_bind(site_id);
    b.push(" AND d.merged_into IS NULL");
    if let Some([w, s, e, n]) = q.bbox {
        b.push(" AND ST_Y(d.centroid::geometry) BETWEEN ")
            .push_bind(s)
            .push(" AND ")
            .push_bind(n);
        if w <= e {
            // The geography GiST index narrows first; the exact test follows.
            b.push(" AND d.centroid && ST_MakeEnvelope(")
                .push_bind(w)
                .push(", ")
                .push_bind(s)
                .push(", ")
                .push_bind(e)
                .push(", ")
                .push_bind(n)
                .push(", 4326)::geography");
            b.push(" AND ST_X(d.centroid::geometry) BETWEEN ")
                .push_bind(w)
                .push(" AND ")
                .push_bind(e);
        } else {
            b.push(" AND (ST_X(d.centroid::geometry) >= ")
                .push_bind(w)
                .push(" OR ST_X(d.centroid::geometry) <= ")
                .push_bind(e)
                .push(")");
        }
    }
    if !q.classes.is_empty() {
        let names: Vec<&str> = q.classes.iter().map(|c| c.name()).collect();
        b.push(" AND d.class = ANY(").push_bind(names).push(")");
    }
    if !q.coas.is_empty() {
        let coas: Vec<i16> = q.coas.iter().map(|c| c.number() as i16).collect();
        b.push(" AND d.coa = ANY(").push_bind(coas).push(")");
    }
    if !q.statuses.is_empty() {
        b.push(" AND d.status = ANY(")
            .push_bind(q.statuses.clone())
            .push(")");
    }
    if !q.capture.is_empty() {
        let names: Vec<&str> = q.capture.iter().map(|v| v.name()).collect();
        b.push(" AND d.capture_validity = ANY(")
            .push_bind(names)
            .push(")");
    }
    for (col, values) in [
        ("m.inverter", &q.inverters),
        ("m.combiner", &q.combiners),
        ("m.string_name", &q.strings),
        ("m.table_name", &q.tables),
    ] {
        if !values.is_empty() {
            b.push(format!(" AND {col} = ANY("))
                .push_bind(values.clone())
                .push(")");
        }
    }
    if !q.evidence.is_empty() {
        let names: Vec<&str> = q.evidence.iter().map(|e| e.name()).collect();
        b.push(" AND d.evidence_state = ANY(")
            .push_bind(names)
            .push(")");
    }
    if let Some(c) = q.min_conf {
        b.push(" AND d.conf_max >= ").push_bind(c);
    }
    for (col, op, t) in [
        ("d.first_seen", ">=", q.first_seen_after),
        ("d.first_seen", "<=", q.first_seen_before),
        ("d.last_seen", ">=", q.last_seen_after),
        ("d.last_seen", "<=", q.last_seen_before),
    ] {
        if let Some(t) = t {
            b.push(format!(" AND {col} {op} ")).push_bind(t);
        }
    }
    if let Some(i) = &q.inspection {
        b.push(
            " AND d.defect_id IN (SELECT o.defect_id FROM flights f
              JOIN reports r ON r.site_id = f.site_id AND r.uav_id = f.uav_id AND r.flight_id = f.flight_id
              JOIN observations o ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
              WHERE f.site_id = ",
        )
        .push_bind(site_id)
        .push(" AND f.inspection_id = ")
        .push_bind(i.as_str())
        .push(")");
    }
    if let Some(f) = &q.flight {
        // Through the flight's reports: no index on observations.flight_id to pay at ingest.
        b.push(
            " AND d.defect_id IN (SELECT o.defect_id FROM reports r JOIN observations o
              ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
              WHERE r.site_id = ",
        )
        .push_bind(site_id)
        .push(" AND r.flight_id = ")
        .push_bind(f.as_str())
        .push(")");
    }
    if let Some(u) = &q.uav {
        b.push(" AND d.defect_id IN (SELECT o.defect_id FROM observations o WHERE o.site_id = ")
            .push_bind(site_id)
            .push(" AND o.uav_id = ")
            .push_bind(u.as_str())
            .push(")");
    }
    let cols = sort_columns(q.sort);
    if let Some(c) = &q.after {
        // Row comparison: everything strictly after the cursor in this order.
        b.push(" AND (");
        for col in &cols {
            b.push(col).push(", ");
        }
        b.push("d.defect_id) ")
            .push(if q.desc { "<" } else { ">" })
            .push(" (");
        for v in &c.values {
            match v {
                KeyValue::Time(t) => b.push_bind(*t),
                KeyValue::Num(x) => b.push_bind(*x),
            };
            b.push(", ");
        }
        b.push_bind(c.defect_id.as_str()).push(")");
    }
    let dir = if q.desc { " DESC" } else { " ASC" };
    b.push(" ORDER BY ");
    for col in &cols {
        b.push(col).push(dir).push(", ");
    }
    b.push("d.defect_id").push(dir);
    if let Some(n) = q.limit {
        b.push(" LIMIT ").push_bind(n);
    }
    b
}

fn key_values(row: &PgRow, sort: SortKey) -> Vec<KeyValue> {
    sort.key_types()
        .iter()
        .zip(SORT_VALUES)
        .map(|(ty, name)| match ty {
            KeyType::Time => KeyValue::Time(row.get(name)),
            KeyType::Num => KeyValue::Num(row.get(name)),
        })
        .collect()
}

/// A page of a site's live defects (merged ones excluded).
pub async fn list(pool: &PgPool, site_id: &str, q: &DefectQuery) -> Result<DefectPage, StoreError> {
    let mut b = build(site_id, &probe_query(q), DEFECT_COLUMNS);
    let rows = b.build().fetch_all(pool).await.doing("listing defects")?;
    Ok(page_of(q, &rows, |row| {
        (
            defect_from_row(row),
            key_values(row, q.sort),
            row.get("defect_id"),
        )
    }))
}

/// The columns [`summary_from_row`] reads, in its order.
const SUMMARY_COLUMNS: &str = "d.defect_id, d.class, d.label, d.class_histogram, d.conf_max, d.conf_mean, d.temp_peak_c,
    d.delta_t_k, ST_Y(d.centroid::geometry), ST_X(d.centroid::geometry), ST_AsBinary(d.polygon), d.area_m2,
    d.observation_count, d.flight_count, d.uav_count, d.first_seen, d.last_seen, d.coa, d.power_loss_fraction,
    d.media, d.status, d.site_id, d.evidence_state, d.p_real, GREATEST(d.flights_covering, d.flight_count),
    d.capture_validity, m.module_id, m.inverter, m.combiner, m.string_name, m.table_name";

/// A row of [`summary_query`] as a defect summary, with `status` and `site_id` attributes.
pub fn summary_from_row(r: &PgRow) -> DefectSummary {
    // Typed decoding (not through serde_json::Value): the exports read 100,000s of rows.
    let hist: sqlx::types::Json<BTreeMap<String, u32>> = r.get(3);
    let class_histogram: BTreeMap<DefectClass, u32> = hist
        .0
        .into_iter()
        .map(|(k, v)| (DefectClass::from_label(&k), v))
        .collect();
    let class: String = r.get(1);
    let coa: i16 = r.get(17);
    let media: Option<Value> = r.get(19);
    let wkb: &[u8] = r.get(10);
    let status: String = r.get(20);
    let site: String = r.get(21);
    let count = |i: usize| r.get::<i32, _>(i).max(0) as u32;
    let evidence_state: String = r.get(22);
    let p_real: Option<f64> = r.get(23);
    DefectSummary {
        id: r.get(0),
        class: DefectClass::from_label(&class),
        label: r.get(2),
        class_histogram,
        conf_max: r.get(4),
        conf_mean: r.get(5),
        temp_peak_c: r.get(6),
        delta_t_k: r.get(7),
        centroid: LatLon::new(r.get(8), r.get(9)),
        polygon: parse_polygon_wkb(wkb).unwrap_or_default(),
        area_m2: r.get(11),
        observation_count: count(12),
        flight_count: count(13),
        uav_count: count(14),
        first_seen: r.get(15),
        last_seen: r.get(16),
        coa: ClassOfAbnormality::try_from(coa as u8)
            .unwrap_or(ClassOfAbnormality::ThermalAbnormality),
        power_loss_fraction: r.get(18),
        media: media.map(media_from_value),
        frames: Default::default(),
        attributes: {
            let mut a = evidence_attributes(
                status,
                site,
                evidence_state,
                p_real,
                count(13),
                count(24),
                r.get(25),
            );
            let module = DefectModule::of(r.get(26), r.get(27), r.get(28), r.get(29), r.get(30));
            DefectModule::attributes(module.as_ref(), &mut a);
            a
        },
    }
}

/// The query of every defect the query selects, as [`summary_from_row`] reads them:
/// exports run it with `fetch`, so rows stream in constant memory however many defects a
/// site has.
pub fn summary_query(site_id: &str, q: &DefectQuery) -> QueryBuilder<Postgres> {
    build(site_id, q, SUMMARY_COLUMNS)
}

/// The sites holding a defect of this id, in site order.
pub async fn sites_of(pool: &PgPool, defect_id: &str) -> Result<Vec<String>, StoreError> {
    sqlx::query_scalar("SELECT site_id FROM defects WHERE defect_id = $1 ORDER BY site_id")
        .bind(defect_id)
        .fetch_all(pool)
        .await
        .doing("finding a defect's site")
}

/// Moves a defect to `to` if `allowed(from, to)` (and it is in `expected` when given), with
/// its audit entry and journal event, in one transaction that holds the defect's row.
pub async fn change_status(
    pool: &PgPool,
    c: &super::StatusChange<'_>,
) -> Result<StatusOutcome, StoreError> {
    let super::StatusChange {
        site_id,
        defect_id,
        to,
        expected,
        comment,
        actor,
        token_id,
        allowed,
    } = *c;
    let mut tx = pool.begin().await.doing("starting the status change")?;
    let row = sqlx::query(
        "SELECT status, merged_into, class, coa, temp_peak_c FROM defects WHERE site_id = $1 AND defect_id = $2 FOR UPDATE",
    )
    .bind(site_id)
    .bind(defect_id)
    .fetch_optional(&mut *tx)
    .await
    .doing("reading the defect")?
    .ok_or_else(|| StoreError::NotFound(format!("no defect {defect_id:?}")))?;
    let from: String = row.get(0);
    if let Some(survivor) = row.get::<Option<String>, _>(1) {
        return Ok(StatusOutcome::Merged(survivor));
    }
    if let Some(e) = expected {
        if e != from {
            return Ok(StatusOutcome::Refused(format!(
                "defect {defect_id} is {from}, not {e} as expected: someone changed it first"
            )));
        }
    }
    if !allowed(&from, to) {
        return Ok(StatusOutcome::Refused(format!(
            "a defect that is {from} cannot become {to}; a closed defect (resolved, false_positive) can only be reopened (open)"
        )));
    }
    if from == to {
        let v = defect_state(&mut tx, site_id, defect_id).await?;
        return Ok(StatusOutcome::Unchanged(v));
    }
    sqlx::query(
        "UPDATE defects SET status = $3, updated_at = now() WHERE site_id = $1 AND defect_id = $2",
    )
    .bind(site_id)
    .bind(defect_id)
    .bind(to)
    .execute(&mut *tx)
    .await
    .doing("changing the status")?;
    log_change(
        &mut tx,
        site_id,
        defect_id,
        AuditEntry {
            from: &from,
            to,
            actor,
            token_id: Some(token_id),
            comment,
            report_id: None,
        },
    )
    .await?;
    let class: String = row.get(2);
    let coa: i16 = row.get(3);
    let temp: Option<f64> = row.get(4);
    journal(
        &mut tx,
        site_id,
        &[status_event(
            defect_id,
            &class,
            coa.into(),
            temp,
            to,
            &from,
            actor,
            comment,
        )],
    )
    .await?;
    let v = defect_state(&mut tx, site_id, defect_id).await?;
    tx.commit().await.doing("committing the status change")?;
    Ok(StatusOutcome::Changed(v))
}

async fn defect_state(
    tx: &mut sqlx::PgConnection,
    site_id: &str,
    defect_id: &str,
) -> Result<Defect, StoreError> {
    let q =
        format!("SELECT {DEFECT_COLUMNS} FROM {DEFECT_WITH_MODULE} WHERE d.site_id = $1 AND d.defect_id = $2");
    let row = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .bind(defect_id)
        .fetch_one(&mut *tx)
        .await
        .doing("reading the defect")?;
    Ok(defect_from_row(&row))
}

/// A defect's audit trail, oldest first.
pub async fn status_history(
    pool: &PgPool,
    site_id: &str,
    defect_id: &str,
) -> Result<Vec<StatusHistoryEntry>, StoreError> {
    Ok(sqlx::query(
        "SELECT at, actor, token_id, from_status, to_status, comment, report_id
         FROM defect_status_changes WHERE site_id = $1 AND defect_id = $2 ORDER BY change_seq",
    )
    .bind(site_id)
    .bind(defect_id)
    .fetch_all(pool)
    .await
    .doing("reading a defect's status history")?
    .iter()
    .map(|h| StatusHistoryEntry {
        at: h.get("at"),
        by: h.get("actor"),
        comment: h.get("comment"),
        from: h.get("from_status"),
        report_id: h.get("report_id"),
        to: h.get("to_status"),
        token_id: h.get("token_id"),
    })
    .collect())
}

/// A defect as JSON with its observations (capture order, at most 1,000) and the
/// defects merged into it; or, for a defect that was merged away, `Err(survivor)`.
/// `None` when no defect has that id. Also returns the defect's site.
pub(super) async fn defect_detail(
    store: &PgStore,
    site_id: &str,
    defect_id: &str,
) -> Result<Option<(String, Result<DefectDetail, String>)>, StoreError> {
    let q = format!(
        "SELECT {DEFECT_COLUMNS}, d.merged_into, ST_AsGeoJSON(d.polygon)::jsonb AS polygon
         FROM {DEFECT_WITH_MODULE} WHERE d.site_id = $1 AND d.defect_id = $2"
    );
    let row = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .bind(defect_id)
        .fetch_optional(&store.pool)
        .await
        .doing("reading a defect")?;
    let Some(r) = row else { return Ok(None) };
    let site: String = r.get("site_id");
    if let Some(survivor) = r.get::<Option<String>, _>("merged_into") {
        return Ok(Some((site, Err(survivor))));
    }
    let observation_list = sqlx::query(
        "SELECT o.uav_id, o.report_id, o.flight_id, o.detection_id, o.class, o.label, o.conf, o.temp_c,
                ST_Y(o.centroid::geometry) AS lat, ST_X(o.centroid::geometry) AS lon, o.captured_at,
                o.media, m.module_id
         FROM observations o
         LEFT JOIN site_modules m ON m.site_id = o.site_id AND m.module_idx = o.module_idx
         WHERE o.site_id = $1 AND o.defect_id = $2 ORDER BY o.captured_at, o.obs_seq LIMIT 1000",
    )
    .bind(&site)
    .bind(defect_id)
    .fetch_all(&store.pool)
    .await
    .doing("reading a defect's observations")?
    .iter()
    .map(|o| DefectSighting {
        captured_utc: o.get("captured_at"),
        centroid_wgs84: [o.get("lat"), o.get("lon")],
        class: o.get("class"),
        conf: o.get("conf"),
        detection_id: o.get("detection_id"),
        flight_id: o.get("flight_id"),
        label: o.get("label"),
        media: o.get::<Option<Value>, _>("media").filter(|m| !m.is_null()),
        module_id: o.get("module_id"),
        report_id: o.get("report_id"),
        temp_c: o.get("temp_c"),
        uav: o.get("uav_id"),
    })
    .collect();
    let merged_from = sqlx::query(
        "SELECT from_defect, merged_at, reason, report_id
         FROM defect_merges WHERE site_id = $1 AND into_defect = $2 ORDER BY merged_at",
    )
    .bind(&site)
    .bind(defect_id)
    .fetch_all(&store.pool)
    .await
    .doing("reading a defect's merges")?
    .iter()
    .map(|m| DefectMerge {
        from: m.get("from_defect"),
        merged_at: m.get("merged_at"),
        reason: m.get("reason"),
        report_id: m.get("report_id"),
    })
    .collect();
    let status_history = status_history(&store.pool, &site, defect_id).await?;
    Ok(Some((
        site,
        Ok(DefectDetail {
            defect: defect_from_row(&r),
            merged_from,
            observation_list,
            polygon: r.get("polygon"),
            status_history,
        }),
    )))
}

pub(super) async fn stream_defects(
    store: &PgStore,
    site_id: &str,
    q: &DefectQuery,
    out: Sender<DefectSummary>,
) -> Result<(), StoreError> {
    use futures_util::TryStreamExt;
    let mut query = serving::summary_query(site_id, q);
    let mut rows = query.build().fetch(&store.pool);
    while let Some(row) = rows.try_next().await.doing("reading defects")? {
        if out.send(serving::summary_from_row(&row)).await.is_err() {
            break;
        }
    }
    Ok(())
}

/// The columns of a [`DefectPoint`], by the names it reads.
const POINT_COLUMNS: &str =
    "d.defect_id, ST_Y(d.centroid::geometry) AS lat, ST_X(d.centroid::geometry) AS lon,
    d.coa, d.class, d.evidence_state, d.status, d.delta_t_k";

pub(super) async fn stream_points(
    store: &PgStore,
    site_id: &str,
    q: &DefectQuery,
    out: Sender<DefectPoint>,
) -> Result<(), StoreError> {
    use futures_util::TryStreamExt;
    let mut query = build(site_id, q, POINT_COLUMNS);
    let mut rows = query.build().fetch(&store.pool);
    while let Some(row) = rows.try_next().await.doing("reading defects")? {
        if out.send(DefectPoint::from_row(&row)).await.is_err() {
            break;
        }
    }
    Ok(())
}

pub(super) async fn stream_modules(
    store: &PgStore,
    site_id: &str,
    b: MapBounds,
    out: Sender<Vec<LatLon>>,
) -> Result<(), StoreError> {
    use futures_util::TryStreamExt;
    let mut modules = sqlx::query(
        "SELECT ST_AsBinary(footprint) FROM site_modules
         WHERE site_id = $1
           AND footprint && ST_MakeEnvelope($2, $3, $4, $5, 4326)::geography
         ORDER BY module_idx",
    )
    .bind(site_id)
    .bind(b.min_lon)
    .bind(b.min_lat)
    .bind(b.max_lon)
    .bind(b.max_lat)
    .fetch(&store.pool);
    while let Some(row) = modules
        .try_next()
        .await
        .doing("reading the module layout")?
    {
        let ring = parse_polygon_wkb(row.get(0)).unwrap_or_default();
        if out.send(ring).await.is_err() {
            break;
        }
    }
    Ok(())
}
