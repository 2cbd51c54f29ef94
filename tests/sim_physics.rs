//! Validation of the tether simulator (issue 3 item 6): the settled lumped-mass shape
//! against an analytic catenary through both end points (computed here, independently
//! of `tetherloc::estimator::catenary`), energy behaviour of a hanging chain, the tension controller
//! through a circle flight, determinism, and the honesty rule (the simulator never uses
//! the estimator's catenary).

use nalgebra::Vector3;
use tetherloc::sim::tether::{Tether, TetherParams};
use tetherloc::sim::{simulate, FlightSim, FlightSpec, Shape, SimConfig};

/// Cable with drag and bending off. `settle_per_s > 0` adds the settling damping (linear
/// against the ground and axial: neither changes the static shape; without the axial
/// part a nearly inextensible chain keeps rattling between slack and taut); 0 is the
/// conservative cable.
fn ideal_params(settle_per_s: f64) -> TetherParams {
    TetherParams {
        axial_stiffness_n: 2.0e5, // practically inextensible: ε ≈ 1e-5
        axial_damping_ratio: if settle_per_s > 0.0 { 0.5 } else { 0.0 },
        bending_stiffness_nm2: 0.0,
        drag_coefficient_normal: 0.0,
        drag_coefficient_tangential: 0.0,
        linear_damping_per_s: settle_per_s,
        ..TetherParams::default()
    }
}

fn settle(t: &mut Tether, end: Vector3<f64>, max_s: f64) {
    let dt = t.stable_dt_s();
    let steps = (max_s / dt) as usize;
    for k in 0..steps {
        t.step(dt, end, Vector3::zeros(), Vector3::zeros());
        if k % 1000 == 0 && k > 0 && t.max_speed_mps() < 1e-6 {
            break;
        }
    }
}

/// Analytic catenary `z = a·cosh((x − x0)/a) + c` through (0, 0) and (h, v) with arc
/// length `len`, as a function of arc length from the origin: returns (x, z).
struct Catenary {
    a: f64,
    x0: f64,
    c: f64,
}

impl Catenary {
    fn through(h: f64, v: f64, len: f64) -> Self {
        // sqrt(L² − v²) = 2a·sinh(h/(2a)); the left side is fixed, the right decreases
        // monotonically in a: bisection on log a.
        let target = (len * len - v * v).sqrt();
        let f = |a: f64| 2.0 * a * (h / (2.0 * a)).sinh() - target;
        let (mut lo, mut hi) = (1e-3f64, 1e4f64);
        assert!(f(lo) > 0.0 && f(hi) < 0.0);
        for _ in 0..200 {
            let mid = (lo * hi).sqrt();
            if f(mid) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let a = (lo * hi).sqrt();
        let x0 = h / 2.0 - a * (v / (2.0 * a * (h / (2.0 * a)).sinh())).asinh();
        let c = -a * (x0 / a).cosh();
        Self { a, x0, c }
    }

    fn at_arc(&self, s: f64) -> (f64, f64) {
        let (a, x0) = (self.a, self.x0);
        let x = x0 + a * (s / a + (-x0 / a).sinh()).asinh();
        (x, a * ((x - x0) / a).cosh() + self.c)
    }
}

#[test]
fn settled_shape_matches_the_analytic_catenary_within_one_percent_of_l() {
    // A sagging tether, a moderately taut one, a steep one, and one under Moon gravity.
    for (h, v, len, g) in [
        (3.0, 2.0, 4.2, 9.81),
        (3.0, 1.0, 3.3, 9.81),
        (1.0, 3.0, 3.3, 9.81),
        (2.5, 2.5, 4.0, 1.62),
    ] {
        let p = TetherParams {
            gravity_mps2: g,
            ..ideal_params(3.0)
        };
        let end = Vector3::new(h, 0.0, v);
        let mut t = Tether::straight(p, 24, Vector3::zeros(), end, len);
        settle(&mut t, end, 60.0);
        assert!(
            t.max_speed_mps() < 1e-4,
            "not settled: {}",
            t.max_speed_mps()
        );
        let cat = Catenary::through(h, v, len);
        let n = t.segments();
        let mut worst = 0.0f64;
        let mut worst_chord = 0.0f64;
        for (i, p) in t.nodes_m().iter().enumerate() {
            let s = len * i as f64 / n as f64;
            let (x, z) = cat.at_arc(s);
            worst = worst.max((p - Vector3::new(x, 0.0, z)).norm());
            worst_chord =
                worst_chord.max((end * (i as f64 / n as f64) - Vector3::new(x, 0.0, z)).norm());
        }
        assert!(
            worst < 0.01 * len,
            "h={h} v={v} L={len}: {worst} m off the catenary"
        );
        // The check can fail: the straight chord is far from the catenary here.
        assert!(
            worst_chord > 0.04 * len,
            "case too taut to test: chord off by {worst_chord}"
        );
        // The end tangent the base sensor sees matches the catenary slope where the cable
        // is resolved (curvature radius at the base ≫ a segment; at the 3.5 N setpoint
        // a ≥ 16 m). The steep slack case dips through its lowest point next to the base
        // (a ≈ 0.3 m, two segments), where a lumped-mass tangent is only good to ~0.03 rad.
        let seg = len / n as f64;
        let slope = (-cat.x0 / cat.a).sinh();
        let beta = t.base_tangent().z.atan2(t.base_tangent().x);
        eprintln!(
            "h={h} v={v} L={len}: {worst:.5} m off, chord {worst_chord:.4} m off, base angle {beta:.5} vs {:.5}, a {:.3}",
            slope.atan(),
            cat.a
        );
        let radius_m = cat.a * (1.0 + slope * slope);
        assert!(
            radius_m < 5.0 * seg || (beta - slope.atan()).abs() < 0.01,
            "base angle {beta} vs {}",
            slope.atan()
        );
    }
}

#[test]
fn hanging_chain_keeps_its_shape_and_gains_no_energy() {
    let end = Vector3::new(3.0, 0.0, 2.0);
    let mut t = Tether::straight(ideal_params(3.0), 24, Vector3::zeros(), end, 4.0);
    settle(&mut t, end, 60.0);
    let rest: Vec<Vector3<f64>> = t.nodes_m().to_vec();
    let dt = t.stable_dt_s();

    // At rest without any damping: no drift.
    let mut still = Tether::from_nodes(ideal_params(0.0), rest.clone(), 4.0);
    let e_rest = still.energy_j();
    for _ in 0..(20.0 / dt) as usize {
        still.step(dt, end, Vector3::zeros(), Vector3::zeros());
    }
    let drift = still
        .nodes_m()
        .iter()
        .zip(&rest)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(drift < 1e-4, "resting chain drifted {drift} m");
    assert!(
        (still.energy_j() - e_rest).abs() < 1e-6,
        "{} vs {e_rest}",
        still.energy_j()
    );

    // Kicked, undamped, with the flight's axial stiffness and bending (both conservative):
    // the energy oscillates within a small band and never grows.
    let conservative = TetherParams {
        axial_damping_ratio: 0.0,
        drag_coefficient_normal: 0.0,
        drag_coefficient_tangential: 0.0,
        ..TetherParams::default()
    };
    let mut pre = Tether::straight(
        TetherParams {
            axial_damping_ratio: 0.5,
            linear_damping_per_s: 3.0,
            ..conservative
        },
        24,
        Vector3::zeros(),
        end,
        4.0,
    );
    settle(&mut pre, end, 60.0);
    let mut kicked = Tether::from_nodes(conservative, pre.nodes_m().to_vec(), 4.0);
    let e_rest = kicked.energy_j();
    let dt = kicked.stable_dt_s();
    // One step with the drone end jerked 5 mm sideways and back injects energy.
    kicked.step(
        dt,
        end + Vector3::new(0.0, 0.005, 0.0),
        Vector3::zeros(),
        Vector3::zeros(),
    );
    kicked.step(dt, end, Vector3::zeros(), Vector3::zeros());
    let e0 = kicked.energy_j();
    assert!(e0 > e_rest + 1e-6, "kick injected no energy");
    // Symplectic Euler keeps a bounded band around the energy (it is evaluated at
    // staggered time levels), without secular growth: the band over the last 5 s is no
    // higher than over the first 5 s.
    let steps = (20.0 / dt) as usize;
    let (mut e_first, mut e_last, mut e_max) = (e0, f64::NEG_INFINITY, e0);
    for k in 0..steps {
        kicked.step(dt, end, Vector3::zeros(), Vector3::zeros());
        let e = kicked.energy_j();
        assert!(kicked.max_speed_mps() < 1.0, "blew up: e {e} dt {dt}");
        e_max = e_max.max(e);
        if k < steps / 4 {
            e_first = e_first.max(e);
        } else if k >= 3 * steps / 4 {
            e_last = e_last.max(e);
        }
    }
    let injected = e0 - e_rest;
    assert!(
        e_max - e0 < 0.1 * injected,
        "energy band {} J for {injected} J injected",
        e_max - e0
    );
    assert!(
        e_last <= e_first + 0.01 * injected,
        "energy grew: first quarter max {e_first}, last quarter max {e_last}"
    );

    // With the flight's damping (axial damping, drag) it returns to the rest shape.
    let p = TetherParams {
        axial_stiffness_n: 2.0e5,
        linear_damping_per_s: 1.0,
        ..TetherParams::default()
    };
    let mut damped = Tether::from_nodes(p, rest.clone(), 4.0);
    damped.step(
        damped.stable_dt_s(),
        end + Vector3::new(0.0, 0.02, 0.0),
        Vector3::zeros(),
        Vector3::zeros(),
    );
    let dt = damped.stable_dt_s();
    let mut e_prev = f64::INFINITY;
    for k in 0..(30.0 / dt) as usize {
        damped.step(dt, end, Vector3::zeros(), Vector3::zeros());
        if k % 2000 == 0 {
            let e = damped.energy_j();
            assert!(e <= e_prev + 1e-9, "damped energy rose: {e} after {e_prev}");
            e_prev = e;
        }
    }
    let back = damped
        .nodes_m()
        .iter()
        .zip(&rest)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(
        back < 1e-3,
        "damped chain did not return to its shape: {back} m"
    );
}

#[test]
fn tension_controller_holds_the_setpoint_through_a_circle_flight() {
    let spec = FlightSpec {
        shape: Shape::Circle,
        size_m: 1.5,
        height_m: 2.0,
        laps: 1.0,
        seed: 3,
        ..FlightSpec::default()
    };
    let cfg = SimConfig::default();
    let mut sim = FlightSim::new(&spec, &cfg);
    let setpoint = cfg.controller.setpoint_n;
    let (t0, t1) = sim.shape_window_s();
    let (mut lo, mut hi, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0usize);
    let (mut flo, mut fhi) = (f64::INFINITY, f64::NEG_INFINITY);
    while let Some(row) = sim.next_sample() {
        let tension = sim.truth().base_tension_n;
        // Whole flight from take-off to touch-down.
        if row.t_s > 1.0 && row.t_s < sim.duration_s() - 1.0 {
            flo = flo.min(tension);
            fhi = fhi.max(tension);
        }
        if row.t_s >= t0 && row.t_s <= t1 {
            lo = lo.min(tension);
            hi = hi.max(tension);
            n += 1;
        }
    }
    assert!(n > 1000, "{n} samples on the circle");
    assert!(
        lo > setpoint - 1.0 && hi < setpoint + 1.0,
        "circle: tension within [{lo}, {hi}] N"
    );
    assert!(
        flo > setpoint - 1.0 && fhi < setpoint + 1.0,
        "flight: tension within [{flo}, {fhi}] N"
    );
}

#[test]
fn flights_are_deterministic_for_a_seed() {
    let spec = FlightSpec {
        shape: Shape::Waypoints,
        size_m: 1.0,
        height_m: 1.5,
        laps: 0.5,
        seed: 42,
        ..FlightSpec::default()
    };
    let cfg = SimConfig::default();
    let a = simulate(&spec, &cfg, &mut |_| {});
    let b = simulate(&spec, &cfg, &mut |_| {});
    assert!(a.len() > 500);
    assert_eq!(a, b);
    let c = simulate(&FlightSpec { seed: 43, ..spec }, &cfg, &mut |_| {});
    assert_ne!(a, c);
    // Rows are on the 50 Hz grid and carry truth, gimbal and attitude.
    for (k, r) in a.iter().enumerate() {
        assert!((r.t_s - k as f64 / 50.0).abs() < 1e-6);
        assert!(
            r.gt_m.is_some() && r.gimbal.is_some() && r.q_wxyz.is_some() && r.beta_d_rad.is_none()
        );
    }
}

#[test]
fn the_simulator_never_uses_the_estimators_catenary() {
    for (name, src) in [
        ("mod.rs", include_str!("../src/sim/mod.rs")),
        ("tether.rs", include_str!("../src/sim/tether.rs")),
        ("sensors.rs", include_str!("../src/sim/sensors.rs")),
        ("winch.rs", include_str!("../src/sim/winch.rs")),
        ("drone.rs", include_str!("../src/sim/drone.rs")),
        ("trajectory.rs", include_str!("../src/sim/trajectory.rs")),
        ("sitl.rs", include_str!("../src/sim/sitl.rs")),
        ("../config/sim.rs", include_str!("../src/config/sim.rs")),
    ] {
        let code: String = src
            .lines()
            .filter(|l| !l.trim_start().starts_with("//"))
            .collect::<Vec<_>>()
            .join("\n");
        assert!(
            !code.contains("catenary"),
            "src/sim/{name} refers to the catenary"
        );
        assert!(
            !code.contains("pipeline"),
            "src/sim/{name} refers to the pipeline"
        );
    }
}

#[test]
fn an_external_vehicle_can_drive_the_drone_end() {
    // SITL-style use: another simulator owns the drone; the tether and winch follow.
    let cfg = SimConfig::default();
    let mut sim = FlightSim::new(&FlightSpec::default(), &cfg);
    let q = nalgebra::UnitQuaternion::from_euler_angles(0.05, -0.1, 0.3);
    let pad = Vector3::from(cfg.pad_m);
    let mut last = None;
    for k in 1..=1500 {
        let t = k as f64 * 0.02;
        // Smooth climb to 2 m in 6 s, then accelerate over 2 s to 0.2 m/s along x (a real
        // vehicle's velocity is continuous).
        let u = (t / 6.0).min(1.0);
        let z = pad.z + (2.0 - pad.z) * (3.0 * u * u - 2.0 * u * u * u);
        let tx = (t - 6.0).max(0.0);
        let x = if tx < 2.0 {
            0.05 * tx * tx
        } else {
            0.2 + 0.2 * (tx - 2.0)
        };
        let p = Vector3::new(pad.x + x, 0.0, z);
        let row = sim.step_to(t, p, q);
        assert!((row.t_s - t).abs() < 1e-6);
        let gt = Vector3::from(row.gt_m.unwrap());
        assert!((gt - p).norm() < 1e-9, "gt {gt} vs {p}");
        let tension = sim.truth().base_tension_n;
        assert!((2.0..5.0).contains(&tension), "t={t}: tension {tension}");
        last = Some(row);
    }
    // The free length follows the drone: about the distance to the base at the end.
    let row = last.unwrap();
    let dist = Vector3::from(row.gt_m.unwrap()).norm();
    assert!(
        (row.length_m - dist).abs() < 0.05,
        "length {} vs distance {dist}",
        row.length_m
    );
}

/// `[sim.drone] wander_m`: the vehicle flies on a position error of that RMS, so it
/// leaves the smooth flight by a few centimetres at the error's slow frequencies; the
/// same error with a zero RMS changes nothing (the random stream is untouched).
#[test]
fn a_wandering_vehicle_leaves_the_smooth_path_by_about_its_rms() {
    let spec = FlightSpec {
        shape: Shape::Circle,
        size_m: 1.5,
        height_m: 2.0,
        laps: 1.0,
        seed: 5,
        ..FlightSpec::default()
    };
    let cfg = SimConfig::default();
    let smooth = simulate(&spec, &cfg, &mut |_| {});
    let mut zero = cfg.clone();
    zero.drone.wander_time_constant_s = 3.0;
    assert_eq!(simulate(&spec, &zero, &mut |_| {}), smooth);

    let mut wander = cfg.clone();
    wander.drone.wander_m = [0.04, 0.02];
    let rows = simulate(&spec, &wander, &mut |_| {});
    assert_eq!(rows.len(), smooth.len());
    let (mut sq, mut n) = ([0.0f64; 3], 0usize);
    for (a, b) in smooth.iter().zip(&rows) {
        let (ga, gb) = (a.gt_m.unwrap(), b.gt_m.unwrap());
        if ga[2] < 1.9 {
            continue; // the shape at 2 m, not the climb and the descent
        }
        for i in 0..3 {
            sq[i] += (gb[i] - ga[i]).powi(2);
        }
        n += 1;
    }
    assert!(n > 1000, "{n} samples at height");
    let rms: Vec<f64> = sq.iter().map(|s| (s / n as f64).sqrt()).collect();
    // The controller passes the slow part of the error: between a third of the RMS and
    // the RMS itself, on each axis.
    for (i, want) in [0.04, 0.04, 0.02].into_iter().enumerate() {
        assert!(
            rms[i] > want / 3.0 && rms[i] < want * 1.2,
            "axis {i}: {} m off the smooth flight, wander {want} m",
            rms[i]
        );
    }
}
