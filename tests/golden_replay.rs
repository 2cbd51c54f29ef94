//! Golden replay (issue 11 item 5, PX4 EKF2's "change indication"): the real binary
//! replays a short committed log, and its output is compared value by value with the
//! committed output, so any change in behaviour shows as a list of differing cells.
//!
//! The files are in `tests/golden/` (its README says how they were made). Three cases: the
//! catenary-only pipeline with the closed form (`--solver closed_form`), with the default
//! fused estimate (`estimator::fused`), and the same log with a small committed GP model
//! (16 inducing points, which corrects the closed form).
//!
//! **Blessing.** When a behaviour change is intended, regenerate the golden outputs with
//!
//! ```text
//! TETHERLOC_BLESS=1 cargo test --release --test golden_replay
//! ```
//!
//! which writes the binary's current output over `tests/golden/*.replay.csv` instead of
//! comparing (and says so on stderr), then review `git diff tests/golden/` and commit it.
//!
//! **Tolerance.** The output must be deterministic (the pipeline is pure and stateless
//! per sample: no clock, no random draws), and on one machine it is bitwise: replaying
//! twice gives identical files, and the dev-profile binary of a plain `cargo test` writes
//! the same bytes as the release one (Rust does no fast-math or FMA contraction). Across
//! x86_64 CPUs it is not: glibc picks FMA or non-FMA versions of `sin`, `exp`, `atan2`…
//! at run time, and the GP kernel has an AVX2+FMA path and a portable one (`gp.rs`). With
//! the binary run under `qemu-x86_64 -cpu Nehalem` (no AVX2, no FMA: both portable paths)
//! this test passes; positions moved by at most 2.2e-16 m and covariances by at most
//! 5.5e-15 of `sqrt(c_ii c_jj)`. The tolerances sit over five orders of magnitude above
//! that, and far below any change of the estimator's behaviour (its errors are
//! centimetres):
//!
//! * positions: `|Δ| ≤ 1e-9 m` absolute (positions are ≤ 3 m, so about 3e-10 relative);
//! * covariances: `|Δc_ij| ≤ 1e-9 · sqrt(c_ii c_jj)` with the golden row's diagonal, i.e.
//!   relative 1e-9 on the variances and a change of 1e-9 in a correlation coefficient off
//!   the diagonal. A plain relative tolerance on off-diagonal cells would be meaningless:
//!   they pass near zero through cancellation (GP case, t = 8.94 s: `cov_yz` = −4.7e-8 m²
//!   next to variances of 1e-4 m²), and the portable path changed that very cell by
//!   3.7e-13 relative, which is only 1.3e-16 of `sqrt(c_yy c_zz)`.
//!
//! Times and status strings must match exactly (`t_s` is the log's value echoed), and a
//! cell must be empty exactly where the golden one is (rejected rows).

use std::collections::BTreeSet;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Absolute tolerance on positions (m); see the module docs.
const POSITION_TOL_M: f64 = 1e-9;
/// Tolerance on covariance cells relative to `sqrt(c_ii c_jj)`; see the module docs.
const COVARIANCE_REL_TOL: f64 = 1e-9;
/// How many differing cells a failure lists.
const SHOWN_DIFFS: usize = 10;

/// Statuses the committed log is made to produce (`make_log.py`): each must appear, so
/// a re-made or re-blessed log cannot silently lose a path of the pipeline.
const EXPECTED_STATUSES: [&str; 6] = [
    "ok",
    "clamped",
    "rejected:slack",
    "rejected:bad_length",
    "rejected:impossible",
    "rejected:non_planar",
];

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn blessing() -> bool {
    std::env::var_os("TETHERLOC_BLESS").is_some_and(|v| v == "1")
}

/// Runs `tetherloc replay LOG [--model MODEL] [--solver closed_form] -o OUT` with the
/// built-in configuration and returns OUT's text.
fn replay(case: &str, log: &Path, model: Option<&Path>) -> String {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("golden-{case}.csv"));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_tetherloc"));
    cmd.arg("replay").arg(log).arg("-o").arg(&out);
    // The closed-form cases name their solver (the GP case too: its model was trained on
    // the closed form's residuals, and a run of another estimator refuses it); `fused` is
    // the built-in default.
    if case != "fused" {
        cmd.arg("--solver").arg("closed_form");
    }
    if let Some(m) = model {
        cmd.arg("--model").arg(m);
    }
    let o = cmd.output().expect("the tetherloc binary runs");
    assert!(
        o.status.success(),
        "tetherloc replay failed ({}): {}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::read_to_string(&out).unwrap_or_else(|e| panic!("{}: {e}", out.display()))
}

/// A CSV as header plus rows of cells (replay output has no quoting).
struct Table {
    /// Column names, in file order.
    header: Vec<String>,
    /// Data rows (file line `i + 2`), cells trimmed, empty cells kept as `""`.
    rows: Vec<Vec<String>>,
}

fn parse_csv(text: &str) -> Table {
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let split = |l: &str| {
        l.split(',')
            .map(|c| c.trim().to_string())
            .collect::<Vec<_>>()
    };
    let header = split(lines.next().unwrap_or(""));
    Table {
        header,
        rows: lines.map(split).collect(),
    }
}

fn col(t: &Table, name: &str) -> usize {
    t.header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {:?}", t.header))
}

/// How a column is compared.
#[derive(Clone, Copy)]
enum Kind {
    /// Exact text (`t_s`, `status`).
    Exact,
    /// Absolute tolerance (m).
    Position,
    /// Covariance cell `(i, j)`: tolerance relative to `sqrt(c_ii c_jj)`.
    Covariance(char, char),
}

fn kind(name: &str) -> Kind {
    match name {
        "x_m" | "y_m" | "z_m" => Kind::Position,
        c if c.starts_with("cov_") && c.len() == 6 => {
            let b = c.as_bytes();
            Kind::Covariance(b[4] as char, b[5] as char)
        }
        _ => Kind::Exact,
    }
}

/// Every cell where `got` differs from `golden` beyond the tolerance, as readable lines.
fn differences(golden: &Table, got: &Table) -> Vec<String> {
    let mut d = Vec::new();
    if golden.header != got.header {
        d.push(format!(
            "header: golden {:?}, got {:?}",
            golden.header.join(","),
            got.header.join(",")
        ));
        return d;
    }
    if golden.rows.len() != got.rows.len() {
        d.push(format!(
            "row count: golden {}, got {}",
            golden.rows.len(),
            got.rows.len()
        ));
    }
    let t_col = col(golden, "t_s");
    let num = |s: &str| s.parse::<f64>().ok().filter(|v| v.is_finite());
    for (r, (g, x)) in golden.rows.iter().zip(&got.rows).enumerate() {
        // Row numbers as in the file (line 1 is the header).
        let line = r + 2;
        let t = g.get(t_col).map_or("?", String::as_str);
        if g.len() != x.len() {
            d.push(format!(
                "line {line} (t_s {t}): golden has {} cells, got {}",
                g.len(),
                x.len()
            ));
            continue;
        }
        for (c, name) in golden.header.iter().enumerate() {
            let (gv, xv) = (g[c].as_str(), x[c].as_str());
            let bad = match (kind(name), gv.is_empty(), xv.is_empty()) {
                (_, true, true) => None,
                (_, true, false) | (_, false, true) => Some(String::new()),
                (Kind::Exact, ..) => (gv != xv).then(String::new),
                (k, ..) => match (num(gv), num(xv)) {
                    (Some(a), Some(b)) => {
                        let tol = match k {
                            Kind::Covariance(i, j) => {
                                let diag = |a: char| {
                                    num(&g[col(golden, &format!("cov_{a}{a}"))]).unwrap_or(0.0)
                                };
                                COVARIANCE_REL_TOL * (diag(i) * diag(j)).abs().sqrt()
                            }
                            _ => POSITION_TOL_M,
                        };
                        ((a - b).abs() > tol)
                            .then(|| format!(" (|Δ| {:.3e} > tol {tol:.3e})", (a - b).abs()))
                    }
                    _ => Some(" (not a finite number)".into()),
                },
            };
            if let Some(why) = bad {
                d.push(format!(
                    "line {line} (t_s {t}), column {name}: golden {gv:?}, got {xv:?}{why}"
                ));
            }
        }
    }
    d
}

/// Compares the binary's replay of `log` with `tests/golden/<golden>`, or rewrites the
/// golden file when blessing. Returns the parsed output.
fn check_golden(case: &str, log: &Path, model: Option<&Path>, golden: &str) -> Table {
    let text = replay(case, log, model);
    let path = golden_dir().join(golden);
    if blessing() {
        std::fs::write(&path, &text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // Straight to the process's stderr: the test harness captures `eprintln!`.
        let _ = writeln!(
            std::io::stderr().lock(),
            "TETHERLOC_BLESS=1: rewrote {} ({} bytes); review it with `git diff`",
            path.display(),
            text.len()
        );
        return parse_csv(&text);
    }
    let want = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (create it with TETHERLOC_BLESS=1 cargo test --release --test golden_replay)",
            path.display()
        )
    });
    let (want, got) = (parse_csv(&want), parse_csv(&text));
    let diffs = differences(&want, &got);
    assert!(
        diffs.is_empty(),
        "replay of {} differs from {} in {} cell(s); first {}:\n  {}\n\
         If the change is intended: TETHERLOC_BLESS=1 cargo test --release --test golden_replay",
        log.display(),
        path.display(),
        diffs.len(),
        diffs.len().min(SHOWN_DIFFS),
        diffs[..diffs.len().min(SHOWN_DIFFS)].join("\n  ")
    );
    got
}

fn statuses(t: &Table) -> BTreeSet<String> {
    let s = col(t, "status");
    t.rows.iter().map(|r| r[s].clone()).collect()
}

fn log_path() -> PathBuf {
    golden_dir().join("short_flight.csv")
}

#[test]
fn catenary_replay_matches_golden() {
    let got = check_golden("catenary", &log_path(), None, "short_flight.replay.csv");
    let seen = statuses(&got);
    for s in EXPECTED_STATUSES {
        assert!(seen.contains(s), "no `{s}` row in the replay: {seen:?}");
    }
}

/// The default estimator (`[estimator] solver = "fused"`, `estimator::fused`): the same
/// log, its own golden output; where the tension is there it must move the estimate off
/// the closed form's, and the health checks must reject the same rows.
#[test]
fn fused_replay_matches_golden() {
    let got = check_golden("fused", &log_path(), None, "short_flight.fused.replay.csv");
    let cat = parse_csv(&replay("fused-reference", &log_path(), None));
    let (x, st) = (col(&got, "x_m"), col(&got, "status"));
    let mut moved = 0;
    for (g, c) in got.rows.iter().zip(&cat.rows) {
        assert_eq!(
            g[st].starts_with("rejected"),
            c[st].starts_with("rejected"),
            "t_s {}: fused {}, closed form {}",
            g[0],
            g[st],
            c[st]
        );
        if let (Ok(a), Ok(b)) = (g[x].parse::<f64>(), c[x].parse::<f64>()) {
            moved += usize::from((a - b).abs() > 1e-4);
        }
    }
    assert!(
        moved * 2 > got.rows.len(),
        "the fused estimate moved x by > 0.1 mm in only {moved} of {} rows",
        got.rows.len()
    );
}

#[test]
fn gp_replay_matches_golden() {
    let model = golden_dir().join("gp16.model.json");
    let got = check_golden(
        "gp16",
        &log_path(),
        Some(&model),
        "short_flight.gp16.replay.csv",
    );
    // The model must actually correct: a refused model (say, a gravity mismatch) falls
    // back to catenary-only, and then this case would repeat the other one.
    let cat = parse_csv(&replay("gp16-reference", &log_path(), None));
    let x = col(&got, "x_m");
    let moved = got
        .rows
        .iter()
        .zip(&cat.rows)
        .filter(|(g, c)| match (g[x].parse::<f64>(), c[x].parse::<f64>()) {
            (Ok(a), Ok(b)) => (a - b).abs() > 1e-4,
            _ => false,
        })
        .count();
    assert!(
        moved * 2 > got.rows.len(),
        "the GP moved x by > 0.1 mm in only {moved} of {} rows",
        got.rows.len()
    );
}

/// The committed log exercises each way of giving the drone-side angle: `beta_d` only,
/// `beta_d` plus gimbal and attitude, and gimbal plus attitude (computed `beta_d`).
#[test]
fn golden_log_covers_every_drone_side_input() {
    let text = std::fs::read_to_string(log_path()).expect("the golden log is committed");
    let t = parse_csv(&text);
    let (bd, ga, qw) = (
        col(&t, "beta_d_rad"),
        col(&t, "drone_gimbal_a_rad"),
        col(&t, "qw"),
    );
    let count = |beta_d: bool, gimbal: bool| {
        t.rows
            .iter()
            .filter(|r| {
                let has = |c: usize| !r[c].is_empty();
                has(bd) == beta_d && (has(ga) && has(qw)) == gimbal
            })
            .count()
    };
    let (elevation, both, gimbal) = (count(true, false), count(true, true), count(false, true));
    assert!(
        elevation >= 2 && both >= 2 && gimbal >= 100,
        "beta_d only: {elevation}, beta_d + gimbal: {both}, gimbal only: {gimbal}"
    );
}

#[test]
fn difference_lists_cells_within_and_beyond_tolerance() {
    let h = "t_s,x_m,y_m,z_m,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,status";
    let golden = parse_csv(&format!(
        "{h}\n1,1,2,3,1e-4,0,5e-8,1e-4,0,4e-4,ok\n2,,,,,,,,,,rejected:slack\n"
    ));
    // Within tolerance everywhere: position moved by 1e-10 m, an off-diagonal (golden 0)
    // by 1e-14 = 1e-10 of sqrt(c_ii c_jj).
    let close = parse_csv(&format!(
        "{h}\n1,1.0000000001,2,3,1e-4,1e-14,5e-8,1e-4,0,4e-4,ok\n2,,,,,,,,,,rejected:slack\n"
    ));
    assert_eq!(differences(&golden, &close), Vec::<String>::new());
    let far = parse_csv(&format!(
        "{h}\n1,1.00001,2,3,1.1e-4,0,5e-8,1e-4,0,4e-4,clamped\n2,0,,,,,,,,,rejected:slack\n"
    ));
    let d = differences(&golden, &far);
    assert_eq!(d.len(), 4, "{d:#?}");
    assert!(d[0].starts_with("line 2 (t_s 1), column x_m: golden \"1\", got \"1.00001\""));
    assert!(d[1].contains("column cov_xx"));
    assert!(d[2].contains("column status: golden \"ok\", got \"clamped\""));
    assert!(d[3].starts_with("line 3 (t_s 2), column x_m: golden \"\", got \"0\""));
    let short = parse_csv(&format!("{h}\n1,1,2,3,1e-4,0,5e-8,1e-4,0,4e-4,ok\n"));
    assert_eq!(
        differences(&golden, &short)[0],
        "row count: golden 2, got 1"
    );
}
