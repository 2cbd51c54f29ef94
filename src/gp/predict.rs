//! The loaded model ([`GpModel`]): built from a parsed file ([`GpModel::from_file`]:
//! every field checked, the factors computed, the three outputs on three threads), it
//! predicts the residual's mean and latent variance and the coverage distance
//! ([`GpModel::predict`]); the textbook per-sample triangular solve is kept as
//! [`GpModel::predict_naive`] for the tests and the benchmark. [`Gate`] turns a
//! [`Prediction`] into the applied fraction `λ = κ·λ_σ·λ_cov` and the correction (`gp`
//! module docs). Pure: no clock, no files.

use crate::estimator::fused::Solver;
use crate::estimator::motion::{LEGACY_RATE_TIME_CONSTANT_S, MAX_RATE_TIME_CONSTANT_S};
use crate::estimator::pipeline::{Correction, ModelError, PlaneModelError};
use crate::gp::factors::OutputModel;
use crate::gp::model::{
    Check, GpError, InputKind, ModelFile, OutputFile, EARTH_GRAVITY_MPS2, FORMAT, GRAVITY_REL_TOL,
    INPUT_DIM, MIN_VERSION, OUTPUT_DIM, VERSION,
};
pub use crate::gp::simd::PredictPath;
use crate::gp::simd::{dot, AlignedF64};
use nalgebra::{DVector, Matrix3, Vector3};

/// A loaded, validated model with its factorisations.
#[derive(Debug, Clone)]
pub struct GpModel {
    /// The inputs the model takes (the others are zeroed by the normalisation).
    inputs: InputKind,
    input_mean: [f64; INPUT_DIM],
    input_inv_scale: [f64; INPUT_DIM],
    outputs: Vec<OutputModel>,
    coverage: Option<(Vec<f64>, Vec<f64>)>,
    /// Gravity the model was trained at (m/s²).
    gravity_mps2: f64,
    /// Time constant of the rates the model takes (s; `estimator::motion`).
    rate_time_constant_s: f64,
    /// Calibrated shrinkage `κ` (1 for an uncalibrated version-1 model): that of the
    /// best-covered region.
    shrinkage: f64,
    /// Upper edges of the coverage regions (ascending; empty: one region).
    region_edges: Vec<f64>,
    /// Shrinkage per coverage region (`region_edges.len() + 1` entries).
    region_kappa: Vec<f64>,
    /// Scale of the correction's added covariance (1 when not calibrated).
    cov_scale: f64,
    /// The learnt catenary model-error term, if the model has one.
    model_error: Option<PlaneModelError>,
    /// The correction's learnt residual error, if the model has one.
    gp_error: Option<CorrectionError>,
    /// The code [`GpModel::predict`] runs ([`PredictPath::Native`] unless set otherwise).
    path: PredictPath,
    /// The file it came from (metadata kept for status reports).
    pub file: ModelFile,
}

/// What a calibrated correction leaves unexplained, learnt on the held-out flights: a
/// std per axis of the tether's plane by tether length, and a share of the applied
/// correction itself. The second is the correction's own error: on a flight the model
/// has not seen, a large correction is wrong by a part of its size (a held-out flight
/// whose residual has another sign or shape), which neither the GP's latent variance nor
/// a term by tether length knows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectionError {
    /// Per axis of the tether's plane, by tether length.
    pub residual: PlaneModelError,
    /// Std of the applied correction's error as a share of it (≥ 0).
    pub share_of_correction: f64,
}

impl CorrectionError {
    /// The covariance (m², base frame) of the applied correction's own error,
    /// `(share·δ)(share·δ)ᵀ` for an applied correction `delta_m` (the plane term is
    /// `residual.covariance_m2`).
    pub fn of_correction_m2(&self, delta_m: &Vector3<f64>) -> Matrix3<f64> {
        let d = delta_m * self.share_of_correction;
        d * d.transpose()
    }
}

/// One prediction in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// Predicted residual `gt − catenary` (m, base frame), before clamping.
    pub mean_m: Vector3<f64>,
    /// Latent predictive variance per axis (m²).
    pub var_m2: Vector3<f64>,
    /// Coverage distance `ρ` (≤ 1 inside the training cloud; 0 without a coverage map).
    pub coverage: f64,
}

/// Largest `max_abs_residual_m` any model may state (m): a catenary wrong by more than this
/// is not one a correction can fix.
pub const MAX_RESIDUAL_BOUND_M: f64 = 10.0;

/// Checks an output's stored residual bound against the training data's summary in the
/// file: at most [`MAX_RESIDUAL_BOUND_M`], and (when the file says how many training
/// samples `n` there were) at most `|output_mean| + output_scale·√(n − 1)`, the largest
/// distance from its mean any of `n` values with that mean and (population) std-dev can
/// have (Samuelson's inequality). A bound beyond it did not come from that data.
fn check_residual_bound(o: &OutputFile, n: usize, at: &str, c: &Check) -> Result<(), GpError> {
    let Some(r) = o.max_abs_residual_m else {
        return Ok(());
    };
    let field = format!("{at}.max_abs_residual_m");
    if !(r.is_finite() && r > 0.0 && r <= MAX_RESIDUAL_BOUND_M) {
        return Err(c.invalid(
            field,
            format!("must be > 0 and <= {MAX_RESIDUAL_BOUND_M} m, got {r}"),
        ));
    }
    if n > 0 && o.output_mean.is_finite() && o.output_scale.is_finite() {
        let most = o.output_mean.abs() + o.output_scale * ((n - 1) as f64).sqrt();
        // 1e-6: the trainer floors the bound there; 1e-9 relative: rounding.
        if r > most * (1.0 + 1e-9) + 1e-6 {
            return Err(c.invalid(
                field,
                format!(
                    "{r} m cannot come from {n} training samples of mean {} m and std-dev {} m (at most {most:.6} m)",
                    o.output_mean, o.output_scale
                ),
            ));
        }
    }
    Ok(())
}

impl GpModel {
    /// Parses and validates a model from JSON text; `name` is used in messages.
    pub fn from_json(text: &str, name: &str) -> Result<GpModel, GpError> {
        Self::from_file(ModelFile::from_json(text, name)?, name)
    }

    /// Validates a parsed model file and computes the prediction factors.
    pub fn from_file(file: ModelFile, name: &str) -> Result<GpModel, GpError> {
        let c = Check { name };
        if file.format != FORMAT {
            return Err(c.invalid("format", format!("must be \"{FORMAT}\"")));
        }
        if !(MIN_VERSION..=VERSION).contains(&file.version) {
            return Err(GpError::Version {
                name: name.to_string(),
                found: file.version,
                supported: VERSION,
            });
        }
        let inputs = file.input_kind().ok_or(GpError::InputDim {
            name: name.to_string(),
            found: file.input_names.len(),
        })?;
        let dim = inputs.dim();
        for (field, len) in [
            ("input_mean", file.input_mean.len()),
            ("input_scale", file.input_scale.len()),
        ] {
            if len != dim {
                return Err(c.invalid(field, format!("has {len} entries for {dim} input_names")));
            }
        }
        for (i, (got, want)) in file.input_names.iter().zip(inputs.names()).enumerate() {
            if got != want {
                return Err(c.invalid(
                    format!("input_names[{i}]"),
                    format!("is \"{got}\", expected \"{want}\""),
                ));
            }
        }
        // Inputs the model does not take are zeroed by the normalisation (mean 0, inverse
        // scale 0), whatever the pipeline feeds there (`INPUT_DIM`).
        let mut input_mean = [0.0; INPUT_DIM];
        let mut input_inv_scale = [0.0; INPUT_DIM];
        for d in 0..dim {
            input_mean[d] = c.finite(&format!("input_mean[{d}]"), file.input_mean[d])?;
            input_inv_scale[d] =
                1.0 / c.positive(&format!("input_scale[{d}]"), file.input_scale[d])?;
        }
        if file.outputs.len() != OUTPUT_DIM {
            return Err(c.invalid(
                "outputs",
                format!("has {} outputs, expected {OUTPUT_DIM}", file.outputs.len()),
            ));
        }
        for (j, o) in file.outputs.iter().enumerate() {
            check_residual_bound(o, file.training.samples, &format!("outputs[{j}]"), &c)?;
        }
        // The three factorisations are independent: one thread each.
        let outputs = std::thread::scope(|scope| {
            let handles: Vec<_> = file
                .outputs
                .iter()
                .enumerate()
                .map(|(j, o)| {
                    let c = &c;
                    scope.spawn(move || OutputModel::new(o, dim, &format!("outputs[{j}]"), c))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("factorisation thread panicked"))
                .collect::<Result<Vec<_>, _>>()
        })?;
        let coverage = match &file.coverage {
            None => None,
            Some(cov) => {
                let centres = c.rows_padded("coverage.centres", &cov.centres, dim, INPUT_DIM)?;
                if cov.radii.len() != cov.centres.len() || cov.radii.is_empty() {
                    return Err(c.invalid(
                        "coverage.radii",
                        format!(
                            "has {} entries for {} centres (need ≥ 1, one per centre)",
                            cov.radii.len(),
                            cov.centres.len()
                        ),
                    ));
                }
                let mut inv_r = Vec::with_capacity(cov.radii.len());
                for (i, r) in cov.radii.iter().enumerate() {
                    inv_r.push(1.0 / c.positive(&format!("coverage.radii[{i}]"), *r)?);
                }
                Some((centres, inv_r))
            }
        };
        let gravity_mps2 = match (file.gravity_mps2, file.version) {
            (Some(g), _) => c.positive("gravity_mps2", g)?,
            (None, 1) => EARTH_GRAVITY_MPS2,
            (None, _) => {
                return Err(c.invalid("gravity_mps2", "missing (required from version 2 on)"))
            }
        };
        // The rates' time constant a motion model learnt with; files before version 7
        // made them with 0.5 s.
        let rate_time_constant_s = match file.motion_rate_time_constant_s {
            Some(t) => {
                let t = c.positive("motion_rate_time_constant_s", t)?;
                if t > MAX_RATE_TIME_CONSTANT_S {
                    return Err(c.invalid(
                        "motion_rate_time_constant_s",
                        format!("must be at most {MAX_RATE_TIME_CONSTANT_S} s, got {t}"),
                    ));
                }
                t
            }
            None => LEGACY_RATE_TIME_CONSTANT_S,
        };
        let unit = |field: String, k: f64| -> Result<f64, GpError> {
            let k = c.finite(&field, k)?;
            if !(0.0..=1.0).contains(&k) {
                return Err(c.invalid(field, format!("must be within [0, 1], got {k}")));
            }
            Ok(k)
        };
        let mut region_edges = Vec::new();
        let mut region_kappa = Vec::new();
        let mut cov_scale = 1.0;
        let mut model_error = None;
        let mut gp_error = None;
        let shrinkage = match (&file.calibration, file.version) {
            (Some(cal), _) => {
                let k = unit("calibration.shrinkage".into(), cal.shrinkage)?;
                c.positive("calibration.gate.s_min_m", cal.gate.s_min_m)?;
                c.positive("calibration.gate.s_max_m", cal.gate.s_max_m)?;
                c.positive("calibration.gate.coverage_margin", cal.gate.coverage_margin)?;
                for (i, e) in cal.coverage_edges.iter().enumerate() {
                    let e = c.positive(&format!("calibration.coverage_edges[{i}]"), *e)?;
                    if region_edges.last().is_some_and(|p| *p >= e) {
                        return Err(c.invalid(
                            format!("calibration.coverage_edges[{i}]"),
                            "must be larger than the edge before it",
                        ));
                    }
                    region_edges.push(e);
                }
                if cal.region_shrinkage.is_empty() {
                    region_edges.clear();
                    region_kappa.push(k);
                } else {
                    if cal.region_shrinkage.len() != region_edges.len() + 1 {
                        return Err(c.invalid(
                            "calibration.region_shrinkage",
                            format!(
                                "has {} entries for {} coverage edges (need one more)",
                                cal.region_shrinkage.len(),
                                region_edges.len()
                            ),
                        ));
                    }
                    for (i, k) in cal.region_shrinkage.iter().enumerate() {
                        region_kappa.push(unit(format!("calibration.region_shrinkage[{i}]"), *k)?);
                    }
                }
                if let Some(g) = cal.covariance_scale {
                    cov_scale = c.positive("calibration.covariance_scale", g)?;
                }
                let length_error = |field: &str, floor_m: f64, per_length: f64| {
                    let floor_m = c.finite(&format!("{field}.floor_m"), floor_m)?;
                    let per_length = c.finite(&format!("{field}.per_length"), per_length)?;
                    if floor_m < 0.0 || per_length < 0.0 || floor_m + per_length <= 0.0 {
                        return Err(c.invalid(
                            field.to_string(),
                            "floor_m and per_length must be ≥ 0, not both 0",
                        ));
                    }
                    Ok(ModelError {
                        floor_m,
                        per_length,
                    })
                };
                // A term per axis of the tether's plane, or one for all (no `plane`).
                let plane_error = |field: &str, m: &crate::gp::model::ModelErrorFile| {
                    let iso = length_error(field, m.floor_m, m.per_length)?;
                    Ok::<_, GpError>(match &m.plane {
                        None => PlaneModelError::isotropic(iso),
                        Some(p) => {
                            let axis = |name: &str, a: &crate::gp::model::LengthErrorFile| {
                                length_error(
                                    &format!("{field}.plane.{name}"),
                                    a.floor_m,
                                    a.per_length,
                                )
                            };
                            PlaneModelError {
                                lateral: axis("lateral", &p.lateral)?,
                                radial: axis("radial", &p.radial)?,
                                vertical: axis("vertical", &p.vertical)?,
                            }
                        }
                    })
                };
                if let Some(m) = &cal.model_error {
                    model_error = Some(plane_error("calibration.model_error", m)?);
                }
                if let Some(m) = &cal.gp_error {
                    let share = match cal.gp_error_share_of_correction {
                        None => 0.0,
                        Some(a) => {
                            let a = c.finite("calibration.gp_error_share_of_correction", a)?;
                            if !(0.0..=10.0).contains(&a) {
                                return Err(c.invalid(
                                    "calibration.gp_error_share_of_correction",
                                    format!("must be within [0, 10], got {a}"),
                                ));
                            }
                            a
                        }
                    };
                    gp_error = Some(CorrectionError {
                        residual: plane_error("calibration.gp_error", m)?,
                        share_of_correction: share,
                    });
                }
                k
            }
            (None, 1) => {
                region_kappa.push(1.0);
                1.0
            }
            (None, _) => {
                return Err(c.invalid("calibration", "missing (required from version 2 on)"))
            }
        };
        Ok(GpModel {
            inputs,
            input_mean,
            input_inv_scale,
            outputs,
            coverage,
            gravity_mps2,
            rate_time_constant_s,
            shrinkage,
            region_edges,
            region_kappa,
            cov_scale,
            model_error,
            gp_error,
            path: PredictPath::Native,
            file,
        })
    }

    /// The calibrated shrinkage at coverage distance `ρ`: that of the coverage region `ρ`
    /// falls in (`gp` module docs, "Calibration").
    pub fn shrinkage_at(&self, rho: f64) -> f64 {
        let r = self.region_edges.iter().take_while(|e| rho > **e).count();
        self.region_kappa.get(r).copied().unwrap_or(0.0)
    }

    /// Scale of the correction's added covariance (calibrated; 1 without calibration).
    pub fn covariance_scale(&self) -> f64 {
        self.cov_scale
    }

    /// The catenary model-error term learnt in training, if the model has one.
    pub fn model_error(&self) -> Option<PlaneModelError> {
        self.model_error
    }

    /// The correction's residual error learnt on the held-out flights, if the model has
    /// one (it replaces the GP noise in the added covariance).
    pub fn gp_error(&self) -> Option<CorrectionError> {
        self.gp_error
    }

    /// The inputs the model takes.
    pub fn inputs(&self) -> InputKind {
        self.inputs
    }

    /// Time constant of the tether's rates the model was trained on (s): the pipeline
    /// makes its rates with it (`estimator::motion`).
    pub fn rate_time_constant_s(&self) -> f64 {
        self.rate_time_constant_s
    }

    /// Refuses the model when it takes other inputs than `requested` (`[gp] inputs`).
    pub fn check_inputs(&self, requested: InputKind, name: &str) -> Result<(), GpError> {
        if self.inputs == requested {
            Ok(())
        } else {
            Err(GpError::InputKind {
                name: name.to_string(),
                found: self.inputs,
                requested,
            })
        }
    }

    /// Gravity the model was trained at (m/s²; Earth's for a version-1 file).
    pub fn gravity_mps2(&self) -> f64 {
        self.gravity_mps2
    }

    /// Refuses the model for a run at another gravity ([`GRAVITY_REL_TOL`]).
    pub fn check_gravity(&self, run_mps2: f64, name: &str) -> Result<(), GpError> {
        if (self.gravity_mps2 - run_mps2).abs() <= GRAVITY_REL_TOL * run_mps2.abs() {
            Ok(())
        } else {
            Err(GpError::Gravity {
                name: name.to_string(),
                model_mps2: self.gravity_mps2,
                run_mps2,
            })
        }
    }

    /// The estimator whose residuals the model learnt (the closed form for a file before
    /// version 4, which has none recorded).
    pub fn base_estimator(&self) -> Solver {
        self.file.base_estimator.unwrap_or(Solver::ClosedForm)
    }

    /// Refuses the model for a run whose estimator is not the one it was trained on: its
    /// correction is of that estimate's error.
    pub fn check_base_estimator(&self, run: Solver, name: &str) -> Result<(), GpError> {
        let model = self.base_estimator();
        if model == run {
            Ok(())
        } else {
            Err(GpError::BaseEstimator {
                name: name.to_string(),
                model,
                run,
            })
        }
    }

    /// The calibrated shrinkage `κ` (`gp` module docs); 1 for an uncalibrated model.
    pub fn shrinkage(&self) -> f64 {
        self.shrinkage
    }

    /// The gate the model's calibration was computed with, if it has one.
    pub fn calibrated_gate(&self) -> Option<Gate> {
        self.file.calibration.as_ref().map(|c| Gate {
            s_min_m: c.gate.s_min_m,
            s_max_m: c.gate.s_max_m,
            coverage_margin: c.gate.coverage_margin,
            shrinkage: c.shrinkage,
        })
    }

    /// Number of inducing points of output `j`.
    pub fn inducing(&self, j: usize) -> usize {
        self.outputs[j].points.m
    }

    /// Observation-noise variance per axis (m²).
    pub fn noise_var_m2(&self) -> Vector3<f64> {
        Vector3::from_fn(|j, _| {
            let o = &self.outputs[j];
            o.noise_variance * o.output_scale * o.output_scale
        })
    }

    /// Largest |residual| per axis seen in training (m), `∞` where not stored.
    pub fn max_abs_residual_m(&self) -> Vector3<f64> {
        Vector3::from_fn(|j, _| self.outputs[j].max_abs_residual_m.unwrap_or(f64::INFINITY))
    }

    fn normalise(&self, x: &[f64; INPUT_DIM]) -> [f64; INPUT_DIM] {
        std::array::from_fn(|d| (x[d] - self.input_mean[d]) * self.input_inv_scale[d])
    }

    /// Coverage distance `ρ` of a normalised input (`gp` module docs); 0 without a map.
    fn coverage_of(&self, xn: &[f64; INPUT_DIM]) -> f64 {
        let Some((centres, inv_r)) = &self.coverage else {
            return 0.0;
        };
        let mut best = f64::INFINITY;
        for (cj, ir) in centres.chunks_exact(INPUT_DIM).zip(inv_r) {
            let mut d2 = 0.0;
            for d in 0..INPUT_DIM {
                let t = xn[d] - cj[d];
                d2 += t * t;
            }
            best = best.min(d2 * ir * ir);
        }
        best.sqrt()
    }

    /// Predictive mean and latent variance (m, m²) with the precomputed factors, on the
    /// model's [`PredictPath`].
    pub fn predict(&self, x: &[f64; INPUT_DIM]) -> Prediction {
        let path = self.path;
        self.predict_on(x, |o, xn, k| o.predict(xn, k, path))
    }

    /// Chooses the code [`GpModel::predict`] and [`GpModel::predict_mean`] run:
    /// [`PredictPath::Portable`] makes an x86_64 machine run what an ARM companion computer runs.
    pub fn set_path(&mut self, path: PredictPath) {
        self.path = path;
    }

    /// The code [`GpModel::predict`] runs.
    pub fn path(&self) -> PredictPath {
        self.path
    }

    /// The prediction with `output` computing one output's normalised mean and latent
    /// variance (`k` is scratch space), de-normalised per axis.
    fn predict_on(
        &self,
        x: &[f64; INPUT_DIM],
        output: impl Fn(&OutputModel, &[f64; INPUT_DIM], &mut AlignedF64) -> (f64, f64),
    ) -> Prediction {
        let xn = self.normalise(x);
        let mut mean_m = Vector3::zeros();
        let mut var_m2 = Vector3::zeros();
        let mut k = AlignedF64::default();
        for (j, o) in self.outputs.iter().enumerate() {
            let (mu, var) = output(o, &xn, &mut k);
            mean_m[j] = o.output_mean + o.output_scale * mu;
            var_m2[j] = o.output_scale * o.output_scale * var;
        }
        Prediction {
            mean_m,
            var_m2,
            coverage: self.coverage_of(&xn),
        }
    }

    /// [`GpModel::predict`] on the portable path (no intrinsics; lane loops the compiler
    /// vectorises for SSE2 or NEON): the code a CPU without AVX2/FMA runs, such as an ARM
    /// companion computer (`tetherloc bench gp` times it).
    pub fn predict_portable(&self, x: &[f64; INPUT_DIM]) -> Prediction {
        self.predict_on(x, |o, xn, k| o.predict(xn, k, PredictPath::Portable))
    }

    /// The portable path as it was before it was vectorised (scalar `exp` and add
    /// chains): `tetherloc bench gp`'s baseline for [`GpModel::predict_portable`].
    pub fn predict_portable_scalar(&self, x: &[f64; INPUT_DIM]) -> Prediction {
        self.predict_on(x, OutputModel::predict_scalar)
    }

    /// The portable path's previous version (the kernel vector four inducing points at a
    /// time instead of eight; the same values): `tetherloc bench gp`'s baseline for
    /// [`GpModel::predict_portable`].
    pub fn predict_portable_by4(&self, x: &[f64; INPUT_DIM]) -> Prediction {
        self.predict_on(x, OutputModel::predict_portable_by4)
    }

    /// Predictive mean only (m) on the model's [`PredictPath`]: the kernel vectors and one dot
    /// product per axis, no variance (the benchmark uses it to split the cost).
    pub fn predict_mean(&self, x: &[f64; INPUT_DIM]) -> Vector3<f64> {
        let xn = self.normalise(x);
        let mut k = AlignedF64::default();
        Vector3::from_fn(|j, _| {
            let o = &self.outputs[j];
            o.kernel_vector(&xn, &mut k, self.path);
            o.output_mean + o.output_scale * (o.mean_constant + dot(&k, &o.alpha))
        })
    }

    /// The same prediction the textbook way (per-sample triangular solves, DESIGN.md's
    /// whitened formula); for tests and the benchmark baseline.
    pub fn predict_naive(&self, x: &[f64; INPUT_DIM]) -> Prediction {
        let xn = self.normalise(x);
        let mut mean_m = Vector3::zeros();
        let mut var_m2 = Vector3::zeros();
        for (j, o) in self.outputs.iter().enumerate() {
            let p = &o.points;
            let k = DVector::from_fn(p.m, |i, _| {
                let z = &p.z_scaled[i * INPUT_DIM..(i + 1) * INPUT_DIM];
                let u: f64 = (0..INPUT_DIM)
                    .map(|d| (z[d] - xn[d] * p.inv_ls[d]).powi(2))
                    .sum();
                p.variance * p.kind.f(u)
            });
            let a = o
                .chol_kuu
                .solve_lower_triangular(&k)
                .expect("factor checked at load");
            let mu = o.mean_constant + a.dot(&o.q_mean);
            let sa = o.q_chol.tr_mul(&a);
            let var = o.prior_var - a.dot(&a) + sa.dot(&sa);
            mean_m[j] = o.output_mean + o.output_scale * mu;
            var_m2[j] = o.output_scale * o.output_scale * var.max(0.0);
        }
        Prediction {
            mean_m,
            var_m2,
            coverage: self.coverage_of(&xn),
        }
    }
}

/// The paper's variance gate (eq. in section III-C).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate {
    /// Below this `σ_GP` the correction is fully applied (m).
    pub s_min_m: f64,
    /// Above this `σ_GP` the correction is withheld (m).
    pub s_max_m: f64,
    /// Width of the coverage ramp: `λ_cov` falls from 1 at `ρ = 1` to 0 at `ρ = 1 + margin`.
    pub coverage_margin: f64,
    /// Shrinkage `κ ∈ [0, 1]` multiplying `λ_σ·λ_cov`: the model's leave-one-flight-out
    /// calibration ([`GpModel::shrinkage`]), never set from the configuration.
    pub shrinkage: f64,
}

impl Default for Gate {
    fn default() -> Self {
        Self {
            s_min_m: 0.015,
            s_max_m: 0.065,
            coverage_margin: 0.5,
            shrinkage: 1.0,
        }
    }
}

impl Gate {
    /// `λ_σ = 1 − (clamp(σ, s_min, s_max) − s_min)/(s_max − s_min)`.
    pub fn lambda_sigma(&self, sigma_m: f64) -> f64 {
        if !sigma_m.is_finite() {
            return 0.0;
        }
        1.0 - (sigma_m.clamp(self.s_min_m, self.s_max_m) - self.s_min_m)
            / (self.s_max_m - self.s_min_m)
    }

    /// `λ_cov` for a coverage distance `ρ`.
    pub fn lambda_coverage(&self, rho: f64) -> f64 {
        if !rho.is_finite() {
            return 0.0;
        }
        (1.0 - (rho - 1.0) / self.coverage_margin).clamp(0.0, 1.0)
    }

    /// Whether two gates have the same thresholds (the shrinkage aside).
    pub fn same_thresholds(&self, other: &Gate) -> bool {
        self.s_min_m == other.s_min_m
            && self.s_max_m == other.s_max_m
            && self.coverage_margin == other.coverage_margin
    }

    /// `λ = κ·λ_σ·λ_cov` of a prediction.
    pub fn lambda(&self, p: &Prediction) -> f64 {
        let sigma = p.var_m2.sum().sqrt();
        self.shrinkage * self.lambda_sigma(sigma) * self.lambda_coverage(p.coverage)
    }

    /// The correction for one prediction: `λ = κ·λ_σ·λ_cov`, `delta = λ·μ_clamped`,
    /// added covariance `diag(v + n) + (1 − λ)² μ μᵀ` (`gp` module docs); `noise_var_m2` (`n`)
    /// is the GP's observation-noise variance per axis beyond the sensor noise.
    pub fn apply(
        &self,
        p: &Prediction,
        max_abs_m: &Vector3<f64>,
        noise_var_m2: &Vector3<f64>,
    ) -> Correction {
        self.apply_scaled(p, max_abs_m, &Matrix3::from_diagonal(noise_var_m2), 1.0)
    }

    /// [`Gate::apply`] with a full matrix for `n` (a learnt [`CorrectionError`]'s plane
    /// term) and the added covariance multiplied by `cov_scale` (the model's calibrated
    /// [`GpModel::covariance_scale`]).
    pub fn apply_scaled(
        &self,
        p: &Prediction,
        max_abs_m: &Vector3<f64>,
        noise_m2: &Matrix3<f64>,
        cov_scale: f64,
    ) -> Correction {
        let lambda = self.lambda(p);
        let mu = Vector3::from_fn(|j, _| p.mean_m[j].clamp(-max_abs_m[j], max_abs_m[j]));
        let w = 1.0 - lambda;
        Correction {
            delta_m: mu * lambda,
            added_cov_m2: (Matrix3::from_diagonal(&p.var_m2)
                + noise_m2
                + mu * mu.transpose() * (w * w))
                * cov_scale,
            lambda,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::model::{synthetic_model, synthetic_model_with, KernelKind};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn a_residual_bound_the_training_data_cannot_have_is_refused() {
        // Issue 14: a model with max_abs_residual_m = 1e6 was accepted (RMSE 18.9 km).
        let mut f = synthetic_model(4, 3, KernelKind::Se);
        f.training.samples = 100;
        for o in &mut f.outputs {
            (o.output_mean, o.output_scale, o.max_abs_residual_m) = (0.01, 0.02, Some(0.2));
        }
        // √99·0.02 + 0.01 ≈ 0.209 m: 0.2 m is possible.
        GpModel::from_file(f.clone(), "m.json").unwrap();
        for (bad, what) in [
            (0.25, "cannot come from 100 training samples"),
            (1e6, "<= 10"),
        ] {
            let mut g = f.clone();
            g.outputs[1].max_abs_residual_m = Some(bad);
            let e = GpModel::from_file(g, "m.json").unwrap_err().to_string();
            assert!(
                e.contains("outputs[1].max_abs_residual_m") && e.contains(what),
                "{e}"
            );
        }
        // Without a sample count, the absolute cap alone.
        let mut g = f.clone();
        g.training.samples = 0;
        g.outputs[0].max_abs_residual_m = Some(5.0);
        GpModel::from_file(g.clone(), "m.json").unwrap();
        g.outputs[0].max_abs_residual_m = Some(f64::INFINITY);
        assert!(GpModel::from_file(g, "m.json").is_err());
    }

    fn random_model(m: usize, seed: u64, kind: KernelKind) -> ModelFile {
        synthetic_model(m, seed, kind)
    }

    #[test]
    fn a_model_applies_to_the_estimator_it_was_trained_on_only() {
        let f = random_model(3, 4, KernelKind::Se);
        let json = serde_json::to_string(&f).unwrap();
        assert!(json.contains(r#""base_estimator":"fused""#), "{json}");
        let m = GpModel::from_json(&json, "m.json").unwrap();
        assert_eq!(m.base_estimator(), Solver::Fused);
        assert!(m.check_base_estimator(Solver::Fused, "m.json").is_ok());
        let e = m
            .check_base_estimator(Solver::ClosedForm, "m.json")
            .unwrap_err();
        assert!(matches!(
            e,
            GpError::BaseEstimator {
                model: Solver::Fused,
                run: Solver::ClosedForm,
                ..
            }
        ));
        let e = e.to_string();
        assert!(
            e.starts_with("m.json: model trained on the residuals of the fused estimate, this run's estimator is closed_form")
                && e.contains("solver = \"fused\"")
                && e.contains("--solver closed_form"),
            "{e}"
        );
        // A file without the field (written before version 4) learnt the closed form's.
        let old = json.replace(r#""base_estimator":"fused","#, "");
        assert!(!old.contains("base_estimator"));
        let m = GpModel::from_json(&old, "old.json").unwrap();
        assert_eq!(m.base_estimator(), Solver::ClosedForm);
        assert!(m
            .check_base_estimator(Solver::ClosedForm, "old.json")
            .is_ok());
        assert!(m.check_base_estimator(Solver::Fused, "old.json").is_err());
        // An estimator this build does not know is a parse error naming the field.
        let bad = json.replace(
            r#""base_estimator":"fused""#,
            r#""base_estimator":"kalman""#,
        );
        let e = GpModel::from_json(&bad, "bad.json").unwrap_err();
        assert!(matches!(e, GpError::Parse { .. }), "{e}");
        assert!(e.to_string().contains("kalman"), "{e}");
    }

    #[test]
    fn fast_prediction_equals_naive() {
        // Sizes around the 4-lane packing and the 64-wide factorisation tiles.
        for m in [1, 2, 3, 4, 5, 17, 40, 63, 64, 65, 130] {
            for (kind, inputs) in [
                (KernelKind::Se, InputKind::Paper),
                (KernelKind::Matern52, InputKind::Paper),
                (KernelKind::Matern52, InputKind::Motion),
            ] {
                let file = synthetic_model_with(m, 1 + m as u64, kind, inputs);
                let model = GpModel::from_file(file, "t").unwrap();
                assert_eq!(model.path(), PredictPath::Native);
                let mut forced = model.clone();
                forced.set_path(PredictPath::Portable);
                let mut rng = ChaCha8Rng::seed_from_u64(9);
                for _ in 0..50 {
                    // Inputs a paper model does not take get values too (it ignores them).
                    let x: [f64; INPUT_DIM] = std::array::from_fn(|d| {
                        let u = rng.random_range(-3.0..3.0);
                        let inv = model.input_inv_scale[d];
                        if inv == 0.0 {
                            u
                        } else {
                            model.input_mean[d] + u / inv
                        }
                    });
                    let a = model.predict(&x);
                    let b = model.predict_naive(&x);
                    for j in 0..3 {
                        assert!(
                            (a.mean_m[j] - b.mean_m[j]).abs() <= 1e-10 * (1.0 + b.mean_m[j].abs()),
                            "m = {m}, {kind:?}: mean {} vs {}",
                            a.mean_m[j],
                            b.mean_m[j]
                        );
                        assert!(
                            (a.var_m2[j] - b.var_m2[j]).abs() <= 1e-9 * b.var_m2[j].max(1e-8),
                            "m = {m}, {kind:?}: variance {} vs {}",
                            a.var_m2[j],
                            b.var_m2[j]
                        );
                    }
                    assert_eq!(a.coverage, b.coverage);
                    // Forcing the portable path runs exactly the portable code, and its
                    // previous version (four kernel lanes instead of eight) gave the same.
                    assert_eq!(forced.predict(&x), model.predict_portable(&x));
                    assert_eq!(forced.predict(&x), model.predict_portable_by4(&x));
                    let mean = forced.predict_mean(&x);
                    let fast_mean = model.predict_mean(&x);
                    assert!((mean - fast_mean).abs().max() <= 1e-12 * (1.0 + mean.abs().max()));
                    assert!((mean - a.mean_m).abs().max() <= 1e-12 * (1.0 + mean.abs().max()));
                    // The portable paths (no intrinsics) give the same prediction.
                    for p in [
                        model.predict_portable(&x),
                        model.predict_portable_scalar(&x),
                    ] {
                        for j in 0..3 {
                            let (mu, var) = (p.mean_m[j], p.var_m2[j]);
                            assert!((mu - a.mean_m[j]).abs() <= 1e-12 * (1.0 + mu.abs()));
                            assert!((var - a.var_m2[j]).abs() <= 1e-10 * var.max(1e-8));
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn far_from_data_reverts_to_prior() {
        let model = GpModel::from_file(random_model(20, 2, KernelKind::Se), "t").unwrap();
        let p = model.predict(&[1e3; INPUT_DIM]);
        for (j, o) in model.outputs.iter().enumerate() {
            let mean = o.output_mean + o.output_scale * o.mean_constant;
            assert!((p.mean_m[j] - mean).abs() < 1e-12);
            assert!((p.var_m2[j] - o.output_scale.powi(2) * o.points.variance).abs() < 1e-12);
        }
        assert!(p.coverage > 100.0);
    }

    #[test]
    fn gate_matches_the_paper_and_covariance_accounts_for_withheld_part() {
        let g = Gate::default();
        assert_eq!(g.lambda_sigma(0.01), 1.0);
        assert_eq!(g.lambda_sigma(0.1), 0.0);
        assert!((g.lambda_sigma(0.04) - 0.5).abs() < 1e-12);
        assert_eq!(g.lambda_sigma(f64::NAN), 0.0);
        assert_eq!(g.lambda_coverage(0.5), 1.0);
        assert!((g.lambda_coverage(1.25) - 0.5).abs() < 1e-12);
        assert_eq!(g.lambda_coverage(2.0), 0.0);
        // σ_GP = sqrt(3·(0.04²/3)) = 0.04 → λ = 0.5.
        let p = Prediction {
            mean_m: Vector3::new(0.1, -0.2, 0.05),
            var_m2: Vector3::repeat(0.04f64.powi(2) / 3.0),
            coverage: 0.0,
        };
        let noise = Vector3::new(1e-4, 2e-4, 3e-4);
        let c = g.apply(&p, &Vector3::new(1.0, 0.1, 1.0), &noise);
        assert!((c.lambda - 0.5).abs() < 1e-12);
        let mu = Vector3::new(0.1, -0.1, 0.05); // y clamped to ±0.1
        assert!((c.delta_m - mu * 0.5).norm() < 1e-15);
        let want = Matrix3::from_diagonal(&(p.var_m2 + noise)) + mu * mu.transpose() * 0.25;
        assert!((c.added_cov_m2 - want).norm() < 1e-15);
    }

    #[test]
    fn loading_names_what_is_wrong() {
        let good = random_model(5, 3, KernelKind::Matern52);
        let text = serde_json::to_string(&good).unwrap();
        assert!(GpModel::from_json(&text, "m.json").is_ok());

        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["version"] = 8.into();
        let e = GpModel::from_json(&v.to_string(), "m.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("version 8 is not supported") && e.contains("versions 1 to 7"),
            "{e}"
        );

        // The per-region calibration: read, used by region, and checked.
        let mut cal = good.clone();
        let c = cal.calibration.as_mut().unwrap();
        c.coverage_edges = vec![0.8, 1.2];
        c.region_shrinkage = vec![0.9, 0.4, 0.0];
        c.covariance_scale = Some(2.0);
        let m = GpModel::from_file(cal.clone(), "m.json").unwrap();
        assert_eq!(
            [0.1, 0.8, 0.81, 1.2, 5.0, f64::INFINITY].map(|r| m.shrinkage_at(r)),
            [0.9, 0.9, 0.4, 0.4, 0.0, 0.0]
        );
        assert_eq!(m.covariance_scale(), 2.0);
        let mut bad = cal.clone();
        bad.calibration.as_mut().unwrap().region_shrinkage.pop();
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("calibration.region_shrinkage") && e.contains("2 coverage edges"),
            "{e}"
        );
        let mut bad = cal.clone();
        bad.calibration.as_mut().unwrap().coverage_edges = vec![1.2, 0.8];
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(e.contains("calibration.coverage_edges[1]"), "{e}");
        let mut bad = cal.clone();
        bad.calibration.as_mut().unwrap().region_shrinkage[1] = 1.5;
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("calibration.region_shrinkage[1]") && e.contains("[0, 1]"),
            "{e}"
        );
        let mut bad = cal.clone();
        bad.calibration.as_mut().unwrap().model_error = Some(crate::gp::model::ModelErrorFile {
            floor_m: -0.01,
            per_length: 0.01,
            plane: None,
        });
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(e.contains("calibration.model_error"), "{e}");
        // Per axis of the tether's plane: each axis checked and named.
        let line = |floor_m, per_length| crate::gp::model::LengthErrorFile {
            floor_m,
            per_length,
        };
        let plane = |vertical| crate::gp::model::ModelErrorFile {
            floor_m: 0.005,
            per_length: 0.004,
            plane: Some(crate::gp::model::PlaneErrorFile {
                lateral: line(0.0, 0.007),
                radial: line(0.011, 0.001),
                vertical,
            }),
        };
        let mut bad = cal.clone();
        bad.calibration.as_mut().unwrap().model_error = Some(plane(line(f64::NAN, 0.0)));
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("calibration.model_error.plane.vertical.floor_m"),
            "{e}"
        );
        let mut ok = cal.clone();
        ok.calibration.as_mut().unwrap().model_error = Some(plane(line(0.008, 0.0)));
        let me = GpModel::from_file(ok, "m.json")
            .unwrap()
            .model_error()
            .unwrap();
        assert_eq!(me.radial.floor_m, 0.011);
        assert_eq!(me.vertical.floor_m, 0.008);
        assert!(!me.is_isotropic());
        // The correction's error: per axis and a share of the correction, both checked.
        let mut ok = cal.clone();
        let c = ok.calibration.as_mut().unwrap();
        c.gp_error = Some(plane(line(0.008, 0.0)));
        c.gp_error_share_of_correction = Some(0.4);
        let ce = GpModel::from_file(ok.clone(), "m.json")
            .unwrap()
            .gp_error()
            .unwrap();
        assert_eq!(
            (ce.residual.radial.floor_m, ce.share_of_correction),
            (0.011, 0.4)
        );
        let d = Vector3::new(0.1, 0.0, -0.05);
        assert!((ce.of_correction_m2(&d) - d * d.transpose() * 0.16).norm() < 1e-15);
        for (share, what) in [(f64::NAN, "finite"), (-0.1, "[0, 10]"), (11.0, "[0, 10]")] {
            let mut bad = ok.clone();
            bad.calibration
                .as_mut()
                .unwrap()
                .gp_error_share_of_correction = Some(share);
            let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
            assert!(
                e.contains("calibration.gp_error_share_of_correction") && e.contains(what),
                "{e}"
            );
        }
        let mut bad = ok.clone();
        bad.calibration.as_mut().unwrap().gp_error = Some(plane(line(0.0, -1.0)));
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(e.contains("calibration.gp_error.plane.vertical"), "{e}");
        // Without the share (version 5): 0.
        ok.calibration
            .as_mut()
            .unwrap()
            .gp_error_share_of_correction = None;
        let ce = GpModel::from_file(ok, "m.json")
            .unwrap()
            .gp_error()
            .unwrap();
        assert_eq!(ce.share_of_correction, 0.0);
        // A version-2 file (no regions): the one shrinkage everywhere.
        let m = GpModel::from_file(good.clone(), "m.json").unwrap();
        assert_eq!(m.shrinkage_at(0.2), 1.0);
        assert_eq!(m.shrinkage_at(3.0), 1.0);

        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["input_names"].as_array_mut().unwrap().pop();
        let e = GpModel::from_json(&v.to_string(), "m.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model has 6 inputs, tetherloc reads 7") && e.contains("or 11"),
            "{e}"
        );

        let mut bad = good.clone();
        bad.outputs[1].lengthscales[3] = f64::NAN;
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(e.contains("outputs[1].lengthscales[3]"), "{e}");

        let mut bad = good.clone();
        bad.outputs[2].inducing[4].push(0.0);
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("outputs[2].inducing[4]") && e.contains("expected 7"),
            "{e}"
        );

        let mut bad = good.clone();
        bad.outputs[0].inducing[1] = bad.outputs[0].inducing[0].clone();
        bad.outputs[0].jitter = 0.0;
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("not positive definite") && e.contains("K_uu"),
            "{e}"
        );

        let mut bad = good.clone();
        bad.outputs[0].q_chol[2][2] = -1.0;
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(e.contains("variational covariance"), "{e}");

        let e = GpModel::from_json("{\"format\":\"x\"}", "m.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a tetherloc GP model"), "{e}");
    }

    #[test]
    fn version_1_loads_as_earth_uncalibrated_and_version_2_needs_both() {
        let good = random_model(5, 3, KernelKind::Se);
        let mut v1 = good.clone();
        v1.version = 1;
        v1.gravity_mps2 = None;
        v1.calibration = None;
        let m = GpModel::from_file(v1, "old.json").unwrap();
        assert_eq!(m.gravity_mps2(), EARTH_GRAVITY_MPS2);
        assert_eq!(m.shrinkage(), 1.0);
        assert!(m.calibrated_gate().is_none());

        let mut bad = good.clone();
        bad.gravity_mps2 = None;
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(e.contains("gravity_mps2") && e.contains("version 2"), "{e}");
        let mut bad = good.clone();
        bad.calibration = None;
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("`calibration`") && e.contains("version 2"),
            "{e}"
        );
        let mut bad = good.clone();
        bad.calibration.as_mut().unwrap().shrinkage = 1.5;
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("calibration.shrinkage") && e.contains("[0, 1]"),
            "{e}"
        );
        let mut bad = good.clone();
        bad.gravity_mps2 = Some(-1.0);
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(e.contains("gravity_mps2") && e.contains("> 0"), "{e}");
        // A typo in the new fields is a parse error naming the field.
        let mut v = serde_json::to_value(&good).unwrap();
        v["gravity"] = 9.81.into();
        let e = GpModel::from_json(&v.to_string(), "m.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `gravity`"), "{e}");
    }

    /// A model of the motion inputs survives JSON; it predicts from the rates, a paper
    /// model does not look at them; a file of neither count, or other names, is refused.
    #[test]
    fn the_rates_time_constant_is_read_checked_and_old_files_keep_theirs() {
        use crate::estimator::motion::RATE_TIME_CONSTANT_S;
        let f = synthetic_model_with(30, 4, KernelKind::Matern52, InputKind::Motion);
        assert_eq!(f.motion_rate_time_constant_s, Some(RATE_TIME_CONSTANT_S));
        let m = GpModel::from_file(f.clone(), "m.json").unwrap();
        assert_eq!(m.rate_time_constant_s(), RATE_TIME_CONSTANT_S);
        // A motion file before version 7 made its rates with 0.5 s.
        let mut old = f.clone();
        (old.version, old.motion_rate_time_constant_s) = (6, None);
        let m = GpModel::from_file(old, "old.json").unwrap();
        assert_eq!(m.rate_time_constant_s(), LEGACY_RATE_TIME_CONSTANT_S);
        for bad in [0.0, -2.0, f64::NAN, f64::INFINITY, 61.0] {
            let mut b = f.clone();
            b.motion_rate_time_constant_s = Some(bad);
            let e = GpModel::from_file(b, "m.json").unwrap_err().to_string();
            assert!(e.contains("motion_rate_time_constant_s"), "{bad}: {e}");
        }
    }

    #[test]
    fn input_kinds_round_trip_and_are_told_apart() {
        let f = synthetic_model_with(30, 4, KernelKind::Matern52, InputKind::Motion);
        let text = serde_json::to_string(&f).unwrap();
        assert!(
            text.contains("\"length_rate_m_s\""),
            "the file names its inputs"
        );
        let back = ModelFile::from_json(&text, "m.json").unwrap();
        assert_eq!(back.input_names, f.input_names);
        assert_eq!(back.input_kind(), Some(InputKind::Motion));
        assert!(back
            .outputs
            .iter()
            .all(|o| o.lengthscales.len() == 11 && o.inducing.iter().all(|z| z.len() == 11)));
        let motion = GpModel::from_json(&text, "m.json").unwrap();
        assert_eq!(motion.inputs(), InputKind::Motion);
        // The same predictions as the model never written (JSON keeps a float to 1 ulp).
        let direct = GpModel::from_file(f.clone(), "m.json").unwrap();
        let x = [0.5, -0.3, 2.8, 0.2, 0.9, 1.1, 4.5, -0.1, 0.01, -0.02, 0.05];
        let (a, b) = (motion.predict(&x), direct.predict(&x));
        assert!((a.mean_m - b.mean_m).norm() <= 1e-12 && (a.var_m2 - b.var_m2).norm() <= 1e-12);
        let paper =
            GpModel::from_file(synthetic_model(30, 4, KernelKind::Matern52), "p.json").unwrap();
        assert_eq!(paper.inputs(), InputKind::Paper);
        let mut x = [0.0, 0.0, 3.0, 0.0, 0.8, 1.0, 5.0, 0.0, 0.0, 0.0, 0.0];
        let (m0, p0) = (motion.predict(&x), paper.predict(&x));
        x[7] = 0.15; // the azimuth turning
        x[10] = -0.1; // reeling in
        let (m1, p1) = (motion.predict(&x), paper.predict(&x));
        assert!((m1.mean_m - m0.mean_m).norm() > 1e-6, "{m0:?} {m1:?}");
        assert_eq!(p1, p0, "a paper model ignores the rates");
        // The requested kind must match.
        assert!(motion.check_inputs(InputKind::Motion, "m.json").is_ok());
        let e = motion.check_inputs(InputKind::Paper, "m.json").unwrap_err();
        assert!(matches!(e, GpError::InputKind { .. }));
        let e = e.to_string();
        assert!(
            e.contains("m.json")
                && e.contains("takes the motion inputs (11 of them)")
                && e.contains("[gp] inputs asks for \"paper\"")
                && e.contains("--inputs paper"),
            "{e}"
        );
        let e = paper
            .check_inputs(InputKind::Motion, "p.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("paper inputs (7 of them)") && e.contains("\"motion\""),
            "{e}"
        );
        // Nine inputs: neither kind.
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["input_names"].as_array_mut().unwrap().truncate(9);
        let e = GpModel::from_json(&v.to_string(), "m.json").unwrap_err();
        assert!(matches!(e, GpError::InputDim { found: 9, .. }), "{e}");
        // Eleven names in another order, and a motion file with seven length-scales.
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["input_names"].as_array_mut().unwrap().swap(7, 8);
        let e = GpModel::from_json(&v.to_string(), "m.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("input_names[7]") && e.contains("alpha_o_rate_rad_s"),
            "{e}"
        );
        let mut bad = f.clone();
        bad.outputs[2].lengthscales.truncate(7);
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("outputs[2].lengthscales") && e.contains("expected 11"),
            "{e}"
        );
        let mut bad = f.clone();
        bad.input_scale.truncate(7);
        let e = GpModel::from_file(bad, "m.json").unwrap_err().to_string();
        assert!(
            e.contains("input_scale") && e.contains("7 entries for 11"),
            "{e}"
        );
    }

    /// A model file of the paper's seven inputs as written before the motion inputs
    /// existed (the committed GPy fixture is one; here the same layout from text) loads as
    /// a paper model, and its coverage centres keep seven entries.
    #[test]
    fn a_seven_input_file_loads_as_the_paper_inputs() {
        let f = synthetic_model(12, 8, KernelKind::Se);
        let text = serde_json::to_string(&f).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["input_names"].as_array().unwrap().len(), 7);
        assert_eq!(v["outputs"][0]["inducing"][0].as_array().unwrap().len(), 7);
        let m = GpModel::from_json(&text, "old.json").unwrap();
        assert_eq!(m.inputs(), InputKind::Paper);
        assert_eq!(m.file.input_names.len(), 7, "kept as read");
        let mut bad = f.clone();
        bad.coverage.as_mut().unwrap().centres[0].push(0.0);
        let e = GpModel::from_file(bad, "old.json").unwrap_err().to_string();
        assert!(
            e.contains("coverage.centres[0]") && e.contains("expected 7"),
            "{e}"
        );
    }
}
