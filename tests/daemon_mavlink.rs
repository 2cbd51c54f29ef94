//! The daemon in `--sim` mode against a mock autopilot on loopback (OS-chosen ports,
//! tokio paused time: simulated seconds cost no real time). The mock sends HEARTBEAT,
//! ATTITUDE_QUATERNION and TIMESYNC requests like PX4 and records what it receives.

mod common;

use common::{
    autopilot, bearing30_config, bearing30_to_ned, encode, px4_heartbeat, timesync_request,
};
use mavlink::dialects::common::*;
use mavlink::{MavHeader, MavlinkReader};
use nalgebra::Vector3;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tetherloc::cli::replay::estimate_rows;
use tetherloc::cli::run::RunArgs;
use tetherloc::config::Config;
use tetherloc::daemon::sources::Outage;
use tetherloc::daemon::{self, Plan};
use tetherloc::estimator::assembly::Counter;
use tetherloc::estimator::pipeline::Pipeline;
use tetherloc::flightlog::LogRow;
use tetherloc::sim::FlightSim;
use tokio::net::UdpSocket;
use tokio::time::Instant;

/// What the mock received, with its arrival time (s since the test start).
#[derive(Debug, Clone)]
struct Rx {
    t_s: f64,
    header: MavHeader,
    msg: MavMessage,
}

#[derive(Default)]
struct MockLog {
    rx: Vec<Rx>,
    /// Offsets daemon clock − mock clock (ns) from answered TIMESYNC exchanges.
    offsets_ns: Vec<i64>,
}

fn decode_all(bytes: &[u8]) -> Vec<(MavHeader, MavMessage)> {
    let mut r = MavlinkReader::new(bytes);
    let mut out = vec![];
    while let Ok(m) = r.read_any_message::<MavMessage>() {
        out.push(m);
    }
    out
}

/// A mock PX4: runs until `stop` is set; the socket can be closed and reopened.
async fn mock_autopilot(
    sock: UdpSocket,
    t0: Instant,
    log: Arc<Mutex<MockLog>>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut peer: Option<SocketAddr> = None;
    let mut buf = vec![0u8; 4096];
    let mut hb = tokio::time::interval(Duration::from_secs(1));
    let mut att = tokio::time::interval(Duration::from_millis(20));
    let mut ts = tokio::time::interval(Duration::from_millis(100));
    let mut seq = 0u8;
    // Like PX4 on an onboard link: ATTITUDE_QUATERNION only once requested.
    let mut attitude_on = false;
    let now_ns = || t0.elapsed().as_nanos() as i64;
    loop {
        let out: Option<MavMessage> = tokio::select! {
            _ = stop.changed() => return,
            r = sock.recv_from(&mut buf) => {
                let Ok((n, from)) = r else { continue };
                peer = Some(from);
                let t_s = t0.elapsed().as_secs_f64();
                let mut l = log.lock().unwrap();
                for (header, msg) in decode_all(&buf[..n]) {
                    if let MavMessage::TIMESYNC(t) = &msg {
                        if t.tc1 != 0 {
                            l.offsets_ns.push(t.tc1 - (t.ts1 + now_ns()) / 2);
                        }
                    }
                    if let MavMessage::COMMAND_LONG(c) = &msg {
                        attitude_on |= c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && c.param1 == 31.0;
                    }
                    l.rx.push(Rx { t_s, header, msg });
                }
                None
            }
            _ = hb.tick() => Some(px4_heartbeat(MavState::MAV_STATE_STANDBY)),
            _ = att.tick(), if attitude_on => Some(MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms: t0.elapsed().as_millis() as u32,
                q1: 1.0, q2: 0.0, q3: 0.0, q4: 0.0,
                ..Default::default()
            })),
            _ = ts.tick() => Some(timesync_request(now_ns())),
        };
        if let (Some(m), Some(p)) = (out, peer) {
            seq = seq.wrapping_add(1);
            let _ = sock.send_to(&encode(&m, seq), p).await;
        }
    }
}

/// The mock autopilot on an OS-chosen loopback port: the test's start, its address, what
/// it records, its stop switch and its task.
async fn start_mock() -> (
    Instant,
    SocketAddr,
    Arc<Mutex<MockLog>>,
    tokio::sync::watch::Sender<bool>,
    tokio::task::JoinHandle<()>,
) {
    let t0 = Instant::now();
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let addr = sock.local_addr().unwrap();
    let log = Arc::new(Mutex::new(MockLog::default()));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mock = tokio::spawn(mock_autopilot(sock, t0, log.clone(), stop_rx));
    (t0, addr, log, stop_tx, mock)
}

/// The plan of `run --sim` with these options, for `cfg`.
fn sim_plan(cfg: &Config, duration_s: f64, address: String) -> Plan {
    sim_args(duration_s, vec![], address).plan(cfg).unwrap()
}

fn sim_args(duration_s: f64, outages: Vec<Outage>, address: String) -> RunArgs {
    RunArgs {
        sim: true,
        mavlink: Some(address),
        duration: Some(duration_s),
        pace: 1.0,
        outages,
        ..RunArgs::default()
    }
}

/// The simulator's rows for the same flight the daemon flies (deterministic, seeded).
fn sim_rows(cfg: &Config, args: &RunArgs) -> Vec<LogRow> {
    let mut sim = FlightSim::new(&args.sim_args.spec().unwrap(), &cfg.sim);
    std::iter::from_fn(|| sim.next_sample()).collect()
}

#[tokio::test(start_paused = true)]
async fn sim_daemon_feeds_a_mock_autopilot() {
    let cfg = bearing30_config();
    let outage = Outage {
        start_s: 15.0,
        len_s: 1.0,
    };
    let (log, rows, counters) = fly_against_mock(&cfg, 25.0, vec![outage]).await;
    let c = &counters;
    eprintln!("counters: {}", c.summary());

    // Heartbeat: 1 Hz, our ids, an onboard controller.
    let hbs: Vec<&Rx> = log
        .rx
        .iter()
        .filter(|r| matches!(r.msg, MavMessage::HEARTBEAT(_)))
        .collect();
    assert!((24..=27).contains(&hbs.len()), "{} heartbeats", hbs.len());
    for r in &log.rx {
        assert_eq!((r.header.system_id, r.header.component_id), (1, 197));
    }
    let MavMessage::HEARTBEAT(h) = &hbs[0].msg else {
        unreachable!()
    };
    assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
    assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);

    // Attitude requested with SET_MESSAGE_INTERVAL (ATTITUDE_QUATERNION, 50 Hz).
    assert!(log.rx.iter().any(|r| matches!(&r.msg, MavMessage::COMMAND_LONG(c)
        if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && c.param1 == 31.0 && c.param2 == 20_000.0
        && c.target_system == 1 && c.target_component == 1)));

    // Timesync answered; usec on our clock: mapped through the offset, it is the arrival time.
    assert!(
        log.offsets_ns.len() > 100,
        "{} timesync replies",
        log.offsets_ns.len()
    );
    let offset_ns = log.offsets_ns[log.offsets_ns.len() / 2];
    let vpe: Vec<(f64, VISION_POSITION_ESTIMATE_DATA)> = log
        .rx
        .iter()
        .filter_map(|r| match &r.msg {
            MavMessage::VISION_POSITION_ESTIMATE(v) => Some((r.t_s, v.clone())),
            _ => None,
        })
        .collect();
    assert!(vpe.len() > 300, "{} VPE", vpe.len());
    for (t_rx, v) in &vpe {
        let t_mock = (v.usec as i64 * 1000 - offset_ns) as f64 / 1e9;
        assert!(
            (t_rx - t_mock).abs() < 0.02,
            "usec {} vs arrival {t_rx}",
            v.usec
        );
    }

    // Rate: never above 30 Hz (input 50 Hz); close to it where the estimates flow.
    let in_window = |a: f64, b: f64| vpe.iter().filter(|(t, _)| *t >= a && *t < b).count();
    let rate = in_window(8.0, 14.0) as f64 / 6.0;
    assert!((24.0..=30.5).contains(&rate), "rate {rate} Hz");
    for w in vpe.windows(2) {
        assert!(
            w[1].0 - w[0].0 >= 0.019,
            "messages {} s apart",
            w[1].0 - w[0].0
        );
    }

    // Silence within 200 ms of the outage at 15 s, and recovery within 200 ms of its end,
    // with a reset_counter increment.
    let before: Vec<&(f64, VISION_POSITION_ESTIMATE_DATA)> =
        vpe.iter().filter(|(t, _)| *t < 16.0).collect();
    let last_before = before.last().unwrap();
    assert!(last_before.0 <= 15.2, "last message {} s", last_before.0);
    let first_after = vpe.iter().find(|(t, _)| *t >= 15.2).unwrap();
    assert!(
        first_after.0 >= 16.0 && first_after.0 <= 16.2,
        "resumed at {} s",
        first_after.0
    );
    assert_eq!(
        first_after.1.reset_counter,
        last_before.1.reset_counter.wrapping_add(1)
    );
    assert_eq!(vpe[0].1.reset_counter, 1);

    // Position and covariance: the NED output of the pipeline and consistency monitor
    // (`estimate_rows`, what `evaluate` measures) for the same row, rotated into NED with
    // bearing 30°, and close to the simulator's truth.
    // The rows the daemon was given: all but the outage's (the monitor and the chord
    // azimuth are stateful, so the offline run must see the same sequence).
    let pipe = Pipeline::new(cfg.pipeline);
    let t0 = rows[0].t_s;
    let given: Vec<usize> = (0..rows.len())
        .filter(|&k| !(outage.start_s..outage.start_s + outage.len_s).contains(&(rows[k].t_s - t0)))
        .collect();
    let given_rows: Vec<LogRow> = given.iter().map(|&k| rows[k]).collect();
    let mut offline = vec![Err("not given"); rows.len()];
    for (&k, e) in given.iter().zip(estimate_rows(&pipe, &given_rows)) {
        offline[k] = e;
    }
    let r = bearing30_to_ned();
    let mut errs = vec![];
    for (_, v) in &vpe {
        let k = (v.usec as f64 / 1e6 * 50.0).round() as usize;
        let row = &rows[k];
        let e = offline[k].unwrap();
        let p = Vector3::new(v.x as f64, v.y as f64, v.z as f64);
        assert!(
            (p - e.position_ned_m).norm() < 1e-4,
            "row {k}: {p} vs {}",
            e.position_ned_m
        );
        let cov_ned = r * e.covariance_m2 * r.transpose();
        let cv = &v.covariance;
        let tri = [
            (0, 0, 0),
            (1, 0, 1),
            (2, 0, 2),
            (6, 1, 1),
            (7, 1, 2),
            (11, 2, 2),
        ];
        for (i, a, b) in tri {
            let want = cov_ned[(a, b)];
            assert!(
                ((cv[i] as f64) - want).abs() <= 1e-6 * want.abs().max(1e-9) + 1e-12,
                "cov[{i}]"
            );
        }
        assert!(cv[0] > 0.0 && cv[6] > 0.0 && cv[11] > 0.0);
        for i in [3, 4, 5, 8, 9, 10, 12, 13, 14, 15, 16, 17, 18, 19, 20] {
            assert!(cv[i].is_nan(), "cov[{i}] = {}", cv[i]);
        }
        let gt = row.gt_m.unwrap();
        let truth = r * Vector3::from(gt) + Vector3::new(1.0, -2.0, 0.5);
        errs.push((p - truth).norm());
    }
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    assert!(median < 0.3, "median error vs truth {median} m");
    assert_eq!(c.get(Counter::Sent), vpe.len() as u64);
    assert!(c.get(Counter::TimesyncAnswered) > 100);
}

#[tokio::test(start_paused = true)]
async fn survives_the_autopilot_going_away_and_coming_back() {
    let (t0, addr, log, stop_tx, mock) = start_mock().await;
    let cfg = bearing30_config();
    let plan = sim_plan(&cfg, 14.0, format!("udpout:{addr}"));
    let running = daemon::start(cfg, plan, Box::new(std::io::sink()))
        .await
        .unwrap();
    // Autopilot gone from 5 s to 9 s (socket closed: datagrams to it are refused).
    tokio::time::sleep(Duration::from_secs(5)).await;
    let _ = stop_tx.send(true);
    mock.await.unwrap();
    let n_before = log.lock().unwrap().rx.len();
    tokio::time::sleep(Duration::from_secs(4)).await;
    let sock = UdpSocket::bind(addr).await.unwrap();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mock = tokio::spawn(mock_autopilot(sock, t0, log.clone(), stop_rx));
    let summary = running.join().await;
    let _ = stop_tx.send(true);
    mock.await.unwrap();
    let log = log.lock().unwrap();
    let after: Vec<&Rx> = log.rx[n_before..].iter().collect();
    assert!(after.iter().all(|r| r.t_s >= 9.0));
    let vpe_after = after
        .iter()
        .filter(|r| matches!(r.msg, MavMessage::VISION_POSITION_ESTIMATE(_)))
        .count();
    assert!(
        vpe_after > 60,
        "{vpe_after} VPE after the autopilot came back"
    );
    assert!(after
        .iter()
        .any(|r| matches!(r.msg, MavMessage::TIMESYNC(_))));
    eprintln!("counters: {}", summary.counters.summary());
}

#[tokio::test(start_paused = true)]
async fn malformed_tms_lines_are_counted_and_survived() {
    let text = "[sources]\ntms = true\nadc = true\n[tms]\nudp_listen = \"127.0.0.1:0\"\n[adc]\ndevice = \"/nonexistent/i2c-9\"\n[mavlink]\naddress = \"udpin:127.0.0.1:0\"\n";
    let cfg = Config::parse(text, std::path::Path::new("tms.toml")).unwrap();
    let args = RunArgs {
        dry_run: true,
        ..RunArgs::default()
    };
    let plan = args.plan(&cfg).unwrap();
    let running = daemon::start(cfg, plan, Box::new(std::io::sink()))
        .await
        .unwrap();
    let to = running.tms_addr.unwrap();
    let tx = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let good = |seq| {
        tetherloc::sensors::tms::encode(&tetherloc::sensors::tms::TmsFrame {
            seq,
            length_counts: 4284,
            tension_raw: 350,
            base_angles_raw: Some((18_000, 9_000)),
        })
    };
    let mut datagrams: Vec<String> = (0..5).map(good).collect();
    datagrams.push("$TMS,5,4284,350,18000,9000*00\r\n".into()); // bad checksum
    datagrams.push("garbage\n".into());
    let short = format!(
        "$TMS,7*{:02X}\n",
        tetherloc::sensors::tms::checksum(b"TMS,7")
    );
    datagrams.push(format!("{}{short}", good(6))); // good + malformed in one datagram
    datagrams.push("x".repeat(300));
    // Over 2048 bytes of good lines in one datagram: dropped whole, counted (it used to
    // be cut at 2048 bytes silently, its first lines decoded and the rest lost).
    let oversized: String = (100..170).map(good).collect();
    assert!(oversized.len() > 2048);
    datagrams.push(oversized);
    datagrams.extend((8..13).map(good));
    for d in &datagrams {
        tx.send_to(d.as_bytes(), to).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    running.shutdown.trigger();
    let s = running.join().await;
    let c = &s.counters;
    eprintln!("counters: {}", c.summary());
    assert_eq!(c.get(Counter::TmsBadChecksum), 1);
    assert_eq!(c.get(Counter::TmsMalformed), 2);
    assert_eq!(c.get(Counter::TmsOverlong), 1);
    assert_eq!(c.get(Counter::TmsOversized), 1);
    // Every good line after the bad ones was decoded and reached assembly (no gimbal
    // reading exists here, so each is refused as stale_gimbal).
    assert_eq!(c.get(Counter::StaleGimbal), 11);
}

/// Counts VISION_POSITION_ESTIMATEs on a mock's connection for `secs` (virtual) seconds.
async fn count_vpe(conn: &mavlink::AsyncConnection<MavMessage>, secs: u64) -> usize {
    use mavlink::AsyncMavConnection;
    let until = Instant::now() + Duration::from_secs(secs);
    let mut n = 0;
    while let Ok(Ok((_, m))) = tokio::time::timeout_at(until, conn.recv()).await {
        n += usize::from(matches!(m, MavMessage::VISION_POSITION_ESTIMATE(_)));
    }
    n
}

#[tokio::test(start_paused = true)]
async fn tcp_link_is_reopened_when_the_autopilot_comes_back() {
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let addr = format!("127.0.0.1:{port}");
    let cfg = bearing30_config();
    let plan = sim_plan(&cfg, 30.0, format!("tcpout:{addr}"));
    let running = daemon::start(cfg, plan, Box::new(std::io::sink()))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let first = mavlink::connect_async::<MavMessage>(&format!("tcpin:{addr}"))
        .await
        .unwrap();
    let n1 = count_vpe(&first, 4).await;
    drop(first); // the autopilot goes away…
    tokio::time::sleep(Duration::from_secs(3)).await;
    let second = mavlink::connect_async::<MavMessage>(&format!("tcpin:{addr}"))
        .await
        .unwrap();
    let n2 = count_vpe(&second, 4).await; // …and comes back
    running.shutdown.trigger();
    let s = running.join().await;
    eprintln!("counters: {}", s.counters.summary());
    assert!(n1 > 60 && n2 > 60, "VPE before {n1}, after {n2}");
    assert!(s.counters.get(Counter::LinkLost) >= 1);
}

/// A configuration with the signing key `0x42…42` and link id 7 in a fresh directory
/// (removed by the caller).
fn signing_config(tag: &str) -> (Config, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("tetherloc-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key = dir.join("key.hex");
    std::fs::write(&key, "42".repeat(32)).unwrap();
    let text = format!(
        "[mavlink]\nsigning_key_file = {:?}\nsigning_link_id = 7\n",
        key.display().to_string()
    );
    let cfg = Config::parse(&text, std::path::Path::new("sign.toml")).unwrap();
    (cfg, dir)
}

#[tokio::test(start_paused = true)]
async fn frames_are_signed_when_a_key_is_configured() {
    let (cfg, dir) = signing_config("sign");
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let addr = sock.local_addr().unwrap();
    let plan = sim_plan(&cfg, 3.0, format!("udpout:{addr}"));
    let running = daemon::start(cfg, plan, Box::new(std::io::sink()))
        .await
        .unwrap();
    let mut buf = [0u8; 512];
    let mut signed = 0;
    for _ in 0..20 {
        let (n, _) = sock.recv_from(&mut buf).await.unwrap();
        // MAVLink 2: STX 0xFD, len, incompat flags (0x01 = signed); 10 header + payload +
        // 2 CRC + 13 signature bytes (link id first).
        assert_eq!(buf[0], 0xFD);
        let len = buf[1] as usize;
        if buf[2] & 0x01 == 1 && n == 10 + len + 2 + 13 && buf[10 + len + 2] == 7 {
            signed += 1;
        }
    }
    running.shutdown.trigger();
    running.join().await;
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(signed, 20);
}

/// Decodes every datagram on `sock` until `stop`, keeping the messages.
async fn record(sock: Arc<UdpSocket>, log: Arc<Mutex<Vec<MavMessage>>>) {
    let mut buf = vec![0u8; 4096];
    while let Ok((n, _)) = sock.recv_from(&mut buf).await {
        let mut l = log.lock().unwrap();
        l.extend(decode_all(&buf[..n]).into_iter().map(|(_, m)| m));
    }
}

/// A TIMESYNC request whose `ts1` marks it as the spoofer's.
const SPOOF_TS1: i64 = -777;

#[tokio::test(start_paused = true)]
async fn udpin_is_locked_to_the_autopilot_and_a_spoofer_changes_nothing() {
    let cfg = bearing30_config();
    let plan = sim_plan(&cfg, 10.0, "udpin:127.0.0.1:0".into());
    let running = daemon::start(cfg, plan, Box::new(std::io::sink()))
        .await
        .unwrap();
    let daemon_addr = running.mavlink_addr.unwrap();
    // The autopilot speaks first (udpin: the daemon learns its peer from it); the spoofer
    // is another socket on the same host.
    let px4 = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let spoofer = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let px4_log = Arc::new(Mutex::new(Vec::new()));
    let spoofer_log = Arc::new(Mutex::new(Vec::new()));
    let px4_rx = tokio::spawn(record(px4.clone(), px4_log.clone()));
    let spoofer_rx = tokio::spawn(record(spoofer.clone(), spoofer_log.clone()));
    let px4_tx = {
        let px4 = px4.clone();
        tokio::spawn(async move {
            let mut seq = 0u8;
            for i in 0..500u32 {
                let mut msgs = vec![timesync_request(i64::from(i) + 1)];
                if i % 50 == 0 {
                    msgs.push(px4_heartbeat(MavState::MAV_STATE_STANDBY));
                }
                msgs.push(MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    q1: 1.0,
                    ..Default::default()
                }));
                for m in msgs {
                    seq = seq.wrapping_add(1);
                    let _ = px4.send_to(&encode(&m, seq), daemon_addr).await;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
    };
    tokio::time::sleep(Duration::from_secs(2)).await;
    // From 2 s on: junk, an autopilot heartbeat claiming system 1, one from system 2, a
    // degenerate attitude (counted `bad_attitude_message` if it were ever looked at) and
    // a TIMESYNC request (its answer would carry SPOOF_TS1).
    let spoofed = [
        px4_heartbeat(MavState::MAV_STATE_ACTIVE),
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA::default()),
        timesync_request(SPOOF_TS1),
    ];
    let mut sent_by_spoofer = 0;
    for k in 0..30u8 {
        let _ = spoofer.send_to(&[0x55], daemon_addr).await;
        for m in &spoofed {
            let _ = spoofer.send_to(&encode(m, k), daemon_addr).await;
        }
        let mut other = Vec::new();
        let h = MavHeader {
            system_id: 2,
            component_id: 1,
            sequence: k,
        };
        mavlink::write_v2_msg(&mut other, h, &px4_heartbeat(MavState::MAV_STATE_ACTIVE)).unwrap();
        let _ = spoofer.send_to(&other, daemon_addr).await;
        sent_by_spoofer += 5;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let summary = running.join().await;
    px4_tx.abort();
    px4_rx.abort();
    spoofer_rx.abort();
    let c = &summary.counters;
    eprintln!("counters: {}", c.summary());
    let px4_log = px4_log.lock().unwrap();
    let spoofer_log = spoofer_log.lock().unwrap();
    assert!(spoofer_log.is_empty(), "the spoofer got {spoofer_log:?}");
    let vpe = px4_log
        .iter()
        .filter(|m| matches!(m, MavMessage::VISION_POSITION_ESTIMATE(_)))
        .count();
    // 10 s at 30 Hz, minus the start: every estimate went to the autopilot.
    assert!(vpe > 250, "{vpe} VPE reached the autopilot");
    assert_eq!(vpe as u64, c.get(Counter::Sent));
    assert!(!px4_log
        .iter()
        .any(|m| matches!(m, MavMessage::TIMESYNC(t) if t.ts1 == SPOOF_TS1)));
    assert_eq!(c.get(Counter::BadAttitudeMessage), 0);
    // Every spoofed datagram was dropped undecoded, and counted.
    assert_eq!(c.get(Counter::MavlinkOtherPeer), sent_by_spoofer);
    assert_eq!(c.get(Counter::MavlinkNotAutopilot), 0);
}

/// A signed MAVLink 2 frame from the autopilot.
fn encode_signed(msg: &MavMessage, seq: u8, signing: &mavlink::SigningData) -> Vec<u8> {
    let mut raw = mavlink::MAVLinkV2MessageRaw::new();
    raw.serialize_message_for_signing(autopilot(seq), msg);
    signing.sign_message(&mut raw);
    raw.raw_bytes().to_vec()
}

/// A MAVLink 1 frame from the autopilot.
fn encode_v1(msg: &MavMessage, seq: u8) -> Vec<u8> {
    let mut buf = Vec::new();
    mavlink::write_v1_msg(&mut buf, autopilot(seq), msg).unwrap();
    buf
}

#[tokio::test(start_paused = true)]
async fn with_signing_on_only_signed_frames_are_heard() {
    let (cfg, dir) = signing_config("trust");
    let signing =
        mavlink::SigningData::from_config(mavlink::SigningConfig::new([0x42; 32], 3, true, false));
    // Three phases of 3 s each: unsigned MAVLink 2, MAVLink 1, then signed.
    for phase in ["unsigned", "v1", "signed"] {
        let sock = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
        let addr = sock.local_addr().unwrap();
        let plan = sim_plan(&cfg, 3.0, format!("udpout:{addr}"));
        let running = daemon::start(cfg.clone(), plan, Box::new(std::io::sink()))
            .await
            .unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        // The daemon sends first (udpout); answer to where its heartbeat came from.
        let mut buf = vec![0u8; 4096];
        let (_, daemon_addr) = sock.recv_from(&mut buf).await.unwrap();
        let rx = tokio::spawn(record(sock.clone(), log.clone()));
        let tx = {
            let sock = sock.clone();
            let signing = &signing;
            let frames: Vec<Vec<u8>> = (0..100u8)
                .flat_map(|i| {
                    [
                        px4_heartbeat(MavState::MAV_STATE_STANDBY),
                        timesync_request(1 + i as i64),
                    ]
                    .into_iter()
                    .map(move |m| (i, m))
                })
                .map(|(i, m)| match phase {
                    "unsigned" => encode(&m, i),
                    "v1" => encode_v1(&m, i),
                    _ => encode_signed(&m, i, signing),
                })
                .collect();
            tokio::spawn(async move {
                for f in frames {
                    let _ = sock.send_to(&f, daemon_addr).await;
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            })
        };
        let summary = running.join().await;
        tx.abort();
        rx.abort();
        let c = &summary.counters;
        eprintln!("{phase}: counters: {}", c.summary());
        let log = log.lock().unwrap();
        let replies = log
            .iter()
            .filter(|m| matches!(m, MavMessage::TIMESYNC(_) | MavMessage::COMMAND_LONG(_)))
            .count();
        let refused = match phase {
            "unsigned" => Counter::MavlinkUnsigned,
            "v1" => Counter::MavlinkV1,
            _ => Counter::MavlinkBadSignature,
        };
        if phase == "signed" {
            assert!(replies > 50, "signed: {replies} replies");
            assert!(c.get(Counter::TimesyncAnswered) > 50);
            assert_eq!(c.get(refused), 0);
        } else {
            assert_eq!(replies, 0, "{phase}: the daemon answered {replies} frames");
            assert_eq!(c.get(Counter::TimesyncAnswered), 0, "{phase}");
            // Every frame the mock sent before the run ended was refused and counted.
            assert!(c.get(refused) > 150, "{phase}: {} refused", c.get(refused));
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The daemon in `--sim` mode for `duration_s` (with sensor `outages`) against the mock
/// autopilot: what the mock received, the simulator's rows and the daemon's counters.
async fn fly_against_mock(
    cfg: &Config,
    duration_s: f64,
    outages: Vec<Outage>,
) -> (
    MockLog,
    Vec<LogRow>,
    tetherloc::estimator::assembly::Counters,
) {
    let (_, addr, log, stop_tx, mock) = start_mock().await;
    let args = sim_args(duration_s, outages, format!("udpout:{addr}"));
    let rows = sim_rows(cfg, &args);
    let summary = daemon::run(
        cfg.clone(),
        args.plan(cfg).unwrap(),
        Box::new(std::io::sink()),
        std::future::pending(),
    )
    .await
    .unwrap();
    let _ = stop_tx.send(true);
    mock.await.unwrap();
    let log = std::mem::take(&mut *log.lock().unwrap());
    (log, rows, summary.counters)
}

/// The VISION_POSITION_ESTIMATEs the mock received.
fn received_vpe(log: &MockLog) -> Vec<VISION_POSITION_ESTIMATE_DATA> {
    log.rx
        .iter()
        .filter_map(|r| match &r.msg {
            MavMessage::VISION_POSITION_ESTIMATE(v) => Some(v.clone()),
            _ => None,
        })
        .collect()
}

/// Share of the received positions whose error against the simulator's truth is beyond
/// 3σ of the covariance they were sent with (NEES > 14.16, χ²(3) at 99.73 %).
fn share_beyond_3sigma(vpe: &[VISION_POSITION_ESTIMATE_DATA], rows: &[LogRow]) -> f64 {
    let r = bearing30_to_ned();
    let beyond = vpe
        .iter()
        .filter(|v| {
            let k = (v.usec as f64 / 1e6 * 50.0).round() as usize;
            let truth = r * Vector3::from(rows[k].gt_m.unwrap()) + Vector3::new(1.0, -2.0, 0.5);
            let e = Vector3::new(v.x as f64, v.y as f64, v.z as f64) - truth;
            let c = |i: usize| v.covariance[i] as f64;
            let cov = nalgebra::Matrix3::new(c(0), c(1), c(2), c(1), c(6), c(7), c(2), c(7), c(11));
            tetherloc::eval::metrics::nees(&e, &cov) > tetherloc::eval::metrics::CHI2_3_3SIGMA
        })
        .count();
    beyond as f64 / vpe.len().max(1) as f64
}

/// Issue 16: a drone that outruns the winch (its speed limit at a fifth, 0.1 m/s of line,
/// while the drone climbs at 0.3 m/s: the tether holds it back and its length and shape
/// are not what the catenary assumes). Without the consistency monitor (the old
/// behaviour, `[estimator] monitor = false`) 4.4 % of what PX4 receives in the first 25 s is
/// confidently wrong (error beyond 3σ of the sent covariance); with it, at most 1 %: the
/// over-tension estimates are held back for at most `monitor_max_hold_s`, then sent with
/// the whip envelope, and counted either way.
#[tokio::test(start_paused = true)]
async fn an_estimate_gone_wrong_is_held_back_briefly_then_sent_wide_not_confidently() {
    let mut cfg = bearing30_config();
    cfg.sim.controller.max_speed_rad_s = 5.0;
    let mut old = cfg.clone();
    old.pipeline.monitor.enabled = false;

    let (log, rows, c) = fly_against_mock(&old, 25.0, vec![]).await;
    let vpe = received_vpe(&log);
    let before = share_beyond_3sigma(&vpe, &rows);
    eprintln!("monitor off: {} sent, {before:.4} beyond 3σ", vpe.len());
    assert!(vpe.len() > 300, "{} VPE", vpe.len());
    assert!(
        before > 0.03,
        "the fault must show without the monitor: {before}"
    );
    assert_eq!(c.get(Counter::HeldOverTension), 0);

    let (log, rows, c) = fly_against_mock(&cfg, 25.0, vec![]).await;
    let vpe = received_vpe(&log);
    let after = share_beyond_3sigma(&vpe, &rows);
    eprintln!(
        "monitor on: {} sent, {after:.4} beyond 3σ; {}",
        vpe.len(),
        c.summary()
    );
    assert!(!vpe.is_empty());
    assert!(after <= 0.01, "{after} of the sent estimates beyond 3σ");
    // Held for at most `monitor_max_hold_s` (0.5 s at 25 Hz: ≤ 13 per episode), then sent
    // with the whip envelope rather than starving PX4: the fault is covered either way.
    let (held, wide) = (
        c.get(Counter::HeldOverTension),
        c.get(Counter::InflatedOverTension),
    );
    assert!(held > 0 && wide > 100 && held < wide, "{}", c.summary());
}

/// `[mavlink] velocity`: ODOMETRY carries the tether's velocity in local NED, close to the
/// simulator's and covered by its covariance; where the filter has none, NaN (and the
/// frame of a pose-only message).
#[tokio::test(start_paused = true)]
async fn odometry_carries_an_honest_velocity_when_asked() {
    let text = "[frame]\nbase_bearing_deg = 30.0\nbase_offset_ned_m = [1.0, -2.0, 0.5]\n\
                [mavlink]\nmessage = \"odometry\"\nvelocity = true\n";
    let cfg = Config::parse(text, std::path::Path::new("v.toml")).unwrap();
    let (log, rows, _) = fly_against_mock(&cfg, 20.0, vec![]).await;
    let odo: Vec<ODOMETRY_DATA> = log
        .rx
        .iter()
        .filter_map(|r| match &r.msg {
            MavMessage::ODOMETRY(o) => Some(o.clone()),
            _ => None,
        })
        .collect();
    assert!(odo.len() > 400, "{} ODOMETRY", odo.len());
    let r = bearing30_to_ned();
    let (mut n, mut sq, mut beyond) = (0usize, 0.0, 0usize);
    for o in &odo {
        if !o.vx.is_finite() {
            assert_eq!(o.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
            assert!(o.vy.is_nan() && o.vz.is_nan() && o.velocity_covariance[0].is_nan());
            continue;
        }
        assert_eq!(o.child_frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        // The truth's velocity: the central difference of its 50 Hz positions.
        let k = (o.time_usec as f64 / 1e6 * 50.0).round() as usize;
        let (Some(a), Some(b)) = (
            rows.get(k.wrapping_sub(1)).and_then(|r| r.gt_m),
            rows.get(k + 1).and_then(|r| r.gt_m),
        ) else {
            continue;
        };
        let truth = r * (Vector3::from(b) - Vector3::from(a)) * 25.0;
        let e = Vector3::new(o.vx as f64, o.vy as f64, o.vz as f64) - truth;
        let c = &o.velocity_covariance;
        let nees = e.x * e.x / c[0] as f64 + e.y * e.y / c[6] as f64 + e.z * e.z / c[11] as f64;
        n += 1;
        sq += e.norm_squared();
        beyond += usize::from(nees > 14.16);
    }
    assert!(
        n > odo.len() * 8 / 10,
        "{n} of {} with a velocity",
        odo.len()
    );
    let rms = (sq / n as f64).sqrt();
    assert!(rms < 0.1, "velocity RMS error {rms} m/s");
    assert!(
        (beyond as f64) < 0.01 * n as f64,
        "{beyond} of {n} beyond 3 sigma"
    );
}
