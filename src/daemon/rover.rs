//! The rover's own attitude over MAVLink (`[rover]`): the base stands on a rover whose
//! autopilot, another MAVLink system than the drone's PX4, reports its roll and pitch in
//! ATTITUDE. [`RoverAttitude::on_message`] recognises those messages, and only those; the
//! link (`mavlink::WithRover`) asks it before the autopilot's `Trust` sees anything: PX4's
//! ATTITUDE is the drone's attitude and never levels the base. Pure: one message in, its
//! meaning out.
//!
//! The rover's messages arrive on the daemon's one MAVLink link (a MAVLink router joins
//! the rover's and the drone's links); on a `udpin` link locked to the autopilot's address
//! they must come from that address. With signing on, the rover's frames must be signed
//! too.

use crate::config::rover::RoverConfig;
use crate::daemon::transport::Received;
use crate::estimator::assembly::Counter;
use crate::estimator::frames::BaseAttitude;
use mavlink::dialects::common::{MavMessage, ATTITUDE_DATA};
use mavlink::MavlinkVersion;

/// Who the rover is and how its attitude turns into the base sensor's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoverAttitude {
    /// The rover's system id.
    system: u8,
    /// Its component, `None` = any of its system.
    component: Option<u8>,
    /// The base sensor's zero azimuth on the rover (rad, counter-clockwise from forward).
    sensor_yaw_rad: f64,
    /// A signing key is configured: only signed MAVLink 2 frames are taken.
    require_signed: bool,
}

/// What the rover's message means.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Heard {
    /// Its attitude, as the base sensor's (counted `base_attitude_received`).
    Attitude(BaseAttitude),
    /// Refused, counted under this counter.
    Refused(Counter),
    /// Another message of the rover's: nothing to do.
    Ignored,
}

/// The rover's ATTITUDE as the base sensor's attitude, `None` when its roll or pitch is
/// not finite or beyond ±π/2 (an upside-down rover levels nothing).
pub fn base_attitude(a: &ATTITUDE_DATA, sensor_yaw_rad: f64) -> Option<BaseAttitude> {
    let (roll, pitch) = (f64::from(a.roll), f64::from(a.pitch));
    let ok = |x: f64| x.is_finite() && x.abs() <= std::f64::consts::FRAC_PI_2;
    (ok(roll) && ok(pitch)).then(|| BaseAttitude::from_rover_frd(roll, pitch, sensor_yaw_rad))
}

impl RoverAttitude {
    /// For the validated `[rover]`; `require_signed` when `[mavlink]` has a signing key.
    pub fn new(r: &RoverConfig, require_signed: bool) -> Self {
        Self {
            system: r.system_id,
            component: r.component_id,
            sensor_yaw_rad: r.sensor_yaw_rad,
            require_signed,
        }
    }

    /// `None` when `msg` is not the rover's (the autopilot's trust decides about it);
    /// otherwise what it means: its ATTITUDE is the base's attitude, anything else it sends
    /// is ignored.
    pub fn on_message(&self, rx: &Received, msg: &MavMessage) -> Option<Heard> {
        let h = &rx.header;
        if h.system_id != u32::from(self.system)
            || self.component.is_some_and(|c| c != h.component_id)
        {
            return None;
        }
        if self.require_signed {
            if rx.version == MavlinkVersion::V1 {
                return Some(Heard::Refused(Counter::MavlinkV1));
            }
            if !rx.signed {
                return Some(Heard::Refused(Counter::MavlinkUnsigned));
            }
        }
        let MavMessage::ATTITUDE(a) = msg else {
            return Some(Heard::Ignored);
        };
        Some(match base_attitude(a, self.sensor_yaw_rad) {
            Some(attitude) => Heard::Attitude(attitude),
            None => Heard::Refused(Counter::BadBaseAttitudeMessage),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::assembly::{BaseAttitudeAge, StaleBaseAttitude};
    use mavlink::dialects::common::ATTITUDE_QUATERNION_DATA;
    use mavlink::MavHeader;

    fn rover(component: Option<u8>, require_signed: bool) -> RoverAttitude {
        RoverAttitude::new(
            &RoverConfig {
                system_id: 2,
                component_id: component,
                age: BaseAttitudeAge {
                    max_age_s: 0.2,
                    on_stale: StaleBaseAttitude::Static,
                },
                sensor_yaw_rad: 0.0,
            },
            require_signed,
        )
    }

    fn from(system: u8, component: u8, signed: bool) -> Received {
        Received {
            header: MavHeader {
                system_id: system.into(),
                component_id: component,
                sequence: 0,
            },
            version: MavlinkVersion::V2,
            signed,
        }
    }

    fn attitude(roll: f32, pitch: f32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            roll,
            pitch,
            yaw: 1.0,
            ..Default::default()
        })
    }

    #[test]
    fn only_the_rovers_attitude_levels_the_base() {
        let r = rover(Some(1), false);
        let m = attitude(0.05, -0.03);
        // PX4 (system 1) sends ATTITUDE too: the drone's, left to the autopilot's trust.
        assert_eq!(r.on_message(&from(1, 1, false), &m), None);
        // Another component of the rover's system, when one is configured: not the rover's.
        assert_eq!(r.on_message(&from(2, 190, false), &m), None);
        let a = r.on_message(&from(2, 1, false), &m).unwrap();
        let want = BaseAttitude::from_rover_frd(0.05f32.into(), (-0.03f32).into(), 0.0);
        assert_eq!(a, Heard::Attitude(want));
        // Any component when none is configured.
        assert!(rover(None, false)
            .on_message(&from(2, 190, false), &m)
            .is_some());
        // The rover's other messages are its own business: ignored, not refused.
        let q = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            q1: 1.0,
            ..Default::default()
        });
        assert_eq!(r.on_message(&from(2, 1, false), &q), Some(Heard::Ignored));
    }

    #[test]
    fn bad_and_unsigned_rover_messages_are_counted() {
        let r = rover(Some(1), false);
        for m in [attitude(f32::NAN, 0.0), attitude(0.0, 2.0)] {
            assert_eq!(
                r.on_message(&from(2, 1, false), &m),
                Some(Heard::Refused(Counter::BadBaseAttitudeMessage))
            );
        }
        let signed = rover(Some(1), true);
        assert_eq!(
            signed.on_message(&from(2, 1, false), &attitude(0.0, 0.0)),
            Some(Heard::Refused(Counter::MavlinkUnsigned))
        );
        let mut v1 = from(2, 1, false);
        v1.version = MavlinkVersion::V1;
        assert_eq!(
            signed.on_message(&v1, &attitude(0.0, 0.0)),
            Some(Heard::Refused(Counter::MavlinkV1))
        );
        assert!(matches!(
            signed.on_message(&from(2, 1, true), &attitude(0.0, 0.0)),
            Some(Heard::Attitude(_))
        ));
    }
}
