//! Sparse-GP residual correction (paper section III-C), prediction side. Pure: no clock,
//! and no file I/O except [`load_model`], the one entry point that reads a model file.
//!
//! A model predicts the catenary's residual `gt − catenary` (base frame, m) from the
//! input `[x, y, z, alpha_o, beta_o, beta_d, L]` with three independent sparse
//! variational GPs (one per axis), each with its own ARD kernel (squared exponential or
//! Matérn 5/2), constant mean, inducing points and whitened variational distribution
//! `q(v) = N(m, S)`, `S = L_S L_Sᵀ`, `u = L v`, `L = chol(K_uu + jitter·I)` (GPyTorch's
//! convention). In normalised units (`x_n = (x − input_mean)/input_scale`,
//! `y = output_mean + output_scale·f`), for a test input with `k = k(Z, x_n)`:
//!
//! * mean `c + kᵀ L⁻ᵀ m`,
//! * latent variance `k(x, x) + predictive_jitter − kᵀ Q k` with `Q = L⁻ᵀ (I − S) L⁻¹`.
//!
//! `L⁻ᵀ m` and `Q` are computed once at load ([`GpModel::from_file`]), so a prediction is
//! one kernel vector and one packed quadratic form per axis ([`GpModel::predict`]); the
//! textbook per-sample triangular solve is kept as [`GpModel::predict_naive`] for tests
//! and the benchmark.
//!
//! ## Gate and honest covariance
//!
//! `σ_GP = sqrt(v_x + v_y + v_z)`: the 3-D latent predictive standard deviation in metres
//! (observation noise excluded), comparable with the 3-D error percentiles that define
//! the paper's `s_min`, `s_max`. The paper's gate `λ_σ = 1 − (clamp(σ_GP, s_min, s_max) −
//! s_min)/(s_max − s_min)` is multiplied by an input-space coverage gate `λ_cov`
//! (below) and the calibrated shrinkage `κ` (below): `λ = κ · λ_σ · λ_cov`. The applied
//! correction is `λ·μ`, with `μ` the predicted residual clamped per axis to the largest
//! residual seen in training.
//!
//! With the residual modelled as `e = f + ε + η` (`f` the GP latent, `η` the sensor-noise
//! part that the pipeline's `J Σ Jᵀ` describes, `ε` the rest of the scatter the GP calls
//! noise), the corrected error is `(x_cat + λμ) − gt = −(f − μ) − (1 − λ)μ − ε − η`, hence
//! the covariance that replaces the catenary's model-error term is
//! `diag(v + n) + (1 − λ)² μ μᵀ` with `n = max(σ_n² − (JΣJᵀ)_jj, 0)` per axis: the GP's own
//! latent variance, its noise beyond the sensor noise, and the systematic error the gate
//! withheld. When `λ = 0` the corrector declines and the catenary-only estimate (with its
//! model-error term) is used unchanged.
//!
//! ## Coverage (no harm out of the training regime)
//!
//! A GP with long fitted length-scales can extrapolate a confident, wrong residual far
//! from its data. The model file therefore carries a coverage map of the training
//! inputs: k-means centres `c_j` in normalised input space with radius `r_j` (the 90 %
//! quantile of the distances of the training inputs assigned to the centre, capped at
//! twice the median radius; see `gp_train::coverage_map`). The coverage distance
//! is `ρ = min_j ‖x_n − c_j‖ / r_j` (≤ 1 inside the training cloud), and `λ_cov` ramps
//! linearly from 1 at `ρ = 1` to 0 at `ρ = 1 + coverage_margin`.
//!
//! ## Calibration (leave-one-flight-out shrinkage)
//!
//! The residual also depends on what the inputs do not show (the motion, the tether's
//! history), so a flight the GP never saw can be covered in input space and still be
//! mispredicted. `tetherloc train` therefore holds out every training flight in turn:
//! with the final hyper-parameters and inducing inputs, the optimal `q(u)`, the coverage
//! map and the residual bound are rebuilt from the other flights (the statistics are
//! additive over flights, so this costs one pass over the data), and the held-out
//! flight is predicted and gated. Per flight, with `a = Σ λ eᵀμ` and `b = Σ λ²|μ|²` (e the
//! true residual), the squared error under a shrinkage `κ` is `Σ|e|² − 2κa + κ²b`: the
//! flight's best `κ` is `a/b` and it is harmed only beyond `2a/b`. The model's shrinkage
//! is the smallest best `κ` over the flights, capped at 1 (0 if any flight is
//! anti-correlated), stored in the file with the per-flight table, and multiplies the
//! gate: `λ = κ·λ_σ·λ_cov`. A model also records the gravity it was trained at; a run
//! at another gravity refuses it ([`GpModel::check_gravity`]).

// Index loops mirror the formulas (sums over d, j, k); iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

pub mod train;

use crate::config::ConfigError;
use crate::estimator::pipeline::{Correction, CorrectionInput, ResidualCorrector};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, MatrixView, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Number of GP inputs: `[x, y, z, alpha_o, beta_o, beta_d, L]`.
pub const INPUT_DIM: usize = 7;
/// Number of outputs (residual along base x, y, z).
pub const OUTPUT_DIM: usize = 3;
/// The `format` string of a model file.
pub const FORMAT: &str = "tetherloc-gp";
/// The model-file version this build writes. Version 2 added the training gravity and
/// the leave-one-flight-out calibration ([`CalibrationFile`]); version 1 files still load
/// (gravity taken as Earth's, no calibration: shrinkage 1).
pub const VERSION: u32 = 2;
/// The oldest model-file version this build reads.
pub const MIN_VERSION: u32 = 1;
/// Gravity a version-1 model was trained at (m/s²): `train` had no `--gravity` then.
pub const EARTH_GRAVITY_MPS2: f64 = 9.81;
/// Largest relative difference between the gravity a model was trained at and the
/// run-time gravity that still counts as "the same" (Earth's gravity varies by 0.5 %
/// between equator and poles; Mars and the Moon are 60–80 % off).
pub const GRAVITY_REL_TOL: f64 = 0.01;
/// Names of the inputs, in order (stored in the file and checked at load).
pub const INPUT_NAMES: [&str; INPUT_DIM] = [
    "x_m",
    "y_m",
    "z_m",
    "alpha_o_rad",
    "beta_o_rad",
    "beta_d_rad",
    "length_m",
];

/// Why a model could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum GpError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The model file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid JSON or does not match the documented layout.
    #[error("{name}: not a tetherloc GP model: {message}")]
    Parse {
        /// File name (or `<memory>`).
        name: String,
        /// What the parser said.
        message: String,
    },
    /// The file's version is not the one this build reads.
    #[error("{name}: model format version {found} is not supported (this build reads versions {MIN_VERSION} to {supported}); retrain with this tetherloc")]
    Version {
        /// File name.
        name: String,
        /// Version in the file.
        found: u32,
        /// Newest version this build reads.
        supported: u32,
    },
    /// The model was trained at another gravity than the one configured for this run:
    /// the residual it learned does not transfer (README, "No harm out of the training
    /// regime").
    #[error("{name}: model trained at gravity {model_mps2} m/s², this run is at {run_mps2} m/s² (more than {tol} % apart); retrain at this gravity (`tetherloc train --gravity {run_mps2}`)", tol = GRAVITY_REL_TOL * 100.0)]
    Gravity {
        /// File name.
        name: String,
        /// Gravity the model was trained at (m/s²).
        model_mps2: f64,
        /// Gravity of this run (m/s²).
        run_mps2: f64,
    },
    /// The model's input dimension does not match the pipeline's.
    #[error("{name}: model has {found} inputs, tetherloc needs {expected} ({names})", names = INPUT_NAMES.join(", "))]
    InputDim {
        /// File name.
        name: String,
        /// Input dimension in the file.
        found: usize,
        /// Required input dimension.
        expected: usize,
    },
    /// A field has the wrong size, a non-finite or out-of-range value.
    #[error("{name}: field `{field}`: {message}")]
    Invalid {
        /// File name.
        name: String,
        /// Dotted path of the field (`outputs[1].lengthscales[3]`).
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A matrix that must be positive definite is not.
    #[error("{name}: {what} is not positive definite")]
    NotPositiveDefinite {
        /// File name.
        name: String,
        /// Which matrix (`outputs[0]: K_uu + jitter I`).
        what: String,
    },
}

/// Kernel family of one output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KernelKind {
    /// ARD squared exponential `s² exp(−u/2)`, `u = Σ_d (Δ_d/ℓ_d)²`.
    Se,
    /// ARD Matérn 5/2 `s² (1 + r + r²/3) exp(−r)`, `r = sqrt(5u)`.
    Matern52,
}

impl KernelKind {
    /// `f(u)` with `k = s² f(u)`.
    #[inline(always)]
    pub fn f(self, u: f64) -> f64 {
        match self {
            KernelKind::Se => (-0.5 * u).exp(),
            KernelKind::Matern52 => {
                let r = (5.0 * u).sqrt();
                (1.0 + r + r * r / 3.0) * (-r).exp()
            }
        }
    }

    /// `f'(u)` (derivative with respect to the squared scaled distance; finite at 0).
    #[inline(always)]
    pub fn df(self, u: f64) -> f64 {
        match self {
            KernelKind::Se => -0.5 * (-0.5 * u).exp(),
            KernelKind::Matern52 => {
                let r = (5.0 * u).sqrt();
                -5.0 / 6.0 * (1.0 + r) * (-r).exp()
            }
        }
    }
}

/// One output's GP as stored in the model file (normalised units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputFile {
    /// Which residual axis (`"x"`, `"y"`, `"z"`).
    pub name: String,
    /// Output normalisation: residual (m) = `output_mean + output_scale · f`.
    pub output_mean: f64,
    /// See `output_mean` (m, > 0).
    pub output_scale: f64,
    /// Kernel family.
    pub kernel: KernelKind,
    /// Kernel signal variance `s²` (normalised units², > 0).
    pub variance: f64,
    /// ARD length-scales over the normalised inputs (7, > 0).
    pub lengthscales: Vec<f64>,
    /// Constant prior mean `c` (normalised units).
    pub mean_constant: f64,
    /// Gaussian observation-noise variance (normalised units², ≥ 0); not part of the
    /// latent variance the gate uses, kept for evaluation and the metadata.
    pub noise_variance: f64,
    /// Jitter added to the diagonal of `K_uu` before its Cholesky factor (≥ 0).
    pub jitter: f64,
    /// Jitter added to the prior variance `k(x, x)` at prediction (GPyTorch adds its
    /// jitter there too; GPy and our trainer use 0).
    pub predictive_jitter: f64,
    /// Inducing inputs `Z`, `m` rows of 7 normalised inputs.
    pub inducing: Vec<Vec<f64>>,
    /// Whitened variational mean `m` (length `m`).
    pub q_mean: Vec<f64>,
    /// Lower Cholesky factor `L_S` of the whitened variational covariance, row by row:
    /// row `i` holds its `i + 1` entries `L_S[i][0..=i]`; diagonal > 0.
    pub q_chol: Vec<Vec<f64>>,
    /// Largest |residual| along this axis in the training data (m); the predicted mean is
    /// clamped to ±this before it is applied (bounded correction). `None`: no clamp.
    pub max_abs_residual_m: Option<f64>,
}

/// Coverage map of the training inputs (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoverageFile {
    /// k-means centres in normalised input space (rows of 7).
    pub centres: Vec<Vec<f64>>,
    /// Radius of each centre's cluster (normalised units, > 0).
    pub radii: Vec<f64>,
}

/// The gate parameters a calibration was made with (`Gate` without the shrinkage).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateFile {
    /// `s_min` (m).
    pub s_min_m: f64,
    /// `s_max` (m).
    pub s_max_m: f64,
    /// Coverage ramp width.
    pub coverage_margin: f64,
}

/// One training flight as the leave-one-flight-out calibration saw it: predicted by a
/// model whose `q(u)` and coverage map were built without it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CvFlight {
    /// The log it came from (file name).
    pub source: String,
    /// Samples of the flight.
    pub samples: usize,
    /// Catenary-only 3-D RMSE (m).
    pub catenary_rmse_m: f64,
    /// Corrected 3-D RMSE with the calibrated shrinkage (m).
    pub gp_rmse_m: f64,
    /// The flight's own best shrinkage `Σ λe·μ / Σ λ²|μ|²` (uncapped; `null` when the
    /// gate withheld everything).
    pub best_shrinkage: Option<f64>,
    /// Mean gate `λ` with the calibrated shrinkage.
    pub lambda_mean: f64,
}

/// Leave-one-flight-out calibration of the correction (module docs, "Calibration").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// How it was computed (free text).
    pub method: String,
    /// The gate the calibration was computed with.
    pub gate: GateFile,
    /// The shrinkage `κ ∈ [0, 1]` that multiplies the gate: the smallest of the flights'
    /// best shrinkages, capped at 1.
    pub shrinkage: f64,
    /// Every training flight, held out in turn.
    pub flights: Vec<CvFlight>,
}

/// How the model was trained (metadata, not used for prediction).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingMeta {
    /// Hex FNV-1a 64 hash of the training inputs and targets (as f64 bit patterns).
    pub data_hash: String,
    /// Training samples used.
    pub samples: usize,
    /// Inducing points per output.
    pub inducing: usize,
    /// Adam steps (each a full pass over the hyper-parameter subsample).
    pub epochs: usize,
    /// Subsample size used for the hyper-parameter optimisation.
    pub batch: usize,
    /// RNG seed.
    pub seed: u64,
    /// Final collapsed ELBO on all training data, summed over the three outputs (nats,
    /// normalised units).
    pub final_elbo: f64,
    /// Training date as given by the caller (UTC, ISO 8601); never read inside pure code.
    pub date: String,
    /// Objective and optimiser, free text (`"collapsed Titsias bound, Adam"`, or the
    /// library that produced a fixture).
    pub objective: String,
    /// Training logs (file names).
    pub sources: Vec<String>,
}

/// The model file (JSON). Versioned: [`FORMAT`], [`VERSION`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`] for files this build writes.
    pub version: u32,
    /// Input names, must equal [`INPUT_NAMES`].
    pub input_names: Vec<String>,
    /// Input normalisation: `x_n = (x − input_mean) / input_scale` (7 each).
    pub input_mean: Vec<f64>,
    /// See `input_mean` (> 0).
    pub input_scale: Vec<f64>,
    /// The three outputs, x, y, z.
    pub outputs: Vec<OutputFile>,
    /// Coverage map; `None` disables the coverage gate (`λ_cov = 1`).
    pub coverage: Option<CoverageFile>,
    /// Gravity of the training flights (m/s²); required from version 2 on (version 1:
    /// absent, taken as [`EARTH_GRAVITY_MPS2`]). A run at another gravity refuses the
    /// model ([`GpError::Gravity`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gravity_mps2: Option<f64>,
    /// Leave-one-flight-out calibration; required from version 2 on (version 1: absent,
    /// shrinkage 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationFile>,
    /// Training metadata.
    pub training: TrainingMeta,
}

/// Just enough of a file to check the format and version before the full parse.
#[derive(Deserialize)]
struct Header {
    format: Option<String>,
    version: Option<u32>,
    input_names: Option<Vec<String>>,
}

/// One output, ready to predict.
#[derive(Debug, Clone)]
struct OutputModel {
    kind: KernelKind,
    variance: f64,
    /// `1/ℓ_d`.
    inv_ls: [f64; INPUT_DIM],
    /// `Z/ℓ`, row-major `m × 7` (the scalar kernel vector and the naive path).
    z_scaled: Vec<f64>,
    /// `Z/ℓ` column-major, `7 × m_pad` (`z_t[d·m_pad + i]`, zero past `m`): four inducing
    /// points per vector load in the SIMD kernel vector.
    z_t: AlignedF64,
    /// `L⁻ᵀ m`, zero-padded to `m_pad`, a multiple of 4.
    alpha: Vec<f64>,
    /// Inducing points.
    m: usize,
    /// Upper triangle of `Q`, diagonal halved, in 4 × 4 tiles (`pack_upper`), so that
    /// `kᵀQk = 2 Σ_{i ≤ j} q'_ij k_i k_j`.
    q_packed: AlignedF64,
    /// `k(x, x) + predictive_jitter`.
    prior_var: f64,
    mean_constant: f64,
    output_mean: f64,
    output_scale: f64,
    noise_variance: f64,
    max_abs_residual_m: Option<f64>,
    /// For the naive path: `L`, `m`, `L_S`.
    chol_kuu: DMatrix<f64>,
    q_mean: DVector<f64>,
    q_chol: DMatrix<f64>,
}

/// A loaded, validated model with its factorisations.
#[derive(Debug, Clone)]
pub struct GpModel {
    input_mean: [f64; INPUT_DIM],
    input_inv_scale: [f64; INPUT_DIM],
    outputs: Vec<OutputModel>,
    coverage: Option<(Vec<f64>, Vec<f64>)>,
    /// Gravity the model was trained at (m/s²).
    gravity_mps2: f64,
    /// Calibrated shrinkage `κ` (1 for an uncalibrated version-1 model).
    shrinkage: f64,
    /// The file it came from (metadata kept for status reports).
    pub file: ModelFile,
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

/// The GP input vector of a catenary estimate.
pub fn gp_input(input: &CorrectionInput) -> [f64; INPUT_DIM] {
    input_vector(&input.position_m, &input.measurement)
}

/// `[x, y, z, alpha_o, beta_o, beta_d, L]` from a catenary position and its measurement:
/// the one definition training and prediction share.
pub fn input_vector(
    p: &Vector3<f64>,
    m: &crate::estimator::catenary::TetherMeasurement,
) -> [f64; INPUT_DIM] {
    [
        p.x,
        p.y,
        p.z,
        m.alpha_o_rad,
        m.beta_o_rad,
        m.beta_d_rad,
        m.length_m,
    ]
}

/// Reads, validates and factorises a model file.
pub fn load_model(path: &Path) -> Result<GpModel, GpError> {
    let text = std::fs::read_to_string(path).map_err(|source| GpError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    GpModel::from_json(&text, &path.display().to_string())
}

struct Check<'a> {
    name: &'a str,
}

impl Check<'_> {
    fn invalid(&self, field: impl Into<String>, message: impl Into<String>) -> GpError {
        GpError::Invalid {
            name: self.name.to_string(),
            field: field.into(),
            message: message.into(),
        }
    }
    fn finite(&self, field: &str, x: f64) -> Result<f64, GpError> {
        if x.is_finite() {
            Ok(x)
        } else {
            Err(self.invalid(field, format!("must be finite, got {x}")))
        }
    }
    fn positive(&self, field: &str, x: f64) -> Result<f64, GpError> {
        if self.finite(field, x)? > 0.0 {
            Ok(x)
        } else {
            Err(self.invalid(field, format!("must be > 0, got {x}")))
        }
    }
    fn nonneg(&self, field: &str, x: f64) -> Result<f64, GpError> {
        if self.finite(field, x)? >= 0.0 {
            Ok(x)
        } else {
            Err(self.invalid(field, format!("must be >= 0, got {x}")))
        }
    }
    /// Whether `v` has `len` entries, all finite (the test [`Check::vector`] makes,
    /// without building field names: a model has ~10⁵ numbers).
    fn is_finite_vector(v: &[f64], len: usize) -> bool {
        v.len() == len && v.iter().all(|x| x.is_finite())
    }
    fn vector(&self, field: &str, v: &[f64], len: usize) -> Result<(), GpError> {
        if v.len() != len {
            return Err(self.invalid(field, format!("has {} entries, expected {len}", v.len())));
        }
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(self.invalid(format!("{field}[{i}]"), format!("must be finite, got {x}")));
        }
        Ok(())
    }
    fn rows(&self, field: &str, rows: &[Vec<f64>], width: usize) -> Result<Vec<f64>, GpError> {
        let mut flat = Vec::with_capacity(rows.len() * width);
        for (i, r) in rows.iter().enumerate() {
            if !Self::is_finite_vector(r, width) {
                self.vector(&format!("{field}[{i}]"), r, width)?;
            }
            flat.extend_from_slice(r);
        }
        Ok(flat)
    }
}

impl GpModel {
    /// Parses and validates a model from JSON text; `name` is used in messages.
    pub fn from_json(text: &str, name: &str) -> Result<GpModel, GpError> {
        let parse_err = |e: serde_json::Error| GpError::Parse {
            name: name.to_string(),
            message: e.to_string(),
        };
        // One full parse; the header alone is parsed only when that fails, to report a
        // wrong format, version or input count rather than the first field that differs.
        // A file that parses fully has a header that parses, with the same values.
        match serde_json::from_str::<ModelFile>(text) {
            Ok(file) => {
                Self::check_header(
                    Some(&file.format),
                    Some(file.version),
                    Some(&file.input_names),
                    name,
                )?;
                Self::from_file(file, name)
            }
            Err(full) => {
                let h: Header = serde_json::from_str(text).map_err(parse_err)?;
                Self::check_header(h.format.as_ref(), h.version, h.input_names.as_ref(), name)?;
                Err(parse_err(full))
            }
        }
    }

    /// The checks on a file's header, in the order they are reported.
    fn check_header(
        format: Option<&String>,
        version: Option<u32>,
        input_names: Option<&Vec<String>>,
        name: &str,
    ) -> Result<(), GpError> {
        if format.map(String::as_str) != Some(FORMAT) {
            return Err(GpError::Parse {
                name: name.to_string(),
                message: format!("`format` must be \"{FORMAT}\", got {format:?}"),
            });
        }
        match version {
            Some(MIN_VERSION..=VERSION) => {}
            Some(found) => {
                return Err(GpError::Version {
                    name: name.to_string(),
                    found,
                    supported: VERSION,
                })
            }
            None => {
                return Err(GpError::Parse {
                    name: name.to_string(),
                    message: "missing `version`".into(),
                })
            }
        }
        if let Some(names) = input_names {
            if names.len() != INPUT_DIM {
                return Err(GpError::InputDim {
                    name: name.to_string(),
                    found: names.len(),
                    expected: INPUT_DIM,
                });
            }
        }
        Ok(())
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
        if file.input_names.len() != INPUT_DIM
            || file.input_mean.len() != INPUT_DIM
            || file.input_scale.len() != INPUT_DIM
        {
            let found = [
                file.input_names.len(),
                file.input_mean.len(),
                file.input_scale.len(),
            ]
            .into_iter()
            .find(|n| *n != INPUT_DIM)
            .unwrap_or(INPUT_DIM);
            return Err(GpError::InputDim {
                name: name.to_string(),
                found,
                expected: INPUT_DIM,
            });
        }
        for (i, (got, want)) in file.input_names.iter().zip(INPUT_NAMES).enumerate() {
            if got != want {
                return Err(c.invalid(
                    format!("input_names[{i}]"),
                    format!("is \"{got}\", expected \"{want}\""),
                ));
            }
        }
        let mut input_mean = [0.0; INPUT_DIM];
        let mut input_inv_scale = [0.0; INPUT_DIM];
        for d in 0..INPUT_DIM {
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
        // The three factorisations are independent: one thread each.
        let outputs = std::thread::scope(|scope| {
            let handles: Vec<_> = file
                .outputs
                .iter()
                .enumerate()
                .map(|(j, o)| {
                    let c = &c;
                    scope.spawn(move || OutputModel::new(o, &format!("outputs[{j}]"), c))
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
                let centres = c.rows("coverage.centres", &cov.centres, INPUT_DIM)?;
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
        let shrinkage = match (&file.calibration, file.version) {
            (Some(cal), _) => {
                let k = c.finite("calibration.shrinkage", cal.shrinkage)?;
                if !(0.0..=1.0).contains(&k) {
                    return Err(c.invalid(
                        "calibration.shrinkage",
                        format!("must be within [0, 1], got {k}"),
                    ));
                }
                c.positive("calibration.gate.s_min_m", cal.gate.s_min_m)?;
                c.positive("calibration.gate.s_max_m", cal.gate.s_max_m)?;
                c.positive("calibration.gate.coverage_margin", cal.gate.coverage_margin)?;
                k
            }
            (None, 1) => 1.0,
            (None, _) => {
                return Err(c.invalid("calibration", "missing (required from version 2 on)"))
            }
        };
        Ok(GpModel {
            input_mean,
            input_inv_scale,
            outputs,
            coverage,
            gravity_mps2,
            shrinkage,
            file,
        })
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

    /// The calibrated shrinkage `κ` (module docs); 1 for an uncalibrated model.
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
        self.outputs[j].m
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

    /// Coverage distance `ρ` of a normalised input (module docs); 0 without a map.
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

    /// Predictive mean and latent variance (m, m²) with the precomputed factors.
    pub fn predict(&self, x: &[f64; INPUT_DIM]) -> Prediction {
        let xn = self.normalise(x);
        let mut mean_m = Vector3::zeros();
        let mut var_m2 = Vector3::zeros();
        let mut k = AlignedF64::default();
        for (j, o) in self.outputs.iter().enumerate() {
            let (mu, var) = o.predict(&xn, &mut k);
            mean_m[j] = o.output_mean + o.output_scale * mu;
            var_m2[j] = o.output_scale * o.output_scale * var;
        }
        Prediction {
            mean_m,
            var_m2,
            coverage: self.coverage_of(&xn),
        }
    }

    /// Predictive mean only (m): the kernel vectors and one dot product per axis, no
    /// variance (the benchmark uses it to split the cost).
    pub fn predict_mean(&self, x: &[f64; INPUT_DIM]) -> Vector3<f64> {
        let xn = self.normalise(x);
        let mut k = AlignedF64::default();
        Vector3::from_fn(|j, _| {
            let o = &self.outputs[j];
            o.kernel_vector(&xn, &mut k);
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
            let k = DVector::from_fn(o.m, |i, _| {
                let z = &o.z_scaled[i * INPUT_DIM..(i + 1) * INPUT_DIM];
                let u: f64 = (0..INPUT_DIM)
                    .map(|d| (z[d] - xn[d] * o.inv_ls[d]).powi(2))
                    .sum();
                o.variance * o.kind.f(u)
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

/// Rows and columns of the tiles the load-time products work on (`variance_form`):
/// large enough for the GEMM kernel to run near its peak, small enough that the
/// triangular shapes of `L⁻ᵀ` and `L_S` let most products skip zero tiles.
const FACTOR_BLOCK: usize = 64;

impl OutputModel {
    fn new(o: &OutputFile, at: &str, c: &Check) -> Result<OutputModel, GpError> {
        let f = |s: &str| format!("{at}.{s}");
        c.finite(&f("output_mean"), o.output_mean)?;
        c.positive(&f("output_scale"), o.output_scale)?;
        c.positive(&f("variance"), o.variance)?;
        c.vector(&f("lengthscales"), &o.lengthscales, INPUT_DIM)?;
        let mut inv_ls = [0.0; INPUT_DIM];
        for d in 0..INPUT_DIM {
            inv_ls[d] = 1.0 / c.positive(&f(&format!("lengthscales[{d}]")), o.lengthscales[d])?;
        }
        c.finite(&f("mean_constant"), o.mean_constant)?;
        c.nonneg(&f("noise_variance"), o.noise_variance)?;
        c.nonneg(&f("jitter"), o.jitter)?;
        c.nonneg(&f("predictive_jitter"), o.predictive_jitter)?;
        if let Some(r) = o.max_abs_residual_m {
            c.positive(&f("max_abs_residual_m"), r)?;
        }
        let m = o.inducing.len();
        if m == 0 {
            return Err(c.invalid(f("inducing"), "no inducing points"));
        }
        let z = c.rows(&f("inducing"), &o.inducing, INPUT_DIM)?;
        c.vector(&f("q_mean"), &o.q_mean, m)?;
        if o.q_chol.len() != m {
            return Err(c.invalid(
                f("q_chol"),
                format!(
                    "has {} rows, expected {m} (one per inducing point)",
                    o.q_chol.len()
                ),
            ));
        }
        let mut q_chol = DMatrix::zeros(m, m);
        for (i, row) in o.q_chol.iter().enumerate() {
            if !Check::is_finite_vector(row, i + 1) {
                c.vector(&f(&format!("q_chol[{i}]")), row, i + 1)?;
            }
            if row[i] <= 0.0 {
                return Err(GpError::NotPositiveDefinite {
                    name: c.name.to_string(),
                    what: format!(
                        "{at}: variational covariance (q_chol[{i}][{i}] = {} ≤ 0)",
                        row[i]
                    ),
                });
            }
            for (jj, v) in row.iter().enumerate() {
                q_chol[(i, jj)] = *v;
            }
        }
        let z_scaled: Vec<f64> = z
            .chunks_exact(INPUT_DIM)
            .flat_map(|r| (0..INPUT_DIM).map(move |d| r[d] * inv_ls[d]))
            .collect();
        let kind = o.kernel;
        // K_uu is symmetric, and (z_a − z_b)² = (z_b − z_a)² exactly: one evaluation per pair.
        let mut kuu = DMatrix::<f64>::zeros(m, m);
        for b in 0..m {
            let zb = &z_scaled[b * INPUT_DIM..(b + 1) * INPUT_DIM];
            for a in b..m {
                let za = &z_scaled[a * INPUT_DIM..(a + 1) * INPUT_DIM];
                let u: f64 = (0..INPUT_DIM).map(|d| (za[d] - zb[d]).powi(2)).sum();
                let v = o.variance * kind.f(u);
                kuu[(a, b)] = v;
                kuu[(b, a)] = v;
            }
            kuu[(b, b)] += o.jitter;
        }
        let chol = kuu.cholesky().ok_or_else(|| GpError::NotPositiveDefinite {
            name: c.name.to_string(),
            what: format!("{at}: K_uu + jitter·I (duplicate inducing points or too little jitter)"),
        })?;
        let l = chol.unpack();
        // A pivot this small is a numerically singular K_uu: the factor would amplify
        // rounding into the prediction by ~1/pivot.
        let min_pivot2 = (0..m)
            .map(|i| l[(i, i)] * l[(i, i)])
            .fold(f64::INFINITY, f64::min);
        if min_pivot2 < 1e-12 * (o.variance + o.jitter) {
            return Err(GpError::NotPositiveDefinite {
                name: c.name.to_string(),
                what: format!(
                    "{at}: K_uu + jitter·I (numerically singular: smallest pivot² {min_pivot2:.1e}; duplicate inducing points or too little jitter)"
                ),
            });
        }
        // X = L⁻¹ row by row (zeros above the diagonal skipped); column-major storage of
        // X by rows is Xᵀ.
        let xt = DMatrix::from_vec(m, m, lower_inverse_rows(l.as_slice(), m));
        let q_mean = DVector::from_column_slice(&o.q_mean);
        let alpha = &xt * &q_mean;
        let q = variance_form(&xt, &q_chol);
        let q_packed = pack_upper(&q, m);
        let m_pad = m.div_ceil(4) * 4;
        let mut alpha = alpha.as_slice().to_vec();
        alpha.resize(m_pad, 0.0);
        let mut z_t = AlignedF64::zeros(INPUT_DIM * m_pad);
        for (i, zi) in z_scaled.chunks_exact(INPUT_DIM).enumerate() {
            for d in 0..INPUT_DIM {
                z_t[d * m_pad + i] = zi[d];
            }
        }
        Ok(OutputModel {
            kind,
            variance: o.variance,
            inv_ls,
            z_scaled,
            z_t,
            alpha,
            m,
            q_packed,
            prior_var: o.variance + o.predictive_jitter,
            mean_constant: o.mean_constant,
            output_mean: o.output_mean,
            output_scale: o.output_scale,
            noise_variance: o.noise_variance,
            max_abs_residual_m: o.max_abs_residual_m,
            chol_kuu: l,
            q_mean,
            q_chol,
        })
    }

    /// `k(Z, x)` into `k`: `m` kernel values, then zeros up to the padded length.
    fn kernel_vector(&self, xn: &[f64; INPUT_DIM], k: &mut AlignedF64) {
        let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| xn[d] * self.inv_ls[d]);
        k.reset(self.alpha.len());
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU supports the features the function was compiled for.
            unsafe { kernel_vector_avx2(self, &xs, k) };
            return;
        }
        kernel_vector_generic(self, &xs, k);
    }

    /// [`OutputModel::predict`] on the portable path (no SIMD), for the tests.
    #[cfg(test)]
    fn predict_generic(&self, xn: &[f64; INPUT_DIM]) -> (f64, f64) {
        let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| xn[d] * self.inv_ls[d]);
        let mut k = vec![0.0; self.alpha.len()];
        kernel_vector_generic(self, &xs, &mut k);
        let mean = self.mean_constant + dot(&k, &self.alpha);
        let quad = packed_quad_generic(&self.q_packed, &k);
        (mean, (self.prior_var - quad).max(0.0))
    }

    /// Normalised mean and latent variance; `k` is scratch space.
    fn predict(&self, xn: &[f64; INPUT_DIM], k: &mut AlignedF64) -> (f64, f64) {
        self.kernel_vector(xn, k);
        let mean = self.mean_constant + dot(k, &self.alpha);
        let quad = packed_quad(&self.q_packed, k);
        (mean, (self.prior_var - quad).max(0.0))
    }
}

/// Row-major `X = L⁻¹` of a lower-triangular `L` given column-major (`l[k·m + i] = L_ik`,
/// nalgebra's storage; entries above the diagonal are not read). Row `i` is
/// `(e_i − Σ_{k<i} L_ik X_k)/L_ii` with the sum taken in ascending `k`: the same
/// operations, in the same order, as forward substitution on the columns of the identity
/// (nalgebra's `solve_lower_triangular`), so the result is bitwise the same (a test checks
/// it), with `m³/6` multiply-subtracts instead of `m³/2`: rows of `X` are zero past their
/// diagonal and are never touched there.
fn lower_inverse_rows(l: &[f64], m: usize) -> Vec<f64> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports the features the function was compiled for.
        return unsafe { lower_inverse_rows_avx2(l, m) };
    }
    lower_inverse_rows_body(l, m)
}

/// [`lower_inverse_rows_body`] compiled for AVX2 (same operations, wider vectors; no FMA
/// contraction, which Rust never does on its own).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn lower_inverse_rows_avx2(l: &[f64], m: usize) -> Vec<f64> {
    lower_inverse_rows_body(l, m)
}

#[inline(always)]
fn lower_inverse_rows_body(l: &[f64], m: usize) -> Vec<f64> {
    assert_eq!(l.len(), m * m);
    let mut x = vec![0.0; m * m];
    let mut row = vec![0.0; m];
    for i in 0..m {
        let (done, rest) = x.split_at_mut(i * m);
        let acc = &mut rest[..=i];
        acc[i] = 1.0;
        // Row i of L left of the diagonal.
        for (k, v) in row[..i].iter_mut().enumerate() {
            *v = l[k * m + i];
        }
        let li = &row[..i];
        let mut k = 0;
        // Four rows of X per pass over `acc`; each element still subtracts the terms in
        // ascending k (rows are zero past their diagonal, so the short rows add exact
        // zeros).
        while k + 4 <= i {
            let n = k + 4;
            let (l0, l1, l2, l3) = (li[k], li[k + 1], li[k + 2], li[k + 3]);
            let r0 = &done[k * m..k * m + n];
            let r1 = &done[(k + 1) * m..(k + 1) * m + n];
            let r2 = &done[(k + 2) * m..(k + 2) * m + n];
            let r3 = &done[(k + 3) * m..(k + 3) * m + n];
            for ((((a, &v0), &v1), &v2), &v3) in acc[..n].iter_mut().zip(r0).zip(r1).zip(r2).zip(r3)
            {
                *a = (((*a - l0 * v0) - l1 * v1) - l2 * v2) - l3 * v3;
            }
            k = n;
        }
        while k < i {
            let lk = li[k];
            for (a, &v) in acc[..=k].iter_mut().zip(&done[k * m..=k * m + k]) {
                *a -= lk * v;
            }
            k += 1;
        }
        let d = l[i * m + i];
        for a in acc.iter_mut() {
            *a /= d;
        }
    }
    x
}

/// The transpose of a square column-major matrix, as a view (no copy). Only ever the
/// right operand of a product: nalgebra's small-matrix product path (any dimension ≤ 5)
/// walks a left operand's columns as if they were contiguous.
fn transposed(a: &DMatrix<f64>) -> MatrixView<'_, f64, Dyn, Dyn, Dyn, Dyn> {
    let m = a.nrows();
    assert_eq!(a.ncols(), m);
    MatrixView::from_slice_with_strides_generic(a.as_slice(), Dyn(m), Dyn(m), Dyn(m), Dyn(1))
}

/// `Q = XᵀX − TᵀT` with `X = L⁻¹`, `T = L_Sᵀ X` (module docs: `Q = L⁻ᵀ (I − S) L⁻¹`),
/// from `U = Xᵀ` (upper triangular) and `L_S` (lower): `Q = U Uᵀ − W Wᵀ` with `W = Tᵀ =
/// U L_S`. Block products on [`FACTOR_BLOCK`]² tiles, each one GEMM, skipping the tiles
/// that the triangular shapes make zero, and only the tiles of `Q` on and above the
/// diagonal (the others are left zero): about 1.3 dense `m³` products instead of three.
fn variance_form(u: &DMatrix<f64>, ls: &DMatrix<f64>) -> DMatrix<f64> {
    let m = u.nrows();
    let tiles: Vec<(usize, usize)> = (0..m)
        .step_by(FACTOR_BLOCK)
        .map(|s| (s, (m - s).min(FACTOR_BLOCK)))
        .collect();
    // W[I][J] = Σ_{K ≥ max(I, J)} U[I][K] L_S[K][J].
    let mut w = DMatrix::zeros(m, m);
    for (bi, &(ri, ni)) in tiles.iter().enumerate() {
        for (bj, &(rj, nj)) in tiles.iter().enumerate() {
            let mut wb = w.view_mut((ri, rj), (ni, nj));
            for &(rk, nk) in &tiles[bi.max(bj)..] {
                wb.gemm(
                    1.0,
                    &u.view((ri, rk), (ni, nk)),
                    &ls.view((rk, rj), (nk, nj)),
                    1.0,
                );
            }
        }
    }
    let (u_t, w_t) = (transposed(u), transposed(&w));
    // Q[I][J], I ≤ J: Σ_{K ≥ J} U[I][K] Uᵀ[K][J] − Σ_K W[I][K] Wᵀ[K][J].
    let mut q = DMatrix::zeros(m, m);
    for (bi, &(ri, ni)) in tiles.iter().enumerate() {
        for (bj, &(rj, nj)) in tiles.iter().enumerate().skip(bi) {
            let mut qb = q.view_mut((ri, rj), (ni, nj));
            for &(rk, nk) in &tiles[bj..] {
                qb.gemm(
                    1.0,
                    &u.view((ri, rk), (ni, nk)),
                    &u_t.view((rk, rj), (nk, nj)),
                    1.0,
                );
            }
            for &(rk, nk) in &tiles {
                qb.gemm(
                    -1.0,
                    &w.view((ri, rk), (ni, nk)),
                    &w_t.view((rk, rj), (nk, nj)),
                    1.0,
                );
            }
        }
    }
    q
}

/// Packs the upper triangle of the symmetric `m × m` `q` for [`packed_quad`]: the
/// off-diagonal entries as they are, the diagonal halved, zeros below the diagonal and
/// past `m`, so that `kᵀ q k = 2 Σ_{i ≤ j} q'_ij k_i k_j`. Rows go in blocks of four
/// (rows `4b .. 4b+4`, `m` padded to a multiple of 4); a block holds columns `4b ..
/// m_pad` as 4-column tiles, and a tile is the four rows' four entries, row after row:
/// one sequential stream in the order the quadratic form reads it.
fn pack_upper(q: &DMatrix<f64>, m: usize) -> AlignedF64 {
    let nb = m.div_ceil(4);
    let mut packed = AlignedF64::zeros(packed_len(4 * nb));
    let mut at = 0;
    for b in 0..nb {
        for tile in b..nb {
            for i in 4 * b..4 * b + 4 {
                for jj in 4 * tile..4 * tile + 4 {
                    packed[at] = match jj {
                        _ if i >= m || jj >= m || jj < i => 0.0,
                        _ if jj == i => 0.5 * q[(i, i)],
                        _ => q[(i, jj)],
                    };
                    at += 1;
                }
            }
        }
    }
    packed
}

/// One cache line of `f64`: the storage unit of [`AlignedF64`].
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Line([f64; 8]);

/// A buffer of `f64` that starts on a 64-byte (cache-line) boundary, so that no 4-lane
/// load at a multiple of 4 straddles two lines (a `Vec<f64>` from the allocator is only
/// 16-byte aligned: half such loads would be split, which costs the bandwidth-bound
/// quadratic form about a fifth of its speed).
#[derive(Debug, Clone, Default)]
struct AlignedF64 {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedF64 {
    /// `len` zeros.
    fn zeros(len: usize) -> AlignedF64 {
        let mut a = AlignedF64::default();
        a.reset(len);
        a
    }

    /// Makes it `len` zeros, keeping the allocation when it is large enough.
    fn reset(&mut self, len: usize) {
        self.lines.clear();
        self.lines.resize(len.div_ceil(8), Line([0.0; 8]));
        self.len = len;
    }
}

impl std::ops::Deref for AlignedF64 {
    type Target = [f64];
    fn deref(&self) -> &[f64] {
        // SAFETY: `Line` is `repr(C)` around `[f64; 8]` (size 64, no padding), so the
        // lines are 8·lines.len() ≥ len contiguous, initialised `f64`.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast::<f64>(), self.len) }
    }
}

impl std::ops::DerefMut for AlignedF64 {
    fn deref_mut(&mut self) -> &mut [f64] {
        // SAFETY: as in `deref`, and the slice borrows `self` mutably.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast::<f64>(), self.len) }
    }
}

/// Whether the AVX2/FMA kernels can run (the result is cached by the standard library).
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// The kernel vector with the scalar `exp` (and the row-major inducing points).
fn kernel_vector_generic(o: &OutputModel, xs: &[f64; INPUT_DIM], k: &mut [f64]) {
    for (kv, z) in k.iter_mut().zip(o.z_scaled.chunks_exact(INPUT_DIM)) {
        let mut u = 0.0;
        for d in 0..INPUT_DIM {
            let t = z[d] - xs[d];
            u += t * t;
        }
        *kv = o.variance * o.kind.f(u);
    }
}

/// `1/n!`, the Taylor coefficients of `exp` up to degree 13 ([`exp_avx2`]).
const INV_FACTORIAL: [f64; 14] = [
    1.0,
    1.0,
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40320.0,
    1.0 / 362880.0,
    1.0 / 3628800.0,
    1.0 / 39916800.0,
    1.0 / 479001600.0,
    1.0 / 6227020800.0,
];

/// Largest `|x|` [`exp_avx2`] handles; outside (and for NaN) the scalar `exp` is used.
/// `e^-700 ≈ 1e-304` is still a normal number.
const EXP_SIMD_MAX_ABS: f64 = 700.0;

/// `e^x` on four lanes, all of which have `|x| ≤ EXP_SIMD_MAX_ABS` (the caller checks):
/// `x = n ln2 + r` with `n` the nearest integer to `x/ln2` and `ln2` split in two parts
/// (the products are exact in the FMA), `|r| ≤ ln2/2`; `e^r` by its Taylor series to
/// degree 13 (truncation ≤ 6e-18 relative) in Horner form, `1 + (r + r²·p(r))` last;
/// times `2^n` built in the exponent bits. The tests find it within 1 ulp of the scalar
/// `exp` (they allow 2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_avx2(x: std::arch::x86_64::__m256d) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    const LN2_HI: f64 = std::f64::consts::LN_2;
    // ln 2 − LN2_HI.
    const LN2_LO: f64 = 2.319_046_813_846_299_6e-17;
    // 1.5·2^52: adding it rounds to an integer and leaves the integer in the low bits.
    const ROUND: f64 = 6755399441055744.0;
    let shifted = _mm256_fmadd_pd(
        x,
        _mm256_set1_pd(std::f64::consts::LOG2_E),
        _mm256_set1_pd(ROUND),
    );
    let n = _mm256_sub_pd(shifted, _mm256_set1_pd(ROUND));
    let r = _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_HI), x);
    let r = _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_LO), r);
    let mut p = _mm256_set1_pd(INV_FACTORIAL[13]);
    for &c in INV_FACTORIAL[2..13].iter().rev() {
        p = _mm256_fmadd_pd(p, r, _mm256_set1_pd(c));
    }
    let y = _mm256_add_pd(
        _mm256_fmadd_pd(p, _mm256_mul_pd(r, r), r),
        _mm256_set1_pd(1.0),
    );
    // 2^n: (n + 1023) in the exponent field (n + 1023 ∈ [13, 2033] for |x| ≤ 700).
    let two_n = _mm256_slli_epi64::<52>(_mm256_add_epi64(
        _mm256_castpd_si256(shifted),
        _mm256_set1_epi64x(1023),
    ));
    _mm256_mul_pd(y, _mm256_castsi256_pd(two_n))
}

/// Whether every lane has `|x| ≤ EXP_SIMD_MAX_ABS` (false for NaN).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_avx2_in_range(x: std::arch::x86_64::__m256d) -> bool {
    use std::arch::x86_64::*;
    let abs = _mm256_andnot_pd(_mm256_set1_pd(-0.0), x);
    let ok = _mm256_cmp_pd::<_CMP_LE_OQ>(abs, _mm256_set1_pd(EXP_SIMD_MAX_ABS));
    _mm256_movemask_pd(ok) == 0b1111
}

/// Four kernel values `k(z_c.., x)`, `c .. c + 4`, from the column-major inducing points
/// (`z_t`; lanes past `m` are not zeroed), with [`exp_avx2`]. The squared distance and the
/// Matérn polynomial are the scalar code's operations in the scalar code's order; only
/// `exp` differs (≈ 1 ulp). A group with an argument out of the vector `exp`'s range (an
/// input far from these inducing points, or not finite) is done by the scalar code.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn kernel_group_avx2(
    o: &OutputModel,
    xv: &[std::arch::x86_64::__m256d; INPUT_DIM],
    m_pad: usize,
    c: usize,
) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    debug_assert!(c + 4 <= m_pad && o.z_t.len() == INPUT_DIM * m_pad);
    let zp = o.z_t.as_ptr();
    let mut u = _mm256_setzero_pd();
    for d in 0..INPUT_DIM {
        // SAFETY (caller): c + 4 ≤ m_pad and z_t has INPUT_DIM·m_pad entries.
        let t = _mm256_sub_pd(_mm256_loadu_pd(zp.add(d * m_pad + c)), xv[d]);
        u = _mm256_add_pd(u, _mm256_mul_pd(t, t));
    }
    let f = match o.kind {
        KernelKind::Se => {
            let x = _mm256_mul_pd(_mm256_set1_pd(-0.5), u);
            exp_avx2_in_range(x).then(|| exp_avx2(x))
        }
        KernelKind::Matern52 => {
            let r = _mm256_sqrt_pd(_mm256_mul_pd(_mm256_set1_pd(5.0), u));
            let x = _mm256_xor_pd(r, _mm256_set1_pd(-0.0));
            exp_avx2_in_range(x).then(|| {
                let poly = _mm256_add_pd(
                    _mm256_add_pd(_mm256_set1_pd(1.0), r),
                    _mm256_div_pd(_mm256_mul_pd(r, r), _mm256_set1_pd(3.0)),
                );
                _mm256_mul_pd(poly, exp_avx2(x))
            })
        }
    };
    match f {
        Some(f) => _mm256_mul_pd(_mm256_set1_pd(o.variance), f),
        None => {
            let mut lanes = [0.0; 4];
            _mm256_storeu_pd(lanes.as_mut_ptr(), u);
            for v in &mut lanes {
                *v = o.variance * o.kind.f(*v);
            }
            _mm256_loadu_pd(lanes.as_ptr())
        }
    }
}

/// `xs` in every lane, one vector per input.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn broadcast_inputs(xs: &[f64; INPUT_DIM]) -> [std::arch::x86_64::__m256d; INPUT_DIM] {
    use std::arch::x86_64::*;
    let mut xv = [_mm256_setzero_pd(); INPUT_DIM];
    for d in 0..INPUT_DIM {
        xv[d] = _mm256_set1_pd(xs[d]);
    }
    xv
}

/// The kernel vector with [`kernel_group_avx2`] (`k.len()` = `m_pad`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_vector_avx2(o: &OutputModel, xs: &[f64; INPUT_DIM], k: &mut [f64]) {
    use std::arch::x86_64::*;
    let m_pad = k.len();
    assert!(m_pad % 4 == 0 && o.z_t.len() == INPUT_DIM * m_pad);
    let xv = broadcast_inputs(xs);
    for (c, out) in (0..m_pad).step_by(4).zip(k.chunks_exact_mut(4)) {
        // SAFETY: c + 4 ≤ m_pad (asserted layout); `out` has four entries.
        _mm256_storeu_pd(out.as_mut_ptr(), kernel_group_avx2(o, &xv, m_pad, c));
    }
    for kv in &mut k[o.m..] {
        *kv = 0.0;
    }
}

/// How far ahead (in `f64`, 2 KiB) the quadratic form prefetches `Q` into L1. The loop
/// is bound by the L2 → L1 bandwidth (`Q` is ~365 KB per output, beyond L1, within L2),
/// and the hardware prefetchers alone leave part of it unused.
#[cfg(target_arch = "x86_64")]
const QUAD_PREFETCH_AHEAD: usize = 256;

/// Block `b` of the quadratic form (rows `4b .. 4b+4`, tiles `b .. nb`) read from `qp`
/// on: `tot[r] += k_{4b+r} · (row 4b+r of Q')·k`, lane-wise. Each 4-lane load of `k` serves
/// the four rows' tiles, and two tiles per step keep eight independent FMA chains in
/// flight (one chain per row would be bound by the FMA latency). Returns the pointer past
/// the block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn quad_block_avx2(
    qp: *const f64,
    k: &[f64],
    b: usize,
    tot: &mut [std::arch::x86_64::__m256d; 4],
) -> *const f64 {
    use std::arch::x86_64::*;
    // SAFETY (caller): `qp` points at block b, 16·(nb − b) readable entries; k has 4·nb.
    let nb = k.len() / 4;
    let kp = k.as_ptr();
    let mut qp = qp;
    let mut a = [_mm256_setzero_pd(); 8];
    let mut c = b;
    while c + 2 <= nb {
        for line in 0..4 {
            // A prefetch never faults; the address may lie past the end of `Q`.
            _mm_prefetch::<_MM_HINT_T0>(
                qp.wrapping_add(QUAD_PREFETCH_AHEAD + 8 * line) as *const i8
            );
        }
        let k0 = _mm256_loadu_pd(kp.add(4 * c));
        let k1 = _mm256_loadu_pd(kp.add(4 * c + 4));
        for r in 0..4 {
            a[r] = _mm256_fmadd_pd(_mm256_loadu_pd(qp.add(4 * r)), k0, a[r]);
            a[r + 4] = _mm256_fmadd_pd(_mm256_loadu_pd(qp.add(16 + 4 * r)), k1, a[r + 4]);
        }
        qp = qp.add(32);
        c += 2;
    }
    if c < nb {
        let k0 = _mm256_loadu_pd(kp.add(4 * c));
        for r in 0..4 {
            a[r] = _mm256_fmadd_pd(_mm256_loadu_pd(qp.add(4 * r)), k0, a[r]);
        }
        qp = qp.add(16);
    }
    for r in 0..4 {
        tot[r] = _mm256_fmadd_pd(
            _mm256_set1_pd(k[4 * b + r]),
            _mm256_add_pd(a[r], a[r + 4]),
            tot[r],
        );
    }
    qp
}

/// The horizontal sum of four vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn hsum4_avx2(v: &[std::arch::x86_64::__m256d; 4]) -> f64 {
    use std::arch::x86_64::*;
    let t = _mm256_add_pd(_mm256_add_pd(v[0], v[1]), _mm256_add_pd(v[2], v[3]));
    let mut lanes = [0.0f64; 4];
    _mm256_storeu_pd(lanes.as_mut_ptr(), t);
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3])
}

/// `kᵀ Q k` block by block with [`quad_block_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn packed_quad_avx2(q: &[f64], k: &[f64]) -> f64 {
    use std::arch::x86_64::*;
    let m_pad = k.len();
    assert!(m_pad % 4 == 0 && q.len() == packed_len(m_pad));
    let mut qp = q.as_ptr();
    let mut tot = [_mm256_setzero_pd(); 4];
    for b in 0..m_pad / 4 {
        // SAFETY: the blocks are read in their packed order and add up to q.len().
        qp = quad_block_avx2(qp, k, b, &mut tot);
    }
    2.0 * hsum4_avx2(&tot)
}

/// Number of `f64` in [`pack_upper`]'s layout for `k.len() = m_pad`.
fn packed_len(m_pad: usize) -> usize {
    let nb = m_pad / 4;
    8 * nb * (nb + 1)
}

/// `kᵀ Q k` block by block, portable (the same tiles as [`quad_block_avx2`]).
fn packed_quad_generic(q: &[f64], k: &[f64]) -> f64 {
    let nb = k.len() / 4;
    assert!(k.len() % 4 == 0 && q.len() == packed_len(k.len()));
    let mut tiles = q.chunks_exact(16);
    let mut acc = 0.0;
    for b in 0..nb {
        let mut rows = [0.0; 4];
        for kt in k[4 * b..].chunks_exact(4) {
            let tile = tiles.next().expect("length checked");
            for (r, row) in rows.iter_mut().zip(tile.chunks_exact(4)) {
                *r += dot4(row, kt);
            }
        }
        acc += dot4(&rows, &k[4 * b..4 * b + 4]);
    }
    2.0 * acc
}

#[inline(always)]
fn dot4(a: &[f64], b: &[f64]) -> f64 {
    (a[0] * b[0] + a[1] * b[1]) + (a[2] * b[2] + a[3] * b[3])
}

/// `kᵀ Q k` for `Q` packed by [`pack_upper`] (`k` zero-padded to a multiple of 4);
/// AVX2/FMA when the CPU has it.
fn packed_quad(q: &[f64], k: &[f64]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports the features the function was compiled for.
        return unsafe { packed_quad_avx2(q, k) };
    }
    packed_quad_generic(q, k)
}

/// Dot product (short vectors: the kernel vector and `L⁻ᵀ m`), four partial sums.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = [0.0; 4];
    for (x, y) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
        for l in 0..4 {
            s[l] += x[l] * y[l];
        }
    }
    let tail: f64 = a
        .chunks_exact(4)
        .remainder()
        .iter()
        .zip(b.chunks_exact(4).remainder())
        .map(|(x, y)| x * y)
        .sum();
    (s[0] + s[1]) + (s[2] + s[3]) + tail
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
    /// added covariance `diag(v + n) + (1 − λ)² μ μᵀ` (module docs); `noise_var_m2` (`n`)
    /// is the GP's observation-noise variance per axis beyond the sensor noise.
    pub fn apply(
        &self,
        p: &Prediction,
        max_abs_m: &Vector3<f64>,
        noise_var_m2: &Vector3<f64>,
    ) -> Correction {
        let lambda = self.lambda(p);
        let mu = Vector3::from_fn(|j, _| p.mean_m[j].clamp(-max_abs_m[j], max_abs_m[j]));
        let w = 1.0 - lambda;
        Correction {
            delta_m: mu * lambda,
            added_cov_m2: Matrix3::from_diagonal(&(p.var_m2 + noise_var_m2))
                + mu * mu.transpose() * (w * w),
            lambda,
        }
    }
}

/// What to do when the configured model cannot be loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Fallback {
    /// Run catenary-only and say so (log + every estimate's status).
    CatenaryOnly,
    /// Refuse to start.
    Fail,
}

/// `[gp]` as written in `config.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawGp {
    /// Model file; relative paths are relative to the config file. Empty/absent: no GP.
    pub model: Option<String>,
    /// Gate lower threshold (m).
    pub s_min_m: f64,
    /// Gate upper threshold (m).
    pub s_max_m: f64,
    /// Coverage ramp width (normalised coverage distance).
    pub coverage_margin: f64,
    /// `"catenary_only"` or `"fail"`.
    pub fallback: Fallback,
    /// Gravity where the drone flies (m/s²); a model trained at another gravity is refused.
    pub gravity_mps2: f64,
}

impl Default for RawGp {
    fn default() -> Self {
        let g = Gate::default();
        Self {
            model: None,
            s_min_m: g.s_min_m,
            s_max_m: g.s_max_m,
            coverage_margin: g.coverage_margin,
            fallback: Fallback::CatenaryOnly,
            gravity_mps2: EARTH_GRAVITY_MPS2,
        }
    }
}

/// The validated `[gp]` section.
#[derive(Debug, Clone, PartialEq)]
pub struct GpConfig {
    /// Model file (resolved against the config file's directory), if any.
    pub model: Option<PathBuf>,
    /// Gate thresholds.
    pub gate: Gate,
    /// Behaviour when the model is missing or refused.
    pub fallback: Fallback,
    /// Gravity of the run (m/s²).
    pub gravity_mps2: f64,
}

impl Default for GpConfig {
    fn default() -> Self {
        Self::from_raw(RawGp::default(), Path::new("<defaults>")).expect("defaults are valid")
    }
}

impl GpConfig {
    /// Validates `[gp]`; `file` is the config file (for messages and relative paths).
    pub fn from_raw(raw: RawGp, file: &Path) -> Result<GpConfig, ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            file: file.to_path_buf(),
            key: format!("gp.{key}"),
            message,
        };
        for (key, v) in [
            ("s_min_m", raw.s_min_m),
            ("s_max_m", raw.s_max_m),
            ("coverage_margin", raw.coverage_margin),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(
                    key,
                    format!("must be a finite number > 0, got {v}"),
                ));
            }
        }
        if !(raw.gravity_mps2.is_finite() && raw.gravity_mps2 > 0.0 && raw.gravity_mps2 <= 100.0) {
            return Err(invalid(
                "gravity_mps2",
                format!("must be within (0, 100] m/s², got {}", raw.gravity_mps2),
            ));
        }
        if raw.s_max_m <= raw.s_min_m {
            return Err(invalid(
                "s_max_m",
                format!("must be > s_min_m ({}), got {}", raw.s_min_m, raw.s_max_m),
            ));
        }
        let model = raw.model.filter(|s| !s.is_empty()).map(|s| {
            let p = PathBuf::from(s);
            match file.parent() {
                Some(dir) if p.is_relative() && file.is_file() => dir.join(p),
                _ => p,
            }
        });
        Ok(GpConfig {
            model,
            gate: Gate {
                s_min_m: raw.s_min_m,
                s_max_m: raw.s_max_m,
                coverage_margin: raw.coverage_margin,
                shrinkage: 1.0,
            },
            fallback: raw.fallback,
            gravity_mps2: raw.gravity_mps2,
        })
    }
}

/// The GP as the pipeline's [`ResidualCorrector`].
#[derive(Debug, Clone)]
pub struct GpCorrector {
    /// The loaded model.
    pub model: GpModel,
    /// The gate.
    pub gate: Gate,
}

impl GpCorrector {
    /// Wraps `model` with the thresholds of `gate` and the model's calibrated shrinkage.
    pub fn new(model: GpModel, gate: Gate) -> GpCorrector {
        let gate = Gate {
            shrinkage: model.shrinkage(),
            ..gate
        };
        GpCorrector { model, gate }
    }

    /// Loads `path`, refuses it when it was trained at another gravity than
    /// `gravity_mps2`, and wraps it as [`GpCorrector::new`] does.
    pub fn load(path: &Path, gate: Gate, gravity_mps2: f64) -> Result<GpCorrector, GpError> {
        let model = load_model(path)?;
        model.check_gravity(gravity_mps2, &path.display().to_string())?;
        Ok(GpCorrector::new(model, gate))
    }
}

impl ResidualCorrector for GpCorrector {
    fn correct(&self, input: &CorrectionInput) -> Option<Correction> {
        let x = gp_input(input);
        if x.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let p = self.model.predict(&x);
        if !(p.mean_m.iter().all(|v| v.is_finite()) && p.var_m2.iter().all(|v| v.is_finite())) {
            return None;
        }
        // The GP's noise variance is all the scatter of the training residuals it does not
        // explain, sensor noise included; the pipeline adds the sensor part itself.
        let noise = self.model.noise_var_m2();
        let excess = Vector3::from_fn(|j, _| (noise[j] - input.sensor_cov_m2[(j, j)]).max(0.0));
        let c = self
            .gate
            .apply(&p, &self.model.max_abs_residual_m(), &excess);
        // Fully withheld: the catenary-only estimate with its own covariance (sensor noise
        // plus the model-error term) is the honest answer.
        (c.lambda > 0.0).then_some(c)
    }
}

/// A random but valid model with `m` inducing points per output (benchmarks and tests).
pub fn synthetic_model(m: usize, seed: u64, kind: KernelKind) -> ModelFile {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let outputs = ["x", "y", "z"]
        .iter()
        .map(|name| OutputFile {
            name: name.to_string(),
            output_mean: rng.random_range(-0.05..0.05),
            output_scale: rng.random_range(0.01..0.1),
            kernel: kind,
            variance: rng.random_range(0.5..2.0),
            lengthscales: (0..INPUT_DIM).map(|_| rng.random_range(0.5..3.0)).collect(),
            mean_constant: rng.random_range(-0.1..0.1),
            noise_variance: 0.01,
            jitter: 1e-6,
            predictive_jitter: 0.0,
            inducing: (0..m)
                .map(|_| {
                    (0..INPUT_DIM)
                        .map(|_| rng.random_range(-2.0..2.0))
                        .collect()
                })
                .collect(),
            q_mean: (0..m).map(|_| rng.random_range(-1.0..1.0)).collect(),
            q_chol: (0..m)
                .map(|i| {
                    (0..=i)
                        .map(|j| {
                            if i == j {
                                rng.random_range(0.05..0.3)
                            } else {
                                rng.random_range(-0.02..0.02)
                            }
                        })
                        .collect()
                })
                .collect(),
            max_abs_residual_m: Some(0.3),
        })
        .collect();
    ModelFile {
        format: FORMAT.into(),
        version: VERSION,
        input_names: INPUT_NAMES.iter().map(|s| s.to_string()).collect(),
        input_mean: vec![0.0, 0.0, 3.0, 0.0, 0.8, 1.0, 5.0],
        input_scale: vec![2.0, 2.0, 1.0, 1.5, 0.2, 0.2, 1.0],
        outputs,
        coverage: Some(CoverageFile {
            centres: vec![vec![0.0; INPUT_DIM]],
            radii: vec![3.0],
        }),
        gravity_mps2: Some(EARTH_GRAVITY_MPS2),
        calibration: Some(CalibrationFile {
            method: "none (synthetic model)".into(),
            gate: GateFile {
                s_min_m: 0.015,
                s_max_m: 0.065,
                coverage_margin: 0.5,
            },
            shrinkage: 1.0,
            flights: Vec::new(),
        }),
        training: TrainingMeta::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_model(m: usize, seed: u64, kind: KernelKind) -> ModelFile {
        synthetic_model(m, seed, kind)
    }

    #[test]
    fn fast_prediction_equals_naive() {
        // Sizes around the 4-lane packing and the 64-wide factorisation tiles.
        for m in [1, 2, 3, 4, 5, 17, 40, 63, 64, 65, 130] {
            for kind in [KernelKind::Se, KernelKind::Matern52] {
                let model = GpModel::from_file(random_model(m, 1 + m as u64, kind), "t").unwrap();
                let mut rng = ChaCha8Rng::seed_from_u64(9);
                for _ in 0..50 {
                    let x: [f64; 7] = std::array::from_fn(|d| {
                        model.input_mean[d] + rng.random_range(-3.0..3.0) / model.input_inv_scale[d]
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
                    // The portable path (no SIMD) gives the same prediction.
                    let xn = model.normalise(&x);
                    for (j, o) in model.outputs.iter().enumerate() {
                        let (mu, var) = o.predict_generic(&xn);
                        let (mu, var) = (
                            o.output_mean + o.output_scale * mu,
                            o.output_scale * o.output_scale * var,
                        );
                        assert!((mu - a.mean_m[j]).abs() <= 1e-12 * (1.0 + mu.abs()));
                        assert!((var - a.var_m2[j]).abs() <= 1e-10 * var.max(1e-8));
                    }
                }
            }
        }
    }

    /// How many representable doubles apart two finite doubles of the same sign are.
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp4(x: [f64; 4]) -> ([f64; 4], bool) {
        use std::arch::x86_64::*;
        let v = _mm256_loadu_pd(x.as_ptr());
        let mut y = [0.0; 4];
        _mm256_storeu_pd(y.as_mut_ptr(), exp_avx2(v));
        (y, exp_avx2_in_range(v))
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_exp_is_within_two_ulp_of_the_scalar_exp() {
        if !has_avx2_fma() {
            return;
        }
        let ln2 = std::f64::consts::LN_2;
        let lim = EXP_SIMD_MAX_ABS;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut xs = vec![0.0, -0.0, 1e-300, -1e-300, 1e-17, -1e-17, lim, -lim];
        // The ends of the reduction interval, where |r| is largest.
        for n in -1010..=1010 {
            for x in [(n as f64 + 0.5) * ln2, n as f64 * ln2]
                .into_iter()
                .filter(|x| *x != 0.0)
            {
                for y in [
                    x,
                    f64::from_bits(x.to_bits() + 1),
                    f64::from_bits(x.to_bits() - 1),
                ] {
                    if y.abs() <= lim {
                        xs.push(y);
                    }
                }
            }
        }
        xs.extend((0..200_000).map(|_| rng.random_range(-lim..=lim)));
        // The kernels' typical arguments.
        xs.extend((0..200_000).map(|_| rng.random_range(-20.0..=0.0)));
        let mut worst = 0;
        for chunk in xs.chunks(4) {
            let mut x = [0.0; 4];
            x[..chunk.len()].copy_from_slice(chunk);
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            let (y, in_range) = unsafe { exp4(x) };
            assert!(in_range);
            for l in 0..chunk.len() {
                worst = worst.max(ulps(y[l], x[l].exp()));
            }
        }
        println!("SIMD exp: worst {worst} ulp from the scalar exp");
        assert!(worst <= 2, "SIMD exp is {worst} ulp from the scalar exp");
        // Out-of-range and NaN lanes send the group to the scalar code.
        for bad in [-lim * 1.001, lim * 1.001, f64::NAN, f64::NEG_INFINITY] {
            // SAFETY: as above.
            let (_, in_range) = unsafe { exp4([0.0, bad, -1.0, -2.0]) };
            assert!(!in_range, "{bad}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_kernel_vector_matches_the_scalar_one() {
        if !has_avx2_fma() {
            return;
        }
        let mut worst = 0;
        for m in [1, 2, 3, 4, 5, 17, 300] {
            for kind in [KernelKind::Se, KernelKind::Matern52] {
                let model = GpModel::from_file(random_model(m, 11 + m as u64, kind), "t").unwrap();
                let mut rng = ChaCha8Rng::seed_from_u64(m as u64);
                for trial in 0..40 {
                    // Far inputs take the scalar fallback for some or all groups.
                    let xn: [f64; INPUT_DIM] = match trial {
                        0 => [1e3; INPUT_DIM],
                        1 => [40.0; INPUT_DIM],
                        2 => [25.0; INPUT_DIM],
                        3 => [f64::NAN; INPUT_DIM],
                        _ => std::array::from_fn(|_| rng.random_range(-3.0..3.0)),
                    };
                    for o in &model.outputs {
                        let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| xn[d] * o.inv_ls[d]);
                        let mut a = vec![1.0; o.alpha.len()];
                        let mut b = vec![0.0; o.alpha.len()];
                        // SAFETY: the CPU has AVX2 and FMA (checked above).
                        unsafe { kernel_vector_avx2(o, &xs, &mut a) };
                        kernel_vector_generic(o, &xs, &mut b);
                        for i in 0..o.m {
                            if b[i].is_nan() {
                                assert!(a[i].is_nan());
                            } else {
                                worst = worst.max(ulps(a[i], b[i]));
                            }
                        }
                        assert!(a[o.m..].iter().all(|v| *v == 0.0));
                    }
                }
            }
        }
        println!("SIMD kernel vector: worst {worst} ulp from the scalar one");
        assert!(
            worst <= 4,
            "SIMD kernel vector is {worst} ulp from the scalar one"
        );
    }

    #[test]
    fn packed_quad_matches_the_dense_form() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for m in [1, 2, 3, 4, 5, 7, 8, 9, 16, 17, 31, 33, 64, 65, 100, 300] {
            let a = DMatrix::from_fn(m, m, |_, _| rng.random_range(-1.0..1.0));
            let q = &a + a.transpose();
            let m_pad = m.div_ceil(4) * 4;
            let packed = pack_upper(&q, m);
            assert_eq!(packed.len(), packed_len(m_pad));
            let mut k: Vec<f64> = (0..m).map(|_| rng.random_range(-1.0..1.0)).collect();
            k.resize(m_pad, 0.0);
            let (mut dense, mut scale) = (0.0, 0.0);
            for i in 0..m {
                for j in 0..m {
                    let t = k[i] * q[(i, j)] * k[j];
                    dense += t;
                    scale += t.abs();
                }
            }
            let generic = packed_quad_generic(&packed, &k);
            assert!(
                (generic - dense).abs() <= 1e-13 * scale,
                "m = {m}: {generic} vs {dense}"
            );
            #[cfg(target_arch = "x86_64")]
            if has_avx2_fma() {
                // SAFETY: the CPU has AVX2 and FMA.
                let simd = unsafe { packed_quad_avx2(&packed, &k) };
                assert!(
                    (simd - dense).abs() <= 1e-13 * scale,
                    "m = {m}: {simd} vs {dense}"
                );
            }
        }
    }

    #[test]
    fn lower_inverse_is_bitwise_forward_substitution() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for m in [1, 2, 3, 4, 5, 8, 17, 64, 65, 150] {
            let b = DMatrix::from_fn(m, m, |_, _| rng.random_range(-1.0..1.0));
            let spd = &b * b.transpose() + DMatrix::identity(m, m) * 0.1;
            let l = spd.cholesky().unwrap().unpack();
            let want = l.solve_lower_triangular(&DMatrix::identity(m, m)).unwrap();
            for x in [
                lower_inverse_rows(l.as_slice(), m),
                lower_inverse_rows_body(l.as_slice(), m),
            ] {
                for i in 0..m {
                    for j in 0..m {
                        assert_eq!(
                            x[i * m + j].to_bits(),
                            want[(i, j)].to_bits(),
                            "m = {m}, ({i}, {j})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn blocked_variance_form_matches_the_dense_products() {
        for m in [1, 2, 3, 5, 17, 63, 64, 65, 130, 200] {
            let model =
                GpModel::from_file(random_model(m, 21 + m as u64, KernelKind::Matern52), "t")
                    .unwrap();
            let o = &model.outputs[0];
            let linv = o
                .chol_kuu
                .solve_lower_triangular(&DMatrix::identity(m, m))
                .unwrap();
            let t = o.q_chol.transpose() * &linv;
            let kinv = linv.transpose() * &linv;
            let dense = &kinv - t.transpose() * &t;
            let xt = DMatrix::from_vec(m, m, lower_inverse_rows(o.chol_kuu.as_slice(), m));
            let q = variance_form(&xt, &o.q_chol);
            let scale = kinv.amax();
            for i in 0..m {
                // The tiles on and above the diagonal are computed.
                for j in (i / FACTOR_BLOCK) * FACTOR_BLOCK..m {
                    let want = dense[(i, j)];
                    assert!(
                        (q[(i, j)] - want).abs() <= 1e-12 * scale,
                        "m = {m}, ({i}, {j}): {} vs {want}",
                        q[(i, j)]
                    );
                }
            }
        }
    }

    #[test]
    fn aligned_buffer_is_cache_line_aligned_and_zeroed() {
        let mut a = AlignedF64::zeros(13);
        assert_eq!(a.len(), 13);
        assert_eq!(a.as_ptr() as usize % 64, 0);
        a[12] = 3.0;
        a.reset(5);
        assert_eq!(&a[..], &[0.0; 5]);
        a.reset(300);
        assert!(a.iter().all(|v| *v == 0.0) && a.len() == 300);
        assert_eq!(a.as_ptr() as usize % 64, 0);
        assert!(AlignedF64::default().is_empty());
    }

    #[test]
    fn far_from_data_reverts_to_prior() {
        let model = GpModel::from_file(random_model(20, 2, KernelKind::Se), "t").unwrap();
        let p = model.predict(&[1e3; 7]);
        for (j, o) in model.outputs.iter().enumerate() {
            let mean = o.output_mean + o.output_scale * o.mean_constant;
            assert!((p.mean_m[j] - mean).abs() < 1e-12);
            assert!((p.var_m2[j] - o.output_scale.powi(2) * o.variance).abs() < 1e-12);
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
        v["version"] = 3.into();
        let e = GpModel::from_json(&v.to_string(), "m.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("version 3 is not supported"), "{e}");

        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["input_names"].as_array_mut().unwrap().pop();
        let e = GpModel::from_json(&v.to_string(), "m.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("model has 6 inputs, tetherloc needs 7"), "{e}");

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

    #[test]
    fn gravity_mismatch_refuses_and_shrinkage_scales_the_gate() {
        let mut f = random_model(5, 3, KernelKind::Se);
        f.calibration.as_mut().unwrap().shrinkage = 0.5;
        let m = GpModel::from_file(f, "m.json").unwrap();
        assert!(m.check_gravity(9.81, "m.json").is_ok());
        assert!(m.check_gravity(9.78, "m.json").is_ok()); // equator
        let e = m.check_gravity(3.71, "m.json").unwrap_err();
        assert!(matches!(e, GpError::Gravity { .. }));
        let e = e.to_string();
        assert!(
            e.contains("trained at gravity 9.81") && e.contains("3.71") && e.contains("--gravity"),
            "{e}"
        );
        let c = GpCorrector::new(m, Gate::default());
        assert_eq!(c.gate.shrinkage, 0.5);
        let p = Prediction {
            mean_m: Vector3::new(0.1, 0.0, 0.0),
            var_m2: Vector3::zeros(),
            coverage: 0.0,
        };
        assert_eq!(c.gate.lambda(&p), 0.5);
    }

    #[test]
    fn gp_config_validates_and_resolves() {
        let p = Path::new("cfg.toml");
        assert_eq!(GpConfig::from_raw(RawGp::default(), p).unwrap().model, None);
        let raw = RawGp {
            s_max_m: 0.01,
            ..RawGp::default()
        };
        let e = GpConfig::from_raw(raw, p).unwrap_err().to_string();
        assert!(e.contains("gp.s_max_m"), "{e}");
        let raw = RawGp {
            gravity_mps2: 0.0,
            ..RawGp::default()
        };
        let e = GpConfig::from_raw(raw, p).unwrap_err().to_string();
        assert!(e.contains("gp.gravity_mps2"), "{e}");
    }
}
