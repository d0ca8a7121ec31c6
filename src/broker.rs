//! The embedded MQTT broker (rumqttd, cargo feature `embedded-broker`, on by default): what
//! `pvfleet serve` runs when no `mqtt_url` is configured, so one binary takes reports over
//! MQTT with nothing else installed. It listens on `mqtt_embedded_listen` (loopback by
//! default: it has no passwords or ACLs, so expose it only on a network you trust, and use
//! Mosquitto with the shipped ACL in production, docs/DEPLOY in the README). When that port
//! is taken it says so and takes a free one.

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};

/// Why the broker could not start.
#[derive(Debug, thiserror::Error)]
pub enum BrokerError {
    /// No port could be had.
    #[error("while choosing a port for the embedded MQTT broker near {addr}: {source}")]
    Port {
        /// The address asked for.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// It did not start listening.
    #[error("the embedded MQTT broker did not start listening on {0} within 10 s")]
    NotListening(SocketAddr),
}

/// The address the broker will listen on: `wanted`, or a free port on the same interface
/// when `wanted` is taken (logged).
fn choose(wanted: SocketAddr) -> Result<SocketAddr, BrokerError> {
    match TcpListener::bind(wanted) {
        Ok(l) => Ok(l.local_addr().unwrap_or(wanted)),
        Err(e) => {
            let free = TcpListener::bind(SocketAddr::new(wanted.ip(), 0))
                .and_then(|l| l.local_addr())
                .map_err(|source| BrokerError::Port {
                    addr: wanted,
                    source,
                })?;
            tracing::warn!(%wanted, %free, error = %e, "MQTT port taken: the embedded broker listens on a free one");
            Ok(free)
        }
    }
}

/// Whether an MQTT broker at `addr` accepts a connection: a real MQTT 3.1.1 CONNECT,
/// its CONNACK, then a DISCONNECT (a bare TCP probe makes the broker log an error).
fn answers(addr: SocketAddr) -> bool {
    use std::io::{Read, Write};
    const CONNECT: &[u8] = &[
        0x10, 25, 0, 4, b'M', b'Q', b'T', b'T', 4, 0x02, 0, 10, 0, 13, b'p', b'v', b'f', b'l',
        b'e', b'e', b't', b'-', b'p', b'r', b'o', b'b', b'e',
    ];
    let Ok(mut s) = TcpStream::connect_timeout(&addr, Duration::from_millis(200)) else {
        return false;
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
    let mut ack = [0u8; 4];
    let ok =
        s.write_all(CONNECT).is_ok() && s.read_exact(&mut ack).is_ok() && ack == [0x20, 2, 0, 0];
    // DISCONNECT, then wait for the broker to close: closing first makes it log an error.
    let _ = s.write_all(&[0xE0, 0]);
    let _ = s.read(&mut ack);
    ok
}

/// Starts the broker on `wanted` (or a free port) and waits until it accepts connections;
/// returns where it listens. It runs on its own threads for the life of the process.
pub fn start(wanted: SocketAddr) -> Result<SocketAddr, BrokerError> {
    let addr = choose(wanted)?;
    let connections = rumqttd::ConnectionSettings {
        connection_timeout_ms: 60_000,
        // Larger than the service's largest accepted report, so the service (not the
        // broker) refuses an oversized one, with a receipt saying why; smaller than what
        // the service reads (room for the topic), or one message would break its link.
        max_payload_size: crate::mqtt::MQTT_MAX_PACKET_BYTES - 1024 * 1024,
        max_inflight_count: 500,
        auth: None,
        external_auth: None,
        dynamic_filters: true,
    };
    let server = rumqttd::ServerSettings {
        name: "pvfleet-embedded".into(),
        listen: addr,
        tls: None,
        next_connection_delay_ms: 1,
        connections,
    };
    let config = rumqttd::Config {
        id: 0,
        router: rumqttd::RouterConfig {
            max_connections: 10_010,
            max_outgoing_packet_count: 200,
            max_segment_size: 104_857_600,
            max_segment_count: 10,
            custom_segment: None,
            initialized_filters: None,
            shared_subscriptions_strategy: Default::default(),
        },
        v4: Some([("v4".to_string(), server)].into_iter().collect()),
        v5: None,
        ws: None,
        cluster: None,
        console: None,
        bridge: None,
        prometheus: None,
        metrics: None,
    };
    std::thread::Builder::new()
        .name("mqtt-broker".into())
        .spawn(move || {
            let mut broker = rumqttd::Broker::new(config);
            if let Err(e) = broker.start() {
                tracing::error!(error = %e, "the embedded MQTT broker stopped");
            }
        })
        .map_err(|source| BrokerError::Port { addr, source })?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while !answers(addr) {
        if Instant::now() > deadline {
            return Err(BrokerError::NotListening(addr));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    tracing::info!(%addr, "embedded MQTT broker listening");
    Ok(addr)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_broker_accepts_mqtt_connections() {
        let addr = start("127.0.0.1:0".parse().unwrap()).unwrap();
        assert!(answers(addr));
        let nothing = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap();
        assert!(!answers(nothing), "nothing listens there any more");
    }

    #[test]
    fn a_taken_port_is_replaced_by_a_free_one() {
        let taken = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = taken.local_addr().unwrap();
        let chosen = choose(addr).unwrap();
        assert_ne!(chosen.port(), addr.port());
        assert_eq!(chosen.ip(), addr.ip());
    }
}
