//! `tetherloc run --record`: the recording replays to the daemon's own estimates, bit for
//! bit (the JSON lines carry every f64 in full), from the simulator (samples with `beta_d`)
//! and from a log with the gimbal and attitude only (the daemon computes `beta_d`, as on
//! the real sensors); a recording that cannot be written stops the recording, never the
//! estimates.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tetherloc"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("record-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn ok(o: Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

/// The `name=count` of the daemon's `stopped:` summary line in `stderr`.
fn count(stderr: &[u8], name: &str) -> u64 {
    let log = String::from_utf8_lossy(stderr);
    let summary = log
        .lines()
        .find(|l| l.contains("daemon: stopped:"))
        .unwrap_or_else(|| panic!("no summary line in {log}"));
    summary
        .split_whitespace()
        .find_map(|kv| kv.strip_prefix(&format!("{name}=")))
        .map_or(0, |v| v.parse().unwrap())
}

/// Runs the daemon dry (JSON lines) with `source` and `--record rec`, then replays the
/// recording in the daemon's format: the same lines, byte for byte.
fn daemon_equals_replay_of_its_recording(source: &[&str], rec: &Path) -> usize {
    let mut args = vec!["run", "--dry-run", "--format", "json", "--pace", "0"];
    args.extend_from_slice(source);
    args.extend_from_slice(&["--record", rec.to_str().unwrap()]);
    let o = bin().args(&args).env("RUST_LOG", "info").output().unwrap();
    let recorded = count(&o.stderr, "recorded");
    assert_eq!(count(&o.stderr, "record_error"), 0);
    let daemon = ok(o);
    let replayed = ok(bin()
        .args(["replay", rec.to_str().unwrap(), "--format", "json"])
        .output()
        .unwrap());
    let n = daemon.lines().count();
    assert!(n > 300, "{n} estimates");
    assert!(recorded as usize >= n, "{recorded} rows for {n} estimates");
    assert_eq!(daemon, replayed);
    // The text lines too (what a user compares by eye).
    let text = ok(bin()
        .args(["replay", rec.to_str().unwrap(), "--format", "text"])
        .output()
        .unwrap());
    assert_eq!(text.lines().count(), n);
    n
}

#[test]
fn replay_of_a_simulator_recording_is_the_daemon_bit_for_bit() {
    let dir = scratch("sim");
    let (a, b) = (dir.join("a.csv"), dir.join("b.csv"));
    daemon_equals_replay_of_its_recording(&["--sim", "--laps", "0.3", "--seed", "1"], &a);
    daemon_equals_replay_of_its_recording(&["--sim", "--laps", "0.3", "--seed", "2"], &b);
    // With ground truth (the simulator's), recordings are training logs.
    let model = dir.join("m.json");
    ok(bin()
        .args(["train", a.to_str().unwrap(), b.to_str().unwrap()])
        .args(["-o", model.to_str().unwrap()])
        .args(["--inducing", "20", "--epochs", "5", "--batch", "300"])
        .output()
        .unwrap());
    assert!(model.exists());
}

#[test]
fn replay_of_a_gimbal_only_recording_is_the_daemon_bit_for_bit() {
    let dir = scratch("gimbal");
    let sim = dir.join("sim.csv");
    ok(bin()
        .args(["sim", "-o", sim.to_str().unwrap(), "--laps", "0.1"])
        .output()
        .unwrap());
    // Drop `beta_d_rad` (column 4): the drone side is the gimbal and the attitude alone.
    let text = std::fs::read_to_string(&sim).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let k = header.iter().position(|c| *c == "beta_d_rad").unwrap();
    let bare: String = text
        .lines()
        .map(|l| {
            let mut c: Vec<&str> = l.split(',').collect();
            c.remove(k);
            c.join(",") + "\n"
        })
        .collect();
    let gimbal = dir.join("gimbal.csv");
    std::fs::write(&gimbal, bare).unwrap();
    let rec = dir.join("rec.csv");
    daemon_equals_replay_of_its_recording(&["--replay", gimbal.to_str().unwrap()], &rec);
    // The recording carries beta_d as the daemon computed it.
    let rec_text = std::fs::read_to_string(&rec).unwrap();
    let second = rec_text.lines().nth(1).unwrap();
    assert!(!second.split(',').nth(3).unwrap().is_empty(), "{second}");
}

#[test]
fn a_recording_that_cannot_be_written_never_stops_the_estimates() {
    // A directory that does not exist: a clear error at start, nothing run.
    let dir = scratch("bad");
    let bad = dir.join("no-such-dir").join("rec.csv");
    let o = bin()
        .args(["run", "--sim", "--dry-run", "--pace", "0", "--laps", "0.1"])
        .args(["--record", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--record") && e.contains("rec.csv"), "{e}");
    assert!(o.stdout.is_empty());
    // A full disk (Linux's /dev/full fails every write with ENOSPC): recording stops,
    // logged and counted once; every estimate is still printed.
    let full = Path::new("/dev/full");
    if !full.exists() {
        eprintln!("SKIPPED: no /dev/full");
        return;
    }
    let o = bin()
        .args([
            "run",
            "--sim",
            "--dry-run",
            "--pace",
            "0",
            "--duration",
            "12",
        ])
        .args(["--record", "/dev/full"])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(count(&o.stderr, "record_error"), 1, "{log}");
    assert!(log.contains("recording stopped"), "{log}");
    let printed = ok(o.clone()).lines().count() as u64;
    assert!(printed > 100);
    assert_eq!(count(&o.stderr, "estimates"), printed);
}
