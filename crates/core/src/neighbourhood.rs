//! The part of a site's history a new report can touch, found from the store.
//!
//! Incremental DBSCAN ([`crate::fleet`]) changes only the ε-connected components of the
//! sightings a report lands on: core points, border anchors, merges, the statistical split
//! and saturation are all decided inside one component (a saturation cell is ε/2 across, so
//! it lies in one component too). A replica therefore does not need a site's whole history
//! in memory: it holds a *working set* of whole components (closed under ε-links, whatever
//! the modules), and before a report goes in it loads, from the store, the components the
//! report's sightings reach that it does not hold yet, replayed in the site's consolidation
//! order. The outcome is the one the whole history gives (property-tested in
//! `tests/core/fleet.rs`), and the working set may be dropped at any time.
//!
//! [`ClosureSearch`] is the pure half of that load: it asks for the ground to read
//! ([`Probe`]s, a cell at a time, never the same cell twice) and takes what the store
//! returned, until no sighting within ε of what it reached is left unread. It lives as long
//! as the working set: a cell once read is not read again (what the store held there then
//! is either held now or remembered as not reached, and whatever came later was inserted
//! into the working set itself), so a report on ground the set covers costs no read. The
//! store's half is a radius query (PostGIS `ST_DWithin` on its GiST index; SQLite a
//! latitude range on its index, [`Probe::boxes`]).

use crate::dbscan::hav;
use crate::geodesy::{LatLon, MEAN_EARTH_RADIUS_M};
use std::collections::{HashMap, HashSet};

/// A disc of ground to read: every stored sighting within `radius_m` of `at` (great-circle
/// distance on the mean sphere). The store may return more; never less.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Probe {
    /// Centre.
    pub at: LatLon,
    /// Radius, metres (it already carries the margin for the store's own sphere).
    pub radius_m: f64,
}

/// A latitude/longitude box, degrees: `[min_lat, min_lon, max_lat, max_lon]`.
pub type LatLonBox = [f64; 4];

impl Probe {
    /// Boxes (one, or two across the antimeridian) that hold the probe's disc: for a store
    /// that can only range over latitude and longitude. Near a pole the box takes every
    /// longitude.
    pub fn boxes(&self) -> Vec<LatLonBox> {
        let d = self.radius_m / MEAN_EARTH_RADIUS_M;
        let dlat = d.to_degrees();
        let (lat0, lat1) = (self.at.lat_deg - dlat, self.at.lat_deg + dlat);
        let (lo_lat, hi_lat) = (lat0.max(-90.0), lat1.min(90.0));
        let cos = self.at.lat_deg.to_radians().cos();
        // The widest longitude a spherical cap of angular radius d reaches from its centre.
        let ratio = d.sin() / cos;
        if lat0 <= -90.0 || lat1 >= 90.0 || ratio.is_nan() || ratio >= 1.0 {
            return vec![[lo_lat, -180.0, hi_lat, 180.0]];
        }
        let dlon = ratio.asin().to_degrees() * 1.000_001 + 1e-12;
        let (lon0, lon1) = (self.at.lon_deg - dlon, self.at.lon_deg + dlon);
        if lon0 < -180.0 {
            vec![
                [lo_lat, -180.0, hi_lat, lon1],
                [lo_lat, lon0 + 360.0, hi_lat, 180.0],
            ]
        } else if lon1 > 180.0 {
            vec![
                [lo_lat, lon0, hi_lat, 180.0],
                [lo_lat, -180.0, hi_lat, lon1 - 360.0],
            ]
        } else {
            vec![[lo_lat, lon0, hi_lat, lon1]]
        }
    }

    /// The tiles ([`tile_key`], sorted, each once) that hold every probe's boxes, so that
    /// a store returns at least the probes' discs; `None` when they would be more than
    /// `max` (a probe near a pole, a huge group): the caller asks disc by disc instead.
    /// Holding is exact whatever the store's rounding: `tile_key` is monotonic in each
    /// coordinate, so a point inside a box has its tile inside the box's range.
    pub fn tiles(probes: &[Probe], max: usize) -> Option<Vec<i64>> {
        let mut out = Vec::new();
        for probe in probes {
            for b in probe.boxes() {
                let idx = |deg: f64| (deg * TILES_PER_DEGREE).floor() as i64;
                let (lat0, lat1, lon0, lon1) = (idx(b[0]), idx(b[2]), idx(b[1]), idx(b[3]));
                let n = (lat1 - lat0 + 1).saturating_mul(lon1 - lon0 + 1) as usize;
                if out.len().saturating_add(n) > max.saturating_mul(2) {
                    return None;
                }
                for lat in lat0..=lat1 {
                    out.extend((lon0..=lon1).map(|lon| key_of_tile(lat, lon)));
                }
            }
            if out.len() > max {
                out.sort_unstable();
                out.dedup();
                if out.len() > max {
                    return None;
                }
            }
        }
        out.sort_unstable();
        out.dedup();
        Some(out)
    }

    /// Whether `p` lies in one of [`Probe::boxes`].
    pub fn boxes_hold(boxes: &[LatLonBox], p: LatLon) -> bool {
        boxes.iter().any(|b| {
            p.lat_deg >= b[0] && p.lat_deg <= b[2] && p.lon_deg >= b[1] && p.lon_deg <= b[3]
        })
    }
}

/// Tiles of the store's coarse grid per degree of latitude and per degree of longitude
/// (1e-4°: about 11 m north–south, 7 m east–west at 49°). A store may key its sightings
/// by [`tile_key`] and answer probes by [`Probe::tiles`]: one index lookup for a whole
/// report instead of a spatial scan per probe.
pub const TILES_PER_DEGREE: f64 = 10_000.0;

/// Tiles asked for in one read at most; beyond, a store reads probe by probe.
pub const MAX_TILES_PER_READ: usize = 200_000;

/// The tile of `p` in the store's coarse grid, `floor(lat · 10⁴) · 4·10⁶ +
/// floor(lon · 10⁴) + 1.8·10⁶`: the formula of the PostGIS store's generated
/// `observations.tile` column (migration 0019), in the same IEEE double arithmetic.
pub fn tile_key(p: LatLon) -> i64 {
    key_of_tile(
        (p.lat_deg * TILES_PER_DEGREE).floor() as i64,
        (p.lon_deg * TILES_PER_DEGREE).floor() as i64,
    )
}

fn key_of_tile(lat_idx: i64, lon_idx: i64) -> i64 {
    lat_idx * 4_000_000 + lon_idx + 1_800_000
}

/// The grid cell of `p` ([lat, lon] radians), as the fleet index keys its cells.
fn cell(p: [f64; 2], cell_m: f64) -> (i64, i64, i64) {
    crate::fleet::unit_vector_cell(p, cell_m)
}

/// A cell of the search's grid.
type Cell = (i64, i64, i64);

fn radians(p: LatLon) -> [f64; 2] {
    [p.lat_deg.to_radians(), p.lon_deg.to_radians()]
}

/// Cells waiting beyond which [`ClosureSearch::probes`] groups them.
pub const GROUP_ABOVE: usize = 32;
/// Cells per side of a probe group.
pub const GROUP_CELLS: i64 = 8;

/// A breadth-first search, over ε-links, of the stored sightings the reports of a working
/// set reach (see the module header). Ids are the store's (a site's observation sequence
/// numbers).
#[derive(Debug, Clone)]
pub struct ClosureSearch {
    /// sin²(ε / 2R): the fleet index's own ε test.
    thr: f64,
    cell_m: f64,
    radius_m: f64,
    /// Seeds and sightings found (everything the working set holds): the points whose
    /// neighbours must all be read.
    reached: HashMap<Cell, Vec<[f64; 2]>>,
    /// Cells probed already, and cells waiting to be.
    probed: HashSet<Cell>,
    pending: Vec<(Cell, LatLon)>,
    /// Everything the store returned that is not reached (yet), by cell.
    unlinked: HashMap<Cell, Vec<(i64, [f64; 2])>>,
    seen: HashSet<i64>,
    found: Vec<i64>,
    /// Tiles read already ([`ClosureSearch::unread_tiles`]).
    tiles_read: HashSet<i64>,
}

impl ClosureSearch {
    /// A search at the site's ε that has reached nothing yet.
    pub fn new(eps_m: f64) -> Self {
        let eps_rad = eps_m / MEAN_EARTH_RADIUS_M;
        let chord = 2.0 * MEAN_EARTH_RADIUS_M * (eps_rad * 0.5).sin();
        let cell_m = chord * 1.001;
        ClosureSearch {
            thr: (eps_rad * 0.5).sin().powi(2),
            cell_m,
            // Any point of a cell is within √3 cells of the probe's centre (itself a point
            // of the cell), and its ε-neighbours within ε more; 1 % and 5 cm of margin for
            // the store's sphere and rounding.
            radius_m: (eps_m + 3f64.sqrt() * cell_m) * 1.01 + 0.05,
            reached: HashMap::new(),
            probed: HashSet::new(),
            pending: Vec::new(),
            unlinked: HashMap::new(),
            seen: HashSet::new(),
            found: Vec::new(),
            tiles_read: HashSet::new(),
        }
    }

    /// Reaches these points (a new report's sightings, about to be inserted): sightings
    /// read earlier within ε of them are found at once, and their cells are to be read.
    pub fn reach_from(&mut self, seeds: impl IntoIterator<Item = LatLon>) {
        self.expand(seeds.into_iter().map(|p| (None, p)).collect());
    }

    fn reach(&mut self, p: LatLon) {
        let q = radians(p);
        let c = cell(q, self.cell_m);
        self.reached.entry(c).or_default().push(q);
        if self.probed.insert(c) {
            self.pending.push((c, p));
        }
    }

    /// Whether `q` is within ε of a reached point.
    fn linked(&self, q: [f64; 2]) -> bool {
        let (x, y, z) = cell(q, self.cell_m);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = self.reached.get(&(x + dx, y + dy, z + dz)) {
                        if v.iter().any(|p| hav(q[0], q[1], p[0], p[1]) <= self.thr) {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }

    /// The ground still to read; empty when the search is done. Each cell is asked for once:
    /// one disc per cell, or, when many cells wait (a big report on ground not read yet),
    /// one disc per group of [`GROUP_CELLS`]³ cells holding every waiting cell's disc, so
    /// that a 10,000-sighting flight costs hundreds of index scans, not thousands.
    pub fn probes(&mut self) -> Vec<Probe> {
        if self.pending.len() <= GROUP_ABOVE {
            return self
                .pending
                .drain(..)
                .map(|(_, at)| Probe {
                    at,
                    radius_m: self.radius_m,
                })
                .collect();
        }
        let mut groups: HashMap<Cell, (LatLon, f64)> = HashMap::new();
        let k = GROUP_CELLS;
        for (c, at) in self.pending.drain(..) {
            let g = (c.0.div_euclid(k), c.1.div_euclid(k), c.2.div_euclid(k));
            let e = groups.entry(g).or_insert((at, 0.0));
            // The group's disc holds this cell's: its centre's distance to the cell's point
            // plus the cell's own radius.
            e.1 = e.1.max(crate::geodesy::haversine_m(e.0, at));
        }
        let mut out: Vec<Probe> = groups
            .into_values()
            .map(|(at, spread)| Probe {
                at,
                radius_m: (spread + self.radius_m) * 1.001 + 0.01,
            })
            .collect();
        out.sort_by(|a, b| {
            (a.at.lat_deg, a.at.lon_deg)
                .partial_cmp(&(b.at.lat_deg, b.at.lon_deg))
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        out
    }

    /// The tiles ([`Probe::tiles`]) that hold `probes`' discs and were not read before in
    /// this search, now marked read; `None` when they would be more than `max` (the store
    /// reads the discs instead). A tile once read need not be read again, as a cell: what
    /// it held then is either held by the caller or remembered here as not reached, and
    /// whatever came later went into the working set itself.
    pub fn unread_tiles(&mut self, probes: &[Probe], max: usize) -> Option<Vec<i64>> {
        let mut tiles = Probe::tiles(probes, max)?;
        tiles.retain(|t| self.tiles_read.insert(*t));
        Some(tiles)
    }

    /// Takes what the store returned for the last [`ClosureSearch::probes`]: `(id, where)`
    /// of stored sightings (more than asked for is fine, and repeats are ignored). Sightings
    /// the caller already holds must not be offered: their components are held whole.
    pub fn offer(&mut self, rows: impl IntoIterator<Item = (i64, LatLon)>) {
        let mut queue: Vec<(Option<i64>, LatLon)> = Vec::new();
        for (id, p) in rows {
            if !self.seen.insert(id) {
                continue;
            }
            let q = radians(p);
            if self.linked(q) {
                queue.push((Some(id), p));
            } else {
                self.unlinked
                    .entry(cell(q, self.cell_m))
                    .or_default()
                    .push((id, q));
            }
        }
        self.expand(queue);
    }

    /// Reaches each queued point (a stored sighting found, or a seed) and, in turn, every
    /// sighting read earlier that is within ε of it.
    fn expand(&mut self, mut queue: Vec<(Option<i64>, LatLon)>) {
        while let Some((id, p)) = queue.pop() {
            if let Some(id) = id {
                self.found.push(id);
            }
            self.reach(p);
            let q = radians(p);
            let (x, y, z) = cell(q, self.cell_m);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let k = (x + dx, y + dy, z + dz);
                        let Some(v) = self.unlinked.get_mut(&k) else {
                            continue;
                        };
                        let thr = self.thr;
                        let mut i = 0;
                        while i < v.len() {
                            let (oid, o) = v[i];
                            if hav(q[0], q[1], o[0], o[1]) <= thr {
                                v.swap_remove(i);
                                queue.push((
                                    Some(oid),
                                    LatLon::new(o[0].to_degrees(), o[1].to_degrees()),
                                ));
                            } else {
                                i += 1;
                            }
                        }
                        if v.is_empty() {
                            self.unlinked.remove(&k);
                        }
                    }
                }
            }
        }
    }

    /// The stored sightings found since the last call (ids, unordered), for the caller to
    /// read and replay: once [`ClosureSearch::probes`] is empty, every stored sighting
    /// ε-connected to a seed through sightings the caller did not hold.
    pub fn take_found(&mut self) -> Vec<i64> {
        std::mem::take(&mut self.found)
    }

    /// An estimate of the heap it uses, bytes.
    pub fn heap_bytes(&self) -> usize {
        let points: usize = self.reached.values().map(|v| v.len() * 16 + 48).sum();
        let unlinked: usize = self.unlinked.values().map(|v| v.len() * 24 + 48).sum();
        points
            + unlinked
            + self.probed.capacity() * 25
            + self.seen.capacity() * 9
            + self.found.capacity() * 8
            + self.tiles_read.capacity() * 9
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::{destination, haversine_m};

    #[test]
    fn boxes_hold_the_disc_across_the_antimeridian_and_near_the_poles() {
        for at in [
            LatLon::new(49.4, 26.98),
            LatLon::new(10.0, 179.99999),
            LatLon::new(-33.0, -179.99999),
            LatLon::new(89.99999, 12.0),
            LatLon::new(-89.99999, -100.0),
            LatLon::new(0.0, 0.0),
        ] {
            let probe = Probe { at, radius_m: 3.0 };
            let boxes = probe.boxes();
            for b in &boxes {
                assert!(b[0] <= b[2] && b[1] <= b[3], "{b:?}");
                assert!(b[1] >= -180.0 && b[3] <= 180.0, "{b:?}");
            }
            for bearing in (0..360).step_by(5) {
                let p = destination(at, bearing as f64, 2.999);
                assert!(Probe::boxes_hold(&boxes, p), "{at:?} {bearing}: {p:?}");
            }
            // The box is not the whole world (except at a pole).
            let far = destination(at, 90.0, 50.0);
            if at.lat_deg.abs() < 89.0 {
                assert!(!Probe::boxes_hold(&boxes, far), "{at:?}");
            }
        }
    }

    #[test]
    fn tiles_hold_every_point_of_the_probes_discs_or_decline() {
        let mut rng = crate::rng::Rng(11);
        let centres = [
            LatLon::new(49.4, 26.98),
            LatLon::new(10.0, 179.99999),
            LatLon::new(-33.00005, -179.99999),
            LatLon::new(-0.00001, -0.00001),
            LatLon::new(69.9, -140.0),
        ];
        for at in centres {
            let probes: Vec<Probe> = (0..20)
                .map(|_| Probe {
                    at: destination(at, rng.unit() * 360.0, rng.unit() * 40.0),
                    radius_m: 1.0 + rng.unit() * 12.0,
                })
                .collect();
            let tiles = Probe::tiles(&probes, 100_000).expect("a few tiles");
            assert!(tiles.windows(2).all(|w| w[0] < w[1]), "sorted, once each");
            for q in &probes {
                for _ in 0..200 {
                    let p = destination(q.at, rng.unit() * 360.0, rng.unit() * q.radius_m);
                    assert!(
                        tiles.binary_search(&tile_key(p)).is_ok(),
                        "{p:?} of {q:?} outside the tiles"
                    );
                }
            }
            // A probe is a few tiles, not the whole region.
            assert!(tiles.len() < probes.len() * 40, "{} tiles", tiles.len());
        }
        // Too many tiles (a probe at a pole takes every longitude): declined.
        let pole = Probe {
            at: LatLon::new(89.99999, 0.0),
            radius_m: 3.0,
        };
        assert_eq!(Probe::tiles(&[pole], 100_000), None);
        let wide = Probe {
            at: LatLon::new(49.0, 26.0),
            radius_m: 5_000.0,
        };
        assert_eq!(Probe::tiles(&[wide], 10_000), None);
    }

    #[test]
    fn a_search_asks_for_each_tile_once() {
        let mut search = ClosureSearch::new(1.0);
        let at = LatLon::new(49.4, 26.98);
        let probe = |p| Probe {
            at: p,
            radius_m: 3.0,
        };
        let first = search.unread_tiles(&[probe(at)], 1000).unwrap();
        assert_eq!(first, Probe::tiles(&[probe(at)], 1000).unwrap());
        assert_eq!(search.unread_tiles(&[probe(at)], 1000), Some(vec![]));
        let east = destination(at, 90.0, 20.0);
        let second = search
            .unread_tiles(&[probe(at), probe(east)], 1000)
            .unwrap();
        assert!(!second.is_empty() && second.iter().all(|t| !first.contains(t)));
        assert_eq!(
            second,
            Probe::tiles(&[probe(east)], 1000).unwrap(),
            "20 m apart: no tile shared"
        );
        // Too many: none marked, the discs are read.
        let pole = probe(LatLon::new(89.99999, 0.0));
        assert_eq!(search.unread_tiles(&[pole], 1000), None);
    }

    #[test]
    fn tile_keys_are_distinct_per_tile_and_grow_with_latitude_then_longitude() {
        let a = tile_key(LatLon::new(-89.99995, -179.99995));
        let b = tile_key(LatLon::new(-89.99995, 179.99995));
        let c = tile_key(LatLon::new(-89.99985, -179.99995));
        assert!(a < b && b < c, "{a} {b} {c}");
        assert_eq!(tile_key(LatLon::new(0.00004, 0.00004)), 1_800_000);
        assert_eq!(
            tile_key(LatLon::new(-0.00004, -0.00004)),
            -4_000_000 + 1_799_999
        );
    }

    /// A store that answers probes by brute force.
    fn answer(stored: &[(i64, LatLon)], probes: &[Probe]) -> Vec<(i64, LatLon)> {
        stored
            .iter()
            .filter(|(_, p)| probes.iter().any(|q| haversine_m(q.at, *p) <= q.radius_m))
            .copied()
            .collect()
    }

    #[test]
    fn the_search_follows_a_chain_and_stops_at_a_gap() {
        let a = LatLon::new(49.4, 26.98);
        // A chain 0.8 m a step for 20 m, then a 1.5 m gap, then more.
        let mut stored: Vec<(i64, LatLon)> = (0..26)
            .map(|i| (i, destination(a, 90.0, 0.8 * i as f64)))
            .collect();
        stored.push((100, destination(a, 90.0, 0.8 * 25.0 + 1.5)));
        stored.push((101, destination(a, 0.0, 30.0)));
        // Read with the first cells, linked to nothing then.
        stored.push((102, destination(a, 180.0, 1.6)));
        let mut s = ClosureSearch::new(1.0);
        s.reach_from([destination(a, 270.0, 0.6)]);
        let mut rounds = 0;
        loop {
            let probes = s.probes();
            if probes.is_empty() {
                break;
            }
            rounds += 1;
            s.offer(answer(&stored, &probes));
        }
        let mut found = s.take_found();
        found.sort();
        assert_eq!(found, (0..26).collect::<Vec<i64>>());
        assert!(rounds > 1);
        // A later seed next to what the first read remembered finds it without a read.
        s.reach_from([destination(a, 180.0, 0.9)]);
        assert_eq!(s.take_found(), [102]);
        for p in s.probes() {
            assert!(answer(&stored, &[p]).iter().all(|(id, _)| *id <= 102));
        }
        // Nothing within reach: nothing found, one round.
        let mut s = ClosureSearch::new(1.0);
        s.reach_from([destination(a, 180.0, 10.0)]);
        let probes = s.probes();
        assert_eq!(probes.len(), 1);
        s.offer(answer(&stored, &probes));
        assert!(s.probes().is_empty());
        assert!(s.take_found().is_empty());
        // Reaching from the same point again reads nothing more.
        s.reach_from([destination(a, 180.0, 10.0)]);
        assert!(s.probes().is_empty());
    }

    /// Every stored sighting ε-connected to a seed, by brute force.
    fn closure(stored: &[(i64, LatLon)], seeds: &[LatLon], eps: f64) -> Vec<i64> {
        let mut reached: Vec<LatLon> = seeds.to_vec();
        let mut found: Vec<i64> = Vec::new();
        loop {
            let before = found.len();
            for (id, p) in stored {
                if !found.contains(id) && reached.iter().any(|q| haversine_m(*p, *q) <= eps * 0.999)
                {
                    found.push(*id);
                    reached.push(*p);
                }
            }
            if found.len() == before {
                break;
            }
        }
        found.sort();
        found
    }

    #[test]
    fn many_seeds_are_read_in_groups_and_reach_what_single_cells_reach() {
        let a = LatLon::new(49.4, 26.98);
        // 400 stored sightings on a 0.9 m-pitch lattice with gaps, 200 seeds over it.
        let mut stored = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                if (i * 7 + j * 3) % 5 != 0 {
                    let p = destination(destination(a, 90.0, 0.9 * i as f64), 0.0, 1.4 * j as f64);
                    stored.push(((i * 20 + j) as i64, p));
                }
            }
        }
        let seeds: Vec<LatLon> = (0..200)
            .map(|k| {
                destination(
                    destination(a, 90.0, 0.17 * k as f64),
                    0.0,
                    0.13 * (k % 37) as f64,
                )
            })
            .collect();
        let mut s = ClosureSearch::new(1.0);
        s.reach_from(seeds.iter().copied());
        let mut probes_asked = 0;
        loop {
            let probes = s.probes();
            if probes.is_empty() {
                break;
            }
            probes_asked += probes.len();
            s.offer(answer(&stored, &probes));
        }
        assert!(probes_asked < 200, "{probes_asked} probes for 200 seeds");
        let mut found = s.take_found();
        found.sort();
        assert_eq!(found, closure(&stored, &seeds, 1.0));
        assert!(!found.is_empty());
    }

    #[test]
    fn a_sighting_read_early_is_linked_when_a_later_one_reaches_it() {
        let a = LatLon::new(-20.0, 179.9999999);
        // 2 is read by the first probe but linked only through 1 (found in the same answer).
        let stored = [
            (1, destination(a, 90.0, 0.9)),
            (2, destination(a, 90.0, 1.8)),
        ];
        let mut s = ClosureSearch::new(1.0);
        s.reach_from([a]);
        loop {
            let probes = s.probes();
            if probes.is_empty() {
                break;
            }
            // The store answers in any order.
            s.offer(answer(&stored, &probes).into_iter().rev());
        }
        let mut found = s.take_found();
        found.sort();
        assert_eq!(found, [1, 2]);
    }
}
