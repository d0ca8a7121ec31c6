//! The observation keys of a [`super::FleetClustering`], kept compactly.
//!
//! Every indexed sighting keeps its key for as long as the clustering lives: any of them
//! may found a defect later (a split, a new component), and defect ages compare founders'
//! keys. As three `String`s each key cost ~170 bytes of heap with the allocator's overhead,
//! most of an indexed sighting's cost on a dense site. Here the texts live in one arena,
//! a report's UAV and key are stored once per report, and a sighting keeps 24 bytes.

use super::ObservationKey;
use chrono::{DateTime, Utc};
use std::collections::HashMap;

/// A piece of the arena: start and length, bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Span {
    at: u32,
    len: u32,
}

/// One sighting's key: its capture time, its report and its detection id's text.
#[derive(Debug, Clone, Copy)]
struct Row {
    captured: DateTime<Utc>,
    report: u32,
    detection: Span,
}

/// A key as stored, borrowed: orders exactly as [`ObservationKey`] does (the same fields
/// in the same order, `str` ordering as `String`'s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct KeyRef<'a> {
    /// Capture time.
    pub captured: DateTime<Utc>,
    /// The UAV that sent the report.
    pub uav: &'a str,
    /// The report's idempotency key.
    pub report_key: &'a str,
    /// The detection's id within the report.
    pub detection_id: &'a str,
}

/// The keys of a clustering's indexed sightings, by point index.
#[derive(Debug, Clone, Default)]
pub struct KeyStore {
    text: String,
    /// Each report's UAV and report key.
    reports: Vec<(Span, Span)>,
    /// Each UAV's text, stored once.
    uavs: HashMap<String, Span>,
    rows: Vec<Row>,
}

impl KeyStore {
    fn put(&mut self, s: &str) -> Span {
        let at = u32::try_from(self.text.len()).expect("a clustering's key text under 4 GiB");
        self.text.push_str(s);
        Span {
            at,
            len: s.len() as u32,
        }
    }

    fn text(&self, s: Span) -> &str {
        &self.text[s.at as usize..(s.at + s.len) as usize]
    }

    /// Appends a key (the next point's).
    pub fn push(&mut self, key: &ObservationKey) {
        // Sightings of one report arrive together: its UAV and key are the last stored.
        let report = match self.reports.last() {
            Some(&(u, r)) if self.text(u) == key.uav && self.text(r) == key.report_key => {
                self.reports.len() as u32 - 1
            }
            _ => {
                let uav = match self.uavs.get(key.uav.as_str()) {
                    Some(&s) => s,
                    None => {
                        let s = self.put(&key.uav);
                        self.uavs.insert(key.uav.clone(), s);
                        s
                    }
                };
                let r = self.put(&key.report_key);
                self.reports.push((uav, r));
                self.reports.len() as u32 - 1
            }
        };
        let detection = self.put(&key.detection_id);
        self.rows.push(Row {
            captured: key.captured,
            report,
            detection,
        });
    }

    /// The key of point `i`.
    pub fn get(&self, i: u32) -> KeyRef<'_> {
        let row = self.rows[i as usize];
        let (uav, report_key) = self.reports[row.report as usize];
        KeyRef {
            captured: row.captured,
            uav: self.text(uav),
            report_key: self.text(report_key),
            detection_id: self.text(row.detection),
        }
    }

    /// The heap it uses, bytes (lengths, as [`super::FleetClustering::heap_bytes`] counts).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        self.text.len()
            + self.reports.len() * size_of::<(Span, Span)>()
            + self.uavs.capacity() * (size_of::<String>() + size_of::<Span>() + 1)
            + self.uavs.keys().map(String::len).sum::<usize>()
            + self.rows.len() * size_of::<Row>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use chrono::TimeZone;

    fn key(t: i64, uav: &str, report: &str, det: &str) -> ObservationKey {
        ObservationKey {
            captured: Utc.timestamp_opt(t, 0).unwrap(),
            uav: uav.into(),
            report_key: report.into(),
            detection_id: det.into(),
        }
    }

    #[test]
    fn keys_read_back_and_order_as_observation_keys() {
        let keys = vec![
            key(5, "uav-b", "r1", "d2"),
            key(5, "uav-b", "r1", "d10"),
            key(5, "uav-a", "r1", "d2"),
            key(4, "uav-b", "r2", ""),
            key(5, "uav-b", "r1", "d2"),
            key(5, "ünï", "r—1", "d\u{0}x"),
            key(5, "uav-a", "r1", "d2"),
        ];
        let mut store = KeyStore::default();
        for k in &keys {
            store.push(k);
        }
        assert_eq!(store.rows.len(), keys.len());
        for (i, k) in keys.iter().enumerate() {
            let r = store.get(i as u32);
            assert_eq!(
                (r.captured, r.uav, r.report_key, r.detection_id),
                (
                    k.captured,
                    k.uav.as_str(),
                    k.report_key.as_str(),
                    k.detection_id.as_str()
                )
            );
            for (j, l) in keys.iter().enumerate() {
                assert_eq!(r.cmp(&store.get(j as u32)), k.cmp(l), "keys {i} and {j}");
            }
        }
        // One UAV text each, one report entry per run of a report's sightings.
        assert_eq!(store.uavs.len(), 3);
        assert_eq!(store.reports.len(), 6);
    }

    #[test]
    fn a_sighting_costs_less_than_its_key_as_strings() {
        let mut store = KeyStore::default();
        for r in 0..100 {
            for d in 0..50 {
                store.push(&key(
                    r,
                    "uav-07",
                    &format!("flight-2026-12-22-{r:03}"),
                    &format!("clu_{d:04}"),
                ));
            }
        }
        let per = store.heap_bytes() / store.rows.len();
        assert!(per <= 40, "{per} bytes a key");
    }
}
