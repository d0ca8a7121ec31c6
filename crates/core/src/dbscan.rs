//! DBSCAN over the haversine distance, for WGS84 points, in O(n log n).
//!
//! Semantics are scikit-learn's: a point's ε-neighbourhood includes the point itself, a point
//! is *core* when its neighbourhood holds at least `min_pts` points, clusters are the
//! connected components of core points under "within ε", and a non-core point within ε of a
//! core point is a *border* point of that cluster. Unlike scikit-learn, noise is not
//! labelled −1: every noise point is returned as a cluster of its own, because a defect seen
//! once is still a defect.
//!
//! ## How it is fast
//! Points are bucketed in latitude rows one ε high and radix-sorted by (row, longitude key);
//! for any one plant the offset cell and the point's index pack into one `u64`, so three
//! 11-bit passes sort it. Every neighbour of a point then lies in its own row or the next,
//! inside a longitude window that a two-pointer sweep walks in order. A candidate pair is
//! first tested with the small-angle form of the haversine (`Δφ²/4 + cos²φ_row·Δλ²/4`
//! against `sin²(ε/2R)`, with the cosines of the rows' middle latitudes); only pairs inside a
//! band around the threshold that bounds that form's error (10⁻⁶ plus the row-cosine error),
//! or with a large Δλ (near the poles), are decided by the exact haversine. The window width
//! follows the rows' poleward edge and wraps across the antimeridian, so the poles and ±180°
//! need no special data. Extra memory is about 34 bytes a point (see docs/BENCHMARKS.md).
//!
//! ## Determinism
//! The partition depends only on the set of points, not on their order. A border point
//! reachable from two clusters joins the one whose nearest core point is nearest (ties
//! broken by that core point's coordinates), which does not depend on order either.

use crate::geodesy::{LatLon, MEAN_EARTH_RADIUS_M};
use std::f64::consts::{FRAC_PI_2, PI};

/// DBSCAN parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DbscanParams {
    /// Neighbourhood radius in metres (great-circle, mean Earth radius). The paper uses 1.0.
    pub eps_m: f64,
    /// Minimum neighbourhood size, the point itself included, for a core point. The paper
    /// uses 2.
    pub min_pts: usize,
}

impl Default for DbscanParams {
    fn default() -> Self {
        Self {
            eps_m: 1.0,
            min_pts: 2,
        }
    }
}

/// Parameters DBSCAN cannot work with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DbscanError {
    /// `eps_m` outside (0.01 m, 100 km].
    #[error("eps_m must be within [0.01, 100000] metres, got {0}")]
    Eps(f64),
    /// `min_pts` of zero.
    #[error("min_pts must be at least 1")]
    MinPts,
    /// A coordinate that is not finite or out of range.
    #[error("point {index} is not a valid WGS84 position: [{lat}, {lon}]")]
    Point {
        /// Index in the input.
        index: usize,
        /// Latitude given.
        lat: f64,
        /// Longitude given.
        lon: f64,
    },
    /// A group list of the wrong length.
    #[error("{groups} groups given for {points} points")]
    Groups {
        /// Points given.
        points: usize,
        /// Groups given.
        groups: usize,
    },
    /// More points than a `u32` index can address.
    #[error("at most {} points can be clustered at once", u32::MAX - 1)]
    TooMany,
}

/// What DBSCAN made of one point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum PointKind {
    /// At least `min_pts` points within ε.
    Core = 0,
    /// Not core, but within ε of a core point.
    Border = 1,
    /// Neither: a cluster of its own.
    Noise = 2,
}

/// The result: one cluster label per input point, in input order.
#[derive(Debug, Clone, PartialEq)]
pub struct Clustering {
    /// Cluster label of each input point, `0..n_clusters`. Noise points have labels of their
    /// own, so every label is a real group.
    pub labels: Vec<u32>,
    /// What each point is.
    pub kinds: Vec<PointKind>,
    /// Number of clusters, noise singletons included.
    pub n_clusters: usize,
}

impl Clustering {
    /// The members of each cluster, as input indices in ascending order.
    pub fn members(&self) -> Vec<Vec<u32>> {
        let mut out = vec![Vec::new(); self.n_clusters];
        for (i, &l) in self.labels.iter().enumerate() {
            out[l as usize].push(i as u32);
        }
        out
    }
}

/// Clusters WGS84 points ([lat, lon] degrees) with DBSCAN over the haversine distance.
///
/// ```
/// use pvfleet_core::dbscan::{dbscan_haversine, DbscanParams};
/// use pvfleet_core::geodesy::{destination, LatLon};
/// let a = LatLon::new(49.407251, 26.984173);
/// let pts = [a, destination(a, 90.0, 0.6), destination(a, 90.0, 5.0)];
/// let c = dbscan_haversine(&pts, DbscanParams { eps_m: 1.0, min_pts: 2 }).unwrap();
/// assert_eq!(c.labels[0], c.labels[1]);
/// assert_ne!(c.labels[0], c.labels[2]); // noise is its own cluster
/// assert_eq!(c.n_clusters, 2);
/// ```
pub fn dbscan_haversine(
    points: &[LatLon],
    params: DbscanParams,
) -> Result<Clustering, DbscanError> {
    dbscan_haversine_grouped(points, None, params)
}

/// [`dbscan_haversine`] where two points are neighbours only if they are within ε **and**
/// in the same group (for module-aware consolidation: the group is the module a point lies
/// on, one shared value for points off the layout). `groups[i]` is point i's group.
pub fn dbscan_haversine_grouped(
    points: &[LatLon],
    groups: Option<&[u32]>,
    params: DbscanParams,
) -> Result<Clustering, DbscanError> {
    if let Some(g) = groups {
        if g.len() != points.len() {
            return Err(DbscanError::Groups {
                points: points.len(),
                groups: g.len(),
            });
        }
    }
    if !(params.eps_m >= 0.01 && params.eps_m <= 100_000.0) {
        return Err(DbscanError::Eps(params.eps_m));
    }
    if params.min_pts == 0 {
        return Err(DbscanError::MinPts);
    }
    if points.len() >= u32::MAX as usize {
        return Err(DbscanError::TooMany);
    }
    for (index, p) in points.iter().enumerate() {
        if !(p.lat_deg.is_finite()
            && p.lon_deg.is_finite()
            && (-90.0..=90.0).contains(&p.lat_deg)
            && (-180.0..=180.0).contains(&p.lon_deg))
        {
            return Err(DbscanError::Point {
                index,
                lat: p.lat_deg,
                lon: p.lon_deg,
            });
        }
    }
    let mut grid = Grid::build(points, params);
    grid.groups = groups.map(|g| grid.idx.iter().map(|&i| g[i as usize]).collect());
    Ok(grid.cluster())
}

/// Longitude quantum of the sort key: 2π / 2³².
const LON_Q: f64 = (1u64 << 32) as f64 / (2.0 * PI);
/// Relative band around the threshold inside which the exact haversine decides.
const BAND: f64 = 1e-6;
/// Above this |Δλ| (radians) the small-angle form is not trusted.
const SMALL_DLON: f64 = 1e-3;

/// One latitude row's slice of the sorted points.
struct Row {
    row: u32,
    start: usize,
    end: usize,
}

/// How pairs between two rows are tested.
struct Pass {
    /// Half-width of the longitude window in key quanta; `None`: the whole row.
    window: Option<i64>,
    /// cosφ·cosφ at the two rows' middles, for the small-angle test.
    cc: f64,
    /// Below this the pair is certainly within ε; above `hi` certainly not.
    lo: f64,
    hi: f64,
    /// The small-angle test is not trusted at all (near the poles).
    exact_only: bool,
}

struct Grid {
    /// (lat, lon) in radians, in sorted order.
    pts: Vec<[f64; 2]>,
    /// Longitude key of each sorted point.
    lonk: Vec<u32>,
    /// Input index of each sorted point.
    idx: Vec<u32>,
    rows: Vec<Row>,
    eps_rad: f64,
    /// sin²(ε / 2R): the haversine threshold.
    thr: f64,
    min_pts: usize,
    /// Group of each sorted point: only points of one group are neighbours.
    groups: Option<Vec<u32>>,
}

fn row_of(lat_rad: f64, eps_rad: f64) -> u32 {
    ((lat_rad + FRAC_PI_2) / eps_rad).floor().max(0.0) as u32
}

fn lon_key(lon_rad: f64) -> u32 {
    (((lon_rad + PI) * LON_Q).floor()).clamp(0.0, u32::MAX as f64) as u32
}

#[inline(always)]
fn prefetch<T>(r: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is a hint; it never faults, and `r` is a valid reference anyway.
    unsafe {
        std::arch::x86_64::_mm_prefetch(r as *const T as *const i8, std::arch::x86_64::_MM_HINT_T0)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = r;
}

fn bits(x: u32) -> u32 {
    32 - x.leading_zeros()
}

/// LSD radix sort of u64 keys on bits `lo..hi`, 11 bits a pass, all histograms in one read.
fn radix_sort_packed(keys: &mut Vec<u64>, lo: u32, hi: u32) {
    const D: u32 = 11;
    let passes = (hi - lo).div_ceil(D) as usize;
    let mut hist = vec![[0usize; 1 << D]; passes];
    for &k in keys.iter() {
        for (p, h) in hist.iter_mut().enumerate() {
            h[((k >> (lo + p as u32 * D)) & ((1 << D) - 1)) as usize] += 1;
        }
    }
    let n = keys.len();
    let mut tmp = vec![0u64; n];
    for (p, h) in hist.iter_mut().enumerate() {
        if h.contains(&n) {
            continue;
        }
        let shift = lo + p as u32 * D;
        let mut sum = 0;
        for c in h.iter_mut() {
            let v = *c;
            *c = sum;
            sum += v;
        }
        for &k in keys.iter() {
            let d = ((k >> shift) & ((1 << D) - 1)) as usize;
            tmp[h[d]] = k;
            h[d] += 1;
        }
        std::mem::swap(keys, &mut tmp);
    }
}

/// LSD radix sort of (key, payload) pairs by key, 8 bits a pass; passes whose digit is the
/// same for every key are skipped.
fn radix_sort_pairs(keys: &mut Vec<u64>, vals: &mut Vec<u32>) {
    let n = keys.len();
    let mut k2 = vec![0u64; n];
    let mut v2 = vec![0u32; n];
    for shift in (0..64).step_by(8) {
        let mut counts = [0usize; 256];
        for &k in keys.iter() {
            counts[((k >> shift) & 0xff) as usize] += 1;
        }
        if counts.contains(&n) {
            continue;
        }
        let mut pos = [0usize; 256];
        let mut sum = 0;
        for d in 0..256 {
            pos[d] = sum;
            sum += counts[d];
        }
        for i in 0..n {
            let k = keys[i];
            let d = ((k >> shift) & 0xff) as usize;
            k2[pos[d]] = k;
            v2[pos[d]] = vals[i];
            pos[d] += 1;
        }
        std::mem::swap(keys, &mut k2);
        std::mem::swap(vals, &mut v2);
    }
}

/// The haversine term a = sin²(Δφ/2) + cosφᵢcosφⱼ sin²(Δλ/2) of two points in radians; the
/// one formula both the fast path and the reference use, so they agree to the last bit.
#[inline]
pub(crate) fn hav(lat_i: f64, lon_i: f64, lat_j: f64, lon_j: f64) -> f64 {
    ((lat_j - lat_i) * 0.5).sin().powi(2)
        + lat_i.cos() * lat_j.cos() * ((lon_j - lon_i) * 0.5).sin().powi(2)
}

struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let gp = self.parent[self.parent[x as usize] as usize];
            self.parent[x as usize] = gp;
            x = gp;
        }
        x
    }
    /// Union by smaller index, so every parent pointer points to a smaller index.
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }
}

impl Grid {
    fn build(points: &[LatLon], params: DbscanParams) -> Grid {
        let n = points.len();
        let eps_rad = params.eps_m / MEAN_EARTH_RADIUS_M;
        let cell = |p: &LatLon| {
            (
                row_of(p.lat_deg.to_radians(), eps_rad),
                lon_key(p.lon_deg.to_radians()),
            )
        };
        // One pass computes every cell and the cells' extent.
        let (mut rmin, mut rmax, mut lmin, mut lmax) = (u32::MAX, 0u32, u32::MAX, 0u32);
        let mut keys: Vec<u64> = points
            .iter()
            .map(|p| {
                let (r, l) = cell(p);
                rmin = rmin.min(r);
                rmax = rmax.max(r);
                lmin = lmin.min(l);
                lmax = lmax.max(l);
                (r as u64) << 32 | l as u64
            })
            .collect();
        let (rbits, lbits) = if n == 0 {
            (0, 0)
        } else {
            (bits(rmax - rmin), bits(lmax - lmin))
        };
        // Sorted (row, lon key, input index).
        let mut rowk: Vec<u32> = Vec::with_capacity(n);
        let mut lonk: Vec<u32> = Vec::with_capacity(n);
        let mut idx: Vec<u32> = Vec::with_capacity(n);
        if rbits + lbits <= 32 {
            // Compact data (any one plant): the offset cell and the index pack into one u64,
            // and only the cell bits need sorting.
            for (i, k) in keys.iter_mut().enumerate() {
                let (r, l) = ((*k >> 32) as u32, *k as u32);
                *k = ((((r - rmin) as u64) << lbits | (l - lmin) as u64) << 32) | i as u64;
            }
            if rbits + lbits > 0 {
                radix_sort_packed(&mut keys, 32, 32 + rbits + lbits);
            }
            let lmask = (1u64 << lbits) - 1;
            for k in keys {
                let c = k >> 32;
                rowk.push(rmin + (c >> lbits) as u32);
                lonk.push(lmin + (c & lmask) as u32);
                idx.push(k as u32);
            }
        } else {
            let mut vals: Vec<u32> = (0..n as u32).collect();
            radix_sort_pairs(&mut keys, &mut vals);
            for k in keys {
                rowk.push((k >> 32) as u32);
                lonk.push(k as u32);
            }
            idx = vals;
        }
        // A random gather from the input: prefetching a few points ahead hides most of the
        // memory latency.
        const AHEAD: usize = 16;
        let mut pts: Vec<[f64; 2]> = Vec::with_capacity(n);
        for k in 0..n {
            if let Some(&ahead) = idx.get(k + AHEAD) {
                prefetch(&points[ahead as usize]);
            }
            let p = points[idx[k] as usize];
            pts.push([p.lat_deg.to_radians(), p.lon_deg.to_radians()]);
        }
        let mut rows = Vec::new();
        let mut s = 0usize;
        while s < n {
            let r = rowk[s];
            let mut e = s + 1;
            while e < n && rowk[e] == r {
                e += 1;
            }
            rows.push(Row {
                row: r,
                start: s,
                end: e,
            });
            s = e;
        }
        Grid {
            pts,
            lonk,
            idx,
            rows,
            eps_rad,
            thr: (eps_rad * 0.5).sin().powi(2),
            min_pts: params.min_pts,
            groups: None,
        }
    }

    /// The test settings for pairs between rows `r0` and `r1` (equal or adjacent).
    fn pass(&self, r0: u32, r1: u32) -> Pass {
        let edge = |r: f64| r * self.eps_rad - FRAC_PI_2;
        let (lo, hi) = (edge(r0 as f64), edge(r1 as f64 + 1.0));
        let poleward = lo.abs().max(hi.abs()).min(FRAC_PI_2);
        let c = poleward.cos();
        // sin(Δλ/2) ≤ sin(ε/2)/cosφ bounds Δλ for any pair within ε at latitudes ≤ φ.
        let s = (self.eps_rad * 0.5).sin() / c;
        let window = if s.is_nan() || s >= 0.7 {
            None
        } else {
            let dlon = 2.0 * s.asin() * (1.0 + 1e-9);
            Some((dlon * LON_Q).ceil() as i64 + 2)
        };
        let mid = |r: u32| edge(r as f64 + 0.5).cos();
        // Using the rows' middle latitudes instead of each point's errs by at most
        // tanφ·ε relative; the band covers it.
        let band = BAND + 2.0 * poleward.tan() * self.eps_rad;
        Pass {
            window,
            cc: mid(r0) * mid(r1),
            lo: self.thr * (1.0 - band),
            hi: self.thr * (1.0 + band),
            exact_only: band.is_nan() || band >= 1e-3,
        }
    }

    /// Exact haversine test: sin²(Δφ/2) + cosφᵢcosφⱼ sin²(Δλ/2) ≤ sin²(ε/2).
    fn exact(&self, i: usize, j: usize) -> (bool, f64) {
        let ([li, gi], [lj, gj]) = (self.pts[i], self.pts[j]);
        let a = hav(li, gi, lj, gj);
        (a <= self.thr, a)
    }

    #[inline]
    fn within(&self, i: usize, j: usize, pass: &Pass) -> bool {
        if let Some(g) = &self.groups {
            if g[i] != g[j] {
                return false;
            }
        }
        let ([li, gi], [lj, gj]) = (self.pts[i], self.pts[j]);
        let dp = lj - li;
        let a_lat = dp * dp * 0.25;
        if a_lat > pass.hi {
            return false;
        }
        let mut dl = gj - gi;
        if dl > PI {
            dl -= 2.0 * PI;
        } else if dl < -PI {
            dl += 2.0 * PI;
        }
        if pass.exact_only || dl.abs() > SMALL_DLON {
            return self.exact(i, j).0;
        }
        let a = a_lat + pass.cc * dl * dl * 0.25;
        if a < pass.lo {
            true
        } else if a > pass.hi {
            false
        } else {
            self.exact(i, j).0
        }
    }

    /// Calls `f(i, j)` once for every unordered pair of sorted positions within ε.
    fn for_each_pair(&self, mut f: impl FnMut(usize, usize)) {
        const TURN: i64 = 1i64 << 32;
        let key = |j: usize| self.lonk[j] as i64;
        for (ri, row) in self.rows.iter().enumerate() {
            let (s, e) = (row.start, row.end);
            // Same row.
            let pass = self.pass(row.row, row.row);
            match pass.window {
                None => {
                    for i in s..e {
                        for j in (i + 1)..e {
                            if self.within(i, j, &pass) {
                                f(i, j);
                            }
                        }
                    }
                }
                Some(w) => {
                    for i in s..e {
                        let hi = key(i) + w;
                        let mut j = i + 1;
                        while j < e && key(j) <= hi {
                            if self.within(i, j, &pass) {
                                f(i, j);
                            }
                            j += 1;
                        }
                        if hi >= TURN {
                            // Wrap past +180° to the start of the row.
                            let mut j = s;
                            while j < i && key(j) <= hi - TURN {
                                if self.within(i, j, &pass) {
                                    f(i, j);
                                }
                                j += 1;
                            }
                        }
                    }
                }
            }
            // The next row, when it is adjacent.
            let Some(next) = self.rows.get(ri + 1) else {
                continue;
            };
            if next.row != row.row + 1 {
                continue;
            }
            let (ns, ne) = (next.start, next.end);
            let pass = self.pass(row.row, next.row);
            match pass.window {
                None => {
                    for i in s..e {
                        for j in ns..ne {
                            if self.within(i, j, &pass) {
                                f(i, j);
                            }
                        }
                    }
                }
                Some(w) => {
                    let mut lo = ns;
                    for i in s..e {
                        let ki = key(i);
                        while lo < ne && key(lo) < ki - w {
                            lo += 1;
                        }
                        let mut j = lo;
                        while j < ne && key(j) <= ki + w {
                            if self.within(i, j, &pass) {
                                f(i, j);
                            }
                            j += 1;
                        }
                        if ki - w < 0 {
                            // Wrap below −180°: the end of the next row.
                            let from = ki - w + TURN;
                            let mut j = ne;
                            while j > ns && key(j - 1) >= from {
                                j -= 1;
                                if key(j) > ki + w && self.within(i, j, &pass) {
                                    f(i, j);
                                }
                            }
                        }
                        if ki + w >= TURN {
                            // Wrap above +180°: the start of the next row.
                            let to = ki + w - TURN;
                            let mut j = ns;
                            while j < ne && key(j) <= to && key(j) < ki - w {
                                if self.within(i, j, &pass) {
                                    f(i, j);
                                }
                                j += 1;
                            }
                        }
                    }
                }
            }
        }
    }

    fn cluster(self) -> Clustering {
        let n = self.idx.len();
        let mut uf = UnionFind {
            parent: (0..n as u32).collect(),
        };
        let mut kinds = vec![PointKind::Noise; n];
        // Border point → the sorted position of its chosen core neighbour.
        let mut border_core: Vec<u32> = Vec::new();
        if self.min_pts <= 2 {
            // With min_pts ≤ 2 every point with a neighbour is core: one pass suffices.
            let core = if self.min_pts == 1 {
                PointKind::Core
            } else {
                PointKind::Noise
            };
            kinds.iter_mut().for_each(|k| *k = core);
            self.for_each_pair(|i, j| {
                kinds[i] = PointKind::Core;
                kinds[j] = PointKind::Core;
                uf.union(i as u32, j as u32);
            });
        } else {
            let mut count = vec![1u32; n];
            self.for_each_pair(|i, j| {
                count[i] += 1;
                count[j] += 1;
            });
            let min = self.min_pts as u32;
            for (k, &c) in kinds.iter_mut().zip(&count) {
                if c >= min {
                    *k = PointKind::Core;
                }
            }
            drop(count);
            border_core = vec![u32::MAX; n];
            self.for_each_pair(|i, j| {
                let (ci, cj) = (kinds[i] == PointKind::Core, kinds[j] == PointKind::Core);
                if ci && cj {
                    uf.union(i as u32, j as u32);
                } else if ci != cj {
                    let (b, c) = if ci { (j, i) } else { (i, j) };
                    let cur = border_core[b];
                    if cur == u32::MAX || self.closer(b, c, cur as usize) {
                        border_core[b] = c as u32;
                    }
                }
            });
        }
        // Label in sorted order. Parents point to smaller positions, so one ascending pass
        // compresses every path; a second overwrites each parent[p] with p's label, which the
        // later members of its cluster read (their root always comes earlier).
        for p in 0..n {
            let q = uf.parent[p] as usize;
            uf.parent[p] = uf.parent[q];
        }
        let lab = &mut uf.parent;
        let mut labels = vec![0u32; n];
        let mut out_kinds = vec![PointKind::Noise; n];
        let mut deferred = Vec::new();
        let mut next = 0u32;
        for p in 0..n {
            let mut kind = kinds[p];
            let core = border_core.get(p).copied().unwrap_or(u32::MAX);
            let label = if kind == PointKind::Noise && core != u32::MAX {
                kind = PointKind::Border;
                let c = core as usize;
                if c < p {
                    Some(lab[c])
                } else {
                    // Not yet overwritten: lab[c] is still c's root.
                    let r = lab[c] as usize;
                    (r < p).then(|| lab[r])
                }
            } else {
                let r = lab[p] as usize;
                if r == p {
                    next += 1;
                    Some(next - 1)
                } else {
                    Some(lab[r])
                }
            };
            let orig = self.idx[p] as usize;
            match label {
                Some(l) => {
                    lab[p] = l;
                    labels[orig] = l;
                }
                // A border point whose cluster's root comes later: named after the pass.
                None => deferred.push(p),
            }
            out_kinds[orig] = kind;
        }
        for p in deferred {
            labels[self.idx[p] as usize] = lab[border_core[p] as usize];
        }
        Clustering {
            labels,
            kinds: out_kinds,
            n_clusters: next as usize,
        }
    }

    /// Whether core `c` is a better anchor for border point `b` than core `cur`: nearer,
    /// or as near with smaller (lat, lon).
    fn closer(&self, b: usize, c: usize, cur: usize) -> bool {
        let (_, dc) = self.exact(b, c);
        let (_, dk) = self.exact(b, cur);
        if dc != dk {
            return dc < dk;
        }
        self.pts[c] < self.pts[cur]
    }
}

/// The O(n²) reference: the same semantics by brute force, for tests and cross-checks.
pub fn dbscan_bruteforce(points: &[LatLon], params: DbscanParams) -> Clustering {
    dbscan_bruteforce_grouped(points, None, params)
}

/// The O(n²) reference of [`dbscan_haversine_grouped`].
pub fn dbscan_bruteforce_grouped(
    points: &[LatLon],
    groups: Option<&[u32]>,
    params: DbscanParams,
) -> Clustering {
    let n = points.len();
    let same = |i: usize, j: usize| groups.is_none_or(|g| g[i] == g[j]);
    let thr = (params.eps_m / MEAN_EARTH_RADIUS_M * 0.5).sin().powi(2);
    let rad: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p.lat_deg.to_radians(), p.lon_deg.to_radians()))
        .collect();
    let a = |i: usize, j: usize| hav(rad[i].0, rad[i].1, rad[j].0, rad[j].1);
    let nb: Vec<Vec<usize>> = (0..n)
        .map(|i| (0..n).filter(|&j| a(i, j) <= thr && same(i, j)).collect())
        .collect();
    let core: Vec<bool> = nb.iter().map(|v| v.len() >= params.min_pts).collect();
    let mut uf = UnionFind {
        parent: (0..n as u32).collect(),
    };
    for i in 0..n {
        if core[i] {
            for &j in &nb[i] {
                if core[j] {
                    uf.union(i as u32, j as u32);
                }
            }
        }
    }
    let mut kinds = vec![PointKind::Noise; n];
    let mut anchor: Vec<usize> = (0..n).collect();
    for i in 0..n {
        if core[i] {
            kinds[i] = PointKind::Core;
            continue;
        }
        let best = nb[i].iter().copied().filter(|&j| core[j]).min_by(|&x, &y| {
            a(i, x)
                .partial_cmp(&a(i, y))
                .unwrap()
                .then(rad[x].partial_cmp(&rad[y]).unwrap())
        });
        if let Some(c) = best {
            kinds[i] = PointKind::Border;
            anchor[i] = c;
        }
    }
    let mut names = std::collections::HashMap::new();
    let mut labels = vec![0u32; n];
    for i in 0..n {
        let root = uf.find(anchor[i] as u32);
        let next = names.len() as u32;
        labels[i] = *names.entry(root).or_insert(next);
    }
    Clustering {
        labels,
        kinds,
        n_clusters: names.len(),
    }
}

/// Whether two labelings describe the same partition (equal up to renaming).
pub fn same_partition(a: &[u32], b: &[u32]) -> bool {
    use std::collections::HashMap;
    if a.len() != b.len() {
        return false;
    }
    let (mut ab, mut ba) = (HashMap::new(), HashMap::new());
    a.iter()
        .zip(b)
        .all(|(x, y)| *ab.entry(*x).or_insert(*y) == *y && *ba.entry(*y).or_insert(*x) == *x)
}
