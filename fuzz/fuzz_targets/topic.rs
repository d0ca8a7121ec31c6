//! The MQTT topic parser on any text: never a panic, and a topic it accepts is the one its
//! parts build again.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pvfleet_core::topic::{parse_reports_topic, reports_topic};

fuzz_target!(|topic: &str| {
    if let Some((site, uav)) = parse_reports_topic(topic) {
        assert_eq!(reports_topic(&site, &uav), topic);
        assert!(!site.contains(['/', '+', '#']) && !uav.contains(['/', '+', '#']));
    }
});
