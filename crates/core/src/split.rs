//! How many distinct defects one DBSCAN cluster holds: a statistical test on its sightings.
//!
//! DBSCAN at the paper's ε = 1 m chains the sightings of defects on neighbouring modules
//! (about 1 m apart) into one cluster; a smaller ε splits one defect's scattered sightings
//! into several. Each sighting's position error is known (its `pos_sigma_m`, or the site's
//! default), so a cluster is modelled as a mixture of isotropic Gaussians with those known
//! variances: only the means and weights are fitted (EM). Components are added one at a
//! time (each split proposed along a component's principal axis, and, with a module layout,
//! by the modules its sightings lie on) while the Bayesian information criterion falls, and a
//! split is kept only when
//! - every component holds at least `min_sightings` sightings' worth of weight (a defect seen
//!   once inside another's cluster is a stray sighting, not a second defect), and
//! - every two means are at least `min_separation_sigma` pooled σ apart (an EM fit of two
//!   components to one Gaussian converges to means 1.6 σ apart, so 2 σ keeps sampling noise
//!   from splitting one defect in two), and
//! - with a layout, no two components lie on the same module. The module a sighting falls on
//!   is a function of its position, so it is no evidence of its own; the layout enters as the
//!   prior on the defects instead: at most one per module in a cluster.
//!
//! **Which report saw what** is evidence too, and the EM fits it with the positions. A
//! report has been de-duplicated on board, so it lists one defect once (or, at the fragment
//! rate, more than once); a report that lists two sightings inside one cluster most likely
//! saw two defects there. And two real defects under a metre apart are imaged by the same
//! frames, so each is listed by most of the reports that list the other; a split of one
//! defect's sightings into two groups that never share a report is unlikely. The count model
//! ([`SplitParams::fragment_rate`], [`SplitParams::report_reach_m`]): a report could have
//! listed the defects near its sightings; it lists each with that defect's own probability
//! `q` (fitted; 1 for a cluster's only defect), `m` times with probability
//! `(1 − f) f^(m − 1)`, conditioned on listing one at least. A report's sightings (up to
//! three in the cluster) are scored together, summed over every way to assign them (by a
//! dynamic programme over the defects); `q` stands in for their mixture weights, and the BIC
//! counts it. Sightings without a report, bins, and reports listing more are scored one by
//! one as a plain mixture.
//!
//! The result depends only on the set of sightings, never on their order (they are sorted
//! before anything is summed), so an incremental consolidation that re-splits a cluster
//! whenever it changes gives exactly what a batch run gives.

use crate::geodesy::{LatLon, LocalFrame};

/// The position error assumed where neither the report nor the site says (RTK with attitude
/// and terrain error), metres per axis.
pub const DEFAULT_SIGMA_M: f64 = 0.25;

/// One sighting as the split sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitSighting {
    /// Reported centroid.
    pub at: LatLon,
    /// One-sigma position error per axis, metres (> 0).
    pub sigma_m: f64,
    /// The module it lies on, when the site has a layout.
    pub module: Option<u32>,
    /// The report that carried it, as any number equal exactly for the sightings of one
    /// report (only equality is used); `None` where unknown (then it is no count evidence).
    pub report: Option<u32>,
}

/// The split's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitParams {
    /// Two defects' means must be at least this many pooled σ apart.
    pub min_separation_sigma: f64,
    /// Sightings' worth of weight a defect needs.
    pub min_sightings: f64,
    /// At most this many defects per cluster.
    pub max_components: usize,
    /// Above this many sightings, the cluster is binned (cells of a quarter of the smallest
    /// σ) before fitting, so a defect seen thousands of times costs its extent, not its
    /// history.
    pub max_points: usize,
    /// Above this many (binned) points the cluster is left whole, one defect, as DBSCAN
    /// made it: the fit's cost grows with points × components, and a cluster that large is
    /// a chain of many defects (a row of hot modules) whose split would hold its site's lock
    /// for minutes. Such a cluster is listed as one record, as before the split existed.
    pub max_fit_points: usize,
    /// The share of reports that list one defect more than once (fragments that on-board
    /// de-duplication left). The higher it is, the less two sightings of one report in a
    /// cluster count as two defects: set it at or above the fleet's rate. A rate set too low turns
    /// fragments into duplicate records; one set too high only weakens the evidence (docs/EVALUATION.md
    /// measures both).  Default 0.3.
    pub fragment_rate: f64,
    /// Whether the split weighs which report listed which sighting at all (the count model);
    /// `false` scores positions only, as the split did before (sites whose defects were
    /// derived so keep it until they are reclustered).
    pub reports: bool,
    /// A report could have listed the defects within this distance (plus three of the
    /// sighting's σ) of one of its sightings, m: the frames that imaged one spot imaged its
    /// neighbours. A report is no evidence
    /// against a defect farther away (a long cluster, a flight's segment ending inside it).
    pub report_reach_m: f64,
}

impl Default for SplitParams {
    fn default() -> Self {
        SplitParams {
            min_separation_sigma: 2.0,
            min_sightings: 2.0,
            max_components: 32,
            max_points: 512,
            max_fit_points: 1024,
            fragment_rate: 0.3,
            reports: true,
            report_reach_m: 2.0,
        }
    }
}

/// A (possibly binned) weighted point in local metres.
#[derive(Debug, Clone, Copy)]
struct Pt {
    x: f64,
    y: f64,
    /// σ², m².
    var: f64,
    w: f64,
    module: Option<u32>,
    /// Dense report number within the cluster (`None`: unknown, or a bin of many).
    report: Option<u32>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Comp {
    x: f64,
    y: f64,
    /// Mixture weight (for the points no report is known for).
    pi: f64,
    /// The probability that a report listing the cluster lists this defect (1 for a
    /// cluster's only defect).
    q: f64,
}

/// A fitted mixture.
#[derive(Debug, Clone)]
struct Fit {
    comps: Vec<Comp>,
    log_lik: f64,
    /// Responsibilities, point-major (`n × k`).
    resp: Vec<f64>,
    /// Free parameters (for the BIC).
    parameters: f64,
}

const MAX_ITER: usize = 60;
const TOL: f64 = 1e-7;

/// Log-density of a point under one component (isotropic, known variance).
fn log_phi(p: &Pt, c: &Comp) -> f64 {
    let d2 = (p.x - c.x).powi(2) + (p.y - c.y).powi(2);
    -d2 / (2.0 * p.var) - (2.0 * std::f64::consts::PI * p.var).ln()
}

/// A report that lists at most this many of a cluster's sightings is scored jointly (its
/// `k^m` assignments enumerated); one that lists more (a row of hot modules seen by one
/// flight) has its points scored one by one, as the mixture does. The choice depends on the
/// report alone, never on `k`, so fits with different `k` are compared under one model.
const MAX_REPORT_SIGHTINGS: usize = 3;

/// The points grouped for the joint model: each report's (its points' indices), and the
/// points scored one by one (no report, a bin, or a report listing too many to enumerate).
struct Grouping {
    reports: Vec<Vec<usize>>,
    loose: Vec<usize>,
}

impl Grouping {
    fn of(pts: &[Pt]) -> Grouping {
        let mut by: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
        let mut loose = Vec::new();
        for (i, p) in pts.iter().enumerate() {
            match p.report {
                Some(r) => by.entry(r).or_default().push(i),
                None => loose.push(i),
            }
        }
        let mut reports = Vec::new();
        for (_, members) in by {
            if members.len() <= MAX_REPORT_SIGHTINGS {
                reports.push(members);
            } else {
                loose.extend(members);
            }
        }
        loose.sort_unstable();
        Grouping { reports, loose }
    }
}

/// Parameters of a `k`-component fit under this grouping: the means, the weights where
/// some point is loose, and each defect's `q` where there are reports and two or more.
fn parameters(g: &Grouping, k: usize) -> f64 {
    let weights = if g.loose.is_empty() { 0 } else { k - 1 };
    let q = if g.reports.is_empty() || k < 2 { 0 } else { k };
    (2 * k + weights + q) as f64
}

/// EM for the means, weights and report probabilities from these starting components.
///
/// Loose points are a mixture (`π_j φ_j`). A report's points are scored jointly: for each way
/// `z` to assign them, which defects the report lists how often (the count model of the
/// module header, `q_j`, fragment rate `f`, conditioned on the report listing one at least)
/// times their positions' densities; the report's likelihood sums over `z`.
fn em(pts: &[Pt], start: &[Comp], fragment_rate: f64, reach_m: f64) -> Fit {
    let k = start.len();
    let n = pts.len();
    let g = Grouping::of(pts);
    let mut comps = start.to_vec();
    if k == 1 {
        comps[0].q = 1.0;
    } else {
        // A defect every report lists leaves no room for a second: start below 1.
        for c in &mut comps {
            c.q = c.q.clamp(0.05, 0.95);
        }
    }
    let f = fragment_rate.clamp(1e-6, 1.0 - 1e-6);
    // listing[j * width + m]: P(a report lists defect j m times).
    let width = MAX_REPORT_SIGHTINGS + 1;
    let mut listing = vec![0.0; k * width];
    let mut resp = vec![0.0; n * k];
    let mut prev = f64::NEG_INFINITY;
    let mut log_lik = prev;
    let mut lp = vec![0.0; k];
    let mut phi = vec![0.0; n * k];
    let mut appears = vec![0.0; k];
    let mut reachable = vec![0.0; k];
    let mut reach: Vec<usize> = Vec::with_capacity(k);
    let (mut local_phi, mut local_listing) = (Vec::new(), Vec::new());
    let (mut local_resp, mut local_appears) = (Vec::new(), Vec::new());
    let mut scratch = Scratch::default();
    for _ in 0..MAX_ITER {
        for (i, p) in pts.iter().enumerate() {
            for (j, c) in comps.iter().enumerate() {
                phi[i * k + j] = log_phi(p, c);
            }
        }
        log_lik = 0.0;
        // E step, loose points.
        for &i in &g.loose {
            let p = &pts[i];
            let mut m = f64::NEG_INFINITY;
            for (j, c) in comps.iter().enumerate() {
                lp[j] = c.pi.max(1e-300).ln() + phi[i * k + j];
                m = m.max(lp[j]);
            }
            let s: f64 = lp.iter().map(|v| (v - m).exp()).sum();
            let lse = m + s.ln();
            log_lik += p.w * lse;
            for j in 0..k {
                resp[i * k + j] = (lp[j] - lse).exp();
            }
        }
        // E step, reports: all ways to assign each report's points, summed by a dynamic
        // programme over the defects.
        for (j, c) in comps.iter().enumerate() {
            listing[j * width] = 1.0 - c.q;
            for times in 1..width {
                listing[j * width + times] = c.q * (1.0 - f) * f.powi(times as i32 - 1);
            }
        }
        appears.iter_mut().for_each(|a| *a = 0.0);
        reachable.iter_mut().for_each(|r| *r = 0.0);
        for members in &g.reports {
            // The defects this report could have listed: those within reach of one of its
            // sightings (frames that image one spot image its neighbours), and each
            // sighting's likeliest.
            reach.clear();
            for (j, c) in comps.iter().enumerate() {
                let near = members.iter().any(|&i| {
                    let p = &pts[i];
                    // The reach, widened by three of the sighting's σ (it is where the report
                    // put it, not where it is).
                    let r = reach_m + 3.0 * p.var.sqrt();
                    (p.x - c.x).powi(2) + (p.y - c.y).powi(2) <= r * r
                });
                if near {
                    reach.push(j);
                }
            }
            for &i in members {
                let row = &phi[i * k..(i + 1) * k];
                let best = (0..k).fold(0, |b, j| if row[j] > row[b] { j } else { b });
                if !reach.contains(&best) {
                    reach.push(best);
                }
            }
            reach.sort_unstable();
            let (m, kr) = (members.len(), reach.len());
            local_phi.clear();
            for &i in members {
                local_phi.extend(reach.iter().map(|&j| phi[i * k + j]));
            }
            local_listing.clear();
            for &j in &reach {
                local_listing.extend_from_slice(&listing[j * width..(j + 1) * width]);
            }
            // P(the report lists at least one of them): the condition it meets.
            let ln_any = (1.0 - reach.iter().map(|&j| 1.0 - comps[j].q).product::<f64>())
                .max(1e-300)
                .ln();
            local_resp.clear();
            local_resp.resize(m * kr, 0.0);
            local_appears.clear();
            local_appears.resize(kr, 0.0);
            log_lik += score_report(
                m,
                &local_phi,
                kr,
                &local_listing,
                &mut local_resp,
                &mut local_appears,
                &mut scratch,
            ) - ln_any;
            for (a, &i) in members.iter().enumerate() {
                resp[i * k..(i + 1) * k].iter_mut().for_each(|r| *r = 0.0);
                for (b, &j) in reach.iter().enumerate() {
                    resp[i * k + j] = local_resp[a * kr + b];
                }
            }
            for (b, &j) in reach.iter().enumerate() {
                appears[j] += local_appears[b];
                reachable[j] += 1.0;
            }
        }
        // M step: precision-weighted means; weights from the loose points; each defect's q
        // as the expected share of reports listing it.
        let loose_total: f64 = g.loose.iter().map(|&i| pts[i].w).sum();
        for (j, c) in comps.iter_mut().enumerate() {
            let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
            for (i, p) in pts.iter().enumerate() {
                let a = resp[i * k + j] * p.w / p.var;
                sw += a;
                sx += a * p.x;
                sy += a * p.y;
            }
            if sw > 0.0 {
                c.x = sx / sw;
                c.y = sy / sw;
            }
            if loose_total > 0.0 {
                let sr: f64 = g.loose.iter().map(|&i| resp[i * k + j] * pts[i].w).sum();
                c.pi = sr / loose_total;
            }
            if k >= 2 && reachable[j] > 0.0 {
                // Below 1: a defect certain to be listed would make a report that lists
                // fewer sightings than such defects impossible.
                c.q = (appears[j] / reachable[j]).clamp(1e-9, 1.0 - 1e-9);
            }
        }
        if (log_lik - prev).abs() <= TOL * log_lik.abs().max(1.0) {
            break;
        }
        prev = log_lik;
    }
    Fit {
        comps,
        log_lik,
        resp,
        parameters: parameters(&g, k),
    }
}

/// One report's `m` points under the count model, over the `k` defects it could have listed
/// (`phi` and `resp` are `m × k`): the log-likelihood of which it lists how often and where
/// (without the condition that it lists one), and, added into `resp` and `appears`, each
/// point's responsibilities and each defect's probability of being listed. A dynamic
/// programme over the defects, its states the subsets of the report's at most
/// [`MAX_REPORT_SIGHTINGS`] points already assigned: `k · 3^m` terms instead of `k^m`
/// assignments. `listing[j · (MAX + 1) + c]` is P(defect j listed c times).
fn score_report(
    m: usize,
    phi: &[f64],
    k: usize,
    listing: &[f64],
    resp: &mut [f64],
    appears: &mut [f64],
    scratch: &mut Scratch,
) -> f64 {
    let width = MAX_REPORT_SIGHTINGS + 1;
    let states = 1usize << m;
    let full = states - 1;
    // Each point's densities scaled by its largest (the scale returns in the result).
    let mut scale = 0.0;
    let Scratch {
        dens,
        ahead,
        behind,
    } = scratch;
    dens.clear();
    dens.resize(m * k, 0.0);
    for a in 0..m {
        let row = &phi[a * k..(a + 1) * k];
        let top = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        scale += top;
        for j in 0..k {
            dens[a * k + j] = (row[j] - top).exp();
        }
    }
    // Defect j takes exactly the points of subset `set`.
    let weight = |j: usize, set: usize| -> f64 {
        let mut v = listing[j * width + set.count_ones() as usize];
        let mut rest = set;
        while rest != 0 {
            v *= dens[rest.trailing_zeros() as usize * k + j];
            rest &= rest - 1;
        }
        v
    };
    // Every subset of `free`, the empty one included.
    let subsets = |free: usize| {
        let mut next = Some(free);
        std::iter::from_fn(move || {
            let s = next?;
            next = (s != 0).then(|| (s - 1) & free);
            Some(s)
        })
    };
    // ahead[j][t]: the points in t assigned to defects before j; behind[j][t]: the others
    // assigned to j and after.
    ahead.clear();
    ahead.resize((k + 1) * states, 0.0);
    ahead[0] = 1.0;
    for j in 0..k {
        for t in 0..states {
            let a = ahead[j * states + t];
            if a == 0.0 {
                continue;
            }
            for set in subsets(full & !t) {
                ahead[(j + 1) * states + (t | set)] += a * weight(j, set);
            }
        }
    }
    let z = ahead[k * states + full];
    if z <= 0.0 {
        return f64::NEG_INFINITY;
    }
    behind.clear();
    behind.resize((k + 1) * states, 0.0);
    behind[k * states + full] = 1.0;
    for j in (0..k).rev() {
        for t in 0..states {
            behind[j * states + t] = subsets(full & !t)
                .map(|set| weight(j, set) * behind[(j + 1) * states + (t | set)])
                .sum();
        }
    }
    for j in 0..k {
        for t in 0..states {
            let a = ahead[j * states + t];
            if a == 0.0 {
                continue;
            }
            for set in subsets(full & !t).filter(|&s| s != 0) {
                let p = a * weight(j, set) * behind[(j + 1) * states + (t | set)] / z;
                appears[j] += p;
                let mut rest = set;
                while rest != 0 {
                    resp[rest.trailing_zeros() as usize * k + j] += p;
                    rest &= rest - 1;
                }
            }
        }
    }
    z.ln() + scale
}

/// Buffers [`score_report`] reuses from one report to the next.
#[derive(Default)]
struct Scratch {
    dens: Vec<f64>,
    ahead: Vec<f64>,
    behind: Vec<f64>,
}

fn bic(fit: &Fit, n_eff: f64) -> f64 {
    -2.0 * fit.log_lik + fit.parameters * n_eff.ln()
}

/// The component each point is assigned to (largest responsibility, ties to the lower).
fn hard(fit: &Fit, n: usize) -> Vec<usize> {
    let k = fit.comps.len();
    (0..n)
        .map(|i| {
            let row = &fit.resp[i * k..(i + 1) * k];
            let mut best = 0;
            for j in 1..k {
                if row[j] > row[best] {
                    best = j;
                }
            }
            best
        })
        .collect()
}

/// Whether a fit satisfies the constraints a split must meet.
fn admissible(pts: &[Pt], fit: &Fit, params: &SplitParams) -> bool {
    let k = fit.comps.len();
    let mut weight = vec![0.0; k];
    let mut var = vec![0.0; k];
    for (i, p) in pts.iter().enumerate() {
        for j in 0..k {
            let r = fit.resp[i * k + j] * p.w;
            weight[j] += r;
            var[j] += r * p.var;
        }
    }
    if weight.iter().any(|&w| w < params.min_sightings) {
        return false;
    }
    for a in 0..k {
        for b in a + 1..k {
            let pooled = ((var[a] / weight[a] + var[b] / weight[b]) / 2.0).sqrt();
            let d = ((fit.comps[a].x - fit.comps[b].x).powi(2)
                + (fit.comps[a].y - fit.comps[b].y).powi(2))
            .sqrt();
            if d < params.min_separation_sigma * pooled {
                return false;
            }
        }
    }
    // With a layout: at most one defect per module (the module holding most of a
    // component's weight is where it lies).
    let assign = hard(fit, pts.len());
    let mut modules: Vec<Vec<(u32, f64)>> = vec![Vec::new(); k];
    for (p, &j) in pts.iter().zip(&assign) {
        if let Some(m) = p.module {
            match modules[j].iter_mut().find(|(g, _)| *g == m) {
                Some(e) => e.1 += p.w,
                None => modules[j].push((m, p.w)),
            }
        }
    }
    let mut homes: Vec<u32> = modules
        .iter()
        .filter_map(|v| {
            v.iter()
                .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
                .map(|e| e.0)
        })
        .collect();
    let before = homes.len();
    homes.sort_unstable();
    homes.dedup();
    homes.len() == before && assign_counts_ok(&assign, k)
}

/// Every component keeps at least one point after hard assignment.
fn assign_counts_ok(assign: &[usize], k: usize) -> bool {
    let mut seen = vec![false; k];
    for &j in assign {
        seen[j] = true;
    }
    seen.iter().all(|&s| s)
}

/// Starting means for splitting component `c` of `fit` in two along its principal axis.
fn principal_split(pts: &[Pt], fit: &Fit, c: usize) -> Option<[Comp; 2]> {
    let k = fit.comps.len();
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (i, p) in pts.iter().enumerate() {
        let r = fit.resp[i * k + c] * p.w;
        sw += r;
        sx += r * p.x;
        sy += r * p.y;
    }
    if sw <= 0.0 {
        return None;
    }
    let (mx, my) = (sx / sw, sy / sw);
    let (mut cxx, mut cxy, mut cyy) = (0.0, 0.0, 0.0);
    for (i, p) in pts.iter().enumerate() {
        let r = fit.resp[i * k + c] * p.w;
        let (dx, dy) = (p.x - mx, p.y - my);
        cxx += r * dx * dx;
        cxy += r * dx * dy;
        cyy += r * dy * dy;
    }
    let (cxx, cxy, cyy) = (cxx / sw, cxy / sw, cyy / sw);
    // The largest eigenvalue of the 2 × 2 covariance and its eigenvector.
    let tr = cxx + cyy;
    let det = cxx * cyy - cxy * cxy;
    let l1 = tr / 2.0 + ((tr * tr / 4.0 - det).max(0.0)).sqrt();
    if l1 <= 0.0 {
        return None;
    }
    let (vx, vy) = if cxy.abs() > 1e-12 {
        (l1 - cyy, cxy)
    } else if cxx >= cyy {
        (1.0, 0.0)
    } else {
        (0.0, 1.0)
    };
    let norm = (vx * vx + vy * vy).sqrt();
    let s = 0.8 * l1.sqrt() / norm;
    let pi = fit.comps[c].pi / 2.0;
    Some([
        Comp {
            x: mx - s * vx,
            y: my - s * vy,
            pi,
            q: 0.8,
        },
        Comp {
            x: mx + s * vx,
            y: my + s * vy,
            pi,
            q: 0.8,
        },
    ])
}

/// Starting means for splitting component `c` by the modules its points lie on (one per
/// module that holds at least `min_sightings` of them).
fn module_split(pts: &[Pt], fit: &Fit, c: usize, params: &SplitParams) -> Option<Vec<Comp>> {
    let assign = hard(fit, pts.len());
    let mut groups: Vec<(u32, f64, f64, f64)> = Vec::new();
    for (p, &j) in pts.iter().zip(&assign) {
        let (Some(m), true) = (p.module, j == c) else {
            continue;
        };
        match groups.iter_mut().find(|g| g.0 == m) {
            Some(g) => {
                g.1 += p.w;
                g.2 += p.w * p.x;
                g.3 += p.w * p.y;
            }
            None => groups.push((m, p.w, p.w * p.x, p.w * p.y)),
        }
    }
    groups.retain(|g| g.1 >= params.min_sightings);
    if groups.len() < 2 {
        return None;
    }
    groups.sort_by_key(|g| g.0);
    let pi = fit.comps[c].pi / groups.len() as f64;
    Some(
        groups
            .iter()
            .map(|g| Comp {
                x: g.2 / g.1,
                y: g.3 / g.1,
                pi,
                q: 0.8,
            })
            .collect(),
    )
}

/// The sightings' indices sorted by coordinates, σ and module.
fn canonical_order(sightings: &[SplitSighting]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..sightings.len()).collect();
    let key = |s: &SplitSighting| (s.at.lat_deg, s.at.lon_deg, s.sigma_m, s.module);
    order.sort_by(|&a, &b| {
        let (ka, kb) = (key(&sightings[a]), key(&sightings[b]));
        ka.0.total_cmp(&kb.0)
            .then(ka.1.total_cmp(&kb.1))
            .then(ka.2.total_cmp(&kb.2))
            .then(ka.3.cmp(&kb.3))
    });
    order
}

/// Canonical order of the input and local coordinates (anchored on the first point in that
/// order), binned when there are many.
fn prepare(sightings: &[SplitSighting], params: &SplitParams) -> (Vec<Pt>, Vec<usize>, Vec<usize>) {
    let order = canonical_order(sightings);
    // The reports renumbered 0.. in canonical order (only equality counts).
    let mut dense: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    for &i in &order {
        if let Some(r) = sightings[i].report {
            let next = dense.len() as u32;
            dense.entry(r).or_insert(next);
        }
    }
    let frame = LocalFrame::new(sightings[order[0]].at);
    let raw: Vec<Pt> = order
        .iter()
        .map(|&i| {
            let s = &sightings[i];
            let (x, y) = frame.to_local(s.at);
            Pt {
                x,
                y,
                var: s.sigma_m * s.sigma_m,
                w: 1.0,
                module: s.module,
                report: s.report.filter(|_| params.reports).map(|r| dense[&r]),
            }
        })
        .collect();
    // `bin_of[r]`: the point (or bin) the r-th sorted sighting went to.
    if raw.len() <= params.max_points {
        let bins = (0..raw.len()).collect();
        return (raw, bins, order);
    }
    let cell = raw.iter().map(|p| p.var.sqrt()).fold(f64::MAX, f64::min) / 4.0;
    let mut index: std::collections::BTreeMap<(i64, i64, Option<u32>), usize> =
        std::collections::BTreeMap::new();
    let mut bins: Vec<Pt> = Vec::new();
    let mut bin_of = Vec::with_capacity(raw.len());
    for p in &raw {
        let k = (
            (p.x / cell).floor() as i64,
            (p.y / cell).floor() as i64,
            p.module,
        );
        let b = *index.entry(k).or_insert_with(|| {
            bins.push(Pt {
                x: 0.0,
                y: 0.0,
                var: 0.0,
                w: 0.0,
                module: p.module,
                // A bin holds many reports' sightings: no count evidence (a cluster this
                // large is decided by its positions).
                report: None,
            });
            bins.len() - 1
        });
        let t = &mut bins[b];
        t.x += p.x;
        t.y += p.y;
        t.var += p.var;
        t.w += 1.0;
        bin_of.push(b);
    }
    for t in &mut bins {
        t.x /= t.w;
        t.y /= t.w;
        t.var /= t.w;
    }
    (bins, bin_of, order)
}

/// Splits one cluster: a label per sighting (`0..k`, in input order), the same label for the
/// sightings of one defect. Labels are numbered by the component's first sighting in the
/// canonical (coordinate) order, so they too do not depend on the input order.
pub fn split_cluster(sightings: &[SplitSighting], params: &SplitParams) -> Vec<u32> {
    let n = sightings.len();
    if (n as f64) < 2.0 * params.min_sightings || n < 2 {
        return vec![0; n];
    }
    let (pts, bin_of, order) = prepare(sightings, params);
    if pts.len() > params.max_fit_points {
        return vec![0; n];
    }
    let n_eff: f64 = pts.iter().map(|p| p.w).sum();
    let (sx, sy) = pts.iter().fold((0.0, 0.0), |a, p| {
        (a.0 + p.w * p.x / p.var, a.1 + p.w * p.y / p.var)
    });
    let sp: f64 = pts.iter().map(|p| p.w / p.var).sum();
    let (f, reach) = (params.fragment_rate, params.report_reach_m);
    let mut best = em(
        &pts,
        &[Comp {
            x: sx / sp,
            y: sy / sp,
            pi: 1.0,
            q: 1.0,
        }],
        f,
        reach,
    );
    let mut best_bic = bic(&best, n_eff);
    while best.comps.len() < params.max_components {
        // Proposals are fitted on the component's own sightings (a split changes little
        // elsewhere), so a round costs the cluster once, not once per component; the best
        // few are then refitted on the whole cluster and must pass there.
        let assign = hard(&best, pts.len());
        let mut candidates: Vec<(f64, usize, Vec<Comp>)> = Vec::new();
        for c in 0..best.comps.len() {
            let local: Vec<Pt> = pts
                .iter()
                .zip(&assign)
                .filter(|(_, &j)| j == c)
                .map(|(p, _)| *p)
                .collect();
            if local.iter().map(|p| p.w).sum::<f64>() < 2.0 * params.min_sightings {
                continue;
            }
            let one = em(
                &local,
                &[Comp {
                    pi: 1.0,
                    q: 1.0,
                    ..best.comps[c]
                }],
                f,
                reach,
            );
            let mut proposals: Vec<Vec<Comp>> = Vec::new();
            if let Some(two) = principal_split(&local, &one, 0) {
                proposals.push(two.to_vec());
            }
            if let Some(parts) = module_split(&local, &one, 0, params) {
                proposals.push(parts);
            }
            for parts in proposals {
                if best.comps.len() - 1 + parts.len() > params.max_components {
                    continue;
                }
                let fit = em(&local, &parts, f, reach);
                let gain = -2.0 * (fit.log_lik - one.log_lik)
                    + (fit.parameters - one.parameters) * n_eff.ln();
                if gain < 0.0 && admissible(&local, &fit, params) {
                    candidates.push((gain, c, fit.comps));
                }
            }
        }
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut accepted = false;
        for (_, c, parts) in candidates.into_iter().take(3) {
            let scale = best.comps[c].pi;
            let mut start: Vec<Comp> = best.comps.clone();
            start.splice(
                c..=c,
                parts.into_iter().map(|p| Comp {
                    pi: p.pi * scale,
                    ..p
                }),
            );
            let fit = em(&pts, &start, f, reach);
            let b = bic(&fit, n_eff);
            if b < best_bic && admissible(&pts, &fit, params) {
                best_bic = b;
                best = fit;
                accepted = true;
                break;
            }
        }
        if !accepted {
            break;
        }
    }
    // Labels in canonical order of each component's first point.
    let assign = hard(&best, pts.len());
    let mut renumber: Vec<Option<u32>> = vec![None; best.comps.len()];
    let mut next = 0;
    let mut label_of_bin = Vec::with_capacity(pts.len());
    for &j in &assign {
        let l = *renumber[j].get_or_insert_with(|| {
            next += 1;
            next - 1
        });
        label_of_bin.push(l);
    }
    // Back to input order: the r-th sorted sighting is `order[r]`.
    let mut labels = vec![0; n];
    for (r, &i) in order.iter().enumerate() {
        labels[i] = label_of_bin[bin_of[r]];
    }
    labels
}

/// Splits every cluster of a clustering (`labels`, one per sighting): the batch reference
/// of the incremental consolidation, and what the evaluation runs. Returns one label per
/// sighting; sightings of one defect share it.
pub fn split_clusters(
    sightings: &[SplitSighting],
    labels: &[u32],
    params: &SplitParams,
) -> Vec<u32> {
    assert_eq!(sightings.len(), labels.len());
    let mut clusters: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for (i, &l) in labels.iter().enumerate() {
        clusters.entry(l).or_default().push(i);
    }
    let mut out = vec![0; labels.len()];
    let mut next = 0;
    for members in clusters.values() {
        let s: Vec<SplitSighting> = members.iter().map(|&i| sightings[i]).collect();
        let parts = split_cluster(&s, params);
        let k = parts.iter().copied().max().map_or(0, |m| m + 1);
        for (&i, &p) in members.iter().zip(&parts) {
            out[i] = next + p;
        }
        next += k;
    }
    out
}

/// One flight's onboard de-duplication: DBSCAN over its frame detections (`params`), then
/// each cluster split into the defects it holds by the frame scatter of its detections
/// (`sigmas_m`, one per point, m; `None` leaves DBSCAN's clusters whole). Within a flight
/// the GNSS error is common to every frame, so what scatters one defect's detections is
/// attitude and pixel error alone: a tighter σ than the one the service splits by. The
/// onboard pipeline and the simulator's onboard stage both run this, so what the
/// evaluation scores is what the drone does.
pub fn split_flight(
    points: &[LatLon],
    sigmas_m: Option<&[f64]>,
    params: crate::dbscan::DbscanParams,
) -> Result<crate::dbscan::Clustering, crate::dbscan::DbscanError> {
    let mut clustering = crate::dbscan::dbscan_haversine(points, params)?;
    let Some(sigmas) = sigmas_m else {
        return Ok(clustering);
    };
    assert_eq!(sigmas.len(), points.len(), "one σ per point");
    let sightings: Vec<SplitSighting> = points
        .iter()
        .zip(sigmas)
        .map(|(&at, &sigma_m)| SplitSighting {
            at,
            sigma_m,
            module: None,
            report: None,
        })
        .collect();
    clustering.labels = split_clusters(&sightings, &clustering.labels, &SplitParams::default());
    clustering.n_clusters = clustering
        .labels
        .iter()
        .copied()
        .max()
        .map_or(0, |m| m as usize + 1);
    Ok(clustering)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::destination;

    fn gauss(state: &mut u64) -> f64 {
        // Box–Muller on a 64-bit LCG: deterministic test noise.
        let (a, b) = (unit(state), unit(state));
        (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
    }

    fn around(c: LatLon, n: usize, sigma: f64, seed: &mut u64) -> Vec<SplitSighting> {
        let f = LocalFrame::new(c);
        (0..n)
            .map(|_| SplitSighting {
                at: f.to_geo((gauss(seed) * sigma, gauss(seed) * sigma)),
                sigma_m: sigma,
                module: None,
                report: None,
            })
            .collect()
    }

    fn parts(labels: &[u32]) -> usize {
        labels.iter().copied().max().map_or(0, |m| m as usize + 1)
    }

    #[test]
    fn two_defects_a_metre_apart_are_two_and_one_defect_stays_one() {
        let a = LatLon::new(49.4, 26.98);
        let b = destination(a, 0.0, 1.05);
        let (mut one_kept, mut two_found) = (0, 0);
        for trial in 0..50u64 {
            let mut seed = trial * 7919 + 1;
            let single = around(a, 9, 0.25, &mut seed);
            one_kept += usize::from(parts(&split_cluster(&single, &SplitParams::default())) == 1);
            let mut pair = around(a, 9, 0.25, &mut seed);
            pair.extend(around(b, 9, 0.25, &mut seed));
            let labels = split_cluster(&pair, &SplitParams::default());
            if parts(&labels) == 2 {
                // And each part is (mostly) one defect's.
                let first: Vec<u32> = labels[..9].to_vec();
                let zeros = first.iter().filter(|&&l| l == 0).count();
                let major = zeros.max(9 - zeros);
                assert!(major >= 7, "trial {trial}: {labels:?}");
                two_found += 1;
            }
        }
        assert!(one_kept >= 48, "one defect kept whole in {one_kept}/50");
        assert!(two_found >= 48, "two defects found in {two_found}/50");
    }

    #[test]
    fn a_stray_sighting_is_not_a_defect_and_close_means_are_one() {
        let a = LatLon::new(-33.9, 18.4);
        let mut seed = 42;
        let mut s = around(a, 10, 0.25, &mut seed);
        s.push(SplitSighting {
            at: destination(a, 90.0, 1.0),
            sigma_m: 0.25,
            module: None,
            report: None,
        });
        assert_eq!(parts(&split_cluster(&s, &SplitParams::default())), 1);
        // Two defects 0.3 m apart (1.2 σ) cannot be told apart: one.
        let mut close = around(a, 10, 0.25, &mut seed);
        close.extend(around(destination(a, 0.0, 0.3), 10, 0.25, &mut seed));
        assert_eq!(parts(&split_cluster(&close, &SplitParams::default())), 1);
    }

    #[test]
    fn with_a_layout_two_parts_on_one_module_are_one_defect() {
        let a = LatLon::new(49.4, 26.98);
        let b = destination(a, 90.0, 1.2);
        let mut seed = 5;
        let mut s = around(a, 12, 0.25, &mut seed);
        s.extend(around(b, 12, 0.25, &mut seed));
        assert_eq!(parts(&split_cluster(&s, &SplitParams::default())), 2);
        let on_one: Vec<SplitSighting> = s
            .iter()
            .map(|x| SplitSighting {
                module: Some(7),
                ..*x
            })
            .collect();
        assert_eq!(parts(&split_cluster(&on_one, &SplitParams::default())), 1);
    }

    #[test]
    fn the_position_error_decides_what_is_separable() {
        // The same two groups 1.05 m apart: two defects at RTK accuracy, one at 1 m.
        let a = LatLon::new(10.0, 100.0);
        let b = destination(a, 45.0, 1.05);
        let mut seed = 9;
        let mut s = around(a, 9, 0.25, &mut seed);
        s.extend(around(b, 9, 0.25, &mut seed));
        assert_eq!(parts(&split_cluster(&s, &SplitParams::default())), 2);
        let vague: Vec<SplitSighting> = s
            .iter()
            .map(|x| SplitSighting { sigma_m: 1.0, ..*x })
            .collect();
        assert_eq!(parts(&split_cluster(&vague, &SplitParams::default())), 1);
    }

    #[test]
    fn a_cluster_too_large_to_fit_is_left_whole() {
        // A row of 60 hot spots 1.05 m apart, 30 sightings each with 0.3 m spread: 1,800
        // sightings over 63 m that binning cannot reduce below the fit's bound.
        let a = LatLon::new(49.4, 26.98);
        let mut seed = 11;
        let mut s = Vec::new();
        for k in 0..60 {
            s.extend(around(
                destination(a, 90.0, 1.05 * k as f64),
                30,
                0.3,
                &mut seed,
            ));
        }
        let labels = split_cluster(&s, &SplitParams::default());
        assert_eq!(parts(&labels), 1);
    }

    #[test]
    fn a_defect_seen_thousands_of_times_is_binned_and_stays_one() {
        let a = LatLon::new(49.4, 26.98);
        let mut seed = 3;
        let s = around(a, 5000, 0.25, &mut seed);
        assert_eq!(parts(&split_cluster(&s, &SplitParams::default())), 1);
        let mut two = s.clone();
        two.extend(around(destination(a, 0.0, 1.05), 5000, 0.25, &mut seed));
        let labels = split_cluster(&two, &SplitParams::default());
        assert_eq!(parts(&labels), 2);
        let wrong = labels[..5000].iter().filter(|&&l| l != labels[0]).count();
        assert!(wrong < 100, "{wrong} of 5000 sightings misassigned");
    }

    /// `n` reports over one spot: each lists it once, and with probability `fragments` twice.
    fn reported(
        c: LatLon,
        reports: std::ops::Range<u32>,
        fragments: f64,
        seed: &mut u64,
    ) -> Vec<SplitSighting> {
        let mut out = Vec::new();
        for r in reports {
            let extra = usize::from(unit(seed) < fragments);
            for mut s in around(c, 1 + extra, 0.25, seed) {
                s.report = Some(r);
                out.push(s);
            }
        }
        out
    }

    /// A uniform draw in (0, 1) from a 64-bit LCG.
    fn unit(state: &mut u64) -> f64 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn without_reports(s: &[SplitSighting]) -> Vec<SplitSighting> {
        s.iter()
            .map(|x| SplitSighting { report: None, ..*x })
            .collect()
    }

    #[test]
    fn reports_that_list_both_tell_two_close_defects_apart() {
        // Two defects 0.55 m apart (2.2 σ), both listed by each of nine reports: the
        // positions alone often cannot tell them apart; that the same reports list both is
        // the evidence.
        let a = LatLon::new(49.4, 26.98);
        let b = destination(a, 90.0, 0.55);
        let (mut with, mut without) = (0, 0);
        for trial in 0..60u64 {
            let mut seed = trial * 104729 + 3;
            let mut s = reported(a, 0..9, 0.0, &mut seed);
            s.extend(reported(b, 0..9, 0.0, &mut seed));
            with += usize::from(parts(&split_cluster(&s, &SplitParams::default())) == 2);
            without += usize::from(
                parts(&split_cluster(
                    &without_reports(&s),
                    &SplitParams::default(),
                )) == 2,
            );
        }
        // (45 and 30 of 60 when this was written.)
        assert!(with >= 40, "two found in {with}/60 with reports");
        assert!(
            with >= without + 8,
            "{with} with reports, {without} without"
        );
    }

    #[test]
    fn one_defect_listed_once_per_report_stays_one_even_with_fragments() {
        let a = LatLon::new(-33.9, 18.4);
        let mut kept = 0;
        for trial in 0..60u64 {
            let mut seed = trial * 7727 + 11;
            // Fragments at the rate the split assumes.
            let s = reported(a, 0..9, SplitParams::default().fragment_rate, &mut seed);
            kept += usize::from(parts(&split_cluster(&s, &SplitParams::default())) == 1);
        }
        assert!(kept >= 58, "one defect kept whole in {kept}/60");
    }

    #[test]
    fn a_split_into_groups_no_report_shares_is_not_two_defects() {
        // One defect seen by ten reports whose positions fall in two groups 0.5 m apart
        // (2 σ, a bias between two flights' poses): groups that never share a report are
        // one defect.
        let a = LatLon::new(10.0, 100.0);
        let b = destination(a, 0.0, 0.5);
        let mut split_without_reports = 0;
        let mut split_with = 0;
        for trial in 0..60u64 {
            let mut seed = trial * 31 + 5;
            // Reports 0–4 saw it at a, 5–9 at b: each report lists one sighting.
            let mut s = reported(a, 0..5, 0.0, &mut seed);
            s.extend(reported(b, 5..10, 0.0, &mut seed));
            split_with += usize::from(parts(&split_cluster(&s, &SplitParams::default())) > 1);
            split_without_reports += usize::from(
                parts(&split_cluster(
                    &without_reports(&s),
                    &SplitParams::default(),
                )) > 1,
            );
        }
        // (2 and 12 of 60 when this was written: the positions alone are tempted.)
        assert!(
            split_without_reports >= 6,
            "{split_without_reports}/60 without reports"
        );
        assert!(
            split_with * 3 <= split_without_reports,
            "{split_with} with reports, {split_without_reports} without"
        );
    }

    /// [`score_report`] by brute force: every assignment of the report's points.
    fn score_by_enumeration(
        members: &[usize],
        phi: &[f64],
        k: usize,
        listing: &[f64],
    ) -> (f64, Vec<f64>, Vec<f64>) {
        let width = MAX_REPORT_SIGHTINGS + 1;
        let m = members.len();
        let mut ways = Vec::new();
        for code in 0..k.pow(m as u32) {
            let z: Vec<usize> = (0..m).map(|a| code / k.pow(a as u32) % k).collect();
            let mut v = 1.0;
            for j in 0..k {
                v *= listing[j * width + z.iter().filter(|&&x| x == j).count()];
            }
            let ln = v.ln()
                + members
                    .iter()
                    .zip(&z)
                    .map(|(&i, &j)| phi[i * k + j])
                    .sum::<f64>();
            ways.push((z, ln));
        }
        let top = ways.iter().map(|w| w.1).fold(f64::NEG_INFINITY, f64::max);
        let lse = top + ways.iter().map(|w| (w.1 - top).exp()).sum::<f64>().ln();
        let (mut resp, mut appears) = (vec![0.0; phi.len()], vec![0.0; k]);
        for (z, ln) in &ways {
            let p = (ln - lse).exp();
            for (&i, &j) in members.iter().zip(z) {
                resp[i * k + j] += p;
            }
            for (j, a) in appears.iter_mut().enumerate() {
                if z.contains(&j) {
                    *a += p;
                }
            }
        }
        (lse, resp, appears)
    }

    #[test]
    fn the_report_programme_equals_every_assignment_summed() {
        let mut seed = 17u64;
        for trial in 0..300 {
            let k = 1 + trial % 4;
            let m = 1 + (trial / 4) % MAX_REPORT_SIGHTINGS;
            let members: Vec<usize> = (0..m).collect();
            let phi: Vec<f64> = (0..m * k).map(|_| -30.0 * unit(&mut seed)).collect();
            let width = MAX_REPORT_SIGHTINGS + 1;
            let (f, mut listing) = (0.1 + 0.5 * unit(&mut seed), vec![0.0; k * width]);
            for j in 0..k {
                let q = if k == 1 { 1.0 } else { unit(&mut seed) };
                listing[j * width] = 1.0 - q;
                for c in 1..width {
                    listing[j * width + c] = q * (1.0 - f) * f.powi(c as i32 - 1);
                }
            }
            let (mut resp, mut appears) = (vec![0.0; m * k], vec![0.0; k]);
            let got = score_report(
                m,
                &phi,
                k,
                &listing,
                &mut resp,
                &mut appears,
                &mut Scratch::default(),
            );
            let (want, want_resp, want_appears) = score_by_enumeration(&members, &phi, k, &listing);
            assert!((got - want).abs() < 1e-9, "trial {trial}: {got} vs {want}");
            for (a, b) in resp
                .iter()
                .zip(&want_resp)
                .chain(appears.iter().zip(&want_appears))
            {
                assert!((a - b).abs() < 1e-9, "trial {trial}: {a} vs {b}");
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        #[test]
        fn the_split_does_not_depend_on_the_order(
            pts in proptest::collection::vec((0.0f64..360.0, 0.0f64..2.5, 0u32..3, 0u32..6), 1..40),
            rot in 0usize..40,
        ) {
            let a = LatLon::new(49.4, 26.98);
            let s: Vec<SplitSighting> = pts
                .iter()
                .map(|&(b, d, m, r)| SplitSighting { at: destination(a, b, d), sigma_m: 0.25, module: Some(m), report: Some(r) })
                .collect();
            let labels = split_cluster(&s, &SplitParams::default());
            let mut r = s.clone();
            r.rotate_left(rot % s.len());
            // Only which sightings share a report counts, not its number.
            r.iter_mut().for_each(|x| x.report = x.report.map(|v| v * 7 + 3));
            let mut back = split_cluster(&r, &SplitParams::default());
            back.rotate_right(rot % s.len());
            proptest::prop_assert!(crate::dbscan::same_partition(&labels, &back));
        }
    }
}
