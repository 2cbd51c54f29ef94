//! Reference trajectories (issue 3 item 3). Pure.
//!
//! A flight is one polyline the reference point runs along at a piecewise constant
//! speed: vertical take-off from the pad to the flight height, a straight transfer leg to
//! the shape's start, the shape itself (`laps` times), a transfer back above the pad and
//! the descent. Shapes are centred on the base (or `center_m`) at `height_m`:
//!
//! * circle of radius `size_m`;
//! * equilateral triangle of side `size_m`, centroid at the centre (sharp corners);
//! * figure-eight (lemniscate of Gerono) `x = s·sin θ`, `y = s·sin θ·cos θ`, `s = size_m`,
//!   which passes over the centre twice per lap;
//! * sine: the circle with a sinusoidal altitude `z = h + A·sin(kθ)`;
//! * waypoints: a seeded random sequence inside the disc of radius `size_m` and a height
//!   band around `height_m` (out-of-distribution tests).
//!
//! The speed along the shape is constant (the paper's 0.2 m/s); corners are sharp in the
//! reference, the drone's position controller rounds them as a real one would.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Trajectory shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Shape {
    /// Circle of radius `size_m`.
    Circle,
    /// Equilateral triangle of side `size_m`.
    Triangle,
    /// Figure-eight of half-width `size_m`.
    Eight,
    /// Circle of radius `size_m` with a sinusoidal altitude.
    Sine,
    /// Seeded random waypoints within radius `size_m`.
    Waypoints,
}

impl Shape {
    /// Every shape, in the order of the command line's help.
    pub const ALL: [Shape; 5] = [
        Shape::Circle,
        Shape::Triangle,
        Shape::Eight,
        Shape::Sine,
        Shape::Waypoints,
    ];
    /// The shape of a lower-case name (`as_str`'s inverse).
    pub fn from_name(name: &str) -> Option<Shape> {
        Shape::ALL.into_iter().find(|s| s.as_str() == name)
    }
    /// Lower-case name as on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            Shape::Circle => "circle",
            Shape::Triangle => "triangle",
            Shape::Eight => "eight",
            Shape::Sine => "sine",
            Shape::Waypoints => "waypoints",
        }
    }
}

/// Geometry and timing of a flight's reference path.
#[derive(Debug, Clone, PartialEq)]
pub struct PathSpec {
    /// Shape.
    pub shape: Shape,
    /// Characteristic size: radius (circle, sine), side (triangle), half-width (eight),
    /// disc radius (waypoints) (m).
    pub size_m: f64,
    /// Flight height of the shape above the base exit point (m).
    pub height_m: f64,
    /// Horizontal centre of the shape in the base frame (m).
    pub center_m: [f64; 2],
    /// Speed along the shape and transfer legs (m/s).
    pub speed_mps: f64,
    /// Vertical speed of take-off and descent (m/s).
    pub vertical_speed_mps: f64,
    /// Number of laps of the shape (waypoints: number of waypoints / 4).
    pub laps: f64,
    /// Pad position: attachment point of the landed drone in the base frame (m).
    pub pad_m: [f64; 3],
    /// Sinusoidal altitude amplitude for `Sine` (m).
    pub sine_amplitude_m: f64,
    /// Altitude periods per lap for `Sine`.
    pub sine_periods_per_lap: f64,
    /// Seed for the waypoint sequence.
    pub seed: u64,
    /// Traverse the shape clockwise (seen from above): the shape mirrored across the
    /// line through its centre along x, so a circle starts at the same point and turns the
    /// other way.
    pub clockwise: bool,
}

/// Reference state at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Position (m, base frame).
    pub pos_m: Vector3<f64>,
    /// Velocity (m/s).
    pub vel_mps: Vector3<f64>,
    /// Whether the drone is still on the pad or has landed again (before take-off / after
    /// the descent).
    pub on_ground: bool,
}

/// A reference path: vertices with the time the reference passes each.
#[derive(Debug, Clone)]
pub struct Trajectory {
    /// Vertices (m).
    pts: Vec<Vector3<f64>>,
    /// Time at each vertex (s), increasing.
    times_s: Vec<f64>,
    /// Time at which the shape starts and ends (s).
    shape_window_s: (f64, f64),
    /// Horizontal centre of the shape (m).
    center_m: [f64; 2],
}

/// Samples per lap of a curved shape.
const CURVE_SAMPLES: usize = 720;

impl Trajectory {
    /// Builds the full flight path for a spec.
    pub fn new(spec: &PathSpec) -> Self {
        let c = Vector3::new(spec.center_m[0], spec.center_m[1], spec.height_m);
        let s = spec.size_m;
        let laps = spec.laps.max(0.0);
        let curve = |n_laps: f64, f: &dyn Fn(f64) -> Vector3<f64>| -> Vec<Vector3<f64>> {
            let n = ((CURVE_SAMPLES as f64) * n_laps).ceil().max(2.0) as usize;
            (0..=n)
                .map(|i| f(i as f64 / n as f64 * n_laps * std::f64::consts::TAU))
                .collect()
        };
        let shape_pts: Vec<Vector3<f64>> = match spec.shape {
            Shape::Circle => curve(laps, &|th| {
                c + Vector3::new(s * th.cos(), s * th.sin(), 0.0)
            }),
            Shape::Sine => {
                let (a, k) = (spec.sine_amplitude_m, spec.sine_periods_per_lap);
                curve(laps, &|th| {
                    c + Vector3::new(s * th.cos(), s * th.sin(), a * (k * th).sin())
                })
            }
            Shape::Eight => curve(laps, &|th| {
                c + Vector3::new(s * th.sin(), s * th.sin() * th.cos(), 0.0)
            }),
            Shape::Triangle => {
                let r = s / 3f64.sqrt();
                let corners: Vec<Vector3<f64>> = (0..3)
                    .map(|k| {
                        let a =
                            std::f64::consts::FRAC_PI_2 + k as f64 * std::f64::consts::TAU / 3.0;
                        c + Vector3::new(r * a.cos(), r * a.sin(), 0.0)
                    })
                    .collect();
                let n = (3.0 * laps).round().max(1.0) as usize;
                (0..=n).map(|i| corners[i % 3]).collect()
            }
            Shape::Waypoints => {
                let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x5741_5950);
                let n = (4.0 * laps).round().max(2.0) as usize;
                (0..n)
                    .map(|_| {
                        let rad = s * rng.random::<f64>().sqrt();
                        let az = rng.random::<f64>() * std::f64::consts::TAU;
                        let dz = (rng.random::<f64>() - 0.5) * 0.6 * spec.height_m.min(2.0);
                        c + Vector3::new(rad * az.cos(), rad * az.sin(), dz)
                    })
                    .collect()
            }
        };
        let shape_pts: Vec<Vector3<f64>> = if spec.clockwise {
            shape_pts
                .into_iter()
                .map(|p| Vector3::new(p.x, 2.0 * c.y - p.y, p.z))
                .collect()
        } else {
            shape_pts
        };
        let pad = Vector3::from(spec.pad_m);
        let above_pad = Vector3::new(pad.x, pad.y, spec.height_m);
        let first = shape_pts[0];
        let last = *shape_pts.last().unwrap_or(&first);
        let mut pts = vec![pad, above_pad];
        let mut times = vec![0.0, (spec.height_m - pad.z).abs() / spec.vertical_speed_mps];
        let push = |pts: &mut Vec<Vector3<f64>>, times: &mut Vec<f64>, p: Vector3<f64>, v: f64| {
            let prev = *pts.last().unwrap_or(&p);
            let d = (p - prev).norm();
            if d < 1e-9 {
                return;
            }
            let t = times.last().copied().unwrap_or(0.0) + d / v;
            pts.push(p);
            times.push(t);
        };
        push(&mut pts, &mut times, first, spec.speed_mps);
        let t_shape0 = *times.last().unwrap_or(&0.0);
        for p in &shape_pts[1..] {
            push(&mut pts, &mut times, *p, spec.speed_mps);
        }
        let t_shape1 = *times.last().unwrap_or(&0.0);
        let _ = last;
        push(&mut pts, &mut times, above_pad, spec.speed_mps);
        push(&mut pts, &mut times, pad, spec.vertical_speed_mps);
        Self {
            pts,
            times_s: times,
            shape_window_s: (t_shape0, t_shape1),
            center_m: spec.center_m,
        }
    }

    /// Total duration from take-off to touch-down (s).
    pub fn duration_s(&self) -> f64 {
        *self.times_s.last().unwrap_or(&0.0)
    }

    /// Start and end of the shape itself (s).
    pub fn shape_window_s(&self) -> (f64, f64) {
        self.shape_window_s
    }

    /// Times of the shape's turn points (s), within the shape window: vertices where the
    /// path turns by more than 30° (triangle corners, waypoints, the joins with the
    /// transfer legs) and vertices where the horizontal distance from the shape's centre
    /// has a strict local maximum (the figure-eight's tips, where the drone reverses toward
    /// the origin; corners are both). Circles have only their joins.
    pub fn turn_times_s(&self) -> Vec<f64> {
        let (a, b) = self.shape_window_s;
        let c = Vector3::new(self.center_m[0], self.center_m[1], 0.0);
        let horiz = |v: Vector3<f64>| Vector3::new(v.x, v.y, 0.0);
        let dist = |k: usize| horiz(self.pts[k] - c).norm();
        let cos_30 = 30f64.to_radians().cos();
        (1..self.pts.len().saturating_sub(1))
            .filter(|&k| self.times_s[k] >= a - 1e-9 && self.times_s[k] <= b + 1e-9)
            .filter(|&k| {
                let u = horiz(self.pts[k] - self.pts[k - 1]);
                let w = horiz(self.pts[k + 1] - self.pts[k]);
                let sharp = u.norm() > 1e-9
                    && w.norm() > 1e-9
                    && u.normalize().dot(&w.normalize()) < cos_30;
                let tip = dist(k) > dist(k - 1) + 1e-9 && dist(k) > dist(k + 1) + 1e-9;
                sharp || tip
            })
            .map(|k| self.times_s[k])
            .collect()
    }

    /// Reference at time `t_s` (clamped to the path's ends).
    pub fn at(&self, t_s: f64) -> Reference {
        let n = self.times_s.len();
        if t_s <= 0.0 || n < 2 {
            return Reference {
                pos_m: self.pts[0],
                vel_mps: Vector3::zeros(),
                on_ground: true,
            };
        }
        if t_s >= self.times_s[n - 1] {
            return Reference {
                pos_m: self.pts[n - 1],
                vel_mps: Vector3::zeros(),
                on_ground: true,
            };
        }
        let k = self.times_s.partition_point(|&t| t <= t_s).clamp(1, n - 1);
        let (t0, t1) = (self.times_s[k - 1], self.times_s[k]);
        let (p0, p1) = (self.pts[k - 1], self.pts[k]);
        let u = (t_s - t0) / (t1 - t0);
        Reference {
            pos_m: p0 + (p1 - p0) * u,
            vel_mps: (p1 - p0) / (t1 - t0),
            on_ground: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(shape: Shape) -> PathSpec {
        PathSpec {
            shape,
            size_m: 1.5,
            height_m: 2.0,
            center_m: [0.0, 0.0],
            speed_mps: 0.2,
            vertical_speed_mps: 0.3,
            laps: 1.0,
            pad_m: [0.1, 0.0, 0.3],
            sine_amplitude_m: 0.4,
            sine_periods_per_lap: 3.0,
            seed: 1,
            clockwise: false,
        }
    }

    #[test]
    fn clockwise_turns_the_other_way() {
        // The sign of the vertical component of (r × v) on the shape is the direction.
        let turn = |clockwise: bool| {
            let t = Trajectory::new(&PathSpec {
                clockwise,
                ..spec(Shape::Circle)
            });
            let (a, b) = t.shape_window_s();
            let r = t.at(0.5 * (a + b));
            r.pos_m.x * r.vel_mps.y - r.pos_m.y * r.vel_mps.x
        };
        assert!(turn(false) > 0.1, "{}", turn(false));
        assert!(turn(true) < -0.1, "{}", turn(true));
    }

    #[test]
    fn constant_speed_on_the_shape_and_geometry() {
        for shape in [
            Shape::Circle,
            Shape::Triangle,
            Shape::Eight,
            Shape::Sine,
            Shape::Waypoints,
        ] {
            let tr = Trajectory::new(&spec(shape));
            let (a, b) = tr.shape_window_s();
            assert!(b > a + 10.0, "{shape:?}");
            let mut t = a + 0.01;
            while t < b - 0.01 {
                let r = tr.at(t);
                assert!((r.vel_mps.norm() - 0.2).abs() < 1e-9, "{shape:?} at {t}");
                if shape == Shape::Circle {
                    let h = (r.pos_m.x.powi(2) + r.pos_m.y.powi(2)).sqrt();
                    assert!((h - 1.5).abs() < 1e-3 && (r.pos_m.z - 2.0).abs() < 1e-12);
                }
                t += 0.37;
            }
        }
        // Circle lap length 2π·1.5 at 0.2 m/s.
        let tr = Trajectory::new(&spec(Shape::Circle));
        let (a, b) = tr.shape_window_s();
        assert!(((b - a) - std::f64::consts::TAU * 1.5 / 0.2).abs() < 0.05);
    }

    #[test]
    fn starts_and_ends_on_the_pad_with_vertical_legs() {
        let tr = Trajectory::new(&spec(Shape::Triangle));
        let r0 = tr.at(0.0);
        assert!(r0.on_ground && (r0.pos_m - Vector3::new(0.1, 0.0, 0.3)).norm() < 1e-12);
        let r = tr.at(1.0);
        assert!((r.vel_mps - Vector3::new(0.0, 0.0, 0.3)).norm() < 1e-12);
        let end = tr.at(tr.duration_s() - 0.5);
        assert!((end.vel_mps - Vector3::new(0.0, 0.0, -0.3)).norm() < 1e-12);
        assert!(tr.at(tr.duration_s() + 1.0).on_ground);
    }

    #[test]
    fn turn_points_are_the_corners_and_the_eights_tips() {
        // Triangle, 1 lap: the shape's first corner (join with the transfer leg), the two
        // corners after it, and the last (join with the return), a side (1.5 m) apart.
        let tr = Trajectory::new(&spec(Shape::Triangle));
        let turns = tr.turn_times_s();
        let (a, b) = tr.shape_window_s();
        assert_eq!(turns.len(), 4, "{turns:?}");
        assert!((turns[0] - a).abs() < 1e-9 && (turns[3] - b).abs() < 1e-9);
        for w in turns.windows(2) {
            assert!((w[1] - w[0] - 1.5 / 0.2).abs() < 1e-9, "{turns:?}");
        }
        // Figure-eight, 1 lap: the joins at the centre and the two tips (|x| = size,
        // y = 0), where the drone turns back toward the origin.
        let tr = Trajectory::new(&spec(Shape::Eight));
        let turns = tr.turn_times_s();
        assert_eq!(turns.len(), 4, "{turns:?}");
        for t in &turns[1..3] {
            let p = tr.at(*t).pos_m;
            assert!((p.x.abs() - 1.5).abs() < 1e-6 && p.y.abs() < 1e-6, "{p}");
        }
        // Circle: only the joins with the transfer legs.
        assert_eq!(
            Trajectory::new(&spec(Shape::Circle)).turn_times_s().len(),
            2
        );
    }
}
