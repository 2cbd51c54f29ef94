//! The offline subcommands over the pure pipeline: `solve`, `replay`, `evaluate`. Each
//! returns `anyhow::Result` for the binary to print once; output goes to the given writer
//! so tests can capture it.

use crate::config::Config;
use crate::estimator::catenary::{self, TetherMeasurement};
use crate::estimator::pipeline::{Estimate, Pipeline, Sample};
use crate::eval::metrics::{ErrorStats, FlightEval};
use crate::flightlog::{read_log, LogRow};
use anyhow::{Context, Result};
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};

/// `tetherloc solve`: one measurement, printed in the base frame.
#[derive(Debug, clap::Args)]
pub struct SolveArgs {
    /// Base azimuth αo (rad).
    #[arg(long, allow_hyphen_values = true)]
    pub alpha_o: f64,
    /// Base elevation βo (rad).
    #[arg(long, allow_hyphen_values = true)]
    pub beta_o: f64,
    /// Drone-side elevation βd (rad).
    #[arg(long, allow_hyphen_values = true)]
    pub beta_d: f64,
    /// Tether length L (m).
    #[arg(long, allow_hyphen_values = true)]
    pub length: f64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `solve`.
pub fn solve(args: &SolveArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    let m = TetherMeasurement {
        alpha_o_rad: args.alpha_o,
        beta_o_rad: args.beta_o,
        beta_d_rad: args.beta_d,
        length_m: args.length,
    };
    let p = &cfg.pipeline;
    let s = catenary::solve(&m, &p.sigmas, &p.solve)?;
    let pos = s.position_m;
    let c = s.covariance_m2;
    if args.json {
        let cov: Vec<Vec<f64>> = (0..3)
            .map(|i| (0..3).map(|j| c[(i, j)]).collect())
            .collect();
        let v = json!({"x_m": pos.x, "y_m": pos.y, "z_m": pos.z, "cov_m2": cov, "status": s.status.as_str()});
        writeln!(out, "{v}")?;
    } else {
        writeln!(
            out,
            "position (base frame, m): x = {:.5}  y = {:.5}  z = {:.5}",
            pos.x, pos.y, pos.z
        )?;
        writeln!(
            out,
            "std-dev (m):              x = {:.5}  y = {:.5}  z = {:.5}",
            c[(0, 0)].sqrt(),
            c[(1, 1)].sqrt(),
            c[(2, 2)].sqrt()
        )?;
        writeln!(out, "covariance (m^2):")?;
        for i in 0..3 {
            writeln!(
                out,
                "  [{:+.6e} {:+.6e} {:+.6e}]",
                c[(i, 0)],
                c[(i, 1)],
                c[(i, 2)]
            )?;
        }
        match s.params() {
            Some(pr) => writeln!(
                out,
                "catenary: a = {:.5} m  b = {:.5} m  c = {:.5} m",
                pr.a_m, pr.b_m, pr.c_m
            )?,
            None => writeln!(out, "catenary: straight (taut) tether")?,
        }
        writeln!(out, "status: {}", s.status.as_str())?;
    }
    Ok(())
}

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
}

/// Header of replay's output.
pub const REPLAY_HEADER: &str = "t_s,x_m,y_m,z_m,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,status";

/// Runs every row of a log through the pipeline.
pub fn estimate_rows(pipe: &Pipeline, rows: &[LogRow]) -> Vec<Result<Estimate, &'static str>> {
    rows.iter()
        .map(|row| match Sample::from_log_row(row) {
            Some(s) => pipe.estimate(&s).map_err(|r| r.reason()),
            None => Err("no_drone_angle"),
        })
        .collect()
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
        match e {
            Ok(e) => {
                let (p, c) = (e.position_m, e.covariance_m2);
                let _ = write!(
                    line,
                    "{},{},{},{},{},{},{},{},{},{},{}",
                    row.t_s,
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
                let _ = write!(line, "{},,,,,,,,,,rejected:{reason}", row.t_s);
            }
        }
        line.push('\n');
        out.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// Runs `replay`.
pub fn replay(args: &ReplayArgs, pipe: &Pipeline, stdout: &mut dyn Write) -> Result<()> {
    let rows = read_log(&args.log)?;
    let est = estimate_rows(pipe, &rows);
    match &args.output {
        Some(path) => {
            let f = std::fs::File::create(path)
                .with_context(|| format!("cannot create {}", path.display()))?;
            let mut w = std::io::BufWriter::with_capacity(1 << 16, f);
            write_replay(&rows, &est, &mut w)?;
            w.flush()
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        None => {
            let mut w = std::io::BufWriter::new(stdout);
            write_replay(&rows, &est, &mut w)?;
            w.flush()?;
        }
    }
    Ok(())
}

/// `tetherloc evaluate`: accuracy and consistency against ground truth.
#[derive(Debug, clap::Args)]
pub struct EvaluateArgs {
    /// Flight logs (format v1) with ground truth.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// Print JSON instead of a text table.
    #[arg(long)]
    pub json: bool,
    /// GP model for the residual correction (overrides `[gp] model`); adds the
    /// corrected columns.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Gravity the flights were flown at (m/s², overrides `[gp] gravity_mps2`); a GP
    /// trained at another gravity is refused (catenary-only).
    #[arg(long)]
    pub gravity: Option<f64>,
    /// Write the figures (SVG: error over time, error map, paths, distributions) here.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Also write the summary table as Markdown to this file (`-` for stdout).
    #[arg(long, value_name = "FILE")]
    pub markdown: Option<PathBuf>,
}

/// Evaluates one log.
pub fn evaluate_log(pipe: &Pipeline, path: &Path) -> Result<FlightEval> {
    let rows = read_log(path)?;
    let est = estimate_rows(pipe, &rows);
    let mut fe = FlightEval::default();
    for (row, e) in rows.iter().zip(&est) {
        fe.record(row.t_s, row.gt_m, e.as_ref().map_err(|r| *r));
    }
    Ok(fe)
}

fn stats_json(s: &ErrorStats, suffix: &str) -> serde_json::Map<String, Value> {
    let mut m = serde_json::Map::new();
    let num = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
    m.insert(format!("rmse{suffix}_m"), num(s.rmse_m));
    m.insert(format!("mean{suffix}_m"), num(s.mean_m));
    m.insert(format!("p95{suffix}_m"), num(s.p95_m));
    m.insert(format!("max{suffix}_m"), num(s.max_m));
    m.insert(format!("nees_mean{suffix}"), num(s.nees_mean));
    m.insert(format!("nees_in95{suffix}"), num(s.nees_in95));
    m
}

/// JSON object for one flight (or the pooled overall row).
pub fn flight_json(fe: &FlightEval) -> serde_json::Map<String, Value> {
    let mut m = serde_json::Map::new();
    m.insert("duration_s".into(), json!(fe.duration_s()));
    m.insert("samples".into(), json!(fe.samples));
    m.insert("evaluated".into(), json!(fe.catenary.errors_m().len()));
    m.insert("skipped_no_gt".into(), json!(fe.skipped_no_gt));
    m.insert(
        "rejected".into(),
        json!(fe.rejected.values().sum::<usize>()),
    );
    m.insert("rejected_by_reason".into(), json!(fe.rejected));
    m.insert("clamped".into(), json!(fe.clamped));
    m.extend(stats_json(&fe.catenary.stats(), ""));
    if let Some(c) = &fe.corrected {
        m.extend(stats_json(&c.stats(), "_gp"));
        m.insert("lambda_mean".into(), json!(fe.lambda_mean()));
    }
    m
}

/// Runs `evaluate` over many logs.
pub fn evaluate(args: &EvaluateArgs, pipe: &Pipeline, out: &mut dyn Write) -> Result<()> {
    let mut flights = Vec::with_capacity(args.logs.len());
    for path in &args.logs {
        flights.push((path.display().to_string(), evaluate_log(pipe, path)?));
    }
    let mut overall = FlightEval::default();
    for (_, f) in &flights {
        overall.pool(f);
    }
    let rmses: Vec<f64> = flights
        .iter()
        .filter(|(_, f)| !f.catenary.errors_m().is_empty())
        .map(|(_, f)| f.catenary.stats().rmse_m)
        .collect();
    let mean_flight_rmse = if rmses.is_empty() {
        0.0
    } else {
        rmses.iter().sum::<f64>() / rmses.len() as f64
    };
    if let Some(dir) = &args.plot {
        let files = crate::eval::report::write_plots(dir, &flights, &overall)
            .with_context(|| format!("cannot write figures to {}", dir.display()))?;
        tracing::info!("wrote {} figures to {}", files.len(), dir.display());
    }
    if let Some(path) = &args.markdown {
        let md = crate::eval::report::markdown(&flights, &overall, mean_flight_rmse);
        if path.as_os_str() == "-" {
            write!(out, "{md}")?;
        } else {
            std::fs::write(path, md).with_context(|| format!("cannot write {}", path.display()))?;
        }
    }
    if args.json {
        let fl: Vec<Value> = flights
            .iter()
            .map(|(name, f)| {
                let mut m = serde_json::Map::new();
                m.insert("file".into(), json!(name));
                m.extend(flight_json(f));
                Value::Object(m)
            })
            .collect();
        let mut ov = flight_json(&overall);
        ov.insert(
            "duration_s".into(),
            json!(flights.iter().map(|(_, f)| f.duration_s()).sum::<f64>()),
        );
        ov.insert("flights".into(), json!(flights.len()));
        ov.insert("mean_flight_rmse_m".into(), json!(mean_flight_rmse));
        writeln!(out, "{}", json!({"flights": fl, "overall": ov}))?;
        return Ok(());
    }
    let gp = overall.corrected.is_some();
    let mut header = format!(
        "{:<40} {:>8} {:>7} {:>7} {:>8} {:>8} {:>8} {:>8} {:>6} {:>6}",
        "flight", "dur_s", "samples", "eval", "rmse_m", "mean_m", "p95_m", "max_m", "nees", "in95"
    );
    if gp {
        let _ = write!(
            header,
            " {:>9} {:>7} {:>7} {:>7}",
            "rmse_gp_m", "lambda", "nees_gp", "in95_gp"
        );
    }
    writeln!(out, "{header}")?;
    let line = |name: &str, f: &FlightEval, dur: f64| -> String {
        let s = f.catenary.stats();
        let mut l = format!(
            "{:<40} {:>8.1} {:>7} {:>7} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>6.2} {:>6.3}",
            name,
            dur,
            f.samples,
            s.n,
            s.rmse_m,
            s.mean_m,
            s.p95_m,
            s.max_m,
            s.nees_mean,
            s.nees_in95
        );
        if let Some(c) = &f.corrected {
            let g = c.stats();
            let _ = write!(
                l,
                " {:>9.4} {:>7.3} {:>7.2} {:>7.3}",
                g.rmse_m,
                f.lambda_mean().unwrap_or(0.0),
                g.nees_mean,
                g.nees_in95
            );
        }
        l
    };
    for (name, f) in &flights {
        let short = Path::new(name)
            .file_name()
            .map_or(name.clone(), |n| n.to_string_lossy().into_owned());
        writeln!(out, "{}", line(&short, f, f.duration_s()))?;
    }
    let total_dur = flights.iter().map(|(_, f)| f.duration_s()).sum::<f64>();
    writeln!(out, "{}", line("overall (pooled)", &overall, total_dur))?;
    writeln!(out, "mean of flight RMSEs: {mean_flight_rmse:.4} m")?;
    let rejected: usize = overall.rejected.values().sum();
    writeln!(
        out,
        "skipped (no ground truth): {}; rejected: {} {:?}; clamped (near-taut/steep): {}",
        overall.skipped_no_gt, rejected, overall.rejected, overall.clamped
    )?;
    Ok(())
}
