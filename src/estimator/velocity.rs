//! The drone's velocity from the tether (issue 16): a constant-velocity Kalman filter over
//! the estimates' positions, in sample order. Pure and stateful: time is the estimates'
//! `t_s`, no clock.
//!
//! Why: PX4's EKF2 gets its velocity from the IMU, corrected by the positions alone; with
//! a noisy IMU (PX4 SIH's is 3–6× noisier than EKF2's defaults assume) its velocity is off
//! by 0.1–0.16 m/s and the vehicle wanders around its own setpoint. The tether's
//! positions, 50 per second, hold the velocity too: their error is mostly a slowly
//! varying model error, whose rate is small, plus sample noise that a filter averages.
//!
//! The state is `[p; v]` (local NED, m and m/s) with white acceleration of std-dev
//! `accel_sigma_mps2` (the drone's manoeuvres) as the process noise. Each estimate is a
//! measurement of `p` with its sensor-noise covariance (the part of its covariance that
//! changes from sample to sample) plus the model error's share that a slowly varying bias
//! does not cancel, `model_error_share` of the rest. An estimate whose covariance the
//! consistency monitor grew (the tether is not behaving as a hanging chain: its position
//! jumps are transients, not a slow bias) counts with its whole covariance and gives no
//! velocity; so does a position farther from the prediction than the 99.9 % bound of its
//! innovation, which restarts the filter (without these two rules a first version sent,
//! on a swinging 4.3 m tether in SITL, 0.4–0.6 m/s where the vehicle flew 0.2 m/s, with a
//! std-dev of 0.07–0.08 m/s). The
//! velocity goes out only once its std-dev is below `max_sigma_mps`; a gap longer than
//! `max_gap_s` (or time going backwards) starts the filter again, since nothing says how
//! the drone moved meanwhile.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// The filter's settings (`[estimator] velocity_*`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityParams {
    /// Std-dev of the drone's acceleration, as white noise (m/s²).
    pub accel_sigma_mps2: f64,
    /// Share of the model-error covariance (the estimate's covariance less its sensor
    /// noise) counted as sample-to-sample noise (0..1).
    pub model_error_share: f64,
    /// Longest gap between estimates the filter bridges (s).
    pub max_gap_s: f64,
    /// Largest per-axis velocity std-dev that is passed on (m/s).
    pub max_sigma_mps: f64,
}

impl Default for VelocityParams {
    fn default() -> Self {
        Self {
            accel_sigma_mps2: 1.0,
            model_error_share: 0.1,
            max_gap_s: 0.5,
            max_sigma_mps: 0.3,
        }
    }
}

/// A velocity estimate (local NED).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Velocity {
    /// Velocity (m/s, NED).
    pub ned_mps: Vector3<f64>,
    /// Its covariance (m²/s², NED).
    pub cov_ned_m2s2: Matrix3<f64>,
}

/// The filter's state.
#[derive(Debug, Clone)]
pub struct VelocityFilter {
    /// Settings.
    params: VelocityParams,
    /// Time (s), state `[p; v]` and covariance of the last update.
    state: Option<(f64, Vector6<f64>, Matrix6<f64>)>,
}

/// Initial velocity std-dev of a (re)started filter (m/s): a drone near its limits.
const INITIAL_SIGMA_MPS: f64 = 2.0;

/// Normalised innovation squared beyond which the filter starts again: χ²(3) at 99.9 %.
const NIS_RESTART: f64 = 16.27;

impl VelocityFilter {
    /// A filter with no history.
    pub fn new(params: VelocityParams) -> Self {
        Self {
            params,
            state: None,
        }
    }

    /// One estimate at `t_s` with its NED position, total covariance and sensor-noise
    /// covariance (m, m²), in sample order, `grown` when the consistency monitor grew its
    /// covariance; the velocity when it is known well enough.
    pub fn update(
        &mut self,
        t_s: f64,
        position_ned_m: &Vector3<f64>,
        covariance_ned_m2: &Matrix3<f64>,
        sensor_cov_ned_m2: &Matrix3<f64>,
        grown: bool,
    ) -> Option<Velocity> {
        let p = &self.params;
        let finite = position_ned_m.iter().all(|x| x.is_finite())
            && covariance_ned_m2.iter().all(|x| x.is_finite())
            && sensor_cov_ned_m2.iter().all(|x| x.is_finite());
        if !finite || !t_s.is_finite() {
            return None;
        }
        // The measurement noise: the sensor part in full, a share of the model error.
        let model = covariance_ned_m2 - sensor_cov_ned_m2;
        let share = if grown { 1.0 } else { p.model_error_share };
        let r = sensor_cov_ned_m2 + model * share;
        let r = (r + r.transpose()) * 0.5;
        let restart = match &self.state {
            None => true,
            Some((t0, _, _)) => !(t_s > *t0 && t_s - *t0 <= p.max_gap_s),
        };
        if restart {
            let mut x = Vector6::zeros();
            x.fixed_rows_mut::<3>(0).copy_from(position_ned_m);
            let mut c = Matrix6::zeros();
            c.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
            c.fixed_view_mut::<3, 3>(3, 3)
                .copy_from(&(Matrix3::identity() * INITIAL_SIGMA_MPS.powi(2)));
            self.state = Some((t_s, x, c));
            return None;
        }
        let (t0, x, c) = self.state.as_ref()?;
        let dt = t_s - t0;
        // Predict: p += v dt; white acceleration.
        let mut f = Matrix6::identity();
        f.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(Matrix3::identity() * dt));
        let q_a = p.accel_sigma_mps2.powi(2);
        let mut q = Matrix6::zeros();
        let i3 = Matrix3::identity();
        q.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(i3 * (q_a * dt.powi(4) / 4.0)));
        q.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(i3 * (q_a * dt.powi(3) / 2.0)));
        q.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(i3 * (q_a * dt.powi(3) / 2.0)));
        q.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(i3 * (q_a * dt * dt)));
        let xp = f * x;
        let cp = f * c * f.transpose() + q;
        // Update with the position: H = [I 0].
        let s = cp.fixed_view::<3, 3>(0, 0) + r;
        let Some(s_inv) = s.try_inverse() else {
            self.state = None;
            return None;
        };
        let innov = position_ned_m - xp.fixed_rows::<3>(0);
        if innov.dot(&(s_inv * innov)) > NIS_RESTART {
            // Off the track the filter predicts: start again from this position.
            self.state = None;
            return self.update(
                t_s,
                position_ned_m,
                covariance_ned_m2,
                sensor_cov_ned_m2,
                grown,
            );
        }
        let k = cp.fixed_view::<6, 3>(0, 0) * s_inv;
        let xn = xp + k * innov;
        // Joseph form keeps the covariance symmetric and positive.
        let mut kh = Matrix6::zeros();
        kh.fixed_view_mut::<6, 3>(0, 0).copy_from(&k);
        let ikh = Matrix6::identity() - kh;
        let cn = ikh * cp * ikh.transpose() + k * r * k.transpose();
        let cn = (cn + cn.transpose()) * 0.5;
        self.state = Some((t_s, xn, cn));
        let cov_v: Matrix3<f64> = cn.fixed_view::<3, 3>(3, 3).into();
        let worst = (0..3).map(|i| cov_v[(i, i)]).fold(0.0, f64::max).sqrt();
        (!grown && worst <= p.max_sigma_mps).then(|| Velocity {
            ned_mps: xn.fixed_rows::<3>(3).into(),
            cov_ned_m2s2: cov_v,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(
        f: &mut VelocityFilter,
        path: impl Fn(f64) -> Vector3<f64>,
        noise: impl Fn(usize) -> Vector3<f64>,
        sd: f64,
        t: std::ops::Range<usize>,
    ) -> Vec<(f64, Option<Velocity>)> {
        let cov = Matrix3::identity() * (sd * sd);
        t.map(|k| {
            let t_s = k as f64 * 0.02;
            (
                t_s,
                f.update(t_s, &(path(t_s) + noise(k)), &cov, &cov, false),
            )
        })
        .collect()
    }

    /// A deterministic, roughly white sequence in [-1, 1] (no RNG needed).
    fn jitter(k: usize, axis: usize) -> f64 {
        let x = ((k * 7919 + axis * 104_729) % 1009) as f64 / 1009.0;
        2.0 * x - 1.0
    }

    #[test]
    fn a_steady_drift_is_found_and_its_covariance_covers_the_error() {
        let v_true = Vector3::new(0.2, -0.1, 0.05);
        let mut f = VelocityFilter::new(VelocityParams::default());
        let out = run(
            &mut f,
            |t| Vector3::new(1.0, 2.0, -2.0) + v_true * t,
            |k| Vector3::new(jitter(k, 0), jitter(k, 1), jitter(k, 2)) * 0.01,
            0.01 / 3f64.sqrt(),
            0..500,
        );
        // None at first (the filter starts with a velocity std-dev of 2 m/s).
        assert!(out[0].1.is_none() && out[1].1.is_none());
        let (mut nees, mut sq, mut n) = (0.0, 0.0, 0);
        for (t, v) in &out {
            let Some(v) = v else { continue };
            if *t < 2.0 {
                continue;
            }
            let e = v.ned_mps - v_true;
            sq += e.norm_squared();
            nees += e.dot(&(v.cov_ned_m2s2.try_inverse().unwrap() * e));
            n += 1;
        }
        assert!(n > 350, "{n} velocities");
        // 6 mm of sample noise at 50 Hz, 1 m/s² of process noise: a few cm/s.
        let rms = (sq / n as f64).sqrt();
        assert!(rms < 0.06, "RMS velocity error {rms} m/s");
        // Consistent or conservative (white measurement noise of the stated std-dev).
        assert!(nees / (n as f64) < 3.0, "mean NEES {}", nees / n as f64);
    }

    #[test]
    fn a_gap_or_a_step_back_in_time_restarts_it_and_bad_input_is_refused() {
        let mut f = VelocityFilter::new(VelocityParams::default());
        let c = Matrix3::identity() * 1e-4;
        let p = |t: f64| Vector3::new(0.3 * t, 0.0, -2.0);
        let mut last = None;
        for k in 0..200 {
            let t = k as f64 * 0.02;
            last = f.update(t, &p(t), &c, &c, false);
        }
        assert!((last.unwrap().ned_mps.x - 0.3).abs() < 0.01);
        // 0.6 s later (beyond max_gap_s 0.5): started again, no velocity yet.
        assert!(f.update(4.6, &p(4.6), &c, &c, false).is_none());
        // Time going backwards: started again.
        assert!(f.update(1.0, &p(1.0), &c, &c, false).is_none());
        // Non-finite input: refused, the state kept.
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert!(f.update(1.02, &nan, &c, &c, false).is_none());
        assert!(f.update(1.02, &p(1.02), &c, &c, false).is_none());
    }

    #[test]
    fn a_large_model_error_makes_it_slower_to_trust() {
        // The same samples with a 10 cm model error (covariance beyond the sensor part)
        // give a larger velocity std-dev than with none.
        let sensor = Matrix3::identity() * 1e-4;
        let total = sensor + Matrix3::identity() * 0.01;
        let (mut a, mut b) = (
            VelocityFilter::new(VelocityParams::default()),
            VelocityFilter::new(VelocityParams::default()),
        );
        let (mut va, mut vb) = (None, None);
        for k in 0..100 {
            let t = k as f64 * 0.02;
            let p = Vector3::new(0.1 * t, 0.0, -2.0);
            va = a.update(t, &p, &sensor, &sensor, false);
            vb = b.update(t, &p, &total, &sensor, false);
        }
        let (va, vb) = (va.unwrap(), vb.unwrap());
        assert!(vb.cov_ned_m2s2.trace() > va.cov_ned_m2s2.trace());
        // A grown estimate gives none (the filter still takes it in).
        let p = Vector3::new(0.2, 0.0, -2.0);
        assert!(a.update(2.0, &p, &total, &sensor, true).is_none());
        assert!(a.update(2.02, &p, &sensor, &sensor, false).is_some());
    }

    #[test]
    fn a_jump_off_the_predicted_track_restarts_it() {
        let mut f = VelocityFilter::new(VelocityParams::default());
        let c = Matrix3::identity() * 1e-4;
        let mut last = None;
        for k in 0..100 {
            let t = k as f64 * 0.02;
            last = f.update(t, &Vector3::new(0.1 * t, 0.0, -2.0), &c, &c, false);
        }
        assert!((last.unwrap().ned_mps.x - 0.1).abs() < 0.01);
        // 0.5 m off in 20 ms: no velocity of 25 m/s, but a new start.
        assert!(f
            .update(2.0, &Vector3::new(0.7, 0.0, -2.0), &c, &c, false)
            .is_none());
    }
}
