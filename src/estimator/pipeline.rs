//! The estimation pipeline, shared unchanged by replay, evaluate, the simulator demo and
//! the daemon: a [`Sample`] (time is data, stamped by its source) goes through the
//! drone-side attitude compensation, the health checks, the catenary with its covariance,
//! an optional residual corrector (the sparse GP of `gp.rs`) and the base → NED frame
//! change. Pure: no I/O, no clock.

use crate::estimator::catenary::{
    self, CatenaryError, SensorSigmas, SolveOptions, SolveStatus, TetherMeasurement,
};
use crate::estimator::checks::{
    AzimuthParams, Check, Checks, Implausible, MonitorParams, PlausibilityParams,
};
use crate::estimator::frames::{self, BaseAttitude, BaseFrame, Gimbal};
use crate::estimator::fused::{self, FusedParams, Fusion, Outcome, Solver, WeightObservation};
use crate::estimator::motion::{MotionRates, MotionTracker, RATE_TIME_CONSTANT_S};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// How the drone-side elevation was measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DroneSide {
    /// `beta_d` w.r.t. the horizon, already attitude-compensated (rad).
    Elevation {
        /// Drone-side elevation (rad).
        beta_d_rad: f64,
    },
    /// Raw gimbal angles in the body frame plus the attitude (body FLU → base).
    Gimbal {
        /// Gimbal reading.
        gimbal: Gimbal,
        /// Attitude quaternion `(w, x, y, z)`.
        q_wxyz: [f64; 4],
    },
    /// Both: `beta_d` is used, the gimbal serves the planarity check (`docs/frames.md`).
    Both {
        /// Drone-side elevation (rad).
        beta_d_rad: f64,
        /// Gimbal reading.
        gimbal: Gimbal,
        /// Attitude quaternion `(w, x, y, z)`.
        q_wxyz: [f64; 4],
    },
}

/// One time-stamped set of tether measurements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Time of the measurement (s, the source's clock).
    pub t_s: f64,
    /// Base azimuth (rad).
    pub alpha_o_rad: f64,
    /// Base elevation (rad).
    pub beta_o_rad: f64,
    /// Drone-side angle.
    pub drone: DroneSide,
    /// Free tether length (m).
    pub length_m: f64,
    /// Tether tension (N), if measured.
    pub tension_n: Option<f64>,
    /// Attitude of the base sensor frame against gravity measured with this sample (a
    /// rover's own attitude, a log's `base_roll_rad`, `base_pitch_rad`); `None`: the
    /// configured static one (`[frame] base_roll_deg`, `base_pitch_deg`). After
    /// [`Pipeline::level`]: the attitude the base angles were levelled with.
    pub base_attitude: Option<BaseAttitude>,
}

/// Why a sample produced no estimate.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The catenary refused the measurement (non-finite, `L ≤ 0`, impossible angles).
    #[error(transparent)]
    Catenary(#[from] CatenaryError),
    /// The attitude quaternion was degenerate or non-finite.
    #[error("degenerate attitude quaternion")]
    BadAttitude,
    /// Tension below the configured threshold: the tether may be slack.
    #[error("slack tether: tension {tension_n:.2} N below {min_n:.2} N")]
    Slack {
        /// Measured tension (N).
        tension_n: f64,
        /// Threshold (N).
        min_n: f64,
    },
    /// The drone-side tangent leaves the base's vertical plane by more than allowed.
    #[error("non-planar tether: out-of-plane component {out_of_plane:.3} beyond {max:.3}")]
    NonPlanar {
        /// `t · n` of the unit tangent (sine of the out-of-plane angle).
        out_of_plane: f64,
        /// Threshold.
        max: f64,
    },
    /// Physically implausible, or off the recent track (`plausibility.rs`).
    #[error("implausible: {0}")]
    Implausible(#[from] Implausible),
    /// The consistency monitor held the estimate back (`consistency.rs`).
    #[error("held back by the consistency monitor: {}", check.as_str())]
    Held {
        /// The check that held it.
        check: Check,
    },
}

impl Rejection {
    /// Short machine-readable reason, used in status columns and counters.
    pub fn reason(&self) -> &'static str {
        match self {
            Rejection::Catenary(CatenaryError::NonFinite { .. }) => "non_finite",
            Rejection::Catenary(CatenaryError::NonPositiveLength { .. }) => "bad_length",
            Rejection::Catenary(CatenaryError::Impossible { .. }) => "impossible",
            Rejection::BadAttitude => "bad_attitude",
            Rejection::Slack { .. } => "slack",
            Rejection::NonPlanar { .. } => "non_planar",
            Rejection::Implausible(i) => i.reason(),
            Rejection::Held { check } => match check {
                Check::Tension => "held_tension",
                Check::OverTension => "held_over_tension",
                Check::Plane => "held_plane",
                Check::Motion => "held_motion",
                Check::UnderTension => "held_under_tension",
            },
        }
    }
}

/// What a residual corrector is given for one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectionInput {
    /// The catenary position in the base frame (m), with a tilted base's exit
    /// displacement ([`Estimate::catenary_m`], what training takes).
    pub position_m: Vector3<f64>,
    /// The measurement it came from (after attitude compensation / clamping as used).
    pub measurement: TetherMeasurement,
    /// Sensor-noise covariance of the catenary position (`J Σ Jᵀ`, base frame, m²): the
    /// part of the residual's scatter the pipeline already accounts for.
    pub sensor_cov_m2: Matrix3<f64>,
    /// The tether's rates at this sample (`motion.rs`; all 0 without a history).
    pub rates: MotionRates,
}

/// A residual correction in the base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction {
    /// Correction added to the catenary position (m), already scaled by the gate.
    pub delta_m: Vector3<f64>,
    /// Covariance added to the catenary covariance for the correction (m²).
    pub added_cov_m2: Matrix3<f64>,
    /// Gate `λ ∈ [0, 1]` that was applied.
    pub lambda: f64,
}

/// A learned correction of the catenary's systematic error (implemented by the GP).
pub trait ResidualCorrector: Send + Sync {
    /// The correction for one sample; `None` when the corrector declines (then the
    /// catenary estimate is used unchanged).
    fn correct(&self, input: &CorrectionInput) -> Option<Correction>;

    /// Time constant of the tether's rates it takes (s, `estimator::motion`), when it was
    /// trained on rates made with one; `None`: the pipeline's own.
    fn rate_time_constant_s(&self) -> Option<f64> {
        None
    }
}

/// Health thresholds of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthLimits {
    /// Minimum tension for a trusted tether shape (N); samples without a tension pass.
    pub min_tension_n: f64,
    /// Maximum out-of-plane component of the drone-side unit tangent.
    pub max_out_of_plane: f64,
}

impl Default for HealthLimits {
    fn default() -> Self {
        Self {
            min_tension_n: 0.5,
            max_out_of_plane: 0.2,
        }
    }
}

/// Unmodelled systematic error of the catenary (stiffness, friction, sensor bias, tether
/// dynamics), added to the sensor-noise covariance of catenary-only estimates as an
/// isotropic per-axis std-dev `floor_m + per_length · L`. The defaults come from the
/// paper's real flights (Table III: 5.4–6.0 cm 3-D RMSE at L ≈ 3 m, 7.9–9.3 cm at
/// L ≈ 4.5 m, i.e. about 3.3 and 5 cm per axis), not from the simulator. A GP correction
/// replaces this term with its own predictive uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelError {
    /// Length-independent part (m).
    pub floor_m: f64,
    /// Part proportional to the tether length (m per m).
    pub per_length: f64,
}

impl Default for ModelError {
    fn default() -> Self {
        Self {
            floor_m: 0.005,
            per_length: 0.010,
        }
    }
}

impl ModelError {
    /// Per-axis variance for a tether length (m²).
    pub fn variance_m2(&self, length_m: f64) -> f64 {
        let s = self.floor_m + self.per_length * length_m.max(0.0);
        s * s
    }
}

/// The catenary's model-error term per axis of the tether's plane
/// ([`plane_axes`]): across the base's vertical plane through the drone, along it
/// horizontally, and vertically. The configured term is the same on all three
/// ([`PlaneModelError::isotropic`], then the covariance is `s²I` whatever the
/// direction); a model learns the three from its training residuals, which are not
/// isotropic (across the plane only the azimuths and the model see the drone, along it
/// the sensor part already covers much of the error).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneModelError {
    /// Across the plane (horizontal).
    pub lateral: ModelError,
    /// Along the plane, horizontal (towards the drone).
    pub radial: ModelError,
    /// Vertical.
    pub vertical: ModelError,
}

impl Default for PlaneModelError {
    fn default() -> Self {
        Self::isotropic(ModelError::default())
    }
}

impl PlaneModelError {
    /// The same term on every axis.
    pub fn isotropic(e: ModelError) -> Self {
        Self {
            lateral: e,
            radial: e,
            vertical: e,
        }
    }

    /// The three terms in the order of [`plane_axes`]' rows.
    pub fn axes(&self) -> [ModelError; 3] {
        [self.lateral, self.radial, self.vertical]
    }

    /// Whether all three are the same.
    pub fn is_isotropic(&self) -> bool {
        self.lateral == self.radial && self.radial == self.vertical
    }

    /// The covariance (m², base frame) at a position (base frame, for the direction of
    /// the plane) and tether length.
    pub fn covariance_m2(&self, position_m: &Vector3<f64>, length_m: f64) -> Matrix3<f64> {
        if self.is_isotropic() {
            return Matrix3::identity() * self.lateral.variance_m2(length_m);
        }
        let r = plane_axes(position_m);
        let d =
            Matrix3::from_diagonal(&Vector3::from(self.axes().map(|e| e.variance_m2(length_m))));
        r.transpose() * d * r
    }
}

impl std::fmt::Display for PlaneModelError {
    /// `0.0050 m + 0.0100 m/m per axis`, or the three axes'.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let line = |e: &ModelError| format!("{:.4} m + {:.4} m/m", e.floor_m, e.per_length);
        if self.is_isotropic() {
            write!(f, "{} per axis", line(&self.lateral))
        } else {
            write!(
                f,
                "lateral {}, radial {}, vertical {}",
                line(&self.lateral),
                line(&self.radial),
                line(&self.vertical)
            )
        }
    }
}

/// The rows are the unit vectors (base frame, z up) across the base's vertical plane
/// through the position, along it horizontally, and up: `R·v` gives a base-frame vector's
/// lateral, radial and vertical parts. Within a millimetre of the vertical through the
/// base the plane is taken as the x-z plane.
pub fn plane_axes(position_m: &Vector3<f64>) -> Matrix3<f64> {
    let h = (position_m.x * position_m.x + position_m.y * position_m.y).sqrt();
    let (c, s) = if h > 1e-3 && h.is_finite() {
        (position_m.x / h, position_m.y / h)
    } else {
        (1.0, 0.0)
    };
    Matrix3::new(-s, c, 0.0, c, s, 0.0, 0.0, 0.0, 1.0)
}

/// Everything the pipeline needs, validated.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PipelineParams {
    /// Sensor noise.
    pub sigmas: SensorSigmas,
    /// Catenary validity options.
    pub solve: SolveOptions,
    /// Health limits.
    pub health: HealthLimits,
    /// Model-error term of catenary-only covariances.
    pub model_error: PlaneModelError,
    /// Base frame placement in local NED.
    pub frame: BaseFrame,
    /// The consistency monitor's thresholds (run by `consistency::Monitor`, not here).
    pub monitor: MonitorParams,
    /// The chord azimuth's blend of both tether ends (run with the monitor, not here).
    pub azimuth: AzimuthParams,
    /// Closed form or the tension-redundant fused estimate (`fused.rs`).
    pub fusion: Fusion,
    /// Attitude of the base sensor frame against gravity (`[frame] base_roll_deg`,
    /// `base_pitch_deg`): the base angles are levelled before anything else. A sample's
    /// own measured attitude ([`Sample::base_attitude`]) replaces it.
    pub base_attitude: BaseAttitude,
    /// Height of the tether exit above the axis the base tilts about (m, `[frame]
    /// base_exit_height_m`): a tilted base has moved its exit by
    /// [`BaseAttitude::exit_displacement_m`], added to the position. 0: the exit stays put.
    pub base_exit_height_m: f64,
    /// Physical plausibility limits (run by `consistency::Monitor` too).
    pub plausibility: PlausibilityParams,
    /// The velocity filter's settings (`velocity.rs`; run by the daemon when it sends the
    /// velocity, not here).
    pub velocity: crate::estimator::velocity::VelocityParams,
}

impl PipelineParams {
    /// The fused solve's parameters: `μ`, `g` and the gate are the monitor's, so the
    /// fusion and the tension check judge a sample alike.
    pub fn fused_params(&self) -> FusedParams {
        FusedParams {
            linear_density_kg_m: self.monitor.linear_density_kg_m,
            gravity_mps2: self.monitor.gravity_mps2,
            tension_sigma_rel: self.fusion.tension_sigma_rel,
            gate_sigma: self.monitor.tension_gate_sigma,
            linear_density_rel_sigma: self.fusion.linear_density_rel_sigma,
        }
    }
}

/// One estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Time of the sample it came from (s).
    pub t_s: f64,
    /// Catenary position in the base frame (m), before any correction.
    pub catenary_m: Vector3<f64>,
    /// Catenary-only covariance in the base frame (m²): sensor noise plus the model-error
    /// term.
    pub catenary_cov_m2: Matrix3<f64>,
    /// Sensor-noise part of it alone (`J Σ Jᵀ`, paper section III-B) (m²).
    pub sensor_cov_m2: Matrix3<f64>,
    /// Final position in the base frame (m) (corrected if a corrector applied).
    pub position_m: Vector3<f64>,
    /// Final covariance in the base frame (m²).
    pub covariance_m2: Matrix3<f64>,
    /// Final position in local NED (m).
    pub position_ned_m: Vector3<f64>,
    /// Final covariance in local NED (m²).
    pub covariance_ned_m2: Matrix3<f64>,
    /// Catenary status.
    pub status: SolveStatus,
    /// Gate λ of the correction, `None` without a corrector.
    pub lambda: Option<f64>,
    /// Drone-side elevation that was used (rad).
    pub beta_d_rad: f64,
    /// Out-of-plane component of the drone-side tangent (the planarity check's value),
    /// when the gimbal and attitude were measured.
    pub out_of_plane: Option<f64>,
    /// The consistency monitor's checks that grew the covariance (none straight out of
    /// the pipeline).
    pub checks: Checks,
    /// With `solver = "fused"`: how the fused solve went (fused with its normalised
    /// residual, or why the closed form was used); `None` with the closed form.
    pub fusion: Option<Outcome>,
    /// With a fused estimate: what it says of the tether's weight (`estimator::weight`).
    pub weight_observation: Option<WeightObservation>,
    /// How much of the consistency monitor's notch on the tether's first mode the
    /// position had (0: none, 1: all; `estimator::mode`); 0 straight out of the pipeline.
    pub mode_notch: f64,
    /// How late the position is through that notch (s, [`crate::estimator::mode::ModeNotch::lag_s`]):
    /// the autopilot link stamps the estimate `t_s` minus it; 0 straight out of the pipeline.
    pub mode_lag_s: f64,
}

/// The pipeline: parameters plus an optional corrector. Stateless per sample.
pub struct Pipeline {
    /// Validated parameters.
    pub params: PipelineParams,
    /// Residual corrector (GP), if configured. It corrects whatever `params.fusion.solver`
    /// gives, so it must have been trained on that solver's residuals: `tetherloc train`
    /// records the configured solver in the model, and `gp::load` refuses a model of
    /// another one.
    pub corrector: Option<Box<dyn ResidualCorrector>>,
    /// Time constant of the tether's rates (s, `estimator::motion`) when the corrector
    /// names none ([`ResidualCorrector::rate_time_constant_s`]): in `train`, the one the
    /// new model learns with.
    pub rate_time_constant_s: f64,
}

impl Pipeline {
    /// A catenary-only pipeline.
    pub fn new(params: PipelineParams) -> Self {
        Self {
            params,
            corrector: None,
            rate_time_constant_s: RATE_TIME_CONSTANT_S,
        }
    }

    /// The sample with its base angles rotated from the (tilted) sensor frame into the
    /// level frame, by the sample's own attitude or else the configured static one
    /// (`[frame] base_roll_deg`, `base_pitch_deg`); unchanged on a level base. The
    /// attitude used is kept in [`Sample::base_attitude`].
    pub fn level(&self, s: &Sample) -> Sample {
        let attitude = s.base_attitude.unwrap_or(self.params.base_attitude);
        let (alpha_o_rad, beta_o_rad) = attitude.level_angles(s.alpha_o_rad, s.beta_o_rad);
        Sample {
            alpha_o_rad,
            beta_o_rad,
            base_attitude: Some(attitude),
            ..*s
        }
    }

    /// Runs one sample through the pipeline.
    pub fn estimate(&self, s: &Sample) -> Result<Estimate, Rejection> {
        self.estimate_levelled(&self.level(s))
    }

    /// [`Self::estimate`] for a sample whose base angles are already levelled
    /// ([`Self::level`]), without a motion history (the rates of a first sample: 0).
    pub fn estimate_levelled(&self, s: &Sample) -> Result<Estimate, Rejection> {
        self.estimate_tracked(s, &mut MotionTracker::new())
    }

    /// [`Self::estimate_levelled`] with the stream's motion history: `motion` is fed the
    /// measurement of every sample that gets as far as one (past the tension and attitude
    /// checks), in sample order, and gives the corrector the rates. `consistency::Monitor`
    /// owns the history for `evaluate`, `replay` and the daemon, `gp::train::TrainData`
    /// for `train`.
    pub fn estimate_tracked(
        &self,
        s: &Sample,
        motion: &mut MotionTracker,
    ) -> Result<Estimate, Rejection> {
        let max = self.params.health.max_out_of_plane;
        self.estimate_with(s, motion, max, &self.params.fused_params())
    }

    /// [`Self::estimate_tracked`] with the planarity limit `max_out_of_plane` and the
    /// fused solve's parameters `fused_params` in place of the configured ones:
    /// `consistency::base_estimate` passes the tether's weight learnt so far
    /// (`estimator::weight`), and `consistency::Monitor` relaxes the limit (to infinity)
    /// once the estimates have stopped for `monitor_max_hold_s`, sending what it gives
    /// with the whip envelope instead of starving the autopilot.
    pub fn estimate_with(
        &self,
        s: &Sample,
        motion: &mut MotionTracker,
        max_out_of_plane: f64,
        fused_params: &FusedParams,
    ) -> Result<Estimate, Rejection> {
        let p = &self.params;
        if let Some(tension_n) = s.tension_n {
            if !tension_n.is_finite() {
                return Err(CatenaryError::NonFinite {
                    name: "tension_n",
                    value: tension_n,
                }
                .into());
            }
            if tension_n < p.health.min_tension_n {
                return Err(Rejection::Slack {
                    tension_n,
                    min_n: p.health.min_tension_n,
                });
            }
        }
        let mut out_of_plane = None;
        let beta_d_rad = match s.drone {
            DroneSide::Elevation { beta_d_rad } => beta_d_rad,
            DroneSide::Gimbal { gimbal, q_wxyz } | DroneSide::Both { gimbal, q_wxyz, .. } => {
                let q = attitude(&q_wxyz)?;
                for (name, value) in [
                    ("drone_gimbal_a_rad", gimbal.a_rad),
                    ("drone_gimbal_b_rad", gimbal.b_rad),
                ] {
                    if !value.is_finite() {
                        return Err(CatenaryError::NonFinite { name, value }.into());
                    }
                }
                let ang = frames::drone_tether_angle(gimbal.a_rad, gimbal.b_rad, &q, s.alpha_o_rad);
                if ang.out_of_plane.abs() > max_out_of_plane {
                    return Err(Rejection::NonPlanar {
                        out_of_plane: ang.out_of_plane,
                        max: max_out_of_plane,
                    });
                }
                out_of_plane = Some(ang.out_of_plane);
                match s.drone {
                    DroneSide::Both { beta_d_rad, .. } => beta_d_rad,
                    _ => ang.beta_d_rad,
                }
            }
        };
        let m = TetherMeasurement {
            alpha_o_rad: s.alpha_o_rad,
            beta_o_rad: s.beta_o_rad,
            beta_d_rad,
            length_m: s.length_m,
        };
        // The rates the corrector was trained on.
        let tau_s = self
            .corrector
            .as_ref()
            .and_then(|c| c.rate_time_constant_s())
            .unwrap_or(self.rate_time_constant_s);
        let rates = motion.update(s.t_s, &m, tau_s);
        let (sol, fusion, weight_observation) = match p.fusion.solver {
            Solver::ClosedForm => (catenary::solve(&m, &p.sigmas, &p.solve)?, None, None),
            Solver::Fused => {
                let f = fused::solve(&m, s.tension_n, &p.sigmas, &p.solve, fused_params)?;
                (f.solution, Some(f.outcome), f.weight_observation)
            }
        };
        let catenary_cov_m2 =
            sol.covariance_m2 + p.model_error.covariance_m2(&sol.position_m, m.length_m);
        let (mut position_m, mut covariance_m2, mut lambda) =
            (sol.position_m, catenary_cov_m2, None);
        // The catenary starts at the exit, which a tilted base has moved (a rover rocking
        // about an axis below it).
        let exit_m = s.base_attitude.map_or(Vector3::zeros(), |a| {
            a.exit_displacement_m(p.base_exit_height_m)
        });
        if let Some(corrector) = &self.corrector {
            // The corrector's added covariance stands in for the model-error term. Its
            // input is the position from the exit, as in training (`Estimate::catenary_m`).
            match corrector.correct(&CorrectionInput {
                position_m: sol.position_m + exit_m,
                measurement: m,
                sensor_cov_m2: sol.covariance_m2,
                rates,
            }) {
                Some(c) => {
                    position_m += c.delta_m;
                    covariance_m2 = sol.covariance_m2 + c.added_cov_m2;
                    lambda = Some(c.lambda);
                }
                None => lambda = Some(0.0),
            }
        }
        position_m += exit_m;
        Ok(Estimate {
            t_s: s.t_s,
            catenary_m: sol.position_m + exit_m,
            catenary_cov_m2,
            sensor_cov_m2: sol.covariance_m2,
            position_m,
            covariance_m2,
            position_ned_m: p.frame.point_to_ned(&position_m),
            covariance_ned_m2: p.frame.covariance_to_ned(&covariance_m2),
            status: sol.status,
            lambda,
            beta_d_rad,
            out_of_plane,
            checks: Checks::NONE,
            fusion,
            weight_observation,
            mode_notch: 0.0,
            mode_lag_s: 0.0,
        })
    }
}

fn attitude(q: &[f64; 4]) -> Result<UnitQuaternion<f64>, Rejection> {
    for (name, value) in ["qw", "qx", "qy", "qz"].into_iter().zip(q.iter().copied()) {
        if !value.is_finite() {
            return Err(CatenaryError::NonFinite { name, value }.into());
        }
    }
    frames::quaternion_wxyz(q[0], q[1], q[2], q[3]).ok_or(Rejection::BadAttitude)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::frames::{gimbal_from_tangent, tangent_from_angles};

    fn sample(drone: DroneSide) -> Sample {
        Sample {
            t_s: 1.0,
            alpha_o_rad: 1.774,
            beta_o_rad: 0.841,
            drone,
            length_m: 4.284,
            tension_n: Some(3.5),
            base_attitude: None,
        }
    }

    #[test]
    fn gimbal_path_equals_direct_elevation() {
        let pipe = Pipeline::new(PipelineParams::default());
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 2.0);
        let t = tangent_from_angles(1.774, 1.117);
        let (a, b) = gimbal_from_tangent(&t, &q);
        let qv = [q.w, q.i, q.j, q.k];
        let direct = pipe
            .estimate(&sample(DroneSide::Elevation { beta_d_rad: 1.117 }))
            .unwrap();
        let via = pipe
            .estimate(&sample(DroneSide::Gimbal {
                gimbal: Gimbal { a_rad: a, b_rad: b },
                q_wxyz: qv,
            }))
            .unwrap();
        assert!((direct.position_m - via.position_m).norm() < 1e-9);
    }

    #[test]
    fn health_checks_reject_with_reasons() {
        let pipe = Pipeline::new(PipelineParams::default());
        let mut s = sample(DroneSide::Elevation { beta_d_rad: 1.117 });
        s.tension_n = Some(0.1);
        assert_eq!(pipe.estimate(&s).unwrap_err().reason(), "slack");
        s.tension_n = Some(f64::NAN);
        assert_eq!(pipe.estimate(&s).unwrap_err().reason(), "non_finite");
        // Drone tangent 30° out of the base plane.
        let q = UnitQuaternion::identity();
        let t = tangent_from_angles(1.774 + 0.6, 1.117);
        let (a, b) = gimbal_from_tangent(&t, &q);
        let s = sample(DroneSide::Gimbal {
            gimbal: Gimbal { a_rad: a, b_rad: b },
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        assert_eq!(pipe.estimate(&s).unwrap_err().reason(), "non_planar");
        let s = sample(DroneSide::Gimbal {
            gimbal: Gimbal {
                a_rad: 0.0,
                b_rad: 0.0,
            },
            q_wxyz: [0.0; 4],
        });
        assert_eq!(pipe.estimate(&s).unwrap_err().reason(), "bad_attitude");
    }

    #[test]
    fn a_tilted_base_with_its_attitude_configured_gives_the_level_estimate() {
        let level = Pipeline::new(PipelineParams::default());
        let s = sample(DroneSide::Elevation { beta_d_rad: 1.117 });
        let want = level.estimate(&s).unwrap();
        // The same tether seen by a sensor pitched 4° and rolled −3°.
        let att = BaseAttitude {
            roll_rad: -3f64.to_radians(),
            pitch_rad: 4f64.to_radians(),
        };
        let t = att.rotation().inverse() * frames::tangent_from_angles(s.alpha_o_rad, s.beta_o_rad);
        let tilted = Sample {
            alpha_o_rad: t.y.atan2(t.x),
            beta_o_rad: t.z.asin(),
            ..s
        };
        let got = Pipeline::new(PipelineParams {
            base_attitude: att,
            ..PipelineParams::default()
        })
        .estimate(&tilted)
        .unwrap();
        assert!((got.position_m - want.position_m).norm() < 1e-9);
        // Without the attitude the same reading is centimetres off.
        let off = level.estimate(&tilted).unwrap();
        assert!((off.position_m - want.position_m).norm() > 0.05);
    }

    #[test]
    fn a_samples_own_base_attitude_replaces_the_static_one_and_moves_the_exit() {
        let s = sample(DroneSide::Elevation { beta_d_rad: 1.117 });
        let level = Pipeline::new(PipelineParams::default())
            .estimate(&s)
            .unwrap();
        let att = BaseAttitude {
            roll_rad: 2f64.to_radians(),
            pitch_rad: -3f64.to_radians(),
        };
        let t = att.rotation().inverse() * frames::tangent_from_angles(s.alpha_o_rad, s.beta_o_rad);
        let seen = Sample {
            alpha_o_rad: t.y.atan2(t.x),
            beta_o_rad: t.z.asin(),
            ..s
        };
        // A configured static attitude that is wrong for this sample.
        let params = PipelineParams {
            base_attitude: BaseAttitude {
                roll_rad: 0.0,
                pitch_rad: 5f64.to_radians(),
            },
            base_exit_height_m: 0.5,
            ..PipelineParams::default()
        };
        let pipe = Pipeline::new(params);
        let measured = pipe
            .estimate(&Sample {
                base_attitude: Some(att),
                ..seen
            })
            .unwrap();
        // The catenary from the levelled angles, plus the exit's displacement.
        let exit = att.exit_displacement_m(0.5);
        assert!(exit.norm() > 0.02, "{exit}");
        assert!((measured.position_m - (level.position_m + exit)).norm() < 1e-9);
        assert!((measured.catenary_m - (level.catenary_m + exit)).norm() < 1e-9);
        // Without its own attitude the sample is levelled by the static one: off.
        let fallback = pipe.estimate(&seen).unwrap();
        let static_exit = params.base_attitude.exit_displacement_m(0.5);
        assert!((fallback.position_m - measured.position_m).norm() > 0.05);
        assert!(
            (pipe.level(&seen).base_attitude.unwrap() == params.base_attitude)
                && (fallback.position_m - level.position_m - static_exit).norm() > 0.05
        );
        // A corrector is given the position from the exit, as training computes its
        // inputs (`Estimate::catenary_m`).
        type Log = std::sync::Arc<std::sync::Mutex<Vec<Vector3<f64>>>>;
        struct Seen(Log);
        impl ResidualCorrector for Seen {
            fn correct(&self, input: &CorrectionInput) -> Option<Correction> {
                self.0.lock().unwrap().push(input.position_m);
                None
            }
        }
        let log = Log::default();
        let mut with = Pipeline::new(params);
        with.corrector = Some(Box::new(Seen(log.clone())));
        let e = with
            .estimate(&Sample {
                base_attitude: Some(att),
                ..seen
            })
            .unwrap();
        let got = log.lock().unwrap()[0];
        assert!(
            (got - e.catenary_m).norm() < 1e-12,
            "{got} vs {}",
            e.catenary_m
        );
    }

    #[test]
    fn the_rates_are_made_with_the_correctors_time_constant() {
        // A drone circling: the base azimuth turns at 0.1 rad/s. After 1 s the rates the
        // corrector is given have come 1 − e^(−1/τ) of the way: with its own 0.5 s most
        // of it, with the pipeline's 2 s (no time constant named) less.
        type Log = std::sync::Arc<std::sync::Mutex<Vec<f64>>>;
        struct Rates(Log, Option<f64>);
        impl ResidualCorrector for Rates {
            fn correct(&self, input: &CorrectionInput) -> Option<Correction> {
                self.0.lock().unwrap().push(input.rates.alpha_o_rad_s);
                None
            }
            fn rate_time_constant_s(&self) -> Option<f64> {
                self.1
            }
        }
        let after_1s = |tau: Option<f64>| {
            let log = Log::default();
            let mut pipe = Pipeline::new(PipelineParams::default());
            pipe.corrector = Some(Box::new(Rates(log.clone(), tau)));
            let mut motion = MotionTracker::new();
            for k in 0..=50 {
                let t = 0.02 * k as f64;
                let s = Sample {
                    t_s: t,
                    alpha_o_rad: 1.774 + 0.1 * t,
                    ..sample(DroneSide::Elevation { beta_d_rad: 1.117 })
                };
                pipe.estimate_tracked(&s, &mut motion).unwrap();
            }
            let r = *log.lock().unwrap().last().unwrap();
            r
        };
        let (own, default) = (after_1s(Some(0.5)), after_1s(None));
        assert!((own - 0.1 * (1.0 - (-2.0f64).exp())).abs() < 2e-3, "{own}");
        let want = 0.1 * (1.0 - (-1.0 / RATE_TIME_CONSTANT_S).exp());
        assert!((default - want).abs() < 2e-3, "{default} vs {want}");
    }

    #[test]
    fn ned_output_uses_the_frame() {
        let mut params = PipelineParams::default();
        params.frame.psi_rad = std::f64::consts::FRAC_PI_2;
        let e = Pipeline::new(params)
            .estimate(&sample(DroneSide::Elevation { beta_d_rad: 1.117 }))
            .unwrap();
        let p = e.position_m;
        assert!((e.position_ned_m - Vector3::new(p.y, p.x, -p.z)).norm() < 1e-12);
        assert!((e.covariance_ned_m2[(0, 0)] - e.covariance_m2[(1, 1)]).abs() < 1e-15);
    }
}
