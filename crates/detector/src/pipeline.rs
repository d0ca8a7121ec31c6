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
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::geodesy::{haversine_m, ring_contains, LatLon};
use pvfleet_core::merge::{merge_clusters, Observation};
use pvfleet_core::report::{Detection, Report};
use pvfleet_core::split::split_flight;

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
    /// Each observation's frame-to-frame scatter, m ([`FlightPipeline::frame_scatter_m`]).
    observation_sigmas: Vec<f64>,
    /// The gimbal and IMU attitude error, degrees (1σ, per frame).
    attitude_sigma_deg: f64,
    /// The GNSS receiver's horizontal error at the next frames, m (1σ per axis), when
    /// known: the reports then state each detection's position error.
    gnss_sigma_m: Option<f64>,
    /// That error at each observation's frame.
    observation_gnss: Vec<Option<f64>>,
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

/// The attitude error assumed of the gimbal and IMU, degrees (1σ, per frame): the M300's
/// IMU with the H20T's gimbal holds about 0.1–0.3°; the larger end, so that one defect's
/// detections are not split on noise. It is what the simulator flies with.
pub const ATTITUDE_SIGMA_DEG: f64 = 0.3;

/// A frame detection's ground position is taken to scatter by at least this much, m (the
/// split's numbers stay sound for a camera a metre up) and at most this much (a line of
/// sight near the horizon, where one pixel spans metres).
const FRAME_SCATTER_RANGE_M: (f64, f64) = (0.02, 5.0);

/// Pixels of error in a hot spot's centroid from frame to frame (its outline moves by a
/// pixel or two at the detector's threshold).
const CENTROID_ERROR_PX: f64 = 2.0;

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
            observation_sigmas: Vec::new(),
            attitude_sigma_deg: ATTITUDE_SIGMA_DEG,
            gnss_sigma_m: None,
            observation_gnss: Vec::new(),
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

    /// Splits the flight's clusters by an attitude error of `deg` (1σ, degrees) instead of
    /// [`ATTITUDE_SIGMA_DEG`]: for a gimbal and IMU known to hold better or worse.
    pub fn with_attitude_sigma_deg(mut self, deg: f64) -> Self {
        self.attitude_sigma_deg = deg;
        self
    }

    /// States each detection's position error in the reports (`pos_sigma_m`): the GNSS
    /// receiver's horizontal error `m` from the next frame on (1σ per axis; about 0.03 m
    /// with an RTK fix, 1–2 m without; `None`: unknown), with the frames' scatter of the
    /// detection's sightings. A pose log that gives it frame by frame
    /// ([`crate::frames::POSE_ACCURACY_COLUMN`]) sets it before each frame, so an RTK fix
    /// lost over part of a plant shows in the detections seen there. Where no sighting's
    /// error is known the report states none and the service takes the site's default
    /// (0.25 m, RTK), which splits a flight without RTK into too many defects.
    pub fn set_gnss_sigma_m(&mut self, m: Option<f64>) {
        self.gnss_sigma_m = m;
    }

    /// How far a hot spot seen at pixel (`u`, `v`) of a frame taken from `pose`, on the
    /// ground at `at`, lies from where the next frame puts it, m per axis: the line of sight
    /// tilted by the attitude error and [`CENTROID_ERROR_PX`] of centroid error, both through
    /// the camera model (so an oblique view scatters more than nadir). The GNSS error is
    /// common to a flight's frames and moves them all together, so it is left out.
    fn frame_scatter_m(&self, pose: &Pose, u: f64, v: f64, at: LatLon) -> f64 {
        let (lo, hi) = FRAME_SCATTER_RANGE_M;
        let mut tilted = *pose;
        tilted.gimbal_pitch_deg += self.attitude_sigma_deg;
        let attitude = pixel_to_wgs84(&self.cam, &tilted, u, v).map(|p| haversine_m(p, at));
        let pixel =
            pixel_to_wgs84(&self.cam, pose, u + CENTROID_ERROR_PX, v).map(|p| haversine_m(p, at));
        match (attitude, pixel) {
            (Some(a), Some(p)) => a.hypot(p).clamp(lo, hi),
            _ => hi,
        }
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
        let sigma = self.frame_scatter_m(&f.pose, s.centroid.0, s.centroid.1, centroid);
        self.observation_sigmas.push(sigma);
        self.observation_gnss.push(self.gnss_sigma_m);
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
    /// by default), each cluster split into the defects it holds by the frames' scatter
    /// ([`pvfleet_core::split::split_flight`]), one detection per defect, `per_report`
    /// detections a report.
    pub fn finish(self, params: DbscanParams, per_report: usize, at: DateTime<Utc>) -> Vec<Report> {
        if self.observations.is_empty() {
            return Vec::new();
        }
        let points: Vec<LatLon> = self.observations.iter().map(|o| o.centroid).collect();
        // DBSCAN chains hot spots on neighbouring modules (under a metre apart) into one
        // cluster; the split tells them apart by the frames' scatter, as the service does
        // across flights by theirs.
        let Ok(clustering) = split_flight(&points, Some(&self.observation_sigmas), params) else {
            return Vec::new();
        };
        let defects = merge_clusters(&self.observations, &clustering);
        // Within-flight persistence: the distinct frames each cluster was seen in, and the
        // frames whose footprint holds its centroid.
        let mut seen_in: Vec<Vec<u64>> = vec![Vec::new(); clustering.n_clusters];
        for (i, &l) in clustering.labels.iter().enumerate() {
            seen_in[l as usize].push(self.observation_frames[i]);
        }
        // Each defect's position error: the root mean square, over its sightings whose
        // receiver error is known, of that error with the frame's scatter (none known: the
        // report states none).
        let mut squares = vec![(0.0f64, 0u32); clustering.n_clusters];
        for ((&l, &frame), gnss) in clustering
            .labels
            .iter()
            .zip(&self.observation_sigmas)
            .zip(&self.observation_gnss)
        {
            if let Some(g) = gnss {
                let s = &mut squares[l as usize];
                s.0 += g * g + frame * frame;
                s.1 += 1;
            }
        }
        let pos_sigma_m: Vec<Option<f64>> = squares
            .iter()
            .map(|&(sum, n)| {
                (n > 0).then(|| {
                    let s = ((sum / n as f64).sqrt() * 1000.0).round() / 1000.0;
                    s.clamp(0.001, pvfleet_core::report::MAX_POS_SIGMA_M)
                })
            })
            .collect();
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
                pos_sigma_m: pos_sigma_m[i],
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
        let patch = HotPatch {
            centre: hot,
            radius_m: 0.15,
            temp_c: 65.0,
        };
        let (p, found, t0) = flown(origin, &modules, vec![patch], 3, &|_| None);
        assert_eq!(found, [1, 1, 1], "one hot spot a frame");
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

    /// A pipeline flown north over `modules` with `hot` patches (a coarse camera with the
    /// H20T thermal's field of view, 160 × 128 px), 0.5 m a frame at nadir from 8 m,
    /// `frames` frames from 0.5 m south of `origin`, the receiver's error at frame `k`
    /// `gnss_at(k)`: the pipeline, the hot spots each frame found, and the flight's start.
    fn flown(
        origin: LatLon,
        modules: &[pvfleet_core::layout::Module],
        hot: Vec<HotPatch>,
        frames: usize,
        gnss_at: &dyn Fn(usize) -> Option<f64>,
    ) -> (FlightPipeline, Vec<usize>, DateTime<Utc>) {
        let f = LocalFrame::new(origin);
        let scene = SceneTruth {
            layout: ModuleLayout::new(modules.to_vec()).unwrap(),
            module_c: 45.0,
            ground_c: 30.0,
            hot,
        };
        let r = survey_radiometry();
        let cam = Intrinsics::ideal(160, 128, 13.5, 48.0);
        let mut p = FlightPipeline::new(
            cam,
            CountsToCelsius::new(r.clone()).unwrap(),
            ModuleFootprint::from_modules(modules, 60),
            "S1",
            "U1",
            "U1-f1",
        );
        let t0 = DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
            .unwrap()
            .to_utc();
        let found = (0..frames)
            .map(|k| {
                // Flying north 0.5 m a frame, heading north, camera at nadir, 8 m up.
                let pose = Pose::nadir(f.to_geo((0.0, -0.5 + 0.5 * k as f64)), 320.0, 8.0);
                let raw = render(&cam, &pose, &scene, &r);
                p.set_gnss_sigma_m(gnss_at(k));
                p.process(&Frame {
                    raw,
                    pose,
                    captured: t0 + chrono::Duration::milliseconds(200 * k as i64),
                    rgb: None,
                })
            })
            .collect();
        (p, found, t0)
    }

    /// [`flown`]'s flight, finished: its reports' detections.
    fn flown_over(
        origin: LatLon,
        modules: &[pvfleet_core::layout::Module],
        hot: Vec<HotPatch>,
        frames: usize,
        gnss_at: &dyn Fn(usize) -> Option<f64>,
    ) -> Vec<Detection> {
        let (p, _, t0) = flown(origin, modules, hot, frames, gnss_at);
        p.finish(DbscanParams::default(), 50, t0)
            .into_iter()
            .flat_map(|r| r.detections)
            .collect()
    }

    #[test]
    fn hot_spots_on_neighbouring_modules_stay_two_defects() {
        // DBSCAN at eps 1 m chains the two modules' sightings into one cluster (found: the
        // pipeline de-duplicated by DBSCAN alone and listed one defect between them).
        let origin = LatLon::new(49.4072, 26.9841);
        let f = LocalFrame::new(origin);
        let modules = module_column(origin, 3, -3.0, "M");
        // Near the shared edge of the middle and the northern module, 0.6 m apart.
        let (a, b) = (f.to_geo((0.1, 0.75)), f.to_geo((0.1, 1.45)));
        let patch = |centre| HotPatch {
            centre,
            radius_m: 0.15,
            temp_c: 65.0,
        };
        let d = flown_over(origin, &modules, vec![patch(a), patch(b)], 6, &|_| None);
        assert_eq!(d.len(), 2, "two defects: {d:?}");
        for truth in [a, b] {
            let nearest = d
                .iter()
                .map(|x| haversine_m(x.centroid, truth))
                .fold(f64::MAX, f64::min);
            assert!(nearest < 0.15, "{nearest} m from the nearest detection");
        }
        // One patch seen in the same frames stays one defect.
        let one = flown_over(origin, &modules, vec![patch(a)], 6, &|_| None);
        assert_eq!(one.len(), 1, "{one:?}");
        assert!(one[0].observations >= Some(2), "{one:?}");
        // Without the receiver's error the report states none (the site's default applies).
        assert_eq!(one[0].pos_sigma_m, None);
        // With it, each detection states the receiver's error with its frames' scatter: a
        // flight without RTK says so, and the service does not split it on RTK's σ.
        let stated = |gnss_at: &dyn Fn(usize) -> Option<f64>| {
            let d = flown_over(origin, &modules, vec![patch(a)], 6, gnss_at);
            assert_eq!(d.len(), 1, "{d:?}");
            d[0].pos_sigma_m.expect("stated")
        };
        // The frames' scatter at 8 m with this coarse camera: ~0.1 m.
        let s = stated(&|_| Some(1.5));
        assert!(s > 1.5 && s < 1.51, "{s}");
        let rtk = stated(&|_| Some(0.03));
        assert!(rtk > 0.05 && rtk < 0.2, "{rtk}");
        // Frame by frame (a pose log's accuracy column): the fix lost on some frames shows
        // in the detection seen on them, and frames of unknown accuracy do not count.
        let mixed = stated(&|k| Some(if k % 2 == 0 { 0.03 } else { 1.5 }));
        assert!(mixed > 0.7 && mixed < 1.3, "{mixed}");
        let partly = stated(&|k| (k % 2 == 0).then_some(0.03));
        assert!((partly - rtk).abs() < 0.05, "{partly} against {rtk}");
    }

    #[test]
    fn the_frame_scatter_is_the_attitude_and_pixel_error_through_the_camera() {
        let cam = Intrinsics::h20t_thermal();
        let p = FlightPipeline::new(
            cam,
            CountsToCelsius::new(survey_radiometry()).unwrap(),
            Vec::new(),
            "S1",
            "U1",
            "F",
        );
        let pose = Pose::nadir(LatLon::new(49.4, 26.98), 300.0, 30.0);
        let at = pixel_to_wgs84(&cam, &pose, cam.cx, cam.cy).unwrap();
        // At nadir: the height times tan(0.3°) and two pixels of ground sampling distance.
        let gsd = 30.0 / cam.fx;
        let expected = (30.0 * ATTITUDE_SIGMA_DEG.to_radians().tan()).hypot(2.0 * gsd);
        let got = p.frame_scatter_m(&pose, cam.cx, cam.cy, at);
        assert!(
            (got - expected).abs() < 0.01 * expected,
            "{got} against {expected}"
        );
        // An oblique view scatters more; a better gimbal less.
        let mut oblique = pose;
        oblique.gimbal_pitch_deg = -45.0;
        let at_oblique = pixel_to_wgs84(&cam, &oblique, cam.cx, cam.cy).unwrap();
        assert!(p.frame_scatter_m(&oblique, cam.cx, cam.cy, at_oblique) > 1.5 * got);
        let steady = p.with_attitude_sigma_deg(0.05);
        assert!(steady.frame_scatter_m(&pose, cam.cx, cam.cy, at) < 0.6 * got);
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
