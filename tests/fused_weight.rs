//! The tether's weight learnt in flight (`estimator::weight`), end to end on the simulator:
//! a tether half again as heavy as configured (`--physics heavy-tether`) biases the fused
//! estimate while the weight is held at the configured value; learnt from the fit's
//! residuals, the estimate comes back to what a correctly configured weight gives, and the
//! learnt weight is the tether's. With the weight right, learning changes little.

use tetherloc::cli::replay::{estimate_row, estimate_rows};
use tetherloc::config::Config;
use tetherloc::estimator::consistency::Monitor;
use tetherloc::estimator::pipeline::Pipeline;
use tetherloc::flightlog::LogRow;
use tetherloc::sim::{simulate, FlightSpec, SimConfig};

fn rows(physics: &str) -> Vec<LogRow> {
    let mut cfg = SimConfig::default();
    tetherloc::sim::variants::apply(physics, &mut cfg).unwrap();
    let spec = FlightSpec {
        laps: 2.0,
        seed: 21,
        ..FlightSpec::default()
    };
    simulate(&spec, &cfg, &mut |_| {})
}

/// The fused pipeline with the weight configured at `scale` × the default, learnt or not.
fn pipe(scale: f64, learn: bool) -> Pipeline {
    let mut p = Config::default().pipeline;
    p.monitor.linear_density_kg_m *= scale;
    p.fusion.learn_weight = learn;
    Pipeline::new(p)
}

/// RMSE (m) of the estimates against the truth.
fn rmse(pipe: &Pipeline, rows: &[LogRow]) -> f64 {
    let est = estimate_rows(pipe, rows);
    let (mut ss, mut n) = (0.0, 0usize);
    for (r, e) in rows.iter().zip(&est) {
        if let (Some(gt), Ok(e)) = (r.gt_m, e) {
            ss += (e.position_m - nalgebra::Vector3::from(gt)).norm_squared();
            n += 1;
        }
    }
    assert!(n > rows.len() / 2, "{n} of {} rows estimated", rows.len());
    (ss / n as f64).sqrt()
}

/// The weight the monitor has learnt at the end of `rows` (× the configured).
fn learnt(pipe: &Pipeline, rows: &[LogRow]) -> f64 {
    let mut mon = Monitor::new(pipe.params.monitor);
    for r in rows {
        let _ = estimate_row(&mut mon, pipe, r);
    }
    mon.weight().unwrap().scale()
}

#[test]
fn a_heavier_tether_than_configured_is_learnt_and_the_estimate_recovers() {
    let heavy = rows("heavy-tether"); // μ × 1.5
    let held = rmse(&pipe(1.0, false), &heavy);
    let learning = rmse(&pipe(1.0, true), &heavy);
    let configured = rmse(&pipe(1.5, false), &heavy);
    let w = learnt(&pipe(1.0, true), &heavy);
    println!(
        "μ × 1.5: RMSE {:.1} cm held at the configured weight, {:.1} cm learnt (×{w:.3}), {:.1} cm configured right",
        held * 100.0,
        learning * 100.0,
        configured * 100.0
    );
    assert!((w - 1.5).abs() < 0.15, "learnt ×{w}");
    assert!(learning < 0.9 * held, "{learning} vs {held}");
    assert!(learning < 1.1 * configured, "{learning} vs {configured}");

    // The weight right: learning costs little, and learns about what is configured.
    let normal = rows("default");
    let (off, on) = (
        rmse(&pipe(1.0, false), &normal),
        rmse(&pipe(1.0, true), &normal),
    );
    let w = learnt(&pipe(1.0, true), &normal);
    println!(
        "μ right: RMSE {:.1} cm held, {:.1} cm learnt (×{w:.3})",
        off * 100.0,
        on * 100.0
    );
    assert!(on < 1.05 * off, "{on} vs {off}");
    assert!((w - 1.0).abs() < 0.15, "learnt ×{w}");
}
