//! `tetherloc bench sim`: the simulator's speed against real time (the baseline a live
//! source must keep up with).

use crate::sim::{simulate, FlightSim, FlightSpec, Shape, SimConfig};
use anyhow::Result;
use std::io::Write;
use std::time::Instant;

/// The benchmark: a circle of 2.5 m at 3.5 m height with as many laps as make a
/// 3-minute flight, timed against real time (the baseline a live source must keep up
/// with). Prints seconds and the real-time factor; never asserts.
pub fn run(cfg: &SimConfig, out: &mut dyn Write) -> Result<()> {
    let mut spec = FlightSpec {
        shape: Shape::Circle,
        size_m: 2.5,
        height_m: 3.5,
        laps: 1.0,
        ..FlightSpec::default()
    };
    // Scale the laps so the flight lasts 180 s.
    let d1 = FlightSim::new(&spec, cfg).duration_s();
    let lap = std::f64::consts::TAU * spec.size_m / spec.speed_mps;
    spec.laps = (1.0 + (180.0 - d1) / lap).max(0.1);
    let start = Instant::now();
    let rows = simulate(&spec, cfg, &mut |_| {});
    let wall = start.elapsed().as_secs_f64();
    let flight = rows.last().map_or(0.0, |r| r.t_s);
    writeln!(
        out,
        "bench sim: {:.1} s flight ({} samples, {} segments) simulated in {:.2} s wall = {:.0}x real time ({:.2} s per simulated minute)",
        flight,
        rows.len(),
        cfg.segments,
        wall,
        flight / wall.max(1e-9),
        wall / flight.max(1e-9) * 60.0
    )?;
    Ok(())
}
