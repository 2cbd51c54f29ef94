//! The `tetherloc` binary: parses the command line, sets up tracing, loads the
//! configuration and hands over to the subcommand in `tetherloc::cli`. Errors are printed
//! once, as one line.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use tetherloc::cli;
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
    /// The daemon: sensors (or --sim / --replay) → estimator → PX4 over MAVLink (or --dry-run).
    Run(cli::run::RunArgs),
    /// Close the loop on PX4 SITL: its true state moves the simulated tether, the daemon's
    /// estimate goes back as VISION_POSITION_ESTIMATE.
    Sitl(cli::sitl::SitlArgs),
    /// Solve one measurement: position and covariance in the base frame.
    Solve(cli::solve::SolveArgs),
    /// Run the pipeline over a flight log, one output row per sample.
    Replay(cli::replay::ReplayArgs),
    /// Accuracy and covariance consistency against ground truth.
    Evaluate(cli::evaluate::EvaluateArgs),
    /// Train the residual GP on flight logs with ground truth.
    Train(cli::train::TrainArgs),
    /// Add motion-capture ground truth to a flight log (clock offset estimated).
    MergeGt(cli::merge_gt::MergeGtArgs),
    /// Simulate a tethered flight, or the paper's campaign.
    Sim(cli::sim::SimArgs),
    /// The raw counts of the ADC and the TMS live, and a guided calibration of each
    /// sensor, written as a configuration fragment.
    Calibrate(cli::calibrate::CalibrateArgs),
    /// The calibrated readings and a solved position live (a bench check).
    Check(cli::check::CheckArgs),
    /// Time a part against a baseline measured in the same run
    /// (catenary, replay, gp, daemon, sim).
    Bench(cli::bench::BenchArgs),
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
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match &cli.command {
        Command::Run(a) => {
            drop(out);
            cli::run::run(a, cfg)?;
            Ok(())
        }
        Command::Sitl(a) => {
            drop(out);
            cli::sitl::run(a, cfg)?;
            Ok(())
        }
        Command::Solve(a) => cli::solve::run(a, &cfg, &mut out),
        Command::Replay(a) => cli::replay::run(a, &cfg, &mut out),
        Command::Evaluate(a) => cli::evaluate::run(a, &cfg, &mut out),
        Command::Train(a) => cli::train::run(a, &cfg, &mut out),
        Command::MergeGt(a) => cli::merge_gt::run(a, &cfg, &mut out),
        Command::Sim(a) => cli::sim::run(a, &cfg.sim, &mut out),
        Command::Calibrate(a) => cli::calibrate::run(a, &cfg, &mut out),
        Command::Check(a) => cli::check::run(a, &cfg, &mut out),
        Command::Bench(a) => cli::bench::run(a, &cfg, &mut out),
    }
}

/// The error and its causes on one line, each cause once: many library errors already
/// print their cause (`file: No such file or directory`), which anyhow's `{:#}` would
/// repeat.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let c = cause.to_string();
        if line.ends_with(&c) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&c);
    }
    line
}

/// Whether the error is a closed standard output (`tetherloc replay LOG | head`): the
/// reader has all it wanted, which is no failure.
fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

fn main() -> ExitCode {
    // Into the journal: plain, priority-prefixed, no timestamp (cli::logging).
    let journal = cli::logging::stderr_is_journal();
    let builder = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        // Colour only on a terminal: the journal (and any log file) gets plain text.
        .with_ansi(!journal && std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        );
    if journal {
        builder
            .event_format(cli::logging::JournalFormat(
                tracing_subscriber::fmt::format().without_time(),
            ))
            .init();
    } else {
        builder.init();
    }
    let cli = Cli::parse();
    let is_run = matches!(cli.command, Command::Run(_) | Command::Sitl(_));
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!(
                "{}tetherloc: error: {}",
                cli::logging::line_prefix(journal, &tracing::Level::ERROR),
                one_line(&e)
            );
            if is_run && is_config_error(&e) {
                ExitCode::from(EX_CONFIG)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
