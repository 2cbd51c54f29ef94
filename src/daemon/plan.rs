//! What a run does, decided once before anything starts: the validated [`Plan`] — one
//! [`Source`] of sensor data and one [`Sink`] for the estimates — built from the command
//! line and the configuration (by `cli::run`, like ripgrep's low → high arguments).
//! The daemon's `start` only wires the tasks the plan names; no task asks which mode
//! it is in.

use crate::config::daemon::{AdcConfig, DaemonConfig, TmsConfig};
use crate::daemon::mavlink::{LinkParams, MocapFilter};
use crate::daemon::recorder::RecordSpec;
use crate::daemon::runtime::{DaemonError, Delivery};
use crate::daemon::sinks::Format;
use crate::daemon::sources::RowPacing;
use crate::sim::sitl::SitlOptions;
use crate::sim::FlightSpec;
use std::path::PathBuf;

/// A validated run: where readings come from, where estimates go.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The sensor source.
    pub source: Source,
    /// Where the estimates go.
    pub sink: Sink,
    /// `--trace`: also write every estimate (with the truth) as one JSON line here.
    pub trace: Option<PathBuf>,
    /// `--record`: write every sample the estimator ran as a flight log.
    pub record: Option<RecordSpec>,
    /// The planet the GP model must have been trained for (m/s²): the simulated tether's
    /// gravity with a simulator source, else `None` (`[gp] gravity_mps2`).
    pub gravity_mps2: Option<f64>,
    /// `[mocap] source`: live motion-capture ground truth.
    pub mocap: Option<MocapPlan>,
}

/// Live motion-capture ground truth: the poses of one MAVLink sender become the truth of
/// the samples (the recording's `gt_*` columns) instead of the source's.
#[derive(Debug, Clone, PartialEq)]
pub struct MocapPlan {
    /// Which message, from whom, in which frame.
    pub filter: MocapFilter,
    /// The longest time between a sample and its truth (s).
    pub max_age_s: f64,
    /// `[mocap] address`: a link of its own that only takes the poses; `None` = the
    /// sink's link takes them (its [`LinkParams::mocap`]).
    pub listen: Option<LinkParams>,
}

/// Where the readings come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// The built-in tether simulator (it also knows the truth).
    Sim {
        /// The flight.
        spec: FlightSpec,
        /// Pace, duration and simulated outages.
        pacing: RowPacing,
    },
    /// A flight log (format v1), paced by its timestamps.
    Replay {
        /// The log file (read when the daemon starts).
        path: PathBuf,
        /// Pace, duration and simulated outages.
        pacing: RowPacing,
    },
    /// PX4 SITL's true states moving the simulated tether (`tetherloc sitl`).
    Sitl {
        /// The tether simulator around PX4's vehicle.
        options: SitlOptions,
        /// Stop after this much PX4 time (s).
        duration_s: Option<f64>,
        /// `--record-truth`: write every true state the tether used here (CSV).
        record_truth: Option<PathBuf>,
    },
    /// The real sensors: the TMS stream and the ADS1115 (and PX4's attitude over MAVLink).
    Hardware {
        /// `[tms]`.
        tms: TmsConfig,
        /// `[adc]`.
        adc: AdcConfig,
    },
}

/// Where the estimates go.
#[derive(Debug, Clone, PartialEq)]
pub enum Sink {
    /// `--dry-run`: send nothing, print one line per estimate.
    DryRun {
        /// Line format.
        format: Format,
        /// With the real sensors, a link that only brings PX4's attitude in.
        attitude_link: Option<LinkParams>,
    },
    /// VISION_POSITION_ESTIMATE (or ODOMETRY) to PX4.
    Mavlink(LinkParams),
}

impl Source {
    /// How estimates reach the sink: recorded and simulated data wait for a slow sink
    /// (with `--pace 0` the source outruns any printer, and every estimate of a log
    /// counts); live sources never wait, a stale estimate is worth nothing.
    pub fn delivery(&self) -> Delivery {
        match self {
            Source::Sim { .. } | Source::Replay { .. } => Delivery::Wait,
            Source::Sitl { .. } | Source::Hardware { .. } => Delivery::DropWhenFull,
        }
    }

    /// The real sensors, when `[sources]` enables both.
    pub fn hardware(d: &DaemonConfig) -> Result<Source, DaemonError> {
        if !(d.tms_enabled && d.adc_enabled) {
            return Err(DaemonError::Usage(
                "no sensor source: enable [sources] tms and adc in the configuration, or use --sim or --replay".into(),
            ));
        }
        Ok(Source::Hardware {
            tms: d.tms.clone(),
            adc: d.adc.clone(),
        })
    }

    /// Its name in the start-up log line.
    pub fn name(&self) -> &'static str {
        match self {
            Source::Sim { .. } => "sim",
            Source::Sitl { .. } => "sitl (PX4 truth → tether simulator)",
            Source::Replay { .. } => "replay",
            Source::Hardware { .. } => "tms+adc+attitude",
        }
    }
}

impl Sink {
    /// Its name in the start-up log line.
    pub fn name(&self) -> &'static str {
        match self {
            Sink::DryRun { .. } => "dry-run",
            Sink::Mavlink(_) => "mavlink",
        }
    }
}
