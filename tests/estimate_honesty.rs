//! Does the estimate know when it is wrong (issue 16)? The simulator's normal test flights
//! (`tetherloc sim --campaign`'s `test/` flights, seed 3) and fault flights the estimator
//! was not tuned on, each replayed through `estimate_rows` (the pipeline and the
//! consistency monitor, as the daemon sends them) with the monitor off (`[estimator]
//! monitor = false`, the old behaviour) and on. Per flight: estimates sent, RMSE, share
//! inside the 95 % ellipsoid, share beyond 3σ (NEES > 14.16), held back, grown.
//!
//! The table of `docs/results/estimate-honesty.md`:
//!
//! ```text
//! cargo test --release --test estimate_honesty -- --ignored --nocapture
//! ```
//!
//! The fault flights:
//!
//! * `outrun_sitl`: the SITL coupling (`FlightSim::step_to`, as `tetherloc sitl` drives
//!   it) with a vehicle that does not feel the tether: climb to 2 m, then 3 m outwards at
//!   1.5 m/s (the winch pays out at most 0.5 m/s), hover, back at 0.2 m/s;
//! * `slow_winch`: the default circle with the winch's speed limit at a fifth (5 rad/s,
//!   0.1 m/s of line): the drone (which feels the tether) outruns it while climbing and on
//!   the outward legs;
//! * `stuck_gimbal_a`, `stuck_gimbal_b`: the default circle with one drone gimbal axis
//!   seized from t = 40 s;
//! * `snag`: the default circle with the middle cable node caught at t = 40 s.

use nalgebra::{UnitQuaternion, Vector3};
use tetherloc::cli::replay::estimate_rows;
use tetherloc::cli::sim::campaign_flights;
use tetherloc::config::Config;
use tetherloc::estimator::checks::Check;
use tetherloc::estimator::fused::{Outcome, Solver};
use tetherloc::estimator::pipeline::Pipeline;
use tetherloc::eval::metrics::ErrorAccumulator;
use tetherloc::flightlog::LogRow;
use tetherloc::sim::{simulate, Fault, FlightSim, FlightSpec, SimConfig};

/// A flight the vehicle simulator outside tetherloc flies (PX4 SIH in `tetherloc sitl`),
/// here a scripted path in the base frame: returns the rows and how many samples had the
/// tether pulling harder than the vehicle could.
fn outrun_sitl(out_speed_mps: f64) -> (Vec<LogRow>, usize) {
    let cfg = SimConfig::default();
    let mut sim = FlightSim::new(&FlightSpec::default(), &cfg);
    let pad = Vector3::from(cfg.pad_m);
    let dt = 0.02;
    let climb = (2.0 - pad.z) / 0.3;
    let out_s = 3.0 / out_speed_mps;
    let legs = [climb, 3.0, out_s, 10.0, 3.0 / 0.2, 5.0];
    let end: f64 = legs.iter().sum();
    let path = |t: f64| -> Vector3<f64> {
        let top = Vector3::new(pad.x, pad.y, 2.0);
        let far = top + Vector3::new(3.0, 0.0, 0.0);
        let mut t0 = 0.0;
        let seg = |t: f64, t0: f64, len: f64| ((t - t0) / len).clamp(0.0, 1.0);
        if t < t0 + legs[0] {
            return pad + (top - pad) * seg(t, t0, legs[0]);
        }
        t0 += legs[0] + legs[1];
        if t < t0 {
            return top;
        }
        if t < t0 + legs[2] {
            return top + (far - top) * seg(t, t0, legs[2]);
        }
        t0 += legs[2] + legs[3];
        if t < t0 {
            return far;
        }
        far + (top - far) * seg(t, t0, legs[4])
    };
    scripted_sitl(&mut sim, path, dt, end)
}

/// Drives the SITL coupling along `path` (attachment point in the base frame at `t` s)
/// every `dt_s` until `end_s`: the rows and how many samples were overpulled.
fn scripted_sitl(
    sim: &mut FlightSim,
    path: impl Fn(f64) -> Vector3<f64>,
    dt_s: f64,
    end_s: f64,
) -> (Vec<LogRow>, usize) {
    let (mut rows, mut over) = (Vec::new(), 0);
    let t_start = sim.time_s();
    let mut k = 0;
    loop {
        k += 1;
        let t = k as f64 * dt_s;
        if t > end_s {
            break;
        }
        rows.push(sim.step_to(t_start + t, path(t), UnitQuaternion::identity()));
        over += usize::from(sim.overpull().is_some());
    }
    (rows, over)
}

/// The long-tether flights that left the path on PX4 SIH (docs/results/sitl-campaign.md):
/// a vehicle that does not feel the tether on a 2.5 m circle at 3.5 m (4.3 m of tether),
/// wandering towards and away from the base by ±0.06 m at 0.25 Hz (0.1 m/s, as SIH's
/// vehicle did), entering the circle with a radial step of `kick_m` (a jolt as SIH's
/// vehicle gives). The rows and how many samples were overpulled.
fn wandering_long_tether(kick_m: f64) -> (Vec<LogRow>, usize) {
    let cfg = SimConfig::default();
    let mut sim = FlightSim::new(&FlightSpec::default(), &cfg);
    let pad = Vector3::from(cfg.pad_m);
    let (radius, height, speed) = (2.5, 3.5, 0.2);
    let climb = (height - pad.z) / 0.3;
    let out = radius / 0.2;
    let lap = std::f64::consts::TAU * radius / speed;
    let end = climb + out + 2.0 * lap;
    let path = move |t: f64| -> Vector3<f64> {
        if t < climb {
            return pad + Vector3::new(0.0, 0.0, (height - pad.z) * t / climb);
        }
        let top = Vector3::new(pad.x, pad.y, height);
        if t < climb + out {
            return top + Vector3::new((radius - pad.x) * (t - climb) / out, 0.0, 0.0);
        }
        let tc = t - climb - out;
        let th = speed * tc / radius;
        let r = radius + kick_m + 0.06 * (std::f64::consts::TAU * 0.25 * tc).sin();
        Vector3::new(r * th.cos(), r * th.sin(), height)
    };
    scripted_sitl(&mut sim, path, 0.02, end)
}

/// Without the jolt the winch follows the wander: every estimate is sent and covered.
/// With a 5 cm jolt the simulated TMS (its exit-roller friction, spring arm and tension
/// controller together: without the friction, or with the tether's axial damping ratio
/// at 1 instead of 0.5, it settles) falls into an oscillation that does not decay: the
/// tension swings between slack and 6 N, the base elevation by ±0.5 rad. Most estimates
/// are then refused, held back or sent wide, and what is sent must still be covered (before
/// the monitor held estimates on which the tension and the plane checks fire together,
/// 6.7 % of them were beyond 3σ and their RMSE was 0.76 m; with it 0.5 % and 0.16 m; since
/// the over-tension hold and the planarity refusal are bounded to `monitor_max_hold_s`
/// and then sent with the whip envelope, 3963 of 9012 went out, RMSE 1.19 m, 0.05 % beyond
/// 3σ: wide, honest, and PX4 is not left without any position; with the tether-mode notch,
/// which engages on this oscillation, 3984, RMSE 1.97 m, none beyond 3σ, what it takes
/// out being in the covariance: 2.9 % were beyond 3σ before it was).
#[test]
fn a_wandering_vehicle_on_a_long_tether_stays_covered() {
    let pipe = Pipeline::new(Config::default().pipeline);
    for kick_m in [0.0, 0.05] {
        let (rows, over) = wandering_long_tether(kick_m);
        let r = run(&pipe, &rows);
        eprintln!(
            "jolt {kick_m} m on 4.3 m: {} rows, {over} overpulled, sent {}, RMSE {:.3} m, \
             in95 {:.3}, beyond 3 sigma {:.4}, held {}, grown {}, rejected {}",
            rows.len(),
            r.sent,
            r.rmse_m,
            r.in95,
            r.beyond3s,
            r.held,
            r.grown,
            r.rejected
        );
        assert!(r.beyond3s <= 0.01, "{:.4} beyond 3 sigma", r.beyond3s);
        if kick_m > 0.0 {
            // The case is exercised: the tether is driven out of what the model assumes.
            assert!(over > 500, "{over} overpulled");
            assert!(r.held + r.grown > 500, "{} held, {} grown", r.held, r.grown);
        } else {
            assert!(over < 10, "{over} overpulled");
            assert_eq!(r.sent, rows.len(), "{} of {} sent", r.sent, rows.len());
            assert!(r.rmse_m < 0.08, "RMSE {}", r.rmse_m);
        }
    }
}

/// The default circle flight with `fault` injected (or the configuration changed).
fn faulty(cfg: &SimConfig, fault: Option<Fault>) -> Vec<LogRow> {
    let spec = FlightSpec {
        seed: 7,
        ..FlightSpec::default()
    };
    let mut sim = FlightSim::new(&spec, cfg);
    if let Some(f) = fault {
        sim.inject(f);
    }
    std::iter::from_fn(|| sim.next_sample()).collect()
}

/// The SITL coupling says when the world it simulates is one a real flight cannot reach:
/// a vehicle flying outwards at 1.5 m/s (three times the winch's line speed) overpulls
/// the tether for seconds, one at 0.2 m/s at most for a sample or two (the scripted path
/// changes its velocity in a step, which no real vehicle does).
#[test]
fn an_external_vehicle_outrunning_the_winch_is_flagged() {
    let (_, fast) = outrun_sitl(1.5);
    let (_, slow) = outrun_sitl(0.2);
    assert!(fast > 50, "{fast} samples overpulled");
    assert!(slow <= 2, "{slow} samples overpulled at 0.2 m/s");
}

/// One flight through one configuration: sent, RMSE, in95, beyond 3σ, held, grown.
struct Row {
    sent: usize,
    rmse_m: f64,
    in95: f64,
    beyond3s: f64,
    held: usize,
    grown: usize,
    /// Estimates each check grew (tension, over_tension, plane, motion, under_tension).
    by_check: [usize; Check::ALL.len()],
    /// Rows the pipeline itself rejected (no estimate either way).
    rejected: usize,
}

fn run(pipe: &Pipeline, rows: &[LogRow]) -> Row {
    let mut acc = ErrorAccumulator::default();
    let (mut held, mut grown, mut by_check, mut rejected) = (0, 0, [0; Check::ALL.len()], 0);
    for (row, e) in rows.iter().zip(estimate_rows(pipe, rows)) {
        let Some(gt) = row.gt_m else { continue };
        match e {
            Ok(e) => {
                grown += usize::from(!e.checks.is_empty());
                for (k, c) in Check::ALL.into_iter().enumerate() {
                    by_check[k] += usize::from(e.checks.contains(c));
                }
                acc.push(&(e.position_m - Vector3::from(gt)), &e.covariance_m2);
            }
            Err(r) if r.starts_with("held_") => held += 1,
            Err(_) => rejected += 1,
        }
    }
    let s = acc.stats();
    Row {
        sent: s.n,
        rmse_m: s.rmse_m,
        in95: s.nees_in95,
        beyond3s: s.nees_beyond3s,
        held,
        grown,
        by_check,
        rejected,
    }
}

#[test]
#[ignore = "simulates ~20 flights (about a minute); prints the table of docs/results/estimate-honesty.md"]
fn estimate_honesty_table() {
    // The closed form, as the table of issue 16 was measured; the fused estimate's table
    // is `fused_estimate_honesty_table`.
    let closed = {
        let mut p = Config::default().pipeline;
        p.fusion.solver = Solver::ClosedForm;
        p
    };
    let on = Pipeline::new(closed);
    let off = {
        let mut p = closed;
        p.monitor.enabled = false;
        Pipeline::new(p)
    };
    let flights = flights();
    table(&off, &on, &flights);
}

/// The normal test flights of campaign seed 3 and the fault flights.
fn flights() -> Vec<(String, Vec<LogRow>, String)> {
    let cfg = SimConfig::default();
    let mut flights: Vec<(String, Vec<LogRow>, String)> = Vec::new();
    for f in campaign_flights(3)
        .into_iter()
        .filter(|f| f.name.starts_with("test/"))
    {
        let rows = simulate(&f.spec, &cfg, &mut |_| {});
        flights.push((f.name.clone(), rows, "normal".into()));
    }
    let (rows, over) = outrun_sitl(1.5);
    flights.push((
        "outrun_sitl".into(),
        rows,
        format!("{over} samples overpulled"),
    ));
    let mut slow = cfg.clone();
    slow.controller.max_speed_rad_s = 5.0;
    flights.push(("slow_winch".into(), faulty(&slow, None), "fault".into()));
    for (name, fault) in [
        (
            "stuck_gimbal_a",
            Fault::StuckGimbal {
                axis: 0,
                from_s: 40.0,
            },
        ),
        (
            "stuck_gimbal_b",
            Fault::StuckGimbal {
                axis: 1,
                from_s: 40.0,
            },
        ),
        (
            "snag",
            Fault::Snag {
                node: 12,
                from_s: 40.0,
            },
        ),
    ] {
        flights.push((name.into(), faulty(&cfg, Some(fault)), "fault".into()));
    }
    flights
}

/// Prints the table: each flight through `off` ("before") and `on` ("after").
fn table(off: &Pipeline, on: &Pipeline, flights: &[(String, Vec<LogRow>, String)]) {
    println!(
        "| flight | kind | sent before/after | RMSE m before/after | in 95 % before/after | beyond 3σ before/after | held | grown (tension, plane, motion) | rejected |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut worst_fault = 0.0f64;
    let mut normal_in95 = Vec::new();
    for (name, rows, kind) in flights {
        let (b, a) = (run(off, rows), run(on, rows));
        println!(
            "| {name} | {kind} | {} / {} | {:.3} / {:.3} | {:.1} % / {:.1} % | {:.2} % / {:.2} % | {} | {} ({}, {}, {}) | {} |",
            b.sent,
            a.sent,
            b.rmse_m,
            a.rmse_m,
            100.0 * b.in95,
            100.0 * a.in95,
            100.0 * b.beyond3s,
            100.0 * a.beyond3s,
            a.held,
            a.grown,
            a.by_check[0],
            a.by_check[2],
            a.by_check[3],
            a.rejected
        );
        if kind == "normal" {
            normal_in95.push(a.in95);
        } else {
            worst_fault = worst_fault.max(a.beyond3s);
        }
    }
    println!(
        "worst fault flight beyond 3σ: {:.2} %; normal flights inside 95 %: {:?}",
        100.0 * worst_fault,
        normal_in95
    );
}

#[test]
#[ignore = "simulates ~20 flights (about a minute); prints the fault table of docs/results/fused-estimator.md"]
fn fused_estimate_honesty_table() {
    // "Before": the closed form, "after": the fused estimate; the monitor on in both.
    let mut closed = Config::default().pipeline;
    closed.fusion.solver = Solver::ClosedForm;
    let mut fused = closed;
    fused.fusion.solver = Solver::Fused;
    let flights = flights();
    table(&Pipeline::new(closed), &Pipeline::new(fused), &flights);
    // How often the fused solve's residual said "inconsistent" (closed form used, the
    // monitor's tension check grows the covariance), per flight.
    let pipe = Pipeline::new(fused);
    for (name, rows, _) in &flights {
        let (mut n, mut inconsistent) = (0, 0);
        for e in estimate_rows(&pipe, rows).into_iter().flatten() {
            n += 1;
            inconsistent += usize::from(matches!(e.fusion, Some(Outcome::Inconsistent { .. })));
        }
        println!("{name}: {inconsistent} of {n} estimates inconsistent (|residual| > gate)");
    }
}

#[test]
#[ignore = "simulates the 32 training flights of campaign seed 1 and the ~11 flights above (several minutes); prints the learnt-model-error table of docs/results/fused-estimator.md"]
fn fused_estimate_with_a_learnt_model_error_table() {
    // The fused estimate with the configured model-error term ("before") and with the
    // term `tetherloc train` learns from the fused estimate's residuals on the training
    // flights of campaign seed 1 (`calibration::fit_model_error`, mean NEES 3; "after").
    // None of the flights of the table is a training flight.
    use tetherloc::gp::train::{calibration::fit_model_error, TrainData};
    let mut fused = Config::default().pipeline;
    fused.fusion.solver = Solver::Fused;
    let configured = Pipeline::new(fused);
    let cfg = SimConfig::default();
    let specs: Vec<_> = campaign_flights(1)
        .into_iter()
        .filter(|f| f.name.starts_with("train/"))
        .collect();
    // Two halves on two threads (the simulator is single-threaded).
    let (a, b) = specs.split_at(specs.len() / 2);
    let sim = |fl: &[tetherloc::cli::sim::CampaignFlight]| {
        fl.iter()
            .map(|f| simulate(&f.spec, &cfg, &mut |_| {}))
            .collect::<Vec<_>>()
    };
    let logs: Vec<Vec<LogRow>> = std::thread::scope(|s| {
        let h = s.spawn(|| sim(a));
        let mut second = sim(b);
        let mut first = h.join().expect("simulation thread");
        first.append(&mut second);
        first
    });
    let mut data = TrainData::default();
    for (f, rows) in specs.iter().zip(&logs) {
        data.extend_from_log(&f.name, rows, &configured);
    }
    let me = fit_model_error(&data).expect("training residuals");
    println!(
        "{} training flights, {} samples of the fused estimate's residuals: learnt model error {me} (configured {})",
        specs.len(),
        data.x.len(),
        fused.model_error
    );
    let mut learnt = fused;
    learnt.model_error = me;
    table(&configured, &Pipeline::new(learnt), &flights());
}
