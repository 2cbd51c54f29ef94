//! Where a model comes from a file and goes into the pipeline: [`load_model`] (the one
//! read of a model file in `gp`), [`GpCorrector::load`], and the pipeline set-up that
//! `evaluate`, `replay` and the daemon share ([`pipeline_and_use`]): the model named on
//! the command line or in `[gp] model`, refused by gravity, by its base estimator or on
//! error as `[gp] fallback` says, with a warning when its no-harm calibration does not
//! hold. Errors are typed
//! ([`GpLoadError`]); the callers add the key or the context.

use crate::config::gp::Fallback;
use crate::config::Config;
use crate::estimator::pipeline::Pipeline;
use crate::gp::corrector::GpCorrector;
use crate::gp::model::{is_valid_gravity, GpError};
use crate::gp::predict::{Gate, GpModel};
use std::path::Path;

/// Reads, validates and factorises a model file of at most `max_bytes` (`[gp]
/// max_model_bytes`): a larger one is refused before anything is parsed, by its size and
/// by reading no more than the cap (a file that grows, or a device, is no way around it).
pub fn load_model(path: &Path, max_bytes: u64) -> Result<GpModel, GpError> {
    use std::io::Read;
    let io = |source| GpError::Io {
        path: path.to_path_buf(),
        source,
    };
    let too_large = |bytes| GpError::TooLarge {
        path: path.to_path_buf(),
        bytes,
        max_bytes,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    if len > max_bytes {
        return Err(too_large(len));
    }
    let mut bytes = Vec::new();
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > max_bytes {
        return Err(too_large(bytes.len() as u64));
    }
    let text = String::from_utf8(bytes).map_err(|e| GpError::Parse {
        name: path.display().to_string(),
        message: format!("not UTF-8: {e}"),
    })?;
    GpModel::from_json(&text, &path.display().to_string())
}

impl GpCorrector {
    /// Loads `path` (at most the default `[gp] max_model_bytes`), refuses it when it was
    /// trained at another gravity than `gravity_mps2`, and wraps it as
    /// [`GpCorrector::new`] does. Its base estimator is checked where it meets a pipeline
    /// ([`pipeline_and_use`]; [`GpModel::check_base_estimator`]).
    pub fn load(path: &Path, gate: Gate, gravity_mps2: f64) -> Result<GpCorrector, GpError> {
        let model = load_model(path, crate::config::gp::DEFAULT_MAX_MODEL_BYTES)?;
        model.check_gravity(gravity_mps2, &path.display().to_string())?;
        Ok(GpCorrector::new(model, gate))
    }
}

/// Why the pipeline could not be set up with its GP.
#[derive(Debug, thiserror::Error)]
pub enum GpLoadError {
    /// The model could not be read, is invalid, or was trained at another gravity (and
    /// was named on the command line, or `fallback = "fail"`).
    #[error(transparent)]
    Model(#[from] GpError),
    /// The run's gravity (`--gravity`) is not a gravity.
    #[error("--gravity must be within (0, 100] m/s², got {gravity_mps2}")]
    Gravity {
        /// The value given (m/s²).
        gravity_mps2: f64,
    },
}

/// `--gravity` must be a gravity (the `[gp] gravity_mps2` range).
pub fn check_gravity_arg(g: f64) -> Result<(), GpLoadError> {
    if !is_valid_gravity(g) {
        return Err(GpLoadError::Gravity { gravity_mps2: g });
    }
    Ok(())
}

/// Whether estimates carry the GP correction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GpUse {
    /// No model configured: catenary-only by configuration.
    #[default]
    Off,
    /// The model is loaded; each estimate's gate λ says how much of it was applied.
    On,
    /// The configured model was refused at start (`fallback = "catenary_only"`): every
    /// estimate is catenary-only, and says so.
    Refused,
}

impl GpUse {
    /// Name in status lines and JSON: `off`, `on`, `refused`.
    pub fn as_str(&self) -> &'static str {
        match self {
            GpUse::Off => "off",
            GpUse::On => "on",
            GpUse::Refused => "refused",
        }
    }
}

/// The pipeline for `evaluate` / `replay`: with the model given on the command line (an
/// error if it cannot be loaded), else with `[gp] model` from the config (falling back
/// to catenary-only with a warning when `fallback = "catenary_only"`), else without GP.
/// See [`pipeline_and_use`] (the daemon's, which also says whether the GP is used).
pub fn pipeline_with_model(
    cfg: &Config,
    model: Option<&Path>,
    gravity_mps2: Option<f64>,
) -> Result<Pipeline, GpLoadError> {
    Ok(pipeline_and_use(cfg, model, gravity_mps2)?.0)
}

/// The pipeline and whether its GP is used.
///
/// A model trained at another gravity than `gravity_mps2` (`--gravity`, else `[gp]
/// gravity_mps2`) is not broken but does not apply: it follows `fallback` in both cases.
/// A model trained on the residuals of another estimator than `[estimator] solver`
/// ([`GpError::BaseEstimator`]) does not apply either: named on the command line, or
/// with `fallback = "fail"`, it is an error; named in `[gp] model` with `fallback =
/// "catenary_only"`, the run goes on without it, with a warning. The pipeline's estimator
/// is always the configured one: a model never switches it.
/// A model without calibration (version 1), or calibrated with other gate thresholds
/// than the configured ones, is used with a warning. A model with a learnt catenary
/// model-error term replaces the configured one (`[estimator] model_error_m`,
/// `model_error_per_m`) for the catenary-only covariance.
pub fn pipeline_and_use(
    cfg: &Config,
    model: Option<&Path>,
    gravity_mps2: Option<f64>,
) -> Result<(Pipeline, GpUse), GpLoadError> {
    let mut pipe = Pipeline::new(cfg.pipeline);
    let gate = cfg.gp.gate;
    let gravity = gravity_mps2.unwrap_or(cfg.gp.gravity_mps2);
    check_gravity_arg(gravity)?;
    // The consistency monitor's tension check weighs the tether at the flight's gravity.
    pipe.params.monitor.gravity_mps2 = gravity;
    let (path, explicit) = match (model, &cfg.gp.model) {
        (Some(p), _) => (p, true),
        (None, Some(p)) => (p.as_path(), false),
        (None, None) => return Ok((pipe, GpUse::Off)),
    };
    let loaded = match load_model(path, cfg.gp.max_model_bytes) {
        Ok(m) => m,
        Err(e) if !explicit && cfg.gp.fallback == Fallback::CatenaryOnly => {
            tracing::warn!("GP model refused, running catenary-only: {e}");
            return Ok((pipe, GpUse::Refused));
        }
        Err(e) => return Err(e.into()),
    };
    // A model of other inputs than `[gp] inputs` asks for is refused like one of another
    // gravity: valid, but not the one configured.
    let checked = loaded
        .check_gravity(gravity, &path.display().to_string())
        .and_then(|()| match cfg.gp.inputs {
            Some(k) => loaded.check_inputs(k, &path.display().to_string()),
            None => Ok(()),
        });
    if let Err(e) = checked {
        if cfg.gp.fallback == Fallback::Fail {
            return Err(e.into());
        }
        tracing::warn!("GP model refused, running catenary-only: {e}");
        return Ok((pipe, GpUse::Refused));
    }
    // The correction is of the error of the estimate it was trained on.
    if let Err(e) =
        loaded.check_base_estimator(pipe.params.fusion.solver, &path.display().to_string())
    {
        if explicit || cfg.gp.fallback == Fallback::Fail {
            return Err(e.into());
        }
        tracing::warn!("GP model refused, running catenary-only: {e}");
        return Ok((pipe, GpUse::Refused));
    }
    tracing::info!(
        "{}: GP inputs \"{}\" ({})",
        path.display(),
        loaded.inputs().as_str(),
        loaded.inputs().names().join(", ")
    );
    // The catenary-only covariance uses the model-error term learnt with the model (the
    // configured `[estimator]` values otherwise).
    if let Some(me) = loaded.model_error() {
        tracing::info!(
            "{}: catenary model error learnt in training: {me} (replaces [estimator] model_error_m, model_error_per_m)",
            path.display(),
        );
        pipe.params.model_error = me;
    }
    match loaded.calibrated_gate() {
        None => tracing::warn!(
            "{}: model has no leave-one-flight-out calibration (format version 1): no-harm shrinkage not applied; retrain with this tetherloc",
            path.display()
        ),
        Some(g) if !g.same_thresholds(&gate) => tracing::warn!(
            "{}: model was calibrated with gate s_min {} m, s_max {} m, coverage margin {}; the configured gate differs, so its no-harm calibration does not hold",
            path.display(),
            g.s_min_m,
            g.s_max_m,
            g.coverage_margin
        ),
        Some(_) => {}
    }
    pipe.corrector = Some(Box::new(GpCorrector::new(loaded, gate)));
    Ok((pipe, GpUse::On))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gravity_argument_must_be_a_gravity() {
        assert!(check_gravity_arg(9.81).is_ok() && check_gravity_arg(100.0).is_ok());
        for g in [0.0, -9.81, 100.5, f64::NAN, f64::INFINITY] {
            let e = check_gravity_arg(g).unwrap_err().to_string();
            assert_eq!(
                e,
                format!("--gravity must be within (0, 100] m/s², got {g}")
            );
        }
    }
}
