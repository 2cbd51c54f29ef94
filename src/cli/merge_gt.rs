//! `tetherloc merge-gt LOG.csv MOCAP.csv -o OUT.csv`: adds motion-capture ground truth to
//! a recorded flight log. The mocap poses are moved to the tether attachment point in the
//! base frame (`--attach`, `--base-origin`, `--base-yaw-deg`), the clock offset between
//! the two recordings is estimated by cross-correlating the motion of the log's catenary
//! estimates with the mocap track (or given with `--offset`) and reported, and each log
//! row gets the truth interpolated at its time. The maths is `crate::sensors::mocap`.

use crate::cli::replay::estimate_rows;
use crate::config::Config;
use crate::estimator::pipeline::Pipeline;
use crate::flightlog::{read_log, LogRow, LogWriter};
use crate::sensors::mocap::{estimate_offset, parse_mocap, MocapFrame, MocapTrack};
use anyhow::{Context, Result};
use nalgebra::Vector3;
use std::io::Write;
use std::path::PathBuf;

/// `tetherloc merge-gt`: motion-capture truth into a flight log.
#[derive(Debug, clap::Args)]
pub struct MergeGtArgs {
    /// The flight log (format v1), e.g. from `tetherloc run --record`.
    pub log: PathBuf,
    /// The mocap CSV: `t_s,x_m,y_m,z_m,qw,qx,qy,qz` (body pose in the z-up mocap frame).
    pub mocap: PathBuf,
    /// The log with the `gt_*` columns filled.
    #[arg(short, long)]
    pub output: PathBuf,
    /// The tether attachment point in the tracked body's frame (m).
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], allow_negative_numbers = true, default_values_t = [0.0, 0.0, 0.0])]
    pub attach: Vec<f64>,
    /// The base frame's origin (the tether exit point) in the mocap frame (m).
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], allow_negative_numbers = true, default_values_t = [0.0, 0.0, 0.0])]
    pub base_origin: Vec<f64>,
    /// The base frame's x axis, counter-clockwise from the mocap x axis seen from above (°).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub base_yaw_deg: f64,
    /// Use this clock offset (`t_log = t_mocap + S`) instead of estimating it.
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub offset: Option<f64>,
    /// Search the offset within ±S of the one that lines up the recordings' starts.
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub max_offset: f64,
    /// Leave a row without truth when the mocap poses around it are further apart (s)
    /// (a tracking dropout).
    #[arg(long, default_value_t = 0.05, value_name = "S")]
    pub max_gap: f64,
}

/// Grid of the cross-correlation (s).
const GRID_S: f64 = 0.01;

/// Runs `tetherloc merge-gt`.
pub fn run(args: &MergeGtArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    for (name, v) in [
        ("--max-offset", args.max_offset),
        ("--max-gap", args.max_gap),
    ] {
        if !(v.is_finite() && v > 0.0 && v <= 3600.0) {
            anyhow::bail!("{name} must be > 0 and ≤ 3600 s, got {v}");
        }
    }
    if !args.base_yaw_deg.is_finite() || args.offset.is_some_and(|o| !o.is_finite()) {
        anyhow::bail!("--base-yaw-deg and --offset must be finite numbers");
    }
    let v3 = |v: &[f64]| Vector3::new(v[0], v[1], v[2]);
    let frame = MocapFrame {
        base_origin_m: v3(&args.base_origin),
        base_yaw_rad: args.base_yaw_deg.to_radians(),
        attach_body_m: v3(&args.attach),
    };
    let rows = read_log(&args.log)?;
    let name = args.mocap.display().to_string();
    let file = std::fs::File::open(&args.mocap).with_context(|| format!("cannot open {name}"))?;
    let poses = parse_mocap(file, &name)?;
    let truth = MocapTrack {
        t_s: poses.iter().map(|p| p.t_s).collect(),
        p_m: poses.iter().map(|p| frame.attachment_in_base(p)).collect(),
    };
    let (offset_s, how) = match args.offset {
        Some(o) => (o, "given".to_string()),
        None => {
            let pipe = Pipeline::new(cfg.pipeline);
            let est = estimate_rows(&pipe, &rows);
            let mut log = MocapTrack::default();
            for (r, e) in rows.iter().zip(&est) {
                if let Ok(e) = e {
                    log.t_s.push(r.t_s);
                    log.p_m.push(e.position_m);
                }
            }
            let o = estimate_offset(&log, &truth, GRID_S, args.max_offset)
                .with_context(|| format!("aligning {} with {name}", args.log.display()))?;
            (
                o.offset_s,
                format!("estimated, correlation {:.4}", o.correlation),
            )
        }
    };
    let merged: Vec<LogRow> = rows
        .iter()
        .map(|r| LogRow {
            gt_m: truth
                .at(r.t_s - offset_s, args.max_gap)
                .map(|p| [p.x, p.y, p.z]),
            ..*r
        })
        .collect();
    let with_gt = merged.iter().filter(|r| r.gt_m.is_some()).count();
    if with_gt == 0 {
        anyhow::bail!(
            "no log row falls inside the mocap recording at offset {offset_s:.3} s: nothing written"
        );
    }
    let f = std::fs::File::create(&args.output)
        .with_context(|| format!("cannot create {}", args.output.display()))?;
    let mut w = LogWriter::with_columns(
        std::io::BufWriter::new(f),
        crate::cli::sim::has_base_attitude(&merged),
    )?;
    for r in &merged {
        w.write(r)?;
    }
    w.finish()
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    writeln!(
        out,
        "clock offset: t_log = t_mocap + {offset_s:.6} s ({how})\nground truth on {with_gt} of {} rows; wrote {}",
        merged.len(),
        args.output.display()
    )?;
    Ok(())
}
