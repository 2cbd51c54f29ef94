//! `tetherloc bench replay`: replay of a synthetic log end to end (read, parse,
//! estimate, write CSV), in process and as a child `tetherloc replay` process, against
//! just reading the file's bytes, measured in the same run.

use super::catenary::measurements;
use super::timing::time;
use crate::cli::replay::{estimate_rows, write_replay};
use crate::estimator::catenary;
use crate::estimator::frames::Gimbal;
use crate::estimator::pipeline::{Pipeline, PipelineParams};
use crate::flightlog::{read_log, LogRow, LogWriter};
use anyhow::{Context, Result};
use nalgebra::UnitQuaternion;
use std::hint::black_box;
use std::io::Write;

/// Options of `tetherloc bench replay`.
#[derive(Debug, clap::Args)]
pub struct ReplayBenchArgs {
    /// Rows of the log.
    #[arg(long, default_value_t = 150_000)]
    pub rows: usize,
    /// Repetitions; the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
}

/// Writes a synthetic log with `rows` rows: half with `beta_d`, half with gimbal +
/// attitude (so the replay exercises attitude compensation), all with ground truth.
fn write_bench_log(path: &std::path::Path, rows: usize) -> Result<()> {
    let f =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut w = LogWriter::new(std::io::BufWriter::new(f))?;
    for (i, m) in measurements(rows, false).iter().enumerate() {
        let p = catenary::position(m);
        let (gimbal, q_wxyz, beta_d_rad) = if i % 2 == 0 {
            let q = UnitQuaternion::from_euler_angles(0.05, -0.03, 0.001 * i as f64);
            let t = crate::estimator::frames::tangent_from_angles(m.alpha_o_rad, m.beta_d_rad);
            let (a, b) = crate::estimator::frames::gimbal_from_tangent(&t, &q);
            (
                Some(Gimbal { a_rad: a, b_rad: b }),
                Some([q.w, q.i, q.j, q.k]),
                None,
            )
        } else {
            (None, None, Some(m.beta_d_rad))
        };
        w.write(&LogRow {
            t_s: 0.02 * i as f64,
            alpha_o_rad: m.alpha_o_rad,
            beta_o_rad: m.beta_o_rad,
            beta_d_rad,
            gimbal,
            q_wxyz,
            length_m: m.length_m,
            tension_n: Some(3.5),
            gt_m: Some([p.x + 0.01, p.y, p.z]),
            base_attitude: None,
        })?;
    }
    w.finish()?.flush()?;
    Ok(())
}

/// Runs the benchmark and prints the figures.
pub fn run(args: &ReplayBenchArgs, out: &mut dyn Write) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("tetherloc-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let log = dir.join("bench.csv");
    let outp = dir.join("replay.csv");
    write_bench_log(&log, args.rows)?;
    let pipe = Pipeline::new(PipelineParams::default());
    let raw = time(args.repeat, || {
        black_box(std::fs::read(&log).map(|b| b.len()).unwrap_or(0));
    });
    let mut failure = None;
    let in_process = time(args.repeat, || {
        let r = (|| -> Result<()> {
            let rows = read_log(&log)?;
            let est = estimate_rows(&pipe, &rows);
            let mut w = std::io::BufWriter::with_capacity(1 << 16, std::fs::File::create(&outp)?);
            write_replay(&rows, &est, &mut w)?;
            w.flush()?;
            Ok(())
        })();
        if let Err(e) = r {
            failure = Some(e);
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    let exe = std::env::current_exe()?;
    let mut child_failure = None;
    let child = time(args.repeat, || {
        let st = std::process::Command::new(&exe)
            .arg("replay")
            .arg(&log)
            .arg("-o")
            .arg(&outp)
            .status();
        if !matches!(st, Ok(s) if s.success()) {
            child_failure = Some(format!("{st:?}"));
        }
    });
    if let Some(e) = child_failure {
        anyhow::bail!("child replay failed: {e}");
    }
    let bytes = std::fs::metadata(&log)?.len();
    writeln!(
        out,
        "replay of a {}-row log ({:.1} MB), median of {}:",
        args.rows,
        bytes as f64 / 1e6,
        args.repeat
    )?;
    writeln!(
        out,
        "  in process (read+parse+estimate+write) {:8.3} s",
        in_process.as_secs_f64()
    )?;
    writeln!(
        out,
        "  `tetherloc replay` child process       {:8.3} s",
        child.as_secs_f64()
    )?;
    writeln!(
        out,
        "  baseline: read the file's bytes        {:8.3} s",
        raw.as_secs_f64()
    )?;
    writeln!(
        out,
        "  ratio child / baseline                 {:8.1}",
        child.as_secs_f64() / raw.as_secs_f64()
    )?;
    writeln!(
        out,
        "  throughput (child)                     {:8.0} rows/s",
        args.rows as f64 / child.as_secs_f64()
    )?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
