//! Sensor models (issue 3 item 4). Pure; randomness from the caller's seeded RNG.
//!
//! From the simulated truth (cable tangents and tensions at both ends, drone attitude,
//! unstretched payout) to one log row, in the order the signal travels:
//!
//! 1. **Mounting.** The base sensor frame is tilted against the truth frame (the rover
//!    platform is not perfectly level): a direction-dependent systematic elevation bias
//!    `≈ +ε·cos(αo − α_tilt)` (the side the platform leans toward sits lower). The drone gimbal is mounted with a small misalignment
//!    against the IMU's body frame.
//! 2. **Static friction (stick-slip)** per gimbal axis: an axis sticks while the tether's
//!    force across it, `T·sin(Δ)` (times the horizontal fraction for the azimuth and the
//!    `cos b` lever for drone axis `a`) stays below the static friction `F_s` (paper:
//!    0.029 N per axis); when it breaks loose the arm slips to where the force equals the
//!    kinetic friction `F_k < F_s` and sticks again. The local tension matters: at low
//!    tension the dead band `asin(F_s/T)` widens (the paper's corner / reversal errors).
//! 3. **Calibration errors**: potentiometer integral non-linearity (two harmonics per axis)
//!    and small scale errors of the linear fit (around a reference angle).
//! 4. **Noise** (white, Gaussian, the paper's Table II σ) and **ADC quantisation**.
//! 5. The drone's attitude estimate differs from the truth by a slowly varying
//!    (Gauss–Markov) error; the log carries the estimate, the gimbal reads the truth, so
//!    the pipeline's attitude compensation sees the real error.
//! 6. **Attitude time skew**: the quaternion paired with a gimbal reading is the attitude of
//!    `attitude_delay_s` earlier (PX4's ATTITUDE_QUATERNION stream is sampled and held at
//!    its stream rate and arrives over MAVLink after a transport latency; the estimator
//!    pairs the newest values). The gimbal itself reads the body-relative tether angle now,
//!    so while the drone tilts (corners, reversals) the compensation uses a stale attitude.
//! 7. Encoder length: the unstretched payout (the cable's stretch is not seen) with a
//!    scale error, noise and quantisation. Tension: the base segment's axial force with a
//!    scale error, offset, noise and quantisation.
//!
//! Every error source has its own switch ([`SensorParams`]).

use crate::estimator::frames::gimbal_from_tangent;
use crate::estimator::frames::{BaseAttitude, Gimbal};
use crate::flightlog::LogRow;
use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::collections::VecDeque;
use std::f64::consts::{FRAC_PI_2, PI};

/// Sensor error parameters and switches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorParams {
    /// White measurement noise on/off.
    pub noise: bool,
    /// σ of the base azimuth (rad), Table II.
    pub sigma_alpha_o_rad: f64,
    /// σ of the base elevation (rad), Table II.
    pub sigma_beta_o_rad: f64,
    /// σ of each drone gimbal angle (rad), Table II's βd.
    pub sigma_gimbal_rad: f64,
    /// σ of the encoder length (m), Table II.
    pub sigma_length_m: f64,
    /// σ of the tension (N).
    pub sigma_tension_n: f64,
    /// σ of the rover's own roll and pitch measurement (rad), logged with a moving base
    /// (`sim::base`).
    pub sigma_base_attitude_rad: f64,
    /// ADC / encoder quantisation on/off.
    pub quantisation: bool,
    /// Angle LSB (rad): 16-bit ADC (15 bits single-ended) over a 340° potentiometer.
    pub angle_lsb_rad: f64,
    /// Length encoder resolution (m).
    pub length_lsb_m: f64,
    /// Tension ADC LSB (N).
    pub tension_lsb_n: f64,
    /// Gimbal static friction (stick-slip) on/off.
    pub friction: bool,
    /// Static friction per axis (N), paper: 0.029.
    pub static_friction_n: f64,
    /// Kinetic friction as a fraction of the static one.
    pub kinetic_friction_ratio: f64,
    /// Systematic (calibration / mounting) errors on/off.
    pub calibration_errors: bool,
    /// Tilt of the base sensor frame (rad).
    pub base_tilt_rad: f64,
    /// Azimuth toward which the base frame is tilted (rad).
    pub base_tilt_azimuth_rad: f64,
    /// Potentiometer non-linearity amplitude, first / second harmonic (rad).
    pub nonlinearity_rad: [f64; 2],
    /// Scale errors (fraction) of `[alpha_o, beta_o, gimbal a, gimbal b]`.
    pub angle_scale_errors: [f64; 4],
    /// Drone gimbal mounting misalignment, roll / pitch / yaw about body axes (rad).
    pub gimbal_misalignment_rad: [f64; 3],
    /// Encoder length scale error (fraction), e.g. roller diameter.
    pub length_scale_error: f64,
    /// Tension scale error (fraction).
    pub tension_scale_error: f64,
    /// Tension offset (N).
    pub tension_offset_n: f64,
    /// Attitude-estimate error on/off.
    pub attitude_error: bool,
    /// σ of the roll / pitch estimate error (rad).
    pub sigma_attitude_tilt_rad: f64,
    /// σ of the yaw estimate error (rad).
    pub sigma_attitude_yaw_rad: f64,
    /// Correlation time of the attitude error (s).
    pub attitude_error_tau_s: f64,
    /// Attitude time skew on/off.
    pub attitude_delay: bool,
    /// Age of the logged attitude against the gimbal sample (s): half the 20 ms period of
    /// a 50 Hz ATTITUDE_QUATERNION stream (sample and hold) plus ~15 ms of serial MAVLink
    /// and companion-side transport.
    pub attitude_delay_s: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            noise: true,
            sigma_alpha_o_rad: 0.0005,
            sigma_beta_o_rad: 0.0096,
            sigma_gimbal_rad: 0.026,
            sigma_length_m: 0.003,
            sigma_tension_n: 0.03,
            sigma_base_attitude_rad: 0.1f64.to_radians(),
            quantisation: true,
            angle_lsb_rad: 340f64.to_radians() / 32768.0,
            length_lsb_m: PI * 0.02 / 4096.0,
            tension_lsb_n: 6.0 / 1024.0,
            friction: true,
            static_friction_n: 0.029,
            kinetic_friction_ratio: 0.8,
            calibration_errors: true,
            base_tilt_rad: 0.4f64.to_radians(),
            base_tilt_azimuth_rad: 45f64.to_radians(),
            nonlinearity_rad: [0.003, 0.0015],
            angle_scale_errors: [-0.002, 0.005, 0.006, -0.004],
            gimbal_misalignment_rad: [0.5f64.to_radians(), -0.3f64.to_radians(), 0.0],
            length_scale_error: 0.002,
            tension_scale_error: 0.02,
            tension_offset_n: 0.05,
            attitude_error: true,
            sigma_attitude_tilt_rad: 0.3f64.to_radians(),
            sigma_attitude_yaw_rad: 1.0f64.to_radians(),
            attitude_error_tau_s: 10.0,
            attitude_delay: true,
            attitude_delay_s: 0.025,
        }
    }
}

impl SensorParams {
    /// Every error source off: the sensors report the simulated truth exactly.
    pub fn ideal() -> Self {
        Self {
            noise: false,
            quantisation: false,
            friction: false,
            calibration_errors: false,
            attitude_error: false,
            attitude_delay: false,
            ..Self::default()
        }
    }
}

/// The simulated truth a sample is measured from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Sample time (s).
    pub t_s: f64,
    /// Unit tangent at the base exit, away from the base (truth frame).
    pub base_tangent: Vector3<f64>,
    /// Axial force at the base (N).
    pub base_tension_n: f64,
    /// Unit tangent at the drone, away from the base (truth frame).
    pub drone_tangent: Vector3<f64>,
    /// Axial force at the drone (N).
    pub drone_tension_n: f64,
    /// True attitude, body FLU → base.
    pub q_body_to_base: UnitQuaternion<f64>,
    /// Force on the tension sensor's spring arm (N).
    pub tension_sensor_n: f64,
    /// Length the encoder counts (unstretched tether past it, calibrated) (m).
    pub payout_m: f64,
    /// Drone attachment point (m, base frame).
    pub drone_pos_m: Vector3<f64>,
    /// The base (rover) body's attitude, body → truth frame: the base angle sensor turns
    /// with it (`sim::base`).
    pub base_q: UnitQuaternion<f64>,
    /// The rover's true `(roll, pitch)` (rad) when the base moves: its own attitude sensor
    /// reports it (with noise) in the log.
    pub base_attitude: Option<(f64, f64)>,
}

/// One stick-slip axis: the arm's angle and its friction behaviour.
#[derive(Debug, Clone, Copy)]
struct Axis {
    /// Arm angle (rad).
    angle_rad: f64,
}

impl Axis {
    /// Moves the arm toward `target_rad` given the force across the axis per radian of
    /// misalignment scale `tension_n` (the tether tension times the lever fraction).
    fn update(&mut self, target_rad: f64, tension_n: f64, p: &SensorParams) {
        if !p.friction {
            self.angle_rad = target_rad;
            return;
        }
        let d = wrap(target_rad - self.angle_rad);
        let f = tension_n.max(0.0) * d.abs().min(FRAC_PI_2).sin();
        if f > p.static_friction_n {
            let fk = p.static_friction_n * p.kinetic_friction_ratio;
            let lag = (fk / tension_n).min(1.0).asin();
            self.angle_rad = target_rad - d.signum() * lag;
        }
    }
}

/// Wraps an angle into (−π, π].
pub fn wrap(a: f64) -> f64 {
    let mut x = a.rem_euclid(2.0 * PI);
    if x > PI {
        x -= 2.0 * PI;
    }
    x
}

/// Sensor state: gimbal arm angles (friction memory) and the attitude-error process.
#[derive(Debug, Clone)]
pub struct Sensors {
    /// Parameters.
    params: SensorParams,
    /// Base gimbal azimuth arm.
    base_az: Axis,
    /// Base gimbal elevation arm (in the vertical plane at the arm's azimuth).
    base_el: Axis,
    /// Drone gimbal axis a.
    drone_a: Axis,
    /// Drone gimbal axis b.
    drone_b: Axis,
    /// Attitude error (roll, pitch, yaw) (rad).
    att_err: Vector3<f64>,
    /// Time of the previous sample (s).
    last_t_s: Option<f64>,
    /// True attitudes of the recent samples, oldest first (for the attitude time skew).
    attitude_history: VecDeque<(f64, UnitQuaternion<f64>)>,
}

impl Sensors {
    /// Sensors whose arms start aligned with the given truth.
    pub fn new(params: SensorParams, truth: &Truth) -> Self {
        let mut s = Self {
            params,
            base_az: Axis { angle_rad: 0.0 },
            base_el: Axis { angle_rad: 0.0 },
            drone_a: Axis { angle_rad: 0.0 },
            drone_b: Axis { angle_rad: 0.0 },
            att_err: Vector3::zeros(),
            last_t_s: None,
            attitude_history: VecDeque::new(),
        };
        let t = s.base_sensor_tangent(&(truth.base_q.inverse() * truth.base_tangent));
        s.base_az.angle_rad = t.y.atan2(t.x);
        s.base_el.angle_rad = t.z.atan2((t.x * t.x + t.y * t.y).sqrt());
        let (a, b) =
            gimbal_from_tangent(&truth.drone_tangent, &s.gimbal_frame(&truth.q_body_to_base));
        s.drone_a.angle_rad = a;
        s.drone_b.angle_rad = b;
        s
    }

    /// Parameters.
    pub fn params(&self) -> &SensorParams {
        &self.params
    }

    /// The base tangent in the (possibly tilted) base sensor frame, from the tangent in
    /// the rover body's frame (the mounting tilt of the sensor on the rover).
    fn base_sensor_tangent(&self, t_truth: &Vector3<f64>) -> Vector3<f64> {
        let p = &self.params;
        if !p.calibration_errors || p.base_tilt_rad == 0.0 {
            return *t_truth;
        }
        let axis = Vector3::new(
            -p.base_tilt_azimuth_rad.sin(),
            p.base_tilt_azimuth_rad.cos(),
            0.0,
        );
        // The sensor's z axis leans toward the tilt azimuth; a vector in the sensor frame is
        // the truth vector rotated back.
        let r =
            UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), p.base_tilt_rad);
        r.inverse() * t_truth
    }

    /// Orientation of the drone gimbal's frame (body frame with the mounting error).
    fn gimbal_frame(&self, q_true: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        let p = &self.params;
        if !p.calibration_errors {
            return *q_true;
        }
        let m = p.gimbal_misalignment_rad;
        q_true * UnitQuaternion::from_euler_angles(m[0], m[1], m[2])
    }

    /// Calibration (non-linearity + scale around `ref_rad`) of one axis reading.
    fn calibrate(&self, angle_rad: f64, axis: usize, ref_rad: f64) -> f64 {
        let p = &self.params;
        if !p.calibration_errors {
            return angle_rad;
        }
        // Each axis has its own non-linearity phase (fixed, so every flight of one
        // hardware sees the same error).
        let phase = [0.3, 1.9, 4.1, 5.2][axis];
        let inl = p.nonlinearity_rad[0] * (angle_rad + phase).sin()
            + p.nonlinearity_rad[1] * (2.0 * angle_rad + 2.0 * phase).sin();
        angle_rad + inl + p.angle_scale_errors[axis] * (angle_rad - ref_rad)
    }

    fn noise(&self, rng: &mut ChaCha8Rng, sigma: f64) -> f64 {
        if self.params.noise && sigma > 0.0 {
            sigma * rng.sample::<f64, _>(StandardNormal)
        } else {
            0.0
        }
    }

    fn quantise(&self, x: f64, lsb: f64) -> f64 {
        if self.params.quantisation && lsb > 0.0 {
            (x / lsb).round() * lsb
        } else {
            x
        }
    }

    /// The tension sensor reading for an axial force `tension_n` (N). Also used by the
    /// winch controller, which reads the same sensor.
    pub fn tension_reading_n(&self, tension_n: f64, rng: &mut ChaCha8Rng) -> f64 {
        let p = &self.params;
        let mut x = tension_n;
        if p.calibration_errors {
            x = x * (1.0 + p.tension_scale_error) + p.tension_offset_n;
        }
        x += self.noise(rng, p.sigma_tension_n);
        self.quantise(x, p.tension_lsb_n)
    }

    /// The true attitude `attitude_delay_s` before `truth.t_s` (interpolated between the
    /// recorded samples; the oldest one before the history covers the delay), after
    /// recording the current one. Without the skew: the current attitude.
    fn delayed_attitude(&mut self, truth: &Truth) -> UnitQuaternion<f64> {
        let p = &self.params;
        if !p.attitude_delay || p.attitude_delay_s <= 0.0 {
            return truth.q_body_to_base;
        }
        let h = &mut self.attitude_history;
        if h.back().is_some_and(|(t, _)| *t > truth.t_s) {
            // Time went backwards: start over.
            h.clear();
        }
        if h.back().is_some_and(|(t, _)| *t == truth.t_s) {
            // A repeated sample time (an external step of zero length): replace it.
            h.pop_back();
        }
        h.push_back((truth.t_s, truth.q_body_to_base));
        let want = truth.t_s - p.attitude_delay_s;
        // Keep one sample at or before `want`.
        while h.len() > 2 && h[1].0 <= want {
            h.pop_front();
        }
        let (t0, q0) = h[0];
        if want <= t0 {
            return q0;
        }
        match h.iter().find(|(t, _)| *t >= want) {
            Some(&(t1, q1)) if t1 > t0 => q0.slerp(&q1, (want - t0) / (t1 - t0)),
            _ => truth.q_body_to_base,
        }
    }

    /// Measures one sample.
    pub fn measure(&mut self, truth: &Truth, rng: &mut ChaCha8Rng) -> LogRow {
        let p = self.params;
        // Base gimbal: azimuth arm first, then the elevation in the arm's vertical plane;
        // the gimbal turns with the rover body.
        let t = self.base_sensor_tangent(&(truth.base_q.inverse() * truth.base_tangent));
        let horiz = (t.x * t.x + t.y * t.y).sqrt();
        let leaning_back = self.base_el.angle_rad > FRAC_PI_2;
        let az_target = t.y.atan2(t.x) + if leaning_back { PI } else { 0.0 };
        if horiz > 1e-9 {
            self.base_az
                .update(az_target, truth.base_tension_n * horiz, &p);
        }
        self.base_az.angle_rad = wrap(self.base_az.angle_rad);
        let (sa, ca) = self.base_az.angle_rad.sin_cos();
        let el_target = t.z.atan2(t.x * ca + t.y * sa);
        self.base_el.update(el_target, truth.base_tension_n, &p);

        // Drone gimbal, in the (misaligned) gimbal frame of the true attitude.
        let (a_t, b_t) = gimbal_from_tangent(
            &truth.drone_tangent,
            &self.gimbal_frame(&truth.q_body_to_base),
        );
        self.drone_b.update(b_t, truth.drone_tension_n, &p);
        self.drone_a.update(
            a_t,
            truth.drone_tension_n * self.drone_b.angle_rad.cos(),
            &p,
        );

        let alpha =
            self.calibrate(self.base_az.angle_rad, 0, 0.0) + self.noise(rng, p.sigma_alpha_o_rad);
        let beta_o = self.calibrate(self.base_el.angle_rad, 1, FRAC_PI_4)
            + self.noise(rng, p.sigma_beta_o_rad);
        let ga =
            self.calibrate(self.drone_a.angle_rad, 2, 0.0) + self.noise(rng, p.sigma_gimbal_rad);
        let gb =
            self.calibrate(self.drone_b.angle_rad, 3, 0.0) + self.noise(rng, p.sigma_gimbal_rad);

        // Attitude estimate error: first-order Gauss–Markov per axis.
        if p.attitude_error {
            let dt = self.last_t_s.map_or(0.0, |t0| (truth.t_s - t0).max(0.0));
            let phi = (-dt / p.attitude_error_tau_s).exp();
            let k = (1.0 - phi * phi).sqrt();
            let sig = [
                p.sigma_attitude_tilt_rad,
                p.sigma_attitude_tilt_rad,
                p.sigma_attitude_yaw_rad,
            ];
            for (i, s) in sig.iter().enumerate() {
                let w: f64 = rng.sample(StandardNormal);
                self.att_err[i] = if self.last_t_s.is_none() {
                    s * w
                } else {
                    phi * self.att_err[i] + k * s * w
                };
            }
        }
        self.last_t_s = Some(truth.t_s);
        let q_seen = self.delayed_attitude(truth);
        let q_est = if p.attitude_error {
            let e = self.att_err;
            q_seen * UnitQuaternion::from_euler_angles(e[0], e[1], e[2])
        } else {
            q_seen
        };
        let q = q_est.into_inner();

        let mut length = truth.payout_m;
        if p.calibration_errors {
            length *= 1.0 + p.length_scale_error;
        }
        length += self.noise(rng, p.sigma_length_m);
        let tension = self.tension_reading_n(truth.tension_sensor_n, rng);
        // The rover's own attitude sensor: white noise on roll and pitch.
        let base_attitude = truth.base_attitude.map(|(roll, pitch)| {
            let s = p.sigma_base_attitude_rad;
            BaseAttitude {
                roll_rad: roll + self.noise(rng, s),
                pitch_rad: pitch + self.noise(rng, s),
            }
        });

        LogRow {
            t_s: truth.t_s,
            alpha_o_rad: wrap(self.quantise(alpha, p.angle_lsb_rad)),
            beta_o_rad: self.quantise(beta_o, p.angle_lsb_rad),
            beta_d_rad: None,
            gimbal: Some(Gimbal {
                a_rad: self.quantise(ga, p.angle_lsb_rad),
                b_rad: self.quantise(gb, p.angle_lsb_rad),
            }),
            q_wxyz: Some([q.w, q.i, q.j, q.k]),
            length_m: self.quantise(length, p.length_lsb_m),
            tension_n: Some(tension),
            gt_m: Some([
                truth.drone_pos_m.x,
                truth.drone_pos_m.y,
                truth.drone_pos_m.z,
            ]),
            base_attitude,
        }
    }
}

use std::f64::consts::FRAC_PI_4;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::frames::{drone_tether_angle, tangent_from_angles};
    use rand::SeedableRng;

    fn truth(alpha: f64, beta_o: f64, beta_d: f64, tension: f64) -> Truth {
        Truth {
            t_s: 0.0,
            base_tangent: tangent_from_angles(alpha, beta_o),
            base_tension_n: tension,
            drone_tangent: tangent_from_angles(alpha, beta_d),
            drone_tension_n: tension + 0.5,
            tension_sensor_n: tension,
            q_body_to_base: UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7),
            payout_m: 3.0,
            drone_pos_m: Vector3::new(1.0, 2.0, 3.0),
            base_q: UnitQuaternion::identity(),
            base_attitude: None,
        }
    }

    #[test]
    fn ideal_sensors_report_the_truth() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let tr = truth(0.7, 0.8, 1.1, 3.5);
        let mut s = Sensors::new(SensorParams::ideal(), &tr);
        let row = s.measure(&tr, &mut rng);
        assert!((row.alpha_o_rad - 0.7).abs() < 1e-12);
        assert!((row.beta_o_rad - 0.8).abs() < 1e-12);
        let g = row.gimbal.unwrap();
        let q = crate::estimator::frames::quaternion_wxyz(
            row.q_wxyz.unwrap()[0],
            row.q_wxyz.unwrap()[1],
            row.q_wxyz.unwrap()[2],
            row.q_wxyz.unwrap()[3],
        )
        .unwrap();
        let ang = drone_tether_angle(g.a_rad, g.b_rad, &q, row.alpha_o_rad);
        assert!((ang.beta_d_rad - 1.1).abs() < 1e-9);
        assert_eq!(row.length_m, 3.0);
        assert_eq!(row.tension_n, Some(3.5));
    }

    #[test]
    fn friction_dead_band_scales_with_tension() {
        let p = SensorParams {
            friction: true,
            ..SensorParams::ideal()
        };
        for tension in [1.0, 3.5] {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let tr0 = truth(0.7, 0.8, 1.1, tension);
            let mut s = Sensors::new(p, &tr0);
            // Creep the true elevation up slowly; the arm sticks until the force across
            // it exceeds F_s, then lags by asin(F_k/T).
            let mut max_lag: f64 = 0.0;
            for k in 1..2000 {
                let tr = truth(0.7, 0.8 + k as f64 * 1e-4, 1.1, tension);
                let row = s.measure(&tr, &mut rng);
                max_lag = max_lag.max(tr.base_tangent.z.asin() - row.beta_o_rad);
            }
            let want = (0.029 / tension).asin();
            assert!(
                (max_lag - want).abs() < 2e-4,
                "T={tension}: {max_lag} vs {want}"
            );
        }
    }

    #[test]
    fn base_tilt_biases_elevation_by_direction() {
        let p = SensorParams {
            calibration_errors: true,
            nonlinearity_rad: [0.0, 0.0],
            angle_scale_errors: [0.0; 4],
            ..SensorParams::ideal()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let tilt = p.base_tilt_rad;
        for (alpha, sign) in [
            (p.base_tilt_azimuth_rad, 1.0),
            (p.base_tilt_azimuth_rad + PI, -1.0),
        ] {
            let tr = truth(alpha, 0.8, 1.1, 3.5);
            let mut s = Sensors::new(p, &tr);
            let row = s.measure(&tr, &mut rng);
            assert!(
                (row.beta_o_rad - 0.8 - sign * tilt).abs() < 1e-6,
                "{}",
                row.beta_o_rad
            );
        }
    }

    #[test]
    fn the_base_sensor_turns_with_the_rover_and_its_attitude_is_logged() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut tr = truth(0.7, 0.8, 1.1, 3.5);
        // The rover pitched 5° (its z axis toward +x): the sensor reads the tangent in the
        // rover's frame, the truth rotated back.
        let q = UnitQuaternion::from_euler_angles(0.0, 5f64.to_radians(), 0.0);
        tr.base_q = q;
        tr.base_attitude = Some((0.0, 5f64.to_radians()));
        let mut s = Sensors::new(SensorParams::ideal(), &tr);
        let row = s.measure(&tr, &mut rng);
        let t = q.inverse() * tr.base_tangent;
        assert!((row.alpha_o_rad - t.y.atan2(t.x)).abs() < 1e-12);
        assert!((row.beta_o_rad - t.z.asin()).abs() < 1e-12);
        assert!((row.beta_o_rad - 0.8).abs() > 0.02, "{}", row.beta_o_rad);
        assert_eq!(
            row.base_attitude,
            Some(BaseAttitude {
                roll_rad: 0.0,
                pitch_rad: 5f64.to_radians()
            })
        );
        // With noise: the rover's attitude sensor's own σ.
        let p = SensorParams {
            noise: true,
            sigma_alpha_o_rad: 0.0,
            sigma_beta_o_rad: 0.0,
            sigma_gimbal_rad: 0.0,
            sigma_length_m: 0.0,
            sigma_tension_n: 0.0,
            ..SensorParams::ideal()
        };
        let mut s = Sensors::new(p, &tr);
        let n = 20_000;
        let ss: f64 = (0..n)
            .map(|_| {
                s.measure(&tr, &mut rng)
                    .base_attitude
                    .unwrap()
                    .roll_rad
                    .powi(2)
            })
            .sum();
        let sd = (ss / n as f64).sqrt();
        assert!(
            (sd - p.sigma_base_attitude_rad).abs() < 0.03 * p.sigma_base_attitude_rad,
            "{sd}"
        );
    }

    #[test]
    fn noise_has_the_table_ii_sigma() {
        let p = SensorParams {
            noise: true,
            ..SensorParams::ideal()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let tr = truth(0.7, 0.8, 1.1, 3.5);
        let mut s = Sensors::new(p, &tr);
        let n = 20_000;
        let mut ss = 0.0;
        for _ in 0..n {
            let r = s.measure(&tr, &mut rng);
            ss += (r.beta_o_rad - 0.8).powi(2);
        }
        let sd = (ss / n as f64).sqrt();
        assert!((sd - 0.0096).abs() < 0.0003, "{sd}");
    }

    #[test]
    fn logged_attitude_lags_the_gimbal_by_the_delay() {
        let p = SensorParams {
            attitude_delay: true,
            ..SensorParams::ideal()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        // The drone rolls at 0.5 rad/s; samples at 50 Hz.
        let at = |t: f64| {
            let mut tr = truth(0.7, 0.8, 1.1, 3.5);
            tr.t_s = t;
            tr.q_body_to_base = UnitQuaternion::from_euler_angles(0.5 * t, 0.0, 0.3);
            tr
        };
        let mut s = Sensors::new(p, &at(0.0));
        let mut last = None;
        for k in 0..50 {
            last = Some(s.measure(&at(k as f64 * 0.02), &mut rng));
        }
        let q = last.unwrap().q_wxyz.unwrap();
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        let t = 49.0 * 0.02;
        let want = at(t - p.attitude_delay_s).q_body_to_base;
        assert!(q.angle_to(&want) < 1e-9, "{}", q.angle_to(&want));
        // ... and is not the current attitude (the check can fail).
        assert!(q.angle_to(&at(t).q_body_to_base) > 0.5 * 0.5 * p.attitude_delay_s);
        // Off: the current attitude.
        let mut s = Sensors::new(SensorParams::ideal(), &at(0.0));
        let r = s.measure(&at(t), &mut rng).q_wxyz.unwrap();
        let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r[0], r[1], r[2], r[3]));
        assert!(r.angle_to(&at(t).q_body_to_base) < 1e-12);
    }
}
