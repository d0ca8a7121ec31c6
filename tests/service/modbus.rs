//! The Modbus TCP server: a real Modbus client (tokio-modbus) reads the SCADA summary
//! registers that the HTTP summary reports, against real PostGIS. (scripts/check/live
//! reads them with pymodbus too.)

use crate::helpers::*;
use pvfleet::auth::Role;
use pvfleet::modbus::{ModbusSettings, CLASS_BASE, NO_VALUE_I16};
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

    // Exceptions a SCADA master understands.
    let past_end = ctx.read_holding_registers(195, 10).await.unwrap();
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
