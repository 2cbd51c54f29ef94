//! `tetherloc merge-gt` on a simulated flight with a known clock offset and a known mocap
//! frame: the offset it reports is the true one within one sample period, and the truth
//! it writes is the simulator's, so `train` and `evaluate` accept the merged log.

use std::path::{Path, PathBuf};
use std::process::Command;
use tetherloc::flightlog::{read_log, LogWriter};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tetherloc"))
}

fn ok(args: &[&str]) -> String {
    let o = bin().args(args).output().unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn the_clock_offset_and_the_frame_are_recovered() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("merge-gt");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    // The base at (2, -1, 0.3) in the mocap frame and turned 40° from its x axis, the
    // attachment 10 cm below the tracked body's origin; the mocap clock 1000.37 s ahead
    // (and, for reference, a copy on the same clock).
    let frame = [
        "--base-origin",
        "2",
        "-1",
        "0.3",
        "--base-yaw-deg",
        "40",
        "--attach",
        "0",
        "0",
        "-0.1",
    ];
    for (name, clock) in [("mocap.csv", "1000.37"), ("mocap0.csv", "0")] {
        ok(&[
            "sim",
            "-o",
            &p("sim.csv"),
            "--laps",
            "0.3",
            "--mocap",
            &p(name),
            "--mocap-clock-offset",
            clock,
            "--mocap-base-origin",
            "2",
            "-1",
            "0.3",
            "--mocap-base-yaw-deg",
            "40",
            "--mocap-attach",
            "0",
            "0",
            "-0.1",
        ]);
    }
    // The flight as recorded without motion capture.
    let sim = read_log(&dir.join("sim.csv")).unwrap();
    let mut w = LogWriter::new(std::fs::File::create(p("flight.csv")).unwrap()).unwrap();
    for r in &sim {
        w.write(&tetherloc::flightlog::LogRow { gt_m: None, ..*r })
            .unwrap();
    }
    w.finish().unwrap();
    let flight = p("flight.csv");
    let merge = |mocap: &str, out: &str| -> f64 {
        let mut args = vec!["merge-gt", flight.as_str(), mocap, "-o", out];
        args.extend_from_slice(&frame);
        let report = ok(&args);
        report
            .split("t_log = t_mocap + ")
            .nth(1)
            .and_then(|s| s.split_whitespace().next())
            .unwrap()
            .parse()
            .unwrap()
    };
    let out = p("out.csv");
    let offset = merge(&p("mocap.csv"), &out);
    // On the same clock the motion of the estimates still trails the truth: the
    // simulated sensors lag it (the cable's dynamics, the attitude's 25 ms delay), and
    // the cross-correlation aligns the estimates, so that lag is in every offset found.
    let lag = merge(&p("mocap0.csv"), &p("out0.csv"));
    let period = sim[1].t_s - sim[0].t_s;
    assert!((0.0..0.1).contains(&lag), "lag {lag} s");
    assert!(
        (offset - (-1000.37 + lag)).abs() < period,
        "offset {offset}, true -1000.37, lag {lag}, sample period {period}"
    );
    // The truth written is the simulator's `lag` earlier (the frame transform undone
    // exactly, up to the linear interpolation between its samples).
    let merged = read_log(&dir.join("out.csv")).unwrap();
    assert_eq!(merged.len(), sim.len());
    let truth_at = |t: f64| -> Option<[f64; 3]> {
        let k = sim.partition_point(|r| r.t_s <= t);
        let (a, b) = (sim.get(k.checked_sub(1)?)?, sim.get(k)?);
        let (ga, gb) = (a.gt_m?, b.gt_m?);
        let w = (t - a.t_s) / (b.t_s - a.t_s);
        Some([0, 1, 2].map(|i| ga[i] * (1.0 - w) + gb[i] * w))
    };
    let mut n = 0;
    for m in &merged {
        if let (Some(a), Some(b)) = (m.gt_m, truth_at(m.t_s - lag)) {
            let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
            assert!(d < 1e-4, "t={}: {d} m", m.t_s);
            n += 1;
        }
    }
    assert!(
        n * 10 >= sim.len() * 9,
        "{n} of {} rows with truth",
        sim.len()
    );
    // The merged log is an evaluation (and training) log: the catenary is a few cm from
    // that truth, as from the simulator's (a wrong frame would be metres off).
    let e = ok(&["evaluate", &out, "--json"]);
    let v: serde_json::Value = serde_json::from_str(e.trim()).unwrap();
    assert!(v["overall"]["rmse_m"].as_f64().unwrap() < 0.1, "{e}");
    // The same frame from the configuration's `[mocap]` (the live path's keys) instead
    // of the flags: the same truth, row for row; a flag overrides its key.
    let cfg = p("mocap.toml");
    std::fs::write(
        &cfg,
        "[mocap]\nattach_body_m = [0.0, 0.0, -0.1]\nbase_origin_m = [2.0, -1.0, 0.3]\nbase_yaw_deg = 40.0\n",
    )
    .unwrap();
    let off = format!("{offset}");
    let (by_flags, mocap) = (p("flags.csv"), p("mocap.csv"));
    let mut args = vec![
        "merge-gt", &flight, &mocap, "-o", &by_flags, "--offset", &off,
    ];
    args.extend_from_slice(&frame);
    ok(&args);
    let by_cfg = p("cfg.csv");
    let cfg_args = ["--config", &cfg, "merge-gt", &flight, &mocap];
    ok(&[&cfg_args[..], &["-o", &by_cfg, "--offset", &off]].concat());
    let (a, b) = (
        read_log(Path::new(&by_flags)).unwrap(),
        read_log(Path::new(&by_cfg)).unwrap(),
    );
    assert_eq!(a, b);
    assert!(a.iter().filter(|r| r.gt_m.is_some()).count() * 10 >= a.len() * 9);
    let yaw0 = p("yaw0.csv");
    ok(&[
        &cfg_args[..],
        &["-o", &yaw0, "--offset", &off, "--base-yaw-deg", "0"],
    ]
    .concat());
    let c = read_log(Path::new(&yaw0)).unwrap();
    let moved = a
        .iter()
        .zip(&c)
        .filter(|(x, y)| x.gt_m.is_some() && x.gt_m != y.gt_m)
        .count();
    assert!(
        moved * 10 >= a.len() * 9,
        "--base-yaw-deg overrides the key"
    );
    // Bad input: a mocap file without its columns is an error naming it.
    std::fs::write(p("bad.csv"), "t_s,x_m\n0,1\n").unwrap();
    let o = bin()
        .args(["merge-gt", &flight, &p("bad.csv"), "-o", &p("x.csv")])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.csv:1: column `y_m`"));
}
