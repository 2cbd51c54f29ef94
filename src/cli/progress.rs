//! A progress line on stderr for long commands (`train`): phase, percentage, elapsed time
//! and ETA. On a terminal the line is rewritten in place; otherwise (systemd, CI logs) a
//! plain line is written at most every [`PLAIN_INTERVAL_S`] seconds and at each phase
//! change. The formatting and the ETA are pure functions of their arguments ([`eta_s`],
//! [`format_line`], [`due`]); [`ProgressLine`] owns the clock and the output.

use std::io::Write;
use std::time::Instant;

/// Least time between two plain (non-terminal) lines (s).
pub const PLAIN_INTERVAL_S: f64 = 5.0;
/// Least time between two redraws on a terminal (s).
pub const TERMINAL_INTERVAL_S: f64 = 0.2;

/// The time still needed when `fraction` ∈ [0, 1] of the work took `elapsed_s`, at the
/// same rate: `elapsed · (1 − f) / f`; `None` before anything is done (no rate yet).
pub fn eta_s(fraction: f64, elapsed_s: f64) -> Option<f64> {
    if fraction.is_nan() || fraction <= 0.0 || !elapsed_s.is_finite() {
        return None;
    }
    let f = fraction.min(1.0);
    Some((elapsed_s.max(0.0) * (1.0 - f) / f).max(0.0))
}

/// `m:ss`, or `h:mm:ss` from an hour on (rounded down to the second); `--:--` for none.
pub fn format_duration(s: Option<f64>) -> String {
    let Some(s) = s.filter(|s| s.is_finite() && *s >= 0.0) else {
        return "--:--".into();
    };
    let t = s as u64;
    let (h, m, sec) = (t / 3600, (t / 60) % 60, t % 60);
    if h > 0 {
        format!("{h}:{m:02}:{sec:02}")
    } else {
        format!("{m}:{sec:02}")
    }
}

/// One progress line: `phase (k/N)  pp%  elapsed m:ss  eta m:ss  detail`.
pub fn format_line(
    phase: &str,
    phase_index: usize,
    phases: usize,
    fraction: f64,
    elapsed_s: f64,
    detail: &str,
) -> String {
    let pct = (100.0 * fraction.clamp(0.0, 1.0)).floor() as u32;
    let mut line = format!(
        "{phase} ({}/{phases})  {pct:>3}%  elapsed {}  eta {}",
        phase_index + 1,
        format_duration(Some(elapsed_s)),
        format_duration(eta_s(fraction, elapsed_s)),
    );
    if !detail.is_empty() {
        line.push_str("  ");
        line.push_str(detail);
    }
    line
}

/// Whether to write a line now: always at a phase change, else when `interval_s` has
/// passed since the last one.
pub fn due(since_last_s: Option<f64>, interval_s: f64, phase_changed: bool) -> bool {
    phase_changed || since_last_s.is_none_or(|s| s >= interval_s)
}

/// The progress line of one command, writing to stderr.
pub struct ProgressLine {
    /// When the command started.
    start: Instant,
    /// When the last line was written.
    last: Option<Instant>,
    /// The phase of the last line.
    last_phase: Option<usize>,
    /// Rewrite in place (stderr is a terminal) or append plain lines.
    in_place: bool,
}

impl ProgressLine {
    /// Starts the clock; in place if stderr is a terminal.
    pub fn new() -> ProgressLine {
        ProgressLine {
            start: Instant::now(),
            last: None,
            last_phase: None,
            in_place: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        }
    }

    /// Seconds since the start.
    pub fn elapsed_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Shows the state if it is due ([`due`]).
    pub fn update(&mut self, phase: (&str, usize, usize), fraction: f64, detail: &str) {
        let changed = self.last_phase != Some(phase.1);
        let interval = if self.in_place {
            TERMINAL_INTERVAL_S
        } else {
            PLAIN_INTERVAL_S
        };
        let since = self.last.map(|t| t.elapsed().as_secs_f64());
        if !due(since, interval, changed) {
            return;
        }
        let line = format_line(
            phase.0,
            phase.1,
            phase.2,
            fraction,
            self.elapsed_s(),
            detail,
        );
        let mut err = std::io::stderr().lock();
        // A progress line that cannot be written is not worth failing the command for.
        let _ = if self.in_place {
            write!(err, "\r{line}\x1b[K")
        } else {
            writeln!(err, "{line}")
        };
        let _ = err.flush();
        self.last = Some(Instant::now());
        self.last_phase = Some(phase.1);
    }

    /// Removes the in-place line (the command's own output follows).
    pub fn finish(&self) {
        if self.in_place && self.last.is_some() {
            let mut err = std::io::stderr().lock();
            let _ = write!(err, "\r\x1b[K");
            let _ = err.flush();
        }
    }
}

impl Default for ProgressLine {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eta_extrapolates_the_rate_so_far() {
        assert_eq!(eta_s(0.0, 10.0), None);
        assert_eq!(eta_s(f64::NAN, 10.0), None);
        assert_eq!(eta_s(0.25, 10.0), Some(30.0));
        assert_eq!(eta_s(0.5, 60.0), Some(60.0));
        assert_eq!(eta_s(1.0, 60.0), Some(0.0));
        assert_eq!(eta_s(1.5, 60.0), Some(0.0), "more than all is all");
    }

    #[test]
    fn durations_and_lines_are_formatted() {
        assert_eq!(format_duration(Some(0.0)), "0:00");
        assert_eq!(format_duration(Some(65.9)), "1:05");
        assert_eq!(format_duration(Some(3723.0)), "1:02:03");
        assert_eq!(format_duration(None), "--:--");
        assert_eq!(format_duration(Some(f64::INFINITY)), "--:--");
        assert_eq!(
            format_line("hyper-parameters (Adam)", 1, 5, 0.25, 30.0, "ELBO x 0.1"),
            "hyper-parameters (Adam) (2/5)   25%  elapsed 0:30  eta 1:30  ELBO x 0.1"
        );
        assert_eq!(
            format_line("k-means", 0, 5, 0.0, 1.0, ""),
            "k-means (1/5)    0%  elapsed 0:01  eta --:--"
        );
        assert_eq!(
            format_line("x", 4, 5, 0.999, 100.0, ""),
            "x (5/5)   99%  elapsed 1:40  eta 0:00"
        );
    }

    #[test]
    fn plain_lines_are_rate_limited_but_phase_changes_always_shown() {
        assert!(due(None, PLAIN_INTERVAL_S, false), "the first line");
        assert!(!due(Some(1.0), PLAIN_INTERVAL_S, false));
        assert!(due(Some(5.0), PLAIN_INTERVAL_S, false));
        assert!(due(Some(0.01), PLAIN_INTERVAL_S, true));
    }
}
