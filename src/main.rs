//! The `tetherloc` binary: parses the command line, sets up tracing, loads the
//! configuration and hands over to the library. Errors are printed once, as one line.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use tetherloc::cli::offline;
use tetherloc::config::Config;

#[derive(Debug, Parser)]
#[command(
    name = "tetherloc",
    version,
    about = "Tether-based localisation of a tethered drone for PX4"
)]
struct Cli {
    /// Configuration file (default: built-in defaults, identical to the shipped config.toml).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Solve one measurement: position and covariance in the base frame.
    Solve(offline::SolveArgs),
    /// Run the pipeline over a flight log, one output row per sample.
    Replay(offline::ReplayArgs),
    /// Accuracy and covariance consistency against ground truth.
    Evaluate(offline::EvaluateArgs),
    /// Train the residual GP on flight logs with ground truth.
    Train(tetherloc::cli::train::TrainArgs),
    /// Time GP prediction (fast vs naive) and model loading.
    BenchGp(tetherloc::cli::train::BenchGpArgs),
    /// Time the estimator (per sample, and a 150 000-row replay) against baselines.
    Bench(tetherloc::cli::bench::catenary::BenchArgs),
    /// The daemon: sensors (or --sim / --replay) → estimator → PX4 over MAVLink (or --dry-run).
    Run(tetherloc::cli::run::RunArgs),
    /// Benchmark the daemon against a mock autopilot: latency, memory, CPU.
    BenchDaemon(tetherloc::cli::bench::daemon::BenchDaemonArgs),
    /// Simulate a tethered flight (or the paper's campaign, or time the simulator).
    Sim(tetherloc::cli::sim::SimArgs),
    /// Close the loop on PX4 SITL: its true state moves the simulated tether, the daemon's
    /// estimate goes back as VISION_POSITION_ESTIMATE.
    Sitl(tetherloc::cli::sitl::SitlArgs),
}

/// sysexits.h EX_CONFIG: `tetherloc run` exits with it on a configuration error, so
/// systemd (RestartPreventExitStatus=78) does not restart a daemon that cannot work.
const EX_CONFIG: u8 = 78;

fn is_config_error(e: &anyhow::Error) -> bool {
    e.downcast_ref::<tetherloc::config::ConfigError>().is_some()
        || e.downcast_ref::<tetherloc::daemon::DaemonError>()
            .is_some_and(|d| d.is_config())
}

fn run(cli: Cli) -> Result<()> {
    let cfg = match &cli.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    if let Command::Run(a) = &cli.command {
        tetherloc::cli::run::run(a, cfg)?;
        return Ok(());
    }
    if let Command::Sitl(a) = &cli.command {
        tetherloc::cli::sitl::run(a, cfg)?;
        return Ok(());
    }
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match &cli.command {
        Command::Solve(a) => offline::solve(a, &cfg, &mut out),
        Command::Replay(a) => offline::replay(
            a,
            &tetherloc::cli::train::pipeline_with_model(&cfg, a.model.as_deref(), a.gravity)?,
            &mut out,
        ),
        Command::Evaluate(a) => offline::evaluate(
            a,
            &tetherloc::cli::train::pipeline_with_model(&cfg, a.model.as_deref(), a.gravity)?,
            &mut out,
        ),
        Command::Train(a) => tetherloc::cli::train::train(a, &cfg, &mut out),
        Command::BenchGp(a) => tetherloc::cli::train::bench_gp(a, &mut out),
        Command::Bench(a) => tetherloc::cli::bench::catenary::run(a, &mut out),
        Command::Run(_) | Command::Sitl(_) => unreachable!("handled above"),
        Command::BenchDaemon(a) => tetherloc::cli::bench::daemon::run(a, &cfg, &mut out),
        Command::Sim(a) => tetherloc::cli::sim::run(a, &cfg.sim, &mut out),
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let cli = Cli::parse();
    let is_run = matches!(cli.command, Command::Run(_) | Command::Sitl(_));
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tetherloc: error: {e:#}");
            if is_run && is_config_error(&e) {
                ExitCode::from(EX_CONFIG)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
