#!/usr/bin/env python3
"""Cuts a simulated flight log down to the golden replay log and hand-edits a few rows.

Usage: make_log.py SIM.csv OUT.csv. Keeps every 3rd row of the 50 Hz simulation (pad,
steep take-off with clamped samples, cruise, landing, the rejected touchdown) and edits
the rows listed in EDITS so that every path of the pipeline a log can reach is exercised:
beta_d given directly (with and without the gimbal), a missing tension, and each rejection
reason that a well-formed log can produce. (NaN / infinite cells are not among them: the
log reader refuses the whole file, `log.rs`, so they cannot appear in a replayable log.)
Untouched cells are copied as text, so the simulator's digits are kept exactly.
"""

import csv
import math
import sys

STEP = 3


def beta_d_from_gimbal(row):
    """`frames::drone_tether_angle`: the gimbal tangent in the base frame, its elevation
    in the vertical plane at the base azimuth."""
    a, b = float(row["drone_gimbal_a_rad"]), float(row["drone_gimbal_b_rad"])
    w, x, y, z = (float(row[k]) for k in ("qw", "qx", "qy", "qz"))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    d = (-math.sin(b), math.sin(a) * math.cos(b), -math.cos(a) * math.cos(b))
    # Rotate d by the unit quaternion (w, x, y, z), then t = -(q d).
    r = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    t = [-sum(r[i][j] * d[j] for j in range(3)) for i in range(3)]
    al = float(row["alpha_o_rad"])
    return math.atan2(t[2], t[0] * math.cos(al) + t[1] * math.sin(al))


def drop_gimbal(row):
    for k in ("drone_gimbal_a_rad", "drone_gimbal_b_rad", "qw", "qx", "qy", "qz"):
        row[k] = ""


def elevation_only(row):
    """beta_d computed from the gimbal, then gimbal and attitude removed."""
    row["beta_d_rad"] = repr(beta_d_from_gimbal(row))
    drop_gimbal(row)


def both(row):
    """beta_d computed from the gimbal, gimbal kept (used for the planarity check only)."""
    row["beta_d_rad"] = repr(beta_d_from_gimbal(row))


def impossible(row):
    """Base end steeper than the drone end by far more than the noise."""
    row["beta_o_rad"] = "1.2"
    row["beta_d_rad"] = "0.2"
    drop_gimbal(row)


def set_(key, value):
    def f(row):
        row[key] = value

    return f


def twist_gimbal(row):
    """The drone's gimbal reads a tether 0.6 rad off the base's vertical plane."""
    row["drone_gimbal_a_rad"] = repr(float(row["drone_gimbal_a_rad"]) + 0.6)


# Row index in the cut log (t_s = 0.06 * index) -> edit.
EDITS = {
    60: elevation_only,  # steep take-off, beta_d given directly
    150: elevation_only,  # cruise
    151: both,
    175: set_("tension_n", ""),  # no tension: no slack check
    200: set_("tension_n", "0.2"),  # -> rejected:slack
    210: set_("length_m", "0"),  # -> rejected:bad_length
    220: set_("length_m", "-1.5"),  # -> rejected:bad_length
    230: impossible,  # -> rejected:impossible
    240: twist_gimbal,  # -> rejected:non_planar
    400: both,  # landing
}


def main():
    src, dst = sys.argv[1], sys.argv[2]
    with open(src, newline="") as f:
        reader = csv.DictReader(f)
        fields = reader.fieldnames
        rows = [r for i, r in enumerate(reader) if i % STEP == 0]
    for i, edit in EDITS.items():
        edit(rows[i])
    with open(dst, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
