//! The estimator task: the single owner of the estimator state (sample [`Assembler`],
//! the pure [`Pipeline`] and the consistency [`Monitor`], which follows it in sample
//! order exactly as in `replay`/`evaluate`). It turns [`Input`]s into [`Output`]s, counts and rate-limits
//! every reason a reading produced no estimate, ticks every 250 ms for the watchdog's
//! [`Liveness`] and the periodic status line, and ends when the last input sender is gone.

use crate::daemon::notify::Notifier;
use crate::daemon::recorder;
use crate::daemon::runtime::{Clock, Delivery, Input, Liveness, Output};
use crate::estimator::assembly::{Assembled, Assembler, Counter, Counters, RateLimiter};
use crate::estimator::consistency::Monitor;
use crate::estimator::fused::Outcome;
use crate::estimator::pipeline::Pipeline;
use crate::estimator::velocity::VelocityFilter;
use crate::flightlog::LogRow;
use crate::gp::load::GpUse;
use crate::sensors::mocap::LiveTruth;
use nalgebra::Vector3;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// What the estimator task owns.
pub struct EstimatorParams {
    /// The pure pipeline (with the GP corrector when one is used).
    pub pipe: Pipeline,
    /// Whether the GP is part of the estimates (copied into every [`Output`]).
    pub gp: GpUse,
    /// Sample assembly from the hardware sources' readings.
    pub asm: Assembler,
    /// At most one log line per reason per this interval (s).
    pub log_interval_s: f64,
    /// Interval of the status line (and systemd `STATUS=`) (s).
    pub status_interval_s: f64,
    /// systemd notifications, when started by systemd.
    pub notifier: Option<Arc<Notifier>>,
    /// Ticks of the loop, read by the watchdog task.
    pub live: Arc<Liveness>,
    /// Whether a full sink queue makes the task wait or drop (chosen by the source).
    pub delivery: Delivery,
    /// The newest reason a reading made no estimate, and when (s): the MAVLink link tells
    /// the pilot why estimates stopped.
    pub rejections: watch::Sender<Option<(Counter, f64)>>,
    /// `--record`: every sample run, as a log row, to the recorder (same delivery).
    pub record: Option<mpsc::Sender<LogRow>>,
    /// `[mocap] source`: the newest mocap pose is the truth of each sample (recorded in
    /// the `gt_*` columns, compared in the output) instead of the source's.
    pub mocap: Option<LiveTruth>,
    /// `[mavlink] velocity`: the velocity filter every estimate goes through, in sample
    /// order (its velocity rides with the estimate to the sinks).
    pub velocity: Option<VelocityFilter>,
}

/// What the log says when a reading made no estimate (and the reason is passed on).
const NO_ESTIMATE: &str = "no estimate";

/// Runs until every input sender is gone; returns the counters.
pub async fn estimator(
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
        delivery,
        rejections,
        mut record,
        mut mocap,
        mut velocity,
    } = p;
    let mut monitor = Monitor::new(pipe.params.monitor);
    let mut counters = Counters::default();
    let mut limiter = RateLimiter::new(log_interval_s);
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut next_status_s = status_interval_s;
    // Counts `reason` and logs it at most once per interval: `what` says what happened.
    let mut note =
        |counters: &mut Counters, what: &str, reason: Counter, detail: &dyn std::fmt::Display| {
            let n = counters.bump(reason);
            if what == NO_ESTIMATE {
                rejections.send_replace(Some((reason, clock.now_s())));
            }
            if let Some(suppressed) = limiter.check(reason, clock.now_s()) {
                tracing::warn!("{what}: {reason}: {detail} (total {n}, {suppressed} not logged)");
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
                    let mut status = format!("t={now:.0} s {}", counters.summary());
                    if let Some(w) = monitor.weight().filter(|w| w.learns()) {
                        // The tether's weight learnt so far (estimator::weight).
                        status.push_str(&format!(" tether_weight={:.3}", w.scale()));
                    }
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
                note(&mut counters, NO_ESTIMATE, reason, &"bad reading");
                continue;
            }
            Input::Event { counter, detail } => {
                note(&mut counters, "source", counter, &detail);
                continue;
            }
            Input::Mocap { t_s, p_base_m } => {
                if let Some(m) = &mut mocap {
                    m.push(t_s, p_base_m);
                    counters.bump(Counter::MocapPoses);
                }
                continue;
            }
            Input::Reading(r) => match asm.push(r) {
                Assembled::Updated => continue,
                Assembled::Refused(reason) => {
                    note(
                        &mut counters,
                        NO_ESTIMATE,
                        reason,
                        &"part of the sample too old or missing",
                    );
                    continue;
                }
                Assembled::Sample {
                    sample,
                    truth_base_m,
                    note: counted,
                } => {
                    if let Some(c) = counted {
                        note(
                            &mut counters,
                            "the static base attitude instead of the rover's",
                            c,
                            &"the rover's ATTITUDE too old or missing",
                        );
                    }
                    (sample, truth_base_m)
                }
            },
        };
        // With live motion capture its pose is the truth, the source's (the simulator's)
        // is not used.
        let truth = match &mocap {
            None => truth,
            Some(m) => {
                let t = m.at(sample.t_s);
                if t.is_none() {
                    note(
                        &mut counters,
                        "ground truth",
                        Counter::GtMissing,
                        &"no mocap pose within [mocap] max_age_ms of the sample: gt_* left empty",
                    );
                }
                t
            }
        };
        let result = monitor.estimate(&pipe, &sample);
        if let Some(tx) = &record {
            let row = recorder::record_row(&sample, result.as_ref().ok(), truth);
            let sent = match delivery {
                Delivery::Wait => tx.send(row).await.map_err(|_| true),
                Delivery::DropWhenFull => tx
                    .try_send(row)
                    .map_err(|e| matches!(e, mpsc::error::TrySendError::Closed(_))),
            };
            match sent {
                Ok(()) => {}
                // The recorder is gone (it only ends with its queue): stop recording.
                Err(true) => record = None,
                Err(false) => {
                    counters.bump(Counter::RecordQueueFull);
                }
            }
        }
        match result {
            Ok(estimate) => {
                counters.bump(Counter::Estimates);
                if let Some(Outcome::Inconsistent { residual_sigma }) = estimate.fusion {
                    let why = format!("tension and angles disagree by {residual_sigma:+.1} sigma");
                    note(
                        &mut counters,
                        "closed form instead of the fused estimate",
                        Counter::FusedInconsistent,
                        &why,
                    );
                }
                for check in estimate.checks.iter() {
                    note(
                        &mut counters,
                        "covariance grown",
                        Counter::inflated(check),
                        &"the measurements disagree with the catenary model",
                    );
                }
                let truth_ned_m = truth.map(|g| pipe.params.frame.point_to_ned(&Vector3::from(g)));
                let velocity = velocity.as_mut().and_then(|f| {
                    let sensor = pipe.params.frame.covariance_to_ned(&estimate.sensor_cov_m2);
                    f.update(
                        estimate.t_s,
                        &estimate.position_ned_m,
                        &estimate.covariance_ned_m2,
                        &sensor,
                        !estimate.checks.is_empty(),
                    )
                });
                let o = Output {
                    estimate,
                    truth_ned_m,
                    gp,
                    velocity,
                };
                if !delivery.deliver(&out, o).await {
                    counters.bump(Counter::OutputQueueFull);
                }
            }
            Err(rej) => note(&mut counters, NO_ESTIMATE, Counter::from(&rej), &rej),
        }
    }
    counters
}
