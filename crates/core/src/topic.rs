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

/// `(site_id, uav_id)` of a reports topic; `None` for any other topic.
pub fn parse_reports_topic(topic: &str) -> Option<(String, String)> {
    let parts: Vec<&str> = topic.split('/').collect();
    match parts.as_slice() {
        ["pvfleet", "v1", "sites", site, "uavs", uav, "reports"]
            if !site.is_empty() && !uav.is_empty() =>
        {
            Some((site.to_string(), uav.to_string()))
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    }
}
