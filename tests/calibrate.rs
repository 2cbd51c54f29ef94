//! `tetherloc calibrate` and `tetherloc check` on simulated devices: ADS1115s behind the
//! I²C trait the daemon uses (`src/sim/devices.rs`) and a TMS line stream (a simulated
//! TMS, or real UDP datagrams), driven by a scripted operator who moves the simulated
//! sensors to known angles and lengths and "presses Enter". The sensors' true maps are
//! the test's own, unknown to the configuration: the written fragment must map the true
//! counts back to the angles, and `check` with it must solve the true position.
//!
//! Real time, briefly: the ADC scan sleeps for its conversions as on the hardware.

use std::collections::BTreeMap;
use std::io::{BufRead, Read};
use std::path::Path;
use std::sync::{Arc, Mutex};
use tetherloc::cli::calibrate::{self, CalibrateArgs, Operator, Options};
use tetherloc::cli::check::{self, Checker};
use tetherloc::cli::devices::{Devices, SimI2c, SimTap, UdpTap};
use tetherloc::config::Config;
use tetherloc::estimator::catenary::{position, TetherMeasurement};
use tetherloc::estimator::frames::{gimbal_from_tangent, tangent_from_angles};
use tetherloc::sensors::tms::{encode, TmsFrame};
use tetherloc::sim::devices::{AdcInputs, SimTms, TmsState};

/// The sensors' true maps (value = offset + slope · counts), which the configuration does
/// not know: the shipped config says 1.98e-4 rad/count from −2.618 rad for the
/// potentiometers, 9.59e-5 rad/count from 0 for the encoders, 1000 counts/m from 0.
const GIMBAL_A: (f64, f64) = (-2.40, 1.91e-4);
const GIMBAL_B: (f64, f64) = (-2.75, 2.07e-4);
const ALPHA_O: (f64, f64) = (0.12, 9.1e-5);
const BETA_O: (f64, f64) = (-0.07, 1.01e-4);
/// Length encoder: counts = zero + per_m · m (counting down as the tether pays out).
const LENGTH: (f64, f64) = (1234.0, -4096.0);

fn counts(map: (f64, f64), value: f64) -> f64 {
    ((value - map.0) / map.1).round()
}

/// The simulated bench: one ADS1115 (gimbal on AIN0/AIN1) and a TMS with the base
/// encoders, length and tension.
#[derive(Clone)]
struct Bench {
    adc: AdcInputs,
    tms: TmsState,
}

impl Bench {
    fn new() -> Self {
        Self {
            adc: Arc::new(Mutex::new([13_000; 4])),
            tms: Arc::new(Mutex::new(TmsFrame {
                seq: 0,
                length_counts: LENGTH.0 as i64,
                tension_raw: 150,
                base_angles_raw: Some((0, 0)),
            })),
        }
    }

    /// Holds a sensor at a value (rad or m), as the operator's hand does.
    fn hold(&self, what: &str, v: f64) {
        let mut f = self.tms.lock().unwrap();
        let mut a = self.adc.lock().unwrap();
        let angles = f.base_angles_raw.get_or_insert((0, 0));
        match what {
            "gimbal_a" => a[0] = counts(GIMBAL_A, v) as i16,
            "gimbal_b" => a[1] = counts(GIMBAL_B, v) as i16,
            "alpha_o" => angles.0 = counts(ALPHA_O, v) as i32,
            "beta_o" => angles.1 = counts(BETA_O, v) as i32,
            "length" => f.length_counts = (LENGTH.0 + LENGTH.1 * v).round() as i64,
            _ => panic!("{what}"),
        }
    }

    fn devices(&self, cfg: &Config) -> Devices {
        let opener = SimI2c(BTreeMap::from([(0x48, self.adc.clone())]));
        let tap = SimTap(SimTms::new(self.tms.clone()));
        Devices::with(
            Some(cfg.daemon.adc.clone()),
            Arc::new(opener),
            Some(Box::new(tap)),
        )
    }
}

/// The operator: before each answer, does what the script says to the bench.
struct Script {
    bench: Bench,
    steps: std::collections::VecDeque<(Option<(&'static str, f64)>, String)>,
    line: Vec<u8>,
}

impl Read for Script {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.fill_buf()?.len().min(buf.len());
        buf[..n].copy_from_slice(&self.line[..n]);
        self.consume(n);
        Ok(n)
    }
}

impl BufRead for Script {
    fn fill_buf(&mut self) -> std::io::Result<&[u8]> {
        if self.line.is_empty() {
            if let Some((act, answer)) = self.steps.pop_front() {
                if let Some((what, v)) = act {
                    self.bench.hold(what, v);
                }
                self.line = format!("{answer}\n").into_bytes();
            }
        }
        Ok(&self.line)
    }
    fn consume(&mut self, n: usize) {
        self.line.drain(..n);
    }
}

fn deg(d: f64) -> f64 {
    d.to_radians()
}

/// Holds at `v` degrees (or metres) and types it.
fn at(what: &'static str, v: f64) -> (Option<(&'static str, f64)>, String) {
    let si = if what == "length" { v } else { deg(v) };
    (Some((what, si)), format!("{v}"))
}

fn say(s: &str) -> (Option<(&'static str, f64)>, String) {
    (None, s.to_string())
}

fn layout_1() -> Config {
    Config::parse(
        "[sources]\ntms = true\nadc = true\n[adc]\ndevice = \"sim\"\n",
        Path::new("bench.toml"),
    )
    .unwrap()
}

fn options() -> Options {
    Options {
        rate_hz: 50.0,
        samples: 4,
        range_margin: 0.05,
        tension: false,
        only: vec![],
        overwrite: false,
    }
}

/// The full session: gimbal a at three angles, b at two, both base encoders, the
/// length at two lengths. Returns the output and the merged, validated configuration.
fn calibrated(bench: &Bench, cfg: &Config) -> (String, calibrate::Outcome, Config) {
    let steps = vec![
        at("gimbal_a", -40.0),
        at("gimbal_a", 0.0),
        at("gimbal_a", 35.0),
        at("gimbal_b", -30.0),
        (Some(("gimbal_b", deg(30.0))), "30°".to_string()),
        say(""),
        at("alpha_o", 0.0),
        at("alpha_o", 90.0),
        at("alpha_o", 170.0),
        at("beta_o", 5.0),
        at("beta_o", 85.0),
        say(""),
        at("length", 1.0),
        at("length", 20.0),
        say(""),
    ];
    let script = Script {
        bench: bench.clone(),
        steps: steps.into(),
        line: vec![],
    };
    let mut op = Operator::spawn(script);
    let mut dev = bench.devices(cfg);
    let mut out = Vec::new();
    let outcome = calibrate::session(cfg, &mut dev, &mut op, &options(), &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    let base = "[sources]\ntms = true\nadc = true\n[adc]\ndevice = \"sim\"\n";
    let merged = calibrate::validate(base, &outcome.fragment, Path::new("bench.toml")).unwrap();
    let cfg = Config::parse(&merged, Path::new("bench.toml")).unwrap();
    (text, outcome, cfg)
}

#[test]
fn the_fragment_maps_the_true_counts_back_to_the_angles() {
    let bench = Bench::new();
    let (text, outcome, cfg) = calibrated(&bench, &layout_1());
    assert!(outcome.skipped.is_empty(), "{text}");
    assert_eq!(outcome.fragment.axes.len(), 4, "{text}");
    // The fragment alone parses with the loader too.
    Config::parse(&outcome.fragment.to_toml(), Path::new("fragment.toml")).unwrap();

    let d = &cfg.daemon;
    let gimbal = |axis: &str| {
        d.adc
            .scan
            .axes
            .iter()
            .find(|(_, c)| c.axis == axis)
            .unwrap()
            .1
    };
    for (cal, map, lo, hi) in [
        (gimbal("gimbal_a"), GIMBAL_A, -40.0, 35.0),
        (gimbal("gimbal_b"), GIMBAL_B, -30.0, 30.0),
        (d.tms.alpha_o, ALPHA_O, 0.0, 170.0),
        (d.tms.beta_o, BETA_O, 5.0, 85.0),
    ] {
        // Before: the shipped maps are off by degrees.
        for k in 0..=20 {
            let a = deg(lo + (hi - lo) * f64::from(k) / 20.0);
            let got = cal.apply(counts(map, a)).unwrap();
            // One count of quantisation at each calibration point and here.
            assert!(
                (got - a).abs() <= 2.0 * map.1,
                "{}: {got} vs {a}: {cal:?}",
                cal.axis
            );
        }
        // Beyond the calibrated range (plus the 5 % margin) a reading is refused.
        assert!(cal.apply(counts(map, deg(hi + 0.2 * (hi - lo)))).is_err());
    }
    let t = &d.tms.tether;
    for l in [0.5, 4.284, 20.0, 60.0] {
        let got = t.length_m((LENGTH.0 + LENGTH.1 * l).round()).unwrap();
        assert!((got - l).abs() < 1e-3, "{got} vs {l}");
    }
    assert!(text.contains("== gimbal_a =="), "{text}");
    assert!(text.contains("point 3: raw "), "{text}");
}

#[test]
fn check_with_the_fragment_solves_the_true_position() {
    let bench = Bench::new();
    let before = layout_1();
    let (_, _, cfg) = calibrated(&bench, &before);
    // The Table II pose, the drone level facing the base x axis.
    let (alpha, beta_o, beta_d, length) = (1.774, 0.841, 1.117, 4.284);
    let q = nalgebra::UnitQuaternion::identity();
    let (ga, gb) = gimbal_from_tangent(&tangent_from_angles(alpha, beta_d), &q);
    for (w, v) in [
        ("gimbal_a", ga),
        ("gimbal_b", gb),
        ("alpha_o", alpha),
        ("beta_o", beta_o),
        ("length", length),
    ] {
        bench.hold(w, v);
    }
    let truth = position(&TetherMeasurement {
        alpha_o_rad: alpha,
        beta_o_rad: beta_o,
        beta_d_rad: beta_d,
        length_m: length,
    });
    // The tension the tether has there (the fused solver uses it).
    let m = &cfg.pipeline.monitor;
    let w = m.linear_density_kg_m * m.gravity_mps2 * length;
    let tension = w / ((beta_d.tan() - beta_o.tan()) * beta_o.cos());
    bench.tms.lock().unwrap().tension_raw = (tension / 0.01).round() as i32;

    let run = |cfg: &Config| {
        let mut dev = bench.devices(cfg);
        let mut checker = Checker::new(cfg.clone(), 0.0).unwrap();
        let mut out = Vec::new();
        check::watch(&mut checker, &mut dev, 50.0, Some(3), None, &mut out).unwrap();
        String::from_utf8(out).unwrap()
    };
    let err_of = |line: &str| -> f64 {
        let p = field(line, "pos_base_m=");
        ((p[0] - truth.x).powi(2) + (p[1] - truth.y).powi(2) + (p[2] - truth.z).powi(2)).sqrt()
    };
    let after = run(&cfg);
    assert_eq!(after.lines().count(), 3, "{after}");
    for line in after.lines() {
        assert!(err_of(line) < 0.01, "{line} vs {truth:?}");
        let a = field(line, "alpha_o_deg=")[0];
        assert!((a - alpha.to_degrees()).abs() < 0.02, "{line}");
        let g = field(line, "gimbal_a_deg=")[0];
        assert!((g - ga.to_degrees()).abs() < 0.05, "{line}");
        assert!(
            (field(line, "length_m=")[0] - length).abs() < 1e-3,
            "{line}"
        );
    }
    // With the shipped maps the same sensors put the drone elsewhere.
    let uncalibrated = run(&before);
    let line = uncalibrated.lines().next().unwrap();
    assert!(
        !line.contains("pos_base_m=") || err_of(line) > 0.1,
        "{line}"
    );
}

/// The numbers after `key` (comma-separated, up to the next space).
fn field(line: &str, key: &str) -> Vec<f64> {
    let at = line.find(key).unwrap_or_else(|| panic!("{key} in {line}")) + key.len();
    line[at..]
        .split(' ')
        .next()
        .unwrap()
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect()
}

#[test]
fn bad_answers_are_asked_again_and_a_sensor_that_did_not_move_is_not_calibrated() {
    let bench = Bench::new();
    let cfg = layout_1();
    let steps = vec![
        // gimbal_a: not numbers, then the same reading twice at two angles.
        say("abc"),
        say("nan"),
        at("gimbal_a", 10.0),
        (None, "20".to_string()),
        say(""),
        // Asked again from point 1: left as configured.
        say("skip"),
        // gimbal_b: an empty line after one point is not enough; then two points.
        at("gimbal_b", -10.0),
        say(""),
        at("gimbal_b", 10.0),
        say(""),
        // alpha_o skipped, then the input ends during beta_o.
        say("skip"),
        at("beta_o", 10.0),
    ];
    let mut op = Operator::spawn(Script {
        bench: bench.clone(),
        steps: steps.into(),
        line: vec![],
    });
    let mut dev = bench.devices(&cfg);
    let mut out = Vec::new();
    let outcome = calibrate::session(&cfg, &mut dev, &mut op, &options(), &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert!(text.contains("not a number: \"abc\""), "{text}");
    assert!(text.contains("not a number: \"nan\""), "{text}");
    assert!(
        text.contains("gimbal_a: points 1 and 2 both read"),
        "{text}"
    );
    assert!(text.contains("once more from point 1"), "{text}");
    assert!(text.contains("1 point(s) so far: two are needed"), "{text}");
    assert_eq!(
        outcome.skipped,
        ["gimbal_a", "alpha_o", "beta_o", "length"],
        "{text}"
    );
    assert!(text.contains("the input ended: not calibrated"), "{text}");
    let sections: Vec<&str> = outcome
        .fragment
        .axes
        .iter()
        .map(|a| a.section.as_str())
        .collect();
    assert_eq!(sections, ["adc.gimbal_b"]);

    // What was calibrated is written, then the command fails naming what was not.
    let dir = std::env::temp_dir().join(format!("tetherloc-cal-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let frag = dir.join("partial.toml");
    let args = CalibrateArgs {
        sim: false,
        raw: false,
        count: None,
        duration: None,
        rate_hz: 5.0,
        samples: 4,
        only: vec![],
        tension: false,
        range_margin: 0.05,
        output: Some(frag.clone()),
        write: None,
    };
    let e = calibrate::finish(&args, &cfg, &outcome, &mut Vec::new()).unwrap_err();
    assert!(e.to_string().contains("not calibrated: gimbal_a"), "{e}");
    let written = std::fs::read_to_string(&frag).unwrap();
    assert!(written.contains("[adc.gimbal_b]"), "{written}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn check_shows_a_missing_adc_and_malformed_tms_lines_and_keeps_going() {
    let cfg = layout_1();
    let tap = UdpTap::bind("127.0.0.1:0").unwrap();
    let to = tap.local_addr().unwrap();
    // No ADS1115 at 0x48: every open fails.
    let mut dev = Devices::with(
        Some(cfg.daemon.adc.clone()),
        Arc::new(SimI2c(BTreeMap::new())),
        Some(Box::new(tap)),
    );
    let tms = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let good = encode(&TmsFrame {
        seq: 1,
        length_counts: 4284,
        tension_raw: 150,
        base_angles_raw: Some((18_503, 8_772)),
    });
    let bad = good.replace("4284", "4285");
    tms.send_to(format!("{bad}$TMS,garbage\n").as_bytes(), to)
        .unwrap();
    tms.send_to(good.as_bytes(), to).unwrap();
    let mut checker = Checker::new(cfg.clone(), 0.0).unwrap();
    let mut out = Vec::new();
    // Give the datagrams time to arrive on loopback before the first read.
    std::thread::sleep(std::time::Duration::from_millis(50));
    check::watch(&mut checker, &mut dev, 20.0, Some(3), None, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3, "{text}");
    assert!(lines[0].contains("adc error: sim: "), "{text}");
    assert!(
        lines[0].contains("tms refused a line: checksum mismatch"),
        "{text}"
    );
    assert!(lines[0].contains("tms refused a line: malformed"), "{text}");
    // The good line is calibrated and shown; the estimate waits for the gimbal.
    assert!(lines[0].contains("length_m=4.2840"), "{text}");
    assert!(lines[0].contains("alpha_o_deg=101.64"), "{text}");
    assert!(lines[0].contains("no estimate (no gimbal)"), "{text}");
    assert!(lines[2].contains("adc error"), "{text}");
}

#[test]
fn the_command_line_calibrates_the_rig_writes_the_config_and_checks_it() {
    let dir = std::env::temp_dir().join(format!("tetherloc-cli-cal-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("my.toml");
    std::fs::write(&config, include_str!("../config.toml")).unwrap();
    let exe = env!("CARGO_BIN_EXE_tetherloc");
    let cmd = |args: &[&str], stdin: &str| {
        use std::io::Write;
        let mut c = std::process::Command::new(exe)
            .args(args)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        c.stdin.take().unwrap().write_all(stdin.as_bytes()).unwrap();
        let o = c.wait_with_output().unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let c = config.to_str().unwrap();
    // The raw counts: the rig's gimbal at 0 rad reads its own (not the configured) zero.
    let (ok, raw, err) = cmd(
        &[
            "--config",
            c,
            "calibrate",
            "--sim",
            "--raw",
            "--count",
            "2",
            "--rate-hz",
            "20",
        ],
        "",
    );
    assert!(ok, "{err}");
    assert_eq!(
        raw.lines()
            .filter(|l| l.contains("gimbal_a(AIN0)="))
            .count(),
        2,
        "{raw}"
    );
    let script = "-30\n0\n30\n-20\n20\n\n0\n90\n180\n10\n45\n80\n2\n10\n\n0.5\n2\n5\n";
    let (ok, out, err) = cmd(
        &[
            "--config",
            c,
            "calibrate",
            "--sim",
            "--tension",
            "--samples",
            "4",
            "--write",
            c,
        ],
        script,
    );
    assert!(ok, "{out}\n{err}");
    assert!(out.contains("merged into"), "{out}");
    let merged = std::fs::read_to_string(&config).unwrap();
    assert!(merged.contains("# encoder counts per metre of tether"));
    assert!(
        std::fs::read_to_string(dir.join("my.toml.bak")).unwrap() == include_str!("../config.toml")
    );
    Config::load(&config).unwrap();
    let (ok, out, err) = cmd(
        &[
            "--config",
            c,
            "check",
            "--sim",
            "--count",
            "2",
            "--rate-hz",
            "20",
        ],
        "",
    );
    assert!(ok, "{err}");
    let lines: Vec<&str> = out.lines().filter(|l| l.contains("err_m=")).collect();
    assert_eq!(lines.len(), 2, "{out}");
    for l in lines {
        assert!(field(l, "err_m=")[0] < 0.01, "{l}");
    }
    // The shipped maps on the same rig: off by decimetres.
    let (ok, out, _) = cmd(&["check", "--sim", "--count", "1"], "");
    assert!(ok);
    let l = out.lines().find(|l| l.contains("err_m=")).unwrap();
    assert!(field(l, "err_m=")[0] > 0.1, "{l}");
    let _ = std::fs::remove_dir_all(&dir);
}
