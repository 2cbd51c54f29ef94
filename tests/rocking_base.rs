//! A base on a rocking rover (issue 17 item 4), end to end on the simulator: the base
//! sensor turns with the rover and its tether exit swings on a lever (`sim::base`); the
//! log carries the rover's measured roll and pitch per row, and the estimator levels the
//! base angles with them (`Sample::base_attitude`) and moves the exit
//! (`[frame] base_exit_height_m`). Without the per-row attitude the same rows are
//! centimetres off, and the covariance does not know it.

use tetherloc::cli::replay::estimate_rows;
use tetherloc::config::Config;
use tetherloc::estimator::frames::BaseAttitude;
use tetherloc::estimator::pipeline::Pipeline;
use tetherloc::flightlog::LogRow;
use tetherloc::sim::{simulate, FlightSpec, SimConfig};

fn rows(physics: &str, seed: u64) -> Vec<LogRow> {
    let mut cfg = SimConfig::default();
    tetherloc::sim::variants::apply(physics, &mut cfg).unwrap();
    let spec = FlightSpec {
        laps: 1.0,
        seed,
        ..FlightSpec::default()
    };
    simulate(&spec, &cfg, &mut |_| {})
}

/// RMSE (m) of the estimates against the truth, and the share inside 3σ per axis.
fn score(pipe: &Pipeline, rows: &[LogRow]) -> (f64, f64) {
    let est = estimate_rows(pipe, rows);
    let (mut ss, mut n, mut inside) = (0.0, 0usize, 0usize);
    for (r, e) in rows.iter().zip(&est) {
        let (Some(gt), Ok(e)) = (r.gt_m, e) else {
            continue;
        };
        let d = e.position_m - nalgebra::Vector3::from(gt);
        ss += d.norm_squared();
        n += 1;
        let c = e.covariance_m2;
        inside += usize::from((0..3).all(|i| d[i].abs() <= 3.0 * c[(i, i)].sqrt()));
    }
    assert!(n > rows.len() / 2, "{n} of {} rows estimated", rows.len());
    ((ss / n as f64).sqrt(), inside as f64 / n as f64)
}

fn pipe(exit_height_m: f64) -> Pipeline {
    let mut p = Config::default().pipeline;
    p.base_exit_height_m = exit_height_m;
    Pipeline::new(p)
}

#[test]
fn the_rovers_logged_attitude_is_its_attitude() {
    let r = rows("rocking-base", 5);
    let att: Vec<BaseAttitude> = r.iter().map(|r| r.base_attitude.unwrap()).collect();
    let (lo, hi) = att.iter().fold((f64::MAX, f64::MIN), |(lo, hi), a| {
        (lo.min(a.roll_rad), hi.max(a.roll_rad))
    });
    // ±3° of roll (plus 0.1° of noise): the variant's amplitude.
    let amp = 3f64.to_radians();
    assert!(
        (hi - amp).abs() < 0.01 && (lo + amp).abs() < 0.01,
        "{lo} {hi}"
    );
    // A level base logs none.
    assert!(rows("default", 5).iter().all(|r| r.base_attitude.is_none()));
}

#[test]
fn the_per_row_attitude_compensates_a_rocking_base() {
    let r = rows("rocking-base", 7);
    let level = score(&pipe(0.0), &rows("default", 7)).0;
    let stripped: Vec<LogRow> = r
        .iter()
        .map(|r| LogRow {
            base_attitude: None,
            ..*r
        })
        .collect();
    let (without, in3_without) = score(&pipe(0.0), &stripped);
    let (with, in3_with) = score(&pipe(0.0), &r);
    let (with_lever, in3_lever) = score(&pipe(0.4), &r);
    eprintln!(
        "level {level:.4} m; rocking: without {without:.4} m ({in3_without:.3} inside 3σ), \
         with the attitude {with:.4} m ({in3_with:.3}), and the exit's lever {with_lever:.4} m ({in3_lever:.3})"
    );
    assert!(without > 2.0 * with, "{without} vs {with}");
    assert!(
        in3_without < 0.9 && in3_lever > 0.98,
        "{in3_without} {in3_lever}"
    );
    assert!(with_lever < with, "{with_lever} vs {with}");
    assert!(with_lever < 1.3 * level, "{with_lever} vs level {level}");
}

#[test]
fn a_sloped_rover_is_compensated_by_the_static_value_or_its_rows() {
    let r = rows("sloped-base", 9);
    let stripped: Vec<LogRow> = r
        .iter()
        .map(|r| LogRow {
            base_attitude: None,
            ..*r
        })
        .collect();
    let (without, _) = score(&pipe(0.4), &stripped);
    // The variant's slope as the static `[frame]` value: the same as the measured rows.
    let mut p = Config::default().pipeline;
    p.base_exit_height_m = 0.4;
    p.base_attitude = BaseAttitude {
        roll_rad: 4f64.to_radians(),
        pitch_rad: (-3f64).to_radians(),
    };
    let (statically, _) = score(&Pipeline::new(p), &stripped);
    let (per_row, _) = score(&pipe(0.4), &r);
    eprintln!("slope: without {without:.4} m, static {statically:.4} m, per row {per_row:.4} m");
    assert!(without > 3.0 * statically, "{without} vs {statically}");
    assert!(
        (per_row - statically).abs() < 0.005,
        "{per_row} vs {statically}"
    );
}
