//! Incremental fleet consolidation: observations arrive report by report, from any flight
//! or UAV of a site; after every insert the partition into defects is exactly the one batch
//! DBSCAN ([`crate::dbscan::dbscan_haversine`]) gives on all observations so far, and each
//! defect keeps a stable id.
//!
//! Inserting a report costs time proportional to the report and its neighbourhood, not to
//! the site's history: new points only add ε-edges, so
//! - core points stay core and core clusters only merge (a merge keeps the **oldest** id and
//!   records the other as merged into it; ids are never reused);
//! - a point can turn core only if a new point is within ε of it, and its own neighbours are
//!   then the only ones whose cluster or border anchor can change (a second hop);
//! - a border point follows the same rule as the batch algorithm (nearest core point, ties by
//!   that point's coordinates), so it may move to another defect when a nearer core appears.
//!
//! The neighbourhood index is a hash grid over 3-D unit vectors (cells one ε-chord wide),
//! which has no seam at the antimeridian and no singularity at the poles; the ε test is the
//! same exact haversine expression the batch algorithm decides boundary pairs with.

use crate::dbscan::{hav, DbscanError, DbscanParams, PointKind};
use crate::geodesy::{LatLon, MEAN_EARTH_RADIUS_M};
use crate::merge::defect_id;
use crate::split::{split_cluster, SplitParams, SplitSighting};
use chrono::{DateTime, Utc};
use std::collections::{HashMap, HashSet};

mod keys;
use keys::{KeyRef, KeyStore};

/// What identifies an observation: its age and the key its defect id derives from.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct ObservationKey {
    /// Capture time.
    pub captured: DateTime<Utc>,
    /// The UAV that sent the report (report keys are unique only per UAV).
    pub uav: String,
    /// The report's idempotency key.
    pub report_key: String,
    /// The detection's id within the report.
    pub detection_id: String,
}

/// How a new observation's defect came about in this insert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AssignmentStatus {
    /// The defect was created by this insert.
    New,
    /// The observation joined a defect that existed before.
    Joined,
    /// The defect existed before and absorbed other defects in this insert.
    Merged,
}

impl AssignmentStatus {
    /// The status of a sighting whose defect was `created` or has `grown` (absorbed others)
    /// in this insert: creation first, then growth, else it joined.
    fn of(created: bool, grown: bool) -> Self {
        if created {
            AssignmentStatus::New
        } else if grown {
            AssignmentStatus::Merged
        } else {
            AssignmentStatus::Joined
        }
    }
}

/// Where one new observation went.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Assignment {
    /// The defect's id.
    pub defect_id: String,
    /// New, joined or merged.
    pub status: AssignmentStatus,
}

/// One defect absorbed by another.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DefectMerge {
    /// The absorbed (younger) defect; it now points to `into`.
    pub from: String,
    /// The surviving (oldest) defect.
    pub into: String,
}

/// An existing border observation that moved to a nearer defect.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObservationMove {
    /// The observation's index (insertion order).
    pub observation: u32,
    /// Its former defect.
    pub from: String,
    /// Its defect now.
    pub into: String,
}

/// What one insert changed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct InsertOutcome {
    /// One per inserted observation, in input order.
    pub assignments: Vec<Assignment>,
    /// Defects absorbed by older ones.
    pub merges: Vec<DefectMerge>,
    /// Existing observations that moved between defects.
    pub moves: Vec<ObservationMove>,
    /// Defects whose membership changed (created, grown, merged, moved from or to), sorted.
    pub touched: Vec<String>,
    /// Defects the split made of part of an existing one (`from` keeps the rest).
    pub splits: Vec<DefectSplit>,
    /// Defects that had been merged into another and are a defect of their own again (a
    /// split gave their founding sighting a part of its own), sorted.
    pub revived: Vec<String>,
}

/// A defect split off another.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DefectSplit {
    /// The defect that held the sightings.
    pub from: String,
    /// The defect they now form (new, or one that lives again).
    pub into: String,
}

#[derive(Debug, Clone)]
struct Defect {
    id: String,
    /// Age: the order of the insert that created it, then its founding point's key (see
    /// [`FleetClustering::age`]); the older survives a merge.
    seq: u64,
    founder: u32,
    members: Vec<u32>,
    merged_into: Option<u32>,
}

/// Incremental haversine DBSCAN with stable defect ids, for one site.
#[derive(Debug, Clone)]
pub struct FleetClustering {
    /// The site: defect ids hash it, so that ids are unique across sites.
    site_id: String,
    params: DbscanParams,
    /// sin²(ε / 2R).
    thr: f64,
    /// Grid cell size on the sphere of radius R, metres (≥ the ε chord).
    cell_m: f64,
    pts: Vec<[f64; 2]>,
    /// Module (or other group) of each point: only points of one group are neighbours.
    group: Vec<u32>,
    /// Each indexed point's key (its texts stored once, [`keys`]).
    keys: KeyStore,
    grid: HashMap<(i64, i64, i64), Vec<u32>>,
    count: Vec<u32>,
    core: Vec<bool>,
    /// Border points: the core point they hang on; `u32::MAX` otherwise.
    anchor: Vec<u32>,
    defect_of: Vec<u32>,
    defects: Vec<Defect>,
    by_id: HashMap<String, u32>,
    /// The order of the insert under way ([`FleetClustering::insert_report`]).
    order: u64,
    /// The order the next [`FleetClustering::insert_sightings`] takes.
    next_order: u64,
    /// The statistical split of clusters into defects, when the site uses it; without it
    /// each DBSCAN cluster is one defect.
    split: Option<SplitLayer>,
    /// Saturation (see [`FleetClustering::with_saturation`]): the indexed sightings of each
    /// fine cell, and how many a cell holds before it absorbs.
    saturation: Option<u32>,
    fine: HashMap<(i64, i64, i64), Vec<u32>>,
    /// Fine cell size on the sphere of radius R, metres (ε / 2√3: a cell's diagonal is ε/2).
    fine_m: f64,
    /// Every observation in insertion order: its indexed point, or [`ABSORBED`] | the
    /// indexed point it was absorbed by (its host, whose defect it follows).
    obs: Vec<u32>,
    /// The observation each indexed point is.
    obs_of_point: Vec<u32>,
    /// Observations each indexed point hosts.
    hosted: Vec<u32>,
}

/// The cell of `p` ([lat, lon] radians) in a grid over 3-D unit vectors scaled to the mean
/// Earth radius, cells `cell_m` metres wide: no seam at the antimeridian, none at the poles.
pub(crate) fn unit_vector_cell(p: [f64; 2], cell_m: f64) -> (i64, i64, i64) {
    let (sl, cl) = p[0].sin_cos();
    let (sg, cg) = p[1].sin_cos();
    let r = MEAN_EARTH_RADIUS_M / cell_m;
    (
        (r * cl * cg).floor() as i64,
        (r * cl * sg).floor() as i64,
        (r * sl).floor() as i64,
    )
}

/// The flag of an absorbed observation in [`FleetClustering`]'s observation table.
const ABSORBED: u32 = 1 << 31;

/// One defect of the split layer: a part of a DBSCAN cluster.
#[derive(Debug, Clone)]
struct Record {
    id: String,
    /// Age, as a [`Defect`]'s: the creating insert's order, then the founder's key.
    seq: u64,
    founder: u32,
    members: Vec<u32>,
    merged_into: Option<u32>,
}

/// The defects the statistical split makes of the clusters, with their stable ids.
#[derive(Debug, Clone)]
struct SplitLayer {
    params: SplitParams,
    sigma: Vec<f64>,
    module: Vec<Option<u32>>,
    record_of: Vec<u32>,
    records: Vec<Record>,
    by_id: HashMap<String, u32>,
    /// The defect each founding sighting founded.
    founded: HashMap<u32, u32>,
}

impl SplitLayer {
    fn resolve(&self, mut r: u32) -> u32 {
        while let Some(n) = self.records[r as usize].merged_into {
            r = n;
        }
        r
    }
}

/// One sighting to insert: where, what it is, how it links and how sure its position is.
#[derive(Debug, Clone, PartialEq)]
pub struct Sighting {
    /// Reported centroid (valid WGS84).
    pub at: LatLon,
    /// Its key (age and the id it would found a defect with).
    pub key: ObservationKey,
    /// Its linking group ([`NO_GROUP`] unless consolidation is module-aware).
    pub group: u32,
    /// The module it lies on, when the site has a layout (the split's prior).
    pub module: Option<u32>,
    /// One-sigma position error per axis, metres (the report's, else the site's default).
    pub sigma_m: f64,
}

const NONE: u32 = u32::MAX;

/// The group of points that belong to none (off the layout): they link with each other.
pub const NO_GROUP: u32 = u32::MAX;

/// Union-find over cluster tokens, local to one insert.
struct Tokens {
    parent: Vec<usize>,
}

impl Tokens {
    fn add(&mut self) -> usize {
        self.parent.push(self.parent.len());
        self.parent.len() - 1
    }
    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] != x {
            self.parent[x] = self.parent[self.parent[x]];
            x = self.parent[x];
        }
        x
    }
    fn union(&mut self, a: usize, b: usize) {
        let (a, b) = (self.find(a), self.find(b));
        if a != b {
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            self.parent[hi] = lo;
        }
    }
}

impl FleetClustering {
    /// An empty clustering of site `site_id` with these parameters.
    pub fn new(site_id: &str, params: DbscanParams) -> Result<Self, DbscanError> {
        crate::dbscan::dbscan_haversine(&[], params)?;
        let eps_rad = params.eps_m / MEAN_EARTH_RADIUS_M;
        let chord = 2.0 * MEAN_EARTH_RADIUS_M * (eps_rad * 0.5).sin();
        Ok(Self {
            site_id: site_id.to_string(),
            params,
            thr: (eps_rad * 0.5).sin().powi(2),
            cell_m: chord * 1.001,
            pts: Vec::new(),
            group: Vec::new(),
            keys: KeyStore::default(),
            grid: HashMap::new(),
            count: Vec::new(),
            core: Vec::new(),
            anchor: Vec::new(),
            defect_of: Vec::new(),
            defects: Vec::new(),
            by_id: HashMap::new(),
            order: 0,
            next_order: 0,
            split: None,
            saturation: None,
            fine: HashMap::new(),
            fine_m: params.eps_m / (2.0 * 3f64.sqrt()),
            obs: Vec::new(),
            obs_of_point: Vec::new(),
            hosted: Vec::new(),
        })
    }

    /// Bounds the index where a defect is seen over and over: once a fine cell (a cube of
    /// side ε/2√3 on the unit-vector grid, so its sightings are all within ε/2 of each
    /// other, all core and all of one cluster) holds `per_cell` indexed sightings, a new
    /// sighting falling in it is *absorbed*: it joins the defect of the nearest indexed
    /// sighting of the cell (its host, and follows it through later splits and merges), is
    /// stored and counted in that defect's summary, but is not indexed, so it neither
    /// links clusters nor enters the split's fit. The index then grows with the ground its
    /// defects cover, not with how often they are seen, and an insert costs what its
    /// neighbourhood holds, at most `per_cell` a cell. Below saturation nothing changes
    /// (incremental equals batch); above it, the partition is that of the indexed
    /// sightings, each absorbed one with its host.
    pub fn with_saturation(mut self, per_cell: u32) -> Self {
        self.saturation = Some(per_cell.max(self.params.min_pts as u32).max(1));
        self
    }

    /// Indexed sightings (the rest were absorbed); at most the observations held.
    pub fn indexed(&self) -> usize {
        self.pts.len()
    }

    fn fine_cell(&self, p: [f64; 2]) -> (i64, i64, i64) {
        unit_vector_cell(p, self.fine_m)
    }

    /// The live defect of indexed point `p`.
    fn defect_of_point(&self, p: u32) -> &str {
        if let Some(l) = &self.split {
            return &l.records[l.record_of[p as usize] as usize].id;
        }
        &self.defects[self.resolve_index(self.defect_of[p as usize]) as usize].id
    }

    /// The indexed point observation `i` is, or is hosted by.
    fn point_of(&self, i: u32) -> u32 {
        self.obs[i as usize] & !ABSORBED
    }

    /// The observation that hosts observation `i` when `i` was absorbed (saturation): `i`
    /// follows its host's defect and changes nothing else, so a store may keep it out of the
    /// neighbour search and move it with its host. `None` for an indexed observation.
    pub fn host_of(&self, i: u32) -> Option<u32> {
        let v = self.obs[i as usize];
        (v & ABSORBED != 0).then(|| self.obs_of_point[(v & !ABSORBED) as usize])
    }

    /// An empty clustering that splits each DBSCAN cluster into the defects it holds
    /// ([`crate::split`]). Ids then follow the split layer's rules: a defect is named after
    /// the sighting that founded it and lives where that sighting lives; when a cluster's
    /// parts change, each part is claimed by the defects whose founders it holds (the oldest
    /// wins, the others merge into it), and a part no defect claims takes the id of its
    /// earliest sighting (a new defect, or a merged one that lives again).
    pub fn with_split(
        site_id: &str,
        params: DbscanParams,
        split: SplitParams,
    ) -> Result<Self, DbscanError> {
        let mut c = Self::new(site_id, params)?;
        c.split = Some(SplitLayer {
            params: split,
            sigma: Vec::new(),
            module: Vec::new(),
            record_of: Vec::new(),
            records: Vec::new(),
            by_id: HashMap::new(),
            founded: HashMap::new(),
        });
        Ok(c)
    }

    /// The split's parameters, when clusters are split.
    pub fn split_params(&self) -> Option<SplitParams> {
        self.split.as_ref().map(|s| s.params)
    }

    /// The clustering parameters.
    pub fn params(&self) -> DbscanParams {
        self.params
    }

    /// Number of observations held (indexed and absorbed).
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    /// Whether no observation is held.
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// An estimate of the heap this clustering uses, bytes: what an operator watches as a
    /// site's history grows (every observation stays in the index). Vectors count their
    /// length, not their capacity: the unused tail of a grown vector is not resident until
    /// it is written, so this tracks the process's resident memory.
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        let strings = |s: &String| s.len();
        // A hash map entry: key, value and about one control byte, over its capacity (a
        // table's control bytes are all written when it grows).
        let grid_entry = size_of::<(i64, i64, i64)>() + size_of::<Vec<u32>>() + 1;
        let by_id_entry = size_of::<String>() + size_of::<u32>() + 1;
        let n = self.pts.len();
        n * (size_of::<[f64; 2]>() + 4 * 4 + 1)
            + self.keys.heap_bytes()
            + self.grid.capacity() * grid_entry
            + self.grid.values().map(|v| v.len() * 4).sum::<usize>()
            + self.defects.len() * size_of::<Defect>()
            + self
                .defects
                .iter()
                .map(|d| d.id.len() + d.members.len() * 4)
                .sum::<usize>()
            + self.by_id.capacity() * by_id_entry
            + self.by_id.keys().map(strings).sum::<usize>()
            + self.obs.len() * 4
            + n * 8
            + self.fine.capacity() * grid_entry
            + self.fine.values().map(|v| v.len() * 4).sum::<usize>()
            + self.split.as_ref().map_or(0, |l| {
                n * (size_of::<f64>() + size_of::<Option<u32>>() + 4)
                    + l.records.len() * size_of::<Record>()
                    + l.records
                        .iter()
                        .map(|r| r.id.len() + r.members.len() * 4)
                        .sum::<usize>()
                    + l.by_id.capacity() * by_id_entry
                    + l.founded.capacity() * (2 * size_of::<u32>() + 1)
                    + l.by_id.keys().map(strings).sum::<usize>()
            })
    }

    fn cell(&self, p: [f64; 2]) -> (i64, i64, i64) {
        unit_vector_cell(p, self.cell_m)
    }

    /// Every other observation within ε of observation `i`.
    fn neighbours(&self, i: u32) -> Vec<u32> {
        let p = self.pts[i as usize];
        let (x, y, z) = self.cell(p);
        let mut out = Vec::new();
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = self.grid.get(&(x + dx, y + dy, z + dz)) {
                        for &j in v {
                            let q = self.pts[j as usize];
                            if j != i
                                && self.group[j as usize] == self.group[i as usize]
                                && hav(p[0], p[1], q[0], q[1]) <= self.thr
                            {
                                out.push(j);
                            }
                        }
                    }
                }
            }
        }
        out
    }

    fn hav_between(&self, i: u32, j: u32) -> f64 {
        let (p, q) = (self.pts[i as usize], self.pts[j as usize]);
        hav(p[0], p[1], q[0], q[1])
    }

    /// The nearest core neighbour (ties by coordinates), as the batch algorithm picks it.
    fn best_core(&self, i: u32, neighbours: &[u32]) -> u32 {
        let mut best = NONE;
        for &c in neighbours {
            if !self.core[c as usize] {
                continue;
            }
            if best == NONE {
                best = c;
                continue;
            }
            let (dc, db) = (self.hav_between(i, c), self.hav_between(i, best));
            if dc < db || (dc == db && self.pts[c as usize] < self.pts[best as usize]) {
                best = c;
            }
        }
        best
    }

    fn new_defect(&mut self, key_of: u32) -> u32 {
        let k = self.keys.get(key_of);
        let id = defect_id(&self.site_id, k.uav, k.report_key, k.detection_id);
        let d = self.defects.len() as u32;
        self.by_id.insert(id.clone(), d);
        self.defects.push(Defect {
            id,
            seq: self.order,
            founder: key_of,
            members: Vec::new(),
            merged_into: None,
        });
        d
    }

    /// A defect's age, for "the older survives": the site-wide order of the insert that
    /// created it, then its founding sighting's key. Both are the same whatever else the
    /// clustering holds, so a clustering of some of a site's components, replayed in the
    /// site's order, ages them as the whole history does ([`crate::neighbourhood`]).
    fn age(&self, seq: u64, founder: u32) -> (u64, KeyRef<'_>) {
        (seq, self.keys.get(founder))
    }

    /// Inserts one report's observations (WGS84 centroids with their keys). Coordinates
    /// must be valid WGS84 (as a validated report guarantees).
    pub fn insert(&mut self, batch: &[(LatLon, ObservationKey)]) -> InsertOutcome {
        let grouped: Vec<(LatLon, ObservationKey, u32)> = batch
            .iter()
            .map(|(p, k)| (*p, k.clone(), NO_GROUP))
            .collect();
        self.insert_grouped(&grouped)
    }

    /// [`FleetClustering::insert`] with each point's group (its module): points of different
    /// groups are never neighbours, as in [`crate::dbscan::dbscan_haversine_grouped`].
    pub fn insert_grouped(&mut self, batch: &[(LatLon, ObservationKey, u32)]) -> InsertOutcome {
        let sightings: Vec<Sighting> = batch
            .iter()
            .map(|(p, k, g)| Sighting {
                at: *p,
                key: k.clone(),
                group: *g,
                module: (*g != NO_GROUP).then_some(*g),
                sigma_m: crate::split::DEFAULT_SIGMA_M,
            })
            .collect();
        self.insert_sightings(&sightings)
    }

    /// Inserts one report's sightings: the incremental DBSCAN, then, when clusters are
    /// split, the split of every cluster the insert changed; sightings in a saturated cell
    /// are absorbed ([`FleetClustering::with_saturation`]).
    pub fn insert_sightings(&mut self, batch: &[Sighting]) -> InsertOutcome {
        self.insert_report(batch, self.next_order)
    }

    /// [`FleetClustering::insert_sightings`] for the report at `order` in the site's
    /// consolidation order (the store's `consolidation_seq`): the order ages the defects it
    /// creates, so a clustering holding part of a site ([`crate::neighbourhood`]) replays
    /// that part with the orders its reports had. Orders must not decrease.
    pub fn insert_report(&mut self, batch: &[Sighting], order: u64) -> InsertOutcome {
        self.order = order;
        self.next_order = self.next_order.max(order + 1);
        // Which sightings are indexed, and the host of each absorbed one.
        let mut host: Vec<Option<u32>> = Vec::with_capacity(batch.len());
        for s in batch {
            let q = [s.at.lat_deg.to_radians(), s.at.lon_deg.to_radians()];
            let h = self.saturation.and_then(|per_cell| {
                let v = self.fine.get(&self.fine_cell(q))?;
                if v.len() < per_cell as usize {
                    return None;
                }
                v.iter()
                    .copied()
                    .filter(|&p| self.group[p as usize] == s.group)
                    .min_by(|&a, &b| {
                        let (pa, pb) = (self.pts[a as usize], self.pts[b as usize]);
                        hav(q[0], q[1], pa[0], pa[1])
                            .total_cmp(&hav(q[0], q[1], pb[0], pb[1]))
                            .then(a.cmp(&b))
                    })
            });
            host.push(h);
        }
        let indexed: Vec<&Sighting> = batch
            .iter()
            .zip(&host)
            .filter(|(_, h)| h.is_none())
            .map(|(s, _)| s)
            .collect();
        let grouped: Vec<(LatLon, ObservationKey, u32)> = indexed
            .iter()
            .map(|s| (s.at, s.key.clone(), s.group))
            .collect();
        let point_base = self.pts.len() as u32;
        let mut points = self.insert_clusters(&grouped);
        if let Some(layer) = self.split.as_mut() {
            for s in &indexed {
                layer.sigma.push(s.sigma_m);
                layer.module.push(s.module);
                layer.record_of.push(NONE);
            }
        }
        if self.split.is_some() {
            points = self.resplit(&points);
        }
        // The observation table: indexed points and absorbed sightings in input order.
        let obs_base = self.obs.len() as u32;
        let mut next_point = point_base;
        for (k, h) in host.iter().enumerate() {
            match h {
                None => {
                    self.obs.push(next_point);
                    self.obs_of_point.push(obs_base + k as u32);
                    self.hosted.push(0);
                    if self.saturation.is_some() {
                        let c = self.fine_cell(self.pts[next_point as usize]);
                        self.fine.entry(c).or_default().push(next_point);
                    }
                    next_point += 1;
                }
                Some(p) => {
                    self.obs.push(ABSORBED | p);
                    self.hosted[*p as usize] += 1;
                }
            }
        }
        self.to_observations(points, &host, obs_base)
    }

    /// A point-level outcome in terms of observations: indexed points' moves carry their
    /// hosted sightings along, absorbed sightings are assigned with their hosts.
    fn to_observations(
        &self,
        points: InsertOutcome,
        host: &[Option<u32>],
        obs_base: u32,
    ) -> InsertOutcome {
        let mut out = points;
        let mut moves = Vec::with_capacity(out.moves.len());
        let moved_hosts: HashMap<u32, &ObservationMove> = out
            .moves
            .iter()
            .filter(|m| self.hosted[m.observation as usize] > 0)
            .map(|m| (m.observation, m))
            .collect();
        for m in &out.moves {
            moves.push(ObservationMove {
                observation: self.obs_of_point[m.observation as usize],
                ..m.clone()
            });
        }
        if !moved_hosts.is_empty() {
            // Rare (a split or move of a dense defect's sightings): one pass over the table.
            for (i, &v) in self.obs.iter().enumerate() {
                if v & ABSORBED != 0 && (i as u32) < obs_base {
                    if let Some(m) = moved_hosts.get(&(v & !ABSORBED)) {
                        moves.push(ObservationMove {
                            observation: i as u32,
                            from: m.from.clone(),
                            into: m.into.clone(),
                        });
                    }
                }
            }
        }
        moves.sort_by_key(|m| m.observation);
        out.moves = moves;
        if host.iter().all(Option::is_none) {
            return out;
        }
        let new_ids: HashSet<String> = out
            .assignments
            .iter()
            .filter(|a| a.status == AssignmentStatus::New)
            .map(|a| a.defect_id.clone())
            .chain(out.splits.iter().map(|x| x.into.clone()))
            .chain(out.revived.iter().cloned())
            .collect();
        let grown: HashSet<&str> = out.merges.iter().map(|m| m.into.as_str()).collect();
        let mut indexed = std::mem::take(&mut out.assignments).into_iter();
        let mut assignments = Vec::with_capacity(host.len());
        let mut touched: Vec<String> = std::mem::take(&mut out.touched);
        for h in host {
            match h {
                None => assignments.push(indexed.next().expect("one per indexed sighting")),
                Some(p) => {
                    let id = self.defect_of_point(*p).to_string();
                    let status =
                        AssignmentStatus::of(new_ids.contains(&id), grown.contains(id.as_str()));
                    touched.push(id.clone());
                    assignments.push(Assignment {
                        defect_id: id,
                        status,
                    });
                }
            }
        }
        touched.sort_unstable();
        touched.dedup();
        out.assignments = assignments;
        out.touched = touched;
        out
    }

    /// The DBSCAN layer's insert: clusters (the defects when nothing is split).
    fn insert_clusters(&mut self, batch: &[(LatLon, ObservationKey, u32)]) -> InsertOutcome {
        let base = self.pts.len() as u32;
        let m = self.params.min_pts as u32;
        for (p, key, g) in batch {
            self.group.push(*g);
            let q = [p.lat_deg.to_radians(), p.lon_deg.to_radians()];
            let i = self.pts.len() as u32;
            self.pts.push(q);
            self.keys.push(key);
            self.count.push(1);
            self.core.push(false);
            self.anchor.push(NONE);
            self.defect_of.push(NONE);
            let c = self.cell(q);
            self.grid.entry(c).or_default().push(i);
        }
        let new: Vec<u32> = (base..self.pts.len() as u32).collect();
        // 1. Neighbourhoods of the new points; counts of everyone they touch.
        let mut nb: HashMap<u32, Vec<u32>> = HashMap::with_capacity(new.len() * 2);
        for &n in &new {
            let v = self.neighbours(n);
            self.count[n as usize] = 1 + v.len() as u32;
            for &q in &v {
                if q < base {
                    self.count[q as usize] += 1;
                }
            }
            nb.insert(n, v);
        }
        // 2. Who turns core.
        let mut newly_core: Vec<u32> = Vec::new();
        for &n in &new {
            if self.count[n as usize] >= m {
                self.core[n as usize] = true;
                newly_core.push(n);
            }
        }
        let mut touched_old: Vec<u32> = nb
            .values()
            .flatten()
            .copied()
            .filter(|&q| q < base)
            .collect();
        touched_old.sort_unstable();
        touched_old.dedup();
        for &e in &touched_old {
            if !self.core[e as usize] && self.count[e as usize] >= m {
                self.core[e as usize] = true;
                newly_core.push(e);
            }
        }
        // 3. The second hop: neighbourhoods of existing points that turned core.
        for &e in &newly_core {
            if e < base {
                let v = self.neighbours(e);
                nb.insert(e, v);
            }
        }
        // 4. Cluster tokens: one per existing defect involved, one per new core point.
        let mut tokens = Tokens { parent: Vec::new() };
        let mut defect_token: HashMap<u32, usize> = HashMap::new();
        let mut point_token: HashMap<u32, usize> = HashMap::new();
        let token_of = |i: u32,
                        tokens: &mut Tokens,
                        defect_token: &mut HashMap<u32, usize>,
                        point_token: &mut HashMap<u32, usize>,
                        this: &Self|
         -> usize {
            let d = this.defect_of[i as usize];
            if d != NONE {
                let d = this.resolve_index(d);
                *defect_token.entry(d).or_insert_with(|| tokens.add())
            } else {
                *point_token.entry(i).or_insert_with(|| tokens.add())
            }
        };
        for &c in &newly_core {
            let tc = token_of(c, &mut tokens, &mut defect_token, &mut point_token, self);
            for &q in &nb[&c] {
                if self.core[q as usize] {
                    let tq = token_of(q, &mut tokens, &mut defect_token, &mut point_token, self);
                    tokens.union(tc, tq);
                }
            }
        }
        // 5. Border anchors of every non-core point a new core could have changed.
        let mut candidates: Vec<u32> = new
            .iter()
            .copied()
            .filter(|&n| !self.core[n as usize])
            .collect();
        for &c in &newly_core {
            candidates.extend(nb[&c].iter().copied().filter(|&q| !self.core[q as usize]));
        }
        candidates.sort_unstable();
        candidates.dedup();
        // (point, new anchor, was noise before) for existing points whose anchor changed.
        let mut reanchored: Vec<(u32, u32)> = Vec::new();
        for &q in &candidates {
            let v = match nb.get(&q) {
                Some(v) => v.clone(),
                None => self.neighbours(q),
            };
            let best = self.best_core(q, &v);
            if q >= base {
                self.anchor[q as usize] = best;
                if best != NONE {
                    // A new border point joins its anchor's cluster.
                    let tb = token_of(best, &mut tokens, &mut defect_token, &mut point_token, self);
                    point_token.insert(q, tb);
                }
            } else if best != self.anchor[q as usize] {
                let was_noise = self.anchor[q as usize] == NONE;
                self.anchor[q as usize] = best;
                if was_noise {
                    // A noise singleton absorbed into a cluster: a merge, oldest id wins.
                    let tq = token_of(q, &mut tokens, &mut defect_token, &mut point_token, self);
                    let tb = token_of(best, &mut tokens, &mut defect_token, &mut point_token, self);
                    tokens.union(tq, tb);
                } else {
                    let _ = token_of(best, &mut tokens, &mut defect_token, &mut point_token, self);
                    reanchored.push((q, best));
                }
            }
        }
        // 6. Resolve each token component to one defect: the oldest existing one, or a new
        //    one named after the component's earliest new observation.
        let mut comp_defects: HashMap<usize, Vec<u32>> = HashMap::new();
        for (&d, &t) in &defect_token {
            let r = tokens.find(t);
            comp_defects.entry(r).or_default().push(d);
        }
        let mut comp_new_points: HashMap<usize, Vec<u32>> = HashMap::new();
        for (&p, &t) in &point_token {
            if p >= base {
                let r = tokens.find(t);
                comp_new_points.entry(r).or_default().push(p);
            }
        }
        let mut roots: Vec<usize> = comp_defects
            .keys()
            .chain(comp_new_points.keys())
            .copied()
            .collect();
        roots.sort_unstable();
        roots.dedup();
        let mut outcome = InsertOutcome::default();
        let mut touched: Vec<u32> = Vec::new();
        let mut comp_defect: HashMap<usize, u32> = HashMap::new();
        let mut created: HashSet<u32> = HashSet::new();
        let mut absorbed_into: HashSet<u32> = HashSet::new();
        for r in roots {
            let mut olds = comp_defects.remove(&r).unwrap_or_default();
            olds.sort_by(|&a, &b| {
                let (a, b) = (&self.defects[a as usize], &self.defects[b as usize]);
                self.age(a.seq, a.founder).cmp(&self.age(b.seq, b.founder))
            });
            let survivor = match olds.first() {
                Some(&d) => d,
                None => {
                    let pts = &comp_new_points[&r];
                    let first = *pts
                        .iter()
                        .min_by(|&&a, &&b| self.keys.get(a).cmp(&self.keys.get(b)))
                        .expect("a component has a point");
                    let d = self.new_defect(first);
                    created.insert(d);
                    d
                }
            };
            for &d in olds.iter().skip(1) {
                self.absorb(d, survivor);
                outcome.merges.push(DefectMerge {
                    from: self.defects[d as usize].id.clone(),
                    into: self.defects[survivor as usize].id.clone(),
                });
                absorbed_into.insert(survivor);
            }
            comp_defect.insert(r, survivor);
            touched.push(survivor);
        }
        // 7. Place the new points: core and border by component, noise alone.
        for &n in &new {
            let d = match point_token.get(&n) {
                Some(&t) => comp_defect[&tokens.find(t)],
                None => {
                    let d = self.new_defect(n);
                    created.insert(d);
                    touched.push(d);
                    d
                }
            };
            self.defect_of[n as usize] = d;
            self.defects[d as usize].members.push(n);
        }
        // 8. Existing border points that found a nearer core in another defect move.
        for (q, best) in reanchored {
            let from = self.resolve_index(self.defect_of[q as usize]);
            let into = self.resolve_index(self.defect_of[best as usize]);
            if from != into {
                self.defects[from as usize].members.retain(|&x| x != q);
                self.defects[into as usize].members.push(q);
                self.defect_of[q as usize] = into;
                outcome.moves.push(ObservationMove {
                    observation: q,
                    from: self.defects[from as usize].id.clone(),
                    into: self.defects[into as usize].id.clone(),
                });
                touched.push(from);
                touched.push(into);
            }
        }
        outcome.assignments = new
            .iter()
            .map(|&n| {
                let d = self.defect_of[n as usize];
                let status = AssignmentStatus::of(created.contains(&d), absorbed_into.contains(&d));
                Assignment {
                    defect_id: self.defects[d as usize].id.clone(),
                    status,
                }
            })
            .collect();
        let mut ids: Vec<String> = touched
            .into_iter()
            .map(|d| self.defects[self.resolve_index(d) as usize].id.clone())
            .collect();
        ids.sort_unstable();
        ids.dedup();
        outcome.touched = ids;
        outcome
    }

    /// Re-splits every cluster the DBSCAN insert touched and names the parts (the split
    /// layer's id rules, [`FleetClustering::with_split`]).
    fn resplit(&mut self, clusters: &InsertOutcome) -> InsertOutcome {
        let mut touched_clusters: Vec<u32> = clusters
            .touched
            .iter()
            .map(|id| self.resolve_index(self.by_id[id]))
            .collect();
        touched_clusters.sort_by(|&a, &b| {
            let (a, b) = (&self.defects[a as usize], &self.defects[b as usize]);
            self.age(a.seq, a.founder).cmp(&self.age(b.seq, b.founder))
        });
        touched_clusters.dedup();
        let layer = self.split.as_mut().expect("split layer");
        // 1. The parts of each touched cluster, in cluster age then canonical order.
        let mut parts: Vec<Vec<u32>> = Vec::new();
        for &c in &touched_clusters {
            let members = &self.defects[c as usize].members;
            // Reports by their UAV and key (the key store's own numbering depends on the
            // order sightings were loaded in; replicas must agree).
            let mut reports = ReportNumbers::default();
            let sightings: Vec<SplitSighting> = members
                .iter()
                .map(|&o| {
                    let p = self.pts[o as usize];
                    let key = self.keys.get(o);
                    SplitSighting {
                        at: LatLon::new(p[0].to_degrees(), p[1].to_degrees()),
                        sigma_m: layer.sigma[o as usize],
                        module: layer.module[o as usize],
                        report: Some(reports.of(key.uav, key.report_key)),
                    }
                })
                .collect();
            let labels = split_cluster(&sightings, &layer.params);
            let k = labels.iter().copied().max().map_or(0, |m| m as usize + 1);
            let mut ps: Vec<Vec<u32>> = vec![Vec::new(); k];
            for (&o, &l) in members.iter().zip(&labels) {
                ps[l as usize].push(o);
            }
            parts.extend(ps);
        }
        // 2. Each part's defect: claimed by the live defects whose founders it holds (the
        //    oldest wins, the others merge into it), else named after its earliest sighting.
        let mut outcome = InsertOutcome::default();
        let mut merged_now: HashMap<u32, u32> = HashMap::new();
        let mut created: HashSet<u32> = HashSet::new();
        let mut absorbed_into: HashSet<u32> = HashSet::new();
        let mut part_record: Vec<u32> = Vec::with_capacity(parts.len());
        for part in &parts {
            let mut claims: Vec<u32> = part
                .iter()
                .filter_map(|&o| {
                    let r = *layer.founded.get(&o)?;
                    layer.records[r as usize].merged_into.is_none().then_some(r)
                })
                .collect();
            let keys = &self.keys;
            claims.sort_by(|&a, &b| {
                let (a, b) = (&layer.records[a as usize], &layer.records[b as usize]);
                (a.seq, keys.get(a.founder)).cmp(&(b.seq, keys.get(b.founder)))
            });
            let record = match claims.first() {
                Some(&w) => {
                    for &r in &claims[1..] {
                        layer.records[r as usize].merged_into = Some(w);
                        merged_now.insert(r, w);
                        absorbed_into.insert(w);
                        outcome.merges.push(DefectMerge {
                            from: layer.records[r as usize].id.clone(),
                            into: layer.records[w as usize].id.clone(),
                        });
                    }
                    w
                }
                None => {
                    let first = *part
                        .iter()
                        .min_by(|&&a, &&b| self.keys.get(a).cmp(&self.keys.get(b)))
                        .expect("a part has a sighting");
                    let k = self.keys.get(first);
                    let id = defect_id(&self.site_id, k.uav, k.report_key, k.detection_id);
                    match layer.by_id.get(&id) {
                        Some(&r) => {
                            layer.records[r as usize].merged_into = None;
                            outcome.revived.push(id);
                            created.insert(r);
                            r
                        }
                        None => {
                            let r = layer.records.len() as u32;
                            layer.by_id.insert(id.clone(), r);
                            layer.founded.insert(first, r);
                            layer.records.push(Record {
                                id,
                                seq: self.order,
                                founder: first,
                                members: Vec::new(),
                                merged_into: None,
                            });
                            created.insert(r);
                            r
                        }
                    }
                }
            };
            part_record.push(record);
        }
        // 3. Membership: the parts' sightings leave their former defects and join their
        //    part's; a former sighting that did not follow a merge is a move.
        let affected: HashSet<u32> = parts.iter().flatten().copied().collect();
        let mut former: Vec<u32> = affected
            .iter()
            .map(|&o| layer.record_of[o as usize])
            .filter(|&r| r != NONE)
            .collect();
        former.sort_unstable();
        former.dedup();
        for &r in &former {
            layer.records[r as usize]
                .members
                .retain(|o| !affected.contains(o));
        }
        let mut touched: Vec<u32> = former.clone();
        let mut split_seen: HashSet<u32> = HashSet::new();
        for (part, &r) in parts.iter().zip(&part_record) {
            touched.push(r);
            let mut members = part.clone();
            members.sort_unstable();
            for &o in &members {
                let prev = layer.record_of[o as usize];
                if prev != NONE {
                    let via = merged_now.get(&prev).copied().unwrap_or(prev);
                    if via != r {
                        outcome.moves.push(ObservationMove {
                            observation: o,
                            from: layer.records[prev as usize].id.clone(),
                            into: layer.records[r as usize].id.clone(),
                        });
                        if created.contains(&r) && split_seen.insert(r) {
                            outcome.splits.push(DefectSplit {
                                from: layer.records[via as usize].id.clone(),
                                into: layer.records[r as usize].id.clone(),
                            });
                        }
                    }
                }
                layer.record_of[o as usize] = r;
            }
            layer.records[r as usize].members.extend(members);
        }
        let new_obs = clusters.assignments.len();
        let base = self.pts.len() - new_obs;
        outcome.assignments = (base..self.pts.len())
            .map(|o| {
                let r = layer.record_of[o];
                let status = AssignmentStatus::of(created.contains(&r), absorbed_into.contains(&r));
                Assignment {
                    defect_id: layer.records[r as usize].id.clone(),
                    status,
                }
            })
            .collect();
        let mut ids: Vec<String> = touched
            .into_iter()
            .filter(|r| layer.records[*r as usize].merged_into.is_none())
            .map(|r| layer.records[r as usize].id.clone())
            .collect();
        ids.sort_unstable();
        ids.dedup();
        outcome.touched = ids;
        outcome.revived.sort_unstable();
        outcome
    }

    /// Moves every member of defect `from` into `into` and points `from` at it.
    fn absorb(&mut self, from: u32, into: u32) {
        let members = std::mem::take(&mut self.defects[from as usize].members);
        for &o in &members {
            self.defect_of[o as usize] = into;
        }
        self.defects[into as usize].members.extend(members);
        self.defects[from as usize].merged_into = Some(into);
    }

    fn resolve_index(&self, mut d: u32) -> u32 {
        while let Some(n) = self.defects[d as usize].merged_into {
            d = n;
        }
        d
    }

    /// The live defect an id denotes, following merges; `None` for an unknown id.
    pub fn resolve(&self, id: &str) -> Option<&str> {
        if let Some(l) = &self.split {
            let r = l.resolve(*l.by_id.get(id)?);
            return Some(&l.records[r as usize].id);
        }
        let d = *self.by_id.get(id)?;
        Some(&self.defects[self.resolve_index(d) as usize].id)
    }

    /// The defect id of observation `i`.
    pub fn defect_of(&self, i: u32) -> &str {
        self.defect_of_point(self.point_of(i))
    }

    /// The observations (insertion indices, ascending) of a live defect.
    pub fn members(&self, id: &str) -> Option<Vec<u32>> {
        let points: &[u32] = if let Some(l) = &self.split {
            let r = l.resolve(*l.by_id.get(id)?);
            &l.records[r as usize].members
        } else {
            let d = self.resolve_index(*self.by_id.get(id)?);
            &self.defects[d as usize].members
        };
        let mut out: Vec<u32> = points
            .iter()
            .map(|&p| self.obs_of_point[p as usize])
            .collect();
        if points.iter().any(|&p| self.hosted[p as usize] > 0) {
            let mine: HashSet<u32> = points.iter().copied().collect();
            out.extend((0..self.obs.len() as u32).filter(|&i| {
                self.obs[i as usize] & ABSORBED != 0 && mine.contains(&self.point_of(i))
            }));
        }
        out.sort_unstable();
        Some(out)
    }

    /// Ids of the live (not merged) defects, oldest first.
    pub fn live_defects(&self) -> Box<dyn Iterator<Item = &str> + '_> {
        if let Some(l) = &self.split {
            return Box::new(
                l.records
                    .iter()
                    .filter(|r| r.merged_into.is_none() && !r.members.is_empty())
                    .map(|r| r.id.as_str()),
            );
        }
        Box::new(
            self.defects
                .iter()
                .filter(|d| d.merged_into.is_none())
                .map(|d| d.id.as_str()),
        )
    }

    /// One label per observation (a live defect's index): the partition, for comparison
    /// with the batch algorithm.
    pub fn labels(&self) -> Vec<u32> {
        let of_point: Vec<u32> = if let Some(l) = &self.split {
            l.record_of.clone()
        } else {
            (0..self.pts.len() as u32)
                .map(|i| self.resolve_index(self.defect_of[i as usize]))
                .collect()
        };
        (0..self.obs.len() as u32)
            .map(|i| of_point[self.point_of(i) as usize])
            .collect()
    }

    /// What each indexed observation is now (every observation, below saturation).
    pub fn kinds(&self) -> Vec<PointKind> {
        (0..self.pts.len())
            .map(|i| {
                if self.core[i] {
                    PointKind::Core
                } else if self.anchor[i] != NONE {
                    PointKind::Border
                } else {
                    PointKind::Noise
                }
            })
            .collect()
    }
}

/// Numbers for reports, one per (UAV, report key), for the split ([`SplitSighting::report`]:
/// only which sightings share a number counts).
#[derive(Default)]
struct ReportNumbers<'a>(HashMap<(&'a str, &'a str), u32>);

impl<'a> ReportNumbers<'a> {
    fn of(&mut self, uav: &'a str, report_key: &'a str) -> u32 {
        let next = self.0.len() as u32;
        *self.0.entry((uav, report_key)).or_insert(next)
    }
}

/// The partition [`FleetClustering`] reaches on these sightings, computed in one batch:
/// grouped DBSCAN, then, with `split`, each cluster split as the incremental engine splits
/// it (from the same radians its index keeps). The reference the engine is tested against.
pub fn batch_partition(
    sightings: &[Sighting],
    params: DbscanParams,
    split: Option<&SplitParams>,
) -> Result<Vec<u32>, DbscanError> {
    let pts: Vec<LatLon> = sightings.iter().map(|s| s.at).collect();
    let groups: Vec<u32> = sightings.iter().map(|s| s.group).collect();
    let clusters = crate::dbscan::dbscan_haversine_grouped(&pts, Some(&groups), params)?.labels;
    let Some(split) = split else {
        return Ok(clusters);
    };
    let mut reports = ReportNumbers::default();
    let parts: Vec<SplitSighting> = sightings
        .iter()
        .map(|s| SplitSighting {
            at: LatLon::new(
                s.at.lat_deg.to_radians().to_degrees(),
                s.at.lon_deg.to_radians().to_degrees(),
            ),
            sigma_m: s.sigma_m,
            module: s.module,
            report: Some(reports.of(&s.key.uav, &s.key.report_key)),
        })
        .collect();
    Ok(crate::split::split_clusters(&parts, &clusters, split))
}
