//! `tetherloc run`: the daemon's command line. [`RunArgs`] are the options as the user
//! gave them; [`RunArgs::plan`] checks them against the configuration once and derives
//! the daemon's [`Plan`] (source, sink, trace, gravity), which [`daemon::main_run`] then
//! wires. Every usage error of `run` is found here, before anything is opened.

use crate::cli::sim::FlightArgs;
use crate::config::Config;
use crate::daemon;
use crate::daemon::mavlink::{LinkParams, MocapFilter};
use crate::daemon::plan::{MocapPlan, Plan, Sink, Source};
use crate::daemon::recorder::RecordSpec;
use crate::daemon::runtime::{DaemonError, RunSummary};
use crate::daemon::sinks::Format;
use crate::daemon::sources::{Outage, RowPacing};
use crate::sim::sitl::SitlOptions;
use std::path::PathBuf;

/// Dry-run output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum FormatArg {
    /// One human-readable line per estimate.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Text => Format::Text,
            FormatArg::Json => Format::Json,
        }
    }
}

/// `tetherloc run` options.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// Use the built-in tether simulator as the sensor source (it also knows the truth).
    #[arg(long)]
    pub sim: bool,
    /// Simulator options (with --sim).
    #[command(flatten)]
    pub sim_args: FlightArgs,
    /// Replay a flight log (format v1) as the sensor source, paced by its timestamps.
    #[arg(long, value_name = "LOG", conflicts_with = "sim")]
    pub replay: Option<PathBuf>,
    /// Send nothing; print one line per estimate on standard output.
    #[arg(long)]
    pub dry_run: bool,
    /// Dry-run output format.
    #[arg(long, value_enum, default_value_t)]
    pub format: FormatArg,
    /// MAVLink address, overriding `[mavlink] address` (udpin:, udpout:, tcpout:, serial:DEV:BAUD).
    #[arg(long, value_name = "ADDR")]
    pub mavlink: Option<String>,
    /// Stop after this many seconds of source time (sim/replay).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Pace sim/replay at this multiple of real time (0 = as fast as possible).
    #[arg(long, default_value_t = 1.0, value_name = "X")]
    pub pace: f64,
    /// Simulated sensor outage START_S:LEN_S (sim/replay; repeatable).
    #[arg(long = "outage", value_name = "START:LEN")]
    pub outages: Vec<Outage>,
    /// Also write every estimate (with the truth, when known) as one JSON line to FILE.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<PathBuf>,
    /// Record every sample the estimator runs (any source) as a flight log (format v1):
    /// `replay` of it reproduces the estimates bit for bit.
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Size of one recording file (MB, 1..=100000); the next goes to FILE-2, FILE-3, ….
    #[arg(long, default_value_t = 256, value_name = "MB", requires = "record")]
    pub record_max_mb: u64,
    /// Most recording files; then recording stops (the estimates go on) (1..=10000).
    #[arg(long, default_value_t = 16, value_name = "N", requires = "record")]
    pub record_max_files: u32,
    /// The SITL link's tether simulator (set by `tetherloc sitl`, not a `run` option).
    #[arg(skip)]
    pub sitl: Option<SitlOptions>,
    /// Where the SITL link writes the true states its tether used (`tetherloc sitl
    /// --record-truth`).
    #[arg(skip)]
    pub sitl_record_truth: Option<PathBuf>,
}

impl RunArgs {
    /// The validated plan: `--mavlink` checked and applied over `[mavlink]`, `--pace`
    /// checked, SITL alone with its own source and sink, the simulator's flight checked,
    /// and a sensor source present. Pure.
    pub fn plan(&self, cfg: &Config) -> Result<Plan, DaemonError> {
        let d = &cfg.daemon;
        let mut mav = d.mavlink.clone();
        if let Some(a) = &self.mavlink {
            mav.set_address(a)
                .map_err(|e| DaemonError::Usage(format!("--mavlink {a}: {e}")))?;
        }
        if !(self.pace.is_finite() && self.pace >= 0.0) {
            return Err(DaemonError::Usage(format!(
                "--pace must be ≥ 0, got {}",
                self.pace
            )));
        }
        if self.sitl.is_some() && (self.sim || self.replay.is_some() || self.dry_run) {
            return Err(DaemonError::Usage(
                "the SITL link is its own source and sends to PX4: no --sim, --replay or --dry-run"
                    .into(),
            ));
        }
        let pacing = || RowPacing {
            speed: self.pace,
            duration_s: self.duration,
            outages: self.outages.clone(),
        };
        let source = if let Some(options) = &self.sitl {
            // The attitude comes with the simulated sensor readings.
            mav.attitude_rate_hz = 0.0;
            Source::Sitl {
                options: options.clone(),
                duration_s: self.duration,
                record_truth: self.sitl_record_truth.clone(),
            }
        } else if self.sim {
            let spec = self
                .sim_args
                .spec()
                .map_err(|e| DaemonError::Usage(format!("{e:#}")))?;
            Source::Sim {
                spec,
                pacing: pacing(),
            }
        } else if let Some(path) = &self.replay {
            Source::Replay {
                path: path.clone(),
                pacing: pacing(),
            }
        } else {
            Source::hardware(d)?
        };
        // The planet: the simulated tether's gravity with --sim / sitl, else `[gp] gravity_mps2`.
        let gravity_mps2 = match &source {
            Source::Sitl { options, .. } => Some(options.spec.gravity_mps2),
            Source::Sim { spec, .. } => Some(spec.gravity_mps2),
            Source::Replay { .. } | Source::Hardware { .. } => None,
        };
        let link =
            LinkParams::new(d, mav.clone(), cfg.pipeline.frame).with_rover(cfg.rover.as_ref());
        let mut sink = if self.dry_run {
            let hardware = matches!(source, Source::Hardware { .. });
            Sink::DryRun {
                format: self.format.into(),
                // Dry run on the real sensors: the link only brings the attitude in.
                attitude_link: hardware.then_some(link),
            }
        } else {
            Sink::Mavlink(link)
        };
        let record = match &self.record {
            Some(path) => {
                if !(1..=100_000).contains(&self.record_max_mb) {
                    return Err(DaemonError::Usage(format!(
                        "--record-max-mb must be 1..=100000, got {}",
                        self.record_max_mb
                    )));
                }
                if !(1..=10_000).contains(&self.record_max_files) {
                    return Err(DaemonError::Usage(format!(
                        "--record-max-files must be 1..=10000, got {}",
                        self.record_max_files
                    )));
                }
                Some(RecordSpec {
                    path: path.clone(),
                    max_bytes: self.record_max_mb * 1_000_000,
                    max_files: self.record_max_files,
                })
            }
            None => None,
        };
        let mocap = mocap_plan(cfg, &mav, &mut sink)?;
        Ok(Plan {
            source,
            sink,
            trace: self.trace.clone(),
            record,
            gravity_mps2,
            mocap,
        })
    }
}

/// The live mocap source of `[mocap]`, if any: on a link of its own (`[mocap] address`,
/// with `[mavlink]`'s signing rule) or on the sink's link (`mav`, as `--mavlink` left
/// it), which a dry run on the simulator or a log does not open.
fn mocap_plan(
    cfg: &Config,
    mav: &crate::config::daemon::MavlinkConfig,
    sink: &mut Sink,
) -> Result<Option<MocapPlan>, DaemonError> {
    let Some(live) = &cfg.mocap.live else {
        return Ok(None);
    };
    let filter = MocapFilter {
        message: live.message,
        sender: live.sender,
        frame: cfg.mocap.frame,
        require_signed: mav.signing.is_some(),
    };
    let listen = match &live.address {
        Some((address, link)) => {
            if *address == mav.address {
                return Err(DaemonError::Usage(format!(
                    "[mocap] address {address} is the MAVLink link's (--mavlink): leave it empty to use that link"
                )));
            }
            let mut m = mav.clone();
            m.address = address.clone();
            m.link = link.clone();
            m.peer = None;
            Some(LinkParams::new(&cfg.daemon, m, cfg.pipeline.frame))
        }
        None => {
            match sink {
                Sink::Mavlink(p)
                | Sink::DryRun {
                    attitude_link: Some(p),
                    ..
                } => p.mocap = Some(filter),
                Sink::DryRun {
                    attitude_link: None,
                    ..
                } => {
                    return Err(DaemonError::Usage(
                        "[mocap] source needs a MAVLink link, and a dry run on the simulator or a log opens none: set [mocap] address".into(),
                    ))
                }
            }
            None
        }
    };
    Ok(Some(MocapPlan {
        filter,
        max_age_s: live.max_age_s,
        listen,
    }))
}

/// `tetherloc run` (and `sitl`, through its [`RunArgs`]): the plan, then the daemon until
/// SIGTERM/SIGINT or the end of a finite source.
pub fn run(args: &RunArgs, cfg: Config) -> Result<RunSummary, DaemonError> {
    let plan = args.plan(&cfg)?;
    daemon::main_run(cfg, plan)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::sinks::Format;

    fn usage(args: &RunArgs, cfg: &Config) -> String {
        match args.plan(cfg) {
            Err(e @ DaemonError::Usage(_)) => e.to_string(),
            other => panic!("expected a usage error, got {other:?}"),
        }
    }

    fn sim() -> RunArgs {
        RunArgs {
            sim: true,
            pace: 1.0,
            ..RunArgs::default()
        }
    }

    fn sitl() -> RunArgs {
        RunArgs {
            sitl: Some(SitlOptions {
                spec: crate::sim::FlightSpec {
                    gravity_mps2: 3.71,
                    ..Default::default()
                },
                attach_frd_m: nalgebra::Vector3::new(0.0, 0.0, 0.1),
                smoothing_s: 0.2,
            }),
            mavlink: Some("udpout:127.0.0.1:14540".into()),
            duration: Some(5.0),
            pace: 1.0,
            ..RunArgs::default()
        }
    }

    #[test]
    fn sim_dry_run_prints_and_opens_no_link() {
        let cfg = Config::default();
        let a = RunArgs {
            dry_run: true,
            format: FormatArg::Json,
            duration: Some(3.0),
            outages: vec!["1:0.5".parse().unwrap()],
            ..sim()
        };
        let p = a.plan(&cfg).unwrap();
        let Source::Sim { spec, pacing } = &p.source else {
            panic!("{:?}", p.source)
        };
        assert_eq!(spec.gravity_mps2, 9.81);
        assert_eq!((pacing.speed, pacing.duration_s), (1.0, Some(3.0)));
        assert_eq!(pacing.outages.len(), 1);
        assert_eq!(
            p.sink,
            Sink::DryRun {
                format: Format::Json,
                attitude_link: None
            }
        );
        assert_eq!(p.gravity_mps2, Some(9.81));
        assert_eq!((p.source.name(), p.sink.name()), ("sim", "dry-run"));
    }

    #[test]
    fn mavlink_address_overrides_the_config_and_is_checked() {
        let cfg = Config::default();
        let a = RunArgs {
            mavlink: Some("udpout:127.0.0.1:9".into()),
            ..sim()
        };
        let Sink::Mavlink(link) = a.plan(&cfg).unwrap().sink else {
            panic!()
        };
        assert_eq!(link.mavlink.address, "udpout:127.0.0.1:9");
        assert_eq!(
            link.mavlink.attitude_rate_hz,
            cfg.daemon.mavlink.attitude_rate_hz
        );
        assert_eq!(link.output_rate_hz, cfg.daemon.output_rate_hz);
        assert_eq!(link.frame, cfg.pipeline.frame);
        let bad = RunArgs {
            mavlink: Some("nope".into()),
            ..sim()
        };
        assert!(usage(&bad, &cfg).starts_with("--mavlink nope: "));
    }

    #[test]
    fn pace_must_be_a_non_negative_number() {
        let cfg = Config::default();
        for pace in [-1.0, f64::NAN, f64::INFINITY] {
            let a = RunArgs { pace, ..sim() };
            assert!(usage(&a, &cfg).starts_with("--pace must be ≥ 0, got "));
        }
        let fast = RunArgs { pace: 0.0, ..sim() };
        assert!(fast.plan(&cfg).is_ok());
    }

    #[test]
    fn sitl_is_its_own_source_and_sends_to_px4() {
        let cfg = Config::default();
        let p = sitl().plan(&cfg).unwrap();
        let Source::Sitl { duration_s, .. } = &p.source else {
            panic!("{:?}", p.source)
        };
        assert_eq!(*duration_s, Some(5.0));
        assert_eq!(p.gravity_mps2, Some(3.71));
        let Sink::Mavlink(link) = &p.sink else {
            panic!("{:?}", p.sink)
        };
        // The attitude comes with the simulated readings: PX4's is not requested.
        assert_eq!(link.mavlink.attitude_rate_hz, 0.0);
        for other in [
            RunArgs {
                dry_run: true,
                ..sitl()
            },
            RunArgs {
                sim: true,
                ..sitl()
            },
            RunArgs {
                replay: Some("x.csv".into()),
                ..sitl()
            },
        ] {
            assert!(usage(&other, &cfg).contains("the SITL link is its own source"));
        }
    }

    #[test]
    fn replay_is_read_at_start_and_uses_the_configured_gravity() {
        let cfg = Config::default();
        let a = RunArgs {
            replay: Some("/nonexistent/flight.csv".into()),
            pace: 0.0,
            ..RunArgs::default()
        };
        let p = a.plan(&cfg).unwrap();
        assert!(matches!(&p.source, Source::Replay { path, .. } if path.ends_with("flight.csv")));
        assert_eq!(p.gravity_mps2, None);
        assert_eq!(p.sink.name(), "mavlink");
    }

    #[test]
    fn a_bad_flight_is_a_usage_error() {
        let cfg = Config::default();
        let mut a = sim();
        a.sim_args.laps = 1e6;
        assert!(usage(&a, &cfg).contains("--laps"));
    }

    #[test]
    fn hardware_needs_both_sensors_and_listens_for_the_attitude_in_a_dry_run() {
        let none = RunArgs {
            pace: 1.0,
            dry_run: true,
            ..RunArgs::default()
        };
        assert!(usage(&none, &Config::default()).starts_with("no sensor source: "));
        let text = "[sources]\ntms = true\nadc = true\n";
        let cfg = Config::parse(text, std::path::Path::new("hw.toml")).unwrap();
        let p = none.plan(&cfg).unwrap();
        assert_eq!(p.source.name(), "tms+adc+attitude");
        let Sink::DryRun {
            format: Format::Text,
            attitude_link: Some(link),
        } = &p.sink
        else {
            panic!("{:?}", p.sink)
        };
        assert_eq!(link.mavlink, cfg.daemon.mavlink);
        let send = RunArgs {
            dry_run: false,
            ..none
        };
        assert_eq!(send.plan(&cfg).unwrap().sink.name(), "mavlink");
    }

    #[test]
    fn live_mocap_rides_on_the_link_or_its_own_and_needs_one() {
        let on_link = "[mocap]\nsource = \"att_pos_mocap\"\ncomponent_id = 158\n";
        let cfg = Config::parse(on_link, std::path::Path::new("m.toml")).unwrap();
        let p = sim().plan(&cfg).unwrap();
        let m = p.mocap.unwrap();
        assert_eq!(
            (m.filter.sender, m.max_age_s, m.listen),
            ((1, 158), 0.05, None)
        );
        let Sink::Mavlink(link) = &p.sink else {
            panic!("{:?}", p.sink)
        };
        assert_eq!(
            link.mocap,
            Some(m.filter),
            "the sink's link takes the poses"
        );
        // A dry run on the simulator opens no link: the mocap needs its own address.
        let dry = RunArgs {
            dry_run: true,
            ..sim()
        };
        assert!(usage(&dry, &cfg).contains("set [mocap] address"));
        let own = format!("{on_link}address = \"udpin:127.0.0.1:0\"\n");
        let cfg = Config::parse(&own, std::path::Path::new("m.toml")).unwrap();
        let p = dry.plan(&cfg).unwrap();
        let listen = p.mocap.unwrap().listen.unwrap();
        assert_eq!(listen.mavlink.address, "udpin:127.0.0.1:0");
        assert_eq!(listen.mocap, None);
        // --mavlink onto the mocap's address: refused.
        let clash = RunArgs {
            mavlink: Some("udpin:127.0.0.1:0".into()),
            ..sim()
        };
        assert!(usage(&clash, &cfg).contains("[mocap] address"));
        // Off: nothing.
        assert_eq!(sim().plan(&Config::default()).unwrap().mocap, None);
    }
}
