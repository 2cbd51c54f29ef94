//! Sample assembly and health bookkeeping, pure: readings from the sources (each stamped
//! by its source on the daemon's clock) are combined into pipeline [`Sample`]s, checking
//! the age of every part; [`Counters`] counts every reason a reading or sample produced no
//! estimate (and what the daemon did: `estimates`, `sent`, …), each named by a
//! [`Counter`], and [`RateLimiter`] keeps the log readable when a reason repeats.
//!
//! The TMS reading (length, tension, maybe base angles) triggers a sample: it is combined
//! with the newest base angles, drone gimbal reading and PX4 attitude when each is younger
//! than its configured maximum age; otherwise the sample is refused as `stale_<part>`.
//! The simulator and log replay deliver complete samples.

use crate::estimator::catenary::CatenaryError;
use crate::estimator::checks::{Check, Implausible};
use crate::estimator::frames::{BaseAttitude, Gimbal};
use crate::estimator::pipeline::{DroneSide, Rejection, Sample};
use std::collections::BTreeMap;

/// One reading from a source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// Tether state from the TMS; triggers a sample.
    Tether {
        /// Arrival time (s, daemon clock).
        t_s: f64,
        /// Free length (m).
        length_m: f64,
        /// Tension (N).
        tension_n: Option<f64>,
        /// Base angles `(alpha_o, beta_o)` (rad) when the TMS carries them.
        base_rad: Option<(f64, f64)>,
    },
    /// Base angles from another source (rad).
    Base {
        /// Arrival time (s).
        t_s: f64,
        /// Base azimuth (rad).
        alpha_o_rad: f64,
        /// Base elevation (rad).
        beta_o_rad: f64,
    },
    /// Drone tether gimbal from the ADC.
    Gimbal {
        /// Arrival time (s).
        t_s: f64,
        /// Gimbal angles (rad).
        gimbal: Gimbal,
    },
    /// Drone attitude, body FLU → base frame, `(w, x, y, z)`.
    Attitude {
        /// Arrival time (s).
        t_s: f64,
        /// Quaternion.
        q_wxyz: [f64; 4],
    },
    /// The base sensor's attitude against gravity (a rover's own MAVLink ATTITUDE,
    /// converted by [`BaseAttitude::from_rover_frd`]).
    BaseAttitude {
        /// Arrival time (s).
        t_s: f64,
        /// Roll and pitch of the base sensor frame.
        attitude: BaseAttitude,
    },
    /// A complete sample (simulator, replay), with the truth when known.
    Full {
        /// The sample (t_s on the daemon clock).
        sample: Sample,
        /// Ground truth in the base frame (m).
        truth_base_m: Option<[f64; 3]>,
    },
}

/// Maximum ages of the non-triggering parts (s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaxAges {
    /// Base angles.
    pub base_s: f64,
    /// Drone gimbal.
    pub gimbal_s: f64,
    /// Attitude.
    pub attitude_s: f64,
}

/// What a sample does when the measured base attitude is too old or has not come.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StaleBaseAttitude {
    /// Use the configured static attitude (`[frame] base_roll_deg`, `base_pitch_deg`),
    /// counted as `stale_base_attitude`: a parked rover's resting attitude is still right.
    Static,
    /// Refuse the sample (`stale_base_attitude`): no estimate from an unknown tilt.
    Refuse,
}

/// A measured base attitude expected with every sample (`[rover]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseAttitudeAge {
    /// Oldest attitude paired with a sample (s).
    pub max_age_s: f64,
    /// What happens beyond it.
    pub on_stale: StaleBaseAttitude,
}

/// Combines readings into samples.
#[derive(Debug, Clone)]
pub struct Assembler {
    /// Age limits.
    max_age: MaxAges,
    /// The measured base attitude, when one is expected.
    base_attitude_age: Option<BaseAttitudeAge>,
    /// Newest measured base attitude.
    base_attitude: Option<(f64, BaseAttitude)>,
    /// Newest base angles `(t_s, alpha_o, beta_o)`.
    base: Option<(f64, f64, f64)>,
    /// Newest gimbal reading.
    gimbal: Option<(f64, Gimbal)>,
    /// Newest attitude.
    attitude: Option<(f64, [f64; 4])>,
}

/// What a reading turned into.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Assembled {
    /// The reading only updated the newest value of its part.
    Updated,
    /// A complete sample for the pipeline.
    Sample {
        /// The sample.
        sample: Sample,
        /// Ground truth in the base frame (m), when the source knows it.
        truth_base_m: Option<[f64; 3]>,
        /// Something to count although the sample was made (`stale_base_attitude`: the
        /// static base attitude stood in for a measured one).
        note: Option<Counter>,
    },
    /// No sample could be made (a part too old or missing: `stale_<part>`).
    Refused(Counter),
}

impl Assembler {
    /// An empty assembler.
    pub fn new(max_age: MaxAges) -> Self {
        Self {
            max_age,
            base_attitude_age: None,
            base_attitude: None,
            base: None,
            gimbal: None,
            attitude: None,
        }
    }

    /// Expects a measured base attitude with every sample (a rover's ATTITUDE), paired
    /// by time: the newest one at most `age.max_age_s` old.
    pub fn with_base_attitude(mut self, age: BaseAttitudeAge) -> Self {
        self.base_attitude_age = Some(age);
        self
    }

    fn fresh<T: Copy>(part: Option<(f64, T)>, now: f64, max: f64) -> Option<T> {
        // A part stamped after the trigger (reordered channels) is as good as fresh.
        part.filter(|(t, _)| now - t <= max).map(|(_, v)| v)
    }

    /// Feeds one reading: [`Assembled::Updated`] when it only updates state, else a
    /// sample or the reason none could be made.
    pub fn push(&mut self, r: Reading) -> Assembled {
        match r {
            Reading::Base {
                t_s,
                alpha_o_rad,
                beta_o_rad,
            } => {
                self.base = Some((t_s, alpha_o_rad, beta_o_rad));
                Assembled::Updated
            }
            Reading::Gimbal { t_s, gimbal } => {
                self.gimbal = Some((t_s, gimbal));
                Assembled::Updated
            }
            Reading::Attitude { t_s, q_wxyz } => {
                self.attitude = Some((t_s, q_wxyz));
                Assembled::Updated
            }
            Reading::BaseAttitude { t_s, attitude } => {
                self.base_attitude = Some((t_s, attitude));
                Assembled::Updated
            }
            Reading::Full {
                sample,
                truth_base_m,
            } => Assembled::Sample {
                sample,
                truth_base_m,
                note: None,
            },
            Reading::Tether {
                t_s,
                length_m,
                tension_n,
                base_rad,
            } => match self.assemble(t_s, length_m, tension_n, base_rad) {
                Ok((sample, note)) => Assembled::Sample {
                    sample,
                    truth_base_m: None,
                    note,
                },
                Err(c) => Assembled::Refused(c),
            },
        }
    }

    fn assemble(
        &self,
        t_s: f64,
        length_m: f64,
        tension_n: Option<f64>,
        base_rad: Option<(f64, f64)>,
    ) -> Result<(Sample, Option<Counter>), Counter> {
        let (alpha_o_rad, beta_o_rad) = match base_rad {
            Some(b) => b,
            None => Self::fresh(
                self.base.map(|(t, a, b)| (t, (a, b))),
                t_s,
                self.max_age.base_s,
            )
            .ok_or(Counter::StaleBase)?,
        };
        let gimbal =
            Self::fresh(self.gimbal, t_s, self.max_age.gimbal_s).ok_or(Counter::StaleGimbal)?;
        let q_wxyz = Self::fresh(self.attitude, t_s, self.max_age.attitude_s)
            .ok_or(Counter::StaleAttitude)?;
        let (base_attitude, note) = match self.base_attitude_age {
            None => (None, None),
            Some(age) => match Self::fresh(self.base_attitude, t_s, age.max_age_s) {
                Some(a) => (Some(a), None),
                None if age.on_stale == StaleBaseAttitude::Static => {
                    (None, Some(Counter::StaleBaseAttitude))
                }
                None => return Err(Counter::StaleBaseAttitude),
            },
        };
        let sample = Sample {
            t_s,
            alpha_o_rad,
            beta_o_rad,
            drone: DroneSide::Gimbal { gimbal, q_wxyz },
            length_m,
            tension_n,
            base_attitude,
        };
        Ok((sample, note))
    }
}

/// Declares [`Counter`] with the name of each variant in summaries, status lines and JSON.
macro_rules! counters {
    ($($(#[$doc:meta])* $v:ident = $name:literal,)*) => {
        /// The name of a count: why a reading or sample produced no estimate, or what the
        /// daemon did. Its name ([`Counter::as_str`]) is what the summary line, the
        /// systemd status and the tests see.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Counter {
            $($(#[$doc])* $v,)*
        }

        impl Counter {
            /// Every counter, in declaration order.
            pub const ALL: &'static [Counter] = &[$(Counter::$v,)*];

            /// Its snake_case name (`stale_gimbal`, `sent`, …).
            pub fn as_str(&self) -> &'static str {
                match self {
                    $(Counter::$v => $name,)*
                }
            }
        }
    };
}

counters! {
    /// Estimates made.
    Estimates = "estimates",
    /// Estimates dropped because the sink's queue was full.
    OutputQueueFull = "output_queue_full",
    /// No fresh base angles for a tether reading.
    StaleBase = "stale_base",
    /// No fresh drone gimbal reading for a tether reading.
    StaleGimbal = "stale_gimbal",
    /// No fresh attitude for a tether reading.
    StaleAttitude = "stale_attitude",
    /// No fresh measured base attitude (the rover's ATTITUDE) for a tether reading: the
    /// static one used instead, or the sample refused (`[rover] on_stale`).
    StaleBaseAttitude = "stale_base_attitude",
    /// MAVLink: a rover ATTITUDE with a non-finite or out-of-range roll or pitch.
    BadBaseAttitudeMessage = "bad_base_attitude_message",
    /// MAVLink: the rover's ATTITUDE messages taken as the base attitude.
    BaseAttitudeReceived = "base_attitude_received",
    /// Pipeline: a non-finite measurement.
    NonFinite = "non_finite",
    /// Pipeline: tether length ≤ 0.
    BadLength = "bad_length",
    /// Pipeline: angles no catenary can have.
    Impossible = "impossible",
    /// Pipeline: a degenerate attitude quaternion.
    BadAttitude = "bad_attitude",
    /// Pipeline: tension below the threshold.
    Slack = "slack",
    /// Pipeline: the tether leaves the base's vertical plane.
    NonPlanar = "non_planar",
    /// Consistency monitor: held back, the tension above the winch's normal range.
    HeldOverTension = "held_over_tension",
    /// Consistency monitor: held back, the tension and the plane checks fired together
    /// (the tether is not a hanging chain).
    HeldTension = "held_tension",
    /// Consistency monitor: held back by the plane check (not used by the default checks).
    HeldPlane = "held_plane",
    /// Consistency monitor: held back by the motion check (not used by the default checks).
    HeldMotion = "held_motion",
    /// Consistency monitor: held back, the tension below the winch's regulated range (the
    /// winch has lost the tether).
    HeldUnderTension = "held_under_tension",
    /// Consistency monitor: covariance grown, drone-side angle against the tension.
    InflatedTension = "inflated_tension",
    /// Consistency monitor: covariance grown while the tension is too high (not used by
    /// the default checks, which hold back).
    InflatedOverTension = "inflated_over_tension",
    /// Consistency monitor: covariance grown, drone-side tether out of the plane.
    InflatedPlane = "inflated_plane",
    /// Consistency monitor: covariance grown, a jump no drone can make.
    InflatedMotion = "inflated_motion",
    /// Consistency monitor: covariance grown while the tension is too low (not used by the
    /// default checks, which hold back).
    InflatedUnderTension = "inflated_under_tension",
    /// Fused estimate: the tension and the angles disagreed beyond `tension_gate_sigma`,
    /// the closed form was used instead (`estimator::fused`).
    FusedInconsistent = "fused_inconsistent",
    /// SITL: the simulated tether pulls harder than the vehicle could (PX4's SIH vehicle
    /// does not feel the tether): a state a real flight cannot reach.
    SitlTetherOverpull = "sitl_tether_overpull",
    /// A replayed or simulated row without a drone-side angle.
    NoDroneAngle = "no_drone_angle",
    /// SITL: a true state from PX4 not newer than the previous one.
    TruthNotNewer = "truth_not_newer",
    /// SITL: an unstamped true state before PX4's clock was known (its TIMESYNC
    /// requests), in the first seconds of the stream.
    TruthNoClock = "truth_no_clock",
    /// TMS: a value outside its calibrated range.
    TmsOutOfRange = "tms_out_of_range",
    /// TMS: a line whose checksum does not match.
    TmsBadChecksum = "tms_bad_checksum",
    /// TMS: a line longer than the maximum.
    TmsOverlong = "tms_overlong",
    /// TMS: a malformed line.
    TmsMalformed = "tms_malformed",
    /// ADC: the I²C device failed.
    AdcIoError = "adc_io_error",
    /// ADC: the gimbal axes are not mapped to channels.
    AdcUnmapped = "adc_unmapped",
    /// ADC: a reading outside its calibrated range.
    AdcOutOfRange = "adc_out_of_range",
    /// Dry run: estimates printed.
    Printed = "printed",
    /// Dry run: standard output failed (printing stopped).
    PrintError = "print_error",
    /// The `--trace` file failed (tracing stopped).
    TraceError = "trace_error",
    /// MAVLink: position messages sent.
    Sent = "sent",
    /// MAVLink: heartbeats sent.
    SentHeartbeat = "sent_heartbeat",
    /// MAVLink: STATUSTEXT notices to the ground station sent.
    StatustextSent = "statustext_sent",
    /// MAVLink: an estimate too old when it was due.
    StaleAtSend = "stale_at_send",
    /// MAVLink: nothing to send on (the link is not open).
    NoLink = "no_link",
    /// MAVLink: `udpin` before any peer has spoken.
    NoPeer = "no_peer",
    /// MAVLink: a send failed.
    SendError = "send_error",
    /// MAVLink: the connection could not be opened.
    ConnectError = "connect_error",
    /// MAVLink: a stream transport dropped (reconnecting).
    LinkLost = "link_lost",
    /// MAVLink: a frame that does not decode.
    MavlinkBadFrame = "mavlink_bad_frame",
    /// MAVLink: TIMESYNC requests answered.
    TimesyncAnswered = "timesync_answered",
    /// MAVLink: ATTITUDE_QUATERNION requested from the autopilot.
    AttitudeRequested = "attitude_requested",
    /// MAVLink: HIL_STATE_QUATERNION requested from PX4 SITL.
    TruthRequested = "truth_requested",
    /// MAVLink: an ATTITUDE_QUATERNION with a degenerate quaternion.
    BadAttitudeMessage = "bad_attitude_message",
    /// MAVLink: a HIL_STATE_QUATERNION that must not move the tether.
    BadTruthMessage = "bad_truth_message",
    /// MAVLink: an attitude dropped because the estimator's queue was full.
    InputQueueFull = "input_queue_full",
    /// SITL: a true state dropped because the SITL source's queue was full.
    TruthQueueFull = "truth_queue_full",
    /// A daemon task panicked or was cancelled (logged with its name).
    TaskFailed = "task_failed",
    // Trust and bounded resources (issue 14).
    /// MAVLink, signing on: an unsigned MAVLink 2 frame, refused.
    MavlinkUnsigned = "mavlink_unsigned",
    /// MAVLink, signing on: a MAVLink 1 frame (it cannot be signed), refused.
    MavlinkV1 = "mavlink_version_one",
    /// MAVLink: a signed frame whose signature, link or timestamp the check refused.
    MavlinkBadSignature = "mavlink_bad_signature",
    /// MAVLink: a message from another system (or component) than the autopilot, ignored.
    MavlinkNotAutopilot = "mavlink_not_autopilot",
    /// MAVLink: a message of the autopilot's system before its first heartbeat, ignored.
    MavlinkBeforeAutopilot = "mavlink_before_autopilot",
    /// MAVLink, UDP: a datagram from another address than the link's peer, dropped.
    MavlinkOtherPeer = "mavlink_other_peer",
    /// MAVLink, UDP: the socket failed on receive (retried with back-off).
    MavlinkRecvError = "mavlink_recv_error",
    /// TMS: a UDP datagram longer than the receive buffer, dropped whole.
    TmsOversized = "tms_oversized",
    /// TMS: the serial port failed to open or read (retried with back-off).
    TmsIoError = "tms_io_error",
    /// Plausibility: the base elevation outside the exit guide's range.
    BetaOGuide = "beta_o_guide",
    /// Plausibility: a tether longer than the winch holds, or a position beyond its reach.
    Envelope = "envelope",
    /// Plausibility: an estimate below the ground by more than its σ.
    BelowGround = "below_ground",
    /// Plausibility: a covariance not finite, negative or absurd.
    BadCovariance = "bad_covariance",
    /// Plausibility: a position not finite.
    NonFiniteEstimate = "non_finite_estimate",
    /// Plausibility: held back, a jump off the recent track no drone can make.
    HeldJump = "held_jump",
    // Recording, base angles on the ADC (issue 13).
    /// `--record`: samples written to the recording.
    Recorded = "recorded",
    /// `--record`: a write failed; recording stopped, the estimates went on.
    RecordError = "record_error",
    /// `--record`: the last file allowed was full; recording stopped.
    RecordFull = "record_full",
    /// `--record`: a sample dropped because the recorder's queue was full (live sources).
    RecordQueueFull = "record_queue_full",
    // Live motion capture (issue 13, `[mocap] source`).
    /// Mocap poses taken as the ground truth.
    MocapPoses = "mocap_poses",
    /// A mocap-kind message (ATT_POS_MOCAP, ODOMETRY) from another sender than `[mocap]`'s
    /// (PX4's own ODOMETRY), ignored.
    MocapOtherSender = "mocap_other_sender",
    /// A mocap message that is no pose: a number not finite, a quaternion not a unit one,
    /// an ODOMETRY frame not understood, or a quality of −1 (failed).
    MocapBadPose = "mocap_bad_pose",
    /// A sample without a mocap pose within `[mocap] max_age_ms`: recorded with empty
    /// `gt_*` columns.
    GtMissing = "gt_missing",
}

/// Counters sort by name, so summaries list them alphabetically.
impl Ord for Counter {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.as_str().cmp(other.as_str())
    }
}

impl PartialOrd for Counter {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl std::fmt::Display for Counter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl Counter {
    /// The counter of an estimate whose covariance `check` grew.
    pub fn inflated(check: Check) -> Counter {
        match check {
            Check::Tension => Counter::InflatedTension,
            Check::OverTension => Counter::InflatedOverTension,
            Check::Plane => Counter::InflatedPlane,
            Check::Motion => Counter::InflatedMotion,
            Check::UnderTension => Counter::InflatedUnderTension,
        }
    }
}

/// The pipeline's rejection counts under its reason ([`Rejection::reason`]).
impl From<&Rejection> for Counter {
    fn from(r: &Rejection) -> Self {
        match r {
            Rejection::Catenary(CatenaryError::NonFinite { .. }) => Counter::NonFinite,
            Rejection::Catenary(CatenaryError::NonPositiveLength { .. }) => Counter::BadLength,
            Rejection::Catenary(CatenaryError::Impossible { .. }) => Counter::Impossible,
            Rejection::BadAttitude => Counter::BadAttitude,
            Rejection::Slack { .. } => Counter::Slack,
            Rejection::NonPlanar { .. } => Counter::NonPlanar,
            Rejection::Implausible(i) => match i {
                Implausible::BetaOGuide { .. } => Counter::BetaOGuide,
                Implausible::Envelope { .. } => Counter::Envelope,
                Implausible::BelowGround { .. } => Counter::BelowGround,
                Implausible::BadCovariance { .. } => Counter::BadCovariance,
                Implausible::NonFinite => Counter::NonFiniteEstimate,
                Implausible::Jump { .. } => Counter::HeldJump,
            },
            Rejection::Held { check } => match check {
                Check::Tension => Counter::HeldTension,
                Check::OverTension => Counter::HeldOverTension,
                Check::Plane => Counter::HeldPlane,
                Check::Motion => Counter::HeldMotion,
                Check::UnderTension => Counter::HeldUnderTension,
            },
        }
    }
}

/// Counts by reason (`stale_gimbal`, `slack`, `tms_bad_checksum`, `sent`, …).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Counters {
    /// Count per counter, in name order.
    pub by_reason: BTreeMap<Counter, u64>,
}

impl Counters {
    /// Adds one to `counter`; returns its new count.
    pub fn bump(&mut self, counter: Counter) -> u64 {
        let c = self.by_reason.entry(counter).or_insert(0);
        *c += 1;
        *c
    }
    /// The count of `counter`.
    pub fn get(&self, counter: Counter) -> u64 {
        self.by_reason.get(&counter).copied().unwrap_or(0)
    }
    /// Adds another set of counts.
    pub fn merge(&mut self, other: &Counters) {
        for (k, v) in &other.by_reason {
            *self.by_reason.entry(*k).or_insert(0) += v;
        }
    }
    /// `name=count` pairs, space-separated, by name.
    pub fn summary(&self) -> String {
        let v: Vec<String> = self
            .by_reason
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        v.join(" ")
    }
}

/// At most one log line per reason per interval; reports how many were suppressed.
#[derive(Debug, Clone)]
pub struct RateLimiter {
    /// Minimum interval (s).
    interval_s: f64,
    /// Per counter: last logged time and occurrences since.
    last: BTreeMap<Counter, (f64, u64)>,
}

impl RateLimiter {
    /// A limiter with the given interval (s).
    pub fn new(interval_s: f64) -> Self {
        Self {
            interval_s,
            last: BTreeMap::new(),
        }
    }
    /// `Some(suppressed_since_last_line)` when a line for `reason` may be logged at `now_s`.
    pub fn check(&mut self, reason: Counter, now_s: f64) -> Option<u64> {
        match self.last.get_mut(&reason) {
            Some((t, n)) if now_s - *t < self.interval_s => {
                *n += 1;
                None
            }
            Some((t, n)) => {
                let suppressed = *n;
                *t = now_s;
                *n = 0;
                Some(suppressed)
            }
            None => {
                self.last.insert(reason, (now_s, 0));
                Some(0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const AGES: MaxAges = MaxAges {
        base_s: 0.1,
        gimbal_s: 0.1,
        attitude_s: 0.1,
    };

    fn tether(t_s: f64, base: Option<(f64, f64)>) -> Reading {
        Reading::Tether {
            t_s,
            length_m: 4.0,
            tension_n: Some(3.0),
            base_rad: base,
        }
    }

    #[test]
    fn combines_fresh_parts_and_names_the_stale_one() {
        let mut a = Assembler::new(AGES);
        assert_eq!(
            a.push(tether(0.0, Some((1.0, 0.8)))),
            Assembled::Refused(Counter::StaleGimbal)
        );
        let g = Gimbal {
            a_rad: 0.1,
            b_rad: 0.2,
        };
        assert_eq!(
            a.push(Reading::Gimbal {
                t_s: 0.0,
                gimbal: g
            }),
            Assembled::Updated
        );
        assert_eq!(
            a.push(tether(0.05, Some((1.0, 0.8)))),
            Assembled::Refused(Counter::StaleAttitude)
        );
        a.push(Reading::Attitude {
            t_s: 0.02,
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        let Assembled::Sample {
            sample: s,
            truth_base_m: None,
            note: None,
        } = a.push(tether(0.1, Some((1.0, 0.8))))
        else {
            panic!()
        };
        assert_eq!(
            s.drone,
            DroneSide::Gimbal {
                gimbal: g,
                q_wxyz: [1.0, 0.0, 0.0, 0.0]
            }
        );
        assert_eq!((s.t_s, s.alpha_o_rad, s.length_m), (0.1, 1.0, 4.0));
        // The gimbal is now 0.15 s old.
        assert_eq!(
            a.push(tether(0.15, Some((1.0, 0.8)))),
            Assembled::Refused(Counter::StaleGimbal)
        );
        assert_eq!(
            a.push(tether(0.05, None)),
            Assembled::Refused(Counter::StaleBase)
        );
        a.push(Reading::Base {
            t_s: 0.04,
            alpha_o_rad: 2.0,
            beta_o_rad: 0.5,
        });
        let Assembled::Sample { sample: s, .. } = a.push(tether(0.05, None)) else {
            panic!()
        };
        assert_eq!((s.alpha_o_rad, s.beta_o_rad), (2.0, 0.5));
    }

    /// An assembler with the gimbal and attitude fresh at `t_s`.
    fn primed(a: Assembler, t_s: f64) -> Assembler {
        let mut a = a;
        a.push(Reading::Gimbal {
            t_s,
            gimbal: Gimbal {
                a_rad: 0.1,
                b_rad: 0.2,
            },
        });
        a.push(Reading::Attitude {
            t_s,
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        a
    }

    #[test]
    fn measured_base_attitude_is_paired_by_age_or_falls_back() {
        let rover = BaseAttitude {
            roll_rad: 0.05,
            pitch_rad: -0.02,
        };
        let age = |on_stale| BaseAttitudeAge {
            max_age_s: 0.2,
            on_stale,
        };
        // Without `[rover]`: no measured attitude, nothing counted, even if one arrives.
        let mut a = primed(Assembler::new(AGES), 0.0);
        a.push(Reading::BaseAttitude {
            t_s: 0.0,
            attitude: rover,
        });
        let Assembled::Sample { sample, note, .. } = a.push(tether(0.05, Some((1.0, 0.8)))) else {
            panic!()
        };
        assert_eq!((sample.base_attitude, note), (None, None));
        for policy in [StaleBaseAttitude::Static, StaleBaseAttitude::Refuse] {
            let mut a = primed(Assembler::new(AGES).with_base_attitude(age(policy)), 0.0);
            // None received yet.
            let got = a.push(tether(0.05, Some((1.0, 0.8))));
            match policy {
                StaleBaseAttitude::Static => {
                    let Assembled::Sample { sample, note, .. } = got else {
                        panic!("{got:?}")
                    };
                    assert_eq!(sample.base_attitude, None);
                    assert_eq!(note, Some(Counter::StaleBaseAttitude));
                }
                StaleBaseAttitude::Refuse => {
                    assert_eq!(got, Assembled::Refused(Counter::StaleBaseAttitude))
                }
            }
            // Fresh: paired.
            a.push(Reading::BaseAttitude {
                t_s: 0.01,
                attitude: rover,
            });
            let mut a = primed(a, 0.2);
            let Assembled::Sample { sample, note, .. } = a.push(tether(0.2, Some((1.0, 0.8))))
            else {
                panic!()
            };
            assert_eq!((sample.base_attitude, note), (Some(rover), None));
            // 0.21 s old: stale again.
            let got = a.push(tether(0.22, Some((1.0, 0.8))));
            match got {
                Assembled::Sample { sample, note, .. } => {
                    assert_eq!(policy, StaleBaseAttitude::Static);
                    assert_eq!(sample.base_attitude, None);
                    assert_eq!(note, Some(Counter::StaleBaseAttitude));
                }
                other => assert_eq!(
                    (policy, other),
                    (
                        StaleBaseAttitude::Refuse,
                        Assembled::Refused(Counter::StaleBaseAttitude)
                    )
                ),
            }
        }
    }

    #[test]
    fn rate_limiter_reports_suppressed() {
        let mut r = RateLimiter::new(5.0);
        assert_eq!(r.check(Counter::Slack, 0.0), Some(0));
        assert_eq!(r.check(Counter::Slack, 1.0), None);
        assert_eq!(r.check(Counter::Slack, 2.0), None);
        assert_eq!(r.check(Counter::StaleBase, 2.0), Some(0));
        assert_eq!(r.check(Counter::Slack, 5.0), Some(2));
    }

    #[test]
    fn counter_names_are_unique_snake_case_and_sorted_by_name() {
        let mut names: Vec<&str> = Counter::ALL.iter().map(|c| c.as_str()).collect();
        assert!(names
            .iter()
            .all(|n| !n.is_empty() && n.chars().all(|c| c.is_ascii_lowercase() || c == '_')));
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Counter::ALL.len());
        let mut c = Counters::default();
        c.bump(Counter::Sent);
        c.bump(Counter::Estimates);
        c.bump(Counter::Sent);
        assert_eq!(c.summary(), "estimates=1 sent=2");
    }

    #[test]
    fn rejections_count_under_the_pipeline_reason() {
        let all = [
            Rejection::Catenary(CatenaryError::NonFinite {
                name: "length_m",
                value: f64::NAN,
            }),
            Rejection::Catenary(CatenaryError::NonPositiveLength { length_m: 0.0 }),
            Rejection::Catenary(CatenaryError::Impossible {
                beta_o_rad: 1.0,
                beta_d_rad: 1.0,
                violation_sigma: 9.0,
                limit_sigma: 4.0,
            }),
            Rejection::BadAttitude,
            Rejection::Slack {
                tension_n: 0.1,
                min_n: 0.5,
            },
            Rejection::NonPlanar {
                out_of_plane: 0.3,
                max: 0.1,
            },
        ]
        .into_iter()
        .chain(Check::ALL.map(|check| Rejection::Held { check }));
        for r in all {
            assert_eq!(Counter::from(&r).as_str(), r.reason());
        }
    }
}
