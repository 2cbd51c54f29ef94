//! The consistency monitor (issue 16): the estimate must know when it is wrong. The
//! pipeline's covariance describes sensor noise and a model error sized for normal
//! flight; when the measurements' own redundancy says the catenary model is failing
//! (a drone pulling against the winch, a seized gimbal, a snagged tether), the
//! [`Monitor`] grows the covariance to cover what the measurements disagree about, or
//! holds the estimate back. Pure and stateful: time is the samples' `t_s`, no clock.
//!
//! Checks, each named by a [`Check`] (`docs/estimator.md`, "Consistency monitor"):
//!
//! * **tension**: the tension fixes the catenary. At the drone the tether's tension is the
//!   base's tension vector plus the free tether's weight `μ g L`, so the drone-side angle
//!   the tension predicts is `βd_T = atan2(T sin βo + μ g L, T cos βo)` (the paper's
//!   `a = H/(μ g)` with `H = T cos βo`, in a form without `tan`). When the measured `βd`
//!   is more than `tension_gate_sigma` std-devs from it (σ from `σβd`, `σβo` and
//!   `tension_sigma_rel`), the covariance gains `δ δᵀ`, `δ` the difference between the
//!   catenary positions at the two angles: it covers both readings.
//! * **over_tension**: a tension above `max_tension_n` means the drone pulls harder than
//!   the winch pays out (it outruns the winch): the length and the shape are not what the
//!   model assumes, by an amount the saturating tension reading cannot tell. Held back.
//! * **under_tension**: a tension below `low_tension_n`, under the band the winch holds in
//!   flight, means the winch has lost the tether: a drone closing in (descending, flying
//!   inwards) faster than the winch can reel in at its speed limit. The free tether sags
//!   and moves, the tension sensor's compliance (calibrated at the regulated tension) has
//!   taken up part of the length the encoder counts, and the static catenary of the
//!   readings is not where the drone is, by an amount the readings cannot tell (they
//!   agree with each other: the fit's residual stays small). Held back, the mirror image
//!   of `over_tension`.
//! * **plane**: a drone-side tangent `o` (sine) out of the base's vertical plane, beyond
//!   `plane_gate`, means a tether bent sideways; a bend growing along the tether puts the
//!   drone about `o·L/2` off the plane, added as a variance across the plane.
//! * **motion**: a jump from the previous estimate (5 ms to 1 s before) faster than
//!   `max_speed_mps` (after 3σ of both estimates' sensor noise): the covariance gains the
//!   jump's outer product; or the last second of estimates scattered about a smooth path
//!   by more than the sensor noise explains (a whipping tether, `scatter.rs`): the
//!   covariance gains the excess scatter.
//!
//! A check that fired keeps its inflation (or hold) for `latch_s`, so an estimate that is
//! wrong for more than a moment stays covered between firings. The inflation is added
//! (positive semi-definite): the monitor never shrinks a covariance.
//!
//! [`Monitor::estimate`] is the pipeline followed by the monitor, in sample order: the one
//! function the daemon's estimator task and `replay`/`evaluate` both run.

use crate::estimator::azimuth::{wrap_pi, AzimuthBlend};
use crate::estimator::catenary::{self, TetherMeasurement};
use crate::estimator::checks::{Check, Checks, MonitorParams};
use crate::estimator::fused::tension_angle;
use crate::estimator::mode::{first_mode_hz, ModeNotch};
use crate::estimator::motion::MotionTracker;
use crate::estimator::pipeline::{Estimate, Pipeline, PipelineParams, Rejection, Sample};
use crate::estimator::plausibility::{self, Track};
use crate::estimator::scatter::Scatter;
use crate::estimator::weight::TetherWeight;
use nalgebra::{Matrix3, Vector3};

/// Shortest interval between estimates the motion check compares (s).
const MIN_MOTION_DT_S: f64 = 0.005;

/// What the monitor decided for one estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// Covariance to add (base frame, m²; positive semi-definite).
    pub inflate_m2: Matrix3<f64>,
    /// `Some(check)` when the estimate is held back.
    pub hold: Option<Check>,
    /// The checks that grew the covariance (or held the estimate).
    pub reasons: Checks,
}

/// A check's latched effect: since when, and what it adds.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Latched {
    /// When the check last fired (s); it applies until `fired_s + latch_s`.
    fired_s: f64,
    /// Covariance it adds (m²), zero for a hold.
    inflate_m2: Matrix3<f64>,
}

/// The monitor's state: the previous estimate and each check's latched effect.
#[derive(Debug, Clone)]
pub struct Monitor {
    /// Thresholds.
    params: MonitorParams,
    /// Previous estimate passed on: time (s), position (m, base), sensor covariance (m²).
    prev: Option<(f64, Vector3<f64>, Matrix3<f64>)>,
    /// Per check (in [`Check::ALL`] order), its latched effect.
    latched: [Option<Latched>; 5],
    /// Since when (s) the monitor has held estimates back without a break (over_tension,
    /// under_tension, or the tension and the plane checks at once).
    hold_since_s: Option<f64>,
    /// Time (s) of the last estimate passed on.
    last_sent_s: Option<f64>,
    /// No estimate left for `max_hold_s`: until one within `max_out_of_plane` goes out
    /// again, a tether beyond it is estimated anyway, with the whip envelope.
    starving: bool,
    /// The chord azimuth's filter (`azimuth.rs`), run before the pipeline.
    blend: AzimuthBlend,
    /// The plausibility jump gate's track (`plausibility.rs`), run before the checks.
    track: Track,
    /// The tether's motion history (`motion.rs`), fed by the pipeline.
    motion: MotionTracker,
    /// The tether's weight learnt so far (`weight.rs`); set up from the pipeline's
    /// parameters at the first sample.
    weight: Option<TetherWeight>,
    /// The last second of estimates, for the motion check's scatter (`scatter.rs`).
    scatter: Scatter,
    /// The tether's first mode kept out of the position and of the catenary position
    /// (`mode.rs`; the catenary's is what `evaluate` reports without a model).
    notch: [ModeNotch; 2],
}

/// The pipeline's estimate of `s` as every estimate of tetherloc starts, before the checks:
/// the base angles levelled (the drone side's tangent is against gravity), then the chord
/// azimuth from both tether ends (`blend`, its noise added across the vertical plane), then
/// the pipeline with the tether's rates (`motion`). Returns the sample as the pipeline used
/// it. [`Monitor::estimate`] and the GP's training data (`gp::train::TrainData`) both call
/// it, so a model learns the residual of the estimate it corrects. The fused solve uses
/// the tether's weight learnt so far (`weight`, [`new_weight`] for a flight's start), and
/// a fused estimate with the tension in the winch's band teaches it.
pub fn base_estimate(
    pipe: &Pipeline,
    blend: &mut AzimuthBlend,
    motion: &mut MotionTracker,
    weight: &mut TetherWeight,
    s: &Sample,
) -> Result<(Sample, Estimate), Rejection> {
    let max = pipe.params.health.max_out_of_plane;
    base_estimate_within(pipe, blend, motion, weight, s, max)
}

/// The weight filter at a flight's start for `pipe`'s configuration: it learns with the
/// fused estimate and `learn_tether_weight` on.
pub fn new_weight(pipe: &Pipeline) -> TetherWeight {
    let f = &pipe.params.fusion;
    let learns = f.learn_weight && f.solver == crate::estimator::fused::Solver::Fused;
    TetherWeight::new(learns, f.linear_density_rel_sigma)
}

/// [`base_estimate`] with the planarity limit `max_out_of_plane` in place of the
/// configured one ([`Pipeline::estimate_with`]).
fn base_estimate_within(
    pipe: &Pipeline,
    blend: &mut AzimuthBlend,
    motion: &mut MotionTracker,
    weight: &mut TetherWeight,
    s: &Sample,
    max_out_of_plane: f64,
) -> Result<(Sample, Estimate), Rejection> {
    let pp = &pipe.params;
    let level = pipe.level(s);
    let (alpha_o_rad, var_alpha) = blend.blend(&pp.azimuth, &level, pp.sigmas.beta_d_rad);
    let s = Sample {
        alpha_o_rad,
        ..level
    };
    let dt = weight.advance(s.t_s);
    let fused = weight.fused_params(&pp.fused_params());
    let mut e = pipe.estimate_with(&s, motion, max_out_of_plane, &fused)?;
    let m = &pp.monitor;
    let in_band = s
        .tension_n
        .is_some_and(|t| (m.low_tension_n..=m.max_tension_n).contains(&t));
    if let (Some(o), true) = (e.weight_observation, in_band) {
        weight.observe(dt, &o);
    }
    if var_alpha > 0.0 {
        // The blended azimuth's noise, across the vertical plane at the drone's range.
        let r = e.position_m.xy().norm();
        let n = Vector3::new(-alpha_o_rad.sin(), alpha_o_rad.cos(), 0.0);
        let add = n * n.transpose() * (var_alpha * r * r);
        e.catenary_cov_m2 += add;
        e.covariance_m2 += add;
        e.sensor_cov_m2 += add;
        e.covariance_ned_m2 = pp.frame.covariance_to_ned(&e.covariance_m2);
    }
    Ok((s, e))
}

/// The drone-side elevation a tension `tension_n` at the base (elevation `beta_o_rad`)
/// predicts for a free tether of weight `weight_n`, with its derivatives by the tension
/// and by `beta_o`: the tension at the drone is the base's tension vector plus the
/// tether's weight.
pub fn predicted_beta_d(beta_o_rad: f64, tension_n: f64, weight_n: f64) -> (f64, f64, f64) {
    let a = tension_angle(beta_o_rad, tension_n, weight_n);
    (a.beta_d_rad, a.d_tension, a.d_beta_o)
}

impl Monitor {
    /// A monitor with no history.
    pub fn new(params: MonitorParams) -> Self {
        Self {
            params,
            prev: None,
            latched: [None; 5],
            hold_since_s: None,
            last_sent_s: None,
            starving: false,
            blend: AzimuthBlend::default(),
            track: Track::new(),
            motion: MotionTracker::new(),
            weight: None,
            scatter: Scatter::new(),
            notch: [
                ModeNotch::new(params.mode_notch_q, params.mode_notch_engage_m),
                ModeNotch::new(params.mode_notch_q, params.mode_notch_engage_m),
            ],
        }
    }

    /// Its thresholds.
    pub fn params(&self) -> &MonitorParams {
        &self.params
    }

    /// The tether's weight learnt so far (`weight.rs`); `None` before the first sample.
    pub fn weight(&self) -> Option<&TetherWeight> {
        self.weight.as_ref()
    }

    /// The tension check: `Some(δ)` when it fires, `δ` the catenary position at the
    /// measured drone-side angle minus the one at the angle the tension predicts.
    fn tension(&self, s: &Sample, e: &Estimate, pp: &PipelineParams) -> Option<Vector3<f64>> {
        let p = &self.params;
        let t = s.tension_n.filter(|t| *t > 0.0)?;
        let scale = self.weight.map_or(1.0, |w| w.scale());
        let weight_n = p.linear_density_kg_m * scale * p.gravity_mps2 * s.length_m;
        let (beta_t, d_t, d_bo) = predicted_beta_d(s.beta_o_rad, t, weight_n);
        let sig = &pp.sigmas;
        let var = sig.beta_d_rad.powi(2)
            + (d_bo * sig.beta_o_rad).powi(2)
            + (d_t * p.tension_sigma_rel * t).powi(2);
        let r = wrap_pi(e.beta_d_rad - beta_t);
        if r * r <= p.tension_gate_sigma.powi(2) * var {
            return None;
        }
        let m = TetherMeasurement {
            alpha_o_rad: s.alpha_o_rad,
            beta_o_rad: s.beta_o_rad,
            beta_d_rad: beta_t,
            length_m: s.length_m,
        };
        // If even the tension's angle has no catenary, the difference is the tether's
        // whole length: the drone is somewhere within L of the base.
        Some(match catenary::solve(&m, &pp.sigmas, &pp.solve) {
            Ok(sol) => e.catenary_m - sol.position_m,
            Err(_) => e.catenary_m.normalize() * s.length_m,
        })
    }

    /// The plane check: `Some(variance across the plane)` when it fires.
    fn plane(&self, s: &Sample, e: &Estimate) -> Option<Matrix3<f64>> {
        let o = e.out_of_plane?;
        if o.abs() <= self.params.plane_gate {
            return None;
        }
        let n = Vector3::new(-s.alpha_o_rad.sin(), s.alpha_o_rad.cos(), 0.0);
        let sd = o * s.length_m / 2.0;
        Some(n * n.transpose() * (sd * sd))
    }

    /// The motion check: `Some(jump)` when the estimate moved faster than possible.
    fn motion(&self, e: &Estimate) -> Option<Vector3<f64>> {
        let (t0, p0, c0) = self.prev?;
        let dt = e.t_s - t0;
        // Samples closer than 5 ms (faster than any tether sensor; a replay at `--pace 0`
        // stamps rows microseconds apart) or a second apart say nothing about speed.
        if !(MIN_MOTION_DT_S..=1.0).contains(&dt) {
            return None;
        }
        let jump = e.position_m - p0;
        let noise = 3.0 * (c0.trace() + e.sensor_cov_m2.trace()).max(0.0).sqrt();
        (jump.norm() > self.params.max_speed_mps * dt + noise).then_some(jump)
    }

    /// Checks one estimate of `pipeline` for sample `s` (in sample order).
    pub fn check(&mut self, s: &Sample, e: &Estimate, pipeline: &PipelineParams) -> Verdict {
        let mut v = Verdict {
            inflate_m2: Matrix3::zeros(),
            hold: None,
            reasons: Checks::NONE,
        };
        if !self.params.enabled {
            return v;
        }
        // The motion check: a jump faster than the drone flies, or a scatter about a smooth
        // path beyond what the estimate's covariance allows (a whipping tether); it adds both.
        let allowed = e.covariance_m2 - e.sensor_cov_m2;
        let scatter = self
            .scatter
            .push(e.t_s, &e.position_m, &e.sensor_cov_m2, &allowed);
        let motion = match (self.motion(e).map(|d| d * d.transpose()), scatter) {
            (None, None) => None,
            (jump, scatter) => Some(jump.unwrap_or_default() + scatter.unwrap_or_default()),
        };
        let fired: [Option<Matrix3<f64>>; 5] = [
            self.tension(s, e, pipeline).map(|d| d * d.transpose()),
            s.tension_n
                .filter(|t| *t > self.params.max_tension_n)
                .map(|_| Matrix3::zeros()),
            self.plane(s, e),
            motion,
            s.tension_n
                .filter(|t| *t < self.params.low_tension_n)
                .map(|_| Matrix3::zeros()),
        ];
        for (k, (check, now)) in Check::ALL.into_iter().zip(fired).enumerate() {
            if let Some(m) = now {
                self.latched[k] = Some(Latched {
                    fired_s: e.t_s,
                    inflate_m2: m,
                });
            }
            let Some(l) = self.latched[k] else { continue };
            if e.t_s > l.fired_s + self.params.latch_s || e.t_s < l.fired_s {
                // Expired, or time went backwards (a new flight): forget it.
                self.latched[k] = None;
                continue;
            }
            v.reasons.insert(check);
            v.inflate_m2 += l.inflate_m2;
        }
        // The tension and the plane checks at once: the tether is neither the catenary
        // its tension predicts nor in its vertical plane, i.e. not a hanging chain at all
        // (whipping after slack, a snag). Measured on the SITL coupling with a vehicle
        // that jolts the simulated TMS into an oscillation on 4.3 m of tether
        // (tests/estimate_honesty.rs): most estimates beyond 3σ had both, with errors of
        // 1–2.7 m that no inflation of either check covered (6.7 % beyond 3σ; held: 0.5 %).
        // Held for at most `max_hold_s` at a time: PX4 dead-reckoned through longer holds
        // and left the flight (an 11–21 s hold in the SITL campaign's long-tether flights,
        // sitl/README.md). After that the estimates go out again, each with the whip
        // envelope, an isotropic std-dev of `whip_sigma_per_m` per metre of free tether
        // that covers the 1–2.7 m errors on 4.3 m of tether the hold was made for.
        //
        // A tension above `max_tension_n` (the drone outruns the winch) is held the same
        // way and for the same reason: in the SITL campaign an unbounded over-tension hold
        // left EKF2 dead-reckoning until the vehicle was metres off (sitl/README.md); after
        // `max_hold_s` the estimate goes out with the whip envelope, which covers the
        // tether stretched up to a quarter of its length beyond the paid-out one.
        //
        // A tension below `low_tension_n` (the winch has lost the tether) likewise.
        let over_tension = v.reasons.contains(Check::OverTension);
        let under_tension = v.reasons.contains(Check::UnderTension);
        let no_chain = v.reasons.contains(Check::Tension) && v.reasons.contains(Check::Plane);
        if over_tension || under_tension || no_chain {
            // Bounded by the last estimate sent as well: a hold that starts after other
            // rejections (non_planar) does not lengthen the gap; it counts as spent.
            let max = self.params.max_hold_s;
            let spent = self.last_sent_s.is_some_and(|t| e.t_s - t >= max);
            let since = match self.hold_since_s {
                _ if spent => e.t_s - max,
                Some(t0) if t0 <= e.t_s => t0,
                _ => e.t_s,
            };
            self.hold_since_s = Some(since.min(e.t_s));
            if e.t_s - since < max {
                v.hold = Some(if over_tension {
                    Check::OverTension
                } else if under_tension {
                    Check::UnderTension
                } else {
                    Check::Tension
                });
            } else {
                let sd = self.params.whip_sigma_per_m * s.length_m;
                v.inflate_m2 += Matrix3::identity() * (sd * sd);
            }
        } else {
            self.hold_since_s = None;
        }
        if v.hold.is_none() {
            self.prev = Some((e.t_s, e.position_m, e.sensor_cov_m2));
        }
        v
    }

    /// One sample through `pipe` and then the monitor: the pipeline's estimate with its
    /// covariance grown (base frame and NED, catenary-only and final), or the reason it
    /// gives none. The one function every estimate that leaves tetherloc goes through:
    /// the daemon's estimator task and `replay`/`evaluate` call it in sample order.
    pub fn estimate(&mut self, pipe: &Pipeline, s: &Sample) -> Result<Estimate, Rejection> {
        let max_oop = pipe.params.health.max_out_of_plane;
        if self.last_sent_s.is_some_and(|t| s.t_s < t) {
            // Time went backwards: a new flight.
            self.last_sent_s = None;
            self.starving = false;
        }
        // No estimate for `max_hold_s`: a tether bent out of its plane beyond the limit
        // is estimated anyway and sent with the whip envelope, until an estimate within
        // the limit goes out again. Rejecting every such sample starved EKF2 for 7–13 s
        // in the SITL campaign's long-tether flights (sitl/README.md).
        if self
            .last_sent_s
            .is_some_and(|t| s.t_s - t >= self.params.max_hold_s)
        {
            self.starving = true;
        }
        let relaxed = self.params.enabled && self.starving;
        let limit = if relaxed { f64::INFINITY } else { max_oop };
        let weight = self.weight.get_or_insert_with(|| new_weight(pipe));
        let (s, mut e) =
            base_estimate_within(pipe, &mut self.blend, &mut self.motion, weight, s, limit)?;
        let s = &s;
        // Physically impossible estimates and jumps off the track never reach the checks.
        let limits = &pipe.params.plausibility;
        plausibility::check_static(s, &e, limits)?;
        self.track.gate(&e, limits)?;
        // The notch runs on every plausible estimate (held ones too), so that it sees the
        // tether's motion without gaps; the checks see the unfiltered position.
        let scale = self.weight.map_or(1.0, |w| w.scale());
        let mode_hz = s
            .tension_n
            .and_then(|t| first_mode_hz(t, s.length_m, self.params.linear_density_kg_m * scale));
        let smooth = self.notch[0].filter(e.t_s, e.position_m, mode_hz);
        let smooth_catenary = self.notch[1].filter(e.t_s, e.catenary_m, mode_hz);
        let mut v = self.check(s, &e, &pipe.params);
        if let Some(check) = v.hold {
            return Err(Rejection::Held { check });
        }
        let beyond = e.out_of_plane.is_some_and(|o| o.abs() > max_oop);
        if beyond {
            // Only when starving (above): the plane check's inflation plus the envelope.
            let sd = self.params.whip_sigma_per_m * s.length_m;
            v.inflate_m2 += Matrix3::identity() * (sd * sd);
            v.reasons.insert(Check::Plane);
        }
        if !v.reasons.is_empty() {
            e.catenary_cov_m2 += v.inflate_m2;
            e.covariance_m2 += v.inflate_m2;
            e.covariance_ned_m2 = pipe.params.frame.covariance_to_ned(&e.covariance_m2);
            e.checks = v.reasons;
            plausibility::check_estimate(&e, limits)?;
        }
        let mut out = e;
        if self.params.mode_notch_q > 0.0 {
            // The notch's output owes the covariance what it took out (mode.rs).
            out.catenary_m = smooth_catenary;
            out.catenary_cov_m2 += Matrix3::from_diagonal(&self.notch[1].spread_m2());
            out.position_m = smooth;
            out.position_ned_m = pipe.params.frame.point_to_ned(&smooth);
            out.covariance_m2 += Matrix3::from_diagonal(&self.notch[0].spread_m2());
            out.covariance_ned_m2 = pipe.params.frame.covariance_to_ned(&out.covariance_m2);
            out.mode_notch = self.notch[0].engaged();
            out.mode_lag_s = self.notch[0].lag_s();
            plausibility::check_estimate(&out, limits)?;
        }
        // The track follows the unfiltered positions the checks saw.
        self.track.accept(&e);
        self.last_sent_s = Some(e.t_s);
        self.starving &= beyond;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::pipeline::DroneSide;
    use proptest::prelude::*;

    const MU_G: f64 = 0.022 * 9.81;

    fn sample(t_s: f64, beta_o: f64, beta_d: f64, length_m: f64, tension_n: f64) -> Sample {
        Sample {
            t_s,
            alpha_o_rad: 0.3,
            beta_o_rad: beta_o,
            drone: DroneSide::Elevation { beta_d_rad: beta_d },
            length_m,
            tension_n: Some(tension_n),
            base_attitude: None,
        }
    }

    /// The pipeline and a fresh monitor.
    struct Estimator {
        pipe: Pipeline,
        mon: Monitor,
    }

    impl Estimator {
        fn new(pipe: Pipeline) -> Self {
            let mon = Monitor::new(pipe.params.monitor);
            Self { pipe, mon }
        }
        fn estimate(&mut self, s: &Sample) -> Result<Estimate, Rejection> {
            self.mon.estimate(&self.pipe, s)
        }
    }

    /// A sample whose drone-side angle is exactly the one its tension predicts.
    fn consistent(t_s: f64, beta_o: f64, length_m: f64, tension_n: f64) -> Sample {
        let (bd, _, _) = predicted_beta_d(beta_o, tension_n, MU_G * length_m);
        sample(t_s, beta_o, bd, length_m, tension_n)
    }

    #[test]
    fn predicted_angle_is_the_catenary_parameter() {
        // tan βd − tan βo = L/a with a = T cos βo/(μ g) (paper III-A).
        let (bo, t, l) = (0.7, 3.5, 3.0);
        let (bd, d_t, d_bo) = predicted_beta_d(bo, t, MU_G * l);
        let a = t * bo.cos() / MU_G;
        assert!((bd.tan() - bo.tan() - l / a).abs() < 1e-12);
        // Derivatives against central differences.
        let h = 1e-6;
        let f = |bo: f64, t: f64| predicted_beta_d(bo, t, MU_G * l).0;
        assert!((d_t - (f(bo, t + h) - f(bo, t - h)) / (2.0 * h)).abs() < 1e-8);
        assert!((d_bo - (f(bo + h, t) - f(bo - h, t)) / (2.0 * h)).abs() < 1e-8);
        // Leaning back over the base (βo > π/2): the drone end is steeper, still > π/2.
        let (bd, _, _) = predicted_beta_d(2.0, 3.5, MU_G * l);
        assert!(bd > std::f64::consts::FRAC_PI_2 && bd < 2.0, "{bd}");
    }

    #[test]
    fn the_mode_notch_takes_the_tethers_vibration_out_of_the_position() {
        // A drone-side angle swinging at the tether's first mode: with the notch
        // (`monitor_mode_notch_q` 2) engaged the estimate's position barely moves, without
        // it the swing passes; a steady tether gives the same position both ways. Engaged
        // by the mode's content (`monitor_mode_notch_engage_m`, the default 2 cm): a swing
        // of ±0.03 rad (8 mm of position) passes, one of ±0.08 rad (2 cm) is taken out.
        let (bo, l, t) = (0.7, 3.0, 3.5);
        let f1 = crate::estimator::mode::first_mode_hz(t, l, 0.022).unwrap();
        let swing = |q: f64, engage_m: f64, amp: f64| {
            let mut pp = PipelineParams::default();
            pp.monitor.mode_notch_q = q;
            pp.monitor.mode_notch_engage_m = engage_m;
            pp.fusion.learn_weight = false;
            let mut est = Estimator::new(Pipeline::new(pp));
            let (bd, _, _) = predicted_beta_d(bo, t, MU_G * l);
            let mut late = Vec::new();
            for k in 0..500 {
                let ts = 0.02 * f64::from(k);
                let b = bd + amp * (std::f64::consts::TAU * f1 * ts).sin();
                if let Ok(e) = est.estimate(&sample(ts, bo, b, l, t)) {
                    if ts > 6.0 {
                        // The estimate says how much of the notch it had.
                        let engaged = if q > 0.0 && (engage_m == 0.0 || amp > 0.05) {
                            1.0
                        } else {
                            0.0
                        };
                        assert_eq!(e.mode_notch, engaged, "{q} {engage_m} {amp}");
                        // And how late that leaves it: 1/(Q ω₁) engaged, 0 passing.
                        let lag = engaged / (2.0 * std::f64::consts::TAU * f1);
                        assert!((e.mode_lag_s - lag).abs() < 0.002, "{} {lag}", e.mode_lag_s);
                        late.push((e.position_m, e.covariance_m2));
                    }
                }
            }
            let n = late.len() as f64;
            let mean = late.iter().map(|p| p.0).sum::<Vector3<f64>>() / n;
            let sd = (late
                .iter()
                .map(|p| (p.0 - mean).norm_squared())
                .sum::<f64>()
                / n)
                .sqrt();
            let var = late.iter().map(|p| p.1.trace()).sum::<f64>() / n;
            (mean, sd, late.len(), var)
        };
        let (m_off, sd_off, n_off, var_off) = swing(0.0, 0.0, 0.03);
        let (m_on, sd_on, n_on, var_on) = swing(2.0, 0.0, 0.03);
        assert!(n_off > 150 && n_on > 150, "{n_off} {n_on}");
        assert!(sd_off > 0.005, "{sd_off}");
        assert!(sd_on < 0.25 * sd_off, "{sd_on} against {sd_off}");
        assert!((m_on - m_off).norm() < 0.01, "{m_on:?} {m_off:?}");
        // What the notch took out is in the covariance.
        assert!(
            var_on > var_off + 0.5 * sd_off * sd_off,
            "{var_on} {var_off}"
        );
        let (_, sd_small, _, _) = swing(2.0, 0.02, 0.03);
        assert_eq!(sd_small, sd_off);
        let (_, sd_big_off, _, _) = swing(0.0, 0.0, 0.08);
        let (_, sd_big, _, _) = swing(2.0, 0.02, 0.08);
        let (_, sd_big_always, _, _) = swing(2.0, 0.0, 0.08);
        assert!(sd_big_off > 0.015, "{sd_big_off}");
        assert!(sd_big < 0.25 * sd_big_off, "{sd_big} against {sd_big_off}");
        assert!(
            (sd_big - sd_big_always).abs() < 1e-3,
            "{sd_big} {sd_big_always}"
        );
        let (still_off, _, _, _) = swing(0.0, 0.0, 0.0);
        let (still_on, sd_still, _, _) = swing(2.0, 0.0, 0.0);
        assert!((still_on - still_off).norm() < 1e-9 && sd_still < 1e-9);
    }

    #[test]
    fn a_seized_drone_angle_grows_the_covariance_to_cover_the_tension_one() {
        let mut est = Estimator::new(Pipeline::new(PipelineParams::default()));
        let good = consistent(0.0, 0.7, 3.0, 3.5);
        let e0 = est.estimate(&good).unwrap();
        assert!(e0.checks.is_empty());
        // βd 0.2 rad off (≈ 7σ): the tension check fires.
        let DroneSide::Elevation { beta_d_rad } = good.drone else {
            unreachable!()
        };
        let mut bad = good;
        bad.t_s = 0.02;
        bad.drone = DroneSide::Elevation {
            beta_d_rad: beta_d_rad + 0.2,
        };
        let e1 = est.estimate(&bad).unwrap();
        assert!(e1.checks.contains(Check::Tension), "{:?}", e1.checks);
        let plain = est.pipe.estimate(&bad).unwrap();
        // The grown covariance covers the consistent estimate (NEES of the difference ≤ 1
        // along δ: δᵀ (Σ + δδᵀ)⁻¹ δ < 1).
        let d = e1.catenary_m - e0.catenary_m;
        let nees = d.dot(&e1.covariance_m2.cholesky().unwrap().solve(&d));
        assert!(nees < 1.0, "{nees}");
        assert!(plain.covariance_m2.trace() < e1.covariance_m2.trace());
        // Latched for latch_s, then gone.
        let mut s = good;
        s.t_s = 0.5;
        assert!(est.estimate(&s).unwrap().checks.contains(Check::Tension));
        s.t_s = 1.1;
        assert!(est.estimate(&s).unwrap().checks.is_empty());
    }

    #[test]
    fn a_tether_that_is_no_chain_is_held_for_at_most_max_hold_s_then_sent_wide() {
        let pipe = Pipeline::new(PipelineParams::default());
        let pp = pipe.params;
        let mut mon = Monitor::new(pp.monitor);
        let good = consistent(0.0, 0.7, 3.0, 3.5);
        let DroneSide::Elevation { beta_d_rad } = good.drone else {
            unreachable!()
        };
        // βd 0.2 rad off the tension's angle and the tangent 0.3 out of the plane: both
        // checks fire on every sample, 50 per second for 1.5 s.
        let mut verdicts = Vec::new();
        for k in 0..75 {
            let mut s = good;
            s.t_s = k as f64 * 0.02;
            s.drone = DroneSide::Elevation {
                beta_d_rad: beta_d_rad + 0.2,
            };
            let mut e = pipe.estimate(&s).unwrap();
            e.out_of_plane = Some(0.3);
            verdicts.push((s.t_s, mon.check(&s, &e, &pp)));
        }
        let sd = pp.monitor.whip_sigma_per_m * 3.0;
        for (t, v) in &verdicts {
            assert!(v.reasons.contains(Check::Tension) && v.reasons.contains(Check::Plane));
            if *t < pp.monitor.max_hold_s - 1e-9 {
                assert_eq!(v.hold, Some(Check::Tension), "t {t}");
            } else {
                assert_eq!(v.hold, None, "t {t}");
                // The whip envelope on every axis, on top of the checks' own inflation.
                for i in 0..3 {
                    assert!(
                        v.inflate_m2[(i, i)] >= sd * sd - 1e-12,
                        "t {t}: {}",
                        v.inflate_m2
                    );
                }
            }
        }
        // A break (a sample on which they do not both fire, after the latches expired)
        // gives the hold back its full length.
        let mut s = good;
        s.t_s = 2.5;
        let e = pipe.estimate(&s).unwrap();
        assert_eq!(mon.check(&s, &e, &pp).hold, None);
        s.t_s = 2.52;
        s.drone = DroneSide::Elevation {
            beta_d_rad: beta_d_rad + 0.2,
        };
        let mut e = pipe.estimate(&s).unwrap();
        e.out_of_plane = Some(0.3);
        assert_eq!(mon.check(&s, &e, &pp).hold, Some(Check::Tension));
    }

    #[test]
    fn a_tension_out_of_the_winchs_range_is_held_for_at_most_max_hold_s_then_sent_wide() {
        // The drone pulls 6 N (max_tension_n 5), or the winch has lost the tether at 1 N
        // (low_tension_n 2), for 1.5 s, 50 samples a second.
        for (tension, reason, check) in [
            (6.0, "held_over_tension", Check::OverTension),
            (1.0, "held_under_tension", Check::UnderTension),
        ] {
            let mut est = Estimator::new(Pipeline::new(PipelineParams::default()));
            let p = est.pipe.params.monitor;
            let mut sent = Vec::new();
            for k in 0..75 {
                let s = consistent(k as f64 * 0.02, 0.7, 3.0, tension);
                match est.estimate(&s) {
                    Err(r) => {
                        assert_eq!(r.reason(), reason);
                        assert!(s.t_s < p.max_hold_s - 1e-9, "{reason} at t {}", s.t_s);
                    }
                    Ok(e) => sent.push((s.t_s, e)),
                }
            }
            // Everything after the bounded hold goes out, with the envelope on every axis.
            assert_eq!(sent.len(), 50, "{reason}");
            let sd = p.whip_sigma_per_m * 3.0;
            for (t, e) in &sent {
                assert!(e.checks.contains(check), "{reason} t {t}");
                for i in 0..3 {
                    assert!(
                        e.covariance_m2[(i, i)] >= sd * sd,
                        "t {t}: {}",
                        e.covariance_m2
                    );
                }
            }
        }
    }

    #[test]
    fn a_tether_out_of_its_plane_is_estimated_anyway_with_the_whip_envelope_once_starving() {
        use crate::estimator::frames::{gimbal_from_tangent, tangent_from_angles, Gimbal};
        use nalgebra::UnitQuaternion;
        let mut est = Estimator::new(Pipeline::new(PipelineParams::default()));
        let p = est.pipe.params.monitor;
        let (alpha, beta_d, length) = (0.3, 1.117, 3.0);
        let at = |t_s: f64, off_rad: f64| {
            let q = UnitQuaternion::identity();
            let (a, b) = gimbal_from_tangent(&tangent_from_angles(alpha + off_rad, beta_d), &q);
            Sample {
                t_s,
                alpha_o_rad: alpha,
                beta_o_rad: 0.7,
                drone: DroneSide::Gimbal {
                    gimbal: Gimbal { a_rad: a, b_rad: b },
                    q_wxyz: [1.0, 0.0, 0.0, 0.0],
                },
                length_m: length,
                tension_n: None,
                base_attitude: None,
            }
        };
        // In the plane: estimates go out as usual.
        assert!(est.estimate(&at(0.0, 0.0)).is_ok());
        // Then 0.6 rad out of it (beyond max_out_of_plane) for 1.5 s.
        let sd = p.whip_sigma_per_m * length;
        let mut first_sent = None;
        for k in 1..=75 {
            let t = k as f64 * 0.02;
            match est.estimate(&at(t, 0.6)) {
                Err(r) => {
                    assert!(first_sent.is_none(), "t {t}: {r} after estimates went out");
                    assert_eq!(r.reason(), "non_planar", "t {t}");
                }
                Ok(e) => {
                    first_sent.get_or_insert(t);
                    assert!(e.checks.contains(Check::Plane), "t {t}");
                    for i in 0..3 {
                        assert!(e.covariance_m2[(i, i)] >= sd * sd, "t {t}");
                    }
                }
            }
        }
        // The first one once no estimate had gone out for max_hold_s, not later.
        let first = first_sent.expect("estimates again after the bounded gap");
        assert!(
            first >= p.max_hold_s - 1e-9 && first <= p.max_hold_s + 0.02 + 1e-9,
            "{first}"
        );
        // Back in the plane: an ordinary estimate, without the envelope.
        let e = est.estimate(&at(1.6, 0.0)).unwrap();
        assert!(e.covariance_m2[(0, 0)] < sd * sd, "{}", e.covariance_m2);
        // A fresh gap is rejected again until it has lasted max_hold_s.
        assert_eq!(
            est.estimate(&at(1.62, 0.6)).unwrap_err().reason(),
            "non_planar"
        );
    }

    #[test]
    fn a_tension_below_the_winchs_range_holds_back_until_the_latch_expires() {
        // The slow_winch fault's failure (docs/results/fused-estimator.md): the drone
        // closes in faster than the winch reels in, the tension falls to 0.5–2 N while the
        // readings agree with each other (a catenary, only the wrong one). Physical rule:
        // below `low_tension_n` (2 N) the winch has lost the tether; held back.
        let mut est = Estimator::new(Pipeline::new(PipelineParams::default()));
        let low = est.pipe.params.monitor.low_tension_n;
        assert_eq!(low, 2.0);
        // A regulated tether (3.5 N) and one just above the limit pass untouched.
        for (k, t) in [3.5, low + 0.01].into_iter().enumerate() {
            let e = est
                .estimate(&consistent(k as f64 * 0.02, 0.7, 3.0, t))
                .unwrap();
            assert!(e.checks.is_empty(), "{t} N: {:?}", e.checks);
        }
        // 1 N: a consistent catenary (no other check fires), held back as under_tension.
        let s = consistent(0.1, 0.7, 3.0, 1.0);
        assert!(est.pipe.estimate(&s).is_ok());
        let held = Rejection::Held {
            check: Check::UnderTension,
        };
        assert_eq!(est.estimate(&s).unwrap_err(), held);
        assert_eq!(held.reason(), "held_under_tension");
        // Back in the regulated range: the check stays on for latch_s (the tether
        // settles). Held while the last estimate sent (t 0.02) is less than max_hold_s
        // old, then sent with the whip envelope; after the latch, sent as made.
        let p = est.pipe.params.monitor;
        let latch = p.latch_s;
        let s = consistent(0.02 + p.max_hold_s - 0.01, 0.7, 3.0, 3.5);
        assert_eq!(est.estimate(&s).unwrap_err(), held);
        let s = consistent(0.1 + latch - 0.01, 0.7, 3.0, 3.5);
        let e = est.estimate(&s).unwrap();
        assert!(e.checks.contains(Check::UnderTension));
        let sd = p.whip_sigma_per_m * 3.0;
        assert!(e.covariance_m2[(2, 2)] >= sd * sd, "{}", e.covariance_m2);
        let s = consistent(0.1 + latch + 0.05, 0.7, 3.0, 3.5);
        assert!(est.estimate(&s).unwrap().checks.is_empty());
        // Below min_tension_n the pipeline's own slack rejection comes first.
        let s = consistent(2.0, 0.7, 3.0, 0.3);
        assert_eq!(est.estimate(&s).unwrap_err().reason(), "slack");
        // The monitor off: sent as the pipeline makes it.
        let mut params = PipelineParams::default();
        params.monitor.enabled = false;
        let mut off = Estimator::new(Pipeline::new(params));
        let s = consistent(0.0, 0.7, 3.0, 1.0);
        assert_eq!(off.estimate(&s).unwrap(), off.pipe.estimate(&s).unwrap());
    }

    #[test]
    fn over_tension_holds_back_and_disabled_monitor_does_nothing() {
        let mut est = Estimator::new(Pipeline::new(PipelineParams::default()));
        let s = consistent(0.0, 0.7, 3.0, 6.0);
        assert_eq!(
            est.estimate(&s).unwrap_err(),
            Rejection::Held {
                check: Check::OverTension
            }
        );
        assert_eq!(
            Rejection::Held {
                check: Check::OverTension
            }
            .reason(),
            "held_over_tension"
        );
        let mut params = PipelineParams::default();
        params.monitor.enabled = false;
        let mut off = Estimator::new(Pipeline::new(params));
        let e = off.estimate(&s).unwrap();
        assert_eq!(e, off.pipe.estimate(&s).unwrap());
    }

    #[test]
    fn a_jump_no_drone_can_make_is_covered() {
        let mut est = Estimator::new(Pipeline::new(PipelineParams::default()));
        est.estimate(&consistent(0.0, 0.7, 3.0, 3.5)).unwrap();
        // 1 m farther out in 20 ms (50 m/s): held back by the plausibility jump gate.
        let r = est.estimate(&consistent(0.02, 0.7, 4.0, 3.5)).unwrap_err();
        assert_eq!(r.reason(), "held_jump");
        // 0.35 m in 20 ms: within the gate's 3σ of the whole covariance, beyond the
        // motion check's 3σ of the sensor noise alone.
        let e = est.estimate(&consistent(0.02, 0.7, 3.35, 3.5)).unwrap();
        assert!(e.checks.contains(Check::Motion), "{:?}", e.checks);
        // A slow move is not.
        let mut est = Estimator::new(Pipeline::new(PipelineParams::default()));
        est.estimate(&consistent(0.0, 0.7, 3.0, 3.5)).unwrap();
        let e = est.estimate(&consistent(0.02, 0.7, 3.004, 3.5)).unwrap();
        assert!(e.checks.is_empty(), "{:?}", e.checks);
    }

    proptest! {
        #[test]
        fn never_shrinks_and_is_quiet_on_consistent_samples(
            beta_o in 0.2f64..1.3,
            length_m in 1.0f64..6.0,
            tension_n in 2.0f64..5.0,
            dbeta in -0.5f64..0.5,
            n in 2usize..20,
        ) {
            // The monitor's own effect: the weight as configured (`weight.rs` learns it,
            // which changes the pipeline's covariance by design).
            let mut params = PipelineParams::default();
            params.fusion.learn_weight = false;
            let mut est = Estimator::new(Pipeline::new(params));
            // A clean stream: consistent samples of a drone climbing slowly.
            for k in 0..n {
                let t = k as f64 * 0.02;
                let s = consistent(t, beta_o, length_m + 0.002 * k as f64, tension_n);
                let e = est.estimate(&s).unwrap();
                prop_assert!(e.checks.is_empty(), "{:?} at {k}", e.checks);
                prop_assert_eq!(e.covariance_m2, est.pipe.estimate(&s).unwrap().covariance_m2);
            }
            // Any sample: the covariance is the pipeline's plus a PSD matrix.
            let t = n as f64 * 0.02;
            let mut s = consistent(t, beta_o, length_m, tension_n);
            if let DroneSide::Elevation { beta_d_rad } = s.drone {
                s.drone = DroneSide::Elevation { beta_d_rad: beta_d_rad + dbeta };
            }
            if let (Ok(e), Ok(plain)) = (est.estimate(&s), est.pipe.estimate(&s)) {
                let added = e.covariance_m2 - plain.covariance_m2;
                let eig = added.symmetric_eigen().eigenvalues;
                prop_assert!(eig.min() >= -1e-12 * (1.0 + added.norm()), "{eig:?}");
            }
        }
    }
}
