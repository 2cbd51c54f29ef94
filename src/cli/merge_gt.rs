//! `tetherloc merge-gt LOG.csv MOCAP.csv -o OUT.csv`: adds motion-capture ground truth to
//! a recorded flight log. The mocap poses are moved to the tether attachment point in the
//! base frame (`[mocap]`'s frame, or `--attach`, `--base-origin`, `--base-yaw-deg`), the clock offset between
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
    /// The tether attachment point in the tracked body's frame (m) [default: `[mocap]
    /// attach_body_m`].
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], allow_negative_numbers = true)]
    pub attach: Option<Vec<f64>>,
    /// The base frame's origin (the tether exit point) in the mocap frame (m) [default:
    /// `[mocap] base_origin_m`].
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], allow_negative_numbers = true)]
    pub base_origin: Option<Vec<f64>>,
    /// The base frame's x axis, counter-clockwise from the mocap x axis seen from above (°)
    /// [default: `[mocap] base_yaw_deg`].
    #[arg(long, allow_negative_numbers = true)]
    pub base_yaw_deg: Option<f64>,
    /// Use this clock offset (`t_log = t_mocap + S`) instead of estimating it.
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub offset: Option<f64>,
    /// Search the offset within ±S of the one that lines up the recordings' starts.
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub max_offset: f64,
    /// Leave a row without truth when the mocap poses around it are further apart (s)
    /// (a tracking dropout) [default: `[mocap] max_age_ms`, 0.05 s as shipped].
    #[arg(long, value_name = "S")]
    pub max_gap: Option<f64>,
}

/// Grid of the cross-correlation (s).
const GRID_S: f64 = 0.01;

/// Runs `tetherloc merge-gt`.
pub fn run(args: &MergeGtArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    let max_gap = args.max_gap.unwrap_or(cfg.mocap.max_age_s);
    for (name, v) in [("--max-offset", args.max_offset), ("--max-gap", max_gap)] {
        if !(v.is_finite() && v > 0.0 && v <= 3600.0) {
            anyhow::bail!("{name} must be > 0 and ≤ 3600 s, got {v}");
        }
    }
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let flags = [
        args.attach.as_deref(),
        args.base_origin.as_deref(),
        args.base_yaw_deg.as_ref().map(std::slice::from_ref),
        args.offset.as_ref().map(std::slice::from_ref),
    ];
    if !flags.into_iter().flatten().all(finite) {
        anyhow::bail!(
            "--attach, --base-origin, --base-yaw-deg and --offset must be finite numbers"
        );
    }
    // The configuration's `[mocap]` frame (the live path's too), each part replaced by
    // its flag when given.
    let v3 = |v: &[f64]| Vector3::new(v[0], v[1], v[2]);
    let c = cfg.mocap.frame;
    let frame = MocapFrame {
        base_origin_m: args.base_origin.as_deref().map_or(c.base_origin_m, v3),
        base_yaw_rad: args.base_yaw_deg.map_or(c.base_yaw_rad, f64::to_radians),
        attach_body_m: args.attach.as_deref().map_or(c.attach_body_m, v3),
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
            gt_m: truth.at(r.t_s - offset_s, max_gap).map(|p| [p.x, p.y, p.z]),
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
