//! `tetherloc bench daemon`: the daemon against a mock autopilot on loopback.
//!
//! * Latency: a 200 Hz log (from the simulator) replayed into the daemon in-process, output
//!   at the 50 Hz maximum; latency = mock arrival time − the sample's arrival stamp, both on
//!   the daemon clock. Baseline in the same run: a bare loopback UDP datagram at 200 Hz,
//!   send → receive.
//! * Footprint: the real binary as a child process (`run --replay` of a 50 Hz log, MAVLink
//!   to a loopback sink): resident memory and CPU from `/proc`, against the same child
//!   idle (a sensor outage over the whole run: timers and heartbeat only).

use crate::cli::run::RunArgs;
use crate::config::Config;
use crate::daemon;
use crate::estimator::assembly::Counter;
use crate::flightlog::LogWriter;
use crate::sim::FlightSim;
use anyhow::{Context, Result};
use mavlink::dialects::common::MavMessage;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Options of `tetherloc bench daemon`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchDaemonArgs {
    /// Seconds per measurement.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn write_sim_log(cfg: &Config, rate_hz: f64, seconds: f64, path: &Path) -> Result<()> {
    let mut sc = cfg.sim.clone();
    sc.sample_rate_hz = rate_hz;
    let mut sim = FlightSim::new(&crate::sim::FlightSpec::default(), &sc);
    let f = std::fs::File::create(path).with_context(|| format!("create {}", path.display()))?;
    let mut w = LogWriter::new(std::io::BufWriter::new(f))?;
    while let Some(r) = sim.next_sample() {
        if r.t_s > seconds {
            break;
        }
        w.write(&r)?;
    }
    w.finish()?;
    Ok(())
}

async fn udp_baseline(seconds: f64) -> Result<Vec<f64>> {
    let rx = tokio::net::UdpSocket::bind("127.0.0.1:0").await?;
    let tx = tokio::net::UdpSocket::bind("127.0.0.1:0").await?;
    let to = rx.local_addr()?;
    let mut lat = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    let payload = [0u8; 117];
    let mut buf = [0u8; 256];
    let n = (seconds * 200.0) as usize;
    for _ in 0..n {
        tick.tick().await;
        let t = Instant::now();
        tx.send_to(&payload, to).await?;
        rx.recv_from(&mut buf).await?;
        lat.push(t.elapsed().as_secs_f64());
    }
    Ok(lat)
}

async fn daemon_latency(cfg: &Config, log: &Path, seconds: f64) -> Result<(Vec<f64>, u64)> {
    let sock = tokio::net::UdpSocket::bind("127.0.0.1:0").await?;
    let addr = sock.local_addr()?;
    let mut cfg = cfg.clone();
    cfg.daemon.output_rate_hz = crate::config::daemon::MAX_OUTPUT_RATE_HZ;
    let args = RunArgs {
        replay: Some(log.to_path_buf()),
        mavlink: Some(format!("udpout:{addr}")),
        duration: Some(seconds),
        pace: 1.0,
        ..RunArgs::default()
    };
    let plan = args.plan(&cfg)?;
    let running = daemon::start(cfg, plan, Box::new(std::io::sink())).await?;
    let clock = running.clock;
    let mut lat = Vec::new();
    let mut buf = vec![0u8; 2048];
    let mut join = Box::pin(running.join());
    let summary = loop {
        tokio::select! {
            s = &mut join => break s,
            r = sock.recv_from(&mut buf) => {
                let (n, _) = r?;
                let now = clock.now_s();
                let mut rd = mavlink::MavlinkReader::new(&buf[..n]);
                while let Ok((_, m)) = rd.read_any_message::<MavMessage>() {
                    if let MavMessage::VISION_POSITION_ESTIMATE(v) = m {
                        lat.push(now - v.usec as f64 / 1e6);
                    }
                }
            }
        }
    };
    Ok((lat, summary.counters.get(Counter::Estimates)))
}

/// `(rss_kib, hwm_kib, cpu_fraction_of_one_core)` of a child daemon over `seconds`.
fn child_footprint(log: &Path, seconds: f64, idle: bool) -> Result<(u64, u64, f64)> {
    let sink = std::net::UdpSocket::bind("127.0.0.1:0")?;
    let addr = sink.local_addr()?;
    sink.set_read_timeout(Some(Duration::from_millis(50)))?;
    let exe = std::env::current_exe()?;
    let exe_name = exe.clone();
    let mut cmd = std::process::Command::new(exe);
    cmd.args(["run", "--replay"])
        .arg(log)
        .args(["--mavlink", &format!("udpout:{addr}")])
        .env("RUST_LOG", "error")
        .stdout(std::process::Stdio::null());
    if idle {
        cmd.args(["--outage", "0:100000"]);
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start {} (rebuilt meanwhile?)", exe_name.display()))?;
    let pid = child.id();
    let ticks = || -> Result<f64> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .with_context(|| format!("daemon child {pid} exited early"))?;
        let rest = stat.rsplit_once(')').map(|x| x.1).unwrap_or("");
        let f: Vec<&str> = rest.split_whitespace().collect();
        // Fields after the command: state is index 0; utime, stime are 11, 12.
        Ok(f[11].parse::<f64>()? + f[12].parse::<f64>()?)
    };
    let warmup = Instant::now();
    let mut buf = [0u8; 2048];
    while warmup.elapsed() < Duration::from_secs(1) {
        let _ = sink.recv_from(&mut buf);
    }
    let (t0, c0) = (Instant::now(), ticks()?);
    while t0.elapsed().as_secs_f64() < seconds {
        let _ = sink.recv_from(&mut buf);
    }
    let (dt, c1) = (t0.elapsed().as_secs_f64(), ticks()?);
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .with_context(|| format!("daemon child {pid} exited early"))?;
    let kib = |key: &str| {
        status
            .lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
    };
    let (rss, hwm) = (kib("VmRSS:"), kib("VmHWM:"));
    // SAFETY: signal to our own child; then reap it.
    unsafe { libc::kill(pid as i32, libc::SIGTERM) };
    let _ = child.wait();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Ok((rss, hwm, (c1 - c0) / hz / dt))
}

/// Runs the benchmark, printing figures with their baselines.
pub fn run(args: &BenchDaemonArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    let secs = args.seconds.clamp(1.0, 600.0);
    let dir: PathBuf = std::env::temp_dir().join(format!("tetherloc-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let log200 = dir.join("flight-200hz.csv");
    let log50 = dir.join("flight-50hz.csv");
    write_sim_log(cfg, 200.0, secs + 5.0, &log200)?;
    write_sim_log(cfg, 50.0, 2.0 * secs + 10.0, &log50)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let (mut base, (mut lat, estimates)) = rt.block_on(async {
        let base = udp_baseline(secs).await?;
        let d = daemon_latency(cfg, &log200, secs).await?;
        anyhow::Ok((base, d))
    })?;
    let ms = |x: f64| x * 1e3;
    writeln!(
        out,
        "latency, sample arrival -> datagram received (200 Hz input, 50 Hz output, {secs} s):"
    )?;
    let (b50, b99) = (percentile(&mut base, 0.5), percentile(&mut base, 0.99));
    let (d50, d99, dmax) = (
        percentile(&mut lat, 0.5),
        percentile(&mut lat, 0.99),
        percentile(&mut lat, 1.0),
    );
    writeln!(
        out,
        "  baseline loopback UDP datagram: p50 {:.3} ms  p99 {:.3} ms  (n = {})",
        ms(b50),
        ms(b99),
        base.len()
    )?;
    writeln!(
        out,
        "  daemon:                         p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms  (n = {}, {} estimates)  p99 = {:.1}x baseline  [target p99 <= 1 ms]",
        ms(d50),
        ms(d99),
        ms(dmax),
        lat.len(),
        estimates,
        d99 / b99
    )?;
    let (rss, hwm, cpu) = child_footprint(&log50, secs, false)?;
    let (rss0, hwm0, cpu0) = child_footprint(&log50, secs, true)?;
    writeln!(
        out,
        "footprint of `tetherloc run` (child process, {secs} s):"
    )?;
    writeln!(
        out,
        "  idle (no samples):   RSS {:.1} MB (peak {:.1} MB)  CPU {:.2} % of one core",
        rss0 as f64 / 1024.0,
        hwm0 as f64 / 1024.0,
        cpu0 * 100.0
    )?;
    writeln!(
        out,
        "  50 Hz input, 30 Hz output: RSS {:.1} MB (peak {:.1} MB)  CPU {:.2} % of one core  [targets RSS <= 30 MB, CPU <= 2 %]",
        rss as f64 / 1024.0,
        hwm as f64 / 1024.0,
        cpu * 100.0
    )?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
