//! Flight logs, format v1 (`docs/flightlog.md`): CSV with a header row, SI units,
//! one row per sample. Column order is free, names are exact, unknown columns are ignored.
//!
//! Reading is `read_log(path)` → `parse_log(reader, name)` so tests feed literals. Every
//! malformed input (missing required column, truncated or overlong row, text in a number
//! column, NaN or infinite values, half-present groups such as a quaternion with three
//! components, time going backwards) is a [`LogError`] naming the file, the line and the
//! column. Writing is [`LogWriter`], used by the simulator and by tests.

use crate::estimator::frames::{BaseAttitude, Gimbal};
use crate::estimator::pipeline::{DroneSide, Sample};
use std::fmt::Write as _;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

/// Every column of format v1, in the order [`LogWriter`] writes them; the last two (the
/// base's measured attitude) only with [`LogWriter::with_base_attitude`].
pub const COLUMNS: [&str; 17] = [
    "t_s",
    "alpha_o_rad",
    "beta_o_rad",
    "beta_d_rad",
    "drone_gimbal_a_rad",
    "drone_gimbal_b_rad",
    "qw",
    "qx",
    "qy",
    "qz",
    "length_m",
    "tension_n",
    "gt_x_m",
    "gt_y_m",
    "gt_z_m",
    "base_roll_rad",
    "base_pitch_rad",
];

/// The columns every log written by [`LogWriter::new`] has (the first fifteen).
const WRITTEN: usize = 15;

/// Columns every log must have.
const REQUIRED: [&str; 4] = ["t_s", "alpha_o_rad", "beta_o_rad", "length_m"];

/// One sample of a flight log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogRow {
    /// Sample time (s), non-decreasing through a log.
    pub t_s: f64,
    /// Base azimuth (rad).
    pub alpha_o_rad: f64,
    /// Base elevation (rad).
    pub beta_o_rad: f64,
    /// Drone-side elevation w.r.t. the horizon (rad), if measured directly.
    pub beta_d_rad: Option<f64>,
    /// Drone gimbal angles in the body frame, if logged.
    pub gimbal: Option<Gimbal>,
    /// Attitude quaternion `(w, x, y, z)`, body FLU → base frame, if logged.
    pub q_wxyz: Option<[f64; 4]>,
    /// Free tether length (m).
    pub length_m: f64,
    /// Tether tension at the base (N), if logged.
    pub tension_n: Option<f64>,
    /// Ground-truth drone position in the base frame (m), if known for this row.
    pub gt_m: Option<[f64; 3]>,
    /// The base sensor's attitude against gravity measured with this row (a rover's
    /// roll and pitch, `base_roll_rad`, `base_pitch_rad`, the convention of `[frame]
    /// base_roll_deg`), if logged; without it the configured static attitude applies.
    pub base_attitude: Option<BaseAttitude>,
}

impl LogRow {
    /// The pipeline sample of this row (`None` if the row has neither `beta_d` nor
    /// gimbal + attitude, which the log reader already rejects).
    pub fn sample(&self) -> Option<Sample> {
        let row = self;
        let drone = match (row.beta_d_rad, row.gimbal, row.q_wxyz) {
            (Some(beta_d_rad), Some(gimbal), Some(q_wxyz)) => DroneSide::Both {
                beta_d_rad,
                gimbal,
                q_wxyz,
            },
            (Some(beta_d_rad), _, _) => DroneSide::Elevation { beta_d_rad },
            (None, Some(gimbal), Some(q_wxyz)) => DroneSide::Gimbal { gimbal, q_wxyz },
            _ => return None,
        };
        Some(Sample {
            t_s: row.t_s,
            alpha_o_rad: row.alpha_o_rad,
            beta_o_rad: row.beta_o_rad,
            drone,
            length_m: row.length_m,
            tension_n: row.tension_n,
            base_attitude: row.base_attitude,
        })
    }
}

/// What is wrong with a log, and where.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The file could not be opened or read.
    #[error("{file}: {source}")]
    Io {
        /// File name as given.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The content is malformed.
    #[error("{file}:{line}: column `{column}`: {message}")]
    Malformed {
        /// File name as given.
        file: String,
        /// 1-based line number.
        line: usize,
        /// Column name (or `header`).
        column: String,
        /// What is wrong.
        message: String,
    },
}

impl LogError {
    /// Malformed content of `file` at `line` (1-based), in `column`.
    pub fn malformed(file: &str, line: usize, column: &str, message: String) -> Self {
        LogError::Malformed {
            file: file.to_string(),
            line,
            column: column.to_string(),
            message,
        }
    }

    /// Reading `file` failed.
    pub fn io(file: &str, source: std::io::Error) -> Self {
        LogError::Io {
            file: file.to_string(),
            source,
        }
    }
}

/// Reads a whole log file (for logs that must be held: training, the daemon's replay
/// source; [`open_log`] streams).
pub fn read_log(path: &Path) -> Result<Vec<LogRow>, LogError> {
    open_log(path)?.collect()
}

/// Column positions of the header, `None` for absent optional columns.
#[derive(Debug, Default)]
struct Layout {
    /// Cell position of each known column.
    idx: [Option<usize>; COLUMNS.len()],
    /// Known column at each cell position.
    column_at: Vec<Option<usize>>,
    /// Cells per row.
    width: usize,
}

const T: usize = 0;
const ALPHA: usize = 1;
const BETA_O: usize = 2;
const BETA_D: usize = 3;
const GA: usize = 4;
const GB: usize = 5;
const QW: usize = 6;
const LEN: usize = 10;
const TENSION: usize = 11;
const GT: usize = 12;
const BASE_ROLL: usize = 15;

/// One data row being parsed: cell access with errors that name file, line and column.
struct RowParser<'a> {
    cells: &'a [&'a str],
    layout: &'a Layout,
    file: &'a str,
    line: usize,
}

impl RowParser<'_> {
    fn err(&self, column: &str, message: String) -> LogError {
        LogError::Malformed {
            file: self.file.to_string(),
            line: self.line,
            column: column.to_string(),
            message,
        }
    }

    /// Optional numeric cell: an absent column or an empty cell is `None`.
    fn get(&self, k: usize) -> Result<Option<f64>, LogError> {
        let Some(pos) = self.layout.idx[k] else {
            return Ok(None);
        };
        let cell = self.cells[pos].trim();
        if cell.is_empty() {
            return Ok(None);
        }
        match cell.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(Some(v)),
            Ok(v) => Err(self.err(COLUMNS[k], format!("non-finite value {v}"))),
            Err(_) => Err(self.err(COLUMNS[k], format!("not a number: {cell:?}"))),
        }
    }

    /// Required numeric cell.
    fn need(&self, k: usize) -> Result<f64, LogError> {
        self.get(k)?
            .ok_or_else(|| self.err(COLUMNS[k], "required value is empty".into()))
    }

    /// A group of `N` columns starting at `first`, all-or-nothing within a row.
    fn group<const N: usize>(&self, first: usize) -> Result<Option<[f64; N]>, LogError> {
        let mut vals = [None; N];
        for (j, v) in vals.iter_mut().enumerate() {
            *v = self.get(first + j)?;
        }
        if vals.iter().all(Option::is_none) {
            return Ok(None);
        }
        let mut out = [0.0; N];
        for (j, v) in vals.iter().enumerate() {
            match v {
                Some(x) => out[j] = *x,
                None => {
                    return Err(self.err(
                        COLUMNS[first + j],
                        format!(
                            "empty while other columns of its group ({}…) are set",
                            COLUMNS[first]
                        ),
                    ))
                }
            }
        }
        Ok(Some(out))
    }
}

/// Parses a whole log from any reader; `name` is used in error messages.
pub fn parse_log<R: Read>(reader: R, name: &str) -> Result<Vec<LogRow>, LogError> {
    LogReader::new(BufReader::new(reader), name)?.collect()
}

/// Opens a log file for streaming: its header is read and checked now, the rows one at a
/// time as the [`LogReader`] is iterated (memory independent of the file's length).
pub fn open_log(path: &Path) -> Result<LogReader<BufReader<std::fs::File>>, LogError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|source| LogError::Io {
        file: name.clone(),
        source,
    })?;
    LogReader::new(BufReader::with_capacity(1 << 16, file), &name)
}

/// The rows of a log, one at a time (an iterator of `Result<LogRow, LogError>`; it ends
/// after the first error).
pub struct LogReader<R: BufRead> {
    /// The rest of the file.
    reader: R,
    /// File name for messages.
    name: String,
    /// The header's column layout.
    layout: Layout,
    /// Line buffer, reused.
    buf: String,
    /// Lines read so far (1-based number of the last one).
    lineno: usize,
    /// Time of the previous row (s): time must not go backwards.
    last_t: f64,
    /// An error or the end was reached: nothing more.
    done: bool,
}

impl<R: BufRead> LogReader<R> {
    /// Reads and checks the header of `reader`; `name` is used in error messages.
    pub fn new(mut reader: R, name: &str) -> Result<Self, LogError> {
        let err = |line, column: &str, message| LogError::malformed(name, line, column, message);
        let io = |source| LogError::io(name, source);
        let mut buf = String::new();
        let mut lineno = 0usize;
        // Header: the first non-empty line.
        let layout = loop {
            buf.clear();
            if reader.read_line(&mut buf).map_err(io)? == 0 {
                return Err(err(
                    lineno.max(1),
                    "header",
                    "empty file, no header row".into(),
                ));
            }
            lineno += 1;
            let line = buf
                .trim_end_matches(['\n', '\r'])
                .trim_start_matches('\u{feff}');
            if line.trim().is_empty() {
                continue;
            }
            let mut layout = Layout::default();
            for (pos, cell) in line.split(',').enumerate() {
                let cell = cell.trim();
                let known = COLUMNS.iter().position(|c| *c == cell);
                if let Some(k) = known {
                    if layout.idx[k].is_some() {
                        return Err(err(
                            lineno,
                            cell,
                            "column appears twice in the header".into(),
                        ));
                    }
                    layout.idx[k] = Some(pos);
                }
                layout.column_at.push(known);
                layout.width = pos + 1;
            }
            for req in REQUIRED {
                let k = COLUMNS.iter().position(|c| *c == req).unwrap_or(0);
                if layout.idx[k].is_none() {
                    return Err(err(
                        lineno,
                        req,
                        "required column is missing from the header".into(),
                    ));
                }
            }
            let has_gimbal = layout.idx[GA].is_some() && layout.idx[GB].is_some();
            let has_q = (QW..QW + 4).all(|k| layout.idx[k].is_some());
            if layout.idx[BETA_D].is_none() && !(has_gimbal && has_q) {
                return Err(err(
                    lineno,
                    "beta_d_rad",
                    "neither beta_d_rad nor the gimbal (drone_gimbal_a_rad, drone_gimbal_b_rad) and \
                     attitude (qw, qx, qy, qz) columns are present"
                        .into(),
                ));
            }
            break layout;
        };
        Ok(Self {
            reader,
            name: name.to_string(),
            layout,
            buf,
            lineno,
            last_t: f64::NEG_INFINITY,
            done: false,
        })
    }

    /// The next row, `Ok(None)` at the end of the file.
    fn next_row(&mut self) -> Result<Option<LogRow>, LogError> {
        let name = self.name.as_str();
        let err = |line, column: &str, message| LogError::malformed(name, line, column, message);
        let io = |source| LogError::io(name, source);
        let (reader, buf, layout) = (&mut self.reader, &mut self.buf, &self.layout);
        loop {
            buf.clear();
            if reader.read_line(buf).map_err(io)? == 0 {
                return Ok(None);
            }
            self.lineno += 1;
            let lineno = self.lineno;
            let line = buf.trim_end_matches(['\n', '\r']);
            if line.trim().is_empty() {
                continue;
            }
            let cells: Vec<&str> = line.split(',').collect();
            if cells.len() < layout.width {
                let missing = layout.column_at[cells.len()..]
                    .iter()
                    .flatten()
                    .next()
                    .map_or("?", |k| COLUMNS[*k]);
                return Err(err(
                    lineno,
                    missing,
                    format!("truncated row: {} of {} cells", cells.len(), layout.width),
                ));
            }
            if cells.len() > layout.width {
                return Err(err(
                    lineno,
                    "row",
                    format!("row has {} cells, the header {}", cells.len(), layout.width),
                ));
            }
            let rp = RowParser {
                cells: &cells,
                layout,
                file: name,
                line: lineno,
            };
            let t_s = rp.need(T)?;
            let last_t = self.last_t;
            if t_s < last_t {
                return Err(err(
                    lineno,
                    "t_s",
                    format!("time goes backwards ({t_s} after {last_t})"),
                ));
            }
            self.last_t = t_s;
            let gimbal = rp.group::<2>(GA)?.map(|v| Gimbal {
                a_rad: v[0],
                b_rad: v[1],
            });
            let q_wxyz = rp.group::<4>(QW)?;
            if let Some(q) = q_wxyz {
                let n2: f64 = q.iter().map(|c| c * c).sum();
                if (n2.sqrt() - 1.0).abs() > 0.01 {
                    return Err(err(
                        lineno,
                        "qw",
                        format!("quaternion norm {:.4} is not 1", n2.sqrt()),
                    ));
                }
            }
            let base_attitude = rp.group::<2>(BASE_ROLL)?;
            if let Some(k) = base_attitude
                .into_iter()
                .flatten()
                .position(|a| a.abs() > std::f64::consts::FRAC_PI_2)
            {
                return Err(err(
                    lineno,
                    COLUMNS[BASE_ROLL + k],
                    "a base tilted beyond ±π/2 rad".into(),
                ));
            }
            let beta_d_rad = rp.get(BETA_D)?;
            if beta_d_rad.is_none() && !(gimbal.is_some() && q_wxyz.is_some()) {
                return Err(err(
                    lineno,
                    "beta_d_rad",
                    "empty, and the gimbal angles and attitude are not all present".into(),
                ));
            }
            return Ok(Some(LogRow {
                t_s,
                alpha_o_rad: rp.need(ALPHA)?,
                beta_o_rad: rp.need(BETA_O)?,
                beta_d_rad,
                gimbal,
                q_wxyz,
                length_m: rp.need(LEN)?,
                tension_n: rp.get(TENSION)?,
                gt_m: rp.group::<3>(GT)?,
                base_attitude: base_attitude.map(|[roll_rad, pitch_rad]| BaseAttitude {
                    roll_rad,
                    pitch_rad,
                }),
            }));
        }
    }
}

impl<R: BufRead> Iterator for LogReader<R> {
    type Item = Result<LogRow, LogError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let r = self.next_row().transpose();
        if !matches!(r, Some(Ok(_))) {
            self.done = true;
        }
        r
    }
}

/// Writes logs in format v1 with its fifteen columns (and the base attitude's two when
/// asked for); absent values are empty cells.
pub struct LogWriter<W: Write> {
    out: W,
    line: String,
    /// The `base_roll_rad`, `base_pitch_rad` columns are written.
    base_attitude: bool,
}

impl<W: Write> LogWriter<W> {
    /// Writes the header of the fifteen columns and returns the writer.
    pub fn new(out: W) -> std::io::Result<Self> {
        Self::with_columns(out, false)
    }

    /// Writes the header with the base attitude's columns too (a rocking base: each row's
    /// measured attitude, empty where none was measured) and returns the writer.
    pub fn with_base_attitude(out: W) -> std::io::Result<Self> {
        Self::with_columns(out, true)
    }

    /// [`Self::with_base_attitude`] when `base_attitude`, else [`Self::new`].
    pub fn with_columns(mut out: W, base_attitude: bool) -> std::io::Result<Self> {
        let n = if base_attitude {
            COLUMNS.len()
        } else {
            WRITTEN
        };
        writeln!(out, "{}", COLUMNS[..n].join(","))?;
        Ok(Self {
            out,
            line: String::with_capacity(256),
            base_attitude,
        })
    }

    /// Appends one row.
    pub fn write(&mut self, row: &LogRow) -> std::io::Result<()> {
        let l = &mut self.line;
        l.clear();
        let mut put = |v: Option<f64>| {
            if let Some(v) = v {
                let _ = write!(l, "{v}");
            }
            l.push(',');
        };
        // `+ 0.0` writes a negative zero (a sample at t = -0) as `0`.
        put(Some(row.t_s + 0.0));
        put(Some(row.alpha_o_rad));
        put(Some(row.beta_o_rad));
        put(row.beta_d_rad);
        put(row.gimbal.map(|g| g.a_rad));
        put(row.gimbal.map(|g| g.b_rad));
        for i in 0..4 {
            put(row.q_wxyz.map(|q| q[i]));
        }
        put(Some(row.length_m));
        put(row.tension_n);
        for i in 0..3 {
            put(row.gt_m.map(|g| g[i]));
        }
        if self.base_attitude {
            put(row.base_attitude.map(|a| a.roll_rad));
            put(row.base_attitude.map(|a| a.pitch_rad));
        }
        l.pop();
        l.push('\n');
        self.out.write_all(l.as_bytes())
    }

    /// The inner writer.
    pub fn get_ref(&self) -> &W {
        &self.out
    }

    /// Flushes and returns the inner writer.
    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Vec<LogRow>, LogError> {
        parse_log(s.as_bytes(), "test.csv")
    }

    fn msg(s: &str) -> String {
        parse(s).unwrap_err().to_string()
    }

    #[test]
    fn any_column_order_and_unknown_columns() {
        let rows = parse(
            "length_m,extra,beta_d_rad,t_s,beta_o_rad,alpha_o_rad\n\
             4.0,zzz,1.1,0.5,0.8,1.7\n",
        )
        .unwrap();
        assert_eq!(rows.len(), 1);
        let r = rows[0];
        assert_eq!(
            (r.t_s, r.alpha_o_rad, r.beta_o_rad, r.beta_d_rad, r.length_m),
            (0.5, 1.7, 0.8, Some(1.1), 4.0)
        );
        assert_eq!(
            (r.gimbal, r.q_wxyz, r.tension_n, r.gt_m),
            (None, None, None, None)
        );
    }

    #[test]
    fn the_reader_streams_rows_and_stops_at_the_first_error() {
        let text = "t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m\n\
                    0,1,0.5,1.0,3\n\
                    0.1,1,0.5,1.0,3.1\n\
                    0.2,1,0.5,oops,3.2\n\
                    0.3,1,0.5,1.0,3.3\n";
        let mut r = LogReader::new(text.as_bytes(), "s.csv").unwrap();
        assert_eq!(r.next().unwrap().unwrap().length_m, 3.0);
        assert_eq!(r.next().unwrap().unwrap().length_m, 3.1);
        let e = r.next().unwrap().unwrap_err().to_string();
        assert!(e.starts_with("s.csv:4: column `beta_d_rad`"), "{e}");
        assert!(r.next().is_none());
        // The header is checked when the reader is made.
        assert!(LogReader::new("t_s,length_m\n".as_bytes(), "h.csv").is_err());
    }

    #[test]
    fn optional_columns_and_empty_cells() {
        let text = "t_s,alpha_o_rad,beta_o_rad,beta_d_rad,drone_gimbal_a_rad,drone_gimbal_b_rad,qw,qx,qy,qz,length_m,tension_n,gt_x_m,gt_y_m,gt_z_m\n\
                    0,1,0.5,,0.1,0.2,1,0,0,0,3,3.5,1,2,3\n\
                    0.1,1,0.5,1.0,,,,,,,3,,,,\n";
        let rows = parse(text).unwrap();
        assert_eq!(rows[0].beta_d_rad, None);
        assert_eq!(
            rows[0].gimbal,
            Some(Gimbal {
                a_rad: 0.1,
                b_rad: 0.2
            })
        );
        assert_eq!(rows[0].q_wxyz, Some([1.0, 0.0, 0.0, 0.0]));
        assert_eq!(rows[0].gt_m, Some([1.0, 2.0, 3.0]));
        assert_eq!(rows[1].gt_m, None);
        assert_eq!(rows[1].tension_n, None);
    }

    #[test]
    fn writer_round_trips() {
        let row = LogRow {
            t_s: 0.25,
            alpha_o_rad: 1.774,
            beta_o_rad: 0.841,
            beta_d_rad: Some(1.117),
            gimbal: Some(Gimbal {
                a_rad: -0.1,
                b_rad: 0.3,
            }),
            q_wxyz: Some([0.5f64.sqrt(), 0.0, 0.0, 0.5f64.sqrt()]),
            length_m: 4.284,
            tension_n: Some(3.5),
            gt_m: Some([-0.1, 0.2, 0.3]),
            base_attitude: None,
        };
        let bare = LogRow {
            gimbal: None,
            q_wxyz: None,
            tension_n: None,
            gt_m: None,
            t_s: 0.5,
            ..row
        };
        let mut w = LogWriter::new(Vec::new()).unwrap();
        w.write(&row).unwrap();
        w.write(&bare).unwrap();
        let bytes = w.finish().unwrap();
        let back = parse_log(bytes.as_slice(), "rt").unwrap();
        assert_eq!(back, vec![row, bare]);
        // The fifteen columns of v1, unchanged.
        let text = String::from_utf8(bytes).unwrap();
        assert_eq!(text.lines().next().unwrap(), COLUMNS[..15].join(","));
    }

    #[test]
    fn base_attitude_columns_round_trip_and_are_optional() {
        let tilted = LogRow {
            t_s: 0.0,
            alpha_o_rad: 1.0,
            beta_o_rad: 0.8,
            beta_d_rad: Some(1.1),
            gimbal: None,
            q_wxyz: None,
            length_m: 3.0,
            tension_n: None,
            gt_m: None,
            base_attitude: Some(BaseAttitude {
                roll_rad: 0.03,
                pitch_rad: -0.02,
            }),
        };
        let unknown = LogRow {
            t_s: 0.02,
            base_attitude: None,
            ..tilted
        };
        let mut w = LogWriter::with_base_attitude(Vec::new()).unwrap();
        w.write(&tilted).unwrap();
        w.write(&unknown).unwrap();
        let bytes = w.finish().unwrap();
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert!(
            text.lines()
                .next()
                .unwrap()
                .ends_with(",base_roll_rad,base_pitch_rad"),
            "{text}"
        );
        let back = parse_log(bytes.as_slice(), "rt").unwrap();
        assert_eq!(back, vec![tilted, unknown]);
        assert_eq!(
            back[0].sample().unwrap().base_attitude,
            tilted.base_attitude
        );
        // Half a group is refused, naming the column.
        let e = msg(
            "t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m,base_roll_rad,base_pitch_rad\n\
                     0,1,0.8,1.1,3,0.01,\n",
        );
        assert!(e.contains("test.csv:2: column `base_pitch_rad`"), "{e}");
        let e = msg(
            "t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m,base_roll_rad,base_pitch_rad\n\
                     0,1,0.8,1.1,3,0.01,2.0\n",
        );
        assert!(e.contains("column `base_pitch_rad`: a base tilted"), "{e}");
        // A log without them (every log before) reads as before: no measured attitude.
        let old = parse("t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m\n0,1,0.8,1.1,3\n").unwrap();
        assert_eq!(old[0].base_attitude, None);
    }

    #[test]
    fn malformed_inputs_name_file_line_and_column() {
        let h = "t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m\n";
        assert_eq!(
            msg(&format!("{h}0,1,0.5,1.0,3\n0.1,1,0.5\n")),
            "test.csv:3: column `beta_d_rad`: truncated row: 3 of 5 cells"
        );
        assert_eq!(
            msg(&format!("{h}0,1,abc,1.0,3\n")),
            "test.csv:2: column `beta_o_rad`: not a number: \"abc\""
        );
        assert_eq!(
            msg(&format!("{h}0,1,0.5,NaN,3\n")),
            "test.csv:2: column `beta_d_rad`: non-finite value NaN"
        );
        assert_eq!(
            msg("t_s,alpha_o_rad,beta_d_rad,length_m\n0,1,1,3\n"),
            "test.csv:1: column `beta_o_rad`: required column is missing from the header"
        );
        assert_eq!(
            msg("t_s,alpha_o_rad,beta_o_rad,length_m\n"),
            "test.csv:1: column `beta_d_rad`: neither beta_d_rad nor the gimbal (drone_gimbal_a_rad, \
             drone_gimbal_b_rad) and attitude (qw, qx, qy, qz) columns are present"
        );
        assert!(msg(&format!("{h}0,1,0.5,1.0,\n"))
            .starts_with("test.csv:2: column `length_m`: required value is empty"));
        assert!(msg(&format!("{h}1,1,0.5,1.0,3\n0.5,1,0.5,1.0,3\n"))
            .starts_with("test.csv:3: column `t_s`: time goes backwards"));
        assert!(msg(&format!("{h}0,1,0.5,1.0,3,9\n")).starts_with("test.csv:2: column `row`"));
        assert!(msg("").starts_with("test.csv:1: column `header`"));
        let g = "t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m,gt_x_m,gt_y_m,gt_z_m\n0,1,0.5,1,3,1,,3\n";
        assert!(msg(g).starts_with("test.csv:2: column `gt_y_m`: empty while"));
        let q = "t_s,alpha_o_rad,beta_o_rad,length_m,drone_gimbal_a_rad,drone_gimbal_b_rad,qw,qx,qy,qz\n0,1,0.5,3,0,0,2,0,0,0\n";
        assert!(msg(q).starts_with("test.csv:2: column `qw`: quaternion norm"));
        let dup = "t_s,t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m\n";
        assert!(msg(dup).starts_with("test.csv:1: column `t_s`: column appears twice"));
    }

    #[test]
    fn missing_file_is_an_io_error_with_the_name() {
        let e = read_log(Path::new("/nonexistent/flight.csv")).unwrap_err();
        assert!(
            e.to_string().starts_with("/nonexistent/flight.csv: "),
            "{e}"
        );
    }
}
