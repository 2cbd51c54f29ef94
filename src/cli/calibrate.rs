//! `tetherloc calibrate`: the raw counts of every device live, and a guided two- or
//! three-point calibration of each angle sensor, the length encoder and (with
//! `--tension`) the load cell. The operator holds a sensor at a known value and types it;
//! the scans around that moment are averaged into a point; the points are fitted by
//! [`crate::sensors::fit`] and written as a configuration fragment
//! ([`crate::config::fragment`]) that is checked with the ordinary loader before it is
//! written.
//!
//! The session reads its answers from any `BufRead` (a thread reads one line whenever
//! one is asked for, so the raw counts keep updating while the operator positions the
//! sensor) and writes to any `Write`: the tests drive it with a scripted operator on the
//! simulated devices.

use crate::cli::devices::{tick, Devices, RawScan};
use crate::config::fragment::{self, AxisSection, Fragment};
use crate::config::Config;
use crate::sensors::fit::{self, Point};
use anyhow::{bail, Context, Result};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// `tetherloc calibrate` options.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// Read a simulated rig instead of the hardware: its sensors' true calibration differs
    /// from the configured one, and it holds each sensor at the value you type.
    #[arg(long)]
    pub sim: bool,
    /// Only print the raw counts of every device, live (no calibration).
    #[arg(long)]
    pub raw: bool,
    /// With --raw: stop after N lines.
    #[arg(long, value_name = "N", requires = "raw")]
    pub count: Option<u64>,
    /// With --raw: stop after S seconds.
    #[arg(long, value_name = "S", requires = "raw")]
    pub duration: Option<f64>,
    /// Live lines per second.
    #[arg(long, default_value_t = 5.0, value_name = "HZ")]
    pub rate_hz: f64,
    /// Scans averaged into each point.
    #[arg(long, default_value_t = 16, value_name = "N")]
    pub samples: usize,
    /// Calibrate only these sensors (comma-separated: gimbal_a, gimbal_b, alpha_o,
    /// beta_o, length, tension); default: every sensor the configuration reads.
    #[arg(long, value_delimiter = ',', value_name = "LIST")]
    pub only: Vec<String>,
    /// Also calibrate the load cell (known weights; a quadratic through three).
    #[arg(long)]
    pub tension: bool,
    /// Widen each calibrated raw range by this fraction of its span on each side.
    #[arg(long, default_value_t = 0.05, value_name = "F")]
    pub range_margin: f64,
    /// Write the fragment to FILE (default: standard output, after the session).
    #[arg(short = 'o', long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Merge the fragment into this configuration file (comments kept; the old file is
    /// kept as CONFIG.bak).
    #[arg(long, value_name = "CONFIG")]
    pub write: Option<PathBuf>,
}

/// Where a sensor's raw value is in a scan.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Src {
    /// Index in the ADC scan.
    Adc(usize),
    /// The TMS line's base azimuth field.
    TmsAlpha,
    /// Its base elevation field.
    TmsBeta,
    /// Its length field.
    Length,
    /// Its load-cell field.
    Tension,
}

/// One sensor to calibrate.
#[derive(Debug, Clone)]
struct Sensor {
    /// `gimbal_a`, …, `length`, `tension`.
    name: &'static str,
    /// Where it is read.
    src: Src,
    /// `[adc.*]` / `[tms.*]` section of an angle axis.
    section: Option<String>,
    /// ADC channel.
    channel: Option<u8>,
}

impl Sensor {
    /// Unit typed by the operator, its name, and the factor to SI.
    fn unit(&self) -> (&'static str, f64) {
        match self.src {
            Src::Length => ("m", 1.0),
            Src::Tension => ("N", 1.0),
            _ => ("degrees", std::f64::consts::PI / 180.0),
        }
    }

    /// What to do with the sensor for one point.
    fn instruction(&self) -> &'static str {
        match self.src {
            Src::Length => "pay the tether out to a known free length",
            Src::Tension => "hang a known weight (its force in N) on the tether",
            _ => "hold it at a known angle",
        }
    }

    fn raw(&self, s: &RawScan) -> Option<f64> {
        let f = s.tms.as_ref();
        match self.src {
            Src::Adc(i) => s
                .adc
                .as_ref()
                .and_then(|r| r.as_ref().ok())
                .and_then(|c| c.get(i))
                .map(|&c| f64::from(c)),
            Src::TmsAlpha => f.and_then(|f| f.base_angles_raw).map(|a| f64::from(a.0)),
            Src::TmsBeta => f.and_then(|f| f.base_angles_raw).map(|a| f64::from(a.1)),
            Src::Length => f.map(|f| f.length_counts as f64),
            Src::Tension => f.map(|f| f64::from(f.tension_raw)),
        }
    }
}

/// The sensors the configuration reads, in calibration order.
fn sensors(cfg: &Config, dev: &Devices, tension: bool, only: &[String]) -> Result<Vec<Sensor>> {
    let mut out = Vec::new();
    let mut base_on_adc = false;
    if let Some(adc) = dev.adc() {
        for (i, (ch, cal)) in adc.scan.axes.iter().enumerate() {
            base_on_adc |= cal.axis == "alpha_o";
            out.push(Sensor {
                name: cal.axis,
                src: Src::Adc(i),
                section: Some(format!("adc.{}", cal.axis)),
                channel: Some(*ch),
            });
        }
    }
    if dev.has_tms() {
        if !base_on_adc {
            for (name, src) in [("alpha_o", Src::TmsAlpha), ("beta_o", Src::TmsBeta)] {
                out.push(Sensor {
                    name,
                    src,
                    section: Some(format!("tms.{name}")),
                    channel: None,
                });
            }
        }
        out.push(Sensor {
            name: "length",
            src: Src::Length,
            section: None,
            channel: None,
        });
        if tension {
            out.push(Sensor {
                name: "tension",
                src: Src::Tension,
                section: None,
                channel: None,
            });
        }
    }
    if out.is_empty() {
        bail!(
            "no device to read: set [sources] adc = true and/or tms = true in {} (or use --sim)",
            cfg.source
                .as_deref()
                .map_or("the configuration".into(), |p| p.display().to_string())
        );
    }
    for o in only {
        if !out.iter().any(|s| s.name == o) {
            let names: Vec<&str> = out.iter().map(|s| s.name).collect();
            bail!(
                "--only {o}: not a sensor this configuration reads ({})",
                names.join(", ")
            );
        }
    }
    if !only.is_empty() {
        out.retain(|s| only.iter().any(|o| o == s.name));
    }
    Ok(out)
}

/// The raw counts of one scan as one line.
pub fn raw_line(dev: &Devices, s: &RawScan) -> String {
    let mut line = String::new();
    if let (Some(adc), Some(r)) = (dev.adc(), &s.adc) {
        match r {
            Ok(c) => {
                for ((ch, cal), v) in adc.scan.axes.iter().zip(c) {
                    line.push_str(&format!("{}(AIN{ch})={v} ", cal.axis));
                }
            }
            Err(e) => line.push_str(&format!("adc error: {e} ")),
        }
    }
    if dev.has_tms() {
        match &s.tms {
            Some(f) => {
                line.push_str(&format!(
                    "tms seq={} length={} tension={}",
                    f.seq, f.length_counts, f.tension_raw
                ));
                match f.base_angles_raw {
                    Some((a, b)) => line.push_str(&format!(" alpha={a} beta={b}")),
                    None => line.push_str(" (no angles)"),
                }
            }
            None => line.push_str("tms: no line"),
        }
        for k in &s.tms_refused {
            line.push_str(&format!(" [refused: {k}]"));
        }
        if let Some(e) = &s.tms_io {
            line.push_str(&format!(" [tms error: {e}]"));
        }
    }
    line.trim_end().to_string()
}

/// The operator's answers: a thread reads one line from any `BufRead` each time one is
/// asked for, so the session can keep printing while it waits.
pub struct Operator {
    /// Asks the thread for a line.
    ask: mpsc::Sender<()>,
    /// Its answers: a line, `None` at the end of the input, or the read error.
    answers: mpsc::Receiver<std::io::Result<Option<String>>>,
    /// Whether a line was asked for and not yet received.
    asked: bool,
}

impl Operator {
    /// An operator reading `input`.
    pub fn spawn<R: BufRead + Send + 'static>(mut input: R) -> Self {
        let (ask, asked) = mpsc::channel::<()>();
        let (tx, answers) = mpsc::channel();
        std::thread::spawn(move || {
            while asked.recv().is_ok() {
                let mut s = String::new();
                let r = match input.read_line(&mut s) {
                    Ok(0) => Ok(None),
                    Ok(_) => Ok(Some(s)),
                    Err(e) => Err(e),
                };
                if tx.send(r).is_err() {
                    return;
                }
            }
        });
        Self {
            ask,
            answers,
            asked: false,
        }
    }

    /// The next line if it comes within `wait` (`Some(None)`: the input ended; `None`:
    /// nothing yet).
    fn next(&mut self, wait: Duration) -> Option<Option<String>> {
        if !self.asked {
            if self.ask.send(()).is_err() {
                return Some(None);
            }
            self.asked = true;
        }
        match self.answers.recv_timeout(wait) {
            Ok(r) => {
                self.asked = false;
                Some(r.ok().flatten())
            }
            Err(mpsc::RecvTimeoutError::Timeout) => None,
            Err(mpsc::RecvTimeoutError::Disconnected) => Some(None),
        }
    }
}

/// The session's settings.
#[derive(Debug, Clone)]
pub struct Options {
    /// Live lines per second while waiting for an answer.
    pub rate_hz: f64,
    /// Scans averaged into a point.
    pub samples: usize,
    /// Range margin (fraction of the span).
    pub range_margin: f64,
    /// Also the load cell.
    pub tension: bool,
    /// Only these sensors (empty: all).
    pub only: Vec<String>,
    /// Redraw the live line in place (a terminal) instead of one line per tick.
    pub overwrite: bool,
}

/// What a session produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The calibrated sensors.
    pub fragment: Fragment,
    /// Sensors left uncalibrated (skipped, or the input ended).
    pub skipped: Vec<&'static str>,
}

/// One answer of the operator.
enum Answer {
    /// A value (SI).
    Value(f64),
    /// An empty line.
    Done,
    /// `skip`.
    Skip,
    /// The input ended.
    End,
}

/// Waits for the operator's answer, printing the live raw line at the rate and
/// widening `seen` with the sensor's raw values meanwhile.
fn answer<W: Write>(
    dev: &mut Devices,
    op: &mut Operator,
    sensor: &Sensor,
    opts: &Options,
    seen: &mut Option<(f64, f64)>,
    out: &mut W,
) -> Result<Answer> {
    let period = Duration::from_secs_f64(1.0 / opts.rate_hz);
    loop {
        let line = match op.next(period) {
            None => {
                let s = dev.scan();
                if let Some(r) = sensor.raw(&s) {
                    widen(seen, r);
                }
                if opts.overwrite {
                    // Carriage return and erase line: one live line, redrawn.
                    write!(out, "\r\x1b[2K  live: {}", raw_line(dev, &s))?;
                } else {
                    writeln!(out, "  live: {}", raw_line(dev, &s))?;
                }
                out.flush()?;
                continue;
            }
            Some(None) => return Ok(Answer::End),
            Some(Some(l)) => l,
        };
        let t = line.trim();
        if t.is_empty() {
            return Ok(Answer::Done);
        }
        if t.eq_ignore_ascii_case("skip") {
            return Ok(Answer::Skip);
        }
        let (unit, to_si) = sensor.unit();
        // The unit asked for may follow the number: `30°`, `30 deg`, `2 m`, `5 N`.
        let units: &[&str] = match sensor.src {
            Src::Length => &["m"],
            Src::Tension => &["N"],
            _ => &["°", "deg"],
        };
        let t = units
            .iter()
            .fold(t, |t, u| t.strip_suffix(u).unwrap_or(t))
            .trim_end();
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() => return Ok(Answer::Value(v * to_si)),
            _ => {
                writeln!(
                    out,
                    "  not a number: {t:?}; type the value in {unit} (an empty line to finish, `skip` to leave {} as it is)",
                    sensor.name
                )?;
            }
        }
    }
}

/// A typed value as it was typed (no `29.999999999999996`).
fn short(x: f64) -> String {
    let s = format!("{x:.6}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// Widens the range seen to take in `r`.
fn widen(seen: &mut Option<(f64, f64)>, r: f64) {
    *seen = Some(match *seen {
        Some((lo, hi)) => (lo.min(r), hi.max(r)),
        None => (r, r),
    });
}

/// Averages `samples` raw readings of the sensor (within 3 s): mean and std-dev.
fn capture(dev: &mut Devices, sensor: &Sensor, samples: usize) -> Option<(f64, f64, usize)> {
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut v = Vec::with_capacity(samples);
    while v.len() < samples && Instant::now() < deadline {
        match sensor.raw(&dev.scan()) {
            Some(r) => v.push(r),
            None => std::thread::sleep(Duration::from_millis(2)),
        }
    }
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    Some((mean, sd, v.len()))
}

/// The smallest and largest raw value seen of a sensor.
type RawRange = (f64, f64);

/// The points of one sensor, asked for one by one: `None` when it is skipped (or the
/// input ended before two), with the raw range seen meanwhile.
fn points_of<W: Write>(
    dev: &mut Devices,
    op: &mut Operator,
    sensor: &Sensor,
    opts: &Options,
    ended: &mut bool,
    out: &mut W,
) -> Result<(Option<Vec<Point>>, Option<RawRange>)> {
    let (unit, to_si) = sensor.unit();
    let max_points = 3;
    let mut points: Vec<Point> = Vec::new();
    let mut seen = None;
    let result = loop {
        if points.len() == max_points {
            break Some(points.clone());
        }
        writeln!(
            out,
            "{} point {}: {}, type it in {unit}{}:",
            sensor.name,
            points.len() + 1,
            sensor.instruction(),
            if points.len() >= 2 {
                " (or an empty line to finish with two)"
            } else {
                ""
            }
        )?;
        out.flush()?;
        match answer(dev, op, sensor, opts, &mut seen, out)? {
            Answer::End => {
                *ended = true;
                break (points.len() >= 2).then(|| points.clone());
            }
            Answer::Skip => break None,
            Answer::Done if points.len() >= 2 => break Some(points.clone()),
            Answer::Done => {
                writeln!(out, "  {} point(s) so far: two are needed", points.len())?;
            }
            Answer::Value(v) => {
                if let Some(rig) = &dev.rig {
                    rig.hold(sensor.name, v);
                }
                match capture(dev, sensor, opts.samples) {
                    Some((raw, sd, n)) => {
                        widen(&mut seen, raw);
                        points.push(Point { raw, value: v });
                        writeln!(
                            out,
                            "  point {}: raw {raw:.1} (std-dev {sd:.1} over {n} scans) at {} {unit}",
                            points.len(),
                            short(v / to_si)
                        )?;
                    }
                    None => {
                        let s = dev.scan();
                        writeln!(
                            out,
                            "  no reading of {} within 3 s ({}): point not taken",
                            sensor.name,
                            raw_line(dev, &s)
                        )?
                    }
                }
            }
        }
    };
    Ok((result, seen))
}

/// Runs the guided calibration of every sensor the devices read.
pub fn session<W: Write>(
    cfg: &Config,
    dev: &mut Devices,
    op: &mut Operator,
    opts: &Options,
    out: &mut W,
) -> Result<Outcome> {
    let list = sensors(cfg, dev, opts.tension, &opts.only)?;
    writeln!(out, "reading {}", dev.describe())?;
    let names: Vec<&str> = list.iter().map(|s| s.name).collect();
    writeln!(
        out,
        "to calibrate: {}. For each point hold the sensor at a known value, type the value and press Enter (the raw counts update meanwhile). Two points at least, a third checks the linearity; an empty line after two finishes, `skip` leaves a sensor as configured.",
        names.join(", ")
    )?;
    let mut frag = Fragment::default();
    let mut skipped = Vec::new();
    let mut ended = false;
    for sensor in &list {
        if ended {
            skipped.push(sensor.name);
            continue;
        }
        writeln!(out, "\n== {} ==", sensor.name)?;
        if sensor.src != Src::Length && sensor.src != Src::Tension {
            writeln!(
                out,
                "Move it through its whole travel first (the calibrated range is what is seen)."
            )?;
        }
        // Until the points fit (or the sensor is skipped): a failed fit starts it again.
        loop {
            let (result, seen) = points_of(dev, op, sensor, opts, &mut ended, out)?;
            let Some(points) = result else {
                writeln!(out, "  {}: left as configured", sensor.name)?;
                skipped.push(sensor.name);
                break;
            };
            match fit_sensor(sensor, &points, seen, opts.range_margin, &mut frag) {
                Ok(summary) => {
                    writeln!(out, "  {}: {summary}", sensor.name)?;
                    break;
                }
                Err(e) if ended => {
                    writeln!(out, "  {}: {e}; not calibrated", sensor.name)?;
                    skipped.push(sensor.name);
                    break;
                }
                Err(e) => writeln!(
                    out,
                    "  {}: {e}; once more from point 1 (`skip` leaves it as configured)",
                    sensor.name
                )?,
            }
        }
    }
    if ended && !skipped.is_empty() {
        writeln!(
            out,
            "\nthe input ended: not calibrated: {}",
            skipped.join(", ")
        )?;
    }
    Ok(Outcome {
        fragment: frag,
        skipped,
    })
}

/// Fits one sensor's points into the fragment: a one-line summary, or the fit's error.
fn fit_sensor(
    sensor: &Sensor,
    points: &[Point],
    seen: Option<(f64, f64)>,
    margin: f64,
    frag: &mut Fragment,
) -> Result<String, fit::FitError> {
    let worst = |r: &[f64]| r.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    match sensor.src {
        Src::Length => {
            let l = fit::length_encoder(points)?;
            let s = format!(
                "{:.3} counts/m, zero at {:.1} counts, largest residual {:.1} mm",
                l.counts_per_m,
                l.length_zero_counts,
                worst(&l.residuals_m) * 1e3
            );
            frag.length = Some(l);
            Ok(s)
        }
        Src::Tension => {
            let t = fit::load_cell(points)?;
            let s = format!(
                "N = {:e} + {:e}·raw + {:e}·raw², largest residual {:.3} N",
                t.coeffs[0],
                t.coeffs[1],
                t.coeffs[2],
                worst(&t.residuals_n)
            );
            frag.tension = Some(t);
            Ok(s)
        }
        _ => {
            let a = fit::angle_axis(sensor.name, points, seen, margin)?;
            let s = format!(
                "{:e} rad/count, {:.4} rad at 0 counts, range [{:.0}, {:.0}] counts, largest residual {:.3}°",
                a.cal.rad_per_count,
                a.cal.offset_rad,
                a.cal.min_counts,
                a.cal.max_counts,
                worst(&a.residuals_rad).to_degrees()
            );
            frag.axes.push(AxisSection {
                section: sensor.section.clone().unwrap_or_default(),
                channel: sensor.channel,
                fit: a,
            });
            Ok(s)
        }
    }
}

/// The configuration text the fragment is checked against (and `--write` merges into):
/// the file's, or empty for the built-in defaults.
fn base_text(path: Option<&Path>) -> Result<String> {
    match path {
        Some(p) if p.exists() => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))
        }
        _ => Ok(String::new()),
    }
}

/// The fragment merged into `base` and validated by the loader: the merged text.
pub fn validate(base: &str, frag: &Fragment, name: &Path) -> Result<String> {
    let merged = fragment::merge(base, &frag.to_toml())?;
    Config::parse(&merged, name)?;
    Ok(merged)
}

/// Writes `text` to `path` through a temporary file in the same directory.
fn write_atomic(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp-calibrate");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming onto {}", path.display()))
}

/// `tetherloc calibrate`.
pub fn run<W: Write>(args: &CalibrateArgs, cfg: &Config, out: &mut W) -> Result<()> {
    if !(args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 100.0) {
        bail!("--rate-hz must be in (0, 100], got {}", args.rate_hz);
    }
    if args.duration.is_some_and(|d| !(d.is_finite() && d >= 0.0)) {
        bail!("--duration must be a non-negative number of seconds");
    }
    if args.samples == 0 {
        bail!("--samples must be at least 1");
    }
    if !(0.0..=1.0).contains(&args.range_margin) {
        bail!(
            "--range-margin must be in [0, 1], got {}",
            args.range_margin
        );
    }
    let mut dev = Devices::open(cfg, args.sim).context("opening the devices")?;
    if args.raw {
        return raw(args, &mut dev, out);
    }
    let opts = Options {
        rate_hz: args.rate_hz,
        samples: args.samples,
        range_margin: args.range_margin,
        tension: args.tension,
        only: args.only.clone(),
        overwrite: std::io::IsTerminal::is_terminal(&std::io::stdout()),
    };
    let mut op = Operator::spawn(std::io::BufReader::new(std::io::stdin()));
    let outcome = session(cfg, &mut dev, &mut op, &opts, out)?;
    finish(args, cfg, &outcome, out)
}

/// Checks and writes the session's fragment (`-o`, standard output, `--write`).
pub fn finish<W: Write>(
    args: &CalibrateArgs,
    cfg: &Config,
    outcome: &Outcome,
    out: &mut W,
) -> Result<()> {
    let frag = &outcome.fragment;
    if frag.is_empty() {
        bail!("nothing was calibrated");
    }
    let text = frag.to_toml();
    // Written first, whatever the check says: the points are not lost.
    match &args.output {
        Some(p) => {
            std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
            writeln!(out, "\nwrote {}", p.display())?;
        }
        None => write!(out, "\n# --- configuration fragment ---\n{text}")?,
    }
    let target = args.write.as_deref().or(cfg.source.as_deref());
    let base = base_text(target)?;
    let name = target.unwrap_or(Path::new("<defaults>"));
    let merged = validate(&base, frag, name).with_context(|| {
        format!(
            "the calibration does not validate against {}",
            name.display()
        )
    })?;
    writeln!(
        out,
        "checked: the fragment validates with {}",
        name.display()
    )?;
    if let Some(p) = &args.write {
        if p.exists() {
            let bak = PathBuf::from(format!("{}.bak", p.display()));
            std::fs::copy(p, &bak).with_context(|| format!("backing up to {}", bak.display()))?;
            writeln!(out, "kept the old file as {}", bak.display())?;
        }
        write_atomic(p, &merged)?;
        writeln!(out, "merged into {}", p.display())?;
    }
    if !outcome.skipped.is_empty() {
        bail!("not calibrated: {}", outcome.skipped.join(", "));
    }
    Ok(())
}

/// `--raw`: the raw counts at the rate until `--count` lines or `--duration`.
fn raw<W: Write>(args: &CalibrateArgs, dev: &mut Devices, out: &mut W) -> Result<()> {
    writeln!(out, "reading {}", dev.describe())?;
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let start = Instant::now();
    let mut next = start;
    let mut n = 0u64;
    loop {
        if args.count.is_some_and(|c| n >= c)
            || args
                .duration
                .is_some_and(|d| start.elapsed().as_secs_f64() >= d)
        {
            return Ok(());
        }
        tick(&mut next, period);
        let s = dev.scan();
        writeln!(
            out,
            "t={:.2}s {}",
            start.elapsed().as_secs_f64(),
            raw_line(dev, &s)
        )?;
        out.flush()?;
        n += 1;
    }
}
