//! What every daemon task shares: the [`Clock`], the [`Shutdown`] signal, the typed
//! messages between the tasks ([`Input`] to the estimator, [`Output`] from it), the
//! systemd watchdog's view of the estimator ([`Liveness`], [`WatchdogGate`]), the
//! [`RunSummary`] and the [`DaemonError`] of a daemon that could not start.
//!
//! A leaf module: it imports nothing else from the daemon, so every task may import it.

use crate::config::ConfigError;
use crate::estimator::assembly::{Counter, Counters, Reading};
use crate::estimator::pipeline::Estimate;
use crate::gp::load::GpUse;
use nalgebra::Vector3;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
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

/// Exponential back-off for retrying a failing device, socket or connection: each delay
/// doubles from `first` up to `max`; [`Backoff::reset`] after a success. Pure: the caller
/// sleeps.
#[derive(Debug, Clone)]
pub struct Backoff {
    /// The first delay, and the one after a reset.
    first: Duration,
    /// The longest delay.
    max: Duration,
    /// The next delay.
    next: Duration,
}

impl Backoff {
    /// Delays `first`, `2 first`, … up to `max`.
    pub fn new(first: Duration, max: Duration) -> Self {
        Self {
            first,
            max,
            next: first,
        }
    }
    /// The delay before the next attempt (and doubles the one after).
    pub fn next_delay(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        d
    }
    /// Back to the first delay (after a success).
    pub fn reset(&mut self) {
        self.next = self.first;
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

/// How the estimator hands estimates to the sink when the sink's queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Wait for room: recorded or simulated data, where every estimate counts and the
    /// source can wait.
    Wait,
    /// Drop the estimate and count `output_queue_full`: live data, where a late
    /// estimate is worth nothing and the estimator must never stall.
    DropWhenFull,
}

impl Delivery {
    /// Hands `o` to `tx`; `false` when it was dropped (queue full, or the sink gone).
    pub async fn deliver<T>(self, tx: &tokio::sync::mpsc::Sender<T>, o: T) -> bool {
        match self {
            Delivery::Wait => tx.send(o).await.is_ok(),
            Delivery::DropWhenFull => tx.try_send(o).is_ok(),
        }
    }
}

/// What a source sends to the estimator.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A reading.
    Reading(Reading),
    /// A reading that could not be used, and the counter it is counted under.
    Bad(Counter),
    /// Something a source saw that is worth counting and logging but is not a reading
    /// (the SITL tether pulled harder than the vehicle could): counted under `counter`,
    /// logged rate-limited with `detail`.
    Event {
        /// What it is counted under.
        counter: Counter,
        /// What to log.
        detail: String,
    },
    /// A motion-capture pose (`[mocap] source`), the ground truth of the samples near it.
    Mocap {
        /// Arrival time (s, daemon clock).
        t_s: f64,
        /// The tether attachment point in the base frame (m).
        p_base_m: [f64; 3],
    },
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
    /// The drone's velocity from the tether (`estimator::velocity`), when `[mavlink]
    /// velocity` is on and the filter knows it well enough.
    pub velocity: Option<crate::estimator::velocity::Velocity>,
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

/// Waits for a task: its result, or — when it panicked or was cancelled — `T::default()`
/// after logging the failure with the task's `name` and counting it as `task_failed`.
pub async fn join_task<T: Default>(name: &str, h: JoinHandle<T>, counters: &mut Counters) -> T {
    match h.await {
        Ok(v) => v,
        Err(e) => {
            tracing::error!("{name} task failed: {e}");
            counters.bump(Counter::TaskFailed);
            T::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[tokio::test]
    async fn a_panicking_task_is_logged_counted_and_defaulted() {
        let mut c = Counters::default();
        let h = tokio::spawn(async { panic!("boom") });
        let v: u32 = join_task("test", h, &mut c).await;
        assert_eq!((v, c.get(Counter::TaskFailed)), (0, 1));
        assert_eq!(
            join_task("ok", tokio::spawn(async { 7u32 }), &mut c).await,
            7
        );
    }
}
