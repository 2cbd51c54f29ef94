//! `tetherloc check`: the calibrated readings and a solved position, live, at a steady
//! rate: the drone gimbal, base angles, length and tension as the daemon calibrates them
//! ([`crate::sensors::adc::AdcScan::calibrate`], [`crate::daemon::sources::calibrate_tms`])
//! and the estimator pipeline's position for a drone held level with its nose at
//! `--yaw-deg` (a bench check: in flight the attitude comes from PX4, `run --dry-run`).
//! A missing device, a refused line or a reading out of range is shown on the line and
//! the next tick reads again.

use crate::cli::devices::{tick, Devices, RawScan};
use crate::config::{fragment, Config};
use crate::daemon::sources::calibrate_tms;
use crate::estimator::assembly::Reading;
use crate::estimator::catenary::{self, TetherMeasurement};
use crate::estimator::frames::Gimbal;
use crate::estimator::pipeline::{DroneSide, Pipeline, Sample};
use crate::sensors::tms::TmsFrame;
use anyhow::{bail, Context, Result};
use nalgebra::{UnitQuaternion, Vector3};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// `tetherloc check` options.
#[derive(Debug, Clone, clap::Args)]
pub struct CheckArgs {
    /// Read the simulated rig (see `calibrate --sim`), held at the paper's Table II pose;
    /// the line then also shows the true position and the error.
    #[arg(long)]
    pub sim: bool,
    /// Lines per second.
    #[arg(long, default_value_t = 5.0, value_name = "HZ")]
    pub rate_hz: f64,
    /// Stop after N lines.
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,
    /// Stop after S seconds.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Heading of the (level) drone's nose, counter-clockwise from the base x axis (deg).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    pub yaw_deg: f64,
    /// A calibration fragment (from `calibrate -o`) laid over the configuration
    /// (repeatable; without it, the configuration as it is).
    #[arg(long = "with", value_name = "FRAGMENT")]
    pub fragments: Vec<PathBuf>,
}

/// The paper's Table II sample, the pose `--sim` holds: `(αo, βo, βd, L)`.
pub const SIM_POSE: (f64, f64, f64, f64) = (1.774, 0.841, 1.117, 4.284);

/// The configuration with `fragments` merged over its file (or the defaults).
pub fn config_with(cfg: &Config, fragments: &[PathBuf]) -> Result<Config> {
    if fragments.is_empty() {
        return Ok(cfg.clone());
    }
    let mut text = match &cfg.source {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
        }
        None => String::new(),
    };
    for f in fragments {
        let frag =
            std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        text = fragment::merge(&text, &frag).with_context(|| format!("merging {}", f.display()))?;
    }
    let name = cfg
        .source
        .clone()
        .unwrap_or_else(|| PathBuf::from("<defaults>"));
    let names: Vec<String> = fragments.iter().map(|f| f.display().to_string()).collect();
    let mut merged =
        Config::parse(&text, &name).with_context(|| format!("with {}", names.join(", ")))?;
    merged.source = cfg.source.clone();
    Ok(merged)
}

/// The state between ticks: the newest TMS frame and when it came.
pub struct Checker {
    /// The validated configuration.
    cfg: Config,
    /// The pipeline (with the configured GP, if any).
    pipeline: Pipeline,
    /// Body FLU → base attitude of the level drone.
    q: UnitQuaternion<f64>,
    /// Newest TMS frame and its arrival.
    last_tms: Option<(Instant, TmsFrame)>,
    /// Session start.
    t0: Instant,
    /// The true position (base frame), when the rig is simulated.
    truth_m: Option<Vector3<f64>>,
}

/// A TMS frame older than this is not used (s).
const TMS_MAX_AGE_S: f64 = 0.5;

impl Checker {
    /// A checker for `cfg`, a level drone at `yaw_deg`.
    pub fn new(cfg: Config, yaw_deg: f64) -> Result<Self> {
        let (pipeline, _) = crate::gp::load::pipeline_and_use(&cfg, None, None)?;
        Ok(Self {
            cfg,
            pipeline,
            q: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()),
            last_tms: None,
            t0: Instant::now(),
            truth_m: None,
        })
    }

    /// Has the simulated rig hold [`SIM_POSE`] and keeps its true position.
    pub fn hold_sim_pose(&mut self, dev: &Devices) {
        let Some(rig) = &dev.rig else { return };
        let (alpha_o_rad, beta_o_rad, beta_d_rad, length_m) = SIM_POSE;
        let m = &self.cfg.pipeline.monitor;
        let weight_n = m.linear_density_kg_m * m.gravity_mps2 * length_m;
        rig.pose(
            alpha_o_rad,
            beta_o_rad,
            beta_d_rad,
            length_m,
            weight_n,
            &self.q,
        );
        self.truth_m = Some(catenary::position(&TetherMeasurement {
            alpha_o_rad,
            beta_o_rad,
            beta_d_rad,
            length_m,
        }));
    }

    /// One line: the calibrated readings and the estimate, or what is missing and why.
    pub fn line(&mut self, dev: &Devices, s: &RawScan) -> String {
        let t_s = self.t0.elapsed().as_secs_f64();
        let mut p = vec![format!("t={t_s:.2}s")];
        let deg = |x: f64| format!("{:.2}", x.to_degrees());
        let (mut gimbal, mut base) = (None, None);
        match (dev.adc(), &s.adc) {
            (Some(adc), Some(Ok(c))) => match adc.scan.calibrate(c) {
                Ok(a) => {
                    if let (Some(ga), Some(gb)) = (a.gimbal_a_rad, a.gimbal_b_rad) {
                        p.push(format!("gimbal_a_deg={} gimbal_b_deg={}", deg(ga), deg(gb)));
                        gimbal = Some(Gimbal {
                            a_rad: ga,
                            b_rad: gb,
                        });
                    }
                    base = a.alpha_o_rad.zip(a.beta_o_rad);
                }
                Err(e) => p.push(format!("adc: {e}")),
            },
            (_, Some(Err(e))) => p.push(format!("adc error: {e}")),
            _ => {}
        }
        for k in &s.tms_refused {
            p.push(format!("tms refused a line: {k}"));
        }
        if let Some(e) = &s.tms_io {
            p.push(format!("tms error: {e}"));
        }
        if let Some(f) = s.tms {
            self.last_tms = Some((Instant::now(), f));
        }
        let mut tether = None;
        match self.last_tms {
            Some((at, f)) if at.elapsed().as_secs_f64() <= TMS_MAX_AGE_S => {
                match calibrate_tms(&f, &self.cfg.daemon.tms, t_s) {
                    Ok(Reading::Tether {
                        length_m,
                        tension_n,
                        base_rad,
                        ..
                    }) => {
                        tether = Some((length_m, tension_n));
                        base = base.or(base_rad);
                    }
                    Ok(_) => {}
                    Err(c) => p.push(format!(
                        "tms: {} (length {} counts, tension {}, angles {:?})",
                        c.as_str(),
                        f.length_counts,
                        f.tension_raw,
                        f.base_angles_raw
                    )),
                }
            }
            Some((at, _)) => p.push(format!(
                "tms: no line for {:.1} s",
                at.elapsed().as_secs_f64()
            )),
            None if dev.has_tms() => p.push("tms: no line yet".into()),
            None => {}
        }
        if let Some((a, b)) = base {
            p.push(format!("alpha_o_deg={} beta_o_deg={}", deg(a), deg(b)));
        }
        if let Some((l, t)) = tether {
            p.push(format!("length_m={l:.4}"));
            if let Some(t) = t {
                p.push(format!("tension_n={t:.3}"));
            }
        }
        let (Some(g), Some((alpha, beta)), Some((length_m, tension_n))) = (gimbal, base, tether)
        else {
            let mut missing = vec![];
            if gimbal.is_none() {
                missing.push("gimbal");
            }
            if base.is_none() {
                missing.push("base angles");
            }
            if tether.is_none() {
                missing.push("length");
            }
            p.push(format!("no estimate (no {})", missing.join(", no ")));
            return p.join(" ");
        };
        let q = self.q.quaternion();
        let sample = Sample {
            t_s,
            alpha_o_rad: alpha,
            beta_o_rad: beta,
            drone: DroneSide::Gimbal {
                gimbal: g,
                q_wxyz: [q.w, q.i, q.j, q.k],
            },
            length_m,
            tension_n,
            // the bench: the base's static [frame] attitude
            base_attitude: None,
        };
        match self.pipeline.estimate(&sample) {
            Ok(e) => {
                let v = |x: &Vector3<f64>| format!("{:.4},{:.4},{:.4}", x.x, x.y, x.z);
                let sd = Vector3::from_fn(|i, _| e.covariance_m2[(i, i)].max(0.0).sqrt());
                p.push(format!(
                    "beta_d_deg={} pos_base_m={} sd_m={} ned_m={}",
                    deg(e.beta_d_rad),
                    v(&e.position_m),
                    v(&sd),
                    v(&e.position_ned_m)
                ));
                if let Some(tr) = self.truth_m {
                    p.push(format!(
                        "truth_base_m={} err_m={:.4}",
                        v(&tr),
                        (e.position_m - tr).norm()
                    ));
                }
            }
            Err(r) => p.push(format!("no estimate ({}: {r})", r.reason())),
        }
        p.join(" ")
    }
}

/// Runs the check on `dev` until `count` lines or `duration` (forever without either).
pub fn watch<W: Write>(
    checker: &mut Checker,
    dev: &mut Devices,
    rate_hz: f64,
    count: Option<u64>,
    duration_s: Option<f64>,
    out: &mut W,
) -> Result<()> {
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let start = Instant::now();
    let mut next = start;
    let mut n = 0u64;
    while !(count.is_some_and(|c| n >= c)
        || duration_s.is_some_and(|d| start.elapsed().as_secs_f64() >= d))
    {
        tick(&mut next, period);
        let s = dev.scan();
        writeln!(out, "{}", checker.line(dev, &s))?;
        out.flush()?;
        n += 1;
    }
    Ok(())
}

/// `tetherloc check`.
pub fn run<W: Write>(args: &CheckArgs, cfg: &Config, out: &mut W) -> Result<()> {
    if !(args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 100.0) {
        bail!("--rate-hz must be in (0, 100], got {}", args.rate_hz);
    }
    if args.duration.is_some_and(|d| !(d.is_finite() && d >= 0.0)) {
        bail!("--duration must be a non-negative number of seconds");
    }
    let cfg = config_with(cfg, &args.fragments)?;
    let mut dev = Devices::open(&cfg, args.sim).context("opening the devices")?;
    if dev.adc().is_none() && !dev.has_tms() {
        bail!(
            "no device to read: set [sources] adc = true and tms = true in {} (or use --sim)",
            cfg.source
                .as_deref()
                .unwrap_or(Path::new("the configuration"))
                .display()
        );
    }
    let mut checker = Checker::new(cfg, args.yaw_deg)?;
    checker.hold_sim_pose(&dev);
    writeln!(out, "reading {}", dev.describe())?;
    watch(
        &mut checker,
        &mut dev,
        args.rate_hz,
        args.count,
        args.duration,
        out,
    )
}
