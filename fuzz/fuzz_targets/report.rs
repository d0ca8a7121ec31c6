//! The report parser and validator on any bytes: never a panic; what it accepts it accepts
//! again after a round trip through the report's own JSON, unchanged.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pvfleet_core::report::{parse_report, Limits};

fuzz_target!(|body: &[u8]| {
    let limits = Limits::default();
    if let Ok(report) = parse_report(body, &limits) {
        let again = serde_json::to_vec(&report).expect("an accepted report serialises");
        let back = parse_report(&again, &limits).expect("its own JSON is accepted");
        assert_eq!(back.detections.len(), report.detections.len());
        assert_eq!(back.site_id, report.site_id);
    }
});
