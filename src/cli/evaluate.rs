//! `tetherloc evaluate`: accuracy (RMSE, mean, p95, max) and covariance consistency
//! (NEES, coverage of the 95 % ellipsoid) against ground truth, per flight and pooled;
//! text, JSON, Markdown and SVG figures.

use crate::cli::replay::estimate_rows;
use crate::config::Config;
use crate::estimator::pipeline::Pipeline;
use crate::eval::metrics::{ErrorStats, FlightEval};
use crate::flightlog::read_log;
use crate::gp::load::pipeline_with_model;
use anyhow::{Context, Result};
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};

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
    /// Also write the summary table as Markdown to this file; `-` prints it on standard
    /// output instead of the text table (not with `--json`).
    #[arg(long, value_name = "FILE")]
    pub markdown: Option<PathBuf>,
}

/// Evaluates one log. A log with no ground truth in any row is an error (an RMSE over
/// nothing is no result): `replay` gives its estimates, `merge-gt` adds motion capture.
pub fn evaluate_log(pipe: &Pipeline, path: &Path) -> Result<FlightEval> {
    let rows = read_log(path)?;
    if !rows.iter().any(|r| r.gt_m.is_some()) {
        anyhow::bail!(
            "{}: no ground truth (gt_x_m, gt_y_m, gt_z_m) in any of its {} rows: nothing to evaluate against (`tetherloc replay` gives the estimates; `tetherloc merge-gt` adds motion-capture truth)",
            path.display(),
            rows.len()
        );
    }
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
    m.insert(format!("nees_beyond3s{suffix}"), num(s.nees_beyond3s));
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

/// Runs `tetherloc evaluate`: the pipeline with the model of `--model` or `[gp] model`.
pub fn run(args: &EvaluateArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    if args.json && args.markdown.as_ref().is_some_and(|p| p.as_os_str() == "-") {
        anyhow::bail!("--json and --markdown - both want standard output: give --markdown a file");
    }
    let pipe = pipeline_with_model(cfg, args.model.as_deref(), args.gravity)?;
    evaluate(args, &pipe, out)
}

/// Evaluates `args.logs` through `pipe`.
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
            return Ok(());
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
        "{:<40} {:>8} {:>7} {:>7} {:>8} {:>8} {:>8} {:>8} {:>6} {:>6} {:>7}",
        "flight",
        "dur_s",
        "samples",
        "eval",
        "rmse_m",
        "mean_m",
        "p95_m",
        "max_m",
        "nees",
        "in95",
        "gt3sig"
    );
    if gp {
        let _ = write!(
            header,
            " {:>9} {:>7} {:>7} {:>7} {:>9}",
            "rmse_gp_m", "lambda", "nees_gp", "in95_gp", "gt3sig_gp"
        );
    }
    writeln!(out, "{header}")?;
    let line = |name: &str, f: &FlightEval, dur: f64| -> String {
        let s = f.catenary.stats();
        let mut l = format!(
            "{:<40} {:>8.1} {:>7} {:>7} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>6.2} {:>6.3} {:>7.4}",
            name,
            dur,
            f.samples,
            s.n,
            s.rmse_m,
            s.mean_m,
            s.p95_m,
            s.max_m,
            s.nees_mean,
            s.nees_in95,
            s.nees_beyond3s
        );
        if let Some(c) = &f.corrected {
            let g = c.stats();
            let _ = write!(
                l,
                " {:>9.4} {:>7.3} {:>7.2} {:>7.3} {:>9.4}",
                g.rmse_m,
                f.lambda_mean().unwrap_or(0.0),
                g.nees_mean,
                g.nees_in95,
                g.nees_beyond3s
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
