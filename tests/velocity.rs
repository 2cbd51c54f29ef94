//! The velocity from the tether (`estimator::velocity`, sent in ODOMETRY with `[daemon]
//! send_velocity`) against the simulator's truth, on flights its settings were not tuned
//! on: the simulator's six test flights (`tetherloc sim --campaign`'s `test/` flights,
//! seed 3) and seeds 11 and 12 of them. The truth velocity is the central difference of
//! the ground-truth positions (50 Hz). Per flight: velocities out of estimates, RMS error
//! (m/s, 3-D), mean NEES (3 for a consistent 3-D estimate) and the share beyond the 99.7 %
//! NEES bound (14.16).
//!
//! The table of `docs/results/velocity.md`:
//!
//! ```text
//! cargo test --release --test velocity -- --ignored --nocapture
//! ```

use nalgebra::Vector3;
use tetherloc::cli::replay::estimate_rows;
use tetherloc::cli::sim::campaign_flights;
use tetherloc::config::Config;
use tetherloc::estimator::pipeline::Pipeline;
use tetherloc::estimator::velocity::{VelocityFilter, VelocityParams};
use tetherloc::flightlog::LogRow;
use tetherloc::sim::{simulate, SimConfig};

/// One flight through the pipeline, the monitor and the velocity filter.
struct Scores {
    n: usize,
    estimates: usize,
    rms_mps: f64,
    mean_nees: f64,
    beyond: f64,
}

fn score(pipe: &Pipeline, rows: &[LogRow], params: VelocityParams) -> Scores {
    let frame = &pipe.params.frame;
    let truth: Vec<Option<Vector3<f64>>> = rows
        .iter()
        .map(|r| r.gt_m.map(|g| frame.point_to_ned(&Vector3::from(g))))
        .collect();
    let mut f = VelocityFilter::new(params);
    let (mut n, mut estimates, mut sq, mut nees, mut beyond) = (0, 0, 0.0, 0.0, 0);
    for (k, e) in estimate_rows(pipe, rows).into_iter().enumerate() {
        let Ok(e) = e else { continue };
        estimates += 1;
        let sensor = frame.covariance_to_ned(&e.sensor_cov_m2);
        let v = f.update(
            e.t_s,
            &e.position_ned_m,
            &e.covariance_ned_m2,
            &sensor,
            !e.checks.is_empty(),
        );
        let (Some(v), Some(&Some(a)), Some(&Some(b))) =
            (v, truth.get(k.wrapping_sub(1)), truth.get(k + 1))
        else {
            continue;
        };
        let dt = rows[k + 1].t_s - rows[k - 1].t_s;
        if !(dt > 0.0 && dt < 0.1) {
            continue;
        }
        let err = v.ned_mps - (b - a) / dt;
        let Some(inv) = v.cov_ned_m2s2.try_inverse() else {
            continue;
        };
        let q = err.dot(&(inv * err));
        n += 1;
        sq += err.norm_squared();
        nees += q;
        beyond += usize::from(q > 14.16);
    }
    let n_f = n.max(1) as f64;
    Scores {
        n,
        estimates,
        rms_mps: (sq / n_f).sqrt(),
        mean_nees: nees / n_f,
        beyond: beyond as f64 / n_f,
    }
}

fn test_flights(seed: u64) -> Vec<(String, Vec<LogRow>)> {
    let cfg = SimConfig::default();
    campaign_flights(seed)
        .into_iter()
        .filter(|f| f.name.starts_with("test/"))
        .map(|f| {
            let rows = simulate(&f.spec, &cfg, &mut |_| {});
            (format!("{} (seed {seed})", f.name), rows)
        })
        .collect()
}

/// On two of the test flights: the velocity is known to a few cm/s and its covariance
/// covers the error (not overconfident: a consistent filter has mean NEES 3).
#[test]
fn the_velocity_from_the_tether_is_accurate_and_honest() {
    let pipe = Pipeline::new(Config::default().pipeline);
    for (name, rows) in test_flights(3).into_iter().take(2) {
        let s = score(&pipe, &rows, VelocityParams::default());
        eprintln!(
            "{name}: {} velocities of {} estimates, RMS {:.3} m/s, mean NEES {:.2}, beyond {:.3}",
            s.n, s.estimates, s.rms_mps, s.mean_nees, s.beyond
        );
        assert!(
            s.n as f64 > 0.9 * s.estimates as f64,
            "{} of {}",
            s.n,
            s.estimates
        );
        assert!(s.rms_mps < 0.1, "RMS {} m/s", s.rms_mps);
        assert!(s.mean_nees < 4.0, "mean NEES {}", s.mean_nees);
        assert!(s.beyond < 0.02, "{} beyond", s.beyond);
    }
}

/// The table: every test flight of seeds 3, 11 and 12, for the default settings and two
/// process-noise levels beside it.
#[test]
#[ignore = "prints the table of docs/results/velocity.md (about 3 min in release on 2 cores)"]
fn velocity_table() {
    let pipe = Pipeline::new(Config::default().pipeline);
    let settings = [0.5, 1.0, 2.0].map(|a| VelocityParams {
        accel_sigma_mps2: a,
        ..VelocityParams::default()
    });
    println!(
        "| flight | σa (m/s²) | velocities / estimates | RMS error | mean NEES | beyond 99.7 % |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    let mut pooled = vec![(0usize, 0.0, 0.0, 0.0); settings.len()];
    for seed in [3, 11, 12] {
        for (name, rows) in test_flights(seed) {
            for (k, p) in settings.iter().enumerate() {
                let s = score(&pipe, &rows, *p);
                println!(
                    "| {name} | {:.1} | {} / {} | {:.3} m/s | {:.2} | {:.1} % |",
                    p.accel_sigma_mps2,
                    s.n,
                    s.estimates,
                    s.rms_mps,
                    s.mean_nees,
                    100.0 * s.beyond
                );
                let n = s.n as f64;
                pooled[k].0 += s.n;
                pooled[k].1 += s.rms_mps.powi(2) * n;
                pooled[k].2 += s.mean_nees * n;
                pooled[k].3 += s.beyond * n;
            }
        }
    }
    for (p, (n, sq, nees, beyond)) in settings.iter().zip(pooled) {
        let n_f = n as f64;
        println!(
            "| pooled | {:.1} | {n} | {:.3} m/s | {:.2} | {:.1} % |",
            p.accel_sigma_mps2,
            (sq / n_f).sqrt(),
            nees / n_f,
            100.0 * beyond / n_f
        );
    }
}
