//! Live motion-capture ground truth (issue 13, item 2a): the daemon on the simulator with
//! `--record`, a mock autopilot and a mock mocap bridge on loopback (OS-chosen ports,
//! tokio paused time). The bridge sends the simulator's truth as a mocap system sees it —
//! the tracked body's pose in the z-up mocap frame, the base 40° and (2, −1, 0.3) m away,
//! the attachment 10 cm below the body — encoded here by hand as the bridge would
//! (ATT_POS_MOCAP in NED / body FRD, or ODOMETRY in LOCAL_FRD), at 100 Hz halfway between
//! the samples. The recording's `gt_*` columns must be exactly the pose sent last before
//! each sample, moved back into the base frame by the daemon, hence the simulator's truth;
//! PX4's own ODOMETRY must never be taken for it; when the stream stops, rows get empty
//! `gt_*` and `gt_missing` grows while the estimates go on; `train` and `evaluate` take
//! the recording.

#[allow(dead_code)]
mod common;

use common::px4_heartbeat;
use mavlink::dialects::common::*;
use mavlink::{MavHeader, MavlinkReader};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tetherloc::cli::run::RunArgs;
use tetherloc::config::Config;
use tetherloc::daemon::{self, Clock};
use tetherloc::estimator::assembly::{Counter, Counters};
use tetherloc::flightlog::{read_log, LogRow};
use tetherloc::sensors::mocap::MocapFrame;
use tetherloc::sim::FlightSim;
use tokio::net::UdpSocket;

/// The mocap bridge's MAVLink ids.
const BRIDGE: (u8, u8) = (1, 158);
/// The autopilot's.
const PX4: (u8, u8) = (1, 1);
/// Mocap period and its offset from the samples' 20 ms grid (s).
const MOCAP_PERIOD_S: f64 = 0.01;
const MOCAP_PHASE_S: f64 = 0.005;

/// The configuration of both flights: `[frame]` as in the MAVLink tests, `[mocap]` with
/// the frame above, plus `extra` keys of `[mocap]`.
fn config(extra: &str) -> Config {
    let text = format!(
        "[frame]\nbase_bearing_deg = 30.0\nbase_offset_ned_m = [1.0, -2.0, 0.5]\n\
         [mocap]\ncomponent_id = {}\nattach_body_m = [0.0, 0.0, -0.1]\n\
         base_origin_m = [2.0, -1.0, 0.3]\nbase_yaw_deg = 40.0\n{extra}",
        BRIDGE.1
    );
    Config::parse(&text, Path::new("mocap.toml")).unwrap()
}

/// The same frame, written out by hand (not read from the configuration).
fn frame() -> MocapFrame {
    MocapFrame {
        base_origin_m: Vector3::new(2.0, -1.0, 0.3),
        base_yaw_rad: 40f64.to_radians(),
        attach_body_m: Vector3::new(0.0, 0.0, -0.1),
    }
}

/// One MAVLink 2 frame from `(system, component)`.
fn frame_from(ids: (u8, u8), seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut buf = Vec::new();
    let h = MavHeader {
        system_id: ids.0.into(),
        component_id: ids.1,
        sequence: seq,
    };
    mavlink::write_v2_msg(&mut buf, h, msg).unwrap();
    buf
}

/// The simulator's truth (attachment point, base frame) at daemon time `tau_s`, the rows
/// being paced from time 0: linear between the 50 Hz rows.
fn truth_at(rows: &[LogRow], tau_s: f64) -> Vector3<f64> {
    let t = rows[0].t_s + tau_s;
    let k = rows
        .partition_point(|r| r.t_s <= t)
        .clamp(1, rows.len() - 1);
    let (a, b) = (&rows[k - 1], &rows[k]);
    let w = (t - a.t_s) / (b.t_s - a.t_s);
    Vector3::from(a.gt_m.unwrap()) * (1.0 - w) + Vector3::from(b.gt_m.unwrap()) * w
}

/// The tracked body's attitude, body FLU → base: tilting and turning, so that the
/// attachment offset moves.
fn body_attitude(tau_s: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(0.15 * tau_s.sin(), -0.1 * (0.7 * tau_s).cos(), 0.4 * tau_s)
}

/// How the bridge encodes a z-up mocap pose: the position and the body's FRD axes,
/// each vector turned into `world` (`ned`: ENU → NED is `(y, x, −z)`; else LOCAL_FRD, its
/// FLU twin's `(x, −y, −z)`), `f32` on the wire.
fn encode_pose(p: Vector3<f64>, q: UnitQuaternion<f64>, ned: bool) -> ([f32; 3], [f32; 4]) {
    let to_world = |v: Vector3<f64>| {
        if ned {
            Vector3::new(v.y, v.x, -v.z)
        } else {
            Vector3::new(v.x, -v.y, -v.z)
        }
    };
    let r = q.to_rotation_matrix();
    let m = Matrix3::from_columns(&[
        to_world(r * Vector3::x()),
        to_world(-(r * Vector3::y())),
        to_world(-(r * Vector3::z())),
    ]);
    let qw = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
    let pw = to_world(p);
    (
        [pw.x as f32, pw.y as f32, pw.z as f32],
        [qw.w as f32, qw.i as f32, qw.j as f32, qw.k as f32],
    )
}

/// PX4's own ODOMETRY: a pose nowhere near the drone's.
fn px4_odometry() -> MavMessage {
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        x: 50.0,
        y: -40.0,
        z: -30.0,
        q: [1.0, 0.0, 0.0, 0.0],
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_NAIVE,
        quality: 100,
        ..Default::default()
    })
}

/// The bridge's message for the pose whose attachment point is `p_base`.
fn mocap_msg(odometry: bool, p_base: Vector3<f64>, tau_s: f64) -> MavMessage {
    let f = frame();
    let q = f.attitude_in_mocap(&body_attitude(tau_s));
    let body = f.body_in_mocap(&p_base, &q);
    let (p, q) = encode_pose(body, q, !odometry);
    if odometry {
        MavMessage::ODOMETRY(ODOMETRY_DATA {
            x: p[0],
            y: p[1],
            z: p[2],
            q,
            frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_MOCAP,
            quality: 100,
            ..Default::default()
        })
    } else {
        MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
            time_usec: 1_700_000_000_000_000 + (tau_s * 1e6) as u64, // the bridge's clock
            q,
            x: p[0],
            y: p[1],
            z: p[2],
            covariance: [f32::NAN; 21],
        })
    }
}

/// How a flight is set up.
struct Flight {
    /// ODOMETRY on `[mocap] address` (else ATT_POS_MOCAP on the autopilot's link).
    odometry: bool,
    /// Simulated seconds flown.
    duration_s: f64,
    /// The bridge stops sending after this daemon time (s).
    mocap_until_s: f64,
    /// The recording.
    record: PathBuf,
    /// The simulator's seed.
    seed: u64,
}

/// What a flight left.
struct Flown {
    /// The recording.
    recorded: Vec<LogRow>,
    /// The simulator's rows of the same flight (deterministic).
    sim: Vec<LogRow>,
    /// Every pose the bridge sent: daemon time and the attachment point meant (m, base).
    sent: Vec<(f64, Vector3<f64>)>,
    /// Arrival times of the position messages at the mock autopilot (s).
    vpe_s: Vec<f64>,
    /// PX4 ODOMETRY messages sent where the mocap poses go.
    px4_odometry_sent: usize,
    counters: Counters,
}

/// Flies the simulator with `--record` against the mocks.
async fn fly(f: Flight) -> Flown {
    let extra = if f.odometry {
        "source = \"odometry\"\naddress = \"udpin:127.0.0.1:0\"\n"
    } else {
        "source = \"att_pos_mocap\"\n"
    };
    let cfg = config(extra);
    let router = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let args = RunArgs {
        sim: true,
        mavlink: Some(format!("udpout:{}", router.local_addr().unwrap())),
        duration: Some(f.duration_s),
        pace: 1.0,
        record: Some(f.record.clone()),
        record_max_mb: 256,
        record_max_files: 16,
        ..RunArgs::default()
    };
    let mut args = args;
    args.sim_args.seed = f.seed;
    let mut sim = FlightSim::new(&args.sim_args.spec().unwrap(), &cfg.sim);
    let sim_rows: Vec<LogRow> = std::iter::from_fn(|| sim.next_sample()).collect();
    let plan = args.plan(&cfg).unwrap();
    let running = daemon::start(cfg, plan, Box::new(std::io::sink()))
        .await
        .unwrap();
    let clock = running.clock;
    let link_port = running.mavlink_addr.unwrap().port();
    let to_link: SocketAddr = format!("127.0.0.1:{link_port}").parse().unwrap();
    // ODOMETRY goes to the mocap's own address, from its own socket; ATT_POS_MOCAP rides
    // on the autopilot's link, from the autopilot's socket (a router's view).
    let (bridge_sock, to_bridge) = match running.mocap_addr {
        Some(a) => (
            Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap()),
            SocketAddr::from(([127, 0, 0, 1], a.port())),
        ),
        None => (router.clone(), to_link),
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let vpe = Arc::new(Mutex::new(Vec::new()));
    let autopilot = tokio::spawn(mock_autopilot(
        router.clone(),
        to_link,
        clock,
        vpe.clone(),
        stop_rx.clone(),
    ));
    let rows = sim_rows.clone();
    let odometry = f.odometry;
    // Not after the flight: the daemon stops at its end.
    let until = f.mocap_until_s.min(f.duration_s);
    let bridge = tokio::spawn(async move {
        let (mut sent, mut px4_sent) = (Vec::new(), 0usize);
        let mut seq = 0u8;
        for j in 0.. {
            let tau = MOCAP_PHASE_S + j as f64 * MOCAP_PERIOD_S;
            if tau > until {
                break;
            }
            tokio::time::sleep_until(clock.instant_at(tau)).await;
            let p = truth_at(&rows, tau);
            seq = seq.wrapping_add(1);
            let m = mocap_msg(odometry, p, tau);
            let _ = bridge_sock
                .send_to(&frame_from(BRIDGE, seq, &m), to_bridge)
                .await;
            sent.push((tau, p));
            // PX4's ODOMETRY, interleaved where the poses go, every third period.
            if j % 3 == 0 {
                let _ = bridge_sock
                    .send_to(&frame_from(PX4, seq, &px4_odometry()), to_bridge)
                    .await;
                px4_sent += 1;
            }
        }
        (sent, px4_sent)
    });
    let summary = running.join().await;
    let _ = stop_tx.send(true);
    autopilot.await.unwrap();
    let (sent, px4_odometry_sent) = bridge.await.unwrap();
    let vpe_s = vpe.lock().unwrap().clone();
    eprintln!("counters: {}", summary.counters.summary());
    Flown {
        recorded: read_log(&f.record).unwrap(),
        sim: sim_rows,
        sent,
        vpe_s,
        px4_odometry_sent,
        counters: summary.counters,
    }
}

/// A mock PX4: heartbeats at 1 Hz and its own ODOMETRY at 30 Hz to the daemon's link,
/// the arrival times of the position messages it receives.
async fn mock_autopilot(
    sock: Arc<UdpSocket>,
    to: SocketAddr,
    clock: Clock,
    vpe: Arc<Mutex<Vec<f64>>>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut hb = tokio::time::interval(Duration::from_secs(1));
    let mut odo = tokio::time::interval(Duration::from_millis(33));
    let mut buf = vec![0u8; 4096];
    let mut seq = 0u8;
    loop {
        let out = tokio::select! {
            _ = stop.changed() => return,
            r = sock.recv_from(&mut buf) => {
                let Ok((n, _)) = r else { continue };
                let mut rd = MavlinkReader::new(&buf[..n]);
                while let Ok((_, m)) = rd.read_any_message::<MavMessage>() {
                    if matches!(m, MavMessage::VISION_POSITION_ESTIMATE(_)) {
                        vpe.lock().unwrap().push(clock.now_s());
                    }
                }
                continue;
            }
            _ = hb.tick() => px4_heartbeat(MavState::MAV_STATE_STANDBY),
            _ = odo.tick() => px4_odometry(),
        };
        seq = seq.wrapping_add(1);
        let _ = sock.send_to(&frame_from(PX4, seq, &out), to).await;
    }
}

/// The pose the daemon must have written for a sample at `tau_s`: the last one sent
/// before it, when at most 50 ms (`[mocap] max_age_ms`) old.
fn expected(sent: &[(f64, Vector3<f64>)], tau_s: f64) -> Option<(f64, Vector3<f64>)> {
    let k = sent.partition_point(|(t, _)| *t <= tau_s);
    let (t, p) = sent.get(k.checked_sub(1)?)?;
    (tau_s - t <= 0.05).then_some((*t, *p))
}

/// Every recorded row is a simulator row at its paced time, with the truth expected.
fn check_truth(f: &Flown) -> usize {
    assert!(f.recorded.len() > 400, "{} rows", f.recorded.len());
    let t0 = f.sim[0].t_s;
    let mut with_gt = 0;
    for (k, r) in f.recorded.iter().enumerate() {
        let s = &f.sim[k];
        // Paced from daemon time 0 (the premise of `truth_at`).
        assert!(
            (r.t_s - (s.t_s - t0)).abs() < 1e-9,
            "row {k}: {} vs {}",
            r.t_s,
            s.t_s
        );
        match (r.gt_m, expected(&f.sent, r.t_s)) {
            (Some(gt), Some((t_sent, want))) => {
                let gt = Vector3::from(gt);
                // The pose sent, moved back by the daemon: f32 on the wire.
                assert!(
                    (gt - want).norm() < 1e-5,
                    "row {k} at {}: {gt} vs {want}",
                    r.t_s
                );
                // …and the simulator's own truth of that sample, as far as the drone
                // (under 1.5 m/s) moved since the pose was sent.
                let truth = Vector3::from(s.gt_m.unwrap());
                let moved = 1e-3 + 1.5 * (r.t_s - t_sent);
                assert!(
                    (gt - truth).norm() < moved,
                    "row {k}: {gt} vs truth {truth}"
                );
                with_gt += 1;
            }
            (None, None) => {}
            (got, want) => panic!("row {k} at {}: gt {got:?}, expected {want:?}", r.t_s),
        }
    }
    with_gt
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("mocap-live-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn bin_ok(args: &[&str]) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tetherloc"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// ATT_POS_MOCAP on the autopilot's link, stopping at 12 s of a 20 s flight.
#[tokio::test(start_paused = true)]
async fn att_pos_mocap_becomes_the_recorded_truth_and_its_stop_empties_it() {
    let dir = scratch("apm");
    let rec = dir.join("flight.csv");
    let f = fly(Flight {
        odometry: false,
        duration_s: 20.0,
        mocap_until_s: 12.0,
        record: rec.clone(),
        seed: 1,
    })
    .await;
    let with_gt = check_truth(&f);
    let n = f.recorded.len();
    let c = &f.counters;
    // Up to 12 s (but the first row, before the first pose): the truth; after 12.05 s none.
    for r in &f.recorded {
        assert_eq!(
            r.gt_m.is_some(),
            r.t_s > 0.0 && r.t_s <= 12.05,
            "row at {} s",
            r.t_s
        );
    }
    assert!((590..=602).contains(&with_gt), "{with_gt} rows with truth");
    assert_eq!(c.get(Counter::GtMissing), (n - with_gt) as u64);
    assert!(c.get(Counter::GtMissing) > 350);
    assert_eq!(c.get(Counter::MocapPoses), f.sent.len() as u64);
    assert_eq!(c.get(Counter::Recorded), n as u64);
    // The estimates went on after the mocap stopped: about 30 Hz to the autopilot.
    let after = f.vpe_s.iter().filter(|&&t| t > 12.5).count();
    assert!(
        after > 150,
        "{after} position messages after the mocap stopped"
    );
    // PX4's ODOMETRY on the same link is not the configured message: never taken.
    assert_eq!(c.get(Counter::MocapOtherSender), 0);

    // A second flight (another seed, the mocap throughout), then train and evaluate take
    // the recordings (rows without truth are skipped).
    let rec2 = dir.join("flight2.csv");
    let f2 = fly(Flight {
        odometry: false,
        duration_s: 10.0,
        mocap_until_s: f64::INFINITY,
        record: rec2.clone(),
        seed: 2,
    })
    .await;
    assert_eq!(check_truth(&f2), f2.recorded.len() - 1);
    let model = dir.join("model.json");
    bin_ok(&[
        "train",
        rec.to_str().unwrap(),
        rec2.to_str().unwrap(),
        "-o",
        model.to_str().unwrap(),
        "--inducing",
        "20",
        "--epochs",
        "5",
        "--batch",
        "300",
    ]);
    assert!(model.exists());
    let e = bin_ok(&["evaluate", rec.to_str().unwrap(), rec2.to_str().unwrap()]);
    eprintln!("{e}");
    assert!(e.to_lowercase().contains("rmse"), "{e}");
}

/// ODOMETRY (LOCAL_FRD) on a link of its own, PX4's own ODOMETRY interleaved on it and on
/// the autopilot's link: only the bridge's poses are the truth.
#[tokio::test(start_paused = true)]
async fn odometry_on_its_own_address_from_the_bridge_only() {
    let dir = scratch("odometry");
    let f = fly(Flight {
        odometry: true,
        duration_s: 10.0,
        mocap_until_s: f64::INFINITY,
        record: dir.join("flight.csv"),
        seed: 3,
    })
    .await;
    let with_gt = check_truth(&f);
    let n = f.recorded.len();
    // Every row but the first (before the first pose) has the bridge's truth.
    assert_eq!(with_gt, n - 1);
    let c = &f.counters;
    assert_eq!(c.get(Counter::GtMissing), 1);
    assert!(f.px4_odometry_sent > 300);
    assert_eq!(
        c.get(Counter::MocapOtherSender),
        f.px4_odometry_sent as u64,
        "each of PX4's ODOMETRY on the mocap link refused"
    );
    assert_eq!(c.get(Counter::MocapPoses), f.sent.len() as u64);
    assert_eq!(c.get(Counter::MocapBadPose), 0);
}
