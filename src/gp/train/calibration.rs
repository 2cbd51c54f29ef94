//! Leave-one-flight-out calibration of the correction's shrinkage `κ` (`gp` module docs,
//! "Calibration"): every training flight is predicted by a model whose `q(u)`, coverage
//! map and residual bound were built without it ([`calibrate`]); the per-flight sums
//! ([`CvSums`]) give each flight's best shrinkage, and the model's is the smallest
//! ([`shrinkage`]).

use crate::gp::model::{
    CalibrationFile, CoverageFile, CvFlight, GateFile, ModelFile, INPUT_DIM as D, OUTPUT_DIM,
};
use crate::gp::predict::{Gate, GpModel};
use crate::gp::train::data::{max_abs_residual, TrainData};
use crate::gp::train::kmeans::coverage_map;
use crate::gp::train::options::TrainError;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The thresholds of a gate as stored in a calibration.
fn gate_file(g: &Gate) -> GateFile {
    GateFile {
        s_min_m: g.s_min_m,
        s_max_m: g.s_max_m,
        coverage_margin: g.coverage_margin,
    }
}

/// One output's whitened `q(u)` without one flight: mean and the rows of `chol(S)`.
pub(super) type FoldQ = (Vec<f64>, Vec<Vec<f64>>);

/// What the calibration needs from training: the normalised inputs, the hyper-parameter
/// subsample, the flights and, per output and flight, `q(u)` without that flight.
pub struct Folds<'a> {
    /// Normalised inputs of all samples.
    pub xn: &'a [[f64; D]],
    /// Indices of the subsample the coverage centres are drawn from.
    pub sub: &'a [usize],
    /// Flight names and sample ranges.
    pub flights: &'a [(String, std::ops::Range<usize>)],
    /// `q[output][flight]`: the optimal `q(u)` on all other flights.
    pub q: &'a [Vec<FoldQ>],
    /// Coverage centres (as for the final model).
    pub coverage_k: usize,
    /// Seed (each fold's coverage map uses `seed + 1 + flight`).
    pub seed: u64,
}

/// Per-flight sums of the calibration, for a gate without shrinkage: `a = Σ λ eᵀμ`,
/// `b = Σ λ²|μ|²`, `c = Σ |e|²` (e the residual, μ the clamped predicted residual, λ the
/// gate), `lambda = Σ λ`, over `n` samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CvSums {
    /// `Σ λ eᵀμ` (m²).
    pub a: f64,
    /// `Σ λ²|μ|²` (m²).
    pub b: f64,
    /// `Σ |e|²` (m²).
    pub c: f64,
    /// `Σ λ`.
    pub lambda: f64,
    /// Samples.
    pub n: usize,
}

impl CvSums {
    /// The squared-error sum with shrinkage `κ`: `Σ|e − κλμ|² = c − 2κa + κ²b`.
    pub fn sse(&self, kappa: f64) -> f64 {
        (self.c - 2.0 * kappa * self.a + kappa * kappa * self.b).max(0.0)
    }

    /// The flight's own best shrinkage `a/b` (`None` when nothing was applied).
    pub fn best_shrinkage(&self) -> Option<f64> {
        (self.b > 0.0).then(|| self.a / self.b)
    }
}

/// The calibration sums of one held-out flight under a model that never saw it.
pub fn cv_sums(model: &GpModel, gate: &Gate, x: &[[f64; D]], y: &[[f64; OUTPUT_DIM]]) -> CvSums {
    let bound = model.max_abs_residual_m();
    let mut s = CvSums::default();
    for (xi, yi) in x.iter().zip(y) {
        let e = nalgebra::Vector3::from(*yi);
        s.c += e.norm_squared();
        s.n += 1;
        let p = model.predict(xi);
        if !(p.mean_m.iter().all(|v| v.is_finite()) && p.var_m2.iter().all(|v| v.is_finite())) {
            continue;
        }
        let lambda = gate.lambda(&p);
        let mu = p.mean_m.zip_map(&bound, |m, b| m.clamp(-b, b));
        s.a += lambda * e.dot(&mu);
        s.b += lambda * lambda * mu.norm_squared();
        s.lambda += lambda;
    }
    s
}

/// The calibrated shrinkage: the smallest of the flights' best shrinkages, within
/// `[0, 1]`. With it, no held-out flight is past its own optimum, so each one's error is
/// no larger than without the correction, with a factor-2 margin (a flight is harmed
/// only when `κ > 2a/b`).
pub fn shrinkage(sums: &[CvSums]) -> f64 {
    sums.iter()
        .filter_map(CvSums::best_shrinkage)
        .fold(1.0f64, f64::min)
        .clamp(0.0, 1.0)
}

/// Leave-one-flight-out calibration: each training flight is predicted by a model with
/// the final hyper-parameters and inducing inputs but `q(u)`, coverage map and residual
/// bound built without it, gated by `gate` (shrinkage 1); [`shrinkage`] of the
/// per-flight sums is the model's `κ`.
pub fn calibrate(
    file: &ModelFile,
    data: &TrainData,
    folds: &Folds,
    gate: &Gate,
) -> Result<CalibrationFile, TrainError> {
    let gate = Gate {
        shrinkage: 1.0,
        ..*gate
    };
    let nf = folds.flights.len();
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, nf);
    let fold = |f: usize| -> Result<CvSums, TrainError> {
        let r = folds.flights[f].1.clone();
        let outside = |i: &usize| !r.contains(i);
        let xs: Vec<[f64; D]> = folds
            .sub
            .iter()
            .filter(|i| outside(i))
            .map(|&i| folds.xn[i])
            .collect();
        let x_rest: Vec<[f64; D]> = folds.xn[..r.start]
            .iter()
            .chain(&folds.xn[r.end..])
            .copied()
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(folds.seed.wrapping_add(1 + f as u64));
        let (centres, radii) = coverage_map(&xs, &x_rest, folds.coverage_k, &mut rng);
        let mut ff = file.clone();
        // The fold's own gate is passed to `cv_sums`; this only satisfies the format.
        ff.calibration = Some(CalibrationFile {
            method: "calibration fold".into(),
            gate: gate_file(&gate),
            shrinkage: 1.0,
            flights: Vec::new(),
        });
        ff.coverage = Some(CoverageFile {
            centres: centres.iter().map(|c| c.to_vec()).collect(),
            radii,
        });
        for (j, o) in ff.outputs.iter_mut().enumerate() {
            (o.q_mean, o.q_chol) = folds.q[j][f].clone();
            let rest = data.y[..r.start].iter().chain(&data.y[r.end..]);
            o.max_abs_residual_m = Some(max_abs_residual(rest, j));
        }
        let model =
            GpModel::from_file(ff, "calibration fold").map_err(|source| TrainError::Fold {
                flight: folds.flights[f].0.clone(),
                source,
            })?;
        Ok(cv_sums(&model, &gate, &data.x[r.clone()], &data.y[r]))
    };
    let sums: Vec<CvSums> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let fold = &fold;
                scope.spawn(move || {
                    (w..nf)
                        .step_by(workers)
                        .map(|f| (f, fold(f)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        let mut all: Vec<(usize, Result<CvSums, TrainError>)> = handles
            .into_iter()
            .flat_map(|h| h.join().expect("calibration thread panicked"))
            .collect();
        all.sort_by_key(|(f, _)| *f);
        all.into_iter()
            .map(|(_, s)| s)
            .collect::<Result<Vec<_>, _>>()
    })?;
    let kappa = shrinkage(&sums);
    let rmse = |sse: f64, n: usize| (sse / n.max(1) as f64).sqrt();
    Ok(CalibrationFile {
        method: "leave-one-flight-out: final hyper-parameters and inducing inputs; q(u), coverage map and residual bound without the flight; shrinkage = min over flights of their best shrinkage, capped at 1".into(),
        gate: gate_file(&gate),
        shrinkage: kappa,
        flights: folds
            .flights
            .iter()
            .zip(&sums)
            .map(|((name, _), s)| CvFlight {
                source: name.clone(),
                samples: s.n,
                catenary_rmse_m: rmse(s.c, s.n),
                gp_rmse_m: rmse(s.sse(kappa), s.n),
                best_shrinkage: s.best_shrinkage(),
                lambda_mean: kappa * s.lambda / s.n.max(1) as f64,
            })
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shrinkage_is_the_smallest_flight_optimum_within_0_1() {
        let f = |a: f64, b: f64| CvSums {
            a,
            b,
            c: 1.0,
            lambda: 0.0,
            n: 10,
        };
        assert_eq!(shrinkage(&[f(0.9, 1.0), f(0.6, 1.0)]), 0.6);
        assert_eq!(shrinkage(&[f(2.0, 1.0)]), 1.0);
        assert_eq!(shrinkage(&[f(-0.1, 1.0), f(0.5, 1.0)]), 0.0);
        // A flight the gate withheld everything on does not constrain it.
        assert_eq!(shrinkage(&[f(0.0, 0.0), f(0.8, 1.0)]), 0.8);
        // At its own optimum a/b a flight gains a²/b; at 2a/b it is back to c.
        let s = f(0.3, 0.5);
        assert!((s.sse(0.6) - (1.0 - 0.09 / 0.5)).abs() < 1e-12);
        assert!((s.sse(1.2) - 1.0).abs() < 1e-12);
    }
}
