//! `[mocap]`: where motion-capture ground truth comes from and how its frame sits on the
//! base's. The frame keys (`attach_body_m`, `base_origin_m`, `base_yaw_deg`) are the one
//! [`MocapFrame`] both routes use: `tetherloc merge-gt` (offline, its command-line flags
//! override them) and the daemon's live path (`source = "att_pos_mocap"` or
//! `"odometry"`, docs/mocap.md). Validated against `[mavlink]`: the mocap sender is never
//! the autopilot nor us, so PX4's own ODOMETRY is never taken for the truth.

use crate::config::daemon::{check_address, LinkAddress, MavlinkConfig};
use crate::config::validate::{ConfigError, Validator};
use crate::sensors::mocap::MocapFrame;
use nalgebra::Vector3;
use serde::Deserialize;

/// Largest component of `attach_body_m` (m): a point on the drone.
pub const MAX_ATTACH_M: f64 = 10.0;
/// Largest component of `base_origin_m` (m): a mocap volume is a room or a hall.
pub const MAX_MOCAP_ORIGIN_M: f64 = 1_000.0;
/// The shipped `max_age_ms`, merge-gt's `--max-gap` default too (a tracking dropout).
pub const DEFAULT_MAX_AGE_MS: f64 = 50.0;
/// MAVLink component id of an autopilot (MAV_COMP_ID_AUTOPILOT1): PX4's own ODOMETRY
/// comes from it.
pub const AUTOPILOT_COMPONENT: u8 = 1;

/// `[mocap]` as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawMocap {
    /// `off`, `att_pos_mocap` or `odometry`: the MAVLink message the mocap bridge sends.
    pub source: String,
    /// The bridge's MAVLink system id; 0 = `[mavlink] target_system` (the vehicle's).
    pub system_id: u8,
    /// The bridge's component id (1..=255, required with a source; not the autopilot's).
    pub component_id: u8,
    /// A MAVLink address of its own to listen on (`udpin:IP:PORT`, …); "" = the
    /// `[mavlink]` link.
    pub address: String,
    /// The longest time between a sample and the mocap pose written as its truth (ms).
    pub max_age_ms: f64,
    /// The tether attachment point in the tracked body's frame (m).
    pub attach_body_m: [f64; 3],
    /// The base frame's origin (the tether exit) in the z-up mocap frame (m).
    pub base_origin_m: [f64; 3],
    /// The base frame's x axis, counter-clockwise from the mocap x axis seen from above (°).
    pub base_yaw_deg: f64,
}

impl Default for RawMocap {
    fn default() -> Self {
        Self {
            source: "off".into(),
            system_id: 0,
            component_id: 0,
            address: String::new(),
            max_age_ms: DEFAULT_MAX_AGE_MS,
            attach_body_m: [0.0; 3],
            base_origin_m: [0.0; 3],
            base_yaw_deg: 0.0,
        }
    }
}

/// Which MAVLink message carries the live mocap pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MocapMessage {
    /// ATT_POS_MOCAP (#138): position NED, attitude body FRD → NED.
    AttPosMocap,
    /// ODOMETRY (#331): the pose in its `frame_id`, the attitude from `child_frame_id`.
    Odometry,
}

impl MocapMessage {
    /// Its `[mocap] source` name.
    pub fn as_str(&self) -> &'static str {
        match self {
            MocapMessage::AttPosMocap => "att_pos_mocap",
            MocapMessage::Odometry => "odometry",
        }
    }
}

/// The live mocap source, when `[mocap] source` is not `off`.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveMocap {
    /// The message taken.
    pub message: MocapMessage,
    /// The only `(system, component)` it is taken from.
    pub sender: (u8, u8),
    /// Its own address (as written, and parsed), or `None` = the `[mavlink]` link.
    pub address: Option<(String, LinkAddress)>,
    /// `max_age_ms` (s).
    pub max_age_s: f64,
}

/// Validated `[mocap]`.
#[derive(Debug, Clone, PartialEq)]
pub struct MocapConfig {
    /// The mocap frame against the base and the body (both routes).
    pub frame: MocapFrame,
    /// The live source, `None` when `source = "off"`.
    pub live: Option<LiveMocap>,
    /// `max_age_ms` (s), also without a live source: merge-gt's `--max-gap` default.
    pub max_age_s: f64,
}

impl Default for MocapConfig {
    fn default() -> Self {
        Self {
            frame: MocapFrame {
                base_origin_m: Vector3::zeros(),
                base_yaw_rad: 0.0,
                attach_body_m: Vector3::zeros(),
            },
            live: None,
            max_age_s: DEFAULT_MAX_AGE_MS / 1e3,
        }
    }
}

impl MocapConfig {
    /// Validates `[mocap]` against the validated `[mavlink]`.
    pub fn from_raw(
        r: &RawMocap,
        mavlink: &MavlinkConfig,
        v: &Validator,
    ) -> Result<Self, ConfigError> {
        let vec3 = |key: &str, x: [f64; 3], max: f64| -> Result<Vector3<f64>, ConfigError> {
            for (i, c) in x.iter().enumerate() {
                v.range(&format!("mocap.{key}[{i}]"), *c, -max, max)?;
            }
            Ok(Vector3::from(x))
        };
        let frame = MocapFrame {
            base_origin_m: vec3("base_origin_m", r.base_origin_m, MAX_MOCAP_ORIGIN_M)?,
            base_yaw_rad: v
                .range("mocap.base_yaw_deg", r.base_yaw_deg, -360.0, 360.0)?
                .to_radians(),
            attach_body_m: vec3("attach_body_m", r.attach_body_m, MAX_ATTACH_M)?,
        };
        let max_age_s = v.range("mocap.max_age_ms", r.max_age_ms, 1.0, 1000.0)? / 1e3;
        let message = match r.source.as_str() {
            "off" => None,
            "att_pos_mocap" => Some(MocapMessage::AttPosMocap),
            "odometry" => Some(MocapMessage::Odometry),
            other => {
                return Err(v.invalid(
                    "mocap.source",
                    format!("must be \"off\", \"att_pos_mocap\" or \"odometry\", got {other:?}"),
                ))
            }
        };
        let Some(message) = message else {
            return Ok(Self {
                frame,
                live: None,
                max_age_s,
            });
        };
        let system = match r.system_id {
            0 => mavlink.target_system,
            s => s,
        };
        let component = r.component_id;
        if component == 0 {
            return Err(v.invalid(
                "mocap.component_id",
                format!(
                    "is required with source = {:?}: the mocap bridge's MAVLink component id (1..=255)",
                    r.source
                ),
            ));
        }
        let autopilot = (
            mavlink.target_system,
            mavlink.target_component.unwrap_or(AUTOPILOT_COMPONENT),
        );
        if (system, component) == autopilot {
            return Err(v.invalid(
                "mocap.component_id",
                format!(
                    "{system}/{component} is the autopilot ([mavlink] target_system/target_component): its own {} is no ground truth",
                    message.as_str().to_uppercase()
                ),
            ));
        }
        if (system, component) == (mavlink.system_id, mavlink.component_id) {
            return Err(v.invalid(
                "mocap.component_id",
                format!(
                    "{system}/{component} is tetherloc itself ([mavlink] system_id/component_id)"
                ),
            ));
        }
        let address = if r.address.is_empty() {
            None
        } else {
            if r.address == mavlink.address {
                return Err(v.invalid(
                    "mocap.address",
                    "is the [mavlink] address: leave it empty to use that link",
                ));
            }
            let link = check_address(&r.address).map_err(|e| v.invalid("mocap.address", e))?;
            Some((r.address.clone(), link))
        };
        Ok(Self {
            frame,
            live: Some(LiveMocap {
                message,
                sender: (system, component),
                address,
                max_age_s,
            }),
            max_age_s,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use std::path::Path;

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::parse(text, Path::new("m.toml"))
    }

    #[test]
    fn off_by_default_and_the_shipped_section_equals_the_defaults() {
        let c = parse("").unwrap();
        assert_eq!(c.mocap, MocapConfig::default());
        let shipped = parse(include_str!("../../config.toml")).unwrap();
        assert_eq!(shipped.mocap, MocapConfig::default());
    }

    #[test]
    fn a_live_source_with_its_sender_frame_and_address() {
        let c = parse(
            "[mocap]\nsource = \"odometry\"\ncomponent_id = 158\naddress = \"udpin:127.0.0.1:0\"\n\
             max_age_ms = 20.0\nattach_body_m = [0.0, 0.0, -0.1]\nbase_origin_m = [2.0, -1.0, 0.3]\nbase_yaw_deg = 90.0\n",
        )
        .unwrap();
        let live = c.mocap.live.unwrap();
        assert_eq!(live.message, MocapMessage::Odometry);
        assert_eq!(live.sender, (1, 158), "system: [mavlink] target_system");
        assert_eq!(live.max_age_s, 0.02);
        assert!(
            matches!(live.address, Some((ref a, LinkAddress::UdpIn(_))) if a == "udpin:127.0.0.1:0")
        );
        assert_eq!(c.mocap.frame.attach_body_m, Vector3::new(0.0, 0.0, -0.1));
        assert_eq!(c.mocap.frame.base_origin_m, Vector3::new(2.0, -1.0, 0.3));
        assert!((c.mocap.frame.base_yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        let c = parse("[mocap]\nsource = \"att_pos_mocap\"\nsystem_id = 2\ncomponent_id = 1\n")
            .unwrap();
        let live = c.mocap.live.unwrap();
        assert_eq!(
            (live.message, live.sender, live.address),
            (MocapMessage::AttPosMocap, (2, 1), None)
        );
    }

    /// Every bad `[mocap]` value is one line naming its key; the sender can be neither the
    /// autopilot (PX4's own ODOMETRY) nor tetherloc.
    #[test]
    fn bad_values_typos_and_the_autopilot_as_sender_are_refused_by_key() {
        for (text, key) in [
            ("source = \"vicon\"", "mocap.source"),
            ("source = \"odometry\"", "mocap.component_id"),
            (
                "source = \"odometry\"\ncomponent_id = 1",
                "mocap.component_id",
            ),
            (
                "source = \"odometry\"\nsystem_id = 1\ncomponent_id = 197",
                "mocap.component_id",
            ),
            (
                "source = \"odometry\"\ncomponent_id = 158\naddress = \"udpin:0.0.0.0:14540\"",
                "mocap.address",
            ),
            (
                "source = \"odometry\"\ncomponent_id = 158\naddress = \"bogus\"",
                "mocap.address",
            ),
            ("max_age_ms = 0.0", "mocap.max_age_ms"),
            ("max_age_ms = 5000.0", "mocap.max_age_ms"),
            ("attach_body_m = [0.0, 0.0, 50.0]", "mocap.attach_body_m[2]"),
            ("base_origin_m = [nan, 0.0, 0.0]", "mocap.base_origin_m[0]"),
            ("base_yaw_deg = 1e9", "mocap.base_yaw_deg"),
        ] {
            let e = parse(&format!("[mocap]\n{text}\n"))
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with(&format!("m.toml: key `{key}`: ")),
                "{text} → {e}"
            );
            assert_eq!(e.lines().count(), 1, "{e}");
        }
        // With a configured autopilot component, its component is the one refused.
        let t = "[mavlink]\ntarget_component = 5\n[mocap]\nsource = \"odometry\"\ncomponent_id = ";
        assert!(parse(&format!("{t}5\n")).is_err());
        assert!(parse(&format!("{t}1\n")).is_ok());
        // A typo is a parse error naming it.
        let e = parse("[mocap]\ncomponent = 3\n").unwrap_err().to_string();
        assert!(e.contains("component"), "{e}");
    }
}
