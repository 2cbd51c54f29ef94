//! The MAVLink side of the daemon: what we tell PX4's EKF2 and how.
//!
//! * Pure parts: [`OutputGate`] (rate decimation, `reset_counter`, never-stale rule),
//!   [`covariance_upper_triangle`] and the message builders ([`vision_position_estimate`],
//!   [`odometry`], [`heartbeat`], [`timesync_reply`], [`set_message_interval`]).
//! * I/O: [`run_link`] owns the connection (address from `[mavlink] address` or
//!   `--mavlink`), reconnecting when a stream transport drops, and runs two loops: the
//!   receiver (answers TIMESYNC requests at once, requests ATTITUDE_QUATERNION with
//!   MAV_CMD_SET_MESSAGE_INTERVAL once an autopilot heartbeat is seen, forwards attitudes)
//!   and the sender (HEARTBEAT at 1 Hz, position messages as estimates arrive).
//!
//! Facts from PX4 this relies on (DESIGN.md): EKF2 reads VISION_POSITION_ESTIMATE as
//! local NED with the row-major upper triangle of the 6×6 pose covariance (NaN = unknown);
//! a `reset_counter` change resets EKF2 to the vision position; `usec` is used once PX4's
//! timesync has converged, so `usec` and our TIMESYNC `tc1` come from the same clock
//! ([`crate::daemon::Clock`]).

use crate::config::daemon::{MavlinkConfig, OutputMessage};
use crate::daemon::{Clock, Input, Output, ShutdownRx};
use crate::estimator::assembly::{Counters, RateLimiter, Reading};
use crate::estimator::frames::{quaternion_wxyz, BaseFrame};
use crate::sim::sitl::{GroundTruth, HIL_STATE_QUATERNION_ID};
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavEstimatorType, MavFrame, MavMessage, MavModeFlag, MavState, MavType,
    ATTITUDE_QUATERNION_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA, ODOMETRY_DATA, TIMESYNC_DATA,
    VISION_POSITION_ESTIMATE_DATA,
};
use mavlink::{AsyncMavConnection, MavHeader, MavlinkVersion, Message};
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
        usec: usec(out.estimate.t_s),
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

/// ODOMETRY (LOCAL_NED, estimator type VISION, no orientation or velocity).
pub fn odometry(out: &Output, reset_counter: u8) -> MavMessage {
    let p = out.estimate.position_ned_m;
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec: usec(out.estimate.t_s),
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        q: [f32::NAN; 4],
        vx: f32::NAN,
        vy: f32::NAN,
        vz: f32::NAN,
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: covariance_upper_triangle(&out.estimate.covariance_ned_m2),
        velocity_covariance: [f32::NAN; 21],
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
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

type Conn = mavlink::AsyncConnection<MavMessage>;

/// What [`run_link`] needs.
#[derive(Debug, Clone)]
pub struct LinkParams {
    /// Validated `[mavlink]`.
    pub mavlink: MavlinkConfig,
    /// Output rate (Hz).
    pub output_rate_hz: f64,
    /// Never send an estimate older than this (s).
    pub max_latency_s: f64,
    /// Gap that increments `reset_counter` (s).
    pub gap_reset_s: f64,
    /// Log rate limit (s).
    pub log_interval_s: f64,
    /// Base frame, for converting PX4 attitudes.
    pub frame: BaseFrame,
    /// Send nothing at all (dry-run with hardware sources: the link only brings PX4's
    /// attitude in, which PX4 must then stream on its own).
    pub listen_only: bool,
    /// SITL: PX4's true states (HIL_STATE_QUATERNION, requested at 50 Hz) go here.
    pub truth: Option<mpsc::Sender<GroundTruth>>,
}

/// Rate at which HIL_STATE_QUATERNION is requested from PX4 SITL (Hz).
pub const TRUTH_RATE_HZ: f64 = 50.0;

async fn connect(p: &MavlinkConfig) -> std::io::Result<Conn> {
    let mut c: Conn = mavlink::connect_async(&p.address).await?;
    c.set_protocol_version(MavlinkVersion::V2);
    c.set_allow_recv_any_version(true);
    if let Some((key, link_id)) = p.signing {
        c.setup_signing(Some(mavlink::SigningConfig::new(key, link_id, true, true)));
    }
    Ok(c)
}

/// Runs the link until shutdown: returns its counters (`sent`, `send_error`, …).
pub async fn run_link(
    p: LinkParams,
    clock: Clock,
    inputs: mpsc::Sender<Input>,
    mut estimates: mpsc::Receiver<Output>,
    shutdown: ShutdownRx,
) -> Counters {
    let (conn_tx, conn_rx) = watch::channel::<Option<Arc<Conn>>>(None);
    let rx_task = tokio::spawn(receive_loop(
        p.clone(),
        clock,
        conn_tx,
        inputs,
        shutdown.clone(),
    ));
    let header = MavHeader {
        system_id: p.mavlink.system_id.into(),
        component_id: p.mavlink.component_id,
        sequence: 0,
    };
    let mut counters = Counters::default();
    let mut limiter = RateLimiter::new(p.log_interval_s);
    let mut gate = OutputGate::new(p.output_rate_hz, p.max_latency_s, p.gap_reset_s);
    let mut hb = tokio::time::interval(Duration::from_secs(1));
    hb.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut sd = shutdown.clone();
    loop {
        let msg = tokio::select! {
            biased;
            _ = sd.wait() => break,
            o = estimates.recv() => {
                let Some(o) = o else { break };
                match gate.offer(o.estimate.t_s, clock.now_s()) {
                    Verdict::Send(rc) => match p.mavlink.message {
                        OutputMessage::VisionPositionEstimate => vision_position_estimate(&o, rc),
                        OutputMessage::Odometry => odometry(&o, rc),
                    },
                    Verdict::NotDue => continue,
                    Verdict::Stale => { counters.bump("stale_at_send"); continue }
                }
            }
            _ = hb.tick(), if !p.listen_only => heartbeat(),
        };
        let conn = conn_rx.borrow().clone();
        let Some(conn) = conn else {
            counters.bump("no_link");
            continue;
        };
        match conn.send(&header, &msg).await {
            Ok(0) => {
                // udpin before any peer has spoken: nowhere to send yet.
                counters.bump("no_peer");
            }
            Ok(_) => {
                counters.bump(if msg.message_id() == 0 {
                    "sent_heartbeat"
                } else {
                    "sent"
                });
            }
            Err(e) => {
                counters.bump("send_error");
                if let Some(n) = limiter.check("send_error", clock.now_s()) {
                    tracing::warn!("mavlink send failed: {e} ({n} more suppressed)");
                }
            }
        }
    }
    match rx_task.await {
        Ok(c) => counters.merge(&c),
        Err(e) => tracing::error!("mavlink receiver task failed: {e}"),
    }
    counters
}

fn forward_attitude(
    p: &LinkParams,
    a: &ATTITUDE_QUATERNION_DATA,
    now: f64,
    inputs: &mpsc::Sender<Input>,
    counters: &mut Counters,
) {
    match attitude_to_base(&p.frame, a) {
        Some(q_wxyz) => {
            let r = Reading::Attitude { t_s: now, q_wxyz };
            if inputs.try_send(Input::Reading(r)).is_err() {
                counters.bump("input_queue_full");
            }
        }
        None => {
            counters.bump("bad_attitude_message");
        }
    }
}

/// A stream requested from the autopilot with SET_MESSAGE_INTERVAL (at its heartbeat)
/// while it does not flow: at most every 5 s, and only after 2 s without the message.
#[derive(Debug, Clone, Copy)]
struct Wanted {
    id: u32,
    rate_hz: f64,
    counter: &'static str,
    last_seen_s: f64,
    last_request_s: f64,
}

impl Wanted {
    fn new(id: u32, rate_hz: f64, counter: &'static str) -> Self {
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

async fn receive_loop(
    p: LinkParams,
    clock: Clock,
    conn_tx: watch::Sender<Option<Arc<Conn>>>,
    inputs: mpsc::Sender<Input>,
    mut shutdown: ShutdownRx,
) -> Counters {
    let mut counters = Counters::default();
    let mut limiter = RateLimiter::new(p.log_interval_s);
    let header = MavHeader {
        system_id: p.mavlink.system_id.into(),
        component_id: p.mavlink.component_id,
        sequence: 0,
    };
    let mut backoff = Duration::from_millis(200);
    'connect: loop {
        let conn = tokio::select! {
            _ = shutdown.wait() => break 'connect,
            c = connect(&p.mavlink) => c,
        };
        let conn = match conn {
            Ok(c) => Arc::new(c),
            Err(e) => {
                counters.bump("connect_error");
                if let Some(n) = limiter.check("connect_error", clock.now_s()) {
                    tracing::warn!(
                        "mavlink {}: {e}; retrying ({n} more suppressed)",
                        p.mavlink.address
                    );
                }
                tokio::select! {
                    _ = shutdown.wait() => break 'connect,
                    _ = tokio::time::sleep(backoff) => {}
                }
                backoff = (backoff * 2).min(Duration::from_secs(2));
                continue;
            }
        };
        tracing::info!("mavlink link open: {}", p.mavlink.address);
        backoff = Duration::from_millis(200);
        conn_tx.send_replace(Some(conn.clone()));
        let mut autopilot: Option<(u8, u8)> = None;
        let mut attitude_req = (p.mavlink.attitude_rate_hz > 0.0).then(|| {
            Wanted::new(
                ATTITUDE_QUATERNION_ID,
                p.mavlink.attitude_rate_hz,
                "attitude_requested",
            )
        });
        let mut truth_req = p
            .truth
            .is_some()
            .then(|| Wanted::new(HIL_STATE_QUATERNION_ID, TRUTH_RATE_HZ, "truth_requested"));
        loop {
            let r = tokio::select! {
                _ = shutdown.wait() => break 'connect,
                r = conn.recv() => r,
            };
            let (hdr, msg) = match r {
                Ok(x) => x,
                Err(mavlink::error::MessageReadError::Io(e)) => {
                    counters.bump("link_lost");
                    tracing::warn!("mavlink {}: {e}; reconnecting", p.mavlink.address);
                    conn_tx.send_replace(None);
                    tokio::select! {
                        _ = shutdown.wait() => break 'connect,
                        _ = tokio::time::sleep(backoff) => {}
                    }
                    continue 'connect;
                }
                Err(_) => {
                    counters.bump("mavlink_bad_frame");
                    continue;
                }
            };
            let now = clock.now_s();
            match &msg {
                _ if p.listen_only => {
                    if let MavMessage::ATTITUDE_QUATERNION(a) = &msg {
                        forward_attitude(&p, a, now, &inputs, &mut counters);
                    }
                }
                MavMessage::TIMESYNC(t) => {
                    if let Some(reply) = timesync_reply(t, &hdr, clock.now_ns()) {
                        if conn.send(&header, &reply).await.is_ok() {
                            counters.bump("timesync_answered");
                        }
                    }
                }
                MavMessage::HEARTBEAT(h) if h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                    autopilot = Some((hdr.system_id as u8, hdr.component_id));
                    for w in [&mut attitude_req, &mut truth_req].into_iter().flatten() {
                        if w.due(now) {
                            let target = (hdr.system_id as u8, hdr.component_id);
                            let cmd = set_message_interval(target, w.id, w.rate_hz);
                            if conn.send(&header, &cmd).await.is_ok() {
                                counters.bump(w.counter);
                            }
                        }
                    }
                }
                MavMessage::HIL_STATE_QUATERNION(h) => {
                    let Some(tx) = &p.truth else { continue };
                    if autopilot.is_some_and(|ap| ap.0 != hdr.system_id as u8) {
                        continue;
                    }
                    match GroundTruth::from_mavlink(h, now) {
                        Some(g) => {
                            if let Some(w) = &mut truth_req {
                                w.last_seen_s = now;
                            }
                            if tx.try_send(g).is_err() {
                                counters.bump("truth_queue_full");
                            }
                        }
                        None => {
                            counters.bump("bad_truth_message");
                        }
                    }
                }
                MavMessage::ATTITUDE_QUATERNION(a) => {
                    if autopilot.is_some_and(|ap| ap.0 != hdr.system_id as u8) {
                        continue;
                    }
                    if let Some(w) = &mut attitude_req {
                        w.last_seen_s = now;
                    }
                    forward_attitude(&p, a, now, &inputs, &mut counters);
                }
                _ => {}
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
            })
            .unwrap();
        Output {
            estimate,
            truth_ned_m: None,
            gp: crate::gp::load::GpUse::Off,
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
        assert_eq!((m.x, m.pose_covariance[11]), (v.x, v.covariance[11]));
        assert!(m.q[0].is_nan() && m.vx.is_nan() && m.velocity_covariance[0].is_nan());
        assert!(quality(&o) == 100 || quality(&o) == 50);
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
}
