//! # pvfleet-detector
//!
//! What the drone's companion computer runs, as a library: so far radiometry (counts → °C,
//! [`radiometry`]), palettes ([`palette`]), CLAHE ([`clahe`]), the radiometric ΔT detector ([`delta_t`]), the camera model (pixel ↔ WGS84 through the RTK pose, gimbal and lens;
//! [`camera`]) and the adaptive re-acquisition controller (Rodrigues gimbal update, budget,
//! confirmation; [`reacquire`]). Pure: no I/O,
//! no image dependencies, so the service never builds them.

pub mod camera;
pub mod clahe;
pub mod delta_t;
pub mod palette;
pub mod radiometry;
pub mod reacquire;
