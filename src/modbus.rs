//! Modbus TCP for SCADA systems that poll registers rather than HTTP: each configured unit
//! id serves one site's SCADA summary (the same numbers as
//! `GET /api/v1/scada/sites/{site}/summary`) as holding registers (function 3) and, with
//! the same content, input registers (function 4). Off unless `modbus_listen` is set.
//! The register map is [`registers`] and docs/SCADA.md; it only ever grows.
//!
//! Every read asks the database, so a poller never sees numbers older than its poll; when
//! the database cannot answer, the read fails with exception 4 (server device failure)
//! rather than serving stale registers.

pub use crate::config::{parse_units, ModbusSettings};
use crate::state::AppState;
use crate::store::ScadaSummary;
use crate::store::Store;
use pvfleet_core::taxonomy::DefectClass;
use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use tokio::net::TcpListener;
use tokio_modbus::prelude::{ExceptionCode, Request, Response, SlaveRequest};

/// The register map's version, register 0.
pub const MAP_VERSION: u16 = 1;
/// Registers served per unit: addresses 0 to `REGISTER_COUNT - 1`.
pub const REGISTER_COUNT: u16 = 200;
/// Where the open-alarms-by-class block starts: register `CLASS_BASE + class code`.
pub const CLASS_BASE: u16 = 100;
/// The value of a signed register with nothing to report (no open defect has a
/// temperature, say).
pub const NO_VALUE_I16: i16 = i16::MIN;
/// The most registers one read may ask for (Modbus application protocol, 6.3).
const MAX_READ: u16 = 125;

fn saturate_u32(v: i64) -> u32 {
    v.clamp(0, u32::MAX as i64) as u32
}

fn tenths_i16(v: Option<f64>) -> u16 {
    match v {
        Some(x) if x.is_finite() => ((x * 10.0).round().clamp(-32767.0, 32767.0) as i16) as u16,
        _ => NO_VALUE_I16 as u16,
    }
}

fn put_u32(regs: &mut [u16], at: usize, v: u32) {
    regs[at] = (v >> 16) as u16;
    regs[at + 1] = v as u16;
}

/// The register map of one site (docs/SCADA.md): 32-bit values are two registers, high
/// word first; tenths are signed 16-bit with [`NO_VALUE_I16`] for "none"; counts saturate.
pub fn registers(s: &ScadaSummary) -> Vec<u16> {
    let mut r = vec![0u16; REGISTER_COUNT as usize];
    let count = |n: i64| n.clamp(0, u16::MAX as i64) as u16;
    r[0] = MAP_VERSION;
    r[1] = 1; // the service is answering from the database
    put_u32(&mut r, 2, saturate_u32(s.heartbeat));
    put_u32(&mut r, 4, saturate_u32(s.last_seq));
    put_u32(
        &mut r,
        6,
        saturate_u32(s.last_update.map(|t| t.timestamp()).unwrap_or(0)),
    );
    r[8] = count(s.open_alarms);
    r[9] = count(s.open_none);
    r[10] = count(s.open_thermal);
    r[11] = count(s.open_safety);
    r[12] = tenths_i16(s.highest_temp_c);
    r[13] = tenths_i16(s.highest_delta_t_k);
    put_u32(
        &mut r,
        14,
        (s.affected_kw * 10.0).round().clamp(0.0, u32::MAX as f64) as u32,
    );
    for (class, n) in &s.open_by_class {
        let code = DefectClass::ALL
            .iter()
            .find(|c| c.name() == class)
            .map(|c| c.code())
            .unwrap_or(99);
        let at = (CLASS_BASE + code) as usize;
        if at < r.len() {
            r[at] = r[at].saturating_add(count(*n));
        }
    }
    r
}

/// Answers register reads for the configured units.
#[derive(Clone)]
struct SummaryService {
    state: AppState,
    units: Arc<BTreeMap<u8, String>>,
}

type Answer = Pin<Box<dyn Future<Output = Result<Response, ExceptionCode>> + Send>>;

impl tokio_modbus::server::Service for SummaryService {
    type Request = SlaveRequest<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future = Answer;

    fn call(&self, req: Self::Request) -> Self::Future {
        let (addr, qty, holding) = match req.request {
            Request::ReadHoldingRegisters(a, q) => (a, q, true),
            Request::ReadInputRegisters(a, q) => (a, q, false),
            // Read-only: the operator workflow goes through the REST API, with an audit trail.
            _ => return Box::pin(async { Err(ExceptionCode::IllegalFunction) }),
        };
        let Some(site) = self.units.get(&req.slave).cloned() else {
            return Box::pin(async { Err(ExceptionCode::GatewayTargetDevice) });
        };
        if qty == 0 || qty > MAX_READ {
            return Box::pin(async { Err(ExceptionCode::IllegalDataValue) });
        }
        if addr as u32 + qty as u32 > REGISTER_COUNT as u32 {
            return Box::pin(async { Err(ExceptionCode::IllegalDataAddress) });
        }
        let state = self.state.clone();
        Box::pin(async move {
            let summary = state
                .store
                .scada_summary(&site)
                .await
                .map_err(|e| {
                    tracing::warn!(%site, error = %e, "Modbus read: the database did not answer");
                    ExceptionCode::ServerDeviceFailure
                })?
                .ok_or_else(|| {
                    tracing::warn!(%site, "Modbus read: the unit's site does not exist");
                    ExceptionCode::GatewayTargetDevice
                })?;
            let regs = registers(&summary)[addr as usize..(addr + qty) as usize].to_vec();
            Ok(if holding {
                Response::ReadHoldingRegisters(regs)
            } else {
                Response::ReadInputRegisters(regs)
            })
        })
    }
}

/// Serves Modbus TCP on `listener` until `stop` turns true.
pub fn spawn(
    state: AppState,
    listener: TcpListener,
    units: BTreeMap<u8, String>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    let service = SummaryService {
        state,
        units: Arc::new(units),
    };
    tokio::spawn(async move {
        let server = tokio_modbus::server::tcp::Server::new(listener);
        let on_connected = move |stream, peer: SocketAddr| {
            let service = service.clone();
            async move {
                tracing::debug!(%peer, "Modbus client connected");
                Ok(Some((service, stream)))
            }
        };
        let on_error = |e: std::io::Error| tracing::debug!(error = %e, "Modbus connection ended");
        let stopped = async move {
            let _ = stop.wait_for(|s| *s).await;
        };
        match server.serve_until(&on_connected, on_error, stopped).await {
            Ok(_) => tracing::info!("Modbus server stopped"),
            Err(e) => tracing::error!(error = %e, "Modbus server failed"),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary() -> ScadaSummary {
        ScadaSummary {
            site_id: "S".into(),
            open_alarms: 70_000,
            open_none: 1,
            open_thermal: 2,
            open_safety: 3,
            open_seen_only_in_invalid_flights: 0,
            open_by_inverter: Default::default(),
            open_by_class: [
                ("hotspot_single".to_string(), 4),
                ("junction_box_heat".to_string(), 2),
                ("other".to_string(), 5),
            ]
            .into_iter()
            .collect(),
            highest_temp_c: Some(81.26),
            highest_delta_t_k: Some(-3.0),
            affected_kw: 1.234,
            last_update: Some(chrono::DateTime::from_timestamp(1_765_000_000, 0).unwrap()),
            last_seq: 0x1_0002,
            heartbeat: 1_765_000_123,
            by_evidence: Default::default(),
        }
    }

    #[test]
    fn the_register_map_encodes_every_field() {
        let r = registers(&summary());
        assert_eq!(r.len(), REGISTER_COUNT as usize);
        assert_eq!(r[0], MAP_VERSION);
        assert_eq!(r[1], 1);
        assert_eq!(((r[2] as u32) << 16) | r[3] as u32, 1_765_000_123);
        assert_eq!((r[4], r[5]), (1, 2));
        assert_eq!(((r[6] as u32) << 16) | r[7] as u32, 1_765_000_000);
        assert_eq!(r[8], u16::MAX, "counts saturate");
        assert_eq!((r[9], r[10], r[11]), (1, 2, 3));
        assert_eq!(r[12] as i16, 813);
        assert_eq!(r[13] as i16, -30);
        assert_eq!(((r[14] as u32) << 16) | r[15] as u32, 12);
        assert_eq!(
            r[(CLASS_BASE + DefectClass::HotspotSingle.code()) as usize],
            4
        );
        assert_eq!(
            r[(CLASS_BASE + DefectClass::JunctionBoxHeat.code()) as usize],
            2
        );
        assert_eq!(r[(CLASS_BASE + 99) as usize], 5);
    }

    #[test]
    fn nothing_to_report_is_the_marker_value() {
        let mut s = summary();
        s.highest_temp_c = None;
        s.highest_delta_t_k = Some(f64::NAN);
        s.last_update = None;
        let r = registers(&s);
        assert_eq!(r[12] as i16, NO_VALUE_I16);
        assert_eq!(r[13] as i16, NO_VALUE_I16);
        assert_eq!((r[6], r[7]), (0, 0));
    }

    #[test]
    fn every_class_code_has_a_register() {
        for c in DefectClass::ALL {
            assert!(CLASS_BASE + c.code() < REGISTER_COUNT, "{c:?}");
        }
        const { assert!(CLASS_BASE + 99 < REGISTER_COUNT) };
    }

    #[test]
    fn units_parse_and_bad_ones_say_why() {
        let u = parse_units("1=PV-PLANT-08, 2 = PV-PLANT-09").unwrap();
        assert_eq!(u[&1], "PV-PLANT-08");
        assert_eq!(u[&2], "PV-PLANT-09");
        assert!(parse_units("1=A,1=B").unwrap_err().contains("twice"));
        assert!(parse_units("300=A").unwrap_err().contains("0 to 255"));
        assert!(parse_units("A").unwrap_err().contains("unit=site"));
        assert!(parse_units("").unwrap_err().contains("no unit"));
        assert!(parse_units("3=").unwrap_err().contains("no site"));
    }
}
