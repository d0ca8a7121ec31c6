//! Radiometry: raw 16-bit thermal counts to °C.
//!
//! **Planck (FLIR-style) model.** A camera's calibration maps a blackbody at temperature
//! `T` (K) to counts `raw(T) = R1 / (R2 · (exp(B / T) − F)) − O`. What the sensor sees of a
//! surface at `d` metres is the object's emission, its reflection of the surroundings, the
//! air's own emission and an IR window's (FLIR's model, as in Thermimage and flirpy): the
//! path is split at the window, half the distance either side, each half transmitting
//! `τ₁ = τ₂ = τ(d/2)` (the two-band water-vapour model cameras use, constants α1, α2, β1,
//! β2, X, from humidity and air temperature), the window transmitting `w` and emitting at
//! its own temperature (its reflection taken as 0):
//!
//! ```text
//! S = ε·τ₁·w·τ₂·raw(T_obj) + (1 − ε)·τ₁·w·τ₂·raw(T_refl) + (1 − τ₁)·w·τ₂·raw(T_atm)
//!     + (1 − w)·τ₂·raw(T_win) + (1 − τ₂)·raw(T_atm)
//! ```
//!
//! Without a window (`w` = 1) this is the
//! one-path model with `τ = τ(d/2)²`, which is not `τ(d)` (the model goes with √d): using
//! `τ(d)` reads a real FLIR frame 0.13 °C off at 50 m. Solving for `raw(T_obj)` and inverting
//! the calibration gives the object temperature.
//!
//! **Linear formats.** Centi-kelvin TIFF (DJI's and many radiometric exports) and a generic
//! gain/offset.
//!
//! Every conversion is described by a [`Radiometry`] value, recorded with each frame.

/// Kelvin at 0 °C.
const KELVIN: f64 = 273.15;

/// A camera's Planck calibration, named and versioned (a profile changes when the camera is
/// recalibrated; frames keep the version they were converted with).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanckProfile {
    /// Camera model or serial.
    pub name: String,
    /// Calibration version.
    pub version: u32,
    /// Planck R1.
    pub r1: f64,
    /// Planck R2.
    pub r2: f64,
    /// Planck B, K.
    pub b: f64,
    /// Planck F.
    pub f: f64,
    /// Planck O, counts.
    pub o: f64,
    /// Atmospheric constants: α1, α2, β1, β2, X.
    pub atm: [f64; 5],
}

impl PlanckProfile {
    /// The calibration constants of the example camera of Tattersall's Thermimage package
    /// (R1 21106.77, R2 0.012545258, B 1501, F 1, O −7340) with FLIR's default atmospheric
    /// constants (α1 0.006569, α2 0.01262, β1 −0.002276, β2 −0.00667, X 1.9). For tests and
    /// as a template: use the constants from your camera's metadata.
    pub fn example_flir() -> Self {
        PlanckProfile {
            name: "FLIR example (Thermimage)".into(),
            version: 1,
            r1: 21106.77,
            r2: 0.012545258,
            b: 1501.0,
            f: 1.0,
            o: -7340.0,
            atm: [0.006569, 0.01262, -0.002276, -0.00667, 1.9],
        }
    }

    /// Counts of a blackbody at `t_c` °C.
    pub fn raw_of(&self, t_c: f64) -> f64 {
        self.r1 / (self.r2 * ((self.b / (t_c + KELVIN)).exp() - self.f)) - self.o
    }

    /// The blackbody temperature, °C, of `raw` counts; `None` outside the calibration's
    /// domain (counts at or below −O, or a non-positive logarithm argument).
    pub fn temp_of(&self, raw: f64) -> Option<f64> {
        let x = raw + self.o;
        if x <= 0.0 {
            return None;
        }
        let arg = self.r1 / (self.r2 * x) + self.f;
        (arg > 1.0).then(|| self.b / arg.ln() - KELVIN)
    }

    /// Transmission of `distance_m` of air at `air_c` °C and relative humidity `rh_pct`.
    pub fn transmission(&self, distance_m: f64, air_c: f64, rh_pct: f64) -> f64 {
        let [a1, a2, b1, b2, x] = self.atm;
        // Water vapour content from humidity and temperature (the cameras' polynomial).
        let h2o = rh_pct / 100.0
            * (1.5587 + 0.06939 * air_c - 0.00027816 * air_c * air_c
                + 0.00000068455 * air_c * air_c * air_c)
                .exp();
        let sd = distance_m.max(0.0).sqrt();
        let w = h2o.sqrt();
        x * (-sd * (a1 + b1 * w)).exp() + (1.0 - x) * (-sd * (a2 + b2 * w)).exp()
    }
}

/// The scene parameters of a Planck conversion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scene {
    /// Emissivity of the object, (0, 1] (glass of PV modules ≈ 0.85 near normal view).
    pub emissivity: f64,
    /// Reflected apparent temperature, °C (the sky for modules seen from above).
    pub reflected_c: f64,
    /// Air temperature, °C.
    pub air_c: f64,
    /// Relative humidity, %.
    pub rh_pct: f64,
    /// Distance to the object, m.
    pub distance_m: f64,
    /// The IR window's temperature, °C (no effect when its transmission is 1).
    pub window_c: f64,
    /// The IR window's transmission, (0, 1]; 1 without a window.
    pub window_transmission: f64,
}

impl Scene {
    /// A scene without an IR window.
    pub fn new(
        emissivity: f64,
        reflected_c: f64,
        air_c: f64,
        rh_pct: f64,
        distance_m: f64,
    ) -> Self {
        Scene {
            emissivity,
            reflected_c,
            air_c,
            rh_pct,
            distance_m,
            window_c: air_c,
            window_transmission: 1.0,
        }
    }

    /// The terms of the sensor signal `S = gain · raw(T_obj) + offset`, in counts.
    fn signal(&self, profile: &PlanckProfile) -> (f64, f64) {
        let t = profile.transmission(self.distance_m / 2.0, self.air_c, self.rh_pct);
        let (e, w) = (self.emissivity, self.window_transmission);
        let atm = profile.raw_of(self.air_c);
        let offset = (1.0 - e) * t * w * t * profile.raw_of(self.reflected_c)
            + (1.0 - t) * w * t * atm
            + (1.0 - w) * t * profile.raw_of(self.window_c)
            + (1.0 - t) * atm;
        (e * t * w * t, offset)
    }
}

/// How a frame's counts became temperatures (recorded with each frame).
#[derive(Debug, Clone, PartialEq)]
pub enum Radiometry {
    /// The Planck model with a camera profile and the scene.
    Planck {
        /// Camera calibration.
        profile: PlanckProfile,
        /// Scene parameters.
        scene: Scene,
    },
    /// Counts are centi-kelvin (`T = v / 100 − 273.15`).
    CentiKelvin,
    /// `T = gain · v + offset`, °C.
    Linear {
        /// °C per count.
        gain: f64,
        /// °C at zero counts.
        offset: f64,
    },
}

/// Why counts could not be converted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RadiometryError {
    /// The scene is not physical.
    #[error("scene: {0}")]
    Scene(&'static str),
}

impl Radiometry {
    /// Checks the parameters once, before a frame is converted.
    pub fn validate(&self) -> Result<(), RadiometryError> {
        if let Radiometry::Planck { scene, .. } = self {
            if !(scene.emissivity > 0.0 && scene.emissivity <= 1.0) {
                return Err(RadiometryError::Scene("emissivity must be within (0, 1]"));
            }
            if !(0.0..=100.0).contains(&scene.rh_pct) {
                return Err(RadiometryError::Scene("humidity must be within [0, 100] %"));
            }
            if !(scene.distance_m >= 0.0 && scene.distance_m.is_finite()) {
                return Err(RadiometryError::Scene("distance must be ≥ 0 m"));
            }
            if !(scene.window_transmission > 0.0 && scene.window_transmission <= 1.0) {
                return Err(RadiometryError::Scene(
                    "IR window transmission must be within (0, 1]",
                ));
            }
        }
        Ok(())
    }

    /// One count value → °C (`None`: outside the calibration's domain).
    pub fn celsius(&self, raw: u16) -> Option<f64> {
        let v = raw as f64;
        match self {
            Radiometry::CentiKelvin => Some(v / 100.0 - KELVIN),
            Radiometry::Linear { gain, offset } => Some(gain * v + offset),
            Radiometry::Planck { profile, scene } => {
                let (gain, offset) = scene.signal(profile);
                profile.temp_of((v - offset) / gain)
            }
        }
    }

    /// The counts an object at `t_c` °C gives (the inverse of [`Self::celsius`], unrounded).
    pub fn counts(&self, t_c: f64) -> f64 {
        match self {
            Radiometry::CentiKelvin => (t_c + KELVIN) * 100.0,
            Radiometry::Linear { gain, offset } => (t_c - offset) / gain,
            Radiometry::Planck { profile, scene } => {
                let (gain, offset) = scene.signal(profile);
                gain * profile.raw_of(t_c) + offset
            }
        }
    }

    /// A whole frame → °C, row-major (`NaN` where a count is outside the calibration). For
    /// a stream of frames, build a [`CountsToCelsius`] once instead.
    pub fn frame(&self, raw: &[u16]) -> Result<Vec<f32>, RadiometryError> {
        self.validate()?;
        Ok(raw
            .iter()
            .map(|&v| self.celsius(v).map_or(f32::NAN, |t| t as f32))
            .collect())
    }
}

/// A conversion table of every 16-bit count for one [`Radiometry`]: built once (about a
/// millisecond) when the camera or the scene changes, then a frame is a table lookup per
/// pixel instead of a logarithm and three Planck terms.
#[derive(Debug, Clone)]
pub struct CountsToCelsius {
    table: Vec<f32>,
    /// What the table converts with (recorded with each frame).
    pub radiometry: Radiometry,
}

impl CountsToCelsius {
    /// Builds the table.
    pub fn new(radiometry: Radiometry) -> Result<Self, RadiometryError> {
        radiometry.validate()?;
        let table = match &radiometry {
            // The scene terms are the same for every count: work them out once.
            Radiometry::Planck { profile, scene } => {
                let (gain, offset) = scene.signal(profile);
                (0..=u16::MAX)
                    .map(|v| {
                        profile
                            .temp_of((v as f64 - offset) / gain)
                            .map_or(f32::NAN, |t| t as f32)
                    })
                    .collect()
            }
            r => (0..=u16::MAX)
                .map(|v| r.celsius(v).map_or(f32::NAN, |t| t as f32))
                .collect(),
        };
        Ok(CountsToCelsius { table, radiometry })
    }

    /// One frame → °C.
    pub fn frame(&self, raw: &[u16]) -> Vec<f32> {
        raw.iter().map(|&v| self.table[v as usize]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        Scene::new(0.95, 20.0, 20.0, 50.0, 10.0)
    }

    #[test]
    fn the_blackbody_example_by_hand() {
        // Thermimage's raw2temp example at blackbody settings (ε 1, distance 0): 18109
        // counts. By hand: 18109 − 7340 = 10769; R1 / (R2 · 10769) + 1 = 157.232;
        // B / ln(157.232) = 296.78 K = 23.63 °C.
        let r = Radiometry::Planck {
            profile: PlanckProfile::example_flir(),
            scene: Scene {
                emissivity: 1.0,
                distance_m: 0.0,
                ..scene()
            },
        };
        let t = r.celsius(18109).unwrap();
        assert!((t - 23.63).abs() < 0.01, "{t}");
    }

    #[test]
    fn temperatures_round_trip_through_counts() {
        let r = Radiometry::Planck {
            profile: PlanckProfile::example_flir(),
            scene: scene(),
        };
        for t in [-10.0, 0.0, 25.0, 45.0, 70.0, 110.0] {
            let c = r.counts(t);
            let back = r.celsius(c.round() as u16).unwrap();
            // One count is a few hundredths of a kelvin here.
            assert!((back - t).abs() < 0.05, "{t} → {c} → {back}");
        }
        for r in [
            Radiometry::CentiKelvin,
            Radiometry::Linear {
                gain: 0.04,
                offset: -273.15,
            },
        ] {
            let c = r.counts(36.6);
            assert!((r.celsius(c.round() as u16).unwrap() - 36.6).abs() < 0.05);
        }
    }

    #[test]
    fn a_scene_all_at_one_temperature_reads_that_temperature_whatever_epsilon_and_tau() {
        // Object, surroundings and air at 30 °C: the sensor sees a blackbody at 30 °C, so
        // the correction must give 30 °C for any emissivity and distance (Kirchhoff).
        let p = PlanckProfile::example_flir();
        let s = p.raw_of(30.0);
        for (e, d) in [(1.0, 0.0), (0.85, 5.0), (0.5, 50.0), (0.95, 200.0)] {
            let r = Radiometry::Planck {
                profile: p.clone(),
                scene: Scene {
                    window_c: 30.0,
                    window_transmission: if d > 10.0 { 0.9 } else { 1.0 },
                    ..Scene::new(e, 30.0, 30.0, 60.0, d)
                },
            };
            let t = r.celsius(s.round() as u16).unwrap();
            assert!((t - 30.0).abs() < 0.05, "ε {e}, d {d}: {t}");
        }
    }

    #[test]
    fn low_emissivity_and_a_cold_sky_mean_a_hotter_object_than_the_blackbody_reading() {
        let p = PlanckProfile::example_flir();
        let s = p.raw_of(40.0).round() as u16; // what a blackbody at 40 °C would give
        let r = Radiometry::Planck {
            profile: p,
            scene: Scene {
                emissivity: 0.85,
                reflected_c: -20.0, // clear sky
                ..scene()
            },
        };
        assert!(r.celsius(s).unwrap() > 40.0);
    }

    #[test]
    fn a_warm_ir_window_adds_counts_that_are_taken_out_again() {
        // The same counts behind a window warmer than the object read colder than without
        // it, and the conversion round-trips through the window.
        let p = PlanckProfile::example_flir();
        let open = Radiometry::Planck {
            profile: p.clone(),
            scene: scene(),
        };
        let windowed = Radiometry::Planck {
            profile: p,
            scene: Scene {
                window_c: 60.0,
                window_transmission: 0.8,
                ..scene()
            },
        };
        let raw = open.counts(40.0).round() as u16;
        assert!(windowed.celsius(raw).unwrap() < 40.0);
        let back = windowed
            .celsius(windowed.counts(40.0).round() as u16)
            .unwrap();
        assert!((back - 40.0).abs() < 0.05, "{back}");
        let bad = Radiometry::Planck {
            profile: PlanckProfile::example_flir(),
            scene: Scene {
                window_transmission: 0.0,
                ..scene()
            },
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn the_table_gives_what_the_formula_gives() {
        let r = Radiometry::Planck {
            profile: PlanckProfile::example_flir(),
            scene: scene(),
        };
        let t = CountsToCelsius::new(r.clone()).unwrap();
        let raw: Vec<u16> = (0..2000).map(|k| 7000 + k * 17).collect();
        for (a, b) in t.frame(&raw).iter().zip(r.frame(&raw).unwrap()) {
            assert!(a == &b || (a.is_nan() && b.is_nan()), "{a} {b}");
        }
        assert!(CountsToCelsius::new(Radiometry::Planck {
            profile: PlanckProfile::example_flir(),
            scene: Scene {
                rh_pct: 120.0,
                ..scene()
            },
        })
        .is_err());
    }

    #[test]
    fn air_transmits_less_over_distance_and_in_humid_air() {
        let p = PlanckProfile::example_flir();
        assert!((p.transmission(0.0, 20.0, 50.0) - 1.0).abs() < 1e-12);
        let near = p.transmission(10.0, 20.0, 50.0);
        let far = p.transmission(100.0, 20.0, 50.0);
        let humid = p.transmission(100.0, 30.0, 95.0);
        assert!(
            1.0 > near && near > far && far > humid && humid > 0.5,
            "{near} {far} {humid}"
        );
    }

    #[test]
    fn bad_scenes_and_out_of_domain_counts_are_refused() {
        let bad = Radiometry::Planck {
            profile: PlanckProfile::example_flir(),
            scene: Scene {
                emissivity: 1.5,
                ..scene()
            },
        };
        assert!(bad.frame(&[20000]).is_err());
        let ok = Radiometry::Planck {
            profile: PlanckProfile::example_flir(),
            scene: Scene {
                emissivity: 1.0,
                distance_m: 0.0,
                ..scene()
            },
        };
        let t = ok.frame(&[100, 18109]).unwrap();
        assert!(t[0].is_nan(), "counts below −O are outside the calibration");
        assert!((t[1] - 23.63).abs() < 0.01);
    }
}
