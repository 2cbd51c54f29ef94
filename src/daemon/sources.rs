//! The daemon's input tasks, one per I/O source, each sending [`Input`]s stamped on the
//! daemon [`Clock`] into the estimator's channel:
//!
//! * [`run_rows`]: log replay and the built-in simulator (complete samples with truth),
//!   paced in real time (or faster with `--speed`), with optional simulated outages;
//! * [`run_tms`]: the tether management system line stream over UDP or a serial port
//!   (decoder in [`crate::sensors::tms`]);
//! * [`run_adc`]: the ADS1115 on a blocking thread (register maths in [`crate::sensors::adc`]).
//!
//! The MAVLink attitude source lives with the link (`mavlink.rs`).

use crate::config::daemon::{AdcConfig, TmsConfig, TmsTransport};
use crate::daemon::i2c::I2cDev;
use crate::daemon::runtime::{Clock, Input, ShutdownRx};
use crate::estimator::assembly::{Counter, Reading};
use crate::estimator::frames::Gimbal;
use crate::flightlog::LogRow;
use crate::sensors::adc::read_channel;
use crate::sensors::tms::{self, TmsErrorKind, TmsFrame};
use crate::sim::sitl::{GroundTruth, SitlTether, Skip};
use std::net::SocketAddr;
use std::time::Duration;
use tokio::io::AsyncReadExt;
use tokio::sync::mpsc;

/// A simulated sensor outage: no samples for `len_s` from `start_s` (source time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outage {
    /// Start, seconds after the source started.
    pub start_s: f64,
    /// Length (s).
    pub len_s: f64,
}

impl std::str::FromStr for Outage {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (a, b) = s
            .split_once(':')
            .ok_or_else(|| format!("expected START_S:LEN_S, got {s:?}"))?;
        let p = |x: &str| {
            x.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| format!("not a non-negative number: {x:?}"))
        };
        Ok(Outage {
            start_s: p(a)?,
            len_s: p(b)?,
        })
    }
}

/// Pacing of a row source.
#[derive(Debug, Clone, PartialEq)]
pub struct RowPacing {
    /// Speed factor: 1 = real time, 0 = as fast as the channel takes them.
    pub speed: f64,
    /// Stop after this much source time (s).
    pub duration_s: Option<f64>,
    /// Simulated outages.
    pub outages: Vec<Outage>,
}

/// Sends a row as one complete sample (with its truth) stamped now on the daemon clock:
/// `Some(true)` sent, `Some(false)` unusable (counted), `None` once the estimator is gone.
async fn send_row(row: &LogRow, clock: Clock, tx: &mpsc::Sender<Input>) -> Option<bool> {
    let Some(mut sample) = row.sample() else {
        return tx
            .send(Input::Bad(Counter::NoDroneAngle))
            .await
            .ok()
            .map(|_| false);
    };
    sample.t_s = clock.now_s();
    let r = Reading::Full {
        sample,
        truth_base_m: row.gt_m,
    };
    tx.send(Input::Reading(r)).await.ok().map(|_| true)
}

/// The SITL source: each true state from PX4 moves the simulated tether and becomes one
/// complete sample (with the truth), stamped on the daemon clock. Returns on shutdown,
/// when the link is gone, or when the configured PX4 time is over.
pub async fn run_sitl(
    mut tether: SitlTether,
    mut truth: mpsc::Receiver<GroundTruth>,
    clock: Clock,
    tx: mpsc::Sender<Input>,
    mut shutdown: ShutdownRx,
) -> u64 {
    let mut sent = 0;
    loop {
        let g = tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            g = truth.recv() => match g { Some(g) => g, None => break },
        };
        let row = match tether.step(&g) {
            Ok(row) => row,
            Err(Skip::Done) => {
                tracing::info!("sitl: --duration of PX4 time reached");
                break;
            }
            Err(Skip::NotNewer) => {
                let _ = tx.send(Input::Bad(Counter::TruthNotNewer)).await;
                continue;
            }
        };
        if sent == 0 {
            tracing::info!("sitl: first true state from PX4; the tether follows the vehicle");
        }
        if let Some(o) = tether.overpull() {
            let detail = format!(
                "the tether pulls {:.1} N on the vehicle (stretched {:.3} m beyond the paid-out length), more than the {:.1} N it could pull against: PX4's vehicle does not feel the tether and outruns the winch",
                o.tension_n, o.stretch_m, o.limit_n
            );
            let event = Input::Event {
                counter: Counter::SitlTetherOverpull,
                detail,
            };
            if tx.send(event).await.is_err() {
                break;
            }
        }
        match send_row(&row, clock, &tx).await {
            Some(true) => sent += 1,
            Some(false) => {}
            None => break,
        }
    }
    sent
}

/// Plays rows (log replay or simulator) as complete samples, stamped with the daemon clock
/// at emission. Returns when the rows end, the duration is reached or on shutdown.
pub async fn run_rows<I: Iterator<Item = LogRow> + Send>(
    rows: I,
    pacing: RowPacing,
    clock: Clock,
    tx: mpsc::Sender<Input>,
    mut shutdown: ShutdownRx,
) -> u64 {
    let start_s = clock.now_s();
    let mut t0: Option<f64> = None;
    let mut sent = 0;
    for row in rows {
        let rel = row.t_s - *t0.get_or_insert(row.t_s);
        if pacing.duration_s.is_some_and(|d| rel > d) {
            break;
        }
        if pacing.speed > 0.0 {
            let at = clock.instant_at(start_s + rel / pacing.speed);
            tokio::select! {
                _ = shutdown.wait() => break,
                _ = tokio::time::sleep_until(at) => {}
            }
        } else if shutdown.is_set() {
            break;
        }
        if pacing
            .outages
            .iter()
            .any(|o| rel >= o.start_s && rel < o.start_s + o.len_s)
        {
            continue;
        }
        match send_row(&row, clock, &tx).await {
            Some(true) => sent += 1,
            Some(false) => {}
            None => break,
        }
    }
    sent
}

/// The counter of a refused TMS line (named as [`TmsErrorKind::reason`]).
fn tms_counter(kind: TmsErrorKind) -> Counter {
    match kind {
        TmsErrorKind::BadChecksum => Counter::TmsBadChecksum,
        TmsErrorKind::Overlong => Counter::TmsOverlong,
        TmsErrorKind::Malformed(_) => Counter::TmsMalformed,
    }
}

/// Calibrates one TMS frame into a tether reading, or the counter of the failure.
pub fn calibrate_tms(f: &TmsFrame, cal: &TmsConfig, t_s: f64) -> Result<Reading, Counter> {
    let length_m = cal
        .tether
        .length_m(f.length_counts as f64)
        .map_err(|_| Counter::TmsOutOfRange)?;
    let tension_n = cal
        .tether
        .tension_n(f64::from(f.tension_raw))
        .map_err(|_| Counter::TmsOutOfRange)?;
    let base_rad = match f.base_angles_raw {
        Some((a, b)) => Some((
            cal.alpha_o
                .apply(f64::from(a))
                .map_err(|_| Counter::TmsOutOfRange)?,
            cal.beta_o
                .apply(f64::from(b))
                .map_err(|_| Counter::TmsOutOfRange)?,
        )),
        None => None,
    };
    Ok(Reading::Tether {
        t_s,
        length_m,
        tension_n: Some(tension_n),
        base_rad,
    })
}

/// Decodes every complete line in `buf` (consumed lines are drained) into inputs.
fn drain_lines(buf: &mut Vec<u8>, cal: &TmsConfig, t_s: f64, out: &mut Vec<Input>) {
    let mut at = 0;
    while at < buf.len() {
        match tms::decode(&buf[at..]) {
            Ok(Some((frame, n))) => {
                at += n;
                out.push(match calibrate_tms(&frame, cal, t_s) {
                    Ok(r) => Input::Reading(r),
                    Err(reason) => Input::Bad(reason),
                });
            }
            Ok(None) => break,
            Err(e) => {
                at += e.consumed;
                out.push(Input::Bad(tms_counter(e.kind)));
            }
        }
    }
    buf.drain(..at);
}

/// Binds the TMS UDP socket (separately, so tests learn the OS-chosen port).
pub async fn bind_tms_udp(addr: &str) -> std::io::Result<tokio::net::UdpSocket> {
    tokio::net::UdpSocket::bind(addr).await
}

/// Runs the TMS source until shutdown. `udp` is the bound socket for the UDP transport.
pub async fn run_tms(
    cal: TmsConfig,
    udp: Option<tokio::net::UdpSocket>,
    clock: Clock,
    tx: mpsc::Sender<Input>,
    mut shutdown: ShutdownRx,
) {
    let mut buf = Vec::with_capacity(2 * tms::MAX_LINE);
    let mut out = Vec::new();
    let mut chunk = vec![0u8; 2048];
    match (&cal.transport, udp) {
        (TmsTransport::Udp(_), Some(sock)) => loop {
            let n = tokio::select! {
                _ = shutdown.wait() => return,
                r = sock.recv_from(&mut chunk) => match r {
                    Ok((n, _from)) => n,
                    Err(e) => { tracing::warn!("tms udp: {e}"); continue }
                },
            };
            let t = clock.now_s();
            buf.extend_from_slice(&chunk[..n]);
            // A datagram holds whole lines: a missing final newline ends the line anyway.
            if buf.last() != Some(&b'\n') {
                buf.push(b'\n');
            }
            drain_lines(&mut buf, &cal, t, &mut out);
            for i in out.drain(..) {
                if tx.send(i).await.is_err() {
                    return;
                }
            }
        },
        (TmsTransport::Serial { device, baud }, _) => loop {
            let port = tokio_serial_open(device, *baud);
            let mut port = match port {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!("tms serial {}: {e}; retrying in 1 s", device.display());
                    tokio::select! {
                        _ = shutdown.wait() => return,
                        _ = tokio::time::sleep(Duration::from_secs(1)) => continue,
                    }
                }
            };
            buf.clear();
            loop {
                let n = tokio::select! {
                    _ = shutdown.wait() => return,
                    r = port.read(&mut chunk) => match r {
                        Ok(0) => break,
                        Ok(n) => n,
                        Err(e) => { tracing::warn!("tms serial {}: {e}", device.display()); break }
                    },
                };
                let t = clock.now_s();
                buf.extend_from_slice(&chunk[..n]);
                drain_lines(&mut buf, &cal, t, &mut out);
                for i in out.drain(..) {
                    if tx.send(i).await.is_err() {
                        return;
                    }
                }
            }
        },
        (TmsTransport::Udp(a), None) => tracing::error!("tms udp {a}: socket not bound"),
    }
}

/// The serial port as an async byte stream: a blocking reader thread feeding a pipe-like
/// channel keeps the dependency set small (no tokio-serial).
fn tokio_serial_open(
    device: &std::path::Path,
    baud: u32,
) -> std::io::Result<tokio::io::DuplexStream> {
    let mut port = serialport::new(device.to_string_lossy(), baud)
        .timeout(Duration::from_millis(100))
        .open()
        .map_err(std::io::Error::other)?;
    let (mut w, r) = tokio::io::duplex(4096);
    std::thread::Builder::new()
        .name("tms-serial".into())
        .spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().build();
            let Ok(rt) = rt else { return };
            let mut b = [0u8; 512];
            loop {
                match port.read(&mut b) {
                    Ok(0) => return,
                    Ok(n) => {
                        use tokio::io::AsyncWriteExt;
                        if rt.block_on(w.write_all(&b[..n])).is_err() {
                            return; // reader dropped: daemon shutting down
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                    Err(_) => return,
                }
            }
        })?;
    Ok(r)
}

/// Runs the ADC scan loop on a blocking thread until shutdown; each scan of the mapped
/// channels becomes a gimbal reading stamped at the scan's midpoint.
pub async fn run_adc(cfg: AdcConfig, clock: Clock, tx: mpsc::Sender<Input>, shutdown: ShutdownRx) {
    // A plain thread rather than spawn_blocking: it lives as long as the daemon (and a
    // blocking task would stop tokio's paused test clock from auto-advancing).
    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let body = move || {
        let mut dev: Option<I2cDev> = None;
        let mut counts = vec![0i16; cfg.scan.axes.len()];
        while !shutdown.is_set() {
            let d = match &mut dev {
                Some(d) => d,
                None => match I2cDev::open(&cfg.device, cfg.address) {
                    Ok(d) => dev.insert(d),
                    Err(e) => {
                        tracing::warn!("adc {}: {e}; retrying in 1 s", cfg.device.display());
                        let _ = tx.blocking_send(Input::Bad(Counter::AdcIoError));
                        // Retry after 1 s, checking for shutdown every 50 ms.
                        for _ in 0..20 {
                            if shutdown.is_set() {
                                return;
                            }
                            std::thread::sleep(Duration::from_millis(50));
                        }
                        continue;
                    }
                },
            };
            let t0 = clock.now_s();
            let mut failed = false;
            for (i, (ch, _)) in cfg.scan.axes.iter().enumerate() {
                match read_channel(
                    d,
                    *ch,
                    cfg.full_scale_v,
                    cfg.rate_sps,
                    &mut std::thread::sleep,
                ) {
                    Ok(c) => counts[i] = c,
                    Err(_) => failed = true,
                }
            }
            if failed {
                dev = None;
                if tx.blocking_send(Input::Bad(Counter::AdcIoError)).is_err() {
                    return;
                }
                continue;
            }
            let t_s = 0.5 * (t0 + clock.now_s());
            let input = match cfg.scan.calibrate(&counts) {
                Ok(a) => match (a.gimbal_a_rad, a.gimbal_b_rad) {
                    (Some(a_rad), Some(b_rad)) => Input::Reading(Reading::Gimbal {
                        t_s,
                        gimbal: Gimbal { a_rad, b_rad },
                    }),
                    _ => Input::Bad(Counter::AdcUnmapped),
                },
                Err(_) => Input::Bad(Counter::AdcOutOfRange),
            };
            if tx.blocking_send(input).is_err() {
                return;
            }
        }
    };
    let spawned = std::thread::Builder::new()
        .name("adc".into())
        .spawn(move || {
            body();
            let _ = done_tx.send(());
        });
    match spawned {
        Ok(_) => {
            let _ = done_rx.await;
        }
        Err(e) => tracing::error!("adc thread: {e}"),
    }
}

/// Local address of a bound UDP socket, for messages.
pub fn local_addr(s: &tokio::net::UdpSocket) -> Option<SocketAddr> {
    s.local_addr().ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensors::calib::{LinearCal, TetherCal};

    fn cal() -> TmsConfig {
        let ax = |axis| LinearCal {
            axis,
            offset_rad: 0.0,
            rad_per_count: 1e-4,
            min_counts: -20_000.0,
            max_counts: 20_000.0,
        };
        TmsConfig {
            transport: TmsTransport::Udp("127.0.0.1:0".into()),
            tether: TetherCal {
                length_zero_counts: 0.0,
                counts_per_m: 1000.0,
                length_range_m: (0.2, 100.0),
                tension_coeffs: [0.0, 0.01, 0.0],
                tension_raw_range: (0.0, 1e5),
            },
            alpha_o: ax("alpha_o"),
            beta_o: ax("beta_o"),
        }
    }

    #[test]
    fn lines_are_decoded_calibrated_and_bad_ones_counted() {
        let good = tms::encode(&TmsFrame {
            seq: 1,
            length_counts: 4284,
            tension_raw: 350,
            base_angles_raw: Some((17_740, 8_410)),
        });
        let far = tms::encode(&TmsFrame {
            seq: 2,
            length_counts: 1_000_000_000,
            tension_raw: 350,
            base_angles_raw: None,
        });
        let mut buf = format!("{good}$TMS,xx*00\n{far}{}", &good[..10]).into_bytes();
        let mut out = vec![];
        drain_lines(&mut buf, &cal(), 1.5, &mut out);
        assert_eq!(buf, &good.as_bytes()[..10]);
        assert_eq!(out.len(), 3);
        let Input::Reading(Reading::Tether {
            t_s,
            length_m,
            tension_n,
            base_rad: Some((a, b)),
        }) = out[0]
        else {
            panic!("{:?}", out[0])
        };
        assert_eq!((t_s, tension_n), (1.5, Some(3.5)));
        assert!(
            (length_m - 4.284).abs() < 1e-12
                && (a - 1.774).abs() < 1e-12
                && (b - 0.841).abs() < 1e-12
        );
        assert!(matches!(
            out[1],
            Input::Bad(Counter::TmsBadChecksum) | Input::Bad(Counter::TmsMalformed)
        ));
        assert!(matches!(out[2], Input::Bad(Counter::TmsOutOfRange)));
        assert_eq!(
            "1.5:0.3".parse::<Outage>().unwrap(),
            Outage {
                start_s: 1.5,
                len_s: 0.3
            }
        );
        assert!("1.5".parse::<Outage>().is_err());
    }

    #[test]
    fn tms_counters_are_named_as_the_decoder_says() {
        for k in [
            TmsErrorKind::BadChecksum,
            TmsErrorKind::Overlong,
            TmsErrorKind::Malformed("x"),
        ] {
            assert_eq!(tms_counter(k).as_str(), k.reason());
        }
    }
}
