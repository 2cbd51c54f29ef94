//! `tetherloc sitl`: the command line of the PX4 SITL link. [`SitlArgs`] are checked into
//! the pure [`SitlOptions`] of the tether simulator (`crate::sim::sitl`) and become the
//! daemon's [`RunArgs`] with a SITL source, so the link, timesync, rates and stale-data
//! rules are those of `tetherloc run`. With `--truth FILE -o LOG` the same coupling runs
//! offline on a recorded PX4 truth (from a SITL flight's ULog) and writes the tether's
//! readings as a flight log, for `replay` and `evaluate`.

use crate::cli::run::RunArgs;
use crate::cli::sim::FlightArgs;
use crate::config::Config;
use crate::daemon::runtime::DaemonError;
use crate::flightlog::LogWriter;
use crate::sim::sitl::{GroundTruth, SitlOptions, SitlTether, Skip, UsedTruth};
use anyhow::Context;
use nalgebra::Vector3;
use std::io::{BufRead, BufReader};
use std::path::Path;

/// `tetherloc sitl` options.
#[derive(Debug, Clone, clap::Args)]
pub struct SitlArgs {
    /// MAVLink address of PX4 SITL's onboard link (SIH: udpin:0.0.0.0:14540).
    #[arg(long, value_name = "ADDR", required_unless_present = "truth")]
    pub px4: Option<String>,
    /// Offline instead: PX4's recorded true states, a CSV of `t_s,n_m,e_m,d_m,vn_mps,
    /// ve_mps,vd_mps,qw,qx,qy,qz[,arrival_s]` (local NED, attitude body FRD → NED;
    /// `sitl/ulog_truth.py` writes it from a ULog, `--record-truth` from a live flight),
    /// through the same coupling into a flight log (`-o`).
    #[arg(long, value_name = "CSV", conflicts_with_all = ["px4", "trace"], requires = "output")]
    pub truth: Option<std::path::PathBuf>,
    /// The flight log written from `--truth` (format v1, with the truth in `gt_*`).
    #[arg(short = 'o', long, value_name = "LOG")]
    pub output: Option<std::path::PathBuf>,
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
    #[arg(long, default_value_t = crate::sim::sitl::DEFAULT_SMOOTHING_S, value_name = "S")]
    pub smoothing: f64,
    /// Stop after this many seconds of PX4 time from its first true state (of arrival
    /// time when PX4 does not stamp its states, as v1.16 does not).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Also write every estimate, with the truth, as one JSON line to FILE.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<std::path::PathBuf>,
    /// Also write every true state the tether used, on the clock it used, as a CSV that
    /// `--truth` reads: the live coupling replayed offline, input for input.
    #[arg(long, value_name = "CSV", conflicts_with = "truth")]
    pub record_truth: Option<std::path::PathBuf>,
}

impl SitlArgs {
    /// The checked options.
    pub fn options(&self) -> Result<SitlOptions, String> {
        if let Some(px4) = &self.px4 {
            crate::config::daemon::check_address(px4).map_err(|e| format!("--px4 {px4}: {e}"))?;
        }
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
        let px4 = self.px4.clone().ok_or("--px4 ADDR is required")?;
        Ok(RunArgs {
            mavlink: Some(px4),
            duration: self.duration,
            trace: self.trace.clone(),
            sitl: Some(self.options()?),
            sitl_record_truth: self.record_truth.clone(),
            ..Default::default()
        })
    }
}

/// `tetherloc sitl`: the options checked, then the daemon with the SITL source (or, with
/// `--truth`, the coupling offline).
pub fn run(args: &SitlArgs, cfg: Config) -> anyhow::Result<()> {
    if let (Some(truth), Some(out)) = (&args.truth, &args.output) {
        let opts = args.options().map_err(DaemonError::Usage)?;
        return offline(&opts, &cfg, truth, out, args.duration);
    }
    let run_args = args.run_args().map_err(DaemonError::Usage)?;
    crate::cli::run::run(&run_args, cfg)?;
    Ok(())
}

/// Parses one line of a `--truth` CSV.
fn truth_row(line: &str) -> Option<GroundTruth> {
    UsedTruth::parse_csv(line)?.ground_truth()
}

/// Drives the SITL coupling with a recorded truth and writes the tether's readings.
fn offline(
    opts: &SitlOptions,
    cfg: &Config,
    truth: &Path,
    out: &Path,
    duration_s: Option<f64>,
) -> anyhow::Result<()> {
    let file =
        std::fs::File::open(truth).with_context(|| format!("cannot read {}", truth.display()))?;
    let mut tether = SitlTether::new(opts, &cfg.sim, cfg.pipeline.frame, duration_s);
    let f =
        std::fs::File::create(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut w = LogWriter::new(std::io::BufWriter::new(f))?;
    let (mut rows, mut skipped, mut overpull) = (0usize, 0usize, 0usize);
    for (k, line) in BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("cannot read {}", truth.display()))?;
        let Some(g) = truth_row(&line) else {
            if k == 0 || line.trim().is_empty() {
                continue; // a header, or a blank line
            }
            anyhow::bail!(
                "{}:{}: expected 11 numbers t_s,n,e,d,vn,ve,vd,qw,qx,qy,qz (and an optional arrival_s) with a unit quaternion",
                truth.display(),
                k + 1
            );
        };
        match tether.step(&g) {
            Ok(row) => {
                w.write(&row)?;
                rows += 1;
                overpull += usize::from(tether.overpull().is_some());
            }
            Err(Skip::Done) => break,
            // Recorded states are stamped: never NoClock.
            Err(Skip::NotNewer | Skip::NoClock) => skipped += 1,
        }
    }
    w.finish()?;
    tracing::info!(
        "{}: {rows} rows from {} ({skipped} states not newer than the last skipped; {overpull} steps with the tether pulling harder than a vehicle could resist)",
        out.display(),
        truth.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_are_checked() {
        let mut a = SitlArgs {
            px4: Some("udpin:0.0.0.0:14540".into()),
            truth: None,
            output: None,
            seed: 0,
            gravity: 9.81,
            attach: vec![0.0, 0.0],
            smoothing: 0.2,
            duration: None,
            trace: None,
            record_truth: None,
        };
        assert!(a.options().unwrap_err().contains("--attach"));
        a.px4 = Some("bogus:1".into());
        assert!(a.options().unwrap_err().contains("--px4 bogus:1"));
        a.px4 = Some("udpin:0.0.0.0:14540".into());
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
