//! The tether's sideways swing (issue 16's 2.5 m circle on PX4 SIH), without PX4: a
//! vehicle truth with the jitter PX4's SIH vehicle showed in that flight (a few
//! millimetres of position and half a degree of roll and pitch at 1–5 Hz, measured from
//! its ULog) goes through `tetherloc sitl --truth`, and `evaluate` compares the chord
//! azimuth from both tether ends (`[estimator] azimuth_blend`, the default) with the
//! base's azimuth alone. The jitter excites the simulated cable's first sideways mode;
//! the blend must cut the error, and cost nothing on a smooth flight.

use std::f64::consts::TAU;
use std::path::Path;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_tetherloc");

/// Writes a truth CSV: climb to 3.5 m, out to a 2.5 m circle, round it at 0.2 m/s, with
/// band-limited jitter of RMS `pos_m` per axis and `att_rad` in roll and pitch.
fn truth_csv(path: &Path, pos_m: f64, att_rad: f64) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let comps: Vec<(f64, f64)> = (0..40)
        .map(|_| (rng.random_range(1.0..5.0), rng.random_range(0.0..TAU)))
        .collect();
    let norm = (2.0 / comps.len() as f64).sqrt();
    let jit = |t: f64, k: f64, amp: f64| {
        amp * norm
            * comps
                .iter()
                .map(|(f, p)| (TAU * f * t + p + 1.7 * k).sin())
                .sum::<f64>()
    };
    let (r, h, v, dt) = (2.5, 3.5, 0.2, 0.01);
    let mut out = String::from("t_s,n_m,e_m,d_m,vn_mps,ve_mps,vd_mps,qw,qx,qy,qz\n");
    for i in 0..8000 {
        let t = i as f64 * dt;
        let (n, e, d) = if t < 15.0 {
            (0.1, 0.0, -(0.4 + (h - 0.4) * t / 15.0))
        } else if t < 15.0 + r / v {
            (0.1 + (r - 0.1) * (t - 15.0) / (r / v), 0.0, -h)
        } else {
            let th = (t - 15.0 - r / v) * v / r;
            (r * th.cos(), r * th.sin(), -h)
        };
        let (roll, pitch) = (jit(t, 3.0, att_rad), jit(t, 4.0, att_rad));
        let q = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
        out += &format!(
            "{t:.3},{:.5},{:.5},{:.5},0,0,0,{:.7},{:.7},{:.7},{:.7}\n",
            n + jit(t, 0.0, pos_m),
            e + jit(t, 1.0, pos_m),
            d + jit(t, 2.0, pos_m),
            q.w,
            q.i,
            q.j,
            q.k
        );
    }
    std::fs::write(path, out).unwrap();
}

/// The pooled results (`overall`) of `evaluate --json` on `log`, with `config` (TOML
/// text).
fn overall(dir: &Path, log: &Path, config: &str) -> serde_json::Value {
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, config).unwrap();
    let out = Command::new(BIN)
        .args(["evaluate", "--json", "--config"])
        .arg(&cfg)
        .arg(log)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["overall"].clone()
}

/// Pooled RMSE (m) of `evaluate --json` on `log`, with `config`.
fn rmse(dir: &Path, log: &Path, config: &str) -> f64 {
    overall(dir, log, config)["rmse_m"].as_f64().unwrap()
}

/// The log of `tetherloc sitl --truth` on a vehicle truth with jitter `pos_m`, `att_rad`.
fn fly(dir: &Path, name: &str, pos_m: f64, att_rad: f64) -> std::path::PathBuf {
    let truth = dir.join(format!("{name}.truth.csv"));
    let log = dir.join(format!("{name}.log.csv"));
    truth_csv(&truth, pos_m, att_rad);
    let st = Command::new(BIN)
        .args(["sitl", "--truth"])
        .arg(&truth)
        .arg("-o")
        .arg(&log)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    log
}

fn run(dir: &Path, name: &str, pos_m: f64, att_rad: f64) -> (f64, f64) {
    let log = fly(dir, name, pos_m, att_rad);
    let blended = rmse(dir, &log, "");
    let base_only = rmse(dir, &log, "[estimator]\nazimuth_blend = 0.0\n");
    eprintln!("{name}: RMSE blended {blended:.4} m, base azimuth alone {base_only:.4} m");
    (blended, base_only)
}

#[test]
fn the_chord_azimuth_cuts_the_swing_and_costs_nothing_without_it() {
    let dir = std::env::temp_dir().join(format!("tetherloc-swing-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (b, o) = run(&dir, "jitter", 0.003, 0.5f64.to_radians());
    // Measured: 8.3 vs 9.3 cm on the PX4-like jitter (the swing is sideways only).
    assert!(b < 0.95 * o, "jittery vehicle: blended {b}, base alone {o}");
    let (b, o) = run(&dir, "smooth", 0.0, 0.0);
    assert!(b < 1.02 * o, "smooth vehicle: blended {b}, base alone {o}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Issue 16's 2.5 m circle at 3.5 m whipped the simulated tether (the spread of the
/// estimate about its path grew from ±4 to ±13.5 cm) and, with a model-error term learnt
/// on the simulator (smaller than the default), PX4 followed estimates far beyond their
/// own 3σ. The motion check's scatter (`estimator::scatter`) must grow the covariance:
/// at most 1 % beyond 3σ with that term, none with the default. Measured without the
/// scatter check: 8.4 % and 4.5 % beyond 3σ at the two larger jitters with the learnt
/// term; with it 0.15 % and 0.04 %.
#[test]
fn a_whipping_tether_comes_with_a_grown_covariance() {
    let dir = std::env::temp_dir().join(format!("tetherloc-whip-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // The fused estimate's isotropic term `train` learnt on the simulator's 32 training
    // flights (mean NEES 3).
    let learnt = "[estimator]\nmodel_error_m = 0.0052\nmodel_error_per_m = 0.0038\n";
    for (pos_m, att_deg) in [(0.006, 1.0), (0.01, 2.0)] {
        let log = fly(&dir, "whip", pos_m, f64::to_radians(att_deg));
        let o = overall(&dir, &log, learnt);
        let (beyond, rmse) = (
            o["nees_beyond3s"].as_f64().unwrap(),
            o["rmse_m"].as_f64().unwrap(),
        );
        eprintln!("jitter {pos_m} m, {att_deg}°: RMSE {rmse:.4} m, beyond 3σ {beyond:.4}");
        // The jitter does whip it: the error is well above the smooth flight's 5–6 cm.
        assert!(rmse > 0.08, "jitter {pos_m} m, {att_deg}°: RMSE {rmse}");
        assert!(
            beyond <= 0.01,
            "jitter {pos_m} m, {att_deg}°: {beyond} beyond 3σ"
        );
        let beyond = overall(&dir, &log, "")["nees_beyond3s"].as_f64().unwrap();
        assert!(beyond <= 0.001, "default term: {beyond} beyond 3σ");
    }
    std::fs::remove_dir_all(&dir).ok();
}
