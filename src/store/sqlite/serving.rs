//! SQLite: serving defects: the list (the PostGIS builder's twin), a defect's detail, the
//! exports' stream and the operator workflow's status changes.

use super::*;

/// Defect columns every defect reader selects; [`defect_json`] and [`defect_summary`] read
/// them by name.
pub(super) const DEFECT_COLUMNS: &str = "d.defect_id, d.site_id, d.class, d.label, d.class_histogram, d.coa, d.conf_max,
    d.conf_mean, d.temp_peak_c, d.delta_t_k, d.lat, d.lon, d.area_m2, d.power_loss_fraction, d.observation_count,
    d.flight_count, d.uav_count, d.first_seen, d.last_seen, d.status, d.media, d.updated_at, d.polygon,
    d.evidence_state, d.p_real, max(d.flights_covering, d.flight_count) AS flights_covering, d.capture_validity,
    m.module_id, m.inverter, m.combiner, m.string_name, m.table_name";

/// The CoA as a number, as this backend's severity sort index is built on it.
const COA_NUMBER: &str = "CAST(d.coa AS REAL)";

fn sort_columns(sort: SortKey) -> Vec<&'static str> {
    sort.sort_columns(COA_NUMBER)
}

/// A defect's row ([`DEFECT_COLUMNS`]) as its answer.
pub(super) fn defect_from_row(r: &SqliteRow) -> Defect {
    let coa = r.get::<i64, _>("coa") as i16;
    let flights: i64 = r.get("flight_count");
    Defect {
        area_m2: r.get("area_m2"),
        capture_validity: r.get("capture_validity"),
        centroid_wgs84: [r.get("lat"), r.get("lon")],
        class: r.get("class"),
        class_histogram: json_col(r.get("class_histogram")),
        coa,
        conf_max: r.get("conf_max"),
        conf_mean: r.get("conf_mean"),
        defect_id: r.get("defect_id"),
        delta_t_k: r.get("delta_t_k"),
        evidence: DefectEvidence {
            flights_covering: r.get("flights_covering"),
            flights_seen: flights,
            p_real: r.get("p_real"),
            state: r.get("evidence_state"),
        },
        first_seen: time(r.get("first_seen")),
        flights,
        label: r.get("label"),
        last_seen: time(r.get("last_seen")),
        media: Some(json_col(r.get("media"))).filter(|m| !m.is_null()),
        module: DefectModule::of(
            r.get("module_id"),
            r.get("inverter"),
            r.get("combiner"),
            r.get("string_name"),
            r.get("table_name"),
        ),
        observations: r.get("observation_count"),
        power_loss_fraction: r.get("power_loss_fraction"),
        severity: severity_name(coa),
        site_id: r.get("site_id"),
        status: r.get("status"),
        temp_peak_c: r.get("temp_peak_c"),
        uavs: r.get("uav_count"),
        updated_at: time(r.get("updated_at")),
    }
}

/// A defect row as a summary, with `status` and `site_id` attributes (for the exports).
pub(super) fn defect_summary(r: &SqliteRow) -> DefectSummary {
    let hist: BTreeMap<String, u32> = r
        .get::<Option<String>, _>("class_histogram")
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_default();
    let coa: i64 = r.get("coa");
    let media = json_col(r.get("media"));
    let count = |name: &str| r.get::<i64, _>(name).max(0) as u32;
    DefectSummary {
        id: r.get("defect_id"),
        class: DefectClass::from_label(&r.get::<String, _>("class")),
        label: r.get("label"),
        class_histogram: hist
            .into_iter()
            .map(|(k, v)| (DefectClass::from_label(&k), v))
            .collect(),
        conf_max: r.get("conf_max"),
        conf_mean: r.get("conf_mean"),
        temp_peak_c: r.get("temp_peak_c"),
        delta_t_k: r.get("delta_t_k"),
        centroid: LatLon::new(r.get("lat"), r.get("lon")),
        polygon: parse_polygon_wkt(&r.get::<String, _>("polygon")),
        area_m2: r.get("area_m2"),
        observation_count: count("observation_count"),
        flight_count: count("flight_count"),
        uav_count: count("uav_count"),
        first_seen: time(r.get("first_seen")),
        last_seen: time(r.get("last_seen")),
        coa: ClassOfAbnormality::try_from(coa as u8)
            .unwrap_or(ClassOfAbnormality::ThermalAbnormality),
        power_loss_fraction: r.get("power_loss_fraction"),
        media: (!media.is_null()).then(|| media_from_value(media)),
        frames: Default::default(),
        attributes: {
            let mut a = evidence_attributes(
                r.get("status"),
                r.get("site_id"),
                r.get("evidence_state"),
                r.get("p_real"),
                count("flight_count"),
                count("flights_covering"),
                r.get("capture_validity"),
            );
            let module = DefectModule::of(
                r.get("module_id"),
                r.get("inverter"),
                r.get("combiner"),
                r.get("string_name"),
                r.get("table_name"),
            );
            DefectModule::attributes(module.as_ref(), &mut a);
            a
        },
    }
}

/// The list's SQL (the PostGIS builder's twin): `DEFECT_COLUMNS`, the sort values, the
/// filters, the cursor seek, the order and the limit.
pub(super) fn build_list(site_id: &str, q: &DefectQuery) -> QueryBuilder<Sqlite> {
    build_select(site_id, q, DEFECT_COLUMNS)
}

/// [`build_list`] with other columns.
fn build_select(site_id: &str, q: &DefectQuery, columns: &str) -> QueryBuilder<Sqlite> {
    let cols = sort_columns(q.sort);
    let mut b = QueryBuilder::new("SELECT ");
    b.push(columns.to_string());
    for (col, name) in cols.iter().zip(SORT_VALUES) {
        b.push(", ").push(*col).push(" AS ").push(name);
    }
    b.push(" FROM ")
        .push(DEFECT_WITH_MODULE)
        .push(" WHERE d.site_id = ")
        .push_bind(site_id.to_string());
    b.push(" AND d.merged_into IS NULL");
    if let Some([w, s, e, n]) = q.bbox {
        b.push(" AND d.lat BETWEEN ")
            .push_bind(s)
            .push(" AND ")
            .push_bind(n);
        if w <= e {
            b.push(" AND d.lon BETWEEN ")
                .push_bind(w)
                .push(" AND ")
                .push_bind(e);
        } else {
            b.push(" AND (d.lon >= ")
                .push_bind(w)
                .push(" OR d.lon <= ")
                .push_bind(e)
                .push(")");
        }
    }
    if !q.classes.is_empty() {
        let names: Vec<&str> = q.classes.iter().map(|c| c.name()).collect();
        b.push(" AND d.class IN (SELECT value FROM json_each(")
            .push_bind(json_list(&names))
            .push("))");
    }
    if !q.coas.is_empty() {
        let coas: Vec<u8> = q.coas.iter().map(|c| c.number()).collect();
        b.push(" AND d.coa IN (SELECT value FROM json_each(")
            .push_bind(json_list(&coas))
            .push("))");
    }
    if !q.statuses.is_empty() {
        b.push(" AND d.status IN (SELECT value FROM json_each(")
            .push_bind(json_list(&q.statuses))
            .push("))");
    }
    if !q.capture.is_empty() {
        let names: Vec<&str> = q.capture.iter().map(|v| v.name()).collect();
        b.push(" AND d.capture_validity IN (SELECT value FROM json_each(")
            .push_bind(json_list(&names))
            .push("))");
    }
    for (col, values) in [
        ("m.inverter", &q.inverters),
        ("m.combiner", &q.combiners),
        ("m.string_name", &q.strings),
        ("m.table_name", &q.tables),
    ] {
        if !values.is_empty() {
            b.push(format!(" AND {col} IN (SELECT value FROM json_each("))
                .push_bind(json_list(values))
                .push("))");
        }
    }
    if !q.evidence.is_empty() {
        let names: Vec<&str> = q.evidence.iter().map(|e| e.name()).collect();
        b.push(" AND d.evidence_state IN (SELECT value FROM json_each(")
            .push_bind(json_list(&names))
            .push("))");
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
            b.push(format!(" AND {col} {op} ")).push_bind(us(t));
        }
    }
    if let Some(i) = &q.inspection {
        b.push(
            " AND d.defect_id IN (SELECT o.defect_id FROM flights f
              CROSS JOIN reports r ON r.site_id = f.site_id AND r.uav_id = f.uav_id AND r.flight_id = f.flight_id
              CROSS JOIN observations o ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
              WHERE f.site_id = ",
        )
        .push_bind(site_id.to_string())
        .push(" AND f.inspection_id = ")
        .push_bind(i.clone())
        .push(")");
    }
    if let Some(f) = &q.flight {
        b.push(
            " AND d.defect_id IN (SELECT o.defect_id FROM reports r JOIN observations o
              ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
              WHERE r.site_id = ",
        )
        .push_bind(site_id.to_string())
        .push(" AND r.flight_id = ")
        .push_bind(f.clone())
        .push(")");
    }
    if let Some(u) = &q.uav {
        b.push(" AND d.defect_id IN (SELECT o.defect_id FROM observations o WHERE o.site_id = ")
            .push_bind(site_id.to_string())
            .push(" AND o.uav_id = ")
            .push_bind(u.clone())
            .push(")");
    }
    if let Some(c) = &q.after {
        b.push(" AND (");
        for col in &cols {
            b.push(col).push(", ");
        }
        b.push("d.defect_id) ")
            .push(if q.desc { "<" } else { ">" })
            .push(" (");
        for v in &c.values {
            match v {
                KeyValue::Time(t) => b.push_bind(us(*t)),
                KeyValue::Num(x) => b.push_bind(*x),
            };
            b.push(", ");
        }
        b.push_bind(c.defect_id.clone()).push(")");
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

pub(super) async fn list_defects(
    store: &SqliteStore,
    site_id: &str,
    q: &DefectQuery,
) -> Result<DefectPage, StoreError> {
    let rows = build_list(site_id, &probe_query(q))
        .build()
        .fetch_all(&store.pool)
        .await
        .doing("listing defects")?;
    Ok(page_of(q, &rows, |row| {
        let values = q
            .sort
            .key_types()
            .iter()
            .zip(SORT_VALUES)
            .map(|(ty, name)| match ty {
                KeyType::Time => KeyValue::Time(time(row.get(name))),
                KeyType::Num => KeyValue::Num(row.get(name)),
            })
            .collect();
        (defect_from_row(row), values, row.get("defect_id"))
    }))
}

pub(super) async fn stream_defects(
    store: &SqliteStore,
    site_id: &str,
    q: &DefectQuery,
    out: Sender<DefectSummary>,
) -> Result<(), StoreError> {
    use futures_util::TryStreamExt;
    let mut query = build_list(site_id, q);
    let mut rows = query.build().fetch(&store.pool);
    while let Some(row) = rows.try_next().await.doing("reading defects")? {
        if out.send(defect_summary(&row)).await.is_err() {
            break;
        }
    }
    Ok(())
}

/// The columns of a [`DefectPoint`], by the names it reads.
const POINT_COLUMNS: &str =
    "d.defect_id, d.lat, d.lon, d.coa, d.class, d.evidence_state, d.status, d.delta_t_k";

pub(super) async fn stream_points(
    store: &SqliteStore,
    site_id: &str,
    q: &DefectQuery,
    out: Sender<DefectPoint>,
) -> Result<(), StoreError> {
    use futures_util::TryStreamExt;
    let mut query = build_select(site_id, q, POINT_COLUMNS);
    let mut rows = query.build().fetch(&store.pool);
    while let Some(row) = rows.try_next().await.doing("reading defects")? {
        if out.send(DefectPoint::from_row(&row)).await.is_err() {
            break;
        }
    }
    Ok(())
}

pub(super) async fn defect_detail(
    store: &SqliteStore,
    site_id: &str,
    defect_id: &str,
) -> Result<Option<(String, Result<DefectDetail, String>)>, StoreError> {
    let q = format!(
        "SELECT {DEFECT_COLUMNS}, d.merged_into FROM {DEFECT_WITH_MODULE} WHERE d.site_id = ?1 AND d.defect_id = ?2"
    );
    let Some(r) = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .bind(defect_id)
        .fetch_optional(&store.pool)
        .await
        .doing("reading a defect")?
    else {
        return Ok(None);
    };
    let site: String = r.get("site_id");
    if let Some(survivor) = r.get::<Option<String>, _>("merged_into") {
        return Ok(Some((site, Err(survivor))));
    }
    let observation_list = sqlx::query(
        "SELECT o.uav_id, o.report_id, o.flight_id, o.detection_id, o.class, o.label, o.conf, o.temp_c,
                o.lat, o.lon, o.captured_at, o.media, m.module_id
         FROM observations o
         LEFT JOIN site_modules m ON m.site_id = o.site_id AND m.module_idx = o.module_idx
         WHERE o.site_id = ?1 AND o.defect_id = ?2 ORDER BY o.captured_at, o.obs_seq LIMIT 1000",
    )
    .bind(&site)
    .bind(defect_id)
    .fetch_all(&store.pool)
    .await
    .doing("reading a defect's observations")?
    .iter()
    .map(|o| DefectSighting {
        captured_utc: time(o.get("captured_at")),
        centroid_wgs84: [o.get("lat"), o.get("lon")],
        class: o.get("class"),
        conf: o.get("conf"),
        detection_id: o.get("detection_id"),
        flight_id: o.get("flight_id"),
        label: o.get("label"),
        media: Some(json_col(o.get("media"))).filter(|m| !m.is_null()),
        module_id: o.get("module_id"),
        report_id: o.get("report_id"),
        temp_c: o.get("temp_c"),
        uav: o.get("uav_id"),
    })
    .collect();
    let merged_from = sqlx::query(
        "SELECT from_defect, merged_at, reason, report_id FROM defect_merges
         WHERE site_id = ?1 AND into_defect = ?2 ORDER BY merged_at",
    )
    .bind(&site)
    .bind(defect_id)
    .fetch_all(&store.pool)
    .await
    .doing("reading a defect's merges")?
    .iter()
    .map(|m| DefectMerge {
        from: m.get("from_defect"),
        merged_at: time(m.get("merged_at")),
        reason: m.get("reason"),
        report_id: m.get("report_id"),
    })
    .collect();
    let status_history = sqlx::query(
        "SELECT at, actor, token_id, from_status, to_status, comment, report_id
         FROM defect_status_changes WHERE site_id = ?1 AND defect_id = ?2 ORDER BY change_seq",
    )
    .bind(&site)
    .bind(defect_id)
    .fetch_all(&store.pool)
    .await
    .doing("reading a defect's status history")?
    .iter()
    .map(|h| StatusHistoryEntry {
        at: time(h.get("at")),
        by: h.get("actor"),
        comment: h.get("comment"),
        from: h.get("from_status"),
        report_id: h.get("report_id"),
        to: h.get("to_status"),
        token_id: h.get("token_id"),
    })
    .collect();
    Ok(Some((
        site,
        Ok(DefectDetail {
            defect: defect_from_row(&r),
            merged_from,
            observation_list,
            polygon: geojson_polygon(&parse_polygon_wkt(&r.get::<String, _>("polygon"))),
            status_history,
        }),
    )))
}

pub(super) async fn sites_of(
    store: &SqliteStore,
    defect_id: &str,
) -> Result<Vec<String>, StoreError> {
    sqlx::query_scalar("SELECT site_id FROM defects WHERE defect_id = ?1 ORDER BY site_id")
        .bind(defect_id)
        .fetch_all(&store.pool)
        .await
        .doing("finding a defect's site")
}

pub(super) async fn change_status(
    store: &SqliteStore,
    c: &StatusChange<'_>,
) -> Result<StatusOutcome, StoreError> {
    let mut tx = store.begin_immediate().await?;
    let now = tx.now;
    let conn = &mut *tx.tx;
    let row = sqlx::query(
        "SELECT status, merged_into, class, coa, temp_peak_c FROM defects WHERE site_id = ?1 AND defect_id = ?2",
    )
    .bind(c.site_id)
    .bind(c.defect_id)
    .fetch_optional(&mut *conn)
    .await
    .doing("reading the defect")?
    .ok_or_else(|| StoreError::NotFound(format!("no defect {:?}", c.defect_id)))?;
    let from: String = row.get(0);
    if let Some(survivor) = row.get::<Option<String>, _>(1) {
        return Ok(StatusOutcome::Merged(survivor));
    }
    if let Some(e) = c.expected {
        if e != from {
            return Ok(StatusOutcome::Refused(format!(
                "defect {} is {from}, not {e} as expected: someone changed it first",
                c.defect_id
            )));
        }
    }
    if !(c.allowed)(&from, c.to) {
        return Ok(StatusOutcome::Refused(format!(
            "a defect that is {from} cannot become {}; a closed defect (resolved, false_positive) can only be reopened (open)",
            c.to
        )));
    }
    if from == c.to {
        return Ok(StatusOutcome::Unchanged(
            defect_state(conn, c.site_id, c.defect_id).await?,
        ));
    }
    sqlx::query(
        "UPDATE defects SET status = ?3, updated_at = ?4 WHERE site_id = ?1 AND defect_id = ?2",
    )
    .bind(c.site_id)
    .bind(c.defect_id)
    .bind(c.to)
    .bind(now)
    .execute(&mut *conn)
    .await
    .doing("changing the status")?;
    log_change(
        conn,
        now,
        c.site_id,
        c.defect_id,
        [&from, c.to, c.actor],
        Some(c.token_id),
        c.comment,
        None,
    )
    .await?;
    let class: String = row.get(2);
    let coa: i64 = row.get(3);
    let temp: Option<f64> = row.get(4);
    journal(
        conn,
        now,
        c.site_id,
        &[status_event(
            c.defect_id,
            &class,
            coa,
            temp,
            c.to,
            &from,
            c.actor,
            c.comment,
        )],
    )
    .await?;
    let v = defect_state(conn, c.site_id, c.defect_id).await?;
    tx.commit().await?;
    Ok(StatusOutcome::Changed(v))
}

pub(super) async fn stream_modules(
    store: &SqliteStore,
    site_id: &str,
    b: MapBounds,
    out: Sender<Vec<LatLon>>,
) -> Result<(), StoreError> {
    use futures_util::TryStreamExt;
    let mut rows = sqlx::query(
        "SELECT footprint FROM site_modules
         WHERE site_id = ?1 AND max_lon >= ?2 AND min_lon <= ?4 AND max_lat >= ?3 AND min_lat <= ?5
         ORDER BY module_idx",
    )
    .bind(site_id)
    .bind(b.min_lon)
    .bind(b.min_lat)
    .bind(b.max_lon)
    .bind(b.max_lat)
    .fetch(&store.pool);
    while let Some(row) = rows.try_next().await.doing("reading the module layout")? {
        if out
            .send(parse_polygon_wkt(&row.get::<String, _>(0)))
            .await
            .is_err()
        {
            break;
        }
    }
    Ok(())
}

/// A defect's state as the status endpoints answer it.
pub(super) async fn defect_state(
    conn: &mut SqliteConnection,
    site_id: &str,
    defect_id: &str,
) -> Result<Defect, StoreError> {
    let q =
        format!("SELECT {DEFECT_COLUMNS} FROM {DEFECT_WITH_MODULE} WHERE d.site_id = ?1 AND d.defect_id = ?2");
    let r = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(site_id)
        .bind(defect_id)
        .fetch_one(&mut *conn)
        .await
        .doing("reading the defect")?;
    Ok(defect_from_row(&r))
}
