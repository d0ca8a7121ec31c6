//! HTTP ingest: storing, idempotency, conflicts, validation errors, gzip, size limit.

use crate::helpers::*;
use serde_json::{json, Value};
use std::io::Write;

#[tokio::test]
async fn a_report_is_stored_and_each_detection_gets_a_defect() {
    let app = spawn_app().await;
    let (a, b) = (at(0.0, 0.0), at(10.0, 0.0));
    let body = report(
        "r-1",
        "S1",
        "U1",
        vec![
            detection("d1", "hotspot_single", 0.9, a.0, a.1),
            detection("d2", "Diode", 0.8, b.0, b.1),
        ],
    );
    let (status, res) = app.post_report(&app.ingest_u1, &body).await;
    assert_eq!(status, 201, "{res}");
    assert_eq!(res["status"], "stored");
    let dets = res["detections"].as_array().unwrap();
    assert_eq!(dets.len(), 2);
    assert!(dets.iter().all(|d| d["assignment"] == "new"));
    assert_ne!(dets[0]["defect_id"], dets[1]["defect_id"]);
    assert_eq!(app.count("observations").await, 2);
    assert_eq!(app.count("defects").await, 2);
    assert_eq!(app.count("reports").await, 1);
    // The raw bytes are kept exactly as received.
    let raw: Vec<u8> = sqlx::query_scalar("SELECT raw FROM reports")
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(raw, body.to_string().into_bytes());
    // The defect row carries the merged fields.
    let (class, coa, n): (String, i16, i32) =
        sqlx::query_as("SELECT class, coa, observation_count FROM defects WHERE defect_id = $1")
            .bind(dets[1]["defect_id"].as_str().unwrap())
            .fetch_one(app.pool())
            .await
            .unwrap();
    assert_eq!((class.as_str(), coa, n), ("substring_open", 2, 1));
    // The UAV can confirm delivery.
    let r = app
        .http
        .get(app.url("/api/v1/reports/r-1"))
        .bearer_auth(&app.ingest_u1)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["status"], "stored");
    let r = app
        .http
        .get(app.url("/api/v1/reports/nope"))
        .bearer_auth(&app.ingest_u1)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    // The alarm journal raised both.
    let events: Vec<(i64, String)> =
        sqlx::query_as("SELECT seq, event FROM alarm_journal ORDER BY seq")
            .fetch_all(app.pool())
            .await
            .unwrap();
    assert_eq!(
        events,
        vec![(1, "raised".to_string()), (2, "raised".to_string())]
    );
    app.stop().await;
}

#[tokio::test]
async fn a_replay_returns_the_original_result_and_stores_nothing() {
    let app = spawn_app().await;
    let a = at(0.0, 0.0);
    let body = report(
        "r-1",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    let (s1, first) = app.post_report(&app.ingest_u1, &body).await;
    assert_eq!(s1, 201);
    // The same content, formatted differently, is the same report.
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .header("content-type", "application/json")
        .body(serde_json::to_string_pretty(&body).unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let again: Value = r.json().await.unwrap();
    assert_eq!(again["status"], "duplicate");
    assert_eq!(again["detections"], first["detections"]);
    assert_eq!(app.count("observations").await, 1);
    assert_eq!(app.count("reports").await, 1);
    // Other content under the same id is a conflict, and stores nothing either.
    let changed = report(
        "r-1",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.5, a.0, a.1)],
    );
    let (s3, problem) = app.post_report(&app.ingest_u1, &changed).await;
    assert_eq!(s3, 409, "{problem}");
    assert_eq!(app.count("observations").await, 1);
    // A report without report_id is keyed by its content hash.
    let mut anon = body.clone();
    anon.as_object_mut().unwrap().remove("report_id");
    let (s4, r4) = app.post_report(&app.ingest_u1, &anon).await;
    assert_eq!(s4, 201);
    assert!(r4["report_id"].as_str().unwrap().starts_with("sha256:"));
    let (s5, _) = app.post_report(&app.ingest_u1, &anon).await;
    assert_eq!(s5, 200);
    app.stop().await;
}

#[tokio::test]
async fn an_invalid_report_is_a_problem_naming_each_field_and_stores_nothing() {
    let app = spawn_app().await;
    let a = at(0.0, 0.0);
    let mut body = report(
        "r-bad",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 1.4, a.0, a.1)],
    );
    body["ts_utc"] = json!("yesterday");
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .header("content-type", "application/json")
        .body(body.to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.unwrap();
    let pointers: Vec<&str> = p["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["pointer"].as_str().unwrap())
        .collect();
    assert_eq!(pointers, vec!["/ts_utc", "/detections/0/conf"]);
    assert_eq!(p["status"], 422);
    assert_eq!(app.count("observations").await, 0);
    assert_eq!(app.count("reports").await, 0);
    assert_eq!(app.count("rejected_reports").await, 1);
    // Malformed JSON too.
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .header("content-type", "application/json")
        .body("{\"site_id\":")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "");
    assert_eq!(p["errors"][0]["reason"], "malformed");
    app.stop().await;
}

#[tokio::test]
async fn gzip_bodies_are_accepted_and_oversized_ones_refused() {
    let app = spawn_app().await;
    let a = at(0.0, 0.0);
    let body = report(
        "r-gz",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, a.0, a.1)],
    );
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(body.to_string().as_bytes()).unwrap();
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .header("content-type", "application/json")
        .header("content-encoding", "gzip")
        .body(gz.finish().unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    // 2 MiB of zeros compress to a few KiB: the limit applies after decompression.
    let mut bomb = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    bomb.write_all(&vec![b' '; 2 << 20]).unwrap();
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .header("content-type", "application/json")
        .header("content-encoding", "gzip")
        .body(bomb.finish().unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .header("content-type", "application/json")
        .body(vec![b' '; 2 << 20])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .header("content-type", "text/plain")
        .body(body.to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
    assert_eq!(app.count("reports").await, 1);
    app.stop().await;
}

#[tokio::test]
async fn text_that_copy_reserves_is_stored_exactly() {
    // Observations go in through COPY's text format, where a backslash starts an escape
    // (`\N` is NULL, `\t` a tab): backslashes in labels, ids and media links must arrive
    // unchanged. (Control characters are refused by validation.)
    let app = spawn_app().await;
    let a = at(0.0, 0.0);
    let mut d = detection(
        "d\\t1\\x",
        "weird\\tlabel\\nwith \\N and \\\\",
        0.9,
        a.0,
        a.1,
    );
    d["media"] = json!({"rgb": "gs://b/a\\b\\tc.jpg"});
    d.as_object_mut().unwrap().remove("temp_C");
    let body = report("r\\-odd", "S1", "U1", vec![d]);
    let (status, res) = app.post_report(&app.ingest_u1, &body).await;
    assert_eq!(status, 201, "{res}");
    let (det, label, rgb, temp, report_id): (String, String, String, Option<f64>, String) =
        sqlx::query_as(
            "SELECT detection_id, label, media->>'rgb', temp_c, report_id FROM observations",
        )
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(det, "d\\t1\\x");
    assert_eq!(label, "weird\\tlabel\\nwith \\N and \\\\");
    assert_eq!(rgb, "gs://b/a\\b\\tc.jpg");
    assert_eq!(temp, None);
    assert_eq!(report_id, "r\\-odd");
    app.stop().await;
}

#[tokio::test]
async fn a_resighting_journals_only_what_scada_acts_on() {
    let app = spawn_app().await;
    let a = at(0.0, 0.0);
    let send = |id: &str, temp: f64| {
        let mut d = detection(&format!("{id}-d"), "hotspot_single", 0.9, a.0, a.1);
        d["temp_C"] = json!(temp);
        report(id, "S1", "U1", vec![d])
    };
    for (id, temp) in [("r1", 70.0), ("r2", 70.0), ("r3", 70.4), ("r4", 75.0)] {
        let (status, res) = app.post_report(&app.ingest_u1, &send(id, temp)).await;
        assert_eq!(status, 201, "{res}");
    }
    let events: Vec<(String, Option<f64>, String)> = sqlx::query_as(
        "SELECT event, (payload->>'temp_peak_c')::float8, payload->>'report_id' FROM alarm_journal ORDER BY seq",
    )
    .fetch_all(app.pool())
    .await
    .unwrap();
    // r2 (same heat) and r3 (+0.4 K) change nothing an operator acts on; r4 (+5 K) does.
    assert_eq!(
        events,
        vec![
            ("raised".to_string(), Some(70.0), "r1".to_string()),
            ("updated".to_string(), Some(75.0), "r4".to_string())
        ]
    );
    let n: i32 = sqlx::query_scalar("SELECT observation_count FROM defects")
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(n, 4, "every sighting still counts on the defect");
    let flight: (String, i32, i32) =
        sqlx::query_as("SELECT flight_id, reports, detections FROM flights")
            .fetch_one(app.pool())
            .await
            .unwrap();
    assert_eq!(flight, ("U1-f1".to_string(), 4, 4));
    let (seq, obs): (i64, i64) = sqlx::query_as(
        "SELECT consolidation_seq, observation_count FROM sites WHERE site_id = 'S1'",
    )
    .fetch_one(app.pool())
    .await
    .unwrap();
    assert_eq!((seq, obs), (4, 4));
    app.stop().await;
}

#[tokio::test]
async fn accumulators_stored_as_json_before_the_binary_form_still_count() {
    use pvfleet_core::merge::DefectAccumulator;
    let app = spawn_app().await;
    let p = at(3.0, 0.0);
    let first = report(
        "r-a",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.8, p.0, p.1)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &first).await.0, 201);
    // Rewrite the stored accumulator as the JSON that pvfleet stored until the binary form.
    let (id, acc): (String, Vec<u8>) =
        sqlx::query_as("SELECT defect_id, acc FROM defects WHERE site_id = 'S1'")
            .fetch_one(app.pool())
            .await
            .unwrap();
    assert_eq!(
        acc[0],
        pvfleet_core::merge::ACCUMULATOR_ENCODING,
        "new rows are binary"
    );
    let json = serde_json::to_vec(&DefectAccumulator::from_bytes(&acc).unwrap()).unwrap();
    sqlx::query("UPDATE defects SET acc = $1 WHERE site_id = 'S1' AND defect_id = $2")
        .bind(&json)
        .bind(&id)
        .execute(app.pool())
        .await
        .unwrap();
    // A second UAV sees it again: the old accumulator is read and the defect grows.
    let again = report(
        "r-b",
        "S1",
        "U2",
        vec![detection("d1", "hotspot_single", 0.9, p.0, p.1)],
    );
    assert_eq!(app.post_report(&app.ingest_u2, &again).await.0, 201);
    let (n, uavs, acc2): (i32, i32, Vec<u8>) = sqlx::query_as(
        "SELECT observation_count, uav_count, acc FROM defects WHERE site_id = 'S1' AND defect_id = $1",
    )
    .bind(&id)
    .fetch_one(app.pool())
    .await
    .unwrap();
    assert_eq!((n, uavs), (2, 2));
    assert_eq!(
        acc2[0],
        pvfleet_core::merge::ACCUMULATOR_ENCODING,
        "rewritten in the binary form"
    );
    app.stop().await;
}

/// Five detections on the same five spots, a little off each time: report `g{i}` of U1.
fn same_ground_report(i: usize) -> Value {
    let dets = (0..5)
        .map(|k| {
            let p = at(
                6.0 * k as f64 + 0.01 * (i % 7) as f64,
                0.02 * (i % 5) as f64,
            );
            detection(&format!("d{k}"), "hotspot_single", 0.9, p.0, p.1)
        })
        .collect();
    report(&format!("g{i}"), "S1", "U1", dets)
}

/// Reports waiting for one site share a transaction (group commit): held behind the site's
/// lock, 40 reports and a replay of one of them are committed in at most two transactions,
/// each report in its own place of the site's order, the replay answered as one.
#[tokio::test]
async fn reports_waiting_for_a_site_are_committed_together() {
    let app = spawn_app().await;
    let bodies: Vec<Value> = (0..40).map(same_ground_report).collect();
    let blocker = hold_site(&app).await;
    let sends = futures_util::future::join_all(
        bodies
            .iter()
            .chain(std::iter::once(&bodies[0]))
            .map(|b| app.post_report(&app.ingest_u1, b)),
    );
    let (answers, ()) = tokio::join!(sends, release_when_waiting(&app, blocker, 41.0));
    let answered = |code: u16| -> Vec<&Value> {
        answers
            .iter()
            .filter(|(status, _)| *status == code)
            .map(|(_, v)| v)
            .collect()
    };
    let stored = answered(201);
    assert_eq!(stored.len(), 40, "{answers:?}");
    let replays = answered(200);
    assert_eq!(replays.len(), 1, "{answers:?}");
    assert_eq!(replays[0]["status"], "duplicate");
    let first = stored.iter().find(|v| v["report_id"] == "g0").unwrap();
    assert_eq!(replays[0]["detections"], first["detections"]);
    let mut seqs: Vec<i64> = stored
        .iter()
        .map(|v| v["consolidation_seq"].as_i64().unwrap())
        .collect();
    seqs.sort_unstable();
    assert_eq!(seqs, (1..=40).collect::<Vec<i64>>());
    let page = app.metrics().await;
    assert!(
        metric(&page, "pvfleet_ingest_group_reports_count") <= 2.0,
        "{page}"
    );
    assert_eq!(metric(&page, "pvfleet_ingest_group_reports_sum"), 41.0);
    assert_eq!(metric(&page, "pvfleet_ingest_waiting_reports"), 0.0);
    // Each spot one defect of 40 sightings, as the reports sent one by one give.
    let counts: Vec<i32> = sqlx::query_scalar(
        "SELECT observation_count FROM defects WHERE merged_into IS NULL ORDER BY 1",
    )
    .fetch_all(app.pool())
    .await
    .unwrap();
    assert_eq!(counts, [40; 5]);
    assert_eq!(app.count("observations").await, 200);
    app.stop().await;
}

/// A report whose writes fail inside a group's transaction fails no other: the group is
/// rolled back and tried again report by report; the others are stored, the failing one
/// is answered as the failure it is (500: a client sends it again) and leaves nothing (the failure: a real trigger refusing its row).
#[tokio::test]
async fn a_report_failing_in_a_group_fails_no_other() {
    let app = spawn_app().await;
    for sql in [
        "CREATE FUNCTION refuse_poison() RETURNS trigger LANGUAGE plpgsql AS
         $$ BEGIN IF NEW.report_id = 'g3' THEN RAISE EXCEPTION 'refused by the test'; END IF;
         RETURN NEW; END $$",
        "CREATE TRIGGER refuse_poison BEFORE INSERT ON reports FOR EACH ROW
         EXECUTE FUNCTION refuse_poison()",
    ] {
        sqlx::query(sql).execute(app.pool()).await.unwrap();
    }
    let bodies: Vec<Value> = (0..8).map(same_ground_report).collect();
    let blocker = hold_site(&app).await;
    let sends =
        futures_util::future::join_all(bodies.iter().map(|b| app.post_report(&app.ingest_u1, b)));
    let (answers, ()) = tokio::join!(sends, release_when_waiting(&app, blocker, 8.0));
    for (i, (status, body)) in answers.iter().enumerate() {
        let want = if i == 3 { 500 } else { 201 };
        assert_eq!(*status, want, "report g{i}: {body}");
    }
    assert_eq!(app.count("reports").await, 7);
    assert_eq!(app.count("observations").await, 35);
    let seqs: Vec<i64> =
        sqlx::query_scalar("SELECT consolidation_seq FROM reports ORDER BY consolidation_seq")
            .fetch_all(app.pool())
            .await
            .unwrap();
    assert_eq!(seqs, (1..=7).collect::<Vec<i64>>());
    // Sent again once the fault is gone, it is stored.
    sqlx::query("DROP TRIGGER refuse_poison ON reports")
        .execute(app.pool())
        .await
        .unwrap();
    let (status, body) = app.post_report(&app.ingest_u1, &bodies[3]).await;
    assert_eq!(status, 201, "{body}");
    assert_eq!(app.count("observations").await, 40);
    app.stop().await;
}

/// A site's rows looked up by a list of keys are found by index however stale the table's
/// statistics: a site missing from them (planned as one row) had each lookup scan the whole
/// site (`Index Cond: site_id`, `Filter: key = ANY`), so a fast-growing site's reports
/// slowed with it until the next ANALYZE. Counted in rows fetched, not time.
#[tokio::test]
async fn key_lookups_fetch_their_rows_not_a_site_missing_from_the_statistics() {
    use pvfleet::store::postgres::ingest as sql;
    let app = spawn_app().await;
    let p = at(0.0, 0.0);
    let first = report(
        "r-1",
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.8, p.0, p.1)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &first).await.0, 201);
    // An established table whose statistics know only S1 (2,000 more copies of its rows,
    // 17 m apart), then a new site, S2, grown to 10,000 defects and observations with no
    // ANALYZE since: it is not in the statistics, and planned as one row.
    for table in ["defects", "observations"] {
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "ALTER TABLE {table} SET (autovacuum_enabled = off)"
        )))
        .execute(app.pool())
        .await
        .unwrap();
    }
    let copy_defects = |site: &str, prefix: &str, n: i32| {
        sqlx::query(
            "INSERT INTO defects SELECT (jsonb_populate_record(NULL::defects, to_jsonb(d)
                 || jsonb_build_object('site_id', $1::text, 'defect_id', $2::text || g))).*
             FROM (SELECT * FROM defects WHERE site_id = 'S1' LIMIT 1) d, generate_series(1, $3) g",
        )
        .bind(site.to_string())
        .bind(prefix.to_string())
        .bind(n)
    };
    // `tile` is generated from the centroid: every copy moved to a tile of its own.
    let columns: String = sqlx::query_scalar(
        "SELECT string_agg(column_name, ', ' ORDER BY ordinal_position)
         FROM information_schema.columns WHERE table_name = 'observations' AND is_generated = 'NEVER'",
    )
    .fetch_one(app.pool())
    .await
    .unwrap();
    let copy_observations = format!(
        "INSERT INTO observations ({columns}) SELECT {columns} FROM (
             SELECT (jsonb_populate_record(NULL::observations, to_jsonb(o) || jsonb_build_object(
                 'site_id', $1::text, 'obs_seq', $2::bigint + g, 'defect_id', $3::text || g,
                 'centroid', ST_AsEWKT(ST_Translate(o.centroid::geometry, $4::float8 * g, $5::float8 * g))))).*
             FROM (SELECT * FROM observations WHERE site_id = 'S1' LIMIT 1) o,
                  generate_series(1, $6) g) x"
    );
    copy_defects("S1", "A", 2000)
        .execute(app.pool())
        .await
        .unwrap();
    sqlx::query(sqlx::AssertSqlSafe(copy_observations.clone()))
        .bind("S1")
        .bind(1000_i64)
        .bind("A")
        .bind(0.0_f64)
        .bind(1.5e-4_f64)
        .bind(2000)
        .execute(app.pool())
        .await
        .unwrap();
    sqlx::query("ANALYZE defects, observations")
        .execute(app.pool())
        .await
        .unwrap();
    copy_defects("S2", "G", 10_000)
        .execute(app.pool())
        .await
        .unwrap();
    sqlx::query(sqlx::AssertSqlSafe(copy_observations))
        .bind("S2")
        .bind(0_i64)
        .bind("G")
        .bind(1.5e-4_f64)
        .bind(0.0_f64)
        .bind(10_000)
        .execute(app.pool())
        .await
        .unwrap();
    let tiles: Vec<i64> = sqlx::query_scalar(
        "SELECT tile FROM observations WHERE site_id = 'S2' AND obs_seq IN (7, 700, 7000)",
    )
    .fetch_all(app.pool())
    .await
    .unwrap();
    assert_eq!(tiles.len(), 3);
    let mut tx = app.pool().begin().await.unwrap();
    // As the ingest transaction plans (`lock_site`).
    sqlx::query("SET LOCAL plan_cache_mode = force_custom_plan")
        .execute(&mut *tx)
        .await
        .unwrap();
    let ids: Vec<String> = ["G7", "G700", "G7000"].map(String::from).to_vec();
    let fetched = |table: &'static str| {
        sqlx::query_scalar::<_, i64>(
            "SELECT coalesce((SELECT coalesce(seq_tup_read, 0) + coalesce(idx_tup_fetch, 0)
                              FROM pg_stat_xact_user_tables WHERE relname = $1), 0)",
        )
        .bind(table)
    };
    let before = (
        fetched("defects").fetch_one(&mut *tx).await.unwrap(),
        fetched("observations").fetch_one(&mut *tx).await.unwrap(),
    );
    let accs = sql::accumulators(&mut tx, "S2", &ids).await.unwrap();
    assert_eq!(accs.len(), 3);
    let near = sql::observations_near(&mut tx, "S2", &[], Some(&tiles), i64::MAX)
        .await
        .unwrap();
    assert_eq!(near.len(), 3);
    let members = sql::defect_members(&mut tx, "S2", &ids).await.unwrap();
    assert_eq!(members.len(), 3);
    let by_seq = sql::observations_by_seq(&mut tx, "S2", &[7, 700, 7000])
        .await
        .unwrap();
    assert_eq!(by_seq.len(), 3);
    let after = (
        fetched("defects").fetch_one(&mut *tx).await.unwrap(),
        fetched("observations").fetch_one(&mut *tx).await.unwrap(),
    );
    // Three rows of defects, nine of observations; a scan of the site fetches 10,000 each.
    assert!(
        after.0 - before.0 <= 30,
        "defects rows fetched: {}",
        after.0 - before.0
    );
    assert!(
        after.1 - before.1 <= 90,
        "observation rows fetched: {}",
        after.1 - before.1
    );
    app.stop().await;
}

/// `serve` and `migrate` advise a shorter autovacuum naptime exactly when the server's is
/// longer than 10 s (PostgreSQL's default is a minute) or autovacuum is off; SQLite has no
/// server to advise on.
#[tokio::test]
async fn the_server_is_advised_on_autovacuum_when_it_would_slow_ingest() {
    let app = spawn_app().await;
    let (on, naptime_s): (String, i64) = sqlx::query_as(
        "SELECT current_setting('autovacuum'),
                (SELECT setting::bigint FROM pg_settings WHERE name = 'autovacuum_naptime')",
    )
    .fetch_one(app.pool())
    .await
    .unwrap();
    let advice = app.store.server_advice().await;
    assert_eq!(
        advice.is_some(),
        on != "on" || naptime_s > 10,
        "autovacuum {on}, naptime {naptime_s} s: {advice:?}"
    );
    if let Some(advice) = advice {
        assert!(advice.contains("autovacuum"), "{advice}");
    }
    app.stop().await;
    let sqlite = pvfleet::store::AnyStore::connect(
        &fresh_store(Backend::Sqlite).await,
        1,
        std::time::Duration::from_secs(5),
    )
    .await
    .unwrap();
    assert_eq!(sqlite.server_advice().await, None);
}
