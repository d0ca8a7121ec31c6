//! Geodesy on WGS84: haversine distance, geodetic ↔ ECEF ↔ local ENU, destination points,
//! polygon area and centroid in a local frame.
//!
//! Conventions, everywhere in this module: angles in degrees unless a name says `_rad`,
//! distances in metres, positions as [`LatLon`] (latitude first, as the v1 report does).
//! Spherical formulas (haversine, destination) use the mean Earth radius
//! [`MEAN_EARTH_RADIUS_M`]; ellipsoidal ones (ECEF, ENU) use the WGS84 ellipsoid exactly.

use serde::{Deserialize, Serialize};

/// Mean Earth radius R₁ = (2a + b) / 3 of WGS84, in metres (IUGG). scikit-learn's haversine
/// is unit-sphere, so `eps_rad = eps_m / MEAN_EARTH_RADIUS_M` makes both agree.
pub const MEAN_EARTH_RADIUS_M: f64 = 6_371_008.8;
/// WGS84 semi-major axis a, metres.
pub const WGS84_A_M: f64 = 6_378_137.0;
/// WGS84 flattening f.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS84 first eccentricity squared e² = f (2 − f).
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// A WGS84 position in degrees, latitude first (the v1 report's `[lat, lon]` order).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatLon {
    /// Latitude in degrees, [-90, 90].
    pub lat_deg: f64,
    /// Longitude in degrees, [-180, 180].
    pub lon_deg: f64,
}

impl LatLon {
    /// A position from latitude and longitude in degrees.
    pub const fn new(lat_deg: f64, lon_deg: f64) -> Self {
        Self { lat_deg, lon_deg }
    }
}

/// A WGS84 geodetic position: latitude and longitude in degrees, ellipsoidal height in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geodetic {
    /// Latitude in degrees.
    pub lat_deg: f64,
    /// Longitude in degrees.
    pub lon_deg: f64,
    /// Height above the WGS84 ellipsoid, metres.
    pub h_m: f64,
}

/// Earth-centred, Earth-fixed coordinates in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ecef {
    /// Towards (0°N, 0°E), metres.
    pub x_m: f64,
    /// Towards (0°N, 90°E), metres.
    pub y_m: f64,
    /// Towards the north pole, metres.
    pub z_m: f64,
}

/// Local east-north-up coordinates in metres, relative to an origin on the ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Enu {
    /// East, metres.
    pub e_m: f64,
    /// North, metres.
    pub n_m: f64,
    /// Up (along the ellipsoid normal at the origin), metres.
    pub u_m: f64,
}

/// Wraps a longitude difference or value in degrees into [-180, 180).
pub fn wrap_lon_deg(lon_deg: f64) -> f64 {
    // The common cases without a division: already in range, or one turn out.
    if (-180.0..180.0).contains(&lon_deg) {
        return lon_deg;
    }
    if (180.0..540.0).contains(&lon_deg) {
        return lon_deg - 360.0;
    }
    if (-540.0..-180.0).contains(&lon_deg) {
        return lon_deg + 360.0;
    }
    let w = (lon_deg + 180.0).rem_euclid(360.0) - 180.0;
    if w.is_finite() {
        w
    } else {
        lon_deg
    }
}

/// Great-circle distance in metres between two WGS84 positions by the haversine formula on
/// the mean Earth radius (the paper's equation for d_ij).
///
/// ```
/// use pvfleet_core::geodesy::{haversine_m, LatLon};
/// let d = haversine_m(LatLon::new(0.0, 0.0), LatLon::new(0.0, 1.0));
/// assert!((d - 111_195.08).abs() < 0.01);
/// ```
pub fn haversine_m(a: LatLon, b: LatLon) -> f64 {
    MEAN_EARTH_RADIUS_M * central_angle_rad(a, b)
}

/// The central angle between two positions in radians (haversine, numerically stable form).
pub fn central_angle_rad(a: LatLon, b: LatLon) -> f64 {
    let (p1, p2) = (a.lat_deg.to_radians(), b.lat_deg.to_radians());
    let dp = p2 - p1;
    let dl = (b.lon_deg - a.lon_deg).to_radians();
    let h = (dp * 0.5).sin().powi(2) + p1.cos() * p2.cos() * (dl * 0.5).sin().powi(2);
    2.0 * h.sqrt().min(1.0).asin()
}

/// Initial bearing from `a` to `b` in degrees clockwise from north, [0, 360), on the sphere.
pub fn initial_bearing_deg(a: LatLon, b: LatLon) -> f64 {
    let (p1, p2) = (a.lat_deg.to_radians(), b.lat_deg.to_radians());
    let dl = (b.lon_deg - a.lon_deg).to_radians();
    let y = dl.sin() * p2.cos();
    let x = p1.cos() * p2.sin() - p1.sin() * p2.cos() * dl.cos();
    y.atan2(x).to_degrees().rem_euclid(360.0)
}

/// The point reached from `start` after `distance_m` metres along the great circle that
/// leaves it at `bearing_deg` (degrees clockwise from north), on the mean-radius sphere.
///
/// ```
/// use pvfleet_core::geodesy::{destination, haversine_m, LatLon};
/// let a = LatLon::new(49.407251, 26.984173);
/// let b = destination(a, 30.0, 25.0);
/// assert!((haversine_m(a, b) - 25.0).abs() < 1e-6);
/// ```
pub fn destination(start: LatLon, bearing_deg: f64, distance_m: f64) -> LatLon {
    let d = distance_m / MEAN_EARTH_RADIUS_M;
    let th = bearing_deg.to_radians();
    let p1 = start.lat_deg.to_radians();
    let l1 = start.lon_deg.to_radians();
    let sin_p2 = (p1.sin() * d.cos() + p1.cos() * d.sin() * th.cos()).clamp(-1.0, 1.0);
    let p2 = sin_p2.asin();
    let l2 = l1 + (th.sin() * d.sin() * p1.cos()).atan2(d.cos() - p1.sin() * sin_p2);
    LatLon::new(p2.to_degrees(), wrap_lon_deg(l2.to_degrees()))
}

/// WGS84 geodetic → ECEF (exact closed form).
pub fn geodetic_to_ecef(g: Geodetic) -> Ecef {
    let (sp, cp) = g.lat_deg.to_radians().sin_cos();
    let (sl, cl) = g.lon_deg.to_radians().sin_cos();
    let n = WGS84_A_M / (1.0 - WGS84_E2 * sp * sp).sqrt();
    Ecef {
        x_m: (n + g.h_m) * cp * cl,
        y_m: (n + g.h_m) * cp * sl,
        z_m: (n * (1.0 - WGS84_E2) + g.h_m) * sp,
    }
}

/// ECEF → WGS84 geodetic. Bowring's starting value refined by Newton-like fixed-point
/// iteration to machine precision; the height uses the form that stays exact at the poles.
pub fn ecef_to_geodetic(e: Ecef) -> Geodetic {
    let a = WGS84_A_M;
    let b = a * (1.0 - WGS84_F);
    let ep2 = (a * a - b * b) / (b * b);
    let p = e.x_m.hypot(e.y_m);
    let lon = e.y_m.atan2(e.x_m);
    // Bowring (1976) initial parametric latitude.
    let theta = (e.z_m * a).atan2(p * b);
    let (st, ct) = theta.sin_cos();
    let mut lat = (e.z_m + ep2 * b * st * st * st).atan2(p - WGS84_E2 * a * ct * ct * ct);
    for _ in 0..4 {
        let sp = lat.sin();
        let n = a / (1.0 - WGS84_E2 * sp * sp).sqrt();
        let next = (e.z_m + WGS84_E2 * n * sp).atan2(p);
        if (next - lat).abs() < 1e-15 {
            lat = next;
            break;
        }
        lat = next;
    }
    let (sp, cp) = lat.sin_cos();
    let h = p * cp + e.z_m * sp - a * (1.0 - WGS84_E2 * sp * sp).sqrt();
    Geodetic {
        lat_deg: lat.to_degrees(),
        lon_deg: lon.to_degrees(),
        h_m: h,
    }
}

/// The rotation between ECEF and the local ENU frame at a geodetic origin.
#[derive(Debug, Clone, Copy)]
pub struct EnuFrame {
    origin: Ecef,
    sin_lat: f64,
    cos_lat: f64,
    sin_lon: f64,
    cos_lon: f64,
}

impl EnuFrame {
    /// The ENU frame whose origin is `origin` (up along its ellipsoid normal).
    pub fn new(origin: Geodetic) -> Self {
        let (sin_lat, cos_lat) = origin.lat_deg.to_radians().sin_cos();
        let (sin_lon, cos_lon) = origin.lon_deg.to_radians().sin_cos();
        Self {
            origin: geodetic_to_ecef(origin),
            sin_lat,
            cos_lat,
            sin_lon,
            cos_lon,
        }
    }

    /// ECEF → ENU in this frame.
    pub fn ecef_to_enu(&self, p: Ecef) -> Enu {
        let dx = p.x_m - self.origin.x_m;
        let dy = p.y_m - self.origin.y_m;
        let dz = p.z_m - self.origin.z_m;
        Enu {
            e_m: -self.sin_lon * dx + self.cos_lon * dy,
            n_m: -self.sin_lat * self.cos_lon * dx - self.sin_lat * self.sin_lon * dy
                + self.cos_lat * dz,
            u_m: self.cos_lat * self.cos_lon * dx
                + self.cos_lat * self.sin_lon * dy
                + self.sin_lat * dz,
        }
    }

    /// ENU in this frame → ECEF.
    pub fn enu_to_ecef(&self, q: Enu) -> Ecef {
        let (e, n, u) = (q.e_m, q.n_m, q.u_m);
        Ecef {
            x_m: self.origin.x_m - self.sin_lon * e - self.sin_lat * self.cos_lon * n
                + self.cos_lat * self.cos_lon * u,
            y_m: self.origin.y_m + self.cos_lon * e - self.sin_lat * self.sin_lon * n
                + self.cos_lat * self.sin_lon * u,
            z_m: self.origin.z_m + self.cos_lat * n + self.sin_lat * u,
        }
    }

    /// Geodetic → ENU in this frame.
    pub fn geodetic_to_enu(&self, g: Geodetic) -> Enu {
        self.ecef_to_enu(geodetic_to_ecef(g))
    }

    /// ENU in this frame → geodetic.
    pub fn enu_to_geodetic(&self, q: Enu) -> Geodetic {
        ecef_to_geodetic(self.enu_to_ecef(q))
    }
}

fn ring_to_enu(ring: &[LatLon]) -> (EnuFrame, Vec<(f64, f64)>) {
    let o = ring[0];
    let frame = EnuFrame::new(Geodetic {
        lat_deg: o.lat_deg,
        lon_deg: o.lon_deg,
        h_m: 0.0,
    });
    let pts = ring
        .iter()
        .map(|p| {
            let q = frame.geodetic_to_enu(Geodetic {
                lat_deg: p.lat_deg,
                lon_deg: p.lon_deg,
                h_m: 0.0,
            });
            (q.e_m, q.n_m)
        })
        .collect();
    (frame, pts)
}

/// Signed shoelace area and area centroid of a planar ring (open or closed), in its units.
pub fn planar_area_centroid(pts: &[(f64, f64)]) -> (f64, (f64, f64)) {
    let n = pts.len();
    if n == 0 {
        return (0.0, (0.0, 0.0));
    }
    // Shift to the first vertex so large coordinates do not cancel.
    let (x0, y0) = pts[0];
    let (mut a2, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let (xi, yi) = (pts[i].0 - x0, pts[i].1 - y0);
        let (xj, yj) = (pts[(i + 1) % n].0 - x0, pts[(i + 1) % n].1 - y0);
        let cross = xi * yj - xj * yi;
        a2 += cross;
        cx += (xi + xj) * cross;
        cy += (yi + yj) * cross;
    }
    if a2.abs() < 1e-18 {
        let mx = pts.iter().map(|p| p.0).sum::<f64>() / n as f64;
        let my = pts.iter().map(|p| p.1).sum::<f64>() / n as f64;
        return (0.0, (mx, my));
    }
    (a2 * 0.5, (x0 + cx / (3.0 * a2), y0 + cy / (3.0 * a2)))
}

/// Area in m² of a WGS84 polygon ring ([lat, lon] vertices, open or closed), computed in the
/// local ENU frame at its first vertex. Exact for the small polygons of PV defects (the
/// frame's planar error grows with the square of the polygon's size over the Earth radius).
pub fn polygon_area_m2(ring: &[LatLon]) -> f64 {
    if ring.len() < 3 {
        return 0.0;
    }
    let (_, pts) = ring_to_enu(ring);
    planar_area_centroid(&pts).0.abs()
}

/// Whether `p` lies inside a WGS84 ring ([lat, lon] vertices, open or closed): even-odd ray
/// casting in degrees, for rings up to a few hundred metres across (camera footprints,
/// coverage strips), where the plate carrée is straight enough. Not for rings that cross
/// the antimeridian or a pole.
pub fn ring_contains(ring: &[LatLon], p: LatLon) -> bool {
    let (x, y) = (p.lon_deg, p.lat_deg);
    let mut inside = false;
    let n = ring.len();
    for i in 0..n {
        let (a, b) = (ring[i], ring[(i + 1) % n]);
        let (xa, ya, xb, yb) = (a.lon_deg, a.lat_deg, b.lon_deg, b.lat_deg);
        if (ya > y) != (yb > y) && x < (xb - xa) * (y - ya) / (yb - ya) + xa {
            inside = !inside;
        }
    }
    inside
}

/// Area centroid of a WGS84 polygon ring ([lat, lon] vertices, open or closed), computed in
/// the local ENU frame at its first vertex and mapped back to WGS84. A degenerate ring gives
/// the mean of its vertices.
pub fn polygon_centroid(ring: &[LatLon]) -> Option<LatLon> {
    if ring.is_empty() {
        return None;
    }
    let (frame, pts) = ring_to_enu(ring);
    let (_, (e, n)) = planar_area_centroid(&pts);
    let g = frame.enu_to_geodetic(Enu {
        e_m: e,
        n_m: n,
        u_m: 0.0,
    });
    Some(LatLon::new(g.lat_deg, wrap_lon_deg(g.lon_deg)))
}

/// A fast local planar frame around an anchor, for metre-scale work (hulls, centroids,
/// validation) where calling the full ENU chain per vertex would cost too much.
///
/// Away from the poles (|lat| < 80°) it is an equirectangular projection at the anchor
/// (x east = R cosφ₀ Δλ, y north = R Δφ, Δλ wrapped so the antimeridian is seamless); its
/// inverse is exact. Near the poles it is the azimuthal equidistant projection about the
/// anchor, which has no singularity at the pole. Both are accurate to well under a millimetre
/// over the tens of metres a defect spans.
#[derive(Debug, Clone, Copy)]
pub struct LocalFrame {
    anchor: LatLon,
    kind: LocalFrameKind,
}

#[derive(Debug, Clone, Copy)]
enum LocalFrameKind {
    Equirectangular {
        m_per_deg_lat: f64,
        m_per_deg_lon: f64,
    },
    AzimuthalEquidistant,
}

impl LocalFrame {
    /// A local frame centred on `anchor`.
    pub fn new(anchor: LatLon) -> Self {
        let kind = if anchor.lat_deg.abs() < 80.0 {
            let m_per_deg_lat = MEAN_EARTH_RADIUS_M.to_radians();
            LocalFrameKind::Equirectangular {
                m_per_deg_lat,
                m_per_deg_lon: m_per_deg_lat * anchor.lat_deg.to_radians().cos(),
            }
        } else {
            LocalFrameKind::AzimuthalEquidistant
        };
        Self { anchor, kind }
    }

    /// The frame's anchor.
    pub fn anchor(&self) -> LatLon {
        self.anchor
    }

    /// WGS84 → (x east, y north) in metres.
    pub fn to_local(&self, p: LatLon) -> (f64, f64) {
        match self.kind {
            LocalFrameKind::Equirectangular {
                m_per_deg_lat,
                m_per_deg_lon,
            } => (
                wrap_lon_deg(p.lon_deg - self.anchor.lon_deg) * m_per_deg_lon,
                (p.lat_deg - self.anchor.lat_deg) * m_per_deg_lat,
            ),
            LocalFrameKind::AzimuthalEquidistant => {
                let d = haversine_m(self.anchor, p);
                if d == 0.0 {
                    return (0.0, 0.0);
                }
                let (s, c) = initial_bearing_deg(self.anchor, p).to_radians().sin_cos();
                (d * s, d * c)
            }
        }
    }

    /// (x east, y north) in metres → WGS84.
    pub fn to_geo(&self, (x, y): (f64, f64)) -> LatLon {
        match self.kind {
            LocalFrameKind::Equirectangular {
                m_per_deg_lat,
                m_per_deg_lon,
            } => LatLon::new(
                self.anchor.lat_deg + y / m_per_deg_lat,
                wrap_lon_deg(self.anchor.lon_deg + x / m_per_deg_lon),
            ),
            LocalFrameKind::AzimuthalEquidistant => {
                let d = x.hypot(y);
                if d == 0.0 {
                    return self.anchor;
                }
                destination(self.anchor, x.atan2(y).to_degrees(), d)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ring_contains_its_inside_open_or_closed() {
        let c = LatLon::new(49.4, 26.98);
        let open: Vec<LatLon> = [45.0, 135.0, 225.0, 315.0]
            .iter()
            .map(|b| destination(c, *b, 10.0))
            .collect();
        let mut closed = open.clone();
        closed.push(open[0]);
        for ring in [&open, &closed] {
            assert!(ring_contains(ring, c));
            assert!(ring_contains(ring, destination(c, 0.0, 6.0)));
            assert!(!ring_contains(ring, destination(c, 0.0, 8.0)));
            assert!(!ring_contains(ring, destination(c, 90.0, 100.0)));
        }
        assert!(!ring_contains(&[], c));
    }
    use proptest::prelude::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn haversine_matches_published_reference_values() {
        // One degree of arc on the mean-radius sphere: 2πR/360.
        let one_deg = MEAN_EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        assert!(close(
            haversine_m(LatLon::new(0.0, 0.0), LatLon::new(0.0, 1.0)),
            one_deg,
            1e-6
        ));
        // Quarter meridian on the sphere: πR/2.
        let q = haversine_m(LatLon::new(0.0, 0.0), LatLon::new(90.0, 0.0));
        assert!(close(
            q,
            MEAN_EARTH_RADIUS_M * std::f64::consts::FRAC_PI_2,
            1e-6
        ));
        // Antipodes: πR. asin is ill-conditioned at 1, so the haversine loses about
        // √ε·R ≈ 0.1 m there; irrelevant at the metre scales pvfleet clusters at.
        let h = haversine_m(LatLon::new(10.0, 20.0), LatLon::new(-10.0, -160.0));
        assert!(close(h, MEAN_EARTH_RADIUS_M * std::f64::consts::PI, 0.5));
        // Rosetta Code's haversine task: Nashville BNA (36.12, -86.67) to LAX (33.94, -118.40)
        // is 2887.2599506071106 km with R = 6372.8 km; rescale to our radius.
        let bna_lax = haversine_m(LatLon::new(36.12, -86.67), LatLon::new(33.94, -118.40));
        let expected = 2_887_259.950_607_110_6 * MEAN_EARTH_RADIUS_M / 6_372_800.0;
        assert!(close(bna_lax, expected, 1e-3), "{bna_lax} vs {expected}");
    }

    #[test]
    fn haversine_across_antimeridian_and_pole() {
        let a = LatLon::new(0.0, 179.999_995);
        let b = LatLon::new(0.0, -179.999_995);
        let d = haversine_m(a, b);
        assert!(close(
            d,
            0.000_01_f64.to_radians() * MEAN_EARTH_RADIUS_M,
            1e-6
        ));
        // Two points 0.5 m from the north pole on opposite meridians are 1 m apart.
        let lat = 90.0 - (0.5 / MEAN_EARTH_RADIUS_M).to_degrees();
        let d = haversine_m(LatLon::new(lat, 0.0), LatLon::new(lat, 180.0));
        assert!(close(d, 1.0, 1e-6), "{d}");
    }

    #[test]
    fn ecef_reference_values() {
        // Equator/prime meridian is (a, 0, 0); the pole is (0, 0, b).
        let e = geodetic_to_ecef(Geodetic {
            lat_deg: 0.0,
            lon_deg: 0.0,
            h_m: 0.0,
        });
        assert!(close(e.x_m, WGS84_A_M, 1e-9) && close(e.y_m, 0.0, 1e-9));
        let p = geodetic_to_ecef(Geodetic {
            lat_deg: 90.0,
            lon_deg: 0.0,
            h_m: 0.0,
        });
        assert!(close(p.z_m, 6_356_752.314_245, 1e-5), "{}", p.z_m);
        // GPS textbook example (Misra & Enge): 45°N 45°E h=0 →
        // x = y = 3194419.145 m, z = 4487348.409 m.
        let m = geodetic_to_ecef(Geodetic {
            lat_deg: 45.0,
            lon_deg: 45.0,
            h_m: 0.0,
        });
        assert!(close(m.x_m, 3_194_419.145, 1e-3), "{}", m.x_m);
        assert!(close(m.y_m, 3_194_419.145, 1e-3));
        assert!(close(m.z_m, 4_487_348.409, 1e-3), "{}", m.z_m);
    }

    #[test]
    fn enu_axes_point_where_they_should() {
        let o = Geodetic {
            lat_deg: 49.4,
            lon_deg: 26.98,
            h_m: 300.0,
        };
        let f = EnuFrame::new(o);
        let north = destination(LatLon::new(o.lat_deg, o.lon_deg), 0.0, 100.0);
        let q = f.geodetic_to_enu(Geodetic {
            lat_deg: north.lat_deg,
            lon_deg: north.lon_deg,
            h_m: 300.0,
        });
        assert!(q.n_m > 99.0 && q.e_m.abs() < 1e-6, "{q:?}");
        let up = f.geodetic_to_enu(Geodetic { h_m: 310.0, ..o });
        assert!(close(up.u_m, 10.0, 1e-6) && close(up.e_m, 0.0, 1e-6));
    }

    #[test]
    fn area_and_centroid_of_a_module_footprint() {
        // A 2 m × 1 m rectangle laid out in the ENU frame of its first corner.
        let o = Geodetic {
            lat_deg: 49.407251,
            lon_deg: 26.984173,
            h_m: 0.0,
        };
        let f = EnuFrame::new(o);
        let corner = |e_m, n_m| {
            let g = f.enu_to_geodetic(Enu { e_m, n_m, u_m: 0.0 });
            LatLon::new(g.lat_deg, g.lon_deg)
        };
        let ring = [
            corner(0.0, 0.0),
            corner(2.0, 0.0),
            corner(2.0, 1.0),
            corner(0.0, 1.0),
        ];
        assert!(
            close(polygon_area_m2(&ring), 2.0, 1e-6),
            "{}",
            polygon_area_m2(&ring)
        );
        let cen = polygon_centroid(&ring).unwrap();
        assert!(haversine_m(cen, corner(1.0, 0.5)) < 1e-6);
        // Closed and open rings give the same area.
        let mut closed = ring.to_vec();
        closed.push(ring[0]);
        assert!(close(polygon_area_m2(&closed), 2.0, 1e-6));
    }

    proptest! {
        #[test]
        fn haversine_symmetric_and_triangle(
            a in (-90.0f64..90.0, -180.0f64..180.0),
            b in (-90.0f64..90.0, -180.0f64..180.0),
            c in (-90.0f64..90.0, -180.0f64..180.0),
        ) {
            let (a, b, c) = (LatLon::new(a.0, a.1), LatLon::new(b.0, b.1), LatLon::new(c.0, c.1));
            prop_assert!((haversine_m(a, b) - haversine_m(b, a)).abs() < 1e-6);
            prop_assert!(haversine_m(a, c) <= haversine_m(a, b) + haversine_m(b, c) + 1e-6);
            prop_assert!(haversine_m(a, a) == 0.0);
        }

        #[test]
        fn geodetic_ecef_round_trip_within_a_millimetre(
            lat in -90.0f64..=90.0, lon in -180.0f64..180.0, h in -500.0f64..20_000.0,
        ) {
            let g = Geodetic { lat_deg: lat, lon_deg: lon, h_m: h };
            let e = geodetic_to_ecef(g);
            let back = geodetic_to_ecef(ecef_to_geodetic(e));
            let err = ((back.x_m - e.x_m).powi(2) + (back.y_m - e.y_m).powi(2)
                + (back.z_m - e.z_m).powi(2)).sqrt();
            prop_assert!(err < 1e-3, "err {err} m at {g:?}");
            let g2 = ecef_to_geodetic(e);
            prop_assert!((g2.h_m - h).abs() < 1e-3);
        }

        #[test]
        fn enu_round_trip_within_a_millimetre(
            lat in -90.0f64..=90.0, lon in -180.0f64..180.0,
            e in -5_000.0f64..5_000.0, n in -5_000.0f64..5_000.0, u in -100.0f64..100.0,
        ) {
            let f = EnuFrame::new(Geodetic { lat_deg: lat, lon_deg: lon, h_m: 0.0 });
            let q = Enu { e_m: e, n_m: n, u_m: u };
            let back = f.geodetic_to_enu(f.enu_to_geodetic(q));
            let err = ((back.e_m - e).powi(2) + (back.n_m - n).powi(2) + (back.u_m - u).powi(2)).sqrt();
            prop_assert!(err < 1e-3, "err {err}");
        }

        #[test]
        fn wrap_lon_is_a_whole_number_of_turns_into_range(x in -2000.0f64..2000.0) {
            let w = wrap_lon_deg(x);
            prop_assert!((-180.0..180.0).contains(&w), "{x} -> {w}");
            let turns = (x - w) / 360.0;
            prop_assert!((turns - turns.round()).abs() < 1e-9);
        }

        #[test]
        fn destination_then_distance_and_bearing(
            lat in -89.0f64..89.0, lon in -180.0f64..180.0,
            brg in 0.0f64..360.0, dist in 0.01f64..50_000.0,
        ) {
            let a = LatLon::new(lat, lon);
            let b = destination(a, brg, dist);
            prop_assert!((haversine_m(a, b) - dist).abs() < 1e-3);
            prop_assert!(b.lon_deg >= -180.0 && b.lon_deg < 180.0);
        }

        #[test]
        fn local_frame_round_trip_and_distance(
            lat in -90.0f64..=90.0, lon in -180.0f64..180.0,
            brg in 0.0f64..360.0, dist in 0.0f64..20.0,
        ) {
            let a = LatLon::new(lat, lon);
            let f = LocalFrame::new(a);
            let b = destination(a, brg, dist);
            let xy = f.to_local(b);
            let back = f.to_geo(xy);
            prop_assert!(haversine_m(back, b) < 1e-3);
            // Metric to a millimetre at these scales, pole and antimeridian included.
            prop_assert!((xy.0.hypot(xy.1) - dist).abs() < 2e-3, "{xy:?} vs {dist}");
        }
    }
}
