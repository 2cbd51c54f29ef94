//! The MAVLink side of the daemon: what we tell PX4's EKF2 and how.
//!
//! * Pure parts: [`OutputGate`] (rate decimation, `reset_counter`, never-stale rule),
//!   [`covariance_upper_triangle`] and the message builders ([`vision_position_estimate`],
//!   [`odometry`], [`heartbeat`], [`timesync_reply`], [`set_message_interval`]).
//! * What a received message means, pure: [`OnMessage::on_message`] turns one message
//!   into [`Action`]s. [`AutopilotLink`] (the link of `run` and `sitl`) answers TIMESYNC
//!   requests, requests ATTITUDE_QUATERNION (and, in SITL, HIL_STATE_QUATERNION) with
//!   MAV_CMD_SET_MESSAGE_INTERVAL once an autopilot heartbeat is seen, and forwards the
//!   autopilot's attitudes (and true states); [`AttitudeListener`] (dry run on the real
//!   sensors) only forwards attitudes. Which one, and whether true states are forwarded,
//!   is decided when the link is built.
//! * I/O: [`run_link`] owns the connection (address from `[mavlink] address` or
//!   `--mavlink`), reconnecting when a stream transport drops, and runs two loops: the
//!   receiver (executes the actions) and the sender (HEARTBEAT at 1 Hz, position messages
//!   as estimates arrive). [`run_listener`] runs the receiver alone and sends nothing.
//!
//! Facts from PX4 this relies on (DESIGN.md): EKF2 reads VISION_POSITION_ESTIMATE as
//! local NED with the row-major upper triangle of the 6×6 pose covariance (NaN = unknown);
//! a `reset_counter` change resets EKF2 to the vision position; `usec` is used once PX4's
//! timesync has converged, so `usec` and our TIMESYNC `tc1` come from the same clock
//! ([`crate::daemon::runtime::Clock`]).

use crate::config::daemon::{DaemonConfig, MavlinkConfig, OutputMessage};
use crate::config::mocap::MocapMessage;
use crate::config::rover::RoverConfig;
use crate::daemon::pilot::{Notice, Pilot, Severity};
use crate::daemon::rover::{Heard, RoverAttitude};
use crate::daemon::runtime::Backoff;
use crate::daemon::runtime::{join_task, Clock, Input, Output, ShutdownRx};
use crate::daemon::transport::{Incoming, Link, Received};
use crate::estimator::assembly::{Counter, Counters, RateLimiter, Reading};
use crate::estimator::frames::{quaternion_wxyz, BaseFrame};
use crate::gp::load::GpUse;
use crate::sensors::mocap::{pose_from_mavlink, BodyFrame, MocapFrame, WorldFrame};
use crate::sim::sitl::{GroundTruth, Px4Clock, HIL_STATE_QUATERNION_ID};
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavEstimatorType, MavFrame, MavMessage, MavModeFlag, MavSeverity,
    MavState, MavType, ATTITUDE_QUATERNION_DATA, ATT_POS_MOCAP_DATA, COMMAND_LONG_DATA,
    HEARTBEAT_DATA, ODOMETRY_DATA, STATUSTEXT_DATA, TIMESYNC_DATA, VISION_POSITION_ESTIMATE_DATA,
};
use mavlink::{MavHeader, MavlinkVersion, Message};
use nalgebra::Matrix3;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// MAVLink message id of ATTITUDE_QUATERNION.
pub const ATTITUDE_QUATERNION_ID: u32 = 31;

/// Decides which estimates are sent and with which `reset_counter`. Pure: time is the
/// estimate's stamp and the send time, both on the daemon clock.
#[derive(Debug, Clone)]
pub struct OutputGate {
    /// Output period (s).
    period_s: f64,
    /// Maximum age of an estimate at send time (s).
    max_latency_s: f64,
    /// Gap between estimates that counts as a discontinuity (s).
    gap_reset_s: f64,
    /// Time the next message is due (s).
    next_due_s: f64,
    /// Stamp of the previous estimate offered (s).
    last_t_s: Option<f64>,
    /// Current `reset_counter`.
    reset_counter: u8,
}

/// The gate's verdict on one estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Send it with this `reset_counter`.
    Send(u8),
    /// Not due yet (decimated to the output rate).
    NotDue,
    /// Too old to be sent.
    Stale,
}

impl OutputGate {
    /// A gate for `rate_hz` output.
    pub fn new(rate_hz: f64, max_latency_s: f64, gap_reset_s: f64) -> Self {
        Self {
            period_s: 1.0 / rate_hz,
            max_latency_s,
            gap_reset_s,
            next_due_s: f64::NEG_INFINITY,
            last_t_s: None,
            reset_counter: 0,
        }
    }

    /// Offers an estimate stamped `t_s` at time `now_s`.
    pub fn offer(&mut self, t_s: f64, now_s: f64) -> Verdict {
        if now_s - t_s > self.max_latency_s {
            return Verdict::Stale;
        }
        // Start and every resume after a gap are discontinuities for EKF2.
        let discontinuity = self.last_t_s.is_none_or(|l| t_s - l > self.gap_reset_s);
        self.last_t_s = Some(t_s);
        if discontinuity {
            self.reset_counter = self.reset_counter.wrapping_add(1);
            self.next_due_s = t_s;
        }
        // Tolerance: stamps from a fixed-rate source jitter by float rounding.
        if t_s + 1e-6 < self.next_due_s {
            return Verdict::NotDue;
        }
        self.next_due_s = if t_s - self.next_due_s > self.period_s {
            t_s + self.period_s
        } else {
            self.next_due_s + self.period_s
        };
        Verdict::Send(self.reset_counter)
    }

    /// Forces a `reset_counter` increment at the next message (e.g. base moved).
    pub fn mark_discontinuity(&mut self) {
        self.last_t_s = None;
    }
}

/// The 21 floats of the row-major upper triangle of the 6×6 pose covariance: the position
/// block from `cov_ned_m2`, every orientation entry NaN (unknown).
pub fn covariance_upper_triangle(cov_ned_m2: &Matrix3<f64>) -> [f32; 21] {
    let mut out = [f32::NAN; 21];
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            if i < 3 && j < 3 {
                out[k] = cov_ned_m2[(i, j)] as f32;
            }
            k += 1;
        }
    }
    out
}

/// VISION_POSITION_ESTIMATE for an estimate (local NED, orientation unknown = NaN).
pub fn vision_position_estimate(out: &Output, reset_counter: u8) -> MavMessage {
    let p = out.estimate.position_ned_m;
    MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec: usec(stamp_s(out)),
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        roll: f32::NAN,
        pitch: f32::NAN,
        yaw: f32::NAN,
        covariance: covariance_upper_triangle(&out.estimate.covariance_ned_m2),
        reset_counter,
    })
}

/// ODOMETRY quality (0..=100): 100 for a clean catenary, halved when the angles were
/// clamped to the nearest possible chain, scaled by `0.5 + 0.5 λ` when the GP gate applies.
pub fn quality(out: &Output) -> i8 {
    let mut q = match out.estimate.status {
        crate::estimator::catenary::SolveStatus::Ok => 100.0,
        crate::estimator::catenary::SolveStatus::Clamped { .. } => 50.0,
    };
    if let Some(l) = out.estimate.lambda {
        q *= 0.5 + 0.5 * l.clamp(0.0, 1.0);
    }
    q.round() as i8
}

/// ODOMETRY (LOCAL_NED, estimator type VISION, no orientation): with the tether's
/// velocity in local NED (`child_frame_id` LOCAL_NED, as PX4's receiver reads it) when the
/// estimate carries one, otherwise none (NaN, `child_frame_id` BODY_FRD).
pub fn odometry(out: &Output, reset_counter: u8) -> MavMessage {
    let p = out.estimate.position_ned_m;
    let (v, velocity_covariance, child_frame_id) = match out.velocity {
        // The velocity block of the 6×6 (vx, vy, vz, rates) has the pose block's layout.
        Some(v) => (
            v.ned_mps.map(|x| x as f32),
            covariance_upper_triangle(&v.cov_ned_m2s2),
            MavFrame::MAV_FRAME_LOCAL_NED,
        ),
        None => (
            nalgebra::Vector3::repeat(f32::NAN),
            [f32::NAN; 21],
            MavFrame::MAV_FRAME_BODY_FRD,
        ),
    };
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec: usec(stamp_s(out)),
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        q: [f32::NAN; 4],
        vx: v.x,
        vy: v.y,
        vz: v.z,
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: covariance_upper_triangle(&out.estimate.covariance_ned_m2),
        velocity_covariance,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id,
        reset_counter,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
        quality: quality(out),
    })
}

/// Our HEARTBEAT: an onboard controller, no autopilot, active.
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A notice for the ground station as one STATUSTEXT (the text fits one message).
pub fn statustext(n: &Notice) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity: match n.severity {
            Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
            Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
            Severity::Notice => MavSeverity::MAV_SEVERITY_NOTICE,
            Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
        },
        text: n.text.as_str().into(),
        id: 0,
        chunk_seq: 0,
    })
}

/// The answer to a TIMESYNC request (`tc1 == 0`): our clock in `tc1`, their `ts1` echoed.
pub fn timesync_reply(req: &TIMESYNC_DATA, from: &MavHeader, now_ns: i64) -> Option<MavMessage> {
    (req.tc1 == 0).then_some(MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: now_ns,
        ts1: req.ts1,
        target_system: from.system_id as u8,
        target_component: from.component_id,
    }))
}

/// MAV_CMD_SET_MESSAGE_INTERVAL asking for `message_id` at `rate_hz`.
pub fn set_message_interval(target: (u8, u8), message_id: u32, rate_hz: f64) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: message_id as f32,
        param2: (1e6 / rate_hz) as f32,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
        command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        target_system: target.0,
        target_component: target.1,
        confirmation: 0,
    })
}

/// When the position an estimate gives was where the drone was, on the daemon clock (s):
/// its sample's time less the tether-mode notch's lag (`estimator::mode`), so that
/// `EKF2_EV_DELAY` holds only the sensors' and the link's delay, whatever the notch does.
pub fn stamp_s(out: &Output) -> f64 {
    out.estimate.t_s - out.estimate.mode_lag_s
}

/// Seconds on the daemon clock → MAVLink `usec`.
pub fn usec(t_s: f64) -> u64 {
    (t_s.max(0.0) * 1e6).round() as u64
}

/// PX4's ATTITUDE_QUATERNION (FRD → NED) as the body FLU → base quaternion `(w, x, y, z)`.
pub fn attitude_to_base(frame: &BaseFrame, a: &ATTITUDE_QUATERNION_DATA) -> Option<[f64; 4]> {
    let q = quaternion_wxyz(a.q1.into(), a.q2.into(), a.q3.into(), a.q4.into())?;
    let b = frame.attitude_from_px4(&q);
    Some([b.w, b.i, b.j, b.k])
}

/// What the link needs besides its channels.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkParams {
    /// Validated `[mavlink]`, with `--mavlink` applied.
    pub mavlink: MavlinkConfig,
    /// Output rate (Hz).
    pub output_rate_hz: f64,
    /// Never send an estimate older than this (s).
    pub max_latency_s: f64,
    /// Gap that increments `reset_counter` (s).
    pub gap_reset_s: f64,
    /// Log rate limit (s).
    pub log_interval_s: f64,
    /// STATUSTEXT rate limit per kind (s); 0 = none sent.
    pub statustext_interval_s: f64,
    /// Base frame, for converting PX4 attitudes.
    pub frame: BaseFrame,
    /// `[mocap] source` on this link: the mocap poses it also takes ([`mocap_action`]).
    pub mocap: Option<MocapFilter>,
    /// The rover whose ATTITUDE levels the base (`[rover]`, `daemon::rover`).
    pub rover: Option<RoverAttitude>,
}

/// What the link receives from the estimator task.
#[derive(Debug)]
pub struct FromEstimator {
    /// The estimates.
    pub estimates: mpsc::Receiver<Output>,
    /// The newest reason a sample made no estimate, and when (s), for the pilot's notices.
    pub rejections: watch::Receiver<Option<(Counter, f64)>>,
    /// Whether the GP is used (said in the start notice).
    pub gp: GpUse,
}

impl LinkParams {
    /// From the validated `[daemon]`, the `[mavlink]` to use and the base frame.
    pub fn new(d: &DaemonConfig, mavlink: MavlinkConfig, frame: BaseFrame) -> Self {
        Self {
            mavlink,
            output_rate_hz: d.output_rate_hz,
            max_latency_s: d.max_latency_s,
            gap_reset_s: d.gap_reset_s,
            log_interval_s: d.log_interval_s,
            statustext_interval_s: d.statustext_interval_s,
            frame,
            mocap: None,
            rover: None,
        }
    }

    /// With `rover`'s ATTITUDE taken as the base attitude (its frames signed when ours are).
    pub fn with_rover(mut self, rover: Option<&RoverConfig>) -> Self {
        let signed = self.mavlink.signing.is_some();
        self.rover = rover.map(|r| RoverAttitude::new(r, signed));
        self
    }
}

pub use crate::sim::sitl::TRUTH_RATE_HZ;

/// What the receiver does about one message.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Answer a TIMESYNC request (counted `timesync_answered` once sent).
    Reply(MavMessage),
    /// Ask the autopilot for a stream (counted under `counter` once sent).
    Request {
        /// The SET_MESSAGE_INTERVAL command.
        msg: MavMessage,
        /// `attitude_requested` or `truth_requested`.
        counter: Counter,
    },
    /// Pass an attitude reading to the estimator (`input_queue_full` when it cannot).
    Attitude(Reading),
    /// Pass PX4's true state to the SITL source (`truth_queue_full` when it cannot).
    Truth(GroundTruth),
    /// Pass a mocap pose to the estimator as the ground truth (`input_queue_full` when
    /// it cannot).
    Mocap {
        /// Arrival time (s, daemon clock).
        t_s: f64,
        /// The tether attachment point in the base frame (m).
        p_base_m: [f64; 3],
    },
    /// Count a message that was refused.
    Count(Counter),
    /// The autopilot's first heartbeat: a `udpin` link without a configured peer takes
    /// datagrams from this message's sender only, from now on.
    LockPeer,
}

/// What the receiver makes of each message: pure, one value per connection (a new
/// connection starts from a clone of the initial state).
pub trait OnMessage: Clone + Send + 'static {
    /// The actions for `msg` as received (`rx`: sender, version, signature), at `now_s`
    /// (`now_ns`, for TIMESYNC).
    fn on_message(
        &mut self,
        rx: &Received,
        msg: &MavMessage,
        now_s: f64,
        now_ns: i64,
    ) -> Vec<Action>;
}

/// Who may steer the estimate: the one autopilot of the configuration, heard from first
/// by its heartbeat, and with signing on only in signed MAVLink 2 frames. Every message
/// passes [`Trust::admit`] before it means anything; a refused one is only counted.
#[derive(Debug, Clone, PartialEq)]
pub struct Trust {
    /// `[mavlink] target_system`.
    system: u8,
    /// `[mavlink] target_component`, or the component of the autopilot's first heartbeat.
    component: Option<u8>,
    /// A signing key is configured: unsigned and MAVLink 1 frames are refused.
    require_signed: bool,
    /// The autopilot's heartbeat has been heard on this connection.
    heard: bool,
}

impl Trust {
    /// Trust for the validated `[mavlink]`.
    pub fn new(p: &MavlinkConfig) -> Self {
        Self {
            system: p.target_system,
            component: p.target_component,
            require_signed: p.signing.is_some(),
            heard: false,
        }
    }

    /// The autopilot's `(system, component)` once it is known.
    pub fn autopilot(&self) -> Option<(u8, u8)> {
        self.heard.then_some((self.system, self.component?))
    }

    /// Whether `msg` as received may mean anything: `Ok(true)` for the autopilot's first
    /// heartbeat (which names its component when none is configured), `Ok(false)` for a
    /// later message of the autopilot, or the counter that refuses it.
    pub fn admit(&mut self, rx: &Received, msg: &MavMessage) -> Result<bool, Counter> {
        if self.require_signed {
            if rx.version == MavlinkVersion::V1 {
                return Err(Counter::MavlinkV1);
            }
            if !rx.signed {
                return Err(Counter::MavlinkUnsigned);
            }
        }
        let h = &rx.header;
        if h.system_id != u32::from(self.system)
            || self.component.is_some_and(|c| c != h.component_id)
        {
            return Err(Counter::MavlinkNotAutopilot);
        }
        if self.heard {
            return Ok(false);
        }
        match msg {
            MavMessage::HEARTBEAT(hb) if hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                self.heard = true;
                self.component = Some(h.component_id);
                Ok(true)
            }
            _ => Err(Counter::MavlinkBeforeAutopilot),
        }
    }
}

/// An attitude message as a reading for the estimator, or the counter refusing it.
fn attitude_action(frame: &BaseFrame, a: &ATTITUDE_QUATERNION_DATA, now_s: f64) -> Action {
    match attitude_to_base(frame, a) {
        Some(q_wxyz) => Action::Attitude(Reading::Attitude { t_s: now_s, q_wxyz }),
        None => Action::Count(Counter::BadAttitudeMessage),
    }
}

/// The live mocap source of a link (`[mocap]`): which message, from whom, and where
/// its frame sits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapFilter {
    /// ATT_POS_MOCAP or ODOMETRY.
    pub message: MocapMessage,
    /// The only `(system, component)` it is taken from (never the autopilot's: checked
    /// in the configuration and again against the autopilot heard).
    pub sender: (u8, u8),
    /// The mocap frame against the base and the tracked body.
    pub frame: MocapFrame,
    /// `[mavlink]` has a signing key: only signed MAVLink 2 frames are taken, as from
    /// the autopilot.
    pub require_signed: bool,
}

/// An ODOMETRY's world and body frames as the mocap path reads them, or `None` for a
/// frame it does not (the velocity frames, global frames, `BODY_NED`).
// Bridges still send the frames MAVLink deprecated in 2019 (MOCAP_NED/ENU, VISION_*,
// ESTIM_*, BODY_FLU), now RESERVED_13..19.
#[allow(deprecated)]
fn odometry_frames(o: &ODOMETRY_DATA) -> Option<(WorldFrame, BodyFrame)> {
    use MavFrame::*;
    let world = match o.frame_id {
        MAV_FRAME_LOCAL_NED
        | MAV_FRAME_RESERVED_14
        | MAV_FRAME_RESERVED_16
        | MAV_FRAME_RESERVED_18 => WorldFrame::Ned,
        MAV_FRAME_LOCAL_FRD => WorldFrame::Frd,
        MAV_FRAME_LOCAL_ENU
        | MAV_FRAME_LOCAL_FLU
        | MAV_FRAME_RESERVED_15
        | MAV_FRAME_RESERVED_17
        | MAV_FRAME_RESERVED_19 => WorldFrame::ZUp,
        _ => return None,
    };
    let body = match o.child_frame_id {
        MAV_FRAME_BODY_FRD => BodyFrame::Frd,
        // MAV_FRAME_BODY_FLU in older definitions.
        MAV_FRAME_RESERVED_13 => BodyFrame::Flu,
        _ => return None,
    };
    Some((world, body))
}

/// The mocap part of every receiver, pure: `None` when `msg` is not the configured mocap
/// message (the receiver goes on with it); otherwise the pose as the tether attachment
/// point in the base frame, stamped `now_s` (its arrival: the message's own `time_usec`
/// is on the bridge's clock), or the counter refusing it. The sender must be
/// `f.sender` and not the autopilot heard (`autopilot`), so PX4's own ODOMETRY is
/// never the truth; with signing on, the frame must be signed MAVLink 2.
pub fn mocap_action(
    f: &MocapFilter,
    rx: &Received,
    msg: &MavMessage,
    now_s: f64,
    autopilot: Option<(u8, u8)>,
) -> Option<Action> {
    let pose = match (f.message, msg) {
        (MocapMessage::AttPosMocap, MavMessage::ATT_POS_MOCAP(m)) => {
            let ATT_POS_MOCAP_DATA { q, x, y, z, .. } = *m;
            Some(([x, y, z], q, WorldFrame::Ned, BodyFrame::Frd))
        }
        (MocapMessage::Odometry, MavMessage::ODOMETRY(o)) => odometry_frames(o)
            .filter(|_| o.quality != -1)
            .map(|(w, b)| ([o.x, o.y, o.z], o.q, w, b)),
        _ => return None,
    };
    if f.require_signed {
        if rx.version == MavlinkVersion::V1 {
            return Some(Action::Count(Counter::MavlinkV1));
        }
        if !rx.signed {
            return Some(Action::Count(Counter::MavlinkUnsigned));
        }
    }
    let h = &rx.header;
    let sender = (h.system_id, h.component_id);
    let is = |(s, c): (u8, u8)| sender == (u32::from(s), c);
    if !is(f.sender) || autopilot.is_some_and(is) {
        return Some(Action::Count(Counter::MocapOtherSender));
    }
    let sample = pose.and_then(|(p, q, w, b)| {
        pose_from_mavlink(now_s, p.map(f64::from), q.map(f64::from), w, b)
    });
    Some(match sample {
        Some(s) => {
            let p = f.frame.attachment_in_base(&s);
            Action::Mocap {
                t_s: now_s,
                p_base_m: [p.x, p.y, p.z],
            }
        }
        None => Action::Count(Counter::MocapBadPose),
    })
}

/// The receiver of a mocap-only link (`[mocap] address`): takes the mocap poses, answers
/// and forwards nothing else; a `udpin` link without a peer takes datagrams from the
/// sender of the first pose it took, from then on.
#[derive(Debug, Clone, PartialEq)]
pub struct MocapListener {
    /// What to take.
    pub filter: MocapFilter,
    /// A pose has been taken on this connection (the peer is locked).
    pub locked: bool,
}

impl OnMessage for MocapListener {
    fn on_message(&mut self, rx: &Received, msg: &MavMessage, now_s: f64, _: i64) -> Vec<Action> {
        match mocap_action(&self.filter, rx, msg, now_s, None) {
            Some(a @ Action::Mocap { .. }) if !self.locked => {
                self.locked = true;
                vec![Action::LockPeer, a]
            }
            Some(a) => vec![a],
            None => vec![],
        }
    }
}

/// The receiver of a link that sends nothing (dry run with hardware sources): it only
/// brings the autopilot's attitude in, which PX4 must then stream on its own. The same
/// [`Trust`] as the full link.
#[derive(Debug, Clone, PartialEq)]
pub struct AttitudeListener {
    /// Base frame, for converting PX4 attitudes.
    pub frame: BaseFrame,
    /// Whom to listen to.
    pub trust: Trust,
    /// `[mocap] source` on this link.
    pub mocap: Option<MocapFilter>,
}

impl OnMessage for AttitudeListener {
    fn on_message(&mut self, rx: &Received, msg: &MavMessage, now_s: f64, _: i64) -> Vec<Action> {
        let ap = self.trust.autopilot();
        if let Some(a) = self
            .mocap
            .and_then(|f| mocap_action(&f, rx, msg, now_s, ap))
        {
            return vec![a];
        }
        match self.trust.admit(rx, msg) {
            Err(c) => vec![Action::Count(c)],
            Ok(first) => {
                let mut a: Vec<Action> = first.then_some(Action::LockPeer).into_iter().collect();
                if let MavMessage::ATTITUDE_QUATERNION(q) = msg {
                    a.push(attitude_action(&self.frame, q, now_s));
                }
                a
            }
        }
    }
}

/// A stream requested from the autopilot with SET_MESSAGE_INTERVAL (at its heartbeat)
/// while it does not flow: at most every 5 s, and only after 2 s without the message.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Wanted {
    /// Message id.
    id: u32,
    /// Requested rate (Hz).
    rate_hz: f64,
    /// Counted when a request was sent.
    counter: Counter,
    /// When the message was last received (s).
    last_seen_s: f64,
    /// When it was last requested (s).
    last_request_s: f64,
}

impl Wanted {
    fn new(id: u32, rate_hz: f64, counter: Counter) -> Self {
        Self {
            id,
            rate_hz,
            counter,
            last_seen_s: f64::NEG_INFINITY,
            last_request_s: f64::NEG_INFINITY,
        }
    }
    /// Whether to request it now (and then remembers that it was).
    fn due(&mut self, now_s: f64) -> bool {
        let due = now_s - self.last_seen_s > 2.0 && now_s - self.last_request_s > 5.0;
        if due {
            self.last_request_s = now_s;
        }
        due
    }
}

/// The receiver of the full link: only the configured autopilot is heard ([`Trust`]);
/// its heartbeat requests the streams that do not flow, its TIMESYNC requests are
/// answered (in SITL they time the tether instead), its attitudes (and, in SITL, true
/// states) are forwarded.
#[derive(Debug, Clone, PartialEq)]
pub struct AutopilotLink {
    /// Base frame, for converting PX4 attitudes.
    frame: BaseFrame,
    /// Whom to listen to.
    trust: Trust,
    /// ATTITUDE_QUATERNION, unless the attitude comes from elsewhere (SITL).
    attitude: Option<Wanted>,
    /// HIL_STATE_QUATERNION, only when there is a SITL source to forward it to.
    truth: Option<Wanted>,
    /// PX4's clock from its TIMESYNC requests, which times the true states (SITL).
    px4_clock: Px4Clock,
    /// `[mocap] source` on this link.
    mocap: Option<MocapFilter>,
}

impl AutopilotLink {
    /// The state of a new connection: only `trust`'s autopilot heard, attitude requested
    /// at `attitude_rate_hz` (none when 0), true states requested and forwarded only when
    /// `forward_truth`.
    pub fn new(frame: BaseFrame, trust: Trust, attitude_rate_hz: f64, forward_truth: bool) -> Self {
        Self {
            frame,
            trust,
            attitude: (attitude_rate_hz > 0.0).then(|| {
                Wanted::new(
                    ATTITUDE_QUATERNION_ID,
                    attitude_rate_hz,
                    Counter::AttitudeRequested,
                )
            }),
            truth: forward_truth.then(|| {
                Wanted::new(
                    HIL_STATE_QUATERNION_ID,
                    TRUTH_RATE_HZ,
                    Counter::TruthRequested,
                )
            }),
            px4_clock: Px4Clock::default(),
            mocap: None,
        }
    }

    /// The same link also taking the mocap poses of `mocap` ([`mocap_action`]).
    pub fn with_mocap(self, mocap: Option<MocapFilter>) -> Self {
        Self { mocap, ..self }
    }
}

impl OnMessage for AutopilotLink {
    fn on_message(
        &mut self,
        rx: &Received,
        msg: &MavMessage,
        now_s: f64,
        now_ns: i64,
    ) -> Vec<Action> {
        let ap = self.trust.autopilot();
        if let Some(a) = self
            .mocap
            .and_then(|f| mocap_action(&f, rx, msg, now_s, ap))
        {
            return vec![a];
        }
        let first = match self.trust.admit(rx, msg) {
            Ok(first) => first,
            Err(c) => return vec![Action::Count(c)],
        };
        let mut actions: Vec<Action> = first.then_some(Action::LockPeer).into_iter().collect();
        match msg {
            MavMessage::TIMESYNC(t) => {
                if self.truth.is_none() {
                    actions.extend(timesync_reply(t, &rx.header, now_ns).map(Action::Reply));
                } else if t.tc1 == 0 && t.ts1 > 0 {
                    // SITL: PX4's requests time the tether, and go unanswered. PX4 in
                    // lockstep runs slower than our clock; answered, its synchroniser
                    // converged after 500 requests (50 s) on an offset that had drifted
                    // away, stamped our estimates up to 1.4 s in the future until it reset
                    // itself, and EKF2 dropped every estimate stamped by arrival after
                    // those for up to 2 s (sitl/README.md, finding 15). Unanswered, PX4
                    // stamps them by arrival throughout.
                    self.px4_clock.observe(now_s, t.ts1 as f64 * 1e-9);
                }
            }
            MavMessage::HEARTBEAT(h) if h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                let Some(target) = self.trust.autopilot() else {
                    return actions;
                };
                actions.extend(
                    [&mut self.attitude, &mut self.truth]
                        .into_iter()
                        .flatten()
                        .filter_map(|w| {
                            w.due(now_s).then(|| Action::Request {
                                msg: set_message_interval(target, w.id, w.rate_hz),
                                counter: w.counter,
                            })
                        }),
                );
            }
            MavMessage::HIL_STATE_QUATERNION(h) => {
                if let Some(w) = &mut self.truth {
                    actions.push(match GroundTruth::from_mavlink(h, now_s) {
                        Some(g) => {
                            w.last_seen_s = now_s;
                            Action::Truth(GroundTruth {
                                px4_s: self.px4_clock.at(now_s),
                                ..g
                            })
                        }
                        None => Action::Count(Counter::BadTruthMessage),
                    });
                }
            }
            MavMessage::ATTITUDE_QUATERNION(a) => {
                if let Some(w) = &mut self.attitude {
                    w.last_seen_s = now_s;
                }
                actions.push(attitude_action(&self.frame, a, now_s));
            }
            _ => {}
        }
        actions
    }
}

/// A link's receiver with the rover's messages (`[rover]`, [`RoverAttitude`]) taken
/// first: `inner` (the autopilot's link or listener) sees every message that is not the
/// rover's.
#[derive(Debug, Clone, PartialEq)]
pub struct WithRover<H> {
    /// The rover, when `[rover]` configures one.
    rover: Option<RoverAttitude>,
    /// The receiver of everything else.
    inner: H,
}

impl<H> WithRover<H> {
    /// `inner`, with `rover`'s messages taken before it.
    pub fn new(rover: Option<RoverAttitude>, inner: H) -> Self {
        Self { rover, inner }
    }
}

impl<H: OnMessage> OnMessage for WithRover<H> {
    fn on_message(
        &mut self,
        rx: &Received,
        msg: &MavMessage,
        now_s: f64,
        now_ns: i64,
    ) -> Vec<Action> {
        match self.rover.and_then(|r| r.on_message(rx, msg)) {
            None => self.inner.on_message(rx, msg, now_s, now_ns),
            Some(Heard::Ignored) => Vec::new(),
            Some(Heard::Refused(c)) => vec![Action::Count(c)],
            Some(Heard::Attitude(attitude)) => vec![
                Action::Count(Counter::BaseAttitudeReceived),
                Action::Attitude(Reading::BaseAttitude {
                    t_s: now_s,
                    attitude,
                }),
            ],
        }
    }
}

/// Our header: `[mavlink] system_id`, `component_id`.
fn our_header(p: &MavlinkConfig) -> MavHeader {
    MavHeader {
        system_id: p.system_id.into(),
        component_id: p.component_id,
        sequence: 0,
    }
}

/// Runs the full link until shutdown: returns its counters (`sent`, `send_error`, …).
/// `udp` is the socket bound at start-up for a UDP address. True states from PX4 go to
/// `truth` when given (SITL), and are requested only then. The pilot's notices
/// ([`Pilot`]) go out as STATUSTEXT, checked every 200 ms.
pub async fn run_link(
    p: LinkParams,
    udp: Option<tokio::net::UdpSocket>,
    truth: Option<mpsc::Sender<GroundTruth>>,
    clock: Clock,
    inputs: mpsc::Sender<Input>,
    from: FromEstimator,
    shutdown: ShutdownRx,
) -> Counters {
    let FromEstimator {
        mut estimates,
        mut rejections,
        gp,
    } = from;
    let (conn_tx, conn_rx) = watch::channel::<Option<Arc<Link>>>(None);
    let state = WithRover::new(
        p.rover,
        AutopilotLink::new(
            p.frame,
            Trust::new(&p.mavlink),
            p.mavlink.attitude_rate_hz,
            truth.is_some(),
        )
        .with_mocap(p.mocap),
    );
    let exec = Executor {
        header: our_header(&p.mavlink),
        inputs,
        truth,
    };
    let rx_task = tokio::spawn(receive_loop(
        p.clone(),
        udp,
        state,
        exec,
        clock,
        conn_tx,
        shutdown.clone(),
    ));
    let header = our_header(&p.mavlink);
    let mut counters = Counters::default();
    let mut limiter = RateLimiter::new(p.log_interval_s);
    let mut gate = OutputGate::new(p.output_rate_hz, p.max_latency_s, p.gap_reset_s);
    let mut hb = tokio::time::interval(Duration::from_secs(1));
    hb.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // A stop is a gap that EKF2 also sees as one (reset_counter's threshold).
    let mut pilot = Pilot::new(
        clock.now_s(),
        p.statustext_interval_s,
        p.gap_reset_s,
        &format!("GP {}", gp.as_str()),
    );
    let mut pilot_tick = tokio::time::interval(Duration::from_millis(200));
    pilot_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut sd = shutdown.clone();
    loop {
        let msg = tokio::select! {
            biased;
            _ = sd.wait() => break,
            o = estimates.recv() => {
                let Some(o) = o else { break };
                let grown: Vec<Counter> = o.estimate.checks.iter().map(Counter::inflated).collect();
                pilot.estimate(clock.now_s(), &grown);
                match gate.offer(o.estimate.t_s, clock.now_s()) {
                    Verdict::Send(rc) => match p.mavlink.message {
                        OutputMessage::VisionPositionEstimate => vision_position_estimate(&o, rc),
                        OutputMessage::Odometry => odometry(&o, rc),
                    },
                    Verdict::NotDue => continue,
                    Verdict::Stale => { counters.bump(Counter::StaleAtSend); continue }
                }
            }
            _ = hb.tick() => heartbeat(),
            _ = pilot_tick.tick() => {
                let now = clock.now_s();
                if rejections.has_changed().unwrap_or(false) {
                    if let Some((reason, t_s)) = *rejections.borrow_and_update() {
                        pilot.rejected(reason, t_s);
                    }
                }
                let conn = conn_rx.borrow().clone();
                while let (Some(n), Some(conn)) = (pilot.poll(now), &conn) {
                    // Unsent (no peer yet, or a send error): said again at the next tick.
                    if !matches!(conn.send(&header, &statustext(&n)).await, Ok(k) if k > 0) {
                        break;
                    }
                    tracing::info!("statustext: {}", n.text);
                    counters.bump(Counter::StatustextSent);
                    pilot.said(&n, now);
                }
                continue;
            }
        };
        let conn = conn_rx.borrow().clone();
        let Some(conn) = conn else {
            counters.bump(Counter::NoLink);
            pilot.sent(false, clock.now_s());
            continue;
        };
        let result = conn.send(&header, &msg).await;
        pilot.sent(matches!(result, Ok(k) if k > 0), clock.now_s());
        match result {
            Ok(0) => {
                // udpin before the autopilot has been heard: nowhere to send yet.
                counters.bump(Counter::NoPeer);
            }
            Ok(_) => {
                counters.bump(if msg.message_id() == 0 {
                    Counter::SentHeartbeat
                } else {
                    Counter::Sent
                });
            }
            Err(e) => {
                counters.bump(Counter::SendError);
                if let Some(n) = limiter.check(Counter::SendError, clock.now_s()) {
                    tracing::warn!("mavlink send failed: {e} ({n} more suppressed)");
                }
            }
        }
    }
    let c = join_task("mavlink receiver", rx_task, &mut counters).await;
    counters.merge(&c);
    counters
}

/// Runs a link that sends nothing until shutdown (dry run on the real sensors): only
/// the autopilot's attitude comes in.
pub async fn run_listener(
    p: LinkParams,
    udp: Option<tokio::net::UdpSocket>,
    clock: Clock,
    inputs: mpsc::Sender<Input>,
    shutdown: ShutdownRx,
) -> Counters {
    let (conn_tx, _) = watch::channel::<Option<Arc<Link>>>(None);
    let state = WithRover::new(
        p.rover,
        AttitudeListener {
            frame: p.frame,
            trust: Trust::new(&p.mavlink),
            mocap: p.mocap,
        },
    );
    let exec = Executor {
        header: our_header(&p.mavlink),
        inputs,
        truth: None,
    };
    receive_loop(p, udp, state, exec, clock, conn_tx, shutdown).await
}

/// Runs the mocap-only link of `[mocap] address` until shutdown: `p` is that link
/// (`p.mocap` what it takes); it sends nothing.
pub async fn run_mocap_listener(
    p: LinkParams,
    filter: MocapFilter,
    udp: Option<tokio::net::UdpSocket>,
    clock: Clock,
    inputs: mpsc::Sender<Input>,
    shutdown: ShutdownRx,
) -> Counters {
    let (conn_tx, _) = watch::channel::<Option<Arc<Link>>>(None);
    let state = MocapListener {
        filter,
        locked: false,
    };
    let exec = Executor {
        header: our_header(&p.mavlink),
        inputs,
        truth: None,
    };
    receive_loop(p, udp, state, exec, clock, conn_tx, shutdown).await
}

/// Carries out the receiver's [`Action`]s.
struct Executor {
    /// Our header, for replies and requests.
    header: MavHeader,
    /// The estimator's input channel (attitudes).
    inputs: mpsc::Sender<Input>,
    /// The SITL source's channel; only an [`AutopilotLink`] built for it makes
    /// [`Action::Truth`].
    truth: Option<mpsc::Sender<GroundTruth>>,
}

impl Executor {
    /// Carries out `action` for a message that came from `from` (UDP) on `conn`.
    async fn execute(
        &self,
        conn: &Link,
        from: Option<std::net::SocketAddr>,
        action: Action,
        counters: &mut Counters,
    ) {
        match action {
            Action::Reply(msg) => {
                if conn.send(&self.header, &msg).await.is_ok_and(|n| n > 0) {
                    counters.bump(Counter::TimesyncAnswered);
                }
            }
            Action::Request { msg, counter } => {
                if conn.send(&self.header, &msg).await.is_ok_and(|n| n > 0) {
                    counters.bump(counter);
                }
            }
            Action::Attitude(r) => {
                if self.inputs.try_send(Input::Reading(r)).is_err() {
                    counters.bump(Counter::InputQueueFull);
                }
            }
            Action::Mocap { t_s, p_base_m } => {
                if self
                    .inputs
                    .try_send(Input::Mocap { t_s, p_base_m })
                    .is_err()
                {
                    counters.bump(Counter::InputQueueFull);
                }
            }
            Action::Truth(g) => {
                if let Some(tx) = &self.truth {
                    if tx.try_send(g).is_err() {
                        counters.bump(Counter::TruthQueueFull);
                    }
                }
            }
            Action::Count(c) => {
                counters.bump(c);
            }
            Action::LockPeer => {
                if conn.lock_peer(from) {
                    if let Some(peer) = conn.peer() {
                        tracing::info!(
                            "mavlink: the peer is at {peer}; only it is heard from now on"
                        );
                    }
                }
            }
        }
    }
}

/// The trust counters, logged (rate-limited) when they refuse a message.
const REFUSALS: [Counter; 6] = [
    Counter::MavlinkUnsigned,
    Counter::MavlinkV1,
    Counter::MavlinkBadSignature,
    Counter::MavlinkNotAutopilot,
    Counter::MavlinkOtherPeer,
    Counter::MavlinkBadFrame,
];

/// Opens the link (the UDP socket bound at start-up, or a stream transport, reconnected
/// when it drops), publishes it to the sender through `conn_tx` and hands every message
/// to a fresh clone of `initial`, executing its actions.
async fn receive_loop<H: OnMessage>(
    p: LinkParams,
    mut udp: Option<tokio::net::UdpSocket>,
    initial: H,
    exec: Executor,
    clock: Clock,
    conn_tx: watch::Sender<Option<Arc<Link>>>,
    mut shutdown: ShutdownRx,
) -> Counters {
    let mut counters = Counters::default();
    let mut limiter = RateLimiter::new(p.log_interval_s);
    let mut refusal_log = RateLimiter::new(p.log_interval_s);
    let mut backoff = Backoff::new(Duration::from_millis(200), Duration::from_secs(2));
    let mut refused = |c: Counter, counters: &mut Counters, what: &dyn std::fmt::Display| {
        counters.bump(c);
        if REFUSALS.contains(&c) {
            if let Some(n) = refusal_log.check(c, clock.now_s()) {
                tracing::warn!("mavlink: {what}: {c}, dropped ({n} more suppressed)");
            }
        }
    };
    'connect: loop {
        let link = match udp.take() {
            Some(socket) => Link::udp(&p.mavlink, socket),
            None => {
                let c = tokio::select! {
                    _ = shutdown.wait() => break 'connect,
                    c = Link::connect(&p.mavlink) => c,
                };
                match c {
                    Ok(c) => c,
                    Err(e) => {
                        counters.bump(Counter::ConnectError);
                        if let Some(n) = limiter.check(Counter::ConnectError, clock.now_s()) {
                            tracing::warn!(
                                "mavlink {}: {e}; retrying ({n} more suppressed)",
                                p.mavlink.address
                            );
                        }
                        tokio::select! {
                            _ = shutdown.wait() => break 'connect,
                            _ = tokio::time::sleep(backoff.next_delay()) => {}
                        }
                        continue;
                    }
                }
            }
        };
        tracing::info!("mavlink link open: {}", p.mavlink.address);
        backoff.reset();
        let link = Arc::new(link);
        conn_tx.send_replace(Some(link.clone()));
        let mut state = initial.clone();
        loop {
            let r = tokio::select! {
                _ = shutdown.wait() => break 'connect,
                r = link.recv() => r,
            };
            let (from, frames) = match r {
                Ok(Incoming::Frames { from, frames }) => (from, frames),
                Ok(Incoming::OtherPeer(from)) => {
                    refused(
                        Counter::MavlinkOtherPeer,
                        &mut counters,
                        &format!("datagram from {from}"),
                    );
                    continue;
                }
                Ok(Incoming::Junk) => {
                    refused(
                        Counter::MavlinkBadFrame,
                        &mut counters,
                        &"datagram without a frame",
                    );
                    continue;
                }
                Err(mavlink::error::MessageReadError::Io(e)) if link.reconnects() => {
                    counters.bump(Counter::LinkLost);
                    tracing::warn!("mavlink {}: {e}; reconnecting", p.mavlink.address);
                    conn_tx.send_replace(None);
                    tokio::select! {
                        _ = shutdown.wait() => break 'connect,
                        _ = tokio::time::sleep(backoff.next_delay()) => {}
                    }
                    continue 'connect;
                }
                Err(mavlink::error::MessageReadError::Io(e)) => {
                    // A UDP socket error: keep the socket (and its peer), back off.
                    counters.bump(Counter::MavlinkRecvError);
                    if let Some(n) = limiter.check(Counter::MavlinkRecvError, clock.now_s()) {
                        tracing::warn!("mavlink {}: {e} ({n} more suppressed)", p.mavlink.address);
                    }
                    tokio::select! {
                        _ = shutdown.wait() => break 'connect,
                        _ = tokio::time::sleep(backoff.next_delay()) => {}
                    }
                    continue;
                }
                Err(_) => {
                    counters.bump(Counter::MavlinkBadFrame);
                    continue;
                }
            };
            for raw in &frames {
                let (rx, msg) = match link.open(raw) {
                    Ok(x) => x,
                    Err(c) => {
                        refused(c, &mut counters, &"frame");
                        continue;
                    }
                };
                let now_s = clock.now_s();
                for action in state.on_message(&rx, &msg, now_s, clock.now_ns()) {
                    if let Action::Count(c) = action {
                        let what = format!(
                            "{} from {}/{}",
                            msg.message_name(),
                            rx.header.system_id,
                            rx.header.component_id
                        );
                        refused(c, &mut counters, &what);
                        continue;
                    }
                    exec.execute(&link, from, action, &mut counters).await;
                }
            }
        }
    }
    conn_tx.send_replace(None);
    counters
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gate_decimates_to_the_rate_and_counts_resets() {
        let mut g = OutputGate::new(30.0, 0.1, 0.4);
        let mut sent = 0;
        let mut resets = vec![];
        for i in 0..200 {
            let t = i as f64 / 100.0; // 100 Hz for 2 s
            if let Verdict::Send(rc) = g.offer(t, t) {
                sent += 1;
                resets.push(rc);
            }
        }
        assert!((59..=61).contains(&sent), "{sent}");
        assert!(resets.iter().all(|&r| r == 1));
        // Gap of 0.5 s: a discontinuity.
        assert_eq!(g.offer(2.5, 2.5), Verdict::Send(2));
        assert_eq!(g.offer(2.6, 2.75), Verdict::Stale);
    }

    /// Jittered samples (±30 % of their period, as the SITL source's arrival clock and a
    /// TMS's serial lines give) keep the configured rate: the samples' own rate, 30 Hz out
    /// of 50 Hz, never two within a quarter of the output period. (Checked while looking
    /// for why SITL delivers 33 Hz with `output_rate_hz = 50`: the gate is not it.)
    #[test]
    fn gate_keeps_its_rate_with_jittered_stamps() {
        for (rate, expect) in [(50.0, 50.0), (30.0, 30.0), (25.0, 25.0)] {
            let mut g = OutputGate::new(rate, 0.1, 0.4);
            let mut sent = vec![];
            let mut x: u64 = 12345;
            for i in 0..5000 {
                // a fixed pseudo-random jitter in [-0.3, 0.3] periods of 50 Hz
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let j = ((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.6;
                let t = (i as f64 + j) / 50.0;
                if let Verdict::Send(_) = g.offer(t, t) {
                    sent.push(t);
                }
            }
            let span = sent.last().unwrap() - sent[0];
            let hz = (sent.len() - 1) as f64 / span;
            assert!(
                (hz - expect).abs() < 0.02 * expect,
                "{rate} Hz: sent at {hz:.2} Hz"
            );
            let closest = sent
                .windows(2)
                .map(|w| w[1] - w[0])
                .fold(f64::INFINITY, f64::min);
            assert!(
                closest > 0.25 / rate,
                "{rate} Hz: two within {closest:.4} s"
            );
        }
    }

    #[test]
    fn covariance_layout() {
        let c = Matrix3::new(1.0, 2.0, 3.0, 2.0, 4.0, 5.0, 3.0, 5.0, 6.0);
        let u = covariance_upper_triangle(&c);
        assert_eq!(
            (u[0], u[1], u[2], u[6], u[7], u[11]),
            (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
        );
        for k in [3, 4, 5, 8, 9, 10, 12, 13, 14, 15, 16, 17, 18, 19, 20] {
            assert!(u[k].is_nan(), "{k}");
        }
    }

    fn output() -> Output {
        use crate::estimator::pipeline::{DroneSide, Pipeline, PipelineParams, Sample};
        let mut params = PipelineParams::default();
        params.frame.psi_rad = 0.5;
        let estimate = Pipeline::new(params)
            .estimate(&Sample {
                t_s: 1.25,
                alpha_o_rad: 1.774,
                beta_o_rad: 0.841,
                drone: DroneSide::Elevation { beta_d_rad: 1.117 },
                length_m: 4.284,
                tension_n: Some(3.0),
                base_attitude: None,
            })
            .unwrap();
        Output {
            estimate,
            truth_ned_m: None,
            gp: crate::gp::load::GpUse::Off,
            velocity: None,
        }
    }

    #[test]
    fn position_messages_carry_the_ned_estimate() {
        let o = output();
        let p = o.estimate.position_ned_m;
        let MavMessage::VISION_POSITION_ESTIMATE(v) = vision_position_estimate(&o, 3) else {
            panic!()
        };
        assert_eq!((v.usec, v.reset_counter), (1_250_000, 3));
        assert_eq!((v.x, v.y, v.z), (p.x as f32, p.y as f32, p.z as f32));
        assert!(v.roll.is_nan() && v.pitch.is_nan() && v.yaw.is_nan());
        assert_eq!(v.covariance[6], o.estimate.covariance_ned_m2[(1, 1)] as f32);
        let MavMessage::ODOMETRY(m) = odometry(&o, 4) else {
            panic!()
        };
        assert_eq!(
            (m.time_usec, m.reset_counter, m.quality),
            (1_250_000, 4, quality(&o))
        );
        assert_eq!(m.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(
            m.estimator_type,
            MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION
        );
        // Through the tether-mode notch the position is late by its lag: stamped earlier.
        let mut late = o;
        late.estimate.mode_lag_s = 0.05;
        let MavMessage::VISION_POSITION_ESTIMATE(v) = vision_position_estimate(&late, 3) else {
            panic!()
        };
        let MavMessage::ODOMETRY(m) = odometry(&late, 3) else {
            panic!()
        };
        assert_eq!((v.usec, m.time_usec), (1_200_000, 1_200_000));
        assert_eq!((m.x, m.pose_covariance[11]), (v.x, v.covariance[11]));
        assert!(m.q[0].is_nan() && m.vx.is_nan() && m.velocity_covariance[0].is_nan());
        assert_eq!(m.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
        assert!(quality(&o) == 100 || quality(&o) == 50);
        // With the tether's velocity: in local NED, its covariance in the 6×6's layout.
        let mut cov = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(0.01, 0.04, 0.09));
        cov[(0, 1)] = 0.002;
        cov[(1, 0)] = 0.002;
        let with = Output {
            velocity: Some(crate::estimator::velocity::Velocity {
                ned_mps: nalgebra::Vector3::new(0.2, -0.1, 0.05),
                cov_ned_m2s2: cov,
            }),
            ..o
        };
        let MavMessage::ODOMETRY(m) = odometry(&with, 4) else {
            panic!()
        };
        assert_eq!((m.vx, m.vy, m.vz), (0.2, -0.1, 0.05));
        assert_eq!(m.child_frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(
            (
                m.velocity_covariance[0],
                m.velocity_covariance[1],
                m.velocity_covariance[6]
            ),
            (0.01, 0.002, 0.04)
        );
        assert_eq!(m.velocity_covariance[11], 0.09);
        assert!(m.velocity_covariance[3].is_nan() && m.velocity_covariance[20].is_nan());
        assert_eq!((m.x, m.pose_covariance[11]), (v.x, v.covariance[11]));
    }

    #[test]
    fn px4_attitude_is_converted_to_the_base_frame() {
        // Level, nose North (FRD = NED rotated by π about x from FLU), base x axis North:
        // body FLU → base is a rotation by π about x composed with NED → base.
        let frame = BaseFrame::default();
        let a = ATTITUDE_QUATERNION_DATA {
            q1: 1.0,
            ..Default::default()
        };
        let q = attitude_to_base(&frame, &a).unwrap();
        let q = crate::estimator::frames::quaternion_wxyz(q[0], q[1], q[2], q[3]).unwrap();
        // Body up (FLU z) must be base up.
        let up = q * nalgebra::Vector3::z();
        assert!((up - nalgebra::Vector3::z()).norm() < 1e-9, "{up}");
        let degenerate = ATTITUDE_QUATERNION_DATA::default();
        assert!(attitude_to_base(&frame, &degenerate).is_none());
    }

    #[test]
    fn timesync_only_answers_requests() {
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let req = TIMESYNC_DATA {
            tc1: 0,
            ts1: 77,
            target_system: 0,
            target_component: 0,
        };
        let Some(MavMessage::TIMESYNC(r)) = timesync_reply(&req, &h, 1234) else {
            panic!()
        };
        assert_eq!((r.tc1, r.ts1, r.target_system), (1234, 77, 1));
        assert!(timesync_reply(&TIMESYNC_DATA { tc1: 5, ..req }, &h, 1).is_none());
    }

    /// A TIMESYNC message as PX4 sends it (`tc1 == 0`: a request).
    fn timesync(tc1: i64, ts1: i64) -> MavMessage {
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1,
            ts1,
            target_system: 0,
            target_component: 0,
        })
    }

    /// An unsigned MAVLink 2 message from `(system_id, component_id)`.
    fn from(system_id: u8, component_id: u8) -> Received {
        Received {
            header: MavHeader {
                system_id: system_id.into(),
                component_id,
                sequence: 0,
            },
            version: MavlinkVersion::V2,
            signed: false,
        }
    }

    /// The same, signed (the signature was checked by the transport).
    fn signed(system_id: u8, component_id: u8) -> Received {
        Received {
            signed: true,
            ..from(system_id, component_id)
        }
    }

    /// The same, MAVLink 1.
    fn v1(system_id: u8, component_id: u8) -> Received {
        Received {
            version: MavlinkVersion::V1,
            ..from(system_id, component_id)
        }
    }

    /// `[mavlink]` as shipped (autopilot: system 1, any component; no signing) with `f`.
    fn mavlink_config(f: impl FnOnce(&mut MavlinkConfig)) -> MavlinkConfig {
        let mut m = crate::config::Config::default().daemon.mavlink;
        f(&mut m);
        m
    }

    fn trust() -> Trust {
        Trust::new(&mavlink_config(|_| {}))
    }

    /// The full link for the shipped `[mavlink]`.
    fn link(attitude_rate_hz: f64, forward_truth: bool) -> AutopilotLink {
        AutopilotLink::new(
            BaseFrame::default(),
            trust(),
            attitude_rate_hz,
            forward_truth,
        )
    }

    fn px4_heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            ..heartbeat_data()
        })
    }

    fn heartbeat_data() -> HEARTBEAT_DATA {
        let MavMessage::HEARTBEAT(h) = heartbeat() else {
            unreachable!()
        };
        h
    }

    fn level() -> MavMessage {
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            q1: 1.0,
            ..Default::default()
        })
    }

    fn hil_state() -> MavMessage {
        MavMessage::HIL_STATE_QUATERNION(mavlink::dialects::common::HIL_STATE_QUATERNION_DATA {
            attitude_quaternion: [1.0, 0.0, 0.0, 0.0],
            lat: 473_977_420,
            lon: 85_455_940,
            alt: 488_000,
            ..Default::default()
        })
    }

    /// The (message id, param1 = requested id, target) of every request in `actions`.
    fn requests(actions: &[Action]) -> Vec<(f32, u8, u8, Counter)> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Request {
                    msg: MavMessage::COMMAND_LONG(c),
                    counter,
                } => Some((c.param1, c.target_system, c.target_component, *counter)),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn timesync_requests_are_answered_on_our_clock() {
        let mut s = link(50.0, false);
        let req = timesync(0, 77);
        // Not before the autopilot is known.
        assert_eq!(
            s.on_message(&from(1, 1), &req, 1.0, 1),
            vec![Action::Count(Counter::MavlinkBeforeAutopilot)]
        );
        s.on_message(&from(1, 1), &px4_heartbeat(), 1.5, 1);
        let a = s.on_message(&from(1, 1), &req, 2.0, 2_000_000_123);
        let [Action::Reply(MavMessage::TIMESYNC(r))] = a.as_slice() else {
            panic!("{a:?}")
        };
        assert_eq!((r.tc1, r.ts1, r.target_system), (2_000_000_123, 77, 1));
        // A reply from the other side is not a request.
        let reply = timesync(5, 77);
        assert!(s.on_message(&from(1, 1), &reply, 2.0, 1).is_empty());
        // In SITL (true states forwarded) PX4's requests time the tether, unanswered.
        let mut s = link(0.0, true);
        s.on_message(&from(1, 1), &px4_heartbeat(), 1.5, 1);
        for k in 0..30 {
            let t = 2.0 + 0.1 * f64::from(k);
            let req = timesync(0, (0.9e9 * t) as i64);
            assert!(s.on_message(&from(1, 1), &req, t, 1).is_empty());
        }
        assert!(s
            .px4_clock
            .at(4.9)
            .is_some_and(|p| (p - 0.9 * 4.9).abs() < 1e-6));
    }

    #[test]
    fn autopilot_heartbeat_requests_the_attitude_at_most_every_5_s() {
        let mut s = link(50.0, false);
        // A GCS heartbeat names nobody and requests nothing.
        let gcs = MavMessage::HEARTBEAT(heartbeat_data());
        assert_eq!(
            s.on_message(&from(255, 190), &gcs, 0.0, 1),
            vec![Action::Count(Counter::MavlinkNotAutopilot)]
        );
        let a = s.on_message(&from(1, 1), &px4_heartbeat(), 1.0, 1);
        assert_eq!(a[0], Action::LockPeer);
        assert_eq!(requests(&a), vec![(31.0, 1, 1, Counter::AttitudeRequested)]);
        let Action::Request {
            msg: MavMessage::COMMAND_LONG(c),
            ..
        } = &a[1]
        else {
            unreachable!()
        };
        assert_eq!(
            (c.command, c.param2),
            (MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 20_000.0)
        );
        assert!(s
            .on_message(&from(1, 1), &px4_heartbeat(), 2.0, 1)
            .is_empty());
        assert_eq!(
            requests(&s.on_message(&from(1, 1), &px4_heartbeat(), 6.5, 1)).len(),
            1
        );
        // Flowing: no more requests.
        s.on_message(&from(1, 1), &level(), 12.0, 1);
        assert!(s
            .on_message(&from(1, 1), &px4_heartbeat(), 13.0, 1)
            .is_empty());
        // No attitude wanted (SITL): nothing requested.
        let mut quiet = link(0.0, false);
        assert_eq!(
            quiet.on_message(&from(1, 1), &px4_heartbeat(), 1.0, 1),
            vec![Action::LockPeer]
        );
    }

    #[test]
    fn attitude_is_forwarded_from_the_autopilot_only() {
        let mut s = link(50.0, false);
        // Before the autopilot's heartbeat: from nobody, not even system 1.
        assert_eq!(
            s.on_message(&from(1, 1), &level(), 0.5, 1),
            vec![Action::Count(Counter::MavlinkBeforeAutopilot)]
        );
        s.on_message(&from(1, 1), &px4_heartbeat(), 1.0, 1);
        let a = s.on_message(&from(1, 1), &level(), 1.05, 1);
        let [Action::Attitude(Reading::Attitude { t_s, q_wxyz })] = a.as_slice() else {
            panic!("{a:?}")
        };
        assert_eq!(*t_s, 1.05);
        let want = attitude_to_base(
            &BaseFrame::default(),
            &ATTITUDE_QUATERNION_DATA {
                q1: 1.0,
                ..Default::default()
            },
        );
        assert_eq!(Some(*q_wxyz), want);
        // Another system, or another component of the autopilot's system (the first
        // heartbeat named component 1): ignored, counted.
        for (sys, comp) in [(9, 1), (1, 7)] {
            assert_eq!(
                s.on_message(&from(sys, comp), &level(), 1.1, 1),
                vec![Action::Count(Counter::MavlinkNotAutopilot)]
            );
        }
        let degenerate = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA::default());
        assert_eq!(
            s.on_message(&from(1, 1), &degenerate, 1.3, 1),
            vec![Action::Count(Counter::BadAttitudeMessage)]
        );
    }

    #[test]
    fn a_heartbeat_from_another_system_changes_nothing() {
        let mut s = link(50.0, false);
        s.on_message(&from(1, 1), &px4_heartbeat(), 1.0, 1);
        // Another "autopilot" (system 2): counted, and it does not become the autopilot.
        assert_eq!(
            s.on_message(&from(2, 1), &px4_heartbeat(), 1.5, 1),
            vec![Action::Count(Counter::MavlinkNotAutopilot)]
        );
        for m in [level(), timesync(0, 5), hil_state()] {
            assert_eq!(
                s.on_message(&from(2, 1), &m, 1.6, 1),
                vec![Action::Count(Counter::MavlinkNotAutopilot)],
                "{m:?}"
            );
        }
        assert!(matches!(
            s.on_message(&from(1, 1), &level(), 1.7, 1).as_slice(),
            [Action::Attitude(_)]
        ));
        // Requests still go to system 1 (attitude stopped at 1.7 s: due again at 6.5 s).
        let a = s.on_message(&from(1, 1), &px4_heartbeat(), 6.5, 1);
        assert_eq!(requests(&a), vec![(31.0, 1, 1, Counter::AttitudeRequested)]);
    }

    /// One received message of the property test: sender, version, signature, kind.
    #[derive(Debug, Clone)]
    struct Rx {
        system: u8,
        component: u8,
        v1: bool,
        signed: bool,
        /// 0 PX4 heartbeat, 1 GCS heartbeat (no autopilot), 2 attitude, 3 TIMESYNC.
        kind: u8,
        q: [f32; 4],
    }

    fn rx_strategy() -> impl proptest::strategy::Strategy<Value = Rx> {
        use proptest::prelude::*;
        let component = prop_oneof![Just(1u8), any::<u8>()];
        (
            any::<u8>(),
            component,
            any::<bool>(),
            any::<bool>(),
            0u8..4,
            any::<[f32; 4]>(),
        )
            .prop_map(|(system, component, v1, signed, kind, q)| Rx {
                system,
                component,
                v1,
                // A MAVLink 1 frame cannot carry a signature.
                signed: signed && !v1,
                kind,
                q,
            })
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 256, ..Default::default() })]

        /// Issue 14, item 6: whatever arrives, in any order (spoofed system ids, foreign
        /// heartbeats, unsigned frames with signing on), the autopilot is the configured
        /// system, the component of its first admitted heartbeat, and only its messages
        /// (signed MAVLink 2 ones when signing is on) bring an attitude in; every
        /// attitude passed on is a finite unit quaternion.
        #[test]
        fn no_other_system_steers_the_estimate(
            target in 1u8..=255,
            signing in proptest::prelude::any::<bool>(),
            msgs in proptest::collection::vec(rx_strategy(), 1..60),
        ) {
            use proptest::prelude::*;
            let cfg = mavlink_config(|m| {
                m.target_system = target;
                if signing {
                    m.signing = Some(([7; 32], 1));
                }
            });
            let mut link = AutopilotLink::new(BaseFrame::default(), Trust::new(&cfg), 50.0, false);
            let mut listener = AttitudeListener { frame: BaseFrame::default(), trust: Trust::new(&cfg), mocap: None };
            let mut autopilot: Option<u8> = None;
            for (k, m) in msgs.iter().enumerate() {
                // One message in two claims the autopilot's system, so that the trust
                // paths are reached.
                let system = if m.system % 2 == 0 { target } else { m.system };
                let mut rx = from(system, m.component);
                rx.version = if m.v1 { MavlinkVersion::V1 } else { MavlinkVersion::V2 };
                rx.signed = m.signed;
                let msg = match m.kind {
                    0 => px4_heartbeat(),
                    1 => MavMessage::HEARTBEAT(heartbeat_data()),
                    2 => MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                        q1: m.q[0], q2: m.q[1], q3: m.q[2], q4: m.q[3],
                        ..Default::default()
                    }),
                    _ => timesync(0, 3),
                };
                let trusted_frame = !signing || (rx.signed && !m.v1);
                let from_autopilot = system == target
                    && trusted_frame
                    && autopilot.is_none_or(|c| c == m.component);
                let t = 1.0 + k as f64 * 0.01;
                for actions in [
                    link.on_message(&rx, &msg, t, 1),
                    listener.on_message(&rx, &msg, t, 1),
                ] {
                    for a in &actions {
                        match a {
                            Action::Attitude(Reading::Attitude { q_wxyz, .. }) => {
                                prop_assert!(from_autopilot && autopilot.is_some(), "{m:?}");
                                prop_assert_eq!(m.kind, 2);
                                let n: f64 = q_wxyz.iter().map(|c| c * c).sum();
                                prop_assert!(q_wxyz.iter().all(|c| c.is_finite()));
                                prop_assert!((n.sqrt() - 1.0).abs() < 1e-6, "{q_wxyz:?}");
                            }
                            Action::LockPeer => {
                                prop_assert!(from_autopilot && autopilot.is_none() && m.kind == 0, "{m:?}");
                            }
                            Action::Request { msg: MavMessage::COMMAND_LONG(c), .. } => {
                                prop_assert_eq!(c.target_system, target);
                            }
                            Action::Reply(_) => prop_assert!(from_autopilot && autopilot.is_some()),
                            Action::Count(_) | Action::Request { .. } | Action::Truth(_) => {}
                            Action::Mocap { .. } => prop_assert!(false, "no mocap configured"),
                            Action::Attitude(_) => prop_assert!(false, "not an attitude reading"),
                        }
                    }
                }
                if from_autopilot && autopilot.is_none() && m.kind == 0 {
                    autopilot = Some(m.component);
                }
                let expected = autopilot.map(|c| (target, c));
                prop_assert_eq!(link.trust.autopilot(), expected);
                prop_assert_eq!(listener.trust.autopilot(), expected);
            }
        }
    }

    #[test]
    fn the_autopilot_is_the_configured_system_and_component() {
        let t = Trust::new(&mavlink_config(|m| {
            m.target_system = 7;
            m.target_component = Some(1);
        }));
        let mut s = AutopilotLink::new(BaseFrame::default(), t, 50.0, false);
        for (sys, comp) in [(1, 1), (7, 2)] {
            assert_eq!(
                s.on_message(&from(sys, comp), &px4_heartbeat(), 1.0, 1),
                vec![Action::Count(Counter::MavlinkNotAutopilot)]
            );
        }
        let a = s.on_message(&from(7, 1), &px4_heartbeat(), 1.0, 1);
        assert_eq!(a[0], Action::LockPeer);
        assert_eq!(requests(&a), vec![(31.0, 7, 1, Counter::AttitudeRequested)]);
        // A heartbeat of system 7 without an autopilot (a companion component) does not
        // name the autopilot.
        let mut t = Trust::new(&mavlink_config(|m| m.target_system = 7));
        let gcs = MavMessage::HEARTBEAT(heartbeat_data());
        assert_eq!(
            t.admit(&from(7, 197), &gcs),
            Err(Counter::MavlinkBeforeAutopilot)
        );
        assert_eq!(t.autopilot(), None);
        assert_eq!(t.admit(&from(7, 1), &px4_heartbeat()), Ok(true));
        assert_eq!(t.autopilot(), Some((7, 1)));
        assert_eq!(t.admit(&from(7, 1), &px4_heartbeat()), Ok(false));
    }

    #[test]
    fn with_signing_on_unsigned_and_mavlink_1_frames_are_refused() {
        let key = mavlink_config(|m| m.signing = Some(([0x42; 32], 1)));
        let mut s = AutopilotLink::new(BaseFrame::default(), Trust::new(&key), 50.0, false);
        assert_eq!(
            s.on_message(&from(1, 1), &px4_heartbeat(), 1.0, 1),
            vec![Action::Count(Counter::MavlinkUnsigned)]
        );
        assert_eq!(
            s.on_message(&v1(1, 1), &px4_heartbeat(), 1.0, 1),
            vec![Action::Count(Counter::MavlinkV1)]
        );
        let a = s.on_message(&signed(1, 1), &px4_heartbeat(), 1.0, 1);
        assert_eq!(a[0], Action::LockPeer);
        // The autopilot known, an unsigned or MAVLink 1 attitude still means nothing…
        assert_eq!(
            s.on_message(&from(1, 1), &level(), 1.1, 1),
            vec![Action::Count(Counter::MavlinkUnsigned)]
        );
        assert_eq!(
            s.on_message(&v1(1, 1), &timesync(0, 3), 1.1, 1),
            vec![Action::Count(Counter::MavlinkV1)]
        );
        // …and a signed one is used.
        assert!(matches!(
            s.on_message(&signed(1, 1), &level(), 1.2, 1).as_slice(),
            [Action::Attitude(_)]
        ));
        // Without a key, unsigned MAVLink 2 and MAVLink 1 are both heard.
        let mut open = link(50.0, false);
        assert_eq!(
            open.on_message(&v1(1, 1), &px4_heartbeat(), 1.0, 1)[0],
            Action::LockPeer
        );
        assert!(matches!(
            open.on_message(&from(1, 1), &level(), 1.2, 1).as_slice(),
            [Action::Attitude(_)]
        ));
    }

    #[test]
    fn true_states_are_requested_and_forwarded_only_in_sitl() {
        let mut run = link(50.0, false);
        run.on_message(&from(1, 1), &px4_heartbeat(), 0.5, 1);
        assert!(run.on_message(&from(1, 1), &hil_state(), 1.0, 1).is_empty());

        let mut sitl = link(0.0, true);
        let a = sitl.on_message(&from(1, 1), &px4_heartbeat(), 1.0, 1);
        assert_eq!(requests(&a), vec![(115.0, 1, 1, Counter::TruthRequested)]);
        let a = sitl.on_message(&from(1, 1), &hil_state(), 1.5, 1);
        let [Action::Truth(g)] = a.as_slice() else {
            panic!("{a:?}")
        };
        assert_eq!(g.arrival_s, 1.5);
        // From another system than the autopilot: ignored; a bad one: counted.
        assert_eq!(
            sitl.on_message(&from(2, 1), &hil_state(), 1.6, 1),
            vec![Action::Count(Counter::MavlinkNotAutopilot)]
        );
        let bad = MavMessage::HIL_STATE_QUATERNION(Default::default());
        assert_eq!(
            sitl.on_message(&from(1, 1), &bad, 1.7, 1),
            vec![Action::Count(Counter::BadTruthMessage)]
        );
        // While it flows it is not requested again; once it stops, it is.
        sitl.on_message(&from(1, 1), &hil_state(), 6.5, 1);
        assert!(sitl
            .on_message(&from(1, 1), &px4_heartbeat(), 7.0, 1)
            .is_empty());
        assert_eq!(
            requests(&sitl.on_message(&from(1, 1), &px4_heartbeat(), 9.0, 1)).len(),
            1
        );
    }

    #[test]
    fn a_listener_only_forwards_the_autopilots_attitude_and_answers_nothing() {
        let mut l = AttitudeListener {
            frame: BaseFrame::default(),
            trust: trust(),
            mocap: None,
        };
        assert_eq!(
            l.on_message(&from(1, 1), &level(), 0.1, 1),
            vec![Action::Count(Counter::MavlinkBeforeAutopilot)]
        );
        assert_eq!(
            l.on_message(&from(1, 1), &px4_heartbeat(), 0.0, 1),
            vec![Action::LockPeer]
        );
        let req = timesync(0, 1);
        assert!(l.on_message(&from(1, 1), &req, 0.0, 1).is_empty());
        assert!(l.on_message(&from(1, 1), &hil_state(), 0.0, 1).is_empty());
        let a = l.on_message(&from(1, 1), &level(), 0.2, 1);
        assert!(matches!(a.as_slice(), [Action::Attitude(_)]), "{a:?}");
        assert_eq!(
            l.on_message(&from(9, 1), &level(), 0.2, 1),
            vec![Action::Count(Counter::MavlinkNotAutopilot)]
        );
    }

    #[test]
    fn other_messages_are_ignored() {
        let mut s = link(50.0, true);
        s.on_message(&from(1, 1), &px4_heartbeat(), 0.0, 1);
        let other = vision_position_estimate(&output(), 1);
        assert!(s.on_message(&from(1, 1), &other, 0.0, 1).is_empty());
    }

    /// `[mocap]` for the tests: ODOMETRY from 1/158, the base 2 m along the mocap x axis
    /// turned 90°, the attachment 10 cm below the tracked body.
    fn mocap_filter(message: MocapMessage) -> MocapFilter {
        MocapFilter {
            message,
            sender: (1, 158),
            frame: MocapFrame {
                base_origin_m: nalgebra::Vector3::new(2.0, 0.0, 0.0),
                base_yaw_rad: std::f64::consts::FRAC_PI_2,
                attach_body_m: nalgebra::Vector3::new(0.0, 0.0, -0.1),
            },
            require_signed: false,
        }
    }

    fn odometry_msg(x: f32, frame_id: MavFrame, quality: i8) -> MavMessage {
        MavMessage::ODOMETRY(ODOMETRY_DATA {
            x,
            y: 1.0,
            z: -3.0,
            q: [1.0, 0.0, 0.0, 0.0],
            frame_id,
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            quality,
            ..Default::default()
        })
    }

    #[test]
    fn mocap_poses_come_from_the_configured_sender_only_never_px4s_odometry() {
        let mut s = link(50.0, false).with_mocap(Some(mocap_filter(MocapMessage::Odometry)));
        let pose = odometry_msg(2.0, MavFrame::MAV_FRAME_LOCAL_NED, 100);
        // The mocap bridge, before and after the autopilot is heard: NED (2, 1, −3), level,
        // nose North → ENU mocap (1, 2, 3), body x on the mocap y; the attachment at
        // mocap (1, 2, 2.9), (−1, 2, 2.9) from the base's origin, whose x axis is the
        // mocap y and y axis the mocap −x: base (2, 1, 2.9).
        for t in [0.5, 2.0] {
            let a = s.on_message(&from(1, 158), &pose, t, 1);
            let [Action::Mocap { t_s, p_base_m }] = a.as_slice() else {
                panic!("{a:?}")
            };
            assert_eq!(*t_s, t, "stamped on arrival");
            let want = [2.0, 1.0, 2.9];
            for k in 0..3 {
                assert!((p_base_m[k] - want[k]).abs() < 1e-6, "{p_base_m:?}");
            }
            if t == 0.5 {
                s.on_message(&from(1, 1), &px4_heartbeat(), 1.0, 1);
            }
        }
        // PX4's own ODOMETRY (the autopilot, 1/1), another system's, a GCS's: not the truth.
        for (sys, comp) in [(1, 1), (2, 158), (255, 190)] {
            assert_eq!(
                s.on_message(&from(sys, comp), &pose, 2.1, 1),
                vec![Action::Count(Counter::MocapOtherSender)]
            );
        }
        // Not a pose: a global frame, a failed quality, a zero quaternion.
        let zero_q = match odometry_msg(2.0, MavFrame::MAV_FRAME_LOCAL_NED, 0) {
            MavMessage::ODOMETRY(o) => MavMessage::ODOMETRY(ODOMETRY_DATA { q: [0.0; 4], ..o }),
            _ => unreachable!(),
        };
        for bad in [
            odometry_msg(2.0, MavFrame::MAV_FRAME_GLOBAL, 100),
            odometry_msg(2.0, MavFrame::MAV_FRAME_LOCAL_NED, -1),
            zero_q,
        ] {
            assert_eq!(
                s.on_message(&from(1, 158), &bad, 2.2, 1),
                vec![Action::Count(Counter::MocapBadPose)]
            );
        }
        // ATT_POS_MOCAP when ODOMETRY is configured means nothing (and the bridge is no
        // autopilot); the autopilot's own messages still work.
        let apm = MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
            q: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        });
        assert_eq!(
            s.on_message(&from(1, 158), &apm, 2.3, 1),
            vec![Action::Count(Counter::MavlinkNotAutopilot)]
        );
        assert!(matches!(
            s.on_message(&from(1, 1), &level(), 2.4, 1).as_slice(),
            [Action::Attitude(_)]
        ));
        // ATT_POS_MOCAP configured: taken (NED, body FRD), ODOMETRY from the bridge ignored.
        let mut a = link(50.0, false).with_mocap(Some(mocap_filter(MocapMessage::AttPosMocap)));
        assert!(matches!(
            a.on_message(&from(1, 158), &apm, 1.0, 1).as_slice(),
            [Action::Mocap { .. }]
        ));
        // (No autopilot heard on this one yet: refused as such, never a pose.)
        assert_eq!(
            a.on_message(&from(1, 158), &pose, 1.0, 1),
            vec![Action::Count(Counter::MavlinkBeforeAutopilot)]
        );
    }

    #[test]
    fn the_autopilot_heard_is_never_the_mocap_and_signing_applies_to_mocap_too() {
        // A configuration whose mocap sender turns out to be the autopilot heard (its
        // component learnt from the first heartbeat): refused from then on.
        let mut f = mocap_filter(MocapMessage::Odometry);
        f.sender = (1, 7);
        let mut s = link(50.0, false).with_mocap(Some(f));
        let pose = odometry_msg(2.0, MavFrame::MAV_FRAME_LOCAL_NED, 100);
        assert!(matches!(
            s.on_message(&from(1, 7), &pose, 0.5, 1).as_slice(),
            [Action::Mocap { .. }]
        ));
        s.on_message(&from(1, 7), &px4_heartbeat(), 1.0, 1);
        assert_eq!(
            s.on_message(&from(1, 7), &pose, 1.5, 1),
            vec![Action::Count(Counter::MocapOtherSender)]
        );
        // Signing on: unsigned and MAVLink 1 mocap frames are refused, signed ones taken.
        let f = MocapFilter {
            require_signed: true,
            ..mocap_filter(MocapMessage::Odometry)
        };
        let mut l = MocapListener {
            filter: f,
            locked: false,
        };
        assert_eq!(
            l.on_message(&from(1, 158), &pose, 1.0, 1),
            vec![Action::Count(Counter::MavlinkUnsigned)]
        );
        assert_eq!(
            l.on_message(&v1(1, 158), &pose, 1.0, 1),
            vec![Action::Count(Counter::MavlinkV1)]
        );
        // The mocap-only listener locks its peer at the first pose taken, once.
        let a = l.on_message(&signed(1, 158), &pose, 1.1, 1);
        assert!(
            matches!(a.as_slice(), [Action::LockPeer, Action::Mocap { .. }]),
            "{a:?}"
        );
        let a = l.on_message(&signed(1, 158), &pose, 1.2, 1);
        assert!(matches!(a.as_slice(), [Action::Mocap { .. }]), "{a:?}");
        // It answers and forwards nothing else.
        assert!(l
            .on_message(&signed(1, 1), &px4_heartbeat(), 1.3, 1)
            .is_empty());
        assert!(l.on_message(&signed(1, 1), &level(), 1.3, 1).is_empty());
        // The dry run's attitude listener takes the poses too (recording on the real
        // sensors without sending), the autopilot's attitude as before.
        let mut d = AttitudeListener {
            frame: BaseFrame::default(),
            trust: trust(),
            mocap: Some(mocap_filter(MocapMessage::Odometry)),
        };
        assert!(matches!(
            d.on_message(&from(1, 158), &pose, 0.1, 1).as_slice(),
            [Action::Mocap { .. }]
        ));
        assert_eq!(
            d.on_message(&from(1, 1), &pose, 0.2, 1),
            vec![Action::Count(Counter::MocapOtherSender)]
        );
        d.on_message(&from(1, 1), &px4_heartbeat(), 0.3, 1);
        assert!(matches!(
            d.on_message(&from(1, 1), &level(), 0.4, 1).as_slice(),
            [Action::Attitude(_)]
        ));
    }
}
