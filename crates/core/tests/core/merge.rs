//! Merging clusters into defects, and consolidation end to end.

use chrono::{Duration, TimeZone, Utc};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::geodesy::{destination, haversine_m, LatLon, LocalFrame};
use pvfleet_core::merge::{defect_id, merge_cluster, Observation};
use pvfleet_core::report::{parse_report, Limits};
use pvfleet_core::taxonomy::DefectClass;
use serde_json::json;

fn square(c: LatLon, half_m: f64) -> Vec<LatLon> {
    [45.0, 135.0, 225.0, 315.0]
        .iter()
        .map(|b| destination(c, *b, half_m * std::f64::consts::SQRT_2))
        .collect()
}

fn obs(n: usize, c: LatLon, class: DefectClass, conf: f64, uav: &str, flight: &str) -> Observation {
    Observation {
        site_id: "s1".into(),
        report_key: format!("r{n}"),
        detection_id: format!("d{n}"),
        uav: uav.into(),
        flight_id: Some(flight.into()),
        class,
        label: class.name().into(),
        conf,
        temp_c: Some(50.0 + n as f64),
        delta_t_k: None,
        centroid: c,
        ring: square(c, 0.3),
        captured: Utc.with_ymd_and_hms(2025, 9, 30, 10, 0, 0).unwrap()
            + Duration::minutes(n as i64),
        media: None,
        frames: None,
    }
}

fn cluster() -> Vec<Observation> {
    let a = LatLon::new(49.407251, 26.984173);
    vec![
        obs(
            3,
            destination(a, 10.0, 0.3),
            DefectClass::HotspotSingle,
            0.6,
            "uav-1",
            "f1",
        ),
        obs(1, a, DefectClass::HotspotMulti, 0.9, "uav-1", "f1"),
        obs(
            2,
            destination(a, 200.0, 0.4),
            DefectClass::HotspotSingle,
            0.7,
            "uav-2",
            "f2",
        ),
        obs(
            4,
            destination(a, 90.0, 0.5),
            DefectClass::HotspotSingle,
            0.2,
            "uav-2",
            "f3",
        ),
    ]
}

#[test]
fn merge_follows_the_documented_rules() {
    let members = cluster();
    let refs: Vec<&Observation> = members.iter().collect();
    let d = merge_cluster(&refs);
    // Vote: single 0.6+0.7+0.2 = 1.5 beats multi 0.9.
    assert_eq!(d.class, DefectClass::HotspotSingle);
    assert_eq!(d.class_histogram[&DefectClass::HotspotSingle], 3);
    assert_eq!(d.class_histogram[&DefectClass::HotspotMulti], 1);
    assert_eq!(d.conf_max, 0.9);
    let (s1, s2): (f64, f64) = members
        .iter()
        .fold((0.0, 0.0), |(a, b), o| (a + o.conf, b + o.conf * o.conf));
    assert!((d.conf_mean - s2 / s1).abs() < 1e-12);
    assert_eq!(d.temp_peak_c, Some(54.0));
    assert_eq!(
        (d.observation_count, d.uav_count, d.flight_count),
        (4, 2, 3)
    );
    // The id comes from the earliest observation, n = 1.
    assert_eq!(d.id, defect_id("s1", members[1].uav.as_str(), "r1", "d1"));
    assert_eq!(d.first_seen, members[1].captured);
    assert_eq!(d.last_seen, members[3].captured);
    assert_eq!(d.coa.number(), 2);
    // The centroid is the confidence-weighted mean.
    let f = LocalFrame::new(members[1].centroid);
    let (mut x, mut y) = (0.0, 0.0);
    for o in &members {
        let p = f.to_local(o.centroid);
        x += o.conf * p.0 / s1;
        y += o.conf * p.1 / s1;
    }
    assert!(haversine_m(d.centroid, f.to_geo((x, y))) < 1e-6);
}

#[test]
fn the_polygon_contains_every_member_and_is_counter_clockwise() {
    let members = cluster();
    let refs: Vec<&Observation> = members.iter().collect();
    let d = merge_cluster(&refs);
    let f = LocalFrame::new(d.centroid);
    let hull: Vec<(f64, f64)> = d.polygon.iter().map(|p| f.to_local(*p)).collect();
    let n = hull.len();
    assert!(n >= 3);
    for o in &members {
        for v in &o.ring {
            let p = f.to_local(*v);
            for i in 0..n {
                let (a, b) = (hull[i], hull[(i + 1) % n]);
                let cross = (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
                assert!(
                    cross >= -1e-6,
                    "vertex {p:?} outside edge {i}: CCW hull must contain it"
                );
            }
        }
    }
    assert!(d.area_m2 > 0.36 && d.area_m2 < 2.0, "{}", d.area_m2);
}

#[test]
fn merge_does_not_depend_on_member_order() {
    let members = cluster();
    let a: Vec<&Observation> = members.iter().collect();
    let b: Vec<&Observation> = members.iter().rev().collect();
    let (da, db) = (merge_cluster(&a), merge_cluster(&b));
    assert_eq!(da.id, db.id);
    assert_eq!(da.class, db.class);
    assert_eq!(da.class_histogram, db.class_histogram);
    assert!(haversine_m(da.centroid, db.centroid) < 1e-9);
    assert!((da.area_m2 - db.area_m2).abs() < 1e-9);
}

#[test]
fn consolidation_across_uavs_gives_one_defect_per_physical_fault() {
    let a = LatLon::new(49.407251, 26.984173);
    let faults = [a, destination(a, 90.0, 5.0), destination(a, 0.0, 9.0)];
    let report = |uav: &str, jitter: f64| {
        let dets: Vec<_> = faults
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let c = destination(*f, 45.0, jitter);
                let ring: Vec<[f64; 2]> = square(c, 0.3)
                    .iter()
                    .map(|p| [p.lat_deg, p.lon_deg])
                    .collect();
                json!({"id": format!("c{i}"), "class": "Hot-Spot", "conf": 0.8,
                       "centroid_wgs84": [c.lat_deg, c.lon_deg], "polygon_wgs84": ring})
            })
            .collect();
        let body = json!({"site_id": "S", "uav": uav, "ts_utc": "2025-09-30T10:12:33Z", "detections": dets});
        parse_report(body.to_string().as_bytes(), &Limits::default()).unwrap()
    };
    let reports = [
        report("uav-1", 0.2),
        report("uav-2", 0.5),
        report("uav-3", 0.0),
    ];
    let defects = pvfleet_core::consolidate(&reports, DbscanParams::default()).unwrap();
    assert_eq!(defects.len(), 3);
    assert!(defects
        .iter()
        .all(|d| d.observation_count == 3 && d.uav_count == 3));
    // The same reports in another order give the same defects.
    let again = pvfleet_core::consolidate(
        &[reports[2].clone(), reports[0].clone(), reports[1].clone()],
        DbscanParams::default(),
    )
    .unwrap();
    assert_eq!(
        defects.iter().map(|d| &d.id).collect::<Vec<_>>(),
        again.iter().map(|d| &d.id).collect::<Vec<_>>()
    );
}
