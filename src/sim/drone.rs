//! The drone: a point-mass quadrotor under a PX4-like cascaded position controller
//! (issue 3 item 3). Pure.
//!
//! Position P → velocity PI(D) → acceleration setpoint; the thrust vector is the mass
//! times the acceleration setpoint plus gravity, tilt-limited, and the real thrust follows
//! it with a first-order lag (attitude loop and motors). The tether's pull is unknown to
//! the controller: the velocity integrator rejects it, as on the real vehicle ("treated as
//! an external disturbance"). The attitude follows from the thrust direction (body z)
//! and a slowly varying yaw — a quadrotor tilts to produce the force it needs, so the
//! drone leans away from the tether's pull.
//!
//! Gains: PX4's defaults (`MPC_XY_P` 0.95, `MPC_XY_VEL_P_ACC` 1.8, `MPC_XY_VEL_I_ACC` 0.4)
//! leave the drone ~0.5 m behind a 0.2 m/s reference against a 2 N pull that grows as
//! it flies out; the defaults here are the stiffer tuning a tethered-drone operator uses
//! (velocity integral 2.0), which keeps the tracking error at a few centimetres.

use super::trajectory::Reference;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Drone and controller parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DroneParams {
    /// Take-off mass (kg); a QAV250 with companion computer and gimbal ≈ 0.8.
    pub mass_kg: f64,
    /// Position gain (1/s), horizontal / vertical (PX4 `MPC_XY_P` / `MPC_Z_P`).
    pub kp_pos_per_s: [f64; 2],
    /// Velocity gain (1/s), PX4 `MPC_XY_VEL_P_ACC` / `MPC_Z_VEL_P_ACC`.
    pub kp_vel_per_s: [f64; 2],
    /// Velocity integral gain (1/s²), PX4 `MPC_XY_VEL_I_ACC` / `MPC_Z_VEL_I_ACC`.
    pub ki_vel_per_s2: [f64; 2],
    /// Thrust response time constant (s).
    pub thrust_lag_s: f64,
    /// Tilt limit (rad).
    pub max_tilt_rad: f64,
    /// Linear body drag (N per m/s).
    pub drag_n_per_mps: f64,
    /// RMS of the position error the controller acts on (m): per horizontal axis, and
    /// vertical. A real vehicle flies on its own position estimate, whose error it follows
    /// (and its wind and IMU noise push it about); a PX4 SIH vehicle flies 14–19 cm from
    /// its path (`docs/results/sitl-campaign.md`). 0 (the default): the controller knows
    /// the true position and the vehicle flies the reference smoothly.
    pub wander_m: [f64; 2],
    /// Correlation time of that error (s), a first-order (Ornstein–Uhlenbeck) process.
    pub wander_time_constant_s: f64,
}

impl Default for DroneParams {
    fn default() -> Self {
        Self {
            mass_kg: 0.8,
            kp_pos_per_s: [1.2, 1.0],
            kp_vel_per_s: [2.5, 4.0],
            ki_vel_per_s2: [2.0, 2.0],
            thrust_lag_s: 0.05,
            max_tilt_rad: 35f64.to_radians(),
            drag_n_per_mps: 0.3,
            wander_m: [0.0, 0.0],
            wander_time_constant_s: 1.0,
        }
    }
}

/// Drone state.
#[derive(Debug, Clone)]
pub struct Drone {
    /// Parameters.
    params: DroneParams,
    /// Gravity (m/s²).
    gravity_mps2: f64,
    /// Attachment-point position (m, base frame); the point mass sits there.
    pub pos_m: Vector3<f64>,
    /// Velocity (m/s).
    pub vel_mps: Vector3<f64>,
    /// Actual thrust vector (N).
    thrust_n: Vector3<f64>,
    /// Velocity-error integral (m/s·s).
    integral: Vector3<f64>,
    /// Height of the pad surface the drone cannot sink below (m).
    floor_z_m: f64,
}

impl Drone {
    /// A drone resting at `pos_m`, its thrust holding its weight; it cannot sink below
    /// `floor_z_m` (the landing pad carries it).
    pub fn new(
        params: DroneParams,
        gravity_mps2: f64,
        pos_m: Vector3<f64>,
        floor_z_m: f64,
    ) -> Self {
        Self {
            params,
            gravity_mps2,
            pos_m,
            vel_mps: Vector3::zeros(),
            thrust_n: Vector3::new(0.0, 0.0, params.mass_kg * gravity_mps2),
            integral: Vector3::zeros(),
            floor_z_m,
        }
    }

    /// Parameters.
    pub fn params(&self) -> &DroneParams {
        &self.params
    }

    /// Actual thrust vector (N, base frame).
    pub fn thrust_n(&self) -> Vector3<f64> {
        self.thrust_n
    }

    /// One controller + dynamics step of `dt_s` under the external force `ext_n` (tether).
    /// On the ground the drone stays put (the pad carries it).
    pub fn step(&mut self, dt_s: f64, r: &Reference, ext_n: Vector3<f64>) {
        let p = self.params;
        let m = p.mass_kg;
        let g = Vector3::new(0.0, 0.0, -self.gravity_mps2);
        if r.on_ground {
            self.pos_m = r.pos_m;
            self.vel_mps = Vector3::zeros();
            self.thrust_n = -g * m;
            self.integral = Vector3::zeros();
            return;
        }
        let gain = |k: [f64; 2]| Vector3::new(k[0], k[0], k[1]);
        let v_sp = r.vel_mps + gain(p.kp_pos_per_s).component_mul(&(r.pos_m - self.pos_m));
        let ev = v_sp - self.vel_mps;
        self.integral += ev * dt_s;
        let a_sp = gain(p.kp_vel_per_s).component_mul(&ev)
            + gain(p.ki_vel_per_s2).component_mul(&self.integral);
        let mut f_sp = (a_sp - g) * m;
        // Tilt limit: keep the vertical component, shorten the horizontal one.
        f_sp.z = f_sp.z.max(0.1 * m * self.gravity_mps2);
        let h = (f_sp.x * f_sp.x + f_sp.y * f_sp.y).sqrt();
        let hmax = f_sp.z * p.max_tilt_rad.tan();
        if h > hmax {
            f_sp.x *= hmax / h;
            f_sp.y *= hmax / h;
        }
        let k = 1.0 - (-dt_s / p.thrust_lag_s).exp();
        self.thrust_n += (f_sp - self.thrust_n) * k;
        let acc = (self.thrust_n + ext_n - self.vel_mps * p.drag_n_per_mps) / m + g;
        self.vel_mps += acc * dt_s;
        self.pos_m += self.vel_mps * dt_s;
        if self.pos_m.z < self.floor_z_m {
            // Ground contact: the pad pushes back, the drone slides without bouncing.
            self.pos_m.z = self.floor_z_m;
            self.vel_mps.z = self.vel_mps.z.max(0.0);
            self.vel_mps.x *= 0.0;
            self.vel_mps.y *= 0.0;
        }
    }

    /// Attitude (body FLU → base) for the current thrust direction and a yaw `yaw_rad`
    /// (heading of the body x axis, counter-clockwise from the base x axis).
    pub fn attitude(&self, yaw_rad: f64) -> UnitQuaternion<f64> {
        attitude_from_thrust(&self.thrust_n, yaw_rad)
    }
}

/// Body attitude whose z axis is the thrust direction and whose x axis points as close as
/// possible to heading `yaw_rad`.
pub fn attitude_from_thrust(thrust: &Vector3<f64>, yaw_rad: f64) -> UnitQuaternion<f64> {
    let zb = if thrust.norm() > 1e-9 {
        thrust.normalize()
    } else {
        Vector3::z()
    };
    let xc = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    let yb = zb.cross(&xc).normalize();
    let xb = yb.cross(&zb);
    let m = Matrix3::from_columns(&[xb, yb, zb]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_position_against_a_constant_pull_and_tilts_into_it() {
        let mut d = Drone::new(
            DroneParams::default(),
            9.81,
            Vector3::new(1.0, 0.0, 2.0),
            0.0,
        );
        let r = Reference {
            pos_m: Vector3::new(1.0, 0.0, 2.0),
            vel_mps: Vector3::zeros(),
            on_ground: false,
        };
        // Tether pulls toward the base (−x) and down.
        let pull = Vector3::new(-2.0, 0.0, -2.0);
        for _ in 0..60_000 {
            d.step(0.001, &r, pull);
        }
        assert!((d.pos_m - r.pos_m).norm() < 1e-3, "{}", d.pos_m);
        let q = d.attitude(0.0);
        let zb = q * Vector3::z();
        // Thrust = weight + pull reversed: leans toward +x.
        let want = Vector3::new(2.0, 0.0, 0.8 * 9.81 + 2.0).normalize();
        assert!((zb - want).norm() < 1e-3, "{zb}");
        // Yaw is kept: body x has no y component.
        assert!((q * Vector3::x()).y.abs() < 1e-9);
    }
}
