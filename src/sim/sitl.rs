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
/// the arrival of the states. PX4 v1.16's HIL_STATE_QUATERNION stream fills every field
/// but the time (always 0), and SIH runs in real time, so arrival is then the best clock.
/// Its jitter of a few ms only makes the cable's end move in unequal steps, but a stall
/// does more: on a loaded machine (issue 16, a campaign beside five cargo builds) the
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
    /// Arrival on the daemon clock.
    Arrival,
}

/// Longest step of the de-bursted arrival clock, in truth periods (1/[`TRUTH_RATE_HZ`]).
pub const MAX_STEP_PERIODS: f64 = 2.0;
/// Shortest step, in truth periods.
pub const MIN_STEP_PERIODS: f64 = 0.5;

/// Arrival times with bursts spread out (see [`TimeBase`]).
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
    /// Its time stamp is not after the previous one (counter `sitl_truth_not_newer`).
    NotNewer,
    /// The configured duration of PX4 time is over.
    Done,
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
    /// De-bursts arrival times ([`TimeBase::Arrival`]).
    arrival: ArrivalClock,
    /// Simulator time of the last row (s).
    last_t_s: Option<f64>,
    /// Stop after this much PX4 time (s).
    duration_s: Option<f64>,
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
            last_t_s: None,
            duration_s,
        }
    }

    /// Moves the tether's drone end to PX4's state and measures; the row's `gt_m` is the
    /// attachment point in the base frame.
    pub fn step(&mut self, g: &GroundTruth) -> Result<LogRow, Skip> {
        let base = *self.time_base.get_or_insert_with(|| {
            if g.time_usec == 0 {
                tracing::warn!("sitl: PX4 sends HIL_STATE_QUATERNION without time_usec; timing the tether by arrival");
                TimeBase::Arrival
            } else {
                TimeBase::Px4
            }
        });
        let t_g = match base {
            TimeBase::Px4 => g.time_usec as f64 * 1e-6,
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
        let cg = self
            .filter
            .update(t_s, geo_to_ned(geo0, g.geo), g.vel_ned_mps);
        let (p_base, q_base) = self.placement.place(&cg, &g.q_frd_to_ned);
        self.last_t_s = Some(t_s);
        Ok(self.sim.step_to(t_s, p_base, q_base))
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

        // PX4 v1.16: time_usec always 0, so the arrival times the tether.
        let mut s = SitlTether::new(&opts, &cfg, BaseFrame::default(), Some(1.0));
        let a =
            |arrival, alt| GroundTruth::from_mavlink(&truth(0, 473_000_000, alt), arrival).unwrap();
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
}
