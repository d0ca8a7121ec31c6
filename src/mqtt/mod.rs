//! MQTT ingest: `pvfleet/v1/sites/{site_id}/uavs/{uav_id}/reports`, QoS 1, manual acks.
//!
//! One task owns the rumqttc event loop (polling it is what keeps the connection alive) and
//! hands each PUBLISH to one worker over a bounded channel; the broker's in-flight window
//! bounds what is queued. The worker runs every message through the same
//! [`crate::ingest::accept_report`] as HTTP, up to [`MESSAGES_IN_FLIGHT`] at once (a site's
//! waiting reports share a transaction), and acks each **only after its commit**, in
//! arrival order (as MQTT 3.1.1 requires). The session is persistent
//! (`clean_session = false`), so what UAVs publish while the service is down is delivered
//! when it is back, and an unacked message is delivered again after a crash.
//!
//! - invalid payload, topic/payload mismatch, conflicting replay: stored in
//!   `rejected_reports`, acked (it will never become valid), receipt `rejected`;
//! - database failure: not acked; retried with backoff until it commits or the service
//!   stops (then the broker redelivers it);
//! - broker loss: reconnect with backoff; the session resumes.
//!
//! After each commit or rejection a receipt `{"report_id", "status", "reason"?}` goes to
//! `pvfleet/v1/sites/{site_id}/uavs/{uav_id}/receipts` (QoS 1).

use crate::auth::{Principal, Role};
pub use crate::config::MqttSettings;
use crate::ingest::{accept_report, IngestError, Transport};
use crate::state::AppState;
use crate::store::Store;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, Publish, QoS};
use serde_json::{json, Value};
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// The subscription filter, shared when a group is configured.
pub fn reports_filter(shared_group: Option<&str>) -> String {
    let base = pvfleet_core::topic::REPORTS_FILTER;
    match shared_group {
        Some(g) => format!("$share/{g}/{base}"),
        None => base.to_string(),
    }
}

pub use pvfleet_core::topic::{
    parse_reports_topic as parse_topic, receipts_topic as receipt_topic,
};

/// The largest MQTT packet the service reads. A broker in front of it must carry less:
/// `max_packet_size 66060288` (63 MiB) in `deploy/mosquitto.conf`, and the embedded
/// broker's payload limit.
pub const MQTT_MAX_PACKET_BYTES: usize = 64 * 1024 * 1024;

/// Starts the event-loop task and the worker; both end when `stop` turns true.
pub fn spawn(
    state: AppState,
    settings: MqttSettings,
    stop: watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    let mut opts = MqttOptions::new(
        settings.client_id.clone(),
        settings.host.clone(),
        settings.port,
    );
    opts.set_keep_alive(Duration::from_secs(15));
    opts.set_clean_session(false);
    opts.set_manual_acks(true);
    // A message larger than the client reads breaks the connection before it can be
    // acked, and the broker delivers it again after every reconnect: one oversized report
    // would stop ingest. So the service reads anything the broker may carry (deploy's
    // `max_packet_size`, the embedded broker's limit) and refuses it with a receipt.
    let read_limit = MQTT_MAX_PACKET_BYTES.max(state.config.limits.max_body_bytes + 64 * 1024);
    opts.set_max_packet_size(read_limit, read_limit);
    if let Some((u, p)) = &settings.credentials {
        opts.set_credentials(u.clone(), p.clone());
    }
    if let Some(tls) = &settings.tls {
        opts.set_transport(tls.transport());
    }
    let (client, mut eventloop) = AsyncClient::new(opts, 64);
    let (tx, rx) = mpsc::channel::<Publish>(1024);
    let filter = reports_filter(settings.shared_group.as_deref());
    let worker = tokio::spawn(worker(state.clone(), client.clone(), rx, stop.clone()));
    tokio::spawn(async move {
        let mut backoff = Duration::from_millis(200);
        let mut stop_loop = stop.clone();
        loop {
            let event = tokio::select! {
                e = eventloop.poll() => e,
                _ = stop_loop.wait_for(|s| *s) => break,
            };
            match event {
                Ok(Event::Incoming(Packet::ConnAck(ack))) => {
                    backoff = Duration::from_millis(200);
                    state.metrics.mqtt_connected.set(1);
                    tracing::info!(session_present = ack.session_present, %filter, "connected to the MQTT broker");
                    // Not `try_subscribe`: after a broker restart the request queue can be
                    // full of acks and receipts, and a failed try left the service
                    // unsubscribed until the next reconnect (found by the outbox test).
                    // The subscribe waits for room while this loop keeps draining it.
                    let (c, f) = (client.clone(), filter.clone());
                    tokio::spawn(async move {
                        if let Err(e) = c.subscribe(f, QoS::AtLeastOnce).await {
                            tracing::error!(error = %e, "could not subscribe");
                        }
                    });
                }
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    if tx.send(p).await.is_err() {
                        break;
                    }
                }
                Ok(_) => {}
                Err(rumqttc::ConnectionError::Tls(e)) => {
                    // Not a passing fault: the broker's certificate is not trusted (wrong CA,
                    // expired, another host name) or the broker refused ours. Said loudly;
                    // still retried, a renewed certificate on the broker fixes it.
                    state.metrics.mqtt_connected.set(0);
                    tracing::error!(error = %e, retry_in = ?backoff, "TLS to the MQTT broker failed: check mqtt_ca_file and the broker's certificate");
                    tokio::select! {
                        _ = tokio::time::sleep(backoff) => {}
                        _ = stop_loop.wait_for(|s| *s) => break,
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(30));
                }
                Err(e) => {
                    state.metrics.mqtt_connected.set(0);
                    tracing::warn!(error = %e, retry_in = ?backoff, "MQTT connection lost");
                    tokio::select! {
                        _ = tokio::time::sleep(backoff) => {}
                        _ = stop_loop.wait_for(|s| *s) => break,
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(30));
                }
            }
        }
        drop(tx);
        // Let the worker finish (and ack) the message it holds before the connection goes.
        let _ = worker.await;
        let _ = client.try_disconnect();
        let _ = tokio::time::timeout(Duration::from_secs(2), async {
            while let Ok(e) = eventloop.poll().await {
                if matches!(e, Event::Outgoing(rumqttc::Outgoing::Disconnect)) {
                    break;
                }
            }
        })
        .await;
        state.metrics.mqtt_connected.set(0);
    })
}

/// Messages consolidating at once: reports for one site that wait together are
/// consolidated in one transaction (group commit, [`crate::ingest::queue`]), so a backlog
/// drains many reports a commit; acks still go out in arrival order.
const MESSAGES_IN_FLIGHT: usize = 32;

/// What became of one message, acked in arrival order.
enum Done {
    /// Stored or refused for good: ack, then send the receipt (site, UAV, body) if any.
    Ack(Option<(String, String, Value)>),
    /// The service is stopping with the message not stored: left unacked, so the broker
    /// delivers it again.
    Unacked,
}

async fn worker(
    state: AppState,
    client: AsyncClient,
    mut rx: mpsc::Receiver<Publish>,
    stop: watch::Receiver<bool>,
) {
    // Each message is processed by a task of its own; this channel holds them in arrival
    // order (and bounds how many run) for the task that acks.
    let (order_tx, mut order_rx) =
        mpsc::channel::<(Publish, tokio::task::JoinHandle<Done>)>(MESSAGES_IN_FLIGHT);
    let acker_client = client.clone();
    let acker = tokio::spawn(async move {
        while let Some((p, task)) = order_rx.recv().await {
            match task.await {
                Ok(Done::Ack(receipt_to)) => {
                    ack(&acker_client, &p).await;
                    if let Some((site, uav, body)) = receipt_to {
                        receipt(&acker_client, &site, &uav, body).await;
                    }
                }
                Ok(Done::Unacked) => break,
                Err(e) => {
                    // Left unacked: the broker delivers it again after a reconnect.
                    tracing::error!(error = %e, topic = %p.topic, "processing an MQTT message failed");
                }
            }
        }
    });
    while let Some(p) = rx.recv().await {
        if *stop.borrow() {
            // Not acked: the broker delivers it again to the next session.
            break;
        }
        let (state, stop) = (state.clone(), stop.clone());
        let message = p.clone();
        let task = tokio::spawn(async move { handle(&state, &message, &stop).await });
        if order_tx.send((p, task)).await.is_err() {
            break;
        }
    }
    // Let the messages in flight finish (and be acked) before the connection goes.
    drop(order_tx);
    let _ = acker.await;
}

/// Processes one message (stores or refuses it), without acking it.
async fn handle(state: &AppState, p: &Publish, stop: &watch::Receiver<bool>) -> Done {
    let topic = p.topic.clone();
    let Some((site, uav)) = parse_topic(&topic) else {
        reject_topic(state, p, "wrong_topic", "not a pvfleet reports topic").await;
        return Done::Ack(None);
    };
    let principal = Principal {
        token_id: format!("mqtt:{uav}"),
        role: Role::Ingest,
        uav_id: Some(uav.clone()),
        site_ids: vec![site.clone()],
    };
    let mut backoff = Duration::from_millis(200);
    loop {
        match accept_report(state, &principal, &p.payload, Transport::Mqtt).await {
            Ok(accepted) => {
                let body = json!({"report_id": accepted.result.report_id, "status": accepted.result.status});
                return Done::Ack(Some((site, uav, body)));
            }
            Err(IngestError::Store(e)) => {
                tracing::warn!(error = %e, %topic, retry_in = ?backoff, "could not store an MQTT report; not acked, retrying");
                let mut s = stop.clone();
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = s.wait_for(|v| *v) => return Done::Unacked,
                }
                backoff = (backoff * 2).min(Duration::from_secs(10));
            }
            Err(e) => {
                // accept_report kept the refused report, as for HTTP.
                tracing::info!(%topic, reason = e.reason(), "MQTT report rejected: {e}");
                let report_id = serde_json::from_slice::<Value>(&p.payload)
                    .ok()
                    .and_then(|v| v.get("report_id").cloned());
                let body =
                    json!({"report_id": report_id, "status": "rejected", "reason": e.to_string()});
                return Done::Ack(Some((site, uav, body)));
            }
        }
    }
}

/// Keeps a message on a topic that names no site and UAV (no receipt can go back); the
/// caller acks it.
async fn reject_topic(state: &AppState, p: &Publish, reason: &str, why: &str) {
    let problems = json!([{"pointer": "", "message": why}]);
    if let Err(e) = state
        .store
        .insert_rejected(None, None, "mqtt", &p.payload, reason, &problems)
        .await
    {
        tracing::warn!(error = %e, "could not keep a rejected MQTT message");
    }
    state.metrics.rejected("mqtt", reason);
}

async fn ack(client: &AsyncClient, p: &Publish) {
    if let Err(e) = client.ack(p).await {
        tracing::warn!(error = %e, "could not ack; the broker will deliver the message again");
    }
}

async fn receipt(client: &AsyncClient, site: &str, uav: &str, body: Value) {
    if let Err(e) = client
        .publish(
            receipt_topic(site, uav),
            QoS::AtLeastOnce,
            false,
            body.to_string(),
        )
        .await
    {
        tracing::warn!(error = %e, "could not publish a receipt");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_parse_and_mismatch() {
        assert_eq!(
            parse_topic("pvfleet/v1/sites/PV-8/uavs/M300 RTK/reports"),
            Some(("PV-8".into(), "M300 RTK".into()))
        );
        assert_eq!(parse_topic("pvfleet/v1/sites/PV-8/uavs/U/receipts"), None);
        assert_eq!(parse_topic("pvfleet/v1/sites//uavs/U/reports"), None);
        assert_eq!(
            reports_filter(Some("g")),
            "$share/g/pvfleet/v1/sites/+/uavs/+/reports"
        );
    }

    #[test]
    fn urls_parse() {
        let s = MqttSettings::from_url("mqtt://u:p@broker:1884", "c".into(), None).unwrap();
        assert_eq!((s.host.as_str(), s.port), ("broker", 1884));
        assert_eq!(s.credentials, Some(("u".into(), "p".into())));
        assert_eq!(
            MqttSettings::from_url("mqtt://h", "c".into(), None)
                .unwrap()
                .port,
            1883
        );
        let tls = MqttSettings::from_url("mqtts://h", "c".into(), None).unwrap();
        assert_eq!(tls.port, 8883);
        assert!(tls.tls.is_some());
        assert!(MqttSettings::from_url("mqtt://h", "c".into(), None)
            .unwrap()
            .tls
            .is_none());
        assert!(MqttSettings::from_url("http://h", "c".into(), None).is_err());
    }
}
