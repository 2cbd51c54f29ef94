//! The daemon's sections of `config.toml` (`[daemon]`, `[sources]`, `[mavlink]`, `[tms]`,
//! `[adc]`): raw serde structs mirroring the file (`deny_unknown_fields`, every key
//! optional with the shipped default) and their validation into [`DaemonConfig`]. Errors
//! are [`ConfigError::Invalid`] naming the file and the dotted key.

use crate::config::validate::{ConfigError, Validator};
use crate::sensors::calib::{LinearCal, TetherCal};
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;

/// Highest VISION_POSITION_ESTIMATE rate we send (Hz); EKF2 gains nothing above it.
pub const MAX_OUTPUT_RATE_HZ: f64 = 50.0;

/// Largest raw count magnitude of any encoder or ADC (a 32-bit counter).
pub const MAX_COUNTS: f64 = 4_294_967_296.0;
/// Largest calibrated angle span of one axis (rad): two turns.
pub const MAX_ANGLE_SPAN_RAD: f64 = 4.0 * std::f64::consts::PI;
/// Longest tether the length calibration may cover (m).
pub const MAX_TETHER_M: f64 = 1000.0;
/// Largest magnitude of a tension fit coefficient (N per raw unit to the power i).
pub const MAX_TENSION_COEFF: f64 = 1e6;
/// Valid 7-bit I²C addresses of a slave device (0x00–0x02 and 0x78–0x7F are reserved).
pub const I2C_ADDRESSES: std::ops::RangeInclusive<u8> = 0x03..=0x77;

/// `[daemon]`: output timing and health.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawDaemon {
    /// Rate of position messages to PX4 (Hz, 1..=50).
    pub output_rate_hz: f64,
    /// An estimate older than this when it is due to be sent is dropped (ms).
    pub max_latency_ms: f64,
    /// A gap in the estimates longer than this increments `reset_counter` (ms).
    pub gap_reset_ms: f64,
    /// Interval of the status line / systemd STATUS (s).
    pub status_interval_s: f64,
    /// Minimum interval between two log lines for the same rejection reason (s).
    pub log_interval_s: f64,
    /// Minimum interval between two STATUSTEXT messages of the same kind to the ground
    /// station (s); 0 = send none.
    pub statustext_interval_s: f64,
}

impl Default for RawDaemon {
    fn default() -> Self {
        Self {
            output_rate_hz: 30.0,
            max_latency_ms: 100.0,
            gap_reset_ms: 400.0,
            status_interval_s: 5.0,
            log_interval_s: 5.0,
            statustext_interval_s: 5.0,
        }
    }
}

/// `[sources]`: which hardware inputs run and how old their data may be.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawSources {
    /// Read the tether management system stream (length, tension, base angles).
    pub tms: bool,
    /// Read the ADS1115 (drone gimbal potentiometers).
    pub adc: bool,
    /// Oldest base-angle reading combined into a sample (ms).
    pub max_age_base_ms: f64,
    /// Oldest drone gimbal reading combined into a sample (ms).
    pub max_age_gimbal_ms: f64,
    /// Oldest PX4 attitude combined into a sample (ms).
    pub max_age_attitude_ms: f64,
}

impl Default for RawSources {
    fn default() -> Self {
        Self {
            tms: false,
            adc: false,
            max_age_base_ms: 100.0,
            max_age_gimbal_ms: 100.0,
            max_age_attitude_ms: 100.0,
        }
    }
}

/// `[mavlink]`: the link to PX4.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawMavlink {
    /// `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `serial:DEV:BAUD`.
    pub address: String,
    /// Our MAVLink system id (the vehicle's, normally 1).
    pub system_id: u8,
    /// Our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    pub component_id: u8,
    /// `vision_position_estimate` or `odometry`.
    pub message: String,
    /// Send the tether's velocity too (ODOMETRY only; PX4 fuses it with `EKF2_EV_CTRL`
    /// bit 2).
    pub velocity: bool,
    /// ATTITUDE_QUATERNION rate requested from PX4 (Hz); 0 = do not request.
    pub attitude_rate_hz: f64,
    /// File holding the 32-byte MAVLink 2 signing key (64 hex digits); empty = no signing.
    /// `${CREDENTIALS_DIRECTORY}` in it stands for systemd's credentials directory.
    pub signing_key_file: String,
    /// Signing link id.
    pub signing_link_id: u8,
    /// The autopilot's system id (PX4's `MAV_SYS_ID`, default 1): only it is listened to.
    pub target_system: u8,
    /// The autopilot's component id; 0 = the component of its first heartbeat.
    pub target_component: u8,
    /// `udpin` only: the autopilot's `IP:PORT`; empty = the sender of its first heartbeat.
    pub peer: String,
}

impl Default for RawMavlink {
    fn default() -> Self {
        Self {
            address: "udpin:0.0.0.0:14540".into(),
            system_id: 1,
            component_id: 197,
            message: "vision_position_estimate".into(),
            velocity: false,
            attitude_rate_hz: 50.0,
            signing_key_file: String::new(),
            signing_link_id: 0,
            target_system: 1,
            target_component: 0,
            peer: String::new(),
        }
    }
}

/// One angle axis' linear calibration as written in the file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawAxis {
    /// ADC channel (0..=3), `[adc.*]` only; absent = axis not on the ADC.
    #[serde(default)]
    pub channel: Option<u8>,
    /// Angle at zero counts (rad).
    pub offset_rad: f64,
    /// Slope (rad per count).
    pub rad_per_count: f64,
    /// Calibrated raw range, lower end (counts).
    pub min_counts: f64,
    /// Calibrated raw range, upper end (counts).
    pub max_counts: f64,
}

impl RawAxis {
    /// A 300° potentiometer centred on mid-scale of an ADS1115 at ±4.096 V, 3.3 V supply.
    fn pot(channel: Option<u8>) -> Self {
        // 3.3 V = 26400 counts span 300° = 5.236 rad, centred at 13200.
        let rad_per_count = 300f64.to_radians() / 26_400.0;
        Self {
            channel,
            offset_rad: -13_200.0 * rad_per_count,
            rad_per_count,
            min_counts: 0.0,
            max_counts: 26_400.0,
        }
    }
    /// A 16-bit encoder (65536 counts per turn) with zero at count 0.
    fn encoder() -> Self {
        Self {
            channel: None,
            offset_rad: 0.0,
            rad_per_count: std::f64::consts::TAU / 65_536.0,
            min_counts: -32_768.0,
            max_counts: 32_768.0,
        }
    }
}

/// `[tms]`: the tether management system stream and its calibration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawTms {
    /// `udp` or `serial`.
    pub transport: String,
    /// UDP address to listen on (`udp`).
    pub udp_listen: String,
    /// Serial device (`serial`).
    pub serial_device: String,
    /// Serial baud rate.
    pub serial_baud: u32,
    /// Encoder count at zero free length.
    pub length_zero_counts: f64,
    /// Encoder counts per metre.
    pub counts_per_m: f64,
    /// Calibrated length range (m): `[min, max]`.
    pub length_range_m: [f64; 2],
    /// Tension fit `N = c0 + c1·r + c2·r²` (`[c0, c1, c2]`).
    pub tension_coeffs: [f64; 3],
    /// Calibrated raw load-cell range `[min, max]`.
    pub tension_raw_range: [f64; 2],
    /// Base azimuth encoder.
    pub alpha_o: RawAxis,
    /// Base elevation encoder.
    pub beta_o: RawAxis,
}

impl Default for RawTms {
    fn default() -> Self {
        Self {
            transport: "udp".into(),
            udp_listen: "0.0.0.0:14600".into(),
            serial_device: "/dev/ttyUSB0".into(),
            serial_baud: 115_200,
            length_zero_counts: 0.0,
            counts_per_m: 1000.0,
            length_range_m: [0.2, 100.0],
            tension_coeffs: [0.0, 0.01, 0.0],
            tension_raw_range: [-1000.0, 100_000.0],
            alpha_o: RawAxis::encoder(),
            beta_o: RawAxis::encoder(),
        }
    }
}

/// `[adc]`: the ADS1115.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawAdc {
    /// i2c-dev device.
    pub device: String,
    /// 7-bit I²C address (72 = 0x48, ADDR pin to GND).
    pub address: u8,
    /// PGA full scale (V).
    pub full_scale_v: f64,
    /// Data rate (samples/s).
    pub rate_sps: u32,
    /// Drone gimbal angle a.
    pub gimbal_a: RawAxis,
    /// Drone gimbal angle b.
    pub gimbal_b: RawAxis,
    /// 7-bit I²C address of a second ADS1115 carrying the base angles; 0 = the base
    /// angles, when mapped, are on spare channels of the first.
    pub base_address: u8,
    /// Base azimuth potentiometer, when the base angles are read by an ADS1115.
    pub alpha_o: Option<RawAxis>,
    /// Base elevation potentiometer (with `alpha_o`).
    pub beta_o: Option<RawAxis>,
}

impl Default for RawAdc {
    fn default() -> Self {
        Self {
            device: "/dev/i2c-1".into(),
            address: 0x48,
            full_scale_v: 4.096,
            rate_sps: 860,
            gimbal_a: RawAxis::pot(Some(0)),
            gimbal_b: RawAxis::pot(Some(1)),
            base_address: 0,
            alpha_o: None,
            beta_o: None,
        }
    }
}

/// Which position message goes to PX4.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputMessage {
    /// VISION_POSITION_ESTIMATE (#102).
    VisionPositionEstimate,
    /// ODOMETRY (#331), LOCAL_NED, estimator type VISION.
    Odometry,
}

/// TMS transport.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TmsTransport {
    /// Datagrams to this listen address.
    Udp(String),
    /// A serial port.
    Serial {
        /// Device path.
        device: PathBuf,
        /// Baud rate.
        baud: u32,
    },
}

/// Where the MAVLink link goes: `[mavlink] address` (or `--mavlink`), parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkAddress {
    /// `udpin:IP:PORT`: listen there (port 0: the OS chooses); one peer, see
    /// [`MavlinkConfig::peer`].
    UdpIn(SocketAddr),
    /// `udpout:IP:PORT`: send there, and hear only datagrams from there.
    UdpOut(SocketAddr),
    /// `tcpout:`, `tcpin:`, `serial:`: opened by the mavlink crate from the address string.
    Stream,
}

/// Validated `[mavlink]`.
#[derive(Debug, Clone, PartialEq)]
pub struct MavlinkConfig {
    /// Connection address as written (checked: it parses into [`MavlinkConfig::link`]).
    pub address: String,
    /// The address, parsed.
    pub link: LinkAddress,
    /// The autopilot's system id: messages from any other system are ignored (counted).
    pub target_system: u8,
    /// The autopilot's component id, when configured; otherwise the component of its
    /// first heartbeat.
    pub target_component: Option<u8>,
    /// `udpin`: the only address datagrams are taken from; `None` = the sender of the
    /// autopilot's first heartbeat.
    pub peer: Option<SocketAddr>,
    /// System id.
    pub system_id: u8,
    /// Component id.
    pub component_id: u8,
    /// Message kind.
    pub message: OutputMessage,
    /// Whether ODOMETRY carries the tether's velocity (`estimator::velocity`).
    pub velocity: bool,
    /// Requested ATTITUDE_QUATERNION rate (Hz), 0 = none.
    pub attitude_rate_hz: f64,
    /// Signing key and link id.
    pub signing: Option<([u8; 32], u8)>,
}

/// Validated `[tms]`.
#[derive(Debug, Clone, PartialEq)]
pub struct TmsConfig {
    /// Where the stream comes from.
    pub transport: TmsTransport,
    /// Length and tension calibration.
    pub tether: TetherCal,
    /// Base azimuth calibration.
    pub alpha_o: LinearCal,
    /// Base elevation calibration.
    pub beta_o: LinearCal,
}

/// Validated `[adc]`.
#[derive(Debug, Clone, PartialEq)]
pub struct AdcConfig {
    /// Device path.
    pub device: PathBuf,
    /// Slave address.
    pub address: u8,
    /// Full scale (V), one of the PGA settings.
    pub full_scale_v: f64,
    /// Rate (SPS), one of the chip's rates.
    pub rate_sps: u32,
    /// Channel and calibration per mapped axis.
    pub scan: crate::sensors::adc::AdcScan,
    /// The second ADS1115 the base axes (`alpha_o`, `beta_o`) are read from; `None` =
    /// the same device.
    pub base_address: Option<u8>,
}

/// The raw sections [`DaemonConfig::from_raw`] validates together.
#[derive(Debug, Clone, Copy)]
pub struct RawSections<'a> {
    /// `[daemon]`.
    pub daemon: &'a RawDaemon,
    /// `[sources]`.
    pub sources: &'a RawSources,
    /// `[mavlink]`.
    pub mavlink: &'a RawMavlink,
    /// `[tms]`.
    pub tms: &'a RawTms,
    /// `[adc]`.
    pub adc: &'a RawAdc,
}

/// Everything the daemon reads from the file, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonConfig {
    /// Position message rate (Hz).
    pub output_rate_hz: f64,
    /// Maximum age of an estimate at send time (s).
    pub max_latency_s: f64,
    /// Gap that increments `reset_counter` (s).
    pub gap_reset_s: f64,
    /// Status interval (s).
    pub status_interval_s: f64,
    /// Log rate limit per reason (s).
    pub log_interval_s: f64,
    /// STATUSTEXT rate limit per kind (s); 0 = none sent.
    pub statustext_interval_s: f64,
    /// TMS enabled.
    pub tms_enabled: bool,
    /// ADC enabled.
    pub adc_enabled: bool,
    /// Maximum age of base angles (s).
    pub max_age_base_s: f64,
    /// Maximum age of the gimbal reading (s).
    pub max_age_gimbal_s: f64,
    /// Maximum age of the attitude (s).
    pub max_age_attitude_s: f64,
    /// The MAVLink link.
    pub mavlink: MavlinkConfig,
    /// The TMS.
    pub tms: TmsConfig,
    /// The ADC.
    pub adc: AdcConfig,
}

/// One calibrated axis of `[tms]` / `[adc]`: offset within ±2π·2 rad, a non-zero slope
/// of at most 1 rad per count, counts within ±2³², and a calibrated span of at most two
/// turns.
fn axis(
    v: &Validator,
    key: &str,
    axis: &'static str,
    a: &RawAxis,
) -> Result<LinearCal, ConfigError> {
    let k = |name: &str| format!("{key}.{name}");
    let c = LinearCal {
        axis,
        offset_rad: v.range(
            &k("offset_rad"),
            a.offset_rad,
            -MAX_ANGLE_SPAN_RAD,
            MAX_ANGLE_SPAN_RAD,
        )?,
        rad_per_count: v.magnitude(&k("rad_per_count"), a.rad_per_count, 1e-12, 1.0)?,
        min_counts: v.range(&k("min_counts"), a.min_counts, -MAX_COUNTS, MAX_COUNTS)?,
        max_counts: v.range(&k("max_counts"), a.max_counts, -MAX_COUNTS, MAX_COUNTS)?,
    };
    if c.min_counts > c.max_counts {
        return Err(v.invalid(&k("max_counts"), "must be ≥ min_counts"));
    }
    let span_rad = (c.max_counts - c.min_counts) * c.rad_per_count.abs();
    if span_rad > MAX_ANGLE_SPAN_RAD {
        return Err(v.invalid(
            &k("rad_per_count"),
            format!(
                "the calibrated span (max_counts − min_counts) × |rad_per_count| is {span_rad:.3} rad, more than two turns ({MAX_ANGLE_SPAN_RAD:.3} rad)"
            ),
        ));
    }
    Ok(c)
}

/// `IP:PORT` with the port in `lo..=65535`; `localhost` stands for 127.0.0.1. Pure: no
/// name lookup.
fn socket_addr(hostport: &str, lo: u16) -> Result<SocketAddr, String> {
    let (host, port) = hostport
        .rsplit_once(':')
        .ok_or_else(|| format!("expected HOST:PORT, got {hostport:?}"))?;
    let port: u16 = port
        .parse()
        .ok()
        .filter(|p| *p >= lo)
        .ok_or_else(|| format!("port must be {lo}..=65535, got {port:?}"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let ip: std::net::IpAddr = if host == "localhost" {
        std::net::Ipv4Addr::LOCALHOST.into()
    } else {
        host.parse()
            .map_err(|_| format!("HOST must be an IP address (or localhost), got {host:?}"))?
    };
    Ok(SocketAddr::new(ip, port))
}

/// Parses a MAVLink address without opening anything: the transport, `IP:PORT` with the
/// port in range (`udpin`/`tcpin` may use port 0, the OS chooses), `serial:DEV:BAUD` with
/// a baud rate in 50..=4000000.
pub fn check_address(address: &str) -> Result<LinkAddress, String> {
    const EXPECTED: &str =
        "expected udpin:IP:PORT, udpout:IP:PORT, tcpout:HOST:PORT or serial:DEV:BAUD";
    let (kind, rest) = address
        .split_once(':')
        .ok_or_else(|| format!("no transport ({EXPECTED})"))?;
    let link = match kind {
        "udpin" => LinkAddress::UdpIn(socket_addr(rest, 0)?),
        "udpout" => LinkAddress::UdpOut(socket_addr(rest, 1)?),
        "tcpout" | "tcpin" => {
            let (_, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| format!("expected HOST:PORT, got {rest:?}"))?;
            let lo = if kind == "tcpin" { 0 } else { 1 };
            if !port.parse::<u16>().is_ok_and(|p| p >= lo) {
                return Err(format!("port must be {lo}..=65535, got {port:?}"));
            }
            LinkAddress::Stream
        }
        "serial" => {
            let (_, baud) = rest
                .rsplit_once(':')
                .ok_or_else(|| format!("expected serial:DEV:BAUD, got {address:?}"))?;
            if !baud
                .parse::<u32>()
                .is_ok_and(|b| (MIN_BAUD..=MAX_BAUD).contains(&b))
            {
                return Err(format!(
                    "baud rate must be {MIN_BAUD}..={MAX_BAUD}, got {baud:?}"
                ));
            }
            LinkAddress::Stream
        }
        other => return Err(format!("unknown transport {other:?} ({EXPECTED})")),
    };
    // What the crate itself will be asked to open must parse there too.
    if link == LinkAddress::Stream {
        mavlink::ConnectionAddress::parse_address(address)
            .map_err(|e| format!("{e} ({EXPECTED})"))?;
    }
    Ok(link)
}

/// Lowest serial baud rate accepted (`serial:DEV:BAUD`, `[tms] serial_baud`).
pub const MIN_BAUD: u32 = 50;
/// Highest serial baud rate accepted: above every UART a companion computer has.
pub const MAX_BAUD: u32 = 4_000_000;

impl MavlinkConfig {
    /// Sets the address (`--mavlink`, `--px4`), checked as in the file, and that a
    /// configured `peer` goes with `udpin`.
    pub fn set_address(&mut self, address: &str) -> Result<(), String> {
        let link = check_address(address)?;
        if self.peer.is_some() && !matches!(link, LinkAddress::UdpIn(_)) {
            return Err("[mavlink] peer is set, which needs a udpin: address".into());
        }
        self.address = address.to_string();
        self.link = link;
        Ok(())
    }
}

/// The placeholder in `[mavlink] signing_key_file` for the directory systemd passes its
/// credentials in (`LoadCredential=`, docs/deploy.md).
pub const CREDENTIALS_PLACEHOLDER: &str = "${CREDENTIALS_DIRECTORY}";

/// `path` with [`CREDENTIALS_PLACEHOLDER`] replaced by `credentials_dir` (systemd's
/// `$CREDENTIALS_DIRECTORY`); an error when the path needs it and it is not set.
pub fn expand_credentials(path: &str, credentials_dir: Option<&str>) -> Result<String, String> {
    if !path.contains(CREDENTIALS_PLACEHOLDER) {
        return Ok(path.to_string());
    }
    match credentials_dir {
        Some(dir) if !dir.is_empty() => Ok(path.replace(CREDENTIALS_PLACEHOLDER, dir)),
        _ => Err(format!(
            "{path}: $CREDENTIALS_DIRECTORY is not set (the unit needs \
             LoadCredential=mavlink-signing-key:FILE, docs/deploy.md)"
        )),
    }
}

fn parse_key(text: &str) -> Option<[u8; 32]> {
    let hex: String = text.chars().filter(|c| !c.is_whitespace()).collect();
    if hex.len() != 64 {
        return None;
    }
    let mut key = [0u8; 32];
    for (i, k) in key.iter_mut().enumerate() {
        *k = u8::from_str_radix(hex.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(key)
}

impl DaemonConfig {
    /// Validates the raw sections.
    pub fn from_raw(r: RawSections, v: &Validator) -> Result<Self, ConfigError> {
        let d = r.daemon;
        let s = r.sources;
        let m = r.mavlink;
        let link = check_address(&m.address).map_err(|e| v.invalid("mavlink.address", e))?;
        let peer = if m.peer.is_empty() {
            None
        } else {
            if !matches!(link, LinkAddress::UdpIn(_)) {
                return Err(v.invalid("mavlink.peer", "only goes with a udpin: address"));
            }
            Some(socket_addr(&m.peer, 1).map_err(|e| v.invalid("mavlink.peer", e))?)
        };
        if m.target_system == 0 {
            return Err(v.invalid("mavlink.target_system", "must be 1..=255"));
        }
        let message = match m.message.as_str() {
            "vision_position_estimate" => OutputMessage::VisionPositionEstimate,
            "odometry" => OutputMessage::Odometry,
            other => {
                return Err(v.invalid(
                    "mavlink.message",
                    format!("must be \"vision_position_estimate\" or \"odometry\", got {other:?}"),
                ))
            }
        };
        if m.velocity && message != OutputMessage::Odometry {
            return Err(v.invalid(
                "mavlink.velocity",
                "needs message = \"odometry\": VISION_POSITION_ESTIMATE has no velocity",
            ));
        }
        let signing = if m.signing_key_file.is_empty() {
            None
        } else {
            let creds = std::env::var("CREDENTIALS_DIRECTORY").ok();
            let path = expand_credentials(&m.signing_key_file, creds.as_deref())
                .map_err(|e| v.invalid("mavlink.signing_key_file", e))?;
            let text = std::fs::read_to_string(&path)
                .map_err(|e| v.invalid("mavlink.signing_key_file", format!("{path}: {e}")))?;
            let key = parse_key(&text).ok_or_else(|| {
                v.invalid(
                    "mavlink.signing_key_file",
                    "must hold 64 hexadecimal digits (32 bytes)",
                )
            })?;
            Some((key, m.signing_link_id))
        };
        if m.component_id == 0 {
            return Err(v.invalid("mavlink.component_id", "must be 1..=255"));
        }
        if m.system_id == 0 {
            return Err(v.invalid("mavlink.system_id", "must be 1..=255"));
        }
        let t = r.tms;
        let transport = match t.transport.as_str() {
            "udp" => TmsTransport::Udp(t.udp_listen.clone()),
            "serial" => TmsTransport::Serial {
                device: PathBuf::from(&t.serial_device),
                baud: t.serial_baud,
            },
            other => {
                return Err(v.invalid(
                    "tms.transport",
                    format!("must be \"udp\" or \"serial\", got {other:?}"),
                ))
            }
        };
        socket_addr(&t.udp_listen, 0).map_err(|e| v.invalid("tms.udp_listen", e))?;
        v.range(
            "tms.serial_baud",
            f64::from(t.serial_baud),
            f64::from(MIN_BAUD),
            f64::from(MAX_BAUD),
        )?;
        let cpm = v.magnitude("tms.counts_per_m", t.counts_per_m, 1.0, 1e7)?;
        let lr = t.length_range_m;
        if !(lr.iter().all(|x| x.is_finite())
            && lr[0] > 0.0
            && lr[1] > lr[0]
            && lr[1] <= MAX_TETHER_M)
        {
            return Err(v.invalid(
                "tms.length_range_m",
                format!("must be [min, max] with 0 < min < max ≤ {MAX_TETHER_M} m, got {lr:?}"),
            ));
        }
        for (i, c) in t.tension_coeffs.iter().enumerate() {
            v.range(
                &format!("tms.tension_coeffs[{i}]"),
                *c,
                -MAX_TENSION_COEFF,
                MAX_TENSION_COEFF,
            )?;
        }
        let tr = [
            v.range(
                "tms.tension_raw_range[0]",
                t.tension_raw_range[0],
                -MAX_COUNTS,
                MAX_COUNTS,
            )?,
            v.range(
                "tms.tension_raw_range[1]",
                t.tension_raw_range[1],
                -MAX_COUNTS,
                MAX_COUNTS,
            )?,
        ];
        if tr[1] < tr[0] {
            return Err(v.invalid("tms.tension_raw_range", "must be [min, max] with min ≤ max"));
        }
        let tms = TmsConfig {
            transport,
            tether: TetherCal {
                length_zero_counts: v.range(
                    "tms.length_zero_counts",
                    t.length_zero_counts,
                    -MAX_COUNTS,
                    MAX_COUNTS,
                )?,
                counts_per_m: cpm,
                length_range_m: (lr[0], lr[1]),
                tension_coeffs: t.tension_coeffs,
                tension_raw_range: (tr[0], tr[1]),
            },
            alpha_o: axis(v, "tms.alpha_o", "alpha_o", &t.alpha_o)?,
            beta_o: axis(v, "tms.beta_o", "beta_o", &t.beta_o)?,
        };
        let a = r.adc;
        if !I2C_ADDRESSES.contains(&a.address) {
            return Err(v.invalid(
                "adc.address",
                format!(
                    "must be a 7-bit I²C address 0x03..=0x77 (3..=119), got {} (0x{:02x})",
                    a.address, a.address
                ),
            ));
        }
        crate::sensors::adc::config_word(0, a.full_scale_v, 860)
            .map_err(|e| v.invalid("adc.full_scale_v", e.to_string()))?;
        crate::sensors::adc::config_word(0, 4.096, a.rate_sps)
            .map_err(|e| v.invalid("adc.rate_sps", e.to_string()))?;
        let base_address = match a.base_address {
            0 => None,
            b if !I2C_ADDRESSES.contains(&b) => {
                return Err(v.invalid(
                    "adc.base_address",
                    format!(
                    "must be 0 (same device) or a 7-bit I²C address 0x03..=0x77 (3..=119), got {b}"
                ),
                ))
            }
            b => Some(b),
        };
        let base_axes = match (&a.alpha_o, &a.beta_o) {
            (Some(al), Some(be)) => {
                vec![("adc.alpha_o", "alpha_o", al), ("adc.beta_o", "beta_o", be)]
            }
            (None, None) if base_address.is_some() => {
                return Err(v.invalid(
                    "adc.base_address",
                    "is set but [adc.alpha_o] and [adc.beta_o] are not",
                ))
            }
            (None, None) => vec![],
            (Some(_), None) => {
                return Err(v.invalid("adc.beta_o", "is required with [adc.alpha_o]"))
            }
            (None, Some(_)) => {
                return Err(v.invalid("adc.alpha_o", "is required with [adc.beta_o]"))
            }
        };
        let separate = base_address.is_some_and(|b| b != a.address);
        let mut axes = Vec::new();
        // (channel, on the second device) of every mapped axis: a channel is used once per device.
        let mut used: Vec<(u8, bool)> = Vec::new();
        for (key, name, ax) in [
            ("adc.gimbal_a", "gimbal_a", &a.gimbal_a),
            ("adc.gimbal_b", "gimbal_b", &a.gimbal_b),
        ]
        .into_iter()
        .chain(base_axes)
        {
            let cal = axis(v, key, name, ax)?;
            let ch = ax
                .channel
                .ok_or_else(|| v.invalid(&format!("{key}.channel"), "is required"))?;
            if ch > 3 {
                return Err(v.invalid(
                    &format!("{key}.channel"),
                    format!("must be 0..=3, got {ch}"),
                ));
            }
            let on_second = separate && (name == "alpha_o" || name == "beta_o");
            if used.contains(&(ch, on_second)) {
                return Err(v.invalid(
                    &format!("{key}.channel"),
                    format!("channel {ch} is used twice"),
                ));
            }
            used.push((ch, on_second));
            axes.push((ch, cal));
        }
        Ok(DaemonConfig {
            output_rate_hz: v.range(
                "daemon.output_rate_hz",
                d.output_rate_hz,
                1.0,
                MAX_OUTPUT_RATE_HZ,
            )?,
            max_latency_s: v.range("daemon.max_latency_ms", d.max_latency_ms, 1.0, 190.0)? / 1e3,
            gap_reset_s: v.range("daemon.gap_reset_ms", d.gap_reset_ms, 50.0, 10_000.0)? / 1e3,
            status_interval_s: v.range(
                "daemon.status_interval_s",
                d.status_interval_s,
                0.1,
                3600.0,
            )?,
            log_interval_s: v.range("daemon.log_interval_s", d.log_interval_s, 0.0, 3600.0)?,
            statustext_interval_s: v.range(
                "daemon.statustext_interval_s",
                d.statustext_interval_s,
                0.0,
                3600.0,
            )?,
            tms_enabled: s.tms,
            adc_enabled: s.adc,
            max_age_base_s: v.range("sources.max_age_base_ms", s.max_age_base_ms, 1.0, 190.0)?
                / 1e3,
            max_age_gimbal_s: v.range(
                "sources.max_age_gimbal_ms",
                s.max_age_gimbal_ms,
                1.0,
                190.0,
            )? / 1e3,
            max_age_attitude_s: v.range(
                "sources.max_age_attitude_ms",
                s.max_age_attitude_ms,
                1.0,
                190.0,
            )? / 1e3,
            mavlink: MavlinkConfig {
                address: m.address.clone(),
                link,
                target_system: m.target_system,
                target_component: (m.target_component != 0).then_some(m.target_component),
                peer,
                system_id: m.system_id,
                component_id: m.component_id,
                message,
                velocity: m.velocity,
                attitude_rate_hz: v.range(
                    "mavlink.attitude_rate_hz",
                    m.attitude_rate_hz,
                    0.0,
                    500.0,
                )?,
                signing,
            },
            tms,
            adc: AdcConfig {
                device: PathBuf::from(&a.device),
                address: a.address,
                full_scale_v: a.full_scale_v,
                rate_sps: a.rate_sps,
                scan: crate::sensors::adc::AdcScan { axes },
                base_address,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::expand_credentials;
    use crate::config::Config;
    use std::path::Path;

    fn err(text: &str) -> String {
        Config::parse(text, Path::new("d.toml"))
            .unwrap_err()
            .to_string()
    }

    const POT: &str =
        "offset_rad = -2.6\nrad_per_count = 2e-4\nmin_counts = 0.0\nmax_counts = 26400.0\n";

    #[test]
    fn base_angles_on_the_adc_spare_channels_or_a_second_device() {
        let spare = format!("[adc.alpha_o]\nchannel = 2\n{POT}[adc.beta_o]\nchannel = 3\n{POT}");
        let c = Config::parse(&spare, Path::new("d.toml")).unwrap();
        let axes: Vec<(u8, &str)> = c
            .daemon
            .adc
            .scan
            .axes
            .iter()
            .map(|(ch, a)| (*ch, a.axis))
            .collect();
        assert_eq!(
            axes,
            [
                (0, "gimbal_a"),
                (1, "gimbal_b"),
                (2, "alpha_o"),
                (3, "beta_o")
            ]
        );
        assert_eq!(c.daemon.adc.base_address, None);
        // On the same device a channel is used once...
        let clash = format!("[adc.alpha_o]\nchannel = 1\n{POT}[adc.beta_o]\nchannel = 3\n{POT}");
        assert!(
            err(&clash).contains("key `adc.alpha_o.channel`: channel 1 is used twice"),
            "{}",
            err(&clash)
        );
        // ...on a second ADS1115 the same channels are free.
        let second = format!(
            "[adc]\nbase_address = 73\n{}",
            clash.replace("channel = 3", "channel = 0")
        );
        let c = Config::parse(&second, Path::new("d.toml")).unwrap();
        assert_eq!(c.daemon.adc.base_address, Some(73));
        assert!(err(&format!("[adc.alpha_o]\nchannel = 2\n{POT}")).contains("key `adc.beta_o`"));
        assert!(err("[adc]\nbase_address = 73\n").contains("key `adc.base_address`: is set but"));
        assert!(err("[adc]\nbase_address = 200\n").contains("key `adc.base_address`"));
    }

    #[test]
    fn shipped_daemon_sections_equal_the_defaults() {
        let cfg =
            Config::parse(include_str!("../../config.toml"), Path::new("config.toml")).unwrap();
        assert_eq!(cfg.daemon, Config::default().daemon);
    }

    #[test]
    fn the_velocity_goes_only_with_odometry() {
        let e = err("[mavlink]\nvelocity = true\n");
        assert!(
            e.contains("key `mavlink.velocity`") && e.contains("odometry"),
            "{e}"
        );
        let c = Config::parse(
            "[mavlink]\nmessage = \"odometry\"\nvelocity = true\n",
            Path::new("v.toml"),
        )
        .unwrap();
        assert!(c.daemon.mavlink.velocity);
        assert!(!Config::default().daemon.mavlink.velocity);
    }

    #[test]
    fn bad_values_name_the_key() {
        assert!(err("[mavlink]\naddress = \"bogus\"\n").contains("key `mavlink.address`"));
        assert!(err("[daemon]\noutput_rate_hz = 80.0\n").contains("key `daemon.output_rate_hz`"));
        assert!(err("[tms]\ntransport = \"can\"\n").contains("key `tms.transport`"));
        assert!(err("[tms.alpha_o]\noffset_rad = 0.0\nrad_per_count = 0.0\nmin_counts = 0.0\nmax_counts = 1.0\n")
            .contains("key `tms.alpha_o.rad_per_count`"));
        assert!(err("[adc]\nrate_sps = 100\n").contains("key `adc.rate_sps`"));
        assert!(err("[adc.gimbal_b]\nchannel = 0\noffset_rad = 0.0\nrad_per_count = 1.0\nmin_counts = 0.0\nmax_counts = 1.0\n")
            .contains("key `adc.gimbal_b.channel`"));
        assert!(err("[mavlink]\nsigning_key_file = \"/nonexistent/key\"\n")
            .contains("key `mavlink.signing_key_file`"));
        assert!(err("[sources]\nmax_age_gimbal_ms = 500.0\n")
            .contains("key `sources.max_age_gimbal_ms`"));
        assert!(err("[daemon]\nrate = 3\n").contains("rate"));
    }

    /// Every number of `[daemon]`, `[sources]`, `[mavlink]`, `[tms]`, `[adc]` has bounds:
    /// each value here is out of them, and the error is one line naming its key.
    #[test]
    fn every_number_out_of_bounds_is_refused_naming_its_key() {
        let axis = |k: &str, v: &str| {
            let mut a = [
                ("offset_rad", "0.0"),
                ("rad_per_count", "0.0001"),
                ("min_counts", "-100.0"),
                ("max_counts", "100.0"),
            ]
            .map(|(a, b)| (a.to_string(), b.to_string()));
            for e in a.iter_mut() {
                if e.0 == k {
                    e.1 = v.to_string();
                }
            }
            a.iter()
                .map(|(k, v)| format!("{k} = {v}\n"))
                .collect::<String>()
        };
        // One case per line: `[section] key = value`, then `→ key` when the error names
        // another key than `section.key`; `\n` separates two lines of one case.
        const CASES: &str = r#"
[daemon] output_rate_hz = 0.5
[daemon] max_latency_ms = 1e9
[daemon] gap_reset_ms = 1.0
[daemon] status_interval_s = 0.0
[daemon] log_interval_s = -1.0
[daemon] statustext_interval_s = 3601.0
[sources] max_age_base_ms = 0.0
[sources] max_age_attitude_ms = inf
[mavlink] address = "udpin:0.0.0.0:99999"
[mavlink] address = "udpout:127.0.0.1:0"
[mavlink] address = "tcpout:127.0.0.1:70000"
[mavlink] address = "serial:/dev/ttyS1:0"
[mavlink] address = "udpin:nohost:14540"
[mavlink] system_id = 0
[mavlink] component_id = 0
[mavlink] target_system = 0
[mavlink] attitude_rate_hz = 1e6
[mavlink] peer = "127.0.0.1:0"
[mavlink] address = "udpout:127.0.0.1:9"\npeer = "127.0.0.1:9" → mavlink.peer
[tms] udp_listen = "0.0.0.0:99999"
[tms] serial_baud = 0
[tms] serial_baud = 100000000
[tms] length_range_m = [0.2, 1e9]
[tms] length_range_m = [0.0, 10.0]
[tms] counts_per_m = 1e-9
[tms] counts_per_m = 1e12
[tms] length_zero_counts = 1e15
[tms] tension_coeffs = [0.0, 1e300, 0.0] → tms.tension_coeffs[1]
[tms] tension_raw_range = [0.0, 1e300] → tms.tension_raw_range[1]
[adc] address = 200
[adc] address = 2
[adc] full_scale_v = 5.0
[adc] rate_sps = 0
"#;
        let axes: &[(&str, &str, &str)] = &[
            ("tms.alpha_o", "offset_rad", "1e9"),
            ("tms.beta_o", "rad_per_count", "5.0"),
            ("tms.beta_o", "max_counts", "1e15"),
            // 200 counts × 0.1 rad: a 20 rad calibrated span is no angle sensor.
            ("tms.alpha_o", "rad_per_count", "0.1"),
            ("adc.gimbal_a", "min_counts", "-1e15"),
        ];
        let cases = CASES
            .lines()
            .filter(|l| !l.is_empty())
            .map(|l| {
                let (section, rest) = l[1..].split_once("] ").unwrap();
                let (line, key) = match rest.split_once(" → ") {
                    Some((line, key)) => (line, key.to_string()),
                    None => (
                        rest,
                        format!("{section}.{}", rest.split(" =").next().unwrap()),
                    ),
                };
                (format!("[{section}]\n{}\n", line.replace("\\n", "\n")), key)
            })
            .chain(axes.iter().map(|(section, k, x)| {
                let channel = if section.starts_with("adc") {
                    "channel = 0\n"
                } else {
                    ""
                };
                (
                    format!("[{section}]\n{channel}{}", axis(k, x)),
                    format!("{section}.{k}"),
                )
            }));
        let mut checked = 0;
        for (text, key) in cases {
            checked += 1;
            let e = err(&text);
            assert!(
                e.starts_with("d.toml: key `") && e.contains(&format!("`{key}`")),
                "{text}→ {e}"
            );
            assert_eq!(e.lines().count(), 1, "{e}");
        }
        assert_eq!(checked, 38);
        // The bounds keep the shipped values and the test addresses.
        for ok in [
            "[mavlink]\naddress = \"udpin:127.0.0.1:0\"\npeer = \"127.0.0.1:14580\"\n",
            "[mavlink]\naddress = \"udpout:localhost:14540\"\n",
            "[mavlink]\naddress = \"serial:/dev/ttyS1:921600\"\n",
            "[mavlink]\naddress = \"tcpout:127.0.0.1:5760\"\n",
            "[adc]\naddress = 0x77\n",
            "[tms]\nserial_baud = 921600\nlength_range_m = [0.05, 1000.0]\n",
        ] {
            assert!(Config::parse(ok, Path::new("d.toml")).is_ok(), "{ok}");
        }
    }

    #[test]
    fn signing_key_is_read_from_its_file() {
        let dir = std::env::temp_dir().join(format!("tetherloc-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let key = dir.join("key");
        std::fs::write(
            &key,
            "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n",
        )
        .unwrap();
        let text = format!(
            "[mavlink]\nsigning_key_file = {:?}\nsigning_link_id = 3\n",
            key.display().to_string()
        );
        let cfg = Config::parse(&text, Path::new("d.toml")).unwrap();
        let (k, link) = cfg.daemon.mavlink.signing.unwrap();
        assert_eq!((k[0], k[1], k[31], link), (0x00, 0x11, 0xff, 3));
        std::fs::write(&key, "abc").unwrap();
        assert!(Config::parse(&text, Path::new("d.toml"))
            .unwrap_err()
            .to_string()
            .contains("64 hexadecimal"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_credentials_directory_is_substituted_or_its_absence_named() {
        let p = "${CREDENTIALS_DIRECTORY}/mavlink-signing-key";
        assert_eq!(
            expand_credentials(p, Some("/run/credentials/tetherloc.service")).unwrap(),
            "/run/credentials/tetherloc.service/mavlink-signing-key"
        );
        assert_eq!(expand_credentials("/etc/k", None).unwrap(), "/etc/k");
        for missing in [None, Some("")] {
            let e = expand_credentials(p, missing).unwrap_err();
            assert!(
                e.contains("$CREDENTIALS_DIRECTORY is not set") && e.contains("LoadCredential="),
                "{e}"
            );
        }
    }
}
