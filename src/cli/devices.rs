//! The raw side of `tetherloc calibrate` and `tetherloc check`: the devices the daemon
//! reads, read synchronously once per tick. The ADS1115s through the daemon's own scan
//! ([`crate::daemon::sources::scan_once`], behind the same [`I2cOpener`]), the TMS line
//! stream through a [`TmsTap`] (UDP, serial port, or a simulated TMS) and the daemon's
//! decoder ([`crate::sensors::tms::decode`]). `--sim` selects the simulated rig
//! ([`SimRig`]) instead of the hardware, once, at start-up.

use crate::config::daemon::{AdcConfig, TmsTransport};
use crate::config::Config;
use crate::daemon::runtime::Input;
use crate::daemon::sources::{self, AdcWorld, I2cOpener};
use crate::sensors::adc::I2cBus;
use crate::sensors::tms::{self, TmsErrorKind, TmsFrame};
use crate::sim::devices::{AdcInputs, SimAds1115, SimRig, SimTms};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Where the TMS's bytes come from.
pub trait TmsTap: Send {
    /// Appends the bytes that arrived since the last call (does not wait for more).
    fn poll(&mut self, buf: &mut Vec<u8>) -> std::io::Result<()>;
    /// What it is, for messages (`udp 0.0.0.0:14600`).
    fn describe(&self) -> String;
}

/// The TMS over UDP: every datagram that arrived, each ending a line.
pub struct UdpTap {
    /// The bound, non-blocking socket.
    sock: std::net::UdpSocket,
}

impl UdpTap {
    /// Binds `addr` (`IP:PORT`; port 0: the OS chooses, see [`UdpTap::local_addr`]).
    pub fn bind(addr: &str) -> std::io::Result<Self> {
        let sock = std::net::UdpSocket::bind(addr)?;
        sock.set_nonblocking(true)?;
        Ok(Self { sock })
    }

    /// The bound address.
    pub fn local_addr(&self) -> std::io::Result<std::net::SocketAddr> {
        self.sock.local_addr()
    }
}

impl TmsTap for UdpTap {
    fn poll(&mut self, buf: &mut Vec<u8>) -> std::io::Result<()> {
        let mut d = vec![0u8; sources::MAX_TMS_DATAGRAM + 1];
        loop {
            match self.sock.recv_from(&mut d) {
                Ok((n, _)) if n > sources::MAX_TMS_DATAGRAM => continue,
                Ok((n, _)) => {
                    buf.extend_from_slice(&d[..n]);
                    // As in the daemon: a datagram holds whole lines.
                    if buf.last() != Some(&b'\n') {
                        buf.push(b'\n');
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) => return Err(e),
            }
        }
    }
    fn describe(&self) -> String {
        match self.sock.local_addr() {
            Ok(a) => format!("udp {a}"),
            Err(_) => "udp".into(),
        }
    }
}

/// The TMS over a serial port.
pub struct SerialTap {
    /// The open port.
    port: Box<dyn serialport::SerialPort>,
    /// Its device, for messages.
    device: String,
}

impl SerialTap {
    /// Opens `device` at `baud`.
    pub fn open(device: &std::path::Path, baud: u32) -> std::io::Result<Self> {
        let device = device.to_string_lossy().into_owned();
        let port = serialport::new(&device, baud)
            .timeout(Duration::from_millis(1))
            .open()
            .map_err(std::io::Error::other)?;
        Ok(Self { port, device })
    }
}

impl TmsTap for SerialTap {
    fn poll(&mut self, buf: &mut Vec<u8>) -> std::io::Result<()> {
        let n = self.port.bytes_to_read().map_err(std::io::Error::other)? as usize;
        if n > 0 {
            let at = buf.len();
            buf.resize(at + n, 0);
            let got = std::io::Read::read(&mut self.port, &mut buf[at..])?;
            buf.truncate(at + got);
        }
        Ok(())
    }
    fn describe(&self) -> String {
        format!("serial {}", self.device)
    }
}

/// A simulated TMS: one line per poll.
pub struct SimTap(pub SimTms);

impl TmsTap for SimTap {
    fn poll(&mut self, buf: &mut Vec<u8>) -> std::io::Result<()> {
        buf.extend_from_slice(self.0.line().as_bytes());
        Ok(())
    }
    fn describe(&self) -> String {
        "simulated TMS".into()
    }
}

/// Simulated ADS1115s by I²C address (`--sim`, and the tests).
pub struct SimI2c(pub BTreeMap<u8, AdcInputs>);

impl I2cOpener for SimI2c {
    fn open(
        &self,
        _path: &std::path::Path,
        address: u8,
    ) -> std::io::Result<Box<dyn I2cBus + Send>> {
        match self.0.get(&address) {
            Some(i) => Ok(Box::new(SimAds1115::new(i.clone()))),
            None => Err(std::io::Error::from_raw_os_error(libc::ENXIO)),
        }
    }
}

/// One read of every device.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RawScan {
    /// The ADC counts per mapped axis (order of `[adc]`'s scan), or why not; `None` when
    /// the ADC is not read.
    pub adc: Option<Result<Vec<i16>, String>>,
    /// The newest TMS frame decoded in this read.
    pub tms: Option<TmsFrame>,
    /// Lines refused in this read.
    pub tms_refused: Vec<TmsErrorKind>,
    /// The TMS's I/O error, if any.
    pub tms_io: Option<String>,
}

/// The ADC world of one synchronous scan: opens through the opener, sleeps the thread.
struct ScanWorld<'a> {
    /// `[adc] device`.
    device: &'a std::path::Path,
    /// Opens the devices.
    opener: &'a dyn I2cOpener,
    /// Start of the session.
    t0: Instant,
}

impl AdcWorld for ScanWorld<'_> {
    type Bus = Box<dyn I2cBus + Send>;
    fn open(&mut self, address: u8) -> std::io::Result<Self::Bus> {
        self.opener.open(self.device, address)
    }
    fn sleep(&mut self, d: Duration) {
        std::thread::sleep(d);
    }
    fn now_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
    fn stopped(&self) -> bool {
        false
    }
    fn send(&mut self, _input: Input) -> bool {
        true
    }
}

/// The devices of a session.
pub struct Devices {
    /// `[adc]`, when the ADC is read.
    adc: Option<AdcConfig>,
    /// Opens the ADS1115s.
    opener: Arc<dyn I2cOpener>,
    /// The open ADS1115s (reopened after an error).
    open: sources::Devices<Box<dyn I2cBus + Send>>,
    /// The TMS, when it is read.
    tms: Option<Box<dyn TmsTap>>,
    /// Undecoded TMS bytes.
    buf: Vec<u8>,
    /// The simulated rig (`--sim`).
    pub rig: Option<SimRig>,
    /// Session start.
    t0: Instant,
}

impl Devices {
    /// The devices `[sources]` enables, read as `[adc]` and `[tms]` say; with `sim`, the
    /// simulated rig of that layout (both sources, whatever `[sources]` says).
    pub fn open(cfg: &Config, sim: bool) -> std::io::Result<Self> {
        let d = &cfg.daemon;
        if sim {
            let rig = SimRig::new(&d.adc);
            let opener = Arc::new(SimI2c(rig.adcs.clone()));
            let tap = Box::new(SimTap(SimTms::new(rig.tms.clone())));
            let mut dev = Self::with(Some(d.adc.clone()), opener, Some(tap));
            dev.rig = Some(rig);
            return Ok(dev);
        }
        let tms: Option<Box<dyn TmsTap>> = match (&d.tms.transport, d.tms_enabled) {
            (_, false) => None,
            (TmsTransport::Udp(a), true) => Some(Box::new(UdpTap::bind(a)?)),
            (TmsTransport::Serial { device, baud }, true) => {
                Some(Box::new(SerialTap::open(device, *baud)?))
            }
        };
        let adc = d.adc_enabled.then(|| d.adc.clone());
        Ok(Self::with(adc, Arc::new(sources::LinuxI2c), tms))
    }

    /// Devices from parts (the tests' simulated ones).
    pub fn with(
        adc: Option<AdcConfig>,
        opener: Arc<dyn I2cOpener>,
        tms: Option<Box<dyn TmsTap>>,
    ) -> Self {
        Self {
            adc,
            opener,
            open: sources::Devices::default(),
            tms,
            buf: Vec::new(),
            rig: None,
            t0: Instant::now(),
        }
    }

    /// What is read, for the header line.
    pub fn describe(&self) -> String {
        let mut parts = vec![];
        if let Some(a) = &self.adc {
            let axes: Vec<String> = a
                .scan
                .axes
                .iter()
                .map(|(ch, c)| format!("{}=AIN{ch}", c.axis))
                .collect();
            let second = match a.base_address {
                Some(b) if b != a.address => format!(", the base angles on 0x{b:02x}"),
                _ => String::new(),
            };
            parts.push(format!(
                "ADS1115 {} 0x{:02x} ({}{second})",
                a.device.display(),
                a.address,
                axes.join(" ")
            ));
        }
        if let Some(t) = &self.tms {
            parts.push(format!("TMS {}", t.describe()));
        }
        if self.rig.is_some() {
            parts.push("(simulated)".into());
        }
        parts.join(", ")
    }

    /// The ADC configuration read, if any.
    pub fn adc(&self) -> Option<&AdcConfig> {
        self.adc.as_ref()
    }

    /// Whether the TMS is read.
    pub fn has_tms(&self) -> bool {
        self.tms.is_some()
    }

    /// Reads every device once.
    pub fn scan(&mut self) -> RawScan {
        let mut out = RawScan::default();
        if let Some(cfg) = &self.adc {
            let mut counts = vec![0i16; cfg.scan.axes.len()];
            let mut w = ScanWorld {
                device: &cfg.device,
                opener: self.opener.as_ref(),
                t0: self.t0,
            };
            out.adc = Some(
                match sources::scan_once(cfg, &mut self.open, &mut counts, &mut w) {
                    Ok(_) => Ok(counts),
                    Err(e) => {
                        self.open = sources::Devices::default();
                        Err(format!("{}: {e}", cfg.device.display()))
                    }
                },
            );
        }
        if let Some(t) = &mut self.tms {
            if let Err(e) = t.poll(&mut self.buf) {
                out.tms_io = Some(format!("{}: {e}", t.describe()));
            }
            let mut at = 0;
            while at < self.buf.len() {
                match tms::decode(&self.buf[at..]) {
                    Ok(Some((f, n))) => {
                        out.tms = Some(f);
                        at += n;
                    }
                    Ok(None) => break,
                    Err(e) => {
                        out.tms_refused.push(e.kind);
                        at += e.consumed;
                    }
                }
            }
            self.buf.drain(..at);
        }
        out
    }
}

/// Waits until `next`, then moves it one period on (a steady rate that does not drift).
pub fn tick(next: &mut Instant, period: Duration) {
    let now = Instant::now();
    if *next > now {
        std::thread::sleep(*next - now);
    }
    *next += period;
    if *next < Instant::now() {
        *next = Instant::now() + period;
    }
}
