//! Faults during a stream of reports: the service killed with SIGKILL (MQTT and HTTP at
//! once), PostgreSQL restarted, Mosquitto restarted under a connected service, the clocks of
//! UAVs skewed. The invariant: every report a sender was told is safe is stored exactly
//! once; each test writes its sent/acked/stored/lost/doubled line (`crate::figures`).

use crate::broker::{free_port, Broker};
use crate::helpers::*;
use pvfleet::store::Store;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn serve(db: &str, broker: &Broker, port: u16) -> Child {
    Command::new(env!("CARGO_BIN_EXE_pvfleet"))
        .arg("serve")
        .env("PVFLEET_DATABASE_URL", db)
        .env("PVFLEET_MQTT_URL", broker.url())
        .env("PVFLEET_MQTT_CLIENT_ID", "svc-killed")
        .env("PVFLEET_LISTEN", format!("127.0.0.1:{port}"))
        .env("PVFLEET_LOG_LEVEL", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("pvfleet serve starts")
}

async fn wait_broker_up(port: u16) {
    pvfleet::install_tls_provider();
    let http = reqwest::Client::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(r) = http
            .get(format!("http://127.0.0.1:{port}/readyz"))
            .send()
            .await
        {
            if let Ok(v) = r.json::<serde_json::Value>().await {
                if v["broker"] == "up" {
                    return;
                }
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "the service did not come up"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A publisher whose event loop runs in the background; counts receipts, and the broker's
/// PUBACKs (what tells a UAV a message is safe).
async fn publisher(
    broker: &Broker,
    id: &str,
) -> (
    AsyncClient,
    tokio::sync::watch::Receiver<usize>,
    Arc<AtomicUsize>,
) {
    let mut opts = MqttOptions::new(id, "127.0.0.1", broker.port);
    opts.set_keep_alive(Duration::from_secs(10));
    opts.set_clean_session(false);
    let (client, mut ev) = AsyncClient::new(opts, 2000);
    client
        .subscribe(pvfleet::mqtt::receipt_topic("S1", "U1"), QoS::AtLeastOnce)
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::watch::channel(0usize);
    let pubacks = Arc::new(AtomicUsize::new(0));
    let acks = pubacks.clone();
    tokio::spawn(async move {
        let mut n = 0;
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::Publish(_))) => {
                    n += 1;
                    let _ = tx.send(n);
                }
                Ok(Event::Incoming(Packet::PubAck(_))) => {
                    acks.fetch_add(1, Ordering::SeqCst);
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    });
    (client, rx, pubacks)
}

/// An HTTP UAV the way the outbox sends: each report until it gets a 2xx (a refused
/// connection, a 503 or a timeout is retried). Returns (attempts, acked).
async fn http_uav(port: u16, token: String, n: usize) -> (usize, usize) {
    pvfleet::install_tls_provider();
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(5))
        .build()
        .unwrap();
    let (mut attempts, mut acked) = (0, 0);
    for i in 0..n {
        let p = at((i % 40) as f64 * 1.5, 200.0 + (i / 40) as f64 * 3.0);
        let body = report(
            &format!("http-{i}"),
            "S1",
            "U2",
            vec![detection("d", "hotspot_single", 0.9, p.0, p.1)],
        );
        loop {
            attempts += 1;
            let r = http
                .post(format!("http://127.0.0.1:{port}/api/v1/reports"))
                .bearer_auth(&token)
                .header("content-type", "application/json")
                .body(body.to_string())
                .send()
                .await;
            if matches!(r.map(|r| r.status().as_u16()), Ok(200 | 201)) {
                acked += 1;
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    (attempts, acked)
}

fn numbered(i: usize) -> serde_json::Value {
    let p = at((i % 40) as f64 * 1.5, (i / 40) as f64 * 3.0);
    report(
        &format!("burst-{i}"),
        "S1",
        "U1",
        vec![detection("d", "hotspot_single", 0.9, p.0, p.1)],
    )
}

/// Reports and observations the site holds, read through the store interface (either
/// backend).
async fn stored(app: &TestApp) -> (i64, i64) {
    let s = json_of(app.store.site_detail("S1").await.unwrap().unwrap());
    (
        s["reports"].as_i64().unwrap(),
        s["observations"].as_i64().unwrap(),
    )
}

async fn wait_reports(app: &TestApp, n: i64, within: Duration) {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        let c = stored(app).await.0;
        if c == n {
            return;
        }
        assert!(c < n, "{c} reports stored, more than the {n} sent");
        assert!(
            tokio::time::Instant::now() < deadline,
            "{c} of {n} reports stored"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn a_service_killed_mid_burst_loses_and_doubles_nothing() {
    killed_mid_burst(Backend::Postgis).await;
}

#[tokio::test]
async fn a_service_on_the_embedded_store_killed_mid_burst_loses_and_doubles_nothing() {
    killed_mid_burst(Backend::Sqlite).await;
}

async fn killed_mid_burst(backend: Backend) {
    let broker = Broker::start();
    // A store with sites and UAVs; the seed's own service has no MQTT.
    let seed = spawn_app_on(backend, None, "", None).await;
    let db = seed.database_url.clone();
    let port = free_port();
    let mut child = serve(&db, &broker, port);
    wait_broker_up(port).await;
    let (client, mut receipts, pubacks) = publisher(&broker, "uav-burst").await;
    const N: usize = 150;
    const M: usize = 100;
    // U2 sends over HTTP at the same time.
    let http = tokio::spawn(http_uav(port, seed.ingest_u2.clone(), M));
    for i in 0..N {
        client
            .publish(
                "pvfleet/v1/sites/S1/uavs/U1/reports",
                QoS::AtLeastOnce,
                false,
                numbered(i).to_string(),
            )
            .await
            .unwrap();
    }
    // Kill it hard once some reports are committed and others are in flight.
    tokio::time::timeout(Duration::from_secs(30), receipts.wait_for(|n| *n >= 10))
        .await
        .unwrap()
        .unwrap();
    child.kill().unwrap();
    child.wait().unwrap();
    let stored_at_kill = stored(&seed).await.0;
    assert!(
        stored_at_kill < (N + M) as i64,
        "the kill came too late to test anything"
    );
    let mut child = serve(&db, &broker, port);
    let (attempts, http_acked) = http.await.unwrap();
    wait_reports(&seed, (N + M) as i64, Duration::from_secs(60)).await;
    let (reports, observations) = stored(&seed).await;
    assert_eq!((reports, observations), ((N + M) as i64, (N + M) as i64));
    let acked = pubacks.load(Ordering::SeqCst).min(N) + http_acked;
    crate::figures::Figures {
        fault: match backend {
            Backend::Postgis => "kill -9 of the service mid-burst, MQTT and HTTP at once (PostGIS)",
            Backend::Sqlite => "kill -9 of the service mid-burst, MQTT and HTTP at once (embedded SQLite)",
        },
        sent: N + M,
        acked,
        stored: reports as usize,
        lost: (N + M) - reports as usize,
        doubled: (observations - reports) as usize,
        note: format!(
            "{stored_at_kill} stored at the kill; HTTP: {M} reports in {attempts} attempts (refused connections retried)"
        ),
    }
    .check_and_write(match backend {
        Backend::Postgis => "kill-postgis",
        Backend::Sqlite => "kill-sqlite",
    });
    child.kill().unwrap();
    child.wait().unwrap();
    seed.stop().await;
}

#[tokio::test]
async fn a_postgres_restart_mid_stream_loses_nothing() {
    pvfleet::install_tls_provider();
    // This test restarts its own PostgreSQL, not the one the other tests share.
    let dir = tempfile::tempdir().unwrap();
    let pg = dir.path().join("pg");
    let sh = |cmd: &str| services_sh(&pg, "", cmd);
    let url = sh("pg_start \"$PGDIR\" && echo $PVTEST_DATABASE_URL");
    let broker = Broker::start();
    // A database on the private server, seeded, with an MQTT service.
    let seed_db = {
        let mut conn = <sqlx::PgConnection as sqlx::Connection>::connect(&url)
            .await
            .unwrap();
        sqlx::query("CREATE DATABASE pvfault")
            .execute(&mut conn)
            .await
            .unwrap();
        format!("{}/pvfault", url.rsplit_once('/').unwrap().0)
    };
    let store = pvfleet::store::PgStore::connect(&seed_db, 2, Duration::from_secs(5))
        .await
        .unwrap();
    store.migrate().await.unwrap();
    pvfleet::admin::create_site(&store, "S1", None, None, None)
        .await
        .unwrap();
    for u in ["U1", "U2"] {
        pvfleet::admin::register_uav(&store, "S1", u, None)
            .await
            .unwrap();
    }
    let app = restart_app(&seed_db, Some(&broker.url()), "svc-pg").await;
    wait_connected(&app).await;
    let (client, mut receipts, pubacks) = publisher(&broker, "uav-pg").await;
    const N: usize = 120;
    const M: usize = 80;
    let http = tokio::spawn(http_uav(app.addr.port(), app.ingest_u2.clone(), M));
    let pub_client = client.clone();
    let sender = tokio::spawn(async move {
        for i in 0..N {
            pub_client
                .publish(
                    "pvfleet/v1/sites/S1/uavs/U1/reports",
                    QoS::AtLeastOnce,
                    false,
                    numbered(i).to_string(),
                )
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
    tokio::time::timeout(Duration::from_secs(30), receipts.wait_for(|n| *n >= 20))
        .await
        .unwrap()
        .unwrap();
    sh("as_pg \"$(pg_bindir)/pg_ctl\" -D \"$PGDIR/data\" -m fast -w restart >/dev/null");
    sender.await.unwrap();
    let (attempts, http_acked) = http.await.unwrap();
    let total = (N + M) as i64;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    let reports = loop {
        let c: Result<i64, _> = sqlx::query_scalar("SELECT count(*) FROM reports")
            .fetch_one(store.pool())
            .await;
        if let Ok(c) = c {
            assert!(c <= total);
            if c == total {
                break c;
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "reports missing after the restart"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let obs: i64 = sqlx::query_scalar("SELECT count(*) FROM observations")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(obs, total);
    crate::figures::Figures {
        fault: "PostgreSQL restarted (fast shutdown) mid-stream, MQTT and HTTP",
        sent: N + M,
        acked: pubacks.load(Ordering::SeqCst).min(N) + http_acked,
        stored: reports as usize,
        lost: total as usize - reports as usize,
        doubled: (obs - reports) as usize,
        note: format!(
            "MQTT held unacked and retried by the service; HTTP: {M} reports in {attempts} attempts (503s during the restart retried)"
        ),
    }
    .check_and_write("postgres-restart");
    app.stop().await;
    store.pool().close().await;
    sh("pg_stop \"$PGDIR\"");
}

#[tokio::test]
async fn skewed_uav_clocks_lose_nothing_and_the_alarm_journal_keeps_arrival_order() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-skew", None).await;
    wait_connected(&app).await;
    let (client, mut receipts, pubacks) = publisher(&broker, "uav-skew").await;
    let now = chrono::Utc::now();
    let t = |d: chrono::Duration| (now + d).to_rfc3339_opts(chrono::SecondsFormat::Secs, true);
    // Arrival order A, B, C, D; the UAVs' clocks say D, B, A, C.
    let skews = [
        ("skew-a", chrono::Duration::zero(), "http"),
        ("skew-b", chrono::Duration::days(-365), "http"),
        ("skew-c", chrono::Duration::hours(6), "mqtt"),
        ("skew-d", now - chrono::DateTime::UNIX_EPOCH, "mqtt"),
    ];
    let started = chrono::Utc::now();
    let mut acked = 0;
    for (k, (id, skew, transport)) in skews.iter().enumerate() {
        let p = at(10.0 * k as f64, 50.0);
        let mut r = report(
            id,
            "S1",
            if *transport == "http" { "U2" } else { "U1" },
            vec![detection("d", "hotspot_single", 0.9, p.0, p.1)],
        );
        let ts = if k == 3 {
            "1970-01-01T00:00:00Z".to_string()
        } else {
            t(*skew)
        };
        r["ts_utc"] = serde_json::json!(ts);
        // Each sent twice (a retry after a lost answer).
        for _ in 0..2 {
            if *transport == "http" {
                let (s, _) = app.post_report(&app.ingest_u2, &r).await;
                assert!(s == 201 || s == 200, "{s}");
                acked += 1;
            } else {
                let before = *receipts.borrow();
                client
                    .publish(
                        "pvfleet/v1/sites/S1/uavs/U1/reports",
                        QoS::AtLeastOnce,
                        false,
                        r.to_string(),
                    )
                    .await
                    .unwrap();
                tokio::time::timeout(Duration::from_secs(20), receipts.wait_for(|n| *n > before))
                    .await
                    .unwrap()
                    .unwrap();
            }
        }
    }
    acked += pubacks.load(Ordering::SeqCst);
    let (reports, observations) = (app.count("reports").await, app.count("observations").await);
    assert_eq!((reports, observations), (4, 4), "each report once");
    // The service's own clock stamps arrival; the UAV's is kept as what it said.
    let rows: Vec<(
        String,
        chrono::DateTime<chrono::Utc>,
        chrono::DateTime<chrono::Utc>,
    )> = sqlx::query_as("SELECT report_id, ts_utc, received_at FROM reports ORDER BY received_at")
        .fetch_all(app.pool())
        .await
        .unwrap();
    let order: Vec<&str> = rows.iter().map(|r| r.0.as_str()).collect();
    assert_eq!(order, ["skew-a", "skew-b", "skew-c", "skew-d"]);
    assert!(rows
        .iter()
        .all(|r| r.2 >= started && r.2 <= chrono::Utc::now()));
    assert_eq!(rows[3].1.timestamp(), 0, "the UAV's time is kept as sent");
    // SCADA reads the journal by sequence: arrival order, whatever the UAVs' clocks say.
    let scada = token(&app.store, pvfleet::auth::Role::Scada, &["S1"], None).await;
    let v = app
        .get_json(
            "/api/v1/scada/sites/S1/alarms?after_seq=0&limit=100",
            &scada,
        )
        .await;
    let raised: Vec<i64> = v["events"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["event"] == "raised")
        .map(|e| e["seq"].as_i64().unwrap())
        .collect();
    assert_eq!(raised.len(), 4, "{v}");
    assert!(raised.windows(2).all(|w| w[0] < w[1]));
    crate::figures::Figures {
        fault: "UAV clocks skewed: −365 d and +6 h, one at 1970-01-01 (HTTP and MQTT), each report sent twice",
        sent: 4,
        acked: 4.min(acked),
        stored: reports as usize,
        lost: 4 - reports as usize,
        doubled: (observations - reports) as usize,
        note: "the second sends answered duplicate; arrival time is the server's; the SCADA journal in arrival order".into(),
    }
    .check_and_write("clock-skew");
    app.stop().await;
}
