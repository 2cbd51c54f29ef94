//! Configuration: `config.toml` parsed in two stages (ripgrep style). [`RawConfig`] mirrors
//! the file exactly (`deny_unknown_fields`, every key optional with the shipped default);
//! [`Config::from_raw`] validates it into typed values. Every error names the file and the
//! key (`sensors.sigma_beta_o_rad`).

pub mod daemon;
pub mod fragment;
pub mod gp;
pub mod mocap;
pub mod rover;
pub mod sim;
pub mod validate;

pub use validate::ConfigError;
use validate::Validator;

use crate::estimator::azimuth::AzimuthParams;
use crate::estimator::catenary::{SensorSigmas, SolveOptions};
use crate::estimator::checks::{MonitorParams, PlausibilityParams};
use crate::estimator::frames::{BaseAttitude, BaseFrame};
use crate::estimator::fused::{Fusion, Solver};
use crate::estimator::pipeline::{HealthLimits, PipelineParams};
use crate::estimator::velocity::VelocityParams;
use nalgebra::Vector3;
use serde::Deserialize;
use std::f64::consts::FRAC_PI_2;
use std::path::{Path, PathBuf};

/// Largest angle std-dev in `[sensors]` (rad, about 29°): beyond it the linearised
/// covariance means nothing (Table II's are 0.0005–0.026 rad).
pub const MAX_SIGMA_RAD: f64 = 0.5;
/// Largest tether length std-dev in `[sensors]` (m; Table II's is 0.003 m).
pub const MAX_SIGMA_LENGTH_M: f64 = 1.0;
/// Largest component of `[frame] base_offset_ned_m` (m): PX4's local frame is local.
pub const MAX_BASE_OFFSET_M: f64 = 10_000.0;

/// Largest `[estimator] impossible_sigma`: beyond it every angle pair is "possible".
pub const MAX_IMPOSSIBLE_SIGMA: f64 = 100.0;
/// Deepest `[estimator] ground_z_m` (m): the base exit at most this high above the ground.
pub const MAX_GROUND_M: f64 = 1_000.0;

/// `[sensors]`: measurement noise (std-devs), defaults from the paper's Table II.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawSensors {
    /// σ of the base azimuth (rad).
    pub sigma_alpha_o_rad: f64,
    /// σ of the base elevation (rad).
    pub sigma_beta_o_rad: f64,
    /// σ of the drone-side elevation (rad).
    pub sigma_beta_d_rad: f64,
    /// σ of the tether length (m).
    pub sigma_length_m: f64,
}

impl Default for RawSensors {
    fn default() -> Self {
        let s = SensorSigmas::TABLE_II;
        Self {
            sigma_alpha_o_rad: s.alpha_o_rad,
            sigma_beta_o_rad: s.beta_o_rad,
            sigma_beta_d_rad: s.beta_d_rad,
            sigma_length_m: s.length_m,
        }
    }
}

/// `[estimator]`: validity rule and health limits.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawEstimator {
    /// Mahalanobis distance (σ) from any hanging chain beyond which angles are impossible.
    pub impossible_sigma: f64,
    /// Tension below which the tether counts as slack (N).
    pub min_tension_n: f64,
    /// Maximum out-of-plane component of the drone-side unit tangent (0..1).
    pub max_out_of_plane: f64,
    /// Unmodelled-error std-dev per axis added to catenary-only covariances (m).
    pub model_error_m: f64,
    /// Its part proportional to the tether length (m per m of tether).
    pub model_error_per_m: f64,
    /// Run the consistency monitor (grows the covariance / holds estimates back).
    pub monitor: bool,
    /// Tether mass per length (kg/m), for the tension check.
    pub tether_linear_density_kg_m: f64,
    /// Relative std-dev of the tension reading (tension check).
    pub tension_sigma_rel: f64,
    /// Gate of the tension check (std-devs of the drone-side angle residual).
    pub tension_gate_sigma: f64,
    /// Tension above which estimates are held back (N).
    pub max_tension_n: f64,
    /// Tension below which estimates are held back (N): the winch has lost the tether.
    pub low_tension_n: f64,
    /// Out-of-plane component beyond which the covariance grows across the plane.
    pub plane_gate: f64,
    /// Fastest plausible drone speed (m/s), motion check.
    pub max_speed_mps: f64,
    /// How long a fired check keeps its effect (s).
    pub monitor_latch_s: f64,
    /// Longest hold (over-tension, tension-and-plane) or planarity refusal before estimates
    /// go out with the whip envelope (s).
    pub monitor_max_hold_s: f64,
    /// Std-dev of the whip envelope per metre of free tether (m/m).
    pub monitor_whip_sigma_per_m: f64,
    /// Quality factor of the notch on the tether's first transverse mode (0 = off).
    pub monitor_mode_notch_q: f64,
    /// RMS of the mode's content that engages the notch (m; 0 = always engaged).
    pub monitor_mode_notch_engage_m: f64,
    /// Weight of the drone-side azimuth's fast offset in the chord azimuth (0..1).
    pub azimuth_blend: f64,
    /// High-pass time constant of that offset (s).
    pub azimuth_blend_tau_s: f64,
    /// Estimator: `closed_form` (the paper's, from the angles and length) or `fused`
    /// (all four measurements, with the tension; `estimator::fused`).
    pub solver: String,
    /// Relative std-dev of the tension in the fused estimate.
    pub fused_tension_sigma_rel: f64,
    /// Relative std-dev of the tether's mass per length, added to the fused estimate's
    /// covariance (a consider parameter).
    pub tether_linear_density_rel_sigma: f64,
    /// Learn the tether's weight in flight from the fused fit's residuals
    /// (`estimator::weight`), starting from `tether_linear_density_kg_m` known to
    /// `tether_linear_density_rel_sigma`.
    pub learn_tether_weight: bool,
    /// Height of the ground in the base frame (m, z up): no estimate below it.
    pub ground_z_m: f64,
    /// How many of its vertical σ an estimate may lie below the ground.
    pub below_ground_sigma: f64,
    /// Mechanical range of the base elevation in the exit guide (rad): `[min, max]`.
    pub beta_o_range_rad: [f64; 2],
    /// Largest per-axis σ an estimate may carry (m).
    pub max_sigma_m: f64,
    /// Largest drone acceleration (m/s²), jump gate.
    pub max_accel_mps2: f64,
    /// Std-dev of the drone's acceleration in the velocity filter (m/s², white noise).
    pub velocity_accel_sigma_mps2: f64,
}

impl Default for RawEstimator {
    fn default() -> Self {
        let h = HealthLimits::default();
        let m = MonitorParams::default();
        let g = PlausibilityParams::default();
        Self {
            impossible_sigma: SolveOptions::default().impossible_sigma,
            min_tension_n: h.min_tension_n,
            max_out_of_plane: h.max_out_of_plane,
            model_error_m: crate::estimator::pipeline::ModelError::default().floor_m,
            model_error_per_m: crate::estimator::pipeline::ModelError::default().per_length,
            monitor: m.enabled,
            tether_linear_density_kg_m: m.linear_density_kg_m,
            tension_sigma_rel: m.tension_sigma_rel,
            tension_gate_sigma: m.tension_gate_sigma,
            max_tension_n: m.max_tension_n,
            low_tension_n: m.low_tension_n,
            plane_gate: m.plane_gate,
            max_speed_mps: m.max_speed_mps,
            monitor_latch_s: m.latch_s,
            monitor_max_hold_s: m.max_hold_s,
            monitor_whip_sigma_per_m: m.whip_sigma_per_m,
            monitor_mode_notch_q: m.mode_notch_q,
            monitor_mode_notch_engage_m: m.mode_notch_engage_m,
            azimuth_blend: AzimuthParams::default().weight,
            azimuth_blend_tau_s: AzimuthParams::default().tau_s,
            solver: Fusion::default().solver.as_str().to_string(),
            fused_tension_sigma_rel: Fusion::default().tension_sigma_rel,
            tether_linear_density_rel_sigma: Fusion::default().linear_density_rel_sigma,
            learn_tether_weight: Fusion::default().learn_weight,
            ground_z_m: g.ground_z_m,
            below_ground_sigma: g.below_ground_sigma,
            beta_o_range_rad: [g.beta_o_range_rad.0, g.beta_o_range_rad.1],
            max_sigma_m: g.max_sigma_m,
            max_accel_mps2: g.max_accel_mps2,
            velocity_accel_sigma_mps2: VelocityParams::default().accel_sigma_mps2,
        }
    }
}

/// `[frame]`: where the base frame sits in PX4's local NED frame.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawFrame {
    /// Compass bearing of the base x axis, degrees clockwise from North.
    pub base_bearing_deg: f64,
    /// Base origin in local NED (m): `[north, east, down]`.
    pub base_offset_ned_m: [f64; 3],
    /// Roll of the base sensor frame against gravity (deg), a base on a slope.
    pub base_roll_deg: f64,
    /// Pitch of the base sensor frame against gravity (deg).
    pub base_pitch_deg: f64,
    /// Height of the tether exit above the axis the base tilts about (m): a tilted base
    /// has moved its exit (a rover rocking on its suspension).
    pub base_exit_height_m: f64,
}

/// The whole file, as written.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawConfig {
    /// `[sensors]`
    pub sensors: RawSensors,
    /// `[estimator]`
    pub estimator: RawEstimator,
    /// `[frame]`
    pub frame: RawFrame,
    /// `[gp]` (see `gp::RawGp`)
    pub gp: crate::config::gp::RawGp,
    /// `[daemon]` (see `daemon::config`)
    pub daemon: crate::config::daemon::RawDaemon,
    /// `[sources]`
    pub sources: crate::config::daemon::RawSources,
    /// `[mavlink]`
    pub mavlink: crate::config::daemon::RawMavlink,
    /// `[tms]`
    pub tms: crate::config::daemon::RawTms,
    /// `[adc]`
    pub adc: crate::config::daemon::RawAdc,
    /// `[sim]` (see `sim::config`)
    pub sim: crate::config::sim::RawSim,
    /// `[mocap]` (see `mocap`)
    pub mocap: crate::config::mocap::RawMocap,
    /// `[rover]` (see `rover`)
    pub rover: crate::config::rover::RawRover,
}

/// The validated configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Where it came from (for messages), `None` for built-in defaults.
    pub source: Option<PathBuf>,
    /// Pipeline parameters.
    pub pipeline: PipelineParams,
    /// The residual GP's `[gp]` section.
    pub gp: crate::config::gp::GpConfig,
    /// The daemon's sections (`tetherloc run`).
    pub daemon: crate::config::daemon::DaemonConfig,
    /// The simulator (`tetherloc sim`, the daemon's `--sim` source).
    pub sim: crate::sim::SimConfig,
    /// Motion-capture ground truth: its frame (merge-gt and live) and live source.
    pub mocap: crate::config::mocap::MocapConfig,
    /// The rover whose MAVLink ATTITUDE levels the base per sample, if any.
    pub rover: Option<crate::config::rover::RoverConfig>,
}

impl Default for Config {
    fn default() -> Self {
        Self::from_raw(RawConfig::default(), Path::new("<defaults>"))
            .expect("built-in defaults are valid")
    }
}

impl Config {
    /// Reads and validates a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        let mut cfg = Self::parse(&text, path)?;
        cfg.source = Some(path.to_path_buf());
        Ok(cfg)
    }

    /// Parses and validates TOML text; `path` is used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let raw: RawConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: path.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        })?;
        Self::from_raw(raw, path)
    }

    /// Validates raw values.
    pub fn from_raw(raw: RawConfig, path: &Path) -> Result<Config, ConfigError> {
        let v = Validator::new(path);
        let gp = gp::GpConfig::from_raw(raw.gp.clone(), &v)?;
        let daemon = daemon::DaemonConfig::from_raw(
            daemon::RawSections {
                daemon: &raw.daemon,
                sources: &raw.sources,
                mavlink: &raw.mavlink,
                tms: &raw.tms,
                adc: &raw.adc,
            },
            &v,
        )?;
        let sim = raw.sim.validate(&v)?;
        let mocap = mocap::MocapConfig::from_raw(&raw.mocap, &daemon.mavlink, &v)?;
        let rover = raw.rover.validate(&raw.mavlink, &v)?;
        let s = &raw.sensors;
        let sigmas = SensorSigmas {
            alpha_o_rad: v.positive_max(
                "sensors.sigma_alpha_o_rad",
                s.sigma_alpha_o_rad,
                MAX_SIGMA_RAD,
            )?,
            beta_o_rad: v.positive_max(
                "sensors.sigma_beta_o_rad",
                s.sigma_beta_o_rad,
                MAX_SIGMA_RAD,
            )?,
            beta_d_rad: v.positive_max(
                "sensors.sigma_beta_d_rad",
                s.sigma_beta_d_rad,
                MAX_SIGMA_RAD,
            )?,
            length_m: v.positive_max(
                "sensors.sigma_length_m",
                s.sigma_length_m,
                MAX_SIGMA_LENGTH_M,
            )?,
        };
        let e = &raw.estimator;
        let solve = SolveOptions {
            impossible_sigma: v.positive_max(
                "estimator.impossible_sigma",
                e.impossible_sigma,
                MAX_IMPOSSIBLE_SIGMA,
            )?,
        };
        let model_error = crate::estimator::pipeline::PlaneModelError::isotropic(
            crate::estimator::pipeline::ModelError {
                floor_m: v.range("estimator.model_error_m", e.model_error_m, 0.0, 10.0)?,
                per_length: v.range(
                    "estimator.model_error_per_m",
                    e.model_error_per_m,
                    0.0,
                    1.0,
                )?,
            },
        );
        let health = HealthLimits {
            min_tension_n: v.range("estimator.min_tension_n", e.min_tension_n, 0.0, 1e3)?,
            max_out_of_plane: v.range(
                "estimator.max_out_of_plane",
                e.max_out_of_plane,
                0.0,
                1.0,
            )?,
        };
        let monitor = MonitorParams {
            enabled: e.monitor,
            linear_density_kg_m: v.positive_max(
                "estimator.tether_linear_density_kg_m",
                e.tether_linear_density_kg_m,
                10.0,
            )?,
            // The flight's gravity: `[gp] gravity_mps2`, replaced by `--gravity` or the
            // simulator's where those apply (gp::load).
            gravity_mps2: gp.gravity_mps2,
            tension_sigma_rel: v.positive_max(
                "estimator.tension_sigma_rel",
                e.tension_sigma_rel,
                10.0,
            )?,
            tension_gate_sigma: v.positive_max(
                "estimator.tension_gate_sigma",
                e.tension_gate_sigma,
                100.0,
            )?,
            max_tension_n: v.positive_max("estimator.max_tension_n", e.max_tension_n, 1e3)?,
            low_tension_n: v.range("estimator.low_tension_n", e.low_tension_n, 0.0, 1e3)?,
            plane_gate: v.positive_max("estimator.plane_gate", e.plane_gate, 1.0)?,
            max_speed_mps: v.positive_max("estimator.max_speed_mps", e.max_speed_mps, 100.0)?,
            latch_s: v.range("estimator.monitor_latch_s", e.monitor_latch_s, 0.0, 60.0)?,
            max_hold_s: v.range(
                "estimator.monitor_max_hold_s",
                e.monitor_max_hold_s,
                0.0,
                60.0,
            )?,
            whip_sigma_per_m: v.positive_max(
                "estimator.monitor_whip_sigma_per_m",
                e.monitor_whip_sigma_per_m,
                10.0,
            )?,
            mode_notch_q: v.range(
                "estimator.monitor_mode_notch_q",
                e.monitor_mode_notch_q,
                0.0,
                20.0,
            )?,
            mode_notch_engage_m: v.range(
                "estimator.monitor_mode_notch_engage_m",
                e.monitor_mode_notch_engage_m,
                0.0,
                10.0,
            )?,
        };
        let azimuth = AzimuthParams {
            weight: v.range("estimator.azimuth_blend", e.azimuth_blend, 0.0, 1.0)?,
            tau_s: v.positive_max("estimator.azimuth_blend_tau_s", e.azimuth_blend_tau_s, 60.0)?,
        };
        if monitor.max_tension_n <= health.min_tension_n {
            return Err(v.invalid(
                "estimator.max_tension_n",
                format!(
                    "must be above estimator.min_tension_n ({}), got {}",
                    health.min_tension_n, monitor.max_tension_n
                ),
            ));
        }
        if !(health.min_tension_n..monitor.max_tension_n).contains(&monitor.low_tension_n) {
            return Err(v.invalid(
                "estimator.low_tension_n",
                format!(
                    "must be within [estimator.min_tension_n, estimator.max_tension_n) = [{}, {}), got {}",
                    health.min_tension_n, monitor.max_tension_n, monitor.low_tension_n
                ),
            ));
        }
        let fusion = Fusion {
            solver: Solver::parse(&e.solver).ok_or_else(|| {
                v.invalid(
                    "estimator.solver",
                    format!("must be \"closed_form\" or \"fused\", got {:?}", e.solver),
                )
            })?,
            tension_sigma_rel: v.positive_max(
                "estimator.fused_tension_sigma_rel",
                e.fused_tension_sigma_rel,
                10.0,
            )?,
            linear_density_rel_sigma: v.range(
                "estimator.tether_linear_density_rel_sigma",
                e.tether_linear_density_rel_sigma,
                0.0,
                1.0,
            )?,
            learn_weight: e.learn_tether_weight,
        };
        let br = e.beta_o_range_rad;
        let guide = (
            v.range(
                "estimator.beta_o_range_rad[0]",
                br[0],
                -FRAC_PI_2,
                3.0 * FRAC_PI_2,
            )?,
            v.range(
                "estimator.beta_o_range_rad[1]",
                br[1],
                -FRAC_PI_2,
                3.0 * FRAC_PI_2,
            )?,
        );
        if guide.1 <= guide.0 {
            return Err(v.invalid(
                "estimator.beta_o_range_rad",
                format!("must be [min, max] with min < max, got {br:?}"),
            ));
        }
        let plausibility = PlausibilityParams {
            ground_z_m: v.range("estimator.ground_z_m", e.ground_z_m, -MAX_GROUND_M, 0.0)?,
            below_ground_sigma: v.range(
                "estimator.below_ground_sigma",
                e.below_ground_sigma,
                0.0,
                10.0,
            )?,
            beta_o_range_rad: guide,
            // The envelope: no tether longer than the TMS's calibrated range.
            max_length_m: daemon.tms.tether.length_range_m.1,
            max_sigma_m: v.positive_max("estimator.max_sigma_m", e.max_sigma_m, 1e3)?,
            max_speed_mps: monitor.max_speed_mps,
            max_accel_mps2: v.positive_max("estimator.max_accel_mps2", e.max_accel_mps2, 1e3)?,
        };
        let f = &raw.frame;
        let psi = v.range("frame.base_bearing_deg", f.base_bearing_deg, -360.0, 360.0)?;
        for (i, c) in f.base_offset_ned_m.iter().enumerate() {
            v.range(
                &format!("frame.base_offset_ned_m[{i}]"),
                *c,
                -MAX_BASE_OFFSET_M,
                MAX_BASE_OFFSET_M,
            )?;
        }
        let base_attitude = BaseAttitude {
            roll_rad: v
                .range("frame.base_roll_deg", f.base_roll_deg, -45.0, 45.0)?
                .to_radians(),
            pitch_rad: v
                .range("frame.base_pitch_deg", f.base_pitch_deg, -45.0, 45.0)?
                .to_radians(),
        };
        let frame = BaseFrame {
            psi_rad: psi.to_radians(),
            offset_ned_m: Vector3::from(f.base_offset_ned_m),
        };
        Ok(Config {
            source: None,
            gp,
            pipeline: PipelineParams {
                sigmas,
                solve,
                health,
                model_error,
                frame,
                monitor,
                azimuth,
                fusion,
                base_attitude,
                base_exit_height_m: v.range(
                    "frame.base_exit_height_m",
                    f.base_exit_height_m,
                    0.0,
                    5.0,
                )?,
                plausibility,
                velocity: VelocityParams {
                    accel_sigma_mps2: v.positive_max(
                        "estimator.velocity_accel_sigma_mps2",
                        e.velocity_accel_sigma_mps2,
                        100.0,
                    )?,
                    ..VelocityParams::default()
                },
            },
            daemon,
            sim,
            mocap,
            rover,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::parse(text, Path::new("cfg.toml"))
    }

    #[test]
    fn shipped_config_parses_and_equals_defaults() {
        let text = include_str!("../../config.toml");
        let cfg = parse(text).unwrap();
        assert_eq!(cfg.pipeline, Config::default().pipeline);
    }

    #[test]
    fn empty_file_gives_defaults() {
        assert_eq!(parse("").unwrap().pipeline.sigmas, SensorSigmas::TABLE_II);
    }

    #[test]
    fn base_attitude_is_read_in_degrees_and_bounded() {
        let c = parse("[frame]\nbase_roll_deg = 2.0\nbase_pitch_deg = -3.0\n").unwrap();
        let a = c.pipeline.base_attitude;
        assert!((a.roll_rad - 2f64.to_radians()).abs() < 1e-15);
        assert!((a.pitch_rad + 3f64.to_radians()).abs() < 1e-15);
        let e = parse("[frame]\nbase_pitch_deg = 60.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame.base_pitch_deg"), "{e}");
    }

    #[test]
    fn solver_key_is_parsed_and_a_bad_one_named() {
        let c = parse("[estimator]\nsolver = \"fused\"\nfused_tension_sigma_rel = 0.2\n").unwrap();
        assert_eq!(c.pipeline.fusion.solver, Solver::Fused);
        assert_eq!(c.pipeline.fusion.tension_sigma_rel, 0.2);
        let e = parse("[estimator]\nsolver = \"kalman\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("estimator.solver") && e.contains("kalman"),
            "{e}"
        );
        let e = parse("[estimator]\nfused_tension_sigma_rel = 0.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("estimator.fused_tension_sigma_rel"), "{e}");
    }

    #[test]
    fn weight_uncertainty_and_low_tension_keys_are_parsed_and_bounded() {
        let c = parse("[estimator]\ntether_linear_density_rel_sigma = 0.0\nlow_tension_n = 1.0\n")
            .unwrap();
        assert_eq!(c.pipeline.fusion.linear_density_rel_sigma, 0.0);
        assert_eq!(c.pipeline.monitor.low_tension_n, 1.0);
        for (text, key) in [
            (
                "tether_linear_density_rel_sigma = -0.1",
                "estimator.tether_linear_density_rel_sigma",
            ),
            (
                "tether_linear_density_rel_sigma = 1.5",
                "estimator.tether_linear_density_rel_sigma",
            ),
            // Not above the slack limit (0.5 N), nor at or above max_tension_n (5 N).
            ("low_tension_n = 0.4", "estimator.low_tension_n"),
            ("low_tension_n = 5.0", "estimator.low_tension_n"),
            ("low_tension_n = nan", "estimator.low_tension_n"),
        ] {
            let e = parse(&format!("[estimator]\n{text}\n"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn monitor_keys_are_validated_by_name() {
        let e = parse("[estimator]\nmax_tension_n = 0.2\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("estimator.max_tension_n"), "{e}");
        let e = parse("[estimator]\ntether_linear_density_kg_m = -1.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("estimator.tether_linear_density_kg_m"), "{e}");
        let c = parse("[estimator]\nmonitor = false\n[gp]\ngravity_mps2 = 3.71\n").unwrap();
        assert!(!c.pipeline.monitor.enabled);
        assert_eq!(c.pipeline.monitor.gravity_mps2, 3.71);
    }

    #[test]
    fn every_estimator_and_gp_number_is_bounded() {
        // Issue 14: these were accepted (1e155 made every covariance NaN).
        for (text, key) in [
            (
                "[sensors]\nsigma_beta_d_rad = 1e155\n",
                "sensors.sigma_beta_d_rad",
            ),
            (
                "[estimator]\nimpossible_sigma = 1e9\n",
                "estimator.impossible_sigma",
            ),
            (
                "[estimator]\nmax_tension_n = 1e9\n",
                "estimator.max_tension_n",
            ),
            ("[estimator]\nground_z_m = 5.0\n", "estimator.ground_z_m"),
            (
                "[estimator]\nbelow_ground_sigma = -1.0\n",
                "estimator.below_ground_sigma",
            ),
            (
                "[estimator]\nbeta_o_range_rad = [-9.0, 1.0]\n",
                "estimator.beta_o_range_rad[0]",
            ),
            (
                "[estimator]\nbeta_o_range_rad = [1.0, 0.5]\n",
                "estimator.beta_o_range_rad",
            ),
            ("[estimator]\nmax_sigma_m = 1e9\n", "estimator.max_sigma_m"),
            (
                "[estimator]\nmax_accel_mps2 = 0.0\n",
                "estimator.max_accel_mps2",
            ),
            ("[gp]\ns_max_m = 1e300\n", "gp.s_max_m"),
            ("[gp]\ncoverage_margin = inf\n", "gp.coverage_margin"),
            ("[tms]\nlength_range_m = [0.2, 1e9]\n", "tms.length_range_m"),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(&format!("key `{key}`")), "{text}: {e}");
            assert_eq!(e.lines().count(), 1, "{e}");
        }
        // The envelope is the TMS's longest tether.
        let c = parse("[tms]\nlength_range_m = [0.2, 30.0]\n").unwrap();
        assert_eq!(c.pipeline.plausibility.max_length_m, 30.0);
    }

    #[test]
    fn typo_names_the_key_and_file() {
        let e = parse("[sensors]\nsigma_beta_0_rad = 0.01\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("cfg.toml: "), "{e}");
        assert!(e.contains("sigma_beta_0_rad"), "{e}");
        let e = parse("[sensorz]\n").unwrap_err().to_string();
        assert!(e.contains("sensorz"), "{e}");
    }

    #[test]
    fn wrong_type_and_bad_values_name_the_key() {
        let e = parse("[frame]\nbase_bearing_deg = \"north\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("base_bearing_deg"), "{e}");
        let e = parse("[sensors]\nsigma_length_m = -0.1\n")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "cfg.toml: key `sensors.sigma_length_m`: must be > 0 and <= 1, got -0.1"
        );
        let e = parse("[sensors]\nsigma_length_m = nan\n")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "cfg.toml: key `sensors.sigma_length_m`: must be > 0 and <= 1, got NaN"
        );
        let e = parse("[estimator]\nmax_out_of_plane = 2.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("estimator.max_out_of_plane"), "{e}");
    }

    /// `[sensors]` and `[frame]` numbers have bounds: a σ of 1e155 rad made every
    /// covariance NaN; an offset of 1e12 m is no base.
    #[test]
    fn sensor_sigmas_and_frame_numbers_out_of_bounds_name_their_key() {
        for (text, key) in [
            (
                "[sensors]\nsigma_beta_d_rad = 1e155\n",
                "sensors.sigma_beta_d_rad",
            ),
            (
                "[sensors]\nsigma_alpha_o_rad = 2.0\n",
                "sensors.sigma_alpha_o_rad",
            ),
            (
                "[sensors]\nsigma_beta_o_rad = 0.0\n",
                "sensors.sigma_beta_o_rad",
            ),
            (
                "[sensors]\nsigma_length_m = 5.0\n",
                "sensors.sigma_length_m",
            ),
            (
                "[frame]\nbase_bearing_deg = 1e9\n",
                "frame.base_bearing_deg",
            ),
            (
                "[frame]\nbase_offset_ned_m = [0.0, 1e12, 0.0]\n",
                "frame.base_offset_ned_m[1]",
            ),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("cfg.toml: key `{key}`: ")),
                "{text} → {e}"
            );
        }
    }

    #[test]
    fn bearing_is_converted_to_radians() {
        let cfg =
            parse("[frame]\nbase_bearing_deg = 90\nbase_offset_ned_m = [1.0, 2.0, 0.5]\n").unwrap();
        assert!((cfg.pipeline.frame.psi_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert_eq!(cfg.pipeline.frame.offset_ned_m, Vector3::new(1.0, 2.0, 0.5));
    }

    #[test]
    fn missing_file_names_it() {
        let e = Config::load(Path::new("/nonexistent/tetherloc.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("/nonexistent/tetherloc.toml: "), "{e}");
    }
}
