//! `tetherloc evaluate`: accuracy (RMSE, mean, p95, max) and covariance consistency
//! (NEES, coverage of the 95 % ellipsoid) against ground truth, per flight and pooled;
//! text, JSON, Markdown and SVG figures.

use crate::cli::replay::estimate_row;
use crate::config::Config;
use crate::estimator::consistency::Monitor;
use crate::estimator::fused::{Outcome, Solver};
use crate::estimator::pipeline::Pipeline;
use crate::eval::metrics::{ErrorStats, FlightEval};
use crate::flightlog::open_log;
use crate::gp::load::{load_model, pipeline_with_model};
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
    /// Estimator (overrides `[estimator] solver`): `closed_form`, `fused`, or `both`
    /// (each in turn over the same logs, then the pooled RMSE and coverage side by side;
    /// a GP model corrects the one estimator it was trained on, the other runs without).
    #[arg(long, value_parser = ["closed_form", "fused", "both"])]
    pub solver: Option<String>,
}

/// How many estimates the fused solve made, and why the others fell back.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FusionCounts {
    /// Estimates from all four measurements.
    pub fused: usize,
    /// Closed form: no tension reading.
    pub no_tension: usize,
    /// Closed form: the measurements disagreed beyond the gate.
    pub inconsistent: usize,
    /// Closed form: no possible fused chain, or no convergence.
    pub not_applicable: usize,
}

impl FusionCounts {
    fn record(&mut self, o: Option<Outcome>) {
        match o {
            Some(Outcome::Fused { .. }) => self.fused += 1,
            Some(Outcome::NoTension) => self.no_tension += 1,
            Some(Outcome::Inconsistent { .. }) => self.inconsistent += 1,
            Some(Outcome::NotApplicable) => self.not_applicable += 1,
            None => {}
        }
    }

    fn add(&mut self, o: &FusionCounts) {
        self.fused += o.fused;
        self.no_tension += o.no_tension;
        self.inconsistent += o.inconsistent;
        self.not_applicable += o.not_applicable;
    }

    fn json(&self) -> Value {
        json!({"fused": self.fused, "no_tension": self.no_tension,
               "inconsistent": self.inconsistent, "not_applicable": self.not_applicable})
    }
}

/// Evaluates one log, streaming its rows in memory independent of their number
/// (`ErrorAccumulator`), except with `trace` (for `--plot`): each row's point of the figures;
/// and counts the fused solve's outcomes. A log with no ground truth in any row is an
/// error (an RMSE over nothing is no result): `replay` gives its estimates, `merge-gt`
/// adds motion capture.
pub fn evaluate_log(
    pipe: &Pipeline,
    path: &Path,
    trace: bool,
) -> Result<(FlightEval, FusionCounts)> {
    let mut monitor = Monitor::new(pipe.params.monitor);
    let mut fe = FlightEval {
        keep_trace: trace,
        ..FlightEval::default()
    };
    let mut fc = FusionCounts::default();
    let (mut rows, mut with_gt) = (0usize, false);
    for row in open_log(path)? {
        let row = row?;
        rows += 1;
        with_gt |= row.gt_m.is_some();
        let e = estimate_row(&mut monitor, pipe, &row);
        fe.record(row.t_s, row.gt_m, e.as_ref().map_err(|r| *r));
        if let Ok(e) = e {
            fc.record(e.fusion);
        }
    }
    if let Some(w) = monitor.weight().filter(|w| w.learns()) {
        tracing::info!(
            "{}: tether weight learnt: {:.3} × the configured (±{:.3})",
            path.display(),
            w.scale(),
            w.rel_sigma()
        );
    }
    if !with_gt {
        anyhow::bail!(
            "{}: no ground truth (gt_x_m, gt_y_m, gt_z_m) in any of its {rows} rows: nothing to evaluate against (`tetherloc replay` gives the estimates; `tetherloc merge-gt` adds motion-capture truth)",
            path.display(),
        );
    }
    Ok((fe, fc))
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
    m.insert("evaluated".into(), json!(fe.catenary.len()));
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
    let solvers = match args.solver.as_deref() {
        None => vec![],
        Some("both") => vec![Solver::ClosedForm, Solver::Fused],
        Some(name) => vec![Solver::parse(name).context("unknown --solver")?],
    };
    if solvers.len() <= 1 {
        // `--solver` is the configured estimator of this run: the model must have been
        // trained on it (`gp::load` refuses it otherwise).
        let mut run_cfg = cfg.clone();
        if let [solver] = solvers[..] {
            run_cfg.pipeline.fusion.solver = solver;
        }
        let pipe = pipeline_with_model(&run_cfg, args.model.as_deref(), args.gravity)?;
        return evaluate(args, &pipe, out).map(|_| ());
    }
    if args.markdown.is_some() || args.plot.is_some() {
        anyhow::bail!("--solver both compares in text or JSON: run --markdown/--plot per solver");
    }
    // A model corrects the estimator it was trained on: that one runs with it, the other
    // without (and with the configured model-error term). A model that cannot be read is
    // left to `pipeline_with_model`, which refuses it or falls back as configured.
    let model_path = args.model.as_deref().or(cfg.gp.model.as_deref());
    let model_base = model_path
        .and_then(|p| load_model(p, cfg.gp.max_model_bytes).ok())
        .map(|m| m.base_estimator());
    let pipeline_for = |solver: Solver| -> Result<Pipeline> {
        let mut c = cfg.clone();
        c.pipeline.fusion.solver = solver;
        if model_base.is_some_and(|b| b != solver) {
            c.gp.model = None;
            return Ok(pipeline_with_model(&c, None, args.gravity)?);
        }
        Ok(pipeline_with_model(
            &c,
            args.model.as_deref(),
            args.gravity,
        )?)
    };
    let mut summary = Vec::new();
    let mut objects = serde_json::Map::new();
    for solver in solvers {
        let pipe = pipeline_for(solver)?;
        if args.json {
            let mut buf = Vec::new();
            let o = evaluate(args, &pipe, &mut buf)?;
            let v: Value = serde_json::from_slice(&buf).context("evaluate's own JSON")?;
            objects.insert(solver.as_str().into(), v);
            summary.push((solver, o));
        } else {
            writeln!(out, "== solver: {} ==", solver.as_str())?;
            summary.push((solver, evaluate(args, &pipe, out)?));
            writeln!(out)?;
        }
    }
    if args.json {
        writeln!(out, "{}", Value::Object(objects))?;
        return Ok(());
    }
    writeln!(out, "== side by side (pooled) ==")?;
    writeln!(
        out,
        "{:<16} {:>8} {:>8} {:>6} {:>6} {:>7} {:>8}",
        "solver", "rmse_m", "p95_m", "nees", "in95", "gt3sig", "vs_first"
    )?;
    let base = summary[0].1.catenary.stats().rmse_m;
    for (solver, o) in &summary {
        let rows = std::iter::once((solver.as_str().to_string(), o.catenary.stats())).chain(
            o.corrected
                .as_ref()
                .map(|c| (format!("{}+gp", solver.as_str()), c.stats())),
        );
        for (name, st) in rows {
            writeln!(
                out,
                "{:<16} {:>8.4} {:>8.4} {:>6.2} {:>6.3} {:>7.4} {:>+7.1}%",
                name,
                st.rmse_m,
                st.p95_m,
                st.nees_mean,
                st.nees_in95,
                st.nees_beyond3s,
                100.0 * (st.rmse_m / base - 1.0)
            )?;
        }
    }
    Ok(())
}

/// Evaluates `args.logs` through `pipe`; returns the pooled evaluation.
pub fn evaluate(args: &EvaluateArgs, pipe: &Pipeline, out: &mut dyn Write) -> Result<FlightEval> {
    let mut flights = Vec::with_capacity(args.logs.len());
    let mut fusion = FusionCounts::default();
    for path in &args.logs {
        let (fe, fc) = evaluate_log(pipe, path, args.plot.is_some())?;
        fusion.add(&fc);
        flights.push((path.display().to_string(), fe));
    }
    let mut overall = FlightEval::default();
    for (_, f) in &flights {
        overall.pool(f);
    }
    let rmses: Vec<f64> = flights
        .iter()
        .filter(|(_, f)| !f.catenary.is_empty())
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
            return Ok(overall);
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
        ov.insert("solver".into(), json!(pipe.params.fusion.solver.as_str()));
        if pipe.params.fusion.solver == Solver::Fused {
            ov.insert("fusion".into(), fusion.json());
        }
        writeln!(out, "{}", json!({"flights": fl, "overall": ov}))?;
        return Ok(overall);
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
    if pipe.params.fusion.solver == Solver::Fused {
        writeln!(
            out,
            "fused: {} estimates; closed form instead: {} without tension, {} inconsistent \
             (|residual| > tension_gate_sigma), {} not applicable (no possible fused chain)",
            fusion.fused, fusion.no_tension, fusion.inconsistent, fusion.not_applicable
        )?;
    }
    Ok(overall)
}
