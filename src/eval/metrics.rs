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

/// Accumulates errors and NEES values.
#[derive(Debug, Clone, Default)]
pub struct ErrorAccumulator {
    errors_m: Vec<f64>,
    nees: Vec<f64>,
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
        self.errors_m.push(err.norm());
        self.nees.push(nees(err, cov));
    }

    /// Appends another accumulator (pooling).
    pub fn extend(&mut self, other: &ErrorAccumulator) {
        self.errors_m.extend_from_slice(&other.errors_m);
        self.nees.extend_from_slice(&other.nees);
    }

    /// The 3-D errors pushed so far (m), in order.
    pub fn errors_m(&self) -> &[f64] {
        &self.errors_m
    }

    /// Statistics; all zero when empty.
    pub fn stats(&self) -> ErrorStats {
        let n = self.errors_m.len();
        if n == 0 {
            return ErrorStats::default();
        }
        let nf = n as f64;
        let mut sorted = self.errors_m.clone();
        sorted.sort_by(f64::total_cmp);
        // Nearest-rank percentile.
        let p95 = sorted[((0.95 * nf).ceil() as usize).clamp(1, n) - 1];
        let finite_nees: Vec<f64> = self
            .nees
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .collect();
        ErrorStats {
            n,
            rmse_m: (sorted.iter().map(|e| e * e).sum::<f64>() / nf).sqrt(),
            mean_m: sorted.iter().sum::<f64>() / nf,
            p95_m: p95,
            max_m: sorted[n - 1],
            nees_mean: if finite_nees.is_empty() {
                f64::INFINITY
            } else {
                finite_nees.iter().sum::<f64>() / finite_nees.len() as f64
            },
            nees_in95: self.nees.iter().filter(|v| **v <= CHI2_3_95).count() as f64 / nf,
            nees_beyond3s: self.nees.iter().filter(|v| **v > CHI2_3_3SIGMA).count() as f64 / nf,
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
    /// Whether `record` keeps the trace (`evaluate --plot`; off, a long log costs
    /// 16 bytes per evaluated row instead of about 130).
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
            .filter(|c| !c.errors_m().is_empty())
            .map(|c| self.lambda_sum / c.errors_m().len() as f64)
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
