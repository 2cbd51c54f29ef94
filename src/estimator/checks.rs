//! The names of the consistency monitor's checks ([`Check`]), a small set of them
//! ([`Checks`], carried by every estimate; a held-back sample names its check) and their
//! thresholds ([`MonitorParams`], `[estimator]` keys), and the same for the physical
//! plausibility checks ([`Implausible`], [`PlausibilityParams`]). A leaf module: the
//! pipeline's types name the checks, the monitor (`consistency.rs`) and
//! `plausibility.rs` run them.

/// One check of the consistency monitor (`docs/estimator.md`, "Consistency monitor").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Check {
    /// The drone-side angle disagrees with the one the tension predicts (the catenary's
    /// parameter `a = H/(μ g)`): the covariance grows to cover both.
    Tension,
    /// The tension is above the winch's normal range: the drone pulls harder than the
    /// winch pays out, the length and shape are not trustworthy; the sample is held back.
    OverTension,
    /// The drone-side tether leaves the base's vertical plane by more than the sensors'
    /// noise: the covariance grows across the plane.
    Plane,
    /// The estimate moved faster than `max_speed_mps` from the previous one: the
    /// covariance grows to cover the jump.
    Motion,
    /// The tension is below the winch's regulated range: the winch, reeling in at its
    /// speed limit, loses the tether to a drone closing in faster; the tether sags and
    /// moves, and its length reading (calibrated at the regulated tension) is off. Held back.
    UnderTension,
}

impl Check {
    /// Every check, in order.
    pub const ALL: [Check; 5] = [
        Check::Tension,
        Check::OverTension,
        Check::Plane,
        Check::Motion,
        Check::UnderTension,
    ];

    /// Its snake_case name, as in the dry-run line, JSON and the counters.
    pub fn as_str(&self) -> &'static str {
        match self {
            Check::Tension => "tension",
            Check::OverTension => "over_tension",
            Check::Plane => "plane",
            Check::Motion => "motion",
            Check::UnderTension => "under_tension",
        }
    }

    fn bit(self) -> u8 {
        1 << (self as u8)
    }
}

/// A set of checks (which ones grew an estimate's covariance).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Checks(u8);

impl Checks {
    /// No check.
    pub const NONE: Checks = Checks(0);

    /// Adds `c`.
    pub fn insert(&mut self, c: Check) {
        self.0 |= c.bit();
    }

    /// Whether `c` is in the set.
    pub fn contains(&self, c: Check) -> bool {
        self.0 & c.bit() != 0
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.0 == 0
    }

    /// The checks in the set, in [`Check::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = Check> + '_ {
        Check::ALL.into_iter().filter(|c| self.contains(*c))
    }

    /// Comma-separated names, `-` when empty (the dry-run line's `chk=` column).
    pub fn names(&self) -> String {
        if self.is_empty() {
            return "-".to_string();
        }
        self.iter()
            .map(|c| c.as_str())
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// Thresholds of the consistency monitor (`[estimator]` keys, validated in `config`).
/// The defaults and how they were measured: `docs/estimator.md`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MonitorParams {
    /// Run the monitor (`[estimator] monitor`); off, estimates are the pipeline's alone.
    pub enabled: bool,
    /// Tether mass per length μ (kg/m), for the catenary parameter `a = H/(μ g)`.
    pub linear_density_kg_m: f64,
    /// Gravity where the drone flies (m/s², `[gp] gravity_mps2` or `--gravity`).
    pub gravity_mps2: f64,
    /// Relative std-dev of the tension reading as the free span's tension at the base
    /// (load-cell noise, exit-roller friction, winch dynamics).
    pub tension_sigma_rel: f64,
    /// The tension check fires when the drone-side angle is farther than this many
    /// std-devs from the one the tension predicts.
    pub tension_gate_sigma: f64,
    /// Tension above which the drone is pulling against the winch (N): held back.
    pub max_tension_n: f64,
    /// Tension below which the winch has lost the tether (N): held back. Between
    /// `min_tension_n` (slack, rejected) and `max_tension_n`.
    pub low_tension_n: f64,
    /// Out-of-plane component of the drone-side tangent beyond which the covariance
    /// grows across the base's vertical plane (the hard limit is `max_out_of_plane`).
    pub plane_gate: f64,
    /// Fastest the drone can move (m/s), for the motion check.
    pub max_speed_mps: f64,
    /// How long a check's inflation (or hold) is kept after it last fired (s).
    pub latch_s: f64,
    /// Longest a hold (over-tension, or tension and plane together) or the planarity
    /// refusal lasts without an estimate going out (s): after it, the estimates go out
    /// again with the whip envelope added (an autopilot without its position source for
    /// seconds leaves the flight: PX4 did).
    pub max_hold_s: f64,
    /// Std-dev of the whip envelope per metre of free tether (m/m): the isotropic
    /// variance `(whip_sigma_per_m · L)²` an estimate carries once a hold has lasted
    /// `max_hold_s`.
    pub whip_sigma_per_m: f64,
    /// Quality factor of the notch that keeps the tether's first transverse mode out of
    /// the position (`estimator::mode`); 0 = off.
    pub mode_notch_q: f64,
    /// RMS of the mode's content (m) that engages the notch (`estimator::mode`); 0 =
    /// always engaged.
    pub mode_notch_engage_m: f64,
}

impl Default for MonitorParams {
    fn default() -> Self {
        Self {
            enabled: true,
            linear_density_kg_m: 0.022,
            gravity_mps2: 9.81,
            tension_sigma_rel: 0.1,
            tension_gate_sigma: 4.0,
            max_tension_n: 5.0,
            low_tension_n: 2.0,
            plane_gate: 0.1,
            max_speed_mps: 3.0,
            latch_s: 0.5,
            max_hold_s: 0.5,
            whip_sigma_per_m: 0.25,
            mode_notch_q: 2.0,
            mode_notch_engage_m: 0.02,
        }
    }
}

/// The plausibility limits (`[estimator]` and `[tms]` keys, validated in `config`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlausibilityParams {
    /// Height of the ground in the base frame (m, z up; negative: the exit is above it).
    pub ground_z_m: f64,
    /// How many of its own vertical σ an estimate may lie below the ground.
    pub below_ground_sigma: f64,
    /// Mechanical range of the base elevation `βo` in the exit guide (rad).
    pub beta_o_range_rad: (f64, f64),
    /// Longest free tether the winch holds (m): the envelope's radius.
    pub max_length_m: f64,
    /// Largest per-axis σ an estimate may carry (m); larger is "no information".
    pub max_sigma_m: f64,
    /// Fastest the drone can move (m/s), the jump gate's speed limit.
    pub max_speed_mps: f64,
    /// Largest acceleration of the drone (m/s²), the jump gate's limit on speed changes.
    pub max_accel_mps2: f64,
}

impl Default for PlausibilityParams {
    fn default() -> Self {
        Self {
            ground_z_m: -1.0,
            below_ground_sigma: 1.0,
            beta_o_range_rad: (-0.35, std::f64::consts::PI + 0.35),
            max_length_m: 100.0,
            max_sigma_m: 10.0,
            max_speed_mps: 3.0,
            max_accel_mps2: 10.0,
        }
    }
}

/// Why an estimate is physically implausible.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Implausible {
    /// `βo` outside the exit guide's range.
    #[error("base elevation {beta_o_rad:.3} rad outside the exit guide's [{min:.3}, {max:.3}]")]
    BetaOGuide {
        /// Measured `βo` (rad).
        beta_o_rad: f64,
        /// Guide's lower limit (rad).
        min: f64,
        /// Guide's upper limit (rad).
        max: f64,
    },
    /// Longer than the winch's tether, or farther than the tether reaches.
    #[error("outside the tether's reach: {what} {value:.3} m beyond {max:.3} m")]
    Envelope {
        /// `length` or `range` (distance from the base).
        what: &'static str,
        /// Its value (m).
        value: f64,
        /// The limit (m).
        max: f64,
    },
    /// Below the ground plane by more than allowed.
    #[error("{depth_m:.3} m below the ground (σz {sigma_z_m:.3} m)")]
    BelowGround {
        /// How far below the ground (m).
        depth_m: f64,
        /// The estimate's vertical σ (m).
        sigma_z_m: f64,
    },
    /// Non-finite, negative or absurd covariance.
    #[error("covariance not finite or absurd (largest σ {sigma_m} m)")]
    BadCovariance {
        /// Largest per-axis σ (m), NaN when not finite.
        sigma_m: f64,
    },
    /// Non-finite position.
    #[error("position not finite")]
    NonFinite,
    /// The jump gate held it back.
    #[error("jump of {jump_m:.3} m in {dt_s:.3} s, beyond the {allowed_m:.3} m a drone can move")]
    Jump {
        /// Distance from the track's last estimate (m).
        jump_m: f64,
        /// Time since it (s).
        dt_s: f64,
        /// What the drone could have moved, noise included (m).
        allowed_m: f64,
    },
}

impl Implausible {
    /// Short machine-readable reason (status columns, counters).
    pub fn reason(&self) -> &'static str {
        match self {
            Implausible::BetaOGuide { .. } => "beta_o_guide",
            Implausible::Envelope { .. } => "envelope",
            Implausible::BelowGround { .. } => "below_ground",
            Implausible::BadCovariance { .. } => "bad_covariance",
            Implausible::NonFinite => "non_finite_estimate",
            Implausible::Jump { .. } => "held_jump",
        }
    }
}

/// The chord azimuth's blend of both tether ends (`azimuth.rs`).
/// `[estimator] azimuth_blend` and `azimuth_blend_tau_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AzimuthParams {
    /// Largest weight of the drone-side azimuth's fast offset (0 = the base's azimuth
    /// alone; 0.5 cancels the first transverse mode).
    pub weight: f64,
    /// Time constant of the high-pass (s): offsets slower than this are left to the base.
    /// Measured (`azimuth.rs`, `FAST_TAU_S`'s flight, and the simulator's test flights):
    /// 0.6 s.
    pub tau_s: f64,
}

impl Default for AzimuthParams {
    fn default() -> Self {
        Self {
            weight: 0.5,
            tau_s: 0.6,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_holds_what_was_inserted() {
        let mut s = Checks::NONE;
        assert_eq!(s.names(), "-");
        s.insert(Check::Plane);
        s.insert(Check::Tension);
        s.insert(Check::Plane);
        assert!(s.contains(Check::Tension) && !s.contains(Check::Motion));
        assert_eq!(s.names(), "tension,plane");
    }
}
