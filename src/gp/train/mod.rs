//! Sparse-GP training (paper section III-C): k-means++ initialisation, then Adam on the
//! collapsed variational bound (Titsias 2009), then the closed-form optimal `q(u)` on all
//! data, stored whitened in the [`crate::gp`] model format. Pure: time is data (the date
//! is passed in), progress is a callback, randomness comes from the seed.
//!
//! Why the collapsed bound rather than mini-batch SVGP: for Gaussian noise the optimal
//! `q(u)` is analytic, so the bound depends only on the kernel hyper-parameters, the noise
//! and the inducing inputs (8 + 7m numbers instead of also the m + m(m+1)/2 variational
//! ones). Its value and exact gradient are functions of `P = K_uf K_fu` and `b = K_uf y`,
//! so one step costs two `m × m × n` matrix products, has no gradient noise, and the
//! final `q(u)` is the exact optimum of the SVGP ELBO for those hyper-parameters (the
//! collapsed bound *is* the SVGP ELBO at that `q(u)`). The hyper-parameters and inducing
//! inputs are fitted on a seeded subsample of `batch` points (each Adam step = one pass
//! over it, counted as an epoch); `q(u)` and the reported ELBO use every sample.
//!
//! Bound, with `K = K_uu + jitter·I = L Lᵀ`, `A = L⁻¹ P L⁻ᵀ`, `B = I + βA` (β = 1/σ²),
//! `c = L⁻¹ b`: `F = −n/2 ln 2π + n/2 ln β − ½ ln|B| − β/2 yᵀy + β²/2 cᵀB⁻¹c −
//! β/2 (n s² − tr A)`. Its gradients with respect to `K`, `P`, `b` and β are written in
//! whitened form (`L⁻ᵀ(·)L⁻¹` of small matrices) and chained through the kernel.
//!
//! The steps, one file each: [`data`] (log rows → residual samples, flight by flight),
//! [`kmeans`](mod@kmeans) (initial inducing points, coverage map), [`bound`] (the bound, its
//! gradient, Adam, the optimal `q(u)`), [`calibration`] (the held-out flights and the
//! shrinkage); [`train`] here runs them in that order, with [`options`].

// Index loops mirror the formulas (sums over d, j, k); iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

pub mod bound;
pub mod calibration;
pub mod data;
pub mod kmeans;
pub mod options;
pub mod progress;

pub use data::TrainData;
pub use options::{TrainError, TrainOptions};
pub use progress::{Event, Phase};

use crate::estimator::fused::Solver;
use crate::estimator::motion::RATE_TIME_CONSTANT_S;
use crate::gp::model::{
    CoverageFile, InputKind, ModelFile, OutputFile, TrainingMeta, FORMAT, INPUT_DIM as D,
    OUTPUT_DIM, VERSION,
};
use bound::{fit_output, q_from_stats, DataStats, Hyper};
use calibration::{calibrate, FoldQ, Folds};
use data::{max_abs_residual, moments};
use kmeans::{coverage_map, kmeans};
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Trains a model on `data`. `date` and `sources` go into the metadata; `progress` is
/// called (from worker threads too) with the [`Event`]s of the phases in
/// [`progress::plan`]'s order. Ends with the leave-one-flight-out calibration
/// ([`calibrate`]).
pub fn train(
    data: &TrainData,
    opts: &TrainOptions,
    date: &str,
    sources: Vec<String>,
    progress: &(dyn Fn(Event) + Sync),
) -> Result<ModelFile, TrainError> {
    if data.mixed_base_estimators {
        return Err(TrainError::MixedBaseEstimators);
    }
    let n = data.x.len();
    let needed = opts.inducing.max(1) * 2;
    if n < needed {
        return Err(TrainError::TooFewSamples { samples: n, needed });
    }
    let flights = data.flights();
    if flights.len() < 2 {
        return Err(TrainError::TooFewFlights {
            flights: flights.len(),
        });
    }
    let (mut in_mean, mut in_sd) = moments(&data.x, 1e-9);
    // The inputs the model does not take are 0 throughout (normalised and raw), so they
    // add exact zeros to every kernel, distance and gradient and the fit is that of the
    // model's own inputs (`INPUT_DIM`); the file stores only those.
    let dim = opts.inputs.dim();
    for d in dim..D {
        (in_mean[d], in_sd[d]) = (0.0, 1.0);
    }
    let (out_mean, out_sd) = moments(&data.y, 1e-6);
    let xn: Vec<[f64; D]> = data
        .x
        .iter()
        .map(|r| {
            std::array::from_fn(|d| {
                if d < dim {
                    (r[d] - in_mean[d]) / in_sd[d]
                } else {
                    0.0
                }
            })
        })
        .collect();
    let yn: Vec<[f64; OUTPUT_DIM]> = data
        .y
        .iter()
        .map(|r| std::array::from_fn(|j| (r[j] - out_mean[j]) / out_sd[j]))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    // Seeded subsample (partial Fisher–Yates).
    let mut idx: Vec<usize> = (0..n).collect();
    let ns = opts.batch.clamp(needed.min(n), n);
    for i in 0..ns {
        let j = rng.random_range(i..n);
        idx.swap(i, j);
    }
    let sub: Vec<usize> = idx[..ns].to_vec();
    let xs: Vec<[f64; D]> = sub.iter().map(|&i| xn[i]).collect();
    progress(Event::Begin(Phase::KMeans));
    let centres = kmeans(&xs, opts.inducing, 20, &mut rng);
    let (cov_centres, radii) = coverage_map(&xs, &xn, 2 * opts.inducing, &mut rng);
    let init = Hyper {
        log_var: 0.0,
        log_ls: [0.0; D],
        log_noise: (0.1f64).ln(),
        z: centres.clone(),
    };
    let kind = opts.kernel;
    let numerical = |output, what| TrainError::Numerical { output, what };
    // The hyper-parameters of the three outputs, each on its own thread.
    progress(Event::Begin(Phase::Hyper));
    let hypers: Vec<Result<Hyper, TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..OUTPUT_DIM)
            .map(|j| {
                let (xs, init) = (&xs, init.clone());
                let ys: Vec<f64> = sub.iter().map(|&i| yn[i][j]).collect();
                scope.spawn(move || {
                    let report = |_step, f| {
                        progress(Event::Adam {
                            output: j,
                            elbo_per_sample: f,
                        })
                    };
                    fit_output(init, kind, opts, xs, &ys, &report)
                        .map(|(h, _)| h)
                        .map_err(|_| numerical(j, "K_uu or B"))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("training thread panicked"))
            .collect()
    });
    let hypers = hypers.into_iter().collect::<Result<Vec<_>, _>>()?;
    // One pass over the data per output, flight by flight: the statistics without a
    // flight are the total minus that flight's.
    progress(Event::Begin(Phase::Posterior));
    let ranges: Vec<std::ops::Range<usize>> = flights.iter().map(|(_, r)| r.clone()).collect();
    type Fitted = (OutputFile, f64, Vec<FoldQ>);
    let results: Vec<Result<Fitted, TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = hypers
            .into_iter()
            .enumerate()
            .map(|(j, h)| {
                let (xn, yn, ranges) = (&xn, &yn, &ranges);
                scope.spawn(move || -> Result<Fitted, TrainError> {
                    let yall: Vec<f64> = yn.iter().map(|r| r[j]).collect();
                    let per: Vec<DataStats> = ranges
                        .iter()
                        .map(|r| DataStats::of(&h, kind, &xn[r.clone()], &yall[r.clone()]))
                        .collect();
                    let total = per[1..]
                        .iter()
                        .fold(per[0].clone(), |acc, s| acc.add(s, 1.0));
                    let q_of = |st: DataStats| {
                        q_from_stats(&h, &st.with_kuu(&h, kind, opts.jitter))
                            .map(|(qm, ls, elbo)| (qm.as_slice().to_vec(), chol_rows(&ls), elbo))
                    };
                    let (q_mean, q_chol, elbo) =
                        q_of(total.clone()).ok_or(numerical(j, "optimal q(u)"))?;
                    let folds = per
                        .iter()
                        .map(|pf| {
                            q_of(total.add(pf, -1.0))
                                .map(|(qm, qc, _)| (qm, qc))
                                .ok_or(numerical(j, "optimal q(u) without one flight"))
                        })
                        .collect::<Result<Vec<_>, _>>()?;
                    let max_abs = max_abs_residual(data.y.iter(), j);
                    progress(Event::Unit(Phase::Posterior));
                    Ok((
                        OutputFile {
                            name: ["x", "y", "z"][j].into(),
                            output_mean: out_mean[j],
                            output_scale: out_sd[j],
                            kernel: kind,
                            variance: h.log_var.exp(),
                            lengthscales: h.log_ls[..dim].iter().map(|l| l.exp()).collect(),
                            mean_constant: 0.0,
                            noise_variance: h.log_noise.exp(),
                            jitter: opts.jitter,
                            predictive_jitter: 0.0,
                            inducing: h.z.iter().map(|r| r[..dim].to_vec()).collect(),
                            q_mean,
                            q_chol,
                            max_abs_residual_m: Some(max_abs),
                        },
                        elbo,
                        folds,
                    ))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("training thread panicked"))
            .collect()
    });
    let mut outputs = Vec::with_capacity(OUTPUT_DIM);
    let mut folds = Vec::with_capacity(OUTPUT_DIM);
    let mut final_elbo = 0.0;
    for r in results {
        let (o, e, f) = r?;
        final_elbo += e;
        outputs.push(o);
        folds.push(f);
    }
    let mut file = ModelFile {
        format: FORMAT.into(),
        version: VERSION,
        input_names: opts.inputs.names().iter().map(|s| s.to_string()).collect(),
        input_mean: in_mean[..dim].to_vec(),
        input_scale: in_sd[..dim].to_vec(),
        outputs,
        coverage: Some(CoverageFile {
            centres: cov_centres.iter().map(|c| c[..dim].to_vec()).collect(),
            radii,
        }),
        gravity_mps2: Some(opts.gravity_mps2),
        // Data assembled without a pipeline (tests) is taken as the closed form's.
        base_estimator: Some(data.base_estimator.unwrap_or(Solver::ClosedForm)),
        calibration: None,
        // The rates a motion model learnt from; a paper model takes none.
        motion_rate_time_constant_s: (opts.inputs == InputKind::Motion)
            .then(|| data.rate_time_constant_s.unwrap_or(RATE_TIME_CONSTANT_S)),
        training: TrainingMeta {
            data_hash: data.hash(),
            samples: n,
            inducing: opts.inducing,
            epochs: opts.epochs,
            batch: ns,
            seed: opts.seed,
            final_elbo,
            date: date.to_string(),
            objective: "collapsed Titsias bound (Adam on hyper-parameters and inducing inputs over a seeded subsample), optimal q(u) on all data".into(),
            sources,
        },
    };
    let folds = Folds {
        xn: &xn,
        sub: &sub,
        flights: &flights,
        q: &folds,
        coverage_k: 2 * opts.inducing,
        seed: opts.seed,
    };
    progress(Event::Begin(Phase::HeldOut));
    file.calibration = Some(calibrate(&file, data, &folds, &opts.gate, progress)?);
    progress(Event::Done);
    Ok(file)
}

/// Rows of a lower-triangular factor as stored in the model file.
fn chol_rows(l: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..l.nrows())
        .map(|i| (0..=i).map(|k| l[(i, k)]).collect())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::predict::GpModel;

    #[test]
    fn one_flight_is_too_few_for_the_calibration() {
        let one = TrainData {
            x: vec![[0.0; D]; 4],
            y: vec![[0.0; 3]; 4],
            flight_starts: vec![0],
            flight_names: vec!["only".into()],
            sensor_cov_m2: Vec::new(),
            ..TrainData::default()
        };
        let opts = TrainOptions {
            inducing: 1,
            ..TrainOptions::default()
        };
        let e = train(&one, &opts, "", vec![], &|_| {}).unwrap_err();
        assert!(matches!(e, TrainError::TooFewFlights { flights: 1 }), "{e}");
    }

    #[test]
    fn the_data_records_its_base_estimator_and_mixed_data_is_refused() {
        use crate::estimator::pipeline::{Pipeline, PipelineParams};
        use crate::flightlog::LogRow;
        let pipe = |solver| {
            let mut p = PipelineParams::default();
            p.fusion.solver = solver;
            Pipeline::new(p)
        };
        let (closed, fused) = (pipe(Solver::ClosedForm), pipe(Solver::Fused));
        // βo 0.5, βd 0.9 on 3 m of the default 22 g/m tether hold 1.03 N; 1.05 N is a
        // slightly inconsistent tension, which the fused estimate weighs in.
        let row = |i: usize| LogRow {
            t_s: 0.02 * i as f64,
            alpha_o_rad: 0.01 * i as f64,
            beta_o_rad: 0.5,
            beta_d_rad: Some(0.9),
            gimbal: None,
            q_wxyz: None,
            length_m: 3.0,
            tension_n: Some(1.05),
            gt_m: Some([1.0, 0.0, 2.0]),
            base_attitude: None,
        };
        let mut d = TrainData::default();
        assert_eq!(d.base_estimator, None);
        d.start_flight("a");
        d.push_row(&row(0), &fused);
        assert_eq!(d.base_estimator, Some(Solver::Fused));
        assert!(!d.mixed_base_estimators);
        // The residual is the fused estimate's, not the closed form's.
        let s = row(0).sample().unwrap();
        let pf = fused.estimate(&s).unwrap().catenary_m;
        let pc = closed.estimate(&s).unwrap().catenary_m;
        assert!((pf - pc).norm() > 1e-4, "{pf} {pc}");
        assert_eq!(d.y[0], [1.0 - pf.x, 0.0 - pf.y, 2.0 - pf.z]);
        for i in 1..40 {
            d.push_row(&row(i), &fused);
        }
        d.start_flight("b");
        for i in 40..80 {
            d.push_row(&row(i), &fused);
        }
        let opts = TrainOptions {
            inducing: 5,
            epochs: 2,
            batch: 80,
            ..TrainOptions::default()
        };
        let f = train(&d, &opts, "", vec![], &|_| {}).unwrap();
        assert_eq!(f.base_estimator, Some(Solver::Fused));
        // One flight through the closed form among fused ones: refused.
        d.start_flight("c");
        d.push_row(&row(80), &closed);
        assert!(d.mixed_base_estimators);
        let e = train(&d, &opts, "", vec![], &|_| {}).unwrap_err();
        assert!(matches!(e, TrainError::MixedBaseEstimators), "{e}");
    }

    #[test]
    fn training_fits_a_smooth_function_and_is_deterministic() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mk = |rng: &mut ChaCha8Rng, n: usize| {
            let mut d = TrainData::default();
            for _ in 0..n {
                let x: [f64; D] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let f = [0.05 * (2.0 * x[0]).sin(), 0.03 * x[1] * x[2], 0.02 * x[6]];
                d.x.push(x);
                d.y.push(std::array::from_fn(|j| {
                    f[j] + 0.002 * rng.random_range(-1.0..1.0)
                }));
            }
            d
        };
        // Two "flights" of 300 samples each (the calibration holds each out in turn).
        let mut train_d = mk(&mut rng, 600);
        train_d.flight_starts = vec![0, 300];
        train_d.flight_names = vec!["a".into(), "b".into()];
        let test_d = mk(&mut rng, 200);
        let opts = TrainOptions {
            inducing: 25,
            epochs: 60,
            batch: 600,
            seed: 3,
            learning_rate: 0.05,
            ..TrainOptions::default()
        };
        let f1 = train(&train_d, &opts, "2026-01-01T00:00:00Z", vec![], &|_| {}).unwrap();
        let f2 = train(&train_d, &opts, "2026-01-01T00:00:00Z", vec![], &|_| {}).unwrap();
        assert_eq!(f1, f2, "same seed, same model");
        let model = GpModel::from_file(f1, "t").unwrap();
        let (mut se0, mut se1) = (0.0, 0.0);
        for (x, y) in test_d.x.iter().zip(&test_d.y) {
            let p = model.predict(x);
            for j in 0..3 {
                se0 += y[j] * y[j];
                se1 += (y[j] - p.mean_m[j]).powi(2);
            }
        }
        assert!(
            se1 < 0.1 * se0,
            "GP explains < 90 % of the residual: {se1} vs {se0}"
        );
    }

    /// A residual that flips with the direction of motion (the sign of the azimuth rate,
    /// as gimbal friction does): the motion inputs learn it, the paper's seven cannot see
    /// it (and their model ignores the rates it was given). Each file stores its inputs.
    #[test]
    fn motion_inputs_learn_a_direction_dependent_residual() {
        use crate::gp::model::{InputKind, INPUT_NAMES};
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mk = |rng: &mut ChaCha8Rng, n: usize| {
            let mut d = TrainData::default();
            for _ in 0..n {
                let mut x: [f64; D] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                x[7] = if rng.random_bool(0.5) { 0.12 } else { -0.12 } + 0.01 * x[8];
                let dir = x[7].signum();
                let f = [0.03 * dir + 0.02 * x[0], -0.02 * dir, 0.01 * x[1]];
                d.x.push(x);
                d.y.push(std::array::from_fn(|j| {
                    f[j] + 0.002 * rng.random_range(-1.0..1.0)
                }));
            }
            d
        };
        let mut train_d = mk(&mut rng, 600);
        train_d.flight_starts = vec![0, 300];
        train_d.flight_names = vec!["a".into(), "b".into()];
        let test_d = mk(&mut rng, 300);
        let rmse = |inputs: InputKind| {
            let opts = TrainOptions {
                inducing: 30,
                epochs: 80,
                batch: 600,
                seed: 2,
                learning_rate: 0.05,
                inputs,
                ..TrainOptions::default()
            };
            let f = train(&train_d, &opts, "", vec![], &|_| {}).unwrap();
            assert_eq!(f.input_names, INPUT_NAMES[..inputs.dim()]);
            assert_eq!(f.outputs[0].inducing[0].len(), inputs.dim());
            assert_eq!(f.coverage.as_ref().unwrap().centres[0].len(), inputs.dim());
            let model = GpModel::from_file(f, "t").unwrap();
            assert_eq!(model.inputs(), inputs);
            let se: f64 = test_d
                .x
                .iter()
                .zip(&test_d.y)
                .map(|(x, y)| {
                    let p = model.predict(x);
                    (0..3).map(|j| (y[j] - p.mean_m[j]).powi(2)).sum::<f64>()
                })
                .sum();
            (se / test_d.x.len() as f64).sqrt()
        };
        let (paper, motion) = (rmse(InputKind::Paper), rmse(InputKind::Motion));
        // The direction term alone is sqrt(0.03² + 0.02²) = 0.036 m.
        assert!(paper > 0.03, "paper inputs: {paper}");
        assert!(motion < 0.3 * paper, "motion {motion} vs paper {paper}");
    }
}
