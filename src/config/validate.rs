//! The one key validator every configuration section uses: each check names the file
//! and the dotted key (`sensors.sigma_beta_o_rad`), so a typo or a value out of range is
//! one clear line, whichever section it is in.

use std::path::{Path, PathBuf};

/// A configuration error: which file, which key, what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: {source}")]
    Io {
        /// Path of the file.
        file: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML is malformed, or a key is unknown or of the wrong type.
    #[error("{file}: {message}")]
    Parse {
        /// Path of the file.
        file: PathBuf,
        /// The parser's message (names the key, line and column).
        message: String,
    },
    /// A value is out of its valid range.
    #[error("{file}: key `{key}`: {message}")]
    Invalid {
        /// Path of the file.
        file: PathBuf,
        /// Dotted key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

/// Checks values of one file, naming the key (with the section's prefix) in every error.
#[derive(Debug, Clone, Copy)]
pub struct Validator<'a> {
    /// The configuration file (for the message).
    file: &'a Path,
    /// The section, prepended to every key with a dot (`""` at the top level).
    section: &'a str,
}

impl<'a> Validator<'a> {
    /// A validator for keys of `file` (keys are given in full).
    pub fn new(file: &'a Path) -> Self {
        Self { file, section: "" }
    }
    /// A validator whose keys are relative to `section` (`sim` → `sim.tether.segments`).
    pub fn section(&self, section: &'a str) -> Self {
        Self {
            file: self.file,
            section,
        }
    }
    /// The file being validated.
    pub fn file(&self) -> &'a Path {
        self.file
    }
    /// An error for `key`.
    pub fn invalid(&self, key: &str, message: impl Into<String>) -> ConfigError {
        let key = if self.section.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.section)
        };
        ConfigError::Invalid {
            file: self.file.to_path_buf(),
            key,
            message: message.into(),
        }
    }
    /// `x` if it is finite.
    pub fn finite(&self, key: &str, x: f64) -> Result<f64, ConfigError> {
        if x.is_finite() {
            Ok(x)
        } else {
            Err(self.invalid(key, format!("must be a finite number, got {x}")))
        }
    }
    /// `x` if it is finite and > 0.
    pub fn positive(&self, key: &str, x: f64) -> Result<f64, ConfigError> {
        if self.finite(key, x)? > 0.0 {
            Ok(x)
        } else {
            Err(self.invalid(key, format!("must be > 0, got {x}")))
        }
    }
    /// `x` if it is finite, > 0 and at most `hi`.
    pub fn positive_max(&self, key: &str, x: f64, hi: f64) -> Result<f64, ConfigError> {
        if x.is_finite() && x > 0.0 && x <= hi {
            Ok(x)
        } else {
            Err(self.invalid(key, format!("must be > 0 and <= {hi}, got {x}")))
        }
    }
    /// `x` if it is finite and its magnitude within `[lo, hi]` (a non-zero scale of
    /// either sign, e.g. counts per metre).
    pub fn magnitude(&self, key: &str, x: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if x.is_finite() && (lo..=hi).contains(&x.abs()) {
            Ok(x)
        } else {
            Err(self.invalid(
                key,
                format!("its magnitude must be within [{lo}, {hi}], got {x}"),
            ))
        }
    }
    /// `x` if it is finite and within `[lo, hi]`.
    pub fn range(&self, key: &str, x: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if x.is_finite() && (lo..=hi).contains(&x) {
            Ok(x)
        } else {
            Err(self.invalid(key, format!("must be within [{lo}, {hi}], got {x}")))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_names_file_section_and_key() {
        let v = Validator::new(Path::new("t.toml"));
        assert_eq!(
            v.range("a.b", 2.0, 0.0, 1.0).unwrap_err().to_string(),
            "t.toml: key `a.b`: must be within [0, 1], got 2"
        );
        let s = v.section("sim");
        assert_eq!(
            s.positive_max("winch.lowpass_hz", 0.0, 1000.0)
                .unwrap_err()
                .to_string(),
            "t.toml: key `sim.winch.lowpass_hz`: must be > 0 and <= 1000, got 0"
        );
        assert!(s.finite("x", f64::NAN).is_err());
        assert!(v.positive("x", -0.0).is_err());
        assert_eq!(v.range("x", 1.0, 0.0, 1.0).unwrap(), 1.0);
        assert_eq!(v.magnitude("x", -2.0, 1.0, 3.0).unwrap(), -2.0);
        assert!(v.magnitude("x", 0.5, 1.0, 3.0).is_err());
        assert!(v.magnitude("x", f64::INFINITY, 1.0, f64::MAX).is_err());
    }
}
