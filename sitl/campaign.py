#!/usr/bin/env python3
"""Closed-loop campaign on PX4 SITL (SIH): fly a list of flights, one fresh PX4 each.

For every flight: a new working folder for PX4 (so fresh parameters: no parameters.bson
from an earlier run), PX4 SIH started as a daemon with sitl/tether.params in its
environment, `tetherloc sitl --px4 udpin:0.0.0.0:14540 --trace trace.jsonl`, then
sitl/fly.py for the flight; then SIGTERM to tetherloc and PX4, with a hard per-flight
timeout. Everything a flight leaves (PX4's output and ULog, tetherloc's log and trace,
fly.py's output, CSV and JSON, PX4 diagnostics, flight.json) stays in --out DIR/NN-NAME.

Per flight it reports: completed and landed (or why not), EKF2 vs truth and truth vs
setpoint RMSE over the shape (fly.py), tetherloc's own error against the truth (RMSE)
and the share of its estimates beyond 3 sigma (Mahalanobis distance with the trace's full
covariance) while airborne, EV fusion and rejection shares (PX4's ULog when pyulog is
installed, else fly.py's once-a-second polls), PX4's clock rate and the load average at
the start of the flight. The Markdown table goes to stdout or --markdown FILE.

Needs: PX4 built with `make px4_sitl` (its build folder: --px4-build or PX4_BUILD_DIR),
`cargo build --release` (or --tetherloc PATH), pymavlink for fly.py (--python, default
this interpreter), optionally pyulog. Only one campaign at a time: the MAVLink ports are
fixed.
"""

import argparse
import datetime
import glob
import json
import math
import os
import platform
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
PORTS = (14540, 14550)  # tetherloc's and fly.py's UDP ports (PX4 sends to them)

# name, shape, size (m), height (m); laps from --laps (default 3). Sizes 1.5-2.5 m,
# heights 1.5-3.5 m, every shape of tetherloc's simulator.
FLIGHTS = [
    ("circle-1.5-h2", "circle", 1.5, 2.0),
    ("circle-2.5-h3.5", "circle", 2.5, 3.5),
    ("circle-2-h1.5", "circle", 2.0, 1.5),
    ("triangle-2-h2", "triangle", 2.0, 2.0),
    ("triangle-2.5-h3", "triangle", 2.5, 3.0),
    ("eight-1.5-h2", "eight", 1.5, 2.0),
    ("eight-2-h2.5", "eight", 2.0, 2.5),
    ("sine-1.5-h2.5", "sine", 1.5, 2.5),
    ("sine-2-h3", "sine", 2.0, 3.0),
    ("waypoints-2-h2.5", "waypoints", 2.0, 2.5),
    # a pilot with a joystick in Position mode (fly.py --shape pilot): hover SIZE m out
    ("pilot-1.5-h2", "pilot", 1.5, 2.0),
    ("pilot-2-h3", "pilot", 2.0, 3.0),
]
# the short baseline (--only baseline)
BASELINE = ["circle-1.5-h2", "triangle-2-h2", "eight-1.5-h2", "circle-2.5-h3.5"]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="flights: " + ", ".join(f[0] for f in FLIGHTS)
                                + "; 'baseline' = " + ",".join(BASELINE))
    p.add_argument("--px4-build", default=os.environ.get("PX4_BUILD_DIR"),
                   help="PX4's build folder, .../build/px4_sitl_default (default: "
                        "$PX4_BUILD_DIR)")
    p.add_argument("--tetherloc", default=os.path.join(REPO, "target", "release", "tetherloc"),
                   help="tetherloc binary (default: target/release/tetherloc of this repo)")
    p.add_argument("--params", default=os.path.join(HERE, "tether.params"),
                   help="PX4 parameter file (default: sitl/tether.params)")
    p.add_argument("--python", default=sys.executable,
                   help="Python with pymavlink for fly.py (default: this one)")
    p.add_argument("--out", help="folder for every flight's outputs (default: a new "
                                 "temporary folder); keep it outside the repository")
    p.add_argument("--markdown", help="write the Markdown table to FILE (default: stdout)")
    p.add_argument("--only", action="append", default=[],
                   help="fly only these flights (comma-separated names, repeatable; "
                        "'baseline' for the short list)")
    p.add_argument("--laps", type=float, default=3.0, help="laps of every shape (default 3)")
    p.add_argument("--flight-timeout", type=float, default=0.0,
                   help="hard wall-clock limit per flight, s (default: from the path length)")
    p.add_argument("--fly-arg", action="append", default=[],
                   help="extra argument for fly.py (repeatable, e.g. --fly-arg=--max-lag=0.4)")
    p.add_argument("--tetherloc-arg", action="append", default=[],
                   help="extra argument for `tetherloc sitl` (repeatable)")
    p.add_argument("--tetherloc-config", default=os.path.join(HERE, "tetherloc.toml"),
                   help="tetherloc's configuration for the flights (default sitl/tetherloc.toml: "
                        "the defaults with the tether-mode notch on; '' for the built-in defaults)")
    p.add_argument("--ev-source", choices=["tetherloc", "oracle", "none"], default="tetherloc",
                   help="what sends the external vision: tetherloc sitl (default); the "
                        "control experiment sitl/oracle_ev.py (PX4's truth plus noise); or "
                        "nothing (none: a GNSS baseline, with --params "
                        "sitl/gnss-baseline.params; fly.py then waits for any position)")
    p.add_argument("--oracle-arg", action="append", default=[],
                   help="extra argument for oracle_ev.py (repeatable, e.g. --oracle-arg=--sigma=0.05)")
    p.add_argument("--note", default="", help="one line for the table's note")
    p.add_argument("--list", action="store_true", help="list the flights and exit")
    p.add_argument("--retable", metavar="OUT",
                   help="fly nothing: read the flights of an earlier campaign's --out folder "
                        "again (its campaign.json, the ULogs, the traces) and print its table "
                        "with this version's columns")
    a = p.parse_args()
    if a.list:
        for f in FLIGHTS:
            print(f"{f[0]:20s} {f[1]:9s} size {f[2]:g} m, height {f[3]:g} m")
        sys.exit(0)
    if not a.px4_build and not a.retable:
        p.error("give PX4's build folder: --px4-build DIR or PX4_BUILD_DIR")
    return a


def select(args):
    if not args.only:
        return list(FLIGHTS)
    names = [n for o in args.only for n in o.split(",") if n]
    names = [x for n in names for x in (BASELINE if n == "baseline" else [n])]
    by_name = {f[0]: f for f in FLIGHTS}
    out = []
    for n in names:
        if n in by_name:
            out.append(by_name[n])
            continue
        # NAME may also be SHAPE-SIZE-hHEIGHT for a flight not in the list
        try:
            shape, size, h = n.split("-")
            out.append((n, shape, float(size), float(h.lstrip("h"))))
        except ValueError:
            sys.exit(f"unknown flight {n!r}: one of {', '.join(by_name)}, 'baseline', "
                     "or SHAPE-SIZE-hHEIGHT")
    return out


# ---------------------------------------------------------------- processes

def ports_free():
    busy = []
    for port in PORTS:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            busy.append(port)
        finally:
            s.close()
    return busy


def start(cmd, log_path, env=None, cwd=None):
    f = open(log_path, "w")
    return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=cwd,
                            start_new_session=True), f


def stop(proc, name, log, grace=15.0):
    """SIGTERM, then SIGKILL after `grace` s; returns the exit status as text."""
    if proc is None:
        return "not started"
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            log(f"{name} did not stop {grace:g} s after SIGTERM: SIGKILL")
            proc.kill()
            proc.wait()
    return str(proc.returncode)


def wait_for_line(path, text, timeout, proc):
    end = time.time() + timeout
    while time.time() < end:
        if proc.poll() is not None:
            return False
        with open(path, errors="replace") as f:
            if text in f.read():
                return True
        time.sleep(0.2)
    return False


def px4_cmd(build, command, args, timeout=10.0):
    """A pxh command through PX4's client binary (bin/px4-COMMAND); its output."""
    try:
        r = subprocess.run([os.path.join(build, "bin", f"px4-{command}"), *args],
                           capture_output=True, text=True, timeout=timeout)
        return r.stdout + r.stderr
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"({command} failed: {e})\n"


# ---------------------------------------------------------------- analysis

def inv3(c):
    a, b, cc = c[0]
    d, e, f = c[1]
    g, h, i = c[2]
    det = a * (e * i - f * h) - b * (d * i - f * g) + cc * (d * h - e * g)
    if not det or det != det:
        return None
    return [[(e * i - f * h) / det, (cc * h - b * i) / det, (b * f - cc * e) / det],
            [(f * g - d * i) / det, (a * i - cc * g) / det, (cc * d - a * f) / det],
            [(d * h - e * g) / det, (b * g - a * h) / det, (a * e - b * d) / det]]


def trace_stats(path):
    """tetherloc's error against the truth while airborne (truth more than 0.2 m above
    its first value): RMSE, share beyond 3 sigma (Mahalanobis), share inside the 95 %
    ellipsoid (chi-square, 3 dof: 7.815), and the longest time its estimates stayed
    beyond 3 sigma in a row (from the first beyond to the next one within; issue 16's
    "for more than a moment")."""
    errs, d2s, n_all, z0, notched = [], [], 0, None, None
    run_start, longest, t_last = None, 0.0, None
    try:
        f = open(path)
    except OSError:
        return None
    with f:
        for line in f:
            try:
                o = json.loads(line)
            except ValueError:
                continue
            n_all += 1
            t = o.get("truth_ned_m")
            if not t:
                continue
            if z0 is None:
                z0 = t[2]
            if t[2] > z0 - 0.2:   # NED down: on or near the pad
                continue
            e = [o["ned_m"][k] - t[k] for k in range(3)]
            if isinstance(o.get("notch"), (int, float)):
                notched = (notched or 0) + (o["notch"] > 0)
            errs.append(math.sqrt(sum(x * x for x in e)))
            ci = inv3(o["cov_ned_m2"])
            if ci:
                d2 = sum(e[r] * ci[r][c] * e[c] for r in range(3) for c in range(3))
                d2s.append(d2)
                t_s = o.get("t_s")
                if isinstance(t_s, (int, float)):
                    t_last = t_s
                    if d2 > 9.0 and run_start is None:
                        run_start = t_s
                    elif d2 <= 9.0 and run_start is not None:
                        longest = max(longest, t_s - run_start)
                        run_start = None
    if run_start is not None and t_last is not None:
        longest = max(longest, t_last - run_start)
    if not errs:
        return {"estimates": n_all, "airborne": 0}
    return {"estimates": n_all, "airborne": len(errs),
            "rmse_m": math.sqrt(sum(x * x for x in errs) / len(errs)),
            "beyond_3sigma": sum(d > 9.0 for d in d2s) / len(d2s) if d2s else float("nan"),
            "in_95": sum(d <= 7.815 for d in d2s) / len(d2s) if d2s else float("nan"),
            "longest_beyond_3sigma_s": longest,
            "notch_share": None if notched is None else notched / len(errs)}


def ulog_stats(rootfs):
    """EV fusion from PX4's ULog while airborne (vehicle_land_detected.landed false)."""
    try:
        from pyulog import ULog
    except ImportError:
        return None
    logs = sorted(glob.glob(os.path.join(rootfs, "log", "*", "*.ulg")))
    if not logs:
        return None
    try:
        u = ULog(logs[-1], ["vehicle_land_detected", "estimator_aid_src_ev_pos",
                            "estimator_status_flags", "vehicle_visual_odometry",
                            "estimator_aid_src_ev_hgt", "estimator_aid_src_rng_hgt",
                            "ekf2_timestamps"])
    except Exception as e:  # noqa: BLE001 - a broken log is reported, not fatal
        return {"error": str(e)}
    d = {x.name: x.data for x in u.data_list if x.multi_id == 0}
    out = {"ulog": os.path.relpath(logs[-1], os.path.dirname(rootfs))}
    air = []  # (t0, t1) spans in the air, us
    if "vehicle_land_detected" in d:
        ts, landed = d["vehicle_land_detected"]["timestamp"], d["vehicle_land_detected"]["landed"]
        t_up = None
        for t, ld in zip(ts, landed):
            if not ld and t_up is None:
                t_up = t
            elif ld and t_up is not None:
                air.append((t_up, t))
                t_up = None
        if t_up is not None:
            air.append((t_up, ts[-1]))

    def in_air(t):
        return any(a <= t <= b for a, b in air)

    out["air_s"] = sum(b - a for a, b in air) / 1e6
    for topic, key in (("estimator_aid_src_ev_pos", "ev_pos"), ("estimator_aid_src_ev_hgt", "ev_hgt"),
                       ("estimator_aid_src_rng_hgt", "rng_hgt")):
        if topic in d:
            x = d[topic]
            idx = [i for i, t in enumerate(x["timestamp"]) if in_air(t)]
            if idx:
                out[f"{key}_samples"] = len(idx)
                out[f"{key}_fused"] = sum(bool(x["fused"][i]) for i in idx) / len(idx)
                out[f"{key}_rejected"] = sum(bool(x["innovation_rejected"][i]) for i in idx) / len(idx)
    if "estimator_status_flags" in d:
        x = d["estimator_status_flags"]
        idx = [i for i, t in enumerate(x["timestamp"]) if in_air(t)]
        if idx:
            out["cs_ev_pos"] = sum(bool(x["cs_ev_pos"][i]) for i in idx) / len(idx)
            # Spans in the air with EV position fusion off (EKF2 dead-reckoning).
            lost, t_off = [], None
            for i in idx:
                t, on = x["timestamp"][i], bool(x["cs_ev_pos"][i])
                if not on and t_off is None:
                    t_off = t
                elif on and t_off is not None:
                    lost.append((t - t_off) / 1e6)
                    t_off = None
            if t_off is not None:
                lost.append((x["timestamp"][idx[-1]] - t_off) / 1e6)
            out["ev_lost_n"] = len(lost)
            out["ev_lost_s"] = sum(lost)
    if "vehicle_visual_odometry" in d:
        x = d["vehicle_visual_odometry"]
        # Samples PX4 stamped more than 10 ms after it received them (a converged
        # timesync on a wrong offset; finding 15).
        ahead = [(b - a) / 1e6 for a, b in zip(x["timestamp"], x["timestamp_sample"]) if b > a + 10_000]
        out["ev_future_stamped"] = len(ahead)
        out["ev_future_max_s"] = max(ahead, default=0.0)
    # EV samples EKF2 took in: ekf2_timestamps is logged at EKF2's full rate and carries,
    # on the update that consumed a new vehicle_visual_odometry sample, that sample's time
    # relative to its own (0.1 ms units; 32767 = none). vehicle_visual_odometry itself is
    # logged at most every 30 ms in SITL (SDLOG_PROFILE 131 includes the vision and avoidance
    # set, which logs it with a 30 ms interval): its count in the log stops at 33.3 Hz.
    ev_ts = []
    if "ekf2_timestamps" in d:
        x = d["ekf2_timestamps"]
        ev_ts = sorted({int(t) + 100 * int(r) for t, r in
                        zip(x["timestamp"], x["visual_odometry_timestamp_rel"]) if r != 32767})
    if "vehicle_visual_odometry" in d:
        ts = d["vehicle_visual_odometry"]["timestamp"]
        if len(ts) > 1:
            out["vio_logged_hz"] = (len(ts) - 1) / ((ts[-1] - ts[0]) / 1e6)
    if len(ev_ts) > 1:
        ts = ev_ts
        out["ev_source"] = "ekf2_timestamps"
        out["vio_hz"] = (len(ts) - 1) / ((ts[-1] - ts[0]) / 1e6)
        gaps = [(b - a) / 1e6 for a, b in zip(ts[:-1], ts[1:])]
        out["vio_max_gap_s"] = max(gaps)
        if air:
            # estimates EKF2 took in each second from 5 s before to 20 s after the
            # take-off (issue 16: at least 25 Hz throughout the take-off)
            up = air[0][0]
            counts = [sum(1 for t in ts if up + k * 1e6 <= t < up + (k + 1) * 1e6)
                      for k in range(-5, 20)]
            out["vio_takeoff_min_per_s"] = min(counts)
            inair = [b - a for a, b in zip(ts[:-1], ts[1:]) if in_air(a)]
            if inair:
                out["ev_max_gap_air_s"] = max(inair) / 1e6
    return out


# ---------------------------------------------------------------- one flight

def fly_one(args, k, flight, out_dir, log):
    name, shape, size, height = flight
    d = os.path.join(out_dir, f"{k:02d}-{name}")
    os.makedirs(os.path.join(d, "rootfs"), exist_ok=True)
    load = os.getloadavg()
    rec = {"name": name, "shape": shape, "size_m": size, "height_m": height,
           "laps": args.laps, "dir": d, "load_avg": load,
           "start_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    log(f"[{k}] {name}: {shape} {size:g} m at {height:g} m, {args.laps:g} laps; load average "
        f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; outputs in {d}")
    busy = ports_free()
    if busy:
        rec.update(outcome="setup", reason=f"UDP port(s) {busy} in use: another PX4, "
                                            "tetherloc or campaign is running")
        log(f"[{k}] {rec['reason']}")
        return rec
    # a path estimate for the hard timeout: circumference-ish length / 0.2 m/s
    length = {"circle": 2 * math.pi * size, "sine": 2 * math.pi * size * 1.1,
              "triangle": 3 * size, "eight": 6.1 * size, "waypoints": 4 * 1.2 * size,
              "pilot": 0.0}[shape]
    est = args.laps * length / 0.2 + 2 * height / 0.3 + 2 * size / 0.2
    if shape == "pilot":  # fly.py's hover, stick programme and final hover
        est += 60 + 100 + 10 + size / 0.2
    hard = args.flight_timeout or 2 * est + 240
    rec["hard_timeout_s"] = hard
    build = os.path.abspath(args.px4_build)
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
    px4 = tl = fly = None
    files = []
    t_start = time.time()
    try:
        # PX4: fresh working folder = fresh parameters; tether.params exported as for
        # `set -a; . sitl/tether.params; set +a`
        sh = ('set -a; . "$1"; set +a; exec "$2/bin/px4" -d -w "$3" "$2/etc"')
        px4, f = start(["sh", "-c", sh, "sh", os.path.abspath(args.params), build,
                        os.path.join(d, "rootfs")], os.path.join(d, "px4.log"), env=env, cwd=d)
        files.append(f)
        if not wait_for_line(os.path.join(d, "px4.log"), "Startup script returned successfully",
                             60, px4):
            rec.update(outcome="setup", reason="PX4 did not start (px4.log)")
            return rec
        if args.ev_source == "oracle":
            ev_cmd = [args.python, os.path.join(HERE, "oracle_ev.py"), "--px4",
                      "udpin:0.0.0.0:14540", "--trace", os.path.join(d, "trace.jsonl"),
                      *args.oracle_arg]
        elif args.ev_source == "none":
            ev_cmd = ["sleep", "infinity"]
        else:
            config = (["--config", os.path.abspath(args.tetherloc_config)]
                      if args.tetherloc_config else [])
            ev_cmd = [os.path.abspath(args.tetherloc), "sitl", "--px4", "udpin:0.0.0.0:14540",
                      "--trace", os.path.join(d, "trace.jsonl"), *config, *args.tetherloc_arg]
        rec["ev_cmd"] = " ".join(shlex.quote(c) for c in ev_cmd)
        tl, f = start(ev_cmd, os.path.join(d, "tetherloc.log"), cwd=d)
        files.append(f)
        fly_cmd = [args.python, os.path.join(HERE, "fly.py"), "--shape", shape,
                   "--size", f"{size:g}", "--height", f"{height:g}", "--laps", f"{args.laps:g}",
                   "--json", os.path.join(d, "fly.json"), "--log", os.path.join(d, "fly.csv"),
                   *(["--aid", "any"] if args.ev_source == "none" else []), *args.fly_arg]
        rec["fly_cmd"] = " ".join(shlex.quote(c) for c in fly_cmd)
        fly, f = start(fly_cmd, os.path.join(d, "fly.log"), cwd=d)
        files.append(f)
        diag_t = None
        while fly.poll() is None:
            el = time.time() - t_start
            if el > hard:
                log(f"[{k}] hard timeout {hard:.0f} s: SIGINT to fly.py (it lands)")
                fly.send_signal(signal.SIGINT)
                try:
                    fly.wait(90)
                except subprocess.TimeoutExpired:
                    fly.kill()
                    fly.wait()
                rec["hard_timeout"] = True
                break
            if tl.poll() is not None and "tetherloc_exit" not in rec:
                rec["tetherloc_exit"] = tl.returncode
                log(f"[{k}] tetherloc sitl ended early with {tl.returncode} (tetherloc.log)")
            # PX4 diagnostics once, 60 s into the flight (mid-flight EV rates)
            if diag_t is None and el > 60:
                diag_t = el
                with open(os.path.join(d, "px4-diag-midflight.txt"), "w") as g:
                    g.write(px4_cmd(build, "listener", ["estimator_status_flags"]))
                    g.write(px4_cmd(build, "listener", ["estimator_aid_src_ev_pos"]))
                    g.write(px4_cmd(build, "uorb", ["top", "-1", "vehicle_visual_odometry"]))
            time.sleep(0.5)
        rec["fly_exit"] = fly.returncode
        with open(os.path.join(d, "px4-diag-end.txt"), "w") as g:
            for c, a in (("listener", ["estimator_status_flags"]),
                         ("listener", ["estimator_aid_src_ev_pos"]),
                         ("listener", ["timesync_status"]),
                         ("uorb", ["top", "-1", "vehicle_visual_odometry"])):
                g.write(f"$ px4-{c} {' '.join(a)}\n" + px4_cmd(build, c, a))
    finally:
        if fly is not None and fly.poll() is None:   # the campaign was interrupted
            fly.send_signal(signal.SIGINT)
            try:
                fly.wait(60)
            except subprocess.TimeoutExpired:
                fly.kill()
        rec["tetherloc_stop"] = stop(tl, "tetherloc", log, 10)
        rec["px4_stop"] = stop(px4, "PX4", log, 20)
        for f in files:
            f.close()
        rec["wall_s"] = time.time() - t_start
    try:
        with open(os.path.join(d, "fly.json")) as g:
            rec["fly"] = json.load(g)
        rec["outcome"], rec["reason"] = rec["fly"]["outcome"], rec["fly"]["reason"]
    except (OSError, ValueError):
        rec.update(outcome="setup", reason=f"fly.py wrote no result (exit {rec.get('fly_exit')}, "
                                           "fly.log)")
    if rec.get("hard_timeout"):
        rec["outcome"], rec["reason"] = "timeout", f"hard per-flight timeout {hard:.0f} s"
    rec["trace"] = trace_stats(os.path.join(d, "trace.jsonl"))
    rec["ulog"] = ulog_stats(os.path.join(d, "rootfs"))
    with open(os.path.join(d, "px4.log"), errors="replace") as g:
        lines = g.read().splitlines()
    rec["px4_timesync_resets"] = sum("time jump detected" in x for x in lines)
    rec["px4_warnings"] = [x for x in lines if x.startswith(("WARN", "ERROR"))
                           and "not found" not in x and "constrained by max speed" not in x][-20:]
    with open(os.path.join(d, "flight.json"), "w") as g:
        json.dump(rec, g, indent=1, default=float)
    log(f"[{k}] {name}: {rec['outcome']}" + (f" ({rec['reason']})" if rec.get("reason") else "")
        + f", {rec['wall_s']:.0f} s")
    return rec


# ---------------------------------------------------------------- table

def cm(x):
    return "–" if x is None or x != x else f"{100 * x:.1f} cm"


def pct(x):
    return "–" if x is None or x != x else f"{100 * x:.0f} %"


def machine():
    mem = 0
    try:
        with open("/proc/meminfo") as f:
            mem = int(f.readline().split()[1]) / 1024 / 1024
    except (OSError, ValueError, IndexError):
        pass
    return f"{os.cpu_count()}-core {platform.machine()}, {mem:.0f} GiB RAM"


def command_line():
    """This campaign's command, with the machine's paths as placeholders."""
    holders = {"--px4-build": "$PX4_BUILD_DIR", "--out": "$OUT", "--python": "$PYTHON",
               "--markdown": None, "--tetherloc": None, "--params": None, "--note": "NOTE"}
    out, argv, i = [], sys.argv[1:], 0
    while i < len(argv):
        key, eq, val = argv[i].partition("=")
        if key in holders:
            if not eq and i + 1 < len(argv):
                i += 1
                val = argv[i]
            if holders[key]:
                val = holders[key]
                if key == "--note":
                    val = "'…'"  # the note is printed below the command
            elif os.path.isabs(val):  # --markdown, --tetherloc, --params
                val = os.path.relpath(val, REPO) if val.startswith(REPO + os.sep) else "FILE"
            out.append(f"{key} {val}")
        else:
            out.append(shlex.quote(argv[i]))
        i += 1
    return "python3 sitl/campaign.py " + " ".join(out)


def git_state():
    """(short commit, uncommitted changes?) of the repository now."""
    commit = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip() or "?"
    dirty = subprocess.run(["git", "-C", REPO, "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return commit, bool(dirty)


def params_name(path):
    """The parameter file as a table names it: its path in the repository, or only its
    name when it lies outside (a table is for others to read, not this machine's paths)."""
    rel = os.path.relpath(os.path.abspath(path), REPO)
    return os.path.basename(path) if rel.startswith("..") else rel


def notch(tr):
    """`, notch 12 %`: the share of airborne estimates the tether-mode notch was engaged on,
    when the trace has it."""
    v = tr.get("notch_share")
    return "" if v is None else f", notch {pct(v)}"


def longest(tr):
    """` (0.23 s)`: the longest stretch beyond 3 sigma, when the trace has it."""
    v = tr.get("longest_beyond_3sigma_s")
    return "" if v is None else f" ({v:.2f} s)"


def table(args, recs, t0, state, head=None):
    if head is None:
        commit, dirty = state
        head = (f"Measured {t0:%Y-%m-%d} · commit `{commit}` (at the start){' with uncommitted changes' if dirty else ''}"
             f" · {machine()} · PX4 SIH in lockstep, fresh parameters per flight"
             f" (`{params_name(args.params)}`) · "
             f"command: `{command_line()}`")
    lines = [head, ""]
    if args.note:
        lines += [args.note, ""]
    lines += ["| # | flight | laps | load avg (1 min) | result | landed | EKF2 vs truth | "
              "truth vs setpoint | tetherloc vs truth | beyond 3σ (longest) / in 95 % | "
              "EV pos fused / rejected (in air) | range hgt fused (in air) | EV rate | EV in take-off | PX4 clock | path held |",
              "|---|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for k, r in enumerate(recs, 1):
        fl = r.get("fly") or {}
        sh = fl.get("shape") or {}
        tr = r.get("trace") or {}
        ul = r.get("ulog") or {}
        res = r["outcome"] + (f": {r['reason']}" if r["outcome"] != "completed" and r.get("reason") else "")
        res = res.replace("|", "/")
        if ul.get("ev_pos_samples"):
            ev = f"{pct(ul.get('ev_pos_fused'))} / {pct(ul.get('ev_pos_rejected'))}"
            if ul.get("ev_lost_n"):
                ev += f", lost {ul['ev_lost_n']}× {ul['ev_lost_s']:.1f} s"
            if ul.get("ev_future_stamped"):
                ev += f", {ul['ev_future_stamped']} stamped ≤ {ul['ev_future_max_s']:.2f} s ahead"
        elif fl.get("flight", {}).get("aid_polls"):
            ev = (f"{pct(fl['flight'].get('aid_fused_share'))} / "
                  f"{pct(fl['flight'].get('aid_rejected_share'))} (polls)")
        else:
            ev = "–"
        rate = ul.get("vio_hz")
        tko = ul.get("vio_takeoff_min_per_s")
        clock = fl.get("clock_rate")
        lines.append(
            f"| {k} | {r['shape']} {r['size_m']:g} m, h {r['height_m']:g} m | {r['laps']:g} | "
            f"{r['load_avg'][0]:.1f} | {res} | {'yes' if fl.get('landed') else 'no'} | "
            f"{cm(sh.get('ekf_vs_truth_m'))} | {cm(sh.get('truth_vs_setpoint_m'))} | "
            f"{cm(tr.get('rmse_m'))}{notch(tr)} | {pct(tr.get('beyond_3sigma'))}{longest(tr)} / {pct(tr.get('in_95'))} | "
            f"{ev} | {pct(ul.get('rng_hgt_fused', 0.0 if ul.get('ev_pos_samples') else None))} | "
            f"{'–' if rate is None else f'{rate:.1f} Hz'}"
            f"{'' if ul.get('ev_max_gap_air_s') is None else ', gap %.2f s' % ul['ev_max_gap_air_s']} | "
            f"{'–' if tko is None else f'≥ {tko} / s'} | "
            f"{'–' if clock is None or clock != clock else f'{clock:.2f}'} | "
            f"{'–' if fl.get('held_s') is None else '%.0f s' % fl['held_s']} |")
    n_ok = sum(r["outcome"] == "completed" and (r.get("fly") or {}).get("landed") for r in recs)
    lines += ["", f"{n_ok} of {len(recs)} flights completed and landed. "
              "EKF2 vs truth and truth vs setpoint: 3-D RMSE over the shape (fly.py; truth = "
              "HIL_STATE_QUATERNION). tetherloc vs truth: 3-D RMSE of its estimates while "
              "airborne (its trace; notch: the share of them the tether-mode notch was engaged on), beyond 3σ = Mahalanobis distance with its covariance > 3 "
              "(2.9 % expected for a Gaussian; longest: the longest time its estimates stayed "
              "beyond it in a row), in 95 % = inside the 95 % ellipsoid. EV pos "
              "fused / rejected: shares of estimator_aid_src_ev_pos samples in PX4's ULog "
              "while airborne (lost: the times and seconds cs_ev_pos was false in the air; stamped ahead: vehicle_visual_odometry samples PX4 stamped more than 10 ms after it received them); range hgt fused: the same for estimator_aid_src_rng_hgt (SIH's simulated rangefinder). EV rate: the EV samples EKF2 took in (ekf2_timestamps in PX4's ULog; the logged "
              "vehicle_visual_odometry topic stops at 33.3 Hz, the SITL logger's 30 ms interval); EV in take-off: the fewest of them "
              "in any second from 5 s before to 20 s after the take-off. PX4 clock: "
              "PX4 time / wall time. Path held: time fly.py held the setpoint while EKF2 lagged "
              "more than 0.3 m."]
    return "\n".join(lines) + "\n"


def retable(args):
    """The table of an earlier campaign, its logs read again by this version."""
    out = os.path.abspath(args.retable)
    try:
        with open(os.path.join(out, "campaign.json")) as f:
            recs = json.load(f)
        with open(os.path.join(out, "campaign.md")) as f:
            head = f.readline().rstrip("\n")
    except (OSError, ValueError) as e:
        sys.exit(f"--retable {out}: not a campaign's output folder ({e})")
    for r in recs:
        r["trace"] = trace_stats(os.path.join(r["dir"], "trace.jsonl"))
        r["ulog"] = ulog_stats(os.path.join(r["dir"], "rootfs"))
    commit, dirty = git_state()
    md = table(args, recs, None, None, head=head + f" · logs read again with `campaign.py "
               f"--retable` at commit `{commit}`{' with uncommitted changes' if dirty else ''}")
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(md)
    else:
        sys.stdout.write(md)


def main():
    args = parse_args()
    if args.retable:
        retable(args)
        return
    flights = select(args)
    for p, what in ((os.path.join(args.px4_build, "bin", "px4"), "PX4 binary"),
                    (args.tetherloc, "tetherloc binary"), (args.params, "parameter file")):
        if not os.path.exists(p):
            sys.exit(f"{what} not found: {p}")
    out = args.out or tempfile.mkdtemp(prefix="tetherloc-campaign-")
    out = os.path.abspath(out)
    if out.startswith(REPO + os.sep):
        sys.exit(f"--out {out} is inside the repository: use a folder outside it")
    os.makedirs(out, exist_ok=True)
    t0 = datetime.datetime.now(datetime.timezone.utc)
    logf = open(os.path.join(out, "campaign.log"), "a")

    def log(msg):
        line = f"{datetime.datetime.now():%H:%M:%S} {msg}"
        print(line, file=sys.stderr, flush=True)
        logf.write(line + "\n")
        logf.flush()

    state = git_state()
    log(f"campaign of {len(flights)} flight(s) into {out}")
    recs = []
    interrupted = False

    def save():
        # After every flight, so a campaign stopped by a signal keeps the table of the
        # flights it flew (and --retable can read them).
        md = table(args, recs, t0, state)
        with open(os.path.join(out, "campaign.md"), "w") as f:
            f.write(md)
        with open(os.path.join(out, "campaign.json"), "w") as f:
            json.dump(recs, f, indent=1, default=float)
        return md

    md = None
    for k, fl in enumerate(flights, 1):
        try:
            recs.append(fly_one(args, k, fl, out, log))
        except KeyboardInterrupt:
            log("interrupted")
            interrupted = True
            break
        md = save()
    if not recs:
        sys.exit(1)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(md)
        log(f"table written to {args.markdown}")
    else:
        sys.stdout.write(md)
    log(f"outputs in {out}")
    ok = all(r["outcome"] == "completed" and (r.get("fly") or {}).get("landed") for r in recs)
    sys.exit(0 if ok and not interrupted else 1)


if __name__ == "__main__":
    main()
