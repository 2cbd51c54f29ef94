//! The SITL link (`tetherloc sitl`) against a mock PX4 on loopback: the mock answers like
//! PX4 SIH (HEARTBEAT, TIMESYNC requests, HIL_STATE_QUATERNION once requested, with PX4's
//! 1e-7° / mm quantisation) while its vehicle flies take-off, an outward leg and a circle
//! around the base; it records the VISION_POSITION_ESTIMATEs it gets back and compares
//! them with its own truth, mapped by hand into the base's NED frame.

mod common;

use common::{bearing30_config, bearing30_to_ned, encode, px4_heartbeat, timesync_request};
use mavlink::dialects::common::*;
use mavlink::MavlinkReader;
use nalgebra::{UnitQuaternion, Vector3};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tetherloc::cli::sitl::SitlArgs;
use tetherloc::config::Config;
use tetherloc::daemon;
use tokio::net::UdpSocket;
use tokio::time::Instant;

const LAT0_DEG: f64 = 47.397742;
const LON0_DEG: f64 = 8.545594;
const ALT0_M: f64 = 488.0;
const R_EARTH_M: f64 = 6_371_000.0;
/// Attachment point below the centre of gravity (body FRD z, m): `--attach 0 0 0.1`.
const ATTACH_Z_M: f64 = 0.10;

/// The mock vehicle's centre of gravity (NED from its start on the ground, m), velocity
/// (m/s) and attitude (FRD → NED) at `t` s. The base's horizontal position is `base`.
fn vehicle(t: f64, base: [f64; 2], dir0: f64) -> (Vector3<f64>, Vector3<f64>, UnitQuaternion<f64>) {
    let t1 = 2.0 / 0.3; // rise to 2 m at 0.3 m/s
    let t2 = t1 + 7.0; // then 1.4 m outwards at 0.2 m/s
    let (h, vh) = if t < t1 { (0.3 * t, 0.3) } else { (2.0, 0.0) };
    let (r, vr) = if t < t1 {
        (0.1, 0.0)
    } else if t < t2 {
        (0.1 + 0.2 * (t - t1), 0.2)
    } else {
        (1.5, 0.0)
    };
    let w = if t < t2 { 0.0 } else { 0.2 / 1.5 };
    let th = dir0 + w * (t - t2).max(0.0);
    let (s, c) = th.sin_cos();
    let pos = Vector3::new(base[0] + r * c, base[1] + r * s, -h);
    let vel = Vector3::new(vr * c - r * w * s, vr * s + r * w * c, -vh);
    let q = UnitQuaternion::from_euler_angles(
        4f64.to_radians() * (0.7 * t).sin(),
        3f64.to_radians() * (0.5 * t).cos(),
        30f64.to_radians() + 0.2 * (0.05 * t).sin(),
    );
    (pos, vel, q)
}

/// PX4's quantised message for a state.
fn hil(usec: u64, pos: &Vector3<f64>, vel: &Vector3<f64>, q: &UnitQuaternion<f64>) -> MavMessage {
    let lat = LAT0_DEG + (pos.x / R_EARTH_M).to_degrees();
    let lon = LON0_DEG + (pos.y / (R_EARTH_M * LAT0_DEG.to_radians().cos())).to_degrees();
    let alt = ALT0_M - pos.z;
    MavMessage::HIL_STATE_QUATERNION(HIL_STATE_QUATERNION_DATA {
        time_usec: usec,
        attitude_quaternion: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: (alt * 1e3).round() as i32,
        vx: (vel.x * 100.0).round() as i16,
        vy: (vel.y * 100.0).round() as i16,
        vz: (vel.z * 100.0).round() as i16,
        ..Default::default()
    })
}

#[derive(Default)]
struct MockLog {
    /// Position messages received: arrival (s since mock start) and message.
    vpe: Vec<(f64, VISION_POSITION_ESTIMATE_DATA)>,
    /// SET_MESSAGE_INTERVAL requests: (message id, interval µs).
    intervals: Vec<(f32, f32)>,
    /// Truth sent: (s since mock start, attachment point NED from its start).
    truth: Vec<(f64, Vector3<f64>)>,
    heartbeats: usize,
    /// TIMESYNC answers (`tc1` ≠ 0) received.
    timesync_replies: usize,
}

/// Mock PX4 SIH: streams the truth at the requested rate once asked, with a gap of
/// `gap` (start, length in s) in it; `stamped = false` leaves `time_usec` at 0 as PX4
/// v1.16 does. `queued = true` makes the gap a stall of the daemon instead: the vehicle
/// flies on, and the states of the gap arrive all at once at its end (as a loaded machine
/// delivered them in issue 16). PX4's clock runs at `rate` × real time (lockstep SITL on a
/// busy machine runs slower): its TIMESYNC requests carry it, the vehicle flies in it and
/// the states are 20 ms of it apart.
#[allow(clippy::too_many_arguments)]
async fn mock_px4(
    sock: UdpSocket,
    log: Arc<Mutex<MockLog>>,
    base: [f64; 2],
    dir0: f64,
    gap: (f64, f64),
    stamped: bool,
    queued: bool,
    rate: f64,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut queue: Vec<MavMessage> = Vec::new();
    let t0 = Instant::now();
    let mut peer: Option<SocketAddr> = None;
    let mut buf = vec![0u8; 4096];
    let mut hb = tokio::time::interval(Duration::from_secs(1));
    let mut ts = tokio::time::interval(Duration::from_millis(100));
    let mut truth = tokio::time::interval(Duration::from_secs_f64(0.02 / rate));
    truth.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut truth_on = false;
    // The vehicle's clock starts with the truth stream (it sits on the ground before).
    let mut truth_start: Option<f64> = None;
    let mut seq = 0u8;
    let attach0 = vehicle(0.0, base, dir0).0 + Vector3::new(0.0, 0.0, ATTACH_Z_M);
    loop {
        let out: Option<MavMessage> = tokio::select! {
            _ = stop.changed() => return,
            r = sock.recv_from(&mut buf) => {
                let Ok((n, from)) = r else { continue };
                peer = Some(from);
                let t = t0.elapsed().as_secs_f64();
                let mut r = MavlinkReader::new(&buf[..n]);
                let mut l = log.lock().unwrap();
                while let Ok((_, msg)) = r.read_any_message::<MavMessage>() {
                    match msg {
                        MavMessage::VISION_POSITION_ESTIMATE(v) => l.vpe.push((t, v)),
                        MavMessage::HEARTBEAT(_) => l.heartbeats += 1,
                        MavMessage::TIMESYNC(t) if t.tc1 != 0 => l.timesync_replies += 1,
                        MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                            l.intervals.push((c.param1, c.param2));
                            truth_on |= c.param1 == 115.0;
                        }
                        _ => {}
                    }
                }
                None
            }
            _ = hb.tick() => Some(px4_heartbeat(MavState::MAV_STATE_ACTIVE)),
            _ = ts.tick() => Some(timesync_request((t0.elapsed().as_nanos() as f64 * rate) as i64)),
            _ = truth.tick(), if truth_on => {
                let t = t0.elapsed().as_secs_f64();
                let in_gap = t >= gap.0 && t < gap.0 + gap.1;
                if in_gap && !queued {
                    None
                } else {
                    let tv = (t - *truth_start.get_or_insert(t)) * rate;
                    let (p, v, q) = vehicle(tv, base, dir0);
                    let attach = p + q * Vector3::new(0.0, 0.0, ATTACH_Z_M);
                    log.lock().unwrap().truth.push((t, attach - attach0));
                    let usec = if stamped { 10_000_000 + (t * rate * 1e6) as u64 } else { 0 };
                    let m = hil(usec, &p, &v, &q);
                    if in_gap {
                        queue.push(m);
                        None
                    } else {
                        if let Some(p) = peer {
                            for m in queue.drain(..) {
                                seq = seq.wrapping_add(1);
                                let _ = sock.send_to(&encode(&m, seq), p).await;
                            }
                        }
                        Some(m)
                    }
                }
            }
        };
        if let (Some(m), Some(p)) = (out, peer) {
            seq = seq.wrapping_add(1);
            let _ = sock.send_to(&encode(&m, seq), p).await;
        }
    }
}

fn sitl_args(address: String, duration_s: f64) -> SitlArgs {
    SitlArgs {
        px4: Some(address),
        truth: None,
        output: None,
        seed: 7,
        gravity: 9.81,
        attach: vec![0.0, 0.0, ATTACH_Z_M],
        smoothing: 0.2,
        duration: Some(duration_s),
        trace: None,
        record_truth: None,
    }
}

/// The running mock PX4 ([`mock_px4`]): its address, log, stop switch and task.
type Mock = (
    SocketAddr,
    Arc<Mutex<MockLog>>,
    tokio::sync::watch::Sender<bool>,
    tokio::task::JoinHandle<()>,
);

/// Starts [`mock_px4`] on a loopback socket.
async fn spawn_mock(
    base: [f64; 2],
    dir0: f64,
    gap: (f64, f64),
    stamped: bool,
    queued: bool,
    rate: f64,
) -> Mock {
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let addr = sock.local_addr().unwrap();
    let log = Arc::new(Mutex::new(MockLog::default()));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mock = tokio::spawn(mock_px4(
        sock,
        log.clone(),
        base,
        dir0,
        gap,
        stamped,
        queued,
        rate,
        stop_rx,
    ));
    (addr, log, stop_tx, mock)
}

/// A mock PX4 for `cfg`'s pad, sending unstamped states (as PX4 v1.16) without a gap,
/// its clock at `rate` × real time.
async fn unstamped_mock(cfg: &Config, rate: f64) -> Mock {
    let pad_ned = Vector3::new(cfg.sim.pad_m[0], -cfg.sim.pad_m[1], -cfg.sim.pad_m[2]);
    let base = Vector3::new(0.0, 0.0, ATTACH_Z_M) - pad_ned;
    let dir0 = pad_ned.y.atan2(pad_ned.x);
    spawn_mock([base.x, base.y], dir0, (1e9, 0.0), false, false, rate).await
}

/// PX4's clock at 0.8 × real time, states unstamped as PX4 v1.16 sends them: the tether is
/// timed by PX4's clock (from its TIMESYNC requests), not by the states' arrival, so it
/// feels the vehicle's motion at the vehicle's own frequencies (sitl/README.md, finding
/// 14). The recorded states (`--record-truth`) are 20 ms of PX4 time apart while they
/// arrive 25 ms apart, and the estimates follow the vehicle.
#[tokio::test(start_paused = true)]
async fn sitl_link_times_the_tether_by_px4s_clock() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let cfg = Config::default();
    let (addr, log, stop_tx, mock) = unstamped_mock(&cfg, 0.8).await;
    let record =
        std::env::temp_dir().join(format!("tetherloc-px4clock-{}.csv", std::process::id()));
    let mut args = sitl_args(format!("udpout:{addr}"), 20.0);
    args.record_truth = Some(record.clone());
    let plan = args.run_args().unwrap().plan(&cfg).unwrap();
    let summary = daemon::run(cfg, plan, Box::new(std::io::sink()), std::future::pending())
        .await
        .unwrap();
    let _ = stop_tx.send(true);
    mock.await.unwrap();
    let text = std::fs::read_to_string(&record).unwrap();
    let _ = std::fs::remove_file(&record);
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert!(rows.len() > 700, "{} states", rows.len());
    let steps = |col: usize| {
        let mut d: Vec<f64> = rows.windows(2).map(|w| w[1][col] - w[0][col]).collect();
        d.sort_by(f64::total_cmp);
        (d[d.len() / 10], d[d.len() / 2], d[d.len() * 9 / 10])
    };
    let (tether, arrival) = (steps(0), steps(11));
    eprintln!("steps (p10, median, p90) s: tether {tether:?}, arrival {arrival:?}");
    assert!((arrival.1 - 0.025).abs() < 0.001, "{arrival:?}");
    assert!(
        (tether.0 - 0.02).abs() < 0.001 && (tether.2 - 0.02).abs() < 0.001,
        "{tether:?}"
    );
    // PX4's TIMESYNC requests timed the tether and went unanswered: answered, PX4 in
    // lockstep converged on a drifting offset and stamped the estimates up to 1.4 s in the
    // future (finding 15).
    assert_eq!(log.lock().unwrap().timesync_replies, 0);
    assert!(!log.lock().unwrap().vpe.is_empty());
    // The tether waited for PX4's clock for at most the first TIMESYNC period.
    let waited = summary
        .counters
        .get(tetherloc::estimator::assembly::Counter::TruthNoClock);
    assert!(waited <= 5, "{waited} states before PX4's clock");
    // And the estimates follow the vehicle (the daemon's own account of the truth).
    let t = &summary.truth;
    assert!(
        t.n > 400 && t.rmse_m() < 0.10,
        "{} estimates, RMSE {}",
        t.n,
        t.rmse_m()
    );
}

/// The real-time test below must not share the CPU with the simulated flights of the
/// paused-time tests (a CI machine has 2 cores): they take turns.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Flies `cfg`'s daemon in SITL against the mock for `duration_s` s (paused time); the
/// mock's log and the daemon's summary.
async fn fly_mock(
    cfg: Config,
    base: [f64; 2],
    dir0: f64,
    gap: (f64, f64),
    stamped: bool,
    queued: bool,
    duration_s: f64,
) -> (MockLog, daemon::RunSummary) {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (addr, log, stop_tx, mock) = spawn_mock(base, dir0, gap, stamped, queued, 1.0).await;
    let plan = sitl_args(format!("udpout:{addr}"), duration_s)
        .run_args()
        .unwrap()
        .plan(&cfg)
        .unwrap();
    let summary = daemon::run(cfg, plan, Box::new(std::io::sink()), std::future::pending())
        .await
        .unwrap();
    let _ = stop_tx.send(true);
    mock.await.unwrap();
    eprintln!("counters: {}", summary.counters.summary());
    let log = std::mem::take(&mut *log.lock().unwrap());
    (log, summary)
}

#[tokio::test(start_paused = true)]
async fn sitl_link_flies_a_mock_px4_on_the_tether_estimate() {
    let cfg = bearing30_config();
    let r = bearing30_to_ned();
    let pad = Vector3::from(cfg.sim.pad_m);
    let offset = Vector3::new(1.0, -2.0, 0.5);
    // Where the pad and the base are in the mock's frame (vehicle starts at its origin):
    // the attachment point starts 0.1 m below it, on the pad.
    let pad_ned = r * pad;
    let dir0 = pad_ned.y.atan2(pad_ned.x);
    let attach0 = Vector3::new(0.0, 0.0, ATTACH_Z_M);
    let base_mock = attach0 - pad_ned;
    let base = [base_mock.x, base_mock.y];

    let gap = (30.0, 1.0);
    let (log, summary) = fly_mock(cfg, base, dir0, gap, true, false, 60.0).await;

    // The truth was requested at 50 Hz; the attitude was not (it comes with the readings).
    assert!(
        log.intervals.contains(&(115.0, 20_000.0)),
        "{:?}",
        log.intervals
    );
    assert!(!log.intervals.iter().any(|(id, _)| *id == 31.0));
    assert!(log.heartbeats >= 55, "{} heartbeats", log.heartbeats);

    // 30 Hz of estimates while the truth flows (60 s, 1 s gap).
    let n = log.vpe.len();
    assert!((1500..=1800).contains(&n), "{n} VPE");

    // Each estimate against the mock's truth at its arrival (paused time: no latency),
    // mapped into the base's NED frame: pad position + displacement since start.
    let expected = |d: &Vector3<f64>| r * pad + offset + d;
    let mut sq = vec![];
    let mut in95 = 0;
    for (t, v) in &log.vpe {
        let i = log.truth.partition_point(|(tt, _)| tt <= t);
        assert!(i > 0, "an estimate before any truth at {t}");
        let (t_truth, d) = log.truth[i - 1];
        assert!(
            t - t_truth < 0.021,
            "estimate at {t} s, truth at {t_truth} s"
        );
        let p = Vector3::new(v.x as f64, v.y as f64, v.z as f64);
        let e = p - expected(&d);
        sq.push(e.norm_squared());
        let cov = v.covariance;
        // Diagonal position variances (PX4 reads only those), finite and positive.
        let var = Vector3::new(cov[0] as f64, cov[6] as f64, cov[11] as f64);
        assert!(var.iter().all(|x| x.is_finite() && *x > 0.0), "{var:?}");
        if (e.x * e.x / var.x + e.y * e.y / var.y + e.z * e.z / var.z)
            <= tetherloc::eval::metrics::CHI2_3_95
        {
            in95 += 1;
        }
        // Flying: the estimate is above the ground (NED down negative) after take-off.
        if *t > 7.0 {
            assert!(p.z < offset.z - 1.0, "z {} at {t} s", p.z);
        }
    }
    sq.sort_by(f64::total_cmp);
    let rmse = (sq.iter().sum::<f64>() / sq.len() as f64).sqrt();
    let p95 = sq[sq.len() * 95 / 100].sqrt();
    let frac = in95 as f64 / n as f64;
    eprintln!("sitl vs mock truth: RMSE {rmse:.4} m, p95 {p95:.4} m, in95 (diag) {frac:.3}");
    assert!(rmse < 0.10, "RMSE {rmse}");
    assert!(p95 < 0.18, "p95 {p95}");
    assert!(frac > 0.8, "in95 {frac}");
    // The daemon's own account (the simulator's truth) agrees.
    let t = &summary.truth;
    assert!(t.n as usize >= n, "{} vs {n}", t.n);
    assert!((t.rmse_m() - rmse).abs() < 0.02, "{} vs {rmse}", t.rmse_m());

    // The truth gap at 30 s: nothing stale sent, then a reset_counter step.
    let before = log.vpe.iter().rfind(|(t, _)| *t < gap.0 + 0.5).unwrap();
    let after = log.vpe.iter().find(|(t, _)| *t >= gap.0 + 0.5).unwrap();
    assert!(before.0 < gap.0 + 0.1, "last estimate at {} s", before.0);
    assert!(after.0 < gap.0 + gap.1 + 0.1, "resumed at {} s", after.0);
    assert_eq!(
        after.1.reset_counter,
        before.1.reset_counter.wrapping_add(1)
    );
}

/// A stall of the daemon with the states queued meanwhile (unstamped, as PX4 v1.16 sends
/// them): the burst at its end must not whip the simulated tether. Every estimate sent
/// in the 3 s after the stall stays within a few centimetres of the truth and inside
/// its own 3σ.
#[tokio::test(start_paused = true)]
async fn sitl_link_survives_a_stall_with_queued_states() {
    let cfg = Config::default();
    let pad_ned = Vector3::new(cfg.sim.pad_m[0], -cfg.sim.pad_m[1], -cfg.sim.pad_m[2]);
    let base = Vector3::new(0.0, 0.0, ATTACH_Z_M) - pad_ned;
    let gap = (25.0, 0.64);
    let dir0 = pad_ned.y.atan2(pad_ned.x);
    let (log, _) = fly_mock(cfg, [base.x, base.y], dir0, gap, false, true, 30.0).await;
    let pad = Vector3::new(pad_ned.x, pad_ned.y, pad_ned.z);
    // (estimates, worst error (m), beyond 3σ) of those that arrived in [a, b) s.
    let window = |a: f64, b: f64| {
        let (mut worst, mut beyond, mut n) = (0.0_f64, 0, 0);
        for (t, v) in log.vpe.iter().filter(|(t, _)| *t >= a && *t < b) {
            // The truth at the estimate's arrival (paused time: no latency).
            let i = log.truth.partition_point(|(tt, _)| tt <= t);
            let d = log.truth[i - 1].1;
            let e = Vector3::new(v.x as f64, v.y as f64, v.z as f64) - (pad + d);
            let c = v.covariance;
            let m2 = e.x * e.x / c[0] as f64 + e.y * e.y / c[6] as f64 + e.z * e.z / c[11] as f64;
            worst = worst.max(e.norm());
            beyond += usize::from(m2 > 3.0 * 9.0);
            n += 1;
        }
        (n, worst, beyond)
    };
    let before = window(gap.0 - 3.0, gap.0);
    let after = window(gap.0, gap.0 + gap.1 + 3.0);
    eprintln!(
        "3 s before the stall / after: (estimates, worst m, beyond 3σ) {before:?} / {after:?}"
    );
    assert!(after.0 > 30, "{after:?}");
    // Measured: worst 0.069 m in the 3 s before, 0.126 m after; 0.273 m after when the
    // burst was timed by arrival alone.
    assert!(after.1 < before.1 + 0.08, "{before:?} / {after:?}");
    assert_eq!(after.2, 0);
}

#[test]
fn sitl_refuses_other_sources() {
    let cfg = Config::default();
    let mut args = sitl_args("udpout:127.0.0.1:9".into(), 1.0)
        .run_args()
        .unwrap();
    args.dry_run = true;
    let e = args.plan(&cfg).err().unwrap();
    assert!(e.is_config() && e.to_string().contains("SITL"), "{e}");
}

/// The binary, end to end in real time: `tetherloc sitl --px4 udpout:… --duration 3`
/// against the mock (unstamped states, like PX4 v1.16), exits 0 by itself and reports
/// its accuracy.
#[tokio::test]
async fn sitl_binary_runs_against_a_mock_px4() {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (addr, log, stop_tx, mock) = unstamped_mock(&Config::default(), 1.0).await;
    let trace = std::env::temp_dir().join(format!("tetherloc-sitl-{}.jsonl", std::process::id()));
    let cmd = {
        let trace = trace.clone();
        tokio::task::spawn_blocking(move || {
            std::process::Command::new(env!("CARGO_BIN_EXE_tetherloc"))
                .args([
                    "sitl",
                    "--px4",
                    &format!("udpout:{addr}"),
                    "--duration",
                    "3",
                ])
                .arg("--trace")
                .arg(&trace)
                .output()
        })
    };
    let out = tokio::time::timeout(Duration::from_secs(30), cmd)
        .await
        .expect("tetherloc sitl ended by itself")
        .unwrap()
        .unwrap();
    let _ = stop_tx.send(true);
    mock.await.unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("estimates against the truth: RMSE"),
        "{stderr}"
    );
    // PX4 v1.16's unstamped states: said once, not once per state.
    assert_eq!(stderr.matches("without time_usec").count(), 1, "{stderr}");
    let n = log.lock().unwrap().vpe.len();
    assert!(n >= 40, "{n} VPE\n{stderr}");
    let lines = std::fs::read_to_string(&trace).unwrap();
    let _ = std::fs::remove_file(&trace);
    let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    assert_eq!(first["gp"], "off");
    assert!(first["err_m"].as_f64().unwrap() < 0.2, "{first}");
    assert!(lines.lines().count() >= n);
}
