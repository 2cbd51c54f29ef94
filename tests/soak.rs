//! Soak (issue 14, item 6; `#[ignore]`, run by hand): the real daemon binaries under mixed
//! floods on loopback for `TETHERLOC_SOAK_S` seconds (default 600), memory sampled from
//! `/proc/PID/status` every second.
//!
//! * Daemon A, `run --sim --mavlink udpin:…`: a mock PX4 (system 1) that reboots every
//!   20 s (2 s of silence, sequence numbers from 0, the same port), and, from 2 s on,
//!   spoofers on other sockets sending junk bytes, a PX4 heartbeat of system 66, heartbeats and wild
//!   attitudes claiming system 1, and TIMESYNC requests. Nothing may reach a spoofer;
//!   the autopilot gets estimates again after every reboot, all finite and within the
//!   tether's reach. (The simulator, not MAVLink, gives this daemon its attitude: what
//!   is checked is that the spoofers are dropped, counted, and divert nothing.)
//! * Daemon B, `run --dry-run` on the hardware sources (TMS over UDP, an ADC device that
//!   does not exist): TMS garbage (random bytes, malformed and oversized datagrams).
//!
//! Both: RSS stays below the service's `MemoryMax=64M` and does not grow after the first
//! minute by more than 4 MiB; both stop cleanly on SIGTERM with their counters.
//!
//! `TETHERLOC_SOAK_S=600 cargo test --release --test soak -- --ignored --nocapture`

#[allow(dead_code)]
mod common;

use common::{encode, px4_heartbeat, timesync_request};
use mavlink::dialects::common::*;
use mavlink::{MavHeader, MavlinkReader};
use std::io::Read;
use std::net::UdpSocket;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn rss_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// The daemon with `args`, its standard error drained by a thread (a full pipe would
/// block its logging).
fn spawn(args: &[&str], cfg: &std::path::Path) -> (Child, std::thread::JoinHandle<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tetherloc"))
        .arg("--config")
        .arg(cfg)
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    (child, reader)
}

/// SIGTERM, wait (at most 10 s), standard error.
fn stop(
    (mut child, reader): (Child, std::thread::JoinHandle<String>),
) -> (std::process::ExitStatus, String) {
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let t = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "no exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    (status, reader.join().unwrap())
}

/// An estimate the autopilot received: when (s since the start), position (m, NED).
type Received = (f64, [f32; 3]);

/// A frame from `system`.
fn frame_from(system: u8, msg: &MavMessage, seq: u8) -> Vec<u8> {
    let mut buf = Vec::new();
    let h = MavHeader {
        system_id: u32::from(system),
        component_id: 1,
        sequence: seq,
    };
    mavlink::write_v2_msg(&mut buf, h, msg).unwrap();
    buf
}

#[test]
#[ignore = "soak: TETHERLOC_SOAK_S seconds (default 600) of floods against two daemons"]
fn floods_leave_memory_bounded_and_steer_nothing() {
    let secs: u64 = std::env::var("TETHERLOC_SOAK_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600);
    let dir = std::env::temp_dir().join(format!("tetherloc-soak-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (mav_port, tms_port) = (free_port(), free_port());
    let cfg_a = dir.join("a.toml");
    std::fs::write(&cfg_a, "").unwrap();
    let cfg_b = dir.join("b.toml");
    std::fs::write(
        &cfg_b,
        format!(
            "[sources]\ntms = true\nadc = true\n[tms]\nudp_listen = \"127.0.0.1:{tms_port}\"\n\
             [adc]\ndevice = \"/nonexistent/i2c-9\"\n[mavlink]\naddress = \"udpin:127.0.0.1:0\"\n"
        ),
    )
    .unwrap();
    let laps = format!("{}", 1 + secs / 40);
    let daemon_a = spawn(
        &[
            "run",
            "--sim",
            "--laps",
            &laps,
            "--mavlink",
            &format!("udpin:127.0.0.1:{mav_port}"),
        ],
        &cfg_a,
    );
    let daemon_b = spawn(&["run", "--dry-run"], &cfg_b);
    let (pid_a, pid_b) = (daemon_a.0.id(), daemon_b.0.id());
    std::thread::sleep(Duration::from_millis(500));
    let daemon = format!("127.0.0.1:{mav_port}");
    let tms = format!("127.0.0.1:{tms_port}");
    let done = Arc::new(AtomicBool::new(false));
    let t0 = Instant::now();

    // The autopilot: heartbeats at 1 Hz, attitude at 50 Hz, a reboot every 20 s.
    let px4 = Arc::new(UdpSocket::bind("127.0.0.1:0").unwrap());
    px4.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let px4_tx = {
        let (px4, done, daemon) = (px4.clone(), done.clone(), daemon.clone());
        std::thread::spawn(move || {
            let mut seq = 0u8;
            let mut k = 0u64;
            let mut boots = 0u64;
            while !done.load(Ordering::Relaxed) {
                let phase = t0.elapsed().as_secs_f64() % 20.0;
                if phase >= 18.0 {
                    // Rebooting: silent, and the sequence starts again.
                    if seq != 0 {
                        boots += 1;
                    }
                    seq = 0;
                } else {
                    let mut msgs =
                        vec![MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                            q1: 1.0,
                            ..Default::default()
                        })];
                    if k.is_multiple_of(50) {
                        msgs.push(px4_heartbeat(MavState::MAV_STATE_ACTIVE));
                        msgs.push(timesync_request(t0.elapsed().as_nanos() as i64));
                    }
                    for m in msgs {
                        seq = seq.wrapping_add(1);
                        let _ = px4.send_to(&encode(&m, seq), &daemon);
                    }
                }
                k += 1;
                std::thread::sleep(Duration::from_millis(20));
            }
            boots
        })
    };
    // What the autopilot receives: estimates, by 20 s window.
    let estimates: Arc<Mutex<Vec<Received>>> = Arc::default();
    let px4_rx = {
        let (px4, done, estimates) = (px4.clone(), done.clone(), estimates.clone());
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 65536];
            while !done.load(Ordering::Relaxed) {
                let Ok(n) = px4.recv(&mut buf) else { continue };
                let mut r = MavlinkReader::new(&buf[..n]);
                while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                    if let MavMessage::VISION_POSITION_ESTIMATE(v) = m {
                        let t = t0.elapsed().as_secs_f64();
                        estimates.lock().unwrap().push((t, [v.x, v.y, v.z]));
                    }
                }
            }
        })
    };
    // Spoofers: two sockets, junk and frames of other systems (and of system 1) at about
    // 1000 datagrams/s together; whatever they receive is a hijack. They start once the
    // autopilot has spoken: a `udpin:` link without `[mavlink] peer` locks onto the first
    // autopilot heartbeat, and a spoofer that speaks first takes the lock (the trust
    // model's documented limit; set `peer`, or use signing).
    std::thread::sleep(Duration::from_secs(2));
    let hijacked = Arc::new(AtomicU64::new(0));
    let spoofers: Vec<_> = (0..2)
        .map(|s| {
            let (done, daemon, hijacked) = (done.clone(), daemon.clone(), hijacked.clone());
            std::thread::spawn(move || {
                let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
                sock.set_nonblocking(true).unwrap();
                let mut x = 0x9e37_79b9_7f4a_7c15u64 ^ s;
                let mut buf = [0u8; 4096];
                let mut k = 0u32;
                while !done.load(Ordering::Relaxed) {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    let seq = k as u8;
                    let wild = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                        q1: (x % 7) as f32 - 3.0,
                        q2: 0.7,
                        q3: -0.2,
                        q4: ((x >> 8) % 5) as f32,
                        ..Default::default()
                    });
                    let datagram = match k % 6 {
                        0 => x.to_le_bytes()[..(x % 8) as usize + 1].to_vec(),
                        1 => frame_from(66, &px4_heartbeat(MavState::MAV_STATE_ACTIVE), seq),
                        2 => frame_from(66, &wild, seq),
                        3 => frame_from(1, &px4_heartbeat(MavState::MAV_STATE_ACTIVE), seq),
                        4 => frame_from(1, &wild, seq),
                        _ => frame_from(1, &timesync_request(i64::from(k)), seq),
                    };
                    let _ = sock.send_to(&datagram, &daemon);
                    while let Ok(n) = sock.recv(&mut buf) {
                        if n > 0 {
                            hijacked.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    k = k.wrapping_add(1);
                    std::thread::sleep(Duration::from_millis(2));
                }
            })
        })
        .collect();
    // TMS garbage at daemon B: random bytes, malformed lines, oversized datagrams.
    let tms_flood = {
        let (done, tms) = (done.clone(), tms.clone());
        std::thread::spawn(move || {
            let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
            let mut x = 0x1234_5678_9abc_def1u64;
            let mut k = 0u32;
            while !done.load(Ordering::Relaxed) {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                let d: Vec<u8> = match k % 4 {
                    0 => (0..(x % 300)).map(|i| (x >> (i % 56)) as u8).collect(),
                    1 => b"$TMS,5,4284,350,18000,9000*00\r\n".to_vec(),
                    2 => vec![b'$'; 3000],
                    _ => format!("$TMS,{k},{x}\n").into_bytes(),
                };
                let _ = sock.send_to(&d, &tms);
                k = k.wrapping_add(1);
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };

    // Memory, every second.
    let mut rss: Vec<(u64, u64, u64)> = Vec::new();
    while t0.elapsed() < Duration::from_secs(secs) {
        std::thread::sleep(Duration::from_secs(1));
        let (a, b) = (rss_kb(pid_a), rss_kb(pid_b));
        assert!(a.is_some(), "daemon A died");
        assert!(b.is_some(), "daemon B died");
        rss.push((t0.elapsed().as_secs(), a.unwrap(), b.unwrap()));
    }
    done.store(true, Ordering::Relaxed);
    let boots = px4_tx.join().unwrap();
    px4_rx.join().unwrap();
    for s in spoofers {
        s.join().unwrap();
    }
    tms_flood.join().unwrap();
    let (status_a, err_a) = stop(daemon_a);
    let (status_b, err_b) = stop(daemon_b);
    let _ = std::fs::remove_dir_all(&dir);

    let max = |f: fn(&(u64, u64, u64)) -> u64, from: u64| {
        rss.iter().filter(|r| r.0 >= from).map(f).max().unwrap_or(0)
    };
    let (a_first, b_first) = (
        rss.iter()
            .filter(|r| r.0 <= 60)
            .map(|r| r.1)
            .max()
            .unwrap_or(0),
        rss.iter()
            .filter(|r| r.0 <= 60)
            .map(|r| r.2)
            .max()
            .unwrap_or(0),
    );
    let (a_max, b_max) = (max(|r| r.1, 0), max(|r| r.2, 0));
    let (a_late, b_late) = (max(|r| r.1, 61), max(|r| r.2, 61));
    let est = estimates.lock().unwrap();
    let windows = (secs / 20).max(1);
    let per_window: Vec<usize> = (0..windows)
        .map(|w| est.iter().filter(|(t, _)| (*t as u64) / 20 == w).count())
        .collect();
    let last = |e: &str| e.lines().last().unwrap_or_default().to_string();
    eprintln!(
        "soak {secs} s: {boots} autopilot reboots, {} estimates received",
        est.len()
    );
    eprintln!("estimates per 20 s window: {per_window:?}");
    eprintln!("RSS A (sim + MAVLink): first minute max {a_first} kB, overall max {a_max} kB, after the first minute max {a_late} kB");
    eprintln!("RSS B (TMS flood):     first minute max {b_first} kB, overall max {b_max} kB, after the first minute max {b_late} kB");
    eprintln!("A: {}", last(&err_a));
    eprintln!("B: {}", last(&err_b));
    assert_eq!(
        hijacked.load(Ordering::Relaxed),
        0,
        "a spoofer received datagrams"
    );
    assert!(
        status_a.success() && status_b.success(),
        "{status_a} {status_b}"
    );
    assert!(last(&err_a).contains("stopped: ") && last(&err_b).contains("stopped: "));
    for (t, p) in est.iter() {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        assert!(
            p.iter().all(|c| c.is_finite()) && r < 100.0,
            "at {t}: {p:?}"
        );
    }
    // Estimates flow again after every reboot (the last, partial window aside).
    for (w, n) in per_window.iter().enumerate().take(windows as usize - 1) {
        assert!(*n > 100, "window {w}: {n} estimates");
    }
    assert!(err_a.contains("mavlink_other_peer="), "A: {}", last(&err_a));
    assert!(err_b.contains("tms_"), "B: {}", last(&err_b));
    assert!(a_max < 64 * 1024 && b_max < 64 * 1024, "{a_max} {b_max} kB");
    assert!(a_late <= a_first + 4096, "A grew: {a_first} → {a_late} kB");
    assert!(b_late <= b_first + 4096, "B grew: {b_first} → {b_late} kB");
}
