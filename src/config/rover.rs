//! The `[rover]` section: the base stands on a rover whose own autopilot reports its
//! attitude over MAVLink (ATTITUDE from another system id than PX4's), so the base angles
//! are levelled per sample by the rover's measured roll and pitch instead of the static
//! `[frame] base_roll_deg`, `base_pitch_deg`. Absent (`system_id = 0`): the static value.

use crate::config::daemon::RawMavlink;
use crate::config::validate::{ConfigError, Validator};
use crate::estimator::assembly::{BaseAttitudeAge, StaleBaseAttitude};
use serde::Deserialize;

/// `[rover]` as written.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RawRover {
    /// The rover's MAVLink system id; 0 = no rover attitude (the static one is used).
    pub system_id: u8,
    /// The component whose ATTITUDE is the rover's (normally its autopilot, 1); 0 = any
    /// component of the rover's system.
    pub component_id: u8,
    /// Oldest rover attitude paired with a sample (ms).
    pub max_age_ms: f64,
    /// Beyond it: `"static"` (use `[frame] base_roll_deg`/`base_pitch_deg`, counted
    /// `stale_base_attitude`) or `"refuse"` (no estimate, counted the same).
    pub on_stale: String,
    /// Where the base sensor's zero azimuth points on the rover: degrees counter-clockwise
    /// (seen from above) from the rover's forward axis.
    pub sensor_yaw_deg: f64,
}

impl Default for RawRover {
    fn default() -> Self {
        Self {
            system_id: 0,
            component_id: 1,
            max_age_ms: 200.0,
            on_stale: "static".into(),
            sensor_yaw_deg: 0.0,
        }
    }
}

/// Validated `[rover]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoverConfig {
    /// The rover's system id (never PX4's, never ours).
    pub system_id: u8,
    /// Its component, `None` = any.
    pub component_id: Option<u8>,
    /// Pairing age and what happens beyond it.
    pub age: BaseAttitudeAge,
    /// The base sensor's zero azimuth on the rover, counter-clockwise from its forward
    /// axis (rad).
    pub sensor_yaw_rad: f64,
}

impl RawRover {
    /// Validates against `[mavlink]` (the rover must be another system than the drone's);
    /// `None` when no rover is configured.
    pub fn validate(
        &self,
        mavlink: &RawMavlink,
        v: &Validator,
    ) -> Result<Option<RoverConfig>, ConfigError> {
        let max_age_ms = v.range("rover.max_age_ms", self.max_age_ms, 1.0, 5000.0)?;
        let on_stale = match self.on_stale.as_str() {
            "static" => StaleBaseAttitude::Static,
            "refuse" => StaleBaseAttitude::Refuse,
            other => {
                return Err(v.invalid(
                    "rover.on_stale",
                    format!("must be \"static\" or \"refuse\", got {other:?}"),
                ))
            }
        };
        let sensor_yaw_deg = v.range("rover.sensor_yaw_deg", self.sensor_yaw_deg, -180.0, 180.0)?;
        if self.system_id == 0 {
            return Ok(None);
        }
        for (what, id) in [
            (
                "mavlink.target_system (PX4's ATTITUDE is the drone's, not the base's)",
                mavlink.target_system,
            ),
            (
                "mavlink.system_id (the drone's own system)",
                mavlink.system_id,
            ),
        ] {
            if self.system_id == id {
                return Err(v.invalid(
                    "rover.system_id",
                    format!("must differ from {what}, got {id}"),
                ));
            }
        }
        Ok(Some(RoverConfig {
            system_id: self.system_id,
            component_id: (self.component_id != 0).then_some(self.component_id),
            age: BaseAttitudeAge {
                max_age_s: max_age_ms / 1e3,
                on_stale,
            },
            sensor_yaw_rad: sensor_yaw_deg.to_radians(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use crate::config::Config;
    use crate::estimator::assembly::StaleBaseAttitude;
    use std::path::Path;

    fn parse(text: &str) -> Result<Config, String> {
        Config::parse(text, Path::new("r.toml")).map_err(|e| e.to_string())
    }

    #[test]
    fn no_rover_by_default_and_a_rover_is_read() {
        assert_eq!(parse("").unwrap().rover, None);
        let r = parse("[rover]\nsystem_id = 2\ncomponent_id = 0\nmax_age_ms = 150\non_stale = \"refuse\"\nsensor_yaw_deg = 90\n")
            .unwrap()
            .rover
            .unwrap();
        assert_eq!((r.system_id, r.component_id), (2, None));
        assert_eq!(r.age.max_age_s, 0.15);
        assert_eq!(r.age.on_stale, StaleBaseAttitude::Refuse);
        assert!((r.sensor_yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        let r = parse("[rover]\nsystem_id = 2\n").unwrap().rover.unwrap();
        assert_eq!(
            (r.component_id, r.age.on_stale),
            (Some(1), StaleBaseAttitude::Static)
        );
    }

    #[test]
    fn the_drones_own_system_is_refused_as_the_rover() {
        let e = parse("[rover]\nsystem_id = 1\n").unwrap_err();
        assert!(
            e.contains("rover.system_id") && e.contains("mavlink.target_system"),
            "{e}"
        );
        let e = parse("[mavlink]\ntarget_system = 3\nsystem_id = 5\n[rover]\nsystem_id = 5\n")
            .unwrap_err();
        assert!(e.contains("mavlink.system_id"), "{e}");
        let e = parse("[rover]\nsystem_id = 2\non_stale = \"guess\"\n").unwrap_err();
        assert!(e.contains("rover.on_stale") && e.contains("guess"), "{e}");
        let e = parse("[rover]\nsystem_id = 2\nmax_age_ms = 0\n").unwrap_err();
        assert!(e.contains("rover.max_age_ms"), "{e}");
    }
}
