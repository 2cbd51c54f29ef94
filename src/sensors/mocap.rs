//! Motion-capture ground truth, pure: the mocap CSV ([`parse_mocap`]), the frame
//! transform from a tracked body pose in the mocap frame to the tether attachment point
//! in the base frame ([`MocapFrame::attachment_in_base`]), the clock offset between a
//! flight log and a mocap recording by cross-correlation of the motion
//! ([`estimate_offset`]), and interpolation of the truth at a log row's time
//! ([`MocapTrack::at`]). `tetherloc merge-gt` (in `crate::cli`) does the file I/O.
//! The live path (`tetherloc run` with `[mocap] source`) turns a MAVLink mocap pose
//! into a [`MocapSample`] ([`pose_from_mavlink`]), moves it with the same
//! [`MocapFrame::attachment_in_base`], and keeps the newest for the recorder
//! ([`LiveTruth`]).
//!
//! Frames (docs/mocap.md): the mocap frame is z-up (OptiTrack and Vicon "Z up"); the base
//! frame's origin is at `base_origin_m` in it and its x axis at `base_yaw_rad`
//! counter-clockwise from the mocap x axis; the attachment point is `attach_body_m` in the
//! tracked rigid body's frame.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use std::io::{BufRead, BufReader, Read};

/// One mocap sample: the tracked body's pose in the mocap frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapSample {
    /// Time on the mocap clock (s).
    pub t_s: f64,
    /// Body origin in the mocap frame (m).
    pub position_m: Vector3<f64>,
    /// Body → mocap rotation.
    pub attitude: UnitQuaternion<f64>,
}

/// Where the base and the attachment point are, as seen by the mocap system.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapFrame {
    /// The base frame's origin (the tether exit point) in the mocap frame (m).
    pub base_origin_m: Vector3<f64>,
    /// The base frame's x axis, counter-clockwise from the mocap x axis about the common
    /// z (up) axis (rad).
    pub base_yaw_rad: f64,
    /// The tether attachment point in the tracked body's frame (m).
    pub attach_body_m: Vector3<f64>,
}

impl MocapFrame {
    /// The attachment point of one mocap sample in the base frame (m).
    pub fn attachment_in_base(&self, s: &MocapSample) -> Vector3<f64> {
        let p_mocap = s.position_m + s.attitude * self.attach_body_m;
        Rotation3::from_axis_angle(&Vector3::z_axis(), -self.base_yaw_rad)
            * (p_mocap - self.base_origin_m)
    }

    /// The inverse, for tests and simulated mocap data: the body origin in the mocap frame
    /// (m) whose attachment point is `p_base_m`, at body attitude `attitude` (body →
    /// mocap).
    pub fn body_in_mocap(
        &self,
        p_base_m: &Vector3<f64>,
        attitude: &UnitQuaternion<f64>,
    ) -> Vector3<f64> {
        let p_mocap = Rotation3::from_axis_angle(&Vector3::z_axis(), self.base_yaw_rad) * p_base_m
            + self.base_origin_m;
        p_mocap - attitude * self.attach_body_m
    }

    /// A body attitude given in the base frame (body → base) as seen by the mocap system.
    pub fn attitude_in_mocap(&self, q_body_to_base: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.base_yaw_rad) * q_body_to_base
    }
}

/// What is wrong with a mocap CSV.
#[derive(Debug, thiserror::Error)]
pub enum MocapError {
    /// Reading failed.
    #[error("{file}: {source}")]
    Io {
        /// File name.
        file: String,
        /// The error.
        source: std::io::Error,
    },
    /// Malformed content.
    #[error("{file}:{line}: column `{column}`: {message}")]
    Malformed {
        /// File name.
        file: String,
        /// 1-based line.
        line: usize,
        /// Column name.
        column: String,
        /// What is wrong.
        message: String,
    },
    /// Too little data, or no motion to align.
    #[error("{0}")]
    Alignment(String),
}

/// The columns of a mocap CSV (order free, extra columns ignored).
pub const MOCAP_COLUMNS: [&str; 8] = ["t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"];

/// Parses a mocap CSV from any reader (`name` in messages): header with
/// [`MOCAP_COLUMNS`], one pose per row, time non-decreasing. A row with an empty cell is a
/// dropout of the tracker and is skipped.
pub fn parse_mocap<R: Read>(reader: R, name: &str) -> Result<Vec<MocapSample>, MocapError> {
    let err = |line: usize, column: &str, message: String| MocapError::Malformed {
        file: name.to_string(),
        line,
        column: column.to_string(),
        message,
    };
    let mut lines = BufReader::new(reader).lines().enumerate();
    let mut idx = [0usize; 8];
    let width = loop {
        let Some((i, l)) = lines.next() else {
            return Err(err(1, "header", "empty file, no header row".into()));
        };
        let l = l.map_err(|source| MocapError::Io {
            file: name.into(),
            source,
        })?;
        let l = l.trim_start_matches('\u{feff}');
        if l.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = l.split(',').map(str::trim).collect();
        for (k, c) in MOCAP_COLUMNS.iter().enumerate() {
            idx[k] = cells.iter().position(|x| x == c).ok_or_else(|| {
                err(
                    i + 1,
                    c,
                    "required column is missing from the header".into(),
                )
            })?;
        }
        break cells.len();
    };
    let mut out: Vec<MocapSample> = Vec::new();
    for (i, l) in lines {
        let l = l.map_err(|source| MocapError::Io {
            file: name.into(),
            source,
        })?;
        if l.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = l.split(',').map(str::trim).collect();
        if cells.len() != width {
            return Err(err(
                i + 1,
                "row",
                format!("row has {} cells, the header {width}", cells.len()),
            ));
        }
        if idx.iter().any(|&k| cells[k].is_empty()) {
            continue;
        }
        let mut v = [0.0; 8];
        for (k, &pos) in idx.iter().enumerate() {
            v[k] = match cells[pos].parse::<f64>() {
                Ok(x) if x.is_finite() => x,
                _ => {
                    return Err(err(
                        i + 1,
                        MOCAP_COLUMNS[k],
                        format!("not a finite number: {:?}", cells[pos]),
                    ))
                }
            };
        }
        if out.last().is_some_and(|p| v[0] < p.t_s) {
            return Err(err(i + 1, "t_s", format!("time goes backwards ({})", v[0])));
        }
        let Some(attitude) = unit_quaternion([v[4], v[5], v[6], v[7]]) else {
            let norm = nalgebra::Quaternion::new(v[4], v[5], v[6], v[7]).norm();
            return Err(err(
                i + 1,
                "qw",
                format!("quaternion norm {norm:.4} is not 1"),
            ));
        };
        out.push(MocapSample {
            t_s: v[0],
            position_m: Vector3::new(v[1], v[2], v[3]),
            attitude,
        });
    }
    Ok(out)
}

/// Writes mocap samples as a mocap CSV ([`MOCAP_COLUMNS`]).
pub fn write_mocap<W: std::io::Write>(mut w: W, samples: &[MocapSample]) -> std::io::Result<W> {
    writeln!(w, "{}", MOCAP_COLUMNS.join(","))?;
    for s in samples {
        let (p, q) = (s.position_m, s.attitude.quaternion());
        writeln!(
            w,
            "{},{},{},{},{},{},{},{}",
            s.t_s, p.x, p.y, p.z, q.w, q.i, q.j, q.k
        )?;
    }
    w.flush()?;
    Ok(w)
}

/// A mocap attitude `(w, x, y, z)` as a rotation: finite, with a norm within 1 % of 1
/// (then normalised), else `None`. The mocap CSV and the live MAVLink path share it.
pub fn unit_quaternion(q_wxyz: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    let q = nalgebra::Quaternion::new(q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3]);
    (q_wxyz.iter().all(|c| c.is_finite()) && (q.norm() - 1.0).abs() <= 0.01)
        .then(|| UnitQuaternion::from_quaternion(q))
}

/// The world frame a MAVLink mocap message is given in, by the way it is turned z-up into
/// the mocap frame of [`MocapFrame`] (docs/mocap.md, "Live"): each z-down frame becomes
/// its z-up sibling as MAVLink and ROS REP 147 pair them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorldFrame {
    /// North-East-Down (ATT_POS_MOCAP; ODOMETRY `LOCAL_NED`, `MOCAP_NED`, …): the mocap
    /// frame is its East-North-Up twin, `(x, y, z) = (y_ned, x_ned, −z_ned)`.
    Ned,
    /// Forward-Right-Down (ODOMETRY `LOCAL_FRD`): the mocap frame is its
    /// Forward-Left-Up twin, `(x, y, z) = (x_frd, −y_frd, −z_frd)`.
    Frd,
    /// Already z up (ODOMETRY `LOCAL_ENU`, `LOCAL_FLU`, `MOCAP_ENU`, …): the mocap frame
    /// itself.
    ZUp,
}

/// The body frame a MAVLink mocap attitude rotates from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyFrame {
    /// Forward-Right-Down (ATT_POS_MOCAP as PX4 reads it; ODOMETRY `BODY_FRD`): turned into
    /// the tracked body's Forward-Left-Up frame, `(x, −y, −z)`.
    Frd,
    /// Forward-Left-Up (ODOMETRY `BODY_FLU`): the tracked body's frame itself.
    Flu,
}

/// The rotation taking a vector in `w` to the z-up mocap frame.
fn world_to_mocap(w: WorldFrame) -> Matrix3<f64> {
    match w {
        WorldFrame::Ned => Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0),
        WorldFrame::Frd => Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
        WorldFrame::ZUp => Matrix3::identity(),
    }
}

/// The rotation taking a vector in the tracked body's FLU frame to `b`.
fn body_from_flu(b: BodyFrame) -> Matrix3<f64> {
    match b {
        BodyFrame::Frd => Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
        BodyFrame::Flu => Matrix3::identity(),
    }
}

/// A pose as a MAVLink mocap message carries it — `position_m` in `world`, the attitude
/// `q_wxyz` rotating `body` into `world` — as a [`MocapSample`] in the z-up mocap frame
/// (body FLU → mocap), stamped `t_s`; `None` when a number is not finite or the
/// quaternion is not a unit one ([`unit_quaternion`]).
pub fn pose_from_mavlink(
    t_s: f64,
    position_m: [f64; 3],
    q_wxyz: [f64; 4],
    world: WorldFrame,
    body: BodyFrame,
) -> Option<MocapSample> {
    let q = unit_quaternion(q_wxyz)?;
    if !position_m.iter().all(|c| c.is_finite()) {
        return None;
    }
    let w = world_to_mocap(world);
    // body FLU → mocap = (world → mocap) · (body → world) · (body FLU → body); every
    // factor is a proper rotation, so the product is one.
    let r = w * q.to_rotation_matrix().matrix() * body_from_flu(body);
    Some(MocapSample {
        t_s,
        position_m: w * Vector3::from(position_m),
        attitude: UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    })
}

/// The live ground truth of the daemon: the newest mocap pose (already the attachment
/// point in the base frame, stamped on the daemon clock when it arrived) and the
/// longest time it may be from the sample it is written with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveTruth {
    /// `[mocap] max_age_ms` (s): a pose further from a sample's time is not its truth.
    max_age_s: f64,
    /// The newest pose: arrival time (s) and the attachment point in the base frame (m).
    latest: Option<(f64, [f64; 3])>,
}

impl LiveTruth {
    /// No pose yet; poses at most `max_age_s` from a sample are its truth.
    pub fn new(max_age_s: f64) -> Self {
        Self {
            max_age_s,
            latest: None,
        }
    }

    /// A pose arrived at `t_s` (daemon clock): it replaces the previous one unless older.
    pub fn push(&mut self, t_s: f64, p_base_m: [f64; 3]) {
        if self.latest.is_none_or(|(t, _)| t_s >= t) {
            self.latest = Some((t_s, p_base_m));
        }
    }

    /// The truth of a sample stamped `t_s`: the newest pose when it is at most
    /// `max_age_s` from it (either side: a pose may arrive between a reading and its
    /// estimate), else `None` (a tracking dropout, or the mocap stream stopped).
    pub fn at(&self, t_s: f64) -> Option<[f64; 3]> {
        self.latest
            .filter(|(t, _)| (t_s - t).abs() <= self.max_age_s)
            .map(|(_, p)| p)
    }
}

/// A time series of positions (s, m), in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MocapTrack {
    /// Times (s).
    pub t_s: Vec<f64>,
    /// Positions (m).
    pub p_m: Vec<Vector3<f64>>,
}

impl MocapTrack {
    /// The position at `t_s`, linearly interpolated between the two samples around it when
    /// they are at most `max_gap_s` apart; `None` outside the track or across a dropout.
    pub fn at(&self, t_s: f64, max_gap_s: f64) -> Option<Vector3<f64>> {
        let k = self.t_s.partition_point(|&t| t <= t_s);
        if k == 0 {
            return None;
        }
        if self.t_s[k - 1] == t_s {
            return Some(self.p_m[k - 1]);
        }
        if k == self.t_s.len() {
            return None;
        }
        let (t0, t1) = (self.t_s[k - 1], self.t_s[k]);
        if t1 - t0 > max_gap_s {
            return None;
        }
        let w = (t_s - t0) / (t1 - t0);
        Some(self.p_m[k - 1] * (1.0 - w) + self.p_m[k] * w)
    }
}

/// The clock offset found by [`estimate_offset`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Offset {
    /// `t_log = t_mocap + offset_s` (s).
    pub offset_s: f64,
    /// Normalised correlation at the peak (1 = identical motion).
    pub correlation: f64,
}

/// Samples `track` on a grid from `t0_s` with step `dt_s`, `n` points (`None` where
/// it has no value).
fn resample(track: &MocapTrack, t0_s: f64, dt_s: f64, n: usize) -> Vec<Option<Vector3<f64>>> {
    (0..n)
        .map(|i| track.at(t0_s + i as f64 * dt_s, 0.5))
        .collect()
}

/// The offset `t_log = t_mocap + offset_s` that best aligns the motion of the log's
/// estimates (`log`, log clock) with the mocap truth (`mocap`, mocap clock, already in the
/// base frame): both are resampled on a grid of `dt_s`, their mean removed, and the
/// normalised cross-correlation of the positions (summed over the axes) is searched over
/// offsets within `±max_search_s` of the one that lines up their first samples; the peak
/// is refined by a parabola through its neighbours.
pub fn estimate_offset(
    log: &MocapTrack,
    mocap: &MocapTrack,
    dt_s: f64,
    max_search_s: f64,
) -> Result<Offset, MocapError> {
    if log.t_s.len() < 10 || mocap.t_s.len() < 10 {
        return Err(MocapError::Alignment(format!(
            "too few samples to align: {} estimates, {} mocap poses (need 10 each)",
            log.t_s.len(),
            mocap.t_s.len()
        )));
    }
    let span = |t: &MocapTrack| (t.t_s[0], t.t_s[t.t_s.len() - 1]);
    let (l0, l1) = span(log);
    let (m0, m1) = span(mocap);
    let n_log = ((l1 - l0) / dt_s) as usize + 1;
    let grid = resample(log, l0, dt_s, n_log);
    let mean = |v: &[Option<Vector3<f64>>]| {
        let (s, n) = v
            .iter()
            .flatten()
            .fold((Vector3::zeros(), 0usize), |(s, n), p| (s + p, n + 1));
        s / n.max(1) as f64
    };
    let mu_log = mean(&grid);
    // The mocap track on its own grid, from `m0 - max_search_s`, so each candidate offset
    // is an index shift.
    let lag_n = (max_search_s / dt_s).round() as i64;
    let m_start = m0 - max_search_s;
    let n_m = ((m1 - m_start) / dt_s) as usize + 1 + lag_n as usize;
    let mgrid = resample(mocap, m_start, dt_s, n_m);
    let mu_m = mean(&mgrid);
    // offset = base + k·dt, k in -lag_n..=lag_n, where base lines up the first samples.
    let base = l0 - m0;
    let score = |k: i64| -> Option<f64> {
        // log grid index i at time l0 + i dt ↔ mocap time l0 + i dt - offset
        //   = m0 - k dt + i dt ↔ mocap grid index i - k + lag_n.
        let (mut sxy, mut sxx, mut syy, mut n) = (0.0, 0.0, 0.0, 0usize);
        for (i, a) in grid.iter().enumerate() {
            let j = i as i64 - k + lag_n;
            let (Some(a), Some(Some(b))) = (a, usize::try_from(j).ok().and_then(|j| mgrid.get(j)))
            else {
                continue;
            };
            let (x, y) = (a - mu_log, b - mu_m);
            sxy += x.dot(&y);
            sxx += x.norm_squared();
            syy += y.norm_squared();
            n += 1;
        }
        // At least a fifth of the log must overlap the mocap to count.
        (n * 5 >= grid.len() && sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
    };
    let scores: Vec<Option<f64>> = (-lag_n..=lag_n).map(score).collect();
    let (best, peak) = scores
        .iter()
        .enumerate()
        .filter_map(|(i, s)| s.map(|s| (i, s)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .ok_or_else(|| {
            MocapError::Alignment(
                "the log and the mocap recording do not overlap in time within the search window"
                    .into(),
            )
        })?;
    if peak < 0.5 {
        return Err(MocapError::Alignment(format!(
            "no clear alignment: best correlation {peak:.2} (< 0.5); is it the same flight, and does the drone move?"
        )));
    }
    let mut frac = 0.0;
    if let (Some(Some(a)), Some(Some(c))) = (
        best.checked_sub(1).and_then(|i| scores.get(i)),
        scores.get(best + 1),
    ) {
        let d = a - 2.0 * peak + c;
        if d < 0.0 {
            frac = (0.5 * (a - c) / d).clamp(-0.5, 0.5);
        }
    }
    let k = best as f64 - lag_n as f64 + frac;
    Ok(Offset {
        offset_s: base + k * dt_s,
        correlation: peak,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> MocapFrame {
        MocapFrame {
            base_origin_m: Vector3::new(2.0, -1.0, 0.3),
            base_yaw_rad: 0.7,
            attach_body_m: Vector3::new(0.0, 0.0, -0.1),
        }
    }

    #[test]
    fn the_transform_and_its_inverse() {
        let f = frame();
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 1.3);
        let p = Vector3::new(1.0, 2.0, 3.0);
        let s = MocapSample {
            t_s: 0.0,
            position_m: f.body_in_mocap(&p, &q),
            attitude: q,
        };
        assert!((f.attachment_in_base(&s) - p).norm() < 1e-12);
        // Level body at the base origin plus the base's x axis: (1, 0, 0) in the base.
        let level = MocapSample {
            t_s: 0.0,
            position_m: Vector3::new(2.0 + 0.7f64.cos(), -1.0 + 0.7f64.sin(), 0.4),
            attitude: UnitQuaternion::identity(),
        };
        assert!((f.attachment_in_base(&level) - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
    }

    fn track(t: impl Iterator<Item = f64>, shift_s: f64) -> MocapTrack {
        let mut tr = MocapTrack::default();
        for t in t {
            let u = t + shift_s;
            tr.t_s.push(t);
            tr.p_m.push(Vector3::new(
                (0.3 * u).sin() * 1.5,
                (0.45 * u).cos() + 0.2 * (1.1 * u).sin(),
                2.0 + 0.3 * (0.2 * u).sin(),
            ));
        }
        tr
    }

    #[test]
    fn the_offset_is_found_within_a_sample() {
        // Log at 30 Hz over 60 s; mocap at 100 Hz on a clock 1000.37 s ahead.
        let log = track((0..1800).map(|i| i as f64 / 30.0), 0.0);
        let true_offset = -1000.37;
        let mocap = track(
            (0..6500).map(|i| i as f64 / 100.0 - 2.0 - true_offset),
            true_offset,
        );
        let o = estimate_offset(&log, &mocap, 0.01, 5.0).unwrap();
        assert!((o.offset_s - true_offset).abs() < 0.01, "{o:?}");
        assert!(o.correlation > 0.99);
        // Interpolation: exact on a sample, linear between, none across a dropout.
        assert_eq!(mocap.at(mocap.t_s[3], 0.1), Some(mocap.p_m[3]));
        assert!(mocap.at(mocap.t_s[0] - 1.0, 0.1).is_none());
        assert!(mocap.at(mocap.t_s[3] + 0.005, 0.001).is_none());
    }

    #[test]
    fn no_motion_or_no_overlap_is_an_error() {
        let log = track((0..300).map(|i| i as f64 / 30.0), 0.0);
        // The same motion on a clock 500 s ahead: offsets are searched around the one
        // lining up the starts, so it is found...
        let far = track((0..300).map(|i| 500.0 + i as f64 / 30.0), -500.0);
        let o = estimate_offset(&log, &far, 0.01, 2.0).unwrap();
        assert!((o.offset_s + 500.0).abs() < 0.01, "{o:?}");
        // ...but unrelated motion is refused.
        let mut other = far.clone();
        for (i, p) in other.p_m.iter_mut().enumerate() {
            *p = Vector3::new(((i * 7919) % 13) as f64, ((i * 104_729) % 17) as f64, 0.0);
        }
        let e = estimate_offset(&log, &other, 0.01, 2.0).unwrap_err();
        assert!(e.to_string().contains("no clear alignment"), "{e}");
    }

    /// The NED / FRD encoding of a z-up sample, written independently of
    /// [`pose_from_mavlink`] (axis by axis, as a mocap bridge does): ENU → NED is
    /// `(y, x, −z)`, and the body's FRD axes are its FLU forward, −left, −up.
    fn to_ned_frd(s: &MocapSample) -> ([f64; 3], [f64; 4]) {
        let enu_to_ned = |v: Vector3<f64>| Vector3::new(v.y, v.x, -v.z);
        let r = s.attitude.to_rotation_matrix();
        let cols = [
            enu_to_ned(r * Vector3::x()),
            enu_to_ned(-(r * Vector3::y())),
            enu_to_ned(-(r * Vector3::z())),
        ];
        let m = Matrix3::from_columns(&cols);
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        let p = enu_to_ned(s.position_m);
        ([p.x, p.y, p.z], [q.w, q.i, q.j, q.k])
    }

    #[test]
    fn mavlink_poses_are_turned_z_up_as_worked_by_hand() {
        // Level, nose East (yaw 90° in NED), at NED (2, 1, −3): in the ENU mocap frame at
        // (1, 2, 3) with the body's FLU axes on the mocap's (forward = East = x).
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let s = pose_from_mavlink(
            4.0,
            [2.0, 1.0, -3.0],
            [h, 0.0, 0.0, h],
            WorldFrame::Ned,
            BodyFrame::Frd,
        )
        .unwrap();
        assert_eq!(s.t_s, 4.0);
        assert!((s.position_m - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
        assert!(s.attitude.angle() < 1e-9, "{}", s.attitude.angle());
        // FRD world: (x, −y, −z); z-up world and FLU body: unchanged.
        let q = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.7);
        let qa = [q.w, q.i, q.j, q.k];
        let f =
            pose_from_mavlink(0.0, [1.0, 2.0, 3.0], qa, WorldFrame::Frd, BodyFrame::Flu).unwrap();
        assert!((f.position_m - Vector3::new(1.0, -2.0, -3.0)).norm() < 1e-12);
        let u =
            pose_from_mavlink(0.0, [1.0, 2.0, 3.0], qa, WorldFrame::ZUp, BodyFrame::Flu).unwrap();
        assert_eq!(u.position_m, Vector3::new(1.0, 2.0, 3.0));
        assert!(u.attitude.angle_to(&q) < 1e-12);
        // A body FRD attitude in a z-up world: the body's up is its −z (FRD).
        let d = pose_from_mavlink(
            0.0,
            [0.0; 3],
            [1.0, 0.0, 0.0, 0.0],
            WorldFrame::ZUp,
            BodyFrame::Frd,
        )
        .unwrap();
        assert!((d.attitude * Vector3::z() + Vector3::z()).norm() < 1e-12);
        // Not a pose: refused.
        for (p, q) in [
            ([f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
            ([0.0; 3], [0.0; 4]),
            ([0.0; 3], [2.0, 0.0, 0.0, 0.0]),
            ([0.0; 3], [f64::INFINITY, 0.0, 0.0, 0.0]),
        ] {
            assert!(pose_from_mavlink(0.0, p, q, WorldFrame::Ned, BodyFrame::Frd).is_none());
        }
    }

    /// Issue 13, item 2: the same mocap pose gives the same ground truth whether it comes
    /// through a mocap CSV and `merge-gt`'s path (write, parse, transform) or live as an
    /// ATT_POS_MOCAP (NED, body FRD, `f32` on the wire) through [`pose_from_mavlink`].
    #[test]
    fn the_live_and_the_offline_routes_give_the_same_truth() {
        let f = frame();
        let mut samples = Vec::new();
        for i in 0..50 {
            let u = i as f64 * 0.37;
            let q = UnitQuaternion::from_euler_angles(0.3 * u.sin(), -0.2 * u.cos(), 2.0 * u);
            let p_base = Vector3::new(1.5 * u.cos(), 1.2 * u.sin(), 2.0 + 0.4 * u.sin());
            samples.push(MocapSample {
                t_s: 0.01 * i as f64,
                position_m: f.body_in_mocap(&p_base, &q),
                attitude: q,
            });
        }
        let csv = write_mocap(Vec::new(), &samples).unwrap();
        let parsed = parse_mocap(csv.as_slice(), "m.csv").unwrap();
        assert_eq!(parsed.len(), samples.len());
        for (s, offline) in samples.iter().zip(&parsed) {
            let (p, q) = to_ned_frd(s);
            // On the wire: f32.
            let p32 = p.map(|c| f64::from(c as f32));
            let q32 = q.map(|c| f64::from(c as f32));
            let live = pose_from_mavlink(s.t_s, p32, q32, WorldFrame::Ned, BodyFrame::Frd).unwrap();
            let (a, b) = (f.attachment_in_base(offline), f.attachment_in_base(&live));
            assert!((a - b).norm() < 2e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn the_live_truth_is_the_newest_pose_within_its_age() {
        let mut l = LiveTruth::new(0.05);
        assert_eq!(l.at(1.0), None);
        l.push(1.0, [1.0, 2.0, 3.0]);
        assert_eq!(l.at(1.0), Some([1.0, 2.0, 3.0]));
        assert_eq!(l.at(1.049), Some([1.0, 2.0, 3.0]));
        assert_eq!(l.at(0.96), Some([1.0, 2.0, 3.0]));
        assert_eq!(l.at(1.051), None, "older than its age");
        l.push(1.02, [4.0, 5.0, 6.0]);
        l.push(1.01, [7.0, 8.0, 9.0]); // out of order: not newer, ignored
        assert_eq!(l.at(1.03), Some([4.0, 5.0, 6.0]));
        assert_eq!(l.at(2.0), None, "the stream stopped");
    }

    #[test]
    fn mocap_csv_errors_name_line_and_column() {
        let ok = "t_s,x_m,y_m,z_m,qw,qx,qy,qz,extra\n0,1,2,3,1,0,0,0,z\n0.01,,,,,,,,z\n0.02,1,2,3,1,0,0,0,z\n";
        let s = parse_mocap(ok.as_bytes(), "m.csv").unwrap();
        assert_eq!(s.len(), 2, "the dropout row is skipped");
        let e = |t: &str| parse_mocap(t.as_bytes(), "m.csv").unwrap_err().to_string();
        assert_eq!(
            e("t_s,x_m,y_m,qw,qx,qy,qz\n"),
            "m.csv:1: column `z_m`: required column is missing from the header"
        );
        assert!(e("t_s,x_m,y_m,z_m,qw,qx,qy,qz\n0,1,abc,3,1,0,0,0\n")
            .starts_with("m.csv:2: column `y_m`"));
        assert!(
            e("t_s,x_m,y_m,z_m,qw,qx,qy,qz\n0,1,2,3,2,0,0,0\n").starts_with("m.csv:2: column `qw`")
        );
        assert!(
            e("t_s,x_m,y_m,z_m,qw,qx,qy,qz\n1,1,2,3,1,0,0,0\n0,1,2,3,1,0,0,0\n")
                .starts_with("m.csv:3: column `t_s`")
        );
        assert!(e("").starts_with("m.csv:1: column `header`"));
    }
}
