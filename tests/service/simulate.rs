//! `pvfleet simulate` against the real service: a small simulated plant and fleet send their
//! reports over HTTP and MQTT (a private Mosquitto), and the defect list scores well
//! against the ground truth.

use crate::broker::Broker;
use crate::helpers::*;
use pvfleet::tools::simulate::{simulate, SimulateArgs, Transport};

#[tokio::test]
async fn a_simulated_fleet_reports_over_both_transports_and_is_consolidated() {
    let broker = Broker::start();
    let app = spawn_app_with(Some(&broker.url()), "svc-sim", None).await;
    wait_connected(&app).await;
    let args = SimulateArgs {
        url: format!("http://{}", app.addr),
        token: app.admin.clone(),
        mqtt_url: Some(broker.url()),
        transport: Transport::Both,
        site: "SIM".into(),
        fleet: pvfleet::tools::eval::FleetArgs {
            modules: 1040,
            uavs: 2,
            flights: 1,
            seed: 11,
        },
        no_rtk: false,
        import_layout: true,
    };
    let s = simulate(&args).await.unwrap();
    assert!(s.reports_mqtt > 0 && s.reports_http > 0, "{s:?}");
    let stored: i64 = sqlx::query_scalar("SELECT count(*) FROM reports WHERE site_id = 'SIM'")
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(stored as usize, s.reports_http + s.reports_mqtt);
    assert!(s.truth >= 20, "{s:?}");
    assert!(
        s.found as f64 >= 0.9 * s.truth as f64,
        "recall {} of {}",
        s.found,
        s.truth
    );
    assert!(s.duplicates_sent > 0, "two flights repeat the defects");
    assert!(
        s.duplicate_defects < s.duplicates_sent,
        "consolidation removes repeats: {s:?}"
    );
    assert!(s.bytes_sent as f64 * 1000.0 < s.imagery_bytes);
    let table = s.table();
    assert!(table.contains("unique-defect recall"), "{table}");
    // Running it again re-sends the same reports: replays, nothing new stored.
    let again = simulate(&args).await.unwrap();
    let stored2: i64 = sqlx::query_scalar("SELECT count(*) FROM reports WHERE site_id = 'SIM'")
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(stored2, stored);
    assert_eq!(again.defects, s.defects);
    app.stop().await;
}

#[tokio::test]
async fn a_5_mw_plants_layout_imports_over_http() {
    // 10,036 modules ≈ 3.5 MB of GeoJSON: past axum's default 2 MB body limit, which
    // refused it with 413 before the layout route got its own limit.
    let app = spawn_app().await;
    let plant =
        pvfleet_sim::flight::plant(pvfleet_core::geodesy::LatLon::new(49.4, 26.98), 10_000, 12);
    let geojson = plant.geojson();
    assert!(geojson.len() > 2 << 20, "{} bytes", geojson.len());
    let r = app
        .post("/api/v1/admin/sites/S1/layout", &app.admin, geojson)
        .await;
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["modules"], 10_036);
    app.stop().await;
}
