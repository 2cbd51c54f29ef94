//! `tetherloc run --record FILE`: every sample the estimator used, written as a flight
//! log (format v1, `docs/flightlog.md`) so that `tetherloc replay` of the recording
//! reproduces the daemon's estimates bit for bit, and `tetherloc train` takes it once it
//! has ground truth (`tetherloc merge-gt`, or live motion capture).
//!
//! The estimator hands each sample it ran ([`record_row`]) to a bounded channel; a plain
//! thread owns the files and writes them, so a slow or full disk never blocks the
//! estimates. Files are size-capped and rotate: `FILE`, then `FILE` with `-2`, `-3`, …
//! before the extension, each with its own header, at most `max_files` of them; after the
//! last one recording stops (`record_full`). A write error stops recording, is logged
//! once and counted (`record_error`); the estimates go on.

use crate::estimator::assembly::{Counter, Counters};
use crate::estimator::pipeline::{DroneSide, Estimate, Sample};
use crate::flightlog::{LogRow, LogWriter};
use std::io::Write;
use std::path::{Path, PathBuf};
use tokio::sync::mpsc;

/// Where and how much to record.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSpec {
    /// The first file (later ones are numbered, [`rotated_path`]).
    pub path: PathBuf,
    /// Largest size of one file (bytes); the row that crosses it ends the file.
    pub max_bytes: u64,
    /// Most files written; then recording stops (`record_full`).
    pub max_files: u32,
}

/// The path of file `index` (0-based) of a recording: `flight.csv`, `flight-2.csv`,
/// `flight-3.csv`, …
pub fn rotated_path(first: &Path, index: u32) -> PathBuf {
    if index == 0 {
        return first.to_path_buf();
    }
    let stem = first
        .file_stem()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
    let name = match first.extension() {
        Some(ext) => format!("{stem}-{}.{}", index + 1, ext.to_string_lossy()),
        None => format!("{stem}-{}", index + 1),
    };
    first.with_file_name(name)
}

/// The log row of one sample the estimator ran: its inputs as used, `beta_d` as computed
/// (from the gimbal and attitude, when the sample had no `beta_d` of its own and the
/// pipeline got that far), and the truth when the source knows it. Replaying it gives
/// the same estimate: with `beta_d` and the gimbal both present the pipeline uses the
/// logged `beta_d`, the very value it computed, and the gimbal for the planarity check.
pub fn record_row(
    sample: &Sample,
    estimate: Option<&Estimate>,
    truth_base_m: Option<[f64; 3]>,
) -> LogRow {
    let (beta_d_rad, gimbal, q_wxyz) = match sample.drone {
        DroneSide::Elevation { beta_d_rad } => (Some(beta_d_rad), None, None),
        DroneSide::Both {
            beta_d_rad,
            gimbal,
            q_wxyz,
        } => (Some(beta_d_rad), Some(gimbal), Some(q_wxyz)),
        DroneSide::Gimbal { gimbal, q_wxyz } => {
            (estimate.map(|e| e.beta_d_rad), Some(gimbal), Some(q_wxyz))
        }
    };
    LogRow {
        t_s: sample.t_s,
        alpha_o_rad: sample.alpha_o_rad,
        beta_o_rad: sample.beta_o_rad,
        beta_d_rad,
        gimbal,
        q_wxyz,
        length_m: sample.length_m,
        tension_n: sample.tension_n,
        gt_m: truth_base_m,
        base_attitude: sample.base_attitude,
    }
}

/// Opens the files of a recording (the daemon's creates them; a test's may fail).
pub trait RecordFiles: Send {
    /// Opens (creates or truncates) file `index` of the recording.
    fn open(&mut self, index: u32) -> std::io::Result<Box<dyn Write + Send>>;
    /// Its name, for messages.
    fn name(&self, index: u32) -> String;
}

/// The daemon's files: [`rotated_path`] of the spec's path.
pub struct DiskFiles {
    /// The first file's path.
    path: PathBuf,
    /// The first file, created at start so a path that cannot be written stops the start.
    first: Option<std::fs::File>,
}

impl DiskFiles {
    /// Creates the first file now.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        Ok(Self {
            path: path.to_path_buf(),
            first: Some(std::fs::File::create(path)?),
        })
    }
}

impl RecordFiles for DiskFiles {
    fn open(&mut self, index: u32) -> std::io::Result<Box<dyn Write + Send>> {
        let f = match (index, self.first.take()) {
            (0, Some(f)) => f,
            _ => std::fs::File::create(rotated_path(&self.path, index))?,
        };
        Ok(Box::new(std::io::BufWriter::with_capacity(1 << 16, f)))
    }
    fn name(&self, index: u32) -> String {
        rotated_path(&self.path, index).display().to_string()
    }
}

/// Counts the bytes written through it (for the size cap).
struct Counting {
    /// The file.
    inner: Box<dyn Write + Send>,
    /// Bytes written so far.
    bytes: u64,
}

impl Write for Counting {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.bytes += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Writes rows until every sender is gone: rotates at `max_bytes`, stops at `max_files`
/// or at the first error (logged once). Blocking: run it on its own thread. Each file has
/// the base attitude's columns when `base_attitude` (a rover is configured, or the
/// simulated base moves) or when its first row carries one.
pub fn write_rows(
    mut rx: mpsc::Receiver<LogRow>,
    files: &mut dyn RecordFiles,
    max_bytes: u64,
    max_files: u32,
    base_attitude: bool,
) -> Counters {
    let mut c = Counters::default();
    let mut index = 0u32;
    let mut w: Option<LogWriter<Counting>> = None;
    let mut stopped = false;
    let fail = |c: &mut Counters, what: String| {
        c.bump(Counter::RecordError);
        tracing::error!("recording stopped: {what}; the estimates go on");
    };
    while let Some(row) = rx.blocking_recv() {
        if stopped {
            continue; // drain, so the estimator never waits on a dead recorder
        }
        if w.is_none() {
            let opened = files.open(index).and_then(|inner| {
                let columns = base_attitude || row.base_attitude.is_some();
                LogWriter::with_columns(Counting { inner, bytes: 0 }, columns)
            });
            match opened {
                Ok(lw) => w = Some(lw),
                Err(e) => {
                    fail(&mut c, format!("{}: {e}", files.name(index)));
                    stopped = true;
                    continue;
                }
            }
        }
        let Some(lw) = w.as_mut() else { continue };
        if let Err(e) = lw.write(&row) {
            fail(&mut c, format!("{}: {e}", files.name(index)));
            stopped = true;
            w = None;
            continue;
        }
        c.bump(Counter::Recorded);
        if lw.get_ref().bytes >= max_bytes {
            let done = w.take().map(|lw| lw.finish());
            if let Some(Err(e)) = done {
                fail(&mut c, format!("{}: {e}", files.name(index)));
                stopped = true;
                continue;
            }
            index += 1;
            if index >= max_files {
                c.bump(Counter::RecordFull);
                tracing::warn!(
                    "recording stopped: {max_files} files of {max_bytes} bytes written; the estimates go on"
                );
                stopped = true;
            }
        }
    }
    if let Some(lw) = w {
        if let Err(e) = lw.finish() {
            fail(&mut c, format!("{}: {e}", files.name(index)));
        }
    }
    c
}

/// The running recorder: its queue and the thread's result.
pub struct Recorder {
    /// Where the estimator sends rows.
    pub tx: mpsc::Sender<LogRow>,
    /// Resolves with the counters when the thread has written everything.
    pub done: tokio::sync::oneshot::Receiver<Counters>,
}

/// Rows the queue holds before a live estimator drops them (`record_queue_full`): 10 s
/// at 100 samples a second.
pub const QUEUE_ROWS: usize = 1024;

/// Starts the writer thread over `files` ([`write_rows`]).
pub fn spawn(
    mut files: Box<dyn RecordFiles>,
    max_bytes: u64,
    max_files: u32,
    base_attitude: bool,
) -> std::io::Result<Recorder> {
    let (tx, rx) = mpsc::channel(QUEUE_ROWS);
    let (done_tx, done) = tokio::sync::oneshot::channel();
    std::thread::Builder::new()
        .name("recorder".into())
        .spawn(move || {
            let c = write_rows(rx, files.as_mut(), max_bytes, max_files, base_attitude);
            let _ = done_tx.send(c);
        })?;
    Ok(Recorder { tx, done })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flightlog::parse_log;
    use std::sync::{Arc, Mutex};

    /// Files in memory; every write fails once `fail_after` bytes were written in total.
    #[derive(Clone, Default)]
    struct Mem {
        files: Arc<Mutex<Vec<Vec<u8>>>>,
        fail_after: Option<usize>,
    }

    struct MemFile {
        mem: Mem,
        index: usize,
    }

    impl Write for MemFile {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            let mut f = self.mem.files.lock().unwrap();
            let total: usize = f.iter().map(Vec::len).sum();
            if self.mem.fail_after.is_some_and(|n| total + buf.len() > n) {
                return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
            }
            f[self.index].extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl RecordFiles for Mem {
        fn open(&mut self, index: u32) -> std::io::Result<Box<dyn Write + Send>> {
            let mut f = self.files.lock().unwrap();
            assert_eq!(f.len(), index as usize);
            f.push(Vec::new());
            Ok(Box::new(MemFile {
                mem: self.clone(),
                index: index as usize,
            }))
        }
        fn name(&self, index: u32) -> String {
            format!("mem{index}")
        }
    }

    fn row(i: usize) -> LogRow {
        LogRow {
            t_s: 0.01 * i as f64,
            alpha_o_rad: 1.0,
            beta_o_rad: 0.5,
            beta_d_rad: Some(0.9),
            gimbal: None,
            q_wxyz: None,
            length_m: 3.0,
            tension_n: Some(2.0),
            gt_m: None,
            base_attitude: None,
        }
    }

    fn feed(mem: &mut Mem, n: usize, max_bytes: u64, max_files: u32) -> Counters {
        let (tx, rx) = mpsc::channel(n + 1);
        for i in 0..n {
            tx.try_send(row(i)).unwrap();
        }
        drop(tx);
        write_rows(rx, mem, max_bytes, max_files, false)
    }

    #[test]
    fn rotated_names_keep_the_extension() {
        let p = Path::new("out/flight.csv");
        assert_eq!(rotated_path(p, 0), Path::new("out/flight.csv"));
        assert_eq!(rotated_path(p, 2), Path::new("out/flight-3.csv"));
        assert_eq!(rotated_path(Path::new("rec"), 1), Path::new("rec-2"));
    }

    #[test]
    fn files_rotate_at_the_cap_each_a_valid_log_and_stop_at_the_last() {
        let mut mem = Mem::default();
        let c = feed(&mut mem, 100, 400, 3);
        let files = mem.files.lock().unwrap().clone();
        assert_eq!(files.len(), 3);
        let mut t = Vec::new();
        for f in &files {
            // Each file crosses the cap by at most one row.
            assert!(f.len() >= 400 && f.len() < 500, "{}", f.len());
            let rows = parse_log(f.as_slice(), "mem").unwrap();
            t.extend(rows.iter().map(|r| r.t_s));
        }
        // The rows are in order, none lost up to the last file, then recording stopped.
        assert_eq!(t, (0..t.len()).map(|i| row(i).t_s).collect::<Vec<_>>());
        assert_eq!(c.get(Counter::Recorded), t.len() as u64);
        assert_eq!(
            (c.get(Counter::RecordFull), c.get(Counter::RecordError)),
            (1, 0)
        );
        assert!(t.len() < 100);
    }

    #[test]
    fn a_full_disk_stops_recording_once_and_keeps_what_was_written() {
        let mut mem = Mem {
            fail_after: Some(1000),
            ..Mem::default()
        };
        let c = feed(&mut mem, 200, u64::MAX, 1);
        assert_eq!(c.get(Counter::RecordError), 1);
        let files = mem.files.lock().unwrap().clone();
        // The LogWriter goes straight to the file here: every row before the full disk is
        // there and parses.
        let rows = parse_log(files[0].as_slice(), "mem").unwrap();
        assert_eq!(rows.len() as u64, c.get(Counter::Recorded));
        assert!(!rows.is_empty() && rows.len() < 200);
    }
}
