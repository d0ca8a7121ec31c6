//! SQLite: one site's consolidation transaction ([`LiteTx`], `BEGIN IMMEDIATE`), and the
//! reports kept and refused.

use super::*;
use pvfleet_core::validity::{CaptureValidity, ValidityLimits};

/// A SQLite write transaction, with the time its writes are stamped with.
pub struct LiteTx {
    pub(super) tx: sqlx::Transaction<'static, Sqlite>,
    pub(super) now: i64,
}

impl SiteTx for LiteTx {
    async fn lock_site(&mut self, site_id: &str) -> Result<Option<LockedSite>, StoreError> {
        // BEGIN IMMEDIATE already holds the write lock.
        let row = sqlx::query(
            "SELECT eps_m, min_pts, consolidation_seq, observation_count, consolidation = 'module_aware',
                    layout_version, coa2_delta_t_k, coa3_delta_t_k, defect_id_scheme, split = 'statistical',
                    pos_sigma_m, validity_irradiance_min_w_m2, validity_irradiance_marginal_w_m2,
                    validity_wind_max_m_s, validity_wind_marginal_m_s, validity_cloud_max_okta,
                    split_reports
             FROM sites WHERE site_id = ?1",
        )
        .bind(site_id)
        .fetch_optional(&mut *self.tx)
        .await
        .doing("reading the site")?;
        Ok(row.map(|r| LockedSite {
            eps_m: r.get(0),
            min_pts: r.get(1),
            consolidation_seq: r.get(2),
            observation_count: r.get(3),
            module_aware: r.get(4),
            layout_version: r.get(5),
            severity: SeverityThresholds {
                coa2_delta_t_k: r.get(6),
                coa3_delta_t_k: r.get(7),
            },
            defect_id_scheme: r.get::<i64, _>(8) as i16,
            split: r.get(9),
            pos_sigma_m: r.get(10),
            validity: pvfleet_core::validity::ValidityLimits {
                irradiance_min_w_m2: r.get(11),
                irradiance_marginal_w_m2: r.get(12),
                wind_max_m_s: r.get(13),
                wind_marginal_m_s: r.get(14),
                cloud_max_okta: r.get::<i64, _>(15).clamp(0, 8) as u8,
            },
            split_reports: r.get(16),
        }))
    }

    async fn load_layout(&mut self, site_id: &str) -> Result<Option<ModuleLayout>, StoreError> {
        let rows = sqlx::query(
            "SELECT module_id, footprint FROM site_modules WHERE site_id = ?1 ORDER BY module_idx",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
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

    async fn precheck(
        &mut self,
        site_id: &str,
        uav_id: &str,
        report_id: &str,
    ) -> Result<Precheck, StoreError> {
        let row = sqlx::query(
            "SELECT EXISTS (SELECT 1 FROM uavs WHERE site_id = ?1 AND uav_id = ?2), r.body_sha256, r.result
             FROM (SELECT 1) AS one
             LEFT JOIN reports r ON r.site_id = ?1 AND r.uav_id = ?2 AND r.report_id = ?3",
        )
        .bind(site_id)
        .bind(uav_id)
        .bind(report_id)
        .fetch_one(&mut *self.tx)
        .await
        .doing("checking the UAV's registration and the report id")?;
        let digest: Option<Vec<u8>> = row.get(1);
        Ok(Precheck {
            uav_registered: row.get(0),
            stored: digest.map(|d| (d, json_col(row.get(2)))),
        })
    }

    async fn observations_since(
        &mut self,
        site_id: &str,
        from_obs_seq: i64,
    ) -> Result<Vec<ReplayRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT consolidation_seq, lat, lon, captured_at, report_key, detection_id, module_idx, uav_id,
                    pos_sigma_m, obs_seq
             FROM observations WHERE site_id = ?1 AND obs_seq >= ?2 ORDER BY obs_seq",
        )
        .bind(site_id)
        .bind(from_obs_seq)
        .fetch_all(&mut *self.tx)
        .await
        .doing("loading observations to replay the site's consolidation")?;
        Ok(rows.iter().map(replay_row).collect())
    }

    async fn observations_near(
        &mut self,
        site_id: &str,
        probes: &[Probe],
        _tiles: Option<&[i64]>,
        before_obs_seq: i64,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        // A latitude range on (site_id, lat) per probe box, then the exact box test (this
        // store keys no tiles).
        let mut out = Vec::new();
        let mut seen = HashSet::new();
        for probe in probes {
            for b in probe.boxes() {
                let rows = sqlx::query(
                    "SELECT obs_seq, lat, lon
                     FROM observations
                     WHERE site_id = ?1 AND lat BETWEEN ?2 AND ?4 AND lon BETWEEN ?3 AND ?5
                       AND obs_seq < ?6 AND host_seq IS NULL",
                )
                .bind(site_id)
                .bind(b[0])
                .bind(b[1])
                .bind(b[2])
                .bind(b[3])
                .bind(before_obs_seq)
                .fetch_all(&mut *self.tx)
                .await
                .doing("reading the sightings near a report")?;
                out.extend(
                    rows.iter()
                        .map(|r| (r.get::<i64, _>(0), LatLon::new(r.get(1), r.get(2))))
                        .filter(|(seq, _)| seen.insert(*seq)),
                );
            }
        }
        Ok(out)
    }

    async fn observations_by_seq(
        &mut self,
        site_id: &str,
        obs_seqs: &[i64],
    ) -> Result<Vec<ReplayRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT consolidation_seq, lat, lon, captured_at, report_key, detection_id, module_idx, uav_id,
                    pos_sigma_m, obs_seq
             FROM observations
             WHERE site_id = ?1 AND obs_seq IN (SELECT value FROM json_each(?2)) ORDER BY obs_seq",
        )
        .bind(site_id)
        .bind(serde_json::to_string(obs_seqs).expect("integers serialise"))
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading the sightings a report reaches")?;
        Ok(rows.iter().map(replay_row).collect())
    }

    async fn insert_observations(
        &mut self,
        site_id: &str,
        consolidation_seq: i64,
        rows: &[NewObservation],
    ) -> Result<(), StoreError> {
        for chunk in rows.chunks(ROWS_PER_INSERT) {
            let mut b: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO observations (site_id, obs_seq, consolidation_seq, uav_id, report_id, report_key,
                    flight_id, detection_id, class, label, conf, temp_c, lat, lon, polygon, media, captured_at,
                    defect_id, module_idx, delta_t_k, pos_sigma_m, host_seq) ",
            );
            b.push_values(chunk, |mut row, r| {
                let o = &r.observation;
                row.push_bind(site_id.to_string())
                    .push_bind(r.obs_seq)
                    .push_bind(consolidation_seq)
                    .push_bind(o.uav.clone())
                    .push_bind(r.report_id.clone())
                    .push_bind(o.report_key.clone())
                    .push_bind(o.flight_id.clone())
                    .push_bind(o.detection_id.clone())
                    .push_bind(o.class.name())
                    .push_bind(o.label.clone())
                    .push_bind(o.conf)
                    .push_bind(o.temp_c)
                    .push_bind(o.centroid.lat_deg)
                    .push_bind(o.centroid.lon_deg)
                    .push_bind(wkt(&o.ring))
                    .push_bind(
                        o.media
                            .as_ref()
                            .map(|m| serde_json::to_string(m).expect("media serialises")),
                    )
                    .push_bind(us(o.captured))
                    .push_bind(r.defect_id.clone())
                    .push_bind(r.module_idx)
                    .push_bind(o.delta_t_k)
                    .push_bind(r.pos_sigma_m)
                    .push_bind(r.host_seq);
            });
            b.build()
                .execute(&mut *self.tx)
                .await
                .doing("storing the observations")?;
        }
        Ok(())
    }

    async fn record_merges(
        &mut self,
        site_id: &str,
        merges: &[(String, String)],
        reason: &str,
        report_id: Option<&str>,
    ) -> Result<(), StoreError> {
        if merges.is_empty() {
            return Ok(());
        }
        let pairs = json_list(merges);
        // `m(f, i)`: each merge's absorbed and surviving defect.
        const M: &str = "WITH m(f, i) AS (SELECT value ->> 0, value ->> 1 FROM json_each(?2)) ";
        for (sql, doing) in [
            ("UPDATE observations SET defect_id = (SELECT i FROM m WHERE f = observations.defect_id)
              WHERE site_id = ?1 AND defect_id IN (SELECT f FROM m)",
             "moving merged defects' observations"),
            ("UPDATE defects SET merged_into = (SELECT i FROM m WHERE f = defects.defect_id), updated_at = ?3
              WHERE site_id = ?1 AND defect_id IN (SELECT f FROM m)",
             "marking defects merged"),
            // Earlier merges into an absorbed defect now point at its survivor.
            ("UPDATE defects SET merged_into = (SELECT i FROM m WHERE f = defects.merged_into), updated_at = ?3
              WHERE site_id = ?1 AND merged_into IN (SELECT f FROM m)",
             "re-pointing earlier merges"),
        ] {
            sqlx::query(sqlx::AssertSqlSafe(format!("{M}{sql}")))
                .bind(site_id)
                .bind(&pairs)
                .bind(self.now)
                .execute(&mut *self.tx)
                .await
                .doing(doing)?;
        }
        sqlx::query(
            "INSERT INTO defect_merges (site_id, from_defect, into_defect, merged_at, reason, report_id)
             SELECT ?1, value ->> 0, value ->> 1, ?3, ?4, ?5 FROM json_each(?2) WHERE true
             ON CONFLICT (site_id, from_defect) DO UPDATE SET into_defect = excluded.into_defect,
                merged_at = excluded.merged_at, reason = excluded.reason, report_id = excluded.report_id",
        )
        .bind(site_id)
        .bind(&pairs)
        .bind(self.now)
        .bind(reason)
        .bind(report_id)
        .execute(&mut *self.tx)
        .await
        .doing("recording merges")?;
        Ok(())
    }

    async fn accumulators(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<HashMap<String, DefectAccumulator>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, acc FROM defects
             WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2)) AND acc IS NOT NULL",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .fetch_all(&mut *self.tx)
        .await
        .doing("loading defect accumulators")?;
        Ok(rows
            .into_iter()
            .filter_map(|r| {
                let id: String = r.get(0);
                let v: Vec<u8> = r.get(1);
                match DefectAccumulator::from_bytes(&v) {
                    Ok(a) => Some((id, a)),
                    Err(e) => {
                        tracing::warn!(defect = %id, error = %e, "unreadable defect accumulator");
                        None
                    }
                }
            })
            .collect())
    }

    async fn move_observations(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        set_observations(
            &mut self.tx,
            site_id,
            "defect_id",
            "obs_seq",
            moves,
            "moving observations",
        )
        .await
    }

    async fn move_hosted(
        &mut self,
        site_id: &str,
        moves: &[(i64, String)],
    ) -> Result<(), StoreError> {
        set_observations(
            &mut self.tx,
            site_id,
            "defect_id",
            "host_seq",
            moves,
            "moving absorbed sightings with their hosts",
        )
        .await
    }

    async fn defect_members(
        &mut self,
        site_id: &str,
        defect_ids: &[String],
    ) -> Result<Vec<(String, Observation)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, report_key, detection_id, uav_id, flight_id, class, label, conf, temp_c,
                    lat, lon, polygon, captured_at, media, delta_t_k
             FROM observations WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2))
             ORDER BY defect_id, obs_seq",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .fetch_all(&mut *self.tx)
        .await
        .doing("loading the members of changed defects")?;
        Ok(rows
            .into_iter()
            .map(|r| {
                let media = json_col(r.get(13));
                (
                    r.get(0),
                    Observation {
                        site_id: site_id.to_string(),
                        report_key: r.get(1),
                        detection_id: r.get(2),
                        uav: r.get(3),
                        flight_id: r.get(4),
                        class: DefectClass::from_label(&r.get::<String, _>(5)),
                        label: r.get(6),
                        conf: r.get(7),
                        temp_c: r.get(8),
                        delta_t_k: r.get(14),
                        centroid: LatLon::new(r.get(9), r.get(10)),
                        ring: parse_polygon_wkt(&r.get::<String, _>(11)),
                        captured: time(r.get(12)),
                        media: (!media.is_null()).then(|| media_from_value(media)),
                        frames: None,
                    },
                )
            })
            .collect())
    }

    async fn upsert_defects(
        &mut self,
        site_id: &str,
        defects: &[(&DefectSummary, &DefectAccumulator)],
        marks: &[DefectMarks],
        evidence: &[EvidenceRow],
    ) -> Result<(), StoreError> {
        assert_eq!(defects.len(), marks.len(), "one set of marks per defect");
        assert_eq!(defects.len(), evidence.len(), "one evidence row per defect");
        let now = self.now;
        let rows: Vec<_> = defects.iter().zip(marks.iter().zip(evidence)).collect();
        for chunk in rows.chunks(ROWS_PER_INSERT) {
            let mut b: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO defects (site_id, defect_id, class, label, class_histogram, conf_max, conf_mean,
                    temp_peak_c, delta_t_k, lat, lon, polygon, min_lat, min_lon, max_lat, max_lon, area_m2,
                    observation_count, flight_count, uav_count, first_seen, last_seen, coa, power_loss_fraction,
                    media, acc, created_at, updated_at, capture_validity, module_idx,
                    evidence_state, p_real, flights_covering) ",
            );
            b.push_values(chunk, |mut row, &(&(d, acc), (marks, evidence))| {
                let hist: Map<String, Value> = d
                    .class_histogram
                    .iter()
                    .map(|(c, n)| (c.name().to_string(), Value::from(*n)))
                    .collect();
                let [a, o, z, w] = ring_box(&d.polygon);
                row.push_bind(site_id.to_string())
                    .push_bind(d.id.clone())
                    .push_bind(d.class.name())
                    .push_bind(d.label.clone())
                    .push_bind(Value::Object(hist).to_string())
                    .push_bind(d.conf_max)
                    .push_bind(d.conf_mean)
                    .push_bind(d.temp_peak_c)
                    .push_bind(d.delta_t_k)
                    .push_bind(d.centroid.lat_deg)
                    .push_bind(d.centroid.lon_deg)
                    .push_bind(wkt(&d.polygon))
                    .push_bind(if a.is_finite() { a } else { d.centroid.lat_deg })
                    .push_bind(if o.is_finite() { o } else { d.centroid.lon_deg })
                    .push_bind(if z.is_finite() { z } else { d.centroid.lat_deg })
                    .push_bind(if w.is_finite() { w } else { d.centroid.lon_deg })
                    .push_bind(d.area_m2)
                    .push_bind(d.observation_count as i64)
                    .push_bind(d.flight_count as i64)
                    .push_bind(d.uav_count as i64)
                    .push_bind(us(d.first_seen))
                    .push_bind(us(d.last_seen))
                    .push_bind(d.coa.number() as i64)
                    .push_bind(d.power_loss_fraction)
                    .push_bind(
                        d.media
                            .as_ref()
                            .map(|m| serde_json::to_string(m).expect("media serialises")),
                    )
                    .push_bind(acc.to_bytes())
                    .push_bind(now)
                    .push_bind(now)
                    .push_bind(marks.capture.name())
                    .push_bind(marks.module_idx)
                    .push_bind(evidence.state)
                    .push_bind(evidence.p_real)
                    .push_bind(evidence.flights_covering);
            });
            b.push(
                " ON CONFLICT (site_id, defect_id) DO UPDATE SET class = excluded.class, label = excluded.label,
                class_histogram = excluded.class_histogram, conf_max = excluded.conf_max,
                conf_mean = excluded.conf_mean, temp_peak_c = excluded.temp_peak_c, delta_t_k = excluded.delta_t_k,
                lat = excluded.lat, lon = excluded.lon, polygon = excluded.polygon, min_lat = excluded.min_lat,
                min_lon = excluded.min_lon, max_lat = excluded.max_lat, max_lon = excluded.max_lon,
                area_m2 = excluded.area_m2, observation_count = excluded.observation_count,
                flight_count = excluded.flight_count, uav_count = excluded.uav_count,
                first_seen = excluded.first_seen, last_seen = excluded.last_seen, coa = excluded.coa,
                power_loss_fraction = excluded.power_loss_fraction, media = excluded.media, acc = excluded.acc,
                merged_into = NULL, updated_at = excluded.updated_at,
                capture_validity = excluded.capture_validity, module_idx = excluded.module_idx,
                evidence_state = excluded.evidence_state, p_real = excluded.p_real,
                flights_covering = excluded.flights_covering",
            );
            b.build()
                .execute(&mut *self.tx)
                .await
                .doing("writing the changed defects")?;
        }
        Ok(())
    }

    async fn journal(&mut self, site_id: &str, events: &[JournalEvent]) -> Result<(), StoreError> {
        journal(&mut self.tx, self.now, site_id, events).await
    }

    async fn reopen_resolved(
        &mut self,
        site_id: &str,
        defect_ids: &[&str],
        report_id: &str,
    ) -> Result<Vec<String>, StoreError> {
        if defect_ids.is_empty() {
            return Ok(vec![]);
        }
        let reopened: Vec<String> = sqlx::query_scalar(
            "UPDATE defects SET status = 'open', updated_at = ?3
             WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2)) AND status = 'resolved'
             RETURNING defect_id",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .bind(self.now)
        .fetch_all(&mut *self.tx)
        .await
        .doing("reopening resolved defects seen again")?;
        for id in &reopened {
            log_change(
                &mut self.tx,
                self.now,
                site_id,
                id,
                ["resolved", "open", "pvfleet"],
                None,
                Some("observed again after it was resolved"),
                Some(report_id),
            )
            .await?;
        }
        Ok(reopened)
    }

    async fn insert_report(&mut self, r: &StoredReport<'_>) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO reports (site_id, uav_id, report_id, body_sha256, raw, transport, byte_size, flight_id, ts_utc,
                detections, consolidation_seq, result, received_at)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
        )
        .bind(r.site_id)
        .bind(r.uav_id)
        .bind(r.report_id)
        .bind(r.body_sha256)
        .bind(r.raw)
        .bind(r.transport)
        .bind(r.raw.len() as i64)
        .bind(r.flight_id)
        .bind(us(r.ts_utc))
        .bind(r.detections)
        .bind(r.consolidation_seq)
        .bind(r.result.to_string())
        .bind(self.now)
        .execute(&mut *self.tx)
        .await
        .doing("storing the report")?;
        if let Some(flight) = r.flight_id {
            // The inspection first: only when the flight joins it (a flight in one stays).
            if let Some(inspection) = r.inspection_id {
                sqlx::query(
                    "INSERT INTO inspections (site_id, inspection_id, name, created_at, created_by)
                     SELECT ?1, ?2, ?2, ?3, 'report ' || ?4 || '/' || ?5
                     WHERE NOT EXISTS (SELECT 1 FROM flights f WHERE f.site_id = ?1 AND f.uav_id = ?4
                        AND f.flight_id = ?6 AND f.inspection_id IS NOT NULL)
                     ON CONFLICT DO NOTHING",
                )
                .bind(r.site_id)
                .bind(inspection)
                .bind(self.now)
                .bind(r.uav_id)
                .bind(r.report_id)
                .bind(flight)
                .execute(&mut *self.tx)
                .await
                .doing("storing the report's inspection")?;
            }
            // PostgreSQL's LEAST/GREATEST ignore NULLs; SQLite's min/max do not.
            let keep = |f: &str, c: &str| {
                format!(
                    "{c} = CASE WHEN flights.{c} IS NULL THEN excluded.{c} WHEN excluded.{c} IS NULL THEN flights.{c}
                     ELSE {f}(flights.{c}, excluded.{c}) END"
                )
            };
            let sql = format!(
                "INSERT INTO flights (site_id, flight_id, uav_id, first_report_at, last_report_at, reports, detections,
                    min_lat, min_lon, max_lat, max_lon, inspection_id)
                 VALUES (?1, ?2, ?3, ?4, ?4, 1, ?5, ?6, ?7, ?8, ?9, ?10)
                 ON CONFLICT (site_id, uav_id, flight_id) DO UPDATE SET
                    inspection_id = COALESCE(flights.inspection_id, excluded.inspection_id),
                    first_report_at = min(flights.first_report_at, excluded.first_report_at),
                    last_report_at = max(flights.last_report_at, excluded.last_report_at),
                    reports = flights.reports + 1, detections = flights.detections + excluded.detections,
                    {}, {}, {}, {}",
                keep("min", "min_lat"),
                keep("min", "min_lon"),
                keep("max", "max_lat"),
                keep("max", "max_lon"),
            );
            sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(r.site_id)
                .bind(flight)
                .bind(r.uav_id)
                .bind(us(r.ts_utc))
                .bind(r.detections)
                .bind(r.bbox.map(|b| b[0]))
                .bind(r.bbox.map(|b| b[1]))
                .bind(r.bbox.map(|b| b[2]))
                .bind(r.bbox.map(|b| b[3]))
                .bind(r.inspection_id)
                .execute(&mut *self.tx)
                .await
                .doing("storing the report's flight")?;
        }
        sqlx::query(
            "UPDATE sites SET consolidation_seq = ?2, observation_count = observation_count + ?3 WHERE site_id = ?1",
        )
        .bind(r.site_id)
        .bind(r.consolidation_seq)
        .bind(r.detections)
        .execute(&mut *self.tx)
        .await
        .doing("advancing the site's counters")?;
        Ok(())
    }

    async fn replace_layout(
        &mut self,
        site_id: &str,
        layout: &ModuleLayout,
    ) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM site_modules WHERE site_id = ?1")
            .bind(site_id)
            .execute(&mut *self.tx)
            .await
            .doing("removing the previous layout")?;
        let modules = layout.modules();
        for (k, chunk) in modules.chunks(ROWS_PER_INSERT).enumerate() {
            let mut b: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO site_modules (site_id, module_idx, module_id, footprint, min_lat, min_lon, max_lat, max_lon,
                    properties, inverter, combiner, string_name, table_name) ",
            );
            b.push_values(chunk.iter().enumerate(), |mut row, (i, m)| {
                let [a, o, z, w] = ring_box(&m.ring);
                row.push_bind(site_id.to_string())
                    .push_bind((k * ROWS_PER_INSERT + i) as i64)
                    .push_bind(m.id.clone())
                    .push_bind(wkt(&m.ring))
                    .push_bind(a)
                    .push_bind(o)
                    .push_bind(z)
                    .push_bind(w)
                    .push_bind(
                        (!m.properties.is_empty()).then(|| {
                            serde_json::to_string(&m.properties).expect("text serialises")
                        }),
                    )
                    .push_bind(m.hierarchy.inverter.clone())
                    .push_bind(m.hierarchy.combiner.clone())
                    .push_bind(m.hierarchy.string.clone())
                    .push_bind(m.hierarchy.table.clone());
            });
            b.build()
                .execute(&mut *self.tx)
                .await
                .doing("storing the layout")?;
        }
        sqlx::query(
            "UPDATE sites SET layout_version = layout_version + 1, inverters = ?2 WHERE site_id = ?1",
        )
        .bind(site_id)
        .bind(serde_json::to_string(&layout_inverters(layout)).expect("names serialise"))
        .execute(&mut *self.tx)
            .await
            .doing("bumping the layout version")?;
        Ok(())
    }

    async fn observation_positions(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(i64, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT obs_seq, lat, lon FROM observations WHERE site_id = ?1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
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
        set_observations(
            &mut self.tx,
            site_id,
            "module_idx",
            "obs_seq",
            modules,
            "snapping sightings to modules",
        )
        .await
    }

    async fn save_clustering(
        &mut self,
        site_id: &str,
        settings: &LockedSite,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE sites SET eps_m = ?2, min_pts = ?3, consolidation = ?4, split = ?5, pos_sigma_m = ?6,
                split_reports = ?7
             WHERE site_id = ?1",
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
        .execute(&mut *self.tx)
        .await
        .doing("saving the site's settings")?;
        Ok(())
    }

    async fn observation_defects(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<StoredAssignment>, StoreError> {
        Ok(sqlx::query(
            "SELECT obs_seq, defect_id, host_seq FROM observations WHERE site_id = ?1 ORDER BY obs_seq",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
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
        set_observations(
            &mut self.tx,
            site_id,
            "host_seq",
            "obs_seq",
            hosts,
            "recording the absorbed sightings' hosts",
        )
        .await
    }

    async fn save_severity(
        &mut self,
        site_id: &str,
        coa2_delta_t_k: f64,
        coa3_delta_t_k: f64,
        module_power_w: Option<f64>,
    ) -> Result<f64, StoreError> {
        sqlx::query_scalar(
            "UPDATE sites SET coa2_delta_t_k = ?2, coa3_delta_t_k = ?3, module_power_w = COALESCE(?4, module_power_w)
             WHERE site_id = ?1 RETURNING module_power_w",
        )
        .bind(site_id)
        .bind(coa2_delta_t_k)
        .bind(coa3_delta_t_k)
        .bind(module_power_w)
        .fetch_one(&mut *self.tx)
        .await
        .doing("saving the severity settings")
    }

    async fn live_grades(&mut self, site_id: &str) -> Result<Vec<GradeRow>, StoreError> {
        Ok(sqlx::query(
            "SELECT defect_id, class, delta_t_k, coa, temp_peak_c FROM defects
             WHERE site_id = ?1 AND merged_into IS NULL ORDER BY defect_id",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading the site's defects")?
        .iter()
        .map(|r| GradeRow {
            defect_id: r.get("defect_id"),
            class: r.get("class"),
            delta_t_k: r.get("delta_t_k"),
            coa: r.get::<i64, _>("coa") as i16,
            temp_peak_c: r.get("temp_peak_c"),
        })
        .collect())
    }

    async fn set_coas(&mut self, site_id: &str, coas: &[(String, i16)]) -> Result<(), StoreError> {
        if coas.is_empty() {
            return Ok(());
        }
        sqlx::query(
            "UPDATE defects SET coa = x.c, updated_at = ?3
             FROM (SELECT value ->> 0 AS i, value ->> 1 AS c FROM json_each(?2)) AS x
             WHERE defects.site_id = ?1 AND defects.defect_id = x.i",
        )
        .bind(site_id)
        .bind(json_list(coas))
        .bind(self.now)
        .execute(&mut *self.tx)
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
        let pairs = json_list(renames);
        // `x(old, new)`: each renamed defect's old and new id.
        const X: &str = "WITH x(old, new) AS (SELECT value ->> 0, value ->> 1 FROM json_each(?2)) ";
        for (sql, doing) in [
            ("UPDATE defects SET
                 status = (SELECT o.status FROM x JOIN defects o ON o.site_id = ?1 AND o.defect_id = x.old
                           WHERE x.new = defects.defect_id),
                 created_at = (SELECT o.created_at FROM x JOIN defects o ON o.site_id = ?1 AND o.defect_id = x.old
                               WHERE x.new = defects.defect_id)
              WHERE site_id = ?1 AND defect_id IN (SELECT new FROM x)",
             "carrying renamed defects' status"),
            ("UPDATE defect_status_changes SET defect_id = (SELECT new FROM x WHERE x.old = defect_status_changes.defect_id)
              WHERE site_id = ?1 AND defect_id IN (SELECT old FROM x)",
             "carrying renamed defects' status history"),
        ] {
            sqlx::query(sqlx::AssertSqlSafe(format!("{X}{sql}")))
                .bind(site_id)
                .bind(&pairs)
                .execute(&mut *self.tx)
                .await
                .doing(doing)?;
        }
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
        let items: Vec<Value> = rows
            .iter()
            .map(|r| {
                let b = r.bbox();
                json!([
                    r.consolidation_seq,
                    r.idx,
                    r.flight_key,
                    r.ring_json().to_string(),
                    b[0],
                    b[1],
                    b[2],
                    b[3]
                ])
            })
            .collect();
        sqlx::query(
            "INSERT INTO report_coverage (site_id, consolidation_seq, idx, flight_key, ring, min_lat, min_lon, max_lat, max_lon)
             SELECT ?1, value ->> 0, value ->> 1, value ->> 2, value ->> 3, value ->> 4, value ->> 5, value ->> 6, value ->> 7
             FROM json_each(?2) WHERE true",
        )
        .bind(site_id)
        .bind(Value::Array(items).to_string())
        .execute(&mut *self.tx)
        .await
        .doing("keeping a report's coverage")?;
        Ok(())
    }

    async fn coverage_in_boxes(
        &mut self,
        site_id: &str,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<CoverageRow>, StoreError> {
        let mut out = Vec::new();
        let mut seen = HashSet::new();
        for b in boxes {
            let rows = sqlx::query(
                "SELECT c.consolidation_seq, c.idx, c.flight_key, c.ring
                 FROM report_coverage_box r JOIN report_coverage c ON c.rowid = r.id
                 WHERE r.max_lat >= ?2 AND r.min_lat <= ?4 AND r.max_lon >= ?3 AND r.min_lon <= ?5
                   AND c.site_id = ?1",
            )
            .bind(site_id)
            .bind(b[0])
            .bind(b[1])
            .bind(b[2])
            .bind(b[3])
            .fetch_all(&mut *self.tx)
            .await
            .doing("reading the coverage near a defect")?;
            out.extend(
                rows.iter()
                    .map(coverage_row)
                    .filter(|c| seen.insert((c.consolidation_seq, c.idx))),
            );
        }
        Ok(out)
    }

    async fn live_defects_in_box(
        &mut self,
        site_id: &str,
        bbox: [f64; 4],
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, lat, lon FROM defects
             WHERE site_id = ?1 AND merged_into IS NULL AND evidence_state <> 'transient'
               AND lat BETWEEN ?2 AND ?4 AND lon BETWEEN ?3 AND ?5",
        )
        .bind(site_id)
        .bind(bbox[0])
        .bind(bbox[1])
        .bind(bbox[2])
        .bind(bbox[3])
        .fetch_all(&mut *self.tx)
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
             WHERE site_id = ?1 AND defect_id IN (SELECT value FROM json_each(?2))",
        )
        .bind(site_id)
        .bind(json_list(defect_ids))
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading defects' evidence")?;
        Ok(rows
            .iter()
            .map(|r| EvidenceRow::stored(r.get(0), r.get(1), r.get(2), r.get::<i64, _>(3) as i32))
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
        let items: Vec<Value> = rows
            .iter()
            .map(|r| json!([r.defect_id, r.state, r.p_real, r.flights_covering]))
            .collect();
        sqlx::query(
            "UPDATE defects SET evidence_state = x.s, p_real = x.p, flights_covering = x.c
             FROM (SELECT value ->> 0 AS i, value ->> 1 AS s, value ->> 2 AS p, value ->> 3 AS c
                   FROM json_each(?2)) AS x
             WHERE defects.site_id = ?1 AND defects.defect_id = x.i",
        )
        .bind(site_id)
        .bind(Value::Array(items).to_string())
        .execute(&mut *self.tx)
        .await
        .doing("writing defects' evidence")?;
        Ok(())
    }

    async fn set_defect_id_scheme(&mut self, site_id: &str, scheme: i16) -> Result<(), StoreError> {
        sqlx::query("UPDATE sites SET defect_id_scheme = ?2 WHERE site_id = ?1")
            .bind(site_id)
            .bind(scheme)
            .execute(&mut *self.tx)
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
             WHERE site_id = ?1 AND flight_id = ?2 AND (?3 IS NULL OR uav_id = ?3) ORDER BY uav_id"
        )))
        .bind(site_id)
        .bind(flight_id)
        .bind(uav_id)
        .fetch_all(&mut *self.tx)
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
             WHERE site_id = ?1 AND (conditions_reported IS NOT NULL OR conditions_posted IS NOT NULL)
             ORDER BY uav_id, flight_id"
        )))
        .bind(site_id)
        .fetch_all(&mut *self.tx)
        .await
        .doing("reading the site's flight conditions")?;
        Ok(rows.iter().map(flight_conditions_row).collect())
    }

    async fn save_flight_conditions(
        &mut self,
        site_id: &str,
        row: &FlightConditionsRow,
        at: DateTime<Utc>,
    ) -> Result<(), StoreError> {
        let reported = row
            .reported
            .as_ref()
            .map(|r| serde_json::to_string(r).expect("a conditions range serialises"));
        let posted = row
            .posted
            .as_ref()
            .map(|p| serde_json::to_string(p).expect("conditions serialise"));
        sqlx::query(
            "INSERT INTO flights (site_id, flight_id, uav_id, first_report_at, last_report_at, reports, detections,
                conditions_reported, conditions_posted, conditions_posted_at, conditions_posted_by, flight_hash, validity)
             VALUES (?1, ?2, ?3, ?4, ?4, 0, 0, ?5, ?6, ?7, ?8, ?9, ?10)
             ON CONFLICT (site_id, uav_id, flight_id) DO UPDATE SET
                conditions_reported = excluded.conditions_reported, conditions_posted = excluded.conditions_posted,
                conditions_posted_at = excluded.conditions_posted_at, conditions_posted_by = excluded.conditions_posted_by,
                flight_hash = excluded.flight_hash, validity = excluded.validity",
        )
        .bind(site_id)
        .bind(&row.flight_id)
        .bind(&row.uav_id)
        .bind(us(at))
        .bind(reported)
        .bind(posted)
        .bind(row.posted_at.map(us))
        .bind(&row.posted_by)
        .bind(row.flight_hash() as i64)
        .bind(row.validity.name())
        .execute(&mut *self.tx)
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
             WHERE site_id = ?1 AND validity <> 'unknown'
               AND flight_hash IN (SELECT value FROM json_each(?2))",
        )
        .bind(site_id)
        .bind(serde_json::to_string(&hashes).expect("numbers serialise"))
        .fetch_all(&mut *self.tx)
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
            "SELECT DISTINCT o.defect_id FROM reports r CROSS JOIN observations o
                ON o.site_id = r.site_id AND o.uav_id = r.uav_id AND o.report_id = r.report_id
             JOIN defects d ON d.site_id = o.site_id AND d.defect_id = o.defect_id AND d.merged_into IS NULL
             WHERE r.site_id = ?1 AND r.uav_id = ?2 AND r.flight_id = ?3
             ORDER BY o.defect_id",
        )
        .bind(site_id)
        .bind(uav_id)
        .bind(flight_id)
        .fetch_all(&mut *self.tx)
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
        let items: Vec<Value> = rows.iter().map(|(id, v)| json!([id, v.name()])).collect();
        sqlx::query(
            "UPDATE defects SET capture_validity = x.v, updated_at = ?3
             FROM (SELECT value ->> 0 AS i, value ->> 1 AS v FROM json_each(?2)) AS x
             WHERE defects.site_id = ?1 AND defects.defect_id = x.i AND defects.capture_validity <> x.v",
        )
        .bind(site_id)
        .bind(Value::Array(items).to_string())
        .bind(self.now)
        .execute(&mut *self.tx)
        .await
        .doing("writing defects' capture validity")?;
        Ok(())
    }

    async fn live_defect_centroids(
        &mut self,
        site_id: &str,
    ) -> Result<Vec<(String, LatLon)>, StoreError> {
        let rows = sqlx::query(
            "SELECT defect_id, lat, lon FROM defects WHERE site_id = ?1 AND merged_into IS NULL",
        )
        .bind(site_id)
        .fetch_all(&mut *self.tx)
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
        let items: Vec<Value> = modules.iter().map(|(id, m)| json!([id, m])).collect();
        sqlx::query(
            "UPDATE defects SET module_idx = x.m
             FROM (SELECT value ->> 0 AS i, value ->> 1 AS m FROM json_each(?2)) AS x
             WHERE defects.site_id = ?1 AND defects.defect_id = x.i",
        )
        .bind(site_id)
        .bind(Value::Array(items).to_string())
        .execute(&mut *self.tx)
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
            "UPDATE sites SET validity_irradiance_min_w_m2 = ?2, validity_irradiance_marginal_w_m2 = ?3,
                validity_wind_max_m_s = ?4, validity_wind_marginal_m_s = ?5, validity_cloud_max_okta = ?6
             WHERE site_id = ?1",
        )
        .bind(site_id)
        .bind(l.irradiance_min_w_m2)
        .bind(l.irradiance_marginal_w_m2)
        .bind(l.wind_max_m_s)
        .bind(l.wind_marginal_m_s)
        .bind(l.cloud_max_okta as i64)
        .execute(&mut *self.tx)
        .await
        .doing("saving the site's capture-condition limits")?;
        Ok(())
    }

    async fn commit(self) -> Result<(), StoreError> {
        self.tx.commit().await.doing("committing")
    }
}

/// The columns [`flight_conditions_row`] reads.
const FLIGHT_CONDITIONS: &str =
    "uav_id, flight_id, conditions_reported, conditions_posted, conditions_posted_at,
    conditions_posted_by, validity";

/// A flight's conditions from its row ([`FLIGHT_CONDITIONS`]).
fn flight_conditions_row(r: &sqlx::sqlite::SqliteRow) -> FlightConditionsRow {
    let json = |i: usize| {
        r.get::<Option<String>, _>(i)
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
    };
    FlightConditionsRow {
        uav_id: r.get(0),
        flight_id: r.get(1),
        reported: reported_conditions(json(2)),
        posted: posted_conditions(json(3)),
        posted_at: r.get::<Option<i64>, _>(4).map(time),
        posted_by: r.get(5),
        validity: CaptureValidity::from_name(r.get::<&str, _>(6))
            .unwrap_or(CaptureValidity::Unknown),
    }
}

/// A [`ReplayRow`] from the columns both replay queries select, in their order.
pub(super) fn replay_row(r: &SqliteRow) -> ReplayRow {
    ReplayRow {
        consolidation_seq: r.get(0),
        centroid: LatLon::new(r.get(1), r.get(2)),
        captured: time(r.get(3)),
        report_key: r.get(4),
        detection_id: r.get(5),
        module_idx: r.get(6),
        uav: r.get(7),
        pos_sigma_m: r.get(8),
        obs_seq: r.get(9),
    }
}

/// A [`CoverageRow`] from `consolidation_seq, idx, flight_key, ring`.
pub(super) fn coverage_row(r: &SqliteRow) -> CoverageRow {
    CoverageRow {
        consolidation_seq: r.get(0),
        idx: r.get(1),
        flight_key: r.get(2),
        ring: ring_from_json(&json_col(r.get(3))),
    }
}

pub(super) async fn insert_rejected(
    store: &SqliteStore,
    site_id: Option<&str>,
    uav_id: Option<&str>,
    transport: &str,
    raw: &[u8],
    reason: &str,
    problems: &Value,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO rejected_reports (site_id, uav_id, transport, raw, reason, problems, received_at)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
    )
    .bind(site_id.unwrap_or(""))
    .bind(uav_id)
    .bind(transport)
    .bind(raw)
    .bind(reason)
    .bind(problems.to_string())
    .bind(now_us())
    .execute(&store.pool)
    .await
    .doing("storing a rejected report")?;
    Ok(())
}

pub(super) async fn prune_rejected(
    store: &SqliteStore,
    before: chrono::DateTime<chrono::Utc>,
    keep: i64,
) -> Result<u64, StoreError> {
    let old = sqlx::query("DELETE FROM rejected_reports WHERE received_at < ?1")
        .bind(us(before))
        .execute(&store.pool)
        .await
        .doing("forgetting old rejected reports")?
        .rows_affected();
    let over = sqlx::query(
        "DELETE FROM rejected_reports WHERE rejected_id <= (
           SELECT rejected_id FROM rejected_reports ORDER BY rejected_id DESC LIMIT 1 OFFSET ?1)",
    )
    .bind(keep)
    .execute(&store.pool)
    .await
    .doing("capping the rejected reports")?
    .rows_affected();
    Ok(old + over)
}

pub(super) async fn report_status(
    store: &SqliteStore,
    uav_id: &str,
    report_id: &str,
) -> Result<Vec<(String, DateTime<Utc>, i64)>, StoreError> {
    let rows = sqlx::query(
        "SELECT site_id, received_at, consolidation_seq FROM reports WHERE uav_id = ?1 AND report_id = ?2
         ORDER BY received_at, site_id",
    )
    .bind(uav_id)
    .bind(report_id)
    .fetch_all(&store.pool)
    .await
    .doing("looking up a report")?;
    Ok(rows
        .iter()
        .map(|r| (r.get(0), time(r.get(1)), r.get(2)))
        .collect())
}

/// Sets column `set` of the site's observations whose `key` (`obs_seq` or `host_seq`) is
/// the first of a pair in `values` to the pair's second, in one statement (rows that hold
/// it already are not rewritten).
async fn set_observations<T: serde::Serialize>(
    conn: &mut sqlx::SqliteConnection,
    site_id: &str,
    set: &'static str,
    key: &'static str,
    values: &[(i64, T)],
    doing: &'static str,
) -> Result<(), StoreError> {
    if values.is_empty() {
        return Ok(());
    }
    // `set` and `key` are column names written here, never input.
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "UPDATE observations SET {set} = x.v
         FROM (SELECT value ->> 0 AS s, value ->> 1 AS v FROM json_each(?2)) AS x
         WHERE observations.site_id = ?1 AND observations.{key} = x.s
           AND observations.{set} IS NOT x.v"
    )))
    .bind(site_id)
    .bind(json_list(values))
    .execute(conn)
    .await
    .doing(doing)?;
    Ok(())
}
