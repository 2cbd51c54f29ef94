//! `tetherloc sitl`: the tether estimate closing the loop on a PX4 software-in-the-loop
//! simulator (SIH). The vehicle is PX4's; the tether and its sensors are ours.
//!
//! Per true state from PX4 ([`GroundTruth`], from HIL_STATE_QUATERNION, see below):
//! 1. [`TruthFilter`] smooths PX4's quantised position (1e-7° ≈ 1.1 cm steps) with its
//!    velocity, in two stages so that the tether's end moves with a continuous velocity;
//! 2. [`Placement`] turns the vehicle's centre of gravity and attitude into the tether
//!    attachment point and body attitude in the base frame (the drone starts on the pad,
//!    `[sim] pad_m`, and every later position is the pad plus PX4's displacement);
//! 3. the tether simulator ([`FlightSim::step_to`]) moves its drone end there, keeps the
//!    winch controlling and measures every sensor;
//! 4. the reading goes into **the daemon's own estimator task and MAVLink sink** (the
//!    daemon started with a SITL source, `tetherloc sitl`), which send VISION_POSITION_ESTIMATE
//!    back to PX4 — the link, timesync, rates, `reset_counter` and stale-data rules are
//!    exactly those of `tetherloc run`.
//!
//! Why HIL_STATE_QUATERNION: it is the only ground-truth message PX4 sends over MAVLink
//! (its GROUND_TRUTH stream fills it from the simulator's `*_groundtruth` topics).
//! LOCAL_POSITION_NED, ODOMETRY and ATTITUDE_QUATERNION are EKF2's estimates, which in
//! this loop are driven by our own output: moving the tether with them would let the
//! estimate chase itself. We request message id 115 at 50 Hz once PX4's heartbeat is seen.
//!
//! The attitude the estimator compensates the drone gimbal with is the simulator's
//! attitude measurement (PX4's true attitude plus the simulated attitude error), not
//! EKF2's ATTITUDE_QUATERNION, for the same reason.

use crate::estimator::frames::{quaternion_wxyz, BaseFrame};
use crate::flightlog::LogRow;
use crate::sim::{FlightSim, FlightSpec, Overpull, SimConfig};
use mavlink::dialects::common::HIL_STATE_QUATERNION_DATA;
use nalgebra::{UnitQuaternion, Vector3};

/// MAVLink message id of HIL_STATE_QUATERNION.
pub const HIL_STATE_QUATERNION_ID: u32 = 115;

/// Mean Earth radius used by PX4's local map projection (m).
const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// One true vehicle state from PX4, decoded and checked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundTruth {
    /// PX4's time stamp (µs since boot); PX4 v1.16 leaves it at 0 (see [`TimeBase`]).
    pub time_usec: u64,
    /// Arrival on the daemon clock (s).
    pub arrival_s: f64,
    /// PX4's clock at the arrival (s), estimated by the link from PX4's TIMESYNC requests
    /// ([`Px4Clock`]); `None` when it has none.
    pub px4_s: Option<f64>,
    /// Latitude, longitude (rad) and altitude (m, up).
    pub geo: (f64, f64, f64),
    /// Velocity in NED (m/s).
    pub vel_ned_mps: Vector3<f64>,
    /// Attitude, body FRD → NED.
    pub q_frd_to_ned: UnitQuaternion<f64>,
}

impl GroundTruth {
    /// Decodes HIL_STATE_QUATERNION received at `arrival_s`; `None` for a degenerate
    /// quaternion or a position outside the globe (a message that must not move the tether).
    pub fn from_mavlink(m: &HIL_STATE_QUATERNION_DATA, arrival_s: f64) -> Option<Self> {
        let q = m.attitude_quaternion.map(f64::from);
        let q_frd_to_ned = quaternion_wxyz(q[0], q[1], q[2], q[3])?;
        let lat = f64::from(m.lat) * 1e-7;
        let lon = f64::from(m.lon) * 1e-7;
        if !(lat.abs() <= 90.0 && lon.abs() <= 180.0) || (m.lat == 0 && m.lon == 0) {
            return None;
        }
        Some(Self {
            time_usec: m.time_usec,
            arrival_s,
            px4_s: None,
            geo: (lat.to_radians(), lon.to_radians(), f64::from(m.alt) * 1e-3),
            vel_ned_mps: Vector3::new(
                f64::from(m.vx) * 0.01,
                f64::from(m.vy) * 0.01,
                f64::from(m.vz) * 0.01,
            ),
            q_frd_to_ned,
        })
    }
}

impl GroundTruth {
    /// A recorded true state in PX4's local NED frame (`vehicle_local_position_groundtruth`
    /// and `vehicle_attitude_groundtruth` of a ULog) at PX4 time `t_s`, placed on the globe
    /// around an arbitrary origin so that [`SitlTether::step`] treats it as it treats
    /// HIL_STATE_QUATERNION (the inverse of [`geo_to_ned`]). `None` for a non-finite state.
    pub fn from_local_ned(
        t_s: f64,
        pos_ned_m: Vector3<f64>,
        vel_ned_mps: Vector3<f64>,
        q_frd_to_ned: UnitQuaternion<f64>,
    ) -> Option<Self> {
        let finite = pos_ned_m
            .iter()
            .chain(vel_ned_mps.iter())
            .all(|v| v.is_finite());
        if !(finite && t_s.is_finite() && t_s >= 0.0) {
            return None;
        }
        let (lat0, lon0, alt0) = RECORDED_ORIGIN;
        Some(Self {
            time_usec: (t_s * 1e6).round() as u64,
            arrival_s: t_s,
            px4_s: None,
            geo: (
                lat0 + pos_ned_m.x / EARTH_RADIUS_M,
                lon0 + pos_ned_m.y / (EARTH_RADIUS_M * lat0.cos()),
                alt0 - pos_ned_m.z,
            ),
            vel_ned_mps,
            q_frd_to_ned,
        })
    }
}

/// Where [`GroundTruth::from_local_ned`] puts a recorded flight (rad, rad, m): SIH's
/// default home; any origin gives the same local displacements.
const RECORDED_ORIGIN: (f64, f64, f64) = (0.827_250_437, 0.149_148_945, 488.0);

/// NED displacement (m) of `p` from `origin`, both `(lat rad, lon rad, alt m)`: the
/// equirectangular approximation, exact to well below a millimetre over the tether's
/// few metres.
pub fn geo_to_ned(origin: (f64, f64, f64), p: (f64, f64, f64)) -> Vector3<f64> {
    let (lat0, lon0, alt0) = origin;
    let (lat, lon, alt) = p;
    let mut dlon = lon - lon0;
    if dlon > std::f64::consts::PI {
        dlon -= std::f64::consts::TAU;
    } else if dlon < -std::f64::consts::PI {
        dlon += std::f64::consts::TAU;
    }
    Vector3::new(
        (lat - lat0) * EARTH_RADIUS_M,
        dlon * EARTH_RADIUS_M * lat0.cos(),
        -(alt - alt0),
    )
}

/// Time constant of the low-pass on PX4's velocity that the second stage of
/// [`TruthFilter`] feeds forward (s).
pub const TRUTH_VELOCITY_SMOOTHING_S: f64 = 0.1;
/// Time constant of the second stage of [`TruthFilter`] (s).
pub const TRUTH_SECOND_STAGE_S: f64 = 0.3;

/// Smooths PX4's quantised position with its velocity, in two stages (`τ` > 0; 0 passes
/// the position through).
///
/// 1. `p̂₁ ← p̂₁ + v·dt`, then `p̂₁ ← p̂₁ + (dt/τ)(p − p̂₁)`: with the velocity fed forward a
///    constant-velocity path has no lag, and the 1.1 cm position steps are averaged over
///    about `τ`.
/// 2. The same on `p̂₁`, with time constant [`TRUTH_SECOND_STAGE_S`] and the velocity
///    low-passed over [`TRUTH_VELOCITY_SMOOTHING_S`]: `p̂₂ ← p̂₂ + v̄·dt + (dt/τ₂)(p̂₁ − p̂₂)`.
///
/// Stage 1 alone leaves the tether's end with a velocity that jumps at every sample: PX4's
/// velocity is truncated to 1 cm/s and fed forward as it comes, and `(p − p̂₁)/τ` is a
/// sawtooth of ±0.55 cm/s (at τ = 1 s) at the rate the vehicle crosses the 1.1 cm steps (up
/// to 27 Hz at 0.3 m/s). On a 4 m tether those velocity jumps against a vehicle that does
/// not give way pumped the simulated TMS into its slack-to-6 N whip within two minutes of a
/// recorded 2.5 m circle (sitl/README.md, finding 10; tests/sitl_quantised.rs). Stage 2 makes
/// the end's velocity continuous; under an acceleration `a` it lags stage 1 by
/// `τ₂·τ_v·a` (3 mm at 0.1 m/s²). Pure.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthFilter {
    /// Time constant τ of stage 1 (s); 0 = no smoothing.
    tau_s: f64,
    /// The estimates, `None` before the first update.
    state: Option<Stages>,
}

/// The state of [`TruthFilter`].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stages {
    /// Time of the last update (s).
    t_s: f64,
    /// Stage 1 estimate (m).
    p1: Vector3<f64>,
    /// Stage 2 estimate (m), the output.
    p2: Vector3<f64>,
    /// Low-passed velocity (m/s).
    vbar: Vector3<f64>,
}

impl TruthFilter {
    /// A filter with time constant `tau_s`.
    pub fn new(tau_s: f64) -> Self {
        Self {
            tau_s: tau_s.max(0.0),
            state: None,
        }
    }

    /// Feeds a measured position `p` with velocity `v` at `t_s`; returns the estimate.
    /// A time that does not advance, or a jump of more than 1 s, restarts the filter.
    pub fn update(&mut self, t_s: f64, p: Vector3<f64>, v: Vector3<f64>) -> Vector3<f64> {
        let track = |q: Vector3<f64>, v: Vector3<f64>, target: Vector3<f64>, dt: f64, tau: f64| {
            let pred = q + v * dt;
            pred + (target - pred) * (dt / tau).min(1.0)
        };
        let next = match self.state {
            Some(s) if t_s > s.t_s && t_s - s.t_s <= 1.0 && self.tau_s > 0.0 => {
                let dt = t_s - s.t_s;
                let p1 = track(s.p1, v, p, dt, self.tau_s);
                let vbar = s.vbar + (v - s.vbar) * (dt / TRUTH_VELOCITY_SMOOTHING_S).min(1.0);
                let p2 = track(s.p2, vbar, p1, dt, TRUTH_SECOND_STAGE_S);
                Stages { t_s, p1, p2, vbar }
            }
            _ => Stages {
                t_s,
                p1: p,
                p2: p,
                vbar: v,
            },
        };
        self.state = Some(next);
        next.p2
    }
}

/// Where the drone is in the base frame, given PX4's vehicle state.
#[derive(Debug, Clone, PartialEq)]
pub struct Placement {
    /// Base frame placement in NED (bearing, offset).
    pub frame: BaseFrame,
    /// Attachment point of the tether in body FRD (m), PX4's EKF2_EV_POS_X/Y/Z.
    pub attach_frd_m: Vector3<f64>,
    /// Attachment point of the landed drone in the base frame (m), `[sim] pad_m`.
    pub pad_m: Vector3<f64>,
    /// The attachment point's NED position at the first state (m), set by the first call.
    origin_ned_m: Option<Vector3<f64>>,
}

impl Placement {
    /// A placement; the first state given to [`Placement::place`] is the pad.
    pub fn new(frame: BaseFrame, attach_frd_m: Vector3<f64>, pad_m: Vector3<f64>) -> Self {
        Self {
            frame,
            attach_frd_m,
            pad_m,
            origin_ned_m: None,
        }
    }

    /// Attachment point (m) and body FLU → base attitude for a vehicle whose centre of
    /// gravity is at `cg_ned_m` (relative to any fixed origin) with attitude `q_frd_to_ned`.
    pub fn place(
        &mut self,
        cg_ned_m: &Vector3<f64>,
        q_frd_to_ned: &UnitQuaternion<f64>,
    ) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let attach_ned = cg_ned_m + q_frd_to_ned * self.attach_frd_m;
        let origin = *self.origin_ned_m.get_or_insert(attach_ned);
        let p_base = self.pad_m + self.frame.rotation().transpose() * (attach_ned - origin);
        (p_base, self.frame.attitude_from_px4(q_frd_to_ned))
    }
}

/// Rate at which HIL_STATE_QUATERNION is requested from PX4 SITL (Hz).
pub const TRUTH_RATE_HZ: f64 = 50.0;

/// Which clock times the simulated tether: PX4's `time_usec` when it carries one, else
/// PX4's clock estimated from its TIMESYNC requests ([`Px4Clock`]), else (a link without
/// TIMESYNC) the arrival of the states. PX4 v1.16's HIL_STATE_QUATERNION stream fills
/// every field but the time (always 0).
///
/// Why not the arrival: the vehicle moves in PX4's time, which in lockstep SITL runs at
/// 0.6–1.0 × the wall clock, varying with the machine's load. Timed by arrival, the
/// simulated tether felt every frequency of the vehicle's motion lowered by that ratio,
/// and on a 3 m tether that decides how hard the vehicle excites the tether's first
/// transverse mode (≈ 2.1 Hz): one recorded flight of the 2.5 m triangle at 3 m, replayed
/// offline with its states timed by arrival (PX4 at 0.98 × real time), gave 11.1 cm RMSE
/// and 1,169 estimates held back (`held_tension`); the same states timed by PX4's clock
/// 6.2 cm and 359 (sitl/README.md, finding 14). The tether must feel the vehicle's motion
/// at the vehicle's own frequencies, whatever the machine's load.
///
/// The times are de-bursted on any clock but `time_usec` ([`ArrivalClock`]). A stall
/// does more than jitter: on a loaded machine (issue 16, a campaign beside five cargo builds) the
/// daemon was off the CPU for 0.64 s and then read 32 queued states within a millisecond,
/// so the cable's end jumped 0.2 m in no time, the simulated tether whipped, and the
/// estimates after the gap were decimetres off. So arrival times are de-bursted
/// ([`ArrivalClock`]): a state is never timed more than [`MAX_STEP_PERIODS`] periods after
/// the previous one, nor less than [`MIN_STEP_PERIODS`]; after a stall the tether's clock
/// lags the arrivals and catches up at one period per state, its estimates are late (the
/// daemon drops those older than `max_latency_ms` when due, and counts them) instead of
/// wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeBase {
    /// PX4's `time_usec`.
    Px4,
    /// PX4's clock at the arrival, from its TIMESYNC requests ([`GroundTruth::px4_s`]).
    Timesync,
    /// Arrival on the daemon clock.
    Arrival,
}

/// How long the tether waits for PX4's clock ([`Px4Clock`]) after the first unstamped
/// state before it times the states by their arrival instead (s of arrival).
pub const CLOCK_WAIT_S: f64 = 2.0;

/// How far back [`Px4Clock`] looks for its rate (s).
pub const PX4_CLOCK_WINDOW_S: f64 = 2.0;
/// A PX4 clock whose last TIMESYNC request is older than this is lost (s).
pub const PX4_CLOCK_STALE_S: f64 = 3.0;

/// PX4's clock at a time on the daemon clock, from PX4's TIMESYNC requests: each carries
/// PX4's time when sent (`ts1`, ns), PX4 sends them at 10 Hz on an onboard link, and
/// each is timed by its arrival. A true state arriving at `a` was sent at about
/// `ts1 + r·(a − a_last)`, from the last request (`a_last`) and PX4's rate `r` against the
/// daemon clock: the median slope between the requests of the last
/// [`PX4_CLOCK_WINDOW_S`] at least half of it apart (1 before they span that), bounded to
/// 0.2–2, so that one late request does not bend it. States and requests that waited
/// together (a daemon off the CPU) keep PX4's spacing: the request's `ts1` is when they
/// were sent, not when they were read. Pure.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Px4Clock {
    /// (arrival s, PX4 s) of the recent requests, oldest first.
    pairs: std::collections::VecDeque<(f64, f64)>,
    /// PX4's rate against the daemon clock, from `pairs`.
    rate: Option<f64>,
}

impl Px4Clock {
    /// A TIMESYNC request with PX4's time `px4_s` arrived at `arrival_s`. PX4's time
    /// going backwards (a reboot) starts over.
    pub fn observe(&mut self, arrival_s: f64, px4_s: f64) {
        if !(arrival_s.is_finite() && px4_s.is_finite()) {
            return;
        }
        if self
            .pairs
            .back()
            .is_some_and(|&(a, p)| px4_s < p || arrival_s < a)
        {
            self.pairs.clear();
            self.rate = None;
        }
        self.pairs.push_back((arrival_s, px4_s));
        while self
            .pairs
            .front()
            .is_some_and(|&(a, _)| a < arrival_s - PX4_CLOCK_WINDOW_S)
        {
            self.pairs.pop_front();
        }
        let mut slopes: Vec<f64> = Vec::new();
        for (i, &(a0, p0)) in self.pairs.iter().enumerate() {
            for &(a1, p1) in self.pairs.iter().skip(i + 1) {
                if a1 - a0 >= 0.5 * PX4_CLOCK_WINDOW_S {
                    slopes.push((p1 - p0) / (a1 - a0));
                }
            }
        }
        slopes.sort_by(f64::total_cmp);
        self.rate = slopes
            .get(slopes.len() / 2)
            .map(|r| r.clamp(0.2, 2.0))
            .or(self.rate);
    }

    /// PX4's rate against the daemon clock (1 until known).
    fn rate(&self) -> f64 {
        self.rate.unwrap_or(1.0)
    }

    /// PX4's time at `arrival_s` (s); `None` before the first request or when the last
    /// one is older than [`PX4_CLOCK_STALE_S`].
    pub fn at(&self, arrival_s: f64) -> Option<f64> {
        let &(a, p) = self.pairs.back()?;
        if arrival_s - a > PX4_CLOCK_STALE_S {
            return None;
        }
        Some(p + self.rate() * (arrival_s - a))
    }
}

/// Longest step of the de-bursted arrival clock, in truth periods (1/[`TRUTH_RATE_HZ`]).
pub const MAX_STEP_PERIODS: f64 = 2.0;
/// Shortest step, in truth periods.
pub const MIN_STEP_PERIODS: f64 = 0.5;

/// Times with bursts spread out (see [`TimeBase`]): of arrival, or of PX4's clock
/// estimated at the arrival.
#[derive(Debug, Clone, Copy, Default)]
pub struct ArrivalClock {
    /// The last time given (s).
    last_s: Option<f64>,
}

impl ArrivalClock {
    /// The time of a state that arrived at `arrival_s`: the arrival, bounded to between
    /// [`MIN_STEP_PERIODS`] and [`MAX_STEP_PERIODS`] truth periods after the previous
    /// state. A gap of more than a second restarts it at the arrival.
    pub fn time(&mut self, arrival_s: f64) -> f64 {
        let period = 1.0 / TRUTH_RATE_HZ;
        let t = match self.last_s {
            Some(l) if arrival_s - l <= 1.0 => arrival_s
                .min(l + MAX_STEP_PERIODS * period)
                .max(l + MIN_STEP_PERIODS * period),
            _ => arrival_s,
        };
        self.last_s = Some(t);
        t
    }
}

/// Why a true state was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skip {
    /// Its time stamp is not after the previous one (counter `truth_not_newer`).
    NotNewer,
    /// The configured duration of PX4 time is over.
    Done,
    /// Unstamped, and no PX4 clock yet: waiting up to [`CLOCK_WAIT_S`] for PX4's
    /// TIMESYNC requests (counter `truth_no_clock`).
    NoClock,
}

/// The SITL source's state: PX4 truth in, a simulated sensor row out. Pure apart from
/// the simulator's own (seeded) randomness.
#[derive(Debug, Clone)]
pub struct SitlTether {
    /// The tether simulator; its drone end is driven from outside.
    sim: FlightSim,
    /// Smoothing of PX4's position.
    filter: TruthFilter,
    /// PX4 → base frame.
    placement: Placement,
    /// First state: its time (s, on the chosen [`TimeBase`]), geodetic origin, and the
    /// simulator's time then (s).
    start: Option<(f64, (f64, f64, f64), f64)>,
    /// Chosen at the first state.
    time_base: Option<TimeBase>,
    /// De-bursts the times of [`TimeBase::Arrival`] and [`TimeBase::Timesync`].
    arrival: ArrivalClock,
    /// Arrival of the first unstamped state (s), while waiting for PX4's clock.
    waiting_since_s: Option<f64>,
    /// [`TimeBase::Timesync`]: the last state's (arrival, PX4 time), to carry the clock on
    /// from the arrival if PX4's clock is lost.
    last_px4: Option<(f64, f64)>,
    /// Simulator time of the last row (s).
    last_t_s: Option<f64>,
    /// Stop after this much PX4 time (s).
    duration_s: Option<f64>,
    /// The last state used, as the coupling saw it.
    used: Option<UsedTruth>,
}

/// Header of the truth CSV that `tetherloc sitl --truth` reads and `--record-truth`
/// writes; the last column is optional on reading.
pub const TRUTH_CSV_HEADER: &str = "t_s,n_m,e_m,d_m,vn_mps,ve_mps,vd_mps,qw,qx,qy,qz,arrival_s";

/// One true state as [`SitlTether::step`] used it: the time on the coupling's clock
/// ([`TimeBase`], de-bursted arrival for PX4 v1.16), PX4's position as sent (unsmoothed,
/// NED from the first state), velocity and attitude, and the state's raw arrival. Its
/// [`UsedTruth::csv_line`] read back by `tetherloc sitl --truth` drives the coupling with
/// exactly these inputs, so a live flight's tether can be replayed offline (finding 14).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UsedTruth {
    /// The coupling's time (s).
    pub t_s: f64,
    /// Position, NED from the first state (m).
    pub ned_m: Vector3<f64>,
    /// Velocity, NED (m/s).
    pub vel_ned_mps: Vector3<f64>,
    /// Attitude, body FRD → NED.
    pub q_frd_to_ned: UnitQuaternion<f64>,
    /// Arrival on the daemon clock (s), before de-bursting.
    pub arrival_s: f64,
}

impl UsedTruth {
    /// One line of [`TRUTH_CSV_HEADER`], without the newline; every number round-trips.
    pub fn csv_line(&self) -> String {
        let q = self.q_frd_to_ned.quaternion();
        let v = [
            self.t_s,
            self.ned_m.x,
            self.ned_m.y,
            self.ned_m.z,
            self.vel_ned_mps.x,
            self.vel_ned_mps.y,
            self.vel_ned_mps.z,
            q.w,
            q.i,
            q.j,
            q.k,
            self.arrival_s,
        ];
        v.map(|x| x.to_string()).join(",")
    }

    /// Parses a line of [`TRUTH_CSV_HEADER`] (11 or 12 numbers; a missing `arrival_s` is
    /// `t_s`). `None` for anything else, a non-unit quaternion or a non-finite state.
    pub fn parse_csv(line: &str) -> Option<Self> {
        let v: Vec<f64> = line
            .split(',')
            .map(|c| c.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .ok()?;
        let (head, arrival) = match v.len() {
            11 => (&v[..], v[0]),
            12 => (&v[..11], v[11]),
            _ => return None,
        };
        let [t, n, e, d, vn, ve, vd, qw, qx, qy, qz]: [f64; 11] = head.try_into().ok()?;
        let q_frd_to_ned = quaternion_wxyz(qw, qx, qy, qz)?;
        let s = Self {
            t_s: t,
            ned_m: Vector3::new(n, e, d),
            vel_ned_mps: Vector3::new(vn, ve, vd),
            q_frd_to_ned,
            arrival_s: arrival,
        };
        let finite = [t, n, e, d, vn, ve, vd, arrival]
            .iter()
            .all(|x| x.is_finite());
        (finite && t >= 0.0).then_some(s)
    }

    /// The state for [`SitlTether::step`] (see [`GroundTruth::from_local_ned`]).
    pub fn ground_truth(&self) -> Option<GroundTruth> {
        GroundTruth::from_local_ned(self.t_s, self.ned_m, self.vel_ned_mps, self.q_frd_to_ned)
    }
}

/// Default time constant of the truth smoothing (s). PX4 v1.16 sends the vehicle's
/// position truncated to 1e-7° (1.1 cm north, 0.75 cm east at SIH's home) and 1 mm, its
/// velocity to 1 cm/s: fed through unsmoothed, or at 0.2 s, the steps set the simulated
/// TMS on a 4 m tether into its slack-to-6 N whip, which the unquantised truth of the same
/// flights does not (three recorded flights of the 2.5 m circle, quantised as sent; one of
/// them is tests/sitl_quantised.rs). At 0.5 s one of the three still whipped, at 1.0 s
/// none. With the velocity fed forward the smoothed path lags PX4's unquantised truth by
/// the velocity's truncation (at most 1 cm/s · τ): 8.8 mm RMS at 1.0 s against 7.4 mm at
/// 0.5 s and 6.7 mm at 0.2 s, most of it the first state's own quantisation. The second
/// stage of [`TruthFilter`] adds about a millimetre (10.1 against 8.9 mm on the recorded
/// flight of tests/sitl_quantised.rs's whip test).
pub const DEFAULT_SMOOTHING_S: f64 = 1.0;

/// What `tetherloc sitl` simulates around PX4's vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct SitlOptions {
    /// Seed and gravity of the tether simulator (shape options are unused: PX4 flies).
    pub spec: FlightSpec,
    /// Tether attachment point in body FRD (m).
    pub attach_frd_m: Vector3<f64>,
    /// Time constant of the truth smoothing (s).
    pub smoothing_s: f64,
}

impl SitlTether {
    /// Sets up the tether with the drone on the pad.
    pub fn new(
        opts: &SitlOptions,
        sim_cfg: &SimConfig,
        frame: BaseFrame,
        duration_s: Option<f64>,
    ) -> Self {
        Self {
            sim: FlightSim::new(&opts.spec, sim_cfg),
            filter: TruthFilter::new(opts.smoothing_s),
            placement: Placement::new(frame, opts.attach_frd_m, Vector3::from(sim_cfg.pad_m)),
            start: None,
            time_base: None,
            arrival: ArrivalClock::default(),
            waiting_since_s: None,
            last_px4: None,
            last_t_s: None,
            duration_s,
            used: None,
        }
    }

    /// Moves the tether's drone end to PX4's state and measures; the row's `gt_m` is the
    /// attachment point in the base frame.
    pub fn step(&mut self, g: &GroundTruth) -> Result<LogRow, Skip> {
        let base = match self.time_base {
            Some(b) => b,
            None => {
                let b = if g.time_usec != 0 {
                    TimeBase::Px4
                } else if g.px4_s.is_some() {
                    tracing::info!("sitl: PX4 sends HIL_STATE_QUATERNION without time_usec; timing the tether by PX4's clock from its TIMESYNC requests");
                    TimeBase::Timesync
                } else if g.arrival_s - *self.waiting_since_s.get_or_insert(g.arrival_s)
                    < CLOCK_WAIT_S
                {
                    return Err(Skip::NoClock);
                } else {
                    tracing::warn!("sitl: PX4 sends HIL_STATE_QUATERNION without time_usec, and no TIMESYNC requests; timing the tether by arrival (the tether then feels the vehicle's motion at the wrong frequencies when PX4's clock is not real time)");
                    TimeBase::Arrival
                };
                self.time_base = Some(b);
                b
            }
        };
        let t_g = match base {
            TimeBase::Px4 => g.time_usec as f64 * 1e-6,
            TimeBase::Timesync => {
                let raw = match (g.px4_s, self.last_px4) {
                    (Some(p), _) => p,
                    // PX4's clock lost: carry it on by the arrivals.
                    (None, Some((a, p))) => p + (g.arrival_s - a),
                    (None, None) => g.arrival_s,
                };
                self.last_px4 = Some((g.arrival_s, raw));
                self.arrival.time(raw)
            }
            TimeBase::Arrival => self.arrival.time(g.arrival_s),
        };
        let (u0, geo0, t0) = *self.start.get_or_insert((t_g, g.geo, self.sim.time_s()));
        if t_g < u0 {
            return Err(Skip::NotNewer);
        }
        let since_s = t_g - u0;
        if self.duration_s.is_some_and(|d| since_s > d) {
            return Err(Skip::Done);
        }
        let t_s = t0 + since_s;
        if self.last_t_s.is_some_and(|l| t_s <= l) {
            return Err(Skip::NotNewer);
        }
        let ned_m = geo_to_ned(geo0, g.geo);
        self.used = Some(UsedTruth {
            t_s: t_g,
            ned_m,
            vel_ned_mps: g.vel_ned_mps,
            q_frd_to_ned: g.q_frd_to_ned,
            arrival_s: g.arrival_s,
        });
        let cg = self.filter.update(t_s, ned_m, g.vel_ned_mps);
        let (p_base, q_base) = self.placement.place(&cg, &g.q_frd_to_ned);
        self.last_t_s = Some(t_s);
        Ok(self.sim.step_to(t_s, p_base, q_base))
    }

    /// The state the last successful [`SitlTether::step`] used (`None` before one).
    pub fn used(&self) -> Option<&UsedTruth> {
        self.used.as_ref()
    }

    /// `Some` when, after the last step, the simulated tether pulls on the vehicle harder
    /// than a vehicle of `[sim.drone]` could pull against it: PX4's SIH vehicle does not
    /// feel the tether, so it can drag the tether's end where a real one could not go
    /// (faster than the winch pays out). The readings then are of an unphysical world.
    pub fn overpull(&self) -> Option<Overpull> {
        self.sim.overpull()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_after_a_stall_is_spread_out_and_caught_up() {
        let mut c = ArrivalClock::default();
        let p = 1.0 / TRUTH_RATE_HZ;
        let mut t = Vec::new();
        for k in 0..10 {
            t.push(c.time(k as f64 * p));
        }
        // A 0.64 s stall, then the 32 queued states within a millisecond, then normal.
        for k in 0..32 {
            t.push(c.time(9.0 * p + 0.64 + k as f64 * 3e-5));
        }
        for k in 1..=40 {
            t.push(c.time(9.0 * p + 0.64 + k as f64 * p));
        }
        assert_eq!(
            &t[..10],
            &(0..10).map(|k| k as f64 * p).collect::<Vec<_>>()[..]
        );
        for w in t.windows(2) {
            let d = w[1] - w[0];
            assert!(d >= 0.5 * p - 1e-12 && d <= 2.0 * p + 1e-12, "step {d}");
        }
        // Caught up with the arrivals by the end.
        let last_arrival = 9.0 * p + 0.64 + 40.0 * p;
        assert!((t.last().unwrap() - last_arrival).abs() < 1e-9);
        // A gap of more than a second restarts at the arrival.
        assert_eq!(c.time(last_arrival + 5.0), last_arrival + 5.0);
    }

    fn near(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b}");
    }

    fn near_v(a: Vector3<f64>, b: Vector3<f64>, tol: f64) {
        assert!((a - b).norm() <= tol, "{a:?} vs {b:?}");
    }

    #[test]
    fn geodetic_displacement_is_ned() {
        let o = (47.0f64.to_radians(), 8.0f64.to_radians(), 500.0);
        // 1e-5° of latitude north, 1e-5° of longitude east, 2 m up.
        let p = (
            o.0 + 1e-5f64.to_radians(),
            o.1 + 1e-5f64.to_radians(),
            502.0,
        );
        let d = geo_to_ned(o, p);
        near(d.x, 1.1119, 1e-3);
        near(d.y, 1.1119 * 47f64.to_radians().cos(), 1e-3);
        near(d.z, -2.0, 1e-12);
        // Across the antimeridian.
        let a = (0.0, 179.99999f64.to_radians(), 0.0);
        let b = (0.0, (-179.99999f64).to_radians(), 0.0);
        near(geo_to_ned(a, b).y, 2.0 * 1.1119, 1e-3);
    }

    #[test]
    fn filter_follows_constant_velocity_without_lag_and_averages_steps() {
        let mut f = TruthFilter::new(0.2);
        let v = Vector3::new(0.2, 0.0, 0.0);
        let q = 0.0111; // PX4's position step (m)
        let mut worst_raw: f64 = 0.0;
        let mut worst: f64 = 0.0;
        for k in 0..500 {
            let t = k as f64 * 0.02;
            let truth = 0.2 * t;
            let measured = (truth / q).round() * q;
            let e = f.update(t, Vector3::new(measured, 0.0, 0.0), v).x - truth;
            if k > 50 {
                worst = worst.max(e.abs());
                worst_raw = worst_raw.max((measured - truth).abs());
            }
        }
        assert!(worst_raw > 0.005, "{worst_raw}");
        assert!(
            worst < 0.5 * worst_raw,
            "filtered {worst} vs raw {worst_raw}"
        );
        // A time jump restarts it at the measurement.
        let p = Vector3::new(5.0, 1.0, 0.0);
        assert_eq!(f.update(100.0, p, v), p);
        assert_eq!(f.update(99.0, p * 2.0, v), p * 2.0);
    }

    /// The root cause of the whip of finding 10: fed PX4's truncated position and velocity,
    /// stage 1 alone moves the tether's end with a velocity that jumps at every sample.
    #[test]
    fn the_second_stage_makes_the_ends_velocity_continuous_without_lag() {
        let (qn, qv, dt, tau) = (0.0111, 0.01, 0.02, 1.0);
        let trunc = |x: f64, q: f64| (x / q).trunc() * q;
        // A 2.5 m circle at 0.3 m/s, as PX4 sends it.
        let (r, w) = (2.5, 0.3 / 2.5);
        let mut f = TruthFilter::new(tau);
        // (truth, two stages, stage 1 alone as the filter was) per sample.
        let mut rows: Vec<[Vector3<f64>; 3]> = Vec::new();
        for k in 0..3000 {
            let t = k as f64 * dt;
            let truth = Vector3::new(r * (w * t).cos(), r * (w * t).sin(), -3.0);
            let vel = Vector3::new(-r * w * (w * t).sin(), r * w * (w * t).cos(), 0.0);
            let p = truth.map(|x| trunc(x, qn));
            let v = vel.map(|x| trunc(x, qv));
            let o1 = match rows.last() {
                Some(last) => {
                    let pred = last[2] + v * dt;
                    pred + (p - pred) * (dt / tau)
                }
                None => p,
            };
            rows.push([truth, f.update(t, p, v), o1]);
        }
        // Change of the finite-difference velocity from one sample to the next, after 10 s.
        let (mut jump2, mut jump1, mut err2, mut err1, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for x in rows[500..].windows(3) {
            let jump = |i: usize| ((x[2][i] - x[1][i]) - (x[1][i] - x[0][i])) / dt;
            jump2 += jump(1).norm_squared();
            jump1 += jump(2).norm_squared();
            err2 += (x[2][1] - x[2][0]).norm_squared();
            err1 += (x[2][2] - x[2][0]).norm_squared();
            n += 1.0;
        }
        let rms = |x: f64| (x / n).sqrt();
        let (jump2, jump1, err2, err1) = (rms(jump2), rms(jump1), rms(err2), rms(err1));
        eprintln!("velocity jump per sample {jump1} / {jump2} m/s, error {err1} / {err2} m");
        // Measured: 0.76 cm/s of velocity jump per sample with stage 1 alone, 0.12 with both.
        assert!(jump1 > 0.003, "stage 1 alone: {jump1} m/s per sample");
        assert!(
            jump2 < 0.25 * jump1,
            "two stages {jump2} against {jump1} m/s per sample"
        );
        // The truncation's bias is both filters' (about 8 mm); the second stage's lag on the
        // circle adds about a millimetre.
        assert!(
            err2 < err1 + 0.002,
            "two stages {err2} against {err1} m from the truth"
        );
    }

    #[test]
    fn placement_starts_on_the_pad_and_adds_the_lever_arm() {
        let frame = BaseFrame {
            psi_rad: 90f64.to_radians(),
            offset_ned_m: Vector3::new(1.0, 2.0, 0.0),
        };
        let pad = Vector3::new(0.1, 0.0, 0.3);
        let mut p = Placement::new(frame, Vector3::new(0.0, 0.0, 0.1), pad);
        let level = UnitQuaternion::identity();
        let (a, _) = p.place(&Vector3::new(7.0, -3.0, 0.0), &level);
        near_v(a, pad, 1e-12);
        // 1 m north and 2 m up, level: base x points east (psi 90°), so north is base +y
        // (N = x cos psi + y sin psi = y).
        let (b, q) = p.place(&Vector3::new(8.0, -3.0, -2.0), &level);
        near_v(b, pad + Vector3::new(0.0, 1.0, 2.0), 1e-12);
        near_v(
            frame.point_to_ned(&b) - frame.point_to_ned(&a),
            Vector3::new(1.0, 0.0, -2.0),
            1e-12,
        );
        // FLU z of a level drone is up in the base frame.
        near_v(q * Vector3::z(), Vector3::z(), 1e-12);
        // Rolled by 90° (right wing down): the belly faces west, so the attachment point
        // moves from 0.1 m below the CG to 0.1 m west of it.
        let roll = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 90f64.to_radians());
        let (c, _) = p.place(&Vector3::new(8.0, -3.0, -2.0), &roll);
        near_v(
            frame.point_to_ned(&c) - frame.point_to_ned(&b),
            Vector3::new(0.0, -0.1, -0.1),
            1e-12,
        );
    }

    fn truth(usec: u64, lat_e7: i32, alt_mm: i32) -> HIL_STATE_QUATERNION_DATA {
        HIL_STATE_QUATERNION_DATA {
            time_usec: usec,
            attitude_quaternion: [1.0, 0.0, 0.0, 0.0],
            lat: lat_e7,
            lon: 85_000_000,
            alt: alt_mm,
            ..Default::default()
        }
    }

    #[test]
    fn a_recorded_live_coupling_replays_input_for_input() {
        // A live run timed by arrival (time_usec 0), with jitter and a burst: its recorded
        // states, read back as `--truth` lines, must drive a fresh tether to the same rows.
        let opts = SitlOptions {
            spec: FlightSpec {
                seed: 3,
                ..FlightSpec::default()
            },
            attach_frd_m: Vector3::new(0.0, 0.0, 0.1),
            smoothing_s: 1.0,
        };
        let cfg = SimConfig::default();
        let mut live = SitlTether::new(&opts, &cfg, BaseFrame::default(), None);
        let (mut rows, mut lines) = (Vec::new(), Vec::new());
        for k in 0..400u32 {
            let burst = (200..210).contains(&k);
            let arrival = 7.0
                + 0.02 * f64::from(k)
                + if burst { -0.1 } else { 0.0 }
                + 0.003 * f64::from(k % 3);
            let mut m = truth(0, 473_000_000 + (k as i32) * 2, 500_000 + (k as i32) * 6);
            m.vx = 22;
            m.vz = -30;
            m.attitude_quaternion = [0.999, 0.02, -0.03, 0.01];
            // PX4's clock at 0.9 × the daemon's (lockstep on a busy machine).
            let g = GroundTruth {
                px4_s: Some(0.9 * (arrival - 7.0) + 100.0),
                ..GroundTruth::from_mavlink(&m, arrival).unwrap()
            };
            if let Ok(row) = live.step(&g) {
                rows.push(row);
                lines.push(live.used().unwrap().csv_line());
            }
        }
        assert!(rows.len() > 390, "{}", rows.len());
        let header: Vec<&str> = TRUTH_CSV_HEADER.split(',').collect();
        assert_eq!(lines[0].split(',').count(), header.len());
        let mut again = SitlTether::new(&opts, &cfg, BaseFrame::default(), None);
        for (line, row) in lines.iter().zip(&rows) {
            let used = UsedTruth::parse_csv(line).unwrap();
            let replayed = again.step(&used.ground_truth().unwrap()).unwrap();
            near_v(
                Vector3::from(replayed.gt_m.unwrap()),
                Vector3::from(row.gt_m.unwrap()),
                1e-6,
            );
            near(replayed.t_s, row.t_s, 2e-6);
            near(replayed.length_m, row.length_m, 1e-6);
            near(replayed.tension_n.unwrap(), row.tension_n.unwrap(), 1e-3);
        }
        // The ULog's 11 columns still read; anything else does not.
        let eleven: Vec<&str> = lines[5].split(',').take(11).collect();
        let u = UsedTruth::parse_csv(&eleven.join(",")).unwrap();
        assert_eq!(u.arrival_s, u.t_s);
        assert!(UsedTruth::parse_csv(&eleven[..10].join(",")).is_none());
        assert!(UsedTruth::parse_csv(&lines[5].replacen(',', ",NaN,", 1)).is_none());
        let nan_t = format!("NaN{}", &lines[5][lines[5].find(',').unwrap()..]);
        assert!(UsedTruth::parse_csv(&nan_t).is_none());
    }

    #[test]
    fn bad_states_are_refused_and_time_must_advance() {
        assert!(GroundTruth::from_mavlink(&HIL_STATE_QUATERNION_DATA::default(), 0.0).is_none());
        let mut t = truth(1, 473_000_000, 500_000);
        t.attitude_quaternion = [0.0; 4];
        assert!(GroundTruth::from_mavlink(&t, 0.0).is_none());
        t = truth(1, 999_000_000, 500_000);
        assert!(GroundTruth::from_mavlink(&t, 0.0).is_none());

        let opts = SitlOptions {
            spec: FlightSpec {
                seed: 1,
                ..FlightSpec::default()
            },
            attach_frd_m: Vector3::new(0.0, 0.0, 0.1),
            smoothing_s: 0.2,
        };
        let cfg = SimConfig::default();
        let mut s = SitlTether::new(&opts, &cfg, BaseFrame::default(), Some(1.0));
        let g = |u, alt| GroundTruth::from_mavlink(&truth(u, 473_000_000, alt), 99.0).unwrap();
        let first = s.step(&g(5_000_000, 500_000)).unwrap();
        near_v(
            Vector3::from(first.gt_m.unwrap()),
            Vector3::from(cfg.pad_m),
            1e-9,
        );
        assert_eq!(s.step(&g(5_000_000, 500_000)), Err(Skip::NotNewer));
        assert_eq!(s.step(&g(4_000_000, 500_000)), Err(Skip::NotNewer));
        let up = s.step(&g(5_020_000, 500_004)).unwrap();
        assert!(up.gt_m.unwrap()[2] > cfg.pad_m[2]);
        assert!(up.length_m.is_finite() && up.alpha_o_rad.is_finite());
        assert_eq!(s.step(&g(6_100_000, 500_004)), Err(Skip::Done));

        // PX4 v1.16: time_usec always 0. Without PX4's clock (no TIMESYNC requests) the
        // tether waits CLOCK_WAIT_S for it, then the arrival times it.
        let mut s = SitlTether::new(&opts, &cfg, BaseFrame::default(), Some(1.0));
        let a =
            |arrival, alt| GroundTruth::from_mavlink(&truth(0, 473_000_000, alt), arrival).unwrap();
        assert_eq!(s.step(&a(1.0, 500_000)), Err(Skip::NoClock));
        assert_eq!(s.step(&a(2.9, 500_000)), Err(Skip::NoClock));
        let t0 = s.step(&a(3.0, 500_000)).unwrap().t_s;
        // Two states arriving together are a burst: the second is timed half a truth
        // period later (ArrivalClock).
        let again = s.step(&a(3.0, 500_000)).unwrap();
        assert!((again.t_s - t0 - 0.5 / TRUTH_RATE_HZ).abs() < 1e-9);
        let mut up = again;
        for k in 1..=25 {
            up = s.step(&a(3.0 + k as f64 * 0.02, 500_100)).unwrap();
        }
        assert!(
            (up.t_s - first.t_s - 0.5).abs() < 1e-6,
            "{} {}",
            up.t_s,
            first.t_s
        );
        // 0.5 s after a 10 cm step up (truth smoothing 0.2 s, then the second stage).
        assert!(up.gt_m.unwrap()[2] > cfg.pad_m[2] + 0.05);
        assert_eq!(s.step(&a(5.0, 500_100)), Err(Skip::Done));
    }

    #[test]
    fn px4s_clock_follows_its_rate_and_a_late_request_does_not_bend_it() {
        let mut c = Px4Clock::default();
        assert_eq!(c.at(1.0), None);
        // PX4 at 0.8 × the daemon clock, a request every 0.1 s, 0.5 ms in transit.
        for k in 0..30 {
            let a = 10.0 + 0.1 * f64::from(k);
            c.observe(a + 0.0005, 50.0 + 0.8 * (a - 10.0));
        }
        let truth = |a: f64| 50.0 + 0.8 * (a - 10.0);
        for a in [12.95, 13.0, 13.05] {
            near(c.at(a).unwrap(), truth(a), 1e-3);
        }
        // A request that waited 0.3 s (the daemon off the CPU): the states read with it
        // were sent about when it was, and the rate does not bend.
        c.observe(13.3, truth(13.0));
        near(c.at(13.3).unwrap(), truth(13.0), 1e-3);
        near(c.rate(), 0.8, 1e-3);
        c.observe(13.4 + 0.0005, truth(13.4));
        near(c.at(13.45).unwrap(), truth(13.45), 1e-3);
        // Lost after PX4_CLOCK_STALE_S without a request.
        assert!(c.at(13.4 + PX4_CLOCK_STALE_S + 0.1).is_none());
        // PX4's clock going back (a reboot) starts over: rate 1 until it has a span.
        c.observe(14.0, 0.5);
        near(c.at(14.2).unwrap(), 0.7, 1e-9);
        // Rejects non-finite input.
        c.observe(f64::NAN, 1.0);
        near(c.at(14.2).unwrap(), 0.7, 1e-9);
    }

    #[test]
    fn unstamped_states_are_timed_by_px4s_clock_not_their_arrival() {
        let opts = SitlOptions {
            spec: FlightSpec::default(),
            attach_frd_m: Vector3::new(0.0, 0.0, 0.1),
            smoothing_s: 1.0,
        };
        let cfg = SimConfig::default();
        let mut s = SitlTether::new(&opts, &cfg, BaseFrame::default(), None);
        // A state every 20 ms of PX4 time, arriving every 25 ms (PX4 at 0.8 × real time).
        let mut times = Vec::new();
        for k in 0..100u32 {
            let arrival = 5.0 + 0.025 * f64::from(k);
            let g = GroundTruth {
                px4_s: Some(40.0 + 0.02 * f64::from(k)),
                ..GroundTruth::from_mavlink(&truth(0, 473_000_000, 500_000), arrival).unwrap()
            };
            times.push(s.step(&g).unwrap().t_s);
        }
        for w in times.windows(2) {
            near(w[1] - w[0], 0.02, 1e-6);
        }
        // PX4's clock lost: carried on by the arrivals.
        let g = GroundTruth {
            px4_s: None,
            ..GroundTruth::from_mavlink(&truth(0, 473_000_000, 500_000), 5.0 + 2.5).unwrap()
        };
        near(s.step(&g).unwrap().t_s - times[99], 0.025, 1e-6);
    }
}
