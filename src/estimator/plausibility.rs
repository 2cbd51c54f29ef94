//! Physical plausibility (issue 14): the last word before an estimate leaves tetherloc.
//! Whatever the sensors say, an estimate that no tethered drone can be at is refused,
//! never sent as `ok` with a covariance that looks honest. Pure and stateful: time is the
//! estimates' `t_s`, no clock.
//!
//! Static checks ([`check_static`], one estimate alone; reasons in [`Implausible`]):
//!
//! * **beta_o_guide**: the base elevation `βo` outside the exit guide's mechanical range
//!   (`[estimator] beta_o_range_rad`): the base sensor is broken or misread.
//! * **envelope**: a tether longer than the winch holds (`[tms] length_range_m` maximum),
//!   or a position farther from the base than the tether's length (plus 3σ).
//! * **below_ground**: the estimate lies below the ground plane (`[estimator] ground_z_m`,
//!   base frame) by more than `below_ground_sigma` of its own vertical σ.
//! * **bad_covariance** / **non_finite_estimate**: a covariance that is not finite, has a
//!   negative variance or a σ above `max_sigma_m`; a position that is not finite.
//!
//! The jump gate ([`Track`]) compares each estimate with the recent track: the drone
//! cannot have moved farther than `min(v_max, v + a_max·dt)·dt` (plus 3σ of both
//! estimates) since the last estimate passed on, `v` the track's speed (an upper bound from
//! estimates ≥ 0.1 s apart, noise included). A sample beyond it is held back
//! (`held_jump`), not sent with a large covariance: a single-sample length glitch never
//! leaves. So that a real step (a recalibrated sensor, a long gap) does not silence the
//! output for ever, held samples that agree with each other for `REACQUIRE_S` start a
//! new track.

use crate::estimator::checks::{Implausible, PlausibilityParams};
use crate::estimator::pipeline::{Estimate, Sample};
use nalgebra::{Matrix3, Vector3};
use std::collections::VecDeque;

/// Shortest interval the jump gate assumes between two estimates (s): a replay at
/// `--pace 0` stamps rows microseconds apart, closer than any sensor delivers them.
const MIN_DT_S: f64 = 0.005;
/// After this gap (s) the track is forgotten: the next estimate starts a new one.
const TRACK_TIMEOUT_S: f64 = 1.0;
/// Shortest baseline (s) of the track's speed estimate.
const SPEED_BASELINE_S: f64 = 0.1;
/// Held samples that agree with each other for this long (s) start a new track.
pub const REACQUIRE_S: f64 = 0.5;
/// Noise allowance of the gates, in σ.
const GATE_SIGMA: f64 = 3.0;

/// Largest per-axis σ of a covariance (m), NaN unless it is finite with non-negative
/// variances.
fn max_sigma(c: &Matrix3<f64>) -> f64 {
    if !c.iter().all(|x| x.is_finite()) || (0..3).any(|k| c[(k, k)] < 0.0) {
        return f64::NAN;
    }
    (0..3).map(|k| c[(k, k)]).fold(0.0, f64::max).sqrt()
}

/// The covariance and position checks alone (the final covariance, after the
/// consistency monitor grew it).
pub fn check_estimate(e: &Estimate, p: &PlausibilityParams) -> Result<(), Implausible> {
    let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
    if !finite(&e.position_m) || !finite(&e.position_ned_m) {
        return Err(Implausible::NonFinite);
    }
    for c in [&e.covariance_m2, &e.covariance_ned_m2] {
        let s = max_sigma(c);
        if s.is_nan() || s > p.max_sigma_m {
            return Err(Implausible::BadCovariance { sigma_m: s });
        }
    }
    Ok(())
}

/// Every check of one estimate alone: the exit guide, the envelope, the ground, the
/// covariance.
pub fn check_static(s: &Sample, e: &Estimate, p: &PlausibilityParams) -> Result<(), Implausible> {
    let (lo, hi) = p.beta_o_range_rad;
    if !(lo..=hi).contains(&s.beta_o_rad) {
        return Err(Implausible::BetaOGuide {
            beta_o_rad: s.beta_o_rad,
            min: lo,
            max: hi,
        });
    }
    if s.length_m > p.max_length_m {
        return Err(Implausible::Envelope {
            what: "length",
            value: s.length_m,
            max: p.max_length_m,
        });
    }
    check_estimate(e, p)?;
    let c = &e.covariance_m2;
    let reach = s.length_m + GATE_SIGMA * c.trace().sqrt();
    let range = e.position_m.norm();
    if range > reach {
        return Err(Implausible::Envelope {
            what: "range",
            value: range,
            max: reach,
        });
    }
    let sigma_z_m = c[(2, 2)].sqrt();
    let depth_m = p.ground_z_m - e.position_m.z;
    if depth_m > p.below_ground_sigma * sigma_z_m {
        return Err(Implausible::BelowGround { depth_m, sigma_z_m });
    }
    Ok(())
}

/// One estimate of the track: time (s), position (m, base), covariance (m²).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Point {
    t_s: f64,
    p_m: Vector3<f64>,
    cov_m2: Matrix3<f64>,
}

impl Point {
    fn of(e: &Estimate) -> Self {
        Self {
            t_s: e.t_s,
            p_m: e.position_m,
            cov_m2: e.covariance_m2,
        }
    }

    /// `GATE_SIGMA` σ of the distance between two estimates (m).
    fn noise_m(&self, other: &Point) -> f64 {
        GATE_SIGMA * (self.cov_m2.trace() + other.cov_m2.trace()).max(0.0).sqrt()
    }
}

/// The jump gate's state: the recent track and the held samples' candidate track.
#[derive(Debug, Clone, Default)]
pub struct Track {
    /// Estimates passed on, oldest first: the newest one and enough before it for the
    /// speed (the front is the newest at least `SPEED_BASELINE_S` older than the back).
    history: VecDeque<Point>,
    /// Held samples that agree with each other: the first and the latest.
    candidate: Option<(Point, Point)>,
}

/// Most estimates the track keeps (a sensor faster than 10 kHz only shortens the speed
/// baseline).
const MAX_HISTORY: usize = 1024;

impl Track {
    /// A track with no history.
    pub fn new() -> Self {
        Self::default()
    }

    /// How far the drone can have moved in `dt_s` since the last estimate (m), without
    /// the noise allowance: `min(v_max·dt, v·dt + a_max·dt²/2)`, `v` an upper bound of
    /// the speed at the last estimate: the mean speed over the last `T ≥
    /// SPEED_BASELINE_S` (noise included) plus `a_max·T/2`, the most a mean over `T` can
    /// lag the speed at its end.
    fn reach_m(&self, p: &PlausibilityParams, dt_s: f64) -> f64 {
        let cap = p.max_speed_mps * dt_s;
        match (self.history.front(), self.history.back()) {
            (Some(a), Some(l)) if l.t_s - a.t_s >= SPEED_BASELINE_S => {
                let base_s = l.t_s - a.t_s;
                let mean = ((l.p_m - a.p_m).norm() + l.noise_m(a)) / base_s;
                let v = (mean + p.max_accel_mps2 * base_s / 2.0).min(p.max_speed_mps);
                cap.min(v * dt_s + 0.5 * p.max_accel_mps2 * dt_s * dt_s)
            }
            _ => cap,
        }
    }

    /// Gates estimate `e` against the track: `Ok` passes it on (the caller then calls
    /// [`Track::accept`] if it is sent), `Err` holds it back.
    pub fn gate(&mut self, e: &Estimate, p: &PlausibilityParams) -> Result<(), Implausible> {
        let now = Point::of(e);
        let Some(last) = self.history.back().copied() else {
            return Ok(());
        };
        let dt = e.t_s - last.t_s;
        if !(0.0..=TRACK_TIMEOUT_S).contains(&dt) {
            // A gap, or time going backwards (a new flight): a new track.
            *self = Track::new();
            return Ok(());
        }
        let allowed_m = self.reach_m(p, dt.max(MIN_DT_S)) + now.noise_m(&last);
        let jump_m = (now.p_m - last.p_m).norm();
        if jump_m <= allowed_m {
            self.candidate = None;
            return Ok(());
        }
        // Held. Does it continue the held samples' own track?
        let first = self.candidate.and_then(|(first, latest)| {
            let dt = now.t_s - latest.t_s;
            let agrees = (0.0..=TRACK_TIMEOUT_S).contains(&dt)
                && (now.p_m - latest.p_m).norm()
                    <= p.max_speed_mps * dt.max(MIN_DT_S) + now.noise_m(&latest);
            agrees.then_some(first)
        });
        match first {
            Some(first) if now.t_s - first.t_s >= REACQUIRE_S => {
                // The held samples have agreed for long enough: the drone is there.
                *self = Track::new();
                Ok(())
            }
            _ => {
                self.candidate = Some((first.unwrap_or(now), now));
                Err(Implausible::Jump {
                    jump_m,
                    dt_s: dt,
                    allowed_m,
                })
            }
        }
    }

    /// Records an estimate that was passed on.
    pub fn accept(&mut self, e: &Estimate) {
        let now = Point::of(e);
        self.history.push_back(now);
        while self.history.len() > MAX_HISTORY
            || (self.history.len() > 2 && now.t_s - self.history[1].t_s >= SPEED_BASELINE_S)
        {
            self.history.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::pipeline::{DroneSide, Pipeline, PipelineParams};

    fn sample(t_s: f64, beta_o: f64, length_m: f64) -> Sample {
        Sample {
            t_s,
            alpha_o_rad: 0.3,
            beta_o_rad: beta_o,
            drone: DroneSide::Elevation { beta_d_rad: 1.1 },
            length_m,
            tension_n: Some(3.5),
            base_attitude: None,
        }
    }

    fn run(s: &Sample) -> Result<(), Implausible> {
        let pipe = Pipeline::new(PipelineParams::default());
        let e = pipe.estimate(s).expect("the pipeline accepts it");
        check_static(s, &e, &PlausibilityParams::default())
    }

    #[test]
    fn a_normal_estimate_passes() {
        assert_eq!(run(&sample(0.0, 0.8, 4.0)), Ok(()));
    }

    #[test]
    fn beta_o_beyond_the_exit_guide_is_refused() {
        // Issue 14: βo = −1.5 rad gave an estimate 3.14 m below the ground as `ok`.
        let e = run(&sample(0.0, -1.5, 4.0)).unwrap_err();
        assert_eq!(e.reason(), "beta_o_guide", "{e}");
        // With the guide opened wide, the ground plane still refuses it.
        let s = sample(0.0, -1.5, 4.0);
        let pipe = Pipeline::new(PipelineParams::default());
        let est = pipe.estimate(&s).unwrap();
        let p = PlausibilityParams {
            beta_o_range_rad: (-1.6, 4.0),
            ..Default::default()
        };
        assert!(est.position_m.z < -2.5, "{}", est.position_m);
        assert_eq!(
            check_static(&s, &est, &p).unwrap_err().reason(),
            "below_ground"
        );
        // A ground far enough below accepts it.
        let p = PlausibilityParams {
            ground_z_m: -10.0,
            ..p
        };
        assert_eq!(check_static(&s, &est, &p), Ok(()));
    }

    #[test]
    fn an_absurd_length_or_covariance_is_refused() {
        // Issue 14: a log row with length_m = 1e300 went out as `ok` with a NaN covariance.
        let s = sample(0.0, 0.8, 1e300);
        let pipe = Pipeline::new(PipelineParams::default());
        let e = pipe.estimate(&s).unwrap();
        let p = PlausibilityParams::default();
        assert_eq!(check_static(&s, &e, &p).unwrap_err().reason(), "envelope");
        assert!(!matches!(check_estimate(&e, &p), Ok(())));
        let mut e = pipe.estimate(&sample(0.0, 0.8, 4.0)).unwrap();
        e.covariance_m2[(1, 1)] = f64::NAN;
        assert_eq!(
            check_estimate(&e, &p).unwrap_err().reason(),
            "bad_covariance"
        );
        e.covariance_m2[(1, 1)] = 200.0;
        assert_eq!(
            check_estimate(&e, &p).unwrap_err().reason(),
            "bad_covariance"
        );
        e.covariance_m2[(1, 1)] = -1e-3;
        assert_eq!(
            check_estimate(&e, &p).unwrap_err().reason(),
            "bad_covariance"
        );
        e.covariance_m2[(1, 1)] = 1e-3;
        e.position_ned_m.x = f64::INFINITY;
        assert_eq!(
            check_estimate(&e, &p).unwrap_err().reason(),
            "non_finite_estimate"
        );
    }

    /// Runs samples through the pipeline and the gate: which were held.
    fn gated(samples: &[Sample]) -> Vec<bool> {
        let pipe = Pipeline::new(PipelineParams::default());
        let p = PlausibilityParams::default();
        let mut track = Track::new();
        samples
            .iter()
            .map(|s| {
                let e = pipe.estimate(s).unwrap();
                match track.gate(&e, &p) {
                    Ok(()) => {
                        track.accept(&e);
                        false
                    }
                    Err(j) => {
                        assert_eq!(j.reason(), "held_jump");
                        true
                    }
                }
            })
            .collect()
    }

    #[test]
    fn a_single_length_glitch_is_held_and_the_track_goes_on() {
        // 50 Hz, climbing 1 cm per sample (0.5 m/s), one sample reads 100 m.
        let mut s: Vec<Sample> = (0..40)
            .map(|k| sample(k as f64 * 0.02, 0.8, 4.0 + 0.01 * k as f64))
            .collect();
        s[20].length_m = 100.0;
        let held = gated(&s);
        assert!(held[20], "the glitch went out");
        assert_eq!(held.iter().filter(|h| **h).count(), 1, "{held:?}");
    }

    #[test]
    fn a_real_step_is_reacquired_after_the_hold() {
        // The tether length steps by 6 m for good (a recalibrated encoder): held for
        // REACQUIRE_S, then the new track is followed.
        let s: Vec<Sample> = (0..100)
            .map(|k| sample(k as f64 * 0.02, 0.8, if k < 20 { 4.0 } else { 10.0 }))
            .collect();
        let held = gated(&s);
        let n_held = held.iter().filter(|h| **h).count();
        let expect = (REACQUIRE_S / 0.02).round() as usize;
        assert!((expect..=expect + 1).contains(&n_held), "{n_held} {held:?}");
        assert!(held[20] && !held[99]);
    }

    #[test]
    fn acceleration_limits_a_drone_at_rest() {
        // Precise estimates of a drone at rest for 0.2 s: 0.1 s later it can be at most
        // v·t + a·t²/2 away (v ≤ a·T/2 after the mean lag), less than v_max·t.
        let p = PlausibilityParams::default();
        let mut track = Track::new();
        let pipe = Pipeline::new(PipelineParams::default());
        let mut e = pipe.estimate(&sample(0.0, 0.8, 4.0)).unwrap();
        e.covariance_m2 = Matrix3::identity() * 1e-8;
        for k in 0..=10 {
            e.t_s = k as f64 * 0.02;
            track.accept(&e);
        }
        let reach = track.reach_m(&p, 0.1);
        assert!(reach < 0.6 * p.max_speed_mps * 0.1, "{reach}");
        assert!(reach >= 0.5 * p.max_accel_mps2 * 0.01, "{reach}");
        // Without history the speed limit alone.
        assert_eq!(Track::new().reach_m(&p, 0.1), p.max_speed_mps * 0.1);
    }
}
