//! Lumped-mass dynamic tether (issue 3 item 1). Pure and deterministic.
//!
//! The free tether (unstretched length `L`, from the base sensor's exit point to the drone's
//! attachment point) is cut into `N` equal segments of rest length `l = L/N`. Node 0 is
//! fixed at the base exit point (the base frame's origin), node `N` is attached to the
//! drone and moves as the drone prescribes; nodes `1..N-1` carry the tether's mass
//! (`ρ·l` each). Forces on the free nodes:
//!
//! * axial: a tension-only spring–dashpot per segment, `f = EA·ε + c·ε̇` for `ε > 0`, zero
//!   when slack (a cable cannot push). `c` is set from a damping ratio of the highest
//!   segment mode, see [`TetherParams::axial_damping_ratio`];
//! * bending: the discrete energy `E_b = EI/(2 l³) Σ |x_{i+1} − 2x_i + x_{i−1}|²` (pinned,
//!   moment-free ends: both gimbals rotate freely);
//! * quadratic aerodynamic drag on each segment (normal and tangential parts of the relative
//!   air velocity, cylinder of the tether's diameter), half to each end node;
//! * gravity `−g·ẑ`, configurable (Earth 9.81, Mars 3.71, Moon 1.62 m/s²).
//!
//! The winch changes `L`; all segment rest lengths (and node masses) are rescaled
//! uniformly. The along-cable flow of material this implies is not resolved: its momentum
//! flux `ρ·v²` is below 0.01 N at the winch's line speeds, under 0.3 % of the tension.
//!
//! Integrator: semi-implicit (symplectic) Euler, `v += dt·a(x, v); x += dt·v`. For the
//! undamped linear part it is stable for `dt < 2/ω_max`; the stiffest mode is the axial
//! segment mode `ω_max = (2/l)·sqrt(EA/ρ)` (a wave crossing one segment), reduced by the
//! damping ratio ζ to `dt < (2/ω)(sqrt(1+ζ²) − ζ)`. [`Tether::stable_dt_s`] returns that
//! bound (also checking the bending mode `ω_b = (4/l²)·sqrt(EI/ρ)`) times a safety factor
//! of 0.3. The factor is measured, not derived: segments switch between taut and slack
//! (a cable cannot push), which the linear bound ignores; an undamped chain kicked at its
//! end blows up at 0.5, keeps a 2·10⁻⁵ J energy band at 0.4 and a 5·10⁻⁷ J band at 0.3
//! (tests/sim_physics.rs). The simulator subdivides every sensor period into that many steps, so the step
//! shrinks automatically on a short tether (take-off) and grows on a long one. The
//! symplectic scheme does not add energy: undamped, a resting chain keeps its energy to
//! within the scheme's bounded oscillation (tested).

use nalgebra::Vector3;

/// Physical parameters of the tether and its environment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TetherParams {
    /// Mass per length (kg/m); the paper's silicone cable: 0.022.
    pub linear_density_kg_m: f64,
    /// Axial stiffness `EA` (N).
    pub axial_stiffness_n: f64,
    /// Damping ratio of the highest axial segment mode (dimensionless). It sets the strain
    /// rate damping `c = 2ζ·l·sqrt(EA·ρ)` (N·s); 0 disables axial damping.
    pub axial_damping_ratio: f64,
    /// Bending stiffness `EI` (N·m²); 0 disables bending.
    pub bending_stiffness_nm2: f64,
    /// Tether diameter (m), for drag.
    pub diameter_m: f64,
    /// Drag coefficient of the cylinder in cross-flow (dimensionless); 0 disables drag.
    pub drag_coefficient_normal: f64,
    /// Skin-friction coefficient along the cable (dimensionless).
    pub drag_coefficient_tangential: f64,
    /// Air density (kg/m³): Earth 1.2, Mars 0.02, Moon 0.
    pub air_density_kg_m3: f64,
    /// Gravitational acceleration (m/s², pointing down).
    pub gravity_mps2: f64,
    /// Linear damping of every node against the ground frame (1/s). 0 in flight; only
    /// used to settle a chain quickly in tests (it does not change the static shape).
    pub linear_damping_per_s: f64,
}

impl Default for TetherParams {
    fn default() -> Self {
        Self {
            linear_density_kg_m: 0.022,
            axial_stiffness_n: 5000.0,
            axial_damping_ratio: 0.5,
            bending_stiffness_nm2: 2.0e-4,
            diameter_m: 0.003,
            drag_coefficient_normal: 1.2,
            drag_coefficient_tangential: 0.01,
            air_density_kg_m3: 1.2,
            gravity_mps2: 9.81,
            linear_damping_per_s: 0.0,
        }
    }
}

/// The lumped-mass cable state.
#[derive(Debug, Clone)]
pub struct Tether {
    /// Parameters.
    params: TetherParams,
    /// Node positions (m, base frame); `pos[0]` is the base exit, `pos[N]` the drone end.
    pos: Vec<Vector3<f64>>,
    /// Node velocities (m/s).
    vel: Vec<Vector3<f64>>,
    /// Force accumulator (N), reused between steps.
    force: Vec<Vector3<f64>>,
    /// Unstretched free length `L` (m).
    rest_length_m: f64,
    /// Axial force of every segment after the last step (N).
    seg_tension_n: Vec<f64>,
    /// A free node caught on an obstacle (a snag, a fault scenario): its index and where
    /// it is held.
    pinned: Option<(usize, Vector3<f64>)>,
    /// Velocity of the base exit (m/s): zero unless the base moves ([`Tether::set_base`]).
    base_vel: Vector3<f64>,
}

impl Tether {
    /// A tether of `segments` segments at rest on the straight line from `base_m` to
    /// `end_m`, with unstretched length `rest_length_m`.
    pub fn straight(
        params: TetherParams,
        segments: usize,
        base_m: Vector3<f64>,
        end_m: Vector3<f64>,
        rest_length_m: f64,
    ) -> Self {
        let n = segments.max(2);
        let pos: Vec<Vector3<f64>> = (0..=n)
            .map(|i| base_m + (end_m - base_m) * (i as f64 / n as f64))
            .collect();
        Self {
            params,
            vel: vec![Vector3::zeros(); n + 1],
            force: vec![Vector3::zeros(); n + 1],
            seg_tension_n: vec![0.0; n],
            pos,
            rest_length_m,
            pinned: None,
            base_vel: Vector3::zeros(),
        }
    }

    /// A tether through given node positions (m), at rest.
    pub fn from_nodes(
        params: TetherParams,
        nodes_m: Vec<Vector3<f64>>,
        rest_length_m: f64,
    ) -> Self {
        let n = nodes_m.len() - 1;
        Self {
            params,
            vel: vec![Vector3::zeros(); n + 1],
            force: vec![Vector3::zeros(); n + 1],
            seg_tension_n: vec![0.0; n],
            pos: nodes_m,
            rest_length_m,
            pinned: None,
            base_vel: Vector3::zeros(),
        }
    }

    /// Number of segments `N`.
    pub fn segments(&self) -> usize {
        self.pos.len() - 1
    }

    /// Parameters.
    pub fn params(&self) -> &TetherParams {
        &self.params
    }

    /// Unstretched free length `L` (m).
    pub fn rest_length_m(&self) -> f64 {
        self.rest_length_m
    }

    /// Sets the unstretched free length (the winch paid out or reeled in), m.
    pub fn set_rest_length_m(&mut self, length_m: f64) {
        self.rest_length_m = length_m;
    }

    /// Moves the base end (node 0, the tether exit) to `pos_m` with velocity `vel_mps`
    /// (a rocking base); by default it stays at the origin.
    pub fn set_base(&mut self, pos_m: Vector3<f64>, vel_mps: Vector3<f64>) {
        self.pos[0] = pos_m;
        self.base_vel = vel_mps;
        self.vel[0] = vel_mps;
    }

    /// Catches free node `node` (`1..N`) where it is now, as an obstacle would (a snag):
    /// from now on it does not move. Out-of-range indices are ignored.
    pub fn pin_node(&mut self, node: usize) {
        if node >= 1 && node < self.segments() {
            self.pinned = Some((node, self.pos[node]));
        }
    }

    /// Length of the cable along its nodes (m): the rest length plus its stretch.
    pub fn path_length_m(&self) -> f64 {
        self.pos.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
    }

    /// Node positions (m, base frame).
    pub fn nodes_m(&self) -> &[Vector3<f64>] {
        &self.pos
    }

    /// Node velocities (m/s).
    pub fn velocities_mps(&self) -> &[Vector3<f64>] {
        &self.vel
    }

    /// Segment rest length `l` (m).
    fn seg_rest_m(&self) -> f64 {
        self.rest_length_m / self.segments() as f64
    }

    /// Largest stable step for the current length (s), with a safety factor 0.3 (module
    /// docs).
    pub fn stable_dt_s(&self) -> f64 {
        let p = &self.params;
        let l = self.seg_rest_m();
        let omega_axial = 2.0 / l * (p.axial_stiffness_n / p.linear_density_kg_m).sqrt();
        let z = p.axial_damping_ratio;
        let dt_axial = 2.0 / omega_axial * ((1.0 + z * z).sqrt() - z);
        let omega_bend = 4.0 / (l * l) * (p.bending_stiffness_nm2 / p.linear_density_kg_m).sqrt();
        let dt_bend = if omega_bend > 0.0 {
            2.0 / omega_bend
        } else {
            f64::INFINITY
        };
        0.3 * dt_axial.min(dt_bend)
    }

    /// Advances by `dt_s` with the drone end moved to `end_m` with velocity `end_vel_mps`
    /// (the drone's state at the end of the step); `wind_mps` is the air velocity.
    /// Returns the force the tether exerts on the drone (N, base frame).
    pub fn step(
        &mut self,
        dt_s: f64,
        end_m: Vector3<f64>,
        end_vel_mps: Vector3<f64>,
        wind_mps: Vector3<f64>,
    ) -> Vector3<f64> {
        let n = self.segments();
        self.accumulate_forces(wind_mps);
        let m = self.params.linear_density_kg_m * self.seg_rest_m();
        let inv_m = 1.0 / m;
        for i in 1..n {
            let a = self.force[i] * inv_m;
            self.vel[i] += a * dt_s;
            self.pos[i] += self.vel[i] * dt_s;
        }
        if let Some((i, p)) = self.pinned {
            self.pos[i] = p;
            self.vel[i] = Vector3::zeros();
        }
        self.pos[n] = end_m;
        self.vel[n] = end_vel_mps;
        self.vel[0] = self.base_vel;
        // Force on the drone: the last segment's pull plus half that segment's weight
        // (the end node's lumped mass rides on the drone).
        self.force[n] + Vector3::new(0.0, 0.0, -0.5 * m * self.params.gravity_mps2)
    }

    /// Fills `self.force` (all nodes; end nodes get the cable forces acting on them) and
    /// `self.seg_tension_n`.
    fn accumulate_forces(&mut self, wind_mps: Vector3<f64>) {
        let p = self.params;
        let n = self.segments();
        let l = self.seg_rest_m();
        let m = p.linear_density_kg_m * l;
        let weight = Vector3::new(0.0, 0.0, -m * p.gravity_mps2);
        for i in 0..=n {
            self.force[i] = if i == 0 || i == n {
                Vector3::zeros()
            } else {
                weight - self.vel[i] * (p.linear_damping_per_s * m)
            };
        }
        let c_axial =
            2.0 * p.axial_damping_ratio * l * (p.axial_stiffness_n * p.linear_density_kg_m).sqrt();
        let drag_k = 0.5 * p.air_density_kg_m3 * p.diameter_m;
        for s in 0..n {
            let d = self.pos[s + 1] - self.pos[s];
            let len = d.norm();
            if len < 1e-12 {
                self.seg_tension_n[s] = 0.0;
                continue;
            }
            let u = d / len;
            let strain = (len - l) / l;
            let dv = self.vel[s + 1] - self.vel[s];
            let strain_rate = dv.dot(&u) / l;
            let f = if strain > 0.0 {
                (p.axial_stiffness_n * strain + c_axial * strain_rate).max(0.0)
            } else {
                0.0
            };
            self.seg_tension_n[s] = f;
            let fv = u * f;
            self.force[s] += fv;
            self.force[s + 1] -= fv;
            if drag_k > 0.0 && p.drag_coefficient_normal > 0.0 {
                let v_rel = (self.vel[s] + self.vel[s + 1]) * 0.5 - wind_mps;
                let vt = u * v_rel.dot(&u);
                let vn = v_rel - vt;
                let fd = -(vn * (p.drag_coefficient_normal * vn.norm())
                    + vt * (std::f64::consts::PI * p.drag_coefficient_tangential * vt.norm()))
                    * (drag_k * len);
                self.force[s] += fd * 0.5;
                self.force[s + 1] += fd * 0.5;
            }
        }
        if p.bending_stiffness_nm2 > 0.0 {
            let k = p.bending_stiffness_nm2 / (l * l * l);
            for i in 1..n {
                let c = (self.pos[i + 1] - self.pos[i] * 2.0 + self.pos[i - 1]) * k;
                self.force[i - 1] -= c;
                self.force[i] += c * 2.0;
                self.force[i + 1] -= c;
            }
        }
    }

    /// Axial force in the first segment, at the base exit (N).
    pub fn base_tension_n(&self) -> f64 {
        self.seg_tension_n[0]
    }

    /// Axial force in the last segment, at the drone (N).
    pub fn drone_tension_n(&self) -> f64 {
        self.seg_tension_n[self.segments() - 1]
    }

    /// Axial force of every segment after the last step (N).
    pub fn segment_tensions_n(&self) -> &[f64] {
        &self.seg_tension_n
    }

    /// Unit tangent of the cable at the base exit, pointing away from the base: the
    /// second-order extrapolation `1.5·u₀ − 0.5·u₁` of the first two segment directions.
    pub fn base_tangent(&self) -> Vector3<f64> {
        let u0 = (self.pos[1] - self.pos[0]).normalize();
        let u1 = (self.pos[2] - self.pos[1]).normalize();
        (u0 * 1.5 - u1 * 0.5).normalize()
    }

    /// Unit tangent of the cable at the drone, pointing away from the base (same
    /// extrapolation from the last two segments).
    pub fn drone_tangent(&self) -> Vector3<f64> {
        let n = self.segments();
        let u0 = (self.pos[n] - self.pos[n - 1]).normalize();
        let u1 = (self.pos[n - 1] - self.pos[n - 2]).normalize();
        (u0 * 1.5 - u1 * 0.5).normalize()
    }

    /// Mechanical energy of the free nodes and the springs (J): kinetic + gravitational
    /// (z = 0 reference) + axial elastic + bending.
    pub fn energy_j(&self) -> f64 {
        let p = &self.params;
        let n = self.segments();
        let l = self.seg_rest_m();
        let m = p.linear_density_kg_m * l;
        let mut e = 0.0;
        for i in 1..n {
            e += 0.5 * m * self.vel[i].norm_squared() + m * p.gravity_mps2 * self.pos[i].z;
        }
        for s in 0..n {
            let strain = ((self.pos[s + 1] - self.pos[s]).norm() - l) / l;
            if strain > 0.0 {
                e += 0.5 * p.axial_stiffness_n * strain * strain * l;
            }
        }
        if p.bending_stiffness_nm2 > 0.0 {
            let k = p.bending_stiffness_nm2 / (l * l * l);
            for i in 1..n {
                e += 0.5
                    * k
                    * (self.pos[i + 1] - self.pos[i] * 2.0 + self.pos[i - 1]).norm_squared();
            }
        }
        e
    }

    /// Largest node speed (m/s), for settling checks.
    pub fn max_speed_mps(&self) -> f64 {
        self.vel.iter().map(|v| v.norm()).fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_taut_tether_has_the_elastic_tension() {
        // A weightless taut segment chain stretched by 0.1 %: tension EA·ε everywhere.
        let p = TetherParams {
            gravity_mps2: 0.0,
            ..TetherParams::default()
        };
        let end = Vector3::new(3.0, 0.0, 4.0);
        let mut t = Tether::straight(p, 20, Vector3::zeros(), end, 5.0 / 1.001);
        let dt = t.stable_dt_s();
        for _ in 0..2000 {
            t.step(dt, end, Vector3::zeros(), Vector3::zeros());
        }
        let want = p.axial_stiffness_n * 0.001;
        for f in t.segment_tensions_n() {
            assert!((f - want).abs() < 1e-3 * want, "{f} vs {want}");
        }
        assert!((t.base_tangent() - end.normalize()).norm() < 1e-9);
    }

    #[test]
    fn a_moved_base_end_carries_the_cable() {
        let p = TetherParams::default();
        let end = Vector3::new(1.0, 0.0, 2.0);
        let mut t = Tether::straight(p, 24, Vector3::zeros(), end, end.norm() * 0.999);
        let dt = t.stable_dt_s();
        // The exit moves 1 cm along +y at 1 cm/s, the drone end stays: the first free node
        // follows it, the base tangent tilts toward −y.
        for k in 0..(2.0 / dt) as usize {
            let y = (k as f64 * dt * 0.01).min(0.01);
            t.set_base(Vector3::new(0.0, y, 0.0), Vector3::new(0.0, 0.01, 0.0));
            t.step(dt, end, Vector3::zeros(), Vector3::zeros());
        }
        assert_eq!(t.nodes_m()[0], Vector3::new(0.0, 0.01, 0.0));
        assert!(t.nodes_m()[1].y > 0.005, "{}", t.nodes_m()[1]);
        assert!(t.base_tangent().y < 0.0, "{}", t.base_tangent());
    }

    #[test]
    fn stable_step_shrinks_with_segment_length() {
        let p = TetherParams::default();
        let a = Tether::straight(p, 24, Vector3::zeros(), Vector3::z(), 4.0);
        let b = Tether::straight(p, 24, Vector3::zeros(), Vector3::z(), 1.0);
        assert!(b.stable_dt_s() < a.stable_dt_s() * 0.3);
        assert!(a.stable_dt_s() > 1e-5 && a.stable_dt_s() < 1e-3);
    }
}
