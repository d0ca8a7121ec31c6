//! The production Mosquitto setup of `deploy/` against the real broker: with its password
//! file and `deploy/mosquitto.acl`, the service (user `pvfleet-service`) ingests and
//! receipts, and each UAV (user = its UAV id) can publish only its own reports and read only
//! its own receipts.

use crate::broker::Broker;
use crate::helpers::*;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::Value;
use std::time::Duration;
use tokio::sync::mpsc;

/// A UAV logged in as `user`, subscribed to the receipts topic of `receipts_of`.
async fn uav(
    broker: &Broker,
    user: &str,
    receipts_of: &str,
) -> (AsyncClient, mpsc::UnboundedReceiver<Value>) {
    let mut opts = MqttOptions::new(
        format!("acl-{user}-{receipts_of}"),
        "127.0.0.1",
        broker.port,
    );
    opts.set_credentials(user, format!("pw-{user}"));
    opts.set_keep_alive(Duration::from_secs(10));
    let (client, mut ev) = AsyncClient::new(opts, 100);
    let (tx, rx) = mpsc::unbounded_channel();
    let (sub_tx, mut sub_rx) = mpsc::unbounded_channel::<Vec<rumqttc::SubscribeReasonCode>>();
    client
        .subscribe(
            pvfleet::mqtt::receipt_topic("S1", receipts_of),
            QoS::AtLeastOnce,
        )
        .await
        .unwrap();
    tokio::spawn(async move {
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let _ = tx.send(serde_json::from_slice(&p.payload).unwrap_or(Value::Null));
                }
                Ok(Event::Incoming(Packet::SubAck(a))) => {
                    let _ = sub_tx.send(a.return_codes);
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    });
    tokio::time::timeout(Duration::from_secs(5), sub_rx.recv())
        .await
        .expect("the broker answered the subscription");
    (client, rx)
}

fn one(report_id: &str, uav_id: &str, east: f64) -> Value {
    let p = at(east, 0.0);
    report(
        report_id,
        "S1",
        uav_id,
        vec![detection("d1", "hotspot_single", 0.9, p.0, p.1)],
    )
}

async fn publish(c: &AsyncClient, uav_topic: &str, body: &Value) {
    c.publish(
        format!("pvfleet/v1/sites/S1/uavs/{uav_topic}/reports"),
        QoS::AtLeastOnce,
        false,
        body.to_string(),
    )
    .await
    .unwrap();
}

#[tokio::test]
async fn the_deploy_acl_confines_each_uav_to_its_own_topics() {
    let broker = Broker::start_with_acl(&[
        ("pvfleet-service", "pw-pvfleet-service"),
        ("U1", "pw-U1"),
        ("U2", "pw-U2"),
    ]);
    let url = format!(
        "mqtt://pvfleet-service:pw-pvfleet-service@127.0.0.1:{}",
        broker.port
    );
    let app = spawn_app_with(Some(&url), "svc-acl", None).await;
    wait_connected(&app).await;
    let (u1, mut u1_receipts) = uav(&broker, "U1", "U1").await;
    // U1 also tries to read U2's receipts: the ACL lets the subscription through but
    // delivers nothing on it.
    let (_spy, mut spy_receipts) = uav(&broker, "U1", "U2").await;
    let (u2, mut u2_receipts) = uav(&broker, "U2", "U2").await;

    publish(&u1, "U1", &one("r-own", "U1", 0.0)).await;
    let r = tokio::time::timeout(Duration::from_secs(20), u1_receipts.recv())
        .await
        .expect("U1 gets its receipt")
        .unwrap();
    assert_eq!(
        (r["report_id"].as_str(), r["status"].as_str()),
        (Some("r-own"), Some("stored"))
    );

    // U1 posing as U2 on U2's topic: the broker drops it (no receipt, nothing stored).
    publish(&u1, "U2", &one("r-forged", "U2", 10.0)).await;
    // U2's own report goes through, and only U2 hears of it.
    publish(&u2, "U2", &one("r-u2", "U2", 20.0)).await;
    let r = tokio::time::timeout(Duration::from_secs(20), u2_receipts.recv())
        .await
        .expect("U2 gets its receipt")
        .unwrap();
    assert_eq!(r["report_id"], "r-u2");
    tokio::time::sleep(Duration::from_millis(800)).await;
    let ids: Vec<String> = sqlx::query_scalar("SELECT report_id FROM reports ORDER BY report_id")
        .fetch_all(app.pool())
        .await
        .unwrap();
    assert_eq!(
        ids,
        ["r-own", "r-u2"],
        "the forged report never reached the service"
    );
    assert_eq!(app.count("rejected_reports").await, 0);
    assert!(
        spy_receipts.try_recv().is_err(),
        "U1 read none of U2's receipts"
    );
    assert!(
        u2_receipts.try_recv().is_err(),
        "U2 got only its own receipt"
    );
    app.stop().await;
}

/// Kills the broker it holds when dropped.
struct Running(std::process::Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The shipped `deploy/mosquitto.conf`, verbatim but for its paths and port: TLS only, with
/// certificates from `deploy/make-certs.sh`; the service reads it over mqtts:// as the compose
/// file configures it, and a UAV publishes over TLS with its password.
#[tokio::test]
async fn the_deploy_broker_speaks_tls_only_with_the_certificates_the_script_makes() {
    let certs = tempfile::tempdir().unwrap();
    crate::tls::make_certs(certs.path(), &[]);
    let dir = tempfile::tempdir().unwrap();
    let passwd = dir.path().join("passwd");
    std::fs::write(&passwd, "").unwrap();
    for (u, p) in [("pvfleet-service", "pw-svc"), ("U1", "pw-U1")] {
        let ok = std::process::Command::new("mosquitto_passwd")
            .arg("-b")
            .arg(&passwd)
            .args([u, p])
            .status()
            .expect("mosquitto_passwd runs");
        assert!(ok.success());
    }
    std::fs::create_dir_all(dir.path().join("data")).unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let port = crate::broker::free_port();
    let mut conf = std::fs::read_to_string(root.join("deploy/mosquitto.conf")).unwrap();
    for (from, to) in [
        (
            "listener 8883".to_string(),
            format!("listener {port} 127.0.0.1"),
        ),
        (
            "/mosquitto/certs/".into(),
            format!("{}/", certs.path().display()),
        ),
        (
            "/mosquitto/config/passwd".into(),
            passwd.display().to_string(),
        ),
        (
            "/mosquitto/config/mosquitto.acl".into(),
            root.join("deploy/mosquitto.acl").display().to_string(),
        ),
        (
            "/mosquitto/data/".into(),
            format!("{}/", dir.path().join("data").display()),
        ),
    ] {
        assert!(conf.contains(&from), "deploy/mosquitto.conf lost {from:?}");
        conf = conf.replace(&from, &to);
    }
    conf.push_str("user root\n");
    let conf_file = dir.path().join("mosquitto.conf");
    std::fs::write(&conf_file, conf).unwrap();
    let _broker = Running(
        std::process::Command::new(std::env::var("PVTEST_MOSQUITTO").unwrap())
            .arg("-c")
            .arg(&conf_file)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("mosquitto starts"),
    );
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            std::time::Instant::now() < deadline,
            "no TLS listener on {port}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let ca = certs.path().join("ca.pem");
    let mut m = pvfleet::mqtt::MqttSettings::from_url(
        &format!("mqtts://pvfleet-service:pw-svc@127.0.0.1:{port}"),
        "svc-deploy-tls".into(),
        Some("pvfleet".into()),
    )
    .unwrap();
    m.tls = Some(pvfleet::tls::MqttTls::load(Some(&ca), None, None).unwrap());
    let app = spawn_app_tuned(Backend::Postgis, move |c| c.mqtt = Some(m)).await;
    wait_connected(&app).await;
    let outbox_dir = tempfile::tempdir().unwrap();
    let mut outbox = pvfleet_detector::outbox::Outbox::open(
        outbox_dir.path(),
        pvfleet_detector::outbox::OutboxLimits::default(),
    )
    .unwrap();
    outbox
        .push(one("r-tls", "U1", 0.0).to_string().as_bytes())
        .unwrap();
    let target = pvfleet_detector::publish::MqttTarget::from_url(
        &format!("mqtts://U1:pw-U1@127.0.0.1:{port}"),
        "uav-U1-tls",
    )
    .unwrap()
    .with_ca(std::fs::read(&ca).unwrap())
    .unwrap();
    let s = pvfleet_detector::publish::drain_mqtt(&mut outbox, &target, Duration::from_secs(30))
        .await
        .unwrap();
    assert_eq!((s.stored, s.left), (1, 0), "{s:?}");
    assert_eq!(app.count("reports").await, 1);
    app.stop().await;
}
