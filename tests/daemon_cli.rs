//! The `tetherloc run` binary as systemd sees it: configuration errors exit with 78 and
//! name the key; SIGTERM stops it cleanly; `--sim --dry-run` prints estimates and ends
//! with the flight; the pymavlink cross-check of the real output.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tetherloc"))
}

/// `tetherloc --config CFG run --sim --dry-run`.
fn sim_dry_run(cfg: &std::path::Path) -> Command {
    let mut c = bin();
    c.args([
        "--config",
        cfg.to_str().unwrap(),
        "run",
        "--sim",
        "--dry-run",
    ]);
    c
}

fn temp_file(name: &str, text: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("tetherloc-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn config_errors_exit_78_and_name_the_key() {
    for (name, text, key) in [
        (
            "addr.toml",
            "[mavlink]\naddress = \"bogus:1\"\n",
            "mavlink.address",
        ),
        ("typo.toml", "[daemon]\noutput_rate = 30\n", "output_rate"),
        (
            "rate.toml",
            "[daemon]\noutput_rate_hz = 100\n",
            "daemon.output_rate_hz",
        ),
        (
            "sigma.toml",
            "[estimator]\nimpossible_sigma = 1e9\n",
            "estimator.impossible_sigma",
        ),
        (
            "guide.toml",
            "[estimator]\nbeta_o_range_rad = [0.5, 0.1]\n",
            "estimator.beta_o_range_rad",
        ),
        ("gate.toml", "[gp]\ns_max_m = 1e300\n", "gp.s_max_m"),
    ] {
        let cfg = temp_file(name, text);
        let out = sim_dry_run(&cfg).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(78), "{name}: {err}");
        assert!(err.contains(key) && err.contains(name), "{name}: {err}");
    }
    let out = bin()
        .args(["run", "--sim", "--dry-run", "--mavlink", "nope"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(78));
}

/// `tetherloc run --sim --dry-run ARGS` running, its estimates on a pipe, `RUST_LOG=log`.
fn spawn_sim_dry_run(args: &[&str], log: &str, stderr: Stdio) -> std::process::Child {
    bin()
        .args(["run", "--sim", "--dry-run"])
        .args(args)
        .env("RUST_LOG", log)
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .unwrap()
}

#[test]
fn dry_run_prints_estimates_and_sigterm_stops_it() {
    let mut child = spawn_sim_dry_run(&["--format", "json"], "warn", Stdio::null());
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let v: serde_json::Value = serde_json::from_str(&first).unwrap();
    for k in [
        "t_s",
        "ned_m",
        "sd_m",
        "gate",
        "status",
        "truth_ned_m",
        "err_m",
    ] {
        assert!(v.get(k).is_some(), "{k} missing in {first}");
    }
    let t = Instant::now();
    let status = signal_and_wait(&mut child, libc::SIGTERM);
    eprintln!("exited {:?} after SIGTERM", t.elapsed());
    assert!(status.success(), "{status}");
}

#[test]
fn sim_dry_run_ends_with_the_flight() {
    let out = bin()
        .args(["run", "--sim", "--dry-run", "--pace", "0", "--laps", "0.2"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let n = text.lines().count();
    assert!(n > 100, "{n} lines");
    let l = text.lines().nth(n / 2).unwrap();
    for k in ["t=", "ned=[", "sd=[", "gate=", "status=", "truth=[", "err="] {
        assert!(l.contains(k), "{k} missing in {l}");
    }
}

#[test]
fn daemon_with_a_refused_model_says_so_in_the_log_and_every_estimate() {
    // A corrupt model file with fallback = "catenary_only": the daemon runs catenary-only.
    let model = temp_file(
        "corrupt-model.json",
        "{\"format\": \"tetherloc-gp\", \"version\": 1",
    );
    let cfg = temp_file(
        "gp-fallback.toml",
        &format!(
            "[gp]\nmodel = {:?}\nfallback = \"catenary_only\"\n",
            model.to_str().unwrap()
        ),
    );
    let run = |cfg: &std::path::Path| {
        sim_dry_run(cfg)
            .args(["--pace", "0", "--laps", "0.1", "--format", "json"])
            .output()
            .unwrap()
    };
    let out = run(&cfg);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("GP model refused") && err.contains("corrupt-model.json"),
        "{err}"
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.lines().count() > 50);
    for l in text.lines() {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        assert_eq!(v["gp"], "refused", "{l}");
        assert!(v["gate"].is_null(), "{l}");
    }
    // With fallback = "fail" it does not start (configuration error, 78).
    let cfg = temp_file(
        "gp-fail.toml",
        &format!(
            "[gp]\nmodel = {:?}\nfallback = \"fail\"\n",
            model.to_str().unwrap()
        ),
    );
    let out = run(&cfg);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(78), "{err}");
    assert!(
        err.contains("gp.model") && err.contains("corrupt-model.json"),
        "{err}"
    );
}

#[test]
fn daemon_refuses_a_model_of_another_gravity() {
    // A valid model trained at Earth gravity: used on Earth, refused on Mars.
    let mut f = tetherloc::gp::synthetic_model(20, 3, tetherloc::gp::KernelKind::Matern52);
    f.gravity_mps2 = Some(9.81);
    let model = temp_file("earth-model.json", &serde_json::to_string(&f).unwrap());
    let cfg = temp_file(
        "gp-earth.toml",
        &format!("[gp]\nmodel = {:?}\n", model.to_str().unwrap()),
    );
    let gp_of = |gravity: &str| {
        let out = sim_dry_run(&cfg)
            .args(["--pace", "0", "--laps", "0.1", "--format", "json"])
            .args(["--gravity", gravity])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{err}");
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        let first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        (first["gp"].as_str().unwrap().to_string(), err)
    };
    assert_eq!(gp_of("9.81").0, "on");
    let (gp, err) = gp_of("3.71");
    assert_eq!(gp, "refused");
    assert!(err.contains("3.71") && err.contains("9.81"), "{err}");
}

/// The venv's python (`.ci/run` creates `.venv` with pymavlink), or `$TETHERLOC_PYTHON`.
fn venv_python() -> Option<std::path::PathBuf> {
    if let Some(p) = std::env::var_os("TETHERLOC_PYTHON") {
        return Some(p.into());
    }
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    p.exists().then_some(p)
}

#[test]
fn pymavlink_decodes_and_agrees_on_every_field() {
    use mavlink::dialects::common::MavMessage;
    let Some(py) = venv_python() else {
        eprintln!("SKIPPED pymavlink cross-check: no .venv/bin/python (run .ci/run to create it)");
        return;
    };
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/pymavlink_check.py");
    let mut pyc = Command::new(py)
        .arg(script)
        .arg("4")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(pyc.stdout.take().unwrap()).lines();
    let port_line = lines.next().unwrap().unwrap();
    let port: u16 = port_line
        .strip_prefix("PORT ")
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    let mut daemon = bin()
        .args([
            "run",
            "--sim",
            "--mavlink",
            &format!("udpout:127.0.0.1:{port}"),
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut summary = String::new();
    let mut checked = 0;
    for line in lines {
        let line = line.unwrap();
        if let Some(s) = line.strip_prefix("SUMMARY ") {
            summary = s.to_string();
            break;
        }
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        let raw = (0..v["hex"].as_str().unwrap().len() / 2)
            .map(|i| u8::from_str_radix(&v["hex"].as_str().unwrap()[2 * i..2 * i + 2], 16).unwrap())
            .collect::<Vec<u8>>();
        let (hdr, msg) = mavlink::MavlinkReader::new(raw.as_slice())
            .read_any_message::<MavMessage>()
            .unwrap();
        assert_eq!(u64::from(hdr.sequence), v["seq"].as_u64().unwrap());
        let f = &v["fields"];
        let num = |k: &str| f[k].as_f64();
        // JSON text → f64 may be off by an f64 ulp; f32 values differ by far more.
        let close = |a: f32, b: f64| (a as f64 - b).abs() <= 1e-12 * b.abs().max(1e-300);
        let same = |a: f32, k: &str| match num(k) {
            None => a.is_nan(),
            Some(b) => close(a, b),
        };
        match msg {
            MavMessage::VISION_POSITION_ESTIMATE(m) => {
                assert_eq!(m.usec, f["usec"].as_u64().unwrap());
                assert!(same(m.x, "x") && same(m.y, "y") && same(m.z, "z"));
                assert!(same(m.roll, "roll") && same(m.pitch, "pitch") && same(m.yaw, "yaw"));
                let cov = f["covariance"].as_array().unwrap();
                for (i, c) in m.covariance.iter().enumerate() {
                    match cov[i].as_f64() {
                        None => assert!(c.is_nan()),
                        Some(b) => assert!(close(*c, b), "cov[{i}] {c} vs {b}"),
                    }
                }
                assert_eq!(
                    u64::from(m.reset_counter),
                    f["reset_counter"].as_u64().unwrap()
                );
                checked += 1;
            }
            MavMessage::HEARTBEAT(m) => {
                assert_eq!(m.mavtype as u64, f["type"].as_u64().unwrap());
                assert_eq!(m.autopilot as u64, f["autopilot"].as_u64().unwrap());
            }
            MavMessage::TIMESYNC(m) => {
                assert_eq!(m.tc1, f["tc1"].as_i64().unwrap());
                assert_eq!(m.ts1, f["ts1"].as_i64().unwrap());
            }
            MavMessage::COMMAND_LONG(m) => {
                assert!(same(m.param1, "param1") && same(m.param2, "param2"));
            }
            MavMessage::STATUSTEXT(m) => {
                assert_eq!(m.severity as u64, f["severity"].as_u64().unwrap());
                assert_eq!(m.text.to_str().unwrap(), f["text"].as_str().unwrap());
            }
            other => panic!("unexpected {other:?}"),
        }
    }
    let status = pyc.wait().unwrap();
    unsafe { libc::kill(daemon.id() as i32, libc::SIGTERM) };
    let _ = daemon.wait();
    eprintln!("pymavlink: {summary}");
    assert!(status.success(), "pymavlink checks failed: {summary}");
    assert!(checked >= 20, "{checked} VPE cross-checked");
}

#[test]
fn systemd_notifications_ready_status_watchdog_stopping() {
    use std::os::unix::net::UnixDatagram;
    let dir = std::env::temp_dir().join(format!("tetherloc-sd-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&path);
    let sock = UnixDatagram::bind(&path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let cfg = temp_file("status.toml", "[daemon]\nstatus_interval_s = 0.2\n");
    let mut child = bin()
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "run",
            "--sim",
            "--dry-run",
            "--laps",
            "0.1",
        ])
        .env("NOTIFY_SOCKET", &path)
        .env("WATCHDOG_USEC", "200000")
        .env("RUST_LOG", "error")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut got: Vec<String> = vec![];
    let t = Instant::now();
    let mut buf = [0u8; 512];
    while t.elapsed() < Duration::from_secs(20) {
        if let Ok(n) = sock.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
            let has = |p: &str| got.iter().any(|m| m.starts_with(p));
            if has("READY=1") && has("STATUS=") && has("WATCHDOG=1") {
                break;
            }
        }
    }
    // SAFETY: signal to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = child.wait().unwrap();
    while let Ok(n) = sock.recv(&mut buf) {
        got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(status.success());
    for p in ["READY=1", "STATUS=", "WATCHDOG=1", "STOPPING=1"] {
        assert!(got.iter().any(|m| m.starts_with(p)), "{p} not in {got:?}");
    }
    assert_eq!(got[0], "READY=1", "{got:?}");
}

#[test]
fn pace_zero_delivers_every_estimate_of_a_recorded_source() {
    // As fast as possible, the simulator outruns any printer; a recorded or simulated
    // source must then wait, not drop: every estimate made is printed.
    let out = bin()
        .args(["run", "--sim", "--dry-run", "--pace", "0", "--laps", "1"])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    assert!(out.status.success());
    let printed = String::from_utf8_lossy(&out.stdout).lines().count();
    let log = String::from_utf8_lossy(&out.stderr);
    let summary = log
        .lines()
        .find(|l| l.contains("stopped:"))
        .unwrap_or_else(|| panic!("no summary line in {log}"));
    let count = |name: &str| -> usize {
        summary
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix(&format!("{name}=")))
            .map_or(0, |v| v.parse().unwrap())
    };
    assert!(printed > 2000, "{printed} lines");
    assert_eq!(count("estimates"), printed, "{summary}");
    assert_eq!(count("output_queue_full"), 0, "{summary}");
}

/// Sends `signal` to `child` and waits for its exit, at most 5 s (then kills it and fails).
fn signal_and_wait(child: &mut std::process::Child, signal: i32) -> std::process::ExitStatus {
    // SAFETY: sending a signal to our own child.
    unsafe { libc::kill(child.id() as i32, signal) };
    let t = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t.elapsed() > Duration::from_secs(5) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("no exit 5 s after signal {signal}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Sends `signal` to a running `run --sim --dry-run` once it prints, and returns its exit
/// status and standard error.
fn stop_with(signal: i32) -> (std::process::ExitStatus, String) {
    let mut child = spawn_sim_dry_run(&[], "info", Stdio::piped());
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    assert!(lines.next().unwrap().is_ok());
    let mut stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut stderr, &mut s);
        s
    });
    let status = signal_and_wait(&mut child, signal);
    // Drain stdout so the child never blocks on a full pipe (it has exited already).
    for _ in lines {}
    (status, reader.join().unwrap())
}

#[test]
fn sighup_and_sigquit_stop_cleanly_like_sigterm() {
    use std::os::unix::process::ExitStatusExt;
    for (signal, name) in [
        (libc::SIGTERM, "SIGTERM"),
        (libc::SIGHUP, "SIGHUP"),
        (libc::SIGQUIT, "SIGQUIT"),
    ] {
        let (status, err) = stop_with(signal);
        assert_eq!(status.signal(), None, "{name}: died by signal: {err}");
        assert_eq!(status.code(), Some(0), "{name}: {err}");
        assert!(
            err.contains(&format!("{name}: shutting down")),
            "{name}: {err}"
        );
        let last = err.lines().last().unwrap_or_default();
        assert!(
            last.contains("stopped: ") && last.contains("printed="),
            "{name}: {last}"
        );
    }
}

#[test]
fn an_impossible_mavlink_port_exits_78_instead_of_retrying() {
    // Not a dry run: the link is used. Before, this ran the whole flight with the link
    // retrying a bind that cannot succeed, and exited 0.
    let cfg = temp_file(
        "port.toml",
        "[mavlink]\naddress = \"udpin:0.0.0.0:99999\"\n",
    );
    let flight = ["run", "--sim", "--pace", "0", "--laps", "0.05"];
    let from_file = bin()
        .args(["--config", cfg.to_str().unwrap()])
        .args(flight)
        .output()
        .unwrap();
    let from_flag = bin()
        .args(flight)
        .args(["--mavlink", "udpin:0.0.0.0:99999"])
        .output()
        .unwrap();
    for (out, names) in [(from_file, "mavlink.address"), (from_flag, "--mavlink")] {
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(78), "{err}");
        assert!(err.contains(names) && err.contains("99999"), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    }
}

#[test]
fn sigterm_during_a_long_model_load_stops_at_once() {
    // Issue 14: SIGTERM was ignored while a large model loaded (20 s for 17.5 MB). A
    // synthetic model of 1200 inducing points (about 15 MB) takes a second or more to
    // parse and factorise; the signal comes as soon as the load is announced.
    use tetherloc::gp::model::{synthetic_model, KernelKind};
    let model = temp_file(
        "big-model.json",
        &serde_json::to_string(&synthetic_model(1200, 7, KernelKind::Se)).unwrap(),
    );
    let cfg = temp_file(
        "big-model.toml",
        &format!(
            "[gp]\nmodel = {:?}\nmax_model_bytes = 67108864\n",
            model.to_str().unwrap()
        ),
    );
    let mut child = sim_dry_run(&cfg)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = String::new();
    for line in err.by_ref() {
        let line = line.unwrap();
        seen.push_str(&line);
        seen.push('\n');
        if line.contains("loading GP model") {
            break;
        }
    }
    assert!(seen.contains("loading GP model"), "{seen}");
    let status = signal_and_wait(&mut child, libc::SIGTERM);
    for line in err {
        seen.push_str(&line.unwrap());
        seen.push('\n');
    }
    let _ = std::fs::remove_file(&model);
    assert_eq!(status.code(), Some(0), "{seen}");
    assert!(seen.contains("SIGTERM: shutting down"), "{seen}");
    assert!(seen.contains("stopped during start-up"), "{seen}");
    assert!(
        !seen.contains("running: "),
        "the load finished first: {seen}"
    );
}
