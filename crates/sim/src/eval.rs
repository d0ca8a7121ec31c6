//! The paper's evaluations, reproduced on simulated flights (docs/EVALUATION.md defines
//! every figure): duplicate-induced false positives raw, after onboard de-duplication and
//! after fleet consolidation; the DBSCAN eps sweep; the flight-envelope sweep; and the
//! bandwidth of relevance-only reports against streaming the imagery.
//!
//! Definitions (per stage, over the records that stage outputs):
//! - a **record** is one frame detection (raw), one onboard-merged detection (per flight) or
//!   one consolidated defect (fleet);
//! - a record is a **duplicate** when its majority truth already has an earlier record among
//!   the fleet's output of that stage (a defect seen by six flights in five frames each is
//!   one record and 29 duplicates raw, 5 after onboard de-duplication, 0 when consolidated);
//!   the **Dup-FP rate** is duplicates / records;
//! - a **glare FP** is a record with no true defect among its members;
//! - **recall** is the share of true defects that are the majority of some record;
//! - an **over-merge** is a record holding detections of two or more true defects.

use crate::flight::{
    dedup_onboard, fly, next_year, plant, reports, seed_defects, Camera, Defect, DetectorModel,
    Fate, Flight, FlightPlan, MergedDetection, NextYear, Plant, YearParams, REFERENCE_TEMP_C,
};
use crate::plot::{line_chart, Series};
use crate::Rng;
use pvfleet_core::compare::{classify, Change, Seen, DEFAULT_STEP_K};
use pvfleet_core::dbscan::{dbscan_haversine, DbscanParams};
use pvfleet_core::geodesy::LatLon;
use pvfleet_core::taxonomy::DefectClass;
use pvfleet_core::taxonomy::SeverityThresholds;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Modules of the plant (10,000 ≈ 5 MW).
    pub modules: usize,
    /// Share of modules with a defect.
    pub defect_fraction: f64,
    /// UAVs.
    pub uavs: usize,
    /// Flights per UAV (one a week).
    pub flights_per_uav: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            modules: 10_000,
            defect_fraction: 0.02,
            uavs: 3,
            flights_per_uav: 2,
            seed: 2025,
        }
    }
}

/// The plant and its ground truth for `cfg`: the same for `pvfleet eval` and `pvfleet
/// simulate`, so the two can be compared figure for figure.
pub fn scenario(cfg: &EvalConfig) -> (Plant, Vec<Defect>) {
    let p = plant(LatLon::new(49.4072, 26.9841), cfg.modules, 12);
    let mut rng = Rng(cfg.seed);
    let truth = seed_defects(&p, cfg.defect_fraction, 0.3, &mut rng);
    (p, truth)
}

/// The random stream of the campaign's `k`-th flight.
pub fn flight_rng(seed: u64, k: usize) -> Rng {
    Rng(seed ^ (0x5eed_0000 + k as u64))
}

/// Scores of one stage.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageScore {
    /// Records the stage output.
    pub records: usize,
    /// Of those, duplicates.
    pub duplicates: usize,
    /// Of those, glare only.
    pub glare: usize,
    /// Records holding two or more true defects.
    pub over_merges: usize,
    /// True defects found (majority of some record).
    pub found: usize,
}

impl StageScore {
    /// duplicates / records.
    pub fn dup_fp_rate(&self) -> f64 {
        self.duplicates as f64 / self.records.max(1) as f64
    }
}

/// Scores records given as member-truth lists, in order.
pub fn score_records<'a>(records: impl IntoIterator<Item = &'a [Option<u32>]>) -> StageScore {
    let mut s = StageScore::default();
    let mut found = HashSet::new();
    for members in records {
        s.records += 1;
        let mut counts: BTreeMap<u32, usize> = BTreeMap::new();
        for t in members.iter().flatten() {
            *counts.entry(*t).or_default() += 1;
        }
        if counts.is_empty() {
            s.glare += 1;
            continue;
        }
        if counts.len() > 1 {
            s.over_merges += 1;
        }
        let major = counts
            .iter()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
            .map(|x| *x.0)
            .expect("non-empty");
        if !found.insert(major) {
            s.duplicates += 1;
        }
    }
    s.found = found.len();
    s
}

/// One flight, its onboard merge with the member truths kept.
struct FlownFlight {
    flight: Flight,
    merged: Vec<MergedDetection>,
    member_truths: Vec<Vec<Option<u32>>>,
}

/// Onboard de-duplication of one flight: DBSCAN at `eps_m`, then, with `split`, each
/// cluster split by the flight's frame scatter (as the product's onboard stage does).
fn onboard(flight: Flight, eps_m: f64, split: bool) -> FlownFlight {
    let params = DbscanParams { eps_m, min_pts: 2 };
    let sigma = split.then_some(flight.frame_sigma_m);
    let merged = dedup_onboard(&flight.detections, params, sigma);
    // The same clustering again for the member truths (dedup_onboard keeps the majority).
    let mut member_truths: Vec<Vec<Option<u32>>> = Vec::new();
    if let Some(labels) = crate::flight::onboard_labels(&flight.detections, params, sigma) {
        let n = labels.iter().copied().max().map_or(0, |m| m as usize + 1);
        member_truths = vec![Vec::new(); n];
        for (i, &l) in labels.iter().enumerate() {
            member_truths[l as usize].push(flight.detections[i].truth);
        }
        member_truths.retain(|m| !m.is_empty());
    }
    FlownFlight {
        flight,
        merged,
        member_truths,
    }
}

/// The service's consolidation of every flight's onboard records (DBSCAN at `eps_m`, then
/// the statistical split with each flight's stated position error): a label per record, in
/// flight then record order.
fn service_labels(flights: &[FlownFlight], eps_m: f64) -> Option<Vec<u32>> {
    let sightings: Vec<pvfleet_core::fleet::Sighting> = flights
        .iter()
        .enumerate()
        .flat_map(|(k, f)| {
            f.merged
                .iter()
                .enumerate()
                .map(move |(i, m)| pvfleet_core::fleet::Sighting {
                    at: m.centroid,
                    key: pvfleet_core::fleet::ObservationKey {
                        captured: chrono::DateTime::UNIX_EPOCH,
                        uav: String::new(),
                        report_key: k.to_string(),
                        detection_id: i.to_string(),
                    },
                    group: pvfleet_core::fleet::NO_GROUP,
                    module: None,
                    sigma_m: f.flight.stated_sigma_m,
                })
        })
        .collect();
    pvfleet_core::fleet::batch_partition(
        &sightings,
        DbscanParams { eps_m, min_pts: 2 },
        Some(&pvfleet_core::split::SplitParams::default()),
    )
    .ok()
}

/// [`service_labels`]' records as member-truth lists.
fn consolidate_split(flights: &[FlownFlight], eps_m: f64) -> Vec<Vec<Option<u32>>> {
    let truths: Vec<&[Option<u32>]> = flights
        .iter()
        .flat_map(|f| f.member_truths.iter().map(|t| &t[..]))
        .collect();
    let Some(labels) = service_labels(flights, eps_m) else {
        return Vec::new();
    };
    let n = labels.iter().copied().max().map_or(0, |m| m as usize + 1);
    let mut out = vec![Vec::new(); n];
    for (i, &l) in labels.iter().enumerate() {
        out[l as usize].extend_from_slice(truths[i]);
    }
    out.retain(|m| !m.is_empty());
    out
}

/// Fleet consolidation of every flight's onboard records: records as member-truth lists.
fn consolidate(flights: &[FlownFlight], eps_m: f64) -> Vec<Vec<Option<u32>>> {
    let mut pts = Vec::new();
    let mut truths: Vec<&[Option<u32>]> = Vec::new();
    for f in flights {
        for (m, t) in f.merged.iter().zip(&f.member_truths) {
            pts.push(m.centroid);
            truths.push(t);
        }
    }
    let Ok(c) = dbscan_haversine(&pts, DbscanParams { eps_m, min_pts: 2 }) else {
        return Vec::new();
    };
    let mut out = vec![Vec::new(); c.n_clusters];
    for (i, &l) in c.labels.iter().enumerate() {
        out[l as usize].extend_from_slice(truths[i]);
    }
    out.retain(|m| !m.is_empty());
    out
}

/// How the fleet's consolidated records fare under the evidence model.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EvidenceScore {
    /// Consolidated records.
    pub records: usize,
    /// Of those, `confirmed` or `probable`.
    pub actionable: usize,
    /// Of those, glare (no true defect among their members' majority).
    pub actionable_glare: usize,
    /// Records that end `transient`.
    pub transient: usize,
    /// Distinct true defects some record stands for.
    pub seen: usize,
    /// Of those, standing for by a `confirmed` or `probable` record.
    pub seen_actionable: usize,
}

/// One consolidated defect record, as the service assesses it.
struct AssessedRecord {
    /// Its members: (flight, onboard record) pairs.
    members: Vec<(usize, usize)>,
    /// The mean of the members' centres.
    centre: LatLon,
    /// The members' class vote.
    class: DefectClass,
    /// Its evidence over all the flights.
    state: pvfleet_core::evidence::EvidenceState,
    /// The majority truth of its members (`None`: glare).
    truth: Option<u32>,
}

/// Consolidates the flights' onboard records as the service does (DBSCAN at `eps_m`, then
/// the statistical split with each flight's stated position error) and assesses each
/// defect's evidence from the flights that saw it, the flights whose frames imaged its
/// place, and its frame counts (as the service does from the reports' coverage and frame
/// counts).
fn assessed_records(flights: &[FlownFlight], eps_m: f64) -> Vec<AssessedRecord> {
    use pvfleet_core::evidence::{assess, EvidenceCounts, EvidenceParams};
    let mut pts = Vec::new();
    let mut owner: Vec<(usize, usize)> = Vec::new();
    for (k, f) in flights.iter().enumerate() {
        for (i, m) in f.merged.iter().enumerate() {
            pts.push(m.centroid);
            owner.push((k, i));
        }
    }
    let Some(labels) = service_labels(flights, eps_m) else {
        return Vec::new();
    };
    let n = labels.iter().copied().max().map_or(0, |m| m as usize + 1);
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, &l) in labels.iter().enumerate() {
        members[l as usize].push(i);
    }
    let mut out = Vec::with_capacity(n);
    for m in members.iter().filter(|m| !m.is_empty()) {
        let n = m.len() as f64;
        let centre = LatLon::new(
            m.iter().map(|&i| pts[i].lat_deg).sum::<f64>() / n,
            m.iter().map(|&i| pts[i].lon_deg).sum::<f64>() / n,
        );
        let seen_by: HashSet<usize> = m.iter().map(|&i| owner[i].0).collect();
        let covering = flights
            .iter()
            .enumerate()
            .filter(|(k, f)| seen_by.contains(k) || f.flight.frames_covering(centre) > 0)
            .count();
        let (mut frames_seen, mut frames_covering) = (0u32, 0u32);
        let mut truths: HashMap<Option<u32>, usize> = HashMap::new();
        let mut votes: HashMap<DefectClass, usize> = HashMap::new();
        for &i in m {
            let (k, j) = owner[i];
            let d = &flights[k].merged[j];
            frames_seen += d.frames_seen;
            frames_covering += flights[k]
                .flight
                .frames_covering(d.centroid)
                .max(d.frames_seen);
            *truths.entry(d.truth).or_default() += 1;
            *votes.entry(d.class).or_default() += 1;
        }
        let class = votes
            .into_iter()
            .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))
            .map(|x| x.0)
            .unwrap_or(DefectClass::Other);
        let e = assess(
            EvidenceCounts {
                flights_seen: seen_by.len() as u32,
                flights_covering: covering as u32,
                framed_sightings: m.len() as u32,
                frames_seen,
                frames_covering,
            },
            &EvidenceParams::for_class(class),
        );
        let truth = truths
            .into_iter()
            .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))
            .and_then(|x| x.0);
        out.push(AssessedRecord {
            members: m.iter().map(|&i| owner[i]).collect(),
            centre,
            class,
            state: e.state,
            truth,
        });
    }
    out
}

/// How the fleet's consolidated records ([`assessed_records`]) fare under the evidence
/// model.
fn evidence_score(flights: &[FlownFlight], eps_m: f64) -> EvidenceScore {
    use pvfleet_core::evidence::EvidenceState;
    let mut s = EvidenceScore::default();
    let (mut seen, mut seen_actionable) = (HashSet::new(), HashSet::new());
    for r in assessed_records(flights, eps_m) {
        let actionable = matches!(r.state, EvidenceState::Confirmed | EvidenceState::Probable);
        s.records += 1;
        s.transient += usize::from(r.state == EvidenceState::Transient);
        if actionable {
            s.actionable += 1;
            if r.truth.is_none() {
                s.actionable_glare += 1;
            }
        }
        if let Some(t) = r.truth {
            seen.insert(t);
            if actionable {
                seen_actionable.insert(t);
            }
        }
    }
    s.seen = seen.len();
    s.seen_actionable = seen_actionable.len();
    s
}

/// Two years' inspections compared (docs/INSPECTIONS.md) and scored against the truth.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct YearOverYear {
    /// True defects by true change (rows, in [`Change::ALL`] order) and measured change
    /// (columns, in that order, then "not listed": never seen, or only in a record that
    /// ends `transient` and so is left out of the comparison).
    pub confusion: [[usize; 7]; 6],
    /// Glare records the comparison lists (not `transient`), by measured change.
    pub glare: [usize; 6],
}

impl YearOverYear {
    /// The share of the true defects of change `c` the comparison calls `c`; `None` when
    /// there are none.
    pub fn share_right(&self, c: Change) -> Option<f64> {
        let i = c as usize;
        let n: usize = self.confusion[i].iter().sum();
        (n > 0).then(|| self.confusion[i][i] as f64 / n as f64)
    }

    /// The share of all true defects whose change the comparison gets right.
    pub fn overall_right(&self) -> f64 {
        let n: usize = self.confusion.iter().flatten().sum();
        let right: usize = (0..6).map(|i| self.confusion[i][i]).sum();
        right as f64 / n.max(1) as f64
    }
}

/// The true change of every defect over two years (indexed by its id, [`NextYear::ids`]):
/// what the comparison would say with every defect seen at its true ΔT.
pub fn true_changes(
    one: &[Defect],
    two: &NextYear,
    thresholds: &SeverityThresholds,
    step_k: f64,
) -> Vec<Change> {
    let mut out: Vec<Change> = two
        .fates
        .iter()
        .map(|f| match f {
            Fate::Repaired => Change::Resolved,
            _ => Change::Persisting, // set below from the two ΔTs
        })
        .collect();
    for (id, d) in two.ids.iter().zip(&two.defects) {
        let id = *id as usize;
        let was = one.get(id).map(|d| Seen {
            delta_t_k: Some(d.delta_t_k),
        });
        let now = Seen {
            delta_t_k: Some(d.delta_t_k),
        };
        let c =
            classify(d.class, was, Some(now), true, thresholds, step_k).expect("seen in year two");
        if id < out.len() {
            out[id] = c;
        } else {
            out.push(c);
        }
    }
    out
}

/// The service's comparison of year one (`flights[..n_one]`) with year two (the rest), over
/// the records consolidated from both years' flights together, scored against `truth`
/// ([`true_changes`]). Each true defect is judged by the record holding most of its
/// sightings; a record's ΔT in a year is the highest of that year's sightings, and year
/// two covers it when one of its flights imaged its place.
fn year_over_year(
    flights: &[FlownFlight],
    n_one: usize,
    truth: &[Change],
    thresholds: &SeverityThresholds,
    step_k: f64,
) -> YearOverYear {
    use pvfleet_core::evidence::EvidenceState;
    let records = assessed_records(flights, 1.0);
    let mut out = YearOverYear::default();
    let mut measured = Vec::with_capacity(records.len());
    for r in &records {
        let year = |in_year: &dyn Fn(usize) -> bool| {
            r.members
                .iter()
                .filter(|(k, _)| in_year(*k))
                .map(|&(k, i)| flights[k].merged[i].temp_c - REFERENCE_TEMP_C)
                .reduce(f64::max)
                .map(|dt| Seen {
                    delta_t_k: Some(dt),
                })
        };
        let (a, b) = (year(&|k| k < n_one), year(&|k| k >= n_one));
        let covered = b.is_some()
            || flights[n_one..]
                .iter()
                .any(|f| f.flight.frames_covering(r.centre) > 0);
        let change = (r.state != EvidenceState::Transient)
            .then(|| classify(r.class, a, b, covered, thresholds, step_k))
            .flatten();
        if let (None, Some(c)) = (r.truth, change) {
            out.glare[c as usize] += 1;
        }
        measured.push(change);
    }
    // Each true defect's home: the record with most of its sightings (ties: the first).
    let mut home: HashMap<u32, (usize, usize)> = HashMap::new();
    for (k, r) in records.iter().enumerate() {
        let mut counts: HashMap<u32, usize> = HashMap::new();
        for &(f, i) in &r.members {
            if let Some(t) = flights[f].merged[i].truth {
                *counts.entry(t).or_default() += 1;
            }
        }
        for (t, n) in counts {
            let e = home.entry(t).or_insert((k, n));
            if n > e.1 {
                *e = (k, n);
            }
        }
    }
    for (t, c) in truth.iter().enumerate() {
        let column = home
            .get(&(t as u32))
            .and_then(|&(k, _)| measured[k])
            .map_or(6, |m| m as usize);
        out.confusion[*c as usize][column] += 1;
    }
    out
}

/// Year two's flights over the aged plant, each detection's truth named by its id over both
/// years.
fn year_two_flights(
    plant: &Plant,
    year: &NextYear,
    plan: &FlightPlan,
    n_flights: usize,
    seed: u64,
    progress: &mut dyn FnMut(&str),
) -> Vec<FlownFlight> {
    (0..n_flights)
        .map(|k| {
            let mut rng = flight_rng(seed ^ 0x7ea2_0000, k);
            let mut f = fly(
                plant,
                &year.defects,
                plan,
                &Camera::default(),
                &DetectorModel::default(),
                &mut rng,
            );
            for d in &mut f.detections {
                d.truth = d.truth.map(|t| year.ids[t as usize]);
            }
            progress(&format!("year two: flight {} of {n_flights}", k + 1));
            onboard(f, 1.0, true)
        })
        .collect()
}

/// Year one's campaign, the plant aged a year and flown again, compared.
fn two_years(
    p: &Plant,
    truth: &[Defect],
    year_one: Vec<FlownFlight>,
    cfg: &EvalConfig,
    progress: &mut dyn FnMut(&str),
) -> (NextYear, YearOverYear) {
    let thresholds = SeverityThresholds::default();
    let year = next_year(
        p,
        truth,
        &YearParams::default(),
        &mut Rng(cfg.seed ^ 0x9ea2),
    );
    let changes = true_changes(truth, &year, &thresholds, DEFAULT_STEP_K);
    let n_one = year_one.len();
    let mut flights = year_one;
    flights.extend(year_two_flights(
        p,
        &year,
        &FlightPlan::default(),
        n_one,
        cfg.seed,
        progress,
    ));
    let score = year_over_year(&flights, n_one, &changes, &thresholds, DEFAULT_STEP_K);
    (year, score)
}

/// The mean, least and greatest of figures over seeds (the spread the tables report).
fn mean_min_max(v: &[f64]) -> (f64, f64, f64) {
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    let lo = v.iter().copied().fold(f64::MAX, f64::min);
    let hi = v.iter().copied().fold(f64::MIN, f64::max);
    (mean, lo, hi)
}

/// The fleet's flights over one plant.
struct Campaign {
    truth: Vec<Defect>,
    flights: Vec<FlownFlight>,
}

fn campaign(
    plant: &Plant,
    truth: &[Defect],
    plan: &FlightPlan,
    n_flights: usize,
    seed: u64,
    eps_m: f64,
    progress: &mut dyn FnMut(&str),
) -> Campaign {
    let mut flights = Vec::with_capacity(n_flights);
    for k in 0..n_flights {
        let mut rng = flight_rng(seed, k);
        let f = fly(
            plant,
            truth,
            plan,
            &Camera::default(),
            &DetectorModel::default(),
            &mut rng,
        );
        flights.push(onboard(f, eps_m, true));
        progress(&format!("flight {} of {n_flights}", k + 1));
    }
    Campaign {
        truth: truth.to_vec(),
        flights,
    }
}

/// The three stages' scores of a campaign, each over the whole fleet's output: every
/// frame detection; every flight's onboard records together (what concatenating the
/// flights' reports gives); the consolidated defects.
fn stages(c: &Campaign, fleet_eps_m: f64) -> [StageScore; 4] {
    let frames: Vec<[Option<u32>; 1]> = c
        .flights
        .iter()
        .flat_map(|f| f.flight.detections.iter().map(|d| [d.truth]))
        .collect();
    let raw = score_records(frames.iter().map(|x| &x[..]));
    let onboard = score_records(
        c.flights
            .iter()
            .flat_map(|f| f.member_truths.iter().map(|m| &m[..])),
    );
    let fleet_records = consolidate(&c.flights, fleet_eps_m);
    let fleet = score_records(fleet_records.iter().map(|m| &m[..]));
    let split_records = consolidate_split(&c.flights, fleet_eps_m);
    let split = score_records(split_records.iter().map(|m| &m[..]));
    [raw, onboard, fleet, split]
}

/// Everything `pvfleet eval` writes.
#[derive(Debug, Clone)]
pub struct EvalOutput {
    /// The markdown of docs/EVALUATION.md's simulated-flight section.
    pub markdown: String,
    /// The eps sweep as CSV.
    pub eps_csv: String,
    /// The eps sweep plot, RTK flights.
    pub eps_svg: String,
    /// The eps sweep plot, flights without RTK.
    pub eps_gnss_svg: String,
    /// The simulated plant's module layout (GeoJSON), for a site to import.
    pub layout_geojson: String,
}

/// Bytes of one radiometric thermal frame as an R-JPEG (640 × 512, ≈ 0.33 MB) and of one
/// RGB frame as a JPEG (1920 × 1080, ≈ 1.0 MB): what streaming the imagery would send.
const THERMAL_FRAME_MB: f64 = 0.33;
const RGB_FRAME_MB: f64 = 1.0;

/// Runs the four evaluations. `progress` hears of each flight flown.
pub fn run(cfg: &EvalConfig, progress: &mut dyn FnMut(&str)) -> EvalOutput {
    let (p, truth) = scenario(cfg);
    let n_flights = cfg.uavs * cfg.flights_per_uav;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "Plant: {} modules ({:.1} MW at {} W), {:.0} m × {:.0} m, {} ground-truth defects \
         ({} % of modules, 30 % of them paired with the module across the table). Fleet: {} \
         UAVs × {} flights. Camera: H20T thermal (640 × 512, 12 µm, 13.5 mm). Seed {}.\n",
        p.places.len(),
        p.megawatts(),
        crate::flight::MODULE_POWER_W,
        p.size_m.0,
        p.size_m.1,
        truth.len(),
        cfg.defect_fraction * 100.0,
        cfg.uavs,
        cfg.flights_per_uav,
        cfg.seed
    );

    // 1. Dup-FP by stage, RTK and not.
    let _ = writeln!(md, "#### 1. Duplicate-induced false positives by stage\n");
    let _ = writeln!(
        md,
        "| position | stage | records | duplicates | Dup-FP rate | glare FPs | over-merges | recall |"
    );
    let _ = writeln!(md, "|---|---|---:|---:|---:|---:|---:|---:|");
    let mut campaigns = Vec::new();
    for rtk in [true, false] {
        let plan = FlightPlan {
            rtk,
            ..Default::default()
        };
        let c = campaign(&p, &truth, &plan, n_flights, cfg.seed, 1.0, progress);
        let st = stages(&c, 1.0);
        for (name, s) in [
            "per-frame detections (raw)",
            "onboard de-dup (every flight's reports)",
            "fleet consolidation (all flights), DBSCAN only",
            "fleet consolidation, DBSCAN + statistical split (the service)",
        ]
        .iter()
        .zip(st)
        {
            let _ = writeln!(
                md,
                "| {} | {name} | {} | {} | {:.3} | {} | {} | {:.3} |",
                if rtk { "RTK" } else { "GNSS, no RTK" },
                s.records,
                s.duplicates,
                s.dup_fp_rate(),
                s.glare,
                s.over_merges,
                s.found as f64 / c.truth.len() as f64
            );
        }
        campaigns.push(c);
    }
    let gnss = campaigns.pop().expect("the GNSS campaign ran");
    let c = campaigns.pop().expect("the RTK campaign ran");

    // 2. eps sweep: the same RTK flights de-duplicated onboard and consolidated with eps.
    let _ = writeln!(
        md,
        "\n#### 2. DBSCAN eps sweep (onboard and fleet with the same eps, min_pts 2)\n"
    );
    let _ = writeln!(
        md,
        "| eps m | RTK: onboard records | fleet records | duplicates left | over-merges | true defects hidden | recall | no RTK: duplicates left | recall |"
    );
    let _ = writeln!(md, "|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut csv = String::from(
        "eps_m,onboard_records,fleet_records,duplicates_left,over_merges,hidden,recall,gnss_duplicates_left,gnss_recall\n",
    );
    let (mut dups, mut overs, mut hidden, mut gnss_dups, mut gnss_hidden) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for k in 1..=12 {
        let eps = k as f64 * 0.25;
        let flights: Vec<FlownFlight> = c
            .flights
            .iter()
            .map(|f| onboard(f.flight.clone(), eps, false))
            .collect();
        let onboard_n: usize = flights.iter().map(|f| f.merged.len()).sum();
        let recs = consolidate(&flights, eps);
        let s = score_records(recs.iter().map(|m| &m[..]));
        let recall = s.found as f64 / c.truth.len() as f64;
        let lost = c.truth.len() - s.found;
        let g_flights: Vec<FlownFlight> = gnss
            .flights
            .iter()
            .map(|f| onboard(f.flight.clone(), eps, false))
            .collect();
        let g_recs = consolidate(&g_flights, eps);
        let g = score_records(g_recs.iter().map(|m| &m[..]));
        let g_recall = g.found as f64 / gnss.truth.len() as f64;
        let _ = writeln!(
            md,
            "| {eps:.2} | {onboard_n} | {} | {} | {} | {lost} | {recall:.3} | {} | {g_recall:.3} |",
            s.records, s.duplicates, s.over_merges, g.duplicates
        );
        let _ = writeln!(
            csv,
            "{eps},{onboard_n},{},{},{},{lost},{recall:.4},{},{g_recall:.4}",
            s.records, s.duplicates, s.over_merges, g.duplicates
        );
        gnss_dups.push((eps, g.duplicates as f64));
        gnss_hidden.push((eps, (gnss.truth.len() - g.found) as f64));
        dups.push((eps, s.duplicates as f64));
        overs.push((eps, s.over_merges as f64));
        hidden.push((eps, lost as f64));
    }
    let svg = line_chart(
        "With RTK: duplicates left, over-merges, defects hidden against eps",
        "eps (m)",
        "defect records",
        &[
            Series {
                name: "duplicates left".into(),
                colour: "#d62728",
                points: dups,
            },
            Series {
                name: "over-merges".into(),
                colour: "#1f77b4",
                points: overs,
            },
            Series {
                name: "true defects hidden".into(),
                colour: "#7f7f7f",
                points: hidden,
            },
        ],
        Some(1.0),
    );
    let gnss_svg = line_chart(
        "Without RTK: duplicates left and true defects hidden against eps",
        "eps (m)",
        "defect records",
        &[
            Series {
                name: "duplicates left".into(),
                colour: "#d62728",
                points: gnss_dups,
            },
            Series {
                name: "true defects hidden".into(),
                colour: "#7f7f7f",
                points: gnss_hidden,
            },
        ],
        Some(1.0),
    );

    // 3. Flight envelope: one flight per setting.
    let _ = writeln!(
        md,
        "\n#### 3. Flight envelope (one RTK flight per setting)\n"
    );
    let _ = writeln!(
        md,
        "| altitude m | speed m/s | GSD cm | blur cm | frames | flight min | frame-level detection rate | recall after de-dup | Dup-FP raw → onboard |"
    );
    let _ = writeln!(md, "|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    let cam = Camera::default();
    for (alt, v) in [
        (5.0, 5.0),
        (10.0, 5.0),
        (15.0, 5.0),
        (10.0, 2.0),
        (10.0, 10.0),
    ] {
        let plan = FlightPlan {
            altitude_m: alt,
            speed_mps: v,
            ..Default::default()
        };
        let one = campaign(&p, &truth, &plan, 1, cfg.seed ^ 0xe0, 1.0, progress);
        let st = stages(&one, 1.0);
        let f = &one.flights[0].flight;
        let _ = writeln!(
            md,
            "| {alt:.0} | {v:.0} | {:.2} | {:.1} | {} | {:.1} | {:.3} | {:.3} | {:.3} → {:.3} |",
            cam.gsd_m(alt) * 100.0,
            v * cam.time_constant_s * 100.0,
            f.frames,
            f.duration_s / 60.0,
            f.detected_in_view as f64 / f.in_view.max(1) as f64,
            st[2].found as f64 / truth.len() as f64,
            st[0].dup_fp_rate(),
            st[1].dup_fp_rate()
        );
    }

    // 4. Bandwidth over the RTK campaign.
    let _ = writeln!(
        md,
        "\n#### 4. Bandwidth: imagery against relevance-only reports\n"
    );
    let start = chrono::DateTime::parse_from_rfc3339("2026-06-01T09:00:00Z")
        .expect("a literal time")
        .to_utc();
    let (mut report_bytes, mut reports_n, mut minutes, mut frames) = (0usize, 0usize, 0.0, 0u64);
    for (k, f) in c.flights.iter().enumerate() {
        let uav = format!("M300-{:02}", k % cfg.uavs + 1);
        let rs = reports(
            &crate::flight::FlightLabel {
                site: "SIM-5MW",
                uav: &uav,
                flight_id: &format!("{uav}-w{}", k / cfg.uavs + 1),
                inspection: None,
            },
            start,
            &f.flight,
            &f.merged,
            50,
        );
        reports_n += rs.len();
        report_bytes += rs.iter().map(String::len).sum::<usize>();
        minutes += f.flight.duration_s / 60.0;
        frames += f.flight.frames as u64;
    }
    let fps = frames as f64 / (minutes * 60.0);
    let report_mb_min = report_bytes as f64 / 1e6 / minutes;
    let _ = writeln!(
        md,
        "| stream | MB/min | of the thermal + RGB stream | saved |\n|---|---:|---:|---:|"
    );
    let rows = [
        (
            format!("every processed frame, thermal R-JPEG + RGB JPEG ({fps:.1} frames/s)"),
            fps * 60.0 * (THERMAL_FRAME_MB + RGB_FRAME_MB),
        ),
        (
            "one thermal + RGB frame a second".to_string(),
            60.0 * (THERMAL_FRAME_MB + RGB_FRAME_MB),
        ),
        (
            "the paper's raw-imagery baseline (PVF-10 profile)".to_string(),
            14.5,
        ),
    ];
    let full = rows[0].1;
    for (name, mb) in &rows {
        let _ = writeln!(md, "| {name} | {mb:.1} | {:.1} % | – |", 100.0 * mb / full);
    }
    let _ = writeln!(
        md,
        "| **v1 reports, relevance-only** ({reports_n} reports, {} detections, {:.0} B each) | **{report_mb_min:.4}** | {:.4} % | {:.3} % against 1 frame/s; {:.2} % against the paper's 14.5 MB/min |",
        c.flights.iter().map(|f| f.merged.len()).sum::<usize>(),
        report_bytes as f64 / c.flights.iter().map(|f| f.merged.len()).sum::<usize>().max(1) as f64,
        100.0 * report_mb_min / full,
        100.0 * (1.0 - report_mb_min / rows[1].1),
        100.0 * (1.0 - report_mb_min / 14.5),
    );
    let _ = writeln!(
        md,
        "\nFlight time {:.1} min over {} flights; reports of 50 detections, uncompressed JSON.",
        minutes,
        c.flights.len()
    );

    // 5. Evidence across flights: what the list says is real.
    let _ = writeln!(
        md,
        "\n#### 5. Evidence: confirmed and probable defects after one and two passes\n"
    );
    let _ = writeln!(
        md,
        "| position | passes | defect records | confirmed + probable | glare among them | transient | true defects seen | seen and confirmed or probable |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    );
    for (name, camp) in [("RTK", &c), ("GNSS, no RTK", &gnss)] {
        for passes in 1..=cfg.flights_per_uav {
            let e = evidence_score(&camp.flights[..passes * cfg.uavs], 1.0);
            let _ = writeln!(
                md,
                "| {name} | {passes} | {} | {} | {} ({:.1} %) | {} | {} | {:.3} ({} of {}) |",
                e.records,
                e.actionable,
                e.actionable_glare,
                100.0 * e.actionable_glare as f64 / e.actionable.max(1) as f64,
                e.transient,
                e.seen,
                e.seen_actionable as f64 / e.seen.max(1) as f64,
                e.seen_actionable,
                e.seen
            );
        }
    }
    // The same over five seeds (plants, defects and flights drawn anew): the spread.
    let _ = writeln!(
        md,
        "\nOver five seeds ({}–{}), all passes: mean [min–max].\n\n| position | glare among confirmed + probable | seen and confirmed or probable |\n|---|---:|---:|",
        cfg.seed,
        cfg.seed + 4
    );
    for rtk in [true, false] {
        let plan = FlightPlan {
            rtk,
            ..Default::default()
        };
        let (mut glare, mut recall) = (Vec::new(), Vec::new());
        for seed in cfg.seed..cfg.seed + 5 {
            let (p5, truth5) = scenario(&EvalConfig {
                seed,
                ..cfg.clone()
            });
            let camp = campaign(&p5, &truth5, &plan, n_flights, seed, 1.0, progress);
            let e = evidence_score(&camp.flights, 1.0);
            glare.push(100.0 * e.actionable_glare as f64 / e.actionable.max(1) as f64);
            recall.push(e.seen_actionable as f64 / e.seen.max(1) as f64);
        }
        let (gm, gl, gh) = mean_min_max(&glare);
        let (rm, rl, rh) = mean_min_max(&recall);
        let _ = writeln!(
            md,
            "| {} | {gm:.1} % [{gl:.1}–{gh:.1}] | {rm:.3} [{rl:.3}–{rh:.3}] |",
            if rtk { "RTK" } else { "GNSS, no RTK" }
        );
    }
    let _ = writeln!(
        md,
        "\nEach flight images the whole plant. A record's evidence (docs/EVIDENCE.md) counts the \
         flights that saw it of those whose frames imaged it, and its frames seen of frames \
         covering; glare shows in one frame and is not re-seen, so it ends `transient`."
    );

    // 6. Year over year: the plant a year on, flown again, compared with year one.
    let _ = writeln!(
        md,
        "\n#### 6. Year over year: two inspections compared against the truth\n"
    );
    let n_one = c.flights.len();
    let (year, yoy) = two_years(&p, &truth, c.flights, cfg, progress);
    let fates = |f: Fate| year.fates.iter().filter(|&&x| x == f).count();
    let _ = writeln!(
        md,
        "A year on, of year one's {} defects {} are repaired, {} grow (ΔT up 6–20 K), {} ease \
         (ΔT down 6–12 K, to at least 1 K) and {} stay (ΔT ±0.7 K); {} new ones appear. The \
         same fleet (RTK) flies {n_one} flights each year; the service's comparison (step 5 K, \
         the default CoA thresholds, `transient` records left out) runs over the records \
         consolidated from both years' flights, each true defect judged by the record that \
         holds most of its sightings. A true change is what the comparison would say at the \
         true ΔTs (a small change that crosses a CoA threshold is `worsened` or `improved`).\n",
        truth.len(),
        fates(Fate::Repaired),
        fates(Fate::Grown),
        fates(Fate::Eased),
        fates(Fate::Unchanged),
        year.ids.len() - (truth.len() - fates(Fate::Repaired)),
    );
    let names: Vec<&str> = Change::ALL.iter().map(|c| c.name()).collect();
    let _ = writeln!(
        md,
        "| true change | defects | {} | not listed | right |\n|---|---:|{}---:|---:|",
        names.join(" | "),
        "---:|".repeat(6)
    );
    for c in Change::ALL {
        let row = &yoy.confusion[c as usize];
        let n: usize = row.iter().sum();
        if n == 0 {
            continue;
        }
        let cells: Vec<String> = row.iter().map(usize::to_string).collect();
        let _ = writeln!(
            md,
            "| {} | {n} | {} | {:.3} |",
            c.name(),
            cells.join(" | "),
            yoy.share_right(c).unwrap_or(0.0)
        );
    }
    let glare: Vec<String> = yoy.glare.iter().map(usize::to_string).collect();
    let _ = writeln!(
        md,
        "| glare (no true defect) | {} | {} | – | – |",
        yoy.glare.iter().sum::<usize>(),
        glare.join(" | ")
    );
    let _ = writeln!(
        md,
        "| **all true defects** | {} | | | | | | | | **{:.3}** |",
        yoy.confusion.iter().flatten().sum::<usize>(),
        yoy.overall_right()
    );
    let mut per_seed: Vec<YearOverYear> = Vec::new();
    for seed in cfg.seed..cfg.seed + 5 {
        let cfg5 = EvalConfig {
            seed,
            ..cfg.clone()
        };
        let (p5, truth5) = scenario(&cfg5);
        let one = campaign(
            &p5,
            &truth5,
            &FlightPlan::default(),
            n_flights,
            seed,
            1.0,
            progress,
        );
        per_seed.push(two_years(&p5, &truth5, one.flights, &cfg5, progress).1);
    }
    let _ = writeln!(
        md,
        "\nOver five seeds ({}–{}; plants, defects, fates and flights drawn anew): share right, \
         mean [min–max].\n\n| true change | right |\n|---|---:|",
        cfg.seed,
        cfg.seed + 4
    );
    let spread = |v: Vec<f64>| {
        let (mean, lo, hi) = mean_min_max(&v);
        format!("{mean:.3} [{lo:.3}–{hi:.3}]")
    };
    for c in Change::ALL {
        let v: Vec<f64> = per_seed.iter().filter_map(|y| y.share_right(c)).collect();
        if !v.is_empty() {
            let _ = writeln!(md, "| {} | {} |", c.name(), spread(v));
        }
    }
    let _ = writeln!(
        md,
        "| glare records listed | {} |\n| **all true defects** | **{}** |",
        spread(
            per_seed
                .iter()
                .map(|y| y.glare.iter().sum::<usize>() as f64)
                .collect()
        )
        .replace(".000", ""),
        spread(per_seed.iter().map(YearOverYear::overall_right).collect())
    );
    EvalOutput {
        markdown: md,
        eps_csv: csv,
        eps_svg: svg,
        eps_gnss_svg: gnss_svg,
        layout_geojson: p.geojson(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn true_changes_follow_the_fates_at_the_true_delta_t() {
        let d = |dt: f64| Defect {
            class: DefectClass::HotspotSingle,
            module: 0,
            position: LatLon::new(0.0, 0.0),
            delta_t_k: dt,
            size_m: 0.16,
        };
        let one = vec![d(12.0), d(12.0), d(20.0), d(12.0), d(38.0)];
        let two = NextYear {
            defects: vec![d(22.0), d(13.0), d(9.0), d(41.0), d(30.0)],
            ids: vec![1, 2, 3, 4, 5],
            fates: vec![
                Fate::Repaired,
                Fate::Grown,
                Fate::Eased,
                Fate::Unchanged,
                Fate::Grown,
            ],
        };
        let t = true_changes(&one, &two, &SeverityThresholds::default(), 5.0);
        assert_eq!(
            t,
            vec![
                Change::Resolved,
                Change::Worsened, // 12 → 22 K
                Change::Improved, // 20 → 13 K
                Change::Improved, // 12 → 9 K: by less than the step, but CoA 2 → 1
                Change::Worsened, // 38 → 41 K: "unchanged", yet CoA 2 → 3 (the ΔTs decide)
                Change::New,
            ]
        );
    }

    #[test]
    fn stages_score_duplicates_glare_and_over_merges() {
        let recs: Vec<Vec<Option<u32>>> = vec![
            vec![Some(0), Some(0)],
            vec![Some(0)],
            vec![None],
            vec![Some(1), Some(2), Some(1)],
        ];
        let s = score_records(recs.iter().map(|m| &m[..]));
        assert_eq!(
            (s.records, s.duplicates, s.glare, s.over_merges, s.found),
            (4, 1, 1, 1, 2)
        );
        assert!((s.dup_fp_rate() - 0.25).abs() < 1e-12);
    }

    #[test]
    fn a_small_evaluation_runs_and_de_duplication_helps() {
        let cfg = EvalConfig {
            modules: 1040,
            defect_fraction: 0.03,
            uavs: 2,
            flights_per_uav: 1,
            seed: 7,
        };
        let mut flights = 0;
        let out = run(&cfg, &mut |_| flights += 1);
        assert_eq!(
            flights,
            2 * 2 + 5 + 2 * 5 * 2 + 2 + 5 * (2 + 2),
            "two campaigns of two flights, five envelope flights, the evidence's five seeds \
             of two campaigns, year two's flights, and five seeds of two years"
        );
        // Year over year: the comparison gets most defects' change right, the repaired ones
        // resolved and the new ones new.
        let section_6 = out.markdown.split("#### 6.").nth(1).expect("section 6");
        let right = |name: &str| -> f64 {
            let row = section_6
                .lines()
                .find(|l| l.starts_with(&format!("| {name} |")))
                .unwrap_or_else(|| panic!("no {name} row in {section_6}"));
            row.rsplit('|')
                .nth(1)
                .unwrap()
                .trim()
                .trim_matches('*')
                .parse()
                .expect(row)
        };
        assert!(right("resolved") > 0.8, "{section_6}");
        assert!(right("new") > 0.7, "{section_6}");
        assert!(right("persisting") > 0.7, "{section_6}");
        assert!(right("**all true defects**") > 0.7, "{section_6}");
        assert!(out.markdown.contains("#### 4. Bandwidth"));
        // Evidence: no glare is called real with RTK, and most true defects are.
        let rtk = out
            .markdown
            .lines()
            .find(|l| l.starts_with("| RTK | 1 |"))
            .expect("the evidence row");
        let cells: Vec<&str> = rtk.split('|').map(str::trim).collect();
        assert!(cells[5].starts_with("0 "), "{rtk}");
        let share: f64 = cells[8].split(' ').next().unwrap().parse().expect(rtk);
        assert!(share > 0.8, "{rtk}");
        assert_eq!(out.eps_csv.lines().count(), 13);
        assert!(out.eps_svg.contains("duplicates left"));
        // Raw Dup-FP is high (overlapping frames), onboard de-dup cuts it, fleet more, and
        // the split keeps it there while recall is no lower than DBSCAN alone.
        let section_1 = out.markdown.split("#### 2.").next().unwrap();
        let rows: Vec<Vec<String>> = section_1
            .lines()
            .filter(|l| l.starts_with("| RTK |"))
            .map(|l| l.split('|').map(|c| c.trim().to_string()).collect())
            .collect();
        let rates: Vec<f64> = rows.iter().map(|r| r[5].parse().unwrap()).collect();
        let recall: Vec<f64> = rows.iter().map(|r| r[8].parse().unwrap()).collect();
        assert_eq!(rates.len(), 4);
        assert!(
            rates[0] > 0.5 && rates[1] < rates[0] && rates[2] < rates[1] && rates[3] <= rates[1],
            "{rates:?}"
        );
        assert!(recall[3] >= recall[2], "{recall:?}");
    }
}
