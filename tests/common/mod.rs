//! What the mock autopilots of the MAVLink tests share: PX4's side of the wire.

use mavlink::dialects::common::*;
use mavlink::MavHeader;
use nalgebra::Matrix3;
use tetherloc::config::Config;

/// The autopilot's header: system 1, component 1, sequence `seq`.
pub fn autopilot(seq: u8) -> MavHeader {
    MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: seq,
    }
}

/// One MAVLink 2 frame from the autopilot.
pub fn encode(msg: &MavMessage, seq: u8) -> Vec<u8> {
    let mut buf = Vec::new();
    mavlink::write_v2_msg(&mut buf, autopilot(seq), msg).unwrap();
    buf
}

/// PX4's heartbeat: a quadrotor with the PX4 autopilot.
pub fn px4_heartbeat(status: MavState) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::empty(),
        system_status: status,
        mavlink_version: 3,
    })
}

/// A TIMESYNC request (`tc1 = 0`) stamped `now_ns`.
pub fn timesync_request(now_ns: i64) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 0,
        ts1: now_ns,
        target_system: 0,
        target_component: 0,
    })
}

/// The base frame of the MAVLink tests: x at bearing 30°, origin at NED (1, −2, 0.5).
pub fn bearing30_config() -> Config {
    let text = "[frame]\nbase_bearing_deg = 30.0\nbase_offset_ned_m = [1.0, -2.0, 0.5]\n";
    Config::parse(text, std::path::Path::new("test.toml")).unwrap()
}

/// Its base → NED rotation, by hand: N = x cos ψ + y sin ψ, E = x sin ψ − y cos ψ, D = −z.
pub fn bearing30_to_ned() -> Matrix3<f64> {
    let (s, c) = 30f64.to_radians().sin_cos();
    Matrix3::new(c, s, 0.0, s, -c, 0.0, 0.0, 0.0, -1.0)
}
