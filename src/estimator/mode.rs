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

/// Time constant of the mode's frequency as the notch follows it (s): the tension a spring
/// arm reads swings faster than the tether's mean tension, and a notch whose frequency
/// jumps rings.
const F0_TAU_S: f64 = 0.5;

/// Time constant of the mean square of what the notch takes out ([`ModeNotch::spread_m2`], s).
const SPREAD_TAU_S: f64 = 0.5;

/// Time constant of the mean square of the mode's content (s).
const CONTENT_TAU_S: f64 = 1.0;

/// How long the notch stays engaged after the mode's content was last above the limit (s).
const HOLD_S: f64 = 20.0;

/// Time the notch takes to fade in or out (s).
const RAMP_S: f64 = 1.0;

/// A second-order notch at a frequency given per sample, on each axis of a position:
/// `H(s) = (s² + ω₀²) / (s² + (ω₀/Q) s + ω₀²)`, discretised per sample (bilinear, the
/// frequency prewarped) with that sample's interval. Unit gain at zero frequency, so a
/// drone at rest or in slow flight passes unchanged apart from a lag of about
/// `1/(Q ω₀)` (39 ms at 2 Hz, Q = 2); `Q` sets the width (the −3 dB band is `f₀/Q`).
///
/// Engaged only while the mode is there: what the notch takes out, band-passed once more
/// at `f₀` (so that the lag in steady flight, which is proportional to the speed, does not
/// count), is the mode's content; once its RMS (1 s) exceeds `engage_m` the notch fades in
/// over 1 s and stays for 20 s after the last time it did, then fades out. `engage_m` 0:
/// always engaged. A tether that does not vibrate then costs nothing.
///
/// What the notch takes out is either the tether's vibration (the output is better) or
/// the drone's own motion in that band and its lag in fast flight (the output is worse by
/// as much): the samples cannot tell which. [`ModeNotch::spread_m2`] is the per-axis
/// variance the output owes the covariance for it.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeNotch {
    /// Quality factor; 0 = off (positions pass through).
    q: f64,
    /// RMS of the mode's content (m) that engages the notch; 0 = always engaged.
    engage_m: f64,
    state: Option<NotchState>,
    /// Mean square of output − input per axis (`SPREAD_TAU_S`) and the last sample's square.
    spread: (Vector3<f64>, Vector3<f64>),
    /// How much of the notch is applied (0..1) and until when it stays engaged.
    gain: f64,
    engaged_until_s: f64,
    /// The last position's lag through the notch (s; [`ModeNotch::lag_s`]).
    lag_s: f64,
}

/// The filter's memory.
#[derive(Debug, Clone, Copy, PartialEq)]
struct NotchState {
    t_s: f64,
    /// The mode's frequency, smoothed (`F0_TAU_S`); `None` before the first one known.
    f0_hz: Option<f64>,
    /// The notch on the position and the one that band-passes what it took out.
    notch: Biquad,
    detect: Biquad,
    /// Mean square of the mode's content (m², `CONTENT_TAU_S`).
    content_m2: f64,
}

/// A notch biquad's last two inputs and outputs per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Biquad {
    x: [Vector3<f64>; 2],
    y: [Vector3<f64>; 2],
}

/// A notch's coefficients for one sample interval (`b2 = b0`, `a1 = b1`).
#[derive(Debug, Clone, Copy)]
struct Coeffs {
    b0: f64,
    b1: f64,
    a2: f64,
}

impl Coeffs {
    /// The notch at `f0_hz` of quality `q` for a sample interval `dt_s`.
    fn notch(q: f64, f0_hz: f64, dt_s: f64) -> Self {
        let k = (std::f64::consts::PI * f0_hz * dt_s).tan();
        let norm = 1.0 / (1.0 + k / q + k * k);
        Self {
            b0: (1.0 + k * k) * norm,
            b1: 2.0 * (k * k - 1.0) * norm,
            a2: (1.0 - k / q + k * k) * norm,
        }
    }
}

impl Biquad {
    fn at(p: Vector3<f64>) -> Self {
        Self {
            x: [p, p],
            y: [p, p],
        }
    }

    /// One step with the coefficients `c`.
    fn step(&mut self, c: &Coeffs, p: Vector3<f64>) -> Vector3<f64> {
        let y =
            p * c.b0 + self.x[0] * c.b1 + self.x[1] * c.b0 - self.y[0] * c.b1 - self.y[1] * c.a2;
        *self = Self {
            x: [p, self.x[0]],
            y: [y, self.y[0]],
        };
        y
    }
}

impl ModeNotch {
    /// A notch of quality factor `q` (0 or non-finite: off) that engages when the mode's
    /// content exceeds `engage_m` (0 or non-finite: always engaged).
    pub fn new(q: f64, engage_m: f64) -> Self {
        let ok = |x: f64| if x.is_finite() && x > 0.0 { x } else { 0.0 };
        Self {
            q: ok(q),
            engage_m: ok(engage_m),
            state: None,
            spread: (Vector3::zeros(), Vector3::zeros()),
            gain: 0.0,
            engaged_until_s: f64::NEG_INFINITY,
            lag_s: 0.0,
        }
    }

    /// Per-axis variance (m²) of what the notch took out of the last position: the larger
    /// of its square and its mean square over the last half second (an oscillation's
    /// square passes through zero twice a period). Zero when off or passing through.
    pub fn spread_m2(&self) -> Vector3<f64> {
        self.spread.0.sup(&self.spread.1)
    }

    /// How much of the notch the last position had (0: none, 1: all).
    pub fn engaged(&self) -> f64 {
        self.gain
    }

    /// How late the last position is through the notch (s): a drone moving slowly
    /// compared with the mode (a ramp) comes out `1/(Q ω₀)` behind, times how much of the
    /// notch was applied; 0 when off or passing through. The autopilot's link stamps the
    /// estimate that much earlier, so that the estimate's delay the autopilot is told of
    /// (`EKF2_EV_DELAY`) need not depend on the tether's length and tension.
    pub fn lag_s(&self) -> f64 {
        self.lag_s
    }

    /// Filters the position `p` of the sample at `t_s` with the notch at `f0_hz` (`None`:
    /// no tension to know it by, `p` passes). Time going backwards (a new flight: the
    /// notch disengages too) or a gap of more than 0.2 s starts over at `p`; a mode at or
    /// above a third of the sampling rate is not filtered (the samples cannot tell it).
    pub fn filter(&mut self, t_s: f64, p: Vector3<f64>, f0_hz: Option<f64>) -> Vector3<f64> {
        let rest = NotchState {
            t_s,
            f0_hz,
            notch: Biquad::at(p),
            detect: Biquad::at(Vector3::zeros()),
            content_m2: 0.0,
        };
        let spread = std::mem::replace(&mut self.spread, (Vector3::zeros(), Vector3::zeros()));
        self.lag_s = 0.0;
        let Some(mut s) = self.state.filter(|_| self.q > 0.0) else {
            self.state = Some(rest);
            return p;
        };
        let dt = t_s - s.t_s;
        if dt < 0.0 {
            *self = Self::new(self.q, self.engage_m);
            self.state = Some(rest);
            return p;
        }
        let w0 = (-dt / F0_TAU_S).exp();
        let f0_hz = f0_hz.map(|f| s.f0_hz.map_or(f, |g| g * w0 + f * (1.0 - w0)));
        let Some(f0) = f0_hz.filter(|f0| dt > 0.0 && dt <= MAX_GAP_S && f0 * dt < 1.0 / 3.0) else {
            self.state = Some(rest);
            return p;
        };
        let c = Coeffs::notch(self.q, f0, dt);
        let d = s.notch.step(&c, p) - p;
        let content = d - s.detect.step(&c, d);
        let wc = (-dt / CONTENT_TAU_S).exp();
        s.content_m2 = s.content_m2 * wc + content.norm_squared() * (1.0 - wc);
        if self.engage_m == 0.0 || s.content_m2 > self.engage_m * self.engage_m {
            self.engaged_until_s = t_s + HOLD_S;
        }
        let target: f64 = if t_s < self.engaged_until_s { 1.0 } else { 0.0 };
        self.gain = if self.engage_m == 0.0 {
            1.0
        } else {
            target.clamp(self.gain - dt / RAMP_S, self.gain + dt / RAMP_S)
        };
        let applied = d * self.gain;
        let d2 = applied.component_mul(&applied);
        let w = (-dt / SPREAD_TAU_S).exp();
        self.spread = (spread.0 * w + d2 * (1.0 - w), d2);
        self.lag_s = self.gain / (self.q * std::f64::consts::TAU * f0);
        self.state = Some(NotchState { t_s, f0_hz, ..s });
        p + applied
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    /// The steady amplitude of the notch's output for a sine of `f` Hz sampled every
    /// `dt` s, with the notch at `f0` Hz.
    fn gain(q: f64, f0: f64, f: f64, dt: f64) -> f64 {
        let mut n = ModeNotch::new(q, 0.0);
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
        let mut n = ModeNotch::new(2.0, 0.0);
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

    /// One sample through the notch: time, input, output, engaged, spread.
    type Step = (f64, Vector3<f64>, Vector3<f64>, f64, Vector3<f64>);

    /// A circle of 2 m at 0.5 m/s in x–y plus a vibration of `amp` m at `f0` Hz
    /// in x from `from_s` to `to_s`, through a notch engaging at 2 cm: the outputs
    /// (time, input, output, engaged, spread).
    fn fly(amp: f64, from_s: f64, to_s: f64, f0: f64) -> Vec<Step> {
        let (radius, speed) = (2.0, 0.5);
        let mut n = ModeNotch::new(2.0, 0.02);
        (0..5000)
            .map(|k| {
                let t = 0.02 * f64::from(k);
                let th = speed * t / radius;
                let shake = if (from_s..to_s).contains(&t) {
                    amp * (std::f64::consts::TAU * f0 * t).sin()
                } else {
                    0.0
                };
                let p = Vector3::new(radius * th.cos() + shake, radius * th.sin(), 2.0);
                let y = n.filter(t, p, Some(f0));
                (t, p, y, n.engaged(), n.spread_m2())
            })
            .collect()
    }

    #[test]
    fn the_notch_engages_only_while_the_tether_vibrates() {
        // Steady flight at 0.5 m/s (a lag of ~2 cm through the notch): never engaged, the
        // position passes exactly and owes the covariance nothing.
        for (_, p, y, g, sp) in fly(0.0, 0.0, 0.0, 1.0) {
            assert_eq!((y, g, sp), (p, 0.0, Vector3::zeros()));
        }
        // A 10 cm vibration at f₀ from 10 to 40 s: engaged within 3 s, the vibration taken
        // out, what it takes out in the covariance; 20 s after it has died down the
        // notch fades out and the position passes.
        let run = fly(0.1, 10.0, 40.0, 1.0);
        let at = |t: f64| &run[(t / 0.02).round() as usize];
        assert_eq!(at(9.9).3, 0.0);
        assert_eq!(at(13.0).3, 1.0);
        let late: Vec<_> = run.iter().filter(|r| (30.0..40.0).contains(&r.0)).collect();
        let smooth = |r: &&Step| {
            let th = 0.5 * r.0 / 2.0;
            (r.2 - Vector3::new(2.0 * th.cos(), 2.0 * th.sin(), 2.0)).norm()
        };
        let worst = late.iter().map(smooth).fold(0.0, f64::max);
        assert!(worst < 0.05, "{worst}"); // 10 cm without the notch
        for r in &late {
            // What the notch took out, 10 cm of vibration (and the lag), is covered.
            assert!(r.4.x > 0.003 && r.4.x < 0.02, "{:?}", r.4);
        }
        assert_eq!(at(58.0).3, 1.0);
        let (_, p, y, g, _) = *at(66.0);
        assert_eq!((y, g), (p, 0.0));
        // Always engaged (`engage_m` 0): in steady flight the lag shows, and is owed.
        let mut n = ModeNotch::new(2.0, 0.0);
        let mut lagged = 0.0f64;
        for k in 0..2000 {
            let t = 0.02 * f64::from(k);
            let p = Vector3::new(0.5 * t, 0.0, 2.0);
            let y = n.filter(t, p, Some(1.0));
            if t > 10.0 {
                lagged = lagged.max((p - y).norm());
                assert!(n.spread_m2().x >= 0.9 * (p - y).x.powi(2));
            }
        }
        // 0.5 m/s × 1/(Q ω₀) = 40 ms at 1 Hz: 2 cm.
        assert!(
            (lagged - 0.5 / (2.0 * std::f64::consts::TAU)).abs() < 0.003,
            "{lagged}"
        );
        // The lag it reports is the ramp's: the output is the input that much earlier.
        let lag = n.lag_s();
        assert!(
            (lag - 1.0 / (2.0 * std::f64::consts::TAU)).abs() < 1e-9,
            "{lag}"
        );
        let t = 0.02 * 2000.0;
        let y = n.filter(t, Vector3::new(0.5 * t, 0.0, 2.0), Some(1.0));
        assert!((y.x - 0.5 * (t - n.lag_s())).abs() < 1e-3, "{y:?}");
        // A position that passes unfiltered (after a gap) has none.
        let p = Vector3::new(0.5 * (t + 1.0), 0.0, 2.0);
        assert_eq!((n.filter(t + 1.0, p, Some(1.0)), n.lag_s()), (p, 0.0));
        // Time going back (a new flight) disengages it.
        let mut n = ModeNotch::new(2.0, 0.02);
        for k in 0..500 {
            let t = 0.02 * f64::from(k);
            n.filter(
                t,
                Vector3::new(0.1 * (std::f64::consts::TAU * t).sin(), 0.0, 0.0),
                Some(1.0),
            );
        }
        assert_eq!(n.engaged(), 1.0);
        assert!(n.lag_s() > 0.03, "{}", n.lag_s());
        let p = Vector3::new(1.0, 1.0, 1.0);
        assert_eq!(n.filter(0.0, p, Some(1.0)), p);
        assert_eq!((n.engaged(), n.lag_s()), (0.0, 0.0));
    }
}
