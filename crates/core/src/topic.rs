//! The MQTT topic scheme of the v1 contract, shared by the service and the drone:
//! a UAV publishes its reports to `pvfleet/v1/sites/{site_id}/uavs/{uav_id}/reports` and
//! reads the service's receipts on `…/receipts`.

/// The filter the service subscribes to (every site and UAV).
pub const REPORTS_FILTER: &str = "pvfleet/v1/sites/+/uavs/+/reports";

/// The reports topic of a UAV on a site.
pub fn reports_topic(site: &str, uav: &str) -> String {
    format!("pvfleet/v1/sites/{site}/uavs/{uav}/reports")
}

/// The receipts topic of a UAV on a site.
pub fn receipts_topic(site: &str, uav: &str) -> String {
    format!("pvfleet/v1/sites/{site}/uavs/{uav}/receipts")
}

/// Whether a topic level can be a site or UAV id: not empty, no MQTT wildcard, no control
/// character (NUL included: no id holds one, and PostgreSQL text cannot).
fn is_id_level(level: &str) -> bool {
    !level.is_empty() && !level.contains(['+', '#']) && !level.chars().any(char::is_control)
}

/// `(site_id, uav_id)` of a reports topic; `None` for any other topic.
pub fn parse_reports_topic(topic: &str) -> Option<(String, String)> {
    let parts: Vec<&str> = topic.split('/').collect();
    match parts.as_slice() {
        ["pvfleet", "v1", "sites", site, "uavs", uav, "reports"]
            if is_id_level(site) && is_id_level(uav) =>
        {
            Some((site.to_string(), uav.to_string()))
        }
        _ => None,
    }
}

/// A broker address: `mqtt://[user:pass@]host[:port]` (port 1883) or `mqtts://…` (TLS,
/// port 8883).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BrokerUrl {
    /// Host name or address.
    pub host: String,
    /// Port.
    pub port: u16,
    /// User name and password (a password may be empty).
    pub credentials: Option<(String, String)>,
    /// `mqtts://`.
    pub tls: bool,
}

impl BrokerUrl {
    /// Parses a broker URL; the error names what is wrong, never the password.
    pub fn parse(url: &str) -> Result<BrokerUrl, String> {
        let (rest, tls) = match (url.strip_prefix("mqtt://"), url.strip_prefix("mqtts://")) {
            (Some(r), _) => (r, false),
            (_, Some(r)) => (r, true),
            _ => return Err("a broker URL starts with mqtt:// or mqtts://".into()),
        };
        let (auth, hostport) = match rest.rsplit_once('@') {
            Some((a, h)) => (Some(a), h),
            None => (None, rest),
        };
        let hostport = hostport.trim_end_matches('/');
        let (host, port) = match hostport.rsplit_once(':') {
            Some((h, p)) => (
                h,
                p.parse::<u16>()
                    .map_err(|_| format!("bad port {p:?} in the broker URL"))?,
            ),
            None => (hostport, if tls { 8883 } else { 1883 }),
        };
        if host.is_empty() {
            return Err("the broker URL has no host".into());
        }
        Ok(BrokerUrl {
            host: host.to_string(),
            port,
            credentials: auth.map(|a| match a.split_once(':') {
                Some((u, p)) => (u.to_string(), p.to_string()),
                None => (a.to_string(), String::new()),
            }),
            tls,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broker_urls_parse_with_and_without_credentials_and_tls() {
        let b = BrokerUrl::parse("mqtt://U1:s3cret@broker.local:1884/").unwrap();
        assert_eq!(
            (b.host.as_str(), b.port, b.credentials.clone(), b.tls),
            (
                "broker.local",
                1884,
                Some(("U1".into(), "s3cret".into())),
                false
            )
        );
        assert_eq!(BrokerUrl::parse("mqtt://10.0.0.2").unwrap().port, 1883);
        let b = BrokerUrl::parse("mqtts://svc@b").unwrap();
        assert_eq!(
            (b.port, b.tls, b.credentials),
            (8883, true, Some(("svc".into(), String::new())))
        );
        for bad in ["https://x", "mqtt://:1883", "mqtt://u:p@h:x"] {
            let e = BrokerUrl::parse(bad).unwrap_err();
            assert!(!e.contains("p@"), "{e}");
        }
    }

    #[test]
    fn topics_round_trip() {
        let t = reports_topic("PV-8", "M300 RTK");
        assert_eq!(t, "pvfleet/v1/sites/PV-8/uavs/M300 RTK/reports");
        assert_eq!(
            parse_reports_topic(&t),
            Some(("PV-8".into(), "M300 RTK".into()))
        );
        assert_eq!(parse_reports_topic(&receipts_topic("PV-8", "U1")), None);
        assert_eq!(
            parse_reports_topic("pvfleet/v1/sites//uavs/U1/reports"),
            None
        );
        // Found by the fuzzer (fuzz/fuzz_targets/topic.rs): NULs and wildcards in an id
        // level were taken as a site id.
        for bad in ["PV-PLAN\0\0\0+", "S+", "S#", "S\u{7f}"] {
            assert_eq!(
                parse_reports_topic(&format!("pvfleet/v1/sites/{bad}/uavs/U1/reports")),
                None,
                "{bad:?}"
            );
            assert_eq!(
                parse_reports_topic(&format!("pvfleet/v1/sites/S1/uavs/{bad}/reports")),
                None
            );
        }
    }
}
