//! The tools that drive the service from outside, as a person or a test bench does: `demo`
//! (a simulated fleet against an in-process service, with its table and map), `simulate`
//! (the synthetic fleet's reports over HTTP or MQTT), `soak` (the long load run with its
//! latency and memory record), `eval` (consolidation against the simulator's ground truth)
//! and `consolidate` (a folder of reports through consolidation, without a service).
//!
//! They are the only library code that answers with `anyhow` errors (each ends at a
//! terminal as one readable line); the service's own modules return typed errors. Nothing
//! of the service imports them.

pub mod consolidate;
pub mod demo;
pub mod eval;
pub mod simulate;
pub mod soak;
