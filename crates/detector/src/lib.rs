//! # pvfleet-detector
//!
//! What the drone's companion computer runs, as a library: radiometry (counts → °C,
//! [`radiometry`]), thermal palettes ([`palette`]), CLAHE for the RGB stream ([`clahe`]),
//! the radiometric ΔT detector ([`delta_t`]) and the detector interface the pipeline runs it
//! or the fusion model behind ([`detector`]), the camera model (pixel ↔ WGS84 through the
//! RTK pose, gimbal and lens, [`camera`]), the adaptive re-acquisition controller
//! (Rodrigues gimbal update, budget, confirmation, [`reacquire`]), the flight pipeline that
//! chains them into v1 reports ([`pipeline`]), the durable outbox ([`outbox`]) and its
//! publishers over HTTP(S) and MQTT(S) ([`publish`]), 16-bit TIFF frames and pose logs
//! ([`frames`]), FLIR FFF files and radiometric JPEGs as cameras write them ([`flir`]), palette-rendered JPEGs read back to relative temperatures and screened for hot spots ([`relative`]), RGB → thermal registration ([`registration`]); [`synth`] renders frames
//! with ground truth for tests and [`dataset`] the fusion model's registered thermal + RGB
//! training data. The fusion model: its network ([`fusion`]), its weights and decoding
//! ([`model`], all that inference needs), training ([`train`]) and scoring ([`eval`]). The service does not depend on
//! this crate, so it never builds its image dependencies.

pub mod camera;
pub mod clahe;
pub mod dataset;
pub mod delta_t;
pub mod detector;
pub mod eval;
pub mod flir;
pub mod frames;
pub mod fusion;
pub mod inference;
pub mod model;
pub mod outbox;
pub mod palette;
pub mod pipeline;
pub mod plot;
pub mod publish;
pub mod radiometry;
pub mod reacquire;
pub mod registration;
pub mod relative;
pub mod synth;
pub mod train;

/// Burn's ndarray backend has one global generator, and every module it builds (a fresh
/// network, a network about to be loaded, a single layer) draws from it. Every test that builds
/// one holds this guard, so that a seeded test's draws are not taken by a parallel test
/// between its seed and its network (CI caught exactly that: the seeded start differed).
#[cfg(test)]
pub(crate) fn burn_generator() -> std::sync::MutexGuard<'static, ()> {
    static GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());
    GENERATOR.lock().unwrap_or_else(|e| e.into_inner())
}

/// Installs rustls' ring crypto provider for the publishers' TLS (HTTPS, MQTT over TLS);
/// idempotent.
pub fn install_tls_provider() {
    // ring, not aws-lc-rs: aws-lc-rs (which adds post-quantum key exchange) needs cmake to
    // build, which the build machines do not have.
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
}
