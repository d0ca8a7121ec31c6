//! # pvfleet-detector
//!
//! What the drone's companion computer runs, as a library. So far: radiometry (counts → °C,
//! [`radiometry`]), thermal palettes ([`palette`]), CLAHE for the RGB stream ([`clahe`]),
//! the radiometric ΔT detector ([`delta_t`]), the camera model (pixel ↔ WGS84 through the
//! RTK pose, gimbal and lens, [`camera`]), the adaptive re-acquisition controller
//! (Rodrigues gimbal update, budget, confirmation, [`reacquire`]), the flight pipeline that
//! chains them into v1 reports ([`pipeline`]) and the durable outbox ([`outbox`], the one
//! module that touches the disk); [`synth`] renders frames with ground truth for tests. No
//! image-format dependencies, so the service never builds them.

pub mod camera;
pub mod clahe;
pub mod delta_t;
pub mod frames;
pub mod outbox;
pub mod palette;
pub mod pipeline;
pub mod publish;
pub mod radiometry;
pub mod reacquire;
pub mod synth;

/// Installs rustls' ring crypto provider for the publishers' TLS (HTTPS, MQTT over TLS);
/// idempotent.
pub fn install_tls_provider() {
    // ring, not aws-lc-rs: aws-lc-rs (which adds post-quantum key exchange) needs cmake to
    // build, which the build machines do not have.
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
}
