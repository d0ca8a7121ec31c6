//! MQTT ingest against a real Mosquitto: acks after commit, receipts, replays, rejections,
//! the persistent session, a killed service, and replicas on a shared subscription.

use crate::broker::Broker;
use crate::helpers::*;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::Value;
use std::time::Duration;
use tokio::sync::mpsc;

/// A UAV-side client: publishes reports, collects receipts.
struct Uav {
    client: AsyncClient,
    receipts: mpsc::UnboundedReceiver<Value>,
}

async fn uav(broker: &Broker, id: &str, site: &str, uav: &str) -> Uav {
    let mut opts = MqttOptions::new(id, "127.0.0.1", broker.port);
    opts.set_keep_alive(Duration::from_secs(10));
    opts.set_max_packet_size(2 << 20, 2 << 20);
    let (client, mut ev) = AsyncClient::new(opts, 1000);
    let (tx, rx) = mpsc::unbounded_channel();
    client
        .subscribe(pvfleet::mqtt::receipt_topic(site, uav), QoS::AtLeastOnce)
        .await
        .unwrap();
    let (sub_tx, mut sub_rx) = mpsc::unbounded_channel::<()>();
    tokio::spawn(async move {
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let _ = tx.send(serde_json::from_slice(&p.payload).unwrap_or(Value::Null));
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => {
                    let _ = sub_tx.send(());
                }
                Ok(_) => {}
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    });
    tokio::time::timeout(Duration::from_secs(5), sub_rx.recv())
        .await
        .expect("subscribed");
    Uav {
        client,
        receipts: rx,
    }
}

impl Uav {
    async fn publish(&self, site: &str, uav: &str, body: &Value) {
        self.client
            .publish(
                format!("pvfleet/v1/sites/{site}/uavs/{uav}/reports"),
                QoS::AtLeastOnce,
                false,
                body.to_string(),
            )
            .await
            .unwrap();
    }

    async fn receipt(&mut self) -> Value {
        tokio::time::timeout(Duration::from_secs(20), self.receipts.recv())
            .await
            .expect("a receipt within 20 s")
            .unwrap()
    }
}

async fn wait_for_count(app: &TestApp, table: &str, n: i64) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        let c = app.count(table).await;
        if c >= n {
            assert_eq!(c, n, "{table} holds more rows than expected");
            return;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "{table}: {c} of {n} rows after 30 s"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn a_report_over_mqtt_is_stored_once_and_receipted() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-a", None).await;
    let mut u = uav(&broker, "uav-u1", "S1", "U1").await;
    wait_connected(&app).await;
    u.publish("S1", "U1", &u1_report("m-1", 0.0)).await;
    let r = u.receipt().await;
    assert_eq!(r["status"], "stored", "{r}");
    assert_eq!(r["report_id"], "m-1");
    // The outbox can also ask over HTTPS.
    let s = app
        .http
        .get(app.url("/api/v1/reports/m-1"))
        .bearer_auth(&app.ingest_u1)
        .send()
        .await
        .unwrap();
    assert_eq!(s.status(), 200);
    // A resend is harmless.
    u.publish("S1", "U1", &u1_report("m-1", 0.0)).await;
    assert_eq!(u.receipt().await["status"], "duplicate");
    assert_eq!(app.count("reports").await, 1);
    assert_eq!(app.count("observations").await, 1);
    let transport: String = sqlx::query_scalar("SELECT transport FROM reports")
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(transport, "mqtt");
    app.stop().await;
}

#[tokio::test]
async fn invalid_and_mismatched_messages_are_kept_acked_and_receipted_rejected() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-b", None).await;
    let mut u = uav(&broker, "uav-u1b", "S1", "U1").await;
    wait_connected(&app).await;
    let mut bad = u1_report("m-bad", 0.0);
    bad["detections"][0]["conf"] = serde_json::json!(3.0);
    u.publish("S1", "U1", &bad).await;
    let r = u.receipt().await;
    assert_eq!(r["status"], "rejected");
    assert!(
        r["reason"].as_str().unwrap().contains("/detections/0/conf"),
        "{r}"
    );
    // The topic says U1, the payload says U2.
    let mut other = u1_report("m-x", 0.0);
    other["uav"] = serde_json::json!("U2");
    u.publish("S1", "U1", &other).await;
    assert_eq!(u.receipt().await["status"], "rejected");
    // Not JSON at all.
    u.client
        .publish(
            "pvfleet/v1/sites/S1/uavs/U1/reports",
            QoS::AtLeastOnce,
            false,
            "garbage",
        )
        .await
        .unwrap();
    assert_eq!(u.receipt().await["status"], "rejected");
    assert_eq!(app.count("rejected_reports").await, 3);
    assert_eq!(app.count("reports").await, 0);
    // They were acked: a new session of the service gets none of them again.
    let db = app.database_url.clone();
    app.stop().await;
    let again = restart_app(&db, Some(&broker.url()), "svc-b").await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(again.count("rejected_reports").await, 3);
    again.stop().await;
}

/// One rejection policy: the same refusals over HTTP and over MQTT keep the same rows in
/// `rejected_reports` (reason and problems) and count under the same metric reasons.
#[tokio::test]
async fn both_transports_reject_the_same_reports_the_same_way() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-rej", None).await;
    let mut u = uav(&broker, "uav-rej", "S1", "U1").await;
    wait_connected(&app).await;
    let refusals = |tag: &str| {
        let mut invalid = u1_report(&format!("{tag}-bad"), 0.0);
        invalid["detections"][0]["conf"] = serde_json::json!(3.0);
        let mut forbidden = u1_report(&format!("{tag}-other"), 1.0);
        forbidden["uav"] = serde_json::json!("U2");
        let first = u1_report(&format!("{tag}-dup"), 2.0);
        let mut conflicting = first.clone();
        conflicting["detections"][0]["conf"] = serde_json::json!(0.5);
        (invalid, forbidden, first, conflicting)
    };
    let (invalid, forbidden, first, conflicting) = refusals("h");
    assert_eq!(app.post_report(&app.ingest_u1, &invalid).await.0, 422);
    assert_eq!(app.post_report(&app.ingest_u1, &forbidden).await.0, 403);
    assert_eq!(app.post_report(&app.ingest_u1, &first).await.0, 201);
    assert_eq!(app.post_report(&app.ingest_u1, &conflicting).await.0, 409);
    let (invalid, forbidden, first, conflicting) = refusals("m");
    for (body, status) in [
        (&invalid, "rejected"),
        (&forbidden, "rejected"),
        (&first, "stored"),
        (&conflicting, "rejected"),
    ] {
        u.publish("S1", "U1", body).await;
        assert_eq!(u.receipt().await["status"], status, "{body}");
    }
    let pool = app.pool().clone();
    let kept = |transport: &'static str| {
        let pool = pool.clone();
        async move {
            sqlx::query_as::<_, (String, String, Value)>(
            "SELECT reason, site_id, problems FROM rejected_reports WHERE transport = $1 ORDER BY rejected_id",
        )
        .bind(transport)
        .fetch_all(&pool)
        .await
        .unwrap()
        .into_iter()
        // The problems name report ids, which differ by transport here.
        .map(|(reason, site, problems)| {
            let text = problems.to_string().replace("h-", "").replace("m-", "");
            (reason, site, text)
        })
        .collect::<Vec<_>>()
        }
    };
    let http = kept("http").await;
    assert_eq!(http.len(), 3, "{http:?}");
    assert_eq!(
        http.iter().map(|r| r.0.as_str()).collect::<Vec<_>>()[1..],
        ["forbidden", "conflict"]
    );
    assert_eq!(kept("mqtt").await, http);
    let metrics = app.metrics().await;
    for reason in ["forbidden", "conflict"] {
        for transport in ["http", "mqtt"] {
            let line = format!(
                "pvfleet_reports_rejected_total{{transport=\"{transport}\",reason=\"{reason}\"}} 1"
            );
            assert!(metrics.contains(&line), "{line} not in\n{metrics}");
        }
    }
    app.stop().await;
}

#[tokio::test]
async fn reports_sent_while_the_service_is_down_arrive_when_it_is_back() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-c", None).await;
    wait_connected(&app).await;
    let db = app.database_url.clone();
    app.stop().await;
    let u = uav(&broker, "uav-u1c", "S1", "U1").await;
    for i in 0..5 {
        u.publish("S1", "U1", &u1_report(&format!("down-{i}"), i as f64 * 3.0))
            .await;
    }
    // The broker keeps them for the persistent session, across its own restart too.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut broker = broker;
    broker.restart();
    let app = restart_app(&db, Some(&broker.url()), "svc-c").await;
    wait_for_count(&app, "reports", 5).await;
    let mut u = uav(&broker, "uav-u1c2", "S1", "U1").await;
    u.publish("S1", "U1", &u1_report("after", 100.0)).await;
    assert_eq!(u.receipt().await["status"], "stored");
    app.stop().await;
}

#[tokio::test]
async fn replicas_on_a_shared_subscription_store_each_report_once() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-d1", Some("pvfleet")).await;
    let second = restart_app_shared(
        &app.database_url,
        Some(&broker.url()),
        "svc-d2",
        Some("pvfleet"),
    )
    .await;
    wait_connected(&app).await;
    wait_connected(&second).await;
    let u = uav(&broker, "uav-u1d", "S1", "U1").await;
    for i in 0..40 {
        u.publish(
            "S1",
            "U1",
            &u1_report(&format!("s-{i}"), (i % 10) as f64 * 0.7),
        )
        .await;
    }
    wait_for_count(&app, "reports", 40).await;
    assert_eq!(app.count("observations").await, 40);
    // Both replicas did work: the broker split the subscription between them.
    for a in [&app, &second] {
        let m = a.metrics().await;
        let line = m
            .lines()
            .find(|l| l.starts_with("pvfleet_reports_accepted_total{transport=\"mqtt\"}"));
        let n: u64 = line
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        assert!(
            n > 0 && n < 40,
            "each replica takes a share, this one took {n}"
        );
    }
    second.stop().await;
    app.stop().await;
}

/// A backlog of reports for one site shares transactions (the worker runs many messages at
/// once, group commit), and each is still acked, and receipted, in the order published.
#[tokio::test]
async fn a_backlog_shares_transactions_and_is_receipted_in_order() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-backlog", None).await;
    let mut u = uav(&broker, "uav-backlog", "S1", "U1").await;
    wait_connected(&app).await;
    let ids: Vec<String> = (0..20).map(|i| format!("b-{i}")).collect();
    let blocker = hold_site(&app).await;
    let publish = async {
        for (i, id) in ids.iter().enumerate() {
            u.publish("S1", "U1", &u1_report(id, 3.0 * i as f64)).await;
        }
    };
    tokio::join!(publish, release_when_waiting(&app, blocker, 20.0));
    let mut receipted = Vec::new();
    for _ in 0..20 {
        let r = u.receipt().await;
        assert_eq!(r["status"], "stored", "{r}");
        receipted.push(r["report_id"].as_str().unwrap().to_string());
    }
    assert_eq!(receipted, ids);
    let page = app.metrics().await;
    assert!(
        metric(&page, "pvfleet_ingest_group_reports_count") <= 2.0,
        "{page}"
    );
    assert_eq!(metric(&page, "pvfleet_ingest_group_reports_sum"), 20.0);
    assert_eq!(app.count("observations").await, 20);
    app.stop().await;
}
