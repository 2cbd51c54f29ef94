//! Named physics variants of the simulator (issue 12): each one changes a few physical
//! parameters of a [`SimConfig`] (tether stiffness and mass, gimbal friction model and
//! level, sensor biases, attitude lag, tension-sensor compliance), so that a model trained
//! on one physics can be evaluated on another with one command each
//! (`tetherloc sim --physics NAME`, names joined by `+` to combine). Pure: a variant is a
//! function of the configuration it is applied to.
//!
//! The values are chosen to be plausible for the paper's hardware, not to be hard or easy
//! for the estimator: a variant is a different tether, gimbal or mounting of the same
//! system. `shifted` combines one change of every physical kind and is the
//! shifted-physics test set of `docs/results/gp-shifted.md`; `other-bias` (another
//! mounting and calibration) is reported separately: a residual the GP learnt from one
//! mounting's bias does not carry over to another's.

use crate::sim::SimConfig;

/// A physics variant: its name, what it changes, and the change.
pub struct Variant {
    /// Name on the command line.
    pub name: &'static str,
    /// What it changes (one line, for `--help` and errors).
    pub description: &'static str,
    /// The change, applied to a configuration.
    pub apply: fn(&mut SimConfig),
}

/// Every named variant, in the order `--help` lists them.
pub const VARIANTS: &[Variant] = &[
    Variant {
        name: "default",
        description: "the configured physics unchanged",
        apply: |_| {},
    },
    Variant {
        name: "stiff-tether",
        description: "axial stiffness EA × 3 (less stretch)",
        apply: |c| c.tether.axial_stiffness_n *= 3.0,
    },
    Variant {
        name: "soft-tether",
        description: "axial stiffness EA ÷ 5 (five times the stretch)",
        apply: |c| c.tether.axial_stiffness_n /= 5.0,
    },
    Variant {
        name: "heavy-tether",
        description: "tether mass per length × 1.5 (more sag)",
        apply: |c| c.tether.linear_density_kg_m *= 1.5,
    },
    Variant {
        name: "light-tether",
        description: "tether mass per length × 0.6 (less sag)",
        apply: |c| c.tether.linear_density_kg_m *= 0.6,
    },
    Variant {
        name: "high-friction",
        description: "gimbal static friction × 2",
        apply: |c| c.sensors.static_friction_n *= 2.0,
    },
    Variant {
        name: "low-friction",
        description: "gimbal static friction × 0.5",
        apply: |c| c.sensors.static_friction_n *= 0.5,
    },
    Variant {
        name: "coulomb-friction",
        description: "friction model: pure Coulomb (kinetic = static, no stick-slip jump)",
        apply: |c| c.sensors.kinetic_friction_ratio = 1.0,
    },
    Variant {
        name: "sticky-friction",
        description: "friction model: strong stick-slip (kinetic = 0.5 × static)",
        apply: |c| c.sensors.kinetic_friction_ratio = 0.5,
    },
    Variant {
        name: "other-bias",
        description: "another mounting: base tilt 0.8° toward 200°, other scale errors and gimbal misalignment, tension offset 0.12 N",
        apply: |c| {
            let s = &mut c.sensors;
            s.base_tilt_rad = 0.8f64.to_radians();
            s.base_tilt_azimuth_rad = 200f64.to_radians();
            s.angle_scale_errors = [0.003, -0.006, -0.004, 0.007];
            s.gimbal_misalignment_rad = [(-0.6f64).to_radians(), 0.5f64.to_radians(), 0.0];
            s.nonlinearity_rad = [0.004, -0.002];
            s.length_scale_error = -0.003;
            s.tension_offset_n = 0.12;
        },
    },
    Variant {
        name: "attitude-lag",
        description: "attitude 60 ms older than the gimbal sample, attitude error 0.5° tilt with 20 s correlation",
        apply: |c| {
            let s = &mut c.sensors;
            s.attitude_delay = true;
            s.attitude_delay_s = 0.060;
            s.attitude_error = true;
            s.sigma_attitude_tilt_rad = 0.5f64.to_radians();
            s.attitude_error_tau_s = 20.0;
        },
    },
    Variant {
        name: "compliant-sensor",
        description: "tension-sensor spring arm stiffness ÷ 2",
        apply: |c| c.winch.arm_stiffness_n_m /= 2.0,
    },
    Variant {
        name: "stiff-sensor",
        description: "tension-sensor spring arm stiffness × 2",
        apply: |c| c.winch.arm_stiffness_n_m *= 2.0,
    },
    Variant {
        name: "sloped-base",
        description: "the base on a rover standing on a slope: roll 4°, pitch −3°, exit 0.4 m above the rover's axis (its attitude logged)",
        apply: |c| {
            c.base.roll_rad = 4f64.to_radians();
            c.base.pitch_rad = (-3f64).to_radians();
            c.base.exit_height_m = 0.4;
        },
    },
    Variant {
        name: "rocking-base",
        description: "the base on a rover rocking slowly: roll ±3° at 0.1 Hz, pitch ±2° at 0.23 Hz, exit 0.4 m above the rocking axis (its attitude logged)",
        apply: |c| {
            c.base.roll_amplitude_rad = 3f64.to_radians();
            c.base.roll_frequency_hz = 0.1;
            c.base.pitch_amplitude_rad = 2f64.to_radians();
            c.base.pitch_frequency_hz = 0.23;
            c.base.exit_height_m = 0.4;
        },
    },
    Variant {
        name: "wander",
        description: "the vehicle flies on an estimate 4 cm off per horizontal axis and 2 cm vertically (1 s correlation), as a real controller does, instead of the true position",
        apply: |c| {
            c.drone.wander_m = [0.04, 0.02];
            c.drone.wander_time_constant_s = 1.0;
        },
    },
    Variant {
        name: "shifted",
        description: "one change of every physical kind (the mounting kept): EA ÷ 2, mass × 1.3, friction × 1.5 with kinetic 0.6, attitude-lag, arm stiffness ÷ 1.5",
        apply: |c| {
            c.tether.axial_stiffness_n /= 2.0;
            c.tether.linear_density_kg_m *= 1.3;
            c.sensors.static_friction_n *= 1.5;
            c.sensors.kinetic_friction_ratio = 0.6;
            c.winch.arm_stiffness_n_m /= 1.5;
            if let Some(v) = VARIANTS.iter().find(|v| v.name == "attitude-lag") {
                (v.apply)(c);
            }
        },
    },
];

/// A physics name that is not one of [`VARIANTS`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown physics variant \"{name}\"; known: {}", known())]
pub struct UnknownVariant {
    /// The name given.
    pub name: String,
}

fn known() -> String {
    VARIANTS
        .iter()
        .map(|v| v.name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// Applies the variants named in `spec` (names joined by `+`, applied left to right) to
/// `cfg`. Nothing is changed when a name is unknown.
pub fn apply(spec: &str, cfg: &mut SimConfig) -> Result<(), UnknownVariant> {
    let found = spec
        .split('+')
        .map(|n| {
            let n = n.trim();
            VARIANTS
                .iter()
                .find(|v| v.name == n)
                .ok_or_else(|| UnknownVariant { name: n.into() })
        })
        .collect::<Result<Vec<_>, _>>()?;
    for v in found {
        (v.apply)(cfg);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_but_default_changes_the_physics() {
        for v in VARIANTS {
            let mut c = SimConfig::default();
            apply(v.name, &mut c).unwrap();
            assert_eq!(c == SimConfig::default(), v.name == "default", "{}", v.name);
        }
        let mut c = SimConfig::default();
        apply("soft-tether + heavy-tether", &mut c).unwrap();
        let d = SimConfig::default();
        assert_eq!(c.tether.axial_stiffness_n, d.tether.axial_stiffness_n / 5.0);
        assert_eq!(
            c.tether.linear_density_kg_m,
            d.tether.linear_density_kg_m * 1.5
        );
    }

    #[test]
    fn unknown_name_is_refused_and_changes_nothing() {
        let mut c = SimConfig::default();
        let e = apply("soft-tether+wobbly", &mut c).unwrap_err();
        assert_eq!(e.name, "wobbly");
        assert!(
            e.to_string().contains("known: default, stiff-tether"),
            "{e}"
        );
        assert_eq!(c, SimConfig::default());
    }
}
