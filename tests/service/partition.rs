//! A replica cut off from its database by the network: two replicas share the MQTT
//! subscription; replica B runs as its own process in a network namespace that reaches
//! PostgreSQL and the broker over two veth links. The database link goes down mid-stream
//! (B still hears the broker) and comes back; B holds what it got, unacked, answers HTTP 503,
//! and catches up. Every report is stored exactly once.
//!
//! Needs root (`ip netns`, as scripts/test runs); a machine without iproute2 fails it.

use crate::broker::{free_port, Broker};
use crate::helpers::*;
use pvfleet::store::Store;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn ip(args: &str) {
    let out = Command::new("ip")
        .args(args.split_whitespace())
        .output()
        .expect("ip (iproute2) runs");
    assert!(
        out.status.success(),
        "ip {args}: {} (this test needs root)",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A network namespace with two veth links to the host: `db` (10.213.N.0/30) and `mq`
/// (10.214.N.0/30), host side .1, namespace side .2. Removed on drop, with what runs in it.
struct Namespace {
    name: String,
    db_link: String,
    n: u8,
    child: Option<Child>,
}

impl Namespace {
    fn new() -> Namespace {
        let mut b = [0u8; 2];
        getrandom::fill(&mut b).unwrap();
        let n = 1 + b[0] % 250;
        let suffix = format!("{:02x}{:02x}", b[0], b[1]);
        let ns = Namespace {
            name: format!("pvrep{suffix}"),
            db_link: format!("pvdb{suffix}"),
            n,
            child: None,
        };
        ip(&format!("netns add {}", ns.name));
        for (link, net) in [("pvdb", 213), ("pvmq", 214)] {
            let host = format!("{link}{suffix}");
            let inner = format!("{link}n{suffix}");
            ip(&format!("link add {host} type veth peer name {inner}"));
            ip(&format!("link set {inner} netns {}", ns.name));
            ip(&format!("addr add 10.{net}.{n}.1/30 dev {host}"));
            ip(&format!("link set {host} up"));
            ip(&format!(
                "netns exec {} ip addr add 10.{net}.{n}.2/30 dev {inner}",
                ns.name
            ));
            ip(&format!("netns exec {} ip link set {inner} up", ns.name));
        }
        ip(&format!("netns exec {} ip link set lo up", ns.name));
        ns
    }

    fn db_host(&self) -> String {
        format!("10.213.{}.1", self.n)
    }

    fn mq_host(&self) -> String {
        format!("10.214.{}.1", self.n)
    }

    /// Where the namespace itself is reached from the host (over the broker link).
    fn inside(&self) -> String {
        format!("10.214.{}.2", self.n)
    }

    fn set_db_link(&self, up: bool) {
        ip(&format!(
            "link set {} {}",
            self.db_link,
            if up { "up" } else { "down" }
        ));
    }
}

impl Drop for Namespace {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        // Deleting the namespace deletes its veth ends, and with them the host ends.
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_cut_off_from_the_database_holds_its_reports_and_catches_up() {
    pvfleet::install_tls_provider();
    let mut ns = Namespace::new();
    // PostgreSQL of its own, also listening on the database link.
    let dir = tempfile::tempdir().unwrap();
    let pg = dir.path().join("pg");
    let listen = format!("-c listen_addresses=127.0.0.1,{}", ns.db_host());
    let sh = |cmd: &str| services_sh(&pg, &listen, cmd);
    let url = sh("pg_start \"$PGDIR\" && echo $PVTEST_DATABASE_URL");
    // Trust the namespace's address too (a private throwaway server).
    sh("echo 'host all all 10.213.0.0/16 trust' >> \"$PGDIR/data/pg_hba.conf\" && as_pg \"$(pg_bindir)/pg_ctl\" -D \"$PGDIR/data\" reload >/dev/null");
    let (base, _) = url.rsplit_once('/').unwrap();
    let port = base.rsplit_once(':').unwrap().1.to_string();
    {
        let mut c = <sqlx::PgConnection as sqlx::Connection>::connect(&url)
            .await
            .unwrap();
        sqlx::query("CREATE DATABASE pvpart")
            .execute(&mut c)
            .await
            .unwrap();
    }
    let db = format!("{base}/pvpart");
    let store = pvfleet::store::PgStore::connect(&db, 2, Duration::from_secs(5))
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
    // The broker listens on loopback and on the broker link.
    let mq_port = free_port();
    let broker = Broker::start_with(&format!("listener {mq_port} {}\n", ns.mq_host()));
    // Replica A here; replica B in the namespace, as its own process.
    let a = restart_app_shared(&db, Some(&broker.url()), "replica-a", Some("pvpart")).await;
    wait_connected(&a).await;
    let b_port = free_port();
    let b_url = format!("http://{}:{b_port}", ns.inside());
    ns.child = Some(
        Command::new("ip")
            .args(["netns", "exec", &ns.name])
            .arg(env!("CARGO_BIN_EXE_pvfleet"))
            .arg("serve")
            .env(
                "PVFLEET_DATABASE_URL",
                format!("postgres://postgres@{}:{port}/pvpart", ns.db_host()),
            )
            .env(
                "PVFLEET_MQTT_URL",
                format!("mqtt://{}:{mq_port}", ns.mq_host()),
            )
            .env("PVFLEET_MQTT_CLIENT_ID", "replica-b")
            .env("PVFLEET_MQTT_SHARED_GROUP", "pvpart")
            .env("PVFLEET_LISTEN", format!("0.0.0.0:{b_port}"))
            .env("PVFLEET_RATE_LIMIT_PER_IP", "0")
            .env("PVFLEET_LOG_LEVEL", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.path().join("replica-b.log")).unwrap())
            .spawn()
            .expect("replica B starts"),
    );
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(3))
        .build()
        .unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        let up = match http.get(format!("{b_url}/readyz")).send().await {
            Ok(r) => r
                .json::<serde_json::Value>()
                .await
                .ok()
                .is_some_and(|v| v["broker"] == "up"),
            Err(_) => false,
        };
        if up {
            break;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "replica B did not come up: {}",
            std::fs::read_to_string(dir.path().join("replica-b.log")).unwrap_or_default()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // The UAV: QoS 1 reports, PUBACKs counted.
    let mut opts = MqttOptions::new("uav-part", "127.0.0.1", broker.port);
    opts.set_keep_alive(Duration::from_secs(10));
    let (client, mut ev) = AsyncClient::new(opts, 1000);
    let pubacks = Arc::new(AtomicUsize::new(0));
    let acks = pubacks.clone();
    tokio::spawn(async move {
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::PubAck(_))) => {
                    acks.fetch_add(1, Ordering::SeqCst);
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    });
    const N: usize = 200;
    let sender = tokio::spawn(async move {
        for i in 0..N {
            let p = at((i % 40) as f64 * 1.5, (i / 40) as f64 * 3.0);
            let r = report(
                &format!("part-{i}"),
                "S1",
                "U1",
                vec![detection("d", "hotspot_single", 0.9, p.0, p.1)],
            );
            client
                .publish(
                    "pvfleet/v1/sites/S1/uavs/U1/reports",
                    QoS::AtLeastOnce,
                    false,
                    r.to_string(),
                )
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(40)).await;
        }
    });
    let reports = |s: &pvfleet::store::PgStore| {
        let pool = s.pool().clone();
        async move {
            sqlx::query_scalar::<_, i64>("SELECT count(*) FROM reports")
                .fetch_one(&pool)
                .await
                .unwrap()
        }
    };
    while reports(&store).await < 30 {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Cut B off from the database for 6 s, mid-stream.
    ns.set_db_link(false);
    let at_cut = reports(&store).await;
    // HTTP to B meanwhile: no 2xx while it cannot commit (503, or no answer in time); the
    // UAV goes to A instead, which stores it.
    let u2 = a.ingest_u2.clone();
    let p = at(0.0, 300.0);
    let body = report(
        "part-http",
        "S1",
        "U2",
        vec![detection("d", "hotspot_single", 0.9, p.0, p.1)],
    )
    .to_string();
    let r = http
        .post(format!("{b_url}/api/v1/reports"))
        .bearer_auth(&u2)
        .header("content-type", "application/json")
        .body(body.clone())
        .send()
        .await;
    let b_answer = match &r {
        Ok(r) => r.status().as_u16().to_string(),
        Err(_) => "no answer within 3 s".to_string(),
    };
    assert!(
        !matches!(r.map(|r| r.status().as_u16()), Ok(200 | 201)),
        "B acked without its database"
    );
    let (s, _) = a
        .post_report(&u2, &serde_json::from_str(&body).unwrap())
        .await;
    assert_eq!(s, 201);
    tokio::time::sleep(Duration::from_secs(6)).await;
    let during_cut = reports(&store).await - at_cut;
    ns.set_db_link(true);
    sender.await.unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(90);
    let stored = loop {
        let c = reports(&store).await;
        assert!(c <= N as i64 + 1, "{c} reports stored, more than sent");
        if c == N as i64 + 1 {
            break c;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "{c} of {} reports stored after the link came back",
            N + 1
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let observations: i64 = sqlx::query_scalar("SELECT count(*) FROM observations")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(observations, stored);
    crate::figures::Figures {
        fault: "replica B cut off from PostgreSQL (its veth link down 6 s, network namespace) while sharing the subscription with A",
        sent: N + 1,
        acked: pubacks.load(Ordering::SeqCst).min(N) + 1,
        stored: stored as usize,
        lost: N + 1 - stored as usize,
        doubled: (observations - stored) as usize,
        note: format!(
            "{at_cut} stored before the cut, {during_cut} during it (A's share); B held its share unacked and stored it after; HTTP to B during the cut: {b_answer}, the retry to A stored it"
        ),
    }
    .check_and_write("replica-partition");
    drop(ns);
    a.stop().await;
    store.pool().close().await;
    sh("pg_stop \"$PGDIR\"");
}
