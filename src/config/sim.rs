//! The `[sim]` configuration section: [`RawSim`] mirrors `config.toml` (every key
//! optional, `deny_unknown_fields`), [`RawSim::validate`] turns it into a [`SimConfig`] or
//! an error naming the key. Defaults are [`SimConfig::default`].

use crate::config::validate::{ConfigError, Validator};
use crate::sim::base::BaseMotion;
use crate::sim::drone::DroneParams;
use crate::sim::sensors::SensorParams;
use crate::sim::tether::TetherParams;
use crate::sim::winch::{TensionControllerParams, WinchParams};
use crate::sim::SimConfig;
use serde::Deserialize;

/// `[sim]`: rates and flight protocol.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RawSim {
    /// Log row rate (Hz).
    pub sample_rate_hz: f64,
    /// Winch controller rate (Hz).
    pub control_rate_hz: f64,
    /// Landing pad position of the attachment point (m, base frame).
    pub pad_m: [f64; 3],
    /// Take-off / descent speed (m/s).
    pub vertical_speed_mps: f64,
    /// Logged time on the pad before take-off (s).
    pub pad_time_s: f64,
    /// Unlogged settling time (s).
    pub preroll_s: f64,
    /// Slow yaw oscillation amplitude (deg).
    pub yaw_amplitude_deg: f64,
    /// Slow yaw oscillation period (s).
    pub yaw_period_s: f64,
    /// Constant wind (m/s, base frame).
    pub wind_mps: [f64; 3],
    /// Altitude periods per lap of the sine trajectory.
    pub sine_periods_per_lap: f64,
    /// `[sim.tether]`
    pub tether: RawTether,
    /// `[sim.winch]`
    pub winch: RawWinch,
    /// `[sim.drone]`
    pub drone: RawDrone,
    /// `[sim.sensors]`
    pub sensors: RawSensorErrors,
    /// `[sim.base]`
    pub base: RawBase,
}

/// `[sim.base]`: the base's own tilt and slow rocking (a rover on a slope, `sim::base`).
/// With any of the angles non-zero the log carries the rover's measured roll and pitch.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RawBase {
    /// Mean roll of the rover, the slope it stands on (deg).
    pub roll_deg: f64,
    /// Mean pitch of the rover (deg).
    pub pitch_deg: f64,
    /// Roll rocking amplitude (deg).
    pub roll_amplitude_deg: f64,
    /// Roll rocking frequency (Hz).
    pub roll_frequency_hz: f64,
    /// Pitch rocking amplitude (deg).
    pub pitch_amplitude_deg: f64,
    /// Pitch rocking frequency (Hz).
    pub pitch_frequency_hz: f64,
    /// Height of the tether exit above the axis the rover turns about (m).
    pub exit_height_m: f64,
}

/// `[sim.tether]`: the cable.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RawTether {
    /// Number of lumped-mass segments (≥ 20).
    pub segments: usize,
    /// Mass per length (kg/m).
    pub linear_density_kg_m: f64,
    /// Axial stiffness EA (N).
    pub axial_stiffness_n: f64,
    /// Damping ratio of the highest axial segment mode.
    pub axial_damping_ratio: f64,
    /// Bending stiffness EI (N·m²), 0 = off.
    pub bending_stiffness_nm2: f64,
    /// Diameter (m).
    pub diameter_m: f64,
    /// Cross-flow drag coefficient, 0 = drag off.
    pub drag_coefficient: f64,
    /// Air density (kg/m³).
    pub air_density_kg_m3: f64,
}

/// `[sim.winch]`: tension controller and winch.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RawWinch {
    /// Tension setpoint (N).
    pub setpoint_n: f64,
    /// Quadratic proportional gain (rad/s per N²).
    pub kp_rad_s_per_n2: f64,
    /// Derivative gain (rad/s per N/s).
    pub kd_rad_per_n: f64,
    /// Tension low-pass cut-off (Hz).
    pub lowpass_hz: f64,
    /// Motor speed bound (rad/s).
    pub max_speed_rad_s: f64,
    /// Motor acceleration bound (rad/s²).
    pub max_accel_rad_s2: f64,
    /// Drum radius (m).
    pub drum_radius_m: f64,
    /// Tension sensor spring arm stiffness in path length (N/m).
    pub arm_stiffness_n_m: f64,
    /// Tension sensor arm travel (m of path length).
    pub arm_travel_m: f64,
    /// Effective friction coefficient of the exit rollers (capstan), 0 = off.
    pub exit_friction_coefficient: f64,
}

/// `[sim.drone]`: the vehicle.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RawDrone {
    /// Mass (kg).
    pub mass_kg: f64,
    /// Thrust response time constant (s).
    pub thrust_lag_s: f64,
    /// Tilt limit (deg).
    pub max_tilt_deg: f64,
    /// RMS of the position error the controller acts on (m): horizontal per axis,
    /// vertical; 0 = none.
    pub wander_m: [f64; 2],
    /// Correlation time of that error (s).
    pub wander_time_constant_s: f64,
}

/// `[sim.sensors]`: error sources, each with a switch.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RawSensorErrors {
    /// White noise on/off.
    pub noise: bool,
    /// σ base azimuth (rad).
    pub sigma_alpha_o_rad: f64,
    /// σ base elevation (rad).
    pub sigma_beta_o_rad: f64,
    /// σ of each drone gimbal angle (rad).
    pub sigma_gimbal_rad: f64,
    /// σ length (m).
    pub sigma_length_m: f64,
    /// σ tension (N).
    pub sigma_tension_n: f64,
    /// σ of the rover's own roll and pitch, logged with a moving base (deg).
    pub sigma_base_attitude_deg: f64,
    /// Quantisation on/off.
    pub quantisation: bool,
    /// Angle LSB (rad).
    pub angle_lsb_rad: f64,
    /// Length LSB (m).
    pub length_lsb_m: f64,
    /// Tension LSB (N).
    pub tension_lsb_n: f64,
    /// Gimbal stick-slip friction on/off.
    pub friction: bool,
    /// Static friction per axis (N).
    pub static_friction_n: f64,
    /// Kinetic / static friction ratio.
    pub kinetic_friction_ratio: f64,
    /// Systematic errors on/off.
    pub calibration_errors: bool,
    /// Base platform tilt (deg).
    pub base_tilt_deg: f64,
    /// Azimuth of the tilt (deg).
    pub base_tilt_azimuth_deg: f64,
    /// Potentiometer non-linearity amplitudes, harmonics 1 and 2 (rad).
    pub nonlinearity_rad: [f64; 2],
    /// Scale errors of alpha_o, beta_o, gimbal a, gimbal b (fraction).
    pub angle_scale_errors: [f64; 4],
    /// Drone gimbal mounting misalignment roll, pitch, yaw (deg).
    pub gimbal_misalignment_deg: [f64; 3],
    /// Length encoder scale error (fraction).
    pub length_scale_error: f64,
    /// Tension scale error (fraction).
    pub tension_scale_error: f64,
    /// Tension offset (N).
    pub tension_offset_n: f64,
    /// Attitude estimate error on/off.
    pub attitude_error: bool,
    /// σ roll/pitch estimate error (deg).
    pub sigma_attitude_tilt_deg: f64,
    /// σ yaw estimate error (deg).
    pub sigma_attitude_yaw_deg: f64,
    /// Correlation time of the attitude error (s).
    pub attitude_error_tau_s: f64,
    /// Attitude time skew against the gimbal sample on/off.
    pub attitude_delay: bool,
    /// Age of the logged attitude at the gimbal sample (ms).
    pub attitude_delay_ms: f64,
}

impl Default for RawSim {
    fn default() -> Self {
        let c = SimConfig::default();
        Self {
            sample_rate_hz: c.sample_rate_hz,
            control_rate_hz: c.control_rate_hz,
            pad_m: c.pad_m,
            vertical_speed_mps: c.vertical_speed_mps,
            pad_time_s: c.pad_time_s,
            preroll_s: c.preroll_s,
            yaw_amplitude_deg: c.yaw_amplitude_rad.to_degrees(),
            yaw_period_s: c.yaw_period_s,
            wind_mps: c.wind_mps,
            sine_periods_per_lap: c.sine_periods_per_lap,
            tether: RawTether::default(),
            winch: RawWinch::default(),
            drone: RawDrone::default(),
            sensors: RawSensorErrors::default(),
            base: RawBase::default(),
        }
    }
}

impl Default for RawTether {
    fn default() -> Self {
        let t = TetherParams::default();
        Self {
            segments: SimConfig::default().segments,
            linear_density_kg_m: t.linear_density_kg_m,
            axial_stiffness_n: t.axial_stiffness_n,
            axial_damping_ratio: t.axial_damping_ratio,
            bending_stiffness_nm2: t.bending_stiffness_nm2,
            diameter_m: t.diameter_m,
            drag_coefficient: t.drag_coefficient_normal,
            air_density_kg_m3: t.air_density_kg_m3,
        }
    }
}

impl Default for RawWinch {
    fn default() -> Self {
        let c = TensionControllerParams::default();
        let w = WinchParams::default();
        Self {
            setpoint_n: c.setpoint_n,
            kp_rad_s_per_n2: c.kp_rad_s_per_n2,
            kd_rad_per_n: c.kd_rad_per_n,
            lowpass_hz: c.lowpass_hz,
            max_speed_rad_s: c.max_speed_rad_s,
            max_accel_rad_s2: w.max_accel_rad_s2,
            drum_radius_m: w.drum_radius_m,
            arm_stiffness_n_m: w.arm_stiffness_n_m,
            arm_travel_m: w.arm_travel_m,
            exit_friction_coefficient: w.exit_friction_coefficient,
        }
    }
}

impl Default for RawDrone {
    fn default() -> Self {
        let d = DroneParams::default();
        Self {
            mass_kg: d.mass_kg,
            thrust_lag_s: d.thrust_lag_s,
            max_tilt_deg: d.max_tilt_rad.to_degrees(),
            wander_m: d.wander_m,
            wander_time_constant_s: d.wander_time_constant_s,
        }
    }
}

impl Default for RawSensorErrors {
    fn default() -> Self {
        let s = SensorParams::default();
        let deg = |x: f64| x.to_degrees();
        Self {
            noise: s.noise,
            sigma_alpha_o_rad: s.sigma_alpha_o_rad,
            sigma_beta_o_rad: s.sigma_beta_o_rad,
            sigma_gimbal_rad: s.sigma_gimbal_rad,
            sigma_length_m: s.sigma_length_m,
            sigma_tension_n: s.sigma_tension_n,
            sigma_base_attitude_deg: deg(s.sigma_base_attitude_rad),
            quantisation: s.quantisation,
            angle_lsb_rad: s.angle_lsb_rad,
            length_lsb_m: s.length_lsb_m,
            tension_lsb_n: s.tension_lsb_n,
            friction: s.friction,
            static_friction_n: s.static_friction_n,
            kinetic_friction_ratio: s.kinetic_friction_ratio,
            calibration_errors: s.calibration_errors,
            base_tilt_deg: deg(s.base_tilt_rad),
            base_tilt_azimuth_deg: deg(s.base_tilt_azimuth_rad),
            nonlinearity_rad: s.nonlinearity_rad,
            angle_scale_errors: s.angle_scale_errors,
            gimbal_misalignment_deg: s.gimbal_misalignment_rad.map(deg),
            length_scale_error: s.length_scale_error,
            tension_scale_error: s.tension_scale_error,
            tension_offset_n: s.tension_offset_n,
            attitude_error: s.attitude_error,
            sigma_attitude_tilt_deg: deg(s.sigma_attitude_tilt_rad),
            sigma_attitude_yaw_deg: deg(s.sigma_attitude_yaw_rad),
            attitude_error_tau_s: s.attitude_error_tau_s,
            attitude_delay: s.attitude_delay,
            attitude_delay_ms: s.attitude_delay_s * 1e3,
        }
    }
}

impl RawSim {
    /// Validates into a [`SimConfig`].
    pub fn validate(&self, v: &Validator) -> Result<SimConfig, ConfigError> {
        let v = v.section("sim");
        let t = &self.tether;
        if t.segments < 20 || t.segments > 400 {
            return Err(v.invalid(
                "tether.segments",
                format!("must be within [20, 400], got {}", t.segments),
            ));
        }
        let w = &self.winch;
        let d = &self.drone;
        let s = &self.sensors;
        let rad = |x: f64| x.to_radians();
        for (i, x) in self.pad_m.iter().enumerate() {
            v.range(&format!("pad_m[{i}]"), *x, -100.0, 100.0)?;
        }
        if self.pad_m[2] <= 0.05 {
            return Err(v.invalid(
                "pad_m[2]",
                format!(
                    "the pad must be above the base exit (> 0.05 m), got {}",
                    self.pad_m[2]
                ),
            ));
        }
        for (i, x) in self.wind_mps.iter().enumerate() {
            v.range(&format!("wind_mps[{i}]"), *x, -30.0, 30.0)?;
        }
        for (i, x) in s.nonlinearity_rad.iter().enumerate() {
            v.range(&format!("sensors.nonlinearity_rad[{i}]"), *x, 0.0, 0.2)?;
        }
        for (i, x) in s.angle_scale_errors.iter().enumerate() {
            v.range(&format!("sensors.angle_scale_errors[{i}]"), *x, -0.2, 0.2)?;
        }
        for (i, x) in s.gimbal_misalignment_deg.iter().enumerate() {
            v.range(
                &format!("sensors.gimbal_misalignment_deg[{i}]"),
                *x,
                -20.0,
                20.0,
            )?;
        }
        Ok(SimConfig {
            sample_rate_hz: v.positive_max("sample_rate_hz", self.sample_rate_hz, 1000.0)?,
            control_rate_hz: v.positive_max("control_rate_hz", self.control_rate_hz, 10_000.0)?,
            segments: t.segments,
            tether: TetherParams {
                linear_density_kg_m: v.positive_max(
                    "tether.linear_density_kg_m",
                    t.linear_density_kg_m,
                    10.0,
                )?,
                axial_stiffness_n: v.positive_max(
                    "tether.axial_stiffness_n",
                    t.axial_stiffness_n,
                    1e7,
                )?,
                axial_damping_ratio: v.range(
                    "tether.axial_damping_ratio",
                    t.axial_damping_ratio,
                    0.0,
                    5.0,
                )?,
                bending_stiffness_nm2: v.range(
                    "tether.bending_stiffness_nm2",
                    t.bending_stiffness_nm2,
                    0.0,
                    1.0,
                )?,
                diameter_m: v.positive_max("tether.diameter_m", t.diameter_m, 0.1)?,
                drag_coefficient_normal: v.range(
                    "tether.drag_coefficient",
                    t.drag_coefficient,
                    0.0,
                    5.0,
                )?,
                air_density_kg_m3: v.range(
                    "tether.air_density_kg_m3",
                    t.air_density_kg_m3,
                    0.0,
                    10.0,
                )?,
                ..TetherParams::default()
            },
            controller: TensionControllerParams {
                setpoint_n: v.positive_max("winch.setpoint_n", w.setpoint_n, 100.0)?,
                kp_rad_s_per_n2: v.range("winch.kp_rad_s_per_n2", w.kp_rad_s_per_n2, 0.0, 1e4)?,
                kd_rad_per_n: v.range("winch.kd_rad_per_n", w.kd_rad_per_n, 0.0, 1e3)?,
                lowpass_hz: v.positive_max("winch.lowpass_hz", w.lowpass_hz, 1e3)?,
                max_speed_rad_s: v.positive_max("winch.max_speed_rad_s", w.max_speed_rad_s, 1e3)?,
            },
            winch: WinchParams {
                drum_radius_m: v.positive_max("winch.drum_radius_m", w.drum_radius_m, 1.0)?,
                max_accel_rad_s2: v.positive_max(
                    "winch.max_accel_rad_s2",
                    w.max_accel_rad_s2,
                    1e5,
                )?,
                arm_stiffness_n_m: v.positive_max(
                    "winch.arm_stiffness_n_m",
                    w.arm_stiffness_n_m,
                    1e5,
                )?,
                arm_travel_m: v.positive_max("winch.arm_travel_m", w.arm_travel_m, 10.0)?,
                exit_friction_coefficient: v.range(
                    "winch.exit_friction_coefficient",
                    w.exit_friction_coefficient,
                    0.0,
                    1.0,
                )?,
                ..WinchParams::default()
            },
            drone: DroneParams {
                mass_kg: v.positive_max("drone.mass_kg", d.mass_kg, 100.0)?,
                thrust_lag_s: v.positive_max("drone.thrust_lag_s", d.thrust_lag_s, 2.0)?,
                max_tilt_rad: rad(v.positive_max("drone.max_tilt_deg", d.max_tilt_deg, 80.0)?),
                wander_m: [
                    v.range("drone.wander_m[0]", d.wander_m[0], 0.0, 0.5)?,
                    v.range("drone.wander_m[1]", d.wander_m[1], 0.0, 0.5)?,
                ],
                wander_time_constant_s: v.positive_max(
                    "drone.wander_time_constant_s",
                    d.wander_time_constant_s,
                    60.0,
                )?,
                ..DroneParams::default()
            },
            sensors: SensorParams {
                noise: s.noise,
                sigma_alpha_o_rad: v.range(
                    "sensors.sigma_alpha_o_rad",
                    s.sigma_alpha_o_rad,
                    0.0,
                    1.0,
                )?,
                sigma_beta_o_rad: v.range(
                    "sensors.sigma_beta_o_rad",
                    s.sigma_beta_o_rad,
                    0.0,
                    1.0,
                )?,
                sigma_gimbal_rad: v.range(
                    "sensors.sigma_gimbal_rad",
                    s.sigma_gimbal_rad,
                    0.0,
                    1.0,
                )?,
                sigma_length_m: v.range("sensors.sigma_length_m", s.sigma_length_m, 0.0, 1.0)?,
                sigma_tension_n: v.range(
                    "sensors.sigma_tension_n",
                    s.sigma_tension_n,
                    0.0,
                    10.0,
                )?,
                sigma_base_attitude_rad: rad(v.range(
                    "sensors.sigma_base_attitude_deg",
                    s.sigma_base_attitude_deg,
                    0.0,
                    10.0,
                )?),
                quantisation: s.quantisation,
                angle_lsb_rad: v.range("sensors.angle_lsb_rad", s.angle_lsb_rad, 0.0, 0.1)?,
                length_lsb_m: v.range("sensors.length_lsb_m", s.length_lsb_m, 0.0, 0.1)?,
                tension_lsb_n: v.range("sensors.tension_lsb_n", s.tension_lsb_n, 0.0, 1.0)?,
                friction: s.friction,
                static_friction_n: v.range(
                    "sensors.static_friction_n",
                    s.static_friction_n,
                    0.0,
                    10.0,
                )?,
                kinetic_friction_ratio: v.range(
                    "sensors.kinetic_friction_ratio",
                    s.kinetic_friction_ratio,
                    0.0,
                    1.0,
                )?,
                calibration_errors: s.calibration_errors,
                base_tilt_rad: rad(v.range(
                    "sensors.base_tilt_deg",
                    s.base_tilt_deg,
                    -20.0,
                    20.0,
                )?),
                base_tilt_azimuth_rad: rad(v.range(
                    "sensors.base_tilt_azimuth_deg",
                    s.base_tilt_azimuth_deg,
                    -360.0,
                    360.0,
                )?),
                nonlinearity_rad: s.nonlinearity_rad,
                angle_scale_errors: s.angle_scale_errors,
                gimbal_misalignment_rad: s.gimbal_misalignment_deg.map(rad),
                length_scale_error: v.range(
                    "sensors.length_scale_error",
                    s.length_scale_error,
                    -0.2,
                    0.2,
                )?,
                tension_scale_error: v.range(
                    "sensors.tension_scale_error",
                    s.tension_scale_error,
                    -0.5,
                    0.5,
                )?,
                tension_offset_n: v.range(
                    "sensors.tension_offset_n",
                    s.tension_offset_n,
                    -5.0,
                    5.0,
                )?,
                attitude_error: s.attitude_error,
                sigma_attitude_tilt_rad: rad(v.range(
                    "sensors.sigma_attitude_tilt_deg",
                    s.sigma_attitude_tilt_deg,
                    0.0,
                    20.0,
                )?),
                sigma_attitude_yaw_rad: rad(v.range(
                    "sensors.sigma_attitude_yaw_deg",
                    s.sigma_attitude_yaw_deg,
                    0.0,
                    90.0,
                )?),
                attitude_error_tau_s: v.positive_max(
                    "sensors.attitude_error_tau_s",
                    s.attitude_error_tau_s,
                    1e4,
                )?,
                attitude_delay: s.attitude_delay,
                attitude_delay_s: v.range(
                    "sensors.attitude_delay_ms",
                    s.attitude_delay_ms,
                    0.0,
                    1000.0,
                )? * 1e-3,
            },
            pad_m: self.pad_m,
            vertical_speed_mps: v.positive_max(
                "vertical_speed_mps",
                self.vertical_speed_mps,
                5.0,
            )?,
            pad_time_s: v.range("pad_time_s", self.pad_time_s, 0.0, 600.0)?,
            preroll_s: v.range("preroll_s", self.preroll_s, 0.0, 600.0)?,
            yaw_amplitude_rad: rad(v.range(
                "yaw_amplitude_deg",
                self.yaw_amplitude_deg,
                0.0,
                180.0,
            )?),
            yaw_period_s: v.positive_max("yaw_period_s", self.yaw_period_s, 1e5)?,
            wind_mps: self.wind_mps,
            sine_periods_per_lap: v.positive_max(
                "sine_periods_per_lap",
                self.sine_periods_per_lap,
                100.0,
            )?,
            base: self.base.validate(&v)?,
        })
    }
}

impl RawBase {
    /// Validates `[sim.base]` (keys named `sim.base.*` by the caller's section).
    fn validate(&self, v: &Validator) -> Result<BaseMotion, ConfigError> {
        let rad = |x: f64| x.to_radians();
        let b = BaseMotion {
            roll_rad: rad(v.range("base.roll_deg", self.roll_deg, -30.0, 30.0)?),
            pitch_rad: rad(v.range("base.pitch_deg", self.pitch_deg, -30.0, 30.0)?),
            roll_amplitude_rad: rad(v.range(
                "base.roll_amplitude_deg",
                self.roll_amplitude_deg,
                0.0,
                20.0,
            )?),
            roll_frequency_hz: v.range(
                "base.roll_frequency_hz",
                self.roll_frequency_hz,
                0.0,
                5.0,
            )?,
            pitch_amplitude_rad: rad(v.range(
                "base.pitch_amplitude_deg",
                self.pitch_amplitude_deg,
                0.0,
                20.0,
            )?),
            pitch_frequency_hz: v.range(
                "base.pitch_frequency_hz",
                self.pitch_frequency_hz,
                0.0,
                5.0,
            )?,
            exit_height_m: v.range("base.exit_height_m", self.exit_height_m, 0.0, 5.0)?,
        };
        for (key, mean, amp) in [
            (
                "base.roll_amplitude_deg",
                self.roll_deg,
                self.roll_amplitude_deg,
            ),
            (
                "base.pitch_amplitude_deg",
                self.pitch_deg,
                self.pitch_amplitude_deg,
            ),
        ] {
            if mean.abs() + amp > 30.0 {
                return Err(v.invalid(
                    key,
                    format!("the mean and the amplitude together must stay within 30°, got {mean} ± {amp}"),
                ));
            }
        }
        Ok(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v() -> Validator<'static> {
        Validator::new(std::path::Path::new("t.toml"))
    }

    #[test]
    fn defaults_validate_to_the_default_config() {
        let c = RawSim::default().validate(&v()).unwrap();
        let d = SimConfig::default();
        assert_eq!(c.segments, d.segments);
        assert_eq!(c.controller, d.controller);
        assert_eq!(c.tether, d.tether);
        assert_eq!(c.drone, d.drone);
        assert_eq!(c.winch, d.winch);
        // Degree round trips are exact to rounding.
        assert!((c.sensors.base_tilt_rad - d.sensors.base_tilt_rad).abs() < 1e-15);
        assert!((c.yaw_amplitude_rad - d.yaw_amplitude_rad).abs() < 1e-15);
    }

    #[test]
    fn shipped_config_section_equals_the_defaults() {
        let table: toml::Table = toml::from_str(include_str!("../../config.toml")).unwrap();
        let raw: RawSim = table["sim"].clone().try_into().unwrap();
        let c = raw.validate(&v()).unwrap();
        let d = SimConfig::default();
        assert_eq!(c.tether, d.tether);
        assert_eq!(c.controller, d.controller);
        assert_eq!(c.winch, d.winch);
        assert_eq!(c.segments, d.segments);
        assert_eq!(c.drone, d.drone);
        let (a, b) = (c.sensors, d.sensors);
        assert_eq!(
            (a.noise, a.quantisation, a.friction),
            (b.noise, b.quantisation, b.friction)
        );
        assert_eq!(a.angle_lsb_rad, b.angle_lsb_rad);
        assert_eq!(a.length_lsb_m, b.length_lsb_m);
        assert!((a.base_tilt_rad - b.base_tilt_rad).abs() < 1e-15);
        assert!((a.sigma_attitude_yaw_rad - b.sigma_attitude_yaw_rad).abs() < 1e-15);
        assert!((c.yaw_amplitude_rad - d.yaw_amplitude_rad).abs() < 1e-12);
        assert_eq!(c.pad_m, d.pad_m);
    }

    #[test]
    fn base_section_in_degrees_and_bounded() {
        let table: toml::Table = toml::from_str(
            "[base]\nroll_deg = 2.0\npitch_amplitude_deg = 3.0\npitch_frequency_hz = 0.1\nexit_height_m = 0.4\n",
        )
        .unwrap();
        let raw: RawSim = toml::Value::Table(table).try_into().unwrap();
        let b = raw.validate(&v()).unwrap().base;
        assert!((b.roll_rad - 2f64.to_radians()).abs() < 1e-15);
        assert!((b.pitch_amplitude_rad - 3f64.to_radians()).abs() < 1e-15);
        assert_eq!((b.pitch_frequency_hz, b.exit_height_m), (0.1, 0.4));
        assert!(b.is_moving());
        assert!(!RawSim::default().validate(&v()).unwrap().base.is_moving());
        let mut r = RawSim::default();
        r.base.roll_deg = 25.0;
        r.base.roll_amplitude_deg = 10.0;
        let e = r.validate(&v()).unwrap_err().to_string();
        assert!(e.contains("sim.base.roll_amplitude_deg"), "{e}");
        let mut r = RawSim::default();
        r.base.exit_height_m = -1.0;
        let e = r.validate(&v()).unwrap_err().to_string();
        assert!(e.contains("sim.base.exit_height_m"), "{e}");
    }

    #[test]
    fn bad_values_name_the_key() {
        let mut r = RawSim::default();
        r.tether.segments = 10;
        assert!(matches!(r.validate(&v()).unwrap_err(),
            ConfigError::Invalid { key, .. } if key == "sim.tether.segments"));
        let mut r = RawSim::default();
        r.winch.lowpass_hz = 0.0;
        let e = r.validate(&v()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "t.toml: key `sim.winch.lowpass_hz`: must be > 0 and <= 1000, got 0"
        );
        let mut r = RawSim::default();
        r.drone.wander_m = [0.04, 0.9];
        assert!(matches!(r.validate(&v()).unwrap_err(),
            ConfigError::Invalid { key, .. } if key == "sim.drone.wander_m[1]"));
        let mut r = RawSim::default();
        r.drone.wander_m = [0.04, 0.02];
        r.drone.wander_time_constant_s = 2.0;
        let d = r.validate(&v()).unwrap().drone;
        assert_eq!((d.wander_m, d.wander_time_constant_s), ([0.04, 0.02], 2.0));
    }
}
