//! The simulator at trajectory turn points (issue 3 item 7): triangle corners and
//! figure-eight reversals. One physical check (the exit rollers' capstan friction makes
//! the free-span tension jump when the line reverses at a corner) and the measurement
//! behind the README's spike table (ignored by default, it simulates the campaign's test
//! flights: `cargo test --release --test sim_corners -- --ignored --nocapture`).
//!
//! The estimator's catenary is used here only to measure its error, as `tetherloc
//! evaluate` does; the simulator itself never sees it.

use nalgebra::Vector3;
use tetherloc::cli::sim::campaign_flights;
use tetherloc::config::Config;
use tetherloc::estimator::pipeline::Pipeline;
use tetherloc::sim::{FlightSim, FlightSpec, Shape, SimConfig};

/// Mean free-span (true base) tension in `[t − 3 s, t − 1 s]` and `[t + 1 s, t + 3 s]`
/// around every interior turn point of a flight, averaged over the turns (N), and the
/// mean roller wrap `π/2 − βo` in those windows (rad).
fn tension_before_after_turns(spec: &FlightSpec, cfg: &SimConfig) -> (f64, f64, f64) {
    let mut sim = FlightSim::new(spec, cfg);
    let turns = sim.turn_times_s();
    // Interior corners only: the joins with the transfer legs change the radial speed
    // differently.
    let inner = &turns[1..turns.len() - 1];
    let (mut before, mut after, mut wrap) = ((0.0, 0usize), (0.0, 0usize), 0.0);
    while let Some(row) = sim.next_sample() {
        let truth = sim.truth();
        let tension = truth.base_tension_n;
        for c in inner {
            let d = row.t_s - c;
            if (1.0..=3.0).contains(&d.abs()) {
                wrap += truth.base_tangent.z.acos();
            }
            if (-3.0..=-1.0).contains(&d) {
                before.0 += tension;
                before.1 += 1;
            } else if (1.0..=3.0).contains(&d) {
                after.0 += tension;
                after.1 += 1;
            }
        }
    }
    assert!(before.1 > 100 && after.1 > 100);
    (
        before.0 / before.1 as f64,
        after.0 / after.1 as f64,
        wrap / (before.1 + after.1) as f64,
    )
}

#[test]
fn exit_roller_friction_makes_the_free_tension_jump_at_corners() {
    // Triangle centred on the base: the drone flies outward into every corner (the winch
    // pays out) and inward after it (reels in). The controller holds the arm's reading at
    // the setpoint, so with roller friction the free span carries more tension before a
    // corner than after it: about 2·μ·(π/2 − βo)·T. A low flight, so the tether leaves
    // the base flat enough for a sizeable wrap (the campaign's steep tethers wrap
    // 0.1–0.4 rad: a jump below 0.1 N).
    let spec = FlightSpec {
        shape: Shape::Triangle,
        size_m: 2.5,
        height_m: 1.2,
        laps: 1.0,
        seed: 5,
        ..FlightSpec::default()
    };
    let mut cfg = SimConfig::default();
    let mu = cfg.winch.exit_friction_coefficient;
    let (b1, a1, wrap) = tension_before_after_turns(&spec, &cfg);
    cfg.winch.exit_friction_coefficient = 0.0;
    let (b0, a0, _) = tension_before_after_turns(&spec, &cfg);
    let want = 2.0 * mu * wrap * cfg.controller.setpoint_n;
    eprintln!(
        "with friction: {b1:.3} N before, {a1:.3} N after; without: {b0:.3} / {a0:.3}; \
         wrap {wrap:.3} rad, 2μθT = {want:.3} N"
    );
    let added = (b1 - a1) - (b0 - a0);
    assert!(
        (added - want).abs() < 0.5 * want,
        "friction adds {added:.3} N to the jump, capstan {want:.3} N"
    );
}

/// Per-flight numbers at and away from the turn points.
#[derive(Default)]
struct TurnStats {
    /// Squared catenary errors within ±window of a turn, and elsewhere on the shape (m²).
    near: Vec<f64>,
    far: Vec<f64>,
    /// Every shape sample: time to the nearest turn (s) and squared error (m²).
    all: Vec<(f64, f64)>,
    /// Every shape sample's error vector (m), in time order.
    errs: Vec<Vector3<f64>>,
    /// Free-span tension range near turns and elsewhere on the shape (N).
    tension_near: (f64, f64),
    tension_far: (f64, f64),
    /// Largest drone-end tension drop below the setpoint near turns (N).
    drone_tension_min_near: f64,
    /// Largest body rotation rate near turns and elsewhere (rad/s).
    rate_near: f64,
    rate_far: f64,
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Share of the worst `frac` of samples (by squared error) that lie within `window_s` of a
/// turn, and the share of all samples that do (what the first would be without spikes).
fn worst_share_near(all: &[(f64, f64)], frac: f64, window_s: f64) -> (f64, f64) {
    let mut by_err: Vec<&(f64, f64)> = all.iter().collect();
    by_err.sort_by(|a, b| b.1.total_cmp(&a.1));
    let n = ((all.len() as f64 * frac).ceil() as usize).max(1);
    let near = |v: &[&(f64, f64)]| v.iter().filter(|(d, _)| *d <= window_s).count() as f64;
    (
        near(&by_err[..n]) / n as f64,
        near(&by_err) / all.len() as f64,
    )
}

/// Largest norm of the error vector averaged over `n` consecutive samples (the white
/// noise averages out, a systematic excursion stays), near turns and elsewhere (m).
fn smoothed_peak(all: &[(f64, f64)], errs: &[Vector3<f64>], n: usize, window_s: f64) -> (f64, f64) {
    let (mut near, mut far) = (0.0f64, 0.0f64);
    for (i, w) in errs.windows(n).enumerate() {
        let mean = w.iter().sum::<Vector3<f64>>() / n as f64;
        let centre = all[i + n / 2].0;
        if centre <= window_s {
            near = near.max(mean.norm());
        } else {
            far = far.max(mean.norm());
        }
    }
    (near, far)
}

fn turn_stats(spec: &FlightSpec, cfg: &SimConfig, pipe: &Pipeline, window_s: f64) -> TurnStats {
    let mut sim = FlightSim::new(spec, cfg);
    let turns = sim.turn_times_s();
    let (t0, t1) = sim.shape_window_s();
    let mut s = TurnStats {
        tension_near: (f64::INFINITY, f64::NEG_INFINITY),
        tension_far: (f64::INFINITY, f64::NEG_INFINITY),
        drone_tension_min_near: f64::INFINITY,
        ..TurnStats::default()
    };
    let mut q_prev = None;
    while let Some(row) = sim.next_sample() {
        let truth = sim.truth();
        let rate = q_prev.map_or(0.0, |q: nalgebra::UnitQuaternion<f64>| {
            q.angle_to(&truth.q_body_to_base) * sim.sample_rate_hz()
        });
        q_prev = Some(truth.q_body_to_base);
        if row.t_s < t0 || row.t_s > t1 {
            continue;
        }
        let Some(est) = row.sample().and_then(|x| pipe.estimate(&x).ok()) else {
            continue;
        };
        let gt = Vector3::from(row.gt_m.expect("the simulator logs truth"));
        let err = est.catenary_m - gt;
        let e2 = err.norm_squared();
        s.errs.push(err);
        let to_turn = turns
            .iter()
            .map(|c| (row.t_s - c).abs())
            .fold(f64::INFINITY, f64::min);
        s.all.push((to_turn, e2));
        let near = to_turn <= window_s;
        let tension = truth.base_tension_n;
        let (range, r) = if near {
            s.near.push(e2);
            s.drone_tension_min_near = s.drone_tension_min_near.min(truth.drone_tension_n);
            (&mut s.tension_near, &mut s.rate_near)
        } else {
            s.far.push(e2);
            (&mut s.tension_far, &mut s.rate_far)
        };
        *range = (range.0.min(tension), range.1.max(tension));
        *r = r.max(rate);
    }
    s
}

#[test]
#[ignore = "measurement for the README (simulates six flights); run with --ignored --nocapture"]
fn turn_point_error_report() {
    // The simulator configuration: `TETHERLOC_CONFIG=path` to measure a variant (e.g. one
    // effect switched off), else the defaults (= the shipped config.toml).
    let cfg = match std::env::var("TETHERLOC_CONFIG") {
        Ok(path) => Config::load(std::path::Path::new(&path)).expect("config"),
        Err(_) => Config::default(),
    };
    let pipe = Pipeline::new(cfg.pipeline);
    let window_s = 2.0;
    println!(
        "| test flight (seed 3) | turns | RMSE ±{window_s} s of turns (m) | RMSE elsewhere (m) | ratio | RMSE ±0.5 s (m) | free tension near turns (N) | elsewhere (N) | min drone-end tension near turns (N) | max body rate near / elsewhere (°/s) | worst 1 % of samples near turns (time share near) | peak 1 s-mean error near / elsewhere (m) |"
    );
    println!("|---|---:|---:|---:|---:|---:|---|---|---:|---|---|---|");
    let mut checked = 0;
    for f in campaign_flights(3)
        .into_iter()
        .filter(|f| f.name.starts_with("test/"))
    {
        let s = turn_stats(&f.spec, &cfg.sim, &pipe, window_s);
        let n_turns = FlightSim::new(&f.spec, &cfg.sim).turn_times_s().len();
        // Both windows are populated on every flight (each has at least its two joins).
        assert!(!s.near.is_empty() && !s.far.is_empty(), "{}", f.name);
        checked += 1;
        let close: Vec<f64> = s
            .all
            .iter()
            .filter(|(d, _)| *d <= 0.5)
            .map(|(_, e2)| *e2)
            .collect();
        assert_eq!(s.all.len(), s.near.len() + s.far.len());
        let (worst, share) = worst_share_near(&s.all, 0.01, window_s);
        let (peak_near, peak_far) = smoothed_peak(&s.all, &s.errs, 50, window_s);
        println!(
            "| {} | {} | {:.4} | {:.4} | {:.2} | {:.4} | {:.2}–{:.2} | {:.2}–{:.2} | {:.2} | {:.0} / {:.0} | {:.0} % ({:.0} %) | {:.3} / {:.3} |",
            f.name.trim_start_matches("test/"),
            n_turns,
            rms(&s.near),
            rms(&s.far),
            rms(&s.near) / rms(&s.far),
            rms(&close),
            s.tension_near.0,
            s.tension_near.1,
            s.tension_far.0,
            s.tension_far.1,
            s.drone_tension_min_near,
            s.rate_near.to_degrees(),
            s.rate_far.to_degrees(),
            100.0 * worst,
            100.0 * share,
            peak_near,
            peak_far,
        );
    }
    assert_eq!(checked, 6);
}
