//! The names of the consistency monitor's checks ([`Check`]), a small set of them
//! ([`Checks`], carried by every estimate; a held-back sample names its check) and their
//! thresholds ([`MonitorParams`], `[estimator]` keys). A leaf module: the pipeline's
//! types name the checks, the monitor (`consistency.rs`) runs them.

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
}

impl Check {
    /// Every check, in order.
    pub const ALL: [Check; 4] = [
        Check::Tension,
        Check::OverTension,
        Check::Plane,
        Check::Motion,
    ];

    /// Its snake_case name, as in the dry-run line, JSON and the counters.
    pub fn as_str(&self) -> &'static str {
        match self {
            Check::Tension => "tension",
            Check::OverTension => "over_tension",
            Check::Plane => "plane",
            Check::Motion => "motion",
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
    /// Out-of-plane component of the drone-side tangent beyond which the covariance
    /// grows across the base's vertical plane (the hard limit is `max_out_of_plane`).
    pub plane_gate: f64,
    /// Fastest the drone can move (m/s), for the motion check.
    pub max_speed_mps: f64,
    /// How long a check's inflation (or hold) is kept after it last fired (s).
    pub latch_s: f64,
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
            plane_gate: 0.1,
            max_speed_mps: 3.0,
            latch_s: 0.5,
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
