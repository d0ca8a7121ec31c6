//! The camera model: pinhole intrinsics with Brown–Conrady radial-tangential distortion,
//! the UAV pose and gimbal angles to a camera-to-NED rotation, and the projection of a pixel
//! to WGS84 (ground plane at the site's elevation, or a tilted module plane) and back.
//!
//! Frames and conventions:
//! - **camera**: x right, y down, z along the optical axis (OpenCV);
//! - **body / gimbal**: x forward, y right, z down (aerospace); angles in degrees;
//! - **NED**: north, east, down at the camera; the UAV's yaw (heading) is from north towards
//!   east, pitch nose-up positive, roll right-wing-down positive (Z-Y-X order);
//! - **gimbal** angles are relative to the body, same order; gimbal pitch −90° looks
//!   straight down (DJI's convention).
//!
//! The ground is the plane `altitude_agl_m` below the camera (flat-earth within the frame, a
//! few metres across); the WGS84 position comes from the exact ENU frame at the camera.

use pvfleet_core::geodesy::{Enu, EnuFrame, Geodetic, LatLon};

/// A 3-vector.
pub type Vec3 = [f64; 3];
/// A 3 × 3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

/// Matrix × vector.
pub fn mul_v(m: &Mat3, v: Vec3) -> Vec3 {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

/// Matrix × matrix.
pub fn mul_m(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// Transpose (the inverse of a rotation).
pub fn transpose(m: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in m.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            r[j][i] = *v;
        }
    }
    r
}

/// Dot product.
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Cross product.
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Unit vector.
pub fn normalise(v: Vec3) -> Vec3 {
    let n = dot(v, v).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

/// The Z-Y-X (yaw, pitch, roll) rotation, degrees: body (x forward, y right, z down) to the
/// parent frame.
pub fn zyx(yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> Mat3 {
    let (sy, cy) = yaw_deg.to_radians().sin_cos();
    let (sp, cp) = pitch_deg.to_radians().sin_cos();
    let (sr, cr) = roll_deg.to_radians().sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// Camera axes (x right, y down, z optical) in the gimbal frame (x forward, y right, z down).
const CAM_TO_GIMBAL: Mat3 = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

/// Pinhole intrinsics with Brown–Conrady distortion (OpenCV's k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal lengths, px.
    pub fx: f64,
    /// See `fx`.
    pub fy: f64,
    /// Principal point, px.
    pub cx: f64,
    /// See `cx`.
    pub cy: f64,
    /// Radial distortion.
    pub k1: f64,
    /// See `k1`.
    pub k2: f64,
    /// See `k1`.
    pub k3: f64,
    /// Tangential distortion.
    pub p1: f64,
    /// See `p1`.
    pub p2: f64,
}

impl Intrinsics {
    /// A distortion-free camera from its focal length and pixel pitch.
    pub fn ideal(width: u32, height: u32, focal_mm: f64, pixel_um: f64) -> Self {
        let f = focal_mm * 1000.0 / pixel_um;
        Intrinsics {
            width,
            height,
            fx: f,
            fy: f,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            k1: 0.0,
            k2: 0.0,
            k3: 0.0,
            p1: 0.0,
            p2: 0.0,
        }
    }

    /// The DJI H20T's radiometric thermal camera: 640 × 512, 13.5 mm, 12 µm pixels (DJI's
    /// specification; distortion not published: calibrate per unit and set it).
    pub fn h20t_thermal() -> Self {
        Self::ideal(640, 512, 13.5, 12.0)
    }

    /// The DJI H20T's wide camera: 4056 × 3040, 4.5 mm, 1.55 µm pixels (DJI's specification;
    /// calibrate the distortion per unit).
    pub fn h20t_wide() -> Self {
        Self::ideal(4056, 3040, 4.5, 1.55)
    }

    /// Normalised (undistorted) image coordinates → distorted ones.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2 + self.k3 * r2 * r2 * r2;
        (
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Distorted normalised coordinates → undistorted (fixed-point iteration, as OpenCV's
    /// `undistortPoints`; converges for the mild distortion of survey lenses).
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let (dx, dy) = self.distort(x, y);
            let (ex, ey) = (dx - xd, dy - yd);
            x -= ex;
            y -= ey;
            if ex.abs() < 1e-14 && ey.abs() < 1e-14 {
                break;
            }
        }
        (x, y)
    }

    /// Pixel (u right, v down) → unit ray in the camera frame.
    pub fn ray(&self, u: f64, v: f64) -> Vec3 {
        let (x, y) = self.undistort((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        normalise([x, y, 1.0])
    }

    /// A direction in the camera frame → pixel, or `None` behind the camera.
    pub fn pixel(&self, d: Vec3) -> Option<(f64, f64)> {
        if d[2] <= 1e-12 {
            return None;
        }
        let (x, y) = self.distort(d[0] / d[2], d[1] / d[2]);
        Some((self.cx + self.fx * x, self.cy + self.fy * y))
    }
}

/// Where the UAV is and how it is turned, and where its gimbal points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Position (RTK), degrees.
    pub lat_deg: f64,
    /// See `lat_deg`.
    pub lon_deg: f64,
    /// Height above the WGS84 ellipsoid, m.
    pub h_ellipsoid_m: f64,
    /// Height above the ground (or the module plane's reference), m.
    pub altitude_agl_m: f64,
    /// UAV attitude, degrees.
    pub roll_deg: f64,
    /// See `roll_deg`.
    pub pitch_deg: f64,
    /// Heading from north towards east, degrees.
    pub yaw_deg: f64,
    /// Gimbal angles relative to the body, degrees (pitch −90 = nadir).
    pub gimbal_pitch_deg: f64,
    /// See `gimbal_pitch_deg`.
    pub gimbal_yaw_deg: f64,
    /// See `gimbal_pitch_deg`.
    pub gimbal_roll_deg: f64,
}

impl Pose {
    /// Level flight heading north at `at`, camera straight down (gimbal pitch −90°),
    /// `agl_m` above the ground whose ellipsoidal height is `ground_h_m`.
    pub fn nadir(at: LatLon, ground_h_m: f64, agl_m: f64) -> Pose {
        Pose {
            lat_deg: at.lat_deg,
            lon_deg: at.lon_deg,
            h_ellipsoid_m: ground_h_m + agl_m,
            altitude_agl_m: agl_m,
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
            gimbal_pitch_deg: -90.0,
            gimbal_yaw_deg: 0.0,
            gimbal_roll_deg: 0.0,
        }
    }

    /// Body → NED.
    pub fn body_to_ned(&self) -> Mat3 {
        zyx(self.yaw_deg, self.pitch_deg, self.roll_deg)
    }

    /// Camera → NED: body × gimbal × camera axes.
    pub fn camera_to_ned(&self) -> Mat3 {
        let gimbal = zyx(
            self.gimbal_yaw_deg,
            self.gimbal_pitch_deg,
            self.gimbal_roll_deg,
        );
        mul_m(&mul_m(&self.body_to_ned(), &gimbal), &CAM_TO_GIMBAL)
    }

    fn enu(&self) -> EnuFrame {
        EnuFrame::new(Geodetic {
            lat_deg: self.lat_deg,
            lon_deg: self.lon_deg,
            h_m: self.h_ellipsoid_m,
        })
    }
}

/// A plane in the NED frame at the camera: a point on it and its normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// A point, metres north, east, down of the camera.
    pub point: Vec3,
    /// Its normal (any length).
    pub normal: Vec3,
}

impl Plane {
    /// The level ground `agl_m` below the camera.
    pub fn ground(agl_m: f64) -> Plane {
        Plane {
            point: [0.0, 0.0, agl_m],
            normal: [0.0, 0.0, 1.0],
        }
    }

    /// A module plane through the point `agl_m` below the camera, tilted `tilt_deg` from
    /// level and facing `azimuth_deg` (from north towards east; 180 = facing south).
    pub fn tilted(agl_m: f64, tilt_deg: f64, azimuth_deg: f64) -> Plane {
        let (st, ct) = tilt_deg.to_radians().sin_cos();
        let (sa, ca) = azimuth_deg.to_radians().sin_cos();
        // The upward normal leans towards the facing direction.
        Plane {
            point: [0.0, 0.0, agl_m],
            normal: [st * ca, st * sa, -ct],
        }
    }
}

/// Where a pixel's ray meets `plane`: metres north, east, down of the camera; `None` when
/// the ray runs away from it.
pub fn intersect(cam: &Intrinsics, pose: &Pose, u: f64, v: f64, plane: &Plane) -> Option<Vec3> {
    let d = mul_v(&pose.camera_to_ned(), cam.ray(u, v));
    let denom = dot(d, plane.normal);
    if denom.abs() < 1e-12 {
        return None;
    }
    let t = dot(plane.point, plane.normal) / denom;
    (t > 0.0).then(|| [d[0] * t, d[1] * t, d[2] * t])
}

/// A pixel → WGS84 on the level ground below the camera.
pub fn pixel_to_wgs84(cam: &Intrinsics, pose: &Pose, u: f64, v: f64) -> Option<LatLon> {
    pixel_to_wgs84_on(cam, pose, u, v, &Plane::ground(pose.altitude_agl_m))
}

/// A pixel → WGS84 on `plane`.
pub fn pixel_to_wgs84_on(
    cam: &Intrinsics,
    pose: &Pose,
    u: f64,
    v: f64,
    plane: &Plane,
) -> Option<LatLon> {
    let ned = intersect(cam, pose, u, v, plane)?;
    let g = pose.enu().enu_to_geodetic(Enu {
        e_m: ned[1],
        n_m: ned[0],
        u_m: -ned[2],
    });
    Some(LatLon::new(g.lat_deg, g.lon_deg))
}

/// A ground point (WGS84, on the level ground below the camera) → pixel, or `None` behind
/// the camera. The inverse of [`pixel_to_wgs84`].
pub fn wgs84_to_pixel(cam: &Intrinsics, pose: &Pose, p: LatLon) -> Option<(f64, f64)> {
    let frame = pose.enu();
    // The ground point's height: the ground plane's, at the point's horizontal position.
    let mut q = frame.geodetic_to_enu(Geodetic {
        lat_deg: p.lat_deg,
        lon_deg: p.lon_deg,
        h_m: pose.h_ellipsoid_m - pose.altitude_agl_m,
    });
    q.u_m = -pose.altitude_agl_m;
    let ned = [q.n_m, q.e_m, -q.u_m];
    cam.pixel(mul_v(&transpose(&pose.camera_to_ned()), ned))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use pvfleet_core::geodesy::haversine_m;

    pub fn nadir() -> Pose {
        Pose::nadir(LatLon::new(49.4072, 26.9841), 310.0, 10.0)
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn the_principal_point_at_nadir_is_below_the_camera() {
        let cam = Intrinsics::h20t_thermal();
        let p = pixel_to_wgs84(&cam, &nadir(), cam.cx, cam.cy).unwrap();
        assert!(haversine_m(p, LatLon::new(49.4072, 26.9841)) < 1e-6);
    }

    #[test]
    fn at_nadir_heading_north_image_up_is_north_and_right_is_east() {
        // 10 m up, fx = 1125 px: 112.5 px is 1 m on the ground.
        let cam = Intrinsics::h20t_thermal();
        let ned = intersect(&cam, &nadir(), cam.cx, cam.cy - 112.5, &Plane::ground(10.0)).unwrap();
        assert!(
            close(ned[0], 1.0, 1e-9) && close(ned[1], 0.0, 1e-9),
            "{ned:?}"
        );
        let ned = intersect(&cam, &nadir(), cam.cx + 112.5, cam.cy, &Plane::ground(10.0)).unwrap();
        assert!(
            close(ned[0], 0.0, 1e-9) && close(ned[1], 1.0, 1e-9),
            "{ned:?}"
        );
    }

    #[test]
    fn a_45_degree_oblique_look_lands_altitude_metres_ahead() {
        let cam = Intrinsics::h20t_thermal();
        let pose = Pose {
            gimbal_pitch_deg: -45.0,
            ..nadir()
        };
        let ned = intersect(&cam, &pose, cam.cx, cam.cy, &Plane::ground(10.0)).unwrap();
        assert!(
            close(ned[0], 10.0, 1e-9) && close(ned[1], 0.0, 1e-9),
            "{ned:?}"
        );
    }

    #[test]
    fn yaw_turns_the_footprint_and_roll_shifts_it() {
        let cam = Intrinsics::h20t_thermal();
        // Heading east, oblique 45°: the centre lands 10 m east.
        let east = Pose {
            yaw_deg: 90.0,
            gimbal_pitch_deg: -45.0,
            ..nadir()
        };
        let ned = intersect(&cam, &east, cam.cx, cam.cy, &Plane::ground(10.0)).unwrap();
        assert!(
            close(ned[0], 0.0, 1e-9) && close(ned[1], 10.0, 1e-9),
            "{ned:?}"
        );
        // A nadir camera locked to the body, rolled 10° right wing down: the body's down
        // axis swings to the left (west, heading north), 10 m × tan 10° on the ground.
        let rolled = Pose {
            roll_deg: 10.0,
            ..nadir()
        };
        let ned = intersect(&cam, &rolled, cam.cx, cam.cy, &Plane::ground(10.0)).unwrap();
        let expect = -10.0 * 10f64.to_radians().tan();
        assert!(
            close(ned[1], expect, 1e-9) && close(ned[0], 0.0, 1e-9),
            "{ned:?}"
        );
    }

    #[test]
    fn a_tilted_module_plane_meets_the_ray_where_geometry_says() {
        let cam = Intrinsics::h20t_thermal();
        // Modules tilted 30° facing south, the plane through the point 10 m below. The
        // nadir ray meets it at that point; a ray 1 m north on level ground meets the
        // plane, which rises towards the north, higher (closer to the camera).
        let plane = Plane::tilted(10.0, 30.0, 180.0);
        let c = intersect(&cam, &nadir(), cam.cx, cam.cy, &plane).unwrap();
        assert!(close(c[2], 10.0, 1e-9));
        let n = intersect(&cam, &nadir(), cam.cx, cam.cy - 112.5, &plane).unwrap();
        // Down along the ray: d = 10 − north·tan 30°, north = d/10.
        let d = 10.0 / (1.0 + 30f64.to_radians().tan() / 10.0);
        assert!(close(n[2], d, 1e-9) && close(n[0], d / 10.0, 1e-9), "{n:?}");
    }

    #[test]
    fn pixels_round_trip_through_the_ground_with_distortion() {
        let mut cam = Intrinsics::h20t_thermal();
        cam.k1 = -0.12;
        cam.k2 = 0.05;
        cam.p1 = 0.001;
        cam.p2 = -0.0005;
        let pose = Pose {
            roll_deg: 2.0,
            pitch_deg: -3.0,
            yaw_deg: 37.0,
            gimbal_pitch_deg: -80.0,
            gimbal_yaw_deg: 5.0,
            ..nadir()
        };
        for (u, v) in [
            (0.0, 0.0),
            (639.0, 511.0),
            (100.0, 400.0),
            (320.0, 256.0),
            (600.0, 30.0),
        ] {
            let p = pixel_to_wgs84(&cam, &pose, u, v).unwrap();
            let (u2, v2) = wgs84_to_pixel(&cam, &pose, p).unwrap();
            assert!(
                close(u, u2, 1e-6) && close(v, v2, 1e-6),
                "({u}, {v}) → ({u2}, {v2})"
            );
        }
    }

    #[test]
    fn a_ray_above_the_horizon_never_meets_the_ground() {
        let cam = Intrinsics::h20t_thermal();
        let up = Pose {
            gimbal_pitch_deg: 20.0,
            ..nadir()
        };
        assert!(pixel_to_wgs84(&cam, &up, cam.cx, cam.cy).is_none());
    }
}
