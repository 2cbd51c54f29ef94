//! `tetherloc bench TARGET`: one subcommand for every benchmark; each prints its figures
//! beside a baseline measured in the same run, and none asserts a timing.

pub mod catenary;
pub mod daemon;
pub mod gp;
pub mod replay;
pub mod sim;
pub mod timing;

use crate::config::Config;
use anyhow::Result;
use std::io::Write;

/// `tetherloc bench` options: what to time.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// The benchmark.
    #[command(subcommand)]
    pub target: Target,
}

/// The benchmarks.
#[derive(Debug, clap::Subcommand)]
pub enum Target {
    /// Solve + Jacobian + covariance per sample, against the paper's formula.
    Catenary(catenary::CatenaryArgs),
    /// Replay of a synthetic log end to end, against reading its bytes.
    Replay(replay::ReplayBenchArgs),
    /// GP prediction (fast vs naive) and model loading.
    Gp(gp::BenchGpArgs),
    /// The daemon against a mock autopilot: latency, memory, CPU.
    Daemon(daemon::BenchDaemonArgs),
    /// The simulator's speed against real time (a 3-minute flight).
    Sim,
}

/// Runs the chosen benchmark.
pub fn run(args: &BenchArgs, cfg: &Config, out: &mut dyn Write) -> Result<()> {
    match &args.target {
        Target::Catenary(a) => catenary::run(a, out),
        Target::Replay(a) => replay::run(a, out),
        Target::Gp(a) => gp::run(a, out),
        Target::Daemon(a) => daemon::run(a, cfg, out),
        Target::Sim => sim::run(&cfg.sim, out),
    }
}
