//! A small renderer of radiometric frames with ground truth, for end-to-end tests of the
//! pipeline: each pixel's ray meets the ground (the camera model), the module layout says
//! whether it lands on a module, hot patches add their heat, and the radiometry turns the
//! temperature into the counts the camera would report.

use crate::camera::{pixel_to_wgs84, Intrinsics, Pose};
use crate::radiometry::Radiometry;
use pvfleet_core::geodesy::{haversine_m, LatLon, LocalFrame};
use pvfleet_core::layout::{Module, ModuleLayout};

/// `n` modules of 1 × 2 m (portrait) in a column going north, 5 cm apart, the first one's
/// south edge `start_north_m` north of `origin` and centred on it east–west; ids
/// `{prefix}{k}`.
pub fn module_column(origin: LatLon, n: usize, start_north_m: f64, prefix: &str) -> Vec<Module> {
    let f = LocalFrame::new(origin);
    (0..n)
        .map(|k| {
            Module::new(
                format!("{prefix}{k}"),
                [(0.0, 0.0), (1.0, 0.0), (1.0, 2.0), (0.0, 2.0)]
                    .iter()
                    .map(|(x, y)| f.to_geo((x - 0.5, y + k as f64 * 2.05 + start_north_m)))
                    .collect(),
            )
        })
        .collect()
}

/// The radiometry of a typical survey scene for rendered frames: the example FLIR
/// calibration, glass emissivity 0.9, a 10 °C sky, 25 °C air at 50 % humidity, 8 m away.
pub fn survey_radiometry() -> Radiometry {
    Radiometry::Planck {
        profile: crate::radiometry::PlanckProfile::example_flir(),
        scene: crate::radiometry::Scene::new(0.9, 10.0, 25.0, 50.0, 8.0),
    }
}

/// A hot patch on a module: centre, radius (m) and temperature (°C).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HotPatch {
    /// Centre, WGS84.
    pub centre: LatLon,
    /// Radius, m.
    pub radius_m: f64,
    /// Temperature, °C.
    pub temp_c: f64,
}

/// The scene's temperatures.
#[derive(Debug, Clone)]
pub struct SceneTruth {
    /// The modules.
    pub layout: ModuleLayout,
    /// Healthy module temperature, °C.
    pub module_c: f64,
    /// Ground between modules, °C.
    pub ground_c: f64,
    /// Defects.
    pub hot: Vec<HotPatch>,
}

/// A row of four modules going north from `origin` ([`module_column`], ids `{prefix}0..3`)
/// at 45 °C over 30 °C ground, with two 70 °C hot spots of 15 cm radius, on the first and the
/// fourth module: the scene of the end-to-end test and of `examples/flight/`. Returns the
/// modules and the scene (the hot spots' centres are its `hot`).
pub fn two_hot_spots_on_a_row(origin: LatLon, prefix: &str) -> (Vec<Module>, SceneTruth) {
    let f = LocalFrame::new(origin);
    let modules = module_column(origin, 4, 0.0, prefix);
    let scene = SceneTruth {
        layout: ModuleLayout::new(modules.clone()).expect("a column of modules is a layout"),
        module_c: 45.0,
        ground_c: 30.0,
        hot: [(0.1, 0.8), (-0.2, 6.6)]
            .iter()
            .map(|xy| HotPatch {
                centre: f.to_geo(*xy),
                radius_m: 0.15,
                temp_c: 70.0,
            })
            .collect(),
    };
    (modules, scene)
}

/// Renders one frame's counts (row-major) as `cam` at `pose` would see `scene`.
pub fn render(
    cam: &Intrinsics,
    pose: &Pose,
    scene: &SceneTruth,
    radiometry: &Radiometry,
) -> Vec<u16> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut raw = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            let t = match pixel_to_wgs84(cam, pose, u as f64 + 0.5, v as f64 + 0.5) {
                Some(p) if scene.layout.locate(p).is_some() => scene
                    .hot
                    .iter()
                    .filter(|s| haversine_m(p, s.centre) < s.radius_m)
                    .map(|s| s.temp_c)
                    .fold(scene.module_c, f64::max),
                _ => scene.ground_c,
            };
            raw.push(radiometry.counts(t).round().clamp(0.0, 65535.0) as u16);
        }
    }
    raw
}
