//! The drone's durable outbox (`pvfleet_detector::outbox`) against the real service and a
//! real Mosquitto that keeps nothing on disk: the broker restarts mid-burst and loses what
//! it held, the UAV resends what is not confirmed by a receipt, and every report is stored
//! exactly once.

use crate::broker::Broker;
use crate::helpers::*;
use pvfleet_detector::outbox::{Outbox, OutboxLimits};
use pvfleet_detector::publish::{drain_mqtt, MqttTarget};
use std::time::Duration;

/// Reports in the outbox.
const N: usize = 300;

async fn stored_count(app: &TestApp) -> i64 {
    sqlx::query_scalar("SELECT count(*) FROM reports")
        .fetch_one(app.pool())
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_outbox_delivers_every_report_once_across_a_volatile_broker_restart() {
    let mut broker = Broker::start_volatile();
    let app = spawn_app_with(Some(&broker.url()), "svc-outbox", None).await;
    wait_connected(&app).await;
    let dir = tempfile::tempdir().unwrap();
    let mut outbox = Outbox::open(dir.path(), OutboxLimits::default()).unwrap();
    for i in 0..N {
        let p = at(3.0 * (i % 50) as f64, 3.0 * (i / 50) as f64);
        let r = report(
            &format!("ob-{i:03}"),
            "S1",
            "U1",
            vec![detection("d1", "hotspot_single", 0.9, p.0, p.1)],
        );
        outbox.push(r.to_string().as_bytes()).unwrap();
    }

    // The drone's MQTT publisher drains it; the broker restarts mid-drain and loses
    // whatever it still held.
    let target = MqttTarget::from_url(&broker.url(), "uav-outbox").unwrap();
    let drain = tokio::spawn(async move {
        let s = drain_mqtt(&mut outbox, &target, Duration::from_secs(90))
            .await
            .unwrap();
        (s, outbox)
    });
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while stored_count(&app).await < 20 {
        assert!(tokio::time::Instant::now() < deadline, "nothing arrives");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let at_restart = stored_count(&app).await;
    broker.restart();
    let (summary, outbox) = drain.await.unwrap();
    assert!(
        at_restart < N as i64,
        "the restart came too late to test anything"
    );
    assert_eq!((summary.stored, summary.left), (N, 0), "{summary:?}");
    assert!(summary.bytes_sent > 0);
    assert!(outbox.is_empty());
    let stored: Vec<String> =
        sqlx::query_scalar("SELECT report_id FROM reports WHERE site_id = 'S1' ORDER BY report_id")
            .fetch_all(app.pool())
            .await
            .unwrap();
    let want: Vec<String> = (0..N).map(|i| format!("ob-{i:03}")).collect();
    assert_eq!(stored, want, "every report stored, each once");
    assert!(Outbox::open(dir.path(), OutboxLimits::default())
        .unwrap()
        .is_empty());
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_report_the_service_refuses_over_mqtt_is_set_aside_and_the_rest_go_through() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-outbox-reject", None).await;
    wait_connected(&app).await;
    let dir = tempfile::tempdir().unwrap();
    let mut outbox = Outbox::open(dir.path(), OutboxLimits::default()).unwrap();
    for (i, conf) in [0.9, 2.0, 0.8].iter().enumerate() {
        let p = at(5.0 * i as f64, 0.0);
        let r = report(
            &format!("rj-{i}"),
            "S1",
            "U1",
            vec![detection("d1", "hotspot_single", *conf, p.0, p.1)],
        );
        outbox.push(r.to_string().as_bytes()).unwrap();
    }
    let target = MqttTarget::from_url(&broker.url(), "uav-reject").unwrap();
    let s = drain_mqtt(&mut outbox, &target, Duration::from_secs(30))
        .await
        .unwrap();
    assert_eq!((s.stored, s.rejected, s.left), (2, 1, 0), "{s:?}");
    let kept = std::fs::read_dir(dir.path().join("rejected"))
        .unwrap()
        .count();
    assert!(
        kept >= 1,
        "the refused report is kept with the service's answer"
    );
    assert_eq!(stored_count(&app).await, 2);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drone_publishes_over_tls_to_a_broker_with_a_private_ca() {
    let (broker, tls_port, ca) = Broker::start_with_tls();
    // The service reads the plain listener; the UAV publishes over TLS.
    let app = spawn_app_with(Some(&broker.url()), "svc-outbox-tls", None).await;
    wait_connected(&app).await;
    let dir = tempfile::tempdir().unwrap();
    let mut outbox = Outbox::open(dir.path(), OutboxLimits::default()).unwrap();
    for i in 0..5 {
        let p = at(4.0 * i as f64, 1.0);
        let r = report(
            &format!("tls-{i}"),
            "S1",
            "U1",
            vec![detection("d1", "hotspot_single", 0.9, p.0, p.1)],
        );
        outbox.push(r.to_string().as_bytes()).unwrap();
    }
    let url = format!("mqtts://127.0.0.1:{tls_port}");
    // Without the CA the broker's certificate is not trusted: nothing is sent, all waits.
    let untrusted = MqttTarget::from_url(&url, "uav-tls").unwrap();
    let s = drain_mqtt(&mut outbox, &untrusted, Duration::from_secs(2))
        .await
        .unwrap();
    assert_eq!((s.stored, s.left), (0, 5), "{s:?}");
    let trusted = untrusted.with_ca(ca).unwrap();
    let s = drain_mqtt(&mut outbox, &trusted, Duration::from_secs(30))
        .await
        .unwrap();
    assert_eq!((s.stored, s.left), (5, 0), "{s:?}");
    assert_eq!(stored_count(&app).await, 5);
    app.stop().await;
}
