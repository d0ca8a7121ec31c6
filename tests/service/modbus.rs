//! The Modbus TCP server: a real Modbus client (tokio-modbus) reads the SCADA summary
//! registers that the HTTP summary reports, against real PostGIS. (scripts/check/live
//! reads them with pymodbus too.)

use crate::helpers::*;
use pvfleet::auth::Role;
use pvfleet::modbus::{ModbusSettings, CLASS_BASE, INVERTER_BASE, INVERTER_BLOCK, NO_VALUE_I16};
use pvfleet::startup::Application;
use pvfleet_core::taxonomy::DefectClass;
use serde_json::Value;
use tokio_modbus::prelude::*;

/// A second service on the test database with Modbus on: units 1 → S1, 7 → a site that
/// does not exist.
async fn modbus_service(app: &TestApp) -> (std::net::SocketAddr, tokio::sync::oneshot::Sender<()>) {
    let mut c = config(&app.database_url, None);
    c.modbus = Some(ModbusSettings {
        listen: "127.0.0.1:0".parse().unwrap(),
        units: [(1u8, "S1".to_string()), (7u8, "GONE".to_string())]
            .into_iter()
            .collect(),
    });
    let service = Application::build(c).await.unwrap();
    let addr = service.modbus_addr().expect("Modbus is on");
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        service
            .run_until(async move {
                let _ = rx.await;
            })
            .await
            .unwrap()
    });
    (addr, tx)
}

fn u32_of(r: &[u16]) -> i64 {
    ((r[0] as i64) << 16) | r[1] as i64
}

#[tokio::test]
async fn a_modbus_client_reads_the_summary_registers() {
    let app = spawn_app().await;
    let scada = token(&app.store, Role::Scada, &["S1"], None).await;
    // A layout of three inverters: the five detections' modules on INV-A (three) and
    // INV-B (two), and INV-C with one module and nothing on it.
    let features: Vec<Value> = (0..6)
        .map(|i| {
            let east = if i < 5 { 5.0 * i as f64 } else { 40.0 };
            let ring: Vec<[f64; 2]> = [
                (-1.0, -0.5),
                (1.0, -0.5),
                (1.0, 1.5),
                (-1.0, 1.5),
                (-1.0, -0.5),
            ]
            .iter()
            .map(|&(e, n)| {
                let (lat, lon) = at(east + e, n);
                [lon, lat]
            })
            .collect();
            let inverter = match i {
                0..=2 => "INV-A",
                3 | 4 => "INV-B",
                _ => "INV-C",
            };
            serde_json::json!({"type": "Feature",
                "properties": {"module_id": format!("M{i}"), "inverter": inverter},
                "geometry": {"type": "Polygon", "coordinates": [ring]}})
        })
        .collect();
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout",
            &app.admin,
            serde_json::json!({"type": "FeatureCollection", "features": features}).to_string(),
        )
        .await;
    assert!(r.status().is_success(), "{}", r.text().await.unwrap());
    let mut dets = Vec::new();
    for i in 0..5 {
        let p = at(5.0 * i as f64, 0.5);
        let class = if i < 3 {
            "hotspot_single"
        } else {
            "junction_box_heat"
        };
        let mut d = detection(&format!("d{i}"), class, 0.9, p.0, p.1);
        d["temp_C"] = serde_json::json!(60.0 + i as f64 * 1.25);
        dets.push(d);
    }
    let (status, _) = app
        .post_report(&app.ingest_u1, &report("r-mb", "S1", "U1", dets))
        .await;
    assert_eq!(status, 201);
    let (addr, stop) = modbus_service(&app).await;
    let mut ctx = tcp::connect_slave(addr, Slave(1)).await.unwrap();
    let holding = ctx.read_holding_registers(0, 16).await.unwrap().unwrap();
    let input = ctx.read_input_registers(0, 16).await.unwrap().unwrap();
    let summary: Value = app.get_json("/api/v1/scada/sites/S1/summary", &scada).await;
    assert_eq!(holding[..2], input[..2]);
    assert_eq!(
        holding[8..16],
        input[8..16],
        "the same content in both tables"
    );
    assert_eq!(holding[0], pvfleet::modbus::MAP_VERSION);
    assert_eq!(holding[8] as i64, summary["open_alarms"].as_i64().unwrap());
    assert_eq!(holding[8], 5);
    assert_eq!(
        holding[10] as i64,
        summary["open_thermal"].as_i64().unwrap()
    );
    assert_eq!(holding[11] as i64, summary["open_safety"].as_i64().unwrap());
    assert_eq!((holding[10], holding[11]), (3, 2));
    assert_eq!(holding[12] as i16, 650, "65.0 °C in tenths");
    assert_eq!(
        holding[13] as i16, NO_VALUE_I16,
        "no reference temperature: no ΔT"
    );
    assert_eq!(
        u32_of(&holding[4..6]),
        summary["last_seq"].as_i64().unwrap()
    );
    let heartbeat = u32_of(&holding[2..4]);
    assert!((heartbeat - summary["heartbeat"].as_i64().unwrap()).abs() <= 5);
    let by_class = ctx
        .read_holding_registers(CLASS_BASE, 100)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(by_class[DefectClass::HotspotSingle.code() as usize], 3);
    assert_eq!(by_class[DefectClass::JunctionBoxHeat.code() as usize], 2);
    assert_eq!(by_class.iter().map(|&n| n as u32).sum::<u32>(), 5);

    // One block per inverter of the layout, in name order, INV-C's empty.
    let counts = ctx.read_holding_registers(16, 4).await.unwrap().unwrap();
    assert_eq!(counts, [3, 3, INVERTER_BASE, INVERTER_BLOCK]);
    let blocks = ctx
        .read_holding_registers(INVERTER_BASE, 3 * INVERTER_BLOCK)
        .await
        .unwrap()
        .unwrap();
    let block = |k: usize| {
        let b = &blocks[k * 16..k * 16 + 16];
        let name: Vec<u8> = b[..8]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .take_while(|&c| c != 0)
            .collect();
        (String::from_utf8(name).unwrap(), b[8..12].to_vec())
    };
    assert_eq!(block(0), ("INV-A".to_string(), vec![3, 0, 3, 0]));
    assert_eq!(block(1), ("INV-B".to_string(), vec![2, 0, 0, 2]));
    assert_eq!(block(2), ("INV-C".to_string(), vec![0, 0, 0, 0]));
    let rollups = summary["inverters"].as_array().unwrap();
    assert_eq!(rollups.len(), 3, "{summary}");
    for (k, r) in rollups.iter().enumerate() {
        let kw = u32_of(&blocks[k * 16 + 12..k * 16 + 14]);
        assert_eq!(
            kw,
            (r["affected_kw"].as_f64().unwrap() * 10.0).round() as i64
        );
        assert_eq!(block(k).1[0] as i64, r["open"].as_i64().unwrap());
    }
    assert_eq!(
        summary["open_by_inverter"],
        serde_json::json!({"INV-A": 3, "INV-B": 2}),
        "the inverters with open alarms"
    );
    let (status, csv) = app.get("/api/v1/scada/sites/S1/summary.csv", &scada).await;
    assert_eq!(status, 200);
    for row in [
        "inverters.0.inverter,INV-A",
        "inverters.1.by_severity.safety,2",
        "inverters.2.open,0",
        "open_by_inverter.INV-A,3",
    ] {
        assert!(csv.lines().any(|l| l == row), "no {row} in {csv}");
    }

    // Exceptions a SCADA master understands.
    let past_end = ctx
        .read_holding_registers(pvfleet::modbus::REGISTER_COUNT - 5, 10)
        .await
        .unwrap();
    assert_eq!(past_end, Err(ExceptionCode::IllegalDataAddress));
    let write = ctx.write_single_register(8, 0).await.unwrap();
    assert_eq!(write, Err(ExceptionCode::IllegalFunction), "read-only");
    ctx.set_slave(Slave(9));
    let unknown = ctx.read_holding_registers(0, 1).await.unwrap();
    assert_eq!(unknown, Err(ExceptionCode::GatewayTargetDevice));
    ctx.set_slave(Slave(7));
    let gone = ctx.read_holding_registers(0, 1).await.unwrap();
    assert_eq!(gone, Err(ExceptionCode::GatewayTargetDevice));
    let _ = stop.send(());
    app.stop().await;
}
