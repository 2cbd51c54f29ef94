#!/usr/bin/env python3
"""How old the external vision is when EKF2 gets it, read from a SITL flight's ULog.

EKF2 places each vehicle_visual_odometry sample at its timestamp_sample minus
EKF2_EV_DELAY. This finds the delay d for which the sample matches where the vehicle
was, vehicle_local_position_groundtruth at timestamp_sample - d: the d (0-200 ms, 1 ms
steps) with the smallest horizontal RMS difference while airborne (vehicle_land_detected),
their constant offset removed (EV is in the tether's frame about the base, the truth in
PX4's own). It is everything between the vehicle being somewhere and the estimate of
that place reaching PX4: the tether's and the sensors' response, tetherloc's pipeline,
the link. The truth is the centre of gravity, EV the tether's attachment point: their
lever arm turns with the attitude, a few millimetres here.

    python3 sitl/ulog_ev_delay.py FLIGHT.ulg [FLIGHT.ulg ...]

One line per log, then the median over them: the value for EKF2_EV_DELAY. Needs pyulog
and numpy.

Given tetherloc's own trace instead (`tetherloc sitl --trace FILE.jsonl`), the same match
of its estimates (`ned_m` at `t_s`) against the truth it was given with each sample
(`truth_ned_m`, airborne: more than 1 m up): how late the simulated tether and sensors
follow the vehicle, before any link or clock.
"""

import json
import sys

import numpy as np

from ulog_errors import read_topics

TOPICS = ["vehicle_visual_odometry", "vehicle_local_position_groundtruth",
          "vehicle_land_detected"]


def delay(path):
    """(best delay s, RMS m at 0, RMS m at the best delay, samples) of one log."""
    d, _ = read_topics(path, TOPICS)
    ev, gt, land = d["vehicle_visual_odometry"], d["vehicle_local_position_groundtruth"], d["vehicle_land_detected"]
    te = ev["timestamp_sample"].astype(float) * 1e-6
    pe = np.stack([ev["position[0]"], ev["position[1]"]], 1)
    airborne = np.interp(te, land["timestamp"] * 1e-6, 1.0 - land["landed"].astype(float)) > 0.5
    ok = airborne & np.isfinite(pe).all(1)
    te, pe = te[ok], pe[ok]
    if len(te) < 100:
        sys.exit(f"{path}: {len(te)} airborne EV samples, too few")
    tg = gt["timestamp"].astype(float) * 1e-6
    pg = np.stack([gt["x"], gt["y"]], 1)

    return best_lag(te, pe, tg, pg)


def trace_delay(path):
    """The same as `delay` for a tetherloc trace: its estimates against its truth."""
    t, p, g = [], [], []
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            if r.get("ned_m") is None or r.get("truth_ned_m") is None:
                continue
            if r["truth_ned_m"][2] < -1.0:
                t.append(r["t_s"])
                p.append(r["ned_m"][:2])
                g.append(r["truth_ned_m"][:2])
    if len(t) < 100:
        sys.exit(f"{path}: {len(t)} airborne estimates with a truth, too few")
    t, p, g = np.array(t), np.array(p), np.array(g)
    return best_lag(t, p, t, g)


def best_lag(te, pe, tg, pg):
    """(delay s, RMS m at 0, RMS m at it, samples): the delay d in 0-200 ms at which the
    horizontal positions pe at te best match the truth pg interpolated at te - d, their
    mean offset removed."""
    def rms(lag):
        g = np.stack([np.interp(te - lag, tg, pg[:, k]) for k in range(2)], 1)
        r = pe - g
        r -= r.mean(0)
        return float(np.sqrt((r ** 2).sum(1).mean()))

    lags = np.arange(0.0, 0.2005, 0.001)
    errs = np.array([rms(x) for x in lags])
    i = int(errs.argmin())
    return float(lags[i]), errs[0], float(errs[i]), len(te)


def main():
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if len(sys.argv) > 1 else 2
    found = []
    for path in sys.argv[1:]:
        lag, e0, e1, n = (trace_delay if path.endswith(".jsonl") else delay)(path)
        found.append(lag)
        print(f"{path}: EV {lag * 1e3:.0f} ms behind the truth "
              f"(horizontal RMS {e0 * 100:.2f} cm at 0 ms, {e1 * 100:.2f} cm at it; {n} samples)")
    if len(found) > 1:
        print(f"median over {len(found)} logs: {np.median(found) * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
