//! Where estimates go besides MAVLink: the dry-run [`printer`] (one [`format_text`] or
//! [`format_json`] line per estimate on standard output) and the [`tee`] between the
//! estimator and the sink, which accumulates [`TruthStats`] and writes the `--trace`
//! file. The MAVLink sink is [`crate::daemon::mavlink`].

use crate::daemon::runtime::{Output, TruthStats};
use crate::estimator::assembly::{Counter, Counters};
use crate::gp::load::GpUse;
use std::io::Write;
use tokio::sync::mpsc;

/// Dry-run output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Format {
    /// One human-readable line per estimate.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// Text line for one estimate; `chk=` names the consistency monitor's checks that grew
/// its covariance (`-` for none); with the fused solver `fit=` is its normalised residual;
/// `notch=` how much of the tether-mode notch it had, when any.
pub fn format_text(o: &Output) -> String {
    let e = &o.estimate;
    let p = e.position_ned_m;
    let c = e.covariance_ned_m2;
    let gate = match (e.lambda, o.gp) {
        (Some(l), _) => format!("{l:.2}"),
        (None, GpUse::Refused) => "off".to_string(),
        (None, _) => "-".to_string(),
    };
    let mut s = format!(
        "t={:9.3} s  ned=[{:+8.3} {:+8.3} {:+8.3}] m  sd=[{:.3} {:.3} {:.3}] m  gate={gate:<4}  status={:<7}  chk={}",
        e.t_s,
        p.x,
        p.y,
        p.z,
        c[(0, 0)].sqrt(),
        c[(1, 1)].sqrt(),
        c[(2, 2)].sqrt(),
        e.status.as_str(),
        e.checks.names()
    );
    if let Some(f) = e.fusion {
        // The fused estimate's normalised residual (`!`: beyond the gate, closed form).
        s.push_str(&format!("  fit={}", f.short()));
    }
    if e.mode_notch > 0.0 {
        s.push_str(&format!(
            "  notch={:.2} lag={:.0}ms",
            e.mode_notch,
            e.mode_lag_s * 1e3
        ));
    }
    if let Some(t) = o.truth_ned_m {
        s.push_str(&format!(
            "  truth=[{:+8.3} {:+8.3} {:+8.3}] m  err={:.3} m",
            t.x,
            t.y,
            t.z,
            (p - t).norm()
        ));
    }
    s
}

/// JSON line for one estimate; `checks` lists the consistency monitor's checks that
/// grew its covariance.
pub fn format_json(o: &Output) -> String {
    let e = &o.estimate;
    let p = e.position_ned_m;
    let c = e.covariance_ned_m2;
    let mut v = serde_json::json!({
        "t_s": e.t_s,
        "ned_m": [p.x, p.y, p.z],
        "sd_m": [c[(0, 0)].sqrt(), c[(1, 1)].sqrt(), c[(2, 2)].sqrt()],
        "cov_ned_m2": [[c[(0,0)], c[(0,1)], c[(0,2)]], [c[(1,0)], c[(1,1)], c[(1,2)]], [c[(2,0)], c[(2,1)], c[(2,2)]]],
        "gate": e.lambda,
        "gp": o.gp.as_str(),
        "status": e.status.as_str(),
        "checks": e.checks.iter().map(|c| c.as_str()).collect::<Vec<_>>(),
        "notch": e.mode_notch,
        "notch_lag_s": e.mode_lag_s,
    });
    if let Some(f) = e.fusion {
        v["fit"] = serde_json::json!({"outcome": f.as_str(), "residual_sigma": f.residual_sigma()});
    }
    if let Some(t) = o.truth_ned_m {
        v["truth_ned_m"] = serde_json::json!([t.x, t.y, t.z]);
        v["err_m"] = serde_json::json!((p - t).norm());
    }
    if let Some(vel) = o.velocity {
        let (u, c) = (vel.ned_mps, vel.cov_ned_m2s2);
        v["vel_ned_mps"] = serde_json::json!([u.x, u.y, u.z]);
        v["vel_sd_mps"] = serde_json::json!([c[(0, 0)].sqrt(), c[(1, 1)].sqrt(), c[(2, 2)].sqrt()]);
    }
    v.to_string()
}

/// The dry-run sink: one line per estimate until the estimator is gone (or `w` fails).
pub async fn printer(
    mut rx: mpsc::Receiver<Output>,
    format: Format,
    mut w: Box<dyn Write + Send>,
) -> Counters {
    let mut c = Counters::default();
    while let Some(o) = rx.recv().await {
        let line = match format {
            Format::Text => format_text(&o),
            Format::Json => format_json(&o),
        };
        if writeln!(w, "{line}").and_then(|_| w.flush()).is_err() {
            c.bump(Counter::PrintError);
            break;
        }
        c.bump(Counter::Printed);
    }
    c
}

/// Between the estimator and the sink: accumulates [`TruthStats`] and writes the trace.
pub async fn tee(
    mut rx: mpsc::Receiver<Output>,
    tx: mpsc::Sender<Output>,
    mut trace: Option<Box<dyn Write + Send>>,
) -> (Counters, TruthStats) {
    let (mut c, mut stats) = (Counters::default(), TruthStats::default());
    while let Some(o) = rx.recv().await {
        stats.add(&o);
        if let Some(w) = &mut trace {
            if writeln!(w, "{}", format_json(&o)).is_err() {
                c.bump(Counter::TraceError);
                tracing::error!("trace file: write failed; trace stopped");
                trace = None;
            }
        }
        if tx.send(o).await.is_err() {
            break;
        }
    }
    if let Some(mut w) = trace {
        if w.flush().is_err() {
            c.bump(Counter::TraceError);
        }
    }
    (c, stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::fused::Solver;
    use crate::estimator::pipeline::{DroneSide, Pipeline, PipelineParams, Sample};

    fn output(solver: Solver, beta_d_rad: f64) -> Output {
        let mut params = PipelineParams::default();
        params.fusion.solver = solver;
        let s = Sample {
            t_s: 1.0,
            alpha_o_rad: 0.3,
            beta_o_rad: 0.7,
            drone: DroneSide::Elevation { beta_d_rad },
            length_m: 3.0,
            tension_n: Some(3.5),
            base_attitude: None,
        };
        Output {
            estimate: Pipeline::new(params).estimate(&s).unwrap(),
            truth_ned_m: None,
            gp: GpUse::Off,
            velocity: None,
        }
    }

    #[test]
    fn the_fused_residual_is_in_the_line_and_the_json() {
        // βd 0.7 rad above what 3.5 N predicts (≈ 0.82 rad): beyond the gate.
        let o = output(Solver::Fused, 1.5);
        let line = format_text(&o);
        assert!(line.contains("  fit=+") && line.ends_with('!'), "{line}");
        let v: serde_json::Value = serde_json::from_str(&format_json(&o)).unwrap();
        assert_eq!(v["fit"]["outcome"], "inconsistent");
        assert!(v["fit"]["residual_sigma"].as_f64().unwrap() > 4.0);
        // Consistent: fused, no `!`.
        let line = format_text(&output(Solver::Fused, 0.82));
        assert!(line.contains("  fit=") && !line.ends_with('!'), "{line}");
        // The closed form has no fit column.
        let o = output(Solver::ClosedForm, 0.82);
        assert!(!format_text(&o).contains("fit="));
        let v: serde_json::Value = serde_json::from_str(&format_json(&o)).unwrap();
        assert!(v.get("fit").is_none());
    }

    #[test]
    fn the_tether_mode_notch_shows_when_engaged() {
        let mut o = output(Solver::ClosedForm, 0.82);
        assert!(!format_text(&o).contains("notch="));
        let v: serde_json::Value = serde_json::from_str(&format_json(&o)).unwrap();
        assert_eq!(v["notch"], 0.0);
        o.estimate.mode_notch = 0.5;
        o.estimate.mode_lag_s = 0.027;
        assert!(
            format_text(&o).contains("  notch=0.50 lag=27ms"),
            "{}",
            format_text(&o)
        );
        let v: serde_json::Value = serde_json::from_str(&format_json(&o)).unwrap();
        assert_eq!(
            (v["notch"].as_f64(), v["notch_lag_s"].as_f64()),
            (Some(0.5), Some(0.027))
        );
    }
}
