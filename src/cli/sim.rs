//! `tetherloc sim`: one flight to a log v1 file, or the paper's campaign to a directory
//! (the speed benchmark is `tetherloc bench sim`). The only part of the simulator with I/O and a clock;
//! progress bars go to stderr.

use crate::flightlog::{LogRow, LogWriter};
use crate::sim::{simulate, FlightSpec, Shape, SimConfig};
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The flight options shared by `tetherloc sim` and `tetherloc run --sim`.
#[derive(Debug, Clone, clap::Args)]
pub struct FlightArgs {
    /// Trajectory shape.
    #[arg(long, default_value = "circle", value_parser = shape_parser())]
    pub shape: Shape,
    /// Characteristic size (m): radius (circle, sine), side (triangle), half-width
    /// (eight), disc radius (waypoints).
    #[arg(long, default_value_t = 1.5)]
    pub size: f64,
    /// Flight height (m).
    #[arg(long, default_value_t = 2.0)]
    pub height: f64,
    /// Shape centre in the base frame (m): X Y.
    #[arg(long, num_args = 2, value_names = ["X", "Y"], allow_hyphen_values = true)]
    pub center: Option<Vec<f64>>,
    /// Speed along the shape (m/s).
    #[arg(long, default_value_t = 0.2)]
    pub speed: f64,
    /// Laps of the shape.
    #[arg(long, default_value_t = 2.0)]
    pub laps: f64,
    /// Gravity (m/s²): Earth 9.81, Mars 3.71, Moon 1.62.
    #[arg(long, default_value_t = 9.81)]
    pub gravity: f64,
    /// Seed of the flight (or of the campaign).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fly the shape clockwise (seen from above) instead of counter-clockwise.
    #[arg(long)]
    pub clockwise: bool,
}

impl Default for FlightArgs {
    fn default() -> Self {
        let f = FlightSpec::default();
        Self {
            shape: f.shape,
            size: f.size_m,
            height: f.height_m,
            center: None,
            speed: f.speed_mps,
            laps: f.laps,
            gravity: f.gravity_mps2,
            seed: f.seed,
            clockwise: f.clockwise,
        }
    }
}

impl FlightArgs {
    /// The flight to simulate, checked.
    pub fn spec(&self) -> Result<FlightSpec> {
        let center = match &self.center {
            Some(c) if c.len() == 2 => [c[0], c[1]],
            Some(_) => bail!("--center takes two numbers"),
            None => [0.0, 0.0],
        };
        let spec = FlightSpec {
            shape: self.shape,
            size_m: self.size,
            height_m: self.height,
            center_m: center,
            speed_mps: self.speed,
            laps: self.laps,
            gravity_mps2: self.gravity,
            seed: self.seed,
            clockwise: self.clockwise,
            ..FlightSpec::default()
        };
        check_spec(&spec)?;
        Ok(spec)
    }
}

/// `--shape`: one of the simulator's shape names.
fn shape_parser() -> impl clap::builder::TypedValueParser<Value = Shape> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Shape::ALL.map(|s| s.as_str()))
        .map(|name: String| Shape::from_name(&name).expect("a possible value is a shape name"))
}

/// `tetherloc sim` arguments.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// The flight.
    #[command(flatten)]
    pub flight: FlightArgs,
    /// Output log file (single flight; `-` for standard output).
    #[arg(short = 'o', long, required_unless_present = "campaign")]
    pub output: Option<PathBuf>,
    /// Write the paper's campaign into DIR/train/*.csv and DIR/test/*.csv instead.
    #[arg(long, value_name = "DIR", conflicts_with = "output")]
    pub campaign: Option<PathBuf>,
    /// Only these parts of the campaign: `train`, `test`, `oor` (out of regime), joined by
    /// commas.
    #[arg(
        long,
        value_name = "PARTS",
        default_value = "train,test,oor",
        requires = "campaign"
    )]
    pub parts: String,
    /// Physics variant(s) of `src/sim/variants.rs` applied to the `[sim]` configuration,
    /// joined by `+` (e.g. `soft-tether`, `shifted`, `heavy-tether+high-friction`).
    #[arg(long, value_name = "NAME", default_value = "default")]
    pub physics: String,
    /// Also write the flight as a motion-capture system would record it (a simulated
    /// mocap CSV for `tetherloc merge-gt`): the drone's pose in the mocap frame below.
    #[arg(long, value_name = "FILE", conflicts_with = "campaign")]
    pub mocap: Option<PathBuf>,
    /// The mocap clock runs this far ahead of the flight's (s).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "S",
        allow_hyphen_values = true
    )]
    pub mocap_clock_offset: f64,
    /// The base frame's origin in the mocap frame (m).
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], allow_hyphen_values = true,
          default_values_t = [0.0, 0.0, 0.0])]
    pub mocap_base_origin: Vec<f64>,
    /// The base frame's x axis, counter-clockwise from the mocap x axis (°).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub mocap_base_yaw_deg: f64,
    /// The tether attachment point in the tracked body's frame (m).
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], allow_hyphen_values = true,
          default_values_t = [0.0, 0.0, 0.0])]
    pub mocap_attach: Vec<f64>,
}

/// The simulated mocap recording of `rows`: each row with a truth and an attitude, the
/// body placed so that its attachment point is the truth.
fn mocap_of(rows: &[LogRow], args: &SimArgs) -> Vec<crate::sensors::mocap::MocapSample> {
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    let v3 = |v: &[f64]| Vector3::new(v[0], v[1], v[2]);
    let frame = crate::sensors::mocap::MocapFrame {
        base_origin_m: v3(&args.mocap_base_origin),
        base_yaw_rad: args.mocap_base_yaw_deg.to_radians(),
        attach_body_m: v3(&args.mocap_attach),
    };
    rows.iter()
        .filter_map(|r| {
            let (g, q) = (r.gt_m?, r.q_wxyz?);
            let q_base = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
            let attitude = frame.attitude_in_mocap(&q_base);
            Some(crate::sensors::mocap::MocapSample {
                t_s: r.t_s + args.mocap_clock_offset,
                position_m: frame.body_in_mocap(&Vector3::from(g), &attitude),
                attitude,
            })
        })
        .collect()
}

/// Rejects flights the simulator cannot fly sensibly.
fn check_spec(s: &FlightSpec) -> Result<()> {
    let ok = |x: f64, lo: f64, hi: f64| x.is_finite() && x >= lo && x <= hi;
    if !ok(s.size_m, 0.1, 20.0) {
        bail!("--size must be within [0.1, 20] m, got {}", s.size_m);
    }
    if !ok(s.height_m, 0.8, 20.0) {
        bail!("--height must be within [0.8, 20] m, got {}", s.height_m);
    }
    if !ok(s.speed_mps, 0.01, 3.0) {
        bail!("--speed must be within [0.01, 3] m/s, got {}", s.speed_mps);
    }
    if !ok(s.laps, 0.1, 100.0) {
        bail!("--laps must be within [0.1, 100], got {}", s.laps);
    }
    if !ok(s.gravity_mps2, 0.1, 30.0) {
        bail!(
            "--gravity must be within [0.1, 30] m/s², got {}",
            s.gravity_mps2
        );
    }
    if !s.center_m.iter().all(|c| ok(*c, -50.0, 50.0)) {
        bail!("--center must be within ±50 m");
    }
    Ok(())
}

/// Runs `tetherloc sim`; messages go to `out`, progress bars to stderr.
pub fn run(args: &SimArgs, cfg: &SimConfig, out: &mut dyn Write) -> Result<()> {
    let mut cfg = cfg.clone();
    crate::sim::variants::apply(&args.physics, &mut cfg).context("--physics")?;
    let cfg = &cfg;
    if let Some(dir) = &args.campaign {
        let parts: Vec<&str> = args.parts.split(',').map(str::trim).collect();
        if let Some(p) = parts.iter().find(|p| !["train", "test", "oor"].contains(p)) {
            bail!("--parts: unknown part \"{p}\" (train, test, oor)");
        }
        return campaign(dir, args.flight.seed, &parts, cfg, out);
    }
    let spec = args.flight.spec()?;
    let path = args.output.as_ref().context("-o FLIGHT.csv is required")?;
    let bar = bar(1, "simulating");
    let rows = simulate(&spec, cfg, &mut |f| bar.set_position((f * 1000.0) as u64));
    bar.finish_and_clear();
    let summary = format!(
        "{}: {} samples, {:.1} s of flight",
        path.display(),
        rows.len(),
        rows.last().map_or(0.0, |r| r.t_s)
    );
    if path.as_os_str() == "-" {
        // The log itself goes to standard output; the summary to stderr.
        write_rows(
            LogWriter::with_columns(&mut *out, has_base_attitude(&rows))?,
            &rows,
        )
        .context("writing the log to standard output")?;
        eprintln!("{summary}");
    } else {
        write_log(path, &rows)?;
        writeln!(out, "{summary}")?;
    }
    if let Some(m) = &args.mocap {
        let samples = mocap_of(&rows, args);
        let file = std::fs::File::create(m).with_context(|| format!("creating {}", m.display()))?;
        crate::sensors::mocap::write_mocap(BufWriter::new(file), &samples)
            .with_context(|| format!("writing {}", m.display()))?;
        writeln!(out, "{}: {} mocap poses", m.display(), samples.len())?;
    }
    Ok(())
}

fn bar(flights: u64, msg: &str) -> ProgressBar {
    let bar = ProgressBar::new(1000 * flights);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {percent:>3}% eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(msg.to_string());
    bar
}

/// Writes one log v1 file (creating its directory).
pub fn write_log(path: &Path, rows: &[LogRow]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let w = LogWriter::with_columns(BufWriter::new(file), has_base_attitude(rows))
        .with_context(|| format!("writing {}", path.display()))?;
    write_rows(w, rows).with_context(|| format!("writing {}", path.display()))
}

/// Whether any row carries the base's measured attitude (a moving base, `[sim.base]`):
/// then the log gets its two columns.
pub fn has_base_attitude(rows: &[LogRow]) -> bool {
    rows.iter().any(|r| r.base_attitude.is_some())
}

/// Writes `rows` and flushes.
fn write_rows<W: Write>(mut w: LogWriter<W>, rows: &[LogRow]) -> std::io::Result<()> {
    for r in rows {
        w.write(r)?;
    }
    w.finish().map(|_| ())
}

/// One flight of a campaign: file stem and spec.
#[derive(Debug, Clone, PartialEq)]
pub struct CampaignFlight {
    /// `train/…` or `test/…`, without `.csv`.
    pub name: String,
    /// What to fly.
    pub spec: FlightSpec,
}

/// The paper's campaign for a seed: 25 training flights (circles, triangles,
/// figure-eights and sine-altitude circles of mixed sizes, heights, speeds and centre
/// offsets) and one test flight per Table III configuration. Pure.
pub fn campaign_flights(seed: u64) -> Vec<CampaignFlight> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xCA4F_A160);
    let shapes = [
        Shape::Circle,
        Shape::Triangle,
        Shape::Eight,
        Shape::Circle,
        Shape::Triangle,
        Shape::Sine,
    ];
    let mut v = Vec::new();
    for i in 0..25 {
        let shape = shapes[i % shapes.len()];
        let size: f64 = rng.random_range(1.0..2.8);
        let height = (size + rng.random_range(0.3..1.3)).min(4.0);
        let speed: f64 = rng.random_range(0.15..0.3);
        let off = rng.random_range(0.0..0.5);
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let center = if i % 3 == 2 {
            [off * az.cos(), off * az.sin()]
        } else {
            [0.0, 0.0]
        };
        let spec = FlightSpec {
            shape,
            size_m: (size * 10.0).round() / 10.0,
            height_m: (height * 10.0).round() / 10.0,
            center_m: center,
            speed_mps: (speed * 100.0).round() / 100.0,
            laps: if shape == Shape::Triangle { 2.0 } else { 1.5 },
            gravity_mps2: 9.81,
            sine_amplitude_m: 0.4,
            seed: seed.wrapping_mul(1000).wrapping_add(i as u64 + 1),
            clockwise: false,
        };
        v.push(CampaignFlight {
            name: format!(
                "train/{:02}_{}_{:.1}m_{:.1}h",
                i + 1,
                shape.as_str(),
                spec.size_m,
                spec.height_m
            ),
            spec,
        });
    }
    let tests = [
        (Shape::Circle, 1.5, 2.0, 2.0),
        (Shape::Circle, 2.5, 3.5, 1.5),
        (Shape::Triangle, 1.5, 2.0, 3.0),
        (Shape::Triangle, 2.5, 3.5, 2.0),
        (Shape::Eight, 1.5, 2.0, 1.5),
        (Shape::Sine, 1.5, 2.0, 2.0),
    ];
    for (k, (shape, size, height, laps)) in tests.into_iter().enumerate() {
        let spec = FlightSpec {
            shape,
            size_m: size,
            height_m: height,
            center_m: [0.0, 0.0],
            speed_mps: 0.2,
            laps,
            gravity_mps2: 9.81,
            sine_amplitude_m: 0.4,
            seed: seed.wrapping_mul(1000).wrapping_add(500 + k as u64),
            clockwise: false,
        };
        v.push(CampaignFlight {
            name: format!("test/{}_{:.1}m_{:.1}h", shape.as_str(), size, height),
            spec,
        });
    }
    // Training flights at the edges of the size / height range, flown clockwise (the
    // random ones above are all counter-clockwise): the flights a leave-one-flight-out
    // calibration sees as extrapolation.
    let edges = [
        (Shape::Circle, 2.8, 4.0, 1.5),
        (Shape::Circle, 1.0, 1.3, 1.5),
        (Shape::Triangle, 2.8, 3.6, 2.0),
        (Shape::Eight, 1.0, 1.4, 1.5),
        (Shape::Sine, 2.4, 3.2, 1.5),
        (Shape::Circle, 1.8, 2.6, 1.5),
        (Shape::Triangle, 1.6, 2.2, 2.0),
    ];
    for (k, (shape, size, height, laps)) in edges.into_iter().enumerate() {
        let spec = FlightSpec {
            shape,
            size_m: size,
            height_m: height,
            laps,
            seed: seed.wrapping_mul(1000).wrapping_add(600 + k as u64),
            clockwise: true,
            ..FlightSpec::default()
        };
        v.push(CampaignFlight {
            name: format!(
                "train/{:02}_{}_{:.1}m_{:.1}h_cw",
                26 + k,
                shape.as_str(),
                size,
                height
            ),
            spec,
        });
    }
    // Out of regime: shapes, centres, sizes and heights the training never saw.
    let oor = [
        (Shape::Waypoints, 2.0, 2.5, [0.0, 0.0], 1.0),
        (Shape::Waypoints, 3.5, 4.0, [0.0, 0.0], 1.0),
        (Shape::Circle, 1.0, 2.0, [3.0, 2.0], 1.5),
        (Shape::Triangle, 1.5, 3.0, [-2.0, -2.0], 2.0),
        (Shape::Circle, 2.0, 5.0, [0.0, 0.0], 1.5),
        (Shape::Eight, 3.5, 1.5, [0.0, 0.0], 1.0),
    ];
    for (k, (shape, size, height, center, laps)) in oor.into_iter().enumerate() {
        let spec = FlightSpec {
            shape,
            size_m: size,
            height_m: height,
            center_m: center,
            laps,
            seed: seed.wrapping_mul(1000).wrapping_add(700 + k as u64),
            ..FlightSpec::default()
        };
        let at = if center == [0.0, 0.0] {
            String::new()
        } else {
            format!("_c{},{}", center[0], center[1])
        };
        v.push(CampaignFlight {
            name: format!("oor/{}_{:.1}m_{:.1}h{at}", shape.as_str(), size, height),
            spec,
        });
    }
    v
}

fn campaign(
    dir: &Path,
    seed: u64,
    parts: &[&str],
    cfg: &SimConfig,
    out: &mut dyn Write,
) -> Result<()> {
    let flights: Vec<CampaignFlight> = campaign_flights(seed)
        .into_iter()
        .filter(|f| parts.iter().any(|p| f.name.starts_with(&format!("{p}/"))))
        .collect();
    let bar = bar(flights.len() as u64, "campaign");
    let start = Instant::now();
    let mut total = 0usize;
    for (k, f) in flights.iter().enumerate() {
        bar.set_message(f.name.clone());
        let base = 1000 * k as u64;
        let rows = simulate(&f.spec, cfg, &mut |x| {
            bar.set_position(base + (x * 1000.0) as u64)
        });
        let path = dir.join(format!("{}.csv", f.name));
        write_log(&path, &rows)?;
        total += rows.len();
        bar.println(format!("{}: {} samples", path.display(), rows.len()));
    }
    bar.finish_and_clear();
    writeln!(
        out,
        "campaign: {} flights ({} train, {} test, {} out of regime), {} samples, {:.1} s",
        flights.len(),
        flights
            .iter()
            .filter(|f| f.name.starts_with("train/"))
            .count(),
        flights
            .iter()
            .filter(|f| f.name.starts_with("test/"))
            .count(),
        flights
            .iter()
            .filter(|f| f.name.starts_with("oor/"))
            .count(),
        total,
        start.elapsed().as_secs_f64()
    )?;
    Ok(())
}
