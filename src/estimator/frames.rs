//! Frames and the drone-side tether angle (`docs/frames.md`). Pure math.
//!
//! * Base frame: origin at the base sensor's tether exit, z up, x the base sensor's zero
//!   azimuth, azimuth counter-clockwise seen from above.
//! * PX4 local NED: the base x axis points at compass bearing `psi` (clockwise from North),
//!   so a point at `(r, αo, z)` lies at bearing `psi − αo`: `N = r cos(psi − αo)`,
//!   `E = r sin(psi − αo)`, `D = −z`, plus the base origin's offset in NED.
//! * Drone body FLU; the attitude quaternion rotates body FLU into the base frame.
//! * Drone tether gimbal angles `(a, b)`: unit vector from the attachment point down the
//!   tether in body FLU `d_b = (−sin b, sin a cos b, −cos a cos b)`.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Raw drone gimbal reading (body frame, the convention of `docs/frames.md`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gimbal {
    /// Gimbal angle `a` (rad).
    pub a_rad: f64,
    /// Gimbal angle `b` (rad).
    pub b_rad: f64,
}

/// Attitude of the base sensor frame against gravity: a base on a slope, or on a rover
/// (`[frame] base_roll_deg`, `base_pitch_deg`). The base angles are measured in the tilted
/// sensor frame; the catenary hangs in the gravity frame, so they are rotated into it
/// before solving ([`BaseAttitude::level_angles`]). The level frame keeps the sensor's
/// heading: its x axis is the sensor's x axis projected on the horizontal.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BaseAttitude {
    /// Roll of the sensor frame about its x axis (rad, right-handed).
    pub roll_rad: f64,
    /// Pitch of the sensor frame about its y axis (rad, right-handed: positive tilts the
    /// sensor's z axis toward +x).
    pub pitch_rad: f64,
}

impl BaseAttitude {
    /// Whether the base is level (no rotation).
    pub fn is_level(&self) -> bool {
        self.roll_rad == 0.0 && self.pitch_rad == 0.0
    }

    /// Rotation taking sensor-frame vectors into the level frame, `Ry(pitch) Rx(roll)`.
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(self.roll_rad, self.pitch_rad, 0.0)
    }

    /// The base sensor's attitude from the rover's own attitude as MAVLink ATTITUDE reports
    /// it (`roll_frd_rad`, `pitch_frd_rad`: body FRD against NED, pitch positive nose up),
    /// the sensor mounted with its zero azimuth `mount_yaw_rad` counter-clockwise (seen
    /// from above) from the rover's forward axis and its z axis along the rover's up axis.
    /// The rover's yaw does not matter: the level frame keeps the sensor's heading.
    pub fn from_rover_frd(roll_frd_rad: f64, pitch_frd_rad: f64, mount_yaw_rad: f64) -> Self {
        // FRD → FLU conjugates by a half turn about x: the roll keeps its sign, the pitch
        // flips (nose up in FRD is a negative rotation about FLU's y, which points left).
        let body = UnitQuaternion::from_euler_angles(roll_frd_rad, -pitch_frd_rad, 0.0);
        let sensor = body * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), mount_yaw_rad);
        // `sensor` = Rz(heading) Ry(pitch) Rx(roll): the heading goes into the level frame.
        let (roll_rad, pitch_rad, _) = sensor.euler_angles();
        Self {
            roll_rad,
            pitch_rad,
        }
    }

    /// How far the tether exit has moved in the level frame (m) when the sensor frame is
    /// rotated about a point `exit_height_m` below the exit (the rover's rocking axis):
    /// `R·(0, 0, h) − (0, 0, h)`. Zero on a level base or with `h = 0`.
    pub fn exit_displacement_m(&self, exit_height_m: f64) -> Vector3<f64> {
        if exit_height_m == 0.0 || self.is_level() {
            return Vector3::zeros();
        }
        let up = Vector3::new(0.0, 0.0, exit_height_m);
        self.rotation() * up - up
    }

    /// The base azimuth and elevation measured in the tilted sensor frame, in the level
    /// frame: the tangent `(cos β cos α, cos β sin α, sin β)` rotated, and its angles read
    /// back in the same convention (an elevation beyond `π/2`, a tether leaning back over
    /// the base, stays beyond it, with the plane's azimuth). Elevation in `[−π/2, 3π/2)`.
    pub fn level_angles(&self, alpha_o_rad: f64, beta_o_rad: f64) -> (f64, f64) {
        if self.is_level() {
            return (alpha_o_rad, beta_o_rad);
        }
        let t = self.rotation() * tangent_from_angles(alpha_o_rad, beta_o_rad);
        let lean = if beta_o_rad.cos() < 0.0 { -1.0 } else { 1.0 };
        let alpha = (lean * t.y).atan2(lean * t.x);
        let beta = t.z.atan2(lean * t.x.hypot(t.y));
        let beta = if beta < -std::f64::consts::FRAC_PI_2 {
            beta + std::f64::consts::TAU
        } else {
            beta
        };
        (alpha, beta)
    }
}

/// Placement of the base frame in PX4's local NED frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseFrame {
    /// Compass bearing of the base frame's x axis, clockwise from North (rad).
    pub psi_rad: f64,
    /// Position of the base frame's origin in local NED (m).
    pub offset_ned_m: Vector3<f64>,
}

impl Default for BaseFrame {
    fn default() -> Self {
        Self {
            psi_rad: 0.0,
            offset_ned_m: Vector3::zeros(),
        }
    }
}

impl BaseFrame {
    /// Rotation taking base-frame vectors (x, y, z up) to NED.
    pub fn rotation(&self) -> Matrix3<f64> {
        let (s, c) = self.psi_rad.sin_cos();
        // N = x cos psi + y sin psi, E = x sin psi − y cos psi, D = −z (det = +1).
        Matrix3::new(c, s, 0.0, s, -c, 0.0, 0.0, 0.0, -1.0)
    }

    /// A base-frame point in local NED (m).
    pub fn point_to_ned(&self, p_base_m: &Vector3<f64>) -> Vector3<f64> {
        self.rotation() * p_base_m + self.offset_ned_m
    }

    /// A base-frame covariance rotated into NED (m²).
    pub fn covariance_to_ned(&self, cov_base_m2: &Matrix3<f64>) -> Matrix3<f64> {
        let r = self.rotation();
        r * cov_base_m2 * r.transpose()
    }

    /// A local NED point back in the base frame (m).
    pub fn point_from_ned(&self, p_ned_m: &Vector3<f64>) -> Vector3<f64> {
        self.rotation().transpose() * (p_ned_m - self.offset_ned_m)
    }

    /// Attitude of a body in the base frame (FLU → base) from PX4's FRD → NED quaternion.
    pub fn attitude_from_px4(&self, q_frd_to_ned: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        // base ← NED is R^T; FRD ← FLU flips y and z (a rotation by π about x).
        let base_from_ned = UnitQuaternion::from_matrix(&self.rotation().transpose());
        let frd_from_flu =
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        base_from_ned * q_frd_to_ned * frd_from_flu
    }
}

/// A unit quaternion from `(w, x, y, z)` components, normalised; `None` if degenerate or
/// non-finite.
pub fn quaternion_wxyz(w: f64, x: f64, y: f64, z: f64) -> Option<UnitQuaternion<f64>> {
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !n.is_finite() || n < 1e-6 {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(q))
}

/// The tether direction at the drone in the base frame, from the drone's gimbal angles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DroneTetherAngle {
    /// Drone-side elevation in the vertical plane at the base azimuth (rad).
    pub beta_d_rad: f64,
    /// Azimuth of the drone-side tangent `atan2(t.y, t.x)` (rad).
    pub azimuth_rad: f64,
    /// Out-of-plane component of the unit tangent `t · (−sin αo, cos αo, 0)` (planarity).
    pub out_of_plane: f64,
}

/// Unit tether tangent at the drone pointing away from the base, in the base frame.
pub fn drone_tangent(
    gimbal_a_rad: f64,
    gimbal_b_rad: f64,
    q_body_to_base: &UnitQuaternion<f64>,
) -> Vector3<f64> {
    let (sa, ca) = gimbal_a_rad.sin_cos();
    let (sb, cb) = gimbal_b_rad.sin_cos();
    let d_body = Vector3::new(-sb, sa * cb, -ca * cb);
    -(q_body_to_base * d_body)
}

/// `beta_d`, the drone-side azimuth and the planarity measure from the gimbal angles, the
/// attitude (body FLU → base) and the base azimuth `alpha_o_rad`.
pub fn drone_tether_angle(
    gimbal_a_rad: f64,
    gimbal_b_rad: f64,
    q_body_to_base: &UnitQuaternion<f64>,
    alpha_o_rad: f64,
) -> DroneTetherAngle {
    let t = drone_tangent(gimbal_a_rad, gimbal_b_rad, q_body_to_base);
    let (s, c) = alpha_o_rad.sin_cos();
    let along = t.x * c + t.y * s;
    DroneTetherAngle {
        beta_d_rad: t.z.atan2(along),
        azimuth_rad: t.y.atan2(t.x),
        out_of_plane: -t.x * s + t.y * c,
    }
}

/// Inverse of [`drone_tangent`]: the gimbal angles `(a, b)` that a unit tangent `t` (base
/// frame, pointing away from the base) shows on a drone with attitude `q_body_to_base`.
pub fn gimbal_from_tangent(
    t_base: &Vector3<f64>,
    q_body_to_base: &UnitQuaternion<f64>,
) -> (f64, f64) {
    let d = q_body_to_base.inverse() * (-t_base.normalize());
    // d = (−sin b, sin a cos b, −cos a cos b)
    let b = (-d.x).clamp(-1.0, 1.0).asin();
    let a = d.y.atan2(-d.z);
    (a, b)
}

/// Unit tangent in the base frame for an elevation `beta_rad` in the vertical plane at
/// azimuth `alpha_rad`.
pub fn tangent_from_angles(alpha_rad: f64, beta_rad: f64) -> Vector3<f64> {
    let (sb, cb) = beta_rad.sin_cos();
    let (sa, ca) = alpha_rad.sin_cos();
    Vector3::new(cb * ca, cb * sa, sb)
}

/// Wraps an angle difference to `(−π, π]`.
pub fn wrap_pi(d: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let w = (d + PI).rem_euclid(TAU) - PI;
    if w == -PI {
        PI
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn a_tilted_base_is_levelled() {
        // Level: unchanged.
        assert_eq!(BaseAttitude::default().level_angles(0.3, 0.7), (0.3, 0.7));
        // Pitched 5° (sensor z toward +x, so its x axis dips): a tether toward +x reads 5°
        // too high, one toward −x 5° too low (the simulator's base tilt, `sim::sensors`).
        let a = BaseAttitude {
            roll_rad: 0.0,
            pitch_rad: 5f64.to_radians(),
        };
        let e = 5f64.to_radians();
        let (al, be) = a.level_angles(0.0, 0.7 + e);
        assert!(al.abs() < 1e-12 && (be - 0.7).abs() < 1e-12, "{al} {be}");
        let (al, be) = a.level_angles(std::f64::consts::PI, 0.7 - e);
        assert!((al.abs() - std::f64::consts::PI).abs() < 1e-12 && (be - 0.7).abs() < 1e-12);
        // Leaning back over the base stays leaning back, and the rotation round-trips.
        let a = BaseAttitude {
            roll_rad: 0.1,
            pitch_rad: -0.05,
        };
        for (al, be) in [(0.4, 0.3), (2.0, 1.2), (-1.0, 1.8), (0.5, -0.2)] {
            let (al2, be2) = a.level_angles(al, be);
            let t = a.rotation() * tangent_from_angles(al, be);
            assert!(
                (tangent_from_angles(al2, be2) - t).norm() < 1e-12,
                "{al} {be}"
            );
            assert_eq!(
                be > std::f64::consts::FRAC_PI_2,
                be2 > std::f64::consts::FRAC_PI_2
            );
        }
    }

    #[test]
    fn rover_attitude_from_mavlink_frd() {
        let d = |x: f64| x.to_radians();
        // Nose up 5° (FRD pitch +5°): the sensor's x axis (forward) rises, i.e. its z axis
        // leans toward −x: a pitch of −5° in the sensor convention.
        let a = BaseAttitude::from_rover_frd(0.0, d(5.0), 0.0);
        assert!(
            a.roll_rad.abs() < 1e-12 && (a.pitch_rad + d(5.0)).abs() < 1e-12,
            "{a:?}"
        );
        let x = a.rotation() * Vector3::x();
        assert!(x.z > 0.0, "{x}");
        // Right side down 3° (FRD roll +3°): the sensor's y axis (left) rises.
        let a = BaseAttitude::from_rover_frd(d(3.0), 0.0, 0.0);
        assert!((a.roll_rad - d(3.0)).abs() < 1e-12 && a.pitch_rad.abs() < 1e-12);
        assert!((a.rotation() * Vector3::y()).z > 0.0);
        // A sensor mounted a quarter turn to the left sees the rover's nose-up as a roll:
        // its y axis is the rover's backward axis, which sinks.
        let a = BaseAttitude::from_rover_frd(0.0, d(4.0), FRAC_PI_2);
        assert!(
            (a.roll_rad + d(4.0)).abs() < 1e-9 && a.pitch_rad.abs() < 1e-9,
            "{a:?}"
        );
        // The sensor's axes, levelled by the attitude, are the rover's axes as tilted by
        // ATTITUDE (FRD → NED with yaw 0, seen in the up frame), up to the heading.
        let (r, p, g) = (d(-7.0), d(6.0), 0.6);
        let a = BaseAttitude::from_rover_frd(r, p, g);
        let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI);
        let rover = flip * UnitQuaternion::from_euler_angles(r, p, 0.0) * flip;
        let mount = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), g);
        // Every sensor-frame direction gets its true elevation, and its azimuth shifted by
        // one constant (the heading, which `[frame] base_bearing_deg` carries).
        let mut shift = None;
        for v in [
            Vector3::x(),
            Vector3::y(),
            Vector3::new(0.3, -0.8, 0.5).normalize(),
        ] {
            let t_true = (rover * mount) * v;
            let t_est = a.rotation() * v;
            assert!((t_true.z - t_est.z).abs() < 1e-12, "{t_true} {t_est}");
            let s = wrap_pi(t_true.y.atan2(t_true.x) - t_est.y.atan2(t_est.x));
            let s0 = *shift.get_or_insert(s);
            assert!((s - s0).abs() < 1e-9, "{s} {s0}");
        }
    }

    #[test]
    fn the_exit_moves_with_the_rocking() {
        let a = BaseAttitude {
            roll_rad: 0.0,
            pitch_rad: 0.1,
        };
        // Pitch tilts z toward +x: an exit 0.5 m above the axis moves +x and down a little.
        let e = a.exit_displacement_m(0.5);
        assert!((e.x - 0.5 * 0.1f64.sin()).abs() < 1e-12, "{e}");
        assert!((e.z - 0.5 * (0.1f64.cos() - 1.0)).abs() < 1e-12, "{e}");
        assert_eq!(a.exit_displacement_m(0.0), Vector3::zeros());
        assert_eq!(
            BaseAttitude::default().exit_displacement_m(0.5),
            Vector3::zeros()
        );
    }

    fn wrap_pi(a: f64) -> f64 {
        (a + PI).rem_euclid(2.0 * PI) - PI
    }

    fn frame(psi_deg: f64) -> BaseFrame {
        BaseFrame {
            psi_rad: psi_deg.to_radians(),
            offset_ned_m: Vector3::zeros(),
        }
    }

    #[test]
    fn ned_hand_checked_cases() {
        let p = Vector3::new(1.0, 2.0, 3.0);
        // psi = 0: base x is North, base y (CCW, left) is West = −E.
        let n = frame(0.0).point_to_ned(&p);
        assert!((n - Vector3::new(1.0, -2.0, -3.0)).norm() < 1e-12, "{n:?}");
        // psi = 90: base x is East, base y is North.
        let n = frame(90.0).point_to_ned(&p);
        assert!((n - Vector3::new(2.0, 1.0, -3.0)).norm() < 1e-12, "{n:?}");
        // psi = 180: base x is South, base y is East.
        let n = frame(180.0).point_to_ned(&p);
        assert!((n - Vector3::new(-1.0, 2.0, -3.0)).norm() < 1e-12, "{n:?}");
        // Offset adds.
        let f = BaseFrame {
            psi_rad: 0.0,
            offset_ned_m: Vector3::new(10.0, 20.0, -1.0),
        };
        assert!((f.point_to_ned(&p) - Vector3::new(11.0, 18.0, -4.0)).norm() < 1e-12);
        assert!((f.point_from_ned(&f.point_to_ned(&p)) - p).norm() < 1e-12);
    }

    #[test]
    fn ned_matches_bearing_formula() {
        // N = r cos(psi − αo), E = r sin(psi − αo), D = −z.
        let (r, alpha, z, psi): (f64, f64, f64, f64) = (2.5, 0.7, 1.2, 1.9);
        let p = Vector3::new(r * alpha.cos(), r * alpha.sin(), z);
        let n = BaseFrame {
            psi_rad: psi,
            offset_ned_m: Vector3::zeros(),
        }
        .point_to_ned(&p);
        let want = Vector3::new(r * (psi - alpha).cos(), r * (psi - alpha).sin(), -z);
        assert!((n - want).norm() < 1e-12);
    }

    #[test]
    fn covariance_rotates_with_the_points() {
        // psi = 90: base x → East, base y → North. A variance along base x becomes East.
        let cov = Matrix3::from_diagonal(&Vector3::new(4.0, 1.0, 9.0));
        let c = frame(90.0).covariance_to_ned(&cov);
        assert!(
            (c - Matrix3::from_diagonal(&Vector3::new(1.0, 4.0, 9.0))).norm() < 1e-12,
            "{c}"
        );
        // psi = 0 with a correlation: x–y correlation flips sign (y → −E).
        let mut cov = Matrix3::identity();
        cov[(0, 1)] = 0.5;
        cov[(1, 0)] = 0.5;
        let c = frame(0.0).covariance_to_ned(&cov);
        assert!((c[(0, 1)] + 0.5).abs() < 1e-12);
        // psi = 180: N = −x, E = y: correlation flips sign too.
        let c = frame(180.0).covariance_to_ned(&cov);
        assert!((c[(0, 1)] + 0.5).abs() < 1e-12);
    }

    #[test]
    fn gimbal_convention_hanging_down_level_drone() {
        // a = b = 0, level drone: tether hangs straight down, tangent away from base is up.
        let q = UnitQuaternion::identity();
        let t = drone_tangent(0.0, 0.0, &q);
        assert!((t - Vector3::z()).norm() < 1e-12);
        let ang = drone_tether_angle(0.0, 0.0, &q, 0.3);
        assert!((ang.beta_d_rad - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn px4_attitude_conversion_level_north_facing() {
        // A level drone facing North (PX4 q = identity) with the base x axis to North:
        // body forward = base x, body left = West = base y (psi = 0), up = up.
        let f = frame(0.0);
        let q = f.attitude_from_px4(&UnitQuaternion::identity());
        assert!((q * Vector3::x() - Vector3::x()).norm() < 1e-12);
        assert!((q * Vector3::y() - Vector3::y()).norm() < 1e-12);
        // Facing East (yaw +90° in NED): with psi = 90 the base x axis is East.
        let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2);
        let q = frame(90.0).attitude_from_px4(&yaw);
        assert!(
            (q * Vector3::x() - Vector3::x()).norm() < 1e-12,
            "{}",
            q * Vector3::x()
        );
        assert!((q * Vector3::z() - Vector3::z()).norm() < 1e-12);
    }

    proptest! {
        #[test]
        fn gimbal_round_trip(
            alpha in -PI..PI,
            beta in -1.2f64..(PI - 0.05),
            roll in -0.5f64..0.5, pitch in -0.5f64..0.5, yaw in -PI..PI,
        ) {
            let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
            let t = tangent_from_angles(alpha, beta);
            let (a, b) = gimbal_from_tangent(&t, &q);
            let ang = drone_tether_angle(a, b, &q, alpha);
            prop_assert!((ang.beta_d_rad - beta).abs() < 1e-9, "{} vs {}", ang.beta_d_rad, beta);
            prop_assert!(ang.out_of_plane.abs() < 1e-9);
            if (beta - FRAC_PI_2).abs() > 1e-3 {
                let want_az = if beta < FRAC_PI_2 { alpha } else { alpha + PI };
                let diff = (ang.azimuth_rad - want_az).sin().abs();
                prop_assert!(diff < 1e-6, "az {} vs {}", ang.azimuth_rad, want_az);
            }
        }
    }
}
