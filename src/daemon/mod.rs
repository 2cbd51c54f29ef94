//! `tetherloc run`: the daemon on the drone's companion computer. Sources (one task
//! each: simulator or log replay, TMS stream, ADS1115, PX4 attitude over MAVLink) send
//! [`Input`]s to the estimator task, the single owner of the estimator state (sample
//! [`assembly`] + the pure [`Pipeline`]); its [`Output`]s go to exactly one sink chosen at
//! start-up: the MAVLink link to PX4 ([`crate::daemon::mavlink`]) or the dry-run printer.
//!
//! Shutdown: one signal (SIGTERM, SIGINT, or the end of a finite source such as a
//! simulated flight) stops the sources; the estimator drains its queue and ends when the
//! last input sender is gone; the sink then drains and ends. Everything is joined, so the
//! last estimate is printed/sent.
//!
//! Time: every reading is stamped on the daemon [`Clock`] when it arrives (a monotonic
//! clock starting at process start); MAVLink `usec` and our TIMESYNC answers use the same
//! clock. Tests run the whole daemon with `tokio::time::pause()`.

pub mod i2c;
pub mod mavlink;
pub mod notify;
pub mod sources;

use crate::config::{Config, ConfigError};
use crate::estimator::assembly::{Assembler, Counters, MaxAges, RateLimiter, Reading};
use crate::estimator::pipeline::Estimate;
use crate::flightlog::LogRow;
use crate::gp::load::GpUse;
use crate::sim::sitl::{GroundTruth, SitlOptions, SitlTether};
use crate::sim::{FlightSim, SimConfig};
use mavlink::LinkParams;
use nalgebra::Vector3;
use sources::{Outage, RowPacing};
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;

/// The daemon's clock: seconds since start, monotonic (tokio's, so paused time in tests
/// drives it).
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    /// Time zero.
    epoch: tokio::time::Instant,
}

impl Clock {
    /// A clock starting now.
    pub fn start() -> Self {
        Self {
            epoch: tokio::time::Instant::now(),
        }
    }
    /// Seconds since start.
    pub fn now_s(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64()
    }
    /// Nanoseconds since start (TIMESYNC `tc1`); at least 1 so it is never a "request".
    pub fn now_ns(&self) -> i64 {
        (self.epoch.elapsed().as_nanos() as i64).max(1)
    }
    /// The instant `t_s` seconds after start.
    pub fn instant_at(&self, t_s: f64) -> tokio::time::Instant {
        self.epoch + Duration::from_secs_f64(t_s.max(0.0))
    }
}

/// The sending half of the shutdown signal.
#[derive(Debug, Clone)]
pub struct Shutdown(Arc<watch::Sender<bool>>);

/// The receiving half: every loop selects on [`ShutdownRx::wait`].
#[derive(Debug, Clone)]
pub struct ShutdownRx(watch::Receiver<bool>);

impl Shutdown {
    /// A new, untriggered signal.
    pub fn new() -> (Self, ShutdownRx) {
        let (tx, rx) = watch::channel(false);
        (Self(Arc::new(tx)), ShutdownRx(rx))
    }
    /// Triggers it (idempotent).
    pub fn trigger(&self) {
        self.0.send_replace(true);
    }
}

impl ShutdownRx {
    /// Resolves once shutdown is triggered.
    pub async fn wait(&mut self) {
        let _ = self.0.wait_for(|v| *v).await;
    }
    /// Whether shutdown was triggered.
    pub fn is_set(&self) -> bool {
        *self.0.borrow()
    }
}

/// What a source sends to the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// A reading.
    Reading(Reading),
    /// A reading that could not be used (counter name: `tms_bad_checksum`, …).
    Bad(&'static str),
}

/// What the estimator sends to the sink.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// The estimate (`t_s` on the daemon clock).
    pub estimate: Estimate,
    /// The truth in local NED (m), from the simulator or a log with ground truth.
    pub truth_ned_m: Option<Vector3<f64>>,
    /// Whether the GP correction is part of this estimate.
    pub gp: GpUse,
}

/// Dry-run output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Format {
    /// One human-readable line per estimate.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// `tetherloc run` options.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// Use the built-in tether simulator as the sensor source (it also knows the truth).
    #[arg(long)]
    pub sim: bool,
    /// Simulator options (with --sim).
    #[command(flatten)]
    pub sim_args: SimArgs,
    /// Replay a flight log (format v1) as the sensor source, paced by its timestamps.
    #[arg(long, value_name = "LOG", conflicts_with = "sim")]
    pub replay: Option<PathBuf>,
    /// Send nothing; print one line per estimate on standard output.
    #[arg(long)]
    pub dry_run: bool,
    /// Dry-run output format.
    #[arg(long, value_enum, default_value_t)]
    pub format: Format,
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
    /// The SITL link's tether simulator (set by `tetherloc sitl`, not a `run` option).
    #[arg(skip)]
    pub sitl: Option<SitlOptions>,
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// A configuration error (exit status 78, EX_CONFIG).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Bad command-line combination.
    #[error("{0}")]
    Usage(String),
    /// A resource could not be set up.
    #[error("{context}: {source}")]
    Io {
        /// What was being set up.
        context: String,
        /// The error.
        source: std::io::Error,
    },
}

impl DaemonError {
    /// Whether this is a configuration (or usage) error: exit status 78 under systemd.
    pub fn is_config(&self) -> bool {
        matches!(self, DaemonError::Config(_) | DaemonError::Usage(_))
    }
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    /// Every counter (rejections by reason, `estimates`, `sent`, `timesync_answered`, …).
    pub counters: Counters,
    /// Accuracy of the estimates against the truth, when the source knows it.
    pub truth: TruthStats,
}

/// Estimates against the truth (sim, replay with ground truth, SITL): RMSE and the
/// share inside the 95 % ellipsoid of their own covariance. Pure.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TruthStats {
    /// Estimates with a truth.
    pub n: u64,
    /// Sum of squared 3-D errors (m²).
    pub sum_sq_m2: f64,
    /// Estimates whose NEES is within the 95 % quantile of χ²(3).
    pub in95: u64,
}

impl TruthStats {
    /// Adds one estimate (ignored without a truth).
    pub fn add(&mut self, o: &Output) {
        let Some(t) = o.truth_ned_m else { return };
        let e = o.estimate.position_ned_m - t;
        self.n += 1;
        self.sum_sq_m2 += e.norm_squared();
        if crate::eval::metrics::nees(&e, &o.estimate.covariance_ned_m2)
            <= crate::eval::metrics::CHI2_3_95
        {
            self.in95 += 1;
        }
    }
    /// RMSE of the 3-D error (m); NaN without estimates.
    pub fn rmse_m(&self) -> f64 {
        (self.sum_sq_m2 / self.n as f64).sqrt()
    }
    /// Share inside the 95 % ellipsoid; NaN without estimates.
    pub fn in95_fraction(&self) -> f64 {
        self.in95 as f64 / self.n as f64
    }
}

/// A started daemon.
pub struct Running {
    /// Triggers shutdown.
    pub shutdown: Shutdown,
    /// The TMS UDP socket's address, when that source runs (tests send to it).
    pub tms_addr: Option<SocketAddr>,
    /// The daemon's clock (the benchmark measures latency on it).
    pub clock: Clock,
    /// Resolves when the pipeline has stopped.
    handle: JoinHandle<RunSummary>,
}

impl Running {
    /// Waits for the daemon to stop (after shutdown, or the end of a finite source).
    pub async fn join(self) -> RunSummary {
        self.handle.await.unwrap_or_else(|e| {
            tracing::error!("daemon supervisor failed: {e}");
            RunSummary::default()
        })
    }
}

/// Text line for one estimate.
pub fn format_text(o: &Output) -> String {
    let e = &o.estimate;
    let p = e.position_ned_m;
    let c = e.covariance_ned_m2;
    let gate = match (e.lambda, o.gp) {
        (Some(l), _) => format!("{l:.2}"),
        (None, GpUse::Refused) => "off".to_string(),
        (None, _) => "-".to_string(),
    };
    let mut s = format!(
        "t={:9.3} s  ned=[{:+8.3} {:+8.3} {:+8.3}] m  sd=[{:.3} {:.3} {:.3}] m  gate={gate:<4}  status={:<7}",
        e.t_s,
        p.x,
        p.y,
        p.z,
        c[(0, 0)].sqrt(),
        c[(1, 1)].sqrt(),
        c[(2, 2)].sqrt(),
        e.status.as_str()
    );
    if let Some(t) = o.truth_ned_m {
        s.push_str(&format!(
            "  truth=[{:+8.3} {:+8.3} {:+8.3}] m  err={:.3} m",
            t.x,
            t.y,
            t.z,
            (p - t).norm()
        ));
    }
    s
}

/// JSON line for one estimate.
pub fn format_json(o: &Output) -> String {
    let e = &o.estimate;
    let p = e.position_ned_m;
    let c = e.covariance_ned_m2;
    let mut v = serde_json::json!({
        "t_s": e.t_s,
        "ned_m": [p.x, p.y, p.z],
        "sd_m": [c[(0, 0)].sqrt(), c[(1, 1)].sqrt(), c[(2, 2)].sqrt()],
        "cov_ned_m2": [[c[(0,0)], c[(0,1)], c[(0,2)]], [c[(1,0)], c[(1,1)], c[(1,2)]], [c[(2,0)], c[(2,1)], c[(2,2)]]],
        "gate": e.lambda,
        "gp": o.gp.as_str(),
        "status": e.status.as_str(),
    });
    if let Some(t) = o.truth_ned_m {
        v["truth_ned_m"] = serde_json::json!([t.x, t.y, t.z]);
        v["err_m"] = serde_json::json!((p - t).norm());
    }
    v.to_string()
}

/// Whether to feed the systemd watchdog: only while the estimator loop (which ticks every
/// 250 ms even without input) has moved within the last second. Pure: time is an argument.
#[derive(Debug, Clone, Default)]
pub struct WatchdogGate {
    /// Tick count seen last, and when it last changed (s).
    last: Option<(u64, f64)>,
}

impl WatchdogGate {
    /// Longest time without an estimator tick before the pipeline counts as stalled (s).
    pub const STALL_S: f64 = 1.0;

    /// `true` = feed the watchdog, given the current tick count at `now_s`.
    pub fn feed(&mut self, ticks: u64, now_s: f64) -> bool {
        match self.last {
            Some((t, _)) if t == ticks => {}
            _ => self.last = Some((ticks, now_s)),
        }
        self.last
            .is_some_and(|(_, since)| now_s - since < Self::STALL_S)
    }
}

/// Liveness of the estimator task, for the systemd watchdog.
#[derive(Debug, Default)]
pub struct Liveness {
    /// Ticks of the estimator loop.
    pub ticks: AtomicU64,
}

struct EstimatorParams {
    pipe: crate::estimator::pipeline::Pipeline,
    gp: GpUse,
    asm: Assembler,
    log_interval_s: f64,
    status_interval_s: f64,
    notifier: Option<Arc<notify::Notifier>>,
    live: Arc<Liveness>,
}

async fn estimator(
    p: EstimatorParams,
    mut rx: mpsc::Receiver<Input>,
    out: mpsc::Sender<Output>,
    clock: Clock,
) -> Counters {
    let EstimatorParams {
        pipe,
        gp,
        mut asm,
        log_interval_s,
        status_interval_s,
        notifier,
        live,
    } = p;
    let mut counters = Counters::default();
    let mut limiter = RateLimiter::new(log_interval_s);
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut next_status_s = status_interval_s;
    let mut reject = |counters: &mut Counters,
                      reason: &'static str,
                      detail: &dyn std::fmt::Display| {
        let n = counters.bump(reason);
        if let Some(suppressed) = limiter.check(reason, clock.now_s()) {
            tracing::warn!("no estimate: {reason}: {detail} (total {n}, {suppressed} not logged)");
        }
    };
    loop {
        let input = tokio::select! {
            biased;
            i = rx.recv() => match i { Some(i) => i, None => break },
            _ = tick.tick() => {
                live.ticks.fetch_add(1, Ordering::Relaxed);
                let now = clock.now_s();
                if now >= next_status_s {
                    next_status_s = now + status_interval_s;
                    let status = format!("t={now:.0} s {}", counters.summary());
                    tracing::info!("status: {status}");
                    if let Some(n) = &notifier {
                        n.notify(&format!("STATUS={status}"));
                    }
                }
                continue;
            }
        };
        let (sample, truth) = match input {
            Input::Bad(reason) => {
                reject(&mut counters, reason, &"bad reading");
                continue;
            }
            Input::Reading(r) => match asm.push(r) {
                None => continue,
                Some(Err(reason)) => {
                    reject(
                        &mut counters,
                        reason,
                        &"part of the sample too old or missing",
                    );
                    continue;
                }
                Some(Ok(x)) => x,
            },
        };
        match pipe.estimate(&sample) {
            Ok(estimate) => {
                counters.bump("estimates");
                let truth_ned_m = truth.map(|g| pipe.params.frame.point_to_ned(&Vector3::from(g)));
                if out
                    .try_send(Output {
                        estimate,
                        truth_ned_m,
                        gp,
                    })
                    .is_err()
                {
                    counters.bump("output_queue_full");
                }
            }
            Err(rej) => reject(&mut counters, rej.reason(), &rej),
        }
    }
    counters
}

async fn printer(
    mut rx: mpsc::Receiver<Output>,
    format: Format,
    mut w: Box<dyn Write + Send>,
) -> Counters {
    let mut c = Counters::default();
    while let Some(o) = rx.recv().await {
        let line = match format {
            Format::Text => format_text(&o),
            Format::Json => format_json(&o),
        };
        if writeln!(w, "{line}").and_then(|_| w.flush()).is_err() {
            c.bump("print_error");
            break;
        }
        c.bump("printed");
    }
    c
}

/// Between the estimator and the sink: accumulates [`TruthStats`] and writes the trace.
async fn tee(
    mut rx: mpsc::Receiver<Output>,
    tx: mpsc::Sender<Output>,
    mut trace: Option<Box<dyn Write + Send>>,
) -> (Counters, TruthStats) {
    let (mut c, mut stats) = (Counters::default(), TruthStats::default());
    while let Some(o) = rx.recv().await {
        stats.add(&o);
        if let Some(w) = &mut trace {
            if writeln!(w, "{}", format_json(&o)).is_err() {
                c.bump("trace_error");
                tracing::error!("trace file: write failed; trace stopped");
                trace = None;
            }
        }
        if tx.send(o).await.is_err() {
            break;
        }
    }
    if let Some(mut w) = trace {
        if w.flush().is_err() {
            c.bump("trace_error");
        }
    }
    (c, stats)
}

/// Simulator options of `run --sim`: the same flight options as `tetherloc sim`.
pub use crate::cli::sim::FlightArgs as SimArgs;

/// Rows from the simulator per `--sim` options.
fn sim_rows(
    args: &SimArgs,
    cfg: &SimConfig,
) -> Result<Box<dyn Iterator<Item = LogRow> + Send>, DaemonError> {
    let spec = args
        .spec()
        .map_err(|e| DaemonError::Usage(format!("{e:#}")))?;
    let mut sim = FlightSim::new(&spec, cfg);
    Ok(Box::new(std::iter::from_fn(move || sim.next_sample())))
}

/// Starts the daemon: binds sockets, spawns every task, returns at once.
pub async fn start(
    cfg: Config,
    args: RunArgs,
    out: Box<dyn Write + Send>,
) -> Result<Running, DaemonError> {
    let d = cfg.daemon.clone();
    let mut mav = d.mavlink.clone();
    if let Some(a) = &args.mavlink {
        crate::config::daemon::check_address(a)
            .map_err(|e| DaemonError::Usage(format!("--mavlink {a}: {e}")))?;
        mav.address = a.clone();
    }
    if !(args.pace.is_finite() && args.pace >= 0.0) {
        return Err(DaemonError::Usage(format!(
            "--pace must be ≥ 0, got {}",
            args.pace
        )));
    }
    if args.sitl.is_some() && (args.sim || args.replay.is_some() || args.dry_run) {
        return Err(DaemonError::Usage(
            "the SITL link is its own source and sends to PX4: no --sim, --replay or --dry-run"
                .into(),
        ));
    }
    if args.sitl.is_some() {
        // The attitude comes with the simulated sensor readings.
        mav.attitude_rate_hz = 0.0;
    }
    // The planet: the simulated tether's gravity with --sim / sitl, else `[gp] gravity_mps2`.
    let gravity = match (&args.sitl, args.sim) {
        (Some(o), _) => Some(o.spec.gravity_mps2),
        (None, true) => Some(args.sim_args.gravity),
        (None, false) => None,
    };
    let (pipe, gp) = crate::gp::load::pipeline_and_use(&cfg, None, gravity).map_err(|e| {
        DaemonError::Config(ConfigError::Invalid {
            file: cfg.source.clone().unwrap_or_else(|| "<defaults>".into()),
            key: "gp.model".into(),
            message: format!("{e:#}"),
        })
    })?;
    if gp == GpUse::Refused {
        tracing::warn!("every estimate is catenary-only (gp=refused in each estimate)");
    }
    let trace: Option<Box<dyn Write + Send>> = match &args.trace {
        Some(path) => Some(Box::new(std::io::BufWriter::new(
            std::fs::File::create(path).map_err(|source| DaemonError::Io {
                context: format!("--trace {}", path.display()),
                source,
            })?,
        ))),
        None => None,
    };
    let rows: Option<Box<dyn Iterator<Item = LogRow> + Send>> = if args.sim {
        Some(sim_rows(&args.sim_args, &cfg.sim)?)
    } else if let Some(path) = &args.replay {
        let rows =
            crate::flightlog::read_log(path).map_err(|e| DaemonError::Usage(e.to_string()))?;
        Some(Box::new(rows.into_iter()))
    } else {
        None
    };
    if rows.is_none() && args.sitl.is_none() && !(d.tms_enabled && d.adc_enabled) {
        return Err(DaemonError::Usage(
            "no sensor source: enable [sources] tms and adc in the configuration, or use --sim or --replay".into(),
        ));
    }
    let clock = Clock::start();
    let (shutdown, sd_rx) = Shutdown::new();
    let notifier = Arc::new(notify::Notifier::from_env());
    let live = Arc::new(Liveness::default());
    let (in_tx, in_rx) = mpsc::channel::<Input>(1024);
    let (out_tx, tee_rx) = mpsc::channel::<Output>(256);
    let (tee_tx, out_rx) = mpsc::channel::<Output>(256);
    let tee_task = tokio::spawn(tee(tee_rx, tee_tx, trace));

    let mut source_tasks: Vec<JoinHandle<()>> = Vec::new();
    let mut tms_addr = None;
    let mut finite = None;
    let source_tasks_are_hardware = rows.is_none() && args.sitl.is_none();
    let mut truth_tx: Option<mpsc::Sender<GroundTruth>> = None;
    if let Some(opts) = &args.sitl {
        let (ttx, trx) = mpsc::channel::<GroundTruth>(256);
        truth_tx = Some(ttx);
        let tether = SitlTether::new(opts, &cfg.sim, cfg.pipeline.frame, args.duration);
        let (tx, sd) = (in_tx.clone(), sd_rx.clone());
        finite = Some(tokio::spawn(async move {
            sources::run_sitl(tether, trx, clock, tx, sd).await;
        }));
    } else if let Some(rows) = rows {
        let pacing = RowPacing {
            speed: args.pace,
            duration_s: args.duration,
            outages: args.outages.clone(),
        };
        let (tx, sd) = (in_tx.clone(), sd_rx.clone());
        finite = Some(tokio::spawn(async move {
            sources::run_rows(rows, pacing, clock, tx, sd).await;
        }));
    } else {
        let udp = match &d.tms.transport {
            crate::config::daemon::TmsTransport::Udp(addr) => {
                let s = sources::bind_tms_udp(addr)
                    .await
                    .map_err(|source| DaemonError::Io {
                        context: format!("tms udp {addr}"),
                        source,
                    })?;
                tms_addr = sources::local_addr(&s);
                Some(s)
            }
            crate::config::daemon::TmsTransport::Serial { .. } => None,
        };
        let (tx, sd, cal) = (in_tx.clone(), sd_rx.clone(), d.tms.clone());
        source_tasks.push(tokio::spawn(sources::run_tms(cal, udp, clock, tx, sd)));
        let (tx, sd, acfg) = (in_tx.clone(), sd_rx.clone(), d.adc.clone());
        source_tasks.push(tokio::spawn(sources::run_adc(acfg, clock, tx, sd)));
    }

    let frame = pipe.params.frame;
    let est = tokio::spawn(estimator(
        EstimatorParams {
            pipe,
            gp,
            asm: Assembler::new(MaxAges {
                base_s: d.max_age_base_s,
                gimbal_s: d.max_age_gimbal_s,
                attitude_s: d.max_age_attitude_s,
            }),
            log_interval_s: d.log_interval_s,
            status_interval_s: d.status_interval_s,
            notifier: notifier.enabled().then(|| notifier.clone()),
            live: live.clone(),
        },
        in_rx,
        out_tx,
        clock,
    ));
    let link_params = |listen_only| LinkParams {
        mavlink: mav.clone(),
        output_rate_hz: d.output_rate_hz,
        max_latency_s: d.max_latency_s,
        gap_reset_s: d.gap_reset_s,
        log_interval_s: d.log_interval_s,
        frame,
        listen_only,
        truth: truth_tx.clone(),
    };
    let hardware = source_tasks_are_hardware;
    let mut listen_link = None;
    let sink: JoinHandle<Counters> = if args.dry_run {
        if hardware {
            // Dry run on the real sensors: the link only brings the attitude in.
            let (_none_tx, none_rx) = mpsc::channel::<Output>(1);
            listen_link = Some(tokio::spawn(mavlink::run_link(
                link_params(true),
                clock,
                in_tx.clone(),
                none_rx,
                sd_rx.clone(),
            )));
        }
        tokio::spawn(printer(out_rx, args.format, out))
    } else {
        tokio::spawn(mavlink::run_link(
            link_params(false),
            clock,
            in_tx.clone(),
            out_rx,
            sd_rx.clone(),
        ))
    };
    drop(in_tx);
    drop(truth_tx);

    // The watchdog is fed only while the estimator loop keeps ticking.
    let watchdog = notify::Notifier::watchdog_interval()
        .filter(|_| notifier.enabled())
        .map(|every| {
            let (n, live, mut sd) = (notifier.clone(), live.clone(), sd_rx.clone());
            tokio::spawn(async move {
                let mut gate = WatchdogGate::default();
                let mut t = tokio::time::interval(every);
                loop {
                    tokio::select! {
                        _ = sd.wait() => return,
                        _ = t.tick() => {}
                    }
                    let ticks = live.ticks.load(Ordering::Relaxed);
                    if gate.feed(ticks, clock.now_s()) {
                        n.notify("WATCHDOG=1");
                    } else {
                        tracing::error!("estimator stalled: not feeding the watchdog");
                    }
                }
            })
        });
    notifier.notify("READY=1");
    tracing::info!(
        "running: source={}, sink={}",
        if args.sim {
            "sim"
        } else if args.sitl.is_some() {
            "sitl (PX4 truth → tether simulator)"
        } else if args.replay.is_some() {
            "replay"
        } else {
            "tms+adc+attitude"
        },
        if args.dry_run { "dry-run" } else { "mavlink" }
    );

    let sd_for_finite = shutdown.clone();
    let mut sd_wait = sd_rx.clone();
    let handle = tokio::spawn(async move {
        match finite {
            Some(f) => {
                let _ = f.await;
                sd_for_finite.trigger();
            }
            None => sd_wait.wait().await,
        }
        notifier.notify("STOPPING=1");
        for t in source_tasks {
            let _ = t.await;
        }
        let mut counters = est.await.unwrap_or_default();
        let (tee_counters, truth) = tee_task.await.unwrap_or_default();
        counters.merge(&tee_counters);
        if let Some(l) = listen_link {
            if let Ok(c) = l.await {
                counters.merge(&c);
            }
        }
        match sink.await {
            Ok(c) => counters.merge(&c),
            Err(e) => tracing::error!("sink task failed: {e}"),
        }
        if let Some(w) = watchdog {
            let _ = w.await;
        }
        if truth.n > 0 {
            tracing::info!(
                "{} estimates against the truth: RMSE {:.3} m, {:.1} % inside their 95 % ellipsoid",
                truth.n,
                truth.rmse_m(),
                100.0 * truth.in95_fraction()
            );
        }
        RunSummary { counters, truth }
    });
    Ok(Running {
        shutdown,
        tms_addr,
        clock,
        handle,
    })
}

/// Runs until `stop` resolves or a finite source ends; returns the summary.
pub async fn run(
    cfg: Config,
    args: RunArgs,
    out: Box<dyn Write + Send>,
    stop: impl std::future::Future<Output = ()>,
) -> Result<RunSummary, DaemonError> {
    let running = start(cfg, args, out).await?;
    let sd = running.shutdown.clone();
    let mut joined = Box::pin(running.join());
    tokio::select! {
        s = &mut joined => return Ok(s),
        _ = stop => sd.trigger(),
    }
    Ok(joined.await)
}

/// The binary's entry for `tetherloc run`: a current-thread runtime, SIGTERM/SIGINT as
/// the shutdown signal, estimates on standard output in dry-run.
pub fn main_run(cfg: Config, args: RunArgs) -> Result<RunSummary, DaemonError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| DaemonError::Io {
            context: "tokio runtime".into(),
            source,
        })?;
    let summary = rt.block_on(async {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .map_err(|source| DaemonError::Io {
                context: "SIGTERM handler".into(),
                source,
            })?;
        let stop = async move {
            tokio::select! {
                _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
                _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: shutting down"),
            }
        };
        run(
            cfg,
            args,
            Box::new(std::io::LineWriter::new(std::io::stdout())),
            stop,
        )
        .await
    })?;
    // A serial reader thread may sit in a blocking read: do not wait for it.
    rt.shutdown_timeout(Duration::from_millis(100));
    tracing::info!("stopped: {}", summary.counters.summary());
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::WatchdogGate;

    #[test]
    fn watchdog_starves_when_the_estimator_stalls() {
        let mut g = WatchdogGate::default();
        assert!(g.feed(0, 0.0));
        assert!(g.feed(1, 0.25));
        assert!(g.feed(1, 1.0)); // 0.75 s without a tick: still alive
        assert!(!g.feed(1, 1.3)); // 1.05 s: stalled, not fed
        assert!(!g.feed(1, 5.0));
        assert!(g.feed(2, 5.1)); // moving again
    }
}
