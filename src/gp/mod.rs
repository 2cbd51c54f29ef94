//! Sparse-GP residual correction (paper section III-C): the model file, prediction, the
//! gate, the pipeline's corrector, and training. Pure: no clock, and no file I/O except in
//! [`load`] ([`load::load_model`] is the one function that reads a model file).
//!
//! The files, in the order a model goes through them:
//!
//! * [`model`]: the model file (format, versions, inputs, validation helpers, errors);
//! * `simd` (private): the AVX2/FMA kernel vector and quadratic form, with portable
//!   fallbacks;
//! * `factors` (private): one output's factors, computed once at load;
//! * [`predict`]: the loaded model ([`predict::GpModel`]), its prediction and the gate;
//! * [`corrector`]: the GP as the pipeline's residual corrector;
//! * [`load`]: model file → pipeline, with the configured fallback;
//! * [`train`]: logs' residuals → a model file, with its calibration.
//!
//! A model predicts the catenary's residual `gt − catenary` (base frame, m) from the
//! input `[x, y, z, alpha_o, beta_o, beta_d, L]` (the paper's, [`model::InputKind::Paper`])
//! or those and the tether's smoothed rates of `alpha_o`, `beta_o`, `beta_d`, `L`
//! ([`model::InputKind::Motion`], `estimator::motion`; the file's `input_names` say which)
//! with three independent sparse
//! variational GPs (one per axis), each with its own ARD kernel (squared exponential or
//! Matérn 5/2), constant mean, inducing points and whitened variational distribution
//! `q(v) = N(m, S)`, `S = L_S L_Sᵀ`, `u = L v`, `L = chol(K_uu + jitter·I)` (GPyTorch's
//! convention). In normalised units (`x_n = (x − input_mean)/input_scale`,
//! `y = output_mean + output_scale·f`), for a test input with `k = k(Z, x_n)`:
//!
//! * mean `c + kᵀ L⁻ᵀ m`,
//! * latent variance `k(x, x) + predictive_jitter − kᵀ Q k` with `Q = L⁻ᵀ (I − S) L⁻¹`.
//!
//! `L⁻ᵀ m` and `Q` are computed once at load ([`predict::GpModel::from_file`]), so a
//! prediction is one kernel vector and one packed quadratic form per axis
//! ([`predict::GpModel::predict`]); the textbook per-sample triangular solve is kept as
//! [`predict::GpModel::predict_naive`] for tests and the benchmark.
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
//! twice the median radius; see [`train::kmeans::coverage_map`]). The coverage distance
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
//! flight is predicted and gated. Per flight and coverage region (bands of `ρ`), with
//! `a = Σ λ eᵀμ` and `b = Σ λ²|μ|²` (e the true residual), the squared error under a
//! shrinkage `κ_r` per region is `Σ|e|² + Σ_r (κ_r² b − 2κ_r a)`. The model's shrinkage
//! per region is non-increasing in `ρ` and minimises the pooled held-out error subject to
//! every held-out flight being no worse ([`train::calibration::regional_shrinkage`]): an
//! atypical flight at the edge of the training set lowers the shrinkage where it is
//! extrapolation, not everywhere. It is stored in the file with the per-flight table, the
//! correction's learnt error ([`predict::CorrectionError`]) and the catenary's learnt
//! model-error term, and multiplies the gate: `λ = κ(ρ)·λ_σ·λ_cov`. A model also records
//! the gravity it was trained at; a run at another gravity refuses it
//! ([`predict::GpModel::check_gravity`]).

pub mod corrector;
mod factors;
pub mod load;
pub mod model;
pub mod predict;
mod simd;
pub mod train;

// The names the other rooms and the integration tests use; inside `gp` every file imports
// from the file that defines the item, never from here.
pub use corrector::GpCorrector;
pub use load::load_model;
pub use model::{synthetic_model, GpError, KernelKind, ModelFile, INPUT_DIM};
pub use predict::{Gate, GpModel, PredictPath, Prediction};
