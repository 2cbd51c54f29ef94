#!/usr/bin/env python3
"""A control experiment for the closed loop: PX4's own truth as external vision.

Stands where `tetherloc sitl` stands (PX4 SIH's onboard link, default
udpin:0.0.0.0:14540) and sends VISION_POSITION_ESTIMATE at --rate Hz, built from the
simulator's truth (HIL_STATE_QUATERNION) instead of a tether: the tether attachment point
(--attach in body FRD, as EKF2_EV_POS_X/Y/Z) in the base's local NED frame, plus white
Gaussian noise of --sigma metres per axis, with the covariance sigma^2 I. Everything else
of the loop (PX4, EKF2's parameters, fly.py, the EV rate) stays as in a tetherloc flight,
so a campaign flown with it (`sitl/campaign.py --ev-source oracle`) separates what PX4,
EKF2 and fly.py do with a perfect-but-noisy position from what tetherloc's estimate adds.

It is not a localisation method: PX4's truth exists only in a simulator.

The truth is placed as fly.py places it: its first state is --truth-start (local NED of
the centre of gravity relative to the base; default 0.1 0 -0.4, tetherloc's pad and its
0.10 m attachment offset), later states by their geodetic displacement from the first.
PX4 v1.16 leaves HIL_STATE_QUATERNION.time_usec at 0 and this script answers no
TIMESYNC, so PX4 stamps each estimate at its arrival (mavlink_receiver: sync_stamp
without a converged time sync); --delay holds each one back by that much, to model a
sensor latency. --trace FILE writes one JSON line per estimate in tetherloc's trace
format (ned_m, cov_ned_m2, truth_ned_m), which campaign.py's statistics read.
"""

import argparse
import collections
import json
import math
import os
import random
import signal
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

m = mavutil.mavlink
EARTH_RADIUS_M = 6371000.0
HIL_STATE_QUATERNION_ID = 115


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--px4", default="udpin:0.0.0.0:14540",
                   help="PX4's onboard MAVLink link (default udpin:0.0.0.0:14540)")
    p.add_argument("--rate", type=float, default=30.0, help="estimates per second (30)")
    p.add_argument("--sigma", type=float, default=0.03,
                   help="noise std-dev per axis and reported std-dev, m (0.03)")
    p.add_argument("--delay", type=float, default=0.0,
                   help="hold every estimate back this long before sending it, s (0)")
    p.add_argument("--attach", type=float, nargs=3, default=[0.0, 0.0, 0.10],
                   metavar=("X", "Y", "Z"), help="attachment point in body FRD, m")
    p.add_argument("--truth-start", type=float, nargs=3, default=[0.1, 0.0, -0.4],
                   metavar=("N", "E", "D"), help="local NED of the first true state, m")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise (0)")
    p.add_argument("--trace", help="write every estimate as one JSON line to FILE")
    p.add_argument("--velocity-sigma", type=float, default=0.0,
                   help="also send the true velocity plus white noise of this std-dev per "
                        "axis (m/s), as ODOMETRY instead of VISION_POSITION_ESTIMATE; EKF2 "
                        "fuses it with EKF2_EV_CTRL bit 2 (default 0: position only)")
    return p.parse_args()


def rotate(q, v):
    """v (body FRD) rotated by the body-to-NED quaternion q = (w, x, y, z)."""
    w, x, y, z = q
    # v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    ux = (y * v[2] - z * v[1], z * v[0] - x * v[2], x * v[1] - y * v[0])
    uux = (y * ux[2] - z * ux[1], z * ux[0] - x * ux[2], x * ux[1] - y * ux[0])
    return tuple(v[k] + 2 * w * ux[k] + 2 * uux[k] for k in range(3))


def main():
    args = parse_args()
    if not (args.rate > 0 and args.sigma > 0 and args.delay >= 0 and args.velocity_sigma >= 0):
        sys.exit("--rate and --sigma must be > 0, --delay and --velocity-sigma >= 0")
    rng = random.Random(args.seed)
    mav = mavutil.mavlink_connection(args.px4, source_system=1,
                                     source_component=m.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    trace = open(args.trace, "w") if args.trace else None
    origin = None
    target = None
    next_due = 0.0
    last_hb = 0.0
    pending = collections.deque()   # (due wall time, message fields, trace line)
    var = args.sigma ** 2
    cov = [float("nan")] * 21
    cov[0] = cov[6] = cov[11] = var
    for k in (1, 2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14):
        cov[k] = 0.0
    sent = 0
    print(f"oracle EV: truth + {args.sigma:g} m noise at {args.rate:g} Hz, delay "
          f"{args.delay:g} s, on {args.px4}", flush=True)
    while not stop:
        now = time.time()
        if now - last_hb > 1.0:
            mav.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID,
                                   0, 0, m.MAV_STATE_ACTIVE)
            last_hb = now
        while pending and pending[0][0] <= now:
            _, (n, e, dn, vel), line = pending.popleft()
            if args.velocity_sigma > 0:
                vcov = [float("nan")] * 21
                vcov[0] = vcov[6] = vcov[11] = args.velocity_sigma ** 2
                for k in (1, 2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14):
                    vcov[k] = 0.0
                mav.mav.odometry_send(0, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_LOCAL_NED, n, e, dn,
                                      [float("nan")] * 4, *vel, float("nan"), float("nan"),
                                      float("nan"), cov, vcov, 0, m.MAV_ESTIMATOR_TYPE_VISION, 0)
            else:
                mav.mav.vision_position_estimate_send(0, n, e, dn, float("nan"), float("nan"),
                                                      float("nan"), cov, 0)
            sent += 1
            if trace:
                trace.write(line + "\n")
        msg = mav.recv_match(blocking=True, timeout=0.005)
        if msg is None:
            continue
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.autopilot == m.MAV_AUTOPILOT_PX4 and target is None:
            target = msg.get_srcSystem()
            mav.mav.command_long_send(target, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                      HIL_STATE_QUATERNION_ID, 1e6 / 50.0, 0, 0, 0, 0, 0)
            print(f"PX4 is system {target}; asked for HIL_STATE_QUATERNION at 50 Hz", flush=True)
        elif t == "HIL_STATE_QUATERNION":
            lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
            if origin is None:
                origin = (lat, lon, alt)
            lat0, lon0, alt0 = origin
            s = args.truth_start
            cog = (s[0] + math.radians(lat - lat0) * EARTH_RADIUS_M,
                   s[1] + math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0)),
                   s[2] - (alt - alt0))
            arm = rotate(tuple(msg.attitude_quaternion), args.attach)
            truth = tuple(cog[k] + arm[k] for k in range(3))
            # a schedule, not a minimum interval: 30 Hz out of 50 Hz truths is 30 Hz
            if now < next_due:
                continue
            next_due = max(next_due + 1.0 / args.rate, now - 0.5 / args.rate)
            est = tuple(truth[k] + rng.gauss(0.0, args.sigma) for k in range(3))
            # HIL_STATE_QUATERNION's ground speed (cm/s, NED) of the centre of gravity
            vel = tuple(v / 100.0 + rng.gauss(0.0, args.velocity_sigma)
                        for v in (msg.vx, msg.vy, msg.vz))
            line = json.dumps({"t_s": now, "ned_m": est, "truth_ned_m": truth,
                               "cov_ned_m2": [[var if r == c else 0.0 for c in range(3)]
                                              for r in range(3)], "status": "oracle"})
            pending.append((now + args.delay, (*est, vel), line))
    if trace:
        trace.close()
    print(f"oracle EV: {sent} estimates sent", flush=True)


if __name__ == "__main__":
    main()
