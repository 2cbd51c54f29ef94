//! The GP's command-line side: `tetherloc train` (logs → model file, progress bar, date
//! stamped here, not in the pure trainer) and `tetherloc bench-gp` (prediction time
//! against the naive per-sample triangular solve, and model load time). Putting a model
//! into the pipeline for `evaluate` / `replay` is `gp::load`'s.

use crate::config::Config;
use crate::estimator::pipeline::Pipeline;
use crate::flightlog::read_log;
use crate::gp::load::check_gravity_arg;
use crate::gp::train::{self as gp_train, TrainData, TrainOptions};
use crate::gp::{self, GpModel, KernelKind, INPUT_DIM};
use anyhow::{Context, Result};
use std::io::Write;
use std::path::PathBuf;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// Kernel choice on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KernelArg {
    /// ARD squared exponential.
    Se,
    /// ARD Matérn 5/2.
    Matern52,
}

impl From<KernelArg> for KernelKind {
    fn from(k: KernelArg) -> Self {
        match k {
            KernelArg::Se => KernelKind::Se,
            KernelArg::Matern52 => KernelKind::Matern52,
        }
    }
}

/// `tetherloc train`: fit the residual GP on flight logs with ground truth.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Flight logs (format v1) with ground truth.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// Output model file (JSON, format documented in `gp.rs`).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Inducing points per output.
    #[arg(long, default_value_t = 300)]
    pub inducing: usize,
    /// Adam steps (each one pass over the hyper-parameter subsample).
    #[arg(long, default_value_t = 300)]
    pub epochs: usize,
    /// Size of the seeded subsample the hyper-parameters are fitted on.
    #[arg(long, default_value_t = 5000)]
    pub batch: usize,
    /// RNG seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Kernel family.
    #[arg(long, value_enum, default_value_t = KernelArg::Matern52)]
    pub kernel: KernelArg,
    /// Adam learning rate.
    #[arg(long, default_value_t = 0.02)]
    pub lr: f64,
    /// Gravity the training flights were flown at (m/s²), stored in the model; default
    /// `[gp] gravity_mps2` (9.81).
    #[arg(long)]
    pub gravity: Option<f64>,
}

/// UTC `YYYY-MM-DDTHH:MM:SSZ` of a Unix time (civil-from-days, no time-zone database).
pub fn iso8601_utc(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let sod = unix_s % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        sod / 3600,
        (sod / 60) % 60,
        sod % 60
    )
}

/// Runs `train`.
pub fn train(args: &TrainArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    let pipe = Pipeline::new(cfg.pipeline);
    let mut data = TrainData::default();
    let mut sources = Vec::new();
    let gravity_mps2 = args.gravity.unwrap_or(cfg.gp.gravity_mps2);
    check_gravity_arg(gravity_mps2)?;
    for path in &args.logs {
        let rows = read_log(path)?;
        let name = path
            .file_name()
            .map_or(path.display().to_string(), |n| n.to_string_lossy().into());
        data.extend_from_log(&name, &rows, &pipe);
        sources.push(name);
    }
    let opts = TrainOptions {
        inducing: args.inducing,
        epochs: args.epochs,
        batch: args.batch,
        seed: args.seed,
        kernel: args.kernel.into(),
        learning_rate: args.lr,
        gate: cfg.gp.gate,
        gravity_mps2,
        ..TrainOptions::default()
    };
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let bar = indicatif::ProgressBar::new((3 * args.epochs) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} steps  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let elbos = std::sync::Mutex::new([f64::NAN; 3]);
    let t0 = Instant::now();
    let file = gp_train::train(&data, &opts, &iso8601_utc(now), sources, &|j, _step, f| {
        bar.inc(1);
        if let Ok(mut e) = elbos.lock() {
            e[j] = f;
            bar.set_message(format!(
                "ELBO/sample x {:.3} y {:.3} z {:.3}",
                e[0], e[1], e[2]
            ));
        }
    })?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    let text = serde_json::to_string(&file)?;
    std::fs::write(&args.output, &text)
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    writeln!(
        out,
        "trained on {} samples ({} logs), {} inducing points, {} epochs on a {}-sample subsample in {:.1} s",
        file.training.samples,
        args.logs.len(),
        file.training.inducing,
        file.training.epochs,
        file.training.batch,
        secs
    )?;
    writeln!(
        out,
        "final ELBO (all data, sum of 3 outputs): {:.1}  data hash {}",
        file.training.final_elbo, file.training.data_hash
    )?;
    for o in &file.outputs {
        writeln!(
            out,
            "  {}: s² {:.3}  noise {:.4} ({:.4} m)  ℓ [{}]",
            o.name,
            o.variance,
            o.noise_variance,
            o.noise_variance.sqrt() * o.output_scale,
            o.lengthscales
                .iter()
                .map(|l| format!("{l:.2}"))
                .collect::<Vec<_>>()
                .join(" ")
        )?;
    }
    if let Some(cal) = &file.calibration {
        writeln!(
            out,
            "leave-one-flight-out calibration (gravity {} m/s²): shrinkage {:.3}",
            gravity_mps2, cal.shrinkage
        )?;
        writeln!(
            out,
            "  {:<36} {:>7} {:>10} {:>10} {:>8} {:>7} {:>6}",
            "held-out flight", "samples", "cat_rmse_m", "gp_rmse_m", "change", "best_k", "lambda"
        )?;
        for f in &cal.flights {
            writeln!(
                out,
                "  {:<36} {:>7} {:>10.4} {:>10.4} {:>+7.1}% {:>7} {:>6.3}",
                f.source,
                f.samples,
                f.catenary_rmse_m,
                f.gp_rmse_m,
                100.0 * (f.gp_rmse_m / f.catenary_rmse_m - 1.0),
                f.best_shrinkage
                    .map_or("-".to_string(), |k| format!("{k:.3}")),
                f.lambda_mean
            )?;
        }
    }
    writeln!(
        out,
        "wrote {} ({} bytes)",
        args.output.display(),
        text.len()
    )?;
    Ok(())
}

/// `tetherloc bench-gp`: prediction and load time.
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
}

/// Runs `bench-gp`.
pub fn bench_gp(args: &BenchGpArgs, out: &mut dyn Write) -> Result<()> {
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
    let model = model.expect("loaded at least once");
    let f = &model.file;
    // Inputs spread around the normalisation centre (±2 sd).
    let xs: Vec<[f64; INPUT_DIM]> = (0..args.samples.max(1))
        .map(|i| {
            std::array::from_fn(|d| {
                let t = ((i * 7919 + d * 104_729) % 1000) as f64 / 1000.0;
                f.input_mean[d] + (4.0 * t - 2.0) * f.input_scale[d]
            })
        })
        .collect();
    let time = |fun: &dyn Fn(&[f64; INPUT_DIM]) -> gp::Prediction| -> (f64, f64) {
        let t = Instant::now();
        let mut acc = 0.0;
        for x in &xs {
            let p = fun(x);
            acc += p.mean_m.sum() + p.var_m2.sum();
        }
        (t.elapsed().as_secs_f64() * 1e6 / xs.len() as f64, acc)
    };
    let _ = time(&|x| model.predict(x)); // warm-up
    let (fast_us, a) = time(&|x| model.predict(x));
    let (naive_us, b) = time(&|x| model.predict_naive(x));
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
        "model: {} inducing points x 3 outputs, {} inputs, {} KiB JSON",
        model.inducing(0),
        INPUT_DIM,
        text.len() / 1024
    )?;
    writeln!(
        out,
        "load (parse + validate + factorise): {load_ms:.1} ms, of which JSON parsing {parse_ms:.1} ms"
    )?;
    writeln!(
        out,
        "predict mean+variance, 3 outputs: fast {fast_us:.2} us/sample, naive (per-sample triangular solve) {naive_us:.2} us/sample, speed-up x{:.1}",
        naive_us / fast_us
    )?;
    writeln!(
        out,
        "  of which kernel vectors + mean: {mean_us:.2} us/sample, variance quadratic forms: {:.2} us/sample",
        fast_us - mean_us
    )?;
    writeln!(
        out,
        "agreement fast vs naive: max relative difference {max_rel:.1e} (checksums {a:.6e} / {b:.6e})"
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso_dates() {
        assert_eq!(iso8601_utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(iso8601_utc(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(iso8601_utc(1_796_400_000 + 3661), "2026-12-04T17:01:01Z");
    }
}
