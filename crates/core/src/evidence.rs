//! Evidence that a defect is real: seen, and also not seen where the fleet looked.
//!
//! A real fault persists. Every flight that images its place has a good chance to detect it,
//! and so does every frame of one flight. Glare, shadows and moving heat do not: a specular
//! reflection follows the drone, so it shows in one frame or two and rarely in the next
//! flight. Consolidation alone cannot tell the two apart (a detection seen once is a defect
//! of its own: noise is never dropped); this model can, from two counts:
//!
//! - **across flights**: `flights_seen` of `flights_covering` (flights whose reported
//!   coverage contains the defect, plus the flights that saw it);
//! - **within flights**: `frames_seen` of `frames_covering` summed over its sightings that
//!   state them (the onboard pipeline counts the frames that imaged each detection).
//!
//! Each count is read as Bernoulli trials under two hypotheses, real (detection rate `pd`)
//! and not real (re-appearance rate `pf`). The first sighting of a flight, and the first
//! frame of a sighting, is what made the defect exist at all, so it is not counted again:
//! `prior` is the chance that a defect seen once is real. The log-odds are
//!
//! ```text
//! logit(p_real) = logit(prior)
//!               + (flights_seen − 1) · ln(pd / pf) + (flights_covering − flights_seen) · ln((1 − pd) / (1 − pf))
//!               + clamp(Σ frames term, ±frames_cap)
//! ```
//!
//! with the frames term written the same way with the per-frame rates, per sighting. Frames
//! of one flight share a viewpoint, so their weight is capped: one flight alone can make a
//! defect `probable` or `transient`, never `confirmed` (the default cap, ln 24, moves an
//! even prior to 0.96 or 0.04 at most).
//!
//! States: `unconfirmed` when nothing but the one sighting flight is known (no coverage and
//! no frame counts: no guess, `p_real` is `None`); else `confirmed` at `p_real ≥ confirmed`
//! and seen by two flights or more, `probable` at `p_real ≥ probable`, `transient` at
//! `p_real ≤ transient` (looked at again and not re-seen), `unconfirmed` between. Defaults
//! and their reasons: docs/EVIDENCE.md.

use crate::taxonomy::DefectClass;

/// What names one flight: the UAV and its flight id (`""` when the report gave none), as the
/// service counts `flights_seen` and `flights_covering`.
pub fn flight_key(uav: &str, flight_id: Option<&str>) -> String {
    format!("{uav}\u{1f}{}", flight_id.unwrap_or(""))
}

/// A flight as a number: the 64-bit FNV-1a hash of its [`flight_key`], stable across
/// versions and machines (accumulators store it). Sets of flights are kept as these numbers
/// so that a defect seen by hundreds of flights costs eight bytes for each, and comparing
/// two sets compares integers; at 64 bits two flights of one defect collide with a
/// chance of about n² / 2⁶⁵ (below 10⁻¹¹ for a million flights).
pub fn flight_hash(key: &str) -> u64 {
    fnv1a(FNV_OFFSET, key.as_bytes())
}

/// [`flight_hash`] of `flight_key(uav, flight_id)`, without building the key.
pub fn flight_of(uav: &str, flight_id: Option<&str>) -> u64 {
    let h = fnv1a(FNV_OFFSET, uav.as_bytes());
    let h = fnv1a(h, "\u{1f}".as_bytes());
    fnv1a(h, flight_id.unwrap_or("").as_bytes())
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Per-flight and per-frame detection and re-appearance rates, and the state thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct EvidenceParams {
    /// P(real | seen once), before any other evidence.
    pub prior: f64,
    /// P(a flight covering a real defect detects it).
    pub flight_detect: f64,
    /// P(a flight covering the place of a false alarm shows it again).
    pub flight_false: f64,
    /// P(a frame imaging a real defect detects it).
    pub frame_detect: f64,
    /// P(a frame imaging the place of a false alarm shows it again).
    pub frame_false: f64,
    /// The largest |log-odds| the frame counts may add.
    pub frames_cap: f64,
    /// `confirmed` from this `p_real` on (with two flights or more).
    pub confirmed: f64,
    /// `probable` from this `p_real` on.
    pub probable: f64,
    /// `transient` up to this `p_real`.
    pub transient: f64,
}

impl Default for EvidenceParams {
    fn default() -> Self {
        EvidenceParams {
            prior: 0.5,
            flight_detect: 0.85,
            flight_false: 0.05,
            frame_detect: 0.7,
            frame_false: 0.25,
            frames_cap: 24f64.ln(),
            confirmed: 0.95,
            probable: 0.5,
            transient: 0.05,
        }
    }
}

impl EvidenceParams {
    /// The parameters for a class: the defaults, with the per-flight detection rate lower
    /// for the classes a thermal camera finds less reliably (soiling and shading move with
    /// the sun; cracks need a sharp view).
    pub fn for_class(class: DefectClass) -> Self {
        let mut p = EvidenceParams::default();
        if matches!(
            class,
            DefectClass::Soiling | DefectClass::Shading | DefectClass::Cracking
        ) {
            p.flight_detect = 0.7;
        }
        p
    }
}

/// How sure the fleet is that a defect is real.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum EvidenceState {
    /// Seen again and again where looked: real.
    Confirmed,
    /// More likely real than not.
    Probable,
    /// Not enough known either way (no coverage information: no guess).
    Unconfirmed,
    /// Looked at again and not re-seen: glare, a shadow, moving heat.
    Transient,
}

impl EvidenceState {
    /// Every state, in order of certainty.
    pub const ALL: [EvidenceState; 4] = [
        EvidenceState::Confirmed,
        EvidenceState::Probable,
        EvidenceState::Unconfirmed,
        EvidenceState::Transient,
    ];

    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            EvidenceState::Confirmed => "confirmed",
            EvidenceState::Probable => "probable",
            EvidenceState::Unconfirmed => "unconfirmed",
            EvidenceState::Transient => "transient",
        }
    }

    /// The state of a wire name.
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.name() == s)
    }
}

/// What is known of a defect's sightings.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EvidenceCounts {
    /// Distinct flights that saw it.
    pub flights_seen: u32,
    /// Distinct flights that imaged its place (its coverage contains it, or it saw it).
    pub flights_covering: u32,
    /// Sightings that stated their frame counts.
    pub framed_sightings: u32,
    /// Frames that saw it, over those sightings.
    pub frames_seen: u32,
    /// Frames that imaged it, over those sightings.
    pub frames_covering: u32,
}

/// A defect's evidence, as every answer carries it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evidence {
    /// The state.
    pub state: EvidenceState,
    /// P(real), `None` when nothing beyond the one sighting flight is known.
    pub p_real: Option<f64>,
    /// Distinct flights that saw it.
    pub flights_seen: u32,
    /// Distinct flights that imaged its place.
    pub flights_covering: u32,
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

/// The log-likelihood ratio of `seen` of `covering` trials, the first success given.
fn trials_llr(seen: u32, covering: u32, detect: f64, false_: f64) -> f64 {
    let seen = seen.max(1);
    let covering = covering.max(seen);
    (seen - 1) as f64 * (detect / false_).ln()
        + (covering - seen) as f64 * ((1.0 - detect) / (1.0 - false_)).ln()
}

/// Assesses a defect's evidence.
pub fn assess(c: EvidenceCounts, params: &EvidenceParams) -> Evidence {
    let flights_seen = c.flights_seen.max(1);
    let flights_covering = c.flights_covering.max(flights_seen);
    let out = |state, p_real| Evidence {
        state,
        p_real,
        flights_seen,
        flights_covering,
    };
    if flights_covering <= 1 && c.framed_sightings == 0 {
        return out(EvidenceState::Unconfirmed, None);
    }
    let mut frames = 0.0;
    if c.framed_sightings > 0 {
        // Per sighting, its first frame is the sighting itself.
        let seen = c.frames_seen.max(c.framed_sightings);
        let covering = c.frames_covering.max(seen);
        frames = (seen - c.framed_sightings) as f64
            * (params.frame_detect / params.frame_false).ln()
            + (covering - seen) as f64
                * ((1.0 - params.frame_detect) / (1.0 - params.frame_false)).ln();
        frames = frames.clamp(-params.frames_cap, params.frames_cap);
    }
    let z = logit(params.prior)
        + trials_llr(
            flights_seen,
            flights_covering,
            params.flight_detect,
            params.flight_false,
        )
        + frames;
    let p = 1.0 / (1.0 + (-z).exp());
    let state = if p >= params.confirmed && flights_seen >= 2 {
        EvidenceState::Confirmed
    } else if p >= params.probable {
        EvidenceState::Probable
    } else if p <= params.transient {
        EvidenceState::Transient
    } else {
        EvidenceState::Unconfirmed
    };
    out(state, Some(p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_flight_hash_is_fnv1a_of_its_key() {
        // Published FNV-1a 64 vectors: the stored numbers must never change.
        assert_eq!(flight_hash(""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(flight_hash("a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(flight_hash("foobar"), 0x8594_4171_f739_67e8);
    }

    proptest! {
        #[test]
        fn flight_of_hashes_the_flight_key(uav in "\\PC{0,12}", flight in proptest::option::of("\\PC{0,12}")) {
            prop_assert_eq!(
                flight_of(&uav, flight.as_deref()),
                flight_hash(&flight_key(&uav, flight.as_deref()))
            );
        }
    }

    fn flights(seen: u32, covering: u32) -> Evidence {
        assess(
            EvidenceCounts {
                flights_seen: seen,
                flights_covering: covering,
                ..Default::default()
            },
            &EvidenceParams::default(),
        )
    }

    #[test]
    fn a_glare_seen_once_and_covered_five_times_is_transient() {
        let e = flights(1, 5);
        assert_eq!(e.state, EvidenceState::Transient, "{e:?}");
        assert!(e.p_real.unwrap() < 1e-3);
    }

    #[test]
    fn a_defect_seen_by_three_of_four_covering_flights_is_confirmed() {
        let e = flights(3, 4);
        assert_eq!(e.state, EvidenceState::Confirmed, "{e:?}");
        assert!(e.p_real.unwrap() > 0.95);
    }

    #[test]
    fn without_coverage_nothing_is_guessed() {
        let e = flights(1, 1);
        assert_eq!(e.state, EvidenceState::Unconfirmed);
        assert_eq!(e.p_real, None);
        // Seen by two flights that sent no coverage: their sightings are evidence enough
        // to lean, not to confirm without a miss being possible to see.
        assert_eq!(flights(2, 2).state, EvidenceState::Probable);
        assert_eq!(flights(3, 3).state, EvidenceState::Confirmed);
    }

    #[test]
    fn frames_decide_within_one_flight_but_never_confirm_alone() {
        let p = EvidenceParams::default();
        let one_flight = |seen, covering| {
            assess(
                EvidenceCounts {
                    flights_seen: 1,
                    flights_covering: 1,
                    framed_sightings: 1,
                    frames_seen: seen,
                    frames_covering: covering,
                },
                &p,
            )
        };
        // A real defect: in 5 of the 6 frames that imaged it.
        assert_eq!(one_flight(5, 6).state, EvidenceState::Probable);
        // Glare: in 1 of 6.
        assert_eq!(one_flight(1, 6).state, EvidenceState::Transient);
        // However many frames: not confirmed by one flight.
        assert_eq!(one_flight(60, 60).state, EvidenceState::Probable);
        assert!(one_flight(60, 60).p_real.unwrap() < 0.961);
    }

    #[test]
    fn a_real_defect_missed_by_the_second_pass_stays_probable() {
        // Seen well in pass one (5 of 6 frames), not seen in pass two.
        let e = assess(
            EvidenceCounts {
                flights_seen: 1,
                flights_covering: 2,
                framed_sightings: 1,
                frames_seen: 5,
                frames_covering: 6,
            },
            &EvidenceParams::default(),
        );
        assert_eq!(e.state, EvidenceState::Probable, "{e:?}");
    }

    #[test]
    fn names_round_trip() {
        for s in EvidenceState::ALL {
            assert_eq!(EvidenceState::from_name(s.name()), Some(s));
        }
        assert_eq!(EvidenceState::from_name("real"), None);
    }

    proptest! {
        #[test]
        fn more_sightings_never_lower_p_real_and_more_misses_never_raise_it(
            seen in 1u32..20, extra in 0u32..20, fs in 0u32..30, fc in 0u32..30,
        ) {
            let p = EvidenceParams::default();
            let at = |s: u32, c: u32| assess(EvidenceCounts {
                flights_seen: s, flights_covering: c, framed_sightings: 1,
                frames_seen: 1 + fs, frames_covering: 1 + fs + fc,
            }, &p).p_real.unwrap();
            let base = at(seen, seen + extra);
            prop_assert!(at(seen + 1, seen + extra + 1) >= base - 1e-12);
            prop_assert!(at(seen, seen + extra + 1) <= base + 1e-12);
            prop_assert!((0.0..=1.0).contains(&base));
        }
    }
}
