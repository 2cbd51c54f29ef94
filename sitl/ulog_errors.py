#!/usr/bin/env python3
"""Where a SITL flight's path error comes from, read from PX4's ULog alone.

Splits the vehicle's distance from its setpoint into EKF2's error (vehicle_local_position
against vehicle_local_position_groundtruth) and the controller's (vehicle_local_position
against trajectory_setpoint, also along and across the path: a mean along it is a lag),
and prints EKF2's velocity error and its roll / pitch / yaw
error (vehicle_attitude against vehicle_attitude_groundtruth), and EKF2 against its own
input: the external vision samples (vehicle_visual_odometry, each taken as describing the
vehicle EKF2_EV_DELAY before its timestamp_sample, as EKF2 does) against the truth, and
EKF2 against the truth, both horizontal with their means over the window removed (the
vision frame's origin is the tether base, not PX4's), and the mean normalised innovation
of the samples EKF2 fused (estimator_aid_src_ev_pos: innovation² / innovation variance, 1
when EKF2's expectation is right, below 1 when the innovations are smaller than it
expected), all while airborne
(vehicle_land_detected) and, with --from/--to, only in that window of seconds after the
log's start. Every figure is an RMS over the log's 100-125 Hz vehicle_local_position
samples, paired in PX4 time (no arrival-time pairing as in fly.py).

The truth's frame is PX4's own local frame, EKF2's the tether's (the base at the origin):
their constant offset is removed as the median difference over the 0.5 s before
take-off, when both are at rest on the pad; an error EKF2 has on the pad and not in the
air therefore shows in "EKF2 vs truth" (fly.py's figure, placed by --truth-start, does not
have it). The other figures do not depend on that offset.

    python3 sitl/ulog_errors.py FLIGHT.ulg [--from S] [--to S] [--json]

Needs pyulog and numpy.
"""

import argparse
import json
import sys

import numpy as np
from pyulog import ULog

TOPICS = ["vehicle_local_position", "vehicle_local_position_groundtruth",
          "trajectory_setpoint", "vehicle_land_detected", "vehicle_attitude",
          "vehicle_attitude_groundtruth"]
EV_TOPICS = ["vehicle_visual_odometry", "estimator_aid_src_ev_pos"]


def euler(q):
    """(roll, pitch, yaw) in radians of quaternions q = (w, x, y, z), arrays."""
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def read_topics(path, topics, optional=()):
    """The first instance of each of `topics` (and of `optional` where present) in the ULog
    at `path`, by name, and the log's parameters; exits naming the topics the log lacks."""
    u = ULog(path, list(topics) + list(optional))
    d = {x.name: x.data for x in u.data_list if x.multi_id == 0}
    missing = [t for t in topics if t not in d]
    if missing:
        sys.exit(f"{path}: no {', '.join(missing)} in the log")
    return d, u.initial_parameters


def errors(path, t_from=None, t_to=None):
    d, params = read_topics(path, TOPICS, EV_TOPICS)
    ev, aid = d.get("vehicle_visual_odometry"), d.get("estimator_aid_src_ev_pos")
    lp, gt, sp = d["vehicle_local_position"], d["vehicle_local_position_groundtruth"], d["trajectory_setpoint"]
    land, att, gatt = d["vehicle_land_detected"], d["vehicle_attitude"], d["vehicle_attitude_groundtruth"]
    t = lp["timestamp"].astype(float)
    t0 = t[0]

    def at(src, keys, ts):
        return np.stack([np.interp(ts, src["timestamp"], src[k]) for k in keys], 1)

    def airborne(ts):
        return np.interp(ts, land["timestamp"], 1.0 - land["landed"].astype(float)) > 0.5

    air = airborne(t)
    if not air.any():
        sys.exit(f"{path}: the vehicle never left the ground")
    p = np.stack([lp["x"], lp["y"], lp["z"]], 1)
    g = at(gt, ["x", "y", "z"], t)
    i_up = int(np.argmax(air))
    rest = (t < t[i_up]) & (t > t[i_up] - 0.5e6)
    if not rest.any():
        sys.exit(f"{path}: no samples on the pad before take-off")
    g += np.median(p[rest] - g[rest], 0)
    s = at(sp, ["position[0]", "position[1]", "position[2]"], t)
    sv = at(sp, ["velocity[0]", "velocity[1]"], t)
    v = np.stack([lp["vx"], lp["vy"], lp["vz"]], 1)
    gv = at(gt, ["vx", "vy", "vz"], t)
    keep = air & np.all(np.isfinite(s), 1)
    rel = (t - t0) / 1e6
    if t_from is not None:
        keep &= rel >= t_from
    if t_to is not None:
        keep &= rel <= t_to
    if not keep.any():
        sys.exit(f"{path}: no airborne samples with a setpoint in the window")

    def rms(e, axes=slice(0, 3)):
        return float(np.sqrt(np.mean(np.sum(e[keep][:, axes] ** 2, 1))))

    # EKF2 vs its setpoint along and across the path (horizontal, by the setpoint's velocity;
    # where it moves at 5 cm/s or more): a mean along the path is a lag, a mean across it
    # an offset towards the inside or outside of a turn.
    speed = np.hypot(sv[:, 0], sv[:, 1])
    moving = keep & np.isfinite(speed) & (speed >= 0.05)
    u = sv / np.where(moving, speed, 1.0)[:, None]
    d = (p - s)[:, :2]
    along = d[:, 0] * u[:, 0] + d[:, 1] * u[:, 1]
    across = -d[:, 0] * u[:, 1] + d[:, 1] * u[:, 0]

    def mean_rms(x):
        x = x[moving]
        return [float(x.mean()), float(np.sqrt(np.mean(x ** 2)))] if x.size else [None, None]

    def in_window(ts):
        k = airborne(ts)
        rel_ts = (ts - t0) / 1e6
        if t_from is not None:
            k &= rel_ts >= t_from
        if t_to is not None:
            k &= rel_ts <= t_to
        return k

    ta = att["timestamp"].astype(float)
    ka = in_window(ta)
    e_att = euler(np.array([att[f"q[{i}]"] for i in range(4)]))
    g_att = euler(np.array([np.interp(ta, gatt["timestamp"], gatt[f"q[{i}]"]) for i in range(4)]))
    de = np.degrees(np.angle(np.exp(1j * (e_att - g_att))))[:, ka]

    def demeaned_rms(e):
        return float(np.sqrt(np.mean(np.sum((e - e.mean(0)) ** 2, 1)))) if len(e) else None

    ev_fig = {"ev_vs_truth_horizontal_demeaned_m": None, "ev_innovation_nis_mean": None}
    if ev is not None:
        delay_us = 1e3 * float(params.get("EKF2_EV_DELAY", 0.0))
        ts = ev["timestamp_sample"].astype(float)
        k = in_window(ts)
        pe = np.stack([ev["position[0]"], ev["position[1]"]], 1)[k]
        ge = at(gt, ["x", "y"], ts[k] - delay_us)
        ev_fig["ev_vs_truth_horizontal_demeaned_m"] = demeaned_rms(pe - ge)
    if aid is not None:
        k = in_window(aid["timestamp"].astype(float)) & aid["fused"].astype(bool)
        if k.any():
            nis = [aid[f"innovation[{i}]"][k] ** 2 / aid[f"innovation_variance[{i}]"][k] for i in (0, 1)]
            ev_fig["ev_innovation_nis_mean"] = float(np.mean(nis))
    return {
        "samples": int(keep.sum()),
        "ekf_vs_truth_m": rms(p - g), "ekf_vs_truth_horizontal_m": rms(p - g, slice(0, 2)),
        "ekf_vs_truth_horizontal_demeaned_m": demeaned_rms((p - g)[keep][:, :2]),
        **ev_fig,
        "ekf_vs_setpoint_m": rms(p - s), "ekf_vs_setpoint_horizontal_m": rms(p - s, slice(0, 2)),
        "truth_vs_setpoint_m": rms(g - s), "truth_vs_setpoint_horizontal_m": rms(g - s, slice(0, 2)),
        "ekf_vs_setpoint_along_mean_rms_m": mean_rms(along),
        "ekf_vs_setpoint_across_mean_rms_m": mean_rms(across),
        "ekf_velocity_error_mps": rms(v - gv),
        "ekf_velocity_error_per_axis_mps": [float(x) for x in np.sqrt(np.mean((v - gv)[keep] ** 2, 0))],
        "roll_error_deg": float(np.sqrt(np.mean(de[0] ** 2))),
        "pitch_error_deg": float(np.sqrt(np.mean(de[1] ** 2))),
        "yaw_error_deg": float(np.sqrt(np.mean(de[2] ** 2))),
    }


def main():
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument("ulog")
    a.add_argument("--from", dest="t_from", type=float, help="window start, s after the log's start")
    a.add_argument("--to", dest="t_to", type=float, help="window end, s after the log's start")
    a.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = a.parse_args()
    r = errors(args.ulog, args.t_from, args.t_to)
    if args.json:
        print(json.dumps(r, indent=1))
        return
    print(f"{r['samples']} airborne samples (RMS; horizontal in brackets)")
    for label, key in (("EKF2 vs truth", "ekf_vs_truth"), ("EKF2 vs its setpoint", "ekf_vs_setpoint"),
                       ("truth vs setpoint", "truth_vs_setpoint")):
        print(f"  {label:22s} {100 * r[key + '_m']:6.1f} cm ({100 * r[key + '_horizontal_m']:.1f} cm)")
    al, ac = r["ekf_vs_setpoint_along_mean_rms_m"], r["ekf_vs_setpoint_across_mean_rms_m"]
    if al[0] is not None:
        print(f"  EKF2 vs its setpoint   along the path mean {100 * al[0]:+.1f} cm (RMS {100 * al[1]:.1f}), "
              f"across it (+ left) mean {100 * ac[0]:+.1f} cm (RMS {100 * ac[1]:.1f})")
    va = ", ".join(f"{x:.3f}" for x in r["ekf_velocity_error_per_axis_mps"])
    print(f"  EKF2 velocity error    {r['ekf_velocity_error_mps']:.3f} m/s (N, E, D: {va})")
    print(f"  EKF2 attitude error    roll {r['roll_error_deg']:.2f} deg, pitch "
          f"{r['pitch_error_deg']:.2f} deg, yaw {r['yaw_error_deg']:.2f} deg")
    evh, nis = r["ev_vs_truth_horizontal_demeaned_m"], r["ev_innovation_nis_mean"]
    if evh is not None:
        print(f"  horizontal, means removed: EKF2 vs truth "
              f"{100 * r['ekf_vs_truth_horizontal_demeaned_m']:.1f} cm, its EV input vs truth {100 * evh:.1f} cm")
    if nis is not None:
        print(f"  EV innovations fused   mean innovation^2 / innovation variance {nis:.2f}")


if __name__ == "__main__":
    main()
