//! `tetherloc bench-daemon`: the daemon's latency, memory and CPU against a mock autopilot
//! on loopback (placeholder).

use crate::config::Config;
use std::io::Write;

/// Options of `bench-daemon`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchDaemonArgs {
    /// Seconds per measurement.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
}

/// Runs the benchmark.
pub fn run(_args: &BenchDaemonArgs, _cfg: &Config, out: &mut dyn Write) -> anyhow::Result<()> {
    writeln!(out, "not yet")?;
    Ok(())
}
