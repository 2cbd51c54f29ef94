//! `tetherloc solve`: one measurement through the closed-form catenary, printed in the
//! base frame (text or JSON).

use crate::config::Config;
use crate::estimator::catenary::{self, TetherMeasurement};
use anyhow::Result;
use serde_json::json;
use std::io::Write;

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

/// Runs `tetherloc solve`.
pub fn run(args: &SolveArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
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
