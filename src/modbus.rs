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

/// The register map's version, register 0 (2: the inverter blocks).
pub const MAP_VERSION: u16 = 2;
/// Where the per-inverter blocks start: inverter `k` (in name order) at
/// `INVERTER_BASE + k × INVERTER_BLOCK`.
pub const INVERTER_BASE: u16 = 200;
/// Registers per inverter block.
pub const INVERTER_BLOCK: u16 = 16;
/// Inverters the map has blocks for (a site with more lists the rest over REST).
pub const MAX_INVERTERS: u16 = 512;
/// Registers of an inverter's name (two bytes each, UTF-8, NUL-padded, cut at a character
/// boundary).
const NAME_REGISTERS: usize = 8;
/// Registers served per unit: addresses 0 to `REGISTER_COUNT - 1`.
pub const REGISTER_COUNT: u16 = INVERTER_BASE + MAX_INVERTERS * INVERTER_BLOCK;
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

/// Writes `name` into `regs` as UTF-8, two bytes a register (high byte first), NUL-padded;
/// a name too long is cut at the last whole character that fits.
fn put_name(regs: &mut [u16], name: &str) {
    let room = regs.len() * 2;
    let mut end = name.len().min(room);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    let mut bytes = name.as_bytes()[..end].to_vec();
    bytes.resize(room, 0);
    for (r, pair) in regs.iter_mut().zip(bytes.chunks(2)) {
        *r = u16::from_be_bytes([pair[0], pair[1]]);
    }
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
    r[16] = count(s.inverters.len() as i64);
    r[17] = s.inverters.len().min(MAX_INVERTERS as usize) as u16;
    r[18] = INVERTER_BASE;
    r[19] = INVERTER_BLOCK;
    for (k, inv) in s.inverters.iter().take(MAX_INVERTERS as usize).enumerate() {
        let at = INVERTER_BASE as usize + k * INVERTER_BLOCK as usize;
        put_name(&mut r[at..at + NAME_REGISTERS], &inv.inverter);
        let sev = |name: &str| count(inv.by_severity.get(name).copied().unwrap_or(0));
        r[at + 8] = count(inv.open);
        r[at + 9] = sev("none");
        r[at + 10] = sev("thermal");
        r[at + 11] = sev("safety");
        put_u32(
            &mut r,
            at + 12,
            (inv.affected_kw * 10.0).round().clamp(0.0, u32::MAX as f64) as u32,
        );
    }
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
            inverters: vec![
                rollup("INV-01", [1, 2, 0], 0.25),
                rollup("Wechselrichter-Süd-Ost-12", [0, 0, 70_000], 12_345.6),
            ],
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

    fn rollup(name: &str, by: [i64; 3], kw: f64) -> crate::store::InverterRollup {
        crate::store::InverterRollup {
            inverter: name.into(),
            open: by.iter().sum(),
            by_severity: ["none", "thermal", "safety"]
                .iter()
                .zip(by)
                .map(|(s, n)| (s.to_string(), n))
                .collect(),
            affected_kw: kw,
        }
    }

    /// The name an inverter block's first registers hold.
    fn name_at(r: &[u16], at: usize) -> String {
        let bytes: Vec<u8> = r[at..at + NAME_REGISTERS]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .take_while(|&b| b != 0)
            .collect();
        String::from_utf8(bytes).expect("whole characters")
    }

    #[test]
    fn each_inverter_has_its_block_in_name_order() {
        let r = registers(&summary());
        assert_eq!(
            (r[16], r[17], r[18], r[19]),
            (2, 2, INVERTER_BASE, INVERTER_BLOCK)
        );
        let b0 = INVERTER_BASE as usize;
        assert_eq!(name_at(&r, b0), "INV-01");
        assert_eq!(&r[b0 + 8..b0 + 12], &[3, 1, 2, 0]);
        assert_eq!(
            ((r[b0 + 12] as u32) << 16) | r[b0 + 13] as u32,
            3,
            "0.25 kW × 10, rounded"
        );
        let b1 = b0 + INVERTER_BLOCK as usize;
        // 16 bytes hold "Wechselrichter-S" and not half of the "ü" that follows.
        assert_eq!(name_at(&r, b1), "Wechselrichter-S");
        assert_eq!(
            &r[b1 + 8..b1 + 12],
            &[u16::MAX, 0, 0, u16::MAX],
            "counts saturate"
        );
        assert_eq!(((r[b1 + 12] as u32) << 16) | r[b1 + 13] as u32, 123_456);
        assert!(r[b1 + INVERTER_BLOCK as usize..]
            .iter()
            .take(INVERTER_BLOCK as usize)
            .all(|&v| v == 0));
        let mut cut = [0u16; 2];
        put_name(&mut cut, "Süd");
        assert_eq!(
            cut,
            [
                u16::from_be_bytes([b'S', 0xc3]),
                u16::from_be_bytes([0xbc, b'd'])
            ]
        );
        put_name(&mut cut, "ABCü");
        assert_eq!(
            cut,
            [
                u16::from_be_bytes([b'A', b'B']),
                u16::from_be_bytes([b'C', 0])
            ],
            "no half character"
        );
    }

    #[test]
    fn a_site_with_more_inverters_than_blocks_says_how_many() {
        let mut s = summary();
        s.inverters = (0..MAX_INVERTERS as usize + 3)
            .map(|k| rollup(&format!("I{k:04}"), [1, 0, 0], 0.0))
            .collect();
        let r = registers(&s);
        assert_eq!((r[16], r[17]), (MAX_INVERTERS + 3, MAX_INVERTERS));
        let last = INVERTER_BASE as usize + (MAX_INVERTERS as usize - 1) * INVERTER_BLOCK as usize;
        assert_eq!(name_at(&r, last), format!("I{:04}", MAX_INVERTERS - 1));
        assert_eq!(r.len(), REGISTER_COUNT as usize);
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
