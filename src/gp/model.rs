//! The model file (JSON, versioned): what it holds ([`ModelFile`] and its parts, in
//! normalised units), the GP's inputs ([`INPUT_NAMES`], [`input_vector`]), the kernel
//! families, the errors of reading one ([`GpError`]) and the checks of its header and
//! fields. Pure: text in, values or typed errors out; reading the file is `load`'s job.
//! The layout of a model and how it is used are in the `gp` module docs.

use crate::estimator::catenary::TetherMeasurement;
use crate::estimator::fused::Solver;
use crate::estimator::motion::MotionRates;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Width of the GP input vectors inside tetherloc: the motion-aware set
/// `[x, y, z, alpha_o, beta_o, beta_d, L, dalpha_o/dt, dbeta_o/dt, dbeta_d/dt, dL/dt]`.
/// A model of the paper's seven inputs ([`InputKind::Paper`]) is padded at load with
/// inputs that are always 0 (zero inducing coordinates and coverage centres, unit
/// length-scale, the input itself zeroed by the normalisation), so every kernel and
/// distance term of theirs is an exact 0 and its predictions are those of the seven.
pub const INPUT_DIM: usize = 11;
/// Index of the tether length `L` in the inputs.
pub const LENGTH_INPUT: usize = 6;
/// Number of the paper's inputs `[x, y, z, alpha_o, beta_o, beta_d, L]`.
pub const PAPER_INPUT_DIM: usize = 7;
/// Number of outputs (residual along base x, y, z).
pub const OUTPUT_DIM: usize = 3;
/// The `format` string of a model file.
pub const FORMAT: &str = "tetherloc-gp";
/// The model-file version this build writes. Version 2 added the training gravity and
/// the leave-one-flight-out calibration ([`CalibrationFile`]); version 3 the shrinkage per
/// coverage region, the GP covariance scale and the learnt catenary model error (all
/// optional, so version 2 files read as one region, scale 1, configured model error);
/// version 4 the base estimator whose residuals the model learnt ([`ModelFile::base_estimator`];
/// older files read as the closed form, the only one `train` used before); version 5 the
/// catenary model error per axis of the tether's plane ([`ModelErrorFile::plane`]; older
/// files: their one term on every axis); version 6 the correction's residual error per
/// axis of the tether's plane and as a share of the correction
/// ([`CalibrationFile::gp_error_share_of_correction`]; older files: their one term on
/// every axis, share 0, and their covariance scale); version 7 the time constant of the
/// motion inputs' rates ([`ModelFile::motion_rate_time_constant_s`]; older files: 0.5 s).
/// Version 1 files still load (gravity taken as Earth's, no calibration: shrinkage 1).
pub const VERSION: u32 = 7;
/// The oldest model-file version this build reads.
pub const MIN_VERSION: u32 = 1;
/// Gravity a version-1 model was trained at (m/s²): `train` had no `--gravity` then.
pub const EARTH_GRAVITY_MPS2: f64 = 9.81;
/// Largest relative difference between the gravity a model was trained at and the
/// run-time gravity that still counts as "the same" (Earth's gravity varies by 0.5 %
/// between equator and poles; Mars and the Moon are 60–80 % off).
pub const GRAVITY_REL_TOL: f64 = 0.01;
/// Whether `g_mps2` is a gravity a run or a training may be at (m/s²): finite, within
/// (0, 100] (the `[gp] gravity_mps2` and `--gravity` range).
pub fn is_valid_gravity(g_mps2: f64) -> bool {
    g_mps2.is_finite() && g_mps2 > 0.0 && g_mps2 <= 100.0
}
/// Names of the inputs, in order (stored in the file and checked at load): the paper's
/// seven, then the four rates of the motion-aware set.
pub const INPUT_NAMES: [&str; INPUT_DIM] = [
    "x_m",
    "y_m",
    "z_m",
    "alpha_o_rad",
    "beta_o_rad",
    "beta_d_rad",
    "length_m",
    "alpha_o_rate_rad_s",
    "beta_o_rate_rad_s",
    "beta_d_rate_rad_s",
    "length_rate_m_s",
];

/// Which inputs a model takes (`[gp] inputs`, `tetherloc train --inputs`); recorded in
/// the file as its `input_names`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    /// The paper's seven: `[x, y, z, alpha_o, beta_o, beta_d, L]` (every file before
    /// this option).
    Paper,
    /// The seven and the rates of `alpha_o`, `beta_o`, `beta_d` and `L`
    /// (`estimator::motion`): the direction of motion and the tether's recent history.
    /// The default: with the rates averaged over 2 s it beats the paper's seven on
    /// held-out, test, out-of-regime and shifted-physics flights and on PX4 SITL flights
    /// (`docs/results/gp-shifted.md`, "Which is the default").
    #[default]
    Motion,
}

impl InputKind {
    /// How many inputs a model of this kind has.
    pub fn dim(self) -> usize {
        match self {
            InputKind::Paper => PAPER_INPUT_DIM,
            InputKind::Motion => INPUT_DIM,
        }
    }
    /// The names of its inputs (a prefix of [`INPUT_NAMES`]).
    pub fn names(self) -> &'static [&'static str] {
        &INPUT_NAMES[..self.dim()]
    }
    /// Name in the configuration and messages: `paper`, `motion`.
    pub fn as_str(self) -> &'static str {
        match self {
            InputKind::Paper => "paper",
            InputKind::Motion => "motion",
        }
    }
    /// The kind named `s` (`paper`, `motion`).
    pub fn parse(s: &str) -> Option<InputKind> {
        match s {
            "paper" => Some(InputKind::Paper),
            "motion" => Some(InputKind::Motion),
            _ => None,
        }
    }
    /// The kind whose [`InputKind::names`] have this length, if any.
    pub fn of_dim(dim: usize) -> Option<InputKind> {
        [InputKind::Paper, InputKind::Motion]
            .into_iter()
            .find(|k| k.dim() == dim)
    }
}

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
    /// The file is larger than `[gp] max_model_bytes`: not read, not parsed.
    #[error("{path}: {bytes} bytes or more, larger than [gp] max_model_bytes = {max_bytes}")]
    TooLarge {
        /// The model file.
        path: PathBuf,
        /// Its size as far as it was looked at (bytes).
        bytes: u64,
        /// The cap (bytes).
        max_bytes: u64,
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
    /// The model was trained on the residuals of another estimator than the one this run
    /// uses (`[estimator] solver`, `--solver`): its correction is of another estimate's
    /// error, so it does not apply.
    #[error("{name}: model trained on the residuals of the {model} estimate, this run's estimator is {run}; set [estimator] solver = \"{model}\" (or --solver {model}), or retrain with this estimator (`tetherloc train --solver {run}`)", model = model.as_str(), run = run.as_str())]
    BaseEstimator {
        /// File name.
        name: String,
        /// The estimator the model was trained on.
        model: Solver,
        /// The estimator of this run.
        run: Solver,
    },
    /// The model's input dimension is none tetherloc knows.
    #[error("{name}: model has {found} inputs, tetherloc reads {paper} (the paper's: {paper_names}) or {motion} (with the rates: {motion_names})", paper = PAPER_INPUT_DIM, paper_names = InputKind::Paper.names().join(", "), motion = INPUT_DIM, motion_names = InputKind::Motion.names().join(", "))]
    InputDim {
        /// File name.
        name: String,
        /// Input dimension in the file.
        found: usize,
    },
    /// The model takes other inputs than the configuration asks for (`[gp] inputs`).
    #[error("{name}: model takes the {found} inputs ({found_n} of them), [gp] inputs asks for \"{requested}\"; retrain with `tetherloc train --inputs {requested}` or set [gp] inputs = \"{found}\"", found = found.as_str(), found_n = found.dim(), requested = requested.as_str())]
    InputKind {
        /// File name.
        name: String,
        /// The kind of the model.
        found: InputKind,
        /// The kind asked for.
        requested: InputKind,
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
    /// ARD length-scales over the normalised inputs (one per input, > 0).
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
    /// Inducing inputs `Z`, `m` rows of the normalised inputs.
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

/// Coverage map of the training inputs (`gp` module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoverageFile {
    /// k-means centres in normalised input space (one entry per input).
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
    /// Fraction of the flight's samples inside the catenary-only 95 % ellipsoid (with the
    /// learnt model error); absent before version 3.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub catenary_in95: Option<f64>,
    /// Mean NEES of the catenary-only estimate (3 for a consistent 3-D estimate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub catenary_nees: Option<f64>,
    /// Fraction inside the corrected estimate's 95 % ellipsoid (calibrated covariance).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gp_in95: Option<f64>,
    /// Mean NEES of the corrected estimate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gp_nees: Option<f64>,
}

/// The catenary's model-error term learnt from the training residuals: per-axis std
/// `floor_m + per_length · L` (`[estimator] model_error_m`, `model_error_per_m`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelErrorFile {
    /// Length-independent part (m, ≥ 0).
    pub floor_m: f64,
    /// Part per metre of tether (m/m, ≥ 0).
    pub per_length: f64,
    /// The term per axis of the tether's plane (`estimator::pipeline::plane_axes`), each
    /// putting 95 % of the training residuals on its axis inside ±1.96σ; when present
    /// it is the one used, and `floor_m`, `per_length` are the isotropic fit (mean NEES
    /// 3) for comparison. Absent (files before version 5; `gp_error` before 6): `floor_m`,
    /// `per_length` on every axis.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plane: Option<PlaneErrorFile>,
}

/// [`ModelErrorFile::plane`]: the three axes' terms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlaneErrorFile {
    /// Across the base's vertical plane through the drone.
    pub lateral: LengthErrorFile,
    /// Along it, horizontal.
    pub radial: LengthErrorFile,
    /// Vertical.
    pub vertical: LengthErrorFile,
}

/// One axis's std `floor_m + per_length · L`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LengthErrorFile {
    /// Length-independent part (m, ≥ 0).
    pub floor_m: f64,
    /// Part per metre of tether (m/m, ≥ 0).
    pub per_length: f64,
}

/// Leave-one-flight-out calibration of the correction (`gp` module docs, "Calibration").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// How it was computed (free text).
    pub method: String,
    /// The gate the calibration was computed with.
    pub gate: GateFile,
    /// The shrinkage `κ ∈ [0, 1]` that multiplies the gate: version 2, the smallest of the
    /// flights' best shrinkages, capped at 1; version 3, the shrinkage of the best-covered
    /// region (`region_shrinkage[0]`).
    pub shrinkage: f64,
    /// Upper edges of the coverage-distance regions, ascending: region `r` holds
    /// `coverage_edges[r − 1] < ρ ≤ coverage_edges[r]`, the last one is open. Empty: one
    /// region.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub coverage_edges: Vec<f64>,
    /// The shrinkage of each region (one more than `coverage_edges`, non-increasing, within
    /// `[0, 1]`); empty: `shrinkage` everywhere.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub region_shrinkage: Vec<f64>,
    /// Scale of the covariance the correction adds (`diag(v + n) + (1 − λ)² μ μᵀ`), fitted
    /// so the held-out flights' mean NEES is 3; absent: 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub covariance_scale: Option<f64>,
    /// The catenary's model-error term learnt from the training residuals; absent: the
    /// configured `[estimator]` values.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_error: Option<ModelErrorFile>,
    /// What the correction leaves unexplained by tether length, learnt on the held-out
    /// flights (from version 6 per axis of the tether's plane, `plane`); it replaces the
    /// GP noise `n` in the added covariance. Absent: `n`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gp_error: Option<ModelErrorFile>,
    /// With `gp_error`: the std of the applied correction's own error as a share of the
    /// correction (`predict::CorrectionError`), learnt on the held-out flights with the
    /// plane term (version 6). Absent: 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gp_error_share_of_correction: Option<f64>,
    /// Every training flight, held out in turn.
    pub flights: Vec<CvFlight>,
}

/// How the model was trained (metadata, not used for prediction).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingMeta {
    /// Hex FNV-1a 64 hash of the training inputs and targets (as f64 bit patterns; all of
    /// [`INPUT_NAMES`], whichever inputs the model takes).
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
    /// Input names: those of an [`InputKind`] (the paper's seven, or all of
    /// [`INPUT_NAMES`]); they say which inputs the model takes.
    pub input_names: Vec<String>,
    /// Input normalisation: `x_n = (x − input_mean) / input_scale` (one per input).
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
    /// The estimator whose residuals the model learnt (`"closed_form"`, `"fused"`); it
    /// corrects that estimate only (a run with another refuses it,
    /// [`GpError::BaseEstimator`]). Written from version 4 on; absent: the closed form.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_estimator: Option<Solver>,
    /// Leave-one-flight-out calibration; required from version 2 on (version 1: absent,
    /// shrinkage 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationFile>,
    /// Time constant of the moving average the motion inputs' rates were made with (s,
    /// `estimator::motion`); written from version 7 on for a motion model. Absent: 0.5 s,
    /// the only one before ([`crate::estimator::motion::LEGACY_RATE_TIME_CONSTANT_S`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion_rate_time_constant_s: Option<f64>,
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

impl ModelFile {
    /// The inputs the file's `input_names` say it takes (by their number; the names are
    /// checked at load), `None` for a count tetherloc does not read.
    pub fn input_kind(&self) -> Option<InputKind> {
        InputKind::of_dim(self.input_names.len())
    }

    /// Parses JSON text and checks its header (format, version, input count); `name` is
    /// used in messages. The values are checked when the model is built from it
    /// (`GpModel::from_file`).
    pub fn from_json(text: &str, name: &str) -> Result<ModelFile, GpError> {
        let parse_err = |e: serde_json::Error| GpError::Parse {
            name: name.to_string(),
            message: e.to_string(),
        };
        // One full parse; the header alone is parsed only when that fails, to report a
        // wrong format, version or input count rather than the first field that differs.
        // A file that parses fully has a header that parses, with the same values.
        match serde_json::from_str::<ModelFile>(text) {
            Ok(file) => {
                check_header(
                    Some(&file.format),
                    Some(file.version),
                    Some(&file.input_names),
                    name,
                )?;
                Ok(file)
            }
            Err(full) => {
                let h: Header = serde_json::from_str(text).map_err(parse_err)?;
                check_header(h.format.as_ref(), h.version, h.input_names.as_ref(), name)?;
                Err(parse_err(full))
            }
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
        if InputKind::of_dim(names.len()).is_none() {
            return Err(GpError::InputDim {
                name: name.to_string(),
                found: names.len(),
            });
        }
    }
    Ok(())
}

/// The full input vector ([`INPUT_NAMES`]) from a catenary position, its measurement and
/// the tether's rates at that sample: the one definition training and prediction share.
/// A paper model ignores the rates ([`INPUT_DIM`]).
pub fn input_vector(p: &Vector3<f64>, m: &TetherMeasurement, r: &MotionRates) -> [f64; INPUT_DIM] {
    [
        p.x,
        p.y,
        p.z,
        m.alpha_o_rad,
        m.beta_o_rad,
        m.beta_d_rad,
        m.length_m,
        r.alpha_o_rad_s,
        r.beta_o_rad_s,
        r.beta_d_rad_s,
        r.length_m_s,
    ]
}

/// Field checks that name the file and the field (`outputs[1].lengthscales[3]`).
pub(super) struct Check<'a> {
    /// File name (or `<memory>`), for messages.
    pub(super) name: &'a str,
}

impl Check<'_> {
    pub(super) fn invalid(&self, field: impl Into<String>, message: impl Into<String>) -> GpError {
        GpError::Invalid {
            name: self.name.to_string(),
            field: field.into(),
            message: message.into(),
        }
    }
    pub(super) fn finite(&self, field: &str, x: f64) -> Result<f64, GpError> {
        if x.is_finite() {
            Ok(x)
        } else {
            Err(self.invalid(field, format!("must be finite, got {x}")))
        }
    }
    pub(super) fn positive(&self, field: &str, x: f64) -> Result<f64, GpError> {
        if self.finite(field, x)? > 0.0 {
            Ok(x)
        } else {
            Err(self.invalid(field, format!("must be > 0, got {x}")))
        }
    }
    pub(super) fn nonneg(&self, field: &str, x: f64) -> Result<f64, GpError> {
        if self.finite(field, x)? >= 0.0 {
            Ok(x)
        } else {
            Err(self.invalid(field, format!("must be >= 0, got {x}")))
        }
    }
    /// Whether `v` has `len` entries, all finite (the test [`Check::vector`] makes,
    /// without building field names: a model has ~10⁵ numbers).
    pub(super) fn is_finite_vector(v: &[f64], len: usize) -> bool {
        v.len() == len && v.iter().all(|x| x.is_finite())
    }
    pub(super) fn vector(&self, field: &str, v: &[f64], len: usize) -> Result<(), GpError> {
        if v.len() != len {
            return Err(self.invalid(field, format!("has {} entries, expected {len}", v.len())));
        }
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(self.invalid(format!("{field}[{i}]"), format!("must be finite, got {x}")));
        }
        Ok(())
    }
    /// [`Check::rows`] with each row padded with zeros to `padded` entries (a model's
    /// `width` inputs in the [`INPUT_DIM`]-wide vectors).
    pub(super) fn rows_padded(
        &self,
        field: &str,
        rows: &[Vec<f64>],
        width: usize,
        padded: usize,
    ) -> Result<Vec<f64>, GpError> {
        let flat = self.rows(field, rows, width)?;
        if width == padded {
            return Ok(flat);
        }
        let mut out = Vec::with_capacity(rows.len() * padded);
        for r in flat.chunks_exact(width.max(1)) {
            out.extend_from_slice(r);
            out.resize(out.len() + padded - width, 0.0);
        }
        Ok(out)
    }
    pub(super) fn rows(
        &self,
        field: &str,
        rows: &[Vec<f64>],
        width: usize,
    ) -> Result<Vec<f64>, GpError> {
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

/// A random but valid model of the paper's inputs with `m` inducing points per output
/// (benchmarks and tests).
pub fn synthetic_model(m: usize, seed: u64, kind: KernelKind) -> ModelFile {
    synthetic_model_with(m, seed, kind, InputKind::Paper)
}

/// [`synthetic_model`] taking the `inputs`.
pub fn synthetic_model_with(m: usize, seed: u64, kind: KernelKind, inputs: InputKind) -> ModelFile {
    let dim = inputs.dim();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let outputs = ["x", "y", "z"]
        .iter()
        .map(|name| OutputFile {
            name: name.to_string(),
            output_mean: rng.random_range(-0.05..0.05),
            output_scale: rng.random_range(0.01..0.1),
            kernel: kind,
            variance: rng.random_range(0.5..2.0),
            lengthscales: (0..dim).map(|_| rng.random_range(0.5..3.0)).collect(),
            mean_constant: rng.random_range(-0.1..0.1),
            noise_variance: 0.01,
            jitter: 1e-6,
            predictive_jitter: 0.0,
            inducing: (0..m)
                .map(|_| (0..dim).map(|_| rng.random_range(-2.0..2.0)).collect())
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
        input_names: inputs.names().iter().map(|s| s.to_string()).collect(),
        input_mean: [0.0, 0.0, 3.0, 0.0, 0.8, 1.0, 5.0, 0.0, 0.0, 0.0, 0.0][..dim].to_vec(),
        input_scale: [2.0, 2.0, 1.0, 1.5, 0.2, 0.2, 1.0, 0.1, 0.02, 0.05, 0.1][..dim].to_vec(),
        outputs,
        coverage: Some(CoverageFile {
            centres: vec![vec![0.0; dim]],
            radii: vec![3.0],
        }),
        gravity_mps2: Some(EARTH_GRAVITY_MPS2),
        // The default estimator, so a synthetic model applies with the default config.
        base_estimator: Some(Solver::default()),
        calibration: Some(CalibrationFile {
            method: "none (synthetic model)".into(),
            gate: GateFile {
                s_min_m: 0.015,
                s_max_m: 0.065,
                coverage_margin: 0.5,
            },
            shrinkage: 1.0,
            coverage_edges: Vec::new(),
            region_shrinkage: Vec::new(),
            covariance_scale: None,
            model_error: None,
            gp_error: None,
            gp_error_share_of_correction: None,
            flights: Vec::new(),
        }),
        motion_rate_time_constant_s: (inputs == InputKind::Motion)
            .then_some(crate::estimator::motion::RATE_TIME_CONSTANT_S),
        training: TrainingMeta::default(),
    }
}
