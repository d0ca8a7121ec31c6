//! The drone's durable outbox (`pvfleet_detector::outbox`) against the real service and a
//! real Mosquitto that keeps nothing on disk: the broker restarts mid-burst and loses what
//! it held, the UAV resends what is not confirmed by a receipt, and every report is stored
//! exactly once.

use crate::broker::Broker;
use crate::helpers::*;
use pvfleet_detector::outbox::{Outbox, OutboxLimits};
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::Value;
use std::time::Duration;

#[tokio::test]
async fn an_outbox_delivers_every_report_once_across_a_volatile_broker_restart() {
    let mut broker = Broker::start_volatile();
    let app = spawn_app_with(Some(&broker.url()), "svc-outbox", None).await;
    wait_connected(&app).await;
    let dir = tempfile::tempdir().unwrap();
    let mut outbox = Outbox::open(dir.path(), OutboxLimits::default()).unwrap();
    for i in 0..20 {
        let p = at(3.0 * i as f64, 0.0);
        let r = report(
            &format!("ob-{i:02}"),
            "S1",
            "U1",
            vec![detection("d1", "hotspot_single", 0.9, p.0, p.1)],
        );
        outbox.push(r.to_string().as_bytes()).unwrap();
    }

    let mut opts = MqttOptions::new("uav-outbox", "127.0.0.1", broker.port);
    opts.set_keep_alive(Duration::from_secs(5));
    let (client, mut ev) = AsyncClient::new(opts, 100);
    let (tx, mut receipts) = tokio::sync::mpsc::unbounded_channel::<Value>();
    let (conn_tx, mut connected) = tokio::sync::mpsc::unbounded_channel::<()>();
    let sub = client.clone();
    tokio::spawn(async move {
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    // (Re)subscribe on every connection: the volatile broker forgot us.
                    let _ = sub
                        .subscribe(pvfleet::mqtt::receipt_topic("S1", "U1"), QoS::AtLeastOnce)
                        .await;
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => {
                    let _ = conn_tx.send(());
                }
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let _ = tx.send(serde_json::from_slice(&p.payload).unwrap_or(Value::Null));
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    });
    let topic = "pvfleet/v1/sites/S1/uavs/U1/reports";
    tokio::time::timeout(Duration::from_secs(10), connected.recv())
        .await
        .expect("subscribed");
    // Send the first half, then the broker restarts and loses whatever it still held.
    for p in outbox.pending().unwrap().into_iter().take(10) {
        client
            .publish(topic, QoS::AtLeastOnce, false, p.body)
            .await
            .unwrap();
    }
    broker.restart();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    let mut resends = 0;
    while !outbox.is_empty() {
        assert!(
            tokio::time::Instant::now() < deadline,
            "{} reports never confirmed",
            outbox.len()
        );
        // The outbox's rule: resend everything not yet confirmed, oldest first.
        if tokio::time::timeout(Duration::from_secs(10), connected.recv())
            .await
            .is_ok()
        {
            while connected.try_recv().is_ok() {}
        }
        for p in outbox.pending().unwrap() {
            let _ = client.publish(topic, QoS::AtLeastOnce, false, p.body).await;
            resends += 1;
        }
        let until = tokio::time::Instant::now() + Duration::from_secs(3);
        while let Ok(Some(r)) = tokio::time::timeout_at(until, receipts.recv()).await {
            if matches!(r["status"].as_str(), Some("stored" | "duplicate")) {
                outbox.confirm(r["report_id"].as_str().unwrap()).unwrap();
            }
            if outbox.is_empty() {
                break;
            }
        }
    }
    assert!(resends >= 10, "the unconfirmed reports were sent again");
    let stored: Vec<String> =
        sqlx::query_scalar("SELECT report_id FROM reports WHERE site_id = 'S1' ORDER BY report_id")
            .fetch_all(app.pool())
            .await
            .unwrap();
    let want: Vec<String> = (0..20).map(|i| format!("ob-{i:02}")).collect();
    assert_eq!(stored, want, "every report stored, each once");
    assert!(Outbox::open(dir.path(), OutboxLimits::default())
        .unwrap()
        .is_empty());
    app.stop().await;
}
