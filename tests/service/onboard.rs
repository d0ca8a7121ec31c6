//! End to end, drone to service: rendered radiometric frames of a small site with two hot
//! spots go through the onboard pipeline (`pvfleet_detector`), into the durable outbox, to
//! the service over HTTP with the UAV's ingest token; the outbox empties only on the
//! service's answer, and the service lists one defect where each true hot spot is.

use crate::helpers::*;
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::geodesy::{haversine_m, LatLon, LocalFrame};
use pvfleet_detector::camera::{Intrinsics, Pose};
use pvfleet_detector::outbox::{Outbox, OutboxLimits};
use pvfleet_detector::pipeline::{FlightPipeline, Frame, ModuleFootprint};
use pvfleet_detector::publish::drain_http;
use pvfleet_detector::radiometry::CountsToCelsius;
use pvfleet_detector::synth::{render, survey_radiometry, two_hot_spots_on_a_row};
use std::time::Duration;

#[tokio::test]
async fn frames_become_defects_at_the_truth() {
    let app = spawn_app().await;
    // The test site's origin (helpers::at), a row of four 2 × 1 m modules going north.
    let origin = LatLon::new(49.407251, 26.984173);
    let f = LocalFrame::new(origin);
    let (modules, scene) = two_hot_spots_on_a_row(origin, "T0-C");
    let truth: Vec<LatLon> = scene.hot.iter().map(|h| h.centre).collect();
    let radiometry = survey_radiometry();
    let cam = Intrinsics::ideal(160, 128, 13.5, 48.0);
    let footprints = ModuleFootprint::from_modules(&modules, 60);
    let mut pipeline = FlightPipeline::new(
        cam,
        CountsToCelsius::new(radiometry.clone()).unwrap(),
        footprints,
        "S1",
        "U1",
        "U1-e2e",
    );
    let t0 = chrono::DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
        .unwrap()
        .to_utc();
    // Flying north along the row at 8 m, a frame every 0.6 m (a module counts when the
    // frame holds all of it).
    for k in 0..16 {
        let at = f.to_geo((0.0, -0.5 + 0.6 * k as f64));
        let pose = Pose::nadir(at, 320.0, 8.0);
        pipeline.process(&Frame {
            raw: render(&cam, &pose, &scene, &radiometry),
            pose,
            captured: t0 + chrono::Duration::milliseconds(120 * k),
            rgb: None,
        });
    }
    assert!(
        pipeline.detections() >= 4,
        "each hot spot seen in several frames"
    );
    let reports = pipeline.finish(DbscanParams::default(), 50, t0);
    // The reports say where the frames looked and how persistently each hot spot showed:
    // the camera footprints cover both truths, and each was seen in most of the frames
    // that imaged it.
    let coverage: Vec<&Vec<LatLon>> = reports
        .iter()
        .flat_map(|r| r.coverage.iter().flatten())
        .collect();
    assert!(!coverage.is_empty());
    for d in reports.iter().flat_map(|r| &r.detections) {
        let (seen, covering) = (d.frames_seen.unwrap(), d.frames_covering.unwrap());
        assert!(seen >= 2 && 2 * seen >= covering, "{seen} of {covering}");
    }
    let dir = tempfile::tempdir().unwrap();
    let mut outbox = Outbox::open(dir.path(), OutboxLimits::default()).unwrap();
    for r in &reports {
        outbox.push(&serde_json::to_vec(r).unwrap()).unwrap();
    }
    // A report the service can never accept (confidence out of range) must not block
    // the queue: it is set aside, the others go through.
    let mut bad = serde_json::to_value(&reports[0]).unwrap();
    bad["report_id"] = "U1-e2e-bad".into();
    bad["detections"][0]["conf"] = 2.0.into();
    outbox.push(bad.to_string().as_bytes()).unwrap();
    // No service listening yet: nothing is lost, everything waits.
    let closed = format!("http://127.0.0.1:{}", crate::broker::free_port());
    let s = drain_http(
        &mut outbox,
        &closed,
        &app.ingest_u1,
        &Default::default(),
        Duration::from_millis(700),
    )
    .await
    .unwrap();
    assert_eq!((s.stored, s.left), (0, reports.len() + 1), "{s:?}");
    assert!(s.retries > 0);
    let s = drain_http(
        &mut outbox,
        &format!("http://{}", app.addr),
        &app.ingest_u1,
        &Default::default(),
        Duration::from_secs(20),
    )
    .await
    .unwrap();
    assert_eq!(
        (s.stored, s.rejected, s.left),
        (reports.len(), 1, 0),
        "{s:?}"
    );
    assert!(s.bytes_sent > 0);
    assert!(outbox.is_empty());
    let listed = app
        .get_json("/api/v1/sites/S1/defects?limit=100", &app.admin)
        .await;
    let defects = listed["defects"].as_array().unwrap();
    assert_eq!(defects.len(), 2, "{listed}");
    for t in truth {
        let nearest = defects
            .iter()
            .map(|d| {
                let c = &d["centroid_wgs84"];
                haversine_m(
                    LatLon::new(c[0].as_f64().unwrap(), c[1].as_f64().unwrap()),
                    t,
                )
            })
            .fold(f64::MAX, f64::min);
        assert!(nearest < 0.15, "a defect {nearest:.3} m from the truth");
    }
    assert!(
        defects
            .iter()
            .all(|d| d["delta_t_k"].as_f64().unwrap() > 20.0),
        "{listed}"
    );
    // One flight, frames that saw them again and again: probable, not yet confirmed.
    assert!(
        defects.iter().all(|d| d["evidence"]["state"] == "probable"),
        "{listed}"
    );
    app.stop().await;
}
