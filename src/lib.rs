//! tetherloc: localisation of a tethered drone from its tether (closed-form catenary,
//! analytic covariance, variance-gated sparse-GP residual correction) for PX4's EKF2.
//!
//! The modules follow the way of one sample:
//! - [`sensors`]: pure decoders of the raw inputs (TMS frames, ADS1115 words) and their
//!   calibration;
//! - [`estimator`]: the pure pipeline — sample → catenary → covariance → GP → NED;
//! - [`gp`]: the sparse-GP residual corrector, its model file and its training;
//! - [`flightlog`]: log format v1, the offline source and sink;
//! - [`eval`]: accuracy and consistency metrics, SVG and Markdown reports;
//! - [`sim`]: the tether simulator and the pure part of the PX4 SITL coupling;
//! - [`daemon`]: the tokio runtime — sources, the MAVLink link, sinks;
//! - [`config`]: `config.toml`, raw and validated, every section;
//! - [`cli`]: one file per subcommand (the only place with clap and anyhow).

pub mod cli;
pub mod config;
pub mod daemon;
pub mod estimator;
pub mod eval;
pub mod flightlog;
pub mod gp;
pub mod sensors;
pub mod sim;
