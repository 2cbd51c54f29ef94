//! The base's own motion (issue 17 item 4): a rover standing on a slope and rocking slowly
//! (wind, a suspension settling, people working on it). Pure: the pose is a function of
//! time and the configuration.
//!
//! The rover body (x forward along the base sensor's zero azimuth, z up) turns about a
//! point `exit_height_m` below the tether exit by `R(t) = Rz(0)·Ry(pitch(t))·Rx(roll(t))`,
//! `roll(t) = roll + A_r sin(2π f_r t + φ_r)`, `pitch(t)` alike: positive roll raises the
//! body's y axis, positive pitch leans its z axis toward +x. The truth frame is the level
//! frame with the rover's heading, its origin where the exit is with the rover level; the
//! tether's base end sits at `R(t)·(0, 0, h) − (0, 0, h)` and the base angle sensor turns
//! with the rover (it measures in the rover's frame, as a TMS bolted to a rover does). The
//! rover's own attitude sensor reports `(roll(t), pitch(t))` with white noise
//! (`[sim.sensors] sigma_base_attitude_deg`); the log
//! carries it per row (`base_roll_rad`, `base_pitch_rad`). The mounting tilt of the
//! sensor on the rover (`[sim.sensors] base_tilt_deg`) stays unknown to it.
//!
//! The phases `φ_r`, `φ_p` come from the flight's seed through their own generator, so the
//! flights' other random draws are those of a level base.

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The base's attitude over time and where its tether exit sits.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BaseMotion {
    /// Mean roll of the rover: the slope it stands on (rad).
    pub roll_rad: f64,
    /// Mean pitch of the rover (rad).
    pub pitch_rad: f64,
    /// Roll rocking amplitude (rad).
    pub roll_amplitude_rad: f64,
    /// Roll rocking frequency (Hz).
    pub roll_frequency_hz: f64,
    /// Pitch rocking amplitude (rad).
    pub pitch_amplitude_rad: f64,
    /// Pitch rocking frequency (Hz).
    pub pitch_frequency_hz: f64,
    /// Height of the tether exit above the axis the rover turns about (m).
    pub exit_height_m: f64,
}

impl BaseMotion {
    /// Whether the base turns at all (then the log carries the rover's attitude).
    pub fn is_moving(&self) -> bool {
        self.roll_rad != 0.0
            || self.pitch_rad != 0.0
            || self.roll_amplitude_rad != 0.0
            || self.pitch_amplitude_rad != 0.0
    }
}

/// The base's motion in one flight: the configuration and the flight's phases.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BasePose {
    /// The configuration.
    motion: BaseMotion,
    /// Phases of the roll and pitch sinusoids (rad).
    phase_rad: (f64, f64),
}

impl BasePose {
    /// The motion of a flight with seed `seed`.
    pub fn new(motion: BaseMotion, seed: u64) -> Self {
        // Its own generator: the flight's main stream is not touched.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0BA5_E0F5_109E);
        let tau = std::f64::consts::TAU;
        let phase_rad = (rng.random::<f64>() * tau, rng.random::<f64>() * tau);
        Self { motion, phase_rad }
    }

    /// The configuration.
    pub fn motion(&self) -> &BaseMotion {
        &self.motion
    }

    /// `(roll, pitch)` at `t_s` (rad).
    pub fn roll_pitch_rad(&self, t_s: f64) -> (f64, f64) {
        let m = &self.motion;
        let tau = std::f64::consts::TAU;
        let roll = m.roll_rad
            + m.roll_amplitude_rad * (tau * m.roll_frequency_hz * t_s + self.phase_rad.0).sin();
        let pitch = m.pitch_rad
            + m.pitch_amplitude_rad * (tau * m.pitch_frequency_hz * t_s + self.phase_rad.1).sin();
        (roll, pitch)
    }

    /// Rover body → truth frame at `t_s`.
    pub fn rotation(&self, t_s: f64) -> UnitQuaternion<f64> {
        let (roll, pitch) = self.roll_pitch_rad(t_s);
        UnitQuaternion::from_euler_angles(roll, pitch, 0.0)
    }

    /// Tether exit position at `t_s` (m, truth frame).
    pub fn exit_m(&self, t_s: f64) -> Vector3<f64> {
        let up = Vector3::new(0.0, 0.0, self.motion.exit_height_m);
        self.rotation(t_s) * up - up
    }

    /// Tether exit velocity at `t_s` (m/s), by a central difference over 1 ms (the motion
    /// is smooth and slow).
    pub fn exit_velocity_mps(&self, t_s: f64) -> Vector3<f64> {
        let h = 5e-4;
        (self.exit_m(t_s + h) - self.exit_m(t_s - h)) / (2.0 * h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rocking() -> BaseMotion {
        BaseMotion {
            roll_rad: 0.02,
            pitch_rad: -0.03,
            roll_amplitude_rad: 0.05,
            roll_frequency_hz: 0.2,
            pitch_amplitude_rad: 0.04,
            pitch_frequency_hz: 0.13,
            exit_height_m: 0.5,
        }
    }

    #[test]
    fn the_pose_rocks_about_its_mean_with_its_amplitude() {
        let p = BasePose::new(rocking(), 7);
        let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
        for k in 0..20_000 {
            let (r, q) = p.roll_pitch_rad(k as f64 * 0.01);
            lo = (lo.0.min(r), lo.1.min(q));
            hi = (hi.0.max(r), hi.1.max(q));
        }
        assert!(
            (hi.0 - 0.07).abs() < 1e-4 && (lo.0 + 0.03).abs() < 1e-4,
            "{lo:?} {hi:?}"
        );
        assert!(
            (hi.1 - 0.01).abs() < 1e-4 && (lo.1 + 0.07).abs() < 1e-4,
            "{lo:?} {hi:?}"
        );
        // Another seed, another phase; the level base does not move.
        assert_ne!(
            p.roll_pitch_rad(0.0),
            BasePose::new(rocking(), 8).roll_pitch_rad(0.0)
        );
        let level = BasePose::new(BaseMotion::default(), 7);
        assert!(!BaseMotion::default().is_moving());
        assert_eq!(level.exit_m(3.0), Vector3::zeros());
    }

    #[test]
    fn the_exit_swings_on_its_lever_and_its_velocity_is_the_derivative() {
        let p = BasePose::new(rocking(), 3);
        for t in [0.0, 1.3, 4.0] {
            let e = p.exit_m(t);
            // On a sphere of radius h about the axis point (0, 0, −h).
            let r = (e + Vector3::new(0.0, 0.0, 0.5)).norm();
            assert!((r - 0.5).abs() < 1e-12, "{r}");
            // Pitch leans the exit toward +x, roll toward −y.
            let (roll, pitch) = p.roll_pitch_rad(t);
            assert!((e.x - 0.5 * pitch.sin() * roll.cos()).abs() < 1e-12);
            assert!((e.y + 0.5 * roll.sin()).abs() < 1e-12);
            let fd = (p.exit_m(t + 1e-6) - p.exit_m(t - 1e-6)) / 2e-6;
            assert!((p.exit_velocity_mps(t) - fd).norm() < 1e-6);
        }
    }
}
