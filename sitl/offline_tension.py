#!/usr/bin/env python3
"""The simulated tether's tension when a SITL flight's truth is replayed offline.

Reads the CSV `sitl/ulog_truth.py FLIGHT.ulg truth.csv` writes (PX4's true states from the
ULog) or the one `tetherloc sitl --record-truth` writes (the states the live coupling used, on
its clock: replayed as they are, they reproduce the live tether), optionally truncates it as PX4 v1.16 sends it in HIL_STATE_QUATERNION (--quantise:
lat/lon to 1e-7 deg, altitude to mm, velocity to cm/s toward zero, the quaternion to 1e-4;
as tests/fixtures/make_px4_quantised_truth.py) and adds random jitter to the states' times
(--jitter-ms: a Gaussian standard deviation, each draw clipped to 9 ms so the 20 ms states
stay in order), stretches their times uniformly (--stretch S: t0 + (t - t0) * S, which lowers
every frequency of the vehicle's motion by S, as timing a tether by the wall clock did while
PX4's clock ran at 1/S of it), or, for a --record-truth CSV, re-times its states by PX4's
clock (--retime FLIGHT.ulg: each state's arrival_s mapped through the ULog's timesync_status,
which pairs PX4's time with tetherloc's clock about once a second). It runs `tetherloc sitl
--truth ... -o LOG` (the live coupling, offline) and prints, from that log's `tension_n`, the
mean and standard deviation in every 20 s, the largest tension, how many rows exceed --limit
(the estimator's max_tension_n, 5 N), and how many 5 s windows swing by more than 0.8 N
(standard deviation; the whip rule of tests/sitl_quantised.rs); then `tetherloc evaluate` on
the log: the estimate's RMSE against the coupling's truth, its coverage and what the
estimator held back (`held_tension`: the tension and the plane checks at once, the tether not
a hanging chain; `held_over_tension`: the tension above 5 N).

    python3 sitl/ulog_truth.py FLIGHT.ulg truth.csv
    python3 sitl/offline_tension.py truth.csv --tetherloc target/release/tetherloc \\
        [--quantise] [--jitter-ms 2] [--seed N] [--stretch 1.015]
    python3 sitl/offline_tension.py truth-live.csv --retime FLIGHT.ulg

Compare with the live flight's counters in tetherloc's log (campaign.py keeps it as
tetherloc.log in each flight's folder). --retime needs pyulog and numpy.
"""

import argparse
import collections
import csv
import math
import os
import random
import subprocess
import sys
import tempfile

LAT0, LON0, ALT0 = 47.397742, 8.545594, 489.4  # SIH_LOC_LAT0/LON0/H0 defaults
R = 6371000.0


def quantise(n, e, d, vn, ve, vd, q):
    """A local NED state truncated as PX4 v1.16's HIL_STATE_QUATERNION carries it."""
    lat = int((LAT0 + math.degrees(n / R)) * 1e7)
    lon = int((LON0 + math.degrees(e / (R * math.cos(math.radians(LAT0))))) * 1e7)
    alt = int((ALT0 - d) * 1000)
    n = math.radians(lat * 1e-7 - LAT0) * R
    e = math.radians(lon * 1e-7 - LON0) * R * math.cos(math.radians(LAT0))
    d = ALT0 - alt / 1000
    v = [int(x * 100) / 100 for x in (vn, ve, vd)]
    return [n, e, d, *v, *[round(x * 1e4) / 1e4 for x in q]]


def sd(v):
    m = sum(v) / len(v)
    return math.sqrt(sum((x - m) ** 2 for x in v) / len(v))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("truth", help="CSV from sitl/ulog_truth.py or tetherloc sitl --record-truth")
    p.add_argument("--tetherloc", default="target/release/tetherloc")
    p.add_argument("--quantise", action="store_true", help="truncate as PX4 sends it")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="random jitter on the states' times (standard deviation, ms)")
    p.add_argument("--jitter-seed", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="the tether simulator's seed")
    p.add_argument("--limit", type=float, default=5.0, help="tension limit counted (N)")
    p.add_argument("--stretch", type=float, default=1.0,
                   help="scale the states' times by S about the first (default 1)")
    p.add_argument("--retime", metavar="ULOG",
                   help="re-time a --record-truth CSV by PX4's clock from this flight's ULog")
    args = p.parse_args()
    if not (math.isfinite(args.stretch) and args.stretch > 0):
        sys.exit("--stretch must be > 0")
    px4_time = retimer(args.retime) if args.retime else None

    rng = random.Random(args.jitter_seed)
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "truth.csv")
        with open(args.truth) as f, open(src, "w") as out:
            for k, line in enumerate(f):
                if k == 0:
                    out.write(line)
                    continue
                v = [float(x) for x in line.split(",")]
                if len(v) not in (11, 12):
                    sys.exit(f"{args.truth}:{k + 1}: expected 11 or 12 numbers")
                t, state, extra = v[0], v[1:11], v[11:]
                if px4_time is not None:
                    if not extra:
                        sys.exit(f"{args.truth}:{k + 1}: --retime needs the arrival_s column "
                                 "of a --record-truth CSV")
                    t = px4_time(extra[0])
                t0 = t if k == 1 else t0
                t = t0 + (t - t0) * args.stretch
                if args.quantise:
                    state = quantise(*state[:6], state[6:])
                if args.jitter_ms > 0:
                    t += max(-0.009, min(0.009, rng.gauss(0.0, args.jitter_ms / 1000)))
                out.write(",".join(repr(x) for x in [t, *state, *extra]) + "\n")
        log = os.path.join(tmp, "tether.csv")
        subprocess.run([args.tetherloc, "sitl", "--truth", src, "-o", log,
                        "--seed", str(args.seed)], check=True, stderr=subprocess.DEVNULL)
        rows = [(float(r["t_s"]), float(r["tension_n"]))
                for r in csv.DictReader(l for l in open(log) if not l.startswith("#"))
                if r["tension_n"] not in ("", "nan")]
        rows = [(t, x) for t, x in rows if math.isfinite(x)]
        if not rows:
            sys.exit("no tension in the replayed log")
        w20, w5 = collections.defaultdict(list), collections.defaultdict(list)
        for t, x in rows:
            w20[int(t // 20)].append(x)
            w5[int(t // 5)].append(x)
        for k in sorted(w20):
            print(f"{20 * k:5d}-{20 * k + 20:<5d} s  tension mean "
                  f"{sum(w20[k]) / len(w20[k]):.2f} N, sd {sd(w20[k]):.2f} N")
        swinging = [5 * k for k in sorted(w5) if len(w5[k]) > 100 and sd(w5[k]) > 0.8]
        print(f"largest {max(x for _, x in rows):.2f} N; above {args.limit:g} N: "
              f"{sum(x > args.limit for _, x in rows)} of {len(rows)} rows; 5 s windows "
              f"swinging by more than 0.8 N: {len(swinging)}"
              + (f" (from {swinging[0]} s)" if swinging else ""))
        ev = subprocess.run([args.tetherloc, "evaluate", log], capture_output=True, text=True)
        if ev.returncode != 0:
            sys.exit(f"tetherloc evaluate failed: {ev.stderr.strip()}")
        print("tetherloc evaluate:")
        print("\n".join(l for l in ev.stdout.splitlines()
                        if l.startswith(("flight ", "overall", "skipped", "fused"))))


def retimer(ulog):
    """PX4's time (s) at a tetherloc clock time (s), from the ULog's timesync_status pairs."""
    import numpy as np
    from pyulog import ULog
    d = ULog(ulog, ["timesync_status"]).get_dataset("timesync_status").data
    keep = d["remote_timestamp"] > 0
    ours, px4 = d["remote_timestamp"][keep] / 1e6, d["timestamp"][keep] / 1e6
    if len(ours) < 2:
        sys.exit(f"{ulog}: fewer than two timesync_status samples with tetherloc's clock")
    return lambda a: float(np.interp(a, ours, px4))


if __name__ == "__main__":
    main()
