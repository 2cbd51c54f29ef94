//! The tether's motion from the sample stream: smoothed rates of the base azimuth, the
//! two elevations and the free length ([`MotionRates`]), the inputs a motion-aware GP
//! adds to the paper's seven (`gp` module docs, "Inputs"). The residual of the catenary
//! depends on the direction of motion (gimbal and exit friction stick and slip one way or
//! the other) and on the tether's recent history, which the paper's inputs do not show.
//!
//! [`MotionTracker`] is fed each measurement in sample order with the sample's own time
//! stamp (time is data) and returns the rates at that sample from it and the samples
//! before it only (causal). Each rate is an exponential moving average, time constant `τ`,
//! of the finite differences between consecutive samples:
//! `r_k = r_{k−1} + a_k (Δx_k/Δt_k − r_{k−1})`, `a_k = 1 − exp(−Δt_k/τ)` (the azimuth's
//! difference wrapped to (−π, π]). The raw differences are mostly sensor noise (the
//! drone-side angle's 0.026 rad at 50 Hz differences to 1.8 rad/s); the average keeps the
//! direction of motion (a 0.2 m/s circle turns the azimuth at about 0.1 rad/s).
//!
//! `τ` is the model's: `train` records the one it trained with
//! ([`RATE_TIME_CONSTANT_S`] unless told otherwise) and the pipeline uses the loaded
//! model's, so a model is always given the rates it learnt from. 2 s, not the 0.5 s of
//! model files before version 7 ([`LEGACY_RATE_TIME_CONSTANT_S`]): a 0.5 s average still
//! carries a vehicle's jitter about its path, which the training flights may not have. A
//! simulator-trained model was worse than no model on 6–7 of 11 PX4 SITL flights with
//! 0.5 s (up to 1.25 ×) and on 1 of 11 with 2 s (1.01 ×), and no out-of-regime flight was
//! made worse (docs/results/gp-shifted.md, "The rates' time constant").
//!
//! Edge cases, so that `train`, `evaluate`, `replay` and the daemon agree:
//!
//! * the first sample, and the first after a reset, has all rates 0 (no motion known);
//! * a gap (`Δt >` [`MAX_GAP_S`]) or time going backwards (a new flight, a replay
//!   restarted) resets: that sample starts a new history with rates 0;
//! * a sample stamped at the same time as the previous one changes nothing and gets the
//!   current rates;
//! * a sample with a non-finite time or value changes nothing and gets the current rates
//!   (the pipeline refuses it anyway).
//!
//! Pure: no clock, no I/O.

use crate::estimator::catenary::TetherMeasurement;
use crate::estimator::frames::wrap_pi;

/// Time constant of the rates' moving average `train` gives a new model (s).
pub const RATE_TIME_CONSTANT_S: f64 = 2.0;
/// The time constant of the motion models written before it was recorded (model-file
/// versions up to 6, s).
pub const LEGACY_RATE_TIME_CONSTANT_S: f64 = 0.5;
/// Longest time constant a model may name (s): a longer average is no rate.
pub const MAX_RATE_TIME_CONSTANT_S: f64 = 60.0;
/// Longest gap between two samples that still continues a history (s); longer: reset.
pub const MAX_GAP_S: f64 = 1.0;

/// Rates of the measured tether at one sample (smoothed, causal).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotionRates {
    /// Base azimuth rate (rad/s).
    pub alpha_o_rad_s: f64,
    /// Base elevation rate (rad/s).
    pub beta_o_rad_s: f64,
    /// Drone-side elevation rate (rad/s).
    pub beta_d_rad_s: f64,
    /// Free-length rate (m/s, > 0 paying out).
    pub length_m_s: f64,
}

impl MotionRates {
    /// `[alpha_o, beta_o, beta_d, L]` rates, the order of the GP's motion inputs.
    pub fn as_array(&self) -> [f64; 4] {
        [
            self.alpha_o_rad_s,
            self.beta_o_rad_s,
            self.beta_d_rad_s,
            self.length_m_s,
        ]
    }
}

/// The state behind [`MotionRates`]: the previous sample and the current averages.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotionTracker {
    /// Previous accepted sample: time (s) and measurement.
    prev: Option<(f64, TetherMeasurement)>,
    /// Current averaged rates.
    rates: MotionRates,
}

impl MotionTracker {
    /// A tracker with no history.
    pub fn new() -> Self {
        Self::default()
    }

    /// The rates the last [`MotionTracker::update`] returned (0 before any).
    pub fn rates(&self) -> MotionRates {
        self.rates
    }

    /// Feeds the measurement `m` of the sample at `t_s` (s, the sample's time stamp) and
    /// returns the rates at that sample, averaged with time constant `tau_s` (module docs
    /// for the edge cases).
    pub fn update(&mut self, t_s: f64, m: &TetherMeasurement, tau_s: f64) -> MotionRates {
        let values = [m.alpha_o_rad, m.beta_o_rad, m.beta_d_rad, m.length_m];
        if !t_s.is_finite() || values.iter().any(|v| !v.is_finite()) {
            return self.rates;
        }
        let Some((t0, m0)) = self.prev else {
            self.prev = Some((t_s, *m));
            self.rates = MotionRates::default();
            return self.rates;
        };
        let dt = t_s - t0;
        if dt == 0.0 {
            return self.rates;
        }
        if !(0.0..=MAX_GAP_S).contains(&dt) {
            self.prev = Some((t_s, *m));
            self.rates = MotionRates::default();
            return self.rates;
        }
        let raw = [
            wrap_pi(m.alpha_o_rad - m0.alpha_o_rad) / dt,
            (m.beta_o_rad - m0.beta_o_rad) / dt,
            (m.beta_d_rad - m0.beta_d_rad) / dt,
            (m.length_m - m0.length_m) / dt,
        ];
        let a = 1.0 - (-dt / tau_s).exp();
        let mut r = self.rates.as_array();
        for (ri, xi) in r.iter_mut().zip(raw) {
            *ri += a * (xi - *ri);
        }
        self.rates = MotionRates {
            alpha_o_rad_s: r[0],
            beta_o_rad_s: r[1],
            beta_d_rad_s: r[2],
            length_m_s: r[3],
        };
        self.prev = Some((t_s, *m));
        self.rates
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// The time constant of the mechanism's tests (s).
    const TAU: f64 = LEGACY_RATE_TIME_CONSTANT_S;

    fn m(alpha: f64, beta_o: f64, beta_d: f64, length: f64) -> TetherMeasurement {
        TetherMeasurement {
            alpha_o_rad: alpha,
            beta_o_rad: beta_o,
            beta_d_rad: beta_d,
            length_m: length,
        }
    }

    /// A steady motion at 50 Hz: the rates converge to the true ones, with the sign of the
    /// direction; the first sample has none.
    #[test]
    fn steady_motion_converges_to_its_rates() {
        let mut tr = MotionTracker::new();
        let (wa, wb, wd, wl) = (-0.12, 0.02, -0.05, 0.1);
        let mut last = MotionRates::default();
        for k in 0..500 {
            let t = 10.0 + 0.02 * k as f64;
            let dt = t - 10.0;
            last = tr.update(
                t,
                &m(3.1 + wa * dt, 0.8 + wb * dt, 1.0 + wd * dt, 4.0 + wl * dt),
                TAU,
            );
            if k == 0 {
                assert_eq!(last, MotionRates::default(), "first sample: no rates");
            }
        }
        let want = [wa, wb, wd, wl];
        for (got, w) in last.as_array().into_iter().zip(want) {
            assert!((got - w).abs() < 1e-6, "{got} vs {w}");
        }
    }

    /// A slow turn with a 1 Hz jitter on top (a vehicle wobbling about its path): the
    /// longer time constant keeps the turn's rate and less of the jitter.
    #[test]
    fn a_longer_time_constant_keeps_the_direction_and_less_jitter() {
        let spread = |tau: f64| {
            let mut tr = MotionTracker::new();
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for k in 0..3000 {
                let t = 0.02 * k as f64;
                let a = 0.1 * t + 0.02 * (2.0 * PI * t).sin();
                let r = tr.update(t, &m(a, 0.8, 1.0, 4.0), tau).alpha_o_rad_s;
                if t > 30.0 {
                    (lo, hi) = (lo.min(r), hi.max(r));
                }
            }
            assert!(lo > 0.0, "τ {tau}: the direction is kept ({lo})");
            assert!(((lo + hi) / 2.0 - 0.1).abs() < 0.01, "τ {tau}: {lo}..{hi}");
            hi - lo
        };
        let (short, long) = (
            spread(LEGACY_RATE_TIME_CONSTANT_S),
            spread(RATE_TIME_CONSTANT_S),
        );
        // The jitter's rate is ±0.126 rad/s; a first-order average at 1 Hz passes
        // 1/√(1 + (2π τ)²) of it: 0.30 at 0.5 s, 0.08 at 2 s.
        assert!(long < 0.35 * short, "{long} vs {short}");
        assert!(long < 0.03, "{long}");
    }

    /// The azimuth crossing ±π is a small step, not a jump of 2π.
    #[test]
    fn azimuth_wraps() {
        let mut tr = MotionTracker::new();
        let mut r = MotionRates::default();
        for k in 0..200 {
            let a = PI - 0.5 + 0.01 * k as f64; // crosses π at k = 50
            let a = if a > PI { a - 2.0 * PI } else { a };
            r = tr.update(0.02 * k as f64, &m(a, 0.8, 1.0, 4.0), TAU);
            assert!(r.alpha_o_rad_s.abs() < 0.6, "{k}: {r:?}");
        }
        assert!((r.alpha_o_rad_s - 0.5).abs() < 1e-3, "{r:?}");
    }

    /// Causal: the rates at a sample do not change when later samples differ.
    #[test]
    fn rates_depend_on_past_samples_only() {
        let run = |future: f64| {
            let mut tr = MotionTracker::new();
            (0..100)
                .map(|k| {
                    let t = 0.02 * k as f64;
                    let l = if k < 60 { 4.0 + 0.1 * t } else { future };
                    tr.update(t, &m(0.3 * t, 0.8, 1.0, l), TAU)
                })
                .collect::<Vec<_>>()
        };
        let (a, b) = (run(9.0), run(-3.0));
        assert_eq!(a[..60], b[..60]);
        assert_ne!(a[60], b[60]);
    }

    /// Gaps and time going backwards start a new history; equal stamps and non-finite
    /// values change nothing.
    #[test]
    fn gaps_repeats_and_bad_values() {
        let mut tr = MotionTracker::new();
        for k in 0..50 {
            tr.update(
                0.02 * k as f64,
                &m(0.0, 0.8, 1.0, 4.0 + 0.002 * k as f64),
                TAU,
            );
        }
        let moving = tr.update(1.0, &m(0.0, 0.8, 1.0, 4.1), TAU);
        assert!(moving.length_m_s > 0.05, "{moving:?}");
        // The same stamp again, and NaN values / time: the current rates, unchanged state.
        let before = tr;
        assert_eq!(tr.update(1.0, &m(0.0, 0.8, 1.0, 9.0), TAU), moving);
        assert_eq!(tr.update(1.02, &m(f64::NAN, 0.8, 1.0, 4.1), TAU), moving);
        assert_eq!(tr.update(f64::NAN, &m(0.0, 0.8, 1.0, 4.1), TAU), moving);
        assert_eq!(tr, before);
        // A gap longer than MAX_GAP_S: rates 0, and the next sample continues from it.
        let r = tr.update(1.0 + MAX_GAP_S + 0.01, &m(0.0, 0.8, 1.0, 5.0), TAU);
        assert_eq!(r, MotionRates::default());
        let r = tr.update(1.0 + MAX_GAP_S + 0.03, &m(0.0, 0.8, 1.0, 5.0), TAU);
        assert_eq!(r, MotionRates::default(), "no motion since the reset");
        // Time going backwards (a new flight): reset too.
        tr.update(3.0, &m(0.0, 0.8, 1.0, 5.2), TAU);
        let r = tr.update(0.0, &m(0.0, 0.8, 1.0, 4.0), TAU);
        assert_eq!(r, MotionRates::default());
    }
}
