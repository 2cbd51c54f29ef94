//! `tetherloc bench gp`: GP prediction (the CPU's fastest path, or with `--portable` the
//! portable one, against the naive per-sample triangular solve, the other path and the
//! portable path's earlier versions, measured in the same run) and model loading.

use crate::gp::{self, GpModel, KernelKind, INPUT_DIM};
use anyhow::{Context, Result};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `tetherloc bench gp`.
#[derive(Debug, clap::Args)]
pub struct BenchGpArgs {
    /// Model to time (default: a synthetic model with `--inducing` points).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Inducing points of the synthetic model.
    #[arg(long, default_value_t = 300)]
    pub inducing: usize,
    /// Predictions per timing.
    #[arg(long, default_value_t = 20_000)]
    pub samples: usize,
    /// Force the portable path (no intrinsics; what an ARM companion computer runs) for
    /// the whole prediction, even on a CPU with AVX2/FMA: the headline figures and their
    /// split are then the portable path's, the AVX2/FMA path a comparison line.
    #[arg(long)]
    pub portable: bool,
}

/// This thread's CPU time (s).
fn thread_cpu_s() -> f64 {
    super::timing::thread_cpu().as_secs_f64()
}

/// Runs the benchmark and prints the figures.
pub fn run(args: &BenchGpArgs, out: &mut dyn Write) -> Result<()> {
    let text = match &args.model {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?
        }
        None => {
            serde_json::to_string(&gp::synthetic_model(args.inducing, 7, KernelKind::Matern52))?
        }
    };
    let loads = 5;
    let t0 = Instant::now();
    let mut model: Option<GpModel> = None;
    for _ in 0..loads {
        model = Some(GpModel::from_json(&text, "bench")?);
    }
    let load_ms = t0.elapsed().as_secs_f64() * 1e3 / loads as f64;
    let t1 = Instant::now();
    for _ in 0..loads {
        let f: gp::ModelFile = serde_json::from_str(&text)?;
        std::hint::black_box(&f);
    }
    let parse_ms = t1.elapsed().as_secs_f64() * 1e3 / loads as f64;
    let mut model = model.expect("loaded at least once");
    if args.portable {
        model.set_path(gp::PredictPath::Portable);
    }
    let path = model.path().name();
    // The other path, for comparison: the AVX2/FMA one when the portable one is forced.
    let mut native = model.clone();
    native.set_path(gp::PredictPath::Native);
    let f = &model.file;
    // Inputs spread around the normalisation centre (±2 sd); the rates a paper model does
    // not take spread over ±0.2 (it ignores them).
    let xs: Vec<[f64; INPUT_DIM]> = (0..args.samples.max(1))
        .map(|i| {
            std::array::from_fn(|d| {
                let t = ((i * 7919 + d * 104_729) % 1000) as f64 / 1000.0;
                let (mean, scale) = match (f.input_mean.get(d), f.input_scale.get(d)) {
                    (Some(m), Some(s)) => (*m, *s),
                    _ => (0.0, 0.1),
                };
                mean + (4.0 * t - 2.0) * scale
            })
        })
        .collect();
    // Per prediction (µs of this thread's CPU time, so that time the scheduler gives to
    // other processes on a shared machine is not counted): the best of five batches of the
    // inputs, the least disturbed one (caches shared with other processes still are).
    let time = |fun: &dyn Fn(&[f64; INPUT_DIM]) -> gp::Prediction| -> (f64, f64) {
        let mut best = f64::INFINITY;
        let mut acc = 0.0;
        for batch in xs.chunks(xs.len().div_ceil(5)) {
            let t = thread_cpu_s();
            for x in batch {
                let p = fun(x);
                acc += p.mean_m.sum() + p.var_m2.sum();
            }
            best = best.min((thread_cpu_s() - t) * 1e6 / batch.len() as f64);
        }
        (best, acc)
    };
    let _ = time(&|x| model.predict(x)); // warm-up
    let (fast_us, a) = time(&|x| model.predict(x));
    let (naive_us, b) = time(&|x| model.predict_naive(x));
    // The other path: the AVX2/FMA one (--portable), or the portable one.
    let (other_us, _) = if args.portable {
        time(&|x| native.predict(x))
    } else {
        time(&|x| model.predict_portable(x))
    };
    let portable_us = if args.portable { fast_us } else { other_us };
    let (by4_us, _) = time(&|x| model.predict_portable_by4(x));
    let (scalar_us, _) = time(&|x| model.predict_portable_scalar(x));
    let (mean_us, _) = time(&|x| gp::Prediction {
        mean_m: model.predict_mean(x),
        var_m2: nalgebra::Vector3::zeros(),
        coverage: 0.0,
    });
    let mut max_rel = 0.0f64;
    for x in xs.iter().take(1000) {
        let (p, q) = (model.predict(x), model.predict_naive(x));
        for j in 0..3 {
            max_rel = max_rel.max((p.mean_m[j] - q.mean_m[j]).abs() / q.mean_m[j].abs().max(1e-9));
            max_rel = max_rel.max((p.var_m2[j] - q.var_m2[j]).abs() / q.var_m2[j].abs().max(1e-12));
        }
    }
    writeln!(
        out,
        "model: {} inducing points x 3 outputs, {} inputs (\"{}\"), {} KiB JSON",
        model.inducing(0),
        model.inputs().dim(),
        model.inputs().as_str(),
        text.len() / 1024
    )?;
    writeln!(
        out,
        "load (parse + validate + factorise): {load_ms:.1} ms, of which JSON parsing {parse_ms:.1} ms"
    )?;
    writeln!(
        out,
        "predict mean+variance, 3 outputs, {path} path{} (thread CPU time, best of 5 batches): {fast_us:.2} us/sample, naive (per-sample triangular solve) {naive_us:.2} us/sample, speed-up x{:.1}",
        if args.portable { " (forced by --portable)" } else { "" },
        naive_us / fast_us
    )?;
    writeln!(
        out,
        "  of which kernel vectors + mean: {mean_us:.2} us/sample, variance quadratic forms: {:.2} us/sample",
        fast_us - mean_us
    )?;
    if args.portable {
        writeln!(
            out,
            "  {} path, same run: {other_us:.2} us/sample, the portable path is x{:.2} its time",
            native.path().name(),
            fast_us / other_us
        )?;
    } else {
        writeln!(
            out,
            "  portable path (no intrinsics: what an ARM companion computer runs; --portable times it alone): {portable_us:.2} us/sample, x{:.2} the {path} path, speed-up x{:.1} over naive",
            other_us / fast_us,
            naive_us / other_us
        )?;
    }
    writeln!(
        out,
        "  portable path, previous version (kernel vector 4 inducing points at a time, not 8): {by4_us:.2} us/sample, the portable path is x{:.2} faster",
        by4_us / portable_us
    )?;
    writeln!(
        out,
        "  portable path before vectorising (scalar exp, one add chain per row): {scalar_us:.2} us/sample, the portable path is x{:.2} faster",
        scalar_us / portable_us
    )?;
    writeln!(
        out,
        "agreement {path} path vs naive: max relative difference {max_rel:.1e} (checksums {a:.6e} / {b:.6e})"
    )?;
    Ok(())
}
