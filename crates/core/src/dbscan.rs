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
//! Points are bucketed in latitude rows one ε high and radix-sorted by (row, longitude), so
//! every neighbour of a point lies in its own row or the next, inside a longitude window
//! that a two-pointer sweep walks in order. A candidate pair is first tested with the
//! small-angle form of the haversine (`Δφ²/4 + cosφᵢcosφⱼ·Δλ²/4` against `sin²(ε/2R)`); only
//! pairs within a relative 10⁻⁶ of the threshold, or with a large Δλ (near the poles), are
//! decided by the exact haversine. The window width follows the row's poleward edge, and wraps
//! across the antimeridian, so the poles and ±180° need no special data.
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
    Ok(Grid::build(points, params).cluster())
}

/// Longitude quantum of the sort key: 2π / 2³².
const LON_Q: f64 = (1u64 << 32) as f64 / (2.0 * PI);
/// Relative band around the threshold inside which the exact haversine decides.
const BAND: f64 = 1e-6;
/// Above this |Δλ| (radians) the small-angle form is not trusted.
const SMALL_DLON: f64 = 1e-3;

struct Grid {
    /// (row << 32 | lon quantum), sorted.
    keys: Vec<u64>,
    /// Input index of each sorted point.
    idx: Vec<u32>,
    lat: Vec<f64>,
    lon: Vec<f64>,
    cos: Vec<f32>,
    /// Distinct rows: (row, start, end) into the sorted arrays.
    rows: Vec<(u32, u32, u32)>,
    eps_rad: f64,
    /// sin²(ε / 2R): the haversine threshold.
    thr: f64,
    min_pts: usize,
}

fn row_of(lat_rad: f64, eps_rad: f64) -> u32 {
    ((lat_rad + FRAC_PI_2) / eps_rad).floor().max(0.0) as u32
}

fn lon_key(lon_rad: f64) -> u32 {
    (((lon_rad + PI) * LON_Q).floor()).clamp(0.0, u32::MAX as f64) as u32
}

/// LSD radix sort of (key, payload) pairs by key, 8 bits a pass; passes whose digit is the
/// same for every key are skipped (plants span few rows and a narrow longitude band).
fn radix_sort(keys: &mut Vec<u64>, vals: &mut Vec<u32>) {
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
fn hav(lat_i: f64, lon_i: f64, lat_j: f64, lon_j: f64) -> f64 {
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
        let mut keys = Vec::with_capacity(n);
        let mut idx = Vec::with_capacity(n);
        for (i, p) in points.iter().enumerate() {
            let row = row_of(p.lat_deg.to_radians(), eps_rad) as u64;
            keys.push(row << 32 | lon_key(p.lon_deg.to_radians()) as u64);
            idx.push(i as u32);
        }
        radix_sort(&mut keys, &mut idx);
        let mut lat = Vec::with_capacity(n);
        let mut lon = Vec::with_capacity(n);
        let mut cos = Vec::with_capacity(n);
        for &i in &idx {
            let p = points[i as usize];
            let phi = p.lat_deg.to_radians();
            lat.push(phi);
            lon.push(p.lon_deg.to_radians());
            cos.push(phi.cos() as f32);
        }
        let mut rows = Vec::new();
        let mut s = 0usize;
        while s < n {
            let r = (keys[s] >> 32) as u32;
            let mut e = s + 1;
            while e < n && (keys[e] >> 32) as u32 == r {
                e += 1;
            }
            rows.push((r, s as u32, e as u32));
            s = e;
        }
        Grid {
            keys,
            idx,
            lat,
            lon,
            cos,
            rows,
            eps_rad,
            thr: (eps_rad * 0.5).sin().powi(2),
            min_pts: params.min_pts,
        }
    }

    /// Half-width of the longitude window, in key quanta, for rows `r0..=r1`; `None` when
    /// the window covers the whole circle (rows touching a pole).
    fn window(&self, r0: u32, r1: u32) -> Option<i64> {
        let lo = r0 as f64 * self.eps_rad - FRAC_PI_2;
        let hi = (r1 as f64 + 1.0) * self.eps_rad - FRAC_PI_2;
        let poleward = lo.abs().max(hi.abs()).min(FRAC_PI_2);
        let c = poleward.cos();
        // sin(Δλ/2) ≤ sin(ε/2)/cosφ bounds Δλ for any pair within ε at latitudes ≤ φ.
        let s = (self.eps_rad * 0.5).sin() / c;
        if s.is_nan() || s >= 0.7 {
            return None;
        }
        let dlon = 2.0 * s.asin() * (1.0 + 1e-9);
        Some((dlon * LON_Q).ceil() as i64 + 2)
    }

    /// Exact haversine test: sin²(Δφ/2) + cosφᵢcosφⱼ sin²(Δλ/2) ≤ sin²(ε/2).
    fn exact(&self, i: usize, j: usize) -> (bool, f64) {
        let a = hav(self.lat[i], self.lon[i], self.lat[j], self.lon[j]);
        (a <= self.thr, a)
    }

    #[inline]
    fn within(&self, i: usize, j: usize) -> bool {
        let dp = self.lat[j] - self.lat[i];
        let a_lat = dp * dp * 0.25;
        if a_lat > self.thr * (1.0 + BAND) {
            return false;
        }
        let mut dl = self.lon[j] - self.lon[i];
        if dl > PI {
            dl -= 2.0 * PI;
        } else if dl < -PI {
            dl += 2.0 * PI;
        }
        if dl.abs() > SMALL_DLON {
            return self.exact(i, j).0;
        }
        let a = a_lat + (self.cos[i] as f64) * (self.cos[j] as f64) * dl * dl * 0.25;
        if a < self.thr * (1.0 - BAND) {
            true
        } else if a > self.thr * (1.0 + BAND) {
            false
        } else {
            self.exact(i, j).0
        }
    }

    /// Calls `f(i, j)` once for every unordered pair of sorted positions within ε.
    fn for_each_pair(&self, mut f: impl FnMut(usize, usize)) {
        const TURN: i64 = 1i64 << 32;
        for (ri, &(row, s, e)) in self.rows.iter().enumerate() {
            let (s, e) = (s as usize, e as usize);
            // Same row.
            match self.window(row, row) {
                None => {
                    for i in s..e {
                        for j in (i + 1)..e {
                            if self.within(i, j) {
                                f(i, j);
                            }
                        }
                    }
                }
                Some(w) => {
                    for i in s..e {
                        let ki = (self.keys[i] & 0xffff_ffff) as i64;
                        let hi = ki + w;
                        let mut j = i + 1;
                        while j < e && ((self.keys[j] & 0xffff_ffff) as i64) <= hi {
                            if self.within(i, j) {
                                f(i, j);
                            }
                            j += 1;
                        }
                        if hi >= TURN {
                            // Wrap past +180° to the start of the row.
                            let mut j = s;
                            while j < i && ((self.keys[j] & 0xffff_ffff) as i64) <= hi - TURN {
                                if self.within(i, j) {
                                    f(i, j);
                                }
                                j += 1;
                            }
                        }
                    }
                }
            }
            // The next row, when it is adjacent.
            let Some(&(nrow, ns, ne)) = self.rows.get(ri + 1) else {
                continue;
            };
            if nrow != row + 1 {
                continue;
            }
            let (ns, ne) = (ns as usize, ne as usize);
            match self.window(row, nrow) {
                None => {
                    for i in s..e {
                        for j in ns..ne {
                            if self.within(i, j) {
                                f(i, j);
                            }
                        }
                    }
                }
                Some(w) => {
                    let key = |j: usize| (self.keys[j] & 0xffff_ffff) as i64;
                    let mut lo = ns;
                    for i in s..e {
                        let ki = key(i);
                        while lo < ne && key(lo) < ki - w {
                            lo += 1;
                        }
                        let mut j = lo;
                        while j < ne && key(j) <= ki + w {
                            if self.within(i, j) {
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
                                if key(j) > ki + w && self.within(i, j) {
                                    f(i, j);
                                }
                            }
                        }
                        if ki + w >= TURN {
                            // Wrap above +180°: the start of the next row.
                            let to = ki + w - TURN;
                            let mut j = ns;
                            while j < ne && key(j) <= to && key(j) < ki - w {
                                if self.within(i, j) {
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
        let n = self.keys.len();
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
        // Label in sorted order: parents point to smaller positions, so one ascending pass
        // compresses every path and a second names every root before its members.
        for p in 0..n {
            let q = uf.parent[p] as usize;
            uf.parent[p] = uf.parent[q];
        }
        let mut labels = vec![0u32; n];
        let mut out_kinds = vec![PointKind::Noise; n];
        let mut next = 0u32;
        for p in 0..n {
            let target = if kinds[p] == PointKind::Noise && !border_core.is_empty() {
                let c = border_core[p];
                if c != u32::MAX {
                    kinds[p] = PointKind::Border;
                    // Roots of core points are final after the compression pass.
                    uf.parent[c as usize] as usize
                } else {
                    p
                }
            } else {
                uf.parent[p] as usize
            };
            let orig = self.idx[p] as usize;
            if target == p {
                labels[orig] = next;
                next += 1;
            } else if target < p {
                labels[orig] = labels[self.idx[target] as usize];
            } else {
                // A border point whose core's root comes later: named when that root is.
                labels[orig] = u32::MAX;
            }
            out_kinds[orig] = kinds[p];
        }
        // Second pass for the (rare) border points sorted before their cluster's root.
        if !border_core.is_empty() {
            for (p, &core) in border_core.iter().enumerate() {
                let orig = self.idx[p] as usize;
                if labels[orig] == u32::MAX {
                    let root = uf.parent[core as usize] as usize;
                    labels[orig] = labels[self.idx[root] as usize];
                }
            }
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
        (self.lat[c], self.lon[c]) < (self.lat[cur], self.lon[cur])
    }
}

/// The O(n²) reference: the same semantics by brute force, for tests and cross-checks.
pub fn dbscan_bruteforce(points: &[LatLon], params: DbscanParams) -> Clustering {
    let n = points.len();
    let thr = (params.eps_m / MEAN_EARTH_RADIUS_M * 0.5).sin().powi(2);
    let rad: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p.lat_deg.to_radians(), p.lon_deg.to_radians()))
        .collect();
    let a = |i: usize, j: usize| hav(rad[i].0, rad[i].1, rad[j].0, rad[j].1);
    let nb: Vec<Vec<usize>> = (0..n)
        .map(|i| (0..n).filter(|&j| a(i, j) <= thr).collect())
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
