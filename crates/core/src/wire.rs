//! The v1 report contract's fields as data: which fields a report and a detection have,
//! their JSON types, bounds and meaning.
//!
//! The parser ([`crate::report::parse_report`]) reads from these tables which fields it
//! knows (every other is kept as sent) and the bounds it enforces, and the service builds
//! its OpenAPI description of a report from the same tables, so the contract is written
//! once: a field added here is parsed, kept apart from the unknown ones and described, or
//! the parser's own tests fail. (The core crate is linked on board and carries no OpenAPI
//! dependency; the tables are plain data.)

/// A closed or open range of a number field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    /// The least value.
    pub min: f64,
    /// Whether `min` itself is refused.
    pub exclusive_min: bool,
    /// The greatest value (inclusive).
    pub max: f64,
}

impl Bounds {
    /// Whether `x` lies within.
    pub fn contains(&self, x: f64) -> bool {
        (if self.exclusive_min {
            x > self.min
        } else {
            x >= self.min
        }) && x <= self.max
    }

    /// The range as people write it: `[0, 1]`, `(0, 1600]`.
    pub fn shown(&self) -> String {
        let open = if self.exclusive_min { '(' } else { '[' };
        format!("{open}{}, {}]", self.min, self.max)
    }
}

/// Detection confidence.
pub const CONFIDENCE: Bounds = Bounds {
    min: 0.0,
    exclusive_min: false,
    max: 1.0,
};

/// A temperature in °C: hotter than any module fire or colder than any plant is a unit or
/// sensor fault.
pub const TEMPERATURE_C: Bounds = Bounds {
    min: -100.0,
    exclusive_min: false,
    max: 1000.0,
};

/// Plane-of-array irradiance in W/m²: above zero and below the solar constant's
/// ~1,361 W/m² plus albedo headroom.
pub const IRRADIANCE_WM2: Bounds = Bounds {
    min: 0.0,
    exclusive_min: true,
    max: 1600.0,
};

/// One-sigma position error per axis, m.
pub const POS_SIGMA_M: Bounds = Bounds {
    min: 0.0,
    exclusive_min: true,
    max: 50.0,
};

/// Air temperature at the plant, °C (the extremes measured on Earth, with margin).
pub const AMBIENT_C: Bounds = Bounds {
    min: -90.0,
    exclusive_min: false,
    max: 60.0,
};

/// Wind speed, m/s (a gale is 17–20 m/s; nobody flies in more than twice that).
pub const WIND_M_S: Bounds = Bounds {
    min: 0.0,
    exclusive_min: false,
    max: 60.0,
};

/// A field's JSON shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WireType {
    /// A non-empty string of at most the configured bytes, no control characters.
    Text,
    /// An RFC 3339 time with an offset.
    Timestamp,
    /// A number within bounds.
    Number(Bounds),
    /// A whole number of at least this.
    Count(u64),
    /// A whole number within `[min, max]`.
    Integer(u64, u64),
    /// `[lat, lon]`, WGS84 degrees.
    Position,
    /// `[[lat, lon], …]`: a ring of at least 3 distinct vertices.
    Polygon,
    /// An array of polygons.
    Polygons,
    /// The report's detections, each an object of [`DETECTION_FIELDS`].
    Detections,
    /// An object of media links (`rgb`, `tiff`, other keys kept).
    Media,
    /// The conditions a capture was made in, an object of [`CONDITIONS_FIELDS`] (other
    /// keys kept).
    Conditions,
}

/// One field of the contract.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WireField {
    /// Its name on the wire.
    pub name: &'static str,
    /// Its shape.
    pub ty: WireType,
    /// Whether a report without it is refused.
    pub required: bool,
    /// What it means, for the API description.
    pub doc: &'static str,
    /// A typical value (JSON), for the API description.
    pub example: Option<&'static str>,
}

const fn field(name: &'static str, ty: WireType, required: bool, doc: &'static str) -> WireField {
    WireField {
        name,
        ty,
        required,
        doc,
        example: None,
    }
}

const fn example(mut f: WireField, example: &'static str) -> WireField {
    f.example = Some(example);
    f
}

/// A report's fields (v1 and its additive extensions).
pub const REPORT_FIELDS: &[WireField] = &[
    field(
        "report_id",
        WireType::Text,
        false,
        "Idempotency key per UAV; derived from the content when absent.",
    ),
    example(
        field("site_id", WireType::Text, true, "The plant."),
        "\"PV-PLANT-08\"",
    ),
    example(
        field("uav", WireType::Text, true, "The UAV."),
        "\"M300 RTK\"",
    ),
    field("flight_id", WireType::Text, false, "The flight."),
    field(
        "inspection_id",
        WireType::Text,
        false,
        "The inspection (survey campaign) the report's flight belongs to; the flight joins it on its first report that names one (extension).",
    ),
    field(
        "ts_utc",
        WireType::Timestamp,
        true,
        "When the report was made (RFC 3339).",
    ),
    field(
        "irradiance_Wm2",
        WireType::Number(IRRADIANCE_WM2),
        false,
        "Plane-of-array irradiance, W/m², for every detection that states none (extension).",
    ),
    field(
        "detections",
        WireType::Detections,
        true,
        "Onboard-merged detections.",
    ),
    field(
        "conditions",
        WireType::Conditions,
        false,
        "The conditions the report's frames were taken in, where the detections state none (extension: IEC TS 62446-3 makes an inspection valid only under stated conditions).",
    ),
    field(
        "coverage_wgs84",
        WireType::Polygons,
        false,
        "The ground the report's frames imaged: polygons of `[lat, lon]` rings (evidence: flights that looked and did not see; extension).",
    ),
];

/// A detection's fields (v1 and its additive extensions).
pub const DETECTION_FIELDS: &[WireField] = &[
    field("id", WireType::Text, true, "Unique within the report."),
    example(
        field(
            "class",
            WireType::Text,
            true,
            "The label (any; mapped to a canonical class).",
        ),
        "\"hotspot_single\"",
    ),
    field("conf", WireType::Number(CONFIDENCE), true, "Confidence."),
    field(
        "temp_C",
        WireType::Number(TEMPERATURE_C),
        false,
        "Peak temperature, °C.",
    ),
    field(
        "ref_temp_C",
        WireType::Number(TEMPERATURE_C),
        false,
        "The module's reference temperature, °C: ΔT is `temp_C` over it (extension).",
    ),
    field(
        "irradiance_Wm2",
        WireType::Number(IRRADIANCE_WM2),
        false,
        "Irradiance when the frame was taken, W/m² (overrides the report's; extension).",
    ),
    field(
        "centroid_wgs84",
        WireType::Position,
        true,
        "The defect's centroid.",
    ),
    field(
        "polygon_wgs84",
        WireType::Polygon,
        true,
        "Its outline, near the centroid.",
    ),
    field(
        "media",
        WireType::Media,
        false,
        "Media links (`rgb`, `tiff`, others kept): https, http, gs, s3 or a relative path.",
    ),
    field(
        "observations",
        WireType::Count(1),
        false,
        "Frames merged on board.",
    ),
    field(
        "captured_utc",
        WireType::Timestamp,
        false,
        "Capture time (RFC 3339); else the report's.",
    ),
    field(
        "pos_sigma_m",
        WireType::Number(POS_SIGMA_M),
        false,
        "Position error of the centroid, m per axis (else the site's default; extension).",
    ),
    field(
        "frames_seen",
        WireType::Count(1),
        false,
        "Frames of the flight in which it was detected (with `frames_covering`; extension).",
    ),
    field(
        "frames_covering",
        WireType::Count(1),
        false,
        "Frames of the flight that imaged its place, at least `frames_seen` (extension).",
    ),
    field(
        "conditions",
        WireType::Conditions,
        false,
        "The conditions its frame was taken in (overrides the report's; extension).",
    ),
];

/// The fields of a capture's conditions (all optional; an extension of v1).
pub const CONDITIONS_FIELDS: &[WireField] = &[
    field(
        "irradiance_poa_w_m2",
        WireType::Number(IRRADIANCE_WM2),
        false,
        "Irradiance in the plane of the modules, W/m², measured (ΔT is normalised to 1000 W/m² with it where no `irradiance_Wm2` is given).",
    ),
    field(
        "ambient_c",
        WireType::Number(AMBIENT_C),
        false,
        "Air temperature, °C.",
    ),
    field(
        "wind_m_s",
        WireType::Number(WIND_M_S),
        false,
        "Wind speed, m/s.",
    ),
    field(
        "cloud_okta",
        WireType::Integer(0, 8),
        false,
        "Cloud cover, okta (eighths of the sky).",
    ),
    field(
        "module_temp_c",
        WireType::Number(TEMPERATURE_C),
        false,
        "Module back-sheet temperature, °C, where measured.",
    ),
];

/// Whether `name` is one of `fields`.
pub fn known(fields: &[WireField], name: &str) -> bool {
    fields.iter().any(|f| f.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_say_what_they_hold() {
        assert!(CONFIDENCE.contains(0.0) && CONFIDENCE.contains(1.0));
        assert!(!CONFIDENCE.contains(1.0001));
        assert!(!IRRADIANCE_WM2.contains(0.0) && IRRADIANCE_WM2.contains(1600.0));
        assert_eq!(IRRADIANCE_WM2.shown(), "(0, 1600]");
        assert_eq!(CONFIDENCE.shown(), "[0, 1]");
    }

    #[test]
    fn names_are_unique_and_examples_are_json() {
        for table in [REPORT_FIELDS, DETECTION_FIELDS, CONDITIONS_FIELDS] {
            let mut names: Vec<_> = table.iter().map(|f| f.name).collect();
            names.sort_unstable();
            names.dedup();
            assert_eq!(names.len(), table.len());
            for f in table {
                if let Some(e) = f.example {
                    serde_json::from_str::<serde_json::Value>(e).unwrap();
                }
            }
        }
    }
}
