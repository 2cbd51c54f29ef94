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
use crate::daemon::runtime::{Backoff, Clock, Input, ShutdownRx};
use crate::estimator::assembly::{Counter, RateLimiter, Reading};
use crate::estimator::frames::Gimbal;
use crate::flightlog::LogRow;
use crate::sensors::adc::{read_channel, I2cBus};
use crate::sensors::tms::{self, TmsErrorKind, TmsFrame};
use crate::sim::sitl::{GroundTruth, SitlTether, Skip, UsedTruth, TRUTH_CSV_HEADER};
use std::io::Write;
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

/// `tetherloc sitl --record-truth`: the true states the tether used, one CSV line each
/// ([`UsedTruth::csv_line`]), which `tetherloc sitl --truth` replays through the same
/// coupling.
pub struct TruthRecorder {
    /// The file, buffered.
    out: std::io::BufWriter<std::fs::File>,
}

impl TruthRecorder {
    /// Creates the file and writes the header.
    pub fn create(path: &std::path::Path) -> std::io::Result<Self> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(out, "{TRUTH_CSV_HEADER}")?;
        Ok(Self { out })
    }

    /// Appends one state.
    pub fn write(&mut self, used: &UsedTruth) -> std::io::Result<()> {
        writeln!(self.out, "{}", used.csv_line())
    }

    /// Flushes what is buffered.
    pub fn finish(mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// The SITL source: each true state from PX4 moves the simulated tether and becomes one
/// complete sample (with the truth), stamped on the daemon clock. Returns on shutdown,
/// when the link is gone, or when the configured PX4 time is over.
pub async fn run_sitl(
    mut tether: SitlTether,
    mut record: Option<TruthRecorder>,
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
            Err(Skip::NoClock) => {
                let _ = tx.send(Input::Bad(Counter::TruthNoClock)).await;
                continue;
            }
        };
        if sent == 0 {
            tracing::info!("sitl: first true state from PX4; the tether follows the vehicle");
        }
        if let (Some(r), Some(used)) = (&mut record, tether.used()) {
            if let Err(e) = r.write(used) {
                tracing::warn!("sitl: --record-truth stopped, the flight goes on: {e}");
                record = None;
            }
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
    if let Some(r) = record {
        if let Err(e) = r.finish() {
            tracing::warn!("sitl: --record-truth: the last states were not written: {e}");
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

/// Largest TMS datagram (bytes): a datagram carries whole lines of at most
/// [`tms::MAX_LINE`] bytes; a longer one is dropped whole and counted `tms_oversized`.
pub const MAX_TMS_DATAGRAM: usize = 2048;

/// Counts a failing TMS device or socket, logs it at most once per interval, and waits
/// out the back-off (returns `false` on shutdown).
async fn tms_trouble(
    what: &str,
    e: &std::io::Error,
    backoff: &mut Backoff,
    log: &mut RateLimiter,
    clock: Clock,
    tx: &mpsc::Sender<Input>,
    shutdown: &mut ShutdownRx,
) -> bool {
    let wait = backoff.next_delay();
    if let Some(n) = log.check(Counter::TmsIoError, clock.now_s()) {
        tracing::warn!("tms {what}: {e}; retrying in {wait:?} ({n} more suppressed)");
    }
    if tx.send(Input::Bad(Counter::TmsIoError)).await.is_err() {
        return false;
    }
    tokio::select! {
        _ = shutdown.wait() => false,
        _ = tokio::time::sleep(wait) => true,
    }
}

/// Runs the TMS source until shutdown. `udp` is the bound socket for the UDP transport.
/// A datagram over [`MAX_TMS_DATAGRAM`] is dropped (`tms_oversized`); socket and serial
/// errors are counted (`tms_io_error`), retried with [`device_backoff`] and logged at
/// most once per `log_interval_s`.
pub async fn run_tms(
    cal: TmsConfig,
    udp: Option<tokio::net::UdpSocket>,
    log_interval_s: f64,
    clock: Clock,
    tx: mpsc::Sender<Input>,
    mut shutdown: ShutdownRx,
) {
    let mut buf = Vec::with_capacity(2 * tms::MAX_LINE);
    let mut out = Vec::new();
    // One byte more than the largest datagram, so a longer one shows as too long.
    let mut chunk = vec![0u8; MAX_TMS_DATAGRAM + 1];
    let mut backoff = device_backoff();
    let mut log = RateLimiter::new(log_interval_s);
    match (&cal.transport, udp) {
        (TmsTransport::Udp(addr), Some(sock)) => loop {
            let r = tokio::select! {
                _ = shutdown.wait() => return,
                r = sock.recv_from(&mut chunk) => r,
            };
            let n = match r {
                Ok((n, _)) if n > MAX_TMS_DATAGRAM => {
                    if tx.send(Input::Bad(Counter::TmsOversized)).await.is_err() {
                        return;
                    }
                    continue;
                }
                Ok((n, _from)) => {
                    backoff.reset();
                    n
                }
                Err(e) => {
                    let what = format!("udp {addr}");
                    if !tms_trouble(&what, &e, &mut backoff, &mut log, clock, &tx, &mut shutdown)
                        .await
                    {
                        return;
                    }
                    continue;
                }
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
            let what = format!("serial {}", device.display());
            let mut port = match tokio_serial_open(device, *baud) {
                Ok(p) => p,
                Err(e) => {
                    if !tms_trouble(&what, &e, &mut backoff, &mut log, clock, &tx, &mut shutdown)
                        .await
                    {
                        return;
                    }
                    continue;
                }
            };
            buf.clear();
            let e = loop {
                let n = tokio::select! {
                    _ = shutdown.wait() => return,
                    r = port.read(&mut chunk) => match r {
                        Ok(0) => break std::io::Error::from(std::io::ErrorKind::UnexpectedEof),
                        Ok(n) => n,
                        Err(e) => break e,
                    },
                };
                backoff.reset();
                let t = clock.now_s();
                buf.extend_from_slice(&chunk[..n]);
                drain_lines(&mut buf, &cal, t, &mut out);
                for i in out.drain(..) {
                    if tx.send(i).await.is_err() {
                        return;
                    }
                }
            };
            if !tms_trouble(&what, &e, &mut backoff, &mut log, clock, &tx, &mut shutdown).await {
                return;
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

/// What the ADC scan loop needs around it: the daemon's is the i2c-dev device, the
/// thread's sleep, the daemon clock and the estimator's channel ([`run_adc`]); a test's
/// is a fake bus and a fake clock.
pub trait AdcWorld {
    /// The opened device.
    type Bus: I2cBus;
    /// Opens the device at 7-bit `address` (the gimbal's `[adc] address`, or the base
    /// angles' `base_address` when they are on a second ADS1115).
    fn open(&mut self, address: u8) -> std::io::Result<Self::Bus>;
    /// Sleeps (blocking).
    fn sleep(&mut self, d: Duration);
    /// The daemon clock (s).
    fn now_s(&self) -> f64;
    /// Whether shutdown was triggered.
    fn stopped(&self) -> bool;
    /// Hands an input to the estimator; `false` once it is gone.
    fn send(&mut self, input: Input) -> bool;
}

/// Back-off of a failing device: 10 ms after the first error, doubling to 1 s.
pub fn device_backoff() -> Backoff {
    Backoff::new(Duration::from_millis(10), Duration::from_secs(1))
}

/// Sleeps `d` in slices of at most 50 ms, returning early on shutdown.
fn pause<W: AdcWorld>(w: &mut W, d: Duration) {
    let mut left = d;
    while !left.is_zero() && !w.stopped() {
        let s = left.min(Duration::from_millis(50));
        w.sleep(s);
        left -= s;
    }
}

/// The ADC scan loop until shutdown: each scan of the mapped channels becomes a gimbal
/// reading (and a base-angle reading when `[adc.alpha_o]`, `[adc.beta_o]` are mapped,
/// on spare channels or a second ADS1115) stamped at the scan's midpoint. A device that
/// fails to open or to convert is counted (`adc_io_error`), reopened after an
/// exponential back-off ([`device_backoff`]) and logged at most once per `log_interval_s`.
pub fn scan_adc<W: AdcWorld>(cfg: &AdcConfig, log_interval_s: f64, w: &mut W) {
    let mut dev = Devices::<W::Bus>::default();
    let mut counts = vec![0i16; cfg.scan.axes.len()];
    let mut backoff = device_backoff();
    let mut log = RateLimiter::new(log_interval_s);
    while !w.stopped() {
        let t0 = match scan_once(cfg, &mut dev, &mut counts, w) {
            Ok(t0) => t0,
            Err(e) => {
                dev = Devices::default();
                let wait = backoff.next_delay();
                if let Some(n) = log.check(Counter::AdcIoError, w.now_s()) {
                    tracing::warn!(
                        "adc {}: {e}; reopening in {wait:?} ({n} more suppressed)",
                        cfg.device.display()
                    );
                }
                if !w.send(Input::Bad(Counter::AdcIoError)) {
                    return;
                }
                pause(w, wait);
                continue;
            }
        };
        backoff.reset();
        let t_s = 0.5 * (t0 + w.now_s());
        let angles = cfg.scan.calibrate(&counts);
        let base = match angles {
            Ok(a) => a.alpha_o_rad.zip(a.beta_o_rad),
            Err(_) => None,
        };
        let input = match angles {
            Ok(a) => match (a.gimbal_a_rad, a.gimbal_b_rad) {
                (Some(a_rad), Some(b_rad)) => Input::Reading(Reading::Gimbal {
                    t_s,
                    gimbal: Gimbal { a_rad, b_rad },
                }),
                _ => Input::Bad(Counter::AdcUnmapped),
            },
            Err(_) => Input::Bad(Counter::AdcOutOfRange),
        };
        if let Some((alpha_o_rad, beta_o_rad)) = base {
            let r = Reading::Base {
                t_s,
                alpha_o_rad,
                beta_o_rad,
            };
            if !w.send(Input::Reading(r)) {
                return;
            }
        }
        if !w.send(input) {
            return;
        }
    }
}

/// The open devices of a scan: the gimbal's ADS1115, and a second one for the base
/// angles when they are on another address (also read by `tetherloc calibrate`/`check`).
pub struct Devices<B> {
    /// `[adc] address`.
    main: Option<B>,
    /// `[adc] base_address`, when it differs.
    base: Option<B>,
}

impl<B> Default for Devices<B> {
    fn default() -> Self {
        Self {
            main: None,
            base: None,
        }
    }
}

/// Whether an axis is a base angle (read from `base_address` when that is set).
fn is_base_axis(axis: &str) -> bool {
    matches!(axis, "alpha_o" | "beta_o")
}

/// One scan of the mapped channels into `counts`, opening the device first when `dev` is
/// `None`: its start time (s), or the error of the open or of any conversion (then
/// reset `dev` to reopen).
pub fn scan_once<W: AdcWorld>(
    cfg: &AdcConfig,
    dev: &mut Devices<W::Bus>,
    counts: &mut [i16],
    w: &mut W,
) -> std::io::Result<f64> {
    if dev.main.is_none() {
        dev.main = Some(w.open(cfg.address)?);
    }
    let second = cfg.base_address.filter(|a| *a != cfg.address);
    if let (Some(a), None) = (second, &dev.base) {
        dev.base = Some(w.open(a)?);
    }
    let t0 = w.now_s();
    let mut failed = None;
    for (i, (ch, cal)) in cfg.scan.axes.iter().enumerate() {
        let d = match (&mut dev.main, &mut dev.base) {
            (_, Some(b)) if is_base_axis(cal.axis) => b,
            (Some(m), _) => m,
            (None, _) => continue,
        };
        let mut sleep = |t| w.sleep(t);
        match read_channel(d, *ch, cfg.full_scale_v, cfg.rate_sps, &mut sleep) {
            Ok(c) => counts[i] = c,
            Err(e) => failed = Some(e),
        }
    }
    failed.map_or(Ok(t0), Err)
}

/// Opens the I²C devices the ADC scan reads: Linux i2c-dev in the daemon
/// ([`LinuxI2c`]), simulated ADS1115s in the tests (`crate::sim::devices`).
pub trait I2cOpener: Send + Sync {
    /// Opens the device at `path`, bound to the 7-bit `address`.
    fn open(&self, path: &std::path::Path, address: u8) -> std::io::Result<Box<dyn I2cBus + Send>>;
}

/// The real bus: [`I2cDev`].
pub struct LinuxI2c;

impl I2cOpener for LinuxI2c {
    fn open(&self, path: &std::path::Path, address: u8) -> std::io::Result<Box<dyn I2cBus + Send>> {
        Ok(Box::new(I2cDev::open(path, address)?))
    }
}

/// The daemon's ADC world: the opened I²C device, the thread's sleep, the daemon clock.
struct DeviceAdc {
    /// `[adc] device`, `address`.
    cfg: AdcConfig,
    /// Opens the device.
    opener: std::sync::Arc<dyn I2cOpener>,
    /// The daemon clock.
    clock: Clock,
    /// The estimator's channel.
    tx: mpsc::Sender<Input>,
    /// Shutdown.
    shutdown: ShutdownRx,
}

impl AdcWorld for DeviceAdc {
    type Bus = Box<dyn I2cBus + Send>;
    fn open(&mut self, address: u8) -> std::io::Result<Self::Bus> {
        self.opener.open(&self.cfg.device, address)
    }
    fn sleep(&mut self, d: Duration) {
        std::thread::sleep(d);
    }
    fn now_s(&self) -> f64 {
        self.clock.now_s()
    }
    fn stopped(&self) -> bool {
        self.shutdown.is_set()
    }
    fn send(&mut self, input: Input) -> bool {
        self.tx.blocking_send(input).is_ok()
    }
}

/// Runs the ADC scan loop ([`scan_adc`]) on a blocking thread until shutdown.
pub async fn run_adc(
    cfg: AdcConfig,
    opener: std::sync::Arc<dyn I2cOpener>,
    log_interval_s: f64,
    clock: Clock,
    tx: mpsc::Sender<Input>,
    shutdown: ShutdownRx,
) {
    // A plain thread rather than spawn_blocking: it lives as long as the daemon (and a
    // blocking task would stop tokio's paused test clock from auto-advancing).
    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let mut world = DeviceAdc {
        cfg: cfg.clone(),
        opener,
        clock,
        tx,
        shutdown,
    };
    let spawned = std::thread::Builder::new()
        .name("adc".into())
        .spawn(move || {
            scan_adc(&cfg, log_interval_s, &mut world);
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

    /// A bus that opens but whose conversions always fail (a device unplugged after
    /// open, or a wrong address), on a fake clock: no real time passes.
    struct FailingBus {
        /// Fake time (s), advanced by every sleep.
        t_s: f64,
        /// Devices opened.
        opens: usize,
        /// Fake time of every `adc_io_error` sent (s).
        errors_s: Vec<f64>,
    }

    struct Broken;

    impl I2cBus for Broken {
        fn write(&mut self, _: &[u8]) -> std::io::Result<()> {
            Ok(())
        }
        fn read(&mut self, _: &mut [u8]) -> std::io::Result<()> {
            Err(std::io::Error::from_raw_os_error(libc::EREMOTEIO))
        }
    }

    impl AdcWorld for FailingBus {
        type Bus = Broken;
        fn open(&mut self, _address: u8) -> std::io::Result<Broken> {
            self.opens += 1;
            Ok(Broken)
        }
        fn sleep(&mut self, d: Duration) {
            self.t_s += d.as_secs_f64();
        }
        fn now_s(&self) -> f64 {
            self.t_s
        }
        fn stopped(&self) -> bool {
            self.t_s >= 10.0
        }
        fn send(&mut self, input: Input) -> bool {
            if input == Input::Bad(Counter::AdcIoError) {
                self.errors_s.push(self.t_s);
            }
            true
        }
    }

    #[test]
    fn a_failing_adc_is_reopened_with_exponential_back_off() {
        let cfg = crate::config::Config::default().daemon.adc;
        let mut w = FailingBus {
            t_s: 0.0,
            opens: 0,
            errors_s: vec![],
        };
        scan_adc(&cfg, 5.0, &mut w);
        // 10 s of a failing device: reopened after 10 ms, 20 ms, … 640 ms, then once a
        // second. Without the back-off it was reopened after every failed conversion
        // (about 4000 times here, 80 000 a second on the real bus).
        assert!((14..=18).contains(&w.opens), "{} opens in 10 s", w.opens);
        assert_eq!(w.errors_s.len(), w.opens);
        // The gaps between failures: the back-off plus one conversion (~2.4 ms).
        let gaps_ms: Vec<u64> = w
            .errors_s
            .windows(2)
            .map(|p| ((p[1] - p[0]) * 100.0).floor() as u64 * 10)
            .collect();
        assert_eq!(
            gaps_ms[..9],
            [10, 20, 40, 80, 160, 320, 640, 1000, 1000],
            "{gaps_ms:?}"
        );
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
