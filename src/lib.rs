//! tetherloc: localisation of a tethered drone from its tether (closed-form catenary,
//! analytic covariance, variance-gated sparse-GP residual correction) for PX4's EKF2.
//!
//! Pure math modules (`catenary`, `frames`, `pipeline`, `eval`) do no I/O and read no
//! clock; `log` and `config` parse files; `cli` holds the offline subcommands.

pub mod adc;
pub mod bench;
pub mod catenary;
pub mod cli;
pub mod config;
pub mod daemon;
pub mod eval;
pub mod frames;
pub mod gp;
pub mod gp_cli;
pub mod gp_train;
pub mod log;
pub mod mavlink_out;
pub mod pipeline;
pub mod report;
pub mod sim;
pub mod sitl;
pub mod tms;
