//! The estimate's scatter about a smooth path: what the motion check adds when the
//! tether whips.
//!
//! A drone's position is smooth over a second (its acceleration changes slowly); a
//! tether's transverse mode is not (1–2.5 Hz on 3–5 m of tether, `√(T/μ)/2L`). When the
//! mode is excited, the tether-based estimate oscillates about the drone by its amplitude
//! while the sensors agree with each other, so no redundancy check sees it; but the
//! estimate itself shows it. [`Scatter`] keeps the last [`WINDOW_S`] of estimates, fits a
//! quadratic in time per axis (a smooth path: position, velocity, a constant
//! acceleration) and compares the residuals' covariance with what the estimate's
//! covariance already allows: the sensor noise and the model-error term (which stands
//! for unmodelled tether dynamics up to its size). The excess, when its largest axis is
//! beyond [`FLOOR_M`], is the part of the oscillation the covariance does not cover: the
//! estimate's error while the drone itself moves smoothly. Measured on a
//! PX4 SITL flight of a 2.5 m circle at 3.5 m, where the simulated tether's first mode
//! grew over three laps until 13 % of the estimates were beyond 3σ
//! (docs/results/estimate-honesty.md, "A whipping tether").

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use std::collections::VecDeque;

/// Length of the window the smooth path is fitted over (s): long enough to hold a whole
/// period of the slowest mode (1 Hz), short enough that a drone's acceleration is about
/// constant in it.
pub const WINDOW_S: f64 = 1.0;
/// Fewest estimates in the window for a fit (three parameters per axis, and enough left
/// to estimate a scatter).
const MIN_SAMPLES: usize = 10;
/// A gap longer than this (s) starts the window afresh (a hold, a lost link).
const MAX_GAP_S: f64 = 0.3;
/// Smallest excess std-dev (m, largest axis) that counts: below it the scatter is the
/// drone's own jerk and the fit's own noise.
pub const FLOOR_M: f64 = 0.01;

/// The window of recent estimates (time, position in the base frame, sensor covariance).
#[derive(Debug, Clone, Default)]
pub struct Scatter {
    window: VecDeque<(f64, Vector3<f64>, Matrix3<f64>)>,
}

impl Scatter {
    /// An empty window.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds an estimate (in time order) and returns the scatter beyond the sensor noise
    /// and `allowed_m2` (the rest of the estimate's covariance, m²), positive
    /// semi-definite, when its largest axis exceeds [`FLOOR_M`].
    pub fn push(
        &mut self,
        t_s: f64,
        position_m: &Vector3<f64>,
        sensor_cov_m2: &Matrix3<f64>,
        allowed_m2: &Matrix3<f64>,
    ) -> Option<Matrix3<f64>> {
        if !(t_s.is_finite() && position_m.iter().all(|v| v.is_finite())) {
            return None;
        }
        match self.window.back() {
            Some((t0, ..)) if t_s <= *t0 || t_s - t0 > MAX_GAP_S => self.window.clear(),
            _ => {}
        }
        self.window.push_back((t_s, *position_m, *sensor_cov_m2));
        while self
            .window
            .front()
            .is_some_and(|(t, ..)| t_s - t > WINDOW_S)
        {
            self.window.pop_front();
        }
        let excess = self.excess()? - allowed_m2;
        let e = SymmetricEigen::new(excess);
        let largest = e.eigenvalues.max();
        (largest > FLOOR_M * FLOOR_M).then(|| {
            let clamped = e.eigenvalues.map(|v| v.max(0.0));
            e.eigenvectors * Matrix3::from_diagonal(&clamped) * e.eigenvectors.transpose()
        })
    }

    /// The residuals' covariance about the window's least-squares quadratic, less the
    /// mean sensor covariance (symmetric, may be indefinite); `None` with too few
    /// estimates or a degenerate spread in time.
    fn excess(&self) -> Option<Matrix3<f64>> {
        let n = self.window.len();
        if n < MIN_SAMPLES {
            return None;
        }
        let t_end = self.window.back()?.0;
        // Normal equations of p(τ) = c0 + c1 τ + c2 τ², τ = t − t_end (the same for all axes).
        let mut a = Matrix3::zeros();
        let mut b = Matrix3::zeros(); // column j: Σ τ^k p_j, rows k
        for (t, p, _) in &self.window {
            let tau = t - t_end;
            let phi = Vector3::new(1.0, tau, tau * tau);
            a += phi * phi.transpose();
            b += phi * p.transpose();
        }
        let coef = a.cholesky()?.solve(&b); // rows k, columns axes
        let mut r = Matrix3::zeros();
        let mut s = Matrix3::zeros();
        for (t, p, c) in &self.window {
            let tau = t - t_end;
            let phi = Vector3::new(1.0, tau, tau * tau);
            let res = p - coef.transpose() * phi;
            r += res * res.transpose();
            s += c;
        }
        // Unbiased: three parameters per axis fitted; the sensor noise scatters the same way.
        let dof = (n - 3) as f64;
        Some(r / dof - s / n as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// A drone flying a 2.5 m circle at 0.3 m/s seen at 30 Hz with 5 mm of white noise
    /// per axis, plus a transverse oscillation of `amp_m` at `hz` across the plane.
    fn flight(
        amp_m: f64,
        hz: f64,
        seconds: f64,
        allowed: Matrix3<f64>,
    ) -> Vec<Option<Matrix3<f64>>> {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut s = Scatter::new();
        let noise = 0.005;
        let cov = Matrix3::identity() * noise * noise;
        (0..(seconds * 30.0) as usize)
            .map(|k| {
                let t = k as f64 / 30.0;
                let w = 0.3 / 2.5;
                let (c, sn) = ((w * t).cos(), (w * t).sin());
                let across = Vector3::new(-sn, c, 0.0);
                let p = Vector3::new(2.5 * c, 2.5 * sn, 3.5)
                    + across * amp_m * (2.0 * std::f64::consts::PI * hz * t).sin()
                    + Vector3::from_fn(|_, _| noise * rng.sample::<f64, _>(StandardNormal));
                s.push(t, &p, &cov, &allowed)
            })
            .collect()
    }

    #[test]
    fn a_smooth_flight_adds_nothing_and_a_whip_adds_its_spread_across_the_plane() {
        let none = Matrix3::zeros();
        assert!(flight(0.0, 1.5, 60.0, none).iter().all(|v| v.is_none()));
        let whip = flight(0.10, 1.5, 60.0, none);
        let fired: Vec<&Matrix3<f64>> = whip.iter().skip(60).flatten().collect();
        assert!(
            fired.len() > whip.len() * 9 / 10,
            "{} of {}",
            fired.len(),
            whip.len()
        );
        // The oscillation's variance is amp²/2 = 5e-3 m²: the added spread is about that,
        // across the plane (which turns with the drone), not along the tether or up.
        let tops: Vec<f64> = fired
            .iter()
            .map(|v| SymmetricEigen::new(**v).eigenvalues.max())
            .collect();
        let top = tops.iter().sum::<f64>() / tops.len() as f64;
        assert!((4e-3..6e-3).contains(&top), "{top}");
        assert!(fired.iter().all(|v| v[(2, 2)] < 2e-4));
    }

    #[test]
    fn a_covariance_that_already_covers_the_whip_gains_nothing() {
        // 5e-3 m² of oscillation against 8e-3 m² already allowed on every axis.
        let allowed = Matrix3::identity() * 8e-3;
        assert!(flight(0.10, 1.5, 60.0, allowed).iter().all(|v| v.is_none()));
        // Against 2e-3 m²: about the rest, 3e-3 m², is added.
        let part = flight(0.10, 1.5, 60.0, Matrix3::identity() * 2e-3);
        let fired: Vec<f64> = part
            .iter()
            .skip(60)
            .flatten()
            .map(|v| SymmetricEigen::new(*v).eigenvalues.max())
            .collect();
        assert!(fired.len() > 1000, "{}", fired.len());
        let top = fired.iter().sum::<f64>() / fired.len() as f64;
        assert!((2e-3..4e-3).contains(&top), "{top}");
    }

    #[test]
    fn a_gap_or_time_going_back_starts_afresh_and_bad_values_are_ignored() {
        let mut s = Scatter::new();
        let c = Matrix3::zeros();
        for k in 0..20 {
            // A 10 cm square wave: scatter well above the floor.
            let y = if k % 2 == 0 { 0.1 } else { -0.1 };
            s.push(k as f64 * 0.03, &Vector3::new(0.0, y, 1.0), &c, &c);
        }
        assert!(s.push(0.6, &Vector3::new(0.0, 0.1, 1.0), &c, &c).is_some());
        // 0.5 s without an estimate: a new window, too short to say anything.
        assert!(s.push(1.1, &Vector3::new(0.0, -0.1, 1.0), &c, &c).is_none());
        assert_eq!(s.window.len(), 1);
        assert!(s.push(0.2, &Vector3::new(0.0, 0.1, 1.0), &c, &c).is_none());
        assert_eq!(s.window.len(), 1);
        assert!(s.push(f64::NAN, &Vector3::zeros(), &c, &c).is_none());
        assert!(s
            .push(0.25, &Vector3::new(f64::NAN, 0.0, 0.0), &c, &c)
            .is_none());
        assert_eq!(s.window.len(), 1);
    }
}
