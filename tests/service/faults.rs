//! Faults during a stream of MQTT reports: the service killed with SIGKILL, PostgreSQL
//! restarted. The invariant: every report the UAV published is stored exactly once.

use crate::broker::{free_port, Broker};
use crate::helpers::*;
use pvfleet::store::Store;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use std::process::{Child, Command, Stdio};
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

/// A publisher whose event loop runs in the background; counts receipts.
async fn publisher(
    broker: &Broker,
    id: &str,
) -> (AsyncClient, tokio::sync::watch::Receiver<usize>) {
    let mut opts = MqttOptions::new(id, "127.0.0.1", broker.port);
    opts.set_keep_alive(Duration::from_secs(10));
    opts.set_clean_session(false);
    let (client, mut ev) = AsyncClient::new(opts, 2000);
    client
        .subscribe(pvfleet::mqtt::receipt_topic("S1", "U1"), QoS::AtLeastOnce)
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::watch::channel(0usize);
    tokio::spawn(async move {
        let mut n = 0;
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::Publish(_))) => {
                    n += 1;
                    let _ = tx.send(n);
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    });
    (client, rx)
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
    let s = app.store.site_detail("S1").await.unwrap().unwrap();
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
    let (client, mut receipts) = publisher(&broker, "uav-burst").await;
    const N: usize = 150;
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
        stored_at_kill < N as i64,
        "the kill came too late to test anything"
    );
    let mut child = serve(&db, &broker, port);
    wait_reports(&seed, N as i64, Duration::from_secs(60)).await;
    assert_eq!(stored(&seed).await, (N as i64, N as i64));
    child.kill().unwrap();
    child.wait().unwrap();
    seed.stop().await;
}

#[tokio::test]
async fn a_postgres_restart_mid_stream_loses_nothing() {
    // This test restarts its own PostgreSQL, not the one the other tests share.
    let dir = tempfile::tempdir().unwrap();
    let pg = dir.path().join("pg");
    let sh = |cmd: &str| {
        let out = Command::new("bash")
            .arg("-c")
            .arg(format!("source scripts/lib/services.sh && {cmd}"))
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .env("PGDIR", &pg)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{cmd}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    };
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
    pvfleet::admin::register_uav(&store, "S1", "U1", None)
        .await
        .unwrap();
    let app = restart_app(&seed_db, Some(&broker.url()), "svc-pg").await;
    wait_connected(&app).await;
    let (client, mut receipts) = publisher(&broker, "uav-pg").await;
    const N: usize = 120;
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
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    loop {
        let c: Result<i64, _> = sqlx::query_scalar("SELECT count(*) FROM reports")
            .fetch_one(store.pool())
            .await;
        if let Ok(c) = c {
            assert!(c <= N as i64);
            if c == N as i64 {
                break;
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "reports missing after the restart"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let obs: i64 = sqlx::query_scalar("SELECT count(*) FROM observations")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(obs, N as i64);
    app.stop().await;
    store.pool().close().await;
    sh("pg_stop \"$PGDIR\"");
}
