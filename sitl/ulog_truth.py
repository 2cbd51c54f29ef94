#!/usr/bin/env python3
"""Write PX4's true vehicle states from a SITL flight's ULog as the CSV that
`tetherloc sitl --truth CSV -o LOG` reads: t_s,n_m,e_m,d_m,vn_mps,ve_mps,vd_mps,qw,qx,qy,qz
(PX4 time, local NED position and velocity of the centre of gravity, attitude body FRD ->
NED), from vehicle_local_position_groundtruth and vehicle_attitude_groundtruth (the
attitude interpolated to the position's stamps).

    python3 sitl/ulog_truth.py FLIGHT.ulg truth.csv
    tetherloc sitl --truth truth.csv -o tether.csv     # the same coupling, offline
    tetherloc evaluate tether.csv

Needs pyulog and numpy.
"""

import sys

import numpy as np
from pyulog import ULog


def topic(ulog, name):
    for d in ulog.data_list:
        if d.name == name:
            return d.data
    sys.exit(f"{name} is not in the log (a SITL log with ground truth is needed)")


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    ulog = ULog(sys.argv[1])
    lp = topic(ulog, "vehicle_local_position_groundtruth")
    at = topic(ulog, "vehicle_attitude_groundtruth")
    t = lp["timestamp"] * 1e-6
    ta = at["timestamp"] * 1e-6
    q = np.stack([np.interp(t, ta, at[f"q[{i}]"]) for i in range(4)], axis=1)
    q /= np.linalg.norm(q, axis=1)[:, None]
    cols = [t, lp["x"], lp["y"], lp["z"], lp["vx"], lp["vy"], lp["vz"],
            q[:, 0], q[:, 1], q[:, 2], q[:, 3]]
    np.savetxt(sys.argv[2], np.stack(cols, axis=1), delimiter=",", fmt="%.7f",
               header="t_s,n_m,e_m,d_m,vn_mps,ve_mps,vd_mps,qw,qx,qy,qz", comments="")
    print(f"{sys.argv[2]}: {len(t)} states, {t[-1] - t[0]:.1f} s")


if __name__ == "__main__":
    main()
