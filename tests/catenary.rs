//! Catenary accuracy against an independent high-precision reference, the analytic
//! Jacobian against finite differences and the paper's own partial derivatives, and the
//! first-order covariance against Monte-Carlo sampling of noisy inputs.

use nalgebra::{Matrix3, Matrix3x4, Vector3};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::{FRAC_PI_2, PI};
use tetherloc::cli::bench::catenary::paper_jacobian;
use tetherloc::estimator::catenary::{
    position, position_and_jacobian, propagate, solve, SensorSigmas, SolveOptions, SolveStatus,
    TetherMeasurement,
};
use tetherloc::eval::metrics::{nees, CHI2_3_95};

fn meas(alpha: f64, bo: f64, bd: f64, l: f64) -> TetherMeasurement {
    TetherMeasurement {
        alpha_o_rad: alpha,
        beta_o_rad: bo,
        beta_d_rad: bd,
        length_m: l,
    }
}

/// Fixture made by `tests/fixtures/make_catenary_reference.py` (80-digit mpmath, the
/// paper's formula evaluated literally; D = 0 rows use the analytic limit).
#[test]
fn matches_high_precision_reference_through_the_taut_limit() {
    let text = include_str!("fixtures/catenary_reference.csv");
    let mut n = 0;
    let mut d_values = Vec::new();
    for line in text.lines().skip(1) {
        let v: Vec<f64> = line.split(',').map(|c| c.parse().unwrap()).collect();
        let m = meas(v[0], v[1], v[2], v[3]);
        let want = Vector3::new(v[5], v[6], v[7]);
        let s = solve(&m, &SensorSigmas::TABLE_II, &SolveOptions::default()).unwrap();
        let rel = (s.position_m - want).norm() / want.norm();
        assert!(
            rel < 1e-9,
            "D = {}: got {:?}, want {:?}, rel {rel:e}",
            v[4],
            s.position_m,
            want
        );
        assert_eq!(s.status, SolveStatus::Ok);
        // Exactly taut has no finite catenary parameters; every other row does.
        assert_eq!(s.params().is_none(), v[4] == 0.0, "{line}");
        d_values.push(v[4]);
        n += 1;
    }
    assert_eq!(n, 48);
    // The fixture really spans D = 0 and 1e-12 … 1.
    assert!(d_values.contains(&0.0));
    assert!(d_values.iter().any(|d| *d > 0.0 && *d < 2e-12));
}

/// Central finite differences of `position`.
fn fd_jacobian(m: &TetherMeasurement) -> Matrix3x4<f64> {
    let mut j = Matrix3x4::zeros();
    for k in 0..4 {
        let h = 1e-6 * if k == 3 { m.length_m } else { 1.0 };
        let bump = |s: f64| {
            let mut x = [m.alpha_o_rad, m.beta_o_rad, m.beta_d_rad, m.length_m];
            x[k] += s * h;
            position(&meas(x[0], x[1], x[2], x[3]))
        };
        let col = (bump(1.0) - bump(-1.0)) / (2.0 * h);
        j.set_column(k, &col);
    }
    j
}

fn assert_jacobian_close(m: &TetherMeasurement) -> Result<(), TestCaseError> {
    let (_, j) = position_and_jacobian(m);
    let fd = fd_jacobian(m);
    let scale = j.abs().max().max(m.length_m);
    let err = (j - fd).abs().max();
    prop_assert!(
        err < 2e-6 * scale,
        "{m:?}\nanalytic {j}\nfinite differences {fd}"
    );
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn jacobian_matches_finite_differences(
        alpha in -PI..PI,
        bo in -1.2f64..1.45,
        frac in 0.0f64..1.0,
        l in 0.2f64..12.0,
    ) {
        // Valid domain: βo ≤ βd < π/2, from exactly taut up.
        let bd = bo + frac * (1.52 - bo);
        assert_jacobian_close(&meas(alpha, bo, bd, l))?;
    }

    #[test]
    fn jacobian_matches_finite_differences_leaning_back(
        alpha in -PI..PI,
        bo in -1.2f64..1.45,
        frac in 0.0f64..1.0,
        l in 0.2f64..12.0,
    ) {
        let bd = bo + frac * (1.52 - bo);
        assert_jacobian_close(&meas(alpha, PI - bo, PI - bd, l))?;
    }
}

#[test]
fn jacobian_equals_the_papers_partial_derivatives() {
    // Paper section III-B, eqs. (uncertainty)…(uncertaintyend), valid for |β| < π/2.
    for &(alpha, bo, bd, l) in &[
        (1.774, 0.841, 1.117, 4.284),
        (-0.4, 0.2, 0.9, 2.0),
        (2.5, -0.3, 1.3, 7.0),
    ] {
        let paper = paper_jacobian(&meas(alpha, bo, bd, l));
        let (_, ours) = position_and_jacobian(&meas(alpha, bo, bd, l));
        assert!(
            (ours - paper).abs().max() < 1e-9 * paper.abs().max(),
            "ours {ours}\npaper {paper}"
        );
    }
}

/// Sample covariance of `position` under Gaussian input noise.
fn monte_carlo_cov(m: &TetherMeasurement, sig: &SensorSigmas, n: usize, seed: u64) -> Matrix3<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let std = Normal::new(0.0, 1.0).unwrap();
    let pts: Vec<Vector3<f64>> = (0..n)
        .map(|_| {
            position(&meas(
                m.alpha_o_rad + sig.alpha_o_rad * std.sample(&mut rng),
                m.beta_o_rad + sig.beta_o_rad * std.sample(&mut rng),
                m.beta_d_rad + sig.beta_d_rad * std.sample(&mut rng),
                m.length_m + sig.length_m * std.sample(&mut rng),
            ))
        })
        .collect();
    let mean = pts.iter().sum::<Vector3<f64>>() / n as f64;
    pts.iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<Matrix3<f64>>()
        / (n - 1) as f64
}

#[test]
fn covariance_matches_monte_carlo_near_far_and_near_taut() {
    let table = SensorSigmas::TABLE_II;
    let small = SensorSigmas {
        alpha_o_rad: 0.0005,
        beta_o_rad: 0.002,
        beta_d_rad: 0.004,
        length_m: 0.003,
    };
    let cases = [
        ("near", meas(0.5, 0.6, 1.0, 1.2), table),
        ("table II", meas(1.774, 0.841, 1.117, 4.284), table),
        ("far", meas(-2.0, 0.35, 0.8, 9.0), table),
        // Near-taut: δ = 0.03 rad, noise small enough that samples stay on the valid side.
        ("near-taut", meas(2.2, 0.7, 0.73, 3.0), small),
        ("steep", meas(0.3, 1.35, 1.45, 3.0), small),
    ];
    for (i, (name, m, sig)) in cases.iter().enumerate() {
        let (_, j) = position_and_jacobian(m);
        let analytic = propagate(&j, &sig.covariance());
        let mc = monte_carlo_cov(m, sig, 40_000, 100 + i as u64);
        for r in 0..3 {
            for c in 0..3 {
                let scale = (analytic[(r, r)] * analytic[(c, c)]).sqrt();
                let diff = (mc[(r, c)] - analytic[(r, c)]).abs();
                assert!(
                    diff < 0.06 * scale,
                    "{name} ({r},{c}): MC {} vs analytic {}\n{mc}\n{analytic}",
                    mc[(r, c)],
                    analytic[(r, c)]
                );
            }
        }
    }
}

/// True chains near the taut limit and near the vertical, measured with Table II noise:
/// whatever the validity rule does (Ok or clamped), the reported covariance must cover
/// the actual error about as often as a 95 % ellipsoid should.
#[test]
fn clamped_estimates_keep_an_honest_covariance() {
    let sig = SensorSigmas::TABLE_II;
    let opts = SolveOptions::default();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let std = Normal::new(0.0, 1.0).unwrap();
    for (name, bo_range, delta_max) in [
        ("near-taut", (0.2, 1.2), 0.02),
        ("near-vertical", (1.50, 1.565), 0.005),
    ] {
        let (mut inside, mut total, mut clamped) = (0usize, 0usize, 0usize);
        for k in 0..4000 {
            let bo = bo_range.0 + (bo_range.1 - bo_range.0) * (k as f64 / 4000.0);
            let bd = (bo + delta_max * ((k * 7919) % 1000) as f64 / 1000.0).min(FRAC_PI_2);
            let truth = meas(0.3 * k as f64, bo, bd, 2.0 + (k % 5) as f64);
            let noisy = meas(
                truth.alpha_o_rad + sig.alpha_o_rad * std.sample(&mut rng),
                truth.beta_o_rad + sig.beta_o_rad * std.sample(&mut rng),
                truth.beta_d_rad + sig.beta_d_rad * std.sample(&mut rng),
                truth.length_m + sig.length_m * std.sample(&mut rng),
            );
            let Ok(s) = solve(&noisy, &sig, &opts) else {
                continue;
            };
            if matches!(s.status, SolveStatus::Clamped { .. }) {
                clamped += 1;
            }
            let err = s.position_m - position(&truth);
            assert!(err.norm() < truth.length_m, "{name}: wild error {err:?}");
            total += 1;
            let ok = nees(&err, &s.covariance_m2) <= CHI2_3_95;
            if ok {
                inside += 1;
            }
        }
        let frac = inside as f64 / total as f64;
        eprintln!("{name}: {total} solved, {clamped} clamped, {frac:.3} inside the 95 % ellipsoid");
        assert!(total > 3900, "{name}: only {total} of 4000 solved");
        assert!(
            clamped > 500,
            "{name}: the clamp was hardly exercised ({clamped})"
        );
        assert!(
            frac > 0.9,
            "{name}: only {frac:.3} inside the 95 % ellipsoid"
        );
    }
}
