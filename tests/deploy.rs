//! What goes onto the companion computer: the Debian package built by
//! `deploy/deb/build.sh` (its files, modes, control fields, conffile, maintainer scripts
//! run against stub system tools), the systemd unit as packaged (`systemd-analyze verify`
//! and `security`, when installed), and the real-vehicle parameter file
//! `deploy/px4-tether.params`. Tests that need `dpkg-deb` or `systemd-analyze` say that
//! they skipped where the tool is missing; CI has both and also builds the package itself.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A fresh directory under the target dir for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("deploy-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn has(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn run(cmd: &mut Command) -> String {
    let o = cmd.output().expect("command runs");
    assert!(o.status.success(), "{cmd:?} failed: {}", text(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Builds the package from the test's binary into `dir`; its path.
fn build_deb(dir: &Path) -> PathBuf {
    let out = run(Command::new("bash")
        .arg(repo().join("deploy/deb/build.sh"))
        .args(["--binary", env!("CARGO_BIN_EXE_tetherloc"), "--out"])
        .arg(dir));
    PathBuf::from(out.trim())
}

#[test]
fn the_package_holds_the_binary_unit_conffile_udev_rule_and_scripts() {
    if !has("dpkg-deb") {
        eprintln!("skipped: dpkg-deb not installed");
        return;
    }
    let dir = scratch("deb");
    let deb = build_deb(&dir);
    let arch = run(Command::new("dpkg").arg("--print-architecture"));
    let version = env!("CARGO_PKG_VERSION");
    assert_eq!(
        deb.file_name().unwrap().to_string_lossy(),
        format!("tetherloc_{version}_{}.deb", arch.trim())
    );

    // Control fields.
    let field = |name: &str| run(Command::new("dpkg-deb").arg("-f").arg(&deb).arg(name));
    assert_eq!(field("Package").trim(), "tetherloc");
    assert_eq!(field("Version").trim(), version);
    assert_eq!(field("Architecture").trim(), arch.trim());
    let depends = field("Depends");
    assert!(depends.contains("adduser"), "{depends}");
    // The C library the binary was linked against, at least the newest symbol version
    // it references (dpkg then refuses the package on an older glibc instead of a
    // binary that does not start), and Rust's unwinder.
    let binary = std::fs::read(env!("CARGO_BIN_EXE_tetherloc")).unwrap();
    let newest_glibc = binary
        .windows(8)
        .enumerate()
        .filter(|(_, w)| w == b"GLIBC_2.")
        .filter_map(|(i, _)| {
            let tail = &binary[i + 8..];
            let n = tail.iter().take_while(|b| b.is_ascii_digit()).count();
            std::str::from_utf8(&tail[..n]).ok()?.parse::<u32>().ok()
        })
        .max();
    match newest_glibc {
        Some(minor) => assert!(
            depends.contains(&format!("libc6 (>= 2.{minor})")),
            "needs GLIBC_2.{minor}: {depends}"
        ),
        None => assert!(!depends.contains("libc6"), "{depends}"),
    }
    let needs_libgcc = binary.windows(12).any(|w| w == b"libgcc_s.so.");
    assert_eq!(
        depends.contains("libgcc-s1 | libgcc1"),
        needs_libgcc,
        "{depends}"
    );
    assert!(field("Installed-Size").trim().parse::<u64>().unwrap() > 100);

    // Files: path → (mode, owner).
    let listing = run(Command::new("dpkg-deb").arg("-c").arg(&deb));
    let files: BTreeMap<String, (String, String)> = listing
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            Some((
                f.last()?.trim_start_matches('.').to_string(),
                (f.first()?.to_string(), f.get(1)?.to_string()),
            ))
        })
        .collect();
    for (path, mode) in [
        ("/usr/bin/tetherloc", "-rwxr-xr-x"),
        ("/usr/lib/systemd/system/tetherloc.service", "-rw-r--r--"),
        ("/etc/tetherloc/config.toml", "-rw-r--r--"),
        ("/usr/lib/udev/rules.d/60-tetherloc-i2c.rules", "-rw-r--r--"),
        ("/usr/share/doc/tetherloc/README.md", "-rw-r--r--"),
        ("/usr/share/doc/tetherloc/deploy.md", "-rw-r--r--"),
        ("/usr/share/doc/tetherloc/px4-tether.params", "-rw-r--r--"),
        ("/usr/share/doc/tetherloc/copyright", "-rw-r--r--"),
    ] {
        let Some((m, owner)) = files.get(path) else {
            panic!("{path} missing from the package:\n{listing}")
        };
        assert_eq!(m, mode, "{path}");
        assert_eq!(owner, "root/root", "{path}");
    }
    assert!(files.values().all(|(_, o)| o == "root/root"), "{listing}");
    // Directories, the archive's root included, are ordinary 0755 ones.
    assert!(
        files
            .values()
            .all(|(m, _)| !m.starts_with('d') || m == "drwxr-xr-x"),
        "{listing}"
    );

    // Control archive: conffiles and the maintainer scripts, executable, valid sh.
    let ctrl = run(Command::new("sh").arg("-c").arg(format!(
        "dpkg-deb --ctrl-tarfile '{}' | tar -tvf -",
        deb.display()
    )));
    for s in ["postinst", "prerm", "postrm"] {
        assert!(
            ctrl.lines()
                .any(|l| l.starts_with("-rwxr-xr-x") && l.ends_with(&format!("./{s}"))),
            "{s} not an executable in the control archive:\n{ctrl}"
        );
    }
    let cdir = dir.join("control");
    run(Command::new("dpkg-deb").arg("-e").arg(&deb).arg(&cdir));
    assert_eq!(
        std::fs::read_to_string(cdir.join("conffiles")).unwrap(),
        "/etc/tetherloc/config.toml\n"
    );
    for s in ["postinst", "prerm", "postrm"] {
        run(Command::new("sh").arg("-n").arg(cdir.join(s)));
    }

    // Payload: the shipped configuration and unit as in the repository, a binary that runs.
    let root = dir.join("root");
    run(Command::new("dpkg-deb").arg("-x").arg(&deb).arg(&root));
    for (inside, repo_file) in [
        ("etc/tetherloc/config.toml", "config.toml"),
        (
            "usr/lib/systemd/system/tetherloc.service",
            "deploy/tetherloc.service",
        ),
    ] {
        assert_eq!(
            std::fs::read(root.join(inside)).unwrap(),
            std::fs::read(repo().join(repo_file)).unwrap(),
            "{inside}"
        );
    }
    let unit =
        std::fs::read_to_string(root.join("usr/lib/systemd/system/tetherloc.service")).unwrap();
    assert!(
        unit.contains("\nExecStart=/usr/bin/tetherloc --config /etc/tetherloc/config.toml run\n")
    );
    let v = run(Command::new(root.join("usr/bin/tetherloc")).arg("--version"));
    assert_eq!(v.trim(), format!("tetherloc {version}"));
    let rule =
        std::fs::read_to_string(root.join("usr/lib/udev/rules.d/60-tetherloc-i2c.rules")).unwrap();
    assert!(rule.contains("SUBSYSTEM==\"i2c-dev\", GROUP=\"i2c\", MODE=\"0660\""));
}

#[test]
fn build_script_refuses_a_missing_binary_naming_it() {
    let dir = scratch("nobinary");
    let missing = dir.join("no-such-tetherloc");
    let o = Command::new("bash")
        .arg(repo().join("deploy/deb/build.sh"))
        .arg("--binary")
        .arg(&missing)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = text(&o);
    assert!(
        e.contains("no executable at") && e.contains("no-such-tetherloc"),
        "{e}"
    );
    let o = Command::new("bash")
        .arg(repo().join("deploy/deb/build.sh"))
        .arg("--bogus")
        .output()
        .unwrap();
    assert!(!o.status.success() && text(&o).contains("unknown argument: --bogus"));
}

/// Stub `getent`, `addgroup`, `adduser`, `udevadm` and `systemctl` in `dir/bin` that log
/// their arguments to `dir/log`; the groups that exist are the lines of `dir/groups`.
fn stub_tools(dir: &Path, groups: &[&str]) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    std::fs::write(dir.join("groups"), groups.join("\n") + "\n").unwrap();
    let log = dir.join("log");
    let g = dir.join("groups");
    let scripts = [
        (
            "getent",
            format!(
                "echo \"getent $*\" >> '{l}'\n[ \"$1\" = group ] && grep -qx \"$2\" '{g}'",
                l = log.display(),
                g = g.display()
            ),
        ),
        (
            "addgroup",
            format!(
                "echo \"addgroup $*\" >> '{l}'\neval \"last=\\${{$#}}\"; echo \"$last\" >> '{g}'",
                l = log.display(),
                g = g.display()
            ),
        ),
        (
            "adduser",
            format!("echo \"adduser $*\" >> '{}'", log.display()),
        ),
        (
            "udevadm",
            format!("echo \"udevadm $*\" >> '{}'", log.display()),
        ),
        (
            "systemctl",
            format!("echo \"systemctl $*\" >> '{}'", log.display()),
        ),
    ];
    for (name, body) in scripts {
        let p = bin.join(name);
        std::fs::write(&p, format!("#!/bin/sh\n{body}\n")).unwrap();
        run(Command::new("chmod").arg("0755").arg(&p));
    }
    bin
}

/// Runs `deploy/deb/postinst configure` with the stubs first on `PATH`; the logged calls.
fn postinst_calls(name: &str, groups: &[&str]) -> Vec<String> {
    let dir = scratch(name);
    let bin = stub_tools(&dir, groups);
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap());
    run(Command::new("sh")
        .arg(repo().join("deploy/deb/postinst"))
        .args(["configure", ""])
        .env("PATH", path));
    std::fs::read_to_string(dir.join("log"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with("getent"))
        .map(str::to_string)
        .collect()
}

#[test]
fn postinst_creates_the_i2c_group_only_where_missing_and_adds_the_user_to_both() {
    // Stock Ubuntu: dialout exists, i2c does not.
    let calls = postinst_calls("postinst-ubuntu", &["dialout"]);
    assert_eq!(
        calls,
        [
            "addgroup --quiet --system i2c",
            "adduser --quiet --system --group --no-create-home --home /var/lib/tetherloc tetherloc",
            "adduser --quiet tetherloc dialout",
            "adduser --quiet tetherloc i2c",
        ],
        "{calls:#?}"
    );
    // Raspberry Pi OS: both exist, nothing is created but the user.
    let calls = postinst_calls("postinst-rpi", &["dialout", "i2c"]);
    assert!(
        !calls.iter().any(|c| c.starts_with("addgroup")),
        "{calls:#?}"
    );
    assert!(calls.contains(&"adduser --quiet tetherloc i2c".to_string()));
    // An image without dialout: the user is not added to a group that does not exist.
    let calls = postinst_calls("postinst-nodialout", &[]);
    assert!(!calls.iter().any(|c| c.ends_with(" dialout")), "{calls:#?}");
}

#[test]
fn the_packaged_unit_verifies_and_is_no_more_exposed_than_1_6() {
    if !has("systemd-analyze") {
        eprintln!("skipped: systemd-analyze not installed");
        return;
    }
    let dir = scratch("unit");
    // The packaged unit with ExecStart pointing at the test's binary (verify checks that
    // the command exists and is executable).
    let unit = std::fs::read_to_string(repo().join("deploy/tetherloc.service")).unwrap();
    let unit = unit.replace(
        "\nExecStart=/usr/bin/tetherloc ",
        &format!("\nExecStart={} ", env!("CARGO_BIN_EXE_tetherloc")),
    );
    assert!(unit.contains(env!("CARGO_BIN_EXE_tetherloc")));
    let path = dir.join("tetherloc.service");
    std::fs::write(&path, unit).unwrap();
    let o = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        o.status.success() && text(&o).trim().is_empty(),
        "verify: {}",
        text(&o)
    );
    let o = Command::new("systemd-analyze")
        .args(["security", "--offline=true"])
        .arg(&path)
        .output()
        .unwrap();
    let t = text(&o);
    let level: f64 = t
        .lines()
        .find_map(|l| {
            l.split("Overall exposure level for tetherloc.service: ")
                .nth(1)
        })
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no exposure level in: {t}"));
    eprintln!("systemd-analyze security: {level}");
    assert!(level <= 1.6, "exposure {level} > 1.6:\n{t}");
}

/// `tetherloc --config config.toml run` (the shipped configuration: no source, exit 78)
/// with stderr a pipe and `$JOURNAL_STREAM` naming that pipe (`matching`) or not; stderr.
fn run_with_journal_stream(matching: bool) -> (Option<i32>, String) {
    let stream = if matching {
        "$(stat -L -c %d:%i /dev/stderr)"
    } else {
        "1:1"
    };
    let o = Command::new("sh")
        .args([
            "-c",
            &format!("JOURNAL_STREAM={stream} exec \"$0\" --config \"$1\" run"),
            env!("CARGO_BIN_EXE_tetherloc"),
        ])
        .arg(repo().join("config.toml"))
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// journald reads a `<N>` prefix as the line's priority (the unit leaves SyslogLevelPrefix
/// at its default, yes): seen in the booted image (docs/results/deploy-image.md), where
/// `journalctl -p warning` had nothing before.
#[test]
fn into_the_journal_the_error_line_carries_priority_3_and_elsewhere_nothing() {
    let unit = std::fs::read_to_string(repo().join("deploy/tetherloc.service")).unwrap();
    assert!(
        !unit.contains("SyslogLevelPrefix"),
        "the unit must keep the default"
    );
    let (code, err) = run_with_journal_stream(true);
    assert_eq!(code, Some(78), "{err}");
    assert!(
        err.starts_with("<3>tetherloc: error: no sensor source"),
        "{err}"
    );
    assert!(!err.contains('\x1b'), "{err:?}");
    // A stale variable (inherited, stderr redirected elsewhere): plain lines.
    let (code, err) = run_with_journal_stream(false);
    assert_eq!(code, Some(78), "{err}");
    assert!(
        err.starts_with("tetherloc: error: no sensor source"),
        "{err}"
    );
}

/// `NAME → value` of `deploy/px4-tether.params` (`param set NAME VALUE`), checking that
/// every such line follows a comment line and that nothing else is in the file.
fn vehicle_params() -> BTreeMap<String, String> {
    let text = std::fs::read_to_string(repo().join("deploy/px4-tether.params")).unwrap();
    let mut out = BTreeMap::new();
    let mut prev = "";
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("param set ") {
            let f: Vec<&str> = rest.split_whitespace().collect();
            assert_eq!(f.len(), 2, "{line}");
            assert!(prev.starts_with("# "), "no comment line before {line}");
            assert!(
                out.insert(f[0].to_string(), f[1].to_string()).is_none(),
                "{line} twice"
            );
        } else {
            assert!(
                line.is_empty() || line.starts_with('#'),
                "not a parameter: {line}"
            );
        }
        prev = line;
    }
    out
}

#[test]
fn the_vehicle_parameters_are_commented_and_agree_with_sitl_where_they_should() {
    let real = vehicle_params();
    for name in [
        "EKF2_EV_CTRL",
        "EKF2_HGT_REF",
        "EKF2_EV_DELAY",
        "EKF2_EV_POS_X",
        "EKF2_EV_POS_Y",
        "EKF2_EV_POS_Z",
        "EKF2_GPS_CTRL",
        "EKF2_MAG_TYPE",
        "EKF2_EV_NOISE_MD",
        "EKF2_RNG_CTRL",
        "EKF2_DECL_TYPE",
        "EKF2_MAG_DECL",
        "MAV_1_MODE",
    ] {
        assert!(real.contains_key(name), "{name} missing");
    }
    // The EKF2 set of sitl/tether.params (PX4_PARAM_NAME=value), the same values except
    // those a real vehicle measures or sets differently on purpose.
    let sitl = std::fs::read_to_string(repo().join("sitl/tether.params")).unwrap();
    let differ = [
        "EKF2_EV_DELAY",
        "EKF2_DELAY_MAX",
        "EKF2_TAU_POS",
        "EKF2_TAU_VEL",
        "EKF2_BARO_CTRL",
        "EKF2_MAG_DECL",
        "EKF2_GYR_NOISE",
        "EKF2_ACC_NOISE",
        "EKF2_MAG_TYPE",
        "EKF2_IMU_CTRL",
    ];
    let mut compared = 0;
    for line in sitl.lines() {
        let Some(rest) = line.strip_prefix("PX4_PARAM_EKF2_") else {
            continue;
        };
        let (name, value) = rest.split_once('=').unwrap();
        let name = format!("EKF2_{name}");
        let value = value.split_whitespace().next().unwrap();
        let Some(ours) = real.get(&name) else {
            panic!("{name} of sitl/tether.params missing from deploy/px4-tether.params")
        };
        let same = ours.parse::<f64>().unwrap() == value.parse::<f64>().unwrap();
        assert_eq!(
            same,
            !differ.contains(&name.as_str()),
            "{name}: {ours} vs SITL {value}"
        );
        compared += 1;
    }
    assert!(compared >= 14, "{compared} EKF2 parameters compared");
}
