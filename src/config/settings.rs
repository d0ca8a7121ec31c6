//! The settings the edges run with, as the configuration resolves them: the broker link,
//! the Modbus listener, the rate limits and the trusted proxies. They live here, beside the
//! configuration, so that reading a configuration imports nothing of the service: the
//! edges import these types, never the other way round.

use std::collections::BTreeMap;
use std::net::{IpAddr, SocketAddr};

/// Requests a minute each client may make (0: unlimited), per IP and per token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RateLimits {
    /// Per client IP address.
    pub per_ip: u32,
    /// Per bearer token (its id).
    pub per_token: u32,
}

/// An address block, `10.0.0.0/8` or `2001:db8::/32` (a bare address is one host).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cidr {
    net: IpAddr,
    prefix: u8,
}

impl std::str::FromStr for Cidr {
    type Err = String;

    fn from_str(s: &str) -> Result<Cidr, String> {
        let bad = || format!("`{s}` is not an address block like 10.0.0.0/8 or 2001:db8::/32");
        let (addr, prefix) = match s.trim().split_once('/') {
            Some((a, p)) => (a, Some(p)),
            None => (s.trim(), None),
        };
        let net: IpAddr = addr.parse().map_err(|_| bad())?;
        let max = if net.is_ipv4() { 32 } else { 128 };
        let prefix = match prefix {
            Some(p) => p.parse::<u8>().ok().filter(|p| *p <= max).ok_or_else(bad)?,
            None => max,
        };
        Ok(Cidr { net, prefix })
    }
}

impl Cidr {
    /// Whether `ip` lies in the block (an IPv4-mapped IPv6 address counts as its IPv4).
    pub fn contains(&self, ip: IpAddr) -> bool {
        let ip = match ip {
            IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
            v4 => v4,
        };
        let bits = |a: IpAddr| -> (u128, u32) {
            match a {
                IpAddr::V4(v) => (u128::from(u32::from(v)), 32),
                IpAddr::V6(v) => (u128::from(v), 128),
            }
        };
        let ((n, nw), (a, aw)) = (bits(self.net), bits(ip));
        if nw != aw {
            return false;
        }
        let shift = nw - u32::from(self.prefix);
        shift >= nw || (n >> shift) == (a >> shift)
    }
}

/// Where and how to connect (its `Debug` shows `***` for the password).
#[derive(Clone, PartialEq)]
pub struct MqttSettings {
    /// Broker host.
    pub host: String,
    /// Broker port.
    pub port: u16,
    /// User name and password, when the broker wants them.
    pub credentials: Option<(String, String)>,
    /// Client id: keep it stable per replica, the persistent session hangs on it.
    pub client_id: String,
    /// Shared-subscription group (`$share/{group}/…`) so replicas split the load.
    pub shared_group: Option<String>,
    /// TLS (`mqtts://`): the CA to trust and a client certificate, when configured.
    pub tls: Option<crate::tls::MqttTls>,
}

impl std::fmt::Debug for MqttSettings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MqttSettings")
            .field("host", &self.host)
            .field("port", &self.port)
            .field(
                "credentials",
                &self.credentials.as_ref().map(|(user, _)| (user, "***")),
            )
            .field("client_id", &self.client_id)
            .field("shared_group", &self.shared_group)
            .field("tls", &self.tls)
            .finish()
    }
}

impl MqttSettings {
    /// Parses `mqtt://[user:pass@]host[:port]` (or `tcp://`), or `mqtts://…` (TLS, port
    /// 8883 by default, the system's roots until [`MqttSettings::tls`] says otherwise).
    pub fn from_url(
        url: &str,
        client_id: String,
        shared_group: Option<String>,
    ) -> Result<MqttSettings, String> {
        let plain = url.strip_prefix("tcp://").map(|r| format!("mqtt://{r}"));
        let b = pvfleet_core::topic::BrokerUrl::parse(plain.as_deref().unwrap_or(url))
            .map_err(|e| format!("mqtt_url: {e}"))?;
        Ok(MqttSettings {
            host: b.host,
            port: b.port,
            credentials: b.credentials,
            client_id,
            shared_group,
            tls: b.tls.then_some(crate::tls::MqttTls {
                ca_pem: None,
                client: None,
            }),
        })
    }
}

/// Modbus settings: where to listen and which unit id is which site.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModbusSettings {
    /// TCP listen address.
    pub listen: SocketAddr,
    /// Unit id → site id.
    pub units: BTreeMap<u8, String>,
}

/// Parses `1=PV-PLANT-08,2=PV-PLANT-09`.
pub fn parse_units(text: &str) -> Result<BTreeMap<u8, String>, String> {
    let mut units = BTreeMap::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (id, site) = part
            .split_once('=')
            .ok_or_else(|| format!("`{part}` is not unit=site"))?;
        let id: u8 = id
            .trim()
            .parse()
            .map_err(|_| format!("unit id `{}` is not a number from 0 to 255", id.trim()))?;
        let site = site.trim();
        if site.is_empty() {
            return Err(format!("unit {id} names no site"));
        }
        if units.insert(id, site.to_string()).is_some() {
            return Err(format!("unit {id} is given twice"));
        }
    }
    if units.is_empty() {
        return Err("names no unit (e.g. 1=PV-PLANT-08)".into());
    }
    Ok(units)
}
