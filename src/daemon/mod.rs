//! `tetherloc run`: the daemon on the drone's companion computer. Sources (one task
//! each: simulator or log replay, TMS stream, ADS1115, PX4 attitude over MAVLink) send
//! [`Input`]s to the estimator task, the single owner of the estimator state (sample
//! assembly + the pure pipeline); its [`Output`]s go to exactly one sink chosen at
//! start-up: the MAVLink link to PX4 ([`mavlink`]) or the dry-run printer ([`sinks`]).
//! What runs is decided once, in the [`Plan`]; [`start`] only wires it.
//!
//! Shutdown: one signal (SIGTERM, SIGINT, SIGHUP, SIGQUIT, or the end of a finite source
//! such as a simulated flight) stops the sources; the estimator drains its queue and ends
//! when the last input sender is gone; the sink then drains and ends. Everything is
//! joined, so the last estimate is printed/sent.
//!
//! Time: every reading is stamped on the daemon [`Clock`] when it arrives (a monotonic
//! clock starting at process start); MAVLink `usec` and our TIMESYNC answers use the same
//! clock. Tests run the whole daemon with `tokio::time::pause()`.
//!
//! Files: [`runtime`] (what all tasks share), [`plan`], [`sources`], [`estimator`],
//! [`sinks`], [`mavlink`], [`notify`]. None of them imports this file.

pub mod estimator;
pub mod i2c;
pub mod mavlink;
pub mod notify;
pub mod pilot;
pub mod plan;
pub mod recorder;
pub mod rover;
pub mod runtime;
pub mod sinks;
pub mod sources;
pub mod transport;

pub use plan::{Plan, Sink, Source};
pub use runtime::{
    Clock, DaemonError, Input, Liveness, Output, RunSummary, Shutdown, ShutdownRx, TruthStats,
    WatchdogGate,
};
pub use sinks::{format_json, format_text, Format};

use crate::config::{Config, ConfigError};
use crate::estimator::assembly::{Assembler, Counters, MaxAges};
use crate::flightlog::LogRow;
use crate::gp::load::GpUse;
use crate::sim::sitl::{GroundTruth, SitlTether};
use crate::sim::FlightSim;
use estimator::EstimatorParams;
use runtime::join_task;
use sources::RowPacing;
use std::io::Write;
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// A started daemon.
pub struct Running {
    /// Triggers shutdown.
    pub shutdown: Shutdown,
    /// The TMS UDP socket's address, when that source runs (tests send to it).
    pub tms_addr: Option<SocketAddr>,
    /// The MAVLink link's UDP socket's address, when it is UDP (tests send to a `udpin`).
    pub mavlink_addr: Option<SocketAddr>,
    /// The `[mocap] address` link's UDP socket's address, when it is UDP.
    pub mocap_addr: Option<SocketAddr>,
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

/// A source with its resources open, ready to be spawned.
// One value per run, moved once: the size of its variants does not matter.
#[allow(clippy::large_enum_variant)]
enum Opened {
    /// Simulator or log rows.
    Rows(Box<dyn Iterator<Item = LogRow> + Send>, RowPacing),
    /// The SITL tether, fed by the link's true states, and where it records them.
    Sitl(SitlTether, Option<sources::TruthRecorder>),
    /// The real sensors; `udp` is the bound TMS socket of the UDP transport.
    Hardware {
        tms: crate::config::daemon::TmsConfig,
        udp: Option<tokio::net::UdpSocket>,
        adc: crate::config::daemon::AdcConfig,
        /// `[daemon] log_interval_s`, for the sources' rate-limited warnings.
        log_interval_s: f64,
    },
}

/// Opens what the source reads: the rows of a log or of the simulator, the SITL tether,
/// the TMS socket.
async fn open(source: Source, cfg: &Config) -> Result<Opened, DaemonError> {
    Ok(match source {
        Source::Sim { spec, pacing } => {
            let mut sim = FlightSim::new(&spec, &cfg.sim);
            Opened::Rows(
                Box::new(std::iter::from_fn(move || sim.next_sample())),
                pacing,
            )
        }
        Source::Replay { path, pacing } => {
            let rows =
                crate::flightlog::read_log(&path).map_err(|e| DaemonError::Usage(e.to_string()))?;
            Opened::Rows(Box::new(rows.into_iter()), pacing)
        }
        Source::Sitl {
            options,
            duration_s,
            record_truth,
        } => {
            let record = match &record_truth {
                Some(path) => Some(sources::TruthRecorder::create(path).map_err(|source| {
                    DaemonError::Io {
                        context: format!("--record-truth {}", path.display()),
                        source,
                    }
                })?),
                None => None,
            };
            let tether = SitlTether::new(&options, &cfg.sim, cfg.pipeline.frame, duration_s);
            Opened::Sitl(tether, record)
        }
        Source::Hardware { tms, adc } => {
            let udp = match &tms.transport {
                crate::config::daemon::TmsTransport::Udp(addr) => Some(
                    sources::bind_tms_udp(addr)
                        .await
                        .map_err(|source| DaemonError::Io {
                            context: format!("tms udp {addr}"),
                            source,
                        })?,
                ),
                crate::config::daemon::TmsTransport::Serial { .. } => None,
            };
            Opened::Hardware {
                tms,
                udp,
                adc,
                log_interval_s: cfg.daemon.log_interval_s,
            }
        }
    })
}

/// The source's tasks.
#[derive(Default)]
struct SourceTasks {
    /// A finite source (rows, SITL): its end ends the run.
    finite: Option<JoinHandle<()>>,
    /// The hardware sources, which run until shutdown.
    hardware: Vec<JoinHandle<()>>,
    /// Where the link sends PX4's true states (SITL only).
    truth: Option<mpsc::Sender<GroundTruth>>,
}

fn spawn_source(
    opened: Opened,
    i2c: Arc<dyn sources::I2cOpener>,
    clock: Clock,
    tx: &mpsc::Sender<Input>,
    sd: &ShutdownRx,
) -> SourceTasks {
    let (tx, sd) = (tx.clone(), sd.clone());
    match opened {
        Opened::Rows(rows, pacing) => SourceTasks {
            finite: Some(tokio::spawn(async move {
                sources::run_rows(rows, pacing, clock, tx, sd).await;
            })),
            ..SourceTasks::default()
        },
        Opened::Sitl(tether, record) => {
            let (truth_tx, truth_rx) = mpsc::channel::<GroundTruth>(256);
            SourceTasks {
                finite: Some(tokio::spawn(async move {
                    sources::run_sitl(tether, record, truth_rx, clock, tx, sd).await;
                })),
                truth: Some(truth_tx),
                ..SourceTasks::default()
            }
        }
        Opened::Hardware {
            tms,
            udp,
            adc,
            log_interval_s,
        } => {
            let (tx2, sd2) = (tx.clone(), sd.clone());
            SourceTasks {
                hardware: vec![
                    tokio::spawn(sources::run_tms(tms, udp, log_interval_s, clock, tx, sd)),
                    tokio::spawn(sources::run_adc(adc, i2c, log_interval_s, clock, tx2, sd2)),
                ],
                ..SourceTasks::default()
            }
        }
    }
}

/// Starts the daemon the plan describes: opens its resources, spawns every task, returns
/// at once.
pub async fn start(
    cfg: Config,
    plan: Plan,
    out: Box<dyn Write + Send>,
) -> Result<Running, DaemonError> {
    start_with(cfg, plan, out, Arc::new(sources::LinuxI2c)).await
}

/// [`start`] with the ADS1115s opened by `i2c` (simulated devices in the tests).
pub async fn start_with(
    cfg: Config,
    plan: Plan,
    out: Box<dyn Write + Send>,
    i2c: Arc<dyn sources::I2cOpener>,
) -> Result<Running, DaemonError> {
    // A large model takes a while to parse and factorise: on a blocking thread, so that
    // `run` can still answer a stop signal (the thread is abandoned then).
    if let Some(m) = &cfg.gp.model {
        tracing::info!("loading GP model {}", m.display());
    }
    let (load_cfg, gravity) = (cfg.clone(), plan.gravity_mps2);
    let (pipe, gp) = tokio::task::spawn_blocking(move || {
        crate::gp::load::pipeline_and_use(&load_cfg, None, gravity)
    })
    .await
    .map_err(|e| DaemonError::Io {
        context: "GP model load".into(),
        source: std::io::Error::other(e.to_string()),
    })?
    .map_err(|e| {
        DaemonError::Config(ConfigError::Invalid {
            file: cfg.source.clone().unwrap_or_else(|| "<defaults>".into()),
            key: "gp.model".into(),
            message: format!("{e:#}"),
        })
    })?;
    if gp == GpUse::Refused {
        tracing::warn!("every estimate is catenary-only (gp=refused in each estimate)");
    }
    let trace: Option<Box<dyn Write + Send>> = match &plan.trace {
        Some(path) => Some(Box::new(std::io::BufWriter::new(
            std::fs::File::create(path).map_err(|source| DaemonError::Io {
                context: format!("--trace {}", path.display()),
                source,
            })?,
        ))),
        None => None,
    };
    let running_line = format!(
        "running: source={}, sink={}",
        plan.source.name(),
        plan.sink.name()
    );
    let delivery = plan.source.delivery();
    let opened = open(plan.source, &cfg).await?;
    // The link's UDP socket is bound now, so an address that cannot be bound stops the
    // start instead of being retried for ever.
    let link_params = match &plan.sink {
        Sink::Mavlink(p) => Some(p),
        Sink::DryRun { attitude_link, .. } => attitude_link.as_ref(),
    };
    let udp = match link_params {
        Some(p) => transport::bind_udp(&p.mavlink)
            .await
            .map_err(|source| DaemonError::Io {
                context: format!("mavlink {}", p.mavlink.address),
                source,
            })?,
        None => None,
    };
    let mavlink_addr = udp.as_ref().and_then(|s| s.local_addr().ok());
    let mocap_plan = plan.mocap.clone();
    let plan_mocap_line = mocap_plan.as_ref().map(|m| {
        let (sys, comp) = m.filter.sender;
        let on = m.listen.as_ref().map_or_else(
            || "the MAVLink link".to_string(),
            |p| p.mavlink.address.clone(),
        );
        format!(
            "ground truth: {} from {sys}/{comp} on {on}, within {:.0} ms of each sample",
            m.filter.message.as_str().to_uppercase(),
            m.max_age_s * 1e3
        )
    });
    let mocap_udp = match mocap_plan.as_ref().and_then(|m| m.listen.as_ref()) {
        Some(p) => transport::bind_udp(&p.mavlink)
            .await
            .map_err(|source| DaemonError::Io {
                context: format!("[mocap] address {}", p.mavlink.address),
                source,
            })?,
        None => None,
    };
    let mocap_addr = mocap_udp.as_ref().and_then(|s| s.local_addr().ok());
    let tms_addr = match &opened {
        Opened::Hardware { udp: Some(s), .. } => sources::local_addr(s),
        _ => None,
    };

    let d = &cfg.daemon;
    let clock = Clock::start();
    let (shutdown, sd_rx) = Shutdown::new();
    let notifier = Arc::new(notify::Notifier::from_env());
    let live = Arc::new(Liveness::default());
    let (in_tx, in_rx) = mpsc::channel::<Input>(1024);
    let (out_tx, tee_rx) = mpsc::channel::<Output>(256);
    let (tee_tx, out_rx) = mpsc::channel::<Output>(256);
    let recorder = match &plan.record {
        Some(r) => {
            let io = |source| DaemonError::Io {
                context: format!("--record {}", r.path.display()),
                source,
            };
            let files = recorder::DiskFiles::create(&r.path).map_err(io)?;
            let base_attitude = cfg.rover.is_some() || cfg.sim.base.is_moving();
            Some(
                recorder::spawn(Box::new(files), r.max_bytes, r.max_files, base_attitude)
                    .map_err(io)?,
            )
        }
        None => None,
    };
    let (record_tx, record_done) = match recorder {
        Some(r) => (Some(r.tx), Some(r.done)),
        None => (None, None),
    };
    let tee_task = tokio::spawn(sinks::tee(tee_rx, tee_tx, trace));
    let source = spawn_source(opened, i2c, clock, &in_tx, &sd_rx);
    let (rej_tx, rej_rx) = tokio::sync::watch::channel(None);
    let pipe_velocity = pipe.params.velocity;
    let est = tokio::spawn(estimator::estimator(
        EstimatorParams {
            pipe,
            gp,
            asm: {
                let asm = Assembler::new(MaxAges {
                    base_s: d.max_age_base_s,
                    gimbal_s: d.max_age_gimbal_s,
                    attitude_s: d.max_age_attitude_s,
                });
                match &cfg.rover {
                    Some(r) => asm.with_base_attitude(r.age),
                    None => asm,
                }
            },
            log_interval_s: d.log_interval_s,
            status_interval_s: d.status_interval_s,
            notifier: notifier.enabled().then(|| notifier.clone()),
            live: live.clone(),
            delivery,
            rejections: rej_tx,
            record: record_tx,
            mocap: mocap_plan
                .as_ref()
                .map(|m| crate::sensors::mocap::LiveTruth::new(m.max_age_s)),
            velocity: d
                .mavlink
                .velocity
                .then(|| crate::estimator::velocity::VelocityFilter::new(pipe_velocity)),
        },
        in_rx,
        out_tx,
        clock,
    ));
    let mut listener = None;
    let sink: JoinHandle<Counters> = match plan.sink {
        Sink::DryRun {
            format,
            attitude_link,
        } => {
            listener = attitude_link.map(|p| {
                tokio::spawn(mavlink::run_listener(
                    p,
                    udp,
                    clock,
                    in_tx.clone(),
                    sd_rx.clone(),
                ))
            });
            tokio::spawn(sinks::printer(out_rx, format, out))
        }
        Sink::Mavlink(p) => tokio::spawn(mavlink::run_link(
            p,
            udp,
            source.truth,
            clock,
            in_tx.clone(),
            mavlink::FromEstimator {
                estimates: out_rx,
                rejections: rej_rx,
                gp,
            },
            sd_rx.clone(),
        )),
    };
    let mocap = mocap_plan.and_then(|m| {
        let p = m.listen?;
        Some(tokio::spawn(mavlink::run_mocap_listener(
            p,
            m.filter,
            mocap_udp,
            clock,
            in_tx.clone(),
            sd_rx.clone(),
        )))
    });
    drop(in_tx);

    let watchdog = spawn_watchdog(&notifier, &live, clock, &sd_rx);
    notifier.notify("READY=1");
    tracing::info!("{running_line}");
    if let Some(m) = &plan_mocap_line {
        tracing::info!("{m}");
    }

    let tasks = Tasks {
        finite: source.finite,
        hardware: source.hardware,
        estimator: est,
        recorder: record_done,
        tee: tee_task,
        listener,
        mocap,
        sink,
        watchdog,
    };
    let handle = tokio::spawn(supervise(tasks, shutdown.clone(), sd_rx, notifier));
    Ok(Running {
        shutdown,
        tms_addr,
        mavlink_addr,
        mocap_addr,
        clock,
        handle,
    })
}

/// Feeds the systemd watchdog (when systemd asks for it) only while the estimator loop
/// keeps ticking.
fn spawn_watchdog(
    notifier: &Arc<notify::Notifier>,
    live: &Arc<Liveness>,
    clock: Clock,
    sd: &ShutdownRx,
) -> Option<JoinHandle<()>> {
    let every = notify::Notifier::watchdog_interval().filter(|_| notifier.enabled())?;
    let (n, live, mut sd) = (notifier.clone(), live.clone(), sd.clone());
    Some(tokio::spawn(async move {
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
    }))
}

/// Every task of a started daemon, in the order they are joined.
struct Tasks {
    /// A finite source (rows, SITL): its end triggers shutdown.
    finite: Option<JoinHandle<()>>,
    /// The hardware sources.
    hardware: Vec<JoinHandle<()>>,
    /// The estimator.
    estimator: JoinHandle<Counters>,
    /// `--record`: the writer thread's counters, once it has written everything.
    recorder: Option<tokio::sync::oneshot::Receiver<Counters>>,
    /// The truth statistics and trace writer.
    tee: JoinHandle<(Counters, TruthStats)>,
    /// The attitude-only link of a dry run on the real sensors.
    listener: Option<JoinHandle<Counters>>,
    /// The mocap-only link of `[mocap] address`.
    mocap: Option<JoinHandle<Counters>>,
    /// The printer or the MAVLink link.
    sink: JoinHandle<Counters>,
    /// The systemd watchdog feeder.
    watchdog: Option<JoinHandle<()>>,
}

/// Waits for the end of the finite source (then triggers shutdown) or for shutdown, then
/// joins every task in pipeline order, so the last estimate is out; logs a failed task.
async fn supervise(
    tasks: Tasks,
    shutdown: Shutdown,
    mut sd: ShutdownRx,
    notifier: Arc<notify::Notifier>,
) -> RunSummary {
    let mut counters = Counters::default();
    match tasks.finite {
        Some(f) => {
            join_task("source", f, &mut counters).await;
            shutdown.trigger();
        }
        None => sd.wait().await,
    }
    notifier.notify("STOPPING=1");
    for t in tasks.hardware {
        join_task("sensor source", t, &mut counters).await;
    }
    let c = join_task("estimator", tasks.estimator, &mut counters).await;
    counters.merge(&c);
    if let Some(r) = tasks.recorder {
        match r.await {
            Ok(c) => counters.merge(&c),
            Err(_) => {
                tracing::error!("recorder thread failed");
                counters.bump(crate::estimator::assembly::Counter::TaskFailed);
            }
        }
    }
    let (c, truth) = join_task("trace/truth tee", tasks.tee, &mut counters).await;
    counters.merge(&c);
    if let Some(l) = tasks.listener {
        let c = join_task("mavlink listener", l, &mut counters).await;
        counters.merge(&c);
    }
    if let Some(m) = tasks.mocap {
        let c = join_task("mocap listener", m, &mut counters).await;
        counters.merge(&c);
    }
    let c = join_task("sink", tasks.sink, &mut counters).await;
    counters.merge(&c);
    if let Some(w) = tasks.watchdog {
        join_task("watchdog", w, &mut counters).await;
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
}

/// Runs until `stop` resolves or a finite source ends; returns the summary.
pub async fn run(
    cfg: Config,
    plan: Plan,
    out: Box<dyn Write + Send>,
    stop: impl std::future::Future<Output = ()>,
) -> Result<RunSummary, DaemonError> {
    let mut stop = std::pin::pin!(stop);
    // A stop during start-up (a model still loading) ends the run before it began.
    let running = tokio::select! {
        r = start(cfg, plan, out) => r?,
        _ = &mut stop => {
            tracing::info!("stopped during start-up");
            return Ok(RunSummary::default());
        }
    };
    let sd = running.shutdown.clone();
    let mut joined = Box::pin(running.join());
    tokio::select! {
        s = &mut joined => return Ok(s),
        _ = stop => sd.trigger(),
    }
    Ok(joined.await)
}

/// The signals that stop the daemon cleanly, by name: SIGTERM (systemd), SIGINT (Ctrl-C),
/// SIGHUP (the terminal or session went away) and SIGQUIT. Left to their default action,
/// SIGHUP and SIGQUIT would kill the process without `STOPPING=1` or the last message
/// (and systemd counts a death by SIGHUP as a clean exit anyway).
const STOP_SIGNALS: [(tokio::signal::unix::SignalKind, &str); 4] = [
    (tokio::signal::unix::SignalKind::terminate(), "SIGTERM"),
    (tokio::signal::unix::SignalKind::interrupt(), "SIGINT"),
    (tokio::signal::unix::SignalKind::hangup(), "SIGHUP"),
    (tokio::signal::unix::SignalKind::quit(), "SIGQUIT"),
];

/// Installs the handlers of [`STOP_SIGNALS`] now (so none of them can kill the process
/// from here on) and returns the future that resolves, logging its name, at the first one.
fn stop_signals() -> Result<impl std::future::Future<Output = ()>, DaemonError> {
    let mut streams = Vec::with_capacity(STOP_SIGNALS.len());
    for (kind, name) in STOP_SIGNALS {
        let s = tokio::signal::unix::signal(kind).map_err(|source| DaemonError::Io {
            context: format!("{name} handler"),
            source,
        })?;
        streams.push((s, name));
    }
    Ok(async move {
        let name = std::future::poll_fn(|cx| {
            for (s, name) in streams.iter_mut() {
                if s.poll_recv(cx).is_ready() {
                    return std::task::Poll::Ready(*name);
                }
            }
            std::task::Poll::Pending
        })
        .await;
        tracing::info!("{name}: shutting down");
    })
}

/// The binary's entry for `tetherloc run` and `tetherloc sitl`: a current-thread runtime,
/// [`STOP_SIGNALS`] as the shutdown signal, estimates on standard output in dry-run.
pub fn main_run(cfg: Config, plan: Plan) -> Result<RunSummary, DaemonError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| DaemonError::Io {
            context: "tokio runtime".into(),
            source,
        })?;
    let summary = rt.block_on(async {
        let stop = stop_signals()?;
        run(
            cfg,
            plan,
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
