//! Scoring detectors on the simulated dataset's test split, what `pvdetect eval` runs:
//! [`evaluate`] decodes the fusion network's peaks into boxes and [`score`] matches any
//! detector's boxes to the truths, AP per class at IoU 0.5 and averaged over 0.5:0.95
//! (all-point interpolation), macro-F1 and recall at the confidence threshold, the recall
//! of small targets (boxes under 64 px² of the thermal frame), the precision–recall curve,
//! and the re-acquisition rule's effect ([`reacquire`]).

use crate::dataset::{indices, sample, DatasetConfig, GtBox, Sample, Split, CLASSES};
use crate::fusion::{input_tables, Batch, FusionNet, Variant, STRIDE};
use crate::model::{decode, Detected};
use crate::palette::ColourTable;
use burn::prelude::*;

fn iou(a: (f32, f32, f32, f32), b: (f32, f32, f32, f32)) -> f32 {
    let iw = (a.2.min(b.2) - a.0.max(b.0)).max(0.0);
    let ih = (a.3.min(b.3) - a.1.max(b.1)).max(0.0);
    let inter = iw * ih;
    let area = |r: (f32, f32, f32, f32)| (r.2 - r.0).max(0.0) * (r.3 - r.1).max(0.0);
    inter / (area(a) + area(b) - inter).max(1e-6)
}

/// All-point interpolated AP of detections `(conf, true positive)` against `n_gt` truths.
fn average_precision(mut scored: Vec<(f32, bool)>, n_gt: usize) -> f64 {
    if n_gt == 0 {
        return f64::NAN;
    }
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut points = Vec::with_capacity(scored.len());
    for (_, hit) in &scored {
        if *hit {
            tp += 1;
        } else {
            fp += 1;
        }
        points.push((tp as f64 / n_gt as f64, tp as f64 / (tp + fp) as f64));
    }
    // Precision made monotone from the right, integrated over recall.
    let mut ap = 0.0;
    let mut best = 0.0f64;
    let mut prev_recall = points.last().map_or(0.0, |p| p.0);
    for &(r, p) in points.iter().rev() {
        ap += (prev_recall - r) * best;
        best = best.max(p);
        prev_recall = r;
    }
    ap + prev_recall * best
}

/// The scores of a model on the test split.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Scores {
    /// Frames scored.
    pub frames: usize,
    /// Boxes in them.
    pub truths: usize,
    /// mAP at IoU 0.5 over the classes present.
    pub map50: f64,
    /// mAP averaged over IoU 0.5:0.95 (step 0.05).
    pub map50_95: f64,
    /// Macro-F1 at the confidence threshold.
    pub macro_f1: f64,
    /// Recall at the threshold (IoU 0.5, right class).
    pub recall: f64,
    /// Recall of boxes under 64 px².
    pub small_recall: f64,
    /// AP@0.5 per class name.
    pub ap50: Vec<(String, f64)>,
    /// Frames per second of the model alone (batch 1, this machine).
    pub fps: f64,
    /// Precision against recall at IoU 0.5, all classes together:
    /// `(recall, precision, confidence)`, recall rising.
    pub pr_curve: Vec<[f64; 3]>,
}

/// Per class, each detection's `(confidence, true positive)`.
type Scored = Vec<Vec<(f32, bool)>>;

/// Matches detections to truths greedily by confidence at `thr`: per class, `(conf, hit)`
/// lists and the number of truths, and which truths were found.
fn matches(
    frames: &[(Vec<Detected>, Vec<GtBox>)],
    thr: f32,
) -> (Scored, Vec<usize>, Vec<Vec<bool>>) {
    let k = CLASSES.len();
    let mut scored = vec![Vec::new(); k];
    let mut n_gt = vec![0usize; k];
    let mut found = Vec::new();
    for (dets, gts) in frames {
        let mut used = vec![false; gts.len()];
        let mut dets = dets.clone();
        dets.sort_by(|a, b| b.conf.total_cmp(&a.conf));
        for d in &dets {
            let best = gts
                .iter()
                .enumerate()
                .filter(|(i, g)| !used[*i] && CLASSES[d.class] == g.class)
                .map(|(i, g)| (i, iou(d.bbox, g.bbox)))
                .filter(|(_, o)| *o >= thr)
                .max_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, _)) = best {
                used[i] = true;
            }
            scored[d.class].push((d.conf, best.is_some()));
        }
        for g in gts {
            n_gt[CLASSES.iter().position(|c| *c == g.class).expect("known")] += 1;
        }
        found.push(used);
    }
    (scored, n_gt, found)
}

/// Runs the network on one sample: its decoded peaks above 0.01, and the seconds the
/// network itself took (not the rendering of its inputs).
pub fn model_detections(
    net: &FusionNet,
    variant: Variant,
    s: &Sample,
    tables: &[ColourTable],
    dev: &Device,
) -> (Vec<Detected>, f64) {
    let (w, h) = (s.camera.width as usize, s.camera.height as usize);
    let (gw, gh) = (w / STRIDE, h / STRIDE);
    let b = Batch::with_tables(std::slice::from_ref(s), &[tables.to_vec()], w, h, dev);
    let t = std::time::Instant::now();
    let out = net.forward(b.palettes, b.rgb, variant);
    let heat: Vec<f32> = out.heat.into_data().try_to_vec::<f32>().expect("f32");
    let sides: Vec<f32> = out.boxes.into_data().try_to_vec::<f32>().expect("f32");
    let seconds = t.elapsed().as_secs_f64();
    (decode(&heat, &sides, gw, gh, 0.01), seconds)
}

/// The ΔT detector's hot spots of one sample as scored detections (its classes among
/// [`CLASSES`]; boxes from inclusive pixel bounds), and the seconds it took.
pub fn delta_t_detections(s: &Sample) -> (Vec<Detected>, f64) {
    use crate::detector::{DeltaT, Detector, FrameView};
    let t = std::time::Instant::now();
    let hot = DeltaT::default().detect(&FrameView::of(s));
    let seconds = t.elapsed().as_secs_f64();
    let found = hot
        .iter()
        .filter_map(|h| {
            Some(Detected {
                class: CLASSES.iter().position(|c| *c == h.class)?,
                conf: h.conf as f32,
                bbox: (
                    h.bbox.0 as f32,
                    h.bbox.1 as f32,
                    h.bbox.2 as f32 + 1.0,
                    h.bbox.3 as f32 + 1.0,
                ),
            })
        })
        .collect();
    (found, seconds)
}

/// The re-acquisition of the evaluation: which of a frame's detections are re-shot and
/// how a re-shot is judged (the onboard controller's [`Reacquisition`] rules, at the
/// model's frame size).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReacquireRule {
    /// Detections from this confidence up to `tau_ra` are candidates (below it, noise).
    pub min_conf: f64,
    /// The paper's τ_ra: detections below it are uncertain.
    pub tau_ra: f64,
    /// Only boxes smaller than this are re-shot, px².
    pub max_area_px: f64,
    /// Re-shots per frame.
    pub budget: u32,
    /// Confidence the re-shot detection needs to confirm.
    pub tau_confirm: f64,
    /// How near the re-shot's centre it must be, px.
    pub radius_px: f64,
    /// Whether the re-shot view is turned back about the principal point before the
    /// detector sees it (for a model trained along the rows; one trained in every
    /// direction, rotation augmentation, sees it as shot).
    pub turn_back: bool,
}

impl Default for ReacquireRule {
    fn default() -> Self {
        ReacquireRule {
            min_conf: 0.1,
            tau_ra: 0.3,
            max_area_px: 256.0,
            budget: 3,
            // Chosen on the validation split (docs/EVALUATION.md): a re-shot confirms when
            // it sees the class near its centre at all; 0.1 and 0.3 scored lower.
            tau_confirm: 0.05,
            radius_px: 12.0,
            turn_back: true,
        }
    }
}

/// What re-acquisition did over an evaluation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ReacquireStats {
    /// Re-shots taken.
    pub reshots: u32,
    /// Candidates confirmed.
    pub confirmed: u32,
    /// Candidates dropped.
    pub dropped: u32,
}

/// Re-acquires the uncertain small detections of sample `index`: each is re-aimed at by
/// the Rodrigues gimbal command, re-shot hovering (the simulator renders the same scene
/// from the new gimbal angles; glare moves), run through `detect`, and kept with the
/// higher of the two confidences, or dropped.
pub fn reacquire(
    data: &DatasetConfig,
    index: u64,
    s: &Sample,
    found: Vec<Detected>,
    rule: &ReacquireRule,
    stats: &mut ReacquireStats,
    mut detect: impl FnMut(&Sample) -> Vec<Detected>,
) -> Vec<Detected> {
    use crate::dataset::{reshoot, Reshot};
    use crate::reacquire::{GimbalLimits, Reacquisition, Verdict};
    let mut policy = Reacquisition::new(rule.tau_ra, rule.max_area_px, rule.budget);
    policy.tau_confirm = rule.tau_confirm;
    policy.confirm_radius_px = rule.radius_px;
    let limits = GimbalLimits::h20t();
    let centre = |x: &Detected| {
        (
            ((x.bbox.0 + x.bbox.2) / 2.0) as f64,
            ((x.bbox.1 + x.bbox.3) / 2.0) as f64,
        )
    };
    let mut found = found;
    let mut order: Vec<usize> = (0..found.len()).collect();
    order.sort_by(|a, b| found[*b].conf.total_cmp(&found[*a].conf));
    let mut keep = vec![true; found.len()];
    for i in order {
        let d = found[i];
        if (d.conf as f64) < rule.min_conf {
            continue;
        }
        let (u, v) = centre(&d);
        let area = ((d.bbox.2 - d.bbox.0) * (d.bbox.3 - d.bbox.1)) as f64;
        let Some(cmd) = policy.plan(&s.camera, &s.pose, &limits, u, v, area, d.conf as f64) else {
            continue;
        };
        stats.reshots += 1;
        let shot = reshoot(
            data,
            index,
            Reshot {
                pitch_deg: cmd.pitch_deg,
                yaw_deg: cmd.yaw_deg,
                k: stats.reshots as u64,
            },
        );
        let (cx, cy) = (s.camera.cx, s.camera.cy);
        // Near nadir a yaw–pitch gimbal turns far in yaw to tilt sideways, so the re-shot
        // view is turned by up to 90°: for a model trained along the rows it is turned
        // back about the principal point (the turn is known from the gimbal angles) before
        // the detector sees it; a model trained in every direction sees it as shot.
        let view = if rule.turn_back {
            upright(shot, s)
        } else {
            shot
        };
        let again = detect(&view);
        let nearest = again.iter().filter(|x| x.class == d.class).min_by(|a, b| {
            let dist = |x: &Detected| {
                let (u, v) = centre(x);
                (u - cx).hypot(v - cy)
            };
            dist(a).total_cmp(&dist(b))
        });
        let judged = policy.judge(
            &s.camera,
            d.conf as f64,
            nearest.map(|x| {
                let (u, v) = centre(x);
                (u, v, x.conf as f64)
            }),
        );
        match judged {
            // The frame's own box stays: the re-shot view is turned by the gimbal's yaw,
            // its axis-aligned box is not one in the frame (the pipeline projects the
            // re-shot's box to WGS84 instead).
            Verdict::Confirmed { conf } => {
                stats.confirmed += 1;
                found[i].conf = conf as f32;
            }
            Verdict::Dropped => {
                stats.dropped += 1;
                keep[i] = false;
            }
        }
    }
    found
        .into_iter()
        .zip(keep)
        .filter_map(|(d, k)| k.then_some(d))
        .collect()
}

/// The re-shot `shot` of `frame` turned about its principal point so that its rows run
/// as the frame's do (nearest pixel; the corners the turn brings in repeat the edge).
fn upright(shot: Sample, frame: &Sample) -> Sample {
    use crate::dataset::map_pixel;
    let (cx, cy) = (shot.camera.cx, shot.camera.cy);
    let (Some(a), Some(b)) = (
        map_pixel(&shot, frame, (cx, cy)),
        map_pixel(&shot, frame, (cx + 10.0, cy)),
    ) else {
        return shot;
    };
    // The re-shot's +u axis, seen in the frame; the turn takes the frame's +u onto it.
    let angle = (b.1 - a.1).atan2(b.0 - a.0);
    let (sin, cos) = angle.sin_cos();
    let (w, h) = (shot.camera.width as usize, shot.camera.height as usize);
    let mut temps = vec![0f32; w * h];
    let mut rgb = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            // Pixel (u, v) of the upright view is, in the re-shot, the point turned by −angle.
            let (du, dv) = (u as f64 + 0.5 - cx, v as f64 + 0.5 - cy);
            let (su, sv) = (cx + cos * du + sin * dv, cy - sin * du + cos * dv);
            let (su, sv) = (
                (su.floor() as isize).clamp(0, w as isize - 1) as usize,
                (sv.floor() as isize).clamp(0, h as isize - 1) as usize,
            );
            temps[v * w + u] = shot.temps[sv * w + su];
            rgb[(v * w + u) * 3..(v * w + u) * 3 + 3]
                .copy_from_slice(&shot.rgb[(sv * w + su) * 3..(sv * w + su) * 3 + 3]);
        }
    }
    Sample { temps, rgb, ..shot }
}

/// Scores weights on the first `frames` test-split frames of `data`, their inputs rendered
/// in its palettes (with the normalised map after them for a model trained with it).
pub fn evaluate(
    net: &FusionNet,
    data: &DatasetConfig,
    (variant, normalised): (Variant, bool),
    frames: usize,
    conf_threshold: f32,
) -> Scores {
    let dev = Device::flex();
    let tables = input_tables(&data.palettes, normalised);
    score(data, Split::Test, frames, conf_threshold, |_, s| {
        model_detections(net, variant, s, &tables, &dev)
    })
}

/// Scores a detector on the first `frames` frames of `split` (the test split for the
/// tables; the validation split to tune on): `detect` gives a frame's detections (by its
/// index and sample) and the seconds its detector took.
pub fn score(
    data: &DatasetConfig,
    split: Split,
    frames: usize,
    conf_threshold: f32,
    mut detect: impl FnMut(u64, &Sample) -> (Vec<Detected>, f64),
) -> Scores {
    let mut scored_frames = Vec::new();
    let mut model_seconds = 0.0;
    for i in indices(data.seed, split, frames) {
        let s = sample(data, i);
        let (found, seconds) = detect(i, &s);
        model_seconds += seconds;
        scored_frames.push((found, s.boxes.clone()));
    }
    let truths: usize = scored_frames.iter().map(|f| f.1.len()).sum();
    let map_at = |thr: f32| {
        let (scored, n_gt, _) = matches(&scored_frames, thr);
        let aps: Vec<f64> = scored
            .into_iter()
            .zip(&n_gt)
            .map(|(s, n)| average_precision(s, *n))
            .collect();
        let present: Vec<f64> = aps.iter().copied().filter(|a| !a.is_nan()).collect();
        (
            present.iter().sum::<f64>() / present.len().max(1) as f64,
            aps,
        )
    };
    // mAP at IoU 0.5, 0.55, …, 0.95; the first is mAP@0.5, with its per-class APs.
    let pr_curve = pr_curve(&matches(&scored_frames, 0.5));
    let mut at_thresholds = (0..10).map(|k| map_at(0.5 + 0.05 * k as f32));
    let (map50, aps) = at_thresholds.next().expect("ten thresholds");
    let map50_95 = (map50 + at_thresholds.map(|m| m.0).sum::<f64>()) / 10.0;
    // Operating point: detections above the threshold.
    let kept: Vec<(Vec<Detected>, Vec<GtBox>)> = scored_frames
        .iter()
        .map(|(d, g)| {
            (
                d.iter()
                    .copied()
                    .filter(|x| x.conf >= conf_threshold)
                    .collect(),
                g.clone(),
            )
        })
        .collect();
    let (scored, n_gt, found) = matches(&kept, 0.5);
    let f1s: Vec<f64> = scored
        .iter()
        .zip(&n_gt)
        .filter(|(_, n)| **n > 0)
        .map(|(s, n)| {
            let tp = s.iter().filter(|x| x.1).count() as f64;
            let (p, r) = (tp / s.len().max(1) as f64, tp / *n as f64);
            if p + r > 0.0 {
                2.0 * p * r / (p + r)
            } else {
                0.0
            }
        })
        .collect();
    let hits: usize = found.iter().flatten().filter(|x| **x).count();
    let (mut small, mut small_hit) = (0usize, 0usize);
    for ((_, gts), used) in kept.iter().zip(&found) {
        for (g, u) in gts.iter().zip(used) {
            if g.area() < 64.0 {
                small += 1;
                small_hit += *u as usize;
            }
        }
    }
    Scores {
        frames: scored_frames.len(),
        truths,
        map50,
        map50_95,
        macro_f1: f1s.iter().sum::<f64>() / f1s.len().max(1) as f64,
        recall: hits as f64 / truths.max(1) as f64,
        small_recall: small_hit as f64 / small.max(1) as f64,
        ap50: CLASSES
            .iter()
            .zip(aps)
            .map(|(c, a)| (c.name().to_string(), a))
            .collect(),
        fps: scored_frames.len() as f64 / model_seconds.max(1e-9),
        pr_curve,
    }
}

/// The precision–recall curve at IoU 0.5 of all classes' detections together (micro
/// average), as `(recall, precision, confidence)`, recall rising.
fn pr_curve((scored, n_gt, _): &(Scored, Vec<usize>, Vec<Vec<bool>>)) -> Vec<[f64; 3]> {
    let total: usize = n_gt.iter().sum();
    let mut all: Vec<(f32, bool)> = scored.iter().flatten().copied().collect();
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0usize, 0usize);
    // A point at each true positive (where recall steps up, precision is at its peak), and
    // the last detection's: at most one per truth, however long the low-confidence tail.
    let mut out = Vec::new();
    for (k, (conf, hit)) in all.iter().enumerate() {
        if *hit {
            tp += 1;
        } else {
            fp += 1;
        }
        if *hit || k + 1 == all.len() {
            out.push([
                tp as f64 / total.max(1) as f64,
                tp as f64 / (tp + fp) as f64,
                *conf as f64,
            ]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn average_precision_of_known_rankings() {
        // Perfect ranking of 2 truths: AP 1; a false positive first halves the precision
        // at both recalls.
        assert!((average_precision(vec![(0.9, true), (0.8, true)], 2) - 1.0).abs() < 1e-12);
        let ap = average_precision(vec![(0.9, false), (0.8, true), (0.7, true)], 2);
        assert!((ap - 2.0 / 3.0).abs() < 1e-12, "{ap}");
        assert!((average_precision(vec![(0.9, true)], 2) - 0.5).abs() < 1e-12);
        assert!(average_precision(vec![], 0).is_nan());
    }

    #[test]
    fn a_box_overlaps_itself_whole_and_a_disjoint_one_not_at_all() {
        let b = (2.0, 3.0, 10.0, 7.0);
        assert!((iou(b, b) - 1.0).abs() < 1e-6);
        assert_eq!(iou(b, (20.0, 3.0, 30.0, 7.0)), 0.0);
    }

    #[test]
    fn reacquisition_confirms_what_the_reshot_sees_and_drops_what_it_does_not() {
        use crate::dataset::{indices, sample};
        let data = DatasetConfig::default();
        let i = indices(data.seed, Split::Test, 1)[0];
        let s = sample(&data, i);
        let (cx, cy) = (s.camera.cx as f32, s.camera.cy as f32);
        let det = |class, conf, (u, v): (f32, f32)| Detected {
            class,
            conf,
            bbox: (u - 3.0, v - 3.0, u + 3.0, v + 3.0),
        };
        let found = vec![
            det(0, 0.2, (40.0, 40.0)),   // uncertain and small: re-shot
            det(1, 0.9, (100.0, 60.0)),  // certain: kept as is
            det(0, 0.05, (120.0, 90.0)), // noise: not re-shot
        ];
        let rule = ReacquireRule::default();
        let mut stats = ReacquireStats::default();
        // The re-shot sees the class at its centre, more surely: confirmed, higher conf.
        let kept = reacquire(&data, i, &s, found.clone(), &rule, &mut stats, |shot| {
            assert_eq!(shot.speed_mps, 0.0, "re-shots hover");
            vec![det(0, 0.6, (cx, cy))]
        });
        assert_eq!(
            stats,
            ReacquireStats {
                reshots: 1,
                confirmed: 1,
                dropped: 0
            }
        );
        assert_eq!(kept.len(), 3);
        assert_eq!(kept[0].conf, 0.6);
        assert_eq!(kept[0].bbox, found[0].bbox, "the frame's own box stays");
        // Another class there, or the class far from the centre: dropped.
        for seen in [det(1, 0.6, (cx, cy)), det(0, 0.6, (cx + 30.0, cy))] {
            let mut stats = ReacquireStats::default();
            let kept = reacquire(&data, i, &s, found.clone(), &rule, &mut stats, |_| {
                vec![seen]
            });
            assert_eq!(stats.dropped, 1);
            assert_eq!(kept, vec![found[1], found[2]]);
        }
    }
}
