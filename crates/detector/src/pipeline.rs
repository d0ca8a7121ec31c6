//! The onboard pipeline of one flight, without the learned model: each frame's counts to
//! °C, the site's module layout projected into the frame, the ΔT detector, every hot spot
//! projected to WGS84 (its centroid and its box's corners); at the end of the flight the
//! paper's within-flight haversine DBSCAN (core crate) merges the repeats of each defect
//! and the result is cut into v1 reports.
//!
//! With adaptive re-acquisition on ([`FlightPipeline::with_reacquisition`]), each uncertain
//! small hot spot is re-aimed (the Rodrigues gimbal command of [`crate::reacquire`]) and
//! re-shot through the camera the caller passes to [`FlightPipeline::process_with`]; the
//! re-shot frame confirms it (kept, from the centred view) or not (dropped: glare moves
//! with the viewpoint, a hot cell does not), within the flight's re-shot budget.

use crate::camera::{pixel_to_wgs84, wgs84_to_pixel, Intrinsics, Pose};
use crate::delta_t::{DeltaTSettings, HotSpot, ModuleInFrame};
use crate::detector::{DeltaT, Detector, FrameView};
use crate::radiometry::CountsToCelsius;
use crate::reacquire::{GimbalLimits, Reacquisition, Verdict};
use chrono::{DateTime, Utc};
use pvfleet_core::dbscan::{dbscan_haversine, DbscanParams};
use pvfleet_core::geodesy::{ring_contains, LatLon};
use pvfleet_core::merge::{merge_clusters, Observation};
use pvfleet_core::report::{Detection, Report};

/// One thermal frame with its pose.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Raw counts, row-major.
    pub raw: Vec<u16>,
    /// Pose and gimbal when it was taken.
    pub pose: Pose,
    /// When it was taken.
    pub captured: DateTime<Utc>,
    /// The RGB frame registered onto the thermal grid (RGB interleaved), when the payload
    /// shot one (the fusion detector uses it).
    pub rgb: Option<Vec<u8>>,
}

/// A module of the site's layout.
#[derive(Debug, Clone, PartialEq)]
pub struct ModuleFootprint {
    /// Its id.
    pub id: String,
    /// Its outline, WGS84.
    pub ring: Vec<LatLon>,
    /// Its cells.
    pub cells: u32,
}

impl ModuleFootprint {
    /// Every module of a layout, of `cells` cells each.
    pub fn from_modules(
        modules: &[pvfleet_core::layout::Module],
        cells: u32,
    ) -> Vec<ModuleFootprint> {
        modules
            .iter()
            .map(|m| ModuleFootprint {
                id: m.id.clone(),
                ring: m.ring.clone(),
                cells,
            })
            .collect()
    }
}

/// What re-acquisition did during a flight.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReshotStats {
    /// Re-shots taken.
    pub reshots: u32,
    /// Candidates the re-shot confirmed (kept).
    pub confirmed: u32,
    /// Candidates it did not (dropped).
    pub dropped: u32,
    /// Re-shots the camera could not take (the candidate is kept as first seen).
    pub missed: u32,
}

/// What one flight's pipeline holds.
pub struct FlightPipeline {
    reacquisition: Option<(Reacquisition, GimbalLimits)>,
    reshot: ReshotStats,
    cam: Intrinsics,
    counts: CountsToCelsius,
    modules: Vec<ModuleFootprint>,
    detector: Box<dyn Detector + Send>,
    site: String,
    uav: String,
    flight: String,
    observations: Vec<Observation>,
    /// The frame each observation was taken in.
    observation_frames: Vec<u64>,
    /// Each frame's ground footprint (its image corners on the ground), for the reports'
    /// coverage.
    footprints: Vec<Vec<LatLon>>,
    /// Each frame's modules wholly in view (indices into `modules`): the frames that could
    /// have detected a hot spot on a module, for its `frames_covering`.
    frames_modules: Vec<Vec<u32>>,
    /// The module index of `hot_spots`' last frame's modules in view.
    last_in_view: Vec<u32>,
    frames: u64,
}

/// At most this many coverage polygons per report (below the service's limit of
/// [`pvfleet_core::report::MAX_COVERAGE_POLYGONS`]); consecutive frames merge into the
/// convex hull of their footprints to stay under it.
const COVERAGE_POLYGONS_PER_REPORT: usize = 500;

/// The convex hull of rings, as one ring (a run of consecutive frames along a line).
fn hull_of(rings: &[Vec<LatLon>]) -> Vec<LatLon> {
    let Some(anchor) = rings.iter().flatten().next().copied() else {
        return Vec::new();
    };
    let f = pvfleet_core::geodesy::LocalFrame::new(anchor);
    let mut pts: Vec<(f64, f64)> = rings.iter().flatten().map(|p| f.to_local(*p)).collect();
    let mut hull = Vec::new();
    pvfleet_core::merge::convex_hull(&mut pts, &mut hull);
    hull.into_iter().map(|xy| f.to_geo(xy)).collect()
}

impl FlightPipeline {
    /// A pipeline for one flight of `uav` over `site`.
    pub fn new(
        cam: Intrinsics,
        counts: CountsToCelsius,
        modules: Vec<ModuleFootprint>,
        site: &str,
        uav: &str,
        flight: &str,
    ) -> Self {
        FlightPipeline {
            reacquisition: None,
            reshot: ReshotStats::default(),
            cam,
            counts,
            modules,
            detector: Box::new(DeltaT(DeltaTSettings::default())),
            site: site.into(),
            uav: uav.into(),
            flight: flight.into(),
            observations: Vec::new(),
            observation_frames: Vec::new(),
            footprints: Vec::new(),
            frames_modules: Vec::new(),
            last_in_view: Vec::new(),
            frames: 0,
        }
    }

    /// What the next frames' counts are converted with.
    pub fn counts(&self) -> &CountsToCelsius {
        &self.counts
    }

    /// Converts the next frames' counts with `counts` instead (files that carry their own
    /// calibration and scene, as FLIR's do, change it from frame to frame).
    pub fn set_counts(&mut self, counts: CountsToCelsius) {
        self.counts = counts;
    }

    /// Frames processed so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Per-frame detections so far.
    pub fn detections(&self) -> usize {
        self.observations.len()
    }

    /// Runs `detector` on each frame instead of the ΔT rules.
    pub fn with_detector(mut self, detector: Box<dyn Detector + Send>) -> Self {
        self.detector = detector;
        self
    }

    /// The detector's name.
    pub fn detector_name(&self) -> &'static str {
        self.detector.name()
    }

    /// Turns adaptive re-acquisition on with `policy` (τ_ra, size limit, budget) and the
    /// gimbal's `limits`.
    pub fn with_reacquisition(mut self, policy: Reacquisition, limits: GimbalLimits) -> Self {
        self.reacquisition = Some((policy, limits));
        self
    }

    /// What re-acquisition did so far.
    pub fn reshot_stats(&self) -> ReshotStats {
        self.reshot
    }

    /// The hot spots of one frame (the modules wholly in view, the detector).
    fn hot_spots(&mut self, f: &Frame) -> Vec<HotSpot> {
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
        assert_eq!(f.raw.len(), w * h, "frame size");
        let temps = self.counts.frame(&f.raw);
        self.last_in_view.clear();
        let mut in_view_idx = Vec::new();
        let in_view: Vec<ModuleInFrame> = self
            .modules
            .iter()
            .enumerate()
            .filter_map(|(k, m)| {
                let outline: Option<Vec<(f64, f64)>> = m
                    .ring
                    .iter()
                    .map(|p| {
                        wgs84_to_pixel(&self.cam, &f.pose, *p).filter(|(u, v)| {
                            (0.0..=w as f64).contains(u) && (0.0..=h as f64).contains(v)
                        })
                    })
                    .collect();
                let outline = outline?;
                in_view_idx.push(k as u32);
                Some(ModuleInFrame {
                    id: m.id.clone(),
                    outline,
                    cells: m.cells,
                })
            })
            .collect();
        self.last_in_view = in_view_idx;
        if let Some(rgb) = &f.rgb {
            assert_eq!(rgb.len(), w * h * 3, "registered RGB frame size");
        }
        self.detector.detect(&FrameView {
            temps: &temps,
            width: w,
            height: h,
            rgb: f.rgb.as_deref(),
            modules: &in_view,
        })
    }

    /// Projects a hot spot of frame `f` to WGS84 and keeps it as an observation.
    fn observe(&mut self, f: &Frame, s: &HotSpot, conf: f64, id: String) {
        let corners = [
            (s.bbox.0 as f64, s.bbox.1 as f64),
            (s.bbox.2 as f64 + 1.0, s.bbox.1 as f64),
            (s.bbox.2 as f64 + 1.0, s.bbox.3 as f64 + 1.0),
            (s.bbox.0 as f64, s.bbox.3 as f64 + 1.0),
        ];
        let ring: Option<Vec<LatLon>> = corners
            .iter()
            .map(|(u, v)| pixel_to_wgs84(&self.cam, &f.pose, *u, *v))
            .collect();
        let (Some(ring), Some(centroid)) = (
            ring,
            pixel_to_wgs84(&self.cam, &f.pose, s.centroid.0, s.centroid.1),
        ) else {
            return;
        };
        self.observations.push(Observation {
            site_id: self.site.clone(),
            report_key: self.flight.clone(),
            detection_id: id,
            uav: self.uav.clone(),
            flight_id: Some(self.flight.clone()),
            class: s.class,
            label: s.class.name().to_string(),
            conf,
            temp_c: Some(s.peak_c as f64),
            delta_t_k: Some(s.delta_t_k as f64),
            centroid,
            ring,
            captured: f.captured,
            media: None,
            frames: None,
        });
        self.observation_frames.push(self.frames);
    }

    /// Runs one frame without re-shots; returns how many hot spots it found.
    pub fn process(&mut self, f: &Frame) -> usize {
        self.process_with(f, |_| None)
    }

    /// Runs one frame; returns how many hot spots it found. With re-acquisition on, each
    /// candidate is re-shot by `reshoot(pose)` (the UAV's pose with the gimbal re-aimed;
    /// `None` when the camera could not take it) and kept or dropped by the re-shot.
    pub fn process_with(
        &mut self,
        f: &Frame,
        mut reshoot: impl FnMut(&Pose) -> Option<Frame>,
    ) -> usize {
        let (w, h) = (self.cam.width as f64, self.cam.height as f64);
        let footprint: Option<Vec<LatLon>> = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
            .iter()
            .map(|(u, v)| pixel_to_wgs84(&self.cam, &f.pose, *u, *v))
            .collect();
        // A frame whose corners do not all reach the ground (above the horizon) images no
        // ground that can be bounded: it is left out of the coverage.
        if let Some(ring) = footprint {
            self.footprints.push(ring);
        }
        let hot = self.hot_spots(f);
        self.frames_modules
            .push(std::mem::take(&mut self.last_in_view));
        let mut reacquisition = self.reacquisition.take();
        for (k, s) in hot.iter().enumerate() {
            let id = format!("f{}-{k}", self.frames);
            let command = reacquisition.as_mut().and_then(|(policy, limits)| {
                policy.plan(
                    &self.cam,
                    &f.pose,
                    limits,
                    s.centroid.0,
                    s.centroid.1,
                    s.area_px as f64,
                    s.conf,
                )
            });
            let Some(cmd) = command else {
                self.observe(f, s, s.conf, id);
                continue;
            };
            self.reshot.reshots += 1;
            let mut pose = f.pose;
            pose.gimbal_pitch_deg = cmd.pitch_deg;
            pose.gimbal_yaw_deg = cmd.yaw_deg;
            let Some(shot) = reshoot(&pose) else {
                self.reshot.missed += 1;
                self.observe(f, s, s.conf, id);
                continue;
            };
            // The re-shot's hot spot nearest the principal point is the candidate's.
            let again = self.hot_spots(&shot);
            let (cx, cy) = (self.cam.cx, self.cam.cy);
            let nearest = again.iter().min_by(|a, b| {
                let d = |h: &HotSpot| (h.centroid.0 - cx).hypot(h.centroid.1 - cy);
                d(a).total_cmp(&d(b))
            });
            let (policy, _) = reacquisition.as_ref().expect("planned with it");
            match policy.judge(
                &self.cam,
                s.conf,
                nearest.map(|h| (h.centroid.0, h.centroid.1, h.conf)),
            ) {
                Verdict::Confirmed { conf } => {
                    self.reshot.confirmed += 1;
                    let centred = nearest.expect("confirmed by a detection").clone();
                    self.observe(&shot, &centred, conf, format!("{id}r"));
                }
                Verdict::Dropped => self.reshot.dropped += 1,
            }
        }
        self.reacquisition = reacquisition;
        self.frames += 1;
        hot.len()
    }

    /// The frames that could have detected a hot spot at `p`: those holding its module
    /// wholly in view (the detector judges whole modules), or, off the layout, those whose
    /// footprint holds it.
    fn frames_covering(&self, p: LatLon) -> u32 {
        match self.modules.iter().position(|m| ring_contains(&m.ring, p)) {
            Some(m) => self
                .frames_modules
                .iter()
                .filter(|v| v.binary_search(&(m as u32)).is_ok())
                .count() as u32,
            None => self
                .footprints
                .iter()
                .filter(|fp| ring_contains(fp, p))
                .count() as u32,
        }
    }

    /// Ends the flight: within-flight DBSCAN (`params`, the paper's eps 1 m and min_pts 2
    /// by default), one detection per cluster, `per_report` detections a report.
    pub fn finish(self, params: DbscanParams, per_report: usize, at: DateTime<Utc>) -> Vec<Report> {
        if self.observations.is_empty() {
            return Vec::new();
        }
        let points: Vec<LatLon> = self.observations.iter().map(|o| o.centroid).collect();
        let Ok(clustering) = dbscan_haversine(&points, params) else {
            return Vec::new();
        };
        let defects = merge_clusters(&self.observations, &clustering);
        // Within-flight persistence: the distinct frames each cluster was seen in, and the
        // frames whose footprint holds its centroid.
        let mut seen_in: Vec<Vec<u64>> = vec![Vec::new(); clustering.n_clusters];
        for (i, &l) in clustering.labels.iter().enumerate() {
            seen_in[l as usize].push(self.observation_frames[i]);
        }
        let frames_seen: Vec<u32> = seen_in
            .iter_mut()
            .map(|v| {
                v.sort_unstable();
                v.dedup();
                v.len() as u32
            })
            .collect();
        let detections: Vec<Detection> = defects
            .iter()
            .enumerate()
            .map(|(i, d)| Detection {
                id: format!("clu_{i:04}"),
                class: d.class,
                label: d.label.clone(),
                conf: (d.conf_max * 1000.0).round() / 1000.0,
                temp_c: d.temp_peak_c.map(|t| (t * 10.0).round() / 10.0),
                ref_temp_c: match (d.temp_peak_c, d.delta_t_k) {
                    (Some(t), Some(dt)) => Some(((t - dt) * 10.0).round() / 10.0),
                    _ => None,
                },
                irradiance_wm2: None,
                centroid: d.centroid,
                polygon: d.polygon.clone(),
                media: None,
                observations: Some(d.observation_count),
                captured_utc: Some(d.first_seen),
                pos_sigma_m: None,
                frames_seen: Some(frames_seen[i].max(1)),
                frames_covering: Some(self.frames_covering(d.centroid).max(frames_seen[i].max(1))),
                conditions: None,
                extra: Default::default(),
            })
            .collect();
        // The flight's coverage, split over its reports in frame order.
        let n_reports = detections.len().div_ceil(per_report.max(1)).max(1);
        let per_polygon = self
            .footprints
            .len()
            .div_ceil(n_reports * COVERAGE_POLYGONS_PER_REPORT)
            .max(1);
        let polygons: Vec<Vec<LatLon>> = self
            .footprints
            .chunks(per_polygon)
            .map(|run| {
                if run.len() == 1 {
                    run[0].clone()
                } else {
                    hull_of(run)
                }
            })
            .filter(|r| r.len() >= 3)
            .collect();
        let per_report_polygons = polygons.len().div_ceil(n_reports).max(1);
        let mut coverage = polygons.chunks(per_report_polygons).map(|c| c.to_vec());
        detections
            .chunks(per_report.max(1))
            .enumerate()
            .map(|(k, chunk)| Report {
                report_id: Some(format!("{}-{k:03}", self.flight)),
                site_id: self.site.clone(),
                uav: self.uav.clone(),
                flight_id: Some(self.flight.clone()),
                inspection_id: None,
                ts_utc: at,
                irradiance_wm2: None,
                detections: chunk.to_vec(),
                coverage: Some(coverage.next().unwrap_or_default()),
                conditions: None,
                extra: Default::default(),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_of_footprints_becomes_their_hull() {
        use pvfleet_core::geodesy::destination;
        let c = LatLon::new(49.4, 26.98);
        let square = |centre: LatLon| -> Vec<LatLon> {
            [45.0, 135.0, 225.0, 315.0]
                .iter()
                .map(|b| destination(centre, *b, 2.0 * std::f64::consts::SQRT_2))
                .collect()
        };
        let run = [square(c), square(destination(c, 90.0, 3.0))];
        let hull = hull_of(&run);
        // A 7 m × 4 m rectangle (the shared edges' vertices may stay, a hair off the line).
        assert!(hull.len() >= 4, "{hull:?}");
        let area = pvfleet_core::geodesy::polygon_area_m2(&hull);
        assert!((area - 28.0).abs() < 0.2, "{area}");
        assert!(ring_contains(&hull, destination(c, 90.0, 1.5)));
        assert!(!ring_contains(&hull, destination(c, 90.0, 6.0)));
        assert!(hull_of(&[]).is_empty());
    }

    use crate::synth::{module_column, render, survey_radiometry, HotPatch, SceneTruth};
    use pvfleet_core::geodesy::{haversine_m, LocalFrame};
    use pvfleet_core::layout::ModuleLayout;

    #[test]
    fn three_overlapping_frames_give_one_defect_where_the_truth_is() {
        let origin = LatLon::new(49.4072, 26.9841);
        let f = LocalFrame::new(origin);
        // Three modules of 2 × 1 m in a row along the flight line.
        let modules = module_column(origin, 3, -3.0, "M");
        let hot = f.to_geo((0.1, 0.3)); // on the middle module
        let scene = SceneTruth {
            layout: ModuleLayout::new(modules.clone()).unwrap(),
            module_c: 45.0,
            ground_c: 30.0,
            hot: vec![HotPatch {
                centre: hot,
                radius_m: 0.15,
                temp_c: 65.0,
            }],
        };
        let footprints = ModuleFootprint::from_modules(&modules, 60);
        let r = survey_radiometry();
        // A coarse camera (same field of view as the H20T's thermal, 160 × 128 px).
        let cam = Intrinsics::ideal(160, 128, 13.5, 48.0);
        let mut p = FlightPipeline::new(
            cam,
            CountsToCelsius::new(r.clone()).unwrap(),
            footprints,
            "S1",
            "U1",
            "U1-f1",
        );
        let t0 = DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
            .unwrap()
            .to_utc();
        for k in 0..3 {
            // Flying north 0.5 m a frame, heading north, camera at nadir, 8 m up.
            let at = f.to_geo((0.0, -0.5 + 0.5 * k as f64));
            let pose = Pose::nadir(at, 320.0, 8.0);
            let raw = render(&cam, &pose, &scene, &r);
            let found = p.process(&Frame {
                raw,
                pose,
                captured: t0 + chrono::Duration::milliseconds(200 * k),
                rgb: None,
            });
            assert_eq!(found, 1, "frame {k}");
        }
        assert_eq!((p.frames(), p.detections()), (3, 3));
        let reports = p.finish(DbscanParams::default(), 50, t0);
        assert_eq!(reports.len(), 1);
        let d = &reports[0].detections;
        assert_eq!(d.len(), 1, "the three sightings are one defect: {d:?}");
        assert_eq!(d[0].observations, Some(3));
        assert!(
            haversine_m(d[0].centroid, hot) < 0.1,
            "{} m off",
            haversine_m(d[0].centroid, hot)
        );
        let dt = d[0].temp_c.unwrap() - d[0].ref_temp_c.unwrap();
        assert!((dt - 20.0).abs() < 1.0, "ΔT {dt}");
        // It is a v1 report the service accepts.
        let json = serde_json::to_vec(&reports[0]).unwrap();
        let back = pvfleet_core::report::parse_report(&json, &Default::default()).unwrap();
        assert_eq!(back.detections.len(), 1);
    }

    /// A pipeline over `modules` with re-acquisition by `policy`, and the flight's start.
    fn reacquiring(
        cam: Intrinsics,
        modules: &[pvfleet_core::layout::Module],
        policy: Reacquisition,
    ) -> (FlightPipeline, DateTime<Utc>) {
        let p = FlightPipeline::new(
            cam,
            CountsToCelsius::new(survey_radiometry()).unwrap(),
            ModuleFootprint::from_modules(modules, 60),
            "S1",
            "U1",
            "U1-f1",
        )
        .with_reacquisition(policy, GimbalLimits::h20t());
        let t0 = DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
            .unwrap()
            .to_utc();
        (p, t0)
    }

    #[test]
    fn a_reshot_confirms_a_hot_cell_and_drops_glare() {
        let origin = LatLon::new(49.4072, 26.9841);
        let f = LocalFrame::new(origin);
        let modules = module_column(origin, 3, -3.0, "M");
        let real = f.to_geo((0.1, 0.7));
        let glare = f.to_geo((-0.1, -0.7));
        let patch = |centre| HotPatch {
            centre,
            radius_m: 0.15,
            temp_c: 51.0, // ΔT 6 K: an uncertain detection
        };
        let scene = |hot| SceneTruth {
            layout: ModuleLayout::new(modules.clone()).unwrap(),
            module_c: 45.0,
            ground_c: 30.0,
            hot,
        };
        // The glare is in the first frame only: it moves with the viewpoint.
        let first = scene(vec![patch(real), patch(glare)]);
        let world = scene(vec![patch(real)]);
        let r = survey_radiometry();
        let cam = Intrinsics::ideal(160, 128, 13.5, 48.0);
        let mut policy = Reacquisition::new(0.9, 500.0, 5);
        policy.confirm_radius_px = 20.0;
        let (mut p, t0) = reacquiring(cam, &modules, policy);
        let pose = Pose::nadir(origin, 320.0, 8.0);
        let mut aimed = Vec::new();
        let found = p.process_with(
            &Frame {
                raw: render(&cam, &pose, &first, &r),
                pose,
                captured: t0,
                rgb: None,
            },
            |reaimed| {
                aimed.push(*reaimed);
                Some(Frame {
                    raw: render(&cam, reaimed, &world, &r),
                    pose: *reaimed,
                    captured: t0 + chrono::Duration::milliseconds(400),
                    rgb: None,
                })
            },
        );
        assert_eq!(found, 2, "both seen in the first frame");
        let stats = p.reshot_stats();
        assert_eq!(
            (stats.reshots, stats.confirmed, stats.dropped),
            (2, 1, 1),
            "{stats:?}"
        );
        // Each re-shot looked at its candidate: the gimbal moved off nadir.
        assert!(aimed.iter().all(|a| a.gimbal_pitch_deg > -90.0 + 1.0));
        let reports = p.finish(DbscanParams::default(), 50, t0);
        let d = &reports[0].detections;
        assert_eq!(d.len(), 1, "the glare is gone: {d:?}");
        assert!(haversine_m(d[0].centroid, real) < 0.1);
    }

    #[test]
    fn without_a_camera_a_candidate_is_kept_as_first_seen() {
        let origin = LatLon::new(49.4072, 26.9841);
        let f = LocalFrame::new(origin);
        let modules = module_column(origin, 3, -3.0, "M");
        let scene = SceneTruth {
            layout: ModuleLayout::new(modules.clone()).unwrap(),
            module_c: 45.0,
            ground_c: 30.0,
            hot: vec![HotPatch {
                centre: f.to_geo((0.1, 0.7)),
                radius_m: 0.15,
                temp_c: 51.0,
            }],
        };
        let r = survey_radiometry();
        let cam = Intrinsics::ideal(160, 128, 13.5, 48.0);
        let (mut p, t0) = reacquiring(cam, &modules, Reacquisition::new(0.9, 500.0, 5));
        let pose = Pose::nadir(origin, 320.0, 8.0);
        p.process_with(
            &Frame {
                raw: render(&cam, &pose, &scene, &r),
                pose,
                captured: t0,
                rgb: None,
            },
            |_| None,
        );
        assert_eq!(p.detections(), 1);
        assert_eq!(p.reshot_stats().missed, 1);
    }
}
