//! The offline subcommands driven through the real binary: output formats, exit codes and
//! one-line error messages for bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tetherloc::estimator::catenary::{position, TetherMeasurement};
use tetherloc::flightlog::{LogRow, LogWriter};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tetherloc"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A fresh directory under the target dir for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("cli-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A log whose ground truth is the catenary position plus a known offset, so evaluate's
/// RMSE must come out as the offset's norm. Every 10th row has no ground truth.
fn write_offset_log(path: &Path, n: usize, offset: [f64; 3]) {
    let mut w = LogWriter::new(std::fs::File::create(path).unwrap()).unwrap();
    for i in 0..n {
        let m = TetherMeasurement {
            alpha_o_rad: 0.01 * i as f64,
            beta_o_rad: 0.5,
            beta_d_rad: 0.9,
            length_m: 3.0,
        };
        let p = position(&m);
        let gt = (i % 10 != 9).then(|| [p.x + offset[0], p.y + offset[1], p.z + offset[2]]);
        w.write(&LogRow {
            t_s: 0.02 * i as f64,
            alpha_o_rad: m.alpha_o_rad,
            beta_o_rad: m.beta_o_rad,
            beta_d_rad: Some(m.beta_d_rad),
            gimbal: None,
            q_wxyz: None,
            length_m: m.length_m,
            tension_n: Some(3.5),
            gt_m: gt,
            base_attitude: None,
        })
        .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn solve_json_on_the_table_ii_sample() {
    let o = run(&[
        "solve",
        "--alpha-o",
        "1.774",
        "--beta-o",
        "0.841",
        "--beta-d",
        "1.117",
        "--length",
        "4.284",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert!((v["x_m"].as_f64().unwrap() + 0.46693).abs() < 1e-5);
    assert!((v["y_m"].as_f64().unwrap() - 2.26614).abs() < 1e-5);
    assert!((v["z_m"].as_f64().unwrap() - 3.58959).abs() < 1e-5);
    assert_eq!(v["status"], "ok");
    let cov = v["cov_m2"].as_array().unwrap();
    assert_eq!(cov.len(), 3);
    assert!((cov[1][1].as_f64().unwrap().sqrt() - 0.0632).abs() < 5e-4);
}

#[test]
fn solve_impossible_input_fails_with_one_line() {
    for args in [
        [
            "--alpha-o",
            "0",
            "--beta-o",
            "1.0",
            "--beta-d",
            "0.2",
            "--length",
            "3",
        ],
        [
            "--alpha-o",
            "0",
            "--beta-o",
            "0.5",
            "--beta-d",
            "0.9",
            "--length",
            "-1",
        ],
        [
            "--alpha-o",
            "nan",
            "--beta-o",
            "0.5",
            "--beta-d",
            "0.9",
            "--length",
            "3",
        ],
    ] {
        let mut all = vec!["solve"];
        all.extend_from_slice(&args);
        let o = run(&all);
        assert!(!o.status.success());
        let err = stderr(&o);
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.starts_with("tetherloc: error: "), "{err}");
    }
}

#[test]
fn replay_writes_one_row_per_sample() {
    let dir = scratch("replay");
    let log = dir.join("f.csv");
    write_offset_log(&log, 50, [0.0; 3]);
    let out = dir.join("out.csv");
    let o = run(&["replay", log.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t_s,x_m,y_m,z_m,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,status"
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 50);
    let cells: Vec<&str> = rows[3].split(',').collect();
    assert_eq!(cells.len(), 11);
    assert_eq!(cells[10], "ok");
    assert!((cells[0].parse::<f64>().unwrap() - 0.06).abs() < 1e-12);
    // Same to stdout.
    let o = run(&["replay", log.to_str().unwrap()]);
    assert_eq!(stdout(&o), text);
}

#[test]
fn impossible_tether_states_are_rejected_never_ok() {
    // Issue 14: βo = −1.5 rad went out 3.14 m below the ground as `ok`; a single 100 m
    // length glitch went out 84 m away; length_m = 1e300 gave `ok` with a NaN covariance.
    let dir = scratch("implausible");
    let log = dir.join("f.csv");
    let mut w = LogWriter::new(std::fs::File::create(&log).unwrap()).unwrap();
    for i in 0..60 {
        let (beta_o_rad, length_m) = match i {
            20 => (-1.5, 3.0),
            30 => (0.5, 100.0),
            40 => (0.5, 1e300),
            _ => (0.5, 3.0 + 0.005 * i as f64),
        };
        w.write(&LogRow {
            t_s: 0.02 * i as f64,
            alpha_o_rad: 0.3,
            beta_o_rad,
            beta_d_rad: Some(0.9),
            gimbal: None,
            q_wxyz: None,
            length_m,
            tension_n: Some(3.5),
            gt_m: None,
            base_attitude: None,
        })
        .unwrap();
    }
    w.finish().unwrap();
    let o = run(&["replay", log.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    let status: Vec<&str> = text
        .lines()
        .skip(1)
        .map(|l| l.rsplit(',').next().unwrap())
        .collect();
    assert_eq!(status.len(), 60);
    assert_eq!(status[20], "rejected:beta_o_guide");
    assert_eq!(status[30], "rejected:held_jump");
    assert_eq!(status[40], "rejected:envelope");
    // Everything else goes out, and every estimate that does is finite.
    for (i, st) in status.iter().enumerate() {
        if ![20, 30, 40].contains(&i) {
            assert_eq!(*st, "ok", "row {i}");
        }
    }
    for line in text.lines().skip(1).filter(|l| l.ends_with(",ok")) {
        let v: Vec<f64> = line
            .split(',')
            .take(10)
            .map(|c| c.parse().unwrap())
            .collect();
        assert!(v.iter().all(|x| x.is_finite()) && v[3] > -1.0, "{line}");
    }
}

#[test]
fn train_refuses_more_samples_than_its_cap() {
    let dir = scratch("train-cap");
    let log = dir.join("f.csv");
    write_offset_log(&log, 100, [0.01, 0.0, 0.0]);
    let model = dir.join("m.json");
    let o = run(&[
        "train",
        log.to_str().unwrap(),
        "-o",
        model.to_str().unwrap(),
        "--max-samples",
        "50",
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("more than --max-samples 50") && err.contains("f.csv"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(!model.exists());
}

#[test]
fn evaluate_reports_known_error_and_skips_rows_without_truth() {
    let dir = scratch("evaluate");
    let (a, b) = (dir.join("a.csv"), dir.join("b.csv"));
    write_offset_log(&a, 100, [0.03, 0.0, -0.04]); // |offset| = 0.05
    write_offset_log(&b, 40, [0.0, 0.1, 0.0]);
    let o = run(&[
        "evaluate",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    let f = &v["flights"];
    assert_eq!(f[0]["samples"], 100);
    assert_eq!(f[0]["skipped_no_gt"], 10);
    assert!((f[0]["rmse_m"].as_f64().unwrap() - 0.05).abs() < 1e-9);
    assert!((f[0]["duration_s"].as_f64().unwrap() - 1.98).abs() < 1e-9);
    assert!((f[1]["rmse_m"].as_f64().unwrap() - 0.1).abs() < 1e-9);
    assert!(f[0]["nees_mean"].as_f64().unwrap() > 0.0);
    assert!(f[0]["nees_in95"].as_f64().unwrap() <= 1.0);
    let ov = &v["overall"];
    // Pooled: 90 samples at 0.05 and 36 at 0.1.
    let pooled = ((90.0 * 0.0025 + 36.0 * 0.01) / 126.0f64).sqrt();
    assert!((ov["rmse_m"].as_f64().unwrap() - pooled).abs() < 1e-9);
    assert!((ov["mean_flight_rmse_m"].as_f64().unwrap() - 0.075).abs() < 1e-9);
    assert_eq!(ov["skipped_no_gt"], 14);
    // The text table names both flights and the overall row.
    let o = run(&["evaluate", a.to_str().unwrap(), b.to_str().unwrap()]);
    let t = stdout(&o);
    assert!(
        t.contains("a.csv") && t.contains("b.csv") && t.contains("overall"),
        "{t}"
    );
}

/// A real flight without motion capture: evaluate says there is no truth and fails
/// (it used to print RMSE 0.0000 and exit 0); replay of the same log still works.
#[test]
fn evaluate_without_ground_truth_says_so_and_fails() {
    let dir = scratch("evaluate-no-gt");
    let (a, b) = (dir.join("with.csv"), dir.join("none.csv"));
    write_offset_log(&a, 20, [0.0, 0.0, 0.05]);
    let text = std::fs::read_to_string(&a).unwrap();
    // The same rows with every ground-truth cell empty.
    let bare: String = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            let mut cells: Vec<&str> = l.split(',').collect();
            if i > 0 {
                let n = cells.len();
                for c in &mut cells[n - 3..] {
                    *c = "";
                }
            }
            cells.join(",") + "\n"
        })
        .collect();
    std::fs::write(&b, bare).unwrap();
    for args in [
        vec!["evaluate", b.to_str().unwrap()],
        vec![
            "evaluate",
            a.to_str().unwrap(),
            b.to_str().unwrap(),
            "--json",
        ],
    ] {
        let o = run(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        assert!(stdout(&o).is_empty(), "{}", stdout(&o));
        let e = stderr(&o);
        assert!(
            e.contains("none.csv: no ground truth") && e.contains("20 rows"),
            "{e}"
        );
    }
    let o = run(&["replay", b.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).lines().count(), 21);
    assert!(run(&["evaluate", a.to_str().unwrap()]).status.success());
}

#[test]
fn bad_logs_fail_with_file_line_and_column() {
    let dir = scratch("bad");
    let h = "t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m,gt_x_m,gt_y_m,gt_z_m\n";
    let good = "0,1,0.5,0.9,3,0,0,1\n";
    let cases = [
        (
            "truncated",
            format!("{h}{good}0.1,1,0.5\n"),
            ":3: column `beta_d_rad`: truncated row",
        ),
        (
            "text",
            format!("{h}{good}0.1,1,high,0.9,3,0,0,1\n"),
            ":3: column `beta_o_rad`: not a number",
        ),
        (
            "nan",
            format!("{h}{good}0.1,NaN,0.5,0.9,3,0,0,1\n"),
            ":3: column `alpha_o_rad`: non-finite value NaN",
        ),
        (
            "missing",
            "t_s,alpha_o_rad,beta_d_rad,length_m\n0,1,0.9,3\n".to_string(),
            ":1: column `beta_o_rad`: required column is missing",
        ),
    ];
    for (name, text, want) in cases {
        let path = dir.join(format!("{name}.csv"));
        std::fs::write(&path, text).unwrap();
        for cmd in ["replay", "evaluate"] {
            let o = run(&[cmd, path.to_str().unwrap()]);
            assert!(!o.status.success(), "{cmd} {name}");
            let err = stderr(&o);
            assert!(
                err.contains(&format!("{}{want}", path.display())),
                "{cmd} {name}: {err}"
            );
            assert_eq!(err.trim().lines().count(), 1, "{err}");
            assert!(!err.contains("panicked"), "{err}");
        }
    }
    let o = run(&["evaluate", dir.join("absent.csv").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("absent.csv"));
}

#[test]
fn config_typo_names_key_and_file() {
    let dir = scratch("config");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[sensors]\nsigma_beta_0_rad = 0.01\n").unwrap();
    let o = run(&[
        "--config",
        cfg.to_str().unwrap(),
        "solve",
        "--alpha-o",
        "0",
        "--beta-o",
        "0.5",
        "--beta-d",
        "0.9",
        "--length",
        "3",
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("bad.toml") && err.contains("sigma_beta_0_rad"),
        "{err}"
    );
    // The shipped config works.
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/config.toml");
    let o = run(&[
        "--config",
        shipped,
        "solve",
        "--alpha-o",
        "0",
        "--beta-o",
        "0.5",
        "--beta-d",
        "0.9",
        "--length",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn sitl_refuses_a_truth_record_it_cannot_write_before_it_links() {
    let o = run(&[
        "sitl",
        "--px4",
        "udpin:127.0.0.1:0",
        "--duration",
        "1",
        "--record-truth",
        "/nonexistent/truth-live.csv",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("--record-truth") && e.contains("/nonexistent/truth-live.csv"),
        "{e}"
    );
}

#[test]
fn a_missing_config_file_is_one_error_naming_it_once() {
    let o = run(&[
        "--config",
        "/nonexistent/tetherloc.toml",
        "sim",
        "-o",
        "/dev/null",
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert_eq!(e.lines().count(), 1, "{e}");
    assert!(e.contains("/nonexistent/tetherloc.toml"), "{e}");
    assert_eq!(e.matches("No such file or directory").count(), 1, "{e}");
}

#[test]
fn sim_refuses_an_unknown_physics_or_part_and_writes_nothing() {
    let dir = scratch("sim-physics");
    let out = dir.join("f.csv");
    let o = run(&[
        "sim",
        "--physics",
        "soft-tether+wobbly",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("--physics") && e.contains("unknown physics variant \"wobbly\""),
        "{e}"
    );
    assert!(!out.exists(), "wrote a log for a refused variant");
    let camp = dir.join("camp");
    let o = run(&[
        "sim",
        "--campaign",
        camp.to_str().unwrap(),
        "--parts",
        "test,tset",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown part \"tset\""),
        "{}",
        stderr(&o)
    );
    assert!(!camp.exists(), "wrote a campaign for a refused part");
}

#[test]
fn sim_to_stdout_with_dash_and_no_negative_zero_time() {
    let dir = scratch("sim-dash");
    let o = bin()
        .args(["sim", "--laps", "0.2", "-o", "-"])
        .current_dir(&dir)
        .output()
        .expect("binary runs");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!dir.join("-").exists(), "wrote a file named -");
    let text = stdout(&o);
    let mut lines = text.lines();
    assert!(lines.next().unwrap().starts_with("t_s,alpha_o_rad,"));
    let first = lines.next().expect("a data row");
    assert!(first.starts_with("0,"), "first row: {first}");
    assert!(text.lines().count() > 100);
}

#[test]
fn a_closed_stdout_ends_replay_quietly() {
    let dir = scratch("pipe");
    let log = dir.join("f.csv");
    write_offset_log(&log, 20_000, [0.0; 3]);
    let mut child = bin()
        .args(["replay", log.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("binary runs");
    // Read one line, then close the pipe as `head -1` does.
    let mut out = child.stdout.take().unwrap();
    let mut buf = [0u8; 64];
    let _ = std::io::Read::read(&mut out, &mut buf).unwrap();
    drop(out);
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "status {:?}: {}", o.status, stderr(&o));
    assert!(!stderr(&o).contains("Broken pipe"), "{}", stderr(&o));
}

#[test]
fn evaluate_markdown_to_stdout_is_the_only_output() {
    let dir = scratch("md");
    let log = dir.join("f.csv");
    write_offset_log(&log, 200, [0.01, 0.0, 0.0]);
    let l = log.to_str().unwrap();
    let o = run(&["evaluate", l, "--markdown", "-"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("| "), "no Markdown table:\n{text}");
    assert!(
        !text.contains("mean of flight RMSEs"),
        "the text table was printed too:\n{text}"
    );
    let o = run(&["evaluate", l, "--markdown", "-", "--json"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--markdown"), "{}", stderr(&o));
}

/// `--solver both`: each solver's table, then side by side. The offset log's drone-side
/// angle (0.9 rad) is 9σ from what its 3.5 N predicts (0.65 rad), so every fused solve
/// falls back to the closed form and both give the offset as RMSE.
#[test]
fn evaluate_compares_the_solvers_and_refuses_what_it_cannot_do() {
    let dir = scratch("solver");
    let log = dir.join("f.csv");
    write_offset_log(&log, 200, [0.01, 0.0, 0.0]);
    let l = log.to_str().unwrap();
    let o = run(&["evaluate", l, "--solver", "both"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    for want in [
        "== solver: closed_form ==",
        "== solver: fused ==",
        "== side by side (pooled) ==",
        "fused: 0 estimates; closed form instead: 0 without tension, 200 inconsistent",
    ] {
        assert!(text.contains(want), "no `{want}` in:\n{text}");
    }
    let o = run(&["evaluate", l, "--solver", "both", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
    let (c, f) = (&v["closed_form"]["overall"], &v["fused"]["overall"]);
    assert_eq!(f["fusion"]["inconsistent"], 200);
    assert_eq!(c["solver"], "closed_form");
    let (rc, rf) = (c["rmse_m"].as_f64().unwrap(), f["rmse_m"].as_f64().unwrap());
    assert!(
        (rc - 0.01).abs() < 1e-9 && (rf - rc).abs() < 1e-12,
        "{rc} {rf}"
    );
    // A GP model corrects the estimator it was trained on: this one (written before
    // models recorded theirs) the closed form's, so the fused solver refuses it, named
    // (`--solver fused`) or by default, and `both` refuses any model.
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/gp16.model.json");
    for args in [
        &["evaluate", l, "--solver", "fused", "--model", model][..],
        &["evaluate", l, "--model", model][..],
    ] {
        let o = run(args);
        assert!(!o.status.success(), "{args:?}");
        assert!(
            stderr(&o).contains(
                "model trained on the residuals of the closed_form estimate, this run's estimator is fused"
            ),
            "{}",
            stderr(&o)
        );
    }
    // `both` with a model: the estimator it corrects runs with it, the other without, and
    // the corrected estimate gets its own side-by-side row against the closed form.
    let o = run(&["evaluate", l, "--solver", "both", "--model", model]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    let side = text
        .split("== side by side (pooled) ==")
        .nth(1)
        .unwrap_or_else(|| panic!("no side by side in:\n{text}"));
    let rows: Vec<&str> = side
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    assert_eq!(rows.len(), 4, "header and three rows:\n{side}");
    assert!(
        rows[1].starts_with("closed_form ") && rows[1].ends_with("+0.0%"),
        "{side}"
    );
    assert!(rows[2].starts_with("closed_form+gp "), "{side}");
    assert!(rows[3].starts_with("fused "), "{side}");
    let fused_part = text.split("== solver: fused ==").nth(1).unwrap();
    let fused_table = fused_part.split("== side by side").next().unwrap();
    assert!(
        !fused_table.contains("rmse_gp_m"),
        "the fused run took the model:\n{text}"
    );
    let o = run(&[
        "evaluate", l, "--solver", "both", "--model", model, "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
    assert!(v["closed_form"]["overall"]["rmse_gp_m"].is_f64(), "{v}");
    assert!(v["fused"]["overall"].get("rmse_gp_m").is_none(), "{v}");
    let broken = dir.join("broken.json");
    std::fs::write(&broken, "{ not a model").unwrap();
    let o = run(&[
        "evaluate",
        l,
        "--solver",
        "both",
        "--model",
        broken.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success(),
        "a broken model named on the command line must fail"
    );
    let o = run(&["evaluate", l, "--solver", "closed_form", "--model", model]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("rmse_gp_m"), "{}", stdout(&o));
    // Figures per solver only; nothing is written when refused.
    let plots = dir.join("plots");
    let o = run(&[
        "evaluate",
        l,
        "--solver",
        "both",
        "--plot",
        plots.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && !plots.exists(), "{}", stderr(&o));
    let o = run(&["evaluate", l, "--solver", "kalman"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("kalman"), "{}", stderr(&o));
}

#[test]
fn logs_are_plain_text_when_stderr_is_not_a_terminal() {
    let dir = scratch("ansi");
    let log = dir.join("f.csv");
    write_offset_log(&log, 50, [0.0; 3]);
    let o = run(&[
        "evaluate",
        log.to_str().unwrap(),
        "--plot",
        dir.join("fig").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("wrote"), "expected an info line: {e}");
    assert!(
        !e.contains('\u{1b}'),
        "ANSI escape codes in a non-terminal log: {e:?}"
    );
}

/// A recorded PX4 truth for `sitl --truth`: on the pad, then a climb of 1.5 m at 0.3 m/s
/// and a hover, level, 50 Hz.
fn write_truth_csv(path: &Path) {
    let mut s = String::from("t_s,n_m,e_m,d_m,vn_mps,ve_mps,vd_mps,qw,qx,qy,qz\n");
    for k in 0..1500 {
        let t = 0.2 + k as f64 * 0.02;
        let climb = ((t - 5.0) * 0.3).clamp(0.0, 1.5);
        let vd = if (5.0..10.0).contains(&t) { -0.3 } else { 0.0 };
        s.push_str(&format!("{t},0,0,{},0,0,{vd},1,0,0,0\n", -climb));
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn sitl_offline_turns_a_recorded_truth_into_a_flight_log() {
    let dir = scratch("sitl-truth");
    let (truth, log) = (dir.join("truth.csv"), dir.join("tether.csv"));
    write_truth_csv(&truth);
    let o = run(&[
        "sitl",
        "--truth",
        truth.to_str().unwrap(),
        "-o",
        log.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["evaluate", "--json", log.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let all = &v["overall"];
    assert!(all["evaluated"].as_u64().unwrap() > 1400, "{all}");
    // The coupling places the truth on the pad and moves the tether's end with it: the
    // estimate follows within the catenary's usual few centimetres.
    assert!(all["rmse_m"].as_f64().unwrap() < 0.10, "{all}");

    // A malformed line names the file and the line.
    let mut text = std::fs::read_to_string(&truth).unwrap();
    text.push_str("31.2,0,0,x,0,0,0,1,0,0,0\n");
    std::fs::write(&truth, text).unwrap();
    let o = run(&[
        "sitl",
        "--truth",
        truth.to_str().unwrap(),
        "-o",
        log.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("truth.csv:1502"), "{}", stderr(&o));
}

#[test]
fn bench_gp_portable_times_the_portable_path_and_names_it() {
    // Issue 15 item 6: one bench command with a flag that forces the generic path. Tiny
    // model and sample count: the output's shape is checked, never a timing.
    let args = ["bench", "gp", "--inducing", "8", "--samples", "20"];
    let forced = run(&[&args[..], &["--portable"]].concat());
    assert!(forced.status.success(), "{}", stderr(&forced));
    let out = stdout(&forced);
    assert!(
        out.contains("portable path (forced by --portable)"),
        "{out}"
    );
    assert!(out.contains("agreement portable path vs naive"), "{out}");
    let native = run(&args);
    assert!(native.status.success(), "{}", stderr(&native));
    let out = stdout(&native);
    assert!(!out.contains("forced by --portable"), "{out}");
    assert!(out.contains("--portable times it alone"), "{out}");
}

/// `train` learns the residuals of the configured estimator (or `--solver`'s) and records
/// it; a model is refused by a run of the other estimator: an error when named on the
/// command line or with `fallback = "fail"`, a warning and catenary-only with `fallback =
/// "catenary_only"`.
#[test]
fn train_records_its_base_estimator_and_a_run_of_another_refuses_it() {
    let dir = scratch("base-estimator");
    let p = |name: &str| dir.join(name).to_str().unwrap().to_string();
    for (log, seed) in [("a.csv", "1"), ("b.csv", "2")] {
        let o = run(&["sim", "--laps", "0.3", "--seed", seed, "-o", &p(log)]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let small = ["--inducing", "20", "--epochs", "5", "--batch", "300"];
    let cf_cfg = p("cf.toml");
    std::fs::write(&cf_cfg, "[estimator]\nsolver = \"closed_form\"\n").unwrap();
    // By the configuration (default: fused), and by --solver over it.
    for (pre, extra, model, base) in [
        (&[][..], &[][..], "fused.json", "fused"),
        (
            &["--config", cf_cfg.as_str()][..],
            &[][..],
            "cf.json",
            "closed_form",
        ),
        (
            &["--config", cf_cfg.as_str()][..],
            &["--solver", "fused"][..],
            "f2.json",
            "fused",
        ),
    ] {
        let mut args: Vec<&str> = pre.to_vec();
        let (a, b, m) = (p("a.csv"), p("b.csv"), p(model));
        args.extend(["train", a.as_str(), b.as_str(), "-o", m.as_str()]);
        args.extend(small);
        args.extend(extra);
        let o = run(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            stdout(&o).contains(&format!("of the {base} estimate's residuals")),
            "{}",
            stdout(&o)
        );
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(model)).unwrap()).unwrap();
        assert_eq!(v["base_estimator"], base, "{model}");
        assert_eq!(v["version"], 7);
        // Without --inputs or [gp] inputs: the seven and the rates, averaged over 2 s
        // (docs/results/gp-shifted.md, "Which is the default").
        let names = v["input_names"].as_array().unwrap();
        assert_eq!(names.len(), 11, "{model}: {names:?}");
        assert_eq!(names[10], "length_rate_m_s", "{model}");
        assert_eq!(v["motion_rate_time_constant_s"], 2.0, "{model}");
        // The catenary model error and the correction's error per axis of the tether's
        // plane, each with the isotropic fit; the correction's share, no scale.
        let cal = &v["calibration"];
        for term in ["model_error", "gp_error"] {
            let me = &cal[term];
            for axis in ["lateral", "radial", "vertical"] {
                assert!(me["plane"][axis]["per_length"].is_number(), "{model}: {me}");
            }
            assert!(me["floor_m"].is_number(), "{model}: {me}");
        }
        let share = cal["gp_error_share_of_correction"].as_f64().unwrap();
        assert!((0.0..=1.5).contains(&share), "{model}: {share}");
        assert!(cal.get("covariance_scale").is_none(), "{model}: {cal}");
    }
    let (a, fused, cf) = (p("a.csv"), p("fused.json"), p("cf.json"));
    // Each model with its own estimator: corrected columns.
    for args in [
        &["evaluate", a.as_str(), "--model", fused.as_str()][..],
        &[
            "evaluate",
            a.as_str(),
            "--solver",
            "closed_form",
            "--model",
            cf.as_str(),
        ][..],
    ] {
        let o = run(args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        assert!(stdout(&o).contains("rmse_gp_m"), "{}", stdout(&o));
    }
    // Named on the command line for the other estimator: an error, for replay too.
    let mismatch =
        "model trained on the residuals of the closed_form estimate, this run's estimator is fused";
    let out = p("r.csv");
    for args in [
        &["evaluate", a.as_str(), "--model", cf.as_str()][..],
        &[
            "replay",
            a.as_str(),
            "--model",
            cf.as_str(),
            "-o",
            out.as_str(),
        ][..],
        &[
            "evaluate",
            a.as_str(),
            "--solver",
            "closed_form",
            "--model",
            fused.as_str(),
        ][..],
    ] {
        let o = run(args);
        assert!(!o.status.success(), "{args:?}");
        let e = stderr(&o);
        assert!(
            e.contains(mismatch)
                || e.contains("of the fused estimate, this run's estimator is closed_form"),
            "{args:?}: {e}"
        );
        assert_eq!(e.lines().count(), 1, "{e}");
    }
    // Named in [gp] model: as `fallback` says.
    let lazy = p("lazy.toml");
    std::fs::write(&lazy, format!("[gp]\nmodel = {cf:?}\n")).unwrap();
    let o = run(&["--config", lazy.as_str(), "evaluate", a.as_str()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stdout(&o).contains("rmse_gp_m"), "{}", stdout(&o));
    assert!(
        stderr(&o).contains("GP model refused") && stderr(&o).contains(mismatch),
        "{}",
        stderr(&o)
    );
    let strict = p("strict.toml");
    std::fs::write(
        &strict,
        format!("[gp]\nmodel = {cf:?}\nfallback = \"fail\"\n"),
    )
    .unwrap();
    let o = run(&["--config", strict.as_str(), "evaluate", a.as_str()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains(mismatch), "{}", stderr(&o));
}
