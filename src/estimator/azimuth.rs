//! The chord's azimuth from both ends of the tether (issue 16). The closed form takes the
//! drone's azimuth from the base's exit direction alone, which is the chord's azimuth
//! only while the tether hangs in a vertical plane. A taut tether also swings sideways:
//! its first transverse mode (`f = √(T/μ) / 2L`, about 1.5 Hz for 4.3 m at 3.5 N) is
//! barely damped by air (a damping ratio near 10⁻³ for centimetre amplitudes), so any
//! jitter of the drone at the attachment excites it, and the base's exit direction swings
//! by degrees while the chord does not move. In that mode the two ends' tangents deflect
//! in opposite directions (`y'(0) = −y'(L)` for `y = A sin(πx/L)`), and the chord's
//! direction is the mean slope, `(1/L)∫y' ≈ (y'(0) + y'(L))/2`: half the drone-side
//! tangent's azimuth offset from the base's, added to the base's azimuth, cancels every
//! odd mode.
//!
//! The drone-side azimuth needs the drone's heading, which a magnetometer gets wrong by
//! degrees near a metal rover. So only the offset's fast part is used: a first-order
//! high-pass with time constant `tau_s` (time is the samples' `t_s`) keeps the swing and
//! drops any steady offset, the heading's bias as well as a steady sideways bow (wind),
//! which the base's azimuth then carries as before; a 20 ms low-pass keeps the drone
//! side's sample noise out (the band in between holds the first mode of tethers longer
//! than about 1 m). The weight itself is learnt on the fly: in the swing the base's and
//! the drone side's band-passed azimuths move against each other (`+ε` and `−2ε`), while
//! the drone side's noise is independent of the base. The gain is the regression of the
//! one on the other over the last few seconds, `−cov/var` clamped to `[0, weight]`: 0.5
//! in a swing, near 0 on a quiet tether, where blending would only add the gimbal's and
//! the attitude's noise. Pure and stateful, no clock.

pub use crate::estimator::checks::AzimuthParams;
use crate::estimator::frames;
pub use crate::estimator::frames::wrap_pi;
use crate::estimator::pipeline::{DroneSide, Sample};

/// Smallest horizontal part of the drone-side unit tangent with a usable azimuth (a
/// tether steeper than about 73° at the drone says little about its direction).
const MIN_HORIZONTAL: f64 = 0.3;
/// Largest drone-side azimuth offset taken as a swing (rad); beyond it the planarity
/// check speaks, and the offset is not blended.
const MAX_OFFSET_RAD: f64 = 0.5;
/// Time constant of the low-pass on the drone-side offset (s), against the gimbal's and
/// the attitude's sample noise. Measured on the replayed PX4 flight that diverged
/// (`docs/results/sitl-campaign.md`): the sideways error over the lap was 11.6 cm with the
/// base's azimuth alone, 5.9 cm blended without this low-pass (the drone side's noise),
/// 4.3, 3.9, 4.1 and 5.1 cm with 0.01, 0.02, 0.03 and 0.05 s (longer ones lag the swing).
const FAST_TAU_S: f64 = 0.02;
/// Share of a white noise's variance the fast low-pass passes at 50 Hz (`a/(2−a)` with
/// `a = dt/(τ+dt) = 0.5`).
const LP_NOISE_SHARE: f64 = 1.0 / 3.0;
/// Time constant of the running statistics that decide the gain (s): a few periods of
/// the swing.
const STATS_TAU_S: f64 = 3.0;
/// A gap between samples longer than this restarts the filter (s).
const MAX_GAP_S: f64 = 1.0;

/// A band-pass: the difference of a fast ([`FAST_TAU_S`]) and a slow (`tau_s`) first-order
/// low-pass.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct BandPass {
    /// Slow low-pass (rad).
    slow: f64,
    /// Fast low-pass (rad).
    fast: f64,
}

impl BandPass {
    /// A band-pass at rest on `x`.
    fn at(x: f64) -> Self {
        Self { slow: x, fast: x }
    }

    /// One step of `dt_s` towards `x`; returns the band-passed value.
    fn step(&mut self, x: f64, dt_s: f64, tau_s: f64) -> f64 {
        self.slow += dt_s / (tau_s + dt_s) * (x - self.slow);
        self.fast += dt_s / (FAST_TAU_S + dt_s) * (x - self.fast);
        self.fast - self.slow
    }
}

/// The filter's state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    /// Time of the last sample (s).
    t_s: f64,
    /// The base azimuth, unwrapped (rad), and its band-pass.
    alpha_unwrapped: f64,
    /// Band-pass of the base azimuth.
    base: BandPass,
    /// Band-pass of the drone-side offset.
    offset: BandPass,
    /// Running mean of (base band-pass × offset band-pass) (rad²).
    cov: f64,
    /// Running mean square of the offset band-pass (rad²).
    var: f64,
}

/// The chord azimuth's filter, one per sample stream.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AzimuthBlend {
    /// `None` before the first usable sample and after a gap.
    state: Option<State>,
}

impl AzimuthBlend {
    /// The base azimuth to solve with for sample `s` (in sample order): `alpha_o_rad`
    /// plus `weight` times the high-passed offset of the drone-side tangent's azimuth.
    /// Unchanged without a gimbal and attitude, for a steep tether, a non-finite input or
    /// an offset beyond `MAX_OFFSET_RAD`.
    pub fn chord_azimuth(&mut self, p: &AzimuthParams, s: &Sample) -> f64 {
        self.blend(p, s, 0.0).0
    }

    /// [`Self::chord_azimuth`] and the variance the blend adds to the azimuth (rad²):
    /// `weight²` times the drone-side azimuth's variance, `σβd² / h²` for a tangent with
    /// horizontal part `h` (the high-pass keeps white noise almost whole), `σβd` the
    /// drone-side angle's std-dev (`[sensors] sigma_beta_d_rad`).
    pub fn blend(&mut self, p: &AzimuthParams, s: &Sample, sigma_beta_d_rad: f64) -> (f64, f64) {
        let (alpha, factor) = self.blend_inner(p, s);
        (alpha, factor * sigma_beta_d_rad * sigma_beta_d_rad)
    }

    fn blend_inner(&mut self, p: &AzimuthParams, s: &Sample) -> (f64, f64) {
        let alpha = s.alpha_o_rad;
        if p.weight == 0.0 {
            return (alpha, 0.0);
        }
        let (gimbal, q) = match s.drone {
            DroneSide::Gimbal { gimbal, q_wxyz } | DroneSide::Both { gimbal, q_wxyz, .. } => {
                (gimbal, q_wxyz)
            }
            DroneSide::Elevation { .. } => return (alpha, 0.0),
        };
        if !(alpha.is_finite() && s.t_s.is_finite()) {
            return (alpha, 0.0);
        }
        let Some(q) = frames::quaternion_wxyz(q[0], q[1], q[2], q[3]) else {
            return (alpha, 0.0);
        };
        let t = frames::drone_tangent(gimbal.a_rad, gimbal.b_rad, &q);
        if !(t.x.is_finite() && t.y.is_finite()) || t.x.hypot(t.y) < MIN_HORIZONTAL {
            return (alpha, 0.0);
        }
        let offset = wrap_pi(t.y.atan2(t.x) - alpha);
        if offset.abs() > MAX_OFFSET_RAD {
            return (alpha, 0.0);
        }
        let st = match self.state {
            Some(mut st) if s.t_s > st.t_s && s.t_s - st.t_s <= MAX_GAP_S => {
                let dt = s.t_s - st.t_s;
                st.t_s = s.t_s;
                st.alpha_unwrapped += wrap_pi(alpha - st.alpha_unwrapped);
                let base = st.base.step(st.alpha_unwrapped, dt, p.tau_s);
                let off = st.offset.step(offset, dt, p.tau_s);
                let k = dt / (STATS_TAU_S + dt);
                st.cov += k * (base * off - st.cov);
                st.var += k * (off * off - st.var);
                st
            }
            // First sample, a gap or time going backwards (a new flight): start afresh.
            _ => State {
                t_s: s.t_s,
                alpha_unwrapped: alpha,
                base: BandPass::at(alpha),
                offset: BandPass::at(offset),
                cov: 0.0,
                var: 0.0,
            },
        };
        self.state = Some(st);
        // In the swing the base's band-pass is +ε and the offset's −2ε, so −cov/var is
        // 0.5 when the swing dominates and falls towards 0 when the offset is noise.
        let gain = if st.var > 0.0 {
            (-st.cov / st.var).clamp(0.0, p.weight)
        } else {
            0.0
        };
        let h = t.x.hypot(t.y);
        let off = st.offset.fast - st.offset.slow;
        (alpha + gain * off, gain * gain / (h * h) * LP_NOISE_SHARE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::frames::{gimbal_from_tangent, tangent_from_angles, Gimbal};
    use nalgebra::UnitQuaternion;

    /// A sample whose drone-side tangent points at azimuth `alpha_d`, elevation 0.5 rad,
    /// seen by a drone with heading `yaw`.
    fn sample(t_s: f64, alpha_o: f64, alpha_d: f64, yaw: f64) -> Sample {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        let (a, b) = gimbal_from_tangent(&tangent_from_angles(alpha_d, 0.5), &q);
        Sample {
            t_s,
            alpha_o_rad: alpha_o,
            beta_o_rad: 0.8,
            drone: DroneSide::Gimbal {
                gimbal: Gimbal { a_rad: a, b_rad: b },
                q_wxyz: [q.w, q.i, q.j, q.k],
            },
            length_m: 4.0,
            tension_n: Some(3.5),
            base_attitude: None,
        }
    }

    #[test]
    fn first_mode_swing_cancels_and_a_steady_offset_is_dropped() {
        let p = AzimuthParams::default();
        let mut f = AzimuthBlend::default();
        let chord = 0.7;
        let (mut worst_raw, mut worst) = (0.0_f64, 0.0_f64);
        for k in 0..1500 {
            let t = k as f64 * 0.02;
            // First mode at 1.5 Hz: the ends deflect by ±ε; plus a 3° heading bias seen
            // only at the drone.
            let eps = 0.04 * (std::f64::consts::TAU * 1.5 * t).sin();
            let bias = 3f64.to_radians();
            let s = sample(t, chord + eps, chord - eps + bias, 0.2);
            let a = f.chord_azimuth(&p, &s);
            if t > 10.0 {
                worst_raw = worst_raw.max((s.alpha_o_rad - chord).abs());
                worst = worst.max((a - chord).abs());
            }
        }
        assert!(worst_raw > 0.039);
        // The band-pass passes 1.5 Hz with a gain near 1 and a small phase shift: the
        // swing falls more than tenfold, and the bias is dropped.
        assert!(worst < 0.004, "worst {worst}");
    }

    #[test]
    fn drone_side_noise_alone_is_not_blended_in() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let p = AzimuthParams::default();
        let mut f = AzimuthBlend::default();
        let mut sum2 = 0.0;
        for k in 0..3000 {
            let t = k as f64 * 0.02;
            let noise = 0.03 * (rng.random::<f64>() - 0.5) * 12f64.sqrt();
            let a = f.chord_azimuth(&p, &sample(t, 0.7, 0.7 + noise, 0.2));
            if t > 10.0 {
                sum2 += (a - 0.7).powi(2);
            }
        }
        // A fixed blend of 0.5 would add about 0.5 · 0.03 · √(1/3) = 8.7 mrad RMS.
        let rms = (sum2 / 2500.0).sqrt();
        assert!(rms < 0.003, "rms {rms}");
    }

    #[test]
    fn without_gimbal_or_with_weight_zero_the_base_azimuth_is_kept() {
        let mut f = AzimuthBlend::default();
        let mut s = sample(0.0, 0.3, 0.35, 0.0);
        let off = AzimuthParams {
            weight: 0.0,
            ..Default::default()
        };
        assert_eq!(f.chord_azimuth(&off, &s), 0.3);
        s.drone = DroneSide::Elevation { beta_d_rad: 0.5 };
        assert_eq!(f.chord_azimuth(&AzimuthParams::default(), &s), 0.3);
        // A degenerate attitude or a far-off drone tangent leaves it alone too.
        let mut s = sample(0.1, 0.3, 1.3, 0.0);
        assert_eq!(f.chord_azimuth(&AzimuthParams::default(), &s), 0.3);
        if let DroneSide::Gimbal { ref mut q_wxyz, .. } = s.drone {
            *q_wxyz = [0.0; 4];
        }
        assert_eq!(f.chord_azimuth(&AzimuthParams::default(), &s), 0.3);
    }

    #[test]
    fn a_heading_step_is_not_blended_in() {
        let p = AzimuthParams::default();
        let mut f = AzimuthBlend::default();
        f.chord_azimuth(&p, &sample(0.0, 0.0, 0.0, 0.0));
        let a0 = f.chord_azimuth(&p, &sample(0.02, 0.0, 0.1, 0.0));
        let mut a = a0;
        for k in 2..=300 {
            a = f.chord_azimuth(&p, &sample(k as f64 * 0.02, 0.0, 0.1, 0.0));
        }
        // A step of the drone-side offset alone (the heading jumps): the base does not
        // move with it, so it is not a swing and nothing is blended in.
        assert_eq!(a0, 0.0);
        assert!(a.abs() < 1e-12, "{a}");
    }
}
