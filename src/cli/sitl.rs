//! `tetherloc sitl`: the command line of the PX4 SITL link. [`SitlArgs`] are checked into
//! the pure [`SitlOptions`] of the tether simulator (`crate::sim::sitl`) and become the
//! daemon's [`RunArgs`] with a SITL source, so the link, timesync, rates and stale-data
//! rules are those of `tetherloc run`.

use crate::cli::run::RunArgs;
use crate::cli::sim::FlightArgs;
use crate::config::Config;
use crate::daemon::runtime::{DaemonError, RunSummary};
use crate::sim::sitl::SitlOptions;
use nalgebra::Vector3;

/// `tetherloc sitl` options.
#[derive(Debug, Clone, clap::Args)]
pub struct SitlArgs {
    /// MAVLink address of PX4 SITL's onboard link (SIH: udpin:0.0.0.0:14540).
    #[arg(long, value_name = "ADDR")]
    pub px4: String,
    /// Seed of the tether simulator (sensor noise, friction, yaw).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Gravity of the tether (m/s²): Earth 9.81, Mars 3.71, Moon 1.62.
    #[arg(long, default_value_t = 9.81)]
    pub gravity: f64,
    /// Tether attachment point in body FRD (m), as PX4's EKF2_EV_POS_X/Y/Z.
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], allow_hyphen_values = true,
          default_values_t = [0.0, 0.0, 0.10])]
    pub attach: Vec<f64>,
    /// Time constant smoothing PX4's 1.1 cm position quantisation (s).
    #[arg(long, default_value_t = 0.2, value_name = "S")]
    pub smoothing: f64,
    /// Stop after this many seconds of PX4 time from its first true state (of arrival
    /// time when PX4 does not stamp its states, as v1.16 does not).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Also write every estimate, with the truth, as one JSON line to FILE.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<std::path::PathBuf>,
}

impl SitlArgs {
    /// The checked options.
    pub fn options(&self) -> Result<SitlOptions, String> {
        crate::config::daemon::check_address(&self.px4)
            .map_err(|e| format!("--px4 {}: {e}", self.px4))?;
        let a = &self.attach;
        if a.len() != 3 || !a.iter().all(|v| v.is_finite() && v.abs() <= 2.0) {
            return Err(format!(
                "--attach takes three offsets within ±2 m, got {a:?}"
            ));
        }
        if !(self.smoothing.is_finite() && (0.0..=2.0).contains(&self.smoothing)) {
            return Err(format!(
                "--smoothing must be within 0..2 s, got {}",
                self.smoothing
            ));
        }
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                return Err(format!("--duration must be > 0 s, got {d}"));
            }
        }
        let flight = FlightArgs {
            gravity: self.gravity,
            seed: self.seed,
            ..Default::default()
        };
        let spec = flight.spec().map_err(|e| format!("{e:#}"))?;
        Ok(SitlOptions {
            spec,
            attach_frd_m: Vector3::new(a[0], a[1], a[2]),
            smoothing_s: self.smoothing,
        })
    }

    /// The daemon arguments that run this link.
    pub fn run_args(&self) -> Result<RunArgs, String> {
        Ok(RunArgs {
            mavlink: Some(self.px4.clone()),
            duration: self.duration,
            trace: self.trace.clone(),
            sitl: Some(self.options()?),
            ..Default::default()
        })
    }
}

/// `tetherloc sitl`: the options checked, then the daemon with the SITL source.
pub fn run(args: &SitlArgs, cfg: Config) -> Result<RunSummary, DaemonError> {
    let run_args = args.run_args().map_err(DaemonError::Usage)?;
    crate::cli::run::run(&run_args, cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_are_checked() {
        let mut a = SitlArgs {
            px4: "udpin:0.0.0.0:14540".into(),
            seed: 0,
            gravity: 9.81,
            attach: vec![0.0, 0.0],
            smoothing: 0.2,
            duration: None,
            trace: None,
        };
        assert!(a.options().unwrap_err().contains("--attach"));
        a.px4 = "bogus:1".into();
        assert!(a.options().unwrap_err().contains("--px4 bogus:1"));
        a.px4 = "udpin:0.0.0.0:14540".into();
        a.attach = vec![0.0, 0.0, 0.1];
        a.gravity = -1.0;
        assert!(a.options().is_err());
        a.gravity = 3.71;
        a.smoothing = f64::NAN;
        assert!(a.options().unwrap_err().contains("--smoothing"));
        a.smoothing = 0.0;
        a.duration = Some(0.0);
        assert!(a.options().unwrap_err().contains("--duration"));
        a.duration = None;
        assert_eq!(a.options().unwrap().spec.gravity_mps2, 3.71);
    }
}
