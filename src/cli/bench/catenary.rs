//! `tetherloc bench`: timings of the core estimator, each printed beside a baseline
//! measured in the same run (never asserted anywhere):
//!
//! * solve + Jacobian + covariance per sample, against the paper's formula evaluated
//!   literally (`a, b, c`, cosh) with its printed partial derivatives and `J Σ Jᵀ`;
//! * replay of a 150 000-row log end to end (read, parse, estimate, write CSV), in process
//!   and as a child `tetherloc replay` process, against just reading the file's bytes.

use crate::cli::offline::{estimate_rows, write_replay};
use crate::estimator::catenary::{self, SensorSigmas, SolveOptions, TetherMeasurement};
use crate::estimator::pipeline::{Pipeline, PipelineParams};
use crate::flightlog::{read_log, Gimbal, LogRow, LogWriter};
use anyhow::{Context, Result};
use nalgebra::{Matrix3, Matrix3x4, UnitQuaternion};
use std::hint::black_box;
use std::io::Write;
use std::time::{Duration, Instant};

/// Options of `tetherloc bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Measurements per timing of the per-sample benchmark.
    #[arg(long, default_value_t = 1_000_000)]
    pub samples: usize,
    /// Rows of the replay benchmark's log.
    #[arg(long, default_value_t = 150_000)]
    pub rows: usize,
    /// Repetitions; the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
}

/// The paper's partial derivatives, literally (section III-B, eqs. uncertainty to
/// uncertaintyend): ∂(x, y, z)/∂(αo, βo, βd, L), valid for |β| < π/2 and `D ≠ 0`.
pub fn paper_jacobian(m: &TetherMeasurement) -> Matrix3x4<f64> {
    let (l, al, bo, bd) = (m.length_m, m.alpha_o_rad, m.beta_o_rad, m.beta_d_rad);
    let (tbo, tbd) = (bo.tan(), bd.tan());
    let d = tbd - tbo;
    let (sa, ca) = al.sin_cos();
    let (so, sd) = (tbo.asinh(), tbd.asinh());
    let (co, cd) = (bo.cos().abs(), bd.cos().abs());
    let ds = sd - so;
    let ao = d / co - ds / (co * co);
    let ad = d / cd + (so - sd) / (cd * cd);
    let bb = 1.0 / cd - 1.0 / co;
    #[rustfmt::skip]
    let j = Matrix3x4::new(
        -l * ds * sa / d, -l * ao * ca / (d * d), l * ad * ca / (d * d), ds * ca / d,
         l * ds * ca / d, -l * ao * sa / (d * d), l * ad * sa / (d * d), ds * sa / d,
         0.0,
         l * (-(tbd * tbo + 1.0) * co + 1.0 / cd) / (d * d * co * co),
         l * (-(tbd * tbo + 1.0) * cd + 1.0 / co) / (d * d * cd * cd),
         bb / d,
    );
    j
}

/// The paper's closed form (section III-A, `a, b, c` and cosh), literally, with its
/// partial derivatives and `J Σ Jᵀ`: the baseline of the per-sample benchmark.
fn paper_solve(m: &TetherMeasurement, sig: &SensorSigmas) -> ([f64; 3], Matrix3<f64>) {
    let (l, al, bo, bd) = (m.length_m, m.alpha_o_rad, m.beta_o_rad, m.beta_d_rad);
    let (tbo, tbd) = (bo.tan(), bd.tan());
    let a = l / (tbd - tbo);
    let b = -a * tbo.asinh();
    let c = -a * (b / a).cosh();
    let r = b + a * tbd.asinh();
    let z = a * ((r - b) / a).cosh() + c;
    let (sa, ca) = al.sin_cos();
    let j = paper_jacobian(m);
    ([r * ca, r * sa, z], j * sig.covariance() * j.transpose())
}

/// Deterministic spread of valid measurements (a simple LCG; no RNG dependency here):
/// `steep = false` keeps both ends more than ~17° from vertical (the first-order
/// covariance path, as in cruise), `steep = true` puts the drone end within it (the
/// second-order path, as at take-off, landing and over the base).
fn measurements(n: usize, steep: bool) -> Vec<TetherMeasurement> {
    let mut s: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = move || {
        s = s
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let bo = 0.1 + 1.1 * next();
            let bd = if steep {
                1.28 + 0.28 * next()
            } else {
                bo + (1.25 - bo) * next()
            };
            TetherMeasurement {
                alpha_o_rad: -3.0 + 6.0 * next(),
                beta_o_rad: bo.min(bd),
                beta_d_rad: bd,
                length_m: 1.0 + 5.0 * next(),
            }
        })
        .collect()
}

/// The measurements of the simulator's default flight (take-off, two laps of a 1.5 m
/// circle at 2 m height, landing; drone-side elevation from the gimbal and attitude),
/// repeated up to `n`: the mix of cruise and steep samples a real flight has.
fn flight_measurements(n: usize) -> Vec<TetherMeasurement> {
    let spec = crate::sim::FlightSpec::default();
    let rows = crate::sim::simulate(&spec, &crate::sim::SimConfig::default(), &mut |_| {});
    let one: Vec<TetherMeasurement> = rows
        .iter()
        .filter_map(|r| {
            let beta_d_rad = match (r.beta_d_rad, r.gimbal, r.q_wxyz) {
                (Some(b), _, _) => b,
                (None, Some(g), Some(q)) => {
                    let q = crate::estimator::frames::quaternion_wxyz(q[0], q[1], q[2], q[3])?;
                    crate::estimator::frames::drone_tether_angle(
                        g.a_rad,
                        g.b_rad,
                        &q,
                        r.alpha_o_rad,
                    )
                    .beta_d_rad
                }
                _ => return None,
            };
            Some(TetherMeasurement {
                alpha_o_rad: r.alpha_o_rad,
                beta_o_rad: r.beta_o_rad,
                beta_d_rad,
                length_m: r.length_m,
            })
        })
        .collect();
    let take = if one.is_empty() { 0 } else { n };
    one.iter().cycle().take(take).copied().collect()
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn time<F: FnMut()>(repeat: usize, mut f: F) -> Duration {
    f(); // warm-up
    median(
        (0..repeat.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed()
            })
            .collect(),
    )
}

/// Writes a synthetic log with `rows` rows: half with `beta_d`, half with gimbal +
/// attitude (so the replay exercises attitude compensation), all with ground truth.
fn write_bench_log(path: &std::path::Path, rows: usize) -> Result<()> {
    let f =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut w = LogWriter::new(std::io::BufWriter::new(f))?;
    for (i, m) in measurements(rows, false).iter().enumerate() {
        let p = catenary::position(m);
        let (gimbal, q_wxyz, beta_d_rad) = if i % 2 == 0 {
            let q = UnitQuaternion::from_euler_angles(0.05, -0.03, 0.001 * i as f64);
            let t = crate::estimator::frames::tangent_from_angles(m.alpha_o_rad, m.beta_d_rad);
            let (a, b) = crate::estimator::frames::gimbal_from_tangent(&t, &q);
            (
                Some(Gimbal { a_rad: a, b_rad: b }),
                Some([q.w, q.i, q.j, q.k]),
                None,
            )
        } else {
            (None, None, Some(m.beta_d_rad))
        };
        w.write(&LogRow {
            t_s: 0.02 * i as f64,
            alpha_o_rad: m.alpha_o_rad,
            beta_o_rad: m.beta_o_rad,
            beta_d_rad,
            gimbal,
            q_wxyz,
            length_m: m.length_m,
            tension_n: Some(3.5),
            gt_m: Some([p.x + 0.01, p.y, p.z]),
        })?;
    }
    w.finish()?.flush()?;
    Ok(())
}

/// Runs the benchmarks and prints the figures.
pub fn run(args: &BenchArgs, out: &mut dyn Write) -> Result<()> {
    let sig = SensorSigmas::TABLE_II;
    let opts = SolveOptions::default();
    writeln!(
        out,
        "solve + Jacobian + covariance, {} samples per case (median of {}):",
        args.samples, args.repeat
    )?;
    let cases = [
        (
            "cruise (first-order path)",
            measurements(args.samples, false),
        ),
        (
            "steep (second-order path)",
            measurements(args.samples, true),
        ),
        (
            "a simulated flight (take-off, 2 circles, landing), repeated",
            flight_measurements(args.samples),
        ),
    ];
    for (name, ms) in &cases {
        let n = ms.len() as f64;
        let ours = time(args.repeat, || {
            for m in ms {
                black_box(catenary::solve(black_box(m), &sig, &opts).ok());
            }
        });
        let paper = time(args.repeat, || {
            for m in ms {
                black_box(paper_solve(black_box(m), &sig));
            }
        });
        let ns = |d: Duration| d.as_secs_f64() * 1e9 / n;
        writeln!(out, "  {name}:")?;
        writeln!(
            out,
            "    tetherloc catenary::solve      {:8.1} ns/sample",
            ns(ours)
        )?;
        writeln!(
            out,
            "    baseline: paper formula + J    {:8.1} ns/sample",
            ns(paper)
        )?;
        writeln!(
            out,
            "    ratio tetherloc / baseline     {:8.2}",
            ours.as_secs_f64() / paper.as_secs_f64()
        )?;
    }

    let dir = std::env::temp_dir().join(format!("tetherloc-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let log = dir.join("bench.csv");
    let outp = dir.join("replay.csv");
    write_bench_log(&log, args.rows)?;
    let pipe = Pipeline::new(PipelineParams::default());
    let raw = time(args.repeat, || {
        black_box(std::fs::read(&log).map(|b| b.len()).unwrap_or(0));
    });
    let mut failure = None;
    let in_process = time(args.repeat, || {
        let r = (|| -> Result<()> {
            let rows = read_log(&log)?;
            let est = estimate_rows(&pipe, &rows);
            let mut w = std::io::BufWriter::with_capacity(1 << 16, std::fs::File::create(&outp)?);
            write_replay(&rows, &est, &mut w)?;
            w.flush()?;
            Ok(())
        })();
        if let Err(e) = r {
            failure = Some(e);
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    let exe = std::env::current_exe()?;
    let mut child_failure = None;
    let child = time(args.repeat, || {
        let st = std::process::Command::new(&exe)
            .arg("replay")
            .arg(&log)
            .arg("-o")
            .arg(&outp)
            .status();
        if !matches!(st, Ok(s) if s.success()) {
            child_failure = Some(format!("{st:?}"));
        }
    });
    if let Some(e) = child_failure {
        anyhow::bail!("child replay failed: {e}");
    }
    let bytes = std::fs::metadata(&log)?.len();
    writeln!(
        out,
        "replay of a {}-row log ({:.1} MB), median of {}:",
        args.rows,
        bytes as f64 / 1e6,
        args.repeat
    )?;
    writeln!(
        out,
        "  in process (read+parse+estimate+write) {:8.3} s",
        in_process.as_secs_f64()
    )?;
    writeln!(
        out,
        "  `tetherloc replay` child process       {:8.3} s",
        child.as_secs_f64()
    )?;
    writeln!(
        out,
        "  baseline: read the file's bytes        {:8.3} s",
        raw.as_secs_f64()
    )?;
    writeln!(
        out,
        "  ratio child / baseline                 {:8.1}",
        child.as_secs_f64() / raw.as_secs_f64()
    )?;
    writeln!(
        out,
        "  throughput (child)                     {:8.0} rows/s",
        args.rows as f64 / child.as_secs_f64()
    )?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
