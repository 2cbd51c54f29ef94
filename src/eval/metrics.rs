//! Accuracy and consistency metrics over estimates with ground truth (pure). For each
//! flight: duration, sample counts, 3-D error RMSE / mean / p95 / max, and covariance
//! consistency as the normalised estimation error squared (NEES = eᵀ Σ⁻¹ e, expected 3)
//! and the fraction of samples inside the 95 % χ²(3) ellipsoid and beyond the "3σ"
//! one (χ²(3) at 99.73 %, the probability mass of ±3σ in one dimension).

use crate::estimator::pipeline::Estimate;
use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

/// 95 % quantile of the χ² distribution with 3 degrees of freedom.
pub const CHI2_3_95: f64 = 7.814_727_903_251_178;

/// The "3σ" bound of a 3-D error: the χ²(3) quantile at `erf(3/√2)` = 99.730 %, the
/// mass within ±3σ in one dimension. An honest covariance has 0.27 % of its errors beyond.
pub const CHI2_3_3SIGMA: f64 = 14.156_413_609_126_755;

/// Error statistics of one set of estimates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct ErrorStats {
    /// Samples the statistics are over.
    pub n: usize,
    /// Root-mean-square 3-D error (m).
    pub rmse_m: f64,
    /// Mean 3-D error (m).
    pub mean_m: f64,
    /// 95th percentile of the 3-D error (m).
    pub p95_m: f64,
    /// Largest 3-D error (m).
    pub max_m: f64,
    /// Mean NEES (3 for a consistent covariance).
    pub nees_mean: f64,
    /// Fraction of samples with NEES inside the 95 % χ²(3) bound.
    pub nees_in95: f64,
    /// Fraction of samples with NEES beyond the 3σ bound [`CHI2_3_3SIGMA`] (0.27 % for
    /// an honest covariance): estimates that are confidently wrong.
    pub nees_beyond3s: f64,
}

/// Accumulates errors and NEES values in memory independent of their number (a 1 GB
/// log streams through `evaluate`): running sums and counts, and for the 95th percentile
/// a sparse histogram of the errors in log-spaced bins [`P95_BIN_LN`] wide, each holding
/// its count and its largest error. The p95 is the largest error of the bin where the
/// nearest rank falls: exact when that bin holds one value, otherwise at most 0.1 % above
/// the exact one. At most about 25,000 bins exist between 1 µm and 10 km.
#[derive(Debug, Clone, Default)]
pub struct ErrorAccumulator {
    /// Errors pushed.
    n: usize,
    /// Sum of the errors (m) and of their squares (m²).
    sum_m: f64,
    sum_sq_m2: f64,
    /// Largest error (m); NaN ones count as the largest, as `f64::total_cmp` sorts them.
    max_m: f64,
    /// Finite NEES values: their number and sum.
    nees_finite: usize,
    nees_sum: f64,
    /// NEES inside the 95 % bound, and beyond the 3σ one.
    in95: usize,
    beyond3s: usize,
    /// Bin index → (count, largest error in the bin (m)).
    hist: std::collections::BTreeMap<i32, (u64, f64)>,
}

/// Width of the p95 histogram's bins, in natural log of the error: 0.1 %.
pub const P95_BIN_LN: f64 = 1e-3;

/// The histogram bin of an error (m): zero and tiny errors in the lowest, NaN in the
/// highest.
fn p95_bin(e_m: f64) -> i32 {
    if e_m.is_nan() {
        i32::MAX
    } else if e_m <= 1e-6 {
        i32::MIN
    } else {
        (e_m.ln() / P95_BIN_LN).floor().min(f64::from(i32::MAX - 1)) as i32
    }
}

/// NEES of an error under a covariance (∞ when the covariance is not positive definite).
pub fn nees(err: &Vector3<f64>, cov: &Matrix3<f64>) -> f64 {
    match cov.cholesky() {
        Some(ch) => err.dot(&ch.solve(err)),
        None => f64::INFINITY,
    }
}

impl ErrorAccumulator {
    /// Adds one estimate's error `est − truth` and covariance.
    pub fn push(&mut self, err: &Vector3<f64>, cov: &Matrix3<f64>) {
        let e = err.norm();
        self.n += 1;
        self.sum_m += e;
        self.sum_sq_m2 += e * e;
        if e.total_cmp(&self.max_m).is_gt() || self.n == 1 {
            self.max_m = e;
        }
        let v = nees(err, cov);
        if v.is_finite() {
            self.nees_finite += 1;
            self.nees_sum += v;
        }
        self.in95 += usize::from(v <= CHI2_3_95);
        self.beyond3s += usize::from(v > CHI2_3_3SIGMA);
        let bin = self.hist.entry(p95_bin(e)).or_insert((0, e));
        bin.0 += 1;
        if e.total_cmp(&bin.1).is_gt() {
            bin.1 = e;
        }
    }

    /// Adds another accumulator (pooling).
    pub fn extend(&mut self, other: &ErrorAccumulator) {
        if other.n == 0 {
            return;
        }
        if self.n == 0 || other.max_m.total_cmp(&self.max_m).is_gt() {
            self.max_m = other.max_m;
        }
        self.n += other.n;
        self.sum_m += other.sum_m;
        self.sum_sq_m2 += other.sum_sq_m2;
        self.nees_finite += other.nees_finite;
        self.nees_sum += other.nees_sum;
        self.in95 += other.in95;
        self.beyond3s += other.beyond3s;
        for (k, (c, m)) in &other.hist {
            let bin = self.hist.entry(*k).or_insert((0, *m));
            bin.0 += c;
            if m.total_cmp(&bin.1).is_gt() {
                bin.1 = *m;
            }
        }
    }

    /// Errors pushed so far.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether none was pushed.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Statistics; all zero when empty.
    pub fn stats(&self) -> ErrorStats {
        let n = self.n;
        if n == 0 {
            return ErrorStats::default();
        }
        let nf = n as f64;
        // Nearest-rank percentile, from the histogram.
        let rank = ((0.95 * nf).ceil() as u64).clamp(1, n as u64);
        let mut seen = 0;
        let mut p95 = self.max_m;
        for (count, largest) in self.hist.values() {
            seen += count;
            if seen >= rank {
                p95 = *largest;
                break;
            }
        }
        ErrorStats {
            n,
            rmse_m: (self.sum_sq_m2 / nf).sqrt(),
            mean_m: self.sum_m / nf,
            p95_m: p95,
            max_m: self.max_m,
            nees_mean: if self.nees_finite == 0 {
                f64::INFINITY
            } else {
                self.nees_sum / self.nees_finite as f64
            },
            nees_in95: self.in95 as f64 / nf,
            nees_beyond3s: self.beyond3s as f64 / nf,
        }
    }
}

/// One evaluated sample, kept for the figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoint {
    /// Sample time (s).
    pub t_s: f64,
    /// Ground truth (m, base frame).
    pub truth_m: Vector3<f64>,
    /// Catenary estimate (m, base frame).
    pub catenary_m: Vector3<f64>,
    /// Catenary std-devs per axis (m).
    pub catenary_sd_m: Vector3<f64>,
    /// Corrected estimate (m, base frame), when a corrector ran.
    pub corrected_m: Option<Vector3<f64>>,
}

/// Everything evaluate reports about one flight.
#[derive(Debug, Clone, Default)]
pub struct FlightEval {
    /// Rows in the log.
    pub samples: usize,
    /// First and last sample time (s).
    pub t_range_s: Option<(f64, f64)>,
    /// Rows without ground truth (skipped).
    pub skipped_no_gt: usize,
    /// Rows with ground truth that produced no estimate, by reason.
    pub rejected: std::collections::BTreeMap<&'static str, usize>,
    /// Estimates that were clamped (near-taut / steep, see catenary docs).
    pub clamped: usize,
    /// Catenary-only errors.
    pub catenary: ErrorAccumulator,
    /// Corrected (final) errors, when a corrector ran.
    pub corrected: Option<ErrorAccumulator>,
    /// Sum of the gate λ over corrected samples.
    pub lambda_sum: f64,
    /// Every evaluated sample, in order (for the figures), when `keep_trace`.
    pub trace: Vec<TracePoint>,
    /// Whether `record` keeps the trace (`evaluate --plot`, about 130 bytes per evaluated
    /// row; off, the memory does not grow with the log).
    pub keep_trace: bool,
}

impl FlightEval {
    /// Records one row's outcome: its time, truth and estimate (or rejection reason).
    pub fn record(
        &mut self,
        t_s: f64,
        truth_m: Option<[f64; 3]>,
        outcome: Result<&Estimate, &'static str>,
    ) {
        self.samples += 1;
        self.t_range_s = Some(match self.t_range_s {
            None => (t_s, t_s),
            Some((a, b)) => (a.min(t_s), b.max(t_s)),
        });
        let Some(gt) = truth_m else {
            self.skipped_no_gt += 1;
            return;
        };
        let gt = Vector3::from(gt);
        match outcome {
            Err(reason) => *self.rejected.entry(reason).or_default() += 1,
            Ok(e) => {
                if e.status.as_str() == "clamped" {
                    self.clamped += 1;
                }
                self.catenary.push(&(e.catenary_m - gt), &e.catenary_cov_m2);
                let c = &e.catenary_cov_m2;
                if self.keep_trace {
                    self.trace.push(TracePoint {
                        t_s,
                        truth_m: gt,
                        catenary_m: e.catenary_m,
                        catenary_sd_m: Vector3::new(
                            c[(0, 0)].sqrt(),
                            c[(1, 1)].sqrt(),
                            c[(2, 2)].sqrt(),
                        ),
                        corrected_m: e.lambda.map(|_| e.position_m),
                    });
                }
                if let Some(lambda) = e.lambda {
                    self.corrected
                        .get_or_insert_with(ErrorAccumulator::default)
                        .push(&(e.position_m - gt), &e.covariance_m2);
                    self.lambda_sum += lambda;
                }
            }
        }
    }

    /// Duration of the flight (s).
    pub fn duration_s(&self) -> f64 {
        self.t_range_s.map_or(0.0, |(a, b)| b - a)
    }

    /// Mean gate λ, when a corrector ran.
    pub fn lambda_mean(&self) -> Option<f64> {
        self.corrected
            .as_ref()
            .filter(|c| !c.is_empty())
            .map(|c| self.lambda_sum / c.len() as f64)
    }

    /// Pools another flight into this one (for the overall row).
    pub fn pool(&mut self, other: &FlightEval) {
        self.samples += other.samples;
        self.skipped_no_gt += other.skipped_no_gt;
        self.clamped += other.clamped;
        for (k, v) in &other.rejected {
            *self.rejected.entry(k).or_default() += v;
        }
        self.catenary.extend(&other.catenary);
        if let Some(c) = &other.corrected {
            self.corrected
                .get_or_insert_with(ErrorAccumulator::default)
                .extend(c);
        }
        self.lambda_sum += other.lambda_sum;
        self.trace.extend_from_slice(&other.trace);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_by_hand() {
        let mut acc = ErrorAccumulator::default();
        let cov = Matrix3::identity() * 0.01;
        for e in [0.1, 0.2, 0.3, 0.4] {
            acc.push(&Vector3::new(e, 0.0, 0.0), &cov);
        }
        let s = acc.stats();
        assert_eq!(s.n, 4);
        assert!((s.rmse_m - (0.3f64 / 4.0).sqrt()).abs() < 1e-12);
        assert!((s.mean_m - 0.25).abs() < 1e-12);
        assert_eq!(s.max_m, 0.4);
        assert_eq!(s.p95_m, 0.4);
        // NEES = e²/0.01: 1, 4, 9, 16 → mean 7.5, inside 7.81: 2 of 4, beyond 14.16: 1.
        assert!((s.nees_mean - 7.5).abs() < 1e-9);
        assert_eq!(s.nees_in95, 0.5);
        assert_eq!(s.nees_beyond3s, 0.25);
    }

    #[test]
    fn p95_from_the_histogram_is_within_a_bin_of_the_exact_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let cov = Matrix3::identity() * 0.01;
        let (mut a, mut b) = (ErrorAccumulator::default(), ErrorAccumulator::default());
        let mut all = Vec::new();
        for k in 0..20_000 {
            let e = 0.05 * (-rng.random::<f64>().ln()).powf(1.5);
            all.push(e);
            let acc = if k % 3 == 0 { &mut a } else { &mut b };
            acc.push(&Vector3::new(0.0, e, 0.0), &cov);
        }
        a.extend(&b);
        all.sort_by(f64::total_cmp);
        let exact = all[(0.95 * all.len() as f64).ceil() as usize - 1];
        let s = a.stats();
        assert!(
            s.p95_m >= exact && s.p95_m <= exact * (1.0 + 1.01 * P95_BIN_LN),
            "{} vs {exact}",
            s.p95_m
        );
        assert_eq!(s.max_m, all[all.len() - 1]);
        assert_eq!(s.n, 20_000);
        // Bounded: bins, not samples.
        assert!(a.hist.len() < 20_000 / 2, "{} bins", a.hist.len());
    }

    #[test]
    fn nees_uses_full_covariance() {
        let mut cov = Matrix3::identity();
        cov[(0, 1)] = 0.9;
        cov[(1, 0)] = 0.9;
        // Along the correlated direction the error is cheap, across it expensive.
        let along = nees(&Vector3::new(1.0, 1.0, 0.0), &cov);
        let across = nees(&Vector3::new(1.0, -1.0, 0.0), &cov);
        assert!((along - 2.0 / 1.9).abs() < 1e-12);
        assert!((across - 2.0 / 0.1).abs() < 1e-9);
        assert_eq!(nees(&Vector3::x(), &Matrix3::zeros()), f64::INFINITY);
    }
}
