//! The tether simulator (issue 3): a lumped-mass dynamic tether between the base and a
//! position-controlled quadrotor, the base winch under the paper's quadratic PD tension
//! law, reference trajectories and sensor models, producing log v1 rows with ground
//! truth. Pure and deterministic: no I/O, no clock, every random draw from one seeded
//! `ChaCha8Rng`.
//!
//! Honesty rule: the estimator's catenary (`crate::estimator::catenary`) is used nowhere here. The
//! truth is whatever shape the lumped-mass cable takes; the sensors measure that shape. The
//! closed-form model therefore has real model error (discrete dynamic cable, stretch,
//! bending, drag, friction, calibration) for the GP to learn.
//!
//! * [`tether`]: the cable; [`winch`]: tension controller and winch; [`trajectory`]: the
//!   reference paths; [`drone`]: the vehicle and its position controller; [`sensors`]:
//!   the measurement chain; [`sitl`]: the pure part of the PX4 SITL coupling. The `[sim]`
//!   configuration section is `crate::config::sim`; the `sim` and `bench sim` subcommands
//!   (the only part with I/O) are in `crate::cli`.
//!
//! Time: the physics advances in sub-steps of [`tether::Tether::stable_dt_s`] between
//! sensor samples at [`SimConfig::sample_rate_hz`]; the winch controller runs at
//! [`SimConfig::control_rate_hz`] on the tension sensor's reading.

pub mod base;
pub mod devices;
pub mod drone;
pub mod sensors;
pub mod sitl;
pub mod tether;
pub mod trajectory;
pub mod variants;
pub mod winch;

use crate::flightlog::LogRow;
use base::{BaseMotion, BasePose};
use drone::{Drone, DroneParams};
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use sensors::{SensorParams, Sensors, Truth};
use tether::{Tether, TetherParams};
pub use trajectory::Shape;
use trajectory::{PathSpec, Trajectory};
use winch::{TensionController, TensionControllerParams, Winch, WinchParams};

/// What to fly: one flight's shape, size, place, speed, gravity and seed.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightSpec {
    /// Trajectory shape.
    pub shape: Shape,
    /// Characteristic size (m): radius (circle, sine), side (triangle), half-width
    /// (eight), disc radius (waypoints).
    pub size_m: f64,
    /// Flight height above the base exit point (m).
    pub height_m: f64,
    /// Horizontal centre of the shape in the base frame (m).
    pub center_m: [f64; 2],
    /// Speed along the shape (m/s); the paper: 0.2.
    pub speed_mps: f64,
    /// Laps of the shape.
    pub laps: f64,
    /// Gravity (m/s²): Earth 9.81, Mars 3.71, Moon 1.62.
    pub gravity_mps2: f64,
    /// Amplitude of the altitude sine for [`Shape::Sine`] (m).
    pub sine_amplitude_m: f64,
    /// Seed of every random draw of the flight (noise, yaw, waypoints).
    pub seed: u64,
    /// Fly the shape the other way round (clockwise seen from above; the default is
    /// counter-clockwise).
    pub clockwise: bool,
}

impl Default for FlightSpec {
    fn default() -> Self {
        Self {
            shape: Shape::Circle,
            size_m: 1.5,
            height_m: 2.0,
            center_m: [0.0, 0.0],
            speed_mps: 0.2,
            laps: 2.0,
            gravity_mps2: 9.81,
            sine_amplitude_m: 0.4,
            seed: 0,
            clockwise: false,
        }
    }
}

/// Simulator configuration (the validated `[sim]` section); `Default` is the realistic
/// set-up the campaign uses.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Sensor sample (log row) rate (Hz).
    pub sample_rate_hz: f64,
    /// Winch controller rate (Hz).
    pub control_rate_hz: f64,
    /// Number of cable segments (≥ 20).
    pub segments: usize,
    /// Cable and environment (its `gravity_mps2` is replaced by the flight's).
    pub tether: TetherParams,
    /// Tension controller.
    pub controller: TensionControllerParams,
    /// Winch motor and drum.
    pub winch: WinchParams,
    /// Drone and position controller.
    pub drone: DroneParams,
    /// Sensor errors.
    pub sensors: SensorParams,
    /// Landing pad: attachment point of the landed drone (m, base frame).
    pub pad_m: [f64; 3],
    /// Take-off and descent speed (m/s).
    pub vertical_speed_mps: f64,
    /// Time on the pad logged before take-off (s).
    pub pad_time_s: f64,
    /// Unlogged settling time before the log starts (s).
    pub preroll_s: f64,
    /// Amplitude of the slow yaw oscillation (rad).
    pub yaw_amplitude_rad: f64,
    /// Period of the slow yaw oscillation (s).
    pub yaw_period_s: f64,
    /// Constant wind (m/s, base frame); indoor flights: zero.
    pub wind_mps: [f64; 3],
    /// Altitude periods per lap of the sine trajectory.
    pub sine_periods_per_lap: f64,
    /// The base's own tilt and rocking (`[sim.base]`); level and still by default.
    pub base: BaseMotion,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            sample_rate_hz: 50.0,
            control_rate_hz: 100.0,
            segments: 24,
            tether: TetherParams::default(),
            controller: TensionControllerParams::default(),
            winch: WinchParams::default(),
            drone: DroneParams::default(),
            sensors: SensorParams::default(),
            pad_m: [0.1, 0.0, 0.3],
            vertical_speed_mps: 0.3,
            pad_time_s: 1.0,
            preroll_s: 3.0,
            yaw_amplitude_rad: 0.3,
            yaw_period_s: 60.0,
            wind_mps: [0.0; 3],
            sine_periods_per_lap: 3.0,
            base: BaseMotion::default(),
        }
    }
}

/// A fault injected into a simulated flight, to measure how the estimator copes with a
/// world its model does not describe ([`FlightSim::inject`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// The drone gimbal's potentiometer on `axis` (0 = `a`, 1 = `b`) reads the value it
    /// had at `from_s` from then on (a seized bearing, a broken wiper).
    StuckGimbal {
        /// Gimbal axis: 0 = `a`, 1 = `b`.
        axis: usize,
        /// Simulation time the axis seizes (s).
        from_s: f64,
    },
    /// Free cable node `node` (`1..segments`) is caught where it is at `from_s` (a snag on
    /// an obstacle) and held there from then on.
    Snag {
        /// Cable node index (node 0 is the base exit).
        node: usize,
        /// Simulation time of the snag (s).
        from_s: f64,
    },
}

/// The tether carries more than any vehicle of `[sim.drone]` could pull against it: a
/// state the simulated world reaches only when an external vehicle simulator that does
/// not feel the tether (PX4 SIH) drags its end ([`FlightSim::overpull`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Overpull {
    /// Axial force of the tether at the drone (N).
    pub tension_n: f64,
    /// The largest pull the vehicle can hold against: `m·g·tan(max_tilt)` (N).
    pub limit_n: f64,
    /// How much longer the cable is than the length the winch paid out (m).
    pub stretch_m: f64,
}

/// How the drone end of the tether moves during a physics advance.
#[derive(Debug, Clone, Copy)]
enum DroneDrive {
    /// The internal drone model flies the reference trajectory.
    Model,
    /// The drone moves linearly to a given pose (external simulator / SITL).
    External {
        /// Target position at the end of the advance (m).
        pos_m: Vector3<f64>,
        /// Attitude at the end of the advance.
        q: UnitQuaternion<f64>,
    },
}

/// A running flight simulation.
#[derive(Debug, Clone)]
pub struct FlightSim {
    /// Configuration (tether gravity set from the flight).
    cfg: SimConfig,
    /// Reference path.
    traj: Trajectory,
    /// Cable.
    tether: Tether,
    /// Tension controller (base computer).
    controller: TensionController,
    /// Winch.
    winch: Winch,
    /// Vehicle.
    drone: Drone,
    /// Measurement chain.
    sensors: Sensors,
    /// The only source of randomness.
    rng: ChaCha8Rng,
    /// Simulation time (s); 0 is the first logged sample, take-off at `pad_time_s`.
    t_s: f64,
    /// Time of the next winch controller update (s).
    next_control_s: f64,
    /// Latest winch command (rad/s).
    command_rad_s: f64,
    /// Force of the tether on the drone after the last step (N).
    tether_force_n: Vector3<f64>,
    /// Yaw offset and phase (rad).
    yaw: (f64, f64),
    /// Externally given attitude, if the drone is driven from outside.
    external_q: Option<UnitQuaternion<f64>>,
    /// Samples emitted.
    samples: u64,
    /// Injected faults not yet started.
    faults: Vec<Fault>,
    /// Frozen reading of each drone gimbal axis (rad), once its fault has started.
    stuck_gimbal_rad: [Option<f64>; 2],
    /// Axes whose seizure has started but whose value is not yet taken.
    seizing: [bool; 2],
    /// The base's attitude and exit position over time.
    base: BasePose,
    /// Position error the drone's controller acts on now (m, `[sim.drone] wander_m`).
    wander_m: Vector3<f64>,
}

impl FlightSim {
    /// Sets up a flight: drone on the pad, tether taut at the setpoint, then `preroll_s`
    /// of unlogged settling.
    pub fn new(spec: &FlightSpec, cfg: &SimConfig) -> Self {
        let mut cfg = cfg.clone();
        cfg.tether.gravity_mps2 = spec.gravity_mps2;
        let path = PathSpec {
            shape: spec.shape,
            size_m: spec.size_m,
            height_m: spec.height_m,
            center_m: spec.center_m,
            speed_mps: spec.speed_mps,
            vertical_speed_mps: cfg.vertical_speed_mps,
            laps: spec.laps,
            pad_m: cfg.pad_m,
            sine_amplitude_m: spec.sine_amplitude_m,
            sine_periods_per_lap: cfg.sine_periods_per_lap,
            seed: spec.seed,
            clockwise: spec.clockwise,
        };
        let traj = Trajectory::new(&path);
        let pad = Vector3::from(cfg.pad_m);
        let setpoint = cfg.controller.setpoint_n;
        // The exit where a moving base has it when the preroll starts (the origin on a
        // level, still base), so the cable starts at rest instead of being kicked.
        let base = BasePose::new(cfg.base, spec.seed);
        let exit0 = base.exit_m(-cfg.preroll_s);
        let rest = (pad - exit0).norm() / (1.0 + setpoint / cfg.tether.axial_stiffness_n);
        let tether = Tether::straight(cfg.tether, cfg.segments, exit0, pad, rest);
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let yaw = (
            rng.random::<f64>() * std::f64::consts::TAU,
            rng.random::<f64>() * std::f64::consts::TAU,
        );
        let drone = Drone::new(cfg.drone, spec.gravity_mps2, pad, pad.z);
        let q0 = drone.attitude(yaw.0);
        let truth0 = Truth {
            t_s: 0.0,
            base_tangent: pad.normalize(),
            base_tension_n: setpoint,
            drone_tangent: pad.normalize(),
            drone_tension_n: setpoint,
            q_body_to_base: q0,
            tension_sensor_n: setpoint,
            payout_m: rest,
            drone_pos_m: pad,
            base_q: UnitQuaternion::identity(),
            base_attitude: None,
        };
        let sensors = Sensors::new(cfg.sensors, &truth0);
        let mut sim = Self {
            base,
            controller: TensionController::new(cfg.controller),
            winch: Winch::new(cfg.winch, rest, setpoint),
            cfg,
            traj,
            tether,
            drone,
            sensors,
            rng,
            t_s: 0.0,
            next_control_s: 0.0,
            command_rad_s: 0.0,
            tether_force_n: Vector3::zeros(),
            yaw,
            external_q: None,
            samples: 0,
            faults: Vec::new(),
            stuck_gimbal_rad: [None; 2],
            seizing: [false; 2],
            wander_m: Vector3::zeros(),
        };
        let pre = sim.cfg.preroll_s;
        sim.t_s = -pre;
        sim.next_control_s = -pre;
        sim.advance(pre, DroneDrive::Model);
        sim
    }

    /// Sensor sample rate (Hz).
    pub fn sample_rate_hz(&self) -> f64 {
        self.cfg.sample_rate_hz
    }

    /// Current simulation time (s); the first sample is at 0.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// Expected duration of the logged flight (s): pad time, take-off, shape, landing.
    pub fn duration_s(&self) -> f64 {
        self.cfg.pad_time_s + self.traj.duration_s()
    }

    /// The cable (for inspection, plots and tests).
    pub fn tether(&self) -> &Tether {
        &self.tether
    }

    /// Start and end of the shape phase in simulation time (s).
    pub fn shape_window_s(&self) -> (f64, f64) {
        let (a, b) = self.traj.shape_window_s();
        (a + self.cfg.pad_time_s, b + self.cfg.pad_time_s)
    }

    /// Times of the shape's turn points in simulation time (s): corners, the
    /// figure-eight's tips and the joins with the transfer legs
    /// ([`trajectory::Trajectory::turn_times_s`]).
    pub fn turn_times_s(&self) -> Vec<f64> {
        let pad = self.cfg.pad_time_s;
        self.traj
            .turn_times_s()
            .into_iter()
            .map(|t| t + pad)
            .collect()
    }

    /// Advances to the next sensor sample (fixed rate); `None` once the drone has landed
    /// (the sample at touch-down plus 0.5 s is the last). `gt_m` is the truth.
    pub fn next_sample(&mut self) -> Option<LogRow> {
        let period = 1.0 / self.cfg.sample_rate_hz;
        if self.samples > 0 {
            if self.t_s > self.duration_s() + 0.5 {
                return None;
            }
            self.advance(period, DroneDrive::Model);
        }
        self.samples += 1;
        Some(self.measure())
    }

    /// Advances to `t_s` with the drone end moving linearly from its current position to
    /// `drone_pos_base_m` with attitude `q_body_to_base` (an external vehicle simulator,
    /// e.g. PX4 SITL, owns the drone), and returns the sample measured at `t_s`. The
    /// internal drone model and trajectory are bypassed; the winch keeps controlling.
    pub fn step_to(
        &mut self,
        t_s: f64,
        drone_pos_base_m: Vector3<f64>,
        q_body_to_base: UnitQuaternion<f64>,
    ) -> LogRow {
        let span = t_s - self.t_s;
        if span > 0.0 {
            self.advance(
                span,
                DroneDrive::External {
                    pos_m: drone_pos_base_m,
                    q: q_body_to_base,
                },
            );
        }
        self.external_q = Some(q_body_to_base);
        self.samples += 1;
        self.measure()
    }

    /// Adds a fault; it starts at its own time (`from_s`, simulation time).
    pub fn inject(&mut self, fault: Fault) {
        self.faults.push(fault);
    }

    /// `Some` when the tether now pulls on the drone harder than the vehicle could pull
    /// against it (see [`Overpull`]); with the built-in drone model, which feels the
    /// tether, this does not happen in normal flight.
    pub fn overpull(&self) -> Option<Overpull> {
        let d = &self.cfg.drone;
        let limit_n = d.mass_kg * self.cfg.tether.gravity_mps2 * d.max_tilt_rad.tan();
        let tension_n = self.tether.drone_tension_n();
        (tension_n > limit_n).then(|| Overpull {
            tension_n,
            limit_n,
            stretch_m: self.tether.path_length_m() - self.tether.rest_length_m(),
        })
    }

    /// Starts the faults whose time has come.
    fn start_faults(&mut self) {
        let t = self.t_s;
        let tether = &mut self.tether;
        let seizing = &mut self.seizing;
        self.faults.retain(|f| match *f {
            Fault::Snag { node, from_s } if t >= from_s => {
                tether.pin_node(node);
                false
            }
            Fault::StuckGimbal { axis, from_s } if t >= from_s => {
                seizing[axis.min(1)] = true;
                false
            }
            _ => true,
        });
    }

    /// Yaw of the drone at time `t_s` (rad).
    fn yaw_rad(&self, t_s: f64) -> f64 {
        self.yaw.0
            + self.cfg.yaw_amplitude_rad
                * (std::f64::consts::TAU * t_s / self.cfg.yaw_period_s + self.yaw.1).sin()
    }

    /// Advances the controller's position error over `span_s` (exact first-order
    /// Gauss–Markov step) and returns it; draws nothing when `[sim.drone] wander_m` is 0,
    /// so a flight without wander has the random stream it always had.
    fn next_wander(&mut self, span_s: f64) -> Vector3<f64> {
        let d = self.cfg.drone;
        if d.wander_m == [0.0, 0.0] {
            return self.wander_m;
        }
        let phi = (-span_s / d.wander_time_constant_s).exp();
        let k = (1.0 - phi * phi).sqrt();
        let sigma = [d.wander_m[0], d.wander_m[0], d.wander_m[1]];
        for (i, s) in sigma.into_iter().enumerate() {
            let w: f64 = self.rng.sample(StandardNormal);
            self.wander_m[i] = phi * self.wander_m[i] + s * k * w;
        }
        self.wander_m
    }

    /// Runs the physics for `span_s`, in equal sub-steps no longer than the stable step.
    fn advance(&mut self, span_s: f64, drive: DroneDrive) {
        let n = (span_s / self.tether.stable_dt_s()).ceil().max(1.0) as usize;
        let dt = span_s / n as f64;
        let wind = Vector3::from(self.cfg.wind_mps);
        let control_dt = 1.0 / self.cfg.control_rate_hz;
        let start = self.drone.pos_m;
        let moving = self.base.motion().is_moving();
        let (wander0, wander1) = match drive {
            DroneDrive::Model => (self.wander_m, self.next_wander(span_s)),
            DroneDrive::External { .. } => (Vector3::zeros(), Vector3::zeros()),
        };
        for k in 0..n {
            let t_next = self.t_s + dt;
            if moving {
                self.tether.set_base(
                    self.base.exit_m(t_next),
                    self.base.exit_velocity_mps(t_next),
                );
            }
            match drive {
                DroneDrive::Model => {
                    let mut r = self.traj.at(t_next - self.cfg.pad_time_s);
                    let u = (k + 1) as f64 / n as f64;
                    r.pos_m -= wander0 + (wander1 - wander0) * u;
                    self.drone.step(dt, &r, self.tether_force_n);
                }
                DroneDrive::External { pos_m, .. } => {
                    let u = (k + 1) as f64 / n as f64;
                    let p = start + (pos_m - start) * u;
                    self.drone.vel_mps = (pos_m - start) / span_s;
                    self.drone.pos_m = p;
                }
            }
            self.tether_force_n = self
                .tether
                .step(dt, self.drone.pos_m, self.drone.vel_mps, wind);
            if t_next >= self.next_control_s {
                let reading = self
                    .sensors
                    .tension_reading_n(self.winch.arm_force_n(), &mut self.rng);
                self.command_rad_s = self.controller.update(reading, control_dt);
                self.next_control_s += control_dt;
            }
            // The tether turns from its exit direction down the gimbal's azimuth axis into the
            // TMS over the rollers: a wrap of π/2 − βo.
            let wrap = self.tether.base_tangent().z.clamp(-1.0, 1.0).acos();
            let l = self
                .winch
                .step(self.command_rad_s, self.tether.base_tension_n(), wrap, dt);
            self.tether.set_rest_length_m(l);
            self.t_s = t_next;
            if !self.faults.is_empty() {
                self.start_faults();
            }
        }
        if let DroneDrive::External { q, .. } = drive {
            self.external_q = Some(q);
        }
    }

    /// The simulated truth now.
    pub fn truth(&self) -> Truth {
        let q = self
            .external_q
            .unwrap_or_else(|| self.drone.attitude(self.yaw_rad(self.t_s)));
        Truth {
            t_s: self.t_s,
            base_tangent: self.tether.base_tangent(),
            base_tension_n: self.tether.base_tension_n(),
            drone_tangent: self.tether.drone_tangent(),
            drone_tension_n: self.tether.drone_tension_n(),
            q_body_to_base: q,
            tension_sensor_n: self.winch.arm_force_n(),
            // The encoder sits between the arm and the drum; it is calibrated with the arm
            // at the setpoint tension.
            payout_m: self.winch.drum_payout_m()
                + self.cfg.controller.setpoint_n / self.cfg.winch.arm_stiffness_n_m,
            drone_pos_m: self.drone.pos_m,
            base_q: self.base.rotation(self.t_s),
            base_attitude: self
                .base
                .motion()
                .is_moving()
                .then(|| self.base.roll_pitch_rad(self.t_s)),
        }
    }

    fn measure(&mut self) -> LogRow {
        let truth = self.truth();
        let mut row = self.sensors.measure(&truth, &mut self.rng);
        if let Some(g) = &mut row.gimbal {
            for (axis, reading) in [&mut g.a_rad, &mut g.b_rad].into_iter().enumerate() {
                if std::mem::take(&mut self.seizing[axis]) {
                    self.stuck_gimbal_rad[axis] = Some(*reading);
                }
                if let Some(v) = self.stuck_gimbal_rad[axis] {
                    *reading = v;
                }
            }
        }
        // Round the time stamp to the sample grid (sub-step sums drift by ~1e-12).
        row.t_s = (row.t_s * 1e6).round() / 1e6;
        row
    }
}

/// Simulates a whole flight; `progress` is called with the fraction done (0..1) about
/// once per simulated second.
pub fn simulate(spec: &FlightSpec, cfg: &SimConfig, progress: &mut dyn FnMut(f64)) -> Vec<LogRow> {
    let mut sim = FlightSim::new(spec, cfg);
    let dur = sim.duration_s().max(1e-9);
    let per_s = sim.sample_rate_hz().round().max(1.0) as usize;
    let mut rows = Vec::with_capacity((dur * sim.sample_rate_hz()) as usize + 64);
    while let Some(row) = sim.next_sample() {
        rows.push(row);
        if rows.len() % per_s == 0 {
            progress((sim.time_s() / dur).clamp(0.0, 1.0));
        }
    }
    progress(1.0);
    rows
}
