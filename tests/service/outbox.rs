//! The drone's durable outbox (`pvfleet_detector::outbox`) against the real service and a
//! real Mosquitto: the broker restarts (with and without persistence) or is killed
//! mid-drain, the UAV resends what is not confirmed by a receipt, and every report is stored
//! exactly once; the outbox's own disk fills up and nothing it accepted is lost.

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

/// How the broker goes down mid-drain.
#[derive(Clone, Copy)]
enum BrokerFault {
    /// A broker that keeps nothing on disk, restarted: it loses every message it held.
    VolatileRestart,
    /// The production setting (persistence on), stopped with SIGTERM and started again.
    PersistentRestart,
    /// Persistence on, killed with SIGKILL: whatever it had not saved yet is gone.
    PersistentKill,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_outbox_delivers_every_report_once_across_a_volatile_broker_restart() {
    outbox_across(BrokerFault::VolatileRestart, "svc-outbox").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connected_service_rides_out_a_mosquitto_restart_and_every_report_lands_once() {
    outbox_across(BrokerFault::PersistentRestart, "svc-outbox-restart").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mosquitto_killed_mid_drain_loses_nothing_the_outbox_holds() {
    outbox_across(BrokerFault::PersistentKill, "svc-outbox-kill").await;
}

/// The drone's outbox drains N reports over MQTT to a connected service while the broker
/// goes down and comes back; the service reconnects, resubscribes, and every report is
/// stored exactly once.
async fn outbox_across(fault: BrokerFault, service: &str) {
    let mut broker = match fault {
        BrokerFault::VolatileRestart => Broker::start_volatile(),
        _ => Broker::start(),
    };
    let app = spawn_app_with(Some(&broker.url()), service, None).await;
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

    // The drone's MQTT publisher drains it; the broker goes down mid-drain.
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
    let at_fault = stored_count(&app).await;
    match fault {
        BrokerFault::PersistentKill => broker.kill_and_restart(),
        _ => broker.restart(),
    }
    let (summary, outbox) = drain.await.unwrap();
    assert!(
        at_fault < N as i64,
        "the fault came too late to test anything"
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
    wait_connected(&app).await;
    let observations = app.count("observations").await as usize;
    let (name, fault_text) = match fault {
        BrokerFault::VolatileRestart => (
            "broker-volatile",
            "Mosquitto without persistence restarted mid-drain (loses what it held)",
        ),
        BrokerFault::PersistentRestart => (
            "broker-restart",
            "Mosquitto (persistence on) restarted under the connected service",
        ),
        BrokerFault::PersistentKill => (
            "broker-kill",
            "Mosquitto (persistence on) killed with SIGKILL mid-drain",
        ),
    };
    crate::figures::Figures {
        fault: fault_text,
        sent: N,
        acked: summary.stored,
        stored: stored.len(),
        lost: N - stored.len(),
        doubled: observations - stored.len(),
        note: format!(
            "the onboard outbox (acked = receipt); {at_fault} stored before the fault, {} bytes sent with resends",
            summary.bytes_sent
        ),
    }
    .check_and_write(name);
    app.stop().await;
}

/// Unmounts on drop.
struct Mounted(std::path::PathBuf);

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_outbox_on_a_full_disk_refuses_new_reports_and_loses_none_it_accepted() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-outbox-full", None).await;
    wait_connected(&app).await;
    // A 256 KiB file system of its own, so that the disk really fills.
    let mnt = tempfile::tempdir().unwrap();
    let ok = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=256k", "tmpfs"])
        .arg(mnt.path())
        .status()
        .expect("mount runs");
    assert!(
        ok.success(),
        "mounting a 256 KiB tmpfs failed: this test needs root (scripts/test runs as root)"
    );
    let _unmount = Mounted(mnt.path().to_path_buf());
    let dir = mnt.path().join("outbox");
    let limits = OutboxLimits {
        max_reports: 1_000_000,
        max_bytes: u64::MAX,
    };
    let mut outbox = Outbox::open(&dir, limits).unwrap();
    // Reports of 20 detections (about 7 KB): the disk is full after a few dozen.
    let body = |i: usize| {
        let dets = (0..20)
            .map(|k| {
                let p = at(2.0 * k as f64, 3.0 * i as f64);
                detection(&format!("d{k}"), "hotspot_single", 0.9, p.0, p.1)
            })
            .collect();
        report(&format!("full-{i:03}"), "S1", "U1", dets).to_string()
    };
    let mut attempts = 0;
    let mut refusal = None;
    for i in 0..1000 {
        attempts += 1;
        if let Err(e) = outbox.push(body(i).as_bytes()) {
            refusal = Some(e.to_string());
            break;
        }
    }
    let refusal = refusal.expect("the disk filled up");
    assert!(refusal.contains("No space left"), "{refusal}");
    let accepted = outbox.len();
    assert!(accepted > 5, "only {accepted} reports fit");
    // Nothing half-written: whole reports only, and the refused push left no partial file.
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), accepted, "{names:?}");
    assert!(names.iter().all(|n| n.ends_with(".report")), "{names:?}");
    drop(outbox);
    let mut outbox = Outbox::open(&dir, limits).unwrap();
    assert_eq!(
        outbox.len(),
        accepted,
        "what was accepted survives a restart"
    );
    // The link drains it; every accepted report is stored once and its space freed.
    let target = MqttTarget::from_url(&broker.url(), "uav-outbox-full").unwrap();
    let s = drain_mqtt(&mut outbox, &target, Duration::from_secs(60))
        .await
        .unwrap();
    assert_eq!((s.stored, s.left), (accepted, 0), "{s:?}");
    assert_eq!(stored_count(&app).await, accepted as i64);
    // With the space back, the refused report goes in.
    outbox.push(body(accepted).as_bytes()).unwrap();
    let s = drain_mqtt(&mut outbox, &target, Duration::from_secs(30))
        .await
        .unwrap();
    assert_eq!(s.stored, 1);
    let stored = stored_count(&app).await as usize;
    let observations = app.count("observations").await as usize;
    crate::figures::Figures {
        fault: "the onboard outbox's disk full (a 256 KiB tmpfs)",
        sent: attempts + 1,
        acked: accepted + 1,
        stored,
        lost: accepted + 1 - stored,
        doubled: observations - 20 * stored,
        note: format!(
            "push {attempts} refused (\"No space left on device\"), nothing partial left; {accepted} accepted, drained, then the refused one accepted and stored"
        ),
    }
    .check_and_write("outbox-disk-full");
    drop(outbox);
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
