//! The `[gp]` configuration section: [`RawGp`] mirrors `config.toml` (every key
//! optional, `deny_unknown_fields`), [`GpConfig::from_raw`] validates it into typed values
//! or an error naming the key. Pure: the model file is not looked at here; it is read,
//! and a missing or unreadable one reported, when the model is loaded
//! (`gp::load::pipeline_and_use`).

use crate::config::validate::{ConfigError, Validator};
use crate::gp::model::{is_valid_gravity, InputKind, EARTH_GRAVITY_MPS2};
use crate::gp::predict::Gate;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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
    /// Largest model file read (bytes); a larger one is refused before it is parsed.
    pub max_model_bytes: u64,
    /// `"paper"` or `"motion"`: the inputs `train` gives a model, and the ones a loaded
    /// model must take. Absent: `train` uses `"paper"`, any model loads.
    pub inputs: Option<InputKind>,
}

/// Default `[gp] max_model_bytes`: 8 MiB, about ten times a model of 500 inducing points.
pub const DEFAULT_MAX_MODEL_BYTES: u64 = 8 << 20;
/// Bounds of `[gp] max_model_bytes`: 1 KiB to 64 MiB (the service's `MemoryMax`).
pub const MAX_MODEL_BYTES_RANGE: (u64, u64) = (1 << 10, 64 << 20);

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
            max_model_bytes: DEFAULT_MAX_MODEL_BYTES,
            inputs: None,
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
    /// Largest model file read (bytes).
    pub max_model_bytes: u64,
    /// The inputs asked for (`None`: any model; `train` uses the paper's inputs).
    pub inputs: Option<InputKind>,
}

impl Default for GpConfig {
    fn default() -> Self {
        Self::from_raw(RawGp::default(), &Validator::new(Path::new("<defaults>")))
            .expect("defaults are valid")
    }
}

impl GpConfig {
    /// Validates `[gp]`; relative model paths are resolved against the directory of the
    /// validator's file (the path only: the file system is not asked).
    pub fn from_raw(raw: RawGp, v: &Validator) -> Result<GpConfig, ConfigError> {
        let file = v.file();
        let v = v.section("gp");
        let invalid = |key: &str, message: String| v.invalid(key, message);
        // σ_GP beyond 10 m (or a margin beyond 100 clouds) gates nothing a tether covers.
        v.positive_max("s_min_m", raw.s_min_m, 10.0)?;
        v.positive_max("s_max_m", raw.s_max_m, 10.0)?;
        v.positive_max("coverage_margin", raw.coverage_margin, 100.0)?;
        if !is_valid_gravity(raw.gravity_mps2) {
            return Err(invalid(
                "gravity_mps2",
                format!("must be within (0, 100] m/s², got {}", raw.gravity_mps2),
            ));
        }
        let (lo, hi) = MAX_MODEL_BYTES_RANGE;
        v.range(
            "max_model_bytes",
            raw.max_model_bytes as f64,
            lo as f64,
            hi as f64,
        )?;
        if raw.s_max_m <= raw.s_min_m {
            return Err(invalid(
                "s_max_m",
                format!("must be > s_min_m ({}), got {}", raw.s_min_m, raw.s_max_m),
            ));
        }
        let model = raw.model.filter(|s| !s.is_empty()).map(|s| {
            let p = PathBuf::from(s);
            match file.parent() {
                Some(dir) if p.is_relative() => dir.join(p),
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
            max_model_bytes: raw.max_model_bytes,
            inputs: raw.inputs,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gp_config_validates_and_resolves() {
        let p = Path::new("cfg.toml");
        assert_eq!(
            GpConfig::from_raw(RawGp::default(), &Validator::new(p))
                .unwrap()
                .model,
            None
        );
        let raw = RawGp {
            s_max_m: 0.01,
            ..RawGp::default()
        };
        let e = GpConfig::from_raw(raw, &Validator::new(p))
            .unwrap_err()
            .to_string();
        assert!(e.contains("gp.s_max_m"), "{e}");
        let raw = RawGp {
            gravity_mps2: 0.0,
            ..RawGp::default()
        };
        let e = GpConfig::from_raw(raw, &Validator::new(p))
            .unwrap_err()
            .to_string();
        assert!(e.contains("gp.gravity_mps2"), "{e}");
    }

    #[test]
    fn relative_model_paths_resolve_against_the_config_files_directory() {
        let model = |m: &str, file: &str| {
            let raw = RawGp {
                model: Some(m.into()),
                ..RawGp::default()
            };
            GpConfig::from_raw(raw, &Validator::new(Path::new(file)))
                .unwrap()
                .model
        };
        // The directory need not exist: nothing is looked up.
        assert_eq!(
            model("m.json", "/nonexistent/etc/tetherloc.toml"),
            Some(PathBuf::from("/nonexistent/etc/m.json"))
        );
        assert_eq!(model("m.json", "cfg.toml"), Some(PathBuf::from("m.json")));
        assert_eq!(
            model("/abs/m.json", "/etc/t.toml"),
            Some(PathBuf::from("/abs/m.json"))
        );
        assert_eq!(model("", "/etc/t.toml"), None);
    }
}
