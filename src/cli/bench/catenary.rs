//! `tetherloc bench catenary`: solve + Jacobian + covariance per sample, against the
//! paper's formula evaluated literally (`a, b, c`, cosh) with its printed partial
//! derivatives and `J Σ Jᵀ`, and the fused estimate (`fused::solve`) against the closed
//! form, measured in the same run (never asserted anywhere).

use super::timing::cpu_time;
use crate::estimator::catenary::{self, SensorSigmas, SolveOptions, TetherMeasurement};
use crate::estimator::fused::{self, FusedParams, Outcome};
use anyhow::Result;
use nalgebra::{Matrix3, Matrix3x4};
use std::hint::black_box;
use std::io::Write;
use std::time::Duration;

/// Options of `tetherloc bench catenary`.
#[derive(Debug, clap::Args)]
pub struct CatenaryArgs {
    /// Measurements per timing.
    #[arg(long, default_value_t = 1_000_000)]
    pub samples: usize,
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
pub fn measurements(n: usize, steep: bool) -> Vec<TetherMeasurement> {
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

/// The tension (N) a hanging chain with the measurement's angles and length has at the
/// base: `T = μ g L cos βd / sin(βd − βo)` (paper III-A with `a = T cos βo/(μ g)`), with the
/// paper's 22 g/m at Earth gravity; capped at 50 N for the nearly taut ones.
fn consistent_tension(m: &TetherMeasurement) -> f64 {
    let mu_g = FusedParams::default().linear_density_kg_m * FusedParams::default().gravity_mps2;
    let t = mu_g * m.length_m * m.beta_d_rad.cos() / (m.beta_d_rad - m.beta_o_rad).sin();
    if t.is_finite() && t > 0.0 {
        t.min(50.0)
    } else {
        50.0
    }
}

/// The synthetic measurements with their consistent tensions.
fn with_tension(ms: Vec<TetherMeasurement>) -> Vec<(TetherMeasurement, Option<f64>)> {
    ms.into_iter()
        .map(|m| {
            let t = consistent_tension(&m);
            (m, Some(t))
        })
        .collect()
}

/// The measurements of the simulator's default flight (take-off, two laps of a 1.5 m
/// circle at 2 m height, landing; drone-side elevation from the gimbal and attitude) with
/// the flight's tension readings, repeated up to `n`: the mix of cruise and steep samples
/// a real flight has.
fn flight_measurements(n: usize) -> Vec<(TetherMeasurement, Option<f64>)> {
    let spec = crate::sim::FlightSpec::default();
    let rows = crate::sim::simulate(&spec, &crate::sim::SimConfig::default(), &mut |_| {});
    let one: Vec<(TetherMeasurement, Option<f64>)> = rows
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
            Some((
                TetherMeasurement {
                    alpha_o_rad: r.alpha_o_rad,
                    beta_o_rad: r.beta_o_rad,
                    beta_d_rad,
                    length_m: r.length_m,
                },
                r.tension_n,
            ))
        })
        .collect();
    let take = if one.is_empty() { 0 } else { n };
    one.iter().cycle().take(take).copied().collect()
}

/// Runs the benchmark and prints the figures.
pub fn run(args: &CatenaryArgs, out: &mut dyn Write) -> Result<()> {
    let sig = SensorSigmas::TABLE_II;
    let opts = SolveOptions::default();
    let fp = FusedParams::default();
    writeln!(
        out,
        "solve + Jacobian + covariance, {} samples per case (thread CPU time, median of {}):",
        args.samples, args.repeat
    )?;
    let cases = [
        (
            "cruise (first-order path)",
            with_tension(measurements(args.samples, false)),
        ),
        (
            "steep (closed form: second-order path)",
            with_tension(measurements(args.samples, true)),
        ),
        (
            "a simulated flight (take-off, 2 circles, landing), repeated",
            flight_measurements(args.samples),
        ),
    ];
    for (name, ms) in &cases {
        let n = ms.len() as f64;
        let ours = cpu_time(args.repeat, || {
            for (m, _) in ms {
                black_box(catenary::solve(black_box(m), &sig, &opts).ok());
            }
        });
        let paper = cpu_time(args.repeat, || {
            for (m, _) in ms {
                black_box(paper_solve(black_box(m), &sig));
            }
        });
        let mut fused_n = 0usize;
        for (m, t) in ms {
            if let Ok(f) = fused::solve(m, *t, &sig, &opts, &fp) {
                fused_n += usize::from(matches!(f.outcome, Outcome::Fused { .. }));
            }
        }
        let fusedt = cpu_time(args.repeat, || {
            for (m, t) in ms {
                black_box(fused::solve(black_box(m), black_box(*t), &sig, &opts, &fp).ok());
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
        writeln!(
            out,
            "    tetherloc fused::solve         {:8.1} ns/sample ({:.0} % fused, the rest closed form)",
            ns(fusedt),
            100.0 * fused_n as f64 / n
        )?;
        writeln!(
            out,
            "    ratio fused / closed form      {:8.2}",
            fusedt.as_secs_f64() / ours.as_secs_f64()
        )?;
    }
    Ok(())
}
