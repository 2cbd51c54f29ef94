//! Base winch and tension control (issue 3 item 2, paper section IV-C). Pure.
//!
//! [`TensionController`] is the paper's quadratic PD law on low-pass filtered tension,
//! eq. (tension-controller): `ω = kP·(τs − τ)·|τs − τ| − kD·dτ/dt`, bounded to
//! `|ω| ≤ ω_max`. It is a reusable component: the base computer could run it as is (it
//! takes time as data, no clock). Positive `ω` reels in (shortens the free tether, which
//! raises the tension). [`Winch`] is the motor and drum: it follows the commanded speed
//! with a bounded acceleration and turns it into a free-length rate `dL/dt = −ω·r`.
//!
//! Between the free span and the tension sensor's arm the tether bends over the base
//! gimbal's rollers (7.5 mm rollers on metal pins, paper IV-A) into the TMS. Their pin
//! friction makes the rollers a capstan: the arm feels `T_free·exp(∓μ·θ)` while the line
//! pays out / reels in (`θ = π/2 − βo` the wrap angle down into the TMS, `μ` the effective roller friction). The
//! controller regulates the arm's reading, so the free-span tension sits `±μθ·T` off the
//! setpoint and jumps by twice that whenever the line reverses: at triangle corners and
//! figure-eight reversals. The Coulomb law is regularised over a small line speed.

/// Parameters of the tension controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TensionControllerParams {
    /// Tension setpoint `τs` (N); the paper: 3.5.
    pub setpoint_n: f64,
    /// Quadratic proportional gain `kP` (rad/s per N²).
    pub kp_rad_s_per_n2: f64,
    /// Derivative gain `kD` (rad/s per N/s).
    pub kd_rad_per_n: f64,
    /// Cut-off of the first-order low-pass filter on the tension (Hz).
    pub lowpass_hz: f64,
    /// Motor speed bound `ω_max` (rad/s).
    pub max_speed_rad_s: f64,
}

impl Default for TensionControllerParams {
    fn default() -> Self {
        Self {
            setpoint_n: 3.5,
            kp_rad_s_per_n2: 80.0,
            kd_rad_per_n: 0.4,
            lowpass_hz: 4.0,
            max_speed_rad_s: 25.0,
        }
    }
}

/// Quadratic PD tension controller with a low-pass filter on the measured tension.
#[derive(Debug, Clone)]
pub struct TensionController {
    /// Parameters.
    params: TensionControllerParams,
    /// Filtered tension (N); `None` before the first sample.
    filtered_n: Option<f64>,
    /// Derivative of the filtered tension (N/s).
    rate_n_s: f64,
}

impl TensionController {
    /// A controller with no history.
    pub fn new(params: TensionControllerParams) -> Self {
        Self {
            params,
            filtered_n: None,
            rate_n_s: 0.0,
        }
    }

    /// Parameters.
    pub fn params(&self) -> &TensionControllerParams {
        &self.params
    }

    /// Filtered tension (N), `None` before the first update.
    pub fn filtered_tension_n(&self) -> Option<f64> {
        self.filtered_n
    }

    /// Feeds one tension measurement taken `dt_s` after the previous one and returns the
    /// motor speed command (rad/s, positive reels in).
    pub fn update(&mut self, tension_n: f64, dt_s: f64) -> f64 {
        let p = &self.params;
        match self.filtered_n {
            None => {
                self.filtered_n = Some(tension_n);
                self.rate_n_s = 0.0;
            }
            Some(prev) if dt_s > 0.0 => {
                let k = 1.0 - (-dt_s * 2.0 * std::f64::consts::PI * p.lowpass_hz).exp();
                let f = prev + k * (tension_n - prev);
                self.rate_n_s = (f - prev) / dt_s;
                self.filtered_n = Some(f);
            }
            Some(_) => {}
        }
        let tau = self.filtered_n.unwrap_or(tension_n);
        let e = p.setpoint_n - tau;
        let omega = p.kp_rad_s_per_n2 * e * e.abs() - p.kd_rad_per_n * self.rate_n_s;
        omega.clamp(-p.max_speed_rad_s, p.max_speed_rad_s)
    }
}

/// Parameters of the winch motor, drum and the spring-arm tension sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WinchParams {
    /// Drum radius (m): line speed = ω·r.
    pub drum_radius_m: f64,
    /// Motor acceleration bound (rad/s²).
    pub max_accel_rad_s2: f64,
    /// Shortest free length the winch reels in to (m).
    pub min_length_m: f64,
    /// Longest free length on the drum (m).
    pub max_length_m: f64,
    /// Stiffness of the tension sensor's spring arm in path length (N/m): the arm
    /// releases path length into the free span as the tension rises (paper IV-C, after
    /// Lima et al.). It is the compliance that makes the tether's tension controllable.
    pub arm_stiffness_n_m: f64,
    /// Path length the arm can release, stop to stop (m).
    pub arm_travel_m: f64,
    /// Effective mass of the arm in the path-length coordinate (kg).
    pub arm_mass_kg: f64,
    /// Damping ratio of the arm.
    pub arm_damping_ratio: f64,
    /// Effective friction coefficient of the exit rollers, `μ_pin·r_pin/r_roller`
    /// (dimensionless); 0 turns the roller friction off.
    pub exit_friction_coefficient: f64,
    /// Line speed over which the roller friction builds up to its Coulomb value (m/s).
    pub exit_friction_speed_mps: f64,
}

impl Default for WinchParams {
    fn default() -> Self {
        Self {
            drum_radius_m: 0.02,
            max_accel_rad_s2: 200.0,
            min_length_m: 0.1,
            max_length_m: 10.0,
            arm_stiffness_n_m: 60.0,
            arm_travel_m: 0.1,
            arm_mass_kg: 0.02,
            arm_damping_ratio: 0.3,
            // Plastic roller on a steel pin μ ≈ 0.25, 1 mm pin radius in a 3.75 mm roller.
            exit_friction_coefficient: 0.25 * 1.0 / 3.75,
            exit_friction_speed_mps: 0.005,
        }
    }
}

/// The winch: motor speed with bounded acceleration integrating the drum payout, and the
/// spring arm between drum and exit. Free length = drum payout + arm release.
#[derive(Debug, Clone)]
pub struct Winch {
    /// Parameters.
    params: WinchParams,
    /// Current motor speed (rad/s, positive reels in).
    speed_rad_s: f64,
    /// Tether paid out by the drum, measured from the arm's zero stop (m).
    drum_m: f64,
    /// Path length released by the arm (m), `0..=arm_travel_m`.
    arm_m: f64,
    /// Arm velocity (m/s).
    arm_vel_mps: f64,
}

impl Winch {
    /// A winch at rest holding a free length `length_m` at tension `tension_n` (arm in
    /// equilibrium).
    pub fn new(params: WinchParams, length_m: f64, tension_n: f64) -> Self {
        let arm = (tension_n / params.arm_stiffness_n_m).clamp(0.0, params.arm_travel_m);
        Self {
            params,
            speed_rad_s: 0.0,
            drum_m: length_m - arm,
            arm_m: arm,
            arm_vel_mps: 0.0,
        }
    }

    /// Current motor speed (rad/s, positive reels in).
    pub fn speed_rad_s(&self) -> f64 {
        self.speed_rad_s
    }

    /// Free length (m): drum payout plus the arm's release.
    pub fn free_length_m(&self) -> f64 {
        self.drum_m + self.arm_m
    }

    /// Tether paid out by the drum (m), what the length encoder between arm and drum
    /// counts (plus its calibration constant).
    pub fn drum_payout_m(&self) -> f64 {
        self.drum_m
    }

    /// Force of the arm's spring (N): what the tension sensor's potentiometer measures.
    pub fn arm_force_n(&self) -> f64 {
        self.params.arm_stiffness_n_m * self.arm_m
    }

    /// Line speed through the exit (m/s, positive paying out): drum plus arm.
    pub fn line_speed_mps(&self) -> f64 {
        -self.speed_rad_s * self.params.drum_radius_m + self.arm_vel_mps
    }

    /// The tension reaching the arm from a free-span tension `tension_n` over rollers
    /// wrapped by `wrap_rad`, at the current line speed (N).
    pub fn arm_side_tension_n(&self, tension_n: f64, wrap_rad: f64) -> f64 {
        let p = &self.params;
        if p.exit_friction_coefficient <= 0.0 {
            return tension_n;
        }
        let slip = (self.line_speed_mps() / p.exit_friction_speed_mps).tanh();
        tension_n * (-p.exit_friction_coefficient * wrap_rad.max(0.0) * slip).exp()
    }

    /// Moves the motor toward `command_rad_s` and the arm under the tether tension at the
    /// exit `tension_n` (free span, over rollers wrapped by `wrap_rad`) for `dt_s`;
    /// returns the new free length (m).
    pub fn step(&mut self, command_rad_s: f64, tension_n: f64, wrap_rad: f64, dt_s: f64) -> f64 {
        let tension_n = self.arm_side_tension_n(tension_n, wrap_rad);
        let p = &self.params;
        let dmax = p.max_accel_rad_s2 * dt_s;
        self.speed_rad_s += (command_rad_s - self.speed_rad_s).clamp(-dmax, dmax);
        self.drum_m -= self.speed_rad_s * p.drum_radius_m * dt_s;
        if self.drum_m <= p.min_length_m || self.drum_m >= p.max_length_m {
            self.speed_rad_s = 0.0;
            self.drum_m = self.drum_m.clamp(p.min_length_m, p.max_length_m);
        }
        // Arm: m·ẍ = T − k·x − c·ẋ (semi-implicit Euler, stops at both ends).
        let c = 2.0 * p.arm_damping_ratio * (p.arm_stiffness_n_m * p.arm_mass_kg).sqrt();
        let acc =
            (tension_n - p.arm_stiffness_n_m * self.arm_m - c * self.arm_vel_mps) / p.arm_mass_kg;
        self.arm_vel_mps += acc * dt_s;
        self.arm_m += self.arm_vel_mps * dt_s;
        if self.arm_m < 0.0 || self.arm_m > p.arm_travel_m {
            self.arm_m = self.arm_m.clamp(0.0, p.arm_travel_m);
            self.arm_vel_mps = 0.0;
        }
        self.free_length_m()
    }

    /// Largest stable step of the arm for a tether spring `cable_stiffness_n_m` pulling on
    /// it (s), safety factor 0.5.
    pub fn stable_dt_s(&self, cable_stiffness_n_m: f64) -> f64 {
        let p = &self.params;
        let k = p.arm_stiffness_n_m + cable_stiffness_n_m;
        0.5 * 2.0 / (k / p.arm_mass_kg).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctl() -> TensionController {
        TensionController::new(TensionControllerParams {
            lowpass_hz: 1e6, // effectively unfiltered for the algebra checks
            ..TensionControllerParams::default()
        })
    }

    #[test]
    fn quadratic_proportional_term_and_sign() {
        let p = TensionControllerParams::default();
        // At the setpoint: no motion.
        let mut c = ctl();
        assert_eq!(c.update(3.5, 0.01), 0.0);
        // Slack (τ < τs) reels in (ω > 0) with kP·e², taut reels out.
        let mut c = ctl();
        let w = c.update(3.0, 0.01);
        assert!((w - p.kp_rad_s_per_n2 * 0.25).abs() < 1e-12, "{w}");
        let mut c = ctl();
        let w = c.update(4.0, 0.01);
        assert!((w + p.kp_rad_s_per_n2 * 0.25).abs() < 1e-12, "{w}");
        // Quadratic: doubling the error quadruples the command.
        let mut c = ctl();
        let w2 = c.update(3.3, 0.01);
        let mut c = ctl();
        let w4 = c.update(3.1, 0.01);
        assert!((w4 / w2 - 4.0).abs() < 1e-9, "{w2} {w4}");
    }

    #[test]
    fn derivative_term_opposes_rising_tension_and_speed_is_bounded() {
        let p = TensionControllerParams::default();
        let mut c = ctl();
        c.update(3.5, 0.01);
        // Tension rising at 10 N/s at the setpoint → reel out by kD·10.
        let w = c.update(3.6, 0.01);
        let want = p.kp_rad_s_per_n2 * -0.01 - p.kd_rad_per_n * 10.0;
        assert!((w - want).abs() < 1e-9, "{w} vs {want}");
        let mut c = ctl();
        assert_eq!(c.update(-100.0, 0.01), p.max_speed_rad_s);
        let mut c = ctl();
        assert_eq!(c.update(100.0, 0.01), -p.max_speed_rad_s);
    }

    #[test]
    fn lowpass_filter_attenuates_a_step() {
        let mut c = TensionController::new(TensionControllerParams {
            lowpass_hz: 1.0,
            ..TensionControllerParams::default()
        });
        c.update(3.5, 0.01);
        c.update(4.5, 0.01);
        let f = c.filtered_tension_n().unwrap();
        // One 10 ms step of a 1 Hz filter moves 1 − e^(−2π·0.01) ≈ 6.1 % of the way.
        assert!((f - (3.5 + 1.0 - (-2.0 * std::f64::consts::PI * 0.01f64).exp())).abs() < 1e-12);
        for _ in 0..500 {
            c.update(4.5, 0.01);
        }
        assert!((c.filtered_tension_n().unwrap() - 4.5).abs() < 1e-6);
    }

    #[test]
    fn closed_loop_on_a_spring_settles_to_the_setpoint() {
        // Plant: the tether as a spring, tension = k·(d − L), from a sagging (100 N/m) to
        // a taut one (20 kN/m), with a drifting distance d(t) (drone flying away at
        // 0.2 m/s for 5 s with 1 s ramps, then holding). The controller reads the arm's spring force at
        // 100 Hz. Within ±1 N while moving, settled within ±0.1 N of 3.5 N.
        for k_n_m in [100.0, 1000.0, 20_000.0] {
            let mut c = TensionController::new(TensionControllerParams::default());
            let mut d: f64 = 3.0;
            let mut w = Winch::new(WinchParams::default(), d - 3.5 / k_n_m, 3.5);
            let dt = 2e-5;
            let mut l = w.free_length_m();
            let (mut worst, mut worst_late) = (0.0f64, 0.0f64);
            let mut cmd = 0.0;
            for i in 0..1_000_000 {
                let t = i as f64 * dt;
                // Accelerates at 0.2 m/s² to 0.2 m/s, flies away, brakes, holds.
                let v = 0.2 * t.min(1.0).min((6.0 - t).clamp(0.0, 1.0));
                d += v * dt;
                let tension = (k_n_m * (d - l)).max(0.0);
                if i % 500 == 0 {
                    cmd = c.update(w.arm_force_n(), 0.01);
                }
                l = w.step(cmd, tension, 0.0, dt);
                worst = worst.max((tension - 3.5).abs());
                if t > 15.0 {
                    worst_late = worst_late.max((w.arm_force_n() - 3.5).abs());
                }
                assert!(tension.is_finite());
            }
            assert!(worst < 1.0, "k = {k_n_m}: error {worst} N");
            assert!(worst_late < 0.1, "k = {k_n_m}: late error {worst_late} N");
        }
    }

    #[test]
    fn winch_limits_acceleration_and_length() {
        let p = WinchParams::default();
        let mut w = Winch::new(p, 2.0, 3.0);
        let arm = 3.0 / p.arm_stiffness_n_m;
        assert!((w.free_length_m() - 2.0).abs() < 1e-12);
        // The arm is in equilibrium at 3 N: only the drum moves.
        let l = w.step(100.0, 3.0, 0.0, 0.01);
        assert!((w.speed_rad_s() - 2.0).abs() < 1e-12);
        assert!((l - (2.0 - 2.0 * 0.02 * 0.01)).abs() < 1e-12, "{l}");
        assert!((w.arm_force_n() - 3.0).abs() < 1e-9);
        let mut w = Winch::new(p, 0.5, 3.0);
        for _ in 0..1000 {
            w.step(20.0, 3.0, 0.0, 0.01);
        }
        assert_eq!(w.drum_payout_m(), p.min_length_m);
        assert!((w.free_length_m() - p.min_length_m - arm).abs() < 1e-9);
    }

    #[test]
    fn exit_rollers_are_a_capstan_that_reverses_with_the_line() {
        let p = WinchParams::default();
        let wrap = 2.0;
        let mut w = Winch::new(p, 3.0, 3.5);
        // At rest the arm feels the free tension.
        assert!((w.arm_side_tension_n(3.5, wrap) - 3.5).abs() < 1e-12);
        // Paying out fast (motor reeling out at 5 rad/s = 0.1 m/s): the arm feels less.
        // (1 s: the motor is at speed and the arm has settled.)
        for _ in 0..10_000 {
            w.step(-5.0, 3.5, wrap, 1e-4);
        }
        let out = w.arm_side_tension_n(3.5, wrap);
        let k = (p.exit_friction_coefficient * wrap).exp();
        assert!((out - 3.5 / k).abs() < 0.01, "{out} vs {}", 3.5 / k);
        // Reeling in: more.
        for _ in 0..10_000 {
            w.step(5.0, 3.5, wrap, 1e-4);
        }
        let inn = w.arm_side_tension_n(3.5, wrap);
        assert!((inn - 3.5 * k).abs() < 0.01, "{inn} vs {}", 3.5 * k);
        // The jump at a reversal is about 2μθ·T (0.9 N here).
        assert!(inn - out > 0.8, "{out} {inn}");
        // Off: no friction.
        let mut w = Winch::new(
            WinchParams {
                exit_friction_coefficient: 0.0,
                ..p
            },
            3.0,
            3.5,
        );
        w.step(5.0, 3.5, wrap, 1e-4);
        assert_eq!(w.arm_side_tension_n(3.5, wrap), 3.5);
    }
}
