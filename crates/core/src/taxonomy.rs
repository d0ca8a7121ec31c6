//! The defect taxonomy: canonical classes, the labels each is known by, and the defaults
//! O&M needs from a class: its IEC TS 62446-3 class of abnormality and a power-loss factor.
//!
//! Aliases cover the paper's labels (`hotspot_single`, ...), the PVF-10 folder names and
//! the InfraredSolarModules classes. Matching ignores case, spaces, `-` and `_`. An unknown
//! label is never rejected: it becomes [`DefectClass::Other`] and the caller keeps the
//! original label. Where each default comes from is documented in `docs/TAXONOMY.md`.

use serde::{Deserialize, Serialize};
use std::fmt;

/// IEC TS 62446-3:2017 class of abnormality (CoA).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(into = "u8", try_from = "u8")]
pub enum ClassOfAbnormality {
    /// CoA 1: no abnormality (or nothing attributable to the module).
    NoAbnormality = 1,
    /// CoA 2: thermal abnormality; investigate, plan a repair.
    ThermalAbnormality = 2,
    /// CoA 3: safety-relevant abnormality; act promptly.
    SafetyRelevant = 3,
}

impl ClassOfAbnormality {
    /// The CoA as its number, 1 to 3.
    pub fn number(self) -> u8 {
        self as u8
    }

    /// The severity word used in exports and KML styles.
    pub fn severity(self) -> &'static str {
        match self {
            Self::NoAbnormality => "none",
            Self::ThermalAbnormality => "thermal",
            Self::SafetyRelevant => "safety",
        }
    }
}

impl From<ClassOfAbnormality> for u8 {
    fn from(c: ClassOfAbnormality) -> u8 {
        c as u8
    }
}

impl TryFrom<u8> for ClassOfAbnormality {
    type Error = String;
    fn try_from(v: u8) -> Result<Self, String> {
        match v {
            1 => Ok(Self::NoAbnormality),
            2 => Ok(Self::ThermalAbnormality),
            3 => Ok(Self::SafetyRelevant),
            _ => Err(format!("class of abnormality must be 1, 2 or 3, not {v}")),
        }
    }
}

macro_rules! classes {
    ($( $(#[$doc:meta])* $variant:ident => $name:literal, code $code:literal, coa $coa:literal, loss $loss:literal,
        aliases [$($alias:literal),* $(,)?] ;)*) => {
        /// A canonical defect class. Serialised as its snake_case name.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(rename_all = "snake_case")]
        pub enum DefectClass {
            $( $(#[$doc])* $variant, )*
        }

        impl DefectClass {
            /// Every canonical class, in declaration order.
            pub const ALL: &'static [DefectClass] = &[$(DefectClass::$variant),*];

            /// The canonical snake_case name.
            pub fn name(self) -> &'static str {
                match self { $(DefectClass::$variant => $name,)* }
            }

            /// The class's stable numeric code (SCADA alarm codes, Modbus registers;
            /// docs/SCADA.md). Codes are never reused or renumbered.
            pub fn code(self) -> u16 {
                match self { $(DefectClass::$variant => $code,)* }
            }

            /// The default IEC TS 62446-3 class of abnormality.
            pub fn default_coa(self) -> ClassOfAbnormality {
                match self { $(DefectClass::$variant => coa($coa),)* }
            }

            /// The default fraction of the module's power lost, [0, 1].
            pub fn power_loss_fraction(self) -> f64 {
                match self { $(DefectClass::$variant => $loss,)* }
            }

            /// The labels (besides the canonical name) that map to this class.
            pub fn aliases(self) -> &'static [&'static str] {
                match self { $(DefectClass::$variant => &[$($alias),*],)* }
            }
        }
    };
}

const fn coa(n: u8) -> ClassOfAbnormality {
    match n {
        1 => ClassOfAbnormality::NoAbnormality,
        2 => ClassOfAbnormality::ThermalAbnormality,
        _ => ClassOfAbnormality::SafetyRelevant,
    }
}

classes! {
    /// One hot cell or a local hot spot on one cell (paper `hotspot_single`; PVF-10
    /// "hot cell"; InfraredSolarModules "Cell" and "Hot-Spot").
    HotspotSingle => "hotspot_single", code 1, coa 2, loss 0.05,
        aliases ["hotspot", "hot cell", "hot_cell", "cell", "hot-spot", "single hotspot"];
    /// Several hot cells or hot spots on one module (InfraredSolarModules "Cell-Multi",
    /// "Hot-Spot-Multi").
    HotspotMulti => "hotspot_multi", code 2, coa 2, loss 0.15,
        aliases ["cell-multi", "hot-spot-multi", "multi hotspot", "hotspots"];
    /// A substring (one bypass-diode section) not producing: an activated or failed bypass
    /// diode or an open substring (PVF-10 "substring open circuit"; InfraredSolarModules
    /// "Diode").
    SubstringOpen => "substring_open", code 3, coa 2, loss 0.333,
        aliases ["substring open circuit", "diode", "bypass diode", "bypass_diode", "substring"];
    /// Two or more substrings of one module not producing (InfraredSolarModules
    /// "Diode-Multi").
    SubstringOpenMulti => "substring_open_multi", code 4, coa 2, loss 0.667,
        aliases ["diode-multi", "multi diode", "bypass diode multi"];
    /// The whole module not producing: short-circuited or disconnected (PVF-10 "short
    /// circuit panel"; InfraredSolarModules "Offline-Module").
    ModuleOffline => "module_offline", code 5, coa 2, loss 1.0,
        aliases ["short circuit panel", "offline-module", "offline module", "module short circuit", "panel short circuit"];
    /// A whole string not producing, every module of it warm (PVF-10 "string short circuit").
    StringOffline => "string_offline", code 6, coa 2, loss 1.0,
        aliases ["string short circuit", "string open circuit", "string"];
    /// Overheated junction box (PVF-10 "junction box heat"): a fire risk.
    JunctionBoxHeat => "junction_box_heat", code 7, coa 3, loss 0.0,
        aliases ["junction box heat", "junction box", "jbox", "hot junction box"];
    /// Broken front glass (PVF-10 "break"): an electric-shock and water-ingress risk.
    GlassBreakage => "glass_breakage", code 8, coa 3, loss 0.10,
        aliases ["break", "broken glass", "glass break", "broken module"];
    /// Cell cracks visible thermally (InfraredSolarModules "Cracking").
    Cracking => "cracking", code 9, coa 2, loss 0.05,
        aliases ["cracking", "crack", "cell crack", "microcrack"];
    /// Soiling, including dirt collected along the lower frame edge (InfraredSolarModules
    /// "Soiling"; PVF-10 "bottom dirt").
    Soiling => "soiling", code 10, coa 2, loss 0.03,
        aliases ["soiling", "bottom dirt", "dirt", "dust"];
    /// Debris lying on the module: leaves, droppings, litter (PVF-10 "debris cover").
    DebrisCover => "debris_cover", code 11, coa 2, loss 0.05,
        aliases ["debris cover", "debris", "bird droppings"];
    /// Vegetation shading or touching the module (InfraredSolarModules "Vegetation").
    Vegetation => "vegetation", code 12, coa 2, loss 0.05,
        aliases ["vegetation", "weeds", "plants"];
    /// Shadow from a structure or neighbouring row: not a module fault
    /// (InfraredSolarModules "Shadowing"; PVF-10 "shadow").
    Shading => "shading", code 13, coa 1, loss 0.0,
        aliases ["shadow", "shadowing", "shade", "shaded"];
    /// A healthy module (PVF-10 "healthy panel"; InfraredSolarModules "No-Anomaly").
    NoAnomaly => "no_anomaly", code 14, coa 1, loss 0.0,
        aliases ["healthy panel", "no-anomaly", "healthy", "normal", "none"];
    /// A label this taxonomy does not know; the original label is kept beside it. Treated
    /// as a thermal abnormality until a person looks, never silently dropped.
    Other => "other", code 99, coa 2, loss 0.0,
        aliases [];
}

/// Lower-cases and drops separators so "Hot-Spot", "hot spot" and "hot_spot" compare equal.
fn normalise(label: &str) -> String {
    label
        .chars()
        .filter(|c| !matches!(c, ' ' | '-' | '_' | '\t'))
        .flat_map(char::to_lowercase)
        .collect()
}

impl DefectClass {
    /// Maps any label to its canonical class; an unknown one is [`DefectClass::Other`].
    ///
    /// ```
    /// use pvfleet_core::taxonomy::DefectClass;
    /// assert_eq!(DefectClass::from_label("Hot-Spot-Multi"), DefectClass::HotspotMulti);
    /// assert_eq!(DefectClass::from_label("substring open circuit"), DefectClass::SubstringOpen);
    /// assert_eq!(DefectClass::from_label("bird nest"), DefectClass::Other);
    /// ```
    pub fn from_label(label: &str) -> DefectClass {
        // Canonical names (what the store and most reports carry) need no normalising.
        if let Some(&class) = Self::ALL.iter().find(|c| c.name() == label) {
            return class;
        }
        // Every name and alias normalised once: this runs for every detection and every
        // exported row, and normalising the whole table per call was a third of an export.
        static KEYS: std::sync::OnceLock<Vec<(String, DefectClass)>> = std::sync::OnceLock::new();
        let keys = KEYS.get_or_init(|| {
            Self::ALL
                .iter()
                .flat_map(|&c| {
                    std::iter::once(normalise(c.name()))
                        .chain(c.aliases().iter().map(|a| normalise(a)))
                        .map(move |k| (k, c))
                })
                .collect()
        });
        let key = normalise(label);
        keys.iter()
            .find(|(k, _)| *k == key)
            .map(|(_, c)| *c)
            .unwrap_or(DefectClass::Other)
    }

    /// Whether this class is a fault to act on (everything but healthy modules and shading).
    pub fn is_fault(self) -> bool {
        !matches!(self, DefectClass::NoAnomaly | DefectClass::Shading)
    }
}

impl fmt::Display for DefectClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_dataset_label_maps_to_a_known_class() {
        let pvf10 = [
            ("bottom dirt", DefectClass::Soiling),
            ("break", DefectClass::GlassBreakage),
            ("debris cover", DefectClass::DebrisCover),
            ("junction box heat", DefectClass::JunctionBoxHeat),
            ("hot cell", DefectClass::HotspotSingle),
            ("shadow", DefectClass::Shading),
            ("short circuit panel", DefectClass::ModuleOffline),
            ("string short circuit", DefectClass::StringOffline),
            ("substring open circuit", DefectClass::SubstringOpen),
            ("healthy panel", DefectClass::NoAnomaly),
        ];
        let ism = [
            ("Cell", DefectClass::HotspotSingle),
            ("Cell-Multi", DefectClass::HotspotMulti),
            ("Cracking", DefectClass::Cracking),
            ("Hot-Spot", DefectClass::HotspotSingle),
            ("Hot-Spot-Multi", DefectClass::HotspotMulti),
            ("Shadowing", DefectClass::Shading),
            ("Diode", DefectClass::SubstringOpen),
            ("Diode-Multi", DefectClass::SubstringOpenMulti),
            ("Vegetation", DefectClass::Vegetation),
            ("Soiling", DefectClass::Soiling),
            ("Offline-Module", DefectClass::ModuleOffline),
            ("No-Anomaly", DefectClass::NoAnomaly),
        ];
        for (label, class) in pvf10.iter().chain(ism.iter()) {
            assert_eq!(DefectClass::from_label(label), *class, "{label}");
        }
        assert_eq!(
            DefectClass::from_label("hotspot_single"),
            DefectClass::HotspotSingle
        );
        assert_eq!(
            DefectClass::from_label("  HOT_SPOT "),
            DefectClass::HotspotSingle
        );
    }

    #[test]
    fn unknown_labels_become_other() {
        assert_eq!(DefectClass::from_label("snail trail"), DefectClass::Other);
        assert_eq!(DefectClass::from_label(""), DefectClass::Other);
    }

    #[test]
    fn aliases_are_unambiguous() {
        let mut seen = std::collections::HashMap::new();
        for &c in DefectClass::ALL {
            for label in std::iter::once(c.name()).chain(c.aliases().iter().copied()) {
                if let Some(prev) = seen.insert(normalise(label), c) {
                    assert_eq!(prev, c, "{label} maps to both {prev} and {c}");
                }
            }
        }
    }

    #[test]
    fn defaults_are_in_range_and_names_round_trip_through_serde() {
        for &c in DefectClass::ALL {
            let loss = c.power_loss_fraction();
            assert!((0.0..=1.0).contains(&loss));
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(json, format!("\"{}\"", c.name()));
            assert_eq!(serde_json::from_str::<DefectClass>(&json).unwrap(), c);
            assert_eq!(DefectClass::from_label(c.name()), c);
        }
        assert_eq!(DefectClass::JunctionBoxHeat.default_coa().number(), 3);
        assert_eq!(DefectClass::NoAnomaly.default_coa().number(), 1);
    }
}

/// A site's ΔT thresholds for the class of abnormality (docs/SEVERITY.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeverityThresholds {
    /// ΔT (K, at 1000 W/m²) from which a hot spot is a thermal abnormality (CoA 2).
    pub coa2_delta_t_k: f64,
    /// ΔT from which any fault is safety-relevant (CoA 3).
    pub coa3_delta_t_k: f64,
}

impl Default for SeverityThresholds {
    /// 10 K and 40 K: below 10 K a hot spot is within the spread of healthy cells under
    /// field conditions; 40 K is where cell and backsheet damage (and fire risk) begins.
    fn default() -> Self {
        SeverityThresholds {
            coa2_delta_t_k: 10.0,
            coa3_delta_t_k: 40.0,
        }
    }
}

impl SeverityThresholds {
    /// Checks the order and range of the thresholds: 0 < CoA 2 < CoA 3 ≤ 500 K.
    pub fn validate(&self) -> Result<(), String> {
        let (a, b) = (self.coa2_delta_t_k, self.coa3_delta_t_k);
        if !(a.is_finite() && b.is_finite() && a > 0.0 && b > a && b <= 500.0) {
            return Err(format!(
                "ΔT thresholds must satisfy 0 < coa2_delta_t_k < coa3_delta_t_k ≤ 500 K, got {a} and {b}"
            ));
        }
        Ok(())
    }

    /// The class of abnormality of a defect of `class` whose hottest sighting is `delta_t_k`
    /// over its module's reference. Hot-spot-like classes (heat is the fault) are graded by
    /// ΔT alone when it is known; every other fault keeps at least its class's CoA and is
    /// raised to CoA 3 by a ΔT at or above `coa3_delta_t_k`; shading and healthy modules
    /// stay CoA 1. Without ΔT, the class's default.
    pub fn grade(&self, class: DefectClass, delta_t_k: Option<f64>) -> ClassOfAbnormality {
        use ClassOfAbnormality as C;
        let Some(dt) = delta_t_k else {
            return class.default_coa();
        };
        let by_heat = if dt >= self.coa3_delta_t_k {
            C::SafetyRelevant
        } else if dt >= self.coa2_delta_t_k {
            C::ThermalAbnormality
        } else {
            C::NoAbnormality
        };
        match class {
            DefectClass::Shading | DefectClass::NoAnomaly => C::NoAbnormality,
            DefectClass::HotspotSingle
            | DefectClass::HotspotMulti
            | DefectClass::Cracking
            | DefectClass::Soiling
            | DefectClass::DebrisCover
            | DefectClass::Vegetation => by_heat,
            _ => class.default_coa().max(if by_heat == C::SafetyRelevant {
                C::SafetyRelevant
            } else {
                C::NoAbnormality
            }),
        }
    }
}

#[cfg(test)]
mod severity_tests {
    use super::*;
    use ClassOfAbnormality as C;

    #[test]
    fn hot_spots_are_graded_by_delta_t_alone() {
        let t = SeverityThresholds::default();
        let g = |dt| t.grade(DefectClass::HotspotSingle, Some(dt));
        assert_eq!(g(3.0), C::NoAbnormality);
        assert_eq!(g(10.0), C::ThermalAbnormality);
        assert_eq!(g(39.9), C::ThermalAbnormality);
        assert_eq!(g(40.0), C::SafetyRelevant);
        assert_eq!(
            t.grade(DefectClass::HotspotSingle, None),
            C::ThermalAbnormality
        );
    }

    #[test]
    fn other_faults_keep_their_class_and_only_escalate() {
        let t = SeverityThresholds::default();
        assert_eq!(
            t.grade(DefectClass::ModuleOffline, Some(2.0)),
            C::ThermalAbnormality
        );
        assert_eq!(
            t.grade(DefectClass::ModuleOffline, Some(45.0)),
            C::SafetyRelevant
        );
        assert_eq!(
            t.grade(DefectClass::JunctionBoxHeat, Some(1.0)),
            C::SafetyRelevant
        );
        assert_eq!(t.grade(DefectClass::Shading, Some(80.0)), C::NoAbnormality);
    }

    #[test]
    fn thresholds_must_be_ordered() {
        assert!(SeverityThresholds::default().validate().is_ok());
        for (a, b) in [
            (0.0, 5.0),
            (10.0, 10.0),
            (20.0, 10.0),
            (10.0, 900.0),
            (f64::NAN, 40.0),
        ] {
            let t = SeverityThresholds {
                coa2_delta_t_k: a,
                coa3_delta_t_k: b,
            };
            assert!(t.validate().is_err(), "{a} {b}");
        }
    }

    #[test]
    fn class_codes_are_unique_and_stable() {
        let mut codes: Vec<u16> = DefectClass::ALL.iter().map(|c| c.code()).collect();
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), DefectClass::ALL.len());
        // The published table (docs/SCADA.md) starts and ends so.
        assert_eq!(DefectClass::HotspotSingle.code(), 1);
        assert_eq!(DefectClass::Other.code(), 99);
    }
}
