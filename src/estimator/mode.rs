//! The tether's first transverse mode, kept out of the position (`[estimator]
//! monitor_mode_notch_q`; sitl/README.md, finding 14). A tether held at tension `T` with
//! mass per length `μ` over a free length `L` vibrates first at `f₁ = √(T/μ) / 2L`
//! (2.05 Hz for 3.07 m at 3.5 N and 22 g/m). The drone-side angle swings with it, and the
//! static catenary turns the swing into a position error at `f₁` that the drone did not
//! make. Passed on, the error reaches the autopilot's controller, the vehicle moves at that
//! frequency and drives the tether: on PX4 SIH the 2.5 m triangle at 3 m locked into that
//! loop. [`ModeNotch`] removes `f₁` from the estimate's position with a notch that follows
//! the tension and the length. Pure: time is the samples' `t_s`.

use nalgebra::Vector3;

/// The first transverse mode (Hz) of a tether at `tension_n` with `linear_density_kg_m`
/// over `length_m`; `None` for a non-positive or non-finite input.
pub fn first_mode_hz(tension_n: f64, length_m: f64, linear_density_kg_m: f64) -> Option<f64> {
    let ok = |x: f64| x.is_finite() && x > 0.0;
    (ok(tension_n) && ok(length_m) && ok(linear_density_kg_m))
        .then(|| (tension_n / linear_density_kg_m).sqrt() / (2.0 * length_m))
}

/// Longest gap between samples the notch bridges (s); after a longer one it starts over.
const MAX_GAP_S: f64 = 0.2;

/// A second-order notch at a frequency given per sample, on each axis of a position:
/// `H(s) = (s² + ω₀²) / (s² + (ω₀/Q) s + ω₀²)`, discretised per sample (bilinear, the
/// frequency prewarped) with that sample's interval. Unit gain at zero frequency, so a
/// drone at rest or in slow flight passes unchanged apart from a lag of about
/// `1/(Q ω₀)` (39 ms at 2 Hz, Q = 2); `Q` sets the width (the −3 dB band is `f₀/Q`).
#[derive(Debug, Clone, PartialEq)]
pub struct ModeNotch {
    /// Quality factor; 0 = off (positions pass through).
    q: f64,
    /// Time, the last two inputs and the last two outputs.
    state: Option<NotchState>,
}

/// The filter's memory.
#[derive(Debug, Clone, Copy, PartialEq)]
struct NotchState {
    t_s: f64,
    x: [Vector3<f64>; 2],
    y: [Vector3<f64>; 2],
}

impl ModeNotch {
    /// A notch of quality factor `q` (0 or non-finite: off).
    pub fn new(q: f64) -> Self {
        Self {
            q: if q.is_finite() && q > 0.0 { q } else { 0.0 },
            state: None,
        }
    }

    /// Filters the position `p` of the sample at `t_s` with the notch at `f0_hz` (`None`:
    /// no tension to know it by, `p` passes). Time going backwards or a gap of more than
    /// 0.2 s starts over at `p`; a mode at or above a third of the sampling rate is not
    /// filtered (the samples cannot tell it).
    pub fn filter(&mut self, t_s: f64, p: Vector3<f64>, f0_hz: Option<f64>) -> Vector3<f64> {
        let rest = NotchState {
            t_s,
            x: [p, p],
            y: [p, p],
        };
        let Some(s) = self.state.filter(|_| self.q > 0.0) else {
            self.state = Some(rest);
            return p;
        };
        let dt = t_s - s.t_s;
        let out = match f0_hz {
            Some(f0) if dt > 0.0 && dt <= MAX_GAP_S && f0 * dt < 1.0 / 3.0 => {
                let k = (std::f64::consts::PI * f0 * dt).tan();
                let norm = 1.0 / (1.0 + k / self.q + k * k);
                let b0 = (1.0 + k * k) * norm;
                let b1 = 2.0 * (k * k - 1.0) * norm;
                let a2 = (1.0 - k / self.q + k * k) * norm;
                let y = p * b0 + s.x[0] * b1 + s.x[1] * b0 - s.y[0] * b1 - s.y[1] * a2;
                self.state = Some(NotchState {
                    t_s,
                    x: [p, s.x[0]],
                    y: [y, s.y[0]],
                });
                return y;
            }
            _ => p,
        };
        self.state = Some(rest);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The steady amplitude of the notch's output for a sine of `f` Hz sampled every
    /// `dt` s, with the notch at `f0` Hz.
    fn gain(q: f64, f0: f64, f: f64, dt: f64) -> f64 {
        let mut n = ModeNotch::new(q);
        let mut peak = 0.0f64;
        for k in 0..5000 {
            let t = k as f64 * dt;
            let y = n.filter(
                t,
                Vector3::new((std::f64::consts::TAU * f * t).sin(), 0.0, 1.0),
                Some(f0),
            );
            if t > 60.0 {
                peak = peak.max(y.x.abs());
            }
            // Unit gain at zero frequency: the constant axis stays.
            assert!((y.z - 1.0).abs() < 1e-9);
        }
        peak
    }

    #[test]
    fn the_mode_is_removed_and_slow_motion_passes() {
        assert!((first_mode_hz(3.5, 3.07, 0.022).unwrap() - 2.054).abs() < 0.01);
        assert!(first_mode_hz(0.0, 3.0, 0.022).is_none());
        assert!(first_mode_hz(3.5, f64::NAN, 0.022).is_none());
        let dt = 0.02;
        assert!(gain(2.0, 2.05, 2.05, dt) < 0.02);
        assert!(gain(2.0, 2.05, 0.2, dt) > 0.98);
        assert!(gain(2.0, 2.05, 8.0, dt) > 0.9);
        // Off: everything passes.
        assert!((gain(0.0, 2.05, 2.05, dt) - 1.0).abs() < 1e-3);
    }

    #[test]
    fn gaps_unknown_modes_and_time_going_back_pass_the_position() {
        let mut n = ModeNotch::new(2.0);
        let p = Vector3::new(1.0, 2.0, 3.0);
        assert_eq!(n.filter(0.0, p, Some(2.0)), p);
        let q = Vector3::new(1.5, 2.0, 3.0);
        let y = n.filter(0.02, q, Some(2.0));
        assert!(y != q && y.x > 1.0 && y.x < 1.5, "{y:?}");
        assert_eq!(n.filter(0.5, q, Some(2.0)), q); // a 0.48 s gap
        assert_eq!(n.filter(0.4, p, Some(2.0)), p); // time went back
        assert_eq!(n.filter(0.42, q, None), q); // no tension
        assert_eq!(n.filter(0.44, p, Some(20.0)), p); // beyond what 50 Hz tells
    }
}
