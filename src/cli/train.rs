//! `tetherloc train`: logs → model file (progress bar, date stamped here, not in the pure
//! trainer). Putting a model into the pipeline for `evaluate` / `replay` is `gp::load`'s.

use crate::cli::progress::ProgressLine;
use crate::config::Config;
use crate::estimator::fused::Solver;
use crate::estimator::motion::{MAX_RATE_TIME_CONSTANT_S, RATE_TIME_CONSTANT_S};
use crate::estimator::pipeline::Pipeline;
use crate::flightlog::open_log;
use crate::gp::load::check_gravity_arg;
use crate::gp::model::InputKind;
use crate::gp::train::progress::{fraction_done, plan, PhasePlan};
use crate::gp::train::{self as gp_train, Event, Phase, TrainData, TrainOptions};
use crate::gp::KernelKind;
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
    /// The GP's inputs: `paper` (the paper's seven) or `motion` (with the tether's rates);
    /// default `[gp] inputs`, else `motion`. Recorded in the model file.
    #[arg(long, value_parser = ["paper", "motion"])]
    pub inputs: Option<String>,
    /// Time constant of the moving average the motion inputs' rates are made with (s,
    /// 0.05–60); recorded in the model, which is then always given rates made so.
    #[arg(long, default_value_t = RATE_TIME_CONSTANT_S, value_name = "S")]
    pub rate_time_constant: f64,
    /// Most training samples held in memory (160 bytes each; the default is about 320 MB):
    /// more is refused before training, naming the log where the cap was passed.
    #[arg(long, default_value_t = 2_000_000)]
    pub max_samples: usize,
    /// Base estimator whose residuals the model learns (overrides `[estimator] solver`;
    /// recorded in the model, which then corrects that estimator only).
    #[arg(long, value_parser = ["closed_form", "fused"])]
    pub solver: Option<String>,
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

/// What the progress line of `train` knows: the plan, the phase and its units done, the
/// latest bound per output, and when each phase began (s since the start).
struct Progress {
    line: ProgressLine,
    plan: Vec<PhasePlan>,
    flights: usize,
    phase: Phase,
    units: usize,
    elbos: [f64; 3],
    begins: Vec<(Phase, f64)>,
}

impl Progress {
    fn event(&mut self, ev: Event) {
        match ev {
            Event::Begin(p) => {
                self.begins.push((p, self.line.elapsed_s()));
                (self.phase, self.units) = (p, 0);
            }
            Event::Adam {
                output,
                elbo_per_sample,
            } => {
                self.units += 1;
                if let Some(e) = self.elbos.get_mut(output) {
                    *e = elbo_per_sample;
                }
            }
            Event::Unit(_) => self.units += 1,
            Event::Done => {
                let t = self.line.elapsed_s();
                self.begins.push((Phase::Covariance, t));
                return;
            }
        }
        let detail = match self.phase {
            Phase::Hyper => {
                let e = self.elbos.map(|e| {
                    if e.is_nan() {
                        "-".into()
                    } else {
                        format!("{e:.3}")
                    }
                });
                format!("ELBO/sample x {} y {} z {}", e[0], e[1], e[2])
            }
            Phase::HeldOut => format!("{}/{} flights", self.units, self.flights),
            _ => String::new(),
        };
        let fraction = fraction_done(&self.plan, self.phase, self.units);
        let phase = (self.phase.name(), self.phase.index(), Phase::ALL.len());
        self.line.update(phase, fraction, &detail);
    }

    /// Wall time of each phase that ran (s), from the begins and the end.
    fn phase_times(&self) -> Vec<(Phase, f64)> {
        self.begins
            .windows(2)
            .map(|w| (w[0].0, w[1].1 - w[0].1))
            .collect()
    }
}

/// Runs `train`.
pub fn run(args: &TrainArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    // The residuals of the configured estimator (or `--solver`'s): the model records it
    // and corrects that estimate only (`gp::load` refuses it for another).
    let mut params = cfg.pipeline;
    if let Some(name) = &args.solver {
        params.fusion.solver = Solver::parse(name).context("unknown --solver")?;
    }
    let mut pipe = Pipeline::new(params);
    let tau = args.rate_time_constant;
    if !(0.05..=MAX_RATE_TIME_CONSTANT_S).contains(&tau) {
        anyhow::bail!(
            "--rate-time-constant must be within 0.05–{MAX_RATE_TIME_CONSTANT_S} s, got {tau}"
        );
    }
    pipe.rate_time_constant_s = tau;
    let mut data = TrainData::default();
    let mut sources = Vec::new();
    let gravity_mps2 = args.gravity.unwrap_or(cfg.gp.gravity_mps2);
    check_gravity_arg(gravity_mps2)?;
    let t_logs = Instant::now();
    // The logs are streamed; the training data (160 bytes a sample) is what is held, at
    // most --max-samples of it.
    for path in &args.logs {
        let name = path
            .file_name()
            .map_or(path.display().to_string(), |n| n.to_string_lossy().into());
        data.start_flight(&name);
        for row in open_log(path)? {
            data.push_row(&row?, &pipe);
            if data.x.len() > args.max_samples {
                anyhow::bail!(
                    "{}: more than --max-samples {} training samples (with the logs before it); train on fewer or shorter logs, or raise --max-samples",
                    path.display(),
                    args.max_samples
                );
            }
        }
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
        inputs: match args.inputs.as_deref() {
            Some(s) => InputKind::parse(s).context("--inputs must be paper or motion")?,
            None => cfg.gp.inputs.unwrap_or_default(),
        },
        ..TrainOptions::default()
    };
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let logs_s = t_logs.elapsed().as_secs_f64();
    let state = std::sync::Mutex::new(Progress {
        line: ProgressLine::new(),
        plan: plan(data.x.len(), data.flights().len(), &opts),
        flights: data.flights().len(),
        phase: Phase::KMeans,
        units: 0,
        elbos: [f64::NAN; 3],
        begins: Vec::new(),
    });
    let file = gp_train::train(&data, &opts, &iso8601_utc(now), sources, &|ev| {
        if let Ok(mut p) = state.lock() {
            p.event(ev);
        }
    })?;
    let state = state
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a training thread panicked"))?;
    state.line.finish();
    let secs = state.line.elapsed_s();
    let text = serde_json::to_string(&file)?;
    std::fs::write(&args.output, &text)
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    writeln!(
        out,
        "trained on {} samples ({} logs) of the {} estimate's residuals, {} inducing points, {} epochs on a {}-sample subsample in {:.1} s",
        file.training.samples,
        args.logs.len(),
        params.fusion.solver.as_str(),
        file.training.inducing,
        file.training.epochs,
        file.training.batch,
        secs
    )?;
    let times = state
        .phase_times()
        .iter()
        .map(|(p, t)| format!("{} {t:.1} s", p.name()))
        .collect::<Vec<_>>()
        .join(", ");
    writeln!(out, "  time: reading the logs {logs_s:.1} s; {times}")?;
    writeln!(
        out,
        "  inputs: {} ({})",
        opts.inputs.as_str(),
        opts.inputs.names().join(", ")
    )?;
    if let Some(tau) = file.motion_rate_time_constant_s {
        writeln!(out, "  rates averaged over a time constant of {tau} s")?;
    }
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
        let regions = cal
            .region_shrinkage
            .iter()
            .enumerate()
            .map(|(r, k)| {
                let lo = if r == 0 {
                    0.0
                } else {
                    cal.coverage_edges[r - 1]
                };
                match cal.coverage_edges.get(r) {
                    Some(hi) => format!("ρ {lo}–{hi}: {k:.2}"),
                    None => format!("ρ > {lo}: {k:.2}"),
                }
            })
            .collect::<Vec<_>>()
            .join(", ");
        writeln!(
            out,
            "leave-one-flight-out calibration (gravity {} m/s²): shrinkage per coverage region {}",
            gravity_mps2, regions
        )?;
        if let Some(g) = cal.covariance_scale {
            writeln!(out, "  GP covariance scale (held-out mean NEES 3): {g:.3}")?;
        }
        let line = |e: &crate::gp::model::LengthErrorFile| {
            format!("{:.4} m + {:.4} m/m", e.floor_m, e.per_length)
        };
        let mut error_term = |what: &str, m: &crate::gp::model::ModelErrorFile| {
            if let Some(p) = &m.plane {
                writeln!(
                    out,
                    "  {what} (per axis of the tether's plane, 95 % of each axis inside ±1.96σ): lateral {}, radial {}, vertical {}",
                    line(&p.lateral),
                    line(&p.radial),
                    line(&p.vertical)
                )?;
            }
            writeln!(
                out,
                "  {what}, isotropic (mean NEES 3{}): {:.4} m + {:.4} m/m per axis",
                if m.plane.is_some() { ", not used" } else { "" },
                m.floor_m,
                m.per_length
            )
        };
        if let Some(m) = &cal.model_error {
            error_term("catenary model error, training residuals", m)?;
        }
        if let Some(m) = &cal.gp_error {
            error_term("GP residual error, held-out corrected samples", m)?;
        }
        if let Some(a) = cal.gp_error_share_of_correction {
            writeln!(
                out,
                "  GP error as a share of the applied correction (held-out likelihood): {a:.1}"
            )?;
        }
        writeln!(
            out,
            "  {:<36} {:>7} {:>10} {:>10} {:>8} {:>7} {:>6} {:>7} {:>7} {:>7} {:>7}",
            "held-out flight",
            "samples",
            "cat_rmse_m",
            "gp_rmse_m",
            "change",
            "best_k",
            "lambda",
            "cat_in95",
            "cat_nees",
            "gp_in95",
            "gp_nees"
        )?;
        let opt = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
        for f in &cal.flights {
            writeln!(
                out,
                "  {:<36} {:>7} {:>10.4} {:>10.4} {:>+7.1}% {:>7} {:>6.3} {:>8} {:>8} {:>7} {:>7}",
                f.source,
                f.samples,
                f.catenary_rmse_m,
                f.gp_rmse_m,
                100.0 * (f.gp_rmse_m / f.catenary_rmse_m - 1.0),
                opt(f.best_shrinkage, 3),
                f.lambda_mean,
                opt(f.catenary_in95, 3),
                opt(f.catenary_nees, 2),
                opt(f.gp_in95, 3),
                opt(f.gp_nees, 2),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_counts_units_per_phase_and_times_every_phase() {
        let opts = TrainOptions::default();
        let mut p = Progress {
            line: ProgressLine::new(),
            plan: plan(10_000, 2, &opts),
            flights: 2,
            phase: Phase::KMeans,
            units: 0,
            elbos: [f64::NAN; 3],
            begins: Vec::new(),
        };
        p.event(Event::Begin(Phase::KMeans));
        p.event(Event::Begin(Phase::Hyper));
        for output in [0, 1, 2, 0] {
            p.event(Event::Adam {
                output,
                elbo_per_sample: -0.5 - output as f64,
            });
        }
        assert_eq!((p.phase, p.units), (Phase::Hyper, 4));
        assert_eq!(p.elbos, [-0.5, -1.5, -2.5]);
        p.event(Event::Begin(Phase::Posterior));
        assert_eq!(p.units, 0, "a phase starts at zero");
        p.event(Event::Unit(Phase::Posterior));
        p.event(Event::Begin(Phase::HeldOut));
        p.event(Event::Unit(Phase::HeldOut));
        p.event(Event::Unit(Phase::HeldOut));
        p.event(Event::Begin(Phase::Covariance));
        p.event(Event::Done);
        let times = p.phase_times();
        let phases: Vec<Phase> = times.iter().map(|(ph, _)| *ph).collect();
        assert_eq!(phases, Phase::ALL.to_vec());
        assert!(times.iter().all(|(_, t)| *t >= 0.0));
    }

    #[test]
    fn iso_dates() {
        assert_eq!(iso8601_utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(iso8601_utc(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(iso8601_utc(1_796_400_000 + 3661), "2026-12-04T17:01:01Z");
    }
}
