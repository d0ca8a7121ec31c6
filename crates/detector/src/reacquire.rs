//! Adaptive re-acquisition (the paper's closed loop): a small, uncertain detection becomes a
//! candidate; its line of sight `c = R·K⁻¹·p` (normalised, in NED) and the Rodrigues rotation
//! that takes the optical axis onto `c` give the new camera attitude, decomposed into gimbal
//! pitch and yaw commands within the gimbal's limits; a per-flight budget bounds the
//! re-shots, and the re-shot frame confirms or drops the candidate.

use crate::camera::{cross, dot, mul_m, mul_v, normalise, transpose, Intrinsics, Mat3, Pose, Vec3};

/// The gimbal's mechanical limits, degrees (relative to the body).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GimbalLimits {
    /// Lowest pitch (looking down and back).
    pub pitch_min_deg: f64,
    /// Highest pitch.
    pub pitch_max_deg: f64,
    /// Yaw either way.
    pub yaw_abs_max_deg: f64,
}

impl GimbalLimits {
    /// The DJI H20T on an M300: pitch −120° to +30°, yaw ±320°.
    pub fn h20t() -> Self {
        GimbalLimits {
            pitch_min_deg: -120.0,
            pitch_max_deg: 30.0,
            yaw_abs_max_deg: 320.0,
        }
    }
}

/// The rotation taking unit vector `a` onto unit vector `b` (Rodrigues' formula
/// `R = I + sin θ K + (1 − cos θ) K²`, `K` the cross-product matrix of the unit axis `a × b`).
pub fn rodrigues(a: Vec3, b: Vec3) -> Mat3 {
    let (a, b) = (normalise(a), normalise(b));
    let axis = cross(a, b);
    let s = dot(axis, axis).sqrt();
    let c = dot(a, b).clamp(-1.0, 1.0);
    if s < 1e-15 {
        if c > 0.0 {
            return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        }
        // Opposite: a half turn about any axis normal to `a`.
        let helper = if a[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let k = normalise(cross(a, helper));
        return rotation(k, std::f64::consts::PI);
    }
    rotation([axis[0] / s, axis[1] / s, axis[2] / s], s.atan2(c))
}

/// The rotation by `angle` radians about unit axis `k`.
pub fn rotation(k: Vec3, angle: f64) -> Mat3 {
    let (s, c) = angle.sin_cos();
    let kx: Mat3 = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    let k2 = mul_m(&kx, &kx);
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = if i == j { 1.0 } else { 0.0 } + s * kx[i][j] + (1.0 - c) * k2[i][j];
        }
    }
    r
}

/// A gimbal command: the new gimbal angles relative to the body, degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GimbalCommand {
    /// New pitch.
    pub pitch_deg: f64,
    /// New yaw.
    pub yaw_deg: f64,
    /// Whether a limit cut the command short (the target will not be centred).
    pub clamped: bool,
}

/// The gimbal command that centres pixel `(u, v)` of the current frame: the optical axis
/// rotated (Rodrigues) onto the pixel's line of sight, then read back as gimbal pitch and
/// yaw with roll kept at zero, within `limits`.
pub fn centre_on(
    cam: &Intrinsics,
    pose: &Pose,
    u: f64,
    v: f64,
    limits: &GimbalLimits,
) -> GimbalCommand {
    let r = pose.camera_to_ned();
    let sight = normalise(mul_v(&r, cam.ray(u, v)));
    let axis = mul_v(&r, [0.0, 0.0, 1.0]);
    let turned = mul_m(&rodrigues(axis, sight), &r);
    // The new optical axis, in the body frame: gimbal yaw and pitch.
    let opt = mul_v(
        &transpose(&pose.body_to_ned()),
        mul_v(&turned, [0.0, 0.0, 1.0]),
    );
    let pitch = (-opt[2]).atan2(opt[0].hypot(opt[1])).to_degrees();
    let mut yaw = opt[1].atan2(opt[0]).to_degrees();
    // The equivalent yaw nearest the current one (the gimbal turns the short way).
    while yaw - pose.gimbal_yaw_deg > 180.0 {
        yaw -= 360.0;
    }
    while yaw - pose.gimbal_yaw_deg < -180.0 {
        yaw += 360.0;
    }
    let p = pitch.clamp(limits.pitch_min_deg, limits.pitch_max_deg);
    let y = yaw.clamp(-limits.yaw_abs_max_deg, limits.yaw_abs_max_deg);
    GimbalCommand {
        pitch_deg: p,
        yaw_deg: y,
        clamped: p != pitch || y != yaw,
    }
}

/// What a re-shot frame said of a candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Seen again near the centre with at least the confirming confidence: kept, with the
    /// re-shot's confidence if higher.
    Confirmed {
        /// The confidence to report.
        conf: f64,
    },
    /// Not seen again (or too weakly): dropped as a likely false alarm (glare moves with
    /// the viewpoint; a real hot spot does not).
    Dropped,
}

/// The re-acquisition policy of a flight: which detections become candidates, the budget,
/// and the confirmation rule.
#[derive(Debug, Clone)]
pub struct Reacquisition {
    /// Detections below this confidence are uncertain (the paper's τ_ra).
    pub tau_ra: f64,
    /// Only detections smaller than this (pixels of area) are re-shot: large ones are
    /// resolved already.
    pub max_area_px: f64,
    /// Re-shots allowed per flight.
    pub budget: u32,
    /// Confidence a re-shot detection needs to confirm.
    pub tau_confirm: f64,
    /// How close to the principal point the re-shot detection must be, px.
    pub confirm_radius_px: f64,
    used: u32,
}

impl Reacquisition {
    /// A policy with its budget unused.
    pub fn new(tau_ra: f64, max_area_px: f64, budget: u32) -> Self {
        Reacquisition {
            tau_ra,
            max_area_px,
            budget,
            tau_confirm: 0.5,
            confirm_radius_px: 40.0,
            used: 0,
        }
    }

    /// Re-shots left this flight.
    pub fn remaining(&self) -> u32 {
        self.budget - self.used
    }

    /// The command to re-shoot a detection at `(u, v)` of `area_px` with `conf`, when it is
    /// a candidate and the budget allows (which it then spends); `None` otherwise.
    #[allow(clippy::too_many_arguments)] // the detection's fields and the frame's pose
    pub fn plan(
        &mut self,
        cam: &Intrinsics,
        pose: &Pose,
        limits: &GimbalLimits,
        u: f64,
        v: f64,
        area_px: f64,
        conf: f64,
    ) -> Option<GimbalCommand> {
        if conf >= self.tau_ra || area_px >= self.max_area_px || self.used >= self.budget {
            return None;
        }
        let cmd = centre_on(cam, pose, u, v, limits);
        if cmd.clamped {
            return None; // the gimbal cannot centre it: not worth a re-shot
        }
        self.used += 1;
        Some(cmd)
    }

    /// Judges the re-shot: the nearest detection to the principal point in it, as
    /// `(u, v, conf)`, if any.
    pub fn judge(
        &self,
        cam: &Intrinsics,
        original_conf: f64,
        reshot: Option<(f64, f64, f64)>,
    ) -> Verdict {
        match reshot {
            Some((u, v, c))
                if c >= self.tau_confirm
                    && (u - cam.cx).hypot(v - cam.cy) <= self.confirm_radius_px =>
            {
                Verdict::Confirmed {
                    conf: c.max(original_conf),
                }
            }
            _ => Verdict::Dropped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::tests::nadir;
    use crate::camera::{pixel_to_wgs84, wgs84_to_pixel};

    use pvfleet_core::rng::Rng;

    #[test]
    fn rodrigues_takes_a_onto_b() {
        let mut rng = Rng(3);
        for _ in 0..1000 {
            let a = normalise([
                rng.range((-1.0, 1.0)),
                rng.range((-1.0, 1.0)),
                rng.range((-1.0, 1.0)),
            ]);
            let b = normalise([
                rng.range((-1.0, 1.0)),
                rng.range((-1.0, 1.0)),
                rng.range((-1.0, 1.0)),
            ]);
            let r = rodrigues(a, b);
            let got = mul_v(&r, a);
            for i in 0..3 {
                assert!((got[i] - b[i]).abs() < 1e-12);
            }
            // A rotation: R Rᵀ = I.
            let i3 = mul_m(&r, &transpose(&r));
            for (i, row) in i3.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
                }
            }
        }
        let x = [1.0, 0.0, 0.0];
        assert!((mul_v(&rodrigues(x, [-1.0, 0.0, 0.0]), x)[0] + 1.0).abs() < 1e-12);
    }

    #[test]
    fn after_the_command_the_target_sits_on_the_principal_point() {
        let cam = Intrinsics::h20t_thermal();
        let limits = GimbalLimits::h20t();
        let mut rng = Rng(11);
        let mut tried = 0;
        for _ in 0..2000 {
            let pose = Pose {
                roll_deg: rng.range((-8.0, 8.0)),
                pitch_deg: rng.range((-8.0, 8.0)),
                yaw_deg: rng.range((-180.0, 180.0)),
                gimbal_pitch_deg: rng.range((-90.0, -45.0)),
                gimbal_yaw_deg: rng.range((-30.0, 30.0)),
                altitude_agl_m: rng.range((5.0, 30.0)),
                ..nadir()
            };
            let (u, v) = (rng.range((0.0, 640.0)), rng.range((0.0, 512.0)));
            let Some(target) = pixel_to_wgs84(&cam, &pose, u, v) else {
                continue;
            };
            let cmd = centre_on(&cam, &pose, u, v, &limits);
            if cmd.clamped {
                continue;
            }
            tried += 1;
            let after = Pose {
                gimbal_pitch_deg: cmd.pitch_deg,
                gimbal_yaw_deg: cmd.yaw_deg,
                gimbal_roll_deg: 0.0,
                ..pose
            };
            let (u2, v2) = wgs84_to_pixel(&cam, &after, target).unwrap();
            assert!(
                (u2 - cam.cx).hypot(v2 - cam.cy) < 1.0,
                "pose {pose:?}, pixel ({u}, {v}) → ({u2}, {v2})"
            );
        }
        assert!(tried > 1500, "{tried}");
    }

    #[test]
    fn commands_respect_the_gimbal_limits() {
        let cam = Intrinsics::h20t_thermal();
        // Looking almost straight up is past +30°: clamped.
        let pose = Pose {
            gimbal_pitch_deg: 25.0,
            ..nadir()
        };
        let cmd = centre_on(&cam, &pose, cam.cx, 0.0, &GimbalLimits::h20t());
        assert!(cmd.clamped && cmd.pitch_deg == 30.0, "{cmd:?}");
        // Turning through the back takes the short way and stays within ±320°.
        let pose = Pose {
            gimbal_pitch_deg: -10.0,
            gimbal_yaw_deg: 300.0,
            ..nadir()
        };
        let cmd = centre_on(&cam, &pose, 600.0, cam.cy, &GimbalLimits::h20t());
        assert!(cmd.yaw_deg > 300.0 && cmd.yaw_deg <= 320.0, "{cmd:?}");
    }

    #[test]
    fn the_budget_and_the_confirmation_rule() {
        let cam = Intrinsics::h20t_thermal();
        let limits = GimbalLimits::h20t();
        let mut r = Reacquisition::new(0.6, 400.0, 2);
        let pose = nadir();
        assert!(
            r.plan(&cam, &pose, &limits, 100.0, 100.0, 120.0, 0.9)
                .is_none(),
            "confident"
        );
        assert!(
            r.plan(&cam, &pose, &limits, 100.0, 100.0, 900.0, 0.4)
                .is_none(),
            "large"
        );
        assert!(r
            .plan(&cam, &pose, &limits, 100.0, 100.0, 120.0, 0.4)
            .is_some());
        assert!(r
            .plan(&cam, &pose, &limits, 200.0, 100.0, 120.0, 0.4)
            .is_some());
        assert_eq!(r.remaining(), 0);
        assert!(
            r.plan(&cam, &pose, &limits, 300.0, 100.0, 120.0, 0.4)
                .is_none(),
            "budget spent"
        );
        assert_eq!(
            r.judge(&cam, 0.4, Some((cam.cx + 5.0, cam.cy - 3.0, 0.8))),
            Verdict::Confirmed { conf: 0.8 }
        );
        assert_eq!(
            r.judge(&cam, 0.4, Some((cam.cx + 200.0, cam.cy, 0.9))),
            Verdict::Dropped
        );
        assert_eq!(
            r.judge(&cam, 0.4, Some((cam.cx, cam.cy, 0.3))),
            Verdict::Dropped
        );
        assert_eq!(r.judge(&cam, 0.4, None), Verdict::Dropped);
    }
}
