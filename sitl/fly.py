#!/usr/bin/env python3
"""Fly the paper's trajectories in PX4 SITL (OFFBOARD mode) on the tether estimate.

Connects to PX4 on its own MAVLink link (default: the SITL GCS link, PX4 sends to
UDP 14550), waits until EKF2 has a local position from external vision, arms, switches
to OFFBOARD and streams SET_POSITION_TARGET_LOCAL_NED: vertical take-off to --height,
--laps of the shape at --speed, back above the start, descent, Land mode, disarm. The
path runs on PX4's clock (LOCAL_POSITION_NED.time_boot_ms), which in lockstep runs slower
than the wall clock on a busy machine.

The shapes are those of tetherloc's simulator (src/sim/trajectory.rs), drawn in the base
frame and turned into PX4's local NED with the base bearing --bearing (config key
frame.base_bearing_deg): circle of radius SIZE, equilateral triangle of side SIZE
(centroid at the centre), figure-eight x = SIZE sin t, y = SIZE sin t cos t, sine (the
circle with the height h + A sin(k t)) and waypoints (4 per lap, seeded random points in
the disc of radius SIZE and a height band around h: the same ChaCha8 sequence as
`tetherloc sim --shape waypoints --seed SEED`).

--shape pilot flies as a pilot with a joystick would, in Position mode with
MANUAL_CONTROL at 20 Hz instead of OFFBOARD: arm, climb with the throttle stick to
--height, pitch stick forward until --size m from the base (0: stay above the take-off
point), hover --hover s with centred sticks, move every stick in turn (STICKS below),
hover 10 s, Land mode (ended early, it centres the sticks for 2 s first: a stick moved
in Land mode is PX4's pilot override, back to Position mode). Its "setpoint" is where
Position mode holds the vehicle: EKF2's position when the sticks were centred, in the
hover phases only.

A flight ends early, with Land mode and a non-zero exit status, when the truth is more
than --abort-distance from the setpoint for --abort-time ("diverged", 2), when the path
clock was held for the vehicle's lag longer than --max-hold or a pilot's climb or flight
out took longer than --climb-limit s of PX4 time ("stuck", 3), when the flight
takes longer than --timeout ("timeout", 3) or when PX4 leaves OFFBOARD ("left-offboard",
5); a vehicle still armed 60 s after the Land command is disarmed ("not-landed", 4).
Setup failures exit with 1. --json FILE writes the outcome and the summary.

About once a second it prints whether EKF2 fuses EV position and height (cs_ev_pos /
cs_ev_hgt of uORB estimator_status_flags, read with `listener` over the MAVLink shell;
plus ESTIMATOR_STATUS.flags), EKF2's LOCAL_POSITION_NED, the setpoint and the simulator's
truth (HIL_STATE_QUATERNION), and at the end a summary: RMSE of the EKF position against
the setpoint path and against the truth, and of the truth against the setpoint path.
"""

import argparse
import csv
import json
import math
import os
import re
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

m = mavutil.mavlink

# PX4 custom modes (src/modules/commander/px4_custom_mode.h).
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_AUTO_LAND = 6
# SET_POSITION_TARGET_LOCAL_NED: use position and velocity and yaw, ignore the rest.
TYPE_MASK_POS_VEL_YAW = (
    m.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | m.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | m.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
EARTH_RADIUS_M = 6371000.0
# --shape pilot: the default of --climb-limit. The climb stick (750) asks Position mode for
# 0.12 m/s (PX4's stick expo on MPC_Z_VEL_MAX_UP 0.5); PX4's take-off ramp leaves the
# vertical velocity integral near zero thrust, and that small error takes about 27 s to
# wind it back before lift-off. 3.5 m then take 30 s more.
CLIMB_LIMIT_S = 120.0
SHAPES = ["circle", "triangle", "eight", "sine", "waypoints", "pilot"]
PX4_MAIN_POSCTL = 3
# --shape pilot: a pilot with a joystick in Position mode (MANUAL_CONTROL at 20 Hz; x
# pitch, y roll, r yaw in [-1000, 1000], z throttle in [0, 1000], 500 = hold height).
# After the climb and --hover s of hover with centred sticks: (seconds, x, y, z, r) each
# followed by 3 s centred, then 10 s of hover and Land mode.
STICKS = [(3, 400, 0, 500, 0), (3, -400, 0, 500, 0), (3, 0, 400, 500, 0),
          (3, 0, -400, 500, 0), (2, 0, 0, 500, 300), (2, 0, 0, 500, -300),
          (2, 0, 0, 700, 0), (2, 0, 0, 300, 0), (3, 300, 300, 500, 0)]
EXIT = {"completed": 0, "setup": 1, "diverged": 2, "stuck": 3, "timeout": 3,
        "not-landed": 4, "left-offboard": 5, "left-position": 5, "interrupted": 6}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="udpin:0.0.0.0:14550",
                   help="MAVLink address of PX4 (default: SITL GCS link, udpin:0.0.0.0:14550)")
    p.add_argument("--shape", choices=SHAPES, default="circle")
    p.add_argument("--size", type=float, default=1.5,
                   help="radius (circle, sine), side (triangle), half-width (eight), disc "
                        "radius (waypoints), m (default 1.5)")
    p.add_argument("--sine-amplitude", type=float, default=0.4,
                   help="sine: height amplitude A, m (default 0.4, as tetherloc sim)")
    p.add_argument("--sine-periods", type=float, default=3.0,
                   help="sine: height periods per lap k (default 3, config.toml "
                        "sim.sine_periods_per_lap)")
    p.add_argument("--seed", type=int, default=0,
                   help="waypoints: seed of the sequence, as `tetherloc sim --seed` (default 0)")
    p.add_argument("--height", type=float, default=2.0,
                   help="flight height above the base, m (local NED down = -HEIGHT; default 2)")
    p.add_argument("--center", type=float, nargs=2, default=[0.0, 0.0], metavar=("N", "E"),
                   help="centre of the shape in local NED, m (default: the base, 0 0)")
    p.add_argument("--bearing", type=float, default=0.0,
                   help="base bearing psi, degrees clockwise from North (default 0)")
    p.add_argument("--speed", type=float, default=0.2, help="speed along the path, m/s (0.2)")
    p.add_argument("--vspeed", type=float, default=0.3, help="climb/descent speed, m/s (0.3)")
    p.add_argument("--climb-limit", type=float, default=CLIMB_LIMIT_S,
                   help="--shape pilot: end the flight ('stuck') when the climb to --height "
                        "or the flight out to --size takes longer than this, s of PX4 time "
                        f"({CLIMB_LIMIT_S:g})")
    p.add_argument("--laps", type=float, default=2.0, help="laps of the shape (default 2)")
    p.add_argument("--max-lag", type=float, default=0.3,
                   help="hold the path while EKF2's position is farther than this from the "
                        "setpoint, m (default 0.3; a '*' after the phase marks it)")
    p.add_argument("--land-height", type=float, default=0.5,
                   help="height above the start at which Land mode takes over, m (0.5)")
    p.add_argument("--truth-start", type=float, nargs=3, default=[0.1, 0.0, -0.4],
                   metavar=("N", "E", "D"),
                   help="true local NED position of the vehicle at start, to place the "
                        "simulator's truth in the base's frame (default 0.1 0 -0.4: "
                        "tetherloc's pad [0.1, 0, 0.3] and the attachment 0.10 m below "
                        "the centre of gravity)")
    p.add_argument("--abort-distance", type=float, default=1.5,
                   help="end the flight (Land, exit 2, 'diverged') when the truth is farther "
                        "than this from the setpoint for --abort-time, m (default 1.5; 0: off)")
    p.add_argument("--abort-time", type=float, default=2.0,
                   help="seconds beyond --abort-distance before the flight ends (default 2)")
    p.add_argument("--max-hold", type=float, default=30.0,
                   help="end the flight (Land, exit 3, 'stuck') when the path clock has been "
                        "held for the lag this many seconds of PX4 time in a row (default 30)")
    p.add_argument("--timeout", type=float, default=0.0,
                   help="end the flight (Land, exit 3, 'timeout') after this many wall-clock "
                        "seconds in OFFBOARD (default 0: twice the path's duration + 60 s)")
    p.add_argument("--json", help="write the outcome and the summary to this JSON file")
    p.add_argument("--aid", choices=["ev", "any"], default="ev",
                   help="before arming wait for EV position and height fused (ev, the "
                        "default) or for any local position (any: a GNSS baseline flight "
                        "without external vision, sitl/gnss-baseline.params)")
    p.add_argument("--wait", type=float, default=60.0,
                   help="seconds to wait for EV fusion before giving up (default 60)")
    p.add_argument("--log", help="write every sample to this CSV file")
    p.add_argument("--hover", type=float, default=60.0,
                   help="pilot: seconds of hover with centred sticks before the stick "
                        "moves (default 60)")
    return p.parse_args()


# ---------------------------------------------------------------- the setpoint path

def rust_round(x):
    """f64::round: halves away from zero (Python's round() rounds them to even)."""
    return math.floor(abs(x) + 0.5) * (1 if x >= 0 else -1)


class ChaCha8:
    """rand_chacha 0.9's ChaCha8Rng::seed_from_u64 and rand 0.9's random::<f64>(), to
    draw the same waypoints as src/sim/trajectory.rs."""

    M32 = 0xFFFFFFFF

    def __init__(self, seed):
        st, key = seed & 0xFFFFFFFFFFFFFFFF, []
        for _ in range(8):  # rand_core's seed_from_u64: PCG32 fills the 32-byte key
            st = (st * 6364136223846793005 + 11634580027462260723) & 0xFFFFFFFFFFFFFFFF
            xs, rot = (((st >> 18) ^ st) >> 27) & self.M32, st >> 59
            key.append(((xs >> rot) | (xs << ((32 - rot) & 31))) & self.M32)
        self.key, self.counter, self.buf = key, 0, []

    def _block(self):
        m32 = self.M32
        s0 = [0x61707865, 0x3320646E, 0x79622D32, 0x6B206574, *self.key,
              self.counter & m32, self.counter >> 32, 0, 0]
        x = list(s0)

        def qr(a, b, c, d):
            for (p, q, r, n) in ((a, b, d, 16), (c, d, b, 12), (a, b, d, 8), (c, d, b, 7)):
                x[p] = (x[p] + x[q]) & m32
                v = x[r] ^ x[p]
                x[r] = ((v << n) | (v >> (32 - n))) & m32

        for _ in range(4):  # 8 rounds
            qr(0, 4, 8, 12), qr(1, 5, 9, 13), qr(2, 6, 10, 14), qr(3, 7, 11, 15)
            qr(0, 5, 10, 15), qr(1, 6, 11, 12), qr(2, 7, 8, 13), qr(3, 4, 9, 14)
        self.counter += 1
        self.buf += [(x[i] + s0[i]) & m32 for i in range(16)]

    def random(self):
        while len(self.buf) < 2:
            self._block()
        lo, hi = self.buf[0], self.buf[1]
        del self.buf[:2]
        return ((lo | (hi << 32)) >> 11) * (1.0 / (1 << 53))


def shape_points(args):
    """Vertices of the shape in the base frame (x, y, z above the flight height), as in
    src/sim/trajectory.rs."""
    shape, size, laps, h = args.shape, args.size, max(args.laps, 0.0), args.height
    if shape == "triangle":
        r = size / math.sqrt(3.0)
        corners = [(r * math.cos(math.pi / 2 + k * 2 * math.pi / 3),
                    r * math.sin(math.pi / 2 + k * 2 * math.pi / 3), 0.0) for k in range(3)]
        n = max(1, rust_round(3 * laps))
        return [corners[i % 3] for i in range(n + 1)]
    if shape == "waypoints":
        rng = ChaCha8(args.seed ^ 0x57415950)
        pts = []
        for _ in range(max(2, rust_round(4 * laps))):
            rad = size * math.sqrt(rng.random())
            az = rng.random() * 2 * math.pi
            dz = (rng.random() - 0.5) * 0.6 * min(h, 2.0)
            pts.append((rad * math.cos(az), rad * math.sin(az), dz))
        return pts
    n = max(2, math.ceil(720 * laps))
    pts = []
    for i in range(n + 1):
        th = i / n * laps * 2 * math.pi
        if shape == "circle":
            pts.append((size * math.cos(th), size * math.sin(th), 0.0))
        elif shape == "sine":
            pts.append((size * math.cos(th), size * math.sin(th),
                        args.sine_amplitude * math.sin(args.sine_periods * th)))
        else:  # eight (lemniscate of Gerono)
            pts.append((size * math.sin(th), size * math.sin(th) * math.cos(th), 0.0))
    return pts


class Path:
    """Piecewise-linear NED path at piecewise-constant speed; .at(t) -> (pos, vel, phase)."""

    def __init__(self, args, start):
        psi = math.radians(args.bearing)
        cn, ce = args.center
        down = -args.height
        ned = [(cn + x * math.cos(psi) + y * math.sin(psi),
                ce + x * math.sin(psi) - y * math.cos(psi), down - z)
               for x, y, z in shape_points(args)]
        above = (start[0], start[1], down)
        land = (start[0], start[1], start[2] - args.land_height)
        legs = [("takeoff", [above], args.vspeed), ("transfer", [ned[0]], args.speed),
                ("shape", ned[1:], args.speed), ("return", [above], args.speed),
                ("descent", [land], args.vspeed)]
        self.pts, self.times, self.phases = [tuple(start)], [0.0], []
        for phase, pts, v in legs:
            for p in pts:
                d = math.dist(p, self.pts[-1])
                if d < 1e-9:
                    continue
                self.pts.append(p)
                self.times.append(self.times[-1] + d / v)
                self.phases.append(phase)
        self.duration = self.times[-1]

    def at(self, t):
        if t >= self.duration:
            return self.pts[-1], (0.0, 0.0, 0.0), "descent"
        t = max(t, 0.0)
        # segments are short and few thousand: a linear scan from the last index is enough
        i = getattr(self, "_i", 0)
        if self.times[i] > t:
            i = 0
        while self.times[i + 1] < t:
            i += 1
        self._i = i
        t0, t1 = self.times[i], self.times[i + 1]
        a, b = self.pts[i], self.pts[i + 1]
        f = (t - t0) / (t1 - t0)
        pos = tuple(a[k] + f * (b[k] - a[k]) for k in range(3))
        vel = tuple((b[k] - a[k]) / (t1 - t0) for k in range(3))
        return pos, vel, self.phases[i]


class Pilot:
    """--shape pilot's stick programme; .at(t) -> (hold point or None, vel, phase) as Path."""

    def __init__(self, args):
        self.phase, self.hold = "takeoff", None
        self.duration = args.hover + sum(d + 3 for d, *_ in STICKS) + 10.0

    def at(self, t):
        return self.hold, (0.0, 0.0, 0.0), self.phase


# ---------------------------------------------------------------- PX4 link

class Px4:
    def __init__(self, url):
        self.mav = mavutil.mavlink_connection(url, source_system=255,
                                              source_component=m.MAV_COMP_ID_MISSIONPLANNER)
        self.lpos = None                       # latest LOCAL_POSITION_NED
        self.lpos_t = 0.0                      # its arrival time (s, time.time())
        self.truth = None                      # latest truth, local NED, m
        self.truth_origin = None               # first HIL_STATE_QUATERNION (lat, lon, alt)
        self.est_flags = None                  # ESTIMATOR_STATUS.flags
        self.ev_pos = self.ev_hgt = None       # from `listener estimator_status_flags`
        self.ev_t = 0.0
        self.heartbeat = None
        self.yaw = None
        self.shell_buf = ""
        self.on_truth = None
        self.on_flags = None                   # callback(ev_pos, ev_hgt) per printout
        self.on_aid = None                     # callback(rejected, fused, max test ratio)
        self.clock0 = None                     # first (PX4 boot time, wall time), s

    def wait_autopilot(self, timeout=30.0):
        end = time.time() + timeout
        while time.time() < end:
            hb = self.mav.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb and hb.autopilot == m.MAV_AUTOPILOT_PX4 and hb.get_srcComponent() == 1:
                self.mav.target_system, self.mav.target_component = hb.get_srcSystem(), 1
                self.heartbeat = hb
                return
        sys.exit(f"no PX4 heartbeat on {self.mav.address} within {timeout:.0f} s")

    def command(self, cmd, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.mav.command_long_send(self.mav.target_system, self.mav.target_component,
                                       cmd, 0, *p)

    def set_interval(self, msg_id, hz):
        self.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def set_mode(self, main, sub=0):
        self.command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def mode(self):
        if self.heartbeat is None:
            return (0, 0), False
        cm = self.heartbeat.custom_mode
        armed = bool(self.heartbeat.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
        return ((cm >> 16) & 0xFF, (cm >> 24) & 0xFF), armed

    def shell(self, line):
        """Send one line to PX4's MAVLink shell (nsh); replies arrive as SERIAL_CONTROL."""
        data = (line + "\n").encode()
        while data:
            chunk, data = data[:70], data[70:]
            self.mav.mav.serial_control_send(
                m.SERIAL_CONTROL_DEV_SHELL,
                m.SERIAL_CONTROL_FLAG_EXCLUSIVE | m.SERIAL_CONTROL_FLAG_RESPOND,
                0, 0, len(chunk), list(chunk) + [0] * (70 - len(chunk)))

    def poll(self):
        """Handle every message waiting on the link."""
        while True:
            msg = self.mav.recv_match(blocking=False)
            if msg is None:
                return
            t = msg.get_type()
            if msg.get_srcSystem() != self.mav.target_system and t != "BAD_DATA":
                continue
            if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.heartbeat = msg
            elif t == "LOCAL_POSITION_NED":
                self.lpos, self.lpos_t = msg, time.time()
                if self.clock0 is None:
                    self.clock0 = (msg.time_boot_ms / 1e3, self.lpos_t)
            elif t == "ATTITUDE":
                self.yaw = msg.yaw
            elif t == "ESTIMATOR_STATUS":
                self.est_flags = msg.flags
            elif t == "HIL_STATE_QUATERNION":
                self._truth(msg)
            elif t == "STATUSTEXT":
                print(f"  PX4: {msg.text}")
            elif t == "COMMAND_ACK" and msg.result != m.MAV_RESULT_ACCEPTED:
                name = m.enums["MAV_CMD"].get(msg.command)
                res = m.enums["MAV_RESULT"].get(msg.result)
                print(f"  PX4 refused {name.name if name else msg.command}: "
                      f"{res.name if res else msg.result}")
            elif t == "SERIAL_CONTROL" and msg.count:
                self.shell_buf = (self.shell_buf + bytes(msg.data[:msg.count]).decode(
                    "utf-8", "replace"))[-8000:]
                self._parse_shell()

    FLAGS_RE = re.compile(r"TOPIC: estimator_status_flags.*?cs_ev_pos: (True|False)"
                          r".*?cs_ev_hgt: (True|False)", re.S)
    AID_RE = re.compile(r"TOPIC: estimator_aid_src_ev_pos.*?test_ratio: \[([^\]]*)\]"
                        r".*?innovation_rejected: (True|False)\s+fused: (True|False)", re.S)

    def _parse_shell(self):
        """Take the complete `listener` printouts out of the shell's output."""
        end = 0
        for mt in self.FLAGS_RE.finditer(self.shell_buf):
            self.ev_pos, self.ev_hgt = mt.group(1) == "True", mt.group(2) == "True"
            self.ev_t = time.time()
            end = max(end, mt.end())
            if self.on_flags:
                self.on_flags(self.ev_pos, self.ev_hgt)
        for mt in self.AID_RE.finditer(self.shell_buf):
            try:
                ratio = max(float(v) for v in mt.group(1).split(","))
            except ValueError:
                ratio = float("nan")
            end = max(end, mt.end())
            if self.on_aid:
                self.on_aid(mt.group(2) == "True", mt.group(3) == "True", ratio)
        if end:
            self.shell_buf = self.shell_buf[end:]

    def _truth(self, msg):
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        if self.truth_origin is None:
            self.truth_origin = (lat, lon, alt)
        lat0, lon0, alt0 = self.truth_origin
        n = math.radians(lat - lat0) * EARTH_RADIUS_M
        e = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        self.truth = (n, e, -(alt - alt0))
        if self.on_truth:
            self.on_truth()

    def lpos_now(self):
        """The EKF position if it arrived within 40 ms, to pair with a truth sample.

        PX4 v1.16 leaves HIL_STATE_QUATERNION.time_usec at 0 (its stream never sets it),
        so truth and estimate are paired by arrival time; both come at 50 Hz."""
        if self.lpos is None or time.time() - self.lpos_t > 0.04:
            return None
        return (self.lpos.x, self.lpos.y, self.lpos.z)

    def boot_s(self):
        """PX4's own time (s since boot) of the newest LOCAL_POSITION_NED, or None."""
        return self.lpos.time_boot_ms / 1e3 if self.lpos is not None else None

    def clock_rate(self):
        """PX4's clock rate against the wall clock since the first LOCAL_POSITION_NED."""
        if self.clock0 is None or self.lpos_t - self.clock0[1] < 1.0:
            return float("nan")
        return (self.lpos.time_boot_ms / 1e3 - self.clock0[0]) / (self.lpos_t - self.clock0[1])

    def ev_fused(self):
        """(cs_ev_pos, cs_ev_hgt) if the shell answered in the last 3 s, else (None, None)."""
        if time.time() - self.ev_t > 3.0:
            return None, None
        return self.ev_pos, self.ev_hgt


def fmt3(v):
    return "(" + ", ".join(f"{x:+6.2f}" for x in v) + ")" if v else "(  n/a )"


def yesno(b):
    return "n/a" if b is None else ("yes" if b else "NO")


def rmse(errs):
    return math.sqrt(sum(e * e for e in errs) / len(errs)) if errs else float("nan")


class Result:
    """Outcome and figures of a flight, for the summary and --json."""

    def __init__(self, args):
        self.args = args
        self.data = {"shape": args.shape, "size_m": args.size, "height_m": args.height,
                     "laps": args.laps, "outcome": None, "reason": "", "landed": False}

    def finish(self, outcome, reason=""):
        self.data["outcome"], self.data["reason"] = outcome, reason
        if self.args.json:
            with open(self.args.json, "w") as f:
                json.dump(self.data, f, indent=1, default=float)
        if outcome != "completed":
            print(f"flight result: {outcome}" + (f" ({reason})" if reason else ""))
        sys.exit(EXIT[outcome])


def main():
    args = parse_args()
    res = Result(args)
    px4 = Px4(args.url)
    print(f"waiting for PX4 on {args.url} ...")
    px4.wait_autopilot()
    print(f"PX4 system {px4.mav.target_system} found")
    px4.set_interval(m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50)
    px4.set_interval(m.MAVLINK_MSG_ID_ATTITUDE, 20)
    px4.set_interval(m.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 2)
    px4.set_interval(m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 50)
    px4.shell("")  # starts the shell

    # ---- wait for a local position fused from EV
    t_wait = time.time()
    last_ask = 0.0
    while True:
        px4.poll()
        now = time.time()
        if now - last_ask > 1.0:
            last_ask = now
            px4.shell("listener estimator_status_flags")
            ev_pos, ev_hgt = px4.ev_fused()
            print(f"[wait {now - t_wait:5.1f} s] EV pos fused {yesno(ev_pos)}, "
                  f"EV hgt fused {yesno(ev_hgt)}, ESTIMATOR_STATUS.flags "
                  f"{px4.est_flags if px4.est_flags is not None else 'n/a'}, "
                  f"LOCAL_POSITION_NED {fmt3((px4.lpos.x, px4.lpos.y, px4.lpos.z)) if px4.lpos else 'n/a'}")
            if ev_pos and ev_hgt and px4.lpos and px4.yaw is not None:
                break
            # ESTIMATOR_STATUS: relative horizontal and absolute vertical position valid
            if (args.aid == "any" and px4.est_flags is not None and px4.lpos
                    and px4.yaw is not None and px4.est_flags & 8 and px4.est_flags & 32
                    and now - t_wait > 10.0):
                break
            if now - t_wait > args.wait:
                print("EKF2 does not fuse EV position and height: is `tetherloc sitl` "
                      "running and were the parameters of sitl/tether.params set?")
                res.finish("setup", "no EV fusion")
        time.sleep(0.01)
    print(f"{'EV position and height fused' if args.aid == 'ev' else 'local position valid'} "
          f"after {time.time() - t_wait:.1f} s of waiting")
    res.data["ev_wait_s"] = time.time() - t_wait

    start = (px4.lpos.x, px4.lpos.y, px4.lpos.z)
    yaw = px4.yaw
    path = Pilot(args) if args.shape == "pilot" else Path(args, start)
    timeout = args.timeout if args.timeout > 0 else 2 * path.duration + 60.0
    print(f"start (EKF) {fmt3(start)}, {args.shape} size {args.size} m at {args.height} m, "
          f"{args.laps:g} laps, {path.duration:.0f} s of setpoints (timeout {timeout:.0f} s)")
    res.data["path_s"] = path.duration

    log = None
    if args.log:
        log = csv.writer(open(args.log, "w", newline=""))
        log.writerow(["t_s", "phase", "sp_n", "sp_e", "sp_d", "ekf_n", "ekf_e", "ekf_d",
                      "truth_n", "truth_e", "truth_d", "ev_pos", "ev_hgt", "est_flags"])

    samples = []  # (phase, sp, ekf, truth) at each truth sample
    t0 = None        # wall time of the start of the path
    t_path = 0.0     # time along the path (s): stops while the vehicle lags behind
    truth_off = None
    cur = {"phase": "wait"}          # the phase the shell's answers are counted in
    flags_n = {}                     # phase -> [printouts, with cs_ev_pos and cs_ev_hgt]
    aid_n = {}                       # phase -> [printouts, rejected, fused, max ratio]

    def on_flags(ev_pos, ev_hgt):
        c = flags_n.setdefault(cur["phase"], [0, 0])
        c[0] += 1
        c[1] += bool(ev_pos and ev_hgt)

    def on_aid(rejected, fused, ratio):
        c = aid_n.setdefault(cur["phase"], [0, 0, 0, 0.0])
        c[0] += 1
        c[1] += rejected
        c[2] += fused
        if ratio == ratio:
            c[3] = max(c[3], ratio)

    px4.on_flags, px4.on_aid = on_flags, on_aid

    def on_truth():
        nonlocal truth_off
        if t0 is None or px4.lpos is None:
            return
        if truth_off is None:
            truth_off = tuple(args.truth_start[k] - px4.truth[k] for k in range(3))
        truth = tuple(px4.truth[k] + truth_off[k] for k in range(3))
        ekf = px4.lpos_now()
        t = time.time() - t0
        sp, _, phase = path.at(t_path)
        samples.append((phase, sp, ekf, truth))
        if log:
            ev_pos, ev_hgt = px4.ev_fused()
            log.writerow([f"{t:.3f}", phase, *(f"{x:.4f}" for x in (sp or (math.nan,) * 3)),
                          *(f"{x:.4f}" for x in (ekf or (math.nan,) * 3)),
                          *(f"{x:.4f}" for x in truth), ev_pos, ev_hgt, px4.est_flags])

    px4.on_truth = on_truth

    def send_setpoint(pos, vel):
        px4.mav.mav.set_position_target_local_ned_send(
            0, px4.mav.target_system, px4.mav.target_component, m.MAV_FRAME_LOCAL_NED,
            TYPE_MASK_POS_VEL_YAW, *pos, *vel, 0, 0, 0, yaw, 0)

    def arm_in(main, name, keepalive):
        """Switch to PX4 main mode `main` and arm, calling keepalive() every 50 ms."""
        t_arm = time.time()
        while True:
            px4.poll()
            keepalive()
            (main_mode, _), armed = px4.mode()
            if main_mode != main and time.time() - t_arm > 1.0:
                px4.set_mode(main)
            elif main_mode == main and not armed:
                px4.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if main_mode == main and armed:
                return
            if time.time() - t_arm > 20:
                print(f"could not switch to {name} and arm (see the PX4 messages above)")
                res.finish("setup", f"could not arm in {name}")
            time.sleep(0.05)

    def fly_offboard():
        nonlocal t0, t_path
        # ---- offboard needs a setpoint stream before the switch; then arm
        arm_in(PX4_MAIN_OFFBOARD, "OFFBOARD", lambda: send_setpoint(start, (0, 0, 0)))
        print("armed in OFFBOARD")

        # ---- fly the path
        t0 = time.time()
        last_print = t_last = 0.0
        boot_last = px4.boot_s()  # the path runs on PX4's clock (see the loop)
        held = 0.0           # total time the path clock was held
        held_run = 0.0       # ... in a row, now
        off_since = None     # wall time since which the truth is beyond --abort-distance
        max_off = 0.0        # largest truth-setpoint distance in flight
        outcome, reason = "completed", ""
        try:
            while True:
                t = time.time() - t0
                px4.poll()
                # The path's clock runs only while EKF2's position is within --max-lag of the
                # setpoint: a setpoint far ahead would have PX4 fly at its speed limits in all
                # axes at once, faster than the winch pays out (see tether.params). It is held
                # at most --max-hold s in a row, and the whole flight at most --timeout s.
                lag = (math.dist((px4.lpos.x, px4.lpos.y, px4.lpos.z), path.at(t_path)[0])
                       if px4.lpos else 0.0)
                # PX4's time since the last step: lockstep PX4 runs slower than the wall
                # clock on a busy machine (0.83 seen), and a path timed by the wall clock
                # then runs faster than its speed for PX4's controller. The wall clock
                # until PX4's is known.
                boot = px4.boot_s()
                dt = (max(0.0, boot - boot_last) if boot is not None and boot_last is not None
                      else t - t_last)
                boot_last = boot if boot is not None else boot_last
                if lag <= args.max_lag:
                    t_path += dt
                    held_run = 0.0
                else:
                    held += dt
                    held_run += dt
                t_last = t
                sp, vel, phase = path.at(t_path)
                cur["phase"] = phase
                send_setpoint(sp, vel if lag <= args.max_lag else (0.0, 0.0, 0.0))
                truth = (tuple(px4.truth[k] + truth_off[k] for k in range(3))
                         if px4.truth and truth_off else None)
                off = math.dist(truth, sp) if truth else 0.0
                max_off = max(max_off, off)
                if args.abort_distance > 0 and off > args.abort_distance:
                    off_since = off_since or time.time()
                    if time.time() - off_since >= args.abort_time:
                        outcome = "diverged"
                        reason = (f"truth {off:.2f} m from the setpoint (more than "
                                  f"{args.abort_distance:g} m for {args.abort_time:g} s) at "
                                  f"t = {t:.1f} s in phase {phase}")
                        break
                else:
                    off_since = None
                (main_mode, _), armed = px4.mode()
                if not armed or main_mode != PX4_MAIN_OFFBOARD:
                    outcome = "left-offboard"
                    reason = f"PX4 left OFFBOARD (mode {main_mode}, armed {armed}) at t = {t:.1f} s"
                    break
                if held_run > args.max_hold:
                    outcome = "stuck"
                    reason = (f"path held {held_run:.0f} s in a row for a lag of {lag:.2f} m "
                              f"at t = {t:.1f} s in phase {phase}")
                    break
                if t > timeout:
                    outcome = "timeout"
                    reason = f"{t:.0f} s in OFFBOARD, path at {t_path:.0f} of {path.duration:.0f} s"
                    break
                if t - last_print >= 1.0:
                    last_print = t
                    px4.shell("listener estimator_status_flags")
                    px4.shell("listener estimator_aid_src_ev_pos")
                    ev_pos, ev_hgt = px4.ev_fused()
                    ekf = (px4.lpos.x, px4.lpos.y, px4.lpos.z) if px4.lpos else None
                    err = math.dist(ekf, truth) if ekf and truth else float("nan")
                    print(f"t {t:6.1f} {phase:8s}{'*' if lag > args.max_lag else ' '}EV pos {yesno(ev_pos):3s} hgt {yesno(ev_hgt):3s} "
                          f"flags {px4.est_flags} | EKF NED {fmt3(ekf)} sp {fmt3(sp)} "
                          f"truth {fmt3(truth)} |EKF-truth| {err:.3f} m")
                if t_path > path.duration + 2.0:
                    break
                time.sleep(0.05)
        except KeyboardInterrupt:
            outcome, reason = "interrupted", "Ctrl-C"
        return outcome, reason, held, max_off

    def fly_pilot():
        """Position mode with MANUAL_CONTROL: a pilot's take-off, hover, sticks, hover."""
        nonlocal t0

        def sticks(x, y, z, r):
            px4.mav.mav.manual_control_send(px4.mav.target_system, x, y, z, r, 0)

        arm_in(PX4_MAIN_POSCTL, "Position mode", lambda: sticks(0, 0, 0, 0))  # throttle down
        print("armed in Position mode")
        # the programme: (phase, seconds, sticks); the hold point is set 2 s after the
        # sticks are centred (Position mode brakes, then holds)
        prog = [("climb", None, (0, 0, 750, 0))]
        if args.size > 0:   # out to --size from the base, pitch stick forward
            prog.append(("out", None, (400, 0, 500, 0)))
        prog.append(("hover", args.hover, (0, 0, 500, 0)))
        for d, x, y, z, r in STICKS:
            prog += [("sticks", d, (x, y, z, r)), ("centred", 3.0, (0, 0, 500, 0))]
        prog.append(("hover", 10.0, (0, 0, 500, 0)))
        t0 = time.time()
        off_since, max_off, last_print = None, 0.0, 0.0
        outcome, reason = "completed", ""
        try:
            for step, dur, st in prog:
                t_step = time.time()
                boot_step = px4.boot_s()
                path.hold = None
                path.phase = "takeoff" if step == "climb" else "shape"
                cur["phase"] = path.phase
                while True:
                    px4.poll()
                    now = time.time()
                    t = now - t0
                    sticks(*st)
                    # limits in PX4's time: lockstep PX4 runs slower than the wall clock
                    # on a busy machine
                    if boot_step is None:
                        boot_step = px4.boot_s()
                    in_step = (px4.boot_s() - boot_step if boot_step is not None
                               else now - t_step)
                    if step == "climb":
                        if px4.lpos and -px4.lpos.z >= args.height - 0.1:
                            break
                        if in_step > args.climb_limit:
                            return ("stuck", f"no climb to {args.height:g} m in "
                                    f"{args.climb_limit:g} s", 0.0, max_off)
                    elif step == "out":
                        if px4.lpos and math.hypot(px4.lpos.x, px4.lpos.y) >= args.size:
                            break
                        if in_step > args.climb_limit:
                            return ("stuck", f"not {args.size:g} m out in "
                                    f"{args.climb_limit:g} s", 0.0, max_off)
                    elif now - t_step >= dur:
                        break
                    if (step in ("hover", "centred") and path.hold is None
                            and now - t_step >= 2.0 and px4.lpos):
                        path.hold = (px4.lpos.x, px4.lpos.y, px4.lpos.z)
                    truth = (tuple(px4.truth[k] + truth_off[k] for k in range(3))
                             if px4.truth and truth_off else None)
                    ekf = (px4.lpos.x, px4.lpos.y, px4.lpos.z) if px4.lpos else None
                    # diverged: the truth far from where EKF2 (and so Position mode)
                    # thinks the vehicle is
                    off = math.dist(truth, ekf) if truth and ekf else 0.0
                    max_off = max(max_off, off)
                    if args.abort_distance > 0 and off > args.abort_distance:
                        off_since = off_since or now
                        if now - off_since >= args.abort_time:
                            return ("diverged", f"truth {off:.2f} m from EKF2's position "
                                    f"(more than {args.abort_distance:g} m for "
                                    f"{args.abort_time:g} s) at t = {t:.1f} s ({step})",
                                    0.0, max_off)
                    else:
                        off_since = None
                    (main_mode, _), armed = px4.mode()
                    if not armed or main_mode != PX4_MAIN_POSCTL:
                        return ("left-position", f"PX4 left Position mode (mode {main_mode}, "
                                f"armed {armed}) at t = {t:.1f} s", 0.0, max_off)
                    if t - last_print >= 1.0:
                        last_print = t
                        px4.shell("listener estimator_status_flags")
                        px4.shell("listener estimator_aid_src_ev_pos")
                        ev_pos, ev_hgt = px4.ev_fused()
                        print(f"t {t:6.1f} {step:8s} sticks {st} EV pos {yesno(ev_pos):3s} "
                              f"hgt {yesno(ev_hgt):3s} | EKF NED {fmt3(ekf)} hold "
                              f"{fmt3(path.hold)} truth {fmt3(truth)} |EKF-truth| {off:.3f} m")
                    time.sleep(0.05)
        except KeyboardInterrupt:
            outcome, reason = "interrupted", "Ctrl-C"
        return outcome, reason, 0.0, max_off

    outcome, reason, held, max_off = fly_pilot() if args.shape == "pilot" else fly_offboard()
    if outcome != "completed":
        print(f"ending the flight: {outcome}: {reason}; landing")

    # ---- land and wait for the disarm
    px4.on_truth = None
    cur["phase"] = "land"
    if args.shape == "pilot" and outcome != "completed":
        # A flight ended mid-manoeuvre: centre the sticks first and let Position mode
        # brake, as a pilot would. Centring them after the switch to Land moves them, and
        # PX4 reads a moved stick in an auto mode as the pilot taking over
        # (COM_RC_OVERRIDE): back to Position mode, hovering until the disarm.
        t_c = time.time()
        while time.time() - t_c < 2.0:
            px4.poll()
            px4.mav.mav.manual_control_send(px4.mav.target_system, 0, 0, 500, 0, 0)
            time.sleep(0.05)
    px4.set_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
    t_land = time.time()
    while time.time() - t_land < 60:
        px4.poll()
        if args.shape == "pilot":   # the pilot's sticks stay connected, centred
            px4.mav.mav.manual_control_send(px4.mav.target_system, 0, 0, 500, 0, 0)
        if not px4.mode()[1]:
            print(f"landed and disarmed {time.time() - t_land:.1f} s after the Land command")
            res.data["landed"] = True
            break
        time.sleep(0.05)
    else:
        print("still armed 60 s after the Land command: disarming")
        px4.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        if outcome == "completed":
            outcome, reason = "not-landed", "still armed 60 s after the Land command"

    # ---- summary
    def report(label, key, keep):
        rows = [s for s in samples if keep(s[0])]
        pairs = [s for s in rows if s[2] is not None]
        e_sp = [math.dist(s[2], s[1]) for s in pairs if s[1] is not None]
        e_tr = [math.dist(s[2], s[3]) for s in pairs]
        t_sp = [math.dist(s[3], s[1]) for s in rows if s[1] is not None]
        e_tr_xy = [math.dist(s[2][:2], s[3][:2]) for s in pairs]
        e_tr_z = [s[2][2] - s[3][2] for s in pairs]
        mean_z = sum(e_tr_z) / len(e_tr_z) if e_tr_z else float("nan")
        print(f"  {label:22s} {len(rows):6d} samples | EKF vs setpoint {rmse(e_sp):.3f} m | "
              f"EKF vs truth {rmse(e_tr):.3f} m (horiz {rmse(e_tr_xy):.3f}, "
              f"vert {rmse(e_tr_z):.3f}, mean EKF-truth down {mean_z:+.3f}) | "
              f"truth vs setpoint {rmse(t_sp):.3f} m")
        res.data[key] = {"samples": len(rows), "ekf_vs_setpoint_m": rmse(e_sp),
                         "ekf_vs_truth_m": rmse(e_tr), "ekf_vs_truth_horiz_m": rmse(e_tr_xy),
                         "ekf_vs_truth_vert_m": rmse(e_tr_z), "ekf_minus_truth_down_m": mean_z,
                         "truth_vs_setpoint_m": rmse(t_sp)}

    def ev_share(label, key, keep):
        f = [sum(c[i] for ph, c in flags_n.items() if keep(ph)) for i in range(2)]
        a = [sum(c[i] for ph, c in aid_n.items() if keep(ph)) for i in range(3)]
        ratio = max([c[3] for ph, c in aid_n.items() if keep(ph)] or [float("nan")])
        share = lambda k, n: k / n if n else float("nan")  # noqa: E731
        print(f"  {label:22s} EV pos+hgt fused in {f[1]}/{f[0]} listener polls "
              f"({100 * share(f[1], f[0]):.0f} %); estimator_aid_src_ev_pos: fused "
              f"{a[2]}/{a[0]}, innovation_rejected {a[1]}/{a[0]}, max test ratio {ratio:.2f}")
        res.data[key].update({"ev_polls": f[0], "ev_fused_share": share(f[1], f[0]),
                              "aid_polls": a[0], "aid_fused_share": share(a[2], a[0]),
                              "aid_rejected_share": share(a[1], a[0]),
                              "aid_max_test_ratio": ratio})

    print(f"summary (3-D RMSE; truth = HIL_STATE_QUATERNION placed with --truth-start; "
          f"path held {held:.1f} s for lag; largest truth-setpoint distance {max_off:.2f} m):")
    in_flight = lambda ph: ph not in ("wait", "land")  # noqa: E731
    report(f"{args.shape} only", "shape", lambda ph: ph == "shape")
    report("whole flight", "flight", lambda ph: True)
    ev_share(f"{args.shape} only", "shape", lambda ph: ph == "shape")
    ev_share("whole flight", "flight", in_flight)
    rate = px4.clock_rate()
    print(f"  PX4 clock / wall clock: {rate:.3f}")
    if rate < 0.97:
        print("  note: PX4's time runs slower than real time (lockstep SITL on a busy "
              "machine): TIMESYNC does not settle, PX4 stamps EV samples by arrival "
              "(sitl/README.md, section 2)")
    res.data.update({"held_s": held, "max_truth_setpoint_m": max_off, "clock_rate": rate,
                     "flight_s": time.time() - t0})
    res.finish(outcome, reason)


if __name__ == "__main__":
    main()
