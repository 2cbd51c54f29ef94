//! `tetherloc replay`: the estimation pipeline over one flight log, one output row per
//! input row (base frame; rejected rows have empty cells and `rejected:<reason>`, rows
//! held back by the consistency monitor `rejected:held_<check>`). The covariance is the
//! one the daemon would send: grown by the consistency monitor where it fired.

use crate::config::Config;
use crate::daemon::runtime::Output;
use crate::daemon::sinks::{format_json, format_text};
use crate::estimator::consistency::Monitor;
use crate::estimator::frames::BaseFrame;
use crate::estimator::fused::Solver;
use crate::estimator::pipeline::{Estimate, Pipeline};
use crate::flightlog::{open_log, LogRow};
use crate::gp::load::{pipeline_and_use, GpUse};
use anyhow::{Context, Result};
use nalgebra::Vector3;
use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};

/// `tetherloc replay`: the pipeline over one log, one output row per input row.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// Flight log (format v1).
    pub log: PathBuf,
    /// Output CSV (default: standard output).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// GP model for the residual correction (overrides `[gp] model`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Gravity the flight was flown at (m/s², overrides `[gp] gravity_mps2`); a GP
    /// trained at another gravity is refused (catenary-only).
    #[arg(long)]
    pub gravity: Option<f64>,
    /// Estimator (overrides `[estimator] solver`); a GP model must have been trained on
    /// it (`base_estimator` in the model file).
    #[arg(long, value_parser = ["closed_form", "fused"])]
    pub solver: Option<String>,
    /// `csv`: one base-frame row per sample; `text`, `json`: the daemon's dry-run line
    /// (local NED) per estimate, as `tetherloc run --dry-run` prints it.
    #[arg(long, value_enum, default_value_t)]
    pub format: ReplayFormat,
}

/// What `replay` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ReplayFormat {
    /// One CSV row per sample, base frame.
    #[default]
    Csv,
    /// The daemon's text line per estimate.
    Text,
    /// The daemon's JSON line per estimate.
    Json,
}

/// Header of replay's output.
pub const REPLAY_HEADER: &str = "t_s,x_m,y_m,z_m,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,status";

/// One row through the pipeline and `monitor` (in row order): its estimate or the reason
/// it has none.
pub fn estimate_row(
    monitor: &mut Monitor,
    pipe: &Pipeline,
    row: &LogRow,
) -> Result<Estimate, &'static str> {
    match row.sample() {
        Some(s) => monitor.estimate(pipe, &s).map_err(|r| r.reason()),
        None => Err("no_drone_angle"),
    }
}

/// Runs every row of a log (one flight) through the pipeline and a fresh consistency
/// monitor, in order: what the daemon would have sent.
pub fn estimate_rows(pipe: &Pipeline, rows: &[LogRow]) -> Vec<Result<Estimate, &'static str>> {
    let mut monitor = Monitor::new(pipe.params.monitor);
    rows.iter()
        .map(|row| estimate_row(&mut monitor, pipe, row))
        .collect()
}

/// Appends one replay row (with its newline) to `line`.
fn format_row(row: &LogRow, e: &Result<Estimate, &'static str>, line: &mut String) {
    // `+ 0.0`: a sample at t = -0 is written as `0`.
    let t_s = row.t_s + 0.0;
    match e {
        Ok(e) => {
            let (p, c) = (e.position_m, e.covariance_m2);
            let _ = write!(
                line,
                "{},{},{},{},{},{},{},{},{},{},{}",
                t_s,
                p.x,
                p.y,
                p.z,
                c[(0, 0)],
                c[(0, 1)],
                c[(0, 2)],
                c[(1, 1)],
                c[(1, 2)],
                c[(2, 2)],
                e.status.as_str()
            );
        }
        Err(reason) => {
            let _ = write!(line, "{t_s},,,,,,,,,,rejected:{reason}");
        }
    }
    line.push('\n');
}

/// Writes replay rows for estimates (empty cells and the reason for rejected rows).
pub fn write_replay(
    rows: &[LogRow],
    est: &[Result<Estimate, &'static str>],
    out: &mut dyn Write,
) -> Result<()> {
    let mut line = String::with_capacity(256);
    writeln!(out, "{REPLAY_HEADER}")?;
    for (row, e) in rows.iter().zip(est) {
        line.clear();
        format_row(row, e, &mut line);
        out.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// The daemon's dry-run line (NED, [`format_text`] or [`format_json`]) for an estimate,
/// the truth taken from the log's ground truth as the daemon takes it.
fn daemon_line(row: &LogRow, e: &Estimate, frame: &BaseFrame, gp: GpUse, json: bool) -> String {
    let o = Output {
        estimate: *e,
        truth_ned_m: row.gt_m.map(|g| frame.point_to_ned(&Vector3::from(g))),
        gp,
        velocity: None,
    };
    if json {
        format_json(&o)
    } else {
        format_text(&o)
    }
}

/// Streams the log at `path` through `pipe` into `out`, one row at a time, in `format`
/// (`gp`: whether its GP is used, for the daemon lines).
fn stream_replay(
    path: &Path,
    pipe: &Pipeline,
    gp: GpUse,
    format: ReplayFormat,
    out: &mut dyn Write,
) -> Result<()> {
    let mut monitor = Monitor::new(pipe.params.monitor);
    let mut line = String::with_capacity(256);
    if format == ReplayFormat::Csv {
        writeln!(out, "{REPLAY_HEADER}")?;
    }
    for row in open_log(path)? {
        let row = row?;
        let e = estimate_row(&mut monitor, pipe, &row);
        line.clear();
        match (format, &e) {
            (ReplayFormat::Csv, _) => format_row(&row, &e, &mut line),
            (_, Ok(e)) => {
                line.push_str(&daemon_line(
                    &row,
                    e,
                    &pipe.params.frame,
                    gp,
                    format == ReplayFormat::Json,
                ));
                line.push('\n');
            }
            (_, Err(_)) => continue,
        }
        out.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// Runs `tetherloc replay`: the pipeline with the model of `--model` or `[gp] model`.
pub fn run(args: &ReplayArgs, cfg: &Config, stdout: &mut dyn Write) -> Result<()> {
    // `--solver` is the configured estimator of this run: a model must have been trained
    // on it (`gp::load` refuses it otherwise).
    let mut run_cfg = cfg.clone();
    if let Some(name) = &args.solver {
        run_cfg.pipeline.fusion.solver = Solver::parse(name).context("unknown --solver")?;
    }
    let (pipe, gp) = pipeline_and_use(&run_cfg, args.model.as_deref(), args.gravity)?;
    replay(args, &pipe, gp, stdout)
}

/// Replays `args.log` through `pipe`, streaming (memory independent of the log's
/// length). The log is read twice: once to check every row, so that a bad log writes
/// nothing, then to estimate.
pub fn replay(args: &ReplayArgs, pipe: &Pipeline, gp: GpUse, stdout: &mut dyn Write) -> Result<()> {
    for row in open_log(&args.log)? {
        row?;
    }
    match &args.output {
        Some(path) => {
            let f = std::fs::File::create(path)
                .with_context(|| format!("cannot create {}", path.display()))?;
            let mut w = std::io::BufWriter::with_capacity(1 << 16, f);
            stream_replay(&args.log, pipe, gp, args.format, &mut w)?;
            w.flush()
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        None => {
            let mut w = std::io::BufWriter::new(stdout);
            stream_replay(&args.log, pipe, gp, args.format, &mut w)?;
            w.flush()?;
        }
    }
    Ok(())
}
